//! Reading seeds off the seed detector's output; `nqr_train.seeds` is the same in Python.
//!
//! The detector (`seeds.onnx`) gives a seed heatmap, sub-pixel offsets and a density
//! channel at half resolution. Seeds that landed on one another (most in the hole)
//! give one peak, so each peak is counted: by the density of the output pixels it owns,
//! or, when the models have one, by the seed counter (`seed_count.onnx`), a small
//! network that looks at a crop of the raft and of the detector's maps around every
//! candidate peak and says how many seeds it stands for, 0 to 4. The density's sum
//! undercounts piles, and a count of 0 lets candidates come from a lower threshold
//! (dark seeds in the dark hole give faint peaks).

use crate::align::{self, Peak};
use crate::models::{Manifest, Model};
use crate::{camera, runtime};
use ndarray::{Array4, ArrayView2, ArrayView3, Axis};
use nqr_core::RaftGrid;
use opencv::core::Mat;

/// Peaks without a counter. Chosen on farms 1002 and 1003: against 0.5, recall
/// +0.5 / +1.7, precision -0.5 / -1.1.
pub const SEED_THRESHOLD: f64 = 0.4;
/// At most this many seeds counted at one peak by its density.
const MAX_PER_PEAK: u32 = 8;
/// The seed counter's crop: input pixels a side, centred on the candidate's output pixel.
const CROP: usize = 24;
const COUNTER_FILE: &str = "seed_count.onnx";

/// Seed positions (u, v) in cells, raft frame.
pub type Seeds = Vec<(f64, f64)>;

/// The seed detector, with the seed counter when the models have one.
pub struct SeedDetector {
    net: Model,
    /// The counter, its candidate threshold and its pile bias (`most_likely`).
    counter: Option<(Model, f64, f32)>,
    /// Pixels per cell of the normalized seeding raft the detector reads.
    pub cell_px: u32,
}

impl SeedDetector {
    pub fn open(
        rt: &runtime::Runtime,
        manifest: &Manifest,
        threads: usize,
    ) -> anyhow::Result<Self> {
        let net = Model::open(rt, manifest, "seeds.onnx", "image", "heatmaps", threads)?;
        let cell_px = manifest
            .entry("seeds.onnx")?
            .meta_u64("cell_px")
            .unwrap_or(64) as u32;
        let counter = match Self::counter_threshold(manifest)? {
            Some(t) => Some((
                Model::open(rt, manifest, COUNTER_FILE, "crops", "counts", threads)?,
                t,
                Self::pile_bias(manifest)?,
            )),
            None => None,
        };
        Ok(Self {
            net,
            counter,
            cell_px,
        })
    }

    /// The seed counter's candidate threshold, or None when the models have no counter.
    pub fn counter_threshold(manifest: &Manifest) -> anyhow::Result<Option<f64>> {
        let Ok(e) = manifest.entry(COUNTER_FILE) else {
            return Ok(None);
        };
        let t = e.meta.get("candidate_threshold").and_then(|v| v.as_f64());
        match t {
            Some(t) if (0.0..1.0).contains(&t) => Ok(Some(t)),
            _ => anyhow::bail!(
                "{}: {COUNTER_FILE} needs a candidate_threshold in 0..1",
                manifest.dir.join("manifest.json").display()
            ),
        }
    }

    /// The seed counter's pile bias (0 when the manifest gives none): added to the logits
    /// of two seeds and more before the most likely count is taken.
    pub fn pile_bias(manifest: &Manifest) -> anyhow::Result<f32> {
        let Some(v) = manifest.entry(COUNTER_FILE)?.meta.get("pile_bias") else {
            return Ok(0.0);
        };
        match v.as_f64() {
            Some(b) if b.is_finite() && b.abs() <= 10.0 => Ok(b as f32),
            _ => anyhow::bail!(
                "{}: {COUNTER_FILE} has a pile_bias of {v}; it must be a number in -10..10",
                manifest.dir.join("manifest.json").display()
            ),
        }
    }

    /// Seeds (x, y, input pixels) of a normalized seeding raft.
    pub fn points(&mut self, raft: &Mat) -> anyhow::Result<Vec<(f64, f64)>> {
        let input = align::to_input(raft)?;
        let heat = self.net.run(input.view().into_dyn())?;
        let heat = heat
            .index_axis_move(Axis(0), 0)
            .into_dimensionality::<ndarray::Ix3>()?;
        let Some((counter, threshold, pile_bias)) = &mut self.counter else {
            return Ok(seed_points(&heat.view(), SEED_THRESHOLD));
        };
        let image = input.index_axis(Axis(0), 0);
        let peaks = align::decode(&heat.view(), 0, 1, *threshold);
        if peaks.is_empty() {
            return Ok(Vec::new());
        }
        if heat.shape()[0] <= 3 {
            anyhow::bail!(
                "{COUNTER_FILE} reads the seed detector's density channel; seeds.onnx has none"
            );
        }
        let at: Vec<(i64, i64)> = peaks.iter().map(output_pixel).collect();
        let logits = counter.run(crops(&image, &heat.view(), &at).view().into_dyn())?;
        let logits = logits.into_dimensionality::<ndarray::Ix2>()?;
        Ok(counted_points(
            &heat.view(),
            &peaks,
            &logits.view(),
            *pile_bias,
        ))
    }

    /// The seeding raft of an image and its seeds (u, v) in the raft frame of that reading.
    pub fn detect(
        &mut self,
        aligner: &mut align::Aligner,
        img: &Mat,
        lens: &mut camera::Lens,
        grid: &RaftGrid,
    ) -> anyhow::Result<Option<(align::RaftFit, Seeds)>> {
        let fits = aligner.align(img, lens, true)?;
        let Some(fit) = fits.into_iter().find(|f| f.homography.is_some()) else {
            return Ok(None);
        };
        let h = fit.homography.expect("accepted");
        let raft = align::normalize(img, lens, &h, grid, self.cell_px)?;
        let px = f64::from(self.cell_px);
        let seeds = self
            .points(&raft)?
            .into_iter()
            .map(|(x, y)| ((x + 0.5) / px, (y + 0.5) / px))
            .collect();
        Ok(Some((fit, seeds)))
    }
}

/// Seeds (x, y, input pixels) of the detector's output `heat` `[C, h, w]` (with a density
/// channel) at its `peaks` (`align::decode`), each counted by the seed counter's `logits`
/// `[peaks, 5]` (`most_likely` with `pile_bias`). `nqr_train.seeds.counted_points` is
/// the same rule.
pub fn counted_points(
    heat: &ArrayView3<'_, f32>,
    peaks: &[Peak],
    logits: &ArrayView2<'_, f32>,
    pile_bias: f32,
) -> Vec<(f64, f64)> {
    let at: Vec<(i64, i64)> = peaks.iter().map(output_pixel).collect();
    let counts = most_likely(logits, pile_bias);
    let owned = owned_pixels(heat.shape()[1] as i64, heat.shape()[2] as i64, &at);
    place(heat, peaks, &at, &owned, &counts)
}

/// Each row's most likely count (ties to the smaller), `pile_bias` added to the logits of
/// two seeds and more: the counter undercounts piles more often than it overcounts single
/// seeds. `nqr_train.seeds.most_likely` is the same.
fn most_likely(logits: &ArrayView2<'_, f32>, pile_bias: f32) -> Vec<usize> {
    logits
        .rows()
        .into_iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .map(|(k, &v)| (k, if k >= 2 { v + pile_bias } else { v }))
                .fold(
                    (0, f32::NEG_INFINITY),
                    |b, (k, v)| if v > b.1 { (k, v) } else { b },
                )
                .0
        })
        .collect()
}

/// The seed counter's input at output pixels `at` (col, row): `[N, CROP, CROP, 5]`, BGR
/// 0..255 of `image` (`[H, W, 3]`, edge pixels repeated past the raft), then the
/// detector's seed probability and density at each input pixel's output pixel (0 past
/// the raft). The crop of output pixel (i, j) spans input rows 2i - 11 ..= 2i + 12, centred
/// on the output pixel's centre. `nqr_train.seeds.crops` is the same.
fn crops(
    image: &ArrayView3<'_, f32>,
    heat: &ArrayView3<'_, f32>,
    at: &[(i64, i64)],
) -> Array4<f32> {
    let (hh, ww) = (image.shape()[0] as i64, image.shape()[1] as i64);
    let half = CROP as i64 / 2 - 1;
    let mut x = Array4::<f32>::zeros((at.len(), CROP, CROP, 5));
    for (n, &(j, i)) in at.iter().enumerate() {
        for dy in 0..CROP {
            let y = 2 * i - half + dy as i64;
            let yc = y.clamp(0, hh - 1) as usize;
            for dx in 0..CROP {
                let xx = 2 * j - half + dx as i64;
                let xc = xx.clamp(0, ww - 1) as usize;
                for c in 0..3 {
                    x[[n, dy, dx, c]] = image[[yc, xc, c]];
                }
                if (0..hh).contains(&y) && (0..ww).contains(&xx) {
                    let (oy, ox) = (yc / 2, xc / 2);
                    x[[n, dy, dx, 3]] = 1.0 / (1.0 + (-heat[[0, oy, ox]]).exp());
                    x[[n, dy, dx, 4]] = heat[[3, oy, ox]];
                }
            }
        }
    }
    x
}

/// The output pixels (x, y) each peak owns: those within 2 that are nearer to it than
/// to any other peak (ties to the first), in row-major order.
fn owned_pixels(h: i64, w: i64, at: &[(i64, i64)]) -> Vec<Vec<(i64, i64)>> {
    let d2 = |(x, y): (i64, i64), (j, i): (i64, i64)| (x - j).pow(2) + (y - i).pow(2);
    at.iter()
        .enumerate()
        .map(|(n, &(j, i))| {
            ((i - 2).max(0)..=(i + 2).min(h - 1))
                .flat_map(|y| ((j - 2).max(0)..=(j + 2).min(w - 1)).map(move |x| (x, y)))
                .filter(|&q| {
                    let d = d2(q, (j, i));
                    !at.iter()
                        .enumerate()
                        .any(|(m, &o)| m != n && (d2(q, o) < d || (d2(q, o) == d && m < n)))
                })
                .collect()
        })
        .collect()
}

/// The output pixel (col, row) of a peak.
fn output_pixel(p: &Peak) -> (i64, i64) {
    (
        ((p.x - 0.5) / 2.0).round() as i64,
        ((p.y - 0.5) / 2.0).round() as i64,
    )
}

/// How many seeds each peak stands for: seeds that land on one another (most in the
/// hole) give one peak. With a density channel (channel 3: seeds per output pixel) a
/// peak counts the density of the pixels it owns (`owned_pixels`); without one, its
/// 3 x 3 heat mass over the raft's median peak mass. (`seed_points` calls the parts;
/// this whole is what the tests pin to Python's `seeds_per_peak`.)
#[cfg(test)]
fn seeds_per_peak(heat: &ArrayView3<'_, f32>, peaks: &[Peak]) -> Vec<usize> {
    let at: Vec<(i64, i64)> = peaks.iter().map(output_pixel).collect();
    count_seeds(heat, &at, &owned_if_density(heat, &at))
}

/// `owned_pixels` when the output has a density channel, else nothing.
fn owned_if_density(heat: &ArrayView3<'_, f32>, at: &[(i64, i64)]) -> Vec<Vec<(i64, i64)>> {
    if heat.shape()[0] > 3 {
        owned_pixels(heat.shape()[1] as i64, heat.shape()[2] as i64, at)
    } else {
        Vec::new()
    }
}

/// `seeds_per_peak` for peaks at output pixels `at`, given `owned_if_density`.
fn count_seeds(
    heat: &ArrayView3<'_, f32>,
    at: &[(i64, i64)],
    owned: &[Vec<(i64, i64)>],
) -> Vec<usize> {
    let (h, w) = (heat.shape()[1] as i64, heat.shape()[2] as i64);
    let counts: Vec<f64> = if heat.shape()[0] > 3 {
        owned
            .iter()
            .map(|px| {
                px.iter()
                    .map(|&(x, y)| f64::from(heat[[3, y as usize, x as usize]].max(0.0)))
                    .sum()
            })
            .collect()
    } else {
        let mass: Vec<f64> = at
            .iter()
            .map(|&(j, i)| {
                ((i - 1).max(0)..=(i + 1).min(h - 1))
                    .flat_map(|y| ((j - 1).max(0)..=(j + 1).min(w - 1)).map(move |x| (x, y)))
                    .map(|(x, y)| {
                        1.0 / (1.0 + (-f64::from(heat[[0, y as usize, x as usize]])).exp())
                    })
                    .sum()
            })
            .collect();
        let mut sorted = mass.clone();
        sorted.sort_by(f64::total_cmp);
        let single = sorted
            .get(sorted.len() / 2)
            .copied()
            .unwrap_or(1.0)
            .max(1e-6);
        mass.iter().map(|m| m / single).collect()
    };
    counts
        .iter()
        .map(|n| n.round().clamp(1.0, f64::from(MAX_PER_PEAK)) as usize)
        .collect()
}

/// Seed points (x, y, input pixels) of `peaks` (at output pixels `at`, owning `owned`)
/// counted `counts` (0: none).
///
/// A peak standing for k > 1 seeds gives k points: weighted k-means of the density
/// over the pixels it owns, started at the peak and its k - 1 heaviest other pixels.
/// Seeds piled in the hole spread ~2 px each way, and k copies of the peak would put
/// the outer ones past the match tolerance. Without a density channel (`owned`
/// empty) a peak gives k copies of itself. `nqr_train.seeds.place` is the same rule.
fn place(
    heat: &ArrayView3<'_, f32>,
    peaks: &[Peak],
    at: &[(i64, i64)],
    owned: &[Vec<(i64, i64)>],
    counts: &[usize],
) -> Vec<(f64, f64)> {
    const ITERATIONS: usize = 10;
    let mut out = Vec::with_capacity(counts.iter().sum());
    for (n, (p, &k)) in peaks.iter().zip(counts).enumerate() {
        if owned.is_empty() || k <= 1 {
            out.extend(std::iter::repeat_n((p.x, p.y), k));
            continue;
        }
        let pts: Vec<(f64, f64, f64)> = owned[n]
            .iter()
            .map(|&(x, y)| {
                let d = f64::from(heat[[3, y as usize, x as usize]].max(0.0)) + 1e-6;
                (x as f64 * 2.0 + 0.5, y as f64 * 2.0 + 0.5, d)
            })
            .collect();
        let mut others: Vec<usize> = (0..pts.len()).filter(|&q| owned[n][q] != at[n]).collect();
        others.sort_by(|&a, &b| pts[b].2.total_cmp(&pts[a].2)); // stable: ties in row order
        // A peak at the border may own fewer pixels than it has seeds: the rest stay on it.
        let mut centres: Vec<(f64, f64)> = std::iter::once((p.x, p.y))
            .chain(others.iter().take(k - 1).map(|&q| (pts[q].0, pts[q].1)))
            .collect();
        centres.resize(k, (p.x, p.y));
        for _ in 0..ITERATIONS {
            let mut sums = vec![(0.0, 0.0, 0.0); k];
            for &(x, y, d) in &pts {
                let mut best = 0;
                let mut best_d = f64::INFINITY;
                for (q, &(cx, cy)) in centres.iter().enumerate() {
                    let e = (x - cx).powi(2) + (y - cy).powi(2);
                    if e < best_d {
                        (best, best_d) = (q, e);
                    }
                }
                sums[best].0 += x * d;
                sums[best].1 += y * d;
                sums[best].2 += d;
            }
            for (c, s) in centres.iter_mut().zip(&sums) {
                if s.2 > 0.0 {
                    *c = (s.0 / s.2, s.1 / s.2);
                }
            }
        }
        out.extend(centres);
    }
    out
}

/// The seed detector's output `[C, h, w]` -> seeds (x, y) in input pixels, each peak
/// counted by its density (`count_seeds`). `nqr_train.seeds.seed_points` is the same rule
/// with a density channel; without one, Python gives one point per peak.
pub fn seed_points(heat: &ArrayView3<'_, f32>, threshold: f64) -> Vec<(f64, f64)> {
    let peaks = align::decode(heat, 0, 1, threshold);
    let at: Vec<(i64, i64)> = peaks.iter().map(output_pixel).collect();
    let owned = owned_if_density(heat, &at);
    let counts = count_seeds(heat, &at, &owned);
    place(heat, &peaks, &at, &owned, &counts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::Peak;

    fn peak_at(j: usize, i: usize) -> Peak {
        // Output pixel (row i, col j) -> input pixels, as align::decode gives them.
        Peak {
            x: j as f64 * 2.0 + 0.5,
            y: i as f64 * 2.0 + 0.5,
            score: 0.9,
        }
    }

    #[test]
    fn a_peak_counts_the_density_nearest_to_it() {
        let mut heat = ndarray::Array3::<f32>::zeros((4, 12, 12));
        // Three seeds on one another at (3, 3), one alone at (8, 8); a pixel between
        // the two peaks' windows belongs to the nearer one.
        heat[[3, 3, 3]] = 2.0;
        heat[[3, 3, 4]] = 0.6;
        heat[[3, 4, 4]] = 0.4;
        heat[[3, 8, 8]] = 0.7;
        heat[[3, 7, 7]] = 0.3;
        heat[[3, 5, 5]] = -0.5; // negative density is no seed
        let peaks = [peak_at(3, 3), peak_at(8, 8)];
        assert_eq!(seeds_per_peak(&heat.view(), &peaks), vec![3, 1]);
        // Without a density channel every peak of a typical mass is one seed.
        let three = heat.slice(ndarray::s![..3, .., ..]).to_owned();
        assert_eq!(seeds_per_peak(&three.view(), &peaks), vec![1, 1]);
    }

    #[test]
    fn without_a_density_channel_a_heavy_peak_repeats() {
        // A 3-channel model: the peak at (3, 3) has about twice the median heat mass,
        // so it counts 2, and both points stay on it (nothing to spread over).
        let mut heat = ndarray::Array3::<f32>::zeros((3, 16, 16));
        for i in 2..=4 {
            for j in 2..=4 {
                heat[[0, i, j]] = 3.0;
            }
        }
        heat[[0, 3, 3]] = 4.0;
        for (i, j) in [(8, 8), (8, 13), (13, 8)] {
            heat[[0, i, j]] = 4.0;
        }
        let pts = seed_points(&heat.view(), 0.5);
        assert_eq!(pts.len(), 5, "{pts:?}");
        assert_eq!(pts[0], (6.5, 6.5));
        assert_eq!(pts[1], (6.5, 6.5));
    }

    #[test]
    fn a_pile_spreads_over_its_density() {
        // One peak at output (3, 3) whose density says three seeds: on it, two pixels
        // right and two down; a lone peak at (9, 9) stays where it is.
        let mut heat = ndarray::Array3::<f32>::zeros((4, 12, 12));
        heat[[0, 3, 3]] = 4.0;
        heat[[0, 9, 9]] = 4.0;
        heat[[1, 9, 9]] = 0.25; // sub-pixel offset of the lone peak
        heat[[3, 3, 3]] = 1.0;
        heat[[3, 3, 5]] = 1.0;
        heat[[3, 5, 3]] = 1.0;
        heat[[3, 9, 9]] = 0.9;
        let pts = seed_points(&heat.view(), 0.5);
        let want = [(6.5, 6.5), (10.5, 6.5), (6.5, 10.5), (19.0, 18.5)];
        assert_eq!(pts.len(), want.len(), "{pts:?}");
        for (p, w) in pts.iter().zip(want) {
            assert!(
                (p.0 - w.0).abs() < 1e-3 && (p.1 - w.1).abs() < 1e-3,
                "{pts:?}"
            );
        }
    }

    #[test]
    fn a_crop_is_centred_on_its_peak_and_repeats_the_edge() {
        // Image channels hold row, column and 7; the seed logit is 0 (probability 0.5)
        // and the density holds 100 * row + column of its output pixel. The case of
        // python-train/tests/test_seed_count.py's twin test.
        let (h, w) = (20usize, 30usize);
        let image = ndarray::Array3::<f32>::from_shape_fn((h, w, 3), |(y, x, c)| {
            [y as f32, x as f32, 7.0][c]
        });
        let heat = ndarray::Array3::<f32>::from_shape_fn((4, h / 2, w / 2), |(c, i, j)| {
            if c == 3 { (100 * i + j) as f32 } else { 0.0 }
        });
        let x = crops(&image.view(), &heat.view(), &[(1, 0), (14, 9)]);
        assert_eq!(x.shape(), &[2, CROP, CROP, 5]);
        // Peak (col 1, row 0): input rows -11 ..= 12, columns -9 ..= 14.
        assert_eq!(x[[0, 0, 0, 0]], 0.0); // row -11 repeats row 0
        assert_eq!(x[[0, 11, 9, 0]], 0.0); // row 0
        assert_eq!(x[[0, 11, 9, 1]], 0.0); // column 0
        assert_eq!(x[[0, 23, 23, 0]], 12.0);
        assert_eq!(x[[0, 23, 23, 1]], 14.0);
        assert_eq!(x[[0, 5, 5, 2]], 7.0);
        assert_eq!(x[[0, 10, 10, 3]], 0.0); // row -1: past the raft
        assert_eq!(x[[0, 11, 9, 3]], 0.5);
        assert_eq!(x[[0, 23, 23, 4]], 100.0 * 6.0 + 7.0);
        // Peak (col 14, row 9): rows 7 ..= 30, columns 17 ..= 40; past 19 and 29 repeated.
        assert_eq!(x[[1, 0, 0, 0]], 7.0);
        assert_eq!(x[[1, 0, 0, 4]], 100.0 * 3.0 + 8.0);
        assert_eq!(x[[1, 23, 23, 0]], 19.0);
        assert_eq!(x[[1, 23, 23, 1]], 29.0);
        assert_eq!(x[[1, 23, 23, 4]], 0.0);
        assert_eq!(x[[1, 12, 12, 4]], 100.0 * 9.0 + 14.0);
    }

    fn counter_manifest(extra: serde_json::Value) -> Manifest {
        let mut entry =
            serde_json::json!({"file": COUNTER_FILE, "sha256": "", "flops_per_call": 1});
        entry
            .as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        serde_json::from_value(serde_json::json!({"model_version": "nqr-0.2", "models": [entry]}))
            .unwrap()
    }

    #[test]
    fn the_pile_bias_comes_from_the_manifest_and_is_checked() {
        let m = |v| counter_manifest(serde_json::json!({"pile_bias": v}));
        assert_eq!(
            SeedDetector::pile_bias(&m(serde_json::json!(0.75))).unwrap(),
            0.75
        );
        let none = counter_manifest(serde_json::json!({}));
        assert_eq!(SeedDetector::pile_bias(&none).unwrap(), 0.0);
        for bad in [serde_json::json!("high"), serde_json::json!(50.0)] {
            let e = SeedDetector::pile_bias(&m(bad)).unwrap_err().to_string();
            assert!(e.contains("pile_bias"), "{e}");
        }
    }

    #[test]
    fn a_peak_counted_zero_gives_no_seed() {
        let mut heat = ndarray::Array3::<f32>::zeros((4, 12, 12));
        heat[[3, 3, 3]] = 1.0;
        heat[[3, 3, 5]] = 1.0;
        let peaks = [peak_at(3, 3), peak_at(9, 9), peak_at(9, 2)];
        let at: Vec<(i64, i64)> = peaks.iter().map(output_pixel).collect();
        let owned = owned_pixels(12, 12, &at);
        let pts = place(&heat.view(), &peaks, &at, &owned, &[2, 0, 1]);
        let want = [(6.5, 6.5), (10.5, 6.5), (18.5, 4.5)];
        assert_eq!(pts.len(), want.len(), "{pts:?}");
        for (p, w) in pts.iter().zip(want) {
            assert!(
                (p.0 - w.0).abs() < 1e-3 && (p.1 - w.1).abs() < 1e-3,
                "{pts:?}"
            );
        }
        let logits = ndarray::array![[0.1f32, 2.0, 2.0, 0.0, 0.0], [3.0, 1.0, 0.0, 0.0, 0.0]];
        assert_eq!(most_likely(&logits.view(), 0.0), vec![1, 0]);
        assert_eq!(most_likely(&logits.view(), 0.5), vec![2, 0]);
        assert_eq!(most_likely(&logits.view(), -3.0), vec![1, 0]);
    }
}
