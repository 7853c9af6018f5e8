//! Growth measurement (paper §III, "Plant Growth"): per grow raft, MOG2 background
//! subtraction over its normalized images, capture after capture; the cumulative
//! foreground mask C(t) = OR of the masks so far; growth h(t) = the share of C(t)
//! inside each cell's 5 x 5 sub-patches. Also a plain plant-pixel measure to compare
//! against: excess green (2G - R - B) above a threshold, as PlantCV does.
//!
//! A capture whose mask covers an implausible share of the raft (a lighting jump
//! marks everything foreground) is not accumulated; it is counted instead.
//!
//! With the plant-pixel network (`plants.onnx`, [`PlantNet`]) the tracker keeps only
//! MOG2 foreground that is plant (the network's mask or excess green), and takes the
//! first capture's plants from that mask: MOG2 alone also marks soil that dried or
//! shifted, and learns the plants already there at the first capture as background
//! (docs/results.md, "Seed position and growth").

use opencv::core::{self, Mat, Ptr};
use opencv::prelude::*;
use opencv::video;

use crate::align;
use crate::models::{Manifest, Model};
use crate::runtime::Runtime;
use nqr_core::{Error, RaftGrid, Result};

/// Sub-patches per cell side (the paper's 5 x 5).
pub use nqr_core::seedplant::SUB;
/// Pixels per cell of the normalized rafts growth is measured on (8 per sub-patch).
pub const CELL_PX: u32 = 40;
/// Excess-green threshold (2G - R - B, 8-bit) for plant pixels, and the opening that
/// cleans each MOG2 mask: chosen on the simulated 10-grower farm seed 1002 (docs/results.md).
pub const EXG_THRESHOLD: f64 = 10.0;
pub const OPEN_PX: i32 = 3;

fn cv(e: opencv::Error) -> Error {
    Error::Geometry(e.to_string())
}

/// Share of `mask` (8-bit, nonzero = set) in each sub-patch of each cell, cell-major:
/// index = cell * 25 + i * 5 + j, sub-patch (i, j) = (row, column) within the cell.
pub fn subpatch_shares(
    mask: &impl MatTraitConst,
    grid: &RaftGrid,
    cell_px: usize,
) -> Result<Vec<f32>> {
    let (rows, cols) = (grid.rows, grid.cols);
    if mask.rows() as usize != rows * cell_px || mask.cols() as usize != cols * cell_px {
        return Err(Error::Geometry(format!(
            "mask {}x{} is not a {rows}x{cols} raft at {cell_px} px per cell",
            mask.cols(),
            mask.rows()
        )));
    }
    let copy;
    let data = if mask.is_continuous() {
        mask.data_bytes()
    } else {
        copy = mask.try_clone().map_err(cv)?;
        copy.data_bytes()
    }
    .map_err(cv)?;
    let width = cols * cell_px;
    let mut set = vec![0u32; rows * cols * SUB * SUB];
    let mut count = vec![0u32; rows * cols * SUB * SUB];
    // The column's part of the index, once (this runs per cell, capture and measure).
    let col_k: Vec<usize> = (0..width)
        .map(|x| (x / cell_px) * SUB * SUB + (x % cell_px) * SUB / cell_px)
        .collect();
    for (y, row) in data.chunks_exact(width).enumerate() {
        let base = (y / cell_px) * cols * SUB * SUB + (y % cell_px) * SUB / cell_px * SUB;
        for (v, kx) in row.iter().zip(&col_k) {
            count[base + kx] += 1;
            set[base + kx] += u32::from(*v != 0);
        }
    }
    Ok(set
        .iter()
        .zip(&count)
        .map(|(s, n)| *s as f32 / (*n).max(1) as f32)
        .collect())
}

/// The same shares for the raft read turned 180°.
pub fn turn_shares(h: &[f32], grid: &RaftGrid) -> Vec<f32> {
    let cells = grid.rows * grid.cols;
    let per = SUB * SUB;
    let mut out = vec![0.0; h.len()];
    for cell in 0..cells {
        for k in 0..per {
            out[(cells - 1 - cell) * per + (per - 1 - k)] = h[cell * per + k];
        }
    }
    out
}

/// Plant pixels by excess green: 2G - R - B > `threshold` (8-bit BGR image).
pub fn excess_green_mask(img: &Mat, threshold: f64) -> Result<Mat> {
    let mut f = Mat::default();
    img.convert_to(&mut f, core::CV_32FC3, 1.0, 0.0)
        .map_err(cv)?;
    let mut ch = core::Vector::<Mat>::new();
    core::split(&f, &mut ch).map_err(cv)?;
    let (b, g, r) = (
        ch.get(0).map_err(cv)?,
        ch.get(1).map_err(cv)?,
        ch.get(2).map_err(cv)?,
    );
    let mut exg = Mat::default();
    // 2G - R - B
    let mut g2 = Mat::default();
    core::add_weighted(&g, 2.0, &r, -1.0, 0.0, &mut g2, -1).map_err(cv)?;
    core::subtract(&g2, &b, &mut exg, &core::no_array(), -1).map_err(cv)?;
    let mut mask = Mat::default();
    opencv::imgproc::threshold(
        &exg,
        &mut mask,
        threshold,
        255.0,
        opencv::imgproc::THRESH_BINARY,
    )
    .map_err(cv)?;
    let mut out = Mat::default();
    mask.convert_to(&mut out, core::CV_8U, 1.0, 0.0)
        .map_err(cv)?;
    Ok(out)
}

/// What a grow raft's plant pixels are taken from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlantCover {
    /// The plant-pixel network (or excess green), trained on one look of crops.
    #[default]
    Network,
    /// [`soil_contrast_mask`]: no training, any crop colour, coarser edges.
    SoilContrast,
}

impl PlantCover {
    /// As configuration files spell it.
    pub fn name(self) -> &'static str {
        match self {
            PlantCover::Network => "network",
            PlantCover::SoilContrast => "soil-contrast",
        }
    }
}

/// Soil contrast: a pixel is plant when it lies this many soil spreads from both the
/// raft's soil and its walls. With [`CONTRAST_L_WEIGHT`], chosen on the 20-grower
/// `wild` farm seed 22, a training look (docs/results.md, "Plant cover by soil contrast").
pub const CONTRAST_THRESHOLD: f32 = 2.0;
/// Lightness counts this much against the colour (Lab a, b): shadows and glare
/// change lightness, a leaf changes colour.
pub const CONTRAST_L_WEIGHT: f32 = 0.2;

/// The median of `v` (the mean of the middle two for an even count, as numpy's).
fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let n = v.len();
    let (_, hi, _) = v.select_nth_unstable_by(n / 2, f32::total_cmp);
    let hi = *hi;
    if n % 2 == 1 {
        return hi;
    }
    let lo = v[..n / 2].iter().copied().fold(f32::NEG_INFINITY, f32::max);
    (lo + hi) / 2.0
}

/// Plant pixels of a normalized raft (8-bit BGR, `cell_px` per cell) by contrast to
/// the raft's own soil and walls, for crops no network was trained on. The soil is
/// the median colour (Lab) of the cell interiors, the walls that of each cell's outer
/// band (a tenth of the cell, at least 2 px); both are taken per raft, so a tinted
/// light or another soil moves them along. Assumes plants cover under half of the
/// cell interiors, as at a raft's first capture.
pub fn soil_contrast_mask(raft: &Mat, cell_px: usize) -> Result<Mat> {
    let (h, w) = (raft.rows() as usize, raft.cols() as usize);
    if raft.typ() != core::CV_8UC3 || cell_px == 0 || h % cell_px != 0 || w % cell_px != 0 || h == 0
    {
        return Err(Error::Geometry(format!(
            "soil contrast: a {w}x{h} image of type {} is not an 8-bit BGR raft at {cell_px} px per cell",
            raft.typ()
        )));
    }
    let mut lab = Mat::default();
    opencv::imgproc::cvt_color_def(raft, &mut lab, opencv::imgproc::COLOR_BGR2Lab).map_err(cv)?;
    let lab = if lab.is_continuous() {
        lab
    } else {
        lab.try_clone().map_err(cv)?
    };
    let px: Vec<[f32; 3]> = lab
        .data_bytes()
        .map_err(cv)?
        .chunks_exact(3)
        .map(|c| {
            [
                f32::from(c[0]) * CONTRAST_L_WEIGHT,
                f32::from(c[1]),
                f32::from(c[2]),
            ]
        })
        .collect();
    let band = (cell_px / 10).max(2);
    let edge = |k: usize| !(band..cell_px.saturating_sub(band)).contains(&(k % cell_px));
    let inner: Vec<bool> = (0..h * w).map(|i| !edge(i / w) && !edge(i % w)).collect();
    let reference = |want: bool| -> [f32; 3] {
        let mut out = [0.0; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let mut v: Vec<f32> = px
                .iter()
                .zip(&inner)
                .filter(|(_, i)| **i == want)
                .map(|(p, _)| p[c])
                .collect();
            *o = median(&mut v);
        }
        out
    };
    let (soil, wall) = (reference(true), reference(false));
    let dist = |p: &[f32; 3], r: &[f32; 3]| {
        ((p[0] - r[0]).powi(2) + (p[1] - r[1]).powi(2) + (p[2] - r[2]).powi(2)).sqrt()
    };
    let ds: Vec<f32> = px.iter().map(|p| dist(p, &soil)).collect();
    let mut inner_ds: Vec<f32> = ds
        .iter()
        .zip(&inner)
        .filter(|(_, i)| **i)
        .map(|(d, _)| *d)
        .collect();
    let cut = CONTRAST_THRESHOLD * (median(&mut inner_ds) + 1e-3);
    let mask: Vec<u8> = px
        .iter()
        .zip(&ds)
        .map(|(p, d)| {
            if *d > cut && dist(p, &wall) > cut {
                255
            } else {
                0
            }
        })
        .collect();
    Mat::new_rows_cols_with_data(h as i32, w as i32, &mask)
        .map_err(cv)?
        .try_clone()
        .map_err(cv)
}

/// The plant-pixel network: which pixels of a normalized grow raft are plant.
pub struct PlantNet {
    model: Model,
}

/// A raft's plant pixels by [`PlantNet`].
pub struct Plants {
    /// 255 where the plant probability exceeds 1/2 or excess green is over
    /// [`EXG_THRESHOLD`], at the raft's resolution.
    pub mask: Mat,
    /// Mean plant probability of each sub-patch (cell-major, as [`subpatch_shares`]).
    pub shares: Vec<f32>,
    /// The excess-green part of `mask` alone, for reports that compare the two.
    pub excess_green: Mat,
}

impl PlantNet {
    pub const FILE: &'static str = "plants.onnx";

    /// `plants.onnx` of the manifest; it must work at [`CELL_PX`] px per cell.
    pub fn open(rt: &Runtime, manifest: &Manifest, threads: usize) -> Result<Self> {
        let px = manifest.entry(Self::FILE)?.meta_u64("cell_px");
        if px != Some(u64::from(CELL_PX)) {
            return Err(Error::model(
                manifest.dir.join(Self::FILE),
                format!("cell_px {px:?}, growth is measured at {CELL_PX}"),
            ));
        }
        let model = Model::open(rt, manifest, Self::FILE, "raft", "plant", threads)?;
        Ok(Self { model })
    }

    /// The network when the manifest lists it; without it growth falls back to MOG2 with
    /// the first capture's plants by excess green (models exported before it existed).
    pub fn open_if_listed(
        rt: &Runtime,
        manifest: &Manifest,
        threads: usize,
    ) -> Result<Option<Self>> {
        if !Self::listed(manifest) {
            return Ok(None);
        }
        Self::open(rt, manifest, threads).map(Some)
    }

    /// Does the manifest list the network? Warns when it does not.
    pub fn listed(manifest: &Manifest) -> bool {
        let listed = manifest.entry(Self::FILE).is_ok();
        if !listed {
            tracing::warn!(
                "{}: no {}; growth by MOG2 and excess green only",
                manifest.dir.display(),
                Self::FILE
            );
        }
        listed
    }

    /// The plant pixels of a normalized raft (8-bit BGR at [`CELL_PX`]).
    pub fn segment(&mut self, raft: &Mat, grid: &RaftGrid) -> Result<Plants> {
        let (rows, cols) = (grid.rows, grid.cols);
        let px = CELL_PX as usize;
        if raft.rows() as usize != rows * px || raft.cols() as usize != cols * px {
            return Err(Error::Geometry(format!(
                "raft {}x{} is not {rows}x{cols} cells at {px} px",
                raft.cols(),
                raft.rows()
            )));
        }
        let out = self.model.run(align::to_input(raft)?.view().into_dyn())?;
        let (h, w) = (rows * px / 2, cols * px / 2);
        if out.shape() != [1, 1, h, w] {
            return Err(Error::model(
                &self.model.file,
                format!("expected output [1, 1, {h}, {w}], got {:?}", out.shape()),
            ));
        }
        let logits = out.as_slice().ok_or_else(|| {
            Error::model(&self.model.file, "output is not contiguous".to_string())
        })?;
        let half = px / 2;
        let mut sum = vec![0f32; rows * cols * SUB * SUB];
        let mut small = vec![0u8; h * w];
        for y in 0..h {
            let (r, i) = (y / half, (y % half) * SUB / half);
            for x in 0..w {
                let (c, j) = (x / half, (x % half) * SUB / half);
                let z = logits[y * w + x];
                sum[(r * cols + c) * SUB * SUB + i * SUB + j] += 1.0 / (1.0 + (-z).exp());
                small[y * w + x] = if z > 0.0 { 255 } else { 0 };
            }
        }
        let per = (half * half / (SUB * SUB)) as f32;
        let small = Mat::new_rows_cols_with_data(h as i32, w as i32, &small)
            .map_err(cv)?
            .try_clone()
            .map_err(cv)?;
        let mut mask = Mat::default();
        opencv::imgproc::resize(
            &small,
            &mut mask,
            core::Size::new(raft.cols(), raft.rows()),
            0.0,
            0.0,
            opencv::imgproc::INTER_NEAREST,
        )
        .map_err(cv)?;
        // Or excess green: on the simulated farms it marks no soil (0.000 on red-leaf
        // lettuce rafts) and catches the dark, shaded leaf parts of green crops that the
        // network misses (docs/results.md, "Plant pixels").
        let green = excess_green_mask(raft, EXG_THRESHOLD)?;
        let mut either = Mat::default();
        core::bitwise_or(&mask, &green, &mut either, &core::no_array()).map_err(cv)?;
        Ok(Plants {
            mask: either,
            shares: sum.into_iter().map(|s| s / per).collect(),
            excess_green: green,
        })
    }
}

/// One grow raft's growth over its captures.
pub struct GrowthTracker {
    mog: Ptr<video::BackgroundSubtractorMOG2>,
    cumulative: Option<Mat>,
    grid: RaftGrid,
    cell_px: usize,
    /// A capture whose foreground covers more than this share of the raft is rejected.
    pub max_new_share: f64,
    /// Captures rejected for an implausible mask.
    pub rejected: u32,
    /// Plant pixels of the first capture by excess green above this (None: the first
    /// capture counts as bare soil, as MOG2 alone would have it).
    pub initial_exg: Option<f64>,
    /// Morphological opening of each mask with a square this wide (0: none): removes
    /// the thin foreground that misregistration between captures leaves along walls.
    pub open_px: i32,
    /// h(t) per capture accepted so far (cell-major sub-patch shares).
    pub series: Vec<Vec<f32>>,
}

impl GrowthTracker {
    pub fn new(grid: &RaftGrid, cell_px: usize) -> Result<Self> {
        // History long enough to keep the soil of the first captures as background;
        // shadows off (plants cast none worth a class of their own here).
        let mog = video::create_background_subtractor_mog2(50, 16.0, false).map_err(cv)?;
        Ok(Self {
            mog,
            cumulative: None,
            grid: *grid,
            cell_px,
            max_new_share: 0.6,
            rejected: 0,
            initial_exg: None,
            open_px: 0,
            series: vec![],
        })
    }

    /// The tracker the farm runs: the first capture's plants by excess green, each later
    /// mask opened (see the constants above), at [`CELL_PX`].
    pub fn standard(grid: &RaftGrid) -> Result<Self> {
        let mut t = Self::new(grid, CELL_PX as usize)?;
        t.initial_exg = Some(EXG_THRESHOLD);
        t.open_px = OPEN_PX;
        Ok(t)
    }

    /// Add the next capture's normalized raft, with its plant mask when a [`PlantNet`]
    /// gave one; its h(t), or None when rejected.
    pub fn add(&mut self, raft: &Mat, plants: Option<&Mat>) -> Result<Option<Vec<f32>>> {
        let mut fg = Mat::default();
        video::BackgroundSubtractorMOG2Trait::apply(&mut self.mog, raft, &mut fg, -1.0)
            .map_err(cv)?;
        let Some(cum) = &mut self.cumulative else {
            // The first capture is the background (MOG2 marks all of it foreground): the
            // plants already there are found by colour, or taken as none.
            let first = match (plants, self.initial_exg) {
                (Some(p), _) => p.try_clone().map_err(cv)?,
                (None, Some(t)) => excess_green_mask(raft, t)?,
                (None, None) => Mat::zeros(raft.rows(), raft.cols(), core::CV_8U)
                    .map_err(cv)?
                    .to_mat()
                    .map_err(cv)?,
            };
            let h = subpatch_shares(&first, &self.grid, self.cell_px)?;
            self.cumulative = Some(first);
            self.series.push(h.clone());
            return Ok(Some(h));
        };
        let new =
            core::count_non_zero(&fg).map_err(cv)? as f64 / (fg.rows() * fg.cols()).max(1) as f64;
        if new > self.max_new_share {
            self.rejected += 1;
            return Ok(None);
        }
        if self.open_px > 1 {
            let k = opencv::imgproc::get_structuring_element(
                opencv::imgproc::MORPH_RECT,
                core::Size::new(self.open_px, self.open_px),
                core::Point::new(-1, -1),
            )
            .map_err(cv)?;
            let mut opened = Mat::default();
            opencv::imgproc::morphology_ex(
                &fg,
                &mut opened,
                opencv::imgproc::MORPH_OPEN,
                &k,
                core::Point::new(-1, -1),
                1,
                core::BORDER_CONSTANT,
                core::Scalar::all(0.0),
            )
            .map_err(cv)?;
            fg = opened;
        }
        if let Some(p) = plants {
            let mut gated = Mat::default();
            core::bitwise_and(&fg, p, &mut gated, &core::no_array()).map_err(cv)?;
            fg = gated;
        }
        let mut merged = Mat::default();
        core::bitwise_or(&*cum, &fg, &mut merged, &core::no_array()).map_err(cv)?;
        *cum = merged;
        let h = subpatch_shares(cum, &self.grid, self.cell_px)?;
        self.series.push(h.clone());
        Ok(Some(h))
    }
}

/// A seed's sub-patch and its l1 distance r from the centre sub-patch (docs/dataset.md).
pub fn seed_subpatch(u: f64, v: f64, grid: &RaftGrid) -> Option<(usize, usize, usize, usize)> {
    if !(u >= 0.0 && v >= 0.0 && u < grid.cols as f64 && v < grid.rows as f64) {
        return None;
    }
    let cell = v.floor() as usize * grid.cols + u.floor() as usize;
    let i = ((v.fract() * SUB as f64).floor() as usize).min(SUB - 1);
    let j = ((u.fract() * SUB as f64).floor() as usize).min(SUB - 1);
    let r = i.abs_diff(2) + j.abs_diff(2);
    Some((cell, i, j, r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Rect, Scalar};

    #[test]
    fn shares_follow_the_sub_patch_layout_and_turn() {
        let grid = RaftGrid::new(2, 3).unwrap();
        let mut m = Mat::zeros(20, 30, core::CV_8U).unwrap().to_mat().unwrap();
        // Cell (0, 1), sub-patch (0, 0): pixels x 10..12, y 0..2 at 10 px per cell.
        let mut roi = Mat::roi_mut(&mut m, Rect::new(10, 0, 2, 2)).unwrap();
        roi.set_to(&Scalar::all(255.0), &core::no_array()).unwrap();
        let h = subpatch_shares(&m, &grid, 10).unwrap();
        assert_eq!(h[25], 1.0);
        assert_eq!(h.iter().filter(|x| **x > 0.0).count(), 1);
        let t = turn_shares(&h, &grid);
        assert_eq!(t[(6 - 1 - 1) * 25 + 24], 1.0);
        // The same mask as a view into a wider image (rows not contiguous).
        let mut wide = Mat::zeros(24, 40, core::CV_8U).unwrap().to_mat().unwrap();
        let mut view = Mat::roi_mut(&mut wide, Rect::new(5, 2, 30, 20)).unwrap();
        m.copy_to(&mut view).unwrap();
        let view = Mat::roi(&wide, Rect::new(5, 2, 30, 20)).unwrap();
        assert!(!view.is_continuous());
        assert_eq!(subpatch_shares(&view, &grid, 10).unwrap(), h);
    }

    #[test]
    fn growth_accumulates_and_a_lighting_jump_is_rejected() {
        let grid = RaftGrid::new(1, 1).unwrap();
        let mut g = GrowthTracker::new(&grid, 20).unwrap();
        let soil = Mat::new_rows_cols_with_default(
            20,
            20,
            core::CV_8UC3,
            Scalar::new(40.0, 60.0, 90.0, 0.0),
        )
        .unwrap();
        for _ in 0..3 {
            assert!(
                g.add(&soil, None)
                    .unwrap()
                    .unwrap()
                    .iter()
                    .all(|x| *x == 0.0)
            );
        }
        let mut plant = soil.clone();
        let mut leaf = Mat::roi_mut(&mut plant, Rect::new(8, 8, 4, 4)).unwrap();
        leaf.set_to(&Scalar::new(40.0, 200.0, 40.0, 0.0), &core::no_array())
            .unwrap();
        let h = g.add(&plant, None).unwrap().unwrap();
        assert_eq!(h[12], 1.0, "{h:?}"); // the centre sub-patch (2, 2)
        let bright =
            Mat::new_rows_cols_with_default(20, 20, core::CV_8UC3, Scalar::all(250.0)).unwrap();
        assert!(g.add(&bright, None).unwrap().is_none());
        assert_eq!(g.rejected, 1);
        let exg = excess_green_mask(&plant, 20.0).unwrap();
        assert_eq!(core::count_non_zero(&exg).unwrap(), 16);
    }

    #[test]
    fn seeds_find_their_sub_patch() {
        let grid = RaftGrid::new(8, 12).unwrap();
        assert_eq!(seed_subpatch(0.5, 0.5, &grid), Some((0, 2, 2, 0)));
        assert_eq!(seed_subpatch(1.05, 0.95, &grid), Some((1, 4, 0, 4)));
        assert_eq!(seed_subpatch(12.0, 1.0, &grid), None);
    }
}
