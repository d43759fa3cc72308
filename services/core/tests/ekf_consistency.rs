//! The EKF is consistent: on a noise-only closed-loop run, its normalised estimation error
//! squared (NEES) averages to the state dimension, within chi-square bounds.

#![allow(clippy::unwrap_used)] // test helpers: a panic is the failure report

use flotilla_core::control::{Gains, StableTracking, TrackingLaw, VelocityLimits};
use flotilla_core::ekf::EkfConfig;
use flotilla_core::formation::FormationSpec;
use flotilla_core::plant::{InputNoise, Integrator, NoiseScaling};
use flotilla_core::pose::Pose;
use flotilla_core::rng::SeedTree;
use flotilla_core::sensor::MeasurementModel;
use flotilla_core::sim::{
    FleetSim, FollowerConfig, FollowerSample, LeaderMotion, Localisation, OmegaProfile, RobotState,
    SimConfig, StartOffset,
};
use flotilla_core::waypoint::ReferenceVelocity;

/// Quantile of χ²(k) by the Wilson–Hilferty approximation (accurate to well under 1 % for
/// k in the hundreds), for a standard-normal quantile `z`.
fn chi_square_quantile(k: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * k);
    k * (1.0 - a + z * a.sqrt()).powi(3)
}

fn config(measurement: MeasurementModel, latency_ticks: u64, sigma: f64) -> SimConfig {
    let noise = InputNoise { sigma_v: sigma, sigma_omega: sigma, scaling: NoiseScaling::PerStep };
    let tracking = StableTracking::new(
        TrackingLaw::Paper,
        Gains { kx: 0.28, ky: 1.0, ktheta: 0.1 },
        VelocityLimits::NONE,
    )
    .unwrap();
    let ekf = EkfConfig {
        measurement,
        period_ticks: 10,
        latency_ticks,
        latency_handling: flotilla_core::ekf::LatencyHandling::Replay,
        process_noise: noise,
        initial_sigma_xy: 0.002,
        initial_sigma_theta: 0.002,
    };
    SimConfig {
        dt: 0.01,
        ticks: 2001,
        integrator: Integrator::Euler,
        noise,
        leader_input_noise: true,
        actuator: flotilla_core::ActuatorLimits::DEFAULT,
        leader_motion: LeaderMotion {
            speed: 0.3,
            omega: OmegaProfile::Sine { amplitude: 0.1, period: 60.0, phase: 0.0 },
        },
        leader_start: Pose::default(),
        start_offset: StartOffset::default(),
        formation: FormationSpec::paper_square().validate().unwrap(),
        followers: vec![
            FollowerConfig {
                tracking,
                reference: ReferenceVelocity::Leader,
                localisation: Localisation::Ekf(ekf)
            };
            3
        ],
        switching: flotilla_core::sim::Switching::default(),
        safety: flotilla_core::sim::Safety::default(),
        schedule: Vec::new(),
    }
}

/// Mean NEES over `runs` runs, sampled every 250 ticks (2.5 s, many measurement periods
/// apart, so the samples are close to independent), and the number of samples.
fn mean_nees(config: &SimConfig, runs: u64) -> (f64, usize) {
    let mut values = Vec::new();
    for run in 0..runs {
        let mut sim = FleetSim::new(config, &SeedTree::new(99), run).unwrap();
        sim.run(&mut |k: u64, states: &[RobotState], f: &[FollowerSample]| {
            if k.is_multiple_of(250) {
                for (i, sample) in f.iter().enumerate() {
                    values.push(sample.estimate.unwrap().nees(&states[i + 1].pose).unwrap());
                }
            }
        });
    }
    (values.iter().sum::<f64>() / values.len() as f64, values.len())
}

fn assert_consistent(config: &SimConfig) {
    let (mean, n) = mean_nees(config, 40);
    let dof = 3.0 * n as f64;
    // Two-sided 99.9 % bounds on the mean of n χ²(3) samples.
    let (low, high) = (chi_square_quantile(dof, -3.29) / n as f64, chi_square_quantile(dof, 3.29) / n as f64);
    assert!(
        (low..=high).contains(&mean),
        "mean NEES {mean:.3} outside [{low:.3}, {high:.3}] over {n} samples"
    );
}

#[test]
fn consistent_with_pose_fixes() {
    assert_consistent(&config(MeasurementModel::Pose { sigma_xy: 0.005, sigma_theta: 0.005 }, 0, 0.01));
}

#[test]
fn consistent_with_late_pose_fixes() {
    assert_consistent(&config(MeasurementModel::Pose { sigma_xy: 0.005, sigma_theta: 0.005 }, 7, 0.01));
}

#[test]
fn consistent_with_range_and_bearing() {
    assert_consistent(&config(
        MeasurementModel::RangeBearing { sigma_range: 0.005, sigma_bearing: 0.005 },
        5,
        0.01,
    ));
}

#[test]
fn an_overconfident_filter_fails_the_check() {
    // The check must be able to fail: a filter told the input noise is 10x smaller than it
    // is underestimates its covariance, and its NEES is far above 3.
    let mut c = config(MeasurementModel::Pose { sigma_xy: 0.005, sigma_theta: 0.005 }, 0, 0.1);
    for f in &mut c.followers {
        if let Localisation::Ekf(e) = &mut f.localisation {
            e.process_noise.sigma_v = 0.01;
            e.process_noise.sigma_omega = 0.01;
        }
    }
    let (mean, _) = mean_nees(&c, 10);
    assert!(mean > 6.0, "overconfident filter has mean NEES {mean}");
}

#[test]
fn chi_square_quantile_matches_tables() {
    // χ²(100): 0.5 % and 99.5 % points are 67.33 and 140.17.
    assert!((chi_square_quantile(100.0, -2.5758) - 67.33).abs() < 0.2);
    assert!((chi_square_quantile(100.0, 2.5758) - 140.17).abs() < 0.2);
}
