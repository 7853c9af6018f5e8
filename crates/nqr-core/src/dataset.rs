//! The farm dataset directory (docs/dataset.md), as the simulator writes it and as a
//! real farm exports its own captures and labels.
//!
//! A robot's pipeline may read `farm.json`, the camera calibrations and the images;
//! labels and truth are for training and scoring and are read by separate calls.

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize, de::DeserializeOwned};

use crate::{Error, RaftGrid, Result};

/// The dataset format version this code reads (the simulator's `DATASET_VERSION`).
pub const DATASET_VERSION: u32 = 1;
const FORMAT: &str = "nqr-farm";

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct FarmMeta {
    pub format: String,
    pub version: u32,
    pub grid: RaftGrid,
    pub bench: BenchLayout,
    pub robots: Vec<Robot>,
    pub captures: Vec<Capture>,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize)]
pub struct BenchLayout {
    pub rows: usize,
    pub cols: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Seeder,
    Grower,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct Robot {
    pub name: String,
    pub role: Role,
    pub camera: String,
    #[serde(default)]
    pub slots: Option<usize>,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct Capture {
    pub image: String,
    pub robot: String,
    pub time: String,
}

/// The lens models a calibration may name: OpenCV's pinhole model with its
/// distortion (`cv::calibrateCamera`) and its fisheye model (`cv::fisheye::calibrate`,
/// for lenses too wide for the pinhole model's polynomial).
pub const PINHOLE: &str = "opencv-pinhole";
pub const FISHEYE: &str = "opencv-fisheye";

/// OpenCV calibration of one robot's camera (docs/dataset.md).
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct CameraCalibration {
    pub model: String,
    pub width: u32,
    pub height: u32,
    #[serde(rename = "K")]
    pub k: [[f64; 3]; 3],
    pub dist: Vec<f64>,
}

impl CameraCalibration {
    /// Read and check a calibration file (errors name it).
    pub fn load(path: &Path) -> Result<Self> {
        let cal: CameraCalibration = read_json(path)?;
        cal.validate(path)?;
        Ok(cal)
    }

    /// The widest and tallest camera image a calibration may describe.
    pub const MAX_SIDE: u32 = 65_536;

    /// Reject calibrations OpenCV cannot use; `path` names the file in the error.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let bad = |m: String| Err(Error::dataset(path, m));
        if self.model != PINHOLE && self.model != FISHEYE {
            return bad(format!(
                "camera model {:?} is not supported (expected {PINHOLE:?} or {FISHEYE:?})",
                self.model
            ));
        }
        if !(1..=Self::MAX_SIDE).contains(&self.width)
            || !(1..=Self::MAX_SIDE).contains(&self.height)
        {
            return bad(format!(
                "image size must be 1 to {} pixels a side",
                Self::MAX_SIDE
            ));
        }
        if self.model == FISHEYE && self.dist.len() != 4 {
            return bad(format!(
                "dist has {} coefficients (OpenCV's fisheye model takes k1, k2, k3, k4)",
                self.dist.len()
            ));
        }
        if !matches!(self.dist.len(), 4 | 5 | 8 | 12 | 14) {
            return bad(format!(
                "dist has {} coefficients (OpenCV takes 4, 5, 8, 12 or 14)",
                self.dist.len()
            ));
        }
        let k = &self.k;
        if !(k[0][0] > 0.0 && k[1][1] > 0.0 && k[2] == [0.0, 0.0, 1.0]) {
            return bad("K must have positive focal lengths and a last row of 0 0 1".into());
        }
        if !self
            .dist
            .iter()
            .chain(k.iter().flatten())
            .all(|x| x.is_finite())
        {
            return bad("calibration holds a non-finite number".into());
        }
        let (w, h) = (f64::from(self.width) - 1.0, f64::from(self.height) - 1.0);
        if !((0.0..=w).contains(&k[0][2]) && (0.0..=h).contains(&k[1][2])) {
            return bad(format!(
                "K's principal point ({}, {}) lies outside the {} x {} image",
                k[0][2], k[1][2], self.width, self.height
            ));
        }
        if self.model == FISHEYE {
            // The undistorted image is a pinhole image: it holds only what lies less than
            // 90 degrees off the axis, and it must hold the image's edges (camera.rs).
            let d = &self.dist;
            let theta_d = |t: f64| {
                t * (1.0
                    + d[0] * t.powi(2)
                    + d[1] * t.powi(4)
                    + d[2] * t.powi(6)
                    + d[3] * t.powi(8))
            };
            let edge =
                ((k[0][2].max(w - k[0][2])) / k[0][0]).max((k[1][2].max(h - k[1][2])) / k[1][1]);
            if edge >= theta_d(0.49 * std::f64::consts::PI) {
                return bad(format!(
                    "the fisheye lens sees its image's edge {:.0} degrees or more off the axis: the \
                     pipeline undistorts to a pinhole image, which holds less than 90",
                    0.49 * 180.0
                ));
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct SeedingLabel {
    pub image: String,
    pub robot: String,
    pub raft: String,
    pub time: String,
    pub corners: Vec<[f64; 2]>,
    pub vertices: Vec<[f64; 2]>,
    /// Per seed: image x, y, then raft-frame u, v.
    #[serde(default)]
    pub seeds: Vec<[f64; 4]>,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct GrowingLabel {
    pub image: String,
    pub robot: String,
    pub capture: u32,
    pub time: String,
    pub rafts: Vec<RaftLabel>,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct RaftLabel {
    pub slot: usize,
    pub rotated_180: bool,
    pub corners: Vec<[f64; 2]>,
    pub vertices: Vec<[f64; 2]>,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct Pair {
    pub seeding: String,
    pub grower: String,
    pub slot: usize,
    pub rotated_180: bool,
}

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct Correspondence {
    pub pairs: Vec<Pair>,
    pub grow_rafts_without_seeding_image: Vec<String>,
    pub seeding_rafts_never_placed: Vec<String>,
}

/// An opened dataset directory.
#[derive(Debug, Clone)]
pub struct Farm {
    pub root: PathBuf,
    pub meta: FarmMeta,
}

/// Counts of a dataset, for `nqr-tools dataset-info` and sanity checks.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct Summary {
    pub seeders: usize,
    pub growers: usize,
    pub seeding_images: usize,
    pub bench_images: usize,
    pub grid: RaftGrid,
    pub labelled_seeding_images: usize,
    pub labelled_bench_images: usize,
    pub labelled_grow_rafts: usize,
    pub labelled_seeds: usize,
}

impl Farm {
    pub fn open(root: impl AsRef<Path>) -> Result<Farm> {
        let root = root.as_ref().to_path_buf();
        let path = root.join("farm.json");
        let meta: FarmMeta = read_json(&path)?;
        if meta.format != FORMAT {
            return Err(Error::dataset(
                &path,
                format!("format is {:?}, expected {FORMAT:?}", meta.format),
            ));
        }
        if meta.version != DATASET_VERSION {
            return Err(Error::dataset(
                &path,
                format!(
                    "dataset version {} but this build reads version {DATASET_VERSION}",
                    meta.version
                ),
            ));
        }
        RaftGrid::new(meta.grid.rows, meta.grid.cols)
            .map_err(|e| Error::dataset(&path, e.to_string()))?;
        for c in &meta.captures {
            if !meta.robots.iter().any(|r| r.name == c.robot) {
                return Err(Error::dataset(
                    &path,
                    format!("capture {} names unknown robot {:?}", c.image, c.robot),
                ));
            }
        }
        Ok(Farm { root, meta })
    }

    pub fn grid(&self) -> RaftGrid {
        self.meta.grid
    }

    pub fn robots(&self, role: Role) -> impl Iterator<Item = &Robot> {
        self.meta.robots.iter().filter(move |r| r.role == role)
    }

    pub fn camera(&self, robot: &str) -> Result<CameraCalibration> {
        let r = self
            .meta
            .robots
            .iter()
            .find(|r| r.name == robot)
            .ok_or_else(|| {
                Error::dataset(
                    self.root.join("farm.json"),
                    format!("no robot named {robot:?}"),
                )
            })?;
        CameraCalibration::load(&self.root.join(&r.camera))
    }

    /// Seeding labels, each checked against the grid.
    pub fn seeding_labels(&self) -> Result<Vec<SeedingLabel>> {
        let path = self.root.join("labels/seeding.jsonl");
        let labels: Vec<SeedingLabel> = read_jsonl(&path)?;
        for (n, l) in labels.iter().enumerate() {
            self.check_raft(&path, n + 1, &l.corners, &l.vertices)?;
        }
        Ok(labels)
    }

    /// Growing labels, each checked against the grid and the bench.
    pub fn growing_labels(&self) -> Result<Vec<GrowingLabel>> {
        let path = self.root.join("labels/growing.jsonl");
        let labels: Vec<GrowingLabel> = read_jsonl(&path)?;
        let slots = self.meta.bench.rows * self.meta.bench.cols;
        for (n, l) in labels.iter().enumerate() {
            for r in &l.rafts {
                if r.slot >= slots {
                    let msg = format!("slot {} outside a bench of {slots}", r.slot);
                    return Err(Error::dataset(
                        path.clone(),
                        format!("line {}: {msg}", n + 1),
                    ));
                }
                self.check_raft(&path, n + 1, &r.corners, &r.vertices)?;
            }
        }
        Ok(labels)
    }

    pub fn correspondence(&self) -> Result<Correspondence> {
        read_json(&self.root.join("truth/correspondence.json"))
    }

    /// Whether `labels/NAME` is there (a link counts, dangling or not: reading it then
    /// says what is wrong). Training and scoring need the label files; a farm's own
    /// images come without them until `nqr-train label` writes them.
    pub fn has_labels(&self, name: &str) -> bool {
        fs::symlink_metadata(self.root.join("labels").join(name)).is_ok()
    }

    pub fn summary(&self) -> Result<Summary> {
        // An unlabelled farm is summarized as one: nothing labelled.
        let seeding = match self.has_labels("seeding.jsonl") {
            true => self.seeding_labels()?,
            false => Vec::new(),
        };
        let growing = match self.has_labels("growing.jsonl") {
            true => self.growing_labels()?,
            false => Vec::new(),
        };
        let by_role = |role| {
            self.meta
                .captures
                .iter()
                .filter(|c| {
                    self.meta
                        .robots
                        .iter()
                        .any(|r| r.name == c.robot && r.role == role)
                })
                .count()
        };
        Ok(Summary {
            seeders: self.robots(Role::Seeder).count(),
            growers: self.robots(Role::Grower).count(),
            seeding_images: by_role(Role::Seeder),
            bench_images: by_role(Role::Grower),
            grid: self.grid(),
            labelled_seeding_images: seeding.len(),
            labelled_bench_images: growing.len(),
            labelled_grow_rafts: growing
                .iter()
                .filter(|l| l.capture == 0)
                .map(|l| l.rafts.len())
                .sum(),
            labelled_seeds: seeding.iter().map(|l| l.seeds.len()).sum(),
        })
    }

    fn check_raft(
        &self,
        path: &Path,
        line: usize,
        corners: &[[f64; 2]],
        vertices: &[[f64; 2]],
    ) -> Result<()> {
        let g = self.grid();
        let fail = |m: String| Err(Error::dataset(path, format!("line {line}: {m}")));
        if corners.len() != 4 {
            return fail(format!("{} raft corners, expected 4", corners.len()));
        }
        if vertices.len() != g.vertex_count() {
            return fail(format!(
                "{} grid vertices, expected {} for a {}x{} grid",
                vertices.len(),
                g.vertex_count(),
                g.rows,
                g.cols
            ));
        }
        if !corners
            .iter()
            .chain(vertices)
            .flatten()
            .all(|x| x.is_finite())
        {
            return fail("non-finite coordinate".into());
        }
        Ok(())
    }
}

fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Json {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn read_jsonl<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l).map_err(|e| Error::Json {
                path: path.to_path_buf(),
                message: format!("line {}: {e}", n + 1),
            })
        })
        .collect()
}
