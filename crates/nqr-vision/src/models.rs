//! The exported models (`models/`, docs/models.md): found through `manifest.json`,
//! checked against their sha256 and ONNX metadata before use, run through ONNX Runtime.
//!
//! A model that does not match its manifest (a stale copy, a truncated download, a
//! file from another training run) is a start-up error naming the file, never a
//! wrong answer later.

use std::path::{Path, PathBuf};

use ndarray::{ArrayD, ArrayViewD};
use ort::session::Session;
use ort::value::TensorRef;
use serde::Deserialize;
use sha2::{Digest, Sha256};

use crate::runtime::Runtime;
use nqr_core::{Error, Result};

/// The model version this code was written against (`model_version` in the manifest).
pub const MODEL_VERSION: &str = "nqr-0.2";

/// The networks whose weights make the codes: two model sets that differ in any of
/// them must never compare codes (docs/protocol.md, "Model identity").
pub const CODE_FILES: [&str; 6] = [
    "matching_S_patches.onnx",
    "matching_S_ens16.onnx",
    "matching_S_ens128.onnx",
    "matching_G_patches.onnx",
    "matching_G_ens16.onnx",
    "matching_G_ens128.onnx",
];

#[derive(Debug, Clone, Deserialize)]
pub struct ModelEntry {
    pub file: String,
    pub sha256: String,
    pub flops_per_call: u64,
    /// (width, height) of the input the robot feeds (keypoint models).
    #[serde(default)]
    pub input_size: Option<[u32; 2]>,
    /// Everything else: the ONNX metadata (kind, side, patches, dim, grid, ...).
    #[serde(flatten)]
    pub meta: serde_json::Map<String, serde_json::Value>,
}

impl ModelEntry {
    pub fn meta_u64(&self, key: &str) -> Option<u64> {
        self.meta.get(key).and_then(|v| v.as_u64())
    }
}

#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    pub model_version: String,
    pub models: Vec<ModelEntry>,
    #[serde(default)]
    pub grower_flops_per_bench: Option<u64>,
    #[serde(skip)]
    pub dir: PathBuf,
}

impl Manifest {
    /// Read `dir/manifest.json` and check it is of this code's model version.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let mut m: Manifest = serde_json::from_str(&text).map_err(|e| Error::Json {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if m.model_version != MODEL_VERSION {
            return Err(Error::model(
                &path,
                format!(
                    "model version {:?}, this build needs {MODEL_VERSION:?} (export matching models)",
                    m.model_version
                ),
            ));
        }
        m.dir = dir.to_path_buf();
        Ok(m)
    }

    /// What robots stamp on every message, the seeder's database and the grower's state:
    /// the model version and the codes' networks, `nqr-0.2+<12 hex>`, the hex the first
    /// of sha256 over the [`CODE_FILES`]' sha256s, each followed by a newline. Sets of
    /// other matching networks (an adapted set beside the one it was adapted from) get
    /// other identities, so their codes are refused, never mixed.
    pub fn model_id(&self) -> Result<String> {
        let mut h = Sha256::new();
        for f in CODE_FILES {
            h.update(self.entry(f)?.sha256.as_bytes());
            h.update(b"\n");
        }
        let hex: String = h
            .finalize()
            .iter()
            .take(6)
            .map(|b| format!("{b:02x}"))
            .collect();
        Ok(format!("{}+{hex}", self.model_version))
    }

    /// The raft grid the models were trained for (the patch models' metadata).
    pub fn grid(&self) -> Result<nqr_core::RaftGrid> {
        let file = "matching_S_patches.onnx";
        let e = self.entry(file)?;
        match (e.meta_u64("grid_rows"), e.meta_u64("grid_cols")) {
            (Some(r), Some(c)) => nqr_core::RaftGrid::new(r as usize, c as usize),
            _ => Err(Error::model(
                self.dir.join(file),
                "manifest gives no grid_rows / grid_cols",
            )),
        }
    }

    /// The grid a robot works on: the farm's (`[rows, cols]` from its config) once these
    /// models are checked to serve it, or the models' own when the config names none.
    pub fn grid_for(&self, farm: Option<[usize; 2]>) -> Result<nqr_core::RaftGrid> {
        match farm {
            None => self.grid(),
            Some([rows, cols]) => {
                let grid = nqr_core::RaftGrid::new(rows, cols)?;
                self.check_serves(&grid)?;
                Ok(grid)
            }
        }
    }

    /// Refuse a farm whose raft grid is not the one these models were trained for: the
    /// vertex networks and the patch locations are drawn for one grid.
    pub fn check_serves(&self, grid: &nqr_core::RaftGrid) -> Result<()> {
        let served = self.grid()?;
        if (served.rows, served.cols) != (grid.rows, grid.cols) {
            return Err(Error::model(
                self.dir.join("manifest.json"),
                format!(
                    "these models serve {} x {} rafts, not the farm's {} x {}: train or adapt a \
                     model set for this grid (docs/models.md, \"Any farm\")",
                    served.rows, served.cols, grid.rows, grid.cols
                ),
            ));
        }
        Ok(())
    }

    pub fn entry(&self, file: &str) -> Result<&ModelEntry> {
        self.models
            .iter()
            .find(|e| e.file == file)
            .ok_or_else(|| Error::model(self.dir.join("manifest.json"), format!("lists no {file}")))
    }

    /// The path of `file`, after checking its sha256 against the manifest.
    pub fn verified_path(&self, file: &str) -> Result<PathBuf> {
        let entry = self.entry(file)?;
        let path = self.dir.join(file);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let digest = Sha256::digest(&bytes);
        let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
        if hex != entry.sha256 {
            return Err(Error::model(
                &path,
                format!(
                    "sha256 {hex} differs from manifest.json ({}): stale or damaged file",
                    entry.sha256
                ),
            ));
        }
        Ok(path)
    }
}

/// One ONNX model with a single input and a single output, checked at load.
pub struct Model {
    pub file: String,
    path: PathBuf,
    session: Session,
    input: String,
    output: String,
}

impl Model {
    /// Load `file` of `manifest`, whose input and output must be named `input` and `output`.
    pub fn open(
        rt: &Runtime,
        manifest: &Manifest,
        file: &str,
        input: &str,
        output: &str,
        threads: usize,
    ) -> Result<Self> {
        let path = manifest.verified_path(file)?;
        let err = |m: String| Error::model(&path, m);
        let session = Session::builder(&rt.environment)
            .and_then(|b| Ok(b.with_intra_threads(threads)?))
            .and_then(|mut b| b.commit_from_file(&path))
            .map_err(|e| err(format!("ONNX Runtime cannot load it: {e}")))?;
        let names = |o: &[ort::value::Outlet]| -> Vec<String> {
            o.iter().map(|x| x.name().to_string()).collect()
        };
        let (ins, outs) = (names(session.inputs()), names(session.outputs()));
        if ins != [input] || outs != [output] {
            return Err(err(format!(
                "expected input [{input}] and output [{output}], the file has {ins:?} and {outs:?}"
            )));
        }
        let version = session
            .metadata()
            .ok()
            .and_then(|m| m.custom("model_version"));
        if version.as_deref() != Some(manifest.model_version.as_str()) {
            return Err(err(format!(
                "metadata model_version {version:?}, manifest says {:?}",
                manifest.model_version
            )));
        }
        Ok(Self {
            file: file.to_string(),
            path,
            session,
            input: input.to_string(),
            output: output.to_string(),
        })
    }

    /// Run on one input tensor (float32, the shape the contract gives).
    pub fn run(&mut self, x: ArrayViewD<'_, f32>) -> Result<ArrayD<f32>> {
        let path = self.path.clone();
        let err = move |m: String| Error::model(&path, m);
        let tensor = TensorRef::from_array_view(x).map_err(|e| err(e.to_string()))?;
        let outputs = self
            .session
            .run(ort::inputs![self.input.as_str() => tensor])
            .map_err(|e| err(format!("inference failed: {e}")))?;
        let y = outputs[self.output.as_str()]
            .try_extract_array::<f32>()
            .map_err(|e| err(e.to_string()))?;
        Ok(y.to_owned())
    }
}
