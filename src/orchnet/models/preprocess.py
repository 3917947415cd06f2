"""Scan preprocessing (paper, section IV-C): crop, fixed-size random sampling, augmentation, BEV image.

All functions take one scan as an (M, C) float array whose first three columns are x, y, z in metres
(sensor frame) and, where used, the fourth column the intensity. Randomness only via the `rng` passed in.
"""

from __future__ import annotations

import numpy as np

from orchnet.errors import DataError
from orchnet.settings.model import ModelConfig

__all__ = [
    "crop",
    "sample_points",
    "random_rigid_transform",
    "bev_image",
    "preprocess_scan",
    "augment_input",
    "input_shape",
]


def _check_points(points: np.ndarray, min_cols: int, what: str = "points") -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < min_cols:
        raise DataError(f"{what}: expected an (M, >={min_cols}) array of x, y, z[, intensity], got shape {points.shape}")
    return points


def crop(points: np.ndarray, x_range: float = 15.0, y_range: float = 15.0) -> np.ndarray:
    """Keep the points with |x| <= x_range and |y| <= y_range (metres); (M, C) -> (M', C), same dtype."""
    points = _check_points(points, 2)
    keep = (np.abs(points[:, 0]) <= x_range) & (np.abs(points[:, 1]) <= y_range)
    return points[keep]


def sample_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Random subset of exactly n rows without replacement; (M, C) -> (n, C).

    A scan with fewer than n points is padded by repetition: every point is kept once and the
    remaining n - M rows are copies of randomly drawn points (the max / mean pools see duplicates).
    """
    points = _check_points(points, 1)
    m = len(points)
    if m == 0:
        raise DataError("sample_points: the scan has no points left (after cropping?)")
    if n <= 0:
        raise DataError(f"sample_points: n must be positive, got {n}")
    if m >= n:
        idx = rng.choice(m, size=n, replace=False)
    else:
        idx = np.concatenate([rng.permutation(m), rng.integers(0, m, size=n - m)])
    return points[idx]


def random_rigid_transform(
    points: np.ndarray,
    rng: np.random.Generator,
    max_yaw: float = np.pi,
    max_translation: float = 0.0,
    jitter: float = 0.0,
) -> np.ndarray:
    """Rotate about z by yaw ~ U(-max_yaw, max_yaw) rad, shift x/y by U(+-max_translation) m, add N(0, jitter) m noise.

    Returns a new float32 (M, C) array; columns beyond x, y, z (e.g. intensity) are copied unchanged.
    """
    points = _check_points(points, 3)
    out = np.array(points, dtype=np.float32, copy=True)
    yaw = rng.uniform(-max_yaw, max_yaw) if max_yaw > 0 else 0.0
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s], [s, c]], dtype=np.float32)
    out[:, :2] = out[:, :2] @ rot.T
    if max_translation > 0:
        out[:, :2] += rng.uniform(-max_translation, max_translation, size=2).astype(np.float32)
    if jitter > 0:
        out[:, :3] += rng.normal(0.0, jitter, size=(len(out), 3)).astype(np.float32)
    return out


def bev_image(points: np.ndarray, size: int = 256, x_range: float = 15.0, y_range: float = 15.0) -> np.ndarray:
    """Bird's-eye-view image (3, size, size) float32 of an (M, >=4) scan: channels height, density, intensity.

    Cell (row, col) covers x in [-x_range, x_range] along rows and y in [-y_range, y_range] along columns,
    row = floor((x + x_range) / (2 x_range) * size) (the point at exactly +x_range goes to the last row).
    Points outside the grid are dropped. Each channel lies in [0, 1] and is 0 in empty cells:
      0 height:    (max z in the cell - min z of the scan) / (max z - min z of the scan)  (0 if the scan is flat)
      1 density:   log(1 + count) / log(1 + max count over cells)
      2 intensity: mean intensity in the cell / max intensity of the scan                (0 if all are 0)
    """
    points = _check_points(points, 4)
    image = np.zeros((3, size, size), dtype=np.float32)
    pts = crop(points, x_range, y_range)
    if len(pts) == 0:
        return image
    x = pts[:, 0].astype(np.float64)
    y = pts[:, 1].astype(np.float64)
    z = pts[:, 2].astype(np.float64)
    inten = pts[:, 3].astype(np.float64)
    row = np.minimum(((x + x_range) / (2 * x_range) * size).astype(np.int64), size - 1)
    col = np.minimum(((y + y_range) / (2 * y_range) * size).astype(np.int64), size - 1)
    cell = row * size + col
    ncell = size * size

    count = np.bincount(cell, minlength=ncell).astype(np.float64)
    occupied = count > 0

    z_min, z_span = z.min(), z.max() - z.min()
    zmax_cell = np.full(ncell, -np.inf)
    np.maximum.at(zmax_cell, cell, z)
    height = np.zeros(ncell)
    if z_span > 0:
        height[occupied] = (zmax_cell[occupied] - z_min) / z_span

    density = np.log1p(count) / np.log1p(count.max())

    inten_sum = np.bincount(cell, weights=inten, minlength=ncell)
    intensity = np.zeros(ncell)
    i_max = inten.max()
    if i_max > 0:
        intensity[occupied] = inten_sum[occupied] / count[occupied] / i_max

    image[0] = height.reshape(size, size)
    image[1] = density.reshape(size, size)
    image[2] = intensity.reshape(size, size)
    return image


def input_shape(cfg: ModelConfig) -> tuple[int, ...]:
    """Shape of one preprocessed network input: (num_points, 3) for PointNet, (3, bev_size, bev_size) for BEV."""
    if cfg.backbone == "resnet50":
        return (3, cfg.bev_size, cfg.bev_size)
    return (cfg.num_points, 3)


def _augment_points(points: np.ndarray, cfg: ModelConfig, rng: np.random.Generator) -> np.ndarray:
    return random_rigid_transform(
        points,
        rng,
        max_yaw=np.deg2rad(cfg.aug_max_yaw_deg),
        max_translation=cfg.aug_max_translation,
        jitter=cfg.aug_jitter,
    )


def preprocess_scan(
    points: np.ndarray, cfg: ModelConfig, rng: np.random.Generator, augment: bool = False
) -> np.ndarray:
    """Network input for ONE (M, 4) scan: (num_points, 3) float32 for PointNet, (3, S, S) float32 BEV for ResNet50.

    Crop, random down-sampling (pad by repetition), then for BEV the projection. With augment=True the
    sampled points get a random rigid transform first (BEV: the points are rotated before projecting).
    Note: an augmented point cloud is NOT re-cropped, so rotated corners may reach |x| up to sqrt(2) * 15 m.
    """
    points = _check_points(points, 3, "preprocess_scan")
    bev = cfg.backbone == "resnet50"
    if bev and points.shape[1] < 4:
        raise DataError(f"preprocess_scan: the BEV input needs x, y, z, intensity columns, got shape {points.shape}")
    pts = crop(points, cfg.x_range, cfg.y_range)
    pts = sample_points(pts, cfg.bev_points if bev else cfg.num_points, rng)
    if augment:
        pts = _augment_points(pts, cfg, rng)
    if bev:
        return bev_image(pts, cfg.bev_size, cfg.x_range, cfg.y_range)
    return np.ascontiguousarray(pts[:, :3], dtype=np.float32)


def augment_input(x: np.ndarray, cfg: ModelConfig, rng: np.random.Generator) -> np.ndarray:
    """Training-time augmentation of one already preprocessed PointNet input (N, 3) -> (N, 3) float32.

    A BEV image cannot be rotated losslessly after projection; for ResNet50 use
    `preprocess_scan(points, cfg, rng, augment=True)` instead (raises ConfigError here).
    """
    if cfg.backbone == "resnet50" or np.ndim(x) != 2:
        from orchnet.errors import ConfigError

        raise ConfigError(
            "augment_input: BEV inputs are augmented before projection; call preprocess_scan(..., augment=True)"
        )
    return _augment_points(x, cfg, rng)
