//! `flotilla play`: a lockstep recording put back on the fleet's keys feeds the live analysis
//! (`flotilla-analysis serve`), whose figures equal the batch report of the file, and a
//! recorder, whose new file holds every sample of the first. `flotilla replay`: the same
//! recording re-simulated from the file alone is identical to it; altered by one bit, the
//! first divergence is named.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::process::Command;
use std::time::Duration;

use flotilla_e2e::fleet::{Fleet, get_text};
use flotilla_e2e::recording::{mcap_files, read_mcap, rewrite};
use flotilla_e2e::{binary, run_with_timeout, wait_until};
use serde_json::Value;

const TICKS: u64 = 800;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_played_recording_feeds_the_live_analysis_and_a_recorder() {
    // The recording: the paper's fleet, lockstep, as `flotilla up` makes it.
    let dir = tempfile::tempdir().unwrap();
    let original_dir = dir.path().join("original");
    let up_fleet = format!("play-src-{}", std::process::id());
    let up = run_with_timeout(
        Command::new(binary("flotilla")).args([
            "up",
            "--preset",
            "paper-fit",
            "--ticks",
            &TICKS.to_string(),
            "--fleet",
            &up_fleet,
            "--port",
            "0",
            "--insecure",
            "--record-dir",
            original_dir.to_str().unwrap(),
        ]),
        Duration::from_secs(300),
    );
    assert!(up.status.success(), "flotilla up: {}", String::from_utf8_lossy(&up.stderr));
    let original = mcap_files(&original_dir).pop().unwrap();
    replay_finds_it_identical_and_names_a_change(&original, dir.path());

    // Played on another fleet's keys, to a live analysis and a recorder.
    let mut fleet = Fleet::new("play", "preset:paper-fit", &[]);
    let replayed_dir = fleet.dir().join("replayed");
    let endpoint = fleet.endpoint();
    let play_args: Vec<String> = [
        "play",
        original.to_str().unwrap(),
        "--fleet",
        &fleet.name,
        "--listen",
        &endpoint,
        "--insecure",
        "--speed",
        "10",
        "--wait",
        "60",
        "--wait-for",
        "analysis,recorder",
        "--hold",
        "60",
    ]
    .map(str::to_owned)
    .to_vec();
    fleet.spawn("play", "flotilla", &play_args);
    let wait_udp = false;
    wait_until(Duration::from_secs(30), "the player to listen", || {
        flotilla_e2e::port_is_bound(fleet.port, wait_udp) || !fleet.is_running("play")
    });
    fleet.analysis();
    fleet.recorder(&["--out", replayed_dir.to_str().unwrap()]);
    wait_until(Duration::from_secs(120), "the player to play the file", || {
        fleet.log("play").contains("played ") || !fleet.is_running("play")
    });
    let played = fleet.log("play");
    assert!(played.contains(&format!("{} ticks", TICKS + 1)), "{}", fleet.logs());
    assert!(played.contains("every peer waited for is there"), "{played}");
    assert!(
        fleet.wait("recorder", Duration::from_secs(60)),
        "the recorder did not finish:\n{}",
        fleet.logs()
    );

    // The live analysis of the played file equals the batch report of the file.
    let session = flotilla_e2e::fleet::client(&fleet).await;
    let live_key = format!("flotilla/{}/analysis/rms", fleet.name);
    let live: Value = serde_json::from_str(&get_text(&session, &live_key, None).await).unwrap();
    let out = run_with_timeout(
        Command::new(binary("flotilla-analysis")).args(["report", "--format", "json"]).arg(&original),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let batch: Value = serde_json::from_slice(&out.stdout).unwrap();
    let group = &batch["groups"][0];
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1e-300);
    for id in ["f1", "f2", "f3"] {
        let b = group["followers"].as_array().unwrap().iter().find(|f| f["id"] == id).unwrap();
        let l = live["followers"].as_array().unwrap().iter().find(|f| f["id"] == id).unwrap();
        assert_eq!(b["samples"], l["samples"], "{id}: {live}");
        assert_eq!(l["gaps"], 0, "{id}: {live}");
        for axis in ["x", "y", "theta_deg"] {
            let (bv, lv) = (b["per_run"][axis].as_f64().unwrap(), l["rms"][axis].as_f64().unwrap());
            assert!(close(lv, bv), "{id} {axis}: live {lv} vs batch {bv}");
        }
    }
    assert_eq!(live["run"]["scenario"], "paper-fit", "{live}");

    // The recorder's file of the played run holds every flotilla sample of the original.
    let replayed = mcap_files(&replayed_dir).pop().unwrap();
    let (a, b) = (read_mcap(&original).unwrap(), read_mcap(&replayed).unwrap());
    for (topic, count) in a["messages"].as_object().unwrap() {
        if topic == "/events" || topic == "/log" {
            continue; // each fleet has its own peers joining
        }
        assert_eq!(&b["messages"][topic], count, "{topic}: original {a} replayed {b}");
    }
    assert_eq!(a["rms"], b["rms"]);
}

/// Waits (up to 30 s) until fleet `keys`'s plant says it is at `tick` or later; the tick it
/// says.
async fn reach(session: &zenoh::Session, keys: &flotilla_fleet::FleetKeys, tick: u64) -> u64 {
    let status = format!("{}/control/status", keys.root());
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        let s: Value = serde_json::from_str(&get_text(session, &status, None).await).unwrap();
        let now = s["tick"].as_u64().unwrap();
        if now >= tick {
            return now;
        }
        assert!(std::time::Instant::now() < deadline, "the fleet never reached tick {tick} (at {now})");
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

/// `flotilla replay FILE`: its exit code, and what it said (stdout, then stderr).
fn replay(file: &std::path::Path) -> (Option<i32>, String) {
    let out =
        run_with_timeout(Command::new(binary("flotilla")).arg("replay").arg(file), Duration::from_secs(120));
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.code(), said)
}

/// The events of recording `file` as `report` lists them: "kind subject".
fn events_of(file: &std::path::Path) -> Vec<String> {
    let out = run_with_timeout(
        Command::new(binary("flotilla-analysis")).args(["report", "--format", "json"]).arg(file),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "report: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    report["files"][0]["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| format!("{} {}", e["kind"].as_str().unwrap(), e["subject"].as_str().unwrap()))
        .collect()
}

/// `flotilla replay` on the lockstep recording `original`: identical; on a copy with one
/// state moved by one bit (one unit in the last place), the first divergence, with both
/// values.
fn replay_finds_it_identical_and_names_a_change(original: &std::path::Path, dir: &std::path::Path) {
    let (code, stdout) = replay(original);
    // Every robot's state at ticks 0..=TICKS and every follower's error at 0..TICKS.
    let samples = 4 * (TICKS + 1) + 3 * TICKS;
    assert_eq!(code, Some(0), "{stdout}");
    assert!(
        stdout.starts_with(&format!("identical: {samples} samples ({TICKS} ticks re-simulated)")),
        "{stdout}"
    );

    let altered = dir.join("altered.mcap");
    let mut moved = None;
    rewrite(original, &altered, |state| {
        if state.robot_id == "f2"
            && state.tick == 123
            && let Some(pose) = state.pose.as_mut()
        {
            let bumped = f64::from_bits(pose.x.to_bits() + 1);
            moved = Some((pose.x, bumped));
            pose.x = bumped;
        }
    });
    let (was, now) = moved.unwrap();
    let (code, stdout) = replay(&altered);
    assert_eq!(code, Some(1), "{stdout}");
    assert_eq!(
        stdout.trim(),
        format!("diverged: /robot/f2/state at tick 123, pose.x: recorded {now:?}, re-simulated {was:?}"),
    );
    // The rewriting itself changes nothing else: an unaltered copy replays identically.
    let copied = dir.join("copied.mcap");
    rewrite(original, &copied, |_| {});
    assert_eq!(replay(&copied).0, Some(0));
}

/// `flotilla replay` of a lockstep run with two formation changes, a follower lost for good
/// (its process killed: the plant holds its robot from then on) and then the fleet leader
/// (held too, and the followers brake to a stop): identical.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_with_formation_changes_a_lost_follower_and_a_lost_leader_replays_identically() {
    const RUN_TICKS: u64 = 3000;
    let mut fleet = Fleet::new("replay", "preset:paper-fit", &[]);
    let records = fleet.dir().join("recordings");
    let ticks = RUN_TICKS.to_string();
    fleet.plant(&["--paused", "--ticks", &ticks, "--expect-recorders", "1", "--lockstep-timeout-ms", "300"]);
    fleet.recorder(&["--out", records.to_str().unwrap()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let session = flotilla_e2e::fleet::client(&fleet).await;
    let keys = flotilla_fleet::FleetKeys::new(&fleet.name).unwrap();
    let finished = flotilla_e2e::fleet::Finish::watch(&session, &keys).await;
    get_text(&session, &format!("{}/control/resume", keys.root()), None).await;
    reach(&session, &keys, 300).await;
    let line = get_text(&session, &format!("{}?shape=line;spacing=0.3", keys.formation()), None).await;
    assert!(line.contains("\"epoch\":1"), "{line}");
    reach(&session, &keys, 800).await;
    let one = get_text(&session, &format!("{}?d=0.25;beta=0.7", keys.robot_formation("f2")), None).await;
    assert!(one.contains("\"distance\":0.25"), "{one}");
    reach(&session, &keys, 1300).await;
    fleet.kill("f3");
    // Then the fleet leader: the plant holds it, and the followers brake to a stop.
    reach(&session, &keys, 2000).await;
    fleet.kill("leader");
    finished.wait(&fleet, Duration::from_secs(180)).await;
    assert!(
        fleet.wait("recorder", Duration::from_secs(60)),
        "the recorder did not finish:\n{}",
        fleet.logs()
    );
    let file = mcap_files(&records).pop().unwrap();

    let events = events_of(&file);
    assert_eq!(events.iter().filter(|e| e.starts_with("formation-changed")).count(), 2, "{events:?}");
    assert!(events.iter().any(|e| e == "robot-stopped f3"), "{events:?}");
    assert!(events.iter().any(|e| e == "robot-stopped leader"), "{events:?}");

    let (code, said) = replay(&file);
    assert_eq!(code, Some(0), "{said}");
    assert!(
        said.starts_with("identical: ") && said.contains(&format!("({RUN_TICKS} ticks re-simulated)")),
        "{said}"
    );
}

/// `flotilla replay` of a real-time run of EKF followers, per component: the plant's steps
/// re-integrated, each follower's filter fed the recorded measurements and its estimates,
/// error samples and commands compared bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_time_ekf_run_replays_per_component() {
    let mut fleet = Fleet::new("replay-ekf", "preset:paper-fit", &["--method", "ekf"]);
    let records = fleet.dir().join("recordings");
    fleet.plant(&["--mode", "real-time", "--ticks", "400", "--expect-recorders", "1"]);
    fleet.recorder(&["--out", records.to_str().unwrap()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    assert!(
        fleet.wait("recorder", Duration::from_secs(120)),
        "the recorder did not finish:\n{}",
        fleet.logs()
    );
    let file = mcap_files(&records).pop().unwrap();
    let read = read_mcap(&file).unwrap();
    assert!(read["messages"]["/robot/f1/estimate"].as_u64().unwrap() > 300, "{read}");
    let (code, said) = replay(&file);
    assert_eq!(code, Some(0), "{said}\n{}", fleet.logs());
    assert!(said.starts_with("identical: ") && said.contains("per component"), "{said}");
}

/// `flotilla replay` of a lockstep run of EKF followers where one follower's process is
/// killed and started again: its robot held meanwhile, then a new filter from its pose at
/// the tick it answers again — identical.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lockstep_ekf_run_with_a_restarted_follower_replays_identically() {
    let mut fleet = Fleet::new("replay-restart", "preset:paper-fit", &["--method", "ekf"]);
    let records = fleet.dir().join("recordings");
    fleet.plant(&["--paused", "--ticks", "2500", "--expect-recorders", "1", "--lockstep-timeout-ms", "300"]);
    fleet.recorder(&["--out", records.to_str().unwrap()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let session = flotilla_e2e::fleet::client(&fleet).await;
    let keys = flotilla_fleet::FleetKeys::new(&fleet.name).unwrap();
    let finished = flotilla_e2e::fleet::Finish::watch(&session, &keys).await;
    get_text(&session, &format!("{}/control/resume", keys.root()), None).await;
    reach(&session, &keys, 500).await;
    fleet.kill("f2");
    let stopped_at = reach(&session, &keys, 0).await;
    reach(&session, &keys, stopped_at + 300).await;
    fleet.follower("f2", &[]);
    finished.wait(&fleet, Duration::from_secs(180)).await;
    assert!(
        fleet.wait("recorder", Duration::from_secs(60)),
        "the recorder did not finish:\n{}",
        fleet.logs()
    );
    let file = mcap_files(&records).pop().unwrap();
    let events = events_of(&file);
    assert!(events.contains(&"robot-stopped f2".to_owned()), "{events:?}");
    assert!(events.contains(&"robot-resumed f2".to_owned()), "{events:?}");
    let (code, said) = replay(&file);
    if code != Some(0) {
        let kept = std::env::temp_dir().join(format!("flotilla-restart-{}.mcap", std::process::id()));
        let _ = std::fs::copy(&file, &kept);
        eprintln!("kept the recording as {}", kept.display());
    }
    assert_eq!(code, Some(0), "{said}\nevents: {events:?}\n{}", fleet.logs());
    assert!(said.starts_with("identical: ") && said.contains("(2500 ticks re-simulated)"), "{said}");
}
