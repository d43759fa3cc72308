//! `replay`: re-simulates a recorded lockstep run in-process from the file alone (its
//! scenario attachment and `flotilla.run` metadata) and compares every recorded state and
//! error sample with the re-simulation, bit for bit.
//!
//! A lockstep fleet equals the in-process simulation (`tests/fleet_lockstep.rs`), so a
//! recording of one replays identically unless something changed it, including what only
//! the fleet's loops used to do:
//!
//! - **formation changes**: each formation-changed event carries the new formation, and
//!   each recorded clock names the epoch in force; at the first tick whose clock names a
//!   new epoch every follower takes that epoch's place and gains
//!   ([`FleetSim::set_follower`]), as the fleet's followers do;
//! - **robots held still** when their controller is lost: from the robot-stopped event to
//!   the robot-resumed one, the re-simulation holds the robot as the plant did
//!   ([`FleetSim::step_holding`]), and a held follower's missing error samples are not
//!   counted as divergences;
//! - **braking when the fleet leader is lost**: on every tick whose clock says the leader
//!   is absent, the followers brake from their last command as the fleet's do
//!   ([`FleetSim::set_leader_absent`], over the followers' default 1 s).
//!
//! A real-time recording, where which command a tick applied depended on timing, is
//! replayed per component ([`per_component`]): the plant re-integrated from what each
//! recorded state says was applied, each controller re-run on the recorded states.
//!
//! A follower process that joins again after it left makes its controller anew from its
//! robot's pose at the first tick it answers ([`FleetSim::restart_follower`]; an EKF's
//! first estimate drawn afresh), and so does the replay.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use flotilla_core::control::ErrorPosture;
use flotilla_core::formation::RobotId;
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, Guard, Observed, RobotState, gather_neighbours};
use flotilla_core::transition::{PlannedSlot, SlotTransition};
use flotilla_proto::{ClockMode, FormationSettings, Stamped, TrackingError, v1};

use crate::reader::{Visitor, read_recording};
use crate::recorded_run::RecordedRun;

/// Where a recording first differs from its re-simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// The channel: `/robot/<id>/state` or `/robot/<id>/error`.
    pub channel: String,
    /// The tick.
    pub tick: u64,
    /// The field: `pose.x`, `velocity.v`, `error.x_e`, `waypoint.theta`, … or `the sample`
    /// when the file has none for that tick.
    pub field: &'static str,
    /// The file's value (`None`: the sample is missing).
    pub recorded: Option<f64>,
    /// The re-simulation's value.
    pub simulated: f64,
}

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.recorded {
            Some(recorded) => write!(
                f,
                "{} at tick {}, {}: recorded {recorded:?}, re-simulated {:?}",
                self.channel, self.tick, self.field, self.simulated
            ),
            None => write!(
                f,
                "{} at tick {}: the recording has no sample, the re-simulation has one",
                self.channel, self.tick
            ),
        }
    }
}

/// The outcome of a replay.
#[derive(Debug, Clone, PartialEq)]
pub enum Replayed {
    /// Every sample equal, bit for bit.
    Identical {
        /// Samples compared (states and error samples; per component, also commands).
        samples: u64,
        /// Ticks re-simulated (per component: the last tick compared).
        ticks: u64,
        /// A real-time recording, replayed per component: each plant step re-integrated
        /// from what the next state says was applied, each controller re-run on the
        /// recorded states.
        per_component: bool,
    },
    /// The first difference, in tick order, robots in the formation's order.
    Diverged(Divergence),
}

#[derive(Default)]
struct Recorded {
    run: RecordedRun,
    states: BTreeMap<(u64, String), RobotState>,
    errors: BTreeMap<(u64, String), TrackingError>,
    /// Events the in-process simulation cannot play: (tick, what).
    unsupported: Vec<(u64, String)>,
    /// The formation of each epoch a formation-changed event carried.
    formations: BTreeMap<u64, v1::Formation>,
    /// The formation epoch each recorded clock names, by tick.
    epochs: BTreeMap<u64, u64>,
    /// A clock that does not decode: (log time, why).
    bad_clock: Option<(u64, String)>,
    /// Robots stopped and resumed: (the event's tick, robot, stopped).
    holds: Vec<(u64, String, bool)>,
    /// Follower processes leaving and joining: (the event's tick, robot, joined).
    presence: Vec<(u64, String, bool)>,
    /// Every command by (tick, robot): (v, ω).
    commands: BTreeMap<(u64, String), (f64, f64)>,
    /// Ticks whose clock says the fleet leader was absent (followers brake).
    leader_absent: std::collections::BTreeSet<u64>,
    /// Every measurement the plant drew, by (tick, robot): what an EKF follower was fed.
    measurements: BTreeMap<(u64, String), flotilla_core::ekf::StampedMeasurement>,
    /// Every EKF estimate by (tick, robot): its pose.
    estimates: BTreeMap<(u64, String), flotilla_core::Pose>,
}

/// Stop and resume events kept (each a robot and a tick): more is not a run to replay.
const MAX_HOLDS: usize = 100_000;
/// Commands kept: every follower's at every tick of the largest run the reader admits.
const MAX_COMMANDS: usize = 50_000_000;

impl Visitor for Recorded {
    fn metadata(&mut self, name: &str, fields: &BTreeMap<String, String>) {
        self.run.metadata(name, fields);
    }

    fn attachment(&mut self, name: &str, media_type: &str, data: &[u8]) {
        self.run.attachment(name, media_type, data);
    }

    fn state(&mut self, sample: &Stamped<RobotState>) {
        self.states.insert((sample.stamp.tick, sample.stamp.robot_id.to_string()), sample.value);
    }

    fn error(&mut self, sample: &Stamped<TrackingError>) {
        self.errors.insert((sample.stamp.tick, sample.stamp.robot_id.to_string()), sample.value.clone());
    }

    fn event(&mut self, event: &v1::FleetEvent) {
        use v1::FleetEventKind as K;
        let kind = K::try_from(event.kind).unwrap_or(K::Unspecified);
        match kind {
            K::FormationChanged => match &event.formation {
                Some(f) => {
                    self.formations.entry(event.formation_epoch).or_insert_with(|| f.clone());
                }
                None if self.unsupported.len() < 8 => self.unsupported.push((
                    event.tick,
                    format!(
                        "{} (the event does not carry the formation: a recording older than replay)",
                        event.describe()
                    ),
                )),
                None => {}
            },
            K::RobotStopped | K::RobotResumed if self.holds.len() < MAX_HOLDS => {
                self.holds.push((event.tick, event.subject.clone(), kind == K::RobotStopped));
            }
            K::PeerLeft | K::PeerJoined if event.role == "follower" && self.presence.len() < MAX_HOLDS => {
                self.presence.push((event.tick, event.subject.clone(), kind == K::PeerJoined));
            }
            _ => {}
        }
    }

    fn message(&mut self, topic: &str, log_time: u64, data: &[u8]) {
        // Measurements and estimates matter only per component (EKF followers); one that
        // does not decode is not compared.
        if topic.starts_with("/robot/") && topic.ends_with("/measurement") {
            if let Ok(m) =
                flotilla_proto::decode::<v1::Measurement>(data).map_err(|e| e.to_string()).and_then(|m| {
                    Stamped::<flotilla_core::sensor::Measurement>::try_from(m).map_err(|e| e.to_string())
                })
                && self.measurements.len() < MAX_COMMANDS
            {
                let key = (m.stamp.tick, m.stamp.robot_id.to_string());
                self.measurements.insert(key, flotilla_core::ekf::StampedMeasurement::from(&m));
            }
            return;
        }
        if topic.starts_with("/robot/") && topic.ends_with("/estimate") {
            if let Ok(e) = flotilla_proto::decode::<v1::Estimate>(data)
                .map_err(|e| e.to_string())
                .and_then(|e| Stamped::<flotilla_core::ekf::Estimate>::try_from(e).map_err(|e| e.to_string()))
                && self.estimates.len() < MAX_COMMANDS
            {
                self.estimates.insert((e.stamp.tick, e.stamp.robot_id.to_string()), e.value.pose);
            }
            return;
        }
        if topic.starts_with("/robot/") && topic.ends_with("/cmd") {
            // Commands matter only per component; one that does not decode is not compared.
            if let Ok(cmd) = flotilla_proto::decode::<v1::VelocityCommand>(data)
                && let Some(v) = cmd.command
                && self.commands.len() < MAX_COMMANDS
            {
                self.commands.insert((cmd.tick, cmd.robot_id), (v.v, v.omega));
            }
            return;
        }
        if topic != "/clock" || self.bad_clock.is_some() {
            return;
        }
        match flotilla_proto::decode::<v1::Clock>(data) {
            Ok(clock) => {
                self.epochs.insert(clock.tick, clock.formation_epoch);
                if clock.leader_absent {
                    self.leader_absent.insert(clock.tick);
                }
            }
            Err(e) => self.bad_clock = Some((log_time, e.to_string())),
        }
    }
}

/// When follower processes started again, as (tick, robot) in tick order: a follower that
/// joins after it left makes a new controller at the first tick it answers (sends an
/// error sample for) after it left, whether or not the plant used that tick's command. Not
/// from the join event's tick: the plant stamps that with the next tick it publishes
/// after it sees the token, and the new process may already have answered the tick before.
fn restarts(recorded: &Recorded) -> Vec<(u64, String)> {
    let mut left = std::collections::BTreeMap::new();
    let mut restarts = Vec::new();
    for (tick, robot, joined) in &recorded.presence {
        if !joined {
            left.insert(robot.clone(), *tick);
        } else if let Some(left_at) = left.remove(robot)
            && let Some(((first, _), _)) =
                recorded.errors.range((left_at, robot.clone())..).find(|((_, id), _)| id == robot)
        {
            restarts.push((*first, robot.clone()));
        }
    }
    restarts.sort();
    restarts
}

/// A formation switch a recording holds: from the tick whose clock first names `epoch`,
/// that epoch's formation and its slots' moves.
struct Switch {
    tick: u64,
    epoch: u64,
    settings: FormationSettings,
    transitions: BTreeMap<RobotId, SlotTransition>,
}

impl Switch {
    /// Follower `id`'s slot and move in this switch's formation.
    fn planned(&self, f: &flotilla_proto::FollowerSettings) -> PlannedSlot {
        PlannedSlot { slot: f.slot.clone(), transition: self.transitions.get(&f.slot.id).copied() }
    }
}

/// The ticks at which the recorded clocks name a new formation epoch, each with that
/// epoch's formation (from its formation-changed event).
fn switches(recorded: &Recorded, shown: &str) -> Result<Vec<Switch>> {
    let mut switches = Vec::new();
    let mut held = 0u64;
    for (&tick, &epoch) in &recorded.epochs {
        if epoch == held {
            continue;
        }
        let formation = recorded.formations.get(&epoch).with_context(|| {
            format!("{shown}: the clock of tick {tick} names formation epoch {epoch}, whose formation the file does not hold")
        })?;
        let transitions = flotilla_proto::convert::formation_transitions(formation)
            .with_context(|| format!("{shown}: the slot moves of epoch {epoch}"))?;
        let settings = FormationSettings::try_from(formation.clone())
            .with_context(|| format!("{shown}: the formation of epoch {epoch}"))?;
        switches.push(Switch { tick, epoch, settings, transitions });
        held = epoch;
    }
    Ok(switches)
}

/// Replays the recording `path` (a lockstep one whole, a real-time one per component); an
/// error says why it cannot be replayed.
pub fn replay(path: &Path) -> Result<Replayed> {
    let shown = path.display();
    let mut recorded = Recorded::default();
    let summary = read_recording(path, &mut recorded)?;
    if let Some(cut) = &summary.truncated {
        bail!("{shown} is cut short ({}): repair it with `flotilla-recorder recover` first", cut.reason);
    }
    let facts = recorded.run.resolve(path)?;
    if let Some((log_time, why)) = &recorded.bad_clock {
        bail!("{shown}: a /clock message at log time {log_time} does not decode: {why}");
    }
    let switches = switches(&recorded, &shown.to_string())?;
    if facts.mode != ClockMode::Lockstep {
        return per_component(&shown.to_string(), &recorded, &facts, switches);
    }
    if let Some((tick, what)) = recorded.unsupported.first() {
        bail!(
            "{shown}: its events record what the in-process simulation cannot replay yet, first at tick {tick}: {what}"
        );
    }
    let (scenario, method, level, ticks) = (&facts.scenario, facts.method, facts.level, facts.total_ticks);
    if ticks == 0 {
        bail!("{shown}: an unbounded run (total_ticks 0) has no end to replay to");
    }
    if ticks > flotilla_record::limits::MAX_TICK {
        bail!(
            "{shown}: total_ticks {ticks} is beyond what a recording may hold ({})",
            flotilla_record::limits::MAX_TICK
        );
    }
    let mut config =
        scenario.sim_config(method, level).with_context(|| format!("{shown}: the run's configuration"))?;
    config.ticks = ticks;
    // The scenario's schedule is in the file as what the plant did with it: its switches'
    // formation-changed events and its holds' stop and resume events.
    config.schedule.clear();
    let ids: Vec<String> = config.formation.robots().map(ToString::to_string).collect();
    let mut sim = FleetSim::new(&config, &SeedTree::new(scenario.seed), facts.run)
        .map_err(|e| anyhow::anyhow!("{shown}: the run does not configure: {e}"))?;
    let mut compare = Compare { recorded: &recorded, ids: &ids, held: Vec::new(), first: None, samples: 0 };
    // A robot-stopped event is stamped with the tick after the step that first held the
    // robot (the plant publishes it with its next tick); a robot-resumed one with the tick
    // after the first step that moved it again.
    let mut holds: Vec<(u64, usize, bool)> = Vec::new();
    for (tick, robot, stopped) in &recorded.holds {
        let index = ids.iter().position(|id| id == robot).with_context(|| {
            format!("{shown}: a stop or resume event names `{robot}`, not a robot of the run")
        })?;
        holds.push((tick.saturating_sub(1), index, *stopped));
    }
    holds.sort_by_key(|h| h.0);
    let mut holds = holds.into_iter().peekable();
    let mut restarts = restarts(&recorded).into_iter().peekable();
    // The followers' default `--brake-time` (1 s): a fleet run with another brakes
    // differently, and the replay names the first tick where it shows.
    let brake_ticks = (1.0 / config.dt).round() as u64;
    let mut held = vec![false; ids.len()];
    let mut switches = switches.into_iter().peekable();
    // Step by step, stopping at the first divergence: a file that ends early (or claims
    // more ticks than it holds) costs one tick past its last sample, not the whole claim.
    while !sim.is_done() && compare.first.is_none() {
        while let Some(switch) = switches.next_if(|s| s.tick <= sim.tick()) {
            for follower in switch.settings.followers() {
                sim.set_follower(&switch.planned(follower), follower.tracking)
                    .with_context(|| format!("{shown}: the formation of epoch {}", switch.epoch))?;
            }
        }
        while let Some((_, index, stopped)) = holds.next_if(|(step, _, _)| *step <= sim.tick()) {
            held[index] = stopped;
        }
        while let Some((_, robot)) = restarts.next_if(|(tick, _)| *tick <= sim.tick()) {
            sim.restart_follower(&robot).with_context(|| format!("{shown}: a follower that joined again"))?;
        }
        // Followers brake while the tick's clock says the fleet leader is absent.
        sim.set_leader_absent(recorded.leader_absent.contains(&sim.tick()), brake_ticks);
        compare.held.clone_from(&held);
        sim.step_holding(
            &mut |k: u64, states: &[RobotState], followers: &[FollowerSample]| {
                compare.tick(k, states, followers)
            },
            &held,
        );
    }
    compare.tick(ticks, sim.states(), &[]);
    Ok(match compare.first {
        Some(d) => Replayed::Diverged(d),
        None => Replayed::Identical { samples: compare.samples, ticks, per_component: false },
    })
}

struct Compare<'a> {
    recorded: &'a Recorded,
    ids: &'a [String],
    /// Robots held still in the step being compared: a follower whose controller is lost
    /// sends no error sample then.
    held: Vec<bool>,
    first: Option<Divergence>,
    samples: u64,
}

impl Compare<'_> {
    fn tick(&mut self, k: u64, states: &[RobotState], followers: &[FollowerSample]) {
        if self.first.is_some() {
            return;
        }
        for (id, state) in self.ids.iter().zip(states) {
            let channel = || format!("/robot/{id}/state");
            let Some(got) = self.recorded.states.get(&(k, id.clone())) else {
                return self.diverge(channel(), k, "the sample", None, state.pose.x);
            };
            let fields = [
                ("pose.x", got.pose.x, state.pose.x),
                ("pose.y", got.pose.y, state.pose.y),
                ("pose.theta", got.pose.theta, state.pose.theta),
                ("velocity.v", got.velocity.v, state.velocity.v),
                ("velocity.omega", got.velocity.omega, state.velocity.omega),
            ];
            if !self.same(channel, k, &fields) {
                return;
            }
        }
        for (i, (id, sample)) in self.ids.iter().skip(1).zip(followers).enumerate() {
            let channel = || format!("/robot/{id}/error");
            let Some(got) = self.recorded.errors.get(&(k, id.clone())) else {
                if self.held.get(i + 1).copied().unwrap_or(false) {
                    continue;
                }
                return self.diverge(channel(), k, "the sample", None, sample.error.x);
            };
            let (e, w): (&ErrorPosture, _) = (&got.error, &got.waypoint);
            let fields = [
                ("error.x_e", e.x, sample.error.x),
                ("error.y_e", e.y, sample.error.y),
                ("error.theta_e", e.theta, sample.error.theta),
                ("waypoint.x", w.x, sample.waypoint.x),
                ("waypoint.y", w.y, sample.waypoint.y),
                ("waypoint.theta", w.theta, sample.waypoint.theta),
            ];
            if !self.same(channel, k, &fields) {
                return;
            }
        }
    }

    /// Whether every field is equal bit for bit; records the first that is not.
    fn same(&mut self, channel: impl Fn() -> String, k: u64, fields: &[(&'static str, f64, f64)]) -> bool {
        for &(field, recorded, simulated) in fields {
            if recorded.to_bits() != simulated.to_bits() {
                self.diverge(channel(), k, field, Some(recorded), simulated);
                return false;
            }
        }
        self.samples += 1;
        true
    }

    fn diverge(
        &mut self,
        channel: String,
        tick: u64,
        field: &'static str,
        recorded: Option<f64>,
        simulated: f64,
    ) {
        self.first = Some(Divergence { channel, tick, field, recorded, simulated });
    }
}

/// A real-time recording replayed per component: which command a tick applied depended on
/// timing, so the fleet is not re-simulated whole. Instead
/// - the plant: each robot's step from tick `k` to `k + 1` is re-integrated from the state
///   at `k` and the velocity the state at `k + 1` says was applied, and must give that
///   state's pose bit for bit;
/// - each controller is re-run on the recorded states of each tick it sent an error sample
///   for, with the formation of the epoch the tick's clock names (an EKF fed the
///   measurement the plant drew for that tick), and must give that error sample (error
///   posture, waypoint), estimate and command bit for bit (not the commands of ticks the
///   fleet leader was absent: the followers were braking then).
fn per_component(
    shown: &str,
    recorded: &Recorded,
    facts: &crate::recorded_run::RunFacts,
    switches: Vec<Switch>,
) -> Result<Replayed> {
    use flotilla_core::sim::FollowerController;
    let config = facts
        .scenario
        .sim_config(facts.method, facts.level)
        .with_context(|| format!("{shown}: the run's configuration"))?;
    let diverged =
        |channel: String, tick: u64, field: &'static str, recorded: Option<f64>, simulated: f64| {
            Ok(Replayed::Diverged(Divergence { channel, tick, field, recorded, simulated }))
        };
    let mut samples = 0u64;
    let mut last = 0u64;
    // The plant.
    for ((k, robot), state) in &recorded.states {
        let Some(next) = recorded.states.get(&(k + 1, robot.clone())) else { continue };
        let (sin, cos) = state.pose.heading_sin_cos();
        let pose = config.integrator.step_with_trig(&state.pose, sin, cos, next.velocity, config.dt);
        for (field, got, want) in [
            ("pose.x", next.pose.x, pose.x),
            ("pose.y", next.pose.y, pose.y),
            ("pose.theta", next.pose.theta, pose.theta),
        ] {
            if got.to_bits() != want.to_bits() {
                return diverged(format!("/robot/{robot}/state"), k + 1, field, Some(got), want);
            }
        }
        samples += 1;
        last = last.max(k + 1);
    }
    // The controllers, in tick order, each with the formation its tick's clock names.
    let seeds = SeedTree::new(facts.scenario.seed);
    // Each controller is made at the first tick it answered, from its robot's pose then, as
    // a fleet's follower makes it (an EKF's first estimate is drawn around that pose).
    let mut followers: Vec<(PlannedSlot, flotilla_core::sim::FollowerConfig, Option<FollowerController>)> =
        config
            .formation
            .followers()
            .iter()
            .zip(&config.followers)
            .map(|(slot, fc)| (PlannedSlot::fixed(slot.clone()), *fc, None))
            .collect();
    // The safety filter, on the recorded states of every other robot in the fleet's order.
    let robot_order: Vec<String> = config.formation.robots().map(ToString::to_string).collect();
    let mut safety =
        config.safety.filter_for(&config.actuator).with_context(|| format!("{shown}: the run's [safety]"))?;
    let mut neighbours = Vec::with_capacity(robot_order.len());
    let mut switches = switches.into_iter().peekable();
    // A follower process that joined again makes its controller anew at the first tick it
    // answers from its join on.
    let mut restarts = restarts(recorded).into_iter().peekable();
    let mut ticks: Vec<u64> = recorded.errors.keys().map(|(k, _)| *k).collect();
    ticks.dedup();
    for k in ticks {
        while let Some(switch) = switches.next_if(|s| s.tick <= k) {
            for f in switch.settings.followers() {
                if let Some((planned, follower_config, controller)) =
                    followers.iter_mut().find(|(p, _, _)| p.slot.id == f.slot.id)
                {
                    *planned = switch.planned(f);
                    follower_config.tracking = f.tracking;
                    if let Some(c) = controller {
                        c.set_geometry(f.slot.distance, f.slot.bearing);
                        c.set_transition(planned.transition);
                        c.set_tracking(f.tracking);
                    }
                }
            }
        }
        while let Some((_, robot)) = restarts.next_if(|(tick, _)| *tick <= k) {
            if let Some((_, _, controller)) =
                followers.iter_mut().find(|(p, _, _)| p.slot.id.as_str() == robot)
            {
                *controller = None;
            }
        }
        for (planned, follower_config, controller) in &mut followers {
            let slot = &planned.slot;
            let id = slot.id.to_string();
            let Some(got) = recorded.errors.get(&(k, id.clone())) else { continue };
            let (Some(own), Some(leader)) =
                (recorded.states.get(&(k, id.clone())), recorded.states.get(&(k, slot.leader.to_string())))
            else {
                continue; // the file lacks a state the follower had: nothing to compare with
            };
            let controller = controller.get_or_insert_with(|| {
                let mut c = FollowerController::new(
                    slot,
                    follower_config,
                    &own.pose,
                    config.integrator,
                    config.dt,
                    &seeds,
                    facts.run,
                );
                c.set_transition(planned.transition);
                c
            });
            let measurement = recorded.measurements.get(&(k, id.clone())).cloned();
            let guard = match &mut safety {
                None => None,
                Some((filter, apply)) => {
                    let others = robot_order
                        .iter()
                        .filter(|r| **r != id)
                        .filter_map(|r| recorded.states.get(&(k, r.clone())));
                    gather_neighbours(others, &mut neighbours);
                    Some(Guard { filter, apply: *apply, neighbours: &neighbours })
                }
            };
            let sample = controller.on_tick(k, Observed::new(leader), Observed::new(own), measurement, guard);
            if let (Some(estimate), Some(got)) = (sample.estimate, recorded.estimates.get(&(k, id.clone()))) {
                for (field, got, want) in [
                    ("estimate.x", got.x, estimate.pose.x),
                    ("estimate.y", got.y, estimate.pose.y),
                    ("estimate.theta", got.theta, estimate.pose.theta),
                ] {
                    if got.to_bits() != want.to_bits() {
                        return diverged(format!("/robot/{id}/estimate"), k, field, Some(got), want);
                    }
                }
                samples += 1;
            }
            let channel = || format!("/robot/{id}/error");
            for (field, got, want) in [
                ("error.x_e", got.error.x, sample.error.x),
                ("error.y_e", got.error.y, sample.error.y),
                ("error.theta_e", got.error.theta, sample.error.theta),
                ("waypoint.x", got.waypoint.x, sample.waypoint.x),
                ("waypoint.y", got.waypoint.y, sample.waypoint.y),
                ("waypoint.theta", got.waypoint.theta, sample.waypoint.theta),
            ] {
                if got.to_bits() != want.to_bits() {
                    return diverged(channel(), k, field, Some(got), want);
                }
            }
            samples += 1;
            if let Some(&(v, omega)) = recorded.commands.get(&(k, id.clone()))
                && !recorded.leader_absent.contains(&k)
            {
                for (field, got, want) in
                    [("command.v", v, sample.command.v), ("command.omega", omega, sample.command.omega)]
                {
                    if got.to_bits() != want.to_bits() {
                        return diverged(format!("/robot/{id}/cmd"), k, field, Some(got), want);
                    }
                }
                samples += 1;
            }
            last = last.max(k);
        }
    }
    if samples == 0 {
        bail!(
            "{shown}: nothing to compare: the file holds no two consecutive states of a robot, nor an error sample"
        );
    }
    Ok(Replayed::Identical { samples, ticks: last, per_component: true })
}
