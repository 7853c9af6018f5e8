//! Loading the ONNX Runtime library: bad files are refused with their name, the real
//! one (installed by scripts/setup) loads. One test, because a process loads one library.

use std::path::PathBuf;

use nqr_vision::runtime;

fn installed_library() -> PathBuf {
    if let Some(p) = std::env::var_os(runtime::LIBRARY_ENV) {
        return PathBuf::from(p);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../third_party/onnxruntime/libonnxruntime.so.1.31.1")
}

#[test]
fn bad_libraries_are_refused_by_name_then_the_installed_one_loads() {
    let real = installed_library();
    assert!(
        real.is_file(),
        "{} missing: run scripts/setup",
        real.display()
    );
    let dir = tempfile::tempdir().unwrap();

    let missing = dir.path().join("libonnxruntime.so.missing");
    let e = runtime::init(Some(&missing))
        .err()
        .expect("missing file must fail")
        .to_string();
    assert!(
        e.contains("libonnxruntime.so.missing") && e.contains("cannot read"),
        "{e}"
    );

    let text = dir.path().join("not-a-library.so");
    std::fs::write(&text, "hello").unwrap();
    let e = runtime::init(Some(&text))
        .err()
        .expect("text file must fail")
        .to_string();
    assert!(
        e.contains("not-a-library.so") && e.contains("not an ELF"),
        "{e}"
    );

    let truncated = dir.path().join("truncated.so");
    let bytes = std::fs::read(&real).unwrap();
    std::fs::write(&truncated, &bytes[..4096]).unwrap();
    let e = runtime::init(Some(&truncated))
        .err()
        .expect("truncated library must fail")
        .to_string();
    assert!(e.contains("truncated.so"), "{e}");

    let rt = runtime::init(Some(&real)).expect("installed library loads");
    assert_eq!(rt.library, real);
    assert!(
        runtime::build_info().starts_with("ORT Build Info"),
        "{}",
        runtime::build_info()
    );
    // Same library again: the same runtime. Another one: refused, naming both.
    runtime::init(Some(&real)).unwrap();
    let e = runtime::init(Some(&text))
        .err()
        .expect("second library must be refused")
        .to_string();
    assert!(e.contains("already loaded"), "{e}");
}
