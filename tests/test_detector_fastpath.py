"""The detector's overlapped path (scan prepared in a worker, proposals registered with the candidates,
Scan Context columns kept per scan) makes the same decisions as the one-by-one path it replaced."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("small_gicp")


@pytest.fixture(scope="module")
def scans(tiny_orchard):
    from orchnet.data import load_sequence

    return load_sequence(tiny_orchard["autumn"])


def _decisions(det, out) -> tuple[list, list]:
    """Every candidate and proposal of the last add(), bit for bit, and the returned loops."""
    rows = [
        (
            c.match,
            c.source,
            c.fitness,
            None if c.relative_pose is None else c.relative_pose.tobytes(),
            c.accepted,
            c.reason,
            c.alternative_fitness,
            c.distance,
        )
        for c in det.last_candidates + det.last_proposals
    ]
    return rows, [(c.query, c.match, c.confirmed_at) for c in out]


def test_overlapped_detector_makes_the_one_by_one_decisions(scans, tiny_checkpoint, monkeypatch):
    """With poses (odometry and sequence proposals) and the aliasing tests on, a detector with one worker on
    the overlapped path equals an in-process detector on the previous path, candidate for candidate."""
    import orchnet.loops.aliasing as aliasing
    from orchnet.loops import LoopDetector
    from orchnet.loops.verify import Verifier

    slow_v = Verifier(threshold=0.6)
    slow_v._fast = False  # the previous path: prepare after describing, proposals one by one, no cached columns
    slow = LoopDetector.from_checkpoint(tiny_checkpoint, window=8, verify=True, top_k=3, verifier=slow_v)
    fast = LoopDetector.from_checkpoint(
        tiny_checkpoint, window=8, verify=True, top_k=3, verifier=Verifier(threshold=0.6, workers=1)
    )
    in_process = []
    real = aliasing.register_from

    def counted(*a, **k):
        in_process.append(1)
        return real(*a, **k)

    poses = np.asarray(scans.poses)
    n = min(len(scans), 30)
    proposals = loops = 0
    try:
        for i in range(n):
            pts = scans.scan(i)
            want = _decisions(slow, slow.add(pts, pose=poses[i]))
            monkeypatch.setattr(aliasing, "register_from", counted)
            got = _decisions(fast, fast.add(pts, pose=poses[i]))
            monkeypatch.setattr(aliasing, "register_from", real)
            assert got == want, f"frame {i}"
            proposals += len(fast.last_proposals)
            loops += len(got[1])
        pool = fast.verifier.pool
        assert pool is not None and pool.alive and pool.worker_tasks > 0  # the worker did take part
    finally:
        fast.verifier.close()
    assert loops > 0 and proposals > 0
    # the proposals were registered in the candidates' batch, not one by one afterwards
    assert len(in_process) < proposals


def test_cached_columns_give_scan_contexts_shift(rng):
    """seeds() with the columns kept per scan equals ScanContext.distance's shift, empty columns included."""
    from orchnet.loops.verify import PreparedScan, Verifier

    v = Verifier(yaw_seeds=2)
    old = Verifier(yaw_seeds=2)
    old._fast = False
    for _ in range(20):
        grids = rng.uniform(0, 3, size=(2, v.sc.rings, v.sc.sectors)).astype(np.float32)
        grids[0][:, rng.random(v.sc.sectors) < 0.3] = 0.0  # empty sectors
        grids[1] = np.roll(grids[1], int(rng.integers(0, v.sc.sectors)), axis=1)
        q, m = (PreparedScan(cloud=np.zeros((10, 3), np.float32), grid=g) for g in grids)
        _, shift = v.sc.distance(q.grid, m.grid)
        assert v.seeds(q, m) == old.seeds(q, m)
        assert v.seeds(q, m)[0] == pytest.approx(float(np.mod(2 * np.pi * shift / 60 + np.pi, 2 * np.pi) - np.pi))


def test_worker_prepares_the_same_scan_and_reports_bad_scans(scans):
    """prepare_async in a worker: the same arrays as prepare here; a scan with nothing in range is the same
    DataError; a cancelled scan keeps the pipe in step for the next registrations."""
    from orchnet.errors import DataError
    from orchnet.loops.verify import Verifier

    local = Verifier()
    with Verifier(workers=1) as pooled:
        for i in (3, 17):
            got, want = pooled.prepare_async(scans.scan(i)).result(), local.prepare(scans.scan(i))
            np.testing.assert_array_equal(got.cloud, want.cloud)
            np.testing.assert_array_equal(got.grid, want.grid)
            assert got.cloud.dtype == want.cloud.dtype and got.grid.dtype == want.grid.dtype
        far = np.full((50, 3), 100.0)
        with pytest.raises(DataError) as here:
            local.prepare(far)
        with pytest.raises(DataError) as there:
            pooled.prepare_async(far).result()
        assert str(there.value) == str(here.value)
        pooled.prepare_async(scans.scan(5)).cancel()  # its reply is read and dropped
        q = pooled.prepare_async(scans.scan(20)).result()
        ms = [pooled.prepare(scans.scan(j)) for j in (2, 8, 30)]
        got = pooled.register_many(q, ms)
        want = local.register_many(local.prepare(scans.scan(20)), [local.prepare(scans.scan(j)) for j in (2, 8, 30)])
        assert [g.fitness for g in got] == [w.fitness for w in want]
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g.relative_pose, w.relative_pose)
        assert pooled.pool is not None and pooled.pool.alive and pooled.pool.cpu_seconds() > 0
    assert Verifier().prepare_async(scans.scan(3)).result().cloud.shape == local.prepare(scans.scan(3)).cloud.shape


def test_ground_removal_matches_a_per_cell_loop(rng):
    """remove_ground keeps the points more than `height` above their cell's lowest point (a plain loop over the
    cells as the reference), negative coordinates and one-point cells included."""
    from orchnet.loops.verify import remove_ground

    pts = np.c_[rng.uniform(-31, 29, size=(3000, 2)), rng.normal(0, 0.6, 3000)]
    pts[:5, :2] = [[-40.0, 3.0], [35.0, -35.0], [0.0, 0.0], [1.999, 2.0], [-2.0, -0.001]]
    lowest: dict[tuple[int, int], float] = {}
    for x, y, z in pts:
        cell = (int(np.floor(x / 2.0)), int(np.floor(y / 2.0)))
        lowest[cell] = min(lowest.get(cell, np.inf), z)
    keep = [z > lowest[(int(np.floor(x / 2.0)), int(np.floor(y / 2.0)))] + 0.3 for x, y, z in pts]
    np.testing.assert_array_equal(remove_ground(pts, 2.0, 0.3), pts[np.array(keep)])


def test_a_dead_worker_leaves_the_scan_to_this_process(scans):
    """The worker killed before (or while) it prepares a scan: a warning, the same scan made here, and the pool
    closed (in-process from then on)."""
    from orchnet.loops.verify import Verifier

    local = Verifier()
    with Verifier(workers=1) as pooled:
        pooled.prepare_async(scans.scan(1)).result()  # the worker is up
        proc = pooled.pool._workers[0].proc
        proc.kill()
        proc.join(5)
        with pytest.warns(UserWarning, match="registration worker"):
            got = pooled.prepare_async(scans.scan(9)).result()
        np.testing.assert_array_equal(got.cloud, local.prepare(scans.scan(9)).cloud)
        assert pooled.pool is None
        np.testing.assert_array_equal(pooled.prepare_async(scans.scan(9)).result().grid, got.grid)
