//! The live view as the Foxglove app sees it: a Python WebSocket client (`websockets`,
//! subprotocol `foxglove.sdk.v1`, nothing of Flotilla's) connects to `flotilla-live` beside
//! a running secured fleet, gets the channels with their schemas, subscribes to `/tf` and a
//! follower's error samples and decodes them from the advertised descriptors alone, changes
//! the formation through the `/formation/set` service (the fleet takes it, with the live
//! view's own identity), and gets the fleet's refusal of a bad change word for word. The
//! live channels are those of the recording of the same run.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::collections::BTreeSet;
use std::process::Command;
use std::time::Duration;

use flotilla_e2e::fleet::{Fleet, get_text, session_as};
use flotilla_e2e::{free_port, run_with_timeout, wait_until, workspace_root};
use serde_json::Value;

/// The channels the live view must show (and the recording hold).
const LIVE_CHANNELS: [&str; 7] =
    ["/tf", "/clock", "/scene", "/robot/f1/error", "/robot/f1/state", "/robot/f1/pose", "/robot/leader/cmd"];
/// Ticks the fleet runs at least before the recorder is stopped.
const RECORDED_TICKS: u64 = 300;

fn python(script: &str, args: &[String], timeout: Duration) -> std::process::Output {
    let path = workspace_root().join("tests/python").join(script);
    run_with_timeout(Command::new("python3").arg(path).args(args), timeout)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_client_sees_the_fleet_live_and_changes_its_formation() {
    let mut fleet = Fleet::secure("live", "preset:paper-fit", &[]);
    let records = fleet.dir().join("recordings");
    // Real time, long enough for the client to do everything while the fleet runs.
    fleet.plant(&["--mode", "real-time", "--ticks", "6000", "--expect-recorders", "1"]);
    fleet.recorder(&["--out", records.to_str().unwrap()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let port = free_port();
    let mut live_args =
        vec!["--fleet".to_owned(), fleet.name.clone(), "--connect".to_owned(), fleet.endpoint()];
    live_args.extend(fleet.security());
    live_args.extend(["--bind".to_owned(), format!("127.0.0.1:{port}")]);
    fleet.spawn("live", "flotilla-live", &live_args);
    wait_until(Duration::from_secs(60), "the live view to serve", || {
        fleet.log("live").contains("live view on ws://") || !fleet.is_running("live")
    });
    assert!(fleet.is_running("live"), "the live view ended:\n{}", fleet.logs());

    let url = format!("ws://127.0.0.1:{port}");
    // Every channel checked below, waited for: the live view advertises one at its first
    // message, and a fast client can be done with its calls before the first scene.
    let channels = LIVE_CHANNELS.join(",");
    let args =
        ["--url", &url, "--robot", "f1", "--shape", "column", "--spacing", "0.25", "--channels", &channels]
            .map(str::to_owned);
    let out = python("live_client.py", &args, Duration::from_secs(120));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "live_client.py failed: {}\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr),
        fleet.logs()
    );
    let report: Value = serde_json::from_str(stdout.trim()).unwrap();

    // The channels and schemas of a recording.
    let topics: BTreeSet<String> =
        report["topics"].as_array().unwrap().iter().map(|t| t.as_str().unwrap().to_owned()).collect();
    for topic in LIVE_CHANNELS {
        assert!(topics.contains(topic), "no {topic} among {topics:?}");
    }
    assert_eq!(report["schemas"]["/robot/f1/error"], "flotilla.v1.TrackingErrorSample");
    assert_eq!(report["schemas"]["/robot/f2/state"], "flotilla.v1.RobotState");
    assert_eq!(report["schemas"]["/tf"], "foxglove.FrameTransforms");
    assert_eq!(report["schemas"]["/scene"], "foxglove.SceneUpdate");
    let services: Vec<&str> =
        report["services"].as_array().unwrap().iter().map(|s| s.as_str().unwrap()).collect();
    assert_eq!(
        services,
        ["/fleet/resume", "/fleet/status", "/fleet/stop", "/formation/get", "/formation/set"]
    );
    let capabilities = report["capabilities"].to_string();
    assert!(capabilities.contains("services") && capabilities.contains("time"), "{capabilities}");

    // Samples decoded from the advertised descriptors: f1's, in order; every robot's frame.
    let errors = report["error_samples"].as_array().unwrap();
    assert!(errors.len() >= 5, "{errors:?}");
    assert!(errors.iter().all(|e| e["robot_id"] == "f1" && e["x_e"].is_f64()), "{errors:?}");
    let ticks: Vec<u64> = errors.iter().map(|e| e["tick"].as_u64().unwrap()).collect();
    assert!(ticks.windows(2).all(|w| w[0] < w[1]), "ticks out of order: {ticks:?}");
    assert_eq!(report["log_times_increase"], true);
    assert_eq!(report["tf_children"], serde_json::json!(["f1", "f2", "f3", "leader"]));

    // The change taken, the bad one refused by the plant in its own words, the read.
    let calls = &report["calls"];
    assert_eq!(calls["set"][0], "ok", "{calls}");
    assert_eq!(calls["set"][2], "json", "{calls}");
    let changed = |text: &Value| {
        let text = text.as_str().unwrap();
        text.contains("\"epoch\":1,") && text.contains("\"distance\":0.25,")
    };
    assert!(changed(&calls["set"][1]), "{calls}");
    assert_eq!(calls["refused"][0], "refused", "{calls}");
    assert!(calls["refused"][1].as_str().unwrap().contains("spacing"), "{calls}");
    assert_eq!(calls["get"][0], "ok", "{calls}");
    assert!(changed(&calls["get"][1]), "{calls}");
    assert_eq!(calls["unknown"][0], "refused", "{calls}");
    assert!(calls["unknown"][1].as_str().unwrap().contains("nobody"), "{calls}");
    assert_eq!(calls["malformed"][0], "refused", "{calls}");
    assert!(
        calls["malformed"][1].as_str().unwrap().contains("/formation/set: the request is not"),
        "{calls}"
    );

    // The fleet itself, asked over Zenoh by the operator: the shape the live view set.
    let session = session_as(&fleet, fleet.pki().unwrap(), "operator/operator").await;
    let keys = flotilla_fleet::FleetKeys::new(&fleet.name).unwrap();
    let formation = get_text(&session, &keys.formation(), None).await;
    assert!(changed(&Value::String(formation.clone())), "{formation}");
    assert!(fleet.log("live").contains("service call"), "{}", fleet.log("live"));

    // Enough of the run on record for the one-ulp change below (f1's 50th state): on a fast
    // machine the client is done within half a second of the first tick.
    let status = format!("{}/control/status", keys.root());
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let now: Value = serde_json::from_str(&get_text(&session, &status, None).await).unwrap();
        if now["tick"].as_u64().unwrap_or(0) >= RECORDED_TICKS {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "the fleet did not reach tick {RECORDED_TICKS}: {now}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // The recording of this run has every channel the live view showed.
    drop(session);
    fleet.terminate("recorder");
    assert!(
        fleet.wait("recorder", Duration::from_secs(60)),
        "the recorder did not finish:\n{}",
        fleet.logs()
    );
    let file = std::fs::read_dir(&records).unwrap().next().unwrap().unwrap().path();
    let read = python("read_mcap.py", &[file.display().to_string()], Duration::from_secs(120));
    assert!(read.status.success(), "{}", String::from_utf8_lossy(&read.stderr));
    let recorded: Value = serde_json::from_slice(&read.stdout).unwrap();
    let recorded: BTreeSet<String> = recorded["messages"].as_object().unwrap().keys().cloned().collect();
    // The real-time recording (with the live view's formation change in it) replays per
    // component: every plant step and every controller tick, bit for bit.
    let replayed = run_with_timeout(
        Command::new(flotilla_e2e::binary("flotilla")).arg("replay").arg(&file),
        Duration::from_secs(60),
    );
    let said =
        format!("{}{}", String::from_utf8_lossy(&replayed.stdout), String::from_utf8_lossy(&replayed.stderr));
    assert_eq!(replayed.status.code(), Some(0), "{said}");
    assert!(said.starts_with("identical: ") && said.contains("per component"), "{said}");
    // One pose (f1's 50th state in the file: how long the run lasted is timing's) moved by
    // one unit in the last place: the plant step to it is named.
    let altered = fleet.dir().join("altered.mcap");
    let (mut seen, mut moved) = (0, None);
    flotilla_e2e::recording::rewrite(&file, &altered, |state| {
        if state.robot_id != "f1" {
            return;
        }
        seen += 1;
        if seen == 50
            && let Some(pose) = state.pose.as_mut()
        {
            let bumped = f64::from_bits(pose.y.to_bits() + 1);
            moved = Some((state.tick, bumped));
            pose.y = bumped;
        }
    });
    let (tick, now) = moved.unwrap();
    let replayed = run_with_timeout(
        Command::new(flotilla_e2e::binary("flotilla")).arg("replay").arg(&altered),
        Duration::from_secs(60),
    );
    let said = String::from_utf8_lossy(&replayed.stdout);
    assert_eq!(replayed.status.code(), Some(1), "{said}");
    assert!(
        said.starts_with(&format!(
            "diverged: /robot/f1/state at tick {tick}, pose.y: recorded {now:?}, re-simulated "
        )),
        "{said}"
    );
    let missing: Vec<_> = topics.difference(&recorded).collect();
    assert!(missing.is_empty(), "live topics not in the recording: {missing:?} (recorded {recorded:?})");
}
