//! Parameter sweeps (`flotilla-repro sweep`): a grid of scenarios made by setting numeric
//! fields of one scenario file (`--set controller.kx=0.1:0.5:9`), each case run as the
//! scenario's Monte Carlo, with every case's Table 1 figures as CSV and JSON, a summary
//! of the best case per method and noise level, and heatmaps over the first two axes.
//!
//! A case is made by setting its values in the scenario's TOML document and parsing the
//! result with [`flotilla_scenario::parse`], so every case passes the same validation as a
//! file; every case is validated before any is run. The grid is the Cartesian product of
//! the axes, first axis outermost. Runs of each case are deterministic and independent of
//! the thread count ([`run_experiment`]), and nothing in the outputs depends on wall time,
//! so the same seed gives the same bytes.

use std::fmt;
use std::path::{Path, PathBuf};

use flotilla_core::sim::SimConfigError;
use flotilla_core::stats::RmsTriple;
use flotilla_figures::{ColourScale, FigureError, Format, HeatmapFigure, render_heatmap};
use flotilla_scenario::{Method, Scenario, ScenarioError};
use serde::Serialize;
use serde::ser::SerializeMap;
use thiserror::Error;

use crate::montecarlo::{RunOptions, run_experiment};

/// Most cases a sweep runs: beyond it a typo (`1:2:1000` twice) would run for days.
pub const MAX_CASES: usize = 10_000;

/// Most values on a heatmap axis: beyond it a cell is narrower than a couple of pixels.
pub const MAX_HEATMAP_VALUES: usize = 200;

/// Most heatmap slices (combinations of the axes after the first two) a sweep draws.
pub const MAX_HEATMAP_SLICES: usize = 100;

/// The Table 1 figures drawn as heatmaps: ensemble RMS x, y and θ.
const HEATMAP_METRICS: [Metric; 3] = [Metric::X, Metric::Y, Metric::Theta];

/// Interior values of `a:b:n` are rounded to this many significant digits, so the grid
/// holds the decimals a person would type (`0.15`, not `0.15000000000000002`) and a case
/// can be reproduced by writing its value in a file.
const SIGNIFICANT_DIGITS: usize = 12;

/// Why a sweep cannot be set up.
#[derive(Debug, Error)]
pub enum SweepError {
    /// A `--set PATH=SPEC` flag is malformed or names a field that cannot be swept.
    #[error("--set {flag}: {problem}")]
    BadSet {
        /// The flag's value as given.
        flag: String,
        /// What is wrong.
        problem: String,
    },
    /// No `--set` was given.
    #[error("give at least one --set PATH=SPEC")]
    NoAxes,
    /// The grid is larger than [`MAX_CASES`].
    #[error("the grid has {cases} cases, more than the {max} a sweep runs: sweep fewer values")]
    TooManyCases {
        /// Cases the axes make.
        cases: u128,
        /// [`MAX_CASES`].
        max: usize,
    },
    /// An option given beside `--set` sets the same field.
    #[error("--{option} and --set {path}=… both set `{path}`: give one of them")]
    Conflict {
        /// The option, e.g. `runs`.
        option: &'static str,
        /// The swept path.
        path: String,
    },
    /// The scenario text is not a TOML table (the scenario parser accepted it, so this is
    /// a defect, reported rather than hidden).
    #[error("{origin}: cannot read the scenario as a TOML table: {message}")]
    NotATable {
        /// The file or preset.
        origin: String,
        /// The TOML parser's message.
        message: String,
    },
    /// The base scenario itself is invalid.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// One case of the grid is not a valid scenario.
    #[error("case {case} of {cases} ({values}): {message}")]
    InvalidCase {
        /// 1-based case number, in grid order.
        case: usize,
        /// Cases in the grid.
        cases: usize,
        /// The case's values, `path = value, …`.
        values: String,
        /// The scenario parser's message, naming the field.
        message: String,
    },
    /// The heatmaps cannot be drawn for this grid.
    #[error("{0}; give --no-figures to sweep without heatmaps")]
    Figures(String),
}

fn bad_set(flag: &str, problem: impl Into<String>) -> SweepError {
    SweepError::BadSet { flag: flag.to_owned(), problem: problem.into() }
}

/// One step of a dotted TOML path: a key of a table or an index into an array.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Segment {
    Key(String),
    Index(usize),
}

impl fmt::Display for Segment {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Key(k) => f.write_str(k),
            Self::Index(i) => write!(f, "{i}"),
        }
    }
}

/// `controller.kx` → `[Key(controller), Key(kx)]`; `noise.levels.1.sigma_v` indexes the
/// array `levels`. Keys are bare TOML keys (letters, digits, `_`, `-`), as in the schema.
fn parse_path(path: &str) -> Result<Vec<Segment>, String> {
    if path.is_empty() {
        return Err("the path before `=` is empty: give a dotted field path such as controller.kx".into());
    }
    path.split('.')
        .map(|part| {
            if part.is_empty() {
                Err(format!("`{path}` has an empty part: write dotted keys such as controller.kx"))
            } else if part.bytes().all(|b| b.is_ascii_digit()) {
                part.parse().map(Segment::Index).map_err(|_| format!("index `{part}` is too large"))
            } else if part.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-') {
                Ok(Segment::Key(part.to_owned()))
            } else {
                Err(format!("`{part}` in `{path}` is not a field name (letters, digits, `_` and `-` only)"))
            }
        })
        .collect()
}

fn number(text: &str) -> Result<f64, String> {
    let text = text.trim();
    let value: f64 = text.parse().map_err(|_| format!("`{text}` is not a number"))?;
    if value.is_finite() { Ok(value) } else { Err(format!("`{text}` is not a finite number")) }
}

fn round_significant(value: f64) -> f64 {
    format!("{value:.prec$e}", prec = SIGNIFICANT_DIGITS - 1).parse().unwrap_or(value)
}

/// The values of a SPEC: `a:b:n` (n evenly spaced values from a to b inclusive; n = 1 is
/// `a` alone and needs a = b) or a comma list `a,b,c` (one value without a comma). Every
/// value is a finite number, none twice.
pub fn parse_spec(spec: &str) -> Result<Vec<f64>, String> {
    const FORMS: &str = "expected `a:b:n` (n evenly spaced values from a to b) or a comma list `a,b,c`";
    let spec = spec.trim();
    if spec.is_empty() {
        return Err(format!("no values after `=`: {FORMS}"));
    }
    let values = if spec.contains(':') {
        if spec.contains(',') {
            return Err(format!("`{spec}` mixes `:` and `,`: {FORMS}"));
        }
        let parts: Vec<&str> = spec.split(':').collect();
        let [a, b, n] = parts[..] else {
            return Err(format!("`{spec}` has {} parts: {FORMS}", parts.len()));
        };
        let (a, b) = (number(a)?, number(b)?);
        let n: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("n = `{}` in `{spec}` is not a whole number of values", n.trim()))?;
        match n {
            0 => return Err(format!("n = 0 in `{spec}`: give at least one value")),
            1 if a != b => {
                return Err(format!("n = 1 in `{spec}` gives one value, but a = {a} and b = {b} differ"));
            }
            1 => vec![a],
            n if n > MAX_CASES => {
                return Err(format!("n = {n} in `{spec}`: a sweep runs at most {MAX_CASES} cases"));
            }
            n => {
                let step = (b - a) / (n - 1) as f64;
                (0..n)
                    .map(|i| match i {
                        0 => a,
                        i if i == n - 1 => b,
                        i => round_significant(a + step * i as f64),
                    })
                    .collect()
            }
        }
    } else {
        let values = spec.split(',').map(number).collect::<Result<Vec<_>, _>>()?;
        if values.len() > MAX_CASES {
            return Err(format!("{} values: a sweep runs at most {MAX_CASES} cases", values.len()));
        }
        values
    };
    for (i, v) in values.iter().enumerate() {
        if values[..i].contains(v) {
            return Err(format!("{v} is listed twice in `{spec}`"));
        }
    }
    Ok(values)
}

/// A swept value: an integer for an integer-valued field (`runs`, `seed`), else a float.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(untagged)]
pub enum AxisValue {
    /// For an integer-valued field.
    Integer(i64),
    /// For a real-valued field.
    Float(f64),
}

impl AxisValue {
    /// The value as a number.
    #[must_use]
    pub fn as_f64(self) -> f64 {
        match self {
            Self::Integer(i) => i as f64,
            Self::Float(v) => v,
        }
    }

    fn toml(self) -> toml::Value {
        match self {
            Self::Integer(i) => toml::Value::Integer(i),
            Self::Float(v) => toml::Value::Float(v),
        }
    }
}

impl fmt::Display for AxisValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Integer(i) => write!(f, "{i}"),
            Self::Float(v) => write!(f, "{v}"),
        }
    }
}

/// One `--set`: the field's dotted path and its values, in the order given.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Axis {
    /// Dotted TOML path, e.g. `controller.kx`.
    pub path: String,
    /// The values, in the order given.
    pub values: Vec<AxisValue>,
}

/// A parsed `--set PATH=SPEC` before the scenario decides the values' type.
#[derive(Debug, Clone, PartialEq)]
struct SetFlag {
    flag: String,
    path: String,
    segments: Vec<Segment>,
    values: Vec<f64>,
}

fn parse_set(flag: &str) -> Result<SetFlag, SweepError> {
    let Some((path, spec)) = flag.split_once('=') else {
        return Err(bad_set(flag, "expected PATH=SPEC, e.g. controller.kx=0.1:0.5:9"));
    };
    let path = path.trim();
    let segments = parse_path(path).map_err(|p| bad_set(flag, p))?;
    let values = parse_spec(spec).map_err(|p| bad_set(flag, p))?;
    Ok(SetFlag { flag: flag.to_owned(), path: path.to_owned(), segments, values })
}

/// What a path holds in the scenario file.
#[derive(Debug, Clone, PartialEq)]
enum Found {
    Integer,
    Float,
    /// Not in the file (the path's tables may be missing too): the schema decides.
    Absent,
}

fn type_name(value: &toml::Value) -> &'static str {
    match value {
        toml::Value::String(_) => "a string",
        toml::Value::Integer(_) => "an integer",
        toml::Value::Float(_) => "a number",
        toml::Value::Boolean(_) => "a boolean",
        toml::Value::Datetime(_) => "a date",
        toml::Value::Array(_) => "a list",
        toml::Value::Table(_) => "a table",
    }
}

fn keys(table: &toml::Table) -> String {
    let mut keys: Vec<&str> = table.keys().map(String::as_str).collect();
    keys.sort_unstable();
    keys.join(", ")
}

fn joined(segments: &[Segment]) -> String {
    segments.iter().map(ToString::to_string).collect::<Vec<_>>().join(".")
}

/// What `path` holds in `doc`, or why it cannot hold a swept number: it names a table, a
/// list or a string; it indexes a table or keys a list; or its index is out of range.
fn find(doc: &toml::Value, path: &[Segment]) -> Result<Found, String> {
    let mut node = doc;
    for (depth, segment) in path.iter().enumerate() {
        let here =
            if depth == 0 { "the top level".to_owned() } else { format!("`{}`", joined(&path[..depth])) };
        node = match (node, segment) {
            (toml::Value::Table(table), Segment::Key(key)) => match table.get(key) {
                Some(child) => child,
                None => return Ok(Found::Absent),
            },
            (toml::Value::Array(list), Segment::Index(i)) => list.get(*i).ok_or_else(|| {
                format!(
                    "index {i} is out of range: {here} has {} entries (0 to {})",
                    list.len(),
                    list.len().max(1) - 1
                )
            })?,
            (toml::Value::Table(table), Segment::Index(i)) => {
                return Err(format!(
                    "{here} is a table, not a list: give one of its keys ({}), not index {i}",
                    keys(table)
                ));
            }
            (toml::Value::Array(list), Segment::Key(key)) => {
                return Err(format!(
                    "{here} is a list of {} entries: give an index (0 to {}), not `{key}`",
                    list.len(),
                    list.len().max(1) - 1
                ));
            }
            (other, _) => return Err(format!("{here} is {}, not a table", type_name(other))),
        };
    }
    match node {
        toml::Value::Integer(_) => Ok(Found::Integer),
        toml::Value::Float(_) => Ok(Found::Float),
        toml::Value::Table(table) => Err(format!(
            "`{}` is a table, not a number: sweep one of its fields ({})",
            joined(path),
            keys(table)
        )),
        other => Err(format!("`{}` is {}, not a number", joined(path), type_name(other))),
    }
}

/// Sets `path` in `doc` to `value`, creating missing tables on the way (the scenario
/// parser then judges whether the schema has them). `find` has vetted the path.
fn place(doc: &mut toml::Value, path: &[Segment], value: toml::Value) {
    let Some((first, rest)) = path.split_first() else {
        *doc = value;
        return;
    };
    let child = match (doc, first) {
        (toml::Value::Table(table), Segment::Key(key)) => {
            if rest.is_empty() {
                table.insert(key.clone(), value);
                return;
            }
            table.entry(key.clone()).or_insert_with(|| toml::Value::Table(toml::Table::new()))
        }
        (toml::Value::Array(list), Segment::Index(i)) => match list.get_mut(*i) {
            Some(child) => child,
            None => return,
        },
        _ => return,
    };
    place(child, rest, value);
}

/// The parser's message without the line and column, which would point into the
/// regenerated text rather than the user's file.
fn scenario_message(e: &ScenarioError) -> String {
    match e {
        ScenarioError::Parse { message, .. } => message.clone(),
        ScenarioError::Invalid { field, message, .. } => format!("{field}: {message}"),
        ScenarioError::Io { .. } => e.to_string(),
    }
}

fn parse_doc(doc: &toml::Value, origin: &str) -> Result<Scenario, String> {
    let text = toml::to_string(doc).map_err(|e| format!("cannot write the case as TOML: {e}"))?;
    flotilla_scenario::parse(&text, origin).map_err(|e| scenario_message(&e))
}

fn is_whole(v: f64) -> bool {
    // Within ±2^53 every integer is exact in an f64, and fits an i64.
    v.fract() == 0.0 && v.abs() <= 9_007_199_254_740_992.0
}

/// Whether the field takes integers or reals. A real in the file decides at once; an
/// integer or a missing field is tried as a real, then as an integer, by the parser, so
/// the schema decides (`runs = 4` is an integer field, `duration = 240` a real one).
fn axis_values(set: &SetFlag, doc: &toml::Value, origin: &str) -> Result<Axis, SweepError> {
    let found = find(doc, &set.segments).map_err(|p| bad_set(&set.flag, p))?;
    let accepts = |value: toml::Value| {
        let mut probe = doc.clone();
        place(&mut probe, &set.segments, value);
        parse_doc(&probe, origin)
    };
    let first = set.values[0];
    let integer = match found {
        Found::Float => false,
        Found::Integer => {
            // The file's own value, written as a real: accepted only by a real field.
            let current = lookup(doc, &set.segments).as_integer().map_or(0.0, |i| i as f64);
            accepts(toml::Value::Float(current)).is_err()
        }
        Found::Absent => match accepts(toml::Value::Float(first)) {
            Ok(_) => false,
            Err(as_real) => {
                if !(is_whole(first) && accepts(toml::Value::Integer(first as i64)).is_ok()) {
                    return Err(bad_set(
                        &set.flag,
                        format!(
                            "`{}` is not in the scenario file, and {} = {first} is refused: {as_real}",
                            set.path, set.path
                        ),
                    ));
                }
                true
            }
        },
    };
    let values = if integer {
        set.values
            .iter()
            .map(|&v| {
                if is_whole(v) {
                    Ok(AxisValue::Integer(v as i64))
                } else {
                    Err(bad_set(&set.flag, format!("`{}` takes whole numbers; {v} is not one", set.path)))
                }
            })
            .collect::<Result<Vec<_>, _>>()?
    } else {
        set.values.iter().map(|&v| AxisValue::Float(v)).collect()
    };
    Ok(Axis { path: set.path.clone(), values })
}

/// The value at a path `find` accepted as a number (`Integer(0)` if it vanished).
fn lookup(doc: &toml::Value, path: &[Segment]) -> toml::Value {
    let mut node = doc;
    for segment in path {
        let next = match (node, segment) {
            (toml::Value::Table(t), Segment::Key(k)) => t.get(k),
            (toml::Value::Array(a), Segment::Index(i)) => a.get(*i),
            _ => None,
        };
        match next {
            Some(n) => node = n,
            None => return toml::Value::Integer(0),
        }
    }
    node.clone()
}

/// Options that fix a field for every case, as `flotilla-repro run` has them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Overrides {
    /// Runs per method and noise level.
    pub runs: Option<std::num::NonZeroU32>,
    /// The seed.
    pub seed: Option<u64>,
}

/// One case of the grid: its values (one per axis) and its validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    /// One value per axis, in axis order.
    pub values: Vec<AxisValue>,
    /// The scenario with those values set.
    pub scenario: Scenario,
}

/// A validated grid, ready to run.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPlan {
    /// The scenario without any `--set` (with the overrides).
    pub base: Scenario,
    /// The axes, in the order given.
    pub axes: Vec<Axis>,
    /// Every case, first axis outermost.
    pub cases: Vec<Case>,
}

impl SweepPlan {
    /// Monte Carlo runs over every case, method and noise level (the progress bar's length).
    #[must_use]
    pub fn total_runs(&self) -> u64 {
        self.cases
            .iter()
            .map(|c| {
                let s = &c.scenario;
                u64::from(s.runs.get()) * (s.methods.len() * s.noise.levels.get_ref().len()) as u64
            })
            .sum()
    }
}

/// Every combination of one index per axis, the first axis outermost (the last changes
/// fastest).
fn grid_indices(lengths: &[usize]) -> Vec<Vec<usize>> {
    let total: usize = lengths.iter().product();
    (0..total)
        .map(|mut k| {
            let mut index = vec![0; lengths.len()];
            for (slot, &len) in index.iter_mut().zip(lengths).rev() {
                *slot = k % len;
                k /= len;
            }
            index
        })
        .collect()
}

fn describe(axes: &[Axis], values: &[AxisValue]) -> String {
    axes.iter().zip(values).map(|(a, v)| format!("{} = {v}", a.path)).collect::<Vec<_>>().join(", ")
}

/// Builds and validates the grid from a scenario's TOML `text` (`origin` names it in
/// errors) and the `--set` flags, in order: the base scenario, each flag's syntax, path and
/// type, duplicates and conflicts with `overrides`, the grid's size, then every case.
pub fn plan(
    text: &str,
    origin: &str,
    sets: &[String],
    overrides: Overrides,
) -> Result<SweepPlan, SweepError> {
    let mut base = flotilla_scenario::parse(text, origin)?;
    if sets.is_empty() {
        return Err(SweepError::NoAxes);
    }
    let doc = toml::Value::Table(
        text.parse::<toml::Table>()
            .map_err(|e| SweepError::NotATable { origin: origin.to_owned(), message: e.to_string() })?,
    );
    let flags = sets.iter().map(|s| parse_set(s)).collect::<Result<Vec<_>, _>>()?;
    for (i, flag) in flags.iter().enumerate() {
        if flags[..i].iter().any(|f| f.segments == flag.segments) {
            return Err(bad_set(&flag.flag, format!("`{}` is swept by an earlier --set", flag.path)));
        }
        let option = match flag.segments.as_slice() {
            [Segment::Key(k)] if k == "runs" && overrides.runs.is_some() => Some("runs"),
            [Segment::Key(k)] if k == "seed" && overrides.seed.is_some() => Some("seed"),
            _ => None,
        };
        if let Some(option) = option {
            return Err(SweepError::Conflict { option, path: flag.path.clone() });
        }
    }
    let axes = flags.iter().map(|f| axis_values(f, &doc, origin)).collect::<Result<Vec<_>, _>>()?;
    let lengths: Vec<usize> = axes.iter().map(|a| a.values.len()).collect();
    let size = lengths.iter().fold(1u128, |n, &len| n.saturating_mul(len as u128));
    if size > MAX_CASES as u128 {
        return Err(SweepError::TooManyCases { cases: size, max: MAX_CASES });
    }
    let apply = |scenario: &mut Scenario| {
        if let Some(runs) = overrides.runs {
            scenario.runs = runs;
        }
        if let Some(seed) = overrides.seed {
            scenario.seed = seed;
        }
    };
    apply(&mut base);
    let indices = grid_indices(&lengths);
    let count = indices.len();
    let mut cases = Vec::with_capacity(count);
    for (k, index) in indices.into_iter().enumerate() {
        let values: Vec<AxisValue> = axes.iter().zip(&index).map(|(a, &i)| a.values[i]).collect();
        let mut case = doc.clone();
        for (flag, value) in flags.iter().zip(&values) {
            place(&mut case, &flag.segments, value.toml());
        }
        let mut scenario = parse_doc(&case, origin).map_err(|message| SweepError::InvalidCase {
            case: k + 1,
            cases: count,
            values: describe(&axes, &values),
            message,
        })?;
        apply(&mut scenario);
        cases.push(Case { values, scenario });
    }
    Ok(SweepPlan { base, axes, cases })
}

/// One method at one noise level of one case: the figures `flotilla-repro run` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepRow {
    /// 0-based case number, in grid order.
    pub case: usize,
    /// `stable-tracking` or `ekf`.
    pub method: &'static str,
    /// Index of the noise level in the scenario.
    pub level: usize,
    /// σ on `v`, m/s.
    pub sigma_v: f64,
    /// σ on `ω`, rad/s.
    pub sigma_omega: f64,
    /// Ensemble average over runs and followers at each instant, then RMS over time.
    pub ensemble: RmsTriple,
    /// RMS over every sample of every run and follower.
    pub per_run: RmsTriple,
    /// Standard deviation across runs of each run's own RMS.
    pub per_run_std: RmsTriple,
    /// Mean NEES of the EKF; `None` for stable tracking.
    pub mean_nees: Option<f64>,
}

/// A finished sweep. Only the table figures of each case are kept (not the per-instant
/// series), so ten thousand cases fit in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepResult {
    /// The scenario's name.
    pub scenario: String,
    /// The base seed (a swept `seed` is in the rows' values).
    pub seed: u64,
    /// The base runs per case.
    pub runs: u32,
    /// The axes.
    pub axes: Vec<Axis>,
    /// Each case's values, in grid order.
    pub cases: Vec<Vec<AxisValue>>,
    /// Every case × method × noise level, cases in grid order, then as `run` orders them.
    pub rows: Vec<SweepRow>,
    /// Wall time of all the Monte Carlo runs (reported on stderr, never in files).
    pub elapsed: std::time::Duration,
}

/// Runs every case of `plan` in grid order.
pub fn run_sweep(plan: &SweepPlan, options: &RunOptions<'_>) -> Result<SweepResult, SimConfigError> {
    let mut rows = Vec::new();
    let mut elapsed = std::time::Duration::ZERO;
    for (k, case) in plan.cases.iter().enumerate() {
        let result = run_experiment(&case.scenario, options)?;
        elapsed += result.elapsed;
        rows.extend(result.cases.iter().map(|c| SweepRow {
            case: k,
            method: c.method.as_str(),
            level: c.level,
            sigma_v: c.sigma_v,
            sigma_omega: c.sigma_omega,
            ensemble: c.ensemble,
            per_run: c.per_run,
            per_run_std: c.per_run_std,
            mean_nees: c.mean_nees,
        }));
    }
    Ok(SweepResult {
        scenario: plan.base.name.clone(),
        seed: plan.base.seed,
        runs: plan.base.runs.get(),
        axes: plan.axes.clone(),
        cases: plan.cases.iter().map(|c| c.values.clone()).collect(),
        rows,
        elapsed,
    })
}

/// Columns of the CSV after the `case` column and one column per axis (named by its path).
pub const CSV_METRIC_COLUMNS: [&str; 14] = [
    "method",
    "level",
    "sigma_v",
    "sigma_omega",
    "ensemble_x_m",
    "ensemble_y_m",
    "ensemble_theta_deg",
    "per_run_x_m",
    "per_run_y_m",
    "per_run_theta_deg",
    "per_run_std_x_m",
    "per_run_std_y_m",
    "per_run_std_theta_deg",
    "mean_nees",
];

/// The CSV: a header, then one line per case × method × noise level.
pub fn csv(result: &SweepResult) -> Result<String, csv::Error> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let header =
        std::iter::once("case").chain(result.axes.iter().map(|a| a.path.as_str())).chain(CSV_METRIC_COLUMNS);
    w.write_record(header)?;
    let e = |v: f64| format!("{v:e}");
    for row in &result.rows {
        let mut record = vec![row.case.to_string()];
        record.extend(result.cases[row.case].iter().map(ToString::to_string));
        record.extend([
            row.method.to_owned(),
            row.level.to_string(),
            format!("{}", row.sigma_v),
            format!("{}", row.sigma_omega),
            e(row.ensemble.x),
            e(row.ensemble.y),
            e(row.ensemble.theta_deg),
            e(row.per_run.x),
            e(row.per_run.y),
            e(row.per_run.theta_deg),
            e(row.per_run_std.x),
            e(row.per_run_std.y),
            e(row.per_run_std.theta_deg),
            row.mean_nees.map_or(String::new(), e),
        ]);
        w.write_record(record)?;
    }
    let bytes = w.into_inner().map_err(|e| csv::Error::from(e.into_error()))?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

/// A case's values as a JSON object in axis order, `{"controller.kx": 0.1, …}`.
struct Values<'a>(&'a [Axis], &'a [AxisValue]);

impl Serialize for Values<'_> {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (axis, value) in self.0.iter().zip(self.1) {
            map.serialize_entry(&axis.path, value)?;
        }
        map.end()
    }
}

#[derive(Serialize)]
struct JsonRow<'a> {
    values: Values<'a>,
    #[serde(flatten)]
    row: &'a SweepRow,
}

#[derive(Serialize)]
struct JsonSweep<'a> {
    format_version: u32,
    tool: &'static str,
    version: &'static str,
    scenario: &'a str,
    seed: u64,
    runs: u32,
    cases: usize,
    axes: &'a [Axis],
    rows: Vec<JsonRow<'a>>,
}

/// The JSON document: the scenario, seed and runs, the axes with their values, and every
/// row with its case's values, pretty-printed.
pub fn json(result: &SweepResult) -> Result<String, serde_json::Error> {
    serde_json::to_string_pretty(&JsonSweep {
        format_version: 1,
        tool: "flotilla-repro sweep",
        version: env!("CARGO_PKG_VERSION"),
        scenario: &result.scenario,
        seed: result.seed,
        runs: result.runs,
        cases: result.cases.len(),
        axes: &result.axes,
        rows: result
            .rows
            .iter()
            .map(|row| JsonRow { values: Values(&result.axes, &result.cases[row.case]), row })
            .collect(),
    })
}

fn method_label(method: &str) -> &'static str {
    if method == Method::Ekf.as_str() { "EKF" } else { "stable tracking" }
}

fn sigma_label(v: f64, w: f64) -> String {
    if v == w { format!("σ = {v}") } else { format!("σv = {v}, σω = {w}") }
}

/// The (method, level) pairs of the rows, in row order, each once.
fn method_levels(result: &SweepResult) -> Vec<(&'static str, usize)> {
    let mut pairs: Vec<(&'static str, usize)> = Vec::new();
    for row in &result.rows {
        if !pairs.contains(&(row.method, row.level)) {
            pairs.push((row.method, row.level));
        }
    }
    pairs
}

/// The terminal summary: per method and noise level, the case with the smallest ensemble
/// RMS y (NaN never wins) and the largest, with their values.
#[must_use]
pub fn summary(result: &SweepResult) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Sweep of scenario `{}`: {} cases ({}), {} runs per case, seed {}",
        result.scenario,
        result.cases.len(),
        result.axes.iter().map(|a| format!("{} × {}", a.values.len(), a.path)).collect::<Vec<_>>().join(", "),
        result.runs,
        result.seed,
    );
    let _ = writeln!(out, "Smallest and largest ensemble RMS y per method and noise level:");
    let at_w =
        result.cases.iter().map(|v| describe(&result.axes, v).chars().count()).max().unwrap_or(2).max(2);
    let _ = writeln!(
        out,
        "{:<16} {:>16} | {:>10} {:>10} {:>9} | {:<at_w$} | {:>10} | at",
        "method", "sigma", "y best", "x", "θ°", "at", "y worst"
    );
    let _ = writeln!(out, "{}", "-".repeat(75 + 2 * at_w));
    for (method, level) in method_levels(result) {
        let rows: Vec<&SweepRow> = result
            .rows
            .iter()
            .filter(|r| r.method == method && r.level == level && !r.ensemble.y.is_nan())
            .collect();
        let sigma = result.rows.iter().find(|r| r.method == method && r.level == level);
        let sigma = sigma.map_or(String::new(), |r| sigma_label(r.sigma_v, r.sigma_omega));
        let best = rows.iter().min_by(|a, b| a.ensemble.y.total_cmp(&b.ensemble.y));
        let worst = rows.iter().max_by(|a, b| a.ensemble.y.total_cmp(&b.ensemble.y));
        let (Some(best), Some(worst)) = (best, worst) else {
            let _ = writeln!(out, "{:<16} {:>16} | no case has a value", method_label(method), sigma);
            continue;
        };
        let _ = writeln!(
            out,
            "{:<16} {:>16} | {:>10.4e} {:>10.4e} {:>9.4} | {:<at_w$} | {:>10.4e} | {}",
            method_label(method),
            sigma,
            best.ensemble.y,
            best.ensemble.x,
            best.ensemble.theta_deg,
            describe(&result.axes, &result.cases[best.case]),
            worst.ensemble.y,
            describe(&result.axes, &result.cases[worst.case]),
        );
    }
    out
}

/// One heatmap's figure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Metric {
    X,
    Y,
    Theta,
}

impl Metric {
    fn name(self) -> &'static str {
        match self {
            Self::X => "ensemble_x",
            Self::Y => "ensemble_y",
            Self::Theta => "ensemble_theta",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Self::X => "ensemble RMS x error (m)",
            Self::Y => "ensemble RMS y error (m)",
            Self::Theta => "ensemble RMS θ error (°)",
        }
    }

    fn of(self, row: &SweepRow) -> f64 {
        match self {
            Self::X => row.ensemble.x,
            Self::Y => row.ensemble.y,
            Self::Theta => row.ensemble.theta_deg,
        }
    }
}

/// Refuses, before anything runs, a grid whose heatmaps could not be drawn legibly: an
/// axis of more than [`MAX_HEATMAP_VALUES`] values, or more than [`MAX_HEATMAP_SLICES`]
/// combinations of the axes after the first two.
pub fn check_figures(axes: &[Axis]) -> Result<(), SweepError> {
    if let Some(a) = axes.iter().take(2).find(|a| a.values.len() > MAX_HEATMAP_VALUES) {
        return Err(SweepError::Figures(format!(
            "a heatmap axis holds at most {MAX_HEATMAP_VALUES} values, and {} has {}",
            a.path,
            a.values.len()
        )));
    }
    let slices: usize = axes.iter().skip(2).map(|a| a.values.len()).product();
    if slices > MAX_HEATMAP_SLICES {
        return Err(SweepError::Figures(format!(
            "the axes after the first two make {slices} combinations, each its own set of heatmaps; \
             at most {MAX_HEATMAP_SLICES} are drawn"
        )));
    }
    Ok(())
}

/// The colour scale for a heatmap's values: logarithmic when they are all positive and
/// span two decades or more (a diverging case would otherwise wash out the rest), else
/// linear.
fn colour_scale(values: impl Iterator<Item = f64>) -> ColourScale {
    let finite: Vec<f64> = values.filter(|v| v.is_finite()).collect();
    let (lo, hi) =
        finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    if lo > 0.0 && hi / lo >= 100.0 { ColourScale::Log } else { ColourScale::Linear }
}

/// A heatmap file: its stem and its figure.
type Heatmap = (String, HeatmapFigure);

/// The heatmaps of a sweep: for each slice (combination of the axes after the first two),
/// method, noise level and metric, the metric over the first axis (columns) and the second
/// (rows; one row with a single axis).
fn heatmaps(result: &SweepResult) -> Vec<Heatmap> {
    let Some(x_axis) = result.axes.first() else { return Vec::new() };
    let y_axis = result.axes.get(1);
    let rest: Vec<usize> = result.axes.iter().skip(2).map(|a| a.values.len()).collect();
    let rows_n = y_axis.map_or(1, |a| a.values.len());
    let mut out = Vec::new();
    for slice in grid_indices(&rest) {
        let fixed: Vec<(&str, AxisValue)> =
            result.axes.iter().skip(2).zip(&slice).map(|(a, &i)| (a.path.as_str(), a.values[i])).collect();
        // Case number of (column, row) in this slice: the grid is first axis outermost.
        let case_of = |col: usize, row: usize| {
            let mut k = col;
            k = k * rows_n + row;
            for (&i, &len) in slice.iter().zip(&rest) {
                k = k * len + i;
            }
            k
        };
        for (method, level) in method_levels(result) {
            let cell = |col: usize, row: usize| {
                let case = case_of(col, row);
                result.rows.iter().find(|r| r.case == case && r.method == method && r.level == level)
            };
            let Some(sigma) = cell(0, 0).map(|r| sigma_label(r.sigma_v, r.sigma_omega)) else { continue };
            for metric in HEATMAP_METRICS {
                let values: Vec<Vec<Option<f64>>> = (0..rows_n)
                    .map(|row| {
                        (0..x_axis.values.len()).map(|col| cell(col, row).map(|r| metric.of(r))).collect()
                    })
                    .collect();
                let scale = colour_scale(values.iter().flatten().flatten().copied());
                let mut stem = format!("heatmap_{method}_level{level}_{}", metric.name());
                let mut title = format!(
                    "Scenario `{}`: {}, {sigma} — {}",
                    result.scenario,
                    method_label(method),
                    metric.label()
                );
                if !fixed.is_empty() {
                    let at: Vec<String> = fixed.iter().map(|(p, v)| format!("{p} = {v}")).collect();
                    title.push_str(&format!(" at {}", at.join(", ")));
                    for (p, v) in &fixed {
                        stem.push_str(&format!("_{p}={v}"));
                    }
                }
                let figure = HeatmapFigure {
                    title,
                    x_label: x_axis.path.clone(),
                    x_values: x_axis.values.iter().map(ToString::to_string).collect(),
                    y_label: y_axis.map_or(String::new(), |a| a.path.clone()),
                    y_values: y_axis.map_or_else(
                        || vec![String::new()],
                        |a| a.values.iter().map(ToString::to_string).collect(),
                    ),
                    values,
                    value_label: metric.label().to_owned(),
                    scale,
                };
                out.push((stem, figure));
            }
        }
    }
    out
}

/// Renders every heatmap of the sweep in each format, then writes them into `dir`
/// (nothing is written unless all can be drawn); returns the paths, sorted.
pub fn draw_heatmaps(
    result: &SweepResult,
    dir: &Path,
    formats: &[Format],
) -> Result<Vec<PathBuf>, FigureError> {
    let mut files = Vec::new();
    for (stem, figure) in heatmaps(result) {
        for &format in formats {
            files
                .push((dir.join(format!("{stem}.{}", format.extension())), render_heatmap(&figure, format)?));
        }
    }
    let mut written = Vec::with_capacity(files.len());
    for (path, bytes) in files {
        std::fs::write(&path, bytes).map_err(|cause| FigureError::Io { path: path.clone(), cause })?;
        written.push(path);
    }
    written.sort();
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SCENARIO: &str = include_str!("../../../scenarios/paper-fit.toml");

    fn sets(flags: &[&str]) -> Vec<String> {
        flags.iter().map(|s| (*s).to_owned()).collect()
    }

    fn plan_of(flags: &[&str]) -> Result<SweepPlan, SweepError> {
        plan(SCENARIO, "paper-fit.toml", &sets(flags), Overrides::default())
    }

    fn problem(flags: &[&str]) -> String {
        plan_of(flags).map(|_| ()).unwrap_err().to_string()
    }

    #[test]
    fn a_range_spec_gives_n_evenly_spaced_values_with_both_ends() {
        assert_eq!(parse_spec("0.1:0.5:9").unwrap(), [0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5]);
        assert_eq!(parse_spec("1:0:3").unwrap(), [1.0, 0.5, 0.0]);
        assert_eq!(parse_spec("-1:1:2").unwrap(), [-1.0, 1.0]);
        assert_eq!(parse_spec(" 0.3 : 0.3 : 1 ").unwrap(), [0.3]);
        let tiny = parse_spec("1e-9:3e-9:3").unwrap();
        assert_eq!(tiny, [1e-9, 2e-9, 3e-9]);
    }

    #[test]
    fn a_list_spec_keeps_the_order_given() {
        assert_eq!(parse_spec("0.05,0.1,0.2").unwrap(), [0.05, 0.1, 0.2]);
        assert_eq!(parse_spec("3,-1").unwrap(), [3.0, -1.0]);
        assert_eq!(parse_spec("7").unwrap(), [7.0]);
    }

    #[test]
    fn malformed_specs_are_refused_with_the_reason() {
        for (spec, reason) in [
            ("0.1:0.5", "has 2 parts"),
            ("0.1:0.5:3:4", "has 4 parts"),
            ("0.1:0.5:0", "n = 0"),
            ("0.1:0.5:1", "n = 1 in `0.1:0.5:1` gives one value, but a = 0.1 and b = 0.5 differ"),
            ("0.1:0.5:2.5", "n = `2.5` in `0.1:0.5:2.5` is not a whole number"),
            ("0.1:0.5:-3", "is not a whole number"),
            ("0.1:0.5:20000", "at most 10000 cases"),
            ("a:1:3", "`a` is not a number"),
            ("nan,1", "`nan` is not a finite number"),
            ("0:inf:3", "`inf` is not a finite number"),
            ("0.1,,0.2", "`` is not a number"),
            ("", "no values"),
            ("0.1,0.2:3", "mixes"),
            ("0.1,0.2,0.1", "0.1 is listed twice"),
        ] {
            let e = parse_spec(spec).unwrap_err();
            assert!(e.contains(reason), "{spec}: {e}");
        }
    }

    #[test]
    fn paths_are_dotted_keys_and_indices() {
        assert_eq!(
            parse_path("noise.levels.1.sigma_v").unwrap(),
            [
                Segment::Key("noise".into()),
                Segment::Key("levels".into()),
                Segment::Index(1),
                Segment::Key("sigma_v".into())
            ]
        );
        assert!(parse_path("").is_err());
        assert!(parse_path("controller..kx").unwrap_err().contains("empty part"));
        assert!(parse_path("controller.k x").unwrap_err().contains("not a field name"));
    }

    #[test]
    fn the_grid_is_the_product_with_the_first_axis_outermost() {
        assert_eq!(grid_indices(&[2, 3]), [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]);
        assert_eq!(grid_indices(&[3]), [[0], [1], [2]]);
        let p = plan_of(&["controller.kx=0.1:0.3:3", "controller.ktheta=0.05,0.2"]).unwrap();
        let values: Vec<(f64, f64)> =
            p.cases.iter().map(|c| (c.values[0].as_f64(), c.values[1].as_f64())).collect();
        assert_eq!(values, [(0.1, 0.05), (0.1, 0.2), (0.2, 0.05), (0.2, 0.2), (0.3, 0.05), (0.3, 0.2)]);
        for c in &p.cases {
            assert_eq!(c.scenario.controller.kx.get(), c.values[0].as_f64());
            assert_eq!(c.scenario.controller.ktheta.get(), c.values[1].as_f64());
            // Everything else is the file's.
            assert_eq!(c.scenario.leader, p.base.leader);
            assert_eq!(c.scenario.noise, p.base.noise);
        }
        assert_eq!(p.total_runs(), 6 * 100 * 4);
    }

    #[test]
    fn array_entries_nested_tables_and_top_level_fields_can_be_set() {
        let p = plan_of(&["noise.levels.1.sigma_v=0.2", "leader.omega.amplitude=0.01", "dt=0.005"]).unwrap();
        let s = &p.cases[0].scenario;
        assert_eq!(s.noise.levels.get_ref()[1].sigma_v.get(), 0.2);
        assert_eq!(s.noise.levels.get_ref()[1].sigma_omega.get(), 0.1);
        assert_eq!(s.dt.get(), 0.005);
        assert!(
            matches!(s.leader.omega, flotilla_scenario::OmegaSection::Sine { amplitude, .. } if amplitude.get() == 0.01)
        );
    }

    #[test]
    fn integer_fields_get_integers_and_refuse_fractions() {
        let p = plan_of(&["runs=2:6:3", "seed=1,2"]).unwrap();
        assert_eq!(p.axes[0].values, [AxisValue::Integer(2), AxisValue::Integer(4), AxisValue::Integer(6)]);
        assert_eq!(p.cases[5].scenario.runs.get(), 6);
        assert_eq!(p.cases[5].scenario.seed, 2);
        assert!(problem(&["runs=1:4:3"]).contains("`runs` takes whole numbers; 2.5 is not one"));
        // A real field written as an integer in the file stays real.
        let text = SCENARIO.replace("duration = 240.0", "duration = 240");
        let p = plan(&text, "f", &sets(&["duration=10:15:3"]), Overrides::default()).unwrap();
        assert_eq!(
            p.axes[0].values,
            [AxisValue::Float(10.0), AxisValue::Float(12.5), AxisValue::Float(15.0)]
        );
    }

    #[test]
    fn a_field_absent_from_the_file_but_in_the_schema_can_be_set() {
        let p = plan_of(&["controller.ky=0.5,2", "transition.seconds=1", "safety.max_neighbours=3"]).unwrap();
        assert_eq!(p.cases[1].scenario.controller.ky.get(), 2.0);
        assert_eq!(p.cases[0].scenario.transition.seconds.get(), 1.0);
        assert_eq!(p.axes[2].values, [AxisValue::Integer(3)]);
        assert_eq!(p.cases[0].scenario.safety.max_neighbours, Some(3));
    }

    #[test]
    fn unknown_paths_are_refused_naming_the_path_and_the_keys() {
        let e = problem(&["controller.kp=1"]);
        assert!(e.starts_with("--set controller.kp=1: `controller.kp` is not in the scenario file"), "{e}");
        assert!(e.contains("unknown field `kp`") && e.contains("`kx`") && e.contains("`ktheta`"), "{e}");
        let e = problem(&["colour=1"]);
        assert!(e.contains("unknown field `colour`") && e.contains("`controller`"), "{e}");
        let e = problem(&["noise.levels.5.sigma_v=1"]);
        assert!(e.contains("index 5 is out of range: `noise.levels` has 2 entries (0 to 1)"), "{e}");
        let e = problem(&["noise.levels.sigma_v=1"]);
        assert!(
            e.contains("`noise.levels` is a list of 2 entries: give an index (0 to 1), not `sigma_v`"),
            "{e}"
        );
        let e = problem(&["controller.0=1"]);
        assert!(e.contains("`controller` is a table, not a list"), "{e}");
    }

    #[test]
    fn tables_strings_and_nested_non_tables_are_refused() {
        let e = problem(&["controller=1"]);
        assert_eq!(
            e,
            "--set controller=1: `controller` is a table, not a number: sweep one of its fields \
             (ktheta, kx, law, reference)"
        );
        assert!(problem(&["integrator=1"]).contains("`integrator` is a string, not a number"));
        assert!(problem(&["dt.x=1"]).contains("`dt` is a number, not a table"));
    }

    #[test]
    fn duplicates_conflicts_and_size_are_refused() {
        let e = problem(&["controller.kx=0.1", "controller.kx=0.2"]);
        assert_eq!(e, "--set controller.kx=0.2: `controller.kx` is swept by an earlier --set");
        let o = Overrides { runs: std::num::NonZeroU32::new(3), seed: None };
        let e = plan(SCENARIO, "f", &sets(&["runs=1,2"]), o).unwrap_err();
        assert!(matches!(e, SweepError::Conflict { option: "runs", ref path } if path == "runs"), "{e}");
        let e = problem(&["controller.kx=0:1:200", "controller.ktheta=0:1:200"]);
        assert_eq!(e, "the grid has 40000 cases, more than the 10000 a sweep runs: sweep fewer values");
        assert!(matches!(plan_of(&[]), Err(SweepError::NoAxes)));
        assert!(problem(&["controller.kx"]).contains("expected PATH=SPEC"));
        assert!(
            problem(&["controller.kx=0.1:0.5"])
                .starts_with("--set controller.kx=0.1:0.5: `0.1:0.5` has 2 parts")
        );
    }

    #[test]
    fn every_case_is_validated_and_a_bad_one_is_named() {
        let e = problem(&["controller.ktheta=0.1,0.2", "controller.kx=0.1,-0.1"]);
        assert_eq!(
            e,
            "case 2 of 4 (controller.ktheta = 0.1, controller.kx = -0.1): controller.kx: expected a finite \
             number, 0 or more, got -0.1"
        );
        // A cross-field check: the duration must be whole steps of dt.
        let e = problem(&["dt=0.01,0.07"]);
        assert!(e.starts_with("case 2 of 2 (dt = 0.07): duration: "), "{e}");
        // The base file's own errors keep its line numbers.
        let broken = SCENARIO.replace("kx = 0.28", "kx = -0.28");
        let e = plan(&broken, "x.toml", &sets(&["dt=0.01"]), Overrides::default()).unwrap_err().to_string();
        assert!(e.starts_with("x.toml:"), "{e}");
    }

    #[test]
    fn overrides_apply_to_every_case() {
        let o = Overrides { runs: std::num::NonZeroU32::new(3), seed: Some(u64::MAX) };
        let p = plan(SCENARIO, "f", &sets(&["controller.kx=0.1,0.2"]), o).unwrap();
        assert!(p.cases.iter().all(|c| c.scenario.runs.get() == 3 && c.scenario.seed == u64::MAX));
        assert_eq!(p.base.seed, u64::MAX);
    }

    fn tiny_result() -> SweepResult {
        let text = SCENARIO.replace("runs = 100", "runs = 2").replace("duration = 240.0", "duration = 0.5");
        let p = plan(
            &text,
            "f",
            &sets(&["controller.kx=0.1,0.2", "controller.ktheta=0.1,0.2,0.3"]),
            Overrides::default(),
        )
        .unwrap();
        run_sweep(&p, &RunOptions::default()).unwrap()
    }

    #[test]
    fn outputs_have_a_row_per_case_method_and_level() {
        let r = tiny_result();
        assert_eq!(r.rows.len(), 6 * 2 * 2);
        let csv = csv(&r).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 1 + 24);
        assert!(
            lines[0].starts_with("case,controller.kx,controller.ktheta,method,level,sigma_v"),
            "{}",
            lines[0]
        );
        assert!(lines[1].starts_with("0,0.1,0.1,stable-tracking,0,0.01,0.01,"), "{}", lines[1]);
        assert!(lines[24].starts_with("5,0.2,0.3,ekf,1,"), "{}", lines[24]);
        // mean NEES is empty for stable tracking only.
        assert!(lines[1].ends_with(','), "{}", lines[1]);
        assert!(!lines[24].ends_with(','), "{}", lines[24]);
        let json: serde_json::Value = serde_json::from_str(&json(&r).unwrap()).unwrap();
        assert_eq!(json["cases"], 6);
        assert_eq!(json["axes"][1]["values"], serde_json::json!([0.1, 0.2, 0.3]));
        assert_eq!(json["rows"][23]["values"]["controller.ktheta"], 0.3);
        assert_eq!(json["rows"][0]["mean_nees"], serde_json::Value::Null);
        let s = summary(&r);
        assert_eq!(
            s.lines().filter(|l| l.starts_with("stable tracking") || l.starts_with("EKF")).count(),
            4,
            "{s}"
        );
    }

    #[test]
    fn heatmaps_cover_every_method_level_and_metric_with_cells_from_their_case() {
        let r = tiny_result();
        let maps = heatmaps(&r);
        assert_eq!(maps.len(), 2 * 2 * 3);
        let (stem, fig) = &maps[1];
        assert_eq!(stem, "heatmap_stable-tracking_level0_ensemble_y");
        assert_eq!((fig.x_values.len(), fig.y_values.len()), (2, 3));
        assert_eq!(fig.x_label, "controller.kx");
        // Column 1 (kx = 0.2), row 2 (ktheta = 0.3) is case 5.
        let row =
            r.rows.iter().find(|row| row.case == 5 && row.method == "stable-tracking" && row.level == 0);
        assert_eq!(fig.values[2][1], row.map(|row| row.ensemble.y));
    }

    #[test]
    fn slices_beyond_two_axes_are_named_and_limited() {
        let text = SCENARIO.replace("runs = 100", "runs = 1").replace("duration = 240.0", "duration = 0.1");
        let p =
            plan(&text, "f", &sets(&["controller.kx=0.1,0.2", "dt=0.01", "seed=1,2"]), Overrides::default())
                .unwrap();
        let maps = heatmaps(&run_sweep(&p, &RunOptions::default()).unwrap());
        assert_eq!(maps.len(), 2 * 2 * 2 * 3);
        assert_eq!(maps[12].0, "heatmap_stable-tracking_level0_ensemble_x_seed=2");
        assert!(maps[12].1.title.ends_with("at seed = 2"), "{}", maps[12].1.title);
        let axis = |n: usize| Axis {
            path: "a".into(),
            values: (0..n).map(|i| AxisValue::Integer(i as i64)).collect(),
        };
        assert!(check_figures(&[axis(2), axis(2), axis(11), axis(10)]).is_err());
        assert!(check_figures(&[axis(201)]).is_err());
        assert!(check_figures(&[axis(200), axis(2), axis(100)]).is_ok());
    }
}
