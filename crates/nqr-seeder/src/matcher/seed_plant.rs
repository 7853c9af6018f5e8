//! Matching by seeds (`matching = "seed-plant"`): each open seeding raft's seeds against
//! the plants of every grow raft in its germination window, from the growth shares of
//! the grow raft's first capture heard of (`nqr_core::seedplant`). No codes are asked.

use std::collections::HashMap;

use nqr_core::seedplant::{self, Pattern};
use tracing::warn;

use super::{Cand, Matcher, Outcome};

/// A query's grow rafts by distance, best first: (grow raft, distance, turned).
type Ranked = Vec<(Cand, f32, bool)>;

impl Matcher {
    /// The plant pattern of a grow raft at the capture it is matched by (None: its growth
    /// has not arrived, or shows no plants or plants everywhere).
    fn plant_pattern(&self, cand: &Cand) -> Option<Pattern> {
        let c = self.candidates.get(cand)?;
        let series = match self.store.growth(&cand.0, cand.1) {
            Ok(s) => s,
            Err(e) => {
                warn!("database: {e}");
                return None;
            }
        };
        let (_, shares) = series
            .into_iter()
            .find(|(capture, _)| *capture == c.capture)?;
        let shares: Vec<f32> = shares.iter().map(|&s| f32::from(s) / 255.0).collect();
        seedplant::plant_pattern(&shares, &self.grid)
    }

    /// Decide every open query whose window holds grow rafts with plants: the most
    /// certain first (largest margin), so that a grow raft goes to the seeding raft
    /// it fits best; each decision takes its grow raft from the rest.
    pub(super) fn step_seed_plant(&mut self) {
        let mut plants: HashMap<Cand, Option<Pattern>> = HashMap::new();
        let mut open: Vec<(usize, Ranked)> = vec![];
        for qi in 0..self.queries.len() {
            let q = &self.queries[qi];
            let Some(seeds) = &q.seeds else { continue };
            let mut ranked: Ranked = vec![];
            for c in self.open_candidates(q) {
                if !plants.contains_key(&c) {
                    let p = self.plant_pattern(&c);
                    plants.insert(c.clone(), p);
                }
                if let Some(p) = &plants[&c] {
                    let (d, turned) = seedplant::distance(seeds, p);
                    ranked.push((c, d, turned));
                }
            }
            // A "no match" is tried again only with other grow rafts than last time.
            if ranked.is_empty() || (q.decided && q.tried_with == Some(ranked.len())) {
                continue;
            }
            ranked.sort_by(|a, b| a.1.total_cmp(&b.1).then_with(|| a.0.cmp(&b.0)));
            open.push((qi, ranked));
        }
        open.sort_by(|a, b| margin(&b.1).total_cmp(&margin(&a.1)));
        for (qi, ranked) in open {
            let ranked: Ranked = ranked
                .into_iter()
                .filter(|(c, _, _)| !self.claimed.contains(c))
                .collect();
            let Some((best, distance, turned)) = ranked.first().cloned() else {
                continue;
            };
            let m = margin(&ranked);
            let top: Vec<(String, u8, f32)> = ranked
                .iter()
                .take(5)
                .map(|(c, d, _)| (c.0.clone(), c.1, *d))
                .collect();
            let outcome = if m >= self.cfg.seed_plant_margin {
                Outcome::Decide {
                    cand: best,
                    turned,
                    distance,
                    margin: m,
                    passes: 1,
                }
            } else {
                Outcome::NoMatch {
                    reason: format!(
                        "seed-plant margin {m:.3} below {} over {} grow rafts",
                        self.cfg.seed_plant_margin,
                        ranked.len()
                    ),
                    passes: 1,
                }
            };
            self.queries[qi].decided = false;
            self.record(qi, ranked.len(), top, outcome);
        }
    }
}

/// Second-best distance minus best; with one grow raft, as if the second were an
/// unrelated raft (distance 1).
fn margin(ranked: &[(Cand, f32, bool)]) -> f32 {
    match ranked {
        [] => f32::NEG_INFINITY,
        [(_, d, _)] => 1.0 - d,
        [(_, d0, _), (_, d1, _), ..] => d1 - d0,
    }
}
