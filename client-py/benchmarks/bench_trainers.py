"""Env-steps per second each trainer's adapter gets, next to raw stepping on the same transport.

    python benchmarks/bench_trainers.py [--url URL] [--zenoh ADDR] [--transports http,zenoh]
                                        [--task coverage] [--envs 8] [--steps 600] [--repeats 5]
                                        [--adapters sb3-torchrl|rllib|benchmarl] [--json]

Needs the ``trainers`` extra (torch, stable-baselines3, torchrl). Without
``--url`` it starts ``codimad serve`` on free loopback ports (the binary
``$CODIMAD_BIN``, else ``target/release/codimad``) and stops it. One server
batch of M envs, N = 3, student view, the learner's update never inside the
timing. Every row runs ``--repeats`` times, the rows interleaved; a row's
share of ``raw`` is the median of its ratios to the ``raw`` of the same
round (the machine's speed drifts between rounds). Rows, per transport:

- ``raw``: :class:`codimad.RemoteBatch` stepping fixed actions (same_step
  autoreset, the student view and the state, as the adapters ask): the ceiling;
- ``sb3-vecenv``: :class:`codimad.sb3.CodimadSB3VecEnv` ``step`` with fixed actions;
- ``sb3-rollout``: SB3 PPO's ``collect_rollouts`` with the example's CNN
  policy (policy inference and the rollout buffer included, update excluded);
- ``torchrl-env``: :class:`codimad.torchrl.CodimadTorchRLEnv`
  ``step_and_maybe_reset`` with a fixed action tensordict (what a collector
  calls);
- ``torchrl-collector``: TorchRL's ``Collector`` with the MAPPO example's actor;
- with ``--adapters rllib`` (run it with the ``rllib`` extra's venv), at
  M = 1 as each RLlib env runner holds one env: ``raw`` and ``rllib-env``,
  :class:`codimad.rllib.CodimadMultiAgentEnv` ``step`` with fixed actions;
- with ``--adapters benchmarl`` (the ``benchmarl`` extra's venv): ``raw`` and
  ``benchmarl-env``, the env a :class:`codimad.benchmarl.CodimadTask` builds
  (channel-last), in the ``TransformedEnv`` BenchMARL's experiment wraps it
  in for collection (the task's transforms and BenchMARL's ``RewardSum``),
  ``step_and_maybe_reset`` with fixed actions; ``benchmarl-replayed``, the
  same env answered without requests (the adapter's own time), and
  ``raw-busy``, raw stepping with that much busy Python between requests;
  ``replayed-interleaved``, the replayed env's steps timed alone with a raw
  request before each.

Each row gives env-steps/s (one env-step moves N robots) and its share of ``raw``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from bench_transport import served

from codimad import RemoteBatch


def _rate(fn: Any, steps: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return steps / (time.perf_counter() - t0)


Measures = dict[str, Callable[[], float]]


def sb3_torchrl_rows(url: str, task: str, m: int, steps: int, stack: ExitStack) -> Measures:
    """The rows of the ``trainers`` extra; what they open is closed by ``stack``."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CallbackList
    from torchrl.collectors import Collector
    from torchrl_mappo import make_actor

    from codimad.sb3 import CodimadSB3VecEnv, cnn_policy_kwargs
    from codimad.torchrl import CodimadTorchRLEnv

    actions = np.random.default_rng(0).uniform(-1, 1, (m, 3, 2)).astype(np.float32)
    chunk = max(32, steps // 4)  # env-steps per rollout / collection
    raw = stack.enter_context(
        RemoteBatch(task, m, url=url, autoreset="same_step", views=("student", "state"))
    )
    scaled = actions * raw.max_speed
    venv = CodimadSB3VecEnv(task, m, url=url, seed=0)
    stack.callback(venv.close)
    venv.reset()
    flat = actions.reshape(m * 3, 2)
    model = PPO("CnnPolicy", venv, n_steps=chunk, policy_kwargs=cnn_policy_kwargs(), device="cpu")
    model._setup_learn(10**12, None)
    callback = CallbackList([])
    callback.init_callback(model)
    env = CodimadTorchRLEnv(task, m, url=url, seed=0)
    stack.callback(env.close)
    td = env.reset()
    td["robots", "action"] = torch.from_numpy(actions)
    collector = Collector(
        env,
        make_actor(env),
        frames_per_batch=m * chunk,
        total_frames=-1,
        device="cpu",
        auto_register_policy_transforms=False,
    )
    stack.callback(collector.shutdown)
    batches = iter(collector)

    def trl_step() -> None:
        nonlocal td
        _, nxt = env.step_and_maybe_reset(td)
        nxt["robots", "action"] = td["robots", "action"]
        td = nxt

    def rollout() -> float:
        t0 = time.perf_counter()
        model.collect_rollouts(venv, callback, model.rollout_buffer, chunk)
        return m * chunk / (time.perf_counter() - t0)

    def collect() -> float:
        t0 = time.perf_counter()
        next(batches)
        return m * chunk / (time.perf_counter() - t0)

    rollout()  # warm-up
    collect()
    return {
        "raw": lambda: m * _rate(lambda: raw.step(scaled), steps),
        "sb3-vecenv": lambda: m * _rate(lambda: venv.step(flat), steps),
        "sb3-rollout": rollout,
        "torchrl-env": lambda: m * _rate(trl_step, steps),
        "torchrl-collector": collect,
    }


def rllib_rows(url: str, task: str, steps: int, stack: ExitStack) -> Measures:
    """The ``rllib`` extra's rows: one env (M = 1), as each RLlib env runner holds."""
    from codimad.rllib import CodimadMultiAgentEnv

    actions = np.random.default_rng(0).uniform(-1, 1, (1, 3, 2)).astype(np.float32)
    raw = stack.enter_context(
        RemoteBatch(task, 1, url=url, autoreset="next_step", views=("student", "state"))
    )
    scaled = actions * raw.max_speed
    env = CodimadMultiAgentEnv({"task": task, "url": url, "seed": 0})
    stack.callback(env.close)
    env.reset()
    acts = {a: actions[0, i] for i, a in enumerate(env.possible_agents)}

    def step() -> None:
        _, _, terms, truncs, _ = env.step(acts)
        if terms["__all__"] or truncs["__all__"]:
            env.reset()

    return {
        "raw": lambda: _rate(lambda: raw.step(scaled), steps),
        "rllib-env": lambda: _rate(step, steps),
    }


def benchmarl_rows(url: str, task: str, m: int, steps: int, stack: ExitStack) -> Measures:
    """The ``benchmarl`` extra's rows: the task family's env as BenchMARL builds it.

    Besides ``raw`` and ``benchmarl-env``, two rows that split the env's
    cost: ``benchmarl-replayed``, a second such env whose session answers
    every step with one recorded answer (no request: the adapter's own
    time), and ``raw-busy``, raw stepping with that much busy Python
    between requests (what any client doing the adapter's work between
    requests gets: the server idles meanwhile, and a request after an idle
    gap takes longer). ``replayed-interleaved`` times the replayed env's
    steps alone with a raw request before each: the adapter's own time
    when the request has just run in the same process and on the server.
    """
    from torchrl.envs import Compose, TransformedEnv

    from codimad.benchmarl import CodimadTask

    actions = np.random.default_rng(0).uniform(-1, 1, (m, 3, 2)).astype(np.float32)
    raw = stack.enter_context(
        RemoteBatch(task, m, url=url, autoreset="same_step", views=("student", "state"))
    )
    scaled = actions * raw.max_speed
    family = CodimadTask[task.upper()].get_task({"url": url})

    def stepper() -> tuple[Any, Callable[[], None]]:
        base = family.get_env_fun(m, True, 0, "cpu")()
        # What BenchMARL's experiment builds for collection: the task's
        # transforms, then the episode-return sum it adds.
        transforms = [*family.get_env_transforms(base), family.get_reward_sum_transform(base)]
        env = TransformedEnv(base, Compose(*transforms))
        stack.callback(env.close)
        td = env.reset()
        td["robots", "action"] = torch.from_numpy(actions)

        def step() -> None:
            nonlocal td
            _, nxt = env.step_and_maybe_reset(td)
            nxt["robots", "action"] = td["robots", "action"]
            td = nxt

        return base, step

    _, step = stepper()
    replayed, replay_step = stepper()
    # The first step's answer, again and again: no episode ends, no request.
    answer = replayed.batch.step(scaled)
    replayed.batch.step = lambda _actions: answer
    busy_s = 1 / _rate(replay_step, steps)
    print(f"benchmarl-replayed: {busy_s * 1e6:.0f} us a step (raw-busy spins as long)")

    def raw_busy() -> None:
        end = time.perf_counter() + busy_s
        while time.perf_counter() < end:
            pass
        raw.step(scaled)

    def replay_between_requests() -> float:
        # The replayed step alone is timed; a raw request runs before each.
        spent = 0.0
        for i in range(20 + steps):
            raw.step(scaled)
            t0 = time.perf_counter()
            replay_step()
            if i >= 20:
                spent += time.perf_counter() - t0
        return m * steps / spent

    return {
        "raw": lambda: m * _rate(lambda: raw.step(scaled), steps),
        "raw-busy": lambda: m * _rate(raw_busy, steps),
        "replayed-interleaved": replay_between_requests,
        "benchmarl-env": lambda: m * _rate(step, steps),
        "benchmarl-replayed": lambda: m * _rate(replay_step, steps),
    }


def bench(rows: Measures, kind: str, m: int, repeats: int) -> list[dict[str, Any]]:
    """Every row ``repeats`` times, interleaved; the medians of the rates and of the shares."""
    rates: dict[str, list[float]] = {name: [] for name in rows}
    for _ in range(repeats):
        for name, measure in rows.items():
            rates[name].append(measure())
    out = []
    for name, rs in rates.items():
        rate = float(np.median(rs))
        share = float(np.median([r / b for r, b in zip(rs, rates["raw"], strict=True)]))
        print(
            f"{kind:<6} {name:<20} M={m:<3} {rate:>8.0f} env-steps/s  {share:6.1%} of raw  "
            f"(median of {repeats}: {min(rs):.0f} to {max(rs):.0f})"
        )
        out.append(
            {
                "transport": kind,
                "adapter": name,
                "envs": m,
                "steps_per_s": rate,
                "share_of_raw": share,
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", help="HTTP address of a running server")
    ap.add_argument("--zenoh", help="zenoh address of a running server (zenoh:tcp/HOST:PORT)")
    ap.add_argument("--transports", default="http,zenoh")
    ap.add_argument("--task", default="coverage")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=600, help="timed steps per row and round")
    ap.add_argument("--repeats", type=int, default=5, help="rounds over every row")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument(
        "--adapters",
        choices=["sb3-torchrl", "rllib", "benchmarl"],
        default="sb3-torchrl",
        help="which rows (rllib, benchmarl: in the venv of that extra)",
    )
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
            with ExitStack() as stack:
                if a.adapters == "rllib":
                    rows, m = rllib_rows(str(addr[kind]), a.task, a.steps, stack), 1
                elif a.adapters == "benchmarl":
                    rows = benchmarl_rows(str(addr[kind]), a.task, a.envs, a.steps, stack)
                    m = a.envs
                else:
                    rows = sb3_torchrl_rows(str(addr[kind]), a.task, a.envs, a.steps, stack)
                    m = a.envs
                results += bench(rows, kind, m, a.repeats)
        if a.json:
            print(json.dumps({"task": a.task, "envs": a.envs, "results": results}))


if __name__ == "__main__":
    main()
