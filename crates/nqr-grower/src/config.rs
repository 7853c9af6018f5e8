//! The grower's configuration: `/etc/nqr/grower.toml`, then `NQR_*` environment
//! variables, then command-line flags (the binary collects the last two into
//! [`Overrides`]). Every check names the key it is about.

use std::path::{Path, PathBuf};

use nqr_core::config::{NetworkConfig, check_robot_name, load_toml};
use nqr_core::dataset::CameraCalibration;
use nqr_core::{Error, Result};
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
    /// ONNX Runtime shared library; unset means $ORT_DYLIB_PATH.
    #[serde(default)]
    pub onnxruntime: Option<PathBuf>,
    #[serde(default)]
    pub network: NetworkConfig,
}

/// Values from the environment or flags that replace the file's.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub bench: Option<String>,
    pub camera_dir: Option<PathBuf>,
    pub connect: Option<Vec<String>>,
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
    }

    /// Checks that need nothing but the values; files are checked by [`Self::check_files`].
    pub fn validate(&self) -> Result<()> {
        check_robot_name("bench", &self.bench)?;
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
        let text = std::fs::read_to_string(&self.calibration).map_err(|e| Error::Io {
            path: self.calibration.clone(),
            source: e,
        })?;
        let cal: CameraCalibration = serde_json::from_str(&text).map_err(|e| Error::Json {
            path: self.calibration.clone(),
            message: e.to_string(),
        })?;
        cal.validate(&self.calibration)?;
        Ok(cal)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = include_str!("../../../deploy/grower.toml");

    #[test]
    fn shipped_default_config_parses_and_validates() {
        let cfg: GrowerConfig = nqr_core::config::parse_toml(EXAMPLE).unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.network.mode, "client");
    }

    #[test]
    fn overrides_replace_file_values() {
        let mut cfg: GrowerConfig = nqr_core::config::parse_toml(EXAMPLE).unwrap();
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
        let mut cfg: GrowerConfig = nqr_core::config::parse_toml(EXAMPLE).unwrap();
        cfg.bench = "G/1".into();
        assert!(cfg.validate().unwrap_err().to_string().contains("`bench`"));
    }

    #[test]
    fn missing_files_are_reported_with_their_key() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg: GrowerConfig = nqr_core::config::parse_toml(EXAMPLE).unwrap();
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
