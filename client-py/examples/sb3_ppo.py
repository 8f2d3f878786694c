"""Stable-Baselines3 PPO, one CNN policy shared by the robots, learns Coverage.

Every robot of every env of one server batch is one SB3 slot
(:class:`codimad.sb3.CodimadSB3VecEnv`); the policy sees that robot's
4 x 32 x 32 student view through :class:`codimad.sb3.CodimadCNN`. Progress
goes to stdout every rollout; at the end the deterministic policy and a
random team each play one episode on every held-out seed, and the result
(with the figures of every rollout) goes to ``--out`` as JSON.

    pip install 'codimad[sb3]'
    codimad serve &
    python examples/sb3_ppo.py --minutes 28 --threads 2 --out sb3.json --save sb3_ppo.zip

The hyperparameters, and what they reach, are in docs/python-trainers.md.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback

from codimad.sb3 import CodimadSB3VecEnv, cnn_policy_kwargs, evaluate


class Progress(BaseCallback):
    """One line per rollout: agent-steps, speed, and the episodes that ended in it."""

    def __init__(self, total: int, minutes: float | None) -> None:
        super().__init__()
        self.total = total
        self.deadline = None if minutes is None else 60.0 * minutes
        self.rows: list[dict[str, Any]] = []
        self._metrics: list[float] = []
        self._returns: list[float] = []
        self._t0 = time.perf_counter()

    def _on_step(self) -> bool:
        for info in self.locals["infos"][:: self.training_env.n_robots]:
            if "task_episode" in info:
                self._metrics.append(info["task_episode"]["metric"])
                self._returns.append(info["task_episode"]["episode_return"])
        # Past the time budget, stop (SB3 ends learn() when this returns False).
        return self.deadline is None or time.perf_counter() - self._t0 < self.deadline

    def _on_rollout_end(self) -> None:
        wall = time.perf_counter() - self._t0
        row = {
            "agent_steps": int(self.num_timesteps),
            "wall_s": round(wall, 1),
            "episodes": len(self._metrics),
            "metric": float(np.mean(self._metrics)) if self._metrics else None,
            "return": float(np.mean(self._returns)) if self._returns else None,
        }
        self.rows.append(row)
        metric = "-" if row["metric"] is None else f"{row['metric']:.1f} %"
        print(
            f"{row['agent_steps']:>9}/{self.total} agent-steps  {wall:7.0f} s  "
            f"{self.num_timesteps / wall:6.0f}/s  episodes {row['episodes']:>3}  metric {metric}",
            flush=True,
        )
        self._metrics.clear()
        self._returns.clear()


class RandomTeam:
    """Uniform actions in [-1, 1]: the baseline a trained policy must beat."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def predict(
        self,
        obs: np.ndarray,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        return self.rng.uniform(-1, 1, size=(obs.shape[0], 2)).astype(np.float32), None


def summary(episodes: list[dict[str, Any]]) -> dict[str, float]:
    m = np.array([e["metric"] for e in episodes])
    c = np.array([e["collisions"] for e in episodes])
    return {
        "metric_mean": float(m.mean()),
        "metric_std": float(m.std()),
        "collisions_mean": float(c.mean()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default=None, help="server address (default $CODIMAD_URL)")
    p.add_argument("--task", default="coverage")
    p.add_argument("--envs", type=int, default=8, help="envs in the server batch (x3 slots)")
    p.add_argument("--timesteps", type=int, default=1_800_000, help="agent-steps to train")
    p.add_argument("--minutes", type=float, default=None, help="stop training after this long")
    p.add_argument("--n-steps", type=int, default=128, help="PPO rollout length per slot")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-seeds", type=int, default=20, help="held-out seeds 10000, 10001, ...")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--horizon", type=int, default=None, help="episode length (default: task's)")
    p.add_argument("--out", default=None, help="write the result as JSON here")
    p.add_argument("--save", default=None, help="save the trained model here (.zip)")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    config = {} if args.horizon is None else {"horizon": args.horizon}
    venv = CodimadSB3VecEnv(args.task, args.envs, url=args.url, seed=args.seed, **config)
    model = PPO(
        "CnnPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.epochs,
        learning_rate=args.lr,
        policy_kwargs=cnn_policy_kwargs(),
        seed=args.seed,
        device="cpu",
    )
    progress = Progress(args.timesteps, args.minutes)
    t0 = time.perf_counter()
    try:
        model.learn(args.timesteps, callback=progress)
    finally:
        venv.close()
    train_s = time.perf_counter() - t0
    if args.save:
        model.save(args.save)

    seeds = list(range(10_000, 10_000 + args.eval_seeds))
    trained = evaluate(model, args.task, seeds, url=args.url, **config)
    random = evaluate(RandomTeam(args.seed), args.task, seeds, url=args.url, **config)
    result = {
        "task": args.task,
        "args": vars(args),
        "train_s": round(train_s, 1),
        "trained": summary(trained),
        "random": summary(random),
        "episodes": {"trained": trained, "random": random},
        "progress": progress.rows,
    }
    print(
        f"held-out seeds ({len(seeds)}): trained {result['trained']['metric_mean']:.1f} % "
        f"({result['trained']['collisions_mean']:.2f} collisions), "
        f"random {result['random']['metric_mean']:.1f} %; trained in {train_s:.0f} s"
    )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
