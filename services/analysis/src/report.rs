//! The report: every file read once, streaming, and reduced per group (method × noise)
//! and per follower under both of Table 1's aggregations.
//!
//! Files are grouped by the `method`, `sigma_v` and `sigma_omega` of their `flotilla.run`
//! metadata (the method falls back to the error samples' `controller`; a missing σ groups
//! as unknown). Within a group:
//!
//! - **per-run** RMS: every error sample of every file pooled (Welford, [`ErrorStats`]),
//!   merged file by file and follower by follower as `flotilla-repro` merges runs;
//! - **ensemble** RMS: the mean over files and followers at each tick, then RMS over time
//!   ([`TickSeries`] keyed by the samples' `tick`);
//! - max |error| per axis; the **final** error (the error at each file's last tick,
//!   averaged over files, signed); the **convergence time** (the first time after which
//!   `|x_e|` and `|y_e|` stay below the threshold; the worst over files, `None` when a file
//!   never settles); the **minimum distance** between any two robots at one tick (from the
//!   states).
//!
//! Per file, the **safety** section ([`SafetyReport`], [`crate::safety`]): from every robot's
//! state at every tick, the closest approach (distance, tick, pair), the seconds with any
//! pair closer than `2r`, the violations (a pair coming closer than `2r`) and each pair that
//! did, with `r` the attached scenario's `[safety] radius`, else the radius of the file's
//! `/fleet/separation` messages, else 0.05 m.
//!
//! θ is wrapped into `(−π, π]` before it is accumulated and reported in degrees. Memory is
//! the per-tick sums of the ensemble (one series per group and per follower, proportional
//! to the samples whatever their tick numbers), a few ticks of states (at most
//! [`flotilla_record::limits::MAX_ROBOTS`] positions each) and the safety section's pairs (at most
//! [`crate::safety::MAX_SAFETY_PAIRS`]), whatever the files' length; event text is cut to
//! [`MAX_TEXT_BYTES`].

use std::collections::BTreeMap;
use std::path::PathBuf;

use flotilla_core::angle::wrap_angle;
use flotilla_core::sim::{Method, RobotState};
use flotilla_core::stats::{ErrorStats, RmsTriple};
use flotilla_proto::{Stamped, TrackingError, v1};
use flotilla_record::limits::{MAX_TEXT_BYTES, clip};
use flotilla_record::{GAPS_METADATA, RUN_METADATA, TOML_MEDIA_TYPE};
use flotilla_scenario::paper;
use serde::{Deserialize, Serialize};

use crate::error::AnalysisError;
use crate::reader::{ReadSummary, Truncation, Visitor, read_recording};
use crate::safety::{MAX_SAFETY_PAIRS, SafetyReport, StateSafety, StateWindow};
use crate::series::TickSeries;

/// Version of the JSON layout.
pub const FORMAT_VERSION: u32 = 1;

/// Samples with a tick above this are skipped by the reader (and counted in a warning).
pub use flotilla_record::limits::MAX_TICK;

/// How to analyse.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReportOptions {
    /// `|x_e|` and `|y_e|` below this (metres) count as converged.
    pub convergence_threshold: f64,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self { convergence_threshold: 0.01 }
    }
}

/// The figures of one follower, or of every follower of a group (`id` = `all`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AxisReport {
    /// Follower id, or `all`.
    pub id: String,
    /// Error samples.
    pub samples: u64,
    /// RMS over every sample (x, y m; θ °).
    pub per_run: RmsTriple,
    /// Mean over files (and followers, for `all`) at each tick, then RMS over time.
    pub ensemble: RmsTriple,
    /// Largest |error| per axis.
    pub max_abs: RmsTriple,
    /// The error at each file's last tick, averaged over files (and followers), signed.
    pub final_error: RmsTriple,
    /// Seconds after which |x_e|, |y_e| stay below the threshold: the worst over files (and
    /// followers); `None` when one never settles.
    pub convergence_time_s: Option<f64>,
    /// Follower-runs that never settled below the threshold.
    pub unconverged: u64,
}

/// The paper's Table 1 row for a group, and our figures divided by it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PaperComparison {
    /// The paper's RMS (x, y m; θ °).
    pub paper: RmsTriple,
    /// Our ensemble RMS divided by the paper's.
    pub ensemble_ratio: RmsTriple,
    /// Our per-run RMS divided by the paper's.
    pub per_run_ratio: RmsTriple,
}

/// One method × noise level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupReport {
    /// The controller, when known.
    pub method: Option<Method>,
    /// σ on `v` (m/s), when the metadata has it.
    pub sigma_v: Option<f64>,
    /// σ on `ω` (rad/s), when the metadata has it.
    pub sigma_omega: Option<f64>,
    /// The files of the group, in the order given.
    pub files: Vec<String>,
    /// Step, seconds (from the metadata, else from the samples' time and tick).
    pub dt: Option<f64>,
    /// Ticks with at least one error sample.
    pub ticks: usize,
    /// Per follower, sorted by id.
    pub followers: Vec<AxisReport>,
    /// Every follower together.
    pub overall: AxisReport,
    /// Smallest distance between two robots at one tick, over the group (m).
    pub min_distance_m: Option<f64>,
    /// The paper's row, when the group is one of Table 1's and its runs are the paper's
    /// experiment.
    pub paper: Option<PaperComparison>,
    /// Why a group with Table 1's method and σ is not set beside it: some of its runs
    /// changed formation or had robots stopped, so they are not the paper's experiment.
    pub paper_left_out: Option<String>,
}

/// One file as read.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FileReport {
    /// The path, as given.
    pub path: String,
    /// `scenario` of the run metadata.
    pub scenario: Option<String>,
    /// The method the file was grouped under.
    pub method: Option<Method>,
    /// σ on `v`, m/s.
    pub sigma_v: Option<f64>,
    /// σ on `ω`, rad/s.
    pub sigma_omega: Option<f64>,
    /// `run` of the run metadata (Monte Carlo index).
    pub run: Option<String>,
    /// Messages, error samples and states read; robots; truncation.
    #[serde(flatten)]
    pub read: ReadSummary,
    /// Smallest distance between two robots at one tick (m): `safety.min_distance`.
    pub min_distance_m: Option<f64>,
    /// How close the robots came, against the safety distance `2r`.
    pub safety: SafetyReport,
    /// The fleet events of the run (`/events`), in file order; at most [`MAX_EVENTS`].
    pub events: Vec<EventReport>,
    /// Events beyond [`MAX_EVENTS`], counted but not listed.
    pub events_not_listed: u64,
    /// Samples lost in transit, per topic, as the recorder counted them (missing sequence
    /// numbers: the file's `flotilla.gaps` record); `None` when the file has no such record
    /// (a recorder killed before it closed the file).
    pub gaps: Option<BTreeMap<String, u64>>,
}

impl FileReport {
    /// Every sample the recorder counted as lost, over all topics (saturating).
    #[must_use]
    pub fn samples_lost(&self) -> Option<u64> {
        self.gaps.as_ref().map(|g| g.values().fold(0u64, |sum, n| sum.saturating_add(*n)))
    }
}

/// Events listed per file; more are counted in [`FileReport::events_not_listed`].
pub const MAX_EVENTS: usize = 10_000;

/// One fleet event of a recording.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EventReport {
    /// The tick at which the plant saw it.
    pub tick: u64,
    /// Simulated time, seconds.
    pub time_s: f64,
    /// `peer-joined`, `peer-left`, `robot-stopped`, `robot-resumed`, `formation-changed`,
    /// `clock-paused`, `clock-resumed`.
    pub kind: String,
    /// The robot or peer it is about (empty for fleet-wide events).
    pub subject: String,
    /// The peer's role, for peer events.
    pub role: String,
    /// The formation epoch after it.
    pub formation_epoch: u64,
    /// Why, in words (e.g. `command timeout (last command 520 ms old)`).
    pub detail: String,
}

impl From<&v1::FleetEvent> for EventReport {
    fn from(e: &v1::FleetEvent) -> Self {
        let time_s = e.sim_time.map_or(0.0, |t| t.seconds as f64 + f64::from(t.nanos) * 1e-9);
        Self {
            tick: e.tick,
            time_s,
            kind: e.kind_name().to_owned(),
            subject: clip(&e.subject, MAX_TEXT_BYTES),
            role: clip(&e.role, MAX_TEXT_BYTES),
            formation_epoch: e.formation_epoch,
            detail: clip(&e.detail, MAX_TEXT_BYTES),
        }
    }
}

/// Everything `report` computes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// The convergence threshold used, metres.
    pub convergence_threshold_m: f64,
    /// Per file, in the order given.
    pub files: Vec<FileReport>,
    /// Per method × noise level: stable tracking first, then by σ.
    pub groups: Vec<GroupReport>,
    /// Warnings (truncated files, ignored samples), also printed on stderr by the binary.
    pub warnings: Vec<String>,
}

/// Accumulated figures of one follower over the files of a group.
#[derive(Default)]
pub(crate) struct FollowerAcc {
    stats: ErrorStats,
    pub(crate) series: TickSeries,
    max: [f64; 3],
    final_sum: [f64; 3],
    final_count: u64,
    worst_convergence: f64,
    unconverged: u64,
}

/// One group's accumulators.
pub(crate) struct GroupAcc {
    pub(crate) method: Option<Method>,
    pub(crate) sigma_v: Option<f64>,
    pub(crate) sigma_omega: Option<f64>,
    files: Vec<String>,
    pub(crate) dt: Option<f64>,
    followers: BTreeMap<String, FollowerAcc>,
    pub(crate) series: TickSeries,
    per_run: ErrorStats,
    min_distance: Option<f64>,
    /// Files of the group whose run departed from a fixed-formation experiment.
    departed: Vec<String>,
}

impl GroupAcc {
    /// Files merged into the group.
    pub(crate) fn files_len(&self) -> usize {
        self.files.len()
    }

    /// Followers seen in the group.
    pub(crate) fn followers_len(&self) -> usize {
        self.followers.len()
    }
}

/// One follower within the file being read.
struct FileFollower {
    stats: ErrorStats,
    /// Tick and error (x, y, wrapped θ) of the latest tick seen.
    last: Option<(u64, [f64; 3])>,
    /// Time of the first sample of the current run of samples under the threshold.
    settled_since: Option<f64>,
}

/// Reduces one file into the groups.
struct FileVisitor<'a> {
    groups: &'a mut Vec<GroupAcc>,
    options: &'a ReportOptions,
    run: Option<BTreeMap<String, String>>,
    group: Option<usize>,
    followers: BTreeMap<String, FileFollower>,
    /// Pending ticks' robot positions.
    states: StateWindow,
    safety: StateSafety,
    /// The attached scenario's step, seconds, when it parses.
    scenario_dt: Option<f64>,
    /// A TOML attachment was seen (only the first is the scenario).
    scenario_seen: bool,
    /// Simulated time over tick of the first state past tick 0: the step, for a file
    /// without one in its metadata or scenario.
    state_dt: Option<f64>,
    events: Vec<EventReport>,
    events_not_listed: u64,
    /// Events that make the run other than the paper's experiment (formation changes,
    /// robots stopped), listed or not.
    departures: u64,
    /// The `flotilla.gaps` record, read; values that are not counts are named here.
    gaps: Option<BTreeMap<String, u64>>,
    malformed_gaps: Vec<String>,
}

fn parse_f64(fields: Option<&BTreeMap<String, String>>, key: &str) -> Option<f64> {
    fields?.get(key)?.trim().parse().ok().filter(|v: &f64| v.is_finite())
}

fn parse_method(s: &str) -> Option<Method> {
    Method::ALL.into_iter().find(|m| m.as_str() == s.trim())
}

impl FileVisitor<'_> {
    /// The group of this file, chosen at its first error sample.
    fn group_of(&mut self, sample: &Stamped<TrackingError>) -> usize {
        if let Some(g) = self.group {
            return g;
        }
        let run = self.run.as_ref();
        let method = run
            .and_then(|r| r.get("method").or_else(|| r.get("controller")))
            .and_then(|m| parse_method(m))
            .or(Some(sample.value.controller));
        let sigma_v = parse_f64(run, "sigma_v");
        let sigma_omega = parse_f64(run, "sigma_omega");
        let index = match self
            .groups
            .iter()
            .position(|g| g.method == method && g.sigma_v == sigma_v && g.sigma_omega == sigma_omega)
        {
            Some(i) => i,
            None => {
                self.groups.push(GroupAcc {
                    method,
                    sigma_v,
                    sigma_omega,
                    files: Vec::new(),
                    dt: parse_f64(run, "dt").filter(|dt| *dt > 0.0),
                    followers: BTreeMap::new(),
                    series: TickSeries::default(),
                    per_run: ErrorStats::default(),
                    min_distance: None,
                    departed: Vec::new(),
                });
                self.groups.len() - 1
            }
        };
        self.group = Some(index);
        index
    }

    /// The file's step: the run metadata's, else the scenario's, else the states'.
    fn dt(&self) -> Option<f64> {
        parse_f64(self.run.as_ref(), "dt").filter(|dt| *dt > 0.0).or(self.scenario_dt).or(self.state_dt)
    }

    /// Merges the file's per-follower figures into its group; returns the group and the
    /// file's safety section.
    fn finish(mut self, path: &str) -> (Option<usize>, SafetyReport) {
        self.states.finish(&mut self.safety);
        let safety = self.safety.report(self.dt());
        let Some(g) = self.group else { return (None, safety) };
        let group = &mut self.groups[g];
        group.files.push(path.to_owned());
        if self.departures > 0 {
            group.departed.push(path.to_owned());
        }
        let mut pooled = ErrorStats::default();
        for (id, f) in &self.followers {
            let acc = group.followers.entry(id.clone()).or_default();
            acc.stats.merge(&f.stats);
            pooled.merge(&f.stats);
            if let Some((_, last)) = f.last {
                for (sum, v) in acc.final_sum.iter_mut().zip(last) {
                    *sum += v;
                }
                acc.final_count += 1;
            }
            match f.settled_since {
                Some(t) => acc.worst_convergence = acc.worst_convergence.max(t),
                None => acc.unconverged += 1,
            }
        }
        group.per_run.merge(&pooled);
        if let Some(d) = safety.min_distance {
            group.min_distance = Some(group.min_distance.map_or(d, |m| m.min(d)));
        }
        (Some(g), safety)
    }
}

impl Visitor for FileVisitor<'_> {
    fn event(&mut self, event: &v1::FleetEvent) {
        if matches!(
            v1::FleetEventKind::try_from(event.kind),
            Ok(v1::FleetEventKind::FormationChanged
                | v1::FleetEventKind::RobotStopped
                // Commands cut to the motors' limits: not the paper's experiment either.
                | v1::FleetEventKind::ActuatorLimited)
        ) {
            self.departures += 1;
        }
        if self.events.len() < MAX_EVENTS {
            self.events.push(event.into());
        } else {
            self.events_not_listed += 1;
        }
    }

    fn metadata(&mut self, name: &str, fields: &BTreeMap<String, String>) {
        if name == RUN_METADATA && self.run.is_none() {
            self.run = Some(fields.clone());
        }
        if name == GAPS_METADATA && self.gaps.is_none() {
            let mut gaps = BTreeMap::new();
            for (topic, count) in fields {
                match count.parse::<u64>() {
                    Ok(n) => {
                        gaps.insert(clip(topic, MAX_TEXT_BYTES), n);
                    }
                    Err(_) => self.malformed_gaps.push(clip(topic, MAX_TEXT_BYTES)),
                }
            }
            self.gaps = Some(gaps);
        }
    }

    fn attachment(&mut self, name: &str, media_type: &str, data: &[u8]) {
        // The first TOML attachment is the run's scenario (as `play` and `replay` take it);
        // one that does not parse leaves the radius to the separation messages.
        if media_type != TOML_MEDIA_TYPE || std::mem::replace(&mut self.scenario_seen, true) {
            return;
        }
        if data.len() > flotilla_fleet::run_info::MAX_SCENARIO_BYTES {
            return;
        }
        if let Ok(scenario) = flotilla_scenario::parse(&String::from_utf8_lossy(data), name) {
            self.safety.scenario_radius(scenario.safety.radius.get());
            self.scenario_dt = Some(scenario.dt.get()).filter(|dt| dt.is_finite() && *dt > 0.0);
        }
    }

    fn separation(&mut self, separation: &v1::Separation) {
        self.safety.separation_radius(separation.radius);
    }

    fn error(&mut self, sample: &Stamped<TrackingError>) {
        // The reader skips ticks above `MAX_TICK`.
        let tick = sample.stamp.tick;
        let g = self.group_of(sample);
        let threshold = self.options.convergence_threshold;
        let e = &sample.value.error;
        let t = sample.stamp.sim_time.as_secs_f64();
        let id = sample.stamp.robot_id.as_str();
        let group = &mut self.groups[g];
        if group.dt.is_none() && tick > 0 {
            group.dt = Some(t / tick as f64);
        }
        group.series.add(tick, e);
        let acc = group.followers.entry(id.to_owned()).or_default();
        acc.series.add(tick, e);
        let theta = wrap_angle(e.theta);
        for (m, v) in acc.max.iter_mut().zip([e.x, e.y, theta]) {
            *m = m.max(v.abs());
        }
        let f = self.followers.entry(id.to_owned()).or_insert_with(|| FileFollower {
            stats: ErrorStats::default(),
            last: None,
            settled_since: None,
        });
        f.stats.push(e);
        if f.last.is_none_or(|(k, _)| tick >= k) {
            f.last = Some((tick, [e.x, e.y, theta]));
        }
        if e.x.abs() < threshold && e.y.abs() < threshold {
            f.settled_since.get_or_insert(t);
        } else {
            f.settled_since = None;
        }
    }

    fn state(&mut self, sample: &Stamped<RobotState>) {
        let tick = sample.stamp.tick;
        let pose = sample.value.pose;
        if self.state_dt.is_none() && tick > 0 {
            let dt = sample.stamp.sim_time.as_secs_f64() / tick as f64;
            self.state_dt = Some(dt).filter(|dt| dt.is_finite() && *dt > 0.0);
        }
        // The reader admits at most `MAX_ROBOTS` robots a file, as the safety names them.
        if let Some(robot) = self.safety.robot(sample.stamp.robot_id.as_str()) {
            self.states.push(&mut self.safety, tick, robot, (pose.x, pose.y));
        }
    }
}

/// Group accumulators, per-file reports and warnings.
pub(crate) type Accumulated = (Vec<GroupAcc>, Vec<FileReport>, Vec<String>);

/// Reads every file into group accumulators; returns them with the per-file reports.
pub(crate) fn accumulate(files: &[PathBuf], options: &ReportOptions) -> Result<Accumulated, AnalysisError> {
    if files.is_empty() {
        return Err(AnalysisError::NoInput);
    }
    let mut groups = Vec::new();
    let mut reports = Vec::new();
    let mut warnings = Vec::new();
    for path in files {
        let mut visitor = FileVisitor {
            groups: &mut groups,
            options,
            run: None,
            group: None,
            followers: BTreeMap::new(),
            states: StateWindow::default(),
            safety: StateSafety::default(),
            scenario_dt: None,
            scenario_seen: false,
            state_dt: None,
            events: Vec::new(),
            events_not_listed: 0,
            departures: 0,
            gaps: None,
            malformed_gaps: Vec::new(),
        };
        let read = read_recording(path, &mut visitor)?;
        let run = visitor.run.clone();
        let events = std::mem::take(&mut visitor.events);
        let events_not_listed = visitor.events_not_listed;
        let gaps = visitor.gaps.take();
        if !visitor.malformed_gaps.is_empty() {
            warnings.push(format!(
                "warning: {}: the {GAPS_METADATA} record counts no whole number for {}: those topics are left out",
                path.display(),
                visitor.malformed_gaps.join(", ")
            ));
        }
        let shown = path.display().to_string();
        let (group, safety) = visitor.finish(&shown);
        warnings.extend(read.warnings(path));
        if safety.pairs_not_listed > 0 {
            // The pairs not listed are counted up to the same bound.
            let at_least = if safety.pairs_not_listed >= MAX_SAFETY_PAIRS as u64 { "at least " } else { "" };
            warnings.push(format!(
                "warning: {}: {at_least}{} more pairs than the {MAX_SAFETY_PAIRS} listed came closer than \
                 2r = {} m: counted in the safety totals, not listed",
                path.display(),
                safety.pairs_not_listed,
                2.0 * safety.radius
            ));
        }
        let g = group.map(|g| &groups[g]);
        let field = |key: &str| run.as_ref().and_then(|r| r.get(key).cloned());
        reports.push(FileReport {
            path: shown,
            scenario: field("scenario"),
            method: g.and_then(|g| g.method),
            sigma_v: g.and_then(|g| g.sigma_v),
            sigma_omega: g.and_then(|g| g.sigma_omega),
            run: field("run"),
            read,
            min_distance_m: safety.min_distance,
            safety,
            events,
            events_not_listed,
            gaps,
        });
        if let Some(report) = reports.last()
            && let Some(lost) = report.samples_lost().filter(|n| *n > 0)
        {
            warnings.push(format!(
                "warning: {}: {lost} samples were lost before they reached the recorder (sequence gaps, per topic in \
                 the report): the figures are over what was recorded",
                path.display()
            ));
        }
    }
    Ok((groups, reports, warnings))
}

fn method_rank(m: Option<Method>) -> usize {
    m.map_or(Method::ALL.len(), |m| Method::ALL.iter().position(|x| *x == m).unwrap_or(0))
}

/// Sorts groups: stable tracking first, then EKF, then unknown; by σ_v, σ_ω.
pub(crate) fn sort_groups(groups: &mut [GroupAcc]) {
    let key = |s: Option<f64>| s.unwrap_or(f64::INFINITY);
    groups.sort_by(|a, b| {
        method_rank(a.method)
            .cmp(&method_rank(b.method))
            .then(key(a.sigma_v).total_cmp(&key(b.sigma_v)))
            .then(key(a.sigma_omega).total_cmp(&key(b.sigma_omega)))
    });
}

fn ratio(a: &RmsTriple, b: &RmsTriple) -> RmsTriple {
    RmsTriple { x: a.x / b.x, y: a.y / b.y, theta_deg: a.theta_deg / b.theta_deg }
}

fn deg(v: [f64; 3]) -> RmsTriple {
    RmsTriple { x: v[0], y: v[1], theta_deg: v[2].to_degrees() }
}

fn group_report(g: &GroupAcc) -> GroupReport {
    let mut followers = Vec::new();
    let mut max = [0.0f64; 3];
    let (mut final_sum, mut final_count) = ([0.0; 3], 0u64);
    let (mut worst, mut unconverged, mut samples) = (0.0f64, 0u64, 0u64);
    for (id, f) in &g.followers {
        let mean_final = |n: u64| {
            let n = n.max(1) as f64;
            [f.final_sum[0] / n, f.final_sum[1] / n, f.final_sum[2] / n]
        };
        followers.push(AxisReport {
            id: id.clone(),
            samples: f.stats.count(),
            per_run: f.stats.rms(),
            ensemble: f.series.rms(),
            max_abs: deg(f.max),
            final_error: deg(mean_final(f.final_count)),
            convergence_time_s: (f.unconverged == 0).then_some(f.worst_convergence),
            unconverged: f.unconverged,
        });
        for i in 0..3 {
            max[i] = max[i].max(f.max[i]);
            final_sum[i] += f.final_sum[i];
        }
        final_count += f.final_count;
        worst = worst.max(f.worst_convergence);
        unconverged += f.unconverged;
        samples += f.stats.count();
    }
    let n = final_count.max(1) as f64;
    let overall = AxisReport {
        id: "all".to_owned(),
        samples,
        per_run: g.per_run.rms(),
        ensemble: g.series.rms(),
        max_abs: deg(max),
        final_error: deg([final_sum[0] / n, final_sum[1] / n, final_sum[2] / n]),
        convergence_time_s: (unconverged == 0).then_some(worst),
        unconverged,
    };
    let table_row = match (g.method, g.sigma_v, g.sigma_omega) {
        (Some(m), Some(v), Some(w)) => paper::row(m, v, w),
        _ => None,
    };
    let paper_left_out = (table_row.is_some() && !g.departed.is_empty()).then(|| {
        format!(
            "{} of {} file(s) changed formation, had robots stopped or commands limited (see their events), so \
             they are not the paper's experiment: {}",
            g.departed.len(),
            g.files.len(),
            g.departed.join(", ")
        )
    });
    let paper = table_row.filter(|_| paper_left_out.is_none()).map(|p| {
        let p = RmsTriple { x: p.x, y: p.y, theta_deg: p.theta_deg };
        PaperComparison {
            paper: p,
            ensemble_ratio: ratio(&overall.ensemble, &p),
            per_run_ratio: ratio(&overall.per_run, &p),
        }
    });
    GroupReport {
        method: g.method,
        sigma_v: g.sigma_v,
        sigma_omega: g.sigma_omega,
        files: g.files.clone(),
        dt: g.dt,
        ticks: g.series.means().count(),
        followers,
        overall,
        min_distance_m: g.min_distance,
        paper,
        paper_left_out,
    }
}

/// Reads every file (streaming, once) and reduces them per group and follower.
///
/// A truncated file contributes what it holds and adds a warning; a file that is not MCAP
/// or has no Flotilla channels fails the whole analysis, naming it.
pub fn analyse(files: &[PathBuf], options: &ReportOptions) -> Result<Report, AnalysisError> {
    let (mut groups, files, warnings) = accumulate(files, options)?;
    sort_groups(&mut groups);
    Ok(Report {
        format_version: FORMAT_VERSION,
        convergence_threshold_m: options.convergence_threshold,
        files,
        groups: groups.iter().map(group_report).collect(),
        warnings,
    })
}

/// A truncation, for callers that only want to know whether a file was cut.
#[must_use]
pub fn truncations(report: &Report) -> Vec<(&str, &Truncation)> {
    report.files.iter().filter_map(|f| f.read.truncated.as_ref().map(|t| (f.path.as_str(), t))).collect()
}
