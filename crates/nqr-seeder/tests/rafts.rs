//! `nqr-seeder rafts`: the operator's view read from a seeder's database and status.

use ndarray::Array2;
use nqr_seeder::SeederConfig;
use nqr_seeder::rafts::{self, State};
use nqr_seeder::store::{CandidateRow, DecisionRow, GuessRow, SeedingRow, Store};

const DAY_MS: i64 = 86_400_000;

fn config(dir: &std::path::Path) -> SeederConfig {
    let text = include_str!("../../../deploy/seeder.toml");
    let mut cfg: SeederConfig = nqr_node::config::parse_toml(text).unwrap();
    cfg.database = dir.join("seeder.sqlite");
    cfg.status_file = Some(dir.join("status.json"));
    cfg.validate().unwrap();
    cfg
}

fn seeding(store: &Store, raft: &str, seeded_ms: i64, aligned: bool) {
    let f = Array2::<f32>::zeros((2, 3));
    store
        .add_seeding(&SeedingRow {
            raft: raft.into(),
            image: format!("/cam/{raft}.jpg"),
            seeded_ms,
            features: aligned.then(|| [f.clone(), f]),
        })
        .unwrap();
}

fn decision(store: &Store, raft: &str, matched: Option<(&str, u8)>, reason: &str) {
    let d = DecisionRow {
        raft: raft.into(),
        matched: matched.map(|(g, s)| (g.to_string(), s, 0, false)),
        distance: 0.4,
        margin: 0.3,
        passes: 2,
        reason: reason.into(),
        decided_ms: 0,
        ranking: vec![("G001".into(), 4, 0.4)],
    };
    store.add_decision(&d, &format!("k/{raft}"), b"m").unwrap();
}

/// Five seeding rafts, one in each state, three grow rafts, and a status with two problems.
fn five_rafts(cfg: &SeederConfig) {
    let t0 = 1_770_000_000_000;
    {
        let store = Store::open(&cfg.database, "m1").unwrap();
        seeding(&store, "S00/a", t0, true);
        seeding(&store, "S00/b", t0, true);
        seeding(&store, "S00/c", t0, true);
        seeding(&store, "S00/d", t0 + DAY_MS, true);
        seeding(&store, "S00/e", t0, false);
        decision(&store, "S00/a", Some(("G001", 4)), "");
        decision(&store, "S00/b", None, "margin 0.05 below 0.2");
        decision(
            &store,
            "S00/c",
            None,
            "no candidate answered in 10 pass(es)",
        );
        store
            .set_guesses(&[GuessRow {
                raft: "S00/b".into(),
                grower: "G002".into(),
                slot: 7,
                distance: 0.6,
                rank: 2,
            }])
            .unwrap();
        for (g, slot) in [("G001", 4), ("G002", 7), ("G003", 1)] {
            let c = CandidateRow {
                grower: g.into(),
                slot,
                capture: 0,
                captured_ms: t0 + 10 * DAY_MS,
                score: 0.9,
            };
            store.add_candidate(&c).unwrap();
        }
    }
    std::fs::write(
        cfg.status_file.as_ref().unwrap(),
        r#"{"alignment": {"problem": "the models do not fit this farm's images"},
            "bad_messages": 2, "dropped": {"model": 2}, "timeouts": 0}"#,
    )
    .unwrap();
}

#[test]
fn every_seeding_raft_is_shown_with_its_state_and_the_status_problems() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    five_rafts(&cfg);
    let r = rafts::read(&cfg).unwrap();
    let states: Vec<(&str, State)> = r.rafts.iter().map(|l| (l.raft.as_str(), l.state)).collect();
    assert_eq!(
        states,
        [
            ("S00/a", State::Matched),
            ("S00/b", State::Guess),
            ("S00/c", State::NoMatch),
            ("S00/d", State::Waiting),
            ("S00/e", State::NotAligned),
        ]
    );
    let (a, b) = (&r.rafts[0], &r.rafts[1]);
    assert_eq!(
        (a.grower.as_deref(), a.slot, a.margin),
        (Some("G001"), Some(4), Some(0.3))
    );
    assert_eq!(
        (b.grower.as_deref(), b.slot, b.rank),
        (Some("G002"), Some(7), Some(2))
    );
    assert!(
        b.note.starts_with("2nd of the grow rafts left"),
        "{}",
        b.note
    );
    // Seeded a day after the others: its window opens 7 days after (deploy/seeder.toml).
    assert!(
        r.rafts[3].note.contains("2026-02-10 02:40 to 2026-02-17"),
        "{}",
        r.rafts[3].note
    );
    assert_eq!(r.models.as_deref(), Some("m1"));
    let c = &r.counts;
    assert_eq!(
        (
            c.seeding_rafts,
            c.matched,
            c.guess,
            c.no_match,
            c.waiting,
            c.not_aligned
        ),
        (5, 1, 1, 1, 1, 1)
    );
    assert_eq!(r.problems.len(), 2, "{:?}", r.problems);
    assert!(
        r.problems[0].contains("do not fit") && r.problems[1].contains("model: 2"),
        "{:?}",
        r.problems
    );
    let text = r.text();
    assert!(
        text.contains("G002/7?")
            && text.contains("not aligned")
            && text.contains("problems:\n  - alignment"),
        "{text}"
    );
    assert_eq!(rafts::read(&cfg).unwrap().undecided().rafts.len(), 4);
    // The benches: which seeding raft each grow raft came from, as far as this seeder knows.
    let grow: Vec<_> = r
        .grow_rafts
        .iter()
        .map(|g| (g.grower.as_str(), g.slot, g.raft.as_deref(), g.state))
        .collect();
    assert_eq!(
        grow,
        [
            ("G001", 4, Some("S00/a"), Some(State::Matched)),
            ("G002", 7, Some("S00/b"), Some(State::Guess)),
            ("G003", 1, None, None),
        ]
    );
    let bench = r.bench_text("G002");
    assert!(
        bench.contains("1 grow rafts heard of, 0 matched, 1 with a best guess")
            && bench.contains("S00/b?"),
        "{bench}"
    );
    assert!(r.bench_text("G009").contains("no grow raft of G009"));
    let only = r.clone().only_grower("G001");
    assert_eq!((only.rafts.len(), only.grow_rafts.len()), (1, 1));

    // A status the daemon stopped rewriting says so; a missing one too.
    let old = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
    std::fs::File::options()
        .write(true)
        .open(cfg.status_file.as_ref().unwrap())
        .unwrap()
        .set_modified(old)
        .unwrap();
    let p = rafts::read(&cfg).unwrap().problems;
    assert!(p.iter().any(|p| p.contains("written 60 min ago")), "{p:?}");
    std::fs::remove_file(cfg.status_file.as_ref().unwrap()).unwrap();
    let p = rafts::read(&cfg).unwrap().problems;
    assert!(
        p.len() == 1 && p[0].contains("status.json") && p[0].contains("running"),
        "{p:?}"
    );
}

#[test]
fn a_missing_or_foreign_database_is_named_and_never_created() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    let e = rafts::read(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("seeder.sqlite") && e.contains("no database"),
        "{e}"
    );
    assert!(!cfg.database.exists());
    cfg.database = dir.path().join("not-a-db.sqlite");
    std::fs::write(
        &cfg.database,
        b"this is not SQLite, it is a text file of some length",
    )
    .unwrap();
    let e = rafts::read(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("not-a-db.sqlite") && e.contains("not a seeder's database"),
        "{e}"
    );
}

#[test]
fn the_page_shows_each_bench_slot_coloured_by_state_and_escapes_what_it_did_not_write() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    five_rafts(&cfg);
    {
        // A name no robot would have (names are checked on the wire): still never markup.
        let store = Store::open(&cfg.database, "m1").unwrap();
        seeding(&store, "S00/<i>x</i>", 1_770_000_000_000, true);
    }
    // G001's newest capture is 5 days behind G003's (quiet at 48 h), G002's 12 h.
    let t = 1_770_000_000_000 + 10 * DAY_MS;
    std::fs::write(
        cfg.status_file.as_ref().unwrap(),
        format!(
            r#"{{"alignment": {{"problem": "the models do not fit this farm's images"}},
            "bad_messages": 2, "dropped": {{"model": 2}},
            "last_capture_ms": {{"G001": {t}, "G002": {}, "G003": {}}}}}"#,
            t + 4 * DAY_MS + DAY_MS / 2,
            t + 5 * DAY_MS
        ),
    )
    .unwrap();
    let r = rafts::read(&cfg).unwrap();
    assert_eq!(r.problems.len(), 3, "{:?}", r.problems);
    assert!(
        r.problems[2].starts_with("1 of 3 growers quiet, no capture in the 48 h before the newest")
            && r.problems[2].contains("G001 (last 2026-02-12")
            && !r.problems[2].contains("G002"),
        "{:?}",
        r.problems
    );
    let page = nqr_seeder::page::html(&r, "2026-12-23 12:00:00");
    let row = |grower: &str| -> String {
        let at = page.find(&format!("<tr><th>{grower}</th>")).unwrap();
        page[at..at + page[at..].find("</tr>").unwrap()].to_string()
    };
    // Its newest capture, then slots 0..7 (the highest heard of, 7, sets the columns).
    let cells = |row: &str| row.matches("<td").count();
    assert_eq!((cells(&row("G001")), cells(&row("G003"))), (9, 9));
    assert!(
        row("G001").contains("<td class=\"quiet\">2026-02-12"),
        "{}",
        row("G001")
    );
    assert!(row("G002").contains("<td>2026-02-16"), "{}", row("G002"));
    let g1 = row("G001");
    assert_eq!(g1.matches("<td class=\"empty\"></td>").count(), 7, "{g1}");
    assert!(
        g1.contains("<td class=\"matched\" title=\"margin 0.300\">S00/a</td>"),
        "{g1}"
    );
    assert!(row("G002").contains("<td class=\"guess\" title=\"\">S00/b?</td>"));
    assert!(row("G003").contains("<td class=\"other\" title=\"\">-</td>"));
    assert!(
        page.contains("<div class=\"problems bad\"><b>3 problem(s)</b>")
            && page.contains("farm&#39;s images"),
        "{page}"
    );
    assert!(page.contains("6 seeding rafts"), "{page}");
    assert!(
        page.contains("S00/&lt;i&gt;x&lt;/i&gt;") && !page.contains("<i>x"),
        "{page}"
    );
    assert!(page.contains("written 2026-12-23 12:00:00 UTC"));
}
