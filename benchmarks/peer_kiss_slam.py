"""KISS-SLAM (PRBonn, with its own defaults) beside `orchnet slam --odometry kiss` on one dataset: one table.

    python benchmarks/peer_kiss_slam.py Q/summer \\
        --kiss-slam-python KISS_SLAM_VENV/bin/python [--sweeps 2000] [--orchnet-out DIR]

KISS-SLAM runs in its own interpreter (`--kiss-slam-python`, a virtual environment with the pip
package `kiss-slam`; default: this interpreter, if it imports kiss_slam). This script decodes the
sweeps and pipes them to it (points and per-point times in [0, 1], what kiss-icp takes), so the peer
sees exactly the sweeps orchnet's kiss-icp sees. KISS-SLAM keeps its defaults (kiss-icp at 100 m
range, 1 m voxels from range / 100, local maps split every 100 m, MapClosures loop detection
between local maps, g2o pose graph) and returns one pose per sweep.

Both ATEs are RMSE at the place frames after the same rigid SE(3) Umeyama alignment
(orchnet.slam.metrics.ate_rmse). Wrong loops follow `orchnet slam`'s definition (relative pose more
than 1 m or 5 degrees off the truth); a KISS-SLAM closure joins two local maps, whose origins (the
map's first sweep) may lie far apart however right the closure, so only the pose test applies to
it. `--orchnet-out` reuses a finished `orchnet slam --out` folder (its summary.json) instead of
running orchnet here; one dataset per call, so each call fits a queue slot. `--peer-from FILE` takes the
KISS-SLAM row from an earlier `--json` of this script on the same dataset and sweeps (KISS-SLAM's result
does not depend on orchnet's code: it gets the same decoded sweeps), so a change on orchnet's side is
compared without running the peer again; the row then names the file it came from.

Both systems are scored at the same instant of each sweep: its first point, the time its timestamp
and the reference pose name. KISS-SLAM's kiss-icp, fed per-point times, reports each sweep at its
last point (one period later), as orchnet's kiss-icp does; its poses go through the same
orchnet.slam.stream.sweep_start_poses that `orchnet slam` uses (a closure's map origins are compared
with the truth one sweep later, at their last point). `--json FILE` also keeps KISS-SLAM's raw result
in FILE.kiss_slam.npz, so `--peer-from FILE` re-scores it; a row reused from a file without one keeps
its old score and says so (`pose_time`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HEADER = np.dtype([("n", "<i8")])


def worker(out: str) -> None:
    """The KISS-SLAM side (needs only numpy and kiss_slam): frames from stdin, results to out (.npz)."""
    from kiss_slam.config import load_config
    from kiss_slam.slam import KissSLAM

    slam = KissSLAM(load_config(None))
    closures: list[tuple[int, int, np.ndarray]] = []
    add = slam.optimizer.add_factor

    def recording(a, b, t, info):
        if int(a) < int(b):  # odometry factors tie node k+1 to k; a closure ties an older map to a newer one
            closures.append((int(a), int(b), np.array(t, dtype=np.float64)))
        return add(a, b, t, info)

    slam.optimizer.add_factor = recording
    stdin = sys.stdin.buffer
    t0 = time.perf_counter()
    n_frames = 0
    while True:
        head = stdin.read(8)
        if len(head) < 8:
            break
        n = int(np.frombuffer(head, dtype="<i8")[0])
        pts = np.frombuffer(stdin.read(n * 24), dtype="<f8").reshape(n, 3)
        m = int(np.frombuffer(stdin.read(8), dtype="<i8")[0])
        times = np.frombuffer(stdin.read(m * 8), dtype="<f8")
        slam.process_scan(pts.copy(), times.copy())
        n_frames += 1
    slam.generate_new_node()
    slam.local_map_graph.erase_last_local_map()
    poses, _ = slam.fine_grained_optimization()
    seconds = time.perf_counter() - t0
    starts, s = [], 0
    for node in slam.local_map_graph.local_maps():
        starts.append(s)
        s += len(node.local_trajectory) - 1
    np.savez(
        out,
        poses=np.array(poses, dtype=np.float64).reshape(-1, 4, 4),
        closures=np.array([(a, b) for a, b, _ in closures], dtype=np.int64).reshape(-1, 2),
        constraints=np.array([t for _, _, t in closures], dtype=np.float64).reshape(-1, 4, 4),
        starts=np.array(starts, dtype=np.int64),
        seconds=seconds,
        frames=n_frames,
    )


def run_kiss_slam(python: str, dataset: Path, n: int) -> dict:
    """Feed sweeps 0..n-1 to a KISS-SLAM worker; its poses (n, 4, 4), closures and seconds."""
    from orchnet.data import load_sequence
    from orchnet.slam.stream import kiss_frame

    full = load_sequence(dataset, frames="all")
    period = 1.0 / float(full.meta.get("scan_rate_hz", 10.0) or 10.0)
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "kiss_slam.npz")
        t0 = time.perf_counter()
        proc = subprocess.Popen([python, __file__, "--worker", out], stdin=subprocess.PIPE)
        try:
            for i in range(n):
                pts, times = kiss_frame(full.scan_fields(i), True, period)
                proc.stdin.write(np.int64(len(pts)).tobytes() + np.ascontiguousarray(pts, "<f8").tobytes())
                proc.stdin.write(np.int64(len(times)).tobytes() + np.ascontiguousarray(times, "<f8").tobytes())
            proc.stdin.close()
        except BrokenPipeError:
            pass
        if proc.wait() != 0:
            raise SystemExit(f"error: the KISS-SLAM worker ({python}) failed with exit code {proc.returncode}")
        wall = time.perf_counter() - t0
        r = dict(np.load(out))
    r["wall_s"] = wall
    return r


def score_kiss_slam(
    r: dict, place_idx: np.ndarray, ref_place: np.ndarray, ref_all: np.ndarray, stamps: np.ndarray, period: float
) -> dict:
    """KISS-SLAM's ATE at the place frames (each sweep at its first point) and its closures' pose errors."""
    from orchnet.slam.metrics import ate_rmse, relative_pose_error
    from orchnet.slam.stream import sweep_start_poses

    poses = r["poses"]
    if len(poses) < int(place_idx[-1]) + 1:
        raise SystemExit(f"error: KISS-SLAM returned {len(poses)} poses for {int(place_idx[-1]) + 1} sweeps")
    poses = sweep_start_poses(poses, stamps[: len(poses)], period)
    starts = r["starts"]
    last = len(ref_all) - 1
    wrong, worst = 0, 0.0
    for (a, b), t in zip(r["closures"], r["constraints"]):
        # t: map a's origin in map b's frame (what KISS-SLAM's optimizer takes for a factor a -> b); an origin is
        # a kiss-icp pose, at its sweep's last point: the truth there is the next sweep's first point
        ta, tb = ref_all[min(int(starts[a]) + 1, last)], ref_all[min(int(starts[b]) + 1, last)]
        dt, dr = relative_pose_error(t, tb, ta)
        worst = max(worst, dt)
        wrong += bool(dt > 1.0 or dr > 5.0)
    return {
        "ate_m": ate_rmse(poses[place_idx], ref_place),
        "loops_accepted": len(r["closures"]),
        "loops_wrong": wrong,
        "loops_pose_error_max_m": worst if len(r["closures"]) else None,
        "seconds": float(r["wall_s"]),
        "pose_time": "first point",
    }


def raw_file(json_file: Path) -> Path:
    """Where a --json FILE keeps KISS-SLAM's raw result (poses, closures, starts, seconds)."""
    return json_file.with_name(json_file.name + ".kiss_slam.npz")


def earlier_peer_row(file: Path, dataset: Path, sweeps: int) -> dict:
    """The KISS-SLAM row of an earlier --json of this script for the same dataset and sweeps (SystemExit if not);
    without its raw result (raw_file) the row as it was scored then."""
    try:
        old = json.loads(file.read_text())
        row = next(r for r in old["rows"] if r["system"].startswith("KISS-SLAM"))
        same = Path(old["dataset"]).resolve() == dataset.resolve() and int(old["sweeps"]) == sweeps
    except (OSError, ValueError, KeyError, TypeError, StopIteration):
        raise SystemExit(f"error: {file}: expected a --json of this script with a KISS-SLAM row") from None
    if not same:
        raise SystemExit(
            f"error: {file}: {old['dataset']} ({old['sweeps']} sweeps), this comparison: {dataset} ({sweeps})"
        )
    return {"pose_time": "last point (scored before the sweep-time fix)", **row, "reused_from": str(file)}


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        worker(sys.argv[2])
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--kiss-slam-python", default=sys.executable, help="interpreter that imports kiss_slam")
    ap.add_argument("--sweeps", type=int, default=0, help="first N sweeps only (0: all)")
    ap.add_argument("--orchnet-out", type=Path, default=None, help="a finished `orchnet slam --out` folder to reuse")
    ap.add_argument("--odometry", default="kiss", help="orchnet's odometry when run here (kiss or kiss+wheel)")
    ap.add_argument("--wheel", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--peer-from", type=Path, default=None, help="reuse the KISS-SLAM row of an earlier --json")
    args = ap.parse_args()

    from orchnet.data import load_sequence
    from orchnet.data.records import read_poses
    from orchnet.localize.odometry import all_sweeps, reference_poses
    from orchnet.slam.metrics import path_length

    place = load_sequence(args.dataset)
    full, idx = all_sweeps(place)
    frames = len(place) if not args.sweeps else int(np.searchsorted(idx, args.sweeps))
    place = place.subset(np.arange(frames))
    idx = idx[:frames]
    n = int(idx[-1]) + 1
    ref = reference_poses(place)
    true_all = args.dataset / "poses_true.txt"
    ref_all = read_poses(true_all) if true_all.is_file() else full.poses
    length = path_length(ref)
    rows = []
    period = 1.0 / float(full.meta.get("scan_rate_hz", 10.0) or 10.0)
    stamps = np.asarray(full.timestamps, dtype=np.float64)
    if args.peer_from is not None:
        row = earlier_peer_row(args.peer_from, args.dataset, n)
        raw = raw_file(args.peer_from)
        if raw.is_file():  # re-scored from KISS-SLAM's own output
            r = dict(np.load(raw))
            row = {**row, **score_kiss_slam(r, idx, ref, ref_all, stamps, period), "seconds": float(r["wall_s"])}
        rows.append(row)
    else:
        r = run_kiss_slam(args.kiss_slam_python, args.dataset, n)
        if args.json:
            np.savez(raw_file(args.json), **r)
        rows.append({"system": "KISS-SLAM (defaults)", **score_kiss_slam(r, idx, ref, ref_all, stamps, period)})
    if args.orchnet_out is not None:
        m = json.loads((args.orchnet_out / "summary.json").read_text())
        if m["frames"] != frames:
            raise SystemExit(f"error: {args.orchnet_out}: {m['frames']} frames, this comparison has {frames}")
    else:
        from orchnet.settings.slam import SlamConfig
        from orchnet.slam.run import run_slam

        m = run_slam(args.dataset, cfg=SlamConfig(odometry=args.odometry), max_frames=frames, wheel=args.wheel).metrics
    unpolished = ", loops unpolished" if m["loops_accepted"] and not m.get("loops_refined") else ""
    rows.append(
        {
            # loop edges are polished by default (orchnet slam --loop-refine 0.2); a run whose were not says so
            "system": f"orchnet slam ({m['odometry']}{unpolished})",
            "ate_m": m["ate_slam_m"],
            "loops_accepted": m["loops_accepted"],
            "loops_wrong": m["loops_wrong"],
            "loops_pose_error_max_m": m.get("loops_pose_error_max_m"),
            "seconds": m["seconds"],
        }
    )
    print(f"{args.dataset.name}: {n} sweeps, {frames} place frames, {length:.0f} m path")
    print("| dataset | system | ATE RMSE | share of path | loops accepted | wrong loops | seconds |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {args.dataset.name} ({n} sweeps) | {r['system']} | {r['ate_m']:.3f} m | "
            f"{100 * r['ate_m'] / max(length, 1e-9):.2f} % | {r['loops_accepted']} | {r['loops_wrong']} | "
            f"{r['seconds']:.0f} |"
        )
    if args.json:
        out = {
            "dataset": str(args.dataset),
            "seed": place.meta.get("seed"),  # a simulated run's seed (None for recorded data)
            "sweeps": n,
            "place_frames": frames,
            "path_length_m": length,
            "rows": rows,
        }
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
