"""Verifier speed-ups keep its results: ground removal, early rejection after the coarse stage, register_many,
the looser GICP convergence steps."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("small_gicp")


@pytest.fixture(scope="module")
def scans(tiny_orchard):
    from orchnet.data import load_sequence

    return load_sequence(tiny_orchard["autumn"])


def test_remove_ground_matches_a_per_column_loop(rng):
    from orchnet.loops.verify import remove_ground

    pts = np.c_[rng.uniform(-20, 20, (3000, 2)), rng.uniform(-1, 3, 3000)]
    cols: dict[tuple[int, int], float] = {}
    for x, y, z in pts:
        key = (int(np.floor(x / 2.0)), int(np.floor(y / 2.0)))
        cols[key] = min(cols.get(key, np.inf), z)
    keep = [z > cols[(int(np.floor(x / 2.0)), int(np.floor(y / 2.0)))] + 0.3 for x, y, z in pts]
    np.testing.assert_array_equal(remove_ground(pts), pts[np.array(keep)])


def test_early_rejection_keeps_the_accepted_set_and_fitness(scans):
    from orchnet.loops.verify import Verifier

    assert Verifier().reject_below == 0.5 and Verifier().params()["reject_below"] == 0.5
    # the tiny preset's sparse scans reach ~0.7 between neighbours: a lower threshold gives both outcomes
    fast, full = Verifier(threshold=0.6, reject_below=0.45), Verifier(threshold=0.6, reject_below=0.0)
    p = scans.positions
    q = 40
    gap = np.linalg.norm(p - p[q], axis=1)
    # neighbours (accepted), mid distances (near the threshold) and the farthest frames (hopeless)
    order = np.argsort(gap)
    picks = [int(j) for j in np.r_[order[1:6], order[len(order) // 3 :: len(order) // 6][:3], order[-1:]]]
    prep = {j: fast.prepare(scans.scan(j)) for j in [q, *picks]}
    a = fast.register_many(prep[q], [prep[j] for j in picks])
    b = [full.register(prep[q], prep[j]) for j in picks]
    assert [v.accepted for v in a] == [v.accepted for v in b]
    assert any(v.accepted for v in b) and not all(v.accepted for v in b)
    skipped = 0
    for va, vb in zip(a, b):
        if va.fitness >= fast.reject_below:  # not rejected early: exactly the full path's computation
            assert va.fitness == vb.fitness
            np.testing.assert_array_equal(va.relative_pose, vb.relative_pose)
        else:
            skipped += 1
            assert not vb.accepted and vb.fitness < fast.threshold
    assert skipped >= 1  # the far frames end after the coarse stage


def test_an_expected_place_skips_the_fine_stage_only_off_it(scans):
    """register(..., expect=(xyz, radius)): a coarse stage that ends farther than radius from xyz gives the coarse
    result (what a verifier without a fine stage returns), one that ends within it the full registration, bit for
    bit; register_many passes each candidate its own expect, also through a worker process."""
    from orchnet.loops.verify import Verifier

    v, coarse_only = Verifier(threshold=0.6), Verifier(threshold=0.6, fine_iterations=0)
    p = scans.positions
    q = 40
    order = np.argsort(np.linalg.norm(p - p[q], axis=1))
    picks = [int(j) for j in order[1:5]]
    prep = {j: v.prepare(scans.scan(j)) for j in [q, *picks]}
    full = [v.register(prep[q], prep[j]) for j in picks]
    coarse = [coarse_only.register(prep[q], prep[j]) for j in picks]
    # the fine stage moves every one of these registrations (else the test could not tell the paths apart)
    assert all(not np.array_equal(a.relative_pose, b.relative_pose) for a, b in zip(full, coarse))
    far = (np.array([100.0, 0.0, 0.0]), 1.0)  # 100 m away: every coarse stage ends off it
    for j, f, c in zip(picks, full, coarse):
        skipped = v.register(prep[q], prep[j], expect=far)
        assert skipped.fitness == c.fitness and skipped.accepted == c.accepted
        np.testing.assert_array_equal(skipped.relative_pose, c.relative_pose)
        kept = v.register(prep[q], prep[j], expect=(f.relative_pose[:3, 3], 0.5))  # the fine result's place
        assert kept.fitness == f.fitness
        np.testing.assert_array_equal(kept.relative_pose, f.relative_pose)
    expects = [far, None, far, (full[3].relative_pose[:3, 3], 0.5)]
    want = [coarse[0], full[1], coarse[2], full[3]]
    with Verifier(threshold=0.6, workers=1) as pooled:
        for verifier in (v, pooled):
            got = verifier.register_many(prep[q], [prep[j] for j in picks], expects)
            assert [g.fitness for g in got] == [w.fitness for w in want]
            for g, w in zip(got, want):
                np.testing.assert_array_equal(g.relative_pose, w.relative_pose)
    with pytest.raises(ValueError, match="2 expects for 4 matches"):
        v.register_many(prep[q], [prep[j] for j in picks], expects[:2])


def test_reject_below_is_checked():
    from orchnet.errors import ConfigError
    from orchnet.loops.verify import Verifier

    with pytest.raises(ConfigError, match="reject_below"):
        Verifier(reject_below=1.5)
    assert Verifier(**Verifier(reject_below=0.3).params()).reject_below == 0.3


def _pairs(scans, q: int, n_near: int = 6, n_far: int = 4) -> list[int]:
    """Frames near query q (likely accepted) and spread over the rest of the run (near the threshold or hopeless)."""
    gap = np.linalg.norm(scans.positions - scans.positions[q], axis=1)
    order = np.argsort(gap)
    return [int(j) for j in np.r_[order[1 : 1 + n_near], order[len(order) // 4 :: len(order) // (n_far + 1)][:n_far]]]


def test_looser_convergence_keeps_the_accepted_set_and_fitness(scans):
    from orchnet.loops.verify import Verifier

    new = Verifier(threshold=0.6)
    assert (new.convergence_deg, new.convergence_m) == (0.5, 0.01)
    # small_gicp's own defaults: the path before this change
    old = Verifier(threshold=0.6, convergence_deg=0.1, convergence_m=0.001)
    # A fitness is a share of the query's points. Stopping once a step is below 1 cm and 0.5 degrees moves
    # the pose by centimetres, which moves a few points across the inlier radius: on the quick run at most
    # 0.014 over 2,697 pairs; the tiny preset's scans hold ~800 voxels, so one point is 0.0013 and the
    # tolerance is 0.04 (30 points). Decisions must agree for every pair outside that band round the threshold.
    tol = 0.04
    fits = []
    for q in (40, 75):
        picks = _pairs(scans, q)
        prep = {j: new.prepare(scans.scan(j)) for j in [q, *picks]}
        a, b = (
            new.register_many(prep[q], [prep[j] for j in picks]),
            old.register_many(prep[q], [prep[j] for j in picks]),
        )
        for va, vb in zip(a, b):
            far = abs(vb.fitness - old.threshold) > tol
            fits.append((va.fitness, vb.fitness, vb.accepted and far, not vb.accepted and far))
            if far:
                assert va.accepted == vb.accepted, (va.fitness, vb.fitness)
            if vb.accepted and va.accepted:  # the registered pose moves by less than the verification voxel
                assert np.linalg.norm(va.relative_pose[:3, 3] - vb.relative_pose[:3, 3]) < new.voxel / 2
    fits = np.array(fits)
    assert fits[:, 2].sum() >= 4 and fits[:, 3].sum() >= 4  # decided both ways, outside the band
    np.testing.assert_allclose(fits[:, 0], fits[:, 1], atol=tol)


def test_convergence_is_checked():
    from orchnet.errors import ConfigError
    from orchnet.loops.verify import Verifier

    with pytest.raises(ConfigError, match="convergence_deg"):
        Verifier(convergence_m=0.0)
    v = Verifier(**Verifier(convergence_deg=0.2, convergence_m=0.005).params())
    assert (v.convergence_deg, v.convergence_m) == (0.2, 0.005)
