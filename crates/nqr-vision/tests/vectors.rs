//! The shared test vectors (`tests/vectors/`, made by `python -m nqr_train.vectors`):
//! Rust must answer every case as the Python implementation did (pytest checks that
//! Python still does).

use std::path::PathBuf;

use nqr_vision::align::{Peak, group_corners};
use serde_json::Value;

fn vectors(name: &str) -> Vec<Value> {
    let p =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../../tests/vectors/{name}.json"));
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["cases"].as_array().unwrap().clone()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

#[test]
fn corners_group_into_the_same_rafts_as_in_python() {
    let cases = vectors("group_corners");
    assert!(cases.len() >= 50);
    for (n, c) in cases.iter().enumerate() {
        let peaks: [Vec<Peak>; 4] = std::array::from_fn(|t| {
            c["corners"][t]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| Peak {
                    x: f(&p[0]),
                    y: f(&p[1]),
                    score: f(&p[2]),
                })
                .collect()
        });
        let size = c["size"].as_array().map(|s| (f(&s[0]), f(&s[1])));
        let max_side = c["max_side"].as_f64().unwrap_or(f64::INFINITY);
        let got = group_corners(&peaks, f(&c["aspect"]), f(&c["aspect_tol"]), max_side, size);
        let want = c["rafts"].as_array().unwrap();
        assert_eq!(got.len(), want.len(), "case {n}: {got:?}");
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g.1 - f(&w["score"])).abs() < 1e-9,
                "case {n}: score {} vs {}",
                g.1,
                w["score"]
            );
            for (k, p) in g.0.iter().enumerate() {
                let q = &w["corners"][k];
                assert!(
                    (p.x - f(&q[0])).abs() < 1e-6 && (p.y - f(&q[1])).abs() < 1e-6,
                    "case {n}: corner {k} {p:?} vs {q}"
                );
            }
        }
    }
}
