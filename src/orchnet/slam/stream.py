"""kiss-icp in a worker process that streams its poses, and a reader thread that decodes scans ahead.

kiss-icp's Python binding holds the GIL while it registers a sweep, so a thread beside it would
wait; a process runs it on the other core while the loop detector and the pose graph work on the
place frames here. The worker reads and decodes the sweeps itself (the dataset folder, not the
points, crosses the process boundary) and sends each sweep's pose as soon as it has it.

Time of a pose. kiss-icp (1.x) deskews a sweep to its latest point and reports the sensor pose at
that instant (its Preprocessing.cpp moves each point by exp((stamp - 1) * motion), stamps normalised
to the sweep's first and last point). A sweep's timestamp (the datasets' timestamps.txt, the
simulator's poses, a driver's stamp of the first firing) is its first point, one sweep period
earlier: at 1 m/s that is 0.1 m along the path, a lead that no rigid alignment of the whole run
removes, since it points along the direction of travel. With per-point times orchnet therefore
takes the pose at each sweep's first point (`sweep_start_poses`): for back-to-back sweeps the pose
kiss-icp reported after the previous sweep (sweep i starts where sweep i-1 ends), across a gap in
the stamps the constant-velocity motion between the two neighbouring ends, and for sweep 0 its
successor's motion run back one period. Without per-point times kiss-icp deskews nothing and its
pose is kept as it is.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from orchnet.errors import DataError, OrchnetError


def _along(a: np.ndarray, b: np.ndarray, f: float) -> np.ndarray:
    """Pose a moved the share f of the way to pose b at constant body velocity: a exp(f log(a^-1 b)) (4x4);
    a itself (the same bits) at f == 0, f < 0 runs the motion backwards."""
    if f == 0.0:
        return np.array(a, dtype=np.float64)
    from scipy.linalg import expm, logm

    rel = np.linalg.inv(a) @ b
    step = np.real(expm(f * np.real(logm(rel))))
    step[3] = (0.0, 0.0, 0.0, 1.0)
    return np.asarray(a, dtype=np.float64) @ step


def _start_share(stamps: np.ndarray | None, period: float, i: int) -> float:
    """Where sweep i's first point lies between the neighbouring sweeps' last points, as a share of the way
    (see sweep_start_poses): 0 for back-to-back sweeps (i >= 1), -1 for sweep 0 followed back to back."""
    if stamps is None or len(stamps) < 2:
        return -1.0 if i == 0 else 0.0
    if i == 0:
        gap = float(stamps[1] - stamps[0])
        return -min(1.0, period / gap) if gap > 0 else -1.0
    gap = float(stamps[i] - stamps[i - 1])
    if not gap > 0:
        return 0.0
    f = (gap - period) / gap
    return 0.0 if abs(f) < 1e-6 else float(min(1.0, max(0.0, f)))


def sweep_start_pose(end: np.ndarray, stamps: np.ndarray | None, period: float, i: int) -> np.ndarray:
    """The sensor pose (4x4) at sweep i's first point, from kiss-icp's poses at the sweeps' last points `end`
    ((>= i + 1, 4, 4); sweep 0 needs sweep 1's as well when there is one); `stamps` (each sweep's first-point
    time, seconds; None: back to back) and the sweep `period` (seconds). See the module docstring."""
    if i == 0:
        if len(end) < 2:
            return np.array(end[0], dtype=np.float64)
        return _along(end[0], end[1], _start_share(stamps, period, 0))
    return _along(end[i - 1], end[i], _start_share(stamps, period, i))


def sweep_start_poses(end: np.ndarray, stamps: np.ndarray | None = None, period: float = 0.1) -> np.ndarray:
    """(N, 4, 4) sensor poses at each sweep's first point from kiss-icp's (N, 4, 4) poses at each sweep's last
    (deskewed runs; see the module docstring): for back-to-back sweeps end[i - 1], across a gap in `stamps` the
    constant-velocity pose between end[i - 1] and end[i], for sweep 0 end[0] moved back one period."""
    end = np.asarray(end, dtype=np.float64)
    if end.ndim != 3 or end.shape[1:] != (4, 4):
        raise DataError(f"sweep_start_poses: expected (N, 4, 4) poses, got shape {end.shape}")
    if stamps is not None and len(stamps) < len(end):
        raise DataError(f"sweep_start_poses: {len(stamps)} timestamps for {len(end)} poses")
    return np.stack([sweep_start_pose(end, stamps, period, i) for i in range(len(end))]) if len(end) else end.copy()


def prefetch(read: Callable[[int], Any], indices: Any, depth: int = 4) -> Iterator[Any]:
    """read(i) for each i of indices, in order, computed up to `depth` items ahead in a thread.

    An exception in read(i) is raised here, at item i; leaving the loop early stops the thread.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def work() -> None:
        try:
            for i in indices:
                item = read(int(i))
                while not stop.is_set():
                    try:
                        q.put((item, None), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
        except Exception as exc:  # handed to the consumer, which raises it at this item
            q.put((None, exc))
            return
        q.put((end, None))

    t = threading.Thread(target=work, name="orchnet-prefetch", daemon=True)
    t.start()
    try:
        while True:
            item, exc = q.get()
            if exc is not None:
                raise exc
            if item is end:
                return
            yield item
    finally:
        stop.set()
        t.join(timeout=5)


def kiss_frame(fields: np.ndarray, use_time: bool, period: float) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) float64 points and kiss-icp's per-point times in [0, 1] (empty without deskew) of one sweep."""
    from orchnet.localize.odometry import sweep_times

    pts = np.empty((len(fields), 3), dtype=np.float64)
    pts[:, 0], pts[:, 1], pts[:, 2] = fields["x"], fields["y"], fields["z"]
    if not use_time:
        return pts, np.zeros(0, dtype=np.float64)
    times = sweep_times(fields, period)
    if len(times) != len(pts):
        times = np.full(len(pts), 0.5)
    return pts, times


class SweepFrames:
    """kiss-icp's input for sweep i of a dataset: (M, 3) float64 points and (M,) times (empty without deskew).

    A native dataset in the compact fixed-point encoding (what the simulator writes) is decoded
    straight from its records: only x, y, z and time, each rounded to float32 as the general reader
    (ScanSequence.scan_fields) rounds it, so kiss-icp gets the same numbers as through kiss_frame
    at a third of the cost. Every other dataset goes through scan_fields and kiss_frame.
    """

    def __init__(self, seq: Any, deskew: bool) -> None:
        from orchnet.localize.odometry import sweep_times

        self.seq = seq
        self.period = 1.0 / float(seq.meta.get("scan_rate_hz", 10.0) or 10.0)
        self._compact = None
        if seq.format == "native" and "scan_encoding" in seq.meta:
            from orchnet.data.native import ScanEncoding

            self._compact = ScanEncoding.from_meta(seq.meta["scan_encoding"], Path(seq.root) / "meta.yaml")
        self.use_time = bool(deskew) and len(seq) > 0 and len(sweep_times(seq.scan_fields(0), self.period)) > 0

    def __call__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if self._compact is None:
            return kiss_frame(self.seq.scan_fields(i), self.use_time, self.period)
        return self._decode(i)

    def _decode(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        from orchnet.data.native import COMPACT_RECORD
        from orchnet.data.records import read_records

        if not 0 <= i < len(self.seq):
            raise IndexError(f"scan index {i} out of range for {len(self.seq)} frames")
        name = self.seq.scan_names[i]
        rec = read_records(Path(self.seq.root) / name, COMPACT_RECORD)
        if len(rec) == 0:
            raise DataError(f"{Path(self.seq.root) / name}: empty scan (frame {i}): expected at least one point")
        enc = self._compact
        pts = np.empty((len(rec), 3), dtype=np.float64)
        step = np.float32(enc.xyz_step_m)
        for k, axis in enumerate(("x", "y", "z")):
            pts[:, k] = np.multiply(rec[axis], step, dtype=np.float32)  # integers are exact in float32
        if not self.use_time:
            return pts, np.zeros(0, dtype=np.float64)
        t = np.multiply(rec["time"], np.float32(enc.time_step_s), dtype=np.float32).astype(np.float64)
        lo, hi = t.min(), t.max()
        if hi - lo <= 0:
            return pts, np.full(len(pts), 0.5)
        t -= lo
        t /= max(self.period, 1e-9)
        return pts, np.clip(t, 0.0, 1.0, out=t)


def wheel_delta(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(4, 4) motion from planar pose a to b ((3,) x, y, yaw) in a's frame, as kiss-icp's last_delta."""
    from orchnet.localize.odometry import relative_se2

    d = relative_se2(a, b)
    t = np.eye(4)
    c, s = np.cos(d[2]), np.sin(d[2])
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = d[:2]
    return t


#: setting of the worker -> SlamConfig field it comes from (kiss_settings; the defaults fill what a caller leaves out)
KISS_FIELDS = {
    "max_range": "kiss_max_range",
    "min_range": "kiss_min_range",
    "voxel_size": "kiss_voxel_size",
    "max_iterations": "kiss_max_iterations",
    "deskew": "kiss_deskew",
    "max_points_per_voxel": "kiss_max_points_per_voxel",
    "convergence": "kiss_convergence",
    "initial_threshold": "kiss_initial_threshold_m",
    "min_motion": "kiss_min_motion_m",
    "ground_voxel": "kiss_ground_voxel_m",
    "grid_icp": "kiss_grid_icp",
}


def kiss_settings(cfg: Any = None) -> dict[str, Any]:
    """Every kiss-icp setting of a SlamConfig (default: SlamConfig()) by the worker's names."""
    from orchnet.settings.slam import SlamConfig

    cfg = cfg if cfg is not None else SlamConfig()
    return {key: getattr(cfg, field) for key, field in KISS_FIELDS.items()}


def kiss_config(settings: dict[str, Any], use_time: bool, threads: int) -> Any:
    """kiss-icp's KISSConfig from worker settings (missing keys: SlamConfig's defaults)."""
    from kiss_icp.config import KISSConfig

    s = {**kiss_settings(), **settings}
    k = KISSConfig()
    k.data.max_range = float(s["max_range"])
    k.data.min_range = float(s["min_range"])
    k.data.deskew = bool(use_time)
    k.mapping.voxel_size = float(s["voxel_size"])
    k.mapping.max_points_per_voxel = int(s["max_points_per_voxel"])
    k.registration.max_num_iterations = int(s["max_iterations"])
    k.registration.convergence_criterion = float(s["convergence"])
    k.registration.max_num_threads = int(threads)
    k.adaptive_threshold.initial_threshold = float(s["initial_threshold"])
    k.adaptive_threshold.min_motion_th = float(s["min_motion"])
    return k


#: ground test of the ICP points (ground_mask): 2-D cells of this many metres ...
GROUND_CELL_M = 2.0
#: ... a point within this many metres of its cell's lowest point ...
GROUND_BAND_M = 0.3
#: ... in a cell whose lowest point lies within this many metres of the sweep's 2 % height quantile
GROUND_LOW_M = 1.0


def ground_mask(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(N,) bool: which of `points` ((N, 3), sensor frame) lie on the ground seen in `reference` ((M, 3)).

    The ground of a cell of GROUND_CELL_M metres is its lowest reference point, where that point is
    no more than GROUND_LOW_M above the sweep's 2 % height quantile (a cell seen only through a
    canopy or a trunk has no ground); a point is ground within GROUND_BAND_M of its cell's ground.
    A point in a cell without reference points is not ground.
    """
    from orchnet.loops.verify import cell_floor

    pts = np.asarray(points, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    if len(pts) == 0 or len(ref) == 0:
        return np.zeros(len(pts), dtype=bool)
    floor = cell_floor(pts, ref, GROUND_CELL_M)
    return (floor <= np.quantile(ref[:, 2], 0.02) + GROUND_LOW_M) & (pts[:, 2] - floor < GROUND_BAND_M)


def thin_ground_voxelize(kiss: Any, frame: np.ndarray, ground_voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """kiss-icp's voxelize (ICP points at 1.5 voxels, map points at 0.5) with the ground's ICP points at `ground_voxel`.

    The map points are kiss-icp's own; only the ground's share of the ICP points thins out: ground
    fixes height, roll and pitch, which a few hundred points across the disc hold as well as
    thousands, while each ICP point costs a nearest-neighbour search in the densest map voxels.
    """
    from kiss_icp.kiss_icp import KissICP
    from kiss_icp.voxelization import voxel_down_sample

    source, fine = KissICP.voxelize(kiss, frame)  # kiss-icp's own two downsamplings
    g = ground_mask(source, fine)
    if g.any():
        source = np.concatenate([source[~g], voxel_down_sample(np.ascontiguousarray(source[g]), ground_voxel)])
    return source, fine


def make_kiss(settings: dict[str, Any], use_time: bool, threads: int) -> Any:
    """A kiss-icp KissICP from worker settings (missing keys: SlamConfig's defaults).

    The ground's ICP points are thinned when `ground_voxel` is set, and with `grid_icp` (the default)
    the registration is orchnet.slam.grid_icp's: kiss-icp's ICP with a faster closest-point search,
    the same poses (kiss-icp's own search stays as the fallback for a map too large for a grid).
    """
    from functools import partial

    from kiss_icp.kiss_icp import KissICP

    s = {**kiss_settings(), **settings}
    odom = KissICP(kiss_config(settings, use_time, threads))
    if float(s["ground_voxel"]) > 0:
        odom.voxelize = partial(thin_ground_voxelize, odom, ground_voxel=float(s["ground_voxel"]))
    if bool(s["grid_icp"]):
        from orchnet.slam.grid_icp import GridRegistration

        c = odom.config
        odom.registration = GridRegistration(
            c.mapping.voxel_size,
            c.registration.max_num_iterations,
            c.registration.convergence_criterion,
            threads=threads,
            fallback=odom.registration,
        )
    return odom


def _worker(
    conn: Any,
    root: str,
    n: int,
    settings: dict[str, Any],
    wheel: np.ndarray | None,
    threads: int,
    sweep_start: bool = True,
) -> None:
    """The process body: kiss-icp over sweeps 0..n-1 of the dataset at root; sends ("poses", start, (B, 4, 4)).

    With per-point times and `sweep_start` the poses sent are those at each sweep's first point
    (sweep_start_poses: sweep i's is known once sweep i is registered, sweep 0's once sweep 1 is);
    otherwise kiss-icp's own."""
    try:
        from orchnet.data import load_sequence

        full = load_sequence(root, frames="all")
        frames = SweepFrames(full, bool({**kiss_settings(), **settings}["deskew"]) and n > 0)
        odom = make_kiss(settings, frames.use_time, threads)
        t_read = [0.0]

        def read(i: int) -> tuple[np.ndarray, np.ndarray]:
            t = time.thread_time()
            out = frames(i)
            t_read[0] += time.thread_time() - t
            return out

        shift = bool(sweep_start) and frames.use_time
        stamps = np.asarray(full.timestamps, dtype=np.float64)[:n]
        ends = np.empty((n, 4, 4), dtype=np.float64)
        t_kiss, batch, start = 0.0, [], 0
        for i, (pts, times) in enumerate(prefetch(read, range(n), depth=8)):
            if wheel is not None and i > 0:
                # the wheel and gyro motion since the last sweep replaces the constant-velocity guess
                odom.last_delta = wheel_delta(wheel[i - 1], wheel[i])
            t = time.perf_counter()
            odom.register_frame(pts, times)
            t_kiss += time.perf_counter() - t
            ends[i] = odom.last_pose
            if not shift:
                batch.append(ends[i].copy())
            elif i >= 1 or n == 1:
                # sweep i's first point lies between the ends of sweeps i-1 and i (sweep 0's: run back from 1)
                todo = range(start + len(batch), i + 1)
                batch += [sweep_start_pose(ends[: i + 1], stamps, frames.period, k) for k in todo]
            if batch and (len(batch) >= 16 or i == n - 1):
                conn.send(("poses", start, np.stack(batch)))
                start += len(batch)
                batch = []
        conn.send(("done", {"kiss_s": t_kiss, "read_cpu_s": t_read[0]}))
    except OrchnetError as exc:
        conn.send(("error", f"{exc}"))
    except Exception as exc:  # reported to the parent as one line; the parent raises DataError
        conn.send(("error", f"kiss-icp worker: {type(exc).__name__}: {exc}"))
    finally:
        conn.close()


class OdometryStream:
    """kiss-icp over the first n sweeps of a dataset, in a worker process; pose(i) waits for sweep i (sweep 0 for
    sweep 1 as well). The poses are at each sweep's first point when kiss-icp deskews with per-point times and
    `sweep_start` (see the module docstring)."""

    def __init__(
        self,
        root: str | os.PathLike,
        n: int,
        settings: dict[str, Any],
        wheel: np.ndarray | None = None,
        threads: int = 2,
        sweep_start: bool = True,
    ) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # the parent may hold torch's and gtsam's threads: never fork them
        self._conn, child = ctx.Pipe(duplex=False)
        self.root, self.n = Path(root), int(n)
        self.poses = np.full((self.n, 4, 4), np.nan)
        self.have = 0
        self.stats: dict[str, float] = {}
        self.wait_s = 0.0
        self._proc = ctx.Process(
            target=_worker,
            args=(child, str(root), self.n, settings, wheel, int(threads), bool(sweep_start)),
            name="orchnet-kiss",
            daemon=True,
        )
        self._proc.start()
        child.close()

    def _receive(self) -> None:
        try:
            kind, *rest = self._conn.recv()
        except EOFError:
            raise DataError(f"{self.root}: the kiss-icp worker ended without its poses") from None
        if kind == "poses":
            start, block = rest
            self.poses[start : start + len(block)] = block
            self.have = start + len(block)
        elif kind == "done":
            self.stats = dict(rest[0])
        else:
            raise DataError(rest[0])

    def pose(self, i: int) -> np.ndarray:
        """(4, 4) kiss-icp pose of sweep i (in the frame of sweep 0's end), waiting for the worker if needed."""
        t = time.perf_counter()
        while self.have <= i:
            self._receive()
        self.wait_s += time.perf_counter() - t
        return self.poses[i]

    def finish(self) -> np.ndarray:
        """(n, 4, 4) all poses, once the worker is done (its timings in stats)."""
        t = time.perf_counter()
        while self.have < self.n or not self.stats:
            self._receive()
        self.wait_s += time.perf_counter() - t
        self.close()
        return self.poses

    def close(self) -> None:
        """Stop the worker (if still running) and release the pipe."""
        if self._proc.is_alive() and not self.stats:
            self._proc.terminate()
        self._proc.join(timeout=10)
        self._conn.close()
