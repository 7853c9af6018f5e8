//! `nqr-seeder rafts`: the farm at a glance for its operator, read from a seeder's
//! database and status file without disturbing the running daemon: which grow raft
//! each seeding raft became (or is best guessed to be), how sure, and what is wrong.

use std::collections::HashMap;
use std::time::SystemTime;

use serde::Serialize;

use crate::SeederConfig;
use crate::store::{DecisionRow, GuessRow, Store};

/// The daemon rewrites its status every second; older than this, it is not running.
const STATUS_STALE_S: f64 = 60.0;
const DAY_MS: f64 = 86_400_000.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    /// Decided and published.
    Matched,
    /// "No match", with the seeder's best guess (not published, not final).
    Guess,
    /// "No match" and no grow raft left to guess.
    NoMatch,
    /// Aligned, not decided yet: its germination window is still filling.
    Waiting,
    /// No raft aligned in its seeding image: it cannot be matched.
    NotAligned,
}

impl State {
    pub(crate) fn word(self) -> &'static str {
        match self {
            State::Matched => "matched",
            State::Guess => "guess",
            State::NoMatch => "no match",
            State::Waiting => "waiting",
            State::NotAligned => "not aligned",
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct RaftLine {
    pub raft: String,
    pub seeded_ms: i64,
    pub state: State,
    /// The grow raft decided or guessed.
    pub grower: Option<String>,
    pub slot: Option<u8>,
    /// Decided: how much farther the second-best grow raft was (how sure).
    pub margin: Option<f32>,
    pub distance: Option<f32>,
    pub passes: Option<u32>,
    /// Guessed: where the guess stands among the grow rafts left to the raft (1: nearest).
    pub rank: Option<u32>,
    pub note: String,
}

impl RaftLine {
    /// Its grow raft as the views write it: `G007/4`, a guess `G007/4?`, none `-`.
    pub fn grow_raft(&self) -> String {
        match (&self.grower, self.slot) {
            (Some(g), Some(s)) if self.state == State::Guess => format!("{g}/{s}?"),
            (Some(g), Some(s)) => format!("{g}/{s}"),
            _ => "-".into(),
        }
    }
}

/// A grow raft this seeder heard of, with the seeding raft it came from as far as
/// this seeder knows (decided, or its best guess).
#[derive(Debug, Clone, Serialize)]
pub struct GrowLine {
    pub grower: String,
    pub slot: u8,
    /// Its first capture's time.
    pub first_seen_ms: i64,
    pub raft: Option<String>,
    /// `matched` or `guess`; None: no seeding raft of this seeder.
    pub state: Option<State>,
    pub margin: Option<f32>,
}

/// A grower the seeder heard of, from its status: when its newest capture was taken.
#[derive(Debug, Clone, Serialize)]
pub struct GrowerLine {
    pub grower: String,
    pub last_capture_ms: i64,
    /// `quiet_grower_hours` or more behind the newest capture of any grower.
    pub quiet: bool,
}

impl GrowLine {
    /// The seeding raft it came from as the views write it: a guess ends in `?`, none `-`.
    pub fn seeding_raft(&self) -> String {
        match (&self.raft, self.state) {
            (Some(r), Some(State::Guess)) => format!("{r}?"),
            (Some(r), _) => r.clone(),
            _ => "-".into(),
        }
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Counts {
    pub seeding_rafts: usize,
    pub matched: usize,
    pub guess: usize,
    pub no_match: usize,
    pub waiting: usize,
    pub not_aligned: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub seeder: String,
    pub matching: String,
    pub database: String,
    /// The model set the database was made with (docs/protocol.md, "Model identity").
    pub models: Option<String>,
    /// Seconds since the daemon last wrote its status (None: no status file).
    pub status_age_s: Option<f64>,
    pub counts: Counts,
    /// What an operator should look at; empty when nothing is wrong.
    pub problems: Vec<String>,
    pub rafts: Vec<RaftLine>,
    /// Every grow raft heard of, by grower and slot.
    pub grow_rafts: Vec<GrowLine>,
    /// Every grower heard of (from the status file), by name.
    pub growers: Vec<GrowerLine>,
}

/// Read the report of the seeder `cfg` describes. Errors name the file and what is wrong.
pub fn read(cfg: &SeederConfig) -> anyhow::Result<Report> {
    let db = &cfg.database;
    let store = Store::open_read_only(db)?;
    let err = |e: rusqlite::Error| anyhow::anyhow!("{}: {e}", db.display());
    let (seeding, decisions, guesses, models, candidates) = store.snapshot(|s| {
        Ok((
            s.seeding_summary().map_err(err)?,
            s.decisions().map_err(err)?,
            s.guesses().map_err(err)?,
            s.model().map_err(err)?,
            s.candidates().map_err(err)?,
        ))
    })?;
    let rafts = lines(cfg, &seeding, &decisions, &guesses);
    let grow_rafts = grow_lines(&candidates, &rafts);
    let mut counts = Counts {
        seeding_rafts: rafts.len(),
        ..Counts::default()
    };
    for r in &rafts {
        *match r.state {
            State::Matched => &mut counts.matched,
            State::Guess => &mut counts.guess,
            State::NoMatch => &mut counts.no_match,
            State::Waiting => &mut counts.waiting,
            State::NotAligned => &mut counts.not_aligned,
        } += 1;
    }
    let (status_age_s, problems, growers) = status_problems(cfg);
    Ok(Report {
        seeder: cfg.seeder.clone(),
        matching: serde_json::to_value(cfg.matching)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default(),
        database: db.display().to_string(),
        models,
        status_age_s,
        counts,
        problems,
        rafts,
        grow_rafts,
        growers,
    })
}

fn grow_lines(candidates: &[crate::store::CandidateRow], rafts: &[RaftLine]) -> Vec<GrowLine> {
    let from: HashMap<(&str, u8), &RaftLine> = rafts
        .iter()
        .filter_map(|r| Some(((r.grower.as_deref()?, r.slot?), r)))
        .collect();
    candidates
        .iter()
        .map(|c| {
            let r = from.get(&(c.grower.as_str(), c.slot));
            GrowLine {
                grower: c.grower.clone(),
                slot: c.slot,
                first_seen_ms: c.captured_ms,
                raft: r.map(|r| r.raft.clone()),
                state: r.map(|r| r.state),
                margin: r.and_then(|r| r.margin),
            }
        })
        .collect()
}

fn lines(
    cfg: &SeederConfig,
    seeding: &[(String, i64, bool)],
    decisions: &[DecisionRow],
    guesses: &[GuessRow],
) -> Vec<RaftLine> {
    let decided: HashMap<&str, &DecisionRow> =
        decisions.iter().map(|d| (d.raft.as_str(), d)).collect();
    let guessed: HashMap<&str, &GuessRow> = guesses.iter().map(|g| (g.raft.as_str(), g)).collect();
    let [open_d, close_d] = cfg.policy.germination_days;
    // Retention stops retrying a "no match" seeded this long before the newest raft.
    let newest = seeding.iter().map(|s| s.1).max().unwrap_or(i64::MIN);
    let retired = |ms: i64| ms < newest.saturating_sub((cfg.retention.days * DAY_MS) as i64);
    seeding
        .iter()
        .map(|(raft, seeded_ms, aligned)| {
            let mut l = RaftLine {
                raft: raft.clone(),
                seeded_ms: *seeded_ms,
                state: State::Waiting,
                grower: None,
                slot: None,
                margin: None,
                distance: None,
                passes: None,
                rank: None,
                note: String::new(),
            };
            match (decided.get(raft.as_str()), guessed.get(raft.as_str())) {
                (Some(d), _) if d.matched.is_some() => {
                    let (g, s, _, _) = d.matched.clone().unwrap_or_default();
                    l.state = State::Matched;
                    (l.grower, l.slot) = (Some(g), Some(s));
                    l.margin = Some(d.margin).filter(|m| m.is_finite());
                    l.distance = Some(d.distance).filter(|x| x.is_finite());
                    l.passes = Some(d.passes);
                    if l.margin.is_none() {
                        l.note = "the only grow raft in its window".into();
                    }
                }
                (Some(d), Some(g)) => {
                    l.state = State::Guess;
                    (l.grower, l.slot) = (Some(g.grower.clone()), Some(g.slot));
                    l.distance = Some(g.distance);
                    l.rank = Some(g.rank);
                    l.note = format!(
                        "{} of the grow rafts left to it; {}",
                        ordinal(g.rank),
                        d.reason
                    );
                }
                (Some(d), None) => {
                    l.state = State::NoMatch;
                    l.note = if retired(*seeded_ms) {
                        format!("no longer retried (older than retention); {}", d.reason)
                    } else {
                        d.reason.clone()
                    };
                }
                (None, _) if !aligned => {
                    l.state = State::NotAligned;
                    l.note = "no raft aligned in its seeding image".into();
                }
                (None, _) => {
                    let day = |d: f64| date(*seeded_ms + (d * DAY_MS) as i64);
                    l.note = format!("germination window {} to {}", day(open_d), day(close_d));
                }
            }
            l
        })
        .collect()
}

fn ordinal(n: u32) -> String {
    let suffix = match (n % 10, n % 100) {
        (_, 11..=13) => "th",
        (1, _) => "st",
        (2, _) => "nd",
        (3, _) => "rd",
        _ => "th",
    };
    format!("{n}{suffix}")
}

/// UTC, to the minute.
pub(crate) fn date(ms: i64) -> String {
    jiff::Timestamp::from_millisecond(ms)
        .map(|t| t.strftime("%Y-%m-%d %H:%M").to_string())
        .unwrap_or_else(|_| format!("{ms} ms"))
}

/// The status file's age, what in it needs the operator, and the growers heard of.
fn status_problems(cfg: &SeederConfig) -> (Option<f64>, Vec<String>, Vec<GrowerLine>) {
    let mut problems = Vec::new();
    let Some(path) = &cfg.status_file else {
        return (None, problems, vec![]);
    };
    let read = std::fs::metadata(path)
        .and_then(|m| m.modified())
        .and_then(|t| {
            let text = std::fs::read_to_string(path)?;
            Ok((t, text))
        });
    let (modified, text) = match read {
        Ok(x) => x,
        Err(e) => {
            problems.push(format!(
                "{}: {e}; is nqr-seeder running with this configuration?",
                path.display()
            ));
            return (None, problems, vec![]);
        }
    };
    let age = SystemTime::now()
        .duration_since(modified)
        .map_or(0.0, |d| d.as_secs_f64());
    if age > STATUS_STALE_S {
        problems.push(format!(
            "{}: written {} ago; is nqr-seeder running? (systemctl status nqr-seeder)",
            path.display(),
            span(age)
        ));
    }
    let st: serde_json::Value = match serde_json::from_str(&text) {
        Ok(v) => v,
        Err(e) => {
            problems.push(format!("{}: not a status file: {e}", path.display()));
            return (Some(age), problems, vec![]);
        }
    };
    let n = |k: &str| st.get(k).and_then(|v| v.as_u64()).unwrap_or(0);
    if let Some(p) = st.pointer("/alignment/problem").and_then(|v| v.as_str()) {
        problems.push(format!("alignment: {p}"));
    }
    if let Some(e) = st.get("database_error").and_then(|v| v.as_str()) {
        problems.push(format!(
            "database refuses writes: {e} (nothing is decided until it takes them)"
        ));
    }
    if n("bad_images") > 0 {
        problems.push(format!(
            "{} seeding images could not be read (journalctl -u nqr-seeder)",
            n("bad_images")
        ));
    }
    if n("bad_messages") > 0 {
        let why = st
            .get("dropped")
            .and_then(|v| v.as_object())
            .map(|m| {
                m.iter()
                    .map(|(k, v)| format!("{k}: {v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            })
            .unwrap_or_default();
        problems.push(format!(
            "{} messages dropped ({why}); \"model_version\" means a robot runs another model set (docs/protocol.md)",
            n("bad_messages")
        ));
    }
    if n("timeouts") > 0 {
        problems.push(format!(
            "{} requests to growers timed out (a grower slow, gone or cut off)",
            n("timeouts")
        ));
    }
    if n("growth_missing") > 0 {
        problems.push(format!(
            "growth of {} captures given up on (their growers did not answer)",
            n("growth_missing")
        ));
    }
    let growers = quiet_growers(cfg, &st, &mut problems);
    (Some(age), problems, growers)
}

/// The growers of the status's `last_capture_ms`, each quiet when its newest capture is
/// `quiet_grower_hours` behind the newest of any grower (the farm's clock, not this
/// desktop's: a farm's captures may be stamped by the robots' clocks); a problem names them.
fn quiet_growers(
    cfg: &SeederConfig,
    st: &serde_json::Value,
    problems: &mut Vec<String>,
) -> Vec<GrowerLine> {
    let heard: Vec<(String, i64)> = st
        .get("last_capture_ms")
        .and_then(|v| v.as_object())
        .map(|m| {
            m.iter()
                .filter_map(|(g, t)| Some((g.clone(), t.as_i64()?)))
                .collect()
        })
        .unwrap_or_default();
    let Some(newest) = heard.iter().map(|h| h.1).max() else {
        return vec![];
    };
    let limit = (cfg.quiet_grower_hours * 3_600_000.0) as i64;
    let lines: Vec<GrowerLine> = heard
        .into_iter()
        .map(|(grower, t)| GrowerLine {
            quiet: newest.saturating_sub(t) >= limit,
            grower,
            last_capture_ms: t,
        })
        .collect();
    let mut quiet: Vec<&GrowerLine> = lines.iter().filter(|g| g.quiet).collect();
    if !quiet.is_empty() {
        quiet.sort_by_key(|g| g.last_capture_ms);
        let named: Vec<String> = quiet
            .iter()
            .take(10)
            .map(|g| format!("{} (last {})", g.grower, date(g.last_capture_ms)))
            .collect();
        let more = quiet.len().saturating_sub(10);
        problems.push(format!(
            "{} of {} growers quiet, no capture in the {} h before the newest ({}): {}{} \
             (down, camera stopped, or cut off: run nqr-grower status on it)",
            quiet.len(),
            lines.len(),
            cfg.quiet_grower_hours,
            date(newest),
            named.join(", "),
            if more > 0 {
                format!(" and {more} more")
            } else {
                String::new()
            }
        ));
    }
    lines
}

fn span(s: f64) -> String {
    match s {
        s if s < 120.0 => format!("{s:.0} s"),
        s if s < 7200.0 => format!("{:.0} min", s / 60.0),
        s if s < 172_800.0 => format!("{:.0} h", s / 3600.0),
        s => format!("{:.0} days", s / 86_400.0),
    }
}

impl Report {
    /// Only the rafts without a decision (and those that cannot be matched).
    pub fn undecided(mut self) -> Self {
        self.rafts.retain(|r| r.state != State::Matched);
        self
    }

    /// Only one grower's grow rafts and the seeding rafts decided or guessed onto them.
    pub fn only_grower(mut self, grower: &str) -> Self {
        self.grow_rafts.retain(|g| g.grower == grower);
        self.rafts.retain(|r| r.grower.as_deref() == Some(grower));
        self
    }

    /// One grower's bench: which seeding raft each of its grow rafts came from.
    pub fn bench_text(&self, grower: &str) -> String {
        let slots: Vec<&GrowLine> = self
            .grow_rafts
            .iter()
            .filter(|g| g.grower == grower)
            .collect();
        if slots.is_empty() {
            return format!(
                "no grow raft of {grower} heard of by seeder {}",
                self.seeder
            );
        }
        let n = |s: State| slots.iter().filter(|g| g.state == Some(s)).count();
        let mut out = format!(
            "bench {grower} (seeder {}): {} grow rafts heard of, {} matched, {} with a best guess, \
             {} from no seeding raft of this seeder\n\n{:<4} {:<16}  {:<14} {:<8} {:>6}\n",
            self.seeder,
            slots.len(),
            n(State::Matched),
            n(State::Guess),
            slots.iter().filter(|g| g.state.is_none()).count(),
            "slot",
            "first seen (UTC)",
            "seeding raft",
            "state",
            "margin"
        );
        for g in slots {
            let raft = g.seeding_raft();
            let line = format!(
                "{:<4} {:<16}  {:<14} {:<8} {:>6}",
                g.slot,
                date(g.first_seen_ms),
                raft,
                g.state.map_or("-", State::word),
                g.margin.map_or("-".into(), |m| format!("{m:.3}"))
            );
            out.push_str(line.trim_end());
            out.push('\n');
        }
        out
    }

    /// The text an operator reads: a summary, the problems, a line per seeding raft.
    pub fn text(&self) -> String {
        let c = &self.counts;
        let mut out = format!(
            "seeder {} (matching: {}; models {}), {}\n{} seeding rafts: {} matched, {} with a best guess, \
             {} no match, {} waiting for grow rafts, {} not aligned\n",
            self.seeder,
            self.matching,
            self.models.as_deref().unwrap_or("not recorded"),
            self.database,
            c.seeding_rafts,
            c.matched,
            c.guess,
            c.no_match,
            c.waiting,
            c.not_aligned
        );
        out.push_str(&nqr_node::logging::problems_text(&self.problems));
        out.push('\n');
        if self.rafts.is_empty() {
            return out;
        }
        out.push_str(&format!(
            "\n{:<14} {:<16}  {:<11} {:<10} {:>6} {:>6}  note\n",
            "seeding raft", "seeded (UTC)", "state", "grow raft", "margin", "passes"
        ));
        for r in &self.rafts {
            let grow = r.grow_raft();
            let margin = r.margin.map_or("-".into(), |m| format!("{m:.3}"));
            let passes = r.passes.map_or("-".into(), |p| p.to_string());
            out.push_str(
                format!(
                    "{:<14} {:<16}  {:<11} {:<10} {:>6} {:>6}  {}\n",
                    r.raft,
                    date(r.seeded_ms),
                    r.state.word(),
                    grow,
                    margin,
                    passes,
                    r.note
                )
                .trim_end(),
            );
            out.push('\n');
        }
        out
    }
}
