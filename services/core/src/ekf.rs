//! The EKF baseline: the follower's pose estimated by an extended Kalman filter, predicted
//! from its commanded inputs and corrected from a [`MeasurementModel`] at a configurable
//! rate and latency; the stable tracking law then acts on the estimate.
//!
//! Delayed measurements are fused at the time they were taken: the filter keeps its
//! estimates and commands since then, rolls back, corrects and re-predicts to the present
//! (all measurements share one latency, so they arrive in the order they were taken).

use std::collections::VecDeque;

use nalgebra::{Matrix2, Matrix3, SMatrix, SVector, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::angle::{angle_diff, wrap_angle};
use crate::lanes::Real;
use crate::plant::{InputNoise, Integrator};
use crate::pose::{Pose, Velocity};
use crate::sensor::{Measurement, MeasurementModel, range_bearing};

/// Why a correction was refused; the estimate is left exactly as it was.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EkfError {
    /// The measurement holds NaN or infinity.
    #[error("measurement is not finite: {0:?}")]
    NonFinite(Measurement),
    /// The measurement does not match the filter's model.
    #[error("measurement kind does not match the filter's model")]
    WrongKind,
    /// The innovation covariance could not be inverted.
    #[error("innovation covariance is singular")]
    SingularInnovation,
    /// Range–bearing measurement with the follower on top of its leader.
    #[error("range {0} m is too small for a bearing Jacobian")]
    DegenerateRange(f64),
    /// A delayed measurement older than the kept history.
    #[error("measurement of tick {stamp} is older than the kept history (oldest {oldest})")]
    TooOld {
        /// The tick the measurement was taken at.
        stamp: u64,
        /// The oldest tick still kept.
        oldest: u64,
    },
}

/// What the filter does with a measurement that arrives late.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LatencyHandling {
    /// Fuse it at the time it was taken: roll back, correct, re-predict to now.
    #[default]
    Replay,
    /// Fuse it as if it were taken now: the stale fix drags the estimate back to where
    /// the robot was ("the leader robot has moved": the hysteresis the paper describes).
    Naive,
}

/// Configuration of an EKF follower's filter (time already converted to ticks).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EkfConfig {
    /// What is measured, with its noise.
    pub measurement: MeasurementModel,
    /// A measurement is taken every `period_ticks` ticks (≥ 1).
    pub period_ticks: u64,
    /// A measurement taken at tick `m` reaches the filter at tick `m + latency_ticks`.
    pub latency_ticks: u64,
    /// How a late measurement is fused.
    pub latency_handling: LatencyHandling,
    /// The filter's model of the input noise (usually the true one).
    pub process_noise: InputNoise,
    /// Standard deviation of the initial estimate on x and y, metres.
    pub initial_sigma_xy: f64,
    /// Standard deviation of the initial estimate on θ, radians.
    pub initial_sigma_theta: f64,
}

/// A pose estimate with its covariance (order x, y, θ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// The estimated pose.
    pub pose: Pose,
    /// Its covariance.
    pub covariance: Matrix3<f64>,
}

impl Estimate {
    /// Normalised estimation error squared of `truth` under this estimate (χ², 3 dof, when
    /// the filter is consistent). `None` when the covariance is singular.
    #[must_use]
    pub fn nees(&self, truth: &Pose) -> Option<f64> {
        let e = Vector3::new(
            truth.x - self.pose.x,
            truth.y - self.pose.y,
            angle_diff(truth.theta, self.pose.theta),
        );
        // eᵀ P⁻¹ e = eᵀ adj(P) e / det P for the symmetric 3 × 3 covariance.
        let p = &self.covariance;
        let (a, b, c) = (p[(0, 0)], p[(0, 1)], p[(0, 2)]);
        let (d, f, g) = (p[(1, 1)], p[(1, 2)], p[(2, 2)]);
        let adj = [d * g - f * f, c * f - b * g, b * f - c * d, a * g - c * c, b * c - a * f, a * d - b * b];
        let det = a * adj[0] + b * adj[1] + c * adj[2];
        if det == 0.0 || !det.is_finite() {
            return None;
        }
        let (x, y, t) = (e.x, e.y, e.z);
        let form = adj[0] * x * x
            + adj[3] * y * y
            + adj[5] * t * t
            + 2.0 * (adj[1] * x * y + adj[2] * x * t + adj[4] * y * t);
        Some(form / det)
    }
}

/// A single-tick EKF over a follower's pose.
#[derive(Debug, Clone)]
pub struct Ekf {
    state: Vector3<f64>,
    /// `(sin θ, cos θ)` of the estimated heading, kept with it: the tracking law's error
    /// and the next prediction both need it.
    heading_trig: (f64, f64),
    covariance: Matrix3<f64>,
    integrator: Integrator,
    dt: f64,
    /// Per-step input noise variances `(σ_v², σ_ω²)`.
    input_variance: (f64, f64),
    measurement: MeasurementModel,
}

impl Ekf {
    /// A filter starting at `initial` with diagonal covariance from `config`.
    #[must_use]
    pub fn new(initial: Pose, config: &EkfConfig, integrator: Integrator, dt: f64) -> Self {
        let (sv, sw) = config.process_noise.per_step(dt);
        let (pxy, pth) = (config.initial_sigma_xy.powi(2), config.initial_sigma_theta.powi(2));
        Self {
            state: Vector3::new(initial.x, initial.y, initial.theta),
            heading_trig: initial.heading_sin_cos(),
            covariance: Matrix3::from_diagonal(&Vector3::new(pxy, pxy, pth)),
            integrator,
            dt,
            input_variance: (sv * sv, sw * sw),
            measurement: config.measurement,
        }
    }

    /// The current estimate.
    #[must_use]
    pub fn estimate(&self) -> Estimate {
        Estimate { pose: Pose::new(self.state.x, self.state.y, self.state.z), covariance: self.covariance }
    }

    /// `(sin θ, cos θ)` of the estimated heading (`estimate().pose.heading_sin_cos()`).
    #[must_use]
    pub fn heading_sin_cos(&self) -> (f64, f64) {
        self.heading_trig
    }

    fn set_state(&mut self, x: f64, y: f64, theta: f64) {
        self.state = Vector3::new(x, y, theta);
        self.heading_trig = crate::trig::sin_cos(theta);
    }

    pub(crate) fn restore(&mut self, estimate: &Estimate) {
        self.set_state(estimate.pose.x, estimate.pose.y, estimate.pose.theta);
        self.covariance = estimate.covariance;
    }

    /// Predicts one step ahead under the commanded input.
    pub fn predict(&mut self, command: Velocity) {
        let pose = Pose { x: self.state.x, y: self.state.y, theta: self.state.z };
        let (s, c) = self.heading_trig;
        let next = self.integrator.step_with_trig(&pose, s, c, command, self.dt);
        let (dx, dy) = (next.x - pose.x, next.y - pose.y);
        // P ← F P Fᵀ + G M Gᵀ, written out: ∂f/∂θ is (−Δy, Δx) for both the Euler step and
        // the exact arc, so F is the identity plus that column, and G M Gᵀ has the input
        // variances along (dt cos θ, dt sin θ, 0) and (0, 0, dt). Only the upper triangle is
        // computed and mirrored, so the covariance stays exactly symmetric.
        let p = &self.covariance;
        let row_major = std::array::from_fn(|i| p[(i / 3, i % 3)]);
        let dt = self.dt;
        let variance = (self.input_variance.0 * dt * dt, self.input_variance.1 * dt * dt);
        let q = predicted_covariance(&row_major, (dx, dy), (s, c), variance);
        self.covariance = Matrix3::new(q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], q[8]);
        self.set_state(next.x, next.y, next.theta);
    }

    /// Corrects the estimate with a measurement taken now. On error nothing changes.
    pub fn correct(&mut self, measurement: &Measurement) -> Result<(), EkfError> {
        match (*measurement, self.measurement) {
            (Measurement::Pose(z), MeasurementModel::Pose { sigma_xy, sigma_theta }) => {
                if !z.is_finite() {
                    return Err(EkfError::NonFinite(*measurement));
                }
                let innovation =
                    Vector3::new(z.x - self.state.x, z.y - self.state.y, angle_diff(z.theta, self.state.z));
                let r = Matrix3::from_diagonal(&Vector3::new(
                    sigma_xy.powi(2),
                    sigma_xy.powi(2),
                    sigma_theta.powi(2),
                ));
                self.update(innovation, Matrix3::identity(), r)
            }
            (
                Measurement::RangeBearing { range, bearing, leader },
                MeasurementModel::RangeBearing { sigma_range, sigma_bearing },
            ) => {
                if !(range.is_finite() && bearing.is_finite() && leader.is_finite()) {
                    return Err(EkfError::NonFinite(*measurement));
                }
                let pose = Pose { x: self.state.x, y: self.state.y, theta: self.state.z };
                let (r_hat, b_hat) = range_bearing(&pose, &leader);
                if r_hat < 1e-9 {
                    return Err(EkfError::DegenerateRange(r_hat));
                }
                let (dx, dy) = (leader.x - pose.x, leader.y - pose.y);
                let q = r_hat * r_hat;
                let h = SMatrix::<f64, 2, 3>::new(-dx / r_hat, -dy / r_hat, 0.0, dy / q, -dx / q, -1.0);
                let innovation = Vector2::new(range - r_hat, angle_diff(bearing, b_hat));
                let r = Matrix2::new(sigma_range.powi(2), 0.0, 0.0, sigma_bearing.powi(2));
                self.update(innovation, h, r)
            }
            _ => Err(EkfError::WrongKind),
        }
    }

    /// The Kalman update in Joseph form (keeps the covariance symmetric and positive).
    fn update<const D: usize>(
        &mut self,
        innovation: SVector<f64, D>,
        h: SMatrix<f64, D, 3>,
        r: SMatrix<f64, D, D>,
    ) -> Result<(), EkfError> {
        let s = h * self.covariance * h.transpose() + r;
        let s_inv = s.try_inverse().ok_or(EkfError::SingularInnovation)?;
        let k = self.covariance * h.transpose() * s_inv;
        let i_kh = Matrix3::identity() - k * h;
        let state = self.state + k * innovation;
        self.covariance = i_kh * self.covariance * i_kh.transpose() + k * r * k.transpose();
        self.set_state(state.x, state.y, wrap_angle(state.z));
        Ok(())
    }
}

/// The prediction's covariance `F P Fᵀ + G M Gᵀ` for a step that moved the pose by
/// `(dx, dy)` from heading `(sin θ, cos θ)`, with the input variances times `dt²`; `p`
/// and the result row-major. One source for a filter and for four in lanes
/// (`batch/filter.rs`), so both give the same bits.
#[inline(always)]
pub(crate) fn predicted_covariance<R: Real>(
    p: &[R; 9],
    (dx, dy): (R, R),
    (s, c): (R, R),
    (mv, mw): (R, R),
) -> [R; 9] {
    let (a, b) = (-dy, dx);
    // F P: rows 0 and 1 gain a and b times row 2.
    let fp0 = [p[0] + a * p[6], p[1] + a * p[7], p[2] + a * p[8]];
    let fp1 = [p[3] + b * p[6], p[4] + b * p[7], p[5] + b * p[8]];
    let p00 = fp0[0] + a * fp0[2] + mv * c * c;
    let p01 = fp0[1] + b * fp0[2] + mv * c * s;
    let p02 = fp0[2];
    let p11 = fp1[1] + b * fp1[2] + mv * s * s;
    let p12 = fp1[2];
    let p22 = p[8] + mw;
    [p00, p01, p02, p01, p11, p12, p02, p12, p22]
}

/// A measurement with the tick it was taken at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedMeasurement {
    /// The tick the measurement describes.
    pub stamp: u64,
    /// The measurement.
    pub measurement: Measurement,
}

#[derive(Debug, Clone, Copy)]
struct HistoryEntry {
    tick: u64,
    /// The estimate at `tick`, before the command of `tick` was applied.
    estimate: Estimate,
    /// The command applied from `tick` to `tick + 1`.
    command: Velocity,
}

/// An [`Ekf`] that fuses measurements arriving up to `latency` ticks late.
#[derive(Debug, Clone)]
pub struct DelayedEkf {
    filter: Ekf,
    history: VecDeque<HistoryEntry>,
    latency: u64,
    handling: LatencyHandling,
}

impl DelayedEkf {
    /// A delayed filter around `filter`, for measurements `latency` ticks late.
    #[must_use]
    pub fn new(filter: Ekf, latency: u64, handling: LatencyHandling) -> Self {
        let kept = if handling == LatencyHandling::Replay { latency } else { 0 };
        let capacity = usize::try_from(kept).unwrap_or(usize::MAX).saturating_add(2).min(1 << 16);
        Self { filter, history: VecDeque::with_capacity(capacity), latency: kept, handling }
    }

    /// The current estimate.
    #[must_use]
    pub fn estimate(&self) -> Estimate {
        self.filter.estimate()
    }

    /// `(sin θ, cos θ)` of the estimated heading.
    #[must_use]
    pub fn heading_sin_cos(&self) -> (f64, f64) {
        self.filter.heading_sin_cos()
    }

    /// Fuses a measurement taken at `stamp` into the estimate of tick `now`. On error the
    /// estimate and history are unchanged.
    pub fn fuse(&mut self, now: u64, m: &StampedMeasurement) -> Result<(), EkfError> {
        if m.stamp >= now || self.handling == LatencyHandling::Naive {
            return self.filter.correct(&m.measurement);
        }
        let position = self.history.iter().position(|h| h.tick == m.stamp).ok_or(EkfError::TooOld {
            stamp: m.stamp,
            oldest: self.history.front().map_or(now, |h| h.tick),
        })?;
        let mut replay = self.filter.clone();
        replay.restore(&self.history[position].estimate);
        replay.correct(&m.measurement)?;
        // Re-predict to the present, rewriting the estimates kept on the way.
        let mut rewritten = Vec::with_capacity(self.history.len() - position);
        for entry in self.history.range(position..) {
            rewritten.push(replay.estimate());
            replay.predict(entry.command);
        }
        for (entry, estimate) in self.history.range_mut(position..).zip(rewritten) {
            entry.estimate = estimate;
        }
        self.filter = replay;
        Ok(())
    }

    /// Records the command chosen at tick `now` and predicts the estimate to `now + 1`.
    pub fn advance(&mut self, now: u64, command: Velocity) {
        if self.latency > 0 {
            self.history.push_back(HistoryEntry { tick: now, estimate: self.filter.estimate(), command });
            while self.history.front().is_some_and(|h| h.tick + self.latency < now + 1) {
                self.history.pop_front();
            }
        }
        self.filter.predict(command);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::NoiseScaling;

    fn config(measurement: MeasurementModel) -> EkfConfig {
        EkfConfig {
            measurement,
            period_ticks: 1,
            latency_ticks: 0,
            latency_handling: LatencyHandling::Replay,
            process_noise: InputNoise { sigma_v: 0.01, sigma_omega: 0.01, scaling: NoiseScaling::PerStep },
            initial_sigma_xy: 0.01,
            initial_sigma_theta: 0.01,
        }
    }

    #[test]
    fn predict_grows_covariance_along_heading() {
        let c = config(MeasurementModel::Pose { sigma_xy: 0.01, sigma_theta: 0.01 });
        let mut f = Ekf::new(Pose::default(), &c, Integrator::Euler, 0.1);
        let p0 = f.estimate().covariance;
        f.predict(Velocity::new(1.0, 0.0));
        let e = f.estimate();
        assert!((e.pose.x - 0.1).abs() < 1e-15);
        // x variance grows by (dt σ_v)²; y by (Δx)² σ_θ² through the heading coupling.
        assert!((e.covariance[(0, 0)] - (p0[(0, 0)] + (0.1f64 * 0.01).powi(2))).abs() < 1e-15);
        assert!((e.covariance[(1, 1)] - (p0[(1, 1)] + 0.01 * 0.01 * 0.1 * 0.1)).abs() < 1e-15);
        assert!((e.covariance[(1, 2)] - 0.1 * p0[(2, 2)]).abs() < 1e-15);
    }

    /// The prediction and the NEES are written out by hand for speed: they must equal the
    /// matrix formulas they replace, `F P Fᵀ + G M Gᵀ` and `eᵀ P⁻¹ e`, to rounding.
    #[test]
    fn written_out_prediction_and_nees_equal_the_matrix_formulas() {
        let c = config(MeasurementModel::Pose { sigma_xy: 0.01, sigma_theta: 0.01 });
        for (i, integrator) in [Integrator::Euler, Integrator::ExactArc].into_iter().enumerate() {
            let mut f = Ekf::new(Pose::new(0.3, -0.2, 0.7 + i as f64), &c, integrator, 0.05);
            for k in 0..40 {
                let before = f.estimate();
                let u = Velocity::new(0.3 + 0.01 * f64::from(k), 0.4 - 0.03 * f64::from(k));
                f.predict(u);
                let (s, co) = before.pose.theta.sin_cos();
                let after = f.estimate();
                let (dx, dy) = (after.pose.x - before.pose.x, after.pose.y - before.pose.y);
                let jf = Matrix3::new(1.0, 0.0, -dy, 0.0, 1.0, dx, 0.0, 0.0, 1.0);
                let g = SMatrix::<f64, 3, 2>::new(0.05 * co, 0.0, 0.05 * s, 0.0, 0.0, 0.05);
                let m = Matrix2::new(f.input_variance.0, 0.0, 0.0, f.input_variance.1);
                let want = jf * before.covariance * jf.transpose() + g * m * g.transpose();
                let scale = want.abs().max();
                assert!((after.covariance - want).abs().max() <= 1e-14 * scale, "step {k}");
                assert_eq!(after.covariance, after.covariance.transpose(), "exactly symmetric");
                let truth = Pose::new(after.pose.x + 0.01, after.pose.y - 0.02, after.pose.theta + 0.003);
                let e = Vector3::new(0.01, -0.02, 0.003);
                let inv = after.covariance.try_inverse().unwrap();
                let nees = (e.transpose() * inv * e)[(0, 0)];
                let ours = after.nees(&truth).unwrap();
                assert!((ours - nees).abs() <= 1e-9 * nees, "step {k}: {ours} against {nees}");
            }
        }
        let singular = Estimate { pose: Pose::default(), covariance: Matrix3::zeros() };
        assert_eq!(singular.nees(&Pose::new(1.0, 0.0, 0.0)), None);
        let nan = Estimate { pose: Pose::default(), covariance: Matrix3::from_element(f64::NAN) };
        assert_eq!(nan.nees(&Pose::default()), None);
    }

    #[test]
    fn pose_correction_is_the_weighted_mean() {
        // Equal prior and measurement variance: the update lands half way.
        let c = config(MeasurementModel::Pose { sigma_xy: 0.01, sigma_theta: 0.01 });
        let mut f = Ekf::new(Pose::default(), &c, Integrator::Euler, 0.1);
        f.correct(&Measurement::Pose(Pose::new(0.02, -0.02, 0.01))).unwrap();
        let e = f.estimate();
        assert!(
            (e.pose.x - 0.01).abs() < 1e-12
                && (e.pose.y + 0.01).abs() < 1e-12
                && (e.pose.theta - 0.005).abs() < 1e-12
        );
        assert!((e.covariance[(0, 0)] - 0.5e-4).abs() < 1e-15);
    }

    #[test]
    fn heading_innovation_is_wrapped() {
        let c = config(MeasurementModel::Pose { sigma_xy: 0.01, sigma_theta: 0.01 });
        let mut f = Ekf::new(Pose::new(0.0, 0.0, 3.1), &c, Integrator::Euler, 0.1);
        f.correct(&Measurement::Pose(Pose::new(0.0, 0.0, -3.1))).unwrap();
        // Half way across ±π, not through zero.
        assert!(f.estimate().pose.theta.abs() > 3.1, "{:?}", f.estimate().pose);
    }

    #[test]
    fn bad_measurements_change_nothing() {
        let c = config(MeasurementModel::RangeBearing { sigma_range: 0.01, sigma_bearing: 0.01 });
        let mut f = Ekf::new(Pose::default(), &c, Integrator::Euler, 0.1);
        let before = f.estimate();
        let nan =
            Measurement::RangeBearing { range: f64::NAN, bearing: 0.0, leader: Pose::new(1.0, 0.0, 0.0) };
        assert!(matches!(f.correct(&nan), Err(EkfError::NonFinite(_))));
        assert!(matches!(f.correct(&Measurement::Pose(Pose::default())), Err(EkfError::WrongKind)));
        let on_top = Measurement::RangeBearing { range: 0.0, bearing: 0.0, leader: Pose::default() };
        assert!(matches!(f.correct(&on_top), Err(EkfError::DegenerateRange(_))));
        assert_eq!(f.estimate(), before);
    }

    #[test]
    fn range_bearing_jacobian_matches_finite_difference() {
        let leader = Pose::new(1.0, 0.5, 0.2);
        let p = Pose::new(0.1, -0.2, 0.7);
        let (r0, b0) = range_bearing(&p, &leader);
        let (dx, dy) = (leader.x - p.x, leader.y - p.y);
        let q = dx * dx + dy * dy;
        let analytic = [[-dx / r0, -dy / r0, 0.0], [dy / q, -dx / q, -1.0]];
        let h = 1e-7;
        for (j, delta) in [[h, 0.0, 0.0], [0.0, h, 0.0], [0.0, 0.0, h]].iter().enumerate() {
            let (r1, b1) =
                range_bearing(&Pose::new(p.x + delta[0], p.y + delta[1], p.theta + delta[2]), &leader);
            assert!(((r1 - r0) / h - analytic[0][j]).abs() < 1e-6);
            assert!((angle_diff(b1, b0) / h - analytic[1][j]).abs() < 1e-6);
        }
    }

    #[test]
    fn delayed_fusion_equals_fusing_on_time() {
        // Fusing a measurement L ticks late, with replay, gives the estimate that fusing it
        // on time and predicting L steps would have given.
        let c = config(MeasurementModel::Pose { sigma_xy: 0.01, sigma_theta: 0.01 });
        let commands: Vec<Velocity> = (0..10).map(|k| Velocity::new(0.3, 0.01 * f64::from(k))).collect();
        let z = StampedMeasurement { stamp: 3, measurement: Measurement::Pose(Pose::new(0.1, 0.01, 0.02)) };

        let mut on_time = Ekf::new(Pose::default(), &c, Integrator::Euler, 0.1);
        for (k, u) in commands.iter().enumerate() {
            if k == 3 {
                on_time.correct(&z.measurement).unwrap();
            }
            on_time.predict(*u);
        }

        let mut late = DelayedEkf::new(
            Ekf::new(Pose::default(), &c, Integrator::Euler, 0.1),
            4,
            LatencyHandling::Replay,
        );
        for (k, u) in commands.iter().enumerate() {
            let k = k as u64;
            if k == 7 {
                late.fuse(k, &z).unwrap();
            }
            late.advance(k, *u);
        }
        let (a, b) = (on_time.estimate(), late.estimate());
        assert!(a.pose.distance_to(&b.pose) < 1e-14 && (a.pose.theta - b.pose.theta).abs() < 1e-14);
        assert!((a.covariance - b.covariance).abs().max() < 1e-18);
        // Older than the history: refused, estimate unchanged.
        let before = late.estimate();
        let stale = StampedMeasurement { stamp: 0, ..z };
        assert!(matches!(late.fuse(10, &stale), Err(EkfError::TooOld { .. })));
        assert_eq!(late.estimate(), before);
    }
}
