"""Where the kiss-icp worker's time goes, per sweep, and what a kiss-icp setting does to speed and ATE.

    python benchmarks/kiss_profile.py Q/summer --sweeps 300 [--threads 1]   (--sweeps 0: the whole run)
        [--set kiss_max_points_per_voxel=10 ...] [--against-default]

Runs the worker's loop in this process over the first N sweeps, with kiss-icp's register_frame
taken apart into its steps (motion compensation and range crop, the voxel downsamplings (with
`kiss_ground_voxel_m` the ground's ICP points thinned, as the worker does),
the adaptive threshold, the point-to-map registration, the local map update) and timed each, plus
the sweep decoding, both the general reader (scan_fields + kiss_frame) and the worker's
(SweepFrames). The steps call kiss-icp's own objects in register_frame's order, and the poses are
checked against a plain register_frame run only by the ATE they give. Prints milliseconds per
sweep (CPU of this process, and wall) and the share of each step, then the odometry ATE over the
place frames among the N sweeps (aligned as `orchnet slam` aligns it) and over every sweep.
`--against-default` runs SlamConfig's defaults first, under the same load, and prints the ratio.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def profile(dataset: Path, sweeps: int, threads: int, settings: dict) -> dict:
    from orchnet.data import load_sequence
    from orchnet.localize.odometry import all_sweeps, reference_poses
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.metrics import ate_rmse
    from orchnet.slam.stream import SweepFrames, kiss_frame, kiss_settings, make_kiss

    cfg = SlamConfig(**settings)
    ks = kiss_settings(cfg)
    full = load_sequence(dataset, frames="all")
    n = len(full) if sweeps <= 0 else min(sweeps, len(full))
    frames = SweepFrames(full, ks["deskew"])
    kiss = make_kiss(ks, frames.use_time, threads)
    cpu: dict[str, float] = {}
    wall: dict[str, float] = {}
    stamp = [time.process_time(), time.perf_counter()]

    def lap(name: str) -> None:
        c, w = time.process_time(), time.perf_counter()
        cpu[name] = cpu.get(name, 0.0) + c - stamp[0]
        wall[name] = wall.get(name, 0.0) + w - stamp[1]
        stamp[:] = c, w

    poses = np.empty((n, 4, 4))
    counts = np.zeros(3)
    for i in range(n):
        lap("(between sweeps)")
        kiss_frame(full.scan_fields(i), frames.use_time, frames.period)
        lap("decode: scan_fields + kiss_frame (previous)")
        pts, times = frames(i)
        lap("decode: SweepFrames (worker)")
        frame = kiss.preprocessor.preprocess(pts, times, kiss.last_delta)
        lap("kiss: motion compensation + range crop")
        source, fine = kiss.voxelize(frame)  # kiss-icp's, or the ground-thinning one (kiss_ground_voxel_m)
        lap("kiss: voxel downsampling (map points, ICP points)")
        sigma = kiss.adaptive_threshold.get_threshold()
        guess = kiss.last_pose @ kiss.last_delta
        lap("kiss: threshold + prediction")
        pose = kiss.registration.align_points_to_map(source, kiss.local_map, guess, 3 * sigma, sigma)
        lap("kiss: registration (point to map ICP)")
        kiss.adaptive_threshold.update_model_deviation(np.linalg.inv(guess) @ pose)
        kiss.local_map.update(fine, pose)
        kiss.last_delta = np.linalg.inv(kiss.last_pose) @ pose
        kiss.last_pose = pose
        lap("kiss: threshold + local map update")
        poses[i] = pose
        counts += len(frame), len(fine), len(source)
    ref = reference_poses(full)[:n]
    odom = ref[0] @ np.linalg.inv(poses[0]) @ poses
    _, idx = all_sweeps(load_sequence(dataset))
    idx = idx[idx < n]
    cpu.pop("(between sweeps)", None)
    wall.pop("(between sweeps)", None)
    return {
        "settings": settings,
        "sweeps": n,
        "cpu_s": cpu,
        "wall_s": wall,
        "points": counts / n,
        "ate_place_m": ate_rmse(odom[idx], ref[idx]) if len(idx) >= 3 else float("nan"),
        "ate_sweeps_m": ate_rmse(odom, ref),
    }


def show(r: dict) -> None:
    n = r["sweeps"]
    worker = {k: v for k, v in r["cpu_s"].items() if "previous" not in k}
    total = sum(worker.values())
    name = ", ".join(f"{k}={v}" for k, v in r["settings"].items()) or "SlamConfig defaults"
    print(f"\n{name}: {n} sweeps")
    print("| step | CPU ms/sweep | wall ms/sweep | share of the worker's CPU |")
    print("|---|---:|---:|---:|")
    for k, v in r["cpu_s"].items():
        share = f"{100 * v / total:.0f} %" if k in worker else "(not in the worker)"
        print(f"| {k} | {1000 * v / n:.2f} | {1000 * r['wall_s'][k] / n:.2f} | {share} |")
    pts = r["points"]
    print(
        f"worker {1000 * total / n:.1f} ms CPU a sweep = {n / total:.2f} sweeps/s on one core; points a sweep: "
        f"{pts[0]:.0f} cropped, {pts[1]:.0f} map, {pts[2]:.0f} ICP; odometry ATE {r['ate_place_m']:.3f} m "
        f"(place frames), {r['ate_sweeps_m']:.3f} m (every sweep)",
        flush=True,
    )


def main() -> None:
    from slam_speed import checked_inputs

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--sweeps", type=int, default=300, help="first N sweeps (0: every sweep of the run)")
    ap.add_argument("--threads", type=int, default=1, help="kiss-icp registration threads")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="a SlamConfig kiss_ field")
    ap.add_argument("--against-default", action="store_true", help="also SlamConfig's defaults, first")
    args = ap.parse_args()
    settings = checked_inputs(args.dataset, args.set)
    rows = []
    if args.against_default and settings:
        rows.append(profile(args.dataset, args.sweeps, args.threads, {}))
        show(rows[-1])
    rows.append(profile(args.dataset, args.sweeps, args.threads, settings))
    show(rows[-1])
    if len(rows) == 2:
        a, b = (sum(v for k, v in r["cpu_s"].items() if "previous" not in k) for r in rows)
        print(
            f"\n{args.set} against the defaults: {a / b:.2f}x the worker's sweeps/s; ATE (place frames) "
            f"{rows[1]['ate_place_m']:.3f} m vs {rows[0]['ate_place_m']:.3f} m "
            f"({100 * (rows[1]['ate_place_m'] / rows[0]['ate_place_m'] - 1):+.1f} %)"
        )


if __name__ == "__main__":
    main()
