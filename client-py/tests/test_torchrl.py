"""TorchRL's own PettingZooWrapper drives the CoDiMAD ParallelEnv.

torch and torchrl are not in the `test` extra (they are large): where they
are missing every test here is reported as skipped. Install them with
``pip install torch torchrl`` (CPU wheels are enough) to run these.
"""

from __future__ import annotations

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
