//! How far apart the fleet's robots are, tick by tick, as the plant sees it: the closest
//! pair, the pairs closer than the safety distance `2r`, and the run's figures so far for
//! `control/status`. Sans-IO: states in, a `Separation` message and a status out.

use std::collections::BTreeSet;
use std::time::Duration;

use flotilla_core::safety::{closest_pair, pairs_within};
use flotilla_core::sim::RobotState;
use flotilla_proto::v1;
use serde::Serialize;

/// Close pairs one `Separation` message lists, at most (it counts them all).
pub const CLOSE_PAIRS_LISTED: usize = 32;

/// The run's separation so far, as `control/status` shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeparationStatus {
    /// The safety radius `r`, metres: pairs closer than `2r` are violations.
    pub radius: f64,
    /// The smallest centre distance of any pair so far, metres.
    pub min_distance: Option<f64>,
    /// Its tick.
    pub min_tick: Option<u64>,
    /// Its pair of robots.
    pub min_pair: Option<[String; 2]>,
    /// The closest pair's distance at the latest tick, metres.
    pub now: Option<f64>,
    /// Seconds with at least one pair closer than `2r`.
    pub seconds_below: f64,
    /// Times a pair came closer than `2r` (each entry counts once).
    pub violations: u64,
}

/// Watches every tick's states.
#[derive(Debug)]
pub struct SeparationMonitor {
    ids: Vec<String>,
    radius: f64,
    dt: f64,
    points: Vec<(f64, f64)>,
    close: Vec<(usize, usize, f64)>,
    /// The pairs below `2r` at the previous tick observed.
    below: BTreeSet<(usize, usize)>,
    min: Option<(f64, u64, usize, usize)>,
    now: Option<f64>,
    ticks_below: u64,
    violations: u64,
}

impl SeparationMonitor {
    /// A monitor of robots `ids` (the plant's order) keeping radius `radius` at step `dt`.
    #[must_use]
    pub fn new(ids: Vec<String>, radius: f64, dt: f64) -> Self {
        Self {
            points: Vec::with_capacity(ids.len()),
            ids,
            radius,
            dt,
            close: Vec::new(),
            below: BTreeSet::new(),
            min: None,
            now: None,
            ticks_below: 0,
            violations: 0,
        }
    }

    /// Takes tick `tick`'s states (in the plant's robot order) and returns its message
    /// (`sequence` and `sim_time` left for the publisher); `None` for fewer than two robots
    /// with finite poses.
    pub fn observe(&mut self, tick: u64, states: &[RobotState]) -> Option<v1::Separation> {
        self.points.clear();
        self.points.extend(states.iter().map(|s| (s.pose.x, s.pose.y)));
        let (a, b, distance) = closest_pair(&self.points)?;
        self.now = Some(distance);
        if self.min.is_none_or(|(d, ..)| distance < d) {
            self.min = Some((distance, tick, a, b));
        }
        pairs_within(&self.points, 2.0 * self.radius, &mut self.close);
        let below: BTreeSet<(usize, usize)> = self.close.iter().map(|&(i, j, _)| (i, j)).collect();
        self.violations += below.difference(&self.below).count() as u64;
        if !below.is_empty() {
            self.ticks_below += 1;
        }
        self.below = below;
        let mut listed = self.close.clone();
        listed.sort_by(|x, y| x.2.total_cmp(&y.2).then((x.0, x.1).cmp(&(y.0, y.1))));
        listed.truncate(CLOSE_PAIRS_LISTED);
        let (robot_a, robot_b) = self.pair(a, b);
        Some(v1::Separation {
            tick,
            min_distance: distance,
            robot_a,
            robot_b,
            pairs_below: u32::try_from(self.close.len()).unwrap_or(u32::MAX),
            radius: self.radius,
            close_pairs: listed
                .into_iter()
                .map(|(i, j, distance)| {
                    let (robot_a, robot_b) = self.pair(i, j);
                    v1::ClosePair { robot_a, robot_b, distance }
                })
                .collect(),
            ..v1::Separation::default()
        })
    }

    /// Robots `i` and `j` by id, the smaller id first.
    fn pair(&self, i: usize, j: usize) -> (String, String) {
        let (a, b) = (self.ids[i].clone(), self.ids[j].clone());
        if a <= b { (a, b) } else { (b, a) }
    }

    /// The run's figures so far.
    #[must_use]
    pub fn status(&self) -> SeparationStatus {
        SeparationStatus {
            radius: self.radius,
            min_distance: self.min.map(|m| m.0),
            min_tick: self.min.map(|m| m.1),
            min_pair: self.min.map(|(_, _, a, b)| {
                let (a, b) = self.pair(a, b);
                [a, b]
            }),
            now: self.now,
            seconds_below: Duration::from_secs_f64(self.ticks_below as f64 * self.dt).as_secs_f64(),
            violations: self.violations,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flotilla_core::pose::Pose;

    fn at(points: &[(f64, f64)]) -> Vec<RobotState> {
        points
            .iter()
            .map(|&(x, y)| RobotState { pose: Pose::new(x, y, 0.0), ..RobotState::default() })
            .collect()
    }

    #[test]
    fn a_pair_that_comes_close_twice_is_two_violations_and_its_time_below_is_counted() {
        let ids = ["leader", "f1", "f2"].map(str::to_owned).to_vec();
        let mut m = SeparationMonitor::new(ids, 0.05, 0.01);
        let far = at(&[(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)]);
        let near = at(&[(0.0, 0.0), (1.0, 0.0), (1.05, 0.0)]);
        let message = m.observe(0, &far).unwrap();
        assert_eq!((message.min_distance, message.pairs_below), (1.0, 0));
        for (k, states) in [&near, &near, &far, &near].into_iter().enumerate() {
            m.observe(k as u64 + 1, states);
        }
        let last = m.observe(5, &near).unwrap();
        assert_eq!(last.pairs_below, 1);
        assert_eq!((last.robot_a.as_str(), last.robot_b.as_str()), ("f1", "f2"));
        assert_eq!(last.close_pairs.len(), 1);
        let s = m.status();
        assert_eq!(s.violations, 2, "{s:?}");
        assert!((s.seconds_below - 0.04).abs() < 1e-12, "{s:?}");
        assert!((s.min_distance.unwrap() - 0.05).abs() < 1e-12);
        assert_eq!(s.min_tick, Some(1));
        assert_eq!(s.min_pair, Some(["f1".to_owned(), "f2".to_owned()]));
    }

    #[test]
    fn fewer_than_two_finite_robots_say_nothing() {
        let mut m = SeparationMonitor::new(vec!["leader".into(), "f1".into()], 0.05, 0.01);
        assert!(m.observe(0, &at(&[(0.0, 0.0), (f64::NAN, 0.0)])).is_none());
        assert_eq!(m.status().min_distance, None);
    }
}
