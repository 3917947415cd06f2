"""AMCL localisation settings; names follow the ROS `amcl` node where the parameter exists there."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from orchnet.settings.base import Section


class LocalizeConfig(Section):
    """AMCL localisation settings (owned by orchnet.localize).

    ROS `amcl` names and defaults where the parameter exists there (particle counts, odometry
    alphas, update gating, laser model, recovery); the rest is specific to orchnet.
    """

    # --- particle filter (ROS amcl) ---
    min_particles: int = Field(100, ge=1, description="fewest particles KLD-sampling keeps")
    max_particles: int = Field(5000, ge=1, description="most particles KLD-sampling keeps")
    kld_err: float = Field(0.01, gt=0, description="KLD-sampling: max error between true and estimated distribution")
    kld_z: float = Field(0.99, gt=0, description="KLD-sampling: the z value of the bound (ROS passes this number as z)")
    update_min_d: float = Field(0.2, ge=0, description="metres travelled before a filter update")
    update_min_a: float = Field(math.pi / 6.0, ge=0, description="radians turned before a filter update")
    resample_interval: int = Field(2, ge=1, description="filter updates between resamplings")
    recovery_alpha_slow: float = Field(0.0, ge=0, le=1, description="0 disables the w_slow/w_fast recovery")
    recovery_alpha_fast: float = Field(0.0, ge=0, le=1, description="fast average rate of the recovery (0: off)")
    # the third filter of the tables: plain AMCL with ROS amcl's recovery on (the best plain AMCL)
    baseline_recovery_alpha_slow: float = Field(
        0.001, ge=0, le=1, description="AMCL + recovery filter: slow average rate (ROS default 0.001)"
    )
    baseline_recovery_alpha_fast: float = Field(
        0.1, ge=0, le=1, description="AMCL + recovery filter: fast average rate (ROS default 0.1)"
    )
    # --- odometry motion model (ROS amcl "diff-corrected": alphas scale variances) ---
    odom_alpha1: float = Field(0.2, ge=0, description="rotation noise from rotation")
    odom_alpha2: float = Field(0.2, ge=0, description="rotation noise from translation")
    odom_alpha3: float = Field(0.2, ge=0, description="translation noise from translation")
    odom_alpha4: float = Field(0.2, ge=0, description="translation noise from rotation")
    # --- likelihood-field laser model (ROS amcl) ---
    laser_z_hit: float = Field(0.95, ge=0, description="likelihood field: weight of the Gaussian hit term")
    laser_z_rand: float = Field(0.05, ge=0, description="likelihood field: weight of the uniform random term")
    laser_sigma_hit: float = Field(0.2, gt=0, description="metres")
    laser_likelihood_max_dist: float = Field(2.0, gt=0, description="metres; distances are clipped here")
    laser_max_range: float = Field(30.0, gt=0, description="metres; z_rand density is 1 / laser_max_range")
    laser_max_beams: int = Field(
        30, ge=1, description="the summed log-likelihood is scaled to this many independent beams"
    )
    laser_point_stride: int = Field(50, ge=1, description="keep 1 point in this many (paper: 1 in 50)")
    # --- 2-D map ---
    map_resolution: float = Field(0.1, gt=0, description="metres per cell")
    map_margin: float = Field(5.0, ge=0, description="metres of free border around the mapped points")
    band_z_min: float = Field(
        0.3, description="height band (metres above the local ground): trunks and canopy, no ground"
    )
    band_z_max: float = Field(3.0, description="top of the height band, metres above the local ground")
    ground_cell_m: float = Field(1.0, ge=0, description="local-ground cells; 0: the band is sensor-frame z instead")
    laser_min_range: float = Field(1.0, ge=0, description="metres; closer points (the robot itself) are dropped")
    free_radius_m: float = Field(
        10.0, gt=0, description="free (sampled at a global start) = within this of the mapping path"
    )
    map_min_hits: int = Field(2, ge=1, description="points a cell needs to be occupied")
    map_frame_stride: int = Field(1, ge=1, description="use every k-th frame of the mapping run")
    map_deskew: bool = Field(
        True,
        description="place each map point by the pose at its firing time (interpolated to the next frame) "
        "where the scans carry point times",
    )
    row_fill_m: float = Field(
        1.0, ge=0, description="closing radius that joins a row's trees into one 'tree row' region"
    )
    # --- ORCHNet loop proposals (paper: resampling draws from the loop candidates) ---
    loop_top_n: int = Field(5, ge=1, description="database frames retrieved per query")
    loop_ratio: float = Field(0.1, ge=0, le=1, description="share of resampled particles drawn from the candidates")
    loop_sigma_xy: float = Field(0.3, ge=0, description="metres of noise around a candidate pose")
    loop_sigma_theta: float = Field(0.1, ge=0, description="radians of noise around a candidate heading")
    loop_temperature: float = Field(0.1, gt=0, description="softmax temperature on relative descriptor distance")
    loop_yaw_flip: bool = Field(True, description="also propose the opposite heading (rows are driven both ways)")
    loop_exclude_window: int = Field(0, ge=0, description="same-run databases: skip frames this close to the query")
    loop_verify: bool = Field(
        True, description="inject only geometrically verified candidates, at their registered pose"
    )
    # trust rules on the verified proposals: the loop detector's uniqueness test (orchnet.loops.aliasing)
    loop_unique: bool = Field(
        True,
        description="a verified proposal must beat its lane-shifted registrations (row spacing from the "
        "map run's meta.yaml) and the other top-N candidates that put the query elsewhere by loop_unique_margin",
    )
    loop_unique_margin: float = Field(0.05, ge=0, le=1, description="fitness margin of the uniqueness test")
    loop_lane_shifts: list[int] = Field(
        [1, 2], description="lane-shifted seeds of the uniqueness test, in row spacings (each >= 1)"
    )
    loop_row_shifts_m: list[float] = Field(
        [3.0, 6.0],
        description="along-row shifted seeds of the uniqueness test, metres (the loop detector's for another "
        "run's map; [] turns them off)",
    )
    loop_map_lanes: int = Field(
        20,
        ge=0,
        description="the loop detector's map-lane test: a verified proposal must also beat the map frames of "
        "the other lanes, up to this many row spacings either side of where it puts the query (0: off)",
    )
    loop_odometry_check: bool = Field(
        True,
        description="the loop detector's odometry consistency vote: a proposal must agree, through the "
        "odometry, with at least as many of the recent proposals as it disagrees with",
    )
    loop_odometry_proposals: int = Field(
        1,
        ge=0,
        description="with loop_odometry_check: map frames nearest the pose the latest trusted proposal and the "
        "odometry predict, registered from that pose and judged with the other candidates (the loop detector's "
        "odometry proposals; 0: off)",
    )
    loop_odometry_drift: float = Field(
        0.02,
        ge=0,
        description="with loop_odometry_check: the share of the odometry path its error may reach (the loop "
        "detector's odometry_drift; the consistency tolerance is 1 m + this x the path between two proposals)",
    )
    loop_odometry_overrule: bool = Field(
        False,
        description="with loop_odometry_check: a proposal that agrees with the latest trusted one through the "
        "odometry needs no uniqueness test (the loop detector's odometry_overrule)",
    )
    loop_scene_threshold: bool = Field(
        False,
        description="the loop detector's scene-relative fitness threshold (Verifier.scene_threshold from the "
        "query registered to its own scan a metre back); off: the verifier's fixed threshold",
    )
    # belief gate: once converged, a far proposal needs consistent evidence before it is injected
    loop_gate: bool = Field(
        False,
        description="hold far proposals back from a converged filter (off: on v2 it cost more than it "
        "saved; docs/localize.md)",
    )
    loop_gate_m: float = Field(2.0, gt=0, description="metres: a proposal farther than this from the estimate is 'far'")
    loop_gate_mass: float = Field(
        0.5, gt=0, le=1, description="converged = this share of the weight lies within loop_gate_m of the estimate"
    )
    loop_gate_k: int = Field(3, ge=1, description="consecutive agreeing proposals a far one needs")
    loop_gate_agree_m: float = Field(
        1.0, gt=0, description="metres: two proposals agree when the odometry carries one to within this of the other"
    )
    loop_gate_agree_drift: float = Field(
        0.05, ge=0, description="... plus this share of the odometry path between them"
    )
    loop_gate_track_ratio: float | None = Field(
        None,
        ge=0,
        le=1,
        description="share of resampled particles drawn from a far proposal that completed a track "
        "(None: loop_ratio, as any proposal)",
    )
    loop_gate_expire_m: float = Field(
        10.0, gt=0, description="metres of odometry path after which an unextended track of far proposals is dropped"
    )
    # --- simulated odometry (tests and quick checks) ---
    sim_odom_trans_noise: float = Field(0.02, ge=0, description="std of the relative translation error per step")
    sim_odom_rot_noise: float = Field(0.005, ge=0, description="radians std per step")
    sim_odom_yaw_drift: float = Field(0.002, ge=0, description="radians of heading bias per metre travelled")
    sim_odom_scale: float = Field(1.0, gt=0, description="wheel-scale error (1.0 = none)")
    # --- kiss-icp odometry ---
    kiss_max_range: float = Field(30.0, gt=0, description="kiss-icp: farthest point used, metres")
    kiss_min_range: float = Field(1.0, ge=0, description="kiss-icp: closest point used, metres")
    kiss_voxel_size: float = Field(1.0, gt=0, description="metres (docs/localize.md#odometry)")
    kiss_max_iterations: int = Field(
        50, ge=1, description="ICP iterations per scan (kiss-icp default 500; rarely converges faster in rows)"
    )
    kiss_deskew: bool = Field(
        True, description="motion compensation from the points' time in the sweep (when the format has it)"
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
    # --- experiment ---
    odometry: Literal["kiss", "kiss+wheel", "sim"] = Field(
        "kiss",
        description="odometry front end: kiss (kiss-icp on every sweep), kiss+wheel (kiss-icp whose motion guess "
        "is the query run's wheel odometry and gyro, wheel_odometry.txt, as `orchnet slam --odometry kiss+wheel`) "
        "or sim (drifting simulated odometry)",
    )
    init: Literal["global", "known"] = Field(
        "global", description="start: global (unknown pose) or known (at the reference)"
    )
    init_sigma_xy: float = Field(0.5, ge=0, description="known start: spread around the reference pose")
    init_sigma_theta: float = Field(0.1, ge=0, description="known start: heading spread, radians")
    converged_m: float = Field(
        2.0, gt=0, description="an estimate within this distance of the reference is 'converged'"
    )
    converged_frames: int = Field(5, ge=1, description="... for this many consecutive frames")
    kidnap_at: int | None = Field(
        None, ge=0, description="frame at which the filter is kidnapped (None: no kidnapping)"
    )
    kidnap_m: float = Field(15.0, ge=0, description="how far the particles are moved away at the kidnapping")
    seed: int = Field(0, ge=0, description="seed of the filters and the simulated odometry (same for every filter)")

    @model_validator(mode="after")
    def _check(self) -> LocalizeConfig:
        if self.min_particles > self.max_particles:
            raise ValueError(f"min_particles ({self.min_particles}) > max_particles ({self.max_particles})")
        if any(isinstance(k, bool) or k < 1 for k in self.loop_lane_shifts):
            raise ValueError(f"loop_lane_shifts {self.loop_lane_shifts}: expected whole row spacings >= 1")
        if any(isinstance(d, bool) or not d > 0 for d in self.loop_row_shifts_m):
            raise ValueError(f"loop_row_shifts_m {self.loop_row_shifts_m}: expected metres > 0")
        if self.band_z_min >= self.band_z_max:
            raise ValueError(f"band_z_min ({self.band_z_min}) must be below band_z_max ({self.band_z_max})")
        return self
