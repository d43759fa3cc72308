//! What can go wrong reading recordings and writing results.

use std::path::PathBuf;

/// An error of the analysis library; every variant names the file concerned.
#[derive(Debug, thiserror::Error)]
pub enum AnalysisError {
    /// No input file was given.
    #[error("no recording given")]
    NoInput,
    /// A file could not be opened, read or written.
    #[error("{}: cannot {action}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The file does not start with the MCAP magic, or its first records are not MCAP.
    #[error("{}: not an MCAP file ({reason})", path.display())]
    NotMcap {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        reason: String,
    },
    /// The file is MCAP but holds no `/robot/<id>/error` channel: not a Flotilla recording.
    #[error(
        "{}: no Flotilla channels (no `/robot/<id>/error` topic with schema \
         flotilla.v1.TrackingErrorSample); topics found: {topics}",
        path.display()
    )]
    NoFlotillaChannels {
        /// The file.
        path: PathBuf,
        /// The topics it does have, comma-separated (or `none`).
        topics: String,
    },
    /// The file is MCAP but was cut short before any `/robot/<id>/error` channel.
    #[error(
        "{}: truncated after {file_bytes} bytes, before any Flotilla channel ({reason}): nothing to \
         analyse (`flotilla-recorder recover` saves what a crashed recorder left)",
        path.display()
    )]
    TruncatedBeforeChannels {
        /// The file.
        path: PathBuf,
        /// Its size.
        file_bytes: u64,
        /// Where the reader stopped.
        reason: String,
    },
    /// A flotilla message could not be decoded or converted.
    #[error("{}: message on `{topic}` (log time {log_time} ns): {source}", path.display())]
    BadMessage {
        /// The file.
        path: PathBuf,
        /// Its topic.
        topic: String,
        /// Its log time.
        log_time: u64,
        /// The decoding or conversion error.
        #[source]
        source: Box<flotilla_proto::WireError>,
    },
    /// `plot` found no sample to draw within the limits of [`flotilla_record::limits`].
    #[error("{}: nothing to plot: no state or error sample within the limits{}", path.display(), if warnings.is_empty() { String::new() } else { format!(" ({warnings})") })]
    NothingToPlot {
        /// The first file (the one whose trajectories are drawn).
        path: PathBuf,
        /// The read's warnings, joined.
        warnings: String,
    },
    /// Two files given to `export` would write the same output folder.
    #[error("{} and {} would both export to `{stem}`; rename one", first.display(), second.display())]
    DuplicateStem {
        /// The first file.
        first: PathBuf,
        /// The second file.
        second: PathBuf,
        /// The shared file stem.
        stem: String,
    },
    /// Writing CSV failed.
    #[error("{}: cannot write CSV: {source}", path.display())]
    Csv {
        /// The file (or `-` for a string).
        path: PathBuf,
        /// The cause.
        #[source]
        source: csv::Error,
    },
    /// Serialising JSON failed.
    #[error("cannot serialise the report as JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// Drawing the figures failed.
    #[error("cannot draw the figures: {0}")]
    Figures(#[from] flotilla_figures::FigureError),
}
