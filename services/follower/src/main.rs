//! `flotilla-follower`: one or many follower robots' controllers (stable tracking or EKF,
//! by the scenario and `--method`), each tracking the waypoint its leader defines.

use std::process::ExitCode;

use anyhow::bail;
use clap::Parser;
use flotilla_core::rng::SeedTree;
use flotilla_fleet::follower::StateFeed;
use flotilla_fleet::follower::{self, FollowerOptions};
use flotilla_fleet::{CommonArgs, RunArgs, args::service_main};

/// Follower controllers of a Flotilla fleet.
#[derive(Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    #[command(flatten)]
    run: RunArgs,
    /// Follower to host (repeat or comma-separate to host several in this process).
    #[arg(long = "id", env = "FLOTILLA_FOLLOWER_ID", value_delimiter = ',', required_unless_present = "all")]
    ids: Vec<String>,
    /// Host every follower of the scenario's formation.
    #[arg(long)]
    all: bool,
    /// Seconds over which followers brake to a stop when the fleet leader disappears
    /// (simulated time).
    #[arg(long, env = "FLOTILLA_BRAKE_TIME", default_value_t = 1.0)]
    brake_time: f64,
    /// Where the robots' states are read: `fleet`, the plant's one `states` message a tick,
    /// or `per-robot`, each robot's `robot/<id>/state` (to measure the difference).
    #[arg(long, env = "FLOTILLA_STATE_FEED", value_enum, default_value_t = StateFeed::Fleet)]
    state_feed: StateFeed,
    /// Real time: milliseconds without the plant's clock after which the controllers count
    /// themselves cut off from their robots and say so (a dead-man timer; the plant holds
    /// the robots), until the clock returns.
    #[arg(long, env = "FLOTILLA_CLOCK_TIMEOUT_MS", default_value_t = 1000, value_name = "MS")]
    clock_timeout_ms: u64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let run_index = args.run.run;
    service_main(
        || {
            let keys = args.common.keys()?;
            let (scenario, config) = args.run.load()?;
            let ids: Vec<String> = if args.all {
                config.formation.followers().iter().map(|s| s.id.to_string()).collect()
            } else {
                args.ids.clone()
            };
            for id in &ids {
                if config.formation.slot(&id.as_str().into()).is_none() {
                    bail!("--id {id}: not a follower of the scenario's formation");
                }
            }
            if !(args.brake_time.is_finite() && args.brake_time >= 0.0) {
                bail!("--brake-time must be finite and non-negative");
            }
            if args.clock_timeout_ms == 0 {
                bail!("--clock-timeout-ms must be at least 1");
            }
            // One process hosting several followers speaks as the all-followers identity.
            let who = match ids.as_slice() {
                [one] => flotilla_fleet::security::Identity::follower(one)?,
                _ => flotilla_fleet::security::Identity::followers(),
            };
            let zenoh_config = args.common.zenoh_config(&who)?;
            let options = FollowerOptions {
                ids,
                brake_ticks: (args.brake_time / config.dt).round() as u64,
                state_feed: args.state_feed,
                clock_timeout: std::time::Duration::from_millis(args.clock_timeout_ms),
            };
            Ok((zenoh_config, keys, config, SeedTree::new(scenario.seed), options))
        },
        |(zenoh_config, keys, config, seeds, options)| {
            flotilla_fleet::reconnect::run_reconnecting(
                zenoh_config,
                args.common.zenoh_mode,
                move |session| {
                    follower::run(session, keys.clone(), config.clone(), seeds, run_index, options.clone())
                },
            )
        },
    )
}
