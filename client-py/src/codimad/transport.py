"""The transport interface: how a batch's requests reach a server.

Everything above this module (batches, Gymnasium and PettingZoo envs) talks
to a :class:`Transport` and never to a network library, so the HTTP
(:mod:`codimad.http`) and zenoh (:mod:`codimad.zenoh`) back ends are
interchangeable: :func:`codimad.connect` (module :mod:`codimad._connect`)
picks one from the address. Every transport returns reset and step results
in one neutral form, a :data:`~codimad._types.Tensors` dict named and typed
exactly like the safetensors body of docs/protocol.md (``reward``
``float32[M]``, ``terminated`` ``uint8[M]``, ``final_student`` ...), so the
code that interprets them exists once. The JSON control messages are the
typed dicts of :mod:`codimad.protocol` (:class:`~codimad.protocol.ServerInfo`,
:class:`~codimad.protocol.TaskInfo`, :class:`~codimad.protocol.CreateBatch`,
:class:`~codimad.protocol.BatchInfo`).

This module imports no back end: the back ends import it, and
:mod:`codimad._connect` imports them.

A transport holds sockets, locks or a zenoh session, none of which can be
copied: it describes itself instead (:meth:`Transport.connect_args`), and
pickles as that description, so a copy is a new connection to the same server
with the same options.
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Callable
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from codimad._types import Tensors
from codimad.protocol import BatchInfo, CreateBatch, ServerInfo, TaskInfo

__all__ = ["Tensors", "Transport"]


class Transport(abc.ABC):
    """One connection to a CoDiMAD server, shared by any number of sessions.

    Implementations raise :class:`codimad.ServerError` when the server refuses
    a request and :class:`codimad.TransportError` when no answer arrives.
    """

    @abc.abstractmethod
    def server_info(self) -> ServerInfo:
        """The server's description (name, version, protocol, limits)."""

    @abc.abstractmethod
    def tasks(self) -> list[TaskInfo]:
        """One description per served task, with its default config."""

    @abc.abstractmethod
    def create(self, request: CreateBatch) -> BatchInfo:
        """Creates a session from a ``CreateBatch`` request; returns its BatchInfo."""

    @abc.abstractmethod
    def session_info(self, session_id: str) -> BatchInfo:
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

    def connect_args(self) -> tuple[str, dict[str, Any]]:
        """The address and keywords of :func:`codimad.connect` that open a twin of this transport.

        ``connect(url, **kwargs)`` opens a new, independent connection to the
        same server with the same options (token included). This is what a
        pickled or copied env carries instead of its connection.

        Raises:
            TypeError: This transport cannot be reopened from an address.
        """
        raise TypeError(f"{type(self).__name__} cannot be reopened in a copy or a pickle")

    def __reduce__(self) -> tuple[Any, ...]:
        # A copy is a new connection with the same options, never a shared
        # one: the transport's own class, called as `connect` would call it.
        url, kwargs = self.connect_args()
        cls = cast(Callable[..., Transport], type(self))
        return (functools.partial(cls, url, **kwargs), ())

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
