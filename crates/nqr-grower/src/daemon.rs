//! The grower daemon: watch the camera directory, align and encode each bench
//! capture, announce it with its first-pass codes, answer seeders' requests for
//! further passes (and for earlier codes, so a late or restarted seeder catches up).
//!
//! Nothing a camera or the network sends can stop it: a capture that cannot be read
//! is logged, counted and skipped; a malformed or foreign request is dropped and
//! counted; a router that goes away is retried (and the latest capture re-announced
//! every `announce_every_s`).
//!
//! Captures go through the networks on a thread of their own, one at a time; requests
//! are answered meanwhile by a second copy of the matching network, so a reply never
//! waits for a capture. On shutdown the serving tasks end after the query in hand and
//! the capture thread after the capture in hand.

use std::collections::BTreeMap;
use std::future::Future;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use ndarray::Array2;
use nqr_core::health::{AlignmentHealth, AlignmentReport, CaptureAlignment};
use nqr_core::policy::Dim;
use nqr_core::protocol::{self, Announce, CodeId, Codes, Kind, Message, RaftInfo, keys};
use nqr_node::link;
use nqr_node::watch::{DirWatch, modified_ms};
use nqr_vision::align;
use nqr_vision::camera::Lens;
use nqr_vision::encode::Encoder;
use nqr_vision::growth::{self, GrowthTracker, PlantCover, PlantNet};
use nqr_vision::models::Manifest;
use nqr_vision::pipeline::{Pipeline, Side};
use nqr_vision::runtime;
use serde::Serialize;
use tokio::sync::oneshot;
use tracing::{error, info, warn};

use crate::GrowerConfig;
use crate::journal::{Entry, Journal, RaftRecord};

/// What the daemon did, for its log and for tests.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stats {
    /// The process writing the status (a restarted grower has a new one).
    pub pid: u32,
    pub captures: u64,
    pub bad_captures: u64,
    pub rafts_announced: u64,
    pub rafts_rejected: u64,
    pub requests: u64,
    pub bad_requests: u64,
    pub codes_sent: u64,
    pub growth_rejected: u64,
    /// Captures published before a restart: growth replayed, nothing encoded or sent.
    pub captures_replayed: u64,
    /// Growth messages made (one per raft and capture), put and kept for catch-up.
    pub growth_published: u64,
    /// Payload bytes put or replied (announcements, codes).
    pub bytes_sent: u64,
    /// How the last captures aligned; `alignment.problem` says when the models do not fit.
    pub alignment: AlignmentReport,
    /// Where growth's plant pixels come from (the `plant_cover` setting).
    pub plant_cover: PlantCover,
    /// The newest capture taken in (its file's time), encoded or replayed: how long the
    /// camera has been quiet (`nqr-grower status`).
    pub last_capture_ms: Option<i64>,
}

struct Capture {
    announce: Announce,
    features: BTreeMap<u8, Array2<f32>>,
    /// The Growth messages put with it, served again to a seeder that missed them.
    growth: Vec<Vec<u8>>,
}

/// Growth kept for at most this many captures asked for in one query.
const MAX_GROWTH_CAPTURES: usize = 64;

/// The captures a growth query asks for (`?captures=3,5`); None: every capture kept.
fn captures_asked(param: Option<&str>) -> Option<std::collections::BTreeSet<u32>> {
    let p = param?;
    Some(
        p.split(',')
            .filter_map(|c| c.trim().parse().ok())
            .take(MAX_GROWTH_CAPTURES)
            .collect(),
    )
}

/// What the capture thread owns: the alignment and matching networks, the camera and
/// each slot's growth tracker.
struct Encoding {
    pipeline: Pipeline,
    lens: Lens,
    /// Growth of the raft in each slot over the captures (nqr_vision::growth).
    growth: BTreeMap<u8, GrowthTracker>,
    /// Plant pixels for growth (None: models without plants.onnx).
    plants: Option<PlantNet>,
    plant_cover: PlantCover,
}

/// What requests, announcements and the status read: locked only to copy in or out,
/// so a reply never waits for a capture's inference.
struct State {
    model: String,
    captures: BTreeMap<u32, Capture>,
    alignment: AlignmentHealth,
    stats: Stats,
}

/// The codes a request asks for, from the features kept (None: not kept, or a size
/// other than 16 or 128), by the serving copy of the matching network.
fn codes_for(
    coder: &Mutex<Encoder>,
    wanted: Vec<(CodeId, Option<Array2<f32>>)>,
) -> Vec<(CodeId, Vec<f32>)> {
    let mut coder = coder.lock().expect("grower coder");
    wanted
        .into_iter()
        .filter_map(|(id, f)| {
            let dim = match id.floats {
                16 => Dim::F16,
                128 => Dim::F128,
                _ => return None,
            };
            coder
                .code(&f?, u32::from(id.pass), dim)
                .map_err(|e| warn!("code {id:?}: {e}"))
                .ok()
                .map(|v| (id, v))
        })
        .collect()
}

/// The capture number of a file: its numeric name (the dataset's `0007.jpg`), else `next`.
fn capture_number(path: &Path, next: u32) -> u32 {
    path.file_stem()
        .and_then(|s| s.to_str())
        .and_then(|s| s.parse().ok())
        .unwrap_or(next)
}

/// Run until `shutdown` completes; returns what was done.
pub async fn run(cfg: GrowerConfig, shutdown: impl Future<Output = ()>) -> anyhow::Result<Stats> {
    let cal = cfg.check_files()?;
    let rt = runtime::init(cfg.onnxruntime.as_deref())?;
    let manifest = Manifest::load(&cfg.models)?;
    let grid = manifest.grid_for(cfg.grid)?;
    let pipeline = Pipeline::open(rt, &manifest, &grid, Side::Growing, cfg.threads)?;
    let encoding = Encoding {
        pipeline,
        lens: Lens::new(&cal)?,
        growth: BTreeMap::new(),
        plants: match cfg.plant_cover {
            PlantCover::Network => PlantNet::open_if_listed(rt, &manifest, cfg.threads)?,
            PlantCover::SoilContrast => None,
        },
        plant_cover: cfg.plant_cover,
    };
    // A second copy of the matching network answers requests while a capture encodes.
    let coder = Arc::new(Mutex::new(Encoder::open(
        rt,
        &manifest,
        Side::Growing.letter(),
        1,
    )?));
    let model = manifest.model_id()?;
    let state = Arc::new(Mutex::new(State {
        model: model.clone(),
        captures: BTreeMap::new(),
        alignment: cfg.alignment.health(),
        stats: Stats {
            pid: std::process::id(),
            plant_cover: cfg.plant_cover,
            ..Default::default()
        },
    }));
    // The capture networks on a thread of their own, one capture at a time.
    let (work, work_rx) =
        std::sync::mpsc::channel::<(Work, oneshot::Sender<nqr_core::Result<Done>>)>();
    let worker = {
        let mut w = Worker {
            encoding,
            state: state.clone(),
            layout: cfg.bench_layout.clone(),
            keep: cfg.keep_captures,
            bench: cfg.bench.clone(),
            format: cfg.format,
            publish_growth: cfg.publish_growth,
        };
        std::thread::spawn(move || {
            while let Ok((job, reply)) = work_rx.recv() {
                let done = match job {
                    Work::Encode(path, capture) => w.encode(&path, capture).map(Done::Encoded),
                    Work::Replay(path, entry, features) => {
                        w.replay(&path, &entry, features).map(Done::Replayed)
                    }
                };
                let _ = reply.send(done);
            }
        })
    };
    tokio::pin!(shutdown);
    let session = tokio::select! {
        s = link::open_retrying(&cfg.network) => s?,
        _ = &mut shutdown => return Ok(Stats::default()),
    };
    let bench = cfg.bench.clone();
    write_status(&cfg, &state);
    info!(
        bench,
        model,
        camera_dir = %cfg.camera_dir.display(),
        "grower started"
    );

    // Tasks serving the network end on this, after the query in hand.
    let (stopper, stop) = nqr_node::shutdown::channel();
    // Requests for further passes and earlier codes.
    let queryable = session
        .declare_queryable(keys::request(&bench))
        .await
        .map_err(|e| anyhow::anyhow!("declaring {}: {e}", keys::request(&bench)))?;
    let serving = {
        let state = state.clone();
        let coder = coder.clone();
        let bench = bench.clone();
        let mut stop = stop.clone();
        tokio::spawn(async move {
            while let Some(query) = stop.or(queryable.recv_async()).await {
                let bytes = query
                    .payload()
                    .map(|p| p.to_bytes().to_vec())
                    .unwrap_or_default();
                let state = state.clone();
                let coder = coder.clone();
                let bench = bench.clone();
                let reply = tokio::task::spawn_blocking(move || {
                    let mut guard = state.lock().expect("grower state");
                    let s = &mut *guard;
                    s.stats.requests += 1;
                    let req = match protocol::expect(&bytes, &s.model, Kind::Request) {
                        Ok(Message::Request(r)) if r.grower == bench => r,
                        Ok(_) => {
                            s.stats.bad_requests += 1;
                            warn!("dropped a request addressed to another grower");
                            return None;
                        }
                        Err(e) => {
                            s.stats.bad_requests += 1;
                            warn!("dropped a request: {e}");
                            return None;
                        }
                    };
                    let wanted: Vec<(CodeId, Option<Array2<f32>>)> = req
                        .wanted
                        .iter()
                        .take(protocol::MAX_CODES)
                        .map(|id| {
                            let f = s
                                .captures
                                .get(&id.capture)
                                .and_then(|c| c.features.get(&id.slot));
                            (*id, f.cloned())
                        })
                        .collect();
                    let model = s.model.clone();
                    drop(guard);
                    let codes = codes_for(&coder, wanted);
                    let out = Message::Codes(Codes {
                        grower: bench.clone(),
                        format: req.format,
                        codes,
                    });
                    let n = match &out {
                        Message::Codes(c) => c.codes.len() as u64,
                        _ => 0,
                    };
                    let out = out.encode(&model);
                    let mut s = state.lock().expect("grower state");
                    s.stats.codes_sent += n;
                    s.stats.bytes_sent += out.len() as u64;
                    Some(out)
                })
                .await
                .ok()
                .flatten();
                if let Some(out) = reply
                    && let Err(e) = query.reply(query.key_expr().clone(), out).await
                {
                    warn!("reply to a request: {e}");
                }
            }
        })
    };
    // The latest announcements, for seeders that start after them.
    let answering = serve_kept(&session, keys::announce(&bench), &state, &stop, |s, _| {
        s.captures
            .values()
            .map(|c| Message::Announce(c.announce.clone()).encode(&s.model))
            .collect()
    })
    .await?;
    // Growth again, for a seeder that was away or restarted when it was put.
    let growing = serve_kept(&session, keys::growth(&bench), &state, &stop, |s, q| {
        let wanted = captures_asked(q.parameters().get("captures"));
        s.captures
            .iter()
            .filter(|(c, _)| wanted.as_ref().is_none_or(|w| w.contains(c)))
            .flat_map(|(_, c)| c.growth.iter().cloned())
            .collect()
    })
    .await?;

    let mut watch = DirWatch::new(&cfg.camera_dir);
    let mut poll = tokio::time::interval(Duration::from_millis(cfg.poll_ms));
    let mut heartbeat = tokio::time::interval(Duration::from_secs(cfg.announce_every_s.max(1)));
    heartbeat.tick().await;
    let mut journal = Journal::open(cfg.state_file.as_deref(), &cfg.camera_dir, &model);
    let mut next = journal.next_capture();
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            _ = heartbeat.tick() => {
                let latest = {
                    let s = state.lock().expect("grower state");
                    s.captures.values().next_back().map(|c| Message::Announce(c.announce.clone()).encode(&s.model))
                };
                if let Some(b) = latest {
                    put(&session, &keys::announce(&bench), b, &state).await;
                }
            }
            _ = poll.tick() => {
                let files = match watch.poll() {
                    Ok(f) => f,
                    Err(e) => { warn!("{e}"); continue; }
                };
                for path in files {
                    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
                    let replay = journal.entry(&name).cloned();
                    let capture = replay.as_ref().map_or_else(|| capture_number(&path, next), |e| e.capture);
                    next = next.max(capture + 1);
                    let job = match replay {
                        // Published before a restart: its growth replayed and its features
                        // read back, nothing encoded or sent again (the queryables serve it).
                        Some(entry) => {
                            let features = journal.load_features(entry.capture);
                            Work::Replay(path.clone(), entry, features)
                        }
                        None => Work::Encode(path.clone(), capture),
                    };
                    let (reply, done) = oneshot::channel();
                    work.send((job, reply)).context("the capture thread is gone")?;
                    let done = done.await.context("the capture thread is gone")?;
                    match done {
                        Ok(Done::Replayed(forgotten)) => journal.forget_features(&forgotten),
                        Ok(Done::Encoded(e)) => {
                            for (key, bytes) in e.out {
                                put(&session, &key, bytes, &state).await;
                            }
                            journal.save_features(capture, &e.features);
                            journal.forget_features(&e.forgotten);
                            journal.record(Entry { file: name, ..e.entry });
                        }
                        Err(e) => {
                            state.lock().expect("grower state").stats.bad_captures += 1;
                            warn!("skipped capture: {e}");
                        }
                    }
                    write_status(&cfg, &state);
                }
            }
        }
    }
    info!("grower stopping");
    stopper
        .stop_and_await(vec![serving, answering, growing])
        .await;
    // The capture in hand (if any) finishes; then the thread ends.
    drop(work);
    let _ = tokio::task::spawn_blocking(move || worker.join()).await;
    write_status(&cfg, &state);
    let stats = state.lock().expect("grower state").stats.clone();
    if let Err(e) = session.close().await {
        warn!("closing the session: {e}");
    }
    info!(?stats, "grower stopped");
    Ok(stats)
}

/// A queryable on `key` answering from what the grower keeps: `replies` picks the
/// messages (under the state's lock, briefly), sent under this grower's own key, not
/// the query's wildcard: the seeder accepts a message only under its grower's key.
async fn serve_kept(
    session: &zenoh::Session,
    key: String,
    state: &Arc<Mutex<State>>,
    stop: &nqr_node::shutdown::Stop,
    replies: fn(&State, &zenoh::query::Query) -> Vec<Vec<u8>>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let queryable = session
        .declare_queryable(&key)
        .await
        .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
    let (state, mut stop) = (state.clone(), stop.clone());
    Ok(tokio::spawn(async move {
        while let Some(query) = stop.or(queryable.recv_async()).await {
            let out = replies(&state.lock().expect("grower state"), &query);
            for r in out {
                let _ = query.reply(&key, r).await;
            }
        }
    }))
}

fn write_status(cfg: &GrowerConfig, state: &Arc<Mutex<State>>) {
    if let Some(path) = &cfg.status_file {
        let stats = state.lock().expect("grower state").stats.clone();
        nqr_node::logging::write_status(path, &stats);
    }
}

async fn put(session: &zenoh::Session, key: &str, bytes: Vec<u8>, state: &Arc<Mutex<State>>) {
    let n = bytes.len() as u64;
    match session.put(key, bytes).await {
        Ok(()) => state.lock().expect("grower state").stats.bytes_sent += n,
        Err(e) => warn!("put {key}: {e}"),
    }
}

/// The capture thread's work.
enum Work {
    Encode(std::path::PathBuf, u32),
    Replay(std::path::PathBuf, Entry, BTreeMap<u8, Array2<f32>>),
}

/// What the capture thread owns: the networks and trackers, and what it reports to.
struct Worker {
    encoding: Encoding,
    state: Arc<Mutex<State>>,
    layout: crate::config::BenchLayout,
    keep: usize,
    bench: String,
    format: nqr_core::quant::Quant,
    publish_growth: bool,
}

enum Done {
    Encoded(Encoded),
    /// Replayed from the journal; the captures no longer kept.
    Replayed(Vec<u32>),
}

/// A capture encoded: the messages to put, and what the journal keeps of it.
struct Encoded {
    out: Vec<(String, Vec<u8>)>,
    entry: Entry,
    features: BTreeMap<u8, Array2<f32>>,
    /// Captures no longer kept, whose features the journal drops.
    forgotten: Vec<u32>,
}

impl Worker {
    /// Align and encode one capture; the announcement, first-pass codes and growth to send.
    fn encode(&mut self, path: &Path, capture: u32) -> nqr_core::Result<Encoded> {
        let model = self.state.lock().expect("grower state").model.clone();
        let bench = self.bench.as_str();
        let s = &mut self.encoding;
        let img = nqr_vision::camera::read_image(path)?;
        let (rafts, times) = s.pipeline.process(&img, &mut s.lens).map_err(named(path))?;
        let captured_ms = modified_ms(path);
        let mut growth_msgs = vec![];
        let (mut rejected, mut growth_rejected) = (0u64, 0u64);
        let mut infos = vec![];
        let mut records = vec![];
        let mut features = BTreeMap::new();
        let mut codes = vec![];
        for r in &rafts {
            if !r.accepted() {
                rejected += 1;
                info!(capture, reason = r.fit.reason, "raft rejected");
                continue;
            }
            let c = crate::config::raft_centre(&r.fit);
            let slot = self.layout.slot(c, s.lens.width, s.lens.height);
            if features.contains_key(&slot) {
                warn!(
                    capture,
                    slot, "two rafts in one slot: keeping the first (check bench_layout)"
                );
                continue;
            }
            let info = RaftInfo {
                slot,
                score: r.fit.score as f32,
                centre: [c[0] as f32, c[1] as f32],
            };
            let code = s.pipeline.codes(r, 0, Dim::F16)?.remove(0);
            codes.push((
                CodeId {
                    slot,
                    capture,
                    pass: 0,
                    floats: 16,
                },
                code,
            ));
            features.insert(slot, r.features[0].clone());
            let h = r.fit.homography.filter(|_| self.publish_growth);
            records.push(RaftRecord {
                slot,
                score: info.score,
                centre: info.centre,
                homography: h.map(|h| std::array::from_fn(|i| h[(i / 3, i % 3)])),
            });
            infos.push(info);
            if let Some(h) = h {
                let g = s.track_growth(&img, slot, &h, path)?;
                match g {
                    Some(shares) => growth_msgs.push(growth_message(
                        &model,
                        bench,
                        slot,
                        capture,
                        captured_ms,
                        &shares,
                    )),
                    None => growth_rejected += 1,
                }
            }
        }
        let mut guard = self.state.lock().expect("grower state");
        let s = &mut *guard;
        s.stats.captures += 1;
        s.stats.last_capture_ms = s.stats.last_capture_ms.max(Some(captured_ms));
        s.stats.rafts_rejected += rejected;
        s.stats.growth_rejected += growth_rejected;
        s.stats.rafts_announced += infos.len() as u64;
        s.stats.growth_published += growth_msgs.len() as u64;
        // Only fitted grids were announced above; here the bench as a whole is judged.
        let seen = CaptureAlignment::from_scores(
            &rafts
                .iter()
                .map(|r| r.accepted().then_some(r.fit.score))
                .collect::<Vec<_>>(),
        );
        if let Some(problem) = s.alignment.note(seen) {
            error!(
                capture,
                found = seen.found,
                fitted = seen.fitted,
                "{problem}"
            );
        }
        s.stats.alignment = s.alignment.report();
        info!(
            capture,
            file = %path.display(),
            rafts = infos.len(),
            ms = format!("{:.0}", times.total()),
            "capture encoded"
        );
        let announce = Announce {
            grower: bench.to_string(),
            capture,
            captured_ms,
            rafts: infos,
        };
        let a = Message::Announce(announce.clone()).encode(&model);
        let c = Message::Codes(Codes {
            grower: bench.to_string(),
            format: self.format,
            codes,
        })
        .encode(&model);
        let forgotten = s.keep(
            Capture {
                announce,
                features: features.clone(),
                growth: growth_msgs.clone(),
            },
            self.keep,
        );
        let mut out = vec![(keys::announce(bench), a), (keys::codes(bench), c)];
        out.extend(growth_msgs.into_iter().map(|g| (keys::growth(bench), g)));
        Ok(Encoded {
            out,
            entry: Entry {
                capture,
                file: String::new(),
                captured_ms,
                rafts: records,
                model: None, // the journal's
            },
            features,
            forgotten,
        })
    }

    /// A capture published before a restart: its growth trackers fed again from the
    /// journal's homographies (no raft or vertex network, no encoder) and it is kept as
    /// it was, with `features` read back, for the queryables.
    fn replay(
        &mut self,
        path: &Path,
        entry: &Entry,
        features: BTreeMap<u8, Array2<f32>>,
    ) -> nqr_core::Result<Vec<u32>> {
        let model = self.state.lock().expect("grower state").model.clone();
        let mut growth_msgs = vec![];
        let tracked: Vec<_> = entry
            .rafts
            .iter()
            .filter_map(|r| Some((r.slot, r.homography?)))
            .collect();
        if !tracked.is_empty() {
            let img = nqr_vision::camera::read_image(path)?;
            for (slot, h) in tracked {
                let h = nalgebra::Matrix3::from_row_slice(&h);
                if let Some(shares) = self.encoding.track_growth(&img, slot, &h, path)? {
                    growth_msgs.push(growth_message(
                        &model,
                        &self.bench,
                        slot,
                        entry.capture,
                        entry.captured_ms,
                        &shares,
                    ));
                }
            }
        }
        let announce = Announce {
            grower: self.bench.clone(),
            capture: entry.capture,
            captured_ms: entry.captured_ms,
            rafts: entry
                .rafts
                .iter()
                .map(|r| RaftInfo {
                    slot: r.slot,
                    score: r.score,
                    centre: r.centre,
                })
                .collect(),
        };
        let mut s = self.state.lock().expect("grower state");
        s.stats.captures_replayed += 1;
        s.stats.last_capture_ms = s.stats.last_capture_ms.max(Some(entry.captured_ms));
        Ok(s.keep(
            Capture {
                announce,
                features,
                growth: growth_msgs,
            },
            self.keep,
        ))
    }
}

impl State {
    /// Keep a capture for the queryables, forgetting the oldest beyond `keep`; the
    /// captures forgotten.
    fn keep(&mut self, c: Capture, keep: usize) -> Vec<u32> {
        self.captures.insert(c.announce.capture, c);
        let mut gone = vec![];
        while self.captures.len() > keep {
            let first = *self.captures.keys().next().expect("non-empty");
            self.captures.remove(&first);
            gone.push(first);
        }
        gone
    }
}

impl Encoding {
    /// The slot's growth tracker fed with this capture's raft; its shares, or None when
    /// the mask was implausible (logged).
    fn track_growth(
        &mut self,
        img: &opencv::core::Mat,
        slot: u8,
        h: &nalgebra::Matrix3<f64>,
        path: &Path,
    ) -> nqr_core::Result<Option<Vec<f32>>> {
        let grid = self.pipeline.grid;
        let raft =
            align::normalize(img, &self.lens, h, &grid, growth::CELL_PX).map_err(named(path))?;
        let plants = match (self.plant_cover, self.plants.as_mut()) {
            (PlantCover::SoilContrast, _) => {
                Some(growth::soil_contrast_mask(&raft, growth::CELL_PX as usize)?)
            }
            (PlantCover::Network, Some(n)) => Some(n.segment(&raft, &grid)?.mask),
            (PlantCover::Network, None) => None,
        };
        let tracker = match self.growth.entry(slot) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => {
                e.insert(GrowthTracker::standard(&grid)?)
            }
        };
        let shares = tracker.add(&raft, plants.as_ref())?;
        if shares.is_none() {
            warn!(
                slot,
                file = %path.display(),
                "growth: implausible mask (lighting change?), capture not counted"
            );
        }
        Ok(shares)
    }
}

/// An error of one image, naming it.
fn named(path: &Path) -> impl Fn(nqr_core::Error) -> nqr_core::Error + '_ {
    move |e| nqr_core::Error::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn growth_message(
    model: &str,
    bench: &str,
    slot: u8,
    capture: u32,
    captured_ms: i64,
    shares: &[f32],
) -> Vec<u8> {
    Message::Growth(protocol::Growth {
        grower: bench.to_string(),
        slot,
        capture,
        captured_ms,
        shares: shares
            .iter()
            .map(|x| (x * 255.0).round().clamp(0.0, 255.0) as u8)
            .collect(),
    })
    .encode(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_growth_query_names_its_captures_or_takes_all() {
        assert_eq!(captures_asked(None), None);
        let got = captures_asked(Some("3, 5,x,7")).unwrap();
        assert_eq!(got.into_iter().collect::<Vec<_>>(), [3, 5, 7]);
        let many: Vec<String> = (0..1000).map(|c| c.to_string()).collect();
        assert_eq!(
            captures_asked(Some(&many.join(","))).unwrap().len(),
            MAX_GROWTH_CAPTURES
        );
    }
}
