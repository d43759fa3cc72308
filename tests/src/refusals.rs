//! What the refusal tests of a secured fleet (`tests/fleet_security.rs` on loopback, the
//! compose test in containers) ask and read: one-shot queries whose *absence* of a reply is
//! the refusal (zenoh answers a denied query with nothing), and the plant's status, whose
//! counters show whether a forged message got in.

use std::path::Path;
use std::time::Duration;

use flotilla_fleet::FleetKeys;
use flotilla_fleet::wire::MessagePublisher;
use flotilla_proto::{Stamp, Stamped, v1};

/// One `get` (2 s): the first reply's payload as text (an error reply prefixed `ERR: `),
/// or `None` when nothing answered.
///
/// # Panics
/// When the query cannot be sent at all.
pub async fn ask(session: &zenoh::Session, selector: &str) -> Option<String> {
    let replies = session.get(selector).timeout(Duration::from_secs(2)).await.unwrap();
    let reply = replies.recv_async().await.ok()?;
    Some(match reply.result() {
        Ok(s) => s.payload().try_to_string().unwrap().into_owned(),
        Err(e) => format!("ERR: {}", e.payload().try_to_string().unwrap()),
    })
}

/// The plant's status (`control/status`) as a session with the right reads it, retried
/// while the session learns the queryable.
///
/// # Panics
/// When no status comes within 30 s (a plant of a thousand robots, built in debug on a
/// loaded machine, has been seen to take more than 5 s to declare its queryables).
pub async fn status(session: &zenoh::Session, fleet: &str) -> serde_json::Value {
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while std::time::Instant::now() < deadline {
        if let Some(text) = ask(session, &format!("flotilla/{fleet}/control/status")).await {
            return serde_json::from_str(&text).unwrap();
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("no status from fleet {fleet} within 30 s");
}

/// The live peers a status lists (`role/id`).
#[must_use]
pub fn alive(status: &serde_json::Value) -> Vec<String> {
    status["alive"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_owned()).collect()
}

/// Every command the plant has refused, of every kind: a forged command that reached it
/// would be counted here.
#[must_use]
pub fn refused_commands(status: &serde_json::Value) -> u64 {
    ["future", "stale", "duplicate", "malformed"].iter().map(|k| status["refused"][k].as_u64().unwrap()).sum()
}

/// Publishes a command for `robot` on tick 0 (long past: a plant that let it in counts it
/// stale, so it is seen without moving any robot).
///
/// # Panics
/// When the put fails.
pub async fn stale_command(publisher: &mut MessagePublisher<v1::VelocityCommand>, robot: &str) {
    let stamp = Stamp::new(robot.into(), 0, publisher.take_sequence(), Duration::ZERO);
    let cmd = v1::VelocityCommand::from(Stamped::new(stamp, flotilla_core::pose::Velocity::new(0.1, 0.0)));
    publisher.put(&cmd).await.unwrap();
}

/// A clock far ahead of any run: a follower that received it would refuse it and say so,
/// and a recording holding it would show a tick no run reaches.
pub const FORGED_TICK: u64 = 10_000_000;

/// A plain-TCP client on the address of the fleet's secure `endpoint`, and the operator's certificate of
/// another CA (`other_pki`, made for the same fleet name): each either gets no session or
/// one that reaches nothing. Returns the refusals tried (2).
///
/// # Panics
/// When either reaches the plant's status.
pub async fn strangers_reach_nothing(
    fleet: &str,
    endpoint: &str,
    mode: flotilla_fleet::args::ZenohMode,
    other_pki: &Path,
) -> usize {
    let operator = flotilla_fleet::security::Identity::operator();
    let status_key = format!("flotilla/{fleet}/control/status");
    let address = endpoint.split_once('/').map_or(endpoint, |(_, address)| address);
    let plain = crate::fleet::common_args(fleet, &format!("tcp/{address}"), mode, None);
    if let Ok(plain) = plain.open(&operator).await {
        assert_eq!(ask(&plain, &status_key).await, None, "a plain-TCP client got in");
    }
    let stranger = crate::fleet::common_args(fleet, endpoint, mode, Some(other_pki));
    if let Ok(stranger) = stranger.open(&operator).await {
        assert_eq!(ask(&stranger, &status_key).await, None, "a certificate of another CA got in");
    }
    2
}

/// What a follower's certificate may not do, tried with `follower` (a session as follower
/// `f1`): set the formation and stop the clock (each asserted unanswered), then f2's
/// command, a clock at [`FORGED_TICK`] and the liveliness token `token`, 20 times each,
/// left for the caller to check by their effect. Returns the token (drop it once checked)
/// and the refusals tried (5).
///
/// # Panics
/// When the formation or the clock query is answered, or a declaration fails.
pub async fn overstep_as_follower(
    follower: &zenoh::Session,
    keys: &FleetKeys,
    token: String,
) -> (zenoh::liveliness::LivelinessToken, usize) {
    let set = format!("{}?shape=line;spacing=0.3", keys.formation());
    assert_eq!(ask(follower, &set).await, None, "a follower set the formation");
    let stop = format!("{}/control/stop", keys.root());
    assert_eq!(ask(follower, &stop).await, None, "a follower stopped the clock");
    let mut forged =
        MessagePublisher::<v1::VelocityCommand>::declare(follower, keys.cmd("f2")).await.unwrap();
    let clock = MessagePublisher::<v1::Clock>::declare(follower, keys.clock()).await.unwrap();
    let far = v1::Clock { tick: FORGED_TICK, ..Default::default() };
    let token = follower.liveliness().declare_token(token).await.unwrap();
    for _ in 0..20 {
        stale_command(&mut forged, "f2").await;
        clock.put(&far).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    (token, 5)
}
