//! How fast `report` reads and reduces, beside the floor: the `mcap` crate alone reading
//! (decompressing and framing) every message of the same file, decoding nothing.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader};

use crate::error::AnalysisError;
use crate::report::{ReportOptions, analyse};

/// One benchmark's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchResult {
    /// Messages in the files (every topic).
    pub messages: u64,
    /// Error and state samples the report decodes and reduces.
    pub samples: u64,
    /// Best wall time of the report over the repeats.
    pub report: Duration,
    /// Best wall time of the raw mcap read.
    pub raw: Duration,
}

impl BenchResult {
    /// Messages per second through `report`.
    #[must_use]
    pub fn report_rate(&self) -> f64 {
        self.messages as f64 / self.report.as_secs_f64()
    }

    /// Messages per second through the bare `mcap` reader.
    #[must_use]
    pub fn raw_rate(&self) -> f64 {
        self.messages as f64 / self.raw.as_secs_f64()
    }

    /// The summary lines the binary prints.
    #[must_use]
    pub fn text(&self) -> String {
        format!(
            "messages: {} ({} error/state samples decoded by report)\n\
             report:   {:.3} s best, {:.3e} messages/s, {:.3e} samples/s\n\
             mcap raw: {:.3} s best, {:.3e} messages/s (read and decompress only: the floor)\n\
             ratio report / raw: {:.2}",
            self.messages,
            self.samples,
            self.report.as_secs_f64(),
            self.report_rate(),
            self.samples as f64 / self.report.as_secs_f64(),
            self.raw.as_secs_f64(),
            self.raw_rate(),
            self.report_rate() / self.raw_rate(),
        )
    }
}

/// Counts the messages of `path` with the `mcap` crate alone.
pub fn raw_read(path: &Path) -> Result<u64, AnalysisError> {
    let io = |action| move |source| AnalysisError::Io { path: path.to_path_buf(), action, source };
    let bad = |e: mcap::McapError| AnalysisError::NotMcap { path: path.to_path_buf(), reason: e.to_string() };
    let mut file = File::open(path).map_err(io("open"))?;
    let mut reader = LinearReader::new();
    let mut messages = 0u64;
    while let Some(event) = reader.next_event() {
        match event.map_err(bad)? {
            LinearReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need.max(64 * 1024))).map_err(io("read"))?;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { data, opcode } => {
                if let Record::Message { data, .. } = mcap::parse_record(opcode, data).map_err(bad)? {
                    std::hint::black_box(data);
                    messages += 1;
                }
            }
        }
    }
    Ok(messages)
}

/// Runs both `repeat` times (at least once) over `files`, keeping the best time of each.
pub fn bench(files: &[PathBuf], repeat: u32) -> Result<BenchResult, AnalysisError> {
    let (mut report, mut raw) = (Duration::MAX, Duration::MAX);
    let (mut messages, mut samples) = (0, 0);
    for _ in 0..repeat.max(1) {
        let start = Instant::now();
        let mut n = 0;
        for f in files {
            n += raw_read(f)?;
        }
        raw = raw.min(start.elapsed());
        messages = n;
        let start = Instant::now();
        let r = analyse(files, &ReportOptions::default())?;
        report = report.min(start.elapsed());
        samples = r.files.iter().map(|f| f.read.error_samples + f.read.state_samples).sum();
    }
    Ok(BenchResult { messages, samples, report, raw })
}
