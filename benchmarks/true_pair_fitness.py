"""Registration fitness of true revisits and of their lane-shifted look-alikes, per dataset (issue 21).

For every k-th anchor of each dataset, the database frame nearest to the anchor's true position among
its ground-truth positives (outside the window) is registered with the detector's default Verifier, and
so is the nearest frame of a neighbouring lane (a non-positive within 1.5 row spacings across), the
look-alike the aliasing tests guard against, and the query's own frame 1 m earlier in the same pass
(what the same place gives the verifier in this season, as a scale). Prints, per dataset, the
fitness quantiles of each and the share of true pairs at or above each threshold, so the
verifier's fitness scale can be compared between seasons and orchards without the descriptor's ranking in the way.

A QUERY@MAP argument pairs every k-th query frame with the map run's frames instead (across seasons).

Usage: python benchmarks/true_pair_fitness.py DATASET|QUERY@MAP [...] [--every 8] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def own_back(pos: np.ndarray, q: int) -> int:
    """The latest frame of the last 40 before q lying >= 1 m from it (the query's own earlier scan), or -1."""
    back = np.arange(q - 1, max(q - 40, -1), -1)
    far = back[np.linalg.norm(pos[back] - pos[q], axis=1) >= 1.0] if len(back) else back
    return int(far[0]) if len(far) else -1


def pairs_of(seq, gt, every: int, spacing: float) -> list[tuple[int, int, int, int]]:
    """(query, true match, lane look-alike or -1, own earlier frame >= 1 m back or -1) for every
    `every`-th anchor."""
    pos = seq.positions[:, :2]
    out = []
    for q in gt.anchors[::every]:
        q = int(q)
        pos_q = gt.positives_of(q)
        if len(pos_q) == 0:
            continue
        d = np.linalg.norm(pos[pos_q] - pos[q], axis=1)
        t = int(pos_q[np.argmin(d)])
        older = np.arange(max(q - gt.window, 0) if gt.window else q)
        dd = np.linalg.norm(pos[older] - pos[q], axis=1)
        cand = older[(dd > 0.5 * spacing) & (dd < 1.5 * spacing) & ~np.isin(older, gt.positives_of(q))]
        f = int(cand[np.argmin(np.linalg.norm(pos[cand] - pos[q], axis=1))]) if len(cand) else -1
        out.append((q, t, f, own_back(pos, q)))
    return out


def cross_pairs_of(seq, db, r_th: float, every: int, spacing: float) -> list[tuple[int, int, int, int]]:
    """The same four frames for every `every`-th frame of `seq` that has a map frame of its row within
    r_th (true match and look-alike from the map `db`, the own frame from `seq`)."""
    pos, dpos = seq.positions[:, :2], db.positions[:, :2]
    out = []
    for q in range(0, len(seq), every):
        d = np.linalg.norm(dpos - pos[q], axis=1)
        same = (db.rows == seq.rows[q]) & (d < r_th)
        if not same.any():
            continue
        t = int(np.flatnonzero(same)[np.argmin(d[same])])
        other = (d > 0.5 * spacing) & (d < 1.5 * spacing) & (db.rows != seq.rows[q])
        f = int(np.flatnonzero(other)[np.argmin(d[other])]) if other.any() else -1
        out.append((q, t, f, own_back(pos, q)))
    return out


def main() -> int:
    from orchnet.data import load_sequence
    from orchnet.groundtruth import dataset_gt_settings, loop_ground_truth
    from orchnet.loops.aliasing import AliasingSettings, row_spacing_of
    from orchnet.loops.verify import Verifier

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--every", type=int, default=8)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    ver = Verifier()
    report = {}
    for path in args.datasets:
        qpath, _, mpath = path.partition("@")
        seq = load_sequence(qpath)
        db = load_sequence(mpath) if mpath else seq
        gts = dataset_gt_settings(seq.meta) or {}
        spacing = row_spacing_of(seq.meta) or AliasingSettings().row_spacing
        if mpath:
            pairs = cross_pairs_of(seq, db, float(gts.get("r_th", 10.0)), args.every, spacing)
        else:
            pairs = pairs_of(seq, loop_ground_truth(seq.positions, seq.rows, **gts), args.every, spacing)
        t0 = time.perf_counter()
        cache: dict[int, object] = {}
        dcache: dict[int, object] = cache if not mpath else {}

        def prep(i: int, cache=cache, seq=seq):
            if i not in cache:
                cache[i] = ver.prepare(seq.scan(i))
            return cache[i]

        def dprep(i: int, cache=dcache, seq=db):
            if i not in cache:
                cache[i] = ver.prepare(seq.scan(i))
            return cache[i]

        true_fit, alias_fit, self_fit, npts = [], [], [], []
        for q, t, f, b in pairs:
            qs = prep(q)
            npts.append(len(qs.cloud))
            true_fit.append(ver.register(qs, dprep(t)).fitness)
            alias_fit.append(ver.register(qs, dprep(f)).fitness if f >= 0 else np.nan)
            self_fit.append(ver.register(qs, prep(b)).fitness if b >= 0 else np.nan)
        tf, af, sf = np.array(true_fit), np.array(alias_fit), np.array(self_fit)
        qs_ = [0.1, 0.25, 0.5, 0.75, 0.9]
        rec = {
            "pairs": len(pairs),
            "voxels_per_scan": float(np.mean(npts)),
            "true_quantiles": dict(zip(map(str, qs_), np.quantile(tf, qs_).round(3).tolist())),
            "lane_quantiles": dict(zip(map(str, qs_), np.nanquantile(af, qs_).round(3).tolist())),
            "true_at_or_above": {str(th): float(np.mean(tf >= th)) for th in (0.6, 0.7, 0.75, 0.8)},
            "lane_at_or_above": {str(th): float(np.nanmean(af >= th)) for th in (0.6, 0.7, 0.75, 0.8)},
            "own_pass_1m_quantiles": dict(zip(map(str, qs_), np.nanquantile(sf, qs_).round(3).tolist())),
            "true_over_own_quantiles": dict(zip(map(str, qs_), np.nanquantile(tf / sf, qs_).round(3).tolist())),
            "lane_over_own_quantiles": dict(zip(map(str, qs_), np.nanquantile(af / sf, qs_).round(3).tolist())),
            "true_beats_lane": float(np.nanmean((tf > af)[~np.isnan(af)])),
            "seconds": round(time.perf_counter() - t0, 1),
            "pairs_fitness": {"true": tf.round(4).tolist(), "lane": af.round(4).tolist(), "own": sf.round(4).tolist()},
        }
        report[path] = rec
        print(path, json.dumps({k: v for k, v in rec.items() if k != "pairs_fitness"}), flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
