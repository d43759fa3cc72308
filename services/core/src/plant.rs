//! The unicycle plant (eq. 1): `ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω`, stepped with a chosen
//! integrator, and the input noise that corrupts every commanded velocity.

use serde::{Deserialize, Serialize};

use crate::pose::{Pose, Velocity};
use crate::rng::NoiseStream;

/// How one step of the unicycle is integrated under a constant input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Integrator {
    /// Forward Euler, as the paper's simulation presumably does.
    #[default]
    Euler,
    /// The exact solution for constant `(v, ω)` over the step: a circular arc (a straight
    /// segment when `ω` is zero).
    ExactArc,
}

impl Integrator {
    /// The pose after holding `input` for `dt` seconds from `pose`.
    #[must_use]
    pub fn step(self, pose: &Pose, input: Velocity, dt: f64) -> Pose {
        let (sin, cos) = crate::trig::sin_cos(pose.theta);
        self.step_with_trig(pose, sin, cos, input, dt)
    }

    /// [`Integrator::step`] with `sin θ` and `cos θ` already computed by the caller (the
    /// simulation needs them for the error posture too; trigonometry dominates a step).
    #[must_use]
    pub fn step_with_trig(self, pose: &Pose, sin: f64, cos: f64, input: Velocity, dt: f64) -> Pose {
        let Velocity { v, omega } = input;
        match self {
            Integrator::Euler => {
                Pose::new(pose.x + v * dt * cos, pose.y + v * dt * sin, pose.theta + omega * dt)
            }
            Integrator::ExactArc => {
                // The arc's chord: along the mid-step heading, of length v·dt·sinc(turn/2).
                // The same as (v/ω)(sin θ₁ − sin θ₀, cos θ₀ − cos θ₁), without the
                // cancellation that formula suffers when the turn is small.
                let half = 0.5 * omega * dt;
                let sinc = if half == 0.0 { 1.0 } else { crate::trig::sin(half) / half };
                let chord = v * dt * sinc;
                let (s, c) = crate::trig::sin_cos(pose.theta + half);
                Pose::new(pose.x + chord * c, pose.y + chord * s, pose.theta + 2.0 * half)
            }
        }
    }
}

/// How a noise standard deviation relates to the simulation step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseScaling {
    /// `σ` is the standard deviation added to the input at every step, whatever `dt` is
    /// (what the paper's numbers imply).
    #[default]
    PerStep,
    /// `σ` is the density of continuous white noise: each step adds noise of standard
    /// deviation `σ / √dt`, so the integrated effect does not depend on `dt`.
    Density,
}

impl NoiseScaling {
    /// The per-step standard deviation for a nominal `sigma` at step `dt`.
    #[must_use]
    pub fn per_step_sigma(self, sigma: f64, dt: f64) -> f64 {
        match self {
            NoiseScaling::PerStep => sigma,
            NoiseScaling::Density => sigma / dt.sqrt(),
        }
    }
}

/// Gaussian noise added to a robot's commanded `(v, ω)` before the plant applies it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct InputNoise {
    /// Standard deviation on `v`, m/s.
    pub sigma_v: f64,
    /// Standard deviation on `ω`, rad/s.
    pub sigma_omega: f64,
    /// How the standard deviations scale with the step.
    pub scaling: NoiseScaling,
}

impl InputNoise {
    /// No noise at all.
    pub const NONE: InputNoise =
        InputNoise { sigma_v: 0.0, sigma_omega: 0.0, scaling: NoiseScaling::PerStep };

    /// The per-step standard deviations `(σ_v, σ_ω)` at step `dt`.
    #[must_use]
    pub fn per_step(&self, dt: f64) -> (f64, f64) {
        (self.scaling.per_step_sigma(self.sigma_v, dt), self.scaling.per_step_sigma(self.sigma_omega, dt))
    }

    /// The input the plant applies for `command`: the command plus one noise draw of two
    /// standard normals.
    ///
    /// With no noise at all, the command unchanged and nothing drawn: the stream is this
    /// robot's input noise alone, and a ziggurat's draw has no fixed length to skip by.
    pub fn apply(&self, command: Velocity, dt: f64, stream: &mut NoiseStream) -> Velocity {
        let sigma = self.per_step(dt);
        if sigma == (0.0, 0.0) {
            return command;
        }
        let normals = (stream.standard_normal(), stream.standard_normal());
        add_noise(command, sigma, normals)
    }

    /// [`InputNoise::apply`] with its two standard normals drawn already (by a caller that
    /// draws many robots' at once); with no noise at all, the command unchanged.
    #[must_use]
    pub fn apply_normals(&self, command: Velocity, dt: f64, normals: (f64, f64)) -> Velocity {
        let sigma = self.per_step(dt);
        if sigma == (0.0, 0.0) {
            return command;
        }
        add_noise(command, sigma, normals)
    }
}

/// `command` plus `σ` times the standard normals, input by input.
fn add_noise(command: Velocity, (sv, sw): (f64, f64), (nv, nw): (f64, f64)) -> Velocity {
    Velocity::new(command.v + sv * nv, command.omega + sw * nw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn euler_straight_and_turning() {
        let p = Pose::new(1.0, 2.0, 0.0);
        let q = Integrator::Euler.step(&p, Velocity::new(0.3, 0.5), 0.1);
        assert!((q.x - 1.03).abs() < 1e-15 && (q.y - 2.0).abs() < 1e-15 && (q.theta - 0.05).abs() < 1e-15);
        let p = Pose::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let q = Integrator::Euler.step(&p, Velocity::new(1.0, 0.0), 0.5);
        assert!(q.x.abs() < 1e-15 && (q.y - 0.5).abs() < 1e-15);
    }

    #[test]
    fn exact_arc_quarter_circle() {
        // v = 1, ω = π/2 for 1 s: a quarter of the circle of radius v/ω = 2/π.
        let r = 2.0 / std::f64::consts::PI;
        let q =
            Integrator::ExactArc.step(&Pose::default(), Velocity::new(1.0, std::f64::consts::FRAC_PI_2), 1.0);
        assert!((q.x - r).abs() < 1e-12, "{q:?}");
        assert!((q.y - r).abs() < 1e-12, "{q:?}");
        assert!((q.theta - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn noise_scaling() {
        assert_eq!(NoiseScaling::PerStep.per_step_sigma(0.1, 0.01), 0.1);
        assert!((NoiseScaling::Density.per_step_sigma(0.1, 0.01) - 1.0).abs() < 1e-12);
    }

    proptest! {
        /// The exact arc stays on the circle of radius v/ω and is continuous as ω → 0.
        #[test]
        fn exact_arc_matches_euler_for_small_steps(theta in -3.0f64..3.0, v in -1.0f64..1.0, w in -2.0f64..2.0) {
            let p = Pose::new(0.5, -0.5, theta);
            let dt = 1e-4;
            let a = Integrator::ExactArc.step(&p, Velocity::new(v, w), dt);
            let e = Integrator::Euler.step(&p, Velocity::new(v, w), dt);
            // Euler's local error is O(v ω dt²).
            prop_assert!(a.distance_to(&e) <= (v * w).abs() * dt * dt + 1e-15);
            // Many tiny arcs equal one big arc.
            let mut q = p;
            for _ in 0..100 { q = Integrator::ExactArc.step(&q, Velocity::new(v, w), dt); }
            let big = Integrator::ExactArc.step(&p, Velocity::new(v, w), 100.0 * dt);
            prop_assert!(q.distance_to(&big) < 1e-12);
            prop_assert!(crate::angle::angle_diff(q.theta, big.theta).abs() < 1e-12);
        }
    }
}
