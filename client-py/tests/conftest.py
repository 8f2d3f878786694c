"""Shared fixtures: the server under test and the `codimad` binary.

The project's test command (scripts/test.sh) starts `codimad serve` on free
loopback ports, HTTP and zenoh, and passes them as ``$CODIMAD_URL``
(``http://127.0.0.1:PORT``) and ``$CODIMAD_ZENOH`` (``tcp/127.0.0.1:PORT``).
Run by hand without them, the session starts ``target/release/codimad serve
--zenoh ...`` itself (and stops it), or skips every server test when the
binary is missing. With ``$CODIMAD_URL`` but no ``$CODIMAD_ZENOH``, the zenoh
variants are skipped.

Tests that take the ``url`` fixture run once per transport (``http``,
``zenoh``); ``server_url`` is the HTTP address alone, for HTTP-only tests.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from codimad import HttpTransport, Transport

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Servers:
    """The addresses of the server under test, one per transport."""

    http: str
    zenoh: str | None  # "zenoh:tcp/127.0.0.1:PORT", or None where not served

    def address(self, kind: str) -> str:
        if kind == "http":
            return self.http
        if self.zenoh is None:
            pytest.skip("no zenoh endpoint: set CODIMAD_ZENOH next to CODIMAD_URL")
        return self.zenoh


def _zenoh_transport(url: str, encoding: str) -> Transport:
    from codimad.zenoh import ZenohTransport

    return ZenohTransport(url, encoding=encoding)


#: Every client back end the congruence tests run on, by name: which of the
#: server's addresses it needs, and how to open it there.
TRANSPORTS: dict[str, tuple[str, Callable[[str], Transport]]] = {
    "http-safetensors": ("http", lambda url: HttpTransport(url, encoding="safetensors")),
    "http-json": ("http", lambda url: HttpTransport(url, encoding="json")),
    "zenoh-safetensors": ("zenoh", lambda url: _zenoh_transport(url, "safetensors")),
    "zenoh-json": ("zenoh", lambda url: _zenoh_transport(url, "json")),
}


def open_transport(name: str, servers: Servers) -> Transport:
    """Opens the back end ``name`` of :data:`TRANSPORTS` on the server under test."""
    kind, make = TRANSPORTS[name]
    return make(servers.address(kind))


def codimad_binary() -> Path | None:
    p = Path(os.environ.get("CODIMAD_BIN", REPO / "target" / "release" / "codimad"))
    return p if p.is_file() else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zenoh_url(endpoint: str) -> str:
    """``zenoh:tcp/...`` out of ``tcp/...`` (either form accepted)."""
    return endpoint if endpoint.startswith("zenoh:") else f"zenoh:{endpoint}"


class ServerProcess:
    """A `codimad serve` on free loopback ports, HTTP and zenoh; stop() ends it."""

    def __init__(self, binary: Path, *args: str) -> None:
        port, zport = free_port(), free_port()
        self.url = f"http://127.0.0.1:{port}"
        self.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
        self.proc = subprocess.Popen(
            [
                str(binary),
                "serve",
                "--http",
                f"127.0.0.1:{port}",
                "--zenoh",
                f"tcp/127.0.0.1:{zport}",
                *args,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            t = HttpTransport(self.url)
            for _ in range(200):
                if t.health():  # (a ZenohTransport waits for its route itself)
                    break
                if self.proc.poll() is not None:
                    pytest.fail(f"codimad serve exited with {self.proc.returncode}")
                time.sleep(0.05)
            t.close()
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@pytest.fixture(scope="session")
def servers() -> Iterator[Servers]:
    url = os.environ.get("CODIMAD_URL")
    if url:
        z = os.environ.get("CODIMAD_ZENOH")
        yield Servers(url, zenoh_url(z) if z else None)
        return
    binary = codimad_binary()
    if binary is None:
        pytest.skip("no server: set CODIMAD_URL or build target/release/codimad")
    with ServerProcess(binary) as s:
        yield Servers(s.url, s.zenoh)


@pytest.fixture(scope="session")
def server_url(servers: Servers) -> str:
    """The HTTP address of the server under test."""
    return servers.http


@pytest.fixture(params=["http", "zenoh"])
def url(request: pytest.FixtureRequest, servers: Servers) -> str:
    """The server under test's address, once per transport."""
    return servers.address(str(request.param))


@pytest.fixture(params=["http", "zenoh"])
def transport(request: pytest.FixtureRequest, servers: Servers) -> Iterator[Transport]:
    """An open transport to the server under test, once per transport."""
    name = {"http": "http-safetensors", "zenoh": "zenoh-safetensors"}[str(request.param)]
    t = open_transport(name, servers)
    yield t
    t.close()


@pytest.fixture(scope="session")
def binary() -> Path:
    b = codimad_binary()
    if b is None:
        pytest.skip("target/release/codimad is not built")
    return b
