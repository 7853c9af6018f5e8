//! Finding rafts: the box network's heatmaps decoded into corner peaks, the peaks
//! grouped into rafts (docs/models.md, "Corners to rafts"), and the corner orders.

use nalgebra::Point2;
use opencv::core::{Mat, Size};
use opencv::imgproc;
use opencv::prelude::*;

use super::{AlignConf, cv, run3, to_input};
use crate::camera::Lens;
use crate::models::Model;
use nqr_core::Result;
use nqr_core::health::median;

/// The keypoint networks' output stride: output pixel = STRIDE input pixels.
pub const STRIDE: f64 = 2.0;

/// A heatmap peak in network-input pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    pub x: f64,
    pub y: f64,
    pub score: f64,
}

fn sigmoid(x: f32) -> f64 {
    1.0 / (1.0 + (-f64::from(x)).exp())
}

/// One heatmap channel of a keypoint network's output `[C, h, w]` (logits, then the
/// x and y sub-pixel offsets at channels `heatmaps` and `heatmaps + 1`) -> its 3x3
/// local maxima above `threshold`, in input pixels, best first.
pub fn decode(
    out: &ndarray::ArrayView3<'_, f32>,
    channel: usize,
    heatmaps: usize,
    threshold: f64,
) -> Vec<Peak> {
    let (_, h, w) = out.dim();
    let heat = out.index_axis(ndarray::Axis(0), channel);
    let mut peaks = Vec::new();
    for i in 0..h {
        for j in 0..w {
            let s = heat[[i, j]];
            if sigmoid(s) <= threshold {
                continue;
            }
            let mut is_max = true;
            for di in i.saturating_sub(1)..=(i + 1).min(h - 1) {
                for dj in j.saturating_sub(1)..=(j + 1).min(w - 1) {
                    is_max &= heat[[di, dj]] <= s;
                }
            }
            if is_max {
                let ox = f64::from(out[[heatmaps, i, j]]);
                let oy = f64::from(out[[heatmaps + 1, i, j]]);
                peaks.push(Peak {
                    x: (j as f64 + ox) * STRIDE + 0.5 * (STRIDE - 1.0),
                    y: (i as f64 + oy) * STRIDE + 0.5 * (STRIDE - 1.0),
                    score: sigmoid(s),
                });
            }
        }
    }
    // Stable: ties keep row-major order, like the Python reference.
    peaks.sort_by(|a, b| b.score.total_cmp(&a.score));
    peaks
}

/// Four corners in any order -> top-left, top-right, bottom-right, bottom-left by image position.
pub fn image_order(c: &[Point2<f64>; 4]) -> [Point2<f64>; 4] {
    let by = |f: &dyn Fn(&Point2<f64>) -> f64, max: bool| {
        let mut best = 0;
        for k in 1..4 {
            let (a, b) = (f(&c[k]), f(&c[best]));
            if (max && a > b) || (!max && a < b) {
                best = k;
            }
        }
        c[best]
    };
    let sum = |p: &Point2<f64>| p.x + p.y;
    let diff = |p: &Point2<f64>| p.x - p.y;
    [
        by(&sum, false),
        by(&diff, true),
        by(&sum, true),
        by(&diff, false),
    ]
}

/// Image-ordered corners -> raft order: the long side is the raft's u axis, and a
/// portrait raft starts at its top-right corner so the frame keeps its handedness.
pub fn raft_order(c: &[Point2<f64>; 4]) -> [Point2<f64>; 4] {
    let [tl, tr, br, bl] = *c;
    if (tr - tl).norm() >= (bl - tl).norm() {
        [tl, tr, br, bl]
    } else {
        [tr, br, bl, tl]
    }
}

/// An image direction (x, y).
type Dir = (f64, f64);
/// Grouping from a corner: its type, the neighbour along the row and the direction to it,
/// the neighbour along the column and its direction, the opposite corner's type.
type Start = (usize, usize, Dir, usize, Dir, usize);
/// Completing a raft from one side: its two corner types, the side's direction, the
/// direction toward the raft, and the types of the two corners to add.
type Side = (usize, usize, Dir, Dir, usize, usize);

/// Corner peaks at least this sure group first, among themselves: weaker peaks inside a
/// raft (the junctions of dark cell walls look like a rim's corner) then neither block
/// its sides nor stand in for its far corners.
pub const STRONG_PEAK: f64 = 0.5;
/// A seeding image's raft: the largest quadrilateral of the best `ONE_RAFT_PEAKS` corner
/// peaks of each type, down to `ONE_RAFT_THRESHOLD` (below the box threshold: one faint
/// rim corner must not lose the raft).
pub const ONE_RAFT_PEAKS: usize = 6;
pub const ONE_RAFT_THRESHOLD: f64 = 0.1;

/// The largest quadrilateral of one peak of each type among the best `ONE_RAFT_PEAKS` of
/// each: the raft of an image that holds one, or None. The same rule as
/// `nqr_train.align.largest_raft`: corners in image order, opposite sides within
/// `aspect_tol` of each other, the shape within `aspect_tol` of the raft's aspect.
///
/// Dark cell walls meet like a raft's corners, so the box network also fires inside the
/// raft; those junctions can only span a smaller quadrilateral than the rim's corners.
pub fn largest_raft(
    corners: &[Vec<Peak>; 4],
    aspect: f64,
    aspect_tol: f64,
) -> Option<([Point2<f64>; 4], f64)> {
    let top = |k: usize| &corners[k][..corners[k].len().min(ONE_RAFT_PEAKS)];
    let mut best: Option<([Point2<f64>; 4], f64)> = None;
    let mut best_area = 0.0;
    for a in top(0) {
        for b in top(1) {
            for c in top(2) {
                for d in top(3) {
                    let q = [a, b, c, d].map(|p| Point2::new(p.x, p.y));
                    if !(q[1].x > q[0].x && q[2].x > q[3].x && q[3].y > q[0].y && q[2].y > q[1].y) {
                        continue;
                    }
                    let (t, r) = ((q[1] - q[0]).norm(), (q[2] - q[1]).norm());
                    let (bo, l) = ((q[2] - q[3]).norm(), (q[3] - q[0]).norm());
                    if t.min(r).min(bo).min(l) <= 0.0
                        || t.max(bo) > aspect_tol * t.min(bo)
                        || l.max(r) > aspect_tol * l.min(r)
                    {
                        continue;
                    }
                    let (w, h) = ((t + bo) / 2.0, (l + r) / 2.0);
                    let ratio = w.max(h) / w.min(h);
                    if !(aspect / aspect_tol <= ratio && ratio <= aspect * aspect_tol) {
                        continue;
                    }
                    let xy: f64 = (0..4).map(|i| q[i].x * q[(i + 1) % 4].y).sum();
                    let yx: f64 = (0..4).map(|i| q[i].y * q[(i + 1) % 4].x).sum();
                    let area = 0.5 * (xy - yx).abs();
                    if area > best_area {
                        best_area = area;
                        best = Some((q, (a.score + b.score + c.score + d.score) / 4.0));
                    }
                }
            }
        }
    }
    best
}

/// Corner peaks by type (TL, TR, BR, BL) -> rafts (image-ordered corners, score), best first.
///
/// The same rules as `nqr_train.align.group_corners` (docs/models.md, "Corners to
/// rafts"): neighbours along clear sides within 20°, four-corner groups first, then
/// parallelogram completion, both first among the peaks of at least `strong` (when
/// above 0) and then among all; then (with the image's typical `size` = (long, short))
/// two-corner sides; aspect within `aspect_tol`, sides at most `max_side`.
pub fn group_corners(
    corners: &[Vec<Peak>; 4],
    aspect: f64,
    aspect_tol: f64,
    max_side: f64,
    size: Option<(f64, f64)>,
    strong: f64,
) -> Vec<([Point2<f64>; 4], f64)> {
    let pt = |p: &Peak| Point2::new(p.x, p.y);
    let every: Vec<Peak> = corners.iter().flatten().copied().collect();
    let mut used: Vec<Vec<bool>> = corners.iter().map(|c| vec![false; c.len()]).collect();
    let clear = |p: Point2<f64>, q: Point2<f64>, floor: f64| {
        let d = q - p;
        let len2 = d.norm_squared();
        let len = len2.sqrt();
        !every.iter().filter(|e| e.score >= floor).any(|e| {
            let r = pt(e) - p;
            let t = r.dot(&d) / len2;
            let off = (r.x * -d.y + r.y * d.x).abs() / len;
            t > 0.15 && t < 0.85 && off < 0.15 * len
        })
    };
    let nearest = |used: &Vec<Vec<bool>>,
                   k: usize,
                   o: Point2<f64>,
                   along: (f64, f64),
                   floor: f64|
     -> Option<usize> {
        let mut best: Option<(usize, f64)> = None;
        for (n, p) in corners[k].iter().enumerate() {
            let d = pt(p) - o;
            let t = d.x * along.0 + d.y * along.1;
            let off = (d.x * -along.1 + d.y * along.0).abs();
            if !used[k][n]
                && p.score >= floor
                && t > 4.0
                && t <= max_side
                && off < 0.36 * t
                && best.is_none_or(|(_, bt)| t < bt)
            {
                best = Some((n, t));
            }
        }
        best.and_then(|(n, _)| clear(o, pt(&corners[k][n]), floor).then_some(n))
    };
    // Start type, neighbour along the row and its direction, along the column, opposite.
    const STARTS: [Start; 4] = [
        (0, 1, (1.0, 0.0), 3, (0.0, 1.0), 2),
        (1, 0, (-1.0, 0.0), 2, (0.0, 1.0), 3),
        (2, 3, (-1.0, 0.0), 1, (0.0, -1.0), 0),
        (3, 2, (1.0, 0.0), 0, (0.0, -1.0), 1),
    ];
    let by_score = |k: usize| {
        let mut idx: Vec<usize> = (0..corners[k].len()).collect();
        idx.sort_by(|&a, &b| corners[k][b].score.total_cmp(&corners[k][a].score));
        idx
    };
    let mut rafts = Vec::new();
    // Rafts with all four corners seen claim their corners first, sure corners before faint ones.
    let tiers = [(strong, true), (strong, false), (0.0, true), (0.0, false)];
    for &(floor, need_fourth) in &tiers[if strong > 0.0 { 0 } else { 2 }..] {
        for &(start, a, sa, b, sb, opp) in &STARTS {
            for n in by_score(start) {
                if used[start][n] || corners[start][n].score < floor {
                    continue;
                }
                let o = pt(&corners[start][n]);
                let (Some(i), Some(j)) = (
                    nearest(&used, a, o, sa, floor),
                    nearest(&used, b, o, sb, floor),
                ) else {
                    continue;
                };
                let (pa, pb) = (pt(&corners[a][i]), pt(&corners[b][j]));
                let guess = pa + (pb - o);
                let mut quad = [o; 4];
                quad[start] = o;
                quad[a] = pa;
                quad[b] = pb;
                quad[opp] = guess;
                let mut scores = vec![
                    corners[start][n].score,
                    corners[a][i].score,
                    corners[b][j].score,
                ];
                let reach = 0.25 * (pa - o).norm().min((pb - o).norm());
                let fourth = corners[opp]
                    .iter()
                    .enumerate()
                    .filter(|(m, _)| !used[opp][*m])
                    .map(|(m, p)| (m, (pt(p) - guess).norm()))
                    .min_by(|x, y| x.1.total_cmp(&y.1))
                    .filter(|(_, d)| *d <= reach)
                    .map(|(m, _)| m);
                if let Some(m) = fourth {
                    quad[opp] = pt(&corners[opp][m]);
                    scores.push(corners[opp][m].score);
                } else if need_fourth {
                    continue;
                }
                let w = ((quad[1] - quad[0]).norm() + (quad[2] - quad[3]).norm()) / 2.0;
                let h = ((quad[3] - quad[0]).norm() + (quad[2] - quad[1]).norm()) / 2.0;
                let r = w.max(h) / w.min(h).max(1e-6);
                if !(aspect / aspect_tol <= r && r <= aspect * aspect_tol) {
                    continue;
                }
                used[start][n] = true;
                used[a][i] = true;
                used[b][j] = true;
                if let Some(m) = fourth {
                    used[opp][m] = true;
                }
                let mean = scores.iter().sum::<f64>() / scores.len() as f64;
                rafts.push((quad, mean * scores.len() as f64 / 4.0));
            }
        }
    }
    if let Some((long, short)) = size {
        // First corner, second, direction along the side, toward the raft, the other two.
        const SIDES: [Side; 4] = [
            (0, 1, (1.0, 0.0), (0.0, 1.0), 3, 2),
            (3, 2, (1.0, 0.0), (0.0, -1.0), 0, 1),
            (0, 3, (0.0, 1.0), (1.0, 0.0), 1, 2),
            (1, 2, (0.0, 1.0), (-1.0, 0.0), 0, 3),
        ];
        for &(a, b, along, inward, oa, ob) in &SIDES {
            for n in by_score(a) {
                if used[a][n] {
                    continue;
                }
                let o = pt(&corners[a][n]);
                let Some(j) = nearest(&used, b, o, along, 0.0) else {
                    continue;
                };
                let pb = pt(&corners[b][j]);
                let d = pb - o;
                let len = d.norm();
                let other = if (len / short - 1.0).abs() <= 0.15 {
                    long
                } else if (len / long - 1.0).abs() <= 0.15 {
                    short
                } else {
                    continue;
                };
                let mut normal = nalgebra::Vector2::new(-d.y, d.x) / len;
                if normal.x * inward.0 + normal.y * inward.1 < 0.0 {
                    normal = -normal;
                }
                let mut quad = [o; 4];
                quad[a] = o;
                quad[b] = pb;
                quad[oa] = o + other * normal;
                quad[ob] = pb + other * normal;
                used[a][n] = true;
                used[b][j] = true;
                rafts.push((quad, (corners[a][n].score + corners[b][j].score) / 4.0));
            }
        }
    }
    rafts.sort_by(|x, y| y.1.total_cmp(&x.1));
    rafts
}

/// The box network's input size for an image (multiples of 8; halves round to even, as in Python).
pub fn box_input_size(width: i32, height: i32, scale: u32) -> (i32, i32) {
    let f = |v: i32| ((f64::from(v) / f64::from(scale) / 8.0).round_ties_even() as i32 * 8).max(8);
    (f(width), f(height))
}

/// One image's corner peaks -> its rafts (the same steps as `nqr_train.align.group_rafts`).
pub fn group_rafts(peaks: &[Vec<Peak>; 4], aspect: f64) -> Vec<([Point2<f64>; 4], f64)> {
    let groups = group_corners(peaks, aspect, 1.35, f64::INFINITY, None, 0.0);
    if groups.len() < 3 {
        return group_corners(peaks, aspect, 1.35, f64::INFINITY, None, STRONG_PEAK);
    }
    // Rafts of one image are about the same size: a group spanning two rafts is too long.
    // The median comes from grouping without STRONG_PEAK: on a bench, a raft whose corner
    // shared with its neighbour is faint would take the neighbour's sure one.
    let (mut short, mut long): (Vec<f64>, Vec<f64>) = groups
        .iter()
        .map(|(q, _)| {
            let (a, b) = ((q[1] - q[0]).norm(), (q[3] - q[0]).norm());
            (a.min(b), a.max(b))
        })
        .unzip();
    let (Some(short), Some(long)) = (median(&mut short), median(&mut long)) else {
        return groups; // not reached: three groups or more
    };
    group_corners(
        peaks,
        aspect,
        1.35,
        1.2 * long,
        Some((long, short)),
        STRONG_PEAK,
    )
}

/// The box network's output -> rafts (image-ordered corners in its input pixels, score),
/// best first. `one`: the image holds one raft (a seeding image): the
/// [`largest_raft`] of the peaks down to `ONE_RAFT_THRESHOLD` when there is one
/// (`nqr_train.align.rafts_from_box`).
pub fn rafts_from_box(
    out: &ndarray::ArrayView3<'_, f32>,
    conf: &AlignConf,
    aspect: f64,
    one: bool,
) -> Vec<([Point2<f64>; 4], f64)> {
    if one {
        let low = ONE_RAFT_THRESHOLD.min(conf.box_threshold);
        let peaks: [Vec<Peak>; 4] = std::array::from_fn(|k| decode(out, k, 4, low));
        if let Some(found) = largest_raft(&peaks, aspect, 1.35) {
            return vec![found];
        }
    }
    let peaks: [Vec<Peak>; 4] = std::array::from_fn(|k| decode(out, k, 4, conf.box_threshold));
    group_rafts(&peaks, aspect)
}

/// A bench's missing raft: its neighbours' spacing says where it lies, and its own faint
/// corner peaks (down to `GUESS_THRESHOLD`, within `GUESS_REACH` of its short side) where
/// exactly. A raft whose peaks were too faint or whose grouping failed is then found; its
/// grid fit decides whether it stands.
pub const GUESS_THRESHOLD: f64 = 0.05;
pub const GUESS_REACH: f64 = 0.3;
/// A guess's corners are partly inferred, so its grid must carry more of the proof: at
/// least this share of the grid's vertices agreeing (a detected raft needs `min_inliers`).
/// On adaptation farm 3102 the one guess that fitted a cell off had 0.54, the lowest
/// right one 0.71.
pub const GUESS_INLIERS: f64 = 0.65;

/// An image-ordered quadrilateral's mean top and left sides, as matrix columns.
fn axes(q: &[Point2<f64>; 4]) -> nalgebra::Matrix2<f64> {
    let top = ((q[1] - q[0]) + (q[2] - q[3])) / 2.0;
    let left = ((q[3] - q[0]) + (q[2] - q[1])) / 2.0;
    nalgebra::Matrix2::from_columns(&[top, left])
}

fn centre(q: &[Point2<f64>; 4]) -> nalgebra::Vector2<f64> {
    (q[0].coords + q[1].coords + q[2].coords + q[3].coords) / 4.0
}

/// A bench image's rafts and its corner peaks by type down to `GUESS_THRESHOLD` (best
/// first), in box-input pixels of an image `size` (w, h) -> image-ordered corners where
/// the bench's lattice leaves a hole, each corner moved onto the surest peak of its type
/// near it (`nqr_train.align.bench_guesses`). Holes only inside the rafts found: a
/// missing end row could lie on either side.
pub fn bench_guesses(
    peaks: &[Vec<Peak>; 4],
    size: (f64, f64),
    rafts: &[([Point2<f64>; 4], f64)],
    most: usize,
) -> Vec<[Point2<f64>; 4]> {
    let quads: Vec<[Point2<f64>; 4]> = rafts.iter().take(most).map(|(q, _)| *q).collect();
    if quads.len() < 2 || quads.len() >= most {
        return vec![];
    }
    let centres: Vec<_> = quads.iter().map(centre).collect();
    // Steps to a neighbour along the top side [0] and along the left side [1].
    let mut steps: [Vec<nalgebra::Vector2<f64>>; 2] = [vec![], vec![]];
    for (i, q) in quads.iter().enumerate() {
        let a = axes(q);
        let Some(inv) = a.try_inverse().filter(|_| a.determinant().abs() >= 1e-9) else {
            continue;
        };
        for c in &centres {
            let d = c - centres[i];
            let st = inv * d;
            for k in 0..2 {
                if st[1 - k].abs() < 0.25 && (1.0..=1.6).contains(&st[k].abs()) {
                    steps[k].push(d * st[k].signum());
                }
            }
        }
    }
    let med = |v: &[nalgebra::Vector2<f64>]| {
        let mut x: Vec<f64> = v.iter().map(|s| s.x).collect();
        let mut y: Vec<f64> = v.iter().map(|s| s.y).collect();
        Some(nalgebra::Vector2::new(median(&mut x)?, median(&mut y)?))
    };
    let mut found: Vec<_> = steps.iter().filter_map(|s| med(s)).collect();
    match found.len() {
        0 => return vec![],
        // One line of rafts: nothing is known across it.
        1 => found.push(nalgebra::Vector2::new(-found[0].y, found[0].x) * 1e3),
        _ => {}
    }
    let b = nalgebra::Matrix2::from_columns(&[found[0], found[1]]);
    let Some(b_inv) = b.try_inverse().filter(|_| b.determinant().abs() >= 1e-9) else {
        return vec![];
    };
    let mut taken = std::collections::HashSet::new();
    let (mut lo, mut hi) = ([i64::MAX; 2], [i64::MIN; 2]);
    for c in &centres {
        let k = b_inv * (c - centres[0]);
        let r = k.map(f64::round);
        if (k - r).abs().max() < 0.25 {
            let idx = [r.x as i64, r.y as i64];
            for a in 0..2 {
                lo[a] = lo[a].min(idx[a]);
                hi[a] = hi[a].max(idx[a]);
            }
            taken.insert(idx);
        }
    }
    // In floats: a near-degenerate lattice can put rafts at indices whose span overflows.
    let side = |k: usize| hi[k] as f64 - lo[k] as f64 + 1.0;
    let span = side(0) * side(1);
    if taken.len() < 2 || span > most as f64 {
        return vec![];
    }
    let (w, h) = size;
    let step = found[0].norm();
    let mut guesses = vec![];
    for a in lo[0]..=hi[0] {
        for bb in lo[1]..=hi[1] {
            let p = centres[0] + b * nalgebra::Vector2::new(a as f64, bb as f64);
            let dist = |c: &nalgebra::Vector2<f64>| (c - p).norm();
            if taken.contains(&[a, bb]) || centres.iter().any(|c| dist(c) < 0.5 * step) {
                continue;
            }
            // The nearest raft, first of equals as in Python's argmin.
            let mut n = 0;
            for (m, c) in centres.iter().enumerate() {
                if dist(c) < dist(&centres[n]) {
                    n = m;
                }
            }
            let q = quads[n].map(|c| c + (p - centres[n]));
            if q.iter()
                .any(|c| c.x < 0.0 || c.y < 0.0 || c.x > w - 1.0 || c.y > h - 1.0)
            {
                continue;
            }
            let reach = GUESS_REACH * (q[1] - q[0]).norm().min((q[3] - q[0]).norm());
            // Peaks are best first: the first within reach is the surest.
            let moved: [Option<Point2<f64>>; 4] = std::array::from_fn(|k| {
                peaks[k]
                    .iter()
                    .map(|pk| Point2::new(pk.x, pk.y))
                    .find(|pk| (pk - q[k]).norm() <= reach)
            });
            let shifts: Vec<_> = (0..4).filter_map(|k| moved[k].map(|m| m - q[k])).collect();
            if shifts.len() < 2 {
                continue;
            }
            let shift = shifts.iter().sum::<nalgebra::Vector2<f64>>() / shifts.len() as f64;
            guesses.push(std::array::from_fn(|k| moved[k].unwrap_or(q[k] + shift)));
        }
    }
    guesses
}

/// An image's rafts (image-ordered corners in undistorted pixels, score), best first, and
/// on a bench the lattice's holes ([`bench_guesses`]), which stand only if their grid fits.
#[derive(Debug, Clone, Default)]
pub struct Found {
    pub rafts: Vec<([Point2<f64>; 4], f64)>,
    pub guesses: Vec<[Point2<f64>; 4]>,
}

/// Raw image -> its rafts, at most `most` (1: a seeding image, [`rafts_from_box`]).
pub fn detect_rafts(
    img: &Mat,
    lens: &mut Lens,
    box_model: &mut Model,
    conf: &AlignConf,
    aspect: f64,
    most: usize,
) -> Result<Found> {
    let und = lens.undistort(img)?;
    detect_in_undistorted(&und, box_model, conf, aspect, most)
}

/// [`detect_rafts`] on an image already undistorted (the pipeline times the two apart).
pub fn detect_in_undistorted(
    und: &Mat,
    box_model: &mut Model,
    conf: &AlignConf,
    aspect: f64,
    most: usize,
) -> Result<Found> {
    let (iw, ih) = box_input_size(und.cols(), und.rows(), conf.box_scale);
    let mut small = Mat::default();
    imgproc::resize(
        und,
        &mut small,
        Size::new(iw, ih),
        0.0,
        0.0,
        imgproc::INTER_AREA,
    )
    .map_err(cv)?;
    let (sx, sy) = (
        f64::from(und.cols()) / f64::from(iw),
        f64::from(und.rows()) / f64::from(ih),
    );
    let out = run3(box_model, &to_input(&small)?)?;
    let mut rafts = rafts_from_box(&out.view(), conf, aspect, most == 1);
    rafts.truncate(most);
    // Only a bench with a hole needs the faint peaks (most benches are full).
    let guesses = if (2..most).contains(&rafts.len()) {
        let faint: [Vec<Peak>; 4] =
            std::array::from_fn(|k| decode(&out.view(), k, 4, GUESS_THRESHOLD));
        let (_, oh, ow) = out.dim();
        let size = (ow as f64 * STRIDE, oh as f64 * STRIDE);
        bench_guesses(&faint, size, &rafts, most)
    } else {
        vec![]
    };
    let to_und = |p: Point2<f64>| Point2::new(p.x * sx + 0.5 * sx - 0.5, p.y * sy + 0.5 * sy - 0.5);
    Ok(Found {
        rafts: rafts.into_iter().map(|(q, s)| (q.map(to_und), s)).collect(),
        guesses: guesses.into_iter().map(|q| q.map(to_und)).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn peaks(pts: &[[f64; 2]]) -> Vec<Peak> {
        pts.iter()
            .map(|p| Peak {
                x: p[0],
                y: p[1],
                score: 0.9,
            })
            .collect()
    }

    fn bench() -> Vec<[[f64; 2]; 4]> {
        let mut rafts = vec![];
        for row in 0..2 {
            for col in 0..5 {
                let (x0, y0) = (20.0 + 60.0 * f64::from(col), 10.0 + 80.0 * f64::from(row));
                rafts.push([
                    [x0, y0],
                    [x0 + 42.0, y0 + 1.0],
                    [x0 + 43.0, y0 + 61.0],
                    [x0 + 1.0, y0 + 60.0],
                ]);
            }
        }
        rafts
    }

    fn by_type(rafts: &[[[f64; 2]; 4]]) -> [Vec<Peak>; 4] {
        std::array::from_fn(|k| peaks(&rafts.iter().map(|r| r[k]).collect::<Vec<_>>()))
    }

    fn closest(groups: &[([Point2<f64>; 4], f64)], r: &[[f64; 2]; 4]) -> f64 {
        groups
            .iter()
            .map(|(g, _)| {
                (0..4)
                    .map(|k| (g[k] - Point2::new(r[k][0], r[k][1])).norm())
                    .fold(0.0, f64::max)
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn a_bench_groups_despite_a_missing_corner_and_a_spurious_one() {
        let rafts = bench();
        let mut c = by_type(&rafts);
        c[2].remove(0); // raft 0 lost its bottom-right corner
        c[0].push(Peak {
            x: 200.0,
            y: 150.0,
            score: 0.5,
        });
        let groups = group_corners(&c, 12.75 / 8.75, 1.35, f64::INFINITY, None, STRONG_PEAK);
        assert_eq!(groups.len(), 10);
        for r in &rafts {
            assert!(closest(&groups, r) < 4.0);
        }
    }

    #[test]
    fn faint_corners_inside_a_raft_neither_block_nor_replace_its_sure_corners() {
        let raft = [[0.0, 0.0], [120.0, 0.0], [120.0, 80.0], [0.0, 80.0]];
        let mut c: [Vec<Peak>; 4] = std::array::from_fn(|k| {
            vec![Peak {
                x: raft[k][0],
                y: raft[k][1],
                score: 0.8,
            }]
        });
        // Dark cell walls: junctions inside the raft look like the rim's corners, fainter.
        c[1].push(Peak {
            x: 50.0,
            y: 3.0,
            score: 0.3,
        });
        c[2].push(Peak {
            x: 50.0,
            y: 78.0,
            score: 0.35,
        });
        let groups = group_corners(&c, 12.75 / 8.75, 1.35, f64::INFINITY, None, STRONG_PEAK);
        assert!(closest(&groups[..1], &raft) < 1e-9);
    }

    /// A black-walled seeding raft as the box network saw it (heldout farm 3102, S00):
    /// the rim's corners and, inside, wall junctions of every type, some surer than a
    /// rim corner.
    fn dark_walled_raft() -> ([[f64; 2]; 4], [Vec<Peak>; 4]) {
        let rim = [[71.2, 44.2], [356.7, 56.9], [346.9, 261.8], [57.7, 240.3]];
        let p = |x, y, score| Peak { x, y, score };
        let c = [
            vec![
                p(71.2, 44.2, 0.77),
                p(324.1, 111.8, 0.73),
                p(302.0, 88.3, 0.66),
                p(228.1, 175.8, 0.64),
                p(140.0, 147.7, 0.52),
            ],
            vec![
                p(356.7, 56.9, 0.85),
                p(203.0, 152.1, 0.59),
                p(299.1, 64.7, 0.58),
            ],
            vec![p(346.9, 261.8, 0.46), p(226.5, 149.0, 0.21)],
            vec![p(57.7, 240.3, 0.74), p(246.7, 243.8, 0.19)],
        ];
        (rim, c)
    }

    #[test]
    fn a_lone_raft_is_its_rim_not_the_junctions_of_its_walls() {
        let (rim, c) = dark_walled_raft();
        let aspect = 12.75 / 8.75;
        // The bench grouping takes a wall junction for the top-right corner...
        let grouped = group_rafts(&c, aspect);
        assert!(closest(&grouped[..1], &rim) > 20.0);
        // ...the largest quadrilateral is the rim.
        let (q, score) = largest_raft(&c, aspect, 1.35).unwrap();
        assert!(closest(&[(q, score)], &rim) < 1e-9);
        assert!((score - (0.77 + 0.85 + 0.46 + 0.74) / 4.0).abs() < 1e-12);
    }

    #[test]
    fn a_lone_raft_needs_a_peak_of_every_type_and_the_raft_shape() {
        let (_, mut c) = dark_walled_raft();
        let aspect = 12.75 / 8.75;
        let mut square = c.clone();
        square[3].clear();
        assert!(largest_raft(&square, aspect, 1.35).is_none());
        // A square raft is not of this aspect: nothing, and the grouping decides.
        c.iter_mut().for_each(|t| t.truncate(1));
        assert!(largest_raft(&c, 1.0, 1.05).is_none());
        assert!(largest_raft(&c, aspect, 1.35).is_some());
    }

    #[test]
    fn touching_rafts_group_when_one_lost_a_shared_corner() {
        let left = [[0.0, 0.0], [42.0, 0.0], [42.0, 61.0], [0.0, 61.0]];
        let right = left.map(|p| [p[0] + 42.5, p[1]]);
        let mut c = by_type(&[left, right]);
        c[0].truncate(1); // the right raft lost its top-left corner
        let groups = group_corners(&c, 12.75 / 8.75, 1.35, f64::INFINITY, None, STRONG_PEAK);
        assert_eq!(groups.len(), 2);
        assert!(closest(&groups, &left) < 1.0 && closest(&groups, &right) < 1.0);
    }

    #[test]
    fn two_corner_sides_complete_with_the_image_raft_size() {
        let rafts = bench();
        let mut c = by_type(&rafts[..1]);
        c[0].clear();
        c[1].clear(); // only the bottom side of one raft is seen
        let groups = group_corners(
            &c,
            12.75 / 8.75,
            1.35,
            f64::INFINITY,
            Some((60.0, 42.0)),
            STRONG_PEAK,
        );
        assert_eq!(groups.len(), 1);
        assert!(closest(&groups, &rafts[0]) < 2.5);
    }

    #[test]
    fn orders_keep_handedness() {
        let p = |x, y| Point2::new(x, y);
        let portrait = [p(80.0, 120.0), p(0.0, 0.0), p(80.0, 0.0), p(0.0, 120.0)];
        let img = image_order(&portrait);
        assert_eq!(
            img,
            [p(0.0, 0.0), p(80.0, 0.0), p(80.0, 120.0), p(0.0, 120.0)]
        );
        assert_eq!(raft_order(&img)[..2], [p(80.0, 0.0), p(80.0, 120.0)]);
    }

    /// A box output [6, 120, 160] with a peak of `score` at each given corner (type, x, y).
    fn box_output(corners: &[(usize, f64, f64, f32)]) -> ndarray::Array3<f32> {
        let mut out = ndarray::Array3::<f32>::from_elem((6, 120, 160), -8.0);
        for &(k, x, y, score) in corners {
            let (u, v) = ((x - 0.5) / STRIDE, (y - 0.5) / STRIDE);
            let (j, i) = (u.floor() as usize, v.floor() as usize);
            out[[k, i, j]] = (score / (1.0 - score)).ln();
            out[[4, i, j]] = (u - j as f64) as f32;
            out[[5, i, j]] = (v - i as f64) as f32;
        }
        out
    }

    #[test]
    fn a_bench_hole_is_guessed_onto_its_faint_corners() {
        // Hand-placed rafts: the lattice is not exact.
        let rafts: Vec<[[f64; 2]; 4]> = bench()
            .into_iter()
            .enumerate()
            .map(|(n, r)| r.map(|p| [p[0] + (n % 3) as f64, p[1] + (n % 2) as f64 * 1.5]))
            .collect();
        let faint = 7; // second row, third raft
        let mut peaks = vec![];
        for (n, r) in rafts.iter().enumerate() {
            for (k, p) in r.iter().enumerate() {
                peaks.push((k, p[0], p[1], if n == faint { 0.12 } else { 0.9 }));
            }
        }
        // A wall junction inside the hole, fainter than its corner.
        peaks.push((0, rafts[faint][0][0] + 6.0, rafts[faint][0][1] + 5.0, 0.08));
        let found: Vec<_> = rafts
            .iter()
            .enumerate()
            .filter(|(n, _)| *n != faint)
            .map(|(_, r)| (r.map(|p| Point2::new(p[0], p[1])), 0.9))
            .collect();
        // Through the box output, as detect_in_undistorted decodes it.
        let guess = |peaks: &[(usize, f64, f64, f32)], rafts: &[([Point2<f64>; 4], f64)], most| {
            let out = box_output(peaks);
            let faint = std::array::from_fn(|k| decode(&out.view(), k, 4, GUESS_THRESHOLD));
            bench_guesses(&faint, (320.0, 240.0), rafts, most)
        };
        let guesses = guess(&peaks, &found, 10);
        assert_eq!(guesses.len(), 1);
        assert!(closest(&[(guesses[0], 0.0)], &rafts[faint]) < 0.1);
        // An empty slot (a sparse bench) has no corners to move onto: no guess.
        let bare: Vec<_> = peaks.iter().copied().filter(|p| p.3 > 0.5).collect();
        assert!(guess(&bare, &found, 10).is_empty());
        // A missing end column could lie on either side: no guess outside the rafts found.
        let inner: Vec<_> = found
            .iter()
            .copied()
            .filter(|(q, _)| q[0].x > 25.0)
            .collect();
        assert_eq!(inner.len(), 7);
        assert_eq!(guess(&peaks, &inner, 10).len(), 1);
        // A full bench needs no guess.
        assert!(guess(&peaks, &found, 9).is_empty());
    }

    #[test]
    fn decode_finds_peaks_with_their_offsets() {
        let mut out = ndarray::Array3::<f32>::from_elem((3, 8, 10), -8.0);
        out[[0, 2, 3]] = 3.0;
        out[[1, 2, 3]] = 0.25;
        out[[2, 2, 3]] = -0.5;
        out[[0, 6, 8]] = 1.0;
        let p = decode(&out.view(), 0, 1, 0.3);
        assert_eq!(p.len(), 2);
        assert!(
            (p[0].x - (3.25 * 2.0 + 0.5)).abs() < 1e-9 && (p[0].y - (1.5 * 2.0 + 0.5)).abs() < 1e-9
        );
        assert!(p[0].score > p[1].score);
    }
}
