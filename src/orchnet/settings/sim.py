from __future__ import annotations

from orchnet.settings.base import Section


class SimConfig(Section):
    """Orchard simulator settings (owned by orchnet.sim)."""

    rows: int = 6
    row_length_m: float = 40.0
