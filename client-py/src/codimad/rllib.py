"""RLlib: a ``MultiAgentEnv`` of one CoDiMAD env, built from RLlib's ``env_config``.

Needs the ``rllib`` extra (``pip install 'codimad[rllib]'``: ray[rllib] and
torch). RLlib builds the env inside each env runner from a config dict, so
every runner (and every env of a runner) opens **its own server session**::

    from ray.rllib.algorithms.ppo import PPOConfig
    from codimad.rllib import CodimadMultiAgentEnv

    config = (
        PPOConfig()
        .environment(CodimadMultiAgentEnv, env_config={"task": "coverage", "url": URL, "seed": 0})
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda aid, *a, **k: "shared")
        .env_runners(num_env_runners=2)
    )

``env_config`` keys:

- ``task`` (default ``coverage``), ``view``, ``n_agents``, ``unit_actions``
  (default True), ``obs_encoding``, and config overrides by name
  (``horizon=100``), as :func:`codimad.parallel_env` takes them;
- ``channels_last`` (default True): views as ``[32, 32, C]``, the layout
  RLlib's default CNN encoder (``conv_filters``) reads; False keeps the
  server's ``[C, 32, 32]``;
- ``url``: one server address, or a list of them: runner ``w`` (RLlib's
  ``worker_index``) uses ``url[w % len(url)]``, which spreads the runners
  over several servers (on several machines: docs/scaling.md);
- ``seed``: env ``v`` of runner ``w`` is created with the seed
  ``seed + 1000 * w + v`` (distinct sessions never replay each other's
  episodes); random when absent.

Agents are ``robot_0`` ... ``robot_{N-1}``; ``terminateds`` and
``truncateds`` carry ``__all__``; at an episode's end every robot's info
holds ``task_episode`` (metric, success, collisions, length, return).

Layout:
    - :class:`CodimadMultiAgentEnv`: the env.
    - :func:`runner_address`: which server and seed a runner's env gets.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from codimad.pettingzoo_env import CodimadParallelEnv

__all__ = ["CodimadMultiAgentEnv", "runner_address"]

#: Seed stride between the env runners (``seed + SEED_STRIDE * worker + vector``).
SEED_STRIDE = 1000


def runner_address(
    config: Mapping[str, Any], worker_index: int, vector_index: int
) -> tuple[str | None, int | None]:
    """The server address and creation seed of env ``vector_index`` of runner ``worker_index``."""
    url = config.get("url")
    if isinstance(url, list | tuple):
        if not url:
            raise ValueError("env_config['url'] is an empty list")
        url = url[worker_index % len(url)]
    if url is not None and not isinstance(url, str):
        raise TypeError(f"env_config['url'] must be a string or a list of them, got {url!r}")
    seed = config.get("seed")
    if seed is not None:
        seed = int(seed) + SEED_STRIDE * worker_index + vector_index
    return url, seed


class CodimadMultiAgentEnv(MultiAgentEnv):
    """One CoDiMAD env of N robots on a server, as RLlib's ``MultiAgentEnv``.

    Args:
        config: RLlib's ``env_config`` (an ``EnvContext``, whose
            ``worker_index`` and ``vector_index`` pick the server and the
            seed), or a plain dict; see the module doc for its keys.
    """

    def __init__(self, config: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        cfg = dict(config or {})
        worker = int(getattr(config, "worker_index", 0))
        vector = int(getattr(config, "vector_index", 0))
        url, seed = runner_address(cfg, worker, vector)
        cfg.pop("url", None)
        cfg.pop("seed", None)
        task = str(cfg.pop("task", "coverage"))
        cfg.setdefault("unit_actions", True)
        self.channels_last = bool(cfg.pop("channels_last", True))
        self.env = CodimadParallelEnv(task, url=url, seed=seed, **cfg)
        self.possible_agents = list(self.env.possible_agents)
        self.agents: list[str] = []
        self.observation_spaces = {
            a: self._space(self.env.observation_space(a)) for a in self.possible_agents
        }
        self.action_spaces = {a: self.env.action_space(a) for a in self.possible_agents}

    def _space(self, space: Any) -> Any:
        if not self.channels_last:
            return space
        low = np.moveaxis(space.low, 0, -1)
        return spaces.Box(low, np.moveaxis(space.high, 0, -1), dtype=np.float32)

    def _obs(self, obs: dict[str, Any]) -> dict[str, Any]:
        if not self.channels_last:
            return obs
        return {a: np.ascontiguousarray(np.moveaxis(o, 0, -1)) for a, o in obs.items()}

    @property
    def session_id(self) -> str:
        """This env's server session."""
        return self.env.session_id

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Starts an episode (from ``seed``, or the env's own seed sequence)."""
        obs, infos = self.env.reset(seed=seed, options=options)
        self.agents = list(self.env.agents)
        return self._obs(obs), infos

    def step(
        self, action_dict: dict[str, Any]
    ) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]:
        """One step of every robot; the dicts of ``terminateds``/``truncateds`` hold ``__all__``."""
        obs, rewards, terminateds, truncateds, infos = self.env.step(action_dict)
        self.agents = list(self.env.agents)
        terms: dict[str, Any] = dict(terminateds)
        truncs: dict[str, Any] = dict(truncateds)
        terms["__all__"] = bool(terminateds) and all(terminateds.values())
        truncs["__all__"] = bool(truncateds) and all(truncateds.values())
        return self._obs(obs), rewards, terms, truncs, infos

    def close(self) -> None:
        """Closes the server session."""
        self.env.close()
