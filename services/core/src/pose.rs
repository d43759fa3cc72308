//! Poses and velocities of a planar unicycle robot.

use serde::{Deserialize, Serialize};

use crate::angle::wrap_angle;

/// A planar pose: position in metres, heading `theta` in radians (kept in `(−π, π]`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    /// World x, metres.
    pub x: f64,
    /// World y, metres.
    pub y: f64,
    /// Heading, radians, counter-clockwise from the world x axis.
    pub theta: f64,
}

impl Pose {
    /// A pose with its heading wrapped into `(−π, π]`.
    #[must_use]
    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta: wrap_angle(theta) }
    }

    /// True when every component is finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }

    /// Euclidean distance between the positions of two poses.
    #[must_use]
    pub fn distance_to(&self, other: &Pose) -> f64 {
        (self.x - other.x).hypot(self.y - other.y)
    }

    /// `(sin θ, cos θ)` of the heading, by [`crate::trig::sin_cos`]: every component
    /// that needs a robot's heading trigonometry computes it here, so all agree to the bit.
    #[inline]
    #[must_use]
    pub fn heading_sin_cos(&self) -> (f64, f64) {
        crate::trig::sin_cos(self.theta)
    }

    /// The pose reached by moving `along` metres forward and `left` metres to the left in
    /// this pose's frame, and turning by `turn` radians.
    #[must_use]
    pub fn offset_local(&self, along: f64, left: f64, turn: f64) -> Pose {
        let (s, c) = self.heading_sin_cos();
        Pose::new(self.x + along * c - left * s, self.y + along * s + left * c, self.theta + turn)
    }
}

/// Unicycle inputs: linear velocity `v` (m/s) and angular velocity `omega` (rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Velocity {
    /// Linear velocity along the heading, m/s.
    pub v: f64,
    /// Angular velocity, rad/s, counter-clockwise positive.
    pub omega: f64,
}

impl Velocity {
    /// Zero velocity: the robot stands still.
    pub const ZERO: Velocity = Velocity { v: 0.0, omega: 0.0 };

    /// A velocity from its two components.
    #[must_use]
    pub const fn new(v: f64, omega: f64) -> Self {
        Self { v, omega }
    }

    /// True when both components are finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.v.is_finite() && self.omega.is_finite()
    }
}
