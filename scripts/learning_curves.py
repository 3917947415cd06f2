"""Validation learning curves of several `orchnet train` runs in one figure (docs/training.md).

Each RUN is a training folder with its metrics.csv; the figure shows validation recall@1 against the
training step for every run (with the validation chance level, dotted) and the training loss averaged
over windows of 50 steps underneath. Prints, per run, the best validation R@1 and its step.

  .venv/bin/python scripts/learning_curves.py RUN [RUN ...] --labels NAME [NAME ...] --out docs/img/curves.png
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np


def read_curve(run: Path) -> dict[str, np.ndarray]:
    """Steps and values of a run's metrics.csv: loss per step, validation R@1 and chance where validated."""
    path = run / "metrics.csv" if run.is_dir() else run
    if not path.is_file():
        raise SystemExit(f"error: {path}: not found (expected an `orchnet train --out` folder with metrics.csv)")
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    if not rows or "val_recall_1" not in rows[0]:
        raise SystemExit(f"error: {path}: expected orchnet's metrics.csv columns (step, loss, val_recall_1, ...)")
    val = [r for r in rows if r["val_recall_1"] not in ("", None)]
    return {
        "step": np.array([int(r["step"]) for r in rows]),
        "loss": np.array([float(r["loss"]) for r in rows]),
        "val_step": np.array([int(r["step"]) for r in val]),
        "val_r1": np.array([float(r["val_recall_1"]) for r in val]),
        "val_chance": np.array([float(r["val_chance_1"]) for r in val]),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--labels", nargs="+", help="one name per run (default: the folder names)")
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    ap.add_argument("--window", type=int, default=50, help="steps per loss average")
    args = ap.parse_args(argv)
    labels = args.labels or [r.name for r in args.runs]
    if len(labels) != len(args.runs):
        raise SystemExit(f"error: {len(labels)} labels for {len(args.runs)} runs")
    curves = [read_curve(r) for r in args.runs]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 6), sharex=True, height_ratios=[2, 1])
    for i, (name, c) in enumerate(zip(labels, curves)):
        top.plot(c["val_step"], 100 * c["val_r1"], "o-", ms=3, color=f"C{i}", label=name)
        if len(c["val_chance"]):
            top.axhline(100 * float(c["val_chance"].mean()), color=f"C{i}", ls=":", lw=1)
        k = max(1, min(args.window, len(c["loss"])))
        m = len(c["loss"]) // k
        if m:
            means = c["loss"][: m * k].reshape(m, k).mean(axis=1)
            bottom.plot(c["step"][k - 1 : m * k : k], means, color=f"C{i}", label=name)
        best = int(np.argmax(c["val_r1"])) if len(c["val_r1"]) else None
        if best is None:
            print(f"{name}: no validation in {args.runs[i]}")
        else:
            print(
                f"{name}: best validation R@1 {100 * c['val_r1'][best]:.1f} % at step {c['val_step'][best]} "
                f"(chance {100 * c['val_chance'][best]:.1f} %), last {100 * c['val_r1'][-1]:.1f} % at step "
                f"{c['val_step'][-1]}"
            )
    top.set_ylabel("validation recall@1 (%)")
    top.set_ylim(bottom=0)
    top.legend(fontsize=8, title="dotted: chance", title_fontsize=7)
    bottom.set_ylabel(f"loss (mean of {args.window})")
    bottom.set_xlabel("training step")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
