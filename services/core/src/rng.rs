//! Seeded, splittable randomness.
//!
//! A [`SeedTree`] turns one experiment seed into independent streams addressed by
//! `(run, robot, purpose)`. Each stream is a ChaCha8 generator whose key comes from the
//! seed and the run and whose 64-bit stream number comes from the robot's name and the
//! purpose, so a result never depends on how runs are spread over threads, and adding a
//! robot does not change the noise of the others. Both control methods of an experiment
//! see the same noise ("the same input and measurement noise for both methods").

use rand_chacha::ChaCha8Rng;
use rand_core::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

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
        let mut key = [0u8; 32];
        let mut state = self.seed ^ splitmix64(&mut run.wrapping_add(0x005E_ED0F_F107_11A5));
        for chunk in key.chunks_exact_mut(8) {
            chunk.copy_from_slice(&splitmix64(&mut state).to_le_bytes());
        }
        let mut rng = ChaCha8Rng::from_seed(key);
        let mut stream_id = fnv1a64(robot.as_bytes()) ^ ((purpose as u64) << 56);
        rng.set_stream(splitmix64(&mut stream_id));
        NoiseStream { rng }
    }
}

/// One independent stream of random numbers.
#[derive(Debug, Clone)]
pub struct NoiseStream {
    rng: ChaCha8Rng,
}

impl NoiseStream {
    /// One draw from the standard normal distribution.
    #[inline]
    pub fn standard_normal(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    /// One draw from `N(0, sigma²)`.
    #[inline]
    pub fn normal(&mut self, sigma: f64) -> f64 {
        sigma * self.standard_normal()
    }

    /// A uniformly distributed `u64`.
    pub fn next_u64(&mut self) -> u64 {
        self.rng.next_u64()
    }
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
