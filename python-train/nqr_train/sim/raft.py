"""One raft: its hidden identity (seeds, soil, plants) and its rendering in raft space.

Raft frame: u along the columns, v along the rows, in cell widths; the grid spans
[0, cols] x [0, rows], vertex (r, c) sits at (u, v) = (c, r), and a foam border of
`cfg.border` surrounds it. A texture at `ppc` pixels per cell maps u to pixel column
(u + border) * ppc - 0.5 (OpenCV's pixel-centre convention).

What makes two rafts differ is only the weak stuff: where seeds fell (and so where
plants grow), perlite specks and the moisture pattern of the soil. The grid, the
holes and the foam are identical on every raft — the paper's ambiguity.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import PLANT_TYPES, FarmConfig, PlantType

SUBPATCHES = 5  # the paper's 5 x 5 sub-patch grid per cell (§III, growth analysis)
_SHIFT = 4  # sub-pixel bits for cv2 drawing
_ONE = 1 << _SHIFT


@dataclass
class RaftIdentity:
    """Everything about a physical raft that stays with it from seeding to growing."""

    index: int
    plant: PlantType
    seeds_uv: np.ndarray  # [N x 2] seed positions, raft frame
    seed_angle: np.ndarray  # [N] orientation of the seed on the soil
    hole_distance: np.ndarray  # [N] distance from the cell's hole centre (cell widths)
    germinated: np.ndarray  # [N] bool
    rate: np.ndarray  # [N] growth-rate factor (0 for ungerminated seeds)
    emergence_day: np.ndarray  # [N] age at which the first leaves appear
    leaf_angles: np.ndarray  # [N x L] leaf directions (radians)
    leaf_scale: np.ndarray  # [N x L] per-leaf length factor
    specks_uv: np.ndarray  # [M x 2] perlite specks at seeding
    speck_radius: np.ndarray  # [M]
    speck_kept: np.ndarray  # [M] bool: still there when the raft is photographed on a bench
    moisture: np.ndarray  # [rows*3 x cols*3] persistent low-frequency soil pattern


def germination_probability(cfg: FarmConfig, plant: PlantType, d: np.ndarray) -> np.ndarray:
    """The planted effect on germination (kept in truth/params.json)."""
    return plant.germination * (1.0 - cfg.effect_germination * np.minimum(d / cfg.effect_radius, 1.0))


def rate_factor(cfg: FarmConfig, d: np.ndarray) -> np.ndarray:
    """The planted effect on growth rate, before per-plant randomness."""
    return 1.0 - cfg.effect_rate * np.minimum(d / cfg.effect_radius, 1.0)


def make_raft(cfg: FarmConfig, index: int, plant: PlantType) -> RaftIdentity:
    rng = np.random.default_rng([cfg.seed, 1, index])
    rows, cols = cfg.rows, cfg.cols
    counts = 1 + rng.poisson(cfg.extra_seeds, rows * cols)
    counts[rng.random(rows * cols) < cfg.empty_cell_rate] = 0
    cell = np.repeat(np.arange(rows * cols), counts)
    n = len(cell)
    in_hole = rng.random(n) < cfg.in_hole_share
    off = np.where(
        in_hole[:, None],
        rng.normal(0, cfg.hole_sigma, (n, 2)),
        rng.normal(0, cfg.stray_sigma, (n, 2)),
    )
    lim = 0.5 - cfg.wall / 2 - 0.03  # seeds stay on the soil, off the walls
    off = np.clip(off, -lim, lim)
    centre = np.stack([cell % cols + 0.5, cell // cols + 0.5], axis=1)
    seeds = centre + off
    d = np.hypot(off[:, 0], off[:, 1])
    germinated = rng.random(n) < germination_probability(cfg, plant, d)
    rate = rate_factor(cfg, d) * rng.lognormal(0.0, cfg.rate_sigma, n) * germinated
    leaves = plant.leaves
    base = rng.uniform(0, 2 * np.pi, n)
    leaf_angles = base[:, None] + 2 * np.pi * np.arange(leaves)[None, :] / leaves
    leaf_angles = leaf_angles + rng.normal(0, 0.25, (n, leaves))
    m = rng.poisson(cfg.specks_per_cell * rows * cols)
    specks = np.stack([rng.uniform(0, cols, m), rng.uniform(0, rows, m)], axis=1)
    return RaftIdentity(
        index=index,
        plant=plant,
        seeds_uv=seeds,
        seed_angle=rng.uniform(0, 180, n),
        hole_distance=d,
        germinated=germinated,
        rate=rate,
        emergence_day=rng.normal(4.0, 0.8, n),
        leaf_angles=leaf_angles,
        leaf_scale=rng.uniform(0.75, 1.15, (n, leaves)),
        specks_uv=specks,
        speck_radius=rng.uniform(0.015, 0.032, m),
        speck_kept=rng.random(m) < cfg.speck_persistence,
        moisture=rng.normal(0, 1, (rows * 3, cols * 3)).astype(np.float32),
    )


def leaf_length(cfg: FarmConfig, raft: RaftIdentity, age: float) -> np.ndarray:
    """Leaf length of each plant at `age` days since seeding, in cell widths [N]."""
    p = raft.plant
    g = np.clip((age - raft.emergence_day) / (p.mature_day - 4.0), 0.0, 1.35)
    return p.size * raft.rate * g


@dataclass
class Look:
    """Lighting-independent colours of one view of a raft (seeding or growing)."""

    soil_rgb: np.ndarray  # [3]
    foam_rgb: np.ndarray  # [3]
    wetness: float  # 0 dry .. 1 flooded


class _Grid:
    """Per-pixel raft-frame geometry of a texture, cached per (cfg, ppc)."""

    _cache: dict = {}

    def __new__(cls, cfg: FarmConfig, ppc: int):
        key = (cfg.rows, cfg.cols, cfg.border, cfg.wall, cfg.hole_radius, ppc)
        if key not in cls._cache:
            obj = super().__new__(cls)
            obj._build(cfg, ppc)
            cls._cache[key] = obj
        return cls._cache[key]

    def _build(self, cfg: FarmConfig, ppc: int):
        b = cfg.border
        self.ppc = ppc
        self.width = int(round((cfg.cols + 2 * b) * ppc))
        self.height = int(round((cfg.rows + 2 * b) * ppc))
        u = (np.arange(self.width, dtype=np.float32) + 0.5) / ppc - b
        v = (np.arange(self.height, dtype=np.float32) + 0.5) / ppc - b

        def wall_profile(x, n):
            dist = np.abs(x - np.round(x))
            inside = (x > 0) & (x < n)
            soft = np.clip((cfg.wall / 2 - dist) * ppc + 0.5, 0, 1)
            return np.where(inside, soft, 1.0).astype(np.float32)

        wu, wv = wall_profile(u, cfg.cols), wall_profile(v, cfg.rows)
        self.foam = np.maximum(wu[None, :], wv[:, None])  # 1 on walls and border
        du = (u - np.floor(u) - 0.5)[None, :]
        dv = (v - np.floor(v) - 0.5)[:, None]
        r = np.sqrt(du**2 + dv**2)
        self.hole = np.clip((cfg.hole_radius - r) * ppc + 0.5, 0, 1).astype(np.float32)
        # Soil darkens towards the walls (the cell is a recessed pocket).
        edge = np.maximum(np.abs(du), np.abs(dv))
        self.shade = (1.0 - 0.35 * np.clip((edge - 0.25) / 0.2, 0, 1) ** 2).astype(np.float32)


def texture_coords(cfg: FarmConfig, ppc: int, uv: np.ndarray) -> np.ndarray:
    """Raft-frame points [N x 2] -> texture pixel coordinates [N x 2]."""
    return (uv + cfg.border) * ppc - 0.5


def render(
    cfg: FarmConfig,
    raft: RaftIdentity,
    ppc: int,
    look: Look,
    rng: np.random.Generator,
    age: float | None = None,
    moisture_fresh: np.ndarray | None = None,
    jostle: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Texture of the raft [H x W x 3] float32 RGB, and the plant mask [H x W] uint8 (growing only).

    `age` None renders the seeding view (seeds, all specks, dry soil); otherwise the
    growing view at that age (plants, surviving specks, wet soil, fresh moisture).
    """
    g = _Grid(cfg, ppc)
    h, w = g.height, g.width
    growing = age is not None
    # Soil brightness: persistent pattern, mixed with a fresh one on the bench.
    m = raft.moisture
    if growing and moisture_fresh is not None:
        rho = cfg.moisture_persistence
        m = rho * m + np.sqrt(1 - rho**2) * moisture_fresh
    b = int(round(cfg.border * ppc))
    m_full = np.zeros((h, w), np.float32)
    m_full[b : h - b, b : w - b] = cv2.resize(m, (w - 2 * b, h - 2 * b), interpolation=cv2.INTER_CUBIC)
    grain = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 0.6)
    soil_l = (1.0 + 0.16 * m_full + 0.10 * grain) * g.shade * (1.0 - 0.5 * g.hole)
    soil = soil_l[..., None] * look.soil_rgb[None, None, :]
    foam_l = 1.0 + 0.02 * grain
    img = g.foam[..., None] * (foam_l[..., None] * look.foam_rgb) + (1 - g.foam[..., None]) * soil
    img = np.ascontiguousarray(img, dtype=np.float32)

    # Perlite specks: all at seeding; on the bench only the kept ones, nudged, plus new ones.
    if growing:
        keep = raft.speck_kept
        pts = raft.specks_uv[keep] + rng.normal(0, cfg.speck_jitter, (keep.sum(), 2))
        rad = raft.speck_radius[keep]
        n_new = rng.poisson(len(raft.specks_uv) * (1 - cfg.speck_persistence))
        pts = np.concatenate([pts, np.stack([rng.uniform(0, cfg.cols, n_new), rng.uniform(0, cfg.rows, n_new)], 1)])
        rad = np.concatenate([rad, rng.uniform(0.015, 0.032, n_new)])
    else:
        pts, rad = raft.specks_uv, raft.speck_radius
    speck_rgb = (0.88, 0.88, 0.84) if not growing else (0.80, 0.80, 0.76)
    _draw_discs(img, texture_coords(cfg, ppc, pts), rad * ppc, speck_rgb)

    if not growing:
        _draw_seeds(cfg, raft, ppc, img, rng)
        return img, None
    mask = np.zeros((h, w), np.uint8)
    _draw_plants(cfg, raft, ppc, age, img, mask, rng, jostle)
    return img, mask


def _draw_discs(img: np.ndarray, centres: np.ndarray, radii: np.ndarray, rgb) -> None:
    for (x, y), r in zip(centres, radii, strict=True):
        cv2.circle(img, (int(x * _ONE), int(y * _ONE)), max(int(r * _ONE), 1), rgb, -1, cv2.LINE_8, _SHIFT)


def _draw_seeds(cfg: FarmConfig, raft: RaftIdentity, ppc: int, img: np.ndarray, rng) -> None:
    base = np.array(raft.plant.seed_rgb, np.float32)
    size = raft.plant.seed_size
    length, width = size * ppc / 2, size * raft.plant.seed_aspect * ppc / 2
    centres = texture_coords(cfg, ppc, raft.seeds_uv)
    shades = rng.uniform(0.85, 1.12, len(centres))
    for (x, y), ang, s in zip(centres, raft.seed_angle, shades, strict=True):
        c = (int(x * _ONE), int(y * _ONE))
        # A faint shadow, then the seed coat.
        cv2.ellipse(
            img,
            (c[0] + _ONE // 2, c[1] + _ONE // 2),
            (int(length * _ONE), int(width * _ONE)),
            float(ang),
            0,
            360,
            (0.12, 0.09, 0.07),
            -1,
            cv2.LINE_8,
            _SHIFT,
        )
        cv2.ellipse(
            img,
            c,
            (int(length * _ONE), int(width * _ONE)),
            float(ang),
            0,
            360,
            tuple(float(v) for v in np.clip(base * s, 0, 1)),
            -1,
            cv2.LINE_8,
            _SHIFT,
        )


def _draw_plants(cfg, raft: RaftIdentity, ppc, age, img, mask, rng, jostle) -> None:
    length = leaf_length(cfg, raft, age)
    alive = np.nonzero(length > 0.02)[0]
    if len(alive) == 0:
        return
    stems = raft.seeds_uv[alive] + rng.normal(0, cfg.capture_jitter_sigma, (len(alive), 2))
    if jostle is not None:
        stems = stems + jostle[alive]
    stems = texture_coords(cfg, ppc, stems)
    n_plants, n_max = len(alive), raft.leaf_angles.shape[1]
    # Leaf parameters for every plant at once; only the drawing calls loop.
    n_leaves = np.clip(2 + (age - raft.emergence_day[alive]) / 2.0, 2, n_max).astype(int)
    angle = raft.leaf_angles[alive] + rng.normal(0, cfg.leaf_angle_jitter, n_plants)[:, None]
    lj = (length[alive] * ppc)[:, None] * raft.leaf_scale[alive]
    cx = stems[:, :1] + 0.5 * lj * np.cos(angle)
    cy = stems[:, 1:] + 0.5 * lj * np.sin(angle)
    ax0 = np.maximum((0.5 * lj * _ONE).astype(int), 1)
    ax1 = np.maximum((0.5 * lj * raft.plant.leaf_aspect * _ONE).astype(int), 1)
    tone = rng.uniform(0.85, 1.15, n_plants)[:, None] * (0.92 + 0.16 * (np.arange(n_max) % 2))[None, :]
    rgb = np.clip(np.array(raft.plant.leaf_rgb, np.float32)[None, None, :] * tone[..., None], 0, 1)
    deg = np.degrees(angle)
    cxi, cyi = (cx * _ONE).astype(int), (cy * _ONE).astype(int)
    for k in np.argsort(length[alive], kind="stable"):  # small plants first: big ones cover them
        for j in range(n_leaves[k]):
            centre, axes, a = (int(cxi[k, j]), int(cyi[k, j])), (int(ax0[k, j]), int(ax1[k, j])), float(deg[k, j])
            c = rgb[k, j]
            cv2.ellipse(img, centre, axes, a, 0, 360, (float(c[0]), float(c[1]), float(c[2])), -1, cv2.LINE_8, _SHIFT)
            cv2.ellipse(mask, centre, axes, a, 0, 360, 1, -1, cv2.LINE_8, _SHIFT)


def subpatch_coverage(cfg: FarmConfig, ppc: int, mask: np.ndarray) -> np.ndarray:
    """Share of plant pixels in each 5 x 5 sub-patch of every cell: [rows x cols x 5 x 5] float32."""
    b = int(round(cfg.border * ppc))
    grid = mask[b : b + cfg.rows * ppc, b : b + cfg.cols * ppc].astype(np.float32)
    n = SUBPATCHES
    cov = cv2.resize(grid, (cfg.cols * n, cfg.rows * n), interpolation=cv2.INTER_AREA)
    return cov.reshape(cfg.rows, n, cfg.cols, n).transpose(0, 2, 1, 3)


def normalized_mask(cfg: FarmConfig, ppc: int, mask: np.ndarray, cell_px: int) -> np.ndarray:
    """Plant share per pixel of the normalized raft at `cell_px` px per cell, uint8 0..255
    (the texture's grid, cell corners at -0.5 and cell_px - 0.5 as in docs/dataset.md)."""
    b = int(round(cfg.border * ppc))
    grid = mask[b : b + cfg.rows * ppc, b : b + cfg.cols * ppc].astype(np.float32)
    interp = cv2.INTER_AREA if cell_px < ppc else cv2.INTER_LINEAR
    m = cv2.resize(grid, (cfg.cols * cell_px, cfg.rows * cell_px), interpolation=interp)
    return np.round(np.clip(m, 0, 1) * 255).astype(np.uint8)


def plant_type(index: int) -> PlantType:
    return PLANT_TYPES[index % len(PLANT_TYPES)]
