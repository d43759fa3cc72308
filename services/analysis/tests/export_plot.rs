//! `export` (CSV, TUM, waypoints), `plot` (8 figures) and `bench`, through the library and
//! the binary.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::Command;

use flotilla_core::sim::Method;

#[test]
fn export_writes_csv_tum_and_waypoints() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = common::scenario();
    let path = dir.path().join("run.mcap");
    common::record_run(&scenario, Method::Ekf, 0, 1, &path, 1 << 20);
    let out = dir.path().join("out");
    let done = flotilla_analysis::export(std::slice::from_ref(&path), &out).unwrap();
    let names: Vec<String> =
        done[0].files.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    let mut expected = Vec::new();
    for id in ["f1", "f2", "f3", "leader"] {
        expected.push(format!("{id}.csv"));
        expected.push(format!("{id}.tum"));
        if id != "leader" {
            expected.push(format!("{id}_waypoints.csv"));
            expected.push(format!("{id}_waypoints.tum"));
        }
    }
    expected.sort();
    assert_eq!(names, expected);
    let ticks = scenario.ticks() as usize;
    let tum = std::fs::read_to_string(out.join("run/f2.tum")).unwrap();
    assert_eq!(tum.lines().count(), ticks);
    for line in tum.lines() {
        let fields: Vec<f64> = line.split(' ').map(|f| f.parse().unwrap()).collect();
        assert_eq!(fields.len(), 8, "{line}");
        assert_eq!(fields[3], 0.0, "z");
        let norm = fields[4..].iter().map(|q| q * q).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-12, "{line}");
    }
    let csv = std::fs::read_to_string(out.join("run/leader.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,x,y,theta"));
    assert_eq!(lines.count(), ticks);
    // The CSV and TUM of a robot agree: yaw from the quaternion is the CSV's θ.
    let first_csv: Vec<f64> = std::fs::read_to_string(out.join("run/f2.csv"))
        .unwrap()
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .map(|f| f.parse().unwrap())
        .collect();
    let first_tum: Vec<f64> = tum.lines().next().unwrap().split(' ').map(|f| f.parse().unwrap()).collect();
    assert_eq!(first_csv[1], first_tum[1]);
    let yaw = 2.0 * first_tum[6].atan2(first_tum[7]);
    assert!((yaw - first_csv[3]).abs() < 1e-12);
    let waypoints = std::fs::read_to_string(out.join("run/f1_waypoints.csv")).unwrap();
    assert_eq!(waypoints.lines().count(), ticks + 1);
    // The waypoints as TUM, stamped as the follower's own trajectory (what `evo_ape tum
    // f1_waypoints.tum f1.tum` associates), each the CSV's waypoint.
    let waypoints_tum = std::fs::read_to_string(out.join("run/f1_waypoints.tum")).unwrap();
    let f1_tum = std::fs::read_to_string(out.join("run/f1.tum")).unwrap();
    let stamps = |text: &str| -> Vec<String> {
        text.lines().map(|l| l.split(' ').next().unwrap().to_owned()).collect()
    };
    assert_eq!(stamps(&waypoints_tum), stamps(&f1_tum));
    for (tum, csv) in waypoints_tum.lines().zip(waypoints.lines().skip(1)) {
        let tum: Vec<f64> = tum.split(' ').map(|f| f.parse().unwrap()).collect();
        let csv: Vec<f64> = csv.split(',').map(|f| f.parse().unwrap()).collect();
        // TUM stamps carry nanoseconds; positions every digit.
        assert!((tum[0] - csv[0]).abs() < 1e-9, "{tum:?} {csv:?}");
        assert_eq!((tum[1], tum[2]), (csv[1], csv[2]));
        assert!((2.0 * tum[6].atan2(tum[7]) - csv[3]).abs() < 1e-12);
    }

    // The binary, on the same file.
    let out2 = dir.path().join("out2");
    let status = Command::new(env!("CARGO_BIN_EXE_flotilla-analysis"))
        .args(["export".as_ref(), path.as_os_str(), "--out".as_ref(), out2.as_os_str()])
        .status()
        .unwrap();
    assert!(status.success());
    assert_eq!(std::fs::read_to_string(out2.join("run/f2.tum")).unwrap(), tum);
}

#[test]
fn plot_writes_eight_figures() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = common::scenario();
    let mut files = Vec::new();
    for method in [Method::StableTracking, Method::Ekf] {
        for run in 0..2 {
            let path = dir.path().join(format!("{}-{run}.mcap", method.as_str()));
            common::record_run(&scenario, method, 0, run, &path, 1 << 20);
            files.push(path);
        }
    }
    let out = dir.path().join("figures");
    let (written, warnings) = flotilla_analysis::plot(&files, &out).unwrap();
    assert!(warnings.is_empty());
    assert_eq!(written.len(), 8, "{written:?}");
    for ext in ["png", "svg"] {
        assert_eq!(written.iter().filter(|p| p.extension().unwrap() == ext).count(), 4);
    }
    for p in &written {
        assert!(std::fs::metadata(p).unwrap().len() > 1000, "{}", p.display());
    }
    let svg = std::fs::read_to_string(
        out.join(
            written
                .iter()
                .find(|p| p.to_string_lossy().contains("x_error") && p.extension().unwrap() == "svg")
                .unwrap(),
        ),
    )
    .unwrap();
    assert!(svg.contains("EKF") && svg.contains("stable tracking"), "both methods in the legend");
}

#[test]
fn bench_prints_both_rates() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    common::record_run(&common::scenario(), Method::StableTracking, 1, 0, &path, 1 << 20);
    let out = Command::new(env!("CARGO_BIN_EXE_flotilla-analysis"))
        .args(["bench".as_ref(), path.as_os_str(), "--repeat".as_ref(), "1".as_ref()])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("report:") && text.contains("mcap raw:") && text.contains("ratio report / raw:"),
        "{text}"
    );
}
