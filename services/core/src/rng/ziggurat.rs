//! Standard normals by the ziggurat (Marsaglia and Tsang 2000), 256 layers.
//!
//! The area under `exp(−x²/2)` is cut into 256 layers of equal area (`ziggurat_tables.rs`):
//! a base strip with the tail beyond `R`, and rectangles stacked above it. One draw of 64
//! bits picks a layer (the low 8 bits) and a point `x = u · X[i]` across it (`u ∈ [−1, 1)`
//! from the top 52 bits); below `X[i + 1]` the layer lies wholly under the curve, so `x`
//! is a normal deviate as it is, 98.5 % of the time. That test is a table lookup, a multiply
//! and a comparison, with no branch on the value, and runs in [`crate::lanes`] four
//! streams at a time ([`attempt_lanes`]). The rest — a point in a layer's wedge, tested
//! against the curve, or in the tail, drawn by Marsaglia's method — is scalar
//! ([`beyond_the_core`]), and a lane that needs it draws its normal again alone.
//!
//! It replaced the Box–Muller transform of issue 15's second round, whose logarithm,
//! square root, sine and cosine were a third of a stable-tracking follower-step.

use super::ziggurat_tables::{F, X};
use super::{LN2_HI, LN2_LO, ln_unit, unit_interval};
use crate::lanes::{Bits, F64s, LANES, Real, U64s};

/// Where the tail begins: `X[1]`.
const R: f64 = X[1];

/// Layer `i` of 64 random bits.
#[inline(always)]
fn layer(bits: u64) -> usize {
    (bits & 0xFF) as usize
}

/// `u ∈ [−1, 1)` from the top 52 bits: the mantissa of a number in `[2, 4)`, less 3
/// (exact). For one draw or four lanes.
#[inline(always)]
fn signed_unit<R: Real>(bits: R::Bits) -> R {
    R::from_bits(R::Bits::splat(0x4000_0000_0000_0000) | (bits >> 12)) - R::splat(3.0)
}

/// One attempt from 64 random bits: the point `x` and whether it lies in its layer's core,
/// where it is a standard normal deviate as it is.
#[inline(always)]
#[must_use]
pub fn attempt(bits: u64) -> (f64, bool) {
    let i = layer(bits);
    let x = signed_unit::<f64>(bits) * X[i];
    (x, x.abs() < X[i + 1])
}

/// [`attempt`] in four lanes: the points, and a mask of the lanes whose point is accepted.
#[inline(always)]
#[must_use]
pub fn attempt_lanes(bits: U64s) -> (F64s, U64s) {
    let u: F64s = signed_unit(bits);
    let i: [usize; LANES] = std::array::from_fn(|l| layer(bits.0[l]));
    let (width, core) = (F64s(i.map(|i| X[i])), F64s(i.map(|i| X[i + 1])));
    let x = u * width;
    (x, x.abs().lt(core))
}

/// The rest of an attempt whose point `x` (from `bits`) fell outside its layer's core:
/// the normal deviate, or `None` when the attempt is rejected (the caller then starts
/// again with fresh bits). Draws what it needs from `next`.
pub fn beyond_the_core(bits: u64, x: f64, mut next: impl FnMut() -> u64) -> Option<f64> {
    let i = layer(bits);
    if i == 0 {
        // The tail beyond R (Marsaglia 1964): t = −ln(U₁)/R, y = −ln(U₂) until 2y ≥ t²;
        // then R + t, on the side of x. Each round is accepted with probability ≈ 0.9.
        loop {
            let t = -ln_unit(unit_interval(next())) / R;
            let y = -ln_unit(unit_interval(next()));
            if y + y >= t * t {
                return Some(if x < 0.0 { -(R + t) } else { R + t });
            }
        }
    }
    // A wedge: a height uniform across the layer, kept when it is under the curve at x.
    let height = F[i] + (F[i + 1] - F[i]) * unit_interval(next());
    (height < exp_of_negative(-0.5 * x * x)).then_some(x)
}

// fdlibm's e_exp.c: the minimax coefficients of its rational approximation (its ln 2 in
// two parts is e_log.c's, `LN2_HI` and `LN2_LO`; its 1/ln 2 is `LOG2_E`, the same double).
#[allow(clippy::excessive_precision)]
const P: [f64; 5] = [
    1.666_666_666_666_660_190_37e-01,
    -2.777_777_777_701_559_338_42e-03,
    6.613_756_321_437_934_361_17e-05,
    -1.653_390_220_546_525_153_90e-06,
    4.138_136_797_057_238_460_39e-08,
];

/// `exp a` for `a ∈ [−7, 0]` (the wedges need `a = −x²/2` with `|x| < R`), by fdlibm's
/// method: `a = k ln 2 + r`, `exp r` from a rational approximation, times `2ᵏ` exactly.
/// Our own, not the system's, so that whether a point is under the curve is decided with
/// the same bits on every machine. Within an ulp of the system's.
#[must_use]
pub fn exp_of_negative(a: f64) -> f64 {
    let k = (a * std::f64::consts::LOG2_E).round();
    let hi = a - k * LN2_HI;
    let lo = k * LN2_LO;
    let r = hi - lo;
    let t = r * r;
    let c = r - t * (P[0] + t * (P[1] + t * (P[2] + t * (P[3] + t * P[4]))));
    let y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi);
    // 2ᵏ for k in [−11, 0]: a power of two written as its bits.
    y * f64::from_bits(((1023.0 + k) as u64) << 52)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tables_are_the_recurrence() {
        // Recomputed with the system's exp, ln and sqrt: the literals agree to rounding.
        let v = 0.004_928_673_233_99;
        let f = |x: f64| (-0.5 * x * x).exp();
        assert!((X[0] - v / f(R)).abs() <= 1e-14 * X[0]);
        let mut x = R;
        for i in 1..255 {
            let next = (-2.0 * (v / x + f(x)).ln()).sqrt();
            assert!((X[i + 1] - next).abs() <= 1e-12 * next, "X[{}]", i + 1);
            x = X[i + 1];
        }
        assert_eq!(X[256], 0.0);
        for i in 0..256 {
            assert!(X[i] > X[i + 1], "decreasing at {i}");
            assert!((F[i] - f(X[i])).abs() <= 1e-15, "F[{i}]");
        }
        assert_eq!(F[256], 1.0);
        // Every layer holds the same area.
        for i in 1..256 {
            assert!((X[i] * (F[i + 1] - F[i]) - v).abs() < 1e-9, "layer {i}");
        }
    }

    #[test]
    fn exp_within_an_ulp_of_the_system() {
        for i in 0..=70_000 {
            let a = -f64::from(i) / 10_000.0;
            let (ours, theirs) = (exp_of_negative(a), a.exp());
            assert!((ours - theirs).abs() <= theirs * f64::EPSILON, "exp({a}) = {ours}, system {theirs}");
        }
        assert_eq!(exp_of_negative(0.0), 1.0);
    }

    #[test]
    fn lanes_attempt_what_a_scalar_attempts() {
        let mut s = super::super::SeedTree::new(4).stream(0, "z", super::super::Purpose::InputNoise);
        for _ in 0..10_000 {
            let bits = U64s(std::array::from_fn(|_| s.next_u64()));
            let (x, accepted) = attempt_lanes(bits);
            for l in 0..LANES {
                let (xs, ok) = attempt(bits.0[l]);
                assert_eq!(x.0[l].to_bits(), xs.to_bits());
                assert_eq!(accepted.0[l] == u64::MAX, ok);
            }
        }
    }
}
