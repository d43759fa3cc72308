//! The error posture (eq. 3) and the stable tracking law (eq. 5, after Kanayama et al.
//! 1990), with the Lyapunov function of §5 used to check it.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::angle::wrap_angle;
use crate::pose::{Pose, Velocity};

/// The reference pose expressed in the follower's frame: `x_e` ahead, `y_e` to the left,
/// `θ_e` the heading difference wrapped into `(−π, π]`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ErrorPosture {
    /// Along the follower's heading, metres.
    pub x: f64,
    /// To the follower's left, metres.
    pub y: f64,
    /// Heading error, radians.
    pub theta: f64,
}

impl ErrorPosture {
    /// `(x_e, y_e, θ_e)` of `reference` seen from `pose` (eq. 3).
    #[must_use]
    pub fn between(reference: &Pose, pose: &Pose) -> Self {
        let (s, c) = crate::trig::sin_cos(pose.theta);
        Self::with_trig(reference, pose, s, c)
    }

    /// [`ErrorPosture::between`] with `sin θ`, `cos θ` of `pose` already computed.
    #[must_use]
    pub fn with_trig(reference: &Pose, pose: &Pose, sin: f64, cos: f64) -> Self {
        let (dx, dy) = (reference.x - pose.x, reference.y - pose.y);
        Self {
            x: cos * dx + sin * dy,
            y: -sin * dx + cos * dy,
            theta: wrap_angle(reference.theta - pose.theta),
        }
    }
}

/// Which form of the angular law to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrackingLaw {
    /// `ω = ω_w + v_w y_e + K_θ sin θ_e` (eq. 5 as printed; `K_y` unused).
    #[default]
    Paper,
    /// `ω = ω_w + v_w (K_y y_e + K_θ sin θ_e)` (Kanayama et al.'s original).
    Kanayama,
}

/// Gains of the tracking law, each in s⁻¹ (`K_y` in m⁻² for Kanayama's form).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gains {
    /// Along-track gain `K_x`.
    pub kx: f64,
    /// Cross-track gain `K_y` (Kanayama's form only).
    #[serde(default = "default_ky")]
    pub ky: f64,
    /// Heading gain `K_θ`.
    pub ktheta: f64,
}

fn default_ky() -> f64 {
    1.0
}

impl Gains {
    /// The values printed in the paper: `K_x = 0.1`, `K_θ = 0.28` (and `K_y = 1`).
    pub const PAPER_PRINTED: Gains = Gains { kx: 0.1, ky: 1.0, ktheta: 0.28 };
}

/// Bounds on the commanded velocities. A command beyond either is scaled down as a whole,
/// `(v, ω) → s (v, ω)`, so its curvature `ω / v` is kept.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VelocityLimits {
    /// Largest `|v|`, m/s.
    pub v_max: f64,
    /// Largest `|ω|`, rad/s.
    pub omega_max: f64,
}

impl VelocityLimits {
    /// No limit.
    pub const NONE: VelocityLimits = VelocityLimits { v_max: f64::INFINITY, omega_max: f64::INFINITY };

    /// The command scaled so neither bound is exceeded, with its curvature unchanged.
    #[must_use]
    pub fn apply(&self, command: Velocity) -> Velocity {
        let mut scale: f64 = 1.0;
        if command.v.abs() > self.v_max {
            scale = scale.min(self.v_max / command.v.abs());
        }
        if command.omega.abs() > self.omega_max {
            scale = scale.min(self.omega_max / command.omega.abs());
        }
        Velocity::new(command.v * scale, command.omega * scale)
    }
}

impl Default for VelocityLimits {
    fn default() -> Self {
        Self::NONE
    }
}

/// Why a controller configuration was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ControlConfigError {
    /// A gain is negative, NaN or infinite.
    #[error("gain {name} must be finite and non-negative, got {value}")]
    BadGain {
        /// `kx`, `ky` or `ktheta`.
        name: &'static str,
        /// The offending value.
        value: f64,
    },
    /// A velocity limit is not positive (NaN included).
    #[error("velocity limit {name} must be positive, got {value}")]
    BadLimit {
        /// `v_max` or `omega_max`.
        name: &'static str,
        /// The offending value.
        value: f64,
    },
}

/// The stable tracking controller: law form, gains and velocity limits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StableTracking {
    /// Form of the angular law.
    pub law: TrackingLaw,
    /// Gains.
    pub gains: Gains,
    /// Velocity limits applied to the output.
    pub limits: VelocityLimits,
}

impl StableTracking {
    /// A controller, after checking that gains are finite and non-negative and limits
    /// positive.
    pub fn new(law: TrackingLaw, gains: Gains, limits: VelocityLimits) -> Result<Self, ControlConfigError> {
        for (name, value) in [("kx", gains.kx), ("ky", gains.ky), ("ktheta", gains.ktheta)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ControlConfigError::BadGain { name, value });
            }
        }
        for (name, value) in [("v_max", limits.v_max), ("omega_max", limits.omega_max)] {
            if value.is_nan() || value <= 0.0 {
                return Err(ControlConfigError::BadLimit { name, value });
            }
        }
        Ok(Self { law, gains, limits })
    }

    /// The command for error posture `e` and reference velocity `reference` (eq. 5),
    /// after the velocity limits.
    #[must_use]
    pub fn command(&self, e: &ErrorPosture, reference: Velocity) -> Velocity {
        let (sin_e, cos_e) = crate::trig::sin_cos(e.theta);
        let Gains { kx, ky, ktheta } = self.gains;
        let (vw, ww) = (reference.v, reference.omega);
        let v = vw * cos_e + kx * e.x;
        let omega = match self.law {
            TrackingLaw::Paper => ww + vw * e.y + ktheta * sin_e,
            TrackingLaw::Kanayama => ww + vw * (ky * e.y + ktheta * sin_e),
        };
        self.limits.apply(Velocity::new(v, omega))
    }

    /// The Lyapunov function of the closed loop for this law:
    /// `V = (x_e² + y_e²)/2 + (1 − cos θ_e)` for the paper's form (eq. 8), and
    /// `V = (x_e² + y_e²)/2 + (1 − cos θ_e)/K_y` for Kanayama's.
    #[must_use]
    pub fn lyapunov(&self, e: &ErrorPosture) -> f64 {
        let heading = 1.0 - crate::trig::cos(e.theta);
        let heading_weight = match self.law {
            TrackingLaw::Paper => 1.0,
            TrackingLaw::Kanayama => 1.0 / self.gains.ky,
        };
        0.5 * (e.x * e.x + e.y * e.y) + heading_weight * heading
    }

    /// `V̇` along the closed loop with reference speed `v_w` (eq. 9 for the paper's form:
    /// `−K_x x_e² − K_θ sin² θ_e`; Kanayama's: `−K_x x_e² − v_w K_θ sin² θ_e / K_y`).
    /// Exact for an unlimited command tracking a feasible reference.
    #[must_use]
    pub fn lyapunov_rate(&self, e: &ErrorPosture, reference_speed: f64) -> f64 {
        let s = crate::trig::sin(e.theta);
        let Gains { kx, ky, ktheta } = self.gains;
        match self.law {
            TrackingLaw::Paper => -kx * e.x * e.x - ktheta * s * s,
            TrackingLaw::Kanayama => -kx * e.x * e.x - reference_speed * ktheta * s * s / ky,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::Integrator;
    use proptest::prelude::*;

    fn stc(law: TrackingLaw, kx: f64, ky: f64, ktheta: f64) -> StableTracking {
        StableTracking::new(law, Gains { kx, ky, ktheta }, VelocityLimits::NONE).unwrap()
    }

    #[test]
    fn error_posture_hand_worked() {
        // Follower at the origin facing +y; reference 1 m ahead-left diagonal.
        let pose = Pose::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let reference = Pose::new(-1.0, 2.0, 0.0);
        let e = ErrorPosture::between(&reference, &pose);
        assert!((e.x - 2.0).abs() < 1e-15, "{e:?}"); // 2 m ahead (along +y)
        assert!((e.y - 1.0).abs() < 1e-15, "{e:?}"); // 1 m to the left (−x)
        assert!((e.theta + std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        // Wrapping: 179° vs −179° is a 2° error, not 358°.
        let e = ErrorPosture::between(
            &Pose::new(0.0, 0.0, (-179f64).to_radians()),
            &Pose::new(0.0, 0.0, 179f64.to_radians()),
        );
        assert!((e.theta.to_degrees() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn law_hand_worked() {
        let e = ErrorPosture { x: 0.1, y: 0.2, theta: 0.3 };
        let r = Velocity::new(0.3, 0.05);
        let paper = stc(TrackingLaw::Paper, 0.1, 5.0, 0.28).command(&e, r);
        assert!((paper.v - (0.3 * 0.3f64.cos() + 0.01)).abs() < 1e-15);
        assert!((paper.omega - (0.05 + 0.3 * 0.2 + 0.28 * 0.3f64.sin())).abs() < 1e-15);
        let kan = stc(TrackingLaw::Kanayama, 0.1, 5.0, 0.28).command(&e, r);
        assert_eq!(kan.v, paper.v);
        assert!((kan.omega - (0.05 + 0.3 * (5.0 * 0.2 + 0.28 * 0.3f64.sin()))).abs() < 1e-15);
        // Zero error: the reference velocity is passed through.
        assert_eq!(stc(TrackingLaw::Paper, 0.1, 1.0, 0.28).command(&ErrorPosture::default(), r), r);
    }

    #[test]
    fn limits_keep_curvature() {
        let l = VelocityLimits { v_max: 0.5, omega_max: 1.0 };
        let out = l.apply(Velocity::new(1.0, 1.0));
        assert_eq!(out, Velocity::new(0.5, 0.5));
        let out = l.apply(Velocity::new(0.2, -4.0));
        assert!((out.v - 0.05).abs() < 1e-15 && (out.omega + 1.0).abs() < 1e-15);
        assert_eq!(l.apply(Velocity::new(0.1, 0.1)), Velocity::new(0.1, 0.1));
    }

    #[test]
    fn rejects_bad_config() {
        let bad = StableTracking::new(
            TrackingLaw::Paper,
            Gains { kx: f64::NAN, ky: 1.0, ktheta: 0.1 },
            VelocityLimits::NONE,
        );
        assert!(matches!(bad, Err(ControlConfigError::BadGain { name: "kx", .. })));
        let bad = StableTracking::new(
            TrackingLaw::Paper,
            Gains::PAPER_PRINTED,
            VelocityLimits { v_max: 0.0, omega_max: 1.0 },
        );
        assert!(matches!(bad, Err(ControlConfigError::BadLimit { name: "v_max", .. })));
    }

    /// A feasible reference (a unicycle itself) and a follower closing on it, noise-free.
    fn closed_loop_step(
        ctl: &StableTracking,
        reference: &mut Pose,
        follower: &mut Pose,
        r: Velocity,
        dt: f64,
    ) -> (f64, f64, f64) {
        let e0 = ErrorPosture::between(reference, follower);
        let v0 = ctl.lyapunov(&e0);
        let rate = ctl.lyapunov_rate(&e0, r.v);
        let u = ctl.command(&e0, r);
        *reference = Integrator::ExactArc.step(reference, r, dt);
        *follower = Integrator::ExactArc.step(follower, u, dt);
        let v1 = ctl.lyapunov(&ErrorPosture::between(reference, follower));
        (v0, v1, rate)
    }

    proptest! {
        /// §5: V does not increase along closed-loop steps (to second order in dt), and its
        /// change matches V̇ dt to first order.
        #[test]
        fn lyapunov_does_not_increase(
            ex in -0.5f64..0.5, ey in -0.5f64..0.5, eth in -3.0f64..3.0,
            v in 0.05f64..0.5, w in -0.5f64..0.5,
            kx in 0.05f64..2.0, kth in 0.05f64..2.0, ky in 0.5f64..5.0,
            kanayama in any::<bool>(),
        ) {
            let law = if kanayama { TrackingLaw::Kanayama } else { TrackingLaw::Paper };
            let ctl = stc(law, kx, ky, kth);
            let mut reference = Pose::new(0.0, 0.0, 0.3);
            let mut follower = reference.offset_local(-ex, -ey, -eth);
            let dt = 1e-3;
            let r = Velocity::new(v, w);
            for _ in 0..50 {
                let (v0, v1, rate) = closed_loop_step(&ctl, &mut reference, &mut follower, r, dt);
                // Second-order bound: the local truncation of V̇ over one step.
                let slack = 50.0 * dt * dt * (1.0 + v0);
                prop_assert!(v1 <= v0 + slack, "V rose from {v0} to {v1}");
                prop_assert!((v1 - v0 - rate * dt).abs() <= slack, "ΔV {} vs V̇dt {}", v1 - v0, rate * dt);
            }
        }

        /// From random offsets with a moving reference, the error converges to zero.
        #[test]
        fn errors_converge(
            ex in -0.3f64..0.3, ey in -0.3f64..0.3, eth in -1.0f64..1.0,
            w in -0.2f64..0.2, kanayama in any::<bool>(),
        ) {
            let law = if kanayama { TrackingLaw::Kanayama } else { TrackingLaw::Paper };
            let ctl = stc(law, 1.0, 4.0, 0.6);
            let mut reference = Pose::default();
            let mut follower = reference.offset_local(-ex, -ey, -eth);
            let start = ctl.lyapunov(&ErrorPosture::between(&reference, &follower));
            let r = Velocity::new(0.3, w);
            for _ in 0..6000 {
                closed_loop_step(&ctl, &mut reference, &mut follower, r, 0.01);
            }
            let e = ErrorPosture::between(&reference, &follower);
            prop_assert!(ctl.lyapunov(&e) <= 1e-3 * start.max(1e-9) + 1e-12, "{start} -> {e:?}");
        }
    }
}
