"""A space of farms: the looks a farm can have, grouped into named families per axis.

A farm whose `style` is empty has the classic look of the presets (white foam, peat,
rafts crosswise on a dark conveyor under magenta light): every published `paper`
figure is drawn that way, and this module changes none of its bytes. A farm with a
`style` draws each raft, camera and bench from the families it names, one axis at a
time, plus continuous nuisances (pixels per cell, lens, tilt, exposure, glare,
shadow, noise, JPEG quality or PNG) that every styled farm varies.

Some families are held out: no model set that claims zero-shot figures may train on
them (`HELD_OUT`, checked by `nqr-train train` when a config says `held_out: true`).
Every random draw here comes from its own stream (`STREAM`), so a styled farm is as
reproducible as a classic one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import PLANT_TYPES, FarmConfig

STREAM = 7  # the style's random stream, after the farm seed (sim/farm.py uses 0-6)

# Foam of the raft body, rim and cell walls (RGB in [0, 1]): a family is a few close shades.
WALLS: dict[str, list[tuple[float, float, float]]] = {
    "white": [(0.86, 0.86, 0.83), (0.93, 0.93, 0.91), (0.82, 0.84, 0.82)],
    "pink": [(0.90, 0.62, 0.66), (0.86, 0.52, 0.60), (0.94, 0.72, 0.74)],
    "brown": [(0.45, 0.32, 0.22), (0.56, 0.42, 0.30), (0.38, 0.28, 0.20)],
    "grey": [(0.55, 0.57, 0.60), (0.66, 0.66, 0.64), (0.46, 0.48, 0.50)],
    "black": [(0.10, 0.10, 0.11), (0.16, 0.15, 0.15), (0.22, 0.21, 0.20)],
}
# Dry soil colours (watering darkens them, sim/farm.py `_soil`).
SOILS: dict[str, list[tuple[float, float, float]]] = {
    "peat": [(0.42, 0.30, 0.20), (0.38, 0.28, 0.19)],
    "coco": [(0.52, 0.31, 0.17), (0.47, 0.27, 0.15)],
    "rockwool": [(0.72, 0.64, 0.46), (0.66, 0.58, 0.40)],
    "compost": [(0.22, 0.18, 0.14), (0.27, 0.21, 0.15)],
}
# Crops by look: indices into PLANT_TYPES (config.py), so a family can be held out whole.
CROPS: dict[str, list[str]] = {
    "green": ["green-leaf-lettuce", "basil", "kale", "spinach", "romaine", "bok-choy"],
    "narrow": ["arugula", "mizuna", "chives", "pea-shoots"],
    "rosette": ["mache", "tatsoi", "claytonia"],
    "red": ["red-leaf-lettuce", "purple-basil", "red-amaranth", "red-mustard"],
}
# How rafts lie on the bench: the angle of the raft's u axis to the bench's x axis.
LAYOUTS: dict[str, float] = {"crosswise": np.pi / 2, "lengthwise": 0.0}
# Under the rafts: (RGB, stripe strength, stripe period in cells, speckle).
BACKGROUNDS: dict[str, list[tuple[tuple[float, float, float], float, float, float]]] = {
    "conveyor": [((0.16, 0.18, 0.21), 0.02, 0.8, 0.0), ((0.20, 0.20, 0.21), 0.04, 0.8, 0.0)],
    "metal": [((0.58, 0.60, 0.62), 0.05, 0.15, 0.04), ((0.45, 0.47, 0.50), 0.08, 0.3, 0.05)],
    "tray": [
        ((0.08, 0.08, 0.08), 0.0, 1.0, 0.01),
        ((0.10, 0.30, 0.16), 0.0, 1.0, 0.01),
        ((0.12, 0.22, 0.42), 0.0, 1.0, 0.01),
        ((0.80, 0.80, 0.78), 0.0, 1.0, 0.01),
    ],
}
# Grow-light white balance of the bench cameras (per-channel RGB gain).
LIGHTS: dict[str, list[tuple[float, float, float]]] = {
    "magenta": [(1.25, 0.78, 1.18), (1.35, 0.70, 1.30)],
    "white": [(1.0, 1.0, 1.0), (1.05, 1.0, 0.92)],
    "warm": [(1.18, 1.0, 0.75), (1.25, 0.98, 0.70)],
    "cool": [(0.88, 1.0, 1.15), (0.92, 1.02, 1.22)],
}
AXES: dict[str, dict] = {
    "walls": WALLS,
    "soils": SOILS,
    "crops": CROPS,
    "layouts": LAYOUTS,
    "backgrounds": BACKGROUNDS,
    "lights": LIGHTS,
}
# What training never sees: a wall colour, a crop family and a bench orientation.
HELD_OUT: dict[str, str] = {"walls": "black", "crops": "red", "layouts": "lengthwise"}
# The look of a farm with no style, as families (what `families_used` reports for it).
CLASSIC: dict[str, list[str]] = {
    "walls": ["white"],
    "soils": ["peat"],
    "layouts": ["crosswise"],
    "backgrounds": ["conveyor"],
    "lights": ["magenta"],
}

# Bench cameras of other makes (width, height) and seeder cameras.
GROW_IMAGES = [(1280, 720), (1640, 1232), (1920, 1080), (1456, 1088)]
SEED_IMAGES = [(960, 720), (1280, 960), (1600, 1200)]
IMAGE_GAP = 1.25  # cells between neighbouring rafts on a bench


def training_families() -> dict[str, list[str]]:
    """Every family of every axis but the held-out ones: the style of a training farm."""
    return {axis: [f for f in fams if HELD_OUT.get(axis) != f] for axis, fams in AXES.items()}


def held_out_families() -> dict[str, list[str]]:
    """A farm of the held-out families (other axes: every family)."""
    out = training_families()
    for axis, fam in HELD_OUT.items():
        out[axis] = [fam]
    return out


def check(style: dict) -> None:
    """Reject unknown axes and families with a message that lists the known ones."""
    for axis, fams in style.items():
        if axis not in AXES:
            raise ValueError(f"style axis {axis!r} is not one of {sorted(AXES)}")
        if not isinstance(fams, list | tuple) or not fams:
            raise ValueError(f"style {axis!r}: expected a non-empty list of families")
        for f in fams:
            if f not in AXES[axis]:
                raise ValueError(f"style {axis}: unknown family {f!r}; known: {sorted(AXES[axis])}")


def plant_types(cfg: FarmConfig) -> list[int]:
    """PLANT_TYPES indices a farm grows: the first `plant_types`, or the style's crop families."""
    crops = cfg.style.get("crops") if cfg.style else None
    if not crops:
        return list(range(min(cfg.plant_types, len(PLANT_TYPES))))
    names = {n for fam in crops for n in CROPS[fam]}
    return [i for i, p in enumerate(PLANT_TYPES) if p.name in names]


def families_used(cfg: FarmConfig) -> dict[str, list[str]]:
    """The families a farm's images can show, per axis (for the held-out check)."""
    used = {axis: list(cfg.style.get(axis, CLASSIC.get(axis, []))) for axis in AXES if axis != "crops"}
    names = {PLANT_TYPES[i].name for i in plant_types(cfg)}
    used["crops"] = [fam for fam, members in CROPS.items() if names & set(members)]
    return used


def held_out_seen(cfg: FarmConfig) -> list[str]:
    """`axis=family` for every held-out family a farm shows (empty: safe to train on)."""
    used = families_used(cfg)
    return [f"{axis}={fam}" for axis, fam in HELD_OUT.items() if fam in used.get(axis, [])]


def _pick(rng: np.random.Generator, items: list):
    return items[int(rng.integers(len(items)))]


@dataclass(frozen=True)
class RaftLook:
    """The colours of one view of a styled raft."""

    foam: np.ndarray  # RGB
    soil: np.ndarray  # dry RGB


@dataclass(frozen=True)
class Scene:
    """One robot's camera and surroundings."""

    image: tuple[int, int]
    ppc: float
    k1: tuple[float, float]
    tilt_deg: float
    background: tuple  # BACKGROUNDS entry
    tint: np.ndarray  # RGB gain
    vignetting: float
    noise_sigma: float
    jpeg_quality: int  # 0: PNG
    glare: float  # peak of an additive highlight (0: none)
    shadow: float  # depth of a soft shadow band (0: none)


def _families(cfg: FarmConfig, axis: str) -> list[str]:
    return list(cfg.style.get(axis, CLASSIC.get(axis, [])))


def raft_look(cfg: FarmConfig, index: int, growing: bool) -> RaftLook:
    """Drawn for each view of a raft on its own: a colour that a raft kept from seeding to
    bench, while its neighbours differ, would be an identity code no real farm has (its
    rafts are of one or two tray types) and the matching networks would learn it."""
    rng = np.random.default_rng([cfg.seed, STREAM, 0, index, int(growing)])
    foam = np.array(_pick(rng, WALLS[_pick(rng, _families(cfg, "walls"))]), np.float32)
    foam = np.clip(foam * rng.uniform(0.94, 1.06, 3), 0, 1).astype(np.float32)
    soil = np.array(_pick(rng, SOILS[_pick(rng, _families(cfg, "soils"))]), np.float32)
    soil = (soil * rng.uniform(0.9, 1.1, 3)).astype(np.float32)
    return RaftLook(foam, soil)


def raft_cfg(cfg: FarmConfig) -> FarmConfig:
    """The farm's config with its tray's wall and hole sizes (itself for a classic farm):
    one tray model per farm, so that the geometry is no identity code either."""
    if not cfg.style:
        return cfg
    rng = np.random.default_rng([cfg.robots, STREAM, 5])
    # Quantized: the per-geometry texture cache stays small.
    wall = round(float(rng.uniform(0.06, 0.16)) * 50) / 50
    hole = round(float(rng.uniform(0.07, 0.15)) * 50) / 50
    return cfg.replace(wall=wall, hole_radius=hole)


def layout(cfg: FarmConfig) -> str:
    """The farm's bench orientation (one per farm: slots are numbered per farm)."""
    rng = np.random.default_rng([cfg.robots, STREAM, 1])
    return _pick(rng, _families(cfg, "layouts"))


def slot_pitch(cfg: FarmConfig) -> tuple[float, float]:
    """Bench slot spacing (x, y) in cells for the farm's layout."""
    long_side = cfg.cols + 2 * cfg.border + IMAGE_GAP
    short_side = cfg.rows + 2 * cfg.border + IMAGE_GAP
    if layout(cfg) == "crosswise":
        return short_side, long_side
    return long_side, short_side


def _scene(cfg: FarmConfig, rng: np.random.Generator, images, extent: tuple[float, float], lights: bool) -> Scene:
    w, h = _pick(rng, images)
    fit = min(w / (extent[0] + 2.0), h / (extent[1] + 2.0))
    ppc = float(fit * rng.uniform(0.5, 0.97))
    bg = _pick(rng, BACKGROUNDS[_pick(rng, _families(cfg, "backgrounds"))])
    if lights:
        tint = np.array(_pick(rng, LIGHTS[_pick(rng, _families(cfg, "lights"))]), np.float32)
    else:
        tint = np.ones(3, np.float32)
    tint = (tint * rng.uniform(0.95, 1.05, 3)).astype(np.float32)
    k1 = float(rng.uniform(-0.22, 0.02))
    return Scene(
        image=(int(w), int(h)),
        ppc=ppc,
        k1=(k1, k1),
        tilt_deg=float(rng.uniform(0.5, 8.0)),
        background=bg,
        tint=tint,
        vignetting=float(rng.uniform(0.0, 0.45)),
        noise_sigma=float(rng.uniform(0.005, 0.04)),
        jpeg_quality=0 if rng.random() < 0.15 else int(rng.integers(70, 96)),
        glare=float(rng.uniform(0.1, 0.45)) if rng.random() < 0.4 else 0.0,
        shadow=float(rng.uniform(0.15, 0.5)) if rng.random() < 0.4 else 0.0,
    )


def grower_scene(cfg: FarmConfig, g: int) -> Scene:
    rng = np.random.default_rng([cfg.robots, STREAM, 2, g])
    px, py = slot_pitch(cfg)
    return _scene(cfg, rng, GROW_IMAGES, (px * cfg.bench_cols, py * cfg.bench_rows), lights=True)


def seeder_scene(cfg: FarmConfig, s: int) -> Scene:
    rng = np.random.default_rng([cfg.robots, STREAM, 3, s])
    extent = (cfg.cols + 2 * cfg.border + 1.0, cfg.rows + 2 * cfg.border + 1.0)
    return _scene(cfg, rng, SEED_IMAGES, extent, lights=False)


def slot_fill(cfg: FarmConfig, g: int) -> float:
    """Share of a bench's slots holding a raft: full and sparse benches."""
    rng = np.random.default_rng([cfg.robots, STREAM, 4, g])
    return 1.0 if rng.random() < cfg.full_bench_share else float(rng.uniform(0.3, 1.0))


def exposure(rng: np.random.Generator) -> float:
    return float(rng.uniform(0.75, 1.25))


def highlights(scene: Scene, width: int, height: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """An additive glare blob and a multiplicative shadow band for one capture ([H x W x 1] each)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    add = np.zeros((height, width, 1), np.float32)
    mul = np.ones((height, width, 1), np.float32)
    if scene.glare > 0:
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        r = rng.uniform(0.05, 0.2) * width
        add[..., 0] = scene.glare * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * r * r))
    if scene.shadow > 0:
        a = rng.uniform(0, np.pi)
        d = np.cos(a) * (xs - width / 2) + np.sin(a) * (ys - height / 2)
        off, soft = rng.uniform(-0.3, 0.3) * width, rng.uniform(0.02, 0.1) * width
        mul[..., 0] = 1.0 - scene.shadow / (1.0 + np.exp(-(d - off) / soft))
    return add, mul


def held_out_in_params(params: dict) -> list[str]:
    """`held_out_seen` for a simulated farm's truth/params.json (older farms: classic look)."""
    used = params.get("families")
    if used is None:
        used = {**CLASSIC, "crops": [f for f, m in CROPS.items() if set(params.get("plant_types", [])) & set(m)]}
    return [f"{axis}={fam}" for axis, fam in HELD_OUT.items() if fam in used.get(axis, [])]
