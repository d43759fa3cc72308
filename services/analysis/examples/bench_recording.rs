//! Records one full-length `paper-fit` run (240 s, EKF, σ 0.1) the way the fleet does, then
//! measures `report` against the bare `mcap` read of the same file:
//! `cargo run --release -p flotilla-analysis --example bench_recording [-- DIR]`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/common/mod.rs"]
mod common;

use flotilla_core::sim::Method;

fn main() {
    let dir = std::env::args().nth(1).map(std::path::PathBuf::from);
    let tmp = tempfile::tempdir().unwrap();
    let dir = dir.unwrap_or_else(|| tmp.path().to_path_buf());
    std::fs::create_dir_all(&dir).unwrap();
    let text = flotilla_scenario::presets::text("paper-fit").unwrap();
    let scenario = flotilla_scenario::parse(text, "paper-fit").unwrap();
    let path = dir.join("paper-fit-ekf-level1-run0.mcap");
    if !path.exists() {
        common::record_run(&scenario, Method::Ekf, 1, 0, &path, 1 << 20);
    }
    let bytes = std::fs::metadata(&path).unwrap().len();
    println!("{} ({bytes} bytes)", path.display());
    let result = flotilla_analysis::bench::bench(&[path], 3).unwrap();
    println!("{}", result.text());
}
