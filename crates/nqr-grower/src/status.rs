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
    Ok(health(&cfg.bench, path, &st, running(&st)))
}

/// Whether the process that wrote the status is alive (Linux: its /proc entry).
fn running(st: &Value) -> Option<bool> {
    let pid = st.get("pid")?.as_u64()?;
    let proc = Path::new("/proc");
    proc.is_dir().then(|| proc.join(pid.to_string()).exists())
}

fn health(bench: &str, path: &Path, st: &Value, running: Option<bool>) -> Health {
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
        let h = health("G007", Path::new("/s.json"), &st, Some(false));
        assert!(
            h.summary.contains("12 captures") && h.summary.contains("25%"),
            "{}",
            h.summary
        );
        assert_eq!(h.problems.len(), 3, "{:?}", h.problems);
        assert!(h.problems[0].contains("not running") && h.problems[1].contains("do not fit"));
        let ok: Value = serde_json::from_str(r#"{"pid": 1, "captures": 3}"#).unwrap();
        let h = health("G007", Path::new("/s.json"), &ok, Some(true));
        assert!(
            h.problems.is_empty() && h.summary.contains("n/a"),
            "{}",
            h.text()
        );
        assert!(h.text().ends_with("problems: none"));
    }
}
