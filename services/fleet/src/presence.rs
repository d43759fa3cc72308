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

/// How long each look for an existing token may wait, how many looks, and the pause
/// between them: declarations of the peers already there reach a new session shortly
/// after it connects (a liveliness query is answered from what the session knows, at once).
const LOOK_TIMEOUT: Duration = Duration::from_millis(600);
const LOOKS: u32 = 2;
const BETWEEN_LOOKS: Duration = Duration::from_millis(200);

/// Which identities of a role to look for.
#[derive(Debug, Clone, Copy)]
pub enum Identities<'a> {
    /// Any peer of the role (one fleet has one plant).
    Any,
    /// These ids.
    These(&'a [&'a str]),
}

/// Fails with [`DuplicatePeer`] when one of `ids` of `role` is already declared live by
/// another peer of the fleet. Call before declaring one's own tokens. One query covers
/// every id, so a process hosting a thousand followers looks once.
pub async fn refuse_duplicate(
    session: &Session,
    keys: &FleetKeys,
    role: Role,
    ids: Identities<'_>,
) -> anyhow::Result<()> {
    let key = keys.alive(role, "*");
    for look in 0..LOOKS {
        let replies = session
            .liveliness()
            .get(&key)
            .timeout(LOOK_TIMEOUT)
            .await
            .map_err(|e| anyhow::anyhow!("liveliness query {key}: {e}"))?;
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else { continue };
            let Some((found_role, id)) = keys.alive_of(sample.key_expr()) else { continue };
            let ours = match ids {
                Identities::Any => true,
                Identities::These(wanted) => wanted.contains(&id.as_str()),
            };
            if found_role == role && ours {
                return Err(DuplicatePeer {
                    role: role.as_str(),
                    id,
                    fleet: keys.root().trim_start_matches("flotilla/").to_owned(),
                    key: sample.key_expr().to_string(),
                }
                .into());
            }
        }
        debug!(key, look, "no peer of these identities yet");
        if look + 1 < LOOKS {
            tokio::time::sleep(BETWEEN_LOOKS).await;
        }
    }
    Ok(())
}
