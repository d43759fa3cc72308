//! What a follower's EKF measures: its own pose with noise, or the range and bearing to
//! its leader. The plant draws measurements from the true state; the filter inverts them.

use serde::{Deserialize, Serialize};

use crate::angle::{angle_diff, wrap_angle};
use crate::pose::Pose;
use crate::rng::NoiseStream;

/// The measurement model of a follower's EKF.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum MeasurementModel {
    /// A noisy copy of the follower's own pose (a GPS / motion-capture style fix).
    Pose {
        /// Standard deviation on x and y, metres.
        sigma_xy: f64,
        /// Standard deviation on θ, radians.
        sigma_theta: f64,
    },
    /// Range and bearing from the follower to its leader, whose pose is known from its
    /// broadcast state. Blind to rotations of the follower about its leader in position,
    /// which only the heading term constrains.
    RangeBearing {
        /// Standard deviation on the range, metres.
        sigma_range: f64,
        /// Standard deviation on the bearing, radians.
        sigma_bearing: f64,
    },
}

/// One measurement, as drawn by the plant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Measurement {
    /// A noisy pose.
    Pose(Pose),
    /// Range (m) and bearing (rad, in the follower's frame) to the leader at `leader`.
    RangeBearing {
        /// Measured range, metres.
        range: f64,
        /// Measured bearing, radians, relative to the follower's heading.
        bearing: f64,
        /// The leader's pose at the time of the measurement.
        leader: Pose,
    },
}

impl MeasurementModel {
    /// True when every standard deviation is finite and positive.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        let sigmas = match *self {
            MeasurementModel::Pose { sigma_xy, sigma_theta } => [sigma_xy, sigma_theta],
            MeasurementModel::RangeBearing { sigma_range, sigma_bearing } => [sigma_range, sigma_bearing],
        };
        sigmas.iter().all(|s| s.is_finite() && *s > 0.0)
    }

    /// Draws a measurement of `truth` (and of its leader at `leader`). Always consumes
    /// three normals from the stream, whatever the model, so streams stay aligned.
    pub fn measure(&self, truth: &Pose, leader: &Pose, stream: &mut NoiseStream) -> Measurement {
        let n = [stream.standard_normal(), stream.standard_normal(), stream.standard_normal()];
        match *self {
            MeasurementModel::Pose { sigma_xy, sigma_theta } => Measurement::Pose(Pose::new(
                truth.x + sigma_xy * n[0],
                truth.y + sigma_xy * n[1],
                truth.theta + sigma_theta * n[2],
            )),
            MeasurementModel::RangeBearing { sigma_range, sigma_bearing } => {
                let (range, bearing) = range_bearing(truth, leader);
                Measurement::RangeBearing {
                    range: range + sigma_range * n[0],
                    bearing: wrap_angle(bearing + sigma_bearing * n[1]),
                    leader: *leader,
                }
            }
        }
    }
}

/// The true range and bearing (in the follower's frame) from `follower` to `leader`.
#[must_use]
pub fn range_bearing(follower: &Pose, leader: &Pose) -> (f64, f64) {
    let (dx, dy) = (leader.x - follower.x, leader.y - follower.y);
    (dx.hypot(dy), angle_diff(dy.atan2(dx), follower.theta))
}
