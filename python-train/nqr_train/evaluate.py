"""`nqr-train eval`: the paper's tables, measured with the exported models on farms they never saw.

Everything a robot runs goes through ONNX Runtime from `--models` (the files the
Rust side loads), so these are the deployed models' figures. For each farm:

- **Alignment** (paper §IV-B): each labelled raft is paired with the detection whose
  corners lie closest. Box: corner error in raw pixels, and detection accuracy
  (all four corners within `BOX_TOL` cells). Vertices: share of labelled grid
  vertices within `VERTEX_TOL` cells of the Vertex NN's own peaks ("raw") and of the
  fitted grid ("fitted"); missed or rejected rafts count as all vertices missed.
- **Table II** on rafts aligned by the networks (`nn`) and by the labelled grid
  (`gt`): 1-vs-1, 1-vs-many top-1/3/5 single pass and over 10 passes, the mean
  percentile of the true match, for the exported F = 16 / 128 heads and for the
  ablation heads (other P and F) when `--ablation` is given. A seeding raft is compared
  in both orientations (as it lies and turned 180°) and the smaller distance kept; the
  grower sends its raft's codes as it lies.
- **Table IV**: the transmission policy of eq. 15 over 20 passes (10 at F = 16,
  then 10 at F = 128), stopping a query once the running-average distance of its
  second-best candidate exceeds the best by alpha.

A query whose seeding raft was not aligned, or whose true grow raft was not, is a
miss (ranked beyond every candidate). Several farms (the 10-grower split) are scored
each on its own and pooled. A figure over an empty set (no queries, no rafts, fewer
than two candidates for 1-vs-1) is None (JSON null, "n/a" in the tables), never 0 or
100; `misfits` names the farms whose rafts the networks mostly failed to align.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

from . import align, locations
from .dataset import DatasetError, Farm
from .figures import mean, pct
from .seeds import counted_seed_points, seed_points

BOX_TOL = 0.25  # cells: a raft is detected when each corner lies this close
VERTEX_TOL = 0.1  # cells: a vertex is found when it lies this close
SEED_TOL = 0.05  # cells: a seed is found when a detection lies this close (3.2 px at 64 px per cell)
PASSES = 10
POLICY_DIMS = [16] * 10 + [128] * 10
# The paper's alphas (2, 1, 0.5) are in its own distance units; ours are distances of unit vectors.
# ALPHA_SCALE maps the paper's alpha = 2 to our triplet margin (0.3).
ALPHA_SCALE = 0.15
PAPER_ALPHAS = [float("inf"), 2.0, 1.0, 0.5, float("-inf")]
CONTENTION = [0.3, 0.15]  # Table IV's extra rows: paper alpha = 2, passes asked only of candidates this close
# Least share of a side's labelled rafts whose grid the networks fit and accept before the figures
# mean anything. Must equal MIN_ALIGNED_SHARE in crates/nqr-core/src/health.rs (the Rust twin).
MIN_ALIGNED = 0.8


class Models:
    """The exported ONNX models of a `models/` directory, checked against manifest.json."""

    def __init__(self, root: Path, threads: int = 2):
        self.root = Path(root)
        path = self.root / "manifest.json"
        if not path.exists():
            raise DatasetError(f"{path}: file not found (export models with `nqr-train export`)")
        try:
            self.manifest = json.loads(path.read_text())
            self.entries = {e["file"]: e for e in self.manifest["models"]}
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise DatasetError(f"{path}: not a model manifest ({e})") from None
        self.opts = ort.SessionOptions()
        self.opts.intra_op_num_threads = threads
        self._sessions: dict[str, ort.InferenceSession] = {}

    def verified(self, file: str) -> Path:
        """A file of the set, checked against its sha256 in manifest.json."""
        if file not in self.entries:
            raise DatasetError(f"{self.root / 'manifest.json'}: no model {file}")
        if Path(file).is_absolute() or ".." in Path(file).parts:
            raise DatasetError(f"{self.root / 'manifest.json'}: model file {file!r} lies outside the set")
        p = self.root / file
        if not p.is_file():
            raise DatasetError(f"{p}: file not found (listed in manifest.json)")
        if hashlib.sha256(p.read_bytes()).hexdigest() != self.entries[file]["sha256"]:
            raise DatasetError(f"{p}: sha256 differs from manifest.json (a stale or damaged model)")
        return p

    def session(self, file: str) -> ort.InferenceSession:
        if file not in self._sessions:
            p = self.verified(file)
            self._sessions[file] = ort.InferenceSession(str(p), self.opts, providers=["CPUExecutionProvider"])
        return self._sessions[file]

    def keypoint(self, kind: str):
        s = self.session(f"{kind}.onnx")
        return lambda x: s.run(["heatmaps"], {"image": np.ascontiguousarray(x, np.float32)})[0]

    def counter(self):
        """The seed counter (crops [N x 24 x 24 x 5] -> count logits), or None when the models have none."""
        if "seed_count.onnx" not in self.entries:
            return None
        s = self.session("seed_count.onnx")
        return lambda x: s.run(["counts"], {"crops": np.ascontiguousarray(x, np.float32)})[0]

    def conf(self, kind: str) -> dict:
        return self.entries[f"{kind}.onnx"]

    def features(self, side: str, rafts: np.ndarray, chunk: int = 8) -> np.ndarray:
        s = self.session(f"matching_{side}_patches.onnx")
        return np.concatenate(
            [
                s.run(["features"], {"raft": rafts[i : i + chunk].astype(np.float32)})[0]
                for i in range(0, len(rafts), chunk)
            ]
        )

    def embedder(self, side: str, dim: int):
        s = self.session(f"matching_{side}_ens{dim}.onnx")
        return lambda f: s.run(["embedding"], {"features": np.ascontiguousarray(f, np.float32)})[0]

    def check_serves(self, farm: Farm) -> None:
        """Refuse a farm whose raft grid is not the one these models were trained for."""
        e = self.entries.get("matching_S_patches.onnx", {})
        served = (e.get("grid_rows"), e.get("grid_cols"))
        if served != (farm.rows, farm.cols):
            raise DatasetError(
                f"{self.root / 'manifest.json'}: these models serve {served[0]} x {served[1]} rafts, not "
                f"{farm.root}'s {farm.rows} x {farm.cols}: train or adapt a model set for this grid"
            )

    @property
    def patches(self) -> int:
        return int(self.entries["matching_S_ens16.onnx"]["patches"])


# ---- alignment ------------------------------------------------------------------------------------------


@dataclass
class Aligned:
    """One farm's rafts as the networks aligned them, paired with the labels."""

    seeding: dict[str, np.ndarray | None] = field(default_factory=dict)  # raft id -> normalized raft
    growing: dict[str, np.ndarray | None] = field(default_factory=dict)  # "G042/3" -> normalized raft (capture 0)
    extra: list[np.ndarray] = field(default_factory=list)  # detections that match no labelled raft
    box: list[dict] = field(default_factory=list)  # per labelled raft: kind, corner errors, tol
    vertices: list[dict] = field(default_factory=list)  # per labelled raft: kind, raw / fitted hits
    rejected: dict[str, int] = field(default_factory=dict)  # reason -> count
    seconds: float = 0.0


def _cell_px(vertices: np.ndarray, rows: int, cols: int) -> float:
    v = np.asarray(vertices).reshape(rows + 1, cols + 1, 2)
    return float(np.linalg.norm(np.diff(v, axis=1), axis=2).mean())


def _score_vertices(fit: align.RaftFit | None, label_vertices: np.ndarray, rows: int, cols: int, tol: float):
    n = len(label_vertices)
    if fit is None or not fit.ok:
        return {"raw": 0, "fitted": 0, "total": n, "error_px": None}
    direct = np.linalg.norm(fit.vertices - label_vertices, axis=1)
    turned = np.linalg.norm(fit.vertices[::-1] - label_vertices, axis=1)
    flip = turned.mean() < direct.mean()
    err = turned if flip else direct
    raw = 0
    for k, lv in enumerate(label_vertices):
        kk = n - 1 - k if flip else k
        key = (kk % (cols + 1), kk // (cols + 1))
        p = fit.peaks.get(key) if fit.peaks else None
        raw += int(p is not None and np.linalg.norm(p - lv) <= tol)
    return {"raw": raw, "fitted": int((err <= tol).sum()), "total": n, "error_px": float(err.mean())}


def align_farm(farm: Farm, models: Models, conf: align.AlignConf, border: float, progress: bool = True) -> Aligned:
    rows, cols = farm.rows, farm.cols
    box = models.keypoint("box")
    geo = {s: align.CropGeometry(rows, cols, int(models.conf(f"vertex_{s}")["crop_ppc"])) for s in "SG"}
    vnet = {s: models.keypoint(f"vertex_{s}") for s in "SG"}
    lenses = align.lenses(farm)
    res = Aligned()
    t0 = time.time()
    items = [("S", lab, [lab]) for lab in farm.seeding_labels()]
    items += [("G", lab, lab["rafts"]) for lab in farm.growing_labels() if lab["capture"] == 0]
    for side, lab, rafts in tqdm(items, desc=f"align {farm.root.name}", disable=not progress, mininterval=5):
        img = farm.image(lab["image"])
        lens = lenses[lab["robot"]]
        fits = align.align_image(img, lens, box, vnet[side], geo[side], border, conf, 1 if side == "S" else 10)
        used = set()
        for r in rafts:
            # Pair by centre: a raft whose box had a corner guessed is still that raft.
            lc = align.image_order(np.array(r["corners"]))
            cell = _cell_px(r["vertices"], rows, cols)
            best, err, gap = None, None, 3.0 * cell
            for n, f in enumerate(fits):
                d = np.linalg.norm(f.corners.mean(0) - lc.mean(0))
                if n not in used and d < gap:
                    best, gap = n, d
                    err = np.linalg.norm(align.image_order(f.corners) - lc, axis=1)
            res.box.append({
                "side": side, "corner_px": None if err is None else err.tolist(), "detected": best is not None,
                "corners_within_tol": err is not None and bool((err <= BOX_TOL * cell).all()),
            })  # fmt: skip
            fit = fits[best] if best is not None else None
            if best is not None:
                used.add(best)
            lv = np.array(r["vertices"], np.float64)
            res.vertices.append({"side": side, **_score_vertices(fit, lv, rows, cols, VERTEX_TOL * cell)})
            if fit is not None and not fit.ok:
                why = re.sub(r"\d+(\.\d+)?", "N", fit.reason)
                res.rejected[why] = res.rejected.get(why, 0) + 1
            norm = align.normalize(img, lens, fit.H, rows, cols, 32) if fit is not None and fit.ok else None
            if side == "S":
                res.seeding[lab["raft"]] = norm
            else:
                res.growing[f"{lab['robot']}/{r['slot']}"] = norm
        if side == "G":
            for n, f in enumerate(fits):
                if n not in used and f.ok:
                    res.extra.append(align.normalize(img, lens, f.H, rows, cols, 32))
    res.seconds = time.time() - t0
    return res


def alignment_summary(aligned: list[Aligned]) -> dict:
    box = [b for a in aligned for b in a.box]
    corner = np.array([c for b in box if b["corner_px"] is not None and b["detected"] for c in b["corner_px"]])
    out = {
        "box": {
            "rafts": len(box),
            "detection_accuracy": pct(sum(b["detected"] for b in box), len(box)),
            "corner_accuracy": pct(sum(b["corners_within_tol"] for b in box), len(box)),
            "corner_rmse_px": round(float(np.sqrt(np.mean(corner**2))), 2) if len(corner) else None,
            "corner_mean_px": mean(corner, 2),
            "tolerance_cells": BOX_TOL,
        },
        "false_positive_rafts": sum(len(a.extra) for a in aligned),
        "rejected": {k: sum(a.rejected.get(k, 0) for a in aligned) for k in {k for a in aligned for k in a.rejected}},
    }
    for side, name in (("S", "seeding_vertices"), ("G", "growing_vertices")):
        v = [x for a in aligned for x in a.vertices if x["side"] == side]
        total = sum(x["total"] for x in v)
        errs = [x["error_px"] for x in v if x["error_px"] is not None]
        out[name] = {
            "rafts": len(v),
            "raw_accuracy": pct(sum(x["raw"] for x in v), total),
            "fitted_accuracy": pct(sum(x["fitted"] for x in v), total),
            "fitted_mean_error_px": mean(errs, 2),
            "tolerance_cells": VERTEX_TOL,
        }
    counts = [aligned_counts(a) for a in aligned]
    for side in ("seeding", "growing"):
        n, k = sum(c[side]["rafts"] for c in counts), sum(c[side]["aligned"] for c in counts)
        out[side] = {"rafts": n, "aligned": k, "aligned_share": None if n == 0 else round(k / n, 4)}
    return out


def aligned_counts(a: Aligned) -> dict:
    """Per side: labelled rafts, those whose grid was fitted and accepted, and their share (None over none)."""
    out = {}
    for side, rafts in (("seeding", a.seeding), ("growing", a.growing)):
        n, k = len(rafts), sum(r is not None for r in rafts.values())
        out[side] = {"rafts": n, "aligned": k, "aligned_share": None if n == 0 else round(k / n, 4)}
    return out


def misfits(res: dict, min_aligned: float = MIN_ALIGNED) -> list[str]:
    """One line per farm and side whose networks' alignment leaves the figures meaningless: no
    labelled rafts, or fewer than `min_aligned` of them aligned. Empty when the models fit, when
    `min_aligned` is 0 (the check is off) or when nothing was aligned by the networks (gt only)."""
    out = []
    for f in res.get("alignment", {}).get("farms", []) if min_aligned > 0 else []:
        for side in ("seeding", "growing"):
            n, k = f[side]["rafts"], f[side]["aligned"]
            if n == 0:
                out.append(f"farm {f['data']}: no labelled {side} rafts (labels/{side}.jsonl): nothing to measure")
            elif k / n < min_aligned:
                out.append(
                    f"farm {f['data']}: only {k} of {n} {side} rafts aligned ({100 * k / n:.1f}%, minimum "
                    f"{100 * min_aligned:g}%): the models do not fit this farm's images; "
                    'see docs/models.md, "When the models do not fit a farm"'
                )
    return out


# ---- matching -------------------------------------------------------------------------------------------


@dataclass
class Problem:
    """One farm's matching problem: normalized rafts (None = not aligned) and the truth."""

    queries: list[np.ndarray | None]
    candidates: list[np.ndarray | None]
    match: np.ndarray  # [S] candidate index of each query's true match


def problem_from(farm: Farm, aligned: Aligned | None) -> Problem:
    """Queries: seeding rafts with a true match. Candidates: every labelled grow raft (+ false detections)."""
    from . import rafts

    corr = farm.correspondence()
    truth = {p["seeding"]: f"{p['grower']}/{p['slot']}" for p in corr["pairs"]}
    if aligned is None:  # ground-truth grid
        rs = rafts.load(farm.root, captures=1, progress=False)
        grow = dict(zip(rs.growing_ids, rs.growing[:, 0], strict=True))
        seed = dict(zip(rs.seeding_ids, rs.seeding, strict=True))
        extra: list = []
    else:
        grow, seed, extra = aligned.growing, aligned.seeding, aligned.extra
    ids = sorted(grow)
    index = {g: i for i, g in enumerate(ids)}
    q = [s for s in sorted(seed) if s in truth and truth[s] in index]
    match = np.array([index[truth[s]] for s in q], int)  # int even when empty: it indexes
    return Problem([seed[s] for s in q], [grow[g] for g in ids] + list(extra), match)


def _features(models: Models, side: str, rafts: list[np.ndarray | None], turned: bool = False) -> np.ndarray:
    """Patch features [N x cells x D]; NaN for rafts that were not aligned."""
    ok = [r for r in rafts if r is not None]
    shape = (len(rafts), 96, 64)
    if ok:
        batch = np.stack([r[::-1, ::-1] if turned else r for r in ok])
        f = models.features(side, batch)
        shape = (len(rafts),) + f.shape[1:]
    out = np.full(shape, np.nan, np.float32)
    if ok:
        out[[i for i, r in enumerate(rafts) if r is not None]] = f
    return out


@dataclass
class Features:
    """Patch features; the seeding raft in both readings (the grower sends only its raft as it lies)."""

    seed: np.ndarray
    seed_turned: np.ndarray
    grow: np.ndarray
    match: np.ndarray
    rows: int
    cols: int


def features_for(models: Models, p: Problem, rows: int, cols: int) -> Features:
    return Features(
        _features(models, "S", p.queries), _features(models, "S", p.queries, turned=True),
        _features(models, "G", p.candidates), p.match, rows, cols,
    )  # fmt: skip


def _embed(fn, feats: np.ndarray) -> np.ndarray:
    out = np.full((len(feats),) + fn(np.zeros((1,) + feats.shape[1:], np.float32)).shape[1:], np.nan, np.float32)
    ok = ~np.isnan(feats).any(axis=(1, 2))
    if ok.any():
        out[ok] = fn(feats[ok])
    return out


def pass_distances(f: Features, embed_s, embed_g, patches: int, c: int) -> np.ndarray:
    """Distances of one pass [2 x S x G] (seeding raft as aligned / turned); inf where not aligned."""
    loc = locations.pass_locations(c, f.rows * f.cols, patches)
    eg = _embed(embed_g, f.grow[:, loc])
    d = []
    for s in (f.seed, f.seed_turned):
        es = _embed(embed_s, s[:, loc])
        dd = np.sqrt(np.maximum(((es[:, None] - eg[None]) ** 2).sum(-1), 0))
        d.append(np.where(np.isnan(dd), np.inf, dd))
    return np.stack(d)


def ranks(d: np.ndarray, match: np.ndarray) -> np.ndarray:
    """Rank of the true match (0 = best) per query [S] from distances [S x G]; ties count against it.

    A miss is inf, beyond every candidate, so that no top-k counts it: a query whose true match
    has no distance (either raft not aligned), or that has no candidates at all. Ranked last
    among the candidates instead, it was a hit whenever there were k or fewer of them.
    """
    if d.shape[1] == 0:
        return np.full(len(match), np.inf)
    true = d[np.arange(len(match)), np.asarray(match, int)]
    r = ((d <= true[:, None]).sum(1) - 1).astype(float)
    return np.where(np.isfinite(true), r, np.inf)


def retrieval(f: Features, embed_s, embed_g, patches: int, passes: int = PASSES) -> dict:
    acc = None
    for c in range(passes):
        d = pass_distances(f, embed_s, embed_g, patches, c)
        acc = d if acc is None else acc + d
        if c == 0:
            single = ranks(d.min(0), f.match)
    return {"single": single, "multi": ranks((acc / passes).min(0), f.match), "candidates": f.grow.shape[0]}


def pool(parts: list[dict]) -> dict:
    """Pooled figures over farms' ranks: top-k, 1-vs-1, mean percentile; None over no queries.

    1-vs-1 and the percentile compare the true match with the wrong candidates, so they pool
    only the queries of farms with two candidates or more (None when no farm has them). A farm
    with no queries adds nothing.
    """
    single = np.concatenate([p["single"] for p in parts])
    multi = np.concatenate([p["multi"] for p in parts])
    wrong = np.concatenate([np.full(len(p["single"]), p["candidates"] - 1) for p in parts])
    some = wrong > 0
    n = wrong[some]
    out = {"queries": int(len(single)), "candidates": [int(p["candidates"]) for p in parts]}
    out["one_vs_one"] = mean(1 - np.minimum(single[some], n) / n, 1, 100)
    for name, r in (("single", single), ("multi", multi)):
        out[name] = {f"top{k}": pct(np.sum(r < k), len(r)) for k in (1, 3, 5)}
    out["mean_percentile"] = mean(np.minimum(multi[some], n) / n, 2, 100)
    return out


def replay_policy(per_pass: list[np.ndarray], alpha: float, contention: float | None,
                  dims: list[int] = POLICY_DIMS) -> dict:  # fmt: skip
    """The transmission policy of `nqr_core::policy` replayed per query over recorded distances.

    per_pass: one [2 x S x G] array per pass (seeding raft as aligned / turned), inf where no
    answer came (a raft that was not aligned); dims: the floats of each pass's codes.
    Returns `passes` [S] asked, `floats` [S] code floats sent (summed over candidates),
    `distance` [S x G] running distances when the query stopped (inf: never answered) and
    `asked` [passes x S x G] who each pass was asked of.

    Kept step for step with the Rust state machine, which is what robots run: a non-finite
    answer is no answer (`on_codes`); only candidates that answered some pass are ranked and
    asked again; a query nobody answered stops (no match); sums are f64, running means,
    margins and thresholds f32, so both sides make the same decisions on the same inputs.
    """
    S, G = per_pass[0].shape[1:]
    a32 = np.float32(alpha)
    c32 = None if contention is None else np.float32(contention)
    acc = np.zeros((2, S, G))
    count = np.zeros((S, G))
    asked = np.ones((S, G), bool)
    done = np.full(S, G == 0)  # no candidates: nothing to ask (`QueryPolicy::start`)
    used = np.zeros(S, int)
    floats = np.zeros(S)
    final = np.full((S, G), np.inf, np.float32)
    log = []
    for d, dim in zip(per_pass, dims, strict=True):
        live = ~done
        ask = asked & live[:, None]
        got = ask & np.isfinite(d).all(0)
        acc += np.where(got[None], d, 0.0)
        count += got
        with np.errstate(invalid="ignore", divide="ignore"):
            means = (acc / np.maximum(count, 1)).astype(np.float32).min(0)
        avg = np.where(count > 0, means, np.float32(np.inf))
        used[live] += 1
        floats[live] += dim * ask[live].sum(1)
        final[live] = avg[live]
        log.append(ask)
        srt = np.sort(avg, axis=1)
        with np.errstate(invalid="ignore"):  # inf - inf: nobody answered, which stops the query anyway
            delta = srt[:, 1] - srt[:, 0] if G > 1 else np.full(S, np.inf, np.float32)
        done |= live & ((delta >= a32) | (count.sum(1) == 0))
        asked = count > 0
        if c32 is not None:
            asked &= avg <= srt[:, :1] + c32
    asked_log = np.array(log, bool).reshape(len(log), S, G)
    return {"passes": used, "floats": floats, "distance": final, "asked": asked_log}


def policy(f: Features, models: Models, settings: list[tuple[float, float | None]]) -> list[dict]:
    """Simulate the transmission policy per query for each (alpha, contention) setting
    (`replay_policy`): a pass is asked of every candidate (contention None, the paper) or
    only of those whose running distance is within `contention` of the best.

    A farm with no candidates counts one pass per query here, none in the Rust eval; it
    sends nothing either way.
    """
    P = models.patches
    embeds = {d: (models.embedder("S", d), models.embedder("G", d)) for d in set(POLICY_DIMS)}
    per_pass = [pass_distances(f, *embeds[dim], P, c) for c, dim in enumerate(POLICY_DIMS)]
    S, G = per_pass[0].shape[1:]
    out = []
    for alpha, contention in settings:
        r = replay_policy(per_pass, alpha, contention)
        if G == 0:
            r["passes"] = np.ones(S, int)  # Table IV's convention (Rust: none asked)
        per_raft = r["floats"] / G if G else np.full(S, np.nan)  # NaN: no candidates, nothing per grow raft
        out.append({"alpha": alpha, "contention": contention, "passes": r["passes"], "floats": per_raft,
                    "rank": ranks(r["distance"], f.match)})  # fmt: skip
    return out


def pool_policy(parts: list[list[dict]]) -> list[dict]:
    rows = []
    for i, first in enumerate(parts[0]):
        ps = np.concatenate([p[i]["passes"] for p in parts])
        fl = np.concatenate([p[i]["floats"] for p in parts])
        fl = fl[~np.isnan(fl)]  # queries of farms with no candidates send nothing per candidate
        rk = np.concatenate([p[i]["rank"] for p in parts])
        rows.append({
            "alpha": first["alpha"], "contention": first["contention"],
            "mean_packets": mean(ps, 2), "mean_dims": mean(fl, 1), "bytes_float32": mean(fl, 1, 4),
            "top1": pct(np.sum(rk < 1), len(rk)), "top3": pct(np.sum(rk < 3), len(rk)),
        })  # fmt: skip
    return rows


# ---- seeds ----------------------------------------------------------------------------------------------


def seeding_rafts(farm: Farm, px: int, limit: int | None = None):
    """(label, raft) of the farm's first `limit` seeding images, each raft normalized
    through its labelled grid at `px` pixels per cell."""
    lenses = align.lenses(farm)
    for lab in farm.seeding_labels()[:limit]:
        lens = lenses[lab["robot"]]
        H = align.raft_from_label_vertices(lens, np.array(lab["vertices"]), farm.rows, farm.cols)
        yield lab, align.normalize(farm.image(lab["image"]), lens, H, farm.rows, farm.cols, px)


def true_seeds(label: dict, px: int) -> np.ndarray:
    """A seeding label's seeds [N x 2] (x, y) in the pixels of a raft normalized at `px` per cell."""
    return np.array([s[2:] for s in label["seeds"]], np.float64).reshape(-1, 2) * px - 0.5


def match_seeds(det: np.ndarray, true: np.ndarray, tol: float) -> np.ndarray:
    """One-to-one matching of detected to true seeds (pixels): the distances of the pairs within
    `tol` (most pairs within tol, then the closest)."""
    if not len(det) or not len(true):
        return np.zeros(0)
    d = np.linalg.norm(np.asarray(det)[:, None] - true[None], axis=2)
    i, j = linear_sum_assignment(np.where(d <= tol, d, 1e6))
    return d[i, j][d[i, j] <= tol]


def seed_metrics(farm: Farm, models: Models, limit: int = 60, counter: bool = True) -> dict:
    """Seed detector precision / recall on ground-truth normalized seeding rafts (one-to-one
    matching), peaks counted by the seed counter when the models have one and `counter`."""
    net = models.keypoint("seeds")
    count = models.counter() if counter else None
    px = int(models.conf("seeds").get("cell_px", 64))
    tol = SEED_TOL * px
    tp = fp = fn = 0
    errs = []
    for lab, raft in seeding_rafts(farm, px, limit):
        out = net(raft[None].astype(np.float32))[0]
        if count:
            sc = models.conf("seed_count")
            det = counted_seed_points(out, raft, count, sc["candidate_threshold"], sc.get("pile_bias", 0.0))
        else:
            det = seed_points(out)
        true = true_seeds(lab, px)
        hit = match_seeds(det, true, tol)
        tp += len(hit)
        errs += hit.tolist()
        fp += len(det) - len(hit)
        fn += len(true) - len(hit)
    return {
        "rafts": min(limit, len(farm.seeding_labels())), "seeds": tp + fn, "tolerance_px": tol,
        "precision": pct(tp, tp + fp), "recall": pct(tp, tp + fn),
        "mean_error_px": mean(errs, 2), "counter": count is not None,
    }  # fmt: skip


# ---- the command ----------------------------------------------------------------------------------------


def _ablation_embedders(path: Path):
    from .models.matching import Ensembler

    ck = torch.load(path, map_location="cpu", weights_only=False)
    out = {}
    for key, h in ck["heads"].items():
        conf = {**ck["conf"], "patches": h["patches"]}
        pair = []
        for side in ("seed", "grow"):
            e = Ensembler(conf, h["dim"])
            e.load_state_dict(h[side])
            e.eval()
            pair.append(lambda x, e=e: e(torch.from_numpy(np.ascontiguousarray(x))).detach().numpy())
        out[key] = (h["patches"], h["dim"], pair[0], pair[1])
    return out


def evaluate(
    data: list[Path], models_dir: Path, modes: tuple[str, ...] = ("nn", "gt"), ablation: Path | None = None,
    border: float = 0.375, progress: bool = True,
) -> dict:  # fmt: skip
    models = Models(models_dir)
    farms = [Farm.open(d) for d in data]
    for f in farms:
        models.check_serves(f)
    rows, cols = farms[0].rows, farms[0].cols
    conf = align.AlignConf(box_scale=int(models.conf("box")["box_scale"])) if "nn" in modes else None
    t0 = time.time()
    res: dict = {"data": [str(d) for d in data], "models": str(models_dir),
                 "model_version": models.manifest.get("model_version"), "passes": PASSES}  # fmt: skip
    heads = {f"P{models.patches}_F{d}": (models.patches, d, models.embedder("S", d), models.embedder("G", d))
             for d in (16, 128)}  # fmt: skip
    if ablation:
        heads.update(_ablation_embedders(ablation))
    table4 = [(a * ALPHA_SCALE if np.isfinite(a) else a, None) for a in PAPER_ALPHAS]
    table4 += [(2.0 * ALPHA_SCALE, c) for c in CONTENTION]  # past the paper: prune hopeless candidates
    sweep = [(a, None) for a in (float("-inf"), 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, float("inf"))]
    for mode in modes:
        aligned = [align_farm(f, models, conf, border, progress) for f in farms] if mode == "nn" else None
        if aligned is not None:
            res["alignment"] = alignment_summary(aligned)
            res["alignment"]["seconds"] = round(sum(a.seconds for a in aligned), 1)
            pairs = zip(data, aligned, strict=True)
            res["alignment"]["farms"] = [{"data": str(d), **aligned_counts(a)} for d, a in pairs]  # for `misfits`
        feats = [features_for(models, problem_from(f, a), rows, cols)
                 for f, a in zip(farms, aligned or [None] * len(farms), strict=True)]  # fmt: skip
        table = {}
        for key, (P, _dim, es, eg) in heads.items():
            table[key] = pool([retrieval(f, es, eg, P) for f in feats])
        res[f"table2_{mode}"] = table
        rows_ = pool_policy([policy(f, models, table4 + sweep) for f in feats])
        res[f"table4_{mode}"] = rows_[: len(table4)]
        res[f"policy_sweep_{mode}"] = rows_[len(table4) :]
    if "seeds.onnx" in models.entries:
        res["seeds"] = seed_metrics(farms[0], models)
    res["seconds"] = round(time.time() - t0, 1)
    res["alpha_scale"] = ALPHA_SCALE
    return res


def _fmt_alpha(a: float) -> str:
    return "∞" if a == float("inf") else ("−∞" if a == float("-inf") else f"{a / ALPHA_SCALE:g} ({a:.3f})")


def _na(x, unit: str = "") -> str:
    """A figure for the tables: "n/a" for None (a metric over an empty set)."""
    return "n/a" if x is None else f"{x}{unit}"


def markdown(res: dict) -> str:
    lines = [f"Farms: {', '.join(res['data'])}; models: {res['models']} ({res['model_version']})", ""]
    if "alignment" in res:
        a = res["alignment"]
        b = a["box"]
        lines += [
            "| alignment | rafts | accuracy % | error |",
            "|---|---|---|---|",
            f"| BBox NN: rafts found / all four corners within {b['tolerance_cells']} cell | {b['rafts']} | "
            f"{_na(b['detection_accuracy'])} / {_na(b['corner_accuracy'])} | "
            f"corner RMSE {_na(b['corner_rmse_px'], ' px')}, mean {_na(b['corner_mean_px'], ' px')} |",
        ]
        for k, name in (("seeding_vertices", "Seeding Vertex NN"), ("growing_vertices", "Growing Vertex NN")):
            v = a[k]
            lines.append(
                f"| {name} (within {v['tolerance_cells']} cell): raw peaks / fitted grid | {v['rafts']} | "
                f"{_na(v['raw_accuracy'])} / {_na(v['fitted_accuracy'])} | "
                f"mean {_na(v['fitted_mean_error_px'], ' px')} |"
            )
        n = {side: (a[side]["aligned"], a[side]["rafts"]) for side in ("seeding", "growing")}
        shares = [f"{side} {k} of {t} ({_na(pct(k, t), '%')})" for side, (k, t) in n.items()]
        lines += ["", f"Aligned (grid fitted and accepted): {', '.join(shares)}"]
        lines += [
            "",
            f"False-positive rafts: {a['false_positive_rafts']}; rejected fits: {a['rejected'] or 'none'}",
            "",
        ]
    for mode in ("nn", "gt"):
        if f"table2_{mode}" not in res:
            continue
        t = res[f"table2_{mode}"]
        first = next(iter(t.values()))
        lines += [
            f"Table II, {'network' if mode == 'nn' else 'ground-truth'} alignment "
            f"({first['queries']} queries, {'/'.join(map(str, sorted(set(first['candidates']))))} candidates):",
            "",
            "| P | F | 1-vs-1 | single top1 | top3 | top5 | multi top1 | top3 | top5 | mean percentile |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for key, r in t.items():
            p, f = key[1:].split("_F")
            s, m = r["single"], r["multi"]
            lines.append(
                f"| {p} | {f} | {_na(r['one_vs_one'])} | {_na(s['top1'])} | {_na(s['top3'])} | {_na(s['top5'])} | "
                f"{_na(m['top1'])} | {_na(m['top3'])} | {_na(m['top5'])} | {_na(r['mean_percentile'])} |"
            )
        lines += ["", "Table IV (alpha: paper units (ours)):", ""]
        lines += [
            "| alpha | asked | packet dim per candidate | mean packets | bytes (f32) | top1 | top3 |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in res[f"table4_{mode}"]:
            asked = "all" if r["contention"] is None else f"within {r['contention']}"
            lines.append(
                f"| {_fmt_alpha(r['alpha'])} | {asked} | {_na(r['mean_dims'])} | {_na(r['mean_packets'])} | "
                f"{_na(r['bytes_float32'])} | {_na(r['top1'])} | {_na(r['top3'])} |"
            )
        lines.append("")
    if "seeds" in res:
        s = res["seeds"]
        lines += [
            f"Seed detector: precision {_na(s['precision'], '%')}, recall {_na(s['recall'], '%')} "
            f"within {s['tolerance_px']} px "
            f"({s['seeds']} seeds, {s['rafts']} rafts, ground-truth normalized at 64 px per cell; "
            f"peaks counted by {'the seed counter' if s.get('counter') else 'the density'})",
            "",
        ]
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for mode, style in (("nn", "o-"), ("gt", "s--")):
        rows = [r for r in res.get(f"policy_sweep_{mode}", []) if None not in (r["bytes_float32"], r["top1"])]
        if rows:
            ax.plot([r["bytes_float32"] for r in rows], [r["top1"] for r in rows], style,
                    label=f"top-1, {'network' if mode == 'nn' else 'ground-truth'} alignment")  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlabel("bytes per candidate raft (float32 codes)")
    ax.set_ylabel("top-1 %")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _jsonable(x):
    if isinstance(x, float) and np.isnan(x):
        return None  # no figure (was written "-inf" by the branch below)
    if isinstance(x, float) and not np.isfinite(x):
        return "inf" if x > 0 else "-inf"
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    return x


def main(data: list[Path], models_dir: Path, json_out: Path | None, md_out: Path | None, plot_out: Path | None,
         modes: tuple[str, ...], ablation: Path | None, progress: bool = True) -> dict:  # fmt: skip
    res = evaluate(data, models_dir, modes, ablation, progress=progress)
    text = markdown(res)
    print(text)
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(_jsonable(res), indent=2) + "\n")
    if md_out:
        md_out.write_text(text + "\n")
    if plot_out:
        plot(res, plot_out)
    return res
