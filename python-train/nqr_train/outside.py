"""A second farm renderer, written apart from the simulator (`nqr_train.sim`) and sharing
none of its drawing code, to check that a model or a figure holds on a look the
simulator cannot draw.

What it draws that the simulator does not:
- depth: rafts are drawn in millimetres, as layers at their heights (bench, soil, the
  cell walls in slices up to their top, leaves above), each ray-traced to its own plane,
  so a tilted camera sees the walls' sides, soil hidden behind walls and leaves shifted
  off their seeds (parallax);
- light from one side: the walls and leaves cast shadows on the soil, the soil is darker
  in the cells' corners, the rafts cast shadows on the bench;
- trays of coloured plastic (blue, green, orange, teal) with worn stains, rockwool,
  coco and peat soils drawn from fibres and crumbs, seedlings with cotyledons and true
  leaves;
- cameras of another kind: 1640 x 1232 grower images (a Pi camera's binned mode) with a
  wider lens and up to 10 degrees of tilt, cos^4 falloff, defocus, sharpening, shot
  noise.

The farm is written in the dataset format (docs/dataset.md) with full labels and the
correspondence, so `nqr-tools eval`, `nqr-train adapt` and `nqr-train label` read it as
they read a real farm's export.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import cv2
import numpy as np

from . import parallel
from .dataset import DATASET_VERSION

EPOCH = datetime(2026, 3, 2, 6, 0, tzinfo=UTC)
SEEDERS = 2
BENCH = (2, 5)
SEED_IMAGE = (1280, 960)
GROW_IMAGE = (1640, 1232)
TEX_PX_PER_MM = 2.4  # raft textures; above both cameras' resolution on the raft
LOST_SHARE = 0.05  # seeded rafts that never reach a bench
UNSEEN_SHARE = 0.05  # bench rafts with no seeding image

TRAYS = {  # BGR in [0, 1]
    "blue": (0.62, 0.38, 0.16),
    "green": (0.30, 0.52, 0.28),
    "orange": (0.15, 0.45, 0.85),
    "teal": (0.55, 0.50, 0.12),
}
SOILS = {
    "rockwool": ((0.45, 0.62, 0.72), "fibre"),
    "coco": ((0.16, 0.25, 0.40), "fibre"),
    "peat": ((0.10, 0.15, 0.22), "crumb"),
}
CROPS = {  # leaf BGR, leaf length at full rate (mm), seed BGR
    "lettuce": ((0.25, 0.72, 0.45), 11.0, (0.55, 0.62, 0.66)),
    "basil": ((0.12, 0.42, 0.10), 9.0, (0.05, 0.05, 0.06)),
    "kale": ((0.35, 0.50, 0.30), 10.0, (0.10, 0.16, 0.22)),
}


@dataclass
class Tray:
    """What every raft of one farm shares."""

    rows: int
    cols: int
    pitch: float  # mm per cell
    wall: float  # wall thickness, mm
    height: float  # wall top above the soil, mm
    border: float  # foam border, mm
    colour: np.ndarray
    soil: str
    crop: str
    bench_colour: np.ndarray
    light: np.ndarray  # shadow offset on the soil per mm of height (x, y)

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.cols * self.pitch + 2 * self.border, self.rows * self.pitch + 2 * self.border

    def raft_mm(self, uv: np.ndarray) -> np.ndarray:
        """Raft frame (cell widths from the grid origin) -> mm from the outline's origin corner."""
        return (np.asarray(uv, np.float64)) * self.pitch + self.border


def make_tray(seed: int, rows: int, cols: int) -> Tray:
    rng = np.random.default_rng([seed, 1])
    light = rng.uniform(0.15, 0.45) * np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
    return Tray(
        rows=rows,
        cols=cols,
        pitch=rng.uniform(22, 28),
        wall=rng.uniform(1.8, 3.5),
        height=rng.uniform(4, 9),
        border=rng.uniform(6, 10),
        colour=np.array(TRAYS[rng.choice(sorted(TRAYS))]),
        soil=str(rng.choice(sorted(SOILS))),
        crop=str(rng.choice(sorted(CROPS))),
        bench_colour=np.array([(0.80, 0.80, 0.78), (0.25, 0.28, 0.27), (0.62, 0.60, 0.58)][rng.integers(3)]),
        light=light,
    )


@dataclass
class Raft:
    """One physical raft: what stays the same from the seeder to the bench."""

    seeds: np.ndarray  # N x 2, raft frame (u, v)
    germinated: np.ndarray
    rate: np.ndarray
    specks: np.ndarray  # M x 3: u, v, radius mm (perlite)
    speck_kept: np.ndarray  # M: still visible on the bench
    stains: np.ndarray  # K x 4: u, v, radius mm, darkness
    jostle: np.ndarray  # N x 2: seedling offset from its seed (mm), from handling


def make_raft(seed: int, tray: Tray, index: int) -> Raft:
    rng = np.random.default_rng([seed, 2, index])
    per_cell = rng.poisson(1.4, tray.rows * tray.cols)
    cells = np.repeat(np.arange(tray.rows * tray.cols), per_cell)
    centre = np.stack([cells % tray.cols + 0.5, cells // tray.cols + 0.5], 1)
    stray = rng.random(len(cells)) < 0.15
    off = np.where(stray[:, None], rng.uniform(-0.38, 0.38, (len(cells), 2)), rng.normal(0, 0.07, (len(cells), 2)))
    seeds = centre + np.clip(off, -0.4, 0.4)
    m = rng.integers(15, 40)
    k = rng.integers(4, 14)
    return Raft(
        seeds=seeds,
        germinated=rng.random(len(seeds)) < 0.85,
        rate=rng.lognormal(0, 0.3, len(seeds)),
        specks=np.stack([rng.uniform(0, tray.cols, m), rng.uniform(0, tray.rows, m), rng.uniform(0.4, 1.1, m)], 1),
        speck_kept=rng.random(m) < 0.6,
        stains=np.stack(
            [
                rng.uniform(-0.3, tray.cols + 0.3, k),
                rng.uniform(-0.3, tray.rows + 0.3, k),
                rng.uniform(1.0, 4.0, k),
                rng.uniform(0.15, 0.45, k),
            ],
            1,
        ),
        jostle=rng.normal(0, 0.8, (len(seeds), 2)),
    )


# ---------------------------------------------------------------- raft textures


def _noise(rng: np.random.Generator, shape: tuple[int, int], cells: float) -> np.ndarray:
    """Smooth value noise in [-1, 1] with about `cells` features across the width."""
    h, w = shape
    g = rng.uniform(-1, 1, (max(2, int(cells * h / w) + 2), int(cells) + 2)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def _soil(rng: np.random.Generator, tray: Tray, shape: tuple[int, int], moisture: np.ndarray) -> np.ndarray:
    base, kind = SOILS[tray.soil]
    h, w = shape
    img = np.ones((h, w, 3), np.float32) * np.array(base, np.float32)
    img *= (1 + 0.12 * _noise(rng, shape, 30))[..., None]
    # Fibres (short strokes) or crumbs (dots), in a few shades, each shade drawn in one call.
    n = int(h * w / (25 if kind == "fibre" else 60))
    pts = rng.uniform(0, 1, (n, 2)) * (w, h)
    if kind == "fibre":
        ang = rng.uniform(0, math.pi, n)
        ends = pts + np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(2, 9, n)[:, None] * TEX_PX_PER_MM
        thick = np.ones(n, int)
    else:
        ends = pts
        thick = rng.integers(2, 6, n)
    shade = rng.integers(0, 6, n)
    for k in range(6):
        for t in np.unique(thick):
            sel = (shade == k) & (thick == t)
            lines = np.stack([pts[sel], ends[sel]], 1).round().astype(np.int32)
            colour = tuple(float(c * (0.6 + 0.16 * k)) for c in base)
            cv2.polylines(img, list(lines), False, colour, int(t))
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    return img * (1 - 0.3 * np.clip(moisture, 0, 1))[..., None]


def _pt(p) -> tuple[int, int]:
    return round(float(p[0])), round(float(p[1]))


def _to_px(tray: Tray, uv: np.ndarray) -> np.ndarray:
    return tray.raft_mm(uv) * TEX_PX_PER_MM - 0.5


def _walls(tray: Tray, shape: tuple[int, int]) -> np.ndarray:
    """Mask of the wall tops and the border in raft texture pixels."""
    h, w = shape
    mask = np.ones((h, w), np.float32)
    t = tray.wall / 2 * TEX_PX_PER_MM
    for r in range(tray.rows):
        for c in range(tray.cols):
            a = _to_px(tray, np.array([c, r]))
            b = _to_px(tray, np.array([c + 1, r + 1]))
            cv2.rectangle(mask, (int(round(a[0] + t)), int(round(a[1] + t))),
                          (int(round(b[0] - t)), int(round(b[1] - t))), 0.0, -1)  # fmt: skip
    return cv2.GaussianBlur(mask, (0, 0), 0.5)


def _leaf(img: np.ndarray, alpha: np.ndarray, base: np.ndarray, ang: float, length: float, width: float,
          colour: np.ndarray) -> None:  # fmt: skip
    t = np.linspace(0, 1, 12)
    half = width * np.sin(np.pi * t) ** 0.7 / 2
    along = np.stack([np.cos(ang), np.sin(ang)])
    across = np.stack([-np.sin(ang), np.cos(ang)])
    left = base + np.outer(t * length, along) + np.outer(half, across)
    right = base + np.outer(t * length, along) - np.outer(half, across)
    poly = np.concatenate([left, right[::-1]]).round().astype(np.int32)
    cv2.fillPoly(img, [poly], tuple(float(c) for c in colour))
    cv2.fillPoly(alpha, [poly], 1.0)
    tip = (base + along * length * 0.8).round().astype(np.int32)
    cv2.line(img, _pt(base), _pt(tip), tuple(float(c * 0.8) for c in colour), 1)


PLANT_LEVELS = (4.0, 10.0, 18.0)  # mm above the soil: leaves are drawn on the nearest of these


def raft_layers(tray: Tray, raft: Raft, view: str, age: float, light: np.ndarray, rng: np.random.Generator) -> list:
    """The raft's layers, lowest first: (height above the soil in mm, BGR, alpha) in raft
    texture pixels (TEX_PX_PER_MM, origin at the outline's corner). `light`: the farm's
    shadow offset per mm of height (`Tray.light`, world) turned into this raft's frame."""
    wmm, hmm = tray.size_mm
    shape = (int(round(hmm * TEX_PX_PER_MM)), int(round(wmm * TEX_PX_PER_MM)))
    moisture = 0.5 + 0.5 * _noise(rng, shape, 4)
    soil = _soil(rng, tray, shape, moisture)
    for u, v, r in raft.specks[raft.speck_kept | (view == "seed")]:
        p = _to_px(tray, np.array([u, v]))
        cv2.circle(soil, _pt(p), max(1, round(r * TEX_PX_PER_MM)), (0.92, 0.93, 0.95), -1)
    walls = _walls(tray, shape)
    plants = [(np.zeros(shape + (3,), np.float32), np.zeros(shape, np.float32)) for _ in PLANT_LEVELS]
    leaf_colour, leaf_mm, seed_colour = CROPS[tray.crop]
    if view == "seed":
        for (u, v), a in zip(raft.seeds, rng.uniform(0, math.pi, len(raft.seeds)), strict=True):
            p = _to_px(tray, np.array([u, v]))
            ax = (max(1, int(0.8 * TEX_PX_PER_MM)), max(1, int(0.5 * TEX_PX_PER_MM)))
            cv2.ellipse(soil, _pt(p), ax, math.degrees(a), 0, 360, seed_colour, -1)
    else:
        grown = np.clip((age - 3) / 9, 0, 1.4)
        for i in np.flatnonzero(raft.germinated):
            length = leaf_mm * raft.rate[i] * grown * rng.uniform(0.9, 1.1)
            if length < 1.5:
                continue
            level = int(np.argmin([abs(z - length * 1.3) for z in PLANT_LEVELS]))
            img, alpha = plants[level]
            base = _to_px(tray, raft.seeds[i]) + raft.jostle[i] * TEX_PX_PER_MM
            colour = np.array(leaf_colour) * rng.uniform(0.85, 1.15)
            a0 = rng.uniform(0, 2 * math.pi)
            px = length * TEX_PX_PER_MM
            for k in range(2):  # cotyledons
                _leaf(img, alpha, base, a0 + k * math.pi, px * 0.6, px * 0.4, colour * 1.1)
            if grown > 0.7:  # the first true leaves
                for k in range(2):
                    _leaf(img, alpha, base, a0 + math.pi / 2 + k * math.pi, px, px * 0.55, colour)
    # Shadows: of the walls and the leaves, cast along the light onto the soil.
    shade = np.ones(shape, np.float32)
    for z, mask in [(tray.height, walls)] + [(z, a) for z, (_, a) in zip(PLANT_LEVELS, plants, strict=True)]:
        dx, dy = light * z * TEX_PX_PER_MM
        moved = cv2.warpAffine(mask, np.float32([[1, 0, dx], [0, 1, dy]]), (shape[1], shape[0]))
        shade *= 1 - 0.45 * moved
    shade *= 1 - 0.3 * cv2.GaussianBlur(walls, (0, 0), tray.pitch * 0.12 * TEX_PX_PER_MM)  # the cells' corners
    soil *= shade[..., None]
    colour = np.ones(shape + (3,), np.float32) * tray.colour.astype(np.float32)
    colour *= (1 + 0.05 * _noise(rng, shape, 40))[..., None]
    for u, v, r, d in raft.stains:
        stain = np.zeros(shape, np.float32)
        p = _to_px(tray, np.array([u, v]))
        cv2.circle(stain, _pt(p), round(r * TEX_PX_PER_MM), d, -1)
        colour *= 1 - cv2.GaussianBlur(stain, (0, 0), 2.0)[..., None]
    layers = [(0.0, soil, np.ones(shape, np.float32))]
    slices = 5
    for k in range(slices):  # the walls' sides, darker towards the soil, then their tops
        z = tray.height * k / (slices - 1)
        layers.append((z, colour * (0.45 + 0.35 * k / (slices - 1) if k < slices - 1 else 1.0), walls))
    layers += [(z, img, a) for z, (img, a) in zip(PLANT_LEVELS, plants, strict=True) if a.any()]
    return layers


# ---------------------------------------------------------------- cameras


@dataclass
class Camera:
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray  # world -> camera
    C: np.ndarray  # camera centre in world mm; world z points down, into the bench

    def calibration(self) -> dict:
        return {"model": "opencv-pinhole", "width": self.width, "height": self.height,
                "K": self.K.tolist(), "dist": self.dist.tolist()}  # fmt: skip

    def project(self, xyz: np.ndarray) -> np.ndarray:
        rvec, _ = cv2.Rodrigues(self.R)
        tvec = -self.R @ self.C
        img, _ = cv2.projectPoints(np.asarray(xyz, np.float64).reshape(-1, 1, 3), rvec, tvec, self.K, self.dist)
        return img.reshape(-1, 2)

    def rays(self) -> np.ndarray:
        """World direction of every pixel's ray [H x W x 3]: undistorted on a grid of every
        4th pixel and interpolated between (the field is smooth; 4x16 fewer iterations)."""
        step = 4
        gu = np.arange(0, self.width + step, step, dtype=np.float64)
        gv = np.arange(0, self.height + step, step, dtype=np.float64)
        u, v = np.meshgrid(gu, gv)
        pix = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
        n = cv2.undistortPoints(pix, self.K, self.dist, None, None, None, crit).reshape(len(gv), len(gu), 2)
        mx, my = np.meshgrid(
            np.arange(self.width, dtype=np.float32) / step, np.arange(self.height, dtype=np.float32) / step
        )
        n = cv2.remap(n.astype(np.float32), mx, my, cv2.INTER_LINEAR).astype(np.float64)
        d = np.concatenate([n, np.ones(n.shape[:2] + (1,))], 2) @ self.R  # R^T d per pixel
        return d


_RAYS: dict = {}  # a worker's seeder cameras: the same for every seeding image


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.array([rx, ry, rz], np.float64))
    return R


def make_camera(rng: np.random.Generator, size: tuple[int, int], px_per_mm: float, distance: float,
                tilt_deg: float, k1: tuple[float, float]) -> Camera:  # fmt: skip
    w, h = size
    f = px_per_mm * distance
    cx, cy = w / 2 - 0.5 + rng.normal(0, 6), h / 2 - 0.5 + rng.normal(0, 6)
    K = np.array([[f, 0, cx], [0, f * (1 + rng.normal(0, 0.003)), cy], [0, 0, 1]])
    r2 = (w / 2 / f) ** 2  # the coefficients are drawn for the image's half width
    c1 = rng.uniform(*k1) / r2
    # k2 > 0.45 k1^2 keeps the radial polynomial growing at every radius (no ray folds back).
    dist = np.array([c1, 0.45 * c1**2 * rng.uniform(1.05, 1.6), *rng.normal(0, 3e-4, 2), 0.0])
    r = np.linspace(0, 3.0, 3000)
    rd = r * (1 + dist[0] * r**2 + dist[1] * r**4)
    reach = np.flatnonzero(rd >= math.hypot(w, h) / 2 / f)
    if not len(reach) or not (np.diff(rd[: reach[0] + 1]) > 0).all():
        raise ValueError(f"lens k1 {dist[0]:.3f}, k2 {dist[1]:.3f} folds inside the image")
    tilt = np.deg2rad(tilt_deg)
    R = _rotation(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.normal(0, 0.03))
    # Aim at the world origin from `distance` along the tilted axis.
    C = -distance * R.T @ np.array([0.0, 0.0, 1.0])
    return Camera(w, h, K, dist, R, C)


def render(cam: Camera, rays: np.ndarray, items: list, background: tuple) -> np.ndarray:
    """Trace every pixel to each layer's plane, lowest first, and composite.

    `items`: (z_world, BGR, alpha, A, roi) with A the 2x3 map from world (x, y) mm to the
    layer's texture pixels and roi the image box (x0, y0, x1, y1) it can reach, or None;
    z_world grows into the bench, so higher layers have smaller z."""
    out = np.ones((cam.height, cam.width, 3), np.float32) * np.array(background, np.float32)
    for z, img, alpha, A, roi in sorted(items, key=lambda it: -it[0]):
        x0, y0, x1, y1 = roi or (0, 0, cam.width, cam.height)
        r = rays[y0:y1, x0:x1]
        lam = (z - cam.C[2]) / r[..., 2]
        X = cam.C[0] + lam * r[..., 0]
        Y = cam.C[1] + lam * r[..., 1]
        mx = (A[0, 0] * X + A[0, 1] * Y + A[0, 2]).astype(np.float32)
        my = (A[1, 0] * X + A[1, 1] * Y + A[1, 2]).astype(np.float32)
        a = cv2.remap(alpha, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if not a.any():
            continue
        rgb = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        view = out[y0:y1, x0:x1]
        view[:] = view * (1 - a[..., None]) + rgb * a[..., None]
    return out


def _roi(tray: Tray, cam: Camera, fwd: np.ndarray) -> tuple[int, int, int, int]:
    """The image box a raft's layers can reach: its outline from the bench to above the leaves."""
    wmm, hmm = tray.size_mm
    t = np.linspace(0, 1, 9)
    edge = np.concatenate([np.stack([t * wmm, 0 * t], 1), np.stack([t * wmm, hmm + 0 * t], 1),
                           np.stack([0 * t, t * hmm], 1), np.stack([wmm + 0 * t, t * hmm], 1)])  # fmt: skip
    xy = edge @ fwd[:, :2].T + fwd[:, 2]
    pts = np.concatenate([cam.project(np.concatenate([xy, np.full((len(xy), 1), z)], 1)) for z in (0.0, -40.0)])
    lo = np.floor(pts.min(0)) - 12
    hi = np.ceil(pts.max(0)) + 12
    return (int(np.clip(lo[0], 0, cam.width)), int(np.clip(lo[1], 0, cam.height)),
            int(np.clip(hi[0], 0, cam.width)), int(np.clip(hi[1], 0, cam.height)))  # fmt: skip


def develop(img: np.ndarray, cam: Camera, rays: np.ndarray, rng: np.random.Generator, gain: np.ndarray) -> np.ndarray:
    """Optics and sensor: cos^4 falloff, defocus, sharpening, shot noise, 8 bits."""
    axis = cam.R.T @ np.array([0.0, 0.0, 1.0])
    cos = (rays @ axis) / np.linalg.norm(rays, axis=2)
    img = img * (cos**4)[..., None].astype(np.float32) * gain.astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.1))
    img = img + 0.6 * (img - cv2.GaussianBlur(img, (0, 0), 2.0))
    img = img + rng.normal(0, 1, img.shape).astype(np.float32) * np.sqrt(np.clip(img, 0, None) * 4e-4 + 1e-5)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- the farm


def _raft_affine(tray: Tray, centre: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Raft mm -> world mm (2x3), and world mm -> raft texture pixels (2x3)."""
    wmm, hmm = tray.size_mm
    c, s = math.cos(angle), math.sin(angle)
    Rm = np.array([[c, -s], [s, c]])
    t = centre - Rm @ np.array([wmm / 2, hmm / 2])
    fwd = np.concatenate([Rm, t[:, None]], 1)
    inv = np.concatenate([Rm.T, (-Rm.T @ t)[:, None]], 1) * TEX_PX_PER_MM
    inv[:, 2] -= 0.5
    return fwd, inv


def _raft_labels(tray: Tray, cam: Camera, fwd: np.ndarray) -> tuple[list, list]:
    b = tray.border / tray.pitch
    grid = np.array([[c, r] for r in range(tray.rows + 1) for c in range(tray.cols + 1)], np.float64)
    outline = np.array([[-b, -b], [tray.cols + b, -b], [tray.cols + b, tray.rows + b], [-b, tray.rows + b]])
    out = []
    for uv in (outline, grid):
        xy = tray.raft_mm(uv) @ fwd[:, :2].T + fwd[:, 2]
        xyz = np.concatenate([xy, np.full((len(xy), 1), -tray.height)], 1)  # the wall tops
        out.append(np.round(cam.project(xyz), 3).tolist())
    return out[0], out[1]


def _bench_texture(tray: Tray, rng: np.random.Generator, rafts: list) -> tuple:
    """The bench top under the rafts, with their shadows, as a layer 12 mm below the soil."""
    half = np.array([1100.0, 800.0])
    shape = (int(2 * half[1]), int(2 * half[0]))  # 1 px per mm
    img = np.ones(shape + (3,), np.float32) * tray.bench_colour.astype(np.float32)
    img *= (1 + 0.08 * _noise(rng, shape, 12))[..., None]
    shadow = np.zeros(shape, np.float32)
    wmm, hmm = tray.size_mm
    for fwd in rafts:
        corners = np.array([[0, 0], [wmm, 0], [wmm, hmm], [0, hmm]]) @ fwd[:, :2].T + fwd[:, 2]
        corners += tray.light * (tray.height + 12) + half
        cv2.fillPoly(shadow, [corners.astype(np.int32)], 1.0)
    img *= 1 - 0.5 * cv2.GaussianBlur(shadow, (0, 0), 6)[..., None]
    A = np.array([[1.0, 0, half[0] - 0.5], [0, 1.0, half[1] - 0.5]])
    return (12.0, img, np.ones(shape, np.float32), A, None)


@dataclass
class Plan:
    seed_day: np.ndarray  # per raft
    seeder_of: np.ndarray  # per raft; -1: no seeding image
    bench_of: np.ndarray  # per raft: grower, -1 never placed
    slot_of: np.ndarray
    turned: np.ndarray
    capture_day: np.ndarray  # per grower


def plan(seed: int, growers: int) -> Plan:
    rng = np.random.default_rng([seed, 4])
    slots = BENCH[0] * BENCH[1]
    placed = growers * slots
    n = int(round(placed / (1 - LOST_SHARE)))
    bench_day = rng.uniform(0, 20, growers)
    seed_day = np.empty(n)
    bench_of = np.full(n, -1)
    slot_of = np.full(n, -1)
    order = rng.permutation(n)
    for i, r in enumerate(order[:placed]):
        bench_of[r], slot_of[r] = divmod(i, slots)
        seed_day[r] = bench_day[bench_of[r]] + rng.uniform(-1, 1)
    seed_day[order[placed:]] = rng.uniform(-1, 21, n - placed)
    seeder_of = rng.integers(0, SEEDERS, n)
    seeder_of[rng.random(n) < UNSEEN_SHARE * (bench_of >= 0)] = -1
    return Plan(
        seed_day, seeder_of, bench_of, slot_of, rng.random(n) < 0.5, bench_day + 11 + rng.uniform(0, 1.5, growers)
    )


def _seeder_camera(seed: int, s: int) -> Camera:
    return make_camera(np.random.default_rng([seed, 5, s]), SEED_IMAGE, 2.1, 420.0, 2.0, (-0.08, -0.02))


def _grower_camera(seed: int, g: int) -> Camera:
    return make_camera(np.random.default_rng([seed, 6, g]), GROW_IMAGE, 1.2, 1000.0, 10.0, (-0.22, -0.1))


def _slot_centre(tray: Tray, slot: int) -> np.ndarray:
    wmm, hmm = tray.size_mm  # a raft lies turned 90 degrees: its rows run along the bench
    r, c = divmod(slot, BENCH[1])
    gap = 28.0
    return np.array([(c - (BENCH[1] - 1) / 2) * (hmm + gap), (r - (BENCH[0] - 1) / 2) * (wmm + gap)])


def _seed_task(args) -> dict:
    seed, robots, rows, cols, raft_index, seeder, number, day = args
    tray = make_tray(robots, rows, cols)
    raft = make_raft(seed, tray, raft_index)
    rng = np.random.default_rng([seed, 7, raft_index])
    cam = _seeder_camera(robots, seeder)
    fwd, inv = _raft_affine(tray, rng.normal(0, 8, 2), rng.normal(0, math.radians(2)))
    roi = _roi(tray, cam, fwd)
    light = fwd[:, :2].T @ tray.light  # world -> raft frame
    items = [(-z, img, a, inv, roi) for z, img, a in raft_layers(tray, raft, "seed", 0.0, light, rng)]
    belt = np.ones((1200, 1600, 3), np.float32) * np.float32(0.18)
    belt[:, ::24] *= 0.6  # the belt's ribs
    items.append((6.0, belt, np.ones(belt.shape[:2], np.float32), np.array([[1.0, 0, 800], [0, 1.0, 600]]), None))
    rays = _RAYS.get((robots, seeder))
    if rays is None:
        rays = _RAYS[(robots, seeder)] = cam.rays()
    img = develop(render(cam, rays, items, (0.1, 0.1, 0.1)), cam, rays, rng, rng.uniform(0.9, 1.2) * np.ones(3))
    rel = f"seeding/S{seeder:02d}/{number:06d}.jpg"
    corners, vertices = _raft_labels(tray, cam, fwd)
    seeds_xy = cam.project(np.concatenate([tray.raft_mm(raft.seeds) @ fwd[:, :2].T + fwd[:, 2],
                                           np.zeros((len(raft.seeds), 1))], 1))  # fmt: skip
    return {
        "write": (rel, img, int(rng.integers(80, 95))),
        "label": {
            "image": rel,
            "robot": f"S{seeder:02d}",
            "time": _time(day),
            "raft": f"S{seeder:02d}/{number:06d}",
            "corners": corners,
            "vertices": vertices,
            "seeds": [
                [round(float(x), 2), round(float(y), 2), round(float(u), 4), round(float(v), 4)]
                for (x, y), (u, v) in zip(seeds_xy, raft.seeds, strict=True)
            ],
        },  # fmt: skip
    }


def _grow_task(args) -> dict:
    seed, robots, rows, cols, g, on_bench, day = args  # on_bench: (raft index, slot, turned, seed day)
    tray = make_tray(robots, rows, cols)
    rng = np.random.default_rng([seed, 8, g])
    cam = _grower_camera(robots, g)
    items, rafts, labels = [], [], []
    for raft_index, slot, turned, seeded in on_bench:
        raft = make_raft(seed, tray, raft_index)
        angle = math.pi / 2 + (math.pi if turned else 0) + rng.normal(0, math.radians(1.5))
        fwd, inv = _raft_affine(tray, _slot_centre(tray, slot) + rng.normal(0, 5, 2), angle)
        rafts.append(fwd)
        roi = _roi(tray, cam, fwd)
        light = fwd[:, :2].T @ tray.light  # world -> raft frame
        layers = raft_layers(tray, raft, "grow", day - seeded, light, rng)
        items += [(-z, img, a, inv, roi) for z, img, a in layers]
        corners, vertices = _raft_labels(tray, cam, fwd)
        if not all(0 <= x < cam.width and 0 <= y < cam.height for x, y in corners):
            raise ValueError(f"grower G{g:03d}: raft in slot {slot} reaches beyond the image")
        labels.append({"slot": int(slot), "rotated_180": bool(turned), "corners": corners, "vertices": vertices})
    items.append(_bench_texture(tray, rng, rafts))
    rays = cam.rays()
    tint = np.array([1.0, 1.0, 1.08]) * rng.uniform(0.92, 1.08, 3) * rng.uniform(0.85, 1.2)
    img = develop(render(cam, rays, items, (0.2, 0.2, 0.2)), cam, rays, rng, tint)
    rel = f"growing/G{g:03d}/0000.jpg"
    return {
        "write": (rel, img, int(rng.integers(75, 92))),
        "label": {
            "image": rel,
            "robot": f"G{g:03d}",
            "time": _time(day),
            "capture": 0,
            "rafts": sorted(labels, key=lambda r: r["slot"]),
        },  # fmt: skip
    }


def _time(day: float) -> str:
    return (EPOCH + timedelta(days=float(day))).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _run(task):
    fn, args, out = task
    res = fn(args)
    rel, img, quality = res["write"]
    path = Path(out) / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise OSError(f"{path}: could not write the image")
    return fn.__name__, res["label"]


def generate(out: Path, seed: int, growers: int, rows: int = 8, cols: int = 12, workers: int = 2,
             robots: int | None = None) -> dict:  # fmt: skip
    """Draw a farm of `growers` full benches into `out` (docs/dataset.md). The rafts and
    the schedule come from `seed`; the tray, the crop and the cameras from `robots`
    (default `seed`): the same farm on other days, with other rafts."""
    robots = seed if robots is None else robots
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: not empty")
    for d in ("cameras", "labels", "truth"):
        (out / d).mkdir(parents=True, exist_ok=True)
    p = plan(seed, growers)
    tasks, seeding_id = [], {}
    for s in range(SEEDERS):
        mine = [r for r in np.argsort(p.seed_day, kind="stable") if p.seeder_of[r] == s]
        for number, r in enumerate(mine):
            seeding_id[r] = f"S{s:02d}/{number:06d}"
            tasks.append((_seed_task, (seed, robots, rows, cols, int(r), s, number, float(p.seed_day[r])), str(out)))
    for g in range(growers):
        on = [
            (int(r), int(p.slot_of[r]), bool(p.turned[r]), float(p.seed_day[r]))
            for r in np.flatnonzero(p.bench_of == g)
        ]
        tasks.append((_grow_task, (seed, robots, rows, cols, g, on, float(p.capture_day[g])), str(out)))
    seed_labels, grow_labels = [], []
    with parallel.pool(workers) as pool:
        for kind, label in pool.imap(_run, tasks, chunksize=4):
            (seed_labels if kind == "_seed_task" else grow_labels).append(label)

    members = [{"name": f"S{s:02d}", "role": "seeder", "camera": f"cameras/S{s:02d}.json"} for s in range(SEEDERS)]
    members += [{"name": f"G{g:03d}", "role": "grower", "camera": f"cameras/G{g:03d}.json",
                "slots": BENCH[0] * BENCH[1]} for g in range(growers)]  # fmt: skip
    for s in range(SEEDERS):
        (out / "cameras" / f"S{s:02d}.json").write_text(json.dumps(_seeder_camera(robots, s).calibration()) + "\n")
    for g in range(growers):
        (out / "cameras" / f"G{g:03d}.json").write_text(json.dumps(_grower_camera(robots, g).calibration()) + "\n")
    captures = [
        {"image": lab["image"], "robot": lab["robot"], "time": lab["time"]} for lab in seed_labels + grow_labels
    ]
    farm = {"format": "nqr-farm", "version": DATASET_VERSION, "grid": {"rows": rows, "cols": cols},
            "bench": {"rows": BENCH[0], "cols": BENCH[1]}, "robots": members, "captures": captures}  # fmt: skip
    (out / "farm.json").write_text(json.dumps(farm, indent=1) + "\n")
    for name, labels in (("seeding", seed_labels), ("growing", grow_labels)):
        with open(out / "labels" / f"{name}.jsonl", "w") as f:
            f.writelines(json.dumps(lab) + "\n" for lab in labels)
    pairs, unseen = [], []
    for r in np.flatnonzero(p.bench_of >= 0):
        if r in seeding_id:
            pairs.append({"seeding": seeding_id[r], "grower": f"G{p.bench_of[r]:03d}", "slot": int(p.slot_of[r]),
                          "rotated_180": bool(p.turned[r])})  # fmt: skip
        else:
            unseen.append(f"G{p.bench_of[r]:03d}/{p.slot_of[r]}")
    lost = [seeding_id[r] for r in np.flatnonzero(p.bench_of < 0) if r in seeding_id]
    corr = {"pairs": pairs, "grow_rafts_without_seeding_image": unseen, "seeding_rafts_never_placed": lost}
    (out / "truth" / "correspondence.json").write_text(json.dumps(corr, indent=1) + "\n")
    tray = make_tray(robots, rows, cols)
    summary = {"renderer": "outside", "seed": seed, "robots": robots, "growers": growers,
               "seeding_images": len(seed_labels), "bench_images": len(grow_labels),
               "grow_rafts": int((p.bench_of >= 0).sum()), "pairs": len(pairs),
               "tray": {"pitch_mm": round(tray.pitch, 2), "wall_mm": round(tray.wall, 2),
                        "wall_height_mm": round(tray.height, 2), "border_cells": round(tray.border / tray.pitch, 3),
                        "colour": next(k for k, v in TRAYS.items() if np.allclose(v, tray.colour)),
                        "soil": tray.soil, "crop": tray.crop}}  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
