//! Property tests of the pure parts: whatever the input, they answer (no panic) and
//! keep their invariants.

use nqr_core::ensemble::{RunningDistances, assign_one_to_one};
use nqr_core::locations::pass_locations;
use nqr_core::policy::{Action, PolicyConfig, QueryPolicy};
use nqr_core::quant::Quant;
use proptest::prelude::*;

fn distance() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => 0.0f32..2.0,
        1 => Just(f32::INFINITY),
        1 => Just(f32::NAN),
    ]
}

proptest! {
    #[test]
    fn quantized_codes_come_back_close(code in prop::collection::vec(-1.0f32..=1.0, 0..200)) {
        for q in Quant::ALL {
            let bytes = q.encode(&code);
            prop_assert_eq!(bytes.len(), code.len() * q.bytes_per_float());
            let back = q.decode(&bytes).unwrap();
            let tol = match q { Quant::F32 => 0.0, Quant::F16 => 4.9e-4, Quant::Int8 => 0.5 / 127.0 + 1e-6 };
            for (a, b) in code.iter().zip(&back) {
                prop_assert!((a - b).abs() <= tol, "{q:?}: {a} -> {b}");
            }
        }
    }

    #[test]
    fn any_bytes_decode_or_are_refused(bytes in prop::collection::vec(any::<u8>(), 0..64)) {
        for q in Quant::ALL {
            let got = q.decode(&bytes);
            prop_assert_eq!(got.is_some(), bytes.len() % q.bytes_per_float() == 0);
        }
    }

    #[test]
    fn pass_locations_are_distinct_sorted_cells(c in any::<u32>(), cells in 1usize..300, p in 0usize..320, seed in any::<u64>()) {
        match pass_locations(c, cells, p, seed) {
            Ok(loc) => {
                prop_assert!(p >= 1 && p <= cells);
                prop_assert_eq!(loc.len(), p);
                prop_assert!(loc.windows(2).all(|w| w[0] < w[1]));
                prop_assert!(loc.iter().all(|&i| i < cells));
            }
            Err(_) => prop_assert!(p == 0 || p > cells),
        }
    }

    #[test]
    fn running_average_ranks_by_mean(d in prop::collection::vec(prop::collection::vec((0.0f32..2.0, 0.0f32..2.0), 1..6), 1..8)) {
        let mut r = RunningDistances::new(d.len());
        for (c, passes) in d.iter().enumerate() {
            for &(a, t) in passes {
                r.add(c, [a, t]);
            }
        }
        let ranking = r.ranking();
        prop_assert_eq!(ranking.len(), d.len());
        prop_assert!(ranking.windows(2).all(|w| w[0].1 <= w[1].1));
        for (c, passes) in d.iter().enumerate() {
            let n = passes.len() as f64;
            let a = passes.iter().map(|p| f64::from(p.0)).sum::<f64>() / n;
            let t = passes.iter().map(|p| f64::from(p.1)).sum::<f64>() / n;
            let (m, _) = r.mean(c).unwrap();
            prop_assert!((f64::from(m) - a.min(t)).abs() < 1e-5);
        }
        if ranking.len() >= 2 {
            prop_assert!(r.margin().unwrap() >= 0.0);
        }
    }

    /// The policy ends within its pass limits whatever arrives (gaps, infinities, NaN,
    /// candidates that never answer), asks only known candidates, and decides the best
    /// running average.
    #[test]
    fn the_policy_always_ends_and_decides_the_best(
        n in 0usize..7,
        alpha in prop_oneof![Just(f32::INFINITY), Just(f32::NEG_INFINITY), 0.0f32..0.6],
        contention in prop::option::of(0.0f32..0.5),
        d in prop::collection::vec((distance(), distance(), any::<bool>()), 140),
    ) {
        let cfg = PolicyConfig { alpha, contention, passes_16: 3, passes_128: 4, max_distance: None };
        let (mut q, first) = QueryPolicy::start(cfg, n);
        let mut action = Some(first);
        let mut requests = 0;
        let mut k = 0;
        while let Some(Action::Request { pass, candidates, .. }) = action.clone() {
            requests += 1;
            prop_assert!(requests <= cfg.max_passes());
            prop_assert!(candidates.iter().all(|&c| c < n));
            let mut next = None;
            for c in candidates {
                let (a, t, answers) = d[k % d.len()];
                k += 1;
                if answers && let Some(x) = q.on_codes(c, pass, [a, t]) {
                    next = Some(x);
                }
            }
            action = next.or_else(|| q.on_timeout());
        }
        prop_assert!(q.finished());
        match action {
            Some(Action::Decide(dec)) => {
                let best = q.distances().ranking()[0];
                prop_assert_eq!(dec.candidate, best.0);
                prop_assert!(dec.passes >= 1 && dec.passes <= cfg.max_passes());
            }
            Some(Action::NoMatch { .. }) => {}
            other => prop_assert!(false, "ended with {other:?}"),
        }
    }

    /// Kuhn-Munkres gives each candidate at most one query and the least total distance
    /// (checked by brute force on small problems).
    #[test]
    fn one_to_one_is_optimal(rows in 1usize..5, cols in 1usize..5, seed in prop::collection::vec(0.0f32..2.0, 25)) {
        let d: Vec<Vec<f32>> = (0..rows).map(|r| (0..cols).map(|c| seed[r * 5 + c]).collect()).collect();
        let a = assign_one_to_one(&d);
        let mut used = std::collections::HashSet::new();
        for c in a.iter().flatten() {
            prop_assert!(used.insert(*c));
        }
        prop_assert_eq!(used.len(), rows.min(cols));
        let cost: f32 = a.iter().enumerate().filter_map(|(r, c)| c.map(|c| d[r][c])).sum();
        prop_assert!(cost <= brute_force(&d, 0, &mut vec![false; cols]) + 1e-4);
    }

}

fn brute_force(d: &[Vec<f32>], r: usize, used: &mut Vec<bool>) -> f32 {
    if r == d.len() {
        return 0.0;
    }
    let free = used.iter().filter(|u| !**u).count();
    let left = d.len() - r;
    // A row may stay unassigned only when there are more rows left than free columns.
    let mut best = if left > free {
        brute_force(d, r + 1, used)
    } else {
        f32::INFINITY
    };
    for c in 0..used.len() {
        if !used[c] {
            used[c] = true;
            best = best.min(d[r][c] + brute_force(d, r + 1, used));
            used[c] = false;
        }
    }
    best
}
