"""SLAM back end: trajectory metrics, the pose graph on synthetic drift, and `orchnet slam` on the tiny orchard."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import run_cli

pytest.importorskip("gtsam")


def _yaw_pose(x, y, yaw, z=0.0):
    t = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = x, y, z
    return t


def _loop_path(n_laps=2, n=160):
    """(N, 4, 4) poses driving a 20 x 8 m rectangle-ish oval n_laps times."""
    s = np.linspace(0, 2 * np.pi * n_laps, n * n_laps, endpoint=False)
    x, y = 10 * np.cos(s), 4 * np.sin(s)
    yaw = np.arctan2(4 * np.cos(s), -10 * np.sin(s))
    return np.stack([_yaw_pose(a, b, c, 0.1 * np.sin(3 * d)) for a, b, c, d in zip(x, y, yaw, s)])


def test_umeyama_recovers_a_rigid_motion(rng):
    from scipy.spatial.transform import Rotation

    from orchnet.slam.metrics import ate_rmse, path_length, umeyama_alignment

    ref = rng.normal(size=(50, 3)) * 10
    r = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    est = (ref - [1.0, 2.0, 3.0]) @ r  # est = R^T (ref - t)
    t = umeyama_alignment(est, ref)
    np.testing.assert_allclose(t[:3, :3], r, atol=1e-9)
    np.testing.assert_allclose(t[:3, 3], [1.0, 2.0, 3.0], atol=1e-9)
    assert ate_rmse(est, ref) < 1e-9 and ate_rmse(est, ref, align=False) > 1.0
    noisy = est + rng.normal(0, 0.1, est.shape)
    # the RMSE after alignment is at most the noise's own RMS (the alignment can only reduce it)
    assert ate_rmse(noisy, ref) <= np.sqrt(np.mean(np.sum((noisy - est) ** 2, axis=1))) + 1e-9
    assert path_length(np.array([[0, 0, 0], [3, 4, 0], [3, 4, 2]])) == pytest.approx(7.0)


def test_simulated_se3_odometry_drifts_like_the_planar_one():
    from orchnet.localize.odometry import poses_to_se2, simulated_odometry, simulated_odometry_se3
    from orchnet.settings.localize import LocalizeConfig

    ref = _loop_path(1)
    cfg = LocalizeConfig()
    quiet = cfg.model_copy(update={"sim_odom_trans_noise": 0.0, "sim_odom_rot_noise": 0.0, "sim_odom_yaw_drift": 0.0})
    np.testing.assert_allclose(simulated_odometry_se3(ref, quiet, np.random.default_rng(0)), ref, atol=1e-9)
    a = poses_to_se2(simulated_odometry_se3(ref, cfg, np.random.default_rng(3)))
    b = simulated_odometry(poses_to_se2(ref), cfg, np.random.default_rng(3))
    # same noise draws, same model: the planar tracks agree up to the small tilt of the 3-D increments
    assert np.abs(a[:, :2] - b[:, :2]).max() < 0.05


def test_pose_graph_closes_synthetic_loops_and_gates_a_wrong_one():
    from orchnet.localize.odometry import simulated_odometry_se3
    from orchnet.settings.localize import LocalizeConfig
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.metrics import ate_rmse
    from orchnet.slam.posegraph import LoopEdge, PoseGraph

    ref = _loop_path(2)
    n = len(ref)
    odom = simulated_odometry_se3(ref, LocalizeConfig(sim_odom_yaw_drift=0.006), np.random.default_rng(1))
    g = PoseGraph(SlamConfig(odometry="sim", gate_m=3.0, gate_per_m=0.05), odom)  # the sigmas of this odometry
    wrong = None
    for k in range(n):
        g.add_node()
        if k >= n // 2 and k % 8 == 0:  # the second lap revisits the first: true relative poses
            m = k - n // 2
            g.offer_loop(LoopEdge(k, m, np.linalg.inv(ref[m]) @ ref[k], fitness=0.9, distance=0.1))
        if k == n // 2 + 41:
            m = 20
            bad = np.linalg.inv(ref[m]) @ ref[k] @ _yaw_pose(0.0, 8.0, 0.0)  # 8 m off
            wrong = LoopEdge(k, m, bad, fitness=0.9, distance=0.1)
            g.offer_loop(wrong)
    est = g.optimise()
    assert ate_rmse(odom, ref) > 1.0
    assert ate_rmse(est, ref) < 0.2 * ate_rmse(odom, ref)
    assert not wrong.accepted and wrong.reason.startswith("gate")
    assert sum(e.accepted for e in g.loops) == len(g.loops) - 1


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """An untrained tiny PointNet + ORCHNet checkpoint: candidates are near-random, verification keeps the true ones."""
    import torch

    from orchnet.config import load_config
    from orchnet.models import build_model_from_config
    from orchnet.train.checkpoint import save_checkpoint

    cfg = load_config("tiny", overrides={"model.out_dim": 32})
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("slam_model") / "tiny.pt"
    save_checkpoint(path, build_model_from_config(cfg.model), cfg)
    return path


def test_cli_slam_sim_odometry_on_tiny(tiny_orchard, tiny_model, tmp_path):
    from scipy.spatial.transform import Rotation

    from orchnet.slam.io import read_tum
    from orchnet.slam.mapping import read_ply

    out = tmp_path / "slam"
    code, stdout, stderr = run_cli(
        [
            "slam",
            "--dataset",
            str(tiny_orchard["autumn"]),
            "--checkpoint",
            str(tiny_model),
            "--odometry",
            "sim",
            "--out",
            str(out),
            "--json",
            "--plot",
            "--max-frames",
            "200",
            "--top-k",
            "2",
            "--loop-refine",
            "0.2",
        ]
    )
    assert code == 0, stderr
    m = json.loads(stdout)
    assert 0 <= m["loops_refined"] <= m["loops_accepted"]
    for key in ("path_length_m", "ate_odometry_m", "ate_slam_m", "loops_accepted", "loops_wrong", "seconds"):
        assert key in m
    # an untrained model proposes near-random candidates: few or none verify (tests/test_slam_loops.py closes
    # true loops through run_slam); what is accepted is scored below from the written files
    assert m["frames"] == 200 and m["sweeps"] == 200 and m["sweeps_per_s"] > 0
    assert m["loops_accepted"] <= m["loops_offered"] and m["loops_wrong"] <= m["loops_accepted"]
    # the metrics follow from the written files: an independent (Kabsch) alignment of the TUM tracks
    ts, slam = read_tum(out / "slam_tum.txt")
    _, ref = read_tum(out / "reference_tum.txt")
    assert len(ts) == 200 and np.all(np.diff(ts) > 0)
    a, b = slam[:, :3, 3], ref[:, :3, 3]
    rot, _ = Rotation.align_vectors(b - b.mean(0), a - a.mean(0))
    aligned = rot.apply(a - a.mean(0)) + b.mean(0)
    assert np.sqrt(np.mean(np.sum((aligned - b) ** 2, axis=1))) == pytest.approx(m["ate_slam_m"], abs=2e-3)
    kitti = np.loadtxt(out / "slam_kitti.txt")
    np.testing.assert_allclose(kitti.reshape(-1, 3, 4), slam[:, :3, :], atol=1e-5)
    assert np.linalg.norm(np.diff(b, axis=0), axis=1).sum() == pytest.approx(m["path_length_m"], abs=0.05)
    loops = json.loads((out / "loops.json").read_text())
    used = [e for e in loops if e["accepted"]]
    assert len(used) == m["loops_accepted"]
    assert sum(e["refined"] for e in used) == m["loops_refined"]
    assert all(e["refined"] or e["verified_pose"] == e["relative_pose"] for e in loops)
    far = [np.linalg.norm(b[e["query"]] - b[e["match"]]) > m["loop_radius_m"] for e in used]
    assert sum(far) == m["loops_beyond_radius"]
    # wrong: no revisit, or the relative pose more than 1 m / 5 degrees off the truth (from the written files)
    wrong = 0
    for e, f in zip(used, far):
        true_rel = np.linalg.inv(ref[e["match"]]) @ ref[e["query"]]
        err = np.linalg.inv(true_rel) @ np.array(e["relative_pose"])
        deg = np.degrees(Rotation.from_matrix(err[:3, :3]).magnitude())
        wrong += bool(f or np.linalg.norm(err[:3, 3]) > 1.0 or deg > 5.0)
    assert wrong == m["loops_wrong"]
    pts = read_ply(out / "map.ply")
    assert len(pts) > 1000 and np.isfinite(pts).all()
    assert (out / "slam.png").stat().st_size > 10_000


def test_cli_slam_errors(tiny_orchard, tiny_model, tmp_path):
    base = ["slam", "--out", str(tmp_path / "o")]
    code, _, err = run_cli(base + ["--dataset", str(tmp_path / "nowhere"), "--checkpoint", str(tiny_model)])
    assert code == 2 and "nowhere" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(
        base + ["--dataset", str(tiny_orchard["autumn"]), "--checkpoint", str(tiny_model), "--odometry", "wheel"]
    )
    assert code == 2 and "--odometry" in err and "kiss, kiss+wheel or sim" in err
    code, _, err = run_cli(base + ["--dataset", str(tiny_orchard["autumn"]), "--checkpoint", str(tmp_path / "x.pt")])
    assert code == 2 and "x.pt" in err
    code, _, err = run_cli(
        base + ["--dataset", str(tiny_orchard["autumn"]), "--checkpoint", str(tiny_model), "--loop-refine", "-0.2"]
    )
    assert code == 2 and "--loop-refine -0.2" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    code, _, err = run_cli(
        [
            "slam",
            "--out",
            str(tmp_path / "full"),
            "--dataset",
            str(tiny_orchard["autumn"]),
            "--checkpoint",
            str(tiny_model),
            "--odometry",
            "sim",
        ]
    )
    assert code == 2 and (tmp_path / "full" / "keep.txt").read_text() == "mine"


def test_odometry_sigmas_follow_the_odometry_source():
    """Each odometry gets its own edge covariance: floor + growth per metre of the edge (settings.slam)."""
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.posegraph import odometry_sigmas

    rel = _yaw_pose(0.3, 0.4, 0.1)  # a 0.5 m edge
    cfg = SlamConfig()
    for kind, (xy, xy_m, yaw, yaw_m) in {
        "kiss": (cfg.kiss_sigma_xy_m, cfg.kiss_sigma_xy_per_m, cfg.kiss_sigma_yaw_rad, cfg.kiss_sigma_yaw_per_m),
        "sim": (cfg.odom_sigma_xy_m, cfg.odom_sigma_xy_per_m, cfg.odom_sigma_yaw_rad, cfg.odom_sigma_yaw_per_m),
    }.items():
        s = odometry_sigmas(rel, cfg, kind)
        np.testing.assert_allclose(s[[3, 4]], xy + 0.5 * xy_m)
        np.testing.assert_allclose(s[2], yaw + 0.5 * yaw_m)
        np.testing.assert_allclose(s[[0, 1, 5]], [cfg.odom_sigma_rp_rad, cfg.odom_sigma_rp_rad, cfg.odom_sigma_z_m])
    np.testing.assert_allclose(odometry_sigmas(rel, SlamConfig(odometry="sim")), odometry_sigmas(rel, cfg, "sim"))
    assert np.all(odometry_sigmas(rel, cfg, "kiss")[2:5] < odometry_sigmas(rel, cfg, "sim")[2:5])
