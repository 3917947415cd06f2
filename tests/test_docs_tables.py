"""scripts/docs_tables.py: the generated README/docs tables say what the result files say."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def docs_tables():
    spec = importlib.util.spec_from_file_location("docs_tables", REPO / "scripts" / "docs_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(**kw):
    row = {
        "variant": "full",
        "preset": "quick",
        "layout": "preset",
        "season": "autumn",
        "seed": 0,
        "max_frames": None,
        "fast": True,
        "n_azimuth": 360,
        "sc15_r1": 0.191,
        "sc80_r1": 0.697,
        "chance_r1": 0.040,
        "n_queries": 795,
        "n_frames": 1943,
        "train_config": "bench-cpu-cap",
        "train_steps": 600,
        "learned_r1": 0.324,
        "learned_chance_r1": 0.0400,
        "learned_queries": 318,
    }
    row.update(kw)
    return row


def test_targets_block_rows_and_ratios_come_from_the_results(docs_tables, tmp_path):
    quick, long_rows = tmp_path / "quick", tmp_path / "long"
    quick.mkdir()
    long_rows.mkdir()
    cross = {
        "cross_season": "summer",
        "cross_sc15_r1": 0.092,
        "cross_sc80_r1": 0.312,
        "cross_chance_r1": 0.039,
        "cross_n_queries": 295,
        "cross_n_frames": 1540,
        "cross_learned_r1": 0.302,
        "cross_learned_chance_r1": 0.0390,
        "cross_learned_queries": 295,
    }
    # an untrained ablation row in the same file is not a target row
    (quick / "results.jsonl").write_text(
        json.dumps({"variant": "v1_all", "sc15_r1": 0.78}) + "\n" + json.dumps(_row(**cross)) + "\n"
    )
    (long_rows / "results.jsonl").write_text(
        json.dumps(_row(layout="4x100", learned_r1=0.149, learned_chance_r1=0.026, n_frames=3019)) + "\n"
    )
    body = docs_tables.targets_block([quick, long_rows])
    lines = body.splitlines()
    q = next(line for line in lines if line.startswith("| quick, 4 rows × 60 m | 1,943"))
    assert "| 19.1 | 69.7 | 4.0 | 600 | 32.4 (318 queries) | 4.0 | 8.1× |" in q
    lr = next(line for line in lines if line.startswith("| long rows, 4 × 100 m"))
    assert "14.9 (318 queries)" in lr and lr.endswith(f"| {0.149 / 0.026:.1f}× |")
    xq = next(line for line in lines if line.startswith("| quick, 4 rows × 60 m | 1,540"))
    assert "| 9.2 | 31.2 | 600 | 30.2 (295 queries) | 3.9 | 7.7× |" in xq
    assert "v1_all" not in body
    assert "--layout 4x100" in body and "--cross summer" in body and "--train 600" in body


def test_targets_block_refuses_folders_without_trained_rows(docs_tables, tmp_path):
    (tmp_path / "results.jsonl").write_text(json.dumps({"variant": "full", "sc15_r1": 0.2}) + "\n")
    with pytest.raises(SystemExit, match="no trained"):
        docs_tables.targets_block([tmp_path])


def test_replace_block_rewrites_only_the_named_block(docs_tables):
    text = (
        "a\n<!-- docs_tables: x -->\nold\n<!-- /docs_tables: x -->\n"
        "b\n<!-- docs_tables: y -->\nkeep\n<!-- /docs_tables: y -->\n"
    )
    new = docs_tables.replace_block(text, "x", "new")
    assert new == text.replace("old", "new")
    with pytest.raises(SystemExit, match="no '<!-- docs_tables: z -->'"):
        docs_tables.replace_block(text, "z", "new")


def test_ablation_block_has_every_variant_mean_over_training_seeds_and_the_change_against_full(docs_tables, tmp_path):
    names = list(docs_tables.ABLATION_ROWS)
    rows = [_row(variant=n, sc15_r1=0.1 + 0.01 * i, learned_r1=0.30 + 0.01 * i) for i, n in enumerate(names)]
    untrained = _row(variant="v1_gnss")
    del untrained["learned_r1"]
    # two more training seeds of `full` (0.26 and 0.34 beside seed 0's value) and a repeated seed 1 row
    i_full = names.index("full")
    f0 = 0.30 + 0.01 * i_full
    extra = [
        _row(variant="full", train_seed=1, learned_r1=0.99),  # superseded by the later row of seed 1
        _row(variant="full", train_seed=1, learned_r1=f0 - 0.04),
        _row(variant="full", train_seed=2, learned_r1=f0 + 0.04),
    ]
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "results.jsonl").write_text("\n".join(json.dumps(r) for r in rows[:3]) + "\n")
    (b / "results.jsonl").write_text("\n".join(json.dumps(r) for r in rows[3:] + extra + [untrained]) + "\n")
    body = docs_tables.ablation_block([a, b])
    table = [line for line in body.splitlines() if line.startswith("| ")][1:]
    assert len(table) == len(names)
    for i, (name, line) in enumerate(zip(names, table, strict=True)):
        assert line.startswith("| " + docs_tables.ABLATION_ROWS[name] + " |")
        if name == "full":
            assert f"| {100 * f0:.1f} ± 4.0 | 3 |" in line  # std (ddof 1) of f0-4, f0, f0+4 points
        elif name == "v1_gnss":  # its first row is trained, the untrained one adds no seed
            assert "| 1 |" in line
        else:
            assert line.endswith(f"| {i - i_full:+.1f} |") and "| 1 |" in line
    (b / "results.jsonl").write_text(json.dumps(rows[3]) + "\n")
    with pytest.raises(SystemExit, match="no results for variant"):
        docs_tables.ablation_block([a, b])


def test_demo_block_copies_each_method_and_the_chance_level(docs_tables, tmp_path):
    def result(agg, s1, s1p, c1, c1p):
        return {
            "backbone": "pointnet" if agg == "orchnet" else "none",
            "aggregator": agg,
            "same_season": {"recall": {"1": s1}, "recall_1pct": s1p, "chance": {"1": 0.0403, "1pct": 0.4937}},
            "cross_season": {"recall": {"1": c1}, "recall_1pct": c1p, "chance": {"1": 0.0391, "1pct": 0.3951}},
        }

    metrics = {
        "results": [
            result("orchnet", 0.17, 0.805, 0.156, 0.773),
            result("scancontext-80m", 0.682, 0.906, 0.369, 0.871),
        ],
        "settings": {"seconds": {"simulation": 137.2, "beside": True, "total": 306.9}},
    }
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    body = docs_tables.demo_block(tmp_path)
    lines = body.splitlines()
    assert lines[2] == "| PointNet + ORCHNet | 17.0 | 80.5 | 15.6 | 77.3 |"
    assert lines[3].endswith("| 68.2 | 90.6 | 36.9 | 87.1 |") and lines[3].startswith("| Scan Context 80 m")
    assert lines[4] == "| *chance level* | *4.0* | *49.4* | *3.9* | *39.5* |"
    assert "simulation 137.2 s" in body and "total 306.9 s" in body and "beside" not in body


def test_localize_block_has_a_column_per_filter_from_the_json(docs_tables, tmp_path):
    def filt(share, conv, jump, final):
        return {
            "localized_share": share,
            "localized_share_after_convergence": share,
            "converge_time_s": conv,
            "max_jump_m": jump,
            "recovery_time_s": None,
            "ate_rmse_tracking_m": None,
            "final_error_m": final,
        }

    d = {
        "odometry_mode": "sim",
        "frames": 10,
        "kidnap_at": 5,
        "verification": {"accepted": 3, "registrations": 40},
        "odometry": {"ate_rmse_m": 1.234, "final_error_m": 2.0},
        "amcl": filt(0.0, None, None, 50.0),
        "amcl_recovery": filt(0.1, 9.0, 1.0, 40.0),
        "amcl_orchnet": filt(0.874, 1.2, 3.251, 0.05),
    }
    (tmp_path / "cross-sim.json").write_text(json.dumps(d))
    lines = docs_tables.localize_block(tmp_path).splitlines()
    assert "| time localised (< 2 m) | 0 % | 10 % | 87 % |" in lines
    assert "| converged after | never | 9.0 s | 1.2 s |" in lines
    assert "| largest jump from a localised estimate | – | 1.00 m | 3.25 m |" in lines
    assert "| final error | 50.00 m | 40.00 m | 0.05 m |" in lines
    assert any("3 of 40 registrations" in ln for ln in lines)


def test_crop_block_copies_the_table_and_names_its_crops(docs_tables, tmp_path):
    table = (
        "| method | crop | same season R@1 % (seeds) |\n|---|---|---|\n"
        "| pointnet + gem | 15 m | 30.3 ± 6.6 (3) |\n| pointnet + gem | whole scan | 36.3 ± 3.4 (3) |\n"
        "| none + scancontext-80m | - | 68.2 (1) |\n"
    )
    (tmp_path / "crop_table.md").write_text(table)
    body = docs_tables.crop_block(tmp_path)
    assert body.startswith(table.strip())
    assert "Crops: 15 m, whole scan (" in body
    with pytest.raises(SystemExit, match="no crop table"):
        docs_tables.crop_block(tmp_path / "missing")
    (tmp_path / "crop_table.md").write_text("| method | crop |\n|---|---|\n")
    with pytest.raises(SystemExit, match="found none"):
        docs_tables.crop_block(tmp_path)


def test_detect_block_has_a_row_per_json_with_its_scores(docs_tables, tmp_path):
    d = {
        "odometry": "dataset",
        "threshold": 0.8,
        "relative_threshold": 0.0,
        "frames": 1677,
        "accepted": 200,
        "scans_per_s": 5.29,
        "aliasing": {"odometry_drift": 0.0},
        "metrics": {
            "accepted": 200,
            "true_positives": 198,
            "precision": 0.99,
            "recall": 0.5,
            "anchors": 1600,
            "anchors_with_true_loop": 800,
            "pose_wrong": 3,
        },
    }
    (tmp_path / "s1000_cross.json").write_text(json.dumps(d))
    body = docs_tables.detect_block([tmp_path / "s1000_cross.json"])
    row = body.splitlines()[2]
    assert row == (
        "| s1000_cross | dataset (0) | 0.8 | 1,677 | 200 | 99.0 % (2 false) | 50.0 % (800 / 1,600) | 3 | 5.3 |"
    )
    (tmp_path / "s1000_cross.true.json").write_text(json.dumps({"loops": 200, "pose_wrong": 1}))
    assert "| 3 / 1 | 5.3 |" in docs_tables.detect_block([tmp_path / "s1000_cross.json"])
    (tmp_path / "s1000_cross.true.json").write_text("{}")
    with pytest.raises(SystemExit, match="s1000_cross.true.json: not a"):
        docs_tables.detect_block([tmp_path / "s1000_cross.json"])
    (tmp_path / "s0_autumn.json").write_text(json.dumps({**d, "relative_threshold": 0.95}))
    assert "| s0_autumn | dataset (0) | relative 0.95 | 1,677 |" in docs_tables.detect_block(
        [tmp_path / "s0_autumn.json"]
    )
    (tmp_path / "bad.json").write_text(json.dumps({**d, "metrics": None}))
    with pytest.raises(SystemExit, match="no metrics"):
        docs_tables.detect_block([tmp_path / "bad.json"])


def test_peer_block_has_a_row_per_system_of_each_json(docs_tables, tmp_path):
    rows = [
        {"system": "KISS-SLAM (defaults)", "ate_m": 13.5, "loops_accepted": 0, "loops_wrong": 0, "seconds": 3234.2},
        {"system": "orchnet slam (kiss)", "ate_m": 0.123, "loops_accepted": 129, "loops_wrong": 0, "seconds": 1664},
    ]
    d = {"dataset": "/data/q/autumn", "sweeps": 5827, "place_frames": 1945, "path_length_m": 559.4, "rows": rows}
    (tmp_path / "peer-autumn.json").write_text(json.dumps(d))
    body = docs_tables.peer_block([tmp_path / "peer-autumn.json"]).splitlines()
    assert body[2] == "| autumn (5,827 sweeps, 559 m) | KISS-SLAM (defaults) | 13.500 m | 2.41 % | 0 | 0 | 3234 |"
    assert body[3] == "| autumn (5,827 sweeps, 559 m) | orchnet slam (kiss) | 0.123 m | 0.02 % | 129 | 0 | 1664 |"
    (tmp_path / "old.json").write_text(json.dumps({"dataset": "x", "sweeps": 1, "rows": rows}))  # no path length
    with pytest.raises(SystemExit, match="old.json: not a `peer_kiss_slam.py --json` output"):
        docs_tables.peer_block([tmp_path / "old.json"])


def _write(path, data):
    path.write_text(json.dumps(data))
    return path


def test_peer_rows_reused_from_an_earlier_run_are_marked(docs_tables, tmp_path):
    spec = importlib.util.spec_from_file_location("peer", REPO / "benchmarks" / "peer_kiss_slam.py")
    peer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(peer)
    ds = tmp_path / "q" / "autumn"
    ds.mkdir(parents=True)
    rows = [{"system": "KISS-SLAM (defaults)", "ate_m": 0.147, "loops_accepted": 0, "loops_wrong": 0, "seconds": 1177}]
    old = tmp_path / "peer-old.json"
    old.write_text(json.dumps({"dataset": str(ds), "sweeps": 5833, "path_length_m": 560.3, "rows": rows}))
    row = peer.earlier_peer_row(old, ds, 5833)
    # a row of a file from before the sweep-time fix says how it was scored, and the table marks it
    assert row == {**rows[0], "reused_from": str(old), "pose_time": "last point (scored before the sweep-time fix)"}
    assert "† scored with each sweep at its last point" in docs_tables.peer_block(
        [_write(tmp_path / "late.json", {"dataset": str(ds), "sweeps": 5833, "path_length_m": 560.3, "rows": [row]})]
    )
    fresh = {**rows[0], "pose_time": "first point"}
    (tmp_path / "fresh.json").write_text(
        json.dumps({"dataset": str(ds), "sweeps": 5833, "path_length_m": 560.3, "rows": [fresh]})
    )
    assert peer.earlier_peer_row(tmp_path / "fresh.json", ds, 5833)["pose_time"] == "first point"
    assert peer.raw_file(tmp_path / "fresh.json").name == "fresh.json.kiss_slam.npz"
    with pytest.raises(SystemExit, match=r"peer-old.json: .*autumn \(5833 sweeps\), this comparison: .* \(100\)"):
        peer.earlier_peer_row(old, ds, 100)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(SystemExit, match="bad.json: expected a --json of this script with a KISS-SLAM row"):
        peer.earlier_peer_row(tmp_path / "bad.json", ds, 5833)
    new = tmp_path / "peer-new.json"
    new.write_text(json.dumps({"dataset": str(ds), "sweeps": 5833, "path_length_m": 560.3, "rows": [row]}))
    body = docs_tables.peer_block([new])
    assert "| KISS-SLAM (defaults) \\* † | 0.147 m |" in body and "earlier run of the same command" in body
    assert "earlier run" not in docs_tables.peer_block([old]) and "†" not in docs_tables.peer_block([old])
    # a simulated run's seed names the run
    new.write_text(json.dumps({"dataset": str(ds), "seed": 1000, "sweeps": 5833, "path_length_m": 560.3, "rows": rows}))
    body = docs_tables.peer_block([new])
    assert "| autumn, seed 1000 (5,833 sweeps, 560 m) | KISS-SLAM (defaults) | 0.147 m |" in body


def test_peer_scores_kiss_slam_at_each_sweeps_first_point():
    """KISS-SLAM's poses (kiss-icp's, at each sweep's last point) are scored at the sweep's first point: a peer whose
    poses are exactly the truth one sweep later scores 0, and its closure between two map origins is exact."""
    spec = importlib.util.spec_from_file_location("peer", REPO / "benchmarks" / "peer_kiss_slam.py")
    peer = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(peer)
    n = 30
    stamps = np.arange(n) * 0.1
    truth = np.tile(np.eye(4), (n, 1, 1))
    yaw = 0.05 * np.arange(n)
    truth[:, 0, 0], truth[:, 0, 1], truth[:, 1, 0], truth[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    truth[:, 0, 3], truth[:, 1, 3] = 0.12 * np.arange(n), 0.01 * np.arange(n) ** 2
    late = np.concatenate([truth[1:], truth[-1:] @ np.linalg.inv(truth[-2]) @ truth[-1:]])  # each at its last point
    a, b = 3, 20
    constraint = np.linalg.inv(late[b]) @ late[a]
    r = {
        "poses": late,
        "starts": np.array([0, 3, 20]),
        "closures": np.array([[1, 2]]),
        "constraints": constraint[None],
        "wall_s": 1.0,
    }
    idx = np.arange(3, n, 3)  # sweep 0 is run back at constant velocity: not this truth
    got = peer.score_kiss_slam(r, idx, truth[idx], truth, stamps, 0.1)
    assert got["ate_m"] < 1e-6 and got["pose_time"] == "first point"
    assert got["loops_accepted"] == 1 and got["loops_wrong"] == 0 and got["loops_pose_error_max_m"] < 1e-9
    from orchnet.slam.metrics import ate_rmse

    assert ate_rmse(late[idx], truth[idx]) > 0.05  # what scoring kiss-icp's own pose time gave
