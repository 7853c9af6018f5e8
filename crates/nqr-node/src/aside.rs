//! Where a daemon keeps state made with another model set: beside it, never over an
//! earlier one (models A, then B, then A again keeps both A states).

use std::path::{Path, PathBuf};

/// The first of `<path>.models-<models>`, `<path>.models-<models>.1`, ... that no file
/// has, for each of `paths` alike (a state file and its directory move together), with
/// `models` made safe for a file name.
pub fn free_names(paths: &[&Path], models: &str) -> Vec<PathBuf> {
    let safe: String = models
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || ".-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let with = |p: &Path, i: u32| {
        let mut n = p.as_os_str().to_os_string();
        n.push(format!(".models-{safe}"));
        if i > 0 {
            n.push(format!(".{i}"));
        }
        PathBuf::from(n)
    };
    let i = (0..)
        .find(|&i| paths.iter().all(|p| !with(p, i).exists()))
        .expect("a free name");
    paths.iter().map(|p| with(p, i)).collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn names_are_safe_and_never_taken() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("state"), dir.path().join("state.features"));
        let first = super::free_names(&[&a, &b], "nqr-0.2+ab/c");
        assert_eq!(first[0], dir.path().join("state.models-nqr-0.2_ab_c"));
        std::fs::write(&first[1], b"").unwrap(); // taken for one of the two: both move on
        let next = super::free_names(&[&a, &b], "nqr-0.2+ab/c");
        assert_eq!(next[0], dir.path().join("state.models-nqr-0.2_ab_c.1"));
    }
}
