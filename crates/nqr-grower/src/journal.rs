//! What a grower has published, kept across restarts, so that a restart sends nothing
//! again and encodes nothing again.
//!
//! `state_file` holds one JSON line per published capture, appended as it goes out: its
//! number, file, time, and each announced raft's slot, score, centre and homography. A
//! restarted grower replays its growth trackers from those homographies (warp and
//! background model, no raft or vertex network) and reads the cell features of its last
//! `keep_captures` captures, which answer requests for further passes, from
//! `<state_file>.features/<capture>`. A file not named by number keeps its number.
//! Every line names the models (`Manifest::model_id`) that made it: a state of other
//! models is kept aside and every capture encoded and published anew, since its
//! features and codes are not these models'.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use ndarray::Array2;
use serde::{Deserialize, Serialize};
use tracing::warn;

/// One announced raft as the journal keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RaftRecord {
    pub slot: u8,
    pub score: f32,
    pub centre: [f32; 2],
    /// Raft frame -> undistorted pixels, row-major (None: no growth was tracked).
    pub homography: Option<[f64; 9]>,
}

/// One published capture; `file` empty: only the highest number ever given.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    pub capture: u32,
    #[serde(default)]
    pub file: String,
    #[serde(default)]
    pub captured_ms: i64,
    #[serde(default)]
    pub rafts: Vec<RaftRecord>,
    /// The models that encoded it (the journal fills it in; None from older builds).
    #[serde(default)]
    pub model: Option<String>,
}

#[derive(Debug, Default)]
pub struct Journal {
    path: Option<PathBuf>,
    model: String,
    published: HashMap<String, Entry>,
    /// The highest capture number ever published, also of files since deleted: a
    /// number is never given twice.
    high: Option<u32>,
}

impl Journal {
    /// Read `path` (a missing file is an empty journal), keeping only the files still in
    /// `camera_dir`, and rewrite it so; `None`: a grower that keeps no state. A state
    /// written with other models than `model` is moved aside, features too, and the
    /// journal starts empty.
    pub fn open(path: Option<&Path>, camera_dir: &Path, model: &str) -> Self {
        let Some(path) = path else {
            return Self {
                model: model.to_string(),
                ..Self::default()
            };
        };
        let mut entries = vec![];
        match std::fs::read_to_string(path) {
            Ok(text) => {
                for line in text.lines().filter(|l| !l.is_empty()) {
                    match serde_json::from_str::<Entry>(line) {
                        Ok(e) => entries.push(e),
                        // A line cut by a crash mid-write, or not ours.
                        Err(err) => {
                            warn!(file = %path.display(), line, "grower state: line skipped ({err})")
                        }
                    }
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                warn!(file = %path.display(), "grower state unreadable ({e}): starting afresh")
            }
        }
        let mut j = Self {
            path: Some(path.to_path_buf()),
            model: model.to_string(),
            published: HashMap::new(),
            high: None,
        };
        if let Some(other) = entries.iter().find(|e| e.model.as_deref() != Some(model)) {
            let other = other.model.clone().unwrap_or_else(|| "unknown".into());
            j.move_aside(&other);
            entries.clear();
        }
        for e in entries {
            j.high = j.high.max(Some(e.capture));
            if !e.file.is_empty() && camera_dir.join(&e.file).is_file() {
                j.published.insert(e.file.clone(), e);
            }
        }
        j.rewrite();
        j.forget_features_except(&j.published.values().map(|e| e.capture).collect());
        j
    }

    /// Rename the state file and its features aside (`nqr_node::aside`), so that a
    /// state of other models is kept, not used.
    fn move_aside(&self, other: &str) {
        let (Some(path), Some(features)) = (&self.path, self.features_dir()) else {
            return;
        };
        let names = nqr_node::aside::free_names(&[path, &features], other);
        for (p, to) in [path, &features].into_iter().zip(&names) {
            if p.exists()
                && let Err(e) = std::fs::rename(p, to)
            {
                warn!(file = %p.display(), "cannot move the grower state aside: {e}");
            }
        }
        warn!(
            file = %path.display(),
            kept = %names[0].display(),
            "grower state of models {other}, these are {}: kept aside; every capture is encoded and published anew",
            self.model
        );
    }

    fn rewrite(&self) {
        let Some(path) = &self.path else { return };
        let mut entries: Vec<&Entry> = self.published.values().collect();
        entries.sort_by_key(|e| (e.capture, e.file.clone()));
        let mut text = String::new();
        for e in entries {
            text += &serde_json::to_string(e).expect("entry as JSON");
            text.push('\n');
        }
        if let Some(h) = self.high {
            let m = Entry {
                model: Some(self.model.clone()),
                ..mark(h)
            };
            text += &serde_json::to_string(&m).expect("entry as JSON");
            text.push('\n');
        }
        let tmp = path.with_extension("tmp");
        if let Err(e) = std::fs::write(&tmp, text).and_then(|_| std::fs::rename(&tmp, path)) {
            warn!(file = %path.display(), "cannot write the grower state: {e}");
        }
    }

    /// What was published of a file before.
    pub fn entry(&self, name: &str) -> Option<&Entry> {
        self.published.get(name)
    }

    /// The first capture number after every one published.
    pub fn next_capture(&self) -> u32 {
        self.high.map_or(0, |c| c + 1)
    }

    /// A capture went out: remember it (appended, so a crash loses at most this line).
    pub fn record(&mut self, mut entry: Entry) {
        entry.model = Some(self.model.clone());
        self.high = self.high.max(Some(entry.capture));
        let line = serde_json::to_string(&entry).expect("entry as JSON") + "\n";
        self.published.insert(entry.file.clone(), entry);
        let Some(path) = &self.path else { return };
        let res = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .and_then(|mut f| f.write_all(line.as_bytes()));
        if let Err(e) = res {
            warn!(file = %path.display(), "cannot write the grower state: {e}");
        }
    }

    fn features_dir(&self) -> Option<PathBuf> {
        let p = self.path.as_ref()?;
        let mut name = p.file_name()?.to_os_string();
        name.push(".features");
        Some(p.with_file_name(name))
    }

    /// Keep a capture's cell features for requests after a restart.
    pub fn save_features(&self, capture: u32, features: &BTreeMap<u8, Array2<f32>>) {
        let Some(dir) = self.features_dir() else {
            return;
        };
        let path = dir.join(capture.to_string());
        let tmp = dir.join(format!("{capture}.tmp"));
        let res = std::fs::create_dir_all(&dir)
            .and_then(|_| std::fs::write(&tmp, features_to_bytes(features)))
            .and_then(|_| std::fs::rename(&tmp, &path));
        if let Err(e) = res {
            warn!(file = %path.display(), "cannot keep the capture's features: {e}");
        }
    }

    /// A capture's kept features; empty when none were kept or the file is damaged
    /// (its further passes then go unanswered, as for a capture no longer kept).
    pub fn load_features(&self, capture: u32) -> BTreeMap<u8, Array2<f32>> {
        let Some(dir) = self.features_dir() else {
            return BTreeMap::new();
        };
        let path = dir.join(capture.to_string());
        match std::fs::read(&path) {
            Ok(b) => features_from_bytes(&b).unwrap_or_else(|| {
                warn!(file = %path.display(), "damaged features file: not used");
                BTreeMap::new()
            }),
            Err(_) => BTreeMap::new(),
        }
    }

    /// Delete the features of captures no longer kept.
    pub fn forget_features(&self, captures: &[u32]) {
        let Some(dir) = self.features_dir() else {
            return;
        };
        for c in captures {
            let _ = std::fs::remove_file(dir.join(c.to_string()));
        }
    }

    /// Delete the features of every capture not in `keep`.
    pub fn forget_features_except(&self, keep: &std::collections::BTreeSet<u32>) {
        let Some(dir) = self.features_dir() else {
            return;
        };
        let Ok(rd) = std::fs::read_dir(&dir) else {
            return;
        };
        for f in rd.flatten() {
            let name = f.file_name();
            let c = name.to_str().and_then(|n| n.parse::<u32>().ok());
            if c.is_none_or(|c| !keep.contains(&c)) {
                let _ = std::fs::remove_file(f.path());
            }
        }
    }
}

fn mark(capture: u32) -> Entry {
    Entry {
        capture,
        file: String::new(),
        captured_ms: 0,
        rafts: vec![],
        model: None,
    }
}

/// Per slot: slot u8, rows u32, cols u32, then rows x cols f32, little-endian.
fn features_to_bytes(features: &BTreeMap<u8, Array2<f32>>) -> Vec<u8> {
    let mut out = vec![];
    for (slot, f) in features {
        out.push(*slot);
        out.extend((f.nrows() as u32).to_le_bytes());
        out.extend((f.ncols() as u32).to_le_bytes());
        for x in f.iter() {
            out.extend(x.to_le_bytes());
        }
    }
    out
}

fn features_from_bytes(mut b: &[u8]) -> Option<BTreeMap<u8, Array2<f32>>> {
    let mut out = BTreeMap::new();
    let u32_at = |b: &[u8], i: usize| Some(u32::from_le_bytes(b.get(i..i + 4)?.try_into().ok()?));
    while !b.is_empty() {
        let slot = b[0];
        let (rows, cols) = (u32_at(b, 1)? as usize, u32_at(b, 5)? as usize);
        let n = rows.checked_mul(cols)?;
        let body = b.get(9..9 + n.checked_mul(4)?)?;
        let v = body
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        out.insert(slot, Array2::from_shape_vec((rows, cols), v).ok()?);
        b = &b[9 + 4 * n..];
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const M: &str = "nqr-0.2+0123456789ab";

    fn entry(capture: u32, file: &str) -> Entry {
        Entry {
            capture,
            file: file.into(),
            captured_ms: 1_000 + i64::from(capture),
            rafts: vec![RaftRecord {
                slot: 3,
                score: 0.9,
                centre: [10.0, 20.0],
                homography: Some([1.0, 0.0, 5.0, 0.0, 1.0, 6.0, 0.0, 0.0, 1.0]),
            }],
            model: Some(M.into()),
        }
    }

    #[test]
    fn published_captures_survive_a_restart_and_vanished_files_are_forgotten() {
        let dir = tempfile::tempdir().unwrap();
        let cam = dir.path().join("camera");
        std::fs::create_dir(&cam).unwrap();
        for f in ["0000.jpg", "late.jpg", "gone.jpg"] {
            std::fs::write(cam.join(f), b"x").unwrap();
        }
        let state = dir.path().join("state");
        let mut j = Journal::open(Some(&state), &cam, M);
        assert_eq!(j.next_capture(), 0);
        j.record(entry(0, "0000.jpg"));
        j.record(entry(1, "late.jpg"));
        j.record(entry(2, "gone.jpg"));
        std::fs::remove_file(cam.join("gone.jpg")).unwrap();
        let j = Journal::open(Some(&state), &cam, M);
        assert_eq!(j.entry("late.jpg"), Some(&entry(1, "late.jpg")));
        assert_eq!(j.entry("gone.jpg"), None);
        assert_eq!(
            j.next_capture(),
            3,
            "a deleted file's number is not given again"
        );
        // A line cut by a crash is skipped, the others stay.
        let good = serde_json::to_string(&entry(7, "late.jpg")).unwrap();
        std::fs::write(&state, format!("{good}\n{{\"capture\":8,\"fi")).unwrap();
        let j = Journal::open(Some(&state), &cam, M);
        assert_eq!(j.entry("late.jpg").map(|e| e.capture), Some(7));
        assert_eq!(j.next_capture(), 8);
        assert_eq!(Journal::open(None, &cam, M).next_capture(), 0);
    }

    #[test]
    fn a_state_of_other_models_is_kept_aside_and_not_used() {
        let dir = tempfile::tempdir().unwrap();
        let cam = dir.path().join("camera");
        std::fs::create_dir(&cam).unwrap();
        std::fs::write(cam.join("0000.jpg"), b"x").unwrap();
        let state = dir.path().join("state");
        let f: BTreeMap<u8, Array2<f32>> = [(0, Array2::from_elem((2, 4), 1.0))].into();
        let mut j = Journal::open(Some(&state), &cam, M);
        j.record(entry(0, "0000.jpg"));
        j.save_features(0, &f);
        // The same models: kept. Others: moved aside, nothing published or kept.
        assert!(
            Journal::open(Some(&state), &cam, M)
                .entry("0000.jpg")
                .is_some()
        );
        let j = Journal::open(Some(&state), &cam, "nqr-0.2+ffffffffffff");
        assert_eq!((j.entry("0000.jpg"), j.next_capture()), (None, 0));
        assert!(j.load_features(0).is_empty());
        let aside = dir
            .path()
            .join(format!("state.models-{M}").replace('+', "_"));
        assert!(
            std::fs::read_to_string(&aside)
                .unwrap()
                .contains("0000.jpg")
        );
        assert!(
            dir.path()
                .join(format!("state.features.models-{M}").replace('+', "_"))
                .join("0")
                .is_file()
        );
        // A state from a build that named no models is not trusted either; an earlier
        // one kept aside is not overwritten.
        std::fs::write(&state, "{\"capture\":4,\"file\":\"0000.jpg\"}\n").unwrap();
        let j = Journal::open(Some(&state), &cam, M);
        assert_eq!(j.entry("0000.jpg"), None);
        assert!(dir.path().join("state.models-unknown").is_file());
        assert!(aside.is_file());
    }

    #[test]
    fn features_are_kept_read_back_and_forgotten() {
        let dir = tempfile::tempdir().unwrap();
        let cam = dir.path().join("camera");
        std::fs::create_dir(&cam).unwrap();
        let j = Journal::open(Some(&dir.path().join("state")), &cam, M);
        let f: BTreeMap<u8, Array2<f32>> = [
            (
                0,
                Array2::from_shape_fn((3, 4), |(r, c)| (r * 4 + c) as f32),
            ),
            (9, Array2::from_elem((2, 4), -1.5)),
        ]
        .into();
        j.save_features(5, &f);
        j.save_features(6, &f);
        assert_eq!(j.load_features(5), f);
        j.forget_features_except(&[5, 6].into());
        assert_eq!(j.load_features(5), f);
        j.forget_features(&[5]);
        assert!(j.load_features(5).is_empty());
        assert_eq!(j.load_features(6), f);
        // A damaged file is not used.
        let path = dir.path().join("state.features/6");
        let b = std::fs::read(&path).unwrap();
        std::fs::write(&path, &b[..b.len() - 1]).unwrap();
        assert!(j.load_features(6).is_empty());
        assert!(features_from_bytes(&[1, 255, 255, 255, 255, 255, 255, 255, 255]).is_none());
    }
}
