//! `nqr-tools eval`: the whole Rust pipeline on a farm directory, scored like
//! `nqr-train eval` (python-train/nqr_train/evaluate.py).
//!
//! Robots' inputs only (images, calibrations) go through the pipeline; labels pair
//! detected rafts with true ones (by centre) for scoring, and the truth says which
//! match is right. A query whose seeding raft, or whose true grow raft, was not
//! aligned is a miss. Every pass's distances are computed once; the transmission
//! policy is then replayed through `nqr_core::policy` for each setting.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use nalgebra::Point2;
use nqr_core::dataset::Farm;
use nqr_core::ensemble::l2;
use nqr_core::health::{self, na, pct};
use nqr_core::policy::{Action, Dim, GERMINATION_DAYS, PolicyConfig, QueryPolicy};
use nqr_core::quant::Quant;
use nqr_core::seedplant::{self, Pattern};
use nqr_vision::align::{self, Lenses, RaftFit};
use nqr_vision::camera;
use nqr_vision::growth::PlantCover;
use nqr_vision::models::Manifest;
use nqr_vision::pipeline::{EncodedRaft, Pipeline, Side, StageTimes};
use nqr_vision::runtime;
use nqr_vision::seedplant::SeedPlant;
use serde::Serialize;

const PASSES: u32 = 10;
const BOX_TOL: f64 = 0.25; // cells, as in python-train/nqr_train/evaluate.py
const VERTEX_TOL: f64 = 0.1;

// Every report struct lists its fields in alphabetical order: the JSON keeps the key
// order it had when it was built as a `serde_json::Value` (and the committed docs/runs
// files theirs).

/// What `nqr-tools eval` writes: the headline figures, then every table.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub aligned_queries: usize,
    pub alignment: Sides<AlignReport>,
    /// Of the default policy row (Table IV, alpha 0.3, contention 0.3).
    pub bytes_per_grow_raft: Option<f64>,
    pub candidates: usize,
    pub data: PathBuf,
    /// Per code format (`f32`, `f16`, ...), the tables with its codes.
    pub formats: BTreeMap<String, FormatScore>,
    /// The model set's identity (`Manifest::model_id`): which matching networks scored.
    pub model_version: String,
    pub models: PathBuf,
    pub one_vs_one: Option<f64>,
    pub ort_threads: usize,
    pub packets_per_grow_raft: Option<f64>,
    pub policy: &'static str,
    pub queries: usize,
    /// Matching by seeds against plants (None: the models lack seeds.onnx, or the
    /// plants.onnx of the network cover).
    pub seed_plant: Option<SeedPlantReport>,
    pub stage_median_ms: StageMedians,
    /// As `formats["f32"]`.
    pub table2: Table2,
    pub table4: Vec<PolicyRow>,
    /// Multi-pass F128 retrieval.
    pub top1: Option<f64>,
    pub top3: Option<f64>,
    pub top5: Option<f64>,
}

/// Seed-plant matching (`nqr_core::seedplant`): each aligned seeding raft's seeds
/// against each aligned grow raft's plant shares at the first capture.
#[derive(Debug, Clone, Serialize)]
pub struct SeedPlantReport {
    /// Where the grow rafts' plant pixels came from.
    pub plant_cover: PlantCover,
    /// Rafts whose side gave a pattern (seeds found; plants neither absent nor everywhere).
    pub patterns: Sides<usize>,
    pub ms_per_raft: Sides<Option<f64>>,
    pub one_to_one_top1: Option<f64>,
    pub one_vs_one: Option<f64>,
    pub seeds_per_raft_median: Option<f64>,
    pub top: TopK,
    /// As the seeder ranks: only the grow rafts captured `germination_days` after the
    /// seeding raft (the seeder's default window); a true match outside it is a miss.
    pub in_window: WindowTopK,
}

/// Seed-plant figures within the germination window.
#[derive(Debug, Clone, Serialize)]
pub struct WindowTopK {
    pub germination_days: [f64; 2],
    /// Mean grow rafts in a query's window.
    pub mean_candidates: Option<f64>,
    pub top1: Option<f64>,
    pub one_to_one_top1: Option<f64>,
    /// The seeder's decisions replayed over every query at once
    /// (`seedplant::decide_most_certain_first` at `margin`).
    pub decisions: Decisions,
    /// Seed-plant and multi-pass F128 code distances summed on one scale
    /// (`seedplant::fused`), as adaptation's self-training ranks.
    pub fused: Fused,
    /// A seeder matching by both (`matching = "fused"`) replayed.
    pub fused_seeder: FusedSeeder,
    /// The same seeder under other policies (`FUSED_POLICIES`), up to asking every grow
    /// raft in the window for every pass: what the default policy's savings cost it.
    pub fused_seeder_by_policy: Vec<FusedPolicyRow>,
}

/// The fused seeder replayed under one policy (`[policy]` alpha and contention).
#[derive(Debug, Clone, Serialize)]
pub struct FusedPolicyRow {
    pub alpha: Alpha,
    /// None: every candidate is asked.
    pub contention: Option<f64>,
    pub floats_per_candidate: Option<f64>,
    pub weights: seedplant::Weights,
    pub top1: Option<f64>,
    /// At the default margin.
    pub decisions: Decisions,
}

/// A seeder matching by codes and seeds together, replayed over every query at once:
/// the default policy (`PolicyConfig::SEEDER`) over each query's window in the default
/// code format, then its grow rafts ranked by both distances on the query's own scale
/// (`seedplant::rank_fused`) and decided the most certain first; first with equal
/// weights, then with the weights learned from those decisions (`Weights::learned`),
/// learned again from the decisions those weights take until they settle: a running
/// seeder learns from decisions its learned weights took. The decisions settle as the
/// daemon's do (a "no match" tried again without the grow rafts others took), but a
/// query tried again keeps its ranking where the daemon asks its codes again, and the
/// weights learn from every decision, not the latest 500.
#[derive(Debug, Clone, Serialize)]
pub struct FusedSeeder {
    /// With equal weights: top-1 and the decisions at the default margin.
    pub equal_weights_top1: Option<f64>,
    pub equal_weights_decisions: Decisions,
    /// The weights learned, the figures below are with them, and how many times they
    /// were learned before they settled (at most `LEARNING_ROUNDS`).
    pub weights: seedplant::Weights,
    pub learning_rounds: u32,
    /// Queries whose own ranking puts their true grow raft first.
    pub top1: Option<f64>,
    /// Code floats asked per grow raft in a query's window, on average.
    pub floats_per_candidate: Option<f64>,
    /// At the default margin (`seedplant::FUSED_MARGIN`).
    pub decisions: Decisions,
    /// At other margins, for choosing one on a farm with truth.
    pub by_margin: Vec<Decisions>,
}

/// Top-1 of seed-plant and code distances together, and of the codes alone in the
/// same window.
#[derive(Debug, Clone, Serialize)]
pub struct Fused {
    pub top1: Option<f64>,
    pub one_to_one_top1: Option<f64>,
    pub codes_top1: Option<f64>,
    pub codes_one_to_one_top1: Option<f64>,
}

/// A seeder's decisions, replayed as they settle (`seedplant::decide_until_settled`: a
/// "no match" is tried again once other decisions take some of its grow rafts, as the
/// daemon retries it).
#[derive(Debug, Clone, Serialize)]
pub struct Decisions {
    pub margin: f32,
    /// Share of queries decided (the rest: "no match").
    pub decided: Option<f64>,
    /// Share of the decisions that are right.
    pub right: Option<f64>,
    /// Share of queries whose answer is right: the grow raft decided, or for a "no
    /// match" the best grow raft left to it (the first of its record's ranking).
    pub answer_top1: Option<f64>,
    /// As `answer_top1`, but a "no match" answered by the seeder's guess: the "no match"
    /// queries assigned one-to-one over their rankings (`ensemble::assign_ranked`).
    pub assigned_answer_top1: Option<f64>,
    /// Passes until a pass decided nothing more.
    pub passes: usize,
    /// After the first pass alone.
    pub first_pass: FirstPass,
}

/// Decisions after one pass of `seedplant::decide_most_certain_first`.
#[derive(Debug, Clone, Serialize)]
pub struct FirstPass {
    pub decided: Option<f64>,
    pub right: Option<f64>,
}

/// A figure per side of the farm.
#[derive(Debug, Clone, Serialize)]
pub struct Sides<T> {
    pub growing: T,
    pub seeding: T,
}

/// How well one side's labelled rafts were aligned.
#[derive(Debug, Clone, Serialize)]
pub struct AlignReport {
    pub aligned: usize,
    pub aligned_share: Option<f64>,
    pub corner_accuracy: Option<f64>,
    pub corner_rmse_px: Option<f64>,
    pub corner_tolerance_cells: f64,
    pub detection_accuracy: Option<f64>,
    pub fitted_vertex_accuracy: Option<f64>,
    pub rafts: usize,
    pub vertex_tolerance_cells: f64,
}

/// Table II and Table IV with one code format.
#[derive(Debug, Clone, Serialize)]
pub struct FormatScore {
    pub table2: Table2,
    pub table4: Vec<PolicyRow>,
}

/// Table II: retrieval per code size.
#[derive(Debug, Clone, Serialize)]
pub struct Table2 {
    #[serde(rename = "F128")]
    pub f128: Retrieval,
    #[serde(rename = "F16")]
    pub f16: Retrieval,
}

/// One row of Table II.
#[derive(Debug, Clone, Serialize)]
pub struct Retrieval {
    pub mean_percentile: Option<f64>,
    /// Ten passes' distances averaged.
    pub multi: TopK,
    pub one_to_one_top1: Option<f64>,
    pub one_vs_one: Option<f64>,
    /// The first pass alone.
    pub single: TopK,
}

/// Top-k accuracies in percent.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TopK {
    pub top1: Option<f64>,
    pub top3: Option<f64>,
    pub top5: Option<f64>,
}

/// One row of Table IV: a policy setting replayed.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyRow {
    pub alpha: Alpha,
    pub bytes_per_grow_raft: Option<f64>,
    /// None: every candidate is asked.
    pub contention: Option<f64>,
    pub floats_per_candidate: Option<f64>,
    pub packets_per_grow_raft: Option<f64>,
    pub top1: Option<f64>,
    pub top3: Option<f64>,
}

/// A policy's margin: a number, or "inf" / "-inf", which JSON has no number for.
#[derive(Debug, Clone, Copy, Serialize)]
#[serde(untagged)]
pub enum Alpha {
    Finite(f64),
    Infinite(&'static str),
}

impl Alpha {
    // Widened from the policy's f32, as the report has always printed it.
    fn of(alpha: f32) -> Self {
        if alpha.is_finite() {
            Alpha::Finite(f64::from(alpha))
        } else if alpha > 0.0 {
            Alpha::Infinite("inf")
        } else {
            Alpha::Infinite("-inf")
        }
    }
}

/// Median time per stage and image, in milliseconds (None over no images).
#[derive(Debug, Clone, Serialize)]
pub struct StageMedians {
    pub bench_image: ImageStages,
    pub code_per_pass: Option<f64>,
    pub policy_per_query: Option<f64>,
    pub seeding_image: ImageStages,
}

/// The pipeline's stages of one image (`nqr_vision::pipeline::StageTimes`).
#[derive(Debug, Clone, Serialize)]
pub struct ImageStages {
    pub bbox_nn: Option<f64>,
    pub matching_nn: Option<f64>,
    pub patch_extraction: Option<f64>,
    pub total: Option<f64>,
    pub undistort: Option<f64>,
    pub vertex_nn: Option<f64>,
}

impl EvalReport {
    /// Each side's alignment against `min` (`nqr_core::health::check_aligned`).
    pub fn check_aligned(&self, farm: &Path, min: f64) -> Result<(), String> {
        let (s, g) = (&self.alignment.seeding, &self.alignment.growing);
        health::check_sides_aligned(farm, (s.aligned, s.rafts), (g.aligned, g.rafts), min)
    }
}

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

/// How well one labelled raft was aligned.
#[derive(Default)]
struct AlignScore {
    rafts: usize,
    detected: usize,
    /// Paired with a fit whose grid was accepted.
    fitted: usize,
    corners_ok: usize,
    corner_sq: Vec<f64>,
    vertices: usize,
    vertices_ok: usize,
}

impl AlignScore {
    /// `fit` is the detection paired with the label (None: missed).
    fn add(
        &mut self,
        corners: &[[f64; 2]],
        vertices: &[[f64; 2]],
        cell: f64,
        fit: Option<&RaftFit>,
    ) {
        self.rafts += 1;
        self.vertices += vertices.len();
        let Some(f) = fit else { return };
        self.detected += 1;
        self.fitted += usize::from(f.homography.is_some());
        let want =
            align::image_order(&[0, 1, 2, 3].map(|k| Point2::new(corners[k][0], corners[k][1])));
        let got = align::image_order(&f.corners);
        let err: Vec<f64> = want.iter().zip(&got).map(|(a, b)| (a - b).norm()).collect();
        self.corners_ok += usize::from(err.iter().all(|e| *e <= BOX_TOL * cell));
        self.corner_sq.extend(err.iter().map(|e| e * e));
        if f.vertices.len() == vertices.len() {
            // The fit reads the raft one of two ways round: score the nearer reading.
            let hits = |rev: bool| {
                let n = vertices.len();
                (0..n)
                    .filter(|&i| {
                        let v = vertices[if rev { n - 1 - i } else { i }];
                        (f.vertices[i] - Point2::new(v[0], v[1])).norm() <= VERTEX_TOL * cell
                    })
                    .count()
            };
            self.vertices_ok += hits(false).max(hits(true));
        }
    }

    fn report(&self) -> AlignReport {
        let rmse = health::mean(&self.corner_sq).map(|m| (m.sqrt() * 100.0).round() / 100.0);
        AlignReport {
            rafts: self.rafts,
            aligned: self.fitted,
            aligned_share: health::share(self.fitted, self.rafts),
            detection_accuracy: pct(self.detected, self.rafts),
            corner_accuracy: pct(self.corners_ok, self.rafts),
            corner_rmse_px: rmse,
            corner_tolerance_cells: BOX_TOL,
            fitted_vertex_accuracy: pct(self.vertices_ok, self.vertices),
            vertex_tolerance_cells: VERTEX_TOL,
        }
    }
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied()
}

/// The rank of each query's true candidate; a query without one (not aligned, or its
/// grow raft not aligned) ranks past every candidate: a miss, even with no candidates.
fn ranks(d: &[Vec<f32>], truth: &[Option<usize>]) -> Vec<usize> {
    d.iter()
        .zip(truth)
        .map(|(row, t)| match t {
            Some(t) if row[*t].is_finite() => row.iter().filter(|x| **x <= row[*t]).count() - 1,
            _ => usize::MAX,
        })
        .collect()
}

/// Top-k accuracy in percent; None over no queries.
fn topk(r: &[usize], k: usize) -> Option<f64> {
    pct(r.iter().filter(|x| **x < k).count(), r.len())
}

/// Mean of `rank / (candidates - 1)` in percent (0: always first); None without queries
/// or with fewer than two candidates, where a rank says nothing.
fn mean_rank_share(r: &[usize], n_c: usize) -> Option<f64> {
    let n = n_c.checked_sub(1).filter(|n| *n > 0)? as f64;
    health::mean(&r.iter().map(|r| (*r as f64).min(n) / n).collect::<Vec<_>>()).map(|m| 100.0 * m)
}

/// Run the pipeline on `data` with the models in `models`; every figure.
pub fn eval(data: &Path, models: &Path, cover: PlantCover) -> anyhow::Result<EvalReport> {
    let farm = Farm::open(data)?;
    let grid = farm.grid();
    let rt = runtime::init(None)?;
    let manifest = Manifest::load(models)?;
    let mut seeder = Pipeline::open(rt, &manifest, &grid, Side::Seeding, 2)?;
    let mut grower = Pipeline::open(rt, &manifest, &grid, Side::Growing, 2)?;
    let mut lenses = Lenses::default();
    let (mut t_code, mut t_policy) = (vec![], vec![]);
    let mut stages: [Vec<StageTimes>; 2] = [vec![], vec![]];
    let mut scores: [AlignScore; 2] = Default::default();
    let mut sp = SeedPlant::open_if_listed(rt, &manifest, 2, Some(cover))?;
    // Per seeding image and per accepted grow raft: the seed-plant pattern, its ms, seeds.
    let (mut sp_seed, mut sp_grow) = (vec![], vec![]);
    let (mut sp_ms, mut sp_counts): ([Vec<f64>; 2], Vec<f64>) = Default::default();

    // Seeding side: one raft per image, encoded as it lies and turned.
    let mut seeding: Vec<(String, Option<EncodedRaft>)> = vec![];
    let mut seeded: Vec<f64> = vec![];
    let seeding_file = farm.root.join("labels/seeding.jsonl");
    for lab in farm.seeding_labels()? {
        seeded.push(days(&lab.time, &seeding_file)?);
        let lens = lenses.get(&farm, &lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        let (rafts, times) = seeder.process(&img, lens)?;
        stages[0].push(times);
        let fits: Vec<RaftFit> = rafts.iter().map(|r| r.fit.clone()).collect();
        let cell = cell_px(&lab.vertices, grid.cols);
        let which = pair(&[(pts(&lab.corners), cell)], &fits)[0];
        scores[0].add(&lab.corners, &lab.vertices, cell, which.map(|n| &fits[n]));
        let raft = which
            .and_then(|n| rafts.into_iter().nth(n))
            .filter(EncodedRaft::accepted);
        if let Some(sp) = sp.as_mut() {
            let found = match raft.as_ref().and_then(|r| r.fit.homography) {
                Some(h) => {
                    let t = Instant::now();
                    let (seeds, p) = sp.seeding(&img, lens, &h, &grid)?;
                    sp_ms[0].push(t.elapsed().as_secs_f64() * 1e3);
                    sp_counts.push(seeds.len() as f64);
                    p
                }
                None => None,
            };
            sp_seed.push(found);
        }
        seeding.push((lab.raft.clone(), raft));
    }
    // Growing side: the first capture of every bench.
    let mut grow_ids: Vec<Option<String>> = vec![];
    let mut growing: Vec<EncodedRaft> = vec![];
    let mut captured: Vec<f64> = vec![];
    let growing_file = farm.root.join("labels/growing.jsonl");
    for lab in farm
        .growing_labels()?
        .into_iter()
        .filter(|l| l.capture == 0)
    {
        let t = days(&lab.time, &growing_file)?;
        let lens = lenses.get(&farm, &lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        let (rafts, times) = grower.process(&img, lens)?;
        stages[1].push(times);
        let fits: Vec<RaftFit> = rafts.iter().map(|r| r.fit.clone()).collect();
        let labels: Vec<_> = lab
            .rafts
            .iter()
            .map(|r| (pts(&r.corners), cell_px(&r.vertices, grid.cols)))
            .collect();
        let paired = pair(&labels, &fits);
        for ((r, (_, cell)), p) in lab.rafts.iter().zip(&labels).zip(&paired) {
            scores[1].add(&r.corners, &r.vertices, *cell, p.map(|n| &fits[n]));
        }
        for (n, r) in rafts.into_iter().enumerate() {
            if r.accepted() {
                if let (Some(sp), Some(h)) = (sp.as_mut(), r.fit.homography) {
                    let t = Instant::now();
                    sp_grow.push(sp.growing(&img, lens, &h, &grid)?.1);
                    sp_ms[1].push(t.elapsed().as_secs_f64() * 1e3);
                }
                let id = paired
                    .iter()
                    .position(|p| *p == Some(n))
                    .map(|k| format!("{}/{}", lab.robot, lab.rafts[k].slot));
                grow_ids.push(id);
                growing.push(r);
                captured.push(t);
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
    // A query: a seeding raft whose true grow raft is labelled.
    let is_query = |id: &String| truth_of.get(id).is_some_and(|g| labelled_grow.contains(g));
    let queries: Vec<&(String, Option<EncodedRaft>)> =
        seeding.iter().filter(|(id, _)| is_query(id)).collect();
    let (sp_queries, query_seeded): (Vec<Option<&Pattern>>, Vec<f64>) = seeding
        .iter()
        .zip(&sp_seed)
        .zip(&seeded)
        .filter(|(((id, _), _), _)| is_query(id))
        .map(|((_, p), t)| (p.as_ref(), *t))
        .unzip();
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

    // Codes of every pass at both sizes, computed once: seeding rafts in both readings,
    // grow rafts as they lie.
    let n_passes = 2 * PASSES;
    type Codes = (Vec<Option<Vec<Vec<f32>>>>, Vec<Vec<f32>>);
    let mut codes: std::collections::HashMap<(usize, u32), Codes> =
        std::collections::HashMap::new();
    for dim in [Dim::F16, Dim::F128] {
        for c in 0..n_passes {
            let mut code = |p: &mut Pipeline, r: &EncodedRaft| -> anyhow::Result<Vec<Vec<f32>>> {
                let t = Instant::now();
                let v = p.codes(r, c, dim)?;
                t_code.push(t.elapsed().as_secs_f64() * 1e3 / v.len() as f64);
                Ok(v)
            };
            let gs: Vec<Vec<f32>> = growing
                .iter()
                .map(|r| Ok(code(&mut grower, r)?.remove(0)))
                .collect::<anyhow::Result<_>>()?;
            let ss: Vec<Option<Vec<Vec<f32>>>> = queries
                .iter()
                .map(|(_, r)| r.as_ref().map(|r| code(&mut seeder, r)).transpose())
                .collect::<anyhow::Result<_>>()?;
            codes.insert((dim.floats(), c), (ss, gs));
        }
    }
    // Multi-pass F128 distances of f32 codes, for seed-plant matching's fused figure;
    // every pass's distances in the seeders' default format, for the fused seeder's replay.
    let mut code_d = vec![];
    let mut seeder_dist = Dist::new();
    let mut by_format = BTreeMap::new();
    for quant in Quant::ALL {
        // Distances per pass and size, [query][candidate] = [as aligned, turned], with the
        // grow codes as the seeder receives them in this format.
        let mut dist = std::collections::HashMap::new();
        for (key, (ss, gs)) in &codes {
            let gq: Vec<Vec<f32>> = gs.iter().map(|g| quant.round_trip(g)).collect();
            let d: Vec<Vec<[f32; 2]>> = ss
                .iter()
                .map(|s| match s {
                    Some(s) => gq.iter().map(|g| [l2(&s[0], g), l2(&s[1], g)]).collect(),
                    None => vec![[f32::INFINITY; 2]; gq.len()],
                })
                .collect();
            dist.insert(*key, d);
        }
        if quant == Quant::F32 {
            code_d = multi_pass(&dist, Dim::F128);
        }
        by_format.insert(
            format!("{quant:?}").to_lowercase(),
            score(&dist, &truth, quant, &mut t_policy),
        );
        if quant == Quant::DEFAULT {
            seeder_dist = dist;
        }
    }
    let f32s = by_format.get("f32").context("eval: no f32 format")?;
    let (table2, table4) = (f32s.table2.clone(), f32s.table4.clone());
    let default = table4.get(5).context("eval: no default policy row")?;
    let f128 = table2.f128.multi;
    Ok(EvalReport {
        data: data.to_path_buf(),
        models: models.to_path_buf(),
        model_version: manifest.model_id()?,
        queries: queries.len(),
        candidates: growing.len(),
        aligned_queries: queries.iter().filter(|(_, r)| r.is_some()).count(),
        top1: f128.top1,
        top3: f128.top3,
        top5: f128.top5,
        one_vs_one: table2.f128.one_vs_one,
        bytes_per_grow_raft: default.bytes_per_grow_raft,
        packets_per_grow_raft: default.packets_per_grow_raft,
        policy: "alpha 0.3, contention 0.3 (docs/results.md Table IV)",
        alignment: Sides {
            seeding: scores[0].report(),
            growing: scores[1].report(),
        },
        seed_plant: sp.map(|_| {
            let window = Window {
                seeded: &query_seeded,
                captured: &captured,
            };
            seed_plant_report(
                &sp_queries,
                &sp_grow,
                &truth,
                window,
                &code_d,
                &seeder_dist,
                &sp_ms,
                sp_counts,
                cover,
            )
        }),
        table2,
        table4,
        formats: by_format,
        ort_threads: 2,
        stage_median_ms: StageMedians {
            seeding_image: stage_medians(&stages[0]),
            bench_image: stage_medians(&stages[1]),
            code_per_pass: median(t_code),
            policy_per_query: median(t_policy),
        },
    })
}

/// Capture times in days: each query's seeding, each candidate's first bench capture.
#[derive(Clone, Copy)]
struct Window<'a> {
    seeded: &'a [f64],
    captured: &'a [f64],
}

impl Window<'_> {
    /// Distances [query][candidate] with every pair outside the germination window at
    /// infinite distance.
    fn mask(&self, d: &[Vec<f32>]) -> Vec<Vec<f32>> {
        d.iter()
            .enumerate()
            .map(|(q, row)| {
                row.iter()
                    .enumerate()
                    .map(|(c, d)| {
                        if self.contains(q, c) {
                            *d
                        } else {
                            f32::INFINITY
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// Candidate `c` was first captured within query `q`'s germination window.
    fn contains(&self, q: usize, c: usize) -> bool {
        let [lo, hi] = GERMINATION_DAYS;
        (lo..=hi).contains(&(self.captured[c] - self.seeded[q]))
    }
}

/// A label's RFC 3339 capture time in days since the epoch.
fn days(time: &str, file: &Path) -> anyhow::Result<f64> {
    let t: jiff::Timestamp = time.parse().map_err(|e| {
        anyhow::anyhow!(
            "{}: time {time:?} is not an RFC 3339 time: {e}",
            file.display()
        )
    })?;
    Ok(t.as_millisecond() as f64 / 86_400_000.0)
}

/// Queries whose one-to-one assignment over `d` is their true candidate.
fn one_to_one_right(d: &[Vec<f32>], truth: &[Option<usize>]) -> usize {
    nqr_core::ensemble::assign_one_to_one(d)
        .iter()
        .zip(truth)
        .filter(|(a, t)| a.is_some() && a == t)
        .count()
}

/// A seeder's seed-plant decisions over distances `d` (infinite: not a candidate), every
/// query open at once.
fn replay_decisions(d: &[Vec<f32>], truth: &[Option<usize>], margin: f32) -> Decisions {
    let open: Vec<Open> = d
        .iter()
        .enumerate()
        .map(|(q, row)| {
            let mut ranked: seedplant::Ranked<usize> = row
                .iter()
                .enumerate()
                .filter(|(_, d)| d.is_finite())
                .map(|(c, d)| (c, *d, false))
                .collect();
            ranked.sort_by(|a, b| a.1.total_cmp(&b.1).then_with(|| a.0.cmp(&b.0)));
            (q, ranked)
        })
        .filter(|(_, r)| !r.is_empty())
        .collect();
    decide(open, truth, margin)
}

/// A query and its grow rafts, best first.
type Open = (usize, seedplant::Ranked<usize>);

/// The seeder's decisions over ranked queries, every query open at once.
fn decide(open: Vec<Open>, truth: &[Option<usize>], margin: f32) -> Decisions {
    let right = |t: &&seedplant::Turn<usize>| truth[t.query] == Some(t.ranked[0].0);
    let s = seedplant::decide_until_settled(open, &Default::default(), margin);
    let decided: Vec<_> = s.turns.iter().filter(|t| t.decided).collect();
    let decided_right = decided.iter().copied().filter(right).count();
    let first = &decided[..s.first_pass];
    Decisions {
        margin,
        decided: pct(decided.len(), truth.len()),
        right: pct(decided_right, decided.len()),
        answer_top1: pct(s.turns.iter().filter(right).count(), truth.len()),
        assigned_answer_top1: pct(decided_right + assigned_right(&s.turns, truth), truth.len()),
        passes: s.passes,
        first_pass: FirstPass {
            decided: pct(first.len(), truth.len()),
            right: pct(first.iter().copied().filter(right).count(), first.len()),
        },
    }
}

/// The undecided turns given the seeder's guesses (`ensemble::assign_ranked` over each
/// turn's own ranking, as the seeder guesses for its "no match" rafts): how many get
/// their true grow raft.
fn assigned_right(turns: &[seedplant::Turn<usize>], truth: &[Option<usize>]) -> usize {
    let open: Vec<_> = turns.iter().filter(|t| !t.decided).collect();
    let rankings: Vec<Vec<(usize, f32)>> = open
        .iter()
        .map(|t| t.ranked.iter().map(|&(c, x, _)| (c, x)).collect())
        .collect();
    nqr_core::ensemble::assign_ranked(&rankings)
        .iter()
        .zip(&open)
        .filter(|(a, t)| a.is_some_and(|c| truth[t.query] == Some(c)))
        .count()
}

/// One query's policy replayed over `n` candidates, every asked code arriving
/// (`d(dim, pass, candidate)`: its distances [as aligned, turned]); the finished policy,
/// and the floats and packets asked per candidate.
fn replay_policy(
    cfg: PolicyConfig,
    n: usize,
    d: impl Fn(Dim, u32, usize) -> [f32; 2],
) -> (QueryPolicy, f64, f64) {
    let (mut pol, first) = QueryPolicy::start(cfg, n);
    let (mut floats, mut packets) = (0.0, 0.0);
    let mut action = Some(first);
    while let Some(Action::Request {
        pass,
        dim,
        candidates,
    }) = action
    {
        floats += (dim.floats() * candidates.len()) as f64 / n as f64;
        packets += candidates.len() as f64 / n as f64;
        let mut next = None;
        for c in candidates {
            if let Some(a) = pol.on_codes(c, pass, d(dim, pass, c)) {
                next = Some(a);
            }
        }
        action = next.or_else(|| pol.on_timeout());
    }
    (pol, floats, packets)
}

/// At most this many times the replayed fused seeder learns its weights from its own
/// decisions (it stops once they settle).
const LEARNING_ROUNDS: u32 = 10;

/// Margins besides the default that the fused seeder is replayed at.
const FUSED_MARGINS: [f32; 5] = [0.5, 1.0, 2.0, 5.0, 8.0];

/// (alpha, contention) of the policies the fused seeder is replayed under besides the
/// default, the last asking every grow raft for every pass.
const FUSED_POLICIES: [(f32, Option<f32>); 7] = [
    (0.2, Some(0.3)),
    (0.2, None),
    (0.5, Some(0.15)),
    (0.5, Some(0.3)),
    (0.5, None),
    (f32::INFINITY, Some(0.3)),
    (f32::INFINITY, None),
];

/// The fused seeder under each of `FUSED_POLICIES`, at the default margin.
fn fused_by_policy(
    dist: &Dist,
    sp: &[Vec<f32>],
    window: Window<'_>,
    truth: &[Option<usize>],
) -> Vec<FusedPolicyRow> {
    FUSED_POLICIES
        .iter()
        .map(|&(alpha, contention)| {
            let cfg = PolicyConfig {
                alpha,
                contention,
                ..PolicyConfig::SEEDER
            };
            // Only the figures at the default margin: each decide() assigns one-to-one.
            let r = replay_fused(dist, sp, window, cfg);
            FusedPolicyRow {
                alpha: Alpha::of(alpha),
                contention: contention.map(f64::from),
                floats_per_candidate: r.floats_per_candidate,
                weights: r.weights,
                top1: fused_top1(&r.learned, truth),
                decisions: decide(fused_open(&r.learned), truth, seedplant::FUSED_MARGIN),
            }
        })
        .collect()
}

type FusedRanked = Vec<(usize, seedplant::FusedRanking<usize>)>;

/// The fused seeder's rankings replayed under one policy: with equal weights, and with
/// the weights learned from its own decisions until they settle.
struct FusedReplay {
    equal: FusedRanked,
    learned: FusedRanked,
    weights: seedplant::Weights,
    learning_rounds: u32,
    floats_per_candidate: Option<f64>,
}

/// Queries whose own ranking puts their true grow raft first.
fn fused_top1(ranked: &FusedRanked, truth: &[Option<usize>]) -> Option<f64> {
    let right = ranked
        .iter()
        .filter(|(q, f)| f.ranked.first().is_some_and(|r| truth[*q] == Some(r.0)))
        .count();
    pct(right, truth.len())
}

fn fused_open(ranked: &FusedRanked) -> Vec<Open> {
    ranked.iter().map(|(q, f)| (*q, f.ranked.clone())).collect()
}

/// The fused seeder replayed (see [`FusedSeeder`]) under the policy `cfg`; `sp`:
/// seed-plant distances in the window (infinite: none), `dist`: every pass's code
/// distances.
fn replay_fused(
    dist: &Dist,
    sp: &[Vec<f32>],
    window: Window<'_>,
    cfg: PolicyConfig,
) -> FusedReplay {
    let (mut rows, mut floats) = (vec![], 0.0);
    for (q, sp_row) in sp.iter().enumerate() {
        let cands: Vec<usize> = (0..sp_row.len())
            .filter(|&c| window.contains(q, c))
            .collect();
        let first = &dist[&(Dim::F16.floats(), 0)][q];
        if cands.is_empty() || !cands.iter().any(|&c| first[c][0].is_finite()) {
            continue; // not aligned: a seeder would have no query
        }
        let (pol, f, _) = replay_policy(cfg, cands.len(), |dim, pass, i| {
            dist[&(dim.floats(), pass)][q][cands[i]]
        });
        floats += f;
        let dists = pol.distances();
        let codes: seedplant::Ranked<usize> = dists
            .ranking()
            .into_iter()
            .map(|(i, d)| (cands[i], d, dists.mean(i).is_some_and(|(_, t)| t)))
            .collect();
        let sp: Vec<f32> = codes.iter().map(|(c, _, _)| sp_row[*c]).collect();
        rows.push((q, codes, sp));
    }
    let rank = |w: seedplant::Weights| -> FusedRanked {
        rows.iter()
            .map(|(q, codes, sp)| (*q, seedplant::rank_fused(codes, sp, w)))
            .collect()
    };
    // The weights a ranking's own decisions teach.
    let learn = |ranked: &FusedRanked| {
        let agreement: std::collections::HashMap<(usize, usize), Option<[bool; 2]>> = ranked
            .iter()
            .flat_map(|(q, f)| {
                f.ranked
                    .iter()
                    .zip(f.agreement())
                    .map(|(g, a)| ((*q, g.0), a))
            })
            .collect();
        let decided: Vec<[bool; 2]> = seedplant::decide_until_settled(
            fused_open(ranked),
            &Default::default(),
            seedplant::FUSED_MARGIN,
        )
        .turns
        .into_iter()
        .filter(|t| t.decided)
        .filter_map(|t| agreement[&(t.query, t.ranked[0].0)])
        .collect();
        seedplant::Weights::learned(&decided)
    };
    let equal = rank(seedplant::Weights::default());
    // As a running seeder learns: from decisions taken with the weights learned before.
    let (mut weights, mut learning_rounds) = (learn(&equal), 1);
    let mut learned = rank(weights);
    while learning_rounds < LEARNING_ROUNDS {
        let next = learn(&learned);
        learning_rounds += 1;
        let settled = (next.codes - weights.codes).abs() < 1e-3;
        weights = next;
        learned = rank(weights);
        if settled {
            break;
        }
    }
    FusedReplay {
        equal,
        learned,
        weights,
        learning_rounds,
        floats_per_candidate: (!rows.is_empty())
            .then(|| (floats / rows.len() as f64 * 100.0).round() / 100.0),
    }
}

/// The fused seeder replayed under the default policy, with every figure of
/// [`FusedSeeder`].
fn replay_fused_seeder(
    dist: &Dist,
    sp: &[Vec<f32>],
    window: Window<'_>,
    truth: &[Option<usize>],
) -> FusedSeeder {
    let r = replay_fused(dist, sp, window, PolicyConfig::SEEDER);
    let margin = seedplant::FUSED_MARGIN;
    FusedSeeder {
        learning_rounds: r.learning_rounds,
        equal_weights_top1: fused_top1(&r.equal, truth),
        equal_weights_decisions: decide(fused_open(&r.equal), truth, margin),
        weights: r.weights,
        top1: fused_top1(&r.learned, truth),
        floats_per_candidate: r.floats_per_candidate,
        decisions: decide(fused_open(&r.learned), truth, margin),
        by_margin: FUSED_MARGINS
            .iter()
            .map(|&m| decide(fused_open(&r.learned), truth, m))
            .collect(),
    }
}

/// Seed-plant figures: one distance per pair, the better reading of the grow raft; a
/// side without a pattern is at infinite distance (a miss, as an unaligned raft).
#[allow(clippy::too_many_arguments)]
fn seed_plant_report(
    queries: &[Option<&Pattern>],
    candidates: &[Option<Pattern>],
    truth: &[Option<usize>],
    window: Window<'_>,
    codes: &[Vec<f32>],
    seeder: &Dist,
    ms: &[Vec<f64>; 2],
    seeds: Vec<f64>,
    plant_cover: PlantCover,
) -> SeedPlantReport {
    let d: Vec<Vec<f32>> = queries
        .iter()
        .map(|q| {
            candidates
                .iter()
                .map(|c| match (q, c) {
                    (Some(q), Some(c)) => seedplant::distance(q, c).0,
                    _ => f32::INFINITY,
                })
                .collect()
        })
        .collect();
    let r = ranks(&d, truth);
    let right = one_to_one_right(&d, truth);
    let dw = window.mask(&d);
    let sizes: Vec<f64> = dw
        .iter()
        .map(|row| row.iter().filter(|d| d.is_finite()).count() as f64)
        .collect();
    // A true match outside the window is at infinite distance: a miss, as for the seeder.
    let rw = ranks(&dw, truth);
    let decisions = replay_decisions(&dw, truth, seedplant::MARGIN);
    // The codes of the same window (a query's codes are infinite where it was not aligned).
    let cw = window.mask(codes);
    let fw = seedplant::fused(&cw, &dw);
    let fused = Fused {
        top1: topk(&ranks(&fw, truth), 1),
        one_to_one_top1: pct(one_to_one_right(&fw, truth), truth.len()),
        codes_top1: topk(&ranks(&cw, truth), 1),
        codes_one_to_one_top1: pct(one_to_one_right(&cw, truth), truth.len()),
    };
    SeedPlantReport {
        in_window: WindowTopK {
            germination_days: GERMINATION_DAYS,
            mean_candidates: health::mean(&sizes).map(|m| (m * 10.0).round() / 10.0),
            top1: topk(&rw, 1),
            one_to_one_top1: pct(one_to_one_right(&dw, truth), truth.len()),
            decisions,
            fused,
            fused_seeder: replay_fused_seeder(seeder, &dw, window, truth),
            fused_seeder_by_policy: fused_by_policy(seeder, &dw, window, truth),
        },
        plant_cover,
        patterns: Sides {
            seeding: queries.iter().filter(|p| p.is_some()).count(),
            growing: candidates.iter().filter(|p| p.is_some()).count(),
        },
        ms_per_raft: Sides {
            seeding: median(ms[0].clone()),
            growing: median(ms[1].clone()),
        },
        one_to_one_top1: pct(right, truth.len()),
        one_vs_one: mean_rank_share(&r, candidates.len())
            .map(|m| ((100.0 - m) * 10.0).round() / 10.0),
        seeds_per_raft_median: median(seeds),
        top: TopK {
            top1: topk(&r, 1),
            top3: topk(&r, 3),
            top5: topk(&r, 5),
        },
    }
}

fn stage_medians(t: &[StageTimes]) -> ImageStages {
    let m = |f: fn(&StageTimes) -> f64| median(t.iter().map(f).collect());
    ImageStages {
        undistort: m(|s| s.undistort),
        bbox_nn: m(|s| s.bbox_nn),
        vertex_nn: m(|s| s.vertex_nn),
        patch_extraction: m(|s| s.patch_extraction),
        matching_nn: m(|s| s.matching_nn),
        total: m(StageTimes::total),
    }
}

type Dist = std::collections::HashMap<(usize, u32), Vec<Vec<[f32; 2]>>>;

/// Distances [query][candidate] over the first PASSES passes of one code size: the mean
/// per reading of the seeding raft, the nearer reading.
fn multi_pass(dist: &Dist, dim: Dim) -> Vec<Vec<f32>> {
    let first = &dist[&(dim.floats(), 0)];
    let mut acc: Vec<Vec<[f32; 2]>> = first.iter().map(|r| vec![[0f32; 2]; r.len()]).collect();
    for c in 0..PASSES {
        for (q, row) in dist[&(dim.floats(), c)].iter().enumerate() {
            for (g, d) in row.iter().enumerate() {
                acc[q][g][0] += d[0];
                acc[q][g][1] += d[1];
            }
        }
    }
    acc.iter()
        .map(|r| r.iter().map(|d| d[0].min(d[1]) / PASSES as f32).collect())
        .collect()
}

/// Table II (per code size) and Table IV (the policy replayed per setting) from one format's distances.
fn score(
    dist: &Dist,
    truth: &[Option<usize>],
    quant: Quant,
    t_policy: &mut Vec<f64>,
) -> FormatScore {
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
        let multi_d = multi_pass(dist, dim);
        let multi = ranks(&multi_d, truth);
        // One-to-one over all open queries against plain nearest neighbour (10-pass distances).
        let right = one_to_one_right(&multi_d, truth);
        let one_vs_one = mean_rank_share(&single, n_c).map(|m| ((100.0 - m) * 10.0).round() / 10.0);
        let percentile = mean_rank_share(&multi, n_c).map(|m| (m * 100.0).round() / 100.0);
        let top = |r: &[usize]| TopK {
            top1: topk(r, 1),
            top3: topk(r, 3),
            top5: topk(r, 5),
        };
        Retrieval {
            one_vs_one,
            single: top(&single),
            multi: top(&multi),
            mean_percentile: percentile,
            one_to_one_top1: pct(right, n_q),
        }
    };
    let table2 = Table2 {
        f16: retrieval(Dim::F16),
        f128: retrieval(Dim::F128),
    };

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
            let (pol, f, p) =
                replay_policy(cfg, n_c, |dim, pass, g| dist[&(dim.floats(), pass)][q][g]);
            floats += f;
            packets += p;
            t_policy.push(t.elapsed().as_secs_f64() * 1e3);
            let ranking = pol.distances().ranking();
            if let Some(t) = truth[q] {
                let pos = ranking.iter().position(|(c, _)| *c == t);
                top1 += usize::from(pos == Some(0));
                top3 += usize::from(pos.is_some_and(|p| p < 3));
            }
        }
        // Traffic per grow raft is over the queries that could ask anything.
        let asked = if n_c == 0 { 0 } else { n_q };
        let per = |x: f64| (asked > 0).then(|| (x / asked as f64 * 100.0).round() / 100.0);
        table4.push(PolicyRow {
            alpha: Alpha::of(*alpha),
            contention: contention.map(f64::from),
            floats_per_candidate: per(floats),
            bytes_per_grow_raft: per(floats * quant.bytes_per_float() as f64),
            packets_per_grow_raft: per(packets),
            top1: pct(top1, n_q),
            top3: pct(top3, n_q),
        });
    }
    FormatScore { table2, table4 }
}

/// The tables of an `eval` result, as `nqr-train eval --markdown` prints them.
pub fn markdown(res: &EvalReport) -> String {
    let mut l = vec![format!(
        "Farm: {}; models: {} ({}); {} queries, {} candidates, {} queries aligned",
        res.data.display(),
        res.models.display(),
        res.model_version,
        res.queries,
        res.candidates,
        res.aligned_queries,
    )];
    l.push(String::new());
    l.push("| alignment | rafts | found % | aligned % | corners within 0.25 cell % | corner RMSE px | fitted vertices within 0.1 cell % |".into());
    l.push("|---|---|---|---|---|---|---|".into());
    for (side, a) in [
        ("seeding", &res.alignment.seeding),
        ("growing", &res.alignment.growing),
    ] {
        l.push(format!(
            "| {side} | {} | {} | {} | {} | {} | {} |",
            na(&a.rafts),
            na(&a.detection_accuracy),
            a.aligned_share
                .map_or("n/a".into(), |x| format!("{:.1}", 100.0 * x)),
            na(&a.corner_accuracy),
            na(&a.corner_rmse_px),
            na(&a.fitted_vertex_accuracy),
        ));
    }
    l.push(String::new());
    l.push("Table II (network alignment):".into());
    l.push(String::new());
    l.push(
        "| F | 1-vs-1 | single top1 | top3 | top5 | multi top1 | top3 | top5 | one-to-one top1 |"
            .into(),
    );
    l.push("|---|---|---|---|---|---|---|---|---|".into());
    for (f, r) in [("16", &res.table2.f16), ("128", &res.table2.f128)] {
        let (s, m) = (&r.single, &r.multi);
        l.push(format!(
            "| {f} | {} | {} | {} | {} | {} | {} | {} | {} |",
            na(&r.one_vs_one),
            na(&s.top1),
            na(&s.top3),
            na(&s.top5),
            na(&m.top1),
            na(&m.top3),
            na(&m.top5),
            na(&r.one_to_one_top1),
        ));
    }
    if let Some(sp) = &res.seed_plant {
        l.push(String::new());
        l.push(format!(
            "Seed-plant matching (seeds against first-capture plants by {}; patterns from {} seeding / {} grow rafts, median {} seeds): top1 {}, top3 {}, top5 {}, 1-vs-1 {}, one-to-one top1 {}",
            sp.plant_cover.name(),
            sp.patterns.seeding,
            sp.patterns.growing,
            na(&sp.seeds_per_raft_median),
            na(&sp.top.top1),
            na(&sp.top.top3),
            na(&sp.top.top5),
            na(&sp.one_vs_one),
            na(&sp.one_to_one_top1),
        ));
        let w = &sp.in_window;
        l.push(format!(
            "In the seeder's germination window ({}-{} days after seeding; {} grow rafts per query on average): top1 {}, one-to-one top1 {}; the seeder's decisions at margin {}: {} of queries decided, {} of them right ({} and {} after the first of {} passes), answers right {} ({} with the rest assigned one-to-one); the F128 codes alone: top1 {}, one-to-one top1 {}; both summed on one scale: top1 {}, one-to-one top1 {}",
            w.germination_days[0],
            w.germination_days[1],
            na(&w.mean_candidates),
            na(&w.top1),
            na(&w.one_to_one_top1),
            w.decisions.margin,
            na(&w.decisions.decided),
            na(&w.decisions.right),
            na(&w.decisions.first_pass.decided),
            na(&w.decisions.first_pass.right),
            w.decisions.passes,
            na(&w.decisions.answer_top1),
            na(&w.decisions.assigned_answer_top1),
            na(&w.fused.codes_top1),
            na(&w.fused.codes_one_to_one_top1),
            na(&w.fused.top1),
            na(&w.fused.one_to_one_top1),
        ));
        let f = &w.fused_seeder;
        let by: Vec<String> = f
            .by_margin
            .iter()
            .map(|d| {
                format!(
                    "{}: {} decided, {} right",
                    d.margin,
                    na(&d.decided),
                    na(&d.right)
                )
            })
            .collect();
        l.push(format!(
            "A seeder matching by both (matching = \"fused\", the default policy, {} floats per grow raft): equal weights: top1 {}, {} decided, {} right; learned weights (codes {:.2}, seeds {:.2}, learned {} times): top1 {}; at margin {}: {} of queries decided, {} of them right ({} and {} after the first of {} passes), answers right {} ({} with the rest assigned one-to-one) (margin {})",
            na(&f.floats_per_candidate),
            na(&f.equal_weights_top1),
            na(&f.equal_weights_decisions.decided),
            na(&f.equal_weights_decisions.right),
            f.weights.codes,
            f.weights.seeds,
            f.learning_rounds,
            na(&f.top1),
            f.decisions.margin,
            na(&f.decisions.decided),
            na(&f.decisions.right),
            na(&f.decisions.first_pass.decided),
            na(&f.decisions.first_pass.right),
            f.decisions.passes,
            na(&f.decisions.answer_top1),
            na(&f.decisions.assigned_answer_top1),
            by.join("; "),
        ));
        l.push(String::new());
        l.push("The same seeder under other policies (at its default margin):".into());
        l.push(String::new());
        l.push("| alpha | contention | floats per grow raft | weights (codes / seeds) | top1 | decided | right | answers right | assigned one-to-one |".into());
        l.push("|---|---|---|---|---|---|---|---|---|".into());
        for r in &w.fused_seeder_by_policy {
            let alpha = match r.alpha {
                Alpha::Finite(a) => format!("{a:.2}"),
                Alpha::Infinite(s) => s.into(),
            };
            l.push(format!(
                "| {alpha} | {} | {} | {:.2} / {:.2} | {} | {} | {} | {} | {} |",
                r.contention.map_or("none".into(), |c| format!("{c:.2}")),
                na(&r.floats_per_candidate),
                r.weights.codes,
                r.weights.seeds,
                na(&r.top1),
                na(&r.decisions.decided),
                na(&r.decisions.right),
                na(&r.decisions.answer_top1),
                na(&r.decisions.assigned_answer_top1),
            ));
        }
    }
    l.push(String::new());
    l.push("Table IV (the policy replayed; bytes as float32):".into());
    l.push(String::new());
    l.push(
        "| alpha | asked | floats per grow raft | packets per grow raft | bytes | top1 | top3 |"
            .into(),
    );
    l.push("|---|---|---|---|---|---|---|".into());
    for r in &res.table4 {
        let alpha = match r.alpha {
            Alpha::Finite(a) => format!("{a:.3}"),
            Alpha::Infinite(s) => s.to_string(),
        };
        let asked = match r.contention {
            Some(c) => format!("within {c:.2}"),
            None => "all".into(),
        };
        l.push(format!(
            "| {alpha} | {asked} | {} | {} | {} | {} | {} |",
            na(&r.floats_per_candidate),
            na(&r.packets_per_grow_raft),
            na(&r.bytes_per_grow_raft),
            na(&r.top1),
            na(&r.top3),
        ));
    }
    l.push(String::new());
    l.push("Code formats (policy alpha 0.3, contention 0.3):".into());
    l.push(String::new());
    l.push("| format | multi top1 (F128) | bytes per grow raft | top1 |".into());
    l.push("|---|---|---|---|".into());
    for (name, f) in &res.formats {
        let d = f.table4.get(5);
        l.push(format!(
            "| {name} | {} | {} | {} |",
            na(&f.table2.f128.multi.top1),
            na(&d.and_then(|d| d.bytes_per_grow_raft)),
            na(&d.and_then(|d| d.top1))
        ));
    }
    l.push(String::new());
    l.join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_query_without_its_true_candidate_is_a_miss_however_few_candidates() {
        // No candidates at all, and one candidate that is not the true one.
        for row in [vec![], vec![0.1]] {
            let r = ranks(std::slice::from_ref(&row), &[None]);
            assert_eq!(topk(&r, 1), Some(0.0), "{row:?}");
            assert_eq!(topk(&r, 5), Some(0.0), "{row:?}");
        }
        assert_eq!(topk(&ranks(&[vec![0.3, 0.1]], &[Some(1)]), 1), Some(100.0));
    }

    #[test]
    fn infinite_alphas_are_written_as_words_and_finite_ones_as_the_f32_widened() {
        let alpha = |a: f32| serde_json::to_string(&Alpha::of(a)).unwrap();
        assert_eq!(alpha(f32::INFINITY), "\"inf\"");
        assert_eq!(alpha(f32::NEG_INFINITY), "\"-inf\"");
        assert_eq!(alpha(0.3), "0.30000001192092896");
    }

    #[test]
    fn in_the_window_a_raft_captured_too_early_or_late_is_no_candidate() {
        let grid = nqr_core::grid::RaftGrid::new(4, 6).unwrap();
        let at = |pts: &[(f64, f64)]| seedplant::seed_pattern(pts, &grid).unwrap();
        let (a, b) = (at(&[(0.5, 0.5), (1.5, 2.5)]), at(&[(4.5, 3.5), (5.2, 0.4)]));
        // Candidate 0 has plants where the queries have seeds, candidate 1 elsewhere; the
        // queries' true raft is candidate 1, and candidate 0 was captured 3 days after
        // seeding, too early to be theirs.
        let queries = [Some(&a), Some(&a)];
        let candidates = [Some(a.clone()), Some(b.clone())];
        let truth = [Some(1), Some(1)];
        let window = Window {
            seeded: &[0.0, 0.0],
            captured: &[3.0, 10.0],
        };
        let ms = [vec![], vec![]];
        let cover = PlantCover::SoilContrast;
        let codes = vec![vec![0.0; candidates.len()]; queries.len()];
        let p = PolicyConfig::SEEDER;
        let seeder: Dist = (0..p.max_passes())
            .map(|pass| {
                let key = (p.dim_of_pass(pass).unwrap().floats(), pass);
                (key, vec![vec![[0.0; 2]; candidates.len()]; queries.len()])
            })
            .collect();
        let r = seed_plant_report(
            &queries,
            &candidates,
            &truth,
            window,
            &codes,
            &seeder,
            &ms,
            vec![],
            cover,
        );
        assert_eq!(
            r.top.top1,
            Some(0.0),
            "among all rafts, candidate 0 looks best"
        );
        assert_eq!(
            r.in_window.top1,
            Some(100.0),
            "in the window, only candidate 1 is left"
        );
        assert_eq!(r.in_window.mean_candidates, Some(1.0));
        assert_eq!(
            r.in_window.fused.codes_top1,
            Some(100.0),
            "the codes too rank only the window"
        );
        let f = &r.in_window.fused_seeder;
        assert_eq!(f.top1, Some(100.0), "so does the fused seeder");
        // One grow raft in the window: the policy is sure after the first 16-d pass.
        assert_eq!(f.floats_per_candidate, Some(16.0));
        let every = r.in_window.fused_seeder_by_policy.last().unwrap();
        assert!(matches!(every.alpha, Alpha::Infinite("inf")) && every.contention.is_none());
        assert_eq!(every.top1, Some(100.0));
        // A lone grow raft's margin is infinite: even alpha = inf stops after one pass.
        assert_eq!(every.floats_per_candidate, Some(16.0));
        assert_eq!(r.in_window.germination_days, GERMINATION_DAYS);
    }

    #[test]
    fn the_every_pass_seeder_asks_every_pass_where_the_default_stops_early() {
        // One query, two grow rafts in its window; the codes set the true one (0) far
        // ahead, so the default policy decides after the first 16-d pass.
        let p = PolicyConfig::SEEDER;
        let dist: Dist = (0..p.max_passes())
            .map(|pass| {
                let key = (p.dim_of_pass(pass).unwrap().floats(), pass);
                (key, vec![vec![[0.1, 0.9], [0.9, 0.9]]])
            })
            .collect();
        let window = Window {
            seeded: &[0.0],
            captured: &[10.0, 10.0],
        };
        let sp = vec![vec![0.2, 0.8]];
        let truth = [Some(0)];
        let default = replay_fused_seeder(&dist, &sp, window, &truth);
        let rows = fused_by_policy(&dist, &sp, window, &truth);
        let every = rows.last().unwrap();
        assert_eq!(default.floats_per_candidate, Some(16.0));
        assert_eq!(every.floats_per_candidate, Some(10.0 * 16.0 + 10.0 * 128.0));
        assert_eq!((default.top1, every.top1), (Some(100.0), Some(100.0)));
        // The margin, 0.8, is above alpha 0.5 too: sure after the first pass.
        assert_eq!(rows[2].floats_per_candidate, Some(16.0));
    }

    #[test]
    fn label_times_are_rfc_3339_or_an_error_naming_the_file() {
        let f = Path::new("labels/seeding.jsonl");
        assert_eq!(days("1970-01-02T12:00:00Z", f).unwrap(), 1.5);
        assert_eq!(days("1970-01-02T13:00:00+01:00", f).unwrap(), 1.5);
        let e = days("yesterday", f).unwrap_err().to_string();
        assert!(
            e.contains("labels/seeding.jsonl") && e.contains("yesterday"),
            "{e}"
        );
    }

    #[test]
    fn seed_plant_decisions_replay_the_seeder() {
        let inf = f32::INFINITY;
        // Query 0 is sure of candidate 0 (right); query 1 also fits candidate 0 best but
        // less surely, so it decides among the rest (candidate 1, wrong); query 2, unsure
        // between candidates 0 and 2, is left with 2 (right); query 3 has no candidate in
        // its window.
        let d = vec![
            vec![0.1, 0.8, inf],
            vec![0.3, 0.5, inf],
            vec![0.6, inf, 0.62],
            vec![inf, inf, inf],
        ];
        let truth = [Some(0), Some(2), Some(2), None];
        let r = replay_decisions(&d, &truth, 0.1);
        assert_eq!(r.decided, Some(75.0));
        assert_eq!(r.right, Some(66.7));
        assert_eq!((r.first_pass.decided, r.passes), (Some(75.0), 2));
        assert_eq!(r.answer_top1, Some(50.0), "query 3 has no answer");
        let none = replay_decisions(&d, &truth, 2.0);
        assert_eq!((none.decided, none.right), (Some(0.0), None));
        // Undecided, each keeps its best: candidate 0, right for query 0 alone; assigned
        // one-to-one, query 1 takes 1 (wrong) and query 2 takes 2 (right).
        assert_eq!(none.answer_top1, Some(25.0));
        assert_eq!(none.assigned_answer_top1, Some(50.0));
        assert_eq!(
            r.assigned_answer_top1, r.answer_top1,
            "nothing left undecided"
        );
    }

    #[test]
    fn figures_over_nothing_are_none() {
        assert_eq!(topk(&[], 1), None);
        assert_eq!(
            mean_rank_share(&[0, 3], 1),
            None,
            "one candidate ranks nothing"
        );
        assert_eq!(mean_rank_share(&[], 10), None);
        assert_eq!(mean_rank_share(&[usize::MAX], 3), Some(100.0));
        assert_eq!(na(&None::<f64>), "n/a");
    }
}
