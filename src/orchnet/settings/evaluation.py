from __future__ import annotations

from orchnet.settings.base import Section


class EvalConfig(Section):
    """Evaluation settings (owned by orchnet.evaluation)."""

    top_n: list[int] = [1, 5, 10, 25]
