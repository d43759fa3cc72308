//! The Monte Carlo engine: determinism across thread counts and seeds, and agreement
//! between the aggregations and the statistics computed directly from a run.

#![allow(clippy::unwrap_used)] // test helpers: a panic is the failure report

use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, RobotState};
use flotilla_core::stats::ErrorStats;
use flotilla_repro::{RunOptions, run_experiment};
use flotilla_scenario::{Method, Scenario, presets};

/// The paper-fit preset, shortened to keep debug-build tests quick.
fn short(runs: u32, duration: f64) -> Scenario {
    let text = presets::text("paper-fit").unwrap();
    let text = text
        .replace("runs = 100", &format!("runs = {runs}"))
        .replace("duration = 240.0", &format!("duration = {duration:?}"));
    flotilla_scenario::parse(&text, "short").unwrap()
}

#[test]
fn bit_identical_at_one_and_two_threads() {
    let s = short(9, 4.0);
    let one =
        run_experiment(&s, &RunOptions { threads: Some(1), on_run_done: None, ..RunOptions::default() })
            .unwrap();
    let two =
        run_experiment(&s, &RunOptions { threads: Some(2), on_run_done: None, ..RunOptions::default() })
            .unwrap();
    let three =
        run_experiment(&s, &RunOptions { threads: Some(3), on_run_done: None, ..RunOptions::default() })
            .unwrap();
    assert_eq!(one.cases, two.cases);
    assert_eq!(one.cases, three.cases);
    // Bit-identical, not merely equal within tolerance: compare the encoded floats.
    let bits = |r: &flotilla_repro::ExperimentResult| {
        r.cases
            .iter()
            .flat_map(|c| [c.ensemble.x.to_bits(), c.per_run.y.to_bits(), c.ensemble.theta_deg.to_bits()])
            .collect::<Vec<_>>()
    };
    assert_eq!(bits(&one), bits(&two));
    assert_eq!(flotilla_repro::report::json(&one).unwrap(), flotilla_repro::report::json(&two).unwrap());
}

#[test]
fn seed_changes_the_result() {
    let mut s = short(2, 2.0);
    let a = run_experiment(&s, &RunOptions::default()).unwrap();
    s.seed += 1;
    let b = run_experiment(&s, &RunOptions::default()).unwrap();
    assert_ne!(a.cases[0].per_run, b.cases[0].per_run);
}

#[test]
fn per_run_aggregation_equals_direct_statistics() {
    // Recompute the pooled RMS of the stable-tracking case by running the core simulation
    // directly: the engine's chunking and merging must not change the figure.
    let s = short(5, 3.0);
    let result = run_experiment(&s, &RunOptions::default()).unwrap();
    let config = s.sim_config(Method::StableTracking, 0).unwrap();
    let mut pooled = ErrorStats::default();
    let mut sums = vec![[0.0f64; 3]; config.ticks as usize];
    for run in 0..5 {
        let mut sim = FleetSim::new(&config, &SeedTree::new(s.seed), run).unwrap();
        sim.run(&mut |k: u64, _: &[RobotState], f: &[FollowerSample]| {
            for sample in f {
                pooled.push(&sample.error);
                let cell = &mut sums[k as usize];
                cell[0] += sample.error.x;
                cell[1] += sample.error.y;
                cell[2] += sample.error.theta;
            }
        });
    }
    let case = &result.cases[0];
    assert_eq!(case.method, Method::StableTracking);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1e-300);
    assert!(close(case.per_run.x, pooled.rms().x), "{} vs {}", case.per_run.x, pooled.rms().x);
    assert!(close(case.per_run.theta_deg, pooled.rms().theta_deg));
    let n = 15.0;
    let ms = sums.iter().map(|c| (c[1] / n).powi(2)).sum::<f64>() / sums.len() as f64;
    assert!(close(case.ensemble.y, ms.sqrt()), "{} vs {}", case.ensemble.y, ms.sqrt());
    assert_eq!(case.follower_steps, 5 * 300 * 3);
}

#[test]
fn ensemble_is_smaller_than_per_run_and_ekf_is_consistent() {
    let s = short(12, 20.0);
    let result = run_experiment(&s, &RunOptions::default()).unwrap();
    for case in &result.cases {
        assert!(case.ensemble.x < case.per_run.x, "{case:?}");
        match case.method {
            Method::StableTracking => assert!(case.mean_nees.is_none()),
            Method::Ekf => {
                let nees = case.mean_nees.unwrap();
                assert!((2.0..4.5).contains(&nees), "mean NEES {nees}");
            }
        }
    }
}

/// Issue 15 made the core faster, and replaced the noise: xoshiro256++ instead of ChaCha8,
/// and the core's own ziggurat instead of `rand_distr`'s (Box–Muller in between), so every
/// draw changed. The Table 1 of today must
/// still be the Table 1 of before within its sampling error, compared with the leader's
/// input noise on, as it was then:
/// - each per-run RMS within four standard errors of the difference of two estimates
///   (`σ_run √(2 / runs)`, σ_run the spread of the runs' own RMS);
/// - each ensemble figure within four standard deviations of the difference of two
///   estimates, `4 √2 σ_seed`, σ_seed its spread over 16 seeds of today's code
///   (`fixtures/table1_sixteen_seeds.csv`: `flotilla-repro sweep` of that scenario with
///   `--set seed=1:16:16`). An ensemble figure averages the runs at each instant first,
///   so what remains is a few slow wanders: it moves by up to 20 % from seed to seed at
///   σ = 0.1, where the per-run figures move by 1 %;
/// - the filter's NEES within 0.05.
#[test]
fn table1_is_statistically_unchanged_by_the_speed_work() {
    let before: serde_json::Value =
        serde_json::from_str(include_str!("fixtures/table1_before_issue_15.json")).unwrap();
    let seeds = include_str!("fixtures/table1_sixteen_seeds.csv");
    let header: Vec<&str> = seeds.lines().next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let seed_spread = |method: &str, level: usize, metric: &str| {
        let values: Vec<f64> = seeds
            .lines()
            .skip(1)
            .map(|line| line.split(',').collect::<Vec<_>>())
            .filter(|row| row[column("method")] == method && row[column("level")] == level.to_string())
            .map(|row| row[column(metric)].parse::<f64>().unwrap())
            .collect();
        assert_eq!(values.len(), 16, "{method} {level} {metric}");
        let mean = values.iter().sum::<f64>() / 16.0;
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 15.0).sqrt()
    };
    let text = presets::text("paper-fit").unwrap().replace("input_noise = false", "input_noise = true");
    assert!(text.contains("input_noise = true"), "paper-fit names the leader's noise");
    let scenario = flotilla_scenario::parse(&text, "paper-fit, leader noisy").unwrap();
    let now = run_experiment(&scenario, &RunOptions::default()).unwrap();
    let runs = before["runs"].as_f64().unwrap();
    assert_eq!(runs, f64::from(now.runs));
    let cases = before["cases"].as_array().unwrap();
    assert_eq!(cases.len(), now.cases.len());
    for (old, new) in cases.iter().zip(&now.cases) {
        let case = format!("{} σ {}", new.method.as_str(), new.sigma_v);
        assert_eq!(old["method"].as_str().unwrap(), new.method.as_str());
        let axes = |t: &flotilla_core::stats::RmsTriple| [("x", t.x), ("y", t.y), ("theta_deg", t.theta_deg)];
        for (axis, value) in axes(&new.per_run) {
            let (was, spread) =
                (old["per_run"][axis].as_f64().unwrap(), old["per_run_std"][axis].as_f64().unwrap());
            let bound = 4.0 * spread * (2.0 / runs).sqrt();
            assert!((value - was).abs() <= bound, "{case} per-run {axis}: {value} against {was} (±{bound})");
        }
        for (axis, value) in axes(&new.ensemble) {
            let was = old["ensemble"][axis].as_f64().unwrap();
            let metric = if axis == "theta_deg" {
                "ensemble_theta_deg".to_string()
            } else {
                format!("ensemble_{axis}_m")
            };
            let bound = 4.0 * std::f64::consts::SQRT_2 * seed_spread(new.method.as_str(), new.level, &metric);
            assert!((value - was).abs() <= bound, "{case} ensemble {axis}: {value} against {was} (±{bound})");
        }
        if let (Some(was), Some(nees)) = (old["mean_nees"].as_f64(), new.mean_nees) {
            assert!((nees - was).abs() <= 0.05, "{case} NEES {nees} against {was}");
        }
    }
}

/// The batch's step compiled for AVX2 (where the CPU has it) and for the baseline give
/// the same bits, every tick, at both noise levels, for both methods, and with the scalar
/// fallbacks taken.
#[test]
fn the_vector_step_gives_the_same_bits_with_and_without_avx2() {
    use flotilla_core::batch::RunBatch;
    let text = presets::text("paper-fit").unwrap().replace("duration = 240.0", "duration = 5.0");
    let turning = text
        .replace("along = -0.003 ", "along = -0.003\nheading = 3.5 ")
        .replace("amplitude = 0.002", "amplitude = 0.3");
    for text in [text, turning] {
        let scenario = flotilla_scenario::parse(&text, "short").unwrap();
        for (method, level) in [(Method::StableTracking, 0), (Method::StableTracking, 1), (Method::Ekf, 1)] {
            let config = scenario.sim_config(method, level).unwrap();
            let seeds = SeedTree::new(scenario.seed);
            let trace = |baseline: bool| {
                let mut batch = RunBatch::new(&config, &seeds, 3..10).unwrap();
                let mut bits = Vec::new();
                let sink = |_: u64, errors: &[flotilla_core::batch::ErrorLanes]| {
                    for e in errors {
                        bits.extend([e.x, e.y, e.theta, e.nees].iter().flat_map(|v| v.0.map(f64::to_bits)));
                        bits.extend(e.nees_valid.0);
                    }
                };
                if baseline {
                    batch.run_baseline(sink)
                } else {
                    batch.run(sink)
                }
                bits
            };
            let (dispatched, baseline) = (trace(false), trace(true));
            assert!(!dispatched.is_empty());
            assert!(dispatched == baseline, "{} level {level}: the two paths differ", method.as_str());
        }
    }
}

/// The cases run as batches of runs stepped together; a batch must give what one
/// `FleetSim` a run gives, bit for bit — both methods at both noise levels, with the
/// motors' acceleration limits binding, Kanayama's law, the waypoint's reference, the
/// exact-arc integrator, a chained formation, headings through ±π, the EKF's naive and
/// on-time fusion and its pose sensor, and with a run count that leaves a short group.
#[test]
fn batched_runs_equal_one_simulation_a_run_bit_for_bit() {
    let base = presets::text("paper-fit")
        .unwrap()
        .replace("runs = 100", "runs = 7")
        .replace("duration = 240.0", "duration = 6.0");
    let variants = [
        base.clone(),
        base.replace("input_noise = false", "input_noise = true")
            .replace("law = \"paper\"", "law = \"kanayama\""),
        base.replace("reference = \"leader\"", "reference = \"waypoint\"")
            .replace("integrator = \"euler\"", "integrator = \"exact-arc\""),
        base.replace(
            "# [robot]\n# v_max = 2.0",
            "[robot]\nv_max = 0.31\nomega_max = 0.5\naccel_max = 0.2\nalpha_max = 1.0\n#",
        ),
        base.replace(
            "  { id = \"f3\", distance = 0.28284271247461906, bearing_deg = 0.0 },",
            "  { id = \"f3\", leader = \"f1\", distance = 0.2, bearing_deg = -45.0 },",
        ),
        // Headings beyond the sine's shortcut, a leader turning through ±π, and followers
        // starting turned away by more than π: the lanes' reduction and the scalar path
        // for an error angle that needs wrapping.
        base.replace("along = -0.003 ", "along = -0.003\nheading = 3.5\nleft = 0.05 ")
            .replace("theta = 0.0 }", "theta = 2.5 }")
            .replace("amplitude = 0.002", "amplitude = 0.3")
            .replace("law = \"paper\"", "law = \"kanayama\""),
        // The EKF's other paths: a pose sensor fused as if fresh, and fixes on time.
        base.replace("latency_handling = \"replay\"", "latency_handling = \"naive\"").replace(
            "measurement = { kind = \"range-bearing\", sigma_range = 0.01, sigma_bearing = 0.05 }",
            "measurement = { kind = \"pose\", sigma_xy = 0.01, sigma_theta = 0.02 }",
        ),
        base.replace("latency = 0.5 ", "latency = 0.0 ").replace("rate_hz = 1.0", "rate_hz = 10.0"),
        // Several fixes in flight (latency 35 ticks, one every 10): a replay passes the
        // stamps of later fixes and rewrites the estimates kept for them.
        base.replace("latency = 0.5 ", "latency = 0.35 ").replace("rate_hz = 1.0", "rate_hz = 10.0"),
    ];
    for (i, text) in variants.iter().enumerate() {
        assert!(i == 0 || *text != base, "variant {i} changed nothing");
        let scenario =
            flotilla_scenario::parse(text, "variant").unwrap_or_else(|e| panic!("variant {i}: {e}"));
        let batched = run_experiment(&scenario, &RunOptions::default()).unwrap();
        let per_run = run_experiment(
            &scenario,
            &RunOptions { engine: flotilla_repro::Engine::PerRun, ..RunOptions::default() },
        )
        .unwrap();
        assert_eq!(batched.cases, per_run.cases, "variant {i}");
        assert_eq!(
            flotilla_repro::report::json(&batched).unwrap(),
            flotilla_repro::report::json(&per_run).unwrap(),
            "variant {i}: the bytes"
        );
    }
}
