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
    // CSV and JSON carry the same numbers. Both files print the shortest digits that
    // round-trip; serde_json's default parser is best-effort and can land an ulp away on
    // a 17-digit number (seen: …324653e-4 read as …32466e-4), so the JSON side is read
    // within an ulp, the CSV side exactly.
    let first_json = json["table_all"][0]["ours"]["y"].as_f64().unwrap();
    let first_csv: f64 = records[0][6].parse().unwrap();
    assert!(
        (first_json - first_csv).abs() <= f64::EPSILON * first_csv.abs(),
        "JSON {first_json} against CSV {first_csv}"
    );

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

/// The heatmap file stems a sweep of both methods at two noise levels draws.
fn heatmap_stems() -> Vec<String> {
    let mut stems = Vec::new();
    for method in ["stable-tracking", "ekf"] {
        for level in 0..2 {
            for metric in ["ensemble_x", "ensemble_y", "ensemble_theta"] {
                stems.push(format!("heatmap_{method}_level{level}_{metric}"));
            }
        }
    }
    stems
}

/// `flotilla-repro sweep`: a 3 × 2 grid writes a CSV and JSON row per case, method and
/// noise level and a heatmap per method, level and metric; one case's figures equal those
/// of `flotilla-repro run` on the same scenario with its values written in by hand.
#[test]
fn sweep_writes_every_case_and_the_heatmaps_and_a_case_equals_its_run() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = short_scenario(dir.path(), 4, 5.0);
    let out = dir.path().join("sweep");
    let o = repro(&[
        "sweep",
        scenario.to_str().unwrap(),
        "--set",
        "controller.kx=0.1:0.5:3",
        "--set",
        "controller.ktheta=0.05,0.1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let stdout = text(&o.stdout);
    assert!(stdout.contains("Sweep of scenario `paper-fit`: 6 cases"), "{stdout}");
    assert!(stdout.contains("wrote ") && stdout.contains("sweep.csv"), "{stdout}");
    assert_eq!(
        stdout.lines().filter(|l| l.starts_with("stable tracking") || l.starts_with("EKF")).count(),
        4
    );

    let mut csv = csv::Reader::from_path(out.join("sweep.csv")).unwrap();
    let header: Vec<String> = csv.headers().unwrap().iter().map(str::to_owned).collect();
    assert_eq!(header[..5], ["case", "controller.kx", "controller.ktheta", "method", "level"]);
    let records: Vec<csv::StringRecord> = csv.records().map(Result::unwrap).collect();
    assert_eq!(records.len(), 6 * 2 * 2);
    let column = |name: &str| header.iter().position(|h| h == name).unwrap();
    // First axis outermost: case 3 is kx = 0.3, ktheta = 0.1.
    let case3: Vec<&csv::StringRecord> = records.iter().filter(|r| &r[0] == "3").collect();
    assert_eq!(case3.len(), 4);
    assert!(case3.iter().all(|r| &r[1] == "0.3" && &r[2] == "0.1"), "{case3:?}");

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(json["scenario"], "paper-fit");
    assert_eq!(json["seed"], 2010);
    assert_eq!(json["axes"][0]["path"], "controller.kx");
    assert_eq!(json["axes"][0]["values"], serde_json::json!([0.1, 0.3, 0.5]));
    assert_eq!(json["rows"].as_array().unwrap().len(), 24);
    assert!(json["version"].is_string());

    for stem in heatmap_stems() {
        for ext in ["png", "svg"] {
            let path = out.join(format!("{stem}.{ext}"));
            let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            assert!(size > 1000, "{} missing or tiny ({size} bytes)", path.display());
        }
    }

    // The same case by hand.
    let by_hand = dir.path().join("by-hand.toml");
    let original = std::fs::read_to_string(&scenario).unwrap();
    assert!(original.contains("kx = 0.28") && original.contains("ktheta = 0.10"));
    std::fs::write(
        &by_hand,
        original.replace("kx = 0.28", "kx = 0.3").replace("ktheta = 0.10", "ktheta = 0.1"),
    )
    .unwrap();
    let run_out = dir.path().join("run");
    let o = repro(&[
        "run",
        by_hand.to_str().unwrap(),
        "--out",
        run_out.to_str().unwrap(),
        "--no-figures",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_out.join("table.json")).unwrap()).unwrap();
    let cases = table["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 4);
    // table.csv holds both aggregations' figures as Rust prints them, so they compare bit for
    // bit; serde_json's default float parser may be an ulp off, so table.json's spread
    // compares to within a few.
    let mut table_csv = csv::Reader::from_path(run_out.join("table.csv")).unwrap();
    let run_rows: Vec<csv::StringRecord> = table_csv.records().map(Result::unwrap).collect();
    assert_eq!(run_rows.len(), 8, "ensemble rows, then per-run rows");
    let f = |s: &str| s.parse::<f64>().unwrap();
    for (i, (case, row)) in cases.iter().zip(&case3).enumerate() {
        assert_eq!(case["method"].as_str().unwrap(), &row[column("method")]);
        let (ensemble, per_run) = (&run_rows[i], &run_rows[i + 4]);
        assert_eq!((&ensemble[4], &per_run[4]), ("ensemble", "per-run"));
        for (k, axis) in ["x_m", "y_m", "theta_deg"].iter().enumerate() {
            assert_eq!(f(&row[column(&format!("ensemble_{axis}"))]), f(&ensemble[5 + k]), "ensemble {axis}");
            assert_eq!(f(&row[column(&format!("per_run_{axis}"))]), f(&per_run[5 + k]), "per-run {axis}");
        }
        assert_eq!(&row[column("mean_nees")], &ensemble[14], "mean NEES");
        for (axis, name) in
            [("x", "per_run_std_x_m"), ("y", "per_run_std_y_m"), ("theta_deg", "per_run_std_theta_deg")]
        {
            let want = case["per_run_std"][axis].as_f64().unwrap();
            let got = f(&row[column(name)]);
            assert!((got - want).abs() <= 4.0 * f64::EPSILON * want.abs(), "{name}: {got} vs {want}");
        }
    }
}

/// A sweep's files do not depend on the thread count; a one-axis sweep draws one-row
/// heatmaps.
#[test]
fn sweep_gives_the_same_bytes_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = short_scenario(dir.path(), 5, 2.0);
    let mut outputs = Vec::new();
    for threads in ["1", "2"] {
        let out = dir.path().join(format!("t{threads}"));
        let o = repro(&[
            "sweep",
            scenario.to_str().unwrap(),
            "--set",
            "leader.speed=0.2,0.3",
            "--set",
            "noise.levels.1.sigma_v=0.05:0.15:3",
            "--threads",
            threads,
            "--out",
            out.to_str().unwrap(),
            "--no-figures",
        ]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        assert!(!out.join("heatmap_ekf_level0_ensemble_y.png").exists(), "--no-figures");
        outputs.push((
            std::fs::read(out.join("sweep.csv")).unwrap(),
            std::fs::read(out.join("sweep.json")).unwrap(),
        ));
    }
    assert_eq!(outputs[0], outputs[1]);
    let out = dir.path().join("one-axis");
    let o = repro(&[
        "sweep",
        scenario.to_str().unwrap(),
        "--set",
        "runs=1,2",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    assert!(csv.lines().nth(1).unwrap().starts_with("0,1,stable-tracking,0,"), "{csv}");
    for stem in heatmap_stems() {
        assert!(
            out.join(format!("{stem}.png")).exists() && out.join(format!("{stem}.svg")).exists(),
            "{stem}"
        );
    }
}

/// Bad specs, paths, duplicates and grids are refused before anything runs, naming the
/// flag, with a non-zero exit and nothing written.
#[test]
fn sweep_refuses_bad_specs_and_paths_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = short_scenario(dir.path(), 2, 1.0);
    let out = dir.path().join("never");
    let cases: &[(&[&str], &str)] = &[
        (&["controller.kx=0.1:0.5"], "--set controller.kx=0.1:0.5: `0.1:0.5` has 2 parts: expected `a:b:n`"),
        (&["controller.kx=0.1:0.5:0"], "--set controller.kx=0.1:0.5:0: n = 0"),
        (
            &["controller.kx=0.1:0.5:1"],
            "n = 1 in `0.1:0.5:1` gives one value, but a = 0.1 and b = 0.5 differ",
        ),
        (&["controller.kx=x,1"], "--set controller.kx=x,1: `x` is not a number"),
        (&["controller.kx=nan"], "--set controller.kx=nan: `nan` is not a finite number"),
        (&["controller.kx=1:inf:3"], "`inf` is not a finite number"),
        (&["controller.kp=1"], "--set controller.kp=1: `controller.kp` is not in the scenario file"),
        (&["controller.kp=1"], "unknown field `kp`"),
        (&["noise.levels.7.sigma_v=1"], "index 7 is out of range: `noise.levels` has 2 entries"),
        (&["controller=1"], "--set controller=1: `controller` is a table, not a number"),
        (&["integrator=1"], "`integrator` is a string, not a number"),
        (&["runs=1.5,2"], "`runs` takes whole numbers; 1.5 is not one"),
        (&["dt=0.1", "dt=0.2"], "--set dt=0.2: `dt` is swept by an earlier --set"),
        (
            &["controller.kx=0.1,-0.1"],
            "case 2 of 2 (controller.kx = -0.1): controller.kx: expected a finite number, 0 or more",
        ),
        (
            &["controller.kx=0:1:101", "controller.ktheta=0:1:100"],
            "the grid has 10100 cases, more than the 10000",
        ),
    ];
    for (sets, expected) in cases {
        let mut args = vec!["sweep", scenario.to_str().unwrap(), "--out", out.to_str().unwrap()];
        for set in *sets {
            args.extend(["--set", set]);
        }
        let o = repro(&args);
        let stderr = text(&o.stderr);
        assert!(!o.status.success(), "{sets:?} was accepted");
        assert!(stderr.contains(expected), "{sets:?}: {stderr}\nexpected: {expected}");
        assert!(!out.exists(), "{sets:?}: nothing is written");
    }
    let o = repro(&["sweep", scenario.to_str().unwrap(), "--runs", "3", "--set", "runs=1,2"]);
    assert!(!o.status.success() && text(&o.stderr).contains("--runs and --set runs=… both set `runs`"));
    let o = repro(&["sweep", scenario.to_str().unwrap()]);
    assert!(!o.status.success() && text(&o.stderr).contains("--set <PATH=SPEC>"), "{}", text(&o.stderr));
    let o = repro(&["sweep", "--help"]);
    assert!(o.status.success() && text(&o.stdout).contains("--set <PATH=SPEC>"));
}
