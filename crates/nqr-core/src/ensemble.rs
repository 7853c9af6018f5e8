//! Multi-pass distance ensembling (paper §III-D): the running average, per candidate,
//! of the distances between a query's and the candidate's codes over the passes
//! received so far, in both readings of a raft (the seeding raft as it lies and turned
//! 180°; see `pipeline`).
//!
//! Codes of every pass are unit vectors, so 16-d and 128-d passes average together.

/// L2 distance between two codes of the same length.
pub fn l2(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// Running distances of one query (a seeding raft) to each of its candidates.
#[derive(Debug, Clone)]
pub struct RunningDistances {
    // Per candidate: summed distance as aligned and turned 180°, and passes summed.
    sums: Vec<[f64; 2]>,
    passes: Vec<u32>,
}

impl RunningDistances {
    pub fn new(candidates: usize) -> Self {
        Self {
            sums: vec![[0.0; 2]; candidates],
            passes: vec![0; candidates],
        }
    }

    pub fn candidates(&self) -> usize {
        self.sums.len()
    }

    /// One pass's distances to `candidate`: [as aligned, turned 180°].
    pub fn add(&mut self, candidate: usize, d: [f32; 2]) {
        let s = &mut self.sums[candidate];
        s[0] += f64::from(d[0]);
        s[1] += f64::from(d[1]);
        self.passes[candidate] += 1;
    }

    pub fn passes(&self, candidate: usize) -> u32 {
        self.passes[candidate]
    }

    /// Mean distance over the passes received, in the better orientation; None before any.
    /// Also which orientation (false: as aligned, true: turned 180°).
    pub fn mean(&self, candidate: usize) -> Option<(f32, bool)> {
        let n = self.passes[candidate];
        if n == 0 {
            return None;
        }
        let [a, t] = self.sums[candidate].map(|s| (s / f64::from(n)) as f32);
        Some(if t < a { (t, true) } else { (a, false) })
    }

    /// Candidates with at least one pass, nearest first (ties by index, so the order is stable).
    pub fn ranking(&self) -> Vec<(usize, f32)> {
        let mut r: Vec<(usize, f32)> = (0..self.candidates())
            .filter_map(|c| self.mean(c).map(|(d, _)| (c, d)))
            .collect();
        r.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        r
    }

    /// The margin δ = d1 − d0 between the second-best and the best candidate; infinite
    /// with a single candidate, None with none.
    pub fn margin(&self) -> Option<f32> {
        let r = self.ranking();
        match r.as_slice() {
            [] => None,
            [_] => Some(f32::INFINITY),
            [a, b, ..] => Some(b.1 - a.1),
        }
    }
}

/// One-to-one assignment of queries (rows) to candidates (columns) minimizing the summed
/// distance (Kuhn-Munkres, the `pathfinding` crate). Each candidate takes at most one
/// query; with more queries than candidates, the ones left over get None. Non-finite
/// distances (a raft that was not aligned) are never chosen over a finite one.
pub fn assign_one_to_one(d: &[Vec<f32>]) -> Vec<Option<usize>> {
    let rows = d.len();
    let cols = d.first().map_or(0, |r| r.len());
    if rows == 0 || cols == 0 {
        return vec![None; rows];
    }
    // Integer micro-distances; codes are unit vectors, so every finite distance is <= 2.
    const NONE: i64 = 3_000_000;
    const NOT_ALIGNED: i64 = 4_000_000;
    let width = cols.max(rows);
    let cost = |r: usize, c: usize| -> i64 {
        if c >= cols {
            return NONE;
        }
        let x = d[r][c];
        if x.is_finite() {
            (f64::from(x) * 1e6).round() as i64
        } else {
            NOT_ALIGNED
        }
    };
    let m = pathfinding::matrix::Matrix::from_fn(rows, width, |(r, c)| cost(r, c));
    let (_, assigned) = pathfinding::kuhn_munkres::kuhn_munkres_min(&m);
    assigned
        .into_iter()
        .enumerate()
        .map(|(r, c)| (c < cols && d[r][c].is_finite()).then_some(c))
        .collect()
}

/// How far down its own ranking an undecided raft's guess may go: a grow raft ranked
/// lower is no better a guess than none, and a short list keeps the assignment small.
pub const GUESS_RANKS: usize = 20;

/// Best guesses for rafts left undecided: each raft's ranking (its grow rafts, best
/// first, by any distance where smaller is nearer) cut to [`GUESS_RANKS`], then each
/// group of rafts that share grow rafts (time windows keep those groups small on a
/// farm) assigned one-to-one: as many rafts as can have a guess get one (a maximum
/// matching), and among such assignments the one of least summed distance. A raft gets
/// None only when it has no grow raft or its group has fewer grow rafts than rafts and
/// it lost. Scaling or shifting distances changes nothing, and no group depends on
/// another.
pub fn assign_ranked<K: Clone + Eq + std::hash::Hash>(
    rankings: &[Vec<(K, f32)>],
) -> Vec<Option<K>> {
    let cut: Vec<Vec<(K, f32)>> = rankings
        .iter()
        .map(|r| {
            r.iter()
                .filter(|(_, d)| d.is_finite())
                .take(GUESS_RANKS)
                .cloned()
                .collect()
        })
        .collect();
    let groups: Vec<Vec<K>> = cut
        .iter()
        .map(|r| r.iter().map(|(k, _)| k.clone()).collect())
        .collect();
    let (_, component) =
        pathfinding::undirected::connected_components::separate_components(&groups);
    let mut members: std::collections::HashMap<usize, Vec<usize>> = Default::default();
    for (row, &c) in component.iter().enumerate() {
        if c != usize::MAX && !cut[row].is_empty() {
            members.entry(c).or_default().push(row);
        }
    }
    let mut guess = vec![None; rankings.len()];
    for rows in members.values() {
        let mut cols: Vec<K> = vec![];
        let mut index: std::collections::HashMap<K, usize> = Default::default();
        for &r in rows {
            for (k, _) in &cut[r] {
                index.entry(k.clone()).or_insert_with(|| {
                    cols.push(k.clone());
                    cols.len() - 1
                });
            }
        }
        let finite = || rows.iter().flat_map(|&r| cut[r].iter().map(|(_, d)| *d));
        let lo = finite().fold(f32::INFINITY, f32::min);
        let hi = finite().fold(f32::NEG_INFINITY, f32::max);
        // Integer costs 0..=UNIT per distance; a raft left without a guess costs more
        // than all of the group's distances together, so the most rafts get one.
        const UNIT: i64 = 1_000_000;
        let unassigned = UNIT * (rows.len() as i64 + 1);
        let scale = if hi > lo {
            UNIT as f64 / f64::from(hi - lo)
        } else {
            0.0
        };
        let mut cost =
            pathfinding::matrix::Matrix::new(rows.len(), cols.len().max(rows.len()), unassigned);
        for (i, &r) in rows.iter().enumerate() {
            for (k, x) in &cut[r] {
                cost[(i, index[k])] = (f64::from(x - lo) * scale).round() as i64;
            }
        }
        let (_, assigned) = pathfinding::kuhn_munkres::kuhn_munkres_min(&cost);
        for (i, &c) in assigned.iter().enumerate() {
            if c < cols.len() && cost[(i, c)] < unassigned {
                guess[rows[i]] = Some(cols[c].clone());
            }
        }
    }
    guess
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn averages_over_passes_in_the_better_orientation() {
        let mut r = RunningDistances::new(3);
        r.add(0, [0.4, 1.0]);
        r.add(0, [0.6, 1.2]);
        r.add(1, [1.5, 0.3]);
        assert_eq!(r.mean(0), Some((0.5, false)));
        assert_eq!(r.mean(1), Some((0.3, true)));
        assert_eq!(r.mean(2), None);
        assert_eq!(r.ranking(), vec![(1, 0.3), (0, 0.5)]);
        assert!((r.margin().unwrap() - 0.2).abs() < 1e-6);
    }

    #[test]
    fn margin_of_one_candidate_is_infinite_and_of_none_absent() {
        let mut r = RunningDistances::new(2);
        assert_eq!(r.margin(), None);
        r.add(1, [0.2, 0.2]);
        assert_eq!(r.margin(), Some(f32::INFINITY));
    }

    #[test]
    fn one_to_one_resolves_a_shared_nearest_candidate() {
        // Both queries are nearest to candidate 0; together the sum is least with 0 -> 1, 1 -> 0.
        let d = vec![vec![0.2, 0.3, 1.5], vec![0.1, 0.9, 1.5]];
        assert_eq!(assign_one_to_one(&d), vec![Some(1), Some(0)]);
        // More queries than candidates: one is left without a match; unaligned never wins.
        let d = vec![vec![0.2], vec![0.1], vec![f32::INFINITY]];
        assert_eq!(assign_one_to_one(&d), vec![None, Some(0), None]);
    }

    #[test]
    fn l2_of_unit_vectors() {
        assert!((l2(&[1.0, 0.0], &[0.0, 1.0]) - 2f32.sqrt()).abs() < 1e-6);
        assert_eq!(l2(&[0.3, 0.4], &[0.3, 0.4]), 0.0);
    }

    #[test]
    fn guesses_give_each_grow_raft_to_one_raft_and_skip_what_is_cut() {
        // Both rafts rank grow raft "a" first; the assignment gives "a" to the one that
        // loses most without it, and the other its second best.
        let r = vec![
            vec![("a", 0.1), ("b", 0.2)],
            vec![("a", 0.1), ("b", 0.9)],
            vec![],
            vec![("z", f32::INFINITY)],
        ];
        assert_eq!(assign_ranked(&r), vec![Some("b"), Some("a"), None, None]);
        // Rafts sharing no grow raft each keep their own best, whatever the others' scale.
        let r = vec![
            vec![("a", -5.0), ("b", 3.0)],
            vec![("c", 40.0), ("d", 41.0)],
        ];
        assert_eq!(assign_ranked(&r), vec![Some("a"), Some("c")]);
        // A chain: C can only have "a", so A takes "b" and B "c"; every raft gets a
        // guess, with or without an unrelated raft of another scale beside them.
        let chain = vec![
            vec![("a", 0.1), ("b", 0.5)],
            vec![("b", 0.1), ("c", 0.5)],
            vec![("a", 0.5)],
        ];
        let want = vec![Some("b"), Some("c"), Some("a")];
        assert_eq!(assign_ranked(&chain), want);
        let mut beside = chain.clone();
        beside.push(vec![("x", 0.1), ("y", 10.0)]);
        assert_eq!(assign_ranked(&beside)[..3], want[..]);
        // Fewer grow rafts than rafts: the nearest has it, the others go without.
        let r = vec![vec![("a", 0.1)], vec![("a", 0.2)], vec![("a", 0.9)]];
        assert_eq!(assign_ranked(&r), vec![Some("a"), None, None]);
        // A grow raft ranked below GUESS_RANKS is never guessed (uncut, the last raft
        // would get grow raft GUESS_RANKS, the only one nobody else wants).
        let long: Vec<(usize, f32)> = (0..=GUESS_RANKS).map(|i| (i, i as f32 + 1.0)).collect();
        let mut taken = vec![];
        for i in 0..GUESS_RANKS {
            taken.push(vec![(i, 0.0)]);
        }
        taken.push(long);
        let g = assign_ranked(&taken);
        assert_eq!(g[GUESS_RANKS], None);
    }
}
