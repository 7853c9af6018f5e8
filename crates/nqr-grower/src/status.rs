//! `nqr-grower status`: a grower's health at a glance from its status file, for the
//! operator or a monitoring check run on every bench robot.

use std::path::Path;

use serde_json::Value;

use crate::GrowerConfig;

/// The summary lines and the problems of the grower `cfg` describes.
pub struct Health {
    pub summary: String,
    pub problems: Vec<String>,
}

pub fn read(cfg: &GrowerConfig) -> anyhow::Result<Health> {
    let Some(path) = &cfg.status_file else {
        anyhow::bail!(
            "no status_file in the configuration: set one to see the grower's health (docs/deploy.md)"
        );
    };
    let text = std::fs::read_to_string(path).map_err(|e| {
        anyhow::anyhow!(
            "{}: {e}; has nqr-grower run with this configuration?",
            path.display()
        )
    })?;
    let st: Value = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not a status file: {e}", path.display()))?;
    let now_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64);
    let quiet = Quiet {
        hours: cfg.quiet_camera_hours,
        now_ms,
        camera_dir: &cfg.camera_dir,
    };
    Ok(health(&cfg.bench, path, &st, running(&st), &quiet))
}

/// When the camera counts as quiet: its newest capture `hours` old at `now_ms`.
struct Quiet<'a> {
    hours: f64,
    now_ms: i64,
    camera_dir: &'a Path,
}

/// Whether the process that wrote the status is alive (Linux: its /proc entry).
fn running(st: &Value) -> Option<bool> {
    let pid = st.get("pid")?.as_u64()?;
    let proc = Path::new("/proc");
    proc.is_dir().then(|| proc.join(pid.to_string()).exists())
}

fn health(bench: &str, path: &Path, st: &Value, running: Option<bool>, quiet: &Quiet) -> Health {
    let n = |k: &str| st.get(k).and_then(Value::as_u64).unwrap_or(0);
    let a = st.get("alignment");
    let share = a
        .and_then(|a| a.get("fitted_share"))
        .and_then(Value::as_f64)
        .map_or("n/a".to_string(), |s| format!("{:.0}%", 100.0 * s));
    let summary = format!(
        "grower {bench}: {} captures encoded ({} replayed after restarts), {} rafts announced, \
         {} rejected; {} requests answered; grids fitted over the last captures: {share}",
        n("captures"),
        n("captures_replayed"),
        n("rafts_announced"),
        n("rafts_rejected"),
        n("requests"),
    );
    let mut problems = vec![];
    if running == Some(false) {
        problems.push(format!(
            "nqr-grower is not running: the process that wrote {} is gone (systemctl status nqr-grower)",
            path.display()
        ));
    }
    if let Some(p) = a.and_then(|a| a.get("problem")).and_then(Value::as_str) {
        problems.push(format!("alignment: {p}"));
    }
    if let Some(t) = st.get("last_capture_ms").and_then(Value::as_i64) {
        let age_h = quiet.now_ms.saturating_sub(t) as f64 / 3_600_000.0;
        if age_h >= quiet.hours {
            problems.push(format!(
                "no capture for {age_h:.0} h (quiet_camera_hours {}): is the camera writing into {}?",
                quiet.hours,
                quiet.camera_dir.display()
            ));
        }
    }
    if n("bad_captures") > 0 {
        problems.push(format!(
            "{} captures could not be read (journalctl -u nqr-grower)",
            n("bad_captures")
        ));
    }
    if n("bad_requests") > 0 {
        problems.push(format!(
            "{} requests dropped: malformed, for another grower, or from a seeder of other models",
            n("bad_requests")
        ));
    }
    Health { summary, problems }
}

impl Health {
    pub fn text(&self) -> String {
        format!(
            "{}\n{}",
            self.summary,
            nqr_node::logging::problems_text(&self.problems)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_status_s_alarms_and_a_gone_process_are_problems() {
        let st: Value = serde_json::from_str(
            r#"{"pid": 1, "captures": 12, "bad_captures": 2, "bad_requests": 0, "rafts_announced": 100,
                "alignment": {"fitted_share": 0.25, "problem": "the models do not fit this farm's images"}}"#,
        )
        .unwrap();
        let q = Quiet {
            hours: 48.0,
            now_ms: 1_770_000_000_000,
            camera_dir: Path::new("/cam"),
        };
        let h = health("G007", Path::new("/s.json"), &st, Some(false), &q);
        assert!(
            h.summary.contains("12 captures") && h.summary.contains("25%"),
            "{}",
            h.summary
        );
        assert_eq!(h.problems.len(), 3, "{:?}", h.problems);
        assert!(h.problems[0].contains("not running") && h.problems[1].contains("do not fit"));
        let ok: Value = serde_json::from_str(r#"{"pid": 1, "captures": 3}"#).unwrap();
        let h = health("G007", Path::new("/s.json"), &ok, Some(true), &q);
        assert!(
            h.problems.is_empty() && h.summary.contains("n/a"),
            "{}",
            h.text()
        );
        assert!(h.text().ends_with("problems: none"));
    }

    #[test]
    fn a_camera_quiet_for_longer_than_quiet_camera_hours_is_a_problem() {
        let q = Quiet {
            hours: 48.0,
            now_ms: 1_770_000_000_000,
            camera_dir: Path::new("/srv/cam"),
        };
        let at = |hours_ago: i64| -> Value {
            serde_json::from_str(&format!(
                r#"{{"pid": 1, "captures": 3, "last_capture_ms": {}}}"#,
                q.now_ms - hours_ago * 3_600_000
            ))
            .unwrap()
        };
        let h = health("G007", Path::new("/s.json"), &at(72), Some(true), &q);
        assert!(
            h.problems.len() == 1
                && h.problems[0].starts_with("no capture for 72 h")
                && h.problems[0].contains("/srv/cam"),
            "{:?}",
            h.problems
        );
        let h = health("G007", Path::new("/s.json"), &at(6), Some(true), &q);
        assert!(h.problems.is_empty(), "{:?}", h.problems);
    }
}
