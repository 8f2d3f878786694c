"""Native TorchRL: one server batch as an ``EnvBase`` of batch size ``[M]`` with a robots group.

Needs the ``torchrl`` extra (``pip install 'codimad[torchrl]'``). Laid out
the way TorchRL's own multi-agent envs (VMAS) are, with the group name
``robots`` (``group=`` to change it)::

    observation spec  ("robots", "observation")  [M, N, C, 32, 32]  float32
                                                 ([M, N, 32, 32, C] with channels_last)
                      "state"                    [M, S]             the critic's global state
                      ("episode", "metric" | "success" | "collisions" | "length")  [M, 1]
                      "collisions"               [M, 1]             this step's collision starts
    action spec       ("robots", "action")       [M, N, 2]          in [-1, 1] (unit_actions)
    reward spec       ("robots", "reward")       [M, N, 1]          the team reward, per robot
    done spec         "done" | "terminated" | "truncated"              [M, 1]
                      ("robots", "done" | "terminated" | "truncated")  [M, N, 1]

``("episode", ...)`` holds the task metric (coverage %, or 100 / 0 for
capture and box success), success, collisions and length of the episode
that ended at that step, where ``done`` is set, and zeros elsewhere:
``td["next", "episode", "metric"][td["next", "done"]]`` are the finished
episodes' metrics. Every robot of an env ends its episode at once.

Partial resets follow TorchRL (``"_reset"`` masks, ``step_and_maybe_reset``
in collectors): the server session runs without autoreset and resets only
the envs asked for. Seeds: :meth:`set_seed` ``(s)`` makes the next reset
start env ``e`` from ``s + e``; otherwise each env draws its next seed from
its own generator, seeded at creation (``seed=``), so a rollout is
reproducible.

Layout:
    - :class:`CodimadTorchRLEnv`: the env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from codimad.batch import compose, task_name
from codimad.gym_env import _open
from codimad.spaces import robot_observation_space, state_space
from codimad.transport import Transport

__all__ = ["CodimadTorchRLEnv"]

#: The ``episode`` entries and their dtypes.
_EPISODE = {
    "metric": torch.float32,
    "success": torch.bool,
    "collisions": torch.int64,
    "length": torch.int64,
}


def _tensor(a: npt.NDArray[Any], dtype: type[np.generic] = np.float32) -> torch.Tensor:
    # A copy: the wire buffers are read-only, and torch wants writable memory
    # (numpy's copy and from_numpy take a third of torch.tensor's time).
    return torch.from_numpy(np.array(a, dtype=dtype, order="C"))


class CodimadTorchRLEnv(EnvBase):
    """M envs of N robots in one server session, as a batched TorchRL env.

    Args:
        task: ``coverage``, ``pursuit`` or ``box``.
        num_envs: M, the batch size.
        url: Server address, HTTP or zenoh (see :func:`codimad.connect`).
        view: ``student`` (4 channels) or ``oracle`` (5).
        n_robots: N.
        seed: Creation seed (env ``e`` starts from ``seed + e``); random when None.
        group: Name of the agents' group in the tensordicts.
        transport: An open transport to use instead of ``url``.
        token: Bearer token of the server.
        unit_actions: Actions in ``[-1, 1]`` scaled by ``max_speed``
            (default), or arena units with False.
        obs_encoding: ``f32`` or ``packed``.
        channels_last: Views as ``[..., 32, 32, C]`` (what BenchMARL's CNN
            and RLlib read) instead of the server's ``[..., C, 32, 32]``.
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
        group: str = "robots",
        transport: Transport | None = None,
        token: str | None = None,
        unit_actions: bool = True,
        obs_encoding: str = "f32",
        channels_last: bool = False,
        **task_config: Any,
    ) -> None:
        batch, t, owns = _open(
            task,
            num_envs,
            url=url,
            transport=transport,
            token=token,
            view=view,
            n_robots=n_robots,
            seed=seed,
            autoreset="disabled",
            task_config=task_config,
            obs_encoding=obs_encoding,
        )
        super().__init__(batch_size=torch.Size([batch.num_envs]), device="cpu")
        self.batch, self._transport, self._owns_transport = batch, t, owns
        self.task, self.view, self.group = task, view, group
        self.unit_actions = bool(unit_actions)
        self.channels_last = bool(channels_last)
        self.n_robots = batch.n_robots
        self._seeds: npt.NDArray[np.uint64] | None = None
        self._make_specs()

    def _make_specs(self) -> None:
        m, n = self.batch.num_envs, self.n_robots
        obs = robot_observation_space(self.view)
        low, high = (
            (np.moveaxis(obs.low, 0, -1), np.moveaxis(obs.high, 0, -1))
            if self.channels_last
            else (obs.low, obs.high)
        )
        state = state_space(task_name(self.task), n, self.batch.state_dim)
        bound = 1.0 if self.unit_actions else self.batch.max_speed

        def bounded(low: npt.NDArray[Any], high: npt.NDArray[Any], *lead: int) -> Bounded:
            shape = (*lead, *low.shape)
            lo = torch.as_tensor(low).expand(shape).clone()
            hi = torch.as_tensor(high).expand(shape).clone()
            return Bounded(low=lo, high=hi, shape=shape, dtype=torch.float32)

        def flag(*shape: int) -> Categorical:
            return Categorical(n=2, shape=torch.Size(shape), dtype=torch.bool)

        episode = Composite(
            {
                k: flag(m, 1) if t == torch.bool else Unbounded(shape=(m, 1), dtype=t)
                for k, t in _EPISODE.items()
            },
            shape=(m,),
        )
        self.observation_spec = Composite(
            {
                self.group: Composite(observation=bounded(low, high, m, n), shape=(m, n)),
                "state": bounded(state.low, state.high, m),
                "episode": episode,
                "collisions": Unbounded(shape=(m, 1), dtype=torch.int64),
            },
            shape=(m,),
        )
        self.action_spec = Composite(
            {
                self.group: Composite(
                    action=Bounded(-bound, bound, shape=(m, n, 2), dtype=torch.float32),
                    shape=(m, n),
                )
            },
            shape=(m,),
        )
        self.reward_spec = Composite(
            {self.group: Composite(reward=Unbounded(shape=(m, n, 1)), shape=(m, n))},
            shape=(m,),
        )
        flags = ("done", "terminated", "truncated")
        self.done_spec = Composite(
            {
                **{k: flag(m, 1) for k in flags},
                self.group: Composite({k: flag(m, n, 1) for k in flags}, shape=(m, n)),
            },
            shape=(m,),
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._seeds = np.uint64(seed) + np.arange(self.batch.num_envs, dtype=np.uint64)

    def set_env_seeds(self, seeds: list[int]) -> None:
        """The next reset starts env ``e`` from ``seeds[e]`` (held-out evaluation)."""
        s = np.asarray(seeds, dtype=np.uint64)
        if s.shape != (self.batch.num_envs,):
            raise ValueError(f"expected {self.batch.num_envs} seeds, got shape {s.shape}")
        self._seeds = s

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        m = self.batch.num_envs
        mask = None
        if tensordict is not None:
            keys = tensordict.keys(include_nested=True)
            if "_reset" in keys:
                mask = tensordict.get("_reset").reshape(m)
            elif (self.group, "_reset") in keys:
                mask = tensordict.get((self.group, "_reset")).reshape(m, -1).any(-1)
        seeds, self._seeds = self._seeds, None
        tensors = self.batch.reset(seeds, None if mask is None else mask.numpy())
        no = torch.zeros(m, 1, dtype=torch.bool)
        out = self._outputs(tensors, no, no.clone())
        out["episode"] = self._episode(None)
        out["collisions"] = torch.zeros(m, 1, dtype=torch.int64)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _outputs(
        self,
        tensors: dict[str, npt.NDArray[Any]],
        terminated: torch.Tensor,
        truncated: torch.Tensor,
        **per_robot: torch.Tensor,
    ) -> dict[str, Any]:
        """The observations, the done flags (at the root and per robot) and ``per_robot``."""
        n = self.n_robots
        root = {"terminated": terminated, "truncated": truncated, "done": terminated | truncated}
        robots = {k: v.unsqueeze(1).expand(-1, n, -1).clone() for k, v in root.items()}
        obs = _tensor(compose(tensors, self.view))
        if self.channels_last:
            # torch's permuting copy takes about half the time of numpy's.
            obs = obs.permute(0, 1, 3, 4, 2).contiguous()
        robots["observation"] = obs
        robots.update(per_robot)
        group = TensorDict(robots, batch_size=[self.batch.num_envs, n], device=self.device)
        return {**root, self.group: group, "state": _tensor(tensors["state"])}

    def _episode(self, tensors: dict[str, npt.NDArray[Any]] | None) -> TensorDictBase:
        """The ``episode`` entries: the figures of the episodes that ended, zeros elsewhere."""
        m = self.batch.num_envs
        if tensors is None or not tensors["final_mask"].any():
            zeros = {k: torch.zeros(m, 1, dtype=t) for k, t in _EPISODE.items()}
            return TensorDict(zeros, batch_size=[m], device=self.device)
        ended = torch.from_numpy(tensors["final_mask"].astype(bool)).reshape(m, 1)
        ep = {
            k: torch.where(ended, _tensor(tensors["final_" + k]).reshape(m, 1), 0).to(t)
            for k, t in _EPISODE.items()
        }
        return TensorDict(ep, batch_size=[m], device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get((self.group, "action")).detach().cpu().numpy().astype(np.float32)
        if self.unit_actions:
            a = a * np.float32(self.batch.max_speed)
        out = self.batch.step(a)
        m, n = self.batch.num_envs, self.n_robots
        reward = _tensor(out.reward).reshape(m, 1, 1).expand(m, n, 1).clone()
        terminated = torch.as_tensor(out.terminated).reshape(m, 1)
        truncated = torch.as_tensor(out.truncated).reshape(m, 1)
        td = self._outputs(out.tensors, terminated, truncated, reward=reward)
        td["episode"] = self._episode(out.tensors)
        td["collisions"] = _tensor(out.collisions, np.int64).reshape(m, 1)
        return TensorDict(td, batch_size=self.batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Closes the server session (and the transport, if this env opened it)."""
        if hasattr(self, "batch") and not self.is_closed:
            self.batch.close()
            if self._owns_transport:
                self._transport.close()
        super().close(raise_if_closed=raise_if_closed)
