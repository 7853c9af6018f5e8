//! Encoding (paper §III-D): a normalized raft -> the feature of every cell (the patch
//! model, once per raft) -> per pass, the P features at that pass's locations -> the
//! pass's 16- or 128-float code (an ensembler, unit length).

use ndarray::{Array2, Array4, Axis, Ix3};
use opencv::core::{self, Mat};
use opencv::prelude::*;

use crate::align::to_input;
use crate::models::{Manifest, Model};
use crate::runtime::Runtime;
use nqr_core::locations::{PROTOCOL_SEED, pass_locations};
use nqr_core::policy::Dim;
use nqr_core::{Error, Result};

/// One robot side's matching networks (`S`: seeding, `G`: growing).
pub struct Encoder {
    patches: Model,
    ens16: Model,
    ens128: Model,
    /// P, the cells per pass.
    pub per_pass: usize,
    pub cells: usize,
}

impl Encoder {
    pub fn open(rt: &Runtime, manifest: &Manifest, side: &str, threads: usize) -> Result<Self> {
        let file = format!("matching_{side}_patches.onnx");
        let entry = manifest.entry(&file)?;
        let meta = |k: &str| {
            entry.meta_u64(k).ok_or_else(|| {
                Error::model(manifest.dir.join(&file), format!("manifest gives no {k}"))
            })
        };
        let (p, rows, cols) = (meta("patches")?, meta("grid_rows")?, meta("grid_cols")?);
        Ok(Self {
            patches: Model::open(rt, manifest, &file, "raft", "features", threads)?,
            ens16: Model::open(
                rt,
                manifest,
                &format!("matching_{side}_ens16.onnx"),
                "features",
                "embedding",
                threads,
            )?,
            ens128: Model::open(
                rt,
                manifest,
                &format!("matching_{side}_ens128.onnx"),
                "features",
                "embedding",
                threads,
            )?,
            per_pass: p as usize,
            cells: (rows * cols) as usize,
        })
    }

    /// Features of every cell [cells x D] of a normalized raft (and of it turned 180° when `turned`).
    pub fn features(&mut self, raft: &Mat, turned: bool) -> Result<Array2<f32>> {
        let mut f = self.features_batch(&[(raft, turned)])?;
        Ok(f.remove(0))
    }

    /// [`Encoder::features`] of several readings in one run of the patch model.
    pub fn features_batch(&mut self, readings: &[(&Mat, bool)]) -> Result<Vec<Array2<f32>>> {
        if readings.is_empty() {
            return Ok(vec![]);
        }
        let inputs = readings
            .iter()
            .map(|(raft, turned)| {
                let img = if *turned {
                    let mut t = Mat::default();
                    core::rotate(raft, &mut t, core::ROTATE_180)
                        .map_err(|e| Error::Geometry(e.to_string()))?;
                    t
                } else {
                    raft.try_clone()
                        .map_err(|e| Error::Geometry(e.to_string()))?
                };
                to_input(&img)
            })
            .collect::<Result<Vec<Array4<f32>>>>()?;
        let views: Vec<_> = inputs.iter().map(|x| x.view()).collect();
        let x =
            ndarray::concatenate(Axis(0), &views).map_err(|e| Error::Geometry(e.to_string()))?;
        let f = self.patches.run(x.view().into_dyn())?;
        let f = f
            .into_dimensionality::<Ix3>()
            .map_err(|e| Error::Geometry(e.to_string()))?;
        Ok(f.outer_iter().map(|a| a.to_owned()).collect())
    }

    /// The code of pass `pass` at size `dim` from a raft's cell features.
    pub fn code(&mut self, features: &Array2<f32>, pass: u32, dim: Dim) -> Result<Vec<f32>> {
        let loc = pass_locations(pass, self.cells, self.per_pass, PROTOCOL_SEED)?;
        let picked = features.select(Axis(0), &loc).insert_axis(Axis(0));
        let model = match dim {
            Dim::F16 => &mut self.ens16,
            Dim::F128 => &mut self.ens128,
        };
        Ok(model
            .run(picked.view().into_dyn())?
            .iter()
            .copied()
            .collect())
    }
}
