//! Per-tick sums for the ensemble average, in memory proportional to the samples added,
//! whatever their tick numbers.
//!
//! `flotilla_core::stats::EnsembleSeries` is a dense vector indexed by instant: right for
//! the in-process simulation, whose ticks are 0..n, but a recording's tick is whatever
//! its file says, and one sample at tick 10⁸ would allocate gigabytes. [`TickSeries`] keeps
//! ticks `0..dense.len()` dense (the usual case: a run from tick 0, every tick present) and
//! lets the dense part grow only while it stays within a constant plus twice the samples
//! added; ticks beyond live in a sorted map. The arithmetic is the core series' (same sums
//! in the same order, same RMS), so the results are bit-identical to it.

use std::collections::BTreeMap;

use flotilla_core::angle::wrap_angle;
use flotilla_core::control::ErrorPosture;
use flotilla_core::stats::RmsTriple;

/// Ticks the dense part may always cover, however few samples: 2 MiB of sums.
const DENSE_FREE: u64 = 65_536;

/// The sum of the error samples at one tick and their number.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Slot {
    sum: [f64; 3],
    count: u64,
}

impl Slot {
    fn add(&mut self, other: &Slot) {
        for (a, b) in self.sum.iter_mut().zip(other.sum) {
            *a += b;
        }
        self.count += other.count;
    }
}

/// Per-tick sums of error samples (x, y, wrapped θ), for mean-per-tick-then-RMS.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TickSeries {
    /// Ticks `0..dense.len()`.
    dense: Vec<Slot>,
    /// Ticks at or above `dense.len()`.
    sparse: BTreeMap<u64, Slot>,
    /// Samples added (summed counts).
    samples: u64,
}

impl TickSeries {
    /// Adds one sample at `tick` (ticks may arrive in any order).
    pub fn add(&mut self, tick: u64, e: &ErrorPosture) {
        self.add_slot(tick, &Slot { sum: [e.x, e.y, wrap_angle(e.theta)], count: 1 });
    }

    fn add_slot(&mut self, tick: u64, slot: &Slot) {
        self.samples = self.samples.saturating_add(slot.count);
        let len = self.dense.len() as u64;
        if tick < len {
            self.dense[tick as usize].add(slot);
            return;
        }
        let room = DENSE_FREE.saturating_add(self.samples.saturating_mul(2));
        if tick < room {
            // Grow the dense part to cover `tick`, and move into it what the map held there.
            let new_len = tick + 1;
            self.dense.resize(new_len as usize, Slot::default());
            let rest = self.sparse.split_off(&new_len);
            for (k, s) in std::mem::replace(&mut self.sparse, rest) {
                self.dense[k as usize] = s;
            }
            self.dense[tick as usize].add(slot);
        } else {
            self.sparse.entry(tick).or_default().add(slot);
        }
    }

    /// Adds another series tick by tick.
    pub fn merge(&mut self, other: &TickSeries) {
        for (tick, slot) in other.slots() {
            self.add_slot(tick, slot);
        }
    }

    fn slots(&self) -> impl Iterator<Item = (u64, &Slot)> + '_ {
        let dense = self.dense.iter().enumerate().map(|(k, s)| (k as u64, s));
        dense.chain(self.sparse.iter().map(|(k, s)| (*k, s))).filter(|(_, s)| s.count > 0)
    }

    /// The mean error at each tick that has samples, in tick order: `(tick, [x, y, θ rad])`.
    pub fn means(&self) -> impl Iterator<Item = (u64, [f64; 3])> + '_ {
        self.slots().map(|(k, s)| {
            let n = s.count as f64;
            (k, [s.sum[0] / n, s.sum[1] / n, s.sum[2] / n])
        })
    }

    /// RMS over time of the per-tick mean, θ in degrees.
    #[must_use]
    pub fn rms(&self) -> RmsTriple {
        flotilla_core::stats::rms_over_time(self.means().map(|(_, m)| m))
    }

    /// Ticks held in memory (dense slots, used or not, plus sparse entries): what the series
    /// costs, at most [`DENSE_FREE`] plus three per sample.
    #[must_use]
    pub fn slots_held(&self) -> usize {
        self.dense.len() + self.sparse.len()
    }
}

#[cfg(test)]
mod tests {
    use flotilla_core::stats::EnsembleSeries;

    use super::*;

    fn e(k: u64) -> ErrorPosture {
        let t = k as f64 * 0.37;
        ErrorPosture { x: t.sin(), y: 0.5 * t.cos(), theta: 4.0 * t.sin() }
    }

    #[test]
    fn equals_the_core_series_bit_for_bit() {
        let (mut ours, mut core) = (TickSeries::default(), EnsembleSeries::default());
        let (mut a, mut b) = (TickSeries::default(), EnsembleSeries::default());
        for k in (0..5000).rev().chain(0..3000) {
            ours.add(k, &e(k));
            core.add(k as usize, &e(k));
            a.add(k / 2, &e(k + 1));
            b.add((k / 2) as usize, &e(k + 1));
        }
        ours.merge(&a);
        core.merge(&b);
        assert_eq!(ours.rms(), core.rms());
        let ours: Vec<_> = ours.means().map(|(k, m)| (k as usize, m)).collect();
        assert_eq!(ours, core.means().collect::<Vec<_>>());
    }

    #[test]
    fn far_ticks_cost_what_they_hold() {
        let mut s = TickSeries::default();
        for tick in [100_000_000, u64::MAX, u64::MAX - 1, 3, 1 << 40] {
            s.add(tick, &e(tick));
        }
        // Ticks 0..=3 dense, the other four in the map.
        assert_eq!(s.slots_held(), 4 + 4);
        let ticks: Vec<u64> = s.means().map(|(k, _)| k).collect();
        assert_eq!(ticks, [3, 100_000_000, 1 << 40, u64::MAX - 1, u64::MAX]);
    }

    #[test]
    fn ticks_beyond_the_dense_part_move_into_it_as_it_grows() {
        let mut s = TickSeries::default();
        s.add(DENSE_FREE + 10, &e(1));
        assert_eq!(s.sparse.len(), 1);
        for k in 0..DENSE_FREE {
            s.add(k, &e(k));
        }
        s.add(DENSE_FREE + 20, &e(2));
        assert!(s.sparse.is_empty(), "moved into the dense part");
        assert_eq!(s.means().count() as u64, DENSE_FREE + 2);
        assert!(s.slots_held() as u64 <= DENSE_FREE + 21);
    }
}
