//! The leader: drives the fleet leader. On each tick of the plant's clock it commands the
//! scenario's motion (the paper's `v = 0.3 m/s` with a smooth `ω`); or follows a path of
//! waypoints from a file (pure pursuit on its own state, stopping at the end); or, in
//! teleop mode, the latest velocity an operator put on `robot/<leader>/teleop` (JSON
//! `{"v": …, "omega": …}` or a `flotilla.v1.Velocity2D`). A `get` on that key with the
//! velocity as payload is answered: taken in teleop mode, refused in the others, so an
//! operator learns at once that a profile leader ignores them.

use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use flotilla_core::formation::RobotId;
use flotilla_core::path::PathFollower;
use flotilla_core::pose::Velocity;
use flotilla_core::sim::{LeaderMotion, RobotState};
use flotilla_proto::{ClockTick, Stamp, Stamped, decode, v1};
use serde::Deserialize;
use tracing::{info, warn};
use zenoh::Session;

use crate::keys::{FleetKeys, Role};
use crate::tick::{ClockDeadMan, ClockRules, Throttle, TickAssembly, millis};
use crate::wire::{Delivery, MessagePublisher, decode_sample};

/// Where the leader's commands come from.
#[derive(Debug, Clone, PartialEq)]
pub enum LeaderSource {
    /// The scenario's motion profile at `t = k dt`.
    Profile(LeaderMotion),
    /// The latest velocity put on `robot/<leader>/teleop` (zero until one arrives).
    Teleop,
    /// Pure pursuit along waypoints, on the leader's own state.
    Path(PathFollower),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TeleopJson {
    v: f64,
    omega: f64,
}

/// The largest teleop payload read: a velocity is a few dozen bytes.
const TELEOP_MAX_BYTES: usize = 4096;

fn parse_teleop(bytes: &[u8]) -> Result<Velocity> {
    if bytes.len() > TELEOP_MAX_BYTES {
        bail!("{} bytes; a teleop command is at most {TELEOP_MAX_BYTES}", bytes.len());
    }
    let v = if bytes.first() == Some(&b'{') {
        let t: TeleopJson = serde_json::from_slice(bytes)?;
        Velocity::new(t.v, t.omega)
    } else {
        Velocity::try_from(decode::<v1::Velocity2D>(bytes)?)?
    };
    if !v.is_finite() {
        bail!("velocity must be finite");
    }
    Ok(v)
}

impl LeaderSource {
    /// The `--source` name of this source.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            LeaderSource::Profile(_) => "profile",
            LeaderSource::Teleop => "teleop",
            LeaderSource::Path(_) => "path",
        }
    }
}

/// The answer to a teleop `get`: the velocity taken, or why not.
fn teleop_answer(source: &LeaderSource, leader_id: &str, payload: Option<&[u8]>) -> Result<Velocity, String> {
    if !matches!(source, LeaderSource::Teleop) {
        return Err(format!(
            "leader `{leader_id}` runs with --source {} and ignores teleop: start it with --source teleop",
            source.name()
        ));
    }
    let bytes =
        payload.ok_or_else(|| "give the velocity as the payload: {\"v\": …, \"omega\": …}".to_owned())?;
    parse_teleop(bytes).map_err(|e| format!("malformed teleop command: {e:#}"))
}

/// Runs the leader until the plant's clock says the run is finished.
pub async fn run(
    session: Session,
    keys: FleetKeys,
    leader_id: &str,
    dt: f64,
    run_index: Option<u64>,
    mut source: LeaderSource,
    clock_timeout: Duration,
) -> Result<()> {
    let clock = session
        .declare_subscriber(keys.clock())
        .await
        .map_err(|e| anyhow::anyhow!("clock subscriber: {e}"))?;
    let teleop_key = format!("{}/robot/{leader_id}/teleop", keys.root());
    let teleop = session
        .declare_subscriber(&teleop_key)
        .await
        .map_err(|e| anyhow::anyhow!("teleop subscriber: {e}"))?;
    let teleop_queries =
        session.declare_queryable(&teleop_key).await.map_err(|e| anyhow::anyhow!("teleop queryable: {e}"))?;
    let own_state = session
        .declare_subscriber(keys.state(leader_id))
        .await
        .map_err(|e| anyhow::anyhow!("state subscriber: {e}"))?;
    let mut cmd = MessagePublisher::<v1::VelocityCommand>::declare(&session, keys.cmd(leader_id)).await?;
    // One tick's input: the leader's own state (path mode steers by it).
    let mut ticks: TickAssembly<Option<RobotState>> = TickAssembly::new(ClockRules::default(), run_index);
    let mut refused_log = Throttle::new(Duration::from_secs(1));
    crate::presence::refuse_duplicate(
        &session,
        &keys,
        Role::Leader,
        crate::presence::Identities::These(&[leader_id]),
    )
    .await?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Leader, leader_id))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness token: {e}"))?;
    info!(leader = leader_id, "leader up");
    let mut manual = Velocity::ZERO;
    let mut dead_man = ClockDeadMan::new(clock_timeout);
    loop {
        tokio::select! {
            sample = clock.recv_async() => {
                let sample = sample.map_err(|e| anyhow::anyhow!("clock closed: {e}"))?;
                let decoded = decode_sample::<v1::Clock>(&sample).map_err(anyhow::Error::from).and_then(|c| Ok(ClockTick::try_from(c)?));
                let heard = decoded.as_ref().ok().map(|c| (c.mode, c.finished));
                let now = Instant::now();
                let verdict = ticks.take_clock(decoded, &mut refused_log, now);
                if let Some((mode, outage)) = dead_man.judge(heard, verdict.as_ref(), now) {
                    if let Some(silent) = outage {
                        info!(silent_ms = millis(silent), "the plant's clock is back: driving again");
                    }
                    // The clock's mode says how samples meet a slow link (wire::Delivery).
                    cmd.set_delivery(&session, Delivery::of(mode)).await?;
                }
            }
            () = crate::tick::until(dead_man.deadline()) => {
                if let Some(silent) = dead_man.poll(Instant::now()) {
                    // An operator's last velocity must not drive the robot again when the
                    // link returns: teleop starts again from a stop, at the next command.
                    warn!(
                        silent_ms = millis(silent),
                        outages = dead_man.trips(),
                        "no clock from the plant: cut off from the robot, braking to a stop until it returns"
                    );
                    manual = Velocity::ZERO;
                }
            }
            sample = own_state.recv_async() => {
                let sample = sample.map_err(|e| anyhow::anyhow!("state closed: {e}"))?;
                match decode_sample::<v1::RobotState>(&sample).map_err(anyhow::Error::from).and_then(|m| Ok(Stamped::<RobotState>::try_from(m)?)) {
                    Ok(s) if s.stamp.robot_id.as_str() == leader_id => {
                        ticks.witness(s.stamp.tick);
                        if let Some(slot) = ticks.input(s.stamp.tick, Instant::now()) {
                            *slot = Some(s.value);
                        }
                    }
                    Ok(s) => if let Some(n) = refused_log.allow(Instant::now()) {
                        warn!(named = s.stamp.robot_id.as_str(), held_back = n, "state naming another robot ignored");
                    },
                    Err(e) => if let Some(n) = refused_log.allow(Instant::now()) {
                        warn!(error = %e, held_back = n, "malformed state ignored");
                    },
                }
            }
            sample = teleop.recv_async() => {
                let sample = sample.map_err(|e| anyhow::anyhow!("teleop closed: {e}"))?;
                match parse_teleop(&sample.payload().to_bytes()) {
                    Ok(v) if matches!(source, LeaderSource::Teleop) => { info!(v = v.v, omega = v.omega, "teleop"); manual = v; }
                    Ok(_) => if let Some(n) = refused_log.allow(Instant::now()) {
                        warn!(source = source.name(), held_back = n, "teleop command ignored: this leader does not run with --source teleop");
                    },
                    Err(e) => if let Some(n) = refused_log.allow(Instant::now()) {
                        warn!(error = %e, held_back = n, "malformed teleop command ignored");
                    },
                }
            }
            query = teleop_queries.recv_async() => {
                let query = query.map_err(|e| anyhow::anyhow!("teleop queryable closed: {e}"))?;
                let payload = query.payload().map(|p| p.to_bytes().into_owned());
                let replied = match teleop_answer(&source, leader_id, payload.as_deref()) {
                    Ok(v) => {
                        info!(v = v.v, omega = v.omega, "teleop");
                        manual = v;
                        let answer = serde_json::json!({ "v": v.v, "omega": v.omega }).to_string();
                        query.reply(query.key_expr().clone(), answer).encoding(zenoh::bytes::Encoding::APPLICATION_JSON).await
                    }
                    Err(refusal) => query.reply_err(refusal).encoding(zenoh::bytes::Encoding::TEXT_PLAIN).await,
                };
                if let Err(e) = replied {
                    warn!(error = %e, "teleop reply failed");
                }
            }
        }
        // Answer every tick whose inputs are here, oldest first (path mode needs the
        // leader's own state of the tick too).
        while let Some(tick) = ticks.pending() {
            let k = tick.tick;
            if tick.finished {
                info!(tick = k, "run finished");
                return Ok(());
            }
            let velocity = match &mut source {
                LeaderSource::Profile(motion) => motion.command_at(k as f64 * dt),
                LeaderSource::Teleop => manual,
                LeaderSource::Path(path) => match ticks.inputs(k).copied().flatten() {
                    Some(state) => path.command(&state.pose),
                    None => break,
                },
            };
            ticks.complete(k);
            let seq = cmd.take_sequence();
            let msg = v1::VelocityCommand::from(Stamped::new(
                Stamp::new(RobotId::new(leader_id), k, seq, tick.sim_time),
                velocity,
            ));
            cmd.put(&msg).await?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_teleop_leader_takes_teleop_queries() {
        let json = br#"{"v": 0.2, "omega": 0.0}"#.as_slice();
        assert_eq!(teleop_answer(&LeaderSource::Teleop, "leader", Some(json)), Ok(Velocity::new(0.2, 0.0)));
        let profile = LeaderSource::Profile(flotilla_core::sim::LeaderMotion {
            speed: 0.3,
            omega: flotilla_core::sim::OmegaProfile::Constant { omega: 0.0 },
        });
        let refusal = teleop_answer(&profile, "leader", Some(json)).unwrap_err();
        assert!(refusal.contains("--source profile") && refusal.contains("--source teleop"), "{refusal}");
        assert!(teleop_answer(&LeaderSource::Teleop, "leader", None).unwrap_err().contains("payload"));
        assert!(
            teleop_answer(&LeaderSource::Teleop, "leader", Some(b"{")).unwrap_err().contains("malformed")
        );
    }

    #[test]
    fn teleop_takes_json_or_protobuf_and_refuses_the_rest() {
        assert_eq!(parse_teleop(br#"{"v": 0.2, "omega": -0.1}"#).unwrap(), Velocity::new(0.2, -0.1));
        let proto = flotilla_proto::encode(&v1::Velocity2D { v: 0.1, omega: 0.0 });
        assert_eq!(parse_teleop(&proto).unwrap(), Velocity::new(0.1, 0.0));
        for bad in
            [&br#"{"v": 1e999, "omega": 0}"#[..], br#"{"v": 0.1}"#, br#"{"v": 0, "omega": 0, "x": 1}"#, b"{"]
        {
            assert!(parse_teleop(bad).is_err(), "{}", String::from_utf8_lossy(bad));
        }
        let nan = flotilla_proto::encode(&v1::Velocity2D { v: f64::NAN, omega: 0.0 });
        assert!(parse_teleop(&nan).is_err());
        let mut huge = br#"{"v": 0.1, "omega": 0.0"#.to_vec();
        huge.resize(TELEOP_MAX_BYTES, b' ');
        huge.push(b'}');
        assert!(parse_teleop(&huge).unwrap_err().to_string().contains("at most 4096"));
    }

    #[test]
    fn teleop_survives_arbitrary_bytes() {
        // Seeded bytes, a few thousand cases: no panic, and whatever parses is finite.
        let mut rng = flotilla_testkit::FuzzRng::new(2010);
        for _ in 0..5000 {
            let mut bytes = rng.bytes(48);
            if rng.chance(3) {
                bytes.insert(0, b'{');
            }
            if let Ok(v) = parse_teleop(&bytes) {
                assert!(v.is_finite());
            }
        }
    }
}
