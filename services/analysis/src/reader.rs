//! Streaming read of one recording: records in file order, with bounded memory.
//!
//! The file is fed to the `mcap` crate's sans-IO [`LinearReader`] a block at a time (no
//! memory map: the workspace forbids `unsafe`), so at most one record and one decompressed
//! chunk are in memory, whatever the file's length. Only the topics the analysis needs are
//! decoded: `/robot/<id>/error` (`flotilla.v1.TrackingErrorSample`), `/robot/<id>/state`
//! (`flotilla.v1.RobotState`), `/events` (`flotilla.v1.FleetEvent`) and `/fleet/separation`
//! (`flotilla.v1.Separation`), converted to core types with `flotilla-proto`'s `TryFrom`;
//! metadata records are passed on whole.
//!
//! Nothing the file declares sizes an allocation beyond [`flotilla_record::limits`]: a
//! record is at most [`MAX_RECORD_BYTES`] (and the `mcap` reader decompresses a chunk one
//! record at a time); samples with a tick above [`MAX_TICK`], or of robots beyond the first
//! [`MAX_ROBOTS`], are skipped and counted ([`ReadSummary::warnings`]); names kept for
//! messages are cut to [`MAX_NAME_BYTES`].
//!
//! A file cut short (a crash: no footer, a chunk still open, a record half-written) is read
//! up to its last complete record; [`ReadSummary::truncated`] says where it stopped and
//! why. This is the same framing [`flotilla_record::recover`] walks, without writing a
//! repaired copy.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fs::File;
use std::io::Read;
use std::path::Path;

use flotilla_core::formation::is_valid_robot_id;
use flotilla_core::sim::RobotState;
use flotilla_proto::{Stamped, TrackingError, decode, v1};
use flotilla_record::SEPARATION_TOPIC;
use flotilla_record::limits::{MAX_NAME_BYTES, MAX_RECORD_BYTES, MAX_ROBOTS, MAX_TICK, clip};
use mcap::McapError;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::error::AnalysisError;

/// Largest record accepted: [`MAX_RECORD_BYTES`], a bound on memory for a corrupt length.
const RECORD_LIMIT: usize = MAX_RECORD_BYTES as usize;

/// Topics named in [`AnalysisError::NoFlotillaChannels`]; more are counted.
const TOPICS_LISTED: usize = 32;

/// What a reader of a recording is told, in file order.
pub trait Visitor {
    /// A metadata record (`flotilla.run`, `flotilla.gaps`, …).
    fn metadata(&mut self, _name: &str, _fields: &BTreeMap<String, String>) {}
    /// One follower's error sample.
    fn error(&mut self, _sample: &Stamped<TrackingError>) {}
    /// One robot's state.
    fn state(&mut self, _sample: &Stamped<RobotState>) {}
    /// One fleet event (a peer joined or left, a robot stopped, the formation changed, …).
    fn event(&mut self, _event: &v1::FleetEvent) {}
    /// One of the plant's per-tick separations (closest pair, pairs closer than `2r`).
    fn separation(&mut self, _separation: &v1::Separation) {}
    /// Every message of every channel, as recorded, in file order (before the typed calls
    /// above for the same message): its topic, log time and bytes.
    fn message(&mut self, _topic: &str, _log_time: u64, _data: &[u8]) {}
    /// An attachment (the scenario's TOML).
    fn attachment(&mut self, _name: &str, _media_type: &str, _data: &[u8]) {}
}

/// Where the reader stopped early in a file cut short.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Truncation {
    /// Size of the file.
    pub file_bytes: u64,
    /// What the MCAP reader reported.
    pub reason: String,
}

/// What reading one file found.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ReadSummary {
    /// Every message record read, all topics.
    pub messages: u64,
    /// Error samples decoded.
    pub error_samples: u64,
    /// State samples decoded.
    pub state_samples: u64,
    /// Robots with an error channel (followers), sorted.
    pub followers: Vec<String>,
    /// Robots with a state channel, sorted.
    pub robots: Vec<String>,
    /// Simulated time of the last error sample read, seconds.
    pub last_sim_time_s: Option<f64>,
    /// `Some` when the file ended before its footer.
    pub truncated: Option<Truncation>,
    /// Samples skipped because their tick is above [`MAX_TICK`].
    #[serde(skip_serializing_if = "is_zero")]
    pub skipped_tick_samples: u64,
    /// Samples skipped because their robot is beyond the first [`MAX_ROBOTS`] of the file.
    #[serde(skip_serializing_if = "is_zero")]
    pub skipped_robot_samples: u64,
}

#[allow(clippy::trivially_copy_pass_by_ref)] // serde's `skip_serializing_if` passes a reference
fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl ReadSummary {
    /// Every warning to print for this file, naming it: truncation, then samples skipped
    /// at a limit.
    #[must_use]
    pub fn warnings(&self, path: &Path) -> Vec<String> {
        let mut out: Vec<String> = self.warning(path).into_iter().collect();
        if self.skipped_tick_samples > 0 {
            out.push(format!(
                "warning: {}: {} samples with a tick above {MAX_TICK} (the most ticks a run may have) skipped",
                path.display(),
                self.skipped_tick_samples
            ));
        }
        if self.skipped_robot_samples > 0 {
            out.push(format!(
                "warning: {}: {} samples of robots beyond the first {MAX_ROBOTS} (the most robots a file may \
                 have) skipped",
                path.display(),
                self.skipped_robot_samples
            ));
        }
        out
    }

    /// The warning to print for a truncated file, naming it.
    #[must_use]
    pub fn warning(&self, path: &Path) -> Option<String> {
        self.truncated.as_ref().map(|t| {
            format!(
                "warning: {}: truncated (a crash?): {}; read up to its last complete record: {} messages \
                 ({} error samples, up to t = {} s) from the {} bytes of the file; the rest is ignored \
                 (`flotilla-recorder recover` repairs the file)",
                path.display(),
                t.reason,
                self.messages,
                self.error_samples,
                self.last_sim_time_s.map_or_else(|| "-".to_owned(), |t| format!("{t:.3}")),
                t.file_bytes,
            )
        })
    }
}

#[derive(Clone, Copy)]
enum Topic {
    Error,
    State,
    Event,
    Separation,
    Other,
    /// A robot's channel beyond [`MAX_ROBOTS`]: its messages are counted, not decoded.
    Skipped,
}

impl ReadSummary {
    /// Whether a sample stamped `stamp` is analysed: its tick within [`MAX_TICK`] and its
    /// robot one of the file's first [`MAX_ROBOTS`]; a skipped one is counted by why.
    fn admit(&mut self, stamp: &flotilla_proto::Stamp, robots: &mut Robots) -> bool {
        if stamp.tick > MAX_TICK {
            self.skipped_tick_samples += 1;
            return false;
        }
        if !robots.admit(stamp.robot_id.as_str()) {
            self.skipped_robot_samples += 1;
            return false;
        }
        true
    }
}

/// Robot ids seen in a file, at most [`MAX_ROBOTS`].
#[derive(Default)]
struct Robots(HashSet<String>);

impl Robots {
    /// Whether `id` is one of the file's first [`MAX_ROBOTS`] robots (adding it if there is
    /// room).
    fn admit(&mut self, id: &str) -> bool {
        if self.0.contains(id) {
            return true;
        }
        if self.0.len() >= MAX_ROBOTS {
            return false;
        }
        self.0.insert(id.to_owned());
        true
    }
}

/// Which `/robot/<id>/<leaf>` a topic is, if any.
fn robot_topic(topic: &str) -> Option<(&str, &str)> {
    let rest = topic.strip_prefix("/robot/")?;
    let (id, leaf) = rest.split_once('/')?;
    (is_valid_robot_id(id) && !leaf.contains('/')).then_some((id, leaf))
}

/// Reads `path` from start to end (or to where it was cut), telling `visitor` every
/// metadata record, error sample and state.
///
/// Fails with [`AnalysisError::NotMcap`] if the file is not MCAP, and with
/// [`AnalysisError::NoFlotillaChannels`] if it has no `/robot/<id>/error` channel.
pub fn read_recording(path: &Path, visitor: &mut impl Visitor) -> Result<ReadSummary, AnalysisError> {
    let io = |action| move |source| AnalysisError::Io { path: path.to_path_buf(), action, source };
    let mut file = File::open(path).map_err(io("open"))?;
    let file_bytes = file.metadata().map_err(io("stat"))?.len();
    let mut reader =
        LinearReader::new_with_options(LinearReaderOptions::default().with_record_length_limit(RECORD_LIMIT));
    let mut channels: HashMap<u16, (Topic, String)> = HashMap::new();
    // At most `TOPICS_LISTED` names, for the error message; the rest counted.
    let mut all_topics: BTreeSet<String> = BTreeSet::new();
    let mut more_topics = 0u64;
    let mut channel_robots = Robots::default();
    let mut sample_robots = Robots::default();
    let mut followers = BTreeSet::new();
    let mut robots = BTreeSet::new();
    let mut summary = ReadSummary::default();
    let mut records = 0u64;
    let mut stopped: Option<McapError> = None;
    while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(event) => event,
            Err(e) => {
                stopped = Some(e);
                break;
            }
        };
        match event {
            LinearReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need.max(64 * 1024))).map_err(io("read"))?;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { data, opcode } => {
                records += 1;
                let record = match mcap::parse_record(opcode, data) {
                    Ok(record) => record,
                    Err(e) => {
                        stopped = Some(e);
                        break;
                    }
                };
                match record {
                    Record::Channel(header) => {
                        let name = clip(&header.topic, MAX_NAME_BYTES);
                        if all_topics.len() < TOPICS_LISTED || all_topics.contains(&name) {
                            all_topics.insert(name.clone());
                        } else {
                            more_topics += 1;
                        }
                        let protobuf = header.message_encoding == "protobuf";
                        let topic = match robot_topic(&header.topic) {
                            Some((id, "error" | "state")) if protobuf && !channel_robots.admit(id) => {
                                Topic::Skipped
                            }
                            Some((id, "error")) if protobuf => {
                                followers.insert(id.to_owned());
                                Topic::Error
                            }
                            Some((id, "state")) if protobuf => {
                                robots.insert(id.to_owned());
                                Topic::State
                            }
                            None if header.topic == "/events" && protobuf => Topic::Event,
                            None if header.topic == SEPARATION_TOPIC && protobuf => Topic::Separation,
                            _ => Topic::Other,
                        };
                        channels.insert(header.id, (topic, name));
                    }
                    Record::Message { header, data } => {
                        summary.messages += 1;
                        let Some((topic, name)) = channels.get(&header.channel_id) else { continue };
                        visitor.message(name, header.log_time, &data);
                        let bad = |source| AnalysisError::BadMessage {
                            path: path.to_path_buf(),
                            topic: name.clone(),
                            log_time: header.log_time,
                            source: Box::new(source),
                        };
                        match topic {
                            Topic::Error => {
                                let sample: Stamped<TrackingError> = decode::<v1::TrackingErrorSample>(&data)
                                    .and_then(TryInto::try_into)
                                    .map_err(bad)?;
                                if !summary.admit(&sample.stamp, &mut sample_robots) {
                                    continue;
                                }
                                summary.error_samples += 1;
                                summary.last_sim_time_s = Some(sample.stamp.sim_time.as_secs_f64());
                                visitor.error(&sample);
                            }
                            Topic::State => {
                                let sample: Stamped<RobotState> = decode::<v1::RobotState>(&data)
                                    .and_then(TryInto::try_into)
                                    .map_err(bad)?;
                                if !summary.admit(&sample.stamp, &mut sample_robots) {
                                    continue;
                                }
                                summary.state_samples += 1;
                                visitor.state(&sample);
                            }
                            Topic::Event => visitor.event(&decode::<v1::FleetEvent>(&data).map_err(bad)?),
                            Topic::Separation => {
                                visitor.separation(&decode::<v1::Separation>(&data).map_err(bad)?);
                            }
                            Topic::Skipped => summary.skipped_robot_samples += 1,
                            Topic::Other => {}
                        }
                    }
                    Record::Metadata(metadata) => visitor.metadata(&metadata.name, &metadata.metadata),
                    Record::Attachment { header, data, .. } => {
                        visitor.attachment(&header.name, &header.media_type, &data);
                    }
                    _ => {}
                }
            }
        }
    }
    if let Some(e) = stopped {
        // Nothing whole was read: this is not a recording at all.
        if records == 0 || matches!(e, McapError::BadMagic) && summary.messages == 0 && channels.is_empty() {
            return Err(AnalysisError::NotMcap { path: path.to_path_buf(), reason: describe(&e) });
        }
        summary.truncated = Some(Truncation { file_bytes, reason: describe(&e) });
    }
    if followers.is_empty() {
        if let Some(t) = summary.truncated {
            return Err(AnalysisError::TruncatedBeforeChannels {
                path: path.to_path_buf(),
                file_bytes: t.file_bytes,
                reason: t.reason,
            });
        }
        let mut topics = if all_topics.is_empty() {
            "none".to_owned()
        } else {
            all_topics.into_iter().collect::<Vec<_>>().join(", ")
        };
        if more_topics > 0 {
            topics.push_str(&format!(" and {more_topics} more channel records"));
        }
        return Err(AnalysisError::NoFlotillaChannels { path: path.to_path_buf(), topics });
    }
    // Schema names are not checked per channel: a `/robot/<id>/error` message that is not a
    // TrackingErrorSample fails to decode or convert, and that is reported with its topic.
    summary.followers = followers.into_iter().collect();
    summary.robots = robots.into_iter().collect();
    Ok(summary)
}

fn describe(e: &McapError) -> String {
    match e {
        McapError::BadMagic => "it does not start (or end) with the MCAP magic bytes".to_owned(),
        McapError::UnexpectedEof => "the file ends in the middle of a record".to_owned(),
        McapError::RecordTooLarge { .. } | McapError::ChunkTooLarge(_) => {
            format!("a record's length runs past what was written ({e}): a chunk still open")
        }
        other => other.to_string(),
    }
}
