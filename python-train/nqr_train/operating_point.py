"""The seed counter's operating point: `pile_bias` in models/manifest.json, chosen on labelled farms.

The counter's most likely count gets single seeds right far more often than piles
(a pile of two read as one seed costs a true seed, docs/results.md), so recall lags
precision. `pile_bias` is added to the logits of two seeds and more before the most
likely count is taken (`seeds.most_likely`, nqr-seeder's the same). This picks the
bias that maximizes the smaller of precision and recall on the farms given: farms
apart from the ones a result is reported on.

    nqr-train seed-bias --data FARM... --models models [--write]
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import seeds
from .dataset import DatasetError, Farm
from .evaluate import SEED_TOL, Models, match_seeds, seeding_rafts, true_seeds
from .figures import pct

BIASES = tuple(round(0.25 * k, 2) for k in range(13))  # 0 .. 3


def counted_peaks(farm: Farm, models: Models, limit: int, progress: bool = True) -> list[dict]:
    """Per ground-truth normalized seeding raft (the first `limit`): the detector's output,
    its candidate peaks, the counter's logits there and the true seeds."""
    net, count = models.keypoint("seeds"), models.counter()
    if count is None:
        raise DatasetError(f"{models.root / 'manifest.json'}: no seed_count.onnx to choose a pile bias for")
    px = int(models.conf("seeds").get("cell_px", 64))
    threshold = float(models.conf("seed_count")["candidate_threshold"])
    rafts = []
    for lab, raft in tqdm(seeding_rafts(farm, px, limit), total=min(limit, len(farm.seeding_labels())),
                          desc=f"seed peaks {farm.root.name}", disable=not progress, mininterval=5):  # fmt: skip
        out = net(raft[None].astype(np.float32))[0]
        det, rc, logits = seeds.candidates(out, raft, count, threshold)
        rafts.append({"out": out, "det": det, "rc": rc, "logits": logits, "true": true_seeds(lab, px)})
    return rafts


def scores(rafts: list[dict], bias: float, tol: float) -> dict:
    """Precision and recall (%) of the counted seeds at `bias`."""
    tp = fp = fn = 0
    for r in rafts:
        det = seeds.counted_points(r["out"], r["det"], r["rc"], r["logits"], bias)
        hits = len(match_seeds(det, r["true"], tol))
        tp, fp, fn = tp + hits, fp + len(det) - hits, fn + len(r["true"]) - hits
    return {"pile_bias": bias, "precision": pct(tp, tp + fp, 2), "recall": pct(tp, tp + fn, 2),
            "seeds": tp + fn}  # fmt: skip


def choose(table: list[dict]) -> dict:
    """The row with the largest min(precision, recall); the smaller bias on a tie. A
    precision over no detections is None: that row's recall is 0, so it counts as 0."""
    if not table or all(r["recall"] is None for r in table):
        raise ValueError("no true seeds in these rafts: no operating point can be chosen")

    def worst(r: dict) -> float:
        return min(0.0 if x is None else x for x in (r["precision"], r["recall"]))

    return max(table, key=lambda r: (worst(r), -r["pile_bias"]))


def _farm(d: Path) -> dict:
    """What a farm is, for the record: its simulator summary's preset, seed and size when it has one."""
    summary = Path(d) / "summary.json"
    keep = ("preset", "seed", "growers")
    s = json.loads(summary.read_text()) if summary.exists() else {}
    return {"path": str(d), **{k: s[k] for k in keep if k in s}}


def main(data: list[Path], models_dir: Path, limit: int = 60, write: bool = False, progress: bool = True,
         command: str | None = None) -> dict:  # fmt: skip
    models = Models(models_dir)
    px = int(models.conf("seeds").get("cell_px", 64))
    rafts = [r for d in data for r in counted_peaks(Farm.open(Path(d)), models, limit, progress)]
    table = [scores(rafts, b, SEED_TOL * px) for b in BIASES]
    best = choose(table)
    res = {"command": command, "farms": [_farm(d) for d in data], "rafts_per_farm": limit,
           "tolerance_px": SEED_TOL * px, "table": table, "chosen": best}  # fmt: skip
    if write:
        path = Path(models_dir) / "manifest.json"
        manifest = json.loads(path.read_text())
        entry = next(e for e in manifest["models"] if e["file"] == "seed_count.onnx")
        entry["pile_bias"] = best["pile_bias"]
        # one operating point per counter: an earlier choice for it is replaced
        updates = [u for u in manifest.get("updates", []) if u.get("operating_point") is None]
        manifest["updates"] = updates + [{"files": ["seed_count.onnx"], "operating_point": res}]
        path.write_text(json.dumps(manifest, indent=2) + "\n")
    return res
