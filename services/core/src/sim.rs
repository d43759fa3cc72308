//! One deterministic run of a whole fleet, tick by tick, in-process.
//!
//! The tick protocol is the one the distributed fleet follows, so a lockstep run over the
//! network can reproduce this one bit for bit:
//!
//! 1. At tick `k` every robot has a true pose and the velocity the plant applied during the
//!    previous step (at `k = 0`, the leader's nominal velocity).
//! 2. The leader's command is its motion profile at `t = k dt`. Each follower reads its
//!    leader's state at `k` (pose and last applied velocity), computes its waypoint (eq. 2),
//!    and commands the tracking law on its own pose: the true one (stable tracking) or its
//!    EKF estimate (EKF baseline). The error sample of tick `k` is waypoint minus true pose.
//! 3. The plant adds input noise to every command, passes the result through the robots'
//!    [`ActuatorLimits`] (saturation; a non-finite command is refused and the robot
//!    brakes), and integrates every robot to `k + 1`.
//!
//! Randomness per robot comes from [`SeedTree`] streams addressed by the run and the
//! robot's name, and is drawn in the same amounts whatever the method or noise level.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use std::collections::VecDeque;

use crate::actuator::{ActuatorCounts, ActuatorLimits, ActuatorOutcome};
use crate::control::{ErrorPosture, StableTracking};
use crate::ekf::{DelayedEkf, Ekf, EkfConfig, Estimate, StampedMeasurement};
use crate::formation::{FollowerSlot, Formation, RobotId};
use crate::plant::{InputNoise, Integrator};
use crate::pose::{Pose, Velocity};
use crate::rng::{NoiseStream, Purpose, SeedTree};
use crate::safety::{BarrierConfig, FilterOutcome, Neighbour, SafetyFilter};
use crate::sensor::MeasurementModel;
use crate::transition::{Assignment, PlannedSlot, SlotTransition, SwitchError, plan_switch};
use crate::waypoint::{ReferenceVelocity, waypoint, waypoint_with_trig};

/// How the fleet leader's angular velocity varies with time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum OmegaProfile {
    /// `ω(t) = omega`.
    Constant {
        /// rad/s.
        omega: f64,
    },
    /// `ω(t) = amplitude · sin(2π t / period + phase)`: "changed smoothly".
    Sine {
        /// rad/s.
        amplitude: f64,
        /// Seconds.
        period: f64,
        /// Radians.
        #[serde(default)]
        phase: f64,
    },
}

/// The fleet leader's motion: constant speed, angular velocity from a profile.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaderMotion {
    /// Linear velocity, m/s.
    pub speed: f64,
    /// Angular velocity profile.
    pub omega: OmegaProfile,
}

impl LeaderMotion {
    /// The paper's leader: `v = 0.3 m/s`, with the given smooth turn profile.
    #[must_use]
    pub fn command_at(&self, t: f64) -> Velocity {
        let omega = match self.omega {
            OmegaProfile::Constant { omega } => omega,
            OmegaProfile::Sine { amplitude, period, phase } => {
                amplitude * crate::trig::sin(std::f64::consts::TAU * t / period + phase)
            }
        };
        Velocity::new(self.speed, omega)
    }
}

/// A control method of Table 1: what a follower localises from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Stable tracking on the true pose.
    StableTracking,
    /// Stable tracking on an EKF estimate (the baseline).
    Ekf,
}

impl Method {
    /// Both methods, in table order.
    pub const ALL: [Method; 2] = [Method::StableTracking, Method::Ekf];

    /// The name used in scenario files, tables, JSON and CSV.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Method::StableTracking => "stable-tracking",
            Method::Ekf => "ekf",
        }
    }
}

/// How each follower localises itself.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Localisation {
    /// It knows its true pose (the stable tracking method as the paper simulates it).
    TruePose,
    /// It estimates its pose with an EKF (the baseline).
    Ekf(EkfConfig),
}

/// What a follower runs: tracking law, reference velocity and localisation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FollowerConfig {
    /// Tracking law, gains and limits.
    pub tracking: StableTracking,
    /// Which reference velocity the law is given.
    pub reference: ReferenceVelocity,
    /// True pose or EKF estimate.
    pub localisation: Localisation,
}

/// Where followers start, relative to their waypoint at `t = 0`, in the waypoint's frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartOffset {
    /// Metres ahead of the waypoint (negative: behind).
    pub along: f64,
    /// Metres to the waypoint's left.
    #[serde(default)]
    pub left: f64,
    /// Radians of heading offset.
    #[serde(default)]
    pub heading: f64,
}

/// Everything one run needs.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Step, seconds.
    pub dt: f64,
    /// Number of ticks (error samples per follower).
    pub ticks: u64,
    /// Plant integrator.
    pub integrator: Integrator,
    /// Noise on every follower's commanded input (and the leader's, with
    /// `leader_input_noise`).
    pub noise: InputNoise,
    /// Whether the fleet leader's command gets the input noise too. The paper says the
    /// leader's velocity "is kept at 0.3 m/s": without noise, the leader drives its
    /// profile exactly (within the actuator limits).
    pub leader_input_noise: bool,
    /// What every robot's motors can do: the plant applies these limits to every
    /// (noisy) command it integrates. [`ActuatorLimits::DEFAULT`] never binds in the
    /// paper's experiment.
    pub actuator: ActuatorLimits,
    /// The leader's motion.
    pub leader_motion: LeaderMotion,
    /// The leader's pose at `t = 0`.
    pub leader_start: Pose,
    /// Where followers start relative to their waypoints.
    pub start_offset: StartOffset,
    /// The formation.
    pub formation: Formation,
    /// One configuration per follower, in the formation's follower order.
    pub followers: Vec<FollowerConfig>,
    /// How formation switches are planned.
    pub switching: Switching,
    /// The safety radius and the followers' safety filter.
    pub safety: Safety,
    /// Formation changes and holds at given ticks, in tick order.
    pub schedule: Vec<ScheduledChange>,
}

/// How a formation switch is planned ([`crate::transition`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Switching {
    /// Ticks each slot takes to move to its new place (0: it jumps, as before planned
    /// switches).
    pub transition_ticks: u64,
    /// How a switch to a named shape matches followers to slots.
    pub assignment: Assignment,
}

/// What the followers' safety filter does with the tracking law's command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FilterMode {
    /// No filter: the tracking law's command goes to the plant.
    #[default]
    Off,
    /// The filtered command goes to the plant.
    On,
    /// The filter runs and says what it would do; the tracking law's command goes to the
    /// plant.
    Monitor,
}

impl FilterMode {
    /// The mode's name, as a scenario writes it.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            FilterMode::Off => "off",
            FilterMode::On => "on",
            FilterMode::Monitor => "monitor",
        }
    }
}

/// The safety radius every robot keeps and the filter that keeps it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Safety {
    /// Off, on, or monitor-only.
    pub filter: FilterMode,
    /// The barrier's radius (`safety_radius`: pairs stay ≥ 2r apart) and gains.
    pub barrier: BarrierConfig,
}

impl Safety {
    /// The filter a follower runs, bounded by the robots' motors (`actuator`: a command
    /// the motors would cut could not keep its promise), and whether its command is sent;
    /// `None` with the filter off. The in-process simulation, the fleet's followers and a
    /// replay all make theirs here.
    pub fn filter_for(
        &self,
        actuator: &ActuatorLimits,
    ) -> Result<Option<(SafetyFilter, bool)>, SimConfigError> {
        if self.filter == FilterMode::Off {
            return Ok(None);
        }
        let limits =
            crate::control::VelocityLimits { v_max: actuator.v_max(), omega_max: actuator.omega_max() };
        let filter = SafetyFilter::new(self.barrier)
            .and_then(|f| f.with_limits(limits))
            .map_err(|e| SimConfigError::Safety(e.to_string()))?;
        Ok(Some((filter, self.filter == FilterMode::On)))
    }
}

/// A change a scenario schedules: at `tick`, `action`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScheduledChange {
    /// The tick it takes effect at.
    pub tick: u64,
    /// What happens.
    pub action: ScheduledAction,
}

/// What a [`ScheduledChange`] does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScheduledAction {
    /// Switch to these slots (one per follower), planned as [`Switching`] says, with
    /// `assignment` matching followers to them.
    Formation {
        /// The new slots; with [`Assignment::Optimal`] their names only label them.
        followers: Vec<FollowerSlot>,
        /// How followers are matched to the slots.
        assignment: Assignment,
    },
    /// Hold these robots still (their commands ignored) for `ticks` ticks.
    Hold {
        /// The robots held.
        robots: Vec<RobotId>,
        /// For how many ticks.
        ticks: u64,
    },
}

/// Why a [`SimConfig`] cannot be run.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SimConfigError {
    /// `dt` is not a positive finite number.
    #[error("dt must be positive and finite, got {0}")]
    BadStep(f64),
    /// `dt` is so long that a turn at `omega_max` overflows in one step.
    #[error("dt = {0} s is too long: omega_max · dt overflows")]
    StepTooLong(f64),
    /// A number in the configuration is not finite.
    #[error("{0} must be finite")]
    NonFinite(&'static str),
    /// A noise standard deviation is negative.
    #[error("{0} must be non-negative")]
    NegativeSigma(&'static str),
    /// The follower configurations do not match the formation.
    #[error("{configs} follower configurations for {followers} followers")]
    FollowerCount {
        /// Configurations given.
        configs: usize,
        /// Followers in the formation.
        followers: usize,
    },
    /// An EKF configuration is unusable.
    #[error("follower `{robot}`: {reason}")]
    BadEkf {
        /// The follower.
        robot: String,
        /// What is wrong.
        reason: &'static str,
    },
    /// A planned switch (a scheduled one, or one asked for) cannot be made.
    #[error("formation switch at tick {tick}: {error}")]
    Switch {
        /// The tick it was for.
        tick: u64,
        /// Why not.
        error: SwitchError,
    },
    /// The safety filter's configuration is unusable.
    #[error("safety: {0}")]
    Safety(String),
    /// The configuration needs what this runner does not do.
    #[error("{0}")]
    Unsupported(&'static str),
    /// A scheduled change is out of order or names a robot the run does not have.
    #[error("schedule: {0}")]
    Schedule(String),
    /// A formation change names a follower or leader the run does not have (or makes a
    /// follower follow itself).
    #[error("formation change: `{0}` is not a robot of this run that can take that place")]
    UnknownRobot(String),
    /// A robot's start pose overflows (a huge start offset, compounded down a chain).
    #[error("robot `{robot}` would start at a non-finite pose ({x}, {y}, {theta}): start offsets too large")]
    BadStart {
        /// The robot.
        robot: String,
        /// Its start x, metres.
        x: f64,
        /// Its start y, metres.
        y: f64,
        /// Its start heading, radians.
        theta: f64,
    },
    /// Driving at the actuators' top speed for the whole run could take a robot beyond
    /// the largest finite coordinate.
    #[error(
        "a robot starting {start} m from the origin could drive {reach} m in {seconds} s at \
         v_max = {v_max} m/s: beyond the range of f64"
    )]
    Unbounded {
        /// The start farthest out, metres (largest |x| or |y|).
        start: f64,
        /// `v_max · dt · ticks`, metres.
        reach: f64,
        /// `dt · ticks`, seconds.
        seconds: f64,
        /// The actuators' top speed, m/s.
        v_max: f64,
    },
}

impl SimConfig {
    /// Every robot's state at `t = 0` (leader first, then followers in formation order):
    /// the leader at its start pose, each follower at its waypoint plus the start offset,
    /// all moving at the leader's nominal velocity within the actuator limits.
    #[must_use]
    pub fn initial_states(&self) -> Vec<RobotState> {
        let formation = &self.formation;
        let names: Vec<&str> = formation.robots().map(|r| r.as_str()).collect();
        let index_of = |id: &str| names.iter().position(|n| *n == id).unwrap_or(0);
        // Nothing can have moved faster than its motors allow, even before the first step.
        let initial_velocity = self.actuator.clamp(self.leader_motion.command_at(0.0));
        let mut states =
            vec![RobotState { pose: self.leader_start, velocity: initial_velocity }; names.len()];
        for &i in formation.topological_order() {
            let slot = &formation.followers()[i];
            let w = waypoint(&states[index_of(slot.leader.as_str())].pose, slot.distance, slot.bearing);
            let o = self.start_offset;
            states[i + 1].pose = w.offset_local(o.along, o.left, o.heading);
        }
        states
    }

    /// Checks the configuration as a whole (the formation is already valid by type).
    pub fn validate(&self) -> Result<(), SimConfigError> {
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(SimConfigError::BadStep(self.dt));
        }
        if !(self.actuator.omega_max() * self.dt).is_finite() {
            return Err(SimConfigError::StepTooLong(self.dt));
        }
        let finite = [
            ("noise.sigma_v", self.noise.sigma_v),
            ("noise.sigma_omega", self.noise.sigma_omega),
            ("leader.speed", self.leader_motion.speed),
            ("leader_start", self.leader_start.x + self.leader_start.y + self.leader_start.theta),
            ("start_offset", self.start_offset.along + self.start_offset.left + self.start_offset.heading),
        ];
        for (name, value) in finite {
            if !value.is_finite() {
                return Err(SimConfigError::NonFinite(name));
            }
        }
        for (name, value) in
            [("noise.sigma_v", self.noise.sigma_v), ("noise.sigma_omega", self.noise.sigma_omega)]
        {
            if value < 0.0 {
                return Err(SimConfigError::NegativeSigma(name));
            }
        }
        let omega_ok = match self.leader_motion.omega {
            OmegaProfile::Constant { omega } => omega.is_finite(),
            OmegaProfile::Sine { amplitude, period, phase } => {
                amplitude.is_finite() && phase.is_finite() && period.is_finite() && period > 0.0
            }
        };
        if !omega_ok {
            return Err(SimConfigError::NonFinite("leader.omega (period must also be positive)"));
        }
        if self.followers.len() != self.formation.followers().len() {
            return Err(SimConfigError::FollowerCount {
                configs: self.followers.len(),
                followers: self.formation.followers().len(),
            });
        }
        self.check_start_and_reach()?;
        self.check_safety_and_schedule()?;
        for (slot, config) in self.formation.followers().iter().zip(&self.followers) {
            if let Localisation::Ekf(ekf) = config.localisation {
                let bad = |reason| SimConfigError::BadEkf { robot: slot.id.to_string(), reason };
                if ekf.period_ticks == 0 {
                    return Err(bad("measurement period must be at least one tick"));
                }
                if !ekf.measurement.is_valid() {
                    return Err(bad("measurement standard deviations must be positive and finite"));
                }
                let sigmas = [
                    ekf.process_noise.sigma_v,
                    ekf.process_noise.sigma_omega,
                    ekf.initial_sigma_xy,
                    ekf.initial_sigma_theta,
                ];
                if sigmas.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
                    return Err(bad(
                        "process and initial standard deviations must be finite and non-negative",
                    ));
                }
                if ekf.latency_ticks > 1 << 16 {
                    return Err(bad("measurement latency longer than 65536 ticks"));
                }
            }
        }
        Ok(())
    }

    /// The barrier's settings are usable when it runs, and every scheduled change is in
    /// tick order and names robots of the run (a change after the last tick never happens:
    /// a run cut short keeps its scenario's schedule).
    fn check_safety_and_schedule(&self) -> Result<(), SimConfigError> {
        self.safety.filter_for(&self.actuator)?;
        let robots: Vec<&str> = self.formation.robots().map(RobotId::as_str).collect();
        let mut last = 0;
        for change in &self.schedule {
            if change.tick < last {
                return Err(SimConfigError::Schedule(format!(
                    "a change at tick {} comes after one at tick {last}: list changes in time order",
                    change.tick
                )));
            }
            last = change.tick;
            match &change.action {
                ScheduledAction::Hold { robots: held, .. } => {
                    if let Some(r) = held.iter().find(|r| !robots.contains(&r.as_str())) {
                        return Err(SimConfigError::Schedule(format!(
                            "hold names `{r}`, not a robot of this run"
                        )));
                    }
                }
                ScheduledAction::Formation { followers, .. } => {
                    let mut given: Vec<&str> = followers.iter().map(|f| f.id.as_str()).collect();
                    given.sort_unstable();
                    let mut wanted: Vec<&str> = robots[1..].to_vec();
                    wanted.sort_unstable();
                    if given != wanted {
                        return Err(SimConfigError::Schedule(format!(
                            "the change at tick {} must place each follower once",
                            change.tick
                        )));
                    }
                    let spec = crate::formation::FormationSpec {
                        leader: self.formation.leader().clone(),
                        followers: followers.clone(),
                    };
                    if let Err(e) = spec.validate() {
                        return Err(SimConfigError::Schedule(format!(
                            "the change at tick {}: {e}",
                            change.tick
                        )));
                    }
                }
            }
        }
        Ok(())
    }

    /// Every start pose is finite, and no robot can leave the finite plane: the actuator
    /// limits bound every step, so the farthest start plus `v_max · dt · ticks` bounds
    /// every pose of the run.
    fn check_start_and_reach(&self) -> Result<(), SimConfigError> {
        let states = self.initial_states();
        let mut start: f64 = 0.0;
        for (id, state) in self.formation.robots().zip(&states) {
            let p = state.pose;
            if !p.is_finite() {
                return Err(SimConfigError::BadStart {
                    robot: id.to_string(),
                    x: p.x,
                    y: p.y,
                    theta: p.theta,
                });
            }
            start = start.max(p.x.abs()).max(p.y.abs());
        }
        let seconds = self.dt * self.ticks as f64;
        let v_max = self.actuator.v_max();
        let reach = v_max * seconds;
        if !(start + reach).is_finite() {
            return Err(SimConfigError::Unbounded { start, reach, seconds, v_max });
        }
        Ok(())
    }
}

/// A robot's state as the plant publishes it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RobotState {
    /// True pose.
    pub pose: Pose,
    /// The velocity the plant applied during the step that led here (noise included,
    /// within the actuator limits).
    pub velocity: Velocity,
}

/// A robot's state as a controller reads it at a tick, with its heading's `(sin θ, cos θ)`
/// (the plant keeps them; a follower process computes them once per state received).
#[derive(Debug, Clone, Copy)]
pub struct Observed<'a> {
    /// The state.
    pub state: &'a RobotState,
    /// `state.pose.heading_sin_cos()`.
    pub heading_sin_cos: (f64, f64),
}

impl<'a> Observed<'a> {
    /// `state`, its heading's trigonometry computed.
    #[must_use]
    pub fn new(state: &'a RobotState) -> Self {
        Self { state, heading_sin_cos: state.pose.heading_sin_cos() }
    }
}

/// What one follower did at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FollowerSample {
    /// The waypoint, from the leader's true pose.
    pub waypoint: Pose,
    /// Waypoint minus true pose, in the follower's true frame (the recorded error).
    pub error: ErrorPosture,
    /// The command sent to the plant (before input noise).
    pub command: Velocity,
    /// The EKF estimate the command was computed from, for EKF followers.
    pub estimate: Option<Estimate>,
    /// What the safety filter did (or, monitoring, would have done) with the tracking
    /// law's command; `None` with the filter off.
    pub safety: Option<FilterOutcome>,
    /// The tracking law's own command (`command` unless the filter changed it).
    pub nominal: Velocity,
}

/// The safety filter a follower's command passes through at one tick.
pub struct Guard<'a> {
    /// The filter (its scratch space is reused tick after tick).
    pub filter: &'a mut SafetyFilter,
    /// Whether the filtered command is sent ([`FilterMode::On`]) or only judged.
    pub apply: bool,
    /// Every other robot's state at this tick, in the fleet's robot order.
    pub neighbours: &'a [Neighbour],
}

/// Receives every tick of a run.
pub trait SampleSink {
    /// Called once per tick `k`, before the plant steps: `states[0]` is the leader,
    /// `states[i + 1]` and `followers[i]` the formation's follower `i`.
    fn on_tick(&mut self, tick: u64, states: &[RobotState], followers: &[FollowerSample]);
}

impl<F: FnMut(u64, &[RobotState], &[FollowerSample])> SampleSink for F {
    fn on_tick(&mut self, tick: u64, states: &[RobotState], followers: &[FollowerSample]) {
        self(tick, states, followers);
    }
}

enum Localiser {
    TruePose,
    Ekf(Box<EkfLocaliser>),
}

/// An EKF follower's filter and the measurements not yet delivered to it.
struct EkfLocaliser {
    filter: DelayedEkf,
    latency_ticks: u64,
    /// `(delivery tick, measurement)`, in delivery order.
    in_flight: VecDeque<(u64, StampedMeasurement)>,
}

/// One follower's controller: waypoint, tracking law and localisation. The in-process
/// simulation and the distributed follower service both drive this same type, tick by
/// tick, so they compute the same bits.
pub struct FollowerController {
    distance: f64,
    bearing: f64,
    /// `(sin β, cos β)` of `bearing`, kept with it (a waypoint needs them every tick).
    bearing_trig: (f64, f64),
    /// The slot's move to `(distance, bearing)` after a planned switch.
    transition: Option<SlotTransition>,
    tracking: StableTracking,
    reference: ReferenceVelocity,
    localiser: Localiser,
}

impl FollowerController {
    /// The controller of follower `slot` in run `run`, starting from its true initial pose
    /// (an EKF draws its initial estimate error around it from the robot's own stream).
    #[must_use]
    pub fn new(
        slot: &FollowerSlot,
        config: &FollowerConfig,
        initial: &Pose,
        integrator: Integrator,
        dt: f64,
        seeds: &SeedTree,
        run: u64,
    ) -> Self {
        let localiser = match config.localisation {
            Localisation::TruePose => Localiser::TruePose,
            Localisation::Ekf(ekf) => {
                let mut prior = seeds.stream(run, slot.id.as_str(), Purpose::InitialEstimate);
                let estimate = Pose::new(
                    initial.x + prior.normal(ekf.initial_sigma_xy),
                    initial.y + prior.normal(ekf.initial_sigma_xy),
                    initial.theta + prior.normal(ekf.initial_sigma_theta),
                );
                let filter = Ekf::new(estimate, &ekf, integrator, dt);
                Localiser::Ekf(Box::new(EkfLocaliser {
                    filter: DelayedEkf::new(filter, ekf.latency_ticks, ekf.latency_handling),
                    latency_ticks: ekf.latency_ticks,
                    in_flight: VecDeque::new(),
                }))
            }
        };
        Self {
            distance: slot.distance,
            bearing: slot.bearing,
            bearing_trig: crate::trig::sin_cos(slot.bearing),
            transition: None,
            tracking: config.tracking,
            reference: config.reference,
            localiser,
        }
    }

    /// Changes the desired distance and bearing (a formation change), from the next tick.
    pub fn set_geometry(&mut self, distance: f64, bearing: f64) {
        self.distance = distance;
        self.bearing = bearing;
        self.bearing_trig = crate::trig::sin_cos(bearing);
    }

    /// Sets the slot's move to the desired `(d, β)` (a planned switch), or none.
    pub fn set_transition(&mut self, transition: Option<SlotTransition>) {
        self.transition = transition;
    }

    /// The slot's move, if one is planned.
    #[must_use]
    pub fn transition(&self) -> Option<SlotTransition> {
        self.transition
    }

    /// The `(d, β)` the waypoint is placed at on `tick`: the desired one, or on its way
    /// there.
    #[must_use]
    pub fn geometry_at(&self, tick: u64) -> (f64, f64) {
        let to = (self.distance, self.bearing);
        self.transition.map_or(to, |t| t.geometry_at(tick, to))
    }

    /// Changes the tracking law's gains and limits (a formation change), from the next tick.
    pub fn set_tracking(&mut self, tracking: StableTracking) {
        self.tracking = tracking;
    }

    /// The desired `(d, β)`.
    #[must_use]
    pub fn geometry(&self) -> (f64, f64) {
        (self.distance, self.bearing)
    }

    /// Tick `tick`: the leader's state, the follower's own true state, and the measurement
    /// the plant drew for it at this tick, if any (EKF followers; it is delivered after the
    /// filter's latency). With a `guard` the command passes the safety filter (on the true
    /// poses) before it is sent (and before an EKF predicts with it).
    pub fn on_tick(
        &mut self,
        tick: u64,
        leader: Observed<'_>,
        own: Observed<'_>,
        measurement: Option<StampedMeasurement>,
        guard: Option<Guard<'_>>,
    ) -> FollowerSample {
        let (distance, bearing, bearing_trig) = match self.transition {
            None => (self.distance, self.bearing, self.bearing_trig),
            Some(_) => {
                let (d, b) = self.geometry_at(tick);
                (d, b, crate::trig::sin_cos(b))
            }
        };
        let (leader_trig, own_trig) = (leader.heading_sin_cos, own.heading_sin_cos);
        let (leader, own) = (leader.state, own.state);
        let w = waypoint_with_trig(&leader.pose, leader_trig, distance, bearing_trig);
        let error = ErrorPosture::with_trig(&w, &own.pose, own_trig.0, own_trig.1);
        let reference = self.reference.reference(leader.velocity, distance, bearing);
        let mut safety = None;
        let mut nominal = Velocity::ZERO;
        let guarded = |law: Velocity| {
            nominal = law;
            match guard {
                None => law,
                Some(g) => {
                    let filtered = g.filter.filter(&own.pose, law, g.neighbours);
                    safety = Some(filtered.outcome);
                    if g.apply { filtered.command } else { law }
                }
            }
        };
        let (command, estimate) = match &mut self.localiser {
            Localiser::TruePose => (guarded(self.tracking.command(&error, reference)), None),
            Localiser::Ekf(ekf) => {
                if let Some(m) = measurement {
                    ekf.in_flight.push_back((m.stamp + ekf.latency_ticks, m));
                }
                while ekf.in_flight.front().is_some_and(|(due, _)| *due <= tick) {
                    if let Some((_, m)) = ekf.in_flight.pop_front() {
                        // A refused correction (degenerate geometry, history too short)
                        // leaves the prediction in place, as a real filter would.
                        let _ = ekf.filter.fuse(tick, &m);
                    }
                }
                let estimate = ekf.filter.estimate();
                let (sin, cos) = ekf.filter.heading_sin_cos();
                let believed = ErrorPosture::with_trig(&w, &estimate.pose, sin, cos);
                let command = guarded(self.tracking.command(&believed, reference));
                ekf.filter.advance(tick, command);
                (command, Some(estimate))
            }
        };
        FollowerSample { waypoint: w, error, command, estimate, safety, nominal }
    }
}

/// `others` (every robot's state but the filtered one's, in the fleet's robot order: the
/// filter's ties resolve by it) as a safety filter's neighbours, into `out`.
pub fn gather_neighbours<'a>(others: impl IntoIterator<Item = &'a RobotState>, out: &mut Vec<Neighbour>) {
    out.clear();
    out.extend(others.into_iter().map(|s| Neighbour { pose: s.pose, velocity: s.velocity }));
}

/// A follower's sensor, owned by the plant: what it measures, how often, of which leader.
struct Sensor {
    model: MeasurementModel,
    period_ticks: u64,
    leader: usize,
    stream: NoiseStream,
}

/// The plant: the true state of every robot, the input noise, the actuators and the
/// sensors.
pub struct Plant {
    dt: f64,
    integrator: Integrator,
    noise: InputNoise,
    /// The fleet leader's input noise: `noise`, or none.
    leader_noise: InputNoise,
    actuator: ActuatorLimits,
    states: Vec<RobotState>,
    /// Per robot: what its actuators did on the last step (`None`: held, or no step yet).
    outcomes: Vec<Option<ActuatorOutcome>>,
    /// Per robot: commands saturated and refused since the start.
    counts: Vec<ActuatorCounts>,
    trig: Vec<(f64, f64)>,
    noise_streams: Vec<NoiseStream>,
    /// Per robot (leader first); `Some` for EKF followers.
    sensors: Vec<Option<Sensor>>,
}

impl Plant {
    /// The plant of run `run` of `config`: the leader at its start pose moving at its
    /// nominal velocity, each follower at its waypoint plus the start offset.
    pub fn new(config: &SimConfig, seeds: &SeedTree, run: u64) -> Result<Self, SimConfigError> {
        config.validate()?;
        let formation = &config.formation;
        let names: Vec<&str> = formation.robots().map(|r| r.as_str()).collect();
        let index_of = |id: &str| names.iter().position(|n| *n == id).unwrap_or(0);
        let states = config.initial_states();
        let mut sensors: Vec<Option<Sensor>> = vec![None];
        for (slot, fc) in formation.followers().iter().zip(&config.followers) {
            sensors.push(match fc.localisation {
                Localisation::TruePose => None,
                Localisation::Ekf(ekf) => Some(Sensor {
                    model: ekf.measurement,
                    period_ticks: ekf.period_ticks,
                    leader: index_of(slot.leader.as_str()),
                    stream: seeds.stream(run, slot.id.as_str(), Purpose::Measurement),
                }),
            });
        }
        Ok(Self {
            dt: config.dt,
            integrator: config.integrator,
            noise: config.noise,
            leader_noise: if config.leader_input_noise { config.noise } else { InputNoise::NONE },
            actuator: config.actuator,
            outcomes: vec![None; states.len()],
            counts: vec![ActuatorCounts::default(); states.len()],
            trig: states.iter().map(|s| s.pose.heading_sin_cos()).collect(),
            noise_streams: names.iter().map(|n| seeds.stream(run, n, Purpose::InputNoise)).collect(),
            states,
            sensors,
        })
    }

    /// Every robot's state (leader first, then followers in formation order).
    #[must_use]
    pub fn states(&self) -> &[RobotState] {
        &self.states
    }

    /// `(sin θ, cos θ)` of robot `index`'s true heading.
    #[must_use]
    pub fn trig(&self, index: usize) -> (f64, f64) {
        self.trig[index]
    }

    /// The measurement robot `index` takes at `tick`, if it has a sensor and one is due.
    /// Call once per robot per tick, before [`Plant::step`].
    pub fn measure(&mut self, index: usize, tick: u64) -> Option<StampedMeasurement> {
        let sensor = self.sensors.get_mut(index)?.as_mut()?;
        if !tick.is_multiple_of(sensor.period_ticks) {
            return None;
        }
        let truth = &self.states[index].pose;
        let leader = &self.states[sensor.leader].pose;
        Some(StampedMeasurement {
            stamp: tick,
            measurement: sensor.model.measure(truth, leader, &mut sensor.stream),
        })
    }

    /// Points robot `index`'s sensor at a new leader (a formation change re-parented it).
    pub fn set_sensor_leader(&mut self, index: usize, leader: usize) {
        if let Some(Some(sensor)) = self.sensors.get_mut(index)
            && leader < self.states.len()
        {
            sensor.leader = leader;
        }
    }

    /// The actuator limits every robot's commands go through.
    #[must_use]
    pub fn actuator_limits(&self) -> ActuatorLimits {
        self.actuator
    }

    /// What robot `index`'s actuators did with its command on the last step: `None` when
    /// it was held (or not commanded), before the first step, or for an unknown index.
    /// Comparing it with the step before tells when a robot starts being saturated.
    #[must_use]
    pub fn actuator_outcome(&self, index: usize) -> Option<ActuatorOutcome> {
        self.outcomes.get(index).copied().flatten()
    }

    /// How many of robot `index`'s commands were saturated and refused since the start
    /// (zero for an unknown index).
    #[must_use]
    pub fn actuator_counts(&self, index: usize) -> ActuatorCounts {
        self.counts.get(index).copied().unwrap_or_default()
    }

    /// Applies `commands[i]` (plus input noise, within the actuator limits) to robot `i`
    /// for one step.
    pub fn step(&mut self, commands: &[Velocity]) {
        self.step_holding(commands, &[]);
    }

    /// As [`Plant::step`], but robot `i` with `held[i]` true stays exactly where it is, at
    /// zero velocity: a robot braked to a stop does not drift with actuator noise. Its noise
    /// is drawn all the same, so each robot's noise at a tick does not depend on when it was
    /// held before; its command is ignored (neither limited nor counted).
    ///
    /// Every other command is noised, then limited by [`ActuatorLimits::limit`] from the
    /// velocity applied on the previous step: a NaN or infinite command (or one the noise
    /// made so) never reaches the integrator.
    pub fn step_holding(&mut self, commands: &[Velocity], held: &[bool]) {
        for (r, command) in commands.iter().enumerate().take(self.states.len()) {
            // A noise-free leader still draws its noise, so every stream stays aligned.
            let noise = if r == 0 { &self.leader_noise } else { &self.noise };
            let noisy = noise.apply(*command, self.dt, &mut self.noise_streams[r]);
            if held.get(r).copied().unwrap_or(false) {
                self.states[r].velocity = Velocity::ZERO;
                self.outcomes[r] = None;
                continue;
            }
            let (applied, outcome) = self.actuator.limit(noisy, self.states[r].velocity, self.dt);
            self.outcomes[r] = Some(outcome);
            self.counts[r].record(outcome);
            let (sin, cos) = self.trig[r];
            let pose = self.integrator.step_with_trig(&self.states[r].pose, sin, cos, applied, self.dt);
            self.states[r] = RobotState { pose, velocity: applied };
            self.trig[r] = pose.heading_sin_cos();
        }
    }
}

/// A fleet run in progress: the plant, the leader's motion and every follower's
/// controller, stepped together in-process.
pub struct FleetSim {
    dt: f64,
    ticks: u64,
    tick: u64,
    leader_motion: LeaderMotion,
    plant: Plant,
    /// Every robot, leader first, in the order of `states()`.
    ids: Vec<String>,
    /// Per follower: index of the robot it follows.
    leaders: Vec<usize>,
    followers: Vec<FollowerController>,
    commands: Vec<Velocity>,
    samples: Vec<FollowerSample>,
    /// Whether the fleet leader is absent (its controller lost): followers brake.
    leader_absent: bool,
    /// Ticks over which a follower brakes from its last command to a stop.
    brake_ticks: u64,
    /// Per follower: ticks braked so far, and the command it braked from.
    braking: Vec<(Option<u64>, Velocity)>,
    /// What a follower's controller is made from again when it restarts: per follower its
    /// place and configuration (kept current by [`FleetSim::set_follower`]), and the run's
    /// randomness, integrator and step.
    restart: Restart,
    /// How switches are planned.
    switching: Switching,
    /// The followers' safety filter and whether its command is sent (`None`: off).
    safety: Option<(SafetyFilter, bool)>,
    /// Every other robot's state, gathered for one follower's filter (reused).
    neighbours: Vec<Neighbour>,
    /// The scenario's changes still to come, in tick order.
    schedule: VecDeque<ScheduledChange>,
    /// Per robot: the first tick a scheduled hold no longer holds it.
    held_until: Vec<u64>,
    /// Per robot: held this tick (the caller's holds and the scheduled ones).
    held: Vec<bool>,
    /// Scheduled switches that could not be planned: their tick and why.
    refused: Vec<(u64, SwitchError)>,
}

/// What [`FleetSim::restart_follower`] needs.
struct Restart {
    slots: Vec<PlannedSlot>,
    configs: Vec<FollowerConfig>,
    seeds: SeedTree,
    run: u64,
    integrator: Integrator,
}

impl FleetSim {
    /// Sets up run number `run` of `config` with the randomness of `seeds`.
    pub fn new(config: &SimConfig, seeds: &SeedTree, run: u64) -> Result<Self, SimConfigError> {
        let plant = Plant::new(config, seeds, run)?;
        let names: Vec<&str> = config.formation.robots().map(|r| r.as_str()).collect();
        let leaders = config
            .formation
            .followers()
            .iter()
            .map(|s| names.iter().position(|n| *n == s.leader.as_str()).unwrap_or(0))
            .collect();
        let followers: Vec<FollowerController> = config
            .formation
            .followers()
            .iter()
            .zip(&config.followers)
            .enumerate()
            .map(|(i, (slot, fc))| {
                FollowerController::new(
                    slot,
                    fc,
                    &plant.states()[i + 1].pose,
                    config.integrator,
                    config.dt,
                    seeds,
                    run,
                )
            })
            .collect();
        let placeholder = FollowerSample {
            waypoint: Pose::default(),
            error: ErrorPosture::default(),
            command: Velocity::ZERO,
            estimate: None,
            safety: None,
            nominal: Velocity::ZERO,
        };
        let safety = config.safety.filter_for(&config.actuator)?;
        Ok(Self {
            switching: config.switching,
            safety,
            neighbours: Vec::with_capacity(names.len()),
            schedule: config.schedule.iter().cloned().collect(),
            held_until: vec![0; names.len()],
            held: vec![false; names.len()],
            refused: Vec::new(),
            dt: config.dt,
            ticks: config.ticks,
            tick: 0,
            leader_motion: config.leader_motion,
            commands: vec![Velocity::ZERO; names.len()],
            samples: vec![placeholder; followers.len()],
            leader_absent: false,
            brake_ticks: (1.0 / config.dt).round() as u64,
            braking: vec![(None, Velocity::ZERO); followers.len()],
            restart: Restart {
                slots: config.formation.followers().iter().cloned().map(PlannedSlot::fixed).collect(),
                configs: config.followers.clone(),
                seeds: *seeds,
                run,
                integrator: config.integrator,
            },
            ids: names.iter().map(|n| (*n).to_owned()).collect(),
            leaders,
            followers,
            plant,
        })
    }

    /// The current tick.
    #[must_use]
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// True once every tick has run.
    #[must_use]
    pub fn is_done(&self) -> bool {
        self.tick >= self.ticks
    }

    /// Every robot's state at the current tick (leader first).
    #[must_use]
    pub fn states(&self) -> &[RobotState] {
        self.plant.states()
    }

    /// Changes follower `slot.id`'s place and tracking law from the current tick on, as a
    /// distributed follower does at the first tick whose clock names a new formation
    /// epoch: the robot it follows, its desired distance and bearing, its gains and limits.
    /// Nothing changes when either robot is not one of the run's (or the follower would
    /// follow itself).
    pub fn set_follower(
        &mut self,
        planned: &PlannedSlot,
        tracking: StableTracking,
    ) -> Result<(), SimConfigError> {
        let slot = &planned.slot;
        let position = |id: &str| self.ids.iter().position(|r| r == id);
        let unknown = |id: &str| SimConfigError::UnknownRobot(id.to_owned());
        let robot = position(slot.id.as_str()).filter(|&p| p > 0).ok_or_else(|| unknown(slot.id.as_str()))?;
        let leader = position(slot.leader.as_str())
            .filter(|&p| p != robot)
            .ok_or_else(|| unknown(slot.leader.as_str()))?;
        self.leaders[robot - 1] = leader;
        self.followers[robot - 1].set_geometry(slot.distance, slot.bearing);
        self.followers[robot - 1].set_transition(planned.transition);
        self.followers[robot - 1].set_tracking(tracking);
        self.restart.slots[robot - 1] = planned.clone();
        self.restart.configs[robot - 1].tracking = tracking;
        Ok(())
    }

    /// Makes follower `id`'s controller again from its robot's pose now, with its current
    /// place and gains, and forgets its braking: what a fleet's follower process started
    /// again does at its first tick (an EKF's first estimate drawn around that pose anew).
    pub fn restart_follower(&mut self, id: &str) -> Result<(), SimConfigError> {
        let robot = self
            .ids
            .iter()
            .position(|r| r == id)
            .filter(|&p| p > 0)
            .ok_or_else(|| SimConfigError::UnknownRobot(id.to_owned()))?;
        let r = &self.restart;
        self.followers[robot - 1] = FollowerController::new(
            &r.slots[robot - 1].slot,
            &r.configs[robot - 1],
            &self.plant.states()[robot].pose,
            r.integrator,
            self.dt,
            &r.seeds,
            r.run,
        );
        self.followers[robot - 1].set_transition(r.slots[robot - 1].transition);
        self.braking[robot - 1] = (None, Velocity::ZERO);
        Ok(())
    }

    /// Whether the fleet leader is absent from the next tick on, as a fleet's clock says
    /// when the leader's controller is lost: every follower then brakes from its last
    /// command to a stop over `brake_ticks` ticks (1 s by default, the followers' default
    /// `--brake-time`), and takes its own commands again once the leader is back.
    pub fn set_leader_absent(&mut self, absent: bool, brake_ticks: u64) {
        self.leader_absent = absent;
        self.brake_ticks = brake_ticks;
    }

    /// Every follower's slot and its move, in formation order.
    #[must_use]
    pub fn planned_slots(&self) -> &[PlannedSlot] {
        &self.restart.slots
    }

    /// Switches the formation to `target` from the current tick on, planned as the
    /// scenario's [`Switching`] says (with `assignment` for the matching): what the fleet's
    /// plant does when a change is asked for. Returns the new slots; on error nothing
    /// changes.
    pub fn switch_formation(
        &mut self,
        target: &[FollowerSlot],
        assignment: Assignment,
    ) -> Result<Vec<PlannedSlot>, SimConfigError> {
        let leader = RobotId::new(&self.ids[0]);
        let plan = plan_switch(
            &leader,
            &self.restart.slots,
            target,
            assignment,
            self.tick,
            self.switching.transition_ticks,
        )
        .map_err(|error| SimConfigError::Switch { tick: self.tick, error })?;
        for planned in &plan {
            let tracking = self.restart.configs[self.follower_index(planned.slot.id.as_str())?].tracking;
            self.set_follower(planned, tracking)?;
        }
        Ok(plan)
    }

    fn follower_index(&self, id: &str) -> Result<usize, SimConfigError> {
        self.ids
            .iter()
            .position(|r| r == id)
            .filter(|&p| p > 0)
            .map(|p| p - 1)
            .ok_or_else(|| SimConfigError::UnknownRobot(id.to_owned()))
    }

    /// Scheduled switches that could not be planned: their tick and why (the formation
    /// kept).
    #[must_use]
    pub fn refused_switches(&self) -> &[(u64, SwitchError)] {
        &self.refused
    }

    /// Applies the scheduled changes of the current tick.
    fn apply_schedule(&mut self) {
        while self.schedule.front().is_some_and(|c| c.tick <= self.tick) {
            let Some(change) = self.schedule.pop_front() else { break };
            match change.action {
                ScheduledAction::Formation { followers, assignment } => {
                    if let Err(SimConfigError::Switch { tick, error }) =
                        self.switch_formation(&followers, assignment)
                    {
                        self.refused.push((tick, error));
                    }
                }
                ScheduledAction::Hold { robots, ticks } => {
                    for r in robots {
                        if let Some(i) = self.ids.iter().position(|id| *id == r.as_str()) {
                            self.held_until[i] = self.tick.saturating_add(ticks);
                        }
                    }
                }
            }
        }
    }

    /// The plant, for its actuator counts and outcomes ([`Plant::actuator_counts`]).
    #[must_use]
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// Runs one tick: commands, the sink, then the plant step.
    pub fn step(&mut self, sink: &mut impl SampleSink) {
        self.step_holding(sink, &[]);
    }

    /// As [`FleetSim::step`], with robot `i` held still where `held[i]` (its controller
    /// lost: [`Plant::step_holding`]), as a fleet's plant holds a robot whose controller
    /// stopped answering. The controllers are still run (their commands are ignored).
    pub fn step_holding(&mut self, sink: &mut impl SampleSink, held: &[bool]) {
        let k = self.tick;
        self.apply_schedule();
        self.commands[0] = self.leader_motion.command_at(k as f64 * self.dt);
        for (i, follower) in self.followers.iter_mut().enumerate() {
            let measurement = self.plant.measure(i + 1, k);
            let states = self.plant.states();
            let guard = match &mut self.safety {
                None => None,
                Some((filter, apply)) => {
                    let others = states.iter().enumerate().filter(|(r, _)| *r != i + 1).map(|(_, s)| s);
                    gather_neighbours(others, &mut self.neighbours);
                    Some(Guard { filter, apply: *apply, neighbours: &self.neighbours })
                }
            };
            let sample = follower.on_tick(
                k,
                Observed {
                    state: &states[self.leaders[i]],
                    heading_sin_cos: self.plant.trig(self.leaders[i]),
                },
                Observed { state: &states[i + 1], heading_sin_cos: self.plant.trig(i + 1) },
                measurement,
                guard,
            );
            // As a fleet's follower brakes while its clock says the leader is absent.
            let (braked, last) = &mut self.braking[i];
            self.commands[i + 1] = if self.leader_absent {
                let n = braked.get_or_insert(0);
                *n = n.saturating_add(1);
                let scale = 1.0 - (*n as f64 / self.brake_ticks.max(1) as f64).min(1.0);
                Velocity::new(last.v * scale, last.omega * scale)
            } else {
                *braked = None;
                *last = sample.command;
                sample.command
            };
            self.samples[i] = sample;
        }
        sink.on_tick(k, self.plant.states(), &self.samples);
        for (r, h) in self.held.iter_mut().enumerate() {
            *h = held.get(r).copied().unwrap_or(false) || self.held_until[r] > k;
        }
        self.plant.step_holding(&self.commands, &self.held);
        self.tick += 1;
    }

    /// Runs every remaining tick.
    pub fn run(&mut self, sink: &mut impl SampleSink) {
        while !self.is_done() {
            self.step(sink);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Gains, TrackingLaw, VelocityLimits};
    use crate::formation::FormationSpec;
    use crate::plant::NoiseScaling;
    use crate::sensor::MeasurementModel;

    fn config(localisation: Localisation, noise: f64) -> SimConfig {
        let tracking = StableTracking::new(
            TrackingLaw::Paper,
            Gains { kx: 0.28, ky: 1.0, ktheta: 0.1 },
            VelocityLimits::NONE,
        )
        .unwrap();
        SimConfig {
            dt: 0.01,
            ticks: 2000,
            integrator: Integrator::Euler,
            noise: InputNoise { sigma_v: noise, sigma_omega: noise, scaling: NoiseScaling::PerStep },
            leader_input_noise: true,
            actuator: ActuatorLimits::DEFAULT,
            leader_motion: LeaderMotion {
                speed: 0.3,
                omega: OmegaProfile::Sine { amplitude: 0.002, period: 60.0, phase: 0.0 },
            },
            leader_start: Pose::default(),
            start_offset: StartOffset { along: -0.003, left: 0.0, heading: 0.0 },
            formation: FormationSpec::paper_square().validate().unwrap(),
            followers: vec![
                FollowerConfig { tracking, reference: ReferenceVelocity::Leader, localisation };
                3
            ],
            switching: Switching::default(),
            safety: Safety::default(),
            schedule: Vec::new(),
        }
    }

    fn ekf() -> Localisation {
        Localisation::Ekf(EkfConfig {
            measurement: MeasurementModel::Pose { sigma_xy: 0.002, sigma_theta: 0.002 },
            period_ticks: 10,
            latency_ticks: 5,
            latency_handling: crate::ekf::LatencyHandling::Replay,
            process_noise: InputNoise { sigma_v: 0.01, sigma_omega: 0.01, scaling: NoiseScaling::PerStep },
            initial_sigma_xy: 0.001,
            initial_sigma_theta: 0.001,
        })
    }

    #[test]
    fn a_formation_change_and_a_held_robot_take_effect_from_the_tick_they_are_made() {
        let config = config(Localisation::TruePose, 0.01);
        let seeds = SeedTree::new(7);
        let mut changed = FleetSim::new(&config, &seeds, 0).unwrap();
        let mut same = FleetSim::new(&config, &seeds, 0).unwrap();
        let errors = |sim: &mut FleetSim, held: &[bool]| {
            let mut e = Vec::new();
            sim.step_holding(
                &mut |_, _: &[RobotState], f: &[FollowerSample]| e = f.iter().map(|x| x.error).collect(),
                held,
            );
            e
        };
        for _ in 0..10 {
            assert_eq!(errors(&mut changed, &[]), errors(&mut same, &[]));
        }
        let slot = config.formation.followers()[1].clone();
        let moved = FollowerSlot { distance: slot.distance + 0.5, ..slot.clone() };
        changed.set_follower(&PlannedSlot::fixed(moved), config.followers[1].tracking).unwrap();
        let (a, b) = (errors(&mut changed, &[]), errors(&mut same, &[]));
        assert_eq!(a[0], b[0], "the other followers are unchanged");
        let moved_by = (a[1].x - b[1].x).hypot(a[1].y - b[1].y);
        assert!((moved_by - 0.5).abs() < 0.01, "the slot moved 0.5 m: {:?} {:?}", a[1], b[1]);
        // A held robot stays exactly where it is, at zero velocity.
        let before = changed.states()[2];
        errors(&mut changed, &[false, false, true, false]);
        assert_eq!(changed.states()[2].pose, before.pose);
        assert_eq!(changed.states()[2].velocity, Velocity::ZERO);
        // Unknown robots, and a follower following itself, are refused and change nothing.
        let ghost = FollowerSlot { id: crate::formation::RobotId::new("ghost"), ..slot.clone() };
        assert!(changed.set_follower(&PlannedSlot::fixed(ghost), config.followers[1].tracking).is_err());
        let itself = FollowerSlot { leader: slot.id.clone(), ..slot.clone() };
        assert!(changed.set_follower(&PlannedSlot::fixed(itself), config.followers[1].tracking).is_err());
        let leader = FollowerSlot { id: crate::formation::RobotId::new("leader"), ..slot };
        assert!(changed.set_follower(&PlannedSlot::fixed(leader), config.followers[1].tracking).is_err());
    }

    #[test]
    fn followers_brake_to_a_stop_while_the_leader_is_absent_and_drive_again_after() {
        let config = config(Localisation::TruePose, 0.0);
        let mut sim = FleetSim::new(&config, &SeedTree::new(7), 0).unwrap();
        let step = |sim: &mut FleetSim| sim.step(&mut |_, _: &[RobotState], _: &[FollowerSample]| {});
        for _ in 0..50 {
            step(&mut sim);
        }
        let cruising = sim.states()[1].velocity;
        assert!(cruising.v > 0.1, "{cruising:?}");
        sim.set_leader_absent(true, 4);
        let mut speeds = Vec::new();
        for _ in 0..6 {
            step(&mut sim);
            speeds.push(sim.states()[1].velocity.v);
        }
        // 3/4, 2/4, 1/4 of the last command, then stopped (no noise in this run).
        assert!(speeds.windows(2).take(3).all(|w| w[1] < w[0]), "{speeds:?}");
        assert_eq!(&speeds[3..], &[0.0, 0.0, 0.0], "{speeds:?}");
        sim.set_leader_absent(false, 4);
        step(&mut sim);
        assert!(sim.states()[1].velocity.v > 0.1, "driving again: {:?}", sim.states()[1].velocity);
    }

    fn collect(config: &SimConfig, run: u64) -> Vec<(u64, Vec<RobotState>, Vec<ErrorPosture>)> {
        let mut out = Vec::new();
        let mut sim = FleetSim::new(config, &SeedTree::new(42), run).unwrap();
        sim.run(&mut |k, s: &[RobotState], f: &[FollowerSample]| {
            out.push((k, s.to_vec(), f.iter().map(|x| x.error).collect()))
        });
        out
    }

    /// With `leader_input_noise` off the leader drives its profile exactly, while every
    /// follower's noise is drawn from the same streams as with it on.
    #[test]
    fn a_noise_free_leader_drives_its_profile_and_leaves_the_followers_noise_alone() {
        let noisy = config(Localisation::TruePose, 0.1);
        let quiet = SimConfig { leader_input_noise: false, ..noisy.clone() };
        let (with, without) = (collect(&noisy, 3), collect(&quiet, 3));
        for (k, states, _) in &without[1..] {
            let profile = quiet.leader_motion.command_at((k - 1) as f64 * quiet.dt);
            assert_eq!(states[0].velocity, profile, "tick {k}: the leader applied its profile");
        }
        assert_ne!(with[1].1[0].velocity, without[1].1[0].velocity, "the noisy leader's differs");
        // Tick 1's follower velocities are their tick-0 commands plus noise; the commands
        // are equal (the same start), so the noise drawn is too.
        for r in 1..4 {
            assert_eq!(with[1].1[r].velocity, without[1].1[r].velocity, "follower {r}'s noise");
        }
    }

    #[test]
    fn starts_one_step_behind_in_the_square() {
        let c = config(Localisation::TruePose, 0.0);
        let samples = collect(&c, 0);
        assert_eq!(samples.len(), 2000);
        let (_, states, errors) = &samples[0];
        for e in errors {
            assert!((e.x - 0.003).abs() < 1e-12 && e.y.abs() < 1e-12 && e.theta.abs() < 1e-12, "{e:?}");
        }
        assert!((states[1].pose.distance_to(&states[3].pose) - 0.2).abs() < 1e-12);
    }

    #[test]
    fn noise_free_errors_vanish_on_a_straight_line() {
        let mut c = config(Localisation::TruePose, 0.0);
        c.leader_motion.omega = OmegaProfile::Constant { omega: 0.0 };
        let samples = collect(&c, 0);
        for e in &samples.last().unwrap().2 {
            // e^{-K_x t} = e^{-0.28 · 20} ≈ 0.0037 of the 3 mm start.
            assert!(e.x.abs() < 0.003 * 0.005 && e.y.abs() < 1e-12, "{e:?}");
        }
    }

    #[test]
    fn turning_leaves_the_offset_error_the_reference_choice_predicts() {
        // On a steady turn the waypoint moves along its heading at v_L + d ω_L sin β. Given
        // the leader's velocity as reference, the law settles where K_x x_e makes up the
        // difference: x_e ≈ d ω_L sin β / K_x. Given the waypoint's own motion, x_e nearly
        // vanishes, but the waypoint also slides sideways at d ω_L cos β, which the follower
        // can only match with a heading error θ_e ≈ atan(d ω_L cos β / v_w).
        let mut c = config(Localisation::TruePose, 0.0);
        c.ticks = 6000;
        let omega = 0.05;
        c.leader_motion.omega = OmegaProfile::Constant { omega };
        let f1 = |c: &SimConfig| collect(c, 0).last().unwrap().2[0];
        let e = f1(&c);
        let predicted = 0.2 * omega * std::f64::consts::FRAC_PI_4.sin() / 0.28;
        assert!((e.x - predicted).abs() < 0.05 * predicted, "{e:?} vs {predicted}");
        for f in &mut c.followers {
            f.reference = ReferenceVelocity::Waypoint;
        }
        let e = f1(&c);
        assert!(e.x.abs() < 0.05 * predicted, "{e:?}");
        let (d, beta) = (0.2, std::f64::consts::FRAC_PI_4);
        let slide_heading = (d * omega * beta.cos() / (0.3 + d * omega * beta.sin())).atan();
        assert!((e.theta - slide_heading).abs() < 0.1 * slide_heading, "{e:?} vs {slide_heading}");
    }

    #[test]
    fn held_robots_stay_put_and_keep_their_noise_in_step() {
        let c = config(Localisation::TruePose, 0.1);
        let seeds = SeedTree::new(42);
        let (mut free, mut held) = (Plant::new(&c, &seeds, 0).unwrap(), Plant::new(&c, &seeds, 0).unwrap());
        let go = vec![Velocity::new(0.3, 0.1); free.states().len()];
        free.step(&go);
        let before = held.states()[1].pose;
        held.step_holding(&go, &[false, true]);
        assert_eq!(held.states()[1].pose, before);
        assert_eq!(held.states()[1].velocity, Velocity::ZERO);
        assert_eq!(held.states()[0], free.states()[0], "an unheld robot is untouched by another's hold");
        // The next step draws the same noise as a plant that never held the robot.
        free.step(&go);
        held.step(&go);
        assert_eq!(held.states()[1].velocity, free.states()[1].velocity);
    }

    #[test]
    fn the_plant_saturates_refuses_and_counts_per_robot() {
        let mut c = config(Localisation::TruePose, 0.0);
        c.actuator = ActuatorLimits::new(0.5, 1.0, Some(10.0), None).unwrap();
        let mut plant = Plant::new(&c, &SeedTree::new(1), 0).unwrap();
        assert_eq!(plant.actuator_outcome(0), None, "no step yet");
        let fast = Velocity::new(5.0, 0.2);
        let nan = Velocity::new(f64::NAN, 0.0);
        // Leader too fast, f1 NaN, f2 fine, f3 held with an infinite command.
        let commands = [fast, nan, Velocity::new(0.3, 0.0), Velocity::new(f64::INFINITY, 0.0)];
        let before = plant.states()[3];
        plant.step_holding(&commands, &[false, false, false, true]);
        let s = plant.states();
        // Cut to v_max, then ramped from 0.3 m/s at the start by 10 m/s² × 0.01 s.
        assert!((s[0].velocity.v - 0.4).abs() < 1e-12, "{:?}", s[0]);
        assert!(matches!(plant.actuator_outcome(0), Some(ActuatorOutcome::Saturated(x)) if x.accel && x.v));
        // The NaN is refused: braking from 0.3 m/s at 10 m/s², never integrated.
        assert!((s[1].velocity.v - 0.2).abs() < 1e-12 && s[1].pose.is_finite(), "{:?}", s[1]);
        assert_eq!(plant.actuator_outcome(1), Some(ActuatorOutcome::Refused));
        assert_eq!(plant.actuator_outcome(2), Some(ActuatorOutcome::Applied));
        assert_eq!((plant.actuator_outcome(3), s[3].pose), (None, before.pose), "held: ignored");
        for _ in 0..99 {
            plant.step(&commands);
        }
        let s = plant.states();
        assert_eq!(s[0].velocity.v, 0.5);
        assert!(s.iter().all(|r| r.pose.is_finite() && r.velocity.is_finite()), "{s:?}");
        assert_eq!(plant.actuator_counts(0), ActuatorCounts { saturated: 100, refused: 0 });
        assert_eq!(plant.actuator_counts(1), ActuatorCounts { saturated: 0, refused: 100 });
        assert_eq!(plant.actuator_counts(2), ActuatorCounts::default());
        assert_eq!(plant.actuator_counts(3), ActuatorCounts { saturated: 0, refused: 99 });
        assert_eq!(plant.actuator_counts(99), ActuatorCounts::default());
        assert_eq!(s[1].velocity, Velocity::ZERO, "braked to a stop");
    }

    #[test]
    fn starts_and_runs_that_overflow_are_refused() {
        // Found by the scenario fuzz: a start offset of -1e308 is finite, but a follower of
        // a follower is offset twice and would start at -inf.
        let mut c = config(Localisation::TruePose, 0.0);
        c.start_offset.along = -1e308;
        assert!(c.validate().is_ok(), "one offset from the leader is still finite");
        c.formation = FormationSpec {
            leader: crate::formation::RobotId::new("leader"),
            followers: vec![
                FollowerSlot { id: "f1".into(), leader: "leader".into(), distance: 0.2, bearing: 0.5 },
                FollowerSlot { id: "f2".into(), leader: "f1".into(), distance: 0.2, bearing: 0.5 },
            ],
        }
        .validate()
        .unwrap();
        c.followers.truncate(2);
        let e = c.validate().unwrap_err();
        assert!(matches!(&e, SimConfigError::BadStart { robot, .. } if robot == "f2"), "{e}");
        assert!(Plant::new(&c, &SeedTree::new(1), 0).is_err());
        // Top speed for the whole run from far out: beyond f64.
        let mut c = config(Localisation::TruePose, 0.0);
        c.leader_start.x = 1.5e308;
        c.actuator = ActuatorLimits::new(1e307, 1.0, None, None).unwrap();
        assert!(matches!(c.validate(), Err(SimConfigError::Unbounded { .. })));
        let mut c = config(Localisation::TruePose, 0.0);
        c.dt = 1e308;
        assert!(matches!(c.validate(), Err(SimConfigError::StepTooLong(_))));
    }

    #[test]
    fn same_seed_same_bits_different_run_different_bits() {
        let c = config(ekf(), 0.01);
        assert_eq!(collect(&c, 3), collect(&c, 3));
        assert_ne!(collect(&c, 3), collect(&c, 4));
    }

    #[test]
    fn both_methods_see_the_same_input_noise() {
        // With the same seed and run, the leader's trajectory (driven by the profile and its
        // input noise only) is identical under both methods.
        let a = collect(&config(Localisation::TruePose, 0.1), 1);
        let b = collect(&config(ekf(), 0.1), 1);
        for ((_, sa, _), (_, sb, _)) in a.iter().zip(&b) {
            assert_eq!(sa[0], sb[0]);
        }
    }

    #[test]
    fn rejects_bad_configs() {
        let mut c = config(Localisation::TruePose, 0.01);
        c.dt = 0.0;
        assert!(matches!(FleetSim::new(&c, &SeedTree::new(1), 0), Err(SimConfigError::BadStep(_))));
        let mut c = config(Localisation::TruePose, 0.01);
        c.followers.pop();
        assert!(matches!(c.validate(), Err(SimConfigError::FollowerCount { .. })));
        let mut c = config(Localisation::TruePose, 0.01);
        c.noise.sigma_v = f64::NAN;
        assert!(c.validate().is_err());
        let mut c = config(ekf(), 0.01);
        if let Localisation::Ekf(e) = &mut c.followers[1].localisation {
            e.period_ticks = 0;
        }
        assert!(matches!(c.validate(), Err(SimConfigError::BadEkf { .. })));
    }
}
