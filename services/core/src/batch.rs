//! Several runs of one configuration stepped together, four to a vector.
//!
//! The tick protocol and the functions are [`crate::sim::FleetSim`]'s (the waypoint from
//! the plant's cached heading trigonometry, the error posture, the tracking law, an EKF
//! follower's filter, sensor and late measurements, the input noise, the motors' limits,
//! the integrator), applied to [`crate::lanes`]: each lane is one run and equals a
//! `FleetSim` run of the same configuration, seed and run number bit for bit. The state
//! is a structure of arrays — per group of four runs and robot, one vector per quantity —
//! and a step has no branch that depends on a run: the quadrant of a sine, a cut at a
//! limit, the choice of a noise sample's quarter circle are all selects.
//!
//! A lane leaves the vector path only where the scalar functions would take a rare branch
//! the lanes do not have: a heading beyond the sine's reduction range, an error angle that
//! needs wrapping, a non-finite command. Then that group's robot takes the scalar step of
//! the same functions for that tick (the `…_scalar` methods), so the bits stay the same.
//! What happens once a measurement period (a measurement, a Kalman correction) runs lane
//! by lane through the scalar code (`batch/filter.rs`). What the batch saves over
//! `FleetSim` is, besides the vectors, everything a general run carries per follower and
//! tick (a sample with its estimate and safety outcome, braking, holds, the schedule,
//! actuator counts).

mod filter;

use filter::{FilterLanes, estimate_of_lane, nees_lanes, nees_scalar};

use crate::actuator::{ActuatorLimits, max_change};
use crate::control::{ErrorPosture, StableTracking, TrackingLaw};
use crate::lanes::{F64s, LANES, U64s};
use crate::plant::{InputNoise, Integrator};
use crate::pose::{Pose, Velocity};
use crate::rng::{NoiseStream, Purpose, SeedTree, normal_pair_lanes};
use crate::sim::{FilterMode, LeaderMotion, Localisation, SimConfig, SimConfigError};
use crate::trig::sin_cos_lanes;
use crate::waypoint::{ReferenceVelocity, waypoint_with_trig};

/// One follower's place (fixed: no schedule) and law.
struct Slot {
    leader: usize,
    distance: f64,
    bearing: f64,
    bearing_trig: (f64, f64),
    /// `sin β`, for the waypoint's reference velocity.
    bearing_sin: f64,
    tracking: StableTracking,
    reference: ReferenceVelocity,
}

/// One robot in four runs: its state, the trigonometry of its heading, its noise stream.
#[derive(Debug, Clone, Copy, Default)]
struct RobotLanes {
    x: F64s,
    y: F64s,
    theta: F64s,
    sin: F64s,
    cos: F64s,
    /// The velocity applied during the last step.
    v: F64s,
    omega: F64s,
    /// The command for this tick.
    command_v: F64s,
    command_omega: F64s,
    /// xoshiro256++ states, one stream a lane.
    rng: [U64s; 4],
}

impl RobotLanes {
    fn pose(&self, lane: usize) -> Pose {
        Pose::new(self.x.0[lane], self.y.0[lane], self.theta.0[lane])
    }

    fn velocity(&self, lane: usize) -> Velocity {
        Velocity::new(self.v.0[lane], self.omega.0[lane])
    }

    fn set_pose(&mut self, lane: usize, pose: Pose) {
        (self.x.0[lane], self.y.0[lane], self.theta.0[lane]) = (pose.x, pose.y, pose.theta);
        (self.sin.0[lane], self.cos.0[lane]) = pose.heading_sin_cos();
    }

    fn set_stream(&mut self, lane: usize, stream: &NoiseStream) {
        for (word, w) in self.rng.iter_mut().zip(stream.state()) {
            word.0[lane] = w;
        }
    }
}

/// A robot's input noise for this tick in the four runs of a group: its two standard
/// normals (zero, not drawn, for a robot without noise).
#[derive(Debug, Clone, Copy, Default)]
struct Draw {
    normals: (F64s, F64s),
}

/// One follower's error posture in the four runs of a group.
#[derive(Debug, Clone, Copy, Default)]
pub struct ErrorLanes {
    /// Along the follower's heading, metres.
    pub x: F64s,
    /// To its left, metres.
    pub y: F64s,
    /// Heading error, radians, wrapped into `(−π, π]` (as [`crate::angle::wrap_angle`]
    /// leaves it).
    pub theta: F64s,
    /// An EKF follower's normalised estimation error squared ([`crate::ekf::Estimate::nees`]),
    /// in the lanes `nees_valid` marks (none for a follower on its true pose).
    pub nees: F64s,
    /// All ones in a lane with a NEES value.
    pub nees_valid: U64s,
}

/// Runs `runs` of a configuration with no schedule and the safety filter off
/// ([`RunBatch::supports`]), its followers on their true pose or on an EKF.
pub struct RunBatch {
    runs: usize,
    groups: usize,
    robots: usize,
    dt: f64,
    ticks: u64,
    tick: u64,
    integrator: Integrator,
    noise: InputNoise,
    leader_noise: InputNoise,
    actuator: ActuatorLimits,
    leader_motion: LeaderMotion,
    slots: Vec<Slot>,
    /// Per group of runs, per robot (leader first): index `group * robots + robot`.
    lanes: Vec<RobotLanes>,
    /// Per group, per follower: index `group * followers + follower`.
    errors: Vec<ErrorLanes>,
    /// Per group, per follower: the EKF of a follower that localises with one.
    filters: Vec<Option<FilterLanes>>,
    /// This tick's noise, indexed as `lanes`.
    draws: Vec<Draw>,
    /// Whether the followers' and the leader's noise is zero (no normals to compute).
    /// The followers' and the leader's per-step `(σ_v, σ_ω)` ([`InputNoise::per_step`]).
    sigma: (f64, f64),
    leader_sigma: (f64, f64),
}

impl RunBatch {
    /// Whether `config` runs here: no scheduled change, the safety filter off (followers
    /// on their true pose or on an EKF alike).
    #[must_use]
    pub fn supports(config: &SimConfig) -> bool {
        config.schedule.is_empty() && config.safety.filter == FilterMode::Off
    }

    /// Runs number `runs` of `config`, one lane each, with the randomness of `seeds`.
    /// The last group's spare lanes repeat its last run; nothing reports them.
    pub fn new(
        config: &SimConfig,
        seeds: &SeedTree,
        runs: std::ops::Range<u64>,
    ) -> Result<Self, SimConfigError> {
        config.validate()?;
        if !Self::supports(config) {
            return Err(SimConfigError::Unsupported(
                "a batch of runs has no schedule and no safety filter: those need FleetSim",
            ));
        }
        let count = usize::try_from(runs.end.saturating_sub(runs.start)).unwrap_or(0);
        let groups = count.div_ceil(LANES);
        let names: Vec<&str> = config.formation.robots().map(|r| r.as_str()).collect();
        let start = config.initial_states();
        let mut lanes = vec![RobotLanes::default(); groups * names.len()];
        for group in 0..groups {
            for (r, (state, name)) in start.iter().zip(&names).enumerate() {
                let robot = &mut lanes[group * names.len() + r];
                for lane in 0..LANES {
                    let run = runs.start + (group * LANES + lane).min(count - 1) as u64;
                    robot.set_pose(lane, state.pose);
                    (robot.v.0[lane], robot.omega.0[lane]) = (state.velocity.v, state.velocity.omega);
                    robot.set_stream(lane, &seeds.stream(run, name, Purpose::InputNoise));
                }
            }
        }
        let mut filters = Vec::with_capacity(groups * config.followers.len());
        for group in 0..groups {
            let run_of = |lane: usize| runs.start + (group * LANES + lane).min(count - 1) as u64;
            for (f, follower) in config.followers.iter().enumerate() {
                let Localisation::Ekf(ekf) = follower.localisation else {
                    filters.push(None);
                    continue;
                };
                let (name, truth) = (names[f + 1], start[f + 1].pose);
                // FollowerController::new's initial estimate, and the plant's sensor stream.
                let initial = std::array::from_fn(|lane| {
                    let mut prior = seeds.stream(run_of(lane), name, Purpose::InitialEstimate);
                    Pose::new(
                        truth.x + prior.normal(ekf.initial_sigma_xy),
                        truth.y + prior.normal(ekf.initial_sigma_xy),
                        truth.theta + prior.normal(ekf.initial_sigma_theta),
                    )
                });
                let streams =
                    (0..LANES).map(|lane| seeds.stream(run_of(lane), name, Purpose::Measurement)).collect();
                filters.push(Some(FilterLanes::new(&ekf, config.integrator, config.dt, initial, streams)));
            }
        }
        let slots: Vec<Slot> = config
            .formation
            .followers()
            .iter()
            .zip(&config.followers)
            .map(|(slot, follower)| Slot {
                leader: names.iter().position(|n| *n == slot.leader.as_str()).unwrap_or(0),
                distance: slot.distance,
                bearing: slot.bearing,
                bearing_trig: crate::trig::sin_cos(slot.bearing),
                bearing_sin: crate::trig::sin(slot.bearing),
                tracking: follower.tracking,
                reference: follower.reference,
            })
            .collect();
        let leader_noise = if config.leader_input_noise { config.noise } else { InputNoise::NONE };
        let draws = vec![Draw::default(); lanes.len()];
        Ok(Self {
            filters,
            draws,
            sigma: config.noise.per_step(config.dt),
            leader_sigma: leader_noise.per_step(config.dt),
            runs: count,
            groups,
            robots: names.len(),
            dt: config.dt,
            ticks: config.ticks,
            tick: 0,
            integrator: config.integrator,
            noise: config.noise,
            leader_noise,
            actuator: config.actuator,
            leader_motion: config.leader_motion,
            errors: vec![ErrorLanes::default(); groups * slots.len()],
            slots,
            lanes,
        })
    }

    /// The runs stepped (lanes that report).
    #[must_use]
    pub fn runs(&self) -> usize {
        self.runs
    }

    /// Runs every tick, handing `sink(tick, errors)` each tick's error postures before
    /// the plant steps, as [`crate::sim::SampleSink`] sees them: index
    /// `group * followers + follower`, run `group * LANES + lane` in lane `lane` (lanes of
    /// runs beyond [`RunBatch::runs`] are padding).
    ///
    /// On an x86-64 CPU with AVX2 the step is compiled for it (a lane vector is one
    /// register); elsewhere for the baseline (two SSE2 registers). The bits are the same
    /// either way: the operations are the same IEEE operations, and neither path fuses a
    /// multiply with an add.
    pub fn run(&mut self, sink: impl FnMut(u64, &[ErrorLanes])) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            #[allow(unsafe_code)]
            // SAFETY: `run_avx2` only needs AVX2, and this CPU has it (checked above).
            unsafe {
                self.run_avx2(sink);
            }
            return;
        }
        self.run_baseline(sink);
    }

    /// [`RunBatch::run`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn run_avx2(&mut self, sink: impl FnMut(u64, &[ErrorLanes])) {
        self.run_baseline(sink);
    }

    /// [`RunBatch::run`] for the baseline instruction set, whatever the CPU:
    /// for the test that both give the same bits.
    #[inline(always)]
    pub fn run_baseline(&mut self, mut sink: impl FnMut(u64, &[ErrorLanes])) {
        while self.tick < self.ticks {
            let k = self.tick;
            let leader_command = self.leader_motion.command_at(k as f64 * self.dt);
            for group in 0..self.groups {
                let base = group * self.robots;
                self.lanes[base].command_v = F64s::splat(leader_command.v);
                self.lanes[base].command_omega = F64s::splat(leader_command.omega);
                for f in 0..self.slots.len() {
                    let filter_index = group * self.slots.len() + f;
                    if let Some(filter) = self.filters[filter_index].as_mut() {
                        // The plant's sensor, then the measurements due, before the law.
                        let (own, leader) =
                            (&self.lanes[base + f + 1], &self.lanes[base + self.slots[f].leader]);
                        filter.measure(k, |lane| (own.pose(lane), leader.pose(lane)));
                        filter.deliver(k);
                    }
                    if !self.control_lanes(group, f) {
                        self.control_scalar(group, f);
                    }
                    if let Some(filter) = self.filters[filter_index].as_mut() {
                        let own = &self.lanes[base + f + 1];
                        filter.advance(k, (own.command_v, own.command_omega));
                    }
                }
            }
            sink(k, &self.errors);
            // Every robot's noise first, in a pass of its own: the draws are independent
            // of each other and of the state, and apart from the step's long dependent
            // chain they overlap in the pipeline.
            // Robot 0 of each group is the leader (taken group by group: `i % robots` a robot
            // was an integer division).
            let quiet = (self.leader_sigma == (0.0, 0.0), self.sigma == (0.0, 0.0));
            // The streams move on here, in place; the plant's step reads only the normals.
            let groups =
                self.lanes.chunks_exact_mut(self.robots).zip(self.draws.chunks_exact_mut(self.robots));
            for (robots, draws) in groups {
                for (r, (robot, draw)) in robots.iter_mut().zip(draws).enumerate() {
                    // InputNoise::apply draws nothing for a robot without noise.
                    let quiet = if r == 0 { quiet.0 } else { quiet.1 };
                    draw.normals = if quiet {
                        (F64s::default(), F64s::default())
                    } else {
                        normal_pair_lanes(&mut robot.rng)
                    };
                }
            }
            for group in 0..self.groups {
                for robot in 0..self.robots {
                    let i = group * self.robots + robot;
                    let sigma = if robot == 0 { self.leader_sigma } else { self.sigma };
                    if !self.plant_lanes(i, sigma) {
                        self.plant_scalar(i);
                    }
                }
            }
            self.tick += 1;
        }
    }

    /// Follower `f`'s waypoint, error and command in group `group`'s four runs; `false`,
    /// with nothing written, where a lane needs the scalar path.
    #[inline(always)]
    fn control_lanes(&mut self, group: usize, f: usize) -> bool {
        let slot = &self.slots[f];
        let base = group * self.robots;
        let (lead, own) = (&self.lanes[base + slot.leader], &self.lanes[base + f + 1]);
        // waypoint_with_trig
        let (bearing_sin, bearing_cos) = (F64s::splat(slot.bearing_trig.0), F64s::splat(slot.bearing_trig.1));
        let c = bearing_cos * lead.cos - bearing_sin * lead.sin;
        let s = bearing_sin * lead.cos + bearing_cos * lead.sin;
        let distance = F64s::splat(slot.distance);
        let (wx, wy) = (lead.x - distance * c, lead.y - distance * s);
        let waypoint = (wx, wy, lead.theta);
        let Some((ex, ey, etheta)) = error_lanes(waypoint, (own.x, own.y, own.theta), (own.sin, own.cos))
        else {
            return false;
        };
        // An EKF follower's law acts on its believed error; its NEES is of this tick's
        // estimate against the truth.
        let filter_index = group * self.slots.len() + f;
        let (law_error, (nees, nees_valid)) = match &self.filters[filter_index] {
            None => ((ex, ey, etheta), (F64s::default(), U64s::default())),
            Some(filter) => {
                let e = &filter.estimate;
                let Some(believed) = error_lanes(waypoint, (e.x, e.y, e.theta), (filter.sin, filter.cos))
                else {
                    return false;
                };
                let Some(nees) = nees_lanes(e, (own.x, own.y, own.theta)) else { return false };
                (believed, nees)
            }
        };
        // ReferenceVelocity::reference
        let (vw, ww) = match slot.reference {
            ReferenceVelocity::Leader => (lead.v, lead.omega),
            ReferenceVelocity::Waypoint => {
                (lead.v + distance * lead.omega * F64s::splat(slot.bearing_sin), lead.omega)
            }
        };
        // StableTracking::command
        let (lx, ly, ltheta) = law_error;
        let Some((sin_e, cos_e)) = sin_cos_lanes(ltheta) else { return false };
        let gains = slot.tracking.gains;
        let v = vw * cos_e + F64s::splat(gains.kx) * lx;
        let omega = match slot.tracking.law {
            TrackingLaw::Paper => ww + vw * ly + F64s::splat(gains.ktheta) * sin_e,
            TrackingLaw::Kanayama => {
                ww + vw * (F64s::splat(gains.ky) * ly + F64s::splat(gains.ktheta) * sin_e)
            }
        };
        if !F64s::both_finite(v, omega) {
            return false;
        }
        // VelocityLimits::apply: scaled as a whole, the curvature kept.
        // With no limits (infinite) the scale is 1 and the command itself: skip the divisions.
        let limits = slot.tracking.limits;
        let (v, omega) = if limits.v_max.is_finite() || limits.omega_max.is_finite() {
            let (v_max, omega_max) = (F64s::splat(limits.v_max), F64s::splat(limits.omega_max));
            let one = F64s::splat(1.0);
            let scale = F64s::select(v.abs().gt(v_max), one.min(v_max / v.abs()), one);
            let scale = F64s::select(omega.abs().gt(omega_max), scale.min(omega_max / omega.abs()), scale);
            (v * scale, omega * scale)
        } else {
            (v, omega)
        };
        let own = &mut self.lanes[base + f + 1];
        (own.command_v, own.command_omega) = (v, omega);
        self.errors[filter_index] = ErrorLanes { x: ex, y: ey, theta: etheta, nees, nees_valid };
        true
    }

    /// [`Self::control_lanes`] lane by lane, with the scalar functions.
    fn control_scalar(&mut self, group: usize, f: usize) {
        let slot = &self.slots[f];
        let base = group * self.robots;
        for lane in 0..LANES {
            let lead = &self.lanes[base + slot.leader];
            let w = waypoint_with_trig(
                &lead.pose(lane),
                (lead.sin.0[lane], lead.cos.0[lane]),
                slot.distance,
                slot.bearing_trig,
            );
            let reference = slot.reference.reference(lead.velocity(lane), slot.distance, slot.bearing);
            let own = &mut self.lanes[base + f + 1];
            let error = ErrorPosture::with_trig(&w, &own.pose(lane), own.sin.0[lane], own.cos.0[lane]);
            let believed = match &self.filters[group * self.slots.len() + f] {
                None => error,
                Some(filter) => {
                    let (estimate, (sin, cos)) = estimate_of_lane(filter, lane);
                    ErrorPosture::with_trig(&w, &estimate, sin, cos)
                }
            };
            let command = slot.tracking.command(&believed, reference);
            (own.command_v.0[lane], own.command_omega.0[lane]) = (command.v, command.omega);
            let errors = &mut self.errors[group * self.slots.len() + f];
            (errors.x.0[lane], errors.y.0[lane], errors.theta.0[lane]) = (error.x, error.y, error.theta);
        }
        if let Some(filter) = &self.filters[group * self.slots.len() + f] {
            let own = &self.lanes[base + f + 1];
            let errors = &mut self.errors[group * self.slots.len() + f];
            (errors.nees, errors.nees_valid) = nees_scalar(&filter.estimate, |lane| own.pose(lane));
        }
    }

    /// The input noise, the motors' limits and the integration for robot lanes `i`;
    /// `false`, with nothing written, where a lane needs the scalar path.
    #[inline(always)]
    fn plant_lanes(&mut self, i: usize, (sigma_v, sigma_omega): (f64, f64)) -> bool {
        let robot = &self.lanes[i];
        // InputNoise::apply: one normal pair a step (drawn before), none added when quiet.
        let (nv, nw) = self.draws[i].normals;
        let (noisy_v, noisy_omega) = if (sigma_v, sigma_omega) == (0.0, 0.0) {
            (robot.command_v, robot.command_omega)
        } else {
            (robot.command_v + F64s::splat(sigma_v) * nv, robot.command_omega + F64s::splat(sigma_omega) * nw)
        };
        if !F64s::both_finite(noisy_v, noisy_omega) {
            return false;
        }
        // ActuatorLimits::limit of a finite command.
        let cut = |x: F64s, max: f64| {
            let max = F64s::splat(max);
            F64s::select(x.gt(max), max, F64s::select(x.lt(-max), -max, x))
        };
        let rate = |x: F64s, previous: F64s, step: Option<f64>| match step {
            None => x,
            Some(step) => {
                let step = F64s::splat(step);
                let down = F64s::select((previous - x).gt(step), previous - step, x);
                F64s::select((x - previous).gt(step), previous + step, down)
            }
        };
        let sanitise = |x: F64s, max: f64| cut(F64s::select(x.eq(x), x, F64s::splat(0.0)), max);
        let (v_max, omega_max) = (self.actuator.v_max(), self.actuator.omega_max());
        let (previous_v, previous_omega) = (sanitise(robot.v, v_max), sanitise(robot.omega, omega_max));
        let v = rate(cut(noisy_v, v_max), previous_v, max_change(self.actuator.accel_max(), self.dt));
        let omega =
            rate(cut(noisy_omega, omega_max), previous_omega, max_change(self.actuator.alpha_max(), self.dt));
        let Some((x, y, theta)) = integrate_lanes(
            self.integrator,
            self.dt,
            (robot.x, robot.y, robot.theta),
            (robot.sin, robot.cos),
            (v, omega),
        ) else {
            return false;
        };
        let Some((sin, cos)) = sin_cos_lanes(theta) else { return false };
        let robot = &mut self.lanes[i];
        (robot.x, robot.y, robot.theta, robot.sin, robot.cos) = (x, y, theta, sin, cos);
        (robot.v, robot.omega) = (v, omega);
        true
    }

    /// [`Self::plant_lanes`] lane by lane, with the scalar functions (the normals drawn in
    /// lanes are the ones each lane's stream gives alone).
    fn plant_scalar(&mut self, i: usize) {
        let noise = if i.is_multiple_of(self.robots) { self.leader_noise } else { self.noise };
        let (nv, nw) = self.draws[i].normals;
        let robot = &mut self.lanes[i];
        for lane in 0..LANES {
            let command = Velocity::new(robot.command_v.0[lane], robot.command_omega.0[lane]);
            let noisy = noise.apply_normals(command, self.dt, (nv.0[lane], nw.0[lane]));
            let (applied, _) = self.actuator.limit(noisy, robot.velocity(lane), self.dt);
            let pose = self.integrator.step_with_trig(
                &robot.pose(lane),
                robot.sin.0[lane],
                robot.cos.0[lane],
                applied,
                self.dt,
            );
            robot.set_pose(lane, pose);
            (robot.v.0[lane], robot.omega.0[lane]) = (applied.v, applied.omega);
        }
    }
}

/// [`ErrorPosture::with_trig`] in lanes: the error of `pose` (heading `(sin, cos)`) to
/// `reference`, or `None` where the heading error needs wrapping.
#[inline(always)]
fn error_lanes(
    reference: (F64s, F64s, F64s),
    pose: (F64s, F64s, F64s),
    (sin, cos): (F64s, F64s),
) -> Option<(F64s, F64s, F64s)> {
    let (dx, dy) = (reference.0 - pose.0, reference.1 - pose.1);
    let x = cos * dx + sin * dy;
    let y = -sin * dx + cos * dy;
    let theta = reference.2 - pose.2;
    needs_no_wrap(theta).then_some((x, y, theta))
}

/// Whether every lane is in `(−π, π)`, where [`crate::angle::wrap_angle`] leaves an angle
/// as it is. (It leaves π too; a lane at exactly π takes the scalar path, which gives the
/// same bits: one comparison of the magnitude is a vector instruction, the two-sided test
/// was compiled to scalar code.)
#[inline(always)]
fn needs_no_wrap(angle: F64s) -> bool {
    angle.abs().lt(F64s::splat(std::f64::consts::PI)).all()
}

/// [`Integrator::step_with_trig`] in lanes, or `None` where a sine needs the scalar path.
#[inline(always)]
fn integrate_lanes(
    integrator: Integrator,
    dt: f64,
    (x, y, theta): (F64s, F64s, F64s),
    (sin, cos): (F64s, F64s),
    (v, omega): (F64s, F64s),
) -> Option<(F64s, F64s, F64s)> {
    let dt = F64s::splat(dt);
    Some(match integrator {
        Integrator::Euler => (x + v * dt * cos, y + v * dt * sin, theta + omega * dt),
        Integrator::ExactArc => {
            let half = F64s::splat(0.5) * omega * dt;
            let (sin_half, _) = sin_cos_lanes(half)?;
            let sinc = F64s::select(half.eq(F64s::splat(0.0)), F64s::splat(1.0), sin_half / half);
            let chord = v * dt * sinc;
            let (s, c) = sin_cos_lanes(theta + half)?;
            (x + chord * c, y + chord * s, theta + F64s::splat(2.0) * half)
        }
    })
}
