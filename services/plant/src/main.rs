//! `flotilla-plant`: the simulator peer of a Flotilla fleet. It owns every robot's true
//! state, applies commands with input noise, publishes states, measurements and the clock,
//! and answers the formation and control queryables, and `run`: the run it plays, so a
//! recorder or the live analysis takes it from the fleet (and refuses flags that disagree).

use std::process::ExitCode;
use std::time::Duration;

use anyhow::bail;
use clap::Parser;
use flotilla_core::formation::FormationLimits;
use flotilla_core::rng::SeedTree;
use flotilla_fleet::plant::{self, PlantOptions};
use flotilla_fleet::run_info::RunDescription;
use flotilla_fleet::{CommonArgs, RunArgs, args::service_main};
use flotilla_proto::ClockMode;

/// The simulator peer of a Flotilla fleet.
#[derive(Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    #[command(flatten)]
    run: RunArgs,
    /// Clock: lockstep (wait for every live controller each tick) or real-time.
    #[arg(long, env = "FLOTILLA_MODE", default_value = "lockstep", value_parser = ["lockstep", "real-time"])]
    mode: String,
    /// Ticks to run (default: the scenario's duration; 0: until stopped).
    #[arg(long, env = "FLOTILLA_TICKS")]
    ticks: Option<u64>,
    /// Start paused; `get flotilla/<fleet>/control/resume` starts the clock (environment:
    /// FLOTILLA_PAUSED=true).
    #[arg(long, env = "FLOTILLA_PAUSED", value_parser = clap::builder::FalseyValueParser::new())]
    paused: bool,
    /// Do not wait for the leader and every follower before tick 0.
    #[arg(long)]
    no_wait: bool,
    /// Also wait for a recorder before tick 0, so the recording starts at the first tick
    /// (the same as `--expect-recorders 1`).
    #[arg(long)]
    wait_for_recorder: bool,
    /// Wait for this many recorders before tick 0 (with the controllers, within
    /// `--start-timeout`), so every recording starts at the first tick.
    #[arg(long, env = "FLOTILLA_EXPECT_RECORDERS", default_value_t = 0)]
    expect_recorders: usize,
    /// Lockstep: a live controller or recorder that has not answered a tick within this
    /// many milliseconds is passed over (a controller's robot is held still, with an
    /// event) until it answers again.
    #[arg(long, env = "FLOTILLA_LOCKSTEP_TIMEOUT_MS", default_value_t = 2000)]
    lockstep_timeout_ms: u64,
    /// Real time: a command older than this many milliseconds brakes its robot.
    #[arg(long, env = "FLOTILLA_COMMAND_TIMEOUT_MS", default_value_t = 500)]
    command_timeout_ms: u64,
    /// Smallest desired distance a formation change may set, metres.
    #[arg(long, default_value_t = 0.05)]
    min_distance: f64,
    /// Largest desired distance a formation change may set, metres.
    #[arg(long, default_value_t = 10.0)]
    max_distance: f64,
    /// Seconds to wait for the expected peers (controllers, recorders) before tick 0; then
    /// the plant exits naming who is missing.
    #[arg(long, default_value_t = 60)]
    start_timeout: u64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    service_main(
        || {
            let keys = args.common.keys()?;
            let zenoh_config = args.common.zenoh_config(&flotilla_fleet::security::Identity::plant())?;
            // Read once: the text the run description carries is the scenario played.
            let (source, config) = args.run.load_source()?;
            if !(args.min_distance.is_finite()
                && args.max_distance.is_finite()
                && 0.0 <= args.min_distance
                && args.min_distance < args.max_distance)
            {
                bail!("--min-distance and --max-distance must be finite with 0 <= min < max");
            }
            if args.lockstep_timeout_ms == 0 || args.lockstep_timeout_ms > 3_600_000 {
                bail!("--lockstep-timeout-ms must be within 1..=3600000, got {}", args.lockstep_timeout_ms);
            }
            if args.command_timeout_ms == 0 || args.command_timeout_ms > 3_600_000 {
                bail!("--command-timeout-ms must be within 1..=3600000, got {}", args.command_timeout_ms);
            }
            if args.start_timeout == 0 || args.start_timeout > 86_400 {
                bail!("--start-timeout must be within 1..=86400 seconds, got {}", args.start_timeout);
            }
            if args.expect_recorders > 64 {
                bail!("--expect-recorders must be at most 64, got {}", args.expect_recorders);
            }

            let mode = if args.mode == "real-time" { ClockMode::RealTime } else { ClockMode::Lockstep };
            let description = RunDescription::new(
                &keys,
                &source,
                args.run.method,
                args.run.level,
                args.run.run,
                mode,
                args.ticks.unwrap_or(config.ticks),
            )?;
            let options = PlantOptions {
                mode,
                ticks: args.ticks,
                start_paused: args.paused,
                wait_for_controllers: !args.no_wait,
                expect_recorders: args.expect_recorders.max(usize::from(args.wait_for_recorder)),
                command_timeout: Duration::from_millis(args.command_timeout_ms),
                lockstep_timeout: Duration::from_millis(args.lockstep_timeout_ms),
                limits: FormationLimits { min_distance: args.min_distance, max_distance: args.max_distance },
                start_timeout: Duration::from_secs(args.start_timeout),
            };
            Ok((zenoh_config, keys, config, SeedTree::new(source.scenario.seed), description, options))
        },
        |(zenoh_config, keys, config, seeds, description, options)| async move {
            let session = flotilla_fleet::args::open(zenoh_config).await?;
            plant::run(session, keys, config, seeds, description, options).await
        },
    )
}
