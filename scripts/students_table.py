#!/usr/bin/env python3
"""Table II rows of the shipped students from their evaluations.

Reads checkpoints/<task>/<kind>-s<seed>/eval.json (the last line of
`codimad eval --seeds 3 --episodes 200 --json`) and prints, per task and
kind, the mean over the student seeds of each seed's mean over its 600
episodes, with a 95 % confidence interval over the seeds (Student's t).
`--eval eval-noise0.5.json` reads another evaluation of the same folders
(there: the diffusion students at noise scale 0.5), `--kinds` names the
students to list.

    python3 scripts/students_table.py [--tasks pursuit box] [--eval FILE] [--kinds K ...]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path

# Two-sided 95 % quantiles of Student's t by degrees of freedom.
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571}
KINDS = ["codimad", "bc-rnn", "codimad-no-rnn"]


def cell(values: list[float]) -> str:
    m = statistics.fmean(values)
    if len(values) < 2:
        return f"{m:.2f} (1 seed)"
    half = T95.get(len(values) - 1, 1.96) * statistics.stdev(values) / math.sqrt(len(values))
    return f"{m:.2f} ± {half:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["coverage", "pursuit", "box"])
    ap.add_argument("--root", default="checkpoints")
    ap.add_argument("--eval", default="eval.json", help="the evaluation file in each folder")
    ap.add_argument("--kinds", nargs="+", default=KINDS, choices=KINDS)
    a = ap.parse_args()
    print("| task | student | seeds | metric % (95 % CI over seeds) | collisions / episode | per seed (metric / collisions) |")
    print("|---|---|---|---|---|---|")
    for task in a.tasks:
        for kind in a.kinds:
            rows = []
            for d in sorted(Path(a.root, task).glob(f"{kind}-s*")):
                f = d / a.eval
                if d.name[len(kind) + 2 :].isdigit() and f.exists():
                    rows.append(json.loads(f.read_text().strip().splitlines()[-1]))
            if not rows:
                continue
            met = [r["metric_mean"] for r in rows]
            col = [r["collisions_mean"] for r in rows]
            per = ", ".join(f"{m:.1f} / {c:.2f}" for m, c in zip(met, col))
            print(f"| {task} | {kind} | {len(rows)} | {cell(met)} | {cell(col)} | {per} |")


if __name__ == "__main__":
    main()
