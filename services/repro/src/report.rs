//! Table 1 beside the paper's values: as a terminal table, JSON and CSV.
//!
//! The JSON and CSV fields are documented in the README ("Output files"); keep the two in
//! step.

use std::fmt::Write as _;

use flotilla_core::stats::RmsTriple;
use flotilla_scenario::{Aggregation, Method, paper};
use serde::Serialize;

use crate::montecarlo::{CaseResult, ExperimentResult};

/// One row of the reproduced Table 1.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableRow {
    /// `stable-tracking` or `ekf`.
    pub method: &'static str,
    /// σ on `v`, m/s.
    pub sigma_v: f64,
    /// σ on `ω`, rad/s.
    pub sigma_omega: f64,
    /// `ensemble` or `per-run`.
    pub aggregation: Aggregation,
    /// Our RMS (x, y in metres; θ in degrees).
    pub ours: RmsTriple,
    /// The paper's, when it has this row.
    pub paper: Option<RmsTriple>,
    /// Ours divided by the paper's, per axis.
    pub ratio: Option<RmsTriple>,
}

fn ratio(a: &RmsTriple, b: &RmsTriple) -> RmsTriple {
    RmsTriple { x: a.x / b.x, y: a.y / b.y, theta_deg: a.theta_deg / b.theta_deg }
}

fn row(case: &CaseResult, aggregation: Aggregation) -> TableRow {
    let ours = case.aggregated(aggregation);
    let paper = paper::row(case.method, case.sigma_v, case.sigma_omega).map(|p| RmsTriple {
        x: p.x,
        y: p.y,
        theta_deg: p.theta_deg,
    });
    TableRow {
        method: case.method.as_str(),
        sigma_v: case.sigma_v,
        sigma_omega: case.sigma_omega,
        aggregation,
        ours,
        ratio: paper.as_ref().map(|p| ratio(&ours, p)),
        paper,
    }
}

/// The rows of the table under one aggregation, in case order.
#[must_use]
pub fn rows(result: &ExperimentResult, aggregation: Aggregation) -> Vec<TableRow> {
    result.cases.iter().map(|c| row(c, aggregation)).collect()
}

fn method_label(method: &str) -> &'static str {
    if method == Method::Ekf.as_str() { "EKF" } else { "stable tracking" }
}

/// The terminal table: the scenario's aggregation, ours beside the paper's with ratios,
/// then the other aggregation and per-case diagnostics.
#[must_use]
pub fn text_table(result: &ExperimentResult) -> String {
    let mut out = String::new();
    let primary = result.aggregation;
    let other = match primary {
        Aggregation::Ensemble => Aggregation::PerRun,
        Aggregation::PerRun => Aggregation::Ensemble,
    };
    let _ = writeln!(
        out,
        "Table 1, scenario `{}`: {} runs x {} s, dt = {} s, {} followers, seed {}; aggregation: {}",
        result.scenario,
        result.runs,
        result.ticks as f64 * result.dt,
        result.dt,
        result.followers,
        result.seed,
        primary.as_str(),
    );
    let _ = writeln!(
        out,
        "{:<16} {:>6} | {:>10} {:>10} {:>6} | {:>10} {:>10} {:>6} | {:>9} {:>9} {:>9} |",
        "method",
        "sigma",
        "x ours",
        "x paper",
        "ratio",
        "y ours",
        "y paper",
        "ratio",
        "θ° ours",
        "θ° paper",
        "ratio"
    );
    let _ = writeln!(out, "{}", "-".repeat(118));
    let fmt_opt = |v: Option<f64>, prec: usize| match v {
        Some(v) if prec == 0 => format!("{v:.4e}"),
        Some(v) => format!("{v:.prec$}"),
        None => "-".to_owned(),
    };
    for r in rows(result, primary) {
        let sigma = if r.sigma_v == r.sigma_omega {
            format!("{}", r.sigma_v)
        } else {
            format!("{}/{}", r.sigma_v, r.sigma_omega)
        };
        let p = r.paper;
        let q = r.ratio;
        let _ = writeln!(
            out,
            "{:<16} {:>6} | {:>10.4e} {:>10} {:>6} | {:>10.4e} {:>10} {:>6} | {:>9.4} {:>9} {:>9} |",
            method_label(r.method),
            sigma,
            r.ours.x,
            fmt_opt(p.map(|p| p.x), 0),
            fmt_opt(q.map(|q| q.x), 2),
            r.ours.y,
            fmt_opt(p.map(|p| p.y), 0),
            fmt_opt(q.map(|q| q.y), 2),
            r.ours.theta_deg,
            fmt_opt(p.map(|p| p.theta_deg), 4),
            fmt_opt(q.map(|q| q.theta_deg), 2),
        );
    }
    let _ = writeln!(out, "\nOther aggregation ({}), and diagnostics:", other.as_str());
    let _ = writeln!(
        out,
        "{:<16} {:>6} | {:>10} {:>10} {:>9} | {:>10} | {:>9}",
        "method", "sigma", "x", "y", "θ°", "±run std x", "EKF NEES"
    );
    for (r, case) in rows(result, other).iter().zip(&result.cases) {
        let _ = writeln!(
            out,
            "{:<16} {:>6} | {:>10.4e} {:>10.4e} {:>9.4} | {:>10.2e} | {:>9}",
            method_label(r.method),
            r.sigma_v,
            r.ours.x,
            r.ours.y,
            r.ours.theta_deg,
            case.per_run_std.x,
            case.mean_nees.map_or("-".to_owned(), |n| format!("{n:.2}")),
        );
    }
    out
}

/// The JSON document: the scenario, both aggregations' rows, and every case in full.
#[derive(Debug, Serialize)]
pub struct JsonReport<'a> {
    /// Version of this document's layout.
    pub format_version: u32,
    /// Scenario name.
    pub scenario: &'a str,
    /// Seed.
    pub seed: u64,
    /// Runs per case.
    pub runs: u32,
    /// Step, seconds.
    pub dt: f64,
    /// Ticks per run.
    pub ticks: u64,
    /// Followers.
    pub followers: usize,
    /// The aggregation the scenario selects.
    pub aggregation: Aggregation,
    /// Rows under the selected aggregation.
    pub table: Vec<TableRow>,
    /// Rows under both aggregations.
    pub table_all: Vec<TableRow>,
    /// Every case, with per-follower figures and EKF NEES.
    pub cases: &'a [CaseResult],
}

/// The JSON report, pretty-printed.
pub fn json(result: &ExperimentResult) -> Result<String, serde_json::Error> {
    let mut all = rows(result, Aggregation::Ensemble);
    all.extend(rows(result, Aggregation::PerRun));
    serde_json::to_string_pretty(&JsonReport {
        format_version: 1,
        scenario: &result.scenario,
        seed: result.seed,
        runs: result.runs,
        dt: result.dt,
        ticks: result.ticks,
        followers: result.followers,
        aggregation: result.aggregation,
        table: rows(result, result.aggregation),
        table_all: all,
        cases: &result.cases,
    })
}

/// Column names of the CSV, in order.
pub const CSV_HEADER: [&str; 15] = [
    "scenario",
    "method",
    "sigma_v",
    "sigma_omega",
    "aggregation",
    "rms_x_m",
    "rms_y_m",
    "rms_theta_deg",
    "paper_x_m",
    "paper_y_m",
    "paper_theta_deg",
    "ratio_x",
    "ratio_y",
    "ratio_theta",
    "mean_nees",
];

/// The CSV: one line per case and aggregation (both aggregations), header first.
pub fn csv(result: &ExperimentResult) -> Result<String, csv::Error> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(CSV_HEADER)?;
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:e}"));
    for aggregation in [Aggregation::Ensemble, Aggregation::PerRun] {
        for (r, case) in rows(result, aggregation).iter().zip(&result.cases) {
            w.write_record([
                result.scenario.clone(),
                r.method.to_owned(),
                format!("{}", r.sigma_v),
                format!("{}", r.sigma_omega),
                aggregation.as_str().to_owned(),
                format!("{:e}", r.ours.x),
                format!("{:e}", r.ours.y),
                format!("{:e}", r.ours.theta_deg),
                opt(r.paper.map(|p| p.x)),
                opt(r.paper.map(|p| p.y)),
                opt(r.paper.map(|p| p.theta_deg)),
                opt(r.ratio.map(|p| p.x)),
                opt(r.ratio.map(|p| p.y)),
                opt(r.ratio.map(|p| p.theta_deg)),
                opt(case.mean_nees),
            ])?;
        }
    }
    let bytes = w.into_inner().map_err(|e| csv::Error::from(e.into_error()))?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}
