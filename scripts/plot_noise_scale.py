#!/usr/bin/env python3
"""Figure: CoDiMAD's task metric and collisions against its noise scale (docs/student.md).

Reads checkpoints/<task>/codimad-s<seed>/eval-val-noise<K>.json (the
validation seeds 10-12, from which the scale was chosen) and, for
K = 0.5 and 1, eval-noise0.5.json / eval.json (Table II's seeds 0-2), and
draws one panel per task: the metric (left axis) and collisions per
episode (right axis) of each student seed and their mean, against K.
Needs matplotlib (the client's `plot` extra).

    python3 scripts/plot_noise_scale.py [--out docs/img/noise_scale.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

TASKS = {"pursuit": "capture %", "box": "success %", "coverage": "coverage %"}
SCALES = ["0", "0.5", "1"]


def load(path: Path) -> tuple[float, float]:
    d = json.loads(path.read_text().strip().splitlines()[-1])
    return float(d["metric_mean"]), float(d["collisions_mean"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="checkpoints")
    ap.add_argument("--out", default="docs/img/noise_scale.png")
    a = ap.parse_args()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), constrained_layout=True)
    for ax, (task, label) in zip(axes, TASKS.items()):
        twin = ax.twinx()
        ks = [float(k) for k in SCALES]
        for s in range(3):
            d = Path(a.root, task, f"codimad-s{s}")
            val = [load(d / f"eval-val-noise{k}.json") for k in SCALES]
            test = [load(d / "eval-noise0.5.json"), load(d / "eval.json")]
            # (points, x, metric style, collision style, which seeds)
            for pts, xs, ms, cs, seeds in (
                (
                    val,
                    ks,
                    {"fmt": "o-", "color": "tab:blue", "alpha": 0.35},
                    {"fmt": "s--", "color": "tab:red", "alpha": 0.35},
                    "validation seeds",
                ),
                (
                    test,
                    [0.5, 1.0],
                    {"fmt": "D", "color": "navy", "ms": 5},
                    {"fmt": "D", "color": "darkred", "ms": 5, "mfc": "none"},
                    "Table II seeds",
                ),
            ):
                for axis, i, style, what in (
                    (ax, 0, ms, "metric"),
                    (twin, 1, cs, "collisions"),
                ):
                    style = dict(style)
                    fmt = style.pop("fmt")
                    legend = f"{what}, {seeds}" if s == 0 else None
                    axis.plot(xs, [p[i] for p in pts], fmt, label=legend, **style)
        ax.axvline(0.5, color="grey", lw=0.8, ls=":")
        ax.set_title(f"{task}: CoDiMAD, 3 students")
        ax.set_xlabel("noise scale K (1 = the paper's sampler)")
        ax.set_ylabel(label, color="tab:blue")
        twin.set_ylabel("collisions / episode", color="tab:red")
        ax.set_xticks(ks)
        ax.grid(alpha=0.3)
    h1, l1 = axes[0].get_legend_handles_labels()
    h2, l2 = axes[0].get_figure().axes[3].get_legend_handles_labels()
    fig.legend(
        h1 + h2,
        l1 + l2,
        loc="lower center",
        ncol=4,
        fontsize=8,
        bbox_to_anchor=(0.5, -0.12),
    )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=120, bbox_inches="tight")
    print(a.out)


if __name__ == "__main__":
    main()
