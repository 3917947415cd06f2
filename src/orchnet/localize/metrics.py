"""Localisation metrics: ATE, share of time inside a tree row, convergence and recovery times; trajectory files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from orchnet.localize.gridmap import GridMap
from orchnet.utils.io import atomic_write_text


def position_errors(estimates: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(N,) planar distance in metres between estimated and reference positions (both (N, >=2), same map frame)."""
    return np.hypot(estimates[:, 0] - reference[:, 0], estimates[:, 1] - reference[:, 1])


def ate(errors: np.ndarray) -> tuple[float, float]:
    """Translation ATE (RMSE, max) in metres of per-frame errors (N,); no alignment (estimates are in the map frame)."""
    if len(errors) == 0:
        return float("nan"), float("nan")
    return float(np.sqrt(np.mean(errors**2))), float(errors.max())


def converged_from(errors: np.ndarray, threshold: float, frames: int, start: int = 0) -> int | None:
    """First frame f >= start with errors[f : f + frames] all below threshold (None if never)."""
    good = np.asarray(errors[start:]) < threshold
    if len(good) < frames:
        return None
    run = np.convolve(good.astype(np.int64), np.ones(frames, dtype=np.int64), mode="valid")
    hit = np.flatnonzero(run == frames)
    return int(start + hit[0]) if len(hit) else None


def estimate_jumps(estimates: np.ndarray, odometry: np.ndarray) -> np.ndarray:
    """(N,) metres the estimate moved from frame i-1 to i beyond what the odometry moved (0 at frame 0).

    The odometry increment (any frame, (N, 3)) is applied to the previous estimate (N, 3, map
    frame); the jump is the planar distance from there to the new estimate.
    """
    from orchnet.localize.odometry import compose_se2, relative_se2

    est = np.asarray(estimates, dtype=np.float64)
    odo = np.asarray(odometry, dtype=np.float64)
    out = np.zeros(len(est))
    if len(est) < 2:
        return out
    predicted = compose_se2(est[:-1], relative_se2(odo[:-1], odo[1:]))
    out[1:] = np.hypot(est[1:, 0] - predicted[:, 0], est[1:, 1] - predicted[:, 1])
    return out


def in_row_share(grid: GridMap, xy: np.ndarray, fill_m: float) -> float:
    """Share of positions (N, >=2) inside the map's tree rows (GridMap.row_mask), i.e. driving through the trees."""
    if len(xy) == 0:
        return float("nan")
    mask = grid.row_mask(fill_m)
    return float(grid.lookup(mask, np.asarray(xy)[:, :2], False).mean())


def summarize(
    estimates: np.ndarray,
    reference: np.ndarray,
    timestamps: np.ndarray,
    grid: GridMap,
    threshold: float,
    frames: int,
    row_fill_m: float,
    kidnap_at: int | None = None,
    odometry: np.ndarray | None = None,
) -> dict:
    """All metrics of one trajectory (N, 3) against the reference (N, 3): a JSON-ready dict (seconds, metres).

    With the odometry (N, 3) the jumps of the estimate are scored too (see `jump_metrics`).
    """
    err = position_errors(estimates, reference)
    conv = converged_from(err, threshold, frames, 0)
    end = kidnap_at if kidnap_at is not None else len(err)
    out: dict = {
        "frames": int(len(err)),
        "ate_rmse_m": ate(err)[0],
        "ate_max_m": ate(err)[1],
        "localized_share": float(np.mean(err < threshold)) if len(err) else float("nan"),
        "converged_frame": conv,
        "converge_time_s": None if conv is None else float(timestamps[conv] - timestamps[0]),
        # time localised once the filter has first converged (the kidnapping and its recovery included)
        "localized_share_after_convergence": None if conv is None else float(np.mean(err[conv:] < threshold)),
    }
    if odometry is not None:
        out.update(jump_metrics(estimates, odometry, err, conv, threshold, kidnap_at))
    # after convergence (and before any kidnapping): the tracking accuracy
    if conv is not None and conv < end:
        out["ate_rmse_tracking_m"], out["ate_max_tracking_m"] = ate(err[conv:end])
    else:
        out["ate_rmse_tracking_m"] = out["ate_max_tracking_m"] = None
    out["in_row_share"] = in_row_share(grid, estimates, row_fill_m)
    if kidnap_at is not None:
        rec = converged_from(err, threshold, frames, kidnap_at)
        out["kidnap_frame"] = int(kidnap_at)
        out["recovered_frame"] = rec
        out["recovery_time_s"] = None if rec is None else float(timestamps[rec] - timestamps[kidnap_at])
    out["final_error_m"] = float(err[-1]) if len(err) else float("nan")
    return out


def jump_metrics(
    estimates: np.ndarray,
    odometry: np.ndarray,
    errors: np.ndarray,
    converged: int | None,
    threshold: float,
    kidnap_at: int | None = None,
) -> dict:
    """Largest jumps of the estimate beyond the odometry (metres) after the first convergence.

    `max_jump_m`: jumps away from a localised estimate (the previous frame within `threshold` of
    the reference): a filter that leaves a correct belief, e.g. for a look-alike lane.
    `max_jump_any_m`: every frame after convergence, so a recovery from the kidnapping counts too.
    The kidnapping frame itself (the experiment moves the belief there) is never counted.
    """
    jumps = estimate_jumps(estimates, odometry)
    out: dict = {"max_jump_m": None, "max_jump_any_m": None, "max_jump_frame": None}
    if converged is None or converged + 1 >= len(jumps):
        return out
    frames = np.arange(converged + 1, len(jumps))
    if kidnap_at is not None:
        frames = frames[frames != kidnap_at]
    if len(frames) == 0:
        return out
    out["max_jump_any_m"] = float(jumps[frames].max())
    from_good = frames[np.asarray(errors)[frames - 1] < threshold]
    if len(from_good):
        worst = int(from_good[np.argmax(jumps[from_good])])
        out["max_jump_m"], out["max_jump_frame"] = float(jumps[worst]), worst
    return out


def se2_to_matrices(poses: np.ndarray, z: np.ndarray | float = 0.0) -> np.ndarray:
    """(N, 3) x, y, theta -> (N, 4, 4) homogeneous poses at height z."""
    n = len(poses)
    m = np.tile(np.eye(4), (n, 1, 1))
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1] = c, -s, s, c
    m[:, 0, 3], m[:, 1, 3] = poses[:, 0], poses[:, 1]
    m[:, 2, 3] = z
    return m


def write_kitti(path: str | os.PathLike, poses: np.ndarray) -> Path:
    """KITTI pose file: one row-major 3x4 matrix per line from (N, 3) planar poses (z = 0)."""
    m = se2_to_matrices(poses)[:, :3, :].reshape(len(poses), 12)
    text = "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in m)
    atomic_write_text(path, text)
    return Path(path)


def write_tum(path: str | os.PathLike, timestamps: np.ndarray, poses: np.ndarray) -> Path:
    """TUM trajectory file: `t x y z qx qy qz qw` per line from (N, 3) planar poses (z = 0, yaw-only quaternion)."""
    half = poses[:, 2] / 2.0
    lines = [
        f"{t:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {np.sin(h):.9f} {np.cos(h):.9f}\n"
        for t, x, y, h in zip(timestamps, poses[:, 0], poses[:, 1], half)
    ]
    atomic_write_text(path, "".join(lines))
    return Path(path)


def proposal_metrics(
    proposer, map_positions: np.ndarray, query_positions: np.ndarray, settings, same_run: bool = False
) -> dict:
    """How often the top-1 loop proposal lies within r_th of the query (the retrieval behind the filter).

    `proposer` has `candidates(j) -> (indices, distances)` over the map frames (a DescriptorProposer);
    positions are (M, 3) and (Q, 3) metres in one world frame; `settings` is the resolved
    GtSettings: query frames from `warmup` on are scored, and when map and query are one run, map
    frames within `window` of the query are not candidates (they would be trivial matches).
    """
    base = getattr(proposer, "base", proposer)  # a VerifiedProposer re-ranks its base's candidates
    hits, queries = 0, 0
    for j in range(int(settings.warmup), len(query_positions)):
        idx, _ = base.candidates(j)
        if same_run:
            idx = idx[np.abs(idx - j) > settings.window]
        if len(idx) == 0:
            continue
        queries += 1
        hits += bool(np.linalg.norm(map_positions[idx[0]] - query_positions[j]) < settings.r_th)
    return {
        **settings.to_dict(),
        "source": settings.source,
        "queries": queries,
        "top1_within_r_th": hits / queries if queries else None,
    }
