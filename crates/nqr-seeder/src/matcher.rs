//! The seeder's matcher: everything the seeder decides, as events in and effects out,
//! with the clock given by the caller. It hears of grow rafts, runs the transmission
//! policy per seeding raft (asking growers for further passes only where a decision is
//! still open), decides, persists in its [`Store`] and says what to publish.
//!
//! It touches neither the network nor the networks: [`crate::daemon`] runs it on a
//! thread of its own (so SQLite never blocks the async executor), turns its effects
//! into Zenoh traffic and feeds it what arrives; the encoding thread computes the
//! seeding rafts' cell features and codes. Nothing a peer sends can stop it: malformed
//! or foreign payloads are dropped and counted, growers that vanish time out of a pass.

use std::collections::{BTreeSet, HashMap, HashSet};
use std::time::{Duration, Instant};

use ndarray::Array2;
use nqr_core::ensemble::{GUESS_RANKS, assign_ranked, l2};
use nqr_core::health::{AlignmentHealth, AlignmentReport, CaptureAlignment};
use nqr_core::policy::{Action, Decision as PolicyDecision, Dim, QueryPolicy};
use nqr_core::protocol::{self, CodeId, Message, Request, keys};
use serde::Serialize;
use tracing::{error, info, warn};

use crate::SeederConfig;
use crate::config::Matching;
use crate::store::{CandidateRow, DecisionRow, GuessRow, SeedingRow, Store};

mod fused;
mod seed_plant;

const DAY_MS: f64 = 86_400_000.0;
/// Retention runs at most once per this much of the seeding clock.
const PRUNE_EVERY_MS: i64 = 3_600_000;
/// Growth normally comes with its announcement; missing after this long, it is asked
/// for, then again after 3 and 9 times as long (a grower that publishes no growth is
/// asked three times per capture, then left alone).
const GROWTH_GRACE: Duration = Duration::from_secs(10);
const GROWTH_ASKS: u8 = 3;
/// Captures awaiting growth, at most (beyond, the ones given up on are forgotten first).
const MAX_GROWTH_WANTED: usize = 100_000;
/// Growers whose newest capture the status keeps (a farm has hundreds).
const MAX_GROWERS_HEARD: usize = 10_000;
/// The nearest grow rafts a decision's record keeps.
const RECORD_RANKS: usize = 5;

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
    /// Forgotten by retention: grow rafts never matched, "no match" seeding rafts.
    pub forgotten_grow_rafts: u64,
    pub forgotten_seeding_rafts: u64,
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
    /// With `matching = "fused"`: how much codes and seeds count now.
    pub fused_weights: Option<nqr_core::seedplant::Weights>,
    /// Seeding rafts without a decision that have a best guess (the `guesses` table).
    pub guesses: u64,
    /// Each grower heard of: the time of the newest capture it announced (after a
    /// restart, of the newest its grow rafts in the database were first seen at, until
    /// it announces again). At most `MAX_GROWERS_HEARD`, the longest quiet dropped first.
    pub last_capture_ms: std::collections::BTreeMap<String, i64>,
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
    /// Matching by both: every code is in, and the round waits for the growth (the
    /// plants) of its grow rafts that is still to come.
    codes_in: bool,
}

impl Round {
    /// Wait for the pass a Request asks for; a final action (decide, no match) is returned.
    fn follow(&mut self, action: Action, timeout: Duration, now: Instant) -> Option<Action> {
        match action {
            Action::Request {
                pass,
                dim,
                candidates,
            } => {
                self.pass = pass;
                self.dim = dim;
                self.awaiting = candidates.into_iter().collect();
                self.deadline = now + timeout;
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

/// How a query ended, whatever it matched by.
enum Outcome {
    Decide {
        cand: Cand,
        turned: bool,
        distance: f32,
        margin: f32,
        passes: u32,
    },
    NoMatch {
        reason: String,
        passes: u32,
    },
}

impl Outcome {
    /// A turn of `seedplant::decide_most_certain_first`: its best grow raft when decided,
    /// else "no match" for `reason`; with the turn's best for the record and the guess.
    fn of_turn(
        turn: &nqr_core::seedplant::Turn<Cand>,
        passes: u32,
        reason: impl FnOnce() -> String,
    ) -> (Vec<(String, u8, f32)>, Outcome) {
        let top = turn
            .ranked
            .iter()
            .take(GUESS_RANKS)
            .map(|(c, d, _)| (c.0.clone(), c.1, *d))
            .collect();
        let (best, distance, turned) = turn.ranked[0].clone();
        let outcome = if turn.decided {
            Outcome::Decide {
                cand: best,
                turned,
                distance,
                margin: turn.margin,
                passes,
            }
        } else {
            Outcome::NoMatch {
                reason: reason(),
                passes,
            }
        };
        (top, outcome)
    }
}

/// A seeding raft's codes, both readings, per pass (each pass at its policy size).
pub type SeedCodes = HashMap<(u32, Dim), [Vec<f32>; 2]>;

struct Query {
    raft: String,
    seeded_ms: i64,
    /// Empty until the encoding thread has computed them: no round starts before.
    codes: SeedCodes,
    round: Option<Round>,
    /// Candidates in the window when the last round ended without a match.
    tried_with: Option<usize>,
    decided: bool,
    /// The seeds' pattern for seed-plant matching (None: no seeds found or stored).
    seeds: Option<nqr_core::seedplant::Pattern>,
    /// At its last "no match": its grow rafts, best first, that its guess is made from.
    ranked: Vec<(Cand, f32)>,
}

/// What the encoding thread made of a seeding image.
pub struct Encoded {
    pub seen: CaptureAlignment,
    /// The first raft whose grid was fitted: both readings' cell features, its codes,
    /// its fit score.
    pub raft: Option<([Array2<f32>; 2], SeedCodes, f64)>,
    /// That raft's seeds (u, v, raft frame), when the seeder matches by seeds.
    pub seeds: Option<Vec<(f64, f64)>>,
}

/// What the matcher is told.
pub enum Event {
    /// A sample's key expression and payload (subscriptions and replies alike).
    Payload(String, Vec<u8>),
    /// A request to this grower has had all its replies, or timed out.
    RequestDone(String),
    /// A seeding image (its file name and time) through the pipeline.
    Seeding {
        image: String,
        seeded_ms: i64,
        encoded: Result<Encoded, String>,
    },
    /// A reloaded seeding raft's codes, asked for by [`Effect::EncodeCodes`].
    SeedCodes(String, Result<SeedCodes, String>),
    /// Time passes: start and feed rounds, time them out, decide, publish.
    Tick,
    /// [`Effect::Publish`] went out, or failed (it is published again on a later tick).
    Published(String, Vec<u8>),
    PublishFailed(String, Vec<u8>),
}

/// What the matcher wants done.
#[derive(Debug, PartialEq)]
pub enum Effect {
    /// Query `nqr/v1/request/<grower>` with this Request; replies come back as payloads.
    Request(String, Vec<u8>),
    /// Ask a grower for the growth of these captures.
    AskGrowth(String, Vec<u32>),
    /// Put a stored decision; answer with [`Event::Published`] or [`Event::PublishFailed`].
    Publish(String, Vec<u8>),
    /// Compute a seeding raft's codes from its features; answer with [`Event::SeedCodes`].
    EncodeCodes(String, Box<[Array2<f32>; 2]>),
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

pub struct Matcher {
    cfg: SeederConfig,
    model: String,
    store: Store,
    grid: nqr_core::RaftGrid,
    /// The caller's clock at the event being handled.
    now: Instant,
    /// The newest seeding time seen: the clock retention counts by (the seeder's own
    /// images, so no grower's clock can make it forget).
    clock_ms: i64,
    /// The clock at the last retention pass.
    pruned_at_ms: i64,
    out: Vec<Effect>,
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
    /// The "no match" rafts changed (or the grow rafts open to them): guess again.
    guesses_stale: bool,
    /// For the latest pairs decided by both, whether codes and seeds each alone ranked
    /// the pair first: what the weights of `matching = "fused"` are learned from
    /// (forgotten on restart: equal weights again).
    fused_agreement: std::collections::VecDeque<[bool; 2]>,
    pub stats: Stats,
    /// Fault injection for tests: sleep this long between storing a decision and
    /// handing it out to be published (`NQR_SEEDER_PAUSE_AFTER_STORE_MS`), so a test
    /// can kill the process in between.
    pause_after_store: Option<Duration>,
}

/// Run until `shutdown` completes; returns what was done.
pub(crate) fn decision_message(seeder: &str, d: &DecisionRow, seeded_ms: i64) -> Message {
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

impl Matcher {
    /// The matcher over its database: seeding rafts, decisions, grow rafts and their
    /// codes reloaded, so no decision is lost and open queries resume where they were.
    /// Also the seeding images the database holds (not to be encoded again).
    pub fn open(
        cfg: SeederConfig,
        store: Store,
        model: String,
        grid: nqr_core::RaftGrid,
        now: Instant,
    ) -> anyhow::Result<(Self, Vec<String>)> {
        let mut m = Matcher {
            alignment: cfg.alignment.health(),
            model,
            grid,
            store,
            now,
            clock_ms: i64::MIN,
            pruned_at_ms: i64::MIN,
            out: vec![],
            queries: vec![],
            candidates: HashMap::new(),
            codes: HashMap::new(),
            last_change: now,
            in_flight: HashMap::new(),
            claimed: HashSet::new(),
            outbox: vec![],
            growth_wanted: Default::default(),
            db_retry_at: None,
            guesses_stale: true,
            fused_agreement: Default::default(),
            pause_after_store: std::env::var("NQR_SEEDER_PAUSE_AFTER_STORE_MS")
                .ok()
                .and_then(|v| v.parse().ok())
                .map(Duration::from_millis),
            stats: Stats {
                pid: std::process::id(),
                ..Default::default()
            },
            cfg,
        };
        let images = m.reload()?;
        Ok((m, images))
    }

    fn reload(&mut self) -> anyhow::Result<Vec<String>> {
        let rows = self.store.decisions()?;
        let decided: HashSet<String> = rows.iter().map(|d| d.raft.clone()).collect();
        // A grow raft keeps its one origin across restarts.
        self.claimed = rows
            .iter()
            .filter_map(|d| d.matched.as_ref().map(|(g, slot, _, _)| (g.clone(), *slot)))
            .collect();
        // Decisions stored but not published before a stop or crash.
        self.outbox = self.store.outbox()?;
        // A "no match" guesses from its record's ranking until a round ranks it again.
        let unmatched: HashMap<String, Vec<(Cand, f32)>> = rows
            .iter()
            .filter(|d| d.matched.is_none())
            .map(|d| {
                let ranked = d.ranking.iter().map(|(g, s, x)| ((g.clone(), *s), *x));
                (d.raft.clone(), ranked.collect())
            })
            .collect();
        let mut images = vec![];
        let seeds = self.store.seeds()?;
        for row in self.store.seeding()? {
            images.push(row.image.clone());
            self.stats.seeding_images += 1;
            self.clock_ms = self.clock_ms.max(row.seeded_ms);
            // Aligned: features kept, or decided (features of a decided raft may be pruned).
            if row.features.is_some() || decided.contains(&row.raft) {
                self.stats.queries += 1;
            }
            let Some(features) = row.features else {
                continue;
            };
            // A matched raft is done; a "no match" is tried again with whatever grow
            // rafts are heard of now, once its codes are computed again.
            if decided.contains(&row.raft) && !unmatched.contains_key(&row.raft) {
                continue;
            }
            let ranked = unmatched.get(&row.raft).cloned();
            let tried_with = ranked.is_some().then_some(usize::MAX);
            let pattern = seeds
                .get(&row.raft)
                .and_then(|s| nqr_core::seedplant::seed_pattern(s, &self.grid));
            self.out
                .push(Effect::EncodeCodes(row.raft.clone(), Box::new(features)));
            self.queries.push(Query {
                raft: row.raft,
                seeded_ms: row.seeded_ms,
                codes: HashMap::new(),
                round: None,
                tried_with,
                decided: tried_with.is_some(),
                seeds: pattern,
                ranked: ranked.unwrap_or_default(),
            });
        }
        for c in self.store.candidates()? {
            self.heard(&c.grower, c.captured_ms);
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
        self.prune();
        self.refresh_counts();
        if !images.is_empty() {
            info!(
                queries = self.queries.len(),
                decided = decided.len(),
                candidates = self.candidates.len(),
                "resumed from the database"
            );
        }
        Ok(images)
    }

    /// Handle one event at `now`; what is to be done about it.
    pub fn handle(&mut self, event: Event, now: Instant) -> Vec<Effect> {
        self.now = now;
        match event {
            Event::Payload(key, bytes) => self.on_payload(&key, &bytes),
            Event::RequestDone(g) => {
                self.in_flight.remove(&g);
            }
            Event::Seeding {
                image,
                seeded_ms,
                encoded,
            } => self.on_seeding_encoded(&image, seeded_ms, encoded),
            Event::SeedCodes(raft, codes) => match codes {
                Ok(c) => {
                    if let Some(q) = self.queries.iter_mut().find(|q| q.raft == raft) {
                        q.codes = c;
                    }
                }
                Err(e) => warn!(raft, "cannot encode the seeding raft: {e}"),
            },
            Event::Tick => {
                for (grower, req) in self.step() {
                    let bytes = Message::Request(req).encode(&self.model);
                    self.stats.bytes_sent += bytes.len() as u64;
                    self.stats.requests_sent += 1;
                    self.out.push(Effect::Request(grower, bytes));
                }
                for (grower, captures) in self.growth_due() {
                    self.stats.growth_asked += 1;
                    self.out.push(Effect::AskGrowth(grower, captures));
                }
                if self.guesses_stale {
                    self.guess();
                }
                for (key, bytes) in std::mem::take(&mut self.outbox) {
                    self.out.push(Effect::Publish(key, bytes));
                }
            }
            Event::Published(key, bytes) => {
                self.stats.bytes_sent += bytes.len() as u64;
                if let Err(e) = self.store.sent(&key, &bytes) {
                    warn!("database: {e} (the decision will be published again)");
                }
            }
            Event::PublishFailed(key, bytes) => {
                warn!("put {key} failed; retried");
                self.outbox.push((key, bytes));
            }
        }
        std::mem::take(&mut self.out)
    }

    /// Decisions stored and not yet published.
    pub fn unpublished(&self) -> usize {
        self.outbox.len()
    }

    /// Forget what retention no longer keeps, counting `retention.days` back from the
    /// newest seeding time: "no match" seeding rafts seeded before then (no longer
    /// retried; their decision stays); grow rafts never matched, first seen before then
    /// and in no remaining seeding raft's window, with their codes and growth; older
    /// growth of matched grow rafts. A seeding raft still open is never forgotten.
    fn prune(&mut self) {
        if self.clock_ms == i64::MIN {
            return;
        }
        self.pruned_at_ms = self.clock_ms;
        let cutoff = self.retention_cutoff_ms();
        self.forget_old_seeding_rafts();
        let old: Vec<Cand> = self
            .candidates
            .iter()
            .filter(|(k, c)| {
                c.captured_ms < cutoff
                    && !self.claimed.contains(*k)
                    && !self.queries.iter().any(|q| self.in_window(q, c))
            })
            .map(|(k, _)| k.clone())
            .collect();
        for k in &old {
            self.candidates.remove(k);
            self.codes.retain(|c, _| c.0 != *k);
            if let Err(e) = self.store.forget_grow_raft(&k.0, k.1) {
                warn!("database: {e}");
            }
        }
        if let Err(e) = self.store.prune(cutoff) {
            warn!("database: {e}");
        }
        if !old.is_empty() {
            info!(grow_rafts = old.len(), "retention: forgotten");
        }
        self.guesses_stale |= !old.is_empty();
        self.stats.forgotten_grow_rafts += old.len() as u64;
    }

    /// Retention keeps what came `retention.days` before the newest seeding time, or later.
    fn retention_cutoff_ms(&self) -> i64 {
        self.clock_ms
            .saturating_sub((self.cfg.retention.days * DAY_MS) as i64)
    }

    /// Forget the "no match" seeding rafts seeded before retention's cutoff. Cheap (memory
    /// only), so it runs after every decision step too: a raft decided "no match" after the
    /// last full pass is forgotten at once, not whenever the next seeding image comes.
    fn forget_old_seeding_rafts(&mut self) {
        if self.clock_ms == i64::MIN {
            return;
        }
        let cutoff = self.retention_cutoff_ms();
        let before = self.queries.len();
        self.queries
            .retain(|q| !(q.decided && q.round.is_none() && q.seeded_ms < cutoff));
        let dropped = before - self.queries.len();
        if dropped > 0 {
            info!(seeding_rafts = dropped, "retention: forgotten");
        }
        self.guesses_stale |= dropped > 0;
        self.stats.forgotten_seeding_rafts += dropped as u64;
    }

    fn refresh_counts(&mut self) {
        self.stats.open = self.queries.iter().filter(|q| !q.decided).count() as u64;
        self.stats.candidates = self.candidates.len() as u64;
        if let Ok((all, matched)) = self.store.decision_counts() {
            self.stats.decisions = all;
            self.stats.matched = matched;
        }
    }

    fn on_seeding_encoded(
        &mut self,
        image: &str,
        seeded_ms: i64,
        encoded: Result<Encoded, String>,
    ) {
        let stem = std::path::Path::new(image)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("raft");
        let raft = format!("{}/{stem}", self.cfg.seeder);
        self.stats.seeding_images += 1;
        let (found, seeds) = match encoded {
            Ok(Encoded {
                seen,
                raft: found,
                seeds,
            }) => {
                self.note_alignment(seen);
                let found = match found {
                    Some((features, codes, score)) => {
                        info!(raft, score = format!("{score:.2}"), "seeding raft encoded");
                        Some((features, codes))
                    }
                    None => {
                        warn!(raft, image, "no raft could be aligned in the seeding image");
                        None
                    }
                };
                (found, seeds)
            }
            Err(e) => {
                self.stats.bad_images += 1;
                warn!("skipped seeding image: {e}");
                return;
            }
        };
        let (features, codes) = found.unzip();
        let row = SeedingRow {
            raft: raft.clone(),
            image: image.to_string(),
            seeded_ms,
            features,
        };
        if let Err(e) = self.store.add_seeding(&row) {
            warn!(raft, "database: {e}");
        }
        let seeds = seeds.filter(|_| codes.is_some()).and_then(|s| {
            if let Err(e) = self.store.add_seeds(&raft, &s) {
                warn!(raft, "database: {e}");
            }
            nqr_core::seedplant::seed_pattern(&s, &self.grid)
        });
        if let Some(codes) = codes {
            self.stats.queries += 1;
            self.queries.push(Query {
                raft,
                seeded_ms,
                codes,
                round: None,
                tried_with: None,
                decided: false,
                seeds,
                ranked: vec![],
            });
        }
        if seeded_ms > self.clock_ms {
            self.clock_ms = seeded_ms;
            // Retention counts in days: once a farm hour is plenty, and it keeps the
            // database scans off most seeding images.
            if self.clock_ms >= self.pruned_at_ms.saturating_add(PRUNE_EVERY_MS) {
                self.prune();
            }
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
                self.heard(&a.grower, a.captured_ms);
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
                        self.last_change = self.now;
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
                    return; // still wanted: asked for again
                }
                let key = (g.grower.clone(), g.capture);
                if let Some(w) = self.growth_wanted.get_mut(&key) {
                    w.slots.retain(|&s| s != g.slot);
                    if w.slots.is_empty() {
                        self.growth_wanted.remove(&key);
                    }
                }
                if self.cfg.matching == Matching::Fused {
                    self.retry_for_plants(&(g.grower.clone(), g.slot), g.capture);
                }
            }
            Ok(Message::Decision(_) | Message::Request(_)) => {}
            Err(e) => self.drop_message(e.reason(), &e),
        }
    }

    /// A grower announced a capture taken at `captured_ms`: the status keeps its newest.
    fn heard(&mut self, grower: &str, captured_ms: i64) {
        let seen = &mut self.stats.last_capture_ms;
        if let Some(t) = seen.get_mut(grower) {
            *t = (*t).max(captured_ms);
            return;
        }
        if seen.len() >= MAX_GROWERS_HEARD {
            let quietest = seen.iter().min_by_key(|(_, t)| **t).map(|(g, _)| g.clone());
            if let Some(g) = quietest {
                seen.remove(&g);
            }
        }
        seen.insert(grower.to_string(), captured_ms);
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
        // Growth may come before its announcement (or before a restart): not wanted then.
        let have = self
            .store
            .growth_slots(&a.grower, a.capture)
            .unwrap_or_default();
        let slots: Vec<u8> = a
            .rafts
            .iter()
            .map(|r| r.slot)
            .filter(|s| !have.contains(s))
            .collect();
        if slots.is_empty() {
            return;
        }
        self.growth_wanted.insert(
            key,
            GrowthWant {
                slots,
                next_ask: self.now + GROWTH_GRACE,
                asked: 0,
            },
        );
    }

    /// Captures whose growth is due to be asked for again, by grower; complete ones
    /// are forgotten.
    fn growth_due(&mut self) -> Vec<(String, Vec<u32>)> {
        let now = self.now;
        let mut due: std::collections::BTreeMap<String, Vec<u32>> = Default::default();
        // An entry's slots are those whose growth has not come (taken off as it is stored).
        for ((g, c), w) in self
            .growth_wanted
            .iter_mut()
            .filter(|(_, w)| w.asked <= GROWTH_ASKS && w.next_ask <= now)
        {
            w.asked += 1;
            if w.asked > GROWTH_ASKS {
                self.stats.growth_missing += 1; // asked enough: kept only so it is not asked again
                continue;
            }
            w.next_ask = now + GROWTH_GRACE * 3u32.pow(u32::from(w.asked));
            due.entry(g.clone()).or_default().push(*c);
        }
        due.into_iter().collect()
    }

    /// Matching by both: plants of grow raft `k` came (late, or after a restart). A
    /// "no match" raft with seeds that may still match it is tried again, with the codes
    /// it has and these plants.
    fn retry_for_plants(&mut self, k: &Cand, capture: u32) {
        let Some(c) = self.candidates.get(k) else {
            return;
        };
        if c.capture != capture || self.claimed.contains(k) {
            return;
        }
        let retry: Vec<usize> = (0..self.queries.len())
            .filter(|&i| {
                let q = &self.queries[i];
                q.decided
                    && q.round.is_none()
                    && q.tried_with.is_some()
                    && q.seeds.is_some()
                    && self.in_window(q, c)
            })
            .collect();
        for &i in &retry {
            // Differs from any count of grow rafts: the raft is tried again once settled.
            self.queries[i].tried_with = Some(usize::MAX);
        }
        if !retry.is_empty() {
            self.last_change = self.now;
        }
    }

    /// Whether growth of a grow raft of query `qi`'s round, at the capture it is matched
    /// by, is announced, not in yet, and not given up on: matching by both waits for it
    /// rather than decide without the seeds' evidence (a raft with no seeds found has
    /// none to wait for).
    fn growth_pending(&self, qi: usize) -> bool {
        let q = &self.queries[qi];
        let (Some(round), Some(_)) = (&q.round, &q.seeds) else {
            return false;
        };
        round.cands.iter().any(|k| {
            !self.claimed.contains(k)
                && self.candidates.get(k).is_some_and(|c| {
                    self.growth_wanted
                        .get(&(k.0.clone(), c.capture))
                        .is_some_and(|w| w.asked <= GROWTH_ASKS && w.slots.contains(&k.1))
                })
        })
    }

    fn in_window(&self, q: &Query, c: &CandidateRow) -> bool {
        let days = c.captured_ms.saturating_sub(q.seeded_ms) as f64 / DAY_MS;
        let [lo, hi] = self.cfg.policy.germination_days;
        (lo..=hi).contains(&days)
    }

    /// Whether a query may still match grow raft `k`: in its window, not taken.
    fn is_open(&self, q: &Query, k: &Cand, c: &CandidateRow) -> bool {
        self.in_window(q, c) && !self.claimed.contains(k)
    }

    /// The grow rafts a query may still match: in its window, not taken, sorted.
    fn open_candidates(&self, q: &Query) -> Vec<Cand> {
        let mut cands: Vec<Cand> = self
            .candidates
            .iter()
            .filter(|(k, c)| self.is_open(q, k, c))
            .map(|(k, _)| k.clone())
            .collect();
        cands.sort();
        cands
    }

    /// One tick: start rounds, feed them the codes that arrived, time them out, decide.
    /// Returns the requests to send, one per grower.
    fn step(&mut self) -> Vec<(String, Request)> {
        if self.db_retry_at.is_some_and(|t| self.now < t) {
            return vec![]; // decisions wait for a database that can store them
        }
        let settled =
            self.now.duration_since(self.last_change).as_secs_f64() >= self.cfg.policy.settle_s;
        if self.cfg.matching == Matching::SeedPlant {
            if settled {
                self.step_seed_plant();
            }
            self.queries
                .retain(|q| !q.decided || q.tried_with.is_some());
            self.forget_old_seeding_rafts();
            return vec![];
        }
        let cfg = self.cfg.policy.core();
        let mut needs: HashMap<String, BTreeSet<CodeId>> = HashMap::new();
        let mut done: Vec<(usize, Action)> = vec![];
        let mut grown = vec![]; // rounds whose awaited growth is in
        for qi in 0..self.queries.len() {
            if self.queries[qi].decided {
                let q = &self.queries[qi];
                let Some(tried) = q.tried_with else { continue };
                // Counted as a round asks them: a grow raft another decision took is
                // one rival fewer, as a new grow raft is one more.
                let now_in = self
                    .candidates
                    .iter()
                    .filter(|(k, c)| self.is_open(q, k, c))
                    .count();
                if !settled || now_in == tried {
                    continue;
                }
                self.queries[qi].decided = false; // a "no match" meets other grow rafts
            }
            if self.queries[qi].round.is_none() {
                if !settled || self.queries[qi].codes.is_empty() {
                    continue;
                }
                let q = &self.queries[qi];
                let cands = self.open_candidates(q);
                if cands.is_empty() || q.tried_with == Some(cands.len()) {
                    continue;
                }
                let (policy, first) = QueryPolicy::start(cfg, cands.len());
                let q = &mut self.queries[qi];
                q.round = Some(Round {
                    policy,
                    cands,
                    pass: 0,
                    dim: Dim::F16,
                    awaiting: BTreeSet::new(),
                    deadline: self.now,
                    codes_in: false,
                });
                if let Some(a) = self.apply(qi, first) {
                    done.push((qi, a));
                    continue;
                }
            }
            if self.queries[qi].round.as_ref().is_some_and(|r| r.codes_in) {
                if !self.growth_pending(qi) {
                    grown.push(qi);
                }
                continue;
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
            if self.now > round.deadline {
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
        let fused = self.cfg.matching == Matching::Fused;
        let mut ready: Vec<_> = grown
            .into_iter()
            .filter_map(|qi| self.codes_ranked(qi))
            .collect();
        loop {
            while let Some((qi, action)) = done.pop() {
                // A decision for a grow raft that a round finished earlier in this tick took:
                // the round decides again without it.
                if let Action::Decide(d) = &action
                    && let Some(r) = self.queries[qi].round.as_mut()
                    && self.claimed.contains(&r.cands[d.candidate])
                {
                    let (now, timeout) = (
                        self.now,
                        Duration::from_millis(self.cfg.policy.request_timeout_ms),
                    );
                    let again = r.policy.withdraw(d.candidate);
                    if let Some(end) = r.follow(again, timeout, now) {
                        done.push((qi, end));
                    }
                    continue;
                }
                if fused && matches!(action, Action::Decide(_)) {
                    // The codes are in: decided below with the seeds, all ready rounds at
                    // once, or on a later tick once the plants they wait for are in.
                    if self.growth_pending(qi) {
                        if let Some(r) = self.queries[qi].round.as_mut() {
                            r.codes_in = true;
                        }
                        continue;
                    }
                    ready.extend(self.codes_ranked(qi));
                } else if let Some(taken) = self.finish(qi, action) {
                    done.extend(self.exclude_taken(&taken));
                }
            }
            if ready.is_empty() {
                break;
            }
            for taken in self.decide_fused(std::mem::take(&mut ready)) {
                done.extend(self.exclude_taken(&taken));
            }
            if done.is_empty() {
                break;
            }
        }
        // A matched seeding raft needs nothing more in memory (the database has it).
        self.queries
            .retain(|q| !q.decided || q.tried_with.is_some());
        self.forget_old_seeding_rafts();
        let now = self.now;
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

    /// Other open rounds lose a grow raft a decision took; the final actions of those
    /// that end because of it.
    fn exclude_taken(&mut self, taken: &Cand) -> Vec<(usize, Action)> {
        let timeout = Duration::from_millis(self.cfg.policy.request_timeout_ms);
        let now = self.now;
        let mut ended = vec![];
        for (oi, q) in self.queries.iter_mut().enumerate() {
            let Some(r) = q.round.as_mut() else { continue };
            let Some(i) = r.cands.iter().position(|c| c == taken) else {
                continue;
            };
            r.awaiting.remove(&i);
            if let Some(end) = r.policy.exclude(i).and_then(|a| r.follow(a, timeout, now)) {
                ended.push((oi, end));
            }
        }
        ended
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
        let Some(s) = q.codes.get(&(pass, dim)) else {
            warn!(raft = q.raft, pass, "no seeding code for this pass");
            return None;
        };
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
        let now = self.now;
        self.queries[qi]
            .round
            .as_mut()?
            .follow(action, timeout, now)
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
            .take(GUESS_RANKS)
            .map(|(c, d)| (cands[c].0.clone(), cands[c].1, d))
            .collect();
        let outcome = match action {
            Action::Decide(PolicyDecision {
                candidate,
                turned,
                distance,
                margin,
                passes,
            }) => Outcome::Decide {
                cand: cands[candidate].clone(),
                turned,
                distance,
                margin,
                passes,
            },
            Action::NoMatch { reason } => Outcome::NoMatch {
                reason,
                passes: round.policy.pass() + 1,
            },
            Action::Request { .. } => return None,
        };
        self.record(qi, n_in_window, ranking, outcome)
    }

    /// Store and publish a query's end (`ranking`: its nearest grow rafts, up to
    /// [`GUESS_RANKS`]); the grow raft it took, if it matched one.
    fn record(
        &mut self,
        qi: usize,
        n_in_window: usize,
        ranking: Vec<(String, u8, f32)>,
        outcome: Outcome,
    ) -> Option<Cand> {
        // JSON has no inf or NaN: one such entry would lose the stored ranking.
        let ranking: Vec<(String, u8, f32)> =
            ranking.into_iter().filter(|r| r.2.is_finite()).collect();
        let full: Vec<(Cand, f32)> = ranking
            .iter()
            .map(|(g, s, d)| ((g.clone(), *s), *d))
            .collect();
        let q = &mut self.queries[qi];
        let row = match outcome {
            Outcome::Decide {
                cand,
                turned,
                distance,
                margin,
                passes,
            } => {
                let (g, slot) = cand;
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
                    ranking: ranking.into_iter().take(RECORD_RANKS).collect(),
                }
            }
            Outcome::NoMatch { reason, passes } => {
                info!(
                    raft = q.raft,
                    reason, "no match; retried when other grow rafts appear"
                );
                DecisionRow {
                    raft: q.raft.clone(),
                    matched: None,
                    distance: ranking.first().map_or(f32::NAN, |r| r.2),
                    margin: f32::NAN,
                    passes,
                    reason,
                    decided_ms: now_ms(),
                    ranking: ranking.into_iter().take(RECORD_RANKS).collect(),
                }
            }
        };
        let key = keys::decision(&self.cfg.seeder, &row.raft);
        let msg = decision_message(&self.cfg.seeder, &row, q.seeded_ms).encode(&self.model);
        if let Err(e) = self.store.add_decision(&row, &key, &msg) {
            // Not stored, so not decided: the query is tried again once the database
            // takes writes, and nothing is published that a restart would not know.
            error!(raft = row.raft, "database: {e}; decisions paused");
            self.stats.database_error = Some(e.to_string());
            self.db_retry_at = Some(self.now + Duration::from_secs(10));
            return None;
        }
        if let Some(p) = self.pause_after_store {
            warn!(
                raft = row.raft,
                "decision stored; pausing {p:?} before publishing (test hook)"
            );
            std::thread::sleep(p);
        }
        self.stats.database_error = None;
        self.db_retry_at = None;
        q.decided = true;
        // A "no match" is tried again with other grow rafts; a match is final (a query
        // that matched after a "no match" must not be reopened by its old count).
        q.tried_with = row.matched.is_none().then_some(n_in_window);
        q.ranked = if row.matched.is_none() { full } else { vec![] };
        self.guesses_stale = true;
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

    /// Give the "no match" seeding rafts their best guesses, one grow raft each over the
    /// grow rafts still open to them (`ensemble::assign_ranked`), and store them. Where
    /// rafts are unsure between the same grow rafts, the one-to-one assignment is right
    /// more often than each raft's own nearest (docs/results.md).
    fn guess(&mut self) {
        if self.db_retry_at.is_some_and(|t| self.now < t) {
            return; // still stale: tried again once the database takes writes
        }
        let open: Vec<&Query> = self
            .queries
            .iter()
            .filter(|q| q.tried_with.is_some() && !q.ranked.is_empty())
            .collect();
        let rankings: Vec<Vec<(Cand, f32)>> = open
            .iter()
            .map(|q| {
                let left = |c: &Cand| !self.claimed.contains(c) && self.candidates.contains_key(c);
                q.ranked.iter().filter(|(c, _)| left(c)).cloned().collect()
            })
            .collect();
        let rows: Vec<GuessRow> = assign_ranked(&rankings)
            .into_iter()
            .zip(open.iter().zip(&rankings))
            .filter_map(|(guess, (q, ranked))| {
                let cand = guess?;
                let rank = ranked.iter().position(|(c, _)| *c == cand)?;
                Some(GuessRow {
                    raft: q.raft.clone(),
                    grower: cand.0,
                    slot: cand.1,
                    distance: ranked[rank].1,
                    rank: rank as u32 + 1,
                })
            })
            .collect();
        if let Err(e) = self.store.set_guesses(&rows) {
            // The old guesses may name grow rafts taken since: keep trying.
            warn!("database: {e} (guesses not stored; tried again in 10 s)");
            self.stats.database_error = Some(e.to_string());
            self.db_retry_at = Some(self.now + Duration::from_secs(10));
            return;
        }
        self.guesses_stale = false;
        self.stats.database_error = None;
        self.db_retry_at = None;
        if rows.len() as u64 != self.stats.guesses {
            info!(
                guesses = rows.len(),
                "best guesses stored for the seeding rafts without a decision"
            );
        }
        self.stats.guesses = rows.len() as u64;
    }

    /// A seeding image's alignment into the alarm (nqr_core::health).
    fn note_alignment(&mut self, seen: CaptureAlignment) {
        if let Some(problem) = self.alignment.note(seen) {
            error!(found = seen.found, fitted = seen.fitted, "{problem}");
        }
        self.stats.alignment = self.alignment.report();
    }

    pub fn write_status(&self) {
        if let Some(path) = &self.cfg.status_file {
            nqr_node::logging::write_status(path, &self.stats);
        }
    }
}
