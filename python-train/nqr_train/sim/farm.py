"""The farm: seeders, growers, the schedule that shuffles rafts onto benches, and the writer.

`plan(cfg)` decides everything that is not pixels (which raft goes where and when);
`generate(cfg, out)` renders every capture in parallel worker processes and writes
the dataset described in docs/dataset.md. Every random draw comes from a stream
keyed by (cfg.seed, stream, index), so the output is the same bytes for the same
seed whatever the number of workers.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .. import parallel
from ..dataset import DATASET_VERSION
from . import raft as rafts
from . import style
from .camera import Camera, make_camera, vignette
from .config import PLANT_TYPES, FarmConfig

EPOCH = dt.datetime(2026, 1, 5, tzinfo=dt.UTC)
SLOT_PITCH = (9.0, 13.0)  # classic bench slot spacing in cells (rafts lie turned 90° on the bench)

# Random streams (first key after the farm seed).
_PLAN, _RAFT, _SEEDER, _GROWER, _SEED_SHOT, _GROW_SHOT, _PLACEMENT, _FISHEYE = 0, 1, 2, 3, 4, 5, 6, 7


@dataclass
class SeedingShot:
    raft: int  # physical raft index
    seeder: int
    capture: int  # per-seeder sequence number
    day: float


@dataclass
class GrowRaft:
    raft: int
    grower: int
    slot: int
    rotated_180: bool
    has_seeding_image: bool


@dataclass
class Plan:
    cfg: FarmConfig
    plant_of: list[int]  # physical raft -> plant type index
    seeded_day: list[float]  # physical raft -> seeding time (days since EPOCH)
    shots: list[SeedingShot]
    benches: list[list[GrowRaft]]  # per grower
    capture_days: list[list[float]]  # per grower


def plan(cfg: FarmConfig) -> Plan:
    """Who holds which raft, when everything is photographed. No pixels."""
    rng = np.random.default_rng([cfg.seed, _PLAN])
    span = 30.0 * cfg.months
    germ_lo, germ_hi = cfg.germination_days
    types = style.plant_types(cfg)
    plant_of: list[int] = []
    seeded_day: list[float] = []
    benches: list[list[GrowRaft]] = []
    capture_days: list[list[float]] = []
    seen: list[int] = []
    for g in range(cfg.growers):
        fill = style.slot_fill(cfg, g) if cfg.style else cfg.slot_fill
        filled = np.nonzero(rng.random(cfg.slots) < fill)[0]
        if len(filled) == 0:
            filled = np.array([rng.integers(cfg.slots)])
        load = rng.uniform(germ_hi + 1, span)
        main_type = int(rng.choice(types))
        mixed = rng.random() < cfg.mixed_bench_share
        bench = []
        for slot in filled:
            idx = len(plant_of)
            t = int(rng.choice(types)) if mixed and rng.random() < 0.5 else main_type
            plant_of.append(t)
            seeded_day.append(load - rng.uniform(germ_lo, germ_hi) - rng.uniform(0, 0.5))
            has_image = bool(rng.random() >= cfg.unseen_raft_share)
            if has_image:
                seen.append(idx)
            bench.append(GrowRaft(idx, g, int(slot), bool(rng.random() < cfg.rotate_180_share), has_image))
        benches.append(bench)
        first = max(seeded_day[r.raft] for r in bench) + cfg.first_capture_day
        capture_days.append([first + k * cfg.capture_interval_h / 24.0 for k in range(cfg.captures)])
    # Rafts that were seeded and photographed but never reached a bench of this farm.
    n_lost = int(round(len(seen) * cfg.lost_raft_share / max(1e-9, 1 - cfg.lost_raft_share)))
    for _ in range(n_lost):
        seen.append(len(plant_of))
        plant_of.append(int(rng.choice(types)))
        seeded_day.append(rng.uniform(0, span))
    order = sorted(seen, key=lambda r: seeded_day[r])
    seeder_of = rng.integers(0, cfg.seeders, len(order))
    counters = [0] * cfg.seeders
    shots = []
    for r, s in zip(order, seeder_of, strict=True):
        shots.append(SeedingShot(r, int(s), counters[s], seeded_day[r]))
        counters[s] += 1
    return Plan(cfg, plant_of, seeded_day, shots, benches, capture_days)


def seeder_name(s: int) -> str:
    return f"S{s:02d}"


def grower_name(g: int) -> str:
    return f"G{g:03d}"


def seeding_raft_id(shot: SeedingShot) -> str:
    return f"{seeder_name(shot.seeder)}/{shot.capture:06d}"


def timestamp(day: float) -> str:
    return (EPOCH + dt.timedelta(days=day)).isoformat().replace("+00:00", "Z")


def month_of(day: float) -> int:
    return int(day // 30)


# ----------------------------------------------------------------------------- looks


def _lighting(cfg: FarmConfig, month: int, rng: np.random.Generator, tint) -> np.ndarray:
    """Per-channel gain of a capture: the camera's white balance, the month's drift, exposure."""
    drift_rng = np.random.default_rng([cfg.seed, 9, month])
    drift = 1.0 + cfg.month_light_drift * drift_rng.normal(0, 1, 3)
    gain = drift * rng.uniform(0.93, 1.07)
    if tint is not None:
        gain = gain * np.array(tint)
    if cfg.style:
        gain = gain * style.exposure(rng)
    return gain.astype(np.float32)


SOIL = (0.42, 0.30, 0.20)  # classic dry soil


def _soil(cfg: FarmConfig, month: int, wetness: float, base=SOIL) -> np.ndarray:
    drift_rng = np.random.default_rng([cfg.seed, 10, month])
    dry = np.array(base) * (1 + cfg.month_soil_drift * drift_rng.normal(0, 1, 3))
    wet = dry * (1 - cfg.watering_darkening) * np.array([0.95, 0.92, 0.9])
    return (dry * (1 - wetness) + wet * wetness).astype(np.float32)


FOAM = np.array([0.86, 0.86, 0.83], np.float32)


# ----------------------------------------------------------------------------- rendering


def _raft_pose(cfg: FarmConfig, centre: np.ndarray, angle: float) -> np.ndarray:
    """2x3 affine: raft frame (u, v) -> plane (X, Y), rotating by `angle` about the raft centre."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])
    mid = np.array([cfg.cols / 2, cfg.rows / 2])
    return np.concatenate([R, (centre - R @ mid)[:, None]], axis=1)


def _apply(A: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ A[:, :2].T + A[:, 2]


def raft_outline(cfg: FarmConfig) -> np.ndarray:
    """Physical raft corners in the raft frame, starting at the raft's origin corner, clockwise."""
    b = cfg.border
    return np.array([[-b, -b], [cfg.cols + b, -b], [cfg.cols + b, cfg.rows + b], [-b, cfg.rows + b]])


def grid_vertices(cfg: FarmConfig) -> np.ndarray:
    """Grid vertices in the raft frame, row-major: index r * (cols + 1) + c is (u, v) = (c, r)."""
    r, c = np.mgrid[0 : cfg.rows + 1, 0 : cfg.cols + 1]
    return np.stack([c.ravel(), r.ravel()], axis=1).astype(np.float64)


class _Composer:
    """Draws raft textures into one camera image through the camera's plane lookup."""

    def __init__(self, cam: Camera, rgb, stripes: float, period: float = 0.8, speckle: float = 0.0):
        self.cam = cam
        self.X, self.Y = cam.plane_lookup()
        self.background = _background(self.X, self.Y, rgb, stripes, period, speckle)

    def compose(self, cfg: FarmConfig, layers: list[tuple[np.ndarray, np.ndarray, int]]) -> np.ndarray:
        """`layers`: (texture, pose, ppc). Returns the RGB float image before photometry."""
        img = self.background.copy()
        for tex, pose, ppc in layers:
            corners = self.cam.project(_apply(pose, raft_outline(cfg)))
            x0, y0 = np.maximum(np.floor(corners.min(0)).astype(int) - 2, 0)
            x1, y1 = np.minimum(np.ceil(corners.max(0)).astype(int) + 3, [self.cam.width, self.cam.height])
            if x1 <= x0 or y1 <= y0:
                continue
            X, Y = self.X[y0:y1, x0:x1] - pose[0, 2], self.Y[y0:y1, x0:x1] - pose[1, 2]
            # Inverse of the rotation part (orthonormal): raft frame = R^T (plane - t).
            u = pose[0, 0] * X + pose[1, 0] * Y
            v = pose[0, 1] * X + pose[1, 1] * Y
            mx = ((u + cfg.border) * ppc - 0.5).astype(np.float32)
            my = ((v + cfg.border) * ppc - 0.5).astype(np.float32)
            h, w = tex.shape[:2]
            inside = (mx > -0.5) & (mx < w - 0.5) & (my > -0.5) & (my < h - 0.5)
            warped = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            region = img[y0:y1, x0:x1]
            region[inside] = warped[inside]
        return img


def _finish(img: np.ndarray, gain: np.ndarray, vig: np.ndarray, rng, noise: float, scene=None) -> np.ndarray:
    """Photometry: white balance and exposure, vignetting, glare and shadow (styled farms),
    sensor noise; RGB float -> BGR uint8."""
    out = img * gain[None, None, :] * vig
    if scene is not None:
        add, mul = style.highlights(scene, out.shape[1], out.shape[0], rng)
        out = out * mul + add
    out += rng.normal(0, noise, out.shape[:2])[..., None].astype(np.float32)
    out = np.clip(out, 0, 1) ** (1 / 1.1)
    return cv2.cvtColor((out * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)


def _background(X: np.ndarray, Y: np.ndarray, rgb, stripes: float, period: float = 0.8, speckle: float = 0.0):
    pattern = 1.0 + stripes * np.sin(X * 2 * np.pi / period) + 0.03 * np.sin(Y * 2 * np.pi / 3.1)
    if speckle:  # fine texture (brushed metal, moulded plastic) without a random stream
        pattern = pattern + speckle * np.sin(X * 97.3 + 3.1 * np.sin(Y * 11.7)) * np.sin(Y * 89.1)
    return (pattern[..., None] * np.array(rgb, np.float32)[None, None, :]).astype(np.float32)


MASK_CELL_PX = 40  # plant masks: the raft frame at the growth measurement's resolution


def _write(path: Path, bgr: np.ndarray, quality: int) -> None:
    """JPEG at `quality`, or PNG when it is 0 (the name's suffix must agree: `image_suffix`)."""
    if quality:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    else:
        ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise RuntimeError(f"{path}: image encoding failed")
    tmp = path.with_suffix(".part")
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)  # a watcher never sees a half-written capture


def seeder_scene(cfg: FarmConfig, s: int) -> style.Scene:
    """A seeder's camera and surroundings: the config's for a classic farm."""
    if cfg.style:
        return style.seeder_scene(cfg, s)
    bg = ((0.20, 0.20, 0.21), 0.04, 0.8, 0.0)
    return style.Scene(cfg.seed_image, cfg.seed_ppc, cfg.seed_k1, cfg.seed_tilt_deg, bg, None,
                       cfg.vignetting * 0.4, cfg.noise_sigma, cfg.jpeg_quality, 0.0, 0.0)  # fmt: skip


def grower_scene(cfg: FarmConfig, g: int) -> style.Scene:
    if cfg.style:
        return style.grower_scene(cfg, g)
    bg = ((0.16, 0.18, 0.21), 0.02, 0.8, 0.0)
    return style.Scene(cfg.grow_image, cfg.grow_ppc, cfg.grow_k1, cfg.grow_tilt_deg, bg, cfg.grow_tint,
                       cfg.vignetting, cfg.noise_sigma, cfg.jpeg_quality, 0.0, 0.0)  # fmt: skip


def image_suffix(scene: style.Scene) -> str:
    return ".jpg" if scene.jpeg_quality else ".png"


def seeding_image(cfg: FarmConfig, shot: SeedingShot) -> str:
    suffix = image_suffix(seeder_scene(cfg, shot.seeder))
    return f"seeding/{seeder_name(shot.seeder)}/{shot.capture:06d}{suffix}"


def growing_image(cfg: FarmConfig, g: int, k: int) -> str:
    return f"growing/{grower_name(g)}/{k:04d}{image_suffix(grower_scene(cfg, g))}"


def seeder_camera(cfg: FarmConfig, s: int) -> Camera:
    rng = np.random.default_rng([cfg.robots, _SEEDER, s])
    sc = seeder_scene(cfg, s)
    return make_camera(rng, sc.image, sc.ppc, sc.k1, sc.tilt_deg)


def grower_camera(cfg: FarmConfig, g: int) -> Camera:
    rng = np.random.default_rng([cfg.robots, _GROWER, g])
    sc = grower_scene(cfg, g)
    # On a stream of its own, drawn only when asked for: every other farm stays as it was.
    fisheye = cfg.grow_fisheye > 0 and np.random.default_rng([cfg.robots, _FISHEYE, g]).random() < cfg.grow_fisheye
    return make_camera(rng, sc.image, sc.ppc, sc.k1, sc.tilt_deg, fisheye=fisheye)


def slot_centre(cfg: FarmConfig, slot: int) -> np.ndarray:
    r, c = divmod(slot, cfg.bench_cols)
    px, py = style.slot_pitch(cfg) if cfg.style else SLOT_PITCH
    return np.array([(c - (cfg.bench_cols - 1) / 2) * px, (r - (cfg.bench_rows - 1) / 2) * py])


def slot_centres_px(cfg: FarmConfig, g: int) -> np.ndarray:
    """Every slot's centre in grower g's raw image [slots x 2], row-major: the grower's
    `[bench_layout] centres_px` (what `nqr-grower layout` measures on a full bench)."""
    return grower_camera(cfg, g).project(np.stack([slot_centre(cfg, s) for s in range(cfg.slots)]))


def raft_look(cfg: FarmConfig, raft: int, wetness: float, month: int, growing: bool) -> rafts.Look:
    """Soil and foam colours of one view of a raft."""
    if not cfg.style:
        return rafts.Look(_soil(cfg, month, wetness), FOAM * 0.97 if growing else FOAM, wetness)
    look = style.raft_look(cfg, raft, growing)
    return rafts.Look(_soil(cfg, month, wetness, look.soil), look.foam * (0.97 if growing else 1.0), wetness)


_COMPOSERS: dict = {}


def _composer(key, cam: Camera, background) -> _Composer:
    """Per-process cache: seeders' cameras are kept, growers' one at a time. The key holds
    the camera itself: robot numbers repeat across farms, and a forked worker inherits its
    parent's cache (a stale camera drew images that disagreed with their labels)."""
    key = (*key, cam.width, cam.height, *(a.tobytes() for a in (cam.K, cam.dist, cam.rvec, cam.tvec)), cam.fisheye,
           background)  # fmt: skip
    if key not in _COMPOSERS:
        if key[0] == "G":
            for k in [k for k in _COMPOSERS if k[0] == "G"]:
                del _COMPOSERS[k]
        _COMPOSERS[key] = _Composer(cam, *background)
    return _COMPOSERS[key]


def render_seeding(cfg: FarmConfig, p: Plan, shot: SeedingShot, out: Path | None) -> dict:
    """Render one seeding capture; write it under `out` if given; return its label."""
    rng = np.random.default_rng([cfg.seed, _SEED_SHOT, shot.raft])
    cam = seeder_camera(cfg, shot.seeder)
    scene = seeder_scene(cfg, shot.seeder)
    comp = _composer(("S", shot.seeder), cam, scene.background)
    rcfg = style.raft_cfg(cfg)
    identity = rafts.make_raft(rcfg, shot.raft, PLANT_TYPES[p.plant_of[shot.raft]])
    month = month_of(shot.day)
    look = raft_look(cfg, shot.raft, 0.15, month, growing=False)
    tex, _ = rafts.render(rcfg, identity, cfg.render_seed_ppc, look, rng)
    centre = rng.normal(0, cfg.seed_pose_jitter, 2)
    angle = np.deg2rad(rng.normal(0, cfg.seed_pose_rotation_deg))
    pose = _raft_pose(cfg, centre, angle)
    img = comp.compose(cfg, [(tex, pose, cfg.render_seed_ppc)])
    vig = vignette(cam.width, cam.height, scene.vignetting, rng)
    gain = _lighting(cfg, month, rng, scene.tint)
    bgr = _finish(img, gain, vig, rng, scene.noise_sigma, scene if cfg.style else None)
    name = seeding_image(cfg, shot)
    if out is not None:
        _write(out / name, bgr, scene.jpeg_quality)
    label = {
        "image": name,
        "robot": seeder_name(shot.seeder),
        "raft": seeding_raft_id(shot),
        "time": timestamp(shot.day),
        "corners": _r(cam.project(_apply(pose, raft_outline(cfg)))),
        "vertices": _r(cam.project(_apply(pose, grid_vertices(cfg)))),
        "seeds": [
            [*xy, *uv]
            for xy, uv in zip(_r(cam.project(_apply(pose, identity.seeds_uv))), _r(identity.seeds_uv, 4), strict=True)
        ],
    }
    return {"label": label, "bgr": bgr if out is None else None}


def bench_poses(cfg: FarmConfig, p: Plan, g: int) -> list[np.ndarray]:
    """Where each raft of grower g's bench lies: raft frame -> bench plane (2x3 affine)."""
    rng = np.random.default_rng([cfg.seed, _PLACEMENT, g])
    base = style.LAYOUTS[style.layout(cfg)] if cfg.style else np.pi / 2
    poses = []
    for r in p.benches[g]:
        centre = slot_centre(cfg, r.slot) + rng.normal(0, cfg.placement_jitter, 2)
        angle = base + np.deg2rad(rng.normal(0, cfg.placement_rotation_deg)) + (np.pi if r.rotated_180 else 0)
        poses.append(_raft_pose(cfg, centre, angle))
    return poses


def render_grower(cfg: FarmConfig, p: Plan, g: int, out: Path | None) -> dict:
    """Render every capture of grower g's bench; return labels and the true plant coverage."""
    cam = grower_camera(cfg, g)
    scene = grower_scene(cfg, g)
    comp = _composer(("G", g), cam, scene.background)
    bench = p.benches[g]
    rng = np.random.default_rng([cfg.seed, _GROW_SHOT, g])
    rcfg = style.raft_cfg(cfg)
    identities = [rafts.make_raft(rcfg, r.raft, PLANT_TYPES[p.plant_of[r.raft]]) for r in bench]
    poses = bench_poses(cfg, p, g)
    jostles = [rng.normal(0, cfg.jostle_sigma, (len(i.seeds_uv), 2)) for i in identities]
    fresh = [rng.normal(0, 1, i.moisture.shape).astype(np.float32) for i in identities]
    labels, coverage, images = [], [], []
    ppc = cfg.render_grow_ppc
    for k, day in enumerate(p.capture_days[g]):
        month = month_of(day)
        wet = float(np.clip(0.75 + rng.normal(0, 0.12), 0.4, 1.0))
        layers, cov = [], []
        for r, ident, pose, jos, fr in zip(bench, identities, poses, jostles, fresh, strict=True):
            age = day - p.seeded_day[r.raft]
            look = raft_look(cfg, r.raft, wet, month, growing=True)
            tex, mask = rafts.render(rcfg, ident, ppc, look, rng, age=age, moisture_fresh=fr, jostle=jos)
            layers.append((tex, pose, ppc))
            cov.append(rafts.subpatch_coverage(cfg, ppc, mask))
            if cfg.plant_masks and out is not None:
                name = f"truth/plant_masks/{grower_name(g)}/{k:04d}-{r.slot}.png"
                path = out / name
                path.parent.mkdir(parents=True, exist_ok=True)
                ok, buf = cv2.imencode(".png", rafts.normalized_mask(cfg, ppc, mask, MASK_CELL_PX))
                if not ok:
                    raise RuntimeError(f"{path}: PNG encoding failed")
                path.write_bytes(buf.tobytes())
        img = comp.compose(cfg, layers)
        vig = vignette(cam.width, cam.height, scene.vignetting, rng)
        gain = _lighting(cfg, month, rng, scene.tint)
        bgr = _finish(img, gain, vig, rng, scene.noise_sigma, scene if cfg.style else None)
        name = growing_image(cfg, g, k)
        if out is not None:
            _write(out / name, bgr, scene.jpeg_quality)
        else:
            images.append(bgr)
        labels.append(
            {
                "image": name,
                "robot": grower_name(g),
                "capture": k,
                "time": timestamp(day),
                "rafts": [
                    {
                        "slot": r.slot,
                        "rotated_180": r.rotated_180,
                        "corners": _r(cam.project(_apply(pose, raft_outline(cfg)))),
                        "vertices": _r(cam.project(_apply(pose, grid_vertices(cfg)))),
                    }
                    for r, pose in zip(bench, poses, strict=True)
                ],
            }
        )
        coverage.append(np.stack(cov))
    # [rafts x captures x rows x cols x 5 x 5]
    cov_arr = np.stack(coverage, axis=1).astype(np.float16) if bench else None
    return {"grower": g, "labels": labels, "coverage": cov_arr, "images": images}


def _r(a: np.ndarray, nd: int = 2) -> list:
    return np.round(np.asarray(a, dtype=np.float64), nd).tolist()


# ----------------------------------------------------------------------------- writer


def _seed_task(args):
    cfg, p, shot, out = args
    return render_seeding(cfg, p, shot, out)["label"]


def _grow_task(args):
    cfg, p, g, out = args
    res = render_grower(cfg, p, g, out)
    return res["grower"], res["labels"], res["coverage"]


def generate(cfg: FarmConfig, out: Path, workers: int | None = None, progress: bool = True) -> dict:
    """Write the whole farm to `out`. Returns a summary (counts and seconds)."""
    t0 = time.time()
    out = Path(out)
    p = plan(cfg)
    for s in range(cfg.seeders):
        (out / "seeding" / seeder_name(s)).mkdir(parents=True, exist_ok=True)
    for g in range(cfg.growers):
        (out / "growing" / grower_name(g)).mkdir(parents=True, exist_ok=True)
    for d in ("cameras", "labels", "truth"):
        (out / d).mkdir(parents=True, exist_ok=True)

    workers = workers or min(os.cpu_count() or 1, 8)
    tasks = [(_grow_task, (cfg, p, g, out)) for g in range(cfg.growers)]
    tasks += [(_seed_task, (cfg, p, shot, out)) for shot in p.shots]
    seed_labels: dict[int, dict] = {}
    grow_results: dict[int, tuple] = {}
    bar = tqdm(total=len(tasks), desc="captures", unit="task", disable=not progress)
    with parallel.pool(workers) as pool:
        for kind, res in pool.imap_unordered(_run_task, list(enumerate(tasks)), chunksize=1):
            if kind == "seed":
                seed_labels[res[0]] = res[1]
            else:
                grow_results[res[0]] = res[1:]
            bar.update(1)
    bar.close()
    _write_metadata(cfg, p, out, seed_labels, grow_results)
    n_grow = sum(len(b) for b in p.benches)
    summary = {
        "preset": cfg.preset,
        "seed": cfg.seed,
        "growers": cfg.growers,
        "seeders": cfg.seeders,
        "seeding_images": len(p.shots),
        "bench_images": cfg.growers * cfg.captures,
        "grow_rafts": n_grow,
        "queries_with_match": sum(1 for b in p.benches for r in b if r.has_seeding_image),
        "seconds": round(time.time() - t0, 1),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _run_task(item):
    i, (fn, args) = item
    if fn is _seed_task:
        return "seed", (i, fn(args))
    g, labels, cov = fn(args)
    return "grow", (g, labels, cov)


def _write_metadata(cfg: FarmConfig, p: Plan, out: Path, seed_labels: dict, grow_results: dict) -> None:
    robots = []
    for s in range(cfg.seeders):
        cam = seeder_camera(cfg, s)
        name = seeder_name(s)
        (out / "cameras" / f"{name}.json").write_text(json.dumps(cam.calibration(), indent=1) + "\n")
        robots.append({"name": name, "role": "seeder", "camera": f"cameras/{name}.json"})
    for g in range(cfg.growers):
        cam = grower_camera(cfg, g)
        name = grower_name(g)
        (out / "cameras" / f"{name}.json").write_text(json.dumps(cam.calibration(), indent=1) + "\n")
        robots.append({"name": name, "role": "grower", "camera": f"cameras/{name}.json", "slots": cfg.slots})
    captures = [
        {
            "image": seeding_image(cfg, s),
            "robot": seeder_name(s.seeder),
            "time": timestamp(s.day),
        }
        for s in p.shots
    ]
    for g in range(cfg.growers):
        for k, day in enumerate(p.capture_days[g]):
            captures.append({"image": growing_image(cfg, g, k), "robot": grower_name(g), "time": timestamp(day)})
    farm = {
        "format": "nqr-farm",
        "version": DATASET_VERSION,
        "grid": {"rows": cfg.rows, "cols": cfg.cols},
        "bench": {"rows": cfg.bench_rows, "cols": cfg.bench_cols},
        "robots": robots,
        "captures": captures,
    }
    (out / "farm.json").write_text(json.dumps(farm, indent=1) + "\n")

    with open(out / "labels" / "seeding.jsonl", "w") as f:
        for i in sorted(seed_labels):
            f.write(json.dumps(seed_labels[i]) + "\n")
    with open(out / "labels" / "growing.jsonl", "w") as f:
        for g in sorted(grow_results):
            for lab in grow_results[g][0]:
                f.write(json.dumps(lab) + "\n")

    shot_of = {s.raft: s for s in p.shots}
    pairs, unseen, bench_rafts = [], [], []
    for bench in p.benches:
        for r in bench:
            grow_id = f"{grower_name(r.grower)}/{r.slot}"
            bench_rafts.append(r)
            if r.has_seeding_image:
                pairs.append(
                    {
                        "seeding": seeding_raft_id(shot_of[r.raft]),
                        "grower": grower_name(r.grower),
                        "slot": r.slot,
                        "rotated_180": r.rotated_180,
                    }
                )
            else:
                unseen.append(grow_id)
    placed = {r.raft for r in bench_rafts}
    lost = [seeding_raft_id(s) for s in p.shots if s.raft not in placed]
    corr = {"pairs": pairs, "grow_rafts_without_seeding_image": unseen, "seeding_rafts_never_placed": lost}
    (out / "truth" / "correspondence.json").write_text(json.dumps(corr, indent=1) + "\n")

    # Per-seed truth of every physical raft with a seeding image or on a bench.
    cols = {k: [] for k in ("raft", "u", "v", "hole_distance", "germinated", "rate")}
    raft_ids = []
    for r in sorted(set(shot_of) | placed):
        ident = rafts.make_raft(style.raft_cfg(cfg), r, PLANT_TYPES[p.plant_of[r]])
        n = len(ident.seeds_uv)
        cols["raft"].append(np.full(n, len(raft_ids)))
        cols["u"].append(ident.seeds_uv[:, 0])
        cols["v"].append(ident.seeds_uv[:, 1])
        cols["hole_distance"].append(ident.hole_distance)
        cols["germinated"].append(ident.germinated)
        cols["rate"].append(ident.rate)
        raft_ids.append(seeding_raft_id(shot_of[r]) if r in shot_of else "")
    np.savez_compressed(
        out / "truth" / "seeds.npz", seeding_raft=np.array(raft_ids), **{k: np.concatenate(v) for k, v in cols.items()}
    )
    cov_ids, cov = [], []
    for g in sorted(grow_results):
        arr = grow_results[g][1]
        for i, r in enumerate(p.benches[g]):
            cov_ids.append(f"{grower_name(g)}/{r.slot}")
            cov.append(arr[i])
    if cov:
        np.savez_compressed(out / "truth" / "growth.npz", grow_raft=np.array(cov_ids), coverage=np.stack(cov))
    params = {
        "config": cfg.to_json(),
        "plant_types": [PLANT_TYPES[t].name for t in style.plant_types(cfg)],
        "families": style.families_used(cfg),
        "effect": {
            "germination": "p = type.germination * (1 - effect_germination * min(d / effect_radius, 1))",
            "rate": "rate = (1 - effect_rate * min(d / effect_radius, 1)) * lognormal(0, rate_sigma)",
            "effect_germination": cfg.effect_germination,
            "effect_rate": cfg.effect_rate,
            "effect_radius": cfg.effect_radius,
        },
        "raft_types": {seeding_raft_id(s): PLANT_TYPES[p.plant_of[s.raft]].name for s in p.shots},
    }
    (out / "truth" / "params.json").write_text(json.dumps(params, indent=1) + "\n")
