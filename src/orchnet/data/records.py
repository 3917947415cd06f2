"""Point record layouts and small text-file parsers shared by the dataset formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orchnet.errors import DataError

#: Packed scan record of the native format and the authors' orchard scans (22 bytes a point).
POINT_RECORD = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"), ("time", "<f4")]
)
#: POINT_RECORD field -> accepted field names in PCD files and PointCloud2 messages, first match wins.
FIELD_ALIASES: dict[str, tuple[str, ...]] = {
    "x": ("x",),
    "y": ("y",),
    "z": ("z",),
    "intensity": ("intensity", "i", "reflectance", "reflectivity"),
    "ring": ("ring", "channel"),
    "time": ("time", "t", "timestamp"),
}
#: KITTI Velodyne record: x, y, z, reflectance as float32 (16 bytes a point).
KITTI_RECORD = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])


def read_records(path: Path, dtype: np.dtype) -> np.ndarray:
    """Read a packed binary scan; the size must be a whole number of records."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise DataError(f"{path}: scan file not found") from None
    if size % dtype.itemsize:
        raise DataError(
            f"{path}: size {size} bytes is not a multiple of the {dtype.itemsize}-byte point record "
            f"({', '.join(dtype.names or ())})"
        )
    return np.fromfile(path, dtype=dtype)


def to_xyzi(fields: np.ndarray) -> np.ndarray:
    """(M, 4) float32 x, y, z, intensity from a structured point array."""
    out = np.empty((len(fields), 4), dtype=np.float32)
    for k, name in enumerate(("x", "y", "z", "intensity")):
        out[:, k] = fields[name] if name in (fields.dtype.names or ()) else 0.0
    return out


def _read_numbers(path: Path, what: str) -> list[list[float]]:
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DataError(f"{path}: {what} file not found") from None
    rows = []
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            rows.append([float(v) for v in line.replace(",", " ").split()])
        except ValueError:
            raise DataError(f"{path}:{lineno}: expected numbers, got {line[:40]!r}") from None
    return rows


def read_poses(path: Path) -> np.ndarray:
    """(N, 4, 4) float64 poses from 12 (row-major 3x4) or 16 (4x4) numbers a line."""
    rows = _read_numbers(path, "poses")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, vals in enumerate(rows):
        if len(vals) == 12:
            poses[i, :3, :] = np.reshape(vals, (3, 4))
        elif len(vals) == 16:
            poses[i] = np.reshape(vals, (4, 4))
        else:
            raise DataError(f"{path}: pose {i}: expected 12 (3x4) or 16 (4x4) numbers, got {len(vals)}")
    return poses


def write_poses(path: Path, poses: np.ndarray) -> None:
    """Write (N, 4, 4) poses as 12 numbers a line (KITTI style)."""
    flat = np.asarray(poses, dtype=np.float64)[:, :3, :].reshape(len(poses), 12)
    np.savetxt(path, flat, fmt="%.9g")


def read_column(path: Path, what: str, dtype: type = float) -> np.ndarray:
    """One number a line (timestamps, row labels, indices)."""
    rows = _read_numbers(path, what)
    for i, vals in enumerate(rows):
        if len(vals) != 1:
            raise DataError(f"{path}: line {i + 1}: expected one {what} value, got {len(vals)}")
    arr = np.array([r[0] for r in rows], dtype=np.float64)
    if dtype is int:
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise DataError(f"{path}: expected integer {what} values")
        return arr.astype(np.int64)
    return arr


def check_timestamps(path: Path | str, timestamps: np.ndarray) -> None:
    """Timestamps must be finite and strictly increasing."""
    if not np.all(np.isfinite(timestamps)):
        raise DataError(f"{path}: timestamps contain NaN or inf")
    bad = np.nonzero(np.diff(timestamps) <= 0)[0]
    if len(bad):
        i = int(bad[0]) + 1
        raise DataError(
            f"{path}: timestamps must increase strictly; entry {i} ({timestamps[i]:.6f}) "
            f"follows {timestamps[i - 1]:.6f}"
        )


def read_frame_times(path: Path, n: int, rate_hz: float = 10.0) -> np.ndarray:
    """(n,) timestamps from a one-a-line file, or n frames at `rate_hz` when the file is absent."""
    if not path.is_file():
        return np.arange(n, dtype=np.float64) / rate_hz
    ts = read_column(path, "timestamp")
    if len(ts) != n:
        raise DataError(f"{path}: {len(ts)} timestamps for {n} scans: expected one a scan")
    check_timestamps(path, ts)
    return ts
