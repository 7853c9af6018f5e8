"""A contact sheet of a farm, so a person can see what the simulator makes.

Top: a seeding image and a bench image. Bottom: one matched pair of normalized
rafts — the seeding raft, and the same raft on its bench at the first and the last
capture — cut out with the ground-truth grid.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..dataset import Farm, normalize_raft

CELL_PX = 32


def _fit(img: np.ndarray, width: int) -> np.ndarray:
    h = int(round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((28, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def _hstack(imgs: list[np.ndarray], gap: int = 8) -> np.ndarray:
    h = max(i.shape[0] for i in imgs)
    padded = []
    for i in imgs:
        pad = np.full((h, i.shape[1] + gap, 3), 255, np.uint8)
        pad[: i.shape[0], : i.shape[1]] = i
        padded.append(pad)
    return np.hstack(padded)


def contact_sheet(data: Path, pair_index: int = 0) -> np.ndarray:
    farm = Farm.open(data)
    rows, cols = farm.rows, farm.cols
    pairs = farm.correspondence()["pairs"]
    if not pairs:
        raise ValueError(f"{data}: no matched raft pair to show")
    pair = pairs[pair_index % len(pairs)]
    seed_lab = next(lab for lab in farm.seeding_labels() if lab["raft"] == pair["seeding"])
    grows = [lab for lab in farm.growing_labels() if lab["robot"] == pair["grower"]]
    first, last = grows[0], grows[-1]
    seed_img = farm.image(seed_lab["image"])
    bench_img = farm.image(first["image"])
    top = _hstack(
        [
            _caption(_fit(seed_img, 560), f"seeding image {seed_lab['image']}"),
            _caption(_fit(bench_img, 840), f"bench image {first['image']} (t = 10 d)"),
        ]
    )

    def raft_of(lab):
        r = next(r for r in lab["rafts"] if r["slot"] == pair["slot"])
        return normalize_raft(farm.image(lab["image"]), np.array(r["vertices"]), rows, cols, CELL_PX)

    seed_norm = normalize_raft(seed_img, np.array(seed_lab["vertices"]), rows, cols, CELL_PX)
    turned = " (lay turned 180 deg)" if pair["rotated_180"] else ""
    bottom = _hstack(
        [
            _caption(seed_norm, f"normalized seeding raft {pair['seeding']}"),
            _caption(raft_of(first), f"same raft on {pair['grower']} slot {pair['slot']}, first capture{turned}"),
            _caption(raft_of(last), f"last capture {last['time'][:10]}"),
        ]
    )
    width = max(top.shape[1], bottom.shape[1])

    def pad(img):
        out = np.full((img.shape[0], width, 3), 255, np.uint8)
        out[:, : img.shape[1]] = img
        return out

    return np.vstack([pad(top), np.full((10, width, 3), 255, np.uint8), pad(bottom)])


def main(data: Path, out: Path, pair_index: int = 0) -> Path:
    sheet = contact_sheet(data, pair_index)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise OSError(f"{out}: could not write PNG")
    return out
