//! Matching by codes and seeds together (`matching = "fused"`): the codes' rounds run as
//! for `matching = "codes"`, but where the policy would decide, the round's grow rafts are
//! ranked by their code distances and the seeds' distance to their plants, each on the
//! seeding raft's own scale, weighted and summed (`nqr_core::seedplant::rank_fused`). The
//! weights are learned from the seeder's own latest decisions (`Weights::learned`): a
//! side that alone agrees with more of them counts more. The rounds ready in a tick
//! decide together, the most certain first, as seed-plant matching does.

use nqr_core::seedplant;

use super::{Cand, Matcher, Outcome};

/// A finished round: its query, the grow rafts it asked, and their code distances.
pub(super) struct Ready {
    query: usize,
    asked: usize,
    passes: u32,
    codes: seedplant::Ranked<Cand>,
}

impl Matcher {
    /// A round whose codes are all in, taken out of its query: the grow rafts not taken
    /// since, by running code distance.
    pub(super) fn codes_ranked(&mut self, qi: usize) -> Option<Ready> {
        let round = self.queries[qi].round.take()?;
        let dist = round.policy.distances();
        let codes = dist
            .ranking()
            .into_iter()
            .filter(|(c, _)| !self.claimed.contains(&round.cands[*c]))
            .map(|(c, d)| {
                let turned = dist.mean(c).is_some_and(|(_, t)| t);
                (round.cands[c].clone(), d, turned)
            })
            .collect();
        Some(Ready {
            query: qi,
            asked: round.cands.len(),
            passes: round.policy.pass() + 1,
            codes,
        })
    }

    /// Decide the ready rounds by both distances, the most certain first; the grow
    /// rafts they took.
    pub(super) fn decide_fused(&mut self, ready: Vec<Ready>) -> Vec<Cand> {
        let weights = seedplant::Weights::learned(&self.fused_agreement);
        self.stats.fused_weights = Some(weights);
        let mut open = vec![];
        let mut meta = std::collections::HashMap::new();
        let mut agreement = std::collections::HashMap::new();
        // A grow raft's growth is read from the database once, whoever ranks it.
        let mut plants: std::collections::HashMap<Cand, Option<seedplant::Pattern>> =
            Default::default();
        for r in ready {
            let sp: Vec<f32> = match &self.queries[r.query].seeds {
                Some(seeds) => r
                    .codes
                    .iter()
                    .map(|(c, _, _)| {
                        if !plants.contains_key(c) {
                            plants.insert(c.clone(), self.plant_pattern(c));
                        }
                        plants[c]
                            .as_ref()
                            .map_or(f32::INFINITY, |p| seedplant::distance(seeds, p).0)
                    })
                    .collect(),
                None => vec![f32::INFINITY; r.codes.len()],
            };
            let with_plants = sp.iter().filter(|d| d.is_finite()).count();
            meta.insert(r.query, (r.asked, r.passes, with_plants));
            let f = seedplant::rank_fused(&r.codes, &sp, weights);
            agreement.extend(
                f.ranked
                    .iter()
                    .zip(f.agreement())
                    .filter_map(|(g, a)| Some(((r.query, g.0.clone()), a?))),
            );
            open.push((r.query, f.ranked));
        }
        let margin = self.cfg.fused_margin;
        let mut taken = vec![];
        for turn in seedplant::decide_most_certain_first(open, &self.claimed, margin) {
            let (asked, passes, with_plants) = meta[&turn.query];
            let (top, outcome) = Outcome::of_turn(&turn, passes, || {
                format!(
                    "fused margin {:.3} below {margin} over {} grow rafts ({with_plants} with plants)",
                    turn.margin,
                    turn.ranked.len()
                )
            });
            let Some(t) = self.record(turn.query, asked, top, outcome) else {
                continue;
            };
            // Stored: the weights learn from it (not a raft without a seed-plant distance).
            if let Some(a) = agreement.get(&(turn.query, t.clone())) {
                self.fused_agreement.push_back(*a);
                if self.fused_agreement.len() > seedplant::LEARNING_PAIRS {
                    self.fused_agreement.pop_front();
                }
            }
            taken.push(t);
        }
        taken
    }
}
