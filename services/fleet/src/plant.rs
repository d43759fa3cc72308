//! The plant: the simulator peer. It owns the true state of every robot, applies the
//! commanded velocities with input noise within the actuator limits, publishes every
//! robot's state (and the EKF followers' measurements), and keeps the clock and the
//! formation.
//!
//! When to step, with which commands and which robots to hold still is decided by the
//! [`Conductor`], a state machine without I/O; this loop only moves bytes between Zenoh
//! and it, and checks every wire value before the conductor sees it.
//!
//! **Lockstep** (the default): the plant publishes tick `k` and advances once every live
//! controller has answered with its command for `k` (and every live recorder has
//! acknowledged it), whatever order messages arrive in, so a run equals the in-process
//! simulation bit for bit; a peer silent for the lockstep timeout is passed over, with an
//! event, until it answers again. **Real time**: the plant steps on a wall-clock period
//! and applies the latest command of each robot (zero-order hold); a command older than
//! the timeout brakes that robot to a stop.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use flotilla_core::formation::{FormationLimits, RobotId};
use flotilla_core::pose::Velocity;
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{Plant, ScheduledAction, ScheduledChange, SimConfig};
use flotilla_proto::{ClockMode, ClockTick, Stamp, Stamped, WireMessage, v1};
use flotilla_record::limits::{MAX_TEXT_BYTES, clip};
use serde::Serialize;
use tokio::sync::watch;
use tracing::{debug, info, warn};
use zenoh::Session;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::query::Query;
use zenoh::sample::SampleKind;

use crate::conductor::{Action, CommandVerdict, Conductor, ConductorConfig};
use crate::formation::{
    FormationBook, ParsedRequest, ReplyFormat, Request, parse_query, selector_parameters, view_of,
};
use crate::keys::{FleetKeys, Role};
use crate::run_info::RunDescription;
use crate::separation::{SeparationMonitor, SeparationStatus};
use crate::tick::Throttle;
use crate::wire::{Delivery, MessagePublisher, decode_sample};

/// How the plant runs.
#[derive(Debug, Clone)]
pub struct PlantOptions {
    /// Lockstep or real time.
    pub mode: ClockMode,
    /// Ticks to run (`None`: the scenario's duration; `Some(0)` runs until stopped).
    pub ticks: Option<u64>,
    /// Start paused (`control/resume` starts it).
    pub start_paused: bool,
    /// Wait until the leader and every follower are alive before tick 0.
    pub wait_for_controllers: bool,
    /// Wait until this many recorders are alive before tick 0 (so the file starts at
    /// tick 0).
    pub expect_recorders: usize,
    /// Real time: a command older than this brakes its robot.
    pub command_timeout: Duration,
    /// Lockstep: a live controller or recorder that has not answered a tick within this
    /// is passed over (its robot held) until it answers again.
    pub lockstep_timeout: Duration,
    /// Allowed desired distances in formation changes.
    pub limits: FormationLimits,
    /// How long to wait for the expected peers before giving up.
    pub start_timeout: Duration,
}

impl Default for PlantOptions {
    fn default() -> Self {
        Self {
            mode: ClockMode::Lockstep,
            ticks: None,
            start_paused: false,
            wait_for_controllers: true,
            expect_recorders: 0,
            command_timeout: Duration::from_millis(500),
            lockstep_timeout: Duration::from_millis(2000),
            limits: FormationLimits { min_distance: 0.05, max_distance: 10.0 },
            start_timeout: Duration::from_secs(60),
        }
    }
}

/// How many ticks back a real-time command may be and still count.
const COMMAND_WINDOW: u64 = 1000;

/// Lockstep: how many ticks a recorder may trail the fleet (far within its own window of
/// ticks held, `ClockRules::window`): its writing overlaps the next ticks rather than adds
/// to each, and the run's last tick still waits until the file holds everything.
const RECORDER_LAG: u64 = 8;

/// Inputs taken off the subscribers before each decision, at most (a flood cannot keep
/// the plant from stepping).
const MAX_INPUTS_PER_POLL: usize = 10_000;

/// Simulated time of tick `k`: saturating, never a panic on a huge `k · dt`.
fn sim_time_of(k: u64, dt: f64) -> Duration {
    Duration::try_from_secs_f64(k as f64 * dt).unwrap_or(Duration::MAX)
}

/// Per robot: commands the plant limited or refused.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct ActuatorStatus {
    /// Commands saturated to the actuator limits.
    pub saturated: u64,
    /// Commands refused as not finite (or undecodable) and replaced by braking.
    pub refused: u64,
}

/// Commands and acknowledgements the plant did not take, by why.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct Refusals {
    /// For a tick not yet published.
    pub future: u64,
    /// For a tick already past, or older than the command held.
    pub stale: u64,
    /// A second answer for the same tick.
    pub duplicate: u64,
    /// Undecodable, for an unknown robot, or naming another robot than its key.
    pub malformed: u64,
}

/// State shared between the stepping loop and the queryables.
struct Shared {
    book: FormationBook,
    /// Past formations by epoch, so a follower can fetch exactly the one a tick names.
    history: VecDeque<(u64, v1::Formation)>,
    /// The next tick the loop will publish: a change made now applies from it.
    next_tick: u64,
    /// Asked for by `control/stop` / `control/resume`; the loop tells the conductor.
    paused: bool,
    finished: bool,
    live: Vec<String>,
    /// Real time: state-published → command-applied delays, microseconds, most recent.
    delays_us: VecDeque<u64>,
    /// Real time: state-published → command-received latencies, microseconds.
    latencies_us: VecDeque<u64>,
    /// The robots' ids, in the plant's order (what the per-robot vectors are indexed by).
    robot_ids: Vec<String>,
    /// Per robot: its controller's latest publication → command latencies (both clock
    /// modes: in lockstep they time the controller), microseconds.
    controller_latencies_us: Vec<VecDeque<u64>>,
    stopped_robots: BTreeMap<String, String>,
    actuators: BTreeMap<String, ActuatorStatus>,
    /// Per robot: commands refused before they reached the plant (not decodable as a
    /// finite velocity).
    wire_refused: Vec<u64>,
    refusals: Refusals,
    /// Events from the queryables (formation changes); the loop publishes them.
    events: Vec<v1::FleetEvent>,
    /// How far apart the robots have been.
    separation: SeparationStatus,
}

impl Shared {
    /// An event of a queryable, stamped with the formation epoch as it is now: two changes
    /// applied before the same tick are epochs n and n + 1, not both the later.
    fn event(&mut self, kind: v1::FleetEventKind, subject: &str, role: &str, detail: impl Into<String>) {
        let mut event = v1::FleetEvent::about(kind, subject, role, detail);
        event.formation_epoch = self.book.epoch();
        self.events.push(event);
    }

    /// After the book took a change for `tick`: its formation-changed event (carrying the
    /// whole new formation: a recording holds every formation of its run, for `flotilla
    /// replay`) and its place in the history followers fetch from.
    fn changed(&mut self, detail: String, tick: u64) {
        self.event(v1::FleetEventKind::FormationChanged, "", "", detail);
        let formation = self.book.to_proto();
        if let Some(event) = self.events.last_mut() {
            event.formation = Some(formation.clone());
        }
        let entry = (self.book.epoch(), formation);
        self.history.push_back(entry);
        while self.history.len() > HISTORY {
            self.history.pop_front();
        }
        info!(epoch = self.book.epoch(), tick, "formation changed");
    }
}

/// The shared state, whoever held it last: a panic elsewhere must not stop the plant.
fn lock(shared: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    shared.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

const HISTORY: usize = 64;
const DELAY_WINDOW: usize = 100_000;
/// Latencies kept per controller, for the slowest controllers of the status.
const CONTROLLER_WINDOW: usize = 128;
/// How many of the slowest controllers the status names.
const SLOWEST_SHOWN: usize = 5;

/// One controller's publication → command latency over its latest commands.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ControllerLatency {
    /// The robot it drives.
    pub robot: String,
    /// Median, microseconds.
    pub p50_us: u64,
    /// Largest, microseconds.
    pub max_us: u64,
    /// Commands the figures cover (at most the last 128).
    pub commands: usize,
}

/// The controllers with the largest median latency, slowest first (ties by robot id), at
/// most [`SLOWEST_SHOWN`].
fn slowest_controllers(ids: &[String], windows: &[VecDeque<u64>]) -> Vec<ControllerLatency> {
    let mut all: Vec<ControllerLatency> = ids
        .iter()
        .zip(windows)
        .filter(|(_, w)| !w.is_empty())
        .map(|(robot, w)| {
            let mut sorted: Vec<u64> = w.iter().copied().collect();
            sorted.sort_unstable();
            ControllerLatency {
                robot: robot.clone(),
                p50_us: percentile(&sorted, 50.0).unwrap_or(0),
                max_us: sorted.last().copied().unwrap_or(0),
                commands: sorted.len(),
            }
        })
        .collect();
    all.sort_by(|a, b| b.p50_us.cmp(&a.p50_us).then_with(|| a.robot.cmp(&b.robot)));
    all.truncate(SLOWEST_SHOWN);
    all
}

/// The `control/status` reply.
#[derive(Debug, Serialize)]
pub struct Status {
    /// Fleet name.
    pub fleet: String,
    /// `lockstep` or `real-time`.
    pub mode: ClockMode,
    /// The next tick to be published.
    pub tick: u64,
    /// Ticks in the run (0: unbounded).
    pub total_ticks: u64,
    /// Paused by `control/stop`.
    pub paused: bool,
    /// The run is over.
    pub finished: bool,
    /// The current formation epoch.
    pub formation_epoch: u64,
    /// Peers whose liveliness tokens are present, as `role/id`, sorted.
    pub alive: Vec<String>,
    /// Robots the plant holds still because their controller is gone or silent.
    pub stopped: Vec<String>,
    /// Why each stopped robot is held.
    pub stopped_reasons: BTreeMap<String, String>,
    /// Per robot with any: commands saturated to the actuator limits or refused.
    pub actuators: BTreeMap<String, ActuatorStatus>,
    /// Commands and acknowledgements not taken, by why.
    pub refused: Refusals,
    /// Real time: median state-to-command delay, microseconds.
    pub delay_p50_us: Option<u64>,
    /// Real time: 99th-percentile delay, microseconds.
    pub delay_p99_us: Option<u64>,
    /// Real time: median state-published → command-received latency, microseconds (the
    /// delay less the wait for the next step).
    pub latency_p50_us: Option<u64>,
    /// Real time: 99th-percentile latency, microseconds.
    pub latency_p99_us: Option<u64>,
    /// The controllers slowest to answer a publication (median of their latest commands),
    /// slowest first, at most five.
    pub slowest_controllers: Vec<ControllerLatency>,
    /// How far apart the robots have been: the closest pair so far and now, and the time
    /// and times any pair came closer than the safety distance `2r`.
    pub separation: SeparationStatus,
}

fn percentile(sorted: &[u64], p: f64) -> Option<u64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted.get(rank.min(sorted.len() - 1)).copied()
}

fn push_bounded(window: &mut VecDeque<u64>, d: Duration) {
    window.push_back(u64::try_from(d.as_micros()).unwrap_or(u64::MAX));
    if window.len() > DELAY_WINDOW {
        window.pop_front();
    }
}

/// Warnings about refused inputs, at most one a second per kind.
struct Warnings {
    command: Throttle,
    ack: Throttle,
    presence: Throttle,
}

/// Runs the plant until the run's last tick (or forever in unbounded real time).
/// `description` is what it answers on `run`: the run it plays, which must be this one
/// (its run index, step, clock mode and ticks).
pub async fn run(
    session: Session,
    keys: FleetKeys,
    config: SimConfig,
    seeds: SeedTree,
    description: RunDescription,
    options: PlantOptions,
) -> Result<()> {
    let ids: Vec<String> = config.formation.robots().map(ToString::to_string).collect();
    let total_ticks = options.ticks.unwrap_or(config.ticks);
    let run_index = description.run;
    if description.fleet != keys.fleet()
        || description.total_ticks != total_ticks
        || description.mode != options.mode
        || description.dt != config.dt
    {
        bail!(
            "the run description (fleet `{}`, {} ticks, {}, dt {} s) is not the run played (fleet `{}`, {total_ticks} ticks, {}, dt {} s)",
            description.fleet,
            description.total_ticks,
            crate::run_info::mode_name(description.mode),
            description.dt,
            keys.fleet(),
            crate::run_info::mode_name(options.mode),
            config.dt
        );
    }
    // Made once: every answer on `run` is these bytes.
    let run_answer = ZBytes::from(description.to_json()?);
    let mut plant = Plant::new(&config, &seeds, run_index).context("plant configuration")?;
    let book = FormationBook::new(&config, options.limits).map_err(anyhow::Error::msg)?;
    let mut separation = SeparationMonitor::new(ids.clone(), config.safety.barrier.safety_radius, config.dt);
    // The scenario's `[[schedule]]`, applied as the in-process simulation applies it.
    let mut schedule: VecDeque<ScheduledChange> = config.schedule.iter().cloned().collect();
    // Per robot: the first tick a scheduled hold no longer holds it, and whether it held
    // the robot at the last step (to tell the fleet when that changes).
    let mut held_until = vec![0u64; ids.len()];
    let mut scheduled_held = vec![false; ids.len()];
    let shared = Arc::new(Mutex::new(Shared {
        history: VecDeque::from([(0, book.to_proto())]),
        book,
        next_tick: 0,
        paused: options.start_paused,
        finished: false,
        live: Vec::new(),
        delays_us: VecDeque::new(),
        latencies_us: VecDeque::new(),
        robot_ids: ids.clone(),
        controller_latencies_us: vec![VecDeque::new(); ids.len()],
        stopped_robots: BTreeMap::new(),
        actuators: BTreeMap::new(),
        wire_refused: vec![0; ids.len()],
        refusals: Refusals::default(),
        events: Vec::new(),
        separation: separation.status(),
    }));
    let (control_tx, mut control_rx) = watch::channel(0u64);

    // One simulator per fleet.
    crate::presence::refuse_duplicate(&session, &keys, Role::Plant, crate::presence::Identities::Any).await?;
    // In real time a peer on a slow link loses samples rather than holding up the clock.
    let delivery = Delivery::of(options.mode);
    let mut state_pubs = Vec::new();
    let mut measurement_pubs = BTreeMap::new();
    for id in &ids {
        // Per-robot states for whoever subscribes to them; the controllers read `states`.
        state_pubs
            .push(MessagePublisher::<v1::RobotState>::on_demand(&session, keys.state(id), delivery).await?);
    }
    let mut fleet_state_pub =
        MessagePublisher::<v1::FleetState>::declare_delivered(&session, keys.states(), delivery).await?;
    let mut separation_pub =
        MessagePublisher::<v1::Separation>::declare_delivered(&session, keys.separation(), delivery).await?;
    for (i, fc) in config.followers.iter().enumerate() {
        if matches!(fc.localisation, flotilla_core::sim::Localisation::Ekf(_)) {
            let id = &ids[i + 1];
            measurement_pubs.insert(
                i + 1,
                MessagePublisher::<v1::Measurement>::declare_delivered(
                    &session,
                    keys.measurement(id),
                    delivery,
                )
                .await?,
            );
        }
    }
    let mut clock_pub =
        MessagePublisher::<v1::Clock>::declare_delivered(&session, keys.clock(), delivery).await?;
    let mut event_pub =
        MessagePublisher::<v1::FleetEvent>::declare_delivered(&session, keys.events(), delivery).await?;
    let command_sub = session
        .declare_subscriber(keys.every_robot("cmd"))
        .await
        .map_err(|e| anyhow::anyhow!("cmd subscriber: {e}"))?;
    // Every key the plant receives or routes for its clients, declared: see
    // `wire::declare_route`.
    let robot_ids = ids.iter().map(String::as_str);
    let _routes =
        crate::wire::declare_robot_routes(&session, &keys, robot_ids, &["cmd", "error", "estimate"]).await?;
    let acks = session
        .declare_subscriber(keys.recorder_ack())
        .await
        .map_err(|e| anyhow::anyhow!("recorder ack subscriber: {e}"))?;
    let recorder_failures = session
        .declare_subscriber(keys.recorder_failures())
        .await
        .map_err(|e| anyhow::anyhow!("recorder failure subscriber: {e}"))?;
    let mut failures_told = FailuresTold::default();
    // Room for every token a fleet can hold at once: the history (the tokens already
    // there, for a plant that restarts in a running fleet) is delivered inside the
    // declaration, before anything takes it out, so a smaller channel would hold the
    // declaration up for ever.
    let liveliness = session
        .liveliness()
        .declare_subscriber(keys.alive_all())
        .history(true)
        .with(zenoh::handlers::FifoChannel::new(ids.len() + crate::conductor::MAX_OTHER_PEERS + 64))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    let queryable = session
        .declare_queryable(format!("{}/**", keys.root()))
        .await
        .map_err(|e| anyhow::anyhow!("queryable: {e}"))?;
    {
        let shared = Arc::clone(&shared);
        let keys = keys.clone();
        let control_tx = control_tx.clone();
        let mode = options.mode;
        tokio::spawn(async move {
            while let Ok(query) = queryable.recv_async().await {
                answer(&query, &keys, &shared, &control_tx, mode, total_ticks, &run_answer).await;
            }
        });
    }
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Plant, "plant"))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    info!(fleet = keys.root(), robots = ids.len(), total_ticks, mode = ?options.mode, "plant up");
    let mut audits = spawn_token_audits(&session, &keys, ids.len());
    let mut audit = TokenAudit::default();

    let index_of = |id: &str| ids.iter().position(|n| n == id);
    let dt = config.dt;
    let mut conductor = Conductor::new(
        ConductorConfig {
            robots: ids.clone(),
            mode: options.mode,
            total_ticks,
            period: Duration::try_from_secs_f64(dt).context("the scenario's dt as a period")?,
            command_timeout: options.command_timeout,
            command_window: COMMAND_WINDOW,
            lockstep_timeout: options.lockstep_timeout,
            recorder_lag: RECORDER_LAG,
            expect_controllers: options.wait_for_controllers,
            expect_recorders: options.expect_recorders,
            start_timeout: options.start_timeout,
            start_paused: options.start_paused,
        },
        Instant::now(),
    );
    let mut warnings = Warnings {
        command: Throttle::new(Duration::from_secs(1)),
        ack: Throttle::new(Duration::from_secs(1)),
        presence: Throttle::new(Duration::from_secs(1)),
    };
    let mut published_epoch = None;
    // Per robot: the limited and refused counts last put in the status, and last told in an
    // event.
    let mut limited_seen = vec![(0u64, 0u64); ids.len()];
    let mut limited_reported = vec![(0u64, 0u64); ids.len()];
    let mut last_waiting_log = Instant::now();
    let mut leaving = Leaving::default();
    loop {
        // Everything that has arrived goes in before the conductor decides: a command
        // queued behind a slow put is an answer, not a timeout, and a lockstep fleet with
        // nobody to wait for still hears who joins.
        for _ in 0..MAX_INPUTS_PER_POLL {
            let taken = if let Ok(Some(sample)) = liveliness.try_recv() {
                on_liveliness(&sample, &keys, &mut conductor, &mut leaving, &shared, &mut warnings);
                true
            } else if let Ok(Some(sample)) = command_sub.try_recv() {
                on_command(&sample, &keys, &index_of, &mut conductor, &shared, &mut warnings);
                true
            } else if let Ok(Some(sample)) = acks.try_recv() {
                on_ack(&sample, &mut conductor, &shared, &mut warnings);
                true
            } else {
                false
            };
            if !taken {
                break;
            }
        }
        let now = Instant::now();
        let gone = leaving.due(now);
        if !gone.is_empty() {
            for (role, id) in &gone {
                warn!(role = role.as_str(), id, "peer gone");
                conductor.on_presence(*role, id, false);
            }
            publish_live(&conductor, &shared);
        }
        let asked_paused = lock(&shared).paused;
        conductor.set_paused(asked_paused, now);
        let action = conductor.poll(now);
        publish_events(&mut event_pub, &mut conductor, &shared, dt).await?;
        match action {
            Action::Finished => {
                lock(&shared).finished = true;
                info!(ticks = conductor.next_tick().saturating_sub(1), "run finished");
                // Give subscribers time to take the last samples before the session closes.
                tokio::time::sleep(Duration::from_millis(300)).await;
                return Ok(());
            }
            Action::StartFailed(missing) => {
                bail!(
                    "{} never came alive within {} s (--start-timeout)",
                    at_most(&missing, NAMES_SHOWN),
                    options.start_timeout.as_secs()
                );
            }
            Action::Publish(plan) => {
                let k = plan.tick;
                let sim_time = sim_time_of(k, dt);
                let mut entries = Vec::with_capacity(ids.len());
                for (i, state) in plant.states().iter().enumerate() {
                    // Every robot's sequence advances each tick, sent on its own key or not,
                    // so its numbers stay the tick's for a subscriber that comes later.
                    let seq = state_pubs[i].take_sequence();
                    let msg = v1::RobotState::from(Stamped::new(
                        Stamp::new(RobotId::new(&ids[i]), k, seq, sim_time),
                        *state,
                    ));
                    if state_pubs[i].wanted() {
                        state_pubs[i].put(&msg).await?;
                    }
                    entries.push(msg);
                }
                let seq = fleet_state_pub.take_sequence();
                fleet_state_pub.put(&flotilla_proto::convert::fleet_state(k, seq, entries)).await?;
                if let Some(mut message) = separation.observe(k, plant.states()) {
                    message.sequence = separation_pub.take_sequence();
                    message.sim_time = Some(flotilla_proto::convert::duration_to_wire(sim_time));
                    separation_pub.put(&message).await?;
                    lock(&shared).separation = separation.status();
                }
                if !plan.finished {
                    for (&i, publisher) in &mut measurement_pubs {
                        if let Some(m) = plant.measure(i, k) {
                            let seq = publisher.take_sequence();
                            let msg = v1::Measurement::from(Stamped::new(
                                Stamp::new(RobotId::new(&ids[i]), k, seq, sim_time),
                                m.measurement,
                            ));
                            publisher.put(&msg).await?;
                        }
                    }
                }
                apply_schedule(&mut schedule, k, &shared, &ids, &mut held_until);
                let epoch = {
                    let mut s = lock(&shared);
                    s.next_tick = conductor.next_tick();
                    s.finished = plan.finished;
                    s.book.epoch()
                };
                if published_epoch != Some(epoch) {
                    if published_epoch.is_some() {
                        info!(epoch, tick = k, "formation change takes effect");
                    }
                    retarget_sensors(&mut plant, &shared, &ids);
                    published_epoch = Some(epoch);
                }
                let clock = ClockTick {
                    tick: k,
                    sequence: clock_pub.take_sequence(),
                    sim_time,
                    formation_epoch: epoch,
                    mode: options.mode,
                    paused: false,
                    finished: plan.finished,
                    total_ticks,
                    run: run_index,
                    leader_absent: plan.leader_absent,
                    controllers: plan.controllers,
                };
                clock_pub.put(&v1::Clock::from(clock)).await?;
                conductor.published(Instant::now());
            }
            Action::Step(step) => {
                debug!(tick = step.tick, "step");
                let mut held = step.held.clone();
                held.resize(ids.len(), false);
                let mut s = lock(&shared);
                for (i, h) in held.iter_mut().enumerate() {
                    let scheduled = held_until[i] > step.tick;
                    if scheduled != scheduled_held[i] {
                        let (kind, detail) = if scheduled {
                            (v1::FleetEventKind::RobotStopped, "held by the scenario's schedule")
                        } else {
                            (v1::FleetEventKind::RobotResumed, "the schedule's hold is over")
                        };
                        s.event(kind, &ids[i], "", detail);
                        scheduled_held[i] = scheduled;
                    }
                    *h |= scheduled;
                }
                drop(s);
                plant.step_holding(&step.commands, &held);
                let mut s = lock(&shared);
                for d in &step.delays {
                    push_bounded(&mut s.delays_us, *d);
                }
                s.stopped_robots =
                    conductor.stopped().iter().map(|(i, why)| (ids[*i].clone(), why.clone())).collect();
                for (i, id) in ids.iter().enumerate() {
                    let counts = plant.actuator_counts(i);
                    let saturated = counts.saturated;
                    let refused = counts.refused.saturating_add(s.wire_refused[i]);
                    // Most robots are never limited: nothing to update for them.
                    if (saturated, refused) == limited_seen[i] {
                        continue;
                    }
                    limited_seen[i] = (saturated, refused);
                    s.actuators.insert(id.clone(), ActuatorStatus { saturated, refused });
                    // Tell the fleet when a robot starts being limited, then at most every
                    // thousand more limited commands.
                    let (was_saturated, was_refused) = limited_reported[i];
                    let first = (saturated > 0 && was_saturated == 0) || (refused > 0 && was_refused == 0);
                    let many = saturated.saturating_sub(was_saturated) >= 1000
                        || refused.saturating_sub(was_refused) >= 1000;
                    if first || many {
                        limited_reported[i] = (saturated, refused);
                        s.event(
                            v1::FleetEventKind::ActuatorLimited,
                            id,
                            "",
                            format!("{saturated} commands saturated, {refused} refused so far"),
                        );
                    }
                }
            }
            Action::Wait(until) => {
                // Take one input (or wake at `until`), then decide again.
                let wake = until.unwrap_or_else(|| now + Duration::from_millis(200));
                let wake = wake.min(now + Duration::from_millis(200));
                let wake = leaving.next_deadline().map_or(wake, |d| wake.min(d));
                tokio::select! {
                    sample = command_sub.recv_async() => {
                        let sample = sample.map_err(|e| anyhow::anyhow!("cmd subscriber closed: {e}"))?;
                        on_command(&sample, &keys, &index_of, &mut conductor, &shared, &mut warnings);
                    }
                    sample = acks.recv_async() => {
                        let sample = sample.map_err(|e| anyhow::anyhow!("ack subscriber closed: {e}"))?;
                        on_ack(&sample, &mut conductor, &shared, &mut warnings);
                    }
                    sample = recorder_failures.recv_async() => {
                        let sample = sample.map_err(|e| anyhow::anyhow!("recorder failure subscriber closed: {e}"))?;
                        on_recorder_failure(&sample, &keys, &mut failures_told, &shared, &mut warnings);
                    }
                    sample = liveliness.recv_async() => {
                        let sample = sample.map_err(|e| anyhow::anyhow!("liveliness subscriber closed: {e}"))?;
                        on_liveliness(&sample, &keys, &mut conductor, &mut leaving, &shared, &mut warnings);
                    }
                    Some(tokens) = audits.recv() => {
                        on_token_audit(&tokens, &keys, &mut audit, &mut conductor, &leaving, &shared, &mut warnings);
                    }
                    _ = control_rx.changed() => {}
                    () = tokio::time::sleep_until(wake.into()) => {
                        if until.is_some_and(|u| u > now + Duration::from_secs(2))
                            && last_waiting_log.elapsed() >= Duration::from_secs(5)
                        {
                            let live = lock(&shared).live.len();
                            info!(live, "waiting for the expected peers");
                            last_waiting_log = Instant::now();
                        }
                    }
                }
            }
        }
    }
}

/// Applies the scheduled changes due by tick `k` (the tick about to be published): a
/// switch becomes the book's formation from `k` (as the in-process simulation switches at
/// the start of tick `k`), a hold holds its robots from the step of `k` on.
fn apply_schedule(
    schedule: &mut VecDeque<ScheduledChange>,
    k: u64,
    shared: &Mutex<Shared>,
    ids: &[String],
    held_until: &mut [u64],
) {
    while schedule.front().is_some_and(|c| c.tick <= k) {
        let Some(change) = schedule.pop_front() else { break };
        match change.action {
            ScheduledAction::Formation { followers, assignment } => {
                let mut s = lock(shared);
                match s.book.apply_slots(&followers, assignment, k) {
                    Ok(()) => s.changed(format!("scheduled at tick {}", change.tick), k),
                    Err(e) => warn!(tick = k, error = %e, "scheduled formation change not made"),
                }
            }
            ScheduledAction::Hold { robots, ticks } => {
                for r in robots {
                    if let Some(i) = ids.iter().position(|id| *id == r.as_str()) {
                        held_until[i] = k.saturating_add(ticks);
                    }
                }
            }
        }
    }
}

/// A recorder's acknowledgement, checked, to the conductor.
fn on_ack(
    sample: &zenoh::sample::Sample,
    conductor: &mut Conductor,
    shared: &Mutex<Shared>,
    warnings: &mut Warnings,
) {
    match decode_sample::<v1::RecorderAck>(sample) {
        Ok(a) if flotilla_core::formation::is_valid_robot_id(&a.recorder_id) => {
            conductor.on_ack(&a.recorder_id, a.tick);
        }
        Ok(_) | Err(_) => {
            lock(shared).refusals.malformed += 1;
            if let Some(n) = warnings.ack.allow(Instant::now()) {
                warn!(held_back = n, "malformed recorder acknowledgement ignored");
            }
        }
    }
}

/// How often one recorder's failure is told at most.
const FAILURE_EVERY: Duration = Duration::from_secs(1);
/// How many recorders' last failures are remembered (for [`FAILURE_EVERY`]).
const FAILURES_REMEMBERED: usize = 64;

/// When each recorder's failure was last told: a recorder that says so in a loop (or a
/// peer of an insecure fleet using made-up ids) makes at most one event a second per id,
/// for a bounded number of ids.
#[derive(Debug, Default)]
struct FailuresTold {
    last: BTreeMap<String, Instant>,
}

impl FailuresTold {
    /// Whether `id`'s failure at `now` is to be told.
    fn allow(&mut self, id: &str, now: Instant) -> bool {
        if self.last.get(id).is_some_and(|t| now.saturating_duration_since(*t) < FAILURE_EVERY) {
            return false;
        }
        if self.last.len() >= FAILURES_REMEMBERED && !self.last.contains_key(id) {
            // Forget the longest-told one: a new id is never refused for want of room.
            if let Some(oldest) = self.last.iter().min_by_key(|(_, t)| **t).map(|(k, _)| k.clone()) {
                self.last.remove(&oldest);
            }
        }
        self.last.insert(id.to_owned(), now);
        true
    }
}

/// A recorder's failure, on its own key: told to the fleet as a `recorder-failed` event
/// about the recorder the key names (not whatever the message says).
fn on_recorder_failure(
    sample: &zenoh::sample::Sample,
    keys: &FleetKeys,
    told: &mut FailuresTold,
    shared: &Mutex<Shared>,
    warnings: &mut Warnings,
) {
    let id = keys.recorder_of_failure(sample.key_expr().as_str());
    let event = decode_sample::<v1::FleetEvent>(sample);
    match (id, event) {
        (Some(id), Ok(event)) if event.kind() == v1::FleetEventKind::RecorderFailed => {
            if told.allow(id, Instant::now()) {
                // Cut as the recording cuts an event's text.
                let detail = clip(&event.detail, MAX_TEXT_BYTES);
                lock(shared).event(v1::FleetEventKind::RecorderFailed, id, Role::Recorder.as_str(), detail);
            }
        }
        _ => {
            lock(shared).refusals.malformed += 1;
            if let Some(n) = warnings.ack.allow(Instant::now()) {
                warn!(key = %sample.key_expr(), held_back = n, "malformed recorder failure ignored");
            }
        }
    }
}

/// A command sample: checked (key, robot id, decoding), then given to the conductor.
fn on_command(
    sample: &zenoh::sample::Sample,
    keys: &FleetKeys,
    index_of: &impl Fn(&str) -> Option<usize>,
    conductor: &mut Conductor,
    shared: &Mutex<Shared>,
    warnings: &mut Warnings,
) {
    let now = Instant::now();
    let mut refuse = |why: String, shared: &Mutex<Shared>| {
        lock(shared).refusals.malformed += 1;
        if let Some(n) = warnings.command.allow(now) {
            warn!(key = %sample.key_expr(), held_back = n, "command ignored: {why}");
        }
    };
    let Some(robot) = keys.robot_of(sample.key_expr()) else { return };
    let Some(i) = index_of(robot) else {
        return refuse(format!("unknown robot `{robot}`"), shared);
    };
    let message = match decode_sample::<v1::VelocityCommand>(sample) {
        Ok(m) => m,
        Err(e) => return refuse(e.to_string(), shared),
    };
    if message.robot_id != robot {
        return refuse(format!("names robot `{}` but was put on `{robot}`'s key", message.robot_id), shared);
    }
    let tick = message.tick;
    let velocity = match Stamped::<Velocity>::try_from(message) {
        Ok(s) => s.value,
        Err(e) => {
            // A command the plant cannot apply (not finite, say) counts against the
            // robot; in lockstep the tick is then answered with a stop.
            if let Some(n) = lock(shared).wire_refused.get_mut(i) {
                *n = n.saturating_add(1);
            }
            if let Some(n) = warnings.command.allow(now) {
                warn!(robot, held_back = n, error = %e, "command refused: the robot brakes");
            }
            Velocity::ZERO
        }
    };
    let verdict = conductor.on_command(i, tick, velocity, now);
    let mut s = lock(shared);
    match verdict {
        CommandVerdict::Accepted(latency) => {
            // Latencies are kept for real time only (in lockstep they time the controllers).
            if let Some(l) = latency {
                if conductor.mode() == ClockMode::RealTime {
                    push_bounded(&mut s.latencies_us, l);
                }
                if let Some(window) = s.controller_latencies_us.get_mut(i) {
                    window.push_back(u64::try_from(l.as_micros()).unwrap_or(u64::MAX));
                    if window.len() > CONTROLLER_WINDOW {
                        window.pop_front();
                    }
                }
            }
            return;
        }
        CommandVerdict::Future => s.refusals.future += 1,
        CommandVerdict::Stale => s.refusals.stale += 1,
        CommandVerdict::Duplicate => s.refusals.duplicate += 1,
    }
    drop(s);
    if matches!(verdict, CommandVerdict::Future)
        && let Some(n) = warnings.command.allow(now)
    {
        warn!(
            robot,
            tick,
            next = conductor.next_tick(),
            held_back = n,
            "command for a tick not yet published ignored"
        );
    }
}

fn on_liveliness(
    sample: &zenoh::sample::Sample,
    keys: &FleetKeys,
    conductor: &mut Conductor,
    leaving: &mut Leaving,
    shared: &Mutex<Shared>,
    warnings: &mut Warnings,
) {
    let Some((role, id)) = keys.alive_of(sample.key_expr()) else { return };
    let joined = sample.kind() == SampleKind::Put;
    if !joined {
        // Told to the conductor only if it stays gone (see `Leaving`).
        if leaving.gone(role, &id, Instant::now()) {
            return;
        }
        warn!(role = role.as_str(), id, "peer gone");
    } else if leaving.back(role, &id) {
        info!(role = role.as_str(), id, "peer's token back within the grace: it never left");
        return;
    } else {
        info!(role = role.as_str(), id, "peer alive");
    }
    if !conductor.on_presence(role, &id, joined)
        && let Some(n) = warnings.presence.allow(Instant::now())
    {
        warn!(role = role.as_str(), id, held_back = n, "too many live peers: token ignored");
    }
    publish_live(conductor, shared);
}

/// Puts the conductor's live peers, as `role/id`, in the status.
fn publish_live(conductor: &Conductor, shared: &Mutex<Shared>) {
    lock(shared).live = conductor.live().iter().map(|(r, id)| format!("{}/{id}", r.as_str())).collect();
}

/// How often the plant asks the fleet which liveliness tokens exist.
const TOKEN_AUDIT_PERIOD: Duration = Duration::from_secs(5);
/// How long one such question waits for its answers.
const TOKEN_AUDIT_TIMEOUT: Duration = Duration::from_secs(1);

/// Asks for every token of the fleet every [`TOKEN_AUDIT_PERIOD`], in a task of its own,
/// and hands each answer (the tokens' keys) to the plant's loop. The task ends as soon as
/// the loop does (the receiver dropped), so its copy of the session never keeps the
/// session open after the run.
///
/// Why: the plant learns who is alive from its liveliness subscriber, and once (a soak,
/// 2026-12-23) a follower whose starved link had flapped three times never had its token
/// announced again, though it was back and its commands arrived: the plant held its robot
/// for minutes. A query is answered by the peers holding tokens, so it finds a token whose
/// announcement was lost.
fn spawn_token_audits(
    session: &Session,
    keys: &FleetKeys,
    robots: usize,
) -> tokio::sync::mpsc::Receiver<Vec<String>> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let session = session.clone();
    let key = keys.alive_all();
    let keep = robots + crate::conductor::MAX_OTHER_PEERS + 64;
    tokio::spawn(async move {
        let mut every = tokio::time::interval(TOKEN_AUDIT_PERIOD);
        every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        // The first tick is at once; the subscriber's history covers the start.
        every.tick().await;
        loop {
            let asked = tokio::select! {
                () = tx.closed() => return,
                _ = every.tick() => {
                    crate::presence::live_tokens(&session, &key, TOKEN_AUDIT_TIMEOUT, keep, |_| true)
                }
            };
            let answer = tokio::select! {
                () = tx.closed() => return,
                answer = asked => answer,
            };
            match answer {
                Ok(tokens) => {
                    if tx.send(tokens).await.is_err() {
                        return;
                    }
                }
                Err(e) => debug!(error = %e, "token audit not asked"),
            }
        }
    });
    rx
}

/// Peers whose tokens the last audit found while the plant did not count them alive.
#[derive(Debug, Default)]
struct TokenAudit {
    unannounced: std::collections::BTreeSet<(Role, String)>,
}

impl TokenAudit {
    /// The peers of `found` to count alive now: those not `known` (alive, or leaving within
    /// the grace) in this audit and in the one before. One audit is not enough: a peer that
    /// left just as the question was asked may still answer it, but not the next one, five
    /// seconds (five leases) later.
    fn missed(
        &mut self,
        found: Vec<(Role, String)>,
        known: impl Fn(&(Role, String)) -> bool,
    ) -> Vec<(Role, String)> {
        let unknown: std::collections::BTreeSet<(Role, String)> =
            found.into_iter().filter(|p| p.0 != Role::Plant && !known(p)).collect();
        let missed = unknown.intersection(&self.unannounced).cloned().collect();
        self.unannounced = unknown;
        missed
    }
}

/// Counts alive the peers an audit found twice though their tokens were never announced
/// to this plant (a `peer-joined` event each, as any join).
fn on_token_audit(
    tokens: &[String],
    keys: &FleetKeys,
    audit: &mut TokenAudit,
    conductor: &mut Conductor,
    leaving: &Leaving,
    shared: &Mutex<Shared>,
    warnings: &mut Warnings,
) {
    let found = tokens.iter().filter_map(|t| keys.alive_of_str(t)).collect();
    let missed = audit.missed(found, |p| conductor.live().contains(p) || leaving.holds(p.0, &p.1));
    if missed.is_empty() {
        return;
    }
    for (role, id) in &missed {
        if conductor.on_presence(*role, id, true) {
            warn!(role = role.as_str(), id, "peer's token found by an audit, never announced: peer alive");
        } else if let Some(n) = warnings.presence.allow(Instant::now()) {
            warn!(role = role.as_str(), id, held_back = n, "too many live peers: token ignored");
        }
    }
    publish_live(conductor, shared);
}

/// How long a liveliness token must stay gone before its peer counts as gone.
const PRESENCE_GRACE: Duration = Duration::from_millis(250);

/// Peers whose tokens went, not yet told to the conductor. Zenoh withdraws the tokens a
/// link carried when that link goes and declares them again at once over another path (a
/// peer cut off the mesh, a gossip link replaced), so a token gone and back within
/// [`PRESENCE_GRACE`] is no departure: telling it would stop a robot whose controller
/// never went. A peer really gone (its lease expired, its session closed) stays gone.
#[derive(Debug, Default)]
struct Leaving {
    since: BTreeMap<(Role, String), Instant>,
}

impl Leaving {
    /// `role/id`'s token went at `now` (a second withdrawal keeps the first time); false
    /// when too many are leaving to hold one more: then it is gone at once.
    fn gone(&mut self, role: Role, id: &str, now: Instant) -> bool {
        let key = (role, id.to_owned());
        if self.since.len() >= MAX_LEAVING && !self.since.contains_key(&key) {
            return false;
        }
        self.since.entry(key).or_insert(now);
        true
    }

    /// Whether `role/id`'s token went within the grace (not yet told gone).
    fn holds(&self, role: Role, id: &str) -> bool {
        self.since.contains_key(&(role, id.to_owned()))
    }

    /// `role/id`'s token is back; whether it was leaving (so never told gone).
    fn back(&mut self, role: Role, id: &str) -> bool {
        self.since.remove(&(role, id.to_owned())).is_some()
    }

    /// The peers whose tokens have stayed gone for the grace by `now`, taken out.
    fn due(&mut self, now: Instant) -> Vec<(Role, String)> {
        let due: Vec<(Role, String)> = self
            .since
            .iter()
            .filter(|(_, at)| now.saturating_duration_since(**at) >= PRESENCE_GRACE)
            .map(|(k, _)| k.clone())
            .collect();
        for k in &due {
            self.since.remove(k);
        }
        due
    }

    /// When the next peer becomes due, if any is leaving.
    fn next_deadline(&self) -> Option<Instant> {
        self.since.values().min().map(|at| *at + PRESENCE_GRACE)
    }
}

/// At most this many peers leaving at once are held back (a flood of made-up tokens going
/// cannot grow the map; one more is told gone at once).
const MAX_LEAVING: usize = 4096;

/// Publishes the events seen since the last call (the conductor's, then the queryables'),
/// stamped with the next tick the plant publishes and the formation epoch now in force.
async fn publish_events(
    publisher: &mut MessagePublisher<v1::FleetEvent>,
    conductor: &mut Conductor,
    shared: &Mutex<Shared>,
    dt: f64,
) -> Result<()> {
    // The conductor's events carry no epoch (it knows no formation): they get the current
    // one; the queryables' carry theirs, stamped when each change was applied.
    let k = conductor.next_tick();
    let (mut events, mut stamped) = (conductor.take_events(), Vec::new());
    let epoch = {
        let mut s = lock(shared);
        std::mem::swap(&mut stamped, &mut s.events);
        s.book.epoch()
    };
    for event in &mut events {
        event.formation_epoch = epoch;
    }
    events.append(&mut stamped);
    if events.is_empty() {
        return Ok(());
    }
    let sim_time = flotilla_proto::convert::duration_to_wire(sim_time_of(k, dt));
    for mut event in events {
        event.tick = k;
        event.sequence = publisher.take_sequence();
        event.sim_time = Some(sim_time);
        if event.is_warning() {
            warn!(tick = k, event = event.describe(), "fleet event");
        } else {
            info!(tick = k, event = event.describe(), "fleet event");
        }
        publisher.put(&event).await?;
    }
    Ok(())
}

/// EKF followers re-parented by a formation change measure their new leader.
fn retarget_sensors(plant: &mut Plant, shared: &Mutex<Shared>, ids: &[String]) {
    let s = lock(shared);
    for f in s.book.settings().followers() {
        if let (Some(i), Some(l)) = (
            ids.iter().position(|n| n == f.slot.id.as_str()),
            ids.iter().position(|n| n == f.slot.leader.as_str()),
        ) {
            plant.set_sensor_leader(i, l);
        }
    }
}

async fn reply_json(query: &Query, value: &impl Serialize) {
    match serde_json::to_vec(value) {
        Ok(bytes) => {
            if let Err(e) =
                query.reply(query.key_expr().clone(), bytes).encoding(Encoding::APPLICATION_JSON).await
            {
                warn!(error = %e, "reply failed");
            }
        }
        Err(e) => reply_error(query, &format!("internal: {e}")).await,
    }
}

async fn reply_proto<M: WireMessage>(query: &Query, message: &M) {
    let encoding = crate::wire::encoding_of::<M>();
    if let Err(e) =
        query.reply(query.key_expr().clone(), flotilla_proto::encode(message)).encoding(encoding).await
    {
        warn!(error = %e, "reply failed");
    }
}

async fn reply_error(query: &Query, message: &str) {
    debug!(key = %query.key_expr(), message, "request refused");
    if let Err(e) = query.reply_err(message.to_owned()).encoding(Encoding::TEXT_PLAIN).await {
        warn!(error = %e, "reply_err failed");
    }
}

/// Answers one query on the fleet's keys: formation, a follower's formation, control,
/// the run.
async fn answer(
    query: &Query,
    keys: &FleetKeys,
    shared: &Mutex<Shared>,
    control: &watch::Sender<u64>,
    mode: ClockMode,
    total_ticks: u64,
    run: &ZBytes,
) {
    let key = query.key_expr().as_str();
    let rest = key.strip_prefix(keys.root()).unwrap_or(key);
    // As written: Zenoh's own iterator drops empty names, and `?=;=;=` must be refused.
    let params = selector_parameters(query.parameters().as_str());
    let payload = query.payload().map(|p| p.to_bytes().into_owned());
    let encoding = query.encoding().map(ToString::to_string);
    match rest {
        "/formation" => {
            formation_query(query, None, &params, payload.as_deref(), encoding.as_deref(), shared, false)
                .await
        }
        // The same, read only: what the fleet's peers may ask (changes are the operator's
        // right, and the access control tells the two apart by key).
        "/formation/current" => {
            formation_query(query, None, &params, payload.as_deref(), encoding.as_deref(), shared, true).await
        }
        _ if rest.starts_with("/robot/") && rest.ends_with("/formation") => {
            let robot = rest.trim_start_matches("/robot/").trim_end_matches("/formation");
            formation_query(
                query,
                Some(robot),
                &params,
                payload.as_deref(),
                encoding.as_deref(),
                shared,
                false,
            )
            .await;
        }
        "/control/status" => {
            let status = {
                let s = lock(shared);
                let mut delays: Vec<u64> = s.delays_us.iter().copied().collect();
                delays.sort_unstable();
                let mut latencies: Vec<u64> = s.latencies_us.iter().copied().collect();
                latencies.sort_unstable();
                Status {
                    fleet: keys.root().trim_start_matches("flotilla/").to_owned(),
                    mode,
                    tick: s.next_tick,
                    total_ticks,
                    paused: s.paused,
                    finished: s.finished,
                    formation_epoch: s.book.epoch(),
                    alive: s.live.clone(),
                    stopped: s.stopped_robots.keys().cloned().collect(),
                    stopped_reasons: s.stopped_robots.clone(),
                    actuators: s.actuators.clone(),
                    refused: s.refusals,
                    delay_p50_us: percentile(&delays, 50.0),
                    delay_p99_us: percentile(&delays, 99.0),
                    latency_p50_us: percentile(&latencies, 50.0),
                    latency_p99_us: percentile(&latencies, 99.0),
                    slowest_controllers: slowest_controllers(&s.robot_ids, &s.controller_latencies_us),
                    separation: s.separation.clone(),
                }
            };
            reply_json(query, &status).await;
        }
        "/run" => {
            if let Some(refusal) =
                read_only_refusal("run takes", &params, query.payload().is_some_and(|p| !p.is_empty()))
            {
                return reply_error(query, &refusal).await;
            }
            if let Err(e) =
                query.reply(query.key_expr().clone(), run.clone()).encoding(Encoding::APPLICATION_JSON).await
            {
                warn!(error = %e, "reply failed");
            }
        }
        "/control/stop" | "/control/resume" => {
            let pause = rest == "/control/stop";
            if let Some(refusal) = control_refusal(&params, query.payload().is_some_and(|p| !p.is_empty())) {
                return reply_error(query, &refusal).await;
            }
            let tick = {
                let mut s = lock(shared);
                s.paused = pause;
                s.next_tick
            };
            // The loop tells the conductor, which says so in an event.
            control.send_modify(|n| *n += 1);
            info!(paused = pause, tick, "control");
            reply_json(query, &serde_json::json!({ "paused": pause, "tick": tick })).await;
        }
        // Other keys under the fleet (e.g. a `get` on robot states) are not ours to answer.
        _ if rest.starts_with("/control") => {
            reply_error(
                query,
                &format!("unknown control `{rest}`: use control/status, control/stop, control/resume"),
            )
            .await;
        }
        _ => {}
    }
}

/// Control keys take no parameters (but Zenoh's own, `_…`) and no payload.
fn control_refusal(params: &[(String, String)], payload: bool) -> Option<String> {
    read_only_refusal("control/stop and control/resume take", params, payload)
}

/// Read-only keys take no parameters (but Zenoh's own, `_…`) and no payload; `what` names
/// them with their verb (`run takes`).
fn read_only_refusal(what: &str, params: &[(String, String)], payload: bool) -> Option<String> {
    if let Some((k, _)) = params.iter().find(|(k, _)| !k.starts_with('_')) {
        let name =
            if k.is_empty() { "an empty parameter name".to_owned() } else { format!("parameter `{k}`") };
        return Some(format!("{what} no parameters: {name} refused"));
    }
    payload.then(|| format!("{what} no payload"))
}

/// How a formation change was asked for, for its event: `shape=line;spacing=0.3`, or
/// `f2: d=0.25;beta=0.7`, or `payload` when it came in the query's payload.
fn change_detail(robot: Option<&str>, params: &[(String, String)]) -> String {
    let asked: Vec<String> = params.iter().map(|(k, v)| format!("{k}={v}")).collect();
    let asked = if asked.is_empty() { "payload".to_owned() } else { asked.join(";") };
    match robot {
        Some(id) => format!("{id}: {asked}"),
        None => asked,
    }
}

async fn formation_query(
    query: &Query,
    robot: Option<&str>,
    params: &[(String, String)],
    payload: Option<&[u8]>,
    encoding: Option<&str>,
    shared: &Mutex<Shared>,
    read_only: bool,
) {
    // `epoch=N` reads a past formation exactly (followers use it); it is not a change.
    let all = params.iter().map(|(k, v)| (k.as_str(), v.as_str()));
    let ParsedRequest { request, format, epoch } =
        match parse_query(robot, all, payload.map(|p| (p, encoding))) {
            Ok(r) => r,
            Err(e) => return reply_error(query, &e.to_string()).await,
        };
    if read_only && matches!(request, Request::Change(_)) {
        return reply_error(query, "formation/current is read only: change the formation on `formation`")
            .await;
    }
    let outcome = {
        let mut s = lock(shared);
        if let Some(id) = robot
            && s.book.settings().follower(&RobotId::new(id)).is_none()
        {
            Err(format!("unknown robot `{id}`: not a follower of this fleet"))
        } else {
            match request {
                Request::Read => Ok(()),
                Request::Change(change) => {
                    let tick = s.next_tick;
                    let result = s.book.apply(&change, tick).map_err(|e| e.to_string());
                    if result.is_ok() {
                        s.changed(change_detail(robot, params), tick);
                    }
                    result
                }
            }
            .and_then(|()| {
                let proto = match epoch {
                    None => s.book.to_proto(),
                    Some(e) => {
                        s.history.iter().find(|(n, _)| *n == e).map(|(_, f)| f.clone()).ok_or_else(|| {
                            format!("formation epoch {e} is not kept (current {})", s.book.epoch())
                        })?
                    }
                };
                Ok((s.book.view(), proto))
            })
        }
    };
    let (view, proto) = match outcome {
        Ok(v) => v,
        Err(message) => return reply_error(query, &message).await,
    };
    match (robot, format) {
        (None, ReplyFormat::Json) if epoch.is_none() => reply_json(query, &view).await,
        (None, _) => reply_proto(query, &proto).await,
        (Some(id), ReplyFormat::Json) => {
            let follower = {
                let s = lock(shared);
                s.book.settings().follower(&RobotId::new(id)).map(view_of)
            };
            reply_json(query, &follower).await;
        }
        (Some(id), ReplyFormat::Protobuf) => {
            if let Some(spec) = proto.followers.iter().find(|f| f.robot_id == id) {
                reply_proto(query, spec).await;
            }
        }
    }
}

/// How many names an error message lists before it says how many more there are.
const NAMES_SHOWN: usize = 10;

/// `names` joined with commas, the first `shown` only, then how many more: a fleet of a
/// thousand followers that did not start is one line, not a page.
fn at_most(names: &[String], shown: usize) -> String {
    let listed = names.iter().take(shown).map(String::as_str).collect::<Vec<_>>().join(", ");
    match names.len().saturating_sub(shown) {
        0 => listed,
        more => format!("{listed} and {more} more"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recorder_failure_is_told_once_a_second_per_recorder_for_a_bounded_number_of_recorders() {
        let t0 = Instant::now();
        let mut told = FailuresTold::default();
        assert!(told.allow("r1", t0));
        assert!(!told.allow("r1", t0 + Duration::from_millis(999)), "twice within the second");
        assert!(told.allow("r2", t0 + Duration::from_millis(10)), "another recorder is not held back");
        assert!(told.allow("r1", t0 + Duration::from_secs(1)));
        for i in 0..1000 {
            assert!(told.allow(&format!("made-up-{i}"), t0 + Duration::from_secs(2)));
        }
        assert_eq!(told.last.len(), FAILURES_REMEMBERED);
    }

    #[test]
    fn a_failure_detail_is_clipped_at_a_character_boundary() {
        assert_eq!(clip("disk full", 1024), "disk full");
        assert_eq!(clip("ééé", 3), "é…");
        assert_eq!(clip(&"x".repeat(5000), MAX_TEXT_BYTES).len(), MAX_TEXT_BYTES + '…'.len_utf8());
    }

    #[test]
    fn a_long_list_of_names_is_cut_with_a_count() {
        let names: Vec<String> = (1..=500).map(|k| format!("follower/f{k}")).collect();
        assert_eq!(at_most(&names[..2], 10), "follower/f1, follower/f2");
        let cut = at_most(&names, 3);
        assert_eq!(cut, "follower/f1, follower/f2, follower/f3 and 497 more");
    }

    #[test]
    fn the_slowest_controllers_are_named_by_their_median() {
        let ids: Vec<String> =
            ["leader", "f1", "f2", "f3", "f4", "f5", "f6", "f7"].map(String::from).to_vec();
        let mut windows: Vec<VecDeque<u64>> = vec![VecDeque::new(); ids.len()];
        for (i, w) in windows.iter_mut().enumerate().skip(1) {
            // f1 … f7: medians 1000 · i µs, one outlier each that the median ignores.
            w.extend([1000 * i as u64, 1000 * i as u64, 1000 * i as u64, 90_000]);
        }
        windows[2].clear(); // f2 has sent nothing yet: not ranked
        let slowest = slowest_controllers(&ids, &windows);
        let names: Vec<&str> = slowest.iter().map(|c| c.robot.as_str()).collect();
        assert_eq!(names, ["f7", "f6", "f5", "f4", "f3"]);
        assert_eq!(
            slowest[0],
            ControllerLatency { robot: "f7".into(), p50_us: 7000, max_us: 90_000, commands: 4 }
        );
    }

    #[test]
    fn a_token_back_within_the_grace_never_left_and_one_gone_for_it_did() {
        let t0 = Instant::now();
        let mut leaving = Leaving::default();
        assert!(leaving.gone(Role::Follower, "f1", t0));
        assert!(leaving.gone(Role::Follower, "f2", t0));
        assert_eq!(leaving.next_deadline(), Some(t0 + PRESENCE_GRACE));
        assert!(leaving.back(Role::Follower, "f1"), "f1 was leaving");
        assert!(!leaving.back(Role::Follower, "f3"), "f3 was not");
        assert!(leaving.due(t0 + PRESENCE_GRACE / 2).is_empty());
        assert!(leaving.gone(Role::Follower, "f2", t0 + PRESENCE_GRACE / 2)); // the first time counts
        assert_eq!(leaving.due(t0 + PRESENCE_GRACE), [(Role::Follower, "f2".to_owned())]);
        assert!(leaving.due(t0 + PRESENCE_GRACE * 4).is_empty());
        assert_eq!(leaving.next_deadline(), None);
    }

    #[test]
    fn an_audit_counts_alive_a_peer_found_twice_whose_token_was_never_announced() {
        let peer = |role, id: &str| (role, id.to_owned());
        let known = [peer(Role::Leader, "leader"), peer(Role::Follower, "f1")];
        let is_known = |p: &(Role, String)| known.contains(p);
        let mut audit = TokenAudit::default();
        let found = || {
            vec![
                peer(Role::Plant, "plant"),
                peer(Role::Leader, "leader"),
                peer(Role::Follower, "f1"),
                peer(Role::Follower, "f2"),
            ]
        };
        // Once: f2 may be a peer that left as the question was asked.
        assert!(audit.missed(found(), is_known).is_empty());
        // Twice running: f2's token is there and nobody announced it. The plant's own token
        // and the peers already alive are never "missed".
        assert_eq!(audit.missed(found(), is_known), [peer(Role::Follower, "f2")]);
        // Once alive (announced or taken), it is known and not missed again.
        let now_known = |p: &(Role, String)| known.contains(p) || p.1 == "f2";
        assert!(audit.missed(found(), now_known).is_empty());
        // A peer found, then not found, then found again starts over.
        let mut audit = TokenAudit::default();
        assert!(audit.missed(found(), is_known).is_empty());
        assert!(audit.missed(vec![peer(Role::Leader, "leader")], is_known).is_empty());
        assert!(audit.missed(found(), is_known).is_empty());
        assert_eq!(audit.missed(found(), is_known), [peer(Role::Follower, "f2")]);
    }
}
