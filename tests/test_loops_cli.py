"""`orchnet describe` and `orchnet detect` through the installed command, as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

BIN = Path(sys.executable).parent / "orchnet"


def orchnet(*args: str) -> subprocess.CompletedProcess:
    exe = [str(BIN)] if BIN.exists() else [sys.executable, "-m", "orchnet"]
    return subprocess.run([*exe, *map(str, args)], capture_output=True, text=True)


def test_describe_then_eval_descriptors_reproduces_eval(tmp_path, tiny_checkpoint, tiny_orchard):
    data = tiny_orchard["autumn"]
    out = tmp_path / "desc.npy"
    r = orchnet("describe", "--checkpoint", tiny_checkpoint, "--dataset", data, "--out", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    desc = np.load(out)
    from orchnet.data import load_sequence
    from orchnet.inference import describe, load_model

    model, cfg = load_model(tiny_checkpoint)
    np.testing.assert_allclose(desc, describe(model, load_sequence(data), cfg.model, progress=False), atol=2e-6)
    ev = orchnet(
        "eval", "--checkpoint", tiny_checkpoint, "--dataset", data, "--anchors", "all", "--json", "--no-progress"
    )
    assert ev.returncode == 0, ev.stderr
    ed = orchnet("eval-descriptors", "--descriptors", out, "--dataset", data, "--json")
    assert ed.returncode == 0, ed.stderr
    a, b = json.loads(ev.stdout), json.loads(ed.stdout)
    assert a["n_queries"] == b["n_queries"] > 0
    assert a["recall"] == b["recall"] and a["recall_1pct"] == b["recall_1pct"] and a["max_f1"] == b["max_f1"]


def test_detect_writes_loops_and_scores_them(tmp_path, tiny_checkpoint, tiny_orchard):
    data = tiny_orchard["autumn"]
    out = tmp_path / "loops.csv"
    r = orchnet(
        "detect",
        "--checkpoint",
        tiny_checkpoint,
        "--dataset",
        data,
        "--out",
        out,
        "--verify",
        "--threshold",
        "0.5",
        "--top-k",
        "2",
        "--max-frames",
        "70",
        "--json",
        "--database",
        tmp_path / "db",
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    rows = out.read_text().splitlines()
    assert rows[0].split(",")[:4] == ["query", "match", "distance", "fitness"] and len(rows[0].split(",")) == 16
    assert len(rows) - 1 == summary["accepted"]
    m = summary["metrics"]
    assert m is not None and m["accepted"] == summary["accepted"]
    # independent check of precision: matches against the ground truth built here
    from orchnet.data import load_sequence
    from orchnet.groundtruth import loop_ground_truth

    seq = load_sequence(data)
    gt = loop_ground_truth(seq.positions[:70], seq.rows[:70], r_th=m["r_th"], window=m["window"])
    tp = 0
    for line in rows[1:]:
        v = line.split(",")
        q, match, fit = int(v[0]), int(v[1]), float(v[3])
        assert match < q - m["window"] and fit >= 0.5
        pose = np.array([float(x) for x in v[4:]]).reshape(3, 4)
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-4)
        tp += match in set(gt.positives_of(q).tolist())
    assert m["true_positives"] == tp and m["anchors"] == len(gt.anchors)
    assert (tmp_path / "db" / "detector.json").is_file()


def test_detect_without_verify_accepts_top1(tmp_path, tiny_checkpoint, tiny_orchard):
    out = tmp_path / "loops.csv"
    r = orchnet(
        "detect",
        "--checkpoint",
        tiny_checkpoint,
        "--dataset",
        tiny_orchard["autumn"],
        "--out",
        out,
        "--max-frames",
        "60",
        "--no-progress",
    )
    assert r.returncode == 0, r.stderr
    assert "precision" in r.stdout and "recall" in r.stdout
    lines = out.read_text().splitlines()[1:]
    from orchnet.config import load_config

    assert len(lines) == 60 - load_config("tiny").gt.window - 1
    assert all(line.split(",")[3] == "nan" for line in lines)


def test_cli_errors_are_one_line_exit_2(tmp_path, tiny_checkpoint, tiny_orchard):
    r = orchnet(
        "describe",
        "--checkpoint",
        tmp_path / "missing.pt",
        "--dataset",
        tiny_orchard["autumn"],
        "--out",
        tmp_path / "d.npy",
    )
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "missing.pt" in r.stderr
    assert not (tmp_path / "d.npy").exists()
    r = orchnet(
        "detect", "--checkpoint", tiny_checkpoint, "--dataset", tmp_path / "nowhere", "--out", tmp_path / "l.csv"
    )
    assert r.returncode == 2 and "nowhere" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = orchnet(
        "detect",
        "--checkpoint",
        tiny_checkpoint,
        "--dataset",
        tiny_orchard["autumn"],
        "--out",
        tmp_path / "l.csv",
        "--verify",
        "--threshold",
        "3",
    )
    assert r.returncode == 2 and "fitness in [0, 1]" in r.stderr
    r = orchnet(
        "detect",
        "--checkpoint",
        tiny_checkpoint,
        "--dataset",
        tiny_orchard["autumn"],
        "--out",
        tmp_path / "l.csv",
        "--index",
        "annoy",
    )
    assert r.returncode == 2 and "index" in r.stderr
    assert not (tmp_path / "l.csv").exists()


def test_shipped_model_is_the_default(tmp_path, tiny_orchard):
    from orchnet.inference import read_checkpoint
    from orchnet.loops import shipped_checkpoint

    path = shipped_checkpoint()
    assert path.is_file() and path.stat().st_size < 5e6
    read_checkpoint(path)  # weights_only load
    # no --checkpoint: the shipped model, with the dataset's window (its meta.yaml), not the model's 200 frames
    out = tmp_path / "loops.csv"
    r = orchnet("detect", "--dataset", tiny_orchard["autumn"], "--out", out, "--max-frames", "40", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    from orchnet.data import load_sequence
    from orchnet.groundtruth import dataset_gt_settings
    from orchnet.inference import load_model

    _, cfg = load_model(path)
    window = dataset_gt_settings(load_sequence(tiny_orchard["autumn"]).meta)["window"]
    assert window != cfg.gt.window
    assert summary["frames"] == 40 and summary["window"] == window and summary["accepted"] == 40 - window - 1
    from orchnet.commands.loops import CSV_HEADER

    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(CSV_HEADER) and len(lines) == 1 + 40 - window - 1


def test_detect_map_queries_last_seasons_database(tmp_path, tiny_checkpoint, tiny_orchard):
    db = tmp_path / "autumn-db"
    common = ["--checkpoint", tiny_checkpoint, "--verify", "--threshold", "0.5", "--top-k", "2", "--json"]
    r = orchnet(
        "detect",
        "--dataset",
        tiny_orchard["autumn"],
        "--out",
        tmp_path / "a.csv",
        "--database",
        db,
        "--max-frames",
        "40",
        *common,
    )
    assert r.returncode == 0, r.stderr
    n_db = json.loads((db / "detector.json").read_text())["n_frames"]
    before = {p.name: p.stat().st_mtime_ns for p in db.iterdir()}
    out = tmp_path / "s.csv"
    r = orchnet("detect", "--map", db, "--dataset", tiny_orchard["summer"], "--out", out, "--max-frames", "30", *common)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["map"] == str(db) and summary["frames"] == 30
    assert {p.name: p.stat().st_mtime_ns for p in db.iterdir()} == before  # nothing inserted or saved
    # the top-2 of 30 queries, plus any odometry or sequence proposals
    assert sum(summary["reasons"].values()) >= 30 * 2 and summary["aliasing"]["enabled"] is True
    assert len(out.read_text().splitlines()) - 1 == summary["accepted"] == len(summary["loops"])
    # independent scoring: a true loop lies < r_th away and less than half a row spacing across the heading
    from orchnet.data import load_sequence

    autumn, summer = load_sequence(tiny_orchard["autumn"]), load_sequence(tiny_orchard["summer"])
    m, spacing = summary["metrics"], summary["aliasing"]["row_spacing"]
    assert spacing == summer.meta["sim"]["row_spacing_m"]
    q_pos, m_pos = summer.positions[:30], autumn.positions[:n_db]
    diff = m_pos[None] - q_pos[:, None]
    across = np.abs(np.einsum("qmk,qk->qm", diff, summer.poses[:30, :3, 1]))
    positive = (np.linalg.norm(diff, axis=2) < m["r_th"]) & (across < spacing / 2)
    assert m["anchors"] == int(positive.any(axis=1).sum()) > 0
    tp = sum(bool(positive[loop["query"], loop["match"]]) for loop in summary["loops"])
    assert m["true_positives"] == tp and m["accepted"] == summary["accepted"]
    assert all(loop["reason"].startswith("accepted") and loop["match"] < n_db for loop in summary["loops"])
    # errors: one line, exit 2, nothing written
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    for bad, what in ((tmp_path / "nowhere", "no such loop database"), (tmp_path / "other", "not a loop database")):
        r = orchnet("detect", "--map", bad, "--dataset", tiny_orchard["summer"], "--out", tmp_path / "x.csv")
        assert r.returncode == 2 and r.stderr.startswith("error: ") and what in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.csv").exists()
    r = orchnet(
        "detect",
        "--map",
        db,
        "--dataset",
        tiny_orchard["summer"],
        "--out",
        tmp_path / "x.csv",
        "--database",
        tmp_path / "d2",
    )
    assert r.returncode == 2 and "--map and --database" in r.stderr
    r = orchnet("detect", "--dataset", tiny_orchard["summer"], "--out", tmp_path / "x.csv", "--verify", "--margin", "2")
    assert r.returncode == 2 and "--margin" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _tiny_detect(checkpoint, data, out, *extra):
    """`orchnet detect` arguments of the tiny orchard's verified run without aliasing tests, plus `extra`."""
    args = ["detect", "--checkpoint", checkpoint, "--dataset", data, "--out", out, "--verify"]
    return [*args, "--threshold", "0.5", "--top-k", "2", "--max-frames", "70", "--no-aliasing", *extra]


def test_detect_workers_give_the_same_loops(tmp_path, tiny_checkpoint, tiny_orchard):
    """--workers 1 shares the registrations with a worker process: the same loops, byte for byte."""
    data = tiny_orchard["autumn"]
    outs = []
    for workers in ("0", "1"):
        out = tmp_path / f"loops{workers}.csv"
        r = orchnet(*_tiny_detect(tiny_checkpoint, data, out, "--workers", workers))
        assert r.returncode == 0, r.stderr
        outs.append(out.read_text())
    assert outs[0] == outs[1] and len(outs[0].splitlines()) > 1
    r = orchnet("detect", "--dataset", data, "--out", tmp_path / "x.csv", "--workers", "-1")
    assert r.returncode == 2 and "--workers" in r.stderr and not (tmp_path / "x.csv").exists()


def test_detect_threads_reach_the_registrations_and_keep_the_loops(tmp_path, tiny_checkpoint, tiny_orchard):
    """--threads 2 runs each registration on two threads: the same loops (matches) as one thread."""
    import csv

    data = tiny_orchard["autumn"]
    pairs = []
    for threads in ("1", "2"):
        out = tmp_path / f"loops{threads}.csv"
        db = tmp_path / f"db{threads}"
        r = orchnet(*_tiny_detect(tiny_checkpoint, data, out, "--threads", threads, "--database", db))
        assert r.returncode == 0, r.stderr
        with out.open() as f:
            pairs.append([(row["query"], row["match"]) for row in csv.DictReader(f)])
        saved = json.loads((tmp_path / f"db{threads}" / "detector.json").read_text())
        assert saved["verifier"]["num_threads"] == int(threads)  # the setting reached the Verifier
    assert pairs[0] == pairs[1] and len(pairs[0]) > 1
    r = orchnet("detect", "--dataset", data, "--out", tmp_path / "x.csv", "--verify", "--threads", "0")
    assert r.returncode == 2 and "--threads" in r.stderr and not (tmp_path / "x.csv").exists()


def _dataset_copy(src: Path, dst: Path, skip: tuple[str, ...] = ()) -> Path:
    """A changeable copy of a native dataset: its text files copied (but `skip`), scans/ linked."""
    import shutil

    dst.mkdir()
    for f in src.iterdir():
        if f.name == "scans":
            (dst / "scans").symlink_to(f.resolve(), target_is_directory=True)
        elif f.name not in skip:
            shutil.copy(f, dst / f.name)
    return dst


def test_detect_odometry_choices_are_scored_against_the_dataset(tmp_path, tiny_checkpoint, tiny_orchard):
    """dataset, none and (querying a map) wheel each run; the score stays the dataset's whatever the odometry."""
    common = [
        "--checkpoint",
        tiny_checkpoint,
        "--verify",
        "--threshold",
        "0.5",
        "--top-k",
        "2",
        "--json",
        "--no-progress",
    ]
    autumn = tiny_orchard["autumn"]
    db = tmp_path / "db"
    runs = {}
    for choice, extra in (("dataset", ["--database", db]), ("none", ["--odometry", "none"])):
        out = tmp_path / f"{choice}.csv"
        r = orchnet("detect", "--dataset", autumn, "--out", out, "--max-frames", "40", *common, *extra)
        assert r.returncode == 0, r.stderr
        runs[choice] = json.loads(r.stdout)
        assert runs[choice]["odometry"] == choice  # the default is "dataset"
        assert len(out.read_text().splitlines()) - 1 == runs[choice]["accepted"]
    assert set(runs["none"]) == set(runs["dataset"])  # the same keys whatever the choice
    assert runs["none"]["gt"] == runs["dataset"]["gt"]
    assert runs["none"]["metrics"]["anchors"] == runs["dataset"]["metrics"]["anchors"]
    # --map with the wheel odometry of a summer run whose odometry frame lies far from the map's (turned
    # and shifted by hundreds of metres): the detector's odometry rules only use offsets between the two
    # frames, and the score is still the dataset's, so scoring with the wheel poses would find no anchors
    summer = _dataset_copy(tiny_orchard["summer"], tmp_path / "summer")
    wheel = np.loadtxt(summer / "wheel_odometry.txt")
    c, s = np.cos(2.0), np.sin(2.0)
    x, y = c * wheel[:, 0] - s * wheel[:, 1] + 500.0, s * wheel[:, 0] + c * wheel[:, 1] - 300.0
    np.savetxt(summer / "wheel_odometry.txt", np.c_[x, y, wheel[:, 2] + 2.0], fmt="%.6f")
    out = tmp_path / "map-wheel.csv"
    args = ["--map", db, "--dataset", summer, "--out", out, "--max-frames", "30", "--odometry", "wheel"]
    r = orchnet("detect", *args, *common)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    m = summary["metrics"]
    assert summary["odometry"] == "wheel" and summary["map"] == str(db) and m is not None
    assert set(summary) == set(runs["dataset"])
    assert len(out.read_text().splitlines()) - 1 == summary["accepted"]
    # independent scoring against the two datasets' own poses
    from orchnet.data import load_sequence

    n_db = json.loads((db / "detector.json").read_text())["n_frames"]
    m_pos, q_seq = load_sequence(autumn).positions[:n_db], load_sequence(summer)
    diff = m_pos[None] - q_seq.positions[:30, None]
    across = np.abs(np.einsum("qmk,qk->qm", diff, q_seq.poses[:30, :3, 1]))
    positive = (np.linalg.norm(diff, axis=2) < m["r_th"]) & (across < summary["aliasing"]["row_spacing"] / 2)
    assert m["anchors"] == int(positive.any(axis=1).sum()) > 0
    assert m["true_positives"] == sum(bool(positive[lp["query"], lp["match"]]) for lp in summary["loops"])


def test_detect_odometry_errors(tmp_path, tiny_orchard):
    """A bad --odometry, a missing or short wheel file: one line, exit 2, no --out written."""
    out = tmp_path / "l.csv"
    r = orchnet("detect", "--dataset", tiny_orchard["autumn"], "--out", out, "--odometry", "bogus")
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "--odometry bogus" in r.stderr, r.stderr
    assert "dataset, wheel, none" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    bare = _dataset_copy(tiny_orchard["autumn"], tmp_path / "bare", skip=("wheel_odometry.txt",))
    r = orchnet("detect", "--dataset", bare, "--out", out, "--odometry", "wheel", "--verify")
    assert r.returncode == 2 and r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1
    assert str(bare / "wheel_odometry.txt") in r.stderr and "not found" in r.stderr, r.stderr
    lines = (tiny_orchard["autumn"] / "wheel_odometry.txt").read_text().splitlines()
    (bare / "wheel_odometry.txt").write_text("\n".join(lines[:-2]) + "\n")
    r = orchnet("detect", "--dataset", bare, "--out", out, "--odometry", "wheel")
    assert r.returncode == 2 and str(bare / "wheel_odometry.txt") in r.stderr, r.stderr
    assert f"{len(lines) - 2} wheel odometry lines for {len(lines)} sweeps" in r.stderr
    # with --database too: the wheel file's error, and neither the loops nor the database folder written
    r = orchnet("detect", "--dataset", bare, "--out", out, "--odometry", "wheel", "--database", tmp_path / "db")
    assert r.returncode == 2 and str(bare / "wheel_odometry.txt") in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() and not (tmp_path / "db").exists()


def test_detect_wheel_odometry_saves_a_map_scored_with_the_dataset_poses(tmp_path, tiny_checkpoint, tiny_orchard):
    """--database with --odometry wheel saves the dataset's poses: next season's --map run scores against them."""
    from orchnet.data import load_sequence

    # autumn's wheel odometry in a frame far from the dataset's (turned, hundreds of metres off): a map that
    # kept these poses would find no true loop for any summer query
    autumn = _dataset_copy(tiny_orchard["autumn"], tmp_path / "autumn")
    wheel = np.loadtxt(autumn / "wheel_odometry.txt")
    c, s = np.cos(-1.0), np.sin(-1.0)
    x, y = c * wheel[:, 0] - s * wheel[:, 1] - 400.0, s * wheel[:, 0] + c * wheel[:, 1] + 700.0
    np.savetxt(autumn / "wheel_odometry.txt", np.c_[x, y, wheel[:, 2] - 1.0], fmt="%.6f")
    common = ["--checkpoint", tiny_checkpoint, "--top-k", "2", "--json", "--no-progress"]
    dbs = {}
    for choice in ("wheel", "dataset"):
        dbs[choice] = tmp_path / f"db-{choice}"
        args = ["--dataset", autumn, "--out", tmp_path / f"{choice}.csv", "--database", dbs[choice]]
        r = orchnet("detect", *args, "--max-frames", "25", "--odometry", choice, *common)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["database"] == str(dbs[choice])
    saved = np.load(dbs["wheel"] / "poses.npy")
    np.testing.assert_array_equal(saved, np.load(dbs["dataset"] / "poses.npy"))
    np.testing.assert_array_equal(saved, load_sequence(autumn).poses[:25])
    # the rest of the database does not depend on the odometry either
    names = sorted(p.name for p in dbs["wheel"].iterdir())
    assert names == sorted(p.name for p in dbs["dataset"].iterdir()) and "detector.json" in names
    for name in names:
        if (dbs["wheel"] / name).is_file():
            assert (dbs["wheel"] / name).read_bytes() == (dbs["dataset"] / name).read_bytes(), name
    # next season, querying the wheel run's map: scored against the two datasets' own poses
    summer = tiny_orchard["summer"]
    out = tmp_path / "summer.csv"
    r = orchnet("detect", "--map", dbs["wheel"], "--dataset", summer, "--out", out, "--max-frames", "20", *common)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    m, q = summary["metrics"], load_sequence(summer)
    assert m is not None and summary["accepted"] == len(summary["loops"]) == 20  # no verification: every top-1
    diff = saved[None, :, :3, 3] - q.positions[:20, None]
    across = np.abs(np.einsum("qmk,qk->qm", diff, q.poses[:20, :3, 1]))
    positive = (np.linalg.norm(diff, axis=2) < m["r_th"]) & (across < q.meta["sim"]["row_spacing_m"] / 2)
    assert m["anchors"] == int(positive.any(axis=1).sum()) > 0
    assert m["true_positives"] == sum(bool(positive[lp["query"], lp["match"]]) for lp in summary["loops"])


def test_detect_cumulative_flag_reaches_the_aliasing_settings(tmp_path, tiny_checkpoint, tiny_orchard):
    """--no-cumulative / --cumulative set aliasing.cumulative_margin, which the JSON summary reports."""
    for flag, want in (("--no-cumulative", False), ("--cumulative", True)):
        out = tmp_path / f"{flag}.csv"
        args = ["--checkpoint", tiny_checkpoint, "--dataset", tiny_orchard["summer"], "--out", out, "--verify"]
        r = orchnet("detect", *args, "--max-frames", "30", "--json", "--no-progress", flag)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["aliasing"]["cumulative_margin"] is want
