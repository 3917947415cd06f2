"""kiss-icp's poses (each at its sweep's last point) moved to each sweep's first point, its timestamp."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from orchnet.errors import DataError
from orchnet.slam.stream import sweep_start_pose, sweep_start_poses

PERIOD = 0.1


def _hat(xi: np.ndarray) -> np.ndarray:
    """4x4 matrix of the body twist (wx, wy, wz, vx, vy, vz)."""
    w, v = xi[:3], xi[3:]
    m = np.zeros((4, 4))
    m[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    m[:3, 3] = v
    return m


#: a turning, climbing robot: 1.2 m/s forward, 0.3 m/s sideways, 0.05 m/s up, 0.4 rad/s yaw, a little roll rate
TWIST = np.array([0.02, -0.01, 0.4, 1.2, 0.3, 0.05])
START = np.array([[0.0, -1.0, 0.0, 5.0], [1.0, 0.0, 0.0, -2.0], [0.0, 0.0, 1.0, 0.7], [0.0, 0.0, 0.0, 1.0]])


def _truth(t: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses at times t under the constant body twist: START exp(t TWIST^)."""
    return np.stack([START @ expm(ti * _hat(TWIST)) for ti in t])


def test_back_to_back_sweeps_take_the_previous_end_and_sweep_0_runs_back_one_period():
    stamps = np.arange(6) * PERIOD
    end = _truth(stamps + PERIOD)  # kiss-icp: the pose at each sweep's last point
    got = sweep_start_poses(end, stamps, PERIOD)
    for i in range(1, 6):
        np.testing.assert_array_equal(got[i], end[i - 1])  # the same bits: no arithmetic on the way
    np.testing.assert_allclose(got, _truth(stamps), atol=1e-9)  # sweep 0 too: constant velocity run back
    # without stamps: back to back
    np.testing.assert_array_equal(sweep_start_poses(end), got)


def test_a_gap_in_the_stamps_takes_the_constant_velocity_pose_between_the_neighbouring_ends():
    stamps = np.array([0.0, 0.1, 0.2, 0.4, 0.5, 0.8]) * 1.0  # sweeps at 0.3, 0.6, 0.7 dropped
    end = _truth(stamps + PERIOD)
    got = sweep_start_poses(end, stamps, PERIOD)
    np.testing.assert_allclose(got, _truth(stamps), atol=1e-9)
    assert not np.allclose(got[3], end[2], atol=1e-3)  # not simply the previous sweep's end
    # the one-sweep form gives the same pose from the ends up to that sweep
    np.testing.assert_array_equal(sweep_start_pose(end[:4], stamps, PERIOD, 3), got[3])


def test_the_lead_is_the_motion_of_one_period():
    """At 1.2 m/s the pose at a sweep's last point is 0.12 m ahead of its first: what the shift removes."""
    stamps = np.arange(4) * PERIOD
    end = _truth(stamps + PERIOD)
    got = sweep_start_poses(end, stamps, PERIOD)
    lead = np.linalg.norm(end[:, :3, 3] - _truth(stamps)[:, :3, 3], axis=1)
    np.testing.assert_allclose(lead, 0.1 * np.linalg.norm(TWIST[3:]), rtol=0.05)
    assert np.abs(got[:, :3, 3] - _truth(stamps)[:, :3, 3]).max() < 1e-9


def test_one_pose_and_bad_input():
    one = START[None]
    np.testing.assert_array_equal(sweep_start_poses(one, np.zeros(1), PERIOD), one)
    assert sweep_start_poses(np.zeros((0, 4, 4))).shape == (0, 4, 4)
    with pytest.raises(DataError, match=r"expected \(N, 4, 4\) poses"):
        sweep_start_poses(np.zeros((3, 3, 4)))
    with pytest.raises(DataError, match="2 timestamps for 3 poses"):
        sweep_start_poses(np.tile(np.eye(4), (3, 1, 1)), np.zeros(2))


def test_run_kiss_reports_each_sweep_at_its_first_point(tiny_orchard, monkeypatch):
    """On the simulator's sweeps (per-point times) run_kiss gives kiss-icp's own poses moved to each sweep's first
    point; without per-point times (deskew off) nothing moves. (The gain in accuracy is measured on whole quick
    runs, docs/localize.md: the tiny orchard's kiss-icp error is larger than the lead.)"""
    pytest.importorskip("kiss_icp")
    from orchnet.data import load_sequence
    from orchnet.localize.odometry import run_kiss

    monkeypatch.delenv("ORCHNET_KISS_CACHE", raising=False)
    seq = load_sequence(tiny_orchard["autumn"], frames="all")
    n = 12
    kw = {"voxel_size": 1.0, "stop": n}
    own = run_kiss(seq, deskew=True, sweep_start=False, **kw)
    start = run_kiss(seq, deskew=True, **kw)
    period = 1.0 / float(seq.meta.get("scan_rate_hz", 10.0))
    np.testing.assert_array_equal(start, sweep_start_poses(own, seq.timestamps[:n], period))
    assert np.linalg.norm(start[1:, :3, 3] - own[1:, :3, 3], axis=1).min() > 0.01  # the robot moved: poses differ
    np.testing.assert_array_equal(
        run_kiss(seq, deskew=False, **kw), run_kiss(seq, deskew=False, sweep_start=False, **kw)
    )
