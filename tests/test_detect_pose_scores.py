"""`orchnet detect` scores accepted loops' registered relative poses against the runs' poses too."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from orchnet.commands.loops import _with_pose_scores, pose_scores


def _pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = x, y
    return t


POSES = np.array([_pose(1.0 * i, 0.2 * i, 3.0 * i) for i in range(8)])


def _loop(q: int, m: int, off: np.ndarray | None) -> SimpleNamespace:
    rel = None if off is None else np.linalg.inv(POSES[m]) @ POSES[q] @ off
    return SimpleNamespace(query=q, match=m, relative_pose=rel)


def test_pose_scores_count_loops_off_by_a_metre_or_five_degrees():
    loops = [
        _loop(6, 0, np.eye(4)),
        _loop(7, 1, _pose(0.9, 0.0, 0.0)),  # 0.9 m: right
        _loop(5, 0, _pose(0.0, 2.5, 0.0)),  # 2.5 m along: wrong
        _loop(7, 2, _pose(0.0, 0.0, 6.0)),  # 6 degrees: wrong
        _loop(4, 0, None),  # no registration: not checked
    ]
    got = pose_scores(loops, POSES, POSES)
    assert got["pose_checked"] == 4 and got["pose_wrong"] == 2
    assert got["pose_error_max_m"] == pytest.approx(2.5, abs=1e-6)
    assert got["_pose_wrong_ids"] == {(5, 0), (7, 2)}


def test_precision_pose_needs_a_true_place_and_a_right_pose():
    # every pair is a true place except (7, 1)
    gt = SimpleNamespace(positives_of=lambda q: np.array([0, 2]) if q == 7 else np.array([0]))
    loops = [_loop(6, 0, np.eye(4)), _loop(7, 1, np.eye(4)), _loop(5, 0, _pose(3.0, 0, 0)), _loop(7, 2, np.eye(4))]
    out = _with_pose_scores({"precision": 0.75}, loops, POSES, POSES, gt)
    assert out["precision"] == 0.75 and out["pose_wrong"] == 1
    assert out["precision_pose"] == pytest.approx(2 / 4)
    assert "_pose_wrong_ids" not in out


def test_cli_json_carries_the_pose_scores(tiny_checkpoint, tiny_orchard, tmp_path):
    exe = str(Path(sys.executable).with_name("orchnet"))
    cmd = [exe, "detect", "--dataset", str(tiny_orchard["autumn"]), "--checkpoint", str(tiny_checkpoint), "--verify"]
    cmd += ["--out", str(tmp_path / "l.csv"), "--json", "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    m = json.loads(proc.stdout)["metrics"]
    assert m["pose_checked"] == m["accepted"]
    assert 0 <= m["pose_wrong"] <= m["accepted"]
    if m["accepted"]:
        assert 0.0 <= m["precision_pose"] <= m["precision"] + 1e-12
