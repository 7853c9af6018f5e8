//! Code and seed-plant distances summed on one scale against the shared test vectors
//! (`tests/vectors/fused.json`, made by `python -m nqr_train.vectors` from
//! `nqr_train.adapt.fused`, the rule self-training ranks by).

use std::path::PathBuf;

use nqr_core::seedplant::{Weights, fused};
use serde_json::Value;

/// A matrix of the vectors, null as infinity.
fn matrix(v: &Value) -> Vec<Vec<f32>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().map_or(f32::INFINITY, |x| x as f32))
                .collect()
        })
        .collect()
}

#[test]
fn distances_fuse_as_in_python() {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/vectors/fused.json");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let cases = v["cases"].as_array().unwrap();
    assert!(cases.len() >= 10);
    for (n, c) in cases.iter().enumerate() {
        let got = fused(&matrix(&c["codes"]), &matrix(&c["seed_plant"]));
        let want = matrix(&c["fused"]);
        assert_eq!(got.len(), want.len(), "case {n}");
        for (g, w) in got.iter().flatten().zip(want.iter().flatten()) {
            let same = (g.is_infinite() && w.is_infinite()) || (g - w).abs() < 1e-4;
            assert!(same, "case {n}: {got:?} vs {want:?}");
        }
    }
}

#[test]
fn weights_are_learned_as_in_python() {
    let p =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/vectors/fused_weights.json");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let cases = v["cases"].as_array().unwrap();
    assert!(cases.len() >= 10);
    for (n, c) in cases.iter().enumerate() {
        let agree: Vec<[bool; 2]> = c["agree"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| [0, 1].map(|k| r[k].as_bool().unwrap()))
            .collect();
        let w = Weights::learned(&agree);
        let want: Vec<f64> = c["weights"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert!(
            (f64::from(w.codes) - want[0]).abs() < 1e-5
                && (f64::from(w.seeds) - want[1]).abs() < 1e-5,
            "case {n}: {w:?} vs {want:?}"
        );
    }
}
