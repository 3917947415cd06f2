"""Loop-closed SLAM settings (owned by orchnet.slam; see docs/localize.md#slam)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from orchnet.settings.base import Section


class SlamConfig(Section):
    """Odometry front end, loop detector and pose graph of `orchnet slam`."""

    odometry: Literal["kiss", "kiss+wheel", "sim"] = Field(
        "kiss",
        description="odometry front end: kiss (kiss-icp on every sweep), kiss+wheel (kiss-icp with the wheel "
        "odometry and gyro as its motion prior) or sim (drifting simulated odometry)",
    )
    seed: int = Field(0, ge=0, description="simulated odometry noise")
    # kiss-icp on every sweep (values measured in docs/localize.md)
    kiss_max_range: float = Field(30.0, gt=0, description="kiss-icp: farthest point used, metres")
    kiss_min_range: float = Field(1.0, ge=0, description="kiss-icp: closest point used, metres")
    kiss_voxel_size: float = Field(1.0, gt=0, description="metres (docs/localize.md#odometry)")
    kiss_max_iterations: int = Field(50, ge=1, description="kiss-icp: ICP iterations per sweep")
    kiss_deskew: bool = Field(True, description="kiss-icp: correct the motion within a sweep from the points' times")
    kiss_max_points_per_voxel: int = Field(
        20, ge=1, description="kiss-icp: points kept in each map voxel (the registration's cost grows with it)"
    )
    kiss_convergence: float = Field(
        1e-4, gt=0, description="kiss-icp: ICP stops when an iteration's pose update is below this (metres and radians)"
    )
    kiss_initial_threshold_m: float = Field(
        2.0,
        gt=0,
        description="kiss-icp: correspondence threshold, metres, until a prediction error exceeds min_motion",
    )
    kiss_min_motion_m: float = Field(
        0.1,
        ge=0,
        description="kiss-icp: metres of prediction error a sweep needs to update the adaptive threshold",
    )
    kiss_ground_voxel_m: float = Field(
        0.0,
        ge=0,
        description="kiss-icp: the ground's ICP points voxelised this coarse, metres (0: as kiss-icp, 1.5 voxels)",
    )
    kiss_grid_icp: bool = Field(
        True,
        description="kiss-icp: its ICP with orchnet's voxel-grid closest-point search (same poses, faster); "
        "false: kiss-icp's own search",
    )
    kiss_threads: int = Field(
        2, ge=0, description="kiss-icp: registration threads in its worker process (0: one per core)"
    )
    # odometry edge covariance: sigma = floor + per-metre growth over the edge's length. The odom_* values
    # describe the simulated odometry (its noise model: localize.sim_odom_*); kiss-icp has its own (kiss_sigma_*),
    # ten times tighter, from its measured drift (docs/localize.md#slam)
    odom_sigma_xy_m: float = Field(0.005, gt=0, description="simulated odometry: metres, floor of each horizontal axis")
    odom_sigma_xy_per_m: float = Field(
        0.02, ge=0, description="simulated odometry: metres of horizontal std per metre travelled"
    )
    odom_sigma_z_m: float = Field(0.02, gt=0, description="odometry edges: std of the vertical translation, metres")
    odom_sigma_rp_rad: float = Field(0.002, gt=0, description="odometry edges: std of roll and pitch, radians")
    odom_sigma_yaw_rad: float = Field(0.005, gt=0, description="simulated odometry: floor of the yaw std per edge")
    odom_sigma_yaw_per_m: float = Field(
        0.003, ge=0, description="simulated odometry: radians of yaw std per metre travelled"
    )
    kiss_sigma_xy_m: float = Field(0.001, gt=0, description="kiss-icp odometry: metres, floor of each horizontal axis")
    kiss_sigma_xy_per_m: float = Field(
        0.003, ge=0, description="kiss-icp odometry: metres of horizontal std per metre travelled"
    )
    kiss_sigma_yaw_rad: float = Field(0.0005, gt=0, description="kiss-icp odometry: floor of the yaw std per edge")
    kiss_sigma_yaw_per_m: float = Field(
        0.0005, ge=0, description="kiss-icp odometry: radians of yaw std per metre travelled"
    )
    # loop detector
    top_k: int = Field(5, ge=1, description="candidates verified per frame")
    window: int | None = Field(None, ge=0, description="frames; None: the dataset's ground-truth window")
    # loop edges: Cauchy kernel on the whitened error; sigmas of a verified registration
    loop_sigma_xy_m: float = Field(
        0.1, gt=0, description="loop edges: std of each horizontal axis of a verified registration, metres"
    )
    loop_sigma_z_m: float = Field(0.1, gt=0, description="loop edges: std of the vertical translation, metres")
    loop_sigma_rot_rad: float = Field(0.02, gt=0, description="loop edges: std of each rotation axis, radians")
    loop_refine_voxel_m: float = Field(
        0.2,
        ge=0,
        description="loop edges: point-to-plane ICP of the two whole scans at this voxel size, metres, from the "
        "verified pose (orchnet.slam.refine; default 0.2, measured in docs/localize.md#slam); 0: the verified pose "
        "as it is",
    )
    loop_kernel: Literal["cauchy", "huber"] = Field(
        "cauchy", description="robust kernel on loop edges: cauchy or huber"
    )
    loop_kernel_k: float = Field(1.0, gt=0, description="robust kernel width on the whitened loop error")
    # outlier gate: a loop is kept only when its relative pose agrees with the odometry-predicted one
    # within this many metres plus gate_per_m for every metre travelled between the two frames
    gate_m: float = Field(
        2.0, gt=0, description="outlier gate: metres a loop may disagree with the predicted relative pose"
    )
    gate_per_m: float = Field(
        0.02, ge=0, description="outlier gate: extra metres per metre travelled since the two ends were last tied"
    )
    gate_yaw_rad: float = Field(0.3, gt=0, description="outlier gate: radians of yaw disagreement allowed")
    gate_yaw_per_m: float = Field(0.005, ge=0, description="outlier gate: extra radians per metre travelled")
    min_fitness: float = Field(0.0, ge=0, le=1, description="on top of the verifier's own threshold")
    # scoring: an accepted loop is wrong when its relative pose is off the truth by more than these
    wrong_loop_m: float = Field(1.0, gt=0, description="scoring: metres of relative-pose error that make a loop wrong")
    wrong_loop_deg: float = Field(
        5.0, gt=0, description="scoring: degrees of relative-pose rotation error that make a loop wrong"
    )
    # map
    map_voxel_m: float = Field(0.2, gt=0, description="map point cloud voxel size, metres")
    map_max_range_m: float = Field(30.0, gt=0, description="map: farthest point of a scan kept, metres")
    map_frame_stride: int = Field(1, ge=1, description="every k-th place frame goes into the map")
