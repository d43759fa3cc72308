//! The plant: the simulator peer. It owns the true state of every robot, applies the
//! commanded velocities with input noise, publishes every robot's state (and the EKF
//! followers' measurements), and keeps the clock and the formation.
//!
//! **Lockstep** (the default): the plant publishes tick `k` and advances only when every
//! live controller has answered with its command for `k`, whatever order messages arrive
//! in, so a run equals the in-process simulation bit for bit. **Real time**: the plant
//! steps on a wall-clock period and applies the latest command of each robot (zero-order
//! hold); a command older than the timeout brakes that robot to a stop.
//!
//! Presence: a controller whose liveliness token disappears is no longer waited for and
//! its robot is stopped; one that appears later joins from the next tick.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use flotilla_core::formation::{FormationLimits, RobotId};
use flotilla_core::pose::Velocity;
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{Plant, SimConfig};
use flotilla_proto::{ClockMode, ClockTick, Stamp, Stamped, WireMessage, v1};
use serde::Serialize;
use tokio::sync::watch;
use tracing::{debug, info, warn};
use zenoh::Session;
use zenoh::bytes::Encoding;
use zenoh::query::Query;
use zenoh::sample::SampleKind;

use crate::formation::{FormationBook, ReplyFormat, Request, parse_request, view_of};
use crate::keys::{FleetKeys, Role};
use crate::wire::{MessagePublisher, decode_sample};

/// How the plant runs.
#[derive(Debug, Clone)]
pub struct PlantOptions {
    /// Lockstep or real time.
    pub mode: ClockMode,
    /// Ticks to run (`None`: the scenario's duration; in real time `Some(0)` runs until
    /// stopped).
    pub ticks: Option<u64>,
    /// Start paused (`control/resume` starts it).
    pub start_paused: bool,
    /// Wait until the leader and every follower are alive before tick 0.
    pub wait_for_controllers: bool,
    /// Wait until a recorder is alive before tick 0 (so the file starts at tick 0).
    pub wait_for_recorder: bool,
    /// Real time: a command older than this brakes its robot.
    pub command_timeout: Duration,
    /// Allowed desired distances in formation changes.
    pub limits: FormationLimits,
    /// How long to wait for controllers before giving up.
    pub start_timeout: Duration,
}

impl Default for PlantOptions {
    fn default() -> Self {
        Self {
            mode: ClockMode::Lockstep,
            ticks: None,
            start_paused: false,
            wait_for_controllers: true,
            wait_for_recorder: false,
            command_timeout: Duration::from_millis(500),
            limits: FormationLimits { min_distance: 0.05, max_distance: 10.0 },
            start_timeout: Duration::from_secs(60),
        }
    }
}

/// State shared between the stepping loop and the queryables.
struct Shared {
    book: FormationBook,
    /// Past formations by epoch, so a follower can fetch exactly the one a tick names.
    history: VecDeque<(u64, v1::Formation)>,
    /// The next tick the loop will publish: a change made now applies from it.
    next_tick: u64,
    paused: bool,
    finished: bool,
    live: BTreeSet<(Role, String)>,
    /// Real time: state-published → command-applied delays, microseconds, most recent.
    delays_us: VecDeque<u64>,
    /// Real time: state-published → command-received latencies, microseconds.
    latencies_us: VecDeque<u64>,
    stopped_robots: BTreeSet<String>,
    /// Events seen since the last tick was published; the loop publishes them before the
    /// next tick's states.
    events: Vec<v1::FleetEvent>,
}

impl Shared {
    fn event(&mut self, kind: v1::FleetEventKind, subject: &str, role: &str, detail: impl Into<String>) {
        self.events.push(v1::FleetEvent::about(kind, subject, role, detail));
    }
}

/// The shared state, whoever held it last: a panic elsewhere must not stop the plant.
fn lock(shared: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    shared.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

const HISTORY: usize = 64;
const DELAY_WINDOW: usize = 100_000;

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
    /// Real time: median state-to-command delay, microseconds.
    pub delay_p50_us: Option<u64>,
    /// Real time: 99th-percentile delay, microseconds.
    pub delay_p99_us: Option<u64>,
    /// Real time: median state-published → command-received latency, microseconds (the
    /// delay less the wait for the next step).
    pub latency_p50_us: Option<u64>,
    /// Real time: 99th-percentile latency, microseconds.
    pub latency_p99_us: Option<u64>,
}

fn percentile(sorted: &[u64], p: f64) -> Option<u64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted.get(rank.min(sorted.len() - 1)).copied()
}

/// Runs the plant until the run's last tick (or forever in unbounded real time).
pub async fn run(
    session: Session,
    keys: FleetKeys,
    config: SimConfig,
    seeds: SeedTree,
    run_index: u64,
    options: PlantOptions,
) -> Result<()> {
    let ids: Vec<String> = config.formation.robots().map(ToString::to_string).collect();
    let index_of = |id: &str| ids.iter().position(|n| n == id);
    let total_ticks = options.ticks.unwrap_or(config.ticks);
    let mut plant = Plant::new(&config, &seeds, run_index).context("plant configuration")?;
    let book = FormationBook::new(&config, options.limits).map_err(anyhow::Error::msg)?;
    let shared = Arc::new(Mutex::new(Shared {
        history: VecDeque::from([(0, book.to_proto())]),
        book,
        next_tick: 0,
        paused: options.start_paused,
        finished: false,
        live: BTreeSet::new(),
        delays_us: VecDeque::new(),
        latencies_us: VecDeque::new(),
        stopped_robots: BTreeSet::new(),
        events: Vec::new(),
    }));
    let (resume_tx, mut resume_rx) = watch::channel(0u64);

    let mut state_pubs = Vec::new();
    let mut measurement_pubs = BTreeMap::new();
    for id in &ids {
        state_pubs.push(MessagePublisher::<v1::RobotState>::declare(&session, keys.state(id)).await?);
    }
    for (i, fc) in config.followers.iter().enumerate() {
        if matches!(fc.localisation, flotilla_core::sim::Localisation::Ekf(_)) {
            let id = &ids[i + 1];
            measurement_pubs.insert(
                i + 1,
                MessagePublisher::<v1::Measurement>::declare(&session, keys.measurement(id)).await?,
            );
        }
    }
    let mut clock_pub = MessagePublisher::<v1::Clock>::declare(&session, keys.clock()).await?;
    let mut event_pub = MessagePublisher::<v1::FleetEvent>::declare(&session, keys.events()).await?;
    let command_sub = session
        .declare_subscriber(keys.every_robot("cmd"))
        .await
        .map_err(|e| anyhow::anyhow!("cmd subscriber: {e}"))?;
    let acks = session
        .declare_subscriber(keys.recorder_ack())
        .await
        .map_err(|e| anyhow::anyhow!("recorder ack subscriber: {e}"))?;
    let liveliness = session
        .liveliness()
        .declare_subscriber(keys.alive_all())
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    let queryable = session
        .declare_queryable(format!("{}/**", keys.root()))
        .await
        .map_err(|e| anyhow::anyhow!("queryable: {e}"))?;
    {
        let shared = Arc::clone(&shared);
        let keys = keys.clone();
        let resume_tx = resume_tx.clone();
        let mode = options.mode;
        tokio::spawn(async move {
            while let Ok(query) = queryable.recv_async().await {
                answer(&query, &keys, &shared, &resume_tx, mode, total_ticks).await;
            }
        });
    }
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Plant, "plant"))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    info!(fleet = keys.root(), robots = ids.len(), total_ticks, mode = ?options.mode, "plant up");

    let controller_of = |role: Role, id: &str| -> Option<usize> {
        match role {
            Role::Leader if id == ids[0] => Some(0),
            Role::Follower => index_of(id).filter(|i| *i > 0),
            _ => None,
        }
    };
    let live_controllers = |shared: &Shared| -> BTreeSet<usize> {
        shared.live.iter().filter_map(|(role, id)| controller_of(*role, id)).collect()
    };
    let on_liveliness = |sample: zenoh::sample::Sample, shared: &Mutex<Shared>| {
        if let Some((role, id)) = keys.alive_of(sample.key_expr()) {
            let mut s = lock(shared);
            match sample.kind() {
                SampleKind::Put => {
                    info!(role = role.as_str(), id, "peer alive");
                    if s.live.insert((role, id.clone())) {
                        s.event(v1::FleetEventKind::PeerJoined, &id, role.as_str(), "");
                    }
                }
                SampleKind::Delete => {
                    warn!(role = role.as_str(), id, "peer gone");
                    if s.live.remove(&(role, id.clone())) {
                        s.event(v1::FleetEventKind::PeerLeft, &id, role.as_str(), "liveliness token gone");
                    }
                }
            }
        }
    };

    if options.wait_for_controllers || options.wait_for_recorder {
        let deadline = Instant::now() + options.start_timeout;
        loop {
            let (live, recorder) = {
                let s = lock(&shared);
                (live_controllers(&s), s.live.iter().any(|(r, _)| *r == Role::Recorder))
            };
            let mut missing: Vec<&str> = if options.wait_for_controllers {
                (0..ids.len()).filter(|i| !live.contains(i)).map(|i| ids[i].as_str()).collect()
            } else {
                Vec::new()
            };
            if options.wait_for_recorder && !recorder {
                missing.push("a recorder");
            }
            if missing.is_empty() {
                break;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                bail!("{} never came alive", missing.join(", "));
            }
            match tokio::time::timeout(left.min(Duration::from_secs(5)), liveliness.recv_async()).await {
                Ok(Ok(sample)) => on_liveliness(sample, &shared),
                Ok(Err(e)) => bail!("liveliness subscriber closed: {e}"),
                Err(_) => info!(missing = ?missing, "waiting for peers"),
            }
        }
        info!("every peer waited for is alive");
    }

    let dt = config.dt;
    let period = Duration::from_secs_f64(dt);
    let mut published_epoch = u64::MAX;
    let mut latest: Vec<Option<(u64, Velocity, Instant)>> = vec![None; ids.len()];
    // Real time: a robot that never had a command is standing, not stopped.
    let mut ever_commanded = vec![false; ids.len()];
    let mut publish_times: VecDeque<(u64, Instant)> = VecDeque::new();
    let mut next_deadline = Instant::now();
    let mut k: u64 = 0;
    loop {
        // Paused: wait for resume, still tracking presence.
        loop {
            let paused = lock(&shared).paused;
            if !paused {
                break;
            }
            tokio::select! {
                _ = resume_rx.changed() => {}
                sample = liveliness.recv_async() => if let Ok(sample) = sample { on_liveliness(sample, &shared) },
                // What happens while paused (the pause itself, peers coming and going) is
                // told now, not when the clock moves again.
                () = tokio::time::sleep(Duration::from_millis(200)) => {}
            }
            publish_events(&mut event_pub, &shared, k, dt).await?;
            next_deadline = Instant::now();
        }
        let finished = total_ticks > 0 && k >= total_ticks;
        let sim_time = Duration::from_secs_f64(k as f64 * dt);
        publish_events(&mut event_pub, &shared, k, dt).await?;
        // Publish tick k: states, due measurements, then the clock.
        for (i, state) in plant.states().iter().enumerate() {
            let seq = state_pubs[i].take_sequence();
            let msg = v1::RobotState::from(Stamped::new(
                Stamp::new(RobotId::new(&ids[i]), k, seq, sim_time),
                *state,
            ));
            state_pubs[i].put(&msg).await?;
        }
        if !finished {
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
        let (epoch, expected, recorders) = {
            let mut s = lock(&shared);
            s.next_tick = k + 1;
            s.finished = finished;
            let recorders: BTreeSet<String> =
                s.live.iter().filter(|(r, _)| *r == Role::Recorder).map(|(_, id)| id.clone()).collect();
            (s.book.epoch(), live_controllers(&s), recorders)
        };
        if epoch != published_epoch {
            if published_epoch != u64::MAX {
                info!(epoch, tick = k, "formation change takes effect");
            }
            retarget_sensors(&mut plant, &shared, &ids);
            published_epoch = epoch;
        }
        let clock = ClockTick {
            tick: k,
            sequence: clock_pub.take_sequence(),
            sim_time,
            formation_epoch: epoch,
            mode: options.mode,
            paused: false,
            finished,
            total_ticks,
            run: run_index,
            leader_absent: !expected.contains(&0),
            controllers: u32::try_from(expected.len()).unwrap_or(u32::MAX),
        };
        clock_pub.put(&v1::Clock::from(clock)).await?;
        publish_times.push_back((k, Instant::now()));
        while publish_times.len() > 1024 {
            publish_times.pop_front();
        }
        if finished {
            info!(ticks = k, "run finished");
            // Give subscribers time to take the last samples before the session closes.
            tokio::time::sleep(Duration::from_millis(300)).await;
            return Ok(());
        }

        let mut commands = vec![Velocity::ZERO; ids.len()];
        match options.mode {
            ClockMode::Lockstep => {
                let mut expected = expected;
                let mut got: BTreeMap<usize, Velocity> = BTreeMap::new();
                let mut last_report = Instant::now();
                while !expected.iter().all(|i| got.contains_key(i)) {
                    tokio::select! {
                        sample = next_sample(&command_sub) => {
                            let sample = sample?;
                            if let Some((i, tick, v)) = decode_command(&sample, &keys, &index_of) && tick == k {
                                got.insert(i, v);
                            }
                        }
                        sample = liveliness.recv_async() => {
                            if let Ok(sample) = sample {
                                on_liveliness(sample, &shared);
                                // A controller that left is no longer waited for; one
                                // that joined is waited for from the next tick.
                                let live = live_controllers(&lock(&shared));
                                expected.retain(|i| live.contains(i));
                            }
                        }
                        () = tokio::time::sleep(Duration::from_secs(2)) => {
                            if last_report.elapsed() >= Duration::from_secs(2) {
                                let missing: Vec<&str> = expected.iter().filter(|i| !got.contains_key(i)).map(|i| ids[*i].as_str()).collect();
                                warn!(tick = k, ?missing, "waiting for commands");
                                last_report = Instant::now();
                            }
                        }
                    }
                }
                for (i, v) in got {
                    commands[i] = v;
                }
                // Lossless recording: the plant does not run ahead of a live recorder.
                let mut recorders = recorders;
                let mut acked: BTreeSet<String> = BTreeSet::new();
                while !recorders.iter().all(|r| acked.contains(r)) {
                    tokio::select! {
                        sample = next_sample(&acks) => {
                            let sample = sample?;
                            match decode_sample::<v1::RecorderAck>(&sample) {
                                Ok(a) if a.tick == k => { acked.insert(a.recorder_id); }
                                Ok(_) => {}
                                Err(e) => warn!(error = %e, "malformed recorder ack ignored"),
                            }
                        }
                        sample = liveliness.recv_async() => {
                            if let Ok(sample) = sample {
                                on_liveliness(sample, &shared);
                                let s = lock(&shared);
                                recorders.retain(|r| s.live.contains(&(Role::Recorder, r.clone())));
                            }
                        }
                        () = tokio::time::sleep(Duration::from_secs(2)) => {
                            let missing: Vec<&String> = recorders.iter().filter(|r| !acked.contains(*r)).collect();
                            warn!(tick = k, ?missing, "waiting for recorder");
                        }
                    }
                }
                let stopped: BTreeMap<String, String> = (0..ids.len())
                    .filter(|i| !expected.contains(i))
                    .map(|i| (ids[i].clone(), "controller not alive".to_owned()))
                    .collect();
                set_stopped(&mut lock(&shared), stopped);
            }
            ClockMode::RealTime => {
                next_deadline += period;
                // Take commands until the step is due.
                loop {
                    let now = Instant::now();
                    if now >= next_deadline {
                        break;
                    }
                    tokio::select! {
                        sample = next_sample(&command_sub) => {
                            let sample = sample?;
                            if let Some((i, tick, v)) = decode_command(&sample, &keys, &index_of)
                                && latest[i].is_none_or(|(t, _, _)| tick >= t)
                            {
                                let now = Instant::now();
                                latest[i] = Some((tick, v, now));
                                if let Some((_, published)) = publish_times.iter().find(|(t, _)| *t == tick) {
                                    let mut s = lock(&shared);
                                    s.latencies_us.push_back(u64::try_from(now.duration_since(*published).as_micros()).unwrap_or(u64::MAX));
                                    if s.latencies_us.len() > DELAY_WINDOW {
                                        s.latencies_us.pop_front();
                                    }
                                }
                            }
                        }
                        sample = liveliness.recv_async() => if let Ok(sample) = sample { on_liveliness(sample, &shared) },
                        () = tokio::time::sleep_until(next_deadline.into()) => {}
                    }
                }
                let now = Instant::now();
                let live = live_controllers(&lock(&shared));
                let mut stopped = BTreeMap::new();
                for (i, slot) in latest.iter().enumerate() {
                    match slot {
                        Some((tick, v, at))
                            if live.contains(&i) && now.duration_since(*at) <= options.command_timeout =>
                        {
                            commands[i] = *v;
                            ever_commanded[i] = true;
                            if let Some((_, published)) = publish_times.iter().find(|(t, _)| t == tick) {
                                let mut s = lock(&shared);
                                s.delays_us.push_back(
                                    u64::try_from(now.duration_since(*published).as_micros())
                                        .unwrap_or(u64::MAX),
                                );
                                if s.delays_us.len() > DELAY_WINDOW {
                                    s.delays_us.pop_front();
                                }
                            }
                        }
                        _ if !ever_commanded[i] => {}
                        Some((_, _, at)) if live.contains(&i) => {
                            let age = now.duration_since(*at).as_millis();
                            stopped.insert(
                                ids[i].clone(),
                                format!("command timeout (last command {age} ms old)"),
                            );
                        }
                        _ => {
                            stopped.insert(ids[i].clone(), "controller not alive".to_owned());
                        }
                    }
                }
                set_stopped(&mut lock(&shared), stopped);
            }
        }
        debug!(tick = k, "step");
        // Robots the plant stops are held still, not left to drift with input noise.
        let held: Vec<bool> = {
            let s = lock(&shared);
            ids.iter().map(|id| s.stopped_robots.contains(id)).collect()
        };
        plant.step_holding(&commands, &held);
        k += 1;
    }
}

/// Publishes the events seen since the last call, stamped with tick `k` (the next tick
/// the plant publishes) and the formation epoch now in force.
async fn publish_events(
    publisher: &mut MessagePublisher<v1::FleetEvent>,
    shared: &Mutex<Shared>,
    k: u64,
    dt: f64,
) -> Result<()> {
    let (events, epoch) = {
        let mut s = lock(shared);
        (std::mem::take(&mut s.events), s.book.epoch())
    };
    let sim_time = flotilla_proto::convert::duration_to_wire(Duration::from_secs_f64(k as f64 * dt));
    for mut event in events {
        event.tick = k;
        event.sequence = publisher.take_sequence();
        event.sim_time = Some(sim_time);
        event.formation_epoch = epoch;
        info!(tick = k, event = event.describe(), "fleet event");
        publisher.put(&event).await?;
    }
    Ok(())
}

/// Records which robots the plant now holds still (with why), as events when that changes.
fn set_stopped(s: &mut Shared, stopped: BTreeMap<String, String>) {
    let before = std::mem::take(&mut s.stopped_robots);
    for (id, reason) in &stopped {
        if !before.contains(id) {
            warn!(robot = id.as_str(), reason = reason.as_str(), "robot stopped");
            s.event(v1::FleetEventKind::RobotStopped, id, "", reason.clone());
        }
    }
    for id in before.iter().filter(|id| !stopped.contains_key(*id)) {
        info!(robot = id.as_str(), "robot moves again");
        s.event(v1::FleetEventKind::RobotResumed, id, "", "");
    }
    s.stopped_robots = stopped.into_keys().collect();
}

async fn next_sample(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) -> Result<zenoh::sample::Sample> {
    sub.recv_async().await.map_err(|e| anyhow::anyhow!("subscriber closed: {e}"))
}

fn decode_command(
    sample: &zenoh::sample::Sample,
    keys: &FleetKeys,
    index_of: &impl Fn(&str) -> Option<usize>,
) -> Option<(usize, u64, Velocity)> {
    let robot = keys.robot_of(sample.key_expr())?;
    let Some(i) = index_of(robot) else {
        warn!(robot, "command for an unknown robot ignored");
        return None;
    };
    match decode_sample::<v1::VelocityCommand>(sample).map_err(|e| e.to_string()).and_then(|m| {
        let tick = m.tick;
        Stamped::<Velocity>::try_from(m).map(|s| (tick, s.value)).map_err(|e| e.to_string())
    }) {
        Ok((tick, v)) if v.is_finite() => Some((i, tick, v)),
        Ok(_) => {
            warn!(robot, "non-finite command ignored");
            None
        }
        Err(e) => {
            warn!(robot, error = %e, "malformed command ignored");
            None
        }
    }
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

/// Answers one query on the fleet's keys: formation, a follower's formation, control.
async fn answer(
    query: &Query,
    keys: &FleetKeys,
    shared: &Mutex<Shared>,
    resume: &watch::Sender<u64>,
    mode: ClockMode,
    total_ticks: u64,
) {
    let key = query.key_expr().as_str();
    let rest = key.strip_prefix(keys.root()).unwrap_or(key);
    let params: Vec<(String, String)> =
        query.parameters().iter().map(|(k, v)| (k.to_owned(), v.to_owned())).collect();
    let payload = query.payload().map(|p| p.to_bytes().into_owned());
    let encoding = query.encoding().map(ToString::to_string);
    match rest {
        "/formation" => {
            formation_query(query, None, &params, payload.as_deref(), encoding.as_deref(), shared).await
        }
        _ if rest.starts_with("/robot/") && rest.ends_with("/formation") => {
            let robot = rest.trim_start_matches("/robot/").trim_end_matches("/formation");
            formation_query(query, Some(robot), &params, payload.as_deref(), encoding.as_deref(), shared)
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
                    alive: s.live.iter().map(|(r, id)| format!("{}/{id}", r.as_str())).collect(),
                    stopped: s.stopped_robots.iter().cloned().collect(),
                    delay_p50_us: percentile(&delays, 50.0),
                    delay_p99_us: percentile(&delays, 99.0),
                    latency_p50_us: percentile(&latencies, 50.0),
                    latency_p99_us: percentile(&latencies, 99.0),
                }
            };
            reply_json(query, &status).await;
        }
        "/control/stop" | "/control/resume" => {
            let pause = rest == "/control/stop";
            let tick = {
                let mut s = lock(shared);
                if s.paused != pause {
                    let kind = if pause {
                        v1::FleetEventKind::ClockPaused
                    } else {
                        v1::FleetEventKind::ClockResumed
                    };
                    s.event(kind, "", "", "");
                }
                s.paused = pause;
                s.next_tick
            };
            if !pause {
                resume.send_modify(|n| *n += 1);
            }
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
) {
    // `epoch=N` reads a past formation exactly (followers use it); it is not a change.
    let epoch: Option<u64> = params.iter().find(|(k, _)| k == "epoch").and_then(|(_, v)| v.parse().ok());
    let rest = params.iter().filter(|(k, _)| k != "epoch").map(|(k, v)| (k.as_str(), v.as_str()));
    let (request, format) = match parse_request(robot, rest, payload.map(|p| (p, encoding))) {
        Ok(r) => r,
        Err(e) => return reply_error(query, &e.to_string()).await,
    };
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
                    if epoch.is_some() {
                        Err("`epoch` reads a past formation; it cannot be combined with a change".to_owned())
                    } else {
                        let tick = s.next_tick;
                        let result = s.book.apply(&change, tick).map_err(|e| e.to_string());
                        if result.is_ok() {
                            let detail = change_detail(robot, params);
                            s.event(v1::FleetEventKind::FormationChanged, "", "", detail);
                            let entry = (s.book.epoch(), s.book.to_proto());
                            s.history.push_back(entry);
                            while s.history.len() > HISTORY {
                                s.history.pop_front();
                            }
                            info!(epoch = s.book.epoch(), tick, "formation changed");
                        }
                        result
                    }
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
