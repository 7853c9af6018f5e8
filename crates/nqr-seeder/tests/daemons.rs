//! Both daemons in one process on loopback: a grower photographs its bench, the seeder
//! its seeding raft, and the seeder decides which grow raft that raft became; then both
//! stop on their shutdown signal and say what they did. Needs ONNX Runtime
//! (`ORT_DYLIB_PATH`, set by `.nqr-env`) and the committed models; the images are a
//! fixture drawn by the simulator (tests/fixtures/two-robots/fixture.json says how).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, UNIX_EPOCH};

use nqr_seeder::SeederConfig;
use nqr_seeder::store::Store;
use serde_json::Value;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Copy a fixture image into a camera directory the way a camera does (temporary
/// name, then rename), stamped with its capture time.
fn drop_image(src: &Path, dir: &Path, name: &str, time_ms: i64) {
    let tmp = dir.join(format!(".{name}.part"));
    std::fs::copy(src, &tmp).unwrap();
    let f = std::fs::File::options().write(true).open(&tmp).unwrap();
    f.set_modified(UNIX_EPOCH + Duration::from_millis(time_ms as u64))
        .unwrap();
    drop(f);
    std::fs::rename(&tmp, dir.join(name)).unwrap();
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_grower_and_a_seeder_match_a_raft_on_loopback_and_stop_cleanly() {
    let (seeder, _) = match_on_loopback("codes", "network").await;
    assert!(
        seeder.requests_sent + seeder.codes_received > 0,
        "{seeder:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_seeder_matching_by_seeds_matches_the_raft_from_growth_alone() {
    let (seeder, _) = match_on_loopback("seed-plant", "network").await;
    assert_eq!(seeder.requests_sent, 0, "{seeder:?}");
    assert!(seeder.growth_received > 0, "{seeder:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn growers_taking_plants_by_soil_contrast_give_the_seeder_its_match_by_seeds() {
    let (seeder, grower) = match_on_loopback("seed-plant", "soil-contrast").await;
    assert_eq!(
        grower.plant_cover,
        nqr_vision::growth::PlantCover::SoilContrast
    );
    assert!(grower.growth_published > 0, "{grower:?}");
    assert_eq!(seeder.requests_sent, 0, "{seeder:?}");
    assert!(seeder.growth_received > 0, "{seeder:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_seeder_matching_by_codes_and_seeds_together_uses_both() {
    let (seeder, grower) = match_on_loopback("fused", "soil-contrast").await;
    assert!(
        seeder.requests_sent + seeder.codes_received > 0,
        "{seeder:?}"
    );
    assert!(grower.growth_published > 0, "{grower:?}");
    assert!(seeder.growth_received > 0, "{seeder:?}");
    assert!(
        seeder.fused_weights.is_some(),
        "decided by the fused rule: {seeder:?}"
    );
}

/// A grower taking plant pixels by `plant_cover` and a seeder matching by `matching`,
/// on loopback, until the seeder decides the fixture's raft (checked against its
/// truth); both stopped by their signals.
async fn match_on_loopback(
    matching: &str,
    plant_cover: &str,
) -> (nqr_seeder::daemon::Stats, nqr_grower::daemon::Stats) {
    let fx = repo().join("tests/fixtures/two-robots");
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(fx.join("fixture.json")).unwrap()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (gcam, scam) = (
        dir.path().join("grower-camera"),
        dir.path().join("seeder-camera"),
    );
    std::fs::create_dir_all(&gcam).unwrap();
    std::fs::create_dir_all(&scam).unwrap();
    let models = repo().join("models");
    let model = nqr_vision::models::Manifest::load(&models)
        .unwrap()
        .model_id()
        .unwrap();
    let port = free_port();
    let b = &meta["bench"];
    let grower: nqr_grower::GrowerConfig = nqr_node::config::parse_toml(&format!(
        r#"bench = "G000"
camera_dir = "{gcam}"
calibration = "{gcal}"
models = "{models}"
threads = 1
poll_ms = 100
status_file = "{gstatus}"
plant_cover = "{plant_cover}"
[bench_layout]
rows = {rows}
cols = {cols}
pitch_px = [{px}, {py}]
[network]
mode = "peer"
listen = ["tcp/127.0.0.1:{port}"]
"#,
        gcam = gcam.display(),
        gcal = fx.join(b["calibration"].as_str().unwrap()).display(),
        models = models.display(),
        gstatus = dir.path().join("grower-status.json").display(),
        rows = b["rows"],
        cols = b["cols"],
        px = b["pitch_px"][0],
        py = b["pitch_px"][1],
    ))
    .unwrap();
    grower.validate().unwrap();
    let s = &meta["seeding"];
    let db = dir.path().join("seeder.sqlite");
    let seeder: SeederConfig = nqr_node::config::parse_toml(&format!(
        r#"seeder = "S00"
matching = "{matching}"
camera_dir = "{scam}"
calibration = "{scal}"
models = "{models}"
database = "{db}"
threads = 1
poll_ms = 100
[policy]
alpha = 0.2
passes_16 = 10
passes_128 = 10
germination_days = [3.0, 30.0]
settle_s = 1.0
[network]
mode = "client"
connect = ["tcp/127.0.0.1:{port}"]
"#,
        scam = scam.display(),
        scal = fx.join(s["calibration"].as_str().unwrap()).display(),
        models = models.display(),
        db = db.display(),
    ))
    .unwrap();
    seeder.validate().unwrap();

    let (stop_g, g_rx) = tokio::sync::oneshot::channel::<()>();
    let (stop_s, s_rx) = tokio::sync::oneshot::channel::<()>();
    let g = tokio::spawn(nqr_grower::daemon::run(grower, async {
        let _ = g_rx.await;
    }));
    let sd = tokio::spawn(nqr_seeder::daemon::run(seeder, async {
        let _ = s_rx.await;
    }));
    drop_image(
        &fx.join(s["image"].as_str().unwrap()),
        &scam,
        "000003.jpg",
        s["time_ms"].as_i64().unwrap(),
    );
    drop_image(
        &fx.join(b["image"].as_str().unwrap()),
        &gcam,
        "0000.jpg",
        b["time_ms"].as_i64().unwrap(),
    );

    let t0 = Instant::now();
    let decision = loop {
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "no decision after 180 s"
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
        if !db.exists() {
            continue;
        }
        let rows = Store::open(&db, &model)
            .and_then(|st| Ok(st.decisions()?))
            .unwrap_or_default();
        if let Some(d) = rows.into_iter().next() {
            break d;
        }
    };
    let truth = &meta["truth"];
    let (grower_name, slot, _, _) = decision.matched.clone().expect("a match");
    assert_eq!(
        (grower_name.as_str(), u64::from(slot)),
        (
            truth["grower"].as_str().unwrap(),
            truth["slot"].as_u64().unwrap()
        ),
        "{decision:?}"
    );

    // Stopped by their signals, each returns what it did.
    let _ = stop_s.send(());
    let _ = stop_g.send(());
    let seeder_stats = tokio::time::timeout(Duration::from_secs(30), sd)
        .await
        .expect("the seeder stops")
        .unwrap()
        .unwrap();
    let grower_stats = tokio::time::timeout(Duration::from_secs(30), g)
        .await
        .expect("the grower stops")
        .unwrap()
        .unwrap();
    assert_eq!(seeder_stats.matched, 1, "{seeder_stats:?}");
    assert_eq!(grower_stats.captures, 1, "{grower_stats:?}");
    assert!(grower_stats.rafts_announced >= 2, "{grower_stats:?}");
    assert!(seeder_stats.bytes_received > 0 && grower_stats.bytes_sent > 0);
    (seeder_stats, grower_stats)
}
