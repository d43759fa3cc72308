//! One of each: a peer refuses to start when its identity is already live in the fleet
//! (a second plant, a follower id started twice, two recorders with one id), so two
//! processes never answer for one robot or one file.

use std::sync::{Arc, Mutex};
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

impl Identities<'_> {
    /// The ids, owned (for a callback that outlives the borrow); `None` for any.
    fn owned(&self) -> Option<Vec<String>> {
        match self {
            Self::Any => None,
            Self::These(ids) => Some(ids.iter().map(|s| (*s).to_owned()).collect()),
        }
    }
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
        let wanted = ids.owned();
        let keys_seen = keys.clone();
        let ours = move |token: &str| {
            keys_seen.alive_of_str(token).is_some_and(|(found_role, id)| {
                found_role == role && wanted.as_ref().is_none_or(|w| w.contains(&id))
            })
        };
        let duplicate = live_tokens(session, &key, LOOK_TIMEOUT, 1, ours).await?;
        if let Some(token) = duplicate.into_iter().next() {
            let id = keys.alive_of_str(&token).map(|(_, id)| id).unwrap_or_default();
            return Err(DuplicatePeer {
                role: role.as_str(),
                id,
                fleet: keys.root().trim_start_matches("flotilla/").to_owned(),
                key: token,
            }
            .into());
        }
        debug!(key, look, "no peer of these identities yet");
        if look + 1 < LOOKS {
            tokio::time::sleep(BETWEEN_LOOKS).await;
        }
    }
    Ok(())
}

/// The liveliness tokens matching `key` that the network knows and `keep_if` accepts, at
/// most `keep` of them (the first to answer), asked once with `timeout`.
///
/// Answers are looked at in a callback as they come, never queued: a query is answered at
/// once from the tokens the session knows, and a thousand of them would fill a reply
/// channel (zenoh's default holds 256) before the first could be taken out, while zenoh
/// waited for room inside the query itself; a ring channel loses what it holds when the
/// query ends. The callback is dropped when the query ends, which ends the wait.
pub async fn live_tokens(
    session: &Session,
    key: &str,
    timeout: Duration,
    keep: usize,
    keep_if: impl Fn(&str) -> bool + Send + Sync + 'static,
) -> anyhow::Result<Vec<String>> {
    let found: Arc<Mutex<Vec<String>>> = Arc::default();
    let (done_tx, done) = tokio::sync::oneshot::channel::<()>();
    let done_tx = Mutex::new(Some(done_tx));
    let seen = Arc::clone(&found);
    session
        .liveliness()
        .get(key)
        .timeout(timeout)
        .callback(move |reply| {
            let Ok(sample) = reply.result() else { return };
            let token = sample.key_expr().as_str();
            let mut seen = seen.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            if seen.len() < keep && keep_if(token) && !seen.iter().any(|t| t == token) {
                seen.push(token.to_owned());
            }
            if seen.len() >= keep {
                // Enough: stop waiting (the query itself runs out on its own).
                done_tx.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take();
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("liveliness query {key}: {e}"))?;
    // Ends when the query does (the callback dropped), at `keep` tokens, or a little after
    // the query's own timeout.
    let _ = tokio::time::timeout(timeout + Duration::from_millis(200), done).await;
    Ok(std::mem::take(&mut *found.lock().unwrap_or_else(std::sync::PoisonError::into_inner)))
}
