//! `flotilla-repro bench`: throughput of the in-process Monte Carlo.
//!
//! Measures the full Table 1 of a scenario (default `paper-fit`: 2 methods × 2 noise
//! levels × 100 runs × 240 s at 10 ms, 3 followers ≈ 29 M follower-steps), then how the
//! time grows with the number of runs and with the number of followers, and prints a
//! Markdown table for BENCHMARKS.md. Wall-clock time; run it on an idle machine.

use std::fmt::Write as _;
use std::io::Write as _;
use std::time::Duration;

use anyhow::{Context, Result};
use flotilla_scenario::{Scenario, presets};

use crate::{Engine, RunOptions, run_experiment};

/// Benchmark options.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Preset whose Table 1 is timed.
    #[arg(long, default_value = "paper-fit")]
    preset: String,
    /// Repetitions of the full table (the median and the best are reported).
    #[arg(long, default_value_t = 5)]
    repeat: u32,
    /// Worker threads (default: one per core).
    #[arg(long)]
    threads: Option<std::num::NonZeroUsize>,
    /// Follower counts for the scaling table.
    #[arg(long, value_delimiter = ',', default_value = "3,10,100,1000")]
    followers: Vec<usize>,
    /// Simulated seconds per run in the follower-scaling table (kept short so 1000
    /// followers finish quickly; the cost per follower-step does not depend on it).
    #[arg(long, default_value_t = 24.0)]
    scaling_duration: f64,
}

struct Timing {
    label: String,
    steps: u64,
    best: Duration,
    median: Duration,
}

fn time(scenario: &Scenario, repeat: u32, threads: Option<usize>) -> Result<(u64, Duration, Duration)> {
    time_with(scenario, repeat, threads, Engine::Fastest)
}

fn time_with(
    scenario: &Scenario,
    repeat: u32,
    threads: Option<usize>,
    engine: Engine,
) -> Result<(u64, Duration, Duration)> {
    let options = RunOptions { threads, on_run_done: None, engine };
    let mut times = Vec::new();
    let mut steps = 0;
    for _ in 0..repeat.max(1) {
        let result = run_experiment(scenario, &options).context("benchmark scenario cannot run")?;
        steps = result.follower_steps();
        times.push(result.elapsed);
    }
    times.sort();
    Ok((steps, times[0], times[times.len() / 2]))
}

/// A scenario like `base` with `n` followers spread in a fan behind the leader, each
/// following the leader directly, built as TOML so it passes the same validation.
fn with_followers(base_text: &str, n: usize, duration: f64, runs: u32) -> Result<Scenario> {
    let mut text: String = base_text
        .lines()
        .take_while(|l| !l.starts_with("[formation]"))
        .filter(|l| !l.starts_with("runs =") && !l.starts_with("duration ="))
        .map(|l| format!("{l}\n"))
        .collect();
    text.insert_str(0, &format!("runs = {runs}\nduration = {duration:?}\n"));
    text.push_str("[formation]\nleader = \"leader\"\nfollowers = [\n");
    for i in 0..n {
        let ring = i / 8;
        let slot = i % 8;
        let distance = 0.2 * (1 + ring) as f64;
        let bearing = -90.0 + 180.0 * (slot as f64 + 0.5) / 8.0;
        let _ = writeln!(text, "  {{ id = \"f{i}\", distance = {distance:?}, bearing_deg = {bearing:?} }},");
    }
    text.push_str("]\n");
    Ok(flotilla_scenario::parse(&text, &format!("bench:{n}-followers"))?)
}

/// Runs the benchmark and prints the Markdown table.
pub fn run(args: &BenchArgs) -> Result<()> {
    let threads = args.threads.map(std::num::NonZeroUsize::get);
    let base_text = presets::text(&args.preset).with_context(|| {
        format!("unknown preset `{}`; presets: {}", args.preset, presets::names().join(", "))
    })?;
    let base = flotilla_scenario::parse(base_text, &args.preset)?;
    let mut rows = Vec::new();

    eprintln!("full Table 1 of `{}`, {} repetitions…", args.preset, args.repeat);
    let (steps, best, median) = time(&base, args.repeat, threads)?;
    rows.push(Timing {
        label: format!("Table 1 `{}` ({} runs, {} followers)", args.preset, base.runs, 3),
        steps,
        best,
        median,
    });

    // Each method alone: its cost per follower-step, batched (AVX2 where the CPU has it),
    // batched for the baseline instruction set, and one simulation a run, the path the
    // batched runs replace (the same bits), in the same run.
    let mut methods = Vec::new();
    for method in [flotilla_scenario::Method::StableTracking, flotilla_scenario::Method::Ekf] {
        methods.push((method, Engine::Fastest, "batched runs"));
        methods.push((method, Engine::BatchBaseline, "batched runs, baseline instructions (no AVX2)"));
        methods.push((method, Engine::PerRun, "one simulation a run"));
    }
    for (method, engine, how) in methods {
        eprintln!("{} alone, {how}…", method.as_str());
        let mut s = base.clone();
        s.methods = vec![method];
        let (steps, best, median) = time_with(&s, args.repeat, threads, engine)?;
        rows.push(Timing {
            label: format!("Table 1 `{}`, {} rows only, {how}", args.preset, method.as_str()),
            steps,
            best,
            median,
        });
    }
    for runs in [25u32, 50, 100] {
        eprintln!("runs = {runs}…");
        let mut s = base.clone();
        s.runs = std::num::NonZeroU32::new(runs).context("runs")?;
        let (steps, best, median) = time(&s, 3, threads)?;
        rows.push(Timing { label: format!("runs = {runs}, 240 s, 3 followers"), steps, best, median });
    }
    for &n in &args.followers {
        eprintln!("followers = {n}…");
        let s = with_followers(base_text, n, args.scaling_duration, 4)?;
        let (steps, best, median) = time(&s, 3, threads)?;
        rows.push(Timing {
            label: format!("followers = {n}, 4 runs, {} s", args.scaling_duration),
            steps,
            best,
            median,
        });
    }

    let threads_used = threads.unwrap_or_else(rayon::current_num_threads);
    let mut out = std::io::stdout().lock();
    writeln!(out, "threads: {threads_used}")?;
    writeln!(
        out,
        "| case | follower-steps | best (s) | median (s) | wall ns / follower-step | core ns / follower-step |"
    )?;
    writeln!(out, "|---|---:|---:|---:|---:|---:|")?;
    for r in rows {
        writeln!(
            out,
            "| {} | {} | {:.3} | {:.3} | {:.1} | {:.1} |",
            r.label,
            r.steps,
            r.best.as_secs_f64(),
            r.median.as_secs_f64(),
            r.median.as_secs_f64() * 1e9 / r.steps.max(1) as f64,
            r.median.as_secs_f64() * 1e9 * threads_used as f64 / r.steps.max(1) as f64
        )?;
    }
    Ok(())
}
