//! Nothing a peer sends can crash, freeze or corrupt the fleet. A hostile peer — the
//! stock Python Zenoh client, `tests/python/hostile_peer.py` — does everything issue 9
//! found breaking a fleet, in one run, against real processes: lying clocks (finished at
//! tick 0, old lockstep ticks, u64::MAX, far jumps), commands from the future with a
//! velocity of 1e300, forged and garbage samples, 300+ bad formation requests, liveliness
//! tokens of a recorder and a controller that never answer. After it, the fleet is still
//! ticking with every peer alive, nothing it asked for was accepted, and the recording is
//! complete from tick 0 and reads back with finite statistics.
//!
//! Also: one of each identity (a second plant, follower or recorder refuses to start,
//! exit 2, naming the peer already there), a start that times out names who is missing, a
//! recorder that cannot write says so before it joins, and one whose disk fills publishes
//! an event and exits non-zero with the cause.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::process::Command;
use std::time::Duration;

use flotilla_e2e::fleet::{Fleet, client, common_args, get_text, open_as};
use flotilla_e2e::recording::{mcap_files, read_mcap};
use flotilla_e2e::{binary, run_with_timeout, wait_with_timeout, workspace_root};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::args::ZenohMode;

async fn status(session: &zenoh::Session, keys: &FleetKeys) -> serde_json::Value {
    serde_json::from_str(&get_text(session, &format!("{}/control/status", keys.root()), None).await).unwrap()
}

fn alive(s: &serde_json::Value) -> Vec<String> {
    s["alive"].as_array().unwrap().iter().map(|a| a.as_str().unwrap().to_owned()).collect()
}

fn hostile(fleet: &Fleet, extra: &[&str]) -> std::process::Child {
    Command::new("python3")
        .arg(workspace_root().join("tests/python/hostile_peer.py"))
        .arg(fleet.endpoint())
        .arg(&fleet.name)
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("python3: {e}"))
}

fn report(file: &std::path::Path) -> String {
    let out = run_with_timeout(
        Command::new(binary("flotilla-analysis")).args(["report"]).arg(file),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "report failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hostile_peer_cannot_stop_freeze_or_drive_a_real_time_fleet() {
    let mut fleet = Fleet::new("hostile-rt", "preset:paper-fit", &[]);
    let out = fleet.dir().join("recordings");
    // The plant starts its clock only once every controller and the recorder are live.
    fleet.plant(&["--mode", "real-time", "--ticks", "0", "--expect-recorders", "1"]);
    fleet.recorder(&["--out", out.to_str().unwrap()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let mut before = status(&session, &keys).await;
    for _ in 0..600 {
        if before["tick"].as_u64().unwrap() > 100 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        before = status(&session, &keys).await;
    }
    assert!(before["tick"].as_u64().unwrap() > 100, "{before}\n{}", fleet.logs());
    let everyone = alive(&before);

    let attack =
        wait_with_timeout(hostile(&fleet, &["--seconds", "4"]), Duration::from_secs(120), "hostile peer");
    let said = String::from_utf8_lossy(&attack.stdout);
    assert!(
        attack.status.success(),
        "a bad request was accepted: {said}{}",
        String::from_utf8_lossy(&attack.stderr)
    );

    // Give the fleet a moment after the attack: it must be ticking, whole, untouched.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let after = status(&session, &keys).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let later = status(&session, &keys).await;
    assert!(later["tick"].as_u64() > after["tick"].as_u64(), "the clock stopped: {after} {later}");
    for peer in &everyone {
        assert!(alive(&later).contains(peer), "{peer} is gone: {later}\n{}", fleet.logs());
    }
    assert_eq!(later["formation_epoch"], 0, "the formation moved: {later}");
    assert_eq!(later["stopped"], serde_json::json!([]), "a robot is held: {later}\n{}", fleet.logs());
    assert!(later["refused"]["future"].as_u64().unwrap() > 0, "future commands not counted: {later}");
    assert!(later["refused"]["malformed"].as_u64().unwrap() > 0, "garbage not counted: {later}");
    assert!(later["delay_p99_us"].as_u64().is_some(), "{later}");

    // The recording: SIGTERM finishes it; it holds the run from tick 0, and every figure
    // is finite.
    fleet.terminate("recorder");
    assert!(fleet.wait("recorder", Duration::from_secs(30)), "recorder failed\n{}", fleet.logs());
    let files = mcap_files(&out);
    assert_eq!(files.len(), 1, "{files:?}");
    let read = read_mcap(&files[0]).unwrap_or_else(|e| panic!("unreadable: {e}"));
    let text = report(&files[0]);
    assert!(!text.contains("inf") && !text.contains("NaN"), "{text}");
    let first_tick = read["first_tick"]["/clock"].as_u64();
    assert_eq!(first_tick, Some(0), "the recording does not start at tick 0: {read}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lockstep_goes_on_past_a_silent_controller_and_a_stray_recorder_token() {
    const TICKS: u64 = 600;
    let mut fleet = Fleet::new("hostile-ls", "preset:paper-fit", &[]);
    let out = fleet.dir().join("recordings");
    fleet.plant(&["--ticks", &TICKS.to_string(), "--lockstep-timeout-ms", "500", "--expect-recorders", "1"]);
    fleet.recorder(&["--out", out.to_str().unwrap(), "--ack-timeout-ms", "300"]);
    fleet.leader(&[]);
    fleet.follower("f1", &[]);
    fleet.follower("f3", &[]);
    // The genuine recorder first: a stray recorder token would count as the one expected
    // (who may declare one at all is the access control's business).
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    for _ in 0..600 {
        if alive(&status(&session, &keys).await).contains(&"recorder/recorder".to_owned()) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // f2 is "alive" (the hostile peer holds its token) but never answers, and a recorder
    // `x` that never acknowledges is live for as long as the attack lasts.
    let attack = hostile(&fleet, &["--seconds", "6", "--silent-follower", "f2"]);
    assert!(fleet.wait("plant", Duration::from_secs(120)), "the run did not finish\n{}", fleet.logs());
    let attack = wait_with_timeout(attack, Duration::from_secs(60), "hostile peer");
    assert!(attack.status.success(), "{}", String::from_utf8_lossy(&attack.stdout));
    assert!(fleet.wait("recorder", Duration::from_secs(30)), "recorder failed\n{}", fleet.logs());
    let plant = fleet.log("plant");
    assert!(
        plant.contains("peer-silent follower/f2: no command for tick 0 within 500 ms"),
        "no event names the silent controller\n{plant}"
    );
    assert!(plant.contains("peer-silent recorder/x"), "no event names the silent recorder\n{plant}");
    assert!(plant.contains("robot-stopped f2"), "{plant}");

    let files = mcap_files(&out);
    assert_eq!(files.len(), 1, "{files:?}");
    let read = read_mcap(&files[0]).unwrap_or_else(|e| panic!("unreadable: {e}"));
    let count = |topic: &str| read["messages"][topic].as_u64().unwrap_or(0);
    for id in ["leader", "f1", "f2", "f3"] {
        assert_eq!(count(&format!("/robot/{id}/state")), TICKS + 1, "{id} states: {read}");
    }
    for id in ["leader", "f1", "f3"] {
        assert_eq!(count(&format!("/robot/{id}/cmd")), TICKS, "{id} commands: {read}");
    }
    assert_eq!(count("/clock"), TICKS + 1, "{read}");
    let text = report(&files[0]);
    assert!(text.contains("peer-silent"), "{text}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_plant_follower_or_recorder_refuses_to_start() {
    let mut fleet = Fleet::new("one-of-each", "preset:paper-fit", &[]);
    let out = fleet.dir().join("recordings");
    fleet.plant(&["--mode", "real-time", "--ticks", "0", "--no-wait"]);
    fleet.follower("f1", &[]);
    fleet.recorder(&["--out", out.to_str().unwrap()]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    for _ in 0..200 {
        let s = status(&session, &keys).await;
        if alive(&s).contains(&"follower/f1".to_owned())
            && alive(&s).contains(&"recorder/recorder".to_owned())
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // The same identities again.
    let mut twin = fleet.common(false);
    twin.extend(["--id".to_owned(), "f1".to_owned()]);
    fleet.spawn("f1-twin", "flotilla-follower", &twin);
    let mut recorder = vec!["record".to_owned()];
    recorder.extend(fleet.common(false));
    recorder.extend(["--out".to_owned(), out.display().to_string()]);
    fleet.spawn("recorder-twin", "flotilla-recorder", &recorder);
    let mut plant = fleet.common(false);
    plant.extend(["--listen".to_owned(), "tcp/127.0.0.1:0".to_owned(), "--no-wait".to_owned()]);
    fleet.spawn("plant-twin", "flotilla-plant", &plant);
    for (label, who) in
        [("f1-twin", "follower/f1"), ("recorder-twin", "recorder/recorder"), ("plant-twin", "plant/plant")]
    {
        let code = fleet.exit_code(label, Duration::from_secs(30));
        let log = fleet.log(label);
        assert_eq!(code, Some(2), "{label} did not refuse\n{log}");
        assert!(log.contains(&format!("{who} is already live in fleet `{}`", fleet.name)), "{log}");
    }
    // The originals are untouched.
    let s = status(&session, &keys).await;
    for who in ["plant/plant", "follower/f1", "recorder/recorder"] {
        assert!(alive(&s).contains(&who.to_owned()), "{who}: {s}");
    }
    assert!(fleet.is_running("plant") && fleet.is_running("f1") && fleet.is_running("recorder"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_start_that_times_out_names_who_is_missing() {
    let mut fleet = Fleet::new("start-timeout", "preset:paper-fit", &[]);
    fleet.plant(&["--start-timeout", "2", "--expect-recorders", "1"]);
    fleet.follower("f2", &[]);
    let code = fleet.exit_code("plant", Duration::from_secs(30));
    let log = fleet.log("plant");
    assert_eq!(code, Some(1), "{log}");
    assert!(
        log.contains("leader/leader, follower/f1, follower/f3, 1 recorder never came alive within 2 s"),
        "{log}"
    );
}

#[test]
fn a_recorder_that_cannot_write_says_so_before_it_joins() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"not a folder").unwrap();
    let out = run_with_timeout(
        Command::new(binary("flotilla-recorder"))
            .args([
                "record",
                "--scenario",
                "preset:paper-fit",
                "--fleet",
                "nowhere",
                "--connect",
                "tcp/127.0.0.1:9",
                "--insecure",
            ])
            .arg("--out")
            .arg(file.join("recordings")),
        Duration::from_secs(30),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&file.join("recordings").display().to_string()) && err.contains("Not a directory"),
        "{err}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_whose_disk_fills_tells_the_fleet_and_exits_with_the_cause() {
    // /dev/full: every write fails with "No space left on device", as on a full disk.
    if !std::path::Path::new("/dev/full").exists() {
        eprintln!("skipped: no /dev/full");
        return;
    }
    // Secured, as a user's fleet is: the policy lets only the plant send on `events`, so
    // the recorder tells the plant on its own key and the plant tells the fleet. The
    // operator listens as a Zenoh client of the plant, as `flotilla` on a host does: it
    // hears only what the plant took in.
    let mut fleet = Fleet::secure("disk-full", "preset:paper-fit", &[]);
    fleet.plant(&["--mode", "real-time", "--ticks", "0", "--no-wait"]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let pki = fleet.pki().unwrap().to_path_buf();
    let session = open_as(
        &common_args(&fleet.name, &fleet.endpoint(), ZenohMode::Client, Some(&pki)),
        "operator/operator",
    )
    .await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let events = session.declare_subscriber(keys.events()).await.unwrap();
    // The recording's file is a link to /dev/full (its folder is an ordinary one, so the
    // recorder's write probe passes).
    let out = fleet.dir().join("full-disk");
    std::fs::create_dir_all(&out).unwrap();
    std::os::unix::fs::symlink("/dev/full", out.join("full.mcap")).unwrap();
    let out = out.display().to_string();
    fleet.recorder(&["--out", &out, "--file", "full.mcap", "--overwrite"]);
    let code = fleet.exit_code("recorder", Duration::from_secs(60));
    let log = fleet.log("recorder");
    assert!(code.is_some_and(|c| c != 0), "{log}");
    assert!(log.contains("No space left on device"), "the cause is not said\n{log}");
    let mut told = false;
    while let Ok(Ok(sample)) = tokio::time::timeout(Duration::from_secs(2), events.recv_async()).await {
        let event = flotilla_fleet::wire::decode_sample::<flotilla_proto::v1::FleetEvent>(&sample).unwrap();
        if event.kind_name() == "recorder-failed" {
            assert!(event.detail.contains("No space left on device"), "{}", event.describe());
            assert_eq!(event.subject, "recorder", "{}", event.describe());
            told = true;
            break;
        }
    }
    assert!(told, "no recorder-failed event\n{log}");
    // The fleet goes on.
    let a = status(&session, &keys).await["tick"].as_u64();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(status(&session, &keys).await["tick"].as_u64() > a);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn commands_beyond_the_actuators_are_saturated_refused_and_counted() {
    use flotilla_fleet::wire::{MessagePublisher, decode_sample};
    use flotilla_proto::v1;
    // The test plays f2's controller: alive, answering every tick, with v = 1e300 and
    // ω = −1e300 (every tenth command NaN), as a broken or hostile controller would.
    let mut fleet = Fleet::new("actuators", "preset:paper-fit", &[]);
    fleet.plant(&["--ticks", "0"]);
    fleet.leader(&[]);
    fleet.follower("f1", &[]);
    fleet.follower("f3", &[]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let clock = session.declare_subscriber(keys.clock()).await.unwrap();
    let states = session.declare_subscriber(keys.state("f2")).await.unwrap();
    let mut cmd = MessagePublisher::<v1::VelocityCommand>::declare(&session, keys.cmd("f2")).await.unwrap();
    let _token = session
        .liveliness()
        .declare_token(keys.alive(flotilla_fleet::keys::Role::Follower, "f2"))
        .await
        .unwrap();
    let mut answered = 0u64;
    while answered < 200 {
        let sample = tokio::time::timeout(Duration::from_secs(30), clock.recv_async())
            .await
            .unwrap_or_else(|_| panic!("no clock\n{}", fleet.logs()))
            .unwrap();
        let c = decode_sample::<v1::Clock>(&sample).unwrap();
        let (v, omega) = if c.tick % 10 == 9 { (f64::NAN, 0.0) } else { (1e300, -1e300) };
        let sequence = cmd.take_sequence();
        cmd.put(&v1::VelocityCommand {
            robot_id: "f2".into(),
            tick: c.tick,
            sequence,
            sim_time: c.sim_time,
            command: Some(v1::Velocity2D { v, omega }),
            ..v1::VelocityCommand::default()
        })
        .await
        .unwrap();
        answered += 1;
    }
    let s = status(&session, &keys).await;
    let f2 = &s["actuators"]["f2"];
    assert!(f2["saturated"].as_u64().unwrap() >= 150, "{s}");
    assert!(f2["refused"].as_u64().unwrap() >= 15, "{s}");
    assert!(s["actuators"].get("f1").is_none(), "a genuine follower was limited: {s}");
    // The applied velocity is the limit, never the command.
    let mut seen = 0;
    while seen < 20 {
        let sample = states.recv_async().await.unwrap();
        let m = decode_sample::<v1::RobotState>(&sample).unwrap();
        let v = m.applied.unwrap();
        assert!(v.v.abs() <= 2.0 && v.omega.abs() <= std::f64::consts::TAU, "{v:?}");
        let pose = m.pose.unwrap();
        assert!(pose.x.is_finite() && pose.y.is_finite() && pose.theta.is_finite(), "{pose:?}");
        seen += 1;
    }
    assert!(fleet.log("plant").contains("actuator-limited f2"), "{}", fleet.log("plant"));
}
