//! Seeded, splittable randomness.
//!
//! A [`SeedTree`] turns one experiment seed into independent streams addressed by
//! `(run, robot, purpose)`. Each stream is a xoshiro256++ generator (Blackman and Vigna
//! 2019) whose 256-bit state is drawn by SplitMix64 from the seed, the run, the robot's
//! name and the purpose, so a result never depends on how runs are spread over threads,
//! and adding a robot does not change the noise of the others. Both control methods of an
//! experiment see the same noise ("the same input and measurement noise for both
//! methods").
//!
//! Normal draws come in pairs from the Box–Muller transform, with the core's own
//! logarithm, sine and cosine: plain IEEE arithmetic and bit operations, no table and no
//! branch. The generator and the transform are written once for a scalar and for
//! [`crate::lanes`], so a batch of runs drawing four streams at a time in vector registers
//! gets the numbers each stream gives alone, bit for bit.
//!
//! Until issue 15 the streams were ChaCha8 with `rand_distr`'s ziggurat normal: every
//! draw changed when they were replaced, and Table 1 with them, within its sampling error
//! (README, "How close we get").

use std::f64::consts::FRAC_PI_4;

use crate::lanes::{Bits, Real};
use crate::trig::{cos_kernel, sin_kernel};

/// What a stream's numbers are used for; each purpose of each robot has its own stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Purpose {
    /// Noise on the robot's commanded inputs, drawn by the plant.
    InputNoise = 1,
    /// Noise on the robot's measurements, drawn by its sensor.
    Measurement = 2,
    /// The robot's initial estimate error (EKF prior).
    InitialEstimate = 3,
}

/// The root of an experiment's randomness.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeedTree {
    seed: u64,
}

impl SeedTree {
    /// A tree for an experiment seed.
    #[must_use]
    pub const fn new(seed: u64) -> Self {
        Self { seed }
    }

    /// The experiment seed.
    #[must_use]
    pub const fn seed(&self) -> u64 {
        self.seed
    }

    /// The stream for one purpose of one robot in one run.
    #[must_use]
    pub fn stream(&self, run: u64, robot: &str, purpose: Purpose) -> NoiseStream {
        let mut state = self.seed ^ splitmix64(&mut run.wrapping_add(0x005E_ED0F_F107_11A5));
        let mut address = fnv1a64(robot.as_bytes()) ^ ((purpose as u64) << 56);
        state ^= splitmix64(&mut address).rotate_left(32);
        let mut words = [0; 4];
        for word in &mut words {
            *word = splitmix64(&mut state);
        }
        // The one state xoshiro cannot leave; SplitMix64 all but never gives it.
        if words == [0; 4] {
            words[0] = 1;
        }
        NoiseStream { state: words, spare: None }
    }
}

/// One independent stream of random numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseStream {
    state: [u64; 4],
    /// The second normal of the last Box–Muller pair, until it is drawn.
    spare: Option<f64>,
}

impl NoiseStream {
    /// One draw from the standard normal distribution: the first of a fresh Box–Muller
    /// pair, or the second of the last one.
    #[inline]
    pub fn standard_normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let (a, b) = (self.next_u64(), self.next_u64());
        let (first, second) = normal_pair::<f64>(a, b);
        self.spare = Some(second);
        first
    }

    /// The stream moved past the two normals [`NoiseStream::standard_normal`] would draw
    /// next, without computing them.
    #[inline]
    pub fn skip_normal_pair(&mut self) {
        if self.spare.take().is_some() {
            // The pending half and the first of a fresh pair, whose second is then pending.
            let (a, b) = (self.next_u64(), self.next_u64());
            self.spare = Some(normal_pair::<f64>(a, b).1);
        } else {
            self.next_u64();
            self.next_u64();
        }
    }

    /// One draw from `N(0, sigma²)`.
    #[inline]
    pub fn normal(&mut self, sigma: f64) -> f64 {
        sigma * self.standard_normal()
    }

    /// A uniformly distributed `u64`.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        xoshiro256pp(&mut self.state)
    }

    /// The generator's state, for a batch that draws this stream in a lane; `None` while
    /// half a normal pair is pending (a lane draws whole pairs).
    #[must_use]
    pub fn pair_aligned_state(&self) -> Option<[u64; 4]> {
        self.spare.is_none().then_some(self.state)
    }
}

/// One step of xoshiro256++: the next output, the state moved on. For a `u64` state or
/// four streams' states in lanes.
#[inline(always)]
pub fn xoshiro256pp<B: Bits>(s: &mut [B; 4]) -> B {
    let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
    let t = s[1] << 17;
    s[2] = s[2] ^ s[0];
    s[3] = s[3] ^ s[1];
    s[1] = s[1] ^ s[2];
    s[0] = s[0] ^ s[3];
    s[2] = s[2] ^ t;
    s[3] = s[3].rotate_left(45);
    result
}

/// Two independent standard normals from two uniform `u64`s (Box–Muller).
///
/// The radius `√(−2 ln u₁)` takes `u₁ ∈ (0, 1]` from the top 52 bits of `a`. The angle
/// is uniform on the circle: the top 52 bits of `b` give `φ ∈ [−π/4, π/4)`, where the
/// polynomial kernels need no reduction, and its two low bits pick which quarter of the
/// circle it stands for (swap the pair; negate both). The largest |z| is
/// `√(104 ln 2) ≈ 8.5`.
#[inline(always)]
pub fn normal_pair<R: Real>(a: R::Bits, b: R::Bits) -> (R, R) {
    let unit_mantissa = |bits: R::Bits, exponent: u64| R::from_bits(R::Bits::splat(exponent) | (bits >> 12));
    // [1, 2) from the mantissa, then 2 − that: (0, 1], exactly.
    let u1 = R::splat(2.0) - unit_mantissa(a, 0x3FF0_0000_0000_0000);
    let radius = (R::splat(-2.0) * ln_unit(u1)).sqrt();
    // [2, 4) − 3: [−1, 1), exactly.
    let u = unit_mantissa(b, 0x4000_0000_0000_0000) - R::splat(3.0);
    let phi = u * R::splat(FRAC_PI_4);
    let zero = R::splat(0.0);
    let (s, c) = (sin_kernel(phi, zero), cos_kernel(phi, zero));
    let swap = R::Bits::splat(0).wrapping_sub(b & R::Bits::splat(1));
    let flip = (b & R::Bits::splat(2)) << 62;
    let radius = R::from_bits(radius.to_bits() ^ flip);
    (radius * R::select(swap, s, c), radius * R::select(swap, c, s))
}

// fdlibm's e_log.c, digit for digit: ln 2 in two parts and the minimax coefficients of
// its series.
#[allow(clippy::excessive_precision)]
const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-01;
#[allow(clippy::excessive_precision)]
const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
#[allow(clippy::excessive_precision)]
const LG: [f64; 7] = [
    6.666_666_666_666_735_130e-01,
    3.999_999_999_940_941_908e-01,
    2.857_142_874_366_239_149e-01,
    2.222_219_843_214_978_396e-01,
    1.818_357_216_161_805_012e-01,
    1.531_383_769_920_937_332e-01,
    1.479_819_860_511_658_591e-01,
];

/// `ln x` for a normal, positive, finite `x` (here `(0, 1]`), by fdlibm's method without
/// its branches: `x = 2ᵏ (1 + f)` with `1 + f ∈ [√2/2, √2)`, `s = f / (2 + f)`,
/// `ln(1 + f) = f − f²/2 + s (f²/2 + R(s²))`. Within an ulp or two of the system's.
#[inline(always)]
fn ln_unit<R: Real>(x: R) -> R {
    let splat = R::Bits::splat;
    let bits = x.to_bits();
    let high = (bits >> 32) & splat(0x000F_FFFF);
    // Whether the mantissa is at least √2: then halve it, and count one more in k.
    let carry = high.wrapping_add(splat(0x95F64)) & splat(0x10_0000);
    let mantissa = R::from_bits(((high | (carry ^ splat(0x3FF0_0000))) << 32) | (bits & splat(0xFFFF_FFFF)));
    // k = biased exponent + carry − 1023, converted exactly through a float's mantissa.
    let biased = (bits >> 52).wrapping_add(carry >> 20);
    let k = R::from_bits(splat(0x4330_0000_0000_0000) | biased) - R::splat(4_503_599_627_371_519.0);
    let f = mantissa - R::splat(1.0);
    let half_f2 = R::splat(0.5) * f * f;
    let s = f / (R::splat(2.0) + f);
    let z = s * s;
    let w = z * z;
    let lg = |i: usize| R::splat(LG[i]);
    let odd = w * (lg(1) + w * (lg(3) + w * lg(5)));
    let even = z * (lg(0) + w * (lg(2) + w * (lg(4) + w * lg(6))));
    let r = even + odd;
    k * R::splat(LN2_HI) - ((half_f2 - (s * (half_f2 + r) + k * R::splat(LN2_LO))) - f)
}

/// SplitMix64 (Steele, Lea, Flood 2014): a fast bijective mixer used to derive keys.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// FNV-1a, 64 bit: a stable hash of a robot's name (std's hasher is not stable across
/// releases, and a stream must not change when the toolchain does).
fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xCBF2_9CE4_8422_2325, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_address_same_numbers() {
        let t = SeedTree::new(7);
        let a: Vec<u64> = (0..4)
            .map({
                let mut s = t.stream(3, "f1", Purpose::InputNoise);
                move |_| s.next_u64()
            })
            .collect();
        let b: Vec<u64> = (0..4)
            .map({
                let mut s = t.stream(3, "f1", Purpose::InputNoise);
                move |_| s.next_u64()
            })
            .collect();
        assert_eq!(a, b);
    }

    #[test]
    fn different_addresses_differ() {
        let t = SeedTree::new(7);
        let first = |run, robot: &str, p| t.stream(run, robot, p).next_u64();
        let base = first(0, "f1", Purpose::InputNoise);
        assert_ne!(base, first(1, "f1", Purpose::InputNoise));
        assert_ne!(base, first(0, "f2", Purpose::InputNoise));
        assert_ne!(base, first(0, "f1", Purpose::Measurement));
        assert_ne!(base, SeedTree::new(8).stream(0, "f1", Purpose::InputNoise).next_u64());
    }

    #[test]
    fn xoshiro_reference_output() {
        // The reference implementation's first outputs from the state (1, 2, 3, 4).
        let mut s = [1u64, 2, 3, 4];
        let first: Vec<u64> = (0..3).map(|_| xoshiro256pp(&mut s)).collect();
        assert_eq!(first, [41_943_041, 58_720_359, 3_588_806_011_781_223]);
    }

    #[test]
    fn ln_within_two_ulps_of_the_system() {
        let mut s = SeedTree::new(3).stream(0, "ln", Purpose::InputNoise);
        for i in 0..200_000u64 {
            let x = if i < 1000 {
                (i + 1) as f64 / 1000.0
            } else {
                (s.next_u64() >> 11) as f64 / (1u64 << 53) as f64
            };
            let x = if x == 0.0 { f64::MIN_POSITIVE } else { x };
            let (ours, theirs) = (ln_unit(x), x.ln());
            let ulp = (theirs.abs() * f64::EPSILON).max(f64::MIN_POSITIVE);
            assert!((ours - theirs).abs() <= 2.0 * ulp, "ln({x}) = {ours}, system {theirs}");
        }
        assert_eq!(ln_unit(1.0), 0.0);
    }

    #[test]
    fn lanes_draw_what_each_stream_draws_alone() {
        use crate::lanes::{F64s, LANES, U64s};
        let tree = SeedTree::new(11);
        let mut alone: Vec<NoiseStream> =
            (0..LANES as u64).map(|run| tree.stream(run, "f1", Purpose::InputNoise)).collect();
        let mut lanes = [U64s::default(); 4];
        for (l, stream) in alone.iter().enumerate() {
            let state = stream.pair_aligned_state().unwrap();
            for (word, w) in lanes.iter_mut().zip(state) {
                word.0[l] = w;
            }
        }
        for _ in 0..10_000 {
            let (a, b) = (xoshiro256pp(&mut lanes), xoshiro256pp(&mut lanes));
            let (z0, z1): (F64s, F64s) = normal_pair(a, b);
            for (l, stream) in alone.iter_mut().enumerate() {
                assert_eq!(z0.0[l].to_bits(), stream.standard_normal().to_bits());
                assert_eq!(z1.0[l].to_bits(), stream.standard_normal().to_bits());
            }
        }
    }

    #[test]
    fn normals_pass_a_histogram_test() {
        // 10⁶ draws into 40 bins of width 0.2 over [−4, 4]: a χ² test at the 10⁻⁴ level
        // of significance (39 degrees of freedom: 79.4), and the tails' share.
        let mut s = SeedTree::new(5).stream(1, "h", Purpose::Measurement);
        let n = 1_000_000u32;
        let mut bins = [0u32; 40];
        let mut beyond_three = 0;
        for _ in 0..n {
            let z = s.standard_normal();
            if z.abs() >= 3.0 {
                beyond_three += 1;
            }
            let bin = ((z + 4.0) / 0.2).floor();
            if (0.0..40.0).contains(&bin) {
                bins[bin as usize] += 1;
            }
        }
        let cdf = |x: f64| 0.5 * (1.0 + erf(x / std::f64::consts::SQRT_2));
        let chi2: f64 = bins
            .iter()
            .enumerate()
            .map(|(i, &observed)| {
                let lo = -4.0 + 0.2 * i as f64;
                let expected = f64::from(n) * (cdf(lo + 0.2) - cdf(lo));
                (f64::from(observed) - expected).powi(2) / expected
            })
            .sum();
        assert!(chi2 < 79.4, "χ² = {chi2}");
        // P(|z| ≥ 3) = 0.0026998: 2700 expected, σ ≈ 52.
        assert!((beyond_three as f64 - 2699.8).abs() < 5.0 * 52.0, "{beyond_three}");
    }

    /// Abramowitz and Stegun 7.1.26 (|error| < 1.5 · 10⁻⁷): enough for a histogram.
    fn erf(x: f64) -> f64 {
        let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
        let poly = t
            * (0.254_829_592
                + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
        (1.0 - poly * (-x * x).exp()).copysign(x)
    }

    #[test]
    fn normal_moments() {
        let mut s = SeedTree::new(1).stream(0, "x", Purpose::InputNoise);
        let n = 200_000;
        let (mut sum, mut sq) = (0.0, 0.0);
        for _ in 0..n {
            let z = s.normal(2.0);
            sum += z;
            sq += z * z;
        }
        let mean = sum / f64::from(n);
        let var = sq / f64::from(n) - mean * mean;
        assert!(mean.abs() < 0.02, "{mean}");
        assert!((var - 4.0).abs() < 0.05, "{var}");
    }
}
