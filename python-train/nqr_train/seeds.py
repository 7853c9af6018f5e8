"""Reading seeds off the seed detector's output, the same rules as nqr-seeder's growth.rs.

The detector (`seeds.onnx`) gives a seed heatmap, sub-pixel offsets and a density
channel at half resolution. Its peaks are seeds, but seeds that landed on one another
(most of them in the hole) give one peak, so each peak is counted:

- by the density of the output pixels it owns (`seeds_per_peak`), or
- by the seed counter (`seed_count.onnx`, when the models have one): a small network
  that looks at a crop of the raft and of the detector's maps around every candidate
  peak and says how many seeds it stands for, 0 to `MAX_COUNT`
  (`counted_seed_points`). The density's sum undercounts piles (a peak over two seeds
  summed to 1.6 on average, docs/results.md), and a count of 0 lets the candidates
  come from a lower threshold: dark seeds in the dark hole give faint peaks.

A peak standing for k > 1 seeds gives k points (`place`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import align

SEED_THRESHOLD = 0.4  # seed peaks without a counter; as nqr-seeder growth (chosen on farms 1002 and 1003)
CROP = 24  # seed counter input: input pixels a side, centred on the candidate peak's output pixel
MAX_COUNT = 4  # the counter's classes are 0..MAX_COUNT seeds


def owners(rc: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The peak each output pixel within 2 of one belongs to (the nearest; ties to the
    first peak), -1 elsewhere. A nearer peak is always within 2 too."""
    h, w = shape
    best = np.full((h, w), np.inf)
    owner = np.full((h, w), -1)
    for n, (i, j) in enumerate(np.asarray(rc, int)):
        i0, i1, j0, j1 = max(i - 2, 0), min(i + 3, h), max(j - 2, 0), min(j + 3, w)
        ys, xs = np.mgrid[i0:i1, j0:j1]
        d = (ys - i) ** 2 + (xs - j) ** 2
        nearer = d < best[i0:i1, j0:j1]  # strict: ties stay with the first peak
        best[i0:i1, j0:j1][nearer] = d[nearer]
        owner[i0:i1, j0:j1][nearer] = n
    return owner


def seeds_per_peak(out: np.ndarray, rc: np.ndarray, max_per_peak: int = 8) -> np.ndarray:
    """Seeds each peak stands for, from the density channel (3) when the detector has one:
    the density of the pixels the peak owns (`owners`), as nqr-seeder growth counts
    them; 1 each without it."""
    if out.shape[0] <= 3 or len(rc) == 0:
        return np.ones(len(rc), int)
    return _count(out, rc, owners(rc, out.shape[1:]), max_per_peak)


def _count(out: np.ndarray, rc: np.ndarray, owner: np.ndarray, max_per_peak: int = 8) -> np.ndarray:
    near = owner >= 0
    counts = np.bincount(owner[near], weights=np.maximum(out[3][near], 0), minlength=len(rc))
    return np.clip(np.round(counts), 1, max_per_peak).astype(int)


def place(out: np.ndarray, det: np.ndarray, rc: np.ndarray, owner: np.ndarray, counts: np.ndarray,
          iters: int = 10) -> np.ndarray:  # fmt: skip
    """Seed points [N x 2] (x, y, input pixels) of peaks `det` counted `counts` (0: none).

    A peak standing for k > 1 seeds gives k points: weighted k-means of the density
    over the pixels it owns, started at the peak and its k - 1 heaviest other pixels.
    Seeds piled in the hole spread over ~2 px each way; k copies of the peak put the
    outer ones past the match tolerance."""
    pts_out = [np.zeros((0, 2))]
    for n, k in enumerate(counts):
        if k <= 1:
            pts_out.append(det[n : n + k])
            continue
        ys, xs = np.nonzero(owner == n)
        wgt = np.maximum(out[3][ys, xs], 0.0).astype(np.float64) + 1e-6
        pts = align.to_input(np.stack([xs, ys], 1).astype(np.float64))
        others = (ys != rc[n, 0]) | (xs != rc[n, 1])
        order = np.nonzero(others)[0][np.argsort(-wgt[others], kind="stable")]
        picked = pts[order[: k - 1]]
        # a peak at the border may own fewer pixels than it has seeds: the rest stay on it
        centres = np.vstack([det[n], picked, np.repeat(det[n : n + 1], k - 1 - len(picked), 0)])
        for _ in range(iters):
            near = np.linalg.norm(pts[:, None] - centres[None], axis=2).argmin(1)  # ties: first centre
            for q in range(len(centres)):
                sel = near == q
                if sel.any():
                    centres[q] = (pts[sel] * wgt[sel, None]).sum(0) / wgt[sel].sum()
        pts_out.append(centres)
    return np.vstack(pts_out)


def seed_points(out: np.ndarray, threshold: float = SEED_THRESHOLD, iters: int = 10) -> np.ndarray:
    """The seed detector's output [C x h x w] -> seeds [N x 2] (x, y), input pixels,
    each peak counted by its density (`seeds_per_peak`). Same rule as nqr-seeder's
    `seed_points`."""
    det, rc = align.decode(out, 0, 1, threshold)
    det = det[:, :2]
    if out.shape[0] <= 3 or len(rc) == 0:  # one point per peak (`seeds_per_peak`)
        return det
    owner = owners(rc, out.shape[1:])
    return place(out, det, rc, owner, _count(out, rc, owner), iters)


def crops(raft: np.ndarray, out: np.ndarray, rc: np.ndarray) -> np.ndarray:
    """The seed counter's input at peaks `rc` (output rows, cols): [N x CROP x CROP x 5]
    float32, BGR 0..255 (edge pixels repeated past the raft), then the detector's seed
    probability and density at each input pixel's output pixel (0 past the raft).

    The crop of output pixel (i, j) spans input rows 2i - 11 .. 2i + 12 (and the same
    columns): centred on the output pixel's centre, 2i + 0.5."""
    rc = np.asarray(rc, int).reshape(-1, 2)
    H, W = raft.shape[:2]
    off = np.arange(CROP) - (CROP // 2 - 1)
    ys, xs = 2 * rc[:, :1] + off, 2 * rc[:, 1:] + off  # [N x CROP]
    yc, xc = np.clip(ys, 0, H - 1), np.clip(xs, 0, W - 1)
    image = raft[yc[:, :, None], xc[:, None, :]].astype(np.float32)
    inside = (((ys >= 0) & (ys < H))[:, :, None] & ((xs >= 0) & (xs < W))[:, None, :]).astype(np.float32)
    maps = np.stack([align.sigmoid(out[0]), out[3]], -1)[yc[:, :, None] // 2, xc[:, None, :] // 2]
    return np.concatenate([image, maps * inside[..., None]], -1)


def true_counts(owner: np.ndarray, true_px: np.ndarray, peaks: int) -> np.ndarray:
    """Seeds each peak stands for by the truth: the true seeds (input pixels) whose
    output pixel it owns, at most MAX_COUNT. The seed counter's training target."""
    h, w = owner.shape
    to = align.to_output(np.asarray(true_px, np.float64).reshape(-1, 2))
    i = np.clip(np.round(to[:, 1]).astype(int), 0, h - 1)
    j = np.clip(np.round(to[:, 0]).astype(int), 0, w - 1)
    own = owner[i, j]
    return np.minimum(np.bincount(own[own >= 0], minlength=peaks), MAX_COUNT)


def most_likely(logits: np.ndarray, pile_bias: float = 0.0) -> np.ndarray:
    """Each peak's count from the counter's logits [N x MAX_COUNT + 1]: the most likely,
    ties to the smaller, after adding `pile_bias` to the logits of 2 seeds and more.

    The plain argmax gets most peaks right but undercounts piles far more often than it
    overcounts single seeds (docs/results.md), so recall lags precision; a positive bias
    is the counter's operating point, chosen on farms apart from the evaluation ones."""
    z = np.array(logits, np.float64, copy=True).reshape(len(logits), -1)
    z[:, 2:] += pile_bias
    return z.argmax(1)


def candidates(out: np.ndarray, raft: np.ndarray, counter: Callable[[np.ndarray], np.ndarray],
               threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The counter's candidate peaks (at `threshold`): points [N x 2] (x, y, input pixels),
    output pixels [N x 2] (row, col) and the counter's logits [N x MAX_COUNT + 1]."""
    det, rc = align.decode(out, 0, 1, threshold)
    if len(rc) == 0:
        return det[:, :2], rc, np.zeros((0, MAX_COUNT + 1))
    return det[:, :2], rc, np.asarray(counter(crops(raft, out, rc)))


def counted_points(out: np.ndarray, det: np.ndarray, rc: np.ndarray, logits: np.ndarray, pile_bias: float = 0.0,
                   iters: int = 10) -> np.ndarray:  # fmt: skip
    """Seeds [N x 2] (x, y, input pixels) of `candidates`, each counted by `most_likely`."""
    if len(rc) == 0:
        return det
    return place(out, det, rc, owners(rc, out.shape[1:]), most_likely(logits, pile_bias), iters)


def counted_seed_points(out: np.ndarray, raft: np.ndarray, counter: Callable[[np.ndarray], np.ndarray],
                        threshold: float, pile_bias: float = 0.0, iters: int = 10) -> np.ndarray:  # fmt: skip
    """Seeds [N x 2] (x, y, input pixels) of a normalized seeding raft from the detector's
    output, every candidate peak (at `threshold`, the counter's) counted by `counter`
    (crops -> logits [N x MAX_COUNT + 1], `most_likely` with `pile_bias`).
    Same rule as nqr-seeder's `SeedDetector::points`."""
    return counted_points(out, *candidates(out, raft, counter, threshold), pile_bias, iters)
