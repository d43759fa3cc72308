//! The scenario schema. Each field is documented with its unit; defaults are the paper's
//! where it states one.

use std::num::NonZeroU32;

use flotilla_core::actuator::ActuatorLimits;
use flotilla_core::control::{Gains, StableTracking, TrackingLaw, VelocityLimits};
use flotilla_core::ekf::{EkfConfig, LatencyHandling};
use flotilla_core::formation::{FollowerSlot, Formation, FormationSpec, RobotId};
use flotilla_core::plant::{InputNoise, Integrator, NoiseScaling};
use flotilla_core::pose::Pose;
use flotilla_core::safety::BarrierConfig;
use flotilla_core::sensor::MeasurementModel;
use flotilla_core::shape::Shape;
use flotilla_core::sim::{
    FilterMode, FollowerConfig, LeaderMotion, Localisation, Method, OmegaProfile, Safety, ScheduledAction,
    ScheduledChange, SimConfig, SimConfigError, StartOffset, Switching,
};
use flotilla_core::stats::Aggregation;
use flotilla_core::transition::Assignment;
use flotilla_core::waypoint::ReferenceVelocity;
use serde::{Deserialize, Serialize};
use toml::Spanned;

use crate::units::{Finite, NonNegative, Positive};

/// One experiment: a fleet, its controllers, its noise levels and how often to run it.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Short name, used in reports and output file names.
    pub name: String,
    /// Free text: what this scenario is for.
    #[serde(default)]
    pub description: String,
    /// Seed of every random stream.
    pub seed: u64,
    /// Monte Carlo runs per method and noise level.
    pub runs: NonZeroU32,
    /// Simulated time per run, seconds.
    pub duration: Positive,
    /// Step, seconds.
    pub dt: Positive,
    /// Plant integrator: `euler` or `exact-arc`.
    #[serde(default)]
    pub integrator: Integrator,
    /// Which aggregation the printed table shows (both are always computed).
    #[serde(default)]
    pub aggregation: Aggregation,
    /// Methods to run, in table order.
    #[serde(default = "both_methods")]
    pub methods: Vec<Method>,
    /// Input noise levels and scaling.
    pub noise: NoiseSection,
    /// The fleet leader's motion and start.
    pub leader: LeaderSection,
    /// Where followers start relative to their waypoints.
    #[serde(default)]
    pub start: StartSection,
    /// The stable tracking law (also used by EKF followers, on their estimate).
    pub controller: ControllerSection,
    /// The EKF baseline.
    pub ekf: Spanned<EkfSection>,
    /// The formation; the paper's square when absent.
    #[serde(default)]
    pub formation: Option<Spanned<FormationSection>>,
    /// Every robot's actuator limits; [`ActuatorLimits::DEFAULT`] when absent.
    #[serde(default)]
    pub robot: Option<Spanned<RobotSection>>,
    /// How formation switches are planned.
    #[serde(default)]
    pub transition: TransitionSection,
    /// The safety radius and the followers' safety filter.
    #[serde(default)]
    pub safety: SafetySection,
    /// Timed formation changes and holds, in time order.
    #[serde(default)]
    pub schedule: Vec<ScheduleEntry>,
}

/// `[transition]`: how a formation switch moves the followers
/// ([`flotilla_core::transition`]).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TransitionSection {
    /// Seconds each slot takes to move to its new place (0: slots jump). Default 2.
    #[serde(default = "two_seconds")]
    pub seconds: NonNegative,
    /// `optimal` (followers matched to a named shape's slots minimising the squared
    /// travel) or `as-named` (the shape's order). Default `optimal`.
    #[serde(default)]
    pub assignment: Assignment,
}

impl Default for TransitionSection {
    fn default() -> Self {
        Self { seconds: two_seconds(), assignment: Assignment::Optimal }
    }
}

fn two_seconds() -> NonNegative {
    NonNegative::new(2.0).unwrap_or_else(|_| unreachable!("2 is non-negative"))
}

/// `[safety]`: the radius every robot keeps, and the barrier-certificate filter on the
/// followers' commands ([`flotilla_core::safety`]).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SafetySection {
    /// Each robot's safety radius `r`, metres: pairs closer than `2r` are a violation.
    /// Default 0.05.
    #[serde(default = "default_radius")]
    pub radius: NonNegative,
    /// `off` (default), `on`, or `monitor` (judged, not applied).
    #[serde(default)]
    pub filter: FilterMode,
    /// Metres ahead of the axle the filter steers (default 0.03).
    #[serde(default)]
    pub projection: Option<Positive>,
    /// Barrier gain, 1/s (default 10).
    #[serde(default)]
    pub gamma: Option<Positive>,
    /// Neighbours farther than this are ignored, metres (default 1).
    #[serde(default)]
    pub sensing_radius: Option<Positive>,
    /// At most this many nearest neighbours are considered (default 8).
    #[serde(default)]
    pub max_neighbours: Option<usize>,
}

impl Default for SafetySection {
    fn default() -> Self {
        Self {
            radius: default_radius(),
            filter: FilterMode::Off,
            projection: None,
            gamma: None,
            sensing_radius: None,
            max_neighbours: None,
        }
    }
}

fn default_radius() -> NonNegative {
    NonNegative::new(BarrierConfig::default().safety_radius).unwrap_or_else(|_| unreachable!("a radius"))
}

impl SafetySection {
    /// The barrier configuration this section describes.
    #[must_use]
    pub fn barrier(&self) -> BarrierConfig {
        let d = BarrierConfig::default();
        BarrierConfig {
            safety_radius: self.radius.get(),
            projection_distance: self.projection.map_or(d.projection_distance, Positive::get),
            gamma: self.gamma.map_or(d.gamma, Positive::get),
            sensing_radius: self.sensing_radius.map_or(d.sensing_radius, Positive::get),
            max_neighbours: self.max_neighbours.unwrap_or(d.max_neighbours),
        }
    }
}

/// One `[[schedule]]` entry: at `at` seconds, a switch to `shape` at `spacing`, or a hold
/// of the robots `hold` for `seconds`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleEntry {
    /// When, seconds from the start (a whole number of steps).
    pub at: NonNegative,
    /// A named shape (`square`, `line`, `column`, `wedge`, `diamond`, `circle`).
    #[serde(default)]
    pub shape: Option<String>,
    /// The shape's spacing, metres.
    #[serde(default)]
    pub spacing: Option<Positive>,
    /// How followers are matched to the shape's slots (default: `[transition]`'s).
    #[serde(default)]
    pub assignment: Option<Assignment>,
    /// Robots held still (their commands ignored).
    #[serde(default)]
    pub hold: Option<Vec<String>>,
    /// How long the hold lasts, seconds.
    #[serde(default)]
    pub seconds: Option<Positive>,
}

fn both_methods() -> Vec<Method> {
    Method::ALL.to_vec()
}

/// Input noise of every robot.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSection {
    /// `per-step` (σ added at every step) or `density` (σ/√dt per step).
    #[serde(default)]
    pub scaling: NoiseScaling,
    /// The noise levels of the table, in order.
    pub levels: Spanned<Vec<NoiseLevel>>,
}

/// One noise level: a row pair of Table 1.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseLevel {
    /// σ on `v`, m/s.
    pub sigma_v: NonNegative,
    /// σ on `ω`, rad/s.
    pub sigma_omega: NonNegative,
    /// Factor on the EKF's measurement σ at this level (1: the same sensor at every level).
    #[serde(default = "one")]
    pub measurement_scale: Positive,
}

fn one() -> Positive {
    Positive::new(1.0).unwrap_or_else(|_| unreachable!("1 is positive"))
}

/// The fleet leader.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LeaderSection {
    /// Linear velocity, m/s (the paper: 0.3).
    pub speed: Finite,
    /// Angular velocity profile: `{ kind = "sine", amplitude, period, phase }` or
    /// `{ kind = "constant", omega }`.
    pub omega: OmegaSection,
    /// Start pose (x, y in metres, theta in radians).
    #[serde(default)]
    pub start: PoseEntry,
    /// Whether the plant adds the input noise to the leader's command too (default true,
    /// as to every robot). The paper keeps the leader's velocity "at 0.3 m/s": false.
    #[serde(default = "default_true")]
    pub input_noise: bool,
}

fn default_true() -> bool {
    true
}

/// The leader's angular velocity profile.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum OmegaSection {
    /// Constant, rad/s.
    Constant {
        /// rad/s.
        omega: Finite,
    },
    /// `amplitude · sin(2π t / period + phase)`.
    Sine {
        /// rad/s.
        amplitude: Finite,
        /// Seconds.
        period: Positive,
        /// Radians.
        #[serde(default)]
        phase: Option<Finite>,
    },
}

/// A pose in a scenario file.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PoseEntry {
    /// Metres.
    #[serde(default)]
    pub x: Option<Finite>,
    /// Metres.
    #[serde(default)]
    pub y: Option<Finite>,
    /// Radians.
    #[serde(default)]
    pub theta: Option<Finite>,
}

fn or_zero(v: Option<Finite>) -> f64 {
    v.map_or(0.0, Finite::get)
}

/// Followers' start relative to their waypoint, in the waypoint's frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StartSection {
    /// Metres ahead of the waypoint (negative: behind; the paper-fit start is `−v_L dt`).
    #[serde(default)]
    pub along: Option<Finite>,
    /// Metres to the waypoint's left.
    #[serde(default)]
    pub left: Option<Finite>,
    /// Heading offset, radians.
    #[serde(default)]
    pub heading: Option<Finite>,
}

/// The robots' motors: the plant saturates every command it integrates to these limits
/// (each axis on its own) and refuses a non-finite one (the robot brakes).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSection {
    /// Largest `|v|`, m/s.
    pub v_max: Positive,
    /// Largest `|ω|`, rad/s.
    pub omega_max: Positive,
    /// Largest `|dv/dt|`, m/s² (no limit when absent).
    #[serde(default)]
    pub accel_max: Option<Positive>,
    /// Largest `|dω/dt|`, rad/s² (no limit when absent).
    #[serde(default)]
    pub alpha_max: Option<Positive>,
}

impl RobotSection {
    /// The core's actuator limits.
    pub fn limits(&self) -> Result<ActuatorLimits, flotilla_core::actuator::ActuatorLimitsError> {
        ActuatorLimits::new(
            self.v_max.get(),
            self.omega_max.get(),
            self.accel_max.map(Positive::get),
            self.alpha_max.map(Positive::get),
        )
    }
}

/// The stable tracking controller.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerSection {
    /// `paper` (ω = ω_w + v_w y_e + K_θ sin θ_e) or `kanayama` (ω = ω_w + v_w(K_y y_e + K_θ sin θ_e)).
    #[serde(default)]
    pub law: TrackingLaw,
    /// `K_x`, s⁻¹.
    pub kx: NonNegative,
    /// `K_y` (Kanayama's form only).
    #[serde(default = "one_nn")]
    pub ky: NonNegative,
    /// `K_θ`, s⁻¹.
    pub ktheta: NonNegative,
    /// Reference velocity: `leader` or `waypoint`.
    #[serde(default)]
    pub reference: ReferenceVelocity,
    /// Largest |v|, m/s (none when absent).
    #[serde(default)]
    pub v_max: Option<Positive>,
    /// Largest |ω|, rad/s (none when absent).
    #[serde(default)]
    pub omega_max: Option<Positive>,
}

fn one_nn() -> NonNegative {
    NonNegative::new(1.0).unwrap_or_else(|_| unreachable!("1 is non-negative"))
}

/// The EKF baseline.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EkfSection {
    /// `{ kind = "pose", sigma_xy, sigma_theta }` or
    /// `{ kind = "range-bearing", sigma_range, sigma_bearing }` (metres, radians).
    pub measurement: MeasurementSection,
    /// Measurements per second; `1 / (rate_hz · dt)` must be a whole number of steps.
    pub rate_hz: Positive,
    /// Seconds from measurement to correction; a whole number of steps.
    #[serde(default)]
    pub latency: Option<NonNegative>,
    /// `replay` (fuse a late measurement at the time it was taken) or `naive` (fuse it as if
    /// taken now).
    #[serde(default)]
    pub latency_handling: LatencyHandling,
    /// The filter's input-noise σ as a multiple of the true level's (1: matched).
    #[serde(default = "one")]
    pub process_noise_scale: Positive,
    /// σ of the initial estimate on x and y, metres.
    #[serde(default)]
    pub initial_sigma_xy: Option<NonNegative>,
    /// σ of the initial estimate on θ, radians.
    #[serde(default)]
    pub initial_sigma_theta: Option<NonNegative>,
}

/// What the EKF measures.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum MeasurementSection {
    /// A noisy pose.
    Pose {
        /// Metres.
        sigma_xy: Positive,
        /// Radians.
        sigma_theta: Positive,
    },
    /// Range and bearing to the leader.
    RangeBearing {
        /// Metres.
        sigma_range: Positive,
        /// Radians.
        sigma_bearing: Positive,
    },
}

/// The formation graph: the followers listed, or generated (`[formation.generate]`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FormationSection {
    /// The fleet leader's id.
    #[serde(default = "default_leader")]
    pub leader: String,
    /// The followers, one by one (or give `generate`).
    #[serde(default)]
    pub followers: Vec<FollowerEntry>,
    /// The followers generated from a shape, a count and a spacing (or list `followers`).
    #[serde(default)]
    pub generate: Option<GenerateSection>,
}

/// `[formation.generate]`: a formation of any size ([`flotilla_core::layout`]).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GenerateSection {
    /// `line`, `column`, `wedge`, `grid`, `circle` or `tree`.
    pub shape: ShapeName,
    /// Number of followers, 1 to 1023.
    pub count: usize,
    /// Smallest distance between two robots, metres.
    pub spacing: Positive,
    /// Follower ids are `<prefix>1` … `<prefix><count>` (default `f`).
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// `tree` only: children per robot (default 2).
    #[serde(default)]
    pub branching: Option<usize>,
    /// `grid` only: robots per row (default ⌈√count⌉).
    #[serde(default)]
    pub columns: Option<usize>,
}

/// A generated formation's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ShapeName {
    /// Line abreast.
    Line,
    /// One behind the other.
    Column,
    /// A V behind the leader.
    Wedge,
    /// Rows behind the leader.
    Grid,
    /// A circle through the leader.
    Circle,
    /// Followers of followers.
    Tree,
}

fn default_prefix() -> String {
    "f".to_owned()
}

impl GenerateSection {
    /// The formation it describes, led by `leader`.
    pub fn formation_spec(&self, leader: &str) -> Result<FormationSpec, String> {
        use flotilla_core::layout::{GeneratedShape, generate};
        let only = |field: &str, given: Option<usize>, shape: &str| match given {
            Some(_) => Err(format!("generate.{field} applies to shape \"{shape}\" only")),
            None => Ok(()),
        };
        let shape = match self.shape {
            ShapeName::Tree => {
                only("columns", self.columns, "grid")?;
                GeneratedShape::Tree { branching: self.branching.unwrap_or(2) }
            }
            ShapeName::Grid => {
                only("branching", self.branching, "tree")?;
                if self.columns == Some(0) {
                    return Err("generate.columns must be at least 1".into());
                }
                GeneratedShape::Grid { columns: self.columns.unwrap_or(0) }
            }
            other => {
                only("branching", self.branching, "tree")?;
                only("columns", self.columns, "grid")?;
                match other {
                    ShapeName::Line => GeneratedShape::Line,
                    ShapeName::Column => GeneratedShape::Column,
                    ShapeName::Wedge => GeneratedShape::Wedge,
                    _ => GeneratedShape::Circle,
                }
            }
        };
        generate(&RobotId::new(leader), shape, self.count, self.spacing.get(), &self.prefix)
            .map_err(|e| format!("generate: {e}"))
    }
}

fn default_leader() -> String {
    "leader".to_owned()
}

/// One follower of the formation.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerEntry {
    /// Its id.
    pub id: String,
    /// The robot it follows (the fleet leader when absent).
    #[serde(default)]
    pub leader: Option<String>,
    /// Desired distance `d`, metres.
    pub distance: f64,
    /// Desired bearing `β`, degrees (give this or `bearing`).
    #[serde(default)]
    pub bearing_deg: Option<Finite>,
    /// Desired bearing `β`, radians (give this or `bearing_deg`).
    #[serde(default)]
    pub bearing: Option<Finite>,
}

/// A cross-field problem found after parsing, located by byte offset.
pub(crate) struct Fault {
    pub offset: usize,
    pub field: String,
    pub message: String,
}

/// Whole steps in `seconds`, if it is (to 1e-6 of a step) a whole number of `dt`.
fn whole_steps(seconds: f64, dt: f64) -> Option<u64> {
    let steps = seconds / dt;
    let rounded = steps.round();
    ((steps - rounded).abs() <= 1e-6 * rounded.max(1.0) && rounded < 9e15).then_some(rounded as u64)
}

impl Scenario {
    /// Number of ticks per run.
    #[must_use]
    pub fn ticks(&self) -> u64 {
        whole_steps(self.duration.get(), self.dt.get()).unwrap_or(0)
    }

    /// The formation spec (the paper's square when the file has none).
    pub fn formation_spec(&self) -> Result<FormationSpec, String> {
        let Some(section) = &self.formation else { return Ok(FormationSpec::paper_square()) };
        let section = section.get_ref();
        match (&section.generate, section.followers.is_empty()) {
            (Some(_), false) => {
                return Err("give either `followers` or `[formation.generate]`, not both".into());
            }
            (Some(generate), true) => return generate.formation_spec(&section.leader),
            (None, true) => return Err("list `followers` or give `[formation.generate]`".into()),
            (None, false) => {}
        }
        let followers = section
            .followers
            .iter()
            .map(|f| {
                let bearing = match (f.bearing, f.bearing_deg) {
                    (Some(rad), None) => rad.get(),
                    (None, Some(deg)) => deg.get().to_radians(),
                    _ => {
                        return Err(format!(
                            "follower `{}`: give exactly one of `bearing` (rad) and `bearing_deg`",
                            f.id
                        ));
                    }
                };
                Ok(FollowerSlot {
                    id: RobotId::new(&f.id),
                    leader: RobotId::new(f.leader.as_deref().unwrap_or(&section.leader)),
                    distance: f.distance,
                    bearing,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(FormationSpec { leader: RobotId::new(&section.leader), followers })
    }

    /// The validated formation.
    pub fn formation(&self) -> Result<Formation, String> {
        self.formation_spec()?.validate().map_err(|e| e.to_string())
    }

    pub(crate) fn check(&self) -> Result<(), Fault> {
        let top = |field: &str, message: String| Fault { offset: 0, field: field.to_owned(), message };
        if self.name.trim().is_empty() {
            return Err(top("name", "must not be empty".into()));
        }
        let dt = self.dt.get();
        if whole_steps(self.duration.get(), dt).is_none_or(|t| t == 0) {
            return Err(top(
                "duration",
                format!("{} s is not a whole, non-zero number of steps of dt = {dt} s", self.duration.get()),
            ));
        }
        if self.methods.is_empty() {
            return Err(top("methods", "list at least one of \"stable-tracking\", \"ekf\"".into()));
        }
        let mut seen = self.methods.clone();
        seen.sort();
        seen.dedup();
        if seen.len() != self.methods.len() {
            return Err(top("methods", "a method is listed twice".into()));
        }
        if self.noise.levels.get_ref().is_empty() {
            return Err(Fault {
                offset: self.noise.levels.span().start,
                field: "noise.levels".into(),
                message: "list at least one noise level".into(),
            });
        }
        let ekf = self.ekf.get_ref();
        let at_ekf = |field: &str, message: String| Fault {
            offset: self.ekf.span().start,
            field: field.into(),
            message,
        };
        match whole_steps(1.0 / ekf.rate_hz.get(), dt) {
            Some(p) if p >= 1 => {}
            _ => {
                return Err(at_ekf(
                    "ekf.rate_hz",
                    format!(
                        "a period of {:.4} s is not a whole number (≥ 1) of steps of dt = {dt} s",
                        1.0 / ekf.rate_hz.get()
                    ),
                ));
            }
        }
        if let Some(latency) = ekf.latency
            && whole_steps(latency.get(), dt).is_none()
        {
            return Err(at_ekf(
                "ekf.latency",
                format!("{} s is not a whole number of steps of dt = {dt} s", latency.get()),
            ));
        }
        if let Some(robot) = &self.robot
            && let Err(e) = robot.get_ref().limits()
        {
            return Err(Fault { offset: robot.span().start, field: "robot".into(), message: e.to_string() });
        }
        if let Err(message) = self.formation() {
            let offset = self.formation.as_ref().map_or(0, |f| f.span().start);
            return Err(Fault { offset, field: "formation".into(), message });
        }
        if whole_steps(self.transition.seconds.get(), dt).is_none() {
            return Err(top(
                "transition.seconds",
                format!("{} s is not a whole number of steps of dt = {dt} s", self.transition.seconds.get()),
            ));
        }
        if self.safety.filter != FilterMode::Off
            && let Err(e) = self.safety.barrier().validate()
        {
            return Err(top("safety", e.to_string()));
        }
        if let Err((i, message)) = self.schedule() {
            return Err(top(&format!("schedule[{i}]"), message));
        }
        // Everything the core checks on top (e.g. huge latencies) surfaces here too.
        for method in &self.methods {
            for level in 0..self.noise.levels.get_ref().len() {
                if let Err(e) = self.sim_config(*method, level) {
                    return Err(top("scenario", e.to_string()));
                }
            }
        }
        Ok(())
    }

    /// The `[[schedule]]` as the core runs it, or the entry at fault (0-based) and why.
    pub fn schedule(&self) -> Result<Vec<ScheduledChange>, (usize, String)> {
        let dt = self.dt.get();
        let spec = self.formation_spec().map_err(|e| (0, e))?;
        let ids: Vec<RobotId> = spec.followers.iter().map(|f| f.id.clone()).collect();
        let mut last = 0;
        let mut out = Vec::with_capacity(self.schedule.len());
        for (i, e) in self.schedule.iter().enumerate() {
            let fault = |m: String| (i, m);
            let tick = whole_steps(e.at.get(), dt).ok_or_else(|| {
                fault(format!("at = {} s is not a whole number of steps of dt = {dt} s", e.at.get()))
            })?;
            if tick >= self.ticks() {
                return Err(fault(format!("at = {} s is not before the end of the run", e.at.get())));
            }
            if tick < last {
                return Err(fault("entries must be in time order".into()));
            }
            last = tick;
            let action = match (&e.shape, e.spacing, &e.hold, e.seconds) {
                (Some(name), Some(spacing), None, None) => {
                    let shape = Shape::from_name(name).ok_or_else(|| {
                        fault(format!(
                            "unknown shape `{name}`: use {}",
                            Shape::ALL.map(Shape::name).join(", ")
                        ))
                    })?;
                    let followers =
                        shape.slots(&spec.leader, &ids, spacing.get()).map_err(|e| fault(e.to_string()))?;
                    let assignment = e.assignment.unwrap_or(self.transition.assignment);
                    ScheduledAction::Formation { followers, assignment }
                }
                (None, None, Some(robots), Some(seconds)) => {
                    if e.assignment.is_some() {
                        return Err(fault("`assignment` goes with a shape, not a hold".into()));
                    }
                    let ticks = whole_steps(seconds.get(), dt).filter(|t| *t > 0).ok_or_else(|| {
                        fault(format!(
                            "seconds = {} is not a whole number of steps of dt = {dt} s",
                            seconds.get()
                        ))
                    })?;
                    if robots.is_empty() {
                        return Err(fault("`hold` lists no robot".into()));
                    }
                    let known =
                        |r: &String| *r == spec.leader.as_str() || ids.iter().any(|id| id.as_str() == r);
                    if let Some(r) = robots.iter().find(|r| !known(r)) {
                        return Err(fault(format!("`hold` names `{r}`, not a robot of the formation")));
                    }
                    ScheduledAction::Hold { robots: robots.iter().map(RobotId::new).collect(), ticks }
                }
                _ => {
                    return Err(fault(
                        "give `shape` and `spacing` (a switch), or `hold` and `seconds` (a hold)".into(),
                    ));
                }
            };
            out.push(ScheduledChange { tick, action });
        }
        Ok(out)
    }

    /// The actuator limits of every robot (the defaults when the file has no `[robot]`).
    pub fn actuator_limits(&self) -> Result<ActuatorLimits, String> {
        self.robot
            .as_ref()
            .map_or(Ok(ActuatorLimits::DEFAULT), |r| r.get_ref().limits().map_err(|e| e.to_string()))
    }

    /// The core simulation configuration for one method at noise level `level`.
    pub fn sim_config(&self, method: Method, level: usize) -> Result<SimConfig, SimConfigError> {
        let dt = self.dt.get();
        let levels = self.noise.levels.get_ref();
        let level = levels.get(level).copied().ok_or(SimConfigError::NonFinite("noise level index"))?;
        let noise = InputNoise {
            sigma_v: level.sigma_v.get(),
            sigma_omega: level.sigma_omega.get(),
            scaling: self.noise.scaling,
        };
        let c = &self.controller;
        let limits = VelocityLimits {
            v_max: c.v_max.map_or(f64::INFINITY, Positive::get),
            omega_max: c.omega_max.map_or(f64::INFINITY, Positive::get),
        };
        let tracking = StableTracking::new(
            c.law,
            Gains { kx: c.kx.get(), ky: c.ky.get(), ktheta: c.ktheta.get() },
            limits,
        )
        .map_err(|_| SimConfigError::NonFinite("controller gains"))?;
        let localisation = match method {
            Method::StableTracking => Localisation::TruePose,
            Method::Ekf => Localisation::Ekf(self.ekf_config(noise, level)),
        };
        let formation = self.formation().map_err(|_| SimConfigError::NonFinite("formation"))?;
        let actuator = self.actuator_limits().map_err(|_| SimConfigError::NonFinite("robot"))?;
        let followers = vec![
            FollowerConfig { tracking, reference: c.reference, localisation };
            formation.followers().len()
        ];
        let omega = match self.leader.omega {
            OmegaSection::Constant { omega } => OmegaProfile::Constant { omega: omega.get() },
            OmegaSection::Sine { amplitude, period, phase } => {
                OmegaProfile::Sine { amplitude: amplitude.get(), period: period.get(), phase: or_zero(phase) }
            }
        };
        let start = self.leader.start;
        let config = SimConfig {
            dt,
            ticks: self.ticks(),
            integrator: self.integrator,
            noise,
            leader_input_noise: self.leader.input_noise,
            actuator,
            leader_motion: LeaderMotion { speed: self.leader.speed.get(), omega },
            leader_start: Pose::new(or_zero(start.x), or_zero(start.y), or_zero(start.theta)),
            start_offset: StartOffset {
                along: or_zero(self.start.along),
                left: or_zero(self.start.left),
                heading: or_zero(self.start.heading),
            },
            formation,
            followers,
            switching: Switching {
                transition_ticks: whole_steps(self.transition.seconds.get(), dt).unwrap_or(0),
                assignment: self.transition.assignment,
            },
            safety: Safety { filter: self.safety.filter, barrier: self.safety.barrier() },
            schedule: self
                .schedule()
                .map_err(|(i, m)| SimConfigError::Schedule(format!("entry {i}: {m}")))?,
        };
        config.validate()?;
        Ok(config)
    }

    fn ekf_config(&self, noise: InputNoise, level: NoiseLevel) -> EkfConfig {
        let ekf = self.ekf.get_ref();
        let dt = self.dt.get();
        let m = level.measurement_scale.get();
        let measurement = match ekf.measurement {
            MeasurementSection::Pose { sigma_xy, sigma_theta } => {
                MeasurementModel::Pose { sigma_xy: m * sigma_xy.get(), sigma_theta: m * sigma_theta.get() }
            }
            MeasurementSection::RangeBearing { sigma_range, sigma_bearing } => {
                MeasurementModel::RangeBearing {
                    sigma_range: m * sigma_range.get(),
                    sigma_bearing: m * sigma_bearing.get(),
                }
            }
        };
        let q = ekf.process_noise_scale.get();
        EkfConfig {
            measurement,
            period_ticks: whole_steps(1.0 / ekf.rate_hz.get(), dt).unwrap_or(1).max(1),
            latency_ticks: ekf.latency.and_then(|l| whole_steps(l.get(), dt)).unwrap_or(0),
            latency_handling: ekf.latency_handling,
            process_noise: InputNoise {
                sigma_v: q * noise.sigma_v,
                sigma_omega: q * noise.sigma_omega,
                ..noise
            },
            initial_sigma_xy: ekf.initial_sigma_xy.map_or(0.0, NonNegative::get),
            initial_sigma_theta: ekf.initial_sigma_theta.map_or(0.0, NonNegative::get),
        }
    }
}
