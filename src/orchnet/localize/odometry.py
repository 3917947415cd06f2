"""Odometry for AMCL: scan-matching LiDAR odometry (kiss-icp) or simulated noisy ground-truth increments.

Both return (N, 3) x, y, theta poses in an odometry frame; AMCL only uses their increments.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from orchnet.errors import DataError

if TYPE_CHECKING:
    from orchnet.data.sequence import ScanSequence
    from orchnet.settings.localize import LocalizeConfig
    from orchnet.settings.slam import SlamConfig


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles in radians wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def poses_to_se2(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) sensor-to-world poses -> (N, 3) x, y (metres), yaw (radians) of the planar projection."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise DataError(f"expected (N, 4, 4) poses, got shape {poses.shape}")
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    return np.stack([poses[:, 0, 3], poses[:, 1, 3], yaw], axis=1)


def relative_se2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose b expressed in the frame of pose a: (..., 3) x, y, theta."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)


def compose_se2(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Pose a followed by increment d (in a's frame): (..., 3)."""
    a = np.asarray(a, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            a[..., 0] + c * d[..., 0] - s * d[..., 1],
            a[..., 1] + s * d[..., 0] + c * d[..., 1],
            wrap_angle(a[..., 2] + d[..., 2]),
        ],
        axis=-1,
    )


def simulated_odometry(reference: np.ndarray, cfg: LocalizeConfig, rng: np.random.Generator) -> np.ndarray:
    """Noisy odometry (N, 3) from reference poses (N, 3): per-step relative noise, scale error and heading drift.

    Each increment d (in the previous frame) becomes d * sim_odom_scale * (1 + n_t) for the
    translation (n_t ~ N(0, sim_odom_trans_noise^2)) and d_theta + n_r + sim_odom_yaw_drift * |d|
    for the rotation (n_r ~ N(0, sim_odom_rot_noise^2)).
    """
    ref = np.asarray(reference, dtype=np.float64)
    if ref.ndim != 2 or ref.shape[1] != 3:
        raise DataError(f"expected (N, 3) reference poses, got shape {ref.shape}")
    n = len(ref)
    out = np.empty_like(ref)
    if n == 0:
        return out
    inc = relative_se2(ref[:-1], ref[1:])
    dist = np.hypot(inc[:, 0], inc[:, 1])
    trans_scale = cfg.sim_odom_scale * (1.0 + rng.normal(0.0, cfg.sim_odom_trans_noise, n - 1))
    inc[:, :2] *= trans_scale[:, None]
    inc[:, 2] += rng.normal(0.0, cfg.sim_odom_rot_noise, n - 1) + cfg.sim_odom_yaw_drift * dist
    out[0] = ref[0]
    for k in range(1, n):
        out[k] = compose_se2(out[k - 1], inc[k - 1])
    return out


def kiss_odometry(
    seq: ScanSequence, cfg: LocalizeConfig | SlamConfig, progress: bool = False, wheel: bool = False
) -> np.ndarray:
    """LiDAR odometry with kiss-icp: (N, 4, 4) poses of seq's frames in the first sweep's frame.

    kiss-icp is fed every sweep of the recording (`all_sweeps`), not only seq's frames: on
    decimated frames its constant-velocity guess fails in the headland turns (docs/localize.md).
    Settings from cfg's kiss_* fields (the localize or the slam section). `wheel`: the recording's
    wheel odometry and gyro (wheel_odometry.txt, one line per sweep) replace kiss-icp's
    constant-velocity guess of each sweep's motion, as in `orchnet slam --odometry kiss+wheel`.
    """
    full, idx = all_sweeps(seq)
    prior = recording_wheel_odometry(seq) if wheel else None
    poses = run_kiss(
        full,
        max_range=cfg.kiss_max_range,
        min_range=cfg.kiss_min_range,
        voxel_size=cfg.kiss_voxel_size,
        max_iterations=cfg.kiss_max_iterations,
        deskew=cfg.kiss_deskew,
        ground_voxel=cfg.kiss_ground_voxel_m,
        grid_icp=cfg.kiss_grid_icp,
        stop=int(idx[-1]) + 1 if len(idx) else 0,
        progress=progress,
        wheel=prior,
    )
    return poses[idx]


def recording_wheel_odometry(seq: ScanSequence) -> np.ndarray:
    """(M, 3) x, y, yaw of every sweep of seq's recording (`all_sweeps`), from its wheel_odometry.txt;
    DataError naming the file when it is missing or does not cover every sweep."""
    from orchnet.data.wheel import WHEEL_FILE, read_wheel_odometry

    full, _ = all_sweeps(seq)
    return read_wheel_odometry(Path(full.root) / WHEEL_FILE, len(full))


def all_sweeps(seq: ScanSequence) -> tuple[ScanSequence, np.ndarray]:
    """(every sweep of seq's recording, (N,) index of each of seq's frames among them).

    A native dataset with `place_frames.txt` holds more sweeps than its place frames; any other
    sequence is its own full-rate recording.
    """
    if seq.format == "native" and (Path(seq.root) / "place_frames.txt").is_file():
        from orchnet.data import load_sequence

        full = load_sequence(seq.root, frames="all")
        pos = {name: i for i, name in enumerate(full.scan_names)}
        if all(n in pos for n in seq.scan_names):
            return full, np.array([pos[n] for n in seq.scan_names], dtype=np.int64)
    return seq, np.arange(len(seq), dtype=np.int64)


def sweep_times(fields: np.ndarray, period_s: float) -> np.ndarray:
    """(M,) per-point time in the sweep normalised to [0, 1] (kiss-icp's convention), or empty without times."""
    if "time" not in (fields.dtype.names or ()):
        return np.zeros(0, dtype=np.float64)
    t = fields["time"].astype(np.float64)
    if len(t) == 0 or not np.all(np.isfinite(t)) or t.max() - t.min() <= 0:
        return np.zeros(0, dtype=np.float64)
    return np.clip((t - t.min()) / max(period_s, 1e-9), 0.0, 1.0)


def run_kiss(
    seq: ScanSequence,
    *,
    max_range: float = 30.0,
    min_range: float = 1.0,
    voxel_size: float = 0.5,
    max_iterations: int = 50,
    deskew: bool = True,
    ground_voxel: float = 0.0,
    grid_icp: bool = True,
    stop: int | None = None,
    progress: bool = False,
    wheel: np.ndarray | None = None,
    sweep_start: bool = True,
) -> np.ndarray:
    """kiss-icp over frames 0..stop-1 of seq: (N, 4, 4) sensor poses in the frame of the first sweep's end.

    With per-point times (deskew) kiss-icp's pose of a sweep is the one at its last point; `sweep_start`
    (default) returns the pose at each sweep's first point instead, the instant its timestamp names
    (orchnet.slam.stream.sweep_start_poses); False: kiss-icp's own poses. Without times nothing moves.

    `deskew` uses the points' `time` field (motion compensation within the sweep) when the
    format has one; the sweep period comes from `seq.meta["scan_rate_hz"]` (default 10 Hz).
    `ground_voxel` (metres, 0: off): the ground's ICP points voxelised this coarse (slam.stream.make_kiss).
    `grid_icp`: kiss-icp's ICP with orchnet.slam.grid_icp's closest-point search (the same poses, faster);
    False runs kiss-icp's own.
    `wheel` ((len(seq), 3) planar x, y, yaw, e.g. read_wheel_odometry): each sweep's motion guess is
    the wheel odometry's motion since the previous sweep instead of kiss-icp's constant velocity.
    """
    from orchnet.utils.optional import require

    require("kiss_icp", "kiss-icp odometry")
    n = len(seq) if stop is None else min(int(stop), len(seq))
    settings = {
        "max_range": float(max_range),
        "min_range": float(min_range),
        "voxel_size": float(voxel_size),
        "max_iterations": int(max_iterations),
        "deskew": bool(deskew),
    }
    if ground_voxel > 0:  # off adds no key: the odometry cache of the runs before it stays valid
        settings["ground_voxel"] = float(ground_voxel)
    if not grid_icp:  # the same poses either way: only the non-default search adds a key
        settings["grid_icp"] = False
    if wheel is not None:
        import hashlib

        wheel = np.asarray(wheel, dtype=np.float64)
        if wheel.ndim != 2 or wheel.shape[1] != 3 or len(wheel) < n:
            raise DataError(f"{seq.root}: wheel odometry of shape {wheel.shape}: expected ({n}, 3) x, y, yaw")
        settings["wheel"] = hashlib.sha256(np.ascontiguousarray(wheel[:n]).tobytes()).hexdigest()[:20]
    cache = _kiss_cache_path(seq, n, settings)
    if cache is not None and cache.is_file():
        poses = np.load(cache)  # kiss-icp's own poses
    else:
        poses = _run_kiss(seq, n, settings, progress, wheel)
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, poses)
            os.replace(tmp, cache)
    if sweep_start and n > 0:
        from orchnet.slam.stream import SweepFrames, sweep_start_poses

        frames = SweepFrames(seq, bool(settings["deskew"]))
        if frames.use_time:
            poses = sweep_start_poses(poses, np.asarray(seq.timestamps, dtype=np.float64)[:n], frames.period)
    return poses


def _kiss_cache_path(seq: ScanSequence, n: int, settings: dict) -> Path | None:
    """Where ORCHNET_KISS_CACHE (a folder; unset: no cache) keeps kiss-icp poses of this sequence and settings.

    The key covers the dataset folder, its scan names, poses file size and time, the frames fed
    and every setting, so a changed dataset or setting is recomputed (a developer aid for re-running
    the experiment tables; off by default).
    """
    root = os.environ.get("ORCHNET_KISS_CACHE")
    if not root:
        return None
    import hashlib
    import json

    pf = Path(seq.root) / "poses.txt"
    st = pf.stat() if pf.is_file() else None
    key = json.dumps(
        {
            "root": str(Path(seq.root).resolve()),
            "n": n,
            "names": seq.scan_names[:n],
            "poses": [st.st_size, st.st_mtime_ns] if st else None,
            **settings,
        },
        sort_keys=True,
    )
    return Path(root) / f"kiss-{hashlib.sha256(key.encode()).hexdigest()[:20]}.npy"


def _run_kiss(seq: ScanSequence, n: int, settings: dict, progress: bool, wheel: np.ndarray | None = None) -> np.ndarray:
    """kiss-icp itself over frames 0..n-1 (see run_kiss).

    The sweeps are decoded by orchnet.slam.stream.SweepFrames, as SLAM's kiss-icp worker decodes
    them: a compact native dataset straight from its fixed-point records (the numbers the general
    reader gives, bit for bit, without building its full records), any other through scan_fields.
    """
    from orchnet.utils.optional import require

    require("kiss_icp.kiss_icp", "kiss-icp odometry")

    from orchnet.slam.stream import SweepFrames, make_kiss, wheel_delta
    from orchnet.utils.progress import track

    frames = SweepFrames(seq, bool(settings["deskew"]) and n > 0)
    # one thread: the filters run beside it; threads only contend on small machines
    kiss = {k: v for k, v in settings.items() if k != "wheel"}
    odom = make_kiss(
        {**kiss, "ground_voxel": kiss.get("ground_voxel", 0.0), "grid_icp": kiss.get("grid_icp", True)},
        frames.use_time,
        threads=1,
    )
    poses = np.empty((n, 4, 4), dtype=np.float64)
    for i in track(range(n), "kiss-icp odometry", total=n, enabled=progress):
        if wheel is not None and i > 0:
            # the wheel and gyro motion since the last sweep replaces the constant-velocity guess (as SLAM's worker)
            odom.last_delta = wheel_delta(wheel[i - 1], wheel[i])
        odom.register_frame(*frames(i))
        poses[i] = odom.last_pose
    return poses


def simulated_odometry_se3(reference: np.ndarray, cfg: LocalizeConfig, rng: np.random.Generator) -> np.ndarray:
    """The drifting simulated odometry of `simulated_odometry`, on (N, 4, 4) poses: (N, 4, 4), frame 0 = reference 0.

    The same noise model (translation scale and relative noise, yaw noise and yaw drift per metre)
    acts on the planar part of each increment; height, roll and pitch increments stay true.
    """
    ref = np.asarray(reference, dtype=np.float64)
    if ref.ndim != 3 or ref.shape[1:] != (4, 4):
        raise DataError(f"expected (N, 4, 4) reference poses, got shape {ref.shape}")
    n = len(ref)
    out = np.empty_like(ref)
    if n == 0:
        return out
    inc = np.linalg.inv(ref[:-1]) @ ref[1:]
    dist = np.hypot(inc[:, 0, 3], inc[:, 1, 3])
    trans_scale = cfg.sim_odom_scale * (1.0 + rng.normal(0.0, cfg.sim_odom_trans_noise, n - 1))
    dyaw = rng.normal(0.0, cfg.sim_odom_rot_noise, n - 1) + cfg.sim_odom_yaw_drift * dist
    inc[:, :2, 3] *= trans_scale[:, None]
    c, s = np.cos(dyaw), np.sin(dyaw)
    rz = np.tile(np.eye(4), (n - 1, 1, 1))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1] = c, -s, s, c
    inc = inc @ rz  # the heading error turns everything after this step
    out[0] = ref[0]
    for k in range(1, n):
        out[k] = out[k - 1] @ inc[k - 1]
    return out


def reference_poses(seq: ScanSequence) -> np.ndarray:
    """(N, 4, 4) true poses of seq's frames for scoring: `poses_true.txt` of a simulated run with GNSS noise, else
    seq.poses.

    The simulator writes GNSS-like noisy positions to poses.txt (what a robot's RTK receiver
    gives, used to build maps) and the exact ones to poses_true.txt (scoring only).
    """
    from orchnet.data.records import read_poses

    f = Path(seq.root) / "poses_true.txt"
    if seq.format != "native" or not f.is_file():
        return seq.poses
    true = read_poses(f)
    pos = {f"scans/{i:06d}.bin": i for i in range(len(true))}
    try:
        return true[[pos[n] for n in seq.scan_names]]
    except KeyError:
        raise DataError(
            f"{f}: {len(true)} poses do not cover the dataset's scans: expected one pose per scan"
        ) from None
