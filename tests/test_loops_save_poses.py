"""LoopDetector.save(poses=...): the database keeps the poses passed in, not those given to add()."""

from __future__ import annotations

import io

import numpy as np
import pytest

from orchnet.errors import DataError

WINDOW = 3
N = 8


@pytest.fixture(scope="module")
def autumn(tiny_orchard):
    from orchnet.data import load_sequence

    return load_sequence(tiny_orchard["autumn"])


def drifted(poses: np.ndarray) -> np.ndarray:
    """Other rigid poses: every pose turned about z by 0.3 rad and shifted by (40, -25, 1) m."""
    c, s = np.cos(0.3), np.sin(0.3)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = [40.0, -25.0, 1.0]
    return t @ poses


@pytest.fixture
def det(tiny_checkpoint, autumn):
    """A detector fed N scans: the dataset's poses drifted, frame 2 without a pose (NaN in det.poses)."""
    from orchnet.loops import LoopDetector

    d = LoopDetector.from_checkpoint(tiny_checkpoint, window=WINDOW, top_k=2)
    given = drifted(autumn.poses[:N])
    for i in range(N):
        d.add(autumn.scan(i), pose=None if i == 2 else given[i], timestamp=float(autumn.timestamps[i]))
    return d


def npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def files(folder) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_default_keeps_the_poses_given_to_add(det, autumn, tmp_path):
    det.save(tmp_path / "db")
    # the poses given to add(), written out by hand: the drifted ones, frame 2 all NaN
    want = drifted(autumn.poses[:N])
    want[2] = np.nan
    assert (tmp_path / "db" / "poses.npy").read_bytes() == npy_bytes(want.astype(np.float64))
    np.testing.assert_array_equal(np.load(tmp_path / "db" / "poses.npy"), want)


def test_poses_replace_only_poses_npy(det, autumn, tiny_checkpoint, tmp_path):
    from orchnet.loops import LoopDetector

    before = det.poses.copy()
    det.save(tmp_path / "default")
    truth = np.array(autumn.poses[:N], dtype=np.float64)
    assert det.save(tmp_path / "db", poses=truth) == tmp_path / "db"
    saved = np.load(tmp_path / "db" / "poses.npy")
    assert saved.dtype == np.float64 and saved.shape == (N, 4, 4)
    assert (tmp_path / "db" / "poses.npy").read_bytes() == npy_bytes(truth)
    # the detector keeps its own poses
    np.testing.assert_array_equal(det.poses, before)
    assert np.isnan(det.poses[2]).all()
    # every other file is the default's, byte for byte
    a, b = files(tmp_path / "default"), files(tmp_path / "db")
    assert set(a) == set(b) and "detector.json" in a
    assert {k for k in a if a[k] != b[k]} == {"poses.npy"}
    # load returns them, and the loaded detector carries on like the saved one
    loaded = LoopDetector.load(tmp_path / "db", tiny_checkpoint)
    np.testing.assert_array_equal(loaded.poses, truth)
    np.testing.assert_array_equal(loaded.descriptors, det.descriptors)
    # integer poses (identities) are stored as float64
    det.save(tmp_path / "eye", poses=np.tile(np.eye(4, dtype=np.int64), (N, 1, 1)))
    eye = np.load(tmp_path / "eye" / "poses.npy")
    assert eye.dtype == np.float64
    np.testing.assert_array_equal(eye, np.tile(np.eye(4), (N, 1, 1)))


def test_bad_poses_refused_before_anything_is_written(det, autumn, tmp_path):
    truth = np.array(autumn.poses[:N], dtype=np.float64)
    nan, inf = truth.copy(), truth.copy()
    nan[5, 1, 3] = np.nan
    inf[0, 0, 0] = -np.inf
    ragged = [np.eye(4).tolist()] * (N - 1) + [np.eye(3).tolist()]
    cases = [
        (truth[:-1], rf"got shape \({N - 1}, 4, 4\)"),
        (np.concatenate([truth, truth[:1]]), rf"got shape \({N + 1}, 4, 4\)"),
        (truth[:, :3, :], rf"got shape \({N}, 3, 4\)"),
        (truth.reshape(N, 16), rf"got shape \({N}, 16\)"),
        (nan, "pose 5 has NaN or inf"),
        (inf, "pose 0 has NaN or inf"),
        (np.full((N, 4, 4), "1"), "got a <U1 array"),
        (ragged, "got list"),
    ]
    # an existing database stays as it was (even with overwrite=True), and a new folder is not created
    det.save(tmp_path / "old")
    old = files(tmp_path / "old")
    for bad, what in cases:
        for folder, overwrite in ((tmp_path / "new", False), (tmp_path / "old", True)):
            with pytest.raises(DataError, match=what) as err:
                det.save(folder, overwrite=overwrite, poses=bad)
            msg = str(err.value)
            assert msg.startswith(f"{folder}: poses to save: expected ({N}, 4, 4) finite float poses"), msg
            assert "\n" not in msg
        assert not (tmp_path / "new").exists()
        assert files(tmp_path / "old") == old
        assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]  # no partial folder beside them
