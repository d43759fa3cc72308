//! Recordings for the tests: real in-process runs of the `paper-fit` scenario (shortened),
//! written through `flotilla_record::Recorder` with the messages built exactly as the fleet
//! builds them (`services/fleet/src/plant.rs`, `follower.rs`), and tiny synthetic files.

// Test helpers: a failure here is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used, dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use flotilla_core::formation::RobotId;
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, Method, RobotState};
use flotilla_proto::{ClockMode, ClockTick, Stamp, Stamped, TrackingError, v1};
use flotilla_record::{Recorder, RecorderOptions, RunMetadata, Sample};
use flotilla_scenario::Scenario;

/// Unix ns of simulated t = 0.
pub const RUN_START_NS: u64 = 1_700_000_000_000_000_000;
/// Runs per method and level in the tests.
pub const RUNS: u32 = 3;

/// `paper-fit`, shortened to `RUNS` runs of 3 s.
pub fn scenario() -> Scenario {
    let text = flotilla_scenario::presets::text("paper-fit").unwrap();
    assert!(text.contains("runs = 100") && text.contains("duration = 240.0"));
    let text =
        text.replace("runs = 100", &format!("runs = {RUNS}")).replace("duration = 240.0", "duration = 3.0");
    flotilla_scenario::parse(&text, "paper-fit-short").unwrap()
}

/// The `flotilla.run` metadata the recorder binary writes (the fields analysis reads).
pub fn run_metadata(scenario: &Scenario, method: Method, level: usize, run: u32) -> RunMetadata {
    let sigma = scenario.noise.levels.get_ref()[level];
    RunMetadata::new(BTreeMap::from([
        ("scenario".to_owned(), scenario.name.clone()),
        ("seed".to_owned(), scenario.seed.to_string()),
        ("method".to_owned(), method.as_str().to_owned()),
        ("controller".to_owned(), method.as_str().to_owned()),
        ("noise_level".to_owned(), level.to_string()),
        ("sigma_v".to_owned(), sigma.sigma_v.get().to_string()),
        ("sigma_omega".to_owned(), sigma.sigma_omega.get().to_string()),
        ("run".to_owned(), run.to_string()),
        ("dt".to_owned(), scenario.dt.get().to_string()),
        ("ticks".to_owned(), scenario.ticks().to_string()),
    ]))
    .with_scenario_toml("paper-fit.toml", "name = \"paper-fit\"\n")
}

/// Records run `run` of `method` at noise `level` into `path`, as the fleet would, with
/// chunks of `chunk_size` bytes.
pub fn record_run(scenario: &Scenario, method: Method, level: usize, run: u32, path: &Path, chunk_size: u64) {
    let config = scenario.sim_config(method, level).unwrap();
    let ids: Vec<String> = config.formation.robots().map(ToString::to_string).collect();
    let leaders: Vec<String> = config.formation.followers().iter().map(|s| s.leader.to_string()).collect();
    let mut options = RecorderOptions::new(path, RUN_START_NS);
    options.chunk_size = chunk_size;
    options.sync_on_flush = false;
    let mut recorder = Recorder::create(options, run_metadata(scenario, method, level, run)).unwrap();
    let dt = config.dt;
    let total = config.ticks;
    let mut sim = FleetSim::new(&config, &SeedTree::new(scenario.seed), u64::from(run)).unwrap();
    let now = Instant::now();
    sim.run(&mut |k: u64, states: &[RobotState], followers: &[FollowerSample]| {
        let sim_time = Duration::from_secs_f64(k as f64 * dt);
        let stamp = |i: usize| Stamp::new(RobotId::new(&ids[i]), k, k, sim_time);
        for (i, state) in states.iter().enumerate() {
            let msg = v1::RobotState::from(Stamped::new(stamp(i), *state));
            recorder.record(Sample::State(&msg), now).unwrap();
        }
        let clock = v1::Clock::from(ClockTick {
            tick: k,
            sequence: k,
            sim_time,
            formation_epoch: 0,
            mode: ClockMode::Lockstep,
            paused: false,
            finished: k + 1 == total,
            total_ticks: total,
            run: u64::from(run),
            leader_absent: false,
            controllers: u32::try_from(states.len()).unwrap(),
        });
        recorder.record(Sample::Clock(&clock), now).unwrap();
        for (i, sample) in followers.iter().enumerate() {
            let cmd = v1::VelocityCommand::from(Stamped::new(stamp(i + 1), sample.command));
            recorder.record(Sample::Command(&cmd), now).unwrap();
            let error =
                TrackingError::new(RobotId::new(&leaders[i]), sample.waypoint, &states[i + 1].pose, method);
            assert_eq!(error.error, sample.error, "the fleet's error sample is the simulation's");
            let msg = v1::TrackingErrorSample::from(Stamped::new(stamp(i + 1), error));
            recorder.record(Sample::Error(&msg), now).unwrap();
            if let Some(estimate) = sample.estimate {
                let msg = v1::Estimate::from(Stamped::new(stamp(i + 1), estimate));
                recorder.record(Sample::Estimate(&msg), now).unwrap();
            }
        }
    });
    recorder.finish().unwrap();
}

/// Every method × level × run of the short scenario, in run order within each case.
pub fn record_all(dir: &Path) -> (Scenario, Vec<PathBuf>) {
    let scenario = scenario();
    let mut files = Vec::new();
    for &method in &scenario.methods {
        for level in 0..scenario.noise.levels.get_ref().len() {
            for run in 0..RUNS {
                let path = dir.join(format!("{}-level{level}-run{run}.mcap", method.as_str()));
                record_run(&scenario, method, level, run, &path, 1 << 20);
                files.push(path);
            }
        }
    }
    (scenario, files)
}

fn duration(tick: u64) -> Option<prost_types::Duration> {
    let ns = tick * 100_000_000;
    Some(prost_types::Duration { seconds: (ns / 1_000_000_000) as i64, nanos: (ns % 1_000_000_000) as i32 })
}

/// A tiny synthetic recording: dt = 0.1 s, robots `leader`, `f1`, `f2`, positions and
/// error postures given per tick.
pub fn synthetic(
    path: &Path,
    metadata: BTreeMap<String, String>,
    positions: &[[(f64, f64); 3]],
    errors: &[[(f64, f64, f64); 2]],
) {
    synthetic_with_events(path, metadata, positions, errors, &[]);
}

/// As [`synthetic`], with fleet events recorded at the start of their ticks.
pub fn synthetic_with_events(
    path: &Path,
    metadata: BTreeMap<String, String>,
    positions: &[[(f64, f64); 3]],
    errors: &[[(f64, f64, f64); 2]],
    events: &[v1::FleetEvent],
) {
    synthetic_full(path, metadata, None, positions, errors, events, &[]);
}

/// As [`synthetic_with_events`], with a scenario attached (its TOML) and the plant's
/// separation messages recorded after their ticks' states.
pub fn synthetic_full(
    path: &Path,
    metadata: BTreeMap<String, String>,
    scenario_toml: Option<&str>,
    positions: &[[(f64, f64); 3]],
    errors: &[[(f64, f64, f64); 2]],
    events: &[v1::FleetEvent],
    separations: &[v1::Separation],
) {
    let mut run = RunMetadata::new(metadata);
    if let Some(toml) = scenario_toml {
        run = run.with_scenario_toml("synthetic.toml", toml);
    }
    let mut recorder = Recorder::create(RecorderOptions::new(path, RUN_START_NS), run).unwrap();
    let now = Instant::now();
    for (k, (pos, err)) in positions.iter().zip(errors).enumerate() {
        let k = k as u64;
        for event in events.iter().filter(|e| e.tick == k) {
            let event = v1::FleetEvent { sim_time: duration(k), ..event.clone() };
            recorder.record(Sample::Event(&event), now).unwrap();
        }
        for (i, id) in ["leader", "f1", "f2"].into_iter().enumerate() {
            let state = v1::RobotState {
                robot_id: id.into(),
                tick: k,
                sequence: k,
                sim_time: duration(k),
                pose: Some(v1::Pose2D { x: pos[i].0, y: pos[i].1, theta: 0.0 }),
                applied: Some(v1::Velocity2D { v: 0.0, omega: 0.0 }),
            };
            recorder.record(Sample::State(&state), now).unwrap();
        }
        for separation in separations.iter().filter(|s| s.tick == k) {
            let separation = v1::Separation { sim_time: duration(k), ..separation.clone() };
            recorder.record(Sample::Separation(&separation), now).unwrap();
        }
        for (i, id) in ["f1", "f2"].into_iter().enumerate() {
            let (x, y, theta) = err[i];
            let error = v1::TrackingErrorSample {
                robot_id: id.into(),
                leader_id: "leader".into(),
                tick: k,
                sequence: k,
                sim_time: duration(k),
                waypoint: Some(v1::Pose2D { x: 0.0, y: 0.0, theta: 0.0 }),
                error: Some(v1::ErrorPosture { x_e: x, y_e: y, theta_e: theta }),
                world_error: Some(v1::WorldError { dx: 0.0, dy: 0.0, dtheta: 0.0 }),
                controller: v1::Controller::StableTracking as i32,
            };
            recorder.record(Sample::Error(&error), now).unwrap();
        }
    }
    recorder.finish().unwrap();
}

/// Relative difference.
pub fn rel(a: f64, b: f64) -> f64 {
    if a == b { 0.0 } else { (a - b).abs() / a.abs().max(b.abs()) }
}
