//! `nqr-grower encode`: the grower pipeline on given images, once, without the network.
//!
//! It answers two questions on a robot: "does this camera image give rafts, and which
//! codes?" (the same codes the daemon would send) and "how long does each stage take
//! here?" (`--repeat`: the paper's Table III measured on the robot itself).

use std::path::{Path, PathBuf};

use nqr_core::policy::Dim;
use nqr_vision::camera::Lens;
use nqr_vision::models::Manifest;
use nqr_vision::pipeline::{Pipeline, Side, StageTimes};
use nqr_vision::runtime;
use serde::Serialize;

use crate::GrowerConfig;

/// One raft of an image as the daemon would see it.
#[derive(Serialize)]
pub struct RaftReport {
    pub slot: Option<u8>,
    pub accepted: bool,
    pub reason: String,
    pub score: f64,
    /// Raw-image corners, raft order.
    pub corners: Vec<[f64; 2]>,
    /// Pass p's 16-float code is `codes16[p]` (float32, before quantization).
    pub codes16: Vec<Vec<f32>>,
    pub codes128: Vec<Vec<f32>>,
}

#[derive(Serialize)]
pub struct ImageReport {
    pub image: PathBuf,
    pub rafts: Vec<RaftReport>,
    /// Median milliseconds per stage over the timed runs.
    pub median_ms: StageMs,
    pub timed_runs: usize,
}

#[derive(Serialize, Default)]
pub struct StageMs {
    pub undistort: f64,
    pub bbox_nn: f64,
    pub vertex_nn: f64,
    pub patch_extraction: f64,
    pub matching_nn: f64,
    pub total: f64,
}

#[derive(Serialize)]
pub struct Report {
    pub model: String,
    pub threads: usize,
    pub arch: &'static str,
    pub images: Vec<ImageReport>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

fn medians(t: &[StageTimes]) -> StageMs {
    let m = |f: fn(&StageTimes) -> f64| median(t.iter().map(f).collect());
    StageMs {
        undistort: m(|t| t.undistort),
        bbox_nn: m(|t| t.bbox_nn),
        vertex_nn: m(|t| t.vertex_nn),
        patch_extraction: m(|t| t.patch_extraction),
        matching_nn: m(|t| t.matching_nn),
        total: m(StageTimes::total),
    }
}

/// The grower's pipeline, lens and model set, as its configuration names them.
pub fn open(cfg: &GrowerConfig) -> anyhow::Result<(Pipeline, Lens, Manifest)> {
    let cal = nqr_core::dataset::CameraCalibration::load(&cfg.calibration)?;
    let rt = runtime::init(cfg.onnxruntime.as_deref())?;
    let manifest = Manifest::load(&cfg.models)?;
    let grid = manifest.grid_for(cfg.grid)?;
    let pipe = Pipeline::open(rt, &manifest, &grid, Side::Growing, cfg.threads)?;
    Ok((pipe, Lens::new(&cal)?, manifest))
}

/// Run the pipeline on each image: `passes` passes of codes per raft, and `repeat`
/// timed runs after one warm-up (0: the single run that gave the codes is reported).
pub fn encode(
    cfg: &GrowerConfig,
    images: &[PathBuf],
    passes: u32,
    repeat: usize,
) -> anyhow::Result<Report> {
    let (mut pipe, mut lens, manifest) = open(cfg)?;
    let mut out = vec![];
    for image in images {
        out.push(encode_one(
            cfg, &mut pipe, &mut lens, image, passes, repeat,
        )?);
    }
    Ok(Report {
        model: manifest.model_id()?,
        threads: cfg.threads,
        arch: std::env::consts::ARCH,
        images: out,
    })
}

fn encode_one(
    cfg: &GrowerConfig,
    pipe: &mut Pipeline,
    lens: &mut Lens,
    image: &Path,
    passes: u32,
    repeat: usize,
) -> anyhow::Result<ImageReport> {
    let (rafts, first) = pipe.process_file(image, lens)?;
    let mut times = vec![];
    for _ in 0..repeat {
        times.push(pipe.process_file(image, lens)?.1);
    }
    if times.is_empty() {
        times.push(first);
    }
    let mut reports = vec![];
    for r in &rafts {
        let slot = r
            .accepted()
            .then(|| cfg.bench_layout.raft_slot(&r.fit, lens.width, lens.height));
        let mut codes16 = vec![];
        let mut codes128 = vec![];
        for pass in 0..passes {
            // The grower reads each raft once, so there is one code per pass.
            codes16.extend(pipe.codes(r, pass, Dim::F16)?);
            codes128.extend(pipe.codes(r, pass, Dim::F128)?);
        }
        reports.push(RaftReport {
            slot,
            accepted: r.accepted(),
            reason: r.fit.reason.clone(),
            score: r.fit.score,
            corners: r.fit.corners.iter().map(|p| [p.x, p.y]).collect(),
            codes16,
            codes128,
        });
    }
    reports.sort_by_key(|r| r.slot);
    Ok(ImageReport {
        image: image.to_path_buf(),
        rafts: reports,
        median_ms: medians(&times),
        timed_runs: if repeat == 0 { 1 } else { repeat },
    })
}

#[cfg(test)]
mod tests {
    use super::median;

    #[test]
    fn median_of_odd_even_and_empty() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(vec![]), 0.0);
    }
}
