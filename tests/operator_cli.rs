//! The operator CLI as a user runs it: `flotilla up` brings a local fleet up (lockstep and
//! real time), `flotilla formation`, `status`, `stop` and `resume` talk to it, and bad
//! requests fail with a message and a non-zero exit while the fleet runs on.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::process::{Command, Stdio};
use std::time::Duration;

use flotilla_e2e::{binary, free_port, run_with_timeout, wait_with_timeout};

fn flotilla(args: &[&str]) -> std::process::Output {
    run_with_timeout(Command::new(binary("flotilla")).args(args), Duration::from_secs(60))
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// `flotilla status` until `condition` holds on its JSON.
fn wait_status(
    common: &[&str],
    what: &str,
    condition: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    for _ in 0..600 {
        let o = flotilla(&[&["status", "--json"], common].concat());
        if o.status.success() {
            let s: serde_json::Value = serde_json::from_str(&text(&o.stdout)).unwrap();
            if condition(&s) {
                return s;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("timed out waiting for {what}");
}

/// Ticks of `up_then_talk_to_the_running_fleet`'s lockstep run.
const RUN_TICKS: u64 = 20_000;

#[test]
fn up_then_talk_to_the_running_fleet() {
    let port = free_port().to_string();
    // `up` secures its fleet with a PKI of its own, which the commands find by the fleet's name.
    let endpoint = format!("quic/127.0.0.1:{port}");
    let fleet = format!("cli-{}", std::process::id());
    let logs = tempfile::tempdir().unwrap();
    let up = Command::new(binary("flotilla"))
        .args([
            "up",
            "--preset",
            "paper-fit",
            "--ticks",
            &RUN_TICKS.to_string(),
            "--fleet",
            &fleet,
            "--port",
            &port,
        ])
        .args(["--log-dir", logs.path().to_str().unwrap(), "--one-process"])
        .args(["--record-dir", logs.path().join("recordings").to_str().unwrap()])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let common = ["--fleet", fleet.as_str(), "--connect", endpoint.as_str()];

    wait_status(&common, "the fleet running", |s| s["tick"].as_u64().unwrap() > 100);
    // Paused first: a lockstep run went at 2 000 ticks/s here (2026-12-24), and 3 000 ticks
    // ended before the commands below (each a process and a session of its own) were done;
    // paused, it leaves the cores to them.
    let o = flotilla(&[&["stop"], &common[..]].concat());
    assert!(o.status.success(), "{}", text(&o.stderr));
    let paused = wait_status(&common, "paused", |s| s["paused"] == true);
    std::thread::sleep(Duration::from_millis(500));
    let still = wait_status(&common, "paused", |s| s["paused"] == true);
    assert_eq!(paused["tick"], still["tick"], "the clock stands still while paused");

    let o = flotilla(&[&["formation", "set", "--shape", "line", "--spacing", "0.3"], &common[..]].concat());
    assert!(o.status.success(), "{}", text(&o.stderr));
    let f: serde_json::Value = serde_json::from_str(&text(&o.stdout)).unwrap();
    assert_eq!(f["epoch"], 1);
    let o = flotilla(&[&["formation", "set", "--robot", "ghost", "--d", "0.3"], &common[..]].concat());
    assert!(!o.status.success());
    assert!(text(&o.stderr).contains("unknown robot `ghost`"), "{}", text(&o.stderr));
    let o = flotilla(&[&["formation", "set", "--robot", "f1", "--d", "-1"], &common[..]].concat());
    assert!(!o.status.success() && text(&o.stderr).contains("outside"), "{}", text(&o.stderr));
    // The line's three slots, each follower matched to the nearest (least squared travel):
    // the square's rear robot f3 takes the near right slot, f1 the far one beyond it.
    let o = flotilla(&[&["formation", "get", "--robot", "f1"], &common[..]].concat());
    let f1: serde_json::Value = serde_json::from_str(&text(&o.stdout)).unwrap();
    assert!((f1["distance"].as_f64().unwrap() - 0.6).abs() < 1e-12, "{f1}");
    let o = flotilla(&[&["formation", "get"], &common[..]].concat());
    let all: serde_json::Value = serde_json::from_str(&text(&o.stdout)).unwrap();
    let mut d: Vec<f64> =
        all["followers"].as_array().unwrap().iter().map(|f| f["distance"].as_f64().unwrap()).collect();
    d.sort_by(f64::total_cmp);
    assert!(d.iter().zip([0.3, 0.3, 0.6]).all(|(a, b)| (a - b).abs() < 1e-12), "{all}");
    // Every follower moves there over the same ticks, from the change's tick.
    let starts: Vec<&serde_json::Value> =
        all["followers"].as_array().unwrap().iter().map(|f| &f["transition"]["start_tick"]).collect();
    assert!(starts.iter().all(|s| *s == starts[0] && s.is_u64()), "{all}");

    assert!(flotilla(&[&["resume"], &common[..]].concat()).status.success());

    let out = wait_with_timeout(up, Duration::from_secs(240), "flotilla up");
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", text(&out.stderr));
    assert!(stdout.contains("RMS tracking error per follower"), "{stdout}");
    for id in ["f1", "f2", "f3"] {
        let line =
            stdout.lines().find(|l| l.starts_with(id)).unwrap_or_else(|| panic!("{id} missing: {stdout}"));
        let samples: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
        // `up` watches the run as a client of the plant; a follower's first samples can
        // leave before the plant has told it about that subscriber (the recording, gated by
        // the recorder's acknowledgements, holds every one: tests/fleet_record.rs).
        assert!((RUN_TICKS - 10..=RUN_TICKS).contains(&samples), "{line}");
    }
    // `up` recorded the run by default: one complete file.
    let files: Vec<_> =
        std::fs::read_dir(logs.path().join("recordings")).unwrap().filter_map(Result::ok).collect();
    assert_eq!(files.len(), 1, "{files:?}");
    assert!(files[0].path().extension().is_some_and(|e| e == "mcap"));
}

#[test]
fn real_time_fleet_keeps_formation() {
    let port = free_port().to_string();
    // `up` secures its fleet with a PKI of its own, which the commands find by the fleet's name.
    let endpoint = format!("quic/127.0.0.1:{port}");
    let fleet = format!("rt-{}", std::process::id());
    let logs = tempfile::tempdir().unwrap();
    let up = Command::new(binary("flotilla"))
        .args(["up", "--preset", "paper-fit", "--mode", "real-time", "--ticks", "2000", "--fleet", &fleet])
        .args(["--port", &port, "--log-dir", logs.path().to_str().unwrap(), "--no-record"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let common = ["--fleet", fleet.as_str(), "--connect", endpoint.as_str()];
    // In real time the clock does not wait for the controllers: on a loaded machine one may
    // join some ticks late (its robot held meanwhile). Judge the fleet once all are in.
    let s = wait_status(&common, "real-time delays measured with every controller in", |s| {
        s["tick"].as_u64().unwrap() > 300
            && s["delay_p50_us"].is_u64()
            && s["stopped"].as_array().is_some_and(Vec::is_empty)
    });
    assert_eq!(s["mode"], "real-time");
    // What a loaded 2-core machine can keep: a command reaches the plant within a few
    // periods (10 ms each); no exact timing is asserted.
    assert!(s["delay_p50_us"].as_u64().unwrap() < 200_000, "{s}");
    assert!(s["stopped"].as_array().unwrap().is_empty(), "{s}");

    let out = wait_with_timeout(up, Duration::from_secs(120), "flotilla up");
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", text(&out.stderr));
    let all = stdout.lines().find(|l| l.starts_with("all")).unwrap();
    let rms_x: f64 = all.split_whitespace().nth(2).unwrap().parse().unwrap();
    assert!(rms_x < 0.05, "formation kept in real time: {all}");
}

#[test]
fn bad_configuration_exits_2_before_any_session() {
    let cases: [(&str, &[&str], &str); 7] = [
        (
            "flotilla-plant",
            &["--scenario", "preset:nope", "--connect", "tcp/127.0.0.1:1"],
            "unknown preset `nope`",
        ),
        (
            "flotilla-follower",
            &["--scenario", "preset:paper-fit", "--id", "f9", "--connect", "tcp/127.0.0.1:1"],
            "--id f9: not a follower",
        ),
        (
            "flotilla-leader",
            &["--scenario", "preset:paper-fit", "--connect", "localhost"],
            "must look like tcp/HOST:PORT",
        ),
        ("flotilla-plant", &["--scenario", "preset:paper-fit", "--level", "7"], "--level 7 is out of range"),
        (
            "flotilla-recorder",
            &["record", "--scenario", "preset:paper-fit", "--id", "bad id", "--out", "/tmp"],
            "--id `bad id`",
        ),
        (
            "flotilla-analysis",
            &["serve", "--keep-seconds=-1", "--connect", "tcp/127.0.0.1:1"],
            "--keep-seconds: expected a positive number, got -1",
        ),
        ("flotilla-analysis", &["serve", "--fleet", "no/slash"], "fleet name `no/slash` is invalid"),
    ];
    for (program, args, expected) in cases {
        let o = run_with_timeout(
            Command::new(binary(program)).args(args).env("FLOTILLA_INSECURE", "true"),
            Duration::from_secs(30),
        );
        assert_eq!(o.status.code(), Some(2), "{program} {args:?}: {}", text(&o.stderr));
        assert!(text(&o.stderr).contains(expected), "{program} {args:?}: {}", text(&o.stderr));
    }
}

#[test]
fn bench_record_finishes_its_file_with_nothing_lost() {
    // The recorder believes only a consistent last clock: the bench must send one.
    let out = run_with_timeout(
        Command::new(binary("flotilla")).args(["bench-record", "--samples", "4000"]),
        Duration::from_secs(120),
    );
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    assert!(stdout.contains(", 0 lost"), "{stdout}");
    // Every state is in the file: 4000 states, each also written as /tf and a pose, and the
    // clocks (the recorder's report counts every message it wrote).
    let written: u64 = stdout
        .split(" messages, 0 lost")
        .next()
        .and_then(|head| head.rsplit(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no message count in {stdout}"));
    assert!(written >= 3 * 4000, "{written} messages written for 4000 states: {stdout}");
}
