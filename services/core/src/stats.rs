//! Streaming statistics of tracking errors, and the two aggregations of Table 1.
//!
//! - **Per-run** (pooled): the RMS of every sample, over time, followers and runs alike
//!   (the quadratic mean of the per-run RMS values). [`ErrorStats`], Welford-updated.
//! - **Ensemble**: average the error over runs and followers at each instant, then take the
//!   RMS of that mean over time, as the paper seems to do. [`EnsembleSeries`].
//!
//! θ errors are wrapped into `(−π, π]` before they are accumulated and reported in degrees.

use serde::{Deserialize, Serialize};

use crate::angle::wrap_angle;
use crate::control::ErrorPosture;

/// How the error statistics of many runs are reduced to one number per axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Aggregation {
    /// Average over runs and followers at each instant, then RMS over time (the paper's
    /// apparent reduction): [`EnsembleSeries`].
    #[default]
    Ensemble,
    /// RMS over every sample of every run and follower: [`ErrorStats`].
    PerRun,
}

impl Aggregation {
    /// The name used in scenario files, tables, JSON and CSV.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Aggregation::Ensemble => "ensemble",
            Aggregation::PerRun => "per-run",
        }
    }
}

/// Count, mean, variance (Welford), min and max of a stream of numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RunningStats {
    count: u64,
    mean: f64,
    /// Sum of squared deviations from the running mean.
    m2: f64,
    min: f64,
    max: f64,
}

impl Default for RunningStats {
    fn default() -> Self {
        Self { count: 0, mean: 0.0, m2: 0.0, min: f64::INFINITY, max: f64::NEG_INFINITY }
    }
}

impl RunningStats {
    /// Adds one sample.
    #[inline]
    pub fn push(&mut self, x: f64) {
        self.count += 1;
        let delta = x - self.mean;
        self.mean += delta / self.count as f64;
        self.m2 += delta * (x - self.mean);
        self.min = self.min.min(x);
        self.max = self.max.max(x);
    }

    /// Combines with the statistics of another stream (Chan et al.'s parallel update).
    pub fn merge(&mut self, other: &RunningStats) {
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = *other;
            return;
        }
        let n = (self.count + other.count) as f64;
        let delta = other.mean - self.mean;
        self.mean += delta * other.count as f64 / n;
        self.m2 += other.m2 + delta * delta * self.count as f64 * other.count as f64 / n;
        self.count += other.count;
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
    }

    /// Number of samples.
    #[must_use]
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Mean (0 for no samples).
    #[must_use]
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// Population variance (0 for fewer than two samples).
    #[must_use]
    pub fn variance(&self) -> f64 {
        if self.count < 2 { 0.0 } else { self.m2 / self.count as f64 }
    }

    /// Root mean square, `√(mean² + variance)`.
    #[must_use]
    pub fn rms(&self) -> f64 {
        (self.mean * self.mean + self.variance()).sqrt()
    }

    /// Smallest sample (`+∞` for none).
    #[must_use]
    pub fn min(&self) -> f64 {
        self.min
    }

    /// Largest sample (`−∞` for none).
    #[must_use]
    pub fn max(&self) -> f64 {
        self.max
    }
}

/// RMS of the three error axes, θ in degrees: one cell group of Table 1.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RmsTriple {
    /// RMS of `x_e`, metres.
    pub x: f64,
    /// RMS of `y_e`, metres.
    pub y: f64,
    /// RMS of `θ_e`, degrees.
    pub theta_deg: f64,
}

/// RMS over time of per-instant mean errors `[x, y, θ rad]`, θ reported in degrees: the
/// ensemble aggregation's last step, whatever holds the means (zero for no instants).
#[must_use]
pub fn rms_over_time(means: impl IntoIterator<Item = [f64; 3]>) -> RmsTriple {
    let (mut sq, mut n) = ([0.0; 3], 0usize);
    for m in means {
        for (acc, value) in sq.iter_mut().zip(m) {
            *acc += value * value;
        }
        n += 1;
    }
    if n == 0 {
        return RmsTriple::default();
    }
    let n = n as f64;
    RmsTriple { x: (sq[0] / n).sqrt(), y: (sq[1] / n).sqrt(), theta_deg: (sq[2] / n).sqrt().to_degrees() }
}

/// Streaming statistics of error postures, per axis.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ErrorStats {
    /// `x_e`, metres.
    pub x: RunningStats,
    /// `y_e`, metres.
    pub y: RunningStats,
    /// `θ_e`, radians, wrapped.
    pub theta: RunningStats,
}

impl ErrorStats {
    /// Adds one error sample.
    #[inline]
    pub fn push(&mut self, e: &ErrorPosture) {
        self.x.push(e.x);
        self.y.push(e.y);
        self.theta.push(wrap_angle(e.theta));
    }

    /// Combines with another set of statistics.
    pub fn merge(&mut self, other: &ErrorStats) {
        self.x.merge(&other.x);
        self.y.merge(&other.y);
        self.theta.merge(&other.theta);
    }

    /// Number of samples.
    #[must_use]
    pub fn count(&self) -> u64 {
        self.x.count()
    }

    /// RMS per axis, θ in degrees.
    #[must_use]
    pub fn rms(&self) -> RmsTriple {
        RmsTriple { x: self.x.rms(), y: self.y.rms(), theta_deg: self.theta.rms().to_degrees() }
    }
}

/// The sums of squares of error samples, per axis: all an RMS needs, at the cost of
/// three multiply-adds a sample (Welford's [`ErrorStats`] divides three times a sample,
/// for a mean and variance the RMS does not need). For the Monte Carlo's hot loop.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct SquareSums {
    count: u64,
    /// Σ x_e², Σ y_e², Σ θ_e² (θ wrapped, radians).
    sums: [f64; 3],
}

impl SquareSums {
    /// Sums of `count` samples formed elsewhere (`[Σ x², Σ y², Σ θ²]`, each added in
    /// sample order as [`SquareSums::push_wrapped`] adds them), e.g. one lane of a batch.
    #[must_use]
    pub fn from_sums(count: u64, sums: [f64; 3]) -> Self {
        Self { count, sums }
    }

    /// Adds one error sample whose θ is already wrapped into `(−π, π]`.
    #[inline]
    pub fn push_wrapped(&mut self, x: f64, y: f64, theta: f64) {
        self.count += 1;
        self.sums[0] += x * x;
        self.sums[1] += y * y;
        self.sums[2] += theta * theta;
    }

    /// Adds one error sample.
    #[inline]
    pub fn push(&mut self, e: &ErrorPosture) {
        self.push_wrapped(e.x, e.y, wrap_angle(e.theta));
    }

    /// Combines with another set of sums.
    pub fn merge(&mut self, other: &SquareSums) {
        self.count += other.count;
        for (a, b) in self.sums.iter_mut().zip(other.sums) {
            *a += b;
        }
    }

    /// Number of samples.
    #[must_use]
    pub fn count(&self) -> u64 {
        self.count
    }

    /// RMS per axis, θ in degrees (zero for no samples).
    #[must_use]
    pub fn rms(&self) -> RmsTriple {
        if self.count == 0 {
            return RmsTriple::default();
        }
        let n = self.count as f64;
        let [x, y, t] = self.sums.map(|s| (s / n).sqrt());
        RmsTriple { x, y, theta_deg: t.to_degrees() }
    }
}

/// Per-instant sums of error samples, for ensemble-average-then-RMS.
///
/// Merging adds sums instant by instant; do it in a fixed order for bit-identical results.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct EnsembleSeries {
    /// Per instant: sum of `x_e`, `y_e`, wrapped `θ_e`.
    sums: Vec<[f64; 3]>,
    /// Per instant: number of samples summed.
    counts: Vec<u64>,
}

impl EnsembleSeries {
    /// An empty series with room for `instants` instants.
    #[must_use]
    pub fn with_capacity(instants: usize) -> Self {
        Self { sums: Vec::with_capacity(instants), counts: Vec::with_capacity(instants) }
    }

    /// Adds one sample at instant `index` (instants may arrive in any order).
    #[inline]
    pub fn add(&mut self, index: usize, e: &ErrorPosture) {
        self.add_sums(index, [e.x, e.y, wrap_angle(e.theta)], 1);
    }

    /// Adds `count` samples at instant `index` at once, by their sums `[x, y, θ]` (θ
    /// wrapped into `(−π, π]` before summing): a caller with all of an instant's samples
    /// sums them in registers and touches the series once.
    #[inline]
    pub fn add_sums(&mut self, index: usize, sums: [f64; 3], count: u64) {
        if index >= self.sums.len() {
            self.sums.resize(index + 1, [0.0; 3]);
            self.counts.resize(index + 1, 0);
        }
        let s = &mut self.sums[index];
        s[0] += sums[0];
        s[1] += sums[1];
        s[2] += sums[2];
        self.counts[index] += count;
    }

    /// Adds another series instant by instant.
    pub fn merge(&mut self, other: &EnsembleSeries) {
        if other.sums.len() > self.sums.len() {
            self.sums.resize(other.sums.len(), [0.0; 3]);
            self.counts.resize(other.sums.len(), 0);
        }
        let mine = self.sums.iter_mut().zip(self.counts.iter_mut());
        for ((sum, count), (their_sum, their_count)) in mine.zip(other.sums.iter().zip(&other.counts)) {
            for (a, b) in sum.iter_mut().zip(their_sum) {
                *a += b;
            }
            *count += their_count;
        }
    }

    /// Number of instants.
    #[must_use]
    pub fn len(&self) -> usize {
        self.sums.len()
    }

    /// True when no sample was added.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.sums.is_empty()
    }

    /// The mean error at each instant that has samples: `(index, [x, y, θ rad])`.
    pub fn means(&self) -> impl Iterator<Item = (usize, [f64; 3])> + '_ {
        self.sums.iter().zip(&self.counts).enumerate().filter(|(_, (_, c))| **c > 0).map(|(i, (s, c))| {
            let n = *c as f64;
            (i, [s[0] / n, s[1] / n, s[2] / n])
        })
    }

    /// RMS over time of the per-instant mean, θ in degrees.
    #[must_use]
    pub fn rms(&self) -> RmsTriple {
        rms_over_time(self.means().map(|(_, m)| m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn welford_hand_worked() {
        let mut s = RunningStats::default();
        for x in [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0] {
            s.push(x);
        }
        assert_eq!(s.count(), 8);
        assert!((s.mean() - 5.0).abs() < 1e-15);
        assert!((s.variance() - 4.0).abs() < 1e-15);
        assert!((s.rms() - (232.0f64 / 8.0).sqrt()).abs() < 1e-12);
        assert_eq!((s.min(), s.max()), (2.0, 9.0));
    }

    #[test]
    fn theta_wrapped_and_in_degrees() {
        let mut s = ErrorStats::default();
        // 2π + 1° is a 1° error.
        s.push(&ErrorPosture { x: 0.0, y: 0.0, theta: std::f64::consts::TAU + 1f64.to_radians() });
        s.push(&ErrorPosture { x: 0.0, y: 0.0, theta: -1f64.to_radians() });
        assert!((s.rms().theta_deg - 1.0).abs() < 1e-9);
    }

    #[test]
    fn ensemble_cancels_what_per_run_keeps() {
        // Two runs with opposite errors: the ensemble mean is zero, the pooled RMS is not.
        let mut ens = EnsembleSeries::default();
        let mut pooled = ErrorStats::default();
        for sign in [1.0, -1.0] {
            for t in 0..10 {
                let e = ErrorPosture { x: sign * 0.1, y: 0.2, theta: 0.0 };
                ens.add(t, &e);
                pooled.push(&e);
            }
        }
        assert_eq!(ens.rms().x, 0.0);
        assert!((ens.rms().y - 0.2).abs() < 1e-15);
        assert!((pooled.rms().x - 0.1).abs() < 1e-15);
    }

    #[test]
    fn square_sums_agree_with_welford() {
        let (mut sums, mut welford) = (SquareSums::default(), ErrorStats::default());
        let (mut a, mut b) = (SquareSums::default(), SquareSums::default());
        for i in 0..1000 {
            let t = f64::from(i) * 0.01;
            let e = ErrorPosture { x: 1e-3 * t.sin() + 2e-4, y: -3e-3 * t.cos(), theta: 7.0 + 0.01 * t };
            sums.push(&e);
            welford.push(&e);
            if i < 400 { a.push(&e) } else { b.push(&e) }
        }
        a.merge(&b);
        let (r, w) = (sums.rms(), welford.rms());
        assert_eq!((sums.count(), a.count()), (1000, 1000));
        assert!((a.rms().y - r.y).abs() <= 1e-12 * r.y);
        for (r, w) in [(r.x, w.x), (r.y, w.y), (r.theta_deg, w.theta_deg)] {
            assert!((r - w).abs() <= 1e-12 * w, "{r} vs {w}");
        }
        assert_eq!(SquareSums::default().rms(), RmsTriple::default());
    }

    proptest! {
        #[test]
        fn merge_equals_one_stream(xs in proptest::collection::vec(-1e3f64..1e3, 0..50), split in 0usize..50) {
            let split = split.min(xs.len());
            let mut whole = RunningStats::default();
            xs.iter().for_each(|&x| whole.push(x));
            let (mut a, mut b) = (RunningStats::default(), RunningStats::default());
            xs[..split].iter().for_each(|&x| a.push(x));
            xs[split..].iter().for_each(|&x| b.push(x));
            a.merge(&b);
            prop_assert_eq!(a.count(), whole.count());
            prop_assert!((a.mean() - whole.mean()).abs() <= 1e-9 * (1.0 + whole.mean().abs()));
            prop_assert!((a.variance() - whole.variance()).abs() <= 1e-7 * (1.0 + whole.variance()));
            // Two-pass reference for the RMS.
            if !xs.is_empty() {
                let rms = (xs.iter().map(|x| x * x).sum::<f64>() / xs.len() as f64).sqrt();
                prop_assert!((whole.rms() - rms).abs() <= 1e-9 * (1.0 + rms));
            }
        }
    }
}
