"""The kiss-icp worker's parts: the compact sweep decoder, its settings, and the speed benchmark's setting errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orchnet.errors import DataError

REPO = Path(__file__).resolve().parents[1]


def _scans(rng, n=3, m=500):
    """n POINT_RECORD-like scans: points within +-40 m, times over a 0.1 s sweep; the last one's times all equal."""
    from orchnet.data.records import POINT_RECORD

    out = []
    for k in range(n):
        rec = np.zeros(m + 37 * k, dtype=POINT_RECORD)
        for axis in ("x", "y", "z"):
            rec[axis] = rng.uniform(-40, 40, len(rec))
        rec["intensity"] = rng.uniform(0, 255, len(rec))
        rec["ring"] = rng.integers(0, 32, len(rec))
        rec["time"] = rng.uniform(0.0, 0.0999, len(rec)) if k < n - 1 else 0.05
        out.append(rec)
    return out


def _write(path, scans, compact):
    from orchnet.data.native import NativeWriter, ScanEncoding

    enc = ScanEncoding.for_sensor(100.0, 0.1) if compact else None
    n = len(scans)
    poses = np.tile(np.eye(4), (n, 1, 1))
    with NativeWriter(path, encoding=enc) as w:
        for i, s in enumerate(scans):
            w.write_scan(i, s)
        w.finish(poses, np.arange(n) * 0.1, np.zeros(n, dtype=np.int64), {"scan_rate_hz": 10.0})
    return path


def _expected(fields, use_time, period=0.1):
    """kiss-icp's input computed from the general reader's fields, independently of orchnet.slam.stream."""
    pts = np.column_stack([fields["x"], fields["y"], fields["z"]]).astype(np.float64)
    if not use_time:
        return pts, np.zeros(0)
    t = fields["time"].astype(np.float64)
    if t.max() == t.min():
        return pts, np.full(len(pts), 0.5)
    return pts, np.clip((t - t.min()) / period, 0.0, 1.0)


@pytest.mark.parametrize("compact", [True, False])
@pytest.mark.parametrize("deskew", [True, False])
def test_sweep_frames_give_the_general_readers_points(tmp_path, rng, compact, deskew):
    from orchnet.data import load_sequence
    from orchnet.slam.stream import SweepFrames

    ds = _write(tmp_path / "ds", _scans(rng), compact)
    seq = load_sequence(ds, frames="all")
    frames = SweepFrames(seq, deskew)
    assert (frames._compact is not None) == compact and frames.use_time == deskew
    for i in range(len(seq)):
        pts, times = frames(i)
        want_pts, want_t = _expected(seq.scan_fields(i), deskew)
        assert pts.dtype == np.float64 and pts.shape == want_pts.shape and pts.flags.c_contiguous
        np.testing.assert_array_equal(pts, want_pts)  # bit for bit: kiss-icp sees the same numbers
        np.testing.assert_array_equal(times, want_t)
    if compact:  # the fixed-point values themselves: integer steps of the encoding's xyz step
        raw = np.fromfile(ds / "scans" / "000000.bin", dtype=[("x", "<i2"), ("y", "<i2"), ("z", "<i2"), ("r", "V4")])
        np.testing.assert_allclose(frames(0)[0][:, 0], raw["x"] * 0.004, rtol=1e-6, atol=1e-6)
    with pytest.raises(IndexError):
        frames(len(seq))


def test_sweep_frames_without_times_and_with_bad_files(tmp_path, rng):
    from orchnet.data import load_sequence
    from orchnet.slam.stream import SweepFrames

    scans = _scans(rng, n=2)
    for s in scans:
        s["time"] = 0.0  # a sensor without point times: no deskew even when asked for
    seq = load_sequence(_write(tmp_path / "flat", scans, True), frames="all")
    assert not SweepFrames(seq, True).use_time and len(SweepFrames(seq, True)(1)[1]) == 0
    ds = _write(tmp_path / "ds", _scans(rng), True)
    frames = SweepFrames(load_sequence(ds, frames="all"), True)
    bad = ds / "scans" / "000001.bin"
    bad.write_bytes(bad.read_bytes()[:-3])
    with pytest.raises(DataError, match="000001.bin"):
        frames(1)
    bad.write_bytes(b"")
    with pytest.raises(DataError, match="000001.bin.*empty"):
        frames(1)


def test_kiss_settings_cover_every_kiss_setting_and_reach_kiss_icp():
    pytest.importorskip("kiss_icp")
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.stream import KISS_FIELDS, kiss_config, kiss_settings

    kiss = {f for f in SlamConfig.model_fields if f.startswith("kiss_") and "sigma" not in f} - {"kiss_threads"}
    assert set(KISS_FIELDS.values()) == kiss
    cfg = SlamConfig(
        kiss_max_points_per_voxel=7, kiss_convergence=1e-3, kiss_initial_threshold_m=1.5, kiss_min_motion_m=0.2
    )
    k = kiss_config(kiss_settings(cfg), use_time=True, threads=1)
    assert (k.mapping.max_points_per_voxel, k.registration.convergence_criterion) == (7, 1e-3)
    assert (k.adaptive_threshold.initial_threshold, k.adaptive_threshold.min_motion_th) == (1.5, 0.2)
    assert (k.data.max_range, k.mapping.voxel_size, k.registration.max_num_iterations) == (30.0, 1.0, 50)
    # a caller that sends only the older keys (a cached settings dict) gets the defaults for the rest
    old = kiss_config({"voxel_size": 1.2}, use_time=False, threads=2)
    assert old.mapping.max_points_per_voxel == SlamConfig().kiss_max_points_per_voxel and not old.data.deskew


@pytest.mark.parametrize(
    ("script", "setting"),
    [
        ("slam_speed.py", "kiss_max_points_per_voxel=0"),
        ("slam_speed.py", "kiss_min_motion_m=-1"),
        ("slam_speed.py", "kiss_voxel=1"),
        ("kiss_profile.py", "kiss_convergence=0"),
        ("slam_speed.py --baseline", "kiss_grid_icp=maybe"),
    ],
)
def test_speed_benchmarks_refuse_bad_settings_in_one_line(tmp_path, script, setting):
    script, _, flag = script.partition(" ")
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / script), str(tmp_path), flag or "--set", setting],
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert setting.split("=")[0] in lines[0] and lines[0].startswith(f"error: {flag or '--set'} ")
