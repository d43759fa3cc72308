//! `flotilla-live`: a running fleet in the Foxglove app, live. A Zenoh peer that subscribes
//! to the fleet as the recorder does and serves the same channels as a recording (same
//! topics and schemas, `/tf`, poses, the scene, the error samples, the event log) over the
//! Foxglove WebSocket protocol, and offers Foxglove services (`/formation/get`,
//! `/formation/set`, `/fleet/status`, `/fleet/stop`, `/fleet/resume`) forwarded to the
//! fleet's queryables with its own identity (`live/live`) and rights.
//!
//! In the Foxglove app: Open connection → Foxglove WebSocket → `ws://127.0.0.1:8765`.

mod calls;
mod view;

use std::net::SocketAddr;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context as _, Result, anyhow, bail};
use clap::Parser;
use flotilla_fleet::recorder::{self, RecorderServiceOptions};
use flotilla_fleet::{CommonArgs, FleetKeys, args::service_main, keys::Role, run_info};
use foxglove::websocket::service::{Request, Service, ServiceSchema};
use foxglove::websocket::{Capability, ServerListener};
use foxglove::{Context, WebSocketServer};
use tracing::info;

use crate::view::LiveView;

/// The live view of a fleet, for the Foxglove app.
#[derive(Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    common: CommonArgs,
    /// Where the Foxglove WebSocket server listens. Loopback by default: anyone who reaches
    /// it can change the formation and stop the fleet with this peer's rights.
    #[arg(long, env = "FLOTILLA_LIVE_BIND", default_value = "127.0.0.1:8765")]
    bind: SocketAddr,
    /// How long to wait for the fleet's plant at start, seconds.
    #[arg(long, default_value_t = 30, value_name = "SECONDS")]
    start_timeout: u64,
    /// Messages kept for each client that reads slower than the fleet runs; beyond that
    /// the oldest are dropped for that client (the fleet never waits for a viewer).
    #[arg(long, default_value_t = 4096)]
    backlog: usize,
}

/// What `main` checked before any session opens.
struct Prepared {
    zenoh_config: zenoh::Config,
    keys: FleetKeys,
    bind: SocketAddr,
    start_timeout: Duration,
    backlog: usize,
}

fn prepare(args: &Args) -> Result<Prepared> {
    let keys = args.common.keys()?;
    let zenoh_config = args.common.zenoh_config(&flotilla_fleet::security::Identity::live())?;
    if args.start_timeout == 0 || args.start_timeout > 86_400 {
        bail!("--start-timeout must be within 1..=86400 seconds, got {}", args.start_timeout);
    }
    if !(1..=1_000_000).contains(&args.backlog) {
        bail!("--backlog must be within 1..=1000000 messages, got {}", args.backlog);
    }
    Ok(Prepared {
        zenoh_config,
        keys,
        bind: args.bind,
        start_timeout: Duration::from_secs(args.start_timeout),
        backlog: args.backlog,
    })
}

/// One Foxglove service per fleet call, each forwarding to the fleet with `session`.
fn services(session: &zenoh::Session, keys: &FleetKeys) -> Vec<Service> {
    calls::SERVICES
        .into_iter()
        .map(|name| {
            let (session, keys) = (session.clone(), keys.clone());
            Service::builder(name, ServiceSchema::new(format!("flotilla{}", name.replace('/', "."))))
                .async_handler_fn(move |request: Request| {
                    let (session, keys) = (session.clone(), keys.clone());
                    async move {
                        let query = calls::query_for(&keys, request.service_name(), request.payload())?;
                        info!(service = request.service_name(), selector = query.selector, "service call");
                        calls::forward(&session, &query).await.map(String::into_bytes)
                    }
                })
        })
        .collect()
}

/// Counts the Foxglove clients connected, for the loop that watches the fleet only while
/// someone looks.
struct Clients(tokio::sync::watch::Sender<usize>);

impl ServerListener for Clients {
    fn on_client_connect(&self) {
        self.0.send_modify(|n| *n += 1);
    }

    fn on_client_disconnect(&self) {
        self.0.send_modify(|n| *n = n.saturating_sub(1));
    }
}

async fn serve(prepared: Prepared) -> Result<()> {
    let Prepared { zenoh_config, keys, bind, start_timeout, backlog } = prepared;
    let session = flotilla_fleet::args::open(zenoh_config).await?;
    let fleet_run = run_info::fetch(&session, &keys, start_timeout).await?;
    let config = &fleet_run.config;
    // Present from the start (a healthcheck asks for the token), watching or not.
    let _token = recorder::announce(&session, &keys, Role::Live, Role::Live.as_str()).await?;
    let context = Context::new();
    let (clients, mut watching) = tokio::sync::watch::channel(0usize);
    let server = WebSocketServer::new()
        .name(format!("flotilla {}", keys.fleet()))
        .bind(bind.ip().to_string(), bind.port())
        .capabilities([Capability::Time, Capability::Services])
        .supported_encodings(["json"])
        .services(services(&session, &keys))
        .message_backlog_size(backlog)
        .listener(Arc::new(Clients(clients)))
        .context(&context)
        .start()
        .await
        .map_err(|e| anyhow!("cannot serve Foxglove on {bind}: {e}"))?;
    // The port actually bound (`--bind 127.0.0.1:0` picks a free one), for whoever started us.
    println!("live view on ws://{}:{}", bind.ip(), server.port());
    info!(address = %bind.ip(), port = server.port(), "serving Foxglove over WebSocket");
    let server = Arc::new(server);
    let options = RecorderServiceOptions {
        id: Role::Live.as_str().to_owned(),
        role: Role::Live,
        announce: false,
        robot_ids: config.formation.robots().map(ToString::to_string).collect(),
        run: Some(fleet_run.description.run),
        estimates: false,
        ack_timeout: Duration::from_secs(2),
    };
    // The fleet is subscribed to only while a client is connected: a live view nobody looks
    // at costs the fleet nothing but its session.
    loop {
        watching.wait_for(|n| *n > 0).await.context("the WebSocket server's listener is gone")?;
        info!("a Foxglove client connected: watching the fleet");
        let view = LiveView::new(Arc::clone(&context), Arc::clone(&server));
        let mut left = watching.clone();
        let nobody = async move {
            let _ = left.wait_for(|n| *n == 0).await;
        };
        let summary = recorder::run(session.clone(), keys.clone(), view, options.clone(), nobody)
            .await
            .context("live view")?;
        let total: u64 = summary.messages.values().sum();
        if *watching.borrow() == 0 {
            info!(messages = total, "no client left: not watching the fleet");
            continue;
        }
        info!(messages = total, "run finished");
        break;
    }
    if let Some(server) = Arc::into_inner(server) {
        drop(server.stop());
    }
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    service_main(|| prepare(&args), serve)
}
