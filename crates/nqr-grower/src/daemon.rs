//! The grower daemon: watch the camera directory, align and encode each bench
//! capture, announce it with its first-pass codes, answer seeders' requests for
//! further passes (and for earlier codes, so a late or restarted seeder catches up).
//!
//! Nothing a camera or the network sends can stop it: a capture that cannot be read
//! is logged, counted and skipped; a malformed or foreign request is dropped and
//! counted; a router that goes away is retried (and the latest capture re-announced
//! every `announce_every_s`).

use std::collections::BTreeMap;
use std::future::Future;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;
use ndarray::Array2;
use nqr_core::align;
use nqr_core::camera::Lens;
use nqr_core::encode::Encoder;
use nqr_core::growth::{self, GrowthTracker, PlantNet};
use nqr_core::health::{AlignmentHealth, AlignmentReport, CaptureAlignment};
use nqr_core::models::Manifest;
use nqr_core::pipeline::{Pipeline, Side};
use nqr_core::policy::Dim;
use nqr_core::protocol::{self, Announce, CodeId, Codes, Kind, Message, RaftInfo, keys};
use nqr_core::watch::{DirWatch, modified_ms};
use nqr_core::{link, runtime};
use serde::Serialize;
use tracing::{error, info, warn};

use crate::GrowerConfig;
use crate::journal::Journal;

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
    /// Captures published before a restart, encoded again and not sent.
    pub captures_replayed: u64,
    /// Growth messages made (one per raft and capture), put and kept for catch-up.
    pub growth_published: u64,
    /// Payload bytes put or replied (announcements, codes).
    pub bytes_sent: u64,
    /// How the last captures aligned; `alignment.problem` says when the models do not fit.
    pub alignment: AlignmentReport,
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

/// What a capture's encode owns, locked for the whole capture: the alignment and
/// matching networks, the camera and each slot's growth tracker.
struct Encoding {
    pipeline: Pipeline,
    lens: Lens,
    /// Growth of the raft in each slot over the captures (nqr_core::growth).
    growth: BTreeMap<u8, GrowthTracker>,
    /// Plant pixels for growth (None: models without plants.onnx).
    plants: Option<PlantNet>,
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
    let grid = manifest.grid()?;
    let pipeline = Pipeline::open(rt, &manifest, &grid, Side::Growing, cfg.threads)?;
    let encoding = Arc::new(Mutex::new(Encoding {
        pipeline,
        lens: Lens::new(&cal)?,
        growth: BTreeMap::new(),
        plants: PlantNet::open_if_listed(rt, &manifest, cfg.threads)?,
    }));
    // A second copy of the matching network answers requests while a capture encodes.
    let coder = Arc::new(Mutex::new(Encoder::open(
        rt,
        &manifest,
        Side::Growing.letter(),
        1,
    )?));
    let state = Arc::new(Mutex::new(State {
        model: manifest.model_version.clone(),
        captures: BTreeMap::new(),
        alignment: cfg.alignment.health(),
        stats: Stats {
            pid: std::process::id(),
            ..Default::default()
        },
    }));
    tokio::pin!(shutdown);
    let session = tokio::select! {
        s = link::open_retrying(&cfg.network) => s?,
        _ = &mut shutdown => return Ok(Stats::default()),
    };
    let bench = cfg.bench.clone();
    write_status(&cfg, &state);
    info!(
        bench,
        model = manifest.model_version,
        camera_dir = %cfg.camera_dir.display(),
        "grower started"
    );

    // Requests for further passes and earlier codes.
    let queryable = session
        .declare_queryable(keys::request(&bench))
        .await
        .map_err(|e| anyhow::anyhow!("declaring {}: {e}", keys::request(&bench)))?;
    let serving = {
        let state = state.clone();
        let coder = coder.clone();
        let bench = bench.clone();
        tokio::spawn(async move {
            while let Ok(query) = queryable.recv_async().await {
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
    let answering = serve_kept(&session, keys::announce(&bench), &state, |s, _| {
        s.captures
            .values()
            .map(|c| Message::Announce(c.announce.clone()).encode(&s.model))
            .collect()
    })
    .await?;
    // Growth again, for a seeder that was away or restarted when it was put.
    let growing = serve_kept(&session, keys::growth(&bench), &state, |s, q| {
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
    let mut journal = Journal::open(cfg.state_file.as_deref(), &cfg.camera_dir);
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
                    let replay = journal.capture_of(&name);
                    let capture = replay.unwrap_or_else(|| capture_number(&path, next));
                    next = next.max(capture + 1);
                    let msgs = {
                        let (state, encoding) = (state.clone(), encoding.clone());
                        let (layout, keep, bench, format, publish_growth) =
                            (cfg.bench_layout.clone(), cfg.keep_captures, bench.clone(), cfg.format, cfg.publish_growth);
                        let path = path.clone();
                        tokio::task::spawn_blocking(move || {
                            encode_capture(&encoding, &state, &path, capture, &layout, keep, &bench, format, publish_growth)
                        })
                        .await
                        .context("capture task")?
                    };
                    match msgs {
                        // Published before a restart: encoded again for the trackers and
                        // the requests, sent no more (the queryables still serve it).
                        Ok(_) if replay.is_some() => {
                            state.lock().expect("grower state").stats.captures_replayed += 1;
                        }
                        Ok(out) => {
                            for (key, bytes) in out {
                                put(&session, &key, bytes, &state).await;
                            }
                            journal.record(&name, capture);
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
    serving.abort();
    answering.abort();
    growing.abort();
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
    replies: fn(&State, &zenoh::query::Query) -> Vec<Vec<u8>>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let queryable = session
        .declare_queryable(&key)
        .await
        .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
    let state = state.clone();
    Ok(tokio::spawn(async move {
        while let Ok(query) = queryable.recv_async().await {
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
        nqr_core::logging::write_status(path, &stats);
    }
}

async fn put(session: &zenoh::Session, key: &str, bytes: Vec<u8>, state: &Arc<Mutex<State>>) {
    let n = bytes.len() as u64;
    match session.put(key, bytes).await {
        Ok(()) => state.lock().expect("grower state").stats.bytes_sent += n,
        Err(e) => warn!("put {key}: {e}"),
    }
}

/// Align and encode one capture; the announcement and first-pass codes to send.
#[allow(clippy::too_many_arguments)]
fn encode_capture(
    encoding: &Mutex<Encoding>,
    state: &Mutex<State>,
    path: &Path,
    capture: u32,
    layout: &crate::config::BenchLayout,
    keep: usize,
    bench: &str,
    format: nqr_core::quant::Quant,
    publish_growth: bool,
) -> nqr_core::Result<Vec<(String, Vec<u8>)>> {
    let model = state.lock().expect("grower state").model.clone();
    let mut guard = encoding.lock().expect("grower encoding");
    let s = &mut *guard;
    let img = nqr_core::camera::read_image(path)?;
    let named = |e: nqr_core::Error| nqr_core::Error::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let (rafts, times) = s.pipeline.process(&img, &mut s.lens).map_err(named)?;
    let captured_ms = modified_ms(path);
    let mut growth_msgs = vec![];
    let (mut rejected, mut growth_rejected) = (0u64, 0u64);
    let mut infos = vec![];
    let mut features = BTreeMap::new();
    let mut codes = vec![];
    for r in &rafts {
        if !r.accepted() {
            rejected += 1;
            info!(capture, reason = r.fit.reason, "raft rejected");
            continue;
        }
        let c = crate::config::raft_centre(&r.fit);
        let slot = layout.slot(c, s.lens.width, s.lens.height);
        if features.contains_key(&slot) {
            warn!(
                capture,
                slot, "two rafts in one slot: keeping the first (check bench_layout)"
            );
            continue;
        }
        infos.push(RaftInfo {
            slot,
            score: r.fit.score as f32,
            centre: [c[0] as f32, c[1] as f32],
        });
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
        // Growth of this slot's raft, capture after capture.
        if let Some(h) = r.fit.homography.as_ref().filter(|_| publish_growth) {
            let grid = s.pipeline.grid;
            let raft = align::normalize(&img, &s.lens, h, &grid, growth::CELL_PX).map_err(named)?;
            let plants = match s.plants.as_mut() {
                Some(n) => Some(n.segment(&raft, &grid)?),
                None => None,
            };
            let tracker = match s.growth.entry(slot) {
                std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                std::collections::btree_map::Entry::Vacant(e) => {
                    e.insert(GrowthTracker::standard(&grid)?)
                }
            };
            match tracker.add(&raft, plants.as_ref().map(|p| &p.mask))? {
                Some(shares) => growth_msgs.push(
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
                    .encode(&model),
                ),
                None => {
                    growth_rejected += 1;
                    warn!(
                        capture,
                        slot, "growth: implausible mask (lighting change?), capture not counted"
                    );
                }
            }
        }
    }
    drop(guard); // the networks are free: what follows is bookkeeping
    let mut guard = state.lock().expect("grower state");
    let s = &mut *guard;
    s.stats.captures += 1;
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
        format,
        codes,
    })
    .encode(&model);
    s.captures.insert(
        capture,
        Capture {
            announce,
            features,
            growth: growth_msgs.clone(),
        },
    );
    while s.captures.len() > keep {
        let first = *s.captures.keys().next().expect("non-empty");
        s.captures.remove(&first);
    }
    let mut out = vec![(keys::announce(bench), a), (keys::codes(bench), c)];
    out.extend(growth_msgs.into_iter().map(|g| (keys::growth(bench), g)));
    Ok(out)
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
