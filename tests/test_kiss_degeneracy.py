"""benchmarks/kiss_degeneracy.py's cost: the mean squared closest-point distance, capped, against a k-d tree."""

from __future__ import annotations

import numpy as np
import pytest


def test_mean_squared_distance_matches_a_kd_tree(rng, load_script):
    pytest.importorskip("numba")
    from scipy.spatial import cKDTree

    from orchnet.slam.grid_icp import MapGrid

    bench = load_script("benchmarks/kiss_degeneracy.py")
    world = rng.uniform(-10, 10, (4000, 3))
    grid = MapGrid(world, 1.0)
    pts = rng.uniform(-11, 11, (500, 3))
    yaw = 0.3
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = [0.4, -0.2, 0.1]
    cap = 0.8  # within one voxel: the 27-voxel search is exact
    moved = pts @ pose[:3, :3].T + pose[:3, 3]
    d, _ = cKDTree(grid.points).query(moved, distance_upper_bound=cap)
    want = np.where(np.isfinite(d), d**2, cap**2).mean()
    got = bench.mean_d2(grid, pts, pose, cap)
    assert got == pytest.approx(want, rel=1e-12)
    assert 0 < got < cap**2  # some points matched, some not: both branches counted
    assert np.isfinite(d).any() and not np.isfinite(d).all()
