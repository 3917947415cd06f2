"""Precision and recall of the verified loop detector on a dataset, with and without aliasing rejection.

Two steps, so that the expensive registrations run once and every setting is scored from them:

    # 1. register: for each query frame in [start, stop) its top-k database frames (the detector's
    #    growing database and window, or every frame of --map) are registered with the detector's
    #    Verifier; the best of them is also registered from the lane-shifted seeds
    .venv/bin/python scripts/verified_recall.py register --dataset D [--map M] [--start S] [--stop E] \
        [--top-k 5] [--verifier '{...}'] --dump OUT.npz
    # 2. score: replay the detector's decisions (orchnet.loops.aliasing.AliasingFilter, the code
    #    LoopDetector.add runs) over one or more dumps of consecutive frame ranges
    .venv/bin/python scripts/verified_recall.py score --dump A.npz B.npz [--aliasing '{...}'] \
        [--odometry none|truth|drift] [--grid] [--json OUT] [--plot PR.png]
    # both at once over every frame (the earlier form of this script)
    .venv/bin/python scripts/verified_recall.py --dataset D [--thresholds 0.85 0.9] [--json OUT]

Reported (score): R@1 of the descriptor alone and of the top-k list re-ranked by fitness (anchors
only); for the accepted loops, precision = true accepted / accepted and loop recall = anchors with
a true accepted loop / anchors queried, with and without the aliasing tests, at the default
fitness threshold and along a precision-recall curve over the threshold; why candidates were
rejected (counts per reason). A true loop: the match is a ground-truth positive of the query
(same row label, < r_th; for --map, a map frame so placed). `--grid` scores a grid of margins
and sequence lengths (choose them on one seed, report them on another).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

#: the best candidate's lane-shifted registrations are computed when its fitness reaches this
ALT_FLOOR = 0.6


# ---- step 1: registrations ---------------------------------------------------------------------
def register(args: argparse.Namespace) -> None:
    from orchnet.data import load_sequence
    from orchnet.groundtruth import dataset_gt_settings
    from orchnet.inference import load_model
    from orchnet.loops.aliasing import AliasingSettings, lane_alternatives, row_spacing_of
    from orchnet.loops.detector import _resolve_checkpoint
    from orchnet.loops.verify import Verifier

    ckpt = _resolve_checkpoint(args.checkpoint)
    model, cfg = load_model(ckpt)
    seq = load_sequence(args.dataset)
    db = load_sequence(args.map) if args.map else seq
    gts = dataset_gt_settings(seq.meta) or cfg.gt.model_dump()
    window = 0 if args.map else int(gts["window"])
    stop = len(seq) if args.stop is None else min(args.stop, len(seq))
    start = max(args.start, 0 if args.map else window + 1)
    frames = np.arange(start, stop)
    t0 = time.perf_counter()
    q_desc = _cached_describe(args.descriptors, model, seq, cfg)
    db_desc = _cached_describe(args.map_descriptors, model, db, cfg) if args.map else q_desc
    t_desc = time.perf_counter() - t0
    idx, dist = _topk(db_desc, q_desc, frames, args.top_k, None if args.map else window)
    ver = Verifier(**args.verifier)
    spacing = row_spacing_of(seq.meta) or AliasingSettings().row_spacing
    alias = AliasingSettings(row_spacing=spacing)
    n_alt = 2 * len(alias.lane_shifts)
    fit = np.full(idx.shape, -1.0)
    poses = np.zeros(idx.shape + (4, 4))
    alt_fit = np.full((len(frames), n_alt), -1.0)
    alt_ref = np.full((len(frames), n_alt), -1.0)
    alt_pose = np.zeros((len(frames), n_alt, 4, 4))
    alt_col = np.full(len(frames), -1, dtype=np.int64)
    q_cache: dict[int, object] = {}
    m_cache: dict[int, object] = {}
    t0 = time.perf_counter()
    n_reg = 0
    for r, j in enumerate(frames):
        q = q_cache.pop(int(j), None) or ver.prepare(seq.scan(int(j)))
        for c, m in enumerate(idx[r]):
            if m < 0:
                continue
            cache = m_cache if args.map else q_cache
            if int(m) not in cache:
                cache[int(m)] = ver.prepare(db.scan(int(m)))
            v = ver.register(q, cache[int(m)])
            fit[r, c], poses[r, c] = v.fitness, v.relative_pose
            n_reg += 1
        c = int(np.argmax(fit[r]))
        if fit[r, c] >= ALT_FLOOR and np.linalg.norm(poses[r, c, :3, 3]) <= ver.max_translation:
            cache = m_cache if args.map else q_cache
            alts = lane_alternatives(ver, q, cache[int(idx[r, c])], poses[r, c], alias)
            alt_fit[r] = [a.fitness for a in alts]
            alt_ref[r] = [a.reference for a in alts]
            alt_pose[r] = [a.relative_pose for a in alts]
            alt_col[r] = c
            n_reg += len(alts)
        if not args.map:
            q_cache[int(j)] = q  # a later query's candidate
        if len(m_cache) > 4000:
            m_cache.clear()
        for cache in (q_cache, m_cache):
            if len(cache) > 3000:
                for key in list(cache)[:1000]:
                    del cache[key]
        if r % 50 == 0:
            print(f"  {r}/{len(frames)} queries, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    t_reg = time.perf_counter() - t0
    np.savez(
        args.dump,
        frames=frames,
        idx=idx,
        dist=dist,
        fit=fit,
        poses=poses,
        alt_fit=alt_fit,
        alt_ref=alt_ref,
        alt_pose=alt_pose,
        alt_col=alt_col,
        q_desc=q_desc,
        db_desc=db_desc,
        q_poses=seq.poses,
        q_rows=seq.rows,
        db_poses=db.poses,
        db_rows=db.rows,
        cross=bool(args.map),
        info=json.dumps(
            {
                "dataset": str(args.dataset),
                "map": None if args.map is None else str(args.map),
                "checkpoint": str(ckpt),
                "gt": {k: gts[k] for k in ("r_th", "window", "warmup")},
                "window": window,
                "top_k": args.top_k,
                "verifier": ver.params(),
                "row_spacing": spacing,
                "lane_shifts": list(alias.lane_shifts),
                "registrations": n_reg,
                "seconds_registration": t_reg,
                "seconds_describe": t_desc,
            }
        ),
    )
    print(f"wrote {args.dump}: {len(frames)} queries, {n_reg} registrations in {t_reg:.0f} s", file=sys.stderr)


#: the seed of an odometry proposal in `near` dumps: the true relative pose moved by this much (x, y metres,
#: yaw radians), about the error an odometry prediction is allowed before the proposal is refused
NEAR_SEED_ERROR = (0.5, 0.5, np.deg2rad(2.0))


def near(args: argparse.Namespace) -> None:
    """Register every query frame against the database frames near its true position (odometry proposals).

    The detector proposes, once a loop gave it the map-to-odometry offset, the database frame
    nearest the query's predicted position and registers it from the predicted relative pose.
    That depends on the online state, so the replay looks the registration up here: for each
    query, the database frames (outside the window) within --near-m of its true position, every
    --stride-th of them, each registered (coarse + fine) from the true relative pose moved by
    NEAR_SEED_ERROR (a prediction that is not exact). With --requests (a JSON list of
    {"query", "frame", "seed"} that `score --missing` wrote: proposals the replay found no
    registration for) exactly those pairs are registered, from the detector's own seeds.
    """
    from orchnet.data import load_sequence
    from orchnet.groundtruth import dataset_gt_settings
    from orchnet.loops.aliasing import register_from
    from orchnet.loops.verify import Verifier, yaw_matrix

    seq = load_sequence(args.dataset)
    db = load_sequence(args.map) if args.map else seq
    gts = dataset_gt_settings(seq.meta) or {"window": 200}
    window = 0 if args.map else int(gts["window"])
    stop = len(seq) if args.stop is None else min(args.stop, len(seq))
    frames = np.arange(max(args.start, 0), stop)
    ver = Verifier(**args.verifier)
    err = yaw_matrix(NEAR_SEED_ERROR[2])
    err[:2, 3] = NEAR_SEED_ERROR[:2]
    db_xy = db.poses[:, :2, 3]
    requests: dict[int, list] = {}
    if args.requests is not None:
        for item in json.loads(args.requests.read_text()):
            requests.setdefault(int(item["query"]), []).append((int(item["frame"]), np.asarray(item["seed"])))
        frames = np.array(sorted(requests), dtype=np.int64)
    rows_idx, rows_fit, rows_pose = [], [], []
    cache: dict[int, object] = {}
    t0 = time.perf_counter()
    n_reg = 0
    for r, j in enumerate(frames):
        end = len(db) if args.map else max(0, int(j) - window)
        d = np.linalg.norm(db_xy[:end] - seq.poses[j, :2, 3], axis=1)
        if requests:
            pairs = requests[int(j)]
        else:
            pairs = [
                (int(m), np.linalg.inv(db.poses[m]) @ seq.poses[j] @ err) for m in np.flatnonzero(d <= args.near_m)
            ]
            pairs = pairs[:: args.stride]
        q = ver.prepare(seq.scan(int(j)))
        idx, fit, pose = [], [], []
        for m, seed in pairs:
            if int(m) not in cache:
                cache[int(m)] = ver.prepare(db.scan(int(m)))
            f, t = register_from(ver, q, cache[int(m)], seed, coarse=True)
            idx.append(int(m))
            fit.append(f)
            pose.append(t)
            n_reg += 1
        rows_idx.append(idx)
        rows_fit.append(fit)
        rows_pose.append(pose)
        if len(cache) > 3000:
            for key in list(cache)[:1000]:
                del cache[key]
        if r % 50 == 0:
            print(
                f"  {r}/{len(frames)} queries, {n_reg} registrations, {time.perf_counter() - t0:.0f} s", file=sys.stderr
            )
    width = max([len(i) for i in rows_idx] + [1])
    near_idx = np.full((len(frames), width), -1, dtype=np.int64)
    near_fit = np.full((len(frames), width), -1.0)
    near_pose = np.zeros((len(frames), width, 4, 4))
    for r in range(len(frames)):
        n = len(rows_idx[r])
        if n:
            near_idx[r, :n], near_fit[r, :n], near_pose[r, :n] = rows_idx[r], rows_fit[r], rows_pose[r]
    info = {
        "dataset": str(args.dataset),
        "map": None if args.map is None else str(args.map),
        "near_m": args.near_m,
        "stride": 1 if requests else args.stride,
        "seed_error": None if requests else list(NEAR_SEED_ERROR),
        "requests": bool(requests),
        "verifier": ver.params(),
        "registrations": n_reg,
        "seconds": time.perf_counter() - t0,
    }
    np.savez(args.dump, frames=frames, near_idx=near_idx, near_fit=near_fit, near_pose=near_pose, info=json.dumps(info))
    print(
        f"wrote {args.dump}: {len(frames)} queries, {n_reg} registrations in {info['seconds']:.0f} s", file=sys.stderr
    )


def _cached_describe(path, model, seq, cfg):
    """The dataset's descriptors, read from `path` when it exists (else computed, and saved there if given)."""
    from orchnet.inference import describe

    if path is not None and Path(path).is_file():
        desc = np.load(path)
        if desc.shape[0] == len(seq):
            return desc
    desc = describe(model, seq, cfg.model, progress=False)
    if path is not None:
        np.save(path, desc)
    return desc


def _topk(db_desc, q_desc, frames, k, window):
    """Top-k database frames per query (the detector's ranking: float64 L2, ties by frame index)."""
    from orchnet.evaluation.distances import topk

    if window is not None:
        return topk(q_desc, frames, k, window)
    d = np.sqrt(
        np.maximum(
            (q_desc[frames].astype(np.float64) ** 2).sum(1)[:, None]
            - 2 * q_desc[frames].astype(np.float64) @ db_desc.astype(np.float64).T
            + (db_desc.astype(np.float64) ** 2).sum(1)[None],
            0,
        )
    )
    idx = np.lexsort((np.broadcast_to(np.arange(d.shape[1]), d.shape), d), axis=1)[:, :k]
    return idx.astype(np.int64), np.take_along_axis(d, idx, axis=1)


# ---- step 2: scoring ---------------------------------------------------------------------------
def load_dumps(paths: list[Path]) -> dict:
    """Concatenate dumps of consecutive frame ranges of one dataset (checked: same dataset and settings)."""
    parts = [np.load(p) for p in paths]
    info = [json.loads(str(z["info"])) for z in parts]
    for i in info[1:]:
        if (i["dataset"], i["map"], i["top_k"], i["verifier"]) != (
            info[0]["dataset"],
            info[0]["map"],
            info[0]["top_k"],
            info[0]["verifier"],
        ):
            raise SystemExit("error: the dumps come from different datasets or settings")
    order = np.argsort([int(z["frames"][0]) if len(z["frames"]) else 0 for z in parts])
    parts = [parts[i] for i in order]
    out = {k: np.concatenate([z[k] for z in parts]) for k in ("frames", "idx", "dist", "fit", "poses")}
    out.update({k: np.concatenate([z[k] for z in parts]) for k in ("alt_fit", "alt_ref", "alt_pose", "alt_col")})
    for k in ("q_desc", "db_desc", "q_poses", "q_rows", "db_poses", "db_rows"):
        out[k] = parts[0][k]
    out["cross"] = bool(parts[0]["cross"])
    out["info"] = info[0]
    out["info"]["registrations"] = sum(i["registrations"] for i in info)
    out["info"]["seconds_registration"] = sum(i["seconds_registration"] for i in info)
    if np.any(np.diff(out["frames"]) <= 0):
        raise SystemExit("error: the dumps' frame ranges overlap")
    return out


def ground_truth(z: dict):
    """LoopGroundTruth of the dump's queries (positives: database frames; for a map, `orchnet detect --map`'s rule)."""
    from orchnet.commands.loops import map_ground_truth
    from orchnet.groundtruth import loop_ground_truth

    g = z["info"]["gt"]
    if z["cross"]:
        return map_ground_truth(z["db_poses"], z["q_poses"], float(g["r_th"]), float(z["info"]["row_spacing"]))
    return loop_ground_truth(
        z["q_poses"][:, :3, 3], z["q_rows"], r_th=float(g["r_th"]), window=int(g["window"]), warmup=int(g["warmup"])
    )


def drift_odometry(poses: np.ndarray, scale: float = 0.01, yaw_per_m: float = np.deg2rad(0.05)) -> np.ndarray:
    """Dead-reckoned poses from the true ones with a 1 % scale error and a yaw bias per metre (planar drift)."""
    out = np.empty_like(poses)
    out[0] = poses[0]
    for i in range(1, len(poses)):
        step = np.linalg.inv(poses[i - 1]) @ poses[i]
        d = float(np.linalg.norm(step[:3, 3]))
        c, s = np.cos(yaw_per_m * d), np.sin(yaw_per_m * d)
        bias = np.eye(4)
        bias[:2, :2] = [[c, -s], [s, c]]
        step = step.copy()
        step[:3, 3] *= 1 + scale
        out[i] = out[i - 1] @ step @ bias
    return out


def load_near(paths: list[Path], z: dict) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """{query frame: (database frames, fitness, T_match_query)} from `near` dumps of the same dataset."""
    out = {}
    for p in paths:
        n = np.load(p)
        info = json.loads(str(n["info"]))
        if (info["dataset"], info["map"]) != (z["info"]["dataset"], z["info"]["map"]):
            raise SystemExit(
                f"error: {p}: a near dump of {info['dataset']} (map {info['map']}), not of the dump's runs"
            )
        for r, j in enumerate(n["frames"]):
            keep = n["near_idx"][r] >= 0
            new = (n["near_idx"][r][keep], n["near_fit"][r][keep], n["near_pose"][r][keep])
            if int(j) in out:  # requests registered later come first (exact frames from the detector's seeds)
                new = tuple(np.concatenate([a, b]) for a, b in zip(new, out[int(j)]))
            out[int(j)] = new
        if not info.get("requests"):
            out["stride"] = int(info["stride"])  # type: ignore[index]
    out.setdefault("stride", 1)  # type: ignore[call-overload]
    return out


def replay(z: dict, threshold: float, aliasing: dict | None, odometry: str = "none", near: dict | None = None) -> dict:
    """The detector's accepted loops over the dump: {"loops": [(query, match, pose)], "reasons": Counter}.

    With `near` (load_near) the proposals (the database frame nearest the position the odometry
    predicts, the frame an open sequence predicts) are looked up there: the frame the detector
    would register is replaced by the registered near frame closest to it in frame index (at most
    stride // 2 + 1 frames apart), else it is counted as "(proposal not registered)". The near
    registrations start from the true relative pose moved by NEAR_SEED_ERROR, the detector's from
    the predicted one.
    """
    from orchnet.loops.aliasing import AliasingFilter, AliasingSettings, Alternative, registration_reason
    from orchnet.loops.detector import LoopCandidate

    max_t = float(z["info"]["verifier"]["max_translation"])
    labels = [f"lane{sg}{k}" for k in z["info"]["lane_shifts"] for sg in "+-"]
    filt = None
    if aliasing is not None:
        s = AliasingSettings.from_dict({"row_spacing": z["info"]["row_spacing"], **aliasing})
        filt = AliasingFilter(s)
    q_poses = {"none": None, "truth": z["q_poses"], "drift": drift_odometry(z["q_poses"])}[odometry]
    db_poses = z["db_poses"] if odometry != "none" else None
    if odometry == "drift" and not z["cross"]:
        db_poses = q_poses  # one run: the database poses are the same odometry
    loops, reasons, kept, missing = [], Counter(), {}, []
    for r, j in enumerate(z["frames"]):
        cands = []
        for c, m in enumerate(z["idx"][r]):
            if m < 0:
                continue
            f, pose = float(z["fit"][r, c]), z["poses"][r, c]
            why = registration_reason(f, float(np.linalg.norm(pose[:3, 3])), threshold, max_t)
            cand = LoopCandidate(int(j), int(m), float(z["dist"][r, c]), f, pose, accepted=why is None, reason=why)
            cand.column = c  # type: ignore[attr-defined]
            cands.append(cand)
        if filt is None:
            ok = sorted((c for c in cands if c.accepted), key=lambda c: (-c.fitness, c.distance))[:1]
        else:

            def alts(c, r=r):
                # proposals (odometry / sequence) have no dumped column: their lane shifts were not registered
                if z["alt_col"][r] != getattr(c, "column", None):
                    reasons["(lane shifts not registered)"] += 1
                    return []
                return [
                    Alternative(float(f), p, lab, float(ref))
                    for f, p, lab, ref in zip(z["alt_fit"][r], z["alt_pose"][r], labels, z["alt_ref"][r])
                ]

            def match_pose(m):
                return None if db_poses is None else db_poses[m]

            def propose(predicted, exclude, frame=None, seed=None, j=int(j)):
                if near is None:
                    return []
                end = len(z["db_desc"]) if z["cross"] else max(0, j - int(z["info"]["window"]))
                if predicted is None:  # the frame an open sequence predicts
                    if frame is None or not 0 <= frame < end or frame in exclude:
                        return []
                    gap = np.full(end, np.inf)
                    gap[frame] = 0.0
                elif db_poses is None:
                    return []
                else:
                    gap = np.linalg.norm(db_poses[:end, :3, 3] - predicted[:3, 3], axis=1)
                out, taken = [], 0
                idx, fit, pose = near.get(j, (np.zeros(0, int), None, None))
                for m in np.argsort(gap, kind="stable"):
                    n_max = 1 if predicted is None else filt.settings.odometry_proposals
                    if taken >= n_max or not gap[m] <= filt.settings.proposal_m:
                        break
                    if int(m) in exclude:
                        continue
                    taken += 1  # the detector registers this frame; the replay looks it up
                    if len(idx) == 0 or np.min(np.abs(idx - m)) > near["stride"] // 2 + 1:
                        reasons["(proposal not registered)"] += 1
                        live = seed if predicted is None else np.linalg.inv(db_poses[m]) @ predicted
                        missing.append({"query": j, "frame": int(m), "seed": np.asarray(live).tolist()})
                        continue
                    c = int(np.argmin(np.abs(idx - m)))  # the first of equals: an exact request
                    f, t, mm = float(fit[c]), pose[c], int(idx[c])
                    if mm in exclude or mm in {o.match for o in out}:
                        continue
                    why = registration_reason(f, float(np.linalg.norm(t[:3, 3])), threshold, max_t)
                    d = float(np.linalg.norm(z["q_desc"][j].astype(np.float64) - z["db_desc"][mm].astype(np.float64)))
                    out.append(LoopCandidate(j, mm, d, f, t, accepted=why is None, reason=why))
                return out

            ok = filt.step(int(j), None if q_poses is None else q_poses[j], cands, alts, match_pose, propose, max_t)
        for c in cands:
            reasons[(c.reason or "accepted").split(":")[0]] += 1
            if c.source != "descriptor":
                reasons[f"({c.source} proposals)"] += 1
        reasons["(late confirmations)"] += sum(c.confirmed_at is not None for c in ok)
        loops += [(c.query, c.match, c.relative_pose) for c in ok]
        kept[int(j)] = cands
    return {"loops": loops, "reasons": reasons, "candidates": kept, "missing": missing}


def lost(z: dict, gt, rep: dict) -> dict:
    """Where the anchors' true loops are lost: per anchor, the first word of the reason its best true candidate got.

    "accepted" = a true loop accepted for it (late ones included); "no true candidate" = none of its
    candidates (top-k and odometry proposals) is a positive, the descriptor's ceiling; "not_best
    (false chosen)" = a false candidate of the same query was chosen over the true one. An anchor
    that also got a false loop is counted under "... [false accepted]".
    """
    got: dict[int, set] = {}
    for j, m, _ in rep["loops"]:
        got.setdefault(int(j), set()).add(int(m))
    out = Counter()
    for j in gt.anchors:
        if int(j) not in rep["candidates"]:
            continue
        pos = set(gt.positives_of(j).tolist())
        acc = got.get(int(j), set())
        if acc & pos:
            out["accepted"] += 1
            continue
        true = [c for c in rep["candidates"][int(j)] if c.match in pos]
        if not true:
            key = "no true candidate"
        else:
            t = max(true, key=lambda c: c.fitness if c.fitness is not None else -1.0)
            key = (t.reason or "accepted").split(":")[0]
            if key == "not_best":
                key = "not_best (false chosen)"
        out[key + (" [false accepted]" if acc else "")] += 1
    return dict(out.most_common())


def score(z: dict, gt, loops: list) -> dict:
    """Precision, loop recall and the share of accepted loops with a right relative pose (< 1 m)."""
    frames = z["frames"]
    anchors = gt.anchors[np.isin(gt.anchors, frames)]
    true_anchor, tp, pose_right = set(), 0, 0
    for j, m, pose in loops:
        if m in set(gt.positives_of(j).tolist()):
            tp += 1
            true_anchor.add(j)
        truth = np.linalg.inv(z["db_poses"][m]) @ z["q_poses"][j]
        pose_right += bool(np.linalg.norm(truth[:3, 3] - pose[:3, 3]) < 1.0)
    n = len(loops)
    return {
        "accepted": n,
        "true": tp,
        "precision": tp / n if n else None,
        "recall": len(true_anchor) / len(anchors) if len(anchors) else None,
        "pose_right": pose_right / n if n else None,
        "anchors": int(len(anchors)),
    }


def recall_at_1(z: dict, gt) -> dict:
    """R@1 over the queried anchors: the descriptor's top-1 and the top-k list re-ranked by fitness."""
    frames = list(z["frames"])
    plain = rr = n = 0
    for j in gt.anchors:
        if j not in frames:
            continue
        r = frames.index(j)
        pos = set(gt.positives_of(j).tolist())
        n += 1
        plain += int(z["idx"][r, 0]) in pos
        rr += int(z["idx"][r, int(np.argmax(z["fit"][r]))]) in pos
    return {"anchors": n, "plain_r1": plain / n if n else None, "verified_r1": rr / n if n else None}


def plot_pr(curves: dict[str, list[dict]], path: Path, title: str = "") -> Path:
    """Precision against loop recall over the fitness threshold, one line per setting (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    for name, pts in curves.items():
        pts = [p for p in pts if p["precision"] is not None]
        ax.plot([p["recall"] for p in pts], [p["precision"] for p in pts], marker="o", ms=3, label=name)
        for p in pts[:: max(1, len(pts) // 4)]:
            ax.annotate(f"{p['threshold']:g}", (p["recall"], p["precision"]), fontsize=6)
    ax.axhline(0.99, color="grey", lw=0.5, ls="--")
    ax.axvline(0.5, color="grey", lw=0.5, ls="--")
    ax.set_xlabel("loop recall (anchors with a true accepted loop)")
    ax.set_ylabel("precision of accepted loops")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.01)
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def score_cmd(args: argparse.Namespace) -> None:
    from orchnet.loops.aliasing import AliasingSettings

    z = load_dumps(args.dump)
    if args.range:
        keep = (z["frames"] >= args.range[0]) & (z["frames"] < args.range[1])
        for k in ("frames", "idx", "dist", "fit", "poses", "alt_fit", "alt_ref", "alt_pose", "alt_col"):
            z[k] = z[k][keep]
    if args.top_k is not None:
        # the first k columns are the top-k list (nearest first); lane shifts exist only for their best
        k = args.top_k
        z["idx"], z["dist"], z["fit"], z["poses"] = (z[n][:, :k] for n in ("idx", "dist", "fit", "poses"))
        best_k = np.argmax(z["fit"], axis=1)
        z["alt_col"] = np.where(z["alt_col"] == best_k, z["alt_col"], -1)
        z["info"]["top_k"] = k
    gt = ground_truth(z)
    thr0 = float(z["info"]["verifier"]["threshold"])
    alias = {**AliasingSettings().to_dict(), **args.aliasing}
    alias.pop("row_spacing")
    out = {"info": z["info"], "queries": int(len(z["frames"])), **recall_at_1(z, gt)}
    near = load_near(args.near, z) if args.near else None
    for name, a in (("plain", None), ("aliasing", alias)):
        rep = replay(z, thr0, a, args.odometry, near)
        out[name] = {**score(z, gt, rep["loops"]), "reasons": dict(rep["reasons"]), "lost": lost(z, gt, rep)}
        if a is not None and args.missing:
            args.missing.write_text(json.dumps(rep["missing"]) + "\n")
    out["aliasing_settings"] = alias
    out["odometry"] = args.odometry
    thresholds = [] if args.no_curve else args.thresholds or [round(t, 2) for t in np.arange(0.6, 0.951, 0.05)]
    curves: dict[str, list[dict]] = {"verified only": [], "with aliasing tests": []}
    for t in thresholds:
        curves["verified only"].append({"threshold": t, **score(z, gt, replay(z, t, None)["loops"])})
        curves["with aliasing tests"].append(
            {"threshold": t, **score(z, gt, replay(z, t, alias, args.odometry, near)["loops"])}
        )
    out["pr_curve"] = curves
    if args.grid:
        grid = []
        for margin in (0.0, 0.02, 0.05, 0.08, 0.12):
            for length in (0, 2, 3, 4):
                for t in (0.7, 0.75, 0.8, 0.85):
                    a = {**alias, "margin": margin, "sequence_length": length}
                    grid.append(
                        {
                            "threshold": t,
                            "margin": margin,
                            "sequence_length": length,
                            **score(z, gt, replay(z, t, a, args.odometry, near)["loops"]),
                        }
                    )
        out["grid"] = grid
    text = json.dumps(out, indent=2, default=str)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    if args.plot:
        plot_pr(curves, args.plot, title=f"{Path(z['info']['dataset']).name} (odometry: {args.odometry})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("register", help="register the top-k candidates of a frame range and save them")
    r.add_argument("--dataset", type=Path, required=True, help="the query run")
    r.add_argument("--map", type=Path, default=None, help="database run (default: the query run itself)")
    r.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped model")
    r.add_argument("--verifier", type=json.loads, default={}, help="Verifier settings as JSON")
    r.add_argument("--top-k", type=int, default=5)
    r.add_argument("--start", type=int, default=0, help="first query frame")
    r.add_argument("--stop", type=int, default=None, help="one past the last query frame")
    r.add_argument("--dump", type=Path, required=True)
    r.add_argument("--descriptors", type=Path, help="cache of the query run's descriptors (.npy)")
    r.add_argument("--map-descriptors", type=Path, help="cache of the map run's descriptors (.npy)")
    n = sub.add_parser("near", help="register each query against the database frames near its true position")
    n.add_argument("--dataset", type=Path, required=True, help="the query run")
    n.add_argument("--map", type=Path, default=None, help="database run (default: the query run itself)")
    n.add_argument("--verifier", type=json.loads, default={}, help="Verifier settings as JSON")
    n.add_argument("--near-m", type=float, default=2.0, help="database frames within this distance (metres)")
    n.add_argument("--stride", type=int, default=2, help="every stride-th of them")
    n.add_argument("--start", type=int, default=0)
    n.add_argument("--stop", type=int, default=None)
    n.add_argument("--requests", type=Path, default=None, help="register only these pairs (score --missing)")
    n.add_argument("--dump", type=Path, required=True)
    s = sub.add_parser("score", help="score saved registrations with and without the aliasing tests")
    s.add_argument("--dump", type=Path, nargs="+", required=True)
    s.add_argument("--aliasing", type=json.loads, default={}, help="AliasingSettings as JSON (default: defaults)")
    s.add_argument("--odometry", choices=["none", "truth", "drift"], default="none", help="poses given to add()")
    s.add_argument("--thresholds", type=float, nargs="*", default=[])
    s.add_argument("--grid", action="store_true", help="also score a grid of margins and sequence lengths")
    s.add_argument("--top-k", type=int, default=None, help="score the first k candidates of the dumps' lists")
    s.add_argument("--range", type=int, nargs=2, metavar=("START", "STOP"), help="score only these query frames")
    s.add_argument("--near", type=Path, nargs="*", default=[], help="`near` dumps: the odometry's proposals")
    s.add_argument("--missing", type=Path, help="write the proposals no near dump registered (for near --requests)")
    s.add_argument("--no-curve", action="store_true", help="skip the precision-recall curve (faster)")
    s.add_argument("--json", type=Path)
    s.add_argument("--plot", type=Path, help="precision-recall curve over the fitness threshold (PNG)")
    argv = sys.argv[1:]
    if argv and argv[0].startswith("--") and argv[0] not in ("--help",):
        # the earlier form (README): `verified_recall.py --dataset D [...]` = register every frame, then score
        legacy = argparse.ArgumentParser(description="register every query frame of a dataset and score it")
        legacy.add_argument("--dataset", type=Path, required=True)
        legacy.add_argument("--checkpoint", type=Path, default=None)
        legacy.add_argument("--verifier", type=json.loads, default={})
        legacy.add_argument("--thresholds", type=float, nargs="*", default=[])
        legacy.add_argument("--max-frames", type=int, default=None)
        legacy.add_argument("--json", type=Path)
        la = legacy.parse_args(argv)
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            dump = Path(tmp) / "dump.npz"
            register(
                argparse.Namespace(
                    dataset=la.dataset,
                    map=None,
                    checkpoint=la.checkpoint,
                    verifier=la.verifier,
                    top_k=5,
                    start=0,
                    stop=la.max_frames,
                    dump=dump,
                    descriptors=None,
                    map_descriptors=None,
                )
            )
            score_cmd(
                argparse.Namespace(
                    dump=[dump],
                    aliasing={},
                    odometry="none",
                    thresholds=la.thresholds,
                    grid=False,
                    json=la.json,
                    plot=None,
                    range=None,
                    top_k=None,
                    near=[],
                    no_curve=False,
                    missing=None,
                )
            )
        return
    args = ap.parse_args()
    if args.cmd == "register":
        register(args)
    elif args.cmd == "near":
        near(args)
    else:
        score_cmd(args)


if __name__ == "__main__":
    main()
