"""Training the keypoint networks: BBox NN, Vertex NN (seeding and growing) and the seed detector.

Samples are cut from a farm's labels the way `align` will see them at run time:
box-net inputs are undistorted, downscaled images; vertex crops are warped from
corners with simulated box error (`corner_jitter_px`); seed windows come from
ground-truth normalized seeding rafts. Targets are rendered per step (CenterNet:
Gaussian heatmaps and sub-pixel offsets).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import align, augment
from .dataset import Farm
from .models.keypoints import KeypointNet, density_loss, density_target, focal_loss
from .train_matching import one_cycle


@dataclass
class KeypointTrainConf:
    steps: int = 1000
    batch: int = 8
    lr: float = 3e-3
    sigma: float = 1.0  # Gaussian of the heatmap targets, output pixels
    seed: int = 0
    threads: int = 2
    recolour: float = 0.0  # share of images hue-rotated (augment.recolour)
    invert: float = 0.0  # share of images turned negative (augment.invert)


@dataclass
class Sample:
    image: np.ndarray  # uint8 H x W x 3
    channels: list[np.ndarray]  # keypoints per heatmap channel, output pixels


def box_samples(dirs: list[Path], scale: int, progress: bool = True) -> dict[str, list[Sample]]:
    """Box-net samples per image kind ('growing' benches, 'seeding' single rafts)."""
    out: dict[str, list[Sample]] = {"growing": [], "seeding": []}
    for d in dirs:
        farm = Farm.open(d)
        lenses = align.lenses(farm)
        labels = [("growing", lab, lab["rafts"]) for lab in farm.growing_labels()]
        labels += [("seeding", lab, [lab]) for lab in farm.seeding_labels()]
        for kind, lab, rafts in tqdm(labels, desc=f"box samples {d.name}", disable=not progress, mininterval=5):
            lens = lenses[lab["robot"]]
            small, A = align.box_input(lens.undistort(farm.image(lab["image"])), scale)
            Ainv = np.linalg.inv(A)
            chans: list[list] = [[] for _ in range(align.BOX_HEATMAPS)]
            for r in rafts:
                c = align.to_output(align.apply_h(Ainv, align.image_order(lens.undistort_points(r["corners"]))))
                for k in range(4):
                    chans[k].append(c[k])
            out[kind].append(Sample(small, [np.array(p).reshape(-1, 2) for p in chans]))
    return out


def vertex_samples(
    dirs: list[Path], side: str, geo: align.CropGeometry, border: float, jitter_px: float, copies: int,
    seed: int, progress: bool = True,
) -> list[Sample]:  # fmt: skip
    """Vertex-net crops of every labelled raft on one side ('S' seeding, 'G' growing)."""
    rng = np.random.default_rng(seed)
    out = []
    grid = align.grid_points(geo.rows, geo.cols)
    for d in dirs:
        farm = Farm.open(d)
        lenses = align.lenses(farm)
        if side == "S":
            items = [(lab, lab) for lab in farm.seeding_labels()]
        else:
            items = [(lab, r) for lab in farm.growing_labels() for r in lab["rafts"]]
        cache: dict[str, np.ndarray] = {}
        for lab, r in tqdm(items, desc=f"vertex {side} samples {d.name}", disable=not progress, mininterval=5):
            lens = lenses[lab["robot"]]
            if lab["image"] not in cache:
                cache = {lab["image"]: farm.image(lab["image"])}
            img = cache[lab["image"]]
            corners = align.image_order(lens.undistort_points(r["corners"]))
            H_true = align.raft_from_label_vertices(lens, np.array(r["vertices"]), geo.rows, geo.cols)
            for _ in range(copies):
                noisy = corners + rng.normal(0, jitter_px, corners.shape)
                crop, H_box = align.crop_for(img, lens, align.raft_order(noisy), geo, border)
                to_crop = np.linalg.inv(H_box @ geo.crop_to_raft())
                pts = align.apply_h(to_crop, align.apply_h(H_true, grid))
                out.append(Sample(crop, [align.to_output(pts)]))
    return out


def seed_samples(
    dirs: list[Path], cell_px: int, window: int, per_raft: int, max_rafts: int, seed: int, progress: bool = True
) -> list[Sample]:
    """Windows of ground-truth normalized seeding rafts with their seeds, from the first
    `max_rafts` labels of each farm that have seeds (no seeds: not labelled, docs/dataset.md)."""
    rng = np.random.default_rng(seed)
    out = []
    for d in dirs:
        farm = Farm.open(d)
        lenses = align.lenses(farm)
        labels = [lab for lab in farm.seeding_labels() if lab.get("seeds")][:max_rafts]
        for lab in tqdm(labels, desc=f"seed samples {d.name}", disable=not progress, mininterval=5):
            lens = lenses[lab["robot"]]
            H = align.raft_from_label_vertices(lens, np.array(lab["vertices"]), farm.rows, farm.cols)
            raft = align.normalize(farm.image(lab["image"]), lens, H, farm.rows, farm.cols, cell_px)
            seeds = np.array([s[2:] for s in lab["seeds"]], np.float64).reshape(-1, 2) * cell_px - 0.5
            h, w = raft.shape[:2]
            for _ in range(per_raft):
                y0, x0 = int(rng.integers(0, h - window + 1)), int(rng.integers(0, w - window + 1))
                pts = seeds - (x0, y0)
                keep = (pts >= -2).all(1) & (pts < window + 2).all(1)
                win = raft[y0 : y0 + window, x0 : x0 + window].copy()
                out.append(Sample(win, [align.to_output(pts[keep])]))
    return out


def _flip(s: Sample, rng: np.random.Generator) -> Sample:
    """Random horizontal / vertical flip of a sample whose keypoints are all one kind."""
    img, pts = s.image, [p.copy() for p in s.channels]
    h, w = img.shape[0] // 2, img.shape[1] // 2  # output size
    if rng.random() < 0.5:
        img = img[:, ::-1]
        for p in pts:
            p[:, 0] = w - 1 - p[:, 0]
    if rng.random() < 0.5:
        img = img[::-1]
        for p in pts:
            p[:, 1] = h - 1 - p[:, 1]
    return Sample(np.ascontiguousarray(img), pts)


def _batch(samples: list[Sample], sigma: float, density: bool = False):
    h, w = samples[0].image.shape[0] // 2, samples[0].image.shape[1] // 2
    targets = [align.render_targets((h, w), s.channels, sigma) for s in samples]
    t = [torch.from_numpy(np.stack([tg[k] for tg in targets])) for k in range(3)]
    if density:
        t.append(torch.from_numpy(np.stack([density_target((h, w), s.channels[0]) for s in samples])))
    return torch.from_numpy(np.stack([s.image for s in samples])), t


def _photometric(x: torch.Tensor, rng: np.random.Generator, recolour: float = 0.0, invert: float = 0.0) -> torch.Tensor:
    """uint8 batch -> float batch with per-image channel gains, gamma and sensor noise
    (and a hue rotation of a `recolour` share of the images, the negative of an `invert` share)."""
    x = augment.invert(augment.recolour(x.float() / 255.0, rng, recolour), rng, invert)
    b = x.shape[0]
    gain = torch.from_numpy(rng.uniform(0.75, 1.25, (b, 1, 1, 3)).astype(np.float32))
    gamma = torch.from_numpy(rng.uniform(0.8, 1.25, (b, 1, 1, 1)).astype(np.float32))
    x = (x.clamp(1e-4, 1) ** gamma) * gain
    x = x + torch.randn_like(x) * float(rng.uniform(0, 0.03))
    return (x.clamp(0, 1) * 255.0).contiguous()


def train_net(
    net: KeypointNet, draw, conf: KeypointTrainConf, desc: str, log: Path | None = None, progress: bool = True
) -> tuple[KeypointNet, float]:
    """Generic loop: `draw(rng)` returns one batch (uint8 images, targets)."""
    torch.manual_seed(conf.seed)
    torch.set_num_threads(conf.threads)
    rng = np.random.default_rng(conf.seed)
    opt = torch.optim.AdamW(net.parameters(), lr=conf.lr, weight_decay=1e-4)
    sched = one_cycle(opt, conf.lr, conf.steps)
    nh = net.heatmaps
    history = []
    t0 = time.time()
    net.train()
    bar = tqdm(range(conf.steps), desc=desc, mininterval=5, disable=not progress)
    for step in bar:
        x, t = draw(rng)
        out = net(_photometric(x, rng, conf.recolour, conf.invert))
        heat, off, mask = t[:3]
        l_heat = focal_loss(out[:, :nh], heat)
        m = mask[:, None]
        l_off = ((out[:, nh : nh + 2] - off).abs() * m).sum() / m.sum().clamp(min=1)
        loss = l_heat + l_off
        if net.density:
            l_den = density_loss(out[:, nh + 2], t[3])
            loss = loss + l_den
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append((step, l_heat.item(), l_off.item(), *([l_den.item()] if net.density else [])))
        if step % 25 == 0:
            bar.set_postfix(heat=f"{l_heat.item():.3f}", off=f"{l_off.item():.3f}")
    seconds = time.time() - t0
    if log:
        log.write_text(json.dumps({"seconds": seconds, "history": history}) + "\n")
    return net.eval(), seconds


def drawer(samples: list[Sample] | dict[str, list[Sample]], batch: int, sigma: float, flips: bool,
           density: bool = False):  # fmt: skip
    """A batch sampler over one list of samples, or over several lists (one kind per batch)."""
    kinds = list(samples.values()) if isinstance(samples, dict) else [samples]
    # One image size per batch: within a kind, samples by size (cameras differ), each
    # size drawn in proportion to its samples.
    by_size = []
    for kind in kinds:
        sizes: dict[tuple, list[Sample]] = {}
        for s in kind:
            sizes.setdefault(s.image.shape, []).append(s)
        if sizes:
            groups = list(sizes.values())
            by_size.append((groups, np.array([len(g) for g in groups], np.float64) / len(kind)))

    def draw(rng: np.random.Generator):
        groups, weights = by_size[int(rng.integers(len(by_size)))]
        g = groups[int(rng.choice(len(groups), p=weights))] if len(groups) > 1 else groups[0]
        picked = [g[int(i)] for i in rng.integers(len(g), size=batch)]
        if flips:
            picked = [_flip(s, rng) for s in picked]
        return _batch(picked, sigma, density)

    return draw
