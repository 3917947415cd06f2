"""The loop-edge polish (orchnet.slam.refine): point-to-plane ICP from the verified pose, kept only as a polish."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("small_gicp")


def _yaw(t: float) -> np.ndarray:
    m = np.eye(4)
    m[:2, :2] = [[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]
    return m


def _scene(rng: np.random.Generator) -> np.ndarray:
    """Ground, two hedges of trunks with canopies, and a shed wall: an orchard-like cloud, world frame."""
    g = rng.uniform(-25, 25, (20000, 2))
    parts = [np.column_stack([g, 0.05 * np.sin(0.3 * g[:, 0]) + rng.normal(0, 0.01, len(g))])]
    for x in np.arange(-24, 25, 2.5):
        for y in (-3.0, 3.0, 9.0):
            a = rng.uniform(0, 2 * np.pi, 150)
            z = rng.uniform(0, 1.2, 150)
            parts.append(np.column_stack([x + 0.12 * np.cos(a), y + 0.12 * np.sin(a), z]))
            c = rng.normal(0, 0.6, (250, 3)) + [x, y, 2.2]
            parts.append(c)
    w = rng.uniform([-10, 0], [10, 3], (3000, 2))
    parts.append(np.column_stack([w[:, 0], np.full(len(w), 15.0), w[:, 1]]))
    return np.concatenate(parts)


def _seen_from(world: np.ndarray, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    local = (np.linalg.inv(pose) @ np.column_stack([world, np.ones(len(world))]).T).T[:, :3]
    return local + rng.normal(0, 0.01, local.shape)


def test_refine_recovers_the_true_offset_from_a_verified_pose_a_few_decimetres_off():
    from orchnet.slam.refine import refine_loop

    rng = np.random.default_rng(1)
    world = _scene(rng)
    match_pose = _yaw(0.1)
    query_pose = _yaw(0.13)
    query_pose[:3, 3] = [1.2, 0.4, 0.0]
    truth = np.linalg.inv(match_pose) @ query_pose
    verified = truth @ _yaw(np.radians(0.6))
    verified[:3, 3] += [0.15, -0.10, 0.03]
    pose, refined = refine_loop(_seen_from(world, match_pose, rng), _seen_from(world, query_pose, rng), verified)
    assert refined
    before = np.linalg.norm((np.linalg.inv(truth) @ verified)[:3, 3])
    after = np.linalg.norm((np.linalg.inv(truth) @ pose)[:3, 3])
    assert before > 0.15 and after < 0.03


def test_refine_keeps_the_verified_pose_when_the_icp_leaves_its_neighbourhood_or_lacks_points():
    from orchnet.slam.refine import refine_loop

    rng = np.random.default_rng(2)
    world = _scene(rng)
    query_pose = np.eye(4)
    query_pose[:3, 3] = [0.5, 0.0, 0.0]
    match = _seen_from(world, np.eye(4), rng)
    query = _seen_from(world, query_pose, rng)
    verified = np.eye(4)
    verified[:3, 3] = [0.5 + 0.9, 0.0, 0.0]  # 0.9 m off: pulling it in is more than a polish
    pose, refined = refine_loop(match, query, verified, max_shift_m=0.5)
    assert not refined and np.array_equal(pose, verified)
    # a looser bound lets the same ICP through, and it lands on the truth
    pose, refined = refine_loop(match, query, verified, max_shift_m=2.0)
    assert refined and np.linalg.norm(pose[:3, 3] - [0.5, 0, 0]) < 0.05
    far = query + [100.0, 0, 0]  # nothing within max_range
    pose, refined = refine_loop(match, far, verified)
    assert not refined and np.array_equal(pose, verified)
