from __future__ import annotations

from orchnet.settings.base import Section


class LocalizeConfig(Section):
    """AMCL localisation settings (owned by orchnet.localize)."""

    particles: int = 500
