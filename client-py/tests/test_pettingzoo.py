"""The PettingZoo ParallelEnv: API conformance, spaces, state, whole-episode determinism."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import codimad

TASKS = ["coverage", "pursuit", "box"]


@pytest.mark.parametrize(
    ("task", "view", "n"),
    [(t, "student", 3) for t in TASKS] + [("box", "oracle", 2), ("coverage", "oracle", 5)],
)
def test_parallel_api(url: str, task: str, view: str, n: int) -> None:
    env = codimad.parallel_env(task, url=url, view=view, n_agents=n, seed=0, horizon=40)
    try:
        parallel_api_test(env, num_cycles=100)
    finally:
        env.close()


@pytest.mark.parametrize(("view", "channels"), [("student", 4), ("oracle", 5)])
def test_observations_lie_in_their_spaces(url: str, view: str, channels: int) -> None:
    # parallel_api_test never checks that observations lie in their spaces.
    env = codimad.parallel_env("box", url=url, view=view, n_agents=2, seed=1, horizon=30)
    obs, infos = env.reset()
    assert env.agents == ["robot_0", "robot_1"] and set(infos) == set(env.agents)
    assert env.state().shape == env.state_space.shape == (1 + 4 * 2 + 6,)
    rng = np.random.default_rng(0)
    steps = 0
    while env.agents:
        for a in env.agents:
            assert obs[a].shape == (channels, 32, 32) and obs[a].dtype == np.float32
            assert env.observation_space(a).contains(obs[a])
        assert env.state_space.contains(env.state())
        actions = {a: rng.uniform(-50, 50, 2).astype(np.float32) for a in env.agents}
        obs, rew, term, trunc, info = env.step(actions)
        steps += 1
        assert len(set(rew.values())) == 1  # one team reward
        assert all(type(x) is bool for x in (*term.values(), *trunc.values()))
    assert steps <= 30 and "task_episode" in info["robot_0"]
    assert info["robot_0"]["task_episode"]["length"] == steps
    env.close()


def _run(env: Any, seed: int | None, episodes: int, rng_seed: int) -> list[Any]:
    rng = np.random.default_rng(rng_seed)
    trace: list[Any] = []
    for e in range(episodes):
        obs, infos = env.reset(seed=seed if e == 0 else None)
        trace.append(("reset", obs, infos, env.state()))
        while env.agents:
            actions = {a: rng.uniform(-60, 60, 2).astype(np.float32) for a in env.agents}
            step = env.step(actions)
            trace.append(("step", *step, env.state()))
    return trace


def _assert_equal(a: Any, b: Any, where: str) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_equal(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_equal(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
        assert a.dtype == b.dtype, where
    else:
        assert type(a) is type(b) and a == b, where


@pytest.mark.parametrize("task", TASKS)
def test_whole_episodes_are_deterministic(url: str, task: str) -> None:
    # PettingZoo 1.26's parallel_seed_test stops after one step: compare
    # every step of whole episodes instead (several, so that the seedless
    # resets after the first are covered too).
    envs = [
        codimad.parallel_env(task, url=url, view="oracle", seed=11, horizon=25) for _ in range(2)
    ]
    try:
        a = _run(envs[0], seed=None, episodes=3, rng_seed=7)
        b = _run(envs[1], seed=None, episodes=3, rng_seed=7)
        assert len(a) >= 3 * 2
        _assert_equal(a, b, task)
        # An explicit seed equals the creation seed's first episode.
        c = _run(envs[0], seed=11, episodes=1, rng_seed=7)
        _assert_equal(c, a[: len(c)], task)
        # Another seed gives another episode.
        d = _run(envs[1], seed=12, episodes=1, rng_seed=7)
        assert not np.array_equal(d[0][1]["robot_0"], a[0][1]["robot_0"])
    finally:
        for env in envs:
            env.close()


def test_task_config_keywords(url: str) -> None:
    env = codimad.parallel_env("pursuit", url=url, n_agents=4, horizon=5, capture_radius=8.0)
    assert env.spec["config"]["common"]["horizon"] == 5
    assert env.spec["config"]["task"]["capture_radius"] == 8.0
    assert len(env.possible_agents) == 4
    env.reset(seed=0)
    env.max_cycles = 3  # a client-side horizon, as parallel_api_test sets it
    for _ in range(3):
        _, _, term, trunc, _ = env.step({})
    assert env.agents == [] and all(trunc.values()) and not any(term.values())
    with pytest.raises(RuntimeError):
        env.step({})
    env.close()
    with pytest.raises(ValueError, match="unknown config key"):
        codimad.parallel_env("pursuit", url=url, box_half=3)
    with pytest.raises(ValueError):
        codimad.parallel_env("pursuit", url=url, view="god")
