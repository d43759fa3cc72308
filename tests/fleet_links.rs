//! Bad links, with real processes on loopback and our fault-injecting proxy
//! (`flotilla_e2e::faultlink`) in the path. A peer "behind a link" runs as a Zenoh client
//! whose one connection goes through the proxy to the plant, so every byte it sends or
//! receives crosses the faults; the rest of the fleet talks to the plant directly.
//!
//! - a follower behind 20 ms ± 10 ms: lockstep slows but stays bit-identical to the
//!   in-process run; real time keeps its formation (its RMS beside a clean run's);
//! - a follower behind a link that stalls for 3 s: the plant holds its robot and says why,
//!   the follower catches up after, the others never notice;
//! - the recorder behind a slow link: lockstep waits for it (the file equals the
//!   in-process run); real time does not, and the gaps its file reports are exactly the
//!   samples a second, unimpeded recorder has and it lacks;
//! - the plant cut off from everyone for 5 s: it holds every robot, every controller's
//!   dead-man timer on the clock fires, and everything resumes when the plant is back;
//! - a link cut and restored 50 times in a minute: no crash, memory and descriptors
//!   bounded, back in formation after.
//!
//! The tests take turns (one fleet at a time: two real-time fleets on a 2-core machine
//! disturb each other's timing). Every fault plan is seeded; the seed is printed.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flotilla_core::sim::Method;
use flotilla_e2e::faultlink::{FaultLink, FaultPlan, LinkShape, LinkState};
use flotilla_e2e::fleet::{Finish, Fleet, client, get_text};
use flotilla_e2e::lockstep::{Expected, LiveSamples, Samples};
use flotilla_e2e::recording::{mcap_files, read_mcap};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::wire::decode_sample;
use flotilla_proto::{Stamped, TrackingError, v1};

/// One fleet at a time (an async lock: tests hold it across awaits).
static TURN: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// A follower this far from its waypoint is out of formation (metres).
const FORMED: f64 = 0.05;

fn plant_address(fleet: &Fleet) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], fleet.port))
}

/// What a test's observer (a peer of the plant, off every faulty link) has seen.
#[derive(Default)]
struct Seen {
    /// Per follower: (tick, when it arrived, distance from its waypoint).
    errors: BTreeMap<String, Vec<(u64, Instant, f64)>>,
    events: Vec<(Instant, v1::FleetEvent)>,
    /// The newest tick of the plant's clock.
    tick: u64,
}

impl Seen {
    /// RMS distance from the waypoint of `robot` over ticks `from..`.
    fn rms(&self, robot: &str, from: u64) -> f64 {
        let d: Vec<f64> = self
            .errors
            .get(robot)
            .map(|e| e.iter().filter(|s| s.0 >= from).map(|s| s.2).collect())
            .unwrap_or_default();
        assert!(!d.is_empty(), "no error samples of {robot} from tick {from}");
        (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt()
    }

    /// The largest distance from the waypoint of `robot` among samples that arrived in
    /// `during`.
    fn worst_between(&self, robot: &str, from: Instant, to: Instant) -> f64 {
        self.errors
            .get(robot)
            .map(|e| e.iter().filter(|s| s.1 >= from && s.1 <= to).map(|s| s.2).fold(0.0, f64::max))
            .unwrap_or(0.0)
    }

    /// The first time after `after` from which `robot` stays within [`FORMED`] until the
    /// end of what was seen.
    fn formed_again(&self, robot: &str, after: Instant) -> Option<Instant> {
        let samples: Vec<&(u64, Instant, f64)> =
            self.errors.get(robot)?.iter().filter(|s| s.1 >= after).collect();
        let last_out = samples.iter().rposition(|s| s.2 > FORMED);
        match last_out {
            None => samples.first().map(|s| s.1),
            Some(i) => samples.get(i + 1).map(|s| s.1),
        }
    }

    fn events_of(&self, kind: v1::FleetEventKind, subject: &str) -> Vec<&v1::FleetEvent> {
        self.events.iter().map(|(_, e)| e).filter(|e| e.kind() == kind && e.subject == subject).collect()
    }
}

struct Observer {
    seen: Arc<Mutex<Seen>>,
    session: zenoh::Session,
    keys: FleetKeys,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Observer {
    async fn join(fleet: &Fleet) -> Self {
        let session = client(fleet).await;
        let keys = FleetKeys::new(&fleet.name).unwrap();
        let seen: Arc<Mutex<Seen>> = Arc::default();
        let s = Arc::clone(&seen);
        let errors = session
            .declare_subscriber(keys.every_robot("error"))
            .callback(move |sample| {
                let Ok(m) = decode_sample::<v1::TrackingErrorSample>(&sample) else { return };
                let Ok(e) = Stamped::<TrackingError>::try_from(m) else { return };
                let distance = e.value.error.x.hypot(e.value.error.y);
                s.lock().unwrap().errors.entry(e.stamp.robot_id.to_string()).or_default().push((
                    e.stamp.tick,
                    Instant::now(),
                    distance,
                ));
            })
            .await
            .unwrap();
        let s = Arc::clone(&seen);
        let events = session
            .declare_subscriber(keys.events())
            .callback(move |sample| {
                if let Ok(e) = decode_sample::<v1::FleetEvent>(&sample) {
                    s.lock().unwrap().events.push((Instant::now(), e));
                }
            })
            .await
            .unwrap();
        let s = Arc::clone(&seen);
        let clock = session
            .declare_subscriber(keys.clock())
            .callback(move |sample| {
                if let Ok(c) = decode_sample::<v1::Clock>(&sample) {
                    let mut seen = s.lock().unwrap();
                    seen.tick = seen.tick.max(c.tick);
                }
            })
            .await
            .unwrap();
        Self { seen, session, keys, _subscribers: vec![errors, events, clock] }
    }

    fn tick(&self) -> u64 {
        self.seen.lock().unwrap().tick
    }

    async fn status(&self) -> serde_json::Value {
        serde_json::from_str(
            &get_text(&self.session, &format!("{}/control/status", self.keys.root()), None).await,
        )
        .unwrap()
    }

    /// Waits until the plant's clock reaches `tick`.
    async fn until_tick(&self, fleet: &Fleet, tick: u64, within: Duration) {
        let deadline = Instant::now() + within;
        while self.tick() < tick {
            assert!(Instant::now() < deadline, "tick {tick} not reached within {within:?}\n{}", fleet.logs());
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Waits until `robot`, out of formation after `since`, has been back in formation for
    /// 3 s, at most `within` after `since`; `after` names the fault for the failure.
    async fn until_formed_again(
        &self,
        fleet: &Fleet,
        robot: &str,
        since: Instant,
        within: Duration,
        after: &str,
    ) {
        let deadline = since + within;
        loop {
            let back = self.seen.lock().unwrap().formed_again(robot, since);
            if back.is_some_and(|t| t.elapsed() >= Duration::from_secs(3)) {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "{robot} not back in formation {within:?} after {after}\n{}",
                fleet.logs()
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Waits until the plant lists every one of `peers` (`role/id`) alive.
    async fn until_alive(&self, fleet: &Fleet, peers: &[&str], within: Duration) {
        let deadline = Instant::now() + within;
        loop {
            let status = self.status().await;
            let alive = flotilla_e2e::refusals::alive(&status);
            if peers.iter().all(|p| alive.iter().any(|a| a == p)) {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "{peers:?} not all alive within {within:?}: {alive:?}\n{}",
                fleet.logs()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

/// Resident memory (KiB) and open descriptors of process `pid`.
fn footprint(pid: u32) -> (u64, usize) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).map(Iterator::count).unwrap_or(0);
    (rss, fds)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_follower_behind_a_jittery_link_stays_bit_identical_in_lockstep() {
    const TICKS: u64 = 200;
    let _turn = TURN.lock().await;
    let (delay, jitter) = (Duration::from_millis(20), Duration::from_millis(10));
    let mut fleet = Fleet::new("links-lockstep", "preset:paper-fit", &["--level", "1", "--run", "3"]);
    fleet.plant(&["--paused", "--ticks", &TICKS.to_string()]);
    let link = FaultLink::start(plant_address(&fleet), 2010);
    link.set_shape(LinkShape::delayed(delay, jitter));
    fleet.leader(&[]);
    fleet.follower("f2", &[]);
    fleet.follower("f3", &[]);
    fleet.spawn_client("f1", "flotilla-follower", &link.endpoint(), &[], &["--id", "f1"]);

    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let live = LiveSamples::subscribe(&session, &keys, ["leader", "f1", "f2", "f3"]).await;
    let finished = Finish::watch(&session, &keys).await;
    let observer = Observer::join(&fleet).await;
    observer
        .until_alive(
            &fleet,
            &["leader/leader", "follower/f1", "follower/f2", "follower/f3"],
            Duration::from_secs(60),
        )
        .await;
    // Let the subscriptions reach f1 through its link (see fleet_lockstep).
    tokio::time::sleep(Duration::from_millis(800)).await;

    let started = Instant::now();
    get_text(&session, &format!("{}/control/resume", keys.root()), None).await;
    finished.wait(&fleet, Duration::from_secs(180)).await;
    let took = started.elapsed();
    for label in ["plant", "leader", "f1", "f2", "f3"] {
        assert!(fleet.wait(label, Duration::from_secs(20)), "{label} failed\n{}", fleet.logs());
    }
    Expected::simulate("paper-fit", Method::StableTracking, 1, 3, TICKS)
        .assert_equal(&live.samples.lock().unwrap());
    // Every tick waited for f1's command, which crossed the link twice (state out,
    // command back), each way at least `delay - jitter` late: the link was in the path.
    let floor = (delay - jitter) * 2 * u32::try_from(TICKS).unwrap();
    println!(
        "lockstep with f1 behind {delay:?} ± {jitter:?}: {TICKS} ticks in {took:.2?} ({:.1} ticks/s), bit-identical",
        TICKS as f64 / took.as_secs_f64()
    );
    assert!(took >= floor, "{TICKS} ticks took {took:?}, less than the link's floor {floor:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_follower_behind_a_jittery_link_keeps_its_formation_in_real_time() {
    const TICKS: u64 = 1200;
    let _turn = TURN.lock().await;
    let mut rms = Vec::new();
    for shaped in [false, true] {
        let mut fleet = Fleet::new(
            if shaped { "links-rt-jitter" } else { "links-rt-clean" },
            "preset:paper-fit",
            &["--level", "1"],
        );
        fleet.plant(&["--mode", "real-time", "--ticks", &TICKS.to_string()]);
        let observer = Observer::join(&fleet).await;
        let link = FaultLink::start(plant_address(&fleet), 2011);
        if shaped {
            link.set_shape(LinkShape::delayed(Duration::from_millis(20), Duration::from_millis(10)));
        }
        fleet.leader(&[]);
        fleet.follower("f2", &[]);
        fleet.follower("f3", &[]);
        // Clean or not, f1 is a client behind the proxy: the only difference between the
        // two runs is the link's shape.
        fleet.spawn_client("f1", "flotilla-follower", &link.endpoint(), &[], &["--id", "f1"]);
        observer.until_tick(&fleet, TICKS, Duration::from_secs(120)).await;
        let seen = observer.seen.lock().unwrap();
        let value = seen.rms("f1", 300);
        println!(
            "real time, f1 {}: RMS distance from its waypoint {value:.4} m over ticks 300..{TICKS}; f2 {:.4} m",
            if shaped { "behind 20 ms ± 10 ms" } else { "behind a clean link" },
            seen.rms("f2", 300)
        );
        assert!(link.stats().bytes_upstream > 0, "f1's bytes did not cross the link");
        rms.push(value);
        drop(seen);
        drop(fleet);
    }
    let (clean, jittery) = (rms[0], rms[1]);
    println!("real time: f1's RMS behind the jittery link is {:.2}× the clean run's", jittery / clean);
    assert!(jittery < FORMED, "f1 left its formation behind the jittery link: RMS {jittery} m");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_follower_behind_a_stalling_link_is_held_then_catches_up() {
    let _turn = TURN.lock().await;
    let mut fleet = Fleet::new("links-stall", "preset:paper-fit", &["--level", "1"]);
    fleet.plant(&["--mode", "real-time", "--ticks", "0"]);
    let observer = Observer::join(&fleet).await;
    let link = FaultLink::start(plant_address(&fleet), 2012);
    fleet.leader(&[]);
    fleet.follower("f2", &[]);
    fleet.follower("f3", &[]);
    fleet.spawn_client("f1", "flotilla-follower", &link.endpoint(), &[], &["--id", "f1"]);
    observer.until_tick(&fleet, 300, Duration::from_secs(90)).await;

    let stall_start = Instant::now();
    link.set_state(LinkState::Stalled);
    tokio::time::sleep(Duration::from_secs(3)).await;
    link.set_state(LinkState::Up);
    let stall_end = Instant::now();
    observer.until_formed_again(&fleet, "f1", stall_end, Duration::from_secs(15), "the stall").await;
    let seen = observer.seen.lock().unwrap();
    let stopped = seen.events_of(v1::FleetEventKind::RobotStopped, "f1");
    let resumed = seen.events_of(v1::FleetEventKind::RobotResumed, "f1");
    let back = seen.formed_again("f1", stall_end).unwrap();
    println!(
        "stall of 3 s: f1 stopped {} time(s) ({:?}), resumed {}, in formation {:.2?} after the stall ended",
        stopped.len(),
        stopped.iter().map(|e| e.detail.as_str()).collect::<Vec<_>>(),
        resumed.len(),
        back.duration_since(stall_end)
    );
    assert!(!stopped.is_empty(), "the plant never held f1 during a 3 s stall\n{}", fleet.log("plant"));
    assert!(!resumed.is_empty(), "f1 never resumed after the stall");
    for other in ["f2", "f3"] {
        assert!(seen.events_of(v1::FleetEventKind::RobotStopped, other).is_empty(), "{other} was held too");
        let worst = seen.worst_between(other, stall_start, stall_end + Duration::from_secs(3));
        assert!(worst < FORMED, "{other} left its formation while f1 stalled: {worst} m");
    }
    drop(seen);
    assert!(fleet.is_running("f1") && fleet.is_running("plant"), "{}", fleet.logs());
}

/// A recording's every state and error sample, and its `flotilla.gaps` record.
fn recorded(dir: &Path) -> (Samples, BTreeMap<String, u64>) {
    let files = mcap_files(dir);
    assert_eq!(files.len(), 1, "one file in {}: {files:?}", dir.display());
    let report = read_mcap(&files[0]).unwrap_or_else(|e| panic!("independent reader: {e}"));
    let gaps = report["metadata"]["flotilla.gaps"]
        .as_object()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.as_str().unwrap().parse().unwrap())).collect())
        .unwrap_or_default();
    (Samples::recorded(&files[0]), gaps)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_behind_a_slow_link_holds_lockstep_back_and_loses_nothing() {
    const TICKS: u64 = 200;
    const RATE: u64 = 60_000; // bytes/s
    let _turn = TURN.lock().await;
    let mut fleet = Fleet::new("links-slow-recorder", "preset:paper-fit", &["--level", "1", "--run", "4"]);
    let out = fleet.dir().join("recordings");
    fleet.plant(&["--paused", "--ticks", &TICKS.to_string(), "--expect-recorders", "1"]);
    let link = FaultLink::start(plant_address(&fleet), 2013);
    link.set_shape(LinkShape::limited(RATE));
    fleet.spawn_client(
        "recorder",
        "flotilla-recorder",
        &link.endpoint(),
        &["record"],
        &["--out", out.to_str().unwrap()],
    );
    fleet.leader(&[]);
    fleet.followers(&[]);
    let observer = Observer::join(&fleet).await;
    observer
        .until_alive(
            &fleet,
            &["leader/leader", "follower/f1", "follower/f2", "follower/f3", "recorder/recorder"],
            Duration::from_secs(60),
        )
        .await;
    let started = Instant::now();
    get_text(&observer.session, &format!("{}/control/resume", observer.keys.root()), None).await;
    assert!(fleet.wait("recorder", Duration::from_secs(240)), "recorder failed\n{}", fleet.logs());
    let took = started.elapsed();
    assert!(fleet.wait("plant", Duration::from_secs(30)), "plant failed\n{}", fleet.logs());
    let (samples, gaps) = recorded(&out);
    Expected::simulate("paper-fit", Method::StableTracking, 1, 4, TICKS).assert_equal(&samples);
    assert!(gaps.values().all(|n| *n == 0), "lockstep lost samples: {gaps:?}");
    let silent = observer.seen.lock().unwrap().events_of(v1::FleetEventKind::PeerSilent, "recorder").len();
    assert_eq!(silent, 0, "the plant passed the recorder over");
    let bytes = link.stats().bytes_downstream;
    println!(
        "lockstep, recorder behind {} kB/s: {TICKS} ticks in {took:.2?} ({:.1} ticks/s), {bytes} bytes to it; the file equals the in-process run",
        RATE / 1000,
        TICKS as f64 / took.as_secs_f64()
    );
    // Everything it recorded crossed the limited link: the fleet waited for it.
    assert!(
        took.as_secs_f64() >= 0.9 * bytes as f64 / RATE as f64,
        "{bytes} bytes at {RATE} B/s in {took:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_behind_a_slow_link_in_real_time_counts_exactly_what_it_lost() {
    const TICKS: u64 = 1000;
    const RATE: u64 = 15_000; // bytes/s: well below what a recorder of this fleet takes
    let _turn = TURN.lock().await;
    let mut fleet = Fleet::new("links-slow-recorder-rt", "preset:paper-fit", &["--level", "1"]);
    let (clean_dir, slow_dir) = (fleet.dir().join("clean"), fleet.dir().join("slow"));
    // A link with little buffering, as Wi-Fi has: loopback TCP would otherwise grow the
    // plant's send buffer to megabytes and hide the slow link for tens of seconds.
    fleet.set_plant_link_options("so_sndbuf=65536");
    fleet.plant(&["--mode", "real-time", "--ticks", &TICKS.to_string(), "--expect-recorders", "2"]);
    let link = FaultLink::start(plant_address(&fleet), 2014);
    fleet.recorder_named("clean", &["--out", clean_dir.to_str().unwrap(), "--id", "clean"]);
    fleet.spawn_client(
        "slow",
        "flotilla-recorder",
        &link.endpoint(),
        &["record"],
        &["--out", slow_dir.to_str().unwrap(), "--id", "slow"],
    );
    let observer = Observer::join(&fleet).await;
    fleet.leader(&[]);
    fleet.followers(&[]);
    observer.until_tick(&fleet, 100, Duration::from_secs(90)).await;
    let running = Instant::now();
    // The link slows for 4 s and recovers: what the plant could not send meanwhile is lost,
    // and the samples after it show the recorder what it missed.
    observer.until_tick(&fleet, 200, Duration::from_secs(30)).await;
    link.set_shape(LinkShape::limited(RATE));
    observer.until_tick(&fleet, 600, Duration::from_secs(30)).await;
    link.set_shape(LinkShape::CLEAN);
    observer.until_tick(&fleet, TICKS, Duration::from_secs(120)).await;
    let took = running.elapsed();
    let fleet_ran = observer.tick();
    assert!(fleet.wait("plant", Duration::from_secs(30)), "plant failed\n{}", fleet.logs());
    println!(
        "real time, recorder behind {} kB/s: ticks 100..{TICKS} took {took:.2?} (the clock's {:.2} s)",
        RATE / 1000,
        (TICKS - 100) as f64 * 0.01
    );
    // Real time did not wait for the slow recorder: no robot was held for a late command.
    for robot in ["leader", "f1", "f2", "f3"] {
        let held = observer.seen.lock().unwrap().events_of(v1::FleetEventKind::RobotStopped, robot).len();
        assert_eq!(held, 0, "{robot} was held while the recorder was slow\n{}", fleet.log("plant"));
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    for label in ["clean", "slow"] {
        fleet.terminate(label);
    }
    for label in ["clean", "slow"] {
        assert!(fleet.wait(label, Duration::from_secs(60)), "{label} recorder failed\n{}", fleet.logs());
    }
    let (clean, clean_gaps) = recorded(&clean_dir);
    let (slow, slow_gaps) = recorded(&slow_dir);
    assert!(clean_gaps.values().all(|n| *n == 0), "the unimpeded recorder lost samples: {clean_gaps:?}");
    // Real time did not wait for the slow recorder.
    assert_eq!(fleet_ran, TICKS, "the fleet ran {fleet_ran} of {TICKS} ticks");
    let mut lost_total = 0;
    for robot in ["leader", "f1", "f2", "f3"] {
        let ticks: Vec<u64> = slow.states.keys().filter(|(_, r)| r == robot).map(|(t, _)| *t).collect();
        let (first, last) = (ticks[0], *ticks.last().unwrap());
        // What it has, it has right: each state equals the unimpeded recorder's.
        for key in slow.states.keys().filter(|(_, r)| r == robot) {
            assert_eq!(slow.states[key], clean.states[key], "{key:?} differs between the recordings");
        }
        let lacks = clean.states.keys().filter(|(t, r)| r == robot && (first..=last).contains(t)).count()
            - ticks.len();
        let topic = format!("/robot/{robot}/state");
        let counted = slow_gaps.get(&topic).copied().unwrap_or(0);
        println!(
            "real time, recorder's link at {} kB/s for 4 s: {robot}'s states: {} recorded (ticks {first}..={last}), {lacks} lacking, {counted} counted as gaps",
            RATE / 1000,
            ticks.len()
        );
        assert_eq!(counted, lacks as u64, "{topic}: gaps counted {counted}, lacking {lacks}: {slow_gaps:?}");
        lost_total += lacks;
    }
    assert!(lost_total > 0, "a {RATE} B/s link carried the whole recording: make it slower");
    // `report` says the same, from the same record.
    let file = &mcap_files(&slow_dir)[0];
    let out = flotilla_e2e::run_with_timeout(
        std::process::Command::new(flotilla_e2e::binary("flotilla-analysis"))
            .args(["report", "--format", "json"])
            .arg(file),
        Duration::from_secs(120),
    );
    assert!(out.status.success(), "report failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let reported: BTreeMap<String, u64> = serde_json::from_value(report["files"][0]["gaps"].clone()).unwrap();
    assert_eq!(reported, slow_gaps, "report's gaps differ from the file's record");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("samples were lost before they reached the recorder"), "no warning: {stderr}");
    // The loss was in the middle: the recorder heard the run's end.
    assert!(
        slow.states.keys().any(|(t, _)| *t >= TICKS - 10),
        "the slow recorder never caught up\n{}\n{}\n{:?}",
        fleet.log("slow"),
        fleet.log("plant"),
        link.stats()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_plant_cut_off_from_everyone_holds_every_robot_and_everything_resumes() {
    let _turn = TURN.lock().await;
    let mut fleet = Fleet::new("links-plant-cut", "preset:paper-fit", &["--level", "1"]);
    let out = fleet.dir().join("recordings");
    fleet.plant(&["--mode", "real-time", "--ticks", "0", "--expect-recorders", "1"]);
    let observer = Observer::join(&fleet).await;
    let link = FaultLink::start(plant_address(&fleet), 2015);
    let via = link.endpoint();
    fleet.spawn_client("leader", "flotilla-leader", &via, &[], &[]);
    for id in ["f1", "f2", "f3"] {
        fleet.spawn_client(id, "flotilla-follower", &via, &[], &["--id", id]);
    }
    fleet.spawn_client("recorder", "flotilla-recorder", &via, &["record"], &["--out", out.to_str().unwrap()]);
    observer.until_tick(&fleet, 300, Duration::from_secs(90)).await;

    link.set_state(LinkState::BlackHoled);
    tokio::time::sleep(Duration::from_secs(5)).await;
    link.set_state(LinkState::Up);
    let cut_end = Instant::now();
    let deadline = cut_end + Duration::from_secs(30);
    let mut back = BTreeMap::new();
    loop {
        {
            let seen = observer.seen.lock().unwrap();
            for robot in ["f1", "f2", "f3"] {
                if let Some(t) = seen.formed_again(robot, cut_end) {
                    back.insert(robot, t);
                }
            }
        }
        if back.len() == 3 && back.values().all(|t| t.elapsed() >= Duration::from_secs(3)) {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "not back in formation 30 s after the cut: {back:?}\n{}",
            fleet.logs()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let seen = observer.seen.lock().unwrap();
    for robot in ["leader", "f1", "f2", "f3"] {
        let stopped: Vec<&str> = seen
            .events_of(v1::FleetEventKind::RobotStopped, robot)
            .iter()
            .map(|e| e.detail.as_str())
            .collect();
        println!("plant cut off 5 s: {robot} stopped {stopped:?}");
        assert!(!stopped.is_empty(), "the plant never held {robot}\n{}", fleet.log("plant"));
        assert!(!seen.events_of(v1::FleetEventKind::RobotResumed, robot).is_empty(), "{robot} never resumed");
    }
    for (robot, t) in &back {
        println!(
            "plant cut off 5 s: {robot} in formation {:.2?} after the link returned",
            t.duration_since(cut_end)
        );
    }
    drop(seen);
    // Every controller's dead-man timer tripped on its own, and ended when the clock came back.
    for label in ["leader", "f1", "f2", "f3"] {
        let log = fleet.log(label);
        assert!(log.contains("no clock from the plant"), "{label}'s dead-man timer never tripped:\n{log}");
        assert!(log.contains("the plant's clock is back"), "{label} never saw the clock return:\n{log}");
    }
    for label in ["plant", "leader", "f1", "f2", "f3", "recorder"] {
        assert!(fleet.is_running(label), "{label} died\n{}", fleet.logs());
    }
    // The recorder was cut off too: its file counts the states it never got.
    fleet.terminate("recorder");
    assert!(fleet.wait("recorder", Duration::from_secs(60)), "recorder failed\n{}", fleet.logs());
    let (samples, gaps) = recorded(&out);
    let leader_ticks: Vec<u64> =
        samples.states.keys().filter(|(_, r)| r == "leader").map(|(t, _)| *t).collect();
    let span = leader_ticks.last().unwrap() - leader_ticks[0] + 1;
    let lacking = span - leader_ticks.len() as u64;
    println!(
        "plant cut off 5 s: the recorder lacks {lacking} of the leader's states, and counts {:?}",
        gaps.get("/robot/leader/state")
    );
    assert_eq!(gaps.get("/robot/leader/state").copied().unwrap_or(0), lacking, "{gaps:?}");
    assert!(lacking >= 300, "a 5 s cut at 100 Hz lost only {lacking} states");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_link_cut_fifty_times_in_a_minute_crashes_nothing_and_grows_nothing() {
    let _turn = TURN.lock().await;
    let seed = 2016;
    let (mut fleet, observer) = {
        let mut fleet = Fleet::new("links-flapping", "preset:paper-fit", &["--level", "1"]);
        fleet.plant(&["--mode", "real-time", "--ticks", "0"]);
        let observer = Observer::join(&fleet).await;
        (fleet, observer)
    };
    let link = FaultLink::start(plant_address(&fleet), seed);
    fleet.leader(&[]);
    fleet.follower("f2", &[]);
    fleet.follower("f3", &[]);
    fleet.spawn_client("f1", "flotilla-follower", &link.endpoint(), &[], &["--id", "f1"]);
    observer.until_tick(&fleet, 500, Duration::from_secs(90)).await;
    let watched = ["plant", "f1"];
    let before: Vec<(u64, usize)> = watched.iter().map(|l| footprint(fleet.pid(l).unwrap())).collect();

    let plan = FaultPlan::flapping(
        seed,
        50,
        Duration::from_secs(60),
        Duration::from_millis(100),
        Duration::from_millis(500),
    );
    println!("flapping link: seed {seed}, 50 cuts over 60 s");
    link.play(plan);
    let deadline = Instant::now() + Duration::from_secs(70);
    while link.played().len() < 50 {
        assert!(Instant::now() < deadline, "the plan did not finish\n{}", fleet.logs());
        for label in ["plant", "leader", "f1", "f2", "f3"] {
            assert!(fleet.is_running(label), "{label} died while the link flapped\n{}", fleet.logs());
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let flapped_end = Instant::now();
    observer.until_formed_again(&fleet, "f1", flapped_end, Duration::from_secs(20), "the flapping").await;
    let after: Vec<(u64, usize)> = watched.iter().map(|l| footprint(fleet.pid(l).unwrap())).collect();
    let stats = link.stats();
    println!("flapping link: {stats:?}");
    for ((label, (rss0, fds0)), (rss1, fds1)) in watched.iter().zip(&before).zip(&after) {
        println!("flapping link: {label}: RSS {rss0} → {rss1} KiB, descriptors {fds0} → {fds1}");
        // Bounded: a leak of one buffer or socket per reconnection would show as 50 of them.
        assert!(*rss1 <= rss0 + rss0 / 2 + 16 * 1024, "{label}'s memory grew: {rss0} → {rss1} KiB");
        assert!(*fds1 <= fds0 + 8, "{label}'s descriptors grew: {fds0} → {fds1}");
    }
    assert!(stats.open <= 1, "{} connections still open through the link", stats.open);
    assert!(stats.closed_by_faults >= 10, "the cuts closed only {} connections", stats.closed_by_faults);
    let seen = observer.seen.lock().unwrap();
    for other in ["f2", "f3"] {
        assert!(seen.events_of(v1::FleetEventKind::RobotStopped, other).is_empty(), "{other} was held");
    }
}
