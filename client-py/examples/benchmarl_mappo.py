"""BenchMARL's MAPPO (or IPPO) on a codimad task, through the ``codimad.benchmarl`` task family.

The task is :class:`codimad.benchmarl.CodimadTask` (one server session for
collection, one for BenchMARL's evaluation). The actor is BenchMARL's
``CnnConfig`` (16, 32, 32 channels, 3 x 3, stride 2, shared by the robots,
then an MLP of 128), the same network as ``torchrl_mappo.py``; MAPPO's
critic is an MLP on the global ``state``, IPPO's a CNN like the actor on
each robot's view. Progress after every collection; at the end the
deterministic actor and a random team each play one episode on every
held-out seed, and the result goes to ``--out``.

    pip install 'codimad[benchmarl]'     # a venv of its own: BenchMARL pins torchrl < 0.12
    codimad serve &
    python examples/benchmarl_mappo.py --frames 300000 --out benchmarl.json

Figures in docs/python-trainers.md.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from typing import Any

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.experiment import Callback, Experiment, ExperimentConfig
from benchmarl.models import CnnConfig, MlpConfig
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from codimad.benchmarl import CodimadTask, CodimadTaskClass
from codimad.torchrl import CodimadTorchRLEnv


class Progress(Callback):
    """One line and one row per collection: frames, wall time, the finished episodes' metric."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self.total, self.rows, self.t0 = total, [], time.perf_counter()

    def on_batch_collected(self, batch: TensorDictBase) -> None:
        wall = time.perf_counter() - self.t0
        frames = self.experiment.total_frames  # already counts this batch
        info = CodimadTaskClass.log_info(batch)
        done = batch.get(("next", "done"))
        row = {
            "frames": frames,
            "wall_s": round(wall, 1),
            "episodes": int(done.sum()),
            "metric": info.get("collection/codimad/metric"),
        }
        self.rows.append(row)
        metric = "-" if row["metric"] is None else f"{row['metric']:.1f} %"
        print(
            f"{frames:>8}/{self.total} env-steps  {wall:6.0f} s  {frames / max(wall, 1e-9):5.0f}/s"
            f"  episodes {row['episodes']:>3}  metric {metric}",
            flush=True,
        )


def cnn() -> CnnConfig:
    c = CnnConfig.get_from_yaml()
    c.cnn_num_cells, c.cnn_kernel_sizes, c.cnn_strides, c.cnn_paddings = [16, 32, 32], 3, 2, 1
    c.cnn_activation_class, c.mlp_num_cells, c.mlp_activation_class = nn.ReLU, [128], nn.Tanh
    return c


def experiment_config(args: argparse.Namespace, folder: str) -> ExperimentConfig:
    c = ExperimentConfig.get_from_yaml()
    c.loggers, c.render, c.create_json, c.save_folder = ["csv"], False, True, folder
    c.lr, c.max_n_frames = args.lr, args.frames
    c.on_policy_collected_frames_per_batch = args.frames_per_batch
    c.on_policy_n_envs_per_worker = args.envs
    c.on_policy_minibatch_size = args.minibatch
    # BenchMARL's name for the epochs over each collection (its default, 45, is VMAS's).
    c.on_policy_n_minibatch_iters = args.epochs
    c.evaluation_interval = args.frames_per_batch * args.eval_every
    c.evaluation_episodes = args.envs
    c.checkpoint_at_end = False
    return c


def evaluate(task: CodimadTaskClass, policy: Any, seeds: list[int]) -> list[float]:
    """Metric of the first episode of each held-out seed (every episode ends by the horizon)."""
    env = task.get_env_fun(len(seeds), True, None, "cpu")()  # its one transform changes no data
    assert isinstance(env, CodimadTorchRLEnv)
    try:
        env.set_env_seeds(seeds)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = env.rollout(env.batch.horizon, policy=policy, break_when_any_done=False)
        done = td["next", "done"][..., 0]
        return [float(td["next", "episode", "metric"][e][done[e]][0]) for e in range(len(seeds))]
    finally:
        env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default=None, help="server address (default $CODIMAD_URL)")
    p.add_argument("--task", choices=["coverage", "pursuit", "box"], default="coverage")
    p.add_argument("--algorithm", choices=["mappo", "ippo"], default="mappo")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--frames", type=int, default=300_000, help="env-steps to collect (x3 robots)")
    p.add_argument("--frames-per-batch", type=int, default=2048, help="env-steps per collection")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatch", type=int, default=256, help="env-steps per minibatch")
    # BenchMARL's own default: 3e-4 (the TorchRL example's) collapsed here (docs).
    p.add_argument("--lr", type=float, default=5e-5)
    p.add_argument("--eval-every", type=int, default=20, help="evaluate every N batches")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-seeds", type=int, default=20)
    p.add_argument("--threads", type=int, default=1, help="torch threads (2 on 2 cores is slower)")
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--folder", default=None, help="BenchMARL's output folder (default: a temp dir)")
    p.add_argument("--out", default=None, help="write the result as JSON here")
    args = p.parse_args()
    counts = ("envs", "frames", "frames_per_batch", "minibatch", "epochs", "eval_every")
    for name in (*counts, "eval_seeds"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.frames_per_batch % args.envs or args.frames_per_batch % args.minibatch:
        p.error("--frames-per-batch must be a multiple of --envs and of --minibatch")

    torch.set_num_threads(args.threads)
    options: dict[str, Any] = {"url": args.url}
    if args.horizon is not None:
        options["task_config"] = {"horizon": args.horizon}
    task = CodimadTask[args.task.upper()].get_task(options)
    mappo = args.algorithm == "mappo"
    progress = Progress(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        experiment = Experiment(
            task=task,
            algorithm_config=(MappoConfig if mappo else IppoConfig).get_from_yaml(),
            model_config=cnn(),
            critic_model_config=MlpConfig.get_from_yaml() if mappo else cnn(),
            seed=args.seed,
            config=experiment_config(args, args.folder or tmp),
            callbacks=[progress],
        )
        t0 = time.perf_counter()
        experiment.run()
        train_s = time.perf_counter() - t0
        seeds = list(range(10_000, 10_000 + args.eval_seeds))
        trained = evaluate(task, experiment.policy, seeds)
        random = evaluate(task, None, seeds)
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    print(
        f"held-out seeds ({len(seeds)}): trained {mean(trained):.1f} %, "
        f"random {mean(random):.1f} %; trained in {train_s:.0f} s"
    )
    if args.out:
        result = {
            "args": vars(args),
            "train_s": round(train_s, 1),
            "trained": trained,
            "random": random,
            "trained_mean": mean(trained),
            "random_mean": mean(random),
            "progress": progress.rows,
        }
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
