"""Congruence with Rust: a trajectory recorded in-process by `codimad golden`
is reproduced bit for bit over every transport of ``conftest.TRANSPORTS``
(HTTP and zenoh, safetensors and JSON bodies), so Python over HTTP, Python
over zenoh and the Rust in-process env all give the same observations,
rewards, flags and episode infos."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import TRANSPORTS, Servers, open_transport
from safetensors import safe_open
from safetensors.numpy import load_file

VIEWS = ("oracle_local", "oracle_global", "student", "state")


def _record(binary: Path, out: Path, task: str, autoreset: str) -> None:
    subprocess.run(
        [
            str(binary),
            "golden",
            "--task",
            task,
            "--seed",
            "3",
            "--steps",
            "30",
            "--envs",
            "2",
            "--autoreset",
            autoreset,
            "--config",
            json.dumps({"common": {"horizon": 12}}),
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
    )


@pytest.mark.parametrize("kind", sorted(TRANSPORTS))
@pytest.mark.parametrize(
    ("task", "autoreset"),
    [
        ("coverage", "same_step"),
        ("pursuit", "same_step"),
        ("box", "same_step"),
        ("pursuit", "next_step"),
    ],
)
def test_transport_reproduces_the_rust_trajectory(
    binary: Path, servers: Servers, tmp_path: Path, task: str, autoreset: str, kind: str
) -> None:
    path = tmp_path / f"{task}-{autoreset}.safetensors"
    _record(binary, path, task, autoreset)
    golden = load_file(str(path))
    with safe_open(str(path), framework="numpy") as f:
        meta = f.metadata()
    request = json.loads(meta["request"])
    steps = int(meta["steps"])
    assert steps == 30 and golden["actions"].shape == (30, 2, 3, 2)
    # Episodes of 12 steps: several end inside the recording.
    assert golden["final_mask"].sum() >= 4

    with open_transport(kind, servers) as t:
        sid = t.create(request)["session_id"]  # the very request the file was made from
        try:
            m = request["num_envs"]
            obs = t.reset(sid, seeds=request["seed"] + np.arange(m, dtype=np.uint64))
            assert set(obs) == set(VIEWS)
            for v in VIEWS:
                np.testing.assert_array_equal(obs[v], golden[f"reset_{v}"], err_msg=v)
            seen: set[str] = set()
            for k in range(steps):
                out = t.step(sid, golden["actions"][k])
                for name, value in out.items():
                    if name.startswith("final_") and name.removeprefix("final_") in VIEWS:
                        continue
                    seen.add(name)
                    assert value.dtype == golden[name].dtype, name
                    np.testing.assert_array_equal(value, golden[name][k], err_msg=f"{name}@{k}")
                for v in VIEWS:
                    final = f"final_{v}"
                    if autoreset == "same_step" and final in out:
                        np.testing.assert_array_equal(out[final], golden[final][k])
                    elif autoreset == "same_step":
                        assert not golden[final][k].any(), f"{final}@{k}"
                    else:
                        assert final not in out
            # Every per-step tensor of the file was compared.
            recorded = {
                n
                for n in golden
                if n != "actions"
                and not n.startswith("reset_")
                and not (n.startswith("final_") and n.removeprefix("final_") in VIEWS)
            }
            assert recorded == seen
        finally:
            t.close_session(sid)
