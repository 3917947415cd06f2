"""AMCL on the simulator's `tiny` orchard (summer query on the autumn map, cross-season), simulated
odometry. Loop proposals come from Scan Context ring keys (training-free, rotation invariant) used
as L2 descriptors, so the test needs no trained network."""

from __future__ import annotations

import numpy as np
import pytest

from orchnet.config import load_config
from orchnet.localize.gridmap import build_map
from orchnet.localize.odometry import poses_to_se2
from orchnet.localize.proposals import DescriptorProposer
from orchnet.localize.run import run_experiment


@pytest.fixture(scope="module")
def tiny(tiny_orchard):
    from orchnet.data import load_sequence
    from orchnet.evaluation.scancontext import ScanContext

    autumn, summer = load_sequence(tiny_orchard["autumn"]), load_sequence(tiny_orchard["summer"])
    sc = ScanContext(max_radius=30.0)
    keys = {
        name: sc.ring_keys(sc.describe_sequence(seq, progress=False)).astype(np.float32)
        for name, seq in (("autumn", autumn), ("summer", summer))
    }
    cfg = load_config("tiny").localize.model_copy(update={"odometry": "sim"})
    proposer = DescriptorProposer(keys["autumn"], poses_to_se2(autumn.poses), keys["summer"], top_n=cfg.loop_top_n)
    return {"autumn": autumn, "summer": summer, "cfg": cfg, "grid": build_map(autumn, cfg), "proposer": proposer}


def test_tiny_map_rows_and_lanes(tiny):
    grid, cfg = tiny["grid"], tiny["cfg"]
    ref = poses_to_se2(tiny["summer"].poses)
    rows = grid.lookup(grid.row_mask(cfg.row_fill_m), ref[:, :2], False)
    assert rows.mean() < 0.02  # the robot drives the lanes, not the tree rows
    assert 0.002 < grid.occupied.mean() < 0.1  # trees and surroundings, not the ground


def test_tiny_amcl_tracks_from_known_start(tiny):
    cfg = tiny["cfg"].model_copy(update={"init": "known"})
    s = run_experiment(tiny["autumn"], tiny["summer"], cfg, tiny["proposer"], "sc", grid=tiny["grid"])["summary"]
    assert s["amcl"]["localized_share"] == 1.0
    # scored on the true poses; the map is built from the GNSS-noisy ones (deskewed), while the filter
    # matches tiny's 4.5 m/s sweeps as they come, motion-distorted by up to 0.45 m (simulator v2)
    assert s["amcl"]["ate_rmse_m"] < 0.6
    assert s["amcl"]["in_row_share"] < 0.02


def test_tiny_loop_proposals_recover_from_kidnapping(tiny):
    cfg = tiny["cfg"].model_copy(update={"init": "known", "kidnap_at": 90, "seed": 0})
    res = run_experiment(tiny["autumn"], tiny["summer"], cfg, tiny["proposer"], "sc", grid=tiny["grid"])
    s, ref = res["summary"], res["reference"]
    after = {k: np.hypot(*(r.estimates[90:, :2] - ref[90:, :2]).T) < cfg.converged_m for k, r in res["runs"].items()}
    assert after["amcl"].mean() < 0.3  # plain AMCL stays lost after the jump
    assert after["amcl_sc"].mean() > 0.8  # 0.87 on simulator v2 (was > 0.9 before its motion distortion)
    # frame 108 on simulator v2 (unverified ring-key proposals); was <= 100 before
    assert s["amcl_sc"]["recovered_frame"] is not None and s["amcl_sc"]["recovered_frame"] <= 120
    assert s["amcl_sc"]["final_error_m"] < 1.0
