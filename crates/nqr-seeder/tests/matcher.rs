//! The matcher as events in, effects out, on a clock the test moves: no network, no
//! models. Seeding codes and grower codes are made up so that one grow raft is the
//! seeding raft's twin and the others are far.

use std::time::{Duration, Instant};

use ndarray::Array2;
use nqr_core::RaftGrid;
use nqr_core::health::CaptureAlignment;
use nqr_core::policy::Dim;
use nqr_core::protocol::{self, Announce, CodeId, Codes, Growth, Message, RaftInfo, keys};
use nqr_core::quant::Quant;
use nqr_seeder::SeederConfig;
use nqr_seeder::matcher::{Effect, Encoded, Event, Matcher, SeedCodes};
use nqr_seeder::store::Store;

const MODEL: &str = "test-model";
const DAY: i64 = 86_400_000;
const T0: i64 = 1_765_000_000_000;

fn config(dir: &std::path::Path) -> SeederConfig {
    let text = include_str!("../../../deploy/seeder.toml");
    let mut cfg: SeederConfig = nqr_node::config::parse_toml(text).unwrap();
    cfg.database = dir.join("seeder.db");
    cfg.status_file = None;
    cfg.validate().unwrap();
    cfg
}

fn open(cfg: &SeederConfig, now: Instant) -> (Matcher, Vec<String>) {
    let store = Store::open(&cfg.database, MODEL).unwrap();
    Matcher::open(
        cfg.clone(),
        store,
        MODEL.into(),
        RaftGrid::new(8, 12).unwrap(),
        now,
    )
    .unwrap()
}

/// Raft `id`'s code for a pass: the same for the seeding raft and its grow raft.
fn code(id: u32, pass: u32, floats: usize) -> Vec<f32> {
    (0..floats)
        .map(|i| (((id * 7919 + pass * 104_729 + i as u32 * 31) % 97) as f32 / 97.0) - 0.5)
        .collect()
}

fn seeding(cfg: &SeederConfig, image: &str, id: u32, seeded_ms: i64) -> Event {
    let p = cfg.policy.core();
    let codes: SeedCodes = (0..p.max_passes())
        .map(|pass| {
            let dim = p.dim_of_pass(pass).unwrap();
            let c = code(id, pass, dim.floats());
            ((pass, dim), [c.clone(), c])
        })
        .collect();
    let features = [Array2::zeros((96, 4)), Array2::zeros((96, 4))];
    Event::Seeding {
        image: image.into(),
        seeded_ms,
        encoded: Ok(Encoded {
            seen: CaptureAlignment::from_scores(&[Some(0.9)]),
            raft: Some((features, codes, 0.9)),
            seeds: None,
        }),
    }
}

fn announce(grower: &str, slots: &[u8], captured_ms: i64) -> Event {
    let m = Message::Announce(Announce {
        grower: grower.into(),
        capture: 0,
        captured_ms,
        rafts: slots
            .iter()
            .map(|&slot| RaftInfo {
                slot,
                score: 0.9,
                centre: [0.0, 0.0],
            })
            .collect(),
    });
    Event::Payload(keys::announce(grower), m.encode(MODEL))
}

/// Grower codes of a pass; slot s holds raft `ids[s]`.
fn codes(grower: &str, ids: &[(u8, u32)], pass: u32, dim: Dim) -> Event {
    let m = Message::Codes(Codes {
        grower: grower.into(),
        format: Quant::F32,
        codes: ids
            .iter()
            .map(|&(slot, id)| {
                (
                    CodeId {
                        slot,
                        capture: 0,
                        pass: pass as u16,
                        floats: dim.floats() as u16,
                    },
                    code(id, pass, dim.floats()),
                )
            })
            .collect(),
    });
    let key = if pass == 0 {
        keys::codes(grower)
    } else {
        keys::request(grower)
    };
    Event::Payload(key, m.encode(MODEL))
}

/// Tick until the matcher publishes, answering its requests from `ids`; the decisions.
fn run_until_decided(
    m: &mut Matcher,
    cfg: &SeederConfig,
    now: &mut Instant,
    grower: &str,
    ids: &[(u8, u32)],
) -> Vec<protocol::Decision> {
    let d = run_ticks(m, cfg, now, grower, ids, 200, true);
    assert!(!d.is_empty(), "no decision after 100 s");
    d
}

/// `ticks` ticks of half a second (fewer with `stop`: until the matcher publishes),
/// answering its requests from `ids`; the decisions published.
fn run_ticks(
    m: &mut Matcher,
    cfg: &SeederConfig,
    now: &mut Instant,
    grower: &str,
    ids: &[(u8, u32)],
    ticks: usize,
    stop: bool,
) -> Vec<protocol::Decision> {
    let p = cfg.policy.core();
    let mut all = vec![];
    for _ in 0..ticks {
        *now += Duration::from_millis(500);
        let mut published = vec![];
        for e in m.handle(Event::Tick, *now) {
            match e {
                Effect::Request(g, bytes) => {
                    let Ok(Message::Request(r)) = protocol::decode(&bytes, MODEL) else {
                        panic!("not a request");
                    };
                    assert_eq!(g, grower);
                    for pass in r.wanted.iter().map(|w| u32::from(w.pass)) {
                        let dim = p.dim_of_pass(pass).unwrap();
                        m.handle(codes(grower, ids, pass, dim), *now);
                    }
                    m.handle(Event::RequestDone(g), *now);
                }
                Effect::Publish(key, bytes) => {
                    let Ok(Message::Decision(d)) = protocol::decode(&bytes, MODEL) else {
                        panic!("not a decision");
                    };
                    assert_eq!(key, keys::decision(&cfg.seeder, &d.raft));
                    m.handle(Event::Published(key, bytes), *now);
                    published.push(d);
                }
                Effect::AskGrowth(..) | Effect::EncodeCodes(..) => {}
            }
        }
        let any = !published.is_empty();
        all.extend(published);
        if stop && any {
            break;
        }
    }
    all
}

#[test]
fn the_twin_grow_raft_is_decided_once_and_stays_decided_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let mut now = Instant::now();
    let (mut m, taken) = open(&cfg, now);
    assert!(taken.is_empty());
    m.handle(seeding(&cfg, "0001.jpg", 42, T0), now);
    let ids = [(0, 1), (1, 42), (2, 3)];
    m.handle(announce("G001", &[0, 1, 2], T0 + 10 * DAY), now);
    m.handle(codes("G001", &ids, 0, Dim::F16), now);
    // Nothing is decided before the farm has settled.
    assert!(
        m.handle(Event::Tick, now)
            .iter()
            .all(|e| !matches!(e, Effect::Publish(..)))
    );
    let got = run_until_decided(&mut m, &cfg, &mut now, "G001", &ids);
    assert_eq!(got.len(), 1);
    let matched = got[0].matched.as_ref().expect("a match");
    assert_eq!((matched.grower.as_str(), matched.slot), ("G001", 1));
    assert_eq!(m.stats.matched, 1);
    assert_eq!(m.unpublished(), 0);
    drop(m);

    // Restarted: the image is known, nothing to publish or encode again, and a new
    // seeding raft that is the same grow raft's twin is not given it a second time.
    let (mut m, taken) = open(&cfg, now);
    assert_eq!(taken, ["0001.jpg"]);
    let first = m.handle(Event::Tick, now);
    assert!(first.is_empty(), "{first:?}");
    m.handle(seeding(&cfg, "0002.jpg", 42, T0 + DAY), now);
    m.handle(announce("G001", &[0, 1, 2], T0 + 10 * DAY), now);
    m.handle(codes("G001", &ids, 0, Dim::F16), now);
    let got = run_until_decided(&mut m, &cfg, &mut now, "G001", &ids);
    let again = got[0].matched.as_ref().map(|x| (x.grower.clone(), x.slot));
    assert_ne!(again, Some(("G001".into(), 1)), "{got:?}");
}

#[test]
fn retention_forgets_old_unmatched_grow_rafts_with_their_codes_and_growth() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let now = Instant::now();
    let (mut m, _) = open(&cfg, now);
    m.handle(seeding(&cfg, "0001.jpg", 42, T0), now);
    // First seen 20 days after the seeding raft: in no seeding raft's window (7-14 days).
    m.handle(announce("G002", &[4], T0 + 20 * DAY), now);
    // First seen 10 days after it: in the window of a seeding raft still open.
    m.handle(announce("G003", &[5], T0 + 10 * DAY), now);
    m.handle(codes("G002", &[(4, 7)], 0, Dim::F16), now);
    let g = Message::Growth(Growth {
        grower: "G002".into(),
        slot: 4,
        capture: 0,
        captured_ms: T0 + 20 * DAY,
        shares: vec![3; 96 * 25],
    });
    m.handle(Event::Payload(keys::growth("G002"), g.encode(MODEL)), now);
    assert_eq!(m.stats.candidates, 2);
    assert_eq!(m.stats.growth_received, 1);
    let reader = Store::open(&cfg.database, MODEL).unwrap();
    assert_eq!(reader.growth("G002", 4).unwrap().len(), 1);

    // A seeding image 30 days on keeps it (60 days by default) ...
    m.handle(seeding(&cfg, "0002.jpg", 43, T0 + 30 * DAY), now);
    assert_eq!(m.stats.forgotten_grow_rafts, 0);
    assert_eq!(reader.candidates().unwrap().len(), 2);
    // ... one 100 days on forgets it, in memory and in the database.
    m.handle(seeding(&cfg, "0003.jpg", 44, T0 + 100 * DAY), now);
    assert_eq!(m.stats.forgotten_grow_rafts, 1);
    let left = reader.candidates().unwrap();
    assert_eq!(
        left.len(),
        1,
        "the grow raft an open seeding raft may match stays"
    );
    assert_eq!(left[0].grower, "G003");
    assert!(reader.codes().unwrap().is_empty());
    assert!(reader.growth("G002", 4).unwrap().is_empty());
    // Seeding rafts still open keep everything, however old.
    let rows = reader.seeding().unwrap();
    assert_eq!(rows.len(), 3);
    assert!(rows.iter().all(|r| r.features.is_some()));
    assert_eq!(m.stats.forgotten_seeding_rafts, 0);
}

/// Matching by both, one seeding raft with seeds (raft 42) and four grow rafts whose
/// codes are in: slots 1 and 2 carry raft 42's codes both; only slot 2 will have its
/// plants (`TWIN_PLANTS`). By codes alone the tie goes to slot 1, or "no match".
const TWINS: [(u8, u32); 4] = [(0, 7), (1, 42), (2, 42), (3, 8)];
const TWIN_PLANTS: [(u8, u32); 4] = [(0, 7), (1, 9), (2, 42), (3, 8)];

fn fused_twins(dir: &std::path::Path, now: Instant) -> (SeederConfig, Matcher) {
    let mut cfg = config(dir);
    cfg.matching = nqr_seeder::config::Matching::Fused;
    let (mut m, _) = open(&cfg, now);
    m.handle(seeding_with_seeds(&cfg, "0001.jpg", 42, T0), now);
    m.handle(announce("G001", &[0, 1, 2, 3], T0 + 10 * DAY), now);
    m.handle(codes("G001", &TWINS, 0, Dim::F16), now);
    (cfg, m)
}

/// The plants come; the seeds' grow raft, slot 2, is decided.
fn plants_decide_the_twins(m: &mut Matcher, cfg: &SeederConfig, now: &mut Instant) {
    for (slot, plants) in TWIN_PLANTS {
        m.handle(growth_of("G001", slot, plants, T0 + 10 * DAY), *now);
    }
    let d = run_until_decided(m, cfg, now, "G001", &TWINS);
    let x = d[0]
        .matched
        .as_ref()
        .expect("matched once the plants are in");
    assert_eq!((x.grower.as_str(), x.slot), ("G001", 2), "{x:?}");
}

#[test]
fn matching_by_both_waits_for_the_plants_of_its_grow_rafts_before_deciding() {
    let dir = tempfile::tempdir().unwrap();
    let mut now = Instant::now();
    let (cfg, mut m) = fused_twins(dir.path(), now);
    // Every code asked and in, well past settling; the announced growth is not: no
    // decision by codes alone.
    let early = run_ticks(&mut m, &cfg, &mut now, "G001", &TWINS, 60, false);
    assert!(early.is_empty(), "{early:?}");
    assert!(m.stats.requests_sent > 0, "the codes' passes were asked");
    plants_decide_the_twins(&mut m, &cfg, &mut now);
}

#[test]
fn matching_by_both_tries_a_no_match_again_when_plants_come_late() {
    let dir = tempfile::tempdir().unwrap();
    let mut now = Instant::now();
    let (cfg, mut m) = fused_twins(dir.path(), now);
    // The growth never comes; given up on, the codes alone cannot tell slots 1 and 2 apart.
    let d = run_ticks(&mut m, &cfg, &mut now, "G001", &TWINS, 1000, true);
    assert!(d.len() == 1 && d[0].matched.is_none(), "{d:?}");
    assert!(m.stats.growth_missing > 0);
    // It comes after all: the raft is tried again and the seeds decide.
    plants_decide_the_twins(&mut m, &cfg, &mut now);
}

#[test]
fn the_status_keeps_each_growers_newest_capture_and_a_restart_starts_from_the_database() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let now = Instant::now();
    {
        let (mut m, _) = open(&cfg, now);
        m.handle(announce("G001", &[0], T0 + 10 * DAY), now);
        m.handle(announce("G001", &[0], T0 + 11 * DAY), now);
        m.handle(announce("G001", &[0], T0 + 9 * DAY), now); // late, older: not newer
        m.handle(announce("G002", &[], T0 + 5 * DAY), now); // an empty bench is heard too
        assert_eq!(
            last_captures(&m),
            [("G001", T0 + 11 * DAY), ("G002", T0 + 5 * DAY)]
        );
    }
    // Restarted: what the database knows, the capture its grow raft was first seen at.
    let (m, _) = open(&cfg, now);
    assert_eq!(last_captures(&m), [("G001", T0 + 10 * DAY)]);
}

fn last_captures(m: &Matcher) -> Vec<(&str, i64)> {
    let seen = &m.stats.last_capture_ms;
    seen.iter().map(|(g, t)| (g.as_str(), *t)).collect()
}

#[test]
fn a_seeding_raft_decided_no_match_after_retentions_cutoff_is_forgotten_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.policy.max_distance = Some(1e-6); // no grow raft is near enough: "no match"
    let mut now = Instant::now();
    let (mut m, _) = open(&cfg, now);
    m.handle(seeding(&cfg, "0001.jpg", 42, T0), now);
    // Seeded 100 days on: raft 42 is past retention's cutoff, but still open, so kept.
    m.handle(seeding(&cfg, "0002.jpg", 43, T0 + 100 * DAY), now);
    assert_eq!(m.stats.forgotten_seeding_rafts, 0);
    let ids = [(0, 7)];
    m.handle(announce("G001", &[0], T0 + 10 * DAY), now);
    m.handle(codes("G001", &ids, 0, Dim::F16), now);
    let d = run_until_decided(&mut m, &cfg, &mut now, "G001", &ids);
    assert!(
        d.iter()
            .any(|d| d.raft == "S00/0001" && d.matched.is_none()),
        "{d:?}"
    );
    // Forgotten with its decision, not whenever the next seeding image comes.
    assert_eq!(m.stats.forgotten_seeding_rafts, 1);
    assert_eq!(m.stats.open, 1, "raft 43 waits for its own window");
}

#[test]
fn hostile_payloads_are_dropped_and_counted_by_reason() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let now = Instant::now();
    let (mut m, _) = open(&cfg, now);
    // Another grower's announcement under G001's key, garbage, and growth of another grid.
    let Event::Payload(_, foreign) = announce("G007", &[0], T0) else {
        unreachable!()
    };
    m.handle(Event::Payload(keys::announce("G001"), foreign), now);
    m.handle(
        Event::Payload(keys::codes("G001"), b"NQR\x01junk".to_vec()),
        now,
    );
    let g = Message::Growth(Growth {
        grower: "G001".into(),
        slot: 0,
        capture: 0,
        captured_ms: T0,
        shares: vec![0; 25],
    });
    m.handle(Event::Payload(keys::growth("G001"), g.encode(MODEL)), now);
    assert_eq!(m.stats.bad_messages, 3);
    assert_eq!(m.stats.dropped.get("key"), Some(&1));
    assert_eq!(m.stats.candidates, 0);
    assert_eq!(m.stats.growth_received, 0);
}

#[test]
fn two_rafts_deciding_on_one_grow_raft_in_the_same_tick_do_not_both_get_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let mut now = Instant::now();
    let (mut m, _) = open(&cfg, now);
    // Two seeding rafts that look alike: both are nearest to slot 1.
    m.handle(seeding(&cfg, "0001.jpg", 42, T0), now);
    m.handle(seeding(&cfg, "0002.jpg", 42, T0 + 1000), now);
    let ids = [(0, 1), (1, 42), (2, 3)];
    m.handle(announce("G001", &[0, 1, 2], T0 + 10 * DAY), now);
    m.handle(codes("G001", &ids, 0, Dim::F16), now);
    let mut decided = vec![];
    for _ in 0..10 {
        decided.extend(run_until_decided(&mut m, &cfg, &mut now, "G001", &ids));
        if decided.len() == 2 {
            break;
        }
    }
    assert_eq!(decided.len(), 2, "{decided:?}");
    let matched: Vec<_> = decided
        .iter()
        .filter_map(|d| d.matched.as_ref().map(|x| (x.grower.clone(), x.slot)))
        .collect();
    let mut unique = matched.clone();
    unique.dedup();
    assert_eq!(
        matched.len(),
        unique.len(),
        "one grow raft, two origins: {decided:?}"
    );
    assert!(matched.contains(&("G001".into(), 1)));
}

/// Seeds of raft `id`: 120 points over an 8 x 12 raft, its own.
fn seeds_of(id: u32) -> Vec<(f64, f64)> {
    (0..120u32)
        .map(|k| {
            let h = |s: u32| {
                ((id.wrapping_mul(2_654_435_761) ^ (k * 40_503 + s)).wrapping_mul(2_246_822_519)
                    % 10_000) as f64
                    / 10_000.0
            };
            (12.0 * h(1), 8.0 * h(2))
        })
        .collect()
}

/// Growth of a grow raft whose plants stand where raft `id`'s seeds fell.
fn growth_of(grower: &str, slot: u8, id: u32, captured_ms: i64) -> Event {
    growth_of_all(grower, slot, &[id], captured_ms)
}

/// Growth of a grow raft with plants where the seeds of all rafts `ids` fell.
fn growth_of_all(grower: &str, slot: u8, ids: &[u32], captured_ms: i64) -> Event {
    let mut shares = vec![0u8; 96 * 25];
    for (u, v) in ids.iter().flat_map(|&id| seeds_of(id)) {
        let cell = v as usize * 12 + u as usize;
        let (i, j) = ((v.fract() * 5.0) as usize, (u.fract() * 5.0) as usize);
        shares[cell * 25 + i * 5 + j] = 200;
    }
    let m = Message::Growth(Growth {
        grower: grower.into(),
        slot,
        capture: 0,
        captured_ms,
        shares,
    });
    Event::Payload(keys::growth(grower), m.encode(MODEL))
}

fn seeding_with_seeds(cfg: &SeederConfig, image: &str, id: u32, seeded_ms: i64) -> Event {
    let Event::Seeding {
        image,
        seeded_ms,
        encoded: Ok(mut e),
    } = seeding(cfg, image, id, seeded_ms)
    else {
        unreachable!()
    };
    e.seeds = Some(seeds_of(id));
    Event::Seeding {
        image,
        seeded_ms,
        encoded: Ok(e),
    }
}

/// Tick for `secs`; the decisions published (no codes may be asked for).
fn tick_seed_plant(m: &mut Matcher, now: &mut Instant, secs: u64) -> Vec<protocol::Decision> {
    let mut out = vec![];
    for _ in 0..secs * 2 {
        *now += Duration::from_millis(500);
        for e in m.handle(Event::Tick, *now) {
            match e {
                Effect::Publish(key, bytes) => {
                    let Ok(Message::Decision(d)) = protocol::decode(&bytes, MODEL) else {
                        panic!("not a decision");
                    };
                    m.handle(Event::Published(key, bytes), *now);
                    out.push(d);
                }
                Effect::Request(..) => panic!("matching by seeds asks no codes"),
                Effect::AskGrowth(..) | Effect::EncodeCodes(..) => {}
            }
        }
    }
    out
}

#[test]
fn matching_by_seeds_finds_the_grow_raft_whose_plants_stand_where_the_seeds_fell() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.matching = nqr_seeder::config::Matching::SeedPlant;
    let mut now = Instant::now();
    let (mut m, _) = open(&cfg, now);
    m.handle(seeding_with_seeds(&cfg, "0001.jpg", 42, T0), now);
    // A seeding raft whose seeds were not found is never decided by seeds.
    m.handle(seeding(&cfg, "0002.jpg", 43, T0), now);
    let at = T0 + 10 * DAY;
    m.handle(announce("G001", &[0, 1, 2], at), now);
    // No growth yet: nothing to decide on.
    assert!(tick_seed_plant(&mut m, &mut now, 12).is_empty());
    for (slot, id) in [(0, 7), (1, 42), (2, 9)] {
        m.handle(growth_of("G001", slot, id, at), now);
    }
    let d = tick_seed_plant(&mut m, &mut now, 3);
    assert_eq!(d.len(), 1, "{d:?}");
    let x = d[0].matched.as_ref().expect("matched");
    assert_eq!((x.grower.as_str(), x.slot, x.passes), ("G001", 1, 1));
    assert!(x.distance < 0.1 && x.margin > 0.3, "{x:?}");
    assert!(
        tick_seed_plant(&mut m, &mut now, 5).is_empty(),
        "decided once"
    );
    assert_eq!(m.stats.requests_sent, 0);
}

#[test]
fn matching_by_seeds_waits_when_unsure_and_resumes_from_the_database_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.matching = nqr_seeder::config::Matching::SeedPlant;
    cfg.seed_plant_margin = 0.3;
    let mut now = Instant::now();
    {
        let (mut m, _) = open(&cfg, now);
        m.handle(seeding_with_seeds(&cfg, "0001.jpg", 42, T0), now);
        let at = T0 + 10 * DAY;
        m.handle(announce("G001", &[0, 1], at), now);
        // Two grow rafts alike (both raft 5's plants), neither this raft's: no match.
        m.handle(growth_of("G001", 0, 5, at), now);
        m.handle(growth_of("G001", 1, 5, at), now);
        let d = tick_seed_plant(&mut m, &mut now, 12);
        assert_eq!(d.len(), 1);
        assert!(d[0].matched.is_none(), "{d:?}");
    }
    // Restarted, the seeds come back from the database; a new grow raft is its own.
    let (mut m, _) = open(&cfg, now);
    let at = T0 + 11 * DAY;
    m.handle(announce("G002", &[3], at), now);
    m.handle(growth_of("G002", 3, 42, at), now);
    let d = tick_seed_plant(&mut m, &mut now, 12);
    assert_eq!(d.len(), 1, "{d:?}");
    let x = d[0].matched.as_ref().expect("matched after the restart");
    assert_eq!((x.grower.as_str(), x.slot), ("G002", 3));
}

#[test]
fn matching_by_both_lets_the_seeds_decide_between_grow_rafts_the_codes_cannot_tell_apart() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.matching = nqr_seeder::config::Matching::Fused;
    let mut now = Instant::now();
    let (mut m, _) = open(&cfg, now);
    m.handle(seeding_with_seeds(&cfg, "0001.jpg", 42, T0), now);
    let at = T0 + 10 * DAY;
    // Slots 1 and 2 carry raft 42's codes both; only slot 2 has its plants. By codes
    // alone, the tie goes to slot 1.
    let ids = [(0, 7), (1, 42), (2, 42), (3, 8)];
    m.handle(announce("G001", &[0, 1, 2, 3], at), now);
    for (slot, plants) in [(0, 7), (1, 9), (2, 42), (3, 8)] {
        m.handle(growth_of("G001", slot, plants, at), now);
    }
    m.handle(codes("G001", &ids, 0, Dim::F16), now);
    let d = run_until_decided(&mut m, &cfg, &mut now, "G001", &ids);
    assert_eq!(d.len(), 1, "{d:?}");
    let x = d[0].matched.as_ref().expect("matched");
    assert_eq!((x.grower.as_str(), x.slot), ("G001", 2), "{x:?}");
    assert!(x.margin >= cfg.fused_margin && x.passes > 1, "{x:?}");
    assert!(
        m.stats.requests_sent > 0,
        "the codes are asked as for codes"
    );
    // One decision is too few to learn from: codes and seeds count the same.
    assert_eq!(m.stats.fused_weights, Some(Default::default()));

    // A seeding raft whose seeds were not found is decided by its codes alone.
    let dir2 = tempfile::tempdir().unwrap();
    let mut cfg2 = config(dir2.path());
    cfg2.matching = nqr_seeder::config::Matching::Fused;
    let (mut m, _) = open(&cfg2, now);
    m.handle(seeding(&cfg2, "0002.jpg", 43, T0), now);
    // Twelve grow rafts: enough for a spread to measure the margin against.
    let ids: Vec<(u8, u32)> = (0..12u8)
        .map(|s| (s, if s == 1 { 43 } else { 60 + u32::from(s) }))
        .collect();
    let slots: Vec<u8> = ids.iter().map(|x| x.0).collect();
    m.handle(announce("G002", &slots, at), now);
    m.handle(codes("G002", &ids, 0, Dim::F16), now);
    let d = run_until_decided(&mut m, &cfg2, &mut now, "G002", &ids);
    let x = d[0].matched.as_ref().unwrap_or_else(|| panic!("{d:?}"));
    assert_eq!((x.grower.as_str(), x.slot), ("G002", 1), "{x:?}");
}

#[test]
fn a_no_match_is_tried_again_once_another_decision_takes_its_rival() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.matching = nqr_seeder::config::Matching::Fused;
    let mut now = Instant::now();
    let (mut m, _) = open(&cfg, now);
    // Slots 1 and 2 carry raft 42's codes both; only slot 2 has its plants. Seeding raft
    // 0002 has 42's codes and no seeds: it cannot tell slot 1 from slot 2. The other
    // rafts' made-up codes are far from 42's (some of 60-120 lie close).
    let at = T0 + 10 * DAY;
    let far = [62, 0, 0, 80, 116, 76, 101, 66, 90, 91, 102, 112];
    let ids: Vec<(u8, u32)> = (0..12u8)
        .map(|s| {
            (
                s,
                if s == 1 || s == 2 {
                    42
                } else {
                    far[usize::from(s)]
                },
            )
        })
        .collect();
    let slots: Vec<u8> = ids.iter().map(|x| x.0).collect();
    m.handle(seeding(&cfg, "0002.jpg", 42, T0), now);
    m.handle(announce("G001", &slots, at), now);
    for &(slot, id) in &ids {
        m.handle(
            growth_of("G001", slot, if slot == 1 { 9 } else { id }, at),
            now,
        );
    }
    m.handle(codes("G001", &ids, 0, Dim::F16), now);
    let d = run_until_decided(&mut m, &cfg, &mut now, "G001", &ids);
    assert!(d.len() == 1 && d[0].matched.is_none(), "{d:?}");
    // Seeding raft 0001, with 42's seeds too, takes slot 2 by its plants; then 0002,
    // with slot 2 gone, has one grow raft with its codes left.
    m.handle(seeding_with_seeds(&cfg, "0001.jpg", 42, T0 + 1000), now);
    let mut decided = vec![];
    while decided.len() < 2 {
        decided.extend(run_until_decided(&mut m, &cfg, &mut now, "G001", &ids));
    }
    let slot_of = |raft: &str| {
        let d = decided.iter().find(|d| d.raft.contains(raft));
        d.and_then(|d| d.matched.as_ref()).map(|x| x.slot)
    };
    assert_eq!(
        (slot_of("0001"), slot_of("0002")),
        (Some(2), Some(1)),
        "{decided:?}"
    );
}

#[test]
fn rafts_without_a_decision_are_guessed_one_grow_raft_each() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.matching = nqr_seeder::config::Matching::SeedPlant;
    cfg.seed_plant_margin = 0.95; // nothing is sure enough: every raft waits as "no match"
    let mut now = Instant::now();
    let guesses = |cfg: &SeederConfig| {
        let rows = Store::open(&cfg.database, MODEL)
            .unwrap()
            .guesses()
            .unwrap();
        let g: Vec<(String, u8, u32)> = rows
            .into_iter()
            .map(|g| {
                (
                    g.raft.rsplit('/').next().unwrap().to_string(),
                    g.slot,
                    g.rank,
                )
            })
            .collect();
        g
    };
    let want = vec![("0001".to_string(), 0, 1), ("0002".to_string(), 1, 2)];
    {
        let (mut m, _) = open(&cfg, now);
        m.handle(seeding_with_seeds(&cfg, "0001.jpg", 42, T0), now);
        m.handle(seeding_with_seeds(&cfg, "0002.jpg", 43, T0), now);
        let at = T0 + 10 * DAY;
        m.handle(announce("G001", &[0, 1], at), now);
        // Slot 0 has the plants of both rafts, slot 1 those of raft 43 among others': both
        // seeding rafts are nearest slot 0, and only raft 43 has another grow raft near.
        m.handle(growth_of_all("G001", 0, &[42, 43], at), now);
        m.handle(growth_of_all("G001", 1, &[43, 44, 45], at), now);
        let d = tick_seed_plant(&mut m, &mut now, 12);
        assert!(
            d.len() == 2 && d.iter().all(|d| d.matched.is_none()),
            "{d:?}"
        );
        let store = Store::open(&cfg.database, MODEL).unwrap();
        let nearest: Vec<u8> = store
            .decisions()
            .unwrap()
            .iter()
            .map(|d| d.ranking[0].1)
            .collect();
        assert_eq!(nearest, vec![0, 0], "each raft's own nearest is slot 0");
        assert_eq!(guesses(&cfg), want);
        assert_eq!(m.stats.guesses, 2);
    }
    // Restarted, the guesses are made again from the stored rankings at the first tick,
    // before any raft is ranked again (that waits for settle_s).
    Store::open(&cfg.database, MODEL)
        .unwrap()
        .set_guesses(&[])
        .unwrap();
    {
        let (mut m, _) = open(&cfg, now);
        m.handle(Event::Tick, now);
        assert_eq!(guesses(&cfg), want);
    }
    // With a lower margin, a grow raft that then matches raft 42 leaves raft 43 its own
    // nearest.
    cfg.seed_plant_margin = 0.2;
    let (mut m, _) = open(&cfg, now);
    let at = T0 + 11 * DAY;
    m.handle(announce("G002", &[3], at), now);
    m.handle(growth_of("G002", 3, 42, at), now);
    let d = tick_seed_plant(&mut m, &mut now, 12);
    let x = d.iter().find_map(|d| d.matched.as_ref());
    assert_eq!(
        x.map(|x| (x.grower.as_str(), x.slot)),
        Some(("G002", 3)),
        "{d:?}"
    );
    assert_eq!(guesses(&cfg), vec![("0002".to_string(), 0, 1)]);
    assert_eq!(m.stats.guesses, 1);
}
