from __future__ import annotations

from orchnet.settings.base import Section


class TrainConfig(Section):
    """Training settings (owned by orchnet.train)."""

    epochs: int = 10
    lr: float = 1e-4
    weight_decay: float = 5e-4
    margin: float = 0.5
    negatives: int = 20
    seed: int = 0
