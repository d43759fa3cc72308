//! Every conversion between the generated `flotilla.v1` types and core values.
//!
//! Core → wire is `From` and cannot fail. Wire → core is `TryFrom` with a [`WireError`]
//! naming the message and field at fault: a missing message field, an `UNSPECIFIED` or
//! unknown enum value, a NaN or infinite number, an invalid robot id, a covariance that is
//! not 9 values, a measurement with no reading, gains or limits the controller rejects, or a formation core's
//! [`FormationSpec::validate`](flotilla_core::FormationSpec::validate) rejects.
//! Headings (and measured bearings) are wrapped into `(−π, π]` on the way in.
//!
//! | core | wire |
//! |---|---|
//! | [`Pose`] | [`v1::Pose2D`] |
//! | [`Velocity`] | [`v1::Velocity2D`] |
//! | [`ErrorPosture`] | [`v1::ErrorPosture`] |
//! | [`WorldError`] | [`v1::WorldError`] |
//! | `(TrackingLaw, Gains)` | [`v1::TrackingGains`] |
//! | [`VelocityLimits`] | [`v1::VelocityLimits`] |
//! | [`Stamped`]`<sim::RobotState>` | [`v1::RobotState`] |
//! | [`Stamped`]`<Velocity>` | [`v1::VelocityCommand`] |
//! | [`Stamped`]`<ekf::Estimate>` | [`v1::Estimate`] |
//! | [`Stamped`]`<sensor::Measurement>` | [`v1::Measurement`] |
//! | [`ClockTick`] | [`v1::Clock`] |
//! | [`Stamped`]`<TrackingError>` | [`v1::TrackingErrorSample`] |
//! | [`FollowerSettings`] | [`v1::FollowerSpec`] |
//! | [`FormationSettings`] (or just a core [`Formation`], one way) | [`v1::Formation`] |
//! | [`Table1Entry`] | [`v1::Table1Row`] |
//! | [`ScenarioResults`] | [`v1::ScenarioSummary`] |
//!
//! Enums map one to one, their `UNSPECIFIED` value excepted.

use std::time::Duration;

use flotilla_core::ekf::Estimate;
use flotilla_core::formation::{FollowerSlot, Formation, RobotId, is_valid_robot_id};
use flotilla_core::sensor::Measurement;
use flotilla_core::sim::RobotState;
use flotilla_core::stats::RmsTriple;
use flotilla_core::transition::SlotTransition;
use flotilla_core::{
    ErrorPosture, Gains, InputNoise, NoiseScaling, Pose, ReferenceVelocity, StableTracking, TrackingLaw,
    Velocity, VelocityLimits, wrap_angle,
};
use nalgebra::Matrix3;

use crate::codec::WireMessage;
use crate::error::WireError;
use crate::model::{
    Aggregation, ClockMode, ClockTick, FollowerSettings, FormationSettings, Method, ScenarioResults, Stamp,
    Stamped, Table1Entry, TrackingError, WorldError,
};
use crate::v1;

// ---------------------------------------------------------------------------------------
// Field helpers: each check names the message and field it is about.

fn finite(message: &'static str, field: &'static str, value: f64) -> Result<f64, WireError> {
    if value.is_finite() { Ok(value) } else { Err(WireError::NonFinite { message, field, value }) }
}

fn non_negative(message: &'static str, field: &'static str, value: f64) -> Result<f64, WireError> {
    let value = finite(message, field, value)?;
    if value >= 0.0 {
        Ok(value)
    } else {
        Err(WireError::InvalidValue { message, field, reason: format!("must be non-negative, got {value}") })
    }
}

fn required<T>(message: &'static str, field: &'static str, value: Option<T>) -> Result<T, WireError> {
    value.ok_or(WireError::MissingField { message, field })
}

fn robot_id(message: &'static str, field: &'static str, id: String) -> Result<RobotId, WireError> {
    if is_valid_robot_id(&id) {
        Ok(RobotId(id))
    } else {
        Err(WireError::InvalidRobotId { message, field, id })
    }
}

/// A generated enum from its raw field value; `UNSPECIFIED` is left to the caller's match.
fn known<E: TryFrom<i32>>(message: &'static str, field: &'static str, value: i32) -> Result<E, WireError> {
    E::try_from(value).map_err(|_| WireError::UnknownEnum { message, field, value })
}

/// A `std` duration as the wire's `google.protobuf.Duration` (seconds saturate at `i64::MAX`).
#[must_use]
pub fn duration_to_wire(d: Duration) -> prost_types::Duration {
    prost_types::Duration {
        seconds: i64::try_from(d.as_secs()).unwrap_or(i64::MAX),
        // Always below 10⁹, so it fits.
        nanos: i32::try_from(d.subsec_nanos()).unwrap_or(i32::MAX),
    }
}

fn duration_from_wire(
    message: &'static str,
    field: &'static str,
    d: Option<prost_types::Duration>,
) -> Result<Duration, WireError> {
    let d = required(message, field, d)?;
    let invalid = |reason: String| WireError::InvalidValue { message, field, reason };
    let seconds = u64::try_from(d.seconds).map_err(|_| invalid(format!("must not be negative, got {d}")))?;
    let nanos = u32::try_from(d.nanos)
        .ok()
        .filter(|n| *n < 1_000_000_000)
        .ok_or_else(|| invalid(format!("nanos must be in [0, 10^9), got {}", d.nanos)))?;
    Ok(Duration::new(seconds, nanos))
}

fn stamp_from_wire(
    message: &'static str,
    id: String,
    tick: u64,
    sequence: u64,
    sim_time: Option<prost_types::Duration>,
) -> Result<Stamp, WireError> {
    Ok(Stamp {
        robot_id: robot_id(message, "robot_id", id)?,
        tick,
        sequence,
        sim_time: duration_from_wire(message, "sim_time", sim_time)?,
    })
}

// ---------------------------------------------------------------------------------------
// Enums.

impl From<Method> for v1::Controller {
    fn from(c: Method) -> Self {
        match c {
            Method::StableTracking => v1::Controller::StableTracking,
            Method::Ekf => v1::Controller::Ekf,
        }
    }
}

fn controller(message: &'static str, field: &'static str, raw: i32) -> Result<Method, WireError> {
    match known(message, field, raw)? {
        v1::Controller::Unspecified => Err(WireError::UnspecifiedEnum { message, field }),
        v1::Controller::StableTracking => Ok(Method::StableTracking),
        v1::Controller::Ekf => Ok(Method::Ekf),
    }
}

impl From<TrackingLaw> for v1::TrackingLaw {
    fn from(law: TrackingLaw) -> Self {
        match law {
            TrackingLaw::Paper => v1::TrackingLaw::Paper,
            TrackingLaw::Kanayama => v1::TrackingLaw::Kanayama,
        }
    }
}

fn tracking_law(message: &'static str, field: &'static str, raw: i32) -> Result<TrackingLaw, WireError> {
    match known(message, field, raw)? {
        v1::TrackingLaw::Unspecified => Err(WireError::UnspecifiedEnum { message, field }),
        v1::TrackingLaw::Paper => Ok(TrackingLaw::Paper),
        v1::TrackingLaw::Kanayama => Ok(TrackingLaw::Kanayama),
    }
}

impl From<ReferenceVelocity> for v1::ReferenceVelocity {
    fn from(r: ReferenceVelocity) -> Self {
        match r {
            ReferenceVelocity::Leader => v1::ReferenceVelocity::Leader,
            ReferenceVelocity::Waypoint => v1::ReferenceVelocity::Waypoint,
        }
    }
}

fn reference(message: &'static str, field: &'static str, raw: i32) -> Result<ReferenceVelocity, WireError> {
    match known(message, field, raw)? {
        v1::ReferenceVelocity::Unspecified => Err(WireError::UnspecifiedEnum { message, field }),
        v1::ReferenceVelocity::Leader => Ok(ReferenceVelocity::Leader),
        v1::ReferenceVelocity::Waypoint => Ok(ReferenceVelocity::Waypoint),
    }
}

impl From<Aggregation> for v1::Aggregation {
    fn from(a: Aggregation) -> Self {
        match a {
            Aggregation::Ensemble => v1::Aggregation::Ensemble,
            Aggregation::PerRun => v1::Aggregation::PerRun,
        }
    }
}

fn aggregation(message: &'static str, field: &'static str, raw: i32) -> Result<Aggregation, WireError> {
    match known(message, field, raw)? {
        v1::Aggregation::Unspecified => Err(WireError::UnspecifiedEnum { message, field }),
        v1::Aggregation::Ensemble => Ok(Aggregation::Ensemble),
        v1::Aggregation::PerRun => Ok(Aggregation::PerRun),
    }
}

impl From<NoiseScaling> for v1::NoiseScaling {
    fn from(s: NoiseScaling) -> Self {
        match s {
            NoiseScaling::PerStep => v1::NoiseScaling::PerStep,
            NoiseScaling::Density => v1::NoiseScaling::Density,
        }
    }
}

fn noise_scaling(message: &'static str, field: &'static str, raw: i32) -> Result<NoiseScaling, WireError> {
    match known(message, field, raw)? {
        v1::NoiseScaling::Unspecified => Err(WireError::UnspecifiedEnum { message, field }),
        v1::NoiseScaling::PerStep => Ok(NoiseScaling::PerStep),
        v1::NoiseScaling::Density => Ok(NoiseScaling::Density),
    }
}

impl From<ClockMode> for v1::ClockMode {
    fn from(m: ClockMode) -> Self {
        match m {
            ClockMode::Lockstep => v1::ClockMode::Lockstep,
            ClockMode::RealTime => v1::ClockMode::RealTime,
        }
    }
}

fn clock_mode(message: &'static str, field: &'static str, raw: i32) -> Result<ClockMode, WireError> {
    match known(message, field, raw)? {
        v1::ClockMode::Unspecified => Err(WireError::UnspecifiedEnum { message, field }),
        v1::ClockMode::Lockstep => Ok(ClockMode::Lockstep),
        v1::ClockMode::RealTime => Ok(ClockMode::RealTime),
    }
}

// ---------------------------------------------------------------------------------------
// Geometry.

impl From<Pose> for v1::Pose2D {
    fn from(p: Pose) -> Self {
        Self { x: p.x, y: p.y, theta: p.theta }
    }
}

impl TryFrom<v1::Pose2D> for Pose {
    type Error = WireError;

    fn try_from(p: v1::Pose2D) -> Result<Self, WireError> {
        const M: &str = v1::Pose2D::FULL_NAME;
        Ok(Pose::new(finite(M, "x", p.x)?, finite(M, "y", p.y)?, finite(M, "theta", p.theta)?))
    }
}

impl From<Velocity> for v1::Velocity2D {
    fn from(v: Velocity) -> Self {
        Self { v: v.v, omega: v.omega }
    }
}

impl TryFrom<v1::Velocity2D> for Velocity {
    type Error = WireError;

    fn try_from(v: v1::Velocity2D) -> Result<Self, WireError> {
        const M: &str = v1::Velocity2D::FULL_NAME;
        Ok(Velocity::new(finite(M, "v", v.v)?, finite(M, "omega", v.omega)?))
    }
}

impl From<ErrorPosture> for v1::ErrorPosture {
    fn from(e: ErrorPosture) -> Self {
        Self { x_e: e.x, y_e: e.y, theta_e: e.theta }
    }
}

impl TryFrom<v1::ErrorPosture> for ErrorPosture {
    type Error = WireError;

    fn try_from(e: v1::ErrorPosture) -> Result<Self, WireError> {
        const M: &str = v1::ErrorPosture::FULL_NAME;
        Ok(ErrorPosture {
            x: finite(M, "x_e", e.x_e)?,
            y: finite(M, "y_e", e.y_e)?,
            theta: wrap_angle(finite(M, "theta_e", e.theta_e)?),
        })
    }
}

impl From<WorldError> for v1::WorldError {
    fn from(e: WorldError) -> Self {
        Self { dx: e.dx, dy: e.dy, dtheta: e.dtheta }
    }
}

impl TryFrom<v1::WorldError> for WorldError {
    type Error = WireError;

    fn try_from(e: v1::WorldError) -> Result<Self, WireError> {
        const M: &str = v1::WorldError::FULL_NAME;
        Ok(WorldError {
            dx: finite(M, "dx", e.dx)?,
            dy: finite(M, "dy", e.dy)?,
            dtheta: wrap_angle(finite(M, "dtheta", e.dtheta)?),
        })
    }
}

// ---------------------------------------------------------------------------------------
// Controller settings.

impl From<(TrackingLaw, Gains)> for v1::TrackingGains {
    fn from((law, gains): (TrackingLaw, Gains)) -> Self {
        Self { law: v1::TrackingLaw::from(law).into(), kx: gains.kx, ky: gains.ky, ktheta: gains.ktheta }
    }
}

impl TryFrom<v1::TrackingGains> for (TrackingLaw, Gains) {
    type Error = WireError;

    /// The law and gains; every gain must be finite and non-negative.
    fn try_from(g: v1::TrackingGains) -> Result<Self, WireError> {
        const M: &str = v1::TrackingGains::FULL_NAME;
        Ok((
            tracking_law(M, "law", g.law)?,
            Gains {
                kx: non_negative(M, "kx", g.kx)?,
                ky: non_negative(M, "ky", g.ky)?,
                ktheta: non_negative(M, "ktheta", g.ktheta)?,
            },
        ))
    }
}

impl From<VelocityLimits> for v1::VelocityLimits {
    /// An infinite bound is sent as an absent one.
    fn from(l: VelocityLimits) -> Self {
        let bound = |b: f64| (b != f64::INFINITY).then_some(b);
        Self { v_max: bound(l.v_max), omega_max: bound(l.omega_max) }
    }
}

impl TryFrom<v1::VelocityLimits> for VelocityLimits {
    type Error = WireError;

    /// Absent bounds (and `+∞`) are no bound; a present bound must be positive.
    fn try_from(l: v1::VelocityLimits) -> Result<Self, WireError> {
        const M: &str = v1::VelocityLimits::FULL_NAME;
        let bound = |field: &'static str, b: Option<f64>| match b {
            None => Ok(f64::INFINITY),
            Some(b) if b.is_nan() => Err(WireError::NonFinite { message: M, field, value: b }),
            Some(b) if b > 0.0 => Ok(b),
            Some(b) => Err(WireError::InvalidValue {
                message: M,
                field,
                reason: format!("must be positive, got {b}"),
            }),
        };
        Ok(VelocityLimits { v_max: bound("v_max", l.v_max)?, omega_max: bound("omega_max", l.omega_max)? })
    }
}

// ---------------------------------------------------------------------------------------
// Per-tick messages.

impl From<Stamped<RobotState>> for v1::RobotState {
    fn from(s: Stamped<RobotState>) -> Self {
        let Stamp { robot_id, tick, sequence, sim_time } = s.stamp;
        Self {
            robot_id: robot_id.0,
            tick,
            sequence,
            sim_time: Some(duration_to_wire(sim_time)),
            pose: Some(s.value.pose.into()),
            applied: Some(s.value.velocity.into()),
        }
    }
}

impl TryFrom<v1::RobotState> for Stamped<RobotState> {
    type Error = WireError;

    fn try_from(m: v1::RobotState) -> Result<Self, WireError> {
        const M: &str = v1::RobotState::FULL_NAME;
        let stamp = stamp_from_wire(M, m.robot_id, m.tick, m.sequence, m.sim_time)?;
        let pose = required(M, "pose", m.pose)?.try_into()?;
        let velocity = required(M, "applied", m.applied)?.try_into()?;
        Ok(Stamped::new(stamp, RobotState { pose, velocity }))
    }
}

/// The most entries a [`v1::FleetState`] may hold: a reader refuses a larger one before it
/// converts any entry (a fleet of 1000 followers is well inside).
pub const MAX_FLEET_STATE_ENTRIES: usize = 10_000;

/// A [`v1::FleetState`] of tick `tick` from every robot's stamped state of that tick.
#[must_use]
pub fn fleet_state(tick: u64, sequence: u64, states: Vec<v1::RobotState>) -> v1::FleetState {
    v1::FleetState { tick, sequence, states }
}

/// Every entry of `m`, checked: at most [`MAX_FLEET_STATE_ENTRIES`], each a valid
/// `RobotState` of the message's own tick, no robot twice. One bad entry refuses the whole
/// message: the plant never sends one, so it is not the plant's.
pub fn fleet_state_entries(m: v1::FleetState) -> Result<Vec<Stamped<RobotState>>, WireError> {
    const M: &str = v1::FleetState::FULL_NAME;
    if m.states.len() > MAX_FLEET_STATE_ENTRIES {
        return Err(WireError::InvalidValue {
            message: M,
            field: "states",
            reason: format!("{} entries, more than the {MAX_FLEET_STATE_ENTRIES} allowed", m.states.len()),
        });
    }
    let tick = m.tick;
    let mut seen = std::collections::HashSet::with_capacity(m.states.len());
    m.states
        .into_iter()
        .map(|entry| {
            let state = Stamped::<RobotState>::try_from(entry)?;
            if state.stamp.tick != tick {
                return Err(WireError::InvalidValue {
                    message: M,
                    field: "states",
                    reason: format!(
                        "the entry of `{}` is of tick {}, the message of tick {tick}",
                        state.stamp.robot_id, state.stamp.tick
                    ),
                });
            }
            if !seen.insert(state.stamp.robot_id.to_string()) {
                return Err(WireError::InvalidValue {
                    message: M,
                    field: "states",
                    reason: format!("robot `{}` appears twice", state.stamp.robot_id),
                });
            }
            Ok(state)
        })
        .collect()
}

impl From<Stamped<Velocity>> for v1::VelocityCommand {
    fn from(s: Stamped<Velocity>) -> Self {
        let Stamp { robot_id, tick, sequence, sim_time } = s.stamp;
        Self {
            robot_id: robot_id.0,
            tick,
            sequence,
            sim_time: Some(duration_to_wire(sim_time)),
            command: Some(s.value.into()),
            ..Self::default()
        }
    }
}

impl TryFrom<v1::VelocityCommand> for Stamped<Velocity> {
    type Error = WireError;

    fn try_from(m: v1::VelocityCommand) -> Result<Self, WireError> {
        const M: &str = v1::VelocityCommand::FULL_NAME;
        let stamp = stamp_from_wire(M, m.robot_id, m.tick, m.sequence, m.sim_time)?;
        Ok(Stamped::new(stamp, required(M, "command", m.command)?.try_into()?))
    }
}

impl From<Stamped<Estimate>> for v1::Estimate {
    fn from(s: Stamped<Estimate>) -> Self {
        let Stamp { robot_id, tick, sequence, sim_time } = s.stamp;
        let c = &s.value.covariance;
        Self {
            robot_id: robot_id.0,
            tick,
            sequence,
            sim_time: Some(duration_to_wire(sim_time)),
            pose: Some(s.value.pose.into()),
            // nalgebra stores column-major; the wire is row-major.
            covariance: (0..3).flat_map(|r| (0..3).map(move |col| c[(r, col)])).collect(),
        }
    }
}

impl TryFrom<v1::Estimate> for Stamped<Estimate> {
    type Error = WireError;

    fn try_from(m: v1::Estimate) -> Result<Self, WireError> {
        const M: &str = v1::Estimate::FULL_NAME;
        let stamp = stamp_from_wire(M, m.robot_id, m.tick, m.sequence, m.sim_time)?;
        let pose = required(M, "pose", m.pose)?.try_into()?;
        if m.covariance.len() != 9 {
            return Err(WireError::WrongLength {
                message: M,
                field: "covariance",
                expected: 9,
                actual: m.covariance.len(),
            });
        }
        for &value in &m.covariance {
            finite(M, "covariance", value)?;
        }
        let covariance = Matrix3::from_row_slice(&m.covariance);
        Ok(Stamped::new(stamp, Estimate { pose, covariance }))
    }
}

impl From<Stamped<Measurement>> for v1::Measurement {
    fn from(s: Stamped<Measurement>) -> Self {
        let Stamp { robot_id, tick, sequence, sim_time } = s.stamp;
        let reading = match s.value {
            Measurement::Pose(pose) => v1::measurement::Reading::Pose(pose.into()),
            Measurement::RangeBearing { range, bearing, leader } => {
                v1::measurement::Reading::RangeBearing(v1::RangeBearing {
                    range,
                    bearing,
                    leader: Some(leader.into()),
                })
            }
        };
        Self {
            robot_id: robot_id.0,
            tick,
            sequence,
            sim_time: Some(duration_to_wire(sim_time)),
            reading: Some(reading),
        }
    }
}

impl TryFrom<v1::Measurement> for Stamped<Measurement> {
    type Error = WireError;

    /// The reading, stamped with the tick it describes; the bearing and every heading are
    /// wrapped into `(−π, π]`.
    fn try_from(m: v1::Measurement) -> Result<Self, WireError> {
        const M: &str = v1::Measurement::FULL_NAME;
        const RB: &str = v1::RangeBearing::FULL_NAME;
        let stamp = stamp_from_wire(M, m.robot_id, m.tick, m.sequence, m.sim_time)?;
        let value = match required(M, "reading", m.reading)? {
            v1::measurement::Reading::Pose(pose) => Measurement::Pose(pose.try_into()?),
            v1::measurement::Reading::RangeBearing(rb) => Measurement::RangeBearing {
                range: finite(RB, "range", rb.range)?,
                bearing: wrap_angle(finite(RB, "bearing", rb.bearing)?),
                leader: required(RB, "leader", rb.leader)?.try_into()?,
            },
        };
        Ok(Stamped::new(stamp, value))
    }
}

impl From<ClockTick> for v1::Clock {
    fn from(c: ClockTick) -> Self {
        Self {
            tick: c.tick,
            sequence: c.sequence,
            sim_time: Some(duration_to_wire(c.sim_time)),
            formation_epoch: c.formation_epoch,
            mode: v1::ClockMode::from(c.mode).into(),
            paused: c.paused,
            finished: c.finished,
            total_ticks: c.total_ticks,
            run: c.run,
            leader_absent: c.leader_absent,
            controllers: c.controllers,
        }
    }
}

impl TryFrom<v1::Clock> for ClockTick {
    type Error = WireError;

    fn try_from(c: v1::Clock) -> Result<Self, WireError> {
        const M: &str = v1::Clock::FULL_NAME;
        Ok(ClockTick {
            tick: c.tick,
            sequence: c.sequence,
            sim_time: duration_from_wire(M, "sim_time", c.sim_time)?,
            formation_epoch: c.formation_epoch,
            mode: clock_mode(M, "mode", c.mode)?,
            paused: c.paused,
            finished: c.finished,
            total_ticks: c.total_ticks,
            run: c.run,
            leader_absent: c.leader_absent,
            controllers: c.controllers,
        })
    }
}

impl From<Stamped<TrackingError>> for v1::TrackingErrorSample {
    fn from(s: Stamped<TrackingError>) -> Self {
        let Stamp { robot_id, tick, sequence, sim_time } = s.stamp;
        let e = s.value;
        Self {
            robot_id: robot_id.0,
            leader_id: e.leader.0,
            tick,
            sequence,
            sim_time: Some(duration_to_wire(sim_time)),
            waypoint: Some(e.waypoint.into()),
            error: Some(e.error.into()),
            world_error: Some(e.world_error.into()),
            controller: v1::Controller::from(e.controller).into(),
        }
    }
}

impl TryFrom<v1::TrackingErrorSample> for Stamped<TrackingError> {
    type Error = WireError;

    fn try_from(m: v1::TrackingErrorSample) -> Result<Self, WireError> {
        const M: &str = v1::TrackingErrorSample::FULL_NAME;
        let stamp = stamp_from_wire(M, m.robot_id, m.tick, m.sequence, m.sim_time)?;
        let value = TrackingError {
            leader: robot_id(M, "leader_id", m.leader_id)?,
            waypoint: required(M, "waypoint", m.waypoint)?.try_into()?,
            error: required(M, "error", m.error)?.try_into()?,
            world_error: required(M, "world_error", m.world_error)?.try_into()?,
            controller: controller(M, "controller", m.controller)?,
        };
        Ok(Stamped::new(stamp, value))
    }
}

// ---------------------------------------------------------------------------------------
// Formation.

impl From<FollowerSettings> for v1::FollowerSpec {
    fn from(f: FollowerSettings) -> Self {
        let StableTracking { law, gains, limits } = f.tracking;
        Self {
            robot_id: f.slot.id.0,
            leader_id: f.slot.leader.0,
            distance: f.slot.distance,
            bearing: f.slot.bearing,
            controller: v1::Controller::from(f.controller).into(),
            gains: Some((law, gains).into()),
            reference: v1::ReferenceVelocity::from(f.reference).into(),
            limits: (limits != VelocityLimits::NONE).then(|| limits.into()),
        }
    }
}

impl TryFrom<v1::FollowerSpec> for FollowerSettings {
    type Error = WireError;

    /// One follower's settings. The slot is checked on its own (ids, finite values,
    /// `distance > 0`); how it fits the graph is checked by the enclosing formation.
    fn try_from(f: v1::FollowerSpec) -> Result<Self, WireError> {
        const M: &str = v1::FollowerSpec::FULL_NAME;
        let slot = FollowerSlot {
            id: robot_id(M, "robot_id", f.robot_id)?,
            leader: robot_id(M, "leader_id", f.leader_id)?,
            distance: finite(M, "distance", f.distance)?,
            bearing: finite(M, "bearing", f.bearing)?,
        };
        if slot.distance <= 0.0 {
            return Err(WireError::InvalidValue {
                message: M,
                field: "distance",
                reason: format!("must be positive, got {}", slot.distance),
            });
        }
        let (law, gains) = required(M, "gains", f.gains)?.try_into()?;
        let limits = f.limits.map(VelocityLimits::try_from).transpose()?.unwrap_or(VelocityLimits::NONE);
        let tracking = StableTracking::new(law, gains, limits)
            .map_err(|source| WireError::Control { message: M, source })?;
        Ok(FollowerSettings {
            slot,
            controller: controller(M, "controller", f.controller)?,
            tracking,
            reference: reference(M, "reference", f.reference)?,
        })
    }
}

impl From<&FormationSettings> for v1::Formation {
    fn from(f: &FormationSettings) -> Self {
        Self {
            leader_id: f.leader().0.clone(),
            followers: f.followers().iter().cloned().map(Into::into).collect(),
            transitions: Vec::new(),
        }
    }
}

impl From<FormationSettings> for v1::Formation {
    fn from(f: FormationSettings) -> Self {
        let (formation, followers) = f.into_parts();
        Self {
            leader_id: formation.into_spec().leader.0,
            followers: followers.into_iter().map(Into::into).collect(),
            transitions: Vec::new(),
        }
    }
}

impl From<(&RobotId, &SlotTransition)> for v1::SlotTransition {
    fn from((id, t): (&RobotId, &SlotTransition)) -> Self {
        Self {
            robot_id: id.0.clone(),
            from_distance: t.from_distance,
            from_bearing: t.from_bearing,
            start_tick: t.start_tick,
            ticks: t.ticks,
        }
    }
}

/// The wire word for what a follower's safety filter did.
#[must_use]
pub fn safety_action(outcome: flotilla_core::safety::FilterOutcome) -> v1::SafetyAction {
    use flotilla_core::safety::FilterOutcome;
    match outcome {
        FilterOutcome::Unchanged => v1::SafetyAction::Unchanged,
        FilterOutcome::Adjusted => v1::SafetyAction::Adjusted,
        FilterOutcome::Brake => v1::SafetyAction::Brake,
    }
}

/// The farthest a slot's move may start from its leader, metres: far beyond any formation
/// (1023 robots at 10 m spacing stay within a few hundred metres), far below overflow.
pub const MAX_TRANSITION_DISTANCE: f64 = 1.0e6;

/// The slot moves a formation message carries, by follower, checked: each names a
/// follower of `formation` once, with finite values and at least one tick.
pub fn formation_transitions(
    formation: &v1::Formation,
) -> Result<std::collections::BTreeMap<RobotId, SlotTransition>, WireError> {
    const M: &str = v1::SlotTransition::FULL_NAME;
    let mut out = std::collections::BTreeMap::new();
    for t in &formation.transitions {
        let id = robot_id(M, "robot_id", t.robot_id.clone())?;
        if !formation.followers.iter().any(|f| f.robot_id == t.robot_id) {
            return Err(WireError::InvalidValue {
                message: M,
                field: "robot_id",
                reason: format!("`{id}` is not a follower of the formation"),
            });
        }
        let transition = SlotTransition {
            from_distance: finite(M, "from_distance", t.from_distance)?,
            from_bearing: finite(M, "from_bearing", t.from_bearing)?,
            start_tick: t.start_tick,
            ticks: t.ticks,
        };
        if !transition.is_valid() {
            return Err(WireError::InvalidValue {
                message: M,
                field: "ticks",
                reason: "must be at least 1".into(),
            });
        }
        // A waypoint is placed this far from its leader: bounded before any arithmetic, so a
        // forged start cannot put a robot's target beyond the finite plane.
        if !(0.0..=MAX_TRANSITION_DISTANCE).contains(&transition.from_distance) {
            return Err(WireError::InvalidValue {
                message: M,
                field: "from_distance",
                reason: format!("{} m is outside [0, {MAX_TRANSITION_DISTANCE}] m", transition.from_distance),
            });
        }
        if out.insert(id.clone(), transition).is_some() {
            return Err(WireError::InvalidValue {
                message: M,
                field: "robot_id",
                reason: format!("`{id}` has two transitions"),
            });
        }
    }
    Ok(out)
}

impl TryFrom<v1::Formation> for FormationSettings {
    type Error = WireError;

    /// Converts every follower, then validates the graph with core's
    /// [`FormationSpec::validate`](flotilla_core::FormationSpec::validate).
    fn try_from(f: v1::Formation) -> Result<Self, WireError> {
        const M: &str = v1::Formation::FULL_NAME;
        let leader = robot_id(M, "leader_id", f.leader_id)?;
        let followers =
            f.followers.into_iter().map(FollowerSettings::try_from).collect::<Result<Vec<_>, _>>()?;
        FormationSettings::new(leader, followers)
            .map_err(|source| WireError::Formation { message: M, source })
    }
}

impl TryFrom<v1::Formation> for Formation {
    type Error = WireError;

    /// The validated graph only, follower settings dropped (still checked).
    fn try_from(f: v1::Formation) -> Result<Self, WireError> {
        Ok(FormationSettings::try_from(f)?.into_parts().0)
    }
}

// ---------------------------------------------------------------------------------------
// Results.

impl From<Table1Entry> for v1::Table1Row {
    fn from(e: Table1Entry) -> Self {
        Self {
            method: v1::Controller::from(e.method).into(),
            sigma_v: e.noise.sigma_v,
            sigma_omega: e.noise.sigma_omega,
            noise_scaling: v1::NoiseScaling::from(e.noise.scaling).into(),
            aggregation: v1::Aggregation::from(e.aggregation).into(),
            rms_x_m: e.rms.x,
            rms_y_m: e.rms.y,
            rms_theta_deg: e.rms.theta_deg,
            paper_x_m: e.paper.map(|p| p.x),
            paper_y_m: e.paper.map(|p| p.y),
            paper_theta_deg: e.paper.map(|p| p.theta_deg),
        }
    }
}

impl TryFrom<v1::Table1Row> for Table1Entry {
    type Error = WireError;

    fn try_from(r: v1::Table1Row) -> Result<Self, WireError> {
        const M: &str = v1::Table1Row::FULL_NAME;
        let paper = match (r.paper_x_m, r.paper_y_m, r.paper_theta_deg) {
            (None, None, None) => None,
            (Some(x), Some(y), Some(theta_deg)) => Some(RmsTriple {
                x: non_negative(M, "paper_x_m", x)?,
                y: non_negative(M, "paper_y_m", y)?,
                theta_deg: non_negative(M, "paper_theta_deg", theta_deg)?,
            }),
            (x, y, _) => {
                let field = if x.is_none() {
                    "paper_x_m"
                } else if y.is_none() {
                    "paper_y_m"
                } else {
                    "paper_theta_deg"
                };
                return Err(WireError::InvalidValue {
                    message: M,
                    field,
                    reason: "paper values come all three or none".into(),
                });
            }
        };
        Ok(Table1Entry {
            method: controller(M, "method", r.method)?,
            noise: InputNoise {
                sigma_v: non_negative(M, "sigma_v", r.sigma_v)?,
                sigma_omega: non_negative(M, "sigma_omega", r.sigma_omega)?,
                scaling: noise_scaling(M, "noise_scaling", r.noise_scaling)?,
            },
            aggregation: aggregation(M, "aggregation", r.aggregation)?,
            rms: RmsTriple {
                x: non_negative(M, "rms_x_m", r.rms_x_m)?,
                y: non_negative(M, "rms_y_m", r.rms_y_m)?,
                theta_deg: non_negative(M, "rms_theta_deg", r.rms_theta_deg)?,
            },
            paper,
        })
    }
}

impl From<ScenarioResults> for v1::ScenarioSummary {
    fn from(s: ScenarioResults) -> Self {
        Self {
            scenario: s.scenario,
            seed: s.seed,
            runs: s.runs,
            dt: s.dt,
            duration: Some(duration_to_wire(s.duration)),
            rows: s.rows.into_iter().map(Into::into).collect(),
        }
    }
}

impl TryFrom<v1::ScenarioSummary> for ScenarioResults {
    type Error = WireError;

    fn try_from(s: v1::ScenarioSummary) -> Result<Self, WireError> {
        const M: &str = v1::ScenarioSummary::FULL_NAME;
        if s.scenario.is_empty() {
            return Err(WireError::InvalidValue {
                message: M,
                field: "scenario",
                reason: "must not be empty".into(),
            });
        }
        let dt = finite(M, "dt", s.dt)?;
        if dt <= 0.0 {
            return Err(WireError::InvalidValue {
                message: M,
                field: "dt",
                reason: format!("must be positive, got {dt}"),
            });
        }
        Ok(ScenarioResults {
            scenario: s.scenario,
            seed: s.seed,
            runs: s.runs,
            dt,
            duration: duration_from_wire(M, "duration", s.duration)?,
            rows: s.rows.into_iter().map(Table1Entry::try_from).collect::<Result<_, _>>()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{decode, encode};
    use flotilla_core::FormationError;
    use std::f64::consts::{FRAC_PI_4, PI};

    fn stamp(id: &str) -> Stamp {
        Stamp::new(id.into(), 12, 13, Duration::from_millis(120))
    }

    fn wire_time(seconds: i64, nanos: i32) -> Option<prost_types::Duration> {
        Some(prost_types::Duration { seconds, nanos })
    }

    fn tracking() -> StableTracking {
        StableTracking::new(
            TrackingLaw::Kanayama,
            Gains { kx: 0.28, ky: 1.0, ktheta: 0.1 },
            VelocityLimits { v_max: 0.5, omega_max: f64::INFINITY },
        )
        .unwrap()
    }

    fn follower(id: &str, leader: &str, distance: f64, bearing: f64) -> FollowerSettings {
        FollowerSettings {
            slot: FollowerSlot { id: id.into(), leader: leader.into(), distance, bearing },
            controller: Method::StableTracking,
            tracking: tracking(),
            reference: ReferenceVelocity::Waypoint,
        }
    }

    #[test]
    fn a_fleet_state_gives_every_entry_or_is_refused_whole() {
        let entry = |id: &str, tick: u64| v1::RobotState { robot_id: id.into(), tick, ..robot_state_wire() };
        let good = fleet_state(12, 4, vec![entry("leader", 12), entry("f1", 12)]);
        let bytes = encode(&good);
        let entries = fleet_state_entries(decode::<v1::FleetState>(&bytes).unwrap()).unwrap();
        let ids: Vec<String> = entries.iter().map(|e| e.stamp.robot_id.to_string()).collect();
        assert_eq!(ids, ["leader", "f1"]);
        assert_eq!(entries[1].value.pose.x, 1.0);

        let err = |m: v1::FleetState| fleet_state_entries(m).unwrap_err().to_string();
        assert!(err(fleet_state(12, 4, vec![entry("f1", 12), entry("f1", 12)])).contains("appears twice"));
        assert!(
            err(fleet_state(12, 4, vec![entry("f1", 11)])).contains("of tick 11, the message of tick 12")
        );
        let mut nan = entry("f1", 12);
        nan.pose = Some(v1::Pose2D { x: f64::NAN, y: 0.0, theta: 0.0 });
        assert!(err(fleet_state(12, 4, vec![entry("leader", 12), nan])).contains("finite"));
        let huge = fleet_state(12, 4, vec![entry("f1", 12); MAX_FLEET_STATE_ENTRIES + 1]);
        assert!(err(huge).contains("more than the 10000 allowed"));
    }

    fn robot_state_wire() -> v1::RobotState {
        v1::RobotState {
            robot_id: "f1".into(),
            tick: 12,
            sequence: 13,
            sim_time: wire_time(0, 120_000_000),
            pose: Some(v1::Pose2D { x: 1.0, y: -2.0, theta: 0.5 }),
            applied: Some(v1::Velocity2D { v: 0.3, omega: -0.01 }),
        }
    }

    #[test]
    fn geometry_by_hand() {
        let p = v1::Pose2D::from(Pose::new(1.0, 2.0, 3.0));
        assert_eq!(p, v1::Pose2D { x: 1.0, y: 2.0, theta: 3.0 });
        // Headings are wrapped on the way in.
        let back = Pose::try_from(v1::Pose2D { x: 1.0, y: 2.0, theta: 3.0 * PI }).unwrap();
        assert!((back.theta - PI).abs() < 1e-12, "{back:?}");
        assert_eq!(Pose::try_from(v1::Pose2D { x: 0.0, y: 0.0, theta: -PI }).unwrap().theta, PI);
        assert_eq!(v1::Velocity2D::from(Velocity::new(0.3, -0.2)), v1::Velocity2D { v: 0.3, omega: -0.2 });
        let e = ErrorPosture { x: 0.01, y: -0.02, theta: 0.03 };
        assert_eq!(v1::ErrorPosture::from(e), v1::ErrorPosture { x_e: 0.01, y_e: -0.02, theta_e: 0.03 });
        assert_eq!(ErrorPosture::try_from(v1::ErrorPosture::from(e)).unwrap(), e);
        let w = WorldError { dx: 1.0, dy: 2.0, dtheta: -1.0 };
        assert_eq!(WorldError::try_from(v1::WorldError::from(w)).unwrap(), w);
    }

    #[test]
    fn controller_settings_by_hand() {
        let g = v1::TrackingGains::from((TrackingLaw::Paper, Gains::PAPER_PRINTED));
        assert_eq!(
            g,
            v1::TrackingGains { law: v1::TrackingLaw::Paper as i32, kx: 0.1, ky: 1.0, ktheta: 0.28 }
        );
        assert_eq!(<(TrackingLaw, Gains)>::try_from(g).unwrap(), (TrackingLaw::Paper, Gains::PAPER_PRINTED));
        let l = v1::VelocityLimits::from(VelocityLimits { v_max: 0.5, omega_max: f64::INFINITY });
        assert_eq!(l, v1::VelocityLimits { v_max: Some(0.5), omega_max: None });
        assert_eq!(v1::VelocityLimits::from(VelocityLimits::NONE), v1::VelocityLimits::default());
        assert_eq!(VelocityLimits::try_from(v1::VelocityLimits::default()).unwrap(), VelocityLimits::NONE);
        let inf = v1::VelocityLimits { v_max: Some(f64::INFINITY), omega_max: Some(2.0) };
        assert_eq!(
            VelocityLimits::try_from(inf).unwrap(),
            VelocityLimits { v_max: f64::INFINITY, omega_max: 2.0 }
        );
    }

    #[test]
    fn robot_state_by_hand() {
        let s: Stamped<RobotState> = robot_state_wire().try_into().unwrap();
        assert_eq!(s.stamp, stamp("f1"));
        assert_eq!(s.value.pose, Pose::new(1.0, -2.0, 0.5));
        assert_eq!(s.value.velocity, Velocity::new(0.3, -0.01));
        assert_eq!(v1::RobotState::from(s), robot_state_wire());
    }

    #[test]
    fn command_by_hand() {
        let c = Stamped::new(stamp("f2"), Velocity::new(0.25, 0.125));
        let wire = v1::VelocityCommand::from(c.clone());
        assert_eq!(wire.robot_id, "f2");
        assert_eq!(wire.sim_time, wire_time(0, 120_000_000));
        assert_eq!(wire.command, Some(v1::Velocity2D { v: 0.25, omega: 0.125 }));
        assert_eq!(Stamped::<Velocity>::try_from(wire).unwrap(), c);
    }

    #[test]
    fn estimate_covariance_is_row_major() {
        let covariance = Matrix3::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0);
        let e = Stamped::new(stamp("f3"), Estimate { pose: Pose::new(0.1, 0.2, 0.3), covariance });
        let wire = v1::Estimate::from(e.clone());
        assert_eq!(wire.covariance, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
        assert_eq!(Stamped::<Estimate>::try_from(wire).unwrap(), e);
    }

    fn range_bearing_wire() -> v1::Measurement {
        v1::Measurement {
            robot_id: "f2".into(),
            tick: 12,
            sequence: 13,
            sim_time: wire_time(0, 120_000_000),
            reading: Some(v1::measurement::Reading::RangeBearing(v1::RangeBearing {
                range: 0.25,
                bearing: -0.5,
                leader: Some(v1::Pose2D { x: 1.0, y: 2.0, theta: 0.125 }),
            })),
        }
    }

    fn clock_wire() -> v1::Clock {
        v1::Clock {
            tick: 12,
            sequence: 40,
            sim_time: wire_time(0, 120_000_000),
            formation_epoch: 2,
            mode: v1::ClockMode::Lockstep as i32,
            paused: false,
            finished: true,
            total_ticks: 24_000,
            run: 7,
            leader_absent: true,
            controllers: 4,
        }
    }

    #[test]
    fn measurements_by_hand() {
        let rb: Stamped<Measurement> = range_bearing_wire().try_into().unwrap();
        assert_eq!(rb.stamp, stamp("f2"));
        let leader = Pose::new(1.0, 2.0, 0.125);
        assert_eq!(rb.value, Measurement::RangeBearing { range: 0.25, bearing: -0.5, leader });
        assert_eq!(v1::Measurement::from(rb.clone()), range_bearing_wire());
        // The EKF's view: stamped with the measurement's tick.
        let fused = flotilla_core::ekf::StampedMeasurement::from(&rb);
        assert_eq!((fused.stamp, fused.measurement), (12, rb.value));

        let pose = Stamped::new(stamp("f1"), Measurement::Pose(Pose::new(0.5, -0.25, 1.0)));
        let wire = v1::Measurement::from(pose.clone());
        assert_eq!(
            wire.reading,
            Some(v1::measurement::Reading::Pose(v1::Pose2D { x: 0.5, y: -0.25, theta: 1.0 }))
        );
        assert_eq!(Stamped::<Measurement>::try_from(wire).unwrap(), pose);

        // Bearings and headings are wrapped on the way in.
        let mut wire = range_bearing_wire();
        wire.reading = Some(v1::measurement::Reading::RangeBearing(v1::RangeBearing {
            range: -0.01,
            bearing: -PI,
            leader: Some(v1::Pose2D { x: 0.0, y: 0.0, theta: 3.0 * PI }),
        }));
        let Measurement::RangeBearing { range, bearing, leader } =
            Stamped::<Measurement>::try_from(wire).unwrap().value
        else {
            panic!("not a range-bearing reading");
        };
        assert_eq!((range, bearing), (-0.01, PI));
        assert!((leader.theta - PI).abs() < 1e-12, "{leader:?}");
    }

    #[test]
    fn clock_by_hand() {
        let tick = ClockTick::try_from(clock_wire()).unwrap();
        assert_eq!(
            tick,
            ClockTick {
                tick: 12,
                sequence: 40,
                sim_time: Duration::from_millis(120),
                formation_epoch: 2,
                mode: ClockMode::Lockstep,
                paused: false,
                finished: true,
                total_ticks: 24_000,
                run: 7,
                leader_absent: true,
                controllers: 4,
            }
        );
        assert_eq!(v1::Clock::from(tick), clock_wire());
        let real = ClockTick { mode: ClockMode::RealTime, paused: true, total_ticks: 0, ..tick };
        assert_eq!(v1::Clock::from(real).mode, v1::ClockMode::RealTime as i32);
        assert_eq!(ClockTick::try_from(v1::Clock::from(real)).unwrap(), real);
    }

    #[test]
    fn measurement_and_clock_faults_are_named() {
        let mut m = range_bearing_wire();
        m.reading = None;
        let err = Stamped::<Measurement>::try_from(m).unwrap_err();
        assert_eq!(err, WireError::MissingField { message: "flotilla.v1.Measurement", field: "reading" });
        assert_eq!(err.to_string(), "flotilla.v1.Measurement.reading is missing");
        let mut m = range_bearing_wire();
        m.reading = Some(v1::measurement::Reading::RangeBearing(v1::RangeBearing {
            range: 0.2,
            bearing: 0.0,
            leader: None,
        }));
        assert_eq!(
            Stamped::<Measurement>::try_from(m).unwrap_err(),
            WireError::MissingField { message: "flotilla.v1.RangeBearing", field: "leader" }
        );
        let mut m = range_bearing_wire();
        m.sim_time = None;
        assert!(matches!(
            Stamped::<Measurement>::try_from(m),
            Err(WireError::MissingField { message: "flotilla.v1.Measurement", field: "sim_time" })
        ));
        let mut m = range_bearing_wire();
        m.robot_id = "f/2".into();
        assert!(matches!(
            Stamped::<Measurement>::try_from(m),
            Err(WireError::InvalidRobotId { message: "flotilla.v1.Measurement", field: "robot_id", .. })
        ));
        let mut c = clock_wire();
        c.sim_time = None;
        assert_eq!(
            ClockTick::try_from(c).unwrap_err(),
            WireError::MissingField { message: "flotilla.v1.Clock", field: "sim_time" }
        );
    }

    #[test]
    fn non_finite_readings_are_rejected() {
        let with = |range: f64, bearing: f64, leader_x: f64| v1::Measurement {
            reading: Some(v1::measurement::Reading::RangeBearing(v1::RangeBearing {
                range,
                bearing,
                leader: Some(v1::Pose2D { x: leader_x, y: 0.0, theta: 0.0 }),
            })),
            ..range_bearing_wire()
        };
        let err = Stamped::<Measurement>::try_from(with(f64::NAN, 0.0, 0.0)).unwrap_err();
        assert!(
            matches!(err, WireError::NonFinite { message: "flotilla.v1.RangeBearing", field: "range", .. }),
            "{err}"
        );
        let err = Stamped::<Measurement>::try_from(with(0.2, f64::INFINITY, 0.0)).unwrap_err();
        assert!(matches!(err, WireError::NonFinite { field: "bearing", .. }), "{err}");
        let err = Stamped::<Measurement>::try_from(with(0.2, 0.0, f64::NEG_INFINITY)).unwrap_err();
        assert!(
            matches!(err, WireError::NonFinite { message: "flotilla.v1.Pose2D", field: "x", .. }),
            "{err}"
        );
        let mut m = range_bearing_wire();
        m.reading = Some(v1::measurement::Reading::Pose(v1::Pose2D { x: 0.0, y: 0.0, theta: f64::NAN }));
        let err = Stamped::<Measurement>::try_from(m).unwrap_err();
        assert!(
            matches!(err, WireError::NonFinite { message: "flotilla.v1.Pose2D", field: "theta", .. }),
            "{err}"
        );
    }

    #[test]
    fn bad_clock_modes_are_rejected() {
        let mut c = clock_wire();
        c.mode = v1::ClockMode::Unspecified as i32;
        assert_eq!(
            ClockTick::try_from(c).unwrap_err(),
            WireError::UnspecifiedEnum { message: "flotilla.v1.Clock", field: "mode" }
        );
        // An unknown value survives decoding (proto3 enums are open) and is caught here.
        let mut c = clock_wire();
        c.mode = 9;
        let decoded = decode::<v1::Clock>(&encode(&c)).unwrap();
        assert_eq!(
            ClockTick::try_from(decoded).unwrap_err(),
            WireError::UnknownEnum { message: "flotilla.v1.Clock", field: "mode", value: 9 }
        );
    }

    #[test]
    fn tracking_sample_by_hand() {
        let waypoint = Pose::new(1.0, 0.0, 0.0);
        let value = TrackingError::new("leader".into(), waypoint, &Pose::default(), Method::Ekf);
        let wire = v1::TrackingErrorSample::from(Stamped::new(stamp("f1"), value.clone()));
        assert_eq!(wire.leader_id, "leader");
        assert_eq!(wire.controller, v1::Controller::Ekf as i32);
        assert_eq!(wire.error, Some(v1::ErrorPosture { x_e: 1.0, y_e: 0.0, theta_e: 0.0 }));
        assert_eq!(wire.world_error, Some(v1::WorldError { dx: 1.0, dy: 0.0, dtheta: 0.0 }));
        assert_eq!(Stamped::<TrackingError>::try_from(wire).unwrap().value, value);
    }

    #[test]
    fn formation_by_hand() {
        let settings = FormationSettings::new(
            "leader".into(),
            vec![follower("f1", "leader", 0.2, FRAC_PI_4), follower("f2", "f1", 0.3, -FRAC_PI_4)],
        )
        .unwrap();
        let wire = v1::Formation::from(&settings);
        assert_eq!(wire.leader_id, "leader");
        let f2 = &wire.followers[1];
        assert_eq!((f2.robot_id.as_str(), f2.leader_id.as_str(), f2.distance), ("f2", "f1", 0.3));
        assert_eq!(f2.reference, v1::ReferenceVelocity::Waypoint as i32);
        assert_eq!(f2.limits, Some(v1::VelocityLimits { v_max: Some(0.5), omega_max: None }));
        assert_eq!(FormationSettings::try_from(wire.clone()).unwrap(), settings);
        assert_eq!(v1::Formation::from(settings.clone()), wire);
        let formation = Formation::try_from(wire).unwrap();
        assert_eq!(formation, *settings.formation());
        // Unlimited commands travel without a limits message.
        let mut free = follower("f1", "leader", 0.2, 0.0);
        free.tracking.limits = VelocityLimits::NONE;
        assert_eq!(v1::FollowerSpec::from(free).limits, None);
    }

    #[test]
    fn table_by_hand() {
        let entry = Table1Entry {
            method: Method::StableTracking,
            noise: InputNoise { sigma_v: 0.01, sigma_omega: 0.01, scaling: NoiseScaling::PerStep },
            aggregation: Aggregation::Ensemble,
            rms: RmsTriple { x: 2.1e-4, y: 5.0e-4, theta_deg: 0.06 },
            paper: Some(RmsTriple { x: 2.0224e-4, y: 4.9353e-4, theta_deg: 0.0609 }),
        };
        let row = v1::Table1Row::from(entry);
        assert_eq!((row.paper_x_m, row.rms_theta_deg), (Some(2.0224e-4), 0.06));
        assert_eq!(row.aggregation, v1::Aggregation::Ensemble as i32);
        let summary = ScenarioResults {
            scenario: "paper".into(),
            seed: 42,
            runs: 100,
            dt: 0.01,
            duration: Duration::from_secs(240),
            rows: vec![entry, Table1Entry { paper: None, aggregation: Aggregation::PerRun, ..entry }],
        };
        let wire = v1::ScenarioSummary::from(summary.clone());
        assert_eq!(wire.duration, wire_time(240, 0));
        assert_eq!(wire.rows[1].paper_y_m, None);
        assert_eq!(ScenarioResults::try_from(wire).unwrap(), summary);
    }

    #[test]
    fn missing_fields_are_named() {
        let mut m = robot_state_wire();
        m.pose = None;
        assert_eq!(
            Stamped::<RobotState>::try_from(m).unwrap_err(),
            WireError::MissingField { message: "flotilla.v1.RobotState", field: "pose" }
        );
        let mut m = robot_state_wire();
        m.sim_time = None;
        assert_eq!(
            Stamped::<RobotState>::try_from(m).unwrap_err(),
            WireError::MissingField { message: "flotilla.v1.RobotState", field: "sim_time" }
        );
        let empty =
            v1::VelocityCommand { robot_id: "f1".into(), sim_time: wire_time(0, 0), ..Default::default() };
        assert_eq!(
            Stamped::<Velocity>::try_from(empty).unwrap_err(),
            WireError::MissingField { message: "flotilla.v1.VelocityCommand", field: "command" }
        );
        let spec = v1::FollowerSpec::from(follower("f1", "leader", 0.2, 0.0));
        let err = FollowerSettings::try_from(v1::FollowerSpec { gains: None, ..spec }).unwrap_err();
        assert_eq!(err, WireError::MissingField { message: "flotilla.v1.FollowerSpec", field: "gains" });
        assert_eq!(err.to_string(), "flotilla.v1.FollowerSpec.gains is missing");
    }

    #[test]
    fn non_finite_numbers_are_rejected() {
        let mut m = robot_state_wire();
        m.pose = Some(v1::Pose2D { x: 0.0, y: f64::NAN, theta: 0.0 });
        let err = Stamped::<RobotState>::try_from(m).unwrap_err();
        assert!(
            matches!(err, WireError::NonFinite { message: "flotilla.v1.Pose2D", field: "y", .. }),
            "{err}"
        );
        let err = Velocity::try_from(v1::Velocity2D { v: f64::INFINITY, omega: 0.0 }).unwrap_err();
        assert!(matches!(err, WireError::NonFinite { field: "v", .. }), "{err}");
        let err =
            ErrorPosture::try_from(v1::ErrorPosture { x_e: 0.0, y_e: 0.0, theta_e: f64::NAN }).unwrap_err();
        assert!(matches!(err, WireError::NonFinite { field: "theta_e", .. }), "{err}");
        let mut spec = v1::FollowerSpec::from(follower("f1", "leader", 0.2, 0.0));
        spec.bearing = f64::NEG_INFINITY;
        let err = FollowerSettings::try_from(spec).unwrap_err();
        assert!(matches!(err, WireError::NonFinite { field: "bearing", .. }), "{err}");
        let limits = v1::VelocityLimits { v_max: Some(f64::NAN), omega_max: None };
        assert!(matches!(VelocityLimits::try_from(limits), Err(WireError::NonFinite { field: "v_max", .. })));
        let mut summary = v1::ScenarioSummary::from(ScenarioResults {
            scenario: "s".into(),
            seed: 1,
            runs: 1,
            dt: 0.01,
            duration: Duration::from_secs(1),
            rows: vec![],
        });
        summary.dt = f64::NAN;
        assert!(matches!(ScenarioResults::try_from(summary), Err(WireError::NonFinite { field: "dt", .. })));
    }

    #[test]
    fn bad_enums_are_rejected() {
        let mut spec = v1::FollowerSpec::from(follower("f1", "leader", 0.2, 0.0));
        spec.controller = 0;
        assert_eq!(
            FollowerSettings::try_from(spec.clone()).unwrap_err(),
            WireError::UnspecifiedEnum { message: "flotilla.v1.FollowerSpec", field: "controller" }
        );
        spec.controller = 7;
        assert_eq!(
            FollowerSettings::try_from(spec.clone()).unwrap_err(),
            WireError::UnknownEnum { message: "flotilla.v1.FollowerSpec", field: "controller", value: 7 }
        );
        spec.controller = v1::Controller::Ekf as i32;
        spec.reference = 0;
        assert!(matches!(
            FollowerSettings::try_from(spec.clone()),
            Err(WireError::UnspecifiedEnum { field: "reference", .. })
        ));
        let gains = v1::TrackingGains { law: 0, kx: 1.0, ky: 1.0, ktheta: 1.0 };
        assert_eq!(
            <(TrackingLaw, Gains)>::try_from(gains).unwrap_err(),
            WireError::UnspecifiedEnum { message: "flotilla.v1.TrackingGains", field: "law" }
        );
        let row = v1::Table1Row { method: v1::Controller::Ekf as i32, ..Default::default() };
        assert!(matches!(
            Table1Entry::try_from(row),
            Err(WireError::UnspecifiedEnum { field: "noise_scaling", .. })
        ));
        // An unknown value survives decoding (proto3 enums are open) and is caught here.
        let mut sample = v1::TrackingErrorSample::from(Stamped::new(
            stamp("f1"),
            TrackingError::new("leader".into(), Pose::default(), &Pose::default(), Method::Ekf),
        ));
        sample.controller = -3;
        let decoded = decode::<v1::TrackingErrorSample>(&encode(&sample)).unwrap();
        assert!(matches!(
            Stamped::<TrackingError>::try_from(decoded),
            Err(WireError::UnknownEnum { field: "controller", value: -3, .. })
        ));
    }

    #[test]
    fn bad_covariance_is_rejected() {
        let e =
            Stamped::new(stamp("f3"), Estimate { pose: Pose::default(), covariance: Matrix3::identity() });
        let mut wire = v1::Estimate::from(e);
        wire.covariance.pop();
        assert_eq!(
            Stamped::<Estimate>::try_from(wire.clone()).unwrap_err(),
            WireError::WrongLength {
                message: "flotilla.v1.Estimate",
                field: "covariance",
                expected: 9,
                actual: 8
            }
        );
        wire.covariance.extend([0.0, 0.0]);
        assert!(matches!(
            Stamped::<Estimate>::try_from(wire.clone()),
            Err(WireError::WrongLength { actual: 10, .. })
        ));
        wire.covariance.pop();
        wire.covariance[4] = f64::NAN;
        assert!(matches!(
            Stamped::<Estimate>::try_from(wire),
            Err(WireError::NonFinite { field: "covariance", .. })
        ));
    }

    #[test]
    fn bad_ids_and_times_are_rejected() {
        let mut m = robot_state_wire();
        m.robot_id = "f 1".into();
        assert_eq!(
            Stamped::<RobotState>::try_from(m).unwrap_err(),
            WireError::InvalidRobotId {
                message: "flotilla.v1.RobotState",
                field: "robot_id",
                id: "f 1".into()
            }
        );
        let mut m = robot_state_wire();
        m.robot_id.clear();
        assert!(matches!(Stamped::<RobotState>::try_from(m), Err(WireError::InvalidRobotId { .. })));
        let mut spec = v1::FollowerSpec::from(follower("f1", "leader", 0.2, 0.0));
        spec.leader_id = "a/b".into();
        assert!(matches!(
            FollowerSettings::try_from(spec),
            Err(WireError::InvalidRobotId { field: "leader_id", .. })
        ));
        for (seconds, nanos) in [(-1, 0), (0, -1), (0, 1_000_000_000)] {
            let mut m = robot_state_wire();
            m.sim_time = wire_time(seconds, nanos);
            let err = Stamped::<RobotState>::try_from(m).unwrap_err();
            assert!(matches!(err, WireError::InvalidValue { field: "sim_time", .. }), "{err}");
        }
    }

    #[test]
    fn bad_settings_are_rejected() {
        let mut spec = v1::FollowerSpec::from(follower("f1", "leader", 0.2, 0.0));
        spec.distance = 0.0;
        assert!(matches!(
            FollowerSettings::try_from(spec.clone()),
            Err(WireError::InvalidValue { field: "distance", .. })
        ));
        spec.distance = 0.2;
        spec.gains = Some(v1::TrackingGains { law: 1, kx: -0.1, ky: 1.0, ktheta: 1.0 });
        assert!(matches!(
            FollowerSettings::try_from(spec.clone()),
            Err(WireError::InvalidValue { message: "flotilla.v1.TrackingGains", field: "kx", .. })
        ));
        spec.gains = Some((TrackingLaw::Paper, Gains::PAPER_PRINTED).into());
        spec.limits = Some(v1::VelocityLimits { v_max: Some(0.0), omega_max: None });
        assert!(matches!(
            FollowerSettings::try_from(spec),
            Err(WireError::InvalidValue { message: "flotilla.v1.VelocityLimits", field: "v_max", .. })
        ));
        let mut row = v1::Table1Row::from(Table1Entry {
            method: Method::Ekf,
            noise: InputNoise { sigma_v: 0.1, sigma_omega: 0.1, scaling: NoiseScaling::Density },
            aggregation: Aggregation::PerRun,
            rms: RmsTriple::default(),
            paper: None,
        });
        row.paper_y_m = Some(1.0);
        assert!(matches!(
            Table1Entry::try_from(row),
            Err(WireError::InvalidValue { field: "paper_x_m", .. })
        ));
        row.paper_y_m = None;
        row.sigma_v = -0.1;
        assert!(matches!(Table1Entry::try_from(row), Err(WireError::InvalidValue { field: "sigma_v", .. })));
    }

    #[test]
    fn a_formations_slot_moves_are_checked_before_use() {
        let settings =
            FormationSettings::new("leader".into(), vec![follower("f1", "leader", 0.2, 0.0)]).unwrap();
        let mut wire = v1::Formation::from(&settings);
        let good = v1::SlotTransition {
            robot_id: "f1".into(),
            from_distance: 0.2,
            from_bearing: 0.5,
            start_tick: 10,
            ticks: 200,
        };
        wire.transitions = vec![good.clone()];
        assert_eq!(formation_transitions(&wire).unwrap()[&RobotId::new("f1")].ticks, 200);
        for (bad, field) in [
            (v1::SlotTransition { from_distance: -1.0, ..good.clone() }, "from_distance"),
            (v1::SlotTransition { from_distance: 1e300, ..good.clone() }, "from_distance"),
            (v1::SlotTransition { from_bearing: f64::NAN, ..good.clone() }, "from_bearing"),
            (v1::SlotTransition { ticks: 0, ..good.clone() }, "ticks"),
            (v1::SlotTransition { robot_id: "f9".into(), ..good.clone() }, "robot_id"),
        ] {
            wire.transitions = vec![bad];
            let e = formation_transitions(&wire).unwrap_err();
            assert!(e.to_string().contains(field), "{field}: {e}");
        }
        wire.transitions = vec![good.clone(), good];
        assert!(formation_transitions(&wire).unwrap_err().to_string().contains("two transitions"));
    }

    #[test]
    fn invalid_formations_report_core_errors() {
        let wire = |followers: Vec<FollowerSettings>| v1::Formation {
            leader_id: "leader".into(),
            followers: followers.into_iter().map(Into::into).collect(),
            transitions: Vec::new(),
        };
        let cyclic = wire(vec![
            follower("a", "c", 0.2, 0.0),
            follower("b", "a", 0.2, 0.0),
            follower("c", "b", 0.2, 0.0),
        ]);
        let err = FormationSettings::try_from(cyclic).unwrap_err();
        let WireError::Formation {
            message: "flotilla.v1.Formation",
            source: FormationError::Cycle { cycle },
        } = &err
        else {
            panic!("{err}");
        };
        let names: Vec<_> = cyclic_names(cycle);
        assert_eq!(names, ["a", "c", "b", "a"]);
        assert!(err.to_string().contains("cycle"), "{err}");

        let unknown = wire(vec![follower("a", "ghost", 0.2, 0.0)]);
        assert!(matches!(
            Formation::try_from(unknown),
            Err(WireError::Formation { source: FormationError::UnknownLeader { .. }, .. })
        ));
        let duplicate = wire(vec![follower("a", "leader", 0.2, 0.0), follower("a", "leader", 0.3, 0.0)]);
        assert!(matches!(
            FormationSettings::try_from(duplicate),
            Err(WireError::Formation { source: FormationError::Duplicate { .. }, .. })
        ));
        let itself = wire(vec![follower("a", "a", 0.2, 0.0)]);
        assert!(matches!(
            FormationSettings::try_from(itself),
            Err(WireError::Formation { source: FormationError::FollowsItself { .. }, .. })
        ));
        let mut bad_leader = wire(vec![]);
        bad_leader.leader_id = String::new();
        assert!(matches!(
            FormationSettings::try_from(bad_leader),
            Err(WireError::InvalidRobotId { message: "flotilla.v1.Formation", field: "leader_id", .. })
        ));
    }

    fn cyclic_names(cycle: &[RobotId]) -> Vec<&str> {
        cycle.iter().map(RobotId::as_str).collect()
    }
}
