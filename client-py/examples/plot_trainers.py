"""Learning curves of the trainers' examples: training-episode coverage against wall-clock time.

Reads the ``--out`` JSON of ``sb3_ppo.py``, ``torchrl_mappo.py`` and
``rllib_ppo.py`` (any of them) and draws each run's training-episode metric
against minutes, with its held-out result and the random team's as marks
at the end. Needs matplotlib (``pip install 'codimad[plot]'``).

    python examples/plot_trainers.py sb3.json torchrl.json rllib.json --out trainers.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def curve(result: dict[str, Any]) -> tuple[list[float], list[float]]:
    """(minutes, metric %) of the rows that saw finished episodes."""
    rows = [r for r in result["progress"] if r.get("metric") is not None]
    return [r["wall_s"] / 60 for r in rows], [r["metric"] for r in rows]


def held_out(result: dict[str, Any]) -> tuple[float, float]:
    """(trained, random) mean metric on the held-out seeds."""
    if "trained_mean" in result:
        return result["trained_mean"], result["random_mean"]
    return result["trained"]["metric_mean"], result["random"]["metric_mean"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="+", help="JSON results of the examples")
    p.add_argument("--labels", default=None, help="comma separated, one per result")
    p.add_argument("--out", default="trainers.png", help="PNG (or .svg) to write")
    args = p.parse_args()
    labels = args.labels.split(",") if args.labels else [Path(r).stem for r in args.results]
    if len(labels) != len(args.results):
        p.error(f"{len(labels)} labels for {len(args.results)} results")
    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=130)
    for path, label in zip(args.results, labels, strict=True):
        result = json.loads(Path(path).read_text())
        x, y = curve(result)
        (line,) = ax.plot(x, y, label=f"{label} (training episodes)", lw=1.2, alpha=0.85)
        trained, random = held_out(result)
        end = result["train_s"] / 60
        ax.plot([end], [trained], "o", color=line.get_color(), ms=7)
        ax.annotate(f"{trained:.1f} %", (end, trained), textcoords="offset points", xytext=(6, -3))
        ax.plot([end], [random], "x", color=line.get_color(), ms=7)
    ax.plot([], [], "ko", label="held-out seeds, deterministic")
    ax.plot([], [], "kx", label="held-out seeds, random team")
    ax.set_xlabel("wall-clock time (min, 2-core machine)")
    ax.set_ylabel("coverage at episode end (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Coverage, N = 3, student view: Python trainers against codimad serve")
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
