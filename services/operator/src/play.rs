//! `flotilla play FILE.mcap`: a recording put back on the fleet's keys
//! ([`flotilla_analysis::play`]), standing in for the plant.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Result, bail};
use flotilla_analysis::play::{PlayOptions, play};
use flotilla_fleet::CommonArgs;

/// `flotilla play` options.
#[derive(clap::Args)]
pub struct PlayArgs {
    /// The recording (.mcap).
    file: PathBuf,
    /// Simulated seconds per second (2: twice as fast; `inf`: as fast as the network takes).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Seconds to wait for listeners before playing anyway.
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    wait: f64,
    /// Wait for a peer of each of these roles (e.g. `analysis,recorder`); by default, for
    /// any subscriber of the error samples.
    #[arg(long, value_delimiter = ',', value_name = "ROLES")]
    wait_for: Vec<String>,
    /// Seconds to stay up after the last message (the run description still answered), so
    /// who listened can be asked what it saw.
    #[arg(long, default_value_t = 0.0, value_name = "SECONDS")]
    hold: f64,
    #[command(flatten)]
    common: CommonArgs,
}

fn seconds(name: &str, value: f64) -> Result<Duration> {
    if !(0.0..=86_400.0).contains(&value) {
        bail!("--{name} must be within 0..=86400 seconds, got {value}");
    }
    Ok(Duration::from_secs_f64(value))
}

/// Plays the file and prints what was put.
pub async fn run(args: PlayArgs) -> Result<()> {
    if args.speed.is_nan() || args.speed <= 0.0 {
        bail!("--speed must be positive (inf: as fast as possible), got {}", args.speed);
    }
    let wait_for = args
        .wait_for
        .iter()
        .map(|name| {
            flotilla_fleet::keys::Role::parse(name).ok_or_else(|| {
                anyhow::anyhow!("--wait-for {name}: unknown role; use recorder, analysis, live, …")
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let options = PlayOptions { speed: args.speed, wait_for, wait_timeout: seconds("wait", args.wait)? };
    let hold = seconds("hold", args.hold)?;
    if !args.file.is_file() {
        bail!("{}: no such file", args.file.display());
    }
    let keys = args.common.keys()?;
    // The player stands in for the plant: a secured fleet's player speaks as plant/plant.
    let session = args.common.open(&flotilla_fleet::security::Identity::plant()).await?;
    let played = play(&session, &keys, &args.file, &options).await?;
    let total: u64 = played.messages.values().sum();
    let kinds: Vec<String> = played.messages.iter().map(|(k, n)| format!("{n} {k}")).collect();
    println!(
        "played {}: {} ticks, {total} messages ({})",
        args.file.display(),
        played.ticks,
        kinds.join(", ")
    );
    tokio::time::sleep(hold).await;
    Ok(())
}
