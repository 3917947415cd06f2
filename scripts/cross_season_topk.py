"""How often a model's top k holds a true map frame across seasons: each query of one run ranked against every frame
of another run of the same orchard (exact search), the share with a true frame among the first k.

    python scripts/cross_season_topk.py MAP_RUN QUERY_RUN [--checkpoint C] [--radius 3 10] [--k 1 5]
        [--split 973]

A map frame is true for a query when it lies within RADIUS metres (horizontal, the runs' poses) and carries the
same row label (rows.txt), the paper's rule without the window (two runs). With --split S the shares are also
given for queries 0..S-1 and S.. separately. The model is the shipped one unless --checkpoint names another.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def describe(det, seq) -> np.ndarray:
    return np.stack([det._describer(seq.scan(i), index=i) for i in range(len(seq))]).astype(np.float64)


def topk_truth(
    map_desc, map_xy, map_rows, q_desc, q_xy, q_rows, radius: float, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """((Q,) bool: a true map frame among the query's k nearest descriptors, (Q,) bool: the query has a true frame)."""
    d2 = ((q_desc[:, None, :] - map_desc[None, :, :]) ** 2).sum(-1)
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]
    gap = np.linalg.norm(q_xy[:, None, :] - map_xy[None, :, :], axis=-1)
    true = (gap < radius) & (q_rows[:, None] == map_rows[None, :])
    return np.take_along_axis(true, order, 1).any(1), true.any(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map_run", type=Path)
    ap.add_argument("query_run", type=Path)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--radius", type=float, nargs="+", default=[3.0, 10.0])
    ap.add_argument("--k", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--split", type=int, default=None)
    args = ap.parse_args()

    import torch

    from orchnet.data import load_sequence
    from orchnet.loops import LoopDetector

    torch.set_num_threads(2)
    det = LoopDetector.from_checkpoint(args.checkpoint, verify=False)
    runs = []
    for root in (args.map_run, args.query_run):
        seq = load_sequence(root)
        runs.append((describe(det, seq), np.asarray(seq.positions)[:, :2], np.asarray(seq.rows)))
    (md, mxy, mr), (qd, qxy, qr) = runs
    print(f"{args.query_run} against {args.map_run}: {len(qd)} queries, {len(md)} map frames")
    for radius in args.radius:
        for k in args.k:
            hit, has = topk_truth(md, mxy, mr, qd, qxy, qr, radius, k)
            parts = [("all", np.ones(len(qd), dtype=bool))]
            if args.split is not None:
                first = np.arange(len(qd)) < args.split
                parts += [(f"0..{args.split - 1}", first), (f"{args.split}..", ~first)]
            text = ", ".join(f"{name} {100 * hit[m & has].mean():.1f} % of {int((m & has).sum())}" for name, m in parts)
            print(f"  within {radius:g} m, same row, top {k}: {text}")


if __name__ == "__main__":
    main()
