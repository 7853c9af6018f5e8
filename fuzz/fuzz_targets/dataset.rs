//! The dataset readers on any files: the input is split at 0xFF bytes into farm.json,
//! a camera calibration, labels/seeding.jsonl, labels/growing.jsonl and
//! truth/correspondence.json, written into a farm directory that every reader then
//! opens. Each returns data or an error naming its file, never panics.
#![no_main]

use libfuzzer_sys::fuzz_target;
use nqr_core::dataset::{CameraCalibration, Farm, Role};

const FILES: [&str; 5] = [
    "farm.json",
    "cameras/cam.json",
    "labels/seeding.jsonl",
    "labels/growing.jsonl",
    "truth/correspondence.json",
];

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir_in("/dev/shm").unwrap();
    for d in ["cameras", "labels", "truth"] {
        std::fs::create_dir(dir.path().join(d)).unwrap();
    }
    for (name, part) in FILES.iter().zip(data.split(|b| *b == 0xFF)) {
        std::fs::write(dir.path().join(name), part).unwrap();
    }
    let _ = CameraCalibration::load(&dir.path().join(FILES[1]));
    let Ok(farm) = Farm::open(dir.path()) else {
        return;
    };
    let _ = farm.grid();
    let names: Vec<String> = farm
        .robots(Role::Seeder)
        .chain(farm.robots(Role::Grower))
        .map(|r| r.name.clone())
        .collect();
    for n in names.iter().take(4) {
        let _ = farm.camera(n);
    }
    let _ = farm.seeding_labels();
    let _ = farm.growing_labels();
    let _ = farm.correspondence();
    let _ = farm.summary();
});
