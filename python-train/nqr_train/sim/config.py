"""Farm simulator configuration: every knob of the synthetic farm, and the presets.

The `paper` preset is the one every published figure is measured on. Its values
are chosen to reproduce the difficulties the N-QR paper names (§III-A, §IV-A):
identical grids on every raft, seeding and growing cameras that differ in
resolution, lighting and lens, plants that grow, move and occlude, soil that
changes with watering, rafts put down turned 180°, and an open set of rafts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass(frozen=True)
class PlantType:
    """Looks and biology of one crop. Colours are RGB in [0, 1]."""

    name: str
    leaf_rgb: tuple[float, float, float]
    seed_rgb: tuple[float, float, float]
    leaves: int  # leaves of a grown plant
    leaf_aspect: float  # leaf width / length
    size: float  # leaf length of a full-rate plant at `mature_day`, in cell widths
    mature_day: float  # age (days since seeding) at which leaf length reaches `size`
    germination: float  # germination probability of a seed placed in the hole
    seed_size: float = 0.09  # seed length, cells
    seed_aspect: float = 0.5  # seed width / length (round seeds near 1)


PLANT_TYPES: tuple[PlantType, ...] = (
    PlantType("green-leaf-lettuce", (0.38, 0.68, 0.20), (0.80, 0.74, 0.58), 6, 0.62, 0.42, 16, 0.92),
    PlantType("red-leaf-lettuce", (0.52, 0.20, 0.22), (0.78, 0.72, 0.60), 6, 0.60, 0.40, 17, 0.90),
    PlantType("basil", (0.20, 0.55, 0.18), (0.10, 0.09, 0.08), 4, 0.55, 0.34, 18, 0.88),
    PlantType("kale", (0.22, 0.42, 0.30), (0.28, 0.18, 0.12), 5, 0.45, 0.44, 15, 0.93),
    PlantType("arugula", (0.30, 0.58, 0.16), (0.55, 0.38, 0.20), 7, 0.30, 0.46, 14, 0.94),
    PlantType("spinach", (0.14, 0.44, 0.14), (0.55, 0.50, 0.36), 5, 0.70, 0.38, 16, 0.85),
    PlantType("romaine", (0.44, 0.70, 0.26), (0.82, 0.78, 0.66), 5, 0.40, 0.48, 17, 0.91),
    PlantType("bok-choy", (0.42, 0.64, 0.30), (0.20, 0.12, 0.10), 5, 0.75, 0.40, 14, 0.90),
    PlantType("purple-basil", (0.30, 0.12, 0.28), (0.10, 0.09, 0.08), 4, 0.55, 0.32, 19, 0.86),
    PlantType("mizuna", (0.36, 0.62, 0.18), (0.50, 0.36, 0.22), 8, 0.22, 0.44, 15, 0.92),
    # Only styled farms grow these (sim/style.py CROPS); the presets use the ones above.
    PlantType("chives", (0.28, 0.55, 0.22), (0.08, 0.07, 0.07), 3, 0.10, 0.50, 16, 0.85, 0.07, 0.6),
    PlantType("pea-shoots", (0.45, 0.72, 0.30), (0.75, 0.70, 0.40), 4, 0.35, 0.50, 12, 0.95, 0.10, 0.95),
    PlantType("mache", (0.20, 0.50, 0.16), (0.72, 0.66, 0.50), 12, 0.85, 0.22, 18, 0.88, 0.06, 0.8),
    PlantType("tatsoi", (0.12, 0.38, 0.14), (0.22, 0.14, 0.10), 10, 0.90, 0.28, 15, 0.90, 0.06, 0.95),
    PlantType("claytonia", (0.40, 0.66, 0.28), (0.08, 0.07, 0.07), 9, 0.95, 0.24, 16, 0.87, 0.05, 0.95),
    PlantType("red-amaranth", (0.58, 0.12, 0.26), (0.12, 0.08, 0.06), 6, 0.55, 0.36, 15, 0.90, 0.04, 0.95),
    PlantType("red-mustard", (0.40, 0.14, 0.30), (0.30, 0.16, 0.10), 5, 0.65, 0.42, 14, 0.92, 0.06, 0.95),
)


@dataclass(frozen=True)
class FarmConfig:
    """All parameters of a simulated farm. Lengths are in cell widths unless named `_px`."""

    preset: str = "paper"
    seed: int = 0
    growers: int = 100
    seeders: int = 1

    # Raft: rows x cols cells of soil, each with a central hole; a foam border around.
    rows: int = 8
    cols: int = 12
    border: float = 0.375  # so that border * ppc is a whole number of pixels at 32 and 64 ppc
    wall: float = 0.10  # cell wall thickness
    hole_radius: float = 0.11

    # Seeding: 1 + Poisson(extra_seeds) seeds per cell, a share in the hole, the rest strayed.
    extra_seeds: float = 1.6
    empty_cell_rate: float = 0.03
    in_hole_share: float = 0.42
    hole_sigma: float = 0.035
    stray_sigma: float = 0.30

    # Planted effect: germination and growth fall with the seed's distance d from the hole centre.
    # p_germ = type.germination * (1 - effect_germination * min(d / effect_radius, 1))
    # rate   = (1 - effect_rate * min(d / effect_radius, 1)) * lognormal(0, rate_sigma)
    effect_germination: float = 0.45
    effect_rate: float = 0.35
    effect_radius: float = 0.45
    rate_sigma: float = 0.25

    # Plant types and seasons.
    plant_types: int = 6
    mixed_bench_share: float = 0.3  # benches holding more than one crop
    months: int = 4
    month_light_drift: float = 0.10  # relative brightness / colour change per month
    month_soil_drift: float = 0.08

    # Soil: persistent moisture pattern and perlite specks; what survives until growing.
    specks_per_cell: float = 1.5
    speck_persistence: float = 0.3
    speck_jitter: float = 0.08
    moisture_persistence: float = 0.1
    watering_darkening: float = 0.35

    # Plants on the bench.
    jostle_sigma: float = 0.07  # persistent displacement from handling
    capture_jitter_sigma: float = 0.015  # per-capture sway
    leaf_angle_jitter: float = 0.25  # radians, per capture

    # Benches and growers: Q = bench_rows * bench_cols slots, rafts turned 90° on the bench.
    bench_rows: int = 2
    bench_cols: int = 5
    slot_fill: float = 0.473  # share of slots holding a raft (the paper: 473 rafts on 100 robots)
    full_bench_share: float = 0.4  # styled farms: share of full benches (the rest hold 30-100%)
    rotate_180_share: float = 0.5
    placement_jitter: float = 0.25  # cells
    placement_rotation_deg: float = 3.0

    # Schedule.
    germination_days: tuple[float, float] = (9.0, 10.0)
    first_capture_day: float = 10.0  # plant age at the first grow capture (the paper's t = 10)
    captures: int = 6
    capture_interval_h: float = 24.0
    lost_raft_share: float = 0.06  # seeded rafts that never reach a bench
    unseen_raft_share: float = 0.06  # bench rafts with no seeding image

    # Seeder camera: top-down over the conveyor, high resolution.
    seed_image: tuple[int, int] = (960, 720)
    seed_ppc: float = 64.0  # pixels per cell at the image centre
    seed_k1: tuple[float, float] = (-0.05, -0.02)
    seed_tilt_deg: float = 1.0
    seed_pose_jitter: float = 0.3
    seed_pose_rotation_deg: float = 2.0

    # Grower camera: one image of the whole bench, lower resolution, grow-light tint.
    grow_image: tuple[int, int] = (1280, 720)
    grow_ppc: float = 24.0
    grow_k1: tuple[float, float] = (-0.15, -0.06)
    grow_fisheye: float = 0.0  # share of grower cameras with a fisheye lens, 100-124 degrees across, closer
    grow_tilt_deg: float = 5.0
    grow_tint: tuple[float, float, float] = (1.25, 0.78, 1.18)  # magenta LED white balance
    vignetting: float = 0.35
    noise_sigma: float = 0.02
    jpeg_quality: int = 92

    # Texture resolution used for rendering (pixels per cell in raft space).
    render_seed_ppc: int = 64
    render_grow_ppc: int = 32
    # Also write every grow raft's plant mask (truth/plant_masks/, docs/dataset.md):
    # per-pixel labels for the plant-pixel network.
    plant_masks: bool = False

    # Families per look axis (sim/style.py): empty is the classic look of the presets.
    style: dict = field(default_factory=dict)
    # The robots (cameras, benches) and the tray come from this seed instead of `seed`:
    # the same farm on other days, with other rafts (None: `seed`).
    robots_seed: int | None = None

    extra: dict = field(default_factory=dict)

    @property
    def robots(self) -> int:
        """The seed of the farm's robots and tray (`robots_seed`, else `seed`)."""
        return self.seed if self.robots_seed is None else self.robots_seed

    @property
    def slots(self) -> int:
        return self.bench_rows * self.bench_cols

    def replace(self, **changes) -> FarmConfig:
        return dataclasses.replace(self, **changes)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


PRESETS: dict[str, dict] = {
    # Easy: one crop, no lens distortion, no 180° turns, soil mostly persistent, little jostle.
    "easy": dict(
        plant_types=1,
        mixed_bench_share=0.0,
        months=1,
        month_light_drift=0.0,
        month_soil_drift=0.0,
        speck_persistence=0.85,
        moisture_persistence=0.85,
        jostle_sigma=0.02,
        rotate_180_share=0.0,
        seed_k1=(0.0, 0.0),
        grow_k1=(0.0, 0.0),
        grow_tilt_deg=1.0,
        grow_ppc=24.0,
        lost_raft_share=0.0,
        unseen_raft_share=0.0,
        effect_rate=0.2,
    ),
    "paper": dict(),
    # Hard: ten crops, stronger drift, more jostle, fewer persistent soil features, coarser growers.
    "hard": dict(
        plant_types=10,
        mixed_bench_share=0.6,
        months=6,
        month_light_drift=0.16,
        month_soil_drift=0.12,
        speck_persistence=0.15,
        moisture_persistence=0.05,
        jostle_sigma=0.12,
        capture_jitter_sigma=0.03,
        grow_ppc=21.0,
        grow_k1=(-0.20, -0.10),
        grow_tilt_deg=8.0,
        noise_sigma=0.03,
        lost_raft_share=0.12,
        unseen_raft_share=0.12,
    ),
}


def _styled_presets() -> None:
    """`wild`: every family but the held-out ones (training); `heldout`: the held-out families;
    `heldout-<axis>`: the training families but for one axis, held out.

    Both: four seeders, months of drift, and the `paper` biology; benches full or sparse.
    """
    from . import style

    common = dict(seeders=4, plant_types=10, mixed_bench_share=0.3)
    PRESETS["wild"] = dict(common, style=style.training_families())
    PRESETS["heldout"] = dict(common, style=style.held_out_families())
    for axis, fam in style.HELD_OUT.items():  # one held-out family at a time
        PRESETS[f"heldout-{axis}"] = dict(common, style={**style.training_families(), axis: [fam]})


_styled_presets()


def parse_overrides(items: list[str]) -> dict:
    """`KEY=VALUE` strings (VALUE as JSON, lists become tuples) -> FarmConfig overrides."""
    import json

    fields = {f.name: f for f in dataclasses.fields(FarmConfig)}
    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or key not in fields or key in ("preset", "extra"):
            raise ValueError(f"--set {item!r}: expected KEY=VALUE with KEY a FarmConfig field")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            raise ValueError(f"--set {item!r}: {raw!r} is not a JSON value") from None
        out[key] = tuple(value) if isinstance(value, list) else value
    return out


def preset(name: str, **overrides) -> FarmConfig:
    """The named preset with `overrides` applied (e.g. growers=10, seed=3)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    values = {**PRESETS[name], **overrides}
    if "style" in values:
        from . import style

        style.check(values["style"])
    return FarmConfig(preset=name, **values)
