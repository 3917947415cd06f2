"""`simulate`: both seasons of the orchard scanned by the simulated VLP-32C, written as native datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numba
import numpy as np

from orchnet.data.records import POINT_RECORD
from orchnet.errors import ConfigError, DataError
from orchnet.settings.sim import SimConfig
from orchnet.sim import lidar as L
from orchnet.sim.orchard import SEASONS, Layout, Scene, build_layout, compile_scene
from orchnet.sim.raycast import cast_rays
from orchnet.sim.trajectory import Trajectory, make_trajectory

GENERATOR = "orchnet-sim"
#: Bump when a change alters the bytes simulate() writes for a given config and seed.
GENERATOR_VERSION = 3
#: Rays a caster thread takes at a time (dynamic scheduling, one block of rays at a time): a thread held up by
#: other work on the machine no longer leaves the others waiting at the end of a batch (~15 % faster on a
#: shared 2-core machine). 0: static scheduling of the same blocks (the bytes are the same either way).
RAY_CHUNK = 512
#: The GNSS antenna mast behind the sensor (sensor frame): x, radius, lowest and highest z, metres.
MAST = (-0.35, 0.015, -0.45, 0.30)


#: Steepness of the detection probability in the signal: from 10 % to 90 % over a factor ~4.3 in
#: signal (~2 in range), the order of a threshold detector's transition in SNR (our assumption).
DETECTION_STEEPNESS = 3.0
#: Widths of the foliage elements that one return can come from: an apple leaf (~5 cm across) and
#: the twigs and spurs the woody extinction stands for (~1 cm), metres.
LEAF_WIDTH_M = 0.05
TWIG_WIDTH_M = 0.01


def detection_params(cfg: SimConfig) -> np.ndarray:
    """The ray caster's detection model (see cast_rays): the range equation of v3 or v2's falloff."""
    if cfg.detection == "v2":
        return np.zeros(7)
    foot = float(np.sqrt(np.prod(np.maximum(cfg.beam_divergence_mrad, 1e-3)))) * 1e-3  # geometric mean, rad
    s_half = cfg.detection_reflectivity / cfg.detection_range_m**2
    return np.array([1.0, s_half, DETECTION_STEEPNESS, foot, cfg.pulse_depth_m, LEAF_WIDTH_M, TWIG_WIDTH_M])


def season_seed(seed: int, season: str) -> int:
    """The ray-hash seed of one season (independent noise per season, same trees)."""
    return (int(seed) * 2654435761 + SEASONS.index(season) * 97 + 12345) % (1 << 62)


def mast_mask(dirs: np.ndarray) -> np.ndarray:
    """(n,) bool: sensor-frame rays (n, 3) that hit the GNSS antenna mast (a thin vertical pole behind it)."""
    xm, r, z0, z1 = MAST
    dxy = np.hypot(dirs[:, 0], dirs[:, 1])
    # horizontal distance of the pole's axis from the ray's line, and the ray's height where it passes
    ahead = dirs[:, 0] * np.sign(xm) > 0
    miss = np.abs(dirs[:, 1] * xm) / np.maximum(dxy, 1e-12)
    z = dirs[:, 2] / np.maximum(dxy, 1e-12) * abs(xm)
    return ahead & (miss < r) & (z > z0) & (z < z1)


class ScanCaster:
    """Casts VLP-32C sweeps against one season's scene, several scans per compiled call.

    With the season's trajectory, each scan is cast with its visit (what changed since the last
    pass) and its motion within the sweep; without, scans are still sweeps from one pose, visit 0.
    """

    def __init__(self, scene: Scene, cfg: SimConfig, seed: int, traj: Trajectory | None = None) -> None:
        self.scene = scene
        self.cfg = cfg
        self.seed = season_seed(seed, scene.season)
        self.rays = L.ray_table(cfg.n_azimuth, cfg.scan_rate_hz)
        self.traj = traj
        self.blocked = mast_mask(self.rays.dirs) if cfg.body_occlusion else np.zeros(len(self.rays), dtype=bool)
        self.div = np.asarray(cfg.beam_divergence_mrad, dtype=np.float64) * 1e-3
        self.ray_time = self.rays.time.astype(np.float64) if cfg.motion_distortion else np.zeros(len(self.rays))
        self.det = detection_params(cfg)

    def cast_batch(self, poses: np.ndarray, scan_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sweeps from (S, 4, 4) sensor-to-world poses -> range (S, n) (-1: none), material (S, n), intensity (S, n)."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        n_s, n = len(poses), len(self.rays)
        ids = np.asarray(scan_ids, dtype=np.int64).reshape(n_s)
        tr = self.traj
        if tr is not None and tr.visits is not None and len(tr) > 0:
            k = np.clip(ids, 0, len(tr) - 1)
            visits, vel, yaw_rate = tr.visits[k], tr.vel[k], tr.yaw_rate[k]
        else:
            visits, vel, yaw_rate = np.zeros(n_s, dtype=np.int64), np.zeros((n_s, 3)), np.zeros(n_s)
        out_range = np.empty((n_s, n), dtype=np.float32)
        out_mat = np.empty((n_s, n), dtype=np.int8)
        out_int = np.empty((n_s, n), dtype=np.float32)
        # prange runs over blocks of rays: one block a time per thread (dynamic), or static with RAY_CHUNK 0
        previous = numba.set_parallel_chunksize(1 if RAY_CHUNK > 0 else 0)  # per calling thread
        try:
            self._cast(poses, ids, visits, vel, yaw_rate, out_range, out_mat, out_int, RAY_CHUNK or 512)
        finally:
            numba.set_parallel_chunksize(previous)
        if self.blocked.any():
            out_range[:, self.blocked] = -1.0
            out_mat[:, self.blocked] = 0
            out_int[:, self.blocked] = 0.0
        return out_range, out_mat, out_int

    def _cast(self, poses, ids, visits, vel, yaw_rate, out_range, out_mat, out_int, block: int = 512) -> None:
        sc, cfg = self.scene, self.cfg
        cast_rays(
            np.ascontiguousarray(poses[:, :3, 3]),
            np.ascontiguousarray(poses[:, :3, :3]),
            self.rays.dirs,
            int(self.seed),
            ids,
            np.ascontiguousarray(visits, dtype=np.int64),
            np.ascontiguousarray(vel, dtype=np.float64),
            np.ascontiguousarray(yaw_rate, dtype=np.float64),
            self.ray_time,
            sc.obj_box,
            sc.obj_start,
            sc.obj_end,
            sc.prim_kind,
            sc.prim_par,
            sc.prim_mat,
            sc.obj_presence,
            sc.grid_x0,
            sc.grid_y0,
            sc.cell,
            sc.nx,
            sc.ny,
            sc.cell_ptr,
            sc.cell_obj,
            sc.cell_ztop,
            sc.z_top,
            sc.terrain,
            sc.hmap,
            sc.hmeta,
            sc.slope_max,
            sc.ground_par,
            L.REFLECTIVITY,
            cfg.min_range_m,
            cfg.max_range_m,
            cfg.range_noise_m,
            cfg.dropout,
            cfg.foliage_sway_m,
            cfg.foliage_visit_jitter,
            float(self.div[0]),
            float(self.div[1]),
            self.det,
            out_range,
            out_mat,
            out_int,
            int(block),
        )

    def records(self, rng_row: np.ndarray, int_row: np.ndarray) -> np.ndarray:
        """POINT_RECORD points (sensor frame, firing order) of one scan's range and intensity rows."""
        hit = rng_row > 0
        r = rng_row[hit]
        rec = np.empty(len(r), dtype=POINT_RECORD)
        d = self.rays.dirs[hit]
        rec["x"] = d[:, 0] * r
        rec["y"] = d[:, 1] * r
        rec["z"] = d[:, 2] * r
        rec["intensity"] = int_row[hit]
        rec["ring"] = self.rays.ring[hit]
        rec["time"] = self.rays.time[hit]
        return rec

    def cast(self, pose: np.ndarray, scan_id: int) -> tuple[np.ndarray, np.ndarray]:
        """One sweep from a (4, 4) sensor-to-world pose -> (POINT_RECORD array, material ids of the points)."""
        r, m, it = self.cast_batch(pose[None], np.array([scan_id]))
        return self.records(r[0], it[0]), m[0][r[0] > 0]

    def batch_size(self) -> int:
        """Scans per compiled call: about 250k rays, so thread start-up is amortised."""
        return max(1, min(64, 250_000 // len(self.rays)))


def resolve_config(preset: str, config: SimConfig | None) -> SimConfig:
    """The sim section of a preset, or the given config."""
    if config is not None:
        if not isinstance(config, SimConfig):
            raise ConfigError(f"simulate: config must be a SimConfig, got {type(config).__name__}")
        return config
    from orchnet.config import load_config

    return load_config(preset).sim


def _seasons(season: str) -> tuple[str, ...]:
    if season == "both":
        return SEASONS
    if season not in SEASONS:
        raise ConfigError(f"unknown season '{season}': expected autumn, summer or both")
    return (season,)


def gnss_float_error(t: np.ndarray, cfg: SimConfig, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) position error of RTK float episodes at times t (s): Poisson starts, 5-40 s long.

    During an episode the error rises smoothly to a bias of typical size gnss_float_sigma_m (vertical
    2x) and falls back when the fix returns (raised-cosine envelope).
    """
    err = np.zeros((len(t), 3))
    if cfg.gnss_float_per_min <= 0 or len(t) == 0:
        return err
    span = float(t[-1] - t[0]) + 1e-9
    n_ep = rng.poisson(cfg.gnss_float_per_min * span / 60.0)
    for _ in range(int(n_ep)):
        t0 = t[0] + rng.uniform(0.0, span)
        dur = rng.uniform(5.0, 40.0)
        bias = rng.normal(0.0, cfg.gnss_float_sigma_m, 3) * np.array([1.0, 1.0, 2.0])
        u = (t - t0) / dur
        inside = (u >= 0) & (u <= 1)
        err[inside] += bias * (0.5 - 0.5 * np.cos(2 * np.pi * u[inside]))[:, None]
    return err


def _written_poses(traj: Trajectory, cfg: SimConfig, seed: int, season: str) -> np.ndarray:
    """Poses as written: the true ones plus RTK-fix noise (Gaussian, vertical 2x) and float episodes."""
    poses = traj.poses.copy()
    if cfg.rtk_noise_m > 0 or cfg.gnss_float_per_min > 0:
        rng = np.random.default_rng([int(seed), 0x47B5, SEASONS.index(season)])
        noise = rng.normal(0.0, cfg.rtk_noise_m, (len(poses), 3)) * np.array([1.0, 1.0, 2.0])
        poses[:, :3, 3] += noise + gnss_float_error(traj.timestamps, cfg, rng)
    return poses


def simulate(
    out_dir: str | Path,
    preset: str = "tiny",
    season: str = "both",
    seed: int = 0,
    overwrite: bool = False,
    config: SimConfig | None = None,
    progress: bool = True,
    extra_meta: dict[str, Any] | None = None,
    place_only: bool = False,
) -> dict[str, Path]:
    """Simulate the orchard run(s) and write `out_dir/<season>` native datasets; returns {season: folder}.

    `extra_meta` entries (e.g. the resolved ground-truth settings, key `gt`) are added to each meta.yaml.
    `place_only`: cast only the place-recognition frames (every keep_every-th sweep), about keep_every
    times less work; their scans, poses, timestamps and rows are byte-identical to the same frames of
    the full-rate dataset, but the odometry sweeps between them are missing (meta.yaml
    `place_frames_only: true`), so such a dataset serves place recognition, not odometry or SLAM.
    """
    cfg = resolve_config(preset, config)
    seasons = _seasons(season)
    out_dir = Path(out_dir)
    for s in seasons:
        target = out_dir / s
        if target.exists() and not overwrite and (not target.is_dir() or any(target.iterdir())):
            raise DataError(f"{target}: output folder exists and is not empty (pass --overwrite to replace it)")
    layout = build_layout(cfg, seed)
    trajs = {s: make_trajectory(layout, s, seed) for s in seasons}
    # the sweeps to cast: every one (odometry), or only the place frames
    cast_ids = {
        s: place_frame_ids(len(t), cfg.keep_every) if place_only else np.arange(len(t)) for s, t in trajs.items()
    }
    how = {"preset": preset, "config": config, "seed": seed, "place_only": place_only, "extra": extra_meta or {}}
    out: dict[str, Path] = {}
    bar = None
    if progress:
        from orchnet.utils.progress import make_progress

        bar = make_progress()
        bar.start()
    try:
        tasks = {s: bar.add_task(f"simulating {s}", total=len(cast_ids[s]), info="") for s in seasons} if bar else {}
        for s in seasons:

            def advance(n_scans: int, info: str, s: str = s) -> None:
                if bar is not None:
                    bar.update(tasks[s], advance=n_scans, info=info)

            out[s] = _simulate_season(out_dir / s, s, layout, trajs[s], cast_ids[s], cfg, overwrite, how, advance)
    finally:
        if bar is not None:
            bar.stop()
    return out


def place_frame_ids(n_sweeps: int, keep_every: int) -> np.ndarray:
    """(K,) int64 sweep indices of the place-recognition frames of a run of n_sweeps: every keep_every-th."""
    return np.arange(0, n_sweeps, keep_every, dtype=np.int64)


def _simulate_season(
    target: Path,
    season: str,
    layout: Layout,
    traj: Trajectory,
    ids: np.ndarray,
    cfg: SimConfig,
    overwrite: bool,
    how: dict[str, Any],
    advance,
) -> Path:
    """Cast the sweeps `ids` of one season's run and write them as the native dataset `target`."""
    from orchnet.data.native import NativeWriter, ScanEncoding, write_poses

    seed, place_only = how["seed"], how["place_only"]
    scene = compile_scene(layout, season)
    caster = ScanCaster(scene, cfg, seed, traj)
    # the compact encoding; a scan file is named by its sweep index in both modes
    encoding = ScanEncoding.for_sensor(cfg.max_range_m, 1.0 / cfg.scan_rate_hz)
    with NativeWriter(target, overwrite=overwrite, encoding=encoding) as writer:
        n_points = 0
        for batch, rng_b, int_b in _cast_batches(caster, traj.poses, ids):
            for k, i in enumerate(batch):
                rec = caster.records(rng_b[k], int_b[k])
                writer.write_scan(int(i), rec)
                n_points += len(rec)
            advance(len(batch), f"{len(rec)} pts")
        poses = _written_poses(traj, cfg, seed, season)
        if cfg.rtk_noise_m > 0 or cfg.gnss_float_per_min > 0:
            write_poses(writer.tmp / "poses_true.txt", traj.poses[ids])
        if len(traj) > 1:  # what the robot's wheel encoders and gyro made of the drive, every written sweep
            from orchnet.data.wheel import write_wheel_odometry
            from orchnet.sim.wheel import wheel_odometry

            track = wheel_odometry(traj.poses, traj.timestamps, seed=season_seed(seed, season) % (1 << 32))
            write_wheel_odometry(writer.tmp, track[ids])
        meta = _meta(cfg, how["preset"], how["config"], seed, season, layout, traj, n_points)
        meta["place_frames_only"] = bool(place_only)
        if place_only:
            meta["full_rate_sweeps"] = len(traj)
        writer.finish(
            poses[ids],
            traj.timestamps[ids],
            traj.rows[ids],
            {**meta, **how["extra"]},
            place_frames=None if place_only else place_frame_ids(len(traj), cfg.keep_every),
        )
    return target


def _cast_batches(caster: ScanCaster, poses: np.ndarray, ids: np.ndarray):
    """Yield (batch ids, range (B, n), intensity (B, n)) of the sweeps `ids`, cast in batches.

    The next batch is cast in a worker thread (the compiled caster releases the GIL) while the caller
    turns this one into records and files, so both cores stay busy; the bytes do not depend on the
    overlap or the thread count (each ray's randomness is keyed by seed, scan and ray).
    """
    from concurrent.futures import ThreadPoolExecutor

    bs = caster.batch_size()
    batches = [ids[i : i + bs] for i in range(0, len(ids), bs)]
    if not batches:
        return
    with ThreadPoolExecutor(max_workers=1) as pool:
        fut = pool.submit(caster.cast_batch, poses[batches[0]], batches[0])
        for b, batch in enumerate(batches):
            rng_b, _, int_b = fut.result()
            if b + 1 < len(batches):
                fut = pool.submit(caster.cast_batch, poses[batches[b + 1]], batches[b + 1])
            yield batch, rng_b, int_b


def _meta(
    cfg: SimConfig,
    preset: str,
    config: SimConfig | None,
    seed: int,
    season: str,
    layout: Layout,
    traj: Trajectory,
    n_points: int,
) -> dict[str, Any]:
    from orchnet import __version__

    return {
        "sensor": "VLP-32C",
        "season": season,
        "source": GENERATOR,
        "seed": int(seed),
        "generator": GENERATOR,
        "generator_version": GENERATOR_VERSION,
        "orchnet_version": __version__,
        "preset": preset if config is None else f"{preset} (overridden by config)",
        "scan_rate_hz": cfg.scan_rate_hz,
        "n_firings": int(cfg.n_azimuth * 32),
        "lanes": layout.n_lanes,
        "trees": int(len(layout.trees)),
        "passes": " ".join(f"{k}{'E' if d > 0 else 'W'}" for k, d in traj.plan),  # lane and heading (+x = E)
        "points_total": int(n_points),
        "row_labels": "lane k = 0..rows inside the block; west headland rows+1+k; east headland 2(rows+1)+k",
        "sim": cfg.model_dump(mode="json"),
    }


def warm_up() -> float:
    """Compile (or load from numba's cache) the ray caster with one sweep on the tiny preset; seconds taken.

    The first simulation after an install otherwise spends ~15 s compiling; an install step can call this.
    """
    import time

    from orchnet.config import load_config

    t0 = time.perf_counter()
    cfg = load_config("tiny").sim.model_copy(update={"n_azimuth": 8, "max_frames": 1})
    layout = build_layout(cfg, 0)
    traj = make_trajectory(layout, "autumn", 0)
    ScanCaster(compile_scene(layout, "autumn"), cfg, 0, traj).cast_batch(traj.poses[:1], np.array([0]))
    return time.perf_counter() - t0
