//! A controller that zenoh has left alone is given a new session.
//!
//! Zenoh dials a peer's `--connect` endpoint again when a link it opened *through that
//! endpoint* closes. A link that came about otherwise is not redialled when it closes: the
//! plant dialling the follower's listener, or the follower dialling the plant's address
//! learnt by gossip. The soak found a follower cut off that way for good (2026-12-24, seed
//! 16, fault 11). A 128 kbit/s limit starved its links until all of them closed. When the
//! limit was lifted, no link was opened again for 90 s, until the soak killed the follower.
//! See `Orchestrator::closed_session` in zenoh 1.10's `net/runtime/orchestrator.rs`, which
//! keeps only the endpoints a link was opened through.
//!
//! [`run_reconnecting`] therefore watches the session. After it has had a peer, a session
//! with no link to any peer or router for [`ISOLATION_TIMEOUT`] is closed, and the role
//! runs again on a fresh one. A new session dials every `--connect` endpoint, as a process
//! just started does: the controller is back as after a restart, without one.

use std::future::Future;
use std::time::{Duration, Instant};

use anyhow::Result;
use zenoh::Session;

/// How long a session that had peers may have none before it is replaced. Far above the
/// lease (a second), so that only a link nobody redials is waited out; below the soak's
/// 90 s to recover.
pub const ISOLATION_TIMEOUT: Duration = Duration::from_secs(10);

/// How long closing a lone session may take before the new one opens anyway.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(5);

/// How often the session's links are counted.
const POLL: Duration = Duration::from_secs(1);

/// Runs `role` on a session opened from `config`. For a peer (`mode` of
/// [`crate::args::ZenohMode::Peer`]), when that session has been alone for
/// [`ISOLATION_TIMEOUT`], `role` is dropped, the session closed, and `role` called again
/// on a new session. A client is left to zenoh, which redials every endpoint of a client
/// whatever closed. Returns what `role` returns.
pub async fn run_reconnecting<F, Fut>(
    config: zenoh::Config,
    mode: crate::args::ZenohMode,
    mut role: F,
) -> Result<()>
where
    F: FnMut(Session) -> Fut,
    Fut: Future<Output = Result<()>>,
{
    let mut sessions = 0u64;
    loop {
        let session = crate::args::open(config.clone()).await?;
        sessions += 1;
        if mode == crate::args::ZenohMode::Client {
            return role(session).await;
        }
        tokio::select! {
            result = role(session.clone()) => return result,
            alone = alone_for(&session, ISOLATION_TIMEOUT) => {
                tracing::warn!(
                    alone_s = alone.as_secs(),
                    sessions,
                    "no link to any peer: zenoh will not dial again; opening a new session"
                );
                // Bounded: a close that waits on a link which will never answer must not
                // keep the controller from its new session.
                match tokio::time::timeout(CLOSE_TIMEOUT, session.close()).await {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => tracing::debug!(error = %e, "closing the lone session"),
                    Err(_) => tracing::debug!("the lone session did not close within {CLOSE_TIMEOUT:?}"),
                }
            }
        }
    }
}

/// Resolves once `session`, after having had at least one peer or router, has had none for
/// `timeout`, with how long that was.
async fn alone_for(session: &Session, timeout: Duration) -> Duration {
    let mut watch = Isolation::new(timeout);
    loop {
        tokio::time::sleep(POLL).await;
        let info = session.info();
        let links = info.peers_zid().await.count() + info.routers_zid().await.count();
        if let Some(alone) = watch.observe(links, Instant::now()) {
            return alone;
        }
    }
}

/// Whether a session has been alone long enough to replace, from its link counts.
#[derive(Debug)]
struct Isolation {
    timeout: Duration,
    had_links: bool,
    alone_since: Option<Instant>,
}

impl Isolation {
    fn new(timeout: Duration) -> Self {
        Self { timeout, had_links: false, alone_since: None }
    }

    /// `links` counted at `now`: how long the session has been alone, once that reaches
    /// the timeout. A session that never had a link is left to zenoh's own dialling (a
    /// controller started before the plant).
    fn observe(&mut self, links: usize, now: Instant) -> Option<Duration> {
        if links > 0 {
            self.had_links = true;
            self.alone_since = None;
            return None;
        }
        if !self.had_links {
            return None;
        }
        let since = *self.alone_since.get_or_insert(now);
        let alone = now.saturating_duration_since(since);
        (alone >= self.timeout).then_some(alone)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_session_that_had_links_and_lost_them_all_for_the_timeout_is_alone() {
        let t0 = Instant::now();
        let s = Duration::from_secs;
        let mut watch = Isolation::new(s(10));
        // Never connected: zenoh's own dialling of --connect goes on, whatever the wait.
        assert_eq!(watch.observe(0, t0), None);
        assert_eq!(watch.observe(0, t0 + s(60)), None);
        // Connected, then alone: counted from the first lone reading.
        assert_eq!(watch.observe(3, t0 + s(61)), None);
        assert_eq!(watch.observe(0, t0 + s(62)), None);
        assert_eq!(watch.observe(0, t0 + s(71)), None);
        // A link back in between starts the count over.
        assert_eq!(watch.observe(1, t0 + s(71)), None);
        assert_eq!(watch.observe(0, t0 + s(72)), None);
        assert_eq!(watch.observe(0, t0 + s(81)), None);
        assert_eq!(watch.observe(0, t0 + s(82)), Some(s(10)));
    }
}
