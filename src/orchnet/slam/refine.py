"""Polish a verified loop's relative pose for the pose graph: point-to-plane ICP on the two whole scans.

The verifier decides whether a candidate is the same place: it registers ground-removed clouds of
0.5 m voxels, which is what tells two places apart, not what pins their offset to a few
centimetres. The pose graph wants the offset. `refine_loop` starts from the verified pose and runs
small_gicp's point-to-plane ICP on both scans as the sensor saw them (ground included: it fixes
height, roll and pitch), at `voxel` metres within `max_range` metres. The refinement is a polish:
when it moves the pose by more than `max_shift_m` metres or `max_shift_deg` degrees, it found
another minimum than the verification did, and the verified pose is kept.

Measured on the accepted loops of `orchnet slam --odometry kiss` on the v3 quick orchard, seed 0
(docs/localize.md#slam): the loops' horizontal relative-pose error against the truth.
"""

from __future__ import annotations

import numpy as np


def _cropped(points: np.ndarray, max_range: float) -> np.ndarray:
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64)[:, :3])
    return p[np.hypot(p[:, 0], p[:, 1]) < max_range]


def refine_loop(
    match_points: np.ndarray,
    query_points: np.ndarray,
    relative_pose: np.ndarray,
    voxel: float = 0.2,
    max_range: float = 30.0,
    max_correspondence: float = 1.0,
    max_shift_m: float = 0.5,
    max_shift_deg: float = 2.0,
) -> tuple[np.ndarray, bool]:
    """(pose, refined): the query's pose in the match's frame after point-to-plane ICP from `relative_pose`.

    `refined` is False (and `relative_pose` returned) when either scan has fewer than 10 points within
    `max_range`, or the ICP moved the pose farther than `max_shift_m` / `max_shift_deg` from where it started.
    """
    from orchnet.utils.optional import require

    sg = require("small_gicp", "loop pose refinement")
    init = np.asarray(relative_pose, dtype=np.float64)
    target, source = _cropped(match_points, max_range), _cropped(query_points, max_range)
    if len(target) < 10 or len(source) < 10:
        return init, False
    res = sg.align(
        target,
        source,
        init_T_target_source=init,
        registration_type="PLANE_ICP",
        downsampling_resolution=float(voxel),
        max_correspondence_distance=float(max_correspondence),
        num_threads=1,
    )
    pose = np.asarray(res.T_target_source, dtype=np.float64)
    step = np.linalg.inv(init) @ pose
    angle = np.degrees(np.arccos(np.clip((np.trace(step[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    if not np.all(np.isfinite(pose)) or np.linalg.norm(step[:3, 3]) > max_shift_m or angle > max_shift_deg:
        return init, False
    return pose, True
