"""RLlib PPO on a local Ray cluster: several env runners, each with its own server session.

One policy (``shared``) acts for every robot, with RLlib's default CNN
encoder on each robot's 32 x 32 x 4 student view. Ray runs on this
machine only: the head's node address is 127.0.0.1, the dashboard and
usage statistics are off. Each env runner builds
:class:`codimad.rllib.CodimadMultiAgentEnv` from ``env_config`` and opens
its own session, on the one server given or, with several ``--url``, on
each in turn (docs/scaling.md says how that spans machines). Progress
every iteration; at the end the deterministic policy and a random team
each play one episode on every held-out seed.

    pip install 'codimad[rllib]'
    codimad serve &
    python examples/rllib_ppo.py --minutes 25 --out rllib.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

# Before ray is imported: nothing leaves the machine. No usage statistics;
# and unless --ray-address joins a cluster, Ray's single-machine mode, in
# which every Ray process takes the loopback address as its node address
# (otherwise Ray replaces 127.0.0.1 with the address of the default route's
# interface and binds its servers there; ray._private.services).
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
if "--ray-address" not in sys.argv:
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

import ray
import torch
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.callbacks.callbacks import RLlibCallback
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

from codimad.rllib import CodimadMultiAgentEnv


class TaskMetric(RLlibCallback):
    """Logs each finished episode's task metric (coverage %) as ``task_metric``."""

    def on_episode_end(self, *, episode: Any, metrics_logger: Any = None, **kwargs: Any) -> None:
        infos = episode.get_infos(-1)
        for info in infos.values():
            if "task_episode" in info:
                metrics_logger.log_value("task_metric", info["task_episode"]["metric"], window=50)
                return


def config(args: argparse.Namespace) -> PPOConfig:
    env_config = {"task": "coverage", "url": args.url, "seed": args.seed}
    if args.token is not None:
        env_config["token"] = args.token
    if args.horizon is not None:
        env_config["horizon"] = args.horizon
    return (
        PPOConfig()
        .environment(CodimadMultiAgentEnv, env_config=env_config)
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda aid, *a, **k: "shared")
        .env_runners(
            num_env_runners=args.runners,
            num_envs_per_env_runner=1,
            rollout_fragment_length="auto",
        )
        .learners(num_learners=0)
        .training(
            train_batch_size_per_learner=args.batch,
            minibatch_size=256,
            num_epochs=4,
            lr=3e-4,
            gamma=0.99,
            lambda_=0.95,
        )
        .rl_module(
            model_config=DefaultModelConfig(
                conv_filters=[[16, 3, 2], [32, 3, 2], [32, 3, 2]],
                conv_activation="relu",
                head_fcnet_hiddens=[128],
            )
        )
        .callbacks(TaskMetric)
        .debugging(seed=args.seed)
    )


def evaluate(
    module: Any, seeds: list[int], env_config: dict[str, Any], random: bool
) -> list[float]:
    """Metric of one episode per held-out seed: the module's mean action, or uniform actions."""
    rng = np.random.default_rng(0)
    out = []
    env = CodimadMultiAgentEnv(env_config)  # one session; each episode starts from its seed
    try:
        for s in seeds:
            obs, _ = env.reset(seed=s)
            while True:
                if random:
                    acts = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in obs}
                else:
                    batch = torch.from_numpy(np.stack([obs[a] for a in obs]))
                    with torch.no_grad():
                        dist = module.forward_inference({"obs": batch})["action_dist_inputs"]
                    mean = torch.clamp(dist[:, :2], -1, 1).numpy()
                    acts = {a: mean[i] for i, a in enumerate(obs)}
                obs, _, terms, truncs, infos = env.step(acts)
                if terms["__all__"] or truncs["__all__"]:
                    out.append(float(next(iter(infos.values()))["task_episode"]["metric"]))
                    break
    finally:
        env.close()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", action="append", help="server address; repeat for several servers")
    p.add_argument("--runners", type=int, default=2, help="env runners (Ray actors)")
    p.add_argument("--batch", type=int, default=4000, help="agent-steps per PPO iteration")
    p.add_argument("--minutes", type=float, default=25.0, help="training time budget")
    p.add_argument("--iterations", type=int, default=10_000, help="at most this many iterations")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-seeds", type=int, default=20)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--cpus", type=int, default=2, help="CPUs the Ray head offers")
    p.add_argument("--ray-address", default=None, help="join this Ray cluster (e.g. auto)")
    p.add_argument("--token", default=None, help="the servers' bearer token")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    urls = args.url or [os.environ.get("CODIMAD_URL", "http://127.0.0.1:8765")]
    args.url = urls if len(urls) > 1 else urls[0]

    torch.set_num_threads(1)
    if args.ray_address is not None:
        ray.init(address=args.ray_address, log_to_driver=False)
    else:  # a head of our own, on loopback only
        ray.init(
            num_cpus=args.cpus,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            log_to_driver=False,
        )
    rows = []
    try:
        algo = config(args).build_algo()
        t0 = time.perf_counter()
        for i in range(args.iterations):
            r = algo.train()
            wall = time.perf_counter() - t0
            runners = r.get("env_runners", {})
            metric = runners.get("task_metric")
            steps = int(
                r.get(
                    "num_env_steps_sampled_lifetime",
                    runners.get("num_env_steps_sampled_lifetime", 0),
                )
            )
            rows.append(
                {"iteration": i + 1, "env_steps": steps, "wall_s": round(wall, 1), "metric": metric}
            )
            shown = "-" if metric is None else f"{metric:.1f} %"
            print(
                f"iter {i + 1:>4}  {steps:>8} env-steps  {wall:6.0f} s  metric {shown}", flush=True
            )
            if wall > 60 * args.minutes:
                break
        train_s = time.perf_counter() - t0
        module = algo.get_module("shared")
        seeds = list(range(10_000, 10_000 + args.eval_seeds))
        held_out = {k: v for k, v in algo.config.env_config.items() if k != "seed"}
        held_out["url"] = urls[0]
        trained = evaluate(module, seeds, held_out, random=False)
        random = evaluate(module, seeds, held_out, random=True)
        algo.stop()
    finally:
        ray.shutdown()
    mean = float(np.mean(trained)), float(np.mean(random))
    print(
        f"held-out seeds ({len(seeds)}): trained {mean[0]:.1f} %, random {mean[1]:.1f} %; "
        f"trained in {train_s:.0f} s"
    )
    if args.out:
        result = {
            "args": vars(args),
            "train_s": round(train_s, 1),
            "trained": trained,
            "random": random,
            "trained_mean": mean[0],
            "random_mean": mean[1],
            "progress": rows,
        }
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
