//! `flotilla`: the operator CLI. `up` launches a whole local fleet (plant, leader and
//! followers as separate processes on loopback) for a scenario and waits for it; the other
//! commands talk to a running fleet through its key expressions.

mod bench;
mod bench_live;
mod bench_scale;
mod client;
mod pki;
mod play;
mod replay;
mod router;
mod status;
mod up;
mod usage;

use std::io::Write as _;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use flotilla_fleet::CommonArgs;

/// Operate a Flotilla fleet.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    /// Show zenoh's own messages too (-v: warnings, -vv: debug).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Launch a local fleet for a scenario (plant, leader, followers as separate processes
    /// on loopback), print live RMS errors at the end, and wait for it to finish.
    Up(up::UpArgs),
    /// Read or change the formation.
    Formation {
        #[command(subcommand)]
        action: client::FormationAction,
    },
    /// Print the plant's status: mode, tick and rate, live peers by role, robots stopped and
    /// why, delays, refusals, actuator limits (one screen at any fleet size).
    Status {
        /// Print the whole status document as JSON instead.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        common: CommonArgs,
    },
    /// Exit 0 when a peer's liveliness token is present (a container healthcheck): asks as
    /// a Zenoh client, by default the peer listening on this host's port 7447.
    Health {
        /// The peer, as ROLE/ID: plant/plant, leader/leader, follower/f1, recorder/recorder,
        /// analysis/analysis, router/<host>.
        peer: String,
        /// How long to keep asking, seconds.
        #[arg(long, default_value_t = 2.0)]
        timeout: f64,
        /// The identity to ask with, as ROLE/ID (its certificate from --pki). Default: the
        /// peer's own, which is all its container holds.
        #[arg(long = "as", value_name = "ROLE/ID", value_parser = pki::parse_identity)]
        who: Option<flotilla_fleet::security::Identity>,
        #[command(flatten)]
        common: CommonArgs,
    },
    /// Pause the fleet's clock.
    Stop {
        #[command(flatten)]
        common: CommonArgs,
    },
    /// Resume the fleet's clock.
    Resume {
        #[command(flatten)]
        common: CommonArgs,
    },
    /// Put a recording back on the fleet's keys with its clock (standing in for the plant),
    /// so live analysis, the live view and any subscriber run on the file.
    Play(play::PlayArgs),
    /// Re-simulate a lockstep recording in-process from the file alone (a real-time one per
    /// component) and compare every sample with it, bit for bit: "identical: N samples"
    /// (exit 0), or the first divergence (exit 1).
    Replay {
        /// The recording (.mcap).
        file: std::path::PathBuf,
    },
    /// Measure the fleet: Zenoh round trip, lockstep ticks per second, real-time delays.
    Bench(bench::BenchArgs),
    /// Measure the recorder: the rate it sustains with zero loss, and the file size.
    BenchRecord(bench::RecordBenchArgs),
    /// Measure what the live view costs the fleet: lockstep ticks per second and
    /// real-time delays without it, with it, and with a client on every channel.
    BenchLive(bench_live::BenchLiveArgs),
    /// Measure how the fleet's cost grows with its size: lockstep, recorded and real-time
    /// runs per fleet size; tables, CSV, plots and the BENCHMARKS.md section.
    BenchScale(bench_scale::BenchScaleArgs),
    /// The echo side of `bench`'s round trip (started by `bench`).
    #[command(hide = true)]
    BenchPong(bench::PongArgs),
    /// Make and maintain the fleet's PKI: a CA, one key and certificate per identity.
    Pki {
        #[command(subcommand)]
        action: pki::PkiAction,
    },
    /// Run a Zenoh router for one host of a fleet spread over several: the host's peers
    /// connect to it, and it to the other hosts' routers.
    Router(router::RouterArgs),
    /// Send the leader a velocity (when it runs with --source teleop).
    Teleop {
        /// Linear velocity, m/s.
        #[arg(long, allow_negative_numbers = true)]
        v: f64,
        /// Angular velocity, rad/s.
        #[arg(long, allow_negative_numbers = true)]
        omega: f64,
        /// The leader's robot id.
        #[arg(long, default_value = "leader")]
        leader: String,
        #[command(flatten)]
        common: CommonArgs,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    flotilla_fleet::args::init_cli_tracing(cli.verbose);
    // Replay is pure computation: no runtime, its own exit codes.
    let command = match cli.command {
        Command::Replay { file } => return replay::run(&file),
        other => other,
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let outcome = runtime.block_on(async move {
        match command {
            Command::Up(args) => up::run(args).await,
            Command::Formation { action } => client::formation(action).await,
            Command::Status { json, common } => status::run(&common, json).await,
            Command::Health { peer, timeout, who, common } => {
                let timeout = std::time::Duration::try_from_secs_f64(timeout)
                    .map_err(|_| anyhow::anyhow!("--timeout must be a non-negative number of seconds"))?;
                client::health(&common, &peer, who.as_ref(), timeout).await
            }
            Command::Stop { common } => client::control(&common, "stop").await,
            Command::Resume { common } => client::control(&common, "resume").await,
            Command::Bench(args) => bench::run(args).await,
            Command::BenchPong(args) => bench::pong(args).await,
            Command::BenchRecord(args) => bench::record_throughput(args).await,
            Command::BenchLive(args) => bench_live::run(args).await,
            Command::Play(args) => play::run(args).await,
            // Answered above, before the runtime started.
            Command::Replay { .. } => Ok(()),
            Command::BenchScale(args) => bench_scale::run(args).await,
            Command::Pki { action } => pki::run(action),
            Command::Router(args) => router::run(args).await,
            Command::Teleop { v, omega, leader, common } => client::teleop(&common, &leader, v, omega).await,
        }
    });
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // Not `eprintln!`: after SIGHUP the terminal may be gone, and a panic here would
            // turn the failure's exit status into 101.
            let _ = writeln!(std::io::stderr(), "error: {}", flotilla_fleet::args::error_text(&e));
            // A second router of the same host is refused as a second peer is: status 2.
            if e.downcast_ref::<flotilla_fleet::presence::DuplicatePeer>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
