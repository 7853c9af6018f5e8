"""Training the plant-pixel network (models/plants.py) on plant cover per sub-patch,
and per pixel where the farm has plant masks.

Samples are grow rafts normalized with their labelled vertices at `cell_px` px per
cell, with the farm's cover of each sub-patch at that capture (truth/growth.npz,
docs/dataset.md). The loss compares the network's mean plant probability over each
sub-patch with that cover; where a plant mask is there too
(truth/plant_masks/<grower>/<capture>-<slot>.png), each output pixel is also fitted
to the mask's share under it. Cover alone lets the network spread probability over a
sub-patch (it learned leaf edges and missed leaf interiors: docs/models.md).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as nnf
from tqdm import tqdm

from . import align, augment
from .dataset import DatasetError, Farm
from .models.plants import STRIDE, PlantNet
from .train_matching import one_cycle

SUB = 5  # sub-patches per cell side


@dataclass
class PlantSample:
    raft: np.ndarray  # uint8 [rows*cell_px x cols*cell_px x 3] BGR
    cover: np.ndarray  # float32 [rows*5 x cols*5]
    mask: np.ndarray | None = None  # float32 plant share per output pixel [H/2 x W/2], if labelled


def cover_of(path: Path) -> dict[str, np.ndarray]:
    """grow raft id -> cover [captures x rows x cols x 5 x 5] from a truth/growth.npz."""
    try:
        z = np.load(path)
        return {str(g): c.astype(np.float32) for g, c in zip(z["grow_raft"], z["coverage"], strict=True)}
    except (OSError, KeyError, ValueError) as e:
        raise DatasetError(f"{path}: not a growth truth file ({e})") from None


def plant_samples(dirs: list[Path], cell_px: int, max_captures: int, progress: bool = True) -> list[PlantSample]:
    """Every labelled grow raft of the farms' first `max_captures` bench images per grower."""
    out = []
    for d in dirs:
        farm = Farm.open(d)
        cover = cover_of(Path(d) / "truth" / "growth.npz")
        lenses = align.lenses(farm)
        labels = [lab for lab in farm.growing_labels() if lab["capture"] < max_captures]
        for lab in tqdm(labels, desc=f"plant samples {Path(d).name}", disable=not progress, mininterval=5):
            img, lens = farm.image(lab["image"]), lenses[lab["robot"]]
            for r in lab["rafts"]:
                c = cover.get(f"{lab['robot']}/{r['slot']}")
                if c is None or lab["capture"] >= len(c):
                    continue
                H = align.raft_from_label_vertices(lens, np.array(r["vertices"]), farm.rows, farm.cols)
                raft = align.normalize(img, lens, H, farm.rows, farm.cols, cell_px)
                cov = c[lab["capture"]].transpose(0, 2, 1, 3).reshape(farm.rows * SUB, farm.cols * SUB)
                mask = plant_mask(Path(d), lab["robot"], lab["capture"], r["slot"], raft.shape[:2])
                out.append(PlantSample(raft, np.ascontiguousarray(cov), mask))
    if not out:
        raise DatasetError(f"{[str(d) for d in dirs]}: no grow rafts with plant cover")
    return out


def plant_mask(farm: Path, robot: str, capture: int, slot: int, shape: tuple[int, int]) -> np.ndarray | None:
    """A grow raft's plant mask at the network's output resolution, or None when not labelled."""
    path = farm / "truth" / "plant_masks" / robot / f"{capture:04d}-{slot}.png"
    if not path.exists():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None or m.shape != shape:
        raise DatasetError(f"{path}: not a {shape[1]}x{shape[0]} plant mask")
    h, w = shape[0] // STRIDE, shape[1] // STRIDE
    return cv2.resize(m.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_AREA)


def _window(s: PlantSample, cells: int, cell_px: int, rng: np.random.Generator):
    """A window of `cells` x `cells` cells at a random sub-patch offset, randomly flipped."""
    sp = cell_px // SUB
    n = cells * SUB
    rows, cols = s.cover.shape
    i, j = int(rng.integers(0, rows - n + 1)), int(rng.integers(0, cols - n + 1))
    img = s.raft[i * sp : (i + n) * sp, j * sp : (j + n) * sp]
    cov = s.cover[i : i + n, j : j + n]
    q = sp // STRIDE
    mask = s.mask[i * q : (i + n) * q, j * q : (j + n) * q] if s.mask is not None else np.full((n * q, n * q), -1.0)
    if rng.random() < 0.5:
        img, cov, mask = img[:, ::-1], cov[:, ::-1], mask[:, ::-1]
    if rng.random() < 0.5:
        img, cov, mask = img[::-1], cov[::-1], mask[::-1]
    return np.ascontiguousarray(img), np.ascontiguousarray(cov), np.ascontiguousarray(mask, np.float32)


def photometric(x: torch.Tensor, rng: np.random.Generator, recolour: float = 0.0) -> torch.Tensor:
    """uint8 batch -> float batch with exposure, a small white-balance drift, gamma and
    sensor noise. Milder per channel than the keypoint networks' augmentation: a 25%
    gain per channel turns soil green, and colour is what tells plant from soil on a
    farm of one look. `recolour` hue-rotates that share of the images, for models meant
    for any look (augment.recolour)."""
    x = augment.recolour(x.float() / 255.0, rng, recolour)
    b = x.shape[0]
    gain = rng.uniform(0.8, 1.2, (b, 1, 1, 1)) * rng.normal(1.0, 0.04, (b, 1, 1, 3))
    gamma = torch.from_numpy(rng.uniform(0.85, 1.15, (b, 1, 1, 1)).astype(np.float32))
    x = (x.clamp(1e-4, 1) ** gamma) * torch.from_numpy(gain.astype(np.float32))
    x = x + torch.randn_like(x) * float(rng.uniform(0, 0.03))
    return (x.clamp(0, 1) * 255.0).contiguous()


def sub_patch_cover(logits: torch.Tensor, cell_px: int) -> torch.Tensor:
    """Mean plant probability over each sub-patch: [B x 1 x H/2 x W/2] -> [B x rows*5 x cols*5]."""
    k = cell_px // SUB // STRIDE
    return nnf.avg_pool2d(torch.sigmoid(logits), k)[:, 0]


def train(samples: list[PlantSample], width: int, context: bool, cell_px: int, steps: int, batch: int, lr: float,
          seed: int, window_cells: int = 3, log: Path | None = None,
          recolour: float = 0.0) -> tuple[PlantNet, float]:  # fmt: skip
    torch.manual_seed(seed)
    torch.set_num_threads(2)
    rng = np.random.default_rng(seed)
    net = PlantNet(width, context)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = one_cycle(opt, lr, steps)
    history, t0 = [], time.time()
    net.train()
    bar = tqdm(range(steps), desc="plants", mininterval=5)
    for step in bar:
        picked = [_window(samples[int(k)], window_cells, cell_px, rng) for k in rng.integers(len(samples), size=batch)]
        x = photometric(torch.from_numpy(np.stack([p[0] for p in picked])), rng, recolour)
        target = torch.from_numpy(np.stack([p[1] for p in picked]))
        logits = net(x)
        pred = sub_patch_cover(logits, cell_px).clamp(1e-4, 1 - 1e-4)
        loss = nnf.binary_cross_entropy(pred, target)
        mask = torch.from_numpy(np.stack([p[2] for p in picked]))
        labelled = mask >= 0  # -1: no mask for this sample
        if labelled.any():
            per_px = nnf.binary_cross_entropy_with_logits(logits[:, 0], mask.clamp(min=0), reduction="none")
            loss = loss + per_px[labelled].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        mae = (pred - target).abs().mean().item()
        history.append((step, loss.item(), mae))
        if step % 25 == 0:
            bar.set_postfix(loss=f"{loss.item():.3f}", mae=f"{mae:.3f}")
    seconds = time.time() - t0
    if log:
        log.write_text(json.dumps({"seconds": seconds, "history": history}) + "\n")
    return net.eval(), seconds
