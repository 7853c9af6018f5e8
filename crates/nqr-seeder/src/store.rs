//! The seeder's database (SQLite, WAL): seeding rafts with their features and seeds,
//! the grow rafts heard of, every code and growth message received, and decisions. A restart reloads it all, so
//! no decision is lost and open queries resume where they were: the running
//! distances are the codes' distances, recomputed from what is stored.

use std::path::Path;

use ndarray::Array2;
use nqr_core::protocol::CodeId;
use rusqlite::{Connection, OptionalExtension, params};

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS seeding_rafts (
    raft TEXT PRIMARY KEY, image TEXT NOT NULL UNIQUE, seeded_ms INTEGER NOT NULL,
    score REAL, cells INTEGER, dim INTEGER, features BLOB, reason TEXT);
CREATE TABLE IF NOT EXISTS candidates (
    grower TEXT NOT NULL, slot INTEGER NOT NULL, capture INTEGER NOT NULL,
    captured_ms INTEGER NOT NULL, score REAL NOT NULL, PRIMARY KEY (grower, slot));
CREATE TABLE IF NOT EXISTS codes (
    grower TEXT NOT NULL, slot INTEGER NOT NULL, capture INTEGER NOT NULL,
    pass INTEGER NOT NULL, floats INTEGER NOT NULL, code BLOB NOT NULL,
    PRIMARY KEY (grower, slot, capture, pass, floats));
CREATE TABLE IF NOT EXISTS decisions (
    raft TEXT PRIMARY KEY, matched INTEGER NOT NULL, grower TEXT, slot INTEGER,
    capture INTEGER, turned INTEGER, distance REAL, margin REAL, passes INTEGER,
    reason TEXT, decided_ms INTEGER NOT NULL, ranking TEXT);
CREATE TABLE IF NOT EXISTS outbox (key TEXT PRIMARY KEY, payload BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS growth (
    grower TEXT NOT NULL, slot INTEGER NOT NULL, capture INTEGER NOT NULL,
    captured_ms INTEGER NOT NULL, shares BLOB NOT NULL, PRIMARY KEY (grower, slot, capture));
CREATE TABLE IF NOT EXISTS seeds (raft TEXT PRIMARY KEY, points BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS guesses (
    raft TEXT PRIMARY KEY, grower TEXT NOT NULL, slot INTEGER NOT NULL,
    distance REAL NOT NULL, rank INTEGER NOT NULL);
";

/// A seeding raft as stored: both readings' cell features, or why it was not aligned.
pub struct SeedingRow {
    pub raft: String,
    pub image: String,
    pub seeded_ms: i64,
    pub features: Option<[Array2<f32>; 2]>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CandidateRow {
    pub grower: String,
    pub slot: u8,
    pub capture: u32,
    pub captured_ms: i64,
    pub score: f32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DecisionRow {
    pub raft: String,
    pub matched: Option<(String, u8, u32, bool)>,
    pub distance: f32,
    pub margin: f32,
    pub passes: u32,
    pub reason: String,
    pub decided_ms: i64,
    /// The nearest grow rafts at the decision, best first: (grower, slot, distance).
    pub ranking: Vec<(String, u8, f32)>,
}

/// A "no match" seeding raft's best guess: the grow raft the rafts without a decision
/// are given, one each (`nqr_core::ensemble::assign_ranked`). Not a decision: nothing
/// is published, and the grow raft stays open to every seeding raft.
#[derive(Debug, Clone, PartialEq)]
pub struct GuessRow {
    pub raft: String,
    pub grower: String,
    pub slot: u8,
    /// The raft's distance to it, as in its ranking.
    pub distance: f32,
    /// Where it stands in the raft's own ranking (1: its nearest grow raft left).
    pub rank: u32,
}

pub struct Store {
    db: Connection,
}

fn blob(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn floats(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

type Sql<T> = rusqlite::Result<T>;

impl Store {
    /// Open (or create) the database; one made for another model version is refused.
    pub fn open(path: &Path, model: &str) -> anyhow::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        }
        let db = Connection::open(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let init = || -> Sql<Option<String>> {
            db.pragma_update(None, "journal_mode", "WAL")?;
            db.pragma_update(None, "synchronous", "NORMAL")?;
            db.execute_batch(SCHEMA)?;
            let got: Option<String> = db
                .query_row(
                    "SELECT value FROM meta WHERE key = 'model_version'",
                    [],
                    |r| r.get(0),
                )
                .optional()?;
            if got.is_none() {
                db.execute(
                    "INSERT INTO meta (key, value) VALUES ('model_version', ?1)",
                    [model],
                )?;
            }
            Ok(got)
        };
        match init().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))? {
            Some(v) if v != model => anyhow::bail!(
                "{}: made with models {v}, these are {model}; move it aside to start afresh",
                path.display()
            ),
            _ => Ok(Self { db }),
        }
    }

    /// The daemon's open: a database made with other models (codes of other networks,
    /// which must not be compared with these) is renamed aside, to
    /// `<file>.models-<its models>`, and a new one started; the log says where it went.
    pub fn open_moving_aside(path: &Path, model: &str) -> anyhow::Result<Self> {
        let old = Self::model_of(path)?;
        if let Some(old) = old.filter(|o| o != model) {
            let aside = nqr_node::aside::free_names(&[path], &old).remove(0);
            std::fs::rename(path, &aside).map_err(|e| {
                anyhow::anyhow!("{}: made with models {old}, these are {model}, and it cannot be moved aside: {e}", path.display())
            })?;
            tracing::error!(
                database = %path.display(),
                kept = %aside.display(),
                "the database was made with models {old}, these are {model}: kept aside, starting afresh"
            );
        }
        Self::open(path, model)
    }

    /// The models a database was made with (None: no database, or none recorded yet).
    /// Its last connection closed, SQLite has folded the WAL into the file.
    fn model_of(path: &Path) -> anyhow::Result<Option<String>> {
        if !path.exists() {
            return Ok(None);
        }
        let db = Connection::open(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        // No meta table: a file that is not (yet) ours; Store::open says what is wrong.
        Ok(Self { db }.model().unwrap_or(None))
    }

    /// The model identity the database was made with.
    pub fn model(&self) -> Sql<Option<String>> {
        self.db
            .query_row(
                "SELECT value FROM meta WHERE key = 'model_version'",
                [],
                |r| r.get(0),
            )
            .optional()
    }

    /// Open an existing database to read only, beside a running daemon (WAL readers do
    /// not block it): nothing is created or changed.
    pub fn open_read_only(path: &Path) -> anyhow::Result<Self> {
        if !path.exists() {
            anyhow::bail!(
                "{}: no database; has the seeder run with this configuration?",
                path.display()
            );
        }
        let db = Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
            .and_then(|db| {
                db.query_row("SELECT COUNT(*) FROM meta", [], |_| Ok(()))?;
                Ok(db)
            })
            .map_err(|e| {
                anyhow::anyhow!(
                    "{}: {e} (not a seeder's database, or not readable by this user: run as root or as nqr)",
                    path.display()
                )
            })?;
        Ok(Self { db })
    }

    pub fn add_seeding(&self, row: &SeedingRow) -> Sql<()> {
        let (cells, dim, data) = match &row.features {
            Some([a, b]) => {
                let mut v: Vec<f32> = a.iter().copied().collect();
                v.extend(b.iter().copied());
                (
                    Some(a.nrows() as i64),
                    Some(a.ncols() as i64),
                    Some(blob(&v)),
                )
            }
            None => (None, None, None),
        };
        self.db.execute(
            "INSERT OR REPLACE INTO seeding_rafts (raft, image, seeded_ms, cells, dim, features)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![row.raft, row.image, row.seeded_ms, cells, dim, data],
        )?;
        Ok(())
    }

    pub fn seeding(&self) -> Sql<Vec<SeedingRow>> {
        let mut st = self.db.prepare(
            "SELECT raft, image, seeded_ms, cells, dim, features FROM seeding_rafts ORDER BY raft",
        )?;
        let rows = st.query_map([], |r| {
            let cells: Option<i64> = r.get(3)?;
            let dim: Option<i64> = r.get(4)?;
            let data: Option<Vec<u8>> = r.get(5)?;
            let features = match (cells, dim, data) {
                (Some(c), Some(d), Some(b)) if b.len() == 2 * 4 * (c * d) as usize => {
                    let v = floats(&b);
                    let (c, d) = (c as usize, d as usize);
                    let half = c * d;
                    Array2::from_shape_vec((c, d), v[..half].to_vec())
                        .ok()
                        .zip(Array2::from_shape_vec((c, d), v[half..].to_vec()).ok())
                        .map(|(a, b)| [a, b])
                }
                _ => None,
            };
            Ok(SeedingRow {
                raft: r.get(0)?,
                image: r.get(1)?,
                seeded_ms: r.get(2)?,
                features,
            })
        })?;
        rows.collect()
    }

    /// Run `f`'s reads on one snapshot of the database (a read transaction: in WAL mode
    /// the daemon's writes meanwhile are not seen), so that they agree with each other.
    pub fn snapshot<T>(&self, f: impl FnOnce(&Self) -> anyhow::Result<T>) -> anyhow::Result<T> {
        self.db.execute_batch("BEGIN DEFERRED")?;
        let out = f(self);
        let _ = self.db.execute_batch("COMMIT");
        out
    }

    /// (raft, seeded_ms, whether its features are kept) of every seeding raft, without
    /// reading the features. Retention drops a matched raft's features.
    pub fn seeding_summary(&self) -> Sql<Vec<(String, i64, bool)>> {
        let mut st = self.db.prepare(
            "SELECT raft, seeded_ms, features IS NOT NULL FROM seeding_rafts ORDER BY raft",
        )?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        rows.collect()
    }

    /// Keep the earliest capture of each grow raft; true when the row is new or changed.
    pub fn add_candidate(&self, c: &CandidateRow) -> Sql<bool> {
        let n = self.db.execute(
            "INSERT INTO candidates (grower, slot, capture, captured_ms, score) VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT (grower, slot) DO UPDATE SET capture = excluded.capture,
                 captured_ms = excluded.captured_ms, score = excluded.score
             WHERE excluded.capture < candidates.capture",
            params![c.grower, c.slot, c.capture, c.captured_ms, f64::from(c.score)],
        )?;
        Ok(n > 0)
    }

    pub fn candidates(&self) -> Sql<Vec<CandidateRow>> {
        let mut st = self
            .db
            .prepare("SELECT grower, slot, capture, captured_ms, score FROM candidates ORDER BY grower, slot")?;
        let rows = st.query_map([], |r| {
            Ok(CandidateRow {
                grower: r.get(0)?,
                slot: r.get(1)?,
                capture: r.get(2)?,
                captured_ms: r.get(3)?,
                score: r.get::<_, f64>(4)? as f32,
            })
        })?;
        rows.collect()
    }

    pub fn add_code(&self, grower: &str, id: &CodeId, code: &[f32]) -> Sql<()> {
        self.db.execute(
            "INSERT OR IGNORE INTO codes (grower, slot, capture, pass, floats, code) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![grower, id.slot, id.capture, id.pass, id.floats, blob(code)],
        )?;
        Ok(())
    }

    /// Forget a grow raft's codes (it is matched: nothing more is asked of it).
    pub fn delete_codes(&self, grower: &str, slot: u8) -> Sql<()> {
        self.db.execute(
            "DELETE FROM codes WHERE grower = ?1 AND slot = ?2",
            params![grower, slot],
        )?;
        Ok(())
    }

    /// Forget a grow raft never matched: its row, codes and growth.
    pub fn forget_grow_raft(&self, grower: &str, slot: u8) -> Sql<()> {
        let tx = self.db.unchecked_transaction()?;
        for table in ["candidates", "codes", "growth"] {
            tx.execute(
                &format!("DELETE FROM {table} WHERE grower = ?1 AND slot = ?2"),
                params![grower, slot],
            )?;
        }
        tx.commit()
    }

    /// Retention: growth captured before `cutoff_ms`, except of grow rafts still
    /// waiting for a match; the cell features of seeding rafts matched, or found no
    /// match and seeded before `cutoff_ms` (no round needs them again).
    pub fn prune(&self, cutoff_ms: i64) -> Sql<()> {
        let tx = self.db.unchecked_transaction()?;
        tx.execute(
            "DELETE FROM growth WHERE captured_ms < ?1 AND NOT EXISTS (
                 SELECT 1 FROM candidates c WHERE c.grower = growth.grower AND c.slot = growth.slot
                 AND NOT EXISTS (SELECT 1 FROM decisions d
                     WHERE d.matched = 1 AND d.grower = c.grower AND d.slot = c.slot))",
            [cutoff_ms],
        )?;
        tx.execute(
            "UPDATE seeding_rafts SET features = NULL WHERE features IS NOT NULL AND raft IN (
                 SELECT d.raft FROM decisions d WHERE d.matched = 1
                 OR (d.matched = 0 AND seeding_rafts.seeded_ms < ?1))",
            [cutoff_ms],
        )?;
        // Seeds go with the features: no round needs them again.
        tx.execute(
            "DELETE FROM seeds WHERE raft IN (SELECT raft FROM seeding_rafts WHERE features IS NULL)",
            [],
        )?;
        tx.commit()
    }

    pub fn codes(&self) -> Sql<Vec<(String, CodeId, Vec<f32>)>> {
        let mut st = self
            .db
            .prepare("SELECT grower, slot, capture, pass, floats, code FROM codes")?;
        let rows = st.query_map([], |r| {
            Ok((
                r.get(0)?,
                CodeId {
                    slot: r.get(1)?,
                    capture: r.get(2)?,
                    pass: r.get(3)?,
                    floats: r.get(4)?,
                },
                floats(&r.get::<_, Vec<u8>>(5)?),
            ))
        })?;
        rows.collect()
    }

    /// A seeding raft's seeds (u, v, raft frame) for seed-plant matching.
    pub fn add_seeds(&self, raft: &str, seeds: &[(f64, f64)]) -> Sql<()> {
        let v: Vec<f32> = seeds
            .iter()
            .flat_map(|&(u, v)| [u as f32, v as f32])
            .collect();
        self.db.execute(
            "INSERT OR REPLACE INTO seeds (raft, points) VALUES (?1, ?2)",
            params![raft, blob(&v)],
        )?;
        Ok(())
    }

    /// Every seeding raft's stored seeds.
    pub fn seeds(&self) -> Sql<std::collections::HashMap<String, Vec<(f64, f64)>>> {
        let mut st = self.db.prepare("SELECT raft, points FROM seeds")?;
        let rows = st.query_map([], |r| {
            let p = floats(&r.get::<_, Vec<u8>>(1)?);
            let seeds = p
                .chunks_exact(2)
                .map(|c| (f64::from(c[0]), f64::from(c[1])))
                .collect();
            Ok((r.get(0)?, seeds))
        })?;
        rows.collect()
    }

    /// One grow raft's growth at one capture (per cell and sub-patch, share x 255).
    pub fn add_growth(&self, g: &nqr_core::protocol::Growth) -> Sql<()> {
        self.db.execute(
            "INSERT OR REPLACE INTO growth (grower, slot, capture, captured_ms, shares) VALUES (?1, ?2, ?3, ?4, ?5)",
            params![g.grower, g.slot, g.capture, g.captured_ms, g.shares],
        )?;
        Ok(())
    }

    /// The slots of a grower's capture whose growth is stored.
    pub fn growth_slots(&self, grower: &str, capture: u32) -> Sql<Vec<u8>> {
        let mut st = self
            .db
            .prepare("SELECT slot FROM growth WHERE grower = ?1 AND capture = ?2 ORDER BY slot")?;
        let rows = st.query_map(params![grower, capture], |r| r.get(0))?;
        rows.collect()
    }

    /// A grow raft's growth series, first capture first.
    pub fn growth(&self, grower: &str, slot: u8) -> Sql<Vec<(u32, Vec<u8>)>> {
        let mut st = self.db.prepare(
            "SELECT capture, shares FROM growth WHERE grower = ?1 AND slot = ?2 ORDER BY capture",
        )?;
        let rows = st.query_map(params![grower, slot], |r| Ok((r.get(0)?, r.get(1)?)))?;
        rows.collect()
    }

    /// A decision with the message that publishes it, in one transaction: nothing is
    /// published that is not stored, and what is stored is published after a crash
    /// ([`Store::outbox`]) until [`Store::sent`].
    pub fn add_decision(&self, d: &DecisionRow, key: &str, message: &[u8]) -> Sql<()> {
        let (g, s, c, t) = match &d.matched {
            Some((g, s, c, t)) => (Some(g.as_str()), Some(*s), Some(*c), Some(*t)),
            None => (None, None, None, None),
        };
        let tx = self.db.unchecked_transaction()?;
        tx.execute(
            "INSERT OR REPLACE INTO decisions (raft, matched, grower, slot, capture, turned, distance, margin,
                 passes, reason, decided_ms, ranking) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12)",
            params![
                d.raft,
                d.matched.is_some(),
                g,
                s,
                c,
                t,
                f64::from(d.distance),
                f64::from(d.margin),
                d.passes,
                d.reason,
                d.decided_ms,
                serde_json::to_string(&d.ranking).unwrap_or_default()
            ],
        )?;
        tx.execute(
            "INSERT OR REPLACE INTO outbox (key, payload) VALUES (?1, ?2)",
            params![key, message],
        )?;
        tx.commit()
    }

    /// Replace every guess with these, in one transaction.
    pub fn set_guesses(&self, rows: &[GuessRow]) -> Sql<()> {
        let tx = self.db.unchecked_transaction()?;
        tx.execute("DELETE FROM guesses", [])?;
        for g in rows {
            tx.execute(
                "INSERT INTO guesses (raft, grower, slot, distance, rank) VALUES (?1, ?2, ?3, ?4, ?5)",
                params![g.raft, g.grower, g.slot, f64::from(g.distance), g.rank],
            )?;
        }
        tx.commit()
    }

    pub fn guesses(&self) -> Sql<Vec<GuessRow>> {
        let mut st = self
            .db
            .prepare("SELECT raft, grower, slot, distance, rank FROM guesses ORDER BY raft")?;
        let rows = st.query_map([], |r| {
            Ok(GuessRow {
                raft: r.get(0)?,
                grower: r.get(1)?,
                slot: r.get(2)?,
                distance: r.get::<_, f64>(3)? as f32,
                rank: r.get(4)?,
            })
        })?;
        rows.collect()
    }

    /// Decision messages stored but not yet published, oldest first.
    pub fn outbox(&self) -> Sql<Vec<(String, Vec<u8>)>> {
        let mut st = self
            .db
            .prepare("SELECT key, payload FROM outbox ORDER BY rowid")?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
        rows.collect()
    }

    /// `message` was published under `key` (a newer message for the key stays).
    pub fn sent(&self, key: &str, message: &[u8]) -> Sql<()> {
        self.db.execute(
            "DELETE FROM outbox WHERE key = ?1 AND payload = ?2",
            params![key, message],
        )?;
        Ok(())
    }

    /// Decisions made, and how many of them matched.
    pub fn decision_counts(&self) -> Sql<(u64, u64)> {
        self.db.query_row(
            "SELECT COUNT(*), COALESCE(SUM(matched), 0) FROM decisions",
            [],
            |r| Ok((r.get::<_, i64>(0)? as u64, r.get::<_, i64>(1)? as u64)),
        )
    }

    pub fn decisions(&self) -> Sql<Vec<DecisionRow>> {
        let mut st = self.db.prepare(
            "SELECT raft, matched, grower, slot, capture, turned, distance, margin, passes, reason, decided_ms,
                 ranking FROM decisions ORDER BY raft",
        )?;
        let rows = st.query_map([], |r| {
            let matched: bool = r.get(1)?;
            Ok(DecisionRow {
                raft: r.get(0)?,
                matched: if matched {
                    Some((r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?))
                } else {
                    None
                },
                distance: r.get::<_, Option<f64>>(6)?.unwrap_or(f64::NAN) as f32,
                margin: r.get::<_, Option<f64>>(7)?.unwrap_or(f64::NAN) as f32,
                passes: r.get(8)?,
                reason: r.get::<_, Option<String>>(9)?.unwrap_or_default(),
                decided_ms: r.get(10)?,
                ranking: r
                    .get::<_, Option<String>>(11)?
                    .and_then(|t| serde_json::from_str(&t).ok())
                    .unwrap_or_default(),
            })
        })?;
        rows.collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_database_of_other_models_is_kept_aside_never_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.sqlite");
        let seeded = |s: &Store, raft: &str| {
            s.add_seeding(&SeedingRow {
                raft: raft.into(),
                image: format!("{raft}.jpg"),
                seeded_ms: 1,
                features: None,
            })
            .unwrap()
        };
        seeded(
            &Store::open_moving_aside(&path, "nqr-0.2+aaa").unwrap(),
            "a",
        );
        // The same models: the same database.
        assert_eq!(
            Store::open_moving_aside(&path, "nqr-0.2+aaa")
                .unwrap()
                .seeding()
                .unwrap()
                .len(),
            1
        );
        // Other models: a new one, the old kept under its models' name.
        let s = Store::open_moving_aside(&path, "nqr-0.2+bbb").unwrap();
        assert!(s.seeding().unwrap().is_empty());
        seeded(&s, "b");
        drop(s);
        let aside = |name: &str| {
            Store::open(&dir.path().join(name), "x")
                .err()
                .map(|e| e.to_string())
        };
        assert!(
            aside("s.sqlite.models-nqr-0.2_aaa")
                .unwrap()
                .contains("made with models nqr-0.2+aaa")
        );
        // Back to the first models: the second set's database goes aside too, and the
        // first one kept aside is not overwritten by anything.
        Store::open_moving_aside(&path, "nqr-0.2+aaa").unwrap();
        assert!(
            aside("s.sqlite.models-nqr-0.2_bbb")
                .unwrap()
                .contains("nqr-0.2+bbb")
        );
        Store::open_moving_aside(&path, "nqr-0.2+ccc").unwrap();
        assert!(dir.path().join("s.sqlite.models-nqr-0.2_aaa.1").exists());
        let first = Store::open(
            &dir.path().join("s.sqlite.models-nqr-0.2_aaa"),
            "nqr-0.2+aaa",
        )
        .unwrap();
        assert_eq!(first.seeding().unwrap()[0].raft, "a");
    }

    #[test]
    fn what_is_stored_comes_back_after_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.sqlite");
        {
            let s = Store::open(&path, "m1").unwrap();
            let f = Array2::from_shape_fn((3, 2), |(i, j)| (i * 2 + j) as f32);
            s.add_seeding(&SeedingRow {
                raft: "S00/000001".into(),
                image: "000001.jpg".into(),
                seeded_ms: 5,
                features: Some([f.clone(), f + 1.0]),
            })
            .unwrap();
            let c = CandidateRow {
                grower: "G001".into(),
                slot: 3,
                capture: 2,
                captured_ms: 9,
                score: 0.9,
            };
            assert!(s.add_candidate(&c).unwrap());
            assert!(
                !s.add_candidate(&CandidateRow {
                    capture: 4,
                    ..c.clone()
                })
                .unwrap(),
                "later capture kept out"
            );
            assert!(
                s.add_candidate(&CandidateRow { capture: 1, ..c }).unwrap(),
                "earlier capture wins"
            );
            let id = CodeId {
                slot: 3,
                capture: 1,
                pass: 0,
                floats: 2,
            };
            s.add_code("G001", &id, &[0.5, -0.5]).unwrap();
            s.add_decision(
                &DecisionRow {
                    raft: "S00/000001".into(),
                    matched: Some(("G001".into(), 3, 1, true)),
                    distance: 0.2,
                    margin: 0.4,
                    passes: 2,
                    reason: String::new(),
                    decided_ms: 11,
                    ranking: vec![("G001".into(), 3, 0.2)],
                },
                "k/1",
                b"one",
            )
            .unwrap();
        }
        let s = Store::open(&path, "m1").unwrap();
        let seeding = s.seeding().unwrap();
        assert_eq!(seeding[0].features.as_ref().unwrap()[1][[2, 1]], 6.0);
        assert_eq!(s.candidates().unwrap()[0].capture, 1);
        assert_eq!(s.codes().unwrap()[0].2, vec![0.5, -0.5]);
        s.delete_codes("G001", 4).unwrap();
        assert_eq!(s.codes().unwrap().len(), 1, "another slot's codes stay");
        s.delete_codes("G001", 3).unwrap();
        assert!(s.codes().unwrap().is_empty());
        s.add_growth(&nqr_core::protocol::Growth {
            grower: "G001".into(),
            slot: 3,
            capture: 2,
            captured_ms: 0,
            shares: vec![1, 2],
        })
        .unwrap();
        assert_eq!(s.growth("G001", 3).unwrap(), vec![(2, vec![1, 2])]);
        assert_eq!(s.growth_slots("G001", 2).unwrap(), vec![3]);
        assert!(s.growth_slots("G001", 1).unwrap().is_empty());
        assert_eq!(
            s.decisions().unwrap()[0].matched,
            Some(("G001".into(), 3, 1, true))
        );
        // The decision's message waits in the outbox until it is sent.
        assert_eq!(
            s.outbox().unwrap(),
            vec![("k/1".to_string(), b"one".to_vec())]
        );
        s.sent("k/1", b"other").unwrap();
        assert_eq!(
            s.outbox().unwrap().len(),
            1,
            "a different message is not this one"
        );
        s.sent("k/1", b"one").unwrap();
        assert!(s.outbox().unwrap().is_empty());
        let e = Store::open(&path, "m2").err().unwrap().to_string();
        assert!(e.contains("made with models m1"), "{e}");
    }
}
