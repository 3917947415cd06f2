from __future__ import annotations

import json

import numpy as np

from conftest import run_cli
from orchnet.data import POINT_RECORD, detect_format
from orchnet.data.kitti import write_kitti
from orchnet.data.pcd import write_pcd_folder


def test_each_format_detected_and_readable_from_cli(tmp_path, rng):
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 3.0]
    write_kitti(tmp_path / "kitti", [rng.normal(size=(8, 4)) for _ in range(3)], poses)
    write_pcd_folder(tmp_path / "pcd", [rng.normal(size=(9, 4)) for _ in range(3)], poses)
    orch = tmp_path / "orchard"
    (orch / "point_cloud").mkdir(parents=True)
    for i in range(3):
        np.zeros(10, dtype=POINT_RECORD).tofile(orch / "point_cloud" / f"{i}.bin")
    np.savetxt(orch / "positions.txt", poses[:, :3, 3])
    for fmt, points in (("kitti", 8), ("pcd", 9), ("orchard", 10)):
        assert detect_format(tmp_path / fmt) == fmt
        code, out, err = run_cli(["info", str(tmp_path / fmt), "--window", "0", "--json"])
        assert code == 0, err
        stats = json.loads(out)
        assert stats["format"] == fmt and stats["frames"] == 3
        assert stats["points_per_frame_mean"] == points and stats["path_length_m"] == 3.0


def test_unknown_format_from_cli(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "scan.las").write_bytes(b"x")
    code, _, err = run_cli(["info", str(tmp_path / "junk")])
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"error: {tmp_path / 'junk'}: unknown dataset format; expected one of: ")
    for shape in ("velodyne/*.bin + poses.txt", "point_cloud/*.bin", "*.pcd files + poses.txt"):
        assert shape in err
    code, _, err = run_cli(["info", str(tmp_path / "junk"), "--format", "las"])
    assert code == 2 and "unknown format 'las': expected auto or one of native, kitti, orchard, pcd" in err
