"""Relative-pose error of accepted loops against a simulated run's true poses (poses_true.txt).

`orchnet detect` scores its loops by the ground truth's same-lane rule (within r_th, same row label),
which counts a loop across a lane / headland label boundary as false even when it is metres from the
truth. A pose graph cares about the registered relative pose instead: this script compares each
accepted loop's T_match_query (the detect CSV) with the true one and counts the loops off by more than
1 m or 5 degrees (the definition `orchnet slam --json`'s `loops_wrong` uses).

    python scripts/loop_pose_errors.py LOOPS.csv --dataset QUERY_RUN [--map MAP_RUN] [--json]

Both runs must be simulated ones (poses_true.txt one line per sweep; place_frames.txt when the scans
are place frames).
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
    print(json.dumps(out) if args.json else "  ".join(f"{k}: {v}" for k, v in out.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
