//! Formation switches that keep robots apart, end to end: the paper's fleet in lockstep,
//! switched through the `formation` queryable (square → line → column at 0.2 m, slots
//! jumping and followers keeping their names' places: the switches that cut across), with
//! the safety filter on and then off. On, the recording's closest pair stays ≥ `2r`
//! (`flotilla-analysis report`) and `control/status` says the same; off, the same switches
//! show the violations the filter prevents.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::process::Command;
use std::time::Duration;

use flotilla_e2e::fleet::{Finish, Fleet, client, get_text};
use flotilla_e2e::recording::mcap_files;
use flotilla_e2e::{binary, run_with_timeout};
use serde_json::Value;

const TICKS: u64 = 1000;

/// The `switches` preset without its schedule, slots jumping, followers as named, the
/// filter `filter`: written into `dir`.
fn scenario(dir: &std::path::Path, filter: &str) -> std::path::PathBuf {
    let text = flotilla_scenario::presets::text("switches").unwrap();
    let text = &text[..text.find("[[schedule]]").unwrap()];
    let text = text
        .replace("seconds = 2.0", "seconds = 0.0")
        .replace("assignment = \"optimal\"", "assignment = \"as-named\"")
        .replace("filter = \"on\"", &format!("filter = \"{filter}\""));
    assert!(text.contains(&format!("filter = \"{filter}\"")) && text.contains("seconds = 0.0"));
    let path = dir.join(format!("switches-{filter}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// Waits (up to 60 s) until the plant is at `tick` or later.
async fn reach(session: &zenoh::Session, status_key: &str, tick: u64) {
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let s: Value = serde_json::from_str(&get_text(session, status_key, None).await).unwrap();
        if s["tick"].as_u64().unwrap() >= tick {
            return;
        }
        assert!(std::time::Instant::now() < deadline, "the fleet never reached tick {tick}: {s}");
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

/// Runs the fleet with `filter`, switching at ticks 300 and 600; the report's safety
/// section of its recording and the plant's last status.
async fn switched(filter: &str) -> (Value, Value) {
    let work = tempfile::tempdir().unwrap();
    let file = scenario(work.path(), filter);
    let mut fleet = Fleet::new(&format!("switches-{filter}"), file.to_str().unwrap(), &["--level", "1"]);
    let records = fleet.dir().join("recordings");
    fleet.plant(&["--paused", "--ticks", &TICKS.to_string(), "--expect-recorders", "1"]);
    fleet.recorder(&["--out", records.to_str().unwrap()]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let session = client(&fleet).await;
    let keys = flotilla_fleet::FleetKeys::new(&fleet.name).unwrap();
    let status_key = format!("{}/control/status", keys.root());
    let finished = Finish::watch(&session, &keys).await;
    get_text(&session, &format!("{}/control/resume", keys.root()), None).await;
    for (tick, shape) in [(300, "line"), (600, "column")] {
        reach(&session, &status_key, tick).await;
        let reply =
            get_text(&session, &format!("{}?shape={shape};spacing=0.2", keys.formation()), None).await;
        assert!(reply.contains("\"epoch\""), "{shape}: {reply}");
    }
    finished.wait(&fleet, Duration::from_secs(180)).await;
    let status: Value = serde_json::from_str(&get_text(&session, &status_key, None).await).unwrap();
    assert!(
        fleet.wait("recorder", Duration::from_secs(60)),
        "the recorder did not finish:\n{}",
        fleet.logs()
    );
    let recording = mcap_files(&records).pop().unwrap();
    let out = run_with_timeout(
        Command::new(binary("flotilla-analysis")).args(["report", "--format", "json"]).arg(&recording),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "report: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    let safety = report["files"][0]["safety"].clone();
    assert!(safety.is_object(), "no safety section: {report}");
    (safety, status["separation"].clone())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn switches_through_the_queryable_keep_2r_with_the_filter_and_break_it_without() {
    let two_r = 2.0 * 0.05;
    let (on, on_status) = switched("on").await;
    assert_eq!(on["radius"], 0.05, "{on}");
    assert_eq!(on["violations"], 0, "the filter let a pair within 2r: {on}");
    assert!(on["min_distance"].as_f64().unwrap() >= two_r, "{on}");
    assert_eq!(on_status["violations"], 0, "{on_status}");
    // The plant's live figure and the recording's are the same measurement of the same states.
    assert_eq!(on_status["min_distance"], on["min_distance"], "status {on_status} vs report {on}");

    let (off, off_status) = switched("off").await;
    assert!(off["violations"].as_u64().unwrap() >= 1, "{off}");
    assert!(off["min_distance"].as_f64().unwrap() < two_r, "{off}");
    assert!(off["seconds_below"].as_f64().unwrap() > 0.0, "{off}");
    assert!(!off["pairs"].as_array().unwrap().is_empty(), "{off}");
    assert_eq!(off_status["violations"], off["violations"], "status {off_status} vs report {off}");
}
