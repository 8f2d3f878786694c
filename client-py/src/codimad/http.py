"""The HTTP transport: the server's ``/v1`` routes over keep-alive connections.

Reset and step bodies travel as safetensors by default (``encoding="safetensors"``),
or as JSON (``encoding="json"``, slower, for debugging and for the
congruence tests: both carry bitwise the same values).
"""

from __future__ import annotations

import json
from typing import Any, cast

import numpy as np
import numpy.typing as npt
import requests
import urllib3

from codimad import _wire
from codimad._types import Tensors
from codimad.errors import ServerError, TransportError
from codimad.protocol import BatchInfo, CreateBatch, ServerInfo, TaskInfo
from codimad.transport import Transport

_JSON = _wire.JSON


class HttpTransport(Transport):
    """A CoDiMAD server reached over HTTP/1.1.

    Args:
        url: The server's address, e.g. ``http://127.0.0.1:8765``.
        token: Bearer token, when the server was started with ``--token``.
        timeout: Seconds to wait for an answer.
        encoding: ``"safetensors"`` (default) or ``"json"`` for reset and step bodies.

    Example:
        >>> t = HttpTransport("http://127.0.0.1:8765")  # doctest: +SKIP
        >>> t.server_info()["protocol"]  # doctest: +SKIP
        1
    """

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        timeout: float = 60.0,
        encoding: str = "safetensors",
    ) -> None:
        _wire.check_encoding(encoding)
        self.url = url.rstrip("/")
        self.encoding = encoding
        self.timeout = timeout
        self._token = token
        self._http = requests.Session()
        # requests re-reads the proxy variables of the whole environment on
        # every request (a fifth of a small step's client time, measured):
        # resolve them once for this server instead. Same proxies, same
        # no_proxy rules; .netrc auth is not used (use ``token``).
        self._http.proxies = dict(requests.utils.get_environ_proxies(self.url))
        self._http.trust_env = False
        self._auth: dict[str, str] = {}
        if token is not None:
            self._auth["Authorization"] = f"Bearer {token}"
            self._http.headers.update(self._auth)
        # Reset and step, the hot path, go straight to a urllib3 pool (the
        # library under requests): requests' per-call machinery (prepare,
        # merge settings, hooks) costs a third of an M = 1 step on loopback
        # (measured: 1.20 -> 0.81 ms per step). Through a proxy, requests does it all.
        self._pool: urllib3.connectionpool.HTTPConnectionPool | None = None
        if not self._http.proxies:
            self._pool = urllib3.connection_from_url(self.url, maxsize=1)
        self._prefix = urllib3.util.parse_url(self.url).path or ""

    # ------------------------------------------------------------------ plumbing

    def _request(
        self,
        method: str,
        path: str,
        *,
        body: bytes | None = None,
        content_type: str | None = None,
        accept: str = _JSON,
        stream: bool = False,
    ) -> requests.Response:
        headers = {"Accept": accept}
        if content_type is not None:
            headers["Content-Type"] = content_type
        try:
            r = self._http.request(
                method,
                self.url + path,
                data=body,
                headers=headers,
                timeout=self.timeout,
                stream=stream,
            )
        except requests.RequestException as e:
            raise TransportError(f"{method} {path}: {e}") from e
        if r.status_code >= 400:
            raise _server_error(r)
        return r

    def _post(self, path: str, body: bytes, content_type: str, accept: str) -> bytes:
        """POSTs a reset/step body; returns the whole answer body."""
        if self._pool is None:
            r = self._request(
                "POST", path, body=body, content_type=content_type, accept=accept, stream=True
            )
            return _read_body(r)
        headers = {"Content-Type": content_type, "Accept": accept, **self._auth}
        try:
            r3 = self._pool.urlopen(
                "POST",
                self._prefix + path,
                body=body,
                headers=headers,
                retries=False,  # a step is not idempotent
                preload_content=False,
                timeout=urllib3.Timeout(total=self.timeout),
            )
            data = bytes(r3.read(decode_content=False))
            r3.release_conn()
        except urllib3.exceptions.HTTPError as e:
            raise TransportError(f"POST {path}: {e}") from e
        if r3.status >= 400:
            raise _error_from(r3.status, data)
        return data

    def _json(self, method: str, path: str, payload: Any = None) -> Any:
        body = None if payload is None else json.dumps(payload).encode()
        r = self._request(method, path, body=body, content_type=_JSON if body else None)
        try:
            return r.json()
        except ValueError as e:
            raise TransportError(f"{method} {path}: answer is not JSON: {e}") from e

    def _tensors(self, path: str, tensors: dict[str, npt.NDArray[Any]]) -> Tensors:
        media = _wire.media_type(self.encoding)
        data = self._post(path, _wire.encode_request(tensors, self.encoding), media, media)
        return _wire.decode_answer(data, self.encoding, f"POST {path}")

    # ------------------------------------------------------------------ routes

    def health(self) -> bool:
        """Whether ``/healthz`` answers ok."""
        try:
            return bool(self._json("GET", "/healthz").get("status") == "ok")
        except TransportError:
            return False

    def server_info(self) -> ServerInfo:  # noqa: D102 - documented in Transport
        return cast(ServerInfo, dict(self._json("GET", "/v1/info")))

    def tasks(self) -> list[TaskInfo]:  # noqa: D102
        return list(self._json("GET", "/v1/tasks")["tasks"])

    def create(self, request: CreateBatch) -> BatchInfo:  # noqa: D102
        return cast(BatchInfo, dict(self._json("POST", "/v1/sessions", request)))

    def session_info(self, session_id: str) -> BatchInfo:  # noqa: D102
        return cast(BatchInfo, dict(self._json("GET", f"/v1/sessions/{session_id}")))

    def reset(  # noqa: D102
        self,
        session_id: str,
        seeds: npt.NDArray[np.uint64] | None = None,
        mask: npt.NDArray[np.bool_] | None = None,
    ) -> Tensors:
        t = _wire.reset_tensors(seeds, mask)
        return self._tensors(f"/v1/sessions/{session_id}/reset", t)

    def step(self, session_id: str, actions: npt.NDArray[np.float32]) -> Tensors:  # noqa: D102
        return self._tensors(f"/v1/sessions/{session_id}/step", _wire.step_tensors(actions))

    def close_session(self, session_id: str) -> None:  # noqa: D102
        try:
            self._request("DELETE", f"/v1/sessions/{session_id}")
        except ServerError as e:
            if e.code not in ("unknown_session", "session_closed"):
                raise

    def connect_args(self) -> tuple[str, dict[str, Any]]:  # noqa: D102 - see Transport
        return self.url, {"token": self._token, "timeout": self.timeout, "encoding": self.encoding}

    def close(self) -> None:
        """Closes the keep-alive connections."""
        self._http.close()
        if self._pool is not None:
            self._pool.close()


def _read_body(r: requests.Response) -> bytes:
    """The whole body of a streamed response in one read.

    ``Response.content`` assembles a large body from 10 KiB ``iter_content``
    chunks; one ``raw.read`` is about twice as fast on a 3 MiB step answer
    (measured on loopback: 18 ms -> 8 ms per M = 64 student step, as fast as
    ``http.client``). The server never compresses, so there is nothing to decode.
    """
    try:
        if r.headers.get("Content-Encoding"):
            return r.content
        try:
            return bytes(r.raw.read(decode_content=False))
        except Exception as e:  # urllib3's protocol and timeout errors
            raise TransportError(f"reading the answer failed: {e}") from e
    finally:
        r.close()


def _server_error(r: requests.Response) -> ServerError:
    return _error_from(r.status_code, r.content)


def _error_from(status: int, body: bytes) -> ServerError:
    """The server's ``{"code", "message"}`` answer as an exception."""
    err = _wire.error_from(body, status)
    if err is not None:
        return err
    text = body[:200].decode(errors="replace")
    return ServerError("internal", f"HTTP {status}: {text}", status)
