//! Seed-plant matching against the shared test vectors (`tests/vectors/seedplant.json`,
//! made by `python -m nqr_train.vectors` from `nqr_train.seedplant`): the same patterns,
//! the same distances and the same reading of each grow raft.

use std::path::PathBuf;

use nqr_core::RaftGrid;
use nqr_core::seedplant::{Pattern, distance, plant_pattern, seed_pattern};
use serde_json::Value;

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn same_pattern(got: &Option<Pattern>, want: &Value, what: &str) {
    match (got, want.is_null()) {
        (None, true) => {}
        (Some(p), false) => {
            let want = floats(want);
            assert_eq!(p.values.len(), want.len(), "{what}");
            for (a, b) in p.values.iter().zip(&want) {
                assert!((f64::from(*a) - b).abs() < 2e-6, "{what}: {a} vs {b}");
            }
        }
        _ => panic!("{what}: {got:?} vs {want}"),
    }
}

#[test]
fn patterns_and_distances_are_the_vectors() {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/vectors/seedplant.json");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let cases = v["cases"].as_array().unwrap();
    assert!(cases.len() >= 20);
    let mut compared = 0;
    for (n, c) in cases.iter().enumerate() {
        let grid = RaftGrid::new(
            c["rows"].as_u64().unwrap() as usize,
            c["cols"].as_u64().unwrap() as usize,
        )
        .unwrap();
        let seeds: Vec<(f64, f64)> = c["seeds"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| (s[0].as_f64().unwrap(), s[1].as_f64().unwrap()))
            .collect();
        let sp = seed_pattern(&seeds, &grid);
        same_pattern(&sp, &c["seed_pattern"], &format!("case {n} seeds"));
        let shares: Vec<Vec<f32>> = c["shares"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| floats(s).into_iter().map(|x| x as f32).collect())
            .collect();
        let pps: Vec<Option<Pattern>> = shares.iter().map(|s| plant_pattern(s, &grid)).collect();
        same_pattern(
            &pps[0],
            &c["first_plant_pattern"],
            &format!("case {n} plants"),
        );
        for (k, (pp, want)) in pps
            .iter()
            .zip(c["distances"].as_array().unwrap())
            .enumerate()
        {
            match (&sp, pp, want.is_null()) {
                (Some(s), Some(p), false) => {
                    let (d, turned) = distance(s, p);
                    let wd = want[0].as_f64().unwrap();
                    assert!(
                        (f64::from(d) - wd).abs() < 1e-5,
                        "case {n}/{k}: {d} vs {wd}"
                    );
                    assert_eq!(turned, want[1].as_bool().unwrap(), "case {n}/{k}");
                    compared += 1;
                }
                (s, p, true) => assert!(s.is_none() || p.is_none(), "case {n}/{k}"),
                _ => panic!("case {n}/{k}: a pattern where the vectors have none"),
            }
        }
    }
    assert!(compared >= 30, "only {compared} distances compared");
}
