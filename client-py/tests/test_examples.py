"""The examples run, and the CEM example's return really improves."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(server_url: str, script: str, *args: str) -> str:
    p = subprocess.run(
        [sys.executable, str(EXAMPLES / script), "--url", server_url, *args],
        check=True,
        capture_output=True,
        text=True,
        env={**os.environ, "CODIMAD_URL": server_url},
        timeout=300,
    )
    return p.stdout


def test_random_agent(url: str) -> None:
    # Over both transports: an example's --url takes a zenoh address as well.
    out = _run(url, "random_agent.py", "--episodes", "1", "--envs", "2")
    for task in ("coverage", "pursuit", "box"):
        assert f"pettingzoo {task}" in out and f"vector     {task}" in out


def test_cem_improves_the_return(server_url: str) -> None:
    out = _run(server_url, "train_cem.py", "--generations", "8")
    first, last = map(float, re.findall(r"seeds: (-?[\d.]+) -> (-?[\d.]+)", out)[0])
    assert last > first + 5, out
