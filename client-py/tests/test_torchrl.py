"""TorchRL's own PettingZooWrapper drives the CoDiMAD ParallelEnv.

torch and torchrl are not in the `test` extra (they are large): where they
are missing every test here is reported as skipped. Install them with
``pip install torch torchrl`` (CPU wheels are enough) to run these.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torchrl_envs = pytest.importorskip("torchrl.envs")

import codimad  # noqa: E402 - after the skips, so a missing torch skips and never errors


def _wrap(url: str, task: str, seed: int) -> object:
    env = codimad.parallel_env(task, url=url, seed=seed, horizon=15)
    return torchrl_envs.PettingZooWrapper(
        env=env,
        group_map={"robots": list(env.possible_agents)},
        return_state=True,
        use_mask=False,
    )


@pytest.mark.parametrize("task", ["coverage", "pursuit", "box"])
def test_pettingzoo_wrapper_rollout(server_url: str, task: str) -> None:
    env = _wrap(server_url, task, seed=0)
    try:
        td = env.rollout(40)  # type: ignore[attr-defined]
        # The horizon (15) ends the rollout: torchrl stops at the first done.
        assert td.batch_size[0] == 15
        assert td["robots", "observation"].shape == (15, 3, 4, 32, 32)
        assert td["robots", "action"].shape == (15, 3, 2)
        assert td["next", "robots", "reward"].shape == (15, 3, 1)
        assert td["state"].shape[-1] == {"coverage": 78, "pursuit": 17, "box": 19}[task]
        assert td["next", "robots", "truncated"][-1].all()
    finally:
        env.close()  # type: ignore[attr-defined]


def test_torchrl_check_env_specs(server_url: str) -> None:
    from torchrl.envs.utils import check_env_specs

    env = _wrap(server_url, "pursuit", seed=1)
    try:
        check_env_specs(env)
    finally:
        env.close()  # type: ignore[attr-defined]


def test_torchrl_rollouts_are_deterministic(server_url: str) -> None:
    a, b = _wrap(server_url, "box", seed=4), _wrap(server_url, "box", seed=4)
    try:
        torch.manual_seed(0)
        ra = a.rollout(10)  # type: ignore[attr-defined]
        torch.manual_seed(0)
        rb = b.rollout(10)  # type: ignore[attr-defined]
        assert torch.equal(ra["robots", "observation"], rb["robots", "observation"])
        assert torch.equal(ra["next", "robots", "reward"], rb["next", "robots", "reward"])
    finally:
        a.close()  # type: ignore[attr-defined]
        b.close()  # type: ignore[attr-defined]


# The native env: codimad.torchrl.CodimadTorchRLEnv over one server batch.


def _native(url: str, task: str, m: int, **kw: object) -> object:
    from codimad.torchrl import CodimadTorchRLEnv

    return CodimadTorchRLEnv(task, m, url=url, **kw)


@pytest.mark.parametrize("task", ["coverage", "pursuit", "box"])
def test_native_env_passes_check_env_specs(url: str, task: str) -> None:
    from torchrl.envs.utils import check_env_specs

    env = _native(url, task, 2, seed=1, horizon=8)
    try:
        check_env_specs(env)  # type: ignore[arg-type]
    finally:
        env.close()  # type: ignore[attr-defined]


def test_native_env_channels_last(server_url: str) -> None:
    from torchrl.envs.utils import check_env_specs

    last = _native(server_url, "box", 2, seed=4, horizon=8, channels_last=True)
    first = _native(server_url, "box", 2, seed=4, horizon=8)
    try:
        spec = last.observation_spec["robots", "observation"]  # type: ignore[attr-defined]
        assert spec.shape == (2, 3, 32, 32, 4)
        a, b = last.reset(), first.reset()  # type: ignore[attr-defined]
        seen = a["robots", "observation"]
        assert seen.is_contiguous()
        assert torch.equal(seen, b["robots", "observation"].permute(0, 1, 3, 4, 2))
        check_env_specs(last)  # type: ignore[arg-type]
    finally:
        last.close()  # type: ignore[attr-defined]
        first.close()  # type: ignore[attr-defined]


def test_native_env_matches_the_vector_env(server_url: str) -> None:
    from codimad.gym_env import CodimadVectorEnv

    m, n, horizon = 3, 3, 7
    env = _native(server_url, "coverage", m, seed=5, horizon=horizon)
    ref = CodimadVectorEnv(
        "coverage", m, url=server_url, seed=5, horizon=horizon, autoreset_mode="disabled"
    )
    try:
        torch.manual_seed(0)
        td = env.rollout(horizon + 5, break_when_any_done=False)  # type: ignore[attr-defined]
        assert td.batch_size == (m, horizon + 5)
        obs, _ = ref.reset()
        for t in range(horizon):
            np.testing.assert_array_equal(td["robots", "observation"][:, t].numpy(), obs)
            a = td["robots", "action"][:, t].numpy() * ref.batch.max_speed
            obs, rew, term, trunc, info = ref.step(a)
            nxt = td["next"][:, t]
            np.testing.assert_array_equal(
                nxt["robots", "reward"][..., 0].numpy(), rew[:, None].repeat(n, 1)
            )
            np.testing.assert_array_equal(nxt["done"][:, 0].numpy(), term | trunc)
            assert nxt["robots", "done"].shape == (m, n, 1)
        # The horizon ends every env at step `horizon`, with its episode's figures ...
        last = td["next"][:, horizon - 1]
        assert last["truncated"].all() and not last["terminated"].any()
        np.testing.assert_array_equal(
            last["episode", "metric"][:, 0].numpy(), info["task_episode"]["metric"]
        )
        np.testing.assert_array_equal(last["episode", "length"][:, 0].numpy(), [horizon] * m)
        assert (td["next", "episode", "length"][:, : horizon - 1] == 0).all()
        # ... and the collector-style partial reset starts the next one.
        assert not td["next", "done"][:, horizon].any()
    finally:
        env.close()  # type: ignore[attr-defined]
        ref.close()


def test_native_env_seeds_and_partial_resets(server_url: str) -> None:
    # The same calls on the env and on a RemoteBatch give the same
    # observations: set_seed(42) seeds envs 42, 43, and a partial reset
    # (TorchRL's "_reset" in the step's output, as collectors send it)
    # resets env 1 alone on the server.
    from codimad import RemoteBatch

    env = _native(server_url, "pursuit", 2)
    ref = RemoteBatch(
        "pursuit", 2, url=server_url, autoreset="disabled", views=("student", "state")
    )
    try:
        env.set_seed(42)  # type: ignore[attr-defined]
        td = env.reset()  # type: ignore[attr-defined]
        np.testing.assert_array_equal(
            td["robots", "observation"].numpy(), ref.reset(np.array([42, 43]))["student"]
        )
        td = env.rand_step(td)  # type: ignore[attr-defined]
        a = td["robots", "action"].numpy() * ref.max_speed
        np.testing.assert_array_equal(
            td["next", "robots", "observation"].numpy(), ref.step(a).tensors["student"]
        )
        nxt = td["next"].clone()
        nxt.set("_reset", torch.tensor([[False], [True]]))
        again = env.reset(nxt)  # type: ignore[attr-defined]
        want = ref.reset(None, np.array([False, True]))["student"]
        np.testing.assert_array_equal(again["robots", "observation"].numpy(), want)
        zero = again.clone()
        zero["robots", "action"] = torch.zeros(2, 3, 2)
        out = env.step(zero)  # type: ignore[attr-defined]
        np.testing.assert_array_equal(
            out["next", "robots", "observation"].numpy(),
            ref.step(np.zeros((2, 3, 2), np.float32)).tensors["student"],
        )
        with pytest.raises(ValueError, match="expected 2 seeds"):
            env.set_env_seeds([1, 2, 3])  # type: ignore[attr-defined]
    finally:
        env.close()  # type: ignore[attr-defined]
        ref.close()


def test_mappo_example_runs_and_writes_its_result(server_url: str, tmp_path: Path) -> None:
    out = tmp_path / "torchrl.json"
    args = ["--envs", "2", "--frames", "512", "--frames-per-batch", "256", "--minibatch", "64"]
    args += ["--eval-seeds", "2", "--horizon", "20", "--out", str(out)]
    args += ["--save", str(tmp_path / "actor.pt")]
    script = Path(__file__).resolve().parents[1] / "examples" / "torchrl_mappo.py"
    p = subprocess.run(
        [sys.executable, str(script), "--url", server_url, *args],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "held-out seeds (2)" in p.stdout, p.stdout
    result = json.loads(out.read_text())
    assert [r["frames"] for r in result["progress"]] == [256, 512]
    assert len(result["trained"]) == len(result["random"]) == 2
    assert all(0 < m <= 100 for m in result["trained"] + result["random"])
    assert (tmp_path / "actor.pt").stat().st_size > 0
