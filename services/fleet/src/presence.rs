//! One of each: a peer refuses to start when its identity is already live in the fleet
//! (a second plant, a follower id started twice, two recorders with one id), so two
//! processes never answer for one robot or one file.

use std::time::Duration;

use thiserror::Error;
use tracing::debug;
use zenoh::Session;

use crate::keys::{FleetKeys, Role};

/// The identity is already live: the second peer must not start.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error(
    "{role}/{id} is already live in fleet `{fleet}` (liveliness token {key}): refusing to start a second one"
)]
pub struct DuplicatePeer {
    /// The role.
    pub role: &'static str,
    /// The id.
    pub id: String,
    /// The fleet.
    pub fleet: String,
    /// The token found.
    pub key: String,
}

/// How long each look for an existing token waits, and how many looks: declarations of
/// the peers already there reach a new session shortly after it connects.
const LOOK_TIMEOUT: Duration = Duration::from_millis(600);
const LOOKS: u32 = 2;

/// Fails with [`DuplicatePeer`] when `alive/<role>/<id>` is already declared by another
/// peer of the fleet. Call before declaring one's own token. A plant checks for any plant
/// (`id = "*"`): one fleet has one simulator.
pub async fn refuse_duplicate(
    session: &Session,
    keys: &FleetKeys,
    role: Role,
    id: &str,
) -> anyhow::Result<()> {
    let key = keys.alive(role, id);
    for look in 0..LOOKS {
        let replies = session
            .liveliness()
            .get(&key)
            .timeout(LOOK_TIMEOUT)
            .await
            .map_err(|e| anyhow::anyhow!("liveliness query {key}: {e}"))?;
        while let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result() {
                let found = sample.key_expr().to_string();
                let found_id = keys.alive_of(sample.key_expr()).map_or_else(|| id.to_owned(), |(_, id)| id);
                return Err(DuplicatePeer {
                    role: role.as_str(),
                    id: found_id,
                    fleet: keys.root().trim_start_matches("flotilla/").to_owned(),
                    key: found,
                }
                .into());
            }
        }
        debug!(key, look, "no peer of this identity yet");
        if look + 1 < LOOKS {
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    Ok(())
}
