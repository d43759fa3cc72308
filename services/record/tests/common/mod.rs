//! A synthetic fleet run, written through the recorder, and helpers to read files back with
//! the `mcap` crate.

// Test helpers: a failure here is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use flotilla_proto::v1;
use flotilla_record::{Recorder, RecorderOptions, RunMetadata, Sample, Summary};

/// Unix ns of the synthetic run's t = 0 (2023-11-14T22:13:20Z).
pub const RUN_START_NS: u64 = 1_700_000_000_000_000_000;
/// Simulation step.
pub const DT_NS: u64 = 10_000_000;
pub const LEADER: &str = "leader";
pub const FOLLOWERS: [&str; 3] = ["f1", "f2", "f3"];
pub const SCENARIO_TOML: &str = "name = \"synthetic\"\nduration = 2.0\ndt = 0.01\n";

pub fn robots() -> Vec<&'static str> {
    std::iter::once(LEADER).chain(FOLLOWERS).collect()
}

pub fn sim_time(tick: u64) -> Option<prost_types::Duration> {
    let ns = tick * DT_NS;
    Some(prost_types::Duration { seconds: (ns / 1_000_000_000) as i64, nanos: (ns % 1_000_000_000) as i32 })
}

/// The error posture follower `i` reports at `tick`.
pub fn error_posture(i: usize, tick: u64) -> v1::ErrorPosture {
    let t = tick as f64 * 0.05 + i as f64;
    v1::ErrorPosture { x_e: 0.01 * t.sin(), y_e: -0.004 * t.cos(), theta_e: 0.002 * (2.0 * t).sin() }
}

pub fn metadata() -> RunMetadata {
    RunMetadata::new(BTreeMap::from([
        ("scenario".to_owned(), "synthetic".to_owned()),
        ("formation".to_owned(), r#"{"leader":"leader","followers":["f1","f2","f3"]}"#.to_owned()),
        ("method".to_owned(), "stable-tracking".to_owned()),
        ("seed".to_owned(), "2010".to_owned()),
        ("level".to_owned(), "0".to_owned()),
        ("run".to_owned(), "0".to_owned()),
    ]))
    .with_scenario_toml("synthetic.toml", SCENARIO_TOML)
}

/// How a synthetic run deviates from a clean one.
#[derive(Debug, Clone, Default)]
pub struct Faults {
    /// (topic, tick) whose message is never sent: its sequence number goes missing.
    pub drop: Vec<(String, u64)>,
}

/// Every message of the run in the order the fleet would deliver it, per tick: the plant's
/// states, then its clock, then each controller's command, error sample, estimate and (every
/// 10 ticks) the measurement.
pub fn record_ticks(
    recorder: &mut Recorder,
    ticks: std::ops::Range<u64>,
    total: u64,
    faults: &Faults,
    base: Instant,
) {
    let dropped = |topic: &str, tick: u64| faults.drop.iter().any(|(t, k)| t == topic && *k == tick);
    for k in ticks {
        let now = base + Duration::from_nanos(k * DT_NS);
        for (i, id) in robots().into_iter().enumerate() {
            let x = 0.003 * k as f64 - 0.2 * i as f64;
            let state = v1::RobotState {
                robot_id: id.into(),
                tick: k,
                sequence: k,
                sim_time: sim_time(k),
                pose: Some(v1::Pose2D { x, y: 0.1 * i as f64, theta: 0.001 * k as f64 }),
                applied: Some(v1::Velocity2D { v: 0.3, omega: 0.0 }),
            };
            if !dropped(&format!("/robot/{id}/state"), k) {
                recorder.record(Sample::State(&state), now).unwrap();
            }
        }
        let clock = v1::Clock {
            tick: k,
            sequence: k,
            sim_time: sim_time(k),
            mode: v1::ClockMode::Lockstep as i32,
            finished: k + 1 == total,
            total_ticks: total,
            ..v1::Clock::default()
        };
        if !dropped("/clock", k) {
            recorder.record(Sample::Clock(&clock), now).unwrap();
        }
        for (i, id) in robots().into_iter().enumerate() {
            let cmd = v1::VelocityCommand {
                robot_id: id.into(),
                tick: k,
                sequence: k,
                sim_time: sim_time(k),
                command: Some(v1::Velocity2D { v: 0.3, omega: 0.01 * i as f64 }),
                ..v1::VelocityCommand::default()
            };
            if !dropped(&format!("/robot/{id}/cmd"), k) {
                recorder.record(Sample::Command(&cmd), now).unwrap();
            }
            if i == 0 {
                continue;
            }
            let error = v1::TrackingErrorSample {
                robot_id: id.into(),
                leader_id: LEADER.into(),
                tick: k,
                sequence: k,
                sim_time: sim_time(k),
                waypoint: Some(v1::Pose2D { x: 0.003 * k as f64 - 0.2 * i as f64, y: 0.1, theta: 0.0 }),
                error: Some(error_posture(i, k)),
                world_error: Some(v1::WorldError { dx: 0.0, dy: 0.0, dtheta: 0.0 }),
                controller: v1::Controller::StableTracking as i32,
            };
            if !dropped(&format!("/robot/{id}/error"), k) {
                recorder.record(Sample::Error(&error), now).unwrap();
            }
            let estimate = v1::Estimate {
                robot_id: id.into(),
                tick: k,
                sequence: k,
                sim_time: sim_time(k),
                pose: Some(v1::Pose2D { x: 0.0, y: 0.0, theta: 0.0 }),
                covariance: vec![1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-6],
            };
            if !dropped(&format!("/robot/{id}/estimate"), k) {
                recorder.record(Sample::Estimate(&estimate), now).unwrap();
            }
            if k % 10 == 0 {
                let measurement = v1::Measurement {
                    robot_id: id.into(),
                    tick: k,
                    sequence: k / 10,
                    sim_time: sim_time(k),
                    reading: Some(v1::measurement::Reading::Pose(v1::Pose2D { x: 0.0, y: 0.0, theta: 0.0 })),
                };
                recorder.record(Sample::Measurement(&measurement), now).unwrap();
            }
        }
    }
}

/// Options for `path` with the synthetic run's start.
pub fn options(path: &Path) -> RecorderOptions {
    RecorderOptions::new(path, RUN_START_NS)
}

/// Records `ticks` ticks to `options.path` and finishes.
pub fn write_run(options: RecorderOptions, ticks: u64, faults: &Faults) -> Summary {
    let mut recorder = Recorder::create(options, metadata()).unwrap();
    record_ticks(&mut recorder, 0..ticks, ticks, faults, Instant::now());
    recorder.finish().unwrap()
}

/// Message counts per topic a clean run of `ticks` ticks must have.
pub fn expected_counts(ticks: u64) -> BTreeMap<String, u64> {
    let mut counts = BTreeMap::new();
    for id in robots() {
        counts.insert(format!("/robot/{id}/state"), ticks);
        counts.insert(format!("/robot/{id}/pose"), ticks);
        counts.insert(format!("/robot/{id}/cmd"), ticks);
    }
    for id in FOLLOWERS {
        counts.insert(format!("/robot/{id}/error"), ticks);
        counts.insert(format!("/robot/{id}/estimate"), ticks);
        counts.insert(format!("/robot/{id}/measurement"), ticks.div_ceil(10));
    }
    counts.insert("/clock".into(), ticks);
    counts.insert("/tf".into(), ticks * robots().len() as u64);
    // Every 10th tick, and the last one.
    counts.insert("/scene".into(), ticks.div_ceil(10) + u64::from(!(ticks - 1).is_multiple_of(10)));
    counts
}

/// One message as read back: what a repaired file must reproduce exactly.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadMessage {
    pub topic: String,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: Vec<u8>,
}

/// Every message of a complete file, in file order.
pub fn read_messages(bytes: &[u8]) -> Vec<ReadMessage> {
    mcap::MessageStream::new(bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            ReadMessage {
                topic: m.channel.topic.clone(),
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: m.data.into_owned(),
            }
        })
        .collect()
}

pub fn counts(messages: &[ReadMessage]) -> BTreeMap<String, u64> {
    let mut counts = BTreeMap::new();
    for m in messages {
        *counts.entry(m.topic.clone()).or_default() += 1;
    }
    counts
}

/// Metadata records by name, read through the summary's indexes.
pub fn metadata_records(bytes: &[u8]) -> BTreeMap<String, BTreeMap<String, String>> {
    let summary = mcap::Summary::read(bytes).unwrap().expect("a summary section");
    summary
        .metadata_indexes
        .iter()
        .map(|index| {
            let m = mcap::read::metadata(bytes, index).unwrap();
            (m.name, m.metadata)
        })
        .collect()
}

/// (name, media type, data) of every attachment, through the summary's indexes.
pub fn attachments(bytes: &[u8]) -> Vec<(String, String, Vec<u8>)> {
    let summary = mcap::Summary::read(bytes).unwrap().expect("a summary section");
    summary
        .attachment_indexes
        .iter()
        .map(|index| {
            let a = mcap::read::attachment(bytes, index).unwrap();
            (a.name, a.media_type, a.data.into_owned())
        })
        .collect()
}

/// The header's (profile, library).
pub fn header(bytes: &[u8]) -> (String, String) {
    match mcap::read::LinearReader::new(bytes).unwrap().next().unwrap().unwrap() {
        mcap::records::Record::Header(h) => (h.profile, h.library),
        other => panic!("first record is {other:?}"),
    }
}
