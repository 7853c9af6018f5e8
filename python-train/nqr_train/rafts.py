"""Normalized raft images of a farm, cut out with the ground-truth grid, as arrays.

This is the matching networks' data: every seeding raft with a known match, and
every grow raft at its first captures, warped to `cell_px` pixels per cell exactly
as the alignment pipeline does (`align.normalize`: one homography fitted to the
labelled vertices in the undistorted image, sampled through the lens model). Grow
rafts come in the raft's own orientation (labels follow the raft), so a 180° turn
is undone here and re-applied as augmentation.
Arrays are cached next to the farm (`DIR/cache/`) because cutting 1,000 rafts
takes a minute.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import align
from .dataset import Farm

CELL_PX = 32


@dataclass
class RaftSet:
    seeding: np.ndarray  # [S x H x W x 3] uint8 BGR, H = rows * cell_px
    seeding_ids: list[str]
    growing: np.ndarray  # [G x T x H x W x 3] uint8, T captures from the first
    growing_ids: list[str]
    grower_of: np.ndarray  # [G] grower index of each grow raft (for hard negatives)
    match: np.ndarray  # [S] index into growing of each seeding raft's match
    rows: int
    cols: int


def load(data: Path, captures: int = 1, cell_px: int = CELL_PX, progress: bool = True) -> RaftSet:
    data = Path(data)
    cache = data / "cache" / f"rafts-v2-c{captures}-px{cell_px}.npz"
    if cache.exists():
        z = np.load(cache)
        return RaftSet(
            z["seeding"], list(z["seeding_ids"]), z["growing"], list(z["growing_ids"]), z["grower_of"],
            z["match"], int(z["rows"]), int(z["cols"]),
        )  # fmt: skip
    farm = Farm.open(data)
    rows, cols = farm.rows, farm.cols
    lenses = align.lenses(farm)

    def cut(img, robot, vertices):
        H = align.raft_from_label_vertices(lenses[robot], np.array(vertices), rows, cols)
        return align.normalize(img, lenses[robot], H, rows, cols, cell_px)

    corr = farm.correspondence()
    truth = {p["seeding"]: f"{p['grower']}/{p['slot']}" for p in corr["pairs"]}
    by_raft: dict[str, list] = {}
    grower_names: dict[str, int] = {}
    for lab in tqdm(farm.growing_labels(), desc="bench images", disable=not progress):
        if lab["capture"] >= captures:
            continue
        img = farm.image(lab["image"])
        for r in lab["rafts"]:
            gid = f"{lab['robot']}/{r['slot']}"
            by_raft.setdefault(gid, []).append(cut(img, lab["robot"], r["vertices"]))
            grower_names.setdefault(lab["robot"], len(grower_names))
    growing_ids = sorted(by_raft)
    growing = np.stack([np.stack(by_raft[g]) for g in growing_ids])
    grower_of = np.array([grower_names[g.split("/")[0]] for g in growing_ids])
    index = {g: i for i, g in enumerate(growing_ids)}
    seeding, seeding_ids = [], []
    for lab in tqdm(farm.seeding_labels(), desc="seeding images", disable=not progress):
        if lab["raft"] not in truth:
            continue
        img = farm.image(lab["image"])
        seeding.append(cut(img, lab["robot"], lab["vertices"]))
        seeding_ids.append(lab["raft"])
    match = np.array([index[truth[s]] for s in seeding_ids])
    rs = RaftSet(np.stack(seeding), seeding_ids, growing, growing_ids, grower_of, match, rows, cols)
    cache.parent.mkdir(exist_ok=True)
    np.savez(cache, seeding=rs.seeding, seeding_ids=np.array(seeding_ids), growing=rs.growing,
             growing_ids=np.array(growing_ids), grower_of=grower_of, match=match, rows=rows, cols=cols)  # fmt: skip
    return rs
