//! `flotilla bench`: the distributed fleet's figures for BENCHMARKS.md, each next to its
//! floor measured in the same run.
//!
//! 1. The raw Zenoh round trip between two processes on loopback (64-byte ping, echoed by
//!    a second `flotilla` process): the floor of a lockstep tick.
//! 2. Lockstep ticks per second of the paper's fleet (plant, leader, three followers as
//!    separate processes), and the tick period as a multiple of the round trip.
//! 3. Real time at the scenario's rate (100 Hz for `dt = 0.01`): state-published →
//!    command-received latency and state-published → command-applied delay, p50 and p99.
//! 4. What security costs: 2 and 3 again with every link mutual TLS under the fleet's access
//!    control (a throwaway PKI, as `flotilla up` makes) — over QUIC, `up`'s default, and
//!    over TCP (`tls/`) — against plain TCP in the same run.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use flotilla_fleet::args::SecureTransport;
use flotilla_fleet::wire::decode_sample;
use flotilla_fleet::{CommonArgs, FleetKeys};
use flotilla_proto::{ClockTick, v1};

use crate::up::{LocalFleet, UpArgs};

/// `flotilla bench` options.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Preset whose fleet is measured.
    #[arg(long, default_value = "paper-fit")]
    preset: String,
    /// Round trips to time (after 200 warm-up ones).
    #[arg(long, default_value_t = 5000)]
    pings: usize,
    /// Lockstep ticks to time.
    #[arg(long, default_value_t = 5000)]
    ticks: u64,
    /// Seconds of real time to measure delays over.
    #[arg(long, default_value_t = 20)]
    real_time_seconds: u64,
}

/// `flotilla bench-pong` options (the echo side of the round trip; started by `bench`).
#[derive(clap::Args)]
pub struct PongArgs {
    #[command(flatten)]
    common: CommonArgs,
}

fn loopback(port: u16, listen: bool) -> CommonArgs {
    let endpoint = format!("tcp/127.0.0.1:{port}");
    CommonArgs {
        fleet: "bench".into(),
        zenoh_config: None,
        connect: if listen { vec![] } else { vec![endpoint.clone()] },
        listen: if listen { vec![endpoint] } else { vec![] },
        multicast_scouting: false,
        lease_ms: 1000,
        zenoh_mode: flotilla_fleet::args::ZenohMode::Peer,
        pki: None,
        insecure: true,
    }
}

/// Echoes every sample of `flotilla/<fleet>/bench/ping` on `…/bench/pong`.
pub async fn pong(args: PongArgs) -> Result<()> {
    let session = args.common.open(&flotilla_fleet::security::Identity::operator()).await?;
    let root = args.common.keys()?.root().to_owned();
    let publisher =
        session.declare_publisher(format!("{root}/bench/pong")).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let sub =
        session.declare_subscriber(format!("{root}/bench/ping")).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    while let Ok(sample) = sub.recv_async().await {
        publisher.put(sample.payload().clone()).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((p / 100.0) * (sorted.len() - 1) as f64).round() as usize]
}

async fn round_trips(count: usize) -> Result<Vec<f64>> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let me = loopback(port, true);
    let session = me.open(&flotilla_fleet::security::Identity::operator()).await?;
    let exe = std::env::current_exe()?;
    let mut echo = crate::up::supervised(&exe)
        .args(["bench-pong", "--insecure", "--fleet", "bench", "--connect", &format!("tcp/127.0.0.1:{port}")])
        .kill_on_drop(true)
        .spawn()
        .context("cannot start the echo process")?;
    let ping =
        session.declare_publisher("flotilla/bench/bench/ping").await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let replies =
        session.declare_subscriber("flotilla/bench/bench/pong").await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let payload = vec![0u8; 64];
    // Wait until the echo answers.
    let mut up = false;
    for _ in 0..200 {
        ping.put(payload.clone()).await.map_err(|e| anyhow::anyhow!("{e}"))?;
        if tokio::time::timeout(Duration::from_millis(50), replies.recv_async()).await.is_ok() {
            up = true;
            break;
        }
    }
    if !up {
        bail!("the echo process never answered");
    }
    while tokio::time::timeout(Duration::from_millis(100), replies.recv_async()).await.is_ok() {}
    let mut rtts = Vec::with_capacity(count);
    for i in 0..count + 200 {
        let started = Instant::now();
        ping.put(payload.clone()).await.map_err(|e| anyhow::anyhow!("{e}"))?;
        tokio::time::timeout(Duration::from_secs(5), replies.recv_async())
            .await
            .context("a ping was lost")?
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if i >= 200 {
            rtts.push(started.elapsed().as_secs_f64() * 1e6);
        }
    }
    let _ = echo.kill().await;
    rtts.sort_by(f64::total_cmp);
    Ok(rtts)
}

/// A benchmark fleet: plain TCP (`None`), or mutual TLS over `Some(transport)`.
fn up_args(preset: &str, fleet: &str, mode: &str, ticks: u64, security: Option<SecureTransport>) -> UpArgs {
    let args = UpArgs::for_bench(preset, fleet, mode, ticks, security.is_some());
    match security {
        Some(transport) => args.over(transport),
        None => args,
    }
}

/// Each clock of fleet `fleet` as `session` sees it, with the instant it came, for as long
/// as the subscriber returned lives.
pub async fn clock_marks(
    session: &zenoh::Session,
    fleet: &str,
) -> Result<(ClockMarks, zenoh::pubsub::Subscriber<()>)> {
    let keys = FleetKeys::new(fleet).map_err(anyhow::Error::msg)?;
    let marks: ClockMarks = Arc::default();
    let m = Arc::clone(&marks);
    let subscriber = session
        .declare_subscriber(keys.clock())
        .callback(move |sample| {
            if let Ok(c) = decode_sample::<v1::Clock>(&sample)
                .map_err(|_| ())
                .and_then(|c| ClockTick::try_from(c).map_err(|_| ()))
            {
                m.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push((c.tick, Instant::now()));
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok((marks, subscriber))
}

/// Ticks and when their clocks came.
pub type ClockMarks = Arc<Mutex<Vec<(u64, Instant)>>>;

async fn lockstep_ticks_per_second(
    preset: &str,
    ticks: u64,
    security: Option<SecureTransport>,
) -> Result<(f64, u64)> {
    let args = up_args(preset, "bench-lockstep", "lockstep", ticks, security);
    let (mut fleet, _, _) = LocalFleet::plant(&args).await?;
    let (marks, _clock) = clock_marks(fleet.session(), "bench-lockstep").await?;
    fleet.controllers()?;
    fleet.finish().await?;
    let marks = marks.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    // Skip the start-up ticks; time the steady state.
    let from = marks.iter().find(|(t, _)| *t >= 200).copied().context("no clock seen")?;
    let to = *marks.last().context("no clock seen")?;
    let n = to.0 - from.0;
    Ok((n as f64 / to.1.duration_since(from.1).as_secs_f64(), n))
}

async fn real_time_delays(
    preset: &str,
    seconds: u64,
    security: Option<SecureTransport>,
) -> Result<serde_json::Value> {
    let dt = flotilla_scenario::presets::load(preset).context("unknown preset")??.dt.get();
    // One more second than measured, so the status is read while the fleet still runs.
    let ticks = ((seconds + 1) as f64 / dt).round() as u64;
    let args = up_args(preset, "bench-rt", "real-time", ticks, security);
    let (mut fleet, _, _) = LocalFleet::plant(&args).await?;
    let session = fleet.session().clone();
    fleet.controllers()?;
    tokio::time::sleep(Duration::from_secs(seconds)).await;
    let status = plant_status(&session, &FleetKeys::new("bench-rt").map_err(anyhow::Error::msg)?).await;
    fleet.finish().await?;
    status
}

/// The plant's `control/status` document (see `flotilla_fleet::plant::Status`): delays,
/// robots stopped and why, peers alive.
pub async fn plant_status(session: &zenoh::Session, keys: &FleetKeys) -> Result<serde_json::Value> {
    let replies = session
        .get(format!("{}/status", keys.control()))
        .timeout(Duration::from_secs(5))
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let reply = replies.recv_async().await.map_err(|e| anyhow::anyhow!("no status: {e}"))?;
    let text = reply
        .result()
        .map_err(|e| anyhow::anyhow!("{:?}", e.payload().try_to_string()))?
        .payload()
        .try_to_string()
        .map(|s| s.into_owned())
        .unwrap_or_default();
    serde_json::from_str(&text).context("the plant's status is not JSON")
}

/// Runs the benchmark and prints the Markdown table.
pub async fn run(args: BenchArgs) -> Result<()> {
    eprintln!("zenoh round trip, {} pings…", args.pings);
    let rtt = round_trips(args.pings).await?;
    let securities = [None, Some(SecureTransport::Quic), Some(SecureTransport::Tls)];
    let mut lockstep = Vec::new();
    for security in securities {
        eprintln!("lockstep, {} ticks, {}…", args.ticks, security_name(security));
        lockstep.push(lockstep_ticks_per_second(&args.preset, args.ticks, security).await?);
    }
    let mut real_time = Vec::new();
    for security in securities {
        eprintln!("real time, {} s, {}…", args.real_time_seconds, security_name(security));
        real_time.push(real_time_delays(&args.preset, args.real_time_seconds, security).await?);
    }
    let p50 = percentile(&rtt, 50.0);
    let (tps, n) = lockstep[0];
    let period_us = 1e6 / tps;
    println!("| measurement | value |");
    println!("|---|---:|");
    println!("| zenoh round trip p50 (64 B, two processes, loopback, plain TCP) | {p50:.1} µs |");
    println!("| zenoh round trip p99 | {:.1} µs |", percentile(&rtt, 99.0));
    println!(
        "| lockstep ticks per second (`{}`, plant + leader + 3 followers, {n} ticks, plain TCP) | {tps:.0} |",
        args.preset
    );
    println!("| lockstep tick period | {period_us:.1} µs |");
    println!("| tick period / round trip p50 | {:.2} |", period_us / p50);
    let ms = |status: &serde_json::Value, k: &str| {
        status[k].as_u64().map_or("-".to_owned(), |v| format!("{:.2} ms", v as f64 / 1000.0))
    };
    println!(
        "| real time, state → command received, p50 / p99, plain TCP | {} / {} |",
        ms(&real_time[0], "latency_p50_us"),
        ms(&real_time[0], "latency_p99_us")
    );
    println!(
        "| real time, state → command applied, p50 / p99, plain TCP | {} / {} |",
        ms(&real_time[0], "delay_p50_us"),
        ms(&real_time[0], "delay_p99_us")
    );
    for (k, security) in securities.iter().enumerate().skip(1) {
        let name = security_name(*security);
        let (secure_tps, _) = lockstep[k];
        println!("| lockstep ticks per second, {name} | {secure_tps:.0} |");
        println!("| lockstep ticks per second, {name} / plain TCP | {:.2} |", secure_tps / tps);
        println!(
            "| real time, {name}, state → command received, p50 / p99 | {} / {} |",
            ms(&real_time[k], "latency_p50_us"),
            ms(&real_time[k], "latency_p99_us")
        );
        let ratio = match (real_time[k]["latency_p50_us"].as_u64(), real_time[0]["latency_p50_us"].as_u64()) {
            (Some(a), Some(b)) if b > 0 => format!("{:.2}", a as f64 / b as f64),
            _ => "-".to_owned(),
        };
        println!("| real time latency p50, {name} / plain TCP | {ratio} |");
    }
    Ok(())
}

fn security_name(security: Option<SecureTransport>) -> &'static str {
    match security {
        None => "plain TCP",
        Some(SecureTransport::Quic) => "mutual TLS over QUIC + access control",
        Some(SecureTransport::Tls) => "mutual TLS over TCP + access control",
    }
}

/// `flotilla bench-record` options.
#[derive(clap::Args)]
pub struct RecordBenchArgs {
    /// Samples to publish (robot states, spread over the paper's four robots).
    #[arg(long, default_value_t = 1_000_000)]
    samples: u64,
}

/// The recorder's sustained rate: a publisher blasts robot states over Zenoh (blocking,
/// never dropping, under congestion) to a real `flotilla-recorder` process; the rate is
/// samples over the time from the first publish to the file being finished, and the
/// recorder's own count says whether anything was lost.
pub async fn record_throughput(args: RecordBenchArgs) -> Result<()> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let me = loopback(port, true);
    let session = me.open(&flotilla_fleet::security::Identity::operator()).await?;
    let dir = std::env::temp_dir().join(format!("flotilla-bench-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let exe = std::env::current_exe()?;
    let recorder_bin = exe.parent().context("no folder")?.join("flotilla-recorder");
    let keys = FleetKeys::new("bench").map_err(anyhow::Error::msg)?;
    let robots = ["leader", "f1", "f2", "f3"];
    let ticks = args.samples / robots.len() as u64;
    // The recorder takes its run from the plant's `run` key: this bench stands in for the
    // plant, and describes the run its last clock ends (tick `ticks - 1`, real time).
    let source = flotilla_fleet::run_info::ScenarioSource::read("preset:paper-fit")?;
    let description = flotilla_fleet::run_info::RunDescription::new(
        &keys,
        &source,
        flotilla_core::sim::Method::StableTracking,
        0,
        0,
        flotilla_proto::ClockMode::RealTime,
        ticks.saturating_sub(1),
    )?;
    let _run = flotilla_fleet::run_info::declare_queryable(&session, &keys, &description).await?;
    let recorder = crate::up::supervised(&recorder_bin)
        .args(["record", "--insecure", "--fleet", "bench", "--scenario", "preset:paper-fit", "--connect"])
        .arg(format!("tcp/127.0.0.1:{port}"))
        .arg("--out")
        .arg(&dir)
        .args(["--file", "bench.mcap", "--overwrite", "--run-start-ns", "1700000000000000000"])
        .stdout(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .with_context(|| format!("cannot start {}", recorder_bin.display()))?;
    // Wait for the recorder to be up (its liveliness token).
    let mut up = false;
    for _ in 0..200 {
        let replies = session
            .liveliness()
            .get(keys.alive(flotilla_fleet::keys::Role::Recorder, "recorder"))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if replies.recv_async().await.is_ok() {
            up = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    if !up {
        bail!("the recorder never came up");
    }
    // The states go out as the plant sends them, every robot's of a tick in one `states`
    // message (what the recorder reads), each entry with its robot's own sequence number.
    let mut sequences = vec![0u64; robots.len()];
    let mut fleet_states =
        flotilla_fleet::wire::MessagePublisher::<v1::FleetState>::declare(&session, keys.states()).await?;
    // Let the recorder's subscriber meet the new publisher.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let started = Instant::now();
    for tick in 0..ticks {
        let sim_time = Duration::from_millis(tick * 10);
        let mut entries = Vec::with_capacity(robots.len());
        for (i, id) in robots.iter().enumerate() {
            let sequence = sequences[i];
            sequences[i] += 1;
            let state = flotilla_core::sim::RobotState {
                pose: flotilla_core::Pose::new(tick as f64 * 0.003, i as f64 * 0.2, 0.0),
                velocity: flotilla_core::Velocity::new(0.3, 0.0),
            };
            entries.push(v1::RobotState::from(flotilla_proto::Stamped::new(
                flotilla_proto::Stamp::new((*id).into(), tick, sequence, sim_time),
                state,
            )));
        }
        let sequence = fleet_states.take_sequence();
        fleet_states.put(&flotilla_proto::convert::fleet_state(tick, sequence, entries)).await?;
    }
    let published = started.elapsed();
    let mut clock =
        flotilla_fleet::wire::MessagePublisher::<v1::Clock>::declare(&session, keys.clock()).await?;
    tokio::time::sleep(Duration::from_millis(200)).await;
    // The run's last clock, as the plant sends it: `finished` on tick `total_ticks`, the
    // one after the last step (the recorder believes no other).
    let last = ClockTick {
        tick: ticks - 1,
        sequence: clock.take_sequence(),
        sim_time: Duration::from_millis((ticks - 1) * 10),
        formation_epoch: 0,
        mode: flotilla_proto::ClockMode::RealTime,
        paused: false,
        finished: true,
        total_ticks: ticks - 1,
        run: 0,
        leader_absent: false,
        controllers: 0,
    };
    // The clock before it, as a plant sends one every tick: a recorder believes a first
    // clock only when a state of its tick or the next clock vouches for it, and on a loaded
    // machine the clock can overtake the states still queued for the recorder.
    let before_last = ClockTick {
        tick: last.tick.saturating_sub(1),
        sequence: last.sequence,
        sim_time: Duration::from_millis(last.tick.saturating_sub(1) * 10),
        finished: false,
        ..last
    };
    let last = v1::Clock::from(ClockTick { sequence: clock.take_sequence(), ..last });
    clock.put(&v1::Clock::from(before_last)).await?;
    // A clock put before the recorder's subscriber has met this new publisher reaches no
    // one (on a loaded machine that takes longer than the pause above): say it again until
    // the recorder has finished; it believes the first that arrives.
    clock.put(&last).await?;
    let repeat = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(500)).await;
            if clock.put(&last).await.is_err() {
                return;
            }
        }
    });
    let out = tokio::time::timeout(Duration::from_secs(600), recorder.wait_with_output()).await;
    repeat.abort();
    let out = out.context("the recorder did not finish")??;
    let elapsed = started.elapsed();
    let report = String::from_utf8_lossy(&out.stdout).into_owned();
    let size = std::fs::metadata(dir.join("bench.mcap")).map(|m| m.len()).unwrap_or(0);
    println!("| measurement | value |");
    println!("|---|---:|");
    println!("| samples published (robot states, 4 robots) | {} |", ticks * robots.len() as u64);
    println!("| publish time | {:.2} s |", published.as_secs_f64());
    println!("| first publish → file finished | {:.2} s |", elapsed.as_secs_f64());
    println!(
        "| sustained rate | {:.0} samples/s |",
        (ticks * robots.len() as u64) as f64 / elapsed.as_secs_f64()
    );
    println!("| recorder's report | {} |", report.lines().last().unwrap_or("").trim());
    println!(
        "| file size | {:.1} MB ({:.1} bytes/sample, with /tf and /robot/<id>/pose derived) |",
        size as f64 / 1e6,
        size as f64 / (ticks * robots.len() as u64) as f64
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
