//! Where the tests' data is, from the umbrella's tests and from a crate's own (which include
//! this file with `#[path = "../../../tests/common/data.rs"] mod data;`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The workspace root: the including package's manifest folder or the nearest one above it
/// that holds `tests/data`.
pub fn workspace_root() -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    manifest
        .ancestors()
        .find(|p| p.join("tests/data").is_dir())
        .unwrap_or(manifest)
        .to_path_buf()
}

/// `tests/data/NAME` of the workspace.
pub fn fixture(name: &str) -> PathBuf {
    workspace_root().join("tests/data").join(name)
}

/// `../shared/data/NAME` beside the workspace, or `None` (with a printed reason) when it is
/// absent.
pub fn shared_data(name: &str) -> Option<PathBuf> {
    let path = workspace_root().join("../shared/data").join(name);
    if path.exists() {
        Some(path)
    } else {
        eprintln!("skipping: {} is not present", path.display());
        None
    }
}
