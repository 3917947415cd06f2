"""`orchnet detect --odometry`: which poses the detector gets (detect_poses), checked against the files by hand."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from orchnet.commands.loops import _detect, detect_poses, planar_poses
from orchnet.data import load_sequence
from orchnet.errors import ConfigError, DataError

#: the place frames of the copy below: every third sweep from sweep 1 (sweeps 0, 2, 3, ... are odometry only)
PLACE = np.arange(1, 319, 3)


def copy_dataset(src: Path, dst: Path) -> Path:
    """A copy of a native dataset (text files copied, scans/ linked) that a test may change."""
    dst.mkdir()
    for f in src.iterdir():
        if f.name == "scans":
            (dst / "scans").symlink_to(f.resolve(), target_is_directory=True)
        else:
            shutil.copy(f, dst / f.name)
    return dst


@pytest.fixture
def placed(tiny_orchard, tmp_path) -> Path:
    """tiny autumn with a place_frames.txt: the sequence loads PLACE, the wheel file still has a line per sweep."""
    data = copy_dataset(tiny_orchard["autumn"], tmp_path / "placed")
    assert len((data / "timestamps.txt").read_text().split()) == 319  # the tiny preset's sweeps
    (data / "place_frames.txt").write_text("".join(f"{i}\n" for i in PLACE))
    return data


def hand_poses(rows: np.ndarray) -> np.ndarray:
    """4x4 planar poses of x, y, yaw rows, one matrix written out at a time."""
    out = []
    for x, y, yaw in rows:
        c, s = np.cos(yaw), np.sin(yaw)
        out.append([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    return np.array(out)


def test_planar_poses_are_rigid_and_match_the_rows():
    rows = np.array([[1.5, -2.0, 0.0], [0.0, 3.0, np.pi / 2], [-4.0, 0.25, -2.5]])
    got = planar_poses(rows)
    np.testing.assert_allclose(got, hand_poses(rows), atol=1e-12)
    # the sensor's x axis points along the yaw: (cos, sin, 0)
    np.testing.assert_allclose(got[1, :3, 0], [0.0, 1.0, 0.0], atol=1e-12)
    assert planar_poses(np.zeros((0, 3))).shape == (0, 4, 4)


def test_wheel_poses_are_each_frames_own_sweep(placed):
    seq = load_sequence(placed)
    assert len(seq) == len(PLACE)
    # row k of timestamps.txt is sweep k: the loaded frames are the place frames' sweeps
    stamps = np.loadtxt(placed / "timestamps.txt")
    np.testing.assert_array_equal(seq.timestamps, stamps[PLACE])
    wheel = np.loadtxt(placed / "wheel_odometry.txt")
    got = detect_poses(seq, "wheel")
    assert got.shape == (len(PLACE), 4, 4) and got.dtype == np.float64
    np.testing.assert_allclose(got, hand_poses(wheel[PLACE]), rtol=0, atol=1e-9 * max(1.0, np.abs(wheel).max()))
    # not the dataset's poses: z = 0 and the dead-reckoned track drifts off the GNSS one
    dataset = detect_poses(seq, "dataset")
    np.testing.assert_array_equal(dataset, seq.poses)
    assert np.abs(dataset[:, 2, 3]).min() > 0.1 and np.all(got[:, 2, 3] == 0)
    assert np.linalg.norm(got[:, :2, 3] - dataset[:, :2, 3], axis=1).max() > 0.01
    assert detect_poses(seq, "none") is None
    with pytest.raises(ConfigError, match="--odometry bogus"):
        detect_poses(seq, "bogus")


def test_wheel_file_missing_or_short_names_the_file(placed):
    lines = (placed / "wheel_odometry.txt").read_text().splitlines()
    (placed / "wheel_odometry.txt").write_text("\n".join(lines[:-1]) + "\n")
    seq = load_sequence(placed)
    with pytest.raises(DataError, match=r"wheel_odometry\.txt: 318 wheel odometry lines for 319 sweeps"):
        detect_poses(seq, "wheel")
    (placed / "wheel_odometry.txt").unlink()
    with pytest.raises(DataError, match=r"wheel_odometry\.txt: wheel odometry not found"):
        detect_poses(seq, "wheel")
    assert detect_poses(seq, "dataset") is seq.poses  # the other choices do not need the file


def test_detect_gives_the_chosen_poses_to_add(placed, tiny_checkpoint, tmp_path, monkeypatch):
    """The poses the command hands LoopDetector.add, recorded there, for each choice."""
    from orchnet.loops.detector import LoopDetector

    seen: list = []
    original = LoopDetector.add

    def recording_add(self, points, pose=None, timestamp=None, mode="insert"):
        seen.append(None if pose is None else np.array(pose))
        return original(self, points, pose=pose, timestamp=timestamp, mode=mode)

    monkeypatch.setattr(LoopDetector, "add", recording_add)
    seq = load_sequence(placed)
    wheel = hand_poses(np.loadtxt(placed / "wheel_odometry.txt")[PLACE[:6]])
    expected = {"dataset": seq.poses[:6], "wheel": wheel, "none": [None] * 6}
    for choice, want in expected.items():
        seen.clear()
        out = tmp_path / f"{choice}.csv"
        args = (placed, out, tiny_checkpoint, False, None, 2, "exact", (None, None, None), None, False, 6, "auto")
        summary = _detect(*args, True, False, odometry=choice)
        assert summary["odometry"] == choice and summary["frames"] == 6 and out.is_file()
        assert len(seen) == 6
        for got, w in zip(seen, want):
            if w is None:
                assert got is None
            else:
                np.testing.assert_allclose(got, w, rtol=0, atol=1e-9 * max(1.0, np.abs(w).max()))


def test_database_keeps_the_dataset_poses_whatever_the_odometry(placed, tiny_checkpoint, tmp_path):
    """--database with wheel or no odometry saves seq.poses of the streamed frames, as --odometry dataset does."""
    seq = load_sequence(placed)
    dbs = {}
    for choice in ("dataset", "wheel", "none"):
        dbs[choice] = tmp_path / f"db-{choice}"
        out = tmp_path / f"{choice}.csv"
        args = (
            placed,
            out,
            tiny_checkpoint,
            False,
            None,
            2,
            "exact",
            (None, None, None),
            dbs[choice],
            False,
            6,
            "auto",
        )
        summary = _detect(*args, True, False, odometry=choice)
        assert summary["database"] == str(dbs[choice]) and summary["frames"] == 6
    for choice, db in dbs.items():
        saved = np.load(db / "poses.npy")
        assert saved.dtype == np.float64
        np.testing.assert_array_equal(saved, seq.poses[:6])
        # nothing else differs from the --odometry dataset database
        for f in db.iterdir():
            if f.is_file():
                assert f.read_bytes() == (dbs["dataset"] / f.name).read_bytes(), (choice, f.name)


def test_database_with_odometry_refused_without_finite_dataset_poses(
    placed, tiny_checkpoint, tmp_path, monkeypatch, capsys
):
    """A frame without a finite dataset pose: --database with --odometry wheel is one error line, nothing written."""
    import orchnet.data
    from orchnet.cli import main

    original = orchnet.data.load_sequence

    def nan_pose(*args, **kwargs):
        seq = original(*args, **kwargs)
        seq.poses = seq.poses.copy()
        seq.poses[4, 0, 3] = np.nan
        return seq

    monkeypatch.setattr(orchnet.data, "load_sequence", nan_pose)
    db, out = tmp_path / "db", tmp_path / "l.csv"
    for choice in ("wheel", "none"):
        cmd = ["detect", "--dataset", str(placed), "--out", str(out), "--checkpoint", str(tiny_checkpoint)]
        with pytest.raises(SystemExit) as exit_:
            main([*cmd, "--max-frames", "6", "--odometry", choice, "--database", str(db), "--no-progress"])
        assert exit_.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: --database with --odometry {choice}: {placed}: frame 4 has no finite pose")
        assert len(err.strip().splitlines()) == 1
        assert not db.exists() and not out.exists()
    # frames past --max-frames do not count; and --odometry dataset saves the frame without a pose as NaN
    main(
        [
            "detect",
            "--dataset",
            str(placed),
            "--out",
            str(out),
            "--checkpoint",
            str(tiny_checkpoint),
            "--max-frames",
            "4",
        ]
        + ["--odometry", "wheel", "--database", str(db), "--no-progress"]
    )
    np.testing.assert_array_equal(np.load(db / "poses.npy"), original(placed).poses[:4])
    main(
        ["detect", "--dataset", str(placed), "--out", str(tmp_path / "d.csv"), "--checkpoint", str(tiny_checkpoint)]
        + ["--max-frames", "6", "--database", str(tmp_path / "db-d"), "--no-progress"]
    )
    saved = np.load(tmp_path / "db-d" / "poses.npy")
    assert np.isnan(saved[4]).all() and np.isfinite(np.delete(saved, 4, axis=0)).all()


def test_pose_drift_follows_the_streamed_poses_through_the_cli(placed, tiny_checkpoint, tmp_path):
    """GNSS poses (a simulated run) get no drift, wheel odometry the default; --pose-drift overrides; bad: exit 2."""
    import json
    import subprocess
    import sys

    from orchnet.loops.aliasing import AliasingSettings

    exe = Path(sys.executable).parent / "orchnet"

    def detect(*extra: str, data: Path = placed) -> subprocess.CompletedProcess:
        out = tmp_path / f"loops-{len(list(tmp_path.iterdir()))}.csv"
        args = ["detect", "--checkpoint", tiny_checkpoint, "--dataset", data, "--out", out, "--verify"]
        return subprocess.run(
            [str(exe), *map(str, args), "--max-frames", "3", "--json", "--no-progress", *extra],
            capture_output=True,
            text=True,
        )

    def drift(*extra: str, data: Path = placed) -> float:
        r = detect(*extra, data=data)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)["aliasing"]["odometry_drift"]

    default = AliasingSettings().odometry_drift
    assert default > 0
    assert drift() == 0.0  # the simulated run's poses are RTK fixes
    assert drift("--odometry", "wheel") == default
    assert drift("--pose-drift", "0.01") == 0.01
    # saving a database: the JSON reports the drift this run used (the database keeps the default)
    assert drift("--database", str(tmp_path / "db")) == 0.0
    saved = json.loads((tmp_path / "db" / "detector.json").read_text())["aliasing"]["odometry_drift"]
    assert saved == default
    # the same run, its meta.yaml no longer saying where the poses come from
    other = copy_dataset(placed, tmp_path / "unknown")
    meta = (other / "meta.yaml").read_text().replace("source: orchnet-sim", "source: elsewhere")
    (other / "meta.yaml").write_text(meta)
    assert drift(data=other) == default
    (other / "meta.yaml").write_text(meta + "pose_source: gnss\n")
    assert drift(data=other) == 0.0
    for bad in ("-0.1", "nan", "2"):
        r = detect("--pose-drift", bad)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("error: --pose-drift"), r.stderr
