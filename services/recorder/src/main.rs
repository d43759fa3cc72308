//! `flotilla-recorder`: a Zenoh peer that writes every pose, command and error sample of a
//! running fleet to MCAP, with our protobuf schemas and Foxglove's, so a user opens the
//! file in Foxglove and sees the formation at once. `flotilla-recorder recover` turns a
//! file cut short by a crash into a valid, indexed one.
//!
//! The run comes from the fleet: before it joins, `record` asks the plant
//! (`flotilla/<fleet>/run`) what scenario, method, noise level and run it plays, and names
//! and labels the file with that. `--scenario`, `--method`, `--level` and `--run` are
//! optional checks: one that disagrees with the fleet refuses the start (exit 2) and says
//! which; with no plant answering within `--start-timeout` it gives up (exit 1).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::parser::ValueSource;
use clap::{ArgMatches, CommandFactory, FromArgMatches, Parser, Subcommand};
use flotilla_core::sim::{Localisation, Method};
use flotilla_fleet::CommonArgs;
use flotilla_fleet::formation::FormationBook;
use flotilla_fleet::recorder::{self, RecorderServiceOptions, Recording};
use flotilla_fleet::run_info::{self, AskedRun, FleetRun, ScenarioSource};
use flotilla_record::{Recorder, RecorderOptions, RunMetadata};
use tracing::info;

/// Record a Flotilla fleet to MCAP (or repair a recording).
#[derive(Parser)]
#[command(version, about)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Join a fleet and record the run its plant says it plays until the run ends (or
    /// SIGINT / SIGTERM, which finish the file properly).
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

/// The run flags, each optional: the recorder takes the run from the fleet's plant, and
/// refuses to start when one given disagrees with it.
#[derive(clap::Args)]
struct FleetRunFlags {
    /// Scenario the fleet must be playing: a TOML file or `preset:NAME`, compared by content
    /// (default: the fleet's, from its plant).
    #[arg(long, env = "FLOTILLA_SCENARIO", value_name = "FILE")]
    scenario: Option<String>,
    /// Method the fleet must be running: stable-tracking or ekf (default: the fleet's).
    #[arg(long, env = "FLOTILLA_METHOD", value_parser = parse_method)]
    method: Option<Method>,
    /// Noise level the fleet must be running (default: the fleet's).
    #[arg(long, env = "FLOTILLA_LEVEL")]
    level: Option<usize>,
    /// Monte Carlo run index the fleet must be running (default: the fleet's).
    #[arg(long, env = "FLOTILLA_RUN")]
    run: Option<u64>,
}

fn parse_method(s: &str) -> Result<Method, String> {
    Method::ALL
        .into_iter()
        .find(|m| m.as_str() == s)
        .ok_or_else(|| format!("unknown method `{s}`: use stable-tracking or ekf"))
}

#[derive(clap::Args)]
struct RecordArgs {
    #[command(flatten)]
    common: CommonArgs,
    #[command(flatten)]
    run: FleetRunFlags,
    /// Seconds to wait for the fleet's plant to say what run it plays; then give up.
    #[arg(long, default_value_t = 10, value_name = "SECONDS")]
    start_timeout: u64,
    /// Folder for the recordings (created if missing).
    #[arg(long, env = "FLOTILLA_RECORD_DIR", default_value = "recordings")]
    out: PathBuf,
    /// File name (default: <fleet>-<scenario>-<method>-level<L>-run<N>-<start>.mcap, or
    /// <…>-<start>-restart<K>.mcap when that file is there already: a recorder restarted in
    /// the same run).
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

/// What the recorder was asked, checked before any session opens.
struct Prepared {
    zenoh_config: zenoh::Config,
    keys: flotilla_fleet::FleetKeys,
    asked: AskedRun,
    start_timeout: Duration,
}

/// Where a run flag came from: `--method`, or the environment variable that set it.
fn origin(matches: Option<&ArgMatches>, id: &str, env: &str) -> String {
    match matches.and_then(|m| m.value_source(id)) {
        Some(ValueSource::EnvVariable) => env.to_owned(),
        _ => format!("--{id}"),
    }
}

/// Everything that can be checked alone: the flags, the scenario given, and that the
/// folder is writable (a recorder that cannot write says so before it joins and is waited
/// for).
fn prepare(args: &RecordArgs, matches: Option<&ArgMatches>) -> Result<Prepared> {
    let keys = args.common.keys()?;
    if !flotilla_core::formation::is_valid_robot_id(&args.id) {
        bail!("--id `{}`: use 1-64 characters from [A-Za-z0-9_-]", args.id);
    }
    // A secured fleet has one recorder identity, and its token is `alive/recorder/recorder`.
    if !args.common.insecure && args.id != "recorder" {
        bail!(
            "--id {}: a secured fleet's recorder speaks as recorder/recorder and declares that token; keep \
             the default id (or run --insecure)",
            args.id
        );
    }
    let zenoh_config = args.common.zenoh_config(&flotilla_fleet::security::Identity::recorder())?;
    if args.start_timeout == 0 || args.start_timeout > 86_400 {
        bail!("--start-timeout must be within 1..=86400 seconds, got {}", args.start_timeout);
    }
    let scenario = match &args.run.scenario {
        Some(arg) => Some((
            ScenarioSource::read(arg).context("--scenario")?,
            origin(matches, "scenario", "FLOTILLA_SCENARIO"),
        )),
        None => None,
    };
    let asked = AskedRun {
        scenario,
        method: args.run.method.map(|m| (m, origin(matches, "method", "FLOTILLA_METHOD"))),
        level: args.run.level.map(|l| (l, origin(matches, "level", "FLOTILLA_LEVEL"))),
        run: args.run.run.map(|r| (r, origin(matches, "run", "FLOTILLA_RUN"))),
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
    Ok(Prepared { zenoh_config, keys, asked, start_timeout: Duration::from_secs(args.start_timeout) })
}

/// The recording of the fleet's run, as its plant described it.
fn recording_of(args: &RecordArgs, fleet_run: &FleetRun) -> Result<(Recording, RecorderServiceOptions)> {
    let d = &fleet_run.description;
    let (scenario, config) = (&fleet_run.scenario, &fleet_run.config);
    let method = d.method;
    let fleet = args.common.fleet.clone();
    let (scenario_name, level, run_index) = (d.scenario.clone(), d.level, d.run);
    let chosen_file = args.file.clone();
    let folder = args.out.clone();
    let file_name = move |run_start_ns: u64| {
        chosen_file.clone().unwrap_or_else(|| {
            let name = format!(
                "{fleet}-{scenario_name}-{}-level{level}-run{run_index}-{}.mcap",
                method.as_str(),
                run_start_ns / 1_000_000_000
            );
            free_name(&folder, name)
        })
    };

    let book = FormationBook::new(config, flotilla_core::formation::FormationLimits::default())
        .map_err(anyhow::Error::msg)
        .context("the fleet's formation")?;
    let tracking = config.followers.first().map(|f| f.tracking);
    let mut run = BTreeMap::new();
    run.insert("scenario".to_owned(), scenario.name.clone());
    run.insert("description".to_owned(), scenario.description.clone());
    run.insert("scenario_source".to_owned(), d.scenario_source.clone());
    run.insert("scenario_sha256".to_owned(), d.scenario_sha256.clone());
    run.insert("fleet".to_owned(), args.common.fleet.clone());
    run.insert("seed".to_owned(), scenario.seed.to_string());
    run.insert("method".to_owned(), method.as_str().to_owned());
    run.insert("controller".to_owned(), method.as_str().to_owned());
    run.insert("noise_level".to_owned(), level.to_string());
    if let Some(noise) = scenario.noise.levels.get_ref().get(level) {
        run.insert("sigma_v".to_owned(), noise.sigma_v.get().to_string());
        run.insert("sigma_omega".to_owned(), noise.sigma_omega.get().to_string());
    }
    run.insert("run".to_owned(), run_index.to_string());
    run.insert("dt".to_owned(), config.dt.to_string());
    run.insert("ticks".to_owned(), config.ticks.to_string());
    run.insert("total_ticks".to_owned(), d.total_ticks.to_string());
    run.insert("clock_mode".to_owned(), run_info::mode_name(d.mode).to_owned());
    run.insert("formation".to_owned(), serde_json::to_string(&book.view())?);
    if let Some(t) = tracking {
        run.insert("gains".to_owned(), serde_json::to_string(&t)?);
    }
    run.insert("flotilla_version".to_owned(), env!("CARGO_PKG_VERSION").to_owned());
    run.insert("zenoh_version".to_owned(), "1.10.2".to_owned());
    let (toml_name, toml) = (fleet_run.scenario_file_name(), d.scenario_toml.clone());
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
        role: flotilla_fleet::keys::Role::Recorder,
        announce: true,
        robot_ids: config.formation.robots().map(ToString::to_string).collect(),
        run: Some(run_index),
        estimates: method == Method::Ekf
            && config.followers.iter().all(|f| matches!(f.localisation, Localisation::Ekf(_))),
        ack_timeout: Duration::from_millis(args.ack_timeout_ms),
    };
    Ok((recording, service))
}

/// `name`, or the first `<stem>-restart<K>.mcap` (K = 1, 2, …) not in `folder` when a file
/// called `name` is there already. A recorder restarted in a running real-time fleet (after
/// a crash, by its restart policy) places its run start where the files before it did, to
/// within the plant's lag behind the wall clock, so its default name usually repeats the
/// one of the file it was cut from: without this it would fail to create it, exit, be
/// restarted, and fail again, and the run would stay unrecorded. A `--file` given is kept
/// as it is (it was checked before the start).
fn free_name(folder: &std::path::Path, name: String) -> String {
    if !folder.join(&name).exists() {
        return name;
    }
    let stem = name.strip_suffix(".mcap").unwrap_or(&name);
    (1_u32..)
        .map(|k| format!("{stem}-restart{k}.mcap"))
        .find(|candidate| !folder.join(candidate).exists())
        .unwrap_or(name)
}

/// How a recording ended badly: refused at its start (exit 2), or failed (exit 1, or 2
/// for an identity already live).
enum Failure {
    Refused(anyhow::Error),
    Failed(anyhow::Error),
}

impl<E: Into<anyhow::Error>> From<E> for Failure {
    fn from(e: E) -> Self {
        Failure::Failed(e.into())
    }
}

/// Asks the fleet's plant what run it plays, refuses flags that disagree, then records.
async fn record_fleet(record: &RecordArgs, prepared: Prepared) -> Result<(), Failure> {
    let Prepared { zenoh_config, keys, asked, start_timeout } = prepared;
    let session = flotilla_fleet::args::open(zenoh_config).await?;
    let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    // SIGINT / SIGTERM end the recording properly: the file is finished, not cut.
    let shutdown = async move {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = terminate.recv() => {}
        }
    };
    tokio::pin!(shutdown);
    // The run comes from the fleet, before this recorder declares its token: a recorder
    // that disagrees never joins (and is never waited for).
    let fleet_run = tokio::select! {
        run = run_info::fetch(&session, &keys, start_timeout) => run?,
        () = &mut shutdown => {
            info!("stopped while waiting for the plant");
            return Ok(());
        }
    };
    fleet_run.check(&asked).map_err(|e| Failure::Refused(e.into()))?;
    let (recording, service) = recording_of(record, &fleet_run).map_err(Failure::Refused)?;
    let summary = recorder::run(session, keys, recording, service, shutdown).await?;
    let total: u64 = summary.messages.values().sum();
    let gaps: u64 = summary.gaps.values().sum();
    for f in &summary.files {
        println!("wrote {}", f.display());
    }
    println!("{total} messages, {gaps} lost");
    Ok(())
}

fn main() -> ExitCode {
    let matches = Args::command().get_matches();
    let args = Args::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    flotilla_fleet::args::init_service_process();
    let record = match args.command {
        Command::Recover { input, output } => {
            return match recover(&input, output.as_deref()) {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {}", flotilla_fleet::args::error_text(&e));
                    ExitCode::FAILURE
                }
            };
        }
        Command::Record(record) => record,
    };
    let prepared = match prepare(&record, matches.subcommand_matches("record")) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {}", flotilla_fleet::args::error_text(&e));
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
    match runtime.block_on(record_fleet(&record, prepared)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Refused(e)) => {
            eprintln!("error: {}", flotilla_fleet::args::error_text(&e));
            ExitCode::from(2)
        }
        Err(Failure::Failed(e)) => flotilla_fleet::args::exit_code(Err(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::free_name;

    #[test]
    fn a_restarted_recorder_takes_the_next_free_name_and_keeps_a_free_one() {
        // A folder of this test's own (no tempfile crate in this package's tree).
        let dir = std::env::temp_dir().join(format!("flotilla-recorder-free-name-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        let name = "demo-paper-fit-stable-tracking-level0-run0-1798034751.mcap".to_owned();
        assert_eq!(free_name(&dir, name.clone()), name);
        std::fs::write(dir.join(&name), b"").unwrap_or_else(|e| panic!("write: {e}"));
        let first = free_name(&dir, name.clone());
        assert_eq!(first, "demo-paper-fit-stable-tracking-level0-run0-1798034751-restart1.mcap");
        std::fs::write(dir.join(&first), b"").unwrap_or_else(|e| panic!("write: {e}"));
        let second = free_name(&dir, name);
        std::fs::remove_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        assert_eq!(second, "demo-paper-fit-stable-tracking-level0-run0-1798034751-restart2.mcap");
    }
}
