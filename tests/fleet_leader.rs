//! The leader's other sources: a path of waypoints from a file (pure pursuit on its own
//! state, stopping at the end, the followers in formation behind it), and teleop (an
//! operator's velocity put on its key with `flotilla teleop`).

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::collections::BTreeMap;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use flotilla_core::sim::RobotState;
use flotilla_e2e::fleet::{Finish, Fleet, client, get_text};
use flotilla_e2e::{binary, run_with_timeout, workspace_root};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::wire::decode_sample;
use flotilla_proto::{Stamped, v1};

type Latest = Arc<Mutex<BTreeMap<String, (u64, RobotState)>>>;

async fn watch_states(session: &zenoh::Session, keys: &FleetKeys) -> (Latest, zenoh::pubsub::Subscriber<()>) {
    let latest: Latest = Arc::default();
    let l = Arc::clone(&latest);
    let sub = session
        .declare_subscriber(keys.every_robot("state"))
        .callback(move |sample| {
            let st =
                Stamped::<RobotState>::try_from(decode_sample::<v1::RobotState>(&sample).unwrap()).unwrap();
            l.lock().unwrap().insert(st.stamp.robot_id.to_string(), (st.stamp.tick, st.value));
        })
        .await
        .unwrap();
    (latest, sub)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leader_follows_a_path_and_stops_at_its_end() {
    let scenario = workspace_root().join("tests/scenarios/formation-change.toml");
    let mut fleet = Fleet::new("path", scenario.to_str().unwrap(), &[]);
    let path = fleet.dir().join("path.csv");
    std::fs::write(&path, "x,y\n1.5,0\n1.5,1.5 # a left turn\n").unwrap();
    fleet.plant(&["--paused", "--ticks", "2500"]);
    fleet.leader(&["--source", "path", "--path", path.to_str().unwrap()]);
    fleet.followers(&[]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let (latest, _sub) = watch_states(&session, &keys).await;
    let finished = Finish::watch(&session, &keys).await;
    get_text(&session, &format!("{}/control/resume", keys.root()), None).await;
    finished.wait(&fleet, Duration::from_secs(180)).await;
    let latest = latest.lock().unwrap();
    let (tick, leader) = latest["leader"];
    assert_eq!(tick, 2500);
    assert!((leader.pose.x - 1.5).hypot(leader.pose.y - 1.5) < 0.15, "leader at the end: {leader:?}");
    assert!(leader.velocity.v.abs() < 0.01, "leader stopped: {leader:?}");
    // The followers stopped with it, near their corners of the square. Not exactly there:
    // once the leader stands still (v_w = 0) the law has no lateral authority left
    // (the paper's §5), so a follower keeps whatever sideways offset it had when it stopped.
    for id in ["f1", "f2"] {
        let d = latest[id].1.pose.distance_to(&leader.pose);
        assert!((d - 0.2).abs() < 0.1, "{id} {d:.3} m from the leader");
        assert!(latest[id].1.velocity.v.abs() < 0.02, "{id} stopped too: {:?}", latest[id].1);
    }
    let bad = run_with_timeout(
        Command::new(binary("flotilla-leader")).args([
            "--scenario",
            "preset:paper-fit",
            "--source",
            "path",
            "--path",
            "/nonexistent.csv",
            "--insecure",
        ]),
        Duration::from_secs(30),
    );
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--path /nonexistent.csv"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leader_obeys_teleop() {
    let scenario = workspace_root().join("tests/scenarios/formation-change.toml");
    let mut fleet = Fleet::new("teleop", scenario.to_str().unwrap(), &[]);
    fleet.plant(&["--ticks", "0"]);
    fleet.leader(&["--source", "teleop"]);
    fleet.followers(&[]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let (latest, _sub) = watch_states(&session, &keys).await;
    let speed = |latest: &Latest| latest.lock().unwrap().get("leader").map(|(_, s)| s.velocity.v);
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert!(speed(&latest).unwrap().abs() < 0.01, "no command yet: stands still");
    let endpoint = fleet.endpoint();
    let name = fleet.name.clone();
    let out = tokio::task::spawn_blocking(move || {
        run_with_timeout(
            Command::new(binary("flotilla")).args([
                "teleop",
                "--v",
                "0.2",
                "--omega",
                "0.1",
                "--fleet",
                &name,
                "--connect",
                &endpoint,
                "--insecure",
            ]),
            Duration::from_secs(60),
        )
    })
    .await
    .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for _ in 0..200 {
        if speed(&latest).is_some_and(|v| (v - 0.2).abs() < 0.01) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("leader never took the teleop velocity: {:?}\n{}", speed(&latest), fleet.logs());
}
