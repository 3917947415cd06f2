"""`orchnet slam` end to end: sweeps per second and each stage's time, the previous serial pipeline beside it.

    python benchmarks/slam_speed.py Q/summer --sweeps 1000 [--odometry kiss] [--no-previous]
        [--kiss-threads 1 2] [--set kiss_max_points_per_voxel=10 ...] [--baseline kiss_grid_icp=false ...]

Runs the first N sweeps (the place frames among them) twice in this process: first the previous
implementation (kiss-icp over every sweep, then the place frames through the loop detector and the
pose graph, one after the other, torch at its default thread count, every candidate verified), then
the current run_slam (kiss-icp in a worker process, place scans decoded ahead in a thread, torch on
one thread, candidates the gate would refuse not verified). Prints each stage's seconds and share
of the wall time, sweeps/s (measured here, and run_slam's own `sweeps_per_s`, what `orchnet slam --json`
prints), the ratio, and both runs' ATE and loops, so a speed-up that changed the result shows.

The previous pipeline keeps the kiss-icp settings it had (PREVIOUS_KISS); `--set FIELD=VALUE` changes
the current one's SlamConfig (e.g. kiss_voxel_size=1.2), validated: a bad value is one "error: " line
and exit 2. `--baseline FIELD=VALUE` adds one current run with those settings on top of --set, first,
and prints every other current run's speed as a ratio against it (e.g. kiss_grid_icp=false: kiss-icp's
own closest-point search against orchnet's grid search, same pipeline otherwise). ORCHNET_KISS_CACHE is
ignored (unset for the run).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

#: the kiss-icp settings of the previous pipeline (the SlamConfig defaults when it was replaced)
PREVIOUS_KISS = {"max_range": 30.0, "min_range": 1.0, "voxel_size": 1.0, "max_iterations": 50, "deskew": True}


def parse_settings(items: list[str], flag: str = "--set") -> dict:
    """`FIELD=VALUE` strings -> validated SlamConfig fields (ConfigError naming the bad one)."""
    from pydantic import ValidationError

    from orchnet.errors import ConfigError
    from orchnet.settings.slam import SlamConfig

    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in SlamConfig.model_fields:
            raise ConfigError(f"{flag} {item!r}: expected FIELD=VALUE, a field of SlamConfig (e.g. kiss_voxel_size)")
        out[key] = value
    try:
        return SlamConfig(**out).model_dump(include=set(out))
    except ValidationError as err:
        first = err.errors()[0]
        key = str(first["loc"][0])
        raise ConfigError(f"{flag} {key}={out.get(key)!r}: {first['msg']}") from None


def checked_inputs(dataset: Path, items: list[str], baseline: list[str] | None = None) -> dict:
    """The validated --set settings (and --baseline, checked alike) after checking DATASET is a dataset folder;
    one error line, exit 2."""
    from orchnet.errors import DataError, OrchnetError

    try:
        settings = parse_settings(items)
        parse_settings(baseline or [], "--baseline")
        if not (dataset / "meta.yaml").is_file():
            raise DataError(f"{dataset}: not a dataset folder (expected meta.yaml and scans/)")
    except OrchnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return settings


def place_frames_before(dataset: Path, sweeps: int | None) -> int | None:
    """Number of place frames whose sweep index is below `sweeps` (None: all)."""
    if sweeps is None:
        return None
    from orchnet.data import load_sequence
    from orchnet.localize.odometry import all_sweeps

    _, idx = all_sweeps(load_sequence(dataset))
    return int(np.searchsorted(idx, sweeps))


def previous(dataset: Path, frames: int | None, odometry: str) -> dict:
    """The serial pipeline as it stood before the streaming one (same detector, graph and metrics)."""
    import torch

    from orchnet.data import load_sequence
    from orchnet.evaluation.gt_settings import resolve_gt
    from orchnet.localize.odometry import all_sweeps, reference_poses, sweep_times
    from orchnet.loops import LoopDetector
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.metrics import ate_rmse, path_length
    from orchnet.slam.posegraph import LoopEdge, PoseGraph
    from orchnet.slam.run import loop_metrics

    cfg = SlamConfig(odometry=odometry)
    kp = PREVIOUS_KISS
    st = {"load/decode": 0.0, "kiss-icp": 0.0, "detector (describe+search+verify)": 0.0, "pose graph": 0.0}
    t0 = time.perf_counter()
    place = load_sequence(dataset)
    if frames is not None:
        place = place.subset(np.arange(frames))
    full, idx = all_sweeps(place)
    ref = reference_poses(place)
    n = int(idx[-1]) + 1
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    period = 1.0 / float(full.meta.get("scan_rate_hz", 10.0) or 10.0)
    k = KISSConfig()
    k.data.max_range, k.data.min_range, k.data.deskew = kp["max_range"], kp["min_range"], kp["deskew"]
    k.mapping.voxel_size, k.registration.max_num_iterations = kp["voxel_size"], kp["max_iterations"]
    k.registration.max_num_threads = 1
    kiss = KissICP(k)
    poses = np.empty((n, 4, 4))
    for i in range(n):
        t = time.perf_counter()
        f = full.scan_fields(i)
        pts = np.stack([f["x"], f["y"], f["z"]], axis=1).astype(np.float64)
        times = sweep_times(f, period) if kp["deskew"] else np.zeros(0)
        st["load/decode"] += time.perf_counter() - t
        t = time.perf_counter()
        kiss.register_frame(pts, times)
        poses[i] = kiss.last_pose
        st["kiss-icp"] += time.perf_counter() - t
    odom = poses[idx]
    odom = ref[0] @ np.linalg.inv(odom[0]) @ odom
    _, gt = resolve_gt(place.meta)
    det = LoopDetector.from_checkpoint(None, verify=True, top_k=cfg.top_k, window=gt.window)
    graph = PoseGraph(cfg, odom)
    for j in range(len(place)):
        t = time.perf_counter()
        pts = place.scan(j)[:, :3]
        st["load/decode"] += time.perf_counter() - t
        t = time.perf_counter()
        cands = det.add(pts, timestamp=float(place.timestamps[j]))
        st["detector (describe+search+verify)"] += time.perf_counter() - t
        t = time.perf_counter()
        graph.add_node()
        for c in cands:
            if c.relative_pose is not None and c.query >= gt.warmup:
                graph.offer_loop(LoopEdge(c.query, c.match, c.relative_pose, float(c.fitness), float(c.distance)))
        st["pose graph"] += time.perf_counter() - t
    t = time.perf_counter()
    slam = graph.optimise()
    st["pose graph"] += time.perf_counter() - t
    wall = time.perf_counter() - t0
    return {
        "impl": f"previous (serial, torch {torch.get_num_threads()} threads)",
        "sweeps_per_s_run_slam": None,
        "sweeps": n,
        "frames": len(place),
        "wall_s": wall,
        "stages_s": st,
        "path_length_m": path_length(ref),
        "ate_odometry_m": ate_rmse(odom, ref),
        "ate_slam_m": ate_rmse(slam, ref),
        "loops_offered": len(graph.loops),
        **loop_metrics(graph.loops, ref, gt.r_th, cfg),
        "accepted_pairs": sorted((e.query, e.match) for e in graph.loops if e.accepted),
    }


def current(
    dataset: Path, frames: int | None, odometry: str, wheel: Path | None, threads: int = 2, settings: dict | None = None
) -> dict:
    import orchnet.slam.run as run
    from orchnet.settings.slam import SlamConfig

    t0 = time.perf_counter()
    cfg = SlamConfig(odometry=odometry, kiss_threads=threads, **(settings or {}))
    res = run.run_slam(dataset, cfg=cfg, max_frames=frames, wheel=wheel)
    wall = time.perf_counter() - t0
    m, t = res.metrics, res.metrics["timings_s"]
    st = {
        "open + model load": t.get("open_s", 0) + t.get("model_s", 0),
        "load/decode (threads, CPU s)": t.get("read_cpu_s", 0) + t.get("read_place_cpu_s", 0),
        "kiss-icp (worker process)": t.get("kiss_s", 0),
        "describe (+ verification prep)": t.get("describe_s", 0),
        "detector search + gate screen": t.get("search_s", 0),
        "detector verify": t.get("verify_s", 0),
        "pose graph": t.get("graph_s", 0),
        "waiting for kiss-icp poses": t.get("odometry_wait_s", 0),
    }
    changed = "".join(f", {k}={v}" for k, v in (settings or {}).items())
    return {
        "impl": f"current (streamed, {odometry}, kiss-icp {threads} threads{changed})",
        "sweeps_per_s_run_slam": m["sweeps_per_s"],
        "sweeps": m["sweeps"],
        "frames": m["frames"],
        "wall_s": wall,
        "stages_s": st,
        **{k: m[k] for k in m if k.startswith(("ate_", "loops_", "path_", "candidates_"))},
        "accepted_pairs": sorted((e.query, e.match) for e in res.accepted),
    }


def show(r: dict) -> None:
    print(f"\n{r['impl']}: {r['sweeps']} sweeps, {r['frames']} place frames, {r['wall_s']:.1f} s wall")
    print("| stage | seconds | share of wall |")
    print("|---|---:|---:|")
    for k, v in r["stages_s"].items():
        print(f"| {k} | {v:.1f} | {100 * v / r['wall_s']:.0f} % |")
    own = r.get("sweeps_per_s_run_slam")
    print(
        f"sweeps/s {r['sweeps'] / r['wall_s']:.2f}"
        + (f" (orchnet slam --json sweeps_per_s {own:.2f})" if own is not None else "")
        + f"; ATE odometry {r['ate_odometry_m']:.3f} m, SLAM "
        f"{r['ate_slam_m']:.3f} m of {r['path_length_m']:.0f} m; loops offered {r['loops_offered']}, accepted "
        f"{r['loops_accepted']}, wrong {r['loops_wrong']}",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--sweeps", type=int, default=1000, help="first N sweeps (0: all)")
    ap.add_argument("--odometry", default="kiss", choices=["kiss", "kiss+wheel"])
    ap.add_argument("--wheel", type=Path, default=None, help="wheel_odometry.txt for kiss+wheel")
    ap.add_argument("--kiss-threads", type=int, nargs="+", default=[2], help="one current run per value")
    ap.add_argument("--no-previous", action="store_true", help="only the current pipeline")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="a SlamConfig field, repeatable")
    ap.add_argument(
        "--baseline",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="one more current run with these settings, first; the others are compared with it",
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    settings = checked_inputs(args.dataset, args.set, args.baseline)
    base_settings = {**settings, **parse_settings(args.baseline, "--baseline")} if args.baseline else None
    os.environ.pop("ORCHNET_KISS_CACHE", None)
    frames = place_frames_before(args.dataset, args.sweeps or None)
    rows = []
    if not args.no_previous:
        rows.append(previous(args.dataset, frames, "kiss"))
        show(rows[-1])
    base = None
    if base_settings is not None:
        base = current(args.dataset, frames, args.odometry, args.wheel, args.kiss_threads[0], base_settings)
        base["impl"] = "baseline: " + base["impl"]
        show(base)
    for th in args.kiss_threads:
        rows.append(current(args.dataset, frames, args.odometry, args.wheel, th, settings))
        show(rows[-1])
        if base is not None:
            b = rows[-1]
            kiss = "kiss-icp (worker process)"
            print(
                f"\n{b['impl']} vs the baseline: {base['wall_s'] / b['wall_s']:.2f}x the sweeps/s "
                f"(kiss-icp worker {base['stages_s'][kiss] / max(b['stages_s'][kiss], 1e-9):.2f}x); "
                f"accepted loops identical: {base['accepted_pairs'] == b['accepted_pairs']}; ATE odometry "
                f"{base['ate_odometry_m']:.6f} -> {b['ate_odometry_m']:.6f} m, SLAM {base['ate_slam_m']:.6f} -> "
                f"{b['ate_slam_m']:.6f} m",
                flush=True,
            )
    for b in rows[1:] if not args.no_previous else []:
        a = rows[0]
        same = a["accepted_pairs"] == b["accepted_pairs"]
        print(
            f"\n{b['impl']} vs previous: {a['wall_s'] / b['wall_s']:.2f}x the sweeps/s; "
            f"accepted loops identical: {same} "
            f"({len(set(map(tuple, a['accepted_pairs'])) & set(map(tuple, b['accepted_pairs'])))} in common)"
        )
    if args.json:
        args.json.write_text(json.dumps(([base] if base is not None else []) + rows, indent=1, default=str))


if __name__ == "__main__":
    main()
