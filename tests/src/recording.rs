//! Recordings made by a test: found in a folder, and read by the independent reader (the
//! Python `mcap` and `mcap-protobuf-support` packages, `tests/python/read_mcap.py`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use crate::{run_with_timeout, workspace_root};

/// The reader's JSON summary of `path`, or its output when it fails.
pub fn read_mcap(path: &Path) -> Result<serde_json::Value, String> {
    let out = run_with_timeout(
        Command::new("python3").arg(workspace_root().join("tests/python/read_mcap.py")).arg(path),
        Duration::from_secs(120),
    );
    if !out.status.success() {
        return Err(format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("reader output: {e}"))
}

/// The `.mcap` files in `dir`, sorted.
#[must_use]
pub fn mcap_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    files.retain(|p| p.extension().is_some_and(|e| e == "mcap"));
    files.sort();
    files
}
