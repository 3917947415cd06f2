"""AMCL localisation: map, motion and sensor models against hand computations; filter behaviour on a
small synthetic orchard (trunks on jittered rows) with simulated odometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orchnet.data.sequence import ScanSequence
from orchnet.errors import DataError
from orchnet.localize.amcl import (
    Amcl,
    kld_bound,
    low_variance_indices,
    sample_motion_odometry,
    scan_log_likelihood,
    scan_log_likelihood_numpy,
    weighted_mode_estimate,
)
from orchnet.localize.gridmap import FREE, OCCUPIED, UNKNOWN, GridMap, build_map, load_map, save_map
from orchnet.localize.metrics import ate, converged_from, write_kitti, write_tum
from orchnet.localize.odometry import compose_se2, poses_to_se2, relative_se2, simulated_odometry
from orchnet.localize.proposals import DescriptorProposer, LoopProposer, distance_scores
from orchnet.localize.run import compare, run_filter, scan_points_2d
from orchnet.settings.localize import LocalizeConfig

# ---------------------------------------------------------------- synthetic orchard


def _trees(seed: int = 0) -> np.ndarray:
    """(T, 2) trunk positions: 4 rows 4 m apart, ~1.5 m spacing with jitter and gaps (so places differ)."""
    rng = np.random.default_rng(seed)
    out = []
    for r in range(4):
        xs = np.arange(0.0, 30.0, 1.5) + rng.normal(0, 0.25, 20)
        keep = rng.random(20) > 0.2
        out.append(np.column_stack([xs[keep], np.full(keep.sum(), r * 4.0) + rng.normal(0, 0.1, keep.sum())]))
    return np.concatenate(out)


def _path(step: float = 0.3) -> np.ndarray:
    """(N, 3) serpentine through the 3 lanes between the rows."""
    pts = []
    for k, y in enumerate((2.0, 6.0, 10.0)):
        xs = np.arange(-1.0, 31.0, step)
        if k % 2:
            xs = xs[::-1]
        pts.append(np.column_stack([xs, np.full(len(xs), y)]))
        if k < 2:  # half-circle U-turn of radius 2 m to the next lane
            a = np.arange(-np.pi / 2, np.pi / 2, step / 2.0)[1:]
            sign = 1.0 if k % 2 == 0 else -1.0
            pts.append(np.column_stack([xs[-1] + sign * 2.0 * np.cos(a), y + 2.0 + 2.0 * np.sin(a)]))
    xy = np.concatenate(pts)
    d = np.diff(xy, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    yaw = np.append(yaw, yaw[-1])
    return np.column_stack([xy, yaw])


def _scan(pose: np.ndarray, trees: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(M, 4) sensor-frame points: visible sides of 0.15 m trunks at several heights, plus ground."""
    rel = trees - pose[:2]
    near = trees[np.hypot(rel[:, 0], rel[:, 1]) < 15.0]
    facing = np.arctan2(pose[1] - near[:, 1], pose[0] - near[:, 0])
    a = (facing[:, None] + np.linspace(-1.0, 1.0, 7)[None, :]).ravel()  # 7 points on the visible side
    cx, cy = np.repeat(near[:, 0], 7), np.repeat(near[:, 1], 7)
    z = np.linspace(-0.5, 1.5, 5)  # 5 heights
    world = np.column_stack(
        [np.tile(cx + 0.15 * np.cos(a), 5), np.tile(cy + 0.15 * np.sin(a), 5), np.repeat(z, len(a))]
    )
    world[:, :2] += rng.normal(0, 0.02, (len(world), 2))
    ground = np.column_stack(
        [pose[0] + rng.uniform(-15, 15, 600), pose[1] + rng.uniform(-15, 15, 600), np.full(600, -1.2)]
    )
    world = np.concatenate([world, ground])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = world[:, 0] - pose[0], world[:, 1] - pose[1]
    local = np.column_stack([c * dx + s * dy, -s * dx + c * dy, world[:, 2], np.ones(len(world))])
    return local.astype(np.float32)


def _sequence(path: np.ndarray, trees: np.ndarray, seed: int) -> ScanSequence:
    rng = np.random.default_rng(seed)
    scans = [_scan(p, trees, rng) for p in path]
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    recs = []
    for s in scans:
        r = np.zeros(len(s), dtype=dtype)
        for k, name in enumerate(dtype.names):
            r[name] = s[:, k]
        recs.append(r)
    poses = np.tile(np.eye(4), (len(path), 1, 1))
    c, s = np.cos(path[:, 2]), np.sin(path[:, 2])
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, 0, 3], poses[:, 1, 3] = path[:, 0], path[:, 1]
    return ScanSequence(
        root=Path("synthetic"),
        poses=poses,
        rows=np.zeros(len(path), dtype=np.int64),
        timestamps=np.arange(len(path)) * 0.1,
        reader=lambda i: recs[i],
        scan_names=[f"{i}" for i in range(len(path))],
        format="memory",
        meta={},
    )


@pytest.fixture(scope="module")
def world():
    trees = _trees()
    path = _path()
    seq = _sequence(path, trees, seed=1)
    cfg = LocalizeConfig(
        map_min_hits=1,
        laser_max_range=15.0,
        map_margin=2.0,
        laser_point_stride=5,
        max_particles=500,
        min_particles=100,
        odometry="sim",
    )
    grid = build_map(seq, cfg)
    return {"trees": trees, "path": path, "seq": seq, "cfg": cfg, "grid": grid}


class OracleProposer:
    """Test-only proposer: the reference pose of the query frame plus a decoy, as a descriptor would."""

    def __init__(self, reference: np.ndarray) -> None:
        self.reference = reference

    def propose(self, query):
        true = self.reference[int(query)]
        decoy = true + np.array([0.0, 4.0, 0.0])
        return np.stack([true, decoy]), np.array([0.8, 0.2])


# ---------------------------------------------------------------- map


def test_map_marks_trunks_occupied_and_lanes_free(world):
    grid, trees = world["grid"], world["trees"]
    # trunk centres lie 0.15 m (the radius) plus at most a cell diagonal from an occupied cell
    d_trunk = grid.lookup(grid.distance_field(), trees, np.float32(np.inf))
    assert np.all(d_trunk < 0.15 + 0.15)
    lane = np.column_stack([np.linspace(2, 28, 50), np.full(50, 6.0)])
    assert not grid.lookup(grid.occupied, lane, True).any()
    assert grid.lookup(grid.free, lane, False).all()
    # distance field: a lane centre is ~2 m from the rows (minus trunk radius and row jitter)
    d = grid.lookup(grid.distance_field(), lane, np.float32(np.inf))
    assert np.all((d > 1.3) & (d < 2.3))


def test_distance_and_likelihood_field_by_hand():
    cells = np.zeros((5, 7), dtype=np.int8)
    cells[2, 3] = OCCUPIED
    grid = GridMap(cells=cells, resolution=0.5, origin=(-1.0, 2.0))
    d = grid.distance_field()
    assert d[2, 3] == 0.0 and d[2, 5] == pytest.approx(1.0) and d[0, 1] == pytest.approx(0.5 * np.sqrt(8))
    llf = grid.log_likelihood_field(0.9, 0.1, 0.4, 0.8, 10.0)
    expect = np.log(0.9 * np.exp(-(min(d[0, 1], 0.8) ** 2) / (2 * 0.4**2)) + 0.1 / 10.0)
    assert llf[0, 1] == pytest.approx(expect, rel=1e-6)
    assert llf[2, 4] == pytest.approx(np.log(0.9 * np.exp(-(0.5**2) / 0.32) + 0.01), rel=1e-6)
    # world (x, y) -> cell: x = -1 + 3.2 * 0.5 + ... ; cell (2, 3) covers x in [0.5, 1.0), y in [3.0, 3.5)
    i, j = grid.world_to_cell(np.array([[0.75, 3.25], [-1.01, 2.0]]))
    assert list(i) == [2, 0] and list(j) == [3, -1]


def test_map_save_load_round_trip(tmp_path, world):
    grid = world["grid"]
    path = save_map(grid, tmp_path / "orchard.yaml")
    text = path.read_text()
    for key in (
        "image: orchard.png",
        "resolution:",
        "origin:",
        "negate: 0",
        "occupied_thresh: 0.65",
        "free_thresh: 0.196",
    ):
        assert key in text
    back = load_map(path)
    assert back.resolution == grid.resolution and back.origin == pytest.approx(grid.origin)
    np.testing.assert_array_equal(back.cells, grid.cells)
    assert {FREE, OCCUPIED, UNKNOWN} >= set(np.unique(back.cells).tolist())
    # the PNG is top row = highest y: the first image row is the last grid row
    from PIL import Image

    pix = np.asarray(Image.open(tmp_path / "orchard.png"))
    assert (pix[0] == 0).tolist() == (grid.cells[-1] == OCCUPIED).tolist()


def test_map_load_errors(tmp_path):
    (tmp_path / "bad.yaml").write_text("image: none.png\nresolution: 0.1\norigin: [0, 0, 0]\n")
    with pytest.raises(DataError, match="none.png: map image not found"):
        load_map(tmp_path / "bad.yaml")
    (tmp_path / "nokey.yaml").write_text("image: a.png\n")
    with pytest.raises(DataError, match="missing key 'resolution'"):
        load_map(tmp_path / "nokey.yaml")


# ---------------------------------------------------------------- motion model


def test_motion_model_noise_free_is_exact_composition(rng):
    particles = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, np.pi / 2], [-3.0, 1.0, -2.5]])
    prev, now = np.array([5.0, 5.0, 0.3]), np.array([6.0, 5.5, 0.9])
    moved = sample_motion_odometry(particles, prev, now, (0, 0, 0, 0), rng)
    inc = relative_se2(prev, now)
    np.testing.assert_allclose(moved, compose_se2(particles, np.broadcast_to(inc, particles.shape)), atol=1e-12)
    # by hand for the particle at the origin: rot1 = atan2(0.5, 1) - 0.3, trans = sqrt(1.25)
    rot1 = np.arctan2(0.5, 1.0) - 0.3
    assert moved[0, 0] == pytest.approx(np.sqrt(1.25) * np.cos(rot1))
    assert moved[0, 1] == pytest.approx(np.sqrt(1.25) * np.sin(rot1))
    assert moved[0, 2] == pytest.approx(0.6)


def test_motion_model_variances_match_alphas(rng):
    n = 200_000
    particles = np.zeros((n, 3))
    # pure translation of 2 m: trans variance a3 * 4, rot1 = rot2 = 0 with variance a2 * 4
    out = sample_motion_odometry(particles, np.zeros(3), np.array([2.0, 0.0, 0.0]), (0.0, 0.01, 0.05, 0.0), rng)
    trans = np.hypot(out[:, 0], out[:, 1])
    assert trans.std() == pytest.approx(np.sqrt(0.05 * 4), rel=0.02)
    assert trans.mean() == pytest.approx(2.0, abs=0.01)
    # final heading = -(n_rot1 + n_rot2): variance 2 * a2 * 4
    assert out[:, 2].std() == pytest.approx(np.sqrt(2 * 0.01 * 4), rel=0.02)
    # pure turn of 0.5 rad: rot1 = 0, rot2 = 0.5 with std sqrt(a1) * 0.5; translation noise sqrt(a4) * 0.5
    out = sample_motion_odometry(particles, np.zeros(3), np.array([0.0, 0.0, 0.5]), (0.1, 0.0, 0.0, 0.2), rng)
    assert out[:, 2].mean() == pytest.approx(0.5, abs=0.005)
    assert out[:, 2].std() == pytest.approx(np.sqrt(0.1) * 0.5, rel=0.02)
    assert np.hypot(out[:, 0], out[:, 1]).mean() == pytest.approx(np.sqrt(0.2) * 0.5 * np.sqrt(2 / np.pi), rel=0.02)


# ---------------------------------------------------------------- sensor model


def test_scan_log_likelihood_by_hand():
    cells = np.zeros((20, 20), dtype=np.int8)
    cells[10, 15] = OCCUPIED  # centre (1.55, 1.05) m at 0.1 m cells
    grid = GridMap(cells=cells, resolution=0.1, origin=(0.0, 0.0))
    llf = grid.log_likelihood_field(0.95, 0.05, 0.2, 2.0, 30.0)
    out = grid.outside_log_likelihood(0.95, 0.05, 0.2, 2.0, 30.0)
    points = np.array([[0.5, 0.0], [0.0, 0.5], [5.0, 0.0]])  # sensor frame
    particles = np.array([[1.05, 1.05, 0.0], [1.05, 1.05, np.pi / 2]])
    ll = scan_log_likelihood(particles, points, llf, grid, out)
    np.testing.assert_allclose(scan_log_likelihood_numpy(particles, points, llf, grid, out), ll, rtol=1e-6)

    def logp(x, y):
        i, j = int(np.floor(y / 0.1)), int(np.floor(x / 0.1))
        if not (0 <= i < 20 and 0 <= j < 20):
            return np.log(0.95 * np.exp(-4.0 / 0.08) + 0.05 / 30)
        d = min(0.1 * np.hypot(i - 10, j - 15), 2.0)
        return np.log(0.95 * np.exp(-d * d / 0.08) + 0.05 / 30)

    hand0 = logp(1.55, 1.05) + logp(1.05, 1.55) + logp(6.05, 1.05)
    # rotated by 90 degrees: (0.5, 0) -> (0, 0.5), (0, 0.5) -> (-0.5, 0), (5, 0) -> (0, 5)
    hand1 = logp(1.05, 1.55) + logp(0.55, 1.05) + logp(1.05, 6.05)
    assert ll[0] == pytest.approx(hand0, rel=1e-5)
    assert ll[1] == pytest.approx(hand1, rel=1e-5)
    assert ll[0] > ll[1]  # the first pose puts a point right on the obstacle
    scaled = scan_log_likelihood(particles, points, llf, grid, out, beams=30)
    np.testing.assert_allclose(scaled, ll * 10.0, rtol=1e-6)


def test_compiled_and_numpy_sensor_models_agree(world, rng):
    grid = world["grid"]
    amcl = Amcl(grid, world["cfg"], rng)
    particles = amcl.uniform_particles(300)
    points = rng.uniform(-20, 20, (150, 2))  # some land off the grid
    a = scan_log_likelihood(particles, points, amcl.llf, grid, amcl.outside, beams=30)
    b = scan_log_likelihood_numpy(particles, points, amcl.llf, grid, amcl.outside, beams=30)
    np.testing.assert_allclose(a, b, rtol=1e-5)


def test_sensor_model_prefers_true_pose(world):
    seq, grid, cfg, path = world["seq"], world["grid"], world["cfg"], world["path"]
    pts = scan_points_2d(seq.subset(np.array([40])), cfg, np.random.default_rng(0))[0]
    amcl = Amcl(grid, cfg, np.random.default_rng(0))
    true = path[40]
    offsets = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0], [0, 0, 0.2], [0, 4.0, 0]])
    ll = scan_log_likelihood(true + offsets, pts, amcl.llf, grid, amcl.outside)
    assert np.argmax(ll) == 0


# ---------------------------------------------------------------- resampling, KLD, estimate


def test_low_variance_resampling_counts(rng):
    w = np.array([0.5, 0.25, 0.125, 0.125])
    idx = low_variance_indices(w, 8, rng)
    np.testing.assert_array_equal(np.bincount(idx, minlength=4), [4, 2, 1, 1])  # exact for systematic draws


def test_kld_bound_matches_formula():
    k, err, z = 10, 0.01, 0.99
    b = 2.0 / (9.0 * (k - 1))
    expect = np.ceil((k - 1) / (2 * err) * (1 - b + np.sqrt(b) * z) ** 3)
    assert kld_bound(np.array([k]), err, z)[0] == expect
    assert kld_bound(np.array([1]), err, z)[0] == 0


def test_mode_estimate_picks_heaviest_cluster():
    parts = np.array([[0.0, 0.0, 0.1], [0.2, 0.1, 0.1], [10.0, 10.0, 3.0], [10.1, 10.0, 3.1]])
    w = np.array([0.3, 0.3, 0.2, 0.2])
    est = weighted_mode_estimate(parts, w)
    np.testing.assert_allclose(est, [0.1, 0.05, 0.1], atol=1e-9)


# ---------------------------------------------------------------- proposals


def test_descriptor_proposer_top_n_and_scores(rng):
    db = rng.normal(size=(50, 8)).astype(np.float32)
    poses = rng.normal(size=(50, 3))
    q = db[[7, 30]] + 0.01
    for use_faiss in (True, False):
        prop = DescriptorProposer(db, poses, q, top_n=3, temperature=0.5, use_faiss=use_faiss)
        assert isinstance(prop, LoopProposer)
        p, s = prop.propose(0)
        d = np.linalg.norm(db - q[0], axis=1)
        order = np.argsort(d)[:3]
        np.testing.assert_allclose(p, poses[order])
        np.testing.assert_allclose(s, distance_scores(d[order], 0.5), rtol=1e-4)
        assert s[0] == s.max() and s.sum() == pytest.approx(1.0)
    excl = DescriptorProposer(db, poses, db, top_n=3, exclude_window=2)
    p, _ = excl.propose(10)
    assert not any(np.allclose(p_, poses[j]) for p_ in p for j in range(8, 13))
    with pytest.raises(DataError, match="database poses"):
        DescriptorProposer(db, poses[:3])


# ---------------------------------------------------------------- filter behaviour


def _odometry(world, seed=3):
    cfg = world["cfg"]
    return simulated_odometry(world["path"], cfg, np.random.default_rng(seed))


def test_simulated_odometry_drifts_but_keeps_increments(world):
    cfg = world["cfg"].model_copy(
        update={"sim_odom_trans_noise": 0.0, "sim_odom_rot_noise": 0.0, "sim_odom_yaw_drift": 0.0}
    )
    exact = simulated_odometry(world["path"], cfg, np.random.default_rng(0))
    np.testing.assert_allclose(exact[:, :2], world["path"][:, :2], atol=1e-9)
    np.testing.assert_allclose(np.cos(exact[:, 2] - world["path"][:, 2]), 1.0, atol=1e-12)
    noisy = _odometry(world)
    err = np.hypot(*(noisy[:, :2] - world["path"][:, :2]).T)
    assert err[-1] > 0.5  # the default drift is visible over ~100 m


def test_amcl_tracks_from_known_start(world):
    seq, grid = world["seq"], world["grid"]
    cfg = world["cfg"].model_copy(update={"init": "known"})
    pts = scan_points_2d(seq, cfg, np.random.default_rng(0))
    odom = _odometry(world)
    run = run_filter("amcl", grid, pts, odom, world["path"], cfg)
    err = np.hypot(*(run.estimates[:, :2] - world["path"][:, :2]).T)
    odo_err = np.hypot(*(odom[:, :2] - world["path"][:, :2]).T)
    assert err.max() < 1.0 and np.sqrt((err**2).mean()) < 0.3
    assert err[-1] < odo_err[-1] / 2  # better than dead reckoning


def test_loop_proposals_recover_from_kidnapping_where_plain_amcl_does_not(world):
    seq, grid, path = world["seq"], world["grid"], world["path"]
    cfg = world["cfg"].model_copy(update={"init": "known", "kidnap_at": 120, "kidnap_m": 8.0})
    pts = scan_points_2d(seq, cfg, np.random.default_rng(0))
    runs = compare(grid, pts, _odometry(world), path, seq.timestamps, cfg, OracleProposer(path), "oracle")
    plain, loop = runs["amcl"].metrics, runs["amcl_oracle"].metrics
    assert plain["converged_frame"] == 0 and loop["converged_frame"] == 0
    assert plain["recovered_frame"] is None and plain["localized_share"] < 0.4  # 120 of 361 frames before it
    assert loop["recovered_frame"] is not None and loop["recovery_time_s"] < 5.0
    assert loop["ate_rmse_m"] < plain["ate_rmse_m"] and loop["localized_share"] > 0.9


def test_loop_proposals_converge_from_global_start_where_plain_amcl_does_not(world):
    seq, grid, path = world["seq"], world["grid"], world["path"]
    cfg = world["cfg"].model_copy(update={"init": "global", "max_particles": 200, "min_particles": 100})
    pts = scan_points_2d(seq, cfg, np.random.default_rng(0))
    runs = compare(grid, pts, _odometry(world), path, seq.timestamps, cfg, OracleProposer(path), "oracle")
    plain, loop = runs["amcl"].metrics, runs["amcl_oracle"].metrics
    # 200 particles over ~1400 m2 of map: none starts close, the set locks onto a look-alike place
    assert plain["localized_share"] < 0.3
    assert loop["converged_frame"] is not None and loop["converged_frame"] < 20
    assert loop["localized_share"] > 0.9 and loop["final_error_m"] < 1.0
    assert runs["amcl_oracle"].n_injected.sum() > 0 and runs["amcl"].n_injected.sum() == 0


# ---------------------------------------------------------------- metrics and files


def test_metrics_by_hand():
    err = np.array([3.0, 0.0, 4.0])
    rmse, mx = ate(err)
    assert rmse == pytest.approx(np.sqrt(25 / 3)) and mx == 4.0
    e = np.array([5, 5, 1, 1, 5, 1, 1, 1, 1])
    assert converged_from(e, 2.0, 3) == 5
    assert converged_from(e, 2.0, 2) == 2
    assert converged_from(e, 2.0, 3, start=6) == 6
    assert converged_from(e, 0.5, 1) is None


def test_trajectory_files_round_trip(tmp_path):
    poses = np.array([[1.0, 2.0, 0.5], [3.0, -1.0, -2.0]])
    write_kitti(tmp_path / "t.kitti", poses)
    m = np.loadtxt(tmp_path / "t.kitti").reshape(-1, 3, 4)
    full = np.tile(np.eye(4), (2, 1, 1))
    full[:, :3] = m
    np.testing.assert_allclose(poses_to_se2(full), poses, atol=1e-9)
    write_tum(tmp_path / "t.tum", np.array([0.0, 0.1]), poses)
    t = np.loadtxt(tmp_path / "t.tum")
    np.testing.assert_allclose(t[:, 1:3], poses[:, :2])
    np.testing.assert_allclose(2 * np.arctan2(t[:, 6], t[:, 7]), poses[:, 2], atol=1e-8)


def test_deskewed_world_recovers_points_fired_along_the_motion():
    """Points fired from the pose at their own time in the sweep land back on the world points they hit."""
    from scipy.spatial.transform import Rotation

    from orchnet.localize.gridmap import deskewed_world

    rng = np.random.default_rng(3)
    world = rng.uniform(-20, 20, size=(500, 3))
    frac = rng.uniform(0, 1, size=500)
    start = np.eye(4)
    start[:3, :3] = Rotation.from_euler("zyx", [0.4, 0.02, -0.01]).as_matrix()
    start[:3, 3] = [1.0, -2.0, 0.7]
    # constant velocity and turn rate over a 3-sweep gap to the next frame (quick keeps every 3rd sweep)
    span, vel, turn = 3.0, np.array([0.45, 0.1, 0.0]), np.array([0.0, 0.0, 0.3])
    nxt = np.eye(4)
    nxt[:3, :3] = start[:3, :3] @ Rotation.from_rotvec(turn).as_matrix()
    nxt[:3, 3] = start[:3, 3] + vel
    sensor = np.empty_like(world)
    for k, s in enumerate(frac / span):  # the sensor frame at each point's firing time
        rot = start[:3, :3] @ Rotation.from_rotvec(s * turn).as_matrix()
        sensor[k] = rot.T @ (world[k] - (start[:3, 3] + s * vel))
    np.testing.assert_allclose(deskewed_world(sensor, frac, start, nxt, span), world, atol=1e-9)
    rigid = deskewed_world(sensor, np.zeros(0), start, None, span)  # no times: placed rigidly at the start
    assert np.abs(rigid - world).max() > 0.1
