"""`orchnet localize` as a user runs it: synthetic orchard runs in the native format, a (randomly
initialised) tiny checkpoint, simulated odometry; outputs checked against the written files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import run_cli
from orchnet.data.native import write_sequence
from test_localize import _path, _sequence, _trees


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("loc_cli")
    trees, path = _trees(), _path()
    write_sequence(_sequence(path, trees, seed=1), root / "map", meta={"season": "autumn"})
    write_sequence(_sequence(path, trees, seed=2), root / "query", meta={"season": "autumn"})
    import torch

    from orchnet.config import load_config
    from orchnet.models import build_model_from_config
    from orchnet.train.checkpoint import save_checkpoint

    cfg = load_config("tiny")
    torch.manual_seed(0)
    save_checkpoint(root / "model.pt", build_model_from_config(cfg.model), cfg)
    overrides = root / "loc.yaml"
    overrides.write_text(
        "localize:\n  laser_max_range: 15.0\n  map_min_hits: 1\n  laser_point_stride: 5\n"
        "  map_margin: 2.0\n  kidnap_m: 8.0\n"
    )
    return root


def test_localize_cli_writes_consistent_results(runs, tmp_path):
    out, plots = tmp_path / "out", tmp_path / "plots"
    code, stdout, stderr = run_cli(
        [
            "localize",
            "--map-run",
            str(runs / "map"),
            "--query-run",
            str(runs / "query"),
            "--checkpoint",
            str(runs / "model.pt"),
            "--odometry",
            "sim",
            "--init",
            "known",
            "--kidnap-at",
            "150",
            "--preset",
            "tiny",
            "--config",
            str(runs / "loc.yaml"),
            "--particles",
            "300",
            "--seed",
            "3",
            "--query-range",
            "0:250",
            "--out",
            str(out),
            "--plot",
            str(plots),
            "--json",
        ]
    )
    assert code == 0, stderr
    res = json.loads(stdout)
    assert res["frames"] == 250 and res["kidnap_at"] == 150 and res["seed"] == 3
    for name in ("reference", "odometry", "amcl", "amcl_orchnet"):
        assert (out / f"{name}.kitti").is_file() and (out / f"{name}.tum").is_file()
    assert (out / "map.yaml").is_file() and (out / "map.png").is_file() and (out / "results.json").is_file()
    assert (plots / "trajectories.png").stat().st_size > 10_000
    ref = np.loadtxt(out / "reference.kitti").reshape(-1, 3, 4)[:, :2, 3]
    assert len(ref) == 250
    for name in ("amcl", "amcl_orchnet"):
        est = np.loadtxt(out / f"{name}.kitti").reshape(-1, 3, 4)[:, :2, 3]
        err = np.linalg.norm(est - ref, axis=1)
        assert res[name]["ate_rmse_m"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-6)
        assert res[name]["ate_max_m"] == pytest.approx(err.max(), rel=1e-6)
        assert res[name]["kidnap_frame"] == 150
        tum = np.loadtxt(out / f"{name}.tum")
        np.testing.assert_allclose(tum[:, 1:3], est, atol=1e-5)
    # plain AMCL tracked from the known start until the kidnapping
    assert res["amcl"]["converged_frame"] == 0 and res["amcl"]["ate_max_tracking_m"] < 1.5
    assert res["proposer"]["aggregator"] == "orchnet"
    assert json.loads((out / "results.json").read_text())["amcl"] == res["amcl"]


def test_localize_cli_table_and_errors(runs, tmp_path):
    args = [
        "localize",
        "--map-run",
        str(runs / "map"),
        "--query-run",
        str(runs / "query"),
        "--checkpoint",
        str(runs / "model.pt"),
        "--odometry",
        "sim",
        "--init",
        "known",
        "--preset",
        "tiny",
        "--config",
        str(runs / "loc.yaml"),
        "--particles",
        "200",
        "--query-range",
        "0:60",
        "--map-range",
        "0:120",
        "--out",
        str(tmp_path / "o"),
    ]
    code, stdout, stderr = run_cli(args)
    assert code == 0, stderr
    assert "ATE RMSE [m]" in stdout and "AMCL + ORCHNet" in stdout
    code, _, stderr = run_cli(args)  # the folder now exists
    assert code == 2 and "output folder exists" in stderr
    code, _, stderr = run_cli(args[:-2] + ["--out", str(tmp_path / "p"), "--checkpoint", str(tmp_path / "none.pt")])
    assert code == 2 and "none.pt: checkpoint not found" in stderr
    code, _, stderr = run_cli(args + ["--overwrite", "--query-range", "5"])
    assert code == 2 and "--query-range '5'" in stderr
    code, _, stderr = run_cli(args + ["--overwrite", "--kidnap-at", "500"])
    assert code == 2 and "kidnap_at 500" in stderr
    # kiss+wheel needs the query run's wheel odometry: refused before any map or descriptor work, one line
    wheel_args = [a if a != "sim" else "kiss+wheel" for a in args] + ["--overwrite"]
    code, _, stderr = run_cli(wheel_args)
    assert code == 2 and "wheel_odometry.txt: wheel odometry not found" in stderr, stderr
    assert str(runs / "query") in stderr and len(stderr.strip().splitlines()) == 1
    code, _, stderr = run_cli([a if a != "sim" else "kiss+gps" for a in args] + ["--overwrite"])
    assert code == 2 and "kiss+gps" in stderr
