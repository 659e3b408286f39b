//! Integration tests of ddn-dataset: one binary, one module per concern.

// Test helpers outside #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

mod bundled;
mod malformed;
mod official;
mod properties;

use std::path::PathBuf;

/// The official dataset beside the repository, when this checkout has it.
pub fn official_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/ddn-official-dataset");
    if dir.join("instruction.json").is_file() {
        Some(dir)
    } else {
        eprintln!("skipped: {} is not there", dir.display());
        None
    }
}
