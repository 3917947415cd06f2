"""`orchnet demo`'s side process: summer and Scan Context beside the training, on the training's own test split."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orchnet.errors import DataError
from test_hostile import interruptible

ORCHNET = str(Path(sys.executable).with_name("orchnet"))


def _demo_cfg(preset: str = "tiny"):
    from orchnet.config import load_config

    over = {"train.seed": 0, "train.device": "cpu", "model.backbone": "pointnet", "model.aggregator": "orchnet"}
    return load_config(preset, overrides=over)


def test_side_test_anchors_are_the_ones_the_training_holds_out(tiny_orchard, trained_run):
    from orchnet.demo import demo_test_anchors
    from orchnet.inference import read_checkpoint

    # the split a real training run recorded in its checkpoint (tiny preset, seed 0, the tiny autumn run)
    split = read_checkpoint(trained_run / "last.pt")["meta"]["split"]
    got = demo_test_anchors(_demo_cfg(), tiny_orchard["autumn"])
    assert len(split["test"]) > 0
    assert np.array_equal(got, np.asarray(split["test"], dtype=np.int64))
    assert not set(got.tolist()) & (set(split["train"]) | set(split["val"]))


def test_side_error_is_raised_in_the_caller(tiny_orchard, tmp_path):
    import shutil

    from orchnet.demo import SideProcess, summer_cached
    from orchnet.train.experiments import sim_cache_folder

    cfg, cache = _demo_cfg(), tmp_path / "sim"
    assert not summer_cached("tiny", 0, cfg, cache)
    summer = sim_cache_folder("tiny", 0, cfg, cache) / "summer"
    shutil.copytree(tiny_orchard["summer"], summer)  # cached: the side process finds it, simulates nothing
    assert summer_cached("tiny", 0, cfg, cache)
    side = SideProcess("tiny", 0, cache, cfg, tmp_path / "inputs", True)
    try:
        path, took = side.summer()
        assert path == summer and took is None
        side.autumn_ready(tmp_path / "nowhere" / "autumn")  # no dataset there: Scan Context's load fails
        with pytest.raises(DataError, match="nowhere"):
            side.scancontext()
    finally:
        side.stop()
    assert not side._proc.is_alive() and side._proc.exitcode == 0


def test_side_ignores_ctrl_c_and_stop_terminates_it(tmp_path):
    from orchnet.demo import SideProcess

    # a summer simulation of a preset whose caster takes far longer than this test: it is still running
    side = SideProcess("quick", 0, tmp_path / "sim", _demo_cfg("quick"), tmp_path / "inputs", True)
    try:
        time.sleep(1.0)
        os.kill(side._proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group; the caller handles it
        time.sleep(0.5)
        assert side._proc.is_alive()
    finally:
        side.stop()
    assert not side._proc.is_alive() and side._proc.exitcode == -signal.SIGTERM
    side.stop()  # idempotent


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out |= {int(x) for x in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_demo_interrupted_during_training_stops_the_side_process(tmp_path, sig, code):
    runs = tmp_path / "runs"
    proc = subprocess.Popen(
        [ORCHNET, "demo", "--preset", "tiny", "--runs", str(runs), "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=interruptible,
    )
    t0 = time.monotonic()
    kids: set[int] = set()
    while not list(runs.glob("2*/train/bench-run.json")):  # the training has started, the side process runs
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < 240
        kids |= _children(proc.pid)
        time.sleep(0.05)
    kids |= _children(proc.pid)
    names = {pid: _cmdline(pid) for pid in kids}
    assert any("spawn_main" in c for c in names.values()), names  # the side process
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, (out, err)
    assert "Traceback" not in err
    t1 = time.monotonic()  # multiprocessing's resource tracker notices its caller's end within a few seconds
    while any(Path(f"/proc/{pid}").exists() for pid in kids) and time.monotonic() - t1 < 10:
        time.sleep(0.1)
    for pid in kids:  # terminated and reaped: no process of that id is left (not even a zombie)
        assert not Path(f"/proc/{pid}").exists(), (pid, names[pid], _cmdline(pid))
