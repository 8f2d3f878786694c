"""Shared fixtures: the server under test and the `codimad` binary.

The project's test command (scripts/test.sh) starts `codimad serve` on a free
loopback port and passes it as ``$CODIMAD_URL``. Run by hand without it, the
session starts ``target/release/codimad serve`` itself (and stops it), or
skips every server test when the binary is missing.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from codimad import HttpTransport, Transport

REPO = Path(__file__).resolve().parents[2]

#: Every client back end the congruence tests run on, by name. A zenoh
#: transport, once the server has one, is one more entry here.
TRANSPORTS: dict[str, Callable[[str], Transport]] = {
    "http-safetensors": lambda url: HttpTransport(url, encoding="safetensors"),
    "http-json": lambda url: HttpTransport(url, encoding="json"),
}


def codimad_binary() -> Path | None:
    p = Path(os.environ.get("CODIMAD_BIN", REPO / "target" / "release" / "codimad"))
    return p if p.is_file() else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def server_url() -> Iterator[str]:
    url = os.environ.get("CODIMAD_URL")
    if url:
        yield url
        return
    binary = codimad_binary()
    if binary is None:
        pytest.skip("no server: set CODIMAD_URL or build target/release/codimad")
    url = f"http://127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [str(binary), "serve", "--http", url.removeprefix("http://")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        t = HttpTransport(url)
        for _ in range(200):
            if t.health():
                break
            if proc.poll() is not None:
                pytest.fail(f"codimad serve exited with {proc.returncode}")
            time.sleep(0.05)
        t.close()
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.fixture()
def transport(server_url: str) -> Iterator[HttpTransport]:
    t = HttpTransport(server_url)
    yield t
    t.close()


@pytest.fixture(scope="session")
def binary() -> Path:
    b = codimad_binary()
    if b is None:
        pytest.skip("target/release/codimad is not built")
    return b
