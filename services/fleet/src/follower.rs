//! The follower: one or many follower robots' controllers in one process. Each reads its
//! leader's state and its own from the plant, computes its waypoint and command with the
//! core's [`FollowerController`] (stable tracking or EKF, by configuration), and publishes
//! its command, a tracking-error sample and (EKF) its estimate every tick. Hosting many
//! followers in one process changes nothing on the wire.
//!
//! A tick is computed once the plant's clock for it has arrived with every state (and
//! measurement) it needs, whatever order they came in. When the clock's formation epoch
//! changes, the follower fetches exactly that formation from the plant before computing.
//! When the plant's clock says the fleet leader's controller is absent (its liveliness
//! token is gone), the followers brake to a stop over the configured time and hold until it
//! returns. The plant decides this once per tick, so every follower brakes on the same tick.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use flotilla_core::ekf::StampedMeasurement;
use flotilla_core::formation::RobotId;
use flotilla_core::pose::Velocity;
use flotilla_core::rng::SeedTree;
use flotilla_core::safety::{FilterOutcome, Neighbour};
use flotilla_core::sim::{
    FollowerController, Guard, Localisation, Method, Observed, RobotState, SimConfig, gather_neighbours,
};
use flotilla_core::transition::SlotTransition;
use flotilla_proto::{ClockTick, FormationSettings, Stamp, Stamped, TrackingError, decode, v1};
use tracing::{info, warn};
use zenoh::Session;

use crate::keys::{FleetKeys, Role};
use crate::tick::{ClockDeadMan, ClockRules, Throttle, TickAssembly, millis};
use crate::wire::{Delivery, MessagePublisher, decode_sample};

/// How the follower process runs.
#[derive(Debug, Clone)]
pub struct FollowerOptions {
    /// The followers this process hosts (ids from the scenario's formation).
    pub ids: Vec<String>,
    /// Ticks over which a follower brakes to a stop once the fleet leader is gone.
    pub brake_ticks: u64,
    /// Where the robots' states are read.
    pub state_feed: StateFeed,
    /// Real time: how long without the plant's clock before the controllers count
    /// themselves cut off ([`ClockDeadMan`]).
    pub clock_timeout: Duration,
}

/// Where a follower process reads the robots' states from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum StateFeed {
    /// The plant's one `states` message per tick (every robot's state).
    #[default]
    Fleet,
    /// Each robot's own `robot/<id>/state` (a thousand messages a tick for a thousand
    /// robots; kept to measure the difference, and for a plant of an older build).
    PerRobot,
}

struct Hosted {
    id: String,
    leader: String,
    method: Method,
    /// Measurement period for EKF followers.
    ekf_period: Option<u64>,
    config: flotilla_core::sim::FollowerConfig,
    slot: flotilla_core::formation::FollowerSlot,
    /// The slot's move after the last planned switch (given to a controller made later).
    transition: Option<SlotTransition>,
    controller: Option<FollowerController>,
    cmd: MessagePublisher<v1::VelocityCommand>,
    error: MessagePublisher<v1::TrackingErrorSample>,
    estimate: MessagePublisher<v1::Estimate>,
    /// Ticks since the fleet leader was lost, while it is.
    braking: Option<u64>,
    last_command: Velocity,
}

type Subscriber = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

async fn recv(sub: &Subscriber, what: &str) -> Result<zenoh::sample::Sample> {
    sub.recv_async().await.map_err(|e| anyhow::anyhow!("{what} subscriber closed: {e}"))
}

/// Fetches the formation of `epoch` from the plant, retrying while its queryable is not
/// yet reachable, for at most [`FETCH_DEADLINE`].
async fn fetch_formation(
    session: &Session,
    keys: &FleetKeys,
    epoch: u64,
) -> Result<(FormationSettings, BTreeMap<RobotId, SlotTransition>)> {
    let selector = format!("{}?format=protobuf;epoch={epoch}", keys.formation_current());
    let mut last_error = String::from("no reply");
    let deadline = Instant::now() + FETCH_DEADLINE;
    let mut attempt: u64 = 0;
    while Instant::now() < deadline {
        let replies = session
            .get(&selector)
            .timeout(Duration::from_secs(2))
            .await
            .map_err(|e| anyhow::anyhow!("get {selector}: {e}"))?;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => {
                    let formation = decode::<v1::Formation>(&sample.payload().to_bytes())?;
                    let transitions = flotilla_proto::convert::formation_transitions(&formation)?;
                    return Ok((FormationSettings::try_from(formation)?, transitions));
                }
                Err(e) => {
                    last_error = e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default();
                }
            }
        }
        // Zero replies: the plant's queryable has not reached us yet (NOTES: the first
        // `get` after start can miss it); wait and ask again.
        attempt += 1;
        tokio::time::sleep(Duration::from_millis(20 * attempt.min(10))).await;
    }
    bail!("cannot fetch formation {selector}: {last_error}")
}

/// How long one formation fetch may take before the tick goes on with the formation held.
const FETCH_DEADLINE: Duration = Duration::from_secs(5);

/// One tick's inputs: every robot's state and the measurements, by robot id.
#[derive(Default)]
struct FollowerInputs {
    states: BTreeMap<String, RobotState>,
    measurements: BTreeMap<String, StampedMeasurement>,
}

/// One robot's state from its own key, checked: decodable, valid, of a robot of the fleet
/// named by its key.
fn robot_state(
    sample: &zenoh::sample::Sample,
    keys: &FleetKeys,
    robots: &BTreeSet<String>,
) -> Result<Stamped<RobotState>, String> {
    let m = decode_sample::<v1::RobotState>(sample).map_err(|e| e.to_string())?;
    let s = Stamped::<RobotState>::try_from(m).map_err(|e| e.to_string())?;
    fleet_robot(keys.robot_of(sample.key_expr()), s.stamp.robot_id.as_str(), robots)?;
    Ok(s)
}

/// Every robot's state from the plant's `states` message, checked as a whole: decodable,
/// every entry valid and of the message's tick, each robot once and of the fleet.
fn fleet_states(
    sample: &zenoh::sample::Sample,
    robots: &BTreeSet<String>,
) -> Result<Vec<Stamped<RobotState>>, String> {
    let m = decode_sample::<v1::FleetState>(sample).map_err(|e| e.to_string())?;
    let states = flotilla_proto::convert::fleet_state_entries(m).map_err(|e| e.to_string())?;
    if let Some(stranger) = states.iter().find(|s| !robots.contains(s.stamp.robot_id.as_str())) {
        return Err(format!("robot `{}` is not in the fleet", stranger.stamp.robot_id));
    }
    Ok(states)
}

/// A robot id from a `robot/<id>/…` key, if the message names the same robot and it is
/// one of the fleet's.
fn fleet_robot<'a>(
    key_robot: Option<&'a str>,
    named: &str,
    robots: &BTreeSet<String>,
) -> Result<&'a str, String> {
    let Some(robot) = key_robot else { return Err("not a robot key".into()) };
    if robot != named {
        return Err(format!("names robot `{named}` but was put on `{robot}`'s key"));
    }
    if !robots.contains(robot) {
        return Err(format!("`{robot}` is not a robot of this fleet"));
    }
    Ok(robot)
}

/// Runs the hosted followers until the plant's clock says the run is finished.
pub async fn run(
    session: Session,
    keys: FleetKeys,
    config: SimConfig,
    seeds: SeedTree,
    run_index: u64,
    options: FollowerOptions,
) -> Result<()> {
    let mut hosted = Vec::new();
    for id in &options.ids {
        let position = config
            .formation
            .followers()
            .iter()
            .position(|s| s.id.as_str() == id)
            .with_context(|| format!("`{id}` is not a follower of the scenario's formation"))?;
        let slot = config.formation.followers()[position].clone();
        let fc = config.followers[position];
        let (method, ekf_period) = match fc.localisation {
            Localisation::TruePose => (Method::StableTracking, None),
            Localisation::Ekf(e) => (Method::Ekf, Some(e.period_ticks)),
        };
        hosted.push(Hosted {
            id: id.clone(),
            leader: slot.leader.to_string(),
            method,
            ekf_period,
            config: fc,
            slot,
            transition: None,
            controller: None,
            cmd: MessagePublisher::declare(&session, keys.cmd(id)).await?,
            error: MessagePublisher::declare(&session, keys.error(id)).await?,
            estimate: MessagePublisher::declare(&session, keys.estimate(id)).await?,
            braking: None,
            last_command: Velocity::ZERO,
        });
    }
    if hosted.is_empty() {
        bail!("no follower to host: give --id");
    }
    if let Some(twice) = options.ids.iter().enumerate().find(|(i, id)| options.ids[..*i].contains(id)) {
        bail!("`{}` is given twice in --id: one process hosts each follower once", twice.1);
    }
    let ids: Vec<&str> = hosted.iter().map(|h| h.id.as_str()).collect();
    crate::presence::refuse_duplicate(
        &session,
        &keys,
        Role::Follower,
        crate::presence::Identities::These(&ids),
    )
    .await?;
    // Every robot's state and measurement key, declared: see `wire::declare_route`.
    let robot_ids = config.formation.robots().map(|r| r.as_str());
    let _routes =
        crate::wire::declare_robot_routes(&session, &keys, robot_ids, &["state", "measurement"]).await?;
    let state_key = match options.state_feed {
        StateFeed::Fleet => keys.states(),
        StateFeed::PerRobot => keys.every_robot("state"),
    };
    let states = session.declare_subscriber(state_key).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let measurements = session
        .declare_subscriber(keys.every_robot("measurement"))
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let clock = session.declare_subscriber(keys.clock()).await.map_err(|e| anyhow::anyhow!("{e}"))?;

    // The formation epoch this process holds: fetched on the first tick (a follower may
    // join a running fleet after changes) and whenever the clock names a new one.
    let mut epoch = None;
    let mut tokens = Vec::new();
    for h in &hosted {
        tokens.push(
            session
                .liveliness()
                .declare_token(keys.alive(Role::Follower, &h.id))
                .await
                .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?,
        );
    }
    info!(followers = ?options.ids, "followers up");

    // A set: every entry of every tick's states message is looked up in it.
    let robots: BTreeSet<String> = config.formation.robots().map(ToString::to_string).collect();
    let mut leader_was_absent = false;
    // The safety filter every hosted follower's command passes (one is enough: it keeps
    // only scratch space between calls), and the robot order its neighbours come in: the
    // fleet's, as in the in-process simulation.
    let mut safety = config.safety.filter_for(&config.actuator).context("the scenario's [safety]")?;
    let robot_order: Vec<String> = config.formation.robots().map(ToString::to_string).collect();
    let mut neighbours: Vec<Neighbour> = Vec::with_capacity(robot_order.len());
    let mut ticks: TickAssembly<FollowerInputs> = TickAssembly::new(ClockRules::default(), Some(run_index));
    let mut refused_log = Throttle::new(Duration::from_secs(1));
    // A formation that could not be fetched is asked for again at most this often.
    let mut fetch_failed: Option<(u64, Instant)> = None;
    let mut dead_man = ClockDeadMan::new(options.clock_timeout);
    loop {
        tokio::select! {
            sample = recv(&states, "state") => {
                let sample = sample?;
                let checked = match options.state_feed {
                    StateFeed::Fleet => fleet_states(&sample, &robots),
                    StateFeed::PerRobot => robot_state(&sample, &keys, &robots).map(|s| vec![s]),
                };
                match checked {
                    Ok(states) => {
                        let now = Instant::now();
                        for s in states {
                            ticks.witness(s.stamp.tick);
                            if let Some(inputs) = ticks.input(s.stamp.tick, now) {
                                inputs.states.insert(s.stamp.robot_id.to_string(), s.value);
                            }
                        }
                    }
                    Err(e) => if let Some(n) = refused_log.allow(Instant::now()) {
                        warn!(key = %sample.key_expr(), error = %e, held_back = n, "state ignored");
                    },
                }
            }
            sample = recv(&measurements, "measurement") => {
                let sample = sample?;
                let checked = decode_sample::<v1::Measurement>(&sample).map_err(|e| e.to_string())
                    .and_then(|m| Stamped::<flotilla_core::sensor::Measurement>::try_from(m).map_err(|e| e.to_string()))
                    .and_then(|m| {
                        fleet_robot(keys.robot_of(sample.key_expr()), m.stamp.robot_id.as_str(), &robots)?;
                        Ok(m)
                    });
                match checked {
                    Ok(m) => {
                        if let Some(inputs) = ticks.input(m.stamp.tick, Instant::now()) {
                            inputs.measurements.insert(m.stamp.robot_id.to_string(), StampedMeasurement::from(&m));
                        }
                    }
                    Err(e) => if let Some(n) = refused_log.allow(Instant::now()) {
                        warn!(key = %sample.key_expr(), error = %e, held_back = n, "measurement ignored");
                    },
                }
            }
            sample = recv(&clock, "clock") => {
                let sample = sample?;
                let decoded = decode_sample::<v1::Clock>(&sample).map_err(anyhow::Error::from).and_then(|c| Ok(ClockTick::try_from(c)?));
                let heard = decoded.as_ref().ok().map(|c| (c.mode, c.finished));
                let now = Instant::now();
                let verdict = ticks.take_clock(decoded, &mut refused_log, now);
                if let Some((mode, outage)) = dead_man.judge(heard, verdict.as_ref(), now) {
                    if let Some(silent) = outage {
                        info!(silent_ms = millis(silent), followers = ?options.ids, "the plant's clock is back: controlling again");
                    }
                    // The clock's mode says how samples meet a slow link (wire::Delivery).
                    let delivery = Delivery::of(mode);
                    for h in &mut hosted {
                        h.cmd.set_delivery(&session, delivery).await?;
                        h.error.set_delivery(&session, delivery).await?;
                        h.estimate.set_delivery(&session, delivery).await?;
                    }
                }
            }
            () = crate::tick::until(dead_man.deadline()) => {
                if let Some(silent) = dead_man.poll(Instant::now()) {
                    // The plant (the robots' side) holds every robot whose commands stop; a
                    // controller cut off from it has nothing to act on and must not resume
                    // from a command it gave before the silence.
                    warn!(
                        silent_ms = millis(silent),
                        outages = dead_man.trips(),
                        followers = ?options.ids,
                        "no clock from the plant: cut off from the robots, braking to a stop until it returns"
                    );
                    for h in &mut hosted {
                        h.braking = None;
                        h.last_command = Velocity::ZERO;
                    }
                }
            }
        }
        // Compute every tick whose inputs are complete, oldest first.
        while let Some(tick) = ticks.pending() {
            let k = tick.tick;
            if tick.finished {
                info!(tick = k, "run finished");
                return Ok(());
            }
            let wanted_epoch = tick.formation_epoch;
            let retry_due = fetch_failed
                .is_none_or(|(e, at)| e != wanted_epoch || at.elapsed() >= Duration::from_secs(1));
            if epoch != Some(wanted_epoch) && retry_due {
                match fetch_formation(&session, &keys, wanted_epoch).await {
                    Ok((formation, transitions)) => {
                        for h in &mut hosted {
                            let id = RobotId::new(&h.id);
                            if let Some(f) = formation.follower(&id) {
                                h.leader = f.slot.leader.to_string();
                                h.slot = f.slot.clone();
                                h.transition = transitions.get(&id).copied();
                                if let Some(c) = &mut h.controller {
                                    c.set_geometry(f.slot.distance, f.slot.bearing);
                                    c.set_transition(h.transition);
                                    c.set_tracking(f.tracking);
                                }
                                h.config.tracking = f.tracking;
                            }
                        }
                        if epoch.is_some() {
                            info!(epoch = wanted_epoch, tick = k, "formation changed");
                        }
                        epoch = Some(wanted_epoch);
                        fetch_failed = None;
                    }
                    Err(e) => {
                        // Go on with the formation held; ask again later.
                        warn!(epoch = wanted_epoch, tick = k, error = %e, "formation not fetched: keeping the one held");
                        fetch_failed = Some((wanted_epoch, Instant::now()));
                        if epoch.is_none() {
                            epoch = Some(u64::MAX);
                        }
                    }
                }
            }
            let ready = ticks.inputs(k).is_some_and(|inputs| {
                // The safety filter looks at every robot.
                (safety.is_none() || inputs.states.len() == robot_order.len())
                    && hosted
                        .iter()
                        .all(|h| inputs.states.contains_key(&h.id) && inputs.states.contains_key(&h.leader))
                    && hosted.iter().all(|h| {
                        h.ekf_period
                            .is_none_or(|p| !k.is_multiple_of(p) || inputs.measurements.contains_key(&h.id))
                    })
            });
            if !ready {
                break;
            }
            if tick.leader_absent != leader_was_absent {
                if tick.leader_absent {
                    warn!(tick = k, "fleet leader gone: braking")
                } else {
                    info!(tick = k, "fleet leader back")
                }
                leader_was_absent = tick.leader_absent;
            }
            let FollowerInputs { states: tick_states, measurements: mut tick_meas } = ticks.complete(k);
            for h in &mut hosted {
                let (Some(own), Some(leader)) = (tick_states.get(&h.id), tick_states.get(&h.leader)) else {
                    continue;
                };
                let controller = h.controller.get_or_insert_with(|| {
                    let mut c = FollowerController::new(
                        &h.slot,
                        &h.config,
                        &own.pose,
                        config.integrator,
                        config.dt,
                        &seeds,
                        run_index,
                    );
                    c.set_transition(h.transition);
                    c
                });
                let guard = match &mut safety {
                    None => None,
                    Some((filter, apply)) => {
                        let others =
                            robot_order.iter().filter(|r| **r != h.id).filter_map(|r| tick_states.get(r));
                        gather_neighbours(others, &mut neighbours);
                        Some(Guard { filter, apply: *apply, neighbours: &neighbours })
                    }
                };
                let sample = controller.on_tick(
                    k,
                    Observed::new(leader),
                    Observed::new(own),
                    tick_meas.remove(&h.id),
                    guard,
                );
                let command = if !tick.leader_absent {
                    h.braking = None;
                    sample.command
                } else {
                    let n = h.braking.get_or_insert(0);
                    *n = n.saturating_add(1);
                    let scale = 1.0 - (*n as f64 / options.brake_ticks.max(1) as f64).min(1.0);
                    Velocity::new(h.last_command.v * scale, h.last_command.omega * scale)
                };
                if h.braking.is_none() {
                    h.last_command = command;
                }
                let stamp = |seq| Stamp::new(RobotId::new(&h.id), k, seq, tick.sim_time);
                let seq = h.cmd.take_sequence();
                let mut message = v1::VelocityCommand::from(Stamped::new(stamp(seq), command));
                if let Some(outcome) = sample.safety {
                    message.set_safety(flotilla_proto::convert::safety_action(outcome));
                    if outcome != FilterOutcome::Unchanged {
                        message.nominal = Some(sample.nominal.into());
                    }
                }
                h.cmd.put(&message).await?;
                let error = TrackingError::new(RobotId::new(&h.leader), sample.waypoint, &own.pose, h.method);
                let seq = h.error.take_sequence();
                h.error.put(&v1::TrackingErrorSample::from(Stamped::new(stamp(seq), error))).await?;
                if let Some(estimate) = sample.estimate {
                    let seq = h.estimate.take_sequence();
                    h.estimate.put(&v1::Estimate::from(Stamped::new(stamp(seq), estimate))).await?;
                }
            }
        }
    }
}
