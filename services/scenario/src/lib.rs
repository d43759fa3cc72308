//! Scenario files: everything an experiment chooses, as TOML.
//!
//! Every choice the paper leaves open is a field: step, integrator, gains and
//! law form, reference velocity, noise levels and scaling, the leader's turn profile, where
//! followers start, duration, runs, seed, aggregation, and the EKF's measurement model,
//! rate, latency and noise, and the robots' actuator limits (`[robot]`). Unknown fields are rejected, and every error names the file,
//! line and field: `paper.toml:12:6: leader.speed: expected a finite number, got nan`.
//!
//! A formation is listed follower by follower, or generated from a shape, a count and a
//! spacing (`[formation.generate]`, [`flotilla_core::layout`]).
//!
//! [`presets`] holds the shipped scenarios (`paper-printed`, `paper-fit`, and the large
//! fleets `fleet-100` and `fleet-1000`); [`paper`] the paper's Table 1 to compare against.

pub mod paper;
pub mod presets;
mod schema;
mod units;

use std::path::Path;

pub use flotilla_core::sim::Method;
pub use flotilla_core::stats::Aggregation;
pub use schema::{
    ControllerSection, EkfSection, FollowerEntry, FormationSection, GenerateSection, LeaderSection,
    MeasurementSection, NoiseLevel, NoiseSection, OmegaSection, PoseEntry, RobotSection, Scenario, ShapeName,
    StartSection,
};
pub use units::{Finite, NonNegative, Positive};

use thiserror::Error;

/// Why a scenario could not be loaded.
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{origin}: cannot read: {cause}")]
    Io {
        /// The file.
        origin: String,
        /// The I/O error. Told in the message, so not a `source()`: a caller printing the
        /// chain (`{e:#}`) names it once.
        cause: std::io::Error,
    },
    /// The text is not valid TOML, or a field is missing, unknown or out of range.
    #[error("{origin}:{line}:{column}: {message}")]
    Parse {
        /// The file (or preset) the text came from.
        origin: String,
        /// 1-based line of the offending value.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What is wrong, naming the field.
        message: String,
    },
    /// The fields parse but do not make a runnable experiment together.
    #[error("{origin}:{line}:{column}: {field}: {message}")]
    Invalid {
        /// The file (or preset).
        origin: String,
        /// 1-based line of the section at fault.
        line: usize,
        /// 1-based column.
        column: usize,
        /// The field or section at fault.
        field: String,
        /// What is wrong.
        message: String,
    },
}

/// 1-based line and column of a byte offset in `text`.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rfind('\n').map_or(before.len(), |nl| before.len() - nl - 1) + 1;
    (line, column)
}

/// The dotted name of the field whose value starts at `offset`: the last `[section]`
/// header above it and the nearest `key =` before it on its line (`None` at a header or
/// for a whole table, where toml's own message already names the field).
fn field_at(text: &str, offset: usize) -> Option<String> {
    let offset = offset.min(text.len());
    let line_start = text[..offset].rfind('\n').map_or(0, |i| i + 1);
    let before = &text[line_start..offset];
    let eq = before.rfind('=')?;
    let key = before[..eq].trim_end();
    let key = key.rsplit(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == '-')).next()?;
    if key.is_empty() {
        return None;
    }
    let section = text[..line_start].lines().rev().find_map(|l| {
        let l = l.trim();
        l.starts_with('[').then(|| l.trim_matches(|c| c == '[' || c == ']').trim().to_owned())
    });
    Some(match section {
        Some(section) => format!("{section}.{key}"),
        None => key.to_owned(),
    })
}

/// Parses and validates a scenario from TOML text; `origin` names it in errors.
pub fn parse(text: &str, origin: &str) -> Result<Scenario, ScenarioError> {
    let scenario: Scenario = toml::from_str(text).map_err(|e| {
        let start = e.span().map_or(0, |s| s.start);
        let (line, column) = line_column(text, start);
        let message = e.message().trim();
        let message = match field_at(text, start) {
            Some(field) => format!("{field}: {message}"),
            None => message.to_owned(),
        };
        ScenarioError::Parse { origin: origin.to_owned(), line, column, message }
    })?;
    scenario.check().map_err(|fault| {
        let (line, column) = line_column(text, fault.offset);
        ScenarioError::Invalid {
            origin: origin.to_owned(),
            line,
            column,
            field: fault.field,
            message: fault.message,
        }
    })?;
    Ok(scenario)
}

/// Reads, parses and validates a scenario file.
pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
    let origin = path.display().to_string();
    let text =
        std::fs::read_to_string(path).map_err(|cause| ScenarioError::Io { origin: origin.clone(), cause })?;
    parse(&text, &origin)
}

#[cfg(test)]
mod tests;
