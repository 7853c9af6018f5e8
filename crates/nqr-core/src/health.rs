//! Whether the models fit a farm's images, and figures that are honest about empty sets.
//!
//! A model set trained on one farm's look can find nothing on another: every figure
//! must then say "no data" (`None`, JSON null) rather than 0 or 100%, offline tools
//! must fail loudly, and a robot must say so in its log and status. The share of
//! rafts whose grid was fitted is the one measure every robot has without labels.

use std::collections::VecDeque;

use serde::Serialize;

/// Below this share of rafts aligned (grid found and fitted), the models are taken not
/// to fit the farm's images. python-train/nqr_train/evaluate.py `MIN_ALIGNED` is the same.
pub const MIN_ALIGNED_SHARE: f64 = 0.8;

/// Where an operator reads what to do when the models do not fit.
pub const NOT_FITTING_DOC: &str = "docs/models.md, \"When the models do not fit a farm\"";

/// `part / whole`, `None` over an empty set.
pub fn share(part: usize, whole: usize) -> Option<f64> {
    (whole > 0).then(|| part as f64 / whole as f64)
}

/// `part / whole` in percent, rounded to 0.1; `None` over an empty set.
pub fn pct(part: usize, whole: usize) -> Option<f64> {
    share(part, whole).map(|s| (1000.0 * s).round() / 10.0)
}

/// A figure for a table, as JSON writes it: "n/a" where it is over an empty set (null).
pub fn na<T: Serialize + ?Sized>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::Null) | Err(_) => "n/a".into(),
        Ok(v) => v.to_string(),
    }
}

/// The mean of `v`, `None` when empty.
pub fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The median (the mean of the middle two for an even count, as numpy's); None when
/// empty. Sorts `v`.
pub fn median(v: &mut [f64]) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(v[n / 2]),
        _ => Some((v[n / 2 - 1] + v[n / 2]) / 2.0),
    }
}

/// An offline tool's check of one side of a farm: an error message when fewer than
/// `min` of its `rafts` labelled rafts were aligned (or there were none to align).
pub fn check_aligned(
    farm: &std::path::Path,
    side: &str,
    aligned: usize,
    rafts: usize,
    min: f64,
) -> Result<(), String> {
    match share(aligned, rafts) {
        Some(s) if s >= min => Ok(()),
        Some(s) => Err(format!(
            "farm {}: only {aligned} of {rafts} {side} rafts aligned ({:.1}%, minimum {:.0}%): \
             the models do not fit this farm's images; see {NOT_FITTING_DOC}",
            farm.display(),
            100.0 * s,
            100.0 * min
        )),
        None => Err(format!(
            "farm {}: no labelled {side} rafts to align, so nothing can be scored",
            farm.display()
        )),
    }
}

/// [`check_aligned`] on both sides of a report, each `(aligned, rafts)` as `eval` and
/// `growth` count them: every side's problem, one line each.
pub fn check_sides_aligned(
    farm: &std::path::Path,
    seeding: (usize, usize),
    growing: (usize, usize),
    min: f64,
) -> Result<(), String> {
    let problems: Vec<String> = [("seeding", seeding), ("growing", growing)]
        .into_iter()
        .filter_map(|(side, (aligned, rafts))| check_aligned(farm, side, aligned, rafts, min).err())
        .collect();
    if problems.is_empty() {
        Ok(())
    } else {
        Err(problems.join("\n"))
    }
}

/// How one capture aligned: rafts the box network found, grids fitted, their confidence.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct CaptureAlignment {
    pub found: usize,
    pub fitted: usize,
    /// Mean inlier share of the fitted grids (None: none fitted).
    pub mean_score: Option<f64>,
}

impl CaptureAlignment {
    /// From the fit scores of the rafts found (`None`: found but its grid not fitted).
    pub fn from_scores(scores: &[Option<f64>]) -> Self {
        let fitted: Vec<f64> = scores.iter().flatten().copied().collect();
        Self {
            found: scores.len(),
            fitted: fitted.len(),
            mean_score: mean(&fitted),
        }
    }
}

/// A robot's alignment over its last captures, as its status shows it.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct AlignmentReport {
    /// Captures in the window.
    pub captures: usize,
    pub found: usize,
    pub fitted: usize,
    /// fitted / found (None: nothing found).
    pub fitted_share: Option<f64>,
    pub mean_score: Option<f64>,
    /// The last capture.
    pub last: Option<CaptureAlignment>,
    /// None while the models fit; else what is wrong, for the operator.
    pub problem: Option<String>,
}

/// A robot's `[alignment]` settings: the alarm when its models stop fitting.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignmentAlarm {
    /// Below this share of found rafts with a fitted grid (or with none found at all),
    /// over the last `window` captures, the robot logs an error and its status says so.
    pub min_share: f64,
    pub window: usize,
}

impl Default for AlignmentAlarm {
    fn default() -> Self {
        Self {
            min_share: MIN_ALIGNED_SHARE,
            window: 10,
        }
    }
}

impl AlignmentAlarm {
    pub fn validate(&self) -> crate::Result<()> {
        if !(0.0..=1.0).contains(&self.min_share) || self.window == 0 {
            return Err(crate::Error::ConfigValue {
                key: "alignment".into(),
                message: format!(
                    "min_share {} must lie in 0..1 and window {} be at least 1",
                    self.min_share, self.window
                ),
            });
        }
        Ok(())
    }

    pub fn health(&self) -> AlignmentHealth {
        AlignmentHealth::new(self.window, self.min_share)
    }
}

/// The alignment of a robot's last `window` captures, judged against a minimum share.
#[derive(Debug, Clone)]
pub struct AlignmentHealth {
    recent: VecDeque<CaptureAlignment>,
    window: usize,
    min_share: f64,
    /// Images added so far (the reminder's clock).
    images: u64,
}

impl AlignmentHealth {
    pub fn new(window: usize, min_share: f64) -> Self {
        Self {
            recent: VecDeque::new(),
            window: window.max(1),
            min_share,
            images: 0,
        }
    }

    /// Add a capture; true when this capture turned the health from fitting to failing.
    pub fn add(&mut self, c: CaptureAlignment) -> bool {
        let was_failing = self.report().problem.is_some();
        self.recent.push_back(c);
        while self.recent.len() > self.window {
            self.recent.pop_front();
        }
        !was_failing && self.report().problem.is_some()
    }

    /// Add an image; the problem to log, when there is one and it is news: when the
    /// models stop fitting, then once every `window` images while they do not.
    pub fn note(&mut self, c: CaptureAlignment) -> Option<String> {
        let turned_bad = self.add(c);
        self.images += 1;
        let due = turned_bad || self.images.is_multiple_of(self.window as u64);
        self.report().problem.filter(|_| due)
    }

    pub fn report(&self) -> AlignmentReport {
        let found: usize = self.recent.iter().map(|c| c.found).sum();
        let fitted: usize = self.recent.iter().map(|c| c.fitted).sum();
        let scores: Vec<f64> = self
            .recent
            .iter()
            .filter_map(|c| c.mean_score.map(|s| s * c.fitted as f64))
            .collect();
        let n = self.recent.len();
        // One empty frame at start-up is no alarm: judge from a few images on.
        let problem = if n < self.window.min(3) {
            None
        } else if found == 0 {
            Some(format!(
                "no raft found in the last {n} images: none in view, or the models do not fit \
                 this farm's images; see {NOT_FITTING_DOC}"
            ))
        } else {
            share(fitted, found)
                .filter(|s| *s < self.min_share)
                .map(|s| {
                    format!(
                        "only {fitted} of {found} rafts found in the last {n} images had their \
                         grid fitted ({:.0}%, minimum {:.0}%): the models do not fit this farm's \
                         images; see {NOT_FITTING_DOC}",
                        100.0 * s,
                        100.0 * self.min_share
                    )
                })
        };
        AlignmentReport {
            captures: n,
            found,
            fitted,
            fitted_share: share(fitted, found),
            mean_score: (fitted > 0).then(|| scores.iter().sum::<f64>() / fitted as f64),
            last: self.recent.back().copied(),
            problem,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_problem_is_told_when_it_starts_then_once_a_window() {
        let mut h = AlignmentHealth::new(3, 0.8);
        let told: Vec<bool> = (0..8)
            .map(|_| h.note(CaptureAlignment::default()).is_some())
            .collect();
        // Judged from the third image on; then every third image.
        assert_eq!(told, [false, false, true, false, false, true, false, false]);
    }

    #[test]
    fn shares_over_nothing_are_none() {
        assert_eq!(share(0, 0), None);
        assert_eq!(pct(0, 0), None);
        assert_eq!(mean(&[]), None);
        assert_eq!(pct(0, 3), Some(0.0));
        assert_eq!(pct(2, 3), Some(66.7));
    }

    #[test]
    fn a_farm_below_the_minimum_is_an_error_naming_it() {
        let farm = std::path::Path::new("/farms/x");
        assert!(check_aligned(farm, "growing", 9, 10, 0.8).is_ok());
        let e = check_aligned(farm, "growing", 0, 40, 0.8).unwrap_err();
        assert!(
            e.contains("/farms/x") && e.contains("0 of 40 growing") && e.contains("do not fit")
        );
        assert!(check_aligned(farm, "seeding", 0, 0, 0.8).is_err());
        assert!(check_aligned(farm, "seeding", 0, 0, 0.0).is_err());
        let both = check_sides_aligned(farm, (0, 4), (1, 8), 0.8);
        assert_eq!(both.unwrap_err().lines().count(), 2);
    }

    #[test]
    fn a_figure_over_nothing_prints_n_a() {
        assert_eq!(na(&None::<f64>), "n/a");
        assert_eq!(na(&f64::NAN), "n/a");
        assert_eq!(na(&Some(95.0)), "95.0");
        assert_eq!(na(&13usize), "13");
    }

    #[test]
    fn health_fails_when_nothing_is_found_or_fitted_and_recovers() {
        let mut h = AlignmentHealth::new(3, 0.8);
        assert_eq!(h.report().problem, None);
        assert!(!h.add(CaptureAlignment::from_scores(&[Some(0.9); 10])));
        assert_eq!(h.report().fitted_share, Some(1.0));
        // One bad capture among good ones stays inside the window's share.
        assert!(!h.add(CaptureAlignment::from_scores(&[Some(0.9), None])));
        assert_eq!(h.report().problem, None);
        // Captures where the box network finds nothing: first 1 of 2 fitted is left in
        // the window (failing, once), then nothing found at all (still failing).
        assert!(!h.add(CaptureAlignment::default()));
        assert_eq!(h.report().problem, None);
        assert!(h.add(CaptureAlignment::default()));
        assert!(h.report().problem.as_deref().unwrap().contains("1 of 2"));
        assert!(!h.add(CaptureAlignment::default()));
        let r = h.report();
        assert_eq!((r.captures, r.found, r.fitted_share), (3, 0, None));
        assert!(r.problem.as_deref().unwrap().contains("no raft found"));
        // Found but not fitted.
        let mut h = AlignmentHealth::new(2, 0.8);
        assert!(!h.add(CaptureAlignment::from_scores(&[None, None, Some(0.5)])));
        assert_eq!(h.report().problem, None, "one image is not judged");
        assert!(h.add(CaptureAlignment::from_scores(&[None, None, Some(0.5)])));
        let r = h.report();
        assert!(r.problem.as_deref().unwrap().contains("2 of 6"));
        assert_eq!(r.mean_score, Some(0.5));
        // Good captures push the bad one out of the window.
        h.add(CaptureAlignment::from_scores(&[Some(0.9); 10]));
        h.add(CaptureAlignment::from_scores(&[Some(0.9); 10]));
        assert_eq!(h.report().problem, None);
    }
}
