//! `flotilla-leader`: drives a Flotilla fleet's leader robot, from the scenario's motion
//! profile or from an operator's velocity commands.

use std::process::ExitCode;

use clap::Parser;
use flotilla_core::path::{PathFollower, parse_path};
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
    /// Where commands come from: profile (the scenario's motion), path (pure pursuit along
    /// the waypoints of --path at the scenario's leader speed) or teleop (the latest
    /// velocity put on flotilla/<fleet>/robot/<leader>/teleop).
    #[arg(long, default_value = "profile", value_parser = ["profile", "path", "teleop"])]
    source: String,
    /// Waypoints for --source path: one `x,y` per line (metres), `#` comments.
    #[arg(long, value_name = "FILE", required_if_eq("source", "path"))]
    path: Option<std::path::PathBuf>,
    /// Path mode: a waypoint counts as reached within this many metres.
    #[arg(long, default_value_t = 0.1)]
    arrive_radius: f64,
    /// Path mode: largest turn rate, rad/s.
    #[arg(long, default_value_t = 1.0)]
    omega_max: f64,
    /// Real time: milliseconds without the plant's clock after which the leader counts
    /// itself cut off from its robot (a dead-man timer): it says so, and a teleop leader
    /// forgets the operator's last velocity, so the robot starts again from a stop.
    #[arg(long, env = "FLOTILLA_CLOCK_TIMEOUT_MS", default_value_t = 1000, value_name = "MS")]
    clock_timeout_ms: u64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    service_main(
        || {
            let keys = args.common.keys()?;
            let (_, config) = args.run.load()?;
            let zenoh_config = args.common.zenoh_config(&flotilla_fleet::security::Identity::leader(
                config.formation.leader().as_str(),
            )?)?;
            let source = match (args.source.as_str(), &args.path) {
                ("teleop", _) => LeaderSource::Teleop,
                ("path", Some(file)) => {
                    let text = std::fs::read_to_string(file)
                        .map_err(|e| anyhow::anyhow!("--path {}: {e}", file.display()))?;
                    let points =
                        parse_path(&text).map_err(|e| anyhow::anyhow!("--path {}: {e}", file.display()))?;
                    let speed = config.leader_motion.speed;
                    LeaderSource::Path(
                        PathFollower::new(points, speed, args.arrive_radius, args.omega_max)
                            .map_err(|e| anyhow::anyhow!("--path {}: {e}", file.display()))?,
                    )
                }
                _ => LeaderSource::Profile(config.leader_motion),
            };
            if args.clock_timeout_ms == 0 {
                anyhow::bail!("--clock-timeout-ms must be at least 1");
            }
            let clock_timeout = std::time::Duration::from_millis(args.clock_timeout_ms);
            Ok((zenoh_config, keys, config.formation.leader().to_string(), config.dt, source, clock_timeout))
        },
        |(zenoh_config, keys, leader_id, dt, source, clock_timeout)| {
            flotilla_fleet::reconnect::run_reconnecting(
                zenoh_config,
                args.common.zenoh_mode,
                move |session| {
                    let (keys, leader_id, source) = (keys.clone(), leader_id.clone(), source.clone());
                    async move { leader::run(session, keys, &leader_id, dt, None, source, clock_timeout).await }
                },
            )
        },
    )
}
