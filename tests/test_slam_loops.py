"""SLAM loop accounting: a loop is wrong when it is no true revisit or its relative pose is off the truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

pytest.importorskip("gtsam")


def _pose(x, y, yaw, z=0.0, roll=0.0):
    from scipy.spatial.transform import Rotation

    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("xyz", [roll, 0.0, yaw]).as_matrix()
    t[:3, 3] = x, y, z
    return t


def test_relative_pose_error_and_wrong_loops_on_constructed_pairs():
    from orchnet.slam.metrics import loop_is_wrong, relative_pose_error

    a = _pose(3.0, -2.0, 0.4, z=0.2)
    b = _pose(4.5, -1.0, 2.9, z=0.1)  # 1.8 m away, turned by 143 degrees
    true_rel = np.linalg.inv(a) @ b
    cases = {
        # perturbation of the query pose in its own frame: (translation error m, rotation error deg)
        "exact": (np.eye(4), 0.0, 0.0),
        "1.5 m sideways": (_pose(0.0, 1.5, 0.0), 1.5, 0.0),
        "0.6 m and 3 deg": (_pose(0.6, 0.0, np.radians(3.0)), 0.6, 3.0),
        "8 deg of yaw": (_pose(0.0, 0.0, np.radians(8.0)), 0.0, 8.0),
        "6 deg of roll": (_pose(0.0, 0.0, 0.0, roll=np.radians(6.0)), 0.0, 6.0),
    }
    for name, (pert, dt, dr) in cases.items():
        est = true_rel @ pert
        t, r = relative_pose_error(est, a, b)
        assert t == pytest.approx(dt, abs=1e-9), name
        assert r == pytest.approx(dr, abs=1e-6), name
        assert loop_is_wrong(est, a, b, r_th=10.0) == (dt > 1.0 or dr > 5.0), name
    # the same pose, but the two frames are 20 m apart: no revisit, wrong however good the registration
    far = _pose(21.5, -1.0, 2.9)
    assert loop_is_wrong(np.linalg.inv(a) @ far, a, far, r_th=10.0)
    assert not loop_is_wrong(np.linalg.inv(a) @ far, a, far, r_th=30.0)
    # the thresholds are parameters
    est = true_rel @ _pose(0.0, 1.5, 0.0)
    assert not loop_is_wrong(est, a, b, r_th=10.0, max_translation_m=2.0)


@dataclass
class _Candidate:
    query: int
    match: int
    distance: float
    fitness: float
    relative_pose: np.ndarray


class _TruthDetector:
    """A loop source that proposes true revisits (relative pose from the truth, optionally perturbed)."""

    def __init__(self, ref: np.ndarray, pairs: dict[int, tuple[int, np.ndarray]], late: int = 0):
        self.ref, self.pairs, self.n, self.late = ref, pairs, 0, late

    def add(self, points, pose=None, timestamp=None):
        """The loop of query k - late (a late confirmation, as the detector's sequence test gives one)."""
        k, self.n = self.n - self.late, self.n + 1
        if k not in self.pairs:
            return []
        m, pert = self.pairs[k]
        rel = np.linalg.inv(self.ref[m]) @ self.ref[k] @ pert
        return [_Candidate(k, m, 0.1, 0.9, rel)]


def test_run_slam_counts_a_loop_with_a_wrong_pose_as_wrong(tiny_orchard):
    """Truth loops plus one 1.5 m off (inside the 2 m gate): accepted, within r_th, but wrong."""
    from orchnet.data import load_sequence
    from orchnet.localize.odometry import reference_poses
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.run import run_slam

    ds = tiny_orchard["autumn"]
    ref = reference_poses(load_sequence(ds))
    n, window = len(ref), 30
    pos = ref[:, :3, 3]
    pairs = {}
    for k in range(window + 1, n, 6):
        d = np.linalg.norm(pos[: k - window] - pos[k], axis=1)
        m = int(np.argmin(d))
        if d[m] < 3.0:
            pairs[k] = (m, np.eye(4))
    assert len(pairs) >= 4  # tiny drives its rows more than once
    bad_k = sorted(pairs)[len(pairs) // 2]
    pairs[bad_k] = (pairs[bad_k][0], _pose(0.0, 1.5, 0.0))
    cfg = SlamConfig(odometry="sim", gate_m=2.5)
    res = run_slam(ds, cfg=cfg, detector=_TruthDetector(ref, pairs), window=window)
    m = res.metrics
    bad = [e for e in res.loops if e.query == bad_k]
    assert len(bad) == 1 and bad[0].accepted
    assert m["loops_accepted"] == len(res.accepted) >= 4
    assert m["loops_wrong"] == 1 and m["loops_beyond_radius"] == 0
    assert m["loops_pose_error_over_1m"] == 1
    assert m["loops_pose_error_max_m"] == pytest.approx(1.5, abs=1e-3)
    # the true loops pull the drifting simulated odometry back (the robust kernel down-weights the bad one)
    assert m["ate_slam_m"] < 0.7 * m["ate_odometry_m"]


def test_incremental_graph_matches_the_prefilled_one_and_screens_far_pairs():
    """add_node(pose) one by one builds the graph add_node() builds from odom; may_accept refuses only
    pairs that no registration within max_translation could bring inside the gate."""
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.posegraph import LoopEdge, PoseGraph

    n = 120
    odom = np.stack([_pose(0.3 * k, 0.01 * k**1.2, 0.002 * k) for k in range(n)])
    cfg = SlamConfig(odometry="sim")
    a, b = PoseGraph(cfg, odom), PoseGraph(cfg)
    for k in range(n):
        a.add_node()
        b.add_node(odom[k])
        if k == 100:
            rel = np.linalg.inv(odom[10]) @ odom[100] @ _pose(0.5, 0.0, 0.0)
            # 0.5 m off, inside the gate (2 m + 2 % of 27 m): both accept it
            assert a.offer_loop(LoopEdge(100, 10, rel, 0.9, 0.1)) and b.offer_loop(LoopEdge(100, 10, rel, 0.9, 0.1))
    np.testing.assert_allclose(a.optimise(), b.optimise(), atol=1e-9)
    # a pair 30 m apart: a registration of <= 10 m leaves >= 20 m of disagreement, beyond the gate
    g = PoseGraph(cfg, odom)
    for _ in range(n):
        g.add_node()
    gate_t = g.gate(0, 100)[0]
    assert not g.may_accept(0, 100, max_translation=10.0)
    assert g.may_accept(95, 100, max_translation=10.0)
    d = float(np.linalg.norm((np.linalg.inv(g.pose(0)) @ g.pose(100))[:3, 3]))
    assert d > gate_t + 10.0 + 1.0
    # its claim: the best 10 m registration towards the prediction still fails the gate
    rel = np.eye(4)
    pred = np.linalg.inv(g.pose(0)) @ g.pose(100)
    rel[:3, 3] = pred[:3, 3] / np.linalg.norm(pred[:3, 3]) * 10.0
    assert g.offer_loop(LoopEdge(100, 0, rel, 0.9, 0.1)) is False


def test_prefetch_keeps_order_and_raises_at_the_bad_item():
    from orchnet.errors import DataError
    from orchnet.slam.stream import prefetch

    assert list(prefetch(lambda i: i * i, range(20), depth=3)) == [i * i for i in range(20)]

    def read(i):
        if i == 5:
            raise DataError("scan 5 is broken")
        return i

    got = []
    with pytest.raises(DataError, match="scan 5"):
        for x in prefetch(read, range(10)):
            got.append(x)
    assert got == [0, 1, 2, 3, 4]
    # leaving early stops the reader
    for x in prefetch(lambda i: i, range(10**6), depth=2):
        if x == 3:
            break


def test_streamed_kiss_matches_kiss_in_process(tiny_orchard, tmp_path):
    """The worker process gives the poses run_kiss gives in this process (same settings, one thread)."""
    pytest.importorskip("kiss_icp")
    from orchnet.data import load_sequence
    from orchnet.errors import DataError
    from orchnet.localize.odometry import run_kiss
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.run import kiss_settings
    from orchnet.slam.stream import OdometryStream

    ds = tiny_orchard["autumn"]
    cfg = SlamConfig()
    n = 6
    s = OdometryStream(ds, n, kiss_settings(cfg), threads=1)
    p2 = s.pose(2).copy()
    got = s.finish()
    want = run_kiss(
        load_sequence(ds, frames="all"),
        max_range=cfg.kiss_max_range,
        min_range=cfg.kiss_min_range,
        voxel_size=cfg.kiss_voxel_size,
        max_iterations=cfg.kiss_max_iterations,
        deskew=cfg.kiss_deskew,
        stop=n,
    )
    scale = max(1.0, float(np.abs(want[:, :3, 3]).max()))
    np.testing.assert_allclose(got, want, atol=1e-6 * scale)
    np.testing.assert_array_equal(p2, got[2])
    bad = OdometryStream(tmp_path, 3, kiss_settings(cfg), threads=1)
    with pytest.raises(DataError, match=str(tmp_path)):
        bad.finish()


def test_run_slam_refines_loop_edges_from_the_verified_pose_when_asked(tiny_orchard):
    """loop_refine_voxel_m: the edge is the polished pose, the verified one is kept beside it, and the polish
    brings loops offset by 0.15 m across the row and 0.5 degrees back towards the truth."""
    from orchnet.data import load_sequence
    from orchnet.localize.odometry import reference_poses
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.metrics import relative_pose_error
    from orchnet.slam.run import run_slam

    ds = tiny_orchard["autumn"]
    ref = reference_poses(load_sequence(ds))
    n, window = len(ref), 30
    pos = ref[:, :3, 3]
    off = _pose(0.0, 0.15, np.radians(0.5))
    pairs = {}
    for k in range(window + 1, n, 6):
        d = np.linalg.norm(pos[: k - window] - pos[k], axis=1)
        m = int(np.argmin(d))
        if d[m] < 3.0:
            pairs[k] = (m, off)
    cfg = SlamConfig(odometry="sim", loop_refine_voxel_m=0.2)
    res = run_slam(ds, cfg=cfg, detector=_TruthDetector(ref, pairs), window=window)
    assert len(res.loops) == len(pairs) >= 4
    before = [relative_pose_error(e.verified_pose, ref[e.match], ref[e.query])[0] for e in res.loops]
    after = [relative_pose_error(e.relative_pose, ref[e.match], ref[e.query])[0] for e in res.loops]
    assert before == pytest.approx([0.15] * len(before), abs=1e-6)
    refined = [e.refined for e in res.loops]
    assert res.metrics["loops_refined"] == sum(e.refined for e in res.loops if e.accepted) >= 1
    assert np.median(np.array(after)[refined]) < 0.1
    for e in res.loops:
        if not e.refined:
            assert np.array_equal(e.relative_pose, e.verified_pose)
    # loops confirmed two frames after their query are polished with the query's own scan, not the frame's
    import orchnet.slam.run as slam_run

    seen, polish = [], slam_run.refine_loop

    def spy(match_points, query_points, *a, **k):
        seen.append(query_points)
        return polish(match_points, query_points, *a, **k)

    slam_run.refine_loop = spy
    try:
        late = run_slam(ds, cfg=cfg, detector=_TruthDetector(ref, pairs, late=2), window=window)
    finally:
        slam_run.refine_loop = polish
    scans = load_sequence(ds)
    on_time = [e for e in res.loops if e.query < n - 2]  # the last two queries' loops never come
    assert [e.query for e in late.loops] == [e.query for e in on_time] and len(seen) == len(late.loops) >= 4
    for e, q in zip(late.loops, seen, strict=True):
        np.testing.assert_array_equal(q, scans.scan(e.query)[:, :3])
    assert [e.refined for e in late.loops] == [e.refined for e in on_time]
    # on by default; off (0): the edges are the verified poses
    assert SlamConfig().loop_refine_voxel_m == 0.2
    off = SlamConfig(odometry="sim", loop_refine_voxel_m=0.0)
    plain = run_slam(ds, cfg=off, detector=_TruthDetector(ref, pairs), window=window)
    assert plain.metrics["loops_refined"] == 0
    assert all(np.array_equal(e.relative_pose, e.verified_pose) for e in plain.loops)
