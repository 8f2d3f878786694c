"""The five-line numpy loader of docs/dataset.md works on a real recording.

Records a few episodes with the shipped pursuit oracle through
``codimad record`` and runs the snippet exactly as the docs print it (with
the folder name replaced).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
ORACLE = REPO / "checkpoints" / "pursuit" / "oracle"


def _snippet() -> str:
    text = (REPO / "docs" / "dataset.md").read_text()
    section = text.split("## Loading it in Python", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "docs/dataset.md lost its Python snippet"
    return match.group(1)


def test_docs_snippet_loads_a_recorded_dataset(tmp_path: Path) -> None:
    binary = Path(os.environ.get("CODIMAD_BIN", REPO / "target" / "release" / "codimad"))
    if not binary.is_file():
        pytest.skip("target/release/codimad is not built")
    if not (ORACLE / "model.json").is_file():
        pytest.skip("no shipped pursuit oracle checkpoint")
    out = tmp_path / "data"
    subprocess.run(
        [
            str(binary),
            "record",
            "--oracle",
            str(ORACLE),
            "--episodes",
            "8",
            "--envs",
            "8",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["rows"] > 0, manifest
    code = _snippet()
    assert len(code.strip().splitlines()) <= 5
    scope: dict[str, object] = {}
    # The docs' own snippet, run as printed.
    exec(code.replace("runs/pursuit-data", str(out)), scope)
    obs = scope["obs"]
    act = scope["act"]
    assert isinstance(obs, np.ndarray) and isinstance(act, np.ndarray)
    assert obs.shape == (manifest["rows"], 4, 32, 32)
    assert obs.dtype == np.float32
    assert act.shape == (manifest["rows"], 2)
    assert np.isfinite(act).all()
