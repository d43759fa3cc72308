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

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use flotilla_core::ekf::StampedMeasurement;
use flotilla_core::formation::RobotId;
use flotilla_core::pose::Velocity;
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FollowerController, Localisation, Method, RobotState, SimConfig};
use flotilla_proto::{ClockMode, ClockTick, FormationSettings, Stamp, Stamped, TrackingError, decode, v1};
use tracing::{info, warn};
use zenoh::Session;

use crate::keys::{FleetKeys, Role};
use crate::wire::{MessagePublisher, decode_sample};

/// How the follower process runs.
#[derive(Debug, Clone)]
pub struct FollowerOptions {
    /// The followers this process hosts (ids from the scenario's formation).
    pub ids: Vec<String>,
    /// Ticks over which a follower brakes to a stop once the fleet leader is gone.
    pub brake_ticks: u64,
}

struct Hosted {
    id: String,
    leader: String,
    method: Method,
    /// Measurement period for EKF followers.
    ekf_period: Option<u64>,
    config: flotilla_core::sim::FollowerConfig,
    slot: flotilla_core::formation::FollowerSlot,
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

/// Fetches the formation of `epoch` from the plant (retrying while its queryable is not
/// yet reachable).
async fn fetch_formation(session: &Session, keys: &FleetKeys, epoch: u64) -> Result<FormationSettings> {
    let selector = format!("{}?format=protobuf;epoch={epoch}", keys.formation());
    let mut last_error = String::from("no reply");
    for attempt in 0..50 {
        let replies = session
            .get(&selector)
            .timeout(Duration::from_secs(2))
            .await
            .map_err(|e| anyhow::anyhow!("get {selector}: {e}"))?;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => {
                    let formation = decode::<v1::Formation>(&sample.payload().to_bytes())?;
                    return Ok(FormationSettings::try_from(formation)?);
                }
                Err(e) => {
                    last_error = e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default()
                }
            }
        }
        // Zero replies: the plant's queryable has not reached us yet (NOTES: the first
        // `get` after start can miss it); wait and ask again.
        tokio::time::sleep(Duration::from_millis(20 * (attempt + 1).min(10))).await;
    }
    bail!("cannot fetch formation {selector}: {last_error}")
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
    let states =
        session.declare_subscriber(keys.every_robot("state")).await.map_err(|e| anyhow::anyhow!("{e}"))?;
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

    let mut leader_was_absent = false;
    let mut state_buf: BTreeMap<u64, BTreeMap<String, RobotState>> = BTreeMap::new();
    let mut meas_buf: BTreeMap<u64, BTreeMap<String, StampedMeasurement>> = BTreeMap::new();
    let mut clocks: BTreeMap<u64, ClockTick> = BTreeMap::new();
    loop {
        tokio::select! {
            sample = recv(&states, "state") => {
                let sample = sample?;
                match decode_sample::<v1::RobotState>(&sample).map_err(anyhow::Error::from)
                    .and_then(|m| Ok(Stamped::<RobotState>::try_from(m)?)) {
                    Ok(s) => { state_buf.entry(s.stamp.tick).or_default().insert(s.stamp.robot_id.to_string(), s.value); }
                    Err(e) => warn!(error = %e, "malformed state ignored"),
                }
            }
            sample = recv(&measurements, "measurement") => {
                let sample = sample?;
                match decode_sample::<v1::Measurement>(&sample).map_err(anyhow::Error::from)
                    .and_then(|m| Ok(Stamped::<flotilla_core::sensor::Measurement>::try_from(m)?)) {
                    Ok(m) => { meas_buf.entry(m.stamp.tick).or_default().insert(m.stamp.robot_id.to_string(), StampedMeasurement::from(&m)); }
                    Err(e) => warn!(error = %e, "malformed measurement ignored"),
                }
            }
            sample = recv(&clock, "clock") => {
                let sample = sample?;
                match decode_sample::<v1::Clock>(&sample).map_err(anyhow::Error::from).and_then(|c| Ok(ClockTick::try_from(c)?)) {
                    Ok(c) => { clocks.insert(c.tick, c); }
                    Err(e) => warn!(error = %e, "malformed clock ignored"),
                }
            }
        }
        // Compute every tick whose inputs are complete, oldest first.
        while let Some((&k, &tick)) = clocks.iter().next() {
            if tick.mode == ClockMode::RealTime && clocks.len() > 1 {
                // Real time: a newer tick has started; this one is history.
                clocks.remove(&k);
                continue;
            }
            if tick.finished {
                info!(tick = k, "run finished");
                return Ok(());
            }
            let ready = state_buf
                .get(&k)
                .is_some_and(|s| hosted.iter().all(|h| s.contains_key(&h.id) && s.contains_key(&h.leader)))
                && hosted.iter().all(|h| {
                    h.ekf_period.is_none_or(|p| {
                        !k.is_multiple_of(p) || meas_buf.get(&k).is_some_and(|m| m.contains_key(&h.id))
                    })
                });
            if !ready {
                break;
            }
            if epoch != Some(tick.formation_epoch) {
                let formation = fetch_formation(&session, &keys, tick.formation_epoch).await?;
                for h in &mut hosted {
                    if let Some(f) = formation.follower(&RobotId::new(&h.id)) {
                        h.leader = f.slot.leader.to_string();
                        h.slot = f.slot.clone();
                        if let Some(c) = &mut h.controller {
                            c.set_geometry(f.slot.distance, f.slot.bearing);
                            c.set_tracking(f.tracking);
                        }
                        h.config.tracking = f.tracking;
                    }
                }
                if epoch.is_some() {
                    info!(epoch = tick.formation_epoch, tick = k, "formation changed");
                }
                epoch = Some(tick.formation_epoch);
                // The leader of a follower may have changed: re-check readiness.
                continue;
            }
            if tick.leader_absent != leader_was_absent {
                if tick.leader_absent {
                    warn!(tick = k, "fleet leader gone: braking")
                } else {
                    info!(tick = k, "fleet leader back")
                }
                leader_was_absent = tick.leader_absent;
            }
            let tick_states = state_buf.remove(&k).unwrap_or_default();
            let mut tick_meas = meas_buf.remove(&k).unwrap_or_default();
            for h in &mut hosted {
                let (Some(own), Some(leader)) = (tick_states.get(&h.id), tick_states.get(&h.leader)) else {
                    continue;
                };
                let controller = h.controller.get_or_insert_with(|| {
                    FollowerController::new(
                        &h.slot,
                        &h.config,
                        &own.pose,
                        config.integrator,
                        config.dt,
                        &seeds,
                        run_index,
                    )
                });
                let sample =
                    controller.on_tick(k, leader, own, own.pose.theta.sin_cos(), tick_meas.remove(&h.id));
                let command = if !tick.leader_absent {
                    h.braking = None;
                    sample.command
                } else {
                    let n = h.braking.get_or_insert(0);
                    *n += 1;
                    let scale = 1.0 - (*n as f64 / options.brake_ticks.max(1) as f64).min(1.0);
                    Velocity::new(h.last_command.v * scale, h.last_command.omega * scale)
                };
                if h.braking.is_none() {
                    h.last_command = command;
                }
                let stamp = |seq| Stamp::new(RobotId::new(&h.id), k, seq, tick.sim_time);
                let seq = h.cmd.take_sequence();
                h.cmd.put(&v1::VelocityCommand::from(Stamped::new(stamp(seq), command))).await?;
                let error = TrackingError::new(RobotId::new(&h.leader), sample.waypoint, &own.pose, h.method);
                let seq = h.error.take_sequence();
                h.error.put(&v1::TrackingErrorSample::from(Stamped::new(stamp(seq), error))).await?;
                if let Some(estimate) = sample.estimate {
                    let seq = h.estimate.take_sequence();
                    h.estimate.put(&v1::Estimate::from(Stamped::new(stamp(seq), estimate))).await?;
                }
            }
            clocks.remove(&k);
            // Anything older than a computed tick can no longer be used.
            state_buf = state_buf.split_off(&(k + 1));
            meas_buf = meas_buf.split_off(&(k + 1));
        }
    }
}
