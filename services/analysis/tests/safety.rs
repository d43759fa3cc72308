//! `report`'s per-file safety section on small synthetic recordings where two robots cross:
//! the closest approach, the time and the violations below `2r`, with `r` from the
//! attached scenario, else the separation messages, else the default; text and JSON.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::{Duration, Instant};

use flotilla_analysis::format::{SAFETY_PAIRS_SHOWN, json, markdown, text_table};
use flotilla_analysis::safety::RadiusSource;
use flotilla_analysis::{ReportOptions, analyse};
use flotilla_proto::v1;
use flotilla_record::{Recorder, RecorderOptions, RunMetadata, Sample};

fn meta() -> BTreeMap<String, String> {
    BTreeMap::from([
        ("method".to_owned(), "stable-tracking".to_owned()),
        ("sigma_v".to_owned(), "0.01".to_owned()),
        ("sigma_omega".to_owned(), "0.01".to_owned()),
        ("dt".to_owned(), "0.1".to_owned()),
    ])
}

/// `leader`, `f1`, `f2` at dt = 0.1 s. f2 stands at the origin; f1 passes it 0.03 m to the
/// side (below 2r = 0.1 m at ticks 2, 3, 4: 0.058, 0.03, 0.058 m), moves off and comes
/// back once (tick 6: 0.067 m); at tick 7 the leader comes within 0.05 m of f1.
const CROSSING: [[(f64, f64); 3]; 8] = [
    [(0.5, 0.5), (-0.5, 0.03), (0.0, 0.0)],
    [(0.5, 0.5), (-0.2, 0.03), (0.0, 0.0)],
    [(0.5, 0.5), (-0.05, 0.03), (0.0, 0.0)],
    [(0.5, 0.5), (0.0, 0.03), (0.0, 0.0)],
    [(0.5, 0.5), (0.05, 0.03), (0.0, 0.0)],
    [(0.5, 0.5), (0.3, 0.03), (0.0, 0.0)],
    [(0.5, 0.5), (0.06, 0.03), (0.0, 0.0)],
    [(0.5, 0.08), (0.5, 0.03), (0.0, 0.0)],
];

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

/// The plant's separation message of tick `k` (only its radius matters to the report).
fn separation(k: u64, radius: f64) -> v1::Separation {
    v1::Separation {
        tick: k,
        sequence: k,
        min_distance: 0.3,
        robot_a: "f1".into(),
        robot_b: "f2".into(),
        radius,
        ..v1::Separation::default()
    }
}

fn record(path: &Path, scenario: Option<&str>, separations: &[v1::Separation]) {
    let errors = [[(0.0, 0.0, 0.0); 2]; CROSSING.len()];
    common::synthetic_full(path, meta(), scenario, &CROSSING, &errors, &[], separations);
}

/// `pairs` as (a, b, min distance, seconds below, violations).
fn pairs(report: &flotilla_analysis::report::FileReport) -> Vec<(String, String, f64, f64, u64)> {
    let s = &report.safety;
    s.pairs
        .iter()
        .map(|p| (p.robot_a.clone(), p.robot_b.clone(), p.min_distance, p.seconds_below, p.violations))
        .collect()
}

#[test]
fn two_robots_crossing_give_exact_counts_with_the_default_radius() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("crossing.mcap");
    record(&path, None, &[]);
    let report = analyse(std::slice::from_ref(&path), &ReportOptions::default()).unwrap();
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    let s = &report.files[0].safety;
    assert_eq!((s.radius, s.radius_source), (0.05, RadiusSource::Default));
    assert_eq!(s.min_distance, Some(0.03));
    assert_eq!(s.min_tick, Some(3));
    assert_eq!(s.min_pair, Some(["f1".to_owned(), "f2".to_owned()]));
    assert_eq!(report.files[0].min_distance_m, Some(0.03), "the same closest approach");
    // Ticks 2, 3, 4, 6 (f1–f2) and 7 (f1–leader).
    assert_eq!(s.seconds_below, 0.5);
    assert_eq!(s.violations, 3);
    let p = pairs(&report.files[0]);
    assert_eq!(p.len(), 2, "{p:?}");
    assert_eq!((p[0].0.as_str(), p[0].1.as_str(), p[0].2, p[0].3, p[0].4), ("f1", "f2", 0.03, 0.4, 2));
    assert_eq!((p[1].0.as_str(), p[1].1.as_str(), p[1].3, p[1].4), ("f1", "leader", 0.1, 1));
    assert!(close(p[1].2, 0.05), "{}", p[1].2);

    let text = text_table(&report);
    assert!(text.contains("r = 0.05 m (the default), pairs closer than 2r = 0.1 m"), "{text}");
    assert!(text.contains("closest 0.0300 m at tick 3 (f1–f2); 0.50 s with a pair closer than 2r; 3 violation(s) by 2 pair(s)"), "{text}");
    assert!(text.contains("pair       min distance m  seconds below  violations"), "{text}");
    assert!(text.contains("f1–f2              0.0300           0.40           2"), "{text}");
    assert!(markdown(&report).contains("| f1–leader | 0.0500 | 0.10 | 1 |"));

    let value: serde_json::Value = serde_json::from_str(&json(&report).unwrap()).unwrap();
    let safety = &value["files"][0]["safety"];
    let keys: BTreeSet<&str> = safety.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(
        keys,
        BTreeSet::from([
            "radius",
            "min_distance",
            "min_tick",
            "min_pair",
            "seconds_below",
            "violations",
            "pairs"
        ])
    );
    assert_eq!(safety["min_pair"], serde_json::json!(["f1", "f2"]));
    assert_eq!(safety["min_tick"], 3);
    assert_eq!(safety["violations"], 3);
    assert_eq!(safety["seconds_below"], 0.5);
    assert_eq!(
        safety["pairs"][0],
        serde_json::json!({ "robot_a": "f1", "robot_b": "f2", "min_distance": 0.03, "seconds_below": 0.4, "violations": 2 })
    );
    // Deterministic: the same file gives the same document.
    let again = analyse(&[path], &ReportOptions::default()).unwrap();
    assert_eq!(json(&again).unwrap(), json(&report).unwrap());
}

#[test]
fn the_radius_comes_from_the_separation_messages_without_a_scenario() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("separation.mcap");
    // A message with a radius that is no radius is not believed.
    let radius = |k: u64| match k {
        0 => f64::NAN,
        1 => -1.0,
        _ => 0.02,
    };
    let separations: Vec<v1::Separation> = (0..8).map(|k| separation(k, radius(k))).collect();
    record(&path, None, &separations);
    let report = analyse(&[path], &ReportOptions::default()).unwrap();
    let s = &report.files[0].safety;
    // 2r = 0.04 m: only the pass at tick 3 (0.03 m).
    assert_eq!((s.radius, s.radius_source), (0.02, RadiusSource::Separation));
    assert_eq!((s.violations, s.seconds_below), (1, 0.1));
    assert_eq!(pairs(&report.files[0]), [("f1".to_owned(), "f2".to_owned(), 0.03, 0.1, 1)]);
    assert!(text_table(&report).contains("r = 0.02 m (the plant's /fleet/separation messages)"));
}

#[test]
fn the_attached_scenarios_radius_wins_over_the_messages() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scenario.mcap");
    let preset = flotilla_scenario::presets::text("paper-fit").unwrap();
    assert!(!preset.contains("[safety]"));
    let scenario = format!("{preset}\n[safety]\nradius = 0.026\n");
    flotilla_scenario::parse(&scenario, "test").unwrap();
    let separations: Vec<v1::Separation> = (0..8).map(|k| separation(k, 0.02)).collect();
    record(&path, Some(&scenario), &separations);
    let report = analyse(&[path], &ReportOptions::default()).unwrap();
    let s = &report.files[0].safety;
    // 2r = 0.052 m: f1–f2 at tick 3 (0.03 m) and f1–leader at tick 7 (0.05 m).
    assert_eq!((s.radius, s.radius_source), (0.026, RadiusSource::Scenario));
    assert_eq!((s.violations, s.seconds_below), (2, 0.2));
    let names: Vec<(String, String)> = pairs(&report.files[0]).into_iter().map(|p| (p.0, p.1)).collect();
    assert_eq!(names, [("f1".into(), "f2".into()), ("f1".into(), "leader".into())]);
}

#[test]
fn text_shows_the_closest_twenty_pairs_and_json_all() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pile.mcap");
    let mut recorder = Recorder::create(RecorderOptions::new(&path, 0), RunMetadata::new(meta())).unwrap();
    let now = Instant::now();
    // Eight robots on a line 1/128 m apart: all 28 pairs within 2r = 0.1 m, for one tick.
    let ids: Vec<String> = (0..8).map(|i| format!("r{i}")).collect();
    for tick in 0..2u64 {
        let sim_time =
            Some(prost_types::Duration { seconds: 0, nanos: i32::try_from(tick).unwrap() * 100_000_000 });
        for (i, id) in ids.iter().enumerate() {
            let x = if tick == 0 { i as f64 / 128.0 } else { i as f64 };
            let state = v1::RobotState {
                robot_id: id.clone(),
                tick,
                sequence: tick,
                sim_time,
                pose: Some(v1::Pose2D { x, y: 0.0, theta: 0.0 }),
                applied: Some(v1::Velocity2D { v: 0.0, omega: 0.0 }),
            };
            recorder.record(Sample::State(&state), now + Duration::from_millis(tick)).unwrap();
        }
        let error = v1::TrackingErrorSample {
            robot_id: "r1".into(),
            leader_id: "r0".into(),
            tick,
            sequence: tick,
            sim_time,
            waypoint: Some(v1::Pose2D { x: 0.0, y: 0.0, theta: 0.0 }),
            error: Some(v1::ErrorPosture { x_e: 0.0, y_e: 0.0, theta_e: 0.0 }),
            world_error: Some(v1::WorldError { dx: 0.0, dy: 0.0, dtheta: 0.0 }),
            controller: v1::Controller::StableTracking as i32,
        };
        recorder.record(Sample::Error(&error), now).unwrap();
    }
    recorder.finish().unwrap();
    let report = analyse(&[path], &ReportOptions::default()).unwrap();
    let s = &report.files[0].safety;
    assert_eq!((s.pairs.len(), s.violations, s.seconds_below), (28, 28, 0.1));
    // Closest first (the seven neighbours at 1/128 m, by names), then by distance.
    assert!(s.pairs.windows(2).all(|w| w[0].min_distance <= w[1].min_distance));
    assert_eq!((s.pairs[0].robot_a.as_str(), s.pairs[0].robot_b.as_str()), ("r0", "r1"));
    assert_eq!((s.pairs[27].robot_a.as_str(), s.pairs[27].robot_b.as_str()), ("r0", "r7"));
    let text = text_table(&report);
    let rows = text.lines().filter(|l| l.starts_with('r') && l.contains('–')).count();
    assert_eq!(rows, SAFETY_PAIRS_SHOWN, "{text}");
    assert!(text.contains("… and 8 more pair(s): `--format json` lists them all"), "{text}");
    let value: serde_json::Value = serde_json::from_str(&json(&report).unwrap()).unwrap();
    assert_eq!(value["files"][0]["safety"]["pairs"].as_array().unwrap().len(), 28);
}
