//! Recordings made by a test: found in a folder, and read by the independent reader (the
//! Python `mcap` and `mcap-protobuf-support` packages, `tests/python/read_mcap.py`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use crate::{run_with_timeout, workspace_root};

/// The reader's JSON summary of `path`, or its output when it fails.
pub fn read_mcap(path: &Path) -> Result<serde_json::Value, String> {
    let out = run_with_timeout(
        Command::new("python3").arg(workspace_root().join("tests/python/read_mcap.py")).arg(path),
        Duration::from_secs(120),
    );
    if !out.status.success() {
        return Err(format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    serde_json::from_slice(&out.stdout).map_err(|e| format!("reader output: {e}"))
}

/// The `.mcap` files in `dir`, sorted.
#[must_use]
pub fn mcap_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    files.retain(|p| p.extension().is_some_and(|e| e == "mcap"));
    files.sort();
    files
}

/// Writes the recording `from` again into `to` through `flotilla_record::Recorder`: the same
/// run metadata, scenario attachment, run start and flotilla samples in the same order (the
/// Foxglove topics derived again), each state first passed to `alter`. A file changed on
/// purpose, for tests of what must notice.
///
/// # Panics
/// When `from` cannot be read or `to` written.
pub fn rewrite(from: &Path, to: &Path, mut alter: impl FnMut(&mut flotilla_proto::v1::RobotState)) {
    use flotilla_proto::{WireMessage, decode, v1};
    use flotilla_record::{Recorder, RecorderOptions, RunMetadata, Sample};

    #[derive(Default)]
    struct Copy {
        run: Option<std::collections::BTreeMap<String, String>>,
        run_start_ns: Option<u64>,
        scenario: Option<(String, Vec<u8>)>,
        messages: Vec<(String, Vec<u8>)>,
    }
    impl flotilla_analysis::Visitor for Copy {
        fn metadata(&mut self, name: &str, fields: &std::collections::BTreeMap<String, String>) {
            if name == flotilla_record::RUN_METADATA {
                self.run_start_ns = fields.get("run_start_ns").and_then(|s| s.parse().ok());
                self.run.get_or_insert_with(|| fields.clone());
            }
        }
        fn attachment(&mut self, name: &str, _media_type: &str, data: &[u8]) {
            self.scenario.get_or_insert_with(|| (name.to_owned(), data.to_vec()));
        }
        fn message(&mut self, topic: &str, _log_time: u64, data: &[u8]) {
            self.messages.push((topic.to_owned(), data.to_vec()));
        }
    }
    let mut copy = Copy::default();
    flotilla_analysis::read_recording(from, &mut copy).unwrap();
    let (name, toml) = copy.scenario.unwrap();
    let metadata = RunMetadata::new(copy.run.unwrap()).with_scenario_toml(name, toml);
    let mut options = RecorderOptions::new(to, copy.run_start_ns.unwrap());
    options.sync_on_flush = false;
    let mut recorder = Recorder::create(options, metadata).unwrap();
    let now = std::time::Instant::now();
    fn one<M: WireMessage>(data: &[u8]) -> M {
        decode::<M>(data).unwrap()
    }
    for (topic, data) in &copy.messages {
        let leaf = topic.strip_prefix("/robot/").and_then(|r| r.rsplit_once('/')).map(|(_, leaf)| leaf);
        let written = match (topic.as_str(), leaf) {
            (_, Some("state")) => {
                let mut m: v1::RobotState = one(data);
                alter(&mut m);
                recorder.record(Sample::State(&m), now)
            }
            (_, Some("cmd")) => recorder.record(Sample::Command(&one(data)), now),
            (_, Some("error")) => recorder.record(Sample::Error(&one(data)), now),
            (_, Some("estimate")) => recorder.record(Sample::Estimate(&one(data)), now),
            (_, Some("measurement")) => recorder.record(Sample::Measurement(&one(data)), now),
            ("/clock", _) => recorder.record(Sample::Clock(&one(data)), now),
            ("/events", _) => recorder.record(Sample::Event(&one(data)), now),
            _ => Ok(()),
        };
        written.unwrap();
    }
    recorder.finish().unwrap();
}
