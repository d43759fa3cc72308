//! `report` against the in-process Monte Carlo, hand-checked figures, grouping, formats,
//! truncated and invalid files.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;
use std::process::Command;

use common::{RUNS, rel};
use flotilla_analysis::format::{CSV_HEADER, csv, json, markdown, text_table};
use flotilla_analysis::{AnalysisError, ReportOptions, analyse};
use flotilla_core::sim::Method;
use flotilla_proto::v1;
use flotilla_repro::{RunOptions, run_experiment};

fn close(a: f64, b: f64, what: &str) {
    assert!(rel(a, b) <= 1e-12, "{what}: {a} vs {b} (rel {:e})", rel(a, b));
}

#[test]
fn equals_the_in_process_monte_carlo_grouped_with_the_paper_beside() {
    let dir = tempfile::tempdir().unwrap();
    let (scenario, files) = common::record_all(dir.path());
    let expected = run_experiment(
        &scenario,
        &RunOptions { threads: Some(1), on_run_done: None, ..RunOptions::default() },
    )
    .unwrap();
    let report = analyse(&files, &ReportOptions::default()).unwrap();
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    // Two methods × two noise levels, stable tracking first, σ ascending: the repro's order.
    assert_eq!(report.groups.len(), 4);
    assert_eq!(expected.cases.len(), 4);
    for (g, case) in report.groups.iter().zip(&expected.cases) {
        assert_eq!(g.method, Some(case.method));
        assert_eq!((g.sigma_v, g.sigma_omega), (Some(case.sigma_v), Some(case.sigma_omega)));
        assert_eq!(g.files.len(), RUNS as usize);
        assert_eq!(g.ticks as u64, expected.ticks);
        for (ours, theirs, what) in
            [(g.overall.per_run, case.per_run, "per-run"), (g.overall.ensemble, case.ensemble, "ensemble")]
        {
            close(ours.x, theirs.x, what);
            close(ours.y, theirs.y, what);
            close(ours.theta_deg, theirs.theta_deg, what);
        }
        assert_eq!(g.followers.len(), case.followers.len());
        for (f, c) in g.followers.iter().zip(&case.followers) {
            assert_eq!(f.id, c.id);
            close(f.per_run.x, c.rms.x, "follower rms x");
            close(f.per_run.theta_deg, c.rms.theta_deg, "follower rms θ");
            close(f.max_abs.x, c.max_abs.x, "follower max x");
            close(f.max_abs.y, c.max_abs.y, "follower max y");
            close(f.max_abs.theta_deg, c.max_abs.theta_deg, "follower max θ");
            assert_eq!(f.samples, u64::from(RUNS) * expected.ticks);
        }
        // Every group of paper-fit is a row of Table 1.
        let p = g.paper.expect("paper row");
        let row = flotilla_scenario::paper::row(case.method, case.sigma_v, case.sigma_omega).unwrap();
        assert_eq!((p.paper.x, p.paper.y, p.paper.theta_deg), (row.x, row.y, row.theta_deg));
        close(p.ensemble_ratio.x, g.overall.ensemble.x / row.x, "ratio");
        close(p.per_run_ratio.theta_deg, g.overall.per_run.theta_deg / row.theta_deg, "ratio");
    }
    let table = text_table(&report);
    assert!(table.contains("Table 1 beside the paper's"), "{table}");
    assert!(table.contains("EKF ensemble") && table.contains("stable tracking per-run"), "{table}");
    assert!(markdown(&report).contains("| follower | samples |"));

    // JSON parses back with the same figures.
    let value: serde_json::Value = serde_json::from_str(&json(&report).unwrap()).unwrap();
    assert_eq!(value["format_version"], 1);
    let groups = value["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 4);
    assert_eq!(groups[2]["method"], "ekf");
    assert_eq!(groups[0]["overall"]["per_run"]["x"].as_f64().unwrap(), report.groups[0].overall.per_run.x);
    assert_eq!(groups[0]["paper"]["paper"]["theta_deg"].as_f64().unwrap(), 0.0609);

    // CSV parses back: the header, a line per follower and an `all` line per group.
    let text = csv(&report).unwrap();
    let mut reader = csv::Reader::from_reader(text.as_bytes());
    assert_eq!(reader.headers().unwrap().iter().collect::<Vec<_>>(), CSV_HEADER.to_vec());
    let rows: Vec<csv::StringRecord> = reader.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 4 * 4);
    let all = &rows[3];
    assert_eq!((&all[0], &all[4]), ("stable-tracking", "all"));
    assert_eq!(all[9].parse::<f64>().unwrap(), report.groups[0].overall.ensemble.x);
    assert_eq!(all[21].parse::<f64>().unwrap(), 2.0224e-4);
    assert_eq!(&rows[0][21], "", "the paper's columns are on the `all` line only");
}

fn meta(method: &str, sigma: &str) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("method".to_owned(), method.to_owned()),
        ("sigma_v".to_owned(), sigma.to_owned()),
        ("sigma_omega".to_owned(), sigma.to_owned()),
        ("dt".to_owned(), "0.1".to_owned()),
    ])
}

#[test]
fn max_final_convergence_and_distance_by_hand() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.mcap");
    // Leader at the origin; f1 at (3, 4) then closer; f2 far. Closest pair: leader–f1 at
    // tick 2, distance 0.5 (0.3, 0.4).
    let positions = [
        [(0.0, 0.0), (3.0, 4.0), (10.0, 0.0)],
        [(0.0, 0.0), (0.6, 0.8), (10.0, 0.0)],
        [(0.0, 0.0), (0.3, 0.4), (10.0, 0.0)],
        [(0.0, 0.0), (0.6, 0.8), (10.0, 0.0)],
    ];
    // f1: x 0.05, -0.02 (over the threshold until tick 1), then under; θ up to 190° wraps
    // to -170°. f2: settles at tick 1, breaks out at tick 2, settles at tick 3.
    let d = f64::to_radians;
    let errors = [
        [(0.05, 0.0, d(10.0)), (0.0, 0.0, 0.0)],
        [(-0.02, 0.001, d(190.0)), (0.001, 0.0, 0.0)],
        [(0.005, -0.003, d(-5.0)), (0.0, 0.02, 0.0)],
        [(0.002, 0.004, d(2.0)), (0.0, -0.001, d(-1.0))],
    ];
    common::synthetic(&path, meta("stable-tracking", "0.05"), &positions, &errors);
    let report = analyse(std::slice::from_ref(&path), &ReportOptions::default()).unwrap();
    assert_eq!(report.groups.len(), 1);
    let g = &report.groups[0];
    assert!(g.paper.is_none(), "σ 0.05 is no row of the paper's");
    assert!((g.min_distance_m.unwrap() - 0.5).abs() < 1e-12, "{:?}", g.min_distance_m);
    assert_eq!(report.files[0].min_distance_m, g.min_distance_m);
    let f1 = &g.followers[0];
    assert_eq!(f1.id, "f1");
    assert!((f1.max_abs.x - 0.05).abs() < 1e-15 && (f1.max_abs.y - 0.004).abs() < 1e-15);
    assert!((f1.max_abs.theta_deg - 170.0).abs() < 1e-9, "{}", f1.max_abs.theta_deg);
    assert_eq!((f1.final_error.x, f1.final_error.y), (0.002, 0.004));
    assert!((f1.final_error.theta_deg - 2.0).abs() < 1e-12);
    assert!((f1.convergence_time_s.unwrap() - 0.2).abs() < 1e-12, "{:?}", f1.convergence_time_s);
    let f2 = &g.followers[1];
    assert!((f2.convergence_time_s.unwrap() - 0.3).abs() < 1e-12, "{:?}", f2.convergence_time_s);
    assert!((g.overall.convergence_time_s.unwrap() - 0.3).abs() < 1e-12);
    assert!((g.overall.max_abs.y - 0.02).abs() < 1e-15);
    assert!((g.overall.final_error.x - 0.001).abs() < 1e-15);
    // One file, so the ensemble of one follower is its own RMS.
    assert!(rel(f1.ensemble.x, f1.per_run.x) < 1e-12);
    let rms_x = ((0.05f64.powi(2) + 0.02f64.powi(2) + 0.005f64.powi(2) + 0.002f64.powi(2)) / 4.0).sqrt();
    assert!(rel(f1.per_run.x, rms_x) < 1e-12);
    // A stricter threshold: f1 never settles.
    let strict = analyse(&[path], &ReportOptions { convergence_threshold: 0.001 }).unwrap();
    assert_eq!(strict.groups[0].followers[0].convergence_time_s, None);
    assert_eq!(strict.groups[0].overall.unconverged, 2);
}

#[test]
fn the_runs_events_are_listed_in_every_format() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("events.mcap");
    let positions = [[(0.0, 0.0), (0.3, 0.4), (1.0, 0.0)]; 3];
    let errors = [[(0.0, 0.0, 0.0); 2]; 3];
    let event = |tick, sequence, kind, subject: &str, role: &str, detail: &str| v1::FleetEvent {
        tick,
        sequence,
        formation_epoch: 1,
        ..v1::FleetEvent::about(kind, subject, role, detail)
    };
    let events = [
        event(1, 0, v1::FleetEventKind::RobotStopped, "f2", "", "command timeout (last command 510 ms old)"),
        event(1, 1, v1::FleetEventKind::PeerLeft, "f2", "follower", "liveliness token gone"),
        event(2, 2, v1::FleetEventKind::FormationChanged, "", "", "shape=line;spacing=0.3"),
    ];
    common::synthetic_with_events(&path, meta("stable-tracking", "0.01"), &positions, &errors, &events);
    let report = analyse(std::slice::from_ref(&path), &ReportOptions::default()).unwrap();
    let listed = &report.files[0].events;
    assert_eq!(listed.len(), 3, "{listed:?}");
    assert_eq!(
        (listed[0].kind.as_str(), listed[0].subject.as_str(), listed[0].tick),
        ("robot-stopped", "f2", 1)
    );
    assert!((listed[0].time_s - 0.1).abs() < 1e-12);
    assert_eq!((listed[1].kind.as_str(), listed[1].role.as_str()), ("peer-left", "follower"));
    assert_eq!(listed[2].detail, "shape=line;spacing=0.3");
    assert_eq!(report.files[0].events_not_listed, 0);
    let text = text_table(&report);
    assert!(text.contains("robot-stopped      f2"), "{text}");
    assert!(text.contains("command timeout (last command 510 ms old)"), "{text}");
    let markdown = markdown(&report);
    assert!(
        markdown.contains("| 0.20 | 2 | 1 | formation-changed |  | shape=line;spacing=0.3 |"),
        "{markdown}"
    );
    let json: serde_json::Value = serde_json::from_str(&json(&report).unwrap()).unwrap();
    assert_eq!(json["files"][0]["events"][1]["subject"], "f2");
}

#[test]
fn runs_that_changed_formation_or_stopped_robots_are_not_set_beside_table_1() {
    let dir = tempfile::tempdir().unwrap();
    let positions = [[(0.0, 0.0), (0.3, 0.4), (1.0, 0.0)]; 3];
    let errors = [[(0.001, 0.0, 0.0); 2]; 3];
    let event = |kind, subject: &str, role: &str| v1::FleetEvent {
        tick: 1,
        ..v1::FleetEvent::about(kind, subject, role, "")
    };
    // Peers coming and going alone leave the experiment as it was; a formation change or
    // a stopped robot does not.
    let cases = [
        ("joined", vec![event(v1::FleetEventKind::PeerJoined, "f1", "follower")], true),
        ("changed", vec![event(v1::FleetEventKind::FormationChanged, "", "")], false),
        ("stopped", vec![event(v1::FleetEventKind::RobotStopped, "f2", "")], false),
    ];
    let clean = dir.path().join("clean.mcap");
    common::synthetic(&clean, meta("stable-tracking", "0.01"), &positions, &errors);
    for (name, events, compared) in cases {
        let path = dir.path().join(format!("{name}.mcap"));
        common::synthetic_with_events(&path, meta("stable-tracking", "0.01"), &positions, &errors, &events);
        let report = analyse(&[clean.clone(), path.clone()], &ReportOptions::default()).unwrap();
        let g = &report.groups[0];
        assert_eq!(g.paper.is_some(), compared, "{name}: {g:?}");
        assert_eq!(g.paper_left_out.is_none(), compared, "{name}: {g:?}");
        if !compared {
            let why = g.paper_left_out.as_deref().unwrap();
            assert!(
                why.starts_with("1 of 2 file(s) changed formation, had robots stopped or commands limited"),
                "{why}"
            );
            assert!(why.ends_with(&path.display().to_string()), "{why}");
            let text = text_table(&report);
            assert!(text.contains("Table 1 beside the paper's: left out for stable tracking"), "{text}");
            assert!(!text.contains("(ratio: ours / paper)"), "{text}");
            let json: serde_json::Value = serde_json::from_str(&json(&report).unwrap()).unwrap();
            assert_eq!(json["groups"][0]["paper_left_out"], why);
        }
    }
}

#[test]
fn groups_by_method_and_noise() {
    let dir = tempfile::tempdir().unwrap();
    let positions = [[(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)]; 3];
    let errors = [[(0.001, 0.0, 0.0), (0.002, 0.0, 0.0)]; 3];
    let mut files = Vec::new();
    for (name, method, sigma) in [
        ("a", "ekf", "0.1"),
        ("b", "stable-tracking", "0.1"),
        ("c", "ekf", "0.1"),
        ("d", "stable-tracking", "0.01"),
    ] {
        let path = dir.path().join(format!("{name}.mcap"));
        common::synthetic(&path, meta(method, sigma), &positions, &errors);
        files.push(path);
    }
    let report = analyse(&files, &ReportOptions::default()).unwrap();
    let keys: Vec<(Option<Method>, Option<f64>, usize)> =
        report.groups.iter().map(|g| (g.method, g.sigma_v, g.files.len())).collect();
    assert_eq!(
        keys,
        [
            (Some(Method::StableTracking), Some(0.01), 1),
            (Some(Method::StableTracking), Some(0.1), 1),
            (Some(Method::Ekf), Some(0.1), 2),
        ]
    );
    assert!(report.groups[2].files[0].ends_with("a.mcap") && report.groups[2].files[1].ends_with("c.mcap"));
    assert!(report.groups.iter().all(|g| g.paper.is_some()), "all three are rows of Table 1");
}

#[test]
fn truncated_file_gives_partial_results_and_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = common::scenario();
    let path = dir.path().join("crash.mcap");
    // Small chunks, so the cut leaves whole chunks before it.
    common::record_run(&scenario, Method::StableTracking, 0, 0, &path, 16 * 1024);
    let full = analyse(std::slice::from_ref(&path), &ReportOptions::default()).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5]).unwrap();
    let partial = analyse(std::slice::from_ref(&cut), &ReportOptions::default()).unwrap();
    assert_eq!(partial.warnings.len(), 1, "{:?}", partial.warnings);
    let w = &partial.warnings[0];
    assert!(w.contains("cut.mcap") && w.contains("truncated") && w.contains("bytes"), "{w}");
    let (read, whole) = (&partial.files[0].read, &full.files[0].read);
    assert!(read.truncated.is_some() && whole.truncated.is_none());
    assert!(read.error_samples > 0 && read.error_samples < whole.error_samples, "{read:?}");
    assert!(w.contains(&format!("{} error samples", read.error_samples)), "{w}");
    assert_eq!(partial.groups[0].overall.samples, read.error_samples);

    // The binary prints the warning on stderr and succeeds.
    let out = Command::new(env!("CARGO_BIN_EXE_flotilla-analysis")).arg("report").arg(&cut).output().unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("truncated"));
}

#[test]
fn a_file_cut_before_its_channels_is_called_truncated() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    common::record_run(&common::scenario(), Method::StableTracking, 0, 0, &path, 16 * 1024);
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut100.mcap");
    std::fs::write(&cut, &bytes[..100]).unwrap();
    let err = analyse(std::slice::from_ref(&cut), &ReportOptions::default()).unwrap_err();
    assert!(matches!(err, AnalysisError::TruncatedBeforeChannels { file_bytes: 100, .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("cut100.mcap") && msg.contains("truncated after 100 bytes"), "{msg}");
    assert!(!msg.contains("no Flotilla channels"), "{msg}");
}

#[test]
fn not_mcap_and_no_flotilla_channels_fail_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, "hello, this is not a recording\n").unwrap();
    let err = analyse(std::slice::from_ref(&text), &ReportOptions::default()).unwrap_err();
    assert!(matches!(err, AnalysisError::NotMcap { .. }), "{err}");
    assert!(err.to_string().contains("notes.mcap") && err.to_string().contains("not an MCAP file"), "{err}");

    let other = dir.path().join("other.mcap");
    {
        let mut w =
            mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&other).unwrap())).unwrap();
        let channel = w.add_channel(0, "/camera/image", "raw", &BTreeMap::new()).unwrap();
        let header =
            mcap::records::MessageHeader { channel_id: channel, sequence: 0, log_time: 1, publish_time: 1 };
        w.write_to_known_channel(&header, b"pixels").unwrap();
        w.finish().unwrap();
    }
    let err = analyse(std::slice::from_ref(&other), &ReportOptions::default()).unwrap_err();
    assert!(matches!(err, AnalysisError::NoFlotillaChannels { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("other.mcap") && msg.contains("no Flotilla channels") && msg.contains("/camera/image"),
        "{msg}"
    );

    for (file, needle) in [(&text, "not an MCAP file"), (&other, "no Flotilla channels")] {
        let out =
            Command::new(env!("CARGO_BIN_EXE_flotilla-analysis")).arg("report").arg(file).output().unwrap();
        assert!(!out.status.success());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(needle) && stderr.contains(&*file.display().to_string()), "{stderr}");
    }
}
