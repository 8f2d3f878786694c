"""Env-steps per second each trainer's adapter gets, next to raw stepping on the same transport.

    python benchmarks/bench_trainers.py [--url URL] [--zenoh ADDR] [--transports http,zenoh]
                                        [--task coverage] [--envs 8] [--steps 600] [--json]

Needs the ``trainers`` extra (torch, stable-baselines3, torchrl). Without
``--url`` it starts ``codimad serve`` on free loopback ports (the binary
``$CODIMAD_BIN``, else ``target/release/codimad``) and stops it. One server
batch of M envs, N = 3, student view, the learner's update never inside the
timing. Rows, per transport:

- ``raw``: :class:`codimad.RemoteBatch` stepping fixed actions (same_step
  autoreset): the ceiling;
- ``sb3-vecenv``: :class:`codimad.sb3.CodimadSB3VecEnv` ``step`` with fixed actions;
- ``sb3-rollout``: SB3 PPO's ``collect_rollouts`` with the example's CNN
  policy (policy inference and the rollout buffer included, update excluded);
- ``torchrl-env``: :class:`codimad.torchrl.CodimadTorchRLEnv`
  ``step_and_maybe_reset`` with a fixed action tensordict (what a collector
  calls);
- ``torchrl-collector``: TorchRL's ``Collector`` with the MAPPO example's actor.

Each row gives env-steps/s (one env-step moves N robots) and its share of ``raw``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from bench_transport import served

from codimad import RemoteBatch
from codimad.sb3 import CodimadSB3VecEnv, cnn_policy_kwargs
from codimad.torchrl import CodimadTorchRLEnv


def _rate(fn: Any, steps: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return steps / (time.perf_counter() - t0)


def bench(kind: str, url: str, task: str, m: int, steps: int) -> list[dict[str, Any]]:
    from stable_baselines3 import PPO
    from torchrl.collectors import Collector
    from torchrl_mappo import make_actor

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (m, 3, 2)).astype(np.float32)
    rows: dict[str, float] = {}

    with RemoteBatch(task, m, url=url, autoreset="same_step") as b:
        scaled = actions * b.max_speed
        rows["raw"] = m * _rate(lambda: b.step(scaled), steps)

    venv = CodimadSB3VecEnv(task, m, url=url, seed=0)
    venv.reset()
    flat = actions.reshape(m * 3, 2)
    rows["sb3-vecenv"] = m * _rate(lambda: venv.step(flat), steps)
    n_steps = max(32, steps // 4)
    model = PPO("CnnPolicy", venv, n_steps=n_steps, policy_kwargs=cnn_policy_kwargs(), device="cpu")
    model._setup_learn(10**9, None)
    from stable_baselines3.common.callbacks import CallbackList

    callback = CallbackList([])
    callback.init_callback(model)
    model.collect_rollouts(venv, callback, model.rollout_buffer, n_steps)  # warm-up
    t0 = time.perf_counter()
    model.collect_rollouts(venv, callback, model.rollout_buffer, n_steps)
    rows["sb3-rollout"] = m * n_steps / (time.perf_counter() - t0)
    venv.close()

    env = CodimadTorchRLEnv(task, m, url=url, seed=0)
    td = env.reset()
    td["robots", "action"] = torch.from_numpy(actions)

    def trl_step() -> None:
        nonlocal td
        _, nxt = env.step_and_maybe_reset(td)
        nxt["robots", "action"] = td["robots", "action"]
        td = nxt

    rows["torchrl-env"] = m * _rate(trl_step, steps)
    frames = m * max(32, steps // 4)
    collector = Collector(
        env,
        make_actor(env),
        frames_per_batch=frames,
        total_frames=3 * frames,
        device="cpu",
        auto_register_policy_transforms=False,
    )
    it = iter(collector)
    next(it)  # warm-up
    t0 = time.perf_counter()
    next(it)
    rows["torchrl-collector"] = frames / (time.perf_counter() - t0)
    collector.shutdown()
    env.close()

    out = []
    for name, rate in rows.items():
        share = rate / rows["raw"]
        print(f"{kind:<6} {name:<18} M={m:<3} {rate:>8.0f} env-steps/s  {share:6.1%} of raw")
        out.append({"transport": kind, "adapter": name, "envs": m, "steps_per_s": rate})
        out[-1]["share_of_raw"] = share
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", help="HTTP address of a running server")
    ap.add_argument("--zenoh", help="zenoh address of a running server (zenoh:tcp/HOST:PORT)")
    ap.add_argument("--transports", default="http,zenoh")
    ap.add_argument("--task", default="coverage")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    kinds = [k for k in a.transports.split(",") if k]
    if not set(kinds) <= {"http", "zenoh"}:
        sys.exit(f"--transports: expected http and/or zenoh, got {a.transports!r}")
    with served(a.url, a.zenoh) as addr:
        results = []
        for kind in kinds:
            if addr[kind] is None:
                sys.exit(f"no {kind} address: pass --{'url' if kind == 'http' else 'zenoh'}")
            results += bench(kind, str(addr[kind]), a.task, a.envs, a.steps)
        if a.json:
            print(json.dumps({"task": a.task, "envs": a.envs, "results": results}))


if __name__ == "__main__":
    main()
