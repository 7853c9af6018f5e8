//! The transmission policy (paper eq. 15) as pure logic, one state machine per query.
//!
//! A query is a seeding raft looking for its grow raft among candidates. Events go
//! in (a candidate's distances for a pass arrived, the pass timed out); actions come
//! out (ask candidates for the next pass at 16 or 128 floats, decide, or give up).
//! The paper asks every candidate for every pass until the margin δ = d1 − d0 between
//! the second-best and the best running-average distance reaches α, sending 16-d
//! codes for the first `passes_16` passes and 128-d codes for the next `passes_128`.
//! Past the paper: with `contention` set, a pass is asked only of candidates whose
//! running distance is within `contention` of the best (the others cannot win), and
//! with `max_distance` set a best candidate farther than that is "no match" (the set
//! of rafts is open).

use std::collections::BTreeSet;

use crate::ensemble::RunningDistances;

/// Passes after which a query whose best candidate is beyond `max_distance` stops.
pub const HOPELESS_AFTER: u32 = 5;

/// Days from seeding to a grow raft's capture within which the seeder looks for it by
/// default (seeder.toml's `policy.germination_days`; `nqr-tools eval`'s in-window figures).
pub const GERMINATION_DAYS: [f64; 2] = [7.0, 14.0];

/// Code size of a pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dim {
    F16,
    F128,
}

impl Dim {
    pub fn floats(self) -> usize {
        match self {
            Dim::F16 => 16,
            Dim::F128 => 128,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyConfig {
    /// Stop once δ ≥ alpha (`f32::INFINITY`: always send every pass; `-INFINITY`: one pass).
    pub alpha: f32,
    pub passes_16: u32,
    pub passes_128: u32,
    /// Ask only candidates within this distance of the best for further passes (None: all).
    pub contention: Option<f32>,
    /// A best candidate farther than this is no match (None: always decide).
    pub max_distance: Option<f32>,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            alpha: 0.3,
            passes_16: 10,
            passes_128: 10,
            contention: None,
            max_distance: None,
        }
    }
}

impl PolicyConfig {
    /// A seeder's default (seeder.toml's `[policy]`): the paper's passes, alpha 0.2,
    /// contention 0.15 (docs/results.md, Table IV).
    pub const SEEDER: PolicyConfig = PolicyConfig {
        alpha: 0.2,
        passes_16: 10,
        passes_128: 10,
        contention: Some(0.15),
        max_distance: None,
    };

    pub fn max_passes(&self) -> u32 {
        self.passes_16 + self.passes_128
    }

    /// The code size of pass `pass` (0-based), None past the last pass.
    pub fn dim_of_pass(&self, pass: u32) -> Option<Dim> {
        if pass < self.passes_16 {
            Some(Dim::F16)
        } else if pass < self.max_passes() {
            Some(Dim::F128)
        } else {
            None
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub candidate: usize,
    /// The seeding raft matched turned 180° from how it was aligned (the grow raft lies the other way).
    pub turned: bool,
    pub distance: f32,
    /// δ = d1 − d0 at the decision (infinite with one candidate).
    pub margin: f32,
    /// Passes the decision rests on.
    pub passes: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Ask these candidates for their codes of `pass`.
    Request {
        pass: u32,
        dim: Dim,
        candidates: Vec<usize>,
    },
    Decide(Decision),
    NoMatch {
        reason: String,
    },
}

/// The policy state of one query.
#[derive(Debug, Clone)]
pub struct QueryPolicy {
    cfg: PolicyConfig,
    dist: RunningDistances,
    pass: u32,
    awaiting: BTreeSet<usize>,
    /// Candidates taken by another query's decision: out of the ranking and the margin.
    excluded: BTreeSet<usize>,
    finished: bool,
}

impl QueryPolicy {
    /// A new query over `candidates` candidates, and its first action.
    pub fn start(cfg: PolicyConfig, candidates: usize) -> (Self, Action) {
        let mut q = Self {
            cfg,
            dist: RunningDistances::new(candidates),
            pass: 0,
            awaiting: (0..candidates).collect(),
            excluded: BTreeSet::new(),
            finished: false,
        };
        let first = if candidates == 0 || cfg.max_passes() == 0 {
            q.finished = true;
            Action::NoMatch {
                reason: "no candidates".into(),
            }
        } else {
            Action::Request {
                pass: 0,
                dim: cfg.dim_of_pass(0).unwrap_or(Dim::F16),
                candidates: (0..candidates).collect(),
            }
        };
        (q, first)
    }

    pub fn distances(&self) -> &RunningDistances {
        &self.dist
    }

    pub fn finished(&self) -> bool {
        self.finished
    }

    /// The pass being waited for.
    pub fn pass(&self) -> u32 {
        self.pass
    }

    /// Distances [seeding raft as aligned, turned] of `candidate` for `pass` arrived. Late, repeated or
    /// unasked codes are ignored. Returns the next action once the pass is complete.
    pub fn on_codes(&mut self, candidate: usize, pass: u32, d: [f32; 2]) -> Option<Action> {
        if self.finished || pass != self.pass || !self.awaiting.remove(&candidate) {
            return None;
        }
        if !d.iter().all(|x| x.is_finite()) {
            return self.complete_if_done();
        }
        self.dist.add(candidate, d);
        self.complete_if_done()
    }

    /// `candidate` was matched to another query: leave it out from now on (one grow raft
    /// comes from one seeding raft). Returns the next action when the pass was only
    /// waiting for it.
    pub fn exclude(&mut self, candidate: usize) -> Option<Action> {
        if self.finished || !self.excluded.insert(candidate) {
            return None;
        }
        (self.awaiting.remove(&candidate) && self.awaiting.is_empty()).then(|| self.step())
    }

    /// This query decided on `candidate`, but another query took it first (both
    /// finished in the same round of decisions): leave it out and decide again from
    /// the distances so far (another candidate, no match, or the next pass).
    pub fn withdraw(&mut self, candidate: usize) -> Action {
        self.excluded.insert(candidate);
        self.awaiting.clear();
        self.finished = false;
        self.step()
    }

    /// The pass timed out: candidates that did not answer are left out of it (a vanished
    /// peer), and the query moves on with what arrived.
    pub fn on_timeout(&mut self) -> Option<Action> {
        if self.finished || self.awaiting.is_empty() {
            return None;
        }
        self.awaiting.clear();
        Some(self.step())
    }

    fn complete_if_done(&mut self) -> Option<Action> {
        self.awaiting.is_empty().then(|| self.step())
    }

    fn step(&mut self) -> Action {
        let done = self.pass + 1;
        let ranking: Vec<(usize, f32)> = self
            .dist
            .ranking()
            .into_iter()
            .filter(|(c, _)| !self.excluded.contains(c))
            .collect();
        let Some(&(best, d0)) = ranking.first() else {
            self.finished = true;
            return Action::NoMatch {
                reason: format!("no candidate answered in {done} pass(es)"),
            };
        };
        let margin = ranking.get(1).map_or(f32::INFINITY, |r| r.1 - d0);
        // A seeding raft never placed on a bench has no near candidate: once a few passes
        // agree that even the best is beyond max_distance, stop asking.
        if let Some(max) = self.cfg.max_distance
            && done >= HOPELESS_AFTER
            && d0 > max
            && margin < self.cfg.alpha
        {
            self.finished = true;
            return Action::NoMatch {
                reason: format!(
                    "best candidate at distance {d0:.3} after {done} passes is beyond {max:.3}"
                ),
            };
        }
        if margin >= self.cfg.alpha || done >= self.cfg.max_passes() {
            self.finished = true;
            if let Some(max) = self.cfg.max_distance
                && d0 > max
            {
                return Action::NoMatch {
                    reason: format!("best candidate at distance {d0:.3} is beyond {max:.3}"),
                };
            }
            let turned = self.dist.mean(best).map(|(_, t)| t).unwrap_or(false);
            return Action::Decide(Decision {
                candidate: best,
                turned,
                distance: d0,
                margin,
                passes: done,
            });
        }
        let candidates: Vec<usize> = ranking
            .iter()
            // A negative (or NaN) contention would ask no one and never finish: the best is always asked.
            .filter(|(_, d)| self.cfg.contention.is_none_or(|c| *d <= d0 + c.max(0.0)))
            .map(|&(c, _)| c)
            .collect();
        self.pass = done;
        self.awaiting = candidates.iter().copied().collect();
        Action::Request {
            pass: done,
            dim: self.cfg.dim_of_pass(done).unwrap_or(Dim::F128),
            candidates,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn answer(q: &mut QueryPolicy, dists: &[f32]) -> Option<Action> {
        let pass = q.pass();
        let mut last = None;
        for (c, &d) in dists.iter().enumerate() {
            if let Some(a) = q.on_codes(c, pass, [d, d + 0.5]) {
                last = Some(a);
            }
        }
        last
    }

    #[test]
    fn minus_infinity_decides_after_one_pass() {
        let cfg = PolicyConfig {
            alpha: f32::NEG_INFINITY,
            ..Default::default()
        };
        let (mut q, a) = QueryPolicy::start(cfg, 3);
        assert!(
            matches!(a, Action::Request { pass: 0, dim: Dim::F16, ref candidates } if candidates.len() == 3)
        );
        match answer(&mut q, &[0.9, 0.2, 0.8]) {
            Some(Action::Decide(d)) => assert_eq!((d.candidate, d.passes, d.turned), (1, 1, false)),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn infinity_sends_ten_small_then_ten_large_passes() {
        let cfg = PolicyConfig {
            alpha: f32::INFINITY,
            ..Default::default()
        };
        let (mut q, _) = QueryPolicy::start(cfg, 2);
        let mut dims = vec![Dim::F16];
        loop {
            match answer(&mut q, &[0.5, 0.6]) {
                Some(Action::Request { dim, .. }) => dims.push(dim),
                Some(Action::Decide(d)) => {
                    assert_eq!(d.passes, 20);
                    break;
                }
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(dims.len(), 20);
        assert!(
            dims[..10].iter().all(|d| *d == Dim::F16) && dims[10..].iter().all(|d| *d == Dim::F128)
        );
    }

    #[test]
    fn stops_when_the_margin_reaches_alpha() {
        let cfg = PolicyConfig {
            alpha: 0.3,
            ..Default::default()
        };
        let (mut q, _) = QueryPolicy::start(cfg, 2);
        assert!(matches!(
            answer(&mut q, &[0.5, 0.6]),
            Some(Action::Request { pass: 1, .. })
        ));
        // Running means after pass 1: 0.5 and (0.6 + 1.2) / 2 = 0.9: margin 0.4.
        match answer(&mut q, &[0.5, 1.2]) {
            Some(Action::Decide(d)) => assert_eq!((d.candidate, d.passes), (0, 2)),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn contention_asks_only_candidates_that_can_still_win() {
        let cfg = PolicyConfig {
            alpha: 0.5,
            contention: Some(0.3),
            ..Default::default()
        };
        let (mut q, _) = QueryPolicy::start(cfg, 4);
        match answer(&mut q, &[0.5, 0.6, 1.4, 0.75]) {
            Some(Action::Request { candidates, .. }) => assert_eq!(candidates, vec![0, 1, 3]),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_negative_contention_still_asks_the_best_so_the_query_ends() {
        for c in [f32::NEG_INFINITY, -0.1, f32::NAN] {
            let cfg = PolicyConfig {
                alpha: 0.5,
                contention: Some(c),
                ..Default::default()
            };
            let (mut q, _) = QueryPolicy::start(cfg, 3);
            match answer(&mut q, &[0.5, 0.6, 1.4]) {
                Some(Action::Request { candidates, .. }) => assert_eq!(candidates, vec![0], "{c}"),
                other => panic!("{c}: {other:?}"),
            }
        }
    }

    #[test]
    fn a_timeout_drops_the_silent_candidate_and_late_codes_are_ignored() {
        let (mut q, _) = QueryPolicy::start(PolicyConfig::default(), 3);
        assert_eq!(q.on_codes(0, 0, [0.5, 0.9]), None);
        assert_eq!(q.on_codes(0, 0, [0.1, 0.1]), None); // repeated
        assert_eq!(q.on_codes(1, 0, [0.55, 0.9]), None);
        let next = q.on_timeout().expect("moves on");
        assert!(
            matches!(next, Action::Request { pass: 1, ref candidates, .. } if candidates == &vec![0, 1])
        );
        assert_eq!(q.on_codes(2, 0, [0.0, 0.0]), None); // late for pass 0
        assert_eq!(q.distances().passes(2), 0);
    }

    #[test]
    fn no_candidates_and_a_far_best_are_no_match() {
        let (_, a) = QueryPolicy::start(PolicyConfig::default(), 0);
        assert!(matches!(a, Action::NoMatch { .. }));
        let cfg = PolicyConfig {
            alpha: f32::NEG_INFINITY,
            max_distance: Some(0.4),
            ..Default::default()
        };
        let (mut q, _) = QueryPolicy::start(cfg, 2);
        assert!(matches!(
            answer(&mut q, &[0.9, 1.0]),
            Some(Action::NoMatch { .. })
        ));
    }

    #[test]
    fn a_candidate_taken_elsewhere_leaves_the_ranking() {
        let (mut q, _) = QueryPolicy::start(PolicyConfig::default(), 3);
        // 0 is nearest but 1 is close behind: another pass is asked of all three.
        assert!(matches!(
            answer(&mut q, &[0.50, 0.55, 1.2]),
            Some(Action::Request { pass: 1, .. })
        ));
        assert_eq!(q.on_codes(0, 1, [0.5, 1.0]), None);
        assert_eq!(q.on_codes(2, 1, [1.2, 1.5]), None);
        // 1 is matched to another seeding raft while this pass waits for it: 0 now
        // beats the next (2) by far more than alpha.
        match q.exclude(1) {
            Some(Action::Decide(d)) => assert_eq!(d.candidate, 0),
            other => panic!("{other:?}"),
        }
        assert_eq!(q.exclude(2), None, "finished");
    }

    #[test]
    fn a_query_with_only_far_candidates_stops_early() {
        let cfg = PolicyConfig {
            max_distance: Some(1.0),
            ..Default::default()
        };
        let (mut q, _) = QueryPolicy::start(cfg, 3);
        for pass in 0..HOPELESS_AFTER {
            let a = answer(&mut q, &[1.30, 1.35, 1.32]);
            if pass + 1 < HOPELESS_AFTER {
                assert!(matches!(a, Some(Action::Request { .. })), "{a:?}");
            } else {
                assert!(matches!(a, Some(Action::NoMatch { .. })), "{a:?}");
            }
        }
    }

    #[test]
    fn non_finite_distances_count_as_no_answer() {
        let (mut q, _) = QueryPolicy::start(PolicyConfig::default(), 1);
        assert!(matches!(
            q.on_codes(0, 0, [f32::NAN, 0.1]),
            Some(Action::NoMatch { .. })
        ));
    }

    #[test]
    fn a_withdrawn_decision_goes_to_the_next_candidate() {
        let cfg = PolicyConfig::default();
        let (mut q, _) = QueryPolicy::start(cfg, 3);
        let Some(Action::Decide(d)) = answer(&mut q, &[0.1, 0.9, 1.0]) else {
            panic!("no decision");
        };
        assert_eq!(d.candidate, 0);
        assert!(q.finished());
        // Taken by another query: candidates 1 and 2 are 0.1 apart, less than alpha.
        match q.withdraw(0) {
            Action::Request {
                pass: 1,
                candidates,
                ..
            } => assert_eq!(candidates, [1, 2]),
            a => panic!("{a:?}"),
        }
        assert!(!q.finished());
        assert!(answer(&mut q, &[0.1, 0.9, 1.0]).is_some());
    }
}
