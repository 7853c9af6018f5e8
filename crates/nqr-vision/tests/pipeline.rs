//! Bad input to the deployed pipeline: each image that cannot be used is a typed
//! error naming the file, and an image without a raft is an empty answer.

use std::path::{Path, PathBuf};

use nqr_core::dataset::CameraCalibration;
use nqr_core::{Error, RaftGrid};
use nqr_vision::camera::{Lens, write_image};
use nqr_vision::models::Manifest;
use nqr_vision::pipeline::{Pipeline, Side};
use nqr_vision::runtime;
use opencv::core::{CV_8UC3, Mat, Scalar};

fn models_dir() -> PathBuf {
    std::env::var_os("NQR_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models"))
}

fn lens() -> Lens {
    Lens::new(&CameraCalibration {
        model: "opencv".into(),
        width: 1280,
        height: 720,
        k: [[1100.0, 0.0, 640.0], [0.0, 1100.0, 360.0], [0.0, 0.0, 1.0]],
        dist: vec![-0.12, 0.03, 0.0, 0.0, 0.0],
    })
    .unwrap()
}

fn grey(w: i32, h: i32) -> Mat {
    Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(128.0)).unwrap()
}

fn image_error(e: Error, file: &Path, says: &str) {
    match &e {
        Error::Image { path, message } => {
            assert_eq!(path, file, "{e}");
            assert!(message.contains(says), "{e}");
        }
        other => panic!(
            "expected an image error for {}, got {other}",
            file.display()
        ),
    }
}

#[test]
fn unusable_images_are_errors_naming_the_file() {
    let rt = runtime::init(None).expect("ONNX Runtime (run scripts/setup)");
    let manifest = Manifest::load(&models_dir()).unwrap();
    let mut pipe = Pipeline::open(
        rt,
        &manifest,
        &RaftGrid::new(8, 12).unwrap(),
        Side::Growing,
        1,
    )
    .unwrap();
    let mut lens = lens();
    let dir = tempfile::tempdir().unwrap();

    let empty = dir.path().join("empty.png");
    std::fs::write(&empty, b"").unwrap();
    image_error(
        pipe.process_file(&empty, &mut lens).unwrap_err(),
        &empty,
        "not a readable image",
    );

    let text = dir.path().join("notes.png");
    std::fs::write(&text, b"this is not a picture").unwrap();
    image_error(
        pipe.process_file(&text, &mut lens).unwrap_err(),
        &text,
        "not a readable image",
    );

    let whole = dir.path().join("whole.png");
    write_image(&whole, &grey(1280, 720)).unwrap();
    let bytes = std::fs::read(&whole).unwrap();
    let cut = dir.path().join("truncated.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    image_error(
        pipe.process_file(&cut, &mut lens).unwrap_err(),
        &cut,
        "not a readable image",
    );

    // A PNG whose header claims 30000 x 30000 pixels is refused before decoding.
    let mut bomb = std::fs::read(&whole).unwrap();
    bomb[16..20].copy_from_slice(&30000u32.to_be_bytes()); // IHDR width
    bomb[20..24].copy_from_slice(&30000u32.to_be_bytes()); // IHDR height
    let big = dir.path().join("bomb.png");
    std::fs::write(&big, &bomb).unwrap();
    image_error(
        pipe.process_file(&big, &mut lens).unwrap_err(),
        &big,
        "30000x30000 pixels is larger than any camera image",
    );

    let small = dir.path().join("small.png");
    write_image(&small, &grey(640, 360)).unwrap();
    image_error(
        pipe.process_file(&small, &mut lens).unwrap_err(),
        &small,
        "calibrated for 1280x720",
    );

    let missing = dir.path().join("missing.png");
    match pipe.process_file(&missing, &mut lens).unwrap_err() {
        Error::Io { path, .. } => assert_eq!(path, missing),
        other => panic!("expected an I/O error, got {other}"),
    }

    // A bench with nothing on it: no raft, no error.
    let (rafts, _) = pipe.process_file(&whole, &mut lens).unwrap();
    assert!(
        rafts.is_empty(),
        "{} rafts found in a blank image",
        rafts.len()
    );
}
