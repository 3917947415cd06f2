"""kiss-icp with the ground's ICP points thinned (kiss_ground_voxel_m): the ground test and what it leaves."""

from __future__ import annotations

import numpy as np
import pytest


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(points, is_ground) of a sensor-frame sweep: ground at -1.8 m (1 % tilt), trunks, a canopy over bare cells."""
    g = rng.uniform(-20, 20, (6000, 2))
    ground = np.column_stack([g, -1.8 + 0.01 * g[:, 0] + rng.normal(0, 0.02, len(g))])
    trunks = []
    for x in np.arange(-18, 19, 3.0):
        for y in (-2.5, 2.5):
            z = rng.uniform(-1.8, 1.0, 60)
            trunks.append(np.column_stack([np.full(60, x) + rng.normal(0, 0.05, 60), np.full(60, y), z]))
    trunks = np.concatenate(trunks)
    # a canopy over cells (x in [30, 34)) where no beam reaches the ground
    c = rng.uniform([30, -4], [34, 4], (400, 2))
    canopy = np.column_stack([c, rng.uniform(0.5, 2.5, len(c))])
    pts = np.concatenate([ground, trunks, canopy])
    truth = np.concatenate([np.ones(len(ground), bool), np.zeros(len(trunks) + len(canopy), bool)])
    # trunk points at their foot lie on the ground as the test defines it (within the band of their cell's lowest)
    return pts, truth


def _mask_by_loops(points: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """ground_mask written out point by point, from the definition in its docstring."""
    from orchnet.slam.stream import GROUND_BAND_M, GROUND_CELL_M, GROUND_LOW_M

    low = np.quantile(ref[:, 2], 0.02) + GROUND_LOW_M
    lowest: dict[tuple[int, int], float] = {}
    for x, y, z in ref:
        key = (int(np.floor(x / GROUND_CELL_M)), int(np.floor(y / GROUND_CELL_M)))
        lowest[key] = min(lowest.get(key, np.inf), z)
    out = np.zeros(len(points), bool)
    for i, (x, y, z) in enumerate(points):
        m = lowest.get((int(np.floor(x / GROUND_CELL_M)), int(np.floor(y / GROUND_CELL_M))), np.inf)
        out[i] = m <= low and z - m < GROUND_BAND_M
    return out


def test_ground_mask_matches_its_definition_and_finds_the_ground():
    from orchnet.slam.stream import ground_mask

    rng = np.random.default_rng(4)
    pts, truth = _scene(rng)
    query = pts[rng.choice(len(pts), 1500, replace=False)]
    got = ground_mask(query, pts)
    np.testing.assert_array_equal(got, _mask_by_loops(query, pts))
    full = ground_mask(pts, pts)
    assert full[truth].mean() > 0.97  # the ground, tilted, is found
    canopy = pts[:, 0] >= 30
    assert not full[canopy].any()  # a canopy over bare cells is no ground
    trunk_top = ~truth & ~canopy & (pts[:, 2] > -1.0)
    assert not full[trunk_top].any()  # trunks above the band stay
    # a point in a cell the reference never saw is not ground; empty inputs give empty masks
    assert not ground_mask(np.array([[100.0, 100.0, -1.8]]), pts)[0]
    assert ground_mask(np.zeros((0, 3)), pts).shape == (0,)
    assert not ground_mask(pts[:3], np.zeros((0, 3))).any()


def test_thinning_keeps_every_other_icp_point_and_thins_only_the_ground():
    pytest.importorskip("kiss_icp")
    from kiss_icp.kiss_icp import KissICP

    from orchnet.slam.stream import ground_mask, kiss_config, make_kiss

    rng = np.random.default_rng(5)
    pts, _ = _scene(rng)
    plain = KissICP(kiss_config({"ground_voxel": 0.0}, use_time=False, threads=1))
    src0, fine0 = plain.voxelize(pts)
    thin = make_kiss({"ground_voxel": 6.0}, use_time=False, threads=1)
    src, fine = thin.voxelize(pts)
    np.testing.assert_array_equal(fine, fine0)  # the map points are kiss-icp's own
    g = ground_mask(src0, fine0)
    assert 0.3 < g.mean() < 0.95
    key = {tuple(p) for p in src.tolist()}
    assert all(tuple(p) in key for p in src0[~g].tolist())  # every ICP point off the ground is kept
    n_ground = len(src) - int((~g).sum())
    # the ground's ICP points at 6 m voxels: about a 16th as many (1.5 m -> 6 m), and still spread over the disc
    assert 0 < n_ground < 0.15 * g.sum()
    kept = src[int((~g).sum()) :]  # the ground's share comes after the rest
    assert np.ptp(kept[:, 0]) > 25 and np.ptp(kept[:, 1]) > 25
    # off (0) is kiss-icp's voxelize itself
    off = make_kiss({"ground_voxel": 0.0}, use_time=False, threads=1)
    assert "voxelize" not in vars(off)


def test_run_kiss_off_stays_kiss_icp_whatever_the_default(monkeypatch, tiny_orchard):
    """run_kiss(ground_voxel=0) is plain kiss-icp even when SlamConfig's default thins the ground."""
    pytest.importorskip("kiss_icp")
    monkeypatch.delenv("ORCHNET_KISS_CACHE", raising=False)
    from kiss_icp.kiss_icp import KissICP

    from orchnet.data import load_sequence
    from orchnet.localize.odometry import run_kiss
    from orchnet.slam import stream

    monkeypatch.setattr(stream, "kiss_settings", lambda cfg=None: {**_defaults(), "ground_voxel": 6.0})
    seq = load_sequence(tiny_orchard["autumn"], frames="all")
    got = run_kiss(seq, voxel_size=1.0, deskew=False, ground_voxel=0.0, grid_icp=False, stop=6)
    ref = KissICP(kiss_config_plain())
    want = []
    frames = stream.SweepFrames(seq, False)
    for i in range(6):
        ref.register_frame(*frames(i))
        want.append(ref.last_pose.copy())
    np.testing.assert_array_equal(got, np.stack(want))
    thinned = run_kiss(seq, voxel_size=1.0, deskew=False, ground_voxel=6.0, grid_icp=False, stop=6)
    assert not np.array_equal(thinned, got)  # the setting reaches kiss-icp


def _defaults() -> dict:
    from orchnet.settings.slam import SlamConfig

    c = SlamConfig()
    from orchnet.slam.stream import KISS_FIELDS

    return {k: getattr(c, f) for k, f in KISS_FIELDS.items()}


def kiss_config_plain():
    from orchnet.slam.stream import kiss_config

    return kiss_config({**_defaults(), "voxel_size": 1.0, "deskew": False, "ground_voxel": 0.0}, False, 1)
