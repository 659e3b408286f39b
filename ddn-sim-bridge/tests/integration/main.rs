//! Integration tests of ddn-sim-bridge: one binary, a module per concern.

// Test helpers outside #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

mod determinism;
mod expert;
mod limits;
mod malformed;
mod procthor;
mod procthor_10k;
mod properties;
mod simulator;
mod thor;

use std::path::PathBuf;

/// The sample ProcTHOR houses beside the repository, when this checkout has them.
pub fn sample(name: &str) -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/procthor-sample-houses")
        .join(name);
    if p.is_file() {
        Some(p)
    } else {
        eprintln!("skipped: {} is not there", p.display());
        None
    }
}
