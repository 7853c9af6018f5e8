//! `nqr-seeder growth`: does seed position decide growth? (paper §III, §IV-C)
//!
//! Every seeding image is aligned and its raft run through the seed detector; every
//! bench's capture series is aligned capture by capture and each raft's growth h(t)
//! measured with MOG2 (`nqr_vision::growth`), with excess green beside it. Seeds are
//! linked to the growth of their sub-patch through the correspondences — here the
//! simulator's truth, so that H and the seed detector are measured alone — and the
//! growth score of a seed is the mean of h(t) over the captures (eq. 17). On a
//! simulated farm the same statistics from the true seeds and true plant cover are
//! reported beside the estimates.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use nalgebra::Point2;
use nqr_core::RaftGrid;
use nqr_core::dataset::{Farm, GrowingLabel, Pair, SeedingLabel};
use nqr_core::health;
use nqr_vision::align::{self, Aligner, Lenses, RaftFit};
use nqr_vision::camera;
use nqr_vision::growth::{
    CELL_PX as GROWTH_CELL_PX, EXG_THRESHOLD, GrowthTracker, PlantNet, SUB, excess_green_mask,
    seed_subpatch, subpatch_shares, turn_shares,
};
use nqr_vision::models::Manifest;
use nqr_vision::runtime;
use opencv::core::Mat;
use serde::Serialize;

use nqr_core::health::na;
use nqr_vision::seeds::SeedDetector;

const SEED_TOL: f64 = 0.05; // cells, as in nqr-train eval
/// Also reported: half a sub-patch (what the growth statistic resolves) and a whole one.
const LOOSER_TOL: [f64; 2] = [0.1, 0.2];

// Every report struct lists its fields in alphabetical order: the JSON keeps the key
// order it had when it was built as a `serde_json::Value` (and the committed docs/runs
// files theirs).

/// The four statistics of the paper's §IV-C over a set of seeds; over no seeds every
/// figure is None (null), not 0.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct SeedStats {
    pub center_mean_growth: Option<f64>,
    pub edge_growth_share: Option<f64>,
    pub edge_mean_growth: Option<f64>,
    pub edge_seed_share: Option<f64>,
    pub seeds: usize,
}

/// growth.json of `nqr-seeder growth --data`: seeds against growth on a labelled farm.
#[derive(Debug, Clone, Serialize)]
pub struct GrowthReport {
    pub alignment: Alignment,
    pub bench_images: usize,
    /// Per crop, at the detected seeds (with the simulator's truth only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub by_crop: Option<BTreeMap<String, CropStats>>,
    /// The estimate's headline figures, as in `estimate`.
    pub center_mean_growth: Option<f64>,
    pub data: PathBuf,
    pub edge_growth_share: Option<f64>,
    pub edge_mean_growth: Option<f64>,
    pub edge_seed_share: Option<f64>,
    /// Detected seeds, MOG2 growth.
    pub estimate: SeedStats,
    pub excess_green: SeedStats,
    pub grow_rafts: usize,
    /// Per sub-patch and capture, against the true cover (with the truth only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub growth_mean_abs_error: Option<GrowthError>,
    pub links: &'static str,
    pub measure: &'static str,
    pub models: PathBuf,
    /// Null without a plant network (or without seeds).
    pub plant_net: Option<SeedStats>,
    pub rejected_captures: u32,
    pub seconds: Seconds,
    pub seed_detector: SeedDetectorReport,
    pub seeding_rafts: usize,
    /// True seeds, true cover; this and the `truth_*` figures only with the truth.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<SeedStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth_at_detected_seeds: Option<SeedStats>,
    /// Outer None: no truth (left out); inner None: no true seeds there (null).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth_center_mean_growth: Option<Option<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth_edge_mean_growth: Option<Option<f64>>,
    /// The estimate with a share of the links wrong.
    pub wrong_links: Vec<WrongLinks>,
}

/// growth.json of `nqr-seeder growth --seeder-config`: a running seeder's decisions.
#[derive(Debug, Clone, Serialize)]
pub struct SeederGrowthReport {
    pub center_mean_growth: Option<f64>,
    pub database: PathBuf,
    pub decisions: usize,
    pub decisions_used: usize,
    pub edge_growth_share: Option<f64>,
    pub edge_mean_growth: Option<f64>,
    pub edge_seed_share: Option<f64>,
    pub estimate: SeedStats,
    pub links: &'static str,
    pub low_margin_excluded: usize,
    pub min_margin: f64,
    pub seconds: Seconds,
    pub without_growth: usize,
}

/// Labelled rafts per side, and how many were aligned.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Alignment {
    pub growing: SideAligned,
    pub seeding: SideAligned,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct SideAligned {
    pub aligned: usize,
    pub aligned_share: Option<f64>,
    pub rafts: usize,
}

impl SideAligned {
    fn new(aligned: usize, rafts: usize) -> Self {
        SideAligned {
            aligned,
            aligned_share: health::share(aligned, rafts),
            rafts,
        }
    }
}

/// The statistics at the detected seeds of one crop, by each measure.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct CropStats {
    pub excess_green: SeedStats,
    pub mog2: SeedStats,
    pub plant_net: SeedStats,
    pub truth: SeedStats,
}

/// Mean absolute error of h(t) per sub-patch and capture, rounded to 1e-4.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct GrowthError {
    pub excess_green: f64,
    pub mog2: f64,
    /// None without a plant network.
    pub plant_net: Option<f64>,
    pub subpatch_captures: usize,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Seconds {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub growth: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seeds: Option<f64>,
    pub total: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SeedDetectorReport {
    /// Whether the seed counter network decides the count.
    pub counter: bool,
    pub looser: Vec<SeedAccuracy>,
    pub pile_bias: Option<f64>,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub threshold: f64,
    pub tolerance_cells: f64,
    pub true_seeds: usize,
}

/// Seed detector precision and recall in percent within a tolerance.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SeedAccuracy {
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub tolerance_cells: f64,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct WrongLinks {
    pub center_mean_growth: Option<f64>,
    pub edge_mean_growth: Option<f64>,
    pub wrong_share: f64,
}

impl GrowthReport {
    /// Each side's alignment against `min` (`nqr_core::health::check_aligned`).
    pub fn check_aligned(&self, farm: &Path, min: f64) -> Result<(), String> {
        let (s, g) = (&self.alignment.seeding, &self.alignment.growing);
        health::check_sides_aligned(farm, (s.aligned, s.rafts), (g.aligned, g.rafts), min)
    }
}

/// Detections matched one-to-one to true seeds within `tol` cells, nearest pairs first.
fn match_seeds(det: &[(f64, f64)], truth: &[(f64, f64)], tol: f64) -> usize {
    let mut pairs: Vec<(f64, usize, usize)> = vec![];
    for (i, d) in det.iter().enumerate() {
        for (j, t) in truth.iter().enumerate() {
            let dist = ((d.0 - t.0).powi(2) + (d.1 - t.1).powi(2)).sqrt();
            if dist <= tol {
                pairs.push((dist, i, j));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut ud, mut ut) = (vec![false; det.len()], vec![false; truth.len()]);
    let mut hits = 0;
    for (_, i, j) in pairs {
        if !ud[i] && !ut[j] {
            ud[i] = true;
            ut[j] = true;
            hits += 1;
        }
    }
    hits
}

/// Does the fit read the raft the other way round from its labelled vertices?
fn reversed(fit: &RaftFit, label: &[[f64; 2]]) -> bool {
    let (first, last) = (label[0], label[label.len() - 1]);
    let d = |p: Point2<f64>, q: [f64; 2]| (p - Point2::new(q[0], q[1])).norm();
    d(fit.vertices[0], last) < d(fit.vertices[0], first)
}

fn centre(p: &[Point2<f64>]) -> Point2<f64> {
    let n = p.len() as f64;
    Point2::new(
        p.iter().map(|q| q.x).sum::<f64>() / n,
        p.iter().map(|q| q.y).sum::<f64>() / n,
    )
}

/// Arrays of a simulator truth file (`.npz` of float16 / unicode arrays).
fn npz_member(path: &Path, name: &str) -> anyhow::Result<(String, Vec<usize>, Vec<u8>)> {
    let f = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
    let mut z =
        zip::ZipArchive::new(f).with_context(|| format!("{}: not an npz file", path.display()))?;
    let mut e = z
        .by_name(&format!("{name}.npy"))
        .with_context(|| format!("{}: no array {name}", path.display()))?;
    let mut b = vec![];
    e.read_to_end(&mut b)?;
    anyhow::ensure!(
        b.len() > 10 && &b[..6] == b"\x93NUMPY",
        "{}: {name} is not .npy",
        path.display()
    );
    let (hl, start) = if b[6] == 1 {
        (u16::from_le_bytes([b[8], b[9]]) as usize, 10)
    } else {
        (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
    };
    let header = String::from_utf8_lossy(&b[start..start + hl]).to_string();
    let field = |k: &str| -> Option<String> {
        let i = header.find(k)? + k.len();
        Some(header[i..].trim_start_matches([':', ' ', '\'']).to_string())
    };
    let descr = field("'descr'")
        .and_then(|s| s.split('\'').next().map(str::to_string))
        .unwrap_or_default();
    let shape: Vec<usize> = field("'shape'")
        .and_then(|s| {
            s.split(')')
                .next()
                .map(|t| t.trim_start_matches('(').to_string())
        })
        .unwrap_or_default()
        .split(',')
        .filter_map(|x| x.trim().parse().ok())
        .collect();
    b.drain(..start + hl); // the data, without a second copy of a large array
    Ok((descr, shape, b))
}

/// A grow raft's h(t) by each measure (raft frame), and captures rejected.
struct Measured {
    /// MOG2, gated by the plant network when the models have one.
    mog2: Vec<Vec<f32>>,
    excess_green: Vec<Vec<f32>>,
    /// The plant network's mean probability per sub-patch (empty without one).
    plant_net: Vec<Vec<f32>>,
    rejected: u32,
}

/// A grow raft being measured, and whether it is read the other way round.
struct Tracked {
    tracker: GrowthTracker,
    excess_green: Vec<Vec<f32>>,
    plant_net: Vec<Vec<f32>>,
    reversed: Option<bool>,
}

struct Truth {
    ids: HashMap<String, usize>,
    /// [grow raft][capture][cell * 25 + sub-patch]
    coverage: Vec<Vec<Vec<f32>>>,
}

fn read_truth(path: &Path) -> anyhow::Result<Truth> {
    let (d, shape, raw) = npz_member(path, "grow_raft")?;
    let width: usize = d
        .trim_start_matches("<U")
        .parse()
        .context("grow_raft dtype")?;
    let ids: HashMap<String, usize> = raw
        .chunks_exact(4 * width)
        .enumerate()
        .map(|(n, c)| {
            let s: String = c
                .chunks_exact(4)
                .filter_map(|u| char::from_u32(u32::from_le_bytes([u[0], u[1], u[2], u[3]])))
                .filter(|ch| *ch != '\0')
                .collect();
            (s, n)
        })
        .collect();
    anyhow::ensure!(ids.len() == shape[0], "grow_raft ids");
    let (d, shape, raw) = npz_member(path, "coverage")?;
    anyhow::ensure!(d == "<f2" && shape.len() == 6, "coverage: {d} {shape:?}");
    let per = shape[2] * shape[3] * shape[4] * shape[5];
    anyhow::ensure!(
        raw.len() == 2 * per * shape[0] * shape[1],
        "coverage: {} bytes for shape {shape:?}",
        raw.len()
    );
    // Straight from the f16 bytes into [raft][capture][sub-patch] (this array is the
    // largest of a big farm's report: no flat f32 copy on the way).
    let f16s = |c: &[u8]| -> Vec<f32> {
        c.chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect()
    };
    let coverage = raw
        .chunks_exact(2 * per * shape[1])
        .map(|g| g.chunks_exact(2 * per).map(f16s).collect())
        .collect();
    Ok(Truth { ids, coverage })
}

/// The same report from a running seeder: its database's decisions (matched, margin at
/// least `min_margin`), the seeding images in its camera directory, and the growth
/// series its growers published.
pub fn analyse_seeder(
    cfg: &crate::SeederConfig,
    out: &Path,
    min_margin: f32,
) -> anyhow::Result<SeederGrowthReport> {
    let t0 = Instant::now();
    let rt = runtime::init(cfg.onnxruntime.as_deref())?;
    let manifest = Manifest::load(&cfg.models)?;
    let grid = manifest.grid()?;
    let mut aligner = Aligner::open(rt, &manifest, &grid, cfg.threads)?;
    let mut detector = SeedDetector::open(rt, &manifest, cfg.threads)?;
    let cal = nqr_core::dataset::CameraCalibration::load(&cfg.calibration)?;
    let mut lens = camera::Lens::new(&cal)?;
    let store = crate::store::Store::open(&cfg.database, &manifest.model_id()?)?;
    let images: HashMap<String, String> = store
        .seeding()?
        .into_iter()
        .map(|r| (r.raft, r.image))
        .collect();
    let decisions = store.decisions()?;
    let (mut used, mut low_margin, mut no_growth) = (0, 0, 0);
    let mut est = vec![];
    let mut csv = String::from("seeding_raft,grow_raft,cell,i,j,r,growth_mog2\n");
    for d in &decisions {
        let Some((g, slot, _, turned)) = &d.matched else {
            continue;
        };
        // A NaN margin (never for a match) counts as low.
        if d.margin.is_nan() || d.margin < min_margin {
            low_margin += 1;
            continue;
        }
        let series: Vec<Vec<f32>> = store
            .growth(g, *slot)?
            .into_iter()
            .map(|(_, b)| {
                let h: Vec<f32> = b.iter().map(|x| f32::from(*x) / 255.0).collect();
                // The grow raft as its grower read it is the seeding raft turned when `turned`.
                if *turned { turn_shares(&h, &grid) } else { h }
            })
            .collect();
        if series.is_empty() {
            no_growth += 1;
            continue;
        }
        let Some(image) = images.get(&d.raft) else {
            continue;
        };
        let img = camera::read_image(&cfg.camera_dir.join(image))?;
        let Some((_, seeds)) = detector.detect(&mut aligner, &img, &mut lens, &grid)? else {
            continue;
        };
        used += 1;
        let hbar = mean_over(&series);
        for (u, v) in seeds {
            if let Some((cell, i, j, r)) = seed_subpatch(u, v, &grid) {
                let k = subpatch_index(cell, i, j);
                est.push((r, hbar[k]));
                csv += &format!("{},{g}/{slot},{cell},{i},{j},{r},{:.4}\n", d.raft, hbar[k]);
            }
        }
    }
    let e = stats(&est);
    let res = SeederGrowthReport {
        database: cfg.database.clone(),
        links: "seeder decisions",
        // Widened from f32, as the report has always printed it.
        min_margin: f64::from(min_margin),
        decisions: decisions.len(),
        decisions_used: used,
        low_margin_excluded: low_margin,
        without_growth: no_growth,
        center_mean_growth: e.center_mean_growth,
        edge_mean_growth: e.edge_mean_growth,
        edge_seed_share: e.edge_seed_share,
        edge_growth_share: e.edge_growth_share,
        estimate: e,
        seconds: Seconds {
            growth: None,
            seeds: None,
            total: t0.elapsed().as_secs_f64(),
        },
    };
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    std::fs::write(out.join("seeds.csv"), csv)?;
    std::fs::write(
        out.join("growth.json"),
        serde_json::to_string_pretty(&res)? + "\n",
    )?;
    // Figures as JSON writes them (null, not n/a: this table always was so).
    let js = |x: Option<f64>| serde_json::to_string(&x).unwrap_or_default();
    let row = |s: &SeedStats| {
        format!(
            "| {} | {} | {} | {} | {} |",
            s.seeds,
            js(s.center_mean_growth),
            js(s.edge_mean_growth),
            js(s.edge_seed_share),
            js(s.edge_growth_share)
        )
    };
    let md = format!(
        "Seeder database {}: {used} decisions used (margin >= {min_margin}; {low_margin} below, {no_growth} without growth yet)\n\n| seeds | centre (r <= 1) mean growth | edge (r > 1) mean growth | edge seed share | edge growth share |\n|---|---|---|---|---|\n{}\n",
        cfg.database.display(),
        row(&e)
    );
    std::fs::write(out.join("growth.md"), md)?;
    plot(&est, &out.join("growth.png"))?;
    Ok(res)
}

/// `f` over `items` on `workers` threads, each with its own state from `init` (models,
/// a lens cache); results in item order. The first error stops the run.
fn parallel<T: Sync, S, R: Send>(
    items: &[T],
    workers: usize,
    what: &str,
    init: impl Fn() -> anyhow::Result<S> + Sync,
    f: impl Fn(&mut S, &T) -> anyhow::Result<R> + Sync,
) -> anyhow::Result<Vec<R>> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let (next, failed) = (AtomicUsize::new(0), AtomicBool::new(false));
    let step = (items.len() / 10).max(1);
    let done: Vec<Vec<(usize, R)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers.min(items.len()).max(1))
            .map(|_| {
                scope.spawn(|| -> anyhow::Result<Vec<(usize, R)>> {
                    let mut state = init()?;
                    let mut out = vec![];
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        if k >= items.len() || failed.load(Ordering::Relaxed) {
                            return Ok(out);
                        }
                        if k % step == 0 {
                            eprintln!("growth: {what} {k}/{}", items.len());
                        }
                        match f(&mut state, &items[k]) {
                            Ok(r) => out.push((k, r)),
                            Err(e) => {
                                failed.store(true, Ordering::Relaxed);
                                return Err(e);
                            }
                        }
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("growth worker panicked"))
            .collect::<anyhow::Result<Vec<_>>>()
    })?;
    let mut all: Vec<(usize, R)> = done.into_iter().flatten().collect();
    all.sort_by_key(|(k, _)| *k);
    Ok(all.into_iter().map(|(_, r)| r).collect())
}

/// One bench's capture series: every raft's growth, tracked by its centre in the first capture.
fn measure_bench(
    aligner: &mut Aligner,
    mut plant_net: Option<&mut PlantNet>,
    lenses: &mut Lenses,
    farm: &Farm,
    grid: &RaftGrid,
    g: &str,
    caps: &[nqr_core::dataset::GrowingLabel],
) -> anyhow::Result<Vec<(String, Measured)>> {
    let Some(first) = caps.first() else {
        return Ok(vec![]);
    };
    let slots: Vec<(String, Point2<f64>, Vec<[f64; 2]>)> = first
        .rafts
        .iter()
        .map(|r| {
            let c = centre(
                &r.corners
                    .iter()
                    .map(|p| Point2::new(p[0], p[1]))
                    .collect::<Vec<_>>(),
            );
            (format!("{g}/{}", r.slot), c, r.vertices.clone())
        })
        .collect();
    let mut trackers: HashMap<String, Tracked> = HashMap::new();
    for lab in caps {
        let lens = lenses.get(farm, &lab.robot)?;
        let img = camera::read_image(&farm.root.join(&lab.image))?;
        for fit in aligner.align(&img, lens, false)? {
            let Some(h) = fit.homography else { continue };
            let c = centre(&fit.corners);
            let Some((id, _, verts)) = slots
                .iter()
                .filter(|(_, sc, _)| (sc - c).norm() < 60.0)
                .min_by(|a, b| (a.1 - c).norm().total_cmp(&(b.1 - c).norm()))
            else {
                continue;
            };
            let raft: Mat = align::normalize(&img, lens, &h, grid, GROWTH_CELL_PX)?;
            let entry = match trackers.entry(id.clone()) {
                std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::hash_map::Entry::Vacant(e) => e.insert(Tracked {
                    tracker: GrowthTracker::standard(grid)?,
                    excess_green: vec![],
                    plant_net: vec![],
                    reversed: None,
                }),
            };
            // The reading of the first capture holds for the series (same raft, same place).
            let rev = *entry.reversed.get_or_insert_with(|| reversed(&fit, verts));
            let turn = |h: Vec<f32>| if rev { turn_shares(&h, grid) } else { h };
            let plants = match plant_net.as_deref_mut() {
                Some(n) => Some(n.segment(&raft, grid)?),
                None => None,
            };
            if entry
                .tracker
                .add(&raft, plants.as_ref().map(|p| &p.mask))?
                .is_some()
            {
                let computed;
                let green = match &plants {
                    Some(p) => &p.excess_green,
                    None => {
                        computed = excess_green_mask(&raft, EXG_THRESHOLD)?;
                        &computed
                    }
                };
                let exg = subpatch_shares(green, grid, GROWTH_CELL_PX as usize)?;
                entry.excess_green.push(turn(exg));
                if let Some(p) = plants {
                    entry.plant_net.push(turn(p.shares));
                }
            }
        }
    }
    Ok(trackers
        .into_iter()
        .map(|(id, t)| {
            let mog2 = t
                .tracker
                .series
                .iter()
                .map(|s| {
                    if t.reversed == Some(true) {
                        turn_shares(s, grid)
                    } else {
                        s.clone()
                    }
                })
                .collect();
            let m = Measured {
                mog2,
                excess_green: t.excess_green,
                plant_net: t.plant_net,
                rejected: t.tracker.rejected,
            };
            (id, m)
        })
        .collect())
}

/// The four statistics of the paper's §IV-C from (r, growth score) per seed.
fn stats(seeds: &[(usize, f64)]) -> SeedStats {
    let (mut c, mut e) = (vec![], vec![]);
    for &(r, h) in seeds {
        if r <= 1 { c.push(h) } else { e.push(h) }
    }
    let total: f64 = c.iter().chain(&e).sum();
    let r4 = |x: f64| (x * 1e4).round() / 1e4;
    SeedStats {
        seeds: seeds.len(),
        center_mean_growth: health::mean(&c).map(r4),
        edge_mean_growth: health::mean(&e).map(r4),
        edge_seed_share: health::share(e.len(), seeds.len()).map(r4),
        edge_growth_share: (!seeds.is_empty())
            .then(|| r4(e.iter().sum::<f64>() / total.max(1e-12))),
    }
}

fn mean_over(series: &[Vec<f32>]) -> Vec<f64> {
    let n = series.len().max(1) as f64;
    let mut m = vec![0.0; series.first().map_or(0, |s| s.len())];
    for s in series {
        for (a, b) in m.iter_mut().zip(s) {
            *a += f64::from(*b) / n;
        }
    }
    m
}

/// What every step of [`analyse`] runs with: the farm, its models, and how many workers
/// share the cores (each with its own models and `threads` ONNX Runtime threads).
struct Setup<'a> {
    farm: &'a Farm,
    grid: RaftGrid,
    rt: &'static runtime::Runtime,
    manifest: &'a Manifest,
    has_plants: bool,
    workers: usize,
    threads: usize,
}

/// The seeds of the seeding rafts, detected (raft frame, in the labels' reading) and
/// true, and how the detections match the true seeds.
#[derive(Default)]
struct FoundSeeds {
    /// Seeding rafts aligned by the detector.
    aligned: usize,
    detected: HashMap<String, Vec<(f64, f64)>>,
    truth: HashMap<String, Vec<(f64, f64)>>,
    /// Detections matched to a true seed within SEED_TOL, and within each LOOSER_TOL.
    hits: usize,
    looser: [usize; LOOSER_TOL.len()],
    detections: usize,
    true_seeds: usize,
    seconds: f64,
}

impl FoundSeeds {
    fn detected_in(&self, seeding: &str) -> &[(f64, f64)] {
        self.detected.get(seeding).map_or(&[], Vec::as_slice)
    }

    fn report(&self, counter_threshold: Option<f64>, pile_bias: Option<f32>) -> SeedDetectorReport {
        let precision = |hits: usize| health::pct(hits, self.detections);
        let recall = |hits: usize| health::pct(hits, self.true_seeds);
        SeedDetectorReport {
            precision: precision(self.hits),
            recall: recall(self.hits),
            tolerance_cells: SEED_TOL,
            true_seeds: self.true_seeds,
            counter: counter_threshold.is_some(),
            threshold: counter_threshold.unwrap_or(nqr_vision::seeds::SEED_THRESHOLD),
            pile_bias: pile_bias.map(f64::from),
            looser: LOOSER_TOL
                .iter()
                .zip(self.looser)
                .map(|(t, h)| SeedAccuracy {
                    tolerance_cells: *t,
                    precision: precision(h),
                    recall: recall(h),
                })
                .collect(),
        }
    }
}

/// Detect the seeds of every seeding raft and match them to its labelled seeds.
fn find_seeds(s: &Setup, labels: &[SeedingLabel]) -> anyhow::Result<FoundSeeds> {
    let t = Instant::now();
    let found = parallel(
        labels,
        s.workers,
        "seeding rafts",
        || {
            Ok((
                Aligner::open(s.rt, s.manifest, &s.grid, s.threads)?,
                SeedDetector::open(s.rt, s.manifest, s.threads)?,
                Lenses::default(),
            ))
        },
        |(aligner, detector, lenses), lab| {
            let lens = lenses.get(s.farm, &lab.robot)?;
            let img = camera::read_image(&s.farm.root.join(&lab.image))?;
            let Some((fit, seen)) = detector.detect(aligner, &img, lens, &s.grid)? else {
                return Ok(None);
            };
            let rev = reversed(&fit, &lab.vertices);
            let (rows, cols) = (s.grid.rows as f64, s.grid.cols as f64);
            let det: Vec<(f64, f64)> = seen
                .iter()
                .map(|&(u, v)| if rev { (cols - u, rows - v) } else { (u, v) })
                .collect();
            let truth: Vec<(f64, f64)> = lab.seeds.iter().map(|s| (s[2], s[3])).collect();
            Ok(Some((det, truth)))
        },
    )?;
    let mut f = FoundSeeds {
        aligned: found.iter().filter(|f| f.is_some()).count(),
        ..Default::default()
    };
    for (lab, x) in labels.iter().zip(found) {
        let Some((det, truth)) = x else { continue };
        f.hits += match_seeds(&det, &truth, SEED_TOL);
        for (k, tol) in LOOSER_TOL.iter().enumerate() {
            f.looser[k] += match_seeds(&det, &truth, *tol);
        }
        f.detections += det.len();
        f.true_seeds += truth.len();
        f.detected.insert(lab.raft.clone(), det);
        f.truth.insert(lab.raft.clone(), truth);
    }
    f.seconds = t.elapsed().as_secs_f64();
    Ok(f)
}

/// Every grow raft's growth series, by id, with the bench images read and the time taken.
struct MeasuredGrowth {
    /// Grow raft id -> its series, in the raft frame.
    rafts: HashMap<String, Measured>,
    images: usize,
    seconds: f64,
}

/// The capture series of every bench a linked grow raft is on, captures in order.
fn benches<'p>(
    farm: &Farm,
    pairs: &[&'p Pair],
) -> anyhow::Result<Vec<(&'p str, Vec<GrowingLabel>)>> {
    let growers: std::collections::BTreeSet<&str> =
        pairs.iter().map(|p| p.grower.as_str()).collect();
    let mut by_grower: HashMap<String, Vec<GrowingLabel>> = HashMap::new();
    for l in farm.growing_labels()? {
        if growers.contains(l.robot.as_str()) {
            by_grower.entry(l.robot.clone()).or_default().push(l);
        }
    }
    Ok(growers
        .iter()
        .map(|g| {
            let mut caps = by_grower.remove(*g).unwrap_or_default();
            caps.sort_by_key(|l| l.capture);
            (*g, caps)
        })
        .collect())
}

/// Measure the growth of every bench's rafts, raft by raft (tracked by centre).
fn measure_growth(s: &Setup, pairs: &[&Pair]) -> anyhow::Result<MeasuredGrowth> {
    let benches = benches(s.farm, pairs)?;
    let t = Instant::now();
    let per_bench = parallel(
        &benches,
        s.workers,
        "benches",
        || {
            Ok((
                Aligner::open(s.rt, s.manifest, &s.grid, s.threads)?,
                if s.has_plants {
                    Some(PlantNet::open(s.rt, s.manifest, s.threads)?)
                } else {
                    None
                },
                Lenses::default(),
            ))
        },
        |(aligner, plant_net, lenses), (g, caps)| {
            measure_bench(
                aligner,
                plant_net.as_mut(),
                lenses,
                s.farm,
                &s.grid,
                g,
                caps,
            )
        },
    )?;
    Ok(MeasuredGrowth {
        rafts: per_bench.into_iter().flatten().collect(),
        images: benches.iter().map(|b| b.1.len()).sum(),
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// The simulator's crop of each seeding raft, when it says (truth/params.json).
fn simulated_crops(farm: &Farm) -> HashMap<String, String> {
    std::fs::read_to_string(farm.root.join("truth").join("params.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| serde_json::from_value(v["raft_types"].clone()).ok())
        .unwrap_or_default()
}

/// Index of sub-patch (i, j) of `cell` in a growth share vector.
fn subpatch_index(cell: usize, i: usize, j: usize) -> usize {
    cell * SUB * SUB + i * SUB + j
}

/// One link from a seeding raft to a measured grow raft, with the grow raft's mean
/// growth per sub-patch (eq. 17) by each measure.
struct Link<'a> {
    seeding: &'a str,
    grow: &'a str,
    measured: &'a Measured,
    detected: &'a [(f64, f64)],
    mog2: Vec<f64>,
    excess_green: Vec<f64>,
    /// Empty without a plant network.
    plant_net: Vec<f64>,
}

impl Link<'_> {
    /// Excess green and plant network growth at `k`, NaN where not measured.
    fn others_at(&self, k: usize) -> (f64, f64) {
        let at = |v: &[f64]| v.get(k).copied().unwrap_or(f64::NAN);
        (at(&self.excess_green), at(&self.plant_net))
    }
}

/// Seeds linked to the growth of their sub-patch, by each measure and by the truth.
#[derive(Default)]
struct Linked {
    /// (r, growth score) at each detected seed: MOG2, excess green, plant network.
    mog2: Vec<(usize, f64)>,
    excess_green: Vec<(usize, f64)>,
    plant_net: Vec<(usize, f64)>,
    /// True cover at the true seeds, and at the detected ones.
    truth: Vec<(usize, f64)>,
    truth_detected: Vec<(usize, f64)>,
    /// Per crop: (r, [MOG2, excess green, plant network, true cover]) at each detected seed.
    by_crop: BTreeMap<String, Vec<(usize, [f64; 4])>>,
    /// Absolute error sums per sub-patch and capture: MOG2, excess green, plant network.
    err: [f64; 3],
    n_err: usize,
    n_err_net: usize,
    /// seeds.csv
    csv: String,
    /// (seeding raft, grow raft) of every link, measured or not.
    links: Vec<(String, String)>,
}

impl Linked {
    /// Link every pair's detected seeds to its grow raft's growth and, with the truth,
    /// true cover to both the true and the detected seeds.
    fn new(
        grid: &RaftGrid,
        pairs: &[&Pair],
        growth: &MeasuredGrowth,
        seeds: &FoundSeeds,
        truth: Option<&Truth>,
        crops: &HashMap<String, String>,
    ) -> Self {
        let mut l = Linked {
            csv: "seeding_raft,grow_raft,cell,i,j,r,growth_mog2,growth_exg,growth_plant_net\n"
                .into(),
            ..Default::default()
        };
        for p in pairs {
            let gid = format!("{}/{}", p.grower, p.slot);
            l.links.push((p.seeding.clone(), gid.clone()));
            let Some(m) = growth.rafts.get(&gid) else {
                continue;
            };
            let link = Link {
                seeding: &p.seeding,
                grow: &gid,
                measured: m,
                detected: seeds.detected_in(&p.seeding),
                mog2: mean_over(&m.mog2),
                excess_green: mean_over(&m.excess_green),
                plant_net: mean_over(&m.plant_net),
            };
            l.add_estimate(grid, &link);
            if let Some(t) = truth
                && let Some(&gi) = t.ids.get(&gid)
            {
                let true_seeds = seeds.truth.get(&p.seeding).map_or(&[][..], Vec::as_slice);
                l.add_truth(
                    grid,
                    &link,
                    &t.coverage[gi],
                    true_seeds,
                    crops.get(&p.seeding),
                );
            }
        }
        l
    }

    /// The measured growth at the link's detected seeds, and their seeds.csv rows.
    fn add_estimate(&mut self, grid: &RaftGrid, link: &Link) {
        for &(u, v) in link.detected {
            if let Some((cell, i, j, r)) = seed_subpatch(u, v, grid) {
                let k = subpatch_index(cell, i, j);
                let (exg, net) = link.others_at(k);
                self.mog2.push((r, link.mog2[k]));
                self.excess_green.push((r, exg));
                if !link.plant_net.is_empty() {
                    self.plant_net.push((r, link.plant_net[k]));
                }
                self.csv += &format!(
                    "{},{},{cell},{i},{j},{r},{:.4},{exg:.4},{net:.4}\n",
                    link.seeding, link.grow, link.mog2[k]
                );
            }
        }
    }

    /// The true cover `cov` ([capture][sub-patch]) at the true and the detected seeds,
    /// per crop, and each measure's error against it.
    fn add_truth(
        &mut self,
        grid: &RaftGrid,
        link: &Link,
        cov: &[Vec<f32>],
        true_seeds: &[(f64, f64)],
        crop: Option<&String>,
    ) {
        let tbar = mean_over(cov);
        for &(u, v) in true_seeds {
            if let Some((cell, i, j, r)) = seed_subpatch(u, v, grid) {
                self.truth.push((r, tbar[subpatch_index(cell, i, j)]));
            }
        }
        for &(u, v) in link.detected {
            if let Some((cell, i, j, r)) = seed_subpatch(u, v, grid) {
                let k = subpatch_index(cell, i, j);
                self.truth_detected.push((r, tbar[k]));
                if let Some(c) = crop {
                    let (exg, net) = link.others_at(k);
                    self.by_crop
                        .entry(c.clone())
                        .or_default()
                        .push((r, [link.mog2[k], exg, net, tbar[k]]));
                }
            }
        }
        let m = link.measured;
        for (t_, (h, e)) in cov.iter().zip(m.mog2.iter().zip(&m.excess_green)) {
            for k in 0..t_.len() {
                self.err[0] += f64::from((h[k] - t_[k]).abs());
                self.err[1] += f64::from((e[k] - t_[k]).abs());
                self.n_err += 1;
            }
        }
        for (t_, q) in cov.iter().zip(&m.plant_net) {
            for k in 0..t_.len() {
                self.err[2] += f64::from((q[k] - t_[k]).abs());
                self.n_err_net += 1;
            }
        }
    }

    /// What only the simulator's truth gives: true cover at the true and the detected
    /// seeds, per crop (where the measurement goes wrong: each measure against the true
    /// cover at the same detected seeds), and the measures' error.
    fn truth_figures(&self) -> TruthFigures {
        let pick = |v: &[(usize, [f64; 4])], k: usize| {
            stats(&v.iter().map(|x| (x.0, x.1[k])).collect::<Vec<_>>())
        };
        let by_crop = self
            .by_crop
            .iter()
            .map(|(c, v)| {
                let s = CropStats {
                    mog2: pick(v, 0),
                    excess_green: pick(v, 1),
                    plant_net: pick(v, 2),
                    truth: pick(v, 3),
                };
                (c.clone(), s)
            })
            .collect();
        let r4 = |e: f64, n: usize| (e / n.max(1) as f64 * 1e4).round() / 1e4;
        TruthFigures {
            truth: stats(&self.truth),
            at_detected: stats(&self.truth_detected),
            by_crop,
            error: GrowthError {
                mog2: r4(self.err[0], self.n_err),
                excess_green: r4(self.err[1], self.n_err),
                plant_net: (self.n_err_net > 0).then(|| r4(self.err[2], self.n_err_net)),
                subpatch_captures: self.n_err,
            },
        }
    }
}

struct TruthFigures {
    truth: SeedStats,
    at_detected: SeedStats,
    by_crop: BTreeMap<String, CropStats>,
    error: GrowthError,
}

/// The estimate's centre and edge growth with wrong correspondences: a share of the
/// links shuffled among themselves.
fn wrong_links(
    grid: &RaftGrid,
    links: &[(String, String)],
    growth: &MeasuredGrowth,
    seeds: &FoundSeeds,
) -> Vec<WrongLinks> {
    let mut degraded = vec![];
    for share in [0.0, 0.05, 0.1, 0.25, 0.5] {
        let n = ((links.len() as f64) * share).round() as usize;
        let mut targets: Vec<&String> = links.iter().map(|l| &l.1).collect();
        if n >= 2 {
            targets[..n].rotate_left(1); // the first n seeding rafts take each other's grow rafts
        }
        let mut s = vec![];
        for ((seeding, _), gid) in links.iter().zip(targets) {
            let Some(m) = growth.rafts.get(gid) else {
                continue;
            };
            let hbar = mean_over(&m.mog2);
            for &(u, v) in seeds.detected_in(seeding) {
                if let Some((cell, i, j, r)) = seed_subpatch(u, v, grid) {
                    s.push((r, hbar[subpatch_index(cell, i, j)]));
                }
            }
        }
        let st = stats(&s);
        degraded.push(WrongLinks {
            wrong_share: share,
            center_mean_growth: st.center_mean_growth,
            edge_mean_growth: st.edge_mean_growth,
        });
    }
    degraded
}

/// Run the analysis; writes growth.json, seeds.csv, growth.md and growth.png into `out`.
pub fn analyse(
    data: &Path,
    models: &Path,
    out: &Path,
    limit: Option<usize>,
    workers: usize,
) -> anyhow::Result<GrowthReport> {
    let t0 = Instant::now();
    let farm = Farm::open(data)?;
    let rt = runtime::init(None)?;
    let manifest = Manifest::load(models)?;
    let workers = workers.max(1);
    // Each worker runs its own models; ONNX Runtime threads share the cores among them.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let setup = Setup {
        farm: &farm,
        grid: farm.grid(),
        rt,
        manifest: &manifest,
        has_plants: PlantNet::listed(&manifest),
        workers,
        threads: (cores / workers).max(1),
    };
    let counter_threshold = SeedDetector::counter_threshold(&manifest)?;
    let pile_bias = counter_threshold
        .map(|_| SeedDetector::pile_bias(&manifest))
        .transpose()?;
    std::fs::create_dir_all(out).with_context(|| format!("{}", out.display()))?;
    let corr = farm.correspondence()?;

    let mut seeding_labels = farm.seeding_labels()?;
    if let Some(n) = limit {
        seeding_labels.truncate(n);
    }
    let seeds = find_seeds(&setup, &seeding_labels)?;
    let wanted: std::collections::HashSet<&str> =
        seeding_labels.iter().map(|l| l.raft.as_str()).collect();
    let pairs: Vec<&Pair> = corr
        .pairs
        .iter()
        .filter(|p| wanted.contains(p.seeding.as_str()))
        .collect();
    let growth = measure_growth(&setup, &pairs)?;

    // Link seeds to growth (the truth's correspondences) and score.
    let truth = read_truth(&farm.root.join("truth").join("growth.npz")).ok();
    let crops = simulated_crops(&farm);
    let linked = Linked::new(&setup.grid, &pairs, &growth, &seeds, truth.as_ref(), &crops);
    let wrong = wrong_links(&setup.grid, &linked.links, &growth, &seeds);
    let truth = truth.map(|_| linked.truth_figures());
    let e = stats(&linked.mog2);
    let grow_aligned = pairs
        .iter()
        .filter(|p| {
            growth
                .rafts
                .contains_key(&format!("{}/{}", p.grower, p.slot))
        })
        .count();
    let res = GrowthReport {
        alignment: Alignment {
            seeding: SideAligned::new(seeds.aligned, seeding_labels.len()),
            growing: SideAligned::new(grow_aligned, pairs.len()),
        },
        data: data.to_path_buf(),
        models: models.to_path_buf(),
        seeding_rafts: seeding_labels.len(),
        grow_rafts: growth.rafts.len(),
        bench_images: growth.images,
        center_mean_growth: e.center_mean_growth,
        edge_mean_growth: e.edge_mean_growth,
        edge_seed_share: e.edge_seed_share,
        edge_growth_share: e.edge_growth_share,
        estimate: e,
        excess_green: stats(&linked.excess_green),
        plant_net: (!linked.plant_net.is_empty()).then(|| stats(&linked.plant_net)),
        measure: if setup.has_plants {
            "MOG2 gated by plant pixels (plants.onnx or excess green)"
        } else {
            "MOG2, first capture by excess green"
        },
        seed_detector: seeds.report(counter_threshold, pile_bias),
        rejected_captures: growth.rafts.values().map(|m| m.rejected).sum::<u32>(),
        wrong_links: wrong,
        links: "simulator truth",
        seconds: Seconds {
            seeds: Some(seeds.seconds),
            growth: Some(growth.seconds),
            total: t0.elapsed().as_secs_f64(),
        },
        truth_center_mean_growth: truth.as_ref().map(|t| t.truth.center_mean_growth),
        truth_edge_mean_growth: truth.as_ref().map(|t| t.truth.edge_mean_growth),
        truth_at_detected_seeds: truth.as_ref().map(|t| t.at_detected),
        growth_mean_abs_error: truth.as_ref().map(|t| t.error),
        truth: truth.as_ref().map(|t| t.truth),
        by_crop: truth.map(|t| t.by_crop),
    };
    std::fs::write(out.join("seeds.csv"), &linked.csv)?;
    std::fs::write(
        out.join("growth.json"),
        serde_json::to_string_pretty(&res)? + "\n",
    )?;
    std::fs::write(out.join("growth.md"), markdown(&res))?;
    plot(&linked.mog2, &out.join("growth.png"))?;
    Ok(res)
}

fn markdown(r: &GrowthReport) -> String {
    let row = |name: &str, s: &SeedStats| {
        format!(
            "| {name} | {} | {} | {} | {} | {} |",
            na(&s.seeds),
            na(&s.center_mean_growth),
            na(&s.edge_mean_growth),
            na(&s.edge_seed_share),
            na(&s.edge_growth_share)
        )
    };
    let mut l = vec![
        format!(
            "Farm {}: {} seeding rafts, {} grow rafts, {} bench images; growth by {}",
            r.data.display(),
            r.seeding_rafts,
            r.grow_rafts,
            r.bench_images,
            r.measure
        ),
        String::new(),
        "| seeds, growth | seeds | centre (r <= 1) mean growth | edge (r > 1) mean growth | edge seed share | edge growth share |".into(),
        "|---|---|---|---|---|---|".into(),
        row("detected seeds, MOG2 growth (the estimate)", &r.estimate),
        row("detected seeds, excess-green growth", &r.excess_green),
    ];
    if let Some(p) = &r.plant_net {
        l.push(row("detected seeds, plant-network growth", p));
    }
    if let (Some(t), Some(td)) = (&r.truth, &r.truth_at_detected_seeds) {
        l.push(row("detected seeds, true cover", td));
        l.push(row("true seeds, true cover (truth)", t));
    }
    l.push(String::new());
    let aligned = |side: &str, a: &SideAligned| {
        let share = a
            .aligned_share
            .map_or("n/a".into(), |x| format!("{:.1}%", 100.0 * x));
        format!("{} of {} {side} rafts ({share})", a.aligned, a.rafts)
    };
    l.push(format!(
        "Aligned: {}, {}.",
        aligned("seeding", &r.alignment.seeding),
        aligned("growing", &r.alignment.growing)
    ));
    let d = &r.seed_detector;
    l.push(format!(
        "Seed detector: precision {}%, recall {}% within {} cell. Growth mean absolute error per sub-patch and capture: {}. Captures rejected: {}.",
        na(&d.precision),
        na(&d.recall),
        na(&d.tolerance_cells),
        na(&r.growth_mean_abs_error),
        r.rejected_captures
    ));
    let parts: Vec<String> = d
        .looser
        .iter()
        .map(|x| {
            format!(
                "{} / {}% within {} cell",
                na(&x.precision),
                na(&x.recall),
                na(&x.tolerance_cells)
            )
        })
        .collect();
    l.push(format!(
        "Seed detector precision / recall at looser tolerances: {}.",
        parts.join(", ")
    ));
    l.push(String::new());
    if let Some(crops) = r.by_crop.as_ref().filter(|c| !c.is_empty()) {
        l.push("Per crop, at the detected seeds (mean growth, centre / edge):".into());
        l.push(String::new());
        l.push("| crop | seeds | MOG2 | excess green | plant network | true cover |".into());
        l.push("|---|---|---|---|---|---|".into());
        let ce = |s: &SeedStats| {
            format!(
                "{} / {}",
                na(&s.center_mean_growth),
                na(&s.edge_mean_growth)
            )
        };
        for (c, v) in crops {
            l.push(format!(
                "| {c} | {} | {} | {} | {} | {} |",
                v.truth.seeds,
                ce(&v.mog2),
                ce(&v.excess_green),
                ce(&v.plant_net),
                ce(&v.truth)
            ));
        }
        l.push(String::new());
    }
    l.join("\n")
}

/// Black text on the report's plot.
fn label(img: &mut Mat, text: &str, at: opencv::core::Point) -> opencv::Result<()> {
    opencv::imgproc::put_text(
        img,
        text,
        at,
        opencv::imgproc::FONT_HERSHEY_SIMPLEX,
        0.5,
        opencv::core::Scalar::all(0.0),
        1,
        opencv::imgproc::LINE_AA,
        false,
    )
}

/// Histograms of growth scores per distance r (one row per r), drawn with OpenCV.
fn plot(seeds: &[(usize, f64)], path: &Path) -> anyhow::Result<()> {
    use opencv::core::{Point, Rect, Scalar};
    use opencv::imgproc;
    let (w, rowh, bins) = (640, 90, 20usize);
    let rs = 5usize;
    let mut img = Mat::new_rows_cols_with_default(
        (rowh * rs + 40) as i32,
        w,
        opencv::core::CV_8UC3,
        Scalar::all(255.0),
    )?;
    let hmax = seeds.iter().map(|s| s.1).fold(1e-6, f64::max);
    for r in 0..rs {
        let mut hist = vec![0usize; bins];
        for &(rr, h) in seeds {
            if rr == r {
                hist[((h / hmax * bins as f64) as usize).min(bins - 1)] += 1;
            }
        }
        let top = hist.iter().copied().max().unwrap_or(1).max(1);
        let y0 = (r * rowh + rowh - 10) as i32;
        for (b, n) in hist.iter().enumerate() {
            let bh = (n * (rowh - 25) / top) as i32;
            let x = 60 + (b as i32) * ((w - 80) / bins as i32);
            imgproc::rectangle(
                &mut img,
                Rect::new(x, y0 - bh, (w - 80) / bins as i32 - 2, bh),
                Scalar::new(60.0, 140.0, 60.0, 0.0),
                -1,
                imgproc::LINE_8,
                0,
            )?;
        }
        label(&mut img, &format!("r={r}"), Point::new(5, y0 - 20))?;
    }
    label(
        &mut img,
        &format!("growth score 0 .. {hmax:.2} (MOG2), seeds per bin"),
        Point::new(60, (rowh * rs + 25) as i32),
    )?;
    camera::write_image(path, &img)?;
    Ok(())
}
