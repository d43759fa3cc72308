//! The report as a terminal table, Markdown, JSON or CSV.
//!
//! JSON (`format_version` 1) is the [`Report`] serialised: `convergence_threshold_m`;
//! `files` (per file: `path`, `scenario`, `method`, `sigma_v`, `sigma_omega`, `run`,
//! `messages`, `error_samples`, `state_samples`, `followers`, `robots`, `truncated` —
//! `null` or `{ file_bytes, reason }` —, `last_sim_time_s`, `min_distance_m`, `safety` —
//! `{ radius, min_distance, min_tick, min_pair: [a, b], seconds_below, violations, pairs }`,
//! `pairs` each `{ robot_a, robot_b, min_distance, seconds_below, violations }`, every pair
//! that came closer than `2r`, closest first, then by names; metres and seconds; `null`s
//! when no tick had two robots —, `events` —
//! each `{ tick, time_s, kind, subject, role, formation_epoch, detail }` —,
//! `events_not_listed`, `gaps` — `null` when the file has no gap record (its recorder was
//! killed), else `{ topic: samples lost }` from the recorder's sequence numbers —); `groups` (per
//! method × noise level: `method`, `sigma_v`, `sigma_omega`, `files`, `dt`, `ticks`,
//! `followers` and `overall` — each `{ id, samples, per_run, ensemble, max_abs,
//! final_error, convergence_time_s, unconverged }` where every triple is
//! `{ x, y, theta_deg }` —, `min_distance_m`, `paper` — `null` or `{ paper,
//! ensemble_ratio, per_run_ratio }`, `paper_left_out` — `null` or why a group with
//! Table 1's method and σ is not compared —); `warnings`.
//!
//! CSV: header [`CSV_HEADER`]; one line per group and follower, then the group's `all`
//! line; x, y in metres, θ in degrees, times in seconds; empty cells for unknown values
//! (σ, convergence when a run never settles, the paper's columns when it has no such row or
//! leaves it out).

use std::fmt::Write as _;

use flotilla_core::sim::Method;
use flotilla_core::stats::RmsTriple;

use crate::error::AnalysisError;
use crate::report::{AxisReport, FileReport, GroupReport, Report};

/// Column names of the CSV, in order.
pub const CSV_HEADER: [&str; 30] = [
    "method",
    "sigma_v",
    "sigma_omega",
    "files",
    "follower",
    "samples",
    "per_run_x_m",
    "per_run_y_m",
    "per_run_theta_deg",
    "ensemble_x_m",
    "ensemble_y_m",
    "ensemble_theta_deg",
    "max_x_m",
    "max_y_m",
    "max_theta_deg",
    "final_x_m",
    "final_y_m",
    "final_theta_deg",
    "convergence_s",
    "unconverged",
    "min_distance_m",
    "paper_x_m",
    "paper_y_m",
    "paper_theta_deg",
    "ratio_ensemble_x",
    "ratio_ensemble_y",
    "ratio_ensemble_theta",
    "ratio_per_run_x",
    "ratio_per_run_y",
    "ratio_per_run_theta",
];

fn method_label(method: Option<Method>) -> &'static str {
    match method {
        Some(Method::Ekf) => "EKF",
        Some(Method::StableTracking) => "stable tracking",
        None => "unknown",
    }
}

fn sigma_label(g: &GroupReport) -> String {
    match (g.sigma_v, g.sigma_omega) {
        (Some(v), Some(w)) if v == w => format!("{v}"),
        (Some(v), Some(w)) => format!("{v}/{w}"),
        (Some(v), None) => format!("{v}/?"),
        (None, Some(w)) => format!("?/{w}"),
        (None, None) => "?".to_owned(),
    }
}

fn opt(v: Option<f64>, f: impl Fn(f64) -> String) -> String {
    v.map_or_else(|| "-".to_owned(), f)
}

fn group_title(g: &GroupReport) -> String {
    format!(
        "{}, σ = {}: {} file(s), {} ticks, dt = {}, min distance between robots {}",
        method_label(g.method),
        sigma_label(g),
        g.files.len(),
        g.ticks,
        opt(g.dt, |v| format!("{v} s")),
        opt(g.min_distance_m, |v| format!("{v:.4} m")),
    )
}

/// The cells of one follower line (or `all`).
fn cells(a: &AxisReport) -> Vec<String> {
    let e = |v: f64| format!("{v:.4e}");
    let d = |v: f64| format!("{v:.4}");
    vec![
        a.id.clone(),
        a.samples.to_string(),
        e(a.per_run.x),
        e(a.per_run.y),
        d(a.per_run.theta_deg),
        e(a.ensemble.x),
        e(a.ensemble.y),
        d(a.ensemble.theta_deg),
        e(a.max_abs.x),
        e(a.max_abs.y),
        d(a.max_abs.theta_deg),
        e(a.final_error.x),
        e(a.final_error.y),
        d(a.final_error.theta_deg),
        match a.convergence_time_s {
            Some(t) => format!("{t:.2}"),
            None => format!("never ({})", a.unconverged),
        },
    ]
}

const COLUMNS: [&str; 15] = [
    "follower",
    "samples",
    "per-run x",
    "per-run y",
    "per-run θ°",
    "ens. x",
    "ens. y",
    "ens. θ°",
    "max x",
    "max y",
    "max θ°",
    "final x",
    "final y",
    "final θ°",
    "settled s",
];

/// Rows of the paper comparison: one per group that matches a row of Table 1.
fn paper_rows(report: &Report) -> Vec<[String; 11]> {
    let mut rows = Vec::new();
    for g in &report.groups {
        let Some(p) = &g.paper else { continue };
        for (name, ours, r) in [
            ("ensemble", g.overall.ensemble, p.ensemble_ratio),
            ("per-run", g.overall.per_run, p.per_run_ratio),
        ] {
            rows.push([
                format!("{} {}", method_label(g.method), name),
                sigma_label(g),
                format!("{:.4e}", ours.x),
                format!("{:.4e}", p.paper.x),
                format!("{:.2}", r.x),
                format!("{:.4e}", ours.y),
                format!("{:.4e}", p.paper.y),
                format!("{:.2}", r.y),
                format!("{:.4}", ours.theta_deg),
                format!("{:.4}", p.paper.theta_deg),
                format!("{:.2}", r.theta_deg),
            ]);
        }
    }
    rows
}

const PAPER_COLUMNS: [&str; 11] = [
    "method",
    "σ",
    "x ours",
    "x paper",
    "ratio",
    "y ours",
    "y paper",
    "ratio",
    "θ° ours",
    "θ° paper",
    "ratio",
];

const EVENT_COLUMNS: [&str; 6] = ["t (s)", "tick", "epoch", "event", "about", "detail"];

const SAFETY_COLUMNS: [&str; 4] = ["pair", "min distance m", "seconds below", "violations"];

/// Pairs of a file's safety section shown in the text and Markdown (JSON has them all).
pub const SAFETY_PAIRS_SHOWN: usize = 20;

/// The safety section's title and summary line of one file.
fn safety_lines(f: &FileReport) -> (String, String) {
    let s = &f.safety;
    let title = format!(
        "Safety of {}: r = {} m ({}), pairs closer than 2r = {} m",
        f.path,
        s.radius,
        s.radius_source.words(),
        2.0 * s.radius
    );
    let closest = match (s.min_distance, s.min_tick, &s.min_pair) {
        (Some(d), Some(k), Some([a, b])) => format!("closest {d:.4} m at tick {k} ({a}–{b})"),
        _ => "closest: no tick with two robots".to_owned(),
    };
    let summary = format!(
        "{closest}; {:.2} s with a pair closer than 2r; {} violation(s) by {} pair(s)",
        s.seconds_below,
        s.violations,
        s.pairs.len() as u64 + s.pairs_not_listed
    );
    (title, summary)
}

/// Aligned columns: numbers to the right; the first column, and the last `left_tail` ones
/// (words, such as an event's reason), to the left.
fn aligned(out: &mut String, header: &[&str], rows: &[Vec<String>], left_tail: usize) {
    let mut widths: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
    for row in rows {
        for (w, c) in widths.iter_mut().zip(row) {
            *w = (*w).max(c.chars().count());
        }
    }
    let line = |cells: Vec<String>| {
        cells
            .iter()
            .zip(&widths)
            .enumerate()
            .map(|(i, (c, w))| {
                let pad = w.saturating_sub(c.chars().count());
                if i == 0 || i + left_tail >= widths.len() {
                    format!("{c}{}", " ".repeat(pad))
                } else {
                    format!("{}{c}", " ".repeat(pad))
                }
            })
            .collect::<Vec<_>>()
            .join("  ")
            .trim_end()
            .to_owned()
    };
    let _ = writeln!(out, "{}", line(header.iter().map(|h| (*h).to_owned()).collect()));
    let _ =
        writeln!(out, "{}", "-".repeat(widths.iter().sum::<usize>() + 2 * widths.len().saturating_sub(1)));
    for row in rows {
        let _ = writeln!(out, "{}", line(row.clone()));
    }
}

/// How [`render`] lays the tables out.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Style {
    /// Aligned columns for a terminal.
    Text,
    /// Markdown tables, bold headings, warnings as quotes.
    Markdown,
}

fn markdown_table(out: &mut String, header: &[&str], rows: &[Vec<String>]) {
    let _ = writeln!(out, "| {} |", header.join(" | "));
    let _ = writeln!(out, "|{}", "---|".repeat(header.len()));
    for row in rows {
        let _ = writeln!(out, "| {} |", row.join(" | "));
    }
}

/// Per group a line per follower and an `all` line, then Table 1 beside the paper's for
/// the groups it has, in `style`.
fn render(report: &Report, style: Style) -> String {
    let mut out = String::new();
    let table = |out: &mut String, header: &[&str], rows: &[Vec<String>], left_tail: usize| match style {
        Style::Text => aligned(out, header, rows, left_tail),
        Style::Markdown => markdown_table(out, header, rows),
    };
    let _ = writeln!(
        out,
        "{} file(s); x, y in m, θ in degrees; settled: |x_e|, |y_e| < {} m from then on",
        report.files.len(),
        report.convergence_threshold_m
    );
    for g in &report.groups {
        match style {
            Style::Text => writeln!(out, "\n{}", group_title(g)),
            Style::Markdown => writeln!(out, "\n**{}**\n", group_title(g)),
        }
        .ok();
        let rows: Vec<Vec<String>> = g.followers.iter().chain([&g.overall]).map(cells).collect();
        table(&mut out, &COLUMNS, &rows, 0);
    }
    let paper = paper_rows(report);
    if !paper.is_empty() {
        match style {
            Style::Text => writeln!(out, "\nTable 1 beside the paper's (ratio: ours / paper):"),
            Style::Markdown => writeln!(out, "\n**Table 1 beside the paper's** (ratio: ours / paper)\n"),
        }
        .ok();
        let rows: Vec<Vec<String>> = paper.into_iter().map(Vec::from).collect();
        table(&mut out, &PAPER_COLUMNS, &rows, 0);
    }
    for g in &report.groups {
        if let Some(why) = &g.paper_left_out {
            let group = format!("{}, σ = {}", method_label(g.method), sigma_label(g));
            let _ = writeln!(out, "\nTable 1 beside the paper's: left out for {group}: {why}");
        }
    }
    // Each file's separation: the closest approach, time and violations below 2r.
    for f in &report.files {
        let (title, summary) = safety_lines(f);
        match style {
            Style::Text => writeln!(out, "\n{title}:\n{summary}"),
            Style::Markdown => writeln!(out, "\n**{title}**\n\n{summary}"),
        }
        .ok();
        if f.safety.pairs.is_empty() {
            continue;
        }
        if style == Style::Markdown {
            out.push('\n');
        }
        let rows: Vec<Vec<String>> = f
            .safety
            .pairs
            .iter()
            .take(SAFETY_PAIRS_SHOWN)
            .map(|p| {
                vec![
                    format!("{}–{}", p.robot_a, p.robot_b),
                    format!("{:.4}", p.min_distance),
                    format!("{:.2}", p.seconds_below),
                    p.violations.to_string(),
                ]
            })
            .collect();
        table(&mut out, &SAFETY_COLUMNS, &rows, 0);
        let more = f.safety.pairs.len().saturating_sub(SAFETY_PAIRS_SHOWN);
        if more > 0 {
            let _ = writeln!(out, "… and {more} more pair(s): `--format json` lists them all");
        }
    }
    // What each file lost on its way to the recorder, as the recorder counted it.
    let lost: Vec<String> = report.files.iter().map(gap_line).collect();
    match style {
        Style::Text => writeln!(out, "\nSamples lost before the recorder (sequence gaps):"),
        Style::Markdown => writeln!(out, "\n**Samples lost before the recorder (sequence gaps)**\n"),
    }
    .ok();
    for line in lost {
        let _ = writeln!(out, "{}{line}", if style == Style::Markdown { "- " } else { "  " });
    }
    // The fleet's events, per file that has any.
    for f in report.files.iter().filter(|f| !f.events.is_empty()) {
        let title = format!("Events of {} ({} listed", f.path, f.events.len());
        let title = if f.events_not_listed > 0 {
            format!("{title}, {} more not listed)", f.events_not_listed)
        } else {
            format!("{title})")
        };
        match style {
            Style::Text => writeln!(out, "\n{title}:"),
            Style::Markdown => writeln!(out, "\n**{title}**\n"),
        }
        .ok();
        let rows: Vec<Vec<String>> = f
            .events
            .iter()
            .map(|e| {
                let subject =
                    if e.role.is_empty() { e.subject.clone() } else { format!("{}/{}", e.role, e.subject) };
                vec![
                    format!("{:.2}", e.time_s),
                    e.tick.to_string(),
                    e.formation_epoch.to_string(),
                    e.kind.clone(),
                    subject,
                    e.detail.clone(),
                ]
            })
            .collect();
        // The event, whom it is about and why are words.
        table(&mut out, &EVENT_COLUMNS, &rows, 3);
    }
    // The terminal table leaves warnings to stderr (the binary prints them there).
    if style == Style::Markdown {
        for w in &report.warnings {
            let _ = writeln!(out, "\n> {w}");
        }
    }
    out
}

/// The terminal table: per group a line per follower and an `all` line, then Table 1 beside
/// the paper's for the groups it has.
#[must_use]
pub fn text_table(report: &Report) -> String {
    render(report, Style::Text)
}

/// The same tables in Markdown.
#[must_use]
pub fn markdown(report: &Report) -> String {
    render(report, Style::Markdown)
}

/// The JSON document, pretty-printed (fields in the module header).
pub fn json(report: &Report) -> Result<String, AnalysisError> {
    Ok(serde_json::to_string_pretty(report)?)
}

/// The CSV (header [`CSV_HEADER`]).
pub fn csv(report: &Report) -> Result<String, AnalysisError> {
    let err = |source| AnalysisError::Csv { path: "-".into(), source };
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(CSV_HEADER).map_err(err)?;
    let num = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:e}"));
    let triple = |t: RmsTriple| [num(Some(t.x)), num(Some(t.y)), num(Some(t.theta_deg))];
    for g in &report.groups {
        for a in g.followers.iter().chain([&g.overall]) {
            let mut record = vec![
                g.method.map_or(String::new(), |m| m.as_str().to_owned()),
                num(g.sigma_v),
                num(g.sigma_omega),
                g.files.len().to_string(),
                a.id.clone(),
                a.samples.to_string(),
            ];
            record.extend(triple(a.per_run));
            record.extend(triple(a.ensemble));
            record.extend(triple(a.max_abs));
            record.extend(triple(a.final_error));
            record.push(num(a.convergence_time_s));
            record.push(a.unconverged.to_string());
            record.push(num(g.min_distance_m));
            // The paper's row compares the group as a whole: only on its `all` line.
            let paper = g.paper.filter(|_| std::ptr::eq(a, &g.overall));
            record.extend(
                paper.map_or_else(|| [String::new(), String::new(), String::new()], |p| triple(p.paper)),
            );
            record.extend(
                paper.map_or_else(
                    || [String::new(), String::new(), String::new()],
                    |p| triple(p.ensemble_ratio),
                ),
            );
            record.extend(
                paper.map_or_else(
                    || [String::new(), String::new(), String::new()],
                    |p| triple(p.per_run_ratio),
                ),
            );
            w.write_record(&record).map_err(err)?;
        }
    }
    let bytes = w.into_inner().map_err(|e| err(csv::Error::from(e.into_error())))?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

/// One file's lost samples, in words: the total and each topic that lost any.
fn gap_line(f: &crate::report::FileReport) -> String {
    match (&f.gaps, f.samples_lost()) {
        (Some(gaps), Some(lost)) if lost > 0 => {
            let topics: Vec<String> =
                gaps.iter().filter(|(_, n)| **n > 0).map(|(topic, n)| format!("{topic} {n}")).collect();
            format!("{}: {lost} ({})", f.path, topics.join(", "))
        }
        (Some(_), _) => format!("{}: none", f.path),
        (None, _) => {
            format!("{}: not counted (the file has no gap record: its recorder did not close it)", f.path)
        }
    }
}
