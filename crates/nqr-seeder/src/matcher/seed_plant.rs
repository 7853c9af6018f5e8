//! Matching by seeds (`matching = "seed-plant"`): each open seeding raft's seeds against
//! the plants of every grow raft in its germination window, from the growth shares of
//! the grow raft's first capture heard of (`nqr_core::seedplant`). No codes are asked.

use std::collections::HashMap;

use nqr_core::seedplant::{self, Pattern};
use tracing::warn;

use super::{Cand, Matcher, Outcome};

type Ranked = seedplant::Ranked<Cand>;

impl Matcher {
    /// The plant pattern of a grow raft at the capture it is matched by (None: its growth
    /// has not arrived, or shows no plants or plants everywhere).
    pub(super) fn plant_pattern(&self, cand: &Cand) -> Option<Pattern> {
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

    /// Decide every open query whose window holds grow rafts with plants, the most
    /// certain first (`seedplant::decide_most_certain_first`).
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
        for turn in
            seedplant::decide_most_certain_first(open, &self.claimed, self.cfg.seed_plant_margin)
        {
            let (top, outcome) = Outcome::of_turn(&turn, 1, || {
                format!(
                    "seed-plant margin {:.3} below {} over {} grow rafts",
                    turn.margin,
                    self.cfg.seed_plant_margin,
                    turn.ranked.len()
                )
            });
            self.queries[turn.query].decided = false;
            self.record(turn.query, turn.ranked.len(), top, outcome);
        }
    }
}
