"""Matching by seeds against plants in the raft frame: the rule of nqr-core's
`seedplant` (docs/models.md, "Seed-plant matching"), for experiments and shared vectors.

Each side becomes a map of the raft's sub-patches (seeds counted per sub-patch; plant
cover per sub-patch, the grower's growth shares), blurred by a Gaussian of SIGMA
sub-patches with zero past the raft, centred and scaled to unit length; a flat map is
no pattern (None). Distance = 1 - correlation, the better of the grow raft as it lies
and turned 180°.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

SUB = 5
SIGMA = 1.5
CELL_PX = 40  # pixels per cell of the rafts growth is measured on (nqr_vision::growth::CELL_PX)


def _kernel(sigma: float) -> np.ndarray:
    radius = int(np.ceil(3 * sigma))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-x * x / (2 * sigma * sigma))
    return k / k.sum()


def pattern(m: np.ndarray, sigma: float = SIGMA) -> np.ndarray | None:
    """A map [h x w] -> its pattern [h*w] float32, or None when flat."""
    m = np.asarray(m, np.float64)
    if not m.max() > m.min():
        return None
    k = _kernel(sigma)
    radius = len(k) // 2

    def blur(r):  # zero past the raft, for any length
        return np.convolve(r, k, mode="full")[radius : radius + len(r)]

    m = np.apply_along_axis(blur, 1, m)
    m = np.apply_along_axis(blur, 0, m)
    m = m.ravel() - m.mean()
    n = np.sqrt((m * m).sum())
    return None if not np.isfinite(n) or n < 1e-9 else (m / n).astype(np.float32)


# Plant pixels by soil contrast (nqr_vision::growth::soil_contrast_mask, the same rule).
CONTRAST_THRESHOLD = np.float32(2.0)
CONTRAST_L_WEIGHT = np.float32(0.2)


def soil_contrast_mask(raft: np.ndarray, cell_px: int) -> np.ndarray:
    """A normalized raft (uint8 BGR, `cell_px` per cell) -> bool [H x W]: pixels over
    CONTRAST_THRESHOLD soil spreads from both the raft's soil (median Lab of the cell
    interiors, lightness weighted by CONTRAST_L_WEIGHT) and its walls (median of each
    cell's outer band, a tenth of the cell and at least 2 px)."""
    import cv2

    h, w = raft.shape[:2]
    if raft.dtype != np.uint8 or raft.ndim != 3 or raft.shape[2] != 3 or h % cell_px or w % cell_px or not h:
        raise ValueError(f"a {raft.shape} {raft.dtype} image is not a BGR raft at {cell_px} px per cell")
    lab = cv2.cvtColor(raft, cv2.COLOR_BGR2LAB).astype(np.float32)
    lab[..., 0] *= CONTRAST_L_WEIGHT
    band = max(2, cell_px // 10)
    ky, kx = np.arange(h) % cell_px, np.arange(w) % cell_px
    inner = ((ky >= band) & (ky < cell_px - band))[:, None] & ((kx >= band) & (kx < cell_px - band))[None, :]
    soil, wall = np.median(lab[inner], 0), np.median(lab[~inner], 0)
    ds = np.sqrt(((lab - soil) ** 2).sum(-1))
    dw = np.sqrt(((lab - wall) ** 2).sum(-1))
    cut = CONTRAST_THRESHOLD * (np.median(ds[inner]) + np.float32(1e-3))
    return (ds > cut) & (dw > cut)


def mask_shares(mask: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """A mask [rows*px x cols*px] -> its share per sub-patch [rows*SUB x cols*SUB]
    (px a multiple of SUB, as nqr_vision::growth::subpatch_shares for such px)."""
    k = mask.shape[0] // rows // SUB
    return np.asarray(mask, np.float64).reshape(rows * SUB, k, cols * SUB, k).mean((1, 3))


def seed_map(seeds_uv: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Seeds [N x 2] (u, v), raft frame -> counts per sub-patch [rows*SUB x cols*SUB]."""
    h, w = rows * SUB, cols * SUB
    m = np.zeros((h, w))
    p = np.asarray(seeds_uv, np.float64).reshape(-1, 2) * SUB
    ok = np.isfinite(p).all(1) & (p[:, 0] >= 0) & (p[:, 1] >= 0) & (p[:, 0] < w) & (p[:, 1] < h)
    np.add.at(m, (p[ok, 1].astype(int), p[ok, 0].astype(int)), 1.0)
    return m


def plant_map(shares: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Cell-major growth shares [cells*25] -> cover per sub-patch [rows*SUB x cols*SUB]."""
    s = np.asarray(shares, np.float64).reshape(rows, cols, SUB, SUB)
    return s.transpose(0, 2, 1, 3).reshape(rows * SUB, cols * SUB)


def detected_seed_map(heatmaps: np.ndarray, cell_px: int, rows: int, cols: int) -> np.ndarray:
    """The seed detector's output [C x h x w] on a raft normalized at `cell_px` -> seeds per
    sub-patch (the seeder's seeding side)."""
    from . import seeds

    pts = seeds.seed_points(heatmaps)
    return seed_map((pts + 0.5) / cell_px if len(pts) else np.zeros((0, 2)), rows, cols)


def contrast_shares(raft: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """A grow raft normalized at CELL_PX -> plant cover per sub-patch by soil contrast (the
    growers' `plant_cover = "soil-contrast"`)."""
    return mask_shares(soil_contrast_mask(raft.astype(np.uint8), CELL_PX), rows, cols)


def seed_pattern(seeds_uv: np.ndarray, rows: int, cols: int) -> np.ndarray | None:
    return pattern(seed_map(seeds_uv, rows, cols))


def plant_pattern(shares: np.ndarray, rows: int, cols: int) -> np.ndarray | None:
    s = np.asarray(shares, np.float64)
    if s.size != rows * cols * SUB * SUB or not np.isfinite(s).all():
        return None
    return pattern(plant_map(s, rows, cols))


def distance(seeds: np.ndarray, plants: np.ndarray) -> tuple[float, bool]:
    """(1 - correlation, turned) of the better reading of the grow raft."""
    if seeds.shape != plants.shape:
        return 1.0, False
    a, b = float(seeds.astype(np.float64) @ plants), float(seeds.astype(np.float64) @ plants[::-1])
    return (1.0 - b, True) if b > a else (1.0 - a, False)


def readings(seeds: list[np.ndarray | None], plants: list[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
    """[queries x candidates] distances, the better reading (inf where a side has no pattern),
    and whether that reading is the grow raft turned 180°."""
    d = np.full((len(seeds), len(plants)), np.inf)
    turned = np.zeros(d.shape, bool)
    ok_p = [i for i, p in enumerate(plants) if p is not None]
    if not ok_p:
        return d, turned
    P = np.stack([plants[i] for i in ok_p]).astype(np.float64)
    for q, s in enumerate(seeds):
        if s is not None:
            s = s.astype(np.float64)
            a, b = P @ s, P[:, ::-1] @ s
            d[q, ok_p] = 1.0 - np.maximum(a, b)
            turned[q, ok_p] = b > a
    return d, turned


def distances(seeds: list[np.ndarray | None], plants: list[np.ndarray | None]) -> np.ndarray:
    """[queries x candidates] distances, the better reading; inf where a side has no pattern."""
    return readings(seeds, plants)[0]


# --- Which side fails: seed-plant matching on rafts cut with the labelled grid -------------


def _ranks(d: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rank of each query's true candidate (0: first); inf rows rank last."""
    true = d[q, t]
    return np.where(np.isfinite(true), (d[q] < true[:, None]).sum(1), d.shape[1])


MARGINS = (0.01, 0.02, 0.05, 0.1, 0.2)


def margins(d: np.ndarray, q: np.ndarray, t: np.ndarray, levels: tuple[float, ...] = MARGINS) -> list[dict]:
    """The seeder's decision rule at each margin, per query alone (the seeder also takes
    each grow raft once, most certain first): decided when the second-best candidate is
    `margin` farther than the best (1 - best with one candidate), and of those, the share
    whose best is the true one; None over no decision."""
    rows = np.sort(d[q], 1)
    best = rows[:, 0]
    second = rows[:, 1] if rows.shape[1] > 1 else np.full_like(best, np.inf)
    with np.errstate(invalid="ignore"):
        gap = np.where(np.isfinite(second), second - best, 1.0 - best)
    found = np.isfinite(best)
    right = found & (d[q].argmin(1) == t)
    out = []
    for m in levels:
        dec = found & (gap >= m)
        n = int(dec.sum())
        out.append({"margin": m, "decided": round(100 * n / max(len(q), 1), 1) if len(q) else None,
                    "right": round(100 * float((dec & right).sum()) / n, 1) if n else None})  # fmt: skip
    return out


def measure(data, models, sigmas: tuple[float, ...] = (SIGMA,), progress: bool = True) -> dict:
    """Seed-plant top-1 on `data`'s rafts cut with their labelled grids (so alignment is
    not charged), with the models' detectors on both sides, with soil contrast for the
    plants (the growers' `plant_cover = "soil-contrast"`), and with the farm's truth in
    place of either detector (truth/seeds.npz, else seeds labelled on every seeding raft;
    truth/growth.npz): which side fails. A side without truth scores null."""
    import onnxruntime as ort
    from tqdm import tqdm

    from . import align
    from .dataset import Farm

    farm = Farm.open(data)
    rows, cols = farm.rows, farm.cols
    lenses = align.lenses(farm)
    opt = ort.SessionOptions()
    opt.intra_op_num_threads = 2
    detector = ort.InferenceSession(str(models / "seeds.onnx"), opt)
    plants = ort.InferenceSession(str(models / "plants.onnx"), opt)
    manifest = {m["file"]: m for m in json.loads((models / "manifest.json").read_text())["models"]}
    s_px, p_px = int(manifest["seeds.onnx"]["cell_px"]), int(manifest["plants.onnx"]["cell_px"])

    def cut(img, robot, vertices, px):
        H = align.raft_from_label_vertices(lenses[robot], np.array(vertices), rows, cols)
        return align.normalize(img, lenses[robot], H, rows, cols, px).astype(np.float32)

    truth = {p["seeding"]: f"{p['grower']}/{p['slot']}" for p in farm.correspondence()["pairs"]}
    seed_maps, sids = [], []
    for lab in tqdm(farm.seeding_labels(), desc="seeding rafts", disable=not progress):
        if lab["raft"] not in truth:
            continue
        out = detector.run(None, {"image": cut(farm.image(lab["image"]), lab["robot"], lab["vertices"], s_px)[None]})
        seed_maps.append(detected_seed_map(out[0][0], s_px, rows, cols))
        sids.append(lab["raft"])
    plant_maps, contrast_maps, gids = [], [], []
    for lab in tqdm([g for g in farm.growing_labels() if g["capture"] == 0], desc="bench images", disable=not progress):
        img = farm.image(lab["image"])
        for r in lab["rafts"]:
            raft = cut(img, lab["robot"], r["vertices"], CELL_PX)
            contrast_maps.append(contrast_shares(raft, rows, cols))
            if p_px != CELL_PX:
                raft = cut(img, lab["robot"], r["vertices"], p_px)
            logit = plants.run(None, {"raft": raft[None]})[0][0, 0]
            # Plant where p > 1/2 (the grower also ORs excess green), at the output's stride.
            plant_maps.append(mask_shares(logit > 0, rows, cols))
            gids.append(f"{lab['robot']}/{r['slot']}")
    # The truth in place of a detector: the simulator's truth/ files, else the seeds labelled
    # on every seeding raft (labels/seeding.jsonl), as a farm or another renderer may have them.
    seeds_npz, growth_npz = Path(data) / "truth" / "seeds.npz", Path(data) / "truth" / "growth.npz"
    true_seed = true_plant = None
    if seeds_npz.exists():
        t_seeds = np.load(seeds_npz, allow_pickle=True)
        raft_of = {str(s): i for i, s in enumerate(t_seeds["seeding_raft"])}
        uv = np.stack([t_seeds["u"], t_seeds["v"]], 1)
        true_seed = [seed_map(uv[t_seeds["raft"] == raft_of[s]], rows, cols) for s in sids]
    else:
        # Every query's raft needs its seeds labelled; one without leaves that side unscored.
        labelled = {lab["raft"]: lab.get("seeds") or [] for lab in farm.seeding_labels()}
        if all(labelled[s] for s in sids):
            true_seed = [seed_map(np.array(labelled[s], np.float64)[:, 2:4], rows, cols) for s in sids]
    if growth_npz.exists():
        t_growth = np.load(growth_npz, allow_pickle=True)
        cover = t_growth["coverage"].astype(np.float64)[:, 0]  # [G x rows x cols x 5 x 5], first capture
        g_of = {str(g): i for i, g in enumerate(t_growth["grow_raft"])}
        true_plant = [cover[g_of[g]].transpose(0, 2, 1, 3).reshape(rows * SUB, cols * SUB) for g in gids]
    gi = {g: i for i, g in enumerate(gids)}
    q = np.array([i for i, s in enumerate(sids) if truth[s] in gi])
    t = np.array([gi[truth[sids[i]]] for i in q])
    res = {"data": str(data), "models": str(models), "queries": int(len(q)), "candidates": len(gids),
           "alignment": "labelled grid", "sigma_subpatches": SIGMA, "sigmas": {}}  # fmt: skip
    sides = {"detected seeds, detected plants": (seed_maps, plant_maps), "true seeds, detected plants":
             (true_seed, plant_maps), "detected seeds, true plants": (seed_maps, true_plant),
             "true seeds, true plants": (true_seed, true_plant),
             "detected seeds, soil-contrast plants": (seed_maps, contrast_maps),
             "true seeds, soil-contrast plants": (true_seed, contrast_maps)}  # fmt: skip
    for sigma in sorted({SIGMA, *sigmas}):
        out = res if sigma == SIGMA else res["sigmas"].setdefault(str(sigma), {})
        for name, (S, G) in sides.items():
            if S is None or G is None:  # no truth for that side on this farm
                out[name] = None
                continue
            d = distances([pattern(m, sigma) for m in S], [pattern(m, sigma) for m in G])
            r = _ranks(d, q, t)
            out[name] = {"top1": round(100 * float((r == 0).mean()), 1), "top5": round(100 * float((r < 5).mean()), 1)}
            if sigma == SIGMA:
                out[name]["margins"] = margins(d, q, t)
    res["seeds_per_raft"] = {"detected": round(float(np.mean([m.sum() for m in seed_maps])), 1),
                             "true": None if true_seed is None else
                             round(float(np.mean([m.sum() for m in true_seed])), 1)}  # fmt: skip
    return res
