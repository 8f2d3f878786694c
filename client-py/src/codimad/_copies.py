"""Pickling and copying envs: a copy connects anew and opens its own server session.

An env's connection (sockets, locks, a zenoh session) cannot be copied, and
its server session must not be shared: two copies stepping one session would
step each other's robots. So an env pickles as what it was built from, the
server's address with its transport's options
(:meth:`~codimad.transport.Transport.connect_args`, token included) and its
constructor's arguments, and unpickling connects and creates a new session,
exactly as constructing a fresh env with those arguments would. ``copy.copy``
and ``copy.deepcopy`` go the same way (they use ``__reduce__`` too).
SuperSuit's vector constructors and Gymnasium's ``AsyncVectorEnv`` copy envs
with (cloud)pickle, which is what this is for.

The server-side state (the episode under way) is not copied: a copy starts
before its first ``reset()``, like a fresh env.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, TypeVar

from codimad._connect import connect
from codimad.transport import Transport


class _OwnsTransport(Protocol):
    _owns_transport: bool


_T = TypeVar("_T", bound=_OwnsTransport)


def reopen(
    cls: Callable[..., _T], address: tuple[str, dict[str, Any]], kwargs: dict[str, Any]
) -> _T:
    """A new ``cls(**kwargs)`` on a new connection to ``address``, which it owns and closes."""
    url, options = address
    transport = connect(url, **options)
    try:
        obj = cls(transport=transport, **kwargs)
    except BaseException:
        transport.close()
        raise
    obj._owns_transport = True
    return obj


def reduce_to(
    cls: type[Any],
    transport: Transport,
    kwargs: dict[str, Any],
    state: dict[str, Any] | None = None,
) -> tuple[Any, ...]:
    """The ``__reduce__`` value of an env of ``cls`` built with ``kwargs`` on ``transport``.

    ``state`` holds attributes to set on the copy after construction (e.g. a
    ``max_cycles`` changed by the caller).
    """
    return (reopen, (cls, transport.connect_args(), dict(kwargs)), state or None)
