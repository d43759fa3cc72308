//! Waypoint geometry (eq. 2) and the reference velocity the tracking law is given.
//!
//! `x_w = x_L − d cos(β + θ_L)`, `y_w = y_L − d sin(β + θ_L)`, `θ_w = θ_L`.
//!
//! An offset waypoint with `θ_w = θ_L` is not a unicycle trajectory on a curve: it moves
//! along its heading at `v_L + d ω_L sin β` and slides sideways at `−d ω_L cos β`. So
//! some error on turns remains even without noise, whichever reference is chosen.

use serde::{Deserialize, Serialize};

use crate::pose::{Pose, Velocity};

/// The follower's waypoint for a leader pose, desired distance `d` and bearing `β`.
#[must_use]
pub fn waypoint(leader: &Pose, distance: f64, bearing: f64) -> Pose {
    waypoint_with_trig(leader, leader.heading_sin_cos(), distance, crate::trig::sin_cos(bearing))
}

/// [`waypoint`] from `(sin θ_L, cos θ_L)` and `(sin β, cos β)` already known: the plant
/// keeps every robot's heading trigonometry and a slot's bearing rarely changes, so a
/// follower-step needs no trigonometry of its own here. `cos(β + θ_L)` and `sin(β + θ_L)`
/// are expanded, the same bits whichever of the two functions is called.
#[inline]
#[must_use]
pub fn waypoint_with_trig(
    leader: &Pose,
    (leader_sin, leader_cos): (f64, f64),
    distance: f64,
    (bearing_sin, bearing_cos): (f64, f64),
) -> Pose {
    let c = bearing_cos * leader_cos - bearing_sin * leader_sin;
    let s = bearing_sin * leader_cos + bearing_cos * leader_sin;
    Pose { x: leader.x - distance * c, y: leader.y - distance * s, theta: leader.theta }
}

/// Which `(v_w, ω_w)` the tracking law is given as the reference's velocity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReferenceVelocity {
    /// The leader's own `(v_L, ω_L)`, as the paper writes it.
    #[default]
    Leader,
    /// The waypoint's own motion along its heading: `(v_L + d ω_L sin β, ω_L)`.
    Waypoint,
}

impl ReferenceVelocity {
    /// The reference velocity for a waypoint at `(d, β)` from a leader moving at `leader`.
    #[must_use]
    pub fn reference(self, leader: Velocity, distance: f64, bearing: f64) -> Velocity {
        match self {
            ReferenceVelocity::Leader => leader,
            ReferenceVelocity::Waypoint => {
                Velocity::new(leader.v + distance * leader.omega * crate::trig::sin(bearing), leader.omega)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::Integrator;
    use std::f64::consts::FRAC_PI_4;

    #[test]
    fn paper_square_corners() {
        let leader = Pose::new(1.0, 1.0, 0.0);
        // β = +π/4: behind and to the right (y smaller) with the minus sign of eq. 2.
        let w1 = waypoint(&leader, 0.2, FRAC_PI_4);
        assert!((w1.x - (1.0 - 0.2 * FRAC_PI_4.cos())).abs() < 1e-15);
        assert!((w1.y - (1.0 - 0.2 * FRAC_PI_4.sin())).abs() < 1e-15);
        let w2 = waypoint(&leader, 0.2, -FRAC_PI_4);
        assert!((w2.y - (1.0 + 0.2 * FRAC_PI_4.sin())).abs() < 1e-15);
        let w3 = waypoint(&leader, 0.08f64.sqrt(), 0.0);
        assert!((w3.x - (1.0 - 0.08f64.sqrt())).abs() < 1e-15 && (w3.y - 1.0).abs() < 1e-15);
        // The three followers and the leader form a square of side 0.2 m.
        assert!((w1.distance_to(&w3) - 0.2).abs() < 1e-12);
        assert!((w2.distance_to(&w3) - 0.2).abs() < 1e-12);
        assert!((w1.distance_to(&w2) - 0.08f64.sqrt()).abs() < 1e-12);
        assert_eq!(w1.theta, leader.theta);
    }

    #[test]
    fn waypoint_rotates_with_leader() {
        let leader = Pose::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let w = waypoint(&leader, 1.0, 0.0);
        assert!(w.x.abs() < 1e-15 && (w.y + 1.0).abs() < 1e-15);
    }

    #[test]
    fn waypoint_reference_matches_finite_difference() {
        let (d, beta) = (0.3, 0.7);
        let u = Velocity::new(0.3, 0.2);
        let dt = 1e-6;
        let p0 = Pose::new(0.2, -0.1, 0.4);
        let p1 = Integrator::ExactArc.step(&p0, u, dt);
        let (w0, w1) = (waypoint(&p0, d, beta), waypoint(&p1, d, beta));
        let along = ((w1.x - w0.x) * w0.theta.cos() + (w1.y - w0.y) * w0.theta.sin()) / dt;
        let lateral = (-(w1.x - w0.x) * w0.theta.sin() + (w1.y - w0.y) * w0.theta.cos()) / dt;
        let r = ReferenceVelocity::Waypoint.reference(u, d, beta);
        assert!((along - r.v).abs() < 1e-6, "{along} vs {}", r.v);
        assert!((lateral + d * u.omega * beta.cos()).abs() < 1e-6, "slide {lateral}");
        assert_eq!(ReferenceVelocity::Leader.reference(u, d, beta), u);
    }
}
