"""scripts/loop_pose_errors.py: loop relative-pose errors against true poses, on hand-made runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "loop_pose_errors.py"


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = x, y
    return t


def _run(folder: Path, sweeps: list[np.ndarray], place: list[int]) -> Path:
    folder.mkdir()
    np.savetxt(folder / "poses_true.txt", np.array([p[:3].ravel() for p in sweeps]))
    (folder / "place_frames.txt").write_text("".join(f"{i}\n" for i in place))
    return folder


def _csv(path: Path, loops: list[tuple[int, int, np.ndarray]]) -> Path:
    cols = [f"t{i}{j}" for i in range(3) for j in range(4)]
    lines = [",".join(["query", "match", "distance", "fitness", *cols])]
    for q, m, t in loops:
        lines.append(",".join([str(q), str(m), "0.1", "0.9", *(f"{v:.6f}" for v in t[:3].ravel())]))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_counts_loops_off_by_more_than_a_metre_or_five_degrees(tmp_path):
    sweeps = [_pose(0.5 * i, 0.1 * i, 0.05 * i) for i in range(12)]
    run = _run(tmp_path / "run", sweeps, place=[0, 3, 6, 9, 11])  # frames 0..4 are sweeps 0, 3, 6, 9, 11
    true = lambda q, m: np.linalg.inv(sweeps[[0, 3, 6, 9, 11][m]]) @ sweeps[[0, 3, 6, 9, 11][q]]  # noqa: E731
    loops = [
        (4, 0, true(4, 0)),  # exact
        (3, 1, true(3, 1) @ _pose(0.6, 0.0, 0.0)),  # 0.6 m off: correct
        (2, 0, true(2, 0) @ _pose(0.0, 1.5, 0.0)),  # 1.5 m off: wrong
        (4, 1, true(4, 1) @ _pose(0.0, 0.0, np.radians(7))),  # 7 degrees off: wrong
    ]
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), str(_csv(tmp_path / "l.csv", loops)), "--dataset", str(run), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["loops"] == 4 and out["pose_wrong"] == 2
    assert abs(out["translation_error_max_m"] - 1.5) < 1e-4
    assert abs(out["rotation_error_max_deg"] - 7.0) < 1e-3


def test_missing_true_poses_is_a_one_line_error(tmp_path):
    (tmp_path / "run").mkdir()
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), str(_csv(tmp_path / "l.csv", [])), "--dataset", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "poses_true.txt" in lines[0]


def test_labels_count_the_loops_across_a_row_label_boundary(tmp_path):
    sweeps = [_pose(0.5 * i, 0.0, 0.0) for i in range(12)]
    run = _run(tmp_path / "run", sweeps, place=[0, 3, 6, 9, 11])
    (run / "rows.txt").write_text("".join(f"{1 if i < 8 else 6}\n" for i in range(12)))  # sweeps 8.. in the headland
    true = lambda q, m: np.linalg.inv(sweeps[[0, 3, 6, 9, 11][m]]) @ sweeps[[0, 3, 6, 9, 11][q]]  # noqa: E731
    loops = [(2, 0, true(2, 0)), (3, 2, true(3, 2) @ _pose(0.2, 0.0, 0.0)), (4, 1, true(4, 1))]
    args = [sys.executable, str(SCRIPT), str(_csv(tmp_path / "l.csv", loops)), "--dataset", str(run), "--json"]
    proc = subprocess.run([*args, "--labels"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    # frames 3 and 4 (sweeps 9 and 11) carry label 6: loops 3->2 (1.5 m apart) and 4->1 (4.0 m apart)
    assert out["label_false"] == 2 and out["pose_wrong"] == 0
    np.testing.assert_allclose(out["label_false_distance_m"], [1.5, 4.0], atol=1e-9)
    assert abs(out["label_false_pose_error_max_m"] - 0.2) < 1e-4
    assert "label_false" not in json.loads(subprocess.run(args, capture_output=True, text=True, timeout=60).stdout)
    (run / "rows.txt").write_text("1\n2\n")
    proc = subprocess.run([*args, "--labels"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "rows.txt: 2 lines for 12 sweeps" in proc.stderr
