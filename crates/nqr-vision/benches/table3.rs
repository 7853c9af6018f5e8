//! The paper's Table III: per-stage time of the grower pipeline on one bench image and
//! of the seeder pipeline on one seeding image, through `nqr_vision::pipeline`.
//!
//! Needs a farm: `NQR_BENCH_FARM=DIR` (`scripts/bench` simulates one with full benches).
//! ONNX Runtime runs with `NQR_BENCH_THREADS` intra-op threads (default 2); the models are
//! read from `NQR_BENCH_MODELS` (default: the repository's `models/`).

use std::path::PathBuf;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use nqr_core::dataset::Farm;
use nqr_vision::camera::{self, Lens};
use nqr_vision::models::Manifest;
use nqr_vision::pipeline::{Pipeline, Side, StageTimes};

type Stage = fn(&StageTimes) -> f64;

const STAGES: [(&str, Stage); 6] = [
    ("undistort", |t| t.undistort),
    ("bbox_nn", |t| t.bbox_nn),
    ("vertex_nn", |t| t.vertex_nn),
    ("patch_extraction", |t| t.patch_extraction),
    ("matching_nn", |t| t.matching_nn),
    ("total", StageTimes::total),
];

fn table3(c: &mut Criterion) {
    let farm_dir = PathBuf::from(
        std::env::var("NQR_BENCH_FARM")
            .expect("set NQR_BENCH_FARM to a farm directory (scripts/bench makes one)"),
    );
    let threads: usize = std::env::var("NQR_BENCH_THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(2);
    // Built elsewhere (an aarch64 cross-build), the binary is told where the models are.
    let models = std::env::var_os("NQR_BENCH_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models"));
    let farm = Farm::open(&farm_dir).expect("bench farm");
    let rt = nqr_vision::runtime::init(None).expect("ONNX Runtime");
    let manifest = Manifest::load(&models).expect("models");
    let seeding = farm.seeding_labels().expect("labels");
    let benches = farm.growing_labels().expect("labels");
    let bench = benches
        .iter()
        .filter(|l| l.capture == 0)
        .max_by_key(|l| l.rafts.len())
        .expect("a bench image");
    let images = [
        (
            "seeding_image",
            Side::Seeding,
            &seeding[0].image,
            &seeding[0].robot,
        ),
        ("bench_image", Side::Growing, &bench.image, &bench.robot),
    ];
    for (name, side, image, robot) in images {
        let mut pipe = Pipeline::open(rt, &manifest, &farm.grid(), side, threads).expect("models");
        let mut lens = Lens::new(&farm.camera(robot).expect("camera")).expect("lens");
        let img = camera::read_image(&farm.root.join(image)).expect("image");
        let (rafts, _) = pipe.process(&img, &mut lens).expect("pipeline"); // warm-up
        let accepted = rafts.iter().filter(|r| r.accepted()).count();
        eprintln!("{name}: {image}, {accepted} rafts encoded, {threads} ORT threads");
        let mut group = c.benchmark_group(format!("table3/{name}"));
        group
            .sample_size(10)
            .measurement_time(Duration::from_secs(4));
        for (stage, pick) in STAGES {
            group.bench_function(stage, |b| {
                b.iter_custom(|iters| {
                    let mut ms = 0.0;
                    for _ in 0..iters {
                        let (_, t) = pipe.process(&img, &mut lens).expect("pipeline");
                        ms += pick(&t);
                    }
                    Duration::from_secs_f64(ms / 1e3)
                })
            });
        }
        group.finish();
    }
}

criterion_group!(benches, table3);
criterion_main!(benches);
