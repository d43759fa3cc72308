//! `play`: a recording put back on the fleet's Zenoh keys with its clock, so live analysis,
//! the live view, a recorder and any subscriber run on a file as on a fleet.
//!
//! The player stands in for the plant: it answers `run` with the run the file's
//! `flotilla.run` metadata and scenario attachment describe, waits (briefly) for someone to
//! listen, then puts every recorded sample on its key in file order — each state on
//! `robot/<id>/state` and, when the tick's clock comes, the tick's states as one `states`
//! message, then the clock; commands, error samples, estimates, measurements, events and
//! the plant's separations on theirs — paced by the messages' log times divided by the speed. The Foxglove topics of
//! the file (`/tf`, poses, the scene, `/log`) are derived by whoever shows them, so they are
//! not put.
//!
//! The file is read twice, streaming: once for its metadata and attachment, once to play,
//! through a bounded queue (memory does not grow with the file).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Result, anyhow, bail};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::keys::Role;
use flotilla_fleet::run_info::{self, RunDescription, ScenarioSource};
use flotilla_fleet::wire::{Delivery, MessagePublisher};
use flotilla_proto::{WireMessage, decode, v1};
use tracing::{info, warn};

use crate::reader::{Visitor, read_recording};
use crate::recorded_run::RecordedRun;

/// How to play.
#[derive(Debug, Clone)]
pub struct PlayOptions {
    /// Simulated seconds per wall-clock second (`f64::INFINITY`: as fast as the network takes).
    pub speed: f64,
    /// Peers to wait for before playing, by role (each role's liveliness token: a recorder
    /// and a live analysis declare theirs once they subscribe); none: wait for any
    /// subscriber of the error samples.
    pub wait_for: Vec<Role>,
    /// How long to wait for them before playing anyway.
    pub wait_timeout: Duration,
}

/// What was played.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Played {
    /// Messages put, by kind (`state`, `states`, `cmd`, `error`, `estimate`, `measurement`,
    /// `clock`, `events`, `separation`).
    pub messages: BTreeMap<&'static str, u64>,
    /// Clocks put: the ticks played.
    pub ticks: u64,
}

/// One recorded sample, decoded, with its log time.
enum Item {
    State(v1::RobotState),
    Command(v1::VelocityCommand),
    Error(v1::TrackingErrorSample),
    Estimate(v1::Estimate),
    Measurement(v1::Measurement),
    Clock(v1::Clock),
    Event(v1::FleetEvent),
    Separation(v1::Separation),
}

/// The description of the run recorded in `path`, as its plant gave it.
pub fn describe(path: &Path, keys: &FleetKeys) -> Result<RunDescription> {
    let mut found = RecordedRun::default();
    read_recording(path, &mut found)?;
    let facts = found.resolve(path)?;
    let source =
        ScenarioSource { source: facts.scenario_source, text: facts.scenario_toml, scenario: facts.scenario };
    RunDescription::new(keys, &source, facts.method, facts.level, facts.run, facts.mode, facts.total_ticks)
}

/// Sends the file's samples, decoded, into a bounded queue; the first bad message ends it.
struct Feeder {
    queue: tokio::sync::mpsc::Sender<(u64, Item)>,
    failure: Option<String>,
}

impl Visitor for Feeder {
    fn message(&mut self, topic: &str, log_time: u64, data: &[u8]) {
        if self.failure.is_some() {
            return;
        }
        let item = match item_of(topic, data) {
            Ok(Some(item)) => item,
            Ok(None) => return,
            Err(e) => {
                self.failure = Some(format!("{topic} at log time {log_time}: {e}"));
                return;
            }
        };
        if self.queue.blocking_send((log_time, item)).is_err() {
            self.failure = Some("the player stopped".to_owned());
        }
    }
}

/// The sample a recorded message is, `None` for a topic not played.
fn item_of(topic: &str, data: &[u8]) -> Result<Option<Item>> {
    fn one<M: WireMessage>(data: &[u8]) -> Result<M> {
        decode::<M>(data).map_err(|e| anyhow!("does not decode as {}: {e}", M::FULL_NAME))
    }
    let leaf = topic.strip_prefix("/robot/").and_then(|rest| rest.rsplit_once('/')).map(|(_, leaf)| leaf);
    Ok(Some(match (topic, leaf) {
        (_, Some("state")) => Item::State(one(data)?),
        (_, Some("cmd")) => Item::Command(one(data)?),
        (_, Some("error")) => Item::Error(one(data)?),
        (_, Some("estimate")) => Item::Estimate(one(data)?),
        (_, Some("measurement")) => Item::Measurement(one(data)?),
        ("/clock", _) => Item::Clock(one(data)?),
        ("/events", _) => Item::Event(one(data)?),
        (flotilla_record::SEPARATION_TOPIC, _) => Item::Separation(one(data)?),
        _ => return Ok(None),
    }))
}

/// Publishers per robot of one kind, declared on first use (robots are the file's, whose
/// reader admits a bounded number).
struct PerRobot<M> {
    key: fn(&FleetKeys, &str) -> String,
    publishers: BTreeMap<String, MessagePublisher<M>>,
}

impl<M: WireMessage> PerRobot<M> {
    fn new(key: fn(&FleetKeys, &str) -> String) -> Self {
        Self { key, publishers: BTreeMap::new() }
    }

    async fn put(
        &mut self,
        session: &zenoh::Session,
        keys: &FleetKeys,
        robot: &str,
        message: &M,
    ) -> Result<()> {
        if !self.publishers.contains_key(robot) {
            let publisher = MessagePublisher::declare(session, (self.key)(keys, robot)).await?;
            self.publishers.insert(robot.to_owned(), publisher);
        }
        match self.publishers.get(robot) {
            Some(publisher) => publisher.put(message).await,
            None => Ok(()),
        }
    }
}

/// Plays `path` on fleet `keys` through `session` (which should listen where the
/// subscribers connect), as [`PlayOptions`] say.
pub async fn play(
    session: &zenoh::Session,
    keys: &FleetKeys,
    path: &Path,
    options: &PlayOptions,
) -> Result<Played> {
    if options.speed.is_nan() || options.speed <= 0.0 {
        bail!("the speed must be positive (inf: as fast as possible), got {}", options.speed);
    }
    let description = {
        let (path, keys) = (path.to_path_buf(), keys.clone());
        tokio::task::spawn_blocking(move || describe(&path, &keys)).await.map_err(|e| anyhow!("{e}"))??
    };
    info!(
        scenario = description.scenario,
        method = description.method.as_str(),
        level = description.level,
        run = description.run,
        "playing {}",
        path.display()
    );
    // The description as the fleet's readers take it: its formation names the robots.
    let fleet_run = run_info::FleetRun::parse(&description.to_json()?, keys.fleet())?;
    let _run = run_info::declare_queryable(session, keys, &description).await?;
    let states = MessagePublisher::<v1::FleetState>::declare(session, keys.states()).await?;
    let clock = MessagePublisher::<v1::Clock>::declare(session, keys.clock()).await?;
    let events = MessagePublisher::<v1::FleetEvent>::declare(session, keys.events()).await?;
    let separation = MessagePublisher::<v1::Separation>::declare(session, keys.separation()).await?;
    let mut robot_states = PerRobot::<v1::RobotState>::new(FleetKeys::state);
    let mut commands = PerRobot::<v1::VelocityCommand>::new(FleetKeys::cmd);
    let mut errors = PerRobot::<v1::TrackingErrorSample>::new(FleetKeys::error);
    let mut estimates = PerRobot::<v1::Estimate>::new(FleetKeys::estimate);
    let mut measurements = PerRobot::<v1::Measurement>::new(FleetKeys::measurement);
    wait_for_listeners(session, keys, &fleet_run, options).await;

    let (queue, mut items) = tokio::sync::mpsc::channel(4096);
    let reading: tokio::task::JoinHandle<Result<()>> = {
        let path: PathBuf = path.to_path_buf();
        tokio::task::spawn_blocking(move || {
            let mut feeder = Feeder { queue, failure: None };
            let summary = read_recording(&path, &mut feeder)?;
            if let Some(f) = feeder.failure {
                bail!("{}: {f}", path.display());
            }
            if let Some(cut) = summary.truncated {
                warn!(file = %path.display(), reason = cut.reason, "the file is cut short: played what it holds");
            }
            Ok(())
        })
    };
    let mut played = Played::default();
    let mut count = |kind: &'static str| *played.messages.entry(kind).or_default() += 1;
    let mut states_sequence = 0u64;
    let mut start: Option<(u64, tokio::time::Instant)> = None;
    let mut ticks = 0u64;
    let mut order = TickOrder::new(fleet_run.config.formation.robots().count());
    while let Some((log_time, item)) = items.recv().await {
        let (first, began) = *start.get_or_insert((log_time, tokio::time::Instant::now()));
        if options.speed.is_finite() {
            // A file's log times may span anything: a wait beyond what the clock can hold
            // is refused rather than overflowed.
            let wait = log_time.saturating_sub(first) as f64 / 1e9 / options.speed;
            let Some(at) = Duration::try_from_secs_f64(wait).ok().and_then(|due| began.checked_add(due))
            else {
                bail!(
                    "{}: log time {log_time} is {wait:.3e} s of playing after the first message at --speed {}: \
                     too far to wait for (give a higher --speed, or inf)",
                    path.display(),
                    options.speed
                );
            };
            tokio::time::sleep_until(at).await;
        }
        match item {
            Item::State(m) => {
                robot_states.put(session, keys, &m.robot_id.clone(), &m).await?;
                count("state");
                let ready = order.state(m);
                ticks += put_ordered(&states, &clock, ready, &mut states_sequence, &mut count).await?;
            }
            Item::Clock(c) => {
                let ready = order.clock(c);
                ticks += put_ordered(&states, &clock, ready, &mut states_sequence, &mut count).await?;
            }
            Item::Command(m) => {
                commands.put(session, keys, &m.robot_id.clone(), &m).await?;
                count("cmd");
            }
            Item::Error(m) => {
                errors.put(session, keys, &m.robot_id.clone(), &m).await?;
                count("error");
            }
            Item::Estimate(m) => {
                estimates.put(session, keys, &m.robot_id.clone(), &m).await?;
                count("estimate");
            }
            Item::Measurement(m) => {
                measurements.put(session, keys, &m.robot_id.clone(), &m).await?;
                count("measurement");
            }
            Item::Event(e) => {
                events.put(&e).await?;
                count("events");
            }
            Item::Separation(m) => {
                separation.put(&m).await?;
                count("separation");
            }
        }
    }
    let rest = order.finish();
    ticks += put_ordered(&states, &clock, rest, &mut states_sequence, &mut count).await?;
    reading.await.map_err(|e| anyhow!("{e}"))??;
    played.ticks = ticks;
    Ok(played)
}

/// What the player puts, in order: a tick's states as one message, or a clock.
#[derive(Debug, Clone, PartialEq)]
enum Ordered {
    States(u64, Vec<v1::RobotState>),
    Clock(v1::Clock),
}

/// Puts each tick's states before that tick's clock, as the plant sends them, whatever
/// order the file holds them in: a recorder writes each as it comes, and keys are not
/// ordered with each other (a clock may come before its tick's states, even after a later
/// tick's clock). A tick's states go once all its robots' are there, or once a later tick's
/// are (none are coming then), and a clock once its tick's states have gone.
#[derive(Debug)]
struct TickOrder {
    robots: usize,
    states: BTreeMap<u64, Vec<v1::RobotState>>,
    clocks: BTreeMap<u64, v1::Clock>,
    /// The latest tick whose states have gone.
    done: Option<u64>,
}

impl TickOrder {
    fn new(robots: usize) -> Self {
        Self { robots, states: BTreeMap::new(), clocks: BTreeMap::new(), done: None }
    }

    fn state(&mut self, state: v1::RobotState) -> Vec<Ordered> {
        let tick = state.tick;
        if self.done.is_some_and(|d| tick <= d) {
            // Too late for its tick's message (gone, partial): the per-robot key had it.
            return Vec::new();
        }
        let held = self.states.entry(tick).or_default();
        held.push(state);
        if held.len() < self.robots {
            return Vec::new();
        }
        self.release(tick)
    }

    fn clock(&mut self, clock: v1::Clock) -> Vec<Ordered> {
        if self.done.is_some_and(|d| clock.tick <= d) {
            return vec![Ordered::Clock(clock)];
        }
        self.clocks.insert(clock.tick, clock);
        Vec::new()
    }

    /// Everything of ticks up to `through`, in tick order.
    fn release(&mut self, through: u64) -> Vec<Ordered> {
        let mut out = Vec::new();
        let ticks: std::collections::BTreeSet<u64> = self
            .states
            .range(..=through)
            .map(|(t, _)| *t)
            .chain(self.clocks.range(..=through).map(|(t, _)| *t))
            .collect();
        for tick in ticks {
            if let Some(states) = self.states.remove(&tick) {
                out.push(Ordered::States(tick, states));
            }
            if let Some(clock) = self.clocks.remove(&tick) {
                out.push(Ordered::Clock(clock));
            }
            self.done = Some(self.done.map_or(tick, |d| d.max(tick)));
        }
        out
    }

    /// Everything still held, in tick order (the end of the file).
    fn finish(&mut self) -> Vec<Ordered> {
        self.release(u64::MAX)
    }
}

/// Puts `ready` in order; returns the clocks put.
async fn put_ordered(
    states: &MessagePublisher<v1::FleetState>,
    clock: &MessagePublisher<v1::Clock>,
    ready: Vec<Ordered>,
    sequence: &mut u64,
    count: &mut impl FnMut(&'static str),
) -> Result<u64> {
    let mut clocks = 0;
    for item in ready {
        match item {
            Ordered::States(tick, entries) => {
                states.put(&flotilla_proto::convert::fleet_state(tick, *sequence, entries)).await?;
                *sequence += 1;
                count("states");
            }
            Ordered::Clock(c) => {
                clock.put(&c).await?;
                count("clock");
                clocks += 1;
            }
        }
    }
    Ok(clocks)
}

/// Waits up to the options' timeout until every role of `wait_for` has a peer live (or,
/// with none named, something subscribes to the error samples of the run's first follower),
/// so what comes first is not lost.
async fn wait_for_listeners(
    session: &zenoh::Session,
    keys: &FleetKeys,
    run: &run_info::FleetRun,
    options: &PlayOptions,
) {
    let deadline = tokio::time::Instant::now() + options.wait_timeout;
    let late = || {
        warn!(
            waited_s = options.wait_timeout.as_secs_f64(),
            "not everyone waited for is there: playing anyway"
        );
    };
    if !options.wait_for.is_empty() {
        let mut missing = options.wait_for.clone();
        while !missing.is_empty() {
            let mut still = Vec::new();
            for role in missing {
                let key = keys.alive(role, "*");
                let found = flotilla_fleet::presence::live_tokens(
                    session,
                    &key,
                    Duration::from_millis(200),
                    1,
                    |_| true,
                )
                .await
                .unwrap_or_default();
                if found.is_empty() {
                    still.push(role);
                }
            }
            missing = still;
            if !missing.is_empty() {
                if tokio::time::Instant::now() >= deadline {
                    return late();
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
        // A peer's token can come before its subscriptions reach this session's
        // publishers: wait, as long as there is time, until the clock has a subscriber.
        if let Ok(probe) =
            MessagePublisher::<v1::Clock>::on_demand(session, keys.clock(), Delivery::Lossless).await
        {
            while !probe.wanted() && tokio::time::Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
        tokio::time::sleep(
            Duration::from_millis(100).min(deadline.saturating_duration_since(tokio::time::Instant::now())),
        )
        .await;
        info!("every peer waited for is there: playing");
        return;
    }
    let Some(first) = run.config.formation.followers().first().map(|f| f.id.to_string()) else { return };
    let Ok(probe) = MessagePublisher::<v1::TrackingErrorSample>::on_demand(
        session,
        keys.error(&first),
        Delivery::Lossless,
    )
    .await
    else {
        return;
    };
    while !probe.wanted() {
        if tokio::time::Instant::now() >= deadline {
            return late();
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    info!("a subscriber is there: playing");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(robot: &str, tick: u64) -> v1::RobotState {
        v1::RobotState { robot_id: robot.into(), tick, ..v1::RobotState::default() }
    }

    fn clock(tick: u64) -> v1::Clock {
        v1::Clock { tick, ..v1::Clock::default() }
    }

    fn shape(out: &[Ordered]) -> Vec<String> {
        out.iter()
            .map(|o| match o {
                Ordered::States(t, s) => format!("states {t} ({})", s.len()),
                Ordered::Clock(c) => format!("clock {}", c.tick),
            })
            .collect()
    }

    #[test]
    fn the_plants_separations_are_played_and_foxglove_topics_are_not() {
        let m = v1::Separation { tick: 4, min_distance: 0.2, ..v1::Separation::default() };
        let data = flotilla_proto::encode(&m);
        assert!(matches!(item_of("/fleet/separation", &data), Ok(Some(Item::Separation(s))) if s == m));
        assert!(matches!(item_of("/tf", &data), Ok(None)));
        assert!(item_of("/fleet/separation", b"\xff\xff").is_err());
    }

    #[test]
    fn each_ticks_states_go_before_its_clock_whatever_the_file_order() {
        let mut order = TickOrder::new(2);
        let mut out = Vec::new();
        // Clock 0 before its states; clock 1 before the states of 0 are complete.
        out.extend(order.clock(clock(0)));
        out.extend(order.state(state("a", 0)));
        out.extend(order.clock(clock(1)));
        out.extend(order.state(state("b", 0)));
        out.extend(order.state(state("a", 1)));
        out.extend(order.state(state("b", 1)));
        // Tick 2 never gets b's state; tick 3's complete states release it, partial.
        out.extend(order.state(state("a", 2)));
        out.extend(order.clock(clock(2)));
        out.extend(order.state(state("a", 3)));
        out.extend(order.state(state("b", 3)));
        // A clock of a tick already gone goes at once; a late state is dropped.
        out.extend(order.clock(clock(3)));
        out.extend(order.state(state("b", 2)));
        out.extend(order.clock(clock(4)));
        out.extend(order.finish());
        assert_eq!(
            shape(&out),
            [
                "states 0 (2)",
                "clock 0",
                "states 1 (2)",
                "clock 1",
                "states 2 (1)",
                "clock 2",
                "states 3 (2)",
                "clock 3",
                "clock 4"
            ]
        );
    }
}
