"""Both transports (HTTP, zenoh): routes, server errors as exceptions, both body
encodings, the token; and what is particular to HTTP (the requests fallback).

The zenoh transport's own matters (addresses, discovery, choosing a server)
are in test_zenoh.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import requests
from conftest import ServerProcess, Servers, open_transport
from safetensors.numpy import save as st_save

from codimad import (
    ErrorCode,
    HttpTransport,
    RemoteBatch,
    ServerError,
    Transport,
    TransportError,
    connect,
)


def _status(url: str, http_status: int) -> int | None:
    """The status a ServerError carries: HTTP's, or none over zenoh."""
    return http_status if url.startswith("http") else None


def test_info_and_tasks(transport: Transport) -> None:
    info = transport.server_info()
    if isinstance(transport, HttpTransport):
        assert transport.health()
    else:
        assert info["server_id"] == transport.server_id  # type: ignore[attr-defined]
    assert info["protocol"] == 1
    assert set(info["tasks"]) == {"coverage", "pursuit", "box"}
    tasks = {t["name"]: t for t in transport.tasks()}
    assert tasks["coverage"]["default_config"]["common"]["horizon"] == 200


def test_server_errors_carry_code_and_message(url: str) -> None:
    with pytest.raises(ServerError) as e:
        RemoteBatch("coverage", 1, url=url, config={"common": {"n_robots": 99}})
    assert e.value.code == "invalid_config" and e.value.status == _status(url, 422)
    assert "n_robots" in e.value.message
    with pytest.raises(ServerError) as e:
        RemoteBatch("coverage", 0, url=url)
    assert e.value.is_code(ErrorCode.LIMIT_EXCEEDED)

    with RemoteBatch("pursuit", 2, url=url, views=("state",)) as b:
        with pytest.raises(ServerError) as e:
            b.transport.step(b.session_id, np.zeros((3, 3, 2), np.float32))
        assert e.value.code == "shape_mismatch"
        bad = np.zeros((2, 3, 2), np.float32)
        bad[1, 2, 0] = np.nan
        with pytest.raises(ServerError) as e:
            b.step(bad)
        assert e.value.code == "non_finite_action"
        # A body the Python client would never send: f64 actions.
        f64 = {"actions": np.zeros((2, 3, 2), np.float64)}
        if url.startswith("http"):
            r = requests.post(
                f"{url}/v1/sessions/{b.session_id}/step",
                data=st_save(f64),
                headers={"Content-Type": "application/octet-stream"},
                timeout=10,
            )
            assert r.status_code == 422 and r.json()["code"] == "wrong_dtype"
        else:
            with pytest.raises(ServerError) as e:
                b.transport._tensors(b.session_id, 1, f64)  # type: ignore[attr-defined]
            assert e.value.code == "wrong_dtype" and e.value.status is None
    with connect(url) as t, pytest.raises(ServerError) as e:
        t.session_info(b.session_id)
    assert e.value.code in ("unknown_session", "session_closed")
    with connect(url) as t:
        t.close_session(b.session_id)  # closing again is not an error
        with pytest.raises(ServerError) as e:
            t.step(b.session_id, np.zeros((2, 3, 2), np.float32))
        assert e.value.code in ("unknown_session", "session_closed")


def test_unknown_task_is_refused_by_the_client_and_the_server(transport: Transport) -> None:
    with pytest.raises(ValueError):
        RemoteBatch("soccer", 1, transport=transport)
    with pytest.raises(ServerError) as e:
        transport.create({"task": "soccer", "num_envs": 1})
    assert e.value.code == "unknown_task"


def test_disabled_autoreset_needs_reset(transport: Transport) -> None:
    with RemoteBatch(
        "coverage",
        1,
        transport=transport,
        views=("state",),
        autoreset="disabled",
        config={"common": {"horizon": 3}},
    ) as b:
        a = np.zeros((1, 3, 2), np.float32)
        for _ in range(3):
            out = b.step(a)
        assert out.truncated[0] and out.final_mask[0]
        assert out.episodes[0] is not None and out.episodes[0].length == 3
        with pytest.raises(ServerError) as e:
            b.step(a)
        http = isinstance(transport, HttpTransport)
        assert e.value.code == "needs_reset" and e.value.status == (409 if http else None)
        b.reset(mask=[True])
        b.step(a)


def test_connection_refused_is_a_transport_error() -> None:
    t = HttpTransport("http://127.0.0.1:9", timeout=2)
    with pytest.raises(TransportError):
        t.server_info()
    assert not t.health()


def test_connect_picks_the_transport_by_address() -> None:
    with pytest.raises(ValueError, match="unsupported server address"):
        connect("ftp://x")
    with pytest.raises(ValueError, match="unsupported server address"):
        connect("127.0.0.1:8765")
    # zenoh addresses, in each spelling, reach the zenoh transport.
    for addr in ("tcp/127.0.0.1:9", "zenoh:tcp/127.0.0.1:9", "zenoh://127.0.0.1:9"):
        with pytest.raises(TransportError, match="cannot reach a zenoh server"):
            connect(addr, connect_timeout=0.1)
    with pytest.raises(ValueError, match="TCP only"):
        connect("udp/127.0.0.1:7447")


@pytest.mark.parametrize("kind", ["http", "zenoh"])
@pytest.mark.parametrize("task", ["coverage", "pursuit", "box"])
def test_json_and_safetensors_bodies_carry_the_same_bits(
    servers: Servers, kind: str, task: str
) -> None:
    views = ("oracle_local", "oracle_global", "student", "state")
    cfg = {"common": {"horizon": 7}}
    rng = np.random.default_rng(0)
    binary = open_transport(f"{kind}-safetensors", servers)
    text = open_transport(f"{kind}-json", servers)
    with (
        RemoteBatch(
            task, 2, transport=binary, seed=5, views=views, autoreset="same_step", config=cfg
        ) as a,
        RemoteBatch(
            task, 2, transport=text, seed=5, views=views, autoreset="same_step", config=cfg
        ) as b,
    ):
        ra, rb = a.reset(seeds=[1, 2]), b.reset(seeds=[1, 2])
        assert ra.keys() == rb.keys()
        for k in ra:
            np.testing.assert_array_equal(ra[k], rb[k])
        ended = 0
        for _ in range(16):
            act = rng.uniform(-60, 60, (2, 3, 2)).astype(np.float32)
            ta, tb = a.step(act).tensors, b.step(act).tensors
            assert ta.keys() == tb.keys()
            for k in ta:
                assert ta[k].dtype == tb[k].dtype, k
                np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
            ended += int(ta["final_mask"].sum())
        assert ended >= 2  # same_step finals went through both encodings
    binary.close()
    text.close()


def test_requests_fallback_path(server_url: str) -> None:
    # Through a proxy, reset and step go through requests instead of the
    # urllib3 pool: same answers, same errors.
    fast, slow = HttpTransport(server_url), HttpTransport(server_url)
    slow._pool = None
    with (
        RemoteBatch("box", 2, transport=fast, seed=1, views=("student", "state")) as a,
        RemoteBatch("box", 2, transport=slow, seed=1, views=("student", "state")) as b,
    ):
        for x, y in (
            (a.reset(), b.reset()),
            (a.step(np.ones((2, 3, 2))).tensors, b.step(np.ones((2, 3, 2))).tensors),
        ):
            assert x.keys() == y.keys()
            for k in x:
                np.testing.assert_array_equal(x[k], y[k])
        with pytest.raises(ServerError) as e:
            slow.step(b.session_id, np.zeros((1, 3, 2), np.float32))
        assert e.value.code == "shape_mismatch"
    fast.close()
    slow.close()


@pytest.mark.parametrize("kind", ["http", "zenoh"])
def test_token(binary: Path, kind: str) -> None:
    with ServerProcess(binary, "--token", "s3cret") as server:
        url = server.url if kind == "http" else server.zenoh
        if kind == "http":
            anon: Transport = HttpTransport(url)
            assert anon.health()  # type: ignore[attr-defined] # /healthz needs no token
            with pytest.raises(ServerError) as e:
                anon.server_info()
            assert e.value.code == "unauthorized" and e.value.status == 401
        else:
            # Finding the server needs the token already (discovery answers
            # `unauthorized` too); a known server id skips discovery.
            with pytest.raises(ServerError) as e:
                connect(url)
            assert e.value.code == "unauthorized" and e.value.status is None
            with pytest.raises(ServerError) as e:
                connect(url, token="wrong")
            assert e.value.code == "unauthorized"
            with connect(url, token="s3cret") as t:
                sid = t.server_info()["server_id"]
            with pytest.raises(ServerError) as e:
                connect(f"{url}?server={sid}")
            assert e.value.code == "unauthorized"
            anon = connect(f"{url}?server={sid}", token="s3cret")
            anon._attachment = None  # type: ignore[attr-defined]
            with pytest.raises(ServerError) as e:
                anon.server_info()
            assert e.value.code == "unauthorized"
        with RemoteBatch("coverage", 1, url=url, token="s3cret", views=("state",)) as b:
            b.reset()
            b.step(np.zeros((1, 3, 2), np.float32))  # the hot path sends it too
            with pytest.raises(ServerError) as e:
                anon.step(b.session_id, np.zeros((1, 3, 2), np.float32))
            assert e.value.code == "unauthorized"
        anon.close()
