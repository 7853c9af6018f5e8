//! The transmission policy against the shared test vectors (`tests/vectors/policy.json`,
//! made by `python -m nqr_train.vectors` from the replay that `nqr-train eval` uses for
//! Table IV): driven on the same per-pass distances, the state machine robots run must
//! ask the same candidates for the same passes and decide the same best candidate.

use std::path::PathBuf;

use nqr_core::policy::{Action, Dim, PolicyConfig, QueryPolicy};
use serde_json::Value;

fn cases() -> Vec<Value> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/vectors/policy.json");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["cases"].as_array().unwrap().clone()
}

/// A setting as written: a number, or "inf" / "-inf" (JSON has no infinities).
fn setting(v: &Value) -> f32 {
    match v.as_str() {
        Some("inf") => f32::INFINITY,
        Some("-inf") => f32::NEG_INFINITY,
        _ => v.as_f64().unwrap() as f32,
    }
}

fn count(v: &Value) -> u32 {
    v.as_u64().unwrap() as u32
}

/// What one query did: the candidates asked per pass (sorted) with its code size, and how it ended.
struct Run {
    asked: Vec<(Dim, Vec<usize>)>,
    end: Action,
}

/// Drive one query through the policy: every asked candidate answers with the recorded
/// distances (null: a raft that was not aligned, sent as non-finite).
fn run(cfg: PolicyConfig, candidates: usize, d: impl Fn(u32, usize) -> [f32; 2]) -> Run {
    let (mut q, first) = QueryPolicy::start(cfg, candidates);
    let mut asked = vec![];
    let mut action = first;
    while let Action::Request {
        pass,
        dim,
        candidates,
    } = action
    {
        assert_eq!(pass as usize, asked.len(), "passes are asked in order");
        let mut next = None;
        for &c in &candidates {
            if let Some(a) = q.on_codes(c, pass, d(pass, c)) {
                next = Some(a);
            }
        }
        let mut sorted = candidates.clone();
        sorted.sort_unstable();
        asked.push((dim, sorted));
        action = next
            .or_else(|| q.on_timeout())
            .expect("a pass with every answer in moves on");
    }
    Run { asked, end: action }
}

#[test]
fn the_policy_decides_as_the_python_replay_did() {
    let cases = cases();
    assert!(cases.len() >= 20);
    let mut decided = 0;
    for (n, c) in cases.iter().enumerate() {
        let cfg = PolicyConfig {
            alpha: setting(&c["alpha"]),
            passes_16: count(&c["passes_16"]),
            passes_128: count(&c["passes_128"]),
            contention: (!c["contention"].is_null()).then(|| setting(&c["contention"])),
            max_distance: None,
        };
        let g = c["candidates"].as_u64().unwrap() as usize;
        let dist = &c["distances"];
        for (s, want) in c["decisions"].as_array().unwrap().iter().enumerate() {
            let at = |pass: u32, cand: usize| -> [f32; 2] {
                std::array::from_fn(|o| {
                    dist[pass as usize][o][s][cand]
                        .as_f64()
                        .map_or(f32::INFINITY, |x| x as f32)
                })
            };
            let got = run(cfg, g, at);
            let ctx = format!("case {n} query {s} ({cfg:?})");
            assert_eq!(
                got.asked.len() as u64,
                want["passes"].as_u64().unwrap(),
                "{ctx}: passes"
            );
            let want_asked: Vec<Vec<usize>> =
                serde_json::from_value(want["asked"].clone()).unwrap();
            for (pass, ((dim, got), want)) in got.asked.iter().zip(&want_asked).enumerate() {
                assert_eq!(got, want, "{ctx}: asked of pass {pass}");
                assert_eq!(
                    Some(*dim),
                    cfg.dim_of_pass(pass as u32),
                    "{ctx}: pass {pass}"
                );
            }
            let floats: usize = got.asked.iter().map(|(d, c)| d.floats() * c.len()).sum();
            assert_eq!(
                floats as u64,
                want["floats"].as_u64().unwrap(),
                "{ctx}: floats"
            );
            let per = floats as f64 / g as f64;
            assert!(
                (per - want["floats_per_candidate"].as_f64().unwrap()).abs() < 1e-9,
                "{ctx}"
            );
            match (&got.end, want["best"].as_u64()) {
                (Action::Decide(d), Some(best)) => {
                    decided += 1;
                    assert_eq!(d.candidate as u64, best, "{ctx}: best candidate");
                    assert_eq!(
                        u64::from(d.passes),
                        want["passes"].as_u64().unwrap(),
                        "{ctx}"
                    );
                    let wd = want["distance"].as_f64().unwrap();
                    assert!(
                        (f64::from(d.distance) - wd).abs() < 1e-6,
                        "{ctx}: {} vs {wd}",
                        d.distance
                    );
                }
                (Action::NoMatch { .. }, None) => {}
                (end, best) => panic!("{ctx}: ended with {end:?}, Python's best {best:?}"),
            }
        }
    }
    assert!(
        decided >= 20,
        "the vectors should mostly decide ({decided})"
    );
}
