//! Several runs of one stable-tracking configuration stepped together, tick by tick.
//!
//! The tick protocol and the functions are [`crate::sim::FleetSim`]'s (the waypoint from
//! the plant's cached heading trigonometry, the error posture, the tracking law, the input
//! noise, the motors' limits, the integrator), applied lane by lane: each lane is one run
//! and equals a `FleetSim` run of the same configuration, seed and run number bit for bit.
//! What it saves is everything a general run carries per follower and tick and this case
//! does not need (a sample with its estimate and safety outcome, braking, holds, the
//! schedule, actuator counts); laid out robot-major and lane-minor, the lanes' independent
//! arithmetic overlaps. It is the shape a vectorised step would take.

use crate::actuator::ActuatorLimits;
use crate::control::{ErrorPosture, StableTracking};
use crate::plant::{InputNoise, Integrator};
use crate::pose::{Pose, Velocity};
use crate::rng::{NoiseStream, Purpose, SeedTree};
use crate::sim::{FilterMode, LeaderMotion, Localisation, SimConfig, SimConfigError};
use crate::waypoint::{ReferenceVelocity, waypoint_with_trig};

/// One follower's place (fixed: no schedule) and law.
struct Slot {
    leader: usize,
    distance: f64,
    bearing: f64,
    bearing_trig: (f64, f64),
    tracking: StableTracking,
    reference: ReferenceVelocity,
}

/// Runs `runs` of a configuration whose followers all track on their true pose, with no
/// schedule and the safety filter off ([`StableTrackingBatch::supports`]).
pub struct StableTrackingBatch {
    lanes: usize,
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
    /// Per robot (leader first), per lane: index `robot * lanes + lane`.
    poses: Vec<Pose>,
    velocities: Vec<Velocity>,
    trig: Vec<(f64, f64)>,
    streams: Vec<NoiseStream>,
    commands: Vec<Velocity>,
    /// Per follower, per lane: index `follower * lanes + lane`.
    errors: Vec<ErrorPosture>,
}

impl StableTrackingBatch {
    /// Whether `config` runs here: every follower on its true pose, no scheduled change,
    /// the safety filter off.
    #[must_use]
    pub fn supports(config: &SimConfig) -> bool {
        config.schedule.is_empty()
            && config.safety.filter == FilterMode::Off
            && config.followers.iter().all(|f| matches!(f.localisation, Localisation::TruePose))
    }

    /// Runs number `runs` of `config`, one lane each, with the randomness of `seeds`.
    pub fn new(
        config: &SimConfig,
        seeds: &SeedTree,
        runs: std::ops::Range<u64>,
    ) -> Result<Self, SimConfigError> {
        config.validate()?;
        if !Self::supports(config) {
            return Err(SimConfigError::Unsupported(
                "a batch of runs is for stable tracking only: EKF followers, a schedule or the \
                 safety filter need FleetSim",
            ));
        }
        let lanes = usize::try_from(runs.end.saturating_sub(runs.start)).unwrap_or(0);
        let names: Vec<&str> = config.formation.robots().map(|r| r.as_str()).collect();
        let start = config.initial_states();
        let (mut poses, mut velocities, mut streams) = (Vec::new(), Vec::new(), Vec::new());
        for (state, name) in start.iter().zip(&names) {
            for run in runs.clone() {
                poses.push(state.pose);
                velocities.push(state.velocity);
                streams.push(seeds.stream(run, name, Purpose::InputNoise));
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
                tracking: follower.tracking,
                reference: follower.reference,
            })
            .collect();
        Ok(Self {
            lanes,
            robots: names.len(),
            dt: config.dt,
            ticks: config.ticks,
            tick: 0,
            integrator: config.integrator,
            noise: config.noise,
            leader_noise: if config.leader_input_noise { config.noise } else { InputNoise::NONE },
            actuator: config.actuator,
            leader_motion: config.leader_motion,
            trig: poses.iter().map(Pose::heading_sin_cos).collect(),
            commands: vec![Velocity::ZERO; poses.len()],
            errors: vec![ErrorPosture::default(); slots.len() * lanes],
            slots,
            poses,
            velocities,
            streams,
        })
    }

    /// Runs every tick, handing `sink(tick, errors)` each tick's error postures (index
    /// `follower * lanes + lane`) before the plant steps, as [`crate::sim::SampleSink`]
    /// sees them.
    pub fn run(&mut self, mut sink: impl FnMut(u64, &[ErrorPosture])) {
        let lanes = self.lanes;
        while self.tick < self.ticks {
            let k = self.tick;
            self.commands[..lanes].fill(self.leader_motion.command_at(k as f64 * self.dt));
            for (f, slot) in self.slots.iter().enumerate() {
                let (leader, own) = (slot.leader * lanes, (f + 1) * lanes);
                for l in 0..lanes {
                    let w = waypoint_with_trig(
                        &self.poses[leader + l],
                        self.trig[leader + l],
                        slot.distance,
                        slot.bearing_trig,
                    );
                    let (sin, cos) = self.trig[own + l];
                    let error = ErrorPosture::with_trig(&w, &self.poses[own + l], sin, cos);
                    let reference =
                        slot.reference.reference(self.velocities[leader + l], slot.distance, slot.bearing);
                    self.commands[own + l] = slot.tracking.command(&error, reference);
                    self.errors[f * lanes + l] = error;
                }
            }
            sink(k, &self.errors);
            for r in 0..self.robots {
                let noise = if r == 0 { &self.leader_noise } else { &self.noise };
                for i in r * lanes..(r + 1) * lanes {
                    let noisy = noise.apply(self.commands[i], self.dt, &mut self.streams[i]);
                    let (applied, _) = self.actuator.limit(noisy, self.velocities[i], self.dt);
                    let (sin, cos) = self.trig[i];
                    let pose = self.integrator.step_with_trig(&self.poses[i], sin, cos, applied, self.dt);
                    self.poses[i] = pose;
                    self.velocities[i] = applied;
                    self.trig[i] = pose.heading_sin_cos();
                }
            }
            self.tick += 1;
        }
    }
}
