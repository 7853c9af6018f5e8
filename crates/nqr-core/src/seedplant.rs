//! Matching by what carries over from any farm's look: where the seeds fell in the
//! seeding image against where plants stand in the grow image, both in the raft frame.
//!
//! A plant grows where its seed fell, whatever the colour of the crop, the foam or the
//! light, so the pattern of seeds over a raft's sub-patches predicts the pattern of
//! plant cover days later. Each side becomes a map of the raft's sub-patches (seeds
//! counted per sub-patch; plant cover per sub-patch, the grower's growth shares),
//! blurred by a Gaussian of [`SIGMA`] sub-patches (a seedling leans, a raft is cut a
//! little off), then centred and scaled to unit length. The score of a pair is their
//! correlation; the distance is 1 - correlation (0 the same pattern, 1 unrelated), the
//! better of the grow raft as it lies and turned 180°. `nqr_train.seedplant` is the
//! same rule (tests/vectors/seedplant.json holds both to it).

use std::collections::HashSet;
use std::hash::Hash;

use crate::RaftGrid;
use crate::health::median;

/// Sub-patches per cell side (the paper's 5 x 5 growth sub-patches).
pub const SUB: usize = 5;
/// Blur of both maps, in sub-patches.
pub const SIGMA: f64 = 1.5;
/// The blur kernel reaches `ceil(3 SIGMA)` sub-patches each way; past the raft is zero.
const RADIUS: usize = 5;

/// A side's map of a raft: rows*SUB x cols*SUB sub-patches, row-major over the raft
/// (not cell-major), blurred, centred and of unit length.
#[derive(Debug, Clone, PartialEq)]
pub struct Pattern {
    pub values: Vec<f32>,
}

fn kernel() -> [f64; 2 * RADIUS + 1] {
    let mut k = [0.0; 2 * RADIUS + 1];
    for (i, w) in k.iter_mut().enumerate() {
        let x = i as f64 - RADIUS as f64;
        *w = (-x * x / (2.0 * SIGMA * SIGMA)).exp();
    }
    let s: f64 = k.iter().sum();
    k.map(|w| w / s)
}

/// One pass of the kernel over a map [h x w], along its rows or its columns; zero past
/// the raft.
fn blur(map: &[f64], h: usize, w: usize, along_rows: bool) -> Vec<f64> {
    let k = kernel();
    let mut out = vec![0.0; h * w];
    for y in 0..h {
        for x in 0..w {
            let (at, len) = if along_rows { (x, w) } else { (y, h) };
            let mut s = 0.0;
            for (i, kw) in k.iter().enumerate() {
                let p = at as isize + i as isize - RADIUS as isize;
                if p >= 0 && (p as usize) < len {
                    let (yy, xx) = if along_rows {
                        (y, p as usize)
                    } else {
                        (p as usize, x)
                    };
                    s += kw * map[yy * w + xx];
                }
            }
            out[y * w + x] = s;
        }
    }
    out
}

/// Blur, centre and scale a map [h x w]; None when it is flat (no seeds, no plants, or
/// the same everywhere): a pattern of nothing matches nothing.
fn pattern(map: &[f64], h: usize, w: usize) -> Option<Pattern> {
    let (lo, hi) = map
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if hi <= lo {
        return None;
    }
    let mut out = blur(&blur(map, h, w, true), h, w, false);
    let mean = out.iter().sum::<f64>() / out.len() as f64;
    out.iter_mut().for_each(|v| *v -= mean);
    let norm = out.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !norm.is_finite() || norm < 1e-9 {
        return None;
    }
    Some(Pattern {
        values: out.iter().map(|v| (v / norm) as f32).collect(),
    })
}

/// The seeding side: seeds (u, v) in the raft frame (cell widths; the grid spans
/// [0, cols] x [0, rows]); seeds off the grid are left out.
pub fn seed_pattern(seeds: &[(f64, f64)], grid: &RaftGrid) -> Option<Pattern> {
    let (h, w) = (grid.rows * SUB, grid.cols * SUB);
    let mut map = vec![0.0; h * w];
    for &(u, v) in seeds {
        let (x, y) = (u * SUB as f64, v * SUB as f64);
        if x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64 {
            map[y as usize * w + x as usize] += 1.0;
        }
    }
    pattern(&map, h, w)
}

/// The growing side: plant cover per sub-patch, cell-major as the grower's growth shares
/// (cell * 25 + i * 5 + j); None when the shares are not a whole grid's or are flat.
pub fn plant_pattern(shares: &[f32], grid: &RaftGrid) -> Option<Pattern> {
    if shares.len() != grid.rows * grid.cols * SUB * SUB || shares.iter().any(|s| !s.is_finite()) {
        return None;
    }
    let (h, w) = (grid.rows * SUB, grid.cols * SUB);
    let mut map = vec![0.0; h * w];
    for (n, s) in shares.iter().enumerate() {
        let (cell, sub) = (n / (SUB * SUB), n % (SUB * SUB));
        let y = cell / grid.cols * SUB + sub / SUB;
        let x = cell % grid.cols * SUB + sub % SUB;
        map[y * w + x] = f64::from(*s);
    }
    pattern(&map, h, w)
}

impl Pattern {
    /// The same raft read turned 180°: the map read backwards.
    pub fn turned(&self) -> Pattern {
        Pattern {
            values: self.values.iter().rev().copied().collect(),
        }
    }

    fn correlation(&self, other: &Pattern) -> f64 {
        self.values
            .iter()
            .zip(&other.values)
            .map(|(a, b)| f64::from(*a) * f64::from(*b))
            .sum()
    }
}

/// Distance of a seeding raft's pattern to a grow raft's, and whether the grow raft
/// reads turned 180°: the better of the two readings. Patterns of different grids are
/// unrelated (distance 1).
pub fn distance(seeds: &Pattern, plants: &Pattern) -> (f32, bool) {
    if seeds.values.len() != plants.values.len() {
        return (1.0, false);
    }
    let (a, b) = (
        seeds.correlation(plants),
        seeds.correlation(&plants.turned()),
    );
    if b > a {
        ((1.0 - b) as f32, true)
    } else {
        ((1.0 - a) as f32, false)
    }
}

/// A distance matrix on a common scale: minus the median, over the median absolute
/// deviation (the standard deviation where that is 0, else 1), both over its finite
/// entries; with fewer than two, as it is.
fn standard(d: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let mut v: Vec<f64> = d
        .iter()
        .flatten()
        .filter(|x| x.is_finite())
        .map(|&x| f64::from(x))
        .collect();
    let Some(med) = median(&mut v).filter(|_| v.len() >= 2) else {
        return d.to_vec();
    };
    let mut dev: Vec<f64> = v.iter().map(|x| (x - med).abs()).collect();
    let mad = median(&mut dev).unwrap_or(0.0);
    let spread = if mad > 0.0 {
        mad
    } else {
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        if sd > 0.0 { sd } else { 1.0 }
    };
    d.iter()
        .map(|r| {
            r.iter()
                .map(|&x| ((f64::from(x) - med) / spread) as f32)
                .collect()
        })
        .collect()
}

/// Code and seed-plant distances [query][grow raft] together (`nqr_train.adapt.fused`):
/// each on a common scale over its finite entries (infinite: not a candidate), summed;
/// the codes' alone where the pair has no seed-plant distance.
pub fn fused(codes: &[Vec<f32>], seed_plant: &[Vec<f32>]) -> Vec<Vec<f32>> {
    let (c, s) = (standard(codes), standard(seed_plant));
    c.iter()
        .zip(&s)
        .map(|(c, s)| {
            c.iter()
                .zip(s)
                .map(|(c, s)| if s.is_finite() { c + s } else { *c })
                .collect()
        })
        .collect()
}

/// How much the codes and the seeds count in a fused ranking (they sum to 2, so that
/// margins keep the scale of equal weights).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Weights {
    pub codes: f32,
    pub seeds: f32,
}

impl Default for Weights {
    fn default() -> Self {
        Self {
            codes: 1.0,
            seeds: 1.0,
        }
    }
}

/// Decided pairs with both scores needed before weights are learned; below, equal.
pub const MIN_LEARNING_PAIRS: usize = 20;
/// Decided pairs a seeder learns its weights from, the latest.
pub const LEARNING_PAIRS: usize = 500;
/// A side's vote is taken as at least this (so it never counts for nothing).
const MIN_VOTE: f32 = 0.1;

impl Weights {
    /// Weights from the seeder's own decisions, no label needed: for each decided pair,
    /// whether the codes alone and the seeds alone rank its grow raft first
    /// ([`FusedRanking::agreement`]). Each side counts by the log-odds of how often it
    /// agrees (one agreement and one disagreement added, so that neither is ever
    /// certain), as a voter right that often counts in a weighted vote; at least
    /// MIN_VOTE; summing to 2. With fewer than MIN_LEARNING_PAIRS, equal weights.
    ///
    /// Not how far each side sets decided pairs apart: the seeds set the few rafts they
    /// know far apart, and that weighed them over better codes (docs/results.md).
    pub fn learned<'a>(decided: impl IntoIterator<Item = &'a [bool; 2]>) -> Self {
        let (mut n, mut agreed) = (0usize, [0usize; 2]);
        for x in decided {
            n += 1;
            agreed[0] += usize::from(x[0]);
            agreed[1] += usize::from(x[1]);
        }
        if n < MIN_LEARNING_PAIRS {
            return Self::default();
        }
        let vote = |k: usize| {
            let a = (agreed[k] as f64 + 1.0) / (n as f64 + 2.0);
            ((a / (1.0 - a)).ln() as f32).max(MIN_VOTE)
        };
        let (c, s) = (vote(0), vote(1));
        Self {
            codes: 2.0 * c / (c + s),
            seeds: 2.0 * s / (c + s),
        }
    }
}

/// One query's fused ranking: its grow rafts best first, and each one's scores
/// [codes, seeds] on the query's own scale (seeds infinite: no seed-plant distance).
#[derive(Debug, Clone, PartialEq)]
pub struct FusedRanking<C> {
    pub ranked: Ranked<C>,
    pub scores: Vec<[f32; 2]>,
}

/// A query's grow rafts by codes and seed-plant distances together, each on that
/// query's own scale (the scale of [`fused`] over its one row: what a seeder has when
/// one seeding raft is decided), weighted and summed. `codes`: (grow raft, code
/// distance, turned) for each grow raft the codes reached; `seed_plant`: each one's
/// seed-plant distance (infinite: none; the codes' score alone then). The reading
/// (turned) is the codes'.
pub fn rank_fused<C: Clone + Ord>(
    codes: &[(C, f32, bool)],
    seed_plant: &[f32],
    w: Weights,
) -> FusedRanking<C> {
    let c: Vec<f32> = codes.iter().map(|x| x.1).collect();
    let (zc, zs) = (
        standard(&[c]).remove(0),
        standard(&[seed_plant.to_vec()]).remove(0),
    );
    let mut rows: Vec<((C, f32, bool), [f32; 2])> = codes
        .iter()
        .zip(zc.iter().zip(&zs))
        .map(|((g, _, t), (&zc, &zs))| {
            let d = if zs.is_finite() {
                w.codes * zc + w.seeds * zs
            } else {
                w.codes * zc
            };
            ((g.clone(), d, *t), [zc, zs])
        })
        .collect();
    rows.sort_by(|a, b| a.0.1.total_cmp(&b.0.1).then_with(|| a.0.0.cmp(&b.0.0)));
    let (ranked, scores) = rows.into_iter().unzip();
    FusedRanking { ranked, scores }
}

impl<C> FusedRanking<C> {
    /// For each ranked grow raft, whether the codes alone and the seeds alone rank it
    /// first among these (a tie counts as first); None where it has no seed-plant
    /// distance, which leaves it out of what weights learn from.
    pub fn agreement(&self) -> Vec<Option<[bool; 2]>> {
        let best = |k: usize| {
            self.scores
                .iter()
                .map(|z| z[k])
                .fold(f32::INFINITY, f32::min)
        };
        let (c, s) = (best(0), best(1));
        self.scores
            .iter()
            .map(|z| z[1].is_finite().then_some([z[0] <= c, z[1] <= s]))
            .collect()
    }
}

/// The default decision margin of a seeder matching by codes and seeds together
/// (`fused_margin` in seeder.toml), in the summed scale's units (median absolute
/// deviations of each distance): the smallest of 0.5, 1, 2, 3, 5, 8 whose decisions
/// were at least 99% right on the adaptation farm of docs/results.md ("Matching by
/// both"), never on a farm it is scored on.
pub const FUSED_MARGIN: f32 = 3.0;

/// The seeder's default decision margin (`seed_plant_margin` in seeder.toml): chosen on
/// a training look (docs/results.md, "Seed-plant matching"), every decision right there,
/// against 96.9% at 0.05.
pub const MARGIN: f32 = 0.1;

/// A query's grow rafts by distance, best first: (grow raft, distance, turned).
pub type Ranked<C> = Vec<(C, f32, bool)>;

/// Second-best distance minus best; with one grow raft, as if the second were an
/// unrelated raft (distance 1); with none, -inf.
pub fn margin<C>(ranked: &[(C, f32, bool)]) -> f32 {
    match ranked {
        [] => f32::NEG_INFINITY,
        [(_, d, _)] => 1.0 - d,
        [(_, d0, _), (_, d1, _), ..] => d1 - d0,
    }
}

/// One query's turn in [`decide_most_certain_first`].
#[derive(Debug, Clone, PartialEq)]
pub struct Turn<C> {
    /// The caller's index of the query.
    pub query: usize,
    /// Its grow rafts not taken by an earlier turn, best first.
    pub ranked: Ranked<C>,
    pub margin: f32,
    /// The best grow raft is decided (margin at least the minimum); else "no match".
    pub decided: bool,
}

/// How a seeder matching by seeds decides its open queries: the most certain first
/// (largest margin), so that a grow raft goes to the seeding raft it fits best; each
/// decision takes its grow raft from the later turns. Grow rafts in `claimed` were taken
/// before. Queries left with no grow raft get no turn.
pub fn decide_most_certain_first<C: Clone + Eq + Hash>(
    mut open: Vec<(usize, Ranked<C>)>,
    claimed: &HashSet<C>,
    min_margin: f32,
) -> Vec<Turn<C>> {
    open.sort_by(|a, b| margin(&b.1).total_cmp(&margin(&a.1)));
    let mut taken: HashSet<C> = HashSet::new();
    let mut turns = vec![];
    for (query, ranked) in open {
        let ranked: Ranked<C> = ranked
            .into_iter()
            .filter(|(c, _, _)| !claimed.contains(c) && !taken.contains(c))
            .collect();
        let Some(best) = ranked.first() else { continue };
        let m = margin(&ranked);
        let decided = m >= min_margin;
        if decided {
            taken.insert(best.0.clone());
        }
        turns.push(Turn {
            query,
            ranked,
            margin: m,
            decided,
        });
    }
    turns
}

/// A running seeder's decisions once they settle: a "no match" is tried again when
/// other decisions have taken some of its grow rafts (the seeder retries one whose
/// grow rafts changed), so [`decide_most_certain_first`] runs again over the queries
/// left undecided, without the grow rafts taken, until a pass decides nothing more.
pub fn decide_until_settled<C: Clone + Eq + Hash>(
    open: Vec<(usize, Ranked<C>)>,
    claimed: &HashSet<C>,
    min_margin: f32,
) -> Settled<C> {
    let mut claimed = claimed.clone();
    let (mut turns, mut open, mut passes, mut first_pass) = (vec![], open, 0, None);
    loop {
        passes += 1;
        let (decided, left): (Vec<_>, Vec<_>) =
            decide_most_certain_first(open, &claimed, min_margin)
                .into_iter()
                .partition(|t| t.decided);
        first_pass.get_or_insert(decided.len());
        claimed.extend(decided.iter().map(|t| t.ranked[0].0.clone()));
        let done = decided.is_empty();
        turns.extend(decided);
        if done {
            turns.extend(left);
            return Settled {
                turns,
                passes,
                first_pass: first_pass.unwrap_or(0),
            };
        }
        open = left.into_iter().map(|t| (t.query, t.ranked)).collect();
    }
}

/// What [`decide_until_settled`] decided.
#[derive(Debug, Clone, PartialEq)]
pub struct Settled<C> {
    /// Each query's last turn: the decided ones in the order taken, then the rest.
    pub turns: Vec<Turn<C>>,
    /// Passes until one decided nothing more.
    pub passes: usize,
    /// How many of `turns` the first pass decided (they come first).
    pub first_pass: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> RaftGrid {
        RaftGrid::new(2, 3).unwrap()
    }

    #[test]
    fn a_raft_matches_its_own_plants_better_than_another_rafts() {
        let g = grid();
        let seeds: [(f64, f64); 3] = [(0.5, 0.5), (1.3, 0.3), (2.9, 1.7)];
        let other = [(0.1, 1.9), (1.5, 1.5), (2.2, 0.2)];
        let mut shares = vec![0.0f32; g.rows * g.cols * 25];
        for &(u, v) in &seeds {
            let cell = (v as usize) * g.cols + u as usize;
            let (i, j) = ((v.fract() * 5.0) as usize, (u.fract() * 5.0) as usize);
            shares[cell * 25 + i * 5 + j] = 1.0;
        }
        let plants = plant_pattern(&shares, &g).unwrap();
        let (d_own, turned) = distance(&seed_pattern(&seeds, &g).unwrap(), &plants);
        let (d_other, _) = distance(&seed_pattern(&other, &g).unwrap(), &plants);
        assert!(d_own < 1e-5, "{d_own}");
        assert!(!turned);
        assert!(d_other > 0.3, "{d_other}");
    }

    #[test]
    fn fused_distances_put_both_on_one_scale() {
        let inf = f32::INFINITY;
        // Codes spread 10x wider than seed-plant distances: on one scale, each counts
        // the same; a pair without a seed-plant distance keeps its code's.
        let codes = vec![vec![10.0, 20.0, 30.0], vec![40.0, 50.0, inf]];
        let sp = vec![vec![0.3, 0.2, 0.1], vec![0.4, inf, 0.5]];
        let f = fused(&codes, &sp);
        // codes: median 30, MAD 10; seed-plant: median 0.3, MAD 0.1.
        let want = [[-2.0 + 0.0, -1.0 - 1.0, 0.0 - 2.0], [1.0 + 1.0, 2.0, inf]];
        for (r, w) in f.iter().zip(want) {
            for (x, w) in r.iter().zip(w) {
                assert!(
                    (x - w).abs() < 1e-5 || (x.is_infinite() && w.is_infinite()),
                    "{f:?}"
                );
            }
        }
    }

    #[test]
    fn a_query_ranks_by_both_distances_on_its_own_scale() {
        // "b" is second by codes but first by seeds by far; "c" has no plants (codes only).
        let codes = [
            ("a", 0.40, false),
            ("b", 0.45, true),
            ("c", 0.50, false),
            ("d", 0.60, false),
        ];
        let sp = [0.5, 0.1, f32::INFINITY, 0.6];
        let f = rank_fused(&codes, &sp, Weights::default());
        let r = &f.ranked;
        assert_eq!(
            r.iter().map(|x| x.0).collect::<Vec<_>>(),
            ["b", "a", "c", "d"]
        );
        assert!(r[0].2, "the reading is the codes'");
        let one = fused(&[codes.iter().map(|x| x.1).collect()], &[sp.to_vec()]);
        assert!(r.iter().all(|(c, d, _)| {
            let i = codes.iter().position(|x| x.0 == *c).unwrap();
            (one[0][i] - d).abs() < 1e-6
        }));
        // codes: median 0.475, MAD 0.05; seeds: median 0.5, MAD 0.1.
        assert!((f.scores[0][0] + 0.5).abs() < 1e-5 && (f.scores[0][1] + 4.0).abs() < 1e-5);
        assert!((f.scores[2][0] - 0.5).abs() < 1e-5 && f.scores[2][1].is_infinite());
        // Seeds that count for little: the codes' order.
        let w = Weights {
            codes: 1.9,
            seeds: 0.1,
        };
        let r = rank_fused(&codes, &sp, w).ranked;
        assert_eq!(
            r.iter().map(|x| x.0).collect::<Vec<_>>(),
            ["a", "b", "c", "d"]
        );
    }

    #[test]
    fn weights_follow_how_often_each_side_alone_agrees_with_the_decisions() {
        // Seeds agree with 27 of 30 decisions, codes with 3 (below half: the floor).
        let decided: Vec<[bool; 2]> = (0..30).map(|i| [i < 3, i >= 3]).collect();
        let w = Weights::learned(&decided);
        let seeds = (28.0f64 / 4.0).ln() as f32;
        assert!((w.codes - 2.0 * 0.1 / (0.1 + seeds)).abs() < 1e-6, "{w:?}");
        assert!((w.codes + w.seeds - 2.0).abs() < 1e-6);
        assert_eq!(
            Weights::learned(&decided[..10]),
            Weights::default(),
            "too few"
        );
        let even: Vec<[bool; 2]> = vec![[true, true]; 25];
        assert_eq!(Weights::learned(&even), Weights::default());
    }

    #[test]
    fn a_side_agrees_where_it_alone_ranks_the_raft_first() {
        let codes = [("a", 0.2, false), ("b", 0.5, false), ("c", 0.6, false)];
        let f = rank_fused(&codes, &[0.9, 0.1, f32::INFINITY], Weights::default());
        let by_raft: std::collections::HashMap<_, _> =
            f.ranked.iter().map(|r| r.0).zip(f.agreement()).collect();
        assert_eq!(by_raft["a"], Some([true, false]));
        assert_eq!(by_raft["b"], Some([false, true]));
        assert_eq!(by_raft["c"], None, "no seed-plant distance");
    }

    #[test]
    fn the_most_certain_query_decides_first_and_takes_its_grow_raft() {
        // Both seeding rafts fit grow raft "a" best; query 1 is the surer, so it takes
        // "a" and query 0 decides among what is left.
        let open = vec![
            (0, vec![("a", 0.30, false), ("b", 0.45, false)]),
            (1, vec![("a", 0.10, true), ("c", 0.60, false)]),
            (2, vec![("d", 0.50, false), ("e", 0.52, false)]),
        ];
        let turns = decide_most_certain_first(open.clone(), &HashSet::new(), MARGIN);
        let got: Vec<(usize, &str, bool)> = turns
            .iter()
            .map(|t| (t.query, t.ranked[0].0, t.decided))
            .collect();
        assert_eq!(got, [(1, "a", true), (0, "b", true), (2, "d", false)]);
        assert!(turns[1].ranked.len() == 1 && (turns[1].margin - 0.55).abs() < 1e-6);
        // A grow raft taken before is nobody's; a query left with none gets no turn.
        let claimed: HashSet<&str> = ["a", "b"].into_iter().collect();
        let turns = decide_most_certain_first(open, &claimed, MARGIN);
        assert_eq!(turns.iter().map(|t| t.query).collect::<Vec<_>>(), [1, 2]);
        assert!(margin::<&str>(&[]).is_infinite());
    }

    #[test]
    fn a_no_match_decides_once_a_later_decision_takes_its_rival() {
        // Query 0 is surer than query 2, so it has its turn first, and cannot tell "a"
        // from "x"; query 2 then takes "x" once query 1 has taken "b". Only another pass
        // decides query 0. Query 3 never can, and keeps "no match".
        let open = vec![
            (0, vec![("a", 0.30, false), ("x", 0.38, false)]),
            (1, vec![("b", 0.10, false), ("c", 0.60, false)]),
            (2, vec![("b", 0.20, false), ("x", 0.25, false)]),
            (3, vec![("d", 0.50, false), ("e", 0.52, false)]),
        ];
        let first = decide_most_certain_first(open.clone(), &HashSet::new(), MARGIN);
        let decided = |turns: &[Turn<&'static str>]| -> Vec<(usize, &'static str)> {
            turns
                .iter()
                .filter(|t| t.decided)
                .map(|t| (t.query, t.ranked[0].0))
                .collect()
        };
        assert_eq!(decided(&first), [(1, "b"), (2, "x")]);
        let settled = decide_until_settled(open.clone(), &HashSet::new(), MARGIN);
        let (turns, passes) = (&settled.turns, settled.passes);
        assert_eq!(decided(turns), [(1, "b"), (2, "x"), (0, "a")]);
        assert_eq!(settled.first_pass, decided(&first).len());
        assert_eq!(
            (turns.len(), turns[3].query, turns[3].decided),
            (4, 3, false)
        );
        assert_eq!(passes, 3, "the third pass decides nothing");
        // What was taken before stays taken.
        let claimed: HashSet<&str> = ["a"].into_iter().collect();
        let turns = decide_until_settled(open, &claimed, MARGIN).turns;
        assert!(turns.iter().all(|t| t.ranked.iter().all(|r| r.0 != "a")));
        assert_eq!(decided(&turns), [(1, "b"), (0, "x")]);
    }

    #[test]
    fn a_turned_raft_is_found_turned() {
        let g = grid();
        let seeds = [(0.5, 0.5), (1.3, 0.3)];
        let turned: Vec<(f64, f64)> = seeds.iter().map(|&(u, v)| (3.0 - u, 2.0 - v)).collect();
        let (d, t) = distance(
            &seed_pattern(&seeds, &g).unwrap(),
            &seed_pattern(&turned, &g).unwrap(),
        );
        assert!(d < 1e-5 && t, "{d} {t}");
    }

    #[test]
    fn nothing_gives_no_pattern_and_bad_shares_are_refused() {
        let g = grid();
        assert!(seed_pattern(&[], &g).is_none());
        assert!(seed_pattern(&[(-1.0, 0.5), (9.0, 9.0), (f64::NAN, 0.0)], &g).is_none());
        assert!(plant_pattern(&vec![0.4; g.rows * g.cols * 25], &g).is_none());
        assert!(plant_pattern(&[0.5; 10], &g).is_none());
        let mut s = vec![0.0; g.rows * g.cols * 25];
        s[3] = f32::NAN;
        assert!(plant_pattern(&s, &g).is_none());
    }
}
