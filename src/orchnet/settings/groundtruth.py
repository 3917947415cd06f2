from __future__ import annotations

from pydantic import Field

from orchnet.settings.base import Section


class GroundTruthConfig(Section):
    """Loop ground truth (paper, section IV-B)."""

    r_th: float = Field(10.0, gt=0, description="positive radius in metres")
    window: int = Field(600, ge=0, description="frames just before an anchor excluded from its database")
    warmup: int = Field(0, ge=0, description="first frame index that may be an anchor")
