"""Plain kiss-icp along an orchard row: how flat the ICP cost is along the vehicle's axis, and what holding the
motion model's along-track step there does (a measured negative result, docs/localize.md "A degeneracy check").

    python benchmarks/kiss_degeneracy.py D/summer [--tau 0 0.1 0.2 0.3] [--shift 0.3] [--sweeps N] [--json OUT]

For every tau, kiss-icp (orchnet's SLAM settings, orchnet's grid registration, one thread) runs over the
dataset's sweeps; after each registration the mean squared closest-point distance of the sweep's ICP points
to the local map is evaluated at the registered pose shifted by +-shift metres along the sensor's forward
axis and along its left axis (re-associated each time), and rho = forward curvature / lateral curvature.
With tau > 0, where rho < tau, the registered pose keeps the constant-velocity guess's component along the
forward axis (the rest of the ICP result is kept). Printed per tau: the odometry ATE at each sweep's first
point against poses_true.txt (SE(3) alignment), how many sweeps were held, and, from the tau = 0 run, the
mean forward error per sweep in each tenth of rho; then for every run the forward motion summed over 1 s
windows against the truth, the estimated path length and the summed yaw error (heading drift).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def mean_d2(grid, points: np.ndarray, pose: np.ndarray, max_distance: float) -> float:
    """Mean squared distance of points (moved by pose) to their closest map point, capped at max_distance^2."""
    src = points @ pose[:3, :3].T + pose[:3, 3]
    idx = grid.closest(src, max_distance)
    d2 = np.full(len(src), max_distance * max_distance)
    ok = idx >= 0
    d2[ok] = np.sum((src[ok] - grid.points[idx[ok]]) ** 2, axis=1)
    return float(d2.mean())


def run(dataset: Path, tau: float, shift: float, sweeps: int | None) -> dict:
    from orchnet.data import load_sequence
    from orchnet.slam.grid_icp import MapGrid
    from orchnet.slam.stream import SweepFrames, make_kiss, sweep_start_poses

    full = load_sequence(dataset, frames="all")
    n = len(full) if sweeps is None else min(sweeps, len(full))
    frames = SweepFrames(full, True)
    odom = make_kiss({}, frames.use_time, 1)
    reg = odom.registration
    if not hasattr(reg, "voxel_size"):
        raise SystemExit("needs orchnet's grid registration (slam.kiss_grid_icp true)")
    align = reg.align_points_to_map
    rho = np.full(n, np.nan)
    held = 0
    i_now = [0]

    def checked(points, voxel_map, initial_guess, max_correspondance_distance, kernel):
        nonlocal held
        pose = align(points, voxel_map, initial_guess, max_correspondance_distance, kernel)
        if voxel_map.empty():
            return pose
        grid = MapGrid(voxel_map.point_cloud(), reg.voxel_size)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        c0 = mean_d2(grid, pts, pose, max_correspondance_distance)
        curv = []
        for axis in (0, 1):
            moved = []
            for sign in (1.0, -1.0):
                p = pose.copy()
                p[:3, 3] += sign * shift * pose[:3, axis]
                moved.append(mean_d2(grid, pts, p, max_correspondance_distance))
            curv.append(moved[0] + moved[1] - 2.0 * c0)
        if curv[1] > 0:
            rho[i_now[0]] = curv[0] / curv[1]
        if tau > 0 and curv[1] > 0 and curv[0] / curv[1] < tau:
            f = pose[:3, 0].copy()
            f[2] = 0.0
            f /= np.linalg.norm(f)
            pose = pose.copy()
            pose[:3, 3] -= float(np.dot(pose[:3, 3] - np.asarray(initial_guess)[:3, 3], f)) * f
            held += 1
        return pose

    reg.align_points_to_map = checked
    ends = np.empty((n, 4, 4))
    t0 = time.perf_counter()
    for i in range(n):
        i_now[0] = i
        odom.register_frame(*frames(i))
        ends[i] = odom.last_pose
    seconds = time.perf_counter() - t0
    stamps = np.asarray(full.timestamps, dtype=np.float64)[:n]
    return {"ends": ends, "starts": sweep_start_poses(ends, stamps), "rho": rho, "held": held, "seconds": seconds}


def true_poses(dataset: Path, n: int) -> np.ndarray:
    from orchnet.data.records import read_poses

    return np.asarray(read_poses(Path(dataset) / "poses_true.txt"), dtype=np.float64)[:n]


def heading(m: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(m[..., 1, 0], m[..., 0, 0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--tau", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3])
    ap.add_argument("--shift", type=float, default=0.3, help="metres of the +- shifts (default 0.3)")
    ap.add_argument("--sweeps", type=int, default=None, help="only the first N sweeps")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from orchnet.slam.metrics import ate_rmse, path_length

    if 0.0 not in args.tau:
        args.tau = [0.0, *args.tau]
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from detector_speed import cpu_model  # the benchmarks' one lscpu reader

    print(f"kiss-icp degeneracy on {args.dataset}; {cpu_model()}")
    out = []
    runs = {}
    for tau in args.tau:
        r = run(args.dataset, tau, args.shift, args.sweeps)
        n = len(r["ends"])
        ref = true_poses(args.dataset, n)
        ate = ate_rmse(r["starts"], ref)
        runs[tau] = r
        k = 10  # 1 s windows at 10 Hz
        d_true = np.array([np.linalg.inv(ref[i]) @ ref[i + k] for i in range(0, n - k, k)])
        d_est = np.array([np.linalg.inv(r["ends"][i]) @ r["ends"][i + k] for i in range(0, n - k, k)])
        yaw = (heading(d_est) - heading(d_true) + 180.0) % 360.0 - 180.0
        row = {
            "tau": tau,
            "sweeps": n,
            "held": r["held"],
            "ate_m": ate,
            "path_true_m": path_length(ref),
            "forward_est_m": float(d_est[:, 0, 3].sum()),
            "forward_true_m": float(d_true[:, 0, 3].sum()),
            "path_est_1s_m": float(np.linalg.norm(d_est[:, :3, 3], axis=1).sum()),
            "yaw_error_sum_deg": float(yaw.sum()),
            "seconds": r["seconds"],
        }
        out.append(row)
        print(
            f"  tau {tau:4.2f}: ATE {ate:7.3f} m of {row['path_true_m']:.0f} m, held {r['held']} of {n} sweeps; "
            f"forward motion over 1 s windows {row['forward_est_m']:.0f} m (true {row['forward_true_m']:.0f}), path "
            f"{row['path_est_1s_m']:.0f} m, yaw error summed {row['yaw_error_sum_deg']:+.1f} deg; {r['seconds']:.0f} s"
        )
    base = runs[0.0]
    n = len(base["ends"])
    ref = true_poses(args.dataset, n)
    fwd_err = np.array(
        [
            (np.linalg.inv(base["ends"][i]) @ base["ends"][i + 1])[0, 3] - (np.linalg.inv(ref[i]) @ ref[i + 1])[0, 3]
            for i in range(n - 1)
        ]
    )
    rho = base["rho"][1:]
    ok = np.isfinite(rho)
    edges = np.nanpercentile(rho, np.arange(0, 101, 10))
    print("  tau 0, per tenth of rho (forward curvature / lateral): mean forward error a sweep, m")
    deciles = []
    for j in range(10):
        m = ok & (rho >= edges[j]) & (rho <= edges[j + 1])
        deciles.append(
            {"rho_low": float(edges[j]), "rho_high": float(edges[j + 1]), "forward_error_m": float(fwd_err[m].mean())}
        )
        print(
            f"    rho {edges[j]:7.3f} .. {edges[j + 1]:7.3f}: {fwd_err[m].mean():+.4f} "
            f"(|.| {np.abs(fwd_err[m]).mean():.4f})"
        )
    if args.json is not None:
        args.json.write_text(json.dumps({"dataset": str(args.dataset), "runs": out, "deciles": deciles}, indent=1))


if __name__ == "__main__":
    main()
