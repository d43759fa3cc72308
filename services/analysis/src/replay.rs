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
//!   counted as divergences.
//!
//! Refused by name: real-time recordings (which command a tick applied depends on timing
//! there), and an EKF follower resumed after a stop (its restarted filter is not replayed).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use flotilla_core::control::ErrorPosture;
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, RobotState};
use flotilla_proto::{ClockMode, Stamped, TrackingError, v1};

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
        /// Samples compared (states and error samples).
        samples: u64,
        /// Ticks re-simulated.
        ticks: u64,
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
}

/// Stop and resume events kept (each a robot and a tick): more is not a run to replay.
const MAX_HOLDS: usize = 100_000;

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
            _ => {}
        }
    }

    fn message(&mut self, topic: &str, log_time: u64, data: &[u8]) {
        if topic != "/clock" || self.bad_clock.is_some() {
            return;
        }
        match flotilla_proto::decode::<v1::Clock>(data) {
            Ok(clock) => {
                self.epochs.insert(clock.tick, clock.formation_epoch);
            }
            Err(e) => self.bad_clock = Some((log_time, e.to_string())),
        }
    }
}

/// Replays the lockstep recording `path`; an error says why it cannot be replayed.
pub fn replay(path: &Path) -> Result<Replayed> {
    let shown = path.display();
    let mut recorded = Recorded::default();
    let summary = read_recording(path, &mut recorded)?;
    if let Some(cut) = &summary.truncated {
        bail!("{shown} is cut short ({}): repair it with `flotilla-recorder recover` first", cut.reason);
    }
    let facts = recorded.run.resolve(path)?;
    if facts.mode != ClockMode::Lockstep {
        bail!(
            "{shown} was recorded in real-time: which command each tick applied depends on timing there; only \
             lockstep recordings are replayed (a per-component replay of real-time ones is not built yet)"
        );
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
    let ids: Vec<String> = config.formation.robots().map(ToString::to_string).collect();
    let mut sim = FleetSim::new(&config, &SeedTree::new(scenario.seed), facts.run)
        .map_err(|e| anyhow::anyhow!("{shown}: the run does not configure: {e}"))?;
    let mut compare = Compare { recorded: &recorded, ids: &ids, held: Vec::new(), first: None, samples: 0 };
    if let Some((log_time, why)) = &recorded.bad_clock {
        bail!("{shown}: a /clock message at log time {log_time} does not decode: {why}");
    }
    // The ticks at which the clocks name a new epoch, each with that epoch's formation.
    let mut switches: Vec<(u64, u64, flotilla_proto::FormationSettings)> = Vec::new();
    let mut held = 0u64;
    for (&tick, &epoch) in &recorded.epochs {
        if epoch == held {
            continue;
        }
        let formation = recorded.formations.get(&epoch).with_context(|| {
            format!("{shown}: the clock of tick {tick} names formation epoch {epoch}, whose formation the file does not hold")
        })?;
        let settings = flotilla_proto::FormationSettings::try_from(formation.clone())
            .with_context(|| format!("{shown}: the formation of epoch {epoch}"))?;
        switches.push((tick, epoch, settings));
        held = epoch;
    }
    // A robot-stopped event is stamped with the tick after the step that first held the
    // robot (the plant publishes it with its next tick); a robot-resumed one with the tick
    // after the first step that moved it again.
    let resumed_ekf = facts.method == flotilla_core::sim::Method::Ekf && recorded.holds.iter().any(|h| !h.2);
    if resumed_ekf {
        bail!(
            "{shown}: an EKF follower's robot was resumed after a stop, and a restarted EKF's filter is not \
             replayed yet"
        );
    }
    let mut holds: Vec<(u64, usize, bool)> = Vec::new();
    for (tick, robot, stopped) in &recorded.holds {
        let index = ids.iter().position(|id| id == robot).with_context(|| {
            format!("{shown}: a stop or resume event names `{robot}`, not a robot of the run")
        })?;
        holds.push((tick.saturating_sub(1), index, *stopped));
    }
    holds.sort_by_key(|h| h.0);
    let mut holds = holds.into_iter().peekable();
    let mut held = vec![false; ids.len()];
    let mut switches = switches.into_iter().peekable();
    // Step by step, stopping at the first divergence: a file that ends early (or claims
    // more ticks than it holds) costs one tick past its last sample, not the whole claim.
    while !sim.is_done() && compare.first.is_none() {
        while let Some((_, epoch, settings)) = switches.next_if(|(tick, _, _)| *tick <= sim.tick()) {
            for follower in settings.followers() {
                sim.set_follower(&follower.slot, follower.tracking)
                    .with_context(|| format!("{shown}: the formation of epoch {epoch}"))?;
            }
        }
        while let Some((_, index, stopped)) = holds.next_if(|(step, _, _)| *step <= sim.tick()) {
            held[index] = stopped;
        }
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
        None => Replayed::Identical { samples: compare.samples, ticks },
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
