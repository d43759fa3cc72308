//! The docker-compose fleet end to end: the image built from the release binaries, one
//! container per peer on a Docker network, driven from the host through the published
//! port exactly as a user drives it.
//!
//! 1. Build the image, bring the fleet up in real time, wait until the formation has formed
//!    and every container is healthy (healthchecks ask for the peer's liveliness token).
//!    The fleet is secured: its `pki` service made the PKI and handed each container its
//!    own bundle, and the host its operator's; every host client below speaks mutual TLS.
//! 2. Refusals, through the published port: a plain-TCP client and a certificate of
//!    another CA reach nothing; a follower's certificate (copied out of its container)
//!    cannot set the formation, stop the clock, publish another robot's command, publish a
//!    clock or declare a token not its own; the fleet keeps ticking through all of it, and
//!    (checked at the end) the recording holds none of it.
//! 3. Change the formation from the host with the stock Python Zenoh client (and read it
//!    with the operator CLI as a Zenoh client); the followers reach the new shape.
//! 4. `docker kill` a follower: the plant stops its robot; start it again: it rejoins and
//!    converges. Crash another follower's process: its restart policy brings it back.
//! 5. Cut a follower off the network: its robot brakes to a stop while the rest of the
//!    fleet carries on; reconnect it: it recovers.
//! 6. Starve a follower's uplink (a token bucket below its rate) four times: the plant holds
//!    its robot through, and the recorder, a Zenoh client of the plant, hears it again after.
//! 7. `compose down`: the MCAP file on the host is complete, the Python reader opens it and
//!    `flotilla-analysis report` lists the run's events; the starved follower's commands and
//!    errors run to the end of the file.
//!
//! Everything is taken down (containers, network, image) whether the test passes or not.

#![allow(clippy::unwrap_used)]

use std::process::Command;
use std::time::{Duration, Instant};

use flotilla_e2e::compose::{
    ComposeFleet, FOLLOWERS, FORMED, back_in_formation, blocking, client, client_as, docker, events_since,
    lift_egress, limit_egress, moving, observe, settle, stopped,
};
use flotilla_e2e::refusals::{
    FORGED_TICK, alive, overstep_as_follower, refused_commands, status, strangers_reach_nothing,
};
use flotilla_e2e::{binary, run_with_timeout, workspace_root};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::args::ZenohMode;
use flotilla_fleet::keys::Role;

/// Step 6: how often f3's uplink is starved, to what rate (a follower sends about 330
/// kbit/s in this fleet), for how long each time, and how long it runs free between.
const STARVATIONS: usize = 4;
const STARVED_KBIT: u32 = 256;
const STARVED_FOR: Duration = Duration::from_secs(8);
const FREE_FOR: Duration = Duration::from_secs(10);
/// How far before the end of f3's states its commands and errors may end in the file: the
/// last ticks of a fleet taken down (a second at the compose fleet's 100 Hz).
const HEARD_TO_THE_END_TICKS: u64 = 100;

/// Step 2: every refusal tried against the compose fleet from the host; returns how many.
async fn refusals(fleet: &ComposeFleet, operator: &zenoh::Session) -> usize {
    let keys = FleetKeys::new(&fleet.fleet).unwrap();
    let before = status(operator, &fleet.fleet).await;
    let mut refused = 0;

    // A plain-TCP client on the published TLS port, and the operator's certificate of
    // another CA (a PKI made on the host for the same fleet name).
    let other = tempfile::tempdir().unwrap();
    let made = run_with_timeout(
        Command::new(flotilla_e2e::compose::host_flotilla())
            .args(["pki", "init", "--fleet", &fleet.fleet, "--scenario", "preset:paper-fit", "--out"])
            .arg(other.path().join("pki")),
        Duration::from_secs(60),
    );
    assert!(made.status.success(), "pki init: {}", String::from_utf8_lossy(&made.stderr));
    refused += strangers_reach_nothing(
        &fleet.fleet,
        &fleet.endpoint(),
        ZenohMode::Client,
        &other.path().join("pki"),
    )
    .await;

    // Follower f1's own bundle, as a stolen robot's would be: what a follower may not do.
    let f1_pki = tempfile::tempdir().unwrap();
    fleet.copy_bundle("follower-f1", f1_pki.path());
    let names: Vec<String> = std::fs::read_dir(f1_pki.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !names.iter().any(|n| n.starts_with("ca.key") || (n.ends_with(".key") && n != "follower-f1.key")),
        "a follower's container holds keys not its own: {names:?}"
    );
    let f1 = client_as(fleet, f1_pki.path(), "follower/f1").await;
    let (token, tried) = overstep_as_follower(&f1, &keys, keys.alive(Role::Follower, "f9")).await;
    refused += tried;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let after = status(operator, &fleet.fleet).await;
    assert_eq!(
        refused_commands(&after),
        refused_commands(&before),
        "a forged f2 command reached the plant: {after}"
    );
    assert_eq!(after["paused"], false, "{after}");
    assert_eq!(after["formation_epoch"], before["formation_epoch"], "{after}");
    assert!(!alive(&after).contains(&"follower/f9".to_owned()), "f1 declared f9's token: {after}");
    assert!(after["tick"].as_u64() > before["tick"].as_u64(), "the fleet stopped ticking: {after}");
    drop(token);
    refused
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compose_fleet_end_to_end() {
    let started = Instant::now();
    let mut fleet = blocking(|| ComposeFleet::up("e2e")).await;
    let session = client(&fleet).await;
    let (observed, _subscribers) = observe(&session, &fleet.fleet).await;

    // 1. The fleet forms, and every container reports healthy.
    assert!(
        settle(&observed, Duration::from_secs(120), Duration::from_secs(2), |o| o.formed(&FOLLOWERS, FORMED))
            .await,
        "the formation never formed: {:?}\n{}",
        observed.lock().unwrap().errors,
        fleet.logs()
    );
    let services =
        ["plant", "leader", "follower-f1", "follower-f2", "follower-f3", "recorder", "analysis", "live"];
    let deadline = Instant::now() + Duration::from_secs(60);
    for service in services {
        while fleet.inspect(service, "{{.State.Health.Status}}") != "healthy" {
            assert!(Instant::now() < deadline, "{service} never became healthy\n{}", fleet.logs());
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
    }
    // The live analysis container answers from the host too.
    let rms =
        flotilla_e2e::fleet::get_text(&session, &format!("flotilla/{}/analysis/rms", fleet.fleet), None)
            .await;
    let rms: serde_json::Value =
        serde_json::from_str(&rms).unwrap_or_else(|e| panic!("analysis/rms: {e}: {rms}\n{}", fleet.logs()));
    let live: Vec<&str> =
        rms["followers"].as_array().unwrap().iter().map(|f| f["id"].as_str().unwrap()).collect();
    assert_eq!(live, FOLLOWERS, "{rms}");
    // So does the live view, to a Foxglove client on the host.
    let url = format!("ws://127.0.0.1:{}", fleet.live_port);
    let view = blocking(move || {
        let script = workspace_root().join("tests/python/live_client.py");
        let mut command = Command::new("python3");
        command.arg(script).args(["--url", &url, "--read-only", "--samples", "3"]);
        run_with_timeout(&mut command, Duration::from_secs(90))
    })
    .await;
    let report = String::from_utf8_lossy(&view.stdout);
    assert!(
        view.status.success() && report.contains("/robot/f3/error"),
        "the live view: {report}\n{}\n{}",
        String::from_utf8_lossy(&view.stderr),
        fleet.logs()
    );
    eprintln!("formed and healthy after {:.1} s", started.elapsed().as_secs_f64());

    // 2. Refusals through the published port; the fleet ticks on through all of them.
    let refused = refusals(&fleet, &session).await;
    eprintln!(
        "{refused} refusals tried in compose, each refused, after {:.1} s",
        started.elapsed().as_secs_f64()
    );

    // 3. A stock Zenoh client on the host changes the formation (bad requests refused, then
    //    f2's distance and bearing, then a line abreast); the followers reach the new shape.
    let endpoint = fleet.endpoint();
    let name = fleet.fleet.clone();
    let operator_pki = fleet.operator_pki();
    let out =
        blocking(move || {
            run_with_timeout(
                Command::new("python3")
                    .arg(workspace_root().join("tests/python/formation_client.py"))
                    .args(["--client", "--pki", operator_pki.to_str().unwrap(), &endpoint, &name]),
                Duration::from_secs(120),
            )
        })
        .await;
    assert!(
        out.status.success(),
        "python client failed:\n{}{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
        fleet.logs()
    );
    let (endpoint, name, operator_pki) = (fleet.endpoint(), fleet.fleet.clone(), fleet.operator_pki());
    let cli = blocking(move || {
        // The release CLI, the one the image carries.
        let flotilla = flotilla_e2e::compose::host_flotilla();
        run_with_timeout(
            Command::new(flotilla).args([
                "formation",
                "get",
                "--pki",
                operator_pki.to_str().unwrap(),
                "--zenoh-mode",
                "client",
                "-e",
                &endpoint,
                "--fleet",
                &name,
            ]),
            Duration::from_secs(60),
        )
    })
    .await;
    let text = String::from_utf8_lossy(&cli.stdout).into_owned();
    assert!(cli.status.success(), "flotilla formation get: {text}{}", String::from_utf8_lossy(&cli.stderr));
    let formation: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(formation["epoch"], 2, "{formation}");
    assert!(
        settle(&observed, Duration::from_secs(5), Duration::ZERO, |o| !o.formed(&FOLLOWERS, FORMED)).await,
        "the new shape moved no waypoint"
    );
    assert!(
        settle(&observed, Duration::from_secs(120), Duration::from_secs(2), |o| o.formed(&FOLLOWERS, FORMED))
            .await,
        "the followers never reached the new shape: {:?}\n{}",
        observed.lock().unwrap().errors,
        fleet.logs()
    );
    assert!(observed.lock().unwrap().saw("formation-changed", ""), "no formation-changed event");
    eprintln!("new shape reached after {:.1} s", started.elapsed().as_secs_f64());

    // 4. Kill a follower's container: the plant stops its robot; start it: it rejoins.
    let mark = observed.lock().unwrap().events.len();
    let f2 = fleet.container("follower-f2");
    assert!(docker(&["kill", &f2]).status.success());
    assert!(
        settle(&observed, Duration::from_secs(10), Duration::from_secs(1), |o| stopped(o, "f2")).await,
        "the plant did not stop f2's robot: {:?}\n{}",
        observed.lock().unwrap().states.get("f2"),
        fleet.logs()
    );
    {
        let o = observed.lock().unwrap();
        let seen = events_since(&o, mark);
        assert!(seen.contains(&"robot-stopped f2".to_owned()), "{seen:?}");
        assert!(
            moving(&o, "leader") && moving(&o, "f1"),
            "the rest of the fleet stopped too: {:?}",
            o.states
        );
    }
    assert!(settle(&observed, Duration::from_secs(10), Duration::ZERO, |o| o.saw("peer-left", "f2")).await);
    assert!(docker(&["start", &f2]).status.success());
    back_in_formation(&observed, &fleet, mark, "peer-joined f2", "f2 did not rejoin and converge").await;

    // A crashed process (not a manual stop) is restarted by the restart policy.
    let mark = observed.lock().unwrap().events.len();
    let pid = fleet.inspect("follower-f1", "{{.State.Pid}}");
    assert!(
        run_with_timeout(Command::new("kill").args(["-KILL", &pid]), Duration::from_secs(10))
            .status
            .success()
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    while fleet.inspect("follower-f1", "{{.RestartCount}}") == "0" {
        assert!(Instant::now() < deadline, "follower-f1 was not restarted\n{}", fleet.logs());
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Not `peer-joined f1`: Docker restarts the process within about a second, the old token
    // vanishes a lease after the kill, and a new one within the plant's grace of that is no
    // departure (README, "Presence and faults"; the soak's `expected_events` says the same).
    back_in_formation(&observed, &fleet, mark, "robot-resumed f1", "f1 did not come back after its crash")
        .await;
    eprintln!("kill, restart and crash handled after {:.1} s", started.elapsed().as_secs_f64());

    // 5. Cut f3 off the network: it brakes to a stop rather than driving blind, and the rest
    //    of the fleet carries on; reconnect it: it recovers.
    let mark = observed.lock().unwrap().events.len();
    let f3 = fleet.container("follower-f3");
    let network = fleet.network();
    assert!(docker(&["network", "disconnect", &network, &f3]).status.success());
    let cut = Instant::now();
    assert!(
        settle(&observed, Duration::from_secs(10), Duration::from_secs(2), |o| stopped(o, "f3")).await,
        "f3's robot did not stop when cut off: {:?}\n{}",
        observed.lock().unwrap().states.get("f3"),
        fleet.logs()
    );
    // Held still for the whole cut (at least 3 s), while the others keep moving.
    assert!(
        settle(&observed, Duration::from_secs(10), Duration::from_secs(1), |o| {
            stopped(o, "f3") && moving(o, "leader") && moving(o, "f1") && moving(o, "f2")
        })
        .await
    );
    while cut.elapsed() < Duration::from_secs(3) {
        assert!(stopped(&observed.lock().unwrap(), "f3"), "f3 moved while cut off");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    {
        let o = observed.lock().unwrap();
        let seen = events_since(&o, mark);
        assert!(seen.contains(&"robot-stopped f3".to_owned()), "{seen:?}");
        for other in ["leader", "f1", "f2"] {
            assert!(
                !seen.contains(&format!("robot-stopped {other}")),
                "cutting f3 off stopped {other}: {seen:?}"
            );
        }
    }
    assert!(docker(&["network", "connect", &network, &f3]).status.success());
    back_in_formation(&observed, &fleet, mark, "robot-resumed f3", "f3 did not recover after reconnecting")
        .await;
    eprintln!("network cut handled after {:.1} s", started.elapsed().as_secs_f64());

    // 6. Starve f3's uplink, below what it sends, a few times over: the plant holds it
    //    through, and afterwards the recorder hears it again (checked in the file, step 7).
    let f3_pid: u32 = fleet.inspect("follower-f3", "{{.State.Pid}}").parse().unwrap();
    for _ in 0..STARVATIONS {
        let limited = limit_egress(f3_pid, STARVED_KBIT).unwrap();
        tokio::time::sleep(STARVED_FOR).await;
        lift_egress(f3_pid).unwrap_or_else(|e| panic!("lifting {limited}: {e}"));
        tokio::time::sleep(FREE_FOR).await;
    }
    assert!(
        settle(&observed, Duration::from_secs(30), Duration::from_secs(2), |o| moving(o, "f3")).await,
        "f3 did not move again after its link was starved\n{}",
        fleet.logs()
    );
    eprintln!("starved link handled after {:.1} s", started.elapsed().as_secs_f64());
    drop(session);

    // 7. Down: the recorder finishes its file on SIGTERM; it needs no recovery.
    let out = blocking(move || {
        let out = fleet.down();
        (fleet, out)
    })
    .await;
    let (fleet, down) = out;
    assert!(down.status.success(), "compose down: {}", String::from_utf8_lossy(&down.stderr));
    let files: Vec<_> = std::fs::read_dir(fleet.record_dir())
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    assert_eq!(
        files.len(),
        1,
        "one recording expected: {files:?}\nthe fleet as it stopped:\n{}",
        fleet.final_logs()
    );
    let file = files[0].clone();
    let reader = run_with_timeout(
        Command::new("python3").arg(workspace_root().join("tests/python/read_mcap.py")).arg(&file),
        Duration::from_secs(300),
    );
    let read = String::from_utf8_lossy(&reader.stdout).into_owned();
    assert!(
        reader.status.success(),
        "the Python reader failed: {read}{}\nthe fleet as it stopped:\n{}",
        String::from_utf8_lossy(&reader.stderr),
        fleet.final_logs()
    );
    let read: serde_json::Value = serde_json::from_str(&read).unwrap();
    for topic in ["/robot/f3/state", "/robot/f1/error", "/events", "/log", "/tf", "/scene"] {
        assert!(read["messages"][topic].as_u64().unwrap_or(0) > 0, "{topic} missing: {read}");
    }
    // Nothing refused in step 2 is in the file as data: no forged clock, no token's peer.
    for (topic, last) in read["last_tick"].as_object().unwrap() {
        assert!(last.as_u64().unwrap() < FORGED_TICK, "{topic} holds the forged clock's tick: {read}");
    }
    // Every sample from the first tick: the plant's clock starts only once the recorder
    // (and every controller) is live.
    for topic in ["/clock", "/robot/leader/state", "/robot/f1/state"] {
        assert_eq!(read["first_tick"][topic].as_u64(), Some(0), "{topic} does not start at tick 0: {read}");
    }
    // The recorder heard f3 to the end, after its starved link, as the plant did: as a
    // Zenoh peer with a gossip-made link to f3 it once lost f3 for good after such a link
    // (the soak of 2026-12-24), and this step reproduced that with the earlier compose file.
    let last = |topic: &str| read["last_tick"][topic].as_u64().unwrap_or(0);
    for topic in ["/robot/f3/cmd", "/robot/f3/error"] {
        assert!(
            last(topic) + HEARD_TO_THE_END_TICKS >= last("/robot/f3/state"),
            "the recorder lost f3 after its starved link: {topic} ends at tick {}, its states at {}: {read}",
            last(topic),
            last("/robot/f3/state")
        );
    }
    let report = run_with_timeout(
        Command::new(binary("flotilla-analysis")).args(["report", "--format", "json"]).arg(&file),
        Duration::from_secs(120),
    );
    assert!(report.status.success(), "analysis report: {}", String::from_utf8_lossy(&report.stderr));
    let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    let recorded = &report["files"][0];
    assert!(recorded["truncated"].is_null(), "the file was cut: {recorded}");
    let events: Vec<String> = recorded["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| format!("{} {}", e["kind"].as_str().unwrap(), e["subject"].as_str().unwrap()))
        .collect();
    for expected in [
        "formation-changed ",
        "robot-stopped f2",
        "peer-left f2",
        "peer-joined f2",
        "robot-stopped f1",
        "robot-resumed f1",
        "robot-stopped f3",
        "robot-resumed f3",
    ] {
        assert!(events.iter().any(|e| e == expected), "`{expected}` not in the report's events: {events:?}");
    }
    assert!(!events.iter().any(|e| e.ends_with(" f9")), "the forged token made an event: {events:?}");
    let changes = events.iter().filter(|e| e.starts_with("formation-changed")).count();
    assert_eq!(changes, 2, "{events:?}");
    assert!(report["groups"][0]["overall"]["samples"].as_u64().unwrap() > 1000, "{}", report["groups"]);
    eprintln!("compose end to end in {:.1} s", started.elapsed().as_secs_f64());
}
