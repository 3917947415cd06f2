from __future__ import annotations

from typing import Optional

from pydantic import Field, model_validator

from orchnet.settings.base import Section


class SimConfig(Section):
    """Orchard simulator settings (owned by orchnet.sim; see docs/sim.md)."""

    # orchard layout (shared by both seasons)
    rows: int = Field(6, ge=1, le=200, description="tree rows; the robot drives the rows+1 lanes around them")
    row_length_m: float = Field(40.0, gt=2, le=2000, description="length of each tree row, metres")
    row_spacing_m: float = Field(3.5, gt=1.5, le=10, description="distance between row centre lines, metres")
    tree_spacing_min_m: float = Field(0.9, gt=0.2, description="smallest distance between neighbouring trees, metres")
    tree_spacing_max_m: float = Field(1.2, gt=0.2, description="largest distance between neighbouring trees, metres")
    gap_fraction: float = Field(0.05, ge=0, lt=1, description="fraction of tree places left empty")
    replant_fraction: float = Field(0.05, ge=0, lt=1, description="fraction of tree places with a young replant")
    post_spacing_m: float = Field(12.0, gt=1, description="trellis post spacing along a row, metres")
    row_curvature_m: float = Field(0.4, ge=0, le=5, description="amplitude of the rows' common lateral bend, metres")
    ground_undulation_m: float = Field(0.25, ge=0, le=3, description="amplitude of the ground's height waves, metres")
    headland_m: float = Field(7.0, ge=4, le=30, description="width of the headland at each row end, metres")

    # sensor (Velodyne VLP-32C)
    n_azimuth: int = Field(1808, ge=16, le=4000,
                           description="firings per laser per revolution (VLP-32C at 10 Hz: 1808, ~0.2 deg)")
    min_range_m: float = Field(1.0, ge=0, description="closest return the sensor reports, metres")
    max_range_m: float = Field(200.0, gt=1, description="farthest return the sensor reports, metres")
    range_noise_m: float = Field(0.03, ge=0, description="std of the Gaussian range noise, metres")
    dropout: float = Field(0.01, ge=0, lt=1, description="base probability that a return is lost")
    mount_height_m: float = Field(0.7, gt=0, description="sensor height above the ground, metres")

    # the run
    speed_mps: float = Field(1.0, gt=0, le=10, description="robot speed, metres per second")
    summer_speed_mps: Optional[float] = Field(None, gt=0, le=10,
                                              description="robot speed in the summer run (default: speed_mps)")
    scan_rate_hz: float = Field(10.0, gt=0, description="sweeps per second (VLP-32C: 10 Hz)")
    keep_every: int = Field(1, ge=1, le=100, description="keep every k-th sweep (a recording decimated to rate/k)")
    autumn_laps: float = Field(3.0, gt=0, description="laps over all lanes in the autumn run (revisits)")
    summer_laps: float = Field(1.3, gt=0, description="laps over all lanes in the summer run")
    rtk_noise_m: float = Field(0.0, ge=0, description="std of RTK-like noise added to the written positions, metres")
    max_frames: Optional[int] = Field(None, ge=1, description="stop each season after this many scans (a prefix)")

    @model_validator(mode="after")
    def _check(self) -> "SimConfig":
        if self.tree_spacing_max_m < self.tree_spacing_min_m:
            raise ValueError("tree_spacing_max_m must be >= tree_spacing_min_m")
        if self.max_range_m <= self.min_range_m:
            raise ValueError("max_range_m must be > min_range_m")
        return self
