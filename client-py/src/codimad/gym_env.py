"""Gymnasium access: a team-level ``Env`` and a ``VectorEnv`` over one server batch."""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium.vector import AutoresetMode, VectorEnv

from codimad._config import build_config
from codimad._connect import connect
from codimad._copies import reduce_to
from codimad.batch import (
    POLICY_VIEWS,
    RemoteBatch,
    StepResult,
    compose,
    default_url,
    random_seed,
    task_name,
)
from codimad.spaces import batched, state_space, team_action_space, team_observation_space
from codimad.transport import Transport

_MODES = {
    "next_step": AutoresetMode.NEXT_STEP,
    "same_step": AutoresetMode.SAME_STEP,
    "disabled": AutoresetMode.DISABLED,
}
_WIRE_MODE = {v: k for k, v in _MODES.items()}

SpaceF32 = gym.Space[npt.NDArray[np.float32]]

_EPISODE_KEYS = ("metric", "success", "collisions", "length", "episode_return", "terminated")


def _open(
    task: str,
    num_envs: int,
    *,
    url: str | None,
    transport: Transport | None,
    token: str | None,
    view: str,
    n_robots: int | None,
    seed: int | None,
    autoreset: str,
    task_config: dict[str, Any],
    obs_encoding: str = "f32",
) -> tuple[RemoteBatch, Transport, bool]:
    if view not in POLICY_VIEWS:
        raise ValueError(f"view must be 'student' or 'oracle', got {view!r}")
    owns = transport is None
    t = transport if transport is not None else connect(url or default_url(), token=token)
    try:
        name = task_name(task)
        batch = RemoteBatch(
            name,
            num_envs,
            transport=t,
            n_robots=n_robots,
            seed=random_seed() if seed is None else seed,
            views=(*POLICY_VIEWS[view], "state"),
            autoreset=autoreset,
            config=build_config(t, name, task_config),
            obs_encoding=obs_encoding,
        )
    except BaseException:
        if owns:
            t.close()
        raise
    return batch, t, owns


class CodimadTeamEnv(gym.Env[npt.NDArray[np.float32], npt.NDArray[np.float32]]):
    """One env as one team agent: joint observation ``[N, C, 32, 32]``, joint action ``[N, 2]``.

    The reward is the team reward; ``terminated`` means the task was done,
    ``truncated`` that the horizon was reached. ``info`` holds the step's
    ``collisions`` and, at the end of an episode, ``episode`` (metric,
    success, collisions, length, episode_return, terminated).
    :meth:`state` is the privileged global state.

    Registered as ``codimad/Coverage-v0``, ``codimad/PursuitEvasion-v0`` and
    ``codimad/BoxPushing-v0``::

        import gymnasium as gym, codimad
        env = gym.make("codimad/Coverage-v0", url="http://127.0.0.1:8765")

    The env pickles and copies: a copy connects to the same server with the
    same transport options and opens its own session (see
    :class:`~codimad.pettingzoo_env.CodimadParallelEnv`).

    Args:
        task: ``coverage``, ``pursuit`` or ``box``.
        url: Server address, HTTP or zenoh (see :func:`codimad.connect`); default
            ``$CODIMAD_URL`` or ``http://127.0.0.1:8765``.
        view: ``student`` (4 channels per robot) or ``oracle`` (5: local then global).
        n_robots: N.
        transport: An open transport to use instead of ``url``.
        token: Bearer token of the server.
        render_mode: Must be None (no rendering over the wire).
        unit_actions: Actions in ``[-1, 1]``, scaled by the task's
            ``max_speed`` before sending (default: arena units,
            ``[-max_speed, max_speed]``).
        obs_encoding: ``f32`` (default) or ``packed``: the views travel
            exactly and about 40x smaller, and arrive as the same float32.
        **task_config: Config overrides by name (``horizon=300``, ``capture_radius=8``).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        task: str,
        *,
        url: str | None = None,
        view: str = "student",
        n_robots: int = 3,
        transport: Transport | None = None,
        token: str | None = None,
        render_mode: str | None = None,
        unit_actions: bool = False,
        obs_encoding: str = "f32",
        **task_config: Any,
    ) -> None:
        if render_mode is not None:
            raise ValueError("CodimadTeamEnv does not render")
        self.render_mode = render_mode
        self.view = view
        self.unit_actions = bool(unit_actions)
        self._copy_kwargs: dict[str, Any] = {
            "task": task,
            "view": view,
            "n_robots": n_robots,
            "unit_actions": self.unit_actions,
            "obs_encoding": obs_encoding,
            **task_config,
        }
        self._batch, self._transport, self._owns_transport = _open(
            task,
            1,
            url=url,
            transport=transport,
            token=token,
            view=view,
            n_robots=n_robots,
            seed=None,
            autoreset="disabled",
            task_config=task_config,
            obs_encoding=obs_encoding,
        )
        n = self._batch.n_robots
        # Box is a Space of float32 arrays; gymnasium's stubs type Box's
        # dtype loosely, hence the casts.
        self.observation_space = cast(SpaceF32, team_observation_space(view, n))
        self.action_space = cast(
            SpaceF32, team_action_space(self._batch.max_speed, n, self.unit_actions)
        )
        self.state_space = state_space(task_name(task), n, self._batch.state_dim)
        self._state: npt.NDArray[np.float32] = np.zeros(self._batch.state_dim, dtype=np.float32)

    @property
    def session_id(self) -> str:
        """The id of this env's server session (each copy has its own)."""
        return self._batch.session_id

    def __reduce__(self) -> tuple[Any, ...]:
        # A copy reconnects and opens its own session (codimad._copies);
        # gym.make's spec goes along.
        state = {"spec": self.__dict__["spec"]} if "spec" in self.__dict__ else None
        return reduce_to(type(self), self._transport, self._copy_kwargs, state)

    def _obs(self, tensors: dict[str, npt.NDArray[Any]]) -> npt.NDArray[np.float32]:
        self._state = np.array(tensors["state"][0], dtype=np.float32)
        return np.array(compose(tensors, self.view)[0], dtype=np.float32)

    def state(self) -> npt.NDArray[np.float32]:
        """The privileged global state ``[S]`` of the current step."""
        out: npt.NDArray[np.float32] = self._state.copy()
        return out

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """Starts an episode: from ``seed``, or from the env's own seed sequence."""
        super().reset(seed=seed)
        tensors = self._batch.reset(None if seed is None else [seed])
        return self._obs(tensors), {}

    def step(
        self, action: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Applies the joint ``[N, 2]`` velocity command for one step (0.1 s)."""
        a = np.asarray(action, dtype=np.float32)[None]
        if self.unit_actions:
            a = a * self._batch.max_speed
        out = self._batch.step(a)
        info: dict[str, Any] = {"collisions": int(out.collisions[0])}
        if out.episodes[0] is not None:
            info["task_episode"] = out.episodes[0].as_dict()
        return (
            self._obs(out.tensors),
            float(out.reward[0]),
            bool(out.terminated[0]),
            bool(out.truncated[0]),
            info,
        )

    def close(self) -> None:
        """Closes the server session."""
        if hasattr(self, "_batch"):
            self._batch.close()
            if self._owns_transport:
                self._transport.close()


class CodimadVectorEnv(VectorEnv[npt.NDArray[np.float32], npt.NDArray[np.float32], Any]):
    """M team envs in one server batch: one HTTP request per step of all M.

    Observations are ``[M, N, C, 32, 32]``, actions ``[M, N, 2]``. Autoreset
    is done by the server, in the mode given (``metadata["autoreset_mode"]``):

    - ``NextStep``: the step after an episode ends resets that env (its action
      is ignored) and returns reward 0 and both flags false.
    - ``SameStep``: the ending step returns the reset observation; the last
      observation of the episode is in ``infos["final_obs"]`` (object array,
      None where no episode ended, mask ``infos["_final_obs"]``) and its
      info in ``infos["final_info"]``.
    - ``Disabled``: reset ended envs with ``reset(options={"reset_mask": ...})``;
      stepping an ended env raises ``ServerError("needs_reset")``.

    ``infos["collisions"]`` holds every step's collision starts; at the end
    of an episode ``infos["task_episode"]`` (NextStep, Disabled) or
    ``infos["final_info"]["task_episode"]`` (SameStep; not ``"episode"``, which
    Gymnasium's ``RecordEpisodeStatistics`` writes) holds its metric, success,
    collisions, length, episode_return and terminated, masked by
    ``_task_episode``. :meth:`state` gives the ``[M, S]`` global state.

    It pickles and copies like :class:`CodimadTeamEnv`: a copy opens its own
    session of M envs; one created with ``seed=None`` draws a seed of its own.

    Args:
        task: ``coverage``, ``pursuit`` or ``box``.
        num_envs: M.
        url: Server address, HTTP or zenoh (see :func:`codimad.connect`).
        view: ``student`` or ``oracle``.
        n_robots: N.
        autoreset_mode: An ``AutoresetMode`` or ``"next_step"``, ``"same_step"``, ``"disabled"``.
        seed: Creation seed (env ``i`` starts from ``seed + i``); random when None.
        transport: An open transport to use instead of ``url``.
        token: Bearer token of the server.
        unit_actions: Actions in ``[-1, 1]``, scaled by the task's ``max_speed``
            before sending (default: arena units).
        obs_encoding: ``f32`` (default) or ``packed``: the views travel
            exactly and about 40x smaller, and arrive as the same float32.
        **task_config: Config overrides by name.
    """

    def __init__(
        self,
        task: str,
        num_envs: int,
        *,
        url: str | None = None,
        view: str = "student",
        n_robots: int = 3,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        seed: int | None = None,
        transport: Transport | None = None,
        token: str | None = None,
        unit_actions: bool = False,
        obs_encoding: str = "f32",
        **task_config: Any,
    ) -> None:
        mode = _MODES[autoreset_mode] if isinstance(autoreset_mode, str) else autoreset_mode
        self.metadata = {"autoreset_mode": mode, "render_modes": []}
        self.render_mode = None
        self.view = view
        self.unit_actions = bool(unit_actions)
        self._copy_kwargs: dict[str, Any] = {
            "task": task,
            "num_envs": num_envs,
            "view": view,
            "n_robots": n_robots,
            "autoreset_mode": _WIRE_MODE[mode],
            "seed": seed,
            "unit_actions": self.unit_actions,
            "obs_encoding": obs_encoding,
            **task_config,
        }
        self._batch, self._transport, self._owns_transport = _open(
            task,
            num_envs,
            url=url,
            transport=transport,
            token=token,
            view=view,
            n_robots=n_robots,
            seed=seed,
            autoreset=_WIRE_MODE[mode],
            task_config=task_config,
            obs_encoding=obs_encoding,
        )
        self.num_envs = self._batch.num_envs
        n = self._batch.n_robots
        self.single_observation_space = team_observation_space(view, n)
        self.single_action_space = team_action_space(self._batch.max_speed, n, self.unit_actions)
        self.observation_space = batched(self.single_observation_space, self.num_envs)
        self.action_space = batched(self.single_action_space, self.num_envs)
        self.single_state_space = state_space(task_name(task), n, self._batch.state_dim)
        shape = (self.num_envs, self._batch.state_dim)
        self._state: npt.NDArray[np.float32] = np.zeros(shape, dtype=np.float32)

    @property
    def batch(self) -> RemoteBatch:
        """The underlying server session."""
        return self._batch

    @property
    def session_id(self) -> str:
        """The id of this env's server session (each copy has its own)."""
        return self._batch.session_id

    def __reduce__(self) -> tuple[Any, ...]:
        # A copy reconnects and opens its own session (codimad._copies).
        return reduce_to(type(self), self._transport, self._copy_kwargs)

    def state(self) -> npt.NDArray[np.float32]:
        """The ``[M, S]`` privileged global state of the current step."""
        out: npt.NDArray[np.float32] = self._state.copy()
        return out

    def _obs(self, tensors: dict[str, npt.NDArray[Any]]) -> npt.NDArray[np.float32]:
        self._state = np.array(tensors["state"], dtype=np.float32)
        obs = compose(tensors, self.view)
        # The wire buffer is read-only; hand out an array the caller may write.
        return obs if obs.flags.writeable else obs.copy()

    def reset(
        self,
        *,
        seed: int | list[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """Resets all envs, or those in ``options["reset_mask"]``.

        Args:
            seed: An int (env ``i`` gets ``seed + i``), a list of M seeds, or
                None (each env draws its next seed from its own generator).
            options: ``{"reset_mask": bool array [M]}`` to reset only some envs.

        Returns:
            The observations of all M envs (envs outside the mask keep theirs) and ``{}``.
        """
        if isinstance(seed, int):
            super().reset(seed=seed)
            seeds: npt.NDArray[np.uint64] | None = seed + np.arange(self.num_envs, dtype=np.uint64)
        elif seed is not None:
            seeds = np.asarray(seed, dtype=np.uint64)
            if seeds.shape != (self.num_envs,):
                raise ValueError(f"expected {self.num_envs} seeds, got {len(seed)}")
        else:
            seeds = None
        mask = None
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=np.bool_)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must have shape ({self.num_envs},)")
        return self._obs(self._batch.reset(seeds, mask)), {}

    def step(
        self, actions: npt.ArrayLike
    ) -> tuple[
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.bool_],
        npt.NDArray[np.bool_],
        dict[str, Any],
    ]:
        """Steps all M envs with ``[M, N, 2]`` actions in one request."""
        if self.unit_actions:
            actions = np.asarray(actions, dtype=np.float32) * self._batch.max_speed
        out = self._batch.step(actions)
        obs = self._obs(out.tensors)
        infos: dict[str, Any] = {
            "collisions": out.collisions,
            "_collisions": np.ones(self.num_envs, dtype=np.bool_),
        }
        if out.final_mask.any():
            episode = self._episode_info(out)
            if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP:
                final_obs = np.full(self.num_envs, None, dtype=object)
                last = compose(out.tensors, self.view, prefix="final_")
                for e in np.flatnonzero(out.final_mask):
                    final_obs[e] = np.array(last[e])
                infos["final_obs"] = final_obs
                infos["_final_obs"] = out.final_mask.copy()
                infos["final_info"] = {
                    "task_episode": episode,
                    "_task_episode": out.final_mask.copy(),
                }
                infos["_final_info"] = out.final_mask.copy()
            else:
                infos["task_episode"] = episode
                infos["_task_episode"] = out.final_mask.copy()
        return obs, out.reward, out.terminated, out.truncated, infos

    def _episode_info(self, out: StepResult) -> dict[str, npt.NDArray[Any]]:
        t = out.tensors
        cols = {
            "metric": t["final_metric"],
            "success": t["final_success"].astype(bool),
            "collisions": t["final_collisions"],
            "length": t["final_length"],
            "episode_return": t["final_return"],
            "terminated": t["final_terminated"].astype(bool),
        }
        info: dict[str, npt.NDArray[Any]] = {}
        for k in _EPISODE_KEYS:
            info[k] = cols[k]
            info["_" + k] = out.final_mask.copy()
        return info

    def close_extras(self, **kwargs: Any) -> None:
        """Closes the server session."""
        if hasattr(self, "_batch"):
            self._batch.close()
            if self._owns_transport:
                self._transport.close()
