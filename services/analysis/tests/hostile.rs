//! Files that lie about their size: one sample at tick 10⁸ or `u64::MAX` must not make
//! `report`, `plot` or `export` allocate by tick (the binary runs under an address-space
//! limit far below what a tick-indexed table would take), and a seeded fuzz run of
//! mutations of a real recording must give results or errors naming the file, never a
//! panic.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Instant;

use flotilla_analysis::{ReportOptions, analyse};
use flotilla_proto::v1;
use flotilla_record::limits::MAX_TICK;
use flotilla_record::{Recorder, RecorderOptions, RunMetadata, Sample};
use flotilla_testkit::{FuzzRng, mutate};

/// Address space the binary may use: far below the 3.2 GB per series a table indexed by
/// tick 10⁸ would take, far above what the analysis needs.
const ADDRESS_SPACE_KIB: u64 = 1024 * 1024;

/// A recording with one state of `leader` and `f1` and one error sample of `f1`, all at
/// `tick`.
fn one_sample_at(path: &Path, tick: u64) {
    let meta = BTreeMap::from([("method".to_owned(), "stable-tracking".to_owned())]);
    let mut recorder =
        Recorder::create(RecorderOptions::new(path, common::RUN_START_NS), RunMetadata::new(meta)).unwrap();
    let now = Instant::now();
    let sim_time = Some(prost_types::Duration { seconds: 1, nanos: 0 });
    for (id, x) in [("leader", 0.0), ("f1", -1.0)] {
        let state = v1::RobotState {
            robot_id: id.into(),
            tick,
            sequence: tick,
            sim_time,
            pose: Some(v1::Pose2D { x, y: 0.0, theta: 0.0 }),
            applied: Some(v1::Velocity2D { v: 0.0, omega: 0.0 }),
        };
        recorder.record(Sample::State(&state), now).unwrap();
    }
    let error = v1::TrackingErrorSample {
        robot_id: "f1".into(),
        leader_id: "leader".into(),
        tick,
        sequence: tick,
        sim_time,
        waypoint: Some(v1::Pose2D { x: 0.0, y: 0.0, theta: 0.0 }),
        error: Some(v1::ErrorPosture { x_e: 0.5, y_e: 0.0, theta_e: 0.0 }),
        world_error: Some(v1::WorldError { dx: 0.0, dy: 0.0, dtheta: 0.0 }),
        controller: v1::Controller::StableTracking as i32,
    };
    recorder.record(Sample::Error(&error), now).unwrap();
    recorder.finish().unwrap();
}

/// Runs `flotilla-analysis ARGS` with its address space limited.
fn bounded(args: &[&str]) -> Output {
    Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -v {ADDRESS_SPACE_KIB} && exec \"$0\" \"$@\""))
        .arg(env!("CARGO_BIN_EXE_flotilla-analysis"))
        .args(args)
        .output()
        .unwrap()
}

fn check(out: &Output, what: &str) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{what}: {:?}\n{stderr}", out.status);
    stderr
}

#[test]
fn one_sample_at_a_far_tick_is_analysed_in_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    for (name, tick) in [("far", MAX_TICK), ("max", u64::MAX)] {
        let file = dir.path().join(format!("{name}.mcap"));
        one_sample_at(&file, tick);
        let f = file.to_str().unwrap();
        let out = bounded(&["report", "--format", "json", f]);
        let stderr = check(&out, &format!("report {name}"));
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let plot_dir = dir.path().join(format!("plot-{name}"));
        let plot = bounded(&["plot", "--out", plot_dir.to_str().unwrap(), f]);
        // With every sample skipped there is nothing to draw: an error naming the file.
        let stderr_plot = if tick == MAX_TICK {
            check(&plot, "plot")
        } else {
            String::from_utf8_lossy(&plot.stderr).into_owned()
        };
        let export_dir = dir.path().join(format!("export-{name}"));
        let stderr_export = check(&bounded(&["export", "--out", export_dir.to_str().unwrap(), f]), "export");
        if tick == MAX_TICK {
            // At the limit: analysed as any sample.
            assert_eq!(report["groups"][0]["ticks"], 1, "{report}");
            assert_eq!(report["groups"][0]["overall"]["ensemble"]["x"], 0.5, "{report}");
            assert!(stderr.is_empty(), "{stderr}");
        } else {
            // Beyond it: skipped, and every command says so, naming the file.
            assert!(report["groups"].as_array().unwrap().is_empty(), "{report}");
            assert!(
                !plot.status.success() && stderr_plot.contains(&format!("{f}: nothing to plot")),
                "{stderr_plot}"
            );
            for text in [&stderr, &stderr_plot, &stderr_export] {
                assert!(text.contains(&format!("{f}: 3 samples with a tick above {MAX_TICK}")), "{text}");
            }
        }
    }
}

#[test]
fn the_address_space_limit_is_real() {
    // The guard of the test above: a process that does allocate gigabytes fails under it.
    let out = Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -v {ADDRESS_SPACE_KIB} && exec python3 -c 'bytearray(3 << 30)'"))
        .output()
        .unwrap();
    assert!(!out.status.success(), "3 GiB fit under the limit");
}

#[test]
fn fuzz_report_with_seeded_mutations_of_a_real_recording() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let positions: Vec<[(f64, f64); 3]> =
        (0..30).map(|k| [(k as f64, 0.0), (k as f64, 1.0), (k as f64, 2.0)]).collect();
    let errors: Vec<[(f64, f64, f64); 2]> =
        (0..30).map(|k| [(0.1 * k as f64, 0.0, 0.1), (0.0, 0.2, -0.1)]).collect();
    let meta = BTreeMap::from([("method".to_owned(), "stable-tracking".to_owned())]);
    common::synthetic(&path, meta, &positions, &errors);
    let original = std::fs::read(&path).unwrap();
    let mut rng = FuzzRng::new(2010);
    let case_path: PathBuf = dir.path().join("case.mcap");
    let (mut ok, mut failed) = (0, 0);
    for case in 0..2000 {
        std::fs::write(&case_path, mutate(&mut rng, &original)).unwrap();
        match analyse(std::slice::from_ref(&case_path), &ReportOptions::default()) {
            Ok(report) => {
                ok += 1;
                for w in &report.warnings {
                    assert!(w.contains("case.mcap"), "case {case}: a warning does not name the file: {w}");
                }
            }
            Err(e) => {
                failed += 1;
                assert!(
                    e.to_string().contains("case.mcap"),
                    "case {case}: the error does not name the file: {e}"
                );
            }
        }
    }
    assert!(ok > 0 && failed > 0, "the mutations reach both outcomes: {ok} ok, {failed} failed");
}

/// `replay` of files that cannot be replayed: each refused with the file and the reason,
/// never a run of the tick count a file claims.
#[test]
fn replay_refuses_what_it_cannot_replay_and_says_why() {
    use flotilla_analysis::replay::replay;
    let dir = tempfile::tempdir().unwrap();
    let bare = dir.path().join("bare.mcap");
    one_sample_at(&bare, 1);
    let error = replay(&bare).unwrap_err().to_string();
    assert!(error.contains("bare.mcap") && error.contains("no scenario attachment"), "{error}");

    let toml = flotilla_scenario::presets::text("paper-fit").unwrap();
    let claim = |path: &Path, fields: &[(&str, &str)]| {
        let mut run: BTreeMap<String, String> = [
            ("method", "stable-tracking"),
            ("noise_level", "0"),
            ("run", "0"),
            ("clock_mode", "lockstep"),
            ("total_ticks", "100"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect();
        for (k, v) in fields {
            run.insert((*k).to_owned(), (*v).to_owned());
        }
        let metadata = RunMetadata::new(run).with_scenario_toml("paper-fit.toml", toml);
        let mut recorder =
            Recorder::create(RecorderOptions::new(path, common::RUN_START_NS), metadata).unwrap();
        // One error sample of f1 at tick 5: a recording's channels, none of tick 0.
        let error = v1::TrackingErrorSample {
            robot_id: "f1".into(),
            leader_id: "leader".into(),
            tick: 5,
            sequence: 0,
            sim_time: Some(prost_types::Duration { seconds: 0, nanos: 50_000_000 }),
            waypoint: Some(v1::Pose2D { x: 0.0, y: 0.0, theta: 0.0 }),
            error: Some(v1::ErrorPosture { x_e: 0.5, y_e: 0.0, theta_e: 0.0 }),
            world_error: Some(v1::WorldError { dx: 0.0, dy: 0.0, dtheta: 0.0 }),
            controller: v1::Controller::StableTracking as i32,
        };
        recorder.record(Sample::Error(&error), Instant::now()).unwrap();
        recorder.finish().unwrap();
    };
    for (fields, expected) in [
        (vec![("total_ticks", "1000000000000")], "beyond what a recording may hold"),
        (vec![("total_ticks", "0")], "unbounded run"),
        (vec![("clock_mode", "real-time")], "nothing to compare"),
        (vec![("method", "pid")], "unknown method `pid`"),
        (vec![("noise_level", "x")], "`noise_level` in the run metadata is not a whole number"),
    ] {
        let path = dir.path().join("claim.mcap");
        let _ = std::fs::remove_file(&path);
        claim(&path, &fields);
        let error = format!("{:#}", replay(&path).unwrap_err());
        assert!(error.contains(expected), "{fields:?}: {error}");
    }
    // A file that claims 100 ticks and holds no state: the first sample it lacks, at once.
    let path = dir.path().join("empty.mcap");
    claim(&path, &[]);
    match replay(&path) {
        Ok(flotilla_analysis::replay::Replayed::Diverged(d)) => {
            assert_eq!((d.channel.as_str(), d.tick, d.recorded), ("/robot/leader/state", 0, None));
        }
        other => panic!("{other:?}"),
    }
}
