"""CoDiMAD: Gymnasium, PettingZoo, Stable-Baselines3 and TorchRL access to the env server.

Over HTTP or zenoh: ``url="http://127.0.0.1:8765"`` or ``url="zenoh:tcp/127.0.0.1:7447"``.

Start a server (``codimad serve``, see docs/protocol.md), then::

    import codimad

    env = codimad.parallel_env("pursuit", url="http://127.0.0.1:8765", seed=0)
    obs, infos = env.reset()
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
    env.close()

Layout:
    - :mod:`codimad.transport`: the :class:`Transport` interface and :func:`connect`.
    - :mod:`codimad.protocol`: the JSON messages as typed dicts (:class:`ServerInfo`,
      :class:`TaskInfo`, :class:`CreateBatch`, :class:`BatchInfo`, ...).
    - :mod:`codimad.http`: :class:`HttpTransport` (safetensors or JSON bodies).
    - :mod:`codimad.zenoh`: ``ZenohTransport`` (needs the ``zenoh`` extra; imported
      on demand by :func:`connect` for ``zenoh:tcp/...`` addresses).
    - :mod:`codimad.batch`: :class:`RemoteBatch`, a server session as numpy arrays.
    - :mod:`codimad.pettingzoo_env`: :class:`CodimadParallelEnv` (:func:`parallel_env`).
    - :mod:`codimad.gym_env`: :class:`CodimadTeamEnv` and :class:`CodimadVectorEnv`,
      registered as ``codimad/Coverage-v0``, ``codimad/PursuitEvasion-v0``,
      ``codimad/BoxPushing-v0``.
    - :mod:`codimad.errors`: :class:`ServerError` (server's code and message),
      :class:`TransportError`.
    - :mod:`codimad.sb3`: Stable-Baselines3's ``VecEnv`` over one batch, robots as
      slots, and a CNN for the views (extra ``sb3``; imported on demand).
    - :mod:`codimad.torchrl`: a native TorchRL ``EnvBase`` over one batch (extra
      ``torchrl``; imported on demand).
    - :mod:`codimad.rllib`: RLlib's ``MultiAgentEnv``, one session per env runner
      (extra ``rllib``; imported on demand).
"""

from __future__ import annotations

from importlib import metadata as _metadata
from typing import TYPE_CHECKING, Any

from codimad._connect import connect
from codimad._types import Tensors
from codimad.batch import DEFAULT_URL, EpisodeInfo, RemoteBatch, StepResult, default_url
from codimad.errors import CodimadError, ErrorCode, ServerError, TransportError
from codimad.http import HttpTransport
from codimad.protocol import BatchInfo, CreateBatch, ServerInfo, TaskInfo
from codimad.transport import Transport

if TYPE_CHECKING:
    from codimad.pettingzoo_env import CodimadParallelEnv

try:
    __version__ = _metadata.version("codimad")
except _metadata.PackageNotFoundError:  # pragma: no cover - run from a source tree
    __version__ = "0+unknown"

__all__ = [
    "DEFAULT_URL",
    "GYM_IDS",
    "BatchInfo",
    "CodimadError",
    "CreateBatch",
    "EpisodeInfo",
    "ErrorCode",
    "HttpTransport",
    "RemoteBatch",
    "ServerError",
    "ServerInfo",
    "StepResult",
    "TaskInfo",
    "Tensors",
    "Transport",
    "TransportError",
    "__version__",
    "connect",
    "default_url",
    "parallel_env",
]

#: Gymnasium ids and the task each one runs.
GYM_IDS = {
    "codimad/Coverage-v0": "coverage",
    "codimad/PursuitEvasion-v0": "pursuit",
    "codimad/BoxPushing-v0": "box",
}


def parallel_env(
    task: str,
    *,
    url: str | None = None,
    view: str = "student",
    n_agents: int = 3,
    seed: int | None = None,
    unit_actions: bool = False,
    **task_config: Any,
) -> CodimadParallelEnv:
    """A PettingZoo ``ParallelEnv`` of one CoDiMAD env on a server.

    Args:
        task: ``coverage``, ``pursuit`` (``pursuit_evasion``) or ``box`` (``box_pushing``).
        url: Server address, HTTP (``http://HOST:PORT``) or zenoh
            (``zenoh:tcp/HOST:PORT``, see :func:`connect`); default
            ``$CODIMAD_URL`` or ``http://127.0.0.1:8765``.
        view: ``student`` (4 local channels per robot) or ``oracle``
            (5 privileged channels: oracle_local then oracle_global).
        n_agents: N, the number of robots (1 to 8).
        seed: Creation seed: the first ``reset()`` without a seed starts from
            it, later ones continue its sequence. Random when None.
        unit_actions: Actions in ``[-1, 1]`` (scaled by the task's
            ``max_speed`` before sending) instead of arena units in
            ``[-max_speed, max_speed]``.
        **task_config: Config overrides by name (``horizon=300``,
            ``capture_radius=8``, see docs/tasks.md), or ``config={...}``,
            plus ``transport=`` / ``token=``.

    Returns:
        The env; ``env.state()`` is the privileged global state. It pickles
        and copies: each copy opens its own server session.
    """
    from codimad.pettingzoo_env import CodimadParallelEnv

    return CodimadParallelEnv(
        task,
        url=url,
        view=view,
        n_agents=n_agents,
        seed=seed,
        unit_actions=unit_actions,
        **task_config,
    )


def _register_gymnasium() -> None:
    try:
        import gymnasium
    except ImportError:  # gymnasium is an optional dependency
        return
    for env_id, task in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="codimad.gym_env:CodimadTeamEnv",
                vector_entry_point="codimad.gym_env:CodimadVectorEnv",
                kwargs={"task": task},
            )


_register_gymnasium()
