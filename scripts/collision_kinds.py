#!/usr/bin/env python3
"""What a team collides with: collision starts split by kind, from replay files.

    codimad eval --task T --policy KIND:DIR --seeds 1 --episodes 200 \
        --save-episodes REPLAYS --save-max 200
    python3 scripts/collision_kinds.py REPLAYS [--tolerance 0.25] [--json]

A collision start is a contact that was not there one step before
(docs/tasks.md, "Collisions"): a robot within `2 r + tolerance` of a
teammate, within `tolerance` of a wall, or within `tolerance` of an obstacle
(r the robot radius, the tolerance `common.contact_tolerance`, 0.25 by
default). The simulation counts them without saying what was touched; this
script recomputes the contacts of every saved frame from the robots'
positions and the scene's obstacles, splits the new ones by kind, and
checks that they add up to the counter the frames carry (`collisions`).
Frames are f32 positions printed as JSON, so a contact exactly at the
threshold may be classified differently from the simulation: the mismatch
is reported, never hidden.

It also reports the smallest gap between two robots per step (how close
the team comes to a teammate without touching), as quantiles; the
proximity shaping cost of the frames by kind (docs/tasks.md, "Proximity
shaping", at `--margin`); and the steps spent in contact by kind, with
their ratio to the collision starts: how long a contact lasts, so that a
team that brushes an obstacle again and again (many starts, short
contacts) is told from one that rests against it.

Standard library only.
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import sys
from pathlib import Path
from typing import Any

KINDS = ("teammate", "wall", "obstacle")


def read_replay(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The header and the frames of one replay file (.jsonl or .jsonl.gz)."""
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt") as f:
        lines = [json.loads(line) for line in f if line.strip()]
    if not lines or lines[0].get("format") != "codimad-replay":
        raise ValueError(f"{path}: not a codimad replay file")
    return lines[0], lines[1:]


def rect_distance(p: tuple[float, float], rect: dict[str, Any]) -> float:
    """Euclidean distance from p to an axis-aligned rectangle (0 inside)."""
    (cx, cy), (hx, hy) = rect["center"], rect["half"]
    dx = max(abs(p[0] - cx) - hx, 0.0)
    dy = max(abs(p[1] - cy) - hy, 0.0)
    return math.hypot(dx, dy)


def contacts(pos: list[list[float]], scene: dict[str, Any], tol: float) -> set[tuple[str, int, int]]:
    """The contacts of one frame: (kind, robot, what) triples, a teammate
    pair once (the lower index first), as the simulation's contact masks."""
    r, size = scene["robot_radius"], scene["arena_size"]
    out: set[tuple[str, int, int]] = set()
    for i, p in enumerate(pos):
        for j in range(i + 1, len(pos)):
            if math.dist(p, pos[j]) <= 2.0 * r + tol:
                out.add(("teammate", i, j))
        for k, d in enumerate((p[0] - r, size - p[0] - r, p[1] - r, size - p[1] - r)):
            if d <= tol:
                out.add(("wall", i, k))
        for k, o in enumerate(scene["obstacles"]):
            if rect_distance((p[0], p[1]), o) - r <= tol:
                out.add(("obstacle", i, k))
    return out


def min_gap(pos: list[list[float]], r: float) -> float:
    """The smallest surface-to-surface gap between two robots."""
    return min(
        (math.dist(pos[i], pos[j]) - 2.0 * r for i in range(len(pos)) for j in range(i + 1, len(pos))),
        default=math.inf,
    )


def proximity(pos: list[list[float]], scene: dict[str, Any], margin: float) -> dict[str, float]:
    """The proximity shaping cost of one frame by kind (docs/tasks.md,
    "Proximity shaping"): 1 - gap / margin over the pairs within the margin."""
    r, size = scene["robot_radius"], scene["arena_size"]

    def near(gap: float) -> float:
        return max(0.0, 1.0 - max(gap, 0.0) / margin)

    out = dict.fromkeys(KINDS, 0.0)
    for i, p in enumerate(pos):
        out["teammate"] += sum(near(math.dist(p, q) - 2.0 * r) for q in pos[i + 1 :])
        out["wall"] += sum(near(g) for g in (p[0] - r, size - p[0] - r, p[1] - r, size - p[1] - r))
        out["obstacle"] += sum(near(rect_distance((p[0], p[1]), o) - r) for o in scene["obstacles"])
    return out


def episode_kinds(
    header: dict[str, Any], frames: list[dict[str, Any]], tol: float, margin: float
) -> dict[str, Any]:
    """Collision starts by kind in one episode, the counter's total, the
    per-step smallest teammate gaps and the proximity cost by kind."""
    scene = header["scene"]
    counts = dict.fromkeys(KINDS, 0)
    touching = dict.fromkeys(KINDS, 0)
    cost = dict.fromkeys(KINDS, 0.0)
    gaps: list[float] = []
    prev = contacts(frames[0]["state"]["positions"], scene, tol)
    for fr in frames[1:]:
        pos = fr["state"]["positions"]
        now = contacts(pos, scene, tol)
        for kind, _, _ in now - prev:
            counts[kind] += 1
        for kind, _, _ in now:
            touching[kind] += 1
        prev = now
        gaps.append(min_gap(pos, scene["robot_radius"]))
        for k, v in proximity(pos, scene, margin).items():
            cost[k] += v
    counted = frames[-1]["state"]["collisions"]
    return {
        "kinds": counts,
        "touching": touching,
        "counted": counted,
        "gaps": gaps,
        "cost": cost,
        "steps": len(frames) - 1,
    }


def quantile(xs: list[float], q: float) -> float:
    """The q-quantile of xs (nearest rank)."""
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("replays", type=Path, help="a folder of replay files (eval --save-episodes)")
    ap.add_argument("--tolerance", type=float, default=0.25, help="common.contact_tolerance of the run")
    ap.add_argument("--margin", type=float, default=5.0, help="common.proximity_margin for the cost")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args()
    files = sorted(p for p in a.replays.iterdir() if ".replay.jsonl" in p.name)
    if not files:
        print(f"error: no replay files in {a.replays}", file=sys.stderr)
        return 2
    totals = dict.fromkeys(KINDS, 0)
    cost = dict.fromkeys(KINDS, 0.0)
    touching = dict.fromkeys(KINDS, 0)
    counted = steps = 0
    gaps: list[float] = []
    policy = ""
    for f in files:
        header, frames = read_replay(f)
        policy = header.get("policy", "")
        ep = episode_kinds(header, frames, a.tolerance, a.margin)
        for k in KINDS:
            totals[k] += ep["kinds"][k]
            cost[k] += ep["cost"][k]
            touching[k] += ep["touching"][k]
        counted += ep["counted"]
        steps += ep["steps"]
        gaps.extend(ep["gaps"])
    n = len(files)
    found = sum(totals.values())
    out = {
        "policy": policy,
        "episodes": n,
        "collisions_per_episode": counted / n,
        "by_kind_per_episode": {k: totals[k] / n for k in KINDS},
        "share": {k: (totals[k] / found if found else 0.0) for k in KINDS},
        "recomputed_minus_counted": found - counted,
        "steps_per_episode": steps / n,
        "proximity_cost_per_episode": {k: cost[k] / n for k in KINDS},
        "contact_steps_per_episode": {k: touching[k] / n for k in KINDS},
        "steps_per_collision": {k: (touching[k] / totals[k] if totals[k] else 0.0) for k in KINDS},
        "min_teammate_gap_quantiles": {str(q): quantile(gaps, q) for q in (0.01, 0.05, 0.1, 0.25, 0.5)},
        "steps_with_teammate_gap_below": {str(g): sum(x < g for x in gaps) / len(gaps) for g in (0.25, 1.0, 2.0, 4.0)},
    }
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"{policy}: {n} episodes, {counted / n:.2f} collision starts per episode")
    for k in KINDS:
        print(f"  {k:9} {totals[k] / n:6.2f} per episode ({out['share'][k]:6.1%})")
    print(f"  recomputed minus counted: {found - counted} (over all episodes)")
    per = {k: round(cost[k] / n, 2) for k in KINDS}
    print(f"  proximity cost per episode at margin {a.margin} ({steps / n:.1f} steps): {per}")
    held = {k: round(out["steps_per_collision"][k], 2) for k in KINDS}
    print(f"  steps in contact per episode: { {k: round(touching[k] / n, 2) for k in KINDS} }; per collision start: {held}")
    print("  smallest teammate gap per step, quantiles:", out["min_teammate_gap_quantiles"])
    print("  share of steps with a teammate gap below:", out["steps_with_teammate_gap_below"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
