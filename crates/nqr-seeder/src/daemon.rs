//! The seeder daemon: encode its own seeding captures, hear of grow rafts over
//! Zenoh, run the transmission policy per seeding raft (asking growers for further
//! passes only where a decision is still open), decide, persist and publish.
//!
//! One task owns all state and ticks every 100 ms; network input arrives through a
//! channel (subscribers, replies), so no lock is held across the network and nothing
//! a peer sends can stop the loop: malformed or foreign payloads are dropped and
//! counted, growers that vanish time out of a pass. Seeding images go through the
//! networks on a thread of their own, one at a time, and come back on the same channel.

use std::collections::{BTreeSet, HashMap, HashSet, VecDeque};
use std::future::Future;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ndarray::Array2;
use nqr_core::camera::Lens;
use nqr_core::encode::Encoder;
use nqr_core::ensemble::l2;
use nqr_core::health::{AlignmentHealth, AlignmentReport, CaptureAlignment};
use nqr_core::models::Manifest;
use nqr_core::pipeline::{Pipeline, Side};
use nqr_core::policy::{Action, Decision as PolicyDecision, Dim, QueryPolicy};
use nqr_core::protocol::{self, CodeId, Message, Request, keys};
use nqr_core::watch::{DirWatch, modified_ms};
use nqr_core::{link, runtime};
use serde::Serialize;
use tokio::sync::mpsc;
use tracing::{error, info, warn};
use zenoh::query::ConsolidationMode;

use crate::SeederConfig;
use crate::store::{CandidateRow, DecisionRow, SeedingRow, Store};

const DAY_MS: f64 = 86_400_000.0;
/// Growth normally comes with its announcement; missing after this long, it is asked
/// for, then again after 3 and 9 times as long (a grower that publishes no growth is
/// asked three times per capture, then left alone).
const GROWTH_GRACE: Duration = Duration::from_secs(10);
const GROWTH_ASKS: u8 = 3;
/// Captures awaiting growth, at most (beyond, the ones given up on are forgotten first).
const MAX_GROWTH_WANTED: usize = 100_000;

/// What the daemon did; also written to `status_file`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Stats {
    /// The process writing the status (a restarted seeder has a new one).
    pub pid: u32,
    pub seeding_images: u64,
    pub bad_images: u64,
    pub queries: u64,
    pub decisions: u64,
    pub matched: u64,
    pub open: u64,
    pub candidates: u64,
    pub messages: u64,
    pub bad_messages: u64,
    /// Messages dropped, by reason (`protocol::WireError::reason`, `key` for a payload
    /// under another robot's key, `grid` for growth of another grid).
    pub dropped: std::collections::BTreeMap<String, u64>,
    /// Payload bytes received (announcements, codes).
    pub bytes_received: u64,
    pub codes_received: u64,
    /// Codes dropped as of no use (an unknown or matched grow raft, another capture).
    pub codes_unused: u64,
    /// Growth messages (one per grow raft and capture).
    pub growth_received: u64,
    pub requests_sent: u64,
    /// Growth asked of growers again (captures announced whose growth was not heard).
    pub growth_asked: u64,
    /// Captures whose growth never came after every ask.
    pub growth_missing: u64,
    pub bytes_sent: u64,
    pub timeouts: u64,
    /// The last failed database write, while decisions wait for the database (None: healthy).
    pub database_error: Option<String>,
    /// How the last seeding images aligned; `alignment.problem` says when the models do not fit.
    pub alignment: AlignmentReport,
}

/// A grow raft: a grower's slot, at its earliest capture heard of.
type Cand = (String, u8);

struct Round {
    policy: QueryPolicy,
    cands: Vec<Cand>,
    pass: u32,
    dim: Dim,
    awaiting: BTreeSet<usize>,
    deadline: Instant,
}

impl Round {
    /// Wait for the pass a Request asks for; a final action (decide, no match) is returned.
    fn follow(&mut self, action: Action, timeout: Duration) -> Option<Action> {
        match action {
            Action::Request {
                pass,
                dim,
                candidates,
            } => {
                self.pass = pass;
                self.dim = dim;
                self.awaiting = candidates.into_iter().collect();
                self.deadline = Instant::now() + timeout;
                None
            }
            other => Some(other),
        }
    }
}

struct GrowthWant {
    slots: Vec<u8>,
    next_ask: Instant,
    asked: u8,
}

struct Query {
    raft: String,
    seeded_ms: i64,
    features: [Array2<f32>; 2],
    codes: HashMap<(u32, Dim), [Vec<f32>; 2]>,
    round: Option<Round>,
    /// Candidates in the window when the last round ended without a match.
    tried_with: Option<usize>,
    decided: bool,
}

enum Incoming {
    /// A sample's key expression and payload.
    Payload(String, Vec<u8>),
    RequestDone(String),
    /// A seeding image, through the pipeline on the encoding thread.
    Encoded(PathBuf, Result<Encoded, String>),
}

/// What the encoding thread made of a seeding image.
struct Encoded {
    seen: CaptureAlignment,
    /// The first raft whose grid was fitted: both readings' cell features, its fit score.
    raft: Option<([Array2<f32>; 2], f64)>,
}

/// Align and encode one seeding image (on the encoding thread, never the event loop).
fn encode_seeding(
    pipeline: &mut Pipeline,
    lens: &mut Lens,
    path: &Path,
) -> Result<Encoded, String> {
    let (rafts, _) = pipeline
        .process_file(path, lens)
        .map_err(|e| e.to_string())?;
    let seen = CaptureAlignment::from_scores(
        &rafts
            .iter()
            .map(|r| r.accepted().then_some(r.fit.score))
            .collect::<Vec<_>>(),
    );
    let raft = match rafts.into_iter().find(|r| r.accepted()) {
        Some(r) => {
            let score = r.fit.score;
            let two: [Array2<f32>; 2] = r.features.try_into().map_err(|_| {
                format!(
                    "{}: expected two readings of the seeding raft",
                    path.display()
                )
            })?;
            Some((two, score))
        }
        None => None,
    };
    Ok(Encoded { seen, raft })
}

impl Incoming {
    fn of(sample: &zenoh::sample::Sample) -> Self {
        Incoming::Payload(
            sample.key_expr().as_str().to_string(),
            sample.payload().to_bytes().to_vec(),
        )
    }
}

/// A grower may speak only under its own keys: a payload naming another grower than
/// its key does is somebody pretending.
fn key_fits(key: &str, msg: &Message) -> bool {
    match msg {
        Message::Announce(a) => key == keys::announce(&a.grower),
        // First-pass codes are put; further passes are replies under the request key.
        Message::Codes(c) => key == keys::codes(&c.grower) || key == keys::request(&c.grower),
        Message::Growth(g) => key == keys::growth(&g.grower),
        Message::Decision(_) | Message::Request(_) => false,
    }
}

struct Seeder {
    cfg: SeederConfig,
    model: String,
    store: Store,
    /// The matching network's copy that computes the seeding rafts' codes per pass (the
    /// pipeline itself lives on the encoding thread).
    encoder: Encoder,
    grid: nqr_core::RaftGrid,
    queries: Vec<Query>,
    candidates: HashMap<Cand, CandidateRow>,
    codes: HashMap<(Cand, u32, u16, u16), Vec<f32>>,
    last_change: Instant,
    in_flight: HashMap<String, Instant>,
    /// Grow rafts matched to one of this seeder's rafts: a grow raft has one origin.
    claimed: HashSet<Cand>,
    /// Captures announced whose growth the database lacks: (grower, capture) -> want.
    growth_wanted: std::collections::BTreeMap<(String, u32), GrowthWant>,
    /// Decisions to publish (also in the database's outbox until sent).
    outbox: Vec<(String, Vec<u8>)>,
    /// After a failed database write no decision is made until then.
    db_retry_at: Option<Instant>,
    alignment: AlignmentHealth,
    stats: Stats,
}

/// Run until `shutdown` completes; returns what was done.
pub async fn run(cfg: SeederConfig, shutdown: impl Future<Output = ()>) -> anyhow::Result<Stats> {
    let cal = nqr_core::dataset::CameraCalibration::load(&cfg.calibration)?;
    let rt = runtime::init(cfg.onnxruntime.as_deref())?;
    let manifest = Manifest::load(&cfg.models)?;
    let grid = manifest.grid()?;
    let mut pipeline = Pipeline::open(rt, &manifest, &grid, Side::Seeding, cfg.threads)?;
    let mut lens = Lens::new(&cal)?;
    let encoder = Encoder::open(rt, &manifest, Side::Seeding.letter(), 1)?;
    let store = Store::open(&cfg.database, &manifest.model_version)?;
    let mut s = Seeder {
        model: manifest.model_version.clone(),
        encoder,
        grid,
        store,
        queries: vec![],
        candidates: HashMap::new(),
        codes: HashMap::new(),
        last_change: Instant::now(),
        in_flight: HashMap::new(),
        claimed: HashSet::new(),
        outbox: vec![],
        growth_wanted: Default::default(),
        db_retry_at: None,
        alignment: cfg.alignment.health(),
        stats: Stats {
            pid: std::process::id(),
            ..Default::default()
        },
        cfg,
    };
    let mut watch = DirWatch::new(&s.cfg.camera_dir);
    s.reload(&mut watch)?;

    tokio::pin!(shutdown);
    let session = tokio::select! {
        r = link::open_retrying(&s.cfg.network) => r?,
        _ = &mut shutdown => return Ok(s.stats),
    };
    let (tx, mut rx) = mpsc::channel::<Incoming>(4096);
    // Seeding images are encoded on their own thread, one at a time, so payloads,
    // requests and the status are served while a raft goes through the networks.
    let (jobs, job_rx) = std::sync::mpsc::channel::<PathBuf>();
    let encoding_thread = {
        let tx = tx.clone();
        std::thread::spawn(move || {
            while let Ok(path) = job_rx.recv() {
                let r = encode_seeding(&mut pipeline, &mut lens, &path);
                if tx.blocking_send(Incoming::Encoded(path, r)).is_err() {
                    break;
                }
            }
        })
    };
    let mut encoding = false;
    let mut tasks = vec![];
    for key in [keys::ALL_ANNOUNCE, keys::ALL_CODES, keys::ALL_GROWTH] {
        let sub = session
            .declare_subscriber(key)
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
        let tx = tx.clone();
        tasks.push(tokio::spawn(async move {
            while let Ok(sample) = sub.recv_async().await {
                if tx.send(Incoming::of(&sample)).await.is_err() {
                    break;
                }
            }
        }));
    }
    // Decisions stay queryable.
    let decisions_q = session
        .declare_queryable(format!("{}/decision/{}/**", protocol::PREFIX, s.cfg.seeder))
        .await
        .map_err(|e| anyhow::anyhow!("declaring the decision queryable: {e}"))?;
    // Its own connection, opened once, read off the event loop (WAL: it sees every commit).
    let reader = std::sync::Arc::new(std::sync::Mutex::new(Store::open(
        &s.cfg.database,
        &s.model,
    )?));
    let (seeder_name, model) = (s.cfg.seeder.clone(), s.model.clone());
    tasks.push(tokio::spawn(async move {
        while let Ok(query) = decisions_q.recv_async().await {
            let reader = reader.clone();
            let rows = tokio::task::spawn_blocking(move || {
                let st = reader.lock().expect("decision reader");
                st.decisions().map_err(|e| warn!("database: {e}")).ok()
            })
            .await
            .ok()
            .flatten();
            for d in rows.unwrap_or_default() {
                let msg = decision_message(&seeder_name, &d, 0);
                let key = keys::decision(&seeder_name, &d.raft);
                let _ = query.reply(key, msg.encode(&model)).await;
            }
        }
    }));
    catch_up(&session, &tx);
    info!(
        seeder = s.cfg.seeder,
        model = s.model,
        queries = s.queries.len(),
        "seeder started"
    );

    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut poll = tokio::time::interval(Duration::from_millis(s.cfg.poll_ms));
    let mut status = tokio::time::interval(Duration::from_secs(1));
    let mut catchup = tokio::time::interval(Duration::from_secs(30));
    catchup.tick().await;
    let mut backlog: VecDeque<PathBuf> = VecDeque::new();
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            Some(msg) = rx.recv() => match msg {
                Incoming::Payload(key, b) => s.on_payload(&key, &b),
                Incoming::RequestDone(g) => { s.in_flight.remove(&g); }
                Incoming::Encoded(path, r) => { encoding = false; s.on_seeding_encoded(&path, r); }
            },
            _ = poll.tick() => {
                match watch.poll() {
                    Ok(files) => backlog.extend(files),
                    Err(e) => warn!("{e}"),
                }
            }
            // One seeding image at a time to the encoding thread; the loop goes on
            // serving payloads and the status meanwhile.
            _ = std::future::ready(()), if !backlog.is_empty() && !encoding => {
                if let Some(f) = backlog.pop_front() {
                    encoding = jobs.send(f).is_ok();
                }
            }
            _ = tick.tick() => {
                for (grower, req) in s.step() {
                    let bytes = Message::Request(req).encode(&s.model);
                    s.stats.bytes_sent += bytes.len() as u64;
                    s.stats.requests_sent += 1;
                    send_request(&session, &tx, grower, bytes, s.cfg.policy.request_timeout_ms);
                }
                for (grower, captures) in s.growth_due() {
                    s.stats.growth_asked += 1;
                    ask_growth(&session, &tx, &grower, &captures, s.cfg.policy.request_timeout_ms);
                }
                for (key, bytes) in std::mem::take(&mut s.outbox) {
                    match session.put(&key, bytes.clone()).await {
                        Ok(()) => {
                            s.stats.bytes_sent += bytes.len() as u64;
                            if let Err(e) = s.store.sent(&key, &bytes) {
                                warn!("database: {e} (the decision will be published again)");
                            }
                        }
                        Err(e) => {
                            warn!("put {key}: {e}; retried");
                            s.outbox.push((key, bytes));
                        }
                    }
                }
            }
            _ = status.tick() => s.write_status(),
            _ = catchup.tick() => catch_up(&session, &tx),
        }
    }
    info!("seeder stopping");
    // An image still being encoded is not in the database: the next start finds it again.
    drop(jobs);
    drop(rx);
    let _ = tokio::task::spawn_blocking(move || encoding_thread.join()).await;
    s.write_status();
    for t in tasks {
        t.abort();
    }
    if let Err(e) = session.close().await {
        warn!("closing the session: {e}");
    }
    info!(stats = ?s.stats, "seeder stopped");
    Ok(s.stats)
}

/// Ask every grower for its announcements (a seeder that starts late, or after a restart).
fn catch_up(session: &zenoh::Session, tx: &mpsc::Sender<Incoming>) {
    let (session, tx) = (session.clone(), tx.clone());
    tokio::spawn(async move {
        let Ok(replies) = session
            .get(keys::ALL_ANNOUNCE)
            .consolidation(ConsolidationMode::None) // every capture, not the latest per key
            .timeout(Duration::from_secs(3))
            .await
        else {
            return;
        };
        forward(replies, &tx).await;
    });
}

fn send_request(
    session: &zenoh::Session,
    tx: &mpsc::Sender<Incoming>,
    grower: String,
    bytes: Vec<u8>,
    timeout_ms: u64,
) {
    let (session, tx) = (session.clone(), tx.clone());
    tokio::spawn(async move {
        let key = keys::request(&grower);
        match session
            .get(&key)
            .payload(bytes)
            .timeout(Duration::from_millis(timeout_ms))
            .await
        {
            Ok(replies) => forward(replies, &tx).await,
            Err(e) => warn!("request to {grower}: {e}"),
        }
        let _ = tx.send(Incoming::RequestDone(grower)).await;
    });
}

/// Every reply's sample into the loop's channel, as a payload.
async fn forward(
    replies: zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
    tx: &mpsc::Sender<Incoming>,
) {
    while let Ok(r) = replies.recv_async().await {
        if let Ok(sample) = r.result() {
            let _ = tx.send(Incoming::of(sample)).await;
        }
    }
}

/// Ask a grower for the growth of some of its captures; replies come in as payloads.
fn ask_growth(
    session: &zenoh::Session,
    tx: &mpsc::Sender<Incoming>,
    grower: &str,
    captures: &[u32],
    timeout_ms: u64,
) {
    let list: Vec<String> = captures.iter().map(u32::to_string).collect();
    let selector = format!("{}?captures={}", keys::growth(grower), list.join(","));
    let (session, tx) = (session.clone(), tx.clone());
    tokio::spawn(async move {
        match session
            .get(&selector)
            .consolidation(ConsolidationMode::None) // one reply per raft and capture, same key
            .timeout(Duration::from_millis(timeout_ms))
            .await
        {
            Ok(replies) => forward(replies, &tx).await,
            Err(e) => warn!("asking {selector}: {e}"),
        }
    });
}

fn decision_message(seeder: &str, d: &DecisionRow, seeded_ms: i64) -> Message {
    Message::Decision(protocol::Decision {
        seeder: seeder.to_string(),
        raft: d.raft.clone(),
        seeded_ms,
        decided_ms: d.decided_ms,
        matched: d
            .matched
            .as_ref()
            .map(|(g, slot, capture, turned)| protocol::Match {
                grower: g.clone(),
                slot: *slot,
                capture: *capture,
                turned: *turned,
                distance: d.distance,
                margin: d.margin,
                passes: d.passes as u16,
            }),
    })
}

fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

impl Seeder {
    /// State from the database: seeding rafts, decisions, grow rafts and their codes.
    fn reload(&mut self, watch: &mut DirWatch) -> anyhow::Result<()> {
        let rows = self.store.decisions()?;
        let decided: HashSet<String> = rows.iter().map(|d| d.raft.clone()).collect();
        // A grow raft keeps its one origin across restarts.
        self.claimed = rows
            .iter()
            .filter_map(|d| d.matched.as_ref().map(|(g, slot, _, _)| (g.clone(), *slot)))
            .collect();
        // Decisions stored but not published before a stop or crash.
        self.outbox = self.store.outbox()?;
        let unmatched: HashSet<String> = rows
            .iter()
            .filter(|d| d.matched.is_none())
            .map(|d| d.raft.clone())
            .collect();
        for row in self.store.seeding()? {
            watch.mark_taken(&self.cfg.camera_dir.join(&row.image));
            self.stats.seeding_images += 1;
            if let Some(features) = row.features {
                let decided = decided.contains(&row.raft);
                // A "no match" is tried again with whatever grow rafts are heard of now.
                let tried_with = unmatched.contains(&row.raft).then_some(usize::MAX);
                self.queries.push(Query {
                    raft: row.raft,
                    seeded_ms: row.seeded_ms,
                    features,
                    codes: HashMap::new(),
                    round: None,
                    tried_with,
                    decided,
                });
            }
        }
        for c in self.store.candidates()? {
            self.candidates.insert((c.grower.clone(), c.slot), c);
        }
        for (g, id, code) in self.store.codes()? {
            let cand = (g, id.slot);
            // Codes of grow rafts matched before the stop are of no more use.
            if self.claimed.contains(&cand) {
                continue;
            }
            self.codes
                .insert((cand, id.capture, id.pass, id.floats), code);
        }
        self.refresh_counts();
        if !self.queries.is_empty() {
            info!(
                queries = self.queries.len(),
                decided = decided.len(),
                candidates = self.candidates.len(),
                "resumed from the database"
            );
        }
        Ok(())
    }

    fn refresh_counts(&mut self) {
        self.stats.queries = self.queries.len() as u64;
        self.stats.open = self.queries.iter().filter(|q| !q.decided).count() as u64;
        self.stats.candidates = self.candidates.len() as u64;
        if let Ok((all, matched)) = self.store.decision_counts() {
            self.stats.decisions = all;
            self.stats.matched = matched;
        }
    }

    fn on_seeding_encoded(&mut self, path: &Path, encoded: Result<Encoded, String>) {
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("raft");
        let raft = format!("{}/{stem}", self.cfg.seeder);
        let image = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        let seeded_ms = modified_ms(path);
        self.stats.seeding_images += 1;
        let features = match encoded {
            Ok(Encoded { seen, raft: found }) => {
                self.note_alignment(seen);
                match found {
                    Some((features, score)) => {
                        info!(raft, score = format!("{score:.2}"), "seeding raft encoded");
                        Some(features)
                    }
                    None => {
                        warn!(raft, file = %path.display(), "no raft could be aligned in the seeding image");
                        None
                    }
                }
            }
            Err(e) => {
                self.stats.bad_images += 1;
                warn!("skipped seeding image: {e}");
                return;
            }
        };
        let row = SeedingRow {
            raft: raft.clone(),
            image,
            seeded_ms,
            features: features.clone(),
        };
        if let Err(e) = self.store.add_seeding(&row) {
            warn!(raft, "database: {e}");
        }
        if let Some(features) = features {
            self.queries.push(Query {
                raft,
                seeded_ms,
                features,
                codes: HashMap::new(),
                round: None,
                tried_with: None,
                decided: false,
            });
        }
        self.refresh_counts();
    }

    fn drop_message(&mut self, reason: &str, why: &dyn std::fmt::Display) {
        self.stats.bad_messages += 1;
        *self.stats.dropped.entry(reason.to_string()).or_default() += 1;
        warn!("dropped a message: {why}");
    }

    fn on_payload(&mut self, key: &str, bytes: &[u8]) {
        self.stats.messages += 1;
        self.stats.bytes_received += bytes.len() as u64;
        let msg = match protocol::decode(bytes, &self.model) {
            Ok(m) if !key_fits(key, &m) => {
                let e = format!("a {:?} message under {key} names another robot", m.kind());
                return self.drop_message("key", &e);
            }
            Ok(Message::Growth(g)) => match g.check_grid(self.grid.cell_count()) {
                Ok(()) => Ok(Message::Growth(g)),
                Err(e) => return self.drop_message(e.reason(), &e),
            },
            other => other,
        };
        match msg {
            Ok(Message::Announce(a)) => {
                for r in &a.rafts {
                    let c = CandidateRow {
                        grower: a.grower.clone(),
                        slot: r.slot,
                        capture: a.capture,
                        captured_ms: a.captured_ms,
                        score: r.score,
                    };
                    let key = (a.grower.clone(), r.slot);
                    let newer = self
                        .candidates
                        .get(&key)
                        .is_none_or(|old| c.capture < old.capture);
                    if newer {
                        if let Err(e) = self.store.add_candidate(&c) {
                            warn!("database: {e}");
                        }
                        self.candidates.insert(key, c);
                        self.last_change = Instant::now();
                    }
                }
                self.stats.candidates = self.candidates.len() as u64;
                self.want_growth(&a);
            }
            Ok(Message::Codes(c)) => {
                let passes = self.cfg.policy.passes_16 + self.cfg.policy.passes_128;
                for (id, code) in c.codes {
                    if id.floats as usize != code.len() {
                        continue;
                    }
                    // Only codes a round can use are kept: of a grow raft heard of, not yet
                    // matched, at the capture it is matched by, within the passes run. So
                    // no peer can grow the seeder's memory with codes nobody asked for.
                    let cand = (c.grower.clone(), id.slot);
                    let useful = self
                        .candidates
                        .get(&cand)
                        .is_some_and(|k| k.capture == id.capture)
                        && !self.claimed.contains(&cand)
                        && u32::from(id.pass) < passes;
                    if !useful {
                        self.stats.codes_unused += 1;
                        continue;
                    }
                    self.stats.codes_received += 1;
                    if let Err(e) = self.store.add_code(&c.grower, &id, &code) {
                        warn!("database: {e}");
                    }
                    self.codes.insert(
                        ((c.grower.clone(), id.slot), id.capture, id.pass, id.floats),
                        code,
                    );
                }
            }
            Ok(Message::Growth(g)) => {
                self.stats.growth_received += 1;
                if let Err(e) = self.store.add_growth(&g) {
                    warn!("database: {e}");
                }
            }
            Ok(Message::Decision(_) | Message::Request(_)) => {}
            Err(e) => self.drop_message(e.reason(), &e),
        }
    }

    /// Note a capture whose growth should be in the database soon.
    fn want_growth(&mut self, a: &protocol::Announce) {
        let key = (a.grower.clone(), a.capture);
        if a.rafts.is_empty() || self.growth_wanted.contains_key(&key) {
            return;
        }
        if self.growth_wanted.len() >= MAX_GROWTH_WANTED {
            self.growth_wanted.retain(|_, w| w.asked <= GROWTH_ASKS);
            if self.growth_wanted.len() >= MAX_GROWTH_WANTED {
                return;
            }
        }
        self.growth_wanted.insert(
            key,
            GrowthWant {
                slots: a.rafts.iter().map(|r| r.slot).collect(),
                next_ask: Instant::now() + GROWTH_GRACE,
                asked: 0,
            },
        );
    }

    /// Captures whose growth is due to be asked for again, by grower; complete ones
    /// are forgotten.
    fn growth_due(&mut self) -> Vec<(String, Vec<u32>)> {
        let now = Instant::now();
        let mut due: std::collections::BTreeMap<String, Vec<u32>> = Default::default();
        let mut done = vec![];
        for ((g, c), w) in self
            .growth_wanted
            .iter_mut()
            .filter(|(_, w)| w.asked <= GROWTH_ASKS && w.next_ask <= now)
        {
            match self.store.growth_slots(g, *c) {
                Ok(have) if w.slots.iter().all(|s| have.contains(s)) => {
                    done.push((g.clone(), *c));
                    continue;
                }
                Ok(_) => {}
                Err(e) => {
                    warn!("database: {e}");
                    continue;
                }
            }
            w.asked += 1;
            if w.asked > GROWTH_ASKS {
                self.stats.growth_missing += 1; // asked enough: kept only so it is not asked again
                continue;
            }
            w.next_ask = now + GROWTH_GRACE * 3u32.pow(u32::from(w.asked));
            due.entry(g.clone()).or_default().push(*c);
        }
        for k in done {
            self.growth_wanted.remove(&k);
        }
        due.into_iter().collect()
    }

    fn in_window(&self, q: &Query, c: &CandidateRow) -> bool {
        let days = c.captured_ms.saturating_sub(q.seeded_ms) as f64 / DAY_MS;
        let [lo, hi] = self.cfg.policy.germination_days;
        (lo..=hi).contains(&days)
    }

    /// One tick: start rounds, feed them the codes that arrived, time them out, decide.
    /// Returns the requests to send, one per grower.
    fn step(&mut self) -> Vec<(String, Request)> {
        if self.db_retry_at.is_some_and(|t| Instant::now() < t) {
            return vec![]; // decisions wait for a database that can store them
        }
        let settled = self.last_change.elapsed().as_secs_f64() >= self.cfg.policy.settle_s;
        let cfg = self.cfg.policy.core();
        let mut needs: HashMap<String, BTreeSet<CodeId>> = HashMap::new();
        let mut done: Vec<(usize, Action)> = vec![];
        for qi in 0..self.queries.len() {
            if self.queries[qi].decided {
                let q = &self.queries[qi];
                let Some(tried) = q.tried_with else { continue };
                let now_in = self
                    .candidates
                    .values()
                    .filter(|c| self.in_window(q, c))
                    .count();
                if !settled || now_in == tried {
                    continue;
                }
                self.queries[qi].decided = false; // a "no match" meets new grow rafts
            }
            if self.queries[qi].round.is_none() {
                if !settled {
                    continue;
                }
                let q = &self.queries[qi];
                let mut cands: Vec<Cand> = self
                    .candidates
                    .iter()
                    .filter(|(k, c)| self.in_window(q, c) && !self.claimed.contains(*k))
                    .map(|(k, _)| k.clone())
                    .collect();
                if cands.is_empty() || q.tried_with == Some(cands.len()) {
                    continue;
                }
                cands.sort();
                let (policy, first) = QueryPolicy::start(cfg, cands.len());
                let q = &mut self.queries[qi];
                q.round = Some(Round {
                    policy,
                    cands,
                    pass: 0,
                    dim: Dim::F16,
                    awaiting: BTreeSet::new(),
                    deadline: Instant::now(),
                });
                if let Some(a) = self.apply(qi, first) {
                    done.push((qi, a));
                    continue;
                }
            }
            // Feed codes that are here; time out the pass; collect what is missing.
            while let Some(action) = self.feed(qi) {
                if let Some(a) = self.apply(qi, action) {
                    done.push((qi, a));
                    break;
                }
            }
            let Some(round) = &self.queries[qi].round else {
                continue;
            };
            if round.awaiting.is_empty() {
                continue;
            }
            if Instant::now() > round.deadline {
                self.stats.timeouts += 1;
                let action = self.queries[qi].round.as_mut().and_then(|r| {
                    r.awaiting.clear();
                    r.policy.on_timeout()
                });
                if let Some(a) = action.and_then(|a| self.apply(qi, a)) {
                    done.push((qi, a));
                }
                continue;
            }
            for &i in &round.awaiting {
                let (g, slot) = &round.cands[i];
                let Some(c) = self.candidates.get(&(g.clone(), *slot)) else {
                    continue;
                };
                needs.entry(g.clone()).or_default().insert(CodeId {
                    slot: *slot,
                    capture: c.capture,
                    pass: round.pass as u16,
                    floats: round.dim.floats() as u16,
                });
            }
        }
        while let Some((qi, action)) = done.pop() {
            if let Some(taken) = self.finish(qi, action) {
                // Other open rounds lose that grow raft; some may decide because of it.
                for (oi, q) in self.queries.iter_mut().enumerate() {
                    let Some(r) = q.round.as_mut() else { continue };
                    let Some(i) = r.cands.iter().position(|c| *c == taken) else {
                        continue;
                    };
                    r.awaiting.remove(&i);
                    let timeout = Duration::from_millis(self.cfg.policy.request_timeout_ms);
                    if let Some(end) = r.policy.exclude(i).and_then(|a| r.follow(a, timeout)) {
                        done.push((oi, end));
                    }
                }
            }
        }
        let now = Instant::now();
        let timeout = Duration::from_millis(self.cfg.policy.request_timeout_ms);
        self.in_flight
            .retain(|_, t| now.duration_since(*t) < timeout * 2);
        let mut out = vec![];
        for (grower, wanted) in needs {
            if self.in_flight.contains_key(&grower) {
                continue;
            }
            self.in_flight.insert(grower.clone(), now);
            out.push((
                grower.clone(),
                Request {
                    seeder: self.cfg.seeder.clone(),
                    grower,
                    format: self.cfg.format,
                    // More would be refused; the rest is asked on a later tick.
                    wanted: wanted.into_iter().take(protocol::MAX_CODES).collect(),
                },
            ));
        }
        out
    }

    /// Give the round every awaited code that has arrived; the policy's next action, if any.
    fn feed(&mut self, qi: usize) -> Option<Action> {
        let q = &mut self.queries[qi];
        let r = q.round.as_mut()?;
        let (pass, dim) = (r.pass, r.dim);
        let ready: Vec<(usize, Vec<f32>)> = r
            .awaiting
            .iter()
            .filter_map(|&i| {
                let key = r.cands[i].clone();
                let c = self.candidates.get(&key)?;
                let code = self
                    .codes
                    .get(&(key, c.capture, pass as u16, dim.floats() as u16))?;
                Some((i, code.clone()))
            })
            .collect();
        if ready.is_empty() {
            return None;
        }
        if !q.codes.contains_key(&(pass, dim)) {
            let codes = [0, 1].map(|k| self.encoder.code(&q.features[k], pass, dim));
            match codes {
                [Ok(a), Ok(b)] => {
                    q.codes.insert((pass, dim), [a, b]);
                }
                _ => {
                    warn!(raft = q.raft, pass, "cannot encode the seeding raft");
                    return None;
                }
            }
        }
        let s = &q.codes[&(pass, dim)];
        let mut next = None;
        for (i, g) in ready {
            r.awaiting.remove(&i);
            let d = [l2(&s[0], &g), l2(&s[1], &g)];
            if let Some(a) = r.policy.on_codes(i, pass, d) {
                next = Some(a);
            }
        }
        if next.is_some() {
            r.awaiting.clear();
        }
        next
    }

    /// Act on a policy action; a final action (decide, no match) is returned.
    fn apply(&mut self, qi: usize, action: Action) -> Option<Action> {
        let timeout = Duration::from_millis(self.cfg.policy.request_timeout_ms);
        self.queries[qi].round.as_mut()?.follow(action, timeout)
    }

    /// Record a round's end; the grow raft it took, if it matched one.
    fn finish(&mut self, qi: usize, action: Action) -> Option<Cand> {
        let round = self.queries[qi].round.take()?;
        let (n_in_window, cands) = (round.cands.len(), round.cands);
        let ranking: Vec<(String, u8, f32)> = round
            .policy
            .distances()
            .ranking()
            .into_iter()
            .filter(|(c, _)| !self.claimed.contains(&cands[*c])) // as the policy ranked them
            .take(5)
            .map(|(c, d)| (cands[c].0.clone(), cands[c].1, d))
            .collect();
        let q = &mut self.queries[qi];
        let row = match action {
            Action::Decide(PolicyDecision {
                candidate,
                turned,
                distance,
                margin,
                passes,
            }) => {
                let (g, slot) = cands[candidate].clone();
                let capture = self
                    .candidates
                    .get(&(g.clone(), slot))
                    .map_or(0, |c| c.capture);
                info!(
                    raft = q.raft,
                    grower = g,
                    slot,
                    distance = format!("{distance:.3}"),
                    margin = format!("{margin:.3}"),
                    passes,
                    candidates = n_in_window,
                    "decided: seeding raft {} is {g} slot {slot}",
                    q.raft
                );
                DecisionRow {
                    raft: q.raft.clone(),
                    matched: Some((g, slot, capture, turned)),
                    distance,
                    margin,
                    passes,
                    reason: String::new(),
                    decided_ms: now_ms(),
                    ranking,
                }
            }
            Action::NoMatch { reason } => {
                info!(
                    raft = q.raft,
                    reason, "no match; retried when other grow rafts appear"
                );
                DecisionRow {
                    raft: q.raft.clone(),
                    matched: None,
                    distance: ranking.first().map_or(f32::NAN, |r| r.2),
                    margin: f32::NAN,
                    passes: round.policy.pass() + 1,
                    reason,
                    decided_ms: now_ms(),
                    ranking,
                }
            }
            Action::Request { .. } => return None,
        };
        let key = keys::decision(&self.cfg.seeder, &row.raft);
        let msg = decision_message(&self.cfg.seeder, &row, q.seeded_ms).encode(&self.model);
        if let Err(e) = self.store.add_decision(&row, &key, &msg) {
            // Not stored, so not decided: the query is tried again once the database
            // takes writes, and nothing is published that a restart would not know.
            error!(raft = row.raft, "database: {e}; decisions paused");
            self.stats.database_error = Some(e.to_string());
            self.db_retry_at = Some(Instant::now() + Duration::from_secs(10));
            return None;
        }
        self.stats.database_error = None;
        self.db_retry_at = None;
        q.decided = true;
        if row.matched.is_none() {
            q.tried_with = Some(n_in_window);
        }
        let taken = row.matched.as_ref().map(|(g, s, _, _)| (g.clone(), *s));
        if let Some(t) = &taken {
            self.claimed.insert(t.clone());
            // A matched grow raft is asked for nothing more: its codes go.
            self.codes.retain(|k, _| k.0 != *t);
            if let Err(e) = self.store.delete_codes(&t.0, t.1) {
                warn!("database: {e}");
            }
        }
        self.outbox.push((key, msg));
        self.refresh_counts();
        taken
    }

    /// A seeding image's alignment into the alarm (nqr_core::health).
    fn note_alignment(&mut self, seen: CaptureAlignment) {
        if let Some(problem) = self.alignment.note(seen) {
            error!(found = seen.found, fitted = seen.fitted, "{problem}");
        }
        self.stats.alignment = self.alignment.report();
    }

    fn write_status(&self) {
        if let Some(path) = &self.cfg.status_file {
            nqr_core::logging::write_status(path, &self.stats);
        }
    }
}
