//! The ONNX Runtime shared library, loaded once per process.
//!
//! `ort` is built with `load-dynamic`: nothing is downloaded at build time, and the
//! library (from the pinned `onnxruntime` PyPI wheel, installed by `scripts/setup`)
//! is found at start-up. The file is checked before it is handed to `dlopen`, so a
//! missing or truncated library is a clear error naming the file, not a crash.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use nqr_core::{Error, Result};

/// The variable that names the library when no path is configured (ort's own convention).
pub const LIBRARY_ENV: &str = "ORT_DYLIB_PATH";

/// The loaded runtime: where it came from, and the process's ONNX Runtime environment.
pub struct Runtime {
    pub library: PathBuf,
    pub environment: ort::environment::Environment,
}

static RUNTIME: OnceLock<Runtime> = OnceLock::new();
static LOADING: Mutex<()> = Mutex::new(());

/// The library to load: the configured path, else `$ORT_DYLIB_PATH`.
pub fn resolve_library(configured: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = configured {
        return Ok(p.to_path_buf());
    }
    match std::env::var_os(LIBRARY_ENV) {
        Some(p) if !p.is_empty() => Ok(PathBuf::from(p)),
        _ => Err(Error::Runtime {
            path: PathBuf::from("libonnxruntime.so"),
            message: format!(
                "no library configured and ${LIBRARY_ENV} is unset (run scripts/setup)"
            ),
        }),
    }
}

/// Check that `path` is a whole ELF shared library before `dlopen` maps it.
///
/// A truncated library is not refused by `dlopen`: it maps pages past the end of the
/// file and the process dies of SIGBUS. So the header, the program headers and the
/// section header table must all lie inside the file.
pub fn check_library_file(path: &Path) -> Result<()> {
    let err = |message: String| Error::Runtime {
        path: path.to_path_buf(),
        message,
    };
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read: {e}")))?;
    check_elf(&bytes).map_err(err)
}

fn check_elf(b: &[u8]) -> Result<(), String> {
    if b.len() < 64 || &b[..4] != b"\x7fELF" {
        return Err("not an ELF shared library".into());
    }
    if b[4] != 2 || b[5] != 1 {
        return Err("not a 64-bit little-endian ELF file".into());
    }
    let u16_at = |o: usize| u16::from_le_bytes([b[o], b[o + 1]]) as u64;
    let u64_at = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap_or([0; 8]));
    if u16_at(16) != 3 {
        return Err("ELF file is not a shared object".into());
    }
    let len = b.len() as u64;
    let truncated = |what: &str| {
        Err(format!(
            "truncated: its {what} reaches past the end of the file ({len} bytes)"
        ))
    };
    let (phoff, phentsize, phnum) = (u64_at(32), u16_at(54), u16_at(56));
    let (shoff, shentsize, shnum) = (u64_at(40), u16_at(58), u16_at(60));
    if phoff.saturating_add(phentsize * phnum) > len {
        return truncated("program header table");
    }
    if shoff.saturating_add(shentsize * shnum) > len {
        return truncated("section header table");
    }
    for i in 0..phnum {
        let o = (phoff + i * phentsize) as usize;
        if o + 56 > b.len() {
            return truncated("program header table");
        }
        let (p_offset, p_filesz) = (u64_at(o + 8), u64_at(o + 32));
        if p_offset.saturating_add(p_filesz) > len {
            return truncated("segment");
        }
    }
    Ok(())
}

/// Load the library (once per process) and create the ONNX Runtime environment.
///
/// A second call returns the same runtime; asking for a different library then is an
/// error, because a process can hold only one.
pub fn init(configured: Option<&Path>) -> Result<&'static Runtime> {
    let path = resolve_library(configured)?;
    let _guard = LOADING.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(rt) = RUNTIME.get() {
        return if same_file(&rt.library, &path) {
            Ok(rt)
        } else {
            Err(Error::Runtime {
                path,
                message: format!("this process already loaded {}", rt.library.display()),
            })
        };
    }
    check_library_file(&path)?;
    let err = |message: String| Error::Runtime {
        path: path.clone(),
        message,
    };
    let environment = ort::init_from(&path)
        .map_err(|e| err(e.to_string()))?
        .with_name("nqr")
        .build()
        .map_err(|e| err(e.to_string()))?;
    Ok(RUNTIME.get_or_init(|| Runtime {
        library: path,
        environment,
    }))
}

/// ONNX Runtime's build description (includes its version), for the start-up log.
pub fn build_info() -> &'static str {
    ort::info()
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}
