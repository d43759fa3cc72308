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
    let one = run_experiment(&s, &RunOptions { threads: Some(1), on_run_done: None }).unwrap();
    let two = run_experiment(&s, &RunOptions { threads: Some(2), on_run_done: None }).unwrap();
    let three = run_experiment(&s, &RunOptions { threads: Some(3), on_run_done: None }).unwrap();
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
