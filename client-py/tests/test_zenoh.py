"""What is particular to the zenoh transport: addresses, the loopback-only
config, discovery and choosing among several servers, and its errors.

Everything both transports share (routes, server errors, bodies, the token,
the envs, congruence with Rust) runs over zenoh in the other test modules.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import ServerProcess, Servers, free_port

from codimad import RemoteBatch, ServerError, TransportError, connect
from codimad.zenoh import Locator, ZenohTransport, client_config, discover, parse_locator


def test_addresses_parse() -> None:
    for addr in ("zenoh:tcp/127.0.0.1:7447", "tcp/127.0.0.1:7447", "zenoh://127.0.0.1:7447"):
        assert parse_locator(addr) == Locator("tcp/127.0.0.1:7447")
    assert parse_locator("tcp/127.0.0.1:7447?server=lab-a_1") == Locator(
        "tcp/127.0.0.1:7447", "lab-a_1"
    )
    assert parse_locator("tcp/[::1]:1").endpoint == "tcp/[::1]:1"
    assert parse_locator("zenoh:tcp/localhost:7447").endpoint == "tcp/localhost:7447"
    assert parse_locator("tcp/10.1.2.3:7447", allow_remote=True).endpoint == "tcp/10.1.2.3:7447"


@pytest.mark.parametrize(
    ("addr", "why"),
    [
        ("udp/127.0.0.1:7447", "TCP only"),
        ("zenoh:quic/127.0.0.1:7447", "TCP only"),
        ("tcp/10.1.2.3:7447", "not a loopback address"),
        ("tcp/0.0.0.0:7447", "not a loopback address"),
        ("tcp/example.org:7447", "not a loopback address"),
        ("tcp/127.0.0.1", "PORT 1-65535"),
        ("tcp/127.0.0.1:0", "PORT 1-65535"),
        ("tcp/127.0.0.1:70000", "PORT 1-65535"),
        ("tcp/127.0.0.1:x", "PORT 1-65535"),
        ("tcp/:7447", "PORT 1-65535"),
        ("tcp/::1:7447", "brackets"),
        ("zenoh:", "bad zenoh address"),
        ("zenoh:127.0.0.1:7447", "bad zenoh address"),
        ("tcp/127.0.0.1:7447?server=a/b", "server id"),
        ("tcp/127.0.0.1:7447?server=", "server id"),
        ("tcp/127.0.0.1:7447?server=a&server=b", "once"),
        ("tcp/127.0.0.1:7447?id=a", "unknown option"),
    ],
)
def test_bad_addresses_are_refused_before_any_traffic(addr: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        connect(addr)


def test_the_client_config_stays_on_its_endpoint() -> None:
    c = client_config("tcp/127.0.0.1:7447", connect_timeout=2)
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("listen/endpoints")) == []
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False
    assert json.loads(c.get_json("connect/timeout_ms")) == 2000


def test_nothing_listening_is_a_transport_error() -> None:
    with pytest.raises(TransportError, match=r"cannot reach a zenoh server at tcp/127\.0\.0\.1:9"):
        ZenohTransport("zenoh:tcp/127.0.0.1:9", connect_timeout=0.2)


def test_an_unknown_server_id_is_a_transport_error(servers: Servers) -> None:
    url = servers.address("zenoh")
    with pytest.raises(TransportError, match=r"no zenoh reply for 'codimad/nobody/info'"):
        ZenohTransport(url, server_id="nobody", connect_timeout=0.3)
    with pytest.raises(ValueError, match="contradicts"):
        ZenohTransport(f"{url}?server=a", server_id="b")


def test_the_only_server_is_found_and_named(servers: Servers) -> None:
    url = servers.address("zenoh")
    (info,) = discover(url)
    with ZenohTransport(url) as t:
        assert t.server_id == info["server_id"] == t.server_info()["server_id"]
        assert repr(t).startswith("ZenohTransport('tcp/127.0.0.1:")
    with connect(f"{url}?server={info['server_id']}", encoding="json") as t:
        assert t.tasks()[0]["name"] == "coverage"
        with pytest.raises(ValueError, match="not a session id"):
            t.session_info("a*")
        with pytest.raises(ServerError) as e:
            t.session_info("0123")
        assert e.value.code in ("unknown_session", "not_found") and e.value.status is None


def test_several_servers_one_endpoint(binary: Path) -> None:
    # Two servers on one zenoh network (beta connects to alpha): both are
    # reachable through alpha's endpoint, so the client must be told which.
    with ServerProcess(binary, "--server-id", "alpha") as alpha:
        endpoint = alpha.zenoh.removeprefix("zenoh:")
        with ServerProcess(binary, "--server-id", "beta", "--zenoh-connect", endpoint) as beta:
            for url in (alpha.zenoh, beta.zenoh):
                assert [i["server_id"] for i in _discover_both(url)] == ["alpha", "beta"]
            with pytest.raises(ValueError, match=r"2 servers answer .*: alpha, beta; choose one"):
                connect(alpha.zenoh)
            a = np.full((2, 3, 2), 10.0, np.float32)
            with (
                ZenohTransport(alpha.zenoh, server_id="beta") as via_alpha,
                connect(f"{beta.zenoh}?server=beta") as direct,
                RemoteBatch("box", 2, transport=via_alpha, seed=3) as b1,
                RemoteBatch("box", 2, transport=direct, seed=3) as b2,
            ):
                assert via_alpha.server_info()["server_id"] == "beta"
                assert b1.session_id != b2.session_id  # both on beta
                with (
                    ZenohTransport(alpha.zenoh, server_id="alpha") as other,
                    pytest.raises(ServerError) as e,
                ):
                    other.session_info(b1.session_id)  # alpha does not hold it
                assert e.value.code == "unknown_session"
                np.testing.assert_array_equal(b1.reset()["student"], b2.reset()["student"])
                s1, s2 = b1.step(a).tensors, b2.step(a).tensors
                for k in s1:
                    np.testing.assert_array_equal(s1[k], s2[k], err_msg=k)


def _discover_both(url: str) -> list[dict[str, object]]:
    # The second server's route may take a moment to reach the first.
    for _ in range(50):
        infos = discover(url)
        if len(infos) == 2:
            break
    return infos


def test_closing_twice_and_after_close(servers: Servers) -> None:
    t = ZenohTransport(servers.address("zenoh"))
    b = RemoteBatch("coverage", 1, transport=t, views=("state",))
    b.step(np.zeros((1, 3, 2), np.float32))
    b.close()
    t.close_session(b.session_id)  # gone already: not an error
    t.close()
    t.close()
    with pytest.raises(TransportError):
        t.server_info()


def test_a_server_that_never_answers_times_out() -> None:
    # zenoh's own failures are error replies too, but not JSON: the query
    # timeout arrives as b"Timeout" (zenoh/string). That is a TransportError,
    # not a ServerError. A queryable that holds every query plays the server.
    import zenoh

    port = free_port()
    c = zenoh.Config()
    for key, value in (
        ("mode", "peer"),
        ("listen/endpoints", [f"tcp/127.0.0.1:{port}"]),
        ("connect/endpoints", []),
        ("scouting/multicast/enabled", False),
    ):
        c.insert_json5(key, json.dumps(value))
    held: list[object] = []
    with zenoh.open(c) as peer:
        peer.declare_queryable("codimad/mute/**", held.append)
        with pytest.raises(TransportError, match="'codimad/mute/info' failed: Timeout"):
            ZenohTransport(
                f"tcp/127.0.0.1:{port}", server_id="mute", timeout=0.3, connect_timeout=0.2
            )
        held.clear()
