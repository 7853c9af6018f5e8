"""Colour randomization shared by the detectors' training loops.

A real farm's crops, soil and light need not be any colour the simulator drew: red
and purple crops, black foam, LED tints. `recolour` turns a share of a batch's
images about the grey axis of RGB by a random angle (a hue rotation that keeps
brightness), so a network cannot use "green" for "plant" and must use shape,
texture and contrast with the cell around it. `invert` turns a share of them into
their negatives: walls darker than the soil (black foam) as well as lighter, so a
grid is found by its lines whichever way round their contrast runs.
"""

from __future__ import annotations

import numpy as np
import torch


def hue_rotation(angle: float) -> np.ndarray:
    """3 x 3 rotation of RGB about the grey axis (1, 1, 1) by `angle` radians (Rodrigues)."""
    k = np.ones(3) / np.sqrt(3.0)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * (kx @ kx)


def recolour(x: torch.Tensor, rng: np.random.Generator, share: float) -> torch.Tensor:
    """Float batch [B x H x W x 3] (any scale): `share` of its images hue-rotated by a
    uniform angle, the rest untouched. Channel order does not matter (the grey axis is
    the same in BGR)."""
    if share <= 0:
        return x
    b = x.shape[0]
    mats = np.stack([hue_rotation(rng.uniform(0, 2 * np.pi)) if rng.random() < share else np.eye(3)
                     for _ in range(b)]).astype(np.float32)  # fmt: skip
    return torch.einsum("bhwc,bdc->bhwd", x, torch.from_numpy(mats))


def invert(x: torch.Tensor, rng: np.random.Generator, share: float) -> torch.Tensor:
    """Float batch [B x H x W x 3] in [0, 1]: `share` of its images turned negative
    (1 - x), the rest untouched. Draws nothing from `rng` when `share` is 0."""
    if share <= 0:
        return x
    flip = torch.from_numpy(rng.random(x.shape[0]) < share)[:, None, None, None]
    return torch.where(flip, 1.0 - x, x)
