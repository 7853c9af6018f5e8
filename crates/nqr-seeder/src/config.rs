//! The seeder's configuration: `/etc/nqr/seeder.toml`, then environment and flags.

use std::path::{Path, PathBuf};

use nqr_core::health::AlignmentAlarm;
use nqr_core::quant::Quant;
use nqr_core::{Error, Result};
use nqr_node::config::{NetworkConfig, check_robot_name, load_toml};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SeederConfig {
    /// This seeder's name on the farm, e.g. "S00".
    pub seeder: String,
    /// Directory the seeding camera writes raft captures into.
    pub camera_dir: PathBuf,
    pub calibration: PathBuf,
    pub models: PathBuf,
    /// SQLite database of seeding rafts, candidates, distances and decisions.
    pub database: PathBuf,
    /// The farm's raft grid, `[rows, cols]` (farm.json's `grid`): the daemon refuses to
    /// start with models that do not serve it. Unset: the models' grid.
    #[serde(default)]
    pub grid: Option<[usize; 2]>,
    #[serde(default)]
    pub onnxruntime: Option<PathBuf>,
    /// Code format asked of growers: "int8" (measured lossless), "f16", "f32".
    #[serde(default = "default_format")]
    pub format: Quant,
    /// ONNX Runtime threads per model.
    #[serde(default = "default_threads")]
    pub threads: usize,
    /// How often the camera directory is looked at.
    #[serde(default = "default_poll_ms")]
    pub poll_ms: u64,
    /// Where to write a JSON summary of the daemon's state every second (optional).
    #[serde(default)]
    pub status_file: Option<PathBuf>,
    /// Where to write the farm at a glance as a web page (`nqr-seeder rafts --html`),
    /// every minute (optional).
    #[serde(default)]
    pub page_file: Option<PathBuf>,
    #[serde(default)]
    pub policy: PolicyConfig,
    /// What the seeder matches by: "codes" or "seed-plant" (docs/deploy.md,
    /// "Matching by seeds").
    #[serde(default)]
    pub matching: Matching,
    /// Seed-plant matching decides when the second-best grow raft is this much farther
    /// than the best (distances are 1 - correlation); otherwise "no match", tried again
    /// when other grow rafts appear.
    #[serde(default = "default_seed_plant_margin")]
    pub seed_plant_margin: f32,
    /// Matching by both decides when the second-best grow raft is this much farther
    /// than the best on the summed scale (median absolute deviations); otherwise "no
    /// match", tried again when other grow rafts appear.
    #[serde(default = "default_fused_margin")]
    pub fused_margin: f32,
    /// When the seeder says its models do not fit the seeding images.
    #[serde(default)]
    pub alignment: AlignmentAlarm,
    /// A grower whose newest capture is this many hours older than the newest any
    /// grower announced is reported as quiet (down, camera stopped, or cut off).
    #[serde(default = "default_quiet_grower_hours")]
    pub quiet_grower_hours: f64,
    #[serde(default)]
    pub retention: Retention,
    #[serde(default)]
    pub network: NetworkConfig,
}

/// What a seeder matches by.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Matching {
    /// Grower codes under the transmission policy (the paper's).
    #[default]
    Codes,
    /// The seeding raft's seeds against each grow raft's plants at its first capture
    /// (the growth shares growers publish anyway: no codes are asked). The models must
    /// have `seeds.onnx` and `plants.onnx`.
    SeedPlant,
    /// Codes under the transmission policy and seeds against plants, summed on the
    /// query's own scale (`nqr_core::seedplant::rank_fused`); the models need `seeds.onnx`.
    Fused,
}

fn default_quiet_grower_hours() -> f64 {
    48.0
}

fn default_fused_margin() -> f32 {
    nqr_core::seedplant::FUSED_MARGIN
}

fn default_seed_plant_margin() -> f32 {
    nqr_core::seedplant::MARGIN
}

/// How long the seeder keeps what it may still need, counted back from its newest
/// seeding image's time (its own clock, not a grower's).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Retention {
    /// Grow rafts never matched and first seen earlier, with their codes and growth,
    /// and "no match" seeding rafts seeded earlier are forgotten; growth captured
    /// earlier is deleted (export the growth report before). At least the germination
    /// window's end.
    #[serde(default = "default_retention_days")]
    pub days: f64,
}

fn default_retention_days() -> f64 {
    60.0
}

impl Default for Retention {
    fn default() -> Self {
        Self {
            days: default_retention_days(),
        }
    }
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

/// The transmission policy (paper eq. 15) and the time window of plausible matches.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Stop once the best candidate beats the second by this margin (distance units).
    pub alpha: f64,
    /// Passes of 16-d codes, then of 128-d codes (the paper: 10 and 10).
    pub passes_16: u32,
    pub passes_128: u32,
    /// A grow raft matches only seeding rafts seeded this many days before its first capture.
    pub germination_days: [f64; 2],
    /// Ask further passes only of grow rafts within this distance of the best (docs/results.md,
    /// Table IV); inf: ask every candidate, as the paper does; absent: 0.15.
    #[serde(default = "default_contention")]
    pub contention: Option<f64>,
    /// A best grow raft farther than this is "no match" (absent: always decide).
    #[serde(default)]
    pub max_distance: Option<f64>,
    /// Start matching a seeding raft once no new grow raft has appeared for this long.
    #[serde(default = "default_settle_s")]
    pub settle_s: f64,
    /// A grower that has not answered a request by then is left out of that pass.
    #[serde(default = "default_request_timeout_ms")]
    pub request_timeout_ms: u64,
}

fn default_contention() -> Option<f64> {
    Some(0.15)
}
fn default_settle_s() -> f64 {
    10.0
}
fn default_request_timeout_ms() -> u64 {
    2000
}

impl PolicyConfig {
    /// The core's policy settings.
    pub fn core(&self) -> nqr_core::policy::PolicyConfig {
        nqr_core::policy::PolicyConfig {
            alpha: self.alpha as f32,
            passes_16: self.passes_16,
            passes_128: self.passes_128,
            contention: self.contention.map(|c| c as f32),
            max_distance: self.max_distance.map(|d| d as f32),
        }
    }
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            alpha: 0.2,
            passes_16: 10,
            passes_128: 10,
            germination_days: nqr_core::policy::GERMINATION_DAYS,
            contention: default_contention(),
            max_distance: None,
            settle_s: default_settle_s(),
            request_timeout_ms: default_request_timeout_ms(),
        }
    }
}

impl SeederConfig {
    pub fn load(path: &Path) -> Result<Self> {
        let mut cfg: SeederConfig = load_toml(path)?;
        // On the network the robot is its name.
        cfg.network.user = Some(cfg.seeder.clone());
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        check_robot_name("seeder", &self.seeder)?;
        self.alignment.validate()?;
        let p = &self.policy;
        let bad = |key: &str, message: String| {
            Err(Error::ConfigValue {
                key: key.into(),
                message,
            })
        };
        if !(self.quiet_grower_hours.is_finite() && self.quiet_grower_hours > 0.0) {
            return bad(
                "quiet_grower_hours",
                format!(
                    "{}: must be a number of hours above 0",
                    self.quiet_grower_hours
                ),
            );
        }
        if p.alpha.is_nan() {
            return bad(
                "policy.alpha",
                "must be a number (inf and -inf are allowed)".into(),
            );
        }
        if let Some(c) = p.contention
            && (c.is_nan() || c < 0.0)
        {
            return bad(
                "policy.contention",
                format!("{c} must be a distance >= 0 (inf: ask every candidate)"),
            );
        }
        let m = self.seed_plant_margin;
        if !(m.is_finite() && m > 0.0 && m <= 2.0) {
            return bad(
                "seed_plant_margin",
                format!("{m} must be a distance in (0, 2]"),
            );
        }
        let m = self.fused_margin;
        if !(m.is_finite() && m > 0.0) {
            return bad(
                "fused_margin",
                format!("{m} must be a margin > 0 (median absolute deviations)"),
            );
        }
        if p.passes_16 + p.passes_128 == 0 {
            return bad("policy.passes_16", "at least one pass is needed".into());
        }
        let [lo, hi] = p.germination_days;
        if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi) {
            return bad(
                "policy.germination_days",
                format!("[{lo}, {hi}] is not a window 0 <= min < max"),
            );
        }
        if !(p.settle_s.is_finite() && p.settle_s >= 0.0) || p.request_timeout_ms == 0 {
            return bad(
                "policy.settle_s / policy.request_timeout_ms",
                "settle_s must be >= 0 and request_timeout_ms >= 1".into(),
            );
        }
        if !(self.retention.days.is_finite() && self.retention.days >= hi) {
            return bad(
                "retention.days",
                format!(
                    "{} must be a number of days no shorter than the germination window's end ({hi})",
                    self.retention.days
                ),
            );
        }
        if self.threads == 0 || self.poll_ms == 0 {
            return bad("threads / poll_ms", "must be at least 1".into());
        }
        self.network.validate("network")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = include_str!("../../../deploy/seeder.toml");

    fn example() -> SeederConfig {
        nqr_node::config::parse_toml(EXAMPLE).unwrap()
    }

    #[test]
    fn shipped_default_config_parses_and_validates() {
        example().validate().unwrap();
    }

    #[test]
    fn infinite_alpha_means_always_send_every_pass() {
        let cfg: SeederConfig =
            nqr_node::config::parse_toml(&EXAMPLE.replace("alpha = 0.2", "alpha = inf")).unwrap();
        cfg.validate().unwrap();
        assert!(cfg.policy.alpha.is_infinite());
    }

    #[test]
    fn inverted_germination_window_is_rejected_naming_the_key() {
        let mut cfg = example();
        cfg.policy.germination_days = [14.0, 7.0];
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("policy.germination_days"), "{e}");
    }

    #[test]
    fn the_default_policy_is_the_one_eval_replays() {
        assert_eq!(
            PolicyConfig::default().core(),
            nqr_core::policy::PolicyConfig::SEEDER
        );
    }

    #[test]
    fn infinite_contention_asks_every_candidate_and_absent_is_the_default() {
        let cfg = nqr_node::config::parse_toml::<SeederConfig>(
            &EXAMPLE.replace("contention = 0.15", "contention = inf"),
        )
        .unwrap();
        cfg.validate().unwrap();
        let core = nqr_core::policy::PolicyConfig {
            alpha: f32::INFINITY,
            ..cfg.policy.core()
        };
        let (mut q, first) = nqr_core::policy::QueryPolicy::start(core, 3);
        assert!(
            matches!(first, nqr_core::policy::Action::Request { ref candidates, .. } if candidates.len() == 3)
        );
        // One grow raft far ahead: a finite contention would ask only it again.
        let mut next = None;
        for (c, d) in [0.1, 5.0, 9.0].into_iter().enumerate() {
            next = q.on_codes(c, 0, [d, d]).or(next);
        }
        assert!(
            matches!(next, Some(nqr_core::policy::Action::Request { pass: 1, ref candidates, .. }) if candidates.len() == 3),
            "{next:?}"
        );
        let absent: SeederConfig =
            nqr_node::config::parse_toml(&EXAMPLE.replace("contention = 0.15", "")).unwrap();
        assert_eq!(absent.policy.contention, default_contention());
    }

    #[test]
    fn negative_contention_is_rejected_naming_the_key() {
        let mut cfg = example();
        cfg.policy.contention = Some(-0.1);
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("policy.contention"), "{e}");
    }

    #[test]
    fn retention_shorter_than_germination_is_rejected_naming_the_key() {
        let mut cfg = example();
        cfg.retention.days = 10.0;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("retention.days"), "{e}");
        cfg.retention.days = f64::NAN;
        assert!(cfg.validate().is_err());
    }

    #[test]
    fn a_quiet_grower_threshold_that_is_no_time_is_rejected_naming_the_key() {
        for h in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let mut cfg = example();
            cfg.quiet_grower_hours = h;
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains("quiet_grower_hours"), "{h}: {e}");
        }
    }

    #[test]
    fn no_passes_is_rejected() {
        let mut cfg = example();
        cfg.policy.passes_16 = 0;
        cfg.policy.passes_128 = 0;
        assert!(cfg.validate().is_err());
    }

    #[test]
    fn matching_by_seeds_is_named_in_the_config_and_its_margin_checked() {
        let text = EXAMPLE
            .replace("matching = \"codes\"", "matching = \"seed-plant\"")
            .replace("seed_plant_margin = 0.1", "seed_plant_margin = 0.2");
        let cfg: SeederConfig = nqr_node::config::parse_toml(&text).unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.matching, Matching::SeedPlant);
        assert_eq!(cfg.seed_plant_margin, 0.2);
        assert_eq!(example().matching, Matching::Codes);
        assert_eq!(example().seed_plant_margin, default_seed_plant_margin());
        for bad in [0.0, -0.1, 3.0, f32::NAN] {
            let mut c = cfg.clone();
            c.seed_plant_margin = bad;
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("seed_plant_margin"), "{e}");
        }
        let both = EXAMPLE.replace("matching = \"codes\"", "matching = \"fused\"");
        let cfg: SeederConfig = nqr_node::config::parse_toml(&both).unwrap();
        assert_eq!(cfg.matching, Matching::Fused);
        assert_eq!(cfg.fused_margin, default_fused_margin());
        for bad in [0.0, -1.0, f32::INFINITY, f32::NAN] {
            let mut c = cfg.clone();
            c.fused_margin = bad;
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("fused_margin"), "{e}");
        }
        let unknown = EXAMPLE.replace("matching = \"codes\"", "matching = \"colours\"");
        assert!(nqr_node::config::parse_toml::<SeederConfig>(&unknown).is_err());
    }
}
