//! A leader that drives along a path of waypoints: pure pursuit at constant speed, with a
//! bounded turn rate, stopping at the last waypoint.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::angle::angle_diff;
use crate::pose::{Pose, Velocity};

/// Why a path was rejected.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PathError {
    /// No waypoints.
    #[error("a path needs at least one waypoint")]
    Empty,
    /// A coordinate is NaN or infinite.
    #[error("waypoint {index}: coordinates must be finite")]
    NonFinite {
        /// 0-based index of the waypoint.
        index: usize,
    },
    /// Speed, radius or turn-rate bound not positive.
    #[error("{0} must be positive and finite")]
    BadParameter(&'static str),
}

/// Pure pursuit along a list of `(x, y)` waypoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PathFollower {
    waypoints: Vec<(f64, f64)>,
    next: usize,
    speed: f64,
    arrive_radius: f64,
    omega_max: f64,
}

impl PathFollower {
    /// A follower of `waypoints` at `speed` m/s, taking a waypoint as reached within
    /// `arrive_radius` m, turning at most `omega_max` rad/s.
    pub fn new(
        waypoints: Vec<(f64, f64)>,
        speed: f64,
        arrive_radius: f64,
        omega_max: f64,
    ) -> Result<Self, PathError> {
        if waypoints.is_empty() {
            return Err(PathError::Empty);
        }
        if let Some(index) = waypoints.iter().position(|(x, y)| !(x.is_finite() && y.is_finite())) {
            return Err(PathError::NonFinite { index });
        }
        for (name, v) in [("speed", speed), ("arrive radius", arrive_radius), ("omega_max", omega_max)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(PathError::BadParameter(name));
            }
        }
        Ok(Self { waypoints, next: 0, speed, arrive_radius, omega_max })
    }

    /// Index of the waypoint being driven to (`len` once the path is done).
    #[must_use]
    pub fn next_index(&self) -> usize {
        self.next
    }

    /// True once the last waypoint is reached.
    #[must_use]
    pub fn is_done(&self) -> bool {
        self.next >= self.waypoints.len()
    }

    /// The command at `pose`: steer towards the next waypoint (pure pursuit: the arc through
    /// it tangent to the heading), or stand still once the path is done.
    pub fn command(&mut self, pose: &Pose) -> Velocity {
        while let Some(&(x, y)) = self.waypoints.get(self.next) {
            if (x - pose.x).hypot(y - pose.y) > self.arrive_radius {
                break;
            }
            self.next += 1;
        }
        let Some(&(x, y)) = self.waypoints.get(self.next) else { return Velocity::ZERO };
        let distance = (x - pose.x).hypot(y - pose.y);
        let alpha = angle_diff((y - pose.y).atan2(x - pose.x), pose.theta);
        // Curvature of the arc through the target tangent to the heading: 2 sin α / L.
        let omega =
            (2.0 * self.speed * crate::trig::sin(alpha) / distance).clamp(-self.omega_max, self.omega_max);
        // Slow down when the target is behind, so the robot turns on the spot-ish.
        let v = self.speed * crate::trig::cos(alpha).max(0.1);
        Velocity::new(v, omega)
    }
}

/// Parses a path file: one `x,y` pair (metres) per line; blank lines, `#` comments and a
/// header line `x,y` are skipped. Errors name the line.
pub fn parse_path(text: &str) -> Result<Vec<(f64, f64)>, String> {
    let mut points = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() || (points.is_empty() && line.eq_ignore_ascii_case("x,y")) {
            continue;
        }
        let mut parts = line.split(',').map(str::trim);
        let (Some(x), Some(y), None) = (parts.next(), parts.next(), parts.next()) else {
            return Err(format!("line {}: expected `x,y`, got `{line}`", n + 1));
        };
        let parse = |s: &str| s.parse::<f64>().ok().filter(|v| v.is_finite());
        match (parse(x), parse(y)) {
            (Some(x), Some(y)) => points.push((x, y)),
            _ => return Err(format!("line {}: `{line}` is not two finite numbers", n + 1)),
        }
    }
    if points.is_empty() {
        return Err("the path has no waypoints".to_owned());
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::Integrator;

    #[test]
    fn drives_a_square_and_stops_at_the_end() {
        let path = vec![(2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.0)];
        let mut f = PathFollower::new(path.clone(), 0.3, 0.1, 1.0).unwrap();
        let mut pose = Pose::default();
        let mut closest = [f64::INFINITY; 4];
        for _ in 0..20_000 {
            let u = f.command(&pose);
            pose = Integrator::Euler.step(&pose, u, 0.01);
            for (c, (x, y)) in closest.iter_mut().zip(&path) {
                *c = c.min((x - pose.x).hypot(y - pose.y));
            }
        }
        assert!(f.is_done());
        assert!(closest.iter().all(|c| *c <= 0.1), "{closest:?}");
        assert_eq!(f.command(&pose), Velocity::ZERO);
    }

    #[test]
    fn rejects_bad_paths() {
        assert_eq!(PathFollower::new(vec![], 0.3, 0.1, 1.0).unwrap_err(), PathError::Empty);
        assert!(matches!(
            PathFollower::new(vec![(f64::NAN, 0.0)], 0.3, 0.1, 1.0),
            Err(PathError::NonFinite { index: 0 })
        ));
        assert!(PathFollower::new(vec![(1.0, 0.0)], 0.0, 0.1, 1.0).is_err());
        assert_eq!(parse_path("x,y\n1,2\n# c\n3, 4 # end\n").unwrap(), vec![(1.0, 2.0), (3.0, 4.0)]);
        assert_eq!(parse_path("1,2\n3\n").unwrap_err(), "line 2: expected `x,y`, got `3`");
        assert_eq!(parse_path("1,nan\n").unwrap_err(), "line 1: `1,nan` is not two finite numbers");
        assert!(parse_path("# nothing\n").is_err());
    }
}
