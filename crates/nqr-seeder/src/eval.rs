//! `nqr-seeder eval`: the whole Rust pipeline on a farm directory, scored like
//! `nqr-train eval` (python-train/nqr_train/evaluate.py).
//!
//! Robots' inputs only (images, calibrations) go through the pipeline; labels pair
//! detected rafts with true ones (by centre) for scoring, and the truth says which
//! match is right. A query whose seeding raft, or whose true grow raft, was not
//! aligned is a miss. Every pass's distances are computed once; the transmission
//! policy is then replayed through `nqr_core::policy` for each setting.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use nalgebra::Point2;
use ndarray::Array2;
use nqr_core::align::{self, Aligner, Lenses, RaftFit};
use nqr_core::camera::{self, Lens};
use nqr_core::dataset::Farm;
use nqr_core::encode::Encoder;
use nqr_core::ensemble::l2;
use nqr_core::models::Manifest;
use nqr_core::policy::{Action, Dim, PolicyConfig, QueryPolicy};
use nqr_core::quant::Quant;
use nqr_core::runtime;
use opencv::core::Mat;
use serde_json::{Value, json};

const CELL_PX: u32 = 32;
const PASSES: u32 = 10;

fn centre(p: &[Point2<f64>]) -> Point2<f64> {
    let n = p.len() as f64;
    Point2::new(
        p.iter().map(|q| q.x).sum::<f64>() / n,
        p.iter().map(|q| q.y).sum::<f64>() / n,
    )
}

fn pts(v: &[[f64; 2]]) -> Vec<Point2<f64>> {
    v.iter().map(|p| Point2::new(p[0], p[1])).collect()
}

/// Pair labelled rafts (their corners) with fits by centre, within 3 cells; returns per label the fit index.
fn pair(labels: &[(Vec<Point2<f64>>, f64)], fits: &[RaftFit]) -> Vec<Option<usize>> {
    let mut used = vec![false; fits.len()];
    labels
        .iter()
        .map(|(corners, cell)| {
            let c = centre(corners);
            let best = fits
                .iter()
                .enumerate()
                .filter(|(n, _)| !used[*n])
                .map(|(n, f)| (n, (centre(&f.corners) - c).norm()))
                .filter(|(_, d)| *d < 3.0 * cell)
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .map(|(n, _)| n);
            if let Some(n) = best {
                used[n] = true;
            }
            best
        })
        .collect()
}

fn cell_px(vertices: &[[f64; 2]], cols: usize) -> f64 {
    let v = pts(vertices);
    let mut s = 0.0;
    let mut n = 0.0;
    for (i, p) in v.iter().enumerate() {
        if (i + 1) % (cols + 1) != 0 && i + 1 < v.len() {
            s += (v[i + 1] - p).norm();
            n += 1.0;
        }
    }
    s / n
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn ranks(d: &[Vec<f32>], truth: &[Option<usize>]) -> Vec<usize> {
    d.iter()
        .zip(truth)
        .map(|(row, t)| match t {
            Some(t) if row[*t].is_finite() => row.iter().filter(|x| **x <= row[*t]).count() - 1,
            _ => row.len().saturating_sub(1),
        })
        .collect()
}

fn topk(r: &[usize], k: usize) -> f64 {
    (1000.0 * r.iter().filter(|x| **x < k).count() as f64 / r.len().max(1) as f64).round() / 10.0
}

/// Run the pipeline on `data` with the models in `models`; the figures as JSON.
pub fn eval(data: &Path, models: &Path) -> anyhow::Result<Value> {
    let farm = Farm::open(data)?;
    let grid = farm.grid();
    let rt = runtime::init(None)?;
    let manifest = Manifest::load(models)?;
    let mut aligner = Aligner::open(rt, &manifest, &grid, 2)?;
    let mut lenses = Lenses::default();
    let mut enc_s = Encoder::open(rt, &manifest, "S", 2)?;
    let mut enc_g = Encoder::open(rt, &manifest, "G", 2)?;
    let (mut t_align, mut t_feat, mut t_code, mut t_policy) = (vec![], vec![], vec![], vec![]);

    let normalize = |img: &Mat, lens: &Lens, f: &RaftFit| -> anyhow::Result<Option<Mat>> {
        match &f.homography {
            Some(h) => Ok(Some(align::normalize(img, lens, h, &grid, CELL_PX)?)),
            None => Ok(None),
        }
    };
    // Seeding side: one raft per image.
    let mut seeding: Vec<(String, Option<Mat>)> = vec![];
    for lab in farm.seeding_labels()? {
        let lens = lenses.get(&farm, &lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        let t = Instant::now();
        let fits = aligner.align(&img, lens, true)?;
        t_align.push(t.elapsed().as_secs_f64() * 1e3);
        let which = pair(
            &[(pts(&lab.corners), cell_px(&lab.vertices, grid.cols))],
            &fits,
        )[0];
        let raft = match which {
            Some(n) => normalize(&img, lens, &fits[n])?,
            None => None,
        };
        seeding.push((lab.raft.clone(), raft));
    }
    // Growing side: the first capture of every bench.
    let mut grow_ids: Vec<Option<String>> = vec![];
    let mut growing: Vec<Mat> = vec![];
    for lab in farm
        .growing_labels()?
        .into_iter()
        .filter(|l| l.capture == 0)
    {
        let lens = lenses.get(&farm, &lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        let t = Instant::now();
        let fits = aligner.align(&img, lens, false)?;
        t_align.push(t.elapsed().as_secs_f64() * 1e3);
        let labels: Vec<_> = lab
            .rafts
            .iter()
            .map(|r| (pts(&r.corners), cell_px(&r.vertices, grid.cols)))
            .collect();
        let paired = pair(&labels, &fits);
        for (n, f) in fits.iter().enumerate() {
            if let Some(raft) = normalize(&img, lens, f)? {
                let id = paired
                    .iter()
                    .position(|p| *p == Some(n))
                    .map(|k| format!("{}/{}", lab.robot, lab.rafts[k].slot));
                grow_ids.push(id);
                growing.push(raft);
            }
        }
    }
    let corr = farm.correspondence()?;
    let truth_of: std::collections::HashMap<String, String> = corr
        .pairs
        .iter()
        .map(|p| (p.seeding.clone(), format!("{}/{}", p.grower, p.slot)))
        .collect();
    let labelled_grow: std::collections::HashSet<String> = farm
        .growing_labels()?
        .iter()
        .flat_map(|l| {
            l.rafts
                .iter()
                .map(move |r| format!("{}/{}", l.robot, r.slot))
        })
        .collect();
    let queries: Vec<&(String, Option<Mat>)> = seeding
        .iter()
        .filter(|(id, _)| truth_of.get(id).is_some_and(|g| labelled_grow.contains(g)))
        .collect();
    let truth: Vec<Option<usize>> = queries
        .iter()
        .map(|(id, raft)| {
            let g = &truth_of[id];
            raft.as_ref().and(
                grow_ids
                    .iter()
                    .position(|x| x.as_deref() == Some(g.as_str())),
            )
        })
        .collect();

    // Features once per raft (grow rafts in both orientations).
    let mut feat = |enc: &mut Encoder, r: &Mat, turned: bool| -> anyhow::Result<Array2<f32>> {
        let t = Instant::now();
        let f = enc.features(r, turned)?;
        t_feat.push(t.elapsed().as_secs_f64() * 1e3);
        Ok(f)
    };
    let fs: Vec<Option<Array2<f32>>> = queries
        .iter()
        .map(|(_, r)| r.as_ref().map(|r| feat(&mut enc_s, r, false)).transpose())
        .collect::<anyhow::Result<_>>()?;
    let fg: Vec<[Array2<f32>; 2]> = growing
        .iter()
        .map(|r| Ok([feat(&mut enc_g, r, false)?, feat(&mut enc_g, r, true)?]))
        .collect::<anyhow::Result<_>>()?;

    // Codes of every pass at both sizes, computed once.
    let n_passes = 2 * PASSES;
    type Codes = (Vec<Option<Vec<f32>>>, Vec<[Vec<f32>; 2]>);
    let mut codes: std::collections::HashMap<(usize, u32), Codes> =
        std::collections::HashMap::new();
    for dim in [Dim::F16, Dim::F128] {
        for c in 0..n_passes {
            let mut code = |enc: &mut Encoder, f: &Array2<f32>| -> anyhow::Result<Vec<f32>> {
                let t = Instant::now();
                let v = enc.code(f, c, dim)?;
                t_code.push(t.elapsed().as_secs_f64() * 1e3);
                Ok(v)
            };
            let gs: Vec<[Vec<f32>; 2]> = fg
                .iter()
                .map(|f| Ok([code(&mut enc_g, &f[0])?, code(&mut enc_g, &f[1])?]))
                .collect::<anyhow::Result<_>>()?;
            let ss: Vec<Option<Vec<f32>>> = fs
                .iter()
                .map(|f| f.as_ref().map(|f| code(&mut enc_s, f)).transpose())
                .collect::<anyhow::Result<_>>()?;
            codes.insert((dim.floats(), c), (ss, gs));
        }
    }
    let mut by_format = serde_json::Map::new();
    for quant in Quant::ALL {
        // Distances per pass and size, [query][candidate] = [as aligned, turned], with the
        // grow codes as the seeder receives them in this format.
        let mut dist = std::collections::HashMap::new();
        for (key, (ss, gs)) in &codes {
            let gq: Vec<[Vec<f32>; 2]> = gs
                .iter()
                .map(|g| [quant.round_trip(&g[0]), quant.round_trip(&g[1])])
                .collect();
            let d: Vec<Vec<[f32; 2]>> = ss
                .iter()
                .map(|s| match s {
                    Some(s) => gq.iter().map(|g| [l2(s, &g[0]), l2(s, &g[1])]).collect(),
                    None => vec![[f32::INFINITY; 2]; gq.len()],
                })
                .collect();
            dist.insert(*key, d);
        }
        by_format.insert(
            format!("{quant:?}").to_lowercase(),
            score(&dist, &truth, quant, &mut t_policy),
        );
    }
    let f32s = &by_format["f32"];
    let table2 = f32s["table2"].clone();
    let table4 = f32s["table4"].clone();
    let default = &table4[5];
    let f128 = &table2["F128"]["multi"];
    let n_q = queries.len();
    let n_c = growing.len();
    Ok::<Value, anyhow::Error>(json!({
        "data": data,
        "models": models,
        "model_version": manifest.model_version,
        "queries": n_q,
        "candidates": n_c,
        "aligned_queries": fs.iter().filter(|f| f.is_some()).count(),
        "top1": f128["top1"], "top3": f128["top3"], "top5": f128["top5"],
        "one_vs_one": table2["F128"]["one_vs_one"],
        "bytes_per_grow_raft": default["bytes_per_grow_raft"],
        "packets_per_grow_raft": default["packets_per_grow_raft"],
        "policy": "alpha 0.3, contention 0.3 (docs/results.md Table IV)",
        "table2": table2,
        "table4": table4,
        "formats": by_format,
        "stage_median_ms": {
            "align_image": median(t_align),
            "patch_features_per_raft": median(t_feat),
            "code_per_pass": median(t_code),
            "policy_per_query": median(t_policy),
        },
    }))
    .context("eval")
}

type Dist = std::collections::HashMap<(usize, u32), Vec<Vec<[f32; 2]>>>;

/// Table II (per code size) and Table IV (the policy replayed per setting) from one format's distances.
fn score(dist: &Dist, truth: &[Option<usize>], quant: Quant, t_policy: &mut Vec<f64>) -> Value {
    let n_q = truth.len();
    let n_c = dist
        .values()
        .next()
        .and_then(|d| d.first())
        .map_or(0, |r| r.len());
    let retrieval = |dim: Dim| {
        let pass = |c: u32| -> Vec<Vec<f32>> {
            dist[&(dim.floats(), c)]
                .iter()
                .map(|r| r.iter().map(|d| d[0].min(d[1])).collect())
                .collect()
        };
        let single = ranks(&pass(0), truth);
        let mut acc = vec![vec![[0f32; 2]; n_c]; n_q];
        for c in 0..PASSES {
            for (q, row) in dist[&(dim.floats(), c)].iter().enumerate() {
                for (g, d) in row.iter().enumerate() {
                    acc[q][g][0] += d[0];
                    acc[q][g][1] += d[1];
                }
            }
        }
        let multi_d: Vec<Vec<f32>> = acc
            .iter()
            .map(|r| r.iter().map(|d| d[0].min(d[1]) / PASSES as f32).collect())
            .collect();
        let multi = ranks(&multi_d, truth);
        // One-to-one over all open queries against plain nearest neighbour (10-pass distances).
        let assigned = nqr_core::ensemble::assign_one_to_one(&multi_d);
        let right = assigned
            .iter()
            .zip(truth)
            .filter(|(a, t)| a.is_some() && a == t)
            .count();
        let one_to_one_top1 = (1000.0 * right as f64 / n_q.max(1) as f64).round() / 10.0;
        let n = (n_c.max(2) - 1) as f64;
        let one_vs_one = 100.0
            * (1.0
                - single.iter().map(|r| (*r as f64).min(n) / n).sum::<f64>() / n_q.max(1) as f64);
        let pct =
            100.0 * multi.iter().map(|r| (*r as f64).min(n) / n).sum::<f64>() / n_q.max(1) as f64;
        json!({
            "one_vs_one": (one_vs_one * 10.0).round() / 10.0,
            "single": {"top1": topk(&single, 1), "top3": topk(&single, 3), "top5": topk(&single, 5)},
            "multi": {"top1": topk(&multi, 1), "top3": topk(&multi, 3), "top5": topk(&multi, 5)},
            "mean_percentile": (pct * 100.0).round() / 100.0,
            "one_to_one_top1": one_to_one_top1,
        })
    };
    let table2 = json!({"F16": retrieval(Dim::F16), "F128": retrieval(Dim::F128)});

    // The transmission policy, replayed through the state machine.
    let settings: Vec<(f32, Option<f32>)> = vec![
        (f32::INFINITY, None),
        (0.3, None),
        (0.15, None),
        (0.075, None),
        (f32::NEG_INFINITY, None),
        (0.3, Some(0.3)),
        (0.3, Some(0.15)),
    ];
    let mut table4 = vec![];
    for (alpha, contention) in &settings {
        let cfg = PolicyConfig {
            alpha: *alpha,
            contention: *contention,
            ..Default::default()
        };
        let (mut floats, mut packets, mut top1, mut top3) = (0.0, 0.0, 0usize, 0usize);
        for q in 0..n_q {
            let t = Instant::now();
            let (mut pol, first) = QueryPolicy::start(cfg, n_c);
            let mut action = Some(first);
            while let Some(Action::Request {
                pass,
                dim,
                candidates,
            }) = action
            {
                floats += (dim.floats() * candidates.len()) as f64 / n_c as f64;
                packets += candidates.len() as f64 / n_c as f64;
                let d = &dist[&(dim.floats(), pass)][q];
                let mut next = None;
                for g in candidates {
                    if let Some(a) = pol.on_codes(g, pass, d[g]) {
                        next = Some(a);
                    }
                }
                action = next.or_else(|| pol.on_timeout());
            }
            t_policy.push(t.elapsed().as_secs_f64() * 1e3);
            let ranking = pol.distances().ranking();
            if let Some(t) = truth[q] {
                let pos = ranking.iter().position(|(c, _)| *c == t);
                top1 += usize::from(pos == Some(0));
                top3 += usize::from(pos.is_some_and(|p| p < 3));
            }
        }
        let per = |x: f64| (x / n_q.max(1) as f64 * 100.0).round() / 100.0;
        table4.push(json!({
            "alpha": if alpha.is_finite() { json!(alpha) } else { json!(if *alpha > 0.0 { "inf" } else { "-inf" }) },
            "contention": contention,
            "floats_per_candidate": per(floats),
            "bytes_per_grow_raft": per(floats * quant.bytes_per_float() as f64),
            "packets_per_grow_raft": per(packets),
            "top1": topk(&vec![0; top1].into_iter().chain(vec![9; n_q - top1]).collect::<Vec<_>>(), 1),
            "top3": topk(&vec![0; top3].into_iter().chain(vec![9; n_q - top3]).collect::<Vec<_>>(), 1),
        }));
    }
    json!({"table2": table2, "table4": table4})
}
