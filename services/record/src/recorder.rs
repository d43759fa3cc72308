//! The recorder: samples in, MCAP files out.
//!
//! It reads no clock and opens no socket: the caller passes each sample with the wall-clock
//! instant it arrived (which drives only the flush interval), and the run's start in Unix
//! nanoseconds (which, with each sample's simulated time, gives every message's log time).
//! A Zenoh service feeds it; tests feed it by hand.
//!
//! Durability: the writer keeps one chunk open and closes it (message indexes and all) at
//! least every [`RecorderOptions::flush_interval`], flushing the file and, by default,
//! syncing it. A crash loses at most the open chunk, and [`crate::recover`] salvages even
//! the complete messages of that chunk that reached the disk.

use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use flotilla_proto::v1;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, Compression, WriteOptions, Writer};
use prost::Message as _;

use crate::channels::Kind;
use crate::error::RecordError;
use crate::feed::{Feed, FeedMessage, MESSAGE_ENCODING, check_sample};
use crate::gaps::SequenceTracker;
use crate::sink::FileSink;

/// Name of the metadata record describing the run (scenario, formation, gains, …).
pub const RUN_METADATA: &str = "flotilla.run";
/// Name of the metadata record, written when a file is closed, with the number of missing
/// sequence numbers of each sequenced channel written to that file.
pub const GAPS_METADATA: &str = "flotilla.gaps";
/// Name of the metadata record describing the file within the run: `index` (0 for the
/// first file, 1 for `name-0001.mcap`, …), `run_start_ns`, `recorder`.
pub const FILE_METADATA: &str = "flotilla.file";
/// Media type of the scenario attachment.
pub const TOML_MEDIA_TYPE: &str = "application/toml";
/// The `library` field of the header of every file this crate writes.
pub const LIBRARY: &str = concat!("flotilla-record/", env!("CARGO_PKG_VERSION"));

/// How and where to record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecorderOptions {
    /// The first file. Rotated files are named after it: `run.mcap`, `run-0001.mcap`,
    /// `run-0002.mcap`, …
    pub path: PathBuf,
    /// Uncompressed bytes after which a chunk is closed (default 1 MiB).
    pub chunk_size: u64,
    /// Close the open chunk (and flush the file) at least this often in wall-clock time,
    /// so a crash loses at most this much (default 1 s). Zero closes a chunk per sample.
    pub flush_interval: Duration,
    /// Start a new file once the current one holds about this many bytes.
    pub rotate_bytes: Option<u64>,
    /// Start a new file once the current one spans this much log time.
    pub rotate_duration: Option<Duration>,
    /// Unix-epoch nanoseconds of simulated `t = 0`: a sample's log time is this plus its
    /// simulated time.
    pub run_start_ns: u64,
    /// Write a `/scene` update on every clock whose tick is a multiple of this (and on the
    /// last one); 0 writes no scene (default 10).
    pub scene_every_ticks: u64,
    /// Positions kept in each robot's trail, one per scene update (default 100).
    pub trail_points: usize,
    /// `fdatasync` the file whenever a chunk is closed on the flush interval, so a power
    /// loss, not only a killed process, loses at most one interval (default true).
    pub sync_on_flush: bool,
    /// Replace existing files instead of refusing to start (default false).
    pub overwrite: bool,
}

impl RecorderOptions {
    /// The defaults, recording to `path` a run that started at `run_start_ns`.
    #[must_use]
    pub fn new(path: impl Into<PathBuf>, run_start_ns: u64) -> Self {
        Self {
            path: path.into(),
            chunk_size: WriteOptions::DEFAULT_CHUNK_SIZE,
            flush_interval: Duration::from_secs(1),
            rotate_bytes: None,
            rotate_duration: None,
            run_start_ns,
            scene_every_ticks: 10,
            trail_points: 100,
            sync_on_flush: true,
            overwrite: false,
        }
    }

    fn validate(&self) -> Result<(), RecordError> {
        let invalid =
            |option, reason: &str| Err(RecordError::InvalidOptions { option, reason: reason.into() });
        if self.path.file_name().is_none() {
            return invalid("path", &format!("`{}` does not name a file", self.path.display()));
        }
        if self.chunk_size == 0 {
            return invalid("chunk_size", "must be at least 1 byte");
        }
        if self.rotate_bytes == Some(0) {
            return invalid("rotate_bytes", "must be at least 1 byte (or None: no rotation by size)");
        }
        if self.rotate_duration == Some(Duration::ZERO) {
            return invalid("rotate_duration", "must be positive (or None: no rotation by time)");
        }
        Ok(())
    }
}

/// A file attached to every recording file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttachmentFile {
    /// Attachment name, e.g. `paper-fit.toml`.
    pub name: String,
    /// Media type, e.g. [`TOML_MEDIA_TYPE`].
    pub media_type: String,
    /// Contents.
    pub data: Vec<u8>,
    /// When the file was created, Unix nanoseconds (0 if unknown).
    pub create_time_ns: u64,
}

/// What is written at the start of every file: the [`RUN_METADATA`] record and the
/// attachments.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunMetadata {
    /// Key-value pairs of the run: scenario name, formation (JSON), gains, controller,
    /// seed, method, noise level, run index, software versions… as the caller has them.
    pub run: BTreeMap<String, String>,
    /// Files to attach, typically the scenario's TOML.
    pub attachments: Vec<AttachmentFile>,
}

impl RunMetadata {
    /// Metadata with the run's key-value pairs and no attachment.
    #[must_use]
    pub fn new(run: BTreeMap<String, String>) -> Self {
        Self { run, attachments: Vec::new() }
    }

    /// Adds the scenario file `name` (its TOML text) as an `application/toml` attachment.
    #[must_use]
    pub fn with_scenario_toml(mut self, name: impl Into<String>, toml: impl Into<Vec<u8>>) -> Self {
        self.attachments.push(AttachmentFile {
            name: name.into(),
            media_type: TOML_MEDIA_TYPE.into(),
            data: toml.into(),
            create_time_ns: 0,
        });
        self
    }
}

/// One sample from the fleet, as decoded from its key.
#[derive(Debug, Clone, Copy)]
pub enum Sample<'a> {
    /// `robot/<id>/state` from the plant.
    State(&'a v1::RobotState),
    /// `robot/<id>/cmd` from the robot's controller.
    Command(&'a v1::VelocityCommand),
    /// `robot/<id>/error` from a follower.
    Error(&'a v1::TrackingErrorSample),
    /// `robot/<id>/estimate` from an EKF follower.
    Estimate(&'a v1::Estimate),
    /// `robot/<id>/measurement` from the plant.
    Measurement(&'a v1::Measurement),
    /// `clock` from the plant, after every state of its tick.
    Clock(&'a v1::Clock),
    /// `events` from the plant: a peer joined or left, a robot stopped or moved again, …
    Event(&'a v1::FleetEvent),
    /// `separation` from the plant, once a tick: the closest pair of robots and the pairs
    /// closer than `2r`, on [`crate::SEPARATION_TOPIC`].
    Separation(&'a v1::Separation),
}

impl Sample<'_> {
    pub(crate) fn kind(&self) -> Kind {
        match self {
            Self::State(_) => Kind::State,
            Self::Command(_) => Kind::Command,
            Self::Error(_) => Kind::Error,
            Self::Estimate(_) => Kind::Estimate,
            Self::Measurement(_) => Kind::Measurement,
            Self::Clock(_) => Kind::Clock,
            Self::Event(_) => Kind::Event,
            Self::Separation(_) => Kind::Separation,
        }
    }

    pub(crate) fn robot_id(&self) -> &str {
        match self {
            Self::State(m) => &m.robot_id,
            Self::Command(m) => &m.robot_id,
            Self::Error(m) => &m.robot_id,
            Self::Estimate(m) => &m.robot_id,
            Self::Measurement(m) => &m.robot_id,
            Self::Clock(_) | Self::Event(_) | Self::Separation(_) => "",
        }
    }

    pub(crate) fn sequence(&self) -> u64 {
        match self {
            Self::State(m) => m.sequence,
            Self::Command(m) => m.sequence,
            Self::Error(m) => m.sequence,
            Self::Estimate(m) => m.sequence,
            Self::Measurement(m) => m.sequence,
            Self::Clock(m) => m.sequence,
            Self::Event(m) => m.sequence,
            Self::Separation(m) => m.sequence,
        }
    }

    fn sim_time(&self) -> Option<&prost_types::Duration> {
        match self {
            Self::State(m) => m.sim_time.as_ref(),
            Self::Command(m) => m.sim_time.as_ref(),
            Self::Error(m) => m.sim_time.as_ref(),
            Self::Estimate(m) => m.sim_time.as_ref(),
            Self::Measurement(m) => m.sim_time.as_ref(),
            Self::Clock(m) => m.sim_time.as_ref(),
            Self::Event(m) => m.sim_time.as_ref(),
            Self::Separation(m) => m.sim_time.as_ref(),
        }
    }

    /// Appends the sample, protobuf-encoded, to `buf`.
    pub(crate) fn encode_into(&self, buf: &mut Vec<u8>) {
        // Encoding into a Vec cannot fail: it grows as needed.
        let _ = match self {
            Self::State(m) => m.encode(buf),
            Self::Command(m) => m.encode(buf),
            Self::Error(m) => m.encode(buf),
            Self::Estimate(m) => m.encode(buf),
            Self::Measurement(m) => m.encode(buf),
            Self::Clock(m) => m.encode(buf),
            Self::Event(m) => m.encode(buf),
            Self::Separation(m) => m.encode(buf),
        };
    }

    /// The topic the sample is recorded on: `/robot/<id>/state`, …, `/clock`,
    /// `/fleet/separation`.
    #[must_use]
    pub fn topic(&self) -> String {
        self.kind().topic(self.robot_id())
    }

    /// Simulated time in nanoseconds, checked: the reason when it is missing, negative,
    /// not normalised or too large (such a sample is refused by [`Recorder::record`]).
    pub fn sim_time_ns(&self) -> Result<u64, String> {
        let t = self.sim_time().ok_or("no sim_time")?;
        if t.seconds < 0 || !(0..1_000_000_000).contains(&t.nanos) {
            return Err(format!("sim_time {}s {}ns is negative or not normalised", t.seconds, t.nanos));
        }
        u64::try_from(t.seconds)
            .ok()
            .and_then(|s| s.checked_mul(1_000_000_000))
            .and_then(|ns| ns.checked_add(u64::try_from(t.nanos).ok()?))
            .ok_or_else(|| format!("sim_time {}s does not fit in u64 nanoseconds", t.seconds))
    }
}

/// What has been recorded so far.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Summary {
    /// Messages written per topic, derived Foxglove topics included, over every file.
    pub messages: BTreeMap<String, u64>,
    /// Missing sequence numbers per sequenced channel (flotilla topics), 0 when none.
    pub gaps: BTreeMap<String, u64>,
    /// Times a channel's publisher started again from sequence 0 (only channels where it
    /// happened).
    pub restarts: BTreeMap<String, u64>,
    /// Every file written, the one being written last.
    pub files: Vec<PathBuf>,
}

struct ChannelEntry {
    id: u16,
    next_sequence: u32,
}

/// One open MCAP file.
struct OpenFile {
    path: PathBuf,
    writer: Writer<FileSink>,
    length: Arc<AtomicU64>,
    channels: HashMap<String, ChannelEntry>,
    first_log_time: Option<u64>,
    gaps: BTreeMap<String, u64>,
}

impl OpenFile {
    fn mcap_error(&self, action: impl Into<String>) -> impl FnOnce(mcap::McapError) -> RecordError + '_ {
        let action = action.into();
        move |source| RecordError::Mcap { path: self.path.clone(), action, source }
    }
}

/// Writes a fleet's samples into MCAP files. Call [`Recorder::finish`] at the end: dropping
/// a recorder leaves a valid file but without its gap counts, and hides any error.
pub struct Recorder {
    options: RecorderOptions,
    metadata: RunMetadata,
    file: Option<OpenFile>,
    file_index: u32,
    summary: Summary,
    sequences: BTreeMap<String, SequenceTracker>,
    feed: Feed,
    last_log_time: u64,
    last_flush: Option<Instant>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("path", &self.file.as_ref().map(|file| &file.path))
            .field("file_index", &self.file_index)
            .field("summary", &self.summary)
            .finish_non_exhaustive()
    }
}

/// The path of file `index` of a recording whose first file is `first`: `first` itself
/// for 0, else `stem-NNNN.ext` beside it.
#[must_use]
pub fn rotated_path(first: &Path, index: u32) -> PathBuf {
    if index == 0 {
        return first.to_path_buf();
    }
    let stem = first.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let name = match first.extension() {
        Some(ext) => format!("{stem}-{index:04}.{}", ext.to_string_lossy()),
        None => format!("{stem}-{index:04}"),
    };
    first.with_file_name(name)
}

impl Recorder {
    /// Creates the first file and writes its header, the [`RUN_METADATA`] and
    /// [`FILE_METADATA`] records and the attachments, flushed to disk before returning.
    pub fn create(options: RecorderOptions, metadata: RunMetadata) -> Result<Self, RecordError> {
        options.validate()?;
        let mut recorder = Self {
            feed: Feed::new(options.scene_every_ticks, options.trail_points),
            options,
            metadata,
            file: None,
            file_index: 0,
            summary: Summary::default(),
            sequences: BTreeMap::new(),
            last_log_time: 0,
            last_flush: None,
        };
        recorder.open_file()?;
        Ok(recorder)
    }

    /// What has been written so far.
    #[must_use]
    pub fn stats(&self) -> &Summary {
        &self.summary
    }

    /// The file being written.
    #[must_use]
    pub fn current_path(&self) -> Option<&Path> {
        self.file.as_ref().map(|f| f.path.as_path())
    }

    /// Records one sample that arrived at `wall_now`, with the Foxglove messages derived
    /// from it, rotating first and closing the chunk after if due.
    ///
    /// A sample without a valid time or robot id is refused with
    /// [`RecordError::InvalidSample`] and nothing is written.
    pub fn record(&mut self, sample: Sample<'_>, wall_now: Instant) -> Result<(), RecordError> {
        let sim_ns = check_sample(&sample)?;
        // A late sample is clamped: log times never go back within a file.
        let time = self.options.run_start_ns.saturating_add(sim_ns).max(self.last_log_time);
        self.last_log_time = time;

        self.rotate_if_due(time)?;

        // The feed is lent out while its messages are written (they borrow from it).
        let mut feed = std::mem::replace(&mut self.feed, Feed::new(0, 0));
        let written = feed.messages(sample, time, |m| self.write(&m));
        self.feed = feed;
        written?;
        self.flush_if_due(wall_now)
    }

    /// Closes the open chunk if the flush interval has passed since the last close. Call it
    /// periodically when samples may stop arriving, so the tail is not held in memory.
    pub fn idle(&mut self, wall_now: Instant) -> Result<(), RecordError> {
        self.flush_if_due(wall_now)
    }

    /// Closes the open chunk and flushes (and, with `sync_on_flush`, syncs) the file now.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        let file = self.file_mut()?;
        file.writer.flush().map_err(file.mcap_error("flush"))
    }

    /// Writes the [`GAPS_METADATA`] record, the summary section and the footer, syncs the
    /// file and returns what was recorded.
    pub fn finish(mut self) -> Result<Summary, RecordError> {
        if let Some(file) = self.file.take() {
            close_file(file, self.options.sync_on_flush)?;
        }
        Ok(self.summary)
    }

    fn flush_if_due(&mut self, wall_now: Instant) -> Result<(), RecordError> {
        match self.last_flush {
            None => self.last_flush = Some(wall_now),
            Some(last) if wall_now.saturating_duration_since(last) >= self.options.flush_interval => {
                self.flush()?;
                self.last_flush = Some(wall_now);
            }
            Some(_) => {}
        }
        Ok(())
    }

    fn file_mut(&mut self) -> Result<&mut OpenFile, RecordError> {
        let (first, index) = (&self.options.path, self.file_index);
        self.file.as_mut().ok_or_else(|| no_file(first, index))
    }

    fn rotate_if_due(&mut self, time: u64) -> Result<(), RecordError> {
        let Some(file) = &self.file else { return Ok(()) };
        let by_size =
            self.options.rotate_bytes.is_some_and(|limit| file.length.load(Ordering::Relaxed) >= limit);
        let by_time = match (self.options.rotate_duration, file.first_log_time) {
            (Some(span), Some(first)) => u128::from(time.saturating_sub(first)) >= span.as_nanos(),
            _ => false,
        };
        if !(by_size || by_time) || file.first_log_time.is_none() {
            return Ok(());
        }
        if let Some(file) = self.file.take() {
            close_file(file, self.options.sync_on_flush)?;
        }
        self.file_index += 1;
        self.open_file()
    }

    fn open_file(&mut self) -> Result<(), RecordError> {
        let path = rotated_path(&self.options.path, self.file_index);
        let mut open = OpenOptions::new();
        open.write(true).read(true);
        if self.options.overwrite {
            open.create(true).truncate(true);
        } else {
            open.create_new(true);
        }
        let handle: File = open.open(&path).map_err(|source| {
            if source.kind() == std::io::ErrorKind::AlreadyExists {
                RecordError::OutputExists(path.clone())
            } else {
                RecordError::Io { path: path.clone(), action: "create", source }
            }
        })?;
        let length = Arc::new(AtomicU64::new(0));
        let sink = FileSink::new(handle, Arc::clone(&length), self.options.sync_on_flush);
        let writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .chunk_size(Some(self.options.chunk_size))
            // Samples are small and arrive at a modest rate: no compression worker threads.
            .compression_threads(0)
            .library(LIBRARY)
            .create(sink)
            .map_err(|source| RecordError::Mcap {
                path: path.clone(),
                action: "write header".into(),
                source,
            })?;
        let mut file = OpenFile {
            path: path.clone(),
            writer,
            length,
            channels: HashMap::new(),
            first_log_time: None,
            gaps: BTreeMap::new(),
        };
        let run = Metadata { name: RUN_METADATA.into(), metadata: self.metadata.run.clone() };
        file.writer
            .write_metadata(&run)
            .map_err(file.mcap_error(format!("write metadata {RUN_METADATA}")))?;
        let about = Metadata {
            name: FILE_METADATA.into(),
            metadata: BTreeMap::from([
                ("index".to_owned(), self.file_index.to_string()),
                ("run_start_ns".to_owned(), self.options.run_start_ns.to_string()),
                ("recorder".to_owned(), LIBRARY.to_owned()),
            ]),
        };
        file.writer
            .write_metadata(&about)
            .map_err(file.mcap_error(format!("write metadata {FILE_METADATA}")))?;
        for attachment in &self.metadata.attachments {
            let record = Attachment {
                log_time: self.options.run_start_ns,
                create_time: attachment.create_time_ns,
                name: attachment.name.clone(),
                media_type: attachment.media_type.clone(),
                data: attachment.data.as_slice().into(),
            };
            file.writer
                .attach(&record)
                .map_err(file.mcap_error(format!("write attachment {}", attachment.name)))?;
        }
        file.writer.flush().map_err(file.mcap_error("flush"))?;
        self.summary.files.push(path);
        self.file = Some(file);
        Ok(())
    }

    /// The channel of `message` (on `topic`) in the open file, created on first use.
    fn channel(&mut self, message: &FeedMessage<'_>, topic: &str) -> Result<&mut ChannelEntry, RecordError> {
        let (first, index) = (&self.options.path, self.file_index);
        let file = self.file.as_mut().ok_or_else(|| no_file(first, index))?;
        if !file.channels.contains_key(topic) {
            let (name, data) = message.schema()?;
            let schema = file
                .writer
                .add_schema(name, MESSAGE_ENCODING, &data)
                .map_err(file.mcap_error(format!("write schema {name}")))?;
            let id = file
                .writer
                .add_channel(schema, topic, MESSAGE_ENCODING, &message.channel_metadata())
                .map_err(file.mcap_error(format!("write channel {topic}")))?;
            file.channels.insert(topic.to_owned(), ChannelEntry { id, next_sequence: 0 });
        }
        file.channels.get_mut(topic).ok_or_else(|| RecordError::MissingSchema(topic.to_owned()))
    }

    /// Writes one message: a flotilla one (`sequence` given, and checked) or a derived one.
    fn write(&mut self, message: &FeedMessage<'_>) -> Result<(), RecordError> {
        let topic = message.topic();
        let channel = self.channel(message, &topic)?;
        let channel_id = channel.id;
        let mcap_sequence = match message.sequence {
            // The MCAP header has 32 bits; the flotilla number wraps into it.
            Some(s) => (s & u64::from(u32::MAX)) as u32,
            None => {
                let s = channel.next_sequence;
                channel.next_sequence = s.wrapping_add(1);
                s
            }
        };
        let time = message.log_time;
        let header =
            MessageHeader { channel_id, sequence: mcap_sequence, log_time: time, publish_time: time };
        let (first, index) = (&self.options.path, self.file_index);
        let file = self.file.as_mut().ok_or_else(|| no_file(first, index))?;
        file.writer
            .write_to_known_channel(&header, message.data)
            .map_err(file.mcap_error(format!("write message on {topic}")))?;
        file.first_log_time.get_or_insert(time);
        if let Some(sequence) = message.sequence.filter(|_| message.sequenced()) {
            let tracker = self.sequences.entry(topic.clone()).or_default();
            let missing = tracker.observe(sequence);
            let restarts = tracker.restarts;
            let add = |n: &mut u64| *n = n.saturating_add(missing);
            add(file.gaps.entry(topic.clone()).or_default());
            add(self.summary.gaps.entry(topic.clone()).or_default());
            if restarts > 0 {
                self.summary.restarts.insert(topic.clone(), restarts);
            }
        }
        *self.summary.messages.entry(topic).or_default() += 1;
        Ok(())
    }
}

/// The error for a recorder whose file could not be opened after a rotation.
fn no_file(first: &Path, index: u32) -> RecordError {
    RecordError::Mcap {
        path: rotated_path(first, index),
        action: "write after a failed rotation".into(),
        source: mcap::McapError::AttemptedWriteAfterFailure,
    }
}

/// Writes the gaps record, the summary and footer, and syncs.
fn close_file(mut file: OpenFile, sync: bool) -> Result<(), RecordError> {
    let gaps = Metadata {
        name: GAPS_METADATA.into(),
        metadata: file.gaps.iter().map(|(topic, n)| (topic.clone(), n.to_string())).collect(),
    };
    file.writer.write_metadata(&gaps).map_err(file.mcap_error(format!("write metadata {GAPS_METADATA}")))?;
    file.writer.finish().map_err(file.mcap_error("finish (summary and footer)"))?;
    let path = file.path.clone();
    let handle = file.writer.into_inner().into_file().map_err(|source| RecordError::Io {
        path: path.clone(),
        action: "write",
        source,
    })?;
    if sync {
        handle.sync_all().map_err(|source| RecordError::Io { path, action: "sync", source })?;
    }
    Ok(())
}
