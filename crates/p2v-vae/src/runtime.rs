//! Finding and loading the ONNX Runtime shared library (`ort` with `load-dynamic`).
//!
//! `ort` loads `libonnxruntime` at run time and panics at first use when it cannot; this module
//! finds the library first and fails with an error that says how to get it. Search order:
//!
//! 1. `$ORT_DYLIB_PATH` (a file);
//! 2. the `onnxruntime` Python package: `$P2V_PYTHON` (default `python3`) is asked where the
//!    package lives, and its `capi/` folder holds the library (`pip install onnxruntime`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use p2v_core::{Error, ErrorKind, Result};

/// What to do when the library is missing.
pub const INSTALL_HINT: &str = "install it with `pip install onnxruntime` (any Python 3 on PATH, or set P2V_PYTHON), \
     or set ORT_DYLIB_PATH to a libonnxruntime shared library (version 1.17 or newer)";

fn model_error(message: String) -> Error {
    Error::new(ErrorKind::Model, message)
}

/// The library's file name prefix on this platform.
fn lib_prefix() -> &'static str {
    if cfg!(windows) { "onnxruntime" } else { "libonnxruntime" }
}

/// The ONNX Runtime library inside the `onnxruntime` Python package, if Python has it.
pub fn python_package_library() -> Option<PathBuf> {
    let python = std::env::var_os("P2V_PYTHON").unwrap_or_else(|| "python3".into());
    let out = Command::new(python)
        .args(["-c", "import os, onnxruntime; print(os.path.dirname(onnxruntime.__file__))"])
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()).join("capi");
    library_in(&dir)
}

/// The ONNX Runtime library in `dir` (`libonnxruntime.so.X.Y.Z`, `.dylib`, or `.dll`), the
/// highest version when there are several; not the providers' helper libraries.
pub fn library_in(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            name.strip_prefix(lib_prefix()).is_some_and(|rest| {
                rest.starts_with(".so") || rest.ends_with(".dylib") || rest == ".dll"
            })
        })
        .collect();
    // Highest version first by number (1.32 above 1.9), not by text.
    let version = |p: &PathBuf| -> Vec<u64> {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        name.split('.').filter_map(|part| part.parse().ok()).collect()
    };
    found.sort_by_key(version);
    found.pop()
}

/// The library `ort` should load: `$ORT_DYLIB_PATH`, else the Python package's.
pub fn find_library() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(model_error(format!(
                "ORT_DYLIB_PATH is {} but there is no file there: {INSTALL_HINT}",
                p.display()
            )))
        };
    }
    python_package_library().ok_or_else(|| {
        model_error(format!("the ONNX Runtime library was not found: {INSTALL_HINT}"))
    })
}

/// ONNX Runtime, loaded.
pub struct Runtime {
    /// The shared library that was loaded.
    pub library: PathBuf,
    /// The process's ONNX Runtime environment, which sessions are created in.
    pub environment: ort::environment::Environment,
}

/// Loads ONNX Runtime once per process (later calls return the first outcome); the environment
/// lives until the process ends.
pub fn init() -> Result<&'static Runtime> {
    static LOADED: OnceLock<std::result::Result<Runtime, String>> = OnceLock::new();
    let outcome = LOADED.get_or_init(|| {
        let library = find_library().map_err(|e| e.to_string())?;
        let cannot = |e: &dyn std::fmt::Display| {
            format!("cannot load ONNX Runtime from {}: {e}; {INSTALL_HINT}", library.display())
        };
        let environment = ort::init_from(&library)
            .map_err(|e| cannot(&e))?
            .with_name("p2v")
            .build()
            .map_err(|e| cannot(&e))?;
        Ok(Runtime { library, environment })
    });
    outcome.as_ref().map_err(|e| model_error(e.clone()))
}
