"""Opening a transport from a server address.

This is the one module that knows every back end (:mod:`codimad.http`,
:mod:`codimad.zenoh`).
"""

from __future__ import annotations

import re
from typing import Any

from codimad.transport import Transport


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
