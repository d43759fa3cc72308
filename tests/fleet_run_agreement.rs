//! Peers agree on the run, or refuse. The plant says what run it plays on
//! `flotilla/<fleet>/run` (JSON); a recorder given no run flags records that run (its file
//! named, and its metadata saying, the fleet's method), and the live analysis labels its
//! answers with it. A recorder whose `--method` or `--scenario` disagrees with the fleet's
//! is refused with exit status 2 before it joins, saying which flag and both values, and
//! the fleet goes on untouched; one that finds no plant (or only forged answers) gives up
//! after its timeout, naming the fleet. A stand-in for the plant (a benchmark playing the
//! fleet) answers `run` with `run_info::declare_queryable` and is joined like a plant.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::process::{Command, Output};
use std::time::{Duration, Instant};

use flotilla_e2e::fleet::{Fleet, client, get_text};
use flotilla_e2e::recording::{mcap_files, read_mcap};
use flotilla_e2e::{binary, free_port, run_with_timeout, workspace_root};
use flotilla_fleet::FleetKeys;

const TICKS: u64 = 300;

/// `flotilla-recorder record` of `fleet`, connected to its plant, with only `extra` as
/// run flags (none of the fleet's).
fn recorder_args(fleet: &Fleet, out: &std::path::Path, extra: &[&str]) -> Vec<String> {
    let mut args = vec![
        "record".to_owned(),
        "--fleet".to_owned(),
        fleet.name.clone(),
        "--connect".to_owned(),
        fleet.endpoint(),
        "--out".to_owned(),
        out.display().to_string(),
    ];
    args.extend(fleet.security());
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    args
}

/// Runs a recorder to its end (at most `timeout`); its output, and how long it took.
fn run_recorder(args: &[String], env: &[(&str, &str)], timeout: Duration) -> (Output, Duration) {
    let mut command = Command::new(binary("flotilla-recorder"));
    command.args(args).env("RUST_LOG", "info,zenoh=warn");
    for (k, v) in env {
        command.env(k, v);
    }
    let started = Instant::now();
    let out = run_with_timeout(&mut command, timeout);
    (out, started.elapsed())
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

async fn status(session: &zenoh::Session, keys: &FleetKeys) -> serde_json::Value {
    serde_json::from_str(&get_text(session, &format!("{}/control/status", keys.root()), None).await).unwrap()
}

fn alive(status: &serde_json::Value) -> Vec<String> {
    status["alive"].as_array().unwrap().iter().filter_map(|a| a.as_str().map(str::to_owned)).collect()
}

/// The refusal tests' fleet: EKF, lockstep, unbounded, running with its controllers.
async fn running_ekf_fleet(name: &str, scenario: &str) -> (Fleet, zenoh::Session, FleetKeys) {
    let mut fleet = Fleet::new(name, scenario, &["--method", "ekf"]);
    fleet.plant(&["--ticks", "0"]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let started = Instant::now();
    while status(&session, &keys).await["tick"].as_u64().unwrap_or(0) < 10 {
        assert!(started.elapsed() < Duration::from_secs(60), "the fleet did not start\n{}", fleet.logs());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    (fleet, session, keys)
}

/// The fleet still runs, lockstep at speed (no recorder to wait for), and no recorder joined.
async fn assert_unaffected(fleet: &mut Fleet, session: &zenoh::Session, keys: &FleetKeys) {
    let before = status(session, keys).await["tick"].as_u64().unwrap();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let s = status(session, keys).await;
    let after = s["tick"].as_u64().unwrap();
    // One tick a second would be a fleet waiting for a recorder; a free one runs far faster.
    assert!(after >= before + 10, "the fleet slowed: tick {before} -> {after}\n{}", fleet.logs());
    assert!(!alive(&s).iter().any(|a| a.starts_with("recorder/")), "a recorder joined: {s}");
    assert!(fleet.is_running("plant"), "{}", fleet.logs());
    let plant = fleet.log("plant");
    let joined = plant.lines().find(|l| l.contains("peer alive") && l.contains("recorder"));
    assert!(joined.is_none(), "the plant saw a recorder: {joined:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_without_run_flags_records_the_fleets_run() {
    let mut fleet =
        Fleet::new("agree", "preset:paper-fit", &["--method", "ekf", "--level", "1", "--run", "2"]);
    let out = fleet.dir().join("recordings");
    let started = Instant::now();
    fleet.plant(&["--ticks", &TICKS.to_string(), "--expect-recorders", "1"]);
    let args = recorder_args(&fleet, &out, &["--run-start-ns", "1700000000000000000"]);
    fleet.spawn("recorder", "flotilla-recorder", &args);
    fleet.leader(&[]);
    fleet.followers(&[]);
    fleet.analysis();

    // A stock client reads the run: JSON.
    let session = client(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let run: serde_json::Value =
        serde_json::from_str(&get_text(&session, &keys.run(), None).await).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(run["fleet"], fleet.name.as_str(), "{run}");
    assert_eq!(run["scenario"], "paper-fit");
    assert_eq!(run["scenario_source"], "preset:paper-fit");
    assert_eq!(run["method"], "ekf");
    assert_eq!(run["level"], 1);
    assert_eq!(run["run"], 2);
    assert_eq!(run["mode"], "lockstep");
    assert_eq!(run["total_ticks"], TICKS);
    assert_eq!(run["dt"], 0.01);
    assert_eq!(run["seed"], 2010);
    let toml = std::fs::read_to_string(workspace_root().join("scenarios/paper-fit.toml")).unwrap();
    assert_eq!(run["scenario_toml"], toml.as_str());
    assert_eq!(run["scenario_sha256"].as_str().unwrap().len(), 64);
    let refused = get_text(&session, &format!("{}?x=1", keys.run()), None).await;
    assert!(refused.starts_with("ERR: run takes no parameters"), "{refused}");

    // The live analysis labels its answers with the run played.
    let live_key = format!("{}/analysis/rms", keys.root());
    let live: serde_json::Value = serde_json::from_str(&get_text(&session, &live_key, None).await).unwrap();
    assert_eq!(live["run"]["method"], "ekf", "{live}");
    assert_eq!(live["run"]["level"], 1);
    assert_eq!(live["run"]["run"], 2);
    assert_eq!(live["run"]["scenario"], "paper-fit");
    assert!(live["run"]["sigma_v"].as_f64().is_some(), "{live}");

    // Lockstep at full speed: the recorder acknowledges every tick (estimates included).
    assert!(fleet.wait("plant", Duration::from_secs(120)), "plant failed\n{}", fleet.logs());
    let took = started.elapsed();
    assert!(fleet.wait("recorder", Duration::from_secs(30)), "recorder failed\n{}", fleet.logs());
    // A recorder waiting for estimates that never come costs ~2 s a tick: 600 s here.
    assert!(took < Duration::from_secs(90), "the run took {took:?}\n{}", fleet.logs());
    let plant = fleet.log("plant");
    assert!(!plant.contains("peer-silent"), "the plant passed a peer over\n{plant}");
    eprintln!("{TICKS} ticks recorded in {took:?}");

    let files = mcap_files(&out);
    assert_eq!(files.len(), 1, "{files:?}");
    let name = files[0].file_name().unwrap().to_string_lossy().into_owned();
    assert!(name.starts_with(&format!("{}-paper-fit-ekf-level1-run2-", fleet.name)), "file named {name}");
    let report = read_mcap(&files[0]).unwrap_or_else(|e| panic!("reader failed: {e}\n{}", fleet.logs()));
    let meta = &report["metadata"]["flotilla.run"];
    assert_eq!(meta["method"], "ekf", "{meta}");
    assert_eq!(meta["controller"], "ekf");
    assert_eq!(meta["noise_level"], "1");
    assert_eq!(meta["run"], "2");
    assert_eq!(meta["scenario"], "paper-fit");
    assert_eq!(meta["clock_mode"], "lockstep");
    assert_eq!(meta["total_ticks"], TICKS.to_string());
    assert_eq!(meta["scenario_sha256"], run["scenario_sha256"]);
    let scenario = flotilla_scenario::presets::load("paper-fit").unwrap().unwrap();
    let sigma = scenario.noise.levels.get_ref()[1].sigma_v.get();
    assert_eq!(meta["sigma_v"], sigma.to_string());
    assert!(report["attachments"].as_array().unwrap().iter().any(|a| a == "paper-fit.toml"), "{report}");
    let count = |topic: &str| report["messages"][topic].as_u64().unwrap_or(0);
    for id in ["f1", "f2", "f3"] {
        assert_eq!(count(&format!("/robot/{id}/error")), TICKS, "{id} errors: {report}");
        assert_eq!(count(&format!("/robot/{id}/estimate")), TICKS, "{id} estimates: {report}");
    }
    assert_eq!(count("/clock"), TICKS + 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_whose_method_disagrees_is_refused_and_the_fleet_goes_on() {
    let (mut fleet, session, keys) = running_ekf_fleet("wrong-method", "preset:paper-fit").await;
    let out = fleet.dir().join("recordings");
    let args =
        recorder_args(&fleet, &out, &["--scenario", "preset:paper-fit", "--method", "stable-tracking"]);
    let (output, took) = run_recorder(&args, &[], Duration::from_secs(60));
    let said = text(&output);
    assert_eq!(output.status.code(), Some(2), "{said}");
    assert!(took < Duration::from_secs(15), "took {took:?}\n{said}");
    let expected = format!(
        "the fleet `{}` runs method ekf, not stable-tracking (--method); drop the flag or give --method ekf",
        fleet.name
    );
    assert!(said.contains(&expected), "{said}");
    assert!(mcap_files(&out).is_empty(), "a refused recorder wrote a file");
    eprintln!("refused in {took:?}");

    // The same from the environment names the variable; a level that disagrees too.
    let args = recorder_args(&fleet, &out, &["--level", "1"]);
    let (output, took) =
        run_recorder(&args, &[("FLOTILLA_METHOD", "stable-tracking")], Duration::from_secs(60));
    let said = text(&output);
    assert_eq!(output.status.code(), Some(2), "{said}");
    assert!(took < Duration::from_secs(15), "took {took:?}\n{said}");
    assert!(said.contains("runs method ekf, not stable-tracking (FLOTILLA_METHOD)"), "{said}");
    assert!(said.contains("runs noise level 0, not 1 (--level); drop the flag or give --level 0"), "{said}");

    assert_unaffected(&mut fleet, &session, &keys).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorder_given_another_scenario_is_refused_and_a_copy_of_the_fleets_is_not() {
    let (mut fleet, session, keys) = running_ekf_fleet("wrong-scenario", "preset:paper-fit").await;
    let out = fleet.dir().join("recordings");
    let other = workspace_root().join("tests/scenarios/formation-change.toml");
    let other = other.display().to_string();
    let args = recorder_args(&fleet, &out, &["--scenario", &other]);
    let (output, took) = run_recorder(&args, &[], Duration::from_secs(60));
    let said = text(&output);
    assert_eq!(output.status.code(), Some(2), "{said}");
    assert!(took < Duration::from_secs(15), "took {took:?}\n{said}");
    assert!(
        said.contains(&format!("the fleet `{}` runs scenario `paper-fit`", fleet.name))
            && said.contains(&format!("not `formation-change` from {other} (--scenario")),
        "{said}"
    );
    assert!(said.contains("drop the flag or give the fleet's scenario"), "{said}");
    assert_unaffected(&mut fleet, &session, &keys).await;

    // The preset's file on disk is the same scenario as `preset:paper-fit`: it joins.
    let copy = workspace_root().join("scenarios/paper-fit.toml");
    let args = recorder_args(&fleet, &out, &["--scenario", copy.to_str().unwrap(), "--method", "ekf"]);
    fleet.spawn("recorder", "flotilla-recorder", &args);
    wait_for_recorder(&mut fleet, &session, &keys).await;
    fleet.terminate("recorder");
    assert!(fleet.wait("recorder", Duration::from_secs(30)), "recorder failed\n{}", fleet.logs());
    assert_eq!(mcap_files(&out).len(), 1, "{}", fleet.logs());
}

#[test]
fn a_recorder_without_a_plant_gives_up_naming_the_fleet() {
    let dir = tempfile::tempdir().unwrap();
    let fleet = format!("nobody-{}", std::process::id());
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut command = Command::new(binary("flotilla-recorder"));
    command
        .args([
            "record",
            "--insecure",
            "--fleet",
            &fleet,
            "--connect",
            &endpoint,
            "--start-timeout",
            "2",
            "--out",
        ])
        .arg(dir.path().join("recordings"))
        .env("RUST_LOG", "info,zenoh=warn");
    let started = Instant::now();
    let output = run_with_timeout(&mut command, Duration::from_secs(60));
    let took = started.elapsed();
    let said = text(&output);
    assert_eq!(output.status.code(), Some(1), "{said}");
    assert!(took >= Duration::from_secs(2) && took < Duration::from_secs(15), "took {took:?}\n{said}");
    assert!(said.contains(&format!("waiting for the plant of fleet `{fleet}`")), "{said}");
    assert!(
        said.contains(&format!(
            "no plant of fleet `{fleet}` described its run on flotilla/{fleet}/run within 2 s"
        )),
        "{said}"
    );
    eprintln!("gave up after {took:?}");
}

/// A Zenoh peer listening on `fleet`'s plant endpoint: the test plays the plant.
async fn stand_in(fleet: &Fleet) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).unwrap();
    set(&mut config, "mode", "\"peer\"".into());
    set(&mut config, "listen/endpoints", format!("[\"{}\"]", fleet.endpoint()));
    set(&mut config, "scouting/multicast/enabled", "false".into());
    zenoh::open(config).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_answers_are_refused_and_a_stand_in_for_the_plant_is_believed() {
    use flotilla_fleet::run_info::{RunDescription, ScenarioSource, declare_queryable};
    let mut fleet = Fleet::new("stand-in", "preset:paper-fit", &[]);
    let out = fleet.dir().join("recordings");
    let session = stand_in(&fleet).await;
    let keys = FleetKeys::new(&fleet.name).unwrap();
    // A forger answers with a description that lacks its scenario.
    let forged = format!("{{\"format_version\":1,\"fleet\":\"{}\",\"method\":\"ekf\"}}", fleet.name);
    let _forger = session
        .declare_queryable(keys.run())
        .callback(move |query| {
            use zenoh::Wait;
            let _ = query.reply(query.key_expr().clone(), forged.clone()).wait();
        })
        .await
        .unwrap();
    let args = recorder_args(&fleet, &out, &["--start-timeout", "2"]);
    let (output, took) = run_recorder(&args, &[], Duration::from_secs(60));
    let said = text(&output);
    assert_eq!(output.status.code(), Some(1), "{said}");
    assert!(took < Duration::from_secs(15), "took {took:?}\n{said}");
    assert!(
        said.contains(
            "The only answers were refused: invalid run description: field `scenario_toml` is missing"
        ),
        "{said}"
    );

    // Beside the forger, a stand-in with a valid description (as a benchmark playing the
    // fleet would declare): the recorder takes the valid one and joins.
    let source = ScenarioSource::read("preset:paper-fit").unwrap();
    let description = RunDescription::new(
        &keys,
        &source,
        flotilla_core::sim::Method::Ekf,
        0,
        0,
        flotilla_proto::ClockMode::RealTime,
        0,
    )
    .unwrap();
    let _run = declare_queryable(&session, &keys, &description).await.unwrap();
    fleet.spawn("recorder", "flotilla-recorder", &args);
    wait_for_recorder(&mut fleet, &session, &keys).await;
    fleet.terminate("recorder");
    assert!(fleet.wait("recorder", Duration::from_secs(30)), "recorder failed\n{}", fleet.logs());
    let files = mcap_files(&out);
    assert_eq!(files.len(), 1, "{files:?}");
    let name = files[0].file_name().unwrap().to_string_lossy().into_owned();
    assert!(name.starts_with(&format!("{}-paper-fit-ekf-level0-run0-", fleet.name)), "{name}");
}

/// Waits (30 s at most) for the recorder's liveliness token: it has joined the fleet.
async fn wait_for_recorder(fleet: &mut Fleet, session: &zenoh::Session, keys: &FleetKeys) {
    let token = keys.alive(flotilla_fleet::keys::Role::Recorder, "recorder");
    let started = Instant::now();
    loop {
        let replies = session.liveliness().get(&token).await.unwrap();
        if replies.recv_async().await.is_ok() {
            return;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30) && fleet.is_running("recorder"),
            "the recorder did not join\n{}",
            fleet.logs()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
