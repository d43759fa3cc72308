//! `flotilla-analysis`: reports, figures and exports from Flotilla MCAP recordings.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use flotilla_analysis::{ReportOptions, analyse, bench, export, format, plot};

/// Batch analysis of Flotilla MCAP recordings (as written by `flotilla-recorder`).
#[derive(Debug, Parser)]
#[command(name = "flotilla-analysis", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Output format of `report`.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum ReportFormat {
    /// Aligned columns for a terminal.
    Table,
    /// Markdown tables.
    Markdown,
    /// JSON (`format_version` 1).
    Json,
    /// CSV, one line per group and follower plus each group's `all` line.
    Csv,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// RMS (per-run and ensemble), max, final error, convergence time and minimum distance,
    /// per method × noise level and per follower, beside the paper's Table 1.
    Report {
        /// Recordings (.mcap); grouped by the method and σ of their `flotilla.run` metadata.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Output format.
        #[arg(long, value_enum, default_value = "table")]
        format: ReportFormat,
        /// Write to this file instead of standard output.
        #[arg(long)]
        output: Option<PathBuf>,
        /// Convergence threshold on |x_e| and |y_e|, metres.
        #[arg(long, default_value_t = 0.01)]
        threshold: f64,
    },
    /// Figures 2-5 (PNG and SVG): the first file's trajectories, and each method's x, y, θ
    /// error over time averaged over files and followers.
    Plot {
        /// Recordings (.mcap).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Folder for the figures.
        #[arg(long, default_value = "figures")]
        out: PathBuf,
    },
    /// Per robot: trajectory CSV (t,x,y,theta) and TUM; per follower: waypoints CSV; into
    /// DIR/<file stem>/.
    Export {
        /// Recordings (.mcap).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Folder for the exports.
        #[arg(long, default_value = "export")]
        out: PathBuf,
    },
    /// Join a running fleet and serve its statistics live: `flotilla/<fleet>/analysis/rms`
    /// (JSON; `?robot=ID`, `?window=SECONDS`) and a summary on `analysis/summary` every second,
    /// each labelled with the run the fleet's plant says it plays.
    Serve {
        #[command(flatten)]
        common: flotilla_fleet::CommonArgs,
        /// Seconds of recent samples kept per follower for windowed RMS.
        #[arg(long, default_value_t = 60.0)]
        keep_seconds: f64,
        /// Seconds to wait for the fleet's plant to say what run it plays; then give up.
        #[arg(long, default_value_t = 10, value_name = "SECONDS")]
        start_timeout: u64,
    },
    /// Messages per second through `report` beside the bare `mcap` read of the same files.
    Bench {
        /// Recordings (.mcap).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Repeats; the best time of each is kept.
        #[arg(long, default_value_t = 3)]
        repeat: u32,
    },
}

fn warn(warnings: &[String]) {
    for w in warnings {
        eprintln!("{w}");
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Report { files, format: fmt, output, threshold } => {
            if !(threshold.is_finite() && threshold > 0.0) {
                anyhow::bail!("--threshold: expected a positive number of metres, got {threshold}");
            }
            let report = analyse(&files, &ReportOptions { convergence_threshold: threshold })?;
            warn(&report.warnings);
            let text = match fmt {
                ReportFormat::Table => format::text_table(&report),
                ReportFormat::Markdown => format::markdown(&report),
                ReportFormat::Json => format::json(&report)?,
                ReportFormat::Csv => format::csv(&report)?,
            };
            match output {
                Some(path) => {
                    std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?
                }
                None => print!("{text}"),
            }
        }
        Command::Plot { files, out } => {
            let (written, warnings) = plot(&files, &out)?;
            warn(&warnings);
            for path in written {
                println!("{}", path.display());
            }
        }
        Command::Export { files, out } => {
            for done in export(&files, &out)? {
                warn(&done.read.warnings(&done.input));
                for path in done.files {
                    println!("{}", path.display());
                }
            }
        }
        Command::Bench { files, repeat } => {
            let result = bench::bench(&files, repeat)?;
            println!("{}", result.text());
        }
        // As every fleet service: a bad configuration exits 2 before a session opens;
        // SIGINT and SIGTERM (`docker compose down`) close the session and exit 0.
        Command::Serve { common, keep_seconds, start_timeout } => {
            return Ok(flotilla_fleet::args::service_main(
                || {
                    if !(keep_seconds.is_finite() && keep_seconds > 0.0) {
                        anyhow::bail!("--keep-seconds: expected a positive number, got {keep_seconds}");
                    }
                    if start_timeout == 0 || start_timeout > 86_400 {
                        anyhow::bail!(
                            "--start-timeout must be within 1..=86400 seconds, got {start_timeout}"
                        );
                    }
                    Ok((
                        common.keys()?,
                        common.zenoh_config(&flotilla_fleet::security::Identity::analysis())?,
                    ))
                },
                |(keys, config)| async move {
                    let session = flotilla_fleet::args::open(config).await?;
                    let start_timeout = std::time::Duration::from_secs(start_timeout);
                    flotilla_analysis::live::serve(session, keys, keep_seconds, start_timeout).await
                },
            ));
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", flotilla_fleet::args::error_text(&e));
            ExitCode::FAILURE
        }
    }
}
