"""Adaptive Monte Carlo localisation on a 2-D likelihood-field map, with optional loop-proposal injection.

Vectorised numpy over particles and points. The pieces follow the textbook / ROS `amcl` design:
odometry motion model (Thrun et al., Probabilistic Robotics, sample_motion_model_odometry, with
the alphas scaling variances as in ROS's "diff-corrected" model), likelihood-field sensor model,
update gating by travelled distance / angle, low-variance resampling with KLD-sampling of the set
size, and w_slow / w_fast random-particle recovery. The loop proposals (ORCHNet paper, AMCL
experiment) replace a share `loop_ratio` of the resampled particles by poses of the database
frames retrieved for the current scan, chosen stratified by their similarity scores and perturbed
by Gaussian noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from orchnet.localize.gate import BeliefGate
from orchnet.localize.gridmap import GridMap
from orchnet.localize.odometry import compose_se2, relative_se2, wrap_angle
from orchnet.localize.proposals import LoopProposer
from orchnet.settings.localize import LocalizeConfig


def sample_motion_odometry(
    particles: np.ndarray,
    odom_prev: np.ndarray,
    odom_now: np.ndarray,
    alphas: tuple[float, float, float, float],
    rng: np.random.Generator,
) -> np.ndarray:
    """Move particles (P, 3) by the odometry change odom_prev -> odom_now (3,), with rot1-trans-rot2 noise.

    Variances: rot1 a1*rot1^2 + a2*trans^2, trans a3*trans^2 + a4*(rot1^2 + rot2^2),
    rot2 a1*rot2^2 + a2*trans^2. Reversing is handled as in ROS: the rotation noise uses the
    smaller of |rot| and |pi - rot|, and rot1 is 0 for a pure turn (< 1 cm).
    """
    a1, a2, a3, a4 = alphas
    dx, dy = odom_now[0] - odom_prev[0], odom_now[1] - odom_prev[1]
    trans = float(np.hypot(dx, dy))
    rot1 = 0.0 if trans < 0.01 else float(wrap_angle(np.arctan2(dy, dx) - odom_prev[2]))
    rot2 = float(wrap_angle(odom_now[2] - odom_prev[2] - rot1))
    r1n = min(abs(rot1), abs(wrap_angle(rot1 - np.pi)))
    r2n = min(abs(rot2), abs(wrap_angle(rot2 - np.pi)))
    p = len(particles)
    sd_r1 = np.sqrt(a1 * r1n**2 + a2 * trans**2)
    sd_t = np.sqrt(a3 * trans**2 + a4 * (r1n**2 + r2n**2))
    sd_r2 = np.sqrt(a1 * r2n**2 + a2 * trans**2)
    h_r1 = rot1 - (rng.normal(0.0, sd_r1, p) if sd_r1 > 0 else 0.0)
    h_t = trans - (rng.normal(0.0, sd_t, p) if sd_t > 0 else 0.0)
    h_r2 = rot2 - (rng.normal(0.0, sd_r2, p) if sd_r2 > 0 else 0.0)
    out = np.empty_like(particles)
    heading = particles[:, 2] + h_r1
    out[:, 0] = particles[:, 0] + h_t * np.cos(heading)
    out[:, 1] = particles[:, 1] + h_t * np.sin(heading)
    out[:, 2] = wrap_angle(heading + h_r2)
    return out


@numba.njit(cache=True)
def _scan_ll_kernel(particles, points, llf, ox, oy, inv_res, outside):  # pragma: no cover - compiled
    n, m = particles.shape[0], points.shape[0]
    h, w = llf.shape
    out = np.empty(n)
    for p in range(n):
        x, y, t = particles[p, 0], particles[p, 1], particles[p, 2]
        c, s = np.cos(t), np.sin(t)
        total = 0.0
        for k in range(m):
            px, py = points[k, 0], points[k, 1]
            j = int(np.floor((x + c * px - s * py - ox) * inv_res))
            i = int(np.floor((y + s * px + c * py - oy) * inv_res))
            if 0 <= i < h and 0 <= j < w:
                total += llf[i, j]
            else:
                total += outside
        out[p] = total
    return out


def scan_log_likelihood(
    particles: np.ndarray, points: np.ndarray, llf: np.ndarray, grid: GridMap, outside: float, beams: int | None = None
) -> np.ndarray:
    """(P,) summed log-likelihood of 2-D sensor-frame points (m, 2) from each particle pose (P, 3).

    Same as `scan_log_likelihood_numpy` (the readable reference), fused into one compiled loop
    over particles and points so no (P, m) temporaries are built.
    """
    m = len(points)
    if m == 0:
        return np.zeros(len(particles))
    ll = _scan_ll_kernel(
        np.ascontiguousarray(particles, dtype=np.float64),
        np.ascontiguousarray(points, dtype=np.float64),
        llf,
        float(grid.origin[0]),
        float(grid.origin[1]),
        1.0 / grid.resolution,
        float(outside),
    )
    if beams is not None:
        ll *= beams / m
    return ll


def scan_log_likelihood_numpy(
    particles: np.ndarray, points: np.ndarray, llf: np.ndarray, grid: GridMap, outside: float, beams: int | None = None
) -> np.ndarray:
    """(P,) summed log-likelihood of 2-D sensor-frame points (m, 2) from each particle pose (P, 3).

    Each point is placed in the map by the particle pose and scored by the precomputed field
    `llf` (H, W) = log(z_hit * N(dist; 0, sigma_hit) + z_rand / max_range); points off the grid
    get `outside`. With `beams`, the sum is rescaled to that many points (neighbouring LiDAR points
    are not independent; the unscaled product makes the filter overconfident).
    """
    m = len(points)
    if m == 0:
        return np.zeros(len(particles))
    c = np.cos(particles[:, 2])[:, None]
    s = np.sin(particles[:, 2])[:, None]
    px, py = points[None, :, 0], points[None, :, 1]
    inv = 1.0 / grid.resolution
    fj = (particles[:, 0:1] + c * px - s * py - grid.origin[0]) * inv
    fi = (particles[:, 1:2] + s * px + c * py - grid.origin[1]) * inv
    h, w = grid.shape
    j = np.floor(fj).astype(np.int64)
    i = np.floor(fi).astype(np.int64)
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    np.clip(i, 0, h - 1, out=i)
    np.clip(j, 0, w - 1, out=j)
    vals = llf.ravel().take(i * w + j)
    vals = np.where(inside, vals, np.float32(outside))
    ll = vals.sum(axis=1, dtype=np.float64)
    if beams is not None:
        ll *= beams / m
    return ll


def low_variance_indices(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n indices drawn by systematic (low-variance) resampling from normalised weights (P,)."""
    cum = np.cumsum(weights)
    cum[-1] = 1.0  # guard against round-off
    u = (rng.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(cum, u, side="left"), len(weights) - 1)


def kld_bound(k: np.ndarray, err: float, z: float) -> np.ndarray:
    """KLD-sampling: particles needed when k histogram bins are occupied (Fox 2003; z used as in ROS amcl)."""
    k = np.asarray(k, dtype=np.float64)
    km1 = np.maximum(k - 1.0, 1e-12)
    b = 2.0 / (9.0 * km1)
    x = 1.0 - b + np.sqrt(b) * z
    return np.where(k <= 1, 0.0, np.ceil(km1 / (2.0 * err) * x**3))


def kld_count(particles: np.ndarray, cfg: LocalizeConfig) -> int:
    """Smallest prefix length n of `particles` (in random order) with n >= kld_bound(bins occupied by the prefix)."""
    # ROS amcl histogram: 0.5 m x 0.5 m x 10 degrees
    key = np.floor(particles[:, :2] / 0.5).astype(np.int64)
    kt = np.floor(particles[:, 2] / np.deg2rad(10.0)).astype(np.int64)
    codes = (key[:, 0] * 1_000_003 + key[:, 1]) * 64 + kt
    _, first = np.unique(codes, return_index=True)
    new_bin = np.zeros(len(particles), dtype=np.int64)
    new_bin[first] = 1
    k = np.cumsum(new_bin)
    n = np.arange(1, len(particles) + 1)
    ok = n >= kld_bound(k, cfg.kld_err, cfg.kld_z)
    ok &= n >= cfg.min_particles
    hit = np.flatnonzero(ok)
    return int(hit[0] + 1) if len(hit) else len(particles)


def weighted_mode_estimate(particles: np.ndarray, weights: np.ndarray, cell: float = 1.0) -> np.ndarray:
    """(3,) pose of the heaviest particle cluster: weighted mean of the particles in the 3x3 block of
    `cell`-metre bins around the bin with the most (3x3-smoothed) weight; circular mean for theta."""
    b = np.floor(particles[:, :2] / cell).astype(np.int64)
    b -= b.min(axis=0) - 1
    nx, ny = int(b[:, 0].max()) + 2, int(b[:, 1].max()) + 2
    hist = np.zeros((nx, ny))
    np.add.at(hist, (b[:, 0], b[:, 1]), weights)
    smooth = np.zeros_like(hist)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            smooth[1:-1, 1:-1] += hist[1 + di : nx - 1 + di, 1 + dj : ny - 1 + dj]
    bi, bj = np.unravel_index(int(np.argmax(smooth)), smooth.shape)
    sel = (np.abs(b[:, 0] - bi) <= 1) & (np.abs(b[:, 1] - bj) <= 1)
    w = weights[sel]
    if w.sum() <= 0:
        w = np.ones(int(sel.sum()))
    w = w / w.sum()
    p = particles[sel]
    theta = np.arctan2((w * np.sin(p[:, 2])).sum(), (w * np.cos(p[:, 2])).sum())
    return np.array([(w * p[:, 0]).sum(), (w * p[:, 1]).sum(), theta])


@dataclass
class AmclStep:
    """What one `Amcl.step` did: the pose estimate (3,) and the filter's bookkeeping."""

    estimate: np.ndarray
    updated: bool
    resampled: bool
    n_particles: int
    n_injected: int  # particles drawn from loop candidates at this step
    n_random: int  # particles drawn uniformly by the w_slow / w_fast recovery


class Amcl:
    """Particle filter on `grid`; `proposer` (optional) injects loop candidates when resampling."""

    def __init__(
        self, grid: GridMap, cfg: LocalizeConfig, rng: np.random.Generator, proposer: LoopProposer | None = None
    ) -> None:
        self.grid = grid
        self.cfg = cfg
        self.rng = rng
        self.proposer = proposer
        model = (
            cfg.laser_z_hit,
            cfg.laser_z_rand,
            cfg.laser_sigma_hit,
            cfg.laser_likelihood_max_dist,
            cfg.laser_max_range,
        )
        self.llf = grid.log_likelihood_field(*model)
        self.outside = grid.outside_log_likelihood(*model)
        free = np.flatnonzero(grid.free.ravel())
        if len(free) == 0:
            free = np.flatnonzero(~grid.occupied.ravel())
        self._free_cells = free
        self.particles = np.zeros((0, 3))
        self.weights = np.zeros(0)
        self.w_slow = 0.0
        self.w_fast = 0.0
        self._odom_ref: np.ndarray | None = None  # odometry pose at the last filter update
        self._estimate_odom: np.ndarray | None = None
        self._estimate = np.zeros(3)
        self._updates = 0
        self._force_update = True
        self._odom_now: np.ndarray | None = None
        self._path = 0.0  # odometry path length so far, metres
        self.converged_mass = 0.0  # weight within loop_gate_m of the estimate at the last update
        self.gate: BeliefGate | None = None
        if proposer is not None and cfg.loop_gate:
            self.gate = BeliefGate(
                cfg.loop_gate_m,
                cfg.loop_gate_k,
                cfg.loop_gate_agree_m,
                cfg.loop_gate_agree_drift,
                cfg.loop_gate_expire_m,
            )

    # --- initialisation ---
    def uniform_particles(self, n: int) -> np.ndarray:
        """(n, 3) poses uniform over the free cells of the map, uniform heading."""
        cells = self._free_cells[self.rng.integers(0, len(self._free_cells), n)]
        i, j = np.divmod(cells, self.grid.shape[1])
        xy = self.grid.cell_centres(i, j) + (self.rng.random((n, 2)) - 0.5) * self.grid.resolution
        theta = self.rng.uniform(-np.pi, np.pi, n)
        return np.column_stack([xy, theta])

    def init_global(self) -> None:
        """Global localisation: max_particles spread over the whole free map."""
        self._set(self.uniform_particles(self.cfg.max_particles))

    def init_pose(self, pose: np.ndarray, sigma_xy: float, sigma_theta: float) -> None:
        """Known start: max_particles drawn around pose (3,) with the given standard deviations."""
        n = self.cfg.max_particles
        p = np.empty((n, 3))
        p[:, :2] = np.asarray(pose[:2]) + self.rng.normal(0.0, sigma_xy, (n, 2))
        p[:, 2] = wrap_angle(pose[2] + self.rng.normal(0.0, sigma_theta, n))
        self._set(p)
        self._estimate = np.asarray(pose, dtype=np.float64).copy()

    def _set(self, particles: np.ndarray) -> None:
        self.particles = particles
        self.weights = np.full(len(particles), 1.0 / len(particles))
        self._force_update = True

    def kidnap(self, offset: np.ndarray) -> None:
        """Move every particle and the current estimate by offset (3,) in the map frame (a kidnapping of the belief)."""
        self.particles = self.particles + np.asarray(offset)[None, :]
        self.particles[:, 2] = wrap_angle(self.particles[:, 2])
        self._estimate = self._estimate + np.asarray(offset)
        self._estimate[2] = float(wrap_angle(self._estimate[2]))

    # --- filter ---
    def sensor_update(self, points: np.ndarray) -> None:
        """Reweight by the likelihood field for 2-D sensor-frame points (m, 2); updates w_slow / w_fast."""
        ll = scan_log_likelihood(self.particles, points, self.llf, self.grid, self.outside, self.cfg.laser_max_beams)
        logw = np.log(np.maximum(self.weights, 1e-300)) + ll
        top = logw.max()
        w = np.exp(logw - top)
        total = w.sum()
        self.weights = w / total
        # ROS amcl: w_avg = mean over particles of (previous weight * likelihood)
        w_avg = float(np.exp(np.log(total) + top) / len(w))
        cfg = self.cfg
        if cfg.recovery_alpha_slow > 0 and cfg.recovery_alpha_fast > 0:
            self.w_slow = w_avg if self.w_slow == 0 else self.w_slow + cfg.recovery_alpha_slow * (w_avg - self.w_slow)
            self.w_fast = w_avg if self.w_fast == 0 else self.w_fast + cfg.recovery_alpha_fast * (w_avg - self.w_fast)

    def loop_particles(self, n: int, query, n_track: int | None = None) -> np.ndarray:
        """(n, 3) particles around the proposer's candidates for `query`, stratified over their scores.

        With the belief gate, only the proposals it lets through are drawn; when one of them
        completed a track of agreeing far proposals, `n_track` particles are drawn instead of n.
        """
        poses, scores = self.proposer.propose(query)  # type: ignore[union-attr]
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        if self.gate is not None and len(poses) and self._odom_now is not None:
            d = self.gate.decide(poses, self._estimate, self.converged, self._odom_now, self._path)
            poses, scores = poses[d.keep], scores[d.keep]
            if n_track is not None and "track" in d.reasons:
                n = n_track
        if n == 0 or len(poses) == 0 or not np.isfinite(scores).all() or scores.sum() <= 0:
            return np.zeros((0, 3))
        idx = low_variance_indices(scores / scores.sum(), n, self.rng)
        out = poses[idx].copy()
        cfg = self.cfg
        out[:, :2] += self.rng.normal(0.0, cfg.loop_sigma_xy, (n, 2))
        out[:, 2] += self.rng.normal(0.0, cfg.loop_sigma_theta, n)
        if cfg.loop_yaw_flip:
            out[1::2, 2] += np.pi  # every other draw faces the other way along the row
        out[:, 2] = wrap_angle(out[:, 2])
        return out

    def resample(self, query=None) -> tuple[int, int]:
        """Low-variance resampling, KLD-sized; a share is replaced by loop candidates and recovery draws.

        Returns (particles from loop candidates, random recovery particles).
        """
        cfg = self.cfg
        n_max = cfg.max_particles
        idx = low_variance_indices(self.weights, n_max, self.rng)
        drawn = self.particles[idx[self.rng.permutation(n_max)]]
        n = kld_count(drawn, cfg)
        n_rand = 0
        if cfg.recovery_alpha_slow > 0 and cfg.recovery_alpha_fast > 0 and self.w_slow > 0:
            p_rand = max(0.0, 1.0 - self.w_fast / self.w_slow)
            n_rand = int(self.rng.binomial(n, p_rand)) if p_rand > 0 else 0
            if n_rand:
                # the set collapsed onto a wrong place: re-inflate to max so the random draws can find the robot
                n = max(n, min(n_max, n_rand + cfg.min_particles))
            if p_rand > 0:
                # as ROS amcl: reset the averages after an injection, so it does not spiral into randomness
                self.w_slow = self.w_fast = 0.0
        n_loop = 0
        loop = np.zeros((0, 3))
        if self.proposer is not None and query is not None and cfg.loop_ratio > 0:
            n_track = int(round(cfg.loop_gate_track_ratio * n)) if cfg.loop_gate_track_ratio is not None else None
            loop = self.loop_particles(int(round(cfg.loop_ratio * n)), query, n_track)
            n_loop = len(loop)
        n_keep = max(n - n_loop - n_rand, 0)
        parts = [drawn[:n_keep], loop]
        if n_rand:
            parts.append(self.uniform_particles(n_rand))
        self._set(np.concatenate(parts, axis=0))
        self._force_update = False
        return n_loop, n_rand

    @property
    def converged(self) -> bool:
        """Whether the belief is concentrated: loop_gate_mass of the weight within loop_gate_m of the estimate."""
        return self.converged_mass >= self.cfg.loop_gate_mass

    def estimate(self) -> np.ndarray:
        """(3,) current pose estimate (heaviest cluster, updated at each filter update, carried by odometry between)."""
        return self._estimate.copy()

    def step(self, odom: np.ndarray, points: np.ndarray, query=None) -> AmclStep:
        """Process one frame: odometry pose (3,) in the odometry frame and 2-D band points (m, 2) in the sensor frame.

        The filter updates only after update_min_d metres or update_min_a radians of odometry motion
        (and at the first frame); `query` is handed to the proposer when resampling.
        """
        odom = np.asarray(odom, dtype=np.float64)
        cfg = self.cfg
        if self._odom_ref is None:
            self._odom_ref = odom.copy()
            self._estimate_odom = odom.copy()
        if self._odom_now is not None:
            self._path += float(np.hypot(odom[0] - self._odom_now[0], odom[1] - self._odom_now[1]))
        self._odom_now = odom.copy()
        delta = relative_se2(self._odom_ref, odom)
        moved = np.hypot(delta[0], delta[1]) >= cfg.update_min_d or abs(delta[2]) >= cfg.update_min_a
        n_loop = n_rand = 0
        resampled = False
        if moved or self._force_update:
            if moved:
                self.particles = sample_motion_odometry(
                    self.particles,
                    self._odom_ref,
                    odom,
                    (cfg.odom_alpha1, cfg.odom_alpha2, cfg.odom_alpha3, cfg.odom_alpha4),
                    self.rng,
                )
            self._odom_ref = odom.copy()
            self.sensor_update(points)
            self._estimate = weighted_mode_estimate(self.particles, self.weights)
            self._estimate_odom = odom.copy()
            d = np.hypot(self.particles[:, 0] - self._estimate[0], self.particles[:, 1] - self._estimate[1])
            self.converged_mass = float(self.weights[d <= cfg.loop_gate_m].sum())
            self._updates += 1
            if self._updates % cfg.resample_interval == 0:
                n_loop, n_rand = self.resample(query)
                resampled = True
            self._force_update = False
            updated = True
        else:
            updated = False
        # between updates the estimate follows the odometry (what ROS publishes through map -> odom)
        est = compose_se2(self._estimate, relative_se2(self._estimate_odom, odom))
        return AmclStep(
            estimate=est,
            updated=updated,
            resampled=resampled,
            n_particles=len(self.particles),
            n_injected=n_loop,
            n_random=n_rand,
        )
