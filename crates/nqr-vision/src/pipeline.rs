//! One camera image through every stage a robot runs (the paper's Table III):
//! undistort -> BBox NN -> Vertex NN and grid fit -> patch extraction (normalized
//! raft) -> matching NN (cell features, then a code per pass on demand).
//!
//! A grower encodes its rafts as they lie; the seeder encodes each seeding raft as
//! it lies and turned 180°, so the weak grower CPUs never pay for the second reading
//! of a raft that was put on the bench the other way round.

use std::path::Path;
use std::time::Instant;

use ndarray::Array2;
use opencv::core::Mat;
use opencv::prelude::*;

use crate::align::{self, Aligner, RaftFit};
use crate::camera::Lens;
use crate::encode::Encoder;
use crate::models::Manifest;
use crate::runtime::Runtime;
use nqr_core::policy::Dim;
use nqr_core::{Error, RaftGrid, Result};

/// The most rafts the pipeline finds in one bench image (the paper's benches hold 10).
pub const BENCH_RAFTS: usize = 10;

/// Which robot runs the pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    Seeding,
    Growing,
}

impl Side {
    /// The side's letter in model file names.
    pub fn letter(self) -> &'static str {
        match self {
            Side::Seeding => "S",
            Side::Growing => "G",
        }
    }
}

/// Milliseconds spent per stage on one image (all rafts together).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct StageTimes {
    pub undistort: f64,
    pub bbox_nn: f64,
    pub vertex_nn: f64,
    pub patch_extraction: f64,
    pub matching_nn: f64,
}

impl StageTimes {
    pub fn total(&self) -> f64 {
        self.undistort + self.bbox_nn + self.vertex_nn + self.patch_extraction + self.matching_nn
    }
}

/// One raft found in an image, with its cell features when its grid was fitted.
#[derive(Debug)]
pub struct EncodedRaft {
    pub fit: RaftFit,
    /// The normalized raft image (None when rejected).
    pub raft: Option<Mat>,
    /// Cell features [cells x D]: as aligned, and on the seeding side also turned 180°.
    /// Empty when the raft was rejected.
    pub features: Vec<Array2<f32>>,
}

impl EncodedRaft {
    pub fn accepted(&self) -> bool {
        !self.features.is_empty()
    }
}

/// The alignment and matching networks of one side, loaded once.
pub struct Pipeline {
    pub aligner: Aligner,
    pub encoder: Encoder,
    pub side: Side,
    pub grid: RaftGrid,
    /// Pixels per cell of the normalized raft (the patch model's `patch_px`).
    pub cell_px: u32,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl Pipeline {
    pub fn open(
        rt: &Runtime,
        manifest: &Manifest,
        grid: &RaftGrid,
        side: Side,
        threads: usize,
    ) -> Result<Self> {
        manifest.check_serves(grid)?;
        let file = format!("matching_{}_patches.onnx", side.letter());
        let cell_px =
            manifest.entry(&file)?.meta_u64("patch_px").ok_or_else(|| {
                Error::model(manifest.dir.join(&file), "manifest gives no patch_px")
            })? as u32;
        Ok(Self {
            aligner: Aligner::open(rt, manifest, grid, threads)?,
            encoder: Encoder::open(rt, manifest, side.letter(), threads)?,
            side,
            grid: *grid,
            cell_px,
        })
    }

    /// [`Pipeline::process`] on an image file; every error names the file.
    pub fn process_file(
        &mut self,
        path: &Path,
        lens: &mut Lens,
    ) -> Result<(Vec<EncodedRaft>, StageTimes)> {
        let img = crate::camera::read_image(path)?;
        self.process(&img, lens).map_err(|e| match e {
            Error::Image { message, .. } => Error::Image {
                path: path.to_path_buf(),
                message,
            },
            Error::Geometry(message) => Error::Image {
                path: path.to_path_buf(),
                message,
            },
            other => other,
        })
    }

    /// Every raft of a raw image (at most 1 in a seeding image, [`BENCH_RAFTS`] on a bench), encoded.
    /// The image must be 8-bit BGR at the size the lens was calibrated for.
    pub fn process(
        &mut self,
        img: &Mat,
        lens: &mut Lens,
    ) -> Result<(Vec<EncodedRaft>, StageTimes)> {
        if img.typ() != opencv::core::CV_8UC3
            || img.cols() != lens.width
            || img.rows() != lens.height
        {
            return Err(Error::Image {
                path: Default::default(),
                message: format!(
                    "{}x{} image with {} channel(s); the camera is calibrated for {}x{} colour",
                    img.cols(),
                    img.rows(),
                    img.channels(),
                    lens.width,
                    lens.height
                ),
            });
        }
        let mut times = StageTimes::default();
        let seeding = self.side == Side::Seeding;
        let a = &mut self.aligner;
        let (geo, vertex_model, most) = if seeding {
            (a.seeding_crop, &mut a.vertex_seeding, 1)
        } else {
            (a.growing_crop, &mut a.vertex_growing, BENCH_RAFTS)
        };

        let t = Instant::now();
        let und = lens.undistort(img)?;
        times.undistort = ms(t);

        let t = Instant::now();
        let aspect = (geo.cols as f64 + 2.0 * a.border) / (geo.rows as f64 + 2.0 * a.border);
        let found = align::detect_in_undistorted(&und, &mut a.box_model, &a.conf, aspect, most)?;
        times.bbox_nn = ms(t);

        let t = Instant::now();
        let fits = align::fit_found(img, lens, &found, vertex_model, &geo, a.border, &a.conf)?;
        times.vertex_nn = ms(t);

        let t = Instant::now();
        let rafts = fits
            .iter()
            .map(|f| {
                f.homography
                    .as_ref()
                    .map(|h| align::normalize(img, lens, h, &self.grid, self.cell_px))
                    .transpose()
            })
            .collect::<Result<Vec<_>>>()?;
        times.patch_extraction = ms(t);

        let t = Instant::now();
        // One run of the patch model for every reading of every raft.
        let readings: Vec<(&Mat, bool)> = rafts
            .iter()
            .flatten()
            .flat_map(|r| {
                let turned = seeding.then_some((r, true));
                std::iter::once((r, false)).chain(turned)
            })
            .collect();
        let mut features = self.encoder.features_batch(&readings)?.into_iter();
        let per = if seeding { 2 } else { 1 };
        let out: Vec<EncodedRaft> = fits
            .into_iter()
            .zip(rafts)
            .map(|(fit, raft)| {
                let f = match &raft {
                    Some(_) => features.by_ref().take(per).collect(),
                    None => vec![],
                };
                EncodedRaft {
                    fit,
                    raft,
                    features: f,
                }
            })
            .collect();
        // The first pass goes out with the capture: it belongs to the stage.
        for r in &out {
            self.codes(r, 0, Dim::F16)?;
        }
        times.matching_nn = ms(t);
        Ok((out, times))
    }

    /// The codes of pass `pass` at size `dim` of one raft, one per reading (empty when rejected).
    pub fn codes(&mut self, raft: &EncodedRaft, pass: u32, dim: Dim) -> Result<Vec<Vec<f32>>> {
        raft.features
            .iter()
            .map(|f| self.encoder.code(f, pass, dim))
            .collect()
    }
}
