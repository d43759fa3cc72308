//! MCAP recordings of a Flotilla fleet: written sample by sample, rotated, checked for lost
//! messages, and repaired after a crash.
//!
//! - [`Recorder`] takes the fleet's samples ([`Sample`]: states, commands, error samples,
//!   estimates, measurements, clocks, events, separations) and writes one channel per topic
//!   and robot (`/robot/<id>/state`, `cmd`, `error`, `estimate`, `measurement`, and `/clock`,
//!   `/events`, [`SEPARATION_TOPIC`]), each
//!   `protobuf` with its message's full name and self-contained descriptor set as schema,
//!   plus Foxglove-native topics derived from them (`/tf`, `/robot/<id>/pose`, `/scene`) so
//!   the 3D panel shows the fleet with no setup. Log and publish times are the run's start
//!   plus each sample's simulated time, never decreasing within a file. Each file opens
//!   with the [`RUN_METADATA`] record and the scenario attachment, and closes with the
//!   [`GAPS_METADATA`] record: the sequence numbers each channel is missing.
//! - [`recover`] turns a file cut short by a crash into a valid, indexed one.
//! - [`limits`]: what a reader of a recording accepts (record, chunk, name and schema
//!   sizes, ticks, robots), so a file cannot make its readers allocate what it does not hold.
//!
//! The crate does no networking and reads no clock: a service subscribes to the fleet and
//! passes each sample with the instant it arrived.
//!
//! ```
//! use std::collections::BTreeMap;
//! use std::time::Instant;
//! use flotilla_proto::v1;
//! use flotilla_record::{Recorder, RecorderOptions, RunMetadata, Sample};
//!
//! let dir = tempfile::tempdir()?;
//! let options = RecorderOptions::new(dir.path().join("run.mcap"), 1_700_000_000_000_000_000);
//! let metadata = RunMetadata::new(BTreeMap::from([("scenario".into(), "paper-fit".into())]))
//!     .with_scenario_toml("paper-fit.toml", "name = \"paper-fit\"\n");
//! let mut recorder = Recorder::create(options, metadata)?;
//! let state = v1::RobotState {
//!     robot_id: "f1".into(),
//!     sim_time: Some(prost_types::Duration { seconds: 0, nanos: 10_000_000 }),
//!     pose: Some(v1::Pose2D { x: 1.0, y: 0.0, theta: 0.0 }),
//!     ..v1::RobotState::default()
//! };
//! recorder.record(Sample::State(&state), Instant::now())?;
//! let summary = recorder.finish()?;
//! assert_eq!(summary.messages["/robot/f1/state"], 1);
//! assert_eq!(summary.messages["/tf"], 1);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod channels;
pub mod error;
pub mod feed;
pub mod gaps;
pub mod limits;
pub mod recorder;
pub mod recover;
mod scene;
mod sink;

pub use channels::{SEPARATION_TOPIC, WORLD_FRAME};
pub use error::RecordError;
pub use feed::{Feed, FeedMessage, MESSAGE_ENCODING, check_sample};
pub use recorder::{
    AttachmentFile, FILE_METADATA, GAPS_METADATA, LIBRARY, RUN_METADATA, Recorder, RecorderOptions,
    RunMetadata, Sample, Summary, TOML_MEDIA_TYPE, rotated_path,
};
pub use recover::{RECOVERED_METADATA, RecoverReport, recover};
