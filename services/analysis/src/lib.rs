//! Batch analysis of Flotilla MCAP recordings: the numbers and pictures of the paper from
//! what a fleet actually did.
//!
//! - [`reader`]: one file read in order, streaming (bounded memory), decoding only the
//!   `/robot/<id>/error` and `/robot/<id>/state` topics; a file cut short by a crash is
//!   read up to its last complete record, with a warning.
//! - [`report`]: [`analyse`] reduces files per method × noise level and per follower:
//!   per-run and ensemble RMS (core's [`flotilla_core::stats`]), max and final error,
//!   convergence time, minimum distance between robots, and the paper's Table 1 beside
//!   ours where it has the row.
//! - [`format`]: the report as a terminal table, Markdown, JSON and CSV (fields documented
//!   there).
//! - [`export`]: trajectories (CSV, TUM) and waypoints per robot.
//! - [`plot`]: Figures 2–5 through `flotilla-figures`.
//! - [`series`]: per-tick sums in memory proportional to the samples, whatever their ticks.
//! - [`safety`]: how close the robots came against the safety distance `2r`, from the
//!   states (the report's per-file `safety` section) and from the plant's live
//!   `separation` messages (`serve`).
//! - [`bench`]: the report's throughput beside the `mcap` crate's raw read.
//!
//! No networking and no async: the live analysis service will feed the same reductions.

pub mod bench;
pub mod error;
pub mod export;
pub mod format;
pub mod live;
pub mod play;
pub mod plot;
pub mod reader;
pub mod recorded_run;
pub mod replay;
pub mod report;
pub mod safety;
pub mod series;

pub use error::AnalysisError;
pub use export::export;
pub use plot::plot;
pub use reader::{ReadSummary, Truncation, Visitor, read_recording};
pub use report::{AxisReport, FileReport, GroupReport, PaperComparison, Report, ReportOptions, analyse};
