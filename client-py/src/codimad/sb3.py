"""Stable-Baselines3: one server batch as a ``VecEnv`` of robot slots, and a CNN for the views.

Needs the ``sb3`` extra (``pip install 'codimad[sb3]'``: stable-baselines3 and
torch). One :class:`CodimadSB3VecEnv` holds one server session of M envs of
N robots and shows it to SB3 as M x N independent slots that share one
policy (parameter sharing, the usual way to train a team with a
single-agent library)::

    from stable_baselines3 import PPO
    from codimad.sb3 import CodimadSB3VecEnv, cnn_policy_kwargs

    venv = CodimadSB3VecEnv("coverage", 8, url="http://127.0.0.1:8765", seed=0)
    model = PPO("CnnPolicy", venv, policy_kwargs=cnn_policy_kwargs())
    model.learn(200_000)

Slot ``k`` is robot ``k % N`` of env ``k // N``. Every slot gets the team
reward; an episode ends for all N slots of an env at once. The server
resets ended envs itself (``same_step``), so the slots follow SB3's own
convention: the step that ends an episode returns the first observation of
the next one, ``done`` true, and in its info ``terminal_observation`` (that
robot's last observation), ``TimeLimit.truncated`` (the horizon ended it,
not the task), ``episode`` (``r``, the team return, ``l``, ``t``: what SB3
logs as ``ep_rew_mean``) and ``task_episode`` (the task metric, success and
collisions, see :class:`~codimad.batch.EpisodeInfo`).

Layout:
    - :class:`CodimadSB3VecEnv`: the ``VecEnv``.
    - :class:`CodimadCNN`: a small features extractor for ``[C, 32, 32]``
      views (SB3's NatureCNN needs at least 36 x 36), and
      :func:`cnn_policy_kwargs` for ``CnnPolicy`` / ``MultiInputPolicy``.
    - :func:`evaluate`: one episode per held-out seed, deterministic.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn
from torch import nn

from codimad._copies import reduce_to
from codimad.batch import StepResult, compose
from codimad.gym_env import _open
from codimad.spaces import robot_action_space, robot_observation_space
from codimad.transport import Transport

__all__ = ["CodimadCNN", "CodimadSB3VecEnv", "Predictor", "cnn_policy_kwargs", "evaluate"]


class Predictor(Protocol):
    """What :func:`evaluate` runs: an SB3 model, or anything with its ``predict``."""

    def predict(
        self,
        observation: Any,
        state: Any = ...,
        episode_start: Any = ...,
        deterministic: bool = ...,
    ) -> tuple[Any, Any]:
        """Actions for a batch of observations, and a recurrent state (or None)."""
        ...


class CodimadSB3VecEnv(VecEnv):
    """M envs of N robots in one server session, as M x N SB3 slots.

    Args:
        task: ``coverage``, ``pursuit`` or ``box``.
        num_envs: M, the envs of the server batch (SB3's ``num_envs`` is M x N).
        url: Server address, HTTP or zenoh (see :func:`codimad.connect`).
        view: ``student`` (4 channels) or ``oracle`` (5).
        n_robots: N.
        seed: Creation seed (env ``e`` starts from ``seed + e``); random when None.
            ``venv.seed(s)`` before a ``reset()`` gives env ``e`` the seed
            ``s + e * N`` (that of its first slot, as SB3 numbers slots).
        transport: An open transport to use instead of ``url``.
        token: Bearer token of the server.
        unit_actions: Actions in ``[-1, 1]`` scaled by ``max_speed`` (default,
            SB3's convention), or arena units with False.
        obs_encoding: ``f32`` or ``packed`` (the same float32 arrays, about
            40x fewer bytes on the wire).
        **task_config: Config overrides by name (``horizon=100``).
    """

    def __init__(
        self,
        task: str,
        num_envs: int,
        *,
        url: str | None = None,
        view: str = "student",
        n_robots: int = 3,
        seed: int | None = None,
        transport: Transport | None = None,
        token: str | None = None,
        unit_actions: bool = True,
        obs_encoding: str = "f32",
        **task_config: Any,
    ) -> None:
        self._copy_kwargs: dict[str, Any] = {
            "task": task,
            "num_envs": num_envs,
            "view": view,
            "n_robots": n_robots,
            "seed": seed,
            "unit_actions": unit_actions,
            "obs_encoding": obs_encoding,
            **task_config,
        }
        self.batch, self._transport, self._owns_transport = _open(
            task,
            num_envs,
            url=url,
            transport=transport,
            token=token,
            view=view,
            n_robots=n_robots,
            seed=seed,
            autoreset="same_step",
            task_config=task_config,
            obs_encoding=obs_encoding,
        )
        self.view = view
        self.unit_actions = bool(unit_actions)
        self.n_robots = self.batch.n_robots
        self.render_mode: str | None = None
        self._actions: npt.NDArray[np.float32] | None = None
        self._started = time.perf_counter()
        super().__init__(
            self.batch.num_envs * self.n_robots,
            robot_observation_space(view),
            robot_action_space(self.batch.max_speed, self.unit_actions),
        )

    @property
    def session_id(self) -> str:
        """The id of this env's server session (each copy has its own)."""
        return self.batch.session_id

    def __reduce__(self) -> tuple[Any, ...]:
        # A copy reconnects and opens its own session (codimad._copies).
        return reduce_to(type(self), self._transport, self._copy_kwargs)

    def _slots(self, obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        # [M, N, C, H, W] -> [M * N, C, H, W], writable (the wire buffer is not).
        return np.array(obs.reshape(self.num_envs, *obs.shape[2:]), dtype=np.float32)

    def reset(self) -> npt.NDArray[np.float32]:
        """Resets every env: from the seeds of :meth:`seed` if given, else each env's next seed."""
        if any(self._options):
            raise ValueError(f"CodimadSB3VecEnv takes no reset options, got {self._options}")
        seeds = None
        if self._seeds[0] is not None:
            firsts = self._seeds[:: self.n_robots]
            if any(s is None for s in firsts):
                raise ValueError("seed every env's first slot, or none")
            seeds = np.asarray(firsts, dtype=np.uint64)
        tensors = self.batch.reset(seeds)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._slots(compose(tensors, self.view))

    def step_async(self, actions: np.ndarray) -> None:
        """Takes the ``[M * N, 2]`` actions of every slot for :meth:`step_wait`."""
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"expected actions of shape ({self.num_envs}, 2), got {a.shape}")
        self._actions = a * self.batch.max_speed if self.unit_actions else a

    def step_wait(self) -> VecEnvStepReturn:
        """Steps every env of the batch in one request."""
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        a, self._actions = self._actions, None
        out = self.batch.step(a.reshape(self.batch.num_envs, self.n_robots, 2))
        n = self.n_robots
        obs = self._slots(compose(out.tensors, self.view))
        rewards = np.repeat(out.reward.astype(np.float32), n)
        dones = np.repeat(out.final_mask, n)
        return obs, rewards, dones, self._infos(out)

    def _infos(self, out: StepResult) -> list[dict[str, Any]]:
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if not out.final_mask.any():
            return infos
        last = compose(out.tensors, self.view, prefix="final_")
        elapsed = round(time.perf_counter() - self._started, 6)
        for e in np.flatnonzero(out.final_mask):
            ep = out.episodes[e]
            if ep is None:  # the server reports every ended episode
                raise RuntimeError(f"env {e} ended without its episode info")
            for r in range(self.n_robots):
                infos[e * self.n_robots + r] = {
                    "terminal_observation": np.array(last[e, r], dtype=np.float32),
                    "TimeLimit.truncated": bool(out.truncated[e] and not out.terminated[e]),
                    "episode": {"r": ep.episode_return, "l": ep.length, "t": elapsed},
                    "task_episode": ep.as_dict(),
                }
        return infos

    def close(self) -> None:
        """Closes the server session (and the transport, if this env opened it)."""
        if hasattr(self, "batch"):
            self.batch.close()
            if self._owns_transport:
                self._transport.close()

    # The slots share one env object: attributes and methods are this one's.
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the (one, shared) env, once per index."""
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Sets the attribute on the shared env: every slot sees it, whatever ``indices``."""
        setattr(self, attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """Calls the shared env's method once and returns its result for each index."""
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper[Any, Any, Any, Any]], indices: VecEnvIndices = None
    ) -> list[bool]:
        """No slot is a Gymnasium wrapper (SB3 asks this for ``Monitor``)."""
        return [False for _ in self._get_indices(indices)]


class CodimadCNN(BaseFeaturesExtractor):
    """Three stride-2 3x3 convolutions (16, 32, 32 channels) and a linear layer.

    ``[C, 32, 32]`` to ``features_dim`` features. The views are already in
    [0, 1] (the ego-velocity channel in about [-1.4, 1.4]), so the policy
    must not divide them by 255: :func:`cnn_policy_kwargs` sets
    ``normalize_images=False``.
    """

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 128) -> None:
        super().__init__(observation_space, features_dim)
        c, h, w = observation_space.shape
        self.cnn = nn.Sequential(
            nn.Conv2d(c, 16, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, c, h, w)).shape[1]
        self.linear = nn.Sequential(nn.Linear(flat, features_dim), nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        """Features of a ``[B, C, 32, 32]`` batch."""
        out: torch.Tensor = self.linear(self.cnn(observations))
        return out


def cnn_policy_kwargs(features_dim: int = 128, **extra: Any) -> dict[str, Any]:
    """``policy_kwargs`` that put :class:`CodimadCNN` into SB3's ``CnnPolicy``."""
    return {
        "features_extractor_class": CodimadCNN,
        "features_extractor_kwargs": {"features_dim": features_dim},
        "normalize_images": False,
        **extra,
    }


def evaluate(
    model: Predictor,
    task: str,
    seeds: Sequence[int] | Iterable[int],
    *,
    url: str | None = None,
    transport: Transport | None = None,
    deterministic: bool = True,
    **env_kwargs: Any,
) -> list[dict[str, Any]]:
    """One episode per seed, all in one server batch; the episodes' ``task_episode`` dicts.

    Env ``e`` starts from ``seeds[e]``; each dict also has ``seed``. The
    model acts on every robot, as in training.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("evaluate needs at least one seed")
    venv = CodimadSB3VecEnv(task, len(seeds), url=url, transport=transport, **env_kwargs)
    try:
        n = venv.n_robots
        # What VecEnv.seed would set, with the given seeds: slot k is env k // n.
        venv._seeds = [seeds[k // n] for k in range(venv.num_envs)]
        obs: Any = venv.reset()
        results: list[dict[str, Any] | None] = [None] * len(seeds)
        while any(r is None for r in results):
            actions, _ = model.predict(obs, deterministic=deterministic)
            obs, _, dones, infos = venv.step(actions)
            for e in np.flatnonzero(dones[::n]):
                if results[e] is None:
                    results[e] = {"seed": seeds[e], **infos[e * n]["task_episode"]}
        return [r for r in results if r is not None]
    finally:
        venv.close()
