//! Presence and faults, with real processes killed by SIGKILL: a follower that dies has
//! its robot stopped by the plant and rejoins when restarted; when the fleet leader dies
//! the followers brake to a stop and hold, and resume when it returns. Lockstep, so every
//! assertion is exact about what the plant did. And, in real time, a follower left with no
//! link at all replaces its session and controls again.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use flotilla_core::sim::RobotState;
use flotilla_e2e::fleet::{Fleet, client, get_text};
use flotilla_e2e::workspace_root;
use flotilla_fleet::FleetKeys;
use flotilla_fleet::wire::decode_sample;
use flotilla_proto::{Stamped, v1};

type States = Arc<Mutex<BTreeMap<(u64, String), RobotState>>>;

async fn status(session: &zenoh::Session, keys: &FleetKeys) -> serde_json::Value {
    serde_json::from_str(&get_text(session, &format!("{}/control/status", keys.root()), None).await).unwrap()
}

/// Waits until the plant's status satisfies `condition`; returns that status.
async fn wait_status(
    session: &zenoh::Session,
    keys: &FleetKeys,
    fleet: &Fleet,
    what: &str,
    condition: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    for _ in 0..1200 {
        let s = status(session, keys).await;
        if condition(&s) {
            return s;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("timed out waiting for {what}\n{}", fleet.logs());
}

fn alive(s: &serde_json::Value, who: &str) -> bool {
    s["alive"].as_array().unwrap().iter().any(|a| a == who)
}

fn stopped(s: &serde_json::Value, who: &str) -> bool {
    s["stopped"].as_array().unwrap().iter().any(|a| a == who)
}

fn tick(s: &serde_json::Value) -> u64 {
    s["tick"].as_u64().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn followers_and_leader_die_and_return() {
    let scenario = workspace_root().join("tests/scenarios/formation-change.toml");
    let mut fleet = Fleet::new("faults", scenario.to_str().unwrap(), &[]);
    fleet.plant(&["--ticks", "0"]);
    fleet.leader(&[]);
    fleet.followers(&["--brake-time", "0.5"]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let states: States = Arc::default();
    let s = Arc::clone(&states);
    let _sub = session
        .declare_subscriber(keys.every_robot("state"))
        .callback(move |sample| {
            let st =
                Stamped::<RobotState>::try_from(decode_sample::<v1::RobotState>(&sample).unwrap()).unwrap();
            s.lock().unwrap().insert((st.stamp.tick, st.stamp.robot_id.to_string()), st.value);
        })
        .await
        .unwrap();
    let state_at = |k: u64, id: &str| states.lock().unwrap().get(&(k, id.to_owned())).copied();

    wait_status(&session, &keys, &fleet, "tick 300", |s| tick(s) >= 300).await;

    // A follower dies: the plant stops waiting for it and holds its robot still.
    fleet.kill("f2");
    let s =
        wait_status(&session, &keys, &fleet, "f2 stopped", |s| stopped(s, "f2") && !alive(s, "follower/f2"))
            .await;
    let gone_at = tick(&s);
    let later =
        wait_status(&session, &keys, &fleet, "the fleet going on", |s| tick(s) >= gone_at + 200).await;
    let (a, b) = (state_at(gone_at + 10, "f2").unwrap(), state_at(tick(&later) - 5, "f2").unwrap());
    // Only input noise (σ 0.001) moves a stopped robot.
    assert!(a.pose.distance_to(&b.pose) < 0.02, "f2 should stand still: {a:?} -> {b:?}");
    let (a, b) = (state_at(gone_at + 10, "f1").unwrap(), state_at(tick(&later) - 5, "f1").unwrap());
    assert!(a.pose.distance_to(&b.pose) > 0.2, "f1 drives on: {a:?} -> {b:?}");

    // It comes back and rejoins the running fleet, catching up with its waypoint.
    fleet.follower("f2", &["--brake-time", "0.5"]);
    let back =
        wait_status(&session, &keys, &fleet, "f2 back", |s| alive(s, "follower/f2") && !stopped(s, "f2"))
            .await;
    wait_status(&session, &keys, &fleet, "f2 catching up", |s| tick(s) >= tick(&back) + 2500).await;
    let (f2, leader) =
        (state_at(tick(&back) + 2400, "f2").unwrap(), state_at(tick(&back) + 2400, "leader").unwrap());
    let d = f2.pose.distance_to(&leader.pose);
    assert!((d - 0.2).abs() < 0.03, "f2 back in the square, {d:.3} m from the leader");

    // The leader dies: its robot stops, and the followers brake to a stop and hold.
    fleet.kill("leader");
    let s = wait_status(&session, &keys, &fleet, "leader stopped", |s| stopped(s, "leader")).await;
    let held = wait_status(&session, &keys, &fleet, "followers braked", |x| tick(x) >= tick(&s) + 300).await;
    for id in ["f1", "f2", "f3"] {
        let st = state_at(tick(&held) - 5, id).unwrap();
        assert!(st.velocity.v.abs() < 0.01, "{id} stopped: {st:?}");
    }
    // It returns: the followers resume.
    fleet.leader(&[]);
    let back = wait_status(&session, &keys, &fleet, "leader back", |s| {
        alive(s, "leader/leader") && !stopped(s, "leader")
    })
    .await;
    wait_status(&session, &keys, &fleet, "moving again", |s| tick(s) >= tick(&back) + 300).await;
    for id in ["leader", "f1", "f2", "f3"] {
        let st = state_at(tick(&back) + 250, id).unwrap();
        assert!(st.velocity.v > 0.2, "{id} moving again: {st:?}");
    }
}

/// A controller left with no link to any peer opens a new session by itself and controls
/// its robot again (`flotilla_fleet::reconnect`). Here its peers, the plant and the leader,
/// are killed and started again once it has. Zenoh does not always dial again after such a
/// loss (a link the follower did not open through `--connect` is never redialled). The
/// follower must replace its session after 10 s alone and then control its robot at the
/// new plant.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_follower_left_without_links_opens_a_new_session() {
    let scenario = workspace_root().join("tests/scenarios/formation-change.toml");
    let mut fleet = Fleet::new("alone", scenario.to_str().unwrap(), &[]);
    let plant_args = ["--mode", "real-time", "--ticks", "0", "--no-wait"];
    fleet.plant(&plant_args);
    fleet.leader(&[]);
    fleet.follower("f1", &[]);
    let keys = FleetKeys::new(&fleet.name).unwrap();
    {
        let session = client(&fleet).await;
        wait_status(&session, &keys, &fleet, "f1 live", |s| alive(s, "follower/f1") && tick(s) >= 100).await;
        // The test's own session is a peer too: closed, so that f1 is left alone below.
        session.close().await.unwrap();
    }
    fleet.kill("leader");
    fleet.kill("plant");
    let deadline = std::time::Instant::now() + Duration::from_secs(40);
    while !fleet.log("f1").contains("opening a new session") {
        assert!(std::time::Instant::now() < deadline, "f1 never replaced its lone session\n{}", fleet.logs());
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert!(fleet.is_running("f1"), "f1 exited instead\n{}", fleet.logs());
    fleet.plant(&plant_args);
    fleet.leader(&[]);
    let session = client(&fleet).await;
    let back = wait_status(&session, &keys, &fleet, "f1 live at the new plant", |s| {
        alive(s, "follower/f1") && !stopped(s, "f1") && tick(s) >= 100
    })
    .await;
    assert!(fleet.is_running("f1"), "{}", fleet.logs());
    let log = fleet.log("f1");
    assert_eq!(log.matches("opening a new session").count(), 1, "one replacement: {back}\n{log}");
}
