"""Gymnasium spaces of the observations, global state and actions."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from codimad.batch import GRID, policy_channels, velocity_channels


def robot_observation_space(view: str) -> spaces.Box:
    """The ``[C, 32, 32]`` float32 observation of one robot in ``view``.

    Occupancy, teammate, heat-map and task channels lie in [0, 1]. The
    ego-velocity channel is left unbounded: it is built from the robot's
    physical velocity after the contact solver, which a push can make
    faster than ``max_speed``, so the nominal (-sqrt 2, sqrt 2) is not a
    bound the server guarantees.
    """
    c = policy_channels(view)
    low = np.zeros((c, GRID, GRID), dtype=np.float32)
    high = np.ones((c, GRID, GRID), dtype=np.float32)
    for ch in velocity_channels(view):
        low[ch] = -np.inf
        high[ch] = np.inf
    return spaces.Box(low=low, high=high, dtype=np.float32)


def state_space(state_dim: int) -> spaces.Box:
    """The global state vector of the centralised critic (docs/observations.md)."""
    return spaces.Box(-np.inf, np.inf, shape=(state_dim,), dtype=np.float32)


def robot_action_space(max_speed: float) -> spaces.Box:
    """One robot's ``(vx, vy)`` command; the server clips its norm to ``max_speed``."""
    return spaces.Box(-max_speed, max_speed, shape=(2,), dtype=np.float32)


def team_observation_space(view: str, n_robots: int) -> spaces.Box:
    """The joint ``[N, C, 32, 32]`` observation of a team."""
    one = robot_observation_space(view)
    return spaces.Box(
        low=np.broadcast_to(one.low, (n_robots, *one.shape)).copy(),
        high=np.broadcast_to(one.high, (n_robots, *one.shape)).copy(),
        dtype=np.float32,
    )


def team_action_space(max_speed: float, n_robots: int) -> spaces.Box:
    """The joint ``[N, 2]`` command of a team."""
    return spaces.Box(-max_speed, max_speed, shape=(n_robots, 2), dtype=np.float32)
