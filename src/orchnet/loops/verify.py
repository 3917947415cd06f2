"""Geometric verification of loop candidates: register the query scan to the candidate's scan with small_gicp.

Global descriptors are yaw-invariant, so the relative yaw of a revisit is unknown (a lane driven in
the opposite direction is a 180 degree turn). The initial yaw comes from the Scan Context column
shift between the two scans (`orchnet.evaluation.scancontext`; one column = 360 / sectors degrees),
optionally with further evenly spaced yaw seeds; each seed is refined by GICP in two stages
(coarse: larger voxels and correspondence distance, to pull in an offset of a few metres; fine:
the verification voxels). The fitness of a registration is the share of the query's voxel
centres whose nearest neighbour in the candidate lies within `inlier_radius` after alignment; a
candidate is accepted when it reaches `threshold` and the registered translation is within
`max_translation` metres.

Early rejection (`reject_below`): after the coarse stage of a seed its fitness is measured; when it is
below `reject_below` the fine stage is skipped and that seed's result is the coarse one. Every seed
that passes runs exactly the computation it ran without early rejection (same fitness, same pose).
Measured on the quick run's top-5 candidates (autumn: 1,741 pairs, every 5th query; summer: 956,
every 7th): the accepted ones had a coarse-stage fitness of 0.73 or more, and the pairs below 0.5
(15 % of them) ended the fine stage at 0.72 (autumn) and 0.74 (summer) at most, below the 0.8
threshold and below it less the aliasing tests' 0.05 margin, so neither the accepted loops nor the
aliasing decisions change, while those pairs skip the fine stage. At 0.6 a quarter to 42 % would
skip it, but a summer pair ended at 0.765, inside that margin. The fine stage can raise a fitness a
lot (by 0.43 in the sample), so this is a measured rule, not a bound: `reject_below=0` turns it off
(re-ranking studies that rank the rejected candidates too).

Off-pose candidates (`register(..., expect=(xyz, radius))`): a caller that will refuse a registration putting
the query farther than some tolerance from a known place (the loop detector's own-pose test within a run: the
place where the stream's own poses put the query, in the match's frame) passes that place and tolerance plus a
margin; a seed whose coarse stage ends farther than that from it skips the fine stage, and its result is the
coarse one (fitness and pose), which the caller refuses as it would the fine one. The margin is a measured
bound on how far the fine stage moves a registration: over every registration of the v3 quick orchard's seed-0
runs that ran a fine stage (autumn 3,961, summer 2,643) it moved the pose by 2.69 m at most (99th percentile
1.36 / 1.52 m); the detector uses 1.5 x that, 4 m (LoopDetector.off_pose_margin_m; docs/loops.md). Every other
registration, and every seed within reach, runs exactly as without `expect`.

Convergence (`convergence_deg`, `convergence_m`): a GICP stage stops once an update turns by less than
0.5 degrees and moves by less than 1 cm (small_gicp's defaults, 0.1 degrees and 1 mm, are the previous
path). Along an orchard row the alignment is nearly degenerate, so with the tighter steps half of the
top-5 pairs ran to the iteration limit while creeping along the row by millimetres. On 160 real quick
pairs (autumn and summer, all accepted ones included) the looser steps cut the GICP iterations by 40 %
(1.6x less registration time), changed no decision and moved the fitness by at most 0.014 and an
accepted pose by at most 0.1 m.

Scene-relative acceptance (`relative_threshold`, off by default (0); 0.95 with `relative_floor` 0.7 is
the measured setting; used by the loop detector, which knows the stream): how high a fitness the same
place can reach depends on the scene, not only on the match. Bare autumn trees return a sparse, changing
scatter of twigs, so two scans of the same spot a metre apart overlap less than two scans of a leafy
wall. The detector registers each query to its own scan `relative_gap_m` back along its path (with
poses; `relative_lag` scans back without), and a candidate then needs min(threshold, max(relative_floor,
relative_threshold x that fitness)). Measured on the v3 quick orchard, seed 0
(`benchmarks/true_pair_fitness.py`, every 8th anchor, each anchor's nearest true revisit and nearest
frame of a neighbouring lane): at the fixed 0.8 only 25 % of the true autumn revisits pass (summer 68 %,
summer on the autumn map 73 %), while the query's own scan a metre back reaches a median of 0.78 there;
with the relative rule 75 % / 81 % / 83 % pass, and the nearest neighbouring-lane frames pass 0 -> 8 %,
8 -> 11 %, 28 -> 36 % (the aliasing tests are there for those). The settings were chosen on that seed
only. Live on the held-out seed 1000 (docs/loops.md) the rule lifts autumn loop recall from 35 % to 91 %
but lets two-lane aliases (7 m off) into the summer run (precision 100 -> 94.5 %), so it is not on by
default: a false loop costs a robot more than a missed one. `relative_threshold=0` (the default) is the
fixed threshold.

Worker processes (`workers`, default 0): small_gicp holds the GIL while it aligns, so a second core
is used through processes (orchnet.loops.workers): `register_many` (a query's candidates) and
`refine_many` (seeds of one pair, e.g. the aliasing tests' lane shifts: aliasing.lane_alternatives)
share their registrations with them, with the same results as in-process; every prepared scan is pushed to
them at once so they build its structures while the caller goes on. Not a setting of the results,
so not in params(): a verifier built from saved params runs in-process until `workers` is set.

Overlap (with workers): `prepare_async` hands a raw scan to a worker, which crops, grids and
voxelises it (the same `prepare` code on the same points, so the same arrays) and builds its
structures while the caller describes the scan; `register_many_with` registers a query's candidates
and further seeded registrations (`refine` tasks, e.g. the frames the aliasing tests will propose)
in one shared batch. Without workers both run in this process exactly as before (prepare after the
caller's own work, one task after another). Neither changes a number: every result comes from the
same code on the same inputs, whichever process ran it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from orchnet.errors import ConfigError, DataError

if TYPE_CHECKING:
    from orchnet.loops.workers import RegistrationPool

#: the scene-relative threshold measured in docs/loops.md (chosen on v3 seed 0); the default is 0 (off)
MEASURED_RELATIVE_THRESHOLD = 0.95

#: PreparedScan.key: unique within this process (a worker caches a scan's structures under it)
_keys = itertools.count()


def _small_gicp():
    from orchnet.utils.optional import require

    return require("small_gicp", "geometric verification of loop candidates")


def cell_floor(points: np.ndarray, reference: np.ndarray, cell: float) -> np.ndarray:
    """(N,) height of the lowest `reference` point in each of `points`' `cell` x `cell` metre columns
    (inf where the column holds no reference point); both non-empty, (K, >=3)."""
    pi = np.floor(points[:, :2] / cell).astype(np.int64)
    ri = pi if reference is points else np.floor(reference[:, :2] / cell).astype(np.int64)
    # per column: ten times faster than min(axis=0) over (N, 2) rows
    x0, y0 = min(pi[:, 0].min(), ri[:, 0].min()), min(pi[:, 1].min(), ri[:, 1].min())
    width = int(max(pi[:, 1].max(), ri[:, 1].max())) - y0 + 1
    # columns indexed densely (a scan's extent over the cell is small), no sort of the keys
    pkey = (pi[:, 0] - x0) * width + (pi[:, 1] - y0)
    rkey = pkey if ri is pi else (ri[:, 0] - x0) * width + (ri[:, 1] - y0)
    zmin = np.full(int(max(pkey.max(), rkey.max())) + 1, np.inf)
    np.minimum.at(zmin, rkey, reference[:, 2])
    return zmin[pkey]


def remove_ground(points: np.ndarray, cell: float = 2.0, height: float = 0.3) -> np.ndarray:
    """Points more than `height` metres above the lowest point of their `cell` x `cell` metre column.

    The ground plane matches under any horizontal shift, so it would inflate the fitness of a wrong
    alignment; trunks, canopies and structures are what tell two places apart.
    """
    return points[points[:, 2] > cell_floor(points, points, cell) + height]


#: (xyz (3,) float64, radius metres): where a caller requires a registered query to lie, in the match's frame
Expect = tuple[np.ndarray, float]


def _off(t: np.ndarray, expect: Expect) -> bool:
    """Whether T_match_query `t` puts the query farther than expect's radius from expect's position."""
    xyz, radius = expect
    return float(np.linalg.norm(t[:3, 3] - np.asarray(xyz, dtype=np.float64))) > float(radius)


def _expects(expects: Sequence[Expect | None] | None, n: int) -> list[Expect | None]:
    if expects is None:
        return [None] * n
    out = list(expects)
    if len(out) != n:
        raise ValueError(f"register_many: {len(out)} expects for {n} matches")
    return out


def yaw_matrix(yaw: float) -> np.ndarray:
    """4x4 float64 rotation about z by `yaw` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    return t


@dataclass
class PreparedScan:
    """A scan ready for verification: voxel centres (n, 3) float32 in the sensor frame and its Scan Context grid.

    `key` names the scan to registration workers (orchnet.loops.workers); the arrays are not changed after
    construction (a worker holds a copy).
    """

    cloud: np.ndarray
    grid: np.ndarray
    _gicp: Any = field(default=None, repr=False, compare=False)
    key: int = field(default_factory=lambda: next(_keys), repr=False, compare=False)
    #: the grid's unit Scan Context columns as query and as candidate (Verifier.seeds), built once
    _columns: Any = field(default=None, repr=False, compare=False)


class PendingScan:
    """A scan being prepared (Verifier.prepare_async): `result()` the PreparedScan (raising prepare's DataError),
    `cancel()` when it is no longer wanted (idempotent; a no-op after result())."""

    def __init__(self, verifier: Verifier, points: np.ndarray, ticket: Any = None) -> None:
        self._verifier, self._points, self._ticket = verifier, points, ticket
        self._scan: PreparedScan | None = None

    def result(self) -> PreparedScan:
        """The prepared scan: the worker's (waiting for it) or, without one, prepared here now."""
        if self._scan is None:
            ticket, self._ticket = self._ticket, None
            pool = self._verifier._pool
            if ticket is not None and pool is not None:
                self._scan = pool.prepared(ticket)  # None: the worker failed (the pool is closed)
            if self._scan is None:
                self._scan = self._verifier.prepare(self._points)
            self._points = None
        return self._scan

    def cancel(self) -> None:
        """Drop the scan (the worker's reply is still collected, so the pipe stays in step)."""
        ticket, self._ticket, self._points = self._ticket, None, None
        pool = self._verifier._pool
        if ticket is not None and pool is not None:
            pool.discard(ticket)


@dataclass
class Verification:
    """Result of registering a query to one candidate: fitness in [0, 1], T_match_query (4x4), accepted."""

    fitness: float
    relative_pose: np.ndarray
    accepted: bool


class Verifier:
    """small_gicp registration with Scan Context (or evenly spaced) yaw seeds; see the module docstring."""

    def __init__(
        self,
        voxel: float = 0.5,
        max_range: float = 30.0,
        inlier_radius: float = 0.5,
        threshold: float = 0.8,
        max_translation: float = 10.0,
        yaw_seeds: int = 0,
        coarse_voxel: float = 1.0,
        coarse_correspondence: float = 3.0,
        fine_correspondence: float = 1.0,
        registration: str = "GICP",
        sectors: int = 60,
        rings: int = 20,
        num_threads: int = 1,
        ground_height: float = 0.3,
        ground_cell: float = 2.0,
        coarse_iterations: int = 30,
        fine_iterations: int = 20,
        reject_below: float = 0.5,
        convergence_deg: float = 0.5,
        convergence_m: float = 0.01,
        workers: int = 0,
        worker_cache: int = 2048,
        relative_threshold: float = 0.0,
        relative_floor: float = 0.7,
        relative_gap_m: float = 1.0,
        relative_lag: int = 4,
    ) -> None:
        if voxel <= 0 or max_range <= 0 or inlier_radius <= 0 or coarse_voxel <= 0:
            raise ConfigError(
                f"Verifier: voxel={voxel}, max_range={max_range}, inlier_radius={inlier_radius}, "
                f"coarse_voxel={coarse_voxel}: expected positive metres"
            )
        if not 0.0 <= threshold <= 1.0:
            raise ConfigError(f"Verifier: threshold={threshold}: expected a fitness in [0, 1]")
        if not 0.0 <= reject_below <= 1.0:
            raise ConfigError(f"Verifier: reject_below={reject_below}: expected a fitness in [0, 1] (0: off)")
        if not (convergence_deg > 0 and convergence_m > 0):
            raise ConfigError(
                f"Verifier: convergence_deg={convergence_deg}, convergence_m={convergence_m}: expected a positive "
                "rotation (degrees) and translation (metres) step below which GICP stops"
            )
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
            raise ConfigError(f"Verifier: workers={workers!r}: expected a whole number of extra processes >= 0")
        if yaw_seeds < 0:
            raise ConfigError(f"Verifier: yaw_seeds={yaw_seeds}: expected >= 0 extra seeds")
        if not (0.0 <= relative_threshold <= 1.0 and 0.0 <= relative_floor <= 1.0):
            raise ConfigError(
                f"Verifier: relative_threshold={relative_threshold}, relative_floor={relative_floor}: expected "
                "shares in [0, 1] (relative_threshold 0: off)"
            )
        if not (relative_gap_m > 0 and math.isfinite(relative_gap_m)):
            raise ConfigError(f"Verifier: relative_gap_m={relative_gap_m}: expected positive metres")
        if isinstance(relative_lag, bool) or not isinstance(relative_lag, int) or relative_lag < 1:
            raise ConfigError(f"Verifier: relative_lag={relative_lag!r}: expected a whole number of scans >= 1")
        if registration not in ("ICP", "PLANE_ICP", "GICP"):
            raise ConfigError(f"Verifier: registration={registration!r}: expected ICP, PLANE_ICP or GICP")
        from orchnet.evaluation.scancontext import ScanContext

        self.voxel, self.max_range, self.inlier_radius = float(voxel), float(max_range), float(inlier_radius)
        self.threshold, self.max_translation = float(threshold), float(max_translation)
        self.yaw_seeds = int(yaw_seeds)
        self.coarse_voxel, self.coarse_correspondence = float(coarse_voxel), float(coarse_correspondence)
        self.fine_correspondence = float(fine_correspondence)
        self.registration, self.num_threads = registration, int(num_threads)
        self.ground_height, self.ground_cell = float(ground_height), float(ground_cell)
        self.coarse_iterations, self.fine_iterations = int(coarse_iterations), int(fine_iterations)
        self.reject_below = float(reject_below)
        self.convergence_deg, self.convergence_m = float(convergence_deg), float(convergence_m)
        self.relative_threshold, self.relative_floor = float(relative_threshold), float(relative_floor)
        self.relative_gap_m, self.relative_lag = float(relative_gap_m), int(relative_lag)
        self.sc = ScanContext(rings=rings, sectors=sectors, max_radius=self.max_range, candidates=1)
        #: extra registration processes (0: everything in this process); not a setting of the results
        self.workers, self.worker_cache = int(workers), int(worker_cache)
        self._pool: RegistrationPool | None = None
        #: False: the path before the overlap (prepare_async prepares in-process after the caller's work,
        #: register_many_with runs its refine tasks after the batch, seeds() re-derives the columns);
        #: same results, kept for benchmarks/detector_speed.py
        self._fast = True
        _small_gicp()

    def params(self) -> dict[str, Any]:
        """The settings, JSON-able (saved with a detector database)."""
        return {
            "voxel": self.voxel,
            "max_range": self.max_range,
            "inlier_radius": self.inlier_radius,
            "threshold": self.threshold,
            "max_translation": self.max_translation,
            "yaw_seeds": self.yaw_seeds,
            "coarse_voxel": self.coarse_voxel,
            "coarse_correspondence": self.coarse_correspondence,
            "fine_correspondence": self.fine_correspondence,
            "registration": self.registration,
            "sectors": self.sc.sectors,
            "rings": self.sc.rings,
            "num_threads": self.num_threads,
            "ground_height": self.ground_height,
            "ground_cell": self.ground_cell,
            "coarse_iterations": self.coarse_iterations,
            "fine_iterations": self.fine_iterations,
            "reject_below": self.reject_below,
            "convergence_deg": self.convergence_deg,
            "convergence_m": self.convergence_m,
            "relative_threshold": self.relative_threshold,
            "relative_floor": self.relative_floor,
            "relative_gap_m": self.relative_gap_m,
            "relative_lag": self.relative_lag,
        }

    # ---- worker processes --------------------------------------------------------------------
    @property
    def pool(self) -> RegistrationPool | None:
        """The registration workers (started on first use when workers > 0; None when off or closed)."""
        if self.workers > 0 and self._pool is None:
            from orchnet.loops.workers import RegistrationPool

            self._pool = RegistrationPool(self.params(), workers=self.workers, cache=self.worker_cache)
        if self._pool is not None and not self._pool.alive:
            return None
        return self._pool

    def close(self) -> None:
        """Stop the registration workers, if any (later calls run in this process)."""
        if self._pool is not None:
            self._pool.close()
        self.workers = 0

    def __enter__(self) -> Verifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- per scan ---------------------------------------------------------------------------
    def prepare(self, points: np.ndarray) -> PreparedScan:
        """Crop a raw (M, >=3) scan to `max_range` metres (horizontal), voxel-downsample it and grid it."""
        sg = _small_gicp()
        pts = np.asarray(points)[:, :3].astype(np.float64)
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < self.max_range]
        if len(pts) == 0:
            raise DataError(f"verification: no points within {self.max_range:g} m of the sensor")
        grid = self.sc.describe(pts)
        if self.ground_height > 0:
            pts = remove_ground(pts, self.ground_cell, self.ground_height)
        down = sg.voxelgrid_sampling(sg.PointCloud(pts), self.voxel, num_threads=1)
        cloud = np.asarray(down.points())[:, :3].astype(np.float32)
        if len(cloud) < 10:
            raise DataError(f"verification: only {len(cloud)} voxels above the ground within {self.max_range:g} m")
        scan = PreparedScan(cloud=cloud, grid=grid)
        pool = self.pool
        if pool is not None:
            pool.push(scan)  # the workers build its structures while the caller goes on
        return scan

    def prepare_async(self, points: np.ndarray) -> PendingScan:
        """prepare(points), started now in a registration worker when there is one (see the module docstring);
        without workers it runs at `result()`, in this process. The same PreparedScan either way."""
        pool = self.pool if self._fast else None
        ticket = pool.prepare(points) if pool is not None else None
        return PendingScan(self, points, ticket)

    def from_stored(self, cloud: np.ndarray, grid: np.ndarray) -> PreparedScan:
        """A PreparedScan from arrays saved with a database."""
        return PreparedScan(cloud=np.asarray(cloud, dtype=np.float32), grid=np.asarray(grid, dtype=np.float32))

    def _gicp_of(self, scan: PreparedScan) -> Any:
        """(fine cloud, fine tree, coarse cloud, coarse tree) small_gicp structures, built once per scan."""
        if scan._gicp is None:
            sg = _small_gicp()
            pts = scan.cloud.astype(np.float64)
            fine, fine_tree = sg.preprocess_points(
                pts, downsampling_resolution=self.voxel, num_neighbors=10, num_threads=self.num_threads
            )
            coarse, coarse_tree = sg.preprocess_points(
                pts, downsampling_resolution=self.coarse_voxel, num_neighbors=10, num_threads=self.num_threads
            )
            scan._gicp = (fine, fine_tree, coarse, coarse_tree)
        return scan._gicp

    def scene_threshold(self, own_fitness: float) -> float:
        """The fitness a candidate of a query needs, given `own_fitness` (the query registered to its own scan
        `relative_gap_m` back; NaN when unknown): min(threshold, max(relative_floor, relative_threshold x
        own_fitness)), or `threshold` when the rule is off or own_fitness unknown (see the module docstring)."""
        if self.relative_threshold <= 0 or not math.isfinite(own_fitness):
            return self.threshold
        return min(self.threshold, max(self.relative_floor, self.relative_threshold * own_fitness))

    # ---- per pair ---------------------------------------------------------------------------
    def seeds(self, query: PreparedScan, match: PreparedScan) -> list[float]:
        """Initial yaws (radians, query in the match's frame): the Scan Context shift, then any even seeds."""
        if self._fast:
            # what ScanContext.distance computes, the unit columns of each grid derived once per scan
            _, n = self.sc._match_columns(*self._columns_of(query)[0], *self._columns_of(match)[1])
            shift = int(n[0, 0])
        else:
            _, shift = self.sc.distance(query.grid, match.grid)
        yaws = [2 * np.pi * shift / self.sc.sectors]
        yaws += [yaws[0] + 2 * np.pi * (k + 1) / (self.yaw_seeds + 1) for k in range(self.yaw_seeds)]
        return [float(np.mod(y + np.pi, 2 * np.pi) - np.pi) for y in yaws]

    def _columns_of(self, scan: PreparedScan) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """((unit columns, mask) of the grid as a query, the same as a candidate), as ScanContext.distance
        forms them."""
        if scan._columns is None:
            g = np.asarray(scan.grid)
            scan._columns = (self.sc._columns(g[None]), self.sc._columns(g[None, None]))
        return scan._columns

    def fitness(self, query: PreparedScan, match: PreparedScan, t_match_query: np.ndarray) -> float:
        """Share of the query's voxel centres within inlier_radius of the match's after applying T_match_query."""
        _, _, _, _ = self._gicp_of(match)
        tree = match._gicp[1]
        q = query.cloud.astype(np.float64) @ t_match_query[:3, :3].T + t_match_query[:3, 3]
        _, sq = tree.batch_nearest_neighbor_search(q, num_threads=self.num_threads)
        sq = np.asarray(sq, dtype=np.float64).ravel()
        return float(np.mean(sq <= self.inlier_radius**2)) if len(sq) else 0.0

    def align(self, query: PreparedScan, match: PreparedScan, init: np.ndarray, stage: str) -> np.ndarray:
        """T_match_query after one GICP stage ("coarse" or "fine") started at `init` (4x4); `init` itself
        when that stage has no iterations."""
        qf, _, qc, _ = self._gicp_of(query)
        mf, mft, mc, mct = self._gicp_of(match)
        if stage == "coarse":
            target, source, tree, corr, iters = mc, qc, mct, self.coarse_correspondence, self.coarse_iterations
        else:
            target, source, tree, corr, iters = mf, qf, mft, self.fine_correspondence, self.fine_iterations
        if iters <= 0:
            return init
        return (
            _small_gicp()
            .align(
                target,
                source,
                tree,
                init_T_target_source=init,
                registration_type=self.registration,
                max_correspondence_distance=corr,
                num_threads=self.num_threads,
                max_iterations=iters,
                rotation_epsilon=np.deg2rad(self.convergence_deg),
                translation_epsilon=self.convergence_m,
            )
            .T_target_source
        )

    def register(self, query: PreparedScan, match: PreparedScan, expect: Expect | None = None) -> Verification:
        """Best registration over the yaw seeds: fitness, T_match_query and the acceptance decision.

        `expect` (xyz, radius): where the caller will require the registered query to lie, in the match's
        frame; a seed whose coarse stage ends farther than `radius` metres from `xyz` skips the fine stage
        (its result is the coarse one; see the module docstring, "Off-pose candidates")."""
        best: Verification | None = None
        for yaw in self.seeds(query, match):
            t = yaw_matrix(yaw)
            fit = None
            for stage in ("coarse", "fine"):
                t = self.align(query, match, t, stage)
                if stage == "coarse" and self.fine_iterations > 0 and (self.reject_below > 0 or expect is not None):
                    t = np.array(t, dtype=np.float64)
                    if expect is not None and _off(t, expect):
                        fit = self.fitness(query, match, t)  # the caller refuses it wherever the fine stage ends
                        break
                    if self.reject_below > 0:
                        coarse_fit = self.fitness(query, match, t)
                        if coarse_fit < self.reject_below:
                            fit = coarse_fit  # hopeless after the coarse stage: the fine stage is skipped
                            break
            t = np.array(t, dtype=np.float64)
            if fit is None:
                fit = self.fitness(query, match, t)
            if best is None or fit > best.fitness:
                ok = fit >= self.threshold and float(np.linalg.norm(t[:3, 3])) <= self.max_translation
                best = Verification(fitness=fit, relative_pose=t, accepted=bool(ok))
        assert best is not None
        return best

    def refine(
        self, query: PreparedScan, match: PreparedScan, init: np.ndarray, coarse: bool = False
    ) -> tuple[float, np.ndarray]:
        """(fitness, T_match_query) of a registration started at `init` (4x4): the fine stage, after the
        coarse one when `coarse` (no early rejection; e.g. the aliasing tests' lane-shifted seeds)."""
        t = np.asarray(init, dtype=np.float64)
        for stage in ("coarse", "fine") if coarse else ("fine",):
            t = self.align(query, match, t, stage)
        t = np.array(t, dtype=np.float64)
        return self.fitness(query, match, t), t

    def register_many(
        self,
        query: PreparedScan,
        matches: Sequence[PreparedScan],
        expects: Sequence[Expect | None] | None = None,
    ) -> list[Verification]:
        """register(query, m, e) for every m (and its `expects` entry, None by default), in order (one call per
        query scan, for callers with a top-k list); shared with the worker processes when `workers` > 0, with
        the same results."""
        ex = _expects(expects, len(matches))
        pool = self.pool
        if pool is None:
            return [self.register(query, m, e) for m, e in zip(matches, ex)]
        return pool.run(self, query, [("register", m, e) for m, e in zip(matches, ex)])

    def register_many_with(
        self,
        query: PreparedScan,
        matches: Sequence[PreparedScan],
        refines: Sequence[tuple[PreparedScan, np.ndarray, bool]] = (),
        expects: Sequence[Expect | None] | None = None,
    ) -> tuple[list[Verification], list[tuple[float, np.ndarray]]]:
        """(register_many(query, matches, expects), [refine(query, match, init, coarse) for each of `refines`]),
        the two lists run as one batch shared with the workers (see the module docstring); the same results."""
        ex = _expects(expects, len(matches))
        pool = self.pool
        if pool is None or not self._fast or not refines:
            regs = self.register_many(query, matches, ex) if matches else []
            return regs, [self.refine(query, m, t, coarse) for m, t, coarse in refines]
        tasks = [("register", m, e) for m, e in zip(matches, ex)]
        tasks += [("refine", m, np.asarray(t, dtype=np.float64), bool(coarse)) for m, t, coarse in refines]
        out = pool.run(self, query, tasks)
        return out[: len(matches)], out[len(matches) :]

    def refine_many(
        self, query: PreparedScan, match: PreparedScan, inits: Sequence[np.ndarray], coarse: bool = False
    ) -> list[tuple[float, np.ndarray]]:
        """refine(query, match, init, coarse) for every init, in order; shared with the workers like register_many."""
        pool = self.pool
        if pool is None:
            return [self.refine(query, match, t, coarse) for t in inits]
        return pool.run(self, query, [("refine", match, np.asarray(t, dtype=np.float64), coarse) for t in inits])
