"""The zenoh transport: queries to a server's keys ``codimad/<server-id>/...``.

The server (``codimad serve --zenoh tcp/127.0.0.1:7447``) answers the same
requests as over HTTP, with the same bodies and the same ``{code, message}``
errors (docs/protocol.md, zenoh section):

==========================  ===================================  ===============
key (under ``codimad/ID/``)  query payload                        reply
==========================  ===================================  ===============
``info``                    none                                 ServerInfo JSON
``tasks``                   none                                 ``{"tasks"}``
``create``                  CreateBatch JSON                     BatchInfo JSON
``sessions/S/info``         none                                 BatchInfo JSON
``sessions/S/reset``        reset body (safetensors or JSON)     observations
``sessions/S/step``         step body (safetensors or JSON)      step body
``sessions/S/close``        none                                 ``{}``
==========================  ===================================  ===============

The query's encoding names the body's format; the attachment, a JSON object
``{"token": ...}``, carries the server's ``--token``. Every server answers
``codimad/*/info``: that is how a client finds the server id behind an
endpoint (:func:`discover`).

This client joins the zenoh network in *client* mode through one explicit
``tcp/HOST:PORT`` endpoint: it listens nowhere, and multicast and gossip
scouting are off, so no packet goes anywhere but that endpoint. Endpoints
must be loopback addresses unless ``allow_remote=True``.
"""

from __future__ import annotations

import ipaddress
import json
import re
import time
import urllib.parse
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import numpy.typing as npt

try:
    import zenoh
except ImportError as e:  # an optional dependency
    raise ImportError(
        "the zenoh transport needs the eclipse-zenoh package: pip install 'codimad[zenoh]'"
    ) from e

from codimad import _wire
from codimad._types import Tensors
from codimad.errors import ServerError, TransportError
from codimad.protocol import BatchInfo, CreateBatch, ServerInfo, TaskInfo
from codimad.transport import Transport

#: First chunk of every key.
KEY_ROOT = "codimad"

#: The key every server answers: how clients discover them.
DISCOVERY_KEY = "codimad/*/info"

_SERVER_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
# Session ids become a key chunk: refuse anything zenoh would read as a
# wildcard or a separator rather than sending it.
_SESSION_ID = re.compile(r"[A-Za-z0-9_-]{1,128}")

_ENCODINGS = {
    "safetensors": zenoh.Encoding.APPLICATION_OCTET_STREAM,
    "json": zenoh.Encoding.APPLICATION_JSON,
}

_FORMS = "zenoh:tcp/HOST:PORT, tcp/HOST:PORT or zenoh://HOST:PORT, optionally ?server=ID"


@dataclass(frozen=True)
class Locator:
    """A zenoh server address, parsed.

    Attributes:
        endpoint: The zenoh endpoint, ``tcp/HOST:PORT``.
        server_id: The server id asked for with ``?server=ID``, if any.
    """

    endpoint: str
    server_id: str | None = None


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an IP address or ``localhost``) is a loopback address."""
    host = host.removeprefix("[").removesuffix("]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_server_id(server_id: str) -> str:
    """``server_id`` when it is a valid key chunk (1 to 64 of ``A-Za-z0-9_-``)."""
    if not _SERVER_ID.fullmatch(server_id):
        raise ValueError(
            f"server id {server_id!r} must be 1 to 64 characters of A-Z, a-z, 0-9, '_', '-'"
        )
    return server_id


def parse_locator(url: str, *, allow_remote: bool = False) -> Locator:
    """Parses a zenoh server address.

    Args:
        url: ``zenoh:tcp/HOST:PORT``, ``tcp/HOST:PORT`` or ``zenoh://HOST:PORT``
            (all three mean the same TCP endpoint), optionally followed by
            ``?server=ID`` to pick one of several servers reachable there.
            IPv6 hosts go in brackets: ``tcp/[::1]:7447``.
        allow_remote: Accept hosts that are not loopback addresses.

    Returns:
        The endpoint and the server id asked for.

    Raises:
        ValueError: ``url`` is not one of these forms, names another
            protocol than TCP, or a non-loopback host without ``allow_remote``.
    """
    rest, _, query = url.partition("?")
    if rest.startswith("zenoh://"):
        rest = "tcp/" + rest.removeprefix("zenoh://")
    rest = rest.removeprefix("zenoh:")
    proto, slash, addr = rest.partition("/")
    if not slash:
        raise ValueError(f"bad zenoh address {url!r}: expected {_FORMS}")
    if proto != "tcp":
        raise ValueError(
            f"zenoh endpoint {rest!r} is not supported: the server speaks TCP only "
            "(use tcp/HOST:PORT)"
        )
    host, colon, port = addr.rpartition(":")
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"bad zenoh address {url!r}: expected {_FORMS} (PORT 1-65535)")
    if host.startswith("[") != host.endswith("]") or (":" in host and not host.startswith("[")):
        raise ValueError(f"bad zenoh address {url!r}: write IPv6 hosts in brackets, tcp/[::1]:PORT")
    if not allow_remote and not is_loopback(host):
        raise ValueError(
            f"zenoh endpoint {rest!r} is not a loopback address; pass allow_remote=True to use it"
        )
    server_id = None
    if query:
        try:
            params = urllib.parse.parse_qs(query, keep_blank_values=True, strict_parsing=True)
        except ValueError as e:
            raise ValueError(f"bad zenoh address {url!r}: {e}") from e
        unknown = sorted(set(params) - {"server"})
        if unknown:
            raise ValueError(f"bad zenoh address {url!r}: unknown option(s) {unknown}")
        if len(params["server"]) != 1:
            raise ValueError(f"bad zenoh address {url!r}: give ?server= once")
        server_id = check_server_id(params["server"][0])
    return Locator(f"tcp/{host}:{port}", server_id)


def client_config(endpoint: str, *, connect_timeout: float = 5.0) -> zenoh.Config:
    """The zenoh config of a client that reaches ``endpoint`` and nothing else.

    Client mode, no listener, no multicast or gossip scouting; opening the
    session keeps trying to connect for ``connect_timeout`` seconds, then fails.
    """
    c: zenoh.Config = zenoh.Config()
    for key, value in (
        ("mode", "client"),
        ("connect/endpoints", [endpoint]),
        ("listen/endpoints", []),
        ("scouting/multicast/enabled", False),
        ("scouting/gossip/enabled", False),
        ("connect/timeout_ms", max(0, round(connect_timeout * 1000))),
        ("connect/exit_on_failure", True),
    ):
        c.insert_json5(key, json.dumps(value))
    return c


def _open(endpoint: str, connect_timeout: float) -> zenoh.Session:
    try:
        return zenoh.open(client_config(endpoint, connect_timeout=connect_timeout))
    except zenoh.ZError as e:
        raise TransportError(
            f"cannot reach a zenoh server at {endpoint} (is `codimad serve --zenoh "
            f"{endpoint}` running?): {e}"
        ) from e


def _attachment(token: str | None) -> bytes | None:
    return None if token is None else json.dumps({"token": token}).encode()


def _body(key: str, reply: zenoh.Reply) -> bytes:
    """The payload of a reply, or the server's error raised."""
    ok = reply.ok
    if ok is not None:
        return ok.payload.to_bytes()
    err = reply.err
    data = b"" if err is None else err.payload.to_bytes()
    server_error = _wire.error_from(data)
    if server_error is not None:
        raise server_error
    # Not one of the server's errors: zenoh's own (a query timeout, ...).
    text = data[:200].decode(errors="replace")
    raise TransportError(f"zenoh query {key!r} failed: {text}")


def _first_reply(key: str, replies: zenoh.handlers.Handler[zenoh.Reply]) -> bytes:
    try:
        reply = replies.recv()
    except zenoh.ZError as e:  # the channel closed with no reply
        raise TransportError(
            f"no zenoh reply for {key!r}: no server answers this key "
            "(is it up, on this endpoint, with this server id?)"
        ) from e
    return _body(key, reply)


def _discover(
    session: zenoh.Session, attachment: bytes | None, wait: float
) -> tuple[list[ServerInfo], list[ServerError]]:
    """The infos of every server answering ``codimad/*/info``, and the refusals."""
    try:
        replies = session.get(
            DISCOVERY_KEY,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=wait,
            attachment=attachment,
        )
    except zenoh.ZError as e:
        raise TransportError(f"zenoh query {DISCOVERY_KEY!r} failed: {e}") from e
    infos: list[ServerInfo] = []
    refusals: list[ServerError] = []
    for reply in replies:
        try:
            info = json.loads(_body(DISCOVERY_KEY, reply))
        except ServerError as e:
            refusals.append(e)
            continue
        except (TransportError, ValueError):
            continue  # not a CoDiMAD server, or a timeout: nothing to list
        if isinstance(info, dict) and isinstance(info.get("server_id"), str):
            infos.append(cast(ServerInfo, info))
    infos.sort(key=lambda i: str(i["server_id"]))
    return infos, refusals


def discover(
    url: str,
    *,
    token: str | None = None,
    wait: float = 2.0,
    allow_remote: bool = False,
) -> list[ServerInfo]:
    """The ServerInfo of every CoDiMAD server reachable through a zenoh endpoint.

    Args:
        url: A zenoh address (:func:`parse_locator`); ``?server=`` is ignored.
        token: The servers' ``--token``; servers that refuse it are not listed.
        wait: Seconds to keep asking while no server answers yet (a server
            that has just started may not be routed at once).
        allow_remote: Accept non-loopback endpoints.

    Returns:
        One :class:`~codimad.protocol.ServerInfo` per server, sorted by ``server_id``.

    Example:
        >>> [i["server_id"] for i in discover("tcp/127.0.0.1:7447")]  # doctest: +SKIP
        ['lab-a', 'lab-b']
    """
    loc = parse_locator(url, allow_remote=allow_remote)
    session = _open(loc.endpoint, wait)
    try:
        deadline = time.monotonic() + wait
        while True:
            infos, _ = _discover(session, _attachment(token), max(0.1, min(wait, 2.0)))
            if infos or time.monotonic() >= deadline:
                return infos
            time.sleep(0.02)
    finally:
        session.close()


class ZenohTransport(Transport):
    """A CoDiMAD server reached over zenoh.

    Args:
        url: The endpoint the server listens on: ``zenoh:tcp/127.0.0.1:7447``
            (see :func:`parse_locator`), optionally ``?server=ID``.
        server_id: The server to talk to, among those reachable through
            ``url``. Default: the one in ``url``, else the only server that
            answers discovery (ValueError listing them when there are several).
        token: The server's ``--token``, if it was started with one.
        timeout: Seconds to wait for one reply.
        encoding: ``"safetensors"`` (default) or ``"json"`` for reset and step bodies.
        connect_timeout: Seconds to keep trying to reach the endpoint and to
            find the server on it (a server just started may need a moment).
        allow_remote: Accept an endpoint that is not a loopback address.

    Raises:
        ValueError: A bad address or server id, or several servers and no
            ``server_id``.
        TransportError: Nothing answers at the endpoint, or not the server asked for.
        ServerError: The server refused (e.g. ``unauthorized``: wrong token).

    Example:
        >>> t = ZenohTransport("zenoh:tcp/127.0.0.1:7447")  # doctest: +SKIP
        >>> t.server_id, t.server_info()["protocol"]  # doctest: +SKIP
        ('3f2a...', 1)
    """

    def __init__(
        self,
        url: str,
        *,
        server_id: str | None = None,
        token: str | None = None,
        timeout: float = 120.0,
        encoding: str = "safetensors",
        connect_timeout: float = 5.0,
        allow_remote: bool = False,
    ) -> None:
        loc = parse_locator(url, allow_remote=allow_remote)
        if server_id is not None:
            check_server_id(server_id)
            if loc.server_id is not None and loc.server_id != server_id:
                raise ValueError(
                    f"server id {server_id!r} contradicts the address's ?server={loc.server_id}"
                )
        self.endpoint = loc.endpoint
        self.encoding = _wire.check_encoding(encoding)
        self.timeout = timeout
        self._encoding = _ENCODINGS[encoding]
        self._attachment = _attachment(token)
        self._token = token
        self._connect_timeout = connect_timeout
        self._allow_remote = allow_remote
        self._queriers: dict[str, tuple[zenoh.Querier, zenoh.Querier]] = {}
        self._closed = False
        self._session = _open(self.endpoint, connect_timeout)
        try:
            self.server_id: str = self._find_server(server_id or loc.server_id, connect_timeout)
        except BaseException:
            self._session.close()
            raise

    def _find_server(self, wanted: str | None, wait: float) -> str:
        """The server id to use; waits up to ``wait`` s for the server's route."""
        deadline = time.monotonic() + wait
        if wanted is not None:
            self.server_id = wanted
            while True:
                try:
                    self.server_info()
                    return wanted
                except TransportError:
                    if time.monotonic() >= deadline:
                        raise
                time.sleep(0.02)
        while True:
            infos, refusals = _discover(self._session, self._attachment, max(0.1, min(wait, 2.0)))
            if infos:
                break
            if refusals:
                raise refusals[0]
            if time.monotonic() >= deadline:
                raise TransportError(
                    f"no CoDiMAD server answers {DISCOVERY_KEY!r} through {self.endpoint} "
                    f"(waited {wait:g} s)"
                )
            time.sleep(0.02)
        ids = [str(i["server_id"]) for i in infos]
        if len(ids) > 1:
            raise ValueError(
                f"{len(ids)} servers answer through {self.endpoint}: {', '.join(ids)}; "
                f"choose one with server_id=... or zenoh:{self.endpoint}?server=ID"
            )
        return ids[0]

    # ------------------------------------------------------------------ plumbing

    def _key(self, route: str) -> str:
        return f"{KEY_ROOT}/{self.server_id}/{route}"

    def _query(self, route: str, payload: bytes | None = None) -> bytes:
        key = self._key(route)
        try:
            replies = self._session.get(
                key,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self.timeout,
                payload=payload,
                encoding=None if payload is None else zenoh.Encoding.APPLICATION_JSON,
                attachment=self._attachment,
            )
        except zenoh.ZError as e:
            raise TransportError(f"zenoh query {key!r} failed: {e}") from e
        return _first_reply(key, replies)

    def _json(self, route: str, payload: Any = None) -> Any:
        body = None if payload is None else json.dumps(payload).encode()
        data = self._query(route, body)
        try:
            return json.loads(data)
        except ValueError as e:
            raise TransportError(f"{self._key(route)}: answer is not JSON: {e}") from e

    def _querier(self, session_id: str, op: int) -> zenoh.Querier:
        """The declared querier of a session's reset (0) or step (1).

        Declared once per session, so its route is resolved once, not on every step.
        """
        q = self._queriers.get(session_id)
        if q is None:
            if not _SESSION_ID.fullmatch(session_id):
                raise ValueError(f"{session_id!r} is not a session id")
            try:
                reset, step = (
                    self._session.declare_querier(
                        self._key(f"sessions/{session_id}/{name}"),
                        consolidation=zenoh.ConsolidationMode.NONE,
                        timeout=self.timeout,
                    )
                    for name in ("reset", "step")
                )
            except zenoh.ZError as e:
                raise TransportError(f"cannot declare a zenoh querier: {e}") from e
            q = self._queriers[session_id] = (reset, step)
        return q[op]

    def _tensors(self, session_id: str, op: int, tensors: dict[str, npt.NDArray[Any]]) -> Tensors:
        q = self._querier(session_id, op)
        key = str(q.key_expr)
        try:
            replies = q.get(
                payload=_wire.encode_request(tensors, self.encoding),
                encoding=self._encoding,
                attachment=self._attachment,
            )
        except zenoh.ZError as e:
            raise TransportError(f"zenoh query {key!r} failed: {e}") from e
        return _wire.decode_answer(_first_reply(key, replies), self.encoding, key)

    # ------------------------------------------------------------------ routes

    def server_info(self) -> ServerInfo:  # noqa: D102 - documented in Transport
        return cast(ServerInfo, dict(self._json("info")))

    def tasks(self) -> list[TaskInfo]:  # noqa: D102
        return list(self._json("tasks")["tasks"])

    def create(self, request: CreateBatch) -> BatchInfo:  # noqa: D102
        return cast(BatchInfo, dict(self._json("create", request)))

    def session_info(self, session_id: str) -> BatchInfo:  # noqa: D102
        if not _SESSION_ID.fullmatch(session_id):
            raise ValueError(f"{session_id!r} is not a session id")
        return cast(BatchInfo, dict(self._json(f"sessions/{session_id}/info")))

    def reset(  # noqa: D102
        self,
        session_id: str,
        seeds: npt.NDArray[np.uint64] | None = None,
        mask: npt.NDArray[np.bool_] | None = None,
    ) -> Tensors:
        return self._tensors(session_id, 0, _wire.reset_tensors(seeds, mask))

    def step(self, session_id: str, actions: npt.NDArray[np.float32]) -> Tensors:  # noqa: D102
        return self._tensors(session_id, 1, _wire.step_tensors(actions))

    def close_session(self, session_id: str) -> None:  # noqa: D102
        for q in self._queriers.pop(session_id, ()):
            q.undeclare()
        if not _SESSION_ID.fullmatch(session_id):
            return  # never a session: nothing to close
        try:
            self._query(f"sessions/{session_id}/close")
        except ServerError as e:
            if e.code not in ("unknown_session", "session_closed"):
                raise

    def connect_args(self) -> tuple[str, dict[str, Any]]:  # noqa: D102 - see Transport
        # The server id found by discovery is pinned: a copy talks to the
        # same server even if others have joined the network since.
        return f"zenoh:{self.endpoint}", {
            "server_id": self.server_id,
            "token": self._token,
            "timeout": self.timeout,
            "encoding": self.encoding,
            "connect_timeout": self._connect_timeout,
            "allow_remote": self._allow_remote,
        }

    def close(self) -> None:
        """Undeclares the queriers and closes the zenoh session."""
        if self._closed:
            return
        self._closed = True
        try:
            for qs in self._queriers.values():
                for q in qs:
                    q.undeclare()
            self._queriers.clear()
        finally:
            self._session.close()

    def __repr__(self) -> str:
        return (
            f"ZenohTransport({self.endpoint!r}, server_id={self.server_id!r}, "
            f"encoding={self.encoding!r})"
        )
