//! Actuator limits: what a robot's motors can actually do with a velocity command.
//!
//! The tracking law may ask for anything (its own [`crate::control::VelocityLimits`] are a
//! design choice of the controller); real motors saturate. [`ActuatorLimits::limit`] is
//! the plant's side of that: every velocity the plant integrates goes through it, so no
//! command, however large, and no NaN or infinity ever reaches the integrator.
//!
//! Each axis saturates on its own, as independent motor drives do: `|v| ≤ v_max`,
//! `|ω| ≤ ω_max`, and, when acceleration limits are given, `|Δv| ≤ a_max dt` and
//! `|Δω| ≤ α_max dt` from the velocity applied on the previous step. A command that is
//! not finite is refused: the robot brakes (see [`ActuatorLimits::limit`]).

use thiserror::Error;

use crate::pose::Velocity;

/// The motors' limits of one robot (every robot of a fleet shares them).
///
/// Fields are private: a value of this type has passed [`ActuatorLimits::new`], so every
/// limit is finite and greater than zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorLimits {
    v_max: f64,
    omega_max: f64,
    accel_max: Option<f64>,
    alpha_max: Option<f64>,
}

/// Why actuator limits were rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ActuatorLimitsError {
    /// A limit is zero, negative, NaN or infinite.
    #[error("{field} must be a finite number greater than 0, got {value}")]
    NotPositive {
        /// `v_max`, `omega_max`, `accel_max` or `alpha_max`.
        field: &'static str,
        /// The offending value.
        value: f64,
    },
}

/// Which limits bound the velocity the plant applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Saturation {
    /// `|v|` was cut to `v_max`.
    pub v: bool,
    /// `|ω|` was cut to `omega_max`.
    pub omega: bool,
    /// The change of `v` was cut to `accel_max · dt`.
    pub accel: bool,
    /// The change of `ω` was cut to `alpha_max · dt`.
    pub alpha: bool,
}

impl Saturation {
    /// True when any limit was hit.
    #[must_use]
    pub fn any(self) -> bool {
        self.v || self.omega || self.accel || self.alpha
    }
}

/// What the actuators did with one command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ActuatorOutcome {
    /// The command was applied as given, bit for bit.
    #[default]
    Applied,
    /// The command was finite but beyond a limit; the applied velocity is the nearest one
    /// within every limit, axis by axis.
    Saturated(Saturation),
    /// The command was not finite (NaN or ±∞) and was refused; the robot brakes.
    Refused,
}

impl ActuatorOutcome {
    /// True for [`ActuatorOutcome::Saturated`].
    #[must_use]
    pub fn is_saturated(self) -> bool {
        matches!(self, ActuatorOutcome::Saturated(_))
    }

    /// True for [`ActuatorOutcome::Refused`].
    #[must_use]
    pub fn is_refused(self) -> bool {
        matches!(self, ActuatorOutcome::Refused)
    }
}

/// How many commands a robot's actuators did not apply as given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ActuatorCounts {
    /// Commands cut to a limit ([`ActuatorOutcome::Saturated`]).
    pub saturated: u64,
    /// Non-finite commands refused ([`ActuatorOutcome::Refused`]).
    pub refused: u64,
}

impl ActuatorCounts {
    /// Counts one outcome.
    pub fn record(&mut self, outcome: ActuatorOutcome) {
        match outcome {
            ActuatorOutcome::Applied => {}
            ActuatorOutcome::Saturated(_) => self.saturated = self.saturated.saturating_add(1),
            ActuatorOutcome::Refused => self.refused = self.refused.saturating_add(1),
        }
    }
}

impl ActuatorLimits {
    /// The limits a fleet gets when its scenario has no `[robot]` table: 2 m/s and 2π rad/s
    /// (a turn a second), no acceleration limit.
    ///
    /// They are chosen not to bind in the paper's experiment, so that Table 1 stays what
    /// it was without limits. A follower's speed command follows its leader's noisy
    /// applied speed plus its own input noise (σ ≈ 0.14 m/s about 0.3 m/s at the noisiest
    /// level), so 1 m/s, only 5σ away, was hit 11 times in the 115 million follower steps
    /// of both presets' runs; 2 m/s is 12σ away. Over every run of both presets the
    /// largest applied `|v|` is 1.03 m/s and `|ω|` 0.82 rad/s: nothing is saturated.
    /// Without an acceleration limit an unsaturated command is applied bit for bit.
    pub const DEFAULT: ActuatorLimits =
        ActuatorLimits { v_max: 2.0, omega_max: std::f64::consts::TAU, accel_max: None, alpha_max: None };

    /// Limits from `v_max` (m/s), `omega_max` (rad/s) and optional `accel_max` (m/s²) and
    /// `alpha_max` (rad/s²); each must be finite and greater than zero.
    pub fn new(
        v_max: f64,
        omega_max: f64,
        accel_max: Option<f64>,
        alpha_max: Option<f64>,
    ) -> Result<Self, ActuatorLimitsError> {
        let check = |field: &'static str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(value)
            } else {
                Err(ActuatorLimitsError::NotPositive { field, value })
            }
        };
        Ok(Self {
            v_max: check("v_max", v_max)?,
            omega_max: check("omega_max", omega_max)?,
            accel_max: accel_max.map(|a| check("accel_max", a)).transpose()?,
            alpha_max: alpha_max.map(|a| check("alpha_max", a)).transpose()?,
        })
    }

    /// Largest `|v|`, m/s.
    #[must_use]
    pub fn v_max(&self) -> f64 {
        self.v_max
    }

    /// Largest `|ω|`, rad/s.
    #[must_use]
    pub fn omega_max(&self) -> f64 {
        self.omega_max
    }

    /// Largest `|dv/dt|`, m/s², if limited.
    #[must_use]
    pub fn accel_max(&self) -> Option<f64> {
        self.accel_max
    }

    /// Largest `|dω/dt|`, rad/s², if limited.
    #[must_use]
    pub fn alpha_max(&self) -> Option<f64> {
        self.alpha_max
    }

    /// `velocity` with each component cut to its magnitude limit (a NaN component becomes
    /// zero). No rate limit, nothing counted: for a starting velocity.
    #[must_use]
    pub fn clamp(&self, velocity: Velocity) -> Velocity {
        Velocity::new(sanitise(velocity.v, self.v_max), sanitise(velocity.omega, self.omega_max))
    }

    /// The velocity the actuators apply for `command` during a step of `dt` seconds, the
    /// velocity applied during the previous step being `previous`, and what they did.
    ///
    /// - Both components finite: each is cut to its magnitude limit, then, with an
    ///   acceleration limit, to within `limit · dt` of `previous`. Within every limit the
    ///   command is returned unchanged, bit for bit.
    /// - Either component NaN or ±∞: the command is [refused](ActuatorOutcome::Refused) as
    ///   a whole and the robot brakes: each component of `previous` moves toward zero by
    ///   at most its acceleration limit times `dt`, or is zero at once on an axis with no
    ///   acceleration limit (the motor drive's stop, as on a watchdog).
    ///
    /// Whatever the inputs (NaN, ±∞, 1e300, a NaN or negative `dt`), the result is finite
    /// and within the magnitude limits, and within the rate limits of `previous` when
    /// `previous` itself was within the magnitude limits. A `previous` that is not finite
    /// counts as zero; a `dt` that is not positive allows no change under a rate limit.
    #[must_use]
    pub fn limit(&self, command: Velocity, previous: Velocity, dt: f64) -> (Velocity, ActuatorOutcome) {
        let previous = self.clamp(previous);
        let dv = max_change(self.accel_max, dt);
        let dw = max_change(self.alpha_max, dt);
        if !command.is_finite() {
            let brake = Velocity::new(toward_zero(previous.v, dv), toward_zero(previous.omega, dw));
            return (brake, ActuatorOutcome::Refused);
        }
        let (v, v_cut) = cut(command.v, self.v_max);
        let (v, accel) = rate(v, previous.v, dv);
        let (omega, omega_cut) = cut(command.omega, self.omega_max);
        let (omega, alpha) = rate(omega, previous.omega, dw);
        let saturation = Saturation { v: v_cut, omega: omega_cut, accel, alpha };
        let outcome =
            if saturation.any() { ActuatorOutcome::Saturated(saturation) } else { ActuatorOutcome::Applied };
        (Velocity::new(v, omega), outcome)
    }
}

impl Default for ActuatorLimits {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// `x` within `±max`, and whether it had to be cut (`x` finite, `max` positive).
fn cut(x: f64, max: f64) -> (f64, bool) {
    if x > max {
        (max, true)
    } else if x < -max {
        (-max, true)
    } else {
        (x, false)
    }
}

/// `x` within `±max`, a NaN counting as zero.
fn sanitise(x: f64, max: f64) -> f64 {
    if x.is_nan() { 0.0 } else { cut(x, max).0 }
}

/// The largest change one step may make under an optional rate limit. A limit times an
/// infinite or huge `dt` may be `+∞` (no effective limit), never NaN.
pub(crate) fn max_change(limit: Option<f64>, dt: f64) -> Option<f64> {
    let limit = limit?;
    Some(if dt > 0.0 { limit * dt } else { 0.0 })
}

/// `x` within `step` of `previous` (no limit when `step` is `None`), and whether it had
/// to be cut. The result lies between `previous` and `x`, so within any bound both obey.
fn rate(x: f64, previous: f64, step: Option<f64>) -> (f64, bool) {
    let Some(step) = step else { return (x, false) };
    if x - previous > step {
        (previous + step, true)
    } else if previous - x > step {
        (previous - step, true)
    } else {
        (x, false)
    }
}

/// `previous` moved toward zero by at most `step`; straight to zero with no limit.
fn toward_zero(previous: f64, step: Option<f64>) -> f64 {
    match step {
        Some(step) if previous > step => previous - step,
        Some(step) if previous < -step => previous + step,
        _ => 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn limits(accel: Option<f64>, alpha: Option<f64>) -> ActuatorLimits {
        ActuatorLimits::new(1.0, 2.0, accel, alpha).unwrap()
    }

    #[test]
    fn within_limits_is_applied_bit_for_bit() {
        let l = limits(None, None);
        for c in [Velocity::new(0.3, -0.0), Velocity::new(-1.0, 2.0), Velocity::new(1e-300, -2.0)] {
            let (v, outcome) = l.limit(c, Velocity::ZERO, 0.01);
            assert_eq!((v.v.to_bits(), v.omega.to_bits()), (c.v.to_bits(), c.omega.to_bits()));
            assert_eq!(outcome, ActuatorOutcome::Applied);
        }
    }

    #[test]
    fn each_axis_saturates_on_its_own() {
        let l = limits(None, None);
        let (v, o) = l.limit(Velocity::new(3.0, 0.5), Velocity::ZERO, 0.01);
        assert_eq!(v, Velocity::new(1.0, 0.5));
        assert_eq!(o, ActuatorOutcome::Saturated(Saturation { v: true, ..Saturation::default() }));
        let (v, o) = l.limit(Velocity::new(-0.2, -1e300), Velocity::ZERO, 0.01);
        assert_eq!(v, Velocity::new(-0.2, -2.0));
        assert_eq!(o, ActuatorOutcome::Saturated(Saturation { omega: true, ..Saturation::default() }));
    }

    #[test]
    fn acceleration_limits_ramp_from_the_previous_velocity() {
        let l = limits(Some(0.5), Some(10.0));
        // 0.5 m/s² over 0.1 s: at most 0.05 m/s more than last step.
        let (v, o) = l.limit(Velocity::new(1.0, 0.0), Velocity::new(0.3, 0.0), 0.1);
        assert!((v.v - 0.35).abs() < 1e-15 && v.omega == 0.0, "{v:?}");
        assert_eq!(o, ActuatorOutcome::Saturated(Saturation { accel: true, ..Saturation::default() }));
        // Both the magnitude and the rate bind: cut to 1 first, then ramped.
        let (v, o) = l.limit(Velocity::new(5.0, -5.0), Velocity::new(0.98, 0.0), 0.1);
        assert_eq!(v, Velocity::new(1.0, -1.0));
        assert_eq!(
            o,
            ActuatorOutcome::Saturated(Saturation { v: true, omega: true, accel: false, alpha: true })
        );
    }

    #[test]
    fn non_finite_commands_are_refused_and_the_robot_brakes() {
        let moving = Velocity::new(0.8, -1.5);
        for bad in [
            Velocity::new(f64::NAN, 0.0),
            Velocity::new(0.1, f64::INFINITY),
            Velocity::new(f64::NEG_INFINITY, f64::NAN),
        ] {
            // No acceleration limit: stopped at once.
            assert_eq!(
                limits(None, None).limit(bad, moving, 0.01),
                (Velocity::ZERO, ActuatorOutcome::Refused)
            );
            // With limits: decelerating as hard as allowed.
            let (v, o) = limits(Some(2.0), Some(50.0)).limit(bad, moving, 0.1);
            assert!((v.v - 0.6).abs() < 1e-15 && v.omega == 0.0, "{v:?}");
            assert_eq!(o, ActuatorOutcome::Refused);
        }
    }

    #[test]
    fn garbage_previous_and_dt_are_harmless() {
        let l = limits(Some(1.0), Some(1.0));
        let (v, _) = l.limit(Velocity::new(0.5, 0.5), Velocity::new(f64::NAN, f64::INFINITY), f64::NAN);
        // NaN previous counts as 0; ∞ previous as the limit; a NaN dt allows no change.
        assert_eq!(v, Velocity::new(0.0, 2.0));
        let (v, o) = l.limit(Velocity::new(0.5, 0.5), Velocity::ZERO, f64::INFINITY);
        assert_eq!((v, o), (Velocity::new(0.5, 0.5), ActuatorOutcome::Applied));
    }

    #[test]
    fn limits_must_be_positive_and_finite() {
        assert!(ActuatorLimits::new(1.0, 1.0, Some(1e300), None).is_ok());
        for (v, w, a, b, field) in [
            (0.0, 1.0, None, None, "v_max"),
            (f64::INFINITY, 1.0, None, None, "v_max"),
            (1.0, f64::NAN, None, None, "omega_max"),
            (1.0, 1.0, Some(-1.0), None, "accel_max"),
            (1.0, 1.0, None, Some(0.0), "alpha_max"),
        ] {
            let e = ActuatorLimits::new(v, w, a, b).unwrap_err();
            assert!(matches!(e, ActuatorLimitsError::NotPositive { field: f, .. } if f == field), "{e}");
            assert!(e.to_string().starts_with(field), "{e}");
        }
    }

    #[test]
    fn counts() {
        let mut c = ActuatorCounts::default();
        c.record(ActuatorOutcome::Applied);
        c.record(ActuatorOutcome::Refused);
        c.record(ActuatorOutcome::Saturated(Saturation { v: true, ..Saturation::default() }));
        c.record(ActuatorOutcome::Saturated(Saturation { alpha: true, ..Saturation::default() }));
        assert_eq!(c, ActuatorCounts { saturated: 2, refused: 1 });
    }

    /// Any f64, with the awkward ones much more likely than uniform bits would make them.
    fn any_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(1e300),
            Just(-1e300),
            Just(f64::MAX),
            Just(f64::MIN_POSITIVE),
            Just(-0.0),
            -3.0f64..3.0,
            proptest::num::f64::ANY,
        ]
    }

    fn any_limit() -> impl Strategy<Value = f64> {
        prop_oneof![Just(f64::MAX), Just(f64::MIN_POSITIVE), Just(1e300), 1e-3f64..10.0]
    }

    proptest! {
        /// Whatever comes in, what goes to the integrator is finite, within the magnitude
        /// limits, and within the rate limits of a previous velocity that obeyed them.
        #[test]
        fn output_is_finite_and_within_limits(
            v in any_f64(), w in any_f64(), pv in any_f64(), pw in any_f64(), dt in any_f64(),
            v_max in any_limit(), w_max in any_limit(),
            accel in proptest::option::of(any_limit()), alpha in proptest::option::of(any_limit()),
        ) {
            let l = ActuatorLimits::new(v_max, w_max, accel, alpha).unwrap();
            let (out, outcome) = l.limit(Velocity::new(v, w), Velocity::new(pv, pw), dt);
            prop_assert!(out.is_finite(), "{out:?}");
            prop_assert!(out.v.abs() <= v_max && out.omega.abs() <= w_max, "{out:?}");
            let previous = l.clamp(Velocity::new(pv, pw));
            let step = |limit: Option<f64>| limit.map_or(f64::INFINITY, |a| if dt > 0.0 { a * dt } else { 0.0 });
            // The ramp's end is computed as previous ± step, so allow its rounding.
            let slack = |x: f64| 4.0 * f64::EPSILON * x.abs();
            prop_assert!((out.v - previous.v).abs() <= step(accel) + slack(previous.v) + slack(out.v), "{out:?}");
            prop_assert!((out.omega - previous.omega).abs() <= step(alpha) + slack(previous.omega) + slack(out.omega), "{out:?}");
            prop_assert_eq!(outcome.is_refused(), !(v.is_finite() && w.is_finite()));
            if outcome == ActuatorOutcome::Applied {
                prop_assert_eq!((out.v.to_bits(), out.omega.to_bits()), (v.to_bits(), w.to_bits()));
            }
        }
    }
}
