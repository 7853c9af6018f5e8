//! What a grower has published, kept across restarts: one `capture<TAB>file name` line
//! per capture, appended as it goes out.
//!
//! A restarted grower re-encodes its camera directory (its growth trackers' background
//! model and the features it answers requests from live only in memory), but publishes
//! none of it again, and a file not named by number keeps the capture number it had.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use tracing::warn;

#[derive(Debug, Default)]
pub struct Journal {
    path: Option<PathBuf>,
    published: HashMap<String, u32>,
    /// The highest capture number ever published, also of files since deleted: a
    /// number is never given twice (kept as a line with no file name).
    high: Option<u32>,
}

impl Journal {
    /// Read `path` (a missing file is an empty journal), keeping only the files still in
    /// `camera_dir`, and rewrite it so; `None`: a grower that keeps no state.
    pub fn open(path: Option<&Path>, camera_dir: &Path) -> Self {
        let Some(path) = path else {
            return Self::default();
        };
        let mut published = HashMap::new();
        let mut high: Option<u32> = None;
        match std::fs::read_to_string(path) {
            Ok(text) => {
                for line in text.lines().filter(|l| !l.is_empty()) {
                    let entry = line
                        .split_once('\t')
                        .and_then(|(c, n)| Some((c.parse::<u32>().ok()?, n)));
                    if let Some((c, _)) = entry {
                        high = high.max(Some(c));
                    }
                    match entry {
                        Some((c, name)) if !name.is_empty() && camera_dir.join(name).is_file() => {
                            published.insert(name.to_string(), c);
                        }
                        Some(_) => {} // the mark, or a file since deleted: only its number stays
                        None => warn!(file = %path.display(), line, "grower state: line skipped"),
                    }
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                warn!(file = %path.display(), "grower state unreadable ({e}): starting afresh")
            }
        }
        let j = Self {
            path: Some(path.to_path_buf()),
            published,
            high,
        };
        j.rewrite();
        j
    }

    fn rewrite(&self) {
        let Some(path) = &self.path else { return };
        let mut entries: Vec<_> = self.published.iter().collect();
        entries.sort_by_key(|(n, c)| (**c, n.to_string()));
        let mut text: String = entries.iter().map(|(n, c)| format!("{c}\t{n}\n")).collect();
        if let Some(h) = self.high {
            text += &format!("{h}\t\n");
        }
        let tmp = path.with_extension("tmp");
        if let Err(e) = std::fs::write(&tmp, text).and_then(|_| std::fs::rename(&tmp, path)) {
            warn!(file = %path.display(), "cannot write the grower state: {e}");
        }
    }

    /// The capture number a file was published under.
    pub fn capture_of(&self, name: &str) -> Option<u32> {
        self.published.get(name).copied()
    }

    /// The first capture number after every one published.
    pub fn next_capture(&self) -> u32 {
        self.high.map_or(0, |c| c + 1)
    }

    /// A capture went out: remember it (appended, so a crash loses at most this line).
    pub fn record(&mut self, name: &str, capture: u32) {
        if name.contains(['\t', '\n']) {
            return; // cannot be written as a line; such a file is published again
        }
        self.published.insert(name.to_string(), capture);
        self.high = self.high.max(Some(capture));
        let Some(path) = &self.path else { return };
        let line = format!("{capture}\t{name}\n");
        let res = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .and_then(|mut f| f.write_all(line.as_bytes()));
        if let Err(e) = res {
            warn!(file = %path.display(), "cannot write the grower state: {e}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn published_captures_survive_a_restart_and_vanished_files_are_forgotten() {
        let dir = tempfile::tempdir().unwrap();
        let cam = dir.path().join("camera");
        std::fs::create_dir(&cam).unwrap();
        for f in ["0000.jpg", "late.jpg", "gone.jpg"] {
            std::fs::write(cam.join(f), b"x").unwrap();
        }
        let state = dir.path().join("state");
        let mut j = Journal::open(Some(&state), &cam);
        assert_eq!(j.next_capture(), 0);
        j.record("0000.jpg", 0);
        j.record("late.jpg", 1);
        j.record("gone.jpg", 2);
        std::fs::remove_file(cam.join("gone.jpg")).unwrap();
        let j = Journal::open(Some(&state), &cam);
        assert_eq!(j.capture_of("late.jpg"), Some(1));
        assert_eq!(j.capture_of("gone.jpg"), None);
        assert_eq!(
            j.next_capture(),
            3,
            "a deleted file's number is not given again"
        );
        std::fs::write(&state, "junk\n7\tlate.jpg\n").unwrap();
        let j = Journal::open(Some(&state), &cam);
        assert_eq!(j.capture_of("late.jpg"), Some(7));
        assert_eq!(Journal::open(None, &cam).next_capture(), 0);
    }
}
