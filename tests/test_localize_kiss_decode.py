"""run_kiss decodes the sweeps as SLAM's kiss-icp worker does: the same poses, bit for bit, as before and as SLAM."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("kiss_icp")

N = 8


@pytest.fixture(autouse=True)
def _no_pose_cache(monkeypatch):
    monkeypatch.delenv("ORCHNET_KISS_CACHE", raising=False)  # every run computes its poses


def _settings(deskew: bool) -> dict:
    from orchnet.settings.slam import SlamConfig

    cfg = SlamConfig(kiss_deskew=deskew)
    return {
        "max_range": cfg.kiss_max_range,
        "min_range": cfg.kiss_min_range,
        "voxel_size": cfg.kiss_voxel_size,
        "max_iterations": cfg.kiss_max_iterations,
        "deskew": cfg.kiss_deskew,
        "ground_voxel": cfg.kiss_ground_voxel_m,
    }


def _poses_through_scan_fields(seq, n: int, settings: dict) -> np.ndarray:
    """kiss-icp fed from the general reader (ScanSequence.scan_fields), the sweep times computed here."""
    from orchnet.slam.stream import make_kiss

    period = 1.0 / float(seq.meta.get("scan_rate_hz", 10.0) or 10.0)
    t0 = seq.scan_fields(0)["time"].astype(np.float64)
    use_time = settings["deskew"] and t0.max() > t0.min()
    odom = make_kiss(settings, use_time, threads=1)
    out = np.empty((n, 4, 4))
    for i in range(n):
        f = seq.scan_fields(i)
        pts = np.column_stack([f["x"], f["y"], f["z"]]).astype(np.float64)
        times = np.zeros(0)
        if use_time:
            t = f["time"].astype(np.float64)
            times = np.full(len(pts), 0.5) if t.max() == t.min() else np.clip((t - t.min()) / period, 0.0, 1.0)
        odom.register_frame(pts, times)
        out[i] = odom.last_pose
    return out


def _run(seq, deskew: bool, sweep_start: bool = False) -> np.ndarray:
    """run_kiss's poses: kiss-icp's own (at each sweep's last point) unless sweep_start."""
    from orchnet.localize.odometry import run_kiss

    return run_kiss(seq, **_settings(deskew), stop=N, sweep_start=sweep_start)


@pytest.mark.parametrize("deskew", [True, False])
def test_run_kiss_gives_the_general_readers_poses_bit_for_bit(tiny_orchard, deskew):
    from orchnet.data import load_sequence
    from orchnet.slam.stream import SweepFrames

    seq = load_sequence(tiny_orchard["autumn"], frames="all")
    assert SweepFrames(seq, deskew)._compact is not None  # the simulator's compact records: the direct decoder
    got = _run(seq, deskew)
    assert got.shape == (N, 4, 4) and np.linalg.norm(got[-1, :3, 3]) > 0.5  # the sensor moved
    np.testing.assert_array_equal(got, _poses_through_scan_fields(seq, N, _settings(deskew)))


def test_run_kiss_on_full_records_gives_the_same_poses(tiny_orchard, tmp_path):
    """A dataset of full float records (no compact encoding) goes through scan_fields: the same poses."""
    from orchnet.data import load_sequence
    from orchnet.data.native import NativeWriter
    from orchnet.slam.stream import SweepFrames

    src = load_sequence(tiny_orchard["autumn"], frames="all")
    with NativeWriter(tmp_path / "full") as w:
        for i in range(N):
            w.write_scan(i, src.scan_fields(i))
        w.finish(src.poses[:N], np.arange(N) * 0.1, np.zeros(N, dtype=np.int64), {"scan_rate_hz": 10.0})
    seq = load_sequence(tmp_path / "full", frames="all")
    assert SweepFrames(seq, True)._compact is None
    got = _run(seq, True)
    np.testing.assert_array_equal(got, _poses_through_scan_fields(seq, N, _settings(True)))
    # float records of the compact values: the compact dataset's poses too
    np.testing.assert_array_equal(got, _run(src, True))


class _Pipe:
    """The worker's end of its pipe, kept in a list (the worker's body runs in this process)."""

    def __init__(self) -> None:
        self.sent: list = []

    def send(self, msg) -> None:
        self.sent.append(msg)

    def close(self) -> None:
        pass


def test_run_kiss_equals_the_slam_workers_poses_exactly(tiny_orchard):
    """SLAM's kiss-icp worker body (slam.stream._worker, one thread, no wheel odometry) gives run_kiss's poses."""
    from orchnet.data import load_sequence
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.run import kiss_settings
    from orchnet.slam.stream import _worker

    ds = tiny_orchard["autumn"]
    pipe = _Pipe()
    _worker(pipe, str(ds), N, kiss_settings(SlamConfig()), None, 1)
    assert pipe.sent[-1][0] == "done", pipe.sent[-1]
    streamed = np.concatenate([m[2] for m in pipe.sent if m[0] == "poses"])
    assert [m[1] for m in pipe.sent if m[0] == "poses"] == list(range(0, N, 16))
    seq = load_sequence(ds, frames="all")
    np.testing.assert_array_equal(_run(seq, SlamConfig().kiss_deskew, sweep_start=True), streamed)
    # sweep_start=False: kiss-icp's own poses, as run_kiss gives them
    pipe = _Pipe()
    _worker(pipe, str(ds), N, kiss_settings(SlamConfig()), None, 1, False)
    own = np.concatenate([m[2] for m in pipe.sent if m[0] == "poses"])
    np.testing.assert_array_equal(_run(seq, SlamConfig().kiss_deskew), own)


def test_run_kiss_with_the_wheel_prior_equals_the_slam_workers_kiss_wheel_poses(tiny_orchard):
    """`localize --odometry kiss+wheel` and `slam --odometry kiss+wheel` guide kiss-icp alike: the same poses, and
    the wheel motion guess is really used (a wrong prior moves them)."""
    from orchnet.data import load_sequence
    from orchnet.data.wheel import read_wheel_odometry
    from orchnet.localize.odometry import run_kiss
    from orchnet.settings.slam import SlamConfig
    from orchnet.slam.run import kiss_settings
    from orchnet.slam.stream import _worker

    ds = tiny_orchard["autumn"]
    seq = load_sequence(ds, frames="all")
    wheel = read_wheel_odometry(ds, len(seq))
    pipe = _Pipe()
    _worker(pipe, str(ds), N, kiss_settings(SlamConfig()), wheel, 1)
    assert pipe.sent[-1][0] == "done", pipe.sent[-1]
    streamed = np.concatenate([m[2] for m in pipe.sent if m[0] == "poses"])
    guided = run_kiss(seq, **_settings(SlamConfig().kiss_deskew), stop=N, wheel=wheel)
    np.testing.assert_array_equal(guided, streamed)
    stalled = wheel.copy()
    stalled[:, :] = wheel[0]  # a prior that says the robot never moved
    moved = run_kiss(seq, **_settings(SlamConfig().kiss_deskew), stop=N, wheel=stalled)
    assert not np.array_equal(moved, guided)
    with pytest.raises(Exception, match=r"wheel odometry of shape \(3, 3\)"):
        run_kiss(seq, **_settings(True), stop=N, wheel=wheel[:3])
