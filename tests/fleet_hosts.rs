//! A fleet spread over several hosts, linked by Zenoh routers (`flotilla router`):
//!
//! 1. The compose layout of three hosts (`deploy/docker-compose.hosts.yml`: a Docker
//!    network per host, one router each, a backbone between the routers; mutual TLS and
//!    access control on every link) runs 300 ticks in lockstep; its recording, made on the
//!    third host, equals the in-process simulation bit for bit.
//! 2. The same layout in real time: cutting host c's router off the backbone stops only
//!    host c's robot (f3), the plant's status drops router c and follower f3, the rest of
//!    the fleet keeps its formation; connecting it again brings f3 back into formation.
//! 3. Two fleets on the same three routers (processes on loopback, plain TCP): each runs in
//!    lockstep and its recording equals its own in-process run, and each plant counts only
//!    its own peers.
//!
//! The lockstep runs start their clocks (`control/resume`) once every peer is live and the
//! peers' links have settled: zenoh moves the traffic between two peers that have just met
//! through gossip from the router's path to their new direct link, and a command lost in
//! that move would be passed over after the lockstep timeout.
//!
//! The compose tests take turns (one Docker fleet at a time on a 2-core machine).

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::path::Path;
use std::time::{Duration, Instant};

use flotilla_core::sim::Method;
use flotilla_e2e::compose::{
    ComposeFleet, FOLLOWERS, FORMED, back_in_formation, blocking, client, docker, events_since, moving,
    observe, settle, stopped,
};
use flotilla_e2e::fleet::Fleet;
use flotilla_e2e::free_port;
use flotilla_e2e::lockstep::{Expected, Samples};
use flotilla_e2e::recording::mcap_files;
use flotilla_e2e::refusals::{alive, status};

const HOSTS_FILE: &str = "deploy/docker-compose.hosts.yml";

/// One compose fleet at a time (an async lock: the real-time test holds it across awaits).
static DOCKER: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The single recording in `dir`.
fn the_recording(dir: &Path) -> std::path::PathBuf {
    let files = mcap_files(dir);
    assert_eq!(files.len(), 1, "one recording expected in {}: {files:?}", dir.display());
    files[0].clone()
}

/// How a process dies of zenoh 1.10.2's TLS link, which reads and writes one rustls stream
/// from two tasks at once (eclipse-zenoh/zenoh#2557): a corrupted length, then
/// `memory allocation of <a pointer's worth of> bytes failed` and SIGABRT.
fn died_of_the_zenoh_tls_race(logs: &str) -> bool {
    logs.lines().any(|l| l.contains("memory allocation of") && l.ends_with("bytes failed"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_over_three_hosts_runs_in_lockstep_and_equals_the_in_process_simulation() {
    const TICKS: u64 = 300;
    let _turn = DOCKER.lock().await;
    // One more try only when a process of the fleet died of zenoh's TLS race (not ours, and
    // named when it happens) or a message was lost in transit so that the plant passed a
    // controller over (seen once in ten runs; the README says what is known); any other
    // failure fails the test at once, and the second try must be exact.
    let samples = match lockstep_over_three_hosts(TICKS).await {
        Ok(samples) => samples,
        Err(logs) => {
            eprintln!(
                "a process died of zenoh's TLS link race (eclipse-zenoh/zenoh#2557); once more:\n{logs}"
            );
            lockstep_over_three_hosts(TICKS)
                .await
                .unwrap_or_else(|logs| panic!("a known transport fault twice in a row:\n{logs}"))
        }
    };
    Expected::simulate("paper-fit", Method::StableTracking, 0, 0, TICKS).assert_equal(&samples);
}

/// Runs the three-host compose layout for `ticks` lockstep ticks and reads its recording;
/// `Err` with the fleet's logs when a process died of zenoh's TLS race or the plant passed a
/// controller over, a panic for any other failure.
async fn lockstep_over_three_hosts(ticks: u64) -> Result<Samples, String> {
    let ticks = ticks.to_string();
    let fleet = blocking(move || {
        ComposeFleet::up_file(
            "hosts",
            HOSTS_FILE,
            &[("FLOTILLA_MODE", "lockstep"), ("FLOTILLA_TICKS", ticks.as_str()), ("FLOTILLA_PAUSED", "true")],
        )
    })
    .await;
    let fail = |what: String| -> Result<Samples, String> {
        let logs = fleet.logs();
        if died_of_the_zenoh_tls_race(&logs) {
            return Err(format!("{what}\n{logs}"));
        }
        panic!("{what}\n{logs}");
    };
    // The clock starts once every peer is live and their links have settled: a peer that
    // has just met another through gossip connects to it directly, and zenoh moves the
    // traffic between them from the router's path to the new link; a command lost in that
    // move would be passed over after the lockstep timeout, and the run would differ.
    let session = client(&fleet).await;
    let everyone = [
        "plant/plant",
        "leader/leader",
        "follower/f1",
        "follower/f2",
        "follower/f3",
        "recorder/recorder",
        "router/a",
        "router/b",
        "router/c",
    ];
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let peers = alive(&status(&session, &fleet.fleet).await);
        if everyone.iter().all(|p| peers.contains(&(*p).to_owned())) {
            break;
        }
        if Instant::now() > deadline {
            return fail(format!("not every peer came: {peers:?}"));
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    let resume = format!("flotilla/{}/control/resume", fleet.fleet);
    let resumed = flotilla_e2e::fleet::get_text(&session, &resume, None).await;
    assert!(resumed.contains("\"paused\":false"), "{resumed}");
    let started = Instant::now();
    let deadline = started + Duration::from_secs(240);
    let recorder = loop {
        let state = fleet.inspect("recorder", "{{.State.Status}} {{.State.ExitCode}} {{.RestartCount}}");
        if state.starts_with("exited") {
            break state;
        }
        if Instant::now() > deadline {
            return fail(format!("the recorder did not finish the run: {state}"));
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    if recorder != "exited 0 0" {
        return fail(format!("the recorder failed: {recorder}"));
    }
    eprintln!("300 lockstep ticks over three hosts recorded in {:.1} s", started.elapsed().as_secs_f64());
    for service in
        ["plant", "leader", "follower-f1", "follower-f2", "follower-f3", "router-a", "router-b", "router-c"]
    {
        let state = fleet.inspect(service, "{{.State.Status}} {{.State.ExitCode}} {{.RestartCount}}");
        if state != "exited 0 0" && state != "running 0 0" {
            return fail(format!("{service}: {state} (a restart breaks the lockstep run)"));
        }
    }
    // A controller the plant passed over (its command of a tick never came within the
    // lockstep timeout) makes a run that differs from the simulation by design: say so,
    // with the logs, rather than as a mismatch of some state.
    let logs = fleet.logs();
    if logs.contains("event=\"peer-silent") {
        return Err(format!("the plant passed over a silent controller: a message lost on the way\n{logs}"));
    }
    Ok(Samples::recorded(&the_recording(&fleet.record_dir())))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cutting_one_host_off_stops_only_its_robots_and_they_rejoin() {
    let _turn = DOCKER.lock().await;
    let fleet =
        blocking(|| ComposeFleet::up_file("hosts", HOSTS_FILE, &[("FLOTILLA_MODE", "real-time")])).await;
    let session = client(&fleet).await;
    let (observed, _subscribers) = observe(&session, &fleet.fleet).await;
    assert!(
        settle(&observed, Duration::from_secs(120), Duration::from_secs(2), |o| o.formed(&FOLLOWERS, FORMED))
            .await,
        "the fleet over three hosts never formed: {:?}\n{}",
        observed.lock().unwrap().errors,
        fleet.logs()
    );
    let peers = alive(&status(&session, &fleet.fleet).await);
    for peer in ["router/a", "router/b", "router/c", "follower/f1", "follower/f3", "recorder/recorder"] {
        assert!(peers.contains(&peer.to_owned()), "{peer} not live: {peers:?}");
    }

    // Host c off the backbone: its follower's commands no longer reach the plant.
    let mark = observed.lock().unwrap().events.len();
    let router_c = fleet.container("router-c");
    let backbone = fleet.network_named("backbone");
    assert!(docker(&["network", "disconnect", &backbone, &router_c]).status.success());
    let cut = Instant::now();
    assert!(
        settle(&observed, Duration::from_secs(15), Duration::from_secs(2), |o| {
            stopped(o, "f3") && moving(o, "leader") && moving(o, "f1") && moving(o, "f2")
        })
        .await,
        "cutting host c off did not stop f3 alone: {:?}\n{}",
        observed.lock().unwrap().states,
        fleet.logs()
    );
    let deadline = Instant::now() + Duration::from_secs(15);
    let peers = loop {
        let peers = alive(&status(&session, &fleet.fleet).await);
        if !peers.iter().any(|p| p == "router/c" || p == "follower/f3") || Instant::now() > deadline {
            break peers;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    for gone in ["router/c", "follower/f3"] {
        assert!(!peers.contains(&gone.to_owned()), "{gone} still live after the cut: {peers:?}");
    }
    for kept in ["router/b", "follower/f1", "follower/f2", "leader/leader"] {
        assert!(peers.contains(&kept.to_owned()), "{kept} lost with host c: {peers:?}");
    }
    {
        let o = observed.lock().unwrap();
        let seen = events_since(&o, mark);
        assert!(seen.contains(&"robot-stopped f3".to_owned()), "{seen:?}");
        for other in ["leader", "f1", "f2"] {
            assert!(!seen.contains(&format!("robot-stopped {other}")), "the cut stopped {other}: {seen:?}");
        }
        assert!(o.formed(&["f1", "f2"], FORMED), "hosts a and b lost their formation: {:?}", o.errors);
    }
    eprintln!("host c cut off; f3 stopped alone after {:.1} s", cut.elapsed().as_secs_f64());

    assert!(docker(&["network", "connect", &backbone, &router_c]).status.success());
    back_in_formation(&observed, &fleet, mark, "robot-resumed f3", "f3 did not rejoin when host c returned")
        .await;
    let peers = alive(&status(&session, &fleet.fleet).await);
    assert!(peers.contains(&"router/c".to_owned()) && peers.contains(&"follower/f3".to_owned()), "{peers:?}");
    eprintln!("host c back after {:.1} s", cut.elapsed().as_secs_f64());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_fleets_on_the_same_routers_see_nothing_of_each_other() {
    const TICKS: u64 = 200;
    let ticks = TICKS.to_string();
    // The routers run for fleet `shared`; fleets one and two are the routers' clients' business.
    let mut routers = Fleet::new("routers", "preset:paper-fit", &[]);
    let ports: Vec<u16> = (0..3).map(|_| free_port()).collect();
    let endpoint = |k: usize| format!("tcp/127.0.0.1:{}", ports[k]);
    for (k, host) in ["a", "b", "c"].iter().enumerate() {
        let mut args = vec!["router".to_owned(), "--id".to_owned(), (*host).to_owned()];
        args.extend(["--fleet", "shared", "--insecure", "--listen"].map(str::to_owned));
        args.push(endpoint(k));
        for other in 0..k {
            args.extend(["--connect".to_owned(), endpoint(other)]);
        }
        routers.spawn(&format!("router-{host}"), "flotilla", &args);
        std::thread::sleep(Duration::from_millis(300));
    }

    // Each fleet's peers spread over the three routers, differently; runs 0 and 1 of the
    // paper's scenario, so that a sample crossing over would break an equality below.
    let placement: [[usize; 6]; 2] = [[0, 1, 0, 1, 2, 2], [2, 0, 1, 2, 0, 1]];
    let mut fleets = Vec::new();
    for (run, place) in placement.iter().enumerate() {
        let run_text = run.to_string();
        let mut fleet = Fleet::new(&format!("shared-{run}"), "preset:paper-fit", &["--run", &run_text]);
        let out = fleet.dir().join("recordings");
        let via = |k: usize| fleet.common_via(&endpoint(k));
        let mut plant = via(place[0]);
        plant.extend(["--ticks", &ticks, "--expect-recorders", "1", "--paused"].map(str::to_owned));
        let leader = via(place[1]);
        let controllers: Vec<Vec<String>> = (0..3)
            .map(|i| {
                let mut a = via(place[2 + i]);
                a.extend(["--id".to_owned(), format!("f{}", i + 1)]);
                a
            })
            .collect();
        let mut recorder = vec!["record".to_owned()];
        recorder.extend(via(place[5]));
        recorder.extend(["--out".to_owned(), out.display().to_string()]);
        fleet.spawn("plant", "flotilla-plant", &plant);
        fleet.spawn("leader", "flotilla-leader", &leader);
        for (i, args) in controllers.iter().enumerate() {
            fleet.spawn(&format!("f{}", i + 1), "flotilla-follower", args);
        }
        fleet.spawn("recorder", "flotilla-recorder", &recorder);
        fleets.push(fleet);
    }

    // While both run, each plant counts only its own peers.
    for fleet in &fleets {
        let session = fleet_client_via(fleet, &endpoint(0)).await;
        let own = [
            "follower/f1",
            "follower/f2",
            "follower/f3",
            "leader/leader",
            "plant/plant",
            "recorder/recorder",
        ];
        let deadline = Instant::now() + Duration::from_secs(60);
        let (peers, members) = loop {
            let peers = alive(&status(&session, &fleet.name).await);
            let mut members: Vec<String> =
                peers.iter().filter(|p| !p.starts_with("router/")).cloned().collect();
            members.sort_unstable();
            if members == own || Instant::now() > deadline {
                break (peers, members);
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        assert_eq!(members, own, "{}: {peers:?}\n{}", fleet.name, fleet.logs());
        // Started once the peers' direct links (gossip) have settled, as in the compose test.
        tokio::time::sleep(Duration::from_secs(2)).await;
        let resumed =
            flotilla_e2e::fleet::get_text(&session, &format!("flotilla/{}/control/resume", fleet.name), None)
                .await;
        assert!(resumed.contains("\"paused\":false"), "{resumed}");
    }
    for (run, fleet) in fleets.iter_mut().enumerate() {
        assert!(
            fleet.wait("recorder", Duration::from_secs(180)),
            "{} recorder\n{}",
            fleet.name,
            fleet.logs()
        );
        assert!(fleet.wait("plant", Duration::from_secs(30)), "{} plant\n{}", fleet.name, fleet.logs());
        let samples = Samples::recorded(&the_recording(&fleet.dir().join("recordings")));
        Expected::simulate("paper-fit", Method::StableTracking, 0, run as u64, TICKS).assert_equal(&samples);
    }
    for host in ["a", "b", "c"] {
        assert!(routers.is_running(&format!("router-{host}")), "router {host} died\n{}", routers.logs());
    }
}

/// A Zenoh client of `fleet` through the router at `endpoint`.
async fn fleet_client_via(fleet: &Fleet, endpoint: &str) -> zenoh::Session {
    let common = flotilla_e2e::fleet::common_args(
        &fleet.name,
        endpoint,
        flotilla_fleet::args::ZenohMode::Client,
        None,
    );
    flotilla_e2e::fleet::open_as(&common, "operator/operator").await
}
