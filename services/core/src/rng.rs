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
//! Normal draws are the ziggurat's ([`ziggurat`]): a table lookup, a multiply and a
//! comparison 98.5 % of the time, written for a scalar and for [`crate::lanes`], so a batch
//! of runs drawing four streams at a time in vector registers gets the numbers each stream
//! gives alone, bit for bit. Its rare slow path uses the core's own logarithm and
//! exponential, not the system's, so every machine draws the same numbers.
//!
//! Until issue 15 the streams were ChaCha8 with `rand_distr`'s ziggurat normal; its second
//! round drew normals by the Box–Muller transform, and its third by this ziggurat. Every
//! draw changed each time, and Table 1 with them, within its sampling error (README,
//! "How close we get").

pub mod ziggurat;
mod ziggurat_tables;

use crate::lanes::{Bits, F64s, LANES, Real, U64s};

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
        NoiseStream { state: words }
    }
}

/// One independent stream of random numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseStream {
    state: [u64; 4],
}

impl NoiseStream {
    /// One draw from the standard normal distribution ([`ziggurat`]).
    #[inline]
    pub fn standard_normal(&mut self) -> f64 {
        loop {
            let bits = self.next_u64();
            let (x, accepted) = ziggurat::attempt(bits);
            if accepted {
                return x;
            }
            if let Some(x) = ziggurat::beyond_the_core(bits, x, || self.next_u64()) {
                return x;
            }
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

    /// The generator's state, for a batch that draws this stream in a lane.
    #[must_use]
    pub fn state(&self) -> [u64; 4] {
        self.state
    }

    /// A stream at a state taken from [`NoiseStream::state`].
    #[must_use]
    pub fn from_state(state: [u64; 4]) -> Self {
        Self { state }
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

/// Two standard normals from each of four streams in lanes, as
/// [`NoiseStream::standard_normal`] twice gives them from each stream alone. Where both
/// fall in their layer's core (97 % of lanes, 89 % of vectors) that is one attempt each;
/// a lane that needs more draws its pair again alone, from where its stream was.
#[inline(always)]
pub fn normal_pair_lanes(rng: &mut [U64s; 4]) -> (F64s, F64s) {
    let before = *rng;
    let (a, b) = (xoshiro256pp(rng), xoshiro256pp(rng));
    let ((first, first_ok), (second, second_ok)) = (ziggurat::attempt_lanes(a), ziggurat::attempt_lanes(b));
    let accepted = first_ok & second_ok;
    if accepted.all() {
        return (first, second);
    }
    redraw_lanes(rng, &before, accepted, (first, second))
}

/// [`normal_pair_lanes`]' lanes outside `accepted`, drawn again one stream at a time.
#[cold]
#[inline(never)]
fn redraw_lanes(
    rng: &mut [U64s; 4],
    before: &[U64s; 4],
    accepted: U64s,
    (mut first, mut second): (F64s, F64s),
) -> (F64s, F64s) {
    for lane in (0..LANES).filter(|&l| accepted.0[l] == 0) {
        let mut stream = NoiseStream::from_state(before.map(|word| word.0[lane]));
        (first.0[lane], second.0[lane]) = (stream.standard_normal(), stream.standard_normal());
        for (word, w) in rng.iter_mut().zip(stream.state()) {
            word.0[lane] = w;
        }
    }
    (first, second)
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

/// A uniform number in `(0, 1]` from the top 52 bits: 2 less the mantissa of a number in
/// `[1, 2)` (exact).
#[inline(always)]
fn unit_interval(bits: u64) -> f64 {
    2.0 - f64::from_bits(0x3FF0_0000_0000_0000 | (bits >> 12))
}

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
        let tree = SeedTree::new(11);
        let mut alone: Vec<NoiseStream> =
            (0..LANES as u64).map(|run| tree.stream(run, "f1", Purpose::InputNoise)).collect();
        let mut lanes = [U64s::default(); 4];
        for (l, stream) in alone.iter().enumerate() {
            for (word, w) in lanes.iter_mut().zip(stream.state()) {
                word.0[l] = w;
            }
        }
        // 10⁵ pairs: some 11 000 vectors take the slow path, tails and wedges among them.
        for _ in 0..100_000 {
            let (z0, z1) = normal_pair_lanes(&mut lanes);
            for (l, stream) in alone.iter_mut().enumerate() {
                assert_eq!(z0.0[l].to_bits(), stream.standard_normal().to_bits());
                assert_eq!(z1.0[l].to_bits(), stream.standard_normal().to_bits());
            }
        }
        for (l, stream) in alone.iter().enumerate() {
            assert_eq!(lanes.map(|word| word.0[l]), stream.state());
        }
    }

    #[test]
    fn normals_pass_a_histogram_test() {
        // 10⁶ draws into 40 bins of width 0.2 over [−4, 4]: a χ² test at the 10⁻⁴ level
        // of significance (39 degrees of freedom: 79.4), and the tails' share.
        let mut s = SeedTree::new(5).stream(1, "h", Purpose::Measurement);
        let n = 1_000_000u32;
        let mut bins = [0u32; 40];
        let (mut beyond_three, mut in_the_tail) = (0, 0);
        for _ in 0..n {
            let z = s.standard_normal();
            if z.abs() >= 3.0 {
                beyond_three += 1;
            }
            if z.abs() >= 3.654_152_885_361_009 {
                in_the_tail += 1;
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
        // The ziggurat's tail, beyond R = 3.654: P = 2.580 · 10⁻⁴, 258 expected, σ ≈ 16.
        assert!((in_the_tail as f64 - 258.0).abs() < 5.0 * 16.1, "{in_the_tail}");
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
