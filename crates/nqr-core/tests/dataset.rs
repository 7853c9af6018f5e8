//! The dataset reader refuses malformed farms with errors naming the file and line.

use std::fs;
use std::path::Path;

use nqr_core::dataset::{DATASET_VERSION, Farm};

fn vertices(n: usize) -> String {
    let v: Vec<String> = (0..n).map(|i| format!("[{i}.0, 1.0]")).collect();
    format!("[{}]", v.join(","))
}

/// A 2 x 3 grid farm with one seeder and one grower, written by hand.
fn write_farm(dir: &Path, version: u32) {
    fs::create_dir_all(dir.join("cameras")).unwrap();
    fs::create_dir_all(dir.join("labels")).unwrap();
    let farm = format!(
        r#"{{"format": "nqr-farm", "version": {version}, "grid": {{"rows": 2, "cols": 3}},
        "bench": {{"rows": 2, "cols": 5}},
        "robots": [{{"name": "S00", "role": "seeder", "camera": "cameras/S00.json"}},
                   {{"name": "G000", "role": "grower", "camera": "cameras/G000.json", "slots": 10}}],
        "captures": [{{"image": "seeding/S00/000000.jpg", "robot": "S00", "time": "2026-01-05T00:00:00Z"}},
                     {{"image": "growing/G000/0000.jpg", "robot": "G000", "time": "2026-01-15T00:00:00Z"}}]}}"#
    );
    fs::write(dir.join("farm.json"), farm).unwrap();
    let cam = r#"{"model": "opencv-pinhole", "width": 640, "height": 480,
        "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "dist": [-0.1, 0, 0, 0, 0]}"#;
    fs::write(dir.join("cameras/S00.json"), cam).unwrap();
    fs::write(dir.join("cameras/G000.json"), cam).unwrap();
    let corners = "[[0,0],[1,0],[1,1],[0,1]]";
    let seeding = format!(
        r#"{{"image": "seeding/S00/000000.jpg", "robot": "S00", "raft": "S00/000000", "time": "t",
        "corners": {corners}, "vertices": {}, "seeds": [[1, 2, 0.5, 0.5], [3, 4, 1.5, 0.5]]}}"#,
        vertices(12)
    )
    .replace('\n', " ");
    fs::write(dir.join("labels/seeding.jsonl"), seeding + "\n").unwrap();
    let growing = format!(
        r#"{{"image": "growing/G000/0000.jpg", "robot": "G000", "capture": 0, "time": "t",
        "rafts": [{{"slot": 3, "rotated_180": true, "corners": {corners}, "vertices": {}}}]}}"#,
        vertices(12)
    )
    .replace('\n', " ");
    fs::write(dir.join("labels/growing.jsonl"), growing + "\n").unwrap();
}

#[test]
fn a_well_formed_farm_is_summarized() {
    let dir = tempfile::tempdir().unwrap();
    write_farm(dir.path(), DATASET_VERSION);
    let farm = Farm::open(dir.path()).unwrap();
    let s = farm.summary().unwrap();
    assert_eq!(
        (s.seeders, s.growers, s.seeding_images, s.bench_images),
        (1, 1, 1, 1)
    );
    assert_eq!((s.labelled_grow_rafts, s.labelled_seeds), (1, 2));
    assert_eq!(farm.camera("G000").unwrap().width, 640);
}

#[test]
fn a_farm_with_no_labels_yet_is_read_as_unlabelled() {
    let dir = tempfile::tempdir().unwrap();
    write_farm(dir.path(), DATASET_VERSION);
    fs::remove_dir_all(dir.path().join("labels")).unwrap();
    let farm = Farm::open(dir.path()).unwrap();
    // Training and scoring still need them, and say so.
    let e = farm.seeding_labels().unwrap_err().to_string();
    assert!(e.contains("labels/seeding.jsonl"), "{e}");
    let s = farm.summary().unwrap();
    assert_eq!((s.seeding_images, s.bench_images), (1, 1));
    assert_eq!(
        (
            s.labelled_seeding_images,
            s.labelled_bench_images,
            s.labelled_seeds
        ),
        (0, 0, 0)
    );
}

#[test]
fn another_dataset_version_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    write_farm(dir.path(), DATASET_VERSION + 1);
    let e = Farm::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("farm.json") && e.contains("version"), "{e}");
}

#[test]
fn wrong_vertex_count_names_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    write_farm(dir.path(), DATASET_VERSION);
    let path = dir.path().join("labels/seeding.jsonl");
    let text = fs::read_to_string(&path).unwrap();
    fs::write(
        &path,
        format!(
            "{text}{}\n",
            text.trim().replace(&vertices(12), &vertices(11))
        ),
    )
    .unwrap();
    let e = Farm::open(dir.path())
        .unwrap()
        .seeding_labels()
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("seeding.jsonl") && e.contains("line 2") && e.contains("11 grid vertices"),
        "{e}"
    );
}

#[test]
fn truncated_label_file_names_the_line() {
    let dir = tempfile::tempdir().unwrap();
    write_farm(dir.path(), DATASET_VERSION);
    let path = dir.path().join("labels/growing.jsonl");
    let text = fs::read_to_string(&path).unwrap();
    fs::write(&path, &text[..text.len() / 2]).unwrap();
    let e = Farm::open(dir.path())
        .unwrap()
        .growing_labels()
        .unwrap_err()
        .to_string();
    assert!(e.contains("growing.jsonl") && e.contains("line 1"), "{e}");
}

#[test]
fn unusable_calibration_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    write_farm(dir.path(), DATASET_VERSION);
    // G000's calibration as `cal`: what opening it gives.
    let open = |cal: &str| {
        fs::write(dir.path().join("cameras/G000.json"), cal).unwrap();
        Farm::open(dir.path()).unwrap().camera("G000")
    };
    let refused = |cal: &str| open(cal).unwrap_err().to_string();
    let e = refused(
        r#"{"model": "fisheye", "width": 640, "height": 480, "K": [[1,0,0],[0,1,0],[0,0,1]], "dist": [0,0,0,0]}"#,
    );
    assert!(e.contains("G000.json") && e.contains("fisheye"), "{e}");
    // OpenCV's fisheye model reads, with its four coefficients and no others.
    let fisheye = |dist: &str| {
        format!(
            r#"{{"model": "opencv-fisheye", "width": 640, "height": 480,
            "K": [[300,0,320],[0,300,240],[0,0,1]], "dist": {dist}}}"#
        )
    };
    assert_eq!(open(&fisheye("[0.01, 0, 0, 0]")).unwrap().dist.len(), 4);
    let e = refused(&fisheye("[0.01, 0, 0, 0, 0]"));
    assert!(
        e.contains("G000.json") && e.contains("k1, k2, k3, k4"),
        "{e}"
    );
    for (cal, says) in [
        // 640 px across at f = 150 is 2.1 rad to each side: the edges are behind the camera.
        (
            r#"{"model": "opencv-fisheye", "width": 640, "height": 480,
            "K": [[150,0,320],[0,150,240],[0,0,1]], "dist": [0, 0, 0, 0]}"#,
            "off the axis",
        ),
        // A principal point outside the image, or an image larger than any camera's.
        (
            r#"{"model": "opencv-pinhole", "width": 640, "height": 480,
            "K": [[300,0,700],[0,300,240],[0,0,1]], "dist": [0, 0, 0, 0, 0]}"#,
            "principal point",
        ),
        (
            r#"{"model": "opencv-fisheye", "width": 3000000000, "height": 480,
            "K": [[300,0,320],[0,300,240],[0,0,1]], "dist": [0, 0, 0, 0]}"#,
            "pixels a side",
        ),
    ] {
        let e = refused(cal);
        assert!(e.contains("G000.json") && e.contains(says), "{e}");
    }
}

#[test]
fn missing_farm_json_names_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let e = Farm::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("farm.json"), "{e}");
}
