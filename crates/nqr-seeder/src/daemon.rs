//! The seeder daemon: the [`Matcher`] on a thread of its own with the database, the
//! alignment and matching networks on another, and the async executor doing only the
//! network: subscriptions and replies become [`Event`]s, [`Effect`]s become requests,
//! growth asks and puts.
//!
//! Events reach the matcher through a bounded channel, so a flood from the network
//! waits in Zenoh rather than in the seeder's memory; effects come back unbounded (a
//! handful per event), so neither side can wait on the other forever.

use std::future::Future;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use ndarray::Array2;
use nqr_core::health::CaptureAlignment;
use nqr_core::policy::PolicyConfig;
use nqr_core::protocol::{self, keys};
use nqr_node::link;
use nqr_node::watch::{DirWatch, modified_ms};
use nqr_vision::camera::Lens;
use nqr_vision::encode::Encoder;
use nqr_vision::models::Manifest;
use nqr_vision::pipeline::{Pipeline, Side};
use nqr_vision::runtime;
use tokio::sync::mpsc;
use tracing::{info, warn};
use zenoh::query::ConsolidationMode;

use crate::SeederConfig;
use crate::config::Matching;
use crate::matcher::{Effect, Encoded, Event, Matcher, SeedCodes};
use crate::store::Store;
use nqr_vision::seedplant::SeedPlant;

pub use crate::matcher::Stats;

/// Work for the encoding thread.
enum Job {
    /// A new seeding image: align, cell features, codes.
    Image(PathBuf),
    /// A reloaded seeding raft's codes from its stored features.
    Codes(String, Box<[Array2<f32>; 2]>),
}

/// The encoding thread's networks: alignment and matching, and the seed detector when
/// the seeder matches by seeds.
struct Encoding {
    pipeline: Pipeline,
    lens: Lens,
    encoder: Encoder,
    policy: PolicyConfig,
    seeds: Option<SeedPlant>,
}

impl Encoding {
    fn open(
        cfg: &SeederConfig,
        rt: &runtime::Runtime,
        manifest: &Manifest,
    ) -> anyhow::Result<Self> {
        let cal = nqr_core::dataset::CameraCalibration::load(&cfg.calibration)?;
        let grid = manifest.grid_for(cfg.grid)?;
        let seeds = match cfg.matching {
            Matching::Codes => None,
            m @ (Matching::SeedPlant | Matching::Fused) => Some(
                SeedPlant::open_if_listed(rt, manifest, cfg.threads, None)?.ok_or_else(|| {
                    anyhow::anyhow!(
                        "{}: matching = {} needs seeds.onnx in the models",
                        manifest.dir.display(),
                        serde_json::to_value(m).unwrap_or_default()
                    )
                })?,
            ),
        };
        Ok(Self {
            pipeline: Pipeline::open(rt, manifest, &grid, Side::Seeding, cfg.threads)?,
            lens: Lens::new(&cal)?,
            encoder: Encoder::open(rt, manifest, Side::Seeding.letter(), 1)?,
            policy: cfg.policy.core(),
            seeds,
        })
    }

    fn job(&mut self, job: Job) -> Event {
        match job {
            Job::Image(path) => Event::Seeding {
                image: path
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or_default()
                    .to_string(),
                seeded_ms: modified_ms(&path),
                encoded: self.seeding(&path),
            },
            Job::Codes(raft, f) => {
                let codes = seed_codes(&mut self.encoder, &self.policy, &f);
                Event::SeedCodes(raft, codes)
            }
        }
    }

    /// Align and encode one seeding image: the first raft whose grid was fitted, with
    /// its codes for every pass of the policy (and its seeds, matching by seeds).
    fn seeding(&mut self, path: &Path) -> Result<Encoded, String> {
        let named = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
        let img = nqr_vision::camera::read_image(path).map_err(|e| e.to_string())?;
        let (rafts, _) = self
            .pipeline
            .process(&img, &mut self.lens)
            .map_err(|e| named(&e))?;
        let seen = CaptureAlignment::from_scores(
            &rafts
                .iter()
                .map(|r| r.accepted().then_some(r.fit.score))
                .collect::<Vec<_>>(),
        );
        let Some(r) = rafts.into_iter().find(|r| r.accepted()) else {
            return Ok(Encoded {
                seen,
                raft: None,
                seeds: None,
            });
        };
        let seeds = match (self.seeds.as_mut(), r.fit.homography) {
            (Some(sp), Some(h)) => {
                let grid = self.pipeline.grid;
                Some(
                    sp.seeding(&img, &self.lens, &h, &grid)
                        .map_err(|e| named(&e))?
                        .0,
                )
            }
            _ => None,
        };
        let score = r.fit.score;
        let two: [Array2<f32>; 2] = r
            .features
            .try_into()
            .map_err(|_| named(&"expected two readings of the seeding raft"))?;
        let codes = seed_codes(&mut self.encoder, &self.policy, &two).map_err(|e| named(&e))?;
        Ok(Encoded {
            seen,
            raft: Some((two, codes, score)),
            seeds,
        })
    }
}

/// Both readings' codes for every pass the policy may ask.
fn seed_codes(
    encoder: &mut Encoder,
    policy: &PolicyConfig,
    features: &[Array2<f32>; 2],
) -> Result<SeedCodes, String> {
    let mut out = SeedCodes::new();
    for pass in 0..policy.max_passes() {
        let dim = policy.dim_of_pass(pass).expect("pass within the policy");
        let [a, b] = [0, 1].map(|k| encoder.code(&features[k], pass, dim));
        out.insert(
            (pass, dim),
            [a.map_err(|e| e.to_string())?, b.map_err(|e| e.to_string())?],
        );
    }
    Ok(out)
}

fn payload(sample: &zenoh::sample::Sample) -> Event {
    Event::Payload(
        sample.key_expr().as_str().to_string(),
        sample.payload().to_bytes().to_vec(),
    )
}

/// Run until `shutdown` completes; returns what was done.
pub async fn run(cfg: SeederConfig, shutdown: impl Future<Output = ()>) -> anyhow::Result<Stats> {
    let rt = runtime::init(cfg.onnxruntime.as_deref())?;
    let manifest = Manifest::load(&cfg.models)?;
    let grid = manifest.grid_for(cfg.grid)?;
    let mut encoding = Encoding::open(&cfg, rt, &manifest)?;
    let model = manifest.model_id()?;
    let store = Store::open_moving_aside(&cfg.database, &model)?;
    let (matcher, taken) = Matcher::open(cfg.clone(), store, model.clone(), grid, Instant::now())?;
    let mut watch = DirWatch::new(&cfg.camera_dir);
    for image in &taken {
        watch.mark_taken(&cfg.camera_dir.join(image));
    }

    tokio::pin!(shutdown);
    let session = tokio::select! {
        r = link::open_retrying(&cfg.network) => r?,
        _ = &mut shutdown => return Ok(matcher.stats),
    };
    let (events, mut events_rx) = mpsc::channel::<Event>(4096);
    let (effects_tx, mut effects) = mpsc::unbounded_channel::<Effect>();

    // Seeding images (and reloaded rafts' codes) through the networks, one at a time,
    // so the network is served while a raft is encoded.
    let (jobs, job_rx) = std::sync::mpsc::channel::<Job>();
    let encoding_thread = {
        let events = events.clone();
        std::thread::spawn(move || {
            while let Ok(job) = job_rx.recv() {
                let ev = encoding.job(job);
                if events.blocking_send(ev).is_err() {
                    break;
                }
            }
        })
    };
    // The matcher and its database, off the executor.
    let matcher_thread = std::thread::spawn(move || {
        let mut m = matcher;
        let mut status_at = Instant::now();
        m.write_status();
        while let Some(ev) = events_rx.blocking_recv() {
            let now = Instant::now();
            for e in m.handle(ev, now) {
                let _ = effects_tx.send(e);
            }
            if now >= status_at {
                m.write_status();
                status_at = now + Duration::from_secs(1);
            }
        }
        m.write_status();
        m.stats
    });

    // Tasks serving the network end on this, after the item in hand.
    let (stopper, stop) = nqr_node::shutdown::channel();
    let mut tasks = vec![];
    for key in [keys::ALL_ANNOUNCE, keys::ALL_CODES, keys::ALL_GROWTH] {
        let sub = session
            .declare_subscriber(key)
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
        let (events, mut stop) = (events.clone(), stop.clone());
        tasks.push(tokio::spawn(async move {
            while let Some(sample) = stop.or(sub.recv_async()).await {
                if events.send(payload(&sample)).await.is_err() {
                    break;
                }
            }
        }));
    }
    // Decisions stay queryable.
    let decisions_q = session
        .declare_queryable(format!("{}/decision/{}/**", protocol::PREFIX, cfg.seeder))
        .await
        .map_err(|e| anyhow::anyhow!("declaring the decision queryable: {e}"))?;
    // Its own connection, opened once, read off the event loop (WAL: it sees every commit).
    let reader = std::sync::Arc::new(std::sync::Mutex::new(Store::open(&cfg.database, &model)?));
    let (seeder_name, model_q, mut stop_q) = (cfg.seeder.clone(), model.clone(), stop.clone());
    tasks.push(tokio::spawn(async move {
        while let Some(query) = stop_q.or(decisions_q.recv_async()).await {
            let reader = reader.clone();
            let rows = tokio::task::spawn_blocking(move || {
                let st = reader.lock().expect("decision reader");
                st.decisions().map_err(|e| warn!("database: {e}")).ok()
            })
            .await
            .ok()
            .flatten();
            for d in rows.unwrap_or_default() {
                let msg = crate::matcher::decision_message(&seeder_name, &d, 0);
                let key = keys::decision(&seeder_name, &d.raft);
                let _ = query.reply(key, msg.encode(&model_q)).await;
            }
        }
    }));
    catch_up(&session, &events);
    info!(seeder = cfg.seeder, model, "seeder started");

    let timeout_ms = cfg.policy.request_timeout_ms;
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut poll = tokio::time::interval(Duration::from_millis(cfg.poll_ms));
    let mut catchup = tokio::time::interval(Duration::from_secs(30));
    catchup.tick().await;
    let mut page = tokio::time::interval(Duration::from_secs(60));
    let page_busy = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            Some(effect) = effects.recv() => match effect {
                Effect::Request(grower, bytes) => {
                    send_request(&session, &events, grower, bytes, timeout_ms);
                }
                Effect::AskGrowth(grower, captures) => {
                    ask_growth(&session, &events, &grower, &captures, timeout_ms);
                }
                Effect::Publish(key, bytes) => {
                    let ev = match session.put(&key, bytes.clone()).await {
                        Ok(()) => Event::Published(key, bytes),
                        Err(e) => {
                            warn!("put {key}: {e}");
                            Event::PublishFailed(key, bytes)
                        }
                    };
                    let _ = events.send(ev).await;
                }
                Effect::EncodeCodes(raft, features) => {
                    let _ = jobs.send(Job::Codes(raft, features));
                }
            },
            _ = poll.tick() => match watch.poll() {
                Ok(files) => {
                    for f in files {
                        let _ = jobs.send(Job::Image(f));
                    }
                }
                Err(e) => warn!("{e}"),
            },
            _ = tick.tick() => {
                let _ = events.send(Event::Tick).await;
            }
            _ = catchup.tick() => catch_up(&session, &events),
            _ = page.tick(), if cfg.page_file.is_some() => write_page(&cfg, &page_busy),
        }
    }
    info!("seeder stopping");
    // An image still being encoded is not in the database: the next start finds it again.
    drop(jobs);
    stopper.stop_and_await(tasks).await;
    drop(events);
    let _ = tokio::task::spawn_blocking(move || encoding_thread.join()).await;
    // The matcher ends once every sender (also of requests in flight) is gone.
    let stats = tokio::task::spawn_blocking(move || matcher_thread.join())
        .await
        .map_err(|e| anyhow::anyhow!("matcher thread: {e}"))?
        .map_err(|_| anyhow::anyhow!("the matcher thread panicked"))?;
    if let Err(e) = session.close().await {
        warn!("closing the session: {e}");
    }
    info!(?stats, "seeder stopped");
    Ok(stats)
}

/// Ask every grower for its announcements (a seeder that starts late, or after a restart).
fn catch_up(session: &zenoh::Session, tx: &mpsc::Sender<Event>) {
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
    tx: &mpsc::Sender<Event>,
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
        let _ = tx.send(Event::RequestDone(grower)).await;
    });
}

/// Every reply's sample into the matcher's channel, as a payload.
async fn forward(
    replies: zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
    tx: &mpsc::Sender<Event>,
) {
    while let Ok(r) = replies.recv_async().await {
        if let Ok(sample) = r.result() {
            let _ = tx.send(payload(sample)).await;
        }
    }
}

/// Ask a grower for the growth of some of its captures; replies come in as payloads.
fn ask_growth(
    session: &zenoh::Session,
    tx: &mpsc::Sender<Event>,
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

/// Rewrite the operator's page off the event loop, from the database and status file as
/// `nqr-seeder rafts --html` reads them; one at a time, a failure logged, never fatal.
fn write_page(cfg: &SeederConfig, busy: &std::sync::Arc<std::sync::atomic::AtomicBool>) {
    use std::sync::atomic::Ordering;
    let Some(path) = cfg.page_file.clone() else {
        return;
    };
    if busy.swap(true, Ordering::AcqRel) {
        return;
    }
    let (cfg, busy) = (cfg.clone(), busy.clone());
    tokio::task::spawn_blocking(move || {
        let now = jiff::Timestamp::now()
            .strftime("%Y-%m-%d %H:%M:%S")
            .to_string();
        let written = crate::rafts::read(&cfg).and_then(|r| {
            Ok(nqr_node::logging::replace_file(
                &path,
                &crate::page::html(&r, &now),
            )?)
        });
        if let Err(e) = written {
            warn!(file = %path.display(), "cannot write the page: {e}");
        }
        busy.store(false, Ordering::Release);
    });
}
