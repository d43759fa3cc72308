//! Domain types the wire needs and the core has not: the stamp every per-tick message
//! carries, the plant's clock, follower settings, a tracking error sample and Table 1
//! results.
//!
//! They hold core types and plain numbers only (no prost), so services and analysis code
//! can use them without touching generated code.

use std::time::Duration;

use flotilla_core::ekf::StampedMeasurement;
use flotilla_core::formation::{FollowerSlot, Formation, FormationError, FormationSpec, RobotId};
use flotilla_core::sensor::Measurement;
pub use flotilla_core::sim::Method;
pub use flotilla_core::stats::Aggregation;
use flotilla_core::stats::RmsTriple;
use flotilla_core::{ErrorPosture, InputNoise, Pose, ReferenceVelocity, StableTracking, angle::angle_diff};
use serde::{Deserialize, Serialize};

/// Who and when a per-tick message is about.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Stamp {
    /// The robot the message concerns.
    pub robot_id: RobotId,
    /// Simulation tick `k`.
    pub tick: u64,
    /// The publisher's message counter.
    pub sequence: u64,
    /// Simulated time of the tick, `k · dt` since the start of the run. On the wire as a
    /// `google.protobuf.Duration`; seconds beyond `i64::MAX` saturate.
    pub sim_time: Duration,
}

impl Stamp {
    /// A stamp from its parts.
    #[must_use]
    pub fn new(robot_id: RobotId, tick: u64, sequence: u64, sim_time: Duration) -> Self {
        Self { robot_id, tick, sequence, sim_time }
    }
}

/// A core value with the [`Stamp`] of the message that carries it. The wire form depends
/// on `T`: `Stamped<sim::RobotState>` ↔ `v1::RobotState`, `Stamped<Velocity>` ↔
/// `v1::VelocityCommand`, `Stamped<ekf::Estimate>` ↔ `v1::Estimate`,
/// `Stamped<sensor::Measurement>` ↔ `v1::Measurement`,
/// `Stamped<TrackingError>` ↔ `v1::TrackingErrorSample`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stamped<T> {
    /// Robot, tick, sequence and time.
    pub stamp: Stamp,
    /// The payload.
    pub value: T,
}

impl<T> Stamped<T> {
    /// A stamped value.
    #[must_use]
    pub fn new(stamp: Stamp, value: T) -> Self {
        Self { stamp, value }
    }
}

impl From<&Stamped<Measurement>> for StampedMeasurement {
    /// The measurement as the EKF fuses it, stamped with the tick it describes.
    fn from(m: &Stamped<Measurement>) -> Self {
        StampedMeasurement { stamp: m.stamp.tick, measurement: m.value }
    }
}

/// How the plant advances time: a `v1::ClockMode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClockMode {
    /// The plant steps only once every controller has answered the tick.
    Lockstep,
    /// The plant steps every `dt` of wall-clock time, whoever has answered.
    RealTime,
}

/// The plant's clock after a tick: a `v1::Clock`, published once every robot's state of
/// tick [`tick`](Self::tick) has been sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ClockTick {
    /// The tick just completed, `k`.
    pub tick: u64,
    /// The plant's clock message counter.
    pub sequence: u64,
    /// Simulated time of the tick, `k · dt` since the start of the run. On the wire as a
    /// `google.protobuf.Duration`; seconds beyond `i64::MAX` saturate.
    pub sim_time: Duration,
    /// Increases by one each time the formation changes; followers fetch the new
    /// formation when it differs from theirs.
    pub formation_epoch: u64,
    /// How the plant advances time.
    pub mode: ClockMode,
    /// True while the plant holds time still.
    pub paused: bool,
    /// True on the last clock of a run.
    pub finished: bool,
    /// The number of ticks the run lasts; `0` means unbounded.
    pub total_ticks: u64,
    /// The Monte Carlo run index whose seed streams the plant uses.
    pub run: u64,
    /// The fleet leader's controller is not live at this tick.
    pub leader_absent: bool,
    /// How many controllers the plant waits for at this tick.
    pub controllers: u32,
}

/// Waypoint minus pose in the world frame, the heading difference wrapped into `(−π, π]`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct WorldError {
    /// World x difference, metres.
    pub dx: f64,
    /// World y difference, metres.
    pub dy: f64,
    /// Heading difference, radians.
    pub dtheta: f64,
}

impl WorldError {
    /// `reference − pose` in the world frame.
    #[must_use]
    pub fn between(reference: &Pose, pose: &Pose) -> Self {
        Self {
            dx: reference.x - pose.x,
            dy: reference.y - pose.y,
            dtheta: angle_diff(reference.theta, pose.theta),
        }
    }
}

/// One follower's tracking error at one tick; the follower is the [`Stamp`]'s robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingError {
    /// The robot the follower follows.
    pub leader: RobotId,
    /// The waypoint, from the leader's true pose.
    pub waypoint: Pose,
    /// The error posture in the follower's true frame.
    pub error: ErrorPosture,
    /// The same error in the world frame.
    pub world_error: WorldError,
    /// The method the follower runs.
    pub controller: Method,
}

impl TrackingError {
    /// The error of a follower at `pose` tracking `waypoint`, in both frames.
    #[must_use]
    pub fn new(leader: RobotId, waypoint: Pose, pose: &Pose, controller: Method) -> Self {
        Self {
            leader,
            waypoint,
            error: ErrorPosture::between(&waypoint, pose),
            world_error: WorldError::between(&waypoint, pose),
            controller,
        }
    }
}

/// One follower's place in the formation and how it is controlled: a `v1::FollowerSpec`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FollowerSettings {
    /// Follower, leader, distance and bearing.
    pub slot: FollowerSlot,
    /// Localisation method.
    pub controller: Method,
    /// Tracking law form, gains and limits.
    pub tracking: StableTracking,
    /// Which reference velocity the law is given.
    pub reference: ReferenceVelocity,
}

/// A validated formation with every follower's settings: a `v1::Formation`.
#[derive(Debug, Clone, PartialEq)]
pub struct FormationSettings {
    formation: Formation,
    followers: Vec<FollowerSettings>,
}

impl FormationSettings {
    /// Validates the formation the settings describe (core's [`FormationSpec::validate`]).
    pub fn new(leader: RobotId, followers: Vec<FollowerSettings>) -> Result<Self, FormationError> {
        let spec = FormationSpec { leader, followers: followers.iter().map(|f| f.slot.clone()).collect() };
        Ok(Self { formation: spec.validate()?, followers })
    }

    /// The validated formation.
    #[must_use]
    pub fn formation(&self) -> &Formation {
        &self.formation
    }

    /// The fleet leader.
    #[must_use]
    pub fn leader(&self) -> &RobotId {
        self.formation.leader()
    }

    /// Every follower's settings, in the formation's follower order.
    #[must_use]
    pub fn followers(&self) -> &[FollowerSettings] {
        &self.followers
    }

    /// One follower's settings.
    #[must_use]
    pub fn follower(&self, id: &RobotId) -> Option<&FollowerSettings> {
        self.followers.iter().find(|f| &f.slot.id == id)
    }

    /// The validated formation and the settings, in the formation's follower order.
    #[must_use]
    pub fn into_parts(self) -> (Formation, Vec<FollowerSettings>) {
        (self.formation, self.followers)
    }
}

/// One row of Table 1: a `v1::Table1Row`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Table1Entry {
    /// The method.
    pub method: Method,
    /// The input noise of the case.
    pub noise: InputNoise,
    /// How the errors were aggregated.
    pub aggregation: Aggregation,
    /// The RMS errors measured (θ in degrees).
    pub rms: RmsTriple,
    /// The paper's values for the case, if it has them.
    pub paper: Option<RmsTriple>,
}

/// A scenario's Table 1 results: a `v1::ScenarioSummary`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioResults {
    /// The scenario's name.
    pub scenario: String,
    /// Root seed.
    pub seed: u64,
    /// Monte Carlo runs per case.
    pub runs: u64,
    /// Simulation step, seconds.
    pub dt: f64,
    /// Simulated length of each run.
    pub duration: Duration,
    /// The rows, in the order produced.
    pub rows: Vec<Table1Entry>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use flotilla_core::{Gains, TrackingLaw, VelocityLimits};
    use std::f64::consts::PI;

    #[test]
    fn tracking_error_in_both_frames() {
        let pose = Pose::new(1.0, 1.0, PI / 2.0);
        let waypoint = Pose::new(1.0, 2.0, -3.0);
        let e = TrackingError::new("leader".into(), waypoint, &pose, Method::Ekf);
        assert!((e.error.x - 1.0).abs() < 1e-15 && e.error.y.abs() < 1e-15, "{e:?}");
        assert_eq!((e.world_error.dx, e.world_error.dy), (0.0, 1.0));
        // −3 − π/2 is below −π, so the difference wraps by one turn.
        assert!((e.world_error.dtheta - (-3.0 - PI / 2.0 + 2.0 * PI)).abs() < 1e-12);
        assert_eq!(e.world_error.dtheta, e.error.theta);
    }

    #[test]
    fn stamped_measurement_for_the_ekf() {
        let z = Measurement::RangeBearing { range: 0.2, bearing: -0.1, leader: Pose::new(1.0, 0.0, 0.0) };
        let stamped = Stamped::new(Stamp::new("f1".into(), 9, 4, Duration::from_millis(90)), z);
        let m = StampedMeasurement::from(&stamped);
        assert_eq!(m.stamp, 9);
        assert_eq!(m.measurement, z);
    }

    #[test]
    fn formation_settings_validate() {
        let tracking =
            StableTracking::new(TrackingLaw::Paper, Gains::PAPER_PRINTED, VelocityLimits::NONE).unwrap();
        let follower = |id: &str, leader: &str| FollowerSettings {
            slot: FollowerSlot { id: id.into(), leader: leader.into(), distance: 0.2, bearing: 0.0 },
            controller: Method::StableTracking,
            tracking,
            reference: ReferenceVelocity::Leader,
        };
        let ok = FormationSettings::new("leader".into(), vec![follower("b", "a"), follower("a", "leader")])
            .unwrap();
        assert_eq!(ok.formation().topological_order(), [1, 0]);
        assert_eq!(ok.follower(&"b".into()).unwrap().slot.leader.as_str(), "a");
        let err = FormationSettings::new("leader".into(), vec![follower("a", "b"), follower("b", "a")])
            .unwrap_err();
        assert!(matches!(err, FormationError::Cycle { .. }), "{err}");
    }
}
