//! The paper's simulation section, reproduced in-process: a scenario's Monte Carlo for
//! every method and noise level ([`montecarlo`]), Table 1 beside the paper's values
//! ([`report`]), Figures 2–5 ([`figures`]), the throughput benchmark ([`bench`]), the
//! formation-switch experiment with the safety filter off and on ([`switches`]) and
//! parameter sweeps over any numeric field of a scenario, with heatmaps ([`sweep`]).
//!
//! Runs are spread over threads by rayon in fixed chunks and reduced in run order, so the
//! result is bit-identical whatever the thread count.

pub mod bench;
pub mod figures;
pub mod montecarlo;
pub mod report;
pub mod sweep;
pub mod switches;

pub use montecarlo::{CaseResult, Engine, ExperimentResult, RunOptions, run_experiment};
