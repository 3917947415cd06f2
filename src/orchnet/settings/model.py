from __future__ import annotations

from typing import Literal

from orchnet.settings.base import Section


class ModelConfig(Section):
    """Network settings (owned by orchnet.models)."""

    backbone: Literal["pointnet", "resnet50"] = "pointnet"
    aggregator: Literal["mac", "spoc", "gem", "netvlad", "orchnet"] = "orchnet"
    num_points: int = 4096
    out_dim: int = 256
