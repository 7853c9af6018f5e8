//! The grower's configuration: `/etc/nqr/grower.toml`, then `NQR_*` environment
//! variables, then command-line flags (the binary collects the last two into
//! [`Overrides`]). Every check names the key it is about.

use std::path::{Path, PathBuf};

use nqr_core::dataset::CameraCalibration;
use nqr_core::health::AlignmentAlarm;
use nqr_core::quant::Quant;
use nqr_core::{Error, Result};
use nqr_node::config::{NetworkConfig, check_robot_name, load_toml};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GrowerConfig {
    /// This grower's name on the farm, e.g. "G042" (the dataset's robot name).
    pub bench: String,
    /// Directory the camera software writes bench captures into.
    pub camera_dir: PathBuf,
    /// The camera's calibration (docs/dataset.md, cameras/*.json).
    pub calibration: PathBuf,
    /// Directory holding models/manifest.json and the ONNX files.
    pub models: PathBuf,
    /// The farm's raft grid, `[rows, cols]` (farm.json's `grid`): the daemon refuses to
    /// start with models that do not serve it. Unset: the models' grid.
    #[serde(default)]
    pub grid: Option<[usize; 2]>,
    /// ONNX Runtime shared library; unset means $ORT_DYLIB_PATH.
    #[serde(default)]
    pub onnxruntime: Option<PathBuf>,
    /// Code format on the wire: "int8" (measured lossless, docs/results.md), "f16", "f32".
    #[serde(default = "default_format")]
    pub format: Quant,
    /// ONNX Runtime threads per model.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// How often the camera directory is looked at.
    #[serde(default = "default_poll_ms")]
    pub poll_ms: u64,
    /// Re-announce the latest capture this often, so seeders that (re)start or a
    /// router that comes back hear about it without waiting for the next capture.
    #[serde(default = "default_announce_every_s")]
    pub announce_every_s: u64,
    /// Captures whose features stay in memory to answer late requests.
    #[serde(default = "default_keep_captures")]
    pub keep_captures: usize,
    /// Measure each raft's growth over the captures and publish it (nqr/v1/growth/<bench>).
    #[serde(default = "yes")]
    pub publish_growth: bool,
    /// What plant pixels are taken from: `network` (the models' plant network, for the
    /// crops it was trained on) or `soil-contrast` (what stands out of the raft's own
    /// soil and walls, for crops and light it never saw; docs/deploy.md).
    #[serde(default)]
    pub plant_cover: nqr_vision::growth::PlantCover,
    /// What the grower did and how its rafts align, as JSON, rewritten after every
    /// capture (unset: not written).
    #[serde(default)]
    pub status_file: Option<PathBuf>,
    /// `nqr-grower status` reports the camera quiet when the newest capture is this many
    /// hours old by this robot's clock.
    #[serde(default = "default_quiet_camera_hours")]
    pub quiet_camera_hours: f64,
    /// What the grower has published, kept across restarts (`journal`): a restart
    /// neither encodes nor publishes it again (growth is replayed from the kept
    /// homographies, requests answered from the kept features), and files not named by
    /// number keep their capture numbers. Unset: every start encodes and publishes anew.
    #[serde(default)]
    pub state_file: Option<PathBuf>,
    /// When the grower says its models do not fit the bench's images.
    #[serde(default)]
    pub alignment: AlignmentAlarm,
    #[serde(default)]
    pub bench_layout: BenchLayout,
    #[serde(default)]
    pub network: NetworkConfig,
}

/// Where the bench's slots lie in the camera image: slot = row * cols + col, the
/// slot nearest to a raft's centre (raw image pixels).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct BenchLayout {
    pub rows: u32,
    pub cols: u32,
    /// Distance between neighbouring slot centres in image pixels (x, y): a regular
    /// grid, which a straight-on pinhole camera sees.
    #[serde(default = "default_pitch")]
    pub pitch_px: [f64; 2],
    /// Centre of the slot grid in image pixels; default: the image centre.
    #[serde(default)]
    pub centre_px: Option<[f64; 2]>,
    /// Every slot's centre in image pixels, row-major (`nqr-grower layout` measures
    /// them from a capture of a full bench); replaces the grid of `pitch_px` for
    /// cameras that do not see the bench as one: a fisheye, a tilted mount.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub centres_px: Option<Vec<[f64; 2]>>,
}

fn default_pitch() -> [f64; 2] {
    [216.0, 312.0]
}

impl Default for BenchLayout {
    fn default() -> Self {
        Self {
            rows: 2,
            cols: 5,
            pitch_px: default_pitch(),
            centre_px: None,
            centres_px: None,
        }
    }
}

/// The centroid of a fitted raft's grid vertices, in raw image pixels.
pub fn raft_centre(fit: &nqr_vision::align::RaftFit) -> [f64; 2] {
    let n = fit.vertices.len().max(1) as f64;
    [
        fit.vertices.iter().map(|p| p.x).sum::<f64>() / n,
        fit.vertices.iter().map(|p| p.y).sum::<f64>() / n,
    ]
}

impl BenchLayout {
    /// The slot of a raft centred at `c` in a `width` x `height` image.
    pub fn slot(&self, c: [f64; 2], width: i32, height: i32) -> u8 {
        if let Some(centres) = &self.centres_px {
            let d = |p: &[f64; 2]| (p[0] - c[0]).hypot(p[1] - c[1]);
            let nearest =
                (0..centres.len()).min_by(|&a, &b| d(&centres[a]).total_cmp(&d(&centres[b])));
            return nearest.unwrap_or(0).min(255) as u8;
        }
        let centre = self
            .centre_px
            .unwrap_or([f64::from(width) / 2.0, f64::from(height) / 2.0]);
        let pick = |v: f64, k: usize, n: u32| {
            let x = (v - centre[k]) / self.pitch_px[k] + (f64::from(n) - 1.0) / 2.0;
            x.round().clamp(0.0, f64::from(n) - 1.0) as u32
        };
        (pick(c[1], 1, self.rows) * self.cols + pick(c[0], 0, self.cols)).min(255) as u8
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: String| {
            Err(Error::ConfigValue {
                key: "bench_layout".into(),
                message: m,
            })
        };
        let slots = self.rows.saturating_mul(self.cols);
        if self.rows == 0 || self.cols == 0 || slots > 256 {
            return bad("rows and cols must be 1.. with at most 256 slots".into());
        }
        if !self.pitch_px.iter().all(|p| *p > 0.0) {
            return bad("pitch_px must be positive".into());
        }
        if let Some(c) = &self.centres_px {
            if c.len() != slots as usize {
                return bad(format!(
                    "centres_px has {} slot centres, rows x cols is {slots}",
                    c.len()
                ));
            }
            if !c.iter().flatten().all(|v| v.is_finite()) {
                return bad("centres_px must be finite pixel positions".into());
            }
            for (i, a) in c.iter().enumerate() {
                if let Some(j) = c[..i].iter().position(|b| b == a) {
                    return bad(format!(
                        "slots {j} and {i} of centres_px are the same point"
                    ));
                }
            }
        }
        Ok(())
    }

    /// The slot of a fitted raft (the one nearest its [`raft_centre`]).
    pub fn raft_slot(&self, fit: &nqr_vision::align::RaftFit, width: i32, height: i32) -> u8 {
        self.slot(raft_centre(fit), width, height)
    }
}

fn yes() -> bool {
    true
}
fn default_format() -> Quant {
    Quant::DEFAULT
}
fn default_threads() -> usize {
    2
}
fn default_poll_ms() -> u64 {
    1000
}
fn default_announce_every_s() -> u64 {
    30
}
fn default_keep_captures() -> usize {
    8
}

/// Values from the environment or flags that replace the file's.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub bench: Option<String>,
    pub camera_dir: Option<PathBuf>,
    pub connect: Option<Vec<String>>,
}

fn default_quiet_camera_hours() -> f64 {
    48.0
}

impl GrowerConfig {
    pub fn load(path: &Path, overrides: &Overrides) -> Result<Self> {
        let mut cfg: GrowerConfig = load_toml(path)?;
        cfg.apply(overrides);
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn apply(&mut self, o: &Overrides) {
        if let Some(b) = &o.bench {
            self.bench = b.clone();
        }
        if let Some(d) = &o.camera_dir {
            self.camera_dir = d.clone();
        }
        if let Some(c) = &o.connect {
            self.network.connect = c.clone();
        }
        // On the network the robot is its bench name.
        self.network.user = Some(self.bench.clone());
    }

    /// Checks that need nothing but the values; files are checked by [`Self::check_files`].
    pub fn validate(&self) -> Result<()> {
        check_robot_name("bench", &self.bench)?;
        self.bench_layout.validate()?;
        if self.threads == 0 || self.poll_ms == 0 || self.keep_captures == 0 {
            return Err(Error::ConfigValue {
                key: "threads / poll_ms / keep_captures".into(),
                message: "must be at least 1".into(),
            });
        }
        if !(self.quiet_camera_hours.is_finite() && self.quiet_camera_hours > 0.0) {
            return Err(Error::ConfigValue {
                key: "quiet_camera_hours".into(),
                message: format!(
                    "{}: must be a number of hours above 0",
                    self.quiet_camera_hours
                ),
            });
        }
        self.alignment.validate()?;
        self.network.validate("network")
    }

    /// Checks that the configured paths exist and the calibration is usable.
    pub fn check_files(&self) -> Result<CameraCalibration> {
        if !self.camera_dir.is_dir() {
            return Err(Error::ConfigValue {
                key: "camera_dir".into(),
                message: format!("{} is not a directory", self.camera_dir.display()),
            });
        }
        let manifest = self.models.join("manifest.json");
        if !manifest.is_file() {
            return Err(Error::ConfigValue {
                key: "models".into(),
                message: format!("{} not found", manifest.display()),
            });
        }
        CameraCalibration::load(&self.calibration)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = include_str!("../../../deploy/grower.toml");

    #[test]
    fn shipped_default_config_parses_and_validates() {
        let cfg: GrowerConfig = nqr_node::config::parse_toml(EXAMPLE).unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.network.mode, "client");
    }

    #[test]
    fn plant_cover_is_the_network_unless_set_and_unknown_sources_are_refused() {
        use nqr_vision::growth::PlantCover;
        let cfg: GrowerConfig = nqr_node::config::parse_toml(EXAMPLE).unwrap();
        assert_eq!(cfg.plant_cover, PlantCover::Network);
        let set = EXAMPLE.replace(
            r#"plant_cover = "network""#,
            r#"plant_cover = "soil-contrast""#,
        );
        let cfg: GrowerConfig = nqr_node::config::parse_toml(&set).unwrap();
        assert_eq!(cfg.plant_cover, PlantCover::SoilContrast);
        let bad = EXAMPLE.replace(r#"plant_cover = "network""#, r#"plant_cover = "green""#);
        let e = nqr_node::config::parse_toml::<GrowerConfig>(&bad).unwrap_err();
        assert!(e.to_string().contains("plant_cover"), "{e}");
    }

    #[test]
    fn a_quiet_camera_threshold_that_is_no_time_is_refused_naming_the_key() {
        for h in [0.0, -2.0, f64::NAN, f64::INFINITY] {
            let mut cfg: GrowerConfig = nqr_node::config::parse_toml(EXAMPLE).unwrap();
            cfg.quiet_camera_hours = h;
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains("quiet_camera_hours"), "{h}: {e}");
        }
    }

    #[test]
    fn rafts_take_the_nearest_slot() {
        let l = BenchLayout::default();
        // Centres of the simulator's slots 0, 4, 5 and 9 (docs/dataset.md), jittered.
        assert_eq!(l.slot([190.0, 240.0], 1280, 720), 0);
        assert_eq!(l.slot([1090.0, 197.0], 1280, 720), 4);
        assert_eq!(l.slot([196.0, 479.0], 1280, 720), 5);
        assert_eq!(l.slot([1300.0, 900.0], 1280, 720), 9);
    }

    #[test]
    fn measured_slot_centres_replace_the_grid_and_are_checked() {
        // A fisheye's bench: slot 4's raft lies nearer the grid's slot 3 than its own.
        let mut l = BenchLayout {
            centres_px: Some(vec![
                [340.0, 250.0],
                [490.0, 230.0],
                [640.0, 222.0],
                [790.0, 230.0],
                [940.0, 250.0],
                [340.0, 470.0],
                [490.0, 490.0],
                [640.0, 498.0],
                [790.0, 490.0],
                [940.0, 470.0],
            ]),
            ..BenchLayout::default()
        };
        assert_eq!(BenchLayout::default().slot([945.0, 245.0], 1280, 720), 3);
        assert_eq!(l.slot([945.0, 245.0], 1280, 720), 4);
        assert_eq!(l.slot([350.0, 480.0], 1280, 720), 5);
        l.validate().unwrap();
        let slots = l.centres_px.as_mut().unwrap();
        slots[7] = slots[2];
        let e = l.validate().unwrap_err().to_string();
        assert!(
            e.contains("bench_layout") && e.contains("slots 2 and 7"),
            "{e}"
        );
        l.centres_px.as_mut().unwrap().pop();
        let e = l.validate().unwrap_err().to_string();
        assert!(e.contains("9 slot centres") && e.contains("10"), "{e}");
    }

    #[test]
    fn overrides_replace_file_values() {
        let mut cfg: GrowerConfig = nqr_node::config::parse_toml(EXAMPLE).unwrap();
        cfg.apply(&Overrides {
            bench: Some("G007".into()),
            camera_dir: Some("/tmp/cam".into()),
            connect: Some(vec!["tcp/127.0.0.1:7447".into()]),
        });
        assert_eq!(cfg.bench, "G007");
        assert_eq!(cfg.camera_dir, PathBuf::from("/tmp/cam"));
        assert_eq!(cfg.network.connect, ["tcp/127.0.0.1:7447"]);
    }

    #[test]
    fn bad_bench_name_is_rejected_naming_the_key() {
        let mut cfg: GrowerConfig = nqr_node::config::parse_toml(EXAMPLE).unwrap();
        cfg.bench = "G/1".into();
        assert!(cfg.validate().unwrap_err().to_string().contains("`bench`"));
    }

    #[test]
    fn missing_files_are_reported_with_their_key() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg: GrowerConfig = nqr_node::config::parse_toml(EXAMPLE).unwrap();
        cfg.camera_dir = dir.path().join("nope");
        assert!(
            cfg.check_files()
                .unwrap_err()
                .to_string()
                .contains("camera_dir")
        );
        cfg.camera_dir = dir.path().to_path_buf();
        cfg.models = dir.path().to_path_buf();
        assert!(
            cfg.check_files()
                .unwrap_err()
                .to_string()
                .contains("models")
        );
        std::fs::write(dir.path().join("manifest.json"), "{}").unwrap();
        cfg.calibration = dir.path().join("cam.json");
        std::fs::write(&cfg.calibration, "{\"model\": 1").unwrap();
        let e = cfg.check_files().unwrap_err().to_string();
        assert!(e.contains("cam.json") && e.contains("invalid JSON"), "{e}");
    }
}
