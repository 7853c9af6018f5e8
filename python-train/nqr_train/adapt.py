"""`nqr-train adapt`: fit a model set to a new farm with a few labelled images and no
hand-matched pairs (docs/models.md, "Any farm").

1. Alignment: the box and vertex networks are fine-tuned from the base checkpoints on
   `labels` labelled images of the farm (half seeding, half bench), when there are any;
   the seed detector on the seeds of `seed_labels` of those seeding images (seed-plant
   matching's seeding side), when the base has one. A guard then aligns all the farm's
   images with the base and the fine-tuned networks, mixed, and keeps for each network
   the one that fits more rafts (no label read): a few labels can make a network worse.
2. Cutting: the Rust pipeline (`nqr-tools align`, the code the robots run) aligns every
   seeding image and each grower's first bench capture with the (adapted) networks, and
   every fitted raft is cut to a normalized raft image.
3. Matching, self-trained: the matching networks rank every grow raft for every seeding
   raft in the germination window (capture times from farm.json); pairs that are each
   other's best, one to one, with the largest margins become training pairs; the networks
   are fine-tuned on them, and again for `rounds` rounds, each taking a larger share. With
   `pairs_from = "seed-plant"` the first round's pairs come from seed-plant matching
   instead (the seed detector against soil contrast, which needs no matching network and
   carries over to new looks where a base's codes do not), and later rounds rank by the
   two distances together, each side weighted by how often it alone agrees with the pairs
   their equal sum would take (learned_weights, as a seeder matching by both learns them). No
   hand-matched pair and no truth file is read for this. With 0 rounds the base set's
   matching networks are kept and steps 2 and 3 are skipped (seed-plant matching needs
   no matching network).
4. Export: the adapted networks replace the base set's in a copy (`out`), whose manifest
   says what they were adapted on.

When the farm has truth (a simulated farm), the pseudo-pairs' precision per round is
reported beside them; it is never used to choose them.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import align, locations, train
from . import train_keypoints as tk
from . import train_matching as tm
from .dataset import DatasetError, Farm
from .farmrun import PROFILE, binary
from .models.keypoints import KeypointNet
from .models.matching import Side
from .rafts import CELL_PX, RaftSet

ALIGNMENT = ("box", "vertex_S", "vertex_G")


@dataclass
class AdaptConf:
    labels: int = 0  # labelled images for the alignment networks (half seeding, half bench)
    seed_labels: int = 0  # of the labelled seeding images, how many have their seeds labelled
    align_steps: int = 400
    align_lr: float = 1e-3
    rounds: int = 6  # pairs taken slowly, up to max_share (docs/models.md)
    match_steps: int = 500
    match_lr: float = 5e-4
    max_share: float = 0.8  # share of aligned seeding rafts taken as pairs in the last round
    germination_days: tuple[float, float] = (7.0, 14.0)  # the seeder's default window
    passes: int = 10
    pairs_from: str = "codes"  # who picks the first round's pairs: "codes" or "seed-plant"
    guard: bool = True  # keep a base alignment network where the fine-tuned one fits fewer rafts
    seed: int = 0


# ---- 1. alignment from a few labels ---------------------------------------------------------------------


def labelled_view(farm: Farm, n: int, seed: int, out: Path, seed_labels: int = 0) -> dict:
    """A farm directory at `out` holding `n` of `farm`'s labelled images (its images linked,
    no truth), the seeds kept on the first `seed_labels` seeding images only: what a farm
    that labelled n images, and the seeds of some, has. Returns the counts used."""
    rng = np.random.default_rng(seed)
    seeding, benches = farm.seeding_labels(missing_ok=True), farm.growing_labels(missing_ok=True)
    # Benches at their first capture first (a simulated farm labels every capture); a farm
    # that labelled later captures too has those count when the first are too few.
    growing = [lab for lab in benches if lab["capture"] == 0]
    later = [lab for lab in benches if lab["capture"] != 0]
    k_s = min(n // 2, len(seeding))
    k_g = min(n - k_s, len(growing) + len(later))
    pick_s = [seeding[i] for i in sorted(rng.choice(len(seeding), k_s, replace=False))]
    if k_g <= len(growing):
        pick_g = [growing[i] for i in sorted(rng.choice(len(growing), k_g, replace=False))]
    else:
        pick_g = growing + [later[i] for i in sorted(rng.choice(len(later), k_g - len(growing), replace=False))]
    pick_s = [lab if i < seed_labels else {**lab, "seeds": []} for i, lab in enumerate(pick_s)]  # [] = not labelled
    out.mkdir(parents=True, exist_ok=True)
    for name in ("farm.json", "cameras", "seeding", "growing"):
        if not (out / name).exists():
            os.symlink((farm.root / name).resolve(), out / name)
    (out / "labels").mkdir(exist_ok=True)
    for name, picked in (("seeding", pick_s), ("growing", pick_g)):
        (out / "labels" / f"{name}.jsonl").write_text("".join(json.dumps(x) + "\n" for x in picked))
    with_seeds = [lab for lab in pick_s if lab.get("seeds")]
    return {"seeding_images": k_s, "bench_images": k_g, "images": k_s + k_g,
            "seed_images": len(with_seeds), "seeds": sum(len(lab["seeds"]) for lab in with_seeds)}  # fmt: skip


def _tune_conf(base_conf: dict, conf: AdaptConf, batch: int) -> tk.KeypointTrainConf:
    """Fine-tuning settings: the adaptation's steps and rate, the base network's augmentation."""
    return train.train_conf({**base_conf, "steps": conf.align_steps, "batch": batch, "lr": conf.align_lr}, conf.seed)


def finetune_alignment(base: Path, view: Path, out: Path, conf: AdaptConf, progress: bool) -> dict:
    """Box and vertex checkpoints of `base`, fine-tuned on the labelled view, written to `out`."""
    report = {}
    for kind in ALIGNMENT:
        ck = torch.load(base / f"{kind}.pt", map_location="cpu", weights_only=False)
        c = ck["conf"]
        net = KeypointNet(tuple(c["widths"]), int(c["heatmaps"]), bool(c.get("density", False)))
        net.load_state_dict(ck["state"])
        if kind == "box":
            samples = tk.box_samples([view], int(c.get("box_scale", 4)), progress)
            n, flips = sum(len(v) for v in samples.values()), False
        else:
            geo = align.CropGeometry(int(c["rows"]), int(c["cols"]), int(c["crop_ppc"]))
            jitter = float(c.get("corner_jitter_px", 3.0))
            samples = tk.vertex_samples([view], kind[-1], geo, float(c["border"]), jitter, 4, conf.seed, progress)
            n, flips = len(samples), True
        if n == 0:
            shutil.copy(base / f"{kind}.pt", out / f"{kind}.pt")
            report[kind] = {"samples": 0, "fine_tuned": False}
            continue
        tconf = _tune_conf(c, conf, batch=8)
        net, seconds = tk.train_net(
            net, tk.drawer(samples, tconf.batch, tconf.sigma, flips), tconf, f"adapt {kind}", progress=progress
        )
        torch.save({**ck, "state": net.state_dict()}, out / f"{kind}.pt")
        report[kind] = {"samples": n, "fine_tuned": True, "train_seconds": round(seconds, 1)}
    return report


def finetune_seeds(base: Path, view: Path, out: Path, conf: AdaptConf, progress: bool) -> dict:
    """The base seed detector fine-tuned on the view's seeding images that have seeds labelled."""
    ck = torch.load(base / "seeds.pt", map_location="cpu", weights_only=False)
    c = ck["conf"]
    density = bool(c.get("density", False))
    net = KeypointNet(tuple(c["widths"]), int(c["heatmaps"]), density)
    net.load_state_dict(ck["state"])
    # A few rafts: many windows of each (a 12 x 8 raft at 64 px holds about 24 of 128 px).
    samples = tk.seed_samples([view], int(c.get("cell_px", 64)), int(c.get("window", 128)), 32, conf.seed_labels,
                              conf.seed, progress)  # fmt: skip
    if not samples:
        return {"samples": 0, "fine_tuned": False}
    tconf = _tune_conf(c, conf, batch=16)
    net, seconds = tk.train_net(
        net, tk.drawer(samples, tconf.batch, tconf.sigma, True, density), tconf, "adapt seeds", progress=progress
    )
    torch.save({**ck, "state": net.state_dict()}, out / "seeds.pt")
    return {"samples": len(samples), "fine_tuned": True, "train_seconds": round(seconds, 1)}


# Mixes of box, vertex_S and vertex_G sources that the guard aligns the farm with: with the
# box network's source fixed, the two vertex networks differ, so each side sees both of its own.
GUARD_MIXES = (("tuned",) * 3, ("base",) * 3, ("tuned", "base", "base"), ("base", "tuned", "tuned"))


def choose_alignment(fitted: dict[tuple[str, str, str], dict]) -> dict[str, str]:
    """Which of the base and fine-tuned ("base", "tuned") box and vertex networks to ship, from
    the rafts each mix of GUARD_MIXES fitted on the farm's own images, per side. The box network
    serves both sides: it is chosen on both sides' best counts together, then each vertex network
    on its own side's. Ties keep the fine-tuned network (it has seen the farm's labels)."""
    at = {"seeding": 1, "growing": 2}

    def count(box: str, side: str, vertex: str) -> int:
        mix = next(m for m in fitted if m[0] == box and m[at[side]] == vertex)
        return fitted[mix][side]

    order = ("tuned", "base")  # max() keeps the first of equals

    def best(box: str, side: str) -> str:
        return max(order, key=lambda v: count(box, side, v))

    box = max(order, key=lambda b: sum(count(b, s, best(b, s)) for s in at))
    return {"box": box, "vertex_S": best(box, "seeding"), "vertex_G": best(box, "growing")}


def _mixed_set(tuned: Path, base: Path, from_base: set[str], dest: Path) -> None:
    """A copy of model set `tuned` with the networks `from_base` (and their manifest entries) of `base`."""
    shutil.copytree(tuned, dest)
    manifest = json.loads((dest / "manifest.json").read_text())
    base_entries = {e["file"]: e for e in json.loads((base / "manifest.json").read_text())["models"]}
    for kind in from_base:
        shutil.copy(base / f"{kind}.onnx", dest / f"{kind}.onnx")
    files = {f"{k}.onnx" for k in from_base}
    manifest["models"] = [base_entries[e["file"]] if e["file"] in files else e for e in manifest["models"]]
    (dest / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")


def guard_alignment(farm: Farm, base_models: Path, ckpt: Path, tuned: tuple[str, ...]) -> dict:
    """Fine-tuning on a few labels can make a network worse on the rest of the farm. Align every
    image of the farm with each mix of base and fine-tuned networks (`tuned`: the checkpoints in
    `ckpt`) and keep, per network, the source that fits more rafts (choose_alignment). No label is
    read: a fitted raft is one the pipeline accepts."""
    from . import export

    with tempfile.TemporaryDirectory(prefix="nqr-guard-") as tmp:
        work = Path(tmp)
        (work / "ckpt").mkdir()
        for kind in tuned:
            os.symlink((ckpt / f"{kind}.pt").resolve(), work / "ckpt" / f"{kind}.pt")
        shutil.copytree(base_models, work / "tuned", ignore=shutil.ignore_patterns("checkpoints", "labelled-view"))
        export.export(work / "ckpt", work / "tuned", merge=True)
        fitted = {}
        for mix in GUARD_MIXES:
            from_base = {k for k, src in zip(ALIGNMENT, mix, strict=True) if src == "base" or k not in tuned}
            if from_base == set(ALIGNMENT):
                models = base_models
            else:
                models = work / "-".join(mix)
                _mixed_set(work / "tuned", base_models, from_base, models)
            fitted[mix] = fitted_counts(farm, pipeline_fits(farm, models))
    chosen = choose_alignment(fitted)
    return {"fitted": {"/".join(m): n for m, n in fitted.items()}, "chosen": chosen,
            "kept_base": [k for k in tuned if chosen[k] == "base"]}  # fmt: skip


# ---- 2. cutting with the robots' code ---------------------------------------------------------------------


@dataclass
class Cut:
    """A farm's rafts as the Rust pipeline found them, with capture times."""

    seeding: np.ndarray  # [S x H x W x 3] uint8
    seeding_images: list[str]
    seeding_time: np.ndarray  # [S] days
    growing: np.ndarray  # [G x H x W x 3] uint8, first capture
    growing_ids: list[str]  # "<image>#<k>": the k-th raft the pipeline found in that image
    growing_time: np.ndarray  # [G] days
    grower_of: np.ndarray  # [G]
    centres: list[np.ndarray]  # [G] raft centre in the raw image (truth mapping for the report)
    found: dict  # counts: images, rafts found and fitted per side
    seed_patterns: list | None = None  # [S] seed-plant patterns (seedplant.pattern), when asked for
    plant_patterns: list | None = None  # [G] soil-contrast cover patterns, when asked for
    seeding_farm: np.ndarray | None = None  # [S] which farm of a join (join_cuts); None: one farm
    growing_farm: np.ndarray | None = None  # [G]


def join_cuts(cuts: list[Cut]) -> Cut:
    """Several farms' cuts as one to self-train on: growers numbered apart, each raft's farm
    kept so that no seeding raft is paired with another farm's grow raft (their clocks overlap)."""
    if len(cuts) == 1:
        return cuts[0]
    growers = np.cumsum([0] + [int(c.grower_of.max()) + 1 for c in cuts[:-1]])
    patterns = all(c.seed_patterns is not None for c in cuts)
    found = {side: {k: sum(c.found[side][k] for c in cuts) for k in cuts[0].found[side]} for side in cuts[0].found}
    return Cut(
        np.concatenate([c.seeding for c in cuts]),
        [f"{f}:{i}" for f, c in enumerate(cuts) for i in c.seeding_images],
        np.concatenate([c.seeding_time for c in cuts]),
        np.concatenate([c.growing for c in cuts]),
        [f"{f}:{i}" for f, c in enumerate(cuts) for i in c.growing_ids],
        np.concatenate([c.growing_time for c in cuts]),
        np.concatenate([c.grower_of + n for c, n in zip(cuts, growers, strict=True)]),
        [x for c in cuts for x in c.centres],
        found,
        [x for c in cuts for x in c.seed_patterns] if patterns else None,
        [x for c in cuts for x in c.plant_patterns] if patterns else None,
        np.concatenate([np.full(len(c.seeding), f) for f, c in enumerate(cuts)]),
        np.concatenate([np.full(len(c.growing), f) for f, c in enumerate(cuts)]),
    )


def join_truths(cuts: list[Cut], truths: list[np.ndarray | None]) -> np.ndarray | None:
    """The farms' truths (truth_of) as one, grow indices offset as join_cuts lays them out."""
    if all(t is None for t in truths):
        return None
    out, offset = [], 0
    for c, t in zip(cuts, truths, strict=True):
        t = np.full(len(c.seeding), -1) if t is None else t
        out.append(np.where(t >= 0, t + offset, -1))
        offset += len(c.growing)
    return np.concatenate(out)


def _days(stamp: str) -> float:
    return dt.datetime.fromisoformat(stamp).timestamp() / 86400.0


def pipeline_fits(farm: Farm, models: Path) -> dict:
    """`nqr-tools align`'s rafts of every image of the farm: {image: [raft, ...]}."""
    exe = binary("nqr-tools", PROFILE)
    res = subprocess.run([str(exe), "align", "--data", str(farm.root), "--models", str(models)],
                         capture_output=True, text=True)  # fmt: skip
    if res.returncode != 0:
        raise DatasetError(f"{farm.root}: nqr-tools align failed: {res.stderr.strip()[-2000:]}")
    return json.loads(res.stdout)


def _fitted(raft: dict) -> bool:
    return not raft["reason"] and bool(raft["vertices"])  # reason: "" when accepted


def fitted_counts(farm: Farm, fits: dict) -> dict:
    """Rafts the pipeline fitted, per side: {"seeding": n, "growing": n}."""
    roles = {r["name"]: r["role"] for r in farm.meta["robots"]}
    robot = {c["image"]: c["robot"] for c in farm.meta["captures"]}
    n = {"seeding": 0, "growing": 0}
    for image, rafts in fits.items():
        n["seeding" if roles[robot[image]] == "seeder" else "growing"] += sum(map(_fitted, rafts))
    return n


def cut_farm(farm: Farm, models: Path, progress: bool, seed_plant: bool = False) -> Cut:
    """Every raft the Rust pipeline fits, cut at CELL_PX; with `seed_plant`, also each seeding
    raft's detected-seed pattern and each grow raft's soil-contrast pattern (seedplant.py, the
    seeder's and growers' rule), each cut at its own resolution."""
    fits = pipeline_fits(farm, models)
    roles = {r["name"]: r["role"] for r in farm.meta["robots"]}
    when = {c["image"]: (c["robot"], _days(c["time"])) for c in farm.meta["captures"]}
    lenses = align.lenses(farm)
    rows, cols = farm.rows, farm.cols
    if seed_plant:
        from . import seedplant
        from .evaluate import Models

        m = Models(models)
        detector, s_px = m.keypoint("seeds"), int(m.conf("seeds")["cell_px"])
    s_pat: list = []
    g_pat: list = []
    seeding, s_img, s_t, growing, g_ids, g_t, g_of, centres = [], [], [], [], [], [], [], []
    growers: dict[str, int] = {}
    found = {"seeding": {"images": 0, "found": 0, "fitted": 0}, "growing": {"images": 0, "found": 0, "fitted": 0}}
    for image, rafts in tqdm(fits.items(), desc="cut rafts", disable=not progress, mininterval=5):
        robot, t = when[image]
        side = "seeding" if roles[robot] == "seeder" else "growing"
        found[side]["images"] += 1
        found[side]["found"] += len(rafts)
        ok = [r for r in rafts if _fitted(r)]
        found[side]["fitted"] += len(ok)
        if not ok:
            continue
        img = farm.image(image)
        lens = lenses[robot]
        for k, r in enumerate(ok):
            v = np.array(r["vertices"], np.float64)
            H = align.raft_from_label_vertices(lens, v, rows, cols)
            raft = align.normalize(img, lens, H, rows, cols, CELL_PX)
            if seed_plant and side == "seeding":
                big = align.normalize(img, lens, H, rows, cols, s_px).astype(np.float32)
                s_pat.append(seedplant.pattern(seedplant.detected_seed_map(detector(big[None])[0], s_px, rows, cols)))
            elif seed_plant:
                r40 = align.normalize(img, lens, H, rows, cols, seedplant.CELL_PX)
                g_pat.append(seedplant.pattern(seedplant.contrast_shares(r40, rows, cols)))
            if side == "seeding":
                seeding.append(raft), s_img.append(image), s_t.append(t)
            else:
                growing.append(raft), g_ids.append(f"{image}#{k}"), g_t.append(t)
                g_of.append(growers.setdefault(robot, len(growers)))
                centres.append(np.array(r["corners"], np.float64).mean(0))
    if not seeding or not growing:
        raise DatasetError(
            f"{farm.root}: the pipeline fitted {len(seeding)} seeding and {len(growing)} grow rafts: nothing to "
            "self-train on (the alignment networks do not fit this farm; label some images: --labels)"
        )
    return Cut(np.stack(seeding), s_img, np.array(s_t), np.stack(growing), g_ids, np.array(g_t), np.array(g_of),
               centres, found, s_pat if seed_plant else None, g_pat if seed_plant else None)  # fmt: skip


def truth_of(farm: Farm, cut: Cut) -> np.ndarray | None:
    """For the report only: the true grow-raft index of each seeding raft (-1: none), when the
    farm has labels and truth; None otherwise."""
    try:
        corr = farm.correspondence()
        seed_raft = {lab["image"]: lab["raft"] for lab in farm.seeding_labels()}
        grow_labels = {lab["image"]: lab for lab in farm.growing_labels()}
    except DatasetError:
        return None
    truth = {p["seeding"]: f"{p['grower']}/{p['slot']}" for p in corr["pairs"]}
    slot_of = {}
    for i, (gid, c) in enumerate(zip(cut.growing_ids, cut.centres, strict=True)):
        lab = grow_labels.get(gid.rsplit("#", 1)[0])
        if lab is None:
            continue
        d = [np.linalg.norm(np.array(r["corners"]).mean(0) - c) for r in lab["rafts"]]
        if d and min(d) < 60:
            r = lab["rafts"][int(np.argmin(d))]
            slot_of[f"{lab['robot']}/{r['slot']}"] = i
    out = np.full(len(cut.seeding_images), -1)
    for s, image in enumerate(cut.seeding_images):
        g = truth.get(seed_raft.get(image, ""))
        out[s] = slot_of.get(g, -1) if g else -1
    return out


# ---- 3. self-training -------------------------------------------------------------------------------------


@torch.no_grad()
def distances(seed_side: Side, grow_side: Side, cut: Cut, rows: int, cols: int, passes: int):
    """Multi-pass 128-d distance [S x G] (the better of the seeding raft's two readings) and which reading."""
    dim = max(seed_side.conf["dims"])
    P = seed_side.conf["patches"]
    fs = tm.all_features(seed_side, cut.seeding, rows, cols)
    fs_t = tm.all_features(seed_side, np.ascontiguousarray(cut.seeding[:, ::-1, ::-1]), rows, cols)
    fg = tm.all_features(grow_side, cut.growing, rows, cols)
    acc = [0.0, 0.0]
    for c in range(passes):
        loc = torch.tensor(locations.pass_locations(c, rows * cols, P))
        eg = grow_side.embed(fg[:, loc], dim)
        for o, f in enumerate((fs, fs_t)):
            acc[o] = acc[o] + torch.cdist(seed_side.embed(f[:, loc], dim), eg)
    d = torch.stack(acc).numpy() / passes
    return d.min(0), d.argmin(0)


def select_pairs(d: np.ndarray, allowed: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual best pairs (seeding s, grow g) within `allowed`, the `share` of S with the largest
    margins (second-best distance minus best). Returns (s, g, margin)."""
    d = np.where(allowed, d, np.inf)
    S, G = d.shape
    if S == 0 or G == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    order = np.argsort(d, axis=1)
    best = order[:, 0]
    d1 = d[np.arange(S), best]
    d2 = d[np.arange(S), order[:, 1]] if G > 1 else np.full(S, np.inf)
    with np.errstate(invalid="ignore"):  # inf - inf: no candidate in the window
        margin = np.nan_to_num(np.minimum(d2 - d1, 10.0), nan=0.0)  # one candidate: confident, not infinitely
    mutual = np.argmin(d, axis=0)[best] == np.arange(S)
    ok = mutual & np.isfinite(d1)
    s = np.nonzero(ok)[0]
    s = s[np.argsort(-margin[s], kind="stable")][: int(np.ceil(share * S))]
    return s, best[s], margin[s]


def _standard(d: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """A distance matrix on a common scale: (d - median) / spread over its finite, allowed entries."""
    v = d[allowed & np.isfinite(d)]
    if v.size < 2:
        return d
    spread = float(np.median(np.abs(v - np.median(v)))) or float(v.std()) or 1.0
    return (d - float(np.median(v))) / spread


def fused(codes: np.ndarray, seed_plant: np.ndarray, allowed: np.ndarray,
          weights: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:  # fmt: skip
    """Codes and seed-plant distances together: the weighted sum of both on a common scale, the
    codes' alone where a raft has no seed-plant pattern (with equal weights, the rule of
    nqr_core::seedplant::fused, whose figure `nqr-tools eval` reports)."""
    c, sp = _standard(codes, allowed), _standard(seed_plant, allowed)
    return np.where(np.isfinite(sp), weights[0] * c + weights[1] * sp, weights[0] * c)


MIN_LEARNING_PAIRS = 20  # nqr_core::seedplant::MIN_LEARNING_PAIRS
MIN_VOTE = 0.1  # nqr_core::seedplant::MIN_VOTE


def agreement(d: np.ndarray, teacher: np.ndarray, allowed: np.ndarray, s: np.ndarray, g: np.ndarray) -> np.ndarray:
    """For pairs (s, g): whether the codes alone and the seeds alone rank g first among
    s's allowed grow rafts (a tie counts as first) [N x 2], the pairs without a seed-plant
    distance left out (nqr_core::seedplant::FusedRanking::agreement)."""
    dc, dt = np.where(allowed, d, np.inf), np.where(allowed, teacher, np.inf)
    keep = np.isfinite(dt[s, g])
    s, g = s[keep], g[keep]
    return np.stack([dc[s, g] <= dc[s].min(1), dt[s, g] <= dt[s].min(1)], 1)


def learned_weights(agree: np.ndarray) -> tuple[float, float]:
    """nqr_core::seedplant::Weights::learned: weights of codes and seeds from whether each
    alone agrees with the decided pairs [N x 2 bool], each side by the log-odds of its
    agreeing (one agreement and one disagreement added), at least MIN_VOTE, summing to 2;
    with fewer than MIN_LEARNING_PAIRS pairs the weights are equal."""
    n = len(agree)
    if n < MIN_LEARNING_PAIRS:
        return 1.0, 1.0
    a = (agree.sum(0) + 1.0) / (n + 2.0)
    c, s = (max(MIN_VOTE, float(np.log(x / (1 - x)))) for x in a)
    return 2 * c / (c + s), 2 * s / (c + s)


def allowed_pairs(cut: Cut, germination_days: tuple[float, float]) -> np.ndarray:
    """[S x G]: which grow rafts each seeding raft may have become, as the seeder allows
    them (first capture LO to HI days after the seeding), and only on its own farm."""
    lo, hi = germination_days
    age = cut.growing_time[None, :] - cut.seeding_time[:, None]
    allowed = (age >= lo) & (age <= hi)
    if cut.seeding_farm is not None:
        allowed &= cut.seeding_farm[:, None] == cut.growing_farm[None, :]
    return allowed


def self_train(base_matching: Path, cut: Cut, rows: int, cols: int, conf: AdaptConf, truth: np.ndarray | None,
               out: Path, progress: bool = True) -> dict:  # fmt: skip
    ck = torch.load(base_matching, map_location="cpu", weights_only=False)
    seed_side, grow_side = Side(ck["conf"]), Side(ck["conf"])
    seed_side.load_state_dict(ck["seed"]), grow_side.load_state_dict(ck["grow"])
    seed_side.eval(), grow_side.eval()
    allowed = allowed_pairs(cut, conf.germination_days)
    teacher = None
    if conf.pairs_from == "seed-plant":
        from . import seedplant

        # Seed-plant turns the grow raft's map, the codes the seeding raft: the same turn.
        teacher, turned = seedplant.readings(cut.seed_patterns, cut.plant_patterns)
    rounds = []
    for r in range(conf.rounds + 1):
        t0 = time.time()
        d, reading = distances(seed_side, grow_side, cut, rows, cols, conf.passes)
        row = {"round": r, **_score(d, allowed, truth)}
        pick = d
        share = conf.max_share * (r + 1) / conf.rounds
        if teacher is not None:
            both = fused(d, teacher, allowed)
            # Weights as a seeder learns them: from the pairs the equal sum would take.
            s0, g0, _ = select_pairs(both, allowed, min(share, conf.max_share))
            w = learned_weights(agreement(d, teacher, allowed, s0, g0))
            weighted = fused(d, teacher, allowed, w)
            pick = teacher if r == 0 else weighted
            reading = np.where(np.isfinite(teacher), turned, reading)
            row["seed_plant"] = _score(teacher, allowed, truth)
            row["fused"] = _score(both, allowed, truth)
            row["weights"] = [round(w[0], 3), round(w[1], 3)]
            row["weighted"] = _score(weighted, allowed, truth)
        if r == conf.rounds:  # the last ranking: how the adapted networks do
            rounds.append(row)
            break
        s, g, margin = select_pairs(pick, allowed, share)
        row.update(pairs=int(len(s)), share=round(share, 3), median_margin=round(float(np.median(margin)), 4)
                   if len(s) else None)  # fmt: skip
        if truth is not None and len(s):
            row["pair_precision"] = round(float(np.mean(truth[s] == g)), 4)
        rounds.append(row)
        print(f"adapt round {r}: {json.dumps(row)}", file=sys.stderr)
        if len(s) < 2:
            break
        turned_s = reading[s, g] == 1
        seeds = np.where(turned_s[:, None, None, None], cut.seeding[s, ::-1, ::-1], cut.seeding[s])
        rs = RaftSet(np.ascontiguousarray(seeds), [cut.seeding_images[i] for i in s], cut.growing[:, None],
                     cut.growing_ids, cut.grower_of, g, rows, cols)  # fmt: skip
        tconf = tm.TrainConf(steps=conf.match_steps, batch=min(32, len(s)), lr=conf.match_lr, seed=conf.seed + r)
        seed_side, grow_side, _ = tm.train(rs, tconf, init=(seed_side, grow_side), progress=progress)
        row["seconds"] = round(time.time() - t0, 1)
    torch.save({"seed": seed_side.state_dict(), "grow": grow_side.state_dict(), "conf": seed_side.conf},
               out / "matching.pt")  # fmt: skip
    return {"rounds": rounds}


def _score(d: np.ndarray, allowed: np.ndarray, truth: np.ndarray | None) -> dict:
    """Top-1 of the current ranking over the seeding rafts with a known, aligned match (report only)."""
    if truth is None:
        return {}
    q = np.nonzero(truth >= 0)[0]
    if len(q) == 0:
        return {"top1": None, "top1_in_window": None, "queries": 0}
    dw = np.where(allowed, d, np.inf)
    return {
        "queries": int(len(q)),
        "top1": round(100 * float(np.mean(d[q].argmin(1) == truth[q])), 1),
        "top1_in_window": round(100 * float(np.mean(dw[q].argmin(1) == truth[q])), 1),
    }


# ---- 4. the command ---------------------------------------------------------------------------------------


def main(data: Path, base: Path, models: Path, out: Path, conf: AdaptConf, progress: bool = True,
         unlabelled: tuple[Path, ...] = ()) -> dict:  # fmt: skip
    """`unlabelled`: more farms, or earlier batches of the same farm, whose rafts join the
    matching's self-training (no label of theirs is read; the alignment is fitted on `data`)."""
    t0 = time.time()
    farm = Farm.open(data)
    more = [Farm.open(p) for p in unlabelled]
    for f in more:
        if (f.rows, f.cols) != (farm.rows, farm.cols):
            raise DatasetError(f"{f.root}: a {f.rows} x {f.cols} grid, not {data}'s {farm.rows} x {farm.cols}")
    have = len(farm.seeding_labels(missing_ok=True)) + len(farm.growing_labels(missing_ok=True))
    if conf.labels > 0 and have == 0:
        raise DatasetError(f"--labels {conf.labels}: {data} has no labelled images (labels/*.jsonl); label some "
                           f"with `nqr-train label --data {data}`, or adapt with --labels 0")  # fmt: skip
    needed = (ALIGNMENT if conf.labels > 0 else ()) + (("seeds",) if conf.seed_labels > 0 else ())
    for kind in needed + (("matching",) if conf.rounds > 0 else ()):
        if not (base / f"{kind}.pt").exists():
            raise DatasetError(f"{base}: no {kind}.pt (the base checkpoints of `nqr-train train`)")
    if conf.seed_labels > conf.labels // 2:
        raise DatasetError(f"--seed-labels {conf.seed_labels}: more than the {conf.labels // 2} labelled seeding "
                           "images (half of --labels)")  # fmt: skip
    if not (models / "manifest.json").exists():
        raise DatasetError(f"{models / 'manifest.json'}: file not found (the base model set)")
    if conf.pairs_from not in ("codes", "seed-plant"):
        raise DatasetError(f"pairs from {conf.pairs_from!r}: not codes or seed-plant")
    if conf.rounds > 0 and conf.pairs_from == "seed-plant" and not (models / "seeds.onnx").exists():
        raise DatasetError(f"{models}: no seeds.onnx, which pairs from seed-plant matching need")
    from . import export

    ckpt = out / "checkpoints"
    ckpt.mkdir(parents=True, exist_ok=True)
    if out.resolve() != models.resolve():
        for p in models.iterdir():  # the base set, then the adapted networks over it
            if p.is_file():
                shutil.copy(p, out / p.name)
        if (models / "testvectors").is_dir():
            shutil.copytree(models / "testvectors", out / "testvectors", dirs_exist_ok=True)
    report: dict = {"data": str(data), "unlabelled": [str(p) for p in unlabelled], "base": str(base),
                    "base_models": str(models), "conf": conf.__dict__}  # fmt: skip
    if conf.labels > 0:
        view = out / "labelled-view"
        report["labels"] = labelled_view(farm, conf.labels, conf.seed, view, conf.seed_labels)
        if report["labels"]["images"] < conf.labels:
            got = report["labels"]
            print(f"nqr-train adapt: --labels {conf.labels}, but {data} has {got['seeding_images']} seeding and "
                  f"{got['bench_images']} bench images to give: adapting on those", file=sys.stderr)  # fmt: skip
        report["alignment"] = finetune_alignment(base, view, ckpt, conf, progress)
        tuned = tuple(k for k in ALIGNMENT if report["alignment"][k]["fine_tuned"])
        if tuned and conf.guard:
            report["alignment_guard"] = guard_alignment(farm, models, ckpt, tuned)
            tuned = tuple(k for k in tuned if k not in report["alignment_guard"]["kept_base"])
        for kind in set(ALIGNMENT) - set(tuned):  # the base set's network stays
            (ckpt / f"{kind}.pt").unlink(missing_ok=True)
        if conf.seed_labels > 0:
            report["alignment"]["seeds"] = finetune_seeds(base, view, ckpt, conf, progress)
            tuned += ("seeds",) if report["alignment"]["seeds"]["fine_tuned"] else ()
        if tuned:
            export.export(ckpt, out, provenance=_provenance(data, report, tuned), merge=True)
        for kind in tuned:  # exported; the matching export below must not repeat them
            (ckpt / f"{kind}.pt").unlink(missing_ok=True)
    else:
        report["labels"] = {"seeding_images": 0, "bench_images": 0, "images": 0, "seed_images": 0, "seeds": 0}
    if conf.rounds == 0:  # the base set's matching networks stay
        report["cut"], report["matching"] = None, None
        report["seconds"] = round(time.time() - t0, 1)
        (out / "adapt.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
        return report
    farms = [farm, *more]
    cuts = [cut_farm(f, out, progress, seed_plant=conf.pairs_from == "seed-plant") for f in farms]
    cut = join_cuts(cuts)
    report["cut"] = cut.found
    if more:
        report["cut_per_farm"] = {str(f.root): c.found for f, c in zip(farms, cuts, strict=True)}
    truth = join_truths(cuts, [truth_of(f, c) for f, c in zip(farms, cuts, strict=True)])
    report["matching"] = self_train(base / "matching.pt", cut, farm.rows, farm.cols, conf, truth, ckpt, progress)
    export.export(ckpt, out, provenance=_provenance(data, report, ("matching",)), merge=True)
    report["seconds"] = round(time.time() - t0, 1)
    (out / "adapt.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    return report


def _provenance(data: Path, report: dict, what: tuple[str, ...]) -> dict:
    lab = report["labels"]
    # The unlabelled farms are self-trained on; the alignment and seed networks never see them.
    unlabelled = report["unlabelled"] if "matching" in what else []
    return {"adapted": {"networks": list(what), "on": str(data), "unlabelled": unlabelled,
                        "labelled_images": lab["images"],
                        "seed_labelled_images": lab["seed_images"], "hand_matched_pairs": 0,
                        "base": report["base"]}}  # fmt: skip
