//! A camera directory, watched by polling: robots' cameras write over plain
//! files (often network shares, where inotify sees nothing), and a poll every second
//! costs nothing next to a capture every few minutes. A file is taken once its size
//! and modification time held still over one poll, so a capture still being written
//! is never read; hidden, `.part` and `.tmp` files are ignored.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use nqr_core::{Error, Result};

const IMAGE_EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];

/// New, complete image files of a directory, oldest name first.
pub struct DirWatch {
    dir: PathBuf,
    taken: HashSet<PathBuf>,
    pending: HashMap<PathBuf, (u64, Option<SystemTime>)>,
}

impl DirWatch {
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            taken: HashSet::new(),
            pending: HashMap::new(),
        }
    }

    /// Never report this file (already handled, e.g. before a restart).
    pub fn mark_taken(&mut self, path: &Path) {
        self.taken.insert(path.to_path_buf());
    }

    fn wanted(path: &Path) -> bool {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .unwrap_or_default();
        !name.starts_with('.') && IMAGE_EXTENSIONS.contains(&ext.as_str())
    }

    /// Files that appeared since the last polls and have stopped changing, sorted by name.
    pub fn poll(&mut self) -> Result<Vec<PathBuf>> {
        let entries = std::fs::read_dir(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        let mut ready = vec![];
        let mut present = HashSet::new();
        for entry in entries.flatten() {
            let path = entry.path();
            if !Self::wanted(&path) || self.taken.contains(&path) {
                continue;
            }
            let Ok(meta) = entry.metadata() else { continue };
            if !meta.is_file() {
                continue;
            }
            present.insert(path.clone());
            let now = (meta.len(), meta.modified().ok());
            match self.pending.insert(path.clone(), now) {
                Some(before) if before == now && now.0 > 0 => ready.push(path),
                _ => {}
            }
        }
        self.pending.retain(|p, _| present.contains(p));
        for p in &ready {
            self.pending.remove(p);
            self.taken.insert(p.clone());
        }
        ready.sort();
        Ok(ready)
    }
}

/// A file's modification time in Unix milliseconds (0 when unknown).
pub fn modified_ms(path: &Path) -> i64 {
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_millis() as i64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_is_taken_once_it_stops_changing_and_only_once() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = DirWatch::new(dir.path());
        let a = dir.path().join("0000.jpg");
        std::fs::write(&a, b"part").unwrap();
        std::fs::write(dir.path().join("0001.jpg.part"), b"x").unwrap();
        std::fs::write(dir.path().join(".0002.jpg"), b"x").unwrap();
        assert!(
            w.poll().unwrap().is_empty(),
            "first sight: maybe still being written"
        );
        std::fs::write(&a, b"part and more").unwrap();
        assert!(w.poll().unwrap().is_empty(), "it grew");
        assert_eq!(w.poll().unwrap(), vec![a.clone()]);
        assert!(w.poll().unwrap().is_empty(), "taken once");
    }

    #[test]
    fn a_vanished_directory_is_an_error_naming_it() {
        let mut w = DirWatch::new(Path::new("/nonexistent/nqr-camera"));
        let e = w.poll().unwrap_err().to_string();
        assert!(e.contains("/nonexistent/nqr-camera"), "{e}");
    }
}
