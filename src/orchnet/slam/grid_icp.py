"""kiss-icp's point-to-map ICP over a dense voxel grid, with a pruned nearest-neighbour search.

kiss-icp (1.x) registers each sweep to its local map by a Geman-McClure-weighted point-to-point ICP;
for every ICP point and iteration it looks up all 27 voxels around the point in a hash map and takes
the closest of their points. That search is nearly all of orchnet's SLAM time on leafless (autumn)
rows (docs/localize.md, "Where kiss-icp's time goes"). `GridRegistration` is a drop-in replacement
for kiss-icp's `Registration` that solves the same problem with the same steps (correspondences
closer than the threshold, the same weights, Jacobians, 6x6 solve, SE(3) update and stopping rule) on
the same map, but finds each closest point faster:

- the local map's points are sorted once per sweep into a dense array of voxels (the map never
  reaches farther than kiss-icp's range around the robot, so the grid is small);
- the point's own voxel is searched first, and a neighbouring voxel is skipped when even its closest
  face is farther than the best point found so far (or than the correspondence threshold): a skipped
  voxel cannot hold a closer point, so the closest point is the one kiss-icp finds.

The result equals kiss-icp's up to the order of floating-point sums (tests/test_grid_icp.py checks
the poses against kiss-icp's own registration on real sweeps). `make_kiss` installs it
(`SlamConfig.kiss_grid_icp`, default on).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit, prange

#: kiss-icp's order of the 27 voxels around a point (own voxel first); ties keep the first closest point
_SHIFTS = np.array(
    [
        [0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
        [1, 1, 0], [1, -1, 0], [-1, 1, 0], [-1, -1, 0], [1, 0, 1], [1, 0, -1], [-1, 0, 1],
        [-1, 0, -1], [0, 1, 1], [0, 1, -1], [0, -1, 1], [0, -1, -1], [1, 1, 1], [1, 1, -1],
        [1, -1, 1], [1, -1, -1], [-1, 1, 1], [-1, 1, -1], [-1, -1, 1], [-1, -1, -1],
    ],
    dtype=np.int64,
)  # fmt: skip

#: a grid of more voxels than this is not built (the caller falls back to kiss-icp's own search)
MAX_GRID_VOXELS = 30_000_000
#: m^2 of slack in the skip test, so that rounding at a voxel face never skips the closest point
_SLACK = 1e-9


@njit(cache=True)
def _bounds(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """The lowest voxel (minus one) and the grid's size (plus one each side) of points."""
    lo = np.full(3, np.iinfo(np.int64).max, dtype=np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, dtype=np.int64)
    for i in range(points.shape[0]):
        for k in range(3):
            v = np.int64(np.floor(points[i, k] / voxel))
            lo[k] = min(lo[k], v)
            hi[k] = max(hi[k], v)
    return lo - 1, hi - lo + 3


@njit(cache=True)
def _bucket(points: np.ndarray, voxel: float, lo: np.ndarray, dims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points sorted by voxel (stable) and each voxel's start in them ((V + 1,) offsets)."""
    n = points.shape[0]
    cells = np.empty(n, dtype=np.int64)
    for i in range(n):
        a = np.int64(np.floor(points[i, 0] / voxel)) - lo[0]
        b = np.int64(np.floor(points[i, 1] / voxel)) - lo[1]
        c = np.int64(np.floor(points[i, 2] / voxel)) - lo[2]
        cells[i] = (a * dims[1] + b) * dims[2] + c
    starts = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    for i in range(n):
        starts[cells[i] + 1] += 1
    for k in range(1, starts.shape[0]):
        starts[k] += starts[k - 1]
    fill = starts[:-1].copy()
    out = np.empty_like(points)
    for i in range(n):
        j = fill[cells[i]]
        out[j] = points[i]
        fill[cells[i]] = j + 1
    return out, starts


@njit(cache=True, parallel=True)
def _associate(
    src: np.ndarray,
    pts: np.ndarray,
    starts: np.ndarray,
    lo: np.ndarray,
    dims: np.ndarray,
    voxel: float,
    max_d2: float,
    shifts: np.ndarray,
) -> np.ndarray:
    """(N,) index into pts of each source point's closest map point in its 27 voxels (-1: none within the threshold)."""
    n = src.shape[0]
    out = np.full(n, -1, dtype=np.int64)
    for i in prange(n):
        qx, qy, qz = src[i, 0], src[i, 1], src[i, 2]
        vx = np.int64(np.floor(qx / voxel))
        vy = np.int64(np.floor(qy / voxel))
        vz = np.int64(np.floor(qz / voxel))
        # distances to the faces of the own voxel: below (d*0) and above (d*1)
        dx0, dx1 = qx - vx * voxel, (vx + 1) * voxel - qx
        dy0, dy1 = qy - vy * voxel, (vy + 1) * voxel - qy
        dz0, dz1 = qz - vz * voxel, (vz + 1) * voxel - qz
        best, bi = max_d2, np.int64(-1)
        for s in range(shifts.shape[0]):
            sx, sy, sz = shifts[s, 0], shifts[s, 1], shifts[s, 2]
            gap = 0.0
            if sx == 1:
                gap += dx1 * dx1
            elif sx == -1:
                gap += dx0 * dx0
            if sy == 1:
                gap += dy1 * dy1
            elif sy == -1:
                gap += dy0 * dy0
            if sz == 1:
                gap += dz1 * dz1
            elif sz == -1:
                gap += dz0 * dz0
            if gap > best + _SLACK:
                continue
            a, b, c = vx + sx - lo[0], vy + sy - lo[1], vz + sz - lo[2]
            if a < 0 or b < 0 or c < 0 or a >= dims[0] or b >= dims[1] or c >= dims[2]:
                continue
            cell = (a * dims[1] + b) * dims[2] + c
            for j in range(starts[cell], starts[cell + 1]):
                ex, ey, ez = pts[j, 0] - qx, pts[j, 1] - qy, pts[j, 2] - qz
                d2 = ex * ex + ey * ey + ez * ez
                if d2 < best:
                    best, bi = d2, j
        out[i] = bi
    return out


@njit(cache=True)
def _system(src: np.ndarray, pts: np.ndarray, idx: np.ndarray, kernel: float) -> tuple[np.ndarray, np.ndarray, int]:
    """kiss-icp's linear system: sum of w J^T J and w J^T r over the correspondences, J = [I, -hat(p)]."""
    jtj = np.zeros((6, 6))
    jtr = np.zeros(6)
    jac = np.zeros((3, 6))
    k2 = kernel * kernel
    m = 0
    for i in range(src.shape[0]):
        j = idx[i]
        if j < 0:
            continue
        m += 1
        px, py, pz = src[i, 0], src[i, 1], src[i, 2]
        r0, r1, r2 = px - pts[j, 0], py - pts[j, 1], pz - pts[j, 2]
        e = kernel + r0 * r0 + r1 * r1 + r2 * r2
        w = k2 / (e * e)
        jac[0, 0], jac[1, 1], jac[2, 2] = 1.0, 1.0, 1.0
        # -hat(p)
        jac[0, 3], jac[0, 4], jac[0, 5] = 0.0, pz, -py
        jac[1, 3], jac[1, 4], jac[1, 5] = -pz, 0.0, px
        jac[2, 3], jac[2, 4], jac[2, 5] = py, -px, 0.0
        for a in range(6):
            ja0, ja1, ja2 = jac[0, a], jac[1, a], jac[2, a]
            jtr[a] += w * (ja0 * r0 + ja1 * r1 + ja2 * r2)
            for b in range(6):
                jtj[a, b] += w * (ja0 * jac[0, b] + ja1 * jac[1, b] + ja2 * jac[2, b])
    return jtj, jtr, m


@njit(cache=True)
def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(4, 4) exponential of a twist (translation part first, then rotation), as Sophus::SE3d::exp."""
    w0, w1, w2 = xi[3], xi[4], xi[5]
    theta = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    hat = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
    hat2 = hat @ hat
    t = np.eye(4)
    if theta < 1e-10:  # Sophus' expansion for a vanishing rotation: V = R
        r = np.eye(3) + hat + 0.5 * hat2
        jv = r
    else:
        a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / (theta * theta)
        r = np.eye(3) + a * hat + b * hat2
        jv = np.eye(3) + b * hat + (theta - np.sin(theta)) / (theta * theta * theta) * hat2
    t[:3, :3] = r
    t[:3, 3] = jv @ xi[:3].copy()
    return t


@njit(cache=True)
def _solve6(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a x = b (6 x 6, Gaussian elimination, partial pivoting); a vanishing pivot's unknown is 0."""
    m = a.copy()
    x = b.copy()
    n = m.shape[0]
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(m[i, i]))
    tol = 1e-12 * scale if scale > 0 else 0.0
    piv = np.arange(n)
    ok = np.ones(n, dtype=np.bool_)
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(m[i, k]) > abs(m[p, k]):
                p = i
        if p != k:
            for j in range(n):
                m[k, j], m[p, j] = m[p, j], m[k, j]
            x[k], x[p] = x[p], x[k]
            piv[k], piv[p] = piv[p], piv[k]
        if abs(m[k, k]) <= tol:
            ok[k] = False
            continue
        for i in range(k + 1, n):
            f = m[i, k] / m[k, k]
            if f != 0.0:
                for j in range(k, n):
                    m[i, j] -= f * m[k, j]
                x[i] -= f * x[k]
    out = np.zeros(n)
    for k in range(n - 1, -1, -1):
        if not ok[k]:
            continue
        acc = x[k]
        for j in range(k + 1, n):
            acc -= m[k, j] * out[j]
        out[k] = acc / m[k, k]
    return out


@njit(cache=True)
def _icp(
    src: np.ndarray,
    pts: np.ndarray,
    starts: np.ndarray,
    lo: np.ndarray,
    dims: np.ndarray,
    voxel: float,
    max_distance: float,
    kernel: float,
    max_iterations: int,
    convergence: float,
    shifts: np.ndarray,
) -> tuple[np.ndarray, int]:
    """kiss-icp's ICP loop on points already moved by the initial guess: (the correction T_icp, iterations)."""
    t_icp = np.eye(4)
    cur = src.copy()
    it = 0
    for _ in range(max_iterations):
        idx = _associate(cur, pts, starts, lo, dims, voxel, max_distance * max_distance, shifts)
        jtj, jtr, m = _system(cur, pts, idx, kernel)
        dx = _solve6(jtj, -jtr) if m > 0 else np.zeros(6)
        step = se3_exp(dx)
        r, tr = step[:3, :3], step[:3, 3]
        for i in range(cur.shape[0]):
            x, y, z = cur[i, 0], cur[i, 1], cur[i, 2]
            for k in range(3):
                cur[i, k] = r[k, 0] * x + r[k, 1] * y + r[k, 2] * z + tr[k]
        t_icp = step @ t_icp
        it += 1
        if np.sqrt(np.sum(dx * dx)) < convergence:
            break
    return t_icp, it


def unit_rotation(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation through its normalised unit quaternion, as Sophus stores one (kiss-icp converts every
    pose it is given so, and refuses a matrix that is not orthogonal to ~1e-10)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    q = np.empty(4)  # x, y, z, w
    if tr > 0:
        t = np.sqrt(tr + 1.0)
        q[3] = 0.5 * t
        t = 0.5 / t
        q[0], q[1], q[2] = (m[2, 1] - m[1, 2]) * t, (m[0, 2] - m[2, 0]) * t, (m[1, 0] - m[0, 1]) * t
    else:
        i = 0
        if m[1, 1] > m[0, 0]:
            i = 1
        if m[2, 2] > m[i, i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        t = np.sqrt(m[i, i] - m[j, j] - m[k, k] + 1.0)
        q[i] = 0.5 * t
        t = 0.5 / t
        q[3], q[j], q[k] = (m[k, j] - m[j, k]) * t, (m[j, i] + m[i, j]) * t, (m[k, i] + m[i, k]) * t
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _unit_pose(t: np.ndarray) -> np.ndarray:
    out = np.array(t, dtype=np.float64)
    out[:3, :3] = unit_rotation(out[:3, :3])
    return out


class MapGrid:
    """A kiss-icp local map's points sorted into a dense voxel grid (the voxels kiss-icp files them under).

    A grid of more than `empty_if_larger` voxels (default MAX_GRID_VOXELS) is not built (`built` is then False).
    """

    def __init__(self, points: np.ndarray, voxel: float, empty_if_larger: int | None = None) -> None:
        limit = MAX_GRID_VOXELS if empty_if_larger is None else int(empty_if_larger)
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        self.voxel = float(voxel)
        self.lo, self.dims = np.zeros(3, dtype=np.int64), np.ones(3, dtype=np.int64)
        self.points, self.starts = pts[:0], np.zeros(2, dtype=np.int64)
        self.built = True
        if len(pts) == 0:
            return
        lo, dims = _bounds(pts, self.voxel)
        if float(np.prod(dims.astype(np.float64))) > limit:
            self.built = False
            return
        self.lo, self.dims = lo, dims
        self.points, self.starts = _bucket(pts, self.voxel, lo, dims)

    def closest(self, src: np.ndarray, max_distance: float) -> np.ndarray:
        """(N,) index into self.points of each point's closest map point in its 27 voxels (-1: none within reach)."""
        return _associate(
            np.ascontiguousarray(src, dtype=np.float64),
            self.points,
            self.starts,
            self.lo,
            self.dims,
            self.voxel,
            float(max_distance) ** 2,
            _SHIFTS,
        )


class GridRegistration:
    """kiss-icp's `Registration` (align_points_to_map) with the search of `MapGrid`.

    `voxel_size` must be the map's (kiss-icp's `mapping.voxel_size`); `threads` caps numba's threads
    (0: all); `fallback` (kiss-icp's own Registration) runs a map whose grid would exceed MAX_GRID_VOXELS.
    """

    def __init__(
        self,
        voxel_size: float,
        max_num_iterations: int,
        convergence_criterion: float,
        threads: int = 0,
        fallback: Any = None,
    ):
        self.voxel_size = float(voxel_size)
        self.max_num_iterations = int(max_num_iterations)
        self.convergence_criterion = float(convergence_criterion)
        self.threads = int(threads)
        self.fallback = fallback
        self.iterations = 0  # of the last call

    def align_points_to_map(
        self,
        points: np.ndarray,
        voxel_map: Any,
        initial_guess: np.ndarray,
        max_correspondance_distance: float,
        kernel: float,
    ) -> np.ndarray:
        """The pose of the sweep whose ICP points are `points` (sensor frame), as kiss-icp's registration."""
        import numba

        guess = _unit_pose(initial_guess)  # as kiss-icp's conversion to Sophus
        if voxel_map.empty():
            return guess
        grid = MapGrid(voxel_map.point_cloud(), self.voxel_size)
        if not grid.built and self.fallback is not None:
            return self.fallback.align_points_to_map(points, voxel_map, guess, max_correspondance_distance, kernel)
        src = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3) @ guess[:3, :3].T + guess[:3, 3])
        most, before = numba.config.NUMBA_NUM_THREADS, numba.get_num_threads()
        numba.set_num_threads(min(self.threads, most) if self.threads > 0 else most)
        try:
            t_icp, self.iterations = _icp(
                src,
                grid.points,
                grid.starts,
                grid.lo,
                grid.dims,
                grid.voxel,
                float(max_correspondance_distance),
                float(kernel),
                self.max_num_iterations,
                self.convergence_criterion,
                _SHIFTS,
            )
        finally:
            numba.set_num_threads(before)  # the process's other parallel code (the simulator) keeps its threads
        return _unit_pose(t_icp @ guess)  # rounding over thousands of sweeps must not un-orthogonalise it
