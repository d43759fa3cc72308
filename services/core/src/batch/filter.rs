//! An EKF follower's filter in four runs at once: [`crate::ekf::DelayedEkf`]'s protocol
//! and arithmetic, lane by lane.
//!
//! The prediction — every tick, and again for every kept tick when a late measurement is
//! replayed — runs in lanes, written out as [`Ekf::predict`] writes it. What comes once a
//! measurement period (the measurement itself, the Kalman correction with its small matrix
//! inverse) runs lane by lane through the scalar [`Ekf`], so it is the same code.

use std::collections::VecDeque;

use nalgebra::Matrix3;

use super::integrate_lanes;
use crate::ekf::{Ekf, EkfConfig, Estimate, LatencyHandling, predicted_covariance};
use crate::lanes::{F64s, LANES, U64s};
use crate::plant::Integrator;
use crate::pose::{Pose, Velocity};
use crate::rng::NoiseStream;
use crate::sensor::{Measurement, MeasurementModel};
use crate::trig::sin_cos_lanes;

/// An estimate in four runs: the pose and its covariance, row-major (kept whole: a
/// Joseph-form correction leaves it only nearly symmetric, and the prediction reads both
/// triangles).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct EstimateLanes {
    pub x: F64s,
    pub y: F64s,
    pub theta: F64s,
    pub p: [F64s; 9],
}

impl EstimateLanes {
    fn lane(&self, lane: usize) -> Estimate {
        let p = self.p.map(|v| v.0[lane]);
        Estimate {
            pose: Pose::new(self.x.0[lane], self.y.0[lane], self.theta.0[lane]),
            covariance: Matrix3::new(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8]),
        }
    }

    fn set_lane(&mut self, lane: usize, estimate: &Estimate) {
        (self.x.0[lane], self.y.0[lane], self.theta.0[lane]) =
            (estimate.pose.x, estimate.pose.y, estimate.pose.theta);
        for (i, p) in self.p.iter_mut().enumerate() {
            p.0[lane] = estimate.covariance[(i / 3, i % 3)];
        }
    }

    /// `if mask { a } else { b }`, lane by lane.
    fn select(mask: U64s, a: &Self, b: &Self) -> Self {
        let mut p = b.p;
        for (out, (pa, pb)) in p.iter_mut().zip(a.p.iter().zip(&b.p)) {
            *out = F64s::select(mask, *pa, *pb);
        }
        Self {
            x: F64s::select(mask, a.x, b.x),
            y: F64s::select(mask, a.y, b.y),
            theta: F64s::select(mask, a.theta, b.theta),
            p,
        }
    }
}

/// A kept tick's command.
#[derive(Debug, Clone, Copy)]
struct Kept {
    tick: u64,
    command: (F64s, F64s),
}

/// One EKF follower's filter, sensor and measurements in flight, in four runs.
pub(super) struct FilterLanes {
    /// The scalar filter of this configuration: the correction and the scalar paths run
    /// on it, restored to a lane's estimate first.
    scalar: Ekf,
    pub estimate: EstimateLanes,
    /// `(sin θ, cos θ)` of the estimated heading, kept with it as [`Ekf`] keeps it.
    pub sin: F64s,
    pub cos: F64s,
    integrator: Integrator,
    dt: f64,
    /// Per-step input variances times `dt²`, as the prediction uses them.
    input_variance_dt2: (f64, f64),
    /// The commands of the last `keep` ticks, a ring: `kept[(oldest + i) % keep]` is the
    /// i-th oldest.
    kept: Vec<Kept>,
    oldest: usize,
    /// The estimates, before their command, of the kept ticks a measurement can be stamped
    /// with (multiples of `period_ticks`), oldest first. [`crate::ekf::DelayedEkf`] keeps an
    /// estimate every tick, but a late measurement only ever starts its replay from its
    /// stamp: keeping the rest (384 bytes a tick) cost more than the step's arithmetic.
    snapshots: VecDeque<(u64, EstimateLanes)>,
    /// Ticks of history kept ([`crate::ekf::DelayedEkf`]: the latency under replay, else 0).
    keep: u64,
    handling: LatencyHandling,
    latency_ticks: u64,
    /// `(delivery tick, stamp, one measurement a lane)`, in delivery order.
    in_flight: VecDeque<(u64, u64, [Measurement; LANES])>,
    model: MeasurementModel,
    period_ticks: u64,
    /// The first multiple of `period_ticks` not before the last tick asked about.
    next_measurement_tick: u64,
    /// The measurement streams, one a lane.
    streams: Vec<NoiseStream>,
}

impl FilterLanes {
    /// The filter of four runs, from each lane's initial estimate (drawn by the caller as
    /// [`crate::sim::FollowerController::new`] draws it) and measurement stream.
    pub fn new(
        config: &EkfConfig,
        integrator: Integrator,
        dt: f64,
        initial: [Pose; LANES],
        streams: Vec<NoiseStream>,
    ) -> Self {
        let mut estimate = EstimateLanes::default();
        let (mut sin, mut cos) = (F64s::default(), F64s::default());
        let mut scalar = None;
        for (lane, pose) in initial.iter().enumerate() {
            let filter = Ekf::new(*pose, config, integrator, dt);
            estimate.set_lane(lane, &filter.estimate());
            (sin.0[lane], cos.0[lane]) = filter.heading_sin_cos();
            scalar.get_or_insert(filter);
        }
        let (sv, sw) = config.process_noise.per_step(dt);
        let keep = if config.latency_handling == LatencyHandling::Replay { config.latency_ticks } else { 0 };
        Self {
            scalar: scalar.unwrap_or_else(|| Ekf::new(Pose::default(), config, integrator, dt)),
            estimate,
            sin,
            cos,
            integrator,
            dt,
            input_variance_dt2: (sv * sv * dt * dt, sw * sw * dt * dt),
            kept: Vec::with_capacity(usize::try_from(keep).unwrap_or(0).min(1 << 16)),
            oldest: 0,
            snapshots: VecDeque::new(),
            keep,
            handling: config.latency_handling,
            latency_ticks: config.latency_ticks,
            in_flight: VecDeque::new(),
            model: config.measurement,
            period_ticks: config.period_ticks,
            next_measurement_tick: 0,
            streams,
        }
    }

    /// The sensor's part of tick `tick` ([`crate::sim::Plant::measure`]): a measurement of
    /// each lane's `truth` (and its leader's pose) when one is due, put in flight.
    pub fn measure(&mut self, tick: u64, truth: impl Fn(usize) -> (Pose, Pose)) {
        if !self.is_measurement_tick(tick) {
            return;
        }
        let measurements: [Measurement; LANES] = std::array::from_fn(|lane| {
            let (own, leader) = truth(lane);
            self.model.measure(&own, &leader, &mut self.streams[lane])
        });
        self.in_flight.push_back((tick + self.latency_ticks, tick, measurements));
    }

    /// The measurements due at `tick`, fused ([`crate::ekf::DelayedEkf::fuse`]).
    #[inline(always)]
    pub fn deliver(&mut self, tick: u64) {
        while self.in_flight.front().is_some_and(|(due, _, _)| *due <= tick) {
            if let Some((_, stamp, measurements)) = self.in_flight.pop_front() {
                self.fuse(tick, stamp, &measurements);
            }
        }
    }

    #[inline(always)]
    fn fuse(&mut self, now: u64, stamp: u64, measurements: &[Measurement; LANES]) {
        if stamp >= now || self.handling == LatencyHandling::Naive {
            for (lane, m) in measurements.iter().enumerate() {
                self.scalar.restore(&self.estimate.lane(lane));
                // A refused correction leaves the lane as it was.
                if self.scalar.correct(m).is_ok() {
                    self.set_lane_from_scalar(lane);
                }
            }
            return;
        }
        // Too old for the history: refused in every lane alike, nothing changes.
        let len = self.kept.len();
        let at = |i: usize, oldest: usize| (oldest + i) % len.max(1);
        let Some(position) = (0..len).position(|i| self.kept[at(i, self.oldest)].tick == stamp) else {
            return;
        };
        let Some(first_snapshot) = self.snapshots.iter().position(|(tick, _)| *tick == stamp) else {
            return;
        };
        let mut replay = self.snapshots[first_snapshot].1;
        let mut corrected = U64s::default();
        for (lane, m) in measurements.iter().enumerate() {
            self.scalar.restore(&replay.lane(lane));
            if self.scalar.correct(m).is_ok() {
                replay.set_lane(lane, &self.scalar.estimate());
                corrected.0[lane] = u64::MAX;
            }
        }
        if corrected.none() {
            return;
        }
        let (mut sin, mut cos) = trig_of(replay.theta);
        // Re-predict to the present, rewriting the kept estimates on the way (the snapshots
        // from the stamp on are the kept ticks' multiples of the period, in order).
        let mut snapshot = first_snapshot;
        for i in position..len {
            let Kept { tick, command } = self.kept[at(i, self.oldest)];
            if let Some((kept_tick, estimate)) = self.snapshots.get_mut(snapshot)
                && *kept_tick == tick
            {
                *estimate = EstimateLanes::select(corrected, &replay, estimate);
                snapshot += 1;
            }
            (replay, sin, cos) = self.predict(&replay, sin, cos, command);
        }
        self.estimate = EstimateLanes::select(corrected, &replay, &self.estimate);
        self.sin = F64s::select(corrected, sin, self.sin);
        self.cos = F64s::select(corrected, cos, self.cos);
    }

    /// Whether `tick` is a multiple of the measurement period, for ticks asked in order
    /// (as the run asks them): the next multiple is kept, so a tick costs a comparison
    /// rather than an integer division.
    #[inline(always)]
    fn is_measurement_tick(&mut self, tick: u64) -> bool {
        while self.next_measurement_tick < tick {
            self.next_measurement_tick = self.next_measurement_tick.saturating_add(self.period_ticks.max(1));
        }
        tick == self.next_measurement_tick
    }

    fn set_lane_from_scalar(&mut self, lane: usize) {
        self.estimate.set_lane(lane, &self.scalar.estimate());
        (self.sin.0[lane], self.cos.0[lane]) = self.scalar.heading_sin_cos();
    }

    /// Records this tick's command and predicts to the next tick
    /// ([`crate::ekf::DelayedEkf::advance`]).
    #[inline(always)]
    pub fn advance(&mut self, tick: u64, command: (F64s, F64s)) {
        // DelayedEkf keeps the ticks `k` with `k + keep ≥ tick + 1`: advanced every tick,
        // that is the last `keep`, so the newest entry replaces the oldest once full.
        if self.keep > 0 {
            let entry = Kept { tick, command };
            if (self.kept.len() as u64) < self.keep {
                self.kept.push(entry);
            } else {
                self.kept[self.oldest] = entry;
                self.oldest = (self.oldest + 1) % self.kept.len();
            }
            if self.is_measurement_tick(tick) {
                self.snapshots.push_back((tick, self.estimate));
            }
            while self.snapshots.front().is_some_and(|(kept, _)| kept + self.keep < tick + 1) {
                self.snapshots.pop_front();
            }
        }
        let current = self.estimate;
        (self.estimate, self.sin, self.cos) = self.predict(&current, self.sin, self.cos, command);
    }

    /// [`Ekf::predict`] in lanes, or lane by lane through the scalar filter where a lane
    /// needs a branch the lanes do not have.
    #[inline(always)]
    fn predict(
        &mut self,
        estimate: &EstimateLanes,
        sin: F64s,
        cos: F64s,
        command: (F64s, F64s),
    ) -> (EstimateLanes, F64s, F64s) {
        if let Some(predicted) = self.predict_lanes(estimate, sin, cos, command) {
            return predicted;
        }
        let mut out = *estimate;
        let (mut out_sin, mut out_cos) = (sin, cos);
        for lane in 0..LANES {
            self.scalar.restore(&estimate.lane(lane));
            self.scalar.predict(Velocity::new(command.0.0[lane], command.1.0[lane]));
            out.set_lane(lane, &self.scalar.estimate());
            (out_sin.0[lane], out_cos.0[lane]) = self.scalar.heading_sin_cos();
        }
        (out, out_sin, out_cos)
    }

    #[inline(always)]
    fn predict_lanes(
        &self,
        estimate: &EstimateLanes,
        s: F64s,
        c: F64s,
        (v, omega): (F64s, F64s),
    ) -> Option<(EstimateLanes, F64s, F64s)> {
        let EstimateLanes { x, y, theta, p } = *estimate;
        let (nx, ny, ntheta) = integrate_lanes(self.integrator, self.dt, (x, y, theta), (s, c), (v, omega))?;
        let variance = (F64s::splat(self.input_variance_dt2.0), F64s::splat(self.input_variance_dt2.1));
        let p = predicted_covariance(&p, (nx - x, ny - y), (s, c), variance);
        let (sin, cos) = sin_cos_lanes(ntheta)?;
        Some((EstimateLanes { x: nx, y: ny, theta: ntheta, p }, sin, cos))
    }
}

/// `(sin θ, cos θ)` of every lane, as [`crate::trig::sin_cos`] gives them.
fn trig_of(theta: F64s) -> (F64s, F64s) {
    sin_cos_lanes(theta).unwrap_or_else(|| {
        let (mut s, mut c) = (F64s::default(), F64s::default());
        for lane in 0..LANES {
            (s.0[lane], c.0[lane]) = crate::trig::sin_cos(theta.0[lane]);
        }
        (s, c)
    })
}

/// [`Estimate::nees`] of `truth` in every lane: the values and which lanes have one, or
/// `None` where a lane's heading error needs wrapping (the caller then takes the scalar
/// path).
#[inline(always)]
pub(super) fn nees_lanes(estimate: &EstimateLanes, truth: (F64s, F64s, F64s)) -> Option<(F64s, U64s)> {
    let (x, y, t) = (truth.0 - estimate.x, truth.1 - estimate.y, truth.2 - estimate.theta);
    if !super::needs_no_wrap(t) {
        return None;
    }
    let p = &estimate.p;
    let (a, b, c) = (p[0], p[1], p[2]);
    let (d, f, g) = (p[4], p[5], p[8]);
    let adj = [d * g - f * f, c * f - b * g, b * f - c * d, a * g - c * c, b * c - a * f, a * d - b * b];
    let det = a * adj[0] + b * adj[1] + c * adj[2];
    let zero = F64s::splat(0.0);
    // Finite: `det − det` is zero (a per-lane `is_finite` was compiled to scalar code).
    let valid = !det.eq(zero) & det.finite_probe().eq(zero);
    let form = adj[0] * x * x
        + adj[3] * y * y
        + adj[5] * t * t
        + F64s::splat(2.0) * (adj[1] * x * y + adj[2] * x * t + adj[4] * y * t);
    Some((form / det, valid))
}

/// [`Estimate::nees`] lane by lane: the values (zero where there is none) and which
/// lanes have one.
pub(super) fn nees_scalar(estimate: &EstimateLanes, truth: impl Fn(usize) -> Pose) -> (F64s, U64s) {
    let (mut value, mut valid) = (F64s::default(), U64s::default());
    for lane in 0..LANES {
        if let Some(n) = estimate.lane(lane).nees(&truth(lane)) {
            (value.0[lane], valid.0[lane]) = (n, u64::MAX);
        }
    }
    (value, valid)
}

/// The estimate of run `lane`, for the scalar control path.
pub(super) fn estimate_of_lane(filter: &FilterLanes, lane: usize) -> (Pose, (f64, f64)) {
    (filter.estimate.lane(lane).pose, (filter.sin.0[lane], filter.cos.0[lane]))
}
