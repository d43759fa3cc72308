//! The independent Python reader (`tests/python/read_mcap.py`, PyPI `mcap` and
//! `mcap-protobuf-support` only) on a recorded file, a file cut short, its repair, and a
//! file with a message that does not decode. Skipped, with a note, when python3 or the two
//! packages are missing (`scripts/test.sh` installs them).

// Helpers outside #[test] functions unwrap too: a failure there is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[allow(dead_code)]
mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::*;
use flotilla_proto::{WireMessage, descriptor_set_for, v1};
use flotilla_record::{GAPS_METADATA, RECOVERED_METADATA, RUN_METADATA, recover};
use serde_json::Value;

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/python/read_mcap.py")
}

/// The reader's packages are part of the test environment (scripts/test.sh installs
/// them): a missing one fails the test rather than skipping it, so this cannot pass by
/// not running.
fn python_ready() -> bool {
    let out = Command::new("python3")
        .args(["-c", "import mcap, mcap_protobuf"])
        .output()
        .unwrap_or_else(|e| panic!("python3 is needed for the independent MCAP reader: {e}"));
    assert!(
        out.status.success(),
        "python3 lacks the PyPI packages `mcap` and `mcap-protobuf-support` ({}); \
         run scripts/test.sh, or `pip install mcap==1.6.0 mcap-protobuf-support==0.6.0`",
        String::from_utf8_lossy(&out.stderr).trim()
    );
    true
}

fn run(file: &Path) -> (Output, Value) {
    let out = Command::new("python3").arg(script()).arg(file).output().unwrap();
    let json = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (out, json)
}

fn counts_of(json: &Value) -> BTreeMap<String, u64> {
    json["messages"].as_object().unwrap().iter().map(|(k, v)| (k.clone(), v.as_u64().unwrap())).collect()
}

#[test]
fn python_reads_what_rust_writes_and_repairs() {
    if !python_ready() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let ticks = 200;
    let summary = write_run(options(&path), ticks, &Faults { drop: vec![("/robot/f2/cmd".into(), 10)] });

    let (out, json) = run(&path);
    assert!(out.status.success(), "{}\n{}", String::from_utf8_lossy(&out.stderr), json);
    assert_eq!(json["errors"], Value::Array(vec![]), "{json}");
    assert_eq!(counts_of(&json), summary.messages);
    let run_meta: BTreeMap<String, String> =
        serde_json::from_value(json["metadata"][RUN_METADATA].clone()).unwrap();
    assert_eq!(run_meta, common::metadata().run);
    assert_eq!(json["metadata"][GAPS_METADATA]["/robot/f2/cmd"], "1");
    assert_eq!(json["attachments"], serde_json::json!(["synthetic.toml"]));
    // RMS of the error postures the synthetic followers reported.
    for (i, id) in FOLLOWERS.iter().enumerate() {
        let (mut x, mut y, mut t) = (0.0, 0.0, 0.0);
        for k in 0..ticks {
            let e = error_posture(i + 1, k);
            x += e.x_e * e.x_e;
            y += e.y_e * e.y_e;
            t += e.theta_e.to_degrees().powi(2);
        }
        let n = ticks as f64;
        let rms = &json["rms"][id];
        for (field, want) in [("x", (x / n).sqrt()), ("y", (y / n).sqrt()), ("theta_deg", (t / n).sqrt())] {
            let got = rms[field].as_f64().unwrap();
            assert!((got - want).abs() < 1e-12 * want.max(1.0), "{id}.{field}: {got} != {want}");
        }
    }
    assert!(json["rms"].get(LEADER).is_none(), "the leader sends no error samples");

    // Cut short: refused, clearly.
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let (out, json) = run(&cut);
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("cut short") && stderr.contains("recover"), "{stderr}");
    assert!(json["errors"][0].as_str().unwrap().contains("cut short"), "{json}");

    // Repaired: read in full, the same counts as the repair reports.
    let fixed = dir.path().join("fixed.mcap");
    let report = recover(&cut, &fixed).unwrap();
    assert!(report.messages_saved > 0);
    let (out, json) = run(&fixed);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(counts_of(&json), report.topics);
    assert_eq!(json["metadata"][RECOVERED_METADATA]["messages_saved"], report.messages_saved.to_string());
    assert!(json["metadata"].get(RUN_METADATA).is_some());
    assert_eq!(json["attachments"], serde_json::json!(["synthetic.toml"]));
}

#[test]
fn python_fails_on_a_message_that_does_not_decode() {
    if !python_ready() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.mcap");
    let mut writer =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&path).unwrap())).unwrap();
    let name = v1::RobotState::FULL_NAME;
    let schema = writer.add_schema(name, "protobuf", descriptor_set_for(name).unwrap()).unwrap();
    let channel = writer.add_channel(schema, "/robot/f1/state", "protobuf", &BTreeMap::new()).unwrap();
    let good = prost::Message::encode_to_vec(&v1::RobotState { robot_id: "f1".into(), ..Default::default() });
    // Field 5 (pose) announced with 10 bytes, none present.
    for (i, data) in [good.as_slice(), &[0x2a, 0x0a]].into_iter().enumerate() {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: i as u32,
            log_time: 1,
            publish_time: 1,
        };
        writer.write_to_known_channel(&header, data).unwrap();
    }
    writer.finish().unwrap();
    drop(writer);
    let (out, json) = run(&path);
    assert_eq!(out.status.code(), Some(1), "{json}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 messages failed to decode"));
    assert!(
        json["errors"][0].as_str().unwrap().contains("does not decode as flotilla.v1.RobotState"),
        "{json}"
    );
    assert_eq!(json["messages"]["/robot/f1/state"], 2);

    let (out, _) = run(&dir.path().join("missing.mcap"));
    assert_eq!(out.status.code(), Some(1));
    std::fs::write(dir.path().join("text.mcap"), "hello").unwrap();
    let (out, _) = run(&dir.path().join("text.mcap"));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not an MCAP file"));
}
