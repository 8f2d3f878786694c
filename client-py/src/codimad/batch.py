"""A server session holding one batch of M envs of N robots, as numpy arrays.

:class:`RemoteBatch` is the thin, typed layer over a :class:`~codimad.transport.Transport`
that the Gymnasium and PettingZoo envs are built on; use it directly for the
fastest access (one request per batch step, no per-agent dicts).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from codimad._connect import connect
from codimad._copies import reduce_to
from codimad._types import Tensors
from codimad.packed import unpack_views
from codimad.protocol import (
    AutoresetMode,
    BatchInfo,
    ConfigOverrides,
    CreateBatch,
    EpisodeInfoDict,
    ObsEncoding,
    TaskName,
    ViewName,
)
from codimad.transport import Transport

#: The server address used when none is given: ``$CODIMAD_URL`` or the server's default.
DEFAULT_URL = "http://127.0.0.1:8765"

#: Wire views that make up each observation a policy can be given.
#: ``oracle`` is the privileged stream: oracle_local (2 channels) then
#: oracle_global (3 channels), concatenated on the channel axis.
POLICY_VIEWS: dict[str, tuple[str, ...]] = {
    "student": ("student",),
    "oracle": ("oracle_local", "oracle_global"),
}

#: Channels of each wire view (docs/observations.md).
VIEW_CHANNELS = {"oracle_local": 2, "oracle_global": 3, "student": 4}

#: Side of every observation grid.
GRID = 32

_TASK_ALIASES: dict[str, TaskName] = {
    "coverage": "coverage",
    "pursuit": "pursuit",
    "pursuit_evasion": "pursuit",
    "pursuitevasion": "pursuit",
    "box": "box",
    "box_pushing": "box",
    "boxpushing": "box",
}


def default_url() -> str:
    """``$CODIMAD_URL`` when set, else ``http://127.0.0.1:8765``."""
    return os.environ.get("CODIMAD_URL", DEFAULT_URL)


def random_seed() -> int:
    """A fresh creation seed from the OS's entropy (for ``seed=None``)."""
    return int(np.random.default_rng().integers(2**63))


def task_name(task: str) -> TaskName:
    """The server's name of ``task`` (accepts ``pursuit_evasion``, ``BoxPushing``, ...)."""
    key = task.lower().replace("-", "_")
    if key not in _TASK_ALIASES:
        raise ValueError(f"unknown task {task!r}: expected coverage, pursuit or box")
    return _TASK_ALIASES[key]


def policy_channels(view: str) -> int:
    """Channels of the per-robot observation of ``view`` (student 4, oracle 5)."""
    if view not in POLICY_VIEWS:
        raise ValueError(f"view must be 'student' or 'oracle', got {view!r}")
    return sum(VIEW_CHANNELS[v] for v in POLICY_VIEWS[view])


def velocity_channels(view: str) -> tuple[int, ...]:
    """Indices of the ego-velocity channel(s) in the observation of ``view``."""
    return (1,)  # student ch 1, oracle_local ch 1: both come first


def compose(tensors: Tensors, view: str, prefix: str = "") -> npt.NDArray[np.float32]:
    """The ``[M, N, C, 32, 32]`` observation of ``view`` out of wire tensors."""
    parts = [tensors[prefix + v] for v in POLICY_VIEWS[view]]
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-3)


@dataclass(frozen=True)
class EpisodeInfo:
    """What the server reports for an episode at the step where it ends."""

    metric: float
    """Task metric: coverage rate in %, or 100/0 for capture and box success."""
    success: bool
    """Whether the episode counts as a success."""
    collisions: int
    """Collision starts in the episode."""
    length: int
    """Steps in the episode."""
    episode_return: float
    """Sum of the team rewards of the episode."""
    terminated: bool
    """Ended by termination (True) or truncation at the horizon (False)."""

    def as_dict(self) -> EpisodeInfoDict:
        """The fields as a plain dict of Python scalars (the JSON ``final_info`` entry)."""
        return {
            "metric": self.metric,
            "success": self.success,
            "collisions": self.collisions,
            "length": self.length,
            "episode_return": self.episode_return,
            "terminated": self.terminated,
        }


@dataclass
class StepResult:
    """One batch step. Arrays have a leading M axis."""

    tensors: Tensors
    """The raw wire tensors (views, ``reward``, flags, ``final_*``)."""
    reward: npt.NDArray[np.float32]
    terminated: npt.NDArray[np.bool_]
    truncated: npt.NDArray[np.bool_]
    collisions: npt.NDArray[np.uint32]
    final_mask: npt.NDArray[np.bool_]
    """Envs whose episode ended in this step."""
    episodes: list[EpisodeInfo | None] = field(default_factory=list)
    """Per env: its episode's info where ``final_mask`` is set, else None."""


class RemoteBatch:
    """A session on a server: M envs of N robots, reset and stepped together.

    Args:
        task: ``coverage``, ``pursuit`` or ``box`` (aliases accepted).
        num_envs: M.
        url: The server's address, HTTP or zenoh (:func:`~codimad.connect`;
            default: :func:`default_url`). Ignored
            when ``transport`` is given.
        transport: An open transport to share between batches.
        n_robots: N (default: the task's, 3).
        seed: Env ``i`` starts from ``seed + i``.
        views: Wire views to render: ``student``, ``oracle_local``,
            ``oracle_global``, ``state``.
        autoreset: ``next_step``, ``same_step`` or ``disabled``.
        obs_encoding: How the grid views travel: ``f32`` (default) or
            ``packed`` (exact and about 40x smaller; decoded here to the same
            float32 bits, see :mod:`codimad.packed`). JSON bodies are f32.
        unpack: With ``packed``, decode the views (default). False hands
            out the raw ``V.codes`` / ``V.packed`` tensors instead.
        config: Overrides merged into the task's default config
            (``{"common": {...}, "task": {...}}``, see docs/tasks.md).
        token: Bearer token of the server.

    A batch pickles and copies as its address and arguments: the copy
    connects anew and creates its own session (see :mod:`codimad._copies`).

    Example:
        >>> with RemoteBatch("coverage", 4, seed=0) as b:  # doctest: +SKIP
        ...     obs = b.reset()
        ...     out = b.step(np.zeros((4, 3, 2), np.float32))
    """

    def __init__(
        self,
        task: str,
        num_envs: int,
        *,
        url: str | None = None,
        transport: Transport | None = None,
        n_robots: int | None = None,
        seed: int = 0,
        views: tuple[str, ...] | list[str] = ("student",),
        autoreset: str = "next_step",
        config: ConfigOverrides | None = None,
        token: str | None = None,
        obs_encoding: str = "f32",
        unpack: bool = True,
    ) -> None:
        self._owns_transport = transport is None
        self.transport = (
            transport if transport is not None else connect(url or default_url(), token=token)
        )
        # Views and autoreset go as given: the server refuses unknown names.
        request: CreateBatch = {
            "task": task_name(task),
            "num_envs": int(num_envs),
            "seed": int(seed),
            "views": cast(list[ViewName], list(views)),
            "autoreset": cast(AutoresetMode, autoreset),
        }
        # Left out when f32 (the default), so older servers take the request.
        if obs_encoding != "f32":
            request["obs_encoding"] = cast(ObsEncoding, obs_encoding)
        if n_robots is not None:
            request["n_robots"] = int(n_robots)
        if config:
            request["config"] = config
        self._copy_kwargs: dict[str, Any] = {
            "task": request["task"],
            "num_envs": request["num_envs"],
            "n_robots": n_robots,
            "seed": request["seed"],
            "views": tuple(views),
            "autoreset": autoreset,
            "config": config,
            "obs_encoding": obs_encoding,
            "unpack": unpack,
        }
        try:
            self.spec: BatchInfo = self.transport.create(request)
        except BaseException:
            if self._owns_transport:
                self.transport.close()
            raise
        self.session_id: str = self.spec["session_id"]
        self.num_envs: int = int(self.spec["num_envs"])
        self.n_robots: int = int(self.spec["n_robots"])
        self.state_dim: int = int(self.spec["state_dim"])
        self.max_speed: float = float(self.spec["action_space"]["high"])
        self.horizon: int = int(self.spec["config"]["common"]["horizon"])
        self.views: tuple[str, ...] = tuple(v["name"] for v in self.spec["views"])
        self.autoreset: str = str(self.spec["autoreset"])
        self.obs_encoding: str = str(self.spec.get("obs_encoding", "f32"))
        self._unpack = unpack and self.obs_encoding == "packed"
        self._closed = False

    def __reduce__(self) -> tuple[Any, ...]:
        return reduce_to(type(self), self.transport, self._copy_kwargs)

    def reset(
        self,
        seeds: npt.ArrayLike | None = None,
        mask: npt.ArrayLike | None = None,
    ) -> Tensors:
        """Resets the envs marked in ``mask`` (all when None).

        Args:
            seeds: ``[M]`` new seeds; None lets each env draw its own.
            mask: ``[M]`` booleans; envs outside it keep their state.

        Returns:
            The observation tensors of the whole batch, one per view.
        """
        s = None if seeds is None else np.asarray(seeds, dtype=np.uint64).reshape(self.num_envs)
        k = None if mask is None else np.asarray(mask, dtype=np.bool_).reshape(self.num_envs)
        t = self.transport.reset(self.session_id, s, k)
        return unpack_views(t) if self._unpack else t

    def step(self, actions: npt.ArrayLike) -> StepResult:
        """Steps every env with ``[M, N, 2]`` velocity commands."""
        a = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, self.n_robots, 2)
        t = self.transport.step(self.session_id, a)
        if self._unpack:
            t = unpack_views(t)
        final_mask = t["final_mask"].astype(bool)
        episodes: list[EpisodeInfo | None] = [None] * self.num_envs
        for e in np.flatnonzero(final_mask):
            episodes[e] = EpisodeInfo(
                metric=float(t["final_metric"][e]),
                success=bool(t["final_success"][e]),
                collisions=int(t["final_collisions"][e]),
                length=int(t["final_length"][e]),
                episode_return=float(t["final_return"][e]),
                terminated=bool(t["final_terminated"][e]),
            )
        return StepResult(
            tensors=t,
            reward=t["reward"],
            terminated=t["terminated"].astype(bool),
            truncated=t["truncated"].astype(bool),
            collisions=t["collisions"],
            final_mask=final_mask,
            episodes=episodes,
        )

    def close(self) -> None:
        """Closes the session (and the transport, if this batch opened it)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.transport.close_session(self.session_id)
        finally:
            if self._owns_transport:
                self.transport.close()

    def __enter__(self) -> RemoteBatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        # Best effort: a forgotten batch should not hold a server slot until
        # the idle TTL. Never raise from a finaliser.
        try:
            if not getattr(self, "_closed", True):
                self.close()
        except Exception:
            pass
