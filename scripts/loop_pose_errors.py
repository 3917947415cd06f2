"""Relative-pose error of accepted loops against a simulated run's true poses (poses_true.txt).

`orchnet detect` scores its loops by the ground truth's same-lane rule (within r_th, same row label),
which counts a loop across a lane / headland label boundary as false even when it is metres from the
truth. A pose graph cares about the registered relative pose instead: this script compares each
accepted loop's T_match_query (the detect CSV) with the true one and counts the loops off by more than
1 m or 5 degrees (the definition `orchnet slam --json`'s `loops_wrong` uses).

    python scripts/loop_pose_errors.py LOOPS.csv --dataset QUERY_RUN [--map MAP_RUN] [--labels] [--json]

Both runs must be simulated ones (poses_true.txt one line per sweep; place_frames.txt when the scans
are place frames). `--labels` also reads each run's rows.txt (the row label of every sweep) and
reports the loops whose two frames carry different labels (`label_false`: what the same-row rule
counts as false), how far apart their frames truly are and how far off their registered pose is.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np


def true_poses(run: Path) -> np.ndarray:
    """(N, 4, 4) true poses of the run's frames (place frames when place_frames.txt exists)."""
    path = run / "poses_true.txt"
    if not path.is_file():
        print(f"error: {path}: not found (expected a simulated run's true poses)", file=sys.stderr)
        raise SystemExit(2)
    t = np.loadtxt(path, ndmin=2).reshape(-1, 3, 4)
    pf = run / "place_frames.txt"
    idx = np.loadtxt(pf, dtype=np.int64, ndmin=1) if pf.is_file() else np.arange(len(t))
    out = np.tile(np.eye(4), (len(idx), 1, 1))
    out[:, :3] = t[idx]
    return out


def _place_rows(run: Path, name: str, n_sweeps: int) -> np.ndarray:
    """Per place frame, the rows of `name` (one line per sweep), picked by place_frames.txt when it exists."""
    path = run / name
    if not path.is_file():
        print(f"error: {path}: not found (expected one row label per sweep)", file=sys.stderr)
        raise SystemExit(2)
    rows = np.loadtxt(path, ndmin=1)
    if len(rows) != n_sweeps:
        print(f"error: {path}: {len(rows)} lines for {n_sweeps} sweeps in poses_true.txt", file=sys.stderr)
        raise SystemExit(2)
    pf = run / "place_frames.txt"
    return rows[np.loadtxt(pf, dtype=np.int64, ndmin=1)] if pf.is_file() else rows


def row_labels(run: Path) -> np.ndarray:
    """(N,) row labels of the run's frames (place frames when place_frames.txt exists), from rows.txt."""
    n = len(np.loadtxt(run / "poses_true.txt", ndmin=2))
    return _place_rows(run, "rows.txt", n).astype(np.int64)


def pose_errors(rows: list[dict[str, str]], q_true: np.ndarray, m_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (degrees) error of each loop's T_match_query against the truth."""
    from orchnet.slam.metrics import relative_pose_error

    errs = []
    for r in rows:
        t = np.eye(4)
        t[:3] = np.array([float(r[f"t{i}{j}"]) for i in range(3) for j in range(4)]).reshape(3, 4)
        errs.append(relative_pose_error(t, m_true[int(r["match"])], q_true[int(r["query"])]))
    return np.array([e[0] for e in errs]), np.array([e[1] for e in errs])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("loops", type=Path)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--map", type=Path)
    ap.add_argument("--labels", action="store_true", help="also count the loops across a row-label boundary")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = list(csv.DictReader(args.loops.open()))
    q_true = true_poses(args.dataset)
    m_true = true_poses(args.map) if args.map else q_true
    trans, rot = pose_errors(rows, q_true, m_true)
    wrong = (trans > 1.0) | (rot > 5.0)
    out = {
        "loops": len(rows),
        "pose_wrong": int(wrong.sum()),
        "pose_correct_share": float(1 - wrong.mean()) if len(rows) else None,
        "translation_error_median_m": float(np.median(trans)) if len(rows) else None,
        "translation_error_max_m": float(trans.max()) if len(rows) else None,
        "rotation_error_max_deg": float(rot.max()) if len(rows) else None,
    }
    if args.labels:
        q_rows = row_labels(args.dataset)
        m_rows = row_labels(args.map) if args.map else q_rows
        qi = np.array([int(r["query"]) for r in rows], dtype=np.int64)
        mi = np.array([int(r["match"]) for r in rows], dtype=np.int64)
        other = q_rows[qi] != m_rows[mi] if len(rows) else np.zeros(0, dtype=bool)
        gap = np.linalg.norm(q_true[qi, :3, 3] - m_true[mi, :3, 3], axis=1) if len(rows) else np.zeros(0)
        out["label_false"] = int(other.sum())
        out["label_false_distance_m"] = [float(gap[other].min()), float(gap[other].max())] if other.any() else None
        out["label_false_pose_error_max_m"] = float(trans[other].max()) if other.any() else None
    print(json.dumps(out) if args.json else "  ".join(f"{k}: {v}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
