"""Classical matching baselines: what OpenCV alone achieves on a farm (paper §IV-B).

Every seeding raft with a known match is a query; every grow raft of the farm (first
capture, t = 10 days as in the paper) is a candidate. Rafts are cut out with the
*ground-truth* grid, so these figures are an upper bound for classical matching:
alignment errors are not charged to them. Grow rafts are compared in both
orientations (a raft may lie turned 180°) and the better score counts.

Methods
- ncc: normalized cross-correlation of grey normalized raft images, at full and at
  a blurred resolution (tolerates jostled plants); the better of the two per pair.
- orb, sift: keypoints on the normalized raft images, ratio-test matches, RANSAC
  homography; the score is the inlier count.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from . import parallel
from .dataset import Farm, normalize_raft, rotate_180
from .figures import mean, pct

CELL_PX = 32  # normalized cell size for the baselines (also the patch size of the models)


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def load_rafts(farm: Farm, progress: bool = True) -> dict:
    """Ground-truth-aligned normalized rafts: queries, candidates, and the true candidate of each query."""
    rows, cols = farm.rows, farm.cols
    corr = farm.correspondence()
    truth = {p["seeding"]: f"{p['grower']}/{p['slot']}" for p in corr["pairs"]}
    seeds = [lab for lab in farm.seeding_labels() if lab["raft"] in truth]
    first = [lab for lab in farm.growing_labels() if lab["capture"] == 0]
    queries, q_ids = [], []
    for lab in tqdm(seeds, desc="seeding rafts", disable=not progress):
        img = _gray(farm.image(lab["image"]))
        queries.append(normalize_raft(img, np.array(lab["vertices"]), rows, cols, CELL_PX))
        q_ids.append(lab["raft"])
    cands, c_ids = [], []
    for lab in tqdm(first, desc="bench images", disable=not progress):
        img = _gray(farm.image(lab["image"]))
        for r in lab["rafts"]:
            v = np.array(r["vertices"])
            # Labels give the raft's own vertex order; a robot cannot know it, so both orientations.
            if r["rotated_180"]:
                v = rotate_180(v)
            both = [
                normalize_raft(img, v, rows, cols, CELL_PX),
                normalize_raft(img, rotate_180(v), rows, cols, CELL_PX),
            ]
            cands.append(both)
            c_ids.append(f"{lab['robot']}/{r['slot']}")
    index = {c: i for i, c in enumerate(c_ids)}
    target = np.array([index[truth[q]] for q in q_ids])
    return {"queries": queries, "query_ids": q_ids, "candidates": cands, "candidate_ids": c_ids, "target": target}


def ncc_scores(queries: list[np.ndarray], cands: list[list[np.ndarray]]) -> np.ndarray:
    """[Q x C] best NCC over orientations and two blur levels.

    The grid is identical on every raft and would dominate a plain NCC, so each side's
    mean raft image (the grid template) is subtracted first: what is left is what
    differs between rafts.
    """

    def vecs(imgs, sigma):
        f = np.stack(
            [cv2.GaussianBlur(x.astype(np.float32), (0, 0), sigma) if sigma else x.astype(np.float32) for x in imgs]
        ).reshape(len(imgs), -1)
        f = f - f.mean(0)  # remove the grid template
        f = f - f.mean(1, keepdims=True)
        return f / (np.linalg.norm(f, axis=1, keepdims=True) + 1e-6)

    best = None
    for sigma in (0, 3.0):
        q = vecs(queries, sigma)
        for o in (0, 1):
            s = q @ vecs([pair[o] for pair in cands], sigma).T
            best = s if best is None else np.maximum(best, s)
    return best


def _features(kind: str, img: np.ndarray):
    """Keypoints [N x 2] and descriptors: SIFT's as float32 rows, ORB's packed bits (unpacked per pair)."""
    det = cv2.ORB_create(nfeatures=400) if kind == "orb" else cv2.SIFT_create(nfeatures=400)
    kp, des = det.detectAndCompute(img, None)
    if des is None or len(kp) < 4:
        return np.zeros((0, 2), np.float32), None
    pts = np.float32([k.pt for k in kp])
    return pts, des if kind == "orb" else des.astype(np.float32)


def _pair_score(a, b) -> int:
    """Inliers of a RANSAC homography over ratio-test matches (Lowe's 0.8)."""
    pa, da = a
    pb, db = b
    if da is None or db is None:
        return 0
    if da.dtype == np.uint8:  # ORB: bits as 0/1 floats
        da, db = (np.unpackbits(x, axis=1).astype(np.float32) for x in (da, db))
    # Squared L2 for SIFT; for unpacked ORB bits the same formula is the Hamming distance.
    d = (da * da).sum(1)[:, None] + (db * db).sum(1)[None, :] - 2.0 * da @ db.T
    two = np.partition(d, 1, axis=1)[:, :2]
    ok = np.sqrt(np.maximum(two[:, 0], 0)) < 0.8 * np.sqrt(np.maximum(two[:, 1], 0))
    if ok.sum() < 4:
        return 0
    src = pa[ok]
    dst = pb[np.argmin(d[ok], axis=1)]
    _, inl = cv2.findHomography(src, dst, cv2.RANSAC, 4.0)
    return int(inl.sum()) if inl is not None else 0


_FEATS: dict = {}


def _set_features(q: list, c: list) -> None:  # once per worker
    _FEATS["q"], _FEATS["c"] = q, c


def _feature_row(qi: int):
    q = _FEATS["q"][qi]
    return qi, [max(_pair_score(q, c[0]), _pair_score(q, c[1])) for c in _FEATS["c"]]


def feature_scores(kind: str, queries, cands, workers: int, progress: bool) -> np.ndarray:
    q = [_features(kind, x) for x in queries]
    c = [(_features(kind, x[0]), _features(kind, x[1])) for x in cands]
    out = np.zeros((len(queries), len(cands)), np.float32)
    with parallel.pool(workers, _set_features, (q, c)) as pool:
        it = pool.imap_unordered(_feature_row, range(len(queries)))
        for qi, row in tqdm(it, total=len(queries), desc=kind, disable=not progress):
            out[qi] = row
    return out


def rank_metrics(scores: np.ndarray, target: np.ndarray) -> dict:
    """Higher score = better match. Ties count against the true candidate."""
    true = scores[np.arange(len(target)), target]
    rank = (scores >= true[:, None]).sum(1) - 1  # candidates scoring at least as well, besides itself
    n_c = scores.shape[1]
    return {
        "top1": pct(int((rank < 1).sum()), len(rank)),
        "top3": pct(int((rank < 3).sum()), len(rank)),
        "top5": pct(int((rank < 5).sum()), len(rank)),
        # A rank means nothing with one candidate: None then, as over no queries.
        "mean_percentile": mean(rank / (n_c - 1), 2, 100) if n_c > 1 else None,
    }


def run(
    data: Path, methods=("ncc", "orb", "sift"), workers: int = 2, progress: bool = True, max_feature_queries: int = 100
) -> dict:
    """Score every method. ORB/SIFT cost ~10 ms per pair, so they score the first
    `max_feature_queries` queries (in capture order) against every candidate."""
    t0 = time.time()
    farm = Farm.open(data)
    r = load_rafts(farm, progress)
    results = {}
    for m in methods:
        t = time.time()
        if m == "ncc":
            s = ncc_scores(r["queries"], r["candidates"])
            target = r["target"]
        else:
            n = min(len(r["queries"]), max_feature_queries)
            s = feature_scores(m, r["queries"][:n], r["candidates"], workers, progress)
            target = r["target"][:n]
        results[m] = {**rank_metrics(s, target), "queries": len(target), "seconds": round(time.time() - t, 1)}
    best = max(results, key=lambda m: results[m]["top1"])
    return {
        "data": str(data),
        "queries": len(r["query_ids"]),
        "candidates": len(r["candidate_ids"]),
        "best_method": best,
        "top1": results[best]["top1"],
        "top3": results[best]["top3"],
        "top5": results[best]["top5"],
        "methods": results,
        "alignment": "ground truth grid; both orientations for grow rafts",
        "seconds": round(time.time() - t0, 1),
    }


def main(data: str, json_out: str | None, methods: list[str], workers: int, max_feature_queries: int) -> dict:
    res = run(Path(data), methods, workers, max_feature_queries=max_feature_queries)
    print(markdown(res))
    if json_out:
        Path(json_out).write_text(json.dumps(res, indent=2) + "\n")
    return res


def markdown(res: dict) -> str:
    lines = [
        f"Classical baselines on {res['data']}: {res['queries']} queries x {res['candidates']} candidates",
        "",
        "| method | queries | top-1 % | top-3 % | top-5 % | mean percentile of true match | s |",
        "|---|---|---|---|---|---|---|",
    ]
    for m, v in res["methods"].items():
        cells = [m, v["queries"], v["top1"], v["top3"], v["top5"], v["mean_percentile"], v["seconds"]]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)
