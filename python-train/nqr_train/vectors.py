"""Shared test vectors: cases run once through the Python implementation of an
algorithm that Rust implements too, written to `tests/vectors/`. `cargo test` checks
that Rust gives the same answers and pytest that Python still does, so neither side can
drift from the other unnoticed.

  python -m nqr_train.vectors [--out tests/vectors]    rewrite them (then review the diff)
"""

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from . import seedplant, seeds
from .align import (
    GUESS_THRESHOLD,
    STRONG_PEAK,
    Lens,
    apply_h,
    bench_guesses,
    grid_points,
    group_corners,
    largest_raft,
    raft_from_label_vertices,
    raw_maps,
)
from .evaluate import replay_policy

ROOT = Path(__file__).resolve().parents[2]


def _bench(rng: np.random.Generator) -> tuple[list[np.ndarray], dict]:
    """Corner peaks of a bench of rafts as the box network reports them: jittered,
    some missed, some rafts touching, a few false peaks; and the grouping's settings."""
    rows, cols = int(rng.integers(1, 4)), int(rng.integers(1, 5))
    long, short = float(rng.uniform(60, 160)), 0.0
    aspect = float(rng.choice([1.5, 12 / 8, 16 / 8, 20 / 10]))
    short = long / aspect
    turned = bool(rng.random() < 0.5)  # rafts lying the other way on the bench
    w, h = (short, long) if turned else (long, short)
    gap = float(rng.choice([0.0, rng.uniform(2, 30)]))  # 0: rafts touch
    angle = float(rng.normal(0, 0.05))
    c, s = np.cos(angle), np.sin(angle)
    corners: list[list[list[float]]] = [[], [], [], []]
    for r in range(rows):
        for k in range(cols):
            x0, y0 = 20 + k * (w + gap), 20 + r * (h + gap)
            quad = np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]])
            quad = quad @ np.array([[c, -s], [s, c]]).T + rng.normal(0, 1.0, (4, 2))
            for t in range(4):
                if rng.random() < 0.12:
                    continue  # missed by the network
                corners[t].append([*quad[t], float(rng.uniform(0.3, 1.0))])
    for _ in range(int(rng.integers(0, 3))):  # false peaks
        t = int(rng.integers(0, 4))
        corners[t].append([float(rng.uniform(0, 600)), float(rng.uniform(0, 500)), float(rng.uniform(0.3, 0.6))])
    peaks = [np.array(c, dtype=np.float64).reshape(-1, 3) for c in corners]
    settings = {
        "aspect": aspect,
        "aspect_tol": 1.35,
        "max_side": float(rng.choice([np.inf, 1.3 * long])),
        "size": [long, short] if rng.random() < 0.5 else None,
        "strong": float(rng.choice([0.0, STRONG_PEAK])),
    }
    return peaks, settings


def group_corners_cases(n: int = 60, seed: int = 1) -> list[dict]:
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        peaks, st = _bench(rng)
        size = tuple(st["size"]) if st["size"] else None
        rafts = group_corners(peaks, st["aspect"], st["aspect_tol"], st["max_side"], size, st["strong"])
        cases.append({
            "corners": [p.tolist() for p in peaks],
            **{k: (None if v == np.inf else v) for k, v in st.items()},
            "rafts": [{"corners": np.asarray(q, float).tolist(), "score": float(sc)} for q, sc in rafts],
        })  # fmt: skip
    return cases


def largest_raft_cases(n: int = 60, seed: int = 2) -> list[dict]:
    """One raft's corner peaks (jittered, one sometimes missed) among wall junctions inside it
    (peaks of every type at grid lines, some surer than the rim) and a few false peaks outside."""
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        rows, cols = (int(x) for x in rng.choice([(6, 12), (8, 12), (8, 16), (10, 20)]))
        aspect = (cols + 1.5) / (rows + 1.5)
        long = float(rng.uniform(150, 400))
        turned = bool(rng.random() < 0.3)
        w, h = (long / aspect, long) if turned else (long, long / aspect)
        x0, y0, angle = float(rng.uniform(10, 60)), float(rng.uniform(10, 60)), float(rng.normal(0, 0.08))
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, -s], [s, c]])
        unit = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
        peaks: list[list[list[float]]] = [[], [], [], []]
        for t in range(4):
            if rng.random() < 0.9:
                p = (unit[t] * [w, h]) @ rot.T + [x0, y0] + rng.normal(0, 1.0, 2)
                peaks[t].append([*p, float(rng.uniform(0.15, 0.95))])
            for _ in range(int(rng.integers(0, 5))):  # junctions of the walls, inside the raft
                u = (rng.integers(1, cols) / cols, rng.integers(1, rows) / rows)
                p = (np.array(u) * [w, h]) @ rot.T + [x0, y0] + rng.normal(0, 1.0, 2)
                peaks[t].append([*p, float(rng.uniform(0.1, 0.9))])
            for _ in range(int(rng.integers(0, 2))):  # false peaks anywhere
                peaks[t].append([float(rng.uniform(0, 500)), float(rng.uniform(0, 500)), float(rng.uniform(0.1, 0.4))])
        arrs = [np.array(sorted(p, key=lambda q: -q[2]), float).reshape(-1, 3) for p in peaks]
        got = largest_raft(arrs, aspect)
        cases.append({"corners": [a.tolist() for a in arrs], "aspect": aspect, "aspect_tol": 1.35,
                      "raft": None if got is None else {"corners": got[0].tolist(), "score": got[1]}})  # fmt: skip
    return cases


def bench_guesses_cases(n: int = 60, seed: int = 9) -> list[dict]:
    """A bench of hand-placed rafts (each off the lattice by a few percent of its side), the
    rafts found, and the corner peaks down to GUESS_THRESHOLD: rafts missed by the grouping
    with faint corners (some lost), empty slots with none, wall junctions inside a hole, false
    peaks; some benches partly out of the image."""
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        rows, cols = int(rng.integers(1, 4)), int(rng.integers(2, 6))
        aspect = float(rng.choice([1.5, 12 / 8, 16 / 8]))
        long = float(rng.uniform(60, 140))
        turned = bool(rng.random() < 0.5)
        w, h = (long / aspect, long) if turned else (long, long / aspect)
        gap, angle = float(rng.uniform(2, 30)), float(rng.normal(0, 0.04))
        rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        x0, y0 = float(rng.uniform(-40, 40)), float(rng.uniform(-30, 40))
        peaks: list[list[list[float]]] = [[], [], [], []]
        rafts = []
        for r in range(rows):
            for k in range(cols):
                fate = rng.choice(["found", "missed", "empty"], p=[0.65, 0.25, 0.10])
                if fate == "empty":
                    continue
                off = rng.normal(0, 0.04 * long, 2)
                quad = np.array([[0, 0], [w, 0], [w, h], [0, h]]) + [x0 + k * (w + gap), y0 + r * (h + gap)] + off
                quad = quad @ rot.T
                for t in range(4):
                    if fate == "missed" and rng.random() < 0.3:
                        continue  # a corner the network did not see at all
                    score = rng.uniform(0.3, 1.0) if fate == "found" else rng.uniform(GUESS_THRESHOLD, 0.2)
                    peaks[t].append([*(quad[t] + rng.normal(0, 0.8, 2)), float(score)])
                    if fate == "missed" and rng.random() < 0.4:  # a wall junction a cell inside
                        inward = (quad[(t + 2) % 4] - quad[t]) * 0.1
                        peaks[t].append([*(quad[t] + inward), float(rng.uniform(GUESS_THRESHOLD, 0.2))])
                if fate == "found":
                    rafts.append((quad + rng.normal(0, 0.8, (4, 2)), float(rng.uniform(0.3, 1.0))))
        for _ in range(int(rng.integers(0, 3))):  # false peaks
            t = int(rng.integers(0, 4))
            peaks[t].append(
                [float(rng.uniform(0, 700)), float(rng.uniform(0, 500)), float(rng.uniform(GUESS_THRESHOLD, 0.6))]
            )
        arrs = [np.array(sorted(p, key=lambda q: -q[2]), float).reshape(-1, 3) for p in peaks]
        order = rng.permutation(len(rafts))
        rafts = [rafts[i] for i in order]
        most = int(rng.choice([rows * cols, 10]))
        size = (float(rng.choice([500.0, 700.0])), 400.0)
        got = bench_guesses(arrs, size, rafts, most)
        cases.append({"peaks": [a.tolist() for a in arrs], "size": list(size), "most": most,
                      "rafts": [{"corners": q.tolist(), "score": sc} for q, sc in rafts],
                      "guesses": [g.tolist() for g in got]})  # fmt: skip
    return cases


def fused_cases(n: int = 12, seed: int = 6) -> list[dict]:
    """Code and seed-plant distances [S x G] (some infinite: out of the window, no pattern,
    not aligned; a few degenerate: all equal, one finite) and their sum on one scale
    (`adapt.fused` with every pair allowed)."""
    from .adapt import fused

    rng = np.random.default_rng(seed)
    cases = []
    for k in range(n):
        S, G = int(rng.integers(1, 6)), int(rng.integers(1, 8))
        codes = rng.uniform(0.2, 1.6, (S, G))
        sp = rng.uniform(0.0, 1.0, (S, G))
        codes[rng.random((S, G)) < 0.15] = np.inf
        sp[rng.random((S, G)) < 0.25] = np.inf
        if k == 1:
            sp[np.isfinite(sp)] = 0.5  # every distance the same: no spread
        if k == 2:
            codes[:] = np.inf
            codes[0, 0] = 0.7  # one finite distance: left as it is
        codes, sp = np.array(_short(codes, 6), float), np.array(_short(sp, 6), float)
        out = fused(codes, sp, np.ones((S, G), bool))
        enc = lambda a: [[None if not np.isfinite(x) else float(x) for x in r] for r in a]  # noqa: E731
        cases.append({"codes": enc(codes), "seed_plant": enc(sp), "fused": enc(out)})
    return cases


def fused_weights_cases(n: int = 10, seed: int = 8) -> list[dict]:
    """Whether codes and seeds each alone agree with decided pairs [codes, seeds] (one case
    too few to learn from, one with codes below half: the floor) and the weights learned
    from them (`adapt.learned_weights`)."""
    from .adapt import MIN_LEARNING_PAIRS, learned_weights

    rng = np.random.default_rng(seed)
    cases = []
    for k in range(n):
        m = MIN_LEARNING_PAIRS - 5 if k == 0 else int(rng.integers(MIN_LEARNING_PAIRS, 80))
        rates = (0.2, 0.95) if k == 1 else rng.uniform(0.5, 1.0, 2)
        agree = np.stack([rng.random(m) < rates[0], rng.random(m) < rates[1]], 1)
        cases.append({"agree": agree.tolist(), "weights": list(learned_weights(agree))})
    return cases


def _calibration(rng: np.random.Generator) -> dict:
    """A camera like the simulator's (1280 x 720), a third of them without distortion."""
    f = float(rng.uniform(680, 760))
    k1, k2 = (0.0, 0.0) if rng.random() < 1 / 3 else (float(rng.uniform(-0.25, 0.05)), float(rng.uniform(-0.05, 0.05)))
    p1, p2 = (float(x) for x in rng.normal(0, 2e-4, 2))
    return {"model": "opencv-pinhole", "width": 1280, "height": 720,
            "K": [[f, 0.0, float(rng.uniform(600, 680))], [0.0, f * float(rng.uniform(0.995, 1.005)),
                  float(rng.uniform(330, 390))], [0.0, 0.0, 1.0]],
            "dist": [k1, k2, p1, p2, 0.0]}  # fmt: skip


def lens_cases(n: int = 24, seed: int = 11) -> list[dict]:
    """Both lens models: raw pixels over the image, where Python undistorts them, the
    undistorted image's camera matrix P and size, and the raw positions a warp's maps give for a
    homography (`raw_maps`), at a few output pixels."""
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(n):
        w, h = (1280, 720) if k % 3 else (960, 960)
        if k % 2 == 0:
            cal = _calibration(rng)
        else:  # fisheye: the image corners 60-80 degrees off the axis
            f = float(np.hypot(w, h) / 2 / np.deg2rad(rng.uniform(60, 80)))
            cal = {"model": "opencv-fisheye", "width": w, "height": h,
                   "K": [[f, 0.0 if k % 4 == 1 else 0.3, w / 2 - 0.5 + float(rng.normal(0, 4))],  # some skew
                         [0.0, f * float(rng.uniform(0.995, 1.005)), h / 2 - 0.5 + float(rng.normal(0, 4))],
                         [0.0, 0.0, 1.0]],
                   "dist": [float(rng.uniform(-0.04, 0.04)), float(rng.uniform(-0.01, 0.01)), 0.0, 0.0]}  # fmt: skip
        w, h = cal["width"], cal["height"]
        lens = Lens.from_calibration(cal)
        # OpenCV's iterative pinhole undistortion stops short near the corners of a strong
        # k1, k2 lens (versions then disagree by pixels): the pinhole cases stay inside.
        m = 0.0 if k % 2 else 0.1
        raw = np.stack([rng.uniform(m * w, (1 - m) * (w - 1), 12), rng.uniform(m * h, (1 - m) * (h - 1), 12)], 1)
        raw = np.round(raw, 3)
        # A raft-sized warp about the image centre, in perspective.
        H = np.array([[0.7, 0.1, w * 0.3], [-0.05, 0.65, h * 0.3], [2e-5, -3e-5, 1.0]])
        out = [(0, 0), (299, 0), (0, 199), (299, 199), (150, 100)]
        mx, my = raw_maps(lens, H, (300, 200))
        cases.append({"calibration": cal, "raw": raw.tolist(), "undistorted": lens.undistort_points(raw).tolist(),
                      "P": lens.P.tolist(), "size": list(lens.und_size), "H": H.tolist(), "out": out,
                      "maps": [[float(mx[y, x]), float(my[y, x])] for x, y in out]})  # fmt: skip
    return cases


def _short(a: np.ndarray, decimals: int) -> list:
    """`a` rounded for the file: what is written is exactly what both sides read."""
    return np.round(np.asarray(a, np.float64), decimals).tolist()


def fit_grid_cases(n: int = 30, seed: int = 2) -> list[dict]:
    """Labelled raft vertices (raw pixels, raft order) of a raft seen in perspective through
    a lens, with sub-pixel noise or none, and the homography Python fits to them
    (`raft_from_label_vertices`: undistort, then `fit_grid`)."""
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        rows, cols = int(rng.integers(3, 10)), int(rng.integers(4, 14))
        cal = _calibration(rng)
        lens = Lens.from_calibration(cal)
        # The raft's corners in the undistorted image: a cell of 12-45 px, turned, in perspective.
        cell, angle = float(rng.uniform(12, 45)), float(rng.uniform(-np.pi, np.pi))
        c, s = np.cos(angle), np.sin(angle)
        frame = np.array([[0, 0], [cols, 0], [cols, rows], [0, rows]], np.float64)
        quad = (frame - [cols / 2, rows / 2]) * cell @ np.array([[c, -s], [s, c]]).T
        quad += rng.normal(0, 0.04 * cell * max(rows, cols), (4, 2))
        quad += [float(rng.uniform(400, 880)), float(rng.uniform(250, 470))]
        H_true = cv2.getPerspectiveTransform(frame.astype(np.float32), quad.astype(np.float32)).astype(np.float64)
        noise = float(rng.choice([0.0, 0.3, 1.0]))
        und = apply_h(H_true, grid_points(rows, cols)) + rng.normal(0, noise, ((rows + 1) * (cols + 1), 2))
        raw = np.array(_short(lens.distort_points(und), 4))
        H = raft_from_label_vertices(lens, raw, rows, cols)
        cases.append({
            "rows": rows, "cols": cols, "calibration": cal, "noise_px": noise,
            "vertices": raw.tolist(),
            "undistorted": _short(lens.undistort_points(raw), 8),
            "homography": (H / H[2, 2]).tolist(),
            "fitted_vertices": _short(apply_h(H, grid_points(rows, cols)), 8),
        })  # fmt: skip
    return cases


def _sigmoid64(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def _detector_output(rng: np.random.Generator) -> np.ndarray:
    """A seed detector's output [4 x h x w] float32 (logits, x and y offsets, density) over
    scattered seeds and piles of two to five in one place, with faint seeds among them."""
    h, w = int(rng.integers(12, 26)), int(rng.integers(12, 26))
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    logits = rng.normal(-6.0, 0.7, (h, w))
    density = np.abs(rng.normal(0, 0.01, (h, w)))
    for _ in range(int(rng.integers(3, 16))):
        y, x = rng.uniform(-1, h), rng.uniform(-1, w)  # some centred just past the border
        pile = int(rng.choice([1, 1, 1, 2, 3, 5]))
        # Most clear of both thresholds, some between them (only the counter sees those).
        height = float(rng.uniform(6.0, 12.0)) if rng.random() < 0.75 else float(rng.uniform(4.9, 5.6))
        for _ in range(pile):
            sy, sx = y + rng.normal(0, 0.8 if pile > 1 else 0), x + rng.normal(0, 0.8 if pile > 1 else 0)
            g = np.exp(-((ys - sy) ** 2 + (xs - sx) ** 2) / (2 * 0.9**2))
            logits = np.maximum(logits, -6.0 + height * g)
            density += g / (2 * np.pi * 0.9**2)
    off = rng.uniform(-0.5, 0.5, (2, h, w))
    return np.array(_short(np.concatenate([logits[None], off, density[None]]), 4), np.float32)


def _well_posed(out: np.ndarray, thresholds: list[float]) -> bool:
    """Rust decodes with f64 sigmoids, Python with float32: keep only outputs where the
    two find the same peaks in the same order, none of them near a threshold."""
    for t in thresholds:
        a, b = seeds.align.peaks(seeds.align.sigmoid(out[0]), t), seeds.align.peaks(_sigmoid64(out[0]), t)
        if len(a) != len(b) or not np.array_equal(a[:, :2], b[:, :2]) or len(np.unique(a[:, 2])) != len(a):
            return False
        if np.any(np.abs(_sigmoid64(out[0]) - t) < 1e-4):
            return False
    return True


def seed_points_cases(n: int = 30, seed: int = 3) -> list[dict]:
    """Detector outputs and the seeds Python reads off them: each peak counted by its
    density (`seed_points`) and, at the counter's lower threshold, by a seed counter's
    logits with a pile bias (`counted_points`)."""
    rng = np.random.default_rng(seed)
    cases = []
    while len(cases) < n:
        out = _detector_output(rng)
        threshold, counter_threshold = seeds.SEED_THRESHOLD, float(rng.choice([0.25, 0.3]))
        if not _well_posed(out, [threshold, counter_threshold]):
            continue
        det, rc, _ = seeds.candidates(out, np.zeros((2 * out.shape[1], 2 * out.shape[2], 3), np.uint8),
                                      lambda x: np.zeros((len(x), seeds.MAX_COUNT + 1)), counter_threshold)  # fmt: skip
        logits = np.array(_short(rng.normal(0, 2.0, (len(rc), seeds.MAX_COUNT + 1)), 3), np.float32)
        logits = logits.reshape(len(rc), seeds.MAX_COUNT + 1)
        pile_bias = float(rng.choice([0.0, 0.75, 1.25]))
        z = np.sort(logits.astype(np.float64) + np.r_[0, 0, [pile_bias] * (seeds.MAX_COUNT - 1)], 1)
        if len(z) and np.min(z[:, -1] - z[:, -2]) < 1e-3:
            continue  # f32 (Rust) and f64 (Python) sums could pick different counts
        cases.append({
            "output": _short(out, 4),
            "threshold": threshold,
            "seeds": seeds.seed_points(out, threshold).tolist(),
            "counter_threshold": counter_threshold,
            "logits": _short(logits, 3),
            "pile_bias": pile_bias,
            "counted_seeds": seeds.counted_points(out, det, rc, logits, pile_bias).tolist(),
        })  # fmt: skip
    return cases


def _inf_or(x: float | None):
    """A setting for the file: JSON has no infinities, so they are written as strings."""
    return x if x is None or np.isfinite(x) else ("inf" if x > 0 else "-inf")


def _policy_distances(rng: np.random.Generator, S: int, G: int, passes: int) -> np.ndarray:
    """Distances [passes x 2 x S x G] (seeding raft as aligned / turned) that the policy has
    to work on: each query's own grow raft a little nearer, in one orientation, than the
    others, every pass noisy; some grow rafts or seeding rafts never aligned (inf in every
    pass) and a few single answers lost (inf in one pass and orientation)."""
    base = rng.uniform(0.6, 1.0, (S, G))
    own = rng.permutation(G)[: min(S, G)]
    base[np.arange(len(own)), own] = rng.uniform(0.5, 0.8, len(own))
    turned = rng.random((S, G)) < 0.5
    d = base[None, None] + rng.normal(0, 0.2, (passes, 2, S, G))
    d[:, 1] += np.where(turned, 0.0, 0.4)[None]
    d[:, 0] += np.where(turned, 0.4, 0.0)[None]
    d = np.round(np.clip(d, 0.0, 2.0), 3)
    if rng.random() < 0.2:
        d[..., int(rng.integers(G))] = np.inf  # a grow raft not aligned
    if rng.random() < 0.1:
        d[:, :, int(rng.integers(S))] = np.inf  # a seeding raft not aligned
    if rng.random() < 0.2:
        lost = rng.random(d.shape) < 0.08
        d[lost] = np.inf
    return d.astype(np.float32)


def _replay_fingerprint(r: dict) -> tuple:
    best = [int(np.argmin(row)) if np.isfinite(row).any() else None for row in r["distance"]]
    return tuple(r["passes"]), tuple(r["floats"]), r["asked"].tobytes(), tuple(best)


def _policy_well_posed(d: np.ndarray, dims: list[int], alpha: float, contention: float | None) -> bool:
    """Both sides do the same f32 arithmetic, but keep only cases no threshold or tie is
    near: the same decisions with alpha and contention moved by 1e-3, and a clear best."""
    per_pass = list(d)
    r = replay_policy(per_pass, alpha, contention, dims)
    want = _replay_fingerprint(r)
    for da, dc in [(1e-3, 0), (-1e-3, 0), (0, 1e-3), (0, -1e-3)]:
        c = None if contention is None else contention + dc
        if _replay_fingerprint(replay_policy(per_pass, alpha + da, c, dims)) != want:
            return False
    srt = np.sort(r["distance"], axis=1)
    with np.errstate(invalid="ignore"):  # inf - inf: nobody answered
        gap = srt[:, 1] - srt[:, 0] if srt.shape[1] > 1 else np.full(len(srt), np.inf)
    return bool(np.all(np.isnan(gap) | (gap > 1e-3)))


def policy_cases(n: int = 30, seed: int = 4) -> list[dict]:
    """Per-pass distances of a few queries to a few candidates, an (alpha, contention)
    setting and what the Python replay (`evaluate.replay_policy`) decides per query: the
    passes asked and of whom, the floats sent, the best candidate and its running distance
    (None: nobody answered, no match)."""
    rng = np.random.default_rng(seed)
    alphas = [np.inf, -np.inf, 0.3, 0.3, 0.15, 0.15, 0.075]
    contentions = [None, None, np.inf, 0.3, 0.15, 0.05]
    cases = []
    while len(cases) < n:
        S, G = int(rng.integers(1, 5)), int(rng.choice([1, 2, 3, 3, 4, 4, 5, 5]))
        # Mostly short schedules (a small file); every fifth the paper's 10 + 10.
        p16, p128 = (10, 10) if len(cases) % 5 == 4 else (int(rng.integers(1, 5)), int(rng.integers(0, 4)))
        dims = [16] * p16 + [128] * p128
        alpha, contention = float(rng.choice(alphas)), contentions[int(rng.integers(len(contentions)))]
        d = _policy_distances(rng, S, G, len(dims))
        if not _policy_well_posed(d, dims, alpha, contention):
            continue
        r = replay_policy(list(d), alpha, contention, dims)
        queries = []
        for s in range(S):
            row = r["distance"][s]
            best = int(np.argmin(row)) if np.isfinite(row).any() else None
            queries.append({
                "passes": int(r["passes"][s]),
                "asked": [np.flatnonzero(a[s]).tolist() for a in r["asked"][: r["passes"][s]]],
                "floats": int(r["floats"][s]),
                "floats_per_candidate": float(r["floats"][s]) / G,
                "best": best,
                "distance": None if best is None else float(row[best]),
            })  # fmt: skip
        cases.append({
            "queries": S, "candidates": G, "passes_16": p16, "passes_128": p128,
            "alpha": _inf_or(alpha), "contention": _inf_or(contention),
            # [pass][as aligned, turned][query][candidate], null where no answer came
            "distances": [[[[None if not np.isfinite(x) else float(x) for x in q] for q in o] for o in p] for p in d],
            "decisions": queries,
        })  # fmt: skip
    return cases


def seedplant_cases(n: int = 20, seed: int = 5) -> list[dict]:
    """Seeds of a raft (u, v; some off the grid) and growth shares of four grow rafts:
    that raft's plants (as it lies or turned), others', flat and short ones; the seed
    pattern and the first grow raft's (or None), and every distance and reading
    (`seedplant`)."""
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        rows, cols = int(rng.integers(2, 7)), int(rng.integers(3, 10))
        k = 0 if not cases else int(rng.integers(1, 3 * rows * cols))  # the first raft: no seeds found
        seeds_uv = np.array(_short(rng.uniform(-0.3, 1.05, (k, 2)) * [cols, rows], 6)).reshape(-1, 2)
        cands = []
        for kind in rng.choice(["own", "turned", "other", "flat", "short"], 4):
            s = np.zeros((rows, cols, seedplant.SUB, seedplant.SUB))
            pts = seeds_uv if kind in ("own", "turned") else rng.uniform(0, 1, (k, 2)) * [cols, rows]
            if kind == "turned":
                pts = np.array([cols, rows]) - pts
            for u, v in pts:
                if 0 <= u < cols and 0 <= v < rows:
                    s[int(v), int(u), int(v % 1 * 5), int(u % 1 * 5)] += rng.uniform(0.3, 1)
            shares = np.clip(s.ravel() + rng.uniform(0, 0.05, s.size), 0, 1)
            if kind == "flat":
                shares = np.full(s.size, 0.25)
            if kind == "short":
                shares = shares[:-1]
            cands.append(_short(shares, 4))
        sp = seedplant.seed_pattern(seeds_uv, rows, cols)
        pps = [seedplant.plant_pattern(np.array(c), rows, cols) for c in cands]
        cases.append({
            "rows": rows, "cols": cols, "seeds": seeds_uv.tolist(), "shares": cands,
            "seed_pattern": None if sp is None else _short(sp, 6),
            "first_plant_pattern": None if pps[0] is None else _short(pps[0], 6),
            "distances": [None if sp is None or p is None else list(seedplant.distance(sp, p)) for p in pps],
        })  # fmt: skip
    return cases


def soil_contrast_cases(n: int = 8, seed: int = 6) -> list[dict]:
    """Normalized rafts of 20 px cells (raw BGR bytes as hex): soil of a random colour
    and grain, walls of another, round leaves of any hue on under a third of the cells;
    the soil-contrast mask's share per sub-patch (`seedplant.soil_contrast_mask`)."""
    import cv2

    rng = np.random.default_rng(seed)
    px, cases = 20, []
    for _ in range(n):
        rows, cols = int(rng.integers(2, 4)), int(rng.integers(2, 5))
        h, w = rows * px, cols * px
        soil, wall = rng.uniform(30, 200, 3), rng.uniform(10, 240, 3)
        img = soil + rng.normal(0, rng.uniform(2, 8), (h, w, 3))
        k = np.arange(h)[:, None] % px, np.arange(w)[None, :] % px
        band = (k[0] < 2) | (k[0] >= px - 2) | (k[1] < 2) | (k[1] >= px - 2)
        img[band] = wall + rng.normal(0, 3, (int(band.sum()), 3))
        img = np.clip(img, 0, 255).astype(np.uint8)
        for _ in range(int(rng.integers(0, rows * cols // 3 + 2))):
            leaf = tuple(int(c) for c in rng.uniform(0, 255, 3))
            centre = (int(rng.integers(3, w - 3)), int(rng.integers(3, h - 3)))
            cv2.circle(img, centre, int(rng.integers(1, 5)), leaf, -1)
        mask = seedplant.soil_contrast_mask(img, px)
        cases.append({"rows": rows, "cols": cols, "cell_px": px, "bgr_hex": img.tobytes().hex(),
                      "shares": _short(seedplant.mask_shares(mask, rows, cols), 6)})  # fmt: skip
    return cases


VECTORS = {
    "group_corners": group_corners_cases,
    "largest_raft": largest_raft_cases,
    "bench_guesses": bench_guesses_cases,
    "fit_grid": fit_grid_cases,
    "lens": lens_cases,
    "seed_points": seed_points_cases,
    "policy": policy_cases,
    "seedplant": seedplant_cases,
    "fused": fused_cases,
    "fused_weights": fused_weights_cases,
    "soil_contrast": soil_contrast_cases,
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT / "tests" / "vectors")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    for name, make in VECTORS.items():
        cases = make()
        (a.out / f"{name}.json").write_text(json.dumps({"algorithm": name, "made_by": "python -m nqr_train.vectors",
                                                        "cases": cases}, indent=None) + "\n")  # fmt: skip
        print(f"{name}: {len(cases)} cases")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
