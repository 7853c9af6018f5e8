//! The committed models load through their manifest, reproduce the Python test
//! vectors in ONNX Runtime from Rust, and a damaged or mismatched model is refused
//! by name. `NQR_MODELS` points elsewhere (default: the repository's `models/`).

use std::fs::File;
use std::path::{Path, PathBuf};

use ndarray::{ArrayD, Axis, Ix1};
use ndarray_npy::NpzReader;
use nqr_core::locations;
use nqr_vision::models::{Manifest, Model};
use nqr_vision::runtime;

fn models_dir() -> PathBuf {
    std::env::var_os("NQR_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models"))
}

fn library() -> PathBuf {
    std::env::var_os(runtime::LIBRARY_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../../third_party/onnxruntime/libonnxruntime.so.1.31.1")
        })
}

fn npz(dir: &Path, name: &str) -> NpzReader<File> {
    let p = dir.join("testvectors").join(name);
    NpzReader::new(File::open(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

fn array(z: &mut NpzReader<File>, name: &str) -> ArrayD<f32> {
    z.by_name(&format!("{name}.npy"))
        .unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Largest difference relative to the reference's largest magnitude (at least 1).
fn relative(got: &ArrayD<f32>, want: &ArrayD<f32>) -> f32 {
    assert_eq!(got.shape(), want.shape());
    let scale = want.iter().fold(1f32, |m, x| m.max(x.abs()));
    got.iter()
        .zip(want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

#[test]
fn the_wild_set_reproduces_its_test_vectors_too() {
    let rt = runtime::init(Some(&library())).expect("ONNX Runtime loads (run scripts/setup)");
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models-wild");
    reproduces_test_vectors(rt, &dir);
    let (wild, paper) = (
        Manifest::load(&dir).unwrap(),
        Manifest::load(&models_dir()).unwrap(),
    );
    assert_ne!(wild.model_id().unwrap(), paper.model_id().unwrap());
    for e in &wild.models {
        wild.verified_path(&e.file).unwrap();
    }
}

/// Every model of the set in `dir` gives its Python test vectors' outputs.
fn reproduces_test_vectors(rt: &'static runtime::Runtime, dir: &Path) {
    let manifest = Manifest::load(dir).expect("manifest.json");

    let mut kp = npz(dir, "keypoints.npz");
    for kind in ["box", "vertex_S", "vertex_G", "seeds"] {
        let file = format!("{kind}.onnx");
        let mut m = Model::open(rt, &manifest, &file, "image", "heatmaps", 1).unwrap();
        let x = array(&mut kp, &format!("{kind}_image"));
        let y = m.run(x.view()).unwrap();
        let rel = relative(&y, &array(&mut kp, &format!("{kind}_heatmaps")));
        assert!(rel < 1e-4, "{file}: {rel:e}");
    }

    let mut counter = Model::open(rt, &manifest, "seed_count.onnx", "crops", "counts", 1).unwrap();
    let y = counter
        .run(array(&mut kp, "seed_count_crops").view())
        .unwrap();
    let rel = relative(&y, &array(&mut kp, "seed_count_counts"));
    assert!(rel < 1e-4, "seed_count.onnx: {rel:e}");

    let mut plants = Model::open(rt, &manifest, "plants.onnx", "raft", "plant", 1).unwrap();
    let y = plants.run(array(&mut kp, "plants_raft").view()).unwrap();
    let rel = relative(&y, &array(&mut kp, "plants_plant"));
    assert!(rel < 1e-4, "plants.onnx: {rel:e}");

    let mut mv = npz(dir, "matching.npz");
    let loc: ndarray::Array1<i64> = mv.by_name("pass0_locations.npy").unwrap();
    let rust_loc: Vec<i64> = locations::pass_locations(0, 96, 22, locations::PROTOCOL_SEED)
        .unwrap()
        .into_iter()
        .map(|c| c as i64)
        .collect();
    assert_eq!(loc.to_vec(), rust_loc, "Python and Rust pass locations");
    for side in ["S", "G"] {
        let file = format!("matching_{side}_patches.onnx");
        let mut patches = Model::open(rt, &manifest, &file, "raft", "features", 1).unwrap();
        let feats = patches
            .run(array(&mut mv, &format!("{side}_raft")).view())
            .unwrap();
        let rel = relative(&feats, &array(&mut mv, &format!("{side}_features")));
        assert!(rel < 1e-4, "{file}: {rel:e}");
        let cells: Vec<usize> = rust_loc.iter().map(|&c| c as usize).collect();
        let picked = feats.select(Axis(1), &cells);
        for dim in [16, 128] {
            let file = format!("matching_{side}_ens{dim}.onnx");
            let mut ens = Model::open(rt, &manifest, &file, "features", "embedding", 1).unwrap();
            let e = ens.run(picked.view()).unwrap();
            let want = array(&mut mv, &format!("{side}_ens{dim}_embedding"));
            let abs = e
                .iter()
                .zip(&want)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(abs < 1e-4, "{file}: {abs:e}");
            let norm: f32 = e
                .index_axis(Axis(0), 0)
                .into_dimensionality::<Ix1>()
                .unwrap()
                .dot(
                    &e.index_axis(Axis(0), 0)
                        .into_dimensionality::<Ix1>()
                        .unwrap(),
                );
            assert!(
                (norm - 1.0).abs() < 1e-4,
                "{file}: embedding is unit length"
            );
        }
    }
}

#[test]
fn models_reproduce_the_python_test_vectors_and_bad_files_are_refused() {
    let dir = models_dir();
    let rt = runtime::init(Some(&library())).expect("ONNX Runtime loads (run scripts/setup)");
    reproduces_test_vectors(rt, &dir);
    let manifest = Manifest::load(&dir).expect("models/manifest.json");
    // A damaged copy is refused by name before ONNX Runtime sees it.
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(dir.join("manifest.json"), tmp.path().join("manifest.json")).unwrap();
    let mut bytes = std::fs::read(dir.join("vertex_G.onnx")).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0xff;
    std::fs::write(tmp.path().join("vertex_G.onnx"), &bytes).unwrap();
    let copy = Manifest::load(tmp.path()).unwrap();
    let e = Model::open(rt, &copy, "vertex_G.onnx", "image", "heatmaps", 1)
        .err()
        .expect("damaged model must be refused")
        .to_string();
    assert!(e.contains("vertex_G.onnx") && e.contains("sha256"), "{e}");
    // A model asked for under the wrong contract is refused too.
    let e = Model::open(rt, &manifest, "box.onnx", "raft", "features", 1)
        .err()
        .expect("wrong input name must be refused")
        .to_string();
    assert!(
        e.contains("box.onnx") && e.contains("expected input [raft]"),
        "{e}"
    );
    // So is a manifest of another model version.
    let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    std::fs::write(
        tmp.path().join("manifest.json"),
        text.replacen(&manifest.model_version, "nqr-9.9", 1),
    )
    .unwrap();
    let e = Manifest::load(tmp.path()).err().unwrap().to_string();
    assert!(e.contains("manifest.json") && e.contains("nqr-9.9"), "{e}");
}

#[test]
fn the_model_id_changes_with_the_networks_that_make_the_codes_only() {
    let m = Manifest::load(&models_dir()).unwrap();
    let id = m.model_id().unwrap();
    assert!(
        id.starts_with("nqr-0.2+") && id.len() == "nqr-0.2+".len() + 12,
        "{id}"
    );
    let set = |m: &mut Manifest, file: &str| {
        m.models.iter_mut().find(|e| e.file == file).unwrap().sha256 = "0".repeat(64);
    };
    let mut other = m.clone();
    set(&mut other, "box.onnx");
    assert_eq!(
        other.model_id().unwrap(),
        id,
        "the box network makes no code"
    );
    set(&mut other, "matching_G_ens16.onnx");
    assert_ne!(other.model_id().unwrap(), id);
    other.models.retain(|e| e.file != "matching_S_patches.onnx");
    assert!(other.model_id().is_err());
}

#[test]
fn a_farm_of_another_grid_is_refused_by_the_models_it_does_not_fit() {
    let manifest = Manifest::load(&models_dir()).unwrap();
    let served = manifest.grid().unwrap();
    manifest.check_serves(&served).unwrap();
    let other = nqr_core::RaftGrid::new(6, 12).unwrap();
    let err = manifest.check_serves(&other).unwrap_err().to_string();
    assert!(err.contains("manifest.json"), "{err}");
    assert!(
        err.contains(&format!(
            "serve {} x {} rafts, not the farm's 6 x 12",
            served.rows, served.cols
        )),
        "{err}"
    );
}

#[test]
fn a_robot_configured_for_another_grid_gets_a_clear_refusal() {
    let manifest = Manifest::load(&models_dir()).unwrap();
    let own = manifest.grid().unwrap();
    assert_eq!(manifest.grid_for(None).unwrap(), own);
    assert_eq!(manifest.grid_for(Some([own.rows, own.cols])).unwrap(), own);
    let err = manifest.grid_for(Some([10, 20])).unwrap_err().to_string();
    assert!(err.contains("not the farm's 10 x 20"), "{err}");
}
