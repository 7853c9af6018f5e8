//! The shared test vectors (`tests/vectors/`, made by `python -m nqr_train.vectors`):
//! Rust must answer every case as the Python implementation did (pytest checks that
//! Python still does).

use std::path::PathBuf;

use nalgebra::Point2;
use ndarray::{Array2, Array3};
use nqr_core::RaftGrid;
use nqr_core::dataset::CameraCalibration;
use nqr_core::grid;
use nqr_vision::align::{self, Peak, bench_guesses, group_corners, largest_raft};
use nqr_vision::camera::Lens;
use nqr_vision::seeds;
use opencv::prelude::*;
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

fn rows(v: &Value) -> &Vec<Value> {
    v.as_array().unwrap()
}

fn points(v: &Value) -> Vec<Point2<f64>> {
    rows(v)
        .iter()
        .map(|p| Point2::new(f(&p[0]), f(&p[1])))
        .collect()
}

/// The largest distance between two lists of points of the same length.
fn worst(got: &[Point2<f64>], want: &[Point2<f64>]) -> f64 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max)
}

fn seed_list(v: &[(f64, f64)]) -> Vec<Point2<f64>> {
    v.iter().map(|&(x, y)| Point2::new(x, y)).collect()
}

/// Corner peaks by type: four lists of [x, y, score].
fn peaks_of(by_type: &Value) -> [Vec<Peak>; 4] {
    std::array::from_fn(|t| {
        by_type[t]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| Peak {
                x: f(&p[0]),
                y: f(&p[1]),
                score: f(&p[2]),
            })
            .collect()
    })
}

#[test]
fn a_lone_raft_is_found_as_in_python() {
    let cases = vectors("largest_raft");
    assert!(cases.len() >= 50);
    for (n, c) in cases.iter().enumerate() {
        let got = largest_raft(
            &peaks_of(&c["corners"]),
            f(&c["aspect"]),
            f(&c["aspect_tol"]),
        );
        match (&got, c["raft"].is_null()) {
            (None, true) => {}
            (Some((q, score)), false) => {
                let w = &c["raft"];
                assert!((score - f(&w["score"])).abs() < 1e-9, "case {n}");
                for (k, p) in q.iter().enumerate() {
                    let e = &w["corners"][k];
                    assert!(
                        (p.x - f(&e[0])).abs() < 1e-6 && (p.y - f(&e[1])).abs() < 1e-6,
                        "case {n}: corner {k} {p:?} vs {e}"
                    );
                }
            }
            _ => panic!("case {n}: {got:?} vs {}", c["raft"]),
        }
    }
}

#[test]
fn bench_holes_are_guessed_as_in_python() {
    let cases = vectors("bench_guesses");
    assert!(cases.len() >= 50);
    let mut guessed = 0;
    for (n, c) in cases.iter().enumerate() {
        let peaks = peaks_of(&c["peaks"]);
        let rafts: Vec<([Point2<f64>; 4], f64)> = rows(&c["rafts"])
            .iter()
            .map(|r| {
                let q = points(&r["corners"]);
                ([q[0], q[1], q[2], q[3]], f(&r["score"]))
            })
            .collect();
        let size = (f(&c["size"][0]), f(&c["size"][1]));
        let most = c["most"].as_u64().unwrap() as usize;
        let got = bench_guesses(&peaks, size, &rafts, most);
        let want = rows(&c["guesses"]);
        assert_eq!(got.len(), want.len(), "case {n}: {got:?}");
        for (g, w) in got.iter().zip(want) {
            assert!(worst(g, &points(w)) < 1e-6, "case {n}: {g:?} vs {w}");
        }
        guessed += got.len();
    }
    assert!(guessed >= 10);
}

#[test]
fn corners_group_into_the_same_rafts_as_in_python() {
    let cases = vectors("group_corners");
    assert!(cases.len() >= 50);
    for (n, c) in cases.iter().enumerate() {
        let peaks = peaks_of(&c["corners"]);
        let size = c["size"].as_array().map(|s| (f(&s[0]), f(&s[1])));
        let max_side = c["max_side"].as_f64().unwrap_or(f64::INFINITY);
        let strong = f(&c["strong"]);
        let got = group_corners(
            &peaks,
            f(&c["aspect"]),
            f(&c["aspect_tol"]),
            max_side,
            size,
            strong,
        );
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

#[test]
fn labelled_grids_fit_the_same_homography_as_in_python() {
    let cases = vectors("fit_grid");
    assert!(cases.len() >= 20);
    for (n, c) in cases.iter().enumerate() {
        let size = |k: &str| c[k].as_u64().unwrap() as usize;
        let grid = RaftGrid::new(size("rows"), size("cols")).unwrap();
        let frame: Vec<Point2<f64>> = (0..grid.vertex_count())
            .map(|i| grid.vertex_position(i))
            .collect();
        let want = points(&c["fitted_vertices"]);
        let fitted = |h: &nalgebra::Matrix3<f64>| -> Vec<Point2<f64>> {
            frame.iter().map(|p| grid::apply(h, *p)).collect()
        };
        // The fit alone, on the vertices as Python undistorted them.
        let h = grid::fit_homography(&frame, &points(&c["undistorted"])).unwrap();
        let e = worst(&fitted(&h), &want);
        // The lens too, from the raw labelled vertices.
        let cal: CameraCalibration = serde_json::from_value(c["calibration"].clone()).unwrap();
        let lens = Lens::new(&cal).unwrap();
        let raw: Vec<[f64; 2]> = rows(&c["vertices"])
            .iter()
            .map(|p| [f(&p[0]), f(&p[1])])
            .collect();
        let h = align::raft_from_label_vertices(&lens, &raw, &grid).unwrap();
        let e_lens = worst(&fitted(&h), &want);
        // Python's cv2.findHomography refines the least-squares fit on the reprojection
        // error; nqr_core's is the normalized DLT alone. They agree on exact vertices (the
        // simulator's labels; these are rounded to 1e-4 px) and part by up to ~0.15 of the
        // vertices' noise with it (0.1 px at 1 px, on the smallest grids).
        let tol = 1e-4 + 0.2 * f(&c["noise_px"]);
        assert!(
            e < tol && e_lens < tol,
            "case {n}: fitted vertices {e} px (fit alone), {e_lens} px (with the lens) from Python's"
        );
    }
}

#[test]
fn both_lens_models_undistort_and_warp_as_in_python() {
    let cases = vectors("lens");
    assert!(cases.len() >= 20);
    let mut models = std::collections::BTreeSet::new();
    for (n, c) in cases.iter().enumerate() {
        let cal: CameraCalibration = serde_json::from_value(c["calibration"].clone()).unwrap();
        models.insert(cal.model.clone());
        let lens = Lens::new(&cal).unwrap();
        let size = (
            c["size"][0].as_i64().unwrap(),
            c["size"][1].as_i64().unwrap(),
        );
        let got = (i64::from(lens.und_width), i64::from(lens.und_height));
        assert_eq!(got, size, "case {n}: the undistorted image's size");
        let raw = points(&c["raw"]);
        let und = lens.undistort_points(&raw).unwrap();
        let e = worst(&und, &points(&c["undistorted"]));
        assert!(
            e < 1e-6,
            "case {n} ({}): undistorted {e} px from Python's",
            cal.model
        );
        let back = worst(&lens.distort_points(&und).unwrap(), &raw);
        assert!(back < 1e-2, "case {n}: round trip {back} px"); // 30 iterations
        let h = rows(&c["H"]);
        let h = nalgebra::Matrix3::from_fn(|i, j| f(&h[i][j]));
        let (mx, my) = lens.raw_maps(&h, 300, 200).unwrap();
        let (sx, sy) = (
            mx.data_typed::<f32>().unwrap(),
            my.data_typed::<f32>().unwrap(),
        );
        let got: Vec<Point2<f64>> = rows(&c["out"])
            .iter()
            .map(|o| {
                let i = (o[1].as_u64().unwrap() * 300 + o[0].as_u64().unwrap()) as usize;
                Point2::new(f64::from(sx[i]), f64::from(sy[i]))
            })
            .collect();
        let e = worst(&got, &points(&c["maps"]));
        assert!(
            e < 1e-3,
            "case {n} ({}): warp maps {e} px from Python's",
            cal.model
        );
    }
    assert_eq!(models.len(), 2, "{models:?}");
}

#[test]
fn seeds_read_off_the_detector_as_in_python() {
    let cases = vectors("seed_points");
    assert!(cases.len() >= 20);
    let (mut n_seeds, mut n_counted) = (0, 0);
    for (n, c) in cases.iter().enumerate() {
        let o = rows(&c["output"]);
        let (ch, h, w) = (o.len(), rows(&o[0]).len(), rows(&o[0][0]).len());
        let out = Array3::from_shape_fn((ch, h, w), |(k, i, j)| f(&o[k][i][j]) as f32);
        // Each peak counted by its density.
        let got = seeds::seed_points(&out.view(), f(&c["threshold"]));
        let want = points(&c["seeds"]);
        assert_eq!(got.len(), want.len(), "case {n}: {got:?}");
        assert!(worst(&seed_list(&got), &want) < 1e-6, "case {n}: {got:?}");
        n_seeds += got.len();
        // Each candidate peak counted by the seed counter's logits.
        let peaks = align::decode(&out.view(), 0, 1, f(&c["counter_threshold"]));
        let l = rows(&c["logits"]);
        assert_eq!(l.len(), peaks.len(), "case {n}: candidate peaks");
        let logits = Array2::from_shape_fn((l.len(), 5), |(i, k)| f(&l[i][k]) as f32);
        let pile_bias = f(&c["pile_bias"]) as f32;
        let got = seeds::counted_points(&out.view(), &peaks, &logits.view(), pile_bias);
        let want = points(&c["counted_seeds"]);
        assert_eq!(got.len(), want.len(), "case {n}: {got:?}");
        assert!(worst(&seed_list(&got), &want) < 1e-6, "case {n}: {got:?}");
        n_counted += got.len();
    }
    assert!(n_seeds > 100 && n_counted > 100, "{n_seeds} {n_counted}");
}

#[test]
fn soil_contrast_marks_the_same_plant_pixels_as_in_python() {
    use nqr_vision::growth::{SUB, soil_contrast_mask, subpatch_shares};
    let cases = vectors("soil_contrast");
    assert!(cases.len() >= 8);
    for (n, c) in cases.iter().enumerate() {
        let (r, k, px) = (
            c["rows"].as_u64().unwrap() as usize,
            c["cols"].as_u64().unwrap() as usize,
            c["cell_px"].as_u64().unwrap() as usize,
        );
        let hex = c["bgr_hex"].as_str().unwrap();
        let bytes: Vec<u8> = (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
            .collect();
        let bgr: Vec<opencv::core::Vec3b> = bytes
            .chunks_exact(3)
            .map(|p| opencv::core::Vec3b::from([p[0], p[1], p[2]]))
            .collect();
        let img =
            opencv::core::Mat::new_rows_cols_with_data((r * px) as i32, (k * px) as i32, &bgr)
                .unwrap()
                .try_clone()
                .unwrap();
        let grid = RaftGrid::new(r, k).unwrap();
        let got = subpatch_shares(&soil_contrast_mask(&img, px).unwrap(), &grid, px).unwrap();
        // Python's shares are a raster [rows*5 x cols*5]; Rust's cell-major.
        let want = rows(&c["shares"]);
        let (mut total, mut worst) = (0.0, 0.0f64);
        for (y, line) in want.iter().enumerate() {
            for (x, w) in rows(line).iter().enumerate() {
                let i = ((y / SUB) * k + x / SUB) * SUB * SUB + (y % SUB) * SUB + x % SUB;
                let d = (f64::from(got[i]) - f(w)).abs();
                total += d;
                worst = worst.max(d);
            }
        }
        // One pixel of a 4 x 4 sub-patch may fall the other way (OpenCV builds round Lab
        // differently by a unit).
        assert!(
            worst <= 1.0 / 16.0 + 1e-6,
            "case {n}: a sub-patch off by {worst}"
        );
        assert!(
            total / got.len() as f64 <= 0.005,
            "case {n}: shares off by {total}"
        );
    }
}
