//! `flotilla bench-live`: what the live view costs the fleet, each figure beside the same
//! fleet without it in one run. Three ways, the fleet as `flotilla up` runs it (mutual TLS
//! over QUIC):
//!
//! 1. no live view;
//! 2. a live view (`flotilla-live`) with no client;
//! 3. a live view with a Foxglove WebSocket client (ours, `tokio-tungstenite`, subprotocol
//!    `foxglove.sdk.v1`) subscribed to every channel it advertises, reading as fast as it
//!    can: the heaviest viewer.
//!
//! Each: lockstep ticks per second (timed only while the client is subscribed), and in
//! real time the plant's state → command latency and state → applied delay, p50 and p99.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

use crate::bench::{clock_marks, plant_status};
use crate::up::{LocalFleet, UpArgs};

/// `flotilla bench-live` options.
#[derive(clap::Args)]
pub struct BenchLiveArgs {
    /// Preset whose fleet is measured.
    #[arg(long, default_value = "paper-fit")]
    preset: String,
    /// Lockstep ticks to run (the timed part is while the client is subscribed).
    #[arg(long, default_value_t = 12_000)]
    ticks: u64,
    /// Seconds of real time to measure delays over.
    #[arg(long, default_value_t = 15)]
    real_time_seconds: u64,
}

/// How the fleet is watched.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Viewer {
    None,
    Idle,
    Watching,
}

impl Viewer {
    const ALL: [Viewer; 3] = [Viewer::None, Viewer::Idle, Viewer::Watching];

    fn name(self) -> &'static str {
        match self {
            Viewer::None => "no live view",
            Viewer::Idle => "live view, no client",
            Viewer::Watching => "live view, a client on every channel",
        }
    }
}

/// A Foxglove client subscribed to every channel: the messages it has received, and when it
/// first subscribed.
struct Watcher {
    messages: Arc<AtomicU64>,
    subscribed: Arc<std::sync::Mutex<Option<Instant>>>,
    task: tokio::task::JoinHandle<Result<()>>,
}

impl Watcher {
    /// Connects to `url` (retrying for 30 s while the live view starts) and subscribes to
    /// every channel advertised, as they are advertised.
    fn start(url: String) -> Self {
        let messages = Arc::new(AtomicU64::new(0));
        let subscribed = Arc::new(std::sync::Mutex::new(None));
        let (m, s) = (Arc::clone(&messages), Arc::clone(&subscribed));
        let task = tokio::spawn(async move {
            let deadline = Instant::now() + Duration::from_secs(30);
            let mut ws = loop {
                let mut request = url.as_str().into_client_request()?;
                request.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse()?);
                match tokio_tungstenite::connect_async(request).await {
                    Ok((ws, _)) => break ws,
                    Err(_) if Instant::now() < deadline => {
                        tokio::time::sleep(Duration::from_millis(50)).await
                    }
                    Err(e) => bail!("cannot connect to the live view at {url}: {e}"),
                }
            };
            let mut next_id = 1u64;
            while let Some(frame) = ws.next().await {
                match frame? {
                    Message::Binary(_) => {
                        m.fetch_add(1, Ordering::Relaxed);
                    }
                    Message::Text(text) => {
                        let msg: Value = serde_json::from_str(text.as_str())?;
                        if msg["op"] == "advertise" {
                            let mut subscriptions = Vec::new();
                            for channel in msg["channels"].as_array().into_iter().flatten() {
                                subscriptions.push(json!({ "id": next_id, "channelId": channel["id"] }));
                                next_id += 1;
                            }
                            let request = json!({ "op": "subscribe", "subscriptions": subscriptions });
                            ws.send(Message::Text(request.to_string().into())).await?;
                            s.lock()
                                .unwrap_or_else(std::sync::PoisonError::into_inner)
                                .get_or_insert_with(Instant::now);
                        }
                    }
                    Message::Close(_) => break,
                    _ => {}
                }
            }
            Ok(())
        });
        Self { messages, subscribed, task }
    }

    fn subscribed(&self) -> Option<Instant> {
        *self.subscribed.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Stops the client: the messages received, or why it failed.
    async fn stop(self) -> Result<u64> {
        if self.task.is_finished() {
            let outcome = self.task.await.map_err(|e| anyhow!("the client task: {e}"))?;
            // The live view leaves with the fleet, without a closing handshake: after the
            // client has subscribed, that is the end of its watch, not a failure.
            if self.subscribed.lock().unwrap_or_else(std::sync::PoisonError::into_inner).is_none() {
                outcome?;
            }
        } else {
            self.task.abort();
        }
        Ok(self.messages.load(Ordering::Relaxed))
    }
}

fn fleet_args(preset: &str, fleet: &str, mode: &str, ticks: u64, viewer: Viewer, live: u16) -> UpArgs {
    let args = UpArgs::for_bench(preset, fleet, mode, ticks, true);
    if viewer == Viewer::None {
        args
    } else {
        args.with_live(std::net::SocketAddr::from(([127, 0, 0, 1], live)))
    }
}

fn free_tcp_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Lockstep ticks per second while the fleet is watched as `viewer` says, over the ticks
/// from 200 (and, with a client, from its subscription) to the end; and the messages the
/// client received.
async fn lockstep(preset: &str, ticks: u64, viewer: Viewer) -> Result<(f64, u64, u64)> {
    let port = free_tcp_port()?;
    let args = fleet_args(preset, "bench-live-lockstep", "lockstep", ticks, viewer, port);
    let (mut fleet, _, _) = LocalFleet::plant(&args).await?;
    let (marks, _clock) = clock_marks(fleet.session(), "bench-live-lockstep").await?;
    fleet.controllers()?;
    let watcher = (viewer == Viewer::Watching).then(|| Watcher::start(format!("ws://127.0.0.1:{port}")));
    fleet.finish().await?;
    let (since, received) = match watcher {
        Some(w) => {
            let since = w.subscribed().context("the client never subscribed before the run ended")?;
            (Some(since), w.stop().await?)
        }
        None => (None, 0),
    };
    let marks = marks.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let from = marks
        .iter()
        .find(|(t, at)| *t >= 200 && since.is_none_or(|s| *at >= s))
        .copied()
        .context("no clock after the client subscribed: give more --ticks")?;
    let to = *marks.last().context("no clock seen")?;
    let n = to.0 - from.0;
    if n < 1000 {
        bail!("only {n} ticks after the client subscribed: give more --ticks");
    }
    Ok((n as f64 / to.1.duration_since(from.1).as_secs_f64(), n, received))
}

/// The plant's status after `seconds` of real time watched as `viewer` says; the messages
/// the client received.
async fn real_time(preset: &str, seconds: u64, viewer: Viewer) -> Result<(Value, u64)> {
    let dt = flotilla_scenario::presets::load(preset).context("unknown preset")??.dt.get();
    let ticks = ((seconds + 3) as f64 / dt).round() as u64;
    let port = free_tcp_port()?;
    let args = fleet_args(preset, "bench-live-rt", "real-time", ticks, viewer, port);
    let (mut fleet, _, _) = LocalFleet::plant(&args).await?;
    let session = fleet.session().clone();
    fleet.controllers()?;
    let watcher = (viewer == Viewer::Watching).then(|| Watcher::start(format!("ws://127.0.0.1:{port}")));
    tokio::time::sleep(Duration::from_secs(seconds)).await;
    let keys = flotilla_fleet::FleetKeys::new("bench-live-rt").map_err(anyhow::Error::msg)?;
    let status = plant_status(&session, &keys).await;
    let received = match watcher {
        Some(w) => w.stop().await?,
        None => 0,
    };
    fleet.finish().await?;
    Ok((status?, received))
}

/// Runs the benchmark and prints the Markdown table.
pub async fn run(args: BenchLiveArgs) -> Result<()> {
    let mut lockstep_runs = Vec::new();
    for viewer in Viewer::ALL {
        eprintln!("lockstep, {} ticks, {}…", args.ticks, viewer.name());
        lockstep_runs.push(lockstep(&args.preset, args.ticks, viewer).await?);
    }
    let mut real_time_runs = Vec::new();
    for viewer in Viewer::ALL {
        eprintln!("real time, {} s, {}…", args.real_time_seconds, viewer.name());
        real_time_runs.push(real_time(&args.preset, args.real_time_seconds, viewer).await?);
    }
    let ms = |status: &Value, k: &str| {
        status[k].as_u64().map_or("-".to_owned(), |v| format!("{:.2} ms", v as f64 / 1000.0))
    };
    let base_tps = lockstep_runs[0].0;
    let base_p50 = real_time_runs[0].0["latency_p50_us"].as_u64();
    println!(
        "| `{}`, mutual TLS over QUIC | lockstep ticks/s | / without | client messages/s | real time: state → command p50 / p99 | p50 / without | state → applied p50 / p99 | braked |",
        args.preset
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for (k, viewer) in Viewer::ALL.into_iter().enumerate() {
        let (tps, n, lock_msgs) = lockstep_runs[k];
        let (status, rt_msgs) = &real_time_runs[k];
        let rate = |msgs: u64, secs: f64| {
            if msgs == 0 { "—".to_owned() } else { format!("{:.0}", msgs as f64 / secs) }
        };
        let p50_ratio = match (status["latency_p50_us"].as_u64(), base_p50) {
            (Some(a), Some(b)) if b > 0 => format!("{:.2}", a as f64 / b as f64),
            _ => "-".to_owned(),
        };
        let braked = status["stopped"].as_array().map_or(0, Vec::len);
        println!(
            "| {} | {tps:.0} ({n} ticks) | {:.2} | {} / {} | {} / {} | {p50_ratio} | {} / {} | {braked} |",
            viewer.name(),
            tps / base_tps,
            rate(lock_msgs, n as f64 / tps),
            rate(*rt_msgs, args.real_time_seconds as f64),
            ms(status, "latency_p50_us"),
            ms(status, "latency_p99_us"),
            ms(status, "delay_p50_us"),
            ms(status, "delay_p99_us"),
        );
    }
    Ok(())
}
