//! Formation changes from a stock Zenoh client: the Python `eclipse-zenoh` package, with
//! nothing of Flotilla's installed, reads the formation of a running lockstep fleet,
//! sends bad requests (each refused with a message, the formation unchanged), changes one
//! follower and then the whole shape; the followers converge to the new shape, and the
//! run's recording, two formation changes and all, replays identically (`flotilla replay`).

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::collections::BTreeMap;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use flotilla_core::control::ErrorPosture;
use flotilla_core::sim::RobotState;
use flotilla_e2e::fleet::{Finish, Fleet, client, get_text};
use flotilla_e2e::{run_with_timeout, workspace_root};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::wire::decode_sample;
use flotilla_proto::{Stamped, TrackingError, v1};

const TICKS: u64 = 4000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_client_changes_the_formation_and_followers_converge() {
    let scenario = workspace_root().join("tests/scenarios/formation-change.toml");
    let mut fleet = Fleet::new("formation", scenario.to_str().unwrap(), &[]);
    fleet.plant(&["--paused", "--ticks", &TICKS.to_string(), "--expect-recorders", "1"]);
    let records = fleet.dir().join("recordings");
    fleet.recorder(&["--out", records.to_str().unwrap()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();

    let errors: Arc<Mutex<BTreeMap<(u64, String), ErrorPosture>>> = Arc::default();
    let last_states: Arc<Mutex<BTreeMap<String, RobotState>>> = Arc::default();
    let e = Arc::clone(&errors);
    let bad: Arc<Mutex<Vec<String>>> = Arc::default();
    let b = Arc::clone(&bad);
    let _errors = session
        .declare_subscriber(keys.every_robot("error"))
        .callback(move |sample| {
            match decode_sample::<v1::TrackingErrorSample>(&sample)
                .map_err(|e| e.to_string())
                .and_then(|m| Stamped::<TrackingError>::try_from(m).map_err(|e| e.to_string()))
            {
                Ok(st) => {
                    e.lock().unwrap().insert((st.stamp.tick, st.stamp.robot_id.to_string()), st.value.error);
                }
                Err(err) => b.lock().unwrap().push(format!("{}: {err}", sample.key_expr())),
            }
        })
        .await
        .unwrap();
    let s = Arc::clone(&last_states);
    let _states = session
        .declare_subscriber(keys.every_robot("state"))
        .callback(move |sample| {
            let st =
                Stamped::<RobotState>::try_from(decode_sample::<v1::RobotState>(&sample).unwrap()).unwrap();
            s.lock().unwrap().insert(st.stamp.robot_id.to_string(), st.value);
        })
        .await
        .unwrap();
    let finished = Finish::watch(&session, &keys).await;
    get_text(&session, &format!("{}/control/resume", keys.root()), None).await;

    // Let the square form, then hand over to the Python client.
    for _ in 0..600 {
        let status: serde_json::Value =
            serde_json::from_str(&get_text(&session, &format!("{}/control/status", keys.root()), None).await)
                .unwrap();
        if status["tick"].as_u64().unwrap() >= 500 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let script = workspace_root().join("tests/python/formation_client.py");
    let endpoint = fleet.endpoint();
    let name = fleet.name.clone();
    let out = tokio::task::spawn_blocking(move || {
        run_with_timeout(
            Command::new("python3").arg(script).arg(endpoint).arg(name),
            Duration::from_secs(180),
        )
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "python client failed:\n{stdout}\n{stderr}\n{}", fleet.logs());
    let report: serde_json::Value = serde_json::from_str(stdout.trim().lines().last().unwrap()).unwrap();
    let effective = report["effective_tick"].as_u64().unwrap();
    assert!(effective > 500 && effective < TICKS - 1500, "change at tick {effective}");

    finished.wait(&fleet, Duration::from_secs(180)).await;
    assert!(bad.lock().unwrap().is_empty(), "undecodable error samples: {:?}", bad.lock().unwrap());
    let errors = errors.lock().unwrap();
    // Before the change the square had formed; at the change the new waypoints are far.
    let at = |tick: u64, id: &str| errors[&(tick, id.to_owned())];
    let norm = |e: ErrorPosture| e.x.hypot(e.y);
    assert!(norm(at(effective - 1, "f3")) < 0.02, "square formed: {:?}", at(effective - 1, "f3"));
    assert!(norm(at(effective, "f3")) > 0.3, "new shape applied at {effective}: {:?}", at(effective, "f3"));
    let jump = |a: ErrorPosture, b: ErrorPosture| (a.x - b.x).hypot(a.y - b.y);
    for id in ["f1", "f2", "f3"] {
        // The change applies to every follower on the same tick: the error jumps by the
        // waypoint's displacement exactly there, and moves smoothly the tick before.
        assert!(jump(at(effective, id), at(effective - 1, id)) > 0.1, "{id} switched at {effective}");
        assert!(jump(at(effective - 1, id), at(effective - 2, id)) < 0.01, "{id} did not switch early");
        let last = at(TICKS - 1, id);
        assert!(norm(last) < 0.01, "{id} converged: {last:?}");
    }
    // The recording of the run, with its two changes, replays identically from the file.
    assert!(
        fleet.wait("recorder", Duration::from_secs(60)),
        "the recorder did not finish:\n{}",
        fleet.logs()
    );
    let file = flotilla_e2e::recording::mcap_files(&records).pop().unwrap();
    let replay = run_with_timeout(
        Command::new(flotilla_e2e::binary("flotilla")).arg("replay").arg(&file),
        Duration::from_secs(120),
    );
    let said =
        format!("{}{}", String::from_utf8_lossy(&replay.stdout), String::from_utf8_lossy(&replay.stderr));
    assert_eq!(replay.status.code(), Some(0), "{said}");
    let samples = 4 * (TICKS + 1) + 3 * TICKS;
    assert!(said.starts_with(&format!("identical: {samples} samples")), "{said}");
    // The robots stand in a line abreast 0.3 m apart: f1 right, f2 left, f3 further right.
    let states = last_states.lock().unwrap();
    let leader = states["leader"].pose;
    let (s, c) = leader.theta.sin_cos();
    for (id, left) in [("f1", -0.3), ("f2", 0.3), ("f3", -0.6)] {
        let p = states[id].pose;
        let (dx, dy) = (p.x - leader.x, p.y - leader.y);
        let (ahead, lateral) = (c * dx + s * dy, -s * dx + c * dy);
        assert!(ahead.abs() < 0.02 && (lateral - left).abs() < 0.02, "{id} at ({ahead:.3}, {lateral:.3})");
    }
}

/// Two changes applied before the same tick are told apart: each event carries the epoch
/// its own change made, not the later one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_changes_before_one_tick_carry_their_own_epochs() {
    let mut fleet = Fleet::new("epochs", "preset:paper-fit", &[]);
    fleet.plant(&["--paused", "--ticks", "20"]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let events: Arc<Mutex<Vec<v1::FleetEvent>>> = Arc::default();
    let e = Arc::clone(&events);
    let _events = session
        .declare_subscriber(keys.events())
        .callback(move |sample| {
            if let Ok(event) = decode_sample::<v1::FleetEvent>(&sample) {
                e.lock().unwrap().push(event);
            }
        })
        .await
        .unwrap();
    for shape in ["line", "wedge"] {
        let reply =
            get_text(&session, &format!("{}?shape={shape};spacing=0.4", keys.formation()), None).await;
        assert!(reply.contains("epoch"), "{reply}");
    }
    get_text(&session, &format!("{}/control/resume", keys.root()), None).await;
    let changed = |events: &[v1::FleetEvent]| {
        events
            .iter()
            .filter(|e| e.kind == v1::FleetEventKind::FormationChanged as i32)
            .map(|e| (e.tick, e.formation_epoch))
            .collect::<Vec<_>>()
    };
    for _ in 0..200 {
        if changed(&events.lock().unwrap()).len() >= 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let changed = changed(&events.lock().unwrap());
    assert_eq!(changed.len(), 2, "{changed:?}\n{}", fleet.logs());
    assert_eq!(changed[0].0, changed[1].0, "both applied before the same tick: {changed:?}");
    assert_eq!([changed[0].1, changed[1].1], [1, 2], "{changed:?}");
}
