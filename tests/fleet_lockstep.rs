//! The distributed fleet in lockstep equals the in-process simulation, bit for bit: the
//! plant, the leader and three EKF followers as separate processes over Zenoh on loopback,
//! every state and every error sample compared with `FleetSim` of the same scenario, seed,
//! method, noise level and run; and the same for a generated formation of 100 followers
//! (`preset:fleet-100`, a tree) hosted by three follower processes.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::time::Duration;

use flotilla_core::sim::Method;
use flotilla_e2e::fleet::{Finish, Fleet, client, get_text};
use flotilla_e2e::lockstep::{Expected, LiveSamples};
use flotilla_fleet::FleetKeys;

const TICKS: u64 = 300;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lockstep_run_equals_in_process_simulation() {
    let mut fleet =
        Fleet::new("lockstep", "preset:paper-fit", &["--method", "ekf", "--level", "1", "--run", "2"]);
    fleet.plant(&["--paused", "--ticks", &TICKS.to_string()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    equals_in_process(&mut fleet, "paper-fit", Method::Ekf, 1, 2, TICKS, &["f1", "f2", "f3"]).await;
}

/// The `switches` preset: the scenario's schedule of formation switches (planned: slots
/// matched and moved over 2 s) and every follower's command through the safety filter,
/// at the paper's larger noise level, through the line (5 s) and the column (10 s).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scheduled_run_with_the_safety_filter_equals_in_process_simulation() {
    const SWITCH_TICKS: u64 = 1300;
    let mut fleet = Fleet::new("lockstep-switches", "preset:switches", &["--level", "1", "--run", "1"]);
    fleet.plant(&["--paused", "--ticks", &SWITCH_TICKS.to_string()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    equals_in_process(
        &mut fleet,
        "switches",
        Method::StableTracking,
        1,
        1,
        SWITCH_TICKS,
        &["f1", "f2", "f3"],
    )
    .await;
    // Both switches took effect on their scheduled ticks, as formation epochs 1 and 2.
    let plant = fleet.log("plant");
    let changed = |epoch: u64, tick: u64| {
        plant.lines().any(|l| {
            l.contains("formation changed")
                && l.contains(&format!("epoch={epoch}"))
                && l.contains(&format!("tick={tick}"))
        })
    };
    assert!(changed(1, 500) && changed(2, 1000), "{plant}");
}

/// A hundred generated followers in a tree, in three processes of 34, 33 and 33.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_generated_fleet_of_100_in_three_processes_equals_in_process_simulation() {
    const LARGE_TICKS: u64 = 60;
    let mut fleet = Fleet::new("lockstep-100", "preset:fleet-100", &["--level", "1"]);
    fleet.plant(&["--paused", "--ticks", &LARGE_TICKS.to_string()]);
    fleet.leader(&[]);
    let ids: Vec<String> = (1..=100).map(|k| format!("f{k}")).collect();
    let labels = ["followers-1", "followers-2", "followers-3"];
    for (label, group) in labels.iter().zip([&ids[..34], &ids[34..67], &ids[67..]]) {
        let mut args = fleet.common(false);
        args.extend(["--id".to_owned(), group.join(",")]);
        fleet.spawn(label, "flotilla-follower", &args);
    }
    equals_in_process(&mut fleet, "fleet-100", Method::StableTracking, 1, 0, LARGE_TICKS, &labels).await;
}

/// Subscribes to every state and error sample, starts the clock, waits for the run's end
/// and compares everything with `FleetSim` of preset `preset`, bit for bit; `labels` are the
/// follower processes that must exit 0.
async fn equals_in_process(
    fleet: &mut Fleet,
    preset: &str,
    method: Method,
    level: usize,
    run: u64,
    ticks: u64,
    labels: &[&str],
) {
    let session = client(fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let scenario = flotilla_scenario::presets::load(preset).unwrap().unwrap();
    let robots: Vec<String> = scenario.formation().unwrap().robots().map(ToString::to_string).collect();
    let live = LiveSamples::subscribe(&session, &keys, robots.iter().map(String::as_str)).await;
    let finished = Finish::watch(&session, &keys).await;
    // A subscription reaches the follower processes through the plant, and a process that
    // publishes its first error samples before it has heard of it sends them to no one
    // (zenoh has no "wait until every publisher knows"): give it time to spread.
    tokio::time::sleep(Duration::from_millis(500)).await;

    // Subscribed: start the clock.
    let reply = get_text(&session, &format!("{}/control/resume", keys.root()), None).await;
    assert!(reply.contains("\"paused\":false"), "{reply}\n{}", fleet.logs());
    finished.wait(fleet, Duration::from_secs(180)).await;
    for label in ["plant", "leader"].iter().chain(labels) {
        assert!(fleet.wait(label, Duration::from_secs(20)), "{label} failed\n{}", fleet.logs());
    }
    Expected::simulate(preset, method, level, run, ticks).assert_equal(&live.samples.lock().unwrap());
}
