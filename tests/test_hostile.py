"""What a hostile (or just unlucky) user does to the command line and to datasets; each case once failed.

Every CLI case runs the installed `orchnet` command in a subprocess, as a user would.
"""

from __future__ import annotations

import os
import signal
import socket
import stat
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from orchnet.data import load_sequence, write_native
from orchnet.errors import DataError

ORCHNET = str(Path(sys.executable).with_name("orchnet"))


def orchnet(*args: str, cwd: Path | None = None, umask: int | None = None, timeout: float = 300):
    """Run the installed orchnet command -> CompletedProcess (text stdout/stderr)."""
    pre = (lambda: os.umask(umask)) if umask is not None else None
    return subprocess.run(
        [ORCHNET, *map(str, args)], capture_output=True, text=True, cwd=cwd, preexec_fn=pre, timeout=timeout
    )


def interruptible() -> None:
    """preexec_fn of a child the test interrupts: SIGINT at its default, so the child's Python raises
    KeyboardInterrupt on it even when the suite runs as a background job (whose children start with SIGINT
    ignored, and a Python started so keeps ignoring it)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [ORCHNET, *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=interruptible,
    )


def wait_for(predicate, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    """Poll until predicate() holds; fail if the process ends first."""
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"process ended (rc {proc.returncode}) before the condition held:\n{out}\n{err}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("condition not reached in time")
        time.sleep(0.05)


def partials(folder: Path, name: str = "autumn") -> list[Path]:
    return sorted(folder.glob(f".{name}.partial-*"))


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    """The stderr of a refused command: exactly one line starting with 'error: ', no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


def small_native(path: Path, n: int = 6, seed: int = 0) -> Path:
    """A native dataset whose scan i holds points with intensity == i (so the scan order is checkable)."""
    rng = np.random.default_rng(seed)
    scans = []
    for i in range(n):
        pts = rng.normal(0.0, 5.0, (50, 4)).astype(np.float32)
        pts[:, 3] = i
        scans.append(pts)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 2.0
    return write_native(
        path, scans, poses, np.arange(n) * 0.1, np.zeros(n, dtype=np.int64), {"season": "autumn", "source": "test"}
    )


# ---------------------------------------------------------------- usage errors


@pytest.mark.parametrize(
    "args, expect",
    [
        ([], "Usage: orchnet"),
        (["--bogus"], "No such option: --bogus"),
        (["bogus"], "No such command 'bogus'"),
        (["train", "--epochs", "abc"], "Invalid value for '--epochs'"),
        (["info"], "Missing argument"),
        (["simulate", "--out", "x", "--seed", "-1"], "Invalid value for '--seed'"),
    ],
)
def test_usage_errors_print_usage_and_exit_2(args, expect, tmp_path):
    proc = orchnet(*args, cwd=tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert expect in proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and "ModuleNotFoundError" not in proc.stderr
    assert not (tmp_path / "x").exists()


def test_version_flag():
    from orchnet import __version__

    proc = orchnet("--version")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"orchnet {__version__}"


# ---------------------------------------------------------------- Ctrl-C, locks, stale partials


def test_sigint_during_simulate_exits_130_with_one_line_and_leaves_nothing(tmp_path):
    out = tmp_path / "sim"
    proc = start("simulate", "--out", out, "--preset", "quick", "--season", "autumn")
    # interrupt while scans are being cast (after the one-off JIT compile, which a signal cannot cut short)
    wait_for(lambda: any((p / "scans").is_dir() and any((p / "scans").iterdir()) for p in partials(out)), proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["interrupted"], err
    assert not (out / "autumn").exists() and not partials(out)


def test_second_job_on_same_out_exits_2_naming_the_holder(tmp_path):
    out = tmp_path / "sim"
    first = start("simulate", "--out", out, "--preset", "quick", "--season", "autumn")
    try:
        wait_for(lambda: (out / ".lock").is_file() and "pid" in (out / ".lock").read_text(), first)
        second = orchnet("simulate", "--out", out, "--preset", "tiny", "--season", "summer")
        line = one_error_line(second)
        assert f"{out}: in use by another orchnet job (pid {first.pid} on {socket.gethostname()}" in line
        assert "simulate" in line
        assert not (out / "summer").exists()
    finally:
        first.send_signal(signal.SIGINT)
        first.communicate(timeout=120)


def test_stale_partial_of_a_killed_simulate_is_removed_by_the_next_run(tmp_path):
    out = tmp_path / "sim"
    proc = start("simulate", "--out", out, "--preset", "quick", "--season", "autumn")
    wait_for(lambda: any((p / "scans").is_dir() and any((p / "scans").iterdir()) for p in partials(out)), proc)
    proc.kill()
    proc.communicate()
    left = partials(out)
    assert len(left) == 1 and f"-{proc.pid}-" in left[0].name
    # a partial of a live process (this test) must survive the cleanup
    host = f"{zlib.crc32(socket.gethostname().encode()) & 0xFFFFFFFF:08x}"
    live = out / f".autumn.partial-{os.getpid()}-{host}-keep"
    live.mkdir()
    ok = orchnet("simulate", "--out", out, "--preset", "tiny", "--season", "autumn")
    assert ok.returncode == 0, ok.stderr
    assert partials(out) == [live]
    assert len(load_sequence(out / "autumn")) > 0


def test_simulate_refuses_existing_output_and_a_file_as_out(tmp_path):
    out = tmp_path / "sim"
    assert orchnet("simulate", "--out", out, "--preset", "tiny", "--season", "autumn").returncode == 0
    before = (out / "autumn" / "poses.txt").read_bytes()
    line = one_error_line(orchnet("simulate", "--out", out, "--preset", "tiny", "--season", "autumn"))
    assert "output folder exists and is not empty (pass --overwrite" in line
    assert (out / "autumn" / "poses.txt").read_bytes() == before
    f = tmp_path / "afile"
    f.write_text("keep me")
    line = one_error_line(orchnet("simulate", "--out", f, "--preset", "tiny"))
    assert f"{f}: exists and is not a folder" in line and f.read_text() == "keep me"


@pytest.mark.parametrize("umask", [0o027])
def test_datasets_follow_the_umask(tmp_path, umask):
    out = tmp_path / "sim"
    proc = orchnet("simulate", "--out", out, "--preset", "tiny", "--season", "autumn", umask=umask)
    assert proc.returncode == 0, proc.stderr
    for d in (out / "autumn", out / "autumn" / "scans"):
        assert stat.S_IMODE(d.stat().st_mode) == 0o777 & ~umask, d
    for f in (
        out / "autumn" / "poses.txt",
        out / "autumn" / "meta.yaml",
        out / "config.yaml",
        next((out / "autumn" / "scans").iterdir()),
    ):
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask, f


# ---------------------------------------------------------------- data that silently gave wrong results


def test_unpadded_scan_names_are_ordered_by_number(tmp_path):
    ds = small_native(tmp_path / "ds", n=12)
    for f in (ds / "scans").iterdir():
        f.rename(f.with_name(f"{int(f.stem)}.bin"))  # 0.bin ... 11.bin: text order puts 10 before 2
    seq = load_sequence(ds)
    assert [int(seq.scan(i)[0, 3]) for i in range(len(seq))] == list(range(12))
    assert seq.scan_names[2] == "scans/2.bin" and seq.scan_names[10] == "scans/10.bin"


def test_two_names_for_one_scan_number_are_refused(tmp_path):
    ds = small_native(tmp_path / "ds", n=3)
    (ds / "scans" / "000001.bin").rename(ds / "scans" / "1.bin")
    (ds / "scans" / "000002.bin").rename(ds / "scans" / "01.bin")
    line = one_error_line(orchnet("info", ds))
    assert "give the same frame number" in line and "1.bin" in line and "01.bin" in line


@pytest.mark.parametrize(
    "bad, expect",
    [
        ("nan 0 0 0 0 1 0 0 0 0 1 0", "pose holds NaN or inf: expected finite numbers"),
        ("1 0 0 inf 0 1 0 0 0 0 1 0", "pose holds NaN or inf: expected finite numbers"),
        ("2 0 0 0 0 3 0 0 0 0 0 0", "rotation block is not a rotation"),
        ("1 0 0 0 0 1 0 0 0 0 -1 0", "rotation block is not a rotation"),  # a reflection: det -1
    ],
)
def test_bad_poses_are_refused_naming_file_and_line(tmp_path, bad, expect):
    ds = small_native(tmp_path / "ds", n=4)
    lines = (ds / "poses.txt").read_text().splitlines()
    lines[2] = bad
    (ds / "poses.txt").write_text("\n".join(lines) + "\n")
    line = one_error_line(orchnet("info", ds))
    assert f"{ds / 'poses.txt'}:3: " in line and expect in line


@pytest.mark.parametrize("fmt", ["kitti", "pcd", "orchard"])
def test_every_reader_checks_its_poses(tmp_path, fmt):
    from orchnet.data.kitti import write_kitti
    from orchnet.data.pcd import write_pcd_folder

    rng = np.random.default_rng(0)
    scans = [rng.normal(0, 5, (30, 4)).astype(np.float32) for _ in range(3)]
    poses = np.tile(np.eye(4), (3, 1, 1))
    d = tmp_path / fmt
    if fmt == "kitti":
        write_kitti(d, scans, poses)
        pose_file = d / "poses.txt"
    elif fmt == "pcd":
        write_pcd_folder(d, scans, poses, encoding="ascii")
        pose_file = d / "poses.txt"
    else:
        (d / "point_cloud").mkdir(parents=True)
        from orchnet.data.native import as_point_records

        for i, s in enumerate(scans):
            as_point_records(s).tofile(d / "point_cloud" / f"{i}.bin")
        pose_file = d / "positions.txt"
        pose_file.write_text("0 0 0\n1 0 0\n2 nan 0\n")
    if fmt != "orchard":
        text = pose_file.read_text().splitlines()
        text[2] = "1 0 0 0 0 1 0 0 0 0 1 nan"
        pose_file.write_text("\n".join(text) + "\n")
    with pytest.raises(DataError, match=rf"{pose_file.name}:3: pose holds NaN or inf"):
        load_sequence(d)


def test_kitti_calib_with_singular_tr_is_refused(tmp_path):
    from orchnet.data.kitti import write_kitti

    rng = np.random.default_rng(0)
    d = write_kitti(
        tmp_path / "seq",
        [rng.normal(0, 5, (30, 4)).astype(np.float32) for _ in range(2)],
        np.tile(np.eye(4), (2, 1, 1)),
    )
    (d / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 0 0 0 0 0 0 0 0 0 0 0 0\n")
    line = one_error_line(orchnet("info", d))
    assert f"{d / 'calib.txt'}:2 (Tr, LiDAR->camera): rotation block is not a rotation" in line


# ---------------------------------------------------------------- orchnet info checks scans


@pytest.mark.parametrize("damage", ["truncate", "empty"])
def test_info_reports_the_first_broken_scan(tmp_path, damage):
    ds = small_native(tmp_path / "ds", n=5)
    bad = ds / "scans" / "000003.bin"
    bad.write_bytes(bad.read_bytes()[:-7] if damage == "truncate" else b"")
    line = one_error_line(orchnet("info", ds))
    assert line.startswith(f"error: {bad}: ")
    assert ("truncated" in line) if damage == "truncate" else ("empty scan" in line)
    quick = orchnet("info", ds, "--quick")
    assert quick.returncode == 0 and "estimated, scans not checked" in quick.stdout


def test_info_counts_points_exactly(tmp_path):
    import json

    ds = small_native(tmp_path / "ds", n=5)
    proc = orchnet("info", ds, "--json")
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)
    assert stats["points_per_frame_mean"] == 50.0 and stats["scans_checked"] == 5 and not stats["points_estimated"]


def _pcd_folder(tmp_path: Path, encoding: str = "ascii") -> Path:
    from orchnet.data.pcd import write_pcd_folder

    rng = np.random.default_rng(0)
    return write_pcd_folder(
        tmp_path / "p",
        [rng.normal(0, 5, (20, 4)).astype(np.float32) for _ in range(3)],
        np.tile(np.eye(4), (3, 1, 1)),
        encoding=encoding,
    )


@pytest.mark.parametrize(
    "old, new, expect",
    [
        ("POINTS 20", "POINTS abc", "PCD header POINTS 'abc': expected whole numbers"),
        (
            "TYPE F F F F U F",
            "TYPE F F F Q U F",
            "PCD field intensity: TYPE 'Q': expected F (float), U (unsigned) or I (signed)",
        ),
        ("POINTS 20", "POINTS 25", "PCD header POINTS 25: expected WIDTH x HEIGHT = 20"),
    ],
)
def test_broken_pcd_headers_are_one_line_errors(tmp_path, old, new, expect):
    d = _pcd_folder(tmp_path)
    f = d / "000001.pcd"
    f.write_text(f.read_text().replace(old, new))
    line = one_error_line(orchnet("info", d))
    assert line == f"error: {f}: {expect}"
    with pytest.raises(DataError, match="PCD"):
        load_sequence(d).scan(1)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_info_finds_truncated_pcd(tmp_path, encoding):
    d = _pcd_folder(tmp_path, encoding)
    f = d / "000002.pcd"
    f.write_bytes(f.read_bytes()[: f.stat().st_size * 2 // 3])
    line = one_error_line(orchnet("info", d))
    assert line.startswith(f"error: {f}: ") and "truncated" in line


# ---------------------------------------------------------------- ground-truth settings travel with the data


def test_simulated_dataset_records_resolved_gt_and_info_uses_it(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump({"gt": {"r_th": 7.5, "window": 25}, "sim": {"rows": 2}}))
    out = tmp_path / "sim"
    proc = orchnet("simulate", "--out", out, "--preset", "tiny", "--season", "autumn", "--config", cfg)
    assert proc.returncode == 0, proc.stderr
    meta = yaml.safe_load((out / "autumn" / "meta.yaml").read_text())
    assert meta["gt"] == {"r_th": 7.5, "window": 25, "warmup": 0}
    info = orchnet("info", out / "autumn", "--json")
    assert info.returncode == 0, info.stderr
    import json

    from orchnet.groundtruth import loop_ground_truth

    stats = json.loads(info.stdout)
    seq = load_sequence(out / "autumn")
    want = loop_ground_truth(seq.positions, seq.rows, r_th=7.5, window=25)
    assert (stats["r_th"], stats["window"], stats["anchors"]) == (7.5, 25, len(want.anchors)) and len(want) > 0


# ---------------------------------------------------------------- vague or wrong messages


@pytest.mark.parametrize(
    "flags, expect",
    [
        (["--r-th", "nan"], "r_th=nan: expected a finite loop radius > 0 metres"),
        (["--r-th", "-1"], "r_th=-1.0: expected a finite loop radius > 0 metres"),
        (["--window", "-3"], "window=-3: expected a whole number of frames >= 0"),
    ],
)
def test_bad_gt_parameters_name_the_parameter(tmp_path, flags, expect):
    ds = small_native(tmp_path / "ds")
    assert expect in one_error_line(orchnet("info", ds, *flags))


def test_bogus_preset_inside_a_yaml_file_is_refused(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("preset: bogus\n")
    line = one_error_line(orchnet("simulate", "--out", tmp_path / "o", "--config", cfg))
    assert f"{cfg}: config key 'preset'" in line and "'tiny', 'quick' or 'paper'" in line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["run[red]x", "data[/bold]y"])
def test_paths_with_rich_markup_print_as_typed(tmp_path, name):
    missing = orchnet("info", name, cwd=tmp_path)
    assert one_error_line(missing) == f"error: {name}: dataset folder not found"
    small_native(tmp_path / name)
    proc = orchnet("info", name, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"{name} (native)" in proc.stdout and "path length [m]" in proc.stdout


def test_nan_points_warning_is_one_plain_line(tmp_path):
    ds = small_native(tmp_path / "ds", n=6)
    scan = np.fromfile(ds / "scans" / "000001.bin", dtype=np.uint8)
    scan[:4] = np.frombuffer(np.float32(np.nan).tobytes(), dtype=np.uint8)  # x of the first point
    scan.tofile(ds / "scans" / "000001.bin")
    proc = orchnet("eval-scancontext", "--dataset", ds, "--r-th", "20", "--window", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines == [
        f"warning: {ds / 'scans' / '000001.bin'}: dropped 1 NaN/inf points (frame 1); further drops "
        "in this sequence are counted in ScanSequence.nonfinite_dropped"
    ], lines


# ---------------------------------------------------------------- training, evaluation and export (phase 2)


def test_sigint_during_train_names_the_resume_command_and_locks_the_run(tiny_orchard, tmp_path):
    run = tmp_path / "run"
    proc = start(
        "train",
        "--dataset",
        tiny_orchard["autumn"],
        "--out",
        run,
        "--preset",
        "tiny",
        "--epochs",
        "50",
        "--no-progress",
    )
    try:
        wait_for(lambda: (run / "last.pt").is_file(), proc, timeout=300)
        second = orchnet(
            "train",
            "--dataset",
            tiny_orchard["autumn"],
            "--out",
            run,
            "--preset",
            "tiny",
            "--overwrite",
            "--no-progress",
        )
        line = one_error_line(second)
        assert f"{run}: in use by another orchnet job (pid {proc.pid} " in line and "train" in line
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == f"interrupted; resume with orchnet train --resume {run}"
    assert not (run / "train_summary.json").exists()


def test_resuming_a_finished_run_leaves_it_alone(run_copy):
    before = {p.name: p.read_bytes() for p in run_copy.iterdir() if p.is_file()}
    proc = orchnet("train", "--resume", run_copy)
    assert proc.returncode == 0, proc.stderr
    assert "the run is complete (2 steps" in proc.stdout
    assert {p.name: p.read_bytes() for p in run_copy.iterdir() if p.is_file()} == before


def test_resume_refuses_another_dataset_and_fixed_settings(run_copy, tiny_orchard):
    line = one_error_line(orchnet("train", "--resume", run_copy, "--dataset", tiny_orchard["summer"]))
    assert f"--dataset {tiny_orchard['summer']}: {run_copy} was trained on {tiny_orchard['autumn']}" in line
    line = one_error_line(orchnet("train", "--resume", run_copy, "--backbone", "resnet50", "--seed", "3"))
    assert "--backbone, --seed cannot change a run" in line
    line = one_error_line(orchnet("train", "--resume", run_copy, "--max-steps", "1"))
    assert "has already trained 2 steps" in line


def test_resume_honours_a_longer_run_and_summarises_the_whole_run(run_copy):
    import json

    first = json.loads((run_copy / "train_summary.json").read_text())
    proc = orchnet("train", "--resume", run_copy, "--max-steps", "3", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((run_copy / "train_summary.json").read_text())
    assert (summary["steps"], summary["resumed_from"], summary["complete"]) == (3, 2, True)
    assert summary["first_loss"] == first["first_loss"] and summary["seconds"] >= first["seconds"]
    assert f"loss {first['first_loss']} -> " in proc.stdout and "(resumed at step 2)" in proc.stdout
    rows = (run_copy / "metrics.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == [1, 2, 3]


def test_train_validates_names_and_seed_before_any_work(tiny_orchard, tmp_path):
    run = tmp_path / "run"
    line = one_error_line(orchnet("train", "--dataset", tiny_orchard["autumn"], "--out", run, "--backbone", "foo"))
    assert "unknown backbone 'foo'" in line and not run.exists()
    proc = orchnet("train", "--dataset", tiny_orchard["autumn"], "--out", run, "--seed", "-1")
    assert proc.returncode == 2 and "Invalid value for '--seed'" in proc.stderr and not run.exists()
    run.mkdir()
    (run / "notes.txt").write_text("mine")
    line = one_error_line(orchnet("train", "--dataset", tiny_orchard["autumn"], "--out", run))
    assert "output folder exists and is not empty (pass --overwrite" in line
    assert (run / "notes.txt").read_text() == "mine"


def test_training_cache_key_follows_the_scans_and_the_preprocessing(tiny_orchard, tmp_path, monkeypatch):
    import shutil

    from orchnet.config import load_config
    from orchnet.train import data as train_data

    ds = Path(shutil.copytree(tiny_orchard["autumn"], tmp_path / "ds"))
    cfg = load_config("tiny").model
    key = train_data.cache_key(load_sequence(ds), cfg)
    scan = ds / "scans" / "000007.bin"
    rec = np.fromfile(scan, dtype=np.uint8)
    rec[:4] = np.frombuffer(np.float32(1.25).tobytes(), dtype=np.uint8)  # same size, new content
    rec.tofile(scan)
    os.utime(scan, ns=(scan.stat().st_atime_ns, scan.stat().st_mtime_ns + 10**9))
    changed = train_data.cache_key(load_sequence(ds), cfg)
    assert changed != key
    assert train_data.cache_key(load_sequence(ds), cfg.model_copy(update={"crop_m": 10.0})) != changed
    monkeypatch.setattr(train_data, "CACHE_VERSION", train_data.CACHE_VERSION + 1)
    assert train_data.cache_key(load_sequence(ds), cfg) != changed


def test_eval_and_scancontext_flags_are_one_line_errors(run_copy, tiny_orchard):
    proc = orchnet("eval", "--checkpoint", run_copy, "--dataset", tiny_orchard["autumn"], "--batch-size", "0")
    assert proc.returncode == 2 and "Invalid value for '--batch-size'" in proc.stderr
    ds = tiny_orchard["autumn"]
    assert "eval.scancontext.max_radius' = -1.0: Input should be greater than 0" in one_error_line(
        orchnet("eval-scancontext", "--dataset", ds, "--max-radius", "-1")
    )
    assert "eval.scancontext.candidates' = 0: Input should be greater than or equal to 1" in one_error_line(
        orchnet("eval-scancontext", "--dataset", ds, "--candidates", "0")
    )
    line = one_error_line(orchnet("eval-scancontext", "--dataset", ds, "--window", "100000"))
    assert line.startswith(f"error: {ds}: no loop anchors with r_th=") and "window=100000 frames" in line


def test_eval_uses_the_gt_settings_recorded_with_the_dataset(tmp_path):
    import json

    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump({"gt": {"window": 25}}))
    out = tmp_path / "sim"
    assert orchnet("simulate", "--out", out, "--preset", "tiny", "--season", "autumn", "--config", cfg).returncode == 0
    proc = orchnet("eval-scancontext", "--dataset", out / "autumn", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["meta"]["gt"]["window"] == 25


def test_eval_descriptors_out_refuses_an_existing_report(tiny_orchard, tmp_path):
    n = len(load_sequence(tiny_orchard["autumn"]))
    desc = tmp_path / "d.npy"
    np.save(desc, np.random.default_rng(0).normal(size=(n, 8)).astype(np.float32))
    out = tmp_path / "rep"
    args = ["eval-descriptors", "--descriptors", desc, "--dataset", tiny_orchard["autumn"], "--out", out]
    assert orchnet(*args).returncode == 0
    before = (out / "metrics.json").read_bytes()
    assert "output folder exists and is not empty (pass --overwrite" in one_error_line(orchnet(*args))
    assert (out / "metrics.json").read_bytes() == before
    assert orchnet(*args, "--overwrite").returncode == 0
    text = tmp_path / "t.npy"
    text.write_text("1 2 3\n")
    line = one_error_line(orchnet("eval-descriptors", "--descriptors", text, "--dataset", tiny_orchard["autumn"]))
    assert "not a .npy file (no NUMPY header" in line and "pickled" not in line


def test_export_onnx_output_paths(run_copy, tmp_path):
    folder = tmp_path / "models"
    folder.mkdir()
    line = one_error_line(orchnet("export-onnx", "--checkpoint", run_copy, "--out", folder, "--no-check"))
    assert line == f"error: {folder}: is a folder: --out expects the path of a file to write"
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    line = one_error_line(orchnet("export-onnx", "--checkpoint", run_copy, "--out", blocker / "m.onnx", "--no-check"))
    assert "a file of that name is in the way" in line


def test_checkpoint_refusals_are_whole_sentences(run_copy, tiny_orchard, tmp_path):
    import torch

    evil = tmp_path / "evil.pt"
    torch.save({"format": "orchnet-checkpoint", "x": os.system}, evil)
    line = one_error_line(orchnet("eval", "--checkpoint", evil, "--dataset", tiny_orchard["autumn"]))
    assert line.startswith(f"error: {evil}: refused to load: it references ") and "system" in line
    assert line.endswith("an orchnet checkpoint holds only tensors and plain values")
    state = torch.load(run_copy / "best.pt", weights_only=True)
    state["model_state"] = {k: (v[:1] if v.ndim else v) for k, v in list(state["model_state"].items())[:-1]}
    state["model_state"]["extra.weight"] = torch.zeros(1)
    bad = tmp_path / "bad.pt"
    torch.save(state, bad)
    line = one_error_line(orchnet("eval", "--checkpoint", bad, "--dataset", tiny_orchard["autumn"]))
    assert "weights do not fit the stored model config" in line
    assert "1 tensors missing" in line and "1 unexpected tensors (extra.weight)" in line and "of another shape" in line
