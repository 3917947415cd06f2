"""How far the verifier's fine GICP stage moves a registration after its coarse stage: the measured bound behind
LoopDetector.off_pose_margin_m (docs/loops.md, "Off-pose candidates skip the fine stage").

    python benchmarks/fine_stage_moves.py D/autumn [D/summer ...] [--every 1]

Streams each dataset through LoopDetector(verify=True, top_k=5) with its poses and every fine stage run
(off_pose_margin_m = None, as before the skip), records every candidate registration the detector asks for
(query and match scans), then registers each pair again stage by stage with the same Verifier: the seed yaw,
the coarse stage, its fitness (pairs below reject_below end there), the fine stage. Prints, per dataset and
over all, how many pairs ran a fine stage and the distance between the coarse and the fine pose's translation
(median, 90th and 99th percentile, largest), and the largest among the pairs the fine stage left at or above
the acceptance threshold. `--every N` re-registers every Nth recorded pair only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def record(dataset: Path) -> tuple[list[tuple], object]:
    """(every (query, match) PreparedScan pair LoopDetector.register_many was asked for over the whole run,
    the detector's Verifier)."""
    import torch

    from orchnet.data import load_sequence
    from orchnet.loops import LoopDetector

    torch.set_num_threads(1)
    seq = load_sequence(dataset)
    det = LoopDetector.from_checkpoint(None, verify=True, top_k=5)
    det.off_pose_margin_m = None
    v = det.verifier
    pairs: list[tuple] = []
    register_many = v.register_many

    def recording(query, matches, expects=None):
        pairs.extend((query, m) for m in matches)
        return register_many(query, matches, expects)

    v.register_many = recording
    for i in range(len(seq)):
        det.add(seq.scan(i), pose=np.asarray(seq.poses[i], dtype=np.float64))
    v.register_many = register_many
    return pairs, v


def moves(pairs: list[tuple], v, every: int) -> tuple[np.ndarray, np.ndarray]:
    """(metres the fine stage moved each pair that ran it, that pair's final fitness)."""
    from orchnet.loops.verify import yaw_matrix

    out, fits = [], []
    for q, m in pairs[::every]:
        t = yaw_matrix(v.seeds(q, m)[0])
        coarse = np.array(v.align(q, m, t, "coarse"), dtype=np.float64)
        if v.reject_below > 0 and v.fitness(q, m, coarse) < v.reject_below:
            continue
        fine = np.array(v.align(q, m, coarse, "fine"), dtype=np.float64)
        out.append(float(np.linalg.norm(fine[:3, 3] - coarse[:3, 3])))
        fits.append(v.fitness(q, m, fine))
    return np.array(out), np.array(fits)


def summary(name: str, mv: np.ndarray, fit: np.ndarray, threshold: float) -> None:
    if len(mv) == 0:
        print(f"  {name}: no pair ran a fine stage")
        return
    p50, p90, p99 = np.percentile(mv, [50, 90, 99])
    acc = mv[fit >= threshold]
    print(
        f"  {name}: {len(mv)} fine stages; moved median {p50:.3f} m, p90 {p90:.3f}, p99 {p99:.3f}, largest "
        f"{mv.max():.3f} m; largest among the {len(acc)} at fitness >= {threshold:g}: "
        f"{acc.max() if len(acc) else float('nan'):.3f} m"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", type=Path, nargs="+")
    ap.add_argument("--every", type=int, default=1, help="re-register every Nth recorded pair (default 1: all)")
    args = ap.parse_args()
    if args.every < 1:
        ap.error(f"--every {args.every}: expected a whole number >= 1")
    all_mv, all_fit, threshold = [], [], 0.8
    for d in args.datasets:
        pairs, v = record(d)
        mv, fit = moves(pairs, v, args.every)
        threshold = v.threshold
        print(f"{d}: {len(pairs)} registrations recorded")
        summary(str(d.name), mv, fit, threshold)
        all_mv.append(mv)
        all_fit.append(fit)
    summary("all", np.concatenate(all_mv), np.concatenate(all_fit), threshold)


if __name__ == "__main__":
    main()
