"""Env-steps per second over HTTP: the Python client at M = 1 and M = 64.

    python benchmarks/bench_http.py [--url URL] [--task coverage] [--rust] [--json]

Without ``--url`` it starts ``target/release/codimad serve`` on a free
loopback port (and stops it). Measured, each after warm-up steps, with
fixed actions drawn in advance (NextStep autoreset, resets inside the
timing), N = 3, student view:

- ``batch``: :class:`codimad.RemoteBatch` alone (wire tensors, no Gymnasium);
- ``vector``: :class:`codimad.gym_env.CodimadVectorEnv` (what a Gymnasium user gets,
  the global state view included);
- ``parallel``: the PettingZoo env (M = 1 only, per-agent dicts);
- ``batch-json``: RemoteBatch with JSON bodies.

``--rust`` also runs the Rust HTTP client's benchmark,
``target/release/examples/transport_bench`` (build it with
``cargo build --release -p codimad-client --example transport_bench``; its
server runs inside that process on the same machine), and prints the
Python-to-Rust ratio at each M (coverage, student view, the same batch).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import codimad
from codimad import HttpTransport, RemoteBatch
from codimad.gym_env import CodimadVectorEnv

REPO = Path(__file__).resolve().parents[2]


def _timed(step: Any, actions: np.ndarray, steps: int, m: int) -> dict[str, float]:
    for _ in range(max(5, steps // 10)):
        step(actions)
    lat = np.empty(steps)
    t0 = time.perf_counter()
    for i in range(steps):
        t = time.perf_counter()
        step(actions)
        lat[i] = time.perf_counter() - t
    dt = time.perf_counter() - t0
    return {
        "steps_per_s": steps * m / dt,
        "p50_us": float(np.percentile(lat, 50) * 1e6),
        "p99_us": float(np.percentile(lat, 99) * 1e6),
    }


def bench(url: str, task: str, m: int, steps: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-50, 50, (m, 3, 2)).astype(np.float32)
    out = []

    def record(name: str, r: dict[str, float]) -> None:
        r = {"client": name, "envs": m, **r}
        out.append(r)
        print(
            f"{name:<12} M={m:<3} {r['steps_per_s']:>9.0f} env-steps/s  "
            f"p50 {r['p50_us']:>8.0f} us  p99 {r['p99_us']:>8.0f} us",
            flush=True,
        )

    with RemoteBatch(task, m, url=url) as b:
        record("batch", _timed(b.step, actions, steps, m))
    envs = CodimadVectorEnv(task, m, url=url, seed=0)
    envs.reset(seed=0)
    record("vector", _timed(envs.step, actions, steps, m))
    envs.close()
    if m == 1:
        env = codimad.parallel_env(task, url=url, seed=0)
        env.reset()
        acts = {a: actions[0, i] for i, a in enumerate(env.possible_agents)}

        def pz_step(_: np.ndarray) -> None:
            if not env.agents:
                env.reset()
            env.step(acts)

        record("parallel", _timed(pz_step, actions, steps, m))
        env.close()
    t = HttpTransport(url, encoding="json")
    with RemoteBatch(task, m, transport=t) as b:
        record("batch-json", _timed(b.step, actions, max(20, steps // 8), m))
    t.close()
    return out


def rust_baseline() -> list[dict[str, Any]]:
    exe = REPO / "target" / "release" / "examples" / "transport_bench"
    if not exe.is_file():
        sys.exit(f"{exe} is missing: build it with cargo (see --help)")
    p = subprocess.run([str(exe)], check=True, capture_output=True, text=True)
    print(p.stdout.rstrip())
    return list(json.loads(p.stdout.strip().splitlines()[-1])["results"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url")
    ap.add_argument("--task", default="coverage")
    ap.add_argument("--steps", type=int, default=0, help="timed steps (default: 3000, M=64: 200)")
    ap.add_argument("--rust", action="store_true", help="also run the Rust HTTP client baseline")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    a = ap.parse_args()

    server = None
    url = a.url
    if url is None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        url = f"http://127.0.0.1:{port}"
        server = subprocess.Popen(
            [str(REPO / "target" / "release" / "codimad"), "serve", "--http", f"127.0.0.1:{port}"],
            stderr=subprocess.DEVNULL,
        )
        t = HttpTransport(url)
        while not t.health():
            time.sleep(0.05)
        t.close()
    try:
        results = []
        for m in (1, 64):
            results += bench(url, a.task, m, a.steps or (3000 if m == 1 else 200))
        summary: dict[str, Any] = {"task": a.task, "python": results}
        if a.rust:
            rust = rust_baseline()
            summary["rust"] = rust
            for m in (1, 64):
                r = next(x for x in rust if x["transport"] == "http-binary" and x["envs"] == m)
                v = next(x for x in results if x["client"] == "vector" and x["envs"] == m)
                ratio = v["steps_per_s"] / r["steps_per_s"]
                summary[f"vector_over_rust_m{m}"] = ratio
                print(f"M={m}: Python VectorEnv / Rust HttpBatch = {ratio:.0%}")
        if a.json:
            print(json.dumps(summary))
    finally:
        if server is not None:
            server.terminate()
            server.wait()


if __name__ == "__main__":
    main()
