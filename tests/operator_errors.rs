//! The operator's unhappy paths, as a new user meets them: a command against no fleet, or
//! the wrong fleet, fails within a few seconds naming the fleet, the endpoint and the fleets
//! that are there; `teleop` to a leader that does not take it is refused; error text names
//! each cause once, hints at a preset given as a file, and carries no path from inside a
//! dependency; zenoh's own messages stay off the terminal.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::process::{Command, Output};
use std::time::{Duration, Instant};

use flotilla_e2e::fleet::Fleet;
use flotilla_e2e::{binary, free_port, run_with_timeout, wait_until};

/// Runs `program` with `args`; its output and how long it took.
fn timed(program: &str, args: &[&str]) -> (Output, Duration) {
    let start = Instant::now();
    // The fleets here run `--insecure` (tests/fleet_security.rs is about security).
    let out = run_with_timeout(
        Command::new(binary(program)).args(args).env("FLOTILLA_INSECURE", "true"),
        Duration::from_secs(60),
    );
    (out, start.elapsed())
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A running fleet (real time, no end) whose plant and leader are up.
fn running_fleet(name: &str) -> Fleet {
    let mut fleet = Fleet::new(name, "preset:paper-fit", &[]);
    fleet.plant(&["--mode", "real-time", "--ticks", "0"]);
    fleet.leader(&[]);
    let endpoint = fleet.endpoint();
    let name = fleet.name.clone();
    wait_until(Duration::from_secs(30), "the fleet answering status", || {
        timed("flotilla", &["status", "--fleet", &name, "--connect", &endpoint]).0.status.success()
    });
    fleet
}

#[test]
fn a_command_with_nothing_on_the_endpoint_fails_at_once_naming_it() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (o, took) = timed("flotilla", &["status", "--fleet", "nowhere", "--connect", &endpoint]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(took < Duration::from_secs(6), "took {took:?}: {e}");
    assert!(e.contains(&format!("nothing answers on {endpoint}")), "{e}");
    assert!(!e.contains("flotilla status"), "pointing to status, which fails the same way: {e}");
    // Zenoh's own warnings (it retries the endpoint) are not the operator's business; ours,
    // that the command runs --insecure, is.
    let warnings: Vec<&str> = e.lines().filter(|l| l.contains(" WARN ")).collect();
    assert!(!e.contains("zenoh") && warnings.iter().all(|l| l.contains("--insecure")), "{e}");
}

#[test]
fn a_wrong_fleet_name_lists_the_fleets_found() {
    let fleet = running_fleet("errs-wrong");
    let endpoint = fleet.endpoint();
    for command in [&["status"][..], &["formation", "get"], &["stop"]] {
        let args = [command, &["--fleet", "no-such-fleet", "--connect", &endpoint]].concat();
        let (o, took) = timed("flotilla", &args);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{command:?}: {e}");
        assert!(took < Duration::from_secs(6), "{command:?} took {took:?}: {e}");
        assert!(e.contains("no fleet `no-such-fleet`") && e.contains(&endpoint), "{command:?}: {e}");
        assert!(e.contains(&format!("--fleet {}", fleet.name)), "{command:?}: {e}");
    }
    // The right name works, and `stop` above reached no one: the clock still runs.
    let (o, _) = timed("flotilla", &["status", "--json", "--fleet", &fleet.name, "--connect", &endpoint]);
    assert!(o.status.success(), "{}", stderr(&o));
    let status: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(status["paused"], false, "{status}");
}

#[test]
fn teleop_to_a_leader_following_its_profile_is_refused() {
    let fleet = running_fleet("errs-teleop");
    let endpoint = fleet.endpoint();
    let common = ["--fleet", fleet.name.as_str(), "--connect", endpoint.as_str()];
    let (o, took) = timed("flotilla", &[&["teleop", "--v", "0.2", "--omega", "0"], &common[..]].concat());
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(took < Duration::from_secs(6), "took {took:?}: {e}");
    assert!(e.contains("--source profile") && e.contains("--source teleop"), "{e}");
    assert!(!String::from_utf8_lossy(&o.stdout).contains("took"), "{}", String::from_utf8_lossy(&o.stdout));

    // A leader id the fleet does not have is named, with the one it has.
    let args = [&["teleop", "--v", "0.2", "--omega", "0", "--leader", "boss"], &common[..]].concat();
    let (o, took) = timed("flotilla", &args);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(took < Duration::from_secs(8), "took {took:?}: {e}");
    assert!(e.contains("no leader `boss`") && e.contains("leader"), "{e}");
}

#[test]
fn teleop_to_a_teleop_leader_is_taken() {
    let mut fleet = Fleet::new("errs-teleop-ok", "preset:paper-fit", &[]);
    fleet.plant(&["--mode", "real-time", "--ticks", "0"]);
    fleet.leader(&["--source", "teleop"]);
    let endpoint = fleet.endpoint();
    let common = ["--fleet", fleet.name.as_str(), "--connect", endpoint.as_str()];
    let mut last = String::new();
    wait_until(Duration::from_secs(30), "the leader taking teleop", || {
        let (o, _) = timed("flotilla", &[&["teleop", "--v", "0.2", "--omega", "-0.1"], &common[..]].concat());
        last = format!("{}{}", String::from_utf8_lossy(&o.stdout), stderr(&o));
        o.status.success()
    });
    assert!(last.contains("took v = 0.2 m/s, omega = -0.1 rad/s"), "{last}");
    wait_until(Duration::from_secs(10), "the leader logging it", || fleet.log("leader").contains("teleop"));
}

#[test]
fn error_text_names_each_cause_once_and_hints_at_presets() {
    let port = free_port().to_string();
    // A missing scenario file: its cause once.
    let (o, _) = timed("flotilla-plant", &["--scenario", "missing.toml", "--listen", "tcp/127.0.0.1:1"]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert_eq!(e.matches("No such file or directory").count(), 1, "{e}");
    assert!(e.contains("missing.toml") && !e.contains("preset"), "{e}");

    // A preset's name given as a file.
    let (o, took) = timed("flotilla", &["up", "paper-fit", "--port", &port, "--no-record"]);
    let e = stderr(&o);
    assert!(!o.status.success(), "{e}");
    assert!(took < Duration::from_secs(10), "took {took:?}: {e}");
    assert!(e.contains("--preset paper-fit") && e.contains("preset:paper-fit"), "{e}");
    assert_eq!(e.matches("No such file or directory").count(), 1, "{e}");

    // A missing zenoh config: the file and its cause, nothing from inside zenoh.
    let (o, _) = timed("flotilla", &["status", "--zenoh-config", "/nonexistent/z.json5"]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("--zenoh-config /nonexistent/z.json5: No such file or directory"), "{e}");
    assert!(!e.contains(".rs:") && !e.contains(".cargo"), "{e}");

    // The words an operator reaches for are flags.
    let (o, _) = timed("flotilla", &["formation", "set", "--robot", "f1", "--distanc", "1"]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("--distance") && !e.contains("--listen"), "{e}");
}
