"""Matching by seeds against plants in the raft frame: the rule of nqr-core's
`seedplant` (docs/models.md, "Seed-plant matching"), for experiments and shared vectors.

Each side becomes a map of the raft's sub-patches (seeds counted per sub-patch; plant
cover per sub-patch, the grower's growth shares), blurred by a Gaussian of SIGMA
sub-patches with zero past the raft, centred and scaled to unit length; a flat map is
no pattern (None). Distance = 1 - correlation, the better of the grow raft as it lies
and turned 180°.
"""

from __future__ import annotations

import numpy as np

SUB = 5
SIGMA = 1.5
RADIUS = 5  # ceil(3 SIGMA)


def _kernel() -> np.ndarray:
    x = np.arange(-RADIUS, RADIUS + 1, dtype=np.float64)
    k = np.exp(-x * x / (2 * SIGMA * SIGMA))
    return k / k.sum()


def pattern(m: np.ndarray) -> np.ndarray | None:
    """A map [h x w] -> its pattern [h*w] float32, or None when flat."""
    m = np.asarray(m, np.float64)
    if not m.max() > m.min():
        return None
    k = _kernel()
    def blur(r):  # zero past the raft, for any length
        return np.convolve(r, k, mode="full")[RADIUS : RADIUS + len(r)]

    m = np.apply_along_axis(blur, 1, m)
    m = np.apply_along_axis(blur, 0, m)
    m = m.ravel() - m.mean()
    n = np.sqrt((m * m).sum())
    return None if not np.isfinite(n) or n < 1e-9 else (m / n).astype(np.float32)


def seed_map(seeds_uv: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Seeds [N x 2] (u, v), raft frame -> counts per sub-patch [rows*SUB x cols*SUB]."""
    h, w = rows * SUB, cols * SUB
    m = np.zeros((h, w))
    p = np.asarray(seeds_uv, np.float64).reshape(-1, 2) * SUB
    ok = np.isfinite(p).all(1) & (p[:, 0] >= 0) & (p[:, 1] >= 0) & (p[:, 0] < w) & (p[:, 1] < h)
    np.add.at(m, (p[ok, 1].astype(int), p[ok, 0].astype(int)), 1.0)
    return m


def plant_map(shares: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Cell-major growth shares [cells*25] -> cover per sub-patch [rows*SUB x cols*SUB]."""
    s = np.asarray(shares, np.float64).reshape(rows, cols, SUB, SUB)
    return s.transpose(0, 2, 1, 3).reshape(rows * SUB, cols * SUB)


def seed_pattern(seeds_uv: np.ndarray, rows: int, cols: int) -> np.ndarray | None:
    return pattern(seed_map(seeds_uv, rows, cols))


def plant_pattern(shares: np.ndarray, rows: int, cols: int) -> np.ndarray | None:
    s = np.asarray(shares, np.float64)
    if s.size != rows * cols * SUB * SUB or not np.isfinite(s).all():
        return None
    return pattern(plant_map(s, rows, cols))


def distance(seeds: np.ndarray, plants: np.ndarray) -> tuple[float, bool]:
    """(1 - correlation, turned) of the better reading of the grow raft."""
    if seeds.shape != plants.shape:
        return 1.0, False
    a, b = float(seeds.astype(np.float64) @ plants), float(seeds.astype(np.float64) @ plants[::-1])
    return (1.0 - b, True) if b > a else (1.0 - a, False)


def distances(seeds: list[np.ndarray | None], plants: list[np.ndarray | None]) -> np.ndarray:
    """[queries x candidates] distances, the better reading; inf where a side has no pattern."""
    d = np.full((len(seeds), len(plants)), np.inf)
    ok_p = [i for i, p in enumerate(plants) if p is not None]
    if not ok_p:
        return d
    P = np.stack([plants[i] for i in ok_p]).astype(np.float64)
    for q, s in enumerate(seeds):
        if s is not None:
            s = s.astype(np.float64)
            d[q, ok_p] = 1.0 - np.maximum(P @ s, P[:, ::-1] @ s)
    return d
