"""A random team on each task, through the PettingZoo API and the batched VectorEnv.

codimad serve &                     # 127.0.0.1:8765 (add --zenoh tcp/127.0.0.1:7447 for zenoh)
python examples/random_agent.py [--url http://127.0.0.1:8765] [--episodes 2]
python examples/random_agent.py --url zenoh:tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse

import numpy as np

import codimad
from codimad.gym_env import CodimadVectorEnv


def pettingzoo_episodes(url: str, task: str, episodes: int) -> None:
    env = codimad.parallel_env(task, url=url, seed=0)
    for _ in range(episodes):
        env.reset()
        total, steps = 0.0, 0
        while env.agents:
            actions = {a: env.action_space(a).sample() for a in env.agents}
            _, rewards, _, _, infos = env.step(actions)
            total += next(iter(rewards.values()))
            steps += 1
        ep = next(iter(infos.values()))["task_episode"]
        print(
            f"  pettingzoo {task:<8} steps {steps:3d}  return {total:7.2f}  "
            f"metric {ep['metric']:5.1f} %  collisions {ep['collisions']}"
        )
    env.close()


def vector_episodes(url: str, task: str, num_envs: int) -> None:
    envs = CodimadVectorEnv(task, num_envs, url=url, seed=100)
    envs.reset(seed=100)
    envs.action_space.seed(0)
    metrics: list[float] = []
    while len(metrics) < num_envs:
        _, _, _, _, infos = envs.step(envs.action_space.sample())
        if "task_episode" in infos:
            metrics += list(infos["task_episode"]["metric"][infos["_task_episode"]])
    print(
        f"  vector     {task:<8} {len(metrics)} episodes in one batch: "
        f"metric {np.mean(metrics):5.1f} ± {np.std(metrics):4.1f} %"
    )
    envs.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default=codimad.default_url())
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--envs", type=int, default=16)
    a = p.parse_args()
    for task in ("coverage", "pursuit", "box"):
        print(task)
        pettingzoo_episodes(a.url, task, a.episodes)
        vector_episodes(a.url, task, a.envs)


if __name__ == "__main__":
    main()
