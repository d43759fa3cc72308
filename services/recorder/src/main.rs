//! `flotilla-recorder`: a Zenoh peer that writes every pose, command and error sample of a
//! running fleet to MCAP, with our protobuf schemas and Foxglove's, so a user opens the
//! file in Foxglove and sees the formation at once. `flotilla-recorder recover` turns a
//! file cut short by a crash into a valid, indexed one.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use flotilla_core::sim::{Localisation, Method};
use flotilla_fleet::formation::FormationBook;
use flotilla_fleet::recorder::{self, RecorderServiceOptions, Recording};
use flotilla_fleet::{CommonArgs, RunArgs};
use flotilla_record::{Recorder, RecorderOptions, RunMetadata};
use flotilla_scenario::presets;

/// Record a Flotilla fleet to MCAP (or repair a recording).
#[derive(Parser)]
#[command(version, about)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Join a fleet and record it until its run ends (or SIGINT / SIGTERM, which finish
    /// the file properly).
    Record(Box<RecordArgs>),
    /// Turn a file cut short by a crash (SIGKILL, power loss) into a valid, indexed file,
    /// keeping its metadata and attachments; print how many messages were saved.
    Recover {
        /// The damaged file.
        input: PathBuf,
        /// Where to write the repaired file (default: INPUT with `.recovered.mcap`).
        #[arg(long, short)]
        output: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
struct RecordArgs {
    #[command(flatten)]
    common: CommonArgs,
    #[command(flatten)]
    run: RunArgs,
    /// Folder for the recordings (created if missing).
    #[arg(long, env = "FLOTILLA_RECORD_DIR", default_value = "recordings")]
    out: PathBuf,
    /// File name (default: <fleet>-<scenario>-<method>-level<L>-run<N>-<start>.mcap).
    #[arg(long)]
    file: Option<String>,
    /// Start a new file after this many MiB.
    #[arg(long, value_name = "MIB")]
    rotate_mib: Option<u64>,
    /// Start a new file after this many seconds of log time.
    #[arg(long, value_name = "SECONDS")]
    rotate_seconds: Option<u64>,
    /// Unix-epoch nanoseconds of simulated t = 0; log time = this + sim time. Default: the
    /// wall clock at the first sample minus its simulated time.
    #[arg(long)]
    run_start_ns: Option<u64>,
    /// The recorder's id (its liveliness token and acknowledgements).
    #[arg(long, default_value = "recorder")]
    id: String,
    /// Acknowledge an incomplete lockstep tick after this many milliseconds anyway.
    #[arg(long, default_value_t = 2000)]
    ack_timeout_ms: u64,
    /// Replace an existing file of the same name.
    #[arg(long)]
    overwrite: bool,
}

fn recover(input: &std::path::Path, output: Option<&std::path::Path>) -> Result<()> {
    let output = output.map_or_else(|| input.with_extension("recovered.mcap"), std::path::Path::to_path_buf);
    let report = flotilla_record::recover(input, &output)?;
    for w in &report.warnings {
        eprintln!("warning: {}: {w}", input.display());
    }
    println!(
        "{}: {} messages saved ({} whole chunks, {} messages from a cut chunk), {} metadata records, {} attachments; wrote {}",
        input.display(),
        report.messages_saved,
        report.chunks_saved,
        report.partial_chunk_messages,
        report.metadata.len(),
        report.attachments.len(),
        output.display()
    );
    Ok(())
}

fn prepare(
    args: &RecordArgs,
) -> Result<(zenoh::Config, flotilla_fleet::FleetKeys, Recording, RecorderServiceOptions)> {
    let keys = args.common.keys()?;
    let zenoh_config = args.common.zenoh_config()?;
    let (scenario, config) = args.run.load()?;
    if !flotilla_core::formation::is_valid_robot_id(&args.id) {
        bail!("--id `{}`: use 1-64 characters from [A-Za-z0-9_-]", args.id);
    }
    let method = args.run.method;
    let fleet = args.common.fleet.clone();
    let (scenario_name, level, run_index) = (scenario.name.clone(), args.run.level, args.run.run);
    let chosen_file = args.file.clone();
    let file_name = move |run_start_ns: u64| {
        chosen_file.clone().unwrap_or_else(|| {
            format!(
                "{fleet}-{scenario_name}-{}-level{level}-run{run_index}-{}.mcap",
                method.as_str(),
                run_start_ns / 1_000_000_000
            )
        })
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    // A recorder that cannot write says so now, before it joins (and is waited for).
    recorder::probe_writable(&args.out, &args.id).with_context(|| format!("--out {}", args.out.display()))?;
    if let Some(file) = &args.file
        && !args.overwrite
        && args.out.join(file).exists()
    {
        bail!("--file {}: exists in {} (give --overwrite to replace it)", file, args.out.display());
    }

    let book = FormationBook::new(&config, flotilla_core::formation::FormationLimits::default())
        .map_err(anyhow::Error::msg)?;
    let tracking = config.followers.first().map(|f| f.tracking);
    let mut run = BTreeMap::new();
    run.insert("scenario".to_owned(), scenario.name.clone());
    run.insert("description".to_owned(), scenario.description.clone());
    run.insert("fleet".to_owned(), args.common.fleet.clone());
    run.insert("seed".to_owned(), scenario.seed.to_string());
    run.insert("method".to_owned(), method.as_str().to_owned());
    run.insert("controller".to_owned(), method.as_str().to_owned());
    run.insert("noise_level".to_owned(), args.run.level.to_string());
    let noise = scenario.noise.levels.get_ref()[args.run.level];
    run.insert("sigma_v".to_owned(), noise.sigma_v.get().to_string());
    run.insert("sigma_omega".to_owned(), noise.sigma_omega.get().to_string());
    run.insert("run".to_owned(), args.run.run.to_string());
    run.insert("dt".to_owned(), config.dt.to_string());
    run.insert("ticks".to_owned(), config.ticks.to_string());
    run.insert("formation".to_owned(), serde_json::to_string(&book.view())?);
    if let Some(t) = tracking {
        run.insert("gains".to_owned(), serde_json::to_string(&t)?);
    }
    run.insert("flotilla_version".to_owned(), env!("CARGO_PKG_VERSION").to_owned());
    run.insert("zenoh_version".to_owned(), "1.10.2".to_owned());
    let (toml_name, toml) = match args.run.scenario.strip_prefix("preset:") {
        Some(name) => (format!("{name}.toml"), presets::text(name).unwrap_or_default().to_owned()),
        None => {
            let path = PathBuf::from(&args.run.scenario);
            let name = path
                .file_name()
                .map_or_else(|| "scenario.toml".to_owned(), |n| n.to_string_lossy().into_owned());
            (name, std::fs::read_to_string(&path).with_context(|| format!("--scenario {}", path.display()))?)
        }
    };
    let (out, rotate_mib, rotate_seconds, overwrite) =
        (args.out.clone(), args.rotate_mib, args.rotate_seconds, args.overwrite);
    let open = move |run_start_ns: u64| {
        let mut options = RecorderOptions::new(out.join(file_name(run_start_ns)), run_start_ns);
        options.rotate_bytes = rotate_mib.map(|m| m * 1024 * 1024);
        options.rotate_duration = rotate_seconds.map(Duration::from_secs);
        options.overwrite = overwrite;
        let mut run = run;
        run.insert("run_start_ns".to_owned(), run_start_ns.to_string());
        Recorder::create(options, RunMetadata::new(run).with_scenario_toml(toml_name, toml))
    };
    // A given run start opens the file now; otherwise the first sample places it, so a
    // recorder joining a running real-time fleet keeps log times on the wall clock.
    let recording = match args.run_start_ns {
        Some(ns) => Recording::open(open(ns)?),
        None => Recording::at_first_sample(Box::new(open)),
    };
    let service = RecorderServiceOptions {
        id: args.id.clone(),
        robot_ids: config.formation.robots().map(ToString::to_string).collect(),
        run: Some(args.run.run),
        estimates: method == Method::Ekf
            && config.followers.iter().all(|f| matches!(f.localisation, Localisation::Ekf(_))),
        ack_timeout: Duration::from_millis(args.ack_timeout_ms),
    };
    Ok((zenoh_config, keys, recording, service))
}

fn main() -> ExitCode {
    let args = Args::parse();
    flotilla_fleet::args::init_tracing();
    let record = match args.command {
        Command::Recover { input, output } => {
            return match recover(&input, output.as_deref()) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {e:#}");
                    ExitCode::FAILURE
                }
            };
        }
        Command::Record(record) => record,
    };
    let (zenoh_config, keys, recorder, service) = match prepare(&record) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(2);
        }
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let outcome = runtime.block_on(async move {
        let session = flotilla_fleet::args::open(zenoh_config).await?;
        let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        // SIGINT / SIGTERM end the recording properly: the file is finished, not cut.
        let shutdown = async move {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = terminate.recv() => {}
            }
        };
        let summary = recorder::run(session, keys, recorder, service, shutdown).await?;
        let total: u64 = summary.messages.values().sum();
        let gaps: u64 = summary.gaps.values().sum();
        for f in &summary.files {
            println!("wrote {}", f.display());
        }
        println!("{total} messages, {gaps} lost");
        Ok::<(), anyhow::Error>(())
    });
    flotilla_fleet::args::exit_code(outcome)
}
