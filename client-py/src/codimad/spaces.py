"""Gymnasium spaces of the observations, global state and actions.

Every bound is finite: the ranges of docs/observations.md, with room for the
velocities that contacts push past ``max_speed`` (:data:`MAX_SPEED_RATIO`).
Observations are never clipped. The spaces print compactly, e.g.
``Box(0.0 (ch 1: -2.828427), 1.0 (ch 1: 2.828427), (4, 32, 32), float32)``,
instead of dumping their bound arrays: Gymnasium's ``Box`` prints the
``low_repr`` / ``high_repr`` it keeps, which are set here for bounds that are
not uniform.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from codimad.batch import GRID, policy_channels, velocity_channels

#: The most a body's speed may exceed ``max_speed`` by, as the spaces assume:
#: ``|v| <= 2 max_speed``. The server clips the *commanded* speed to
#: ``max_speed``, but the velocity it reports is the body's after the contact
#: solver, which nothing clips: with full-speed random actions about 0.1 % of
#: robot-steps exceed 1.01 ``max_speed`` (up to 1.22), and eight robots
#: driven into one another reached 1.52 (measured with this server on every task).
#: The nominal ranges of docs/observations.md (ego-velocity in (-sqrt 2,
#: sqrt 2), ``state`` velocities in about [-1.01, 1.01]) assume
#: ``|v| <= max_speed`` and are exceeded then.
MAX_SPEED_RATIO = 2.0

#: Bound of the ego-velocity channel (student ch 1, oracle_local ch 1):
#: ``|f(u, w)| = |vx u + vy w| / max_speed < sqrt 2 |v| / max_speed``,
#: so ``2 sqrt 2`` (float32).
VELOCITY_FIELD_BOUND = float(np.float32(MAX_SPEED_RATIO * np.sqrt(2.0)))

#: Bound of the velocity entries of ``state`` (``v / max_speed``; the
#: evader's ``v / v_e`` and the box's stay within [-1, 1]).
STATE_VELOCITY_BOUND = MAX_SPEED_RATIO

# Length of the task part of `state`, and the offsets of its velocity
# entries in it (docs/observations.md, "Global state").
_STATE_TASK_PART: dict[str, tuple[int, tuple[int, ...]]] = {
    "coverage": (65, ()),
    "pursuit": (4, (2, 3)),
    "box": (6, (2, 3)),
}


def _compact(box: spaces.Box, low: str, high: str) -> spaces.Box:
    """``box``, printing ``low`` and ``high`` instead of its bound arrays."""
    box.low_repr = low
    box.high_repr = high
    return box


def robot_observation_space(view: str) -> spaces.Box:
    """The ``[C, 32, 32]`` float32 observation of one robot in ``view``.

    The ego-velocity channel (ch 1 of both views) lies in
    [-:data:`VELOCITY_FIELD_BOUND`, :data:`VELOCITY_FIELD_BOUND`] (2 sqrt 2,
    see :data:`MAX_SPEED_RATIO`), every other channel (occupancy, teammates,
    heat maps, task state) in [0, 1].
    """
    c = policy_channels(view)
    low = np.zeros((c, GRID, GRID), dtype=np.float32)
    high = np.ones((c, GRID, GRID), dtype=np.float32)
    chans = velocity_channels(view)
    for ch in chans:
        low[ch] = -VELOCITY_FIELD_BOUND
        high[ch] = VELOCITY_FIELD_BOUND
    box = spaces.Box(low=low, high=high, dtype=np.float32)
    at = ", ".join(str(ch) for ch in chans)
    b = np.float32(VELOCITY_FIELD_BOUND)
    return _compact(box, f"0.0 (ch {at}: {-b!s})", f"1.0 (ch {at}: {b!s})")


def state_space(task: str, n_robots: int, state_dim: int) -> spaces.Box:
    """The global state vector of the centralised critic (docs/observations.md).

    Time, positions, the coverage shares and the goal lie in [0, 1]; the
    velocity entries (robots', the evader's, the box's) in
    [-:data:`STATE_VELOCITY_BOUND`, :data:`STATE_VELOCITY_BOUND`]. A layout
    this client does not know (a newer server) gets that wider bound on
    every entry. The bounds are the documented ranges; observations are
    never clipped (they stay the server's values, bit for bit).
    """
    v = STATE_VELOCITY_BOUND
    robots = 1 + 4 * n_robots
    part, offsets = _STATE_TASK_PART.get(task, (-1, ()))
    if state_dim != robots + part:
        return spaces.Box(-v, v, shape=(state_dim,), dtype=np.float32)
    low = np.zeros(state_dim, dtype=np.float32)
    high = np.ones(state_dim, dtype=np.float32)
    vel = [1 + 4 * i + k for i in range(n_robots) for k in (2, 3)]
    vel += [robots + k for k in offsets]
    low[vel] = -v
    high[vel] = v
    box = spaces.Box(low=low, high=high, dtype=np.float32)
    return _compact(box, f"0.0 (velocities: {-v})", f"1.0 (velocities: {v})")


def robot_action_space(max_speed: float, unit_actions: bool = False) -> spaces.Box:
    """One robot's ``(vx, vy)`` command; the server clips its norm to ``max_speed``.

    In arena units, ``[-max_speed, max_speed]``, or in ``[-1, 1]`` with
    ``unit_actions`` (the env multiplies by ``max_speed`` before sending).
    """
    bound = 1.0 if unit_actions else max_speed
    return spaces.Box(-bound, bound, shape=(2,), dtype=np.float32)


def team_observation_space(view: str, n_robots: int) -> spaces.Box:
    """The joint ``[N, C, 32, 32]`` observation of a team."""
    return batched(robot_observation_space(view), n_robots)


def team_action_space(max_speed: float, n_robots: int, unit_actions: bool = False) -> spaces.Box:
    """The joint ``[N, 2]`` command of a team (see :func:`robot_action_space`)."""
    return batched(robot_action_space(max_speed, unit_actions), n_robots)


def batched(space: spaces.Box, n: int) -> spaces.Box:
    """``n`` copies of ``space`` stacked on a new first axis, printing as compactly."""
    out = cast(spaces.Box, batch_space(space, n))  # a Box for a Box
    if space.low_repr is not None and space.high_repr is not None:
        _compact(out, space.low_repr, space.high_repr)
    return out
