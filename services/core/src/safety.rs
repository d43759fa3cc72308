//! Separation between robots, and a safety filter that keeps it: a control barrier
//! function on each unicycle's projected point, solved exactly as a 2-D quadratic program.
//!
//! The filter follows the construction behind the Robotarium's
//! `create_unicycle_barrier_certificate`, derived afresh here. A unicycle cannot move
//! sideways, but the point `p = (x + l cos θ, y + l sin θ)` a distance `l > 0` ahead of
//! its axle can move in any direction: `ṗ = R(θ)·(v, l ω)`, an invertible map of the
//! inputs. The filter therefore works on the velocity `u = ṗ` of that point. For a
//! neighbour `j`, `h = ‖pᵢ − pⱼ‖² − D²` with `D = 2r + 2l`; since each centre is `l` from
//! its projected point, the triangle inequality gives `‖cᵢ − cⱼ‖ ≥ ‖pᵢ − pⱼ‖ − 2l ≥ 2r`
//! whenever `h ≥ 0`. Requiring `ḣ ≥ −γ h` keeps `h` non-negative: `h` may approach zero
//! no faster than `e^{−γt}`. See [`SafetyFilter::filter`] for the constraints, and why a
//! receding neighbour's velocity earns no credit.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::control::VelocityLimits;
use crate::pose::{Pose, Velocity};

/// The finite points' indices sorted by `(x, index)`: a total order, hence deterministic.
fn sorted_by_x(points: &[(f64, f64)]) -> Vec<usize> {
    let mut order: Vec<usize> =
        (0..points.len()).filter(|&k| points[k].0.is_finite() && points[k].1.is_finite()).collect();
    order.sort_unstable_by(|&a, &b| points[a].0.total_cmp(&points[b].0).then(a.cmp(&b)));
    order
}

/// `‖q − p‖²` as `dx² + dy²`; the same value whichever point comes first (negation is
/// exact), which the sweeps' pruning and the tie rules rely on.
fn squared_distance(p: (f64, f64), q: (f64, f64)) -> f64 {
    let (dx, dy) = (q.0 - p.0, q.1 - p.1);
    dx * dx + dy * dy
}

/// The closest pair of points: `(i, j, distance)` with `i < j`, or `None` for fewer than
/// two (finite) points.
///
/// Points with a non-finite coordinate are skipped (they have no meaningful distance).
/// Among pairs at the same distance (equal `dx² + dy²` in floating point) the
/// lexicographically smallest `(i, j)` is returned, so the answer does not depend on the
/// sweep order. A sweep over the points sorted by `x`, cut off as soon as the `x` gap
/// alone exceeds the best distance so far: O(n log n) for a spread-out fleet, O(n²) only
/// when every point shares one `x`. Allocates one index vector.
#[must_use]
pub fn closest_pair(points: &[(f64, f64)]) -> Option<(usize, usize, f64)> {
    let order = sorted_by_x(points);
    let mut best: Option<(usize, usize, f64)> = None; // (i, j, d²)
    for (k, &a) in order.iter().enumerate() {
        for &b in &order[k + 1..] {
            let dx = points[b].0 - points[a].0;
            // `dx² + dy² ≥ dx²` survives rounding, and later points have larger `dx`, so
            // nothing further can equal the best, let alone beat it.
            if best.is_some_and(|(_, _, d2)| dx * dx > d2) {
                break;
            }
            let d2 = squared_distance(points[a], points[b]);
            let key = (a.min(b), a.max(b));
            if best.is_none_or(|(i, j, best_d2)| d2 < best_d2 || (d2 == best_d2 && key < (i, j))) {
                best = Some((key.0, key.1, d2));
            }
        }
    }
    best.map(|(i, j, d2)| (i, j, d2.sqrt()))
}

/// Every pair `(i, j, distance)`, `i < j`, closer than `radius` (`dx² + dy² < radius²` in
/// floating point), sorted by `(i, j)`, into `out` (cleared first).
///
/// Non-finite points are skipped, as in [`closest_pair`], with the same sweep cut off at
/// an `x` gap of `radius`. A NaN or non-positive radius gives no pairs.
pub fn pairs_within(points: &[(f64, f64)], radius: f64, out: &mut Vec<(usize, usize, f64)>) {
    out.clear();
    if radius.is_nan() || radius <= 0.0 {
        return;
    }
    let r2 = radius * radius;
    let order = sorted_by_x(points);
    for (k, &a) in order.iter().enumerate() {
        for &b in &order[k + 1..] {
            let dx = points[b].0 - points[a].0;
            if dx * dx >= r2 {
                break;
            }
            let d2 = squared_distance(points[a], points[b]);
            if d2 < r2 {
                out.push((a.min(b), a.max(b), d2.sqrt()));
            }
        }
    }
    // Keys are unique, so the unstable sort is deterministic.
    out.sort_unstable_by_key(|&(i, j, _)| (i, j));
}

/// Parameters of the barrier-certificate safety filter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BarrierConfig {
    /// `r`, metres: robot centres must stay at least `2r` apart.
    pub safety_radius: f64,
    /// `l > 0`, metres: how far ahead of the axle the steered point lies. Smaller keeps
    /// the guarantee tighter to the body but makes turning (`ω = u_⊥ / l`) more aggressive.
    pub projection_distance: f64,
    /// `γ`, 1/s: the barrier gain; `h` may decay no faster than `e^{−γt}`.
    pub gamma: f64,
    /// Metres: neighbours whose centres are farther than this are ignored.
    pub sensing_radius: f64,
    /// At most this many nearest neighbours are constrained against (bounds the QP).
    pub max_neighbours: usize,
}

impl Default for BarrierConfig {
    /// `r = 0.05`, `l = 0.03`, `γ = 10`, sensing radius 1 m, 8 neighbours.
    fn default() -> Self {
        Self {
            safety_radius: 0.05,
            projection_distance: 0.03,
            gamma: 10.0,
            sensing_radius: 1.0,
            max_neighbours: 8,
        }
    }
}

/// Why a barrier configuration was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BarrierConfigError {
    /// A parameter is NaN or infinite.
    #[error("barrier parameter {name} must be finite, got {value}")]
    NotFinite {
        /// The parameter's field name.
        name: &'static str,
        /// The offending value.
        value: f64,
    },
    /// A parameter is outside its range.
    #[error("barrier parameter {name} must be {requirement}, got {value}")]
    OutOfRange {
        /// The parameter's field name.
        name: &'static str,
        /// The offending value.
        value: f64,
        /// What it must satisfy.
        requirement: &'static str,
    },
    /// The sensing radius does not exceed `2r + 4l`.
    #[error("sensing radius {sensing_radius} m must exceed 2r + 4l = {minimum} m")]
    SensingTooShort {
        /// The configured sensing radius.
        sensing_radius: f64,
        /// `2r + 4l`.
        minimum: f64,
    },
    /// `max_neighbours` is zero.
    #[error("max_neighbours must be at least 1")]
    NoNeighbours,
}

impl BarrierConfig {
    /// Checks every parameter is finite, `r ≥ 0`, `l > 0`, `γ > 0`, `max_neighbours ≥ 1`
    /// and the sensing radius exceeds `2r + 4l = D + 2l`.
    ///
    /// The sensing bound is `D + 2l` rather than `D`: projected points can be up to `2l`
    /// closer than the centres, so only then does every neighbour enter the filter's view
    /// while its `h` is still non-negative.
    pub fn validate(&self) -> Result<(), BarrierConfigError> {
        let Self { safety_radius: r, projection_distance: l, gamma, sensing_radius, .. } = *self;
        for (name, value) in [
            ("safety_radius", r),
            ("projection_distance", l),
            ("gamma", gamma),
            ("sensing_radius", sensing_radius),
        ] {
            if !value.is_finite() {
                return Err(BarrierConfigError::NotFinite { name, value });
            }
        }
        let out = |name, value, requirement| Err(BarrierConfigError::OutOfRange { name, value, requirement });
        if r < 0.0 {
            return out("safety_radius", r, "non-negative");
        }
        if l <= 0.0 {
            return out("projection_distance", l, "positive");
        }
        if gamma <= 0.0 {
            return out("gamma", gamma, "positive");
        }
        let minimum = 2.0 * r + 4.0 * l;
        if sensing_radius <= minimum {
            return Err(BarrierConfigError::SensingTooShort { sensing_radius, minimum });
        }
        if self.max_neighbours == 0 {
            return Err(BarrierConfigError::NoNeighbours);
        }
        Ok(())
    }
}

/// What the filter knows of another robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Its pose.
    pub pose: Pose,
    /// Its last applied velocity, assumed held over the step (it may run no filter).
    pub velocity: Velocity,
}

/// How the filter treated the nominal command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FilterOutcome {
    /// The nominal command was kept (no constraint active).
    Unchanged,
    /// The command was changed as little as possible to keep every pair safe.
    Adjusted,
    /// The constraints conflict (or an input was non-finite): the robot brakes to a stop.
    Brake,
}

/// A filtered command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Filtered {
    /// The command to apply.
    pub command: Velocity,
    /// How it relates to the nominal command.
    pub outcome: FilterOutcome,
    /// The smallest centre distance to any considered neighbour (infinite if none).
    pub nearest: f64,
}

/// One constraint `a·u ≥ b` on the projected point's velocity `u`.
#[derive(Debug, Clone, Copy)]
struct HalfPlane {
    a: [f64; 2],
    b: f64,
}

impl HalfPlane {
    /// Satisfied up to a relative tolerance: the rounding of `a·u − b` is a few ulps of
    /// the terms' magnitudes, and a candidate built on this very line must pass. NaN fails.
    fn holds(&self, u: [f64; 2]) -> bool {
        let (t0, t1) = (self.a[0] * u[0], self.a[1] * u[1]);
        t0 + t1 - self.b >= -1e-12 * (t0.abs() + t1.abs() + self.b.abs())
    }
}

/// The barrier-certificate safety filter of one robot, with reusable scratch space: after
/// the first calls have grown it, filtering allocates nothing.
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    config: BarrierConfig,
    limits: VelocityLimits,
    /// `(centre distance, index)` of the neighbours in range.
    near: Vec<(f64, usize)>,
    constraints: Vec<HalfPlane>,
}

impl SafetyFilter {
    /// A filter, after [`BarrierConfig::validate`].
    pub fn new(config: BarrierConfig) -> Result<Self, BarrierConfigError> {
        config.validate()?;
        Ok(Self { config, limits: VelocityLimits::NONE, near: Vec::new(), constraints: Vec::new() })
    }

    /// This filter with the robot's input bounds `|v| ≤ v_max`, `|ω| ≤ ω_max` added to the
    /// QP (infinite: no bound on that axis, the default). Pass the actuator's limits.
    ///
    /// Without them the exact optimum is unbounded: a robot wedged between nearly parallel
    /// constraints may be asked for hundreds of rad/s, which saturating motors then cut,
    /// breaking the guarantee, and which no discrete step follows. In `u` the bounds are
    /// four more half-planes, `±(cos θ, sin θ)·u ≤ v_max` and `±(−sin θ, cos θ)·u ≤ l ω_max`,
    /// so the solution stays exact and within the limits; a nominal command beyond them is
    /// clamped axis by axis ([`FilterOutcome::Adjusted`]).
    pub fn with_limits(mut self, limits: VelocityLimits) -> Result<Self, BarrierConfigError> {
        for (name, value) in [("v_max", limits.v_max), ("omega_max", limits.omega_max)] {
            if value.is_nan() || value <= 0.0 {
                return Err(BarrierConfigError::OutOfRange { name, value, requirement: "positive" });
            }
        }
        self.limits = limits;
        Ok(self)
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &BarrierConfig {
        &self.config
    }

    /// The input bounds of the QP ([`VelocityLimits::NONE`] unless set by
    /// [`SafetyFilter::with_limits`]).
    #[must_use]
    pub fn limits(&self) -> &VelocityLimits {
        &self.limits
    }

    /// The command closest to `nominal` that keeps this robot (at `own`) safe from
    /// `others`: every other robot, in a fixed order (the caller's robot order, this robot
    /// excluded) so that distance ties resolve the same way every time.
    ///
    /// The neighbours are those with finite pose and velocity whose centres lie within the
    /// sensing radius, at most `max_neighbours` of them, nearest first (ties by index).
    /// Each contributes `2(pᵢ − pⱼ)ᵀ(u − ṗⱼ) ≥ −γ hᵢⱼ`, that is `aⱼᵀu ≥ bⱼ` with
    /// `aⱼ = 2(pᵢ − pⱼ)`, `bⱼ = −γ hᵢⱼ + max(aⱼᵀṗⱼ, 0)`, `ṗⱼ` from its last applied
    /// velocity: the filter does not count on neighbours to cooperate (the leader runs no
    /// filter), so an approaching neighbour is compensated in full.
    ///
    /// A receding neighbour earns no credit (the `max`). With credit, two filtered robots
    /// that both escaped at one tick would each see the other escaping and both approach
    /// at the next, taking the same margin twice: a period-two chatter that breaks the
    /// barrier between ticks. Without it, each filtered robot guarantees its own share,
    /// `aⱼᵀu ≥ −γ hᵢⱼ` (a braking one too, while `h ≥ 0`), so a filtered pair has
    /// `ḣ ≥ −2γ h` whatever the other's lag, and a forward-Euler tick keeps
    /// `h_{k+1} ≥ (1 − 2γ dt) h_k ≥ 0` for `dt < 1/(2γ)`, up to the `O(l (ω dt)²)`
    /// curvature of the step (hence [`SafetyFilter::with_limits`]).
    ///
    /// The objective `‖u − u_nom‖²`, `u_nom = R(θ)(v_nom, l ω_nom)`, equals
    /// `(v − v_nom)² + l²(ω − ω_nom)²` since `R(θ)` is a rotation.
    ///
    /// The QP is solved exactly: the optimum of a convex quadratic over half-planes in the
    /// plane is the unconstrained optimum, the projection of it onto one active line, or a
    /// vertex where two lines meet (the projection onto the active set's intersection). All
    /// these candidates are tried in a fixed order (nominal; projections in neighbour
    /// order; vertices in pair order); the cheapest feasible one wins, the first on ties.
    /// Lines within about 1e-9 rad of parallel have an ill-conditioned vertex, which is
    /// skipped: that can only make the filter more conservative. No feasible candidate
    /// means the constraints conflict: [`FilterOutcome::Brake`] with [`Velocity::ZERO`].
    ///
    /// A non-finite `own` pose or `nominal` command also brakes: a non-finite command must
    /// never reach a robot. [`FilterOutcome::Unchanged`] returns `nominal` bit for bit.
    pub fn filter(&mut self, own: &Pose, nominal: Velocity, others: &[Neighbour]) -> Filtered {
        let brake = |nearest| Filtered { command: Velocity::ZERO, outcome: FilterOutcome::Brake, nearest };
        if !own.is_finite() {
            return brake(f64::INFINITY);
        }
        let BarrierConfig { safety_radius: r, projection_distance: l, gamma, sensing_radius, .. } =
            self.config;
        self.near.clear();
        for (k, nb) in others.iter().enumerate() {
            let d = own.distance_to(&nb.pose);
            if nb.pose.is_finite() && nb.velocity.is_finite() && d <= sensing_radius {
                self.near.push((d, k));
            }
        }
        self.near.sort_unstable_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        self.near.truncate(self.config.max_neighbours);
        let nearest = self.near.first().map_or(f64::INFINITY, |&(d, _)| d);
        if !nominal.is_finite() {
            return brake(nearest);
        }

        let (s, c) = crate::trig::sin_cos(own.theta);
        let p = [own.x + l * c, own.y + l * s];
        let u_nom = [c * nominal.v - s * l * nominal.omega, s * nominal.v + c * l * nominal.omega];
        let d2 = (2.0 * r + 2.0 * l) * (2.0 * r + 2.0 * l);
        self.constraints.clear();
        for &(_, k) in &self.near {
            let Neighbour { pose, velocity } = others[k];
            let (sj, cj) = crate::trig::sin_cos(pose.theta);
            let pj = [pose.x + l * cj, pose.y + l * sj];
            let pj_dot =
                [cj * velocity.v - sj * l * velocity.omega, sj * velocity.v + cj * l * velocity.omega];
            let a = [2.0 * (p[0] - pj[0]), 2.0 * (p[1] - pj[1])];
            let h = 0.25 * (a[0] * a[0] + a[1] * a[1]) - d2;
            // No credit for a receding neighbour (see above): only its approach counts.
            let approach = (a[0] * pj_dot[0] + a[1] * pj_dot[1]).max(0.0);
            self.constraints.push(HalfPlane { a, b: -gamma * h + approach });
        }
        // The input bounds, after the neighbours (so ties among candidates favour the
        // neighbours' lines, whose order the caller fixes).
        let VelocityLimits { v_max, omega_max } = self.limits;
        for (axis, bound) in [([c, s], v_max), ([-s, c], l * omega_max)] {
            if bound.is_finite() {
                self.constraints.push(HalfPlane { a: axis, b: -bound });
                self.constraints.push(HalfPlane { a: [-axis[0], -axis[1]], b: -bound });
            }
        }
        let cs = &self.constraints;
        let feasible = |u: [f64; 2]| u[0].is_finite() && u[1].is_finite() && cs.iter().all(|h| h.holds(u));
        if feasible(u_nom) {
            return Filtered { command: nominal, outcome: FilterOutcome::Unchanged, nearest };
        }

        let mut best: Option<([f64; 2], f64)> = None;
        let mut consider = |u: [f64; 2]| {
            let cost = (u[0] - u_nom[0]).powi(2) + (u[1] - u_nom[1]).powi(2);
            if feasible(u) && best.is_none_or(|(_, b)| cost < b) {
                best = Some((u, cost));
            }
        };
        for h in cs {
            let norm2 = h.a[0] * h.a[0] + h.a[1] * h.a[1];
            if norm2 > 0.0 {
                let t = (h.b - (h.a[0] * u_nom[0] + h.a[1] * u_nom[1])) / norm2;
                consider([u_nom[0] + t * h.a[0], u_nom[1] + t * h.a[1]]);
            }
        }
        for (k, g) in cs.iter().enumerate() {
            for h in &cs[k + 1..] {
                let det = g.a[0] * h.a[1] - g.a[1] * h.a[0];
                // |det| = |a_g||a_h| sin(angle between the lines).
                if det.abs() > 1e-9 * g.a[0].hypot(g.a[1]) * h.a[0].hypot(h.a[1]) {
                    consider([(g.b * h.a[1] - h.b * g.a[1]) / det, (g.a[0] * h.b - h.a[0] * g.b) / det]);
                }
            }
        }
        match best {
            Some((u, _)) => Filtered {
                command: Velocity::new(c * u[0] + s * u[1], (-s * u[0] + c * u[1]) / l),
                outcome: FilterOutcome::Adjusted,
                nearest,
            },
            None => brake(nearest),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::Integrator;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    fn filter() -> SafetyFilter {
        SafetyFilter::new(BarrierConfig::default()).unwrap()
    }

    fn nb(x: f64, y: f64, theta: f64, v: f64, omega: f64) -> Neighbour {
        Neighbour { pose: Pose::new(x, y, theta), velocity: Velocity::new(v, omega) }
    }

    fn brute_pairs(points: &[(f64, f64)], radius: f64) -> Vec<(usize, usize, f64)> {
        let ok = |p: (f64, f64)| p.0.is_finite() && p.1.is_finite();
        let mut out = Vec::new();
        for i in 0..points.len() {
            for j in i + 1..points.len() {
                let d2 = squared_distance(points[i], points[j]);
                if ok(points[i]) && ok(points[j]) && d2 < radius * radius {
                    out.push((i, j, d2.sqrt()));
                }
            }
        }
        out
    }

    fn brute_closest(points: &[(f64, f64)]) -> Option<(usize, usize, f64)> {
        // Strict `<` in (i, j) order keeps the lowest pair among ties.
        let all = brute_pairs(points, f64::INFINITY);
        all.into_iter().fold(None, |best, p| {
            if best.is_none_or(|b: (usize, usize, f64)| p.2 < b.2) { Some(p) } else { best }
        })
    }

    /// Every robot (filtered against the others' last applied velocities, with bounded
    /// inputs, or not at all) stepped by Euler; the smallest centre distance seen.
    fn simulate(poses: &mut [Pose], nominal: &[Velocity], filtered: bool, dt: f64, steps: usize) -> f64 {
        let n = poses.len();
        let limits = VelocityLimits { v_max: 1.0, omega_max: 2.0 * PI };
        let mut filters: Vec<SafetyFilter> = (0..n).map(|_| filter().with_limits(limits).unwrap()).collect();
        let mut applied = vec![Velocity::ZERO; n];
        let mut min_d = f64::INFINITY;
        let mut others = Vec::new();
        for _ in 0..=steps {
            for i in 0..n {
                for j in i + 1..n {
                    min_d = min_d.min(poses[i].distance_to(&poses[j]));
                }
            }
            let mut next = applied.clone();
            for i in 0..n {
                others.clear();
                others.extend(
                    (0..n).filter(|&j| j != i).map(|j| Neighbour { pose: poses[j], velocity: applied[j] }),
                );
                next[i] = if filtered {
                    filters[i].filter(&poses[i], nominal[i], &others).command
                } else {
                    nominal[i]
                };
            }
            applied = next;
            for (pose, &u) in poses.iter_mut().zip(&applied) {
                *pose = Integrator::Euler.step(pose, u, dt);
            }
        }
        min_d
    }

    #[test]
    fn config_validation() {
        assert_eq!(BarrierConfig::default().validate(), Ok(()));
        let bad = |f: fn(&mut BarrierConfig)| {
            let mut c = BarrierConfig::default();
            f(&mut c);
            SafetyFilter::new(c).unwrap_err()
        };
        assert!(matches!(bad(|c| c.gamma = f64::NAN), BarrierConfigError::NotFinite { name: "gamma", .. }));
        assert!(matches!(
            bad(|c| c.safety_radius = -0.1),
            BarrierConfigError::OutOfRange { name: "safety_radius", .. }
        ));
        assert!(matches!(bad(|c| c.projection_distance = 0.0), BarrierConfigError::OutOfRange { .. }));
        assert!(matches!(bad(|c| c.gamma = 0.0), BarrierConfigError::OutOfRange { name: "gamma", .. }));
        assert!(matches!(bad(|c| c.sensing_radius = 0.22), BarrierConfigError::SensingTooShort { .. }));
        assert_eq!(bad(|c| c.max_neighbours = 0), BarrierConfigError::NoNeighbours);
    }

    #[test]
    fn no_or_far_neighbours_keep_the_command_bit_for_bit() {
        let mut f = filter();
        let own = Pose::new(0.3, -0.2, 1.1);
        let nominal = Velocity::new(0.1 + 0.2, -1.0 / 3.0);
        for others in [vec![], vec![nb(5.0, 0.0, 0.0, 1.0, 0.0), nb(f64::NAN, 0.3, 0.0, 0.0, 0.0)]] {
            let out = f.filter(&own, nominal, &others);
            assert_eq!(out.outcome, FilterOutcome::Unchanged);
            assert_eq!(
                (out.command.v.to_bits(), out.command.omega.to_bits()),
                (nominal.v.to_bits(), nominal.omega.to_bits())
            );
            assert_eq!(out.nearest, f64::INFINITY);
        }
        // A near neighbour driving away: no constraint active, still bit-identical.
        let out = f.filter(&own, nominal, &[nb(0.6, -0.2, 0.0, 0.3, 0.0)]);
        assert_eq!((out.outcome, out.command), (FilterOutcome::Unchanged, nominal));
        assert!((out.nearest - 0.3).abs() < 1e-12);
    }

    #[test]
    fn non_finite_inputs_brake() {
        let mut f = filter();
        let out =
            f.filter(&Pose::new(0.0, 0.0, 0.0), Velocity::new(f64::NAN, 0.0), &[nb(0.5, 0.0, 0.0, 0.0, 0.0)]);
        assert_eq!((out.command, out.outcome), (Velocity::ZERO, FilterOutcome::Brake));
        assert_eq!(out.nearest, 0.5);
        let out = f.filter(&Pose { x: f64::INFINITY, y: 0.0, theta: 0.0 }, Velocity::new(0.1, 0.0), &[]);
        assert_eq!((out.command, out.outcome), (Velocity::ZERO, FilterOutcome::Brake));
    }

    #[test]
    fn head_on_robots_keep_their_distance() {
        let start = [Pose::new(-1.0, 0.0, 0.0), Pose::new(1.0, 0.0, PI)];
        let nominal = [Velocity::new(0.3, 0.0); 2];
        let free = simulate(&mut start.clone(), &nominal, false, 0.01, 1000);
        assert!(free < 0.1, "without the filter they collide: {free}");
        let mut poses = start;
        let safe = simulate(&mut poses, &nominal, true, 0.01, 1000);
        assert!(safe >= 0.1 - 1e-6, "closest approach {safe}");
        assert!(poses[0].x > -0.5, "they did approach: {:?}", poses[0]);
    }

    /// Drives at a stationary neighbour for 10 s: the closest approach, final pose, command.
    fn drive_at(obstacle: Neighbour) -> (f64, Pose, Velocity) {
        let mut f = filter();
        let (mut pose, mut min_d, mut last) = (Pose::new(0.0, 0.0, 0.0), f64::INFINITY, Velocity::ZERO);
        for _ in 0..1000 {
            last = f.filter(&pose, Velocity::new(0.3, 0.0), &[obstacle]).command;
            pose = Integrator::Euler.step(&pose, last, 0.01);
            min_d = min_d.min(pose.distance_to(&obstacle.pose));
        }
        (min_d, pose, last)
    }

    #[test]
    fn stops_short_of_a_stationary_neighbour() {
        // Dead ahead, facing us: the constraint opposes the nominal velocity head-on.
        let (min_d, pose, last) = drive_at(nb(1.0, 0.0, PI, 0.0, 0.0));
        assert!(min_d >= 0.1 - 1e-6 && pose.x > 0.7, "min {min_d}, {pose:?}");
        assert!(last.v.abs() < 1e-3, "stopped: {last:?}");
        // Slightly off-axis, the projected point slides round the neighbour instead.
        let (min_d, pose, _) = drive_at(nb(1.0, 0.0, 0.5, 0.0, 0.0));
        assert!(min_d >= 0.1 - 1e-6 && pose.x > 1.5, "min {min_d}, {pose:?}");
    }

    #[test]
    fn limits_bound_the_command() {
        let limits = VelocityLimits { v_max: 1.0, omega_max: 2.0 * PI };
        let mut f = filter().with_limits(limits).unwrap();
        assert_eq!(f.limits(), &limits);
        let own = Pose::new(0.2, 0.1, -2.0);
        let within = Velocity::new(-0.7, 1.0 / 3.0);
        assert_eq!(f.filter(&own, within, &[]).command, within);
        // Beyond the bounds with nothing near: clamped axis by axis.
        let out = f.filter(&own, Velocity::new(3.0, -10.0), &[]);
        assert_eq!(out.outcome, FilterOutcome::Adjusted);
        assert!(
            (out.command.v - 1.0).abs() < 1e-12 && (out.command.omega + 2.0 * PI).abs() < 1e-9,
            "{out:?}"
        );
        for bad in [
            VelocityLimits { v_max: 0.0, omega_max: 1.0 },
            VelocityLimits { v_max: 1.0, omega_max: f64::NAN },
        ] {
            assert!(matches!(filter().with_limits(bad), Err(BarrierConfigError::OutOfRange { .. })));
        }
    }

    #[test]
    fn squeezed_between_two_neighbours_brakes() {
        let mut f = filter();
        let others = [nb(-0.25, 0.0, 0.0, 1.0, 0.0), nb(0.25, 0.0, PI, 1.0, 0.0)];
        let out = f.filter(&Pose::new(0.0, 0.0, 0.0), Velocity::new(0.2, 0.1), &others);
        assert_eq!((out.command, out.outcome), (Velocity::ZERO, FilterOutcome::Brake));
        assert!((out.nearest - 0.25).abs() < 1e-12);
    }

    #[test]
    fn neighbour_selection_keeps_the_nearest() {
        let mut f =
            SafetyFilter::new(BarrierConfig { max_neighbours: 1, ..BarrierConfig::default() }).unwrap();
        // The second nearest, rushing at us, would force a change; only the nearest
        // (driving away) is considered.
        let others = [nb(0.3, 0.0, PI, 1.0, 0.0), nb(-0.2, 0.0, PI, 0.5, 0.0)];
        let out = f.filter(&Pose::new(0.0, 0.0, 0.0), Velocity::new(0.3, 0.0), &others);
        assert_eq!((out.outcome, out.nearest), (FilterOutcome::Unchanged, 0.2));
        assert_eq!(f.config().max_neighbours, 1);
    }

    #[test]
    fn closest_pair_ties_and_edge_cases() {
        assert_eq!(closest_pair(&[]), None);
        assert_eq!(closest_pair(&[(1.0, 1.0)]), None);
        assert_eq!(closest_pair(&[(0.0, 0.0), (f64::NAN, 0.0)]), None);
        // Unit-square corners: every side ties; (0, 1) is the lowest pair.
        let square = [(1.0, 1.0), (0.0, 1.0), (0.0, 0.0), (1.0, 0.0)];
        assert_eq!(closest_pair(&square), Some((0, 1, 1.0)));
        assert_eq!(closest_pair(&[(0.0, 0.0), (f64::INFINITY, 0.0), (3.0, 4.0)]), Some((0, 2, 5.0)));
        // 1000 points: fast, and right.
        let pts: Vec<(f64, f64)> =
            (0..1000).map(|k| ((k * 37 % 1000) as f64 * 0.01, (k * 91 % 997) as f64 * 0.01)).collect();
        assert_eq!(closest_pair(&pts), brute_closest(&pts));
        let mut out = vec![(9, 9, 9.0)];
        pairs_within(&pts, 0.05, &mut out);
        assert_eq!(out, brute_pairs(&pts, 0.05));
        pairs_within(&pts, f64::NAN, &mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn cost_is_the_weighted_velocity_error() {
        let (l, theta, v, w, v0, w0) = (0.03, 0.7, 0.2, -1.3, 0.5, 0.4);
        let (s, c) = f64::sin_cos(theta);
        let rot = |v: f64, w: f64| [c * v - s * l * w, s * v + c * l * w];
        let (u, u0) = (rot(v, w), rot(v0, w0));
        let cost = (u[0] - u0[0]).powi(2) + (u[1] - u0[1]).powi(2);
        assert!((cost - ((v - v0).powi(2) + l * l * (w - w0).powi(2))).abs() < 1e-15);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn sweeps_match_brute_force(
            pts in prop::collection::vec((-5.0f64..5.0, -5.0f64..5.0), 0..300),
            grid in any::<bool>(), radius in 0.0f64..1.5,
        ) {
            // Rounding to a coarse grid makes exact ties and shared x common.
            let pts: Vec<(f64, f64)> =
                pts.into_iter().map(|(x, y)| if grid { (x.round(), y.round()) } else { (x, y) }).collect();
            prop_assert_eq!(closest_pair(&pts), brute_closest(&pts));
            let mut out = Vec::new();
            pairs_within(&pts, radius, &mut out);
            prop_assert_eq!(out, brute_pairs(&pts, radius));
        }

        /// All robots filtered (inputs bounded, as motors are), starting with projected
        /// points safe, random nominal commands: no pair comes closer than 2r beyond
        /// discretisation slack.
        #[test]
        fn fleet_stays_separated(
            n in 2usize..=6,
            robots in prop::collection::vec(
                (-0.035f64..0.035, -0.035f64..0.035, -PI..PI, -0.5f64..0.5, -2.0f64..2.0), 6),
        ) {
            // A 0.3 m grid with ±0.035 m jitter: centres ≥ 0.23 m > 2r + 4l = 0.22 m apart.
            let at = |k: usize| {
                Pose::new((k % 3) as f64 * 0.3 + robots[k].0, (k / 3) as f64 * 0.3 + robots[k].1, robots[k].2)
            };
            let mut poses: Vec<Pose> = (0..n).map(at).collect();
            let nominal: Vec<Velocity> = robots[..n].iter().map(|r| Velocity::new(r.3, r.4)).collect();
            let min_d = simulate(&mut poses, &nominal, true, 0.005, 400);
            prop_assert!(min_d >= 0.1 - 1e-3, "closest approach {}", min_d);
        }

        /// The command satisfies every constraint, and no point of a grid of feasible
        /// velocities is cheaper; a brake means no grid point is feasible.
        #[test]
        fn solution_is_feasible_and_optimal(
            theta in -PI..PI, v0 in -0.5f64..0.5, w0 in -2.0f64..2.0,
            raw in prop::collection::vec((0.12f64..0.5, -PI..PI, -PI..PI, -0.5f64..0.5, -2.0f64..2.0), 1..5),
            limited in any::<bool>(),
        ) {
            let cfg = BarrierConfig::default();
            let limits =
                if limited { VelocityLimits { v_max: 0.4, omega_max: 3.0 } } else { VelocityLimits::NONE };
            let l = cfg.projection_distance;
            let big_d = 2.0 * cfg.safety_radius + 2.0 * l;
            let own = Pose::new(0.0, 0.0, theta);
            let others: Vec<Neighbour> =
                raw.iter().map(|&(d, at, th, v, w)| nb(d * at.cos(), d * at.sin(), th, v, w)).collect();
            let out = filter().with_limits(limits).unwrap().filter(&own, Velocity::new(v0, w0), &others);
            // The constraints, rebuilt here from the formulas rather than the filter's code.
            let proj = |p: &Pose| [p.x + l * p.theta.cos(), p.y + l * p.theta.sin()];
            let vel = |th: f64, v: f64, w: f64| {
                [th.cos() * v - th.sin() * l * w, th.sin() * v + th.cos() * l * w]
            };
            let pi = proj(&own);
            let cons: Vec<([f64; 2], f64)> = others.iter().map(|o| {
                let (pj, vj) = (proj(&o.pose), vel(o.pose.theta, o.velocity.v, o.velocity.omega));
                let a = [2.0 * (pi[0] - pj[0]), 2.0 * (pi[1] - pj[1])];
                let h = (pi[0] - pj[0]).powi(2) + (pi[1] - pj[1]).powi(2) - big_d * big_d;
                (a, -cfg.gamma * h + (a[0] * vj[0] + a[1] * vj[1]).max(0.0))
            }).collect();
            let u_nom = vel(theta, v0, w0);
            let cost = |u: [f64; 2]| (u[0] - u_nom[0]).powi(2) + (u[1] - u_nom[1]).powi(2);
            let (s, c) = theta.sin_cos();
            let within = |u: [f64; 2], tol: f64| {
                (c * u[0] + s * u[1]).abs() <= limits.v_max + tol
                    && (c * u[1] - s * u[0]).abs() <= l * limits.omega_max + tol
            };
            let ok = |u: [f64; 2], tol: f64| {
                within(u, tol) && cons.iter().all(|&(a, b)| a[0] * u[0] + a[1] * u[1] >= b - tol)
            };
            let at = |i: u32| -2.0 + 0.01 * f64::from(i);
            let grid = (0..=400).flat_map(|i| (0..=400).map(move |j| [at(i), at(j)]));
            if out.outcome == FilterOutcome::Brake {
                prop_assert_eq!(out.command, Velocity::ZERO);
                prop_assert!(grid.clone().all(|g| !ok(g, -1e-9)));
            } else {
                let u = vel(theta, out.command.v, out.command.omega);
                prop_assert!(ok(u, 1e-9), "{:?} violates {:?}", u, cons);
                prop_assert!(out.command.v.abs() <= limits.v_max + 1e-9);
                prop_assert!(out.command.omega.abs() <= limits.omega_max + 1e-9);
                let best = cost(u);
                for g in grid.filter(|&g| ok(g, 0.0)) {
                    prop_assert!(best <= cost(g) + 1e-9, "grid point {:?} beats {:?}", g, u);
                }
            }
        }
    }
}
