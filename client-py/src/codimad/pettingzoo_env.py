"""The PettingZoo ``ParallelEnv``: one env of N robots, one agent per robot."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from pettingzoo import ParallelEnv

from codimad._config import build_config
from codimad._connect import connect
from codimad._copies import reduce_to
from codimad.batch import POLICY_VIEWS, RemoteBatch, compose, default_url, random_seed, task_name
from codimad.protocol import BatchInfo
from codimad.spaces import robot_action_space, robot_observation_space, state_space
from codimad.transport import Transport

AgentID = str


class CodimadParallelEnv(ParallelEnv[AgentID, npt.NDArray[np.float32], npt.NDArray[np.float32]]):
    """N robots of one CoDiMAD env on a server, as a PettingZoo ``ParallelEnv``.

    Agents are ``robot_0`` ... ``robot_{N-1}``. Every agent gets the shared
    team reward; an episode ends for all robots at once (termination when the
    task is done, truncation at the horizon or at ``max_cycles``), after which
    ``agents`` is empty until :meth:`reset`. :meth:`state` is the privileged
    global state vector (for centralised critics).

    Actions are ``(vx, vy)`` in arena units, in ``[-max_speed, max_speed]``,
    or in ``[-1, 1]`` with ``unit_actions=True`` (scaled by ``max_speed``
    before sending). Either way the server clips each command's norm to
    ``max_speed``. ``obs_encoding="packed"`` makes the views travel exactly
    and about 40x smaller; they arrive as the same float32 arrays.

    The env pickles and copies (``pickle``, ``copy.deepcopy``, SuperSuit's
    vector constructors): a copy connects to the same server with the same
    transport options and opens its own session with the same arguments, as
    a fresh env would; it starts before its first ``reset()``. A copy of an
    env created with ``seed=None`` draws a seed of its own.

    Build it with :func:`codimad.parallel_env`.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 - PettingZoo's class attribute
        "name": "codimad_v0",
        "render_modes": [],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        task: str,
        *,
        url: str | None = None,
        view: str = "student",
        n_agents: int = 3,
        seed: int | None = None,
        transport: Transport | None = None,
        token: str | None = None,
        unit_actions: bool = False,
        obs_encoding: str = "f32",
        **task_config: Any,
    ) -> None:
        if view not in POLICY_VIEWS:
            raise ValueError(f"view must be 'student' or 'oracle', got {view!r}")
        self.task = task_name(task)
        self.view = view
        self.unit_actions = bool(unit_actions)
        # What a copy is built from (the transport comes from connect_args).
        self._copy_kwargs: dict[str, Any] = {
            "task": self.task,
            "view": view,
            "n_agents": n_agents,
            "seed": seed,
            "unit_actions": self.unit_actions,
            "obs_encoding": obs_encoding,
            **task_config,
        }
        self._transport = (
            transport if transport is not None else connect(url or default_url(), token=token)
        )
        self._owns_transport = transport is None
        self._seed = random_seed() if seed is None else int(seed)
        self._batch = RemoteBatch(
            self.task,
            1,
            transport=self._transport,
            n_robots=n_agents,
            seed=self._seed,
            views=(*POLICY_VIEWS[view], "state"),
            autoreset="disabled",
            config=build_config(self._transport, self.task, task_config),
            obs_encoding=obs_encoding,
        )
        n = self._batch.n_robots
        self.possible_agents: list[AgentID] = [f"robot_{i}" for i in range(n)]
        self.agents: list[AgentID] = []
        self.render_mode = None
        self.max_cycles: int = self._batch.horizon
        self.state_space = state_space(self.task, n, self._batch.state_dim)
        self.observation_spaces = dict.fromkeys(self.possible_agents, robot_observation_space(view))
        self.action_spaces = dict.fromkeys(
            self.possible_agents, robot_action_space(self._batch.max_speed, self.unit_actions)
        )
        self._state: npt.NDArray[np.float32] = np.zeros(self._batch.state_dim, dtype=np.float32)
        self._steps = 0
        self._reset_once = False

    # Both return the same object on every call (built once in __init__):
    # PettingZoo's API test and action-space seeding rely on it.
    def observation_space(self, agent: AgentID) -> spaces.Space[Any]:
        """The ``[C, 32, 32]`` observation space of ``agent``."""
        return self.observation_spaces[agent]

    def action_space(self, agent: AgentID) -> spaces.Space[Any]:
        """The ``(vx, vy)`` action space of ``agent``."""
        return self.action_spaces[agent]

    @property
    def spec(self) -> BatchInfo:
        """The server's BatchInfo of the underlying session."""
        return self._batch.spec

    @property
    def session_id(self) -> str:
        """The id of this env's server session (each copy has its own)."""
        return self._batch.session_id

    def __reduce__(self) -> tuple[Any, ...]:
        # A copy reconnects and opens its own session (codimad._copies).
        return reduce_to(
            type(self), self._transport, self._copy_kwargs, {"max_cycles": self.max_cycles}
        )

    def state(self) -> npt.NDArray[np.float32]:
        """The privileged global state ``[S]`` (docs/observations.md, "Global state")."""
        out: npt.NDArray[np.float32] = self._state.copy()
        return out

    def _split(
        self, tensors: dict[str, npt.NDArray[Any]]
    ) -> dict[AgentID, npt.NDArray[np.float32]]:
        self._state = np.array(tensors["state"][0], dtype=np.float32)
        # A writable copy: the wire buffers are read-only and frameworks
        # (torch.from_numpy) want to own what they get.
        obs = np.array(compose(tensors, self.view)[0], dtype=np.float32)
        return {a: obs[i] for i, a in enumerate(self.possible_agents)}

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[AgentID, npt.NDArray[np.float32]], dict[AgentID, dict[str, Any]]]:
        """Starts an episode.

        Args:
            seed: The episode's seed. Without one, the first reset uses the
                env's creation seed and later ones draw from the env's own
                generator, so a run is reproducible from the creation seed.
            options: Unused.

        Returns:
            Observations and (empty) infos of every agent.
        """
        if seed is None and not self._reset_once:
            seed = self._seed
        self._reset_once = True
        tensors = self._batch.reset(None if seed is None else [seed])
        self.agents = self.possible_agents[:]
        self._steps = 0
        return self._split(tensors), {a: {} for a in self.agents}

    def step(
        self, actions: dict[AgentID, npt.ArrayLike]
    ) -> tuple[
        dict[AgentID, npt.NDArray[np.float32]],
        dict[AgentID, float],
        dict[AgentID, bool],
        dict[AgentID, bool],
        dict[AgentID, dict[str, Any]],
    ]:
        """Steps the env; robots without an action in ``actions`` stand still."""
        if not self.agents:
            raise RuntimeError("the episode has ended: call reset() first")
        a = np.zeros((1, len(self.possible_agents), 2), dtype=np.float32)
        for i, agent in enumerate(self.possible_agents):
            if agent in actions:
                a[0, i] = np.asarray(actions[agent], dtype=np.float32).reshape(2)
        if self.unit_actions:
            a *= self._batch.max_speed
        out = self._batch.step(a)
        self._steps += 1
        obs = self._split(out.tensors)
        reward = float(out.reward[0])
        terminated = bool(out.terminated[0])
        truncated = bool(out.truncated[0]) or (not terminated and self._steps >= self.max_cycles)
        info: dict[str, Any] = {"collisions": int(out.collisions[0])}
        episode = out.episodes[0]
        if episode is not None:
            info["task_episode"] = episode.as_dict()
        live = self.agents
        if terminated or truncated:
            self.agents = []
        return (
            {a: obs[a] for a in live},
            dict.fromkeys(live, reward),
            dict.fromkeys(live, terminated),
            dict.fromkeys(live, truncated),
            {a: dict(info) for a in live},
        )

    def render(self) -> None:
        """Not supported: use ``codimad render-obs`` for pictures."""
        return None

    def close(self) -> None:
        """Closes the server session."""
        batch = getattr(self, "_batch", None)
        if batch is not None:
            batch.close()
        if getattr(self, "_owns_transport", False):
            self._transport.close()
