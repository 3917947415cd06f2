"""Localisation experiments: plain AMCL and AMCL + loop proposals on the same query run, same seed."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from orchnet.localize.amcl import Amcl
from orchnet.localize.gridmap import GridMap, scan_band
from orchnet.localize.metrics import in_row_share, summarize
from orchnet.localize.odometry import wrap_angle
from orchnet.localize.proposals import LoopProposer
from orchnet.settings.localize import LocalizeConfig

if TYPE_CHECKING:
    from orchnet.data.sequence import ScanSequence


@dataclass
class FilterRun:
    """Per-frame output of one AMCL run over a query sequence."""

    name: str
    estimates: np.ndarray  # (N, 3) x, y, theta in the map frame
    updated: np.ndarray  # (N,) bool: the filter updated at this frame
    n_particles: np.ndarray  # (N,) particles after the frame
    n_injected: np.ndarray  # (N,) particles drawn from loop candidates at the frame
    seconds: float  # wall time of the filter (descriptors and odometry not included)
    metrics: dict = field(default_factory=dict)
    gate: dict | None = None  # proposals by the belief gate's decision (near, unconverged, track, held)


def subsample_points(points: np.ndarray, stride: int, rng: np.random.Generator) -> np.ndarray:
    """Keep 1 point in `stride` (a random subset of that size, so ring order cannot alias)."""
    n = len(points)
    k = max(1, n // stride) if n else 0
    if k >= n:
        return points
    return points[np.sort(rng.choice(n, size=k, replace=False))]


def scan_points_2d(
    seq: ScanSequence, cfg: LocalizeConfig, rng: np.random.Generator, progress: bool = False
) -> list[np.ndarray]:
    """For each frame: (m, 2) float64 sensor-frame x, y of band points, 1 in laser_point_stride."""
    from orchnet.utils.progress import track

    out = []
    for i in track(range(len(seq)), "reading query scans", total=len(seq), enabled=progress):
        pts = scan_band(seq.scan(i), cfg)
        out.append(np.ascontiguousarray(subsample_points(pts, cfg.laser_point_stride, rng)[:, :2], dtype=np.float64))
    return out


def kidnap_offset(grid: GridMap, pose: np.ndarray, cfg: LocalizeConfig, rng: np.random.Generator) -> np.ndarray:
    """(3,) jump applied to the belief: kidnap_m metres in a random direction onto free map, plus a random turn."""
    free = grid.free
    start = rng.uniform(0.0, 2.0 * np.pi)
    for k in range(36):
        phi = start + k * (2.0 * np.pi / 36)
        d = np.array([cfg.kidnap_m * np.cos(phi), cfg.kidnap_m * np.sin(phi)])
        if grid.lookup(free, (pose[:2] + d)[None, :], False)[0]:
            return np.array([d[0], d[1], rng.uniform(-np.pi / 2, np.pi / 2)])
    return np.array([cfg.kidnap_m, 0.0, 0.0])


def run_filter(
    name: str,
    grid: GridMap,
    points: list[np.ndarray],
    odometry: np.ndarray,
    reference: np.ndarray,
    cfg: LocalizeConfig,
    proposer: LoopProposer | None = None,
    progress: bool = False,
) -> FilterRun:
    """AMCL over all frames: points[i] (m, 2) sensor frame, odometry (N, 3) any frame, reference (N, 3) map frame.

    The seed, initialisation (`cfg.init`) and kidnapping (`cfg.kidnap_at`) come from cfg, so two runs
    with the same cfg see identical random draws until their filters diverge.
    """
    from orchnet.utils.progress import track

    n = len(points)
    rng = np.random.default_rng(cfg.seed)
    kid_rng = np.random.default_rng([cfg.seed, 7])
    amcl = Amcl(grid, cfg, rng, proposer)
    if cfg.init == "known":
        amcl.init_pose(reference[0], cfg.init_sigma_xy, cfg.init_sigma_theta)
    else:
        amcl.init_global()
    est = np.zeros((n, 3))
    updated = np.zeros(n, dtype=bool)
    counts = np.zeros(n, dtype=np.int64)
    injected = np.zeros(n, dtype=np.int64)
    t0 = time.perf_counter()
    for i in track(range(n), f"AMCL ({name})", total=n, enabled=progress):
        if cfg.kidnap_at is not None and i == cfg.kidnap_at:
            amcl.kidnap(kidnap_offset(grid, reference[i], cfg, kid_rng))
        step = amcl.step(odometry[i], points[i], query=i)
        est[i] = step.estimate
        updated[i] = step.updated
        counts[i] = step.n_particles
        injected[i] = step.n_injected
    return FilterRun(
        name=name,
        estimates=est,
        updated=updated,
        n_particles=counts,
        n_injected=injected,
        seconds=time.perf_counter() - t0,
        gate=None if amcl.gate is None else dict(amcl.gate.counts),
    )


def compare(
    grid: GridMap,
    points: list[np.ndarray],
    odometry: np.ndarray,
    reference: np.ndarray,
    timestamps: np.ndarray,
    cfg: LocalizeConfig,
    proposer: LoopProposer,
    proposer_name: str = "orchnet",
    progress: bool = False,
) -> dict[str, FilterRun]:
    """Plain AMCL and AMCL + loop proposals with the same cfg (seed); each FilterRun gets its metrics."""
    if not (len(points) == len(odometry) == len(reference) == len(timestamps)):
        raise ValueError("points, odometry, reference and timestamps must have one entry per frame")
    from orchnet.localize.proposals import VerifiedProposer

    recovery = cfg.model_copy(
        update={
            "recovery_alpha_slow": cfg.baseline_recovery_alpha_slow,
            "recovery_alpha_fast": cfg.baseline_recovery_alpha_fast,
        }
    )
    # a verified candidate carries its registered heading: no second, flipped draw
    cfg_p = cfg.model_copy(update={"loop_yaw_flip": False}) if isinstance(proposer, VerifiedProposer) else cfg
    runs = {
        "amcl": run_filter("amcl", grid, points, odometry, reference, cfg, None, progress),
        "amcl_recovery": run_filter("amcl+recovery", grid, points, odometry, reference, recovery, None, progress),
        f"amcl_{proposer_name}": run_filter(
            f"amcl+{proposer_name}", grid, points, odometry, reference, cfg_p, proposer, progress
        ),
    }
    for run in runs.values():
        run.metrics = summarize(
            run.estimates,
            reference,
            timestamps,
            grid,
            cfg.converged_m,
            cfg.converged_frames,
            cfg.row_fill_m,
            cfg.kidnap_at,
            odometry=odometry,
        )
        if run.gate is not None:
            run.metrics["gate"] = run.gate
        run.metrics["filter_hz"] = float(run.updated.sum() / run.seconds) if run.seconds > 0 else None
        run.metrics["mean_particles"] = float(run.n_particles.mean())
    return runs


def odometry_metrics(
    odom_world: np.ndarray, reference: np.ndarray, timestamps: np.ndarray, grid: GridMap, cfg: LocalizeConfig
) -> dict:
    """The dead-reckoning baseline: odometry anchored at the first reference pose, scored like a filter."""
    m = summarize(odom_world, reference, timestamps, grid, cfg.converged_m, cfg.converged_frames, cfg.row_fill_m)
    return {k: m[k] for k in ("frames", "ate_rmse_m", "ate_max_m", "in_row_share", "final_error_m")}


def anchor_se2(odom: np.ndarray, first: np.ndarray) -> np.ndarray:
    """(N, 3) odometry poses re-expressed so that frame 0 coincides with the pose `first` (3,)."""
    from orchnet.localize.odometry import compose_se2, relative_se2

    rel = relative_se2(odom[0], odom)
    out = compose_se2(np.broadcast_to(first, rel.shape), rel)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def proposal_rejections(proposer, gate: dict | None) -> dict:
    """Candidates refused by each rule: registration (fitness, translation), the aliasing tests (not_best,
    lane_alias, ambiguous, odometry) and the belief gate (gate: far proposals held back from a converged filter)."""
    out = {key: 0 for key in ("fitness", "translation", "not_best", "lane_alias", "ambiguous", "odometry")}
    for key, n in getattr(proposer, "rejections", {}).items():
        out[key] = out.get(key, 0) + int(n)
    out["gate"] = int(gate["held"]) if gate else 0
    return out


def parse_range(text: str | None, n: int, what: str) -> np.ndarray:
    """Frame indices from a Python-style 'start:stop' slice of n frames (None: all)."""
    from orchnet.errors import ConfigError

    if text is None or text.strip() in ("", ":"):
        return np.arange(n)
    parts = text.split(":")
    if len(parts) != 2:
        raise ConfigError(f"{what} '{text}': expected START:STOP frame indices (either may be empty)")
    try:
        start = int(parts[0]) if parts[0].strip() else None
        stop = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise ConfigError(f"{what} '{text}': START and STOP must be integers") from None
    idx = np.arange(n)[slice(start, stop)]
    if len(idx) < 2:
        raise ConfigError(f"{what} '{text}' selects {len(idx)} of {n} frames: expected at least 2")
    return idx


def proposal_aliasing(cfg: LocalizeConfig, row_spacing: float):
    """The loop detector's aliasing settings for the localisation proposals (no sequence test; see VerifiedProposer).

    `loop_unique` off keeps the filter but gives it no lane shifts and no margin, so only the
    odometry test (`loop_odometry_check`) is left; both off switch the aliasing filter off.
    """
    from orchnet.loops.aliasing import AliasingSettings

    unique = bool(cfg.loop_unique)
    return AliasingSettings(
        enabled=unique or bool(cfg.loop_odometry_check),
        row_spacing=float(row_spacing),
        lane_shifts=tuple(cfg.loop_lane_shifts) if unique else (),
        row_shifts_m=tuple(cfg.loop_row_shifts_m) if unique else (),
        map_lanes=int(cfg.loop_map_lanes) if unique else 0,
        margin=float(cfg.loop_unique_margin) if unique else 0.0,
        odometry=bool(cfg.loop_odometry_check),
        odometry_proposals=int(cfg.loop_odometry_proposals) if cfg.loop_odometry_check else 0,
        odometry_drift=float(cfg.loop_odometry_drift),
        odometry_overrule=bool(cfg.loop_odometry_overrule),
        sequence_length=0,
    )


def checkpoint_proposer(
    checkpoint, map_seq: ScanSequence, query_seq: ScanSequence, cfg: LocalizeConfig, progress: bool = False
) -> tuple[LoopProposer, dict]:
    """DescriptorProposer from a trained checkpoint: descriptors of every map (database) and query frame."""
    from orchnet.inference import describe, load_model
    from orchnet.localize.odometry import poses_to_se2
    from orchnet.localize.proposals import DescriptorProposer

    model, model_config = load_model(checkpoint)
    t0 = time.perf_counter()
    db = describe(model, map_seq, model_config.model, progress=progress, description="map descriptors")
    q = describe(model, query_seq, model_config.model, progress=progress, description="query descriptors")
    seconds = time.perf_counter() - t0
    prop: LoopProposer = DescriptorProposer(
        db,
        poses_to_se2(map_seq.poses),
        q,
        top_n=cfg.loop_top_n,
        temperature=cfg.loop_temperature,
        exclude_window=cfg.loop_exclude_window,
    )
    if cfg.loop_verify:
        from orchnet.localize.proposals import VerifiedProposer
        from orchnet.loops.aliasing import DEFAULT_ROW_SPACING, row_spacing_of

        spacing = row_spacing_of(map_seq.meta) or DEFAULT_ROW_SPACING
        prop = VerifiedProposer(
            prop,
            map_seq.poses,
            map_seq.scan,
            query_seq.scan,
            aliasing=proposal_aliasing(cfg, spacing),
        )
        prop.scene_threshold = bool(cfg.loop_scene_threshold)
        if prop.scene_threshold and prop.verifier.relative_threshold <= 0:
            from orchnet.loops.verify import MEASURED_RELATIVE_THRESHOLD

            # the verifier's own default is off; the setting asks for the measured rule
            prop.verifier.relative_threshold = MEASURED_RELATIVE_THRESHOLD
    info = {
        "checkpoint": str(checkpoint),
        "verified": bool(cfg.loop_verify),
        "backbone": model_config.model.backbone,
        "aggregator": model_config.model.aggregator,
        "descriptor_dim": int(db.shape[1]),
        "descriptor_ms_per_frame": 1000.0 * seconds / (len(map_seq) + len(query_seq)),
    }
    return prop, info


def run_experiment(
    map_seq: ScanSequence,
    query_seq: ScanSequence,
    cfg: LocalizeConfig,
    proposer: LoopProposer,
    proposer_name: str = "orchnet",
    grid: GridMap | None = None,
    progress: bool = False,
) -> dict:
    """Map, odometry and the filters for one query run; returns {"grid", "reference", "odometry", "runs", "summary"}."""
    from orchnet.localize.gridmap import build_map
    from orchnet.localize.odometry import kiss_odometry, poses_to_se2, reference_poses, simulated_odometry

    if cfg.kidnap_at is not None and not 0 < cfg.kidnap_at < len(query_seq):
        from orchnet.errors import ConfigError

        raise ConfigError(f"kidnap_at {cfg.kidnap_at}: expected a frame in 1..{len(query_seq) - 1} of the query run")
    t0 = time.perf_counter()
    if grid is None:
        grid = build_map(map_seq, cfg, progress=progress)
    t_map = time.perf_counter() - t0
    reference = poses_to_se2(reference_poses(query_seq))
    t0 = time.perf_counter()
    if cfg.odometry in ("kiss", "kiss+wheel"):
        odom = poses_to_se2(kiss_odometry(query_seq, cfg, progress=progress, wheel=cfg.odometry == "kiss+wheel"))
    else:
        odom = simulated_odometry(reference, cfg, np.random.default_rng([cfg.seed, 11]))
    t_odom = time.perf_counter() - t0
    points = scan_points_2d(query_seq, cfg, np.random.default_rng([cfg.seed, 13]), progress=progress)
    from orchnet.localize.proposals import VerifiedProposer

    if isinstance(proposer, VerifiedProposer):
        proposer.set_odometry(odom)  # the odometry test and the own scan of the scene-relative threshold
    runs = compare(grid, points, odom, reference, query_seq.timestamps, cfg, proposer, proposer_name, progress)
    odom_world = anchor_se2(odom, reference[0])
    summary = {
        "frames": int(len(query_seq)),
        "odometry_mode": cfg.odometry,
        "init": cfg.init,
        "kidnap_at": cfg.kidnap_at,
        "seed": cfg.seed,
        "map_cells": list(grid.shape),
        "map_resolution_m": grid.resolution,
        "points_per_update": float(np.mean([len(p) for p in points])),
        "map_seconds": t_map,
        "odometry_seconds": t_odom,
        # sanity check of the tree-row mask: the reference drives the lanes, so this should be ~0
        "reference_in_row_share": in_row_share(grid, reference, cfg.row_fill_m),
        "odometry": odometry_metrics(odom_world, reference, query_seq.timestamps, grid, cfg),
    }
    for key, run in runs.items():
        summary[key] = run.metrics
    if isinstance(proposer, VerifiedProposer):
        summary["verification"] = {"registrations": proposer.registrations, "accepted": proposer.accepted}
        summary["proposal_rejections"] = proposal_rejections(proposer, runs[f"amcl_{proposer_name}"].gate)
    return {"grid": grid, "reference": reference, "odometry": odom_world, "runs": runs, "summary": summary}
