//! `flotilla-repro`: reproduces Table 1 and Figures 2–5 of Dai et al. (2010) from a
//! scenario file, by in-process Monte Carlo.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use flotilla_repro::{RunOptions, bench, figures, report, run_experiment};
use flotilla_scenario::{Scenario, presets};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Reproduce the simulation section of "Leader-Follower Formation Control of Multi-robots
/// by Using a Stable Tracking Control Method" (Dai et al., ICSI 2010).
#[derive(Parser)]
#[command(version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario's Monte Carlo for every method and noise level; print Table 1 beside
    /// the paper's values and write table.json, table.csv and Figures 2-5.
    Run(RunArgs),
    /// List the shipped presets, or print one's TOML (to start a scenario of your own).
    Presets {
        /// Print this preset's TOML instead of listing names.
        name: Option<String>,
    },
    /// Measure throughput: the full Table 1, then scaling with runs and followers.
    Bench(bench::BenchArgs),
    /// The formation-switch experiment: the scenario's `[[schedule]]` of switches with the
    /// safety filter off and on, at every noise level; write switches.json, switches.md and
    /// the separation figure.
    Switches(SwitchesArgs),
    /// Run a grid of scenarios: each `--set PATH=SPEC` sweeps one numeric field, and every
    /// combination is a case, run as `run` would run it. Writes sweep.csv and sweep.json (a
    /// row per case, method and noise level: the swept values and the Table 1 figures) and,
    /// per method, noise level and metric (ensemble RMS x, y, θ), a heatmap over the first
    /// two axes; with one axis the heatmap is a single row, with more each combination of
    /// the others gets its own heatmaps (named in the title and the file name).
    #[command(after_help = SWEEP_EXAMPLES)]
    Sweep(SweepArgs),
}

const SWEEP_EXAMPLES: &str = "\
Examples:
  flotilla-repro sweep --preset paper-fit --runs 10 --set controller.kx=0.1:0.5:9 --set controller.ktheta=0.05,0.1,0.2
  flotilla-repro sweep my.toml --set noise.levels.1.sigma_v=0:0.2:5 --set dt=0.01,0.005

Every case is validated as a scenario file is before any runs; an integer field (runs,
seed) takes whole numbers. At most 10000 cases.";

#[derive(Args)]
struct SweepArgs {
    #[command(flatten)]
    scenario: ScenarioChoice,
    /// Sweep a numeric field: PATH is its dotted TOML path (controller.kx, leader.speed, dt,
    /// runs, noise.levels.1.sigma_v); SPEC is `a:b:n` (n evenly spaced values from a to b) or
    /// a list `a,b,c`. Repeat for more axes; the first given is the outermost.
    #[arg(long = "set", value_name = "PATH=SPEC", required = true)]
    sets: Vec<String>,
    #[command(flatten)]
    monte_carlo: MonteCarloArgs,
    /// Directory for sweep.csv, sweep.json and the heatmaps (created if missing).
    #[arg(long, value_name = "DIR", default_value = "results/sweep")]
    out: PathBuf,
    /// Do not draw the heatmaps.
    #[arg(long)]
    no_figures: bool,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Args)]
struct SwitchesArgs {
    /// Scenario TOML file (default: the `switches` preset).
    #[arg(value_name = "SCENARIO.toml", conflicts_with = "preset")]
    scenario: Option<PathBuf>,
    /// A shipped preset instead of a file.
    #[arg(long, value_name = "NAME")]
    preset: Option<String>,
    /// Override the scenario's number of runs per case.
    #[arg(long, value_name = "N")]
    runs: Option<std::num::NonZeroU32>,
    /// Directory for switches.json, switches.md and the figure (created if missing).
    #[arg(long, value_name = "DIR", default_value = "results/switches")]
    out: PathBuf,
    /// Do not draw the figure.
    #[arg(long)]
    no_figures: bool,
}

#[derive(Args)]
struct ScenarioChoice {
    /// Scenario TOML file.
    #[arg(value_name = "SCENARIO.toml", conflicts_with = "preset", required_unless_present = "preset")]
    scenario: Option<PathBuf>,
    /// A shipped preset instead of a file: paper-fit, paper-printed, fleet-100, fleet-1000 or switches
    /// (`flotilla-repro presets` lists them).
    #[arg(long, value_name = "NAME")]
    preset: Option<String>,
}

/// What `run` and `sweep` let the command line change about the Monte Carlo.
#[derive(Args)]
struct MonteCarloArgs {
    /// Override the scenario's number of runs per case.
    #[arg(long, value_name = "N")]
    runs: Option<std::num::NonZeroU32>,
    /// Override the scenario's seed.
    #[arg(long, value_name = "SEED")]
    seed: Option<u64>,
    /// Worker threads (default: one per core). The result does not depend on it.
    #[arg(long, value_name = "N")]
    threads: Option<std::num::NonZeroUsize>,
}

#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    scenario: ScenarioChoice,
    #[command(flatten)]
    monte_carlo: MonteCarloArgs,
    /// Directory for table.json, table.csv and the figures (created if missing).
    #[arg(long, value_name = "DIR", default_value = "results")]
    out: PathBuf,
    /// Do not draw Figures 2-5.
    #[arg(long)]
    no_figures: bool,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

fn load_scenario(choice: &ScenarioChoice) -> Result<Scenario> {
    let (text, origin) = scenario_text(choice)?;
    Ok(flotilla_scenario::parse(&text, &origin)?)
}

fn write(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

fn run(args: &RunArgs) -> Result<()> {
    let mut scenario = load_scenario(&args.scenario)?;
    if let Some(runs) = args.monte_carlo.runs {
        scenario.runs = runs;
    }
    if let Some(seed) = args.monte_carlo.seed {
        scenario.seed = seed;
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;

    let total = u64::from(scenario.runs.get())
        * (scenario.methods.len() * scenario.noise.levels.get_ref().len()) as u64;
    let bar = progress_bar(total, args.quiet);
    let tick = |n: u64| bar.inc(n);
    let options = RunOptions {
        threads: args.monte_carlo.threads.map(std::num::NonZeroUsize::get),
        on_run_done: Some(&tick),
        ..RunOptions::default()
    };
    let result = run_experiment(&scenario, &options).context("scenario cannot be simulated")?;
    bar.finish_and_clear();

    let mut stdout = std::io::stdout().lock();
    write!(stdout, "{}", report::text_table(&result))?;
    let steps = result.follower_steps();
    writeln!(
        stdout,
        "\n{} follower-steps in {:.3} s ({:.1} ns per follower-step)",
        steps,
        result.elapsed.as_secs_f64(),
        result.elapsed.as_secs_f64() * 1e9 / steps.max(1) as f64
    )?;
    write(&args.out.join("table.json"), &report::json(&result)?)?;
    write(&args.out.join("table.csv"), &report::csv(&result)?)?;
    let mut written = vec![args.out.join("table.json"), args.out.join("table.csv")];
    if !args.no_figures {
        written.extend(figures::draw(&scenario, &result, &args.out)?);
    }
    for path in written {
        writeln!(stdout, "wrote {}", path.display())?;
    }
    Ok(())
}

/// A bar over `total` runs on stderr, drawn only on a terminal and unless `quiet`.
fn progress_bar(total: u64, quiet: bool) -> ProgressBar {
    let bar = if quiet || !std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} runs ({eta} left)")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// The scenario's TOML text and the name its errors give it (the file, or `preset:NAME`).
fn scenario_text(choice: &ScenarioChoice) -> Result<(String, String)> {
    match (&choice.scenario, &choice.preset) {
        (Some(path), _) => {
            let origin = path.display().to_string();
            match std::fs::read_to_string(path) {
                Ok(text) => Ok((text, origin)),
                Err(cause) => Err(flotilla_scenario::ScenarioError::Io { origin, cause }.into()),
            }
        }
        (None, Some(name)) => match presets::text(name) {
            Some(text) => Ok((text.to_owned(), format!("preset:{name}"))),
            None => bail!("unknown preset `{name}`; presets: {}", presets::names().join(", ")),
        },
        (None, None) => bail!("give a scenario file or --preset NAME"),
    }
}

fn sweep(args: &SweepArgs) -> Result<()> {
    use flotilla_repro::sweep;
    let (text, origin) = scenario_text(&args.scenario)?;
    let overrides = sweep::Overrides { runs: args.monte_carlo.runs, seed: args.monte_carlo.seed };
    // Everything is validated before anything runs or is written.
    let plan = sweep::plan(&text, &origin, &args.sets, overrides)?;
    if !args.no_figures {
        sweep::check_figures(&plan.axes)?;
    }
    let total = plan.total_runs();
    let bar = progress_bar(total, args.quiet);
    let tick = |n: u64| bar.inc(n);
    let options = RunOptions {
        threads: args.monte_carlo.threads.map(std::num::NonZeroUsize::get),
        on_run_done: Some(&tick),
        ..RunOptions::default()
    };
    let result = sweep::run_sweep(&plan, &options).context("a case cannot be simulated")?;
    bar.finish_and_clear();
    eprintln!("{} cases, {total} runs in {:.2} s", result.cases.len(), result.elapsed.as_secs_f64());

    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut written = vec![args.out.join("sweep.csv"), args.out.join("sweep.json")];
    write(&written[0], &sweep::csv(&result)?)?;
    write(&written[1], &sweep::json(&result)?)?;
    if !args.no_figures {
        let figures = sweep::draw_heatmaps(
            &result,
            &args.out,
            &[flotilla_figures::Format::Png, flotilla_figures::Format::Svg],
        )
        .context("cannot draw the heatmaps")?;
        written.extend(figures);
    }
    let mut stdout = std::io::stdout().lock();
    write!(stdout, "{}", sweep::summary(&result))?;
    writeln!(stdout)?;
    for path in written {
        writeln!(stdout, "wrote {}", path.display())?;
    }
    Ok(())
}

fn switches(args: &SwitchesArgs) -> Result<()> {
    let choice = ScenarioChoice {
        scenario: args.scenario.clone(),
        preset: args.preset.clone().or_else(|| args.scenario.is_none().then(|| "switches".to_owned())),
    };
    let scenario = load_scenario(&choice)?;
    if !scenario.schedule.iter().any(|e| e.shape.is_some()) {
        bail!(
            "scenario `{}` schedules no formation switch: add [[schedule]] entries with a shape",
            scenario.name
        );
    }
    let runs = args.runs.map_or(scenario.runs.get(), std::num::NonZeroU32::get) as usize;
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let started = std::time::Instant::now();
    let experiment =
        flotilla_repro::switches::run_switches(&scenario, runs).context("scenario cannot be simulated")?;
    let table = flotilla_repro::switches::markdown(&experiment);
    let mut stdout = std::io::stdout().lock();
    writeln!(
        stdout,
        "Formation switches, scenario `{}`: {runs} runs per case, r = {} m, switches at {}\n",
        scenario.name,
        experiment.radius,
        experiment
            .switches
            .iter()
            .map(|(tick, shape)| format!("{:.1} s ({shape})", *tick as f64 * experiment.dt))
            .collect::<Vec<_>>()
            .join(", ")
    )?;
    write!(stdout, "{table}")?;
    writeln!(stdout, "\n{} cases in {:.2} s", experiment.cases.len(), started.elapsed().as_secs_f64())?;
    let json = serde_json::to_string_pretty(&experiment).context("the experiment as JSON")?;
    let mut written = vec![args.out.join("switches.json"), args.out.join("switches.md")];
    write(&written[0], &json)?;
    write(&written[1], &table)?;
    if !args.no_figures {
        written.extend(figures::draw_switches(&experiment, &args.out)?);
    }
    for path in written {
        writeln!(stdout, "wrote {}", path.display())?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let outcome = match &cli.command {
        Command::Run(args) => run(args),
        Command::Presets { name: None } => {
            let mut stdout = std::io::stdout().lock();
            presets::names().iter().try_for_each(|n| writeln!(stdout, "{n}")).map_err(Into::into)
        }
        Command::Presets { name: Some(name) } => match presets::text(name) {
            Some(text) => std::io::stdout().lock().write_all(text.as_bytes()).map_err(Into::into),
            None => Err(anyhow::anyhow!("unknown preset `{name}`; presets: {}", presets::names().join(", "))),
        },
        Command::Bench(args) => bench::run(args),
        Command::Switches(args) => switches(args),
        Command::Sweep(args) => sweep(args),
    };
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        // A closed pipe (`… | head`) is the reader's choice, not a failure.
        Err(e)
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
