//! A synthetic figure set shaped like the paper's experiment, shared by the tests and the
//! `sample` example.

#![allow(dead_code)]

use flotilla_figures::{ErrorPoint, ErrorSeries, FigureSet, Trajectory};

/// Deterministic noise in [-1, 1) (64-bit LCG), so test data needs no RNG crate.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

/// Leader at 0.3 m/s on a gentle sine-shaped path for `duration` s sampled every `dt`;
/// three followers in the paper's 0.2 m square (leader at the front corner), starting a
/// little out of place; two error series, "stable tracking" and "EKF".
pub fn synthetic_set(duration: f64, dt: f64) -> FigureSet {
    let n = (duration / dt).round() as usize + 1;
    let offsets =
        [(0.2, std::f64::consts::FRAC_PI_4), (0.2, -std::f64::consts::FRAC_PI_4), (0.08_f64.sqrt(), 0.0)];
    let start_error = [(0.06, -0.04), (-0.05, 0.03), (0.04, 0.05)];
    let mut noise = Lcg(42);
    let (mut x, mut y) = (0.0_f64, 0.0_f64);
    let mut leader = Vec::with_capacity(n);
    let mut followers: Vec<Vec<(f64, f64)>> = (0..3).map(|_| Vec::with_capacity(n)).collect();
    let mut stable = Vec::with_capacity(n);
    let mut ekf = Vec::with_capacity(n);
    for k in 0..n {
        let t = k as f64 * dt;
        let theta = 0.35 * (2.0 * std::f64::consts::PI * t / 90.0).sin();
        leader.push((x, y));
        let decay = (-t / 8.0).exp();
        for (i, &(d, beta)) in offsets.iter().enumerate() {
            let wx = x - d * (beta + theta).cos() + decay * start_error[i].0 + 4e-4 * noise.next();
            let wy = y - d * (beta + theta).sin() + decay * start_error[i].1 + 4e-4 * noise.next();
            followers[i].push((wx, wy));
        }
        let s = (0.4 * t).sin();
        stable.push(ErrorPoint {
            t,
            x: 1.2e-3 * noise.next() + 4e-3 * decay,
            y: 2.0e-3 * noise.next() + 0.8e-3 * s,
            theta_deg: 0.5 * noise.next() + 0.2 * s,
        });
        ekf.push(ErrorPoint {
            t,
            x: 2.2e-3 * noise.next() + 0.6e-3 * s,
            y: 3.5e-3 * noise.next() - 1.2e-3 * s,
            theta_deg: 1.1 * noise.next() - 0.3 * s,
        });
        x += 0.3 * theta.cos() * dt;
        y += 0.3 * theta.sin() * dt;
    }
    let mut trajectories = vec![Trajectory { label: "leader".into(), points: leader }];
    trajectories.extend(
        followers
            .into_iter()
            .enumerate()
            .map(|(i, points)| Trajectory { label: format!("follower {}", i + 1), points }),
    );
    FigureSet {
        title: "Synthetic run".into(),
        trajectories,
        errors: vec![
            ErrorSeries { label: "stable tracking".into(), points: stable },
            ErrorSeries { label: "EKF".into(), points: ekf },
        ],
    }
}
