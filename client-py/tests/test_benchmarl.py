"""codimad.benchmarl: the task family's specs and options, and BenchMARL's MAPPO and IPPO on
every task.

Needs the ``benchmarl`` extra (BenchMARL 1.5.2, which pins torchrl < 0.12),
which the test command installs in a venv of its own; without it every test
here is reported as skipped.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("benchmarl")

import torch
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from codimad.benchmarl import CodimadTask, CodimadTaskClass, CodimadTaskConfig, LockSpecs
from codimad.torchrl import CodimadTorchRLEnv

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "benchmarl_mappo.py"


def _env(task: CodimadTaskClass, num_envs: int, seed: int = 0) -> TransformedEnv:
    """The env as BenchMARL's experiment wraps it (with the task's transforms)."""
    base = task.get_env_fun(num_envs, True, seed, "cpu")()
    transforms = task.get_env_transforms(base)
    assert [type(t) for t in transforms] == [LockSpecs]
    return TransformedEnv(base, Compose(*transforms))


def test_bad_options_are_refused_with_the_known_ones_named() -> None:
    with pytest.raises(ValueError, match=r"unknown codimad task option\(s\) \['horizon'\]"):
        CodimadTask.COVERAGE.get_task({"horizon": 100})
    with pytest.raises(ValueError, match="view must be"):
        CodimadTask.BOX.get_task({"view": "global"})
    with pytest.raises(ValueError, match="obs_encoding must be"):
        CodimadTask.BOX.get_task({"obs_encoding": "png"})
    with pytest.raises(TypeError, match="n_robots must be an int"):
        CodimadTask.BOX.get_task({"n_robots": "3"})
    task = CodimadTask.PURSUIT.get_task({"url": "http://127.0.0.1:1"})
    with pytest.raises(ValueError, match="continuous"):
        task.get_env_fun(2, False, 0, "cpu")
    with pytest.raises(ValueError, match="sampling_device='cpu'"):
        task.get_env_fun(2, True, 0, "cuda:0")


def test_the_token_stays_out_of_the_logged_config() -> None:
    task = CodimadTask.BOX.get_task({"url": "http://127.0.0.1:1", "token": "s3cret"})
    assert task.config["token"] == "<redacted>"
    assert "s3cret" not in repr(task) and "s3cret" not in repr(task.config)
    assert task.options.token == "s3cret"
    # An edit of task.config (BenchMARL's reload does this) is what the env uses.
    task.config["view"] = "oracle"
    task.config["token"] = "other"
    assert (task.options.view, task.options.token) == ("oracle", "other")
    assert CodimadTask.BOX.get_task({}).config["token"] is None


def test_yaml_options_and_defaults(tmp_path: Path) -> None:
    path = tmp_path / "box.yaml"
    path.write_text("view: oracle\ntask_config:\n  horizon: 50\n")
    task = CodimadTask.BOX.get_from_yaml(str(path))
    assert task.name == "BOX" and task.env_name() == "codimad"
    assert task.config == {**vars(CodimadTaskConfig(view="oracle")), "task_config": {"horizon": 50}}
    assert CodimadTask.COVERAGE.get_from_yaml().options == CodimadTaskConfig()
    path.write_text("- a list\n")
    with pytest.raises(ValueError, match="expected a mapping"):
        CodimadTask.BOX.get_from_yaml(str(path))


@pytest.mark.parametrize("task_name", ["coverage", "pursuit", "box"])
def test_specs_are_what_benchmarl_reads(url: str, task_name: str) -> None:
    task = CodimadTask[task_name.upper()].get_task({"url": url, "task_config": {"horizon": 12}})
    env = _env(task, 3)
    try:
        assert task.group_map(env) == {"robots": ["robot_0", "robot_1", "robot_2"]}
        assert task.max_steps(env) == 12
        obs = task.observation_spec(env)
        assert list(obs.keys()) == ["robots"]
        assert obs["robots", "observation"].shape == (3, 32, 32, 4)  # channel-last
        state = task.state_spec(env)
        assert state is not None and state["state"].shape == (env.base_env.batch.state_dim,)
        action = task.action_spec(env)["robots", "action"]
        assert action.shape == (3, 2)
        assert action.space.low.min().item() == -1.0 and action.space.high.max().item() == 1.0
        assert task.info_spec(env) is None and task.action_mask_spec(env) is None
        assert not task.has_render(env)
        check_env_specs(env)
        # The view is the server's view, channel-last.
        plain = CodimadTorchRLEnv(task_name, 3, url=url, horizon=12)
        try:
            env.base_env.set_env_seeds([1, 2, 3])
            plain.set_env_seeds([1, 2, 3])
            seen = env.reset()["robots", "observation"]
            raw = plain.reset()["robots", "observation"]
            assert torch.equal(seen, raw.permute(0, 1, 3, 4, 2))
            assert seen.is_contiguous()
        finally:
            plain.close()
    finally:
        env.close()


def test_log_info_reports_the_finished_episodes(server_url: str) -> None:
    task = CodimadTask.COVERAGE.get_task({"url": server_url, "task_config": {"horizon": 6}})
    env = _env(task, 4, seed=5)
    try:
        td = env.rollout(6, break_when_any_done=False)  # every env ends at step 6
        info = CodimadTaskClass.log_info(td)
        final = td["next", "episode"][:, -1]
        assert info["collection/codimad/metric"] == pytest.approx(final["metric"].mean().item())
        assert info["collection/codimad/collisions"] == pytest.approx(
            final["collisions"].float().mean().item()
        )
        assert 0.0 < info["collection/codimad/metric"] <= 100.0
        assert CodimadTaskClass.log_info(td[:, :3]) == {}  # no episode ended yet
    finally:
        env.close()


def test_get_env_fun_follows_the_seed(server_url: str) -> None:
    task = CodimadTask.BOX.get_task({"url": server_url})
    a, b, c = (_env(task, 2, seed=s) for s in (7, 7, 8))
    try:
        obs = [e.reset()["robots", "observation"] for e in (a, b, c)]
        assert isinstance(a.base_env, CodimadTorchRLEnv)
        assert torch.equal(obs[0], obs[1]) and not torch.equal(obs[0], obs[2])
    finally:
        for e in (a, b, c):
            e.close()


def test_lock_specs_locks_at_reset_and_changes_no_data(server_url: str) -> None:
    """The locked env caches TorchRL's step keys and steps the same tensors as an unlocked one."""
    task = CodimadTask.PURSUIT.get_task({"url": server_url, "task_config": {"horizon": 5}})
    locked = _env(task, 3, seed=4)
    plain = TransformedEnv(task.get_env_fun(3, True, 4, "cpu")(), Compose())
    try:
        assert not locked.is_spec_locked
        torch.manual_seed(0)
        a = locked.rollout(12, break_when_any_done=False)  # two partial resets on the way
        assert locked.is_spec_locked and not plain.is_spec_locked
        assert "_step_mdp" in locked.__dict__.get("_cache", {})
        torch.manual_seed(0)
        b = plain.rollout(12, break_when_any_done=False)
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in a.keys(True, True):
            assert torch.equal(a[key], b[key]), key
    finally:
        locked.close()
        plain.close()


def test_the_example_refuses_bad_counts() -> None:
    for args in (["--eval-seeds", "0"], ["--envs", "0"], ["--frames-per-batch", "100"]):
        p = subprocess.run(
            [sys.executable, str(EXAMPLE), *args], capture_output=True, text=True, timeout=120
        )
        assert p.returncode == 2, (args, p.stderr)
        assert "must be" in p.stderr, p.stderr


@pytest.mark.parametrize("algorithm", ["mappo", "ippo"])
@pytest.mark.parametrize("task_name", ["coverage", "pursuit", "box"])
def test_benchmarl_experiment_runs(
    server_url: str, tmp_path: Path, algorithm: str, task_name: str
) -> None:
    out = tmp_path / "result.json"
    args = ["--task", task_name, "--algorithm", algorithm, "--envs", "4", "--frames", "512"]
    args += ["--frames-per-batch", "256", "--minibatch", "128", "--epochs", "2"]
    args += ["--eval-every", "1", "--eval-seeds", "2", "--horizon", "20"]
    args += ["--folder", str(tmp_path), "--out", str(out)]
    p = subprocess.run(
        [sys.executable, str(EXAMPLE), "--url", server_url, *args],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "held-out seeds (2)" in p.stdout, p.stdout
    result = json.loads(out.read_text())
    assert [r["frames"] for r in result["progress"]] == [256, 512]
    # 4 envs x 64 steps per collection at horizon 20: 12 episodes end in each.
    assert [r["episodes"] for r in result["progress"]] == [12, 12]
    assert len(result["trained"]) == len(result["random"]) == 2
    assert all(0 <= m <= 100 for m in result["trained"] + result["random"])
    # BenchMARL's own record of the run: its evaluations and the task family's name.
    (record,) = tmp_path.glob("*/*.json")
    runs = json.loads(record.read_text())["codimad"][task_name][algorithm]
    assert "absolute_metrics" in runs["seed_0"]
    assert [k for k in runs["seed_0"] if k.startswith("step_")] == ["step_1", "step_2"]


def test_bench_trainers_benchmarl_rows(server_url: str) -> None:
    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_trainers.py"
    args = ["--url", server_url, "--transports", "http", "--adapters", "benchmarl", "--steps", "20"]
    p = subprocess.run(
        [sys.executable, str(bench), *args, "--envs", "2", "--repeats", "2", "--json"],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    rows = {r["adapter"]: r for r in json.loads(p.stdout.strip().splitlines()[-1])["results"]}
    names = ["raw", "raw-busy", "replayed-interleaved", "benchmarl-env", "benchmarl-replayed"]
    assert list(rows) == names
    assert all(r["envs"] == 2 and r["steps_per_s"] > 0 for r in rows.values())
    # Without requests the env steps faster than the same env with them.
    assert rows["benchmarl-replayed"]["steps_per_s"] > rows["benchmarl-env"]["steps_per_s"]
    assert "us a step (raw-busy spins as long)" in p.stdout
