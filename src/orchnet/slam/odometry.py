"""The SLAM front end: odometry poses of the place-recognition frames (kiss-icp on every sweep, or simulated)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orchnet.data.sequence import ScanSequence
from orchnet.errors import DataError
from orchnet.settings.slam import SlamConfig


@dataclass
class FrontEnd:
    """Odometry of the place frames: `odom` (K, 4, 4) in the odometry frame, `reference` (K, 4, 4) true poses."""

    place: ScanSequence  # the place-recognition frames (loop detector input)
    sweep_index: np.ndarray  # (K,) index of each place frame among all sweeps
    odom: np.ndarray
    reference: np.ndarray
    n_sweeps: int  # sweeps the odometry saw
    kind: str


def front_end(path: str | Path, cfg: SlamConfig, max_frames: int | None = None, progress: bool = False) -> FrontEnd:
    """Load a dataset and run the odometry `cfg.odometry` ("kiss": kiss-icp on every sweep; "sim": drifting truth)."""
    from orchnet.data import load_sequence
    from orchnet.localize.odometry import all_sweeps, kiss_odometry, reference_poses, simulated_odometry_se3
    from orchnet.settings.localize import LocalizeConfig

    path = Path(path)
    place = load_sequence(path)
    if max_frames is not None:
        place = place.subset(np.arange(min(max_frames, len(place))))
    if len(place) < 3:
        raise DataError(f"{path}: {len(place)} frames: SLAM needs at least 3")
    _, idx = all_sweeps(place)
    ref = reference_poses(place)
    if cfg.odometry == "kiss":
        odom = kiss_odometry(place, cfg, progress=progress)
        n_sweeps = int(idx[-1]) + 1
    else:
        lcfg = LocalizeConfig()
        odom = simulated_odometry_se3(ref, lcfg, np.random.default_rng([cfg.seed, 11]))
        n_sweeps = len(idx)
    # express the odometry in the world frame at the first pose (display; the metrics align anyway)
    odom = ref[0] @ np.linalg.inv(odom[0]) @ odom
    return FrontEnd(place=place, sweep_index=idx, odom=odom, reference=ref, n_sweeps=n_sweeps, kind=cfg.odometry)
