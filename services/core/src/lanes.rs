//! Four numbers at a time: the value types of the core's structure-of-arrays kernels.
//!
//! [`F64s`] and [`U64s`] hold one value per lane — one lane per run in
//! [`crate::batch`] — and every operation on them is a plain loop over the lanes, written
//! so the compiler turns each into one vector instruction (four lanes fill an AVX2
//! register, two SSE2 registers without it). There are no branches: a choice is a
//! [`F64s::select`] on a mask of all-ones or all-zeros lanes, as the vector compare
//! instructions produce.
//!
//! A lane computes exactly what the scalar code computes for its value: the operations are
//! IEEE additions, multiplications, divisions and square roots, which round the same in
//! every register width, and Rust never fuses them. So a kernel over lanes gives the same
//! bits as the scalar functions it mirrors; [`Real`] lets the two share one source where
//! the arithmetic is long (the sine and cosine polynomials, the logarithm).

use std::ops::{Add, BitAnd, BitOr, BitXor, Div, Mul, Neg, Shl, Shr, Sub};

/// Lanes in a [`F64s`] or [`U64s`].
pub const LANES: usize = 4;

/// Bit operations common to `u64` and [`U64s`], for code written once for both.
pub trait Bits:
    Copy
    + BitAnd<Output = Self>
    + BitOr<Output = Self>
    + BitXor<Output = Self>
    + std::ops::Not<Output = Self>
    + Shl<u32, Output = Self>
    + Shr<u32, Output = Self>
{
    /// Every lane `x`.
    fn splat(x: u64) -> Self;
    /// Wrapping addition.
    fn wrapping_add(self, other: Self) -> Self;
    /// Wrapping subtraction.
    fn wrapping_sub(self, other: Self) -> Self;
    /// Left rotation by `n` bits.
    fn rotate_left(self, n: u32) -> Self;
}

/// Arithmetic common to `f64` and [`F64s`], for code written once for both: the scalar
/// function and its lanes are then the same operations in the same order.
pub trait Real:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self> + Neg<Output = Self>
{
    /// The bits of a value (`u64` for `f64`, [`U64s`] for [`F64s`]).
    type Bits: Bits;
    /// Every lane `x`.
    fn splat(x: f64) -> Self;
    /// The bits of each lane.
    fn to_bits(self) -> Self::Bits;
    /// Each lane from its bits.
    fn from_bits(bits: Self::Bits) -> Self;
    /// The correctly rounded square root.
    fn sqrt(self) -> Self;
    /// `if mask { a } else { b }` on the bits, `mask` all ones or all zeros per lane.
    fn select(mask: Self::Bits, a: Self, b: Self) -> Self {
        Self::from_bits((a.to_bits() & mask) | (b.to_bits() & !mask))
    }
}

impl Bits for u64 {
    #[inline(always)]
    fn splat(x: u64) -> Self {
        x
    }
    #[inline(always)]
    fn wrapping_add(self, other: Self) -> Self {
        u64::wrapping_add(self, other)
    }
    #[inline(always)]
    fn wrapping_sub(self, other: Self) -> Self {
        u64::wrapping_sub(self, other)
    }
    #[inline(always)]
    fn rotate_left(self, n: u32) -> Self {
        u64::rotate_left(self, n)
    }
}

impl Real for f64 {
    type Bits = u64;
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn to_bits(self) -> u64 {
        f64::to_bits(self)
    }
    #[inline(always)]
    fn from_bits(bits: u64) -> Self {
        f64::from_bits(bits)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
}

/// One `f64` per lane.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(align(32))]
pub struct F64s(pub [f64; LANES]);

/// One `u64` per lane; also the masks of comparisons (all ones: true, zero: false).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(align(32))]
pub struct U64s(pub [u64; LANES]);

impl F64s {
    /// Every lane `x`.
    #[inline(always)]
    #[must_use]
    pub fn splat(x: f64) -> Self {
        Self([x; LANES])
    }

    /// Lane by lane `f(self)`.
    #[inline(always)]
    #[must_use]
    pub fn map(self, f: impl Fn(f64) -> f64) -> Self {
        let mut out = [0.0; LANES];
        for (o, x) in out.iter_mut().zip(self.0) {
            *o = f(x);
        }
        Self(out)
    }

    /// Lane by lane `f(self, other)`.
    #[inline(always)]
    #[must_use]
    pub fn zip(self, other: Self, f: impl Fn(f64, f64) -> f64) -> Self {
        let mut out = [0.0; LANES];
        for ((o, a), b) in out.iter_mut().zip(self.0).zip(other.0) {
            *o = f(a, b);
        }
        Self(out)
    }

    /// Lane by lane comparison `f(self, other)` as a mask.
    #[inline(always)]
    #[must_use]
    pub fn compare(self, other: Self, f: impl Fn(f64, f64) -> bool) -> U64s {
        let mut out = [0; LANES];
        for ((o, a), b) in out.iter_mut().zip(self.0).zip(other.0) {
            *o = 0u64.wrapping_sub(u64::from(f(a, b)));
        }
        U64s(out)
    }

    /// `self < other`, lane by lane.
    #[inline(always)]
    #[must_use]
    pub fn lt(self, other: Self) -> U64s {
        self.compare(other, |a, b| a < b)
    }

    /// `self > other`, lane by lane.
    #[inline(always)]
    #[must_use]
    pub fn gt(self, other: Self) -> U64s {
        self.compare(other, |a, b| a > b)
    }

    /// `self == other`, lane by lane.
    #[inline(always)]
    #[must_use]
    pub fn eq(self, other: Self) -> U64s {
        self.compare(other, |a, b| a == b)
    }

    /// `|self|`, lane by lane (the sign bit cleared, as `f64::abs`).
    #[inline(always)]
    #[must_use]
    pub fn abs(self) -> Self {
        Self::from_bits(self.to_bits() & U64s::splat(!(1 << 63)))
    }

    /// `√self`, lane by lane (correctly rounded, as `f64::sqrt`).
    #[inline(always)]
    #[must_use]
    pub fn sqrt(self) -> Self {
        self.map(f64::sqrt)
    }

    /// The larger of each pair (for lanes that are neither NaN nor a signed zero pair;
    /// the callers' are not).
    #[inline(always)]
    #[must_use]
    pub fn max(self, other: Self) -> Self {
        self.zip(other, |a, b| if a > b { a } else { b })
    }

    /// The smaller of each pair, under the same condition as [`F64s::max`].
    #[inline(always)]
    #[must_use]
    pub fn min(self, other: Self) -> Self {
        self.zip(other, |a, b| if a < b { a } else { b })
    }

    /// The bits of each lane.
    #[inline(always)]
    #[must_use]
    pub fn to_bits(self) -> U64s {
        let mut out = [0; LANES];
        for (o, x) in out.iter_mut().zip(self.0) {
            *o = x.to_bits();
        }
        U64s(out)
    }

    /// Each lane from its bits.
    #[inline(always)]
    #[must_use]
    pub fn from_bits(bits: U64s) -> Self {
        let mut out = [0.0; LANES];
        for (o, b) in out.iter_mut().zip(bits.0) {
            *o = f64::from_bits(b);
        }
        Self(out)
    }

    /// `if mask { a } else { b }`, lane by lane, on the bits.
    #[inline(always)]
    #[must_use]
    pub fn select(mask: U64s, a: Self, b: Self) -> Self {
        Self::from_bits((a.to_bits() & mask) | (b.to_bits() & !mask))
    }

    /// Whether every lane is finite.
    #[inline(always)]
    #[must_use]
    pub fn all_finite(self) -> bool {
        self.finite_probe().eq(Self::splat(0.0)).all()
    }

    /// Whether every lane of both is finite: one vector test for the two.
    #[inline(always)]
    #[must_use]
    pub fn both_finite(a: Self, b: Self) -> bool {
        (a.finite_probe() + b.finite_probe()).eq(Self::splat(0.0)).all()
    }

    /// `x − x`: zero where `x` is finite, NaN where it is infinite or NaN. (A test on the
    /// exponent's bits, lane by lane, was compiled to scalar compares and branches.)
    #[inline(always)]
    #[must_use]
    #[allow(clippy::eq_op, reason = "x − x is NaN for an infinite or NaN x: the point")]
    pub(crate) fn finite_probe(self) -> Self {
        self - self
    }
}

impl Real for F64s {
    type Bits = U64s;
    #[inline(always)]
    fn splat(x: f64) -> Self {
        F64s::splat(x)
    }
    #[inline(always)]
    fn to_bits(self) -> U64s {
        F64s::to_bits(self)
    }
    #[inline(always)]
    fn from_bits(bits: U64s) -> Self {
        F64s::from_bits(bits)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        F64s::sqrt(self)
    }
    #[inline(always)]
    fn select(mask: U64s, a: Self, b: Self) -> Self {
        F64s::select(mask, a, b)
    }
}

impl Bits for U64s {
    #[inline(always)]
    fn splat(x: u64) -> Self {
        U64s::splat(x)
    }
    #[inline(always)]
    fn wrapping_add(self, other: Self) -> Self {
        U64s::wrapping_add(self, other)
    }
    #[inline(always)]
    fn wrapping_sub(self, other: Self) -> Self {
        self.zip(other, u64::wrapping_sub)
    }
    #[inline(always)]
    fn rotate_left(self, n: u32) -> Self {
        U64s::rotate_left(self, n)
    }
}

impl U64s {
    /// Every lane `x`.
    #[inline(always)]
    #[must_use]
    pub fn splat(x: u64) -> Self {
        Self([x; LANES])
    }

    /// Lane by lane `f(self, other)`.
    #[inline(always)]
    #[must_use]
    pub fn zip(self, other: Self, f: impl Fn(u64, u64) -> u64) -> Self {
        let mut out = [0; LANES];
        for ((o, a), b) in out.iter_mut().zip(self.0).zip(other.0) {
            *o = f(a, b);
        }
        Self(out)
    }

    /// Lane by lane comparison `f(self, other)` as a mask.
    #[inline(always)]
    #[must_use]
    pub fn compare(self, other: Self, f: impl Fn(u64, u64) -> bool) -> U64s {
        let mut out = [0; LANES];
        for ((o, a), b) in out.iter_mut().zip(self.0).zip(other.0) {
            *o = 0u64.wrapping_sub(u64::from(f(a, b)));
        }
        U64s(out)
    }

    /// Lane by lane wrapping addition.
    #[inline(always)]
    #[must_use]
    pub fn wrapping_add(self, other: Self) -> Self {
        self.zip(other, u64::wrapping_add)
    }

    /// Lane by lane left rotation by `n` bits (`0 < n < 64`).
    ///
    /// Two shifts and an or, written out: AVX2 has no vector rotate, and a per-lane
    /// `u64::rotate_left` is compiled to scalar rotates with the lanes moved in and out.
    #[inline(always)]
    #[must_use]
    pub fn rotate_left(self, n: u32) -> Self {
        (self << n) ^ (self >> (64 - n))
    }

    /// Whether every lane is set (every mask lane true).
    #[inline(always)]
    #[must_use]
    pub fn all(self) -> bool {
        self.0.iter().fold(u64::MAX, |acc, &x| acc & x) == u64::MAX
    }

    /// Whether no lane is set (every mask lane false).
    #[inline(always)]
    #[must_use]
    pub fn none(self) -> bool {
        self.0.iter().fold(0, |acc, &x| acc | x) == 0
    }
}

macro_rules! lane_ops {
    ($t:ident, $($trait:ident :: $f:ident),*) => {$(
        impl $trait for $t {
            type Output = Self;
            #[inline(always)]
            fn $f(self, other: Self) -> Self {
                let mut out = self.0;
                for (o, b) in out.iter_mut().zip(other.0) {
                    *o = $trait::$f(*o, b);
                }
                Self(out)
            }
        }
    )*};
}

lane_ops!(F64s, Add::add, Sub::sub, Mul::mul, Div::div);
lane_ops!(U64s, BitAnd::bitand, BitOr::bitor, BitXor::bitxor);

impl Neg for F64s {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        self.map(|x| -x)
    }
}

impl std::ops::Not for U64s {
    type Output = Self;
    #[inline(always)]
    fn not(self) -> Self {
        let mut out = self.0;
        for o in &mut out {
            *o = !*o;
        }
        Self(out)
    }
}

impl Shl<u32> for U64s {
    type Output = Self;
    #[inline(always)]
    fn shl(self, n: u32) -> Self {
        let mut out = self.0;
        for o in &mut out {
            *o <<= n;
        }
        Self(out)
    }
}

impl Shr<u32> for U64s {
    type Output = Self;
    #[inline(always)]
    fn shr(self, n: u32) -> Self {
        let mut out = self.0;
        for o in &mut out {
            *o >>= n;
        }
        Self(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_compute_what_the_scalars_do() {
        let a = F64s([1.5, -2.0, 0.0, 1e300]);
        let b = F64s([0.5, 3.0, -0.0, 1e-300]);
        for l in 0..LANES {
            let (x, y) = (a.0[l], b.0[l]);
            assert_eq!((a + b).0[l].to_bits(), (x + y).to_bits());
            assert_eq!((a - b).0[l].to_bits(), (x - y).to_bits());
            assert_eq!((a * b).0[l].to_bits(), (x * y).to_bits());
            assert_eq!((a / b).0[l].to_bits(), (x / y).to_bits());
            assert_eq!((-a).0[l].to_bits(), (-x).to_bits());
            assert_eq!(a.abs().0[l].to_bits(), x.abs().to_bits());
            assert_eq!(a.abs().sqrt().0[l].to_bits(), x.abs().sqrt().to_bits());
            assert_eq!(a.lt(b).0[l] == u64::MAX, x < y);
            assert_eq!(F64s::select(a.gt(b), a, b).0[l], if x > y { x } else { y });
        }
        assert!(a.all_finite());
        assert!(!F64s([0.0, f64::NAN, 0.0, 0.0]).all_finite());
        assert!(!F64s([0.0, 0.0, f64::NEG_INFINITY, 0.0]).all_finite());
        let u = U64s([1, u64::MAX, 1 << 63, 7]);
        assert_eq!(u.rotate_left(1), U64s([2, u64::MAX, 1, 14]));
        assert_eq!(u.wrapping_add(U64s::splat(1)), U64s([2, 0, (1 << 63) + 1, 8]));
        assert!(U64s::default().none() && !u.none());
    }
}
