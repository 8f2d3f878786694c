"""Routes flat ``**task_config`` keywords to the ``common`` and ``task`` config sections."""

from __future__ import annotations

from typing import Any

from codimad.protocol import ConfigOverrides
from codimad.transport import Transport


def build_config(
    transport: Transport, task: str, task_config: dict[str, Any]
) -> ConfigOverrides | None:
    """The ``config`` override of a create request from flat keywords.

    ``horizon=300, capture_radius=8`` becomes
    ``{"common": {"horizon": 300}, "task": {"capture_radius": 8}}``; which
    section a key belongs to is read from the server's default config, so
    this never lags behind the server. An explicit ``config={...}`` keyword
    is merged in as it is.

    Raises:
        ValueError: A keyword is in neither section.
    """
    kw = dict(task_config)
    explicit = kw.pop("config", None) or {}
    if not kw:
        return explicit or None
    defaults = next(t["default_config"] for t in transport.tasks() if t["name"] == task)
    common: dict[str, Any] = dict(explicit.get("common", {}))
    section: dict[str, Any] = dict(explicit.get("task", {}))
    for key, value in kw.items():
        if key in defaults["common"]:
            common[key] = value
        elif key in defaults["task"] and key != "kind":
            section[key] = value
        else:
            known = sorted(set(defaults["common"]) | set(defaults["task"]) - {"kind"})
            raise ValueError(f"unknown config key {key!r} for task {task!r}; known: {known}")
    out: ConfigOverrides = {}
    if common:
        out["common"] = common
    if section:
        out["task"] = section
    return out
