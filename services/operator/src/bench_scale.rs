//! `flotilla bench-scale`: how the fleet's cost grows with its size (issue 12).
//!
//! Every size is the `fleet-1000` preset (paper-fit's controller and noise at 50 Hz, a
//! generated tree of branching 4) with its generated count set to the size, run three
//! times as a real local fleet through `flotilla up`'s machinery (plant, leader, recorder
//! and follower processes on loopback):
//!
//! 1. lockstep without a recorder: ticks per second, and the CPU time of every fleet process
//!    per follower-tick;
//! 2. lockstep with the recorder: the same, and the recorder's messages per second, its
//!    losses and its file's size per robot-hour of simulated time;
//! 3. real time at the scenario's 50 Hz for `--seconds`, with the recorder (the issue's
//!    real-time target asks for a lossless recording too): the plant's state → command
//!    latency p50 and p99, robots braked by a command timeout, the recorder's losses, and
//!    each service's CPU share and peak resident memory.
//!
//! Followers go into one process per `--followers-per-process` (250 by default: one
//! process up to 250 followers, four at 1000), as `flotilla up --follower-processes K`
//! would run them.
//!
//! How the figures are read, so they mean the same at every size:
//! - lockstep times the ticks after the first quarter (start-up, route declarations and
//!   every peer's first messages are not the steady state); CPU is the run time of every
//!   fleet process's threads (`/proc/<pid>/task/*/schedstat`, nanoseconds; `stat`'s
//!   `utime + stime` when threads have exited, see [`usage::read`]), read in the watcher's
//!   clock callback on the first timed tick and on the run's last clock, so the two reads
//!   bracket exactly the timed ticks;
//! - real time is measured from the first tick for `--seconds`; the run goes on one second
//!   longer so the last status is read while it still runs. The plant keeps its last
//!   [`PLANT_DELAY_WINDOW`] delays, so the status is read at most that often apart: p50 is
//!   the median of the readings' p50s, p99 the worst reading's p99 (never better than the
//!   truth). The plant counts from its first tick: the first second, when every peer's
//!   first messages meet routes not yet warm, is in the figures;
//! - peak memory is each process's `VmHWM` on the last read.
//!
//! A part that fails (the fleet does not start, a peer dies, the run does not end in time,
//! a figure is not a number) is recorded with its message and what ran out — CPU, memory,
//! file descriptors, disk, ports — as far as `/proc` tells; the run goes on with the next
//! part and size.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant, SystemTime};

use anyhow::{Context, Result, anyhow, bail, ensure};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::wire::decode_sample;
use flotilla_proto::v1;
use serde_json::Value;

use crate::up::{Ending, LocalFleet, UpArgs};
use crate::usage::{self, Machine, ProcessUsage};

/// The preset every size is cut from.
const BASE_PRESET: &str = "fleet-1000";

/// How many delays the plant's status summarises: `DELAY_WINDOW` in
/// `flotilla_fleet::plant` (the last this many, across all robots).
const PLANT_DELAY_WINDOW: f64 = 100_000.0;

/// The issue's real-time target: state → command received, p99, milliseconds.
const LATENCY_P99_TARGET_MS: f64 = 5.0;
/// The issue's cost target: CPU per follower-tick from 10 to 1000 followers within this
/// factor.
const COST_FLATNESS_TARGET: f64 = 1.5;
/// The fleet size the real-time target is stated for.
const REAL_TIME_TARGET_SIZE: usize = 1000;
/// … and for how long.
const REAL_TIME_TARGET_SECONDS: f64 = 60.0;

/// A fleet using this share of every core has run out of CPU.
const CPU_EXHAUSTED: f64 = 0.9;
/// Memory available below this share of the total has run out.
const MEMORY_EXHAUSTED: f64 = 0.05;
/// A real-time clock keeping less than this share of its rate has fallen behind.
const RATE_KEPT: f64 = 0.98;

/// How often the fleet's processes and the machine's memory are sampled while a part runs.
const SAMPLE_EVERY: Duration = Duration::from_millis(250);
/// Time a part may take to start and stop, on top of its ticks.
const PART_OVERHEAD: Duration = Duration::from_secs(150);
/// Lockstep: the slowest rate a part may run at before it is given up, ticks per second.
const SLOWEST_LOCKSTEP: f64 = 2.0;

/// Between these lines of BENCHMARKS.md, `--section` writes its text.
const BEGIN_MARKER: &str = "<!-- bench-scale:begin -->";
const END_MARKER: &str = "<!-- bench-scale:end -->";

/// `flotilla bench-scale` options.
#[derive(clap::Args)]
pub struct BenchScaleArgs {
    /// Fleet sizes, in followers (1 to 1023), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "3,10,100,1000")]
    sizes: Vec<usize>,
    /// Ticks of each lockstep run (the first quarter is not timed).
    #[arg(long, default_value_t = 400)]
    ticks: u64,
    /// Seconds of the real-time run at 50 Hz.
    #[arg(long, default_value_t = 60)]
    seconds: u64,
    /// Followers per follower process, at most.
    #[arg(long, default_value_t = 250)]
    followers_per_process: usize,
    /// Plain TCP between the fleet's processes instead of mutual TLS with access control
    /// (what `flotilla up` runs by default).
    #[arg(long)]
    insecure: bool,
    /// Write the results here, one row per size.
    #[arg(long, value_name = "FILE")]
    csv: Option<PathBuf>,
    /// Draw scale.png and scale.svg into this folder.
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
    /// Replace the text between the bench-scale markers of this file (BENCHMARKS.md).
    #[arg(long, value_name = "FILE")]
    section: Option<PathBuf>,
    /// The command shown in the section (default: this one's options).
    #[arg(long, value_name = "TEXT")]
    command: Option<String>,
    /// Take the results from this CSV (written by --csv) instead of running the fleet.
    #[arg(long, value_name = "FILE")]
    from_csv: Option<PathBuf>,
}

/// Runs the benchmark (or reads it back with `--from-csv`), prints the tables and writes
/// what was asked.
pub async fn run(args: BenchScaleArgs) -> Result<()> {
    let rows = match &args.from_csv {
        Some(path) => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            rows_from_csv(&text).with_context(|| format!("{} is not a bench-scale CSV", path.display()))?
        }
        None => measure(&args).await?,
    };
    ensure!(!rows.is_empty(), "no results: give at least one size");
    println!("{}", tables(&rows));
    println!("{}", targets(&rows));
    if let Some(path) = &args.csv {
        std::fs::write(path, rows_to_csv(&rows))
            .with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    let mut plots = None;
    if let Some(dir) = &args.plots {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let figure = scale_figure(&rows);
        let (png, svg) = (dir.join("scale.png"), dir.join("scale.svg"));
        let mut drawn = true;
        for (path, format) in [(&png, flotilla_figures::Format::Png), (&svg, flotilla_figures::Format::Svg)] {
            match flotilla_figures::draw_scale_figure(&figure, path, format) {
                Ok(()) => eprintln!("wrote {}", path.display()),
                // Every part of every size failed: the tables say why, and the section is
                // still written (without a figure).
                Err(flotilla_figures::FigureError::EmptyData { .. }) => {
                    eprintln!("warning: no figure: no part of any size measured anything");
                    drawn = false;
                    break;
                }
                Err(e) => return Err(e).with_context(|| format!("cannot draw {}", path.display())),
            }
        }
        plots = drawn.then_some((png, svg));
    }
    if let Some(path) = &args.section {
        let command = args.command.clone().unwrap_or_else(|| default_command(&args));
        let text =
            std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let links = plots.as_ref().map(|(png, svg)| (link_from(path, png), link_from(path, svg)));
        let body = section(&rows, &command, links.as_ref().map(|(a, b)| (a.as_str(), b.as_str())));
        let replaced = replace_section(&text, &body).with_context(|| format!("in {}", path.display()))?;
        std::fs::write(path, replaced).with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!("wrote the bench-scale section of {}", path.display());
    }
    Ok(())
}

fn default_command(args: &BenchScaleArgs) -> String {
    let sizes: Vec<String> = args.sizes.iter().map(ToString::to_string).collect();
    let mut command = format!(
        "target/release/flotilla bench-scale --sizes {} --ticks {} --seconds {}",
        sizes.join(","),
        args.ticks,
        args.seconds
    );
    if args.followers_per_process != 250 {
        let _ = write!(command, " --followers-per-process {}", args.followers_per_process);
    }
    if args.insecure {
        command.push_str(" --insecure");
    }
    command
}

/// `target` as a Markdown link from the file `from`: relative when it lies in `from`'s folder.
fn link_from(from: &Path, target: &Path) -> String {
    let absolute = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let base = absolute(from).parent().map(Path::to_path_buf).unwrap_or_default();
    let target = absolute(target);
    target.strip_prefix(&base).unwrap_or(&target).display().to_string()
}

// ---------------------------------------------------------------------------------------
// What one size measured.

/// One fleet size's results: each part measured, or why it failed.
#[derive(Debug, Clone, PartialEq)]
pub struct ScaleRow {
    /// Followers.
    pub size: usize,
    /// Processes the followers ran in.
    pub follower_processes: usize,
    /// Day of the run, UTC (`YYYY-MM-DD`).
    pub date: String,
    /// The machine, as [`Machine`] prints it.
    pub machine: String,
    /// `mTLS` or `TCP`.
    pub security: String,
    /// Lockstep without a recorder.
    pub lockstep: Outcome<Lockstep>,
    /// Lockstep with the recorder.
    pub recorded: Outcome<Recorded>,
    /// Real time at 50 Hz, with the recorder.
    pub real_time: Outcome<RealTime>,
}

/// A part's result, or the message saying why it failed and what ran out.
pub type Outcome<T> = Result<T, String>;

/// Lockstep without a recorder.
#[derive(Debug, Clone, PartialEq)]
pub struct Lockstep {
    /// Ticks of the run (the last three quarters timed).
    pub ticks: u64,
    /// Ticks per second over the timed ticks.
    pub ticks_per_s: f64,
    /// CPU time of every fleet process per follower and tick, microseconds.
    pub cpu_us_per_follower_tick: f64,
}

/// Lockstep with the recorder.
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// Ticks per second over the timed ticks.
    pub ticks_per_s: f64,
    /// CPU time of every fleet process (the recorder too) per follower and tick, µs.
    pub cpu_us_per_follower_tick: f64,
    /// Messages the recorder wrote per second (each state also as `/tf` and a pose).
    pub messages_per_s: f64,
    /// Samples the recorder counted lost (sequence gaps).
    pub lost: u64,
    /// File size per robot and hour of simulated time, MB.
    pub mb_per_robot_hour: f64,
}

/// Real time at the scenario's rate, with the recorder.
#[derive(Debug, Clone, PartialEq)]
pub struct RealTime {
    /// Seconds measured.
    pub seconds: f64,
    /// Ticks per second the clock kept.
    pub ticks_per_s: f64,
    /// State published → command received, median, ms.
    pub latency_p50_ms: f64,
    /// … 99th percentile (the worst reading's), ms.
    pub latency_p99_ms: f64,
    /// State published → command applied (the wait for the next step included), median, ms.
    pub delay_p50_ms: f64,
    /// … 99th percentile, ms.
    pub delay_p99_ms: f64,
    /// Robots the plant braked because their command timed out.
    pub braked: u64,
    /// Samples the recorder counted lost.
    pub recorder_lost: u64,
    /// Messages the recorder wrote per second.
    pub recorder_messages_per_s: f64,
    /// CPU share of every fleet process together, % of one core.
    pub fleet_cpu_pct: f64,
    /// CPU share per service, % of one core, in [`Service::ALL`] order.
    pub cpu_pct: [f64; 4],
    /// Peak resident memory per service (its processes' `VmHWM` summed), MB.
    pub rss_mb: [f64; 4],
    /// Empty when real time held; otherwise what missed and what ran out.
    pub limit: String,
}

/// The fleet's services, as their processes are grouped in the results.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Service {
    /// `flotilla-plant`.
    Plant,
    /// `flotilla-leader`.
    Leader,
    /// Every `flotilla-follower` process.
    Followers,
    /// `flotilla-recorder`.
    Recorder,
}

impl Service {
    /// Every service, in the results' order.
    pub const ALL: [Self; 4] = [Self::Plant, Self::Leader, Self::Followers, Self::Recorder];

    /// The service of a process, from its label in [`LocalFleet::processes`].
    fn of(label: &str) -> Self {
        match label {
            "plant" => Self::Plant,
            "leader" => Self::Leader,
            "recorder" => Self::Recorder,
            _ => Self::Followers,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::Plant => "plant",
            Self::Leader => "leader",
            Self::Followers => "followers",
            Self::Recorder => "recorder",
        }
    }

    fn cpu_column(self) -> &'static str {
        match self {
            Self::Plant => "realtime_cpu_pct_plant",
            Self::Leader => "realtime_cpu_pct_leader",
            Self::Followers => "realtime_cpu_pct_followers",
            Self::Recorder => "realtime_cpu_pct_recorder",
        }
    }

    fn rss_column(self) -> &'static str {
        match self {
            Self::Plant => "realtime_rss_mb_plant",
            Self::Leader => "realtime_rss_mb_leader",
            Self::Followers => "realtime_rss_mb_followers",
            Self::Recorder => "realtime_rss_mb_recorder",
        }
    }
}

// ---------------------------------------------------------------------------------------
// Running the fleet.

async fn measure(args: &BenchScaleArgs) -> Result<Vec<ScaleRow>> {
    let mut sizes = args.sizes.clone();
    sizes.sort_unstable();
    sizes.dedup();
    if let Some(bad) = sizes.iter().find(|&&s| s == 0 || s > 1023) {
        bail!("--sizes: {bad} followers: give 1 to 1023 (what `[formation.generate]` makes)");
    }
    ensure!(args.ticks >= 20, "--ticks {}: give at least 20 (the first quarter is not timed)", args.ticks);
    ensure!(args.seconds >= 1, "--seconds: give at least 1");
    ensure!(args.followers_per_process >= 1, "--followers-per-process: give at least 1");
    let work = std::env::temp_dir().join(format!("flotilla-bench-scale-{}", std::process::id()));
    std::fs::create_dir_all(&work).with_context(|| format!("cannot create {}", work.display()))?;
    let machine = Machine::this();
    let date = utc_date(SystemTime::now());
    let mut rows = Vec::new();
    for &size in &sizes {
        let run = SizeRun::prepare(args, size, &work, &machine)?;
        eprintln!("== {size} followers in {} follower process(es)", run.processes);
        let lockstep = run.lockstep().await;
        report_part("lockstep", &lockstep, |l| {
            format!("{:.1} ticks/s, {:.1} µs per follower-tick", l.ticks_per_s, l.cpu_us_per_follower_tick)
        });
        let recorded = run.recorded().await;
        report_part("lockstep, recorded", &recorded, |r| {
            format!("{:.1} ticks/s, {:.0} messages/s, {} lost", r.ticks_per_s, r.messages_per_s, r.lost)
        });
        let real_time = run.real_time().await;
        report_part("real time", &real_time, |r| {
            format!(
                "received p50 {:.2} ms, p99 {:.2} ms; {} braked; {} lost",
                r.latency_p50_ms, r.latency_p99_ms, r.braked, r.recorder_lost
            )
        });
        rows.push(ScaleRow {
            size,
            follower_processes: run.processes,
            date: date.clone(),
            machine: machine.to_string(),
            security: if args.insecure { "TCP" } else { "mTLS" }.to_owned(),
            lockstep,
            recorded,
            real_time,
        });
    }
    let failed = rows.iter().any(|r| r.lockstep.is_err() || r.recorded.is_err() || r.real_time.is_err());
    if failed {
        eprintln!("the failed parts' logs are kept in {}", work.join("logs").display());
        let _ = std::fs::remove_dir_all(work.join("records"));
    } else if let Err(e) = std::fs::remove_dir_all(&work) {
        eprintln!("warning: cannot remove {}: {e}", work.display());
    }
    Ok(rows)
}

fn report_part<T>(name: &str, outcome: &Outcome<T>, ok: impl Fn(&T) -> String) {
    match outcome {
        Ok(value) => eprintln!("   {name}: {}", ok(value)),
        Err(message) => eprintln!("   {name}: FAILED: {message}"),
    }
}

/// The parts of a size, as their fleets, logs and recordings are named.
const LOCKSTEP: &str = "lockstep";
const RECORDED: &str = "recorded";
const REAL_TIME: &str = "realtime";

/// One size's scenario and where its parts write.
struct SizeRun {
    size: usize,
    processes: usize,
    scenario: PathBuf,
    /// The scenario's step, seconds.
    dt: f64,
    ticks: u64,
    seconds: u64,
    secure: bool,
    work: PathBuf,
    machine: Machine,
}

impl SizeRun {
    fn prepare(args: &BenchScaleArgs, size: usize, work: &Path, machine: &Machine) -> Result<Self> {
        let (text, scenario) = scenario_for(size)?;
        let path = work.join(format!("fleet-{size}.toml"));
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
        Ok(Self {
            size,
            processes: size.div_ceil(args.followers_per_process).max(1),
            scenario: path,
            dt: scenario.dt.get(),
            ticks: args.ticks,
            seconds: args.seconds,
            secure: !args.insecure,
            work: work.to_path_buf(),
            machine: machine.clone(),
        })
    }

    fn rate_hz(&self) -> f64 {
        1.0 / self.dt
    }

    /// Where the peers of `part` write their logs.
    fn logs_of(&self, part: &str) -> PathBuf {
        self.work.join("logs").join(format!("{}-{part}", self.size))
    }

    /// A failed part's message, with what ran out (see [`diagnose`]).
    fn failed(&self, part: &str, error: &anyhow::Error, evidence: &Evidence) -> String {
        let hint = exhaustion_in_logs(&self.logs_of(part));
        diagnose(&format!("{error:#}"), self.size, evidence, &self.machine, hint.as_deref())
    }

    fn up_args(&self, part: &str, mode: &str, ticks: u64, recorded: bool) -> (UpArgs, String, PathBuf) {
        let fleet = format!("scale-{}-{part}", self.size);
        let logs = self.logs_of(part);
        let records = self.work.join("records").join(format!("{}-{part}", self.size));
        let mut args = UpArgs::for_bench(BASE_PRESET, &fleet, mode, ticks, self.secure)
            .with_scenario(&self.scenario)
            .logging_to(&logs)
            .with_follower_processes(self.processes);
        if recorded {
            args = args.recording_to(&records);
        }
        (args, fleet, records)
    }

    async fn lockstep(&self) -> Outcome<Lockstep> {
        let mut evidence = Evidence::default();
        let run = self.lockstep_run(LOCKSTEP, false, &mut evidence).await;
        let run = run.map_err(|e| self.failed(LOCKSTEP, &e, &evidence))?;
        Ok(Lockstep {
            ticks: self.ticks,
            ticks_per_s: run.ticks_per_s,
            cpu_us_per_follower_tick: run.cpu_us_per_follower_tick,
        })
    }

    async fn recorded(&self) -> Outcome<Recorded> {
        let mut evidence = Evidence::default();
        let measured = async {
            let run = self.lockstep_run(RECORDED, true, &mut evidence).await?;
            let report = run.recorder.context("no recorder report")?;
            let robots = (self.size + 1) as f64;
            let robot_hours = robots * self.ticks as f64 * self.dt / 3600.0;
            Ok::<_, anyhow::Error>(Recorded {
                ticks_per_s: run.ticks_per_s,
                cpu_us_per_follower_tick: run.cpu_us_per_follower_tick,
                // The report counts the whole run; the timed ticks ran at `ticks_per_s`.
                messages_per_s: round(report.messages as f64 / self.ticks as f64 * run.ticks_per_s, 0),
                lost: report.lost,
                mb_per_robot_hour: round(report.bytes as f64 / 1e6 / robot_hours, 2),
            })
        };
        let measured = measured.await;
        measured.map_err(|e| self.failed(RECORDED, &e, &evidence))
    }

    /// One lockstep run of `self.ticks`, timed from the first quarter's end.
    async fn lockstep_run(&self, part: &str, recorded: bool, evidence: &mut Evidence) -> Result<LockstepRun> {
        let (args, fleet_name, records) = self.up_args(part, "lockstep", self.ticks, recorded);
        let keys = FleetKeys::new(&fleet_name).map_err(anyhow::Error::msg)?;
        let watch = Arc::new(Mutex::new(ClockWatch::new(self.ticks / 4, u64::MAX)));
        let limit = PART_OVERHEAD + Duration::from_secs_f64(self.ticks as f64 / SLOWEST_LOCKSTEP);
        let outcome = run_fleet(&args, &keys, &watch, limit, evidence, None).await?;
        let w = lock(&watch);
        let (Some((from_tick, from)), Some((to_tick, to))) = (&w.start, &w.end) else {
            bail!("the watcher saw no clock from tick {} to the run's end", w.from_tick);
        };
        let ticks = to_tick.saturating_sub(*from_tick);
        let seconds = to.at.duration_since(from.at).as_secs_f64();
        let cpu: Duration = to.cpu_since(from).iter().sum();
        let ticks_per_s = finite(ticks as f64 / seconds, "ticks per second")?;
        let cpu_us =
            finite(cpu.as_secs_f64() * 1e6 / (ticks as f64 * self.size as f64), "CPU per follower-tick")?;
        let recorder = if recorded { Some(recorder_outcome(&outcome, &records)?) } else { None };
        let _ = std::fs::remove_dir_all(&records);
        Ok(LockstepRun {
            ticks_per_s: round(ticks_per_s, 1),
            cpu_us_per_follower_tick: round(cpu_us, 1),
            recorder,
        })
    }

    async fn real_time(&self) -> Outcome<RealTime> {
        let mut evidence = Evidence::default();
        let measured = self.real_time_run(&mut evidence).await;
        measured.map_err(|e| self.failed(REAL_TIME, &e, &evidence))
    }

    async fn real_time_run(&self, evidence: &mut Evidence) -> Result<RealTime> {
        let rate = self.rate_hz();
        let measured_ticks = (self.seconds as f64 * rate).round() as u64;
        // One second more than measured, so the last status is read while the fleet runs.
        let total_ticks = measured_ticks + rate.round() as u64;
        let (args, fleet_name, records) = self.up_args(REAL_TIME, "real-time", total_ticks, true);
        let keys = FleetKeys::new(&fleet_name).map_err(anyhow::Error::msg)?;
        let watch = Arc::new(Mutex::new(ClockWatch::new(0, measured_ticks)));
        let mut poller = StatusPoller::new(
            Duration::from_secs(self.seconds),
            PLANT_DELAY_WINDOW / ((self.size + 1) as f64 * rate),
        );
        let limit = PART_OVERHEAD + Duration::from_secs_f64(total_ticks as f64 / rate);
        let outcome = run_fleet(&args, &keys, &watch, limit, evidence, Some(&mut poller)).await?;
        let report = recorder_outcome(&outcome, &records)?;
        let _ = std::fs::remove_dir_all(&records);
        let w = lock(&watch);
        let (Some((from_tick, from)), Some((to_tick, to))) = (&w.start, &w.end) else {
            bail!("the watcher saw no clock from the first tick to tick {measured_ticks}");
        };
        let wall = to.at.duration_since(from.at).as_secs_f64();
        let ticks_per_s = finite(to_tick.saturating_sub(*from_tick) as f64 / wall, "ticks per second")?;
        let cpu = to.cpu_since(from);
        let cpu_pct = cpu.map(|c| round(c.as_secs_f64() / wall * 100.0, 1));
        let fleet_cpu_pct = round(cpu.iter().sum::<Duration>().as_secs_f64() / wall * 100.0, 1);
        let rss_mb = to.peak_rss_by_service().map(|b| round(b as f64 / 1e6, 1));
        let (latency_p50, latency_p99) =
            combine_readings(&poller.readings, "latency_p50_us", "latency_p99_us")
                .context("the plant reported no state → command latency")?;
        let (delay_p50, delay_p99) = combine_readings(&poller.readings, "delay_p50_us", "delay_p99_us")
            .context("the plant reported no state → command delay")?;
        let braked = outcome.braked.len() as u64;
        let mut result = RealTime {
            seconds: round(wall, 2),
            ticks_per_s: round(ticks_per_s, 2),
            latency_p50_ms: round(latency_p50 / 1e3, 3),
            latency_p99_ms: round(latency_p99 / 1e3, 3),
            delay_p50_ms: round(delay_p50 / 1e3, 3),
            delay_p99_ms: round(delay_p99 / 1e3, 3),
            braked,
            recorder_lost: report.lost,
            recorder_messages_per_s: round(report.messages as f64 / (total_ticks as f64 * self.dt), 0),
            fleet_cpu_pct,
            cpu_pct,
            rss_mb,
            limit: String::new(),
        };
        let machine_busy =
            from.machine.zip(to.machine).and_then(|(a, b)| usage::machine_busy_pct(a, b, self.machine.cores));
        result.limit =
            real_time_limit(&result, rate, &outcome.braked, self.size, evidence, &self.machine, machine_busy);
        Ok(result)
    }
}

/// What a lockstep run measured.
struct LockstepRun {
    ticks_per_s: f64,
    cpu_us_per_follower_tick: f64,
    recorder: Option<RecorderReport>,
}

/// What the fleet left behind once stopped: its recorder's log, and the robots braked.
struct FleetOutcome {
    logs: PathBuf,
    /// Robots the plant braked for a command timeout, sorted.
    braked: BTreeSet<String>,
}

fn finite(value: f64, what: &str) -> Result<f64> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        bail!("{what} is not a positive number ({value})")
    }
}

/// `value` rounded to `decimals`, so the CSV holds what the tables print.
fn round(value: f64, decimals: i32) -> f64 {
    let scale = 10f64.powi(decimals);
    (value * scale).round() / scale
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Starts the fleet of `args`, runs it to its end (or `limit`), and stops it. The clock
/// and the plant's events are watched all along; `evidence` gathers what the fleet used,
/// for the diagnosis of a failure.
async fn run_fleet(
    args: &UpArgs,
    keys: &FleetKeys,
    watch: &Arc<Mutex<ClockWatch>>,
    limit: Duration,
    evidence: &mut Evidence,
    mut poller: Option<&mut StatusPoller>,
) -> Result<FleetOutcome> {
    let deadline = tokio::time::Instant::now() + limit;
    let (mut fleet, _, _) = LocalFleet::plant(args).await?;
    let session = fleet.session().clone();
    let w = Arc::clone(watch);
    let clock = session
        .declare_subscriber(keys.clock())
        .callback(move |sample| {
            if let Some(c) = flotilla_fleet::wire::decode_clock(&sample) {
                lock(&w).saw(c.tick, c.finished, Instant::now());
            }
        })
        .await
        .map_err(|e| anyhow!("cannot watch the clock: {e}"));
    let braked: Arc<Mutex<BTreeSet<String>>> = Arc::default();
    let b = Arc::clone(&braked);
    let events = session
        .declare_subscriber(keys.events())
        .callback(move |sample| {
            if let Ok(event) = decode_sample::<v1::FleetEvent>(&sample)
                && event.kind() == v1::FleetEventKind::RobotStopped
                && event.detail.starts_with("command timeout")
            {
                lock(&b).insert(event.subject);
            }
        })
        .await
        .map_err(|e| anyhow!("cannot watch the fleet's events: {e}"));
    let started = match (clock, events) {
        (Ok(clock), Ok(events)) => fleet.controllers().map(|()| (clock, events)),
        (Err(e), _) | (_, Err(e)) => Err(e),
    };
    let _subscribers = match started {
        Ok(subscribers) => subscribers,
        Err(e) => {
            fleet.shut_down(&Ending::Interrupted("error"), None).await;
            return Err(e);
        }
    };
    let processes = fleet.processes();
    lock(watch).processes.clone_from(&processes);
    let keys_for_status = keys.clone();
    let mut sampling = tokio::time::interval(SAMPLE_EVERY);
    let ending = loop {
        tokio::select! {
            ending = fleet.next_ending() => break Some(ending),
            () = tokio::time::sleep_until(deadline) => break None,
            _ = sampling.tick() => {
                evidence.sample(&processes);
                if let Some(poller) = poller.as_deref_mut() {
                    let first = lock(watch).first_at;
                    poller.poll_if_due(&session, &keys_for_status, first).await;
                }
            }
        }
    };
    let timed_out = ending.is_none();
    let ending = ending.unwrap_or(Ending::Interrupted("the benchmark's time limit"));
    let late = fleet.shut_down(&ending, None).await;
    let logs = fleet.logs.clone();
    if let Ending::Failed(failure) = &ending {
        bail!("{failure}");
    }
    if timed_out {
        let last = lock(watch).last_tick;
        bail!(
            "the run did not end within {} s (the clock reached tick {})",
            limit.as_secs(),
            last.map_or("none".to_owned(), |t| t.to_string())
        );
    }
    if let Some(failure) = late.first() {
        bail!("{failure}");
    }
    let braked = std::mem::take(&mut *lock(&braked));
    Ok(FleetOutcome { logs, braked })
}

/// The clock as the watcher sees it, and the fleet's usage read on the ticks that bracket
/// the measured window (in the clock callback, so the reads sit exactly on those ticks).
#[derive(Debug)]
struct ClockWatch {
    /// The fleet's processes, once started.
    processes: Vec<(String, u32)>,
    /// The first tick of the measured window.
    from_tick: u64,
    /// The tick that ends it (or the run's last clock, whichever comes first).
    to_tick: u64,
    start: Option<(u64, Sample)>,
    end: Option<(u64, Sample)>,
    first_at: Option<Instant>,
    last_tick: Option<u64>,
}

impl ClockWatch {
    fn new(from_tick: u64, to_tick: u64) -> Self {
        Self {
            processes: Vec::new(),
            from_tick,
            to_tick,
            start: None,
            end: None,
            first_at: None,
            last_tick: None,
        }
    }

    fn saw(&mut self, tick: u64, finished: bool, now: Instant) {
        self.first_at.get_or_insert(now);
        self.last_tick = Some(tick);
        if self.processes.is_empty() {
            return;
        }
        if self.start.is_none() && tick >= self.from_tick {
            self.start = Some((tick, Sample::take(&self.processes)));
        } else if self.start.is_some() && self.end.is_none() && (finished || tick >= self.to_tick) {
            self.end = Some((tick, Sample::take(&self.processes)));
        }
    }
}

/// Every fleet process's usage at one moment.
#[derive(Debug, Clone)]
struct Sample {
    at: Instant,
    usage: Vec<(String, ProcessUsage)>,
    /// The whole machine's CPU ticks, read at the same moment.
    machine: Option<usage::MachineCpu>,
}

impl Sample {
    /// Reads every process of `processes` that still runs.
    fn take(processes: &[(String, u32)]) -> Self {
        let at = Instant::now();
        let usage = processes
            .iter()
            .filter_map(|(label, pid)| usage::read(*pid).ok().map(|u| (label.clone(), u)))
            .collect();
        Self { at, usage, machine: usage::machine_cpu_ticks() }
    }

    /// CPU time per service since `earlier`, counting processes read both times.
    fn cpu_since(&self, earlier: &Self) -> [Duration; 4] {
        let mut by_service = [Duration::ZERO; 4];
        for (label, now) in &self.usage {
            if let Some((_, then)) = earlier.usage.iter().find(|(l, _)| l == label) {
                by_service[Service::of(label) as usize] += now.cpu.saturating_sub(then.cpu);
            }
        }
        by_service
    }

    fn peak_rss_by_service(&self) -> [u64; 4] {
        let mut by_service = [0u64; 4];
        for (label, usage) in &self.usage {
            by_service[Service::of(label) as usize] += usage.peak_rss_bytes;
        }
        by_service
    }
}

/// What the fleet used while a part ran, sampled every [`SAMPLE_EVERY`]: what a failure's
/// diagnosis is made of.
#[derive(Debug, Default)]
struct Evidence {
    first: Option<Sample>,
    last: Option<Sample>,
    /// The least memory available seen, bytes.
    min_available: Option<u64>,
}

impl Evidence {
    fn sample(&mut self, processes: &[(String, u32)]) {
        let sample = Sample::take(processes);
        if self.first.is_none() {
            self.first = Some(sample.clone());
        }
        self.last = Some(sample);
        if let Some(available) = usage::mem_available_bytes() {
            self.min_available = Some(self.min_available.map_or(available, |m| m.min(available)));
        }
    }

    /// The fleet's CPU share between the first and the last sample, % of one core.
    fn fleet_cpu_pct(&self) -> Option<f64> {
        let (first, last) = (self.first.as_ref()?, self.last.as_ref()?);
        let wall = last.at.duration_since(first.at).as_secs_f64();
        (wall > 0.5).then(|| last.cpu_since(first).iter().sum::<Duration>().as_secs_f64() / wall * 100.0)
    }
}

/// Reads the plant's status at most every `every` from the first tick, and once more at
/// the end of the measured `window`.
struct StatusPoller {
    window: Duration,
    every: Duration,
    next: Option<Instant>,
    done: bool,
    readings: Vec<Value>,
}

impl StatusPoller {
    /// `plant_window_s`: how many seconds of delays the plant's status summarises.
    fn new(window: Duration, plant_window_s: f64) -> Self {
        // Readings a little closer than the plant's window, so together they cover the run.
        let every = Duration::from_secs_f64((0.9 * plant_window_s).max(1.0));
        Self { window, every, next: None, done: false, readings: Vec::new() }
    }

    async fn poll_if_due(&mut self, session: &zenoh::Session, keys: &FleetKeys, first: Option<Instant>) {
        let Some(first) = first else { return };
        let end = first + self.window;
        let next = *self.next.get_or_insert_with(|| (first + self.every).min(end));
        if self.done || Instant::now() < next {
            return;
        }
        match crate::bench::plant_status(session, keys).await {
            Ok(status) => self.readings.push(status),
            Err(e) => tracing::debug!("no status: {e:#}"),
        }
        if next >= end {
            self.done = true;
        } else {
            self.next = Some((next + self.every).min(end));
        }
    }
}

/// The median of the readings' p50s and the worst of their p99s (`key50`, `key99`, µs);
/// `None` when no reading has them.
fn combine_readings(readings: &[Value], key50: &str, key99: &str) -> Option<(f64, f64)> {
    let mut p50: Vec<f64> = readings.iter().filter_map(|r| r[key50].as_f64()).collect();
    let p99 = readings.iter().filter_map(|r| r[key99].as_f64()).reduce(f64::max)?;
    p50.sort_by(f64::total_cmp);
    let median = *p50.get(p50.len() / 2)?;
    Some((median, p99))
}

/// The recorder's closing report and its file's size.
#[derive(Debug, Clone, PartialEq)]
struct RecorderReport {
    messages: u64,
    lost: u64,
    bytes: u64,
}

fn recorder_outcome(outcome: &FleetOutcome, records: &Path) -> Result<RecorderReport> {
    let log_path = outcome.logs.join("recorder.log");
    let log =
        std::fs::read_to_string(&log_path).with_context(|| format!("cannot read {}", log_path.display()))?;
    let (files, messages, lost) =
        parse_recorder_log(&log).with_context(|| format!("no closing report in {}", log_path.display()))?;
    let mut bytes = 0;
    for file in &files {
        let path = if file.is_absolute() { file.clone() } else { records.join(file) };
        bytes += std::fs::metadata(&path).with_context(|| format!("cannot read {}", path.display()))?.len();
    }
    Ok(RecorderReport { messages, lost, bytes })
}

/// The recorder's last words: `wrote FILE` lines, then `N messages, M lost`.
fn parse_recorder_log(log: &str) -> Option<(Vec<PathBuf>, u64, u64)> {
    let files =
        log.lines().filter_map(|l| l.strip_prefix("wrote ")).map(|f| PathBuf::from(f.trim())).collect();
    let counts = log.lines().rev().find_map(|l| {
        let (messages, rest) = l.trim().split_once(" messages, ")?;
        let lost = rest.strip_suffix(" lost")?;
        Some((messages.parse().ok()?, lost.parse().ok()?))
    })?;
    Some((files, counts.0, counts.1))
}

// ---------------------------------------------------------------------------------------
// The scenario.

/// The base preset's TOML with its generated count set to `followers`, and the scenario it
/// parses to (checked: it has exactly that many followers).
fn scenario_for(followers: usize) -> Result<(String, flotilla_scenario::Scenario)> {
    let base = flotilla_scenario::presets::text(BASE_PRESET).context("the fleet-1000 preset is missing")?;
    let text = with_generated_count(base, followers)?;
    let scenario = flotilla_scenario::parse(&text, &format!("{BASE_PRESET} with {followers} followers"))?;
    let formation = scenario.formation().map_err(anyhow::Error::msg)?;
    ensure!(
        formation.followers().len() == followers,
        "{BASE_PRESET} with count = {followers} has {} followers",
        formation.followers().len()
    );
    Ok((text, scenario))
}

/// Sets `count` of `[formation.generate]` and names the scenario after it, leaving every
/// other line as it is (the TOML is edited as text: this crate has no TOML writer, and
/// the result is parsed and checked by the caller).
fn with_generated_count(text: &str, count: usize) -> Result<String> {
    let mut section = String::new();
    let (mut counted, mut named) = (false, false);
    let mut out = String::with_capacity(text.len() + 16);
    for line in text.lines() {
        let trimmed = line.trim();
        if trimmed.starts_with('[') {
            section = trimmed.to_owned();
        }
        let key = trimmed.split('=').next().unwrap_or("").trim();
        if section == "[formation.generate]" && key == "count" && trimmed.contains('=') {
            let _ = writeln!(out, "count = {count}");
            counted = true;
        } else if section.is_empty() && key == "name" && trimmed.contains('=') {
            let _ = writeln!(out, "name = \"scale-{count}\"");
            named = true;
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    ensure!(counted && named, "{BASE_PRESET} has no `name` or no `[formation.generate]` `count` to set");
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// What ran out.

/// What a peer prints when a resource runs out (the OS's words, and Rust's for a failed
/// allocation), as its log shows it: the part's own error often says only that the plant
/// did not come up.
const EXHAUSTION_SIGNS: &[&str] = &[
    "Too many open files",
    "os error 24",
    "No space left on device",
    "os error 28",
    "Cannot allocate memory",
    "os error 12",
    "memory allocation of",
    "out of memory",
    "Address already in use",
    "os error 98",
    "Cannot assign requested address",
    "os error 99",
];

/// The first line of the part's logs (in `dir`, by file name) that says a resource ran
/// out, as `FILE: LINE`.
fn exhaustion_in_logs(dir: &Path) -> Option<String> {
    // The end of a log is enough: a resource runs out where the peer stops.
    const TAIL: u64 = 64 * 1024;
    let mut logs: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "log"))
        .collect();
    logs.sort();
    logs.iter().find_map(|path| {
        use std::io::{Read as _, Seek as _};
        let mut file = std::fs::File::open(path).ok()?;
        let length = file.metadata().ok()?.len();
        file.seek(std::io::SeekFrom::Start(length.saturating_sub(TAIL))).ok()?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes).ok()?;
        let text = String::from_utf8_lossy(&bytes);
        let line = text.lines().find(|l| EXHAUSTION_SIGNS.iter().any(|sign| l.contains(sign)))?;
        let name = path.file_name()?.to_string_lossy();
        let line: String = line.trim().chars().take(300).collect();
        Some(format!("{name}: {line}"))
    })
}

/// A failed part's message: what ran out (as far as its error, its peers' logs — `hint`,
/// from [`exhaustion_in_logs`] — and `/proc` tell), at what size, and why the part failed.
fn diagnose(error: &str, size: usize, evidence: &Evidence, machine: &Machine, hint: Option<&str>) -> String {
    let has =
        |needles: &[&str]| needles.iter().any(|n| error.contains(n) || hint.is_some_and(|h| h.contains(n)));
    let memory_low = memory_was_low(evidence, machine);
    let cpu = evidence.fleet_cpu_pct();
    let resource = if has(&["Too many open files", "os error 24"]) {
        let limit = usage::open_files_limit().map_or("unknown".to_owned(), |l| l.to_string());
        Some(format!("file descriptors (the open-files limit is {limit}; raise it with `ulimit -n`)"))
    } else if has(&["No space left on device", "os error 28"]) {
        Some("disk space".to_owned())
    } else if has(&["Cannot allocate memory", "os error 12", "out of memory"])
        || (has(&["signal: 9 (SIGKILL)"]) && memory_low.is_some())
    {
        Some(format!("memory ({})", memory_low.unwrap_or_else(|| "allocation failed".to_owned())))
    } else if has(&[
        "Address already in use",
        "os error 98",
        "Cannot assign requested address",
        "os error 99",
    ]) {
        Some("loopback ports".to_owned())
    } else if let Some(cpu) = cpu.filter(|c| *c >= CPU_EXHAUSTED * machine.cores as f64 * 100.0) {
        Some(format!("CPU (the fleet used {cpu:.0} % of {} %, {} cores)", machine.cores * 100, machine.cores))
    } else if has(&["signal: 9 (SIGKILL)"]) {
        Some("memory, probably (a peer was killed by SIGKILL, not by this benchmark: the kernel's OOM killer does that; see `dmesg`)".to_owned())
    } else {
        None
    };
    let seen = hint.map_or(String::new(), |h| format!(" (in its logs: {h})"));
    match resource {
        Some(resource) => format!("{resource} ran out at {size} followers: {error}{seen}"),
        None => {
            let cpu =
                cpu.map_or("not measured".to_owned(), |c| format!("{c:.0} % of {} %", machine.cores * 100));
            // Read now if the part ended before the first sample (the plant never came up).
            let memory = evidence
                .min_available
                .or_else(usage::mem_available_bytes)
                .map_or("not measured".to_owned(), |m| {
                    format!("at least {:.0} MB available", m as f64 / 1e6)
                });
            format!(
                "failed at {size} followers with no resource this benchmark watches exhausted (CPU {cpu}, memory {memory}): {error}{seen}"
            )
        }
    }
}

/// "`N` MB of `M` MB available" when the memory available fell below [`MEMORY_EXHAUSTED`].
fn memory_was_low(evidence: &Evidence, machine: &Machine) -> Option<String> {
    let available = evidence.min_available?;
    (machine.mem_total_bytes > 0 && (available as f64) < MEMORY_EXHAUSTED * machine.mem_total_bytes as f64)
        .then(|| {
            format!(
                "{:.0} MB of {:.0} MB available at the lowest",
                available as f64 / 1e6,
                machine.mem_total_bytes as f64 / 1e6
            )
        })
}

/// Empty when real time held at this size (no robot braked, p99 within target, nothing
/// lost, the clock kept its rate); otherwise what missed and what ran out.
fn real_time_limit(
    r: &RealTime,
    rate_hz: f64,
    braked: &BTreeSet<String>,
    size: usize,
    evidence: &Evidence,
    machine: &Machine,
    machine_busy_pct: Option<(f64, f64)>,
) -> String {
    let mut missed = Vec::new();
    if r.braked > 0 {
        let first: Vec<&str> = braked.iter().take(5).map(String::as_str).collect();
        let more = if braked.len() > first.len() { ", …" } else { "" };
        missed.push(format!("{} robots braked by a command timeout ({}{more})", r.braked, first.join(", ")));
    }
    if r.latency_p99_ms > LATENCY_P99_TARGET_MS {
        missed.push(format!("received p99 {:.2} ms > {LATENCY_P99_TARGET_MS} ms", r.latency_p99_ms));
    }
    if r.recorder_lost > 0 {
        missed.push(format!("the recorder lost {}", r.recorder_lost));
    }
    if r.ticks_per_s < RATE_KEPT * rate_hz {
        missed.push(format!("the clock kept {:.1} of {rate_hz:.0} ticks/s", r.ticks_per_s));
    }
    if missed.is_empty() {
        return String::new();
    }
    let cores = machine.cores as f64 * 100.0;
    // The fleet's processes are not charged for all the CPU they make the machine spend
    // (the kernel's loopback work, say): the machine's own count is looked at too.
    let busy = machine_busy_pct.filter(|(b, _)| *b >= CPU_EXHAUSTED * cores);
    let resource = if r.fleet_cpu_pct >= CPU_EXHAUSTED * cores {
        format!("CPU ran out at {size} followers (the fleet used {:.0} % of {cores:.0} %)", r.fleet_cpu_pct)
    } else if let Some((busy, stolen)) = busy {
        format!(
            "CPU ran out at {size} followers (the machine was {busy:.0} % busy of {cores:.0} %, {stolen:.0} % \
             stolen by its hypervisor, the fleet's processes {:.0} %)",
            r.fleet_cpu_pct
        )
    } else if let Some(memory) = memory_was_low(evidence, machine) {
        format!("memory ran out at {size} followers ({memory})")
    } else {
        let machine = machine_busy_pct.map_or(String::new(), |(b, stolen)| {
            format!(", the machine {b:.0} % busy, {stolen:.0} % of it stolen by its hypervisor")
        });
        format!(
            "neither CPU nor memory ran out at {size} followers (the fleet used {:.0} % of {cores:.0} %{machine})",
            r.fleet_cpu_pct
        )
    };
    format!("{resource}: {}", missed.join("; "))
}

// ---------------------------------------------------------------------------------------
// CSV: one row per size, the columns in one fixed order.

/// `(column, cell)` of a row, in the CSV's order.
fn cells(row: &ScaleRow) -> Vec<(&'static str, String)> {
    fn error<T>(outcome: &Outcome<T>) -> String {
        outcome.as_ref().err().cloned().unwrap_or_default()
    }
    let mut c = vec![
        ("followers", row.size.to_string()),
        ("follower_processes", row.follower_processes.to_string()),
        ("date", row.date.clone()),
        ("machine", row.machine.clone()),
        ("security", row.security.clone()),
    ];
    let l = row.lockstep.as_ref().ok();
    let v = |f: &dyn Fn(&Lockstep) -> String| l.map(f).unwrap_or_default();
    c.extend([
        ("lockstep_error", error(&row.lockstep)),
        ("lockstep_ticks", v(&|l| l.ticks.to_string())),
        ("lockstep_ticks_per_s", v(&|l| l.ticks_per_s.to_string())),
        ("lockstep_cpu_us_per_follower_tick", v(&|l| l.cpu_us_per_follower_tick.to_string())),
    ]);
    let r = row.recorded.as_ref().ok();
    let v = |f: &dyn Fn(&Recorded) -> String| r.map(f).unwrap_or_default();
    c.extend([
        ("recorded_error", error(&row.recorded)),
        ("recorded_ticks_per_s", v(&|r| r.ticks_per_s.to_string())),
        ("recorded_cpu_us_per_follower_tick", v(&|r| r.cpu_us_per_follower_tick.to_string())),
        ("recorder_messages_per_s", v(&|r| r.messages_per_s.to_string())),
        ("recorder_lost", v(&|r| r.lost.to_string())),
        ("recorder_mb_per_robot_hour", v(&|r| r.mb_per_robot_hour.to_string())),
    ]);
    let t = row.real_time.as_ref().ok();
    let v = |f: &dyn Fn(&RealTime) -> String| t.map(f).unwrap_or_default();
    c.extend([
        ("realtime_error", error(&row.real_time)),
        ("realtime_seconds", v(&|t| t.seconds.to_string())),
        ("realtime_ticks_per_s", v(&|t| t.ticks_per_s.to_string())),
        ("realtime_latency_p50_ms", v(&|t| t.latency_p50_ms.to_string())),
        ("realtime_latency_p99_ms", v(&|t| t.latency_p99_ms.to_string())),
        ("realtime_delay_p50_ms", v(&|t| t.delay_p50_ms.to_string())),
        ("realtime_delay_p99_ms", v(&|t| t.delay_p99_ms.to_string())),
        ("realtime_braked", v(&|t| t.braked.to_string())),
        ("realtime_recorder_lost", v(&|t| t.recorder_lost.to_string())),
        ("realtime_recorder_messages_per_s", v(&|t| t.recorder_messages_per_s.to_string())),
        ("realtime_fleet_cpu_pct", v(&|t| t.fleet_cpu_pct.to_string())),
    ]);
    for s in Service::ALL {
        c.push((s.cpu_column(), v(&|t| t.cpu_pct[s as usize].to_string())));
    }
    for s in Service::ALL {
        c.push((s.rss_column(), v(&|t| t.rss_mb[s as usize].to_string())));
    }
    c.push(("realtime_limit", v(&|t| t.limit.clone())));
    c
}

fn rows_to_csv(rows: &[ScaleRow]) -> String {
    let mut sorted: Vec<&ScaleRow> = rows.iter().collect();
    sorted.sort_by_key(|r| r.size);
    let mut out = String::new();
    let header: Vec<&str> = cells(&placeholder_row()).iter().map(|c| c.0).collect();
    out.push_str(&header.join(","));
    out.push('\n');
    for row in sorted {
        let line: Vec<String> = cells(row).into_iter().map(|(_, v)| csv_field(&v)).collect();
        out.push_str(&line.join(","));
        out.push('\n');
    }
    out
}

/// A row with every part failed: only its column names are used.
fn placeholder_row() -> ScaleRow {
    ScaleRow {
        size: 0,
        follower_processes: 0,
        date: String::new(),
        machine: String::new(),
        security: String::new(),
        lockstep: Err(String::new()),
        recorded: Err(String::new()),
        real_time: Err(String::new()),
    }
}

fn csv_field(value: &str) -> String {
    if value.contains([',', '"', '\n', '\r']) || value.trim() != value {
        format!("\"{}\"", value.replace('"', "\"\""))
    } else {
        value.to_owned()
    }
}

/// Records of a CSV text: fields separated by commas, quoted with `"` (doubled inside)
/// when they hold a comma, a quote or a line break.
fn parse_csv(text: &str) -> Result<Vec<Vec<String>>> {
    let (mut records, mut record, mut field) = (Vec::new(), Vec::new(), String::new());
    let (mut quoted, mut was_quoted) = (false, false);
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        if quoted {
            match c {
                '"' if chars.peek() == Some(&'"') => {
                    chars.next();
                    field.push('"');
                }
                '"' => quoted = false,
                c => field.push(c),
            }
            continue;
        }
        match c {
            '"' if field.is_empty() && !was_quoted => {
                quoted = true;
                was_quoted = true;
            }
            ',' => {
                record.push(std::mem::take(&mut field));
                was_quoted = false;
            }
            '\n' => {
                record.push(std::mem::take(&mut field));
                records.push(std::mem::take(&mut record));
                was_quoted = false;
            }
            '\r' => {}
            c => field.push(c),
        }
    }
    ensure!(!quoted, "a quoted field is not closed");
    if !field.is_empty() || !record.is_empty() || was_quoted {
        record.push(field);
        records.push(record);
    }
    Ok(records)
}

fn rows_from_csv(text: &str) -> Result<Vec<ScaleRow>> {
    let records = parse_csv(text)?;
    let (header, records) = records.split_first().context("the file is empty")?;
    let expected: Vec<&str> = cells(&placeholder_row()).iter().map(|c| c.0).collect();
    ensure!(
        header.iter().map(String::as_str).eq(expected.iter().copied()),
        "its header is not bench-scale's: expected {}",
        expected.join(",")
    );
    let mut rows = Vec::with_capacity(records.len());
    for (i, record) in records.iter().enumerate() {
        ensure!(
            record.len() == header.len(),
            "line {}: {} fields, expected {}",
            i + 2,
            record.len(),
            header.len()
        );
        let cell: BTreeMap<&str, &str> =
            header.iter().map(String::as_str).zip(record.iter().map(String::as_str)).collect();
        rows.push(row_from_cells(&cell).with_context(|| format!("line {}", i + 2))?);
    }
    rows.sort_by_key(|r| r.size);
    Ok(rows)
}

fn row_from_cells(cell: &BTreeMap<&str, &str>) -> Result<ScaleRow> {
    let text = |name: &str| -> Result<String> {
        cell.get(name).map(|v| (*v).to_owned()).with_context(|| format!("no column {name}"))
    };
    let number = |name: &str| -> Result<f64> {
        let v = text(name)?;
        v.parse().with_context(|| format!("{name}: `{v}` is not a number"))
    };
    let count = |name: &str| -> Result<u64> {
        let v = text(name)?;
        v.parse().with_context(|| format!("{name}: `{v}` is not a count"))
    };
    let part = |name: &str| -> Result<Option<String>> {
        let e = text(&format!("{name}_error"))?;
        Ok((!e.is_empty()).then_some(e))
    };
    let lockstep = match part("lockstep")? {
        Some(e) => Err(e),
        None => Ok(Lockstep {
            ticks: count("lockstep_ticks")?,
            ticks_per_s: number("lockstep_ticks_per_s")?,
            cpu_us_per_follower_tick: number("lockstep_cpu_us_per_follower_tick")?,
        }),
    };
    let recorded = match part("recorded")? {
        Some(e) => Err(e),
        None => Ok(Recorded {
            ticks_per_s: number("recorded_ticks_per_s")?,
            cpu_us_per_follower_tick: number("recorded_cpu_us_per_follower_tick")?,
            messages_per_s: number("recorder_messages_per_s")?,
            lost: count("recorder_lost")?,
            mb_per_robot_hour: number("recorder_mb_per_robot_hour")?,
        }),
    };
    let real_time = match part("realtime")? {
        Some(e) => Err(e),
        None => {
            let mut cpu_pct = [0.0; 4];
            let mut rss_mb = [0.0; 4];
            for s in Service::ALL {
                cpu_pct[s as usize] = number(s.cpu_column())?;
                rss_mb[s as usize] = number(s.rss_column())?;
            }
            Ok(RealTime {
                seconds: number("realtime_seconds")?,
                ticks_per_s: number("realtime_ticks_per_s")?,
                latency_p50_ms: number("realtime_latency_p50_ms")?,
                latency_p99_ms: number("realtime_latency_p99_ms")?,
                delay_p50_ms: number("realtime_delay_p50_ms")?,
                delay_p99_ms: number("realtime_delay_p99_ms")?,
                braked: count("realtime_braked")?,
                recorder_lost: count("realtime_recorder_lost")?,
                recorder_messages_per_s: number("realtime_recorder_messages_per_s")?,
                fleet_cpu_pct: number("realtime_fleet_cpu_pct")?,
                cpu_pct,
                rss_mb,
                limit: text("realtime_limit")?,
            })
        }
    };
    Ok(ScaleRow {
        size: usize::try_from(count("followers")?)?,
        follower_processes: usize::try_from(count("follower_processes")?)?,
        date: text("date")?,
        machine: text("machine")?,
        security: text("security")?,
        lockstep,
        recorded,
        real_time,
    })
}

// ---------------------------------------------------------------------------------------
// Tables, targets, the section and the figure.

/// Three significant digits, or whole numbers from 100 up.
fn sig(value: f64) -> String {
    let a = value.abs();
    if a >= 100.0 {
        format!("{value:.0}")
    } else if a >= 10.0 {
        format!("{value:.1}")
    } else if a >= 1.0 {
        format!("{value:.2}")
    } else {
        format!("{value:.3}")
    }
}

const FAILED: &str = "failed (below)";

/// The lockstep and the real-time tables (Markdown), then each failure and each
/// real-time limit, by size.
fn tables(rows: &[ScaleRow]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| followers | follower processes | lockstep ticks/s | CPU per follower-tick | recorded: ticks/s | CPU per follower-tick | recorder messages/s | lost | MB per robot-hour |"
    );
    let _ = writeln!(out, "|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in rows {
        let lockstep = match &r.lockstep {
            Ok(l) => format!("{} | {} µs", sig(l.ticks_per_s), sig(l.cpu_us_per_follower_tick)),
            Err(_) => format!("{FAILED} | "),
        };
        let recorded = match &r.recorded {
            Ok(c) => format!(
                "{} | {} µs | {} | {} | {}",
                sig(c.ticks_per_s),
                sig(c.cpu_us_per_follower_tick),
                sig(c.messages_per_s),
                c.lost,
                sig(c.mb_per_robot_hour)
            ),
            Err(_) => format!("{FAILED} | | | | "),
        };
        let _ = writeln!(out, "| {} | {} | {lockstep} | {recorded} |", r.size, r.follower_processes);
    }
    let _ = writeln!(out);
    let services: Vec<&str> = Service::ALL.iter().map(|s| s.name()).collect();
    let _ = writeln!(
        out,
        "| followers | real time: ticks/s | received p50 / p99 | applied p50 / p99 | braked | recorder lost | fleet CPU | CPU % {} | peak RSS MB {} |",
        services.join(" / "),
        services.join(" / ")
    );
    let _ = writeln!(out, "|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in rows {
        let cells = match &r.real_time {
            Ok(t) => format!(
                "{} | {} / {} ms | {} / {} ms | {} | {} | {:.0} % | {} | {} |",
                sig(t.ticks_per_s),
                sig(t.latency_p50_ms),
                sig(t.latency_p99_ms),
                sig(t.delay_p50_ms),
                sig(t.delay_p99_ms),
                t.braked,
                t.recorder_lost,
                t.fleet_cpu_pct,
                t.cpu_pct.map(|v| format!("{v:.0}")).join(" / "),
                t.rss_mb.map(|v| format!("{v:.0}")).join(" / "),
            ),
            Err(_) => format!("{FAILED} | | | | | | | |"),
        };
        let _ = writeln!(out, "| {} | {cells}", r.size);
    }
    let mut notes = Vec::new();
    for r in rows {
        for (part, error) in [
            ("lockstep", r.lockstep.as_ref().err()),
            ("lockstep with the recorder", r.recorded.as_ref().err()),
            ("real time", r.real_time.as_ref().err()),
        ] {
            if let Some(error) = error {
                notes.push(format!("- **{} followers, {part}, failed**: {}", r.size, one_line(error)));
            }
        }
        if let Ok(t) = &r.real_time
            && !t.limit.is_empty()
        {
            notes.push(format!("- **{} followers, real time not held**: {}", r.size, t.limit));
        }
    }
    if !notes.is_empty() {
        let _ = writeln!(out);
        for note in notes {
            let _ = writeln!(out, "{note}");
        }
    }
    out
}

/// A message on one line, for a Markdown list item.
fn one_line(text: &str) -> String {
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// "**holds**" or "**fails**".
fn verdict(holds: bool) -> &'static str {
    if holds { "**holds**" } else { "**fails**" }
}

/// The issue's targets, each held or failed with its figure.
fn targets(rows: &[ScaleRow]) -> String {
    let mut out = String::from("Targets (issue 12):\n");
    // Cost flat within 1.5× from 10 to 1000 followers.
    let costs: Vec<(usize, f64)> = rows
        .iter()
        .filter(|r| (10..=1000).contains(&r.size))
        .filter_map(|r| r.lockstep.as_ref().ok().map(|l| (r.size, l.cpu_us_per_follower_tick)))
        .collect();
    let span_measured = costs.iter().any(|c| c.0 == 10) && costs.iter().any(|c| c.0 == 1000);
    let lowest = costs.iter().copied().min_by(|a, b| a.1.total_cmp(&b.1));
    let highest = costs.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1));
    match (span_measured, lowest, highest) {
        (true, Some(lo), Some(hi)) => {
            let ratio = hi.1 / lo.1;
            let _ = writeln!(
                out,
                "- cost per follower-tick (CPU of all processes, lockstep) flat within {COST_FLATNESS_TARGET}× from 10 to 1000 followers: {} — {ratio:.2}× ({} µs at {} to {} µs at {} followers)",
                verdict(ratio <= COST_FLATNESS_TARGET),
                sig(lo.1),
                lo.0,
                sig(hi.1),
                hi.0
            );
        }
        _ => {
            let have: Vec<String> = costs.iter().map(|c| c.0.to_string()).collect();
            let _ = writeln!(
                out,
                "- cost per follower-tick flat within {COST_FLATNESS_TARGET}× from 10 to 1000 followers: not measured (needs lockstep results at 10 and 1000 followers; have {})",
                if have.is_empty() { "none".to_owned() } else { have.join(", ") }
            );
        }
    }
    // Real time at 50 Hz with 1000 followers for 60 s.
    let target = rows.iter().find(|r| r.size == REAL_TIME_TARGET_SIZE);
    let (row, note) = match target {
        Some(row) => (Some(row), String::new()),
        None => {
            let largest = rows.iter().max_by_key(|r| r.size);
            let note = largest.map_or(String::new(), |r| {
                format!(" — not run at {REAL_TIME_TARGET_SIZE}; shown at {} followers for reference", r.size)
            });
            (largest, note)
        }
    };
    let head = format!(
        "- real time at 50 Hz with {REAL_TIME_TARGET_SIZE} followers for {REAL_TIME_TARGET_SECONDS:.0} s{note}"
    );
    match row.map(|r| (r.size, &r.real_time)) {
        None => {
            let _ = writeln!(out, "{head}: not measured");
        }
        Some((size, Err(e))) => {
            let _ = writeln!(out, "{head}: **fails** — the run at {size} followers failed: {}", one_line(e));
        }
        Some((_, Ok(t))) => {
            let short = if t.seconds + 0.5 < REAL_TIME_TARGET_SECONDS {
                format!(" (measured over {:.0} s only)", t.seconds)
            } else {
                String::new()
            };
            let _ = writeln!(out, "{head}{short}:");
            let _ = writeln!(
                out,
                "  - no robot braked by a command timeout: {} — {} braked",
                verdict(t.braked == 0),
                t.braked
            );
            let _ = writeln!(
                out,
                "  - state → command p99 ≤ {LATENCY_P99_TARGET_MS} ms: {} — {} ms received (p50 {} ms)",
                verdict(t.latency_p99_ms <= LATENCY_P99_TARGET_MS),
                sig(t.latency_p99_ms),
                sig(t.latency_p50_ms)
            );
            let _ = writeln!(
                out,
                "  - the recorder lossless: {} — {} lost",
                verdict(t.recorder_lost == 0),
                t.recorder_lost
            );
        }
    }
    out
}

/// The text between the markers: what was measured and how, the command and the machine,
/// the tables, the targets and the figure.
fn section(rows: &[ScaleRow], command: &str, plots: Option<(&str, &str)>) -> String {
    let first = rows.first();
    let machine = first.map_or("unknown machine", |r| r.machine.as_str());
    let date = first.map_or("unknown date", |r| r.date.as_str());
    let security = match first.map(|r| r.security.as_str()) {
        Some("TCP") => "plain TCP (`--insecure`)",
        _ => "mutual TLS with the fleet's access control, as `flotilla up` runs by default",
    };
    let lockstep_ticks = rows.iter().find_map(|r| r.lockstep.as_ref().ok().map(|l| l.ticks));
    let seconds = rows.iter().find_map(|r| r.real_time.as_ref().ok().map(|t| t.seconds));
    let mut out = String::new();
    let _ = writeln!(
        out,
        "<!-- Written by `flotilla bench-scale --section` (scripts/bench-scale.sh): the next run replaces everything between the markers. -->"
    );
    let _ = writeln!(out);
    let _ = writeln!(
        out,
        "**What:** each size is the `fleet-1000` scenario (paper-fit's controller and noise at 50 Hz, a generated tree of branching 4) with its generated count set to the size, run as a real local fleet by `flotilla up`'s machinery — plant, leader, recorder and follower processes on loopback, {security}; followers in the processes the table gives (one per 250 by default). Three runs per size: lockstep without the recorder ({} ticks, the first quarter not timed), lockstep with it, and real time at 50 Hz with it ({}). CPU is the run time of every fleet process's threads (`/proc/<pid>/task/*/schedstat`) read on the first timed tick and on the last; CPU per follower-tick divides it by followers × ticks. Recorder messages are what it wrote (each state also as `/tf` and a pose); MB per robot-hour is its file per robot and hour of simulated time. Latencies are the plant's own (`control/status`): state published → command received, and → applied (the wait for the next 20 ms step included); p99 is the worst of readings that each cover at most the plant's last 100 000 delays, the run's first second included. Peak RSS is `VmHWM` summed over a service's processes.",
        lockstep_ticks.map_or("N".to_owned(), |t| t.to_string()),
        seconds.map_or("N s".to_owned(), |s| format!("{s:.0} s measured"))
    );
    let _ = writeln!(out);
    let _ = writeln!(out, "**Command** (release build; {machine}; {date}):");
    let _ = writeln!(out);
    let _ = writeln!(out, "```sh\n{command}\n```");
    let _ = writeln!(out);
    out.push_str(&tables(rows));
    let _ = writeln!(out);
    out.push_str(&targets(rows).replacen("Targets (issue 12):", "**Targets** (issue 12):\n", 1));
    if let Some((png, svg)) = plots {
        let _ = writeln!(out);
        let _ = writeln!(out, "![The fleet's cost against its size, log-log]({png}) ([SVG]({svg}))");
    }
    out
}

/// `text` with the lines between the bench-scale markers replaced by `body`; every byte
/// outside them, the marker lines included, kept as it was.
fn replace_section(text: &str, body: &str) -> Result<String> {
    let begin = text
        .find(BEGIN_MARKER)
        .with_context(|| format!("no `{BEGIN_MARKER}` line: add the markers where the section goes"))?;
    ensure!(
        text[begin + BEGIN_MARKER.len()..].find(BEGIN_MARKER).is_none(),
        "`{BEGIN_MARKER}` appears twice"
    );
    let after_begin = begin + BEGIN_MARKER.len();
    let end = after_begin
        + text[after_begin..]
            .find(END_MARKER)
            .with_context(|| format!("no `{END_MARKER}` after `{BEGIN_MARKER}`"))?;
    let mut out = String::with_capacity(text.len() + body.len());
    out.push_str(&text[..after_begin]);
    out.push('\n');
    out.push_str(body.trim_end_matches('\n'));
    out.push('\n');
    out.push_str(&text[end..]);
    Ok(out)
}

/// The figure: six log-log panels against fleet size; a failed part is a missing point.
fn scale_figure(rows: &[ScaleRow]) -> flotilla_figures::ScaleFigure {
    use flotilla_figures::{ScaleFigure, ScaleGuide, ScalePanel, ScaleSeries};
    let series = |label: &str, value: &dyn Fn(&ScaleRow) -> Option<f64>| ScaleSeries {
        label: label.to_owned(),
        points: rows.iter().map(|r| (r.size as f64, value(r))).collect(),
    };
    let lockstep = |f: fn(&Lockstep) -> f64| move |r: &ScaleRow| r.lockstep.as_ref().ok().map(f);
    let recorded = |f: fn(&Recorded) -> f64| move |r: &ScaleRow| r.recorded.as_ref().ok().map(f);
    let real_time = |f: &dyn Fn(&RealTime) -> f64| {
        rows.iter().map(|r| r.real_time.as_ref().ok().map(f)).collect::<Vec<_>>()
    };
    let from = |label: &str, values: Vec<Option<f64>>| ScaleSeries {
        label: label.to_owned(),
        points: rows.iter().map(|r| r.size as f64).zip(values).collect(),
    };
    let rate =
        flotilla_scenario::presets::load(BASE_PRESET).and_then(Result::ok).map_or(50.0, |s| 1.0 / s.dt.get());
    let per_service = |pick: fn(&RealTime) -> [f64; 4]| -> Vec<ScaleSeries> {
        Service::ALL.iter().map(|&s| from(s.name(), real_time(&|t| pick(t)[s as usize]))).collect()
    };
    let mut cpu_series = per_service(|t| t.cpu_pct);
    cpu_series.push(from("whole fleet", real_time(&|t| t.fleet_cpu_pct)));
    ScaleFigure {
        title: "How the fleet's cost grows with its size".to_owned(),
        x_label: "followers".to_owned(),
        panels: vec![
            ScalePanel {
                title: "Lockstep ticks per second".to_owned(),
                y_label: "ticks/s".to_owned(),
                series: vec![
                    series("without recorder", &lockstep(|l| l.ticks_per_s)),
                    series("with recorder", &recorded(|r| r.ticks_per_s)),
                ],
                guides: vec![ScaleGuide { label: format!("real time, {rate:.0} Hz"), value: rate }],
            },
            ScalePanel {
                title: format!("Real time at {rate:.0} Hz: state → command received"),
                y_label: "ms".to_owned(),
                series: vec![
                    from("p50", real_time(&|t| t.latency_p50_ms)),
                    from("p99", real_time(&|t| t.latency_p99_ms)),
                ],
                guides: vec![ScaleGuide {
                    label: format!("target p99 {LATENCY_P99_TARGET_MS} ms"),
                    value: LATENCY_P99_TARGET_MS,
                }],
            },
            ScalePanel {
                title: "CPU per follower-tick, all processes (lockstep)".to_owned(),
                y_label: "µs".to_owned(),
                series: vec![
                    series("without recorder", &lockstep(|l| l.cpu_us_per_follower_tick)),
                    series("with recorder", &recorded(|r| r.cpu_us_per_follower_tick)),
                ],
                guides: vec![],
            },
            ScalePanel {
                title: format!("CPU per service, real time at {rate:.0} Hz"),
                y_label: "% of one core".to_owned(),
                series: cpu_series,
                guides: vec![],
            },
            ScalePanel {
                title: "Peak resident memory per service (real time)".to_owned(),
                y_label: "MB".to_owned(),
                series: per_service(|t| t.rss_mb),
                guides: vec![],
            },
            ScalePanel {
                title: "Recorder: messages written per second".to_owned(),
                y_label: "messages/s".to_owned(),
                series: vec![
                    series("lockstep (as fast as it goes)", &recorded(|r| r.messages_per_s)),
                    from(&format!("real time, {rate:.0} Hz"), real_time(&|t| t.recorder_messages_per_s)),
                ],
                guides: vec![],
            },
        ],
    }
}

/// `t` as a UTC calendar date, `YYYY-MM-DD` (days to civil date, after Howard Hinnant's
/// `civil_from_days`).
fn utc_date(t: SystemTime) -> String {
    let days = t.duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_secs() / 86_400);
    let z = i64::try_from(days).unwrap_or(0) + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}")
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // test: a panic is the failure report
mod tests {
    use super::*;

    fn real_time(limit: &str) -> RealTime {
        RealTime {
            seconds: 60.02,
            ticks_per_s: 49.98,
            latency_p50_ms: 0.912,
            latency_p99_ms: 3.25,
            delay_p50_ms: 10.1,
            delay_p99_ms: 19.875,
            braked: 0,
            recorder_lost: 0,
            recorder_messages_per_s: 250_125.0,
            fleet_cpu_pct: 143.5,
            cpu_pct: [40.5, 3.0, 80.0, 20.0],
            rss_mb: [35.5, 20.1, 160.0, 50.25],
            limit: limit.to_owned(),
        }
    }

    fn rows() -> Vec<ScaleRow> {
        let row = |size: usize, cost: f64| ScaleRow {
            size,
            follower_processes: size.div_ceil(250),
            date: "2026-12-16".to_owned(),
            machine: "2 × Intel(R) Xeon(R) Processor, 24.1 GB memory".to_owned(),
            security: "mTLS".to_owned(),
            lockstep: Ok(Lockstep { ticks: 400, ticks_per_s: 1090.5, cpu_us_per_follower_tick: cost }),
            recorded: Ok(Recorded {
                ticks_per_s: 700.25,
                cpu_us_per_follower_tick: 80.0,
                messages_per_s: 12_345.0,
                lost: 0,
                mb_per_robot_hour: 93.75,
            }),
            real_time: Ok(real_time("")),
        };
        let mut failed = row(1000, 48.0);
        failed.recorded = Err(
            "memory ran out at 1000 followers: \"the recorder\" failed (signal: 9 (SIGKILL)),\nlog: /tmp/x"
                .into(),
        );
        failed.real_time =
            Ok(real_time("CPU ran out at 1000 followers (the fleet used 196 % of 200 %): 3 robots braked"));
        vec![row(3, 480.0), row(10, 40.0), row(100, 46.0), failed]
    }

    #[test]
    fn csv_round_trips_every_row_with_failures_and_quotes() {
        let rows = rows();
        let csv = rows_to_csv(&rows);
        assert_eq!(rows_from_csv(&csv).unwrap(), rows);
        // Sorted by size and one header line, whatever order the rows come in.
        let mut reversed = rows.clone();
        reversed.reverse();
        assert_eq!(rows_to_csv(&reversed), csv);
        assert!(
            csv.starts_with("followers,follower_processes,date,machine,security,lockstep_error,"),
            "{csv}"
        );
        assert_eq!(csv.lines().count(), 1 + rows.len() + 1, "one quoted message spans two lines");
    }

    #[test]
    fn a_csv_of_another_shape_is_refused() {
        assert!(rows_from_csv("").is_err());
        let err = rows_from_csv("followers,x\n3,4\n").unwrap_err().to_string();
        assert!(err.contains("header"), "{err}");
        let mut csv = rows_to_csv(&rows());
        csv.push_str("7,1\n");
        assert!(rows_from_csv(&csv).is_err(), "a short line");
        assert!(parse_csv("a,\"open\n").is_err());
        assert_eq!(parse_csv("a,\"b,\"\"c\"\"\"\n,\n").unwrap(), vec![vec!["a", "b,\"c\""], vec!["", ""]]);
    }

    #[test]
    fn the_section_replaces_only_what_lies_between_the_markers() {
        let text = "# Benchmarks\n\nbefore\n<!-- bench-scale:begin -->\nold\ntext\n<!-- bench-scale:end -->\nafter\r\n  kept  \n";
        let replaced = replace_section(text, "new body\n\n").unwrap();
        assert_eq!(
            replaced,
            "# Benchmarks\n\nbefore\n<!-- bench-scale:begin -->\nnew body\n<!-- bench-scale:end -->\nafter\r\n  kept  \n"
        );
        // Replacing again with the same body changes nothing.
        assert_eq!(replace_section(&replaced, "new body").unwrap(), replaced);
        let err = replace_section("no markers here\n", "x").unwrap_err().to_string();
        assert!(err.contains("<!-- bench-scale:begin -->"), "{err}");
        let err = replace_section("<!-- bench-scale:begin -->\n", "x").unwrap_err().to_string();
        assert!(err.contains("<!-- bench-scale:end -->"), "{err}");
        let twice = "<!-- bench-scale:begin -->\n<!-- bench-scale:begin -->\n<!-- bench-scale:end -->\n";
        assert!(replace_section(twice, "x").is_err());
        let backwards = "<!-- bench-scale:end -->\n<!-- bench-scale:begin -->\n";
        assert!(replace_section(backwards, "x").is_err());
    }

    #[test]
    fn the_section_names_the_command_the_machine_and_every_target() {
        let body = section(
            &rows(),
            "scripts/bench-scale.sh",
            Some(("docs/bench/scale.png", "docs/bench/scale.svg")),
        );
        assert!(body.contains("```sh\nscripts/bench-scale.sh\n```"), "{body}");
        assert!(body.contains("2 × Intel(R) Xeon(R) Processor, 24.1 GB memory; 2026-12-16"), "{body}");
        assert!(
            body.contains("![The fleet's cost against its size, log-log](docs/bench/scale.png)"),
            "{body}"
        );
        // 10 → 1000: 40 to 48 µs.
        assert!(body.contains("within 1.5× from 10 to 1000 followers: **holds** — 1.20×"), "{body}");
        assert!(body.contains("no robot braked by a command timeout: **holds**"), "{body}");
        assert!(body.contains("p99 ≤ 5 ms: **holds** — 3.25 ms"), "{body}");
        assert!(
            body.contains(
                "- **1000 followers, lockstep with the recorder, failed**: memory ran out at 1000 followers:"
            ),
            "{body}"
        );
        assert!(body.contains("- **1000 followers, real time not held**: CPU ran out"), "{body}");
        assert!(!body.contains(BEGIN_MARKER) && !body.contains(END_MARKER));
    }

    #[test]
    fn targets_say_what_was_not_measured() {
        let rows: Vec<ScaleRow> = rows().into_iter().filter(|r| r.size <= 10).collect();
        let text = targets(&rows);
        assert!(
            text.contains("not measured (needs lockstep results at 10 and 1000 followers; have 10)"),
            "{text}"
        );
        assert!(text.contains("not run at 1000; shown at 10 followers for reference"), "{text}");
    }

    #[test]
    fn the_scenario_is_the_large_preset_with_the_size_as_its_count() {
        let (text, scenario) = scenario_for(10).unwrap();
        assert_eq!(scenario.name, "scale-10");
        assert_eq!(scenario.formation().unwrap().followers().len(), 10);
        assert_eq!(scenario.dt.get(), 0.02);
        let base = flotilla_scenario::presets::text(BASE_PRESET).unwrap();
        assert_eq!(text.lines().count(), base.lines().count(), "only two lines change");
        assert!(with_generated_count("name = \"x\"\n", 3).is_err());
    }

    #[test]
    fn the_recorders_closing_report_is_read_from_its_log() {
        let log =
            "INFO flotilla_fleet::recorder: recording\nwrote /tmp/r/scale-3.mcap\n1234 messages, 2 lost\n";
        assert_eq!(parse_recorder_log(log), Some((vec![PathBuf::from("/tmp/r/scale-3.mcap")], 1234, 2)));
        assert_eq!(parse_recorder_log("error: disk full\n"), None);
    }

    #[test]
    fn status_readings_give_the_median_p50_and_the_worst_p99() {
        let readings: Vec<Value> = [(900, 2500), (1100, 4000), (1000, 3000)]
            .iter()
            .map(|&(p50, p99)| serde_json::json!({ "latency_p50_us": p50, "latency_p99_us": p99 }))
            .chain([serde_json::json!({ "latency_p50_us": null })])
            .collect();
        assert_eq!(combine_readings(&readings, "latency_p50_us", "latency_p99_us"), Some((1000.0, 4000.0)));
        assert_eq!(combine_readings(&[], "latency_p50_us", "latency_p99_us"), None);
    }

    #[test]
    fn a_failure_names_the_resource_that_ran_out_and_the_size() {
        let machine = Machine { model: "x".into(), cores: 2, mem_total_bytes: 10_000_000_000 };
        let mut evidence = Evidence::default();
        let text = diagnose(
            "follower f1 failed: error: Too many open files (os error 24)",
            1000,
            &evidence,
            &machine,
            None,
        );
        assert!(text.starts_with("file descriptors (the open-files limit is "), "{text}");
        assert!(text.contains("ran out at 1000 followers: follower f1 failed"), "{text}");
        // The part's error says only that the plant did not come up; its log says why.
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("leader.log"), "INFO up\n").unwrap();
        std::fs::write(
            dir.path().join("plant.log"),
            "INFO start\n  WARN zenoh_link_tls::unicast: No space left on device (os error 28)\nINFO terminated\n",
        )
        .unwrap();
        let hint = exhaustion_in_logs(dir.path()).unwrap();
        assert_eq!(hint, "plant.log: WARN zenoh_link_tls::unicast: No space left on device (os error 28)");
        let text = diagnose("the plant did not come up within 15 s", 10, &evidence, &machine, Some(&hint));
        assert_eq!(
            text,
            "disk space ran out at 10 followers: the plant did not come up within 15 s (in its logs: plant.log: \
             WARN zenoh_link_tls::unicast: No space left on device (os error 28))"
        );
        assert_eq!(exhaustion_in_logs(&dir.path().join("missing")), None);
        evidence.min_available = Some(100_000_000);
        let text = diagnose("the recorder failed (signal: 9 (SIGKILL)): …", 500, &evidence, &machine, None);
        assert!(
            text.starts_with("memory (100 MB of 10000 MB available at the lowest) ran out at 500 followers"),
            "{text}"
        );
        evidence.min_available = Some(9_000_000_000);
        let text = diagnose("the run did not end within 300 s", 3, &evidence, &machine, None);
        assert!(
            text.starts_with("failed at 3 followers with no resource this benchmark watches exhausted"),
            "{text}"
        );
    }

    #[test]
    fn real_time_that_holds_has_no_limit_and_one_that_misses_says_why() {
        let machine = Machine { model: "x".into(), cores: 2, mem_total_bytes: 10_000_000_000 };
        let evidence = Evidence::default();
        let held = real_time("");
        assert_eq!(real_time_limit(&held, 50.0, &BTreeSet::new(), 10, &evidence, &machine, None), "");
        let mut missed = real_time("");
        missed.braked = 2;
        missed.latency_p99_ms = 7.5;
        missed.fleet_cpu_pct = 190.0;
        let braked: BTreeSet<String> = ["f7".to_owned(), "f9".to_owned()].into();
        let text = real_time_limit(&missed, 50.0, &braked, 1000, &evidence, &machine, Some((150.0, 0.0)));
        assert_eq!(
            text,
            "CPU ran out at 1000 followers (the fleet used 190 % of 200 %): 2 robots braked by a command timeout (f7, f9); received p99 7.50 ms > 5 ms"
        );
        // The fleet's processes below the mark, the machine above it.
        missed.fleet_cpu_pct = 170.0;
        let text = real_time_limit(&missed, 50.0, &braked, 1000, &evidence, &machine, Some((195.0, 5.0)));
        assert!(
            text.starts_with(
                "CPU ran out at 1000 followers (the machine was 195 % busy of 200 %, 5 % stolen by its hypervisor, \
                 the fleet's processes 170 %)"
            ),
            "{text}"
        );
        let text = real_time_limit(&missed, 50.0, &braked, 1000, &evidence, &machine, Some((120.0, 30.0)));
        assert!(text.starts_with("neither CPU nor memory ran out"), "{text}");
    }

    #[test]
    fn the_figure_has_a_missing_point_for_a_failed_part() {
        let figure = scale_figure(&rows());
        assert_eq!(figure.panels.len(), 6);
        let recorded = &figure.panels[0].series[1];
        assert_eq!(recorded.points.last(), Some(&(1000.0, None)));
        assert_eq!(figure.panels[0].guides[0].value, 50.0);
    }

    #[test]
    fn dates_are_utc_calendar_days() {
        let at = |s: u64| utc_date(SystemTime::UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01");
        assert_eq!(at(951_868_800), "2000-03-01");
        assert_eq!(at(1_798_675_200 + 86_399), "2026-12-31");
    }
}
