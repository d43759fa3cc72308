//! `flotilla router --id HOST`: a Zenoh router (the `zenoh` crate in router mode) that links
//! the peers of one host to the routers of the other hosts. Each host's peers connect to
//! their own router and meet each other through it; the routers connect to each other and
//! carry only what a peer across the link has subscribed to. Why not `zenohd`: this binary
//! is already in the fleet's image, takes the fleet's flags (`--pki`, `--connect`,
//! `--listen`, `--lease-ms`), its certificate and the fleet's access-control policy like
//! every other peer, and declares a liveliness token, so `flotilla status` and the
//! containers' healthchecks see it.
//!
//! Security: in a secured fleet the router holds identity `router/<host>` of the fleet's PKI
//! (`flotilla pki init --router a,b,c`), and enforces the policy on every link, as a peer
//! does: a follower behind it may send only its own robot's keys. The other hosts' peers
//! see the router as the sender of everything it forwards, so it holds every right of the
//! fleet (README: "Several hosts").

use std::collections::BTreeSet;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use flotilla_fleet::CommonArgs;
use flotilla_fleet::keys::Role;
use flotilla_fleet::presence::{Identities, refuse_duplicate};
use flotilla_fleet::security::Identity;
use tracing::{info, warn};
use zenoh::config::ZenohId;

use crate::up::Signals;

/// How often the router looks at its links to the other routers (to log them).
const LINK_POLL: Duration = Duration::from_millis(500);

/// `flotilla router`.
#[derive(clap::Args)]
pub struct RouterArgs {
    /// The host this router serves (its identity is `router/<host>`).
    #[arg(long, env = "FLOTILLA_ROUTER_ID", value_name = "HOST")]
    id: String,
    #[command(flatten)]
    common: CommonArgs,
}

/// The checked configuration: the router's identity and its Zenoh configuration.
struct Checked {
    identity: Identity,
    config: zenoh::Config,
}

fn check(args: &RouterArgs) -> Result<Checked> {
    let identity = Identity::router(&args.id).map_err(anyhow::Error::msg).context("--id")?;
    if args.common.listen.is_empty() {
        bail!(
            "a router needs --listen (e.g. quic/0.0.0.0:7447): it is what its host's peers and the other \
             hosts' routers connect to"
        );
    }
    if args.common.zenoh_mode != flotilla_fleet::args::ZenohMode::Peer {
        bail!("--zenoh-mode is not for a router: it runs in router mode");
    }
    let mut config = args.common.zenoh_config(&identity)?;
    config
        .insert_json5("mode", "\"router\"")
        .map_err(|e| anyhow::anyhow!("zenoh config mode = router: {e}"))?;
    Ok(Checked { identity, config })
}

/// Runs the router until a signal.
pub async fn run(args: RouterArgs) -> Result<()> {
    // Bad flags are refused before any session opens, and before signals are taken.
    let Checked { identity, config } = check(&args)?;
    let keys = args.common.keys()?;
    let mut signals = Signals::new()?;
    let session = flotilla_fleet::args::open(config).await?;
    refuse_duplicate(&session, &keys, Role::Router, Identities::These(&[identity.id()])).await?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Router, identity.id()))
        .await
        .map_err(|e| anyhow::anyhow!("cannot declare the router's liveliness token: {e}"))?;
    info!(
        router = %identity,
        fleet = keys.fleet(),
        listen = ?args.common.listen,
        connect = ?args.common.connect,
        "router up"
    );
    let mut routers: BTreeSet<ZenohId> = BTreeSet::new();
    let mut poll = tokio::time::interval(LINK_POLL);
    poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let signal = loop {
        tokio::select! {
            name = signals.recv() => break name,
            _ = poll.tick() => {
                let now: BTreeSet<ZenohId> = session.info().routers_zid().await.collect();
                for gained in now.difference(&routers) {
                    info!(router = %gained, "linked to a router");
                }
                for lost in routers.difference(&now) {
                    warn!(router = %lost, "lost the link to a router");
                }
                routers = now;
            }
        }
    };
    info!(signal, "router stopping");
    session.close().await.map_err(|e| anyhow::anyhow!("cannot close the session: {e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser as _;

    use super::*;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        router: RouterArgs,
    }

    fn parse(args: &[&str]) -> RouterArgs {
        Cli::try_parse_from([&["router"], args].concat()).unwrap().router
    }

    fn error(args: &[&str]) -> String {
        check(&parse(args)).err().map(|e| format!("{e:#}")).unwrap_or_default()
    }

    #[test]
    fn a_router_must_listen_and_have_a_valid_host_name() {
        assert!(error(&["--id", "a", "--insecure"]).contains("needs --listen"));
        assert!(error(&["--id", "a b", "--insecure", "-l", "tcp/127.0.0.1:0"]).contains("--id"));
        assert!(
            error(&["--id", "a", "--insecure", "-l", "tcp/127.0.0.1:0", "--zenoh-mode", "client"])
                .contains("router mode")
        );
        let ok = check(&parse(&["--id", "a", "--insecure", "-l", "tcp/127.0.0.1:0"])).unwrap();
        assert_eq!(ok.identity.to_string(), "router/a");
        assert_eq!(ok.config.get_json("mode").unwrap(), "\"router\"");
    }
}
