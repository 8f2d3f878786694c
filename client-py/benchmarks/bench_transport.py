"""Env-steps per second of the Python client over HTTP and zenoh, at M = 1 and M = 64.

    python benchmarks/bench_transport.py [--url URL] [--zenoh ADDR] [--transports http,zenoh]
                                         [--task coverage] [--rust] [--json]

Without ``--url`` it starts ``codimad serve --http ... --zenoh ...`` (the
binary ``$CODIMAD_BIN``, else ``target/release/codimad``) on free loopback
ports, and stops it. Measured per transport, each after warm-up steps, with
fixed actions drawn in advance (NextStep autoreset, resets inside the
timing), N = 3, student view:

- ``batch``: :class:`codimad.RemoteBatch` alone (wire tensors, no Gymnasium);
- ``batch-packed``: the same with ``obs_encoding="packed"``, decoding included
  (numpy, :mod:`codimad.packed`);
- ``vector``: :class:`codimad.gym_env.CodimadVectorEnv` (what a Gymnasium user gets,
  the global state view included);
- ``parallel``: the PettingZoo env (M = 1 only, per-agent dicts);
- ``batch-json``: RemoteBatch with JSON bodies.

``--rust`` also runs the Rust clients' benchmark on the same task,
``codimad bench transport`` (its server runs inside that process on the same
machine), and prints the Python-to-Rust ratio of the VectorEnv at each M for
each transport (Rust ``http-binary`` and ``zenoh``: safetensors bodies).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

import codimad
from codimad import HttpTransport, RemoteBatch, connect
from codimad.gym_env import CodimadVectorEnv

REPO = Path(__file__).resolve().parents[2]

#: The Rust benchmark's name of each transport (safetensors bodies).
RUST_NAME = {"http": "http-binary", "zenoh": "zenoh"}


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


def bench(kind: str, url: str, task: str, m: int, steps: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-50, 50, (m, 3, 2)).astype(np.float32)
    out = []

    def record(name: str, r: dict[str, float]) -> None:
        r = {"transport": kind, "client": name, "envs": m, **r}
        out.append(r)
        print(
            f"{kind:<6} {name:<12} M={m:<3} {r['steps_per_s']:>9.0f} env-steps/s  "
            f"p50 {r['p50_us']:>8.0f} us  p99 {r['p99_us']:>8.0f} us",
            flush=True,
        )

    with RemoteBatch(task, m, url=url) as b:
        record("batch", _timed(b.step, actions, steps, m))
    with RemoteBatch(task, m, url=url, obs_encoding="packed") as b:
        record("batch-packed", _timed(b.step, actions, steps, m))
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
    t = connect(url, encoding="json")
    with RemoteBatch(task, m, transport=t) as b:
        record("batch-json", _timed(b.step, actions, max(20, steps // 8), m))
    t.close()
    return out


def rust_baseline(binary: Path, task: str) -> list[dict[str, Any]]:
    p = subprocess.run(
        [str(binary), "bench", "transport", "--task", task, "--json"],
        check=True,
        capture_output=True,
        text=True,
    )
    print(p.stdout.rstrip())
    return list(json.loads(p.stdout.strip().splitlines()[-1])["results"])


def binary() -> Path:
    """The server binary: ``$CODIMAD_BIN``, else ``target/release/codimad``."""
    return Path(os.environ.get("CODIMAD_BIN", REPO / "target" / "release" / "codimad"))


@contextmanager
def served(url: str | None, zenoh: str | None) -> Iterator[dict[str, str | None]]:
    """The addresses by transport: the ones given, else those of a server started here.

    Without ``url`` and ``zenoh`` it starts ``codimad serve`` on two free
    loopback ports and stops it on exit.
    """
    if url is not None or zenoh is not None:
        yield {"http": url, "zenoh": zenoh}
        return
    port, zport = _free_port(), _free_port()
    addr = {"http": f"http://127.0.0.1:{port}", "zenoh": f"zenoh:tcp/127.0.0.1:{zport}"}
    server = subprocess.Popen(
        [
            str(binary()),
            "serve",
            "--http",
            f"127.0.0.1:{port}",
            "--zenoh",
            f"tcp/127.0.0.1:{zport}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        t = HttpTransport(addr["http"])
        while not t.health():
            time.sleep(0.05)
        t.close()
        yield dict(addr)
    finally:
        server.terminate()
        server.wait()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", help="HTTP address of a running server")
    ap.add_argument("--zenoh", help="zenoh address of a running server (zenoh:tcp/HOST:PORT)")
    ap.add_argument("--transports", default="http,zenoh", help="comma separated: http, zenoh")
    ap.add_argument("--task", default="coverage")
    ap.add_argument("--steps", type=int, default=0, help="timed steps (default: 3000, M=64: 200)")
    ap.add_argument("--rust", action="store_true", help="also run `codimad bench transport`")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    a = ap.parse_args()
    kinds = [k for k in a.transports.split(",") if k]
    if not set(kinds) <= {"http", "zenoh"}:
        sys.exit(f"--transports: expected http and/or zenoh, got {a.transports!r}")
    with served(a.url, a.zenoh) as addr:
        results = []
        for kind in kinds:
            if addr[kind] is None:
                sys.exit(f"no {kind} address: pass --{'url' if kind == 'http' else 'zenoh'}")
            for m in (1, 64):
                results += bench(kind, addr[kind], a.task, m, a.steps or (3000 if m == 1 else 200))
        summary: dict[str, Any] = {"task": a.task, "python": results}
        if a.rust:
            rust = rust_baseline(binary(), a.task)
            summary["rust"] = rust
            for kind in kinds:
                for m in (1, 64):
                    name = RUST_NAME[kind]
                    r = next(x for x in rust if x["transport"] == name and x["envs"] == m)
                    v = next(
                        x
                        for x in results
                        if x["transport"] == kind and x["client"] == "vector" and x["envs"] == m
                    )
                    ratio = v["steps_per_s"] / r["steps_per_s"]
                    summary[f"vector_over_rust_{kind}_m{m}"] = ratio
                    print(f"{kind} M={m}: Python VectorEnv / Rust {RUST_NAME[kind]} = {ratio:.0%}")
        if a.json:
            print(json.dumps(summary))


if __name__ == "__main__":
    main()
