"""The JSON messages of the protocol, as :class:`typing.TypedDict` types.

One type per JSON object the server sends or accepts (docs/protocol.md, the
OpenAPI document served at ``/v1/openapi.json`` and the Rust wire types of
``proto/src/wire.rs``): what :class:`~codimad.transport.Transport` returns
from ``server_info()``, ``tasks()``, ``create()`` and ``session_info()``, the
``CreateBatch`` request it takes, and the JSON reset/step bodies.

They are plain dicts at run time; the types only tell a type checker which
keys exist and what their values are. tests/test_protocol.py checks them
against what a live server answers and against its OpenAPI document, so a
change on either side fails a test.

Keys the server may omit, or a request may leave out, live in a
``total=False`` class on top of the required ones (the form of
``NotRequired`` that Python 3.10 understands without ``typing_extensions``).
"""

from __future__ import annotations

from typing import Any, Literal, TypedDict

__all__ = [
    "AutoresetMode",
    "BatchInfo",
    "BoxParams",
    "BoxSpace",
    "CommonConfig",
    "ConfigOverrides",
    "CoverageParams",
    "CreateBatch",
    "DType",
    "EnvConfig",
    "EpisodeInfoDict",
    "JsonResetAnswer",
    "JsonStepAnswer",
    "JsonTensor",
    "LimitsInfo",
    "MetricName",
    "PursuitParams",
    "PushNormal",
    "ServerInfo",
    "TaskInfo",
    "TaskName",
    "TaskParams",
    "TaskRequestName",
    "TasksAnswer",
    "ViewName",
    "ViewSpec",
]

# ---------------------------------------------------------------- names

#: A task's wire name (``TaskKind::name``). Requests may use it only: the
#: client turns aliases into it (:func:`codimad.batch.task_name`).
TaskName = Literal["coverage", "pursuit", "box"]

#: Every task name the server accepts in ``CreateBatch.task``: the wire
#: names and their aliases (the OpenAPI enum).
TaskRequestName = Literal[
    "coverage",
    "pursuit",
    "box",
    "pursuit_evasion",
    "pursuit-evasion",
    "box_pushing",
    "box-pushing",
]

#: The name of a task's episode metric (``TaskInfo.metric``).
MetricName = Literal["coverage_rate", "capture_rate", "success_rate"]

#: An observation view (docs/observations.md).
ViewName = Literal["oracle_local", "oracle_global", "student", "state"]

#: What happens when an episode of a batch ends (see docs/protocol.md, "Autoreset").
AutoresetMode = Literal["next_step", "same_step", "disabled"]
#: How a session's grid views travel in safetensors bodies.
ObsEncoding = Literal["f32", "packed"]

#: The element type of every observation and action: always ``f32``.
DType = Literal["f32"]

#: How a robot touching the box pushes it (``BoxParams.push_normal``).
PushNormal = Literal["centre", "face", "centre_face"]

# ---------------------------------------------------------------- spaces


class ViewSpec(TypedDict):
    """Shape and dtype of one observation view."""

    name: ViewName
    shape: list[int]
    """``[M, N, C, 32, 32]`` for grids, ``[M, S]`` for ``state`` (no M in ``TaskInfo``)."""
    dtype: DType


class BoxSpace(TypedDict):
    """A box space ``[low, high]^shape``."""

    low: float
    high: float
    shape: list[int]
    dtype: DType


# ---------------------------------------------------------------- config


class CommonConfig(TypedDict):
    """``config.common``: arena, robots, obstacles and sensors (docs/tasks.md)."""

    arena_size: float
    n_robots: int
    horizon: int
    dt: float
    substeps: int
    robot_radius: float
    robot_mass: float
    max_speed: float
    obstacles_min: int
    obstacles_max: int
    obstacle_half_min: float
    obstacle_half_max: float
    spawn_clearance: float
    lidar_range: float
    sensing_radius: float
    collision_penalty: float
    contact_tolerance: float
    proximity_penalty: float
    proximity_margin: float


class CoverageParams(TypedDict):
    """``config.task`` of the coverage task."""

    kind: Literal["coverage"]
    cell_size: float
    coverage_radius: float
    reward_per_cell: float
    completion_fraction: float
    completion_bonus: float
    success_fraction: float


class PursuitParams(TypedDict):
    """``config.task`` of the pursuit-evasion task."""

    kind: Literal["pursuit"]
    evader_radius: float
    evader_speed_ratio: float
    capture_radius: float
    evader_sense_range: float
    pursuer_gain: float
    wall_range: float
    wall_gain: float
    swirl: float
    field_saturation: float
    spawn_distance: float
    capture_bonus: float
    shaping_coef: float


class BoxParams(TypedDict):
    """``config.task`` of the box-pushing task."""

    kind: Literal["box"]
    box_half: float
    friction_ratio: float
    box_mobility: float
    goal_radius: float
    goal_distance_min: float
    goal_distance_max: float
    box_wall_margin: float
    progress_coef: float
    contact_bonus: float
    approach_coef: float
    slot_coef: float
    press_coef: float
    push_normal: PushNormal
    success_bonus: float


#: ``config.task``: the parameters of one task, told apart by ``kind``.
TaskParams = CoverageParams | PursuitParams | BoxParams


class EnvConfig(TypedDict):
    """The full, validated config of an env, as the server reports it."""

    common: CommonConfig
    task: TaskParams


#: A ``config`` override of a create request: any subset of an
#: :class:`EnvConfig` (``{"common": {...}, "task": {...}}``), merged key by key
#: into the task's defaults by the server.
ConfigOverrides = dict[str, Any]

# ---------------------------------------------------------------- routes


class LimitsInfo(TypedDict):
    """``ServerInfo.limits``: the server's limits in force."""

    max_envs_per_batch: int
    max_sessions: int
    max_body_bytes: int
    idle_ttl_s: int
    request_timeout_s: int


class ServerInfo(TypedDict):
    """Answer of ``GET /v1/info`` (zenoh key ``info``)."""

    name: Literal["codimad"]
    version: str
    protocol: int
    server_id: str
    tasks: list[TaskName]
    sessions: int
    uptime_s: int
    limits: LimitsInfo
    formats: list[str]
    """Body encodings understood, as media types."""


class TaskInfo(TypedDict):
    """One entry of ``GET /v1/tasks``, with the task's default config (N = 3)."""

    name: TaskName
    metric: MetricName
    action_space: BoxSpace
    """Per robot: ``[-max_speed, max_speed]^2``."""
    views: list[ViewSpec]
    """Every view, per env (no M axis)."""
    default_config: EnvConfig


class TasksAnswer(TypedDict):
    """Answer of ``GET /v1/tasks`` (zenoh key ``tasks``)."""

    tasks: list[TaskInfo]


class _CreateBatchRequired(TypedDict):
    task: TaskRequestName
    num_envs: int


class CreateBatch(_CreateBatchRequired, total=False):
    """Body of ``POST /v1/sessions`` (zenoh key ``create``).

    ``task`` and ``num_envs`` are required; the server fills in the others
    (``n_robots`` and ``config``: the task's defaults, ``seed`` 0, ``views``
    ``["student"]``, ``autoreset`` ``next_step``) and refuses unknown keys.
    """

    config: ConfigOverrides | None
    n_robots: int | None
    seed: int
    views: list[ViewName]
    autoreset: AutoresetMode
    obs_encoding: ObsEncoding


class BatchInfo(TypedDict):
    """Answer of ``POST /v1/sessions`` and ``GET /v1/sessions/{id}``."""

    session_id: str
    task: TaskName
    num_envs: int
    n_robots: int
    state_dim: int
    autoreset: AutoresetMode
    action_space: BoxSpace
    """A whole step's: ``[M, N, 2]`` in ``[-max_speed, max_speed]``."""
    views: list[ViewSpec]
    config: EnvConfig
    seed: int
    obs_encoding: ObsEncoding


# ---------------------------------------------------------------- JSON bodies


class EpisodeInfoDict(TypedDict):
    """The summary of an episode at its last step (``final_info`` entries)."""

    metric: float
    success: bool
    collisions: int
    length: int
    episode_return: float
    terminated: bool


class JsonTensor(TypedDict):
    """A dense f32 array in a JSON reset/step body."""

    shape: list[int]
    data: list[float]


class JsonResetAnswer(TypedDict):
    """A reset answer in JSON: observations by view name."""

    obs: dict[str, JsonTensor]


class JsonStepAnswer(TypedDict):
    """A step answer in JSON (``final_obs`` is empty unless ``same_step`` ended an episode)."""

    obs: dict[str, JsonTensor]
    reward: list[float]
    terminated: list[bool]
    truncated: list[bool]
    collisions: list[int]
    final_info: list[EpisodeInfoDict | None]
    final_obs: dict[str, JsonTensor]
