"""The transport interface: how a batch's requests reach a server.

Everything above this module (batches, Gymnasium and PettingZoo envs) talks
to a :class:`Transport` and never to a network library, so the HTTP
(:mod:`codimad.http`) and zenoh (:mod:`codimad.zenoh`) back ends are
interchangeable: :func:`connect` picks one from the address. Every transport returns reset and step
results in one neutral form, a :data:`Tensors` dict named and typed exactly
like the safetensors body of docs/protocol.md (``reward`` ``float32[M]``,
``terminated`` ``uint8[M]``, ``final_student`` ...), so the code that
interprets them exists once.
"""

from __future__ import annotations

import abc
import re
from typing import Any

import numpy as np
import numpy.typing as npt

#: Reset/step results: tensor name -> array, as in the safetensors body.
Tensors = dict[str, npt.NDArray[Any]]


class Transport(abc.ABC):
    """One connection to a CoDiMAD server, shared by any number of sessions.

    Implementations raise :class:`codimad.ServerError` when the server refuses
    a request and :class:`codimad.TransportError` when no answer arrives.
    """

    @abc.abstractmethod
    def server_info(self) -> dict[str, Any]:
        """The server's description (name, version, protocol, limits)."""

    @abc.abstractmethod
    def tasks(self) -> list[dict[str, Any]]:
        """One description per served task, with its default config."""

    @abc.abstractmethod
    def create(self, request: dict[str, Any]) -> dict[str, Any]:
        """Creates a session from a ``CreateBatch`` request; returns its BatchInfo."""

    @abc.abstractmethod
    def session_info(self, session_id: str) -> dict[str, Any]:
        """The BatchInfo of a live session."""

    @abc.abstractmethod
    def reset(
        self,
        session_id: str,
        seeds: npt.NDArray[np.uint64] | None = None,
        mask: npt.NDArray[np.bool_] | None = None,
    ) -> Tensors:
        """Resets the envs marked in ``mask`` (all when None), with ``seeds``.

        Returns:
            The observation tensors of the whole batch, one per view.
        """

    @abc.abstractmethod
    def step(self, session_id: str, actions: npt.NDArray[np.float32]) -> Tensors:
        """Steps every env of the session with ``[M, N, 2]`` actions.

        Returns:
            The step tensors: the views, ``reward``, ``terminated``,
            ``truncated``, ``collisions``, ``final_*``.
        """

    @abc.abstractmethod
    def close_session(self, session_id: str) -> None:
        """Closes a session; closing one that is already gone is not an error."""

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to free by default
        """Releases the connection."""

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def connect(url: str, *, token: str | None = None, **kwargs: Any) -> Transport:
    """Opens the transport that ``url`` names.

    Args:
        url: ``http://host:port`` (the server's HTTP address), or a zenoh
            endpoint the server listens on: ``zenoh:tcp/127.0.0.1:7447``,
            ``tcp/127.0.0.1:7447`` or ``zenoh://127.0.0.1:7447``, optionally
            followed by ``?server=ID`` when several servers are reachable
            there (needs the ``zenoh`` extra).
        token: The server's ``--token``, if it was started with one.
        **kwargs: Passed to the transport's constructor (e.g. ``timeout``,
            ``encoding``; ``server_id`` for zenoh).

    Returns:
        A transport connected to ``url``.

    Raises:
        ValueError: ``url`` is neither an HTTP nor a zenoh address.
    """
    if url.startswith(("http://", "https://")):
        from codimad.http import HttpTransport

        return HttpTransport(url, token=token, **kwargs)
    if url.startswith("zenoh:") or _ZENOH_ENDPOINT.match(url):
        from codimad.zenoh import ZenohTransport

        return ZenohTransport(url, token=token, **kwargs)
    raise ValueError(
        f"unsupported server address {url!r}: expected http://HOST:PORT or zenoh:tcp/HOST:PORT"
    )


# A zenoh endpoint without the `zenoh:` prefix: `tcp/...` (the ZenohTransport
# refuses protocols other than TCP with a message that says so).
_ZENOH_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/")
