//! `flotilla-repro` as a user runs it: a scenario file in, Table 1, JSON, CSV and figures
//! out; bad input gives a precise error and a non-zero exit.

#![allow(clippy::unwrap_used)] // test helpers: a panic is the failure report

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use flotilla_e2e::{binary, run_with_timeout, workspace_root};

const TIMEOUT: Duration = Duration::from_secs(300);

fn repro(args: &[&str]) -> Output {
    run_with_timeout(Command::new(binary("flotilla-repro")).args(args), TIMEOUT)
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// The paper-fit preset with fewer, shorter runs, written to `dir`.
fn short_scenario(dir: &Path, runs: u32, duration: f64) -> std::path::PathBuf {
    let preset = std::fs::read_to_string(workspace_root().join("scenarios/paper-fit.toml")).unwrap();
    let text = preset
        .replace("runs = 100", &format!("runs = {runs}"))
        .replace("duration = 240.0", &format!("duration = {duration:?}"));
    let path = dir.join("short.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn run_writes_table_json_csv_and_figures() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = short_scenario(dir.path(), 4, 20.0);
    let out = dir.path().join("out");
    let o = repro(&["run", scenario.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let stdout = text(&o.stdout);
    assert!(stdout.contains("Table 1, scenario `paper-fit`"), "{stdout}");
    for label in ["stable tracking", "EKF", "2.0224e-4", "1.2222"] {
        assert!(stdout.contains(label), "missing {label}: {stdout}");
    }

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("table.json")).unwrap()).unwrap();
    assert_eq!(json["format_version"], 1);
    assert_eq!(json["runs"], 4);
    let table = json["table"].as_array().unwrap();
    assert_eq!(table.len(), 4);
    for row in table {
        let ours = row["ours"]["x"].as_f64().unwrap();
        let paper = row["paper"]["x"].as_f64().unwrap();
        let ratio = row["ratio"]["x"].as_f64().unwrap();
        assert!(ours > 0.0 && (ours / paper - ratio).abs() < 1e-12 * ratio, "{row}");
    }
    assert_eq!(json["table_all"].as_array().unwrap().len(), 8);

    let mut csv = csv::Reader::from_path(out.join("table.csv")).unwrap();
    let header: Vec<String> = csv.headers().unwrap().iter().map(str::to_owned).collect();
    assert_eq!(header[..5], ["scenario", "method", "sigma_v", "sigma_omega", "aggregation"]);
    let records: Vec<csv::StringRecord> = csv.records().map(Result::unwrap).collect();
    assert_eq!(records.len(), 8);
    // CSV and JSON carry the same numbers.
    let first_json = json["table_all"][0]["ours"]["y"].as_f64().unwrap();
    let first_csv: f64 = records[0][6].parse().unwrap();
    assert_eq!(first_json, first_csv);

    for fig in ["fig2_trajectories", "fig3_x_error", "fig4_y_error", "fig5_theta_error"] {
        for ext in ["png", "svg"] {
            let path = out.join(format!("{fig}.{ext}"));
            let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            assert!(size > 1000, "{} missing or tiny ({size} bytes)", path.display());
        }
    }
}

#[test]
fn same_seed_same_bytes_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = short_scenario(dir.path(), 5, 5.0);
    let mut outputs = Vec::new();
    for threads in ["1", "2"] {
        let out = dir.path().join(format!("t{threads}"));
        let o = repro(&[
            "run",
            scenario.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--threads",
            threads,
            "--no-figures",
        ]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        outputs.push((
            std::fs::read(out.join("table.json")).unwrap(),
            std::fs::read(out.join("table.csv")).unwrap(),
        ));
    }
    assert_eq!(outputs[0], outputs[1]);
    let out = dir.path().join("other-seed");
    let o = repro(&[
        "run",
        scenario.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--seed",
        "7",
        "--no-figures",
    ]);
    assert!(o.status.success());
    assert_ne!(std::fs::read(out.join("table.json")).unwrap(), outputs[0].0);
}

#[test]
fn bad_scenario_names_file_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = short_scenario(dir.path(), 2, 2.0);
    let original = std::fs::read_to_string(&scenario).unwrap();
    let broken = original.replace("kx = 0.28", "kx = -0.28");
    std::fs::write(&scenario, &broken).unwrap();
    let line = broken.lines().position(|l| l.starts_with("kx = -0.28")).unwrap() + 1;
    let o = repro(&["run", scenario.to_str().unwrap(), "--out", dir.path().join("o").to_str().unwrap()]);
    assert!(!o.status.success());
    let stderr = text(&o.stderr);
    let expected = format!(
        "{}:{line}:6: controller.kx: expected a finite number, 0 or more, got -0.28",
        scenario.display()
    );
    assert!(stderr.contains(&expected), "{stderr}\nexpected: {expected}");
    assert!(!dir.path().join("o").exists(), "nothing is written for a bad scenario");

    std::fs::write(&scenario, original.replace("[leader]", "[leader]\ncolour = \"red\"")).unwrap();
    let stderr = text(&repro(&["run", scenario.to_str().unwrap()]).stderr);
    assert!(stderr.contains("unknown field `colour`"), "{stderr}");

    let o = repro(&["run", dir.path().join("missing.toml").to_str().unwrap()]);
    assert!(
        !o.status.success() && text(&o.stderr).contains("missing.toml: cannot read"),
        "{}",
        text(&o.stderr)
    );

    let o = repro(&["run", "--preset", "nope"]);
    assert!(
        !o.status.success()
            && text(&o.stderr)
                .contains("unknown preset `nope`; presets: fleet-100, fleet-1000, paper-fit, paper-printed")
    );
}

#[test]
fn every_flag_has_help() {
    for sub in [&["run", "--help"][..], &["bench", "--help"], &["presets", "--help"], &["--help"]] {
        let o = repro(sub);
        assert!(o.status.success());
        let help = text(&o.stdout);
        let lines: Vec<&str> = help.lines().map(str::trim).collect();
        for (i, line) in lines.iter().enumerate().filter(|(_, l)| l.starts_with('-')) {
            // "--flag <VALUE>  Description", or the description on the next line when clap
            // wraps long help: a flag with neither is a defect.
            let same_line = line.split("  ").skip(1).map(str::trim).any(|s| !s.is_empty());
            let next_line = lines.get(i + 1).is_some_and(|n| !n.is_empty() && !n.starts_with('-'));
            assert!(same_line || next_line, "flag without help in {sub:?}: {line}");
        }
    }
}

#[test]
fn presets_are_listed_and_printable() {
    let o = repro(&["presets"]);
    assert_eq!(text(&o.stdout), "fleet-100\nfleet-1000\npaper-fit\npaper-printed\nswitches\n");
    for name in ["paper-printed", "fleet-1000"] {
        let o = repro(&["presets", name]);
        assert_eq!(
            text(&o.stdout),
            std::fs::read_to_string(workspace_root().join(format!("scenarios/{name}.toml"))).unwrap()
        );
    }
}

/// `flotilla-repro switches`: the switches preset with the filter off and on, a table with
/// a row per noise level and filter, its JSON and Markdown, and the separation figure; a
/// scenario that schedules no switch is refused with a message.
#[test]
fn the_switch_experiment_writes_its_table_and_figure() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("switches");
    let o = repro(&["switches", "--runs", "2", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let stdout = text(&o.stdout);
    let rows: Vec<&str> = stdout.lines().filter(|l| l.starts_with("| 0.")).collect();
    assert_eq!(rows.len(), 4, "{stdout}");
    assert!(rows[1].contains("| on | 0 of 2 |") && rows[3].contains("| on | 0 of 2 |"), "{stdout}");
    for file in ["switches.json", "switches.md", "switches_separation.png", "switches_separation.svg"] {
        assert!(out.join(file).metadata().unwrap().len() > 0, "{file}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("switches.json")).unwrap()).unwrap();
    assert_eq!(json["cases"].as_array().unwrap().len(), 4);
    assert_eq!(json["switches"].as_array().unwrap().len(), 4);
    let o = repro(&["switches", "--preset", "paper-fit", "--out", out.to_str().unwrap()]);
    assert!(
        !o.status.success() && text(&o.stderr).contains("schedules no formation switch"),
        "{}",
        text(&o.stderr)
    );
}
