//! Sine and cosine of our own, the same bits on every machine.
//!
//! A run's bits must not depend on the C library it links against: the system `libm`'s
//! `sin` and `cos` differ between versions and CPUs (glibc picks an FMA variant at run
//! time), and every heading of every robot goes through them at every tick. They are also
//! a large part of a follower-step's cost, and a call into `libm` cannot be inlined. So
//! the core computes them here, with plain IEEE additions and multiplications only (Rust
//! never contracts them into fused multiply-adds): the result is the same on any machine
//! and at any optimisation level.
//!
//! The method is the classic one of Sun's fdlibm: round `x · 2/π` to the nearest integer
//! `k`, reduce `y = x − k π/2` with π/2 split in three parts (Cody and Waite) into a head
//! and a tail, and evaluate the minimax polynomials of `sin` and `cos` on `[−π/4, π/4]`;
//! the quadrant `k mod 4` picks and signs the pair. The results are within 1 ulp of the
//! system's (tests: a dense grid and a property over the whole range) for
//! `|x| < 2²⁰ · π/2` (about 1.6 · 10⁶ rad, far beyond any heading a run reaches); beyond
//! that, and for non-finite input, the system's functions answer.

#![allow(clippy::excessive_precision)] // fdlibm's constants, digit for digit

use std::f64::consts::FRAC_2_PI;

use crate::lanes::{Bits, F64s, Real};

/// Largest `|x|` reduced here: `k · P1` stays exact while `k < 2²⁰` (`P1` has 33 bits).
pub(crate) const REDUCTION_LIMIT: f64 = 1_647_099.0;

/// `1.5 · 2⁵²`: adding it rounds a number below 2⁵¹ in magnitude to the nearest integer
/// (ties to even), and leaves that integer in the low bits of the sum's mantissa.
const ROUNDING_MAGIC: f64 = 6_755_399_441_055_744.0;

// The constants are fdlibm's, written with all the digits it prints them with.

/// π/2 in three parts: `P1` and `P2` of 33 significant bits each, `P2_TAIL = π/2 − P1 − P2`.
const P1: f64 = 1.570_796_326_734_125_614_17;
const P2: f64 = 6.077_100_506_303_965_976_60e-11;
const P2_TAIL: f64 = 2.022_266_248_795_950_631_54e-21;

/// `sin y ≈ y + y³ (S1 + y² (S2 + … + y² S6))` on `[−π/4, π/4]`.
const S1: f64 = -1.666_666_666_666_663_243_48e-01;
const S2: f64 = 8.333_333_333_322_489_461_24e-03;
const S3: f64 = -1.984_126_982_985_794_931_34e-04;
const S4: f64 = 2.755_731_370_707_006_767_89e-06;
const S5: f64 = -2.505_076_025_340_686_341_95e-08;
const S6: f64 = 1.589_690_995_211_550_102_21e-10;

/// `cos y ≈ 1 − y²/2 + y⁴ (C1 + y² (C2 + … + y² C6))` on `[−π/4, π/4]`.
const C1: f64 = 4.166_666_666_666_660_190_37e-02;
const C2: f64 = -1.388_888_888_887_410_957_49e-03;
const C3: f64 = 2.480_158_728_947_672_941_78e-05;
const C4: f64 = -2.755_731_435_139_066_330_35e-07;
const C5: f64 = 2.087_572_321_298_174_827_90e-09;
const C6: f64 = -1.135_964_755_778_819_482_65e-11;

/// `(sin x, cos x)`.
#[inline]
#[must_use]
pub fn sin_cos(x: f64) -> (f64, f64) {
    // NaN is not within the range either.
    if x.is_nan() || x.abs() >= REDUCTION_LIMIT {
        return x.sin_cos();
    }
    // Most angles a run takes the sine of (heading errors, small headings) need no
    // reduction: skip it. The result is the same bits the reduction gives, which is exact
    // for k = 0 (head = x, tail = 0); 0.78 stays clear of π/4, where x · 2/π might round
    // up to k = 1.
    if x.abs() < 0.78 {
        return (sin_kernel(x, 0.0), cos_kernel(x, 0.0));
    }
    reduced_sin_cos(x)
}

/// `(sin x, cos x)` by the full reduction, for `|x|` within [`REDUCTION_LIMIT`]: one
/// source for a scalar and for lanes.
#[inline(always)]
fn reduced_sin_cos<R: Real>(x: R) -> (R, R) {
    let magic = R::splat(ROUNDING_MAGIC);
    let shifted = x * R::splat(FRAC_2_PI) + magic;
    let k = shifted - magic;
    let quadrant = shifted.to_bits() & R::Bits::splat(3);
    // y = x − k π/2 as a double-double (head, tail): k·P1 and k·P2 are exact, and the
    // tail keeps what the head's rounding lost (fdlibm's second reduction step).
    let t = x - k * R::splat(P1);
    let w1 = k * R::splat(P2);
    let r = t - w1;
    let w = k * R::splat(P2_TAIL) - ((t - r) - w1);
    let head = r - w;
    let tail = (r - head) - w;
    let (s, c) = (sin_kernel(head, tail), cos_kernel(head, tail));
    // Quadrant q: (sin, cos) of x is (s, c), (c, −s), (−s, −c) or (−c, s); chosen with
    // bit operations rather than a four-way branch the predictor cannot learn.
    let one = R::Bits::splat(1);
    let swap = R::Bits::splat(0).wrapping_sub(quadrant & one);
    let (sin_x, cos_x) = (R::select(swap, c, s), R::select(swap, s, c));
    let sin_sign = (quadrant >> 1) << 63;
    let cos_sign = ((quadrant.wrapping_add(one) >> 1) & one) << 63;
    (R::from_bits(sin_x.to_bits() ^ sin_sign), R::from_bits(cos_x.to_bits() ^ cos_sign))
}

/// `sin x`.
#[inline]
#[must_use]
pub fn sin(x: f64) -> f64 {
    sin_cos(x).0
}

/// `cos x`.
#[inline]
#[must_use]
pub fn cos(x: f64) -> f64 {
    sin_cos(x).1
}

/// `sin(y + tail)` for `|y| ≤ π/4`, `|tail|` below half an ulp of `y`; one source for
/// a scalar and for lanes, so both give the same bits.
#[inline(always)]
pub(crate) fn sin_kernel<R: Real>(y: R, tail: R) -> R {
    let z = y * y;
    let w = z * z;
    let r = (R::splat(S2) + z * R::splat(S3)) + w * (R::splat(S4) + z * R::splat(S5)) + w * w * R::splat(S6);
    let v = z * y;
    y - ((z * (R::splat(0.5) * tail - v * r) - tail) - v * R::splat(S1))
}

/// `cos(y + tail)` for `|y| ≤ π/4`, `|tail|` below half an ulp of `y`; as [`sin_kernel`].
#[inline(always)]
pub(crate) fn cos_kernel<R: Real>(y: R, tail: R) -> R {
    let z = y * y;
    let w = z * z;
    let r = z
        * ((R::splat(C1) + z * R::splat(C2))
            + w * (R::splat(C3) + z * R::splat(C4))
            + w * w * (R::splat(C5) + z * R::splat(C6)));
    let half_z = R::splat(0.5) * z;
    let one_minus = R::splat(1.0) - half_z;
    // `1 − z/2` rounded, plus what that rounding lost, plus the rest of the series.
    one_minus + (((R::splat(1.0) - one_minus) - half_z) + (z * r - y * tail))
}

/// [`sin_cos`] of every lane, the same bits, or `None` when a lane is NaN or beyond the
/// reduction's range (the caller then takes the scalar path, rarely if ever).
///
/// Every lane is reduced: for the small angles [`sin_cos`] does not reduce, the
/// reduction is exact and gives the same head and a zero tail.
#[inline(always)]
#[must_use]
pub fn sin_cos_lanes(x: F64s) -> Option<(F64s, F64s)> {
    // NaN fails the comparison, as it fails `sin_cos`'s range test.
    let in_range = x.abs().lt(F64s::splat(REDUCTION_LIMIT));
    if !in_range.all() {
        return None;
    }
    // The scalar function's shortcut, when every lane may take it (headings and heading
    // errors mostly can): the same bits either way, one reduction fewer.
    if x.abs().lt(F64s::splat(0.78)).all() {
        let zero = F64s::splat(0.0);
        return Some((sin_kernel(x, zero), cos_kernel(x, zero)));
    }
    Some(reduced_sin_cos(x))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Distance in units of the last place between two finite doubles of the same sign
    /// (or both tiny).
    fn ulps(a: f64, b: f64) -> u64 {
        if a == b {
            return 0;
        }
        let key = |x: f64| {
            let bits = x.to_bits() as i64;
            if bits < 0 { i64::MIN - bits } else { bits }
        };
        key(a).abs_diff(key(b))
    }

    /// Within 1 ulp of the system's (itself within 1 ulp of the truth), or within
    /// 2⁻⁵⁴ absolutely where the value crosses zero (its ulp there is meaningless).
    fn close(ours: f64, theirs: f64) -> bool {
        ulps(ours, theirs) <= 1 || (ours - theirs).abs() <= f64::EPSILON / 4.0
    }

    #[test]
    fn exact_values_and_symmetry() {
        assert_eq!(sin_cos(0.0), (0.0, 1.0));
        let (s, c) = sin_cos(-0.0);
        assert!(s == 0.0 && s.is_sign_negative() && c == 1.0);
        for x in [0.1, 0.5, 1.0, 2.0, 3.0, 10.0, 1000.0] {
            let (s, c) = sin_cos(x);
            assert_eq!(sin_cos(-x), (-s, c), "odd sine, even cosine at {x}");
        }
        let (s, c) = sin_cos(std::f64::consts::FRAC_PI_2);
        assert!(close(s, 1.0) && c.abs() < 1e-16);
        assert!(sin_cos(f64::NAN).0.is_nan() && sin_cos(f64::INFINITY).1.is_nan());
    }

    #[test]
    fn within_one_ulp_of_the_system_over_a_dense_grid() {
        // Every quadrant boundary region and the reduction's full range.
        let mut worst = 0;
        for i in 0..200_000 {
            let x = (f64::from(i) - 100_000.0) * 0.000_123_456_7 * 3.0;
            for x in [x, x * 1000.0 + 0.5] {
                let (s, c) = sin_cos(x);
                let (ss, cs) = x.sin_cos();
                assert!(close(s, ss), "sin({x}) = {s}, system {ss}");
                assert!(close(c, cs), "cos({x}) = {c}, system {cs}");
                worst = worst.max(ulps(s, ss).min(ulps(c, cs)));
            }
        }
        assert!(worst <= 1);
    }

    /// The shortcut for small angles gives the bits the full reduction would.
    #[test]
    fn small_angles_skip_the_reduction_bit_for_bit() {
        let reduced = |x: f64| {
            let shifted = x * FRAC_2_PI + ROUNDING_MAGIC;
            let k = shifted - ROUNDING_MAGIC;
            assert_eq!(k, 0.0, "{x}");
            let (t, w1) = (x - k * P1, k * P2);
            let r = t - w1;
            let w = k * P2_TAIL - ((t - r) - w1);
            let head = r - w;
            (sin_kernel(head, (r - head) - w), cos_kernel(head, (r - head) - w))
        };
        for i in -10_000i32..=10_000 {
            let x = f64::from(i) * 0.78 / 10_000.0;
            let x = if i.abs() == 10_000 { x - x.signum() * 1e-12 } else { x };
            assert_eq!(sin_cos(x), reduced(x), "{x}");
        }
    }

    /// Lanes give the bits of the scalar function, in every quadrant and at the
    /// shortcut's edge; a lane out of range sends the caller to the scalar path.
    #[test]
    fn lanes_give_the_scalar_bits() {
        for i in 0..50_000 {
            let base = (f64::from(i) - 25_000.0) * 0.000_731;
            let x = F64s([base, base * 0.01, base * 97.0 + 0.5, -base * 0.37]);
            let (s, c) = sin_cos_lanes(x).expect("in range");
            for l in 0..crate::lanes::LANES {
                let (ss, cs) = sin_cos(x.0[l]);
                assert_eq!((s.0[l].to_bits(), c.0[l].to_bits()), (ss.to_bits(), cs.to_bits()), "{}", x.0[l]);
            }
        }
        let (s, _) = sin_cos_lanes(F64s([-0.0, 0.0, 0.78, -0.78])).expect("in range");
        assert!(s.0[0].is_sign_negative() && s.0[1].is_sign_positive());
        assert!(sin_cos_lanes(F64s([0.0, f64::NAN, 0.0, 0.0])).is_none());
        assert!(sin_cos_lanes(F64s([0.0, 0.0, 2e6, 0.0])).is_none());
    }

    #[test]
    fn beyond_the_reduction_range_the_system_answers() {
        for x in [2e6, -3.5e8, 1e300] {
            assert_eq!(sin_cos(x), x.sin_cos());
        }
    }

    proptest! {
        #[test]
        fn agrees_with_the_system(x in -1.6e6f64..1.6e6) {
            let (s, c) = sin_cos(x);
            let (ss, cs) = x.sin_cos();
            prop_assert!(close(s, ss), "sin({}) = {}, system {}", x, s, ss);
            prop_assert!(close(c, cs), "cos({}) = {}, system {}", x, c, cs);
            prop_assert!((s * s + c * c - 1.0).abs() < 4.0 * f64::EPSILON);
        }

        #[test]
        fn small_angles_are_exact_to_an_ulp(x in -1.0f64..1.0) {
            prop_assert!(ulps(sin(x), x.sin()) <= 1 && ulps(cos(x), x.cos()) <= 1);
        }
    }
}
