"""Patch locations of a pass: the rule seeders and growers share without talking.

Pass c of protocol seed s uses the first P cells of a Fisher-Yates shuffle of
0 .. rows*cols-1 driven by SplitMix64 seeded with s * 2^32 + c, sorted ascending.
Everything is 64-bit unsigned arithmetic, so the Rust side (nqr-core) reproduces
it bit for bit; docs/models.md states the same rule. Cells are numbered row-major
(cell (r, c) is r * cols + c) in the raft's own orientation.
"""

from __future__ import annotations

MASK = (1 << 64) - 1
PROTOCOL_SEED = 20231  # any fixed number; changing it changes every code on the farm


def splitmix64(state: int) -> tuple[int, int]:
    """One SplitMix64 step: (new state, output)."""
    state = (state + 0x9E3779B97F4A7C15) & MASK
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return state, z ^ (z >> 31)


def pass_locations(c: int, cells: int, patches: int, seed: int = PROTOCOL_SEED) -> list[int]:
    """The `patches` cell indices (ascending) of pass `c` on a raft of `cells` cells."""
    if not 0 < patches <= cells:
        raise ValueError(f"patches must be in 1..{cells}, got {patches}")
    if c < 0 or seed < 0:
        raise ValueError("pass index and seed must be non-negative")
    order = list(range(cells))
    state = ((seed << 32) + c) & MASK
    # Fisher-Yates from the end; j uniform in [0, i] by modulo (bias < 2^-50 for these sizes).
    for i in range(cells - 1, 0, -1):
        state, r = splitmix64(state)
        j = r % (i + 1)
        order[i], order[j] = order[j], order[i]
    return sorted(order[:patches])


def rotated_180(cell: int, rows: int, cols: int) -> int:
    """Index of the same physical cell when the raft is read turned 180°."""
    return rows * cols - 1 - cell
