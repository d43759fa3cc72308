//! The run a recording describes, from the file alone: its `flotilla.run` metadata and the
//! scenario attached to it. What `play` tells the fleet and what `replay` re-simulates.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use flotilla_core::sim::Method;
use flotilla_proto::ClockMode;
use flotilla_scenario::Scenario;

use crate::reader::Visitor;

/// What a file holds of its run, as read (the first `flotilla.run` record and the first
/// TOML attachment); [`RecordedRun::resolve`] checks it.
#[derive(Debug, Clone, Default)]
pub struct RecordedRun {
    run: Option<BTreeMap<String, String>>,
    scenario: Option<(String, String)>,
}

/// A recording's run, checked.
#[derive(Debug, Clone)]
pub struct RunFacts {
    /// The scenario, parsed from the attachment.
    pub scenario: Scenario,
    /// Its TOML text.
    pub scenario_toml: String,
    /// Where the plant read it (`scenario_source`, else the attachment's name).
    pub scenario_source: String,
    /// The controller.
    pub method: Method,
    /// The noise level's index.
    pub level: usize,
    /// The Monte Carlo run index.
    pub run: u64,
    /// Lockstep or real time.
    pub mode: ClockMode,
    /// Ticks the plant played (0: until stopped).
    pub total_ticks: u64,
}

impl Visitor for RecordedRun {
    fn metadata(&mut self, name: &str, fields: &BTreeMap<String, String>) {
        if name == flotilla_record::RUN_METADATA && self.run.is_none() {
            self.run = Some(fields.clone());
        }
    }

    fn attachment(&mut self, name: &str, media_type: &str, data: &[u8]) {
        if media_type == flotilla_record::TOML_MEDIA_TYPE && self.scenario.is_none() {
            self.scenario = Some((name.to_owned(), String::from_utf8_lossy(data).into_owned()));
        }
    }
}

impl RecordedRun {
    /// The run, every field checked; errors name the file `path` and the field.
    pub fn resolve(&self, path: &Path) -> Result<RunFacts> {
        let shown = path.display();
        let run = self
            .run
            .as_ref()
            .with_context(|| format!("{shown}: no `{}` metadata", flotilla_record::RUN_METADATA))?;
        let (name, text) =
            self.scenario.as_ref().with_context(|| format!("{shown}: no scenario attachment"))?;
        let field = |key: &str| {
            run.get(key).with_context(|| format!("{shown}: `{key}` missing from the run metadata"))
        };
        let number = |key: &str| -> Result<u64> {
            field(key)?
                .parse()
                .with_context(|| format!("{shown}: `{key}` in the run metadata is not a whole number"))
        };
        let method = field("method")?;
        let method = Method::ALL
            .into_iter()
            .find(|m| m.as_str() == method)
            .with_context(|| format!("{shown}: unknown method `{method}` in the run metadata"))?;
        let mode = match field("clock_mode")?.as_str() {
            "lockstep" => ClockMode::Lockstep,
            "real-time" => ClockMode::RealTime,
            other => bail!("{shown}: unknown clock_mode `{other}` in the run metadata"),
        };
        let source = run.get("scenario_source").cloned().unwrap_or_else(|| name.clone());
        let scenario = flotilla_scenario::parse(text, &source)
            .with_context(|| format!("{shown}: the attached scenario"))?;
        Ok(RunFacts {
            scenario,
            scenario_toml: text.clone(),
            scenario_source: source,
            method,
            level: usize::try_from(number("noise_level")?).context("noise_level")?,
            run: number("run")?,
            mode,
            total_ticks: number("total_ticks")?,
        })
    }
}
