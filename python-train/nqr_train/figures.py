"""Figures that are honest about empty sets: a metric over nothing is None (JSON null,
"n/a" in tables), never 0 or 100%. numpy only, so every tool can use them."""

from __future__ import annotations

import numpy as np


def pct(hits, n: int, nd: int = 1) -> float | None:
    """100 * hits / n rounded to `nd` places; None over an empty set (a metric over nothing is no figure)."""
    return None if n == 0 else round(100 * float(hits) / n, nd)


def mean(x, nd: int, scale: float = 1.0) -> float | None:
    """scale * mean(x) rounded to `nd` places; None over an empty set."""
    return None if len(x) == 0 else round(scale * float(np.mean(x)), nd)
