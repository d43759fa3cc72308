//! What can go wrong while recording or repairing, each error naming the file and what is
//! wrong with it.

use std::path::PathBuf;

/// An error of the recorder or of [`crate::recover`].
///
/// [`RecordError::InvalidSample`] concerns one sample only: it was not written and the file
/// is unaffected, so a caller may log it and go on. Every other variant means the file being
/// written is in doubt (or, for `recover`, that no repaired file was produced).
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// An option of [`crate::RecorderOptions`] is out of range.
    #[error("invalid recorder option `{option}`: {reason}")]
    InvalidOptions {
        /// The option's field name.
        option: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A sample could not be recorded (missing time, bad robot id). Nothing was written.
    #[error("sample for `{topic}` not recorded: {reason}")]
    InvalidSample {
        /// The topic it would have gone to (as far as it is known).
        topic: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A file operation failed.
    #[error("{path}: cannot {action}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done (`create`, `read`, `write`, `sync`, …).
        action: &'static str,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The MCAP library refused to write or read a record.
    #[error("{path}: MCAP {action} failed: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What was being done (`write message on /robot/f1/state`, `finish`, …).
        action: String,
        /// The underlying error.
        source: mcap::McapError,
    },
    /// A message could not be encoded (a Foxglove message derived from the samples).
    #[error("cannot encode a {schema} message for `{topic}`: {reason}")]
    Encode {
        /// The message's schema name.
        schema: &'static str,
        /// The topic.
        topic: String,
        /// What the encoder said.
        reason: String,
    },
    /// No descriptor set is known for a schema (a bug in the wire contract).
    #[error("no descriptor set for schema `{0}`")]
    MissingSchema(String),
    /// The output file exists already; recordings are never overwritten silently.
    #[error("{0}: already exists (remove it or choose another path)")]
    OutputExists(PathBuf),
    /// `recover` was asked to write over its own input.
    #[error("{0}: recover cannot write over its input; choose another output path")]
    SameFile(PathBuf),
    /// The input of `recover` is an empty file.
    #[error("{0}: empty file (0 bytes): nothing to recover")]
    EmptyFile(PathBuf),
    /// The input of `recover` is not an MCAP file at all.
    #[error("{path}: not an MCAP file: {reason}")]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
}

impl RecordError {
    /// True for errors that concern one sample only ([`RecordError::InvalidSample`]): the
    /// recording itself is fine and can go on.
    #[must_use]
    pub fn is_sample_error(&self) -> bool {
        matches!(self, Self::InvalidSample { .. })
    }
}
