"""BenchMARL: the three tasks as a BenchMARL task family, ``CodimadTask``.

Needs the ``benchmarl`` extra (``pip install 'codimad[benchmarl]'``).
BenchMARL 1.5.2 pins ``torchrl>=0.10,<0.12``, older than the ``torchrl``
extra's, so it goes in a venv of its own (the test command makes one).

BenchMARL's algorithms with continuous actions run on a server session
through :class:`CodimadTorchRLEnv` (MAPPO and IPPO are tested on every
task; the off-policy ones, MADDPG, ISAC and the rest, are not)::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import CnnConfig, MlpConfig
    from codimad.benchmarl import CodimadTask

    task = CodimadTask.COVERAGE.get_task({"url": "http://127.0.0.1:8765"})
    config = ExperimentConfig.get_from_yaml()
    config.loggers = ["csv"]  # BenchMARL's default adds wandb, not installed here
    config.max_n_frames = 300_000  # the default budget (3M) and epochs (45) are VMAS's
    config.on_policy_n_minibatch_iters = 4
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(),
               model_config=CnnConfig.get_from_yaml(),
               critic_model_config=MlpConfig.get_from_yaml(),
               seed=0, config=config).run()

``examples/benchmarl_mappo.py`` is the same with every setting on the
command line.

What BenchMARL sees:
    - one group (``robots`` by default) of N robots, continuous actions in
      ``[-1, 1]`` (scaled by the server's ``max_speed``);
    - ``(group, "observation")`` channel-last, ``[N, 32, 32, C]``, as
      BenchMARL's ``CnnConfig`` reads images (the env's ``channels_last``:
      one copy, no transform);
    - ``state`` as the state spec, so MAPPO's centralised critic sees the
      global state (as in the paper) and IPPO's critics the observations;
    - the task metric, success and collisions of the episodes that ended in
      a collected batch, logged as ``collection/codimad/{metric, success,
      collisions}`` (:meth:`CodimadTaskClass.log_info`).

BenchMARL asks for two envs, one for collection and one for evaluation;
each opens its own server session. Both start from the experiment's seed
(env ``e`` from ``seed + e``), as BenchMARL's own tasks do.

A ``token`` never reaches ``task.config`` (which BenchMARL logs as
hyperparameters and pickles): it shows there as ``"<redacted>"`` and is
kept on the task object.

Layout:
    - :class:`CodimadTaskConfig`: the task options, checked on creation.
    - :class:`LockSpecs`: the transform that lets TorchRL cache the wrapped
      env's step keys.
    - :class:`CodimadTaskClass`: BenchMARL's ``TaskClass`` for one task.
    - :class:`CodimadTask`: the enum ``COVERAGE``, ``PURSUIT``, ``BOX``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import yaml
from benchmarl.environments.common import Task, TaskClass
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase, Transform

from codimad.torchrl import CodimadTorchRLEnv

__all__ = ["CodimadTask", "CodimadTaskClass", "CodimadTaskConfig"]

#: What ``task.config["token"]`` holds when a token is set.
REDACTED = "<redacted>"


@dataclasses.dataclass
class CodimadTaskConfig:
    """The options of a codimad task (BenchMARL's task config).

    Attributes:
        url: Server address, HTTP or zenoh (see :func:`codimad.connect`);
            None reads ``CODIMAD_URL`` (default ``http://127.0.0.1:8765``).
        token: Bearer token of the server.
        view: ``student`` (4 channels, the default) or ``oracle`` (5).
        n_robots: N.
        obs_encoding: ``f32`` or ``packed`` (docs/protocol.md); decoded to
            the same float32 tensors either way.
        group: Name of the robots' group in the tensordicts.
        task_config: Server config overrides by name (``{"horizon": 100}``).
    """

    url: str | None = None
    token: str | None = None
    view: str = "student"
    n_robots: int = 3
    obs_encoding: str = "f32"
    group: str = "robots"
    task_config: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.view not in ("student", "oracle"):
            raise ValueError(f"view must be 'student' or 'oracle', got {self.view!r}")
        if self.obs_encoding not in ("f32", "packed"):
            raise ValueError(f"obs_encoding must be 'f32' or 'packed', got {self.obs_encoding!r}")
        if isinstance(self.n_robots, bool) or not isinstance(self.n_robots, int):
            raise TypeError(f"n_robots must be an int, got {self.n_robots!r}")
        if not isinstance(self.task_config, dict):
            raise TypeError(f"task_config must be a dict, got {type(self.task_config).__name__}")

    @classmethod
    def from_dict(cls, config: dict[str, Any] | None) -> CodimadTaskConfig:
        """Checks the keys: an unknown one is an error that names the known ones."""
        config = dict(config or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ValueError(
                f"unknown codimad task option(s) {unknown}; the options are {sorted(known)}"
                " (server config overrides go in task_config)"
            )
        return cls(**config)


def _base(env: EnvBase) -> CodimadTorchRLEnv:
    """The codimad env under BenchMARL's transforms."""
    while not isinstance(env, CodimadTorchRLEnv):
        inner = getattr(env, "base_env", None)
        if inner is None or inner is env:
            raise TypeError(f"not a codimad env: {type(env).__name__}")
        env = inner
    return env


class LockSpecs(Transform):
    """Locks the specs of the ``TransformedEnv`` it is in, at its first reset; changes no data.

    TorchRL caches an env's step bookkeeping (the key lists ``step_mdp``
    moves from ``next`` to the root, the done and reward keys) only while
    the env's specs are locked. A ``TransformedEnv`` starts unlocked (a
    lazy transform may still change its specs) and BenchMARL never locks
    its envs, so each step rebuilt those lists from the specs: about a
    fifth of a step's Python time (docs/python-trainers.md, "BenchMARL").
    By the first reset every transform BenchMARL adds is in place;
    appending one later clears the cache, as TorchRL does for any locked
    env.
    """

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        env = self.container
        if isinstance(env, EnvBase) and not env.is_spec_locked:
            env.set_spec_lock_(True)
        return tensordict_reset


class CodimadTaskClass(TaskClass):
    """One codimad task for BenchMARL: builds its env and names its specs.

    Args:
        name: ``COVERAGE``, ``PURSUIT`` or ``BOX`` (any case).
        config: :class:`CodimadTaskConfig`'s fields as a dict.
    """

    def __init__(self, name: str, config: dict[str, Any] | None) -> None:
        options = CodimadTaskConfig.from_dict(config)
        self._token = options.token
        public = dataclasses.asdict(options)
        if options.token is not None:
            public["token"] = REDACTED
        super().__init__(name, public)

    @property
    def options(self) -> CodimadTaskConfig:
        """The options, read from ``self.config`` (which BenchMARL may edit or reload)."""
        config = dict(self.config)
        if config.get("token") == REDACTED:
            config["token"] = self._token
        return CodimadTaskConfig.from_dict(config)

    def get_env_fun(
        self,
        num_envs: int,
        continuous_actions: bool,
        seed: int | None,
        device: Any,
    ) -> Callable[[], EnvBase]:
        """A function that opens ``num_envs`` envs in one server session."""
        if not continuous_actions:
            raise ValueError(
                "codimad's actions are continuous 2D velocities: use an algorithm with continuous"
                " actions (MAPPO, IPPO, MADDPG, ISAC, ...) and prefer_continuous_actions=True"
            )
        if torch.device(device).type != "cpu":
            raise ValueError(
                f"the codimad env steps on the server and hands out CPU tensors: set"
                f" sampling_device='cpu' (got {device!r}); train_device may be a GPU"
            )
        o, task = self.options, self.name.lower()

        def make() -> EnvBase:
            return CodimadTorchRLEnv(
                task,
                num_envs,
                url=o.url,
                token=o.token,
                view=o.view,
                n_robots=o.n_robots,
                seed=seed,
                group=o.group,
                obs_encoding=o.obs_encoding,
                channels_last=True,
                **o.task_config,
            )

        return make

    def get_env_transforms(self, env: EnvBase) -> list[Transform]:
        """:class:`LockSpecs`, so that TorchRL caches the wrapped env's step keys."""
        return [LockSpecs()]

    def supports_continuous_actions(self) -> bool:
        """True: 2D velocity commands."""
        return True

    def supports_discrete_actions(self) -> bool:
        """False."""
        return False

    def max_steps(self, env: EnvBase) -> int:
        """The episode horizon (200 by default)."""
        return _base(env).batch.horizon

    def has_render(self, env: EnvBase) -> bool:
        """False: the server's viewer draws episodes (``codimad watch``), not the env."""
        return False

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        """One group of robots, ``robot_0`` ... ``robot_{N-1}``."""
        base = _base(env)
        return {base.group: [f"robot_{i}" for i in range(base.n_robots)]}

    def observation_spec(self, env: EnvBase) -> Composite:
        """The robots' observations, channel-last."""
        group = _base(env).group
        spec = env.full_observation_spec_unbatched
        return Composite({group: spec[group].clone()})

    def info_spec(self, env: EnvBase) -> Composite | None:
        """None: the episode figures are logged by :meth:`log_info` instead."""
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        """The global state, for centralised critics."""
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        """``(group, "action")``, ``[N, 2]`` in ``[-1, 1]``."""
        return env.full_action_spec_unbatched.clone()

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        """None: every action is allowed."""
        return None

    @staticmethod
    def env_name() -> str:
        """``codimad``."""
        return "codimad"

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        """The mean metric, success and collisions of the episodes that ended in ``batch``."""
        done = batch.get(("next", "done"))
        if not bool(done.any()):
            return {}
        out = {}
        for name in ("metric", "success", "collisions"):
            value = batch.get(("next", "episode", name))[done]
            out[f"collection/codimad/{name}"] = value.to(torch.float32).mean().item()
        return out


class CodimadTask(Task):
    """The three codimad tasks (``CodimadTask.COVERAGE.get_task({...})``)."""

    COVERAGE = None
    PURSUIT = None
    BOX = None

    @staticmethod
    def associated_class() -> type[CodimadTaskClass]:
        """:class:`CodimadTaskClass`."""
        return CodimadTaskClass

    def get_task(self, config: dict[str, Any] | None = None) -> CodimadTaskClass:
        """The task with ``config`` (:class:`CodimadTaskConfig`'s fields; defaults if None)."""
        return CodimadTaskClass(self.name, config or {})

    def get_from_yaml(self, path: str | None = None) -> CodimadTaskClass:
        """The task with the options of a YAML file (the defaults if ``path`` is None)."""
        if path is None:
            return self.get_task()
        config = yaml.safe_load(Path(path).read_text())
        if config is not None and not isinstance(config, dict):
            kind = type(config).__name__
            raise ValueError(f"{path}: expected a mapping of task options, got {kind}")
        return self.get_task(config)
