"""codimad.rllib: the MultiAgentEnv agrees with the PettingZoo env, and RLlib's PPO runs on a
local Ray cluster that stays on loopback.

Needs the ``rllib`` extra (ray[rllib], torch), which the test command
installs in a venv of its own (RLlib pins its Gymnasium); without it every
test here is reported as skipped.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray.rllib")

import codimad
from codimad.rllib import CodimadMultiAgentEnv, runner_address

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


class _Context(dict):  # what RLlib passes: the env_config dict with the runner's indices
    def __init__(self, config: dict, worker_index: int, vector_index: int) -> None:
        super().__init__(config)
        self.worker_index = worker_index
        self.vector_index = vector_index


def test_runner_address_spreads_runners_and_seeds() -> None:
    cfg = {"url": ["http://a", "http://b"], "seed": 7}
    assert runner_address(cfg, 0, 0) == ("http://a", 7)
    assert runner_address(cfg, 1, 0) == ("http://b", 1007)
    assert runner_address(cfg, 2, 3) == ("http://a", 2010)
    assert runner_address({"url": "http://c"}, 5, 0) == ("http://c", None)
    with pytest.raises(ValueError, match="empty list"):
        runner_address({"url": []}, 0, 0)
    with pytest.raises(TypeError, match="string or a list"):
        runner_address({"url": 8765}, 0, 0)


def test_env_follows_the_parallel_env(url: str) -> None:
    env = CodimadMultiAgentEnv(
        _Context({"task": "pursuit", "url": url, "seed": 3, "horizon": 5}, 1, 0)
    )
    ref = codimad.parallel_env("pursuit", url=url, seed=1003, horizon=5, unit_actions=True)
    try:
        assert env.possible_agents == ["robot_0", "robot_1", "robot_2"]
        assert env.observation_spaces["robot_0"].shape == (32, 32, 4)
        assert env.action_spaces["robot_0"].high.tolist() == [1.0, 1.0]
        obs, _ = env.reset()
        ref_obs, _ = ref.reset()
        for a in env.possible_agents:
            np.testing.assert_array_equal(obs[a], np.moveaxis(ref_obs[a], 0, -1))
            assert env.observation_spaces[a].contains(obs[a])
        rng = np.random.default_rng(0)
        ended = False
        for _ in range(5):
            acts = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
            obs, rew, terms, truncs, infos = env.step(acts)
            _, r_rew, r_terms, r_truncs, _ = ref.step(acts)
            assert rew == r_rew
            assert terms["__all__"] == all(r_terms.values())
            assert truncs["__all__"] == all(r_truncs.values())
            if terms["__all__"] or truncs["__all__"]:
                assert "task_episode" in infos["robot_0"] and env.agents == []
                ended = True
                break
        assert ended  # by the horizon at the latest
    finally:
        env.close()
        ref.close()


def _inet_sockets(pid: int) -> list[tuple[str, str, str]]:
    """(proto, local, remote) of every inet socket ``pid`` holds, hex as in /proc/net."""
    try:
        links = [os.readlink(f"/proc/{pid}/fd/{fd}") for fd in os.listdir(f"/proc/{pid}/fd")]
    except OSError:  # the process ended meanwhile
        return []
    inodes = {link[8:-1] for link in links if link.startswith("socket:[")}
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            rows = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            if len(f) > 9 and f[9] in inodes:
                out.append((proto, f[1], f[2]))
    return out


def _is_loopback(addr: str) -> bool:
    """127.x.y.z, ::1 or ::ffff:127.x.y.z (hex as in /proc/net: 127.0.0.1 is 0100007F)."""
    ip = addr.split(":")[0]
    if len(ip) == 8:
        return ip.endswith("7F")
    return ip == "00000000000000000000000001000000" or (
        ip.startswith("0000000000000000FFFF0000") and ip.endswith("7F")
    )


def _unspecified(addr: str) -> bool:
    return set(addr.split(":")[0]) == {"0"}


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        out.add(p)
        todo += children.get(p, [])
    return out


@pytest.mark.skipif(not Path("/proc/self/net/tcp").exists(), reason="needs Linux /proc")
def test_example_trains_on_a_loopback_ray_cluster(server_url: str, tmp_path: Path) -> None:
    out = tmp_path / "rllib.json"
    args = ["--url", server_url, "--runners", "2", "--iterations", "2", "--batch", "400"]
    args += ["--eval-seeds", "2", "--horizon", "20", "--out", str(out)]
    p = subprocess.Popen(
        [sys.executable, str(EXAMPLES / "rllib_ppo.py"), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "CODIMAD_URL": server_url},
    )
    seen: set[tuple[str, str, str]] = set()
    procs: set[int] = set()
    deadline = time.monotonic() + 600
    while p.poll() is None and time.monotonic() < deadline:
        for pid in _descendants(p.pid):
            procs.add(pid)
            seen.update(_inet_sockets(pid))
        time.sleep(0.5)
    if p.poll() is None:
        p.kill()
    log = p.communicate()[0]
    assert p.returncode == 0, log
    # Ray's head, raylet and workers ran under the example, and held sockets ...
    assert len(procs) > 3 and seen, (procs, seen)
    # ... every one of them on loopback: nothing bound to all interfaces or
    # connected anywhere else.
    bad = [
        s for s in seen if not _is_loopback(s[1]) or not (_is_loopback(s[2]) or _unspecified(s[2]))
    ]
    assert not bad, bad
    result = json.loads(out.read_text())
    assert [r["iteration"] for r in result["progress"]] == [1, 2]
    assert len(result["trained"]) == len(result["random"]) == 2
    assert "held-out seeds (2)" in log


def test_bench_trainers_rllib_rows(server_url: str) -> None:
    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_trainers.py"
    args = ["--url", server_url, "--transports", "http", "--adapters", "rllib", "--steps", "20"]
    p = subprocess.run(
        [sys.executable, str(bench), *args, "--repeats", "2", "--json"],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    rows = json.loads(p.stdout.strip().splitlines()[-1])["results"]
    assert [(r["adapter"], r["envs"]) for r in rows] == [("raw", 1), ("rllib-env", 1)]
    assert all(r["steps_per_s"] > 0 for r in rows)
