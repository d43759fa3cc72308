//! Angle arithmetic. Every heading difference in Flotilla goes through [`wrap_angle`], so
//! an error of 359° is reported as −1°.

use std::f64::consts::{PI, TAU};

/// Wraps an angle in radians into `(−π, π]`.
///
/// Non-finite input stays non-finite (NaN), so a bad value is never silently turned into
/// a plausible heading.
#[must_use]
pub fn wrap_angle(angle: f64) -> f64 {
    if (-PI..=PI).contains(&angle) && angle != -PI {
        return angle;
    }
    let wrapped = (angle + PI).rem_euclid(TAU) - PI;
    // rem_euclid maps to [0, 2π), so the result is in [−π, π); move −π to +π.
    if wrapped <= -PI { wrapped + TAU } else { wrapped }
}

/// The signed difference `a − b`, wrapped into `(−π, π]`.
#[must_use]
pub fn angle_diff(a: f64, b: f64) -> f64 {
    wrap_angle(a - b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn hand_worked_values() {
        assert_eq!(wrap_angle(0.0), 0.0);
        assert_eq!(wrap_angle(PI), PI);
        assert_eq!(wrap_angle(-PI), PI);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(TAU + 0.5) - 0.5).abs() < 1e-12);
        assert!((wrap_angle(-TAU - 0.5) + 0.5).abs() < 1e-12);
        assert!((angle_diff(179f64.to_radians(), -179f64.to_radians()) + 2f64.to_radians()).abs() < 1e-12);
        assert!(wrap_angle(f64::NAN).is_nan());
        assert!(wrap_angle(f64::INFINITY).is_nan());
    }

    proptest! {
        #[test]
        fn wrapped_is_in_range_and_equivalent(a in -1e4f64..1e4) {
            let w = wrap_angle(a);
            prop_assert!(w > -PI && w <= PI, "{a} -> {w}");
            // Same direction: the difference is a whole number of turns.
            let turns = (a - w) / TAU;
            prop_assert!((turns - turns.round()).abs() < 1e-9);
            prop_assert!((w.sin() - a.sin()).abs() < 1e-9 && (w.cos() - a.cos()).abs() < 1e-9);
        }

        #[test]
        fn wrap_is_idempotent(a in -1e4f64..1e4) {
            let w = wrap_angle(a);
            prop_assert_eq!(wrap_angle(w), w);
        }
    }
}
