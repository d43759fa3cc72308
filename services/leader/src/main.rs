//! `flotilla-leader`: drives a Flotilla fleet's leader robot, from the scenario's motion
//! profile or from an operator's velocity commands.

use std::process::ExitCode;

use clap::Parser;
use flotilla_fleet::leader::{self, LeaderSource};
use flotilla_fleet::{CommonArgs, RunArgs, args::service_main};

/// The fleet leader's controller.
#[derive(Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    #[command(flatten)]
    run: RunArgs,
    /// Where commands come from: profile (the scenario's motion) or teleop (the latest
    /// velocity put on flotilla/<fleet>/robot/<leader>/teleop).
    #[arg(long, default_value = "profile", value_parser = ["profile", "teleop"])]
    source: String,
}

fn main() -> ExitCode {
    let args = Args::parse();
    service_main(
        || {
            let keys = args.common.keys()?;
            let zenoh_config = args.common.zenoh_config()?;
            let (_, config) = args.run.load()?;
            let source = if args.source == "teleop" {
                LeaderSource::Teleop
            } else {
                LeaderSource::Profile(config.leader_motion)
            };
            Ok((zenoh_config, keys, config.formation.leader().to_string(), config.dt, source))
        },
        |(zenoh_config, keys, leader_id, dt, source)| async move {
            let session = flotilla_fleet::args::open(zenoh_config).await?;
            leader::run(session, keys, &leader_id, dt, source).await
        },
    )
}
