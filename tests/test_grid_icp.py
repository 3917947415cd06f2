"""orchnet.slam.grid_icp: kiss-icp's point-to-map ICP with a voxel-grid closest-point search."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("kiss_icp")


def _voxels(points: np.ndarray, voxel: float) -> np.ndarray:
    return np.floor(points / voxel).astype(np.int64)


def _closest_by_definition(map_pts: np.ndarray, queries: np.ndarray, voxel: float, max_d: float) -> np.ndarray:
    """Each query's closest map point among the 27 voxels around it (kiss-icp's rule), NaN row if none < max_d."""
    mv = _voxels(map_pts, voxel)
    out = np.full_like(queries, np.nan)
    for i, q in enumerate(queries):
        near = np.all(np.abs(mv - _voxels(q[None], voxel)) <= 1, axis=1)
        if not near.any():
            continue
        d = np.linalg.norm(map_pts[near] - q, axis=1)
        if d.min() < max_d:
            out[i] = map_pts[near][np.argmin(d)]
    return out


def test_closest_is_kiss_icps_nearest_of_the_27_voxels():
    from orchnet.slam.grid_icp import MapGrid

    rng = np.random.default_rng(3)
    voxel = 1.0
    # points on and near voxel faces, negative and positive coordinates, a dense clump in one voxel
    pts = np.concatenate(
        [
            rng.uniform(-6, 6, (3000, 3)),
            np.round(rng.uniform(-5, 5, (500, 3))) + rng.normal(0, 1e-3, (500, 3)),
            rng.normal([2.5, -1.5, 0.5], 0.05, (200, 3)),
        ]
    )
    queries = np.concatenate([rng.uniform(-8, 8, (600, 3)), pts[:100] + rng.normal(0, 0.2, (100, 3))])
    grid = MapGrid(pts, voxel)
    for max_d in (0.3, 1.0, 3.0):
        idx = grid.closest(queries, max_d)
        want = _closest_by_definition(pts, queries, voxel, max_d)
        found = ~np.isnan(want[:, 0])
        assert 0 < found.sum() < len(queries)  # some queries have no neighbour within reach
        np.testing.assert_array_equal(idx >= 0, found)
        np.testing.assert_array_equal(grid.points[idx[found]], want[found])
    # the grid holds every map point once, each in the voxel kiss-icp files it under
    assert sorted(map(tuple, grid.points)) == sorted(map(tuple, pts))


def test_se3_exp_is_the_matrix_exponential_of_the_twist():
    from scipy.linalg import expm

    from orchnet.slam.grid_icp import se3_exp

    rng = np.random.default_rng(0)
    for scale in (1.0, 0.05, 1e-6, 1e-12, 0.0):
        xi = rng.normal(0, 1, 6) * np.array([1, 1, 1, scale, scale, scale])
        v, w = xi[:3], xi[3:]
        twist = np.zeros((4, 4))
        twist[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        twist[:3, 3] = v
        np.testing.assert_allclose(se3_exp(xi), expm(twist), atol=1e-12)


def test_solve6_matches_numpy_and_leaves_an_unconstrained_direction_at_zero():
    from orchnet.slam.grid_icp import _solve6

    rng = np.random.default_rng(1)
    a = rng.normal(size=(20, 6))
    spd = a.T @ a
    b = rng.normal(size=6)
    np.testing.assert_allclose(_solve6(spd, b), np.linalg.solve(spd, b), rtol=1e-10, atol=1e-12)
    # only translations constrained (the rotation block vanishes): rotation 0, translation solved
    deg = np.zeros((6, 6))
    deg[:3, :3] = spd[:3, :3]
    x = _solve6(deg, b)
    np.testing.assert_array_equal(x[3:], 0.0)
    np.testing.assert_allclose(x[:3], np.linalg.solve(spd[:3, :3], b[:3]), rtol=1e-10)
    np.testing.assert_array_equal(_solve6(np.zeros((6, 6)), b), np.zeros(6))


def _scene(rng: np.random.Generator) -> np.ndarray:
    """Ground, two rows of trunks and a wall: a scene that fixes all six degrees of freedom."""
    ground = np.column_stack([rng.uniform(-20, 20, 6000), rng.uniform(-20, 20, 6000), rng.normal(0, 0.02, 6000)])
    trunks = []
    for x in np.arange(-18, 19, 3.0):
        for y in (-2.5, 2.5):
            a = rng.uniform(0, 2 * np.pi, 80)
            trunks.append(np.column_stack([x + 0.15 * np.cos(a), y + 0.15 * np.sin(a), rng.uniform(0, 2.5, 80)]))
    wall = np.column_stack([np.full(1500, 19.0), rng.uniform(-20, 20, 1500), rng.uniform(0, 3, 1500)])
    return np.concatenate([ground, *trunks, wall])


def _pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    p = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    p[:2, :2] = [[c, -s], [s, c]]
    p[:3, 3] = t
    return p


def test_registration_gives_kiss_icps_pose():
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.registration import Registration

    from orchnet.slam.grid_icp import GridRegistration

    rng = np.random.default_rng(2)
    scene = _scene(rng)
    local_map = VoxelHashMap(voxel_size=1.0, max_distance=30.0, max_points_per_voxel=20)
    local_map.update(scene, np.eye(4))
    truth = _pose(0.03, (0.4, -0.2, 0.05))
    sweep = (scene[::4] - truth[:3, 3]) @ truth[:3, :3]  # the scene seen from the true pose
    sweep = sweep + rng.normal(0, 0.01, sweep.shape)
    ours = GridRegistration(1.0, 50, 1e-4, threads=1)
    theirs = Registration(max_num_iterations=50, convergence_criterion=1e-4, max_num_threads=1)
    for guess in (np.eye(4), _pose(0.0, (0.3, 0.0, 0.0))):
        for max_d, kernel in ((3.0, 1.0), (1.0, 0.3)):
            got = ours.align_points_to_map(sweep, local_map, guess, max_d, kernel)
            want = theirs.align_points_to_map(sweep, local_map, guess, max_d, kernel)
            np.testing.assert_allclose(got, want, atol=1e-9)
            assert np.linalg.norm(got[:3, 3] - truth[:3, 3]) < 0.05  # and both find the pose
            assert 1 < ours.iterations <= 50
    # the thread cap holds for the call only
    import numba

    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    ours.align_points_to_map(sweep, local_map, np.eye(4), 3.0, 1.0)
    assert numba.get_num_threads() == numba.config.NUMBA_NUM_THREADS
    # an empty map returns the guess, as kiss-icp does
    empty = VoxelHashMap(voxel_size=1.0, max_distance=30.0, max_points_per_voxel=20)
    g = _pose(0.1, (1.0, 2.0, 0.0))
    np.testing.assert_allclose(ours.align_points_to_map(sweep, empty, g, 3.0, 1.0), g, atol=1e-15)


def test_poses_stay_rotations_kiss_icp_accepts():
    """A guess off orthogonal by rounding (as thousands of chained sweeps give) comes back a rotation."""
    from kiss_icp.mapping import VoxelHashMap

    from orchnet.slam.grid_icp import GridRegistration, unit_rotation

    rng = np.random.default_rng(4)
    for yaw in (0.3, 2.9, -3.1):  # the quaternion's largest part w, then x/y/z (yaw near pi)
        r = _pose(yaw, (0, 0, 0))[:3, :3] @ _pose(0.0, (0, 0, 0))[:3, :3]
        bent = r + rng.normal(0, 1e-9, (3, 3))
        u = unit_rotation(bent)
        np.testing.assert_allclose(u @ u.T, np.eye(3), atol=1e-15)
        np.testing.assert_allclose(u, r, atol=1e-8)
        assert np.linalg.det(u) > 0
    flip = np.diag([1.0, -1.0, -1.0])  # a half turn about x: trace -1
    np.testing.assert_allclose(unit_rotation(flip), flip, atol=1e-15)
    scene = _scene(rng)
    local_map = VoxelHashMap(voxel_size=1.0, max_distance=30.0, max_points_per_voxel=20)
    local_map.update(scene, np.eye(4))
    guess = _pose(0.02, (0.1, 0.0, 0.0))
    guess[:3, :3] += 5e-9  # far beyond what kiss-icp accepts as a rotation
    pose = GridRegistration(1.0, 50, 1e-4).align_points_to_map(scene[::5], local_map, guess, 3.0, 1.0)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-14)
    local_map.update(scene[::7], pose)  # kiss-icp's map takes it (it raises on a matrix that is not a rotation)


def test_kiss_icp_with_the_grid_follows_kiss_icp_on_simulated_sweeps(tiny_orchard):
    """Sweep after sweep, through make_kiss: the poses of kiss-icp's own search to 1e-9."""
    from orchnet.data import load_sequence
    from orchnet.slam.grid_icp import GridRegistration
    from orchnet.slam.stream import SweepFrames, make_kiss

    seq = load_sequence(tiny_orchard["summer"], frames="all")
    frames = SweepFrames(seq, True)
    grid = make_kiss({}, frames.use_time, threads=2)
    plain = make_kiss({"grid_icp": False}, frames.use_time, threads=1)
    assert isinstance(grid.registration, GridRegistration) and not isinstance(plain.registration, GridRegistration)
    for i in range(12):
        pts, times = frames(i)
        grid.register_frame(pts, times)
        plain.register_frame(pts, times)
        np.testing.assert_allclose(grid.last_pose, plain.last_pose, atol=1e-9)
    assert np.linalg.norm(grid.last_pose[:3, 3]) > 0.5  # the robot moved: the comparison is not trivial


def test_a_map_too_large_for_a_grid_goes_to_kiss_icps_search(monkeypatch):
    from kiss_icp.mapping import VoxelHashMap

    from orchnet.slam import grid_icp

    calls = []

    class Fallback:
        def align_points_to_map(self, points, voxel_map, initial_guess, max_correspondance_distance, kernel):
            calls.append(len(points))
            return np.full((4, 4), 7.0)

    local_map = VoxelHashMap(voxel_size=1.0, max_distance=1000.0, max_points_per_voxel=20)
    local_map.update(np.array([[0.0, 0.0, 0.0], [300.0, 300.0, 50.0]]), np.eye(4))
    reg = grid_icp.GridRegistration(1.0, 10, 1e-4, fallback=Fallback())
    pts = np.zeros((5, 3))
    assert not np.all(reg.align_points_to_map(pts, local_map, np.eye(4), 3.0, 1.0) == 7.0)
    monkeypatch.setattr(grid_icp, "MAX_GRID_VOXELS", 1000)
    np.testing.assert_array_equal(reg.align_points_to_map(pts, local_map, np.eye(4), 3.0, 1.0), 7.0)
    assert calls == [5]
