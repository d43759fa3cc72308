//! Every sample on record: a recorder peer writes a lockstep run to MCAP, and an
//! independent reader (the Python `mcap` and `mcap-protobuf-support` packages) decodes
//! every channel from the embedded schemas alone; the counts are exactly ticks × robots per
//! topic, and its RMS equals the in-process simulation's. A recorder killed with SIGKILL
//! leaves a file that `flotilla-recorder recover` repairs and the reader then opens; one
//! stopped with SIGTERM finishes its file itself. A recorder that joins a running
//! real-time fleet stamps log times on the wall clock.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::process::Command;
use std::time::{Duration, SystemTime};

use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, Method, RobotState};
use flotilla_core::stats::ErrorStats;
use flotilla_e2e::fleet::{Fleet, client, get_text};
use flotilla_e2e::recording::{mcap_files, read_mcap};
use flotilla_e2e::{binary, run_with_timeout};
use flotilla_fleet::FleetKeys;

const TICKS: u64 = 300;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lockstep_recording_holds_every_sample() {
    let mut fleet =
        Fleet::new("record", "preset:paper-fit", &["--method", "ekf", "--level", "0", "--run", "1"]);
    let out = fleet.dir().join("recordings");
    fleet.plant(&["--paused", "--ticks", &TICKS.to_string()]);
    fleet.recorder(&["--out", out.to_str().unwrap(), "--run-start-ns", "1700000000000000000"]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    fleet.analysis();
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let live_key = format!("{}/analysis/rms", keys.root());
    // The live analysis answers (empty) once it is subscribed.
    let first = get_text(&session, &live_key, None).await;
    assert!(first.starts_with('{'), "{first}\n{}", fleet.logs());
    // Start once the recorder is alive, so it sees tick 0.
    for _ in 0..600 {
        let s: serde_json::Value =
            serde_json::from_str(&get_text(&session, &format!("{}/control/status", keys.root()), None).await)
                .unwrap();
        if s["alive"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a.as_str().is_some_and(|a| a.starts_with("recorder/")))
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    get_text(&session, &format!("{}/control/resume", keys.root()), None).await;
    assert!(fleet.wait("recorder", Duration::from_secs(180)), "recorder failed\n{}", fleet.logs());
    assert!(fleet.wait("plant", Duration::from_secs(30)), "plant failed\n{}", fleet.logs());

    let files = mcap_files(&out);
    assert_eq!(files.len(), 1, "{files:?}");
    let report = read_mcap(&files[0]).unwrap_or_else(|e| panic!("reader failed: {e}\n{}", fleet.logs()));
    let count = |topic: &str| report["messages"][topic].as_u64().unwrap_or(0);
    for id in ["leader", "f1", "f2", "f3"] {
        assert_eq!(count(&format!("/robot/{id}/state")), TICKS + 1, "{id} states: {report}");
        assert_eq!(count(&format!("/robot/{id}/cmd")), TICKS, "{id} commands: {report}");
    }
    for id in ["f1", "f2", "f3"] {
        assert_eq!(count(&format!("/robot/{id}/error")), TICKS, "{id} errors");
        assert_eq!(count(&format!("/robot/{id}/estimate")), TICKS, "{id} estimates");
    }
    assert_eq!(count("/clock"), TICKS + 1);
    assert!(count("/tf") > 0 && count("/scene") > 0, "Foxglove topics: {report}");
    assert!(report["metadata"].get("flotilla.run").is_some(), "{report}");
    assert!(!report["attachments"].as_array().unwrap().is_empty(), "{report}");

    // The live figures equal the batch report of the recording, which equals the
    // in-process run and the independent reader, follower by follower.
    let live: serde_json::Value = serde_json::from_str(&get_text(&session, &live_key, None).await).unwrap();
    let out = run_with_timeout(
        Command::new(binary("flotilla-analysis")).args(["report", "--format", "json"]).arg(&files[0]),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let batch: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let group = &batch["groups"][0];
    assert_eq!(group["method"], "ekf", "{group}");
    // A lockstep run of the paper's scenario (formation fixed, no robot stopped) is the
    // paper's experiment: set beside its Table 1 row.
    assert!(group["paper"].is_object() && group["paper_left_out"].is_null(), "{group}");
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1e-300);
    for id in ["f1", "f2", "f3", "all"] {
        let b = if id == "all" {
            &group["overall"]
        } else {
            group["followers"].as_array().unwrap().iter().find(|f| f["id"] == id).unwrap()
        };
        let l = if id == "all" {
            &live["overall"]
        } else {
            live["followers"].as_array().unwrap().iter().find(|f| f["id"] == id).unwrap()
        };
        assert_eq!(b["samples"], l["samples"], "{id}");
        for axis in ["x", "y", "theta_deg"] {
            let (bv, lv) = (b["per_run"][axis].as_f64().unwrap(), l["rms"][axis].as_f64().unwrap());
            assert!(close(lv, bv), "{id} {axis}: live {lv} vs batch {bv}");
        }
    }
    let bad = get_text(&session, &format!("{live_key}?window=abc"), None).await;
    assert!(bad.starts_with("ERR: window must be a number"), "{bad}");
    let bad = get_text(&session, &format!("{live_key}?robot=ghost"), None).await;
    assert!(bad.starts_with("ERR: no error samples from robot `ghost`"), "{bad}");
    // SIGTERM (what `docker compose down` sends) ends the live service cleanly.
    fleet.terminate("analysis");
    assert!(fleet.wait("analysis", Duration::from_secs(20)), "analysis: SIGTERM\n{}", fleet.logs());

    // The reader's RMS equals the in-process run's, follower by follower.
    let scenario = flotilla_scenario::presets::load("paper-fit").unwrap().unwrap();
    let mut config = scenario.sim_config(Method::Ekf, 0).unwrap();
    config.ticks = TICKS;
    let mut stats = vec![ErrorStats::default(); 3];
    let mut sim = FleetSim::new(&config, &SeedTree::new(scenario.seed), 1).unwrap();
    sim.run(&mut |_: u64, _: &[RobotState], f: &[FollowerSample]| {
        for (s, x) in stats.iter_mut().zip(f) {
            s.push(&x.error);
        }
    });
    for (i, id) in ["f1", "f2", "f3"].iter().enumerate() {
        let ours = stats[i].rms();
        let theirs = &report["rms"][*id];
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1e-12);
        assert!(close(theirs["x"].as_f64().unwrap(), ours.x), "{id}: {theirs} vs {ours:?}");
        assert!(close(theirs["y"].as_f64().unwrap(), ours.y), "{id}: {theirs} vs {ours:?}");
        assert!(close(theirs["theta_deg"].as_f64().unwrap(), ours.theta_deg), "{id}: {theirs} vs {ours:?}");
        let b = group["followers"].as_array().unwrap().iter().find(|f| f["id"] == *id).unwrap();
        assert!(close(b["per_run"]["x"].as_f64().unwrap(), ours.x), "batch {id}: {b} vs {ours:?}");
        assert!(
            close(b["per_run"]["theta_deg"].as_f64().unwrap(), ours.theta_deg),
            "batch {id}: {b} vs {ours:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_recorder_leaves_a_recoverable_file_and_sigterm_finishes_it() {
    let mut fleet = Fleet::new("recover", "preset:paper-fit", &[]);
    let killed = fleet.dir().join("killed");
    let termed = fleet.dir().join("termed");
    fleet.plant(&["--ticks", "0"]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    fleet.recorder_named("rec-a", &["--id", "rec-a", "--out", killed.to_str().unwrap()]);
    fleet.recorder_named("rec-b", &["--id", "rec-b", "--out", termed.to_str().unwrap()]);
    // Long enough for several flushes (at least one per second).
    tokio::time::sleep(Duration::from_secs(4)).await;
    fleet.kill("rec-a");
    fleet.terminate("rec-b");
    assert!(fleet.wait("rec-b", Duration::from_secs(30)), "SIGTERM: clean exit\n{}", fleet.logs());

    let finished = mcap_files(&termed);
    let report = read_mcap(&finished[0]).unwrap_or_else(|e| panic!("SIGTERM-finished file unreadable: {e}"));
    assert!(report["messages"]["/robot/f1/state"].as_u64().unwrap() > 10, "{report}");

    let cut = mcap_files(&killed);
    assert_eq!(cut.len(), 1);
    let repaired = fleet.dir().join("repaired.mcap");
    let o = run_with_timeout(
        Command::new(binary("flotilla-recorder")).arg("recover").arg(&cut[0]).arg("--output").arg(&repaired),
        Duration::from_secs(60),
    );
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{stdout}{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("messages saved"), "{stdout}");
    let report = read_mcap(&repaired).unwrap_or_else(|e| panic!("recovered file unreadable: {e}"));
    assert!(report["messages"]["/robot/f1/state"].as_u64().unwrap() > 10, "{report}");
    assert!(report["metadata"].get("flotilla.run").is_some(), "{report}");
    assert!(!report["attachments"].as_array().unwrap().is_empty(), "{report}");
}

fn unix_now_ns() -> u64 {
    u64::try_from(SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).unwrap().as_nanos()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_joining_a_real_time_fleet_keeps_log_times_on_the_wall_clock() {
    let mut fleet = Fleet::new("late", "preset:paper-fit", &[]);
    let out = fleet.dir().join("recordings");
    fleet.plant(&["--mode", "real-time", "--ticks", "0", "--no-wait"]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    // Let the fleet run 6 s of simulated time (at most as much wall time) before joining.
    let status = format!("{}/control/status", keys.root());
    let mut tick = 0;
    for _ in 0..600 {
        let s: serde_json::Value = serde_json::from_str(&get_text(&session, &status, None).await).unwrap();
        tick = s["tick"].as_u64().unwrap_or(0);
        if tick >= 600 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(tick >= 600, "the real-time plant did not reach tick 600\n{}", fleet.logs());
    let joined_ns = unix_now_ns();
    fleet.recorder(&["--out", out.to_str().unwrap()]);
    tokio::time::sleep(Duration::from_secs(2)).await;
    let stopped_ns = unix_now_ns();
    fleet.terminate("recorder");
    assert!(fleet.wait("recorder", Duration::from_secs(30)), "SIGTERM: clean exit\n{}", fleet.logs());
    let exited_ns = unix_now_ns();

    let files = mcap_files(&out);
    assert_eq!(files.len(), 1, "{files:?}");
    let report = read_mcap(&files[0]).unwrap_or_else(|e| panic!("unreadable: {e}"));
    let first = report["log_time"]["first"].as_u64().unwrap();
    let last = report["log_time"]["last"].as_u64().unwrap();
    // Log time = run start + simulated time, the run start placed by the first sample:
    // the file starts when the recorder joined, not 6 s (the time it missed) later.
    assert!(
        joined_ns.saturating_sub(500_000_000) <= first && first <= stopped_ns,
        "first log time {first} outside [{joined_ns} - 0.5 s, {stopped_ns}]"
    );
    assert!(last <= exited_ns + 500_000_000, "last log time {last} ahead of the wall clock {exited_ns}");
    let run_start: u64 =
        report["metadata"]["flotilla.run"]["run_start_ns"].as_str().unwrap().parse().unwrap();
    assert!(run_start + 2_000_000_000 < joined_ns, "run start {run_start} is not before joining {joined_ns}");
    assert_eq!(report["metadata"]["flotilla.file"]["run_start_ns"].as_str().unwrap(), run_start.to_string());
}
