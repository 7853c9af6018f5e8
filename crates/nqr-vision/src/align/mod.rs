//! Alignment: from a raw image to normalized raft images (paper §III-B).
//!
//! Python's reference is `python-train/nqr_train/align.py`. The network-driven steps
//! in the order they run: the BBox NN's corners grouped into rafts (`detect`), the
//! crop, the Vertex NN's peaks and the iterative grid fit (`fit`), then the normalized
//! raft image (`normalize`), which labelled vertices reach directly (docs/models.md,
//! "The alignment networks"). Everything is re-exported here: `align::X` is the path.

mod detect;
mod fit;
mod normalize;

pub use detect::{
    Found, GUESS_INLIERS, GUESS_REACH, GUESS_THRESHOLD, ONE_RAFT_PEAKS, ONE_RAFT_THRESHOLD, Peak,
    STRIDE, STRONG_PEAK, bench_guesses, box_input_size, decode, detect_in_undistorted,
    detect_rafts, group_corners, image_order, largest_raft, raft_order, rafts_from_box,
};
pub use fit::{CropGeometry, RaftFit, fit_raft, outline, ransac_cells};
pub use normalize::{normalize, normalized_to_raft, raft_from_label_vertices};

use ndarray::{Array4, Ix3};
use opencv::core::{self, Mat};
use opencv::prelude::*;

use crate::camera::Lens;
use crate::models::Model;
use nqr_core::grid::RaftGrid;
use nqr_core::{Error, Result};

fn cv(e: opencv::Error) -> Error {
    Error::Geometry(format!("OpenCV: {e}"))
}

/// Settings of the alignment (the Python reference's `AlignConf`).
#[derive(Debug, Clone, Copy)]
pub struct AlignConf {
    pub box_scale: u32,
    pub box_threshold: f64,
    pub vertex_threshold: f64,
    /// Cells: a peak farther from every grid vertex is spurious.
    pub vertex_assign: f64,
    /// RANSAC threshold in cells (scaled by the raft's size in the image).
    pub ransac_cells: f64,
    /// Share of grid vertices that must be found and agree.
    pub min_inliers: f64,
    pub fit_rounds: u32,
}

impl Default for AlignConf {
    fn default() -> Self {
        Self {
            box_scale: 4,
            box_threshold: 0.2,
            vertex_threshold: 0.3,
            vertex_assign: 0.35,
            ransac_cells: 0.08,
            min_inliers: 0.5,
            fit_rounds: 3,
        }
    }
}

/// An 8-bit, 3-channel image -> the networks' input [1, H, W, 3] float32 (0..255).
pub fn to_input(img: &Mat) -> Result<Array4<f32>> {
    let img = img.try_clone().map_err(cv)?; // a continuous copy
    if img.typ() != core::CV_8UC3 {
        return Err(Error::Geometry("expected an 8-bit BGR image".into()));
    }
    let (h, w) = (img.rows() as usize, img.cols() as usize);
    let data: Vec<f32> = img
        .data_bytes()
        .map_err(cv)?
        .iter()
        .map(|&b| f32::from(b))
        .collect();
    Array4::from_shape_vec((1, h, w, 3), data).map_err(|e| Error::Geometry(e.to_string()))
}

fn run3(model: &mut Model, input: &Array4<f32>) -> Result<ndarray::Array3<f32>> {
    let out = model.run(input.view().into_dyn())?;
    let shape = out.shape().to_vec();
    if shape.len() != 4 || shape[0] != 1 {
        return Err(Error::model(
            &model.file,
            format!("expected output [1, C, h, w], got {shape:?}"),
        ));
    }
    out.index_axis_move(ndarray::Axis(0), 0)
        .into_dimensionality::<Ix3>()
        .map_err(|e| Error::Geometry(e.to_string()))
}

/// Every raft in a raw image, at most `max_rafts` (10 on a bench, 1 in a seeding image).
#[allow(clippy::too_many_arguments)]
pub fn align_image(
    img: &Mat,
    lens: &mut Lens,
    box_model: &mut Model,
    vertex_model: &mut Model,
    geo: &CropGeometry,
    border: f64,
    conf: &AlignConf,
    max_rafts: usize,
) -> Result<Vec<RaftFit>> {
    let aspect = (geo.cols as f64 + 2.0 * border) / (geo.rows as f64 + 2.0 * border);
    let found = detect_rafts(img, lens, box_model, conf, aspect, max_rafts)?;
    fit_found(img, lens, &found, vertex_model, geo, border, conf)
}

/// The grids of an image's rafts; a guessed raft whose grid does not fit, with at least
/// [`GUESS_INLIERS`] of its vertices, was nothing.
pub fn fit_found(
    img: &Mat,
    lens: &mut Lens,
    found: &Found,
    vertex_model: &mut Model,
    geo: &CropGeometry,
    border: f64,
    conf: &AlignConf,
) -> Result<Vec<RaftFit>> {
    let mut fits = found
        .rafts
        .iter()
        .map(|(c, _)| fit_raft(img, lens, c, vertex_model, geo, border, conf))
        .collect::<Result<Vec<_>>>()?;
    for c in &found.guesses {
        match fit_raft(img, lens, c, vertex_model, geo, border, conf) {
            Ok(fit) if fit.homography.is_some() && fit.score >= GUESS_INLIERS => fits.push(fit),
            Ok(_) | Err(Error::Geometry(_)) => {} // a degenerate guess is no raft either
            Err(e) => return Err(e),
        }
    }
    Ok(fits)
}

/// The alignment networks of an exported model set, with the settings their manifest gives.
pub struct Aligner {
    pub(crate) box_model: Model,
    pub(crate) vertex_seeding: Model,
    pub(crate) vertex_growing: Model,
    pub conf: AlignConf,
    pub border: f64,
    pub seeding_crop: CropGeometry,
    pub growing_crop: CropGeometry,
}

impl Aligner {
    /// Load `box.onnx`, `vertex_S.onnx` and `vertex_G.onnx`; their metadata must give
    /// `box_scale`, `border` and `crop_ppc`.
    pub fn open(
        rt: &crate::runtime::Runtime,
        manifest: &crate::models::Manifest,
        grid: &RaftGrid,
        threads: usize,
    ) -> Result<Self> {
        let open = |f: &str| Model::open(rt, manifest, f, "image", "heatmaps", threads);
        let meta =
            |f: &str, k: &str| -> Result<serde_json::Value> {
                manifest.entry(f)?.meta.get(k).cloned().ok_or_else(|| {
                    Error::model(manifest.dir.join(f), format!("manifest gives no {k}"))
                })
            };
        let num = |f: &str, k: &str| -> Result<f64> {
            meta(f, k)?.as_f64().ok_or_else(|| {
                Error::model(
                    manifest.dir.join(f),
                    format!("manifest's {k} is not a number"),
                )
            })
        };
        let crop = |f: &str| -> Result<CropGeometry> {
            Ok(CropGeometry {
                rows: grid.rows,
                cols: grid.cols,
                ppc: num(f, "crop_ppc")? as u32,
                margin: 1.0,
            })
        };
        Ok(Self {
            box_model: open("box.onnx")?,
            vertex_seeding: open("vertex_S.onnx")?,
            vertex_growing: open("vertex_G.onnx")?,
            conf: AlignConf {
                box_scale: num("box.onnx", "box_scale")? as u32,
                ..Default::default()
            },
            border: num("box.onnx", "border")?,
            seeding_crop: crop("vertex_S.onnx")?,
            growing_crop: crop("vertex_G.onnx")?,
        })
    }

    /// Every raft of a seeding image (at most one) or a bench image (at most ten).
    pub fn align(&mut self, img: &Mat, lens: &mut Lens, seeding: bool) -> Result<Vec<RaftFit>> {
        let (vertex, geo, most) = if seeding {
            (&mut self.vertex_seeding, &self.seeding_crop, 1)
        } else {
            (&mut self.vertex_growing, &self.growing_crop, 10)
        };
        align_image(
            img,
            lens,
            &mut self.box_model,
            vertex,
            geo,
            self.border,
            &self.conf,
            most,
        )
    }
}

/// Each robot's lens, made once (its undistortion maps are cached inside).
#[derive(Default)]
pub struct Lenses(std::collections::HashMap<String, Lens>);

impl Lenses {
    pub fn get(&mut self, farm: &nqr_core::dataset::Farm, robot: &str) -> Result<&mut Lens> {
        if !self.0.contains_key(robot) {
            let lens = Lens::new(&farm.camera(robot)?)?;
            self.0.insert(robot.to_string(), lens);
        }
        Ok(self.0.get_mut(robot).expect("inserted above"))
    }
}
