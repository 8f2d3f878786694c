"""Spaces: finite documented bounds, compact printing, unit actions, checkers without warnings."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

import codimad
from codimad.gym_env import CodimadVectorEnv
from codimad.spaces import (
    STATE_VELOCITY_BOUND,
    VELOCITY_FIELD_BOUND,
    robot_observation_space,
    state_space,
    team_observation_space,
)

SQRT2 = float(np.sqrt(2.0))


@pytest.mark.parametrize(("view", "channels"), [("student", 4), ("oracle", 5)])
def test_observation_bounds(view: str, channels: int) -> None:
    box = robot_observation_space(view)
    assert box.shape == (channels, 32, 32) and box.is_bounded()
    assert np.float32(2 * SQRT2) == VELOCITY_FIELD_BOUND
    np.testing.assert_array_equal(box.low[1], -VELOCITY_FIELD_BOUND)  # ego-velocity
    np.testing.assert_array_equal(box.high[1], VELOCITY_FIELD_BOUND)
    others = [c for c in range(channels) if c != 1]
    assert (box.low[others] == 0).all() and (box.high[others] == 1).all()


@pytest.mark.parametrize(
    ("task", "dim", "velocities"),
    [
        ("coverage", 78, [3, 4, 7, 8, 11, 12]),
        ("pursuit", 17, [3, 4, 7, 8, 11, 12, 15, 16]),
        ("box", 19, [3, 4, 7, 8, 11, 12, 15, 16]),
    ],
)
def test_state_bounds(task: str, dim: int, velocities: list[int]) -> None:
    # docs/observations.md, "Global state": t/horizon, then x, y, vx, vy per
    # robot, then the task part (evader or box: x, y, vx, vy).
    box = state_space(task, 3, dim)
    vel = np.zeros(dim, dtype=bool)
    vel[velocities] = True
    assert (box.low[vel] == -STATE_VELOCITY_BOUND).all()
    assert (box.high[vel] == STATE_VELOCITY_BOUND).all()
    assert (box.low[~vel] == 0).all() and (box.high[~vel] == 1).all()
    # An unknown layout still gets finite bounds.
    other = state_space(task, 3, dim + 1)
    assert other.is_bounded() and other.shape == (dim + 1,)


def test_spaces_print_compactly(server_url: str) -> None:
    v = CodimadVectorEnv("box", 2, url=server_url, seed=0, view="oracle")
    p = codimad.parallel_env("pursuit", url=server_url, seed=0, unit_actions=True)
    try:
        spaces = [
            v.single_observation_space,
            v.observation_space,
            v.single_state_space,
            v.action_space,
            p.observation_space("robot_0"),
            p.state_space,
            p.action_space("robot_0"),
            team_observation_space("student", 8),
        ]
        for s in spaces:
            text = repr(s)
            assert len(text) < 100 and "\n" not in text and "[" not in text, text
        assert repr(p.observation_space("robot_0")) == (
            "Box(0.0 (ch 1: -2.828427), 1.0 (ch 1: 2.828427), (4, 32, 32), float32)"
        )
        assert repr(p.action_space("robot_0")) == "Box(-1.0, 1.0, (2,), float32)"
        assert repr(v.observation_space).endswith("(2, 3, 5, 32, 32), float32)")
    finally:
        v.close()
        p.close()


def test_unit_actions_are_scaled_to_max_speed(url: str) -> None:
    # The same episode in unit and in arena actions: bit-equal observations.
    unit = CodimadVectorEnv("pursuit", 2, url=url, seed=3, unit_actions=True)
    arena = CodimadVectorEnv("pursuit", 2, url=url, seed=3)
    pz = codimad.parallel_env("pursuit", url=url, seed=3, unit_actions=True)
    team = gym.make("codimad/PursuitEvasion-v0", url=url, unit_actions=True)
    try:
        ms = arena.batch.max_speed
        assert ms > 1 and arena.single_action_space.high.max() == np.float32(ms)
        assert unit.single_action_space == gym.spaces.Box(-1, 1, (3, 2), np.float32)
        assert pz.action_space("robot_1") == gym.spaces.Box(-1, 1, (2,), np.float32)
        o_u, _ = unit.reset(seed=3)
        o_a, _ = arena.reset(seed=3)
        o_p, _ = pz.reset()  # from its creation seed, 3
        o_t, _ = team.reset(seed=3)
        np.testing.assert_array_equal(o_u, o_a)
        np.testing.assert_array_equal(o_p["robot_0"], o_a[0, 0])
        np.testing.assert_array_equal(o_t, o_a[0])
        rng = np.random.default_rng(0)
        for _ in range(8):
            a = rng.uniform(-1, 1, (2, 3, 2)).astype(np.float32)
            o_u, r_u, *_ = unit.step(a)
            o_a, r_a, *_ = arena.step(a * np.float32(ms))
            o_p, r_p, *_ = pz.step({f"robot_{i}": a[0, i] for i in range(3)})
            o_t, r_t, *_ = team.step(a[0])
            np.testing.assert_array_equal(o_u, o_a)
            np.testing.assert_array_equal(r_u, r_a)
            np.testing.assert_array_equal(o_p["robot_2"], o_a[0, 2])
            np.testing.assert_array_equal(o_t, o_a[0])
            assert r_p["robot_0"] == r_t == r_a[0]
    finally:
        for e in (unit, arena, pz, team):
            e.close()


def _no_warnings(fn: Any) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn()
    return [f"{w.category.__name__}: {w.message}" for w in caught]


@pytest.mark.parametrize("unit_actions", [True, False])
@pytest.mark.parametrize("env_id", ["codimad/Coverage-v0", "codimad/BoxPushing-v0"])
def test_check_env_passes_without_warnings(url: str, env_id: str, unit_actions: bool) -> None:
    def run() -> None:
        env = gym.make(env_id, url=url, horizon=20, unit_actions=unit_actions)
        try:
            # Render and close checks included: the spec comes from gym.make.
            check_env(env.unwrapped)
            env.reset(seed=1)  # through the passive checker of gym.make
            for _ in range(25):
                _, _, term, trunc, _ = env.step(env.action_space.sample())
                if term or trunc:
                    env.reset()
        finally:
            env.close()

    assert _no_warnings(run) == []


@pytest.mark.parametrize("unit_actions", [True, False])
def test_parallel_api_test_passes_without_warnings(url: str, unit_actions: bool) -> None:
    env = codimad.parallel_env(
        "box", url=url, view="oracle", seed=0, horizon=40, unit_actions=unit_actions
    )
    try:
        assert bool((env.action_space("robot_0").high == 1.0).all()) == unit_actions
        assert _no_warnings(lambda: parallel_api_test(env, num_cycles=100)) == []
    finally:
        env.close()


@pytest.mark.parametrize("task", ["coverage", "pursuit", "box"])
def test_crowded_observations_stay_in_their_spaces(server_url: str, task: str) -> None:
    # Eight robots driven at full speed into one another: contacts push bodies
    # past max_speed (measured here: up to 1.29 max_speed, and the ego-velocity
    # field to 1.55 on coverage and box), beyond the nominal ranges of
    # docs/observations.md ((-sqrt 2, sqrt 2), about [-1.01, 1.01]): the
    # spaces leave room for it (codimad.spaces.MAX_SPEED_RATIO).
    m, n = 8, 8
    v = CodimadVectorEnv(
        task, m, url=server_url, n_robots=n, seed=7, unit_actions=True, view="oracle"
    )
    try:
        obs, _ = v.reset()
        state_box, obs_box = v.single_state_space, v.single_observation_space
        pos = [1 + 4 * i + k for i in range(n) for k in (0, 1)]
        for _ in range(60):
            towards_centre = 0.5 - v.state()[:, pos].reshape(m, n, 2)
            norm = np.linalg.norm(towards_centre, axis=-1, keepdims=True)
            a = towards_centre / np.maximum(norm, 1e-6)
            obs, *_ = v.step(a.astype(np.float32))
            for e in range(m):
                assert obs_box.contains(obs[e]), (e, np.abs(obs[e][:, 1]).max())
                assert state_box.contains(v.state()[e]), v.state()[e]
    finally:
        v.close()
