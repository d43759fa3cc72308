//! `flotilla up`: a whole local fleet as separate processes on loopback. The plant
//! listens on `--port`; the leader and the followers connect to it. `up` watches the
//! fleet's error samples like any other peer and prints each follower's RMS error when the
//! run ends (or when interrupted).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use flotilla_core::sim::Method;
use flotilla_core::stats::ErrorStats;
use flotilla_fleet::wire::decode_sample;
use flotilla_fleet::{CommonArgs, FleetKeys, RunArgs};
use flotilla_proto::{ClockTick, Stamped, TrackingError, v1};
use tokio::process::{Child, Command};
use tracing::info;

/// The port `flotilla up` listens on, and other commands connect to, by default.
pub const DEFAULT_PORT: u16 = 7447;

/// `flotilla up` options.
#[derive(clap::Args)]
pub struct UpArgs {
    /// Scenario TOML file.
    #[arg(value_name = "SCENARIO.toml", conflicts_with = "preset", required_unless_present = "preset")]
    scenario: Option<PathBuf>,
    /// A shipped preset instead of a file: paper-fit or paper-printed.
    #[arg(long)]
    preset: Option<String>,
    /// Fleet name.
    #[arg(long, default_value = "default")]
    fleet: String,
    /// Control method of every follower: stable-tracking or ekf.
    #[arg(long, default_value = "stable-tracking")]
    method: String,
    /// Index of the scenario's noise level.
    #[arg(long, default_value_t = 0)]
    level: usize,
    /// Monte Carlo run index (selects the random streams).
    #[arg(long, default_value_t = 0)]
    run: u64,
    /// Clock: lockstep or real-time.
    #[arg(long, default_value = "lockstep", value_parser = ["lockstep", "real-time"])]
    mode: String,
    /// Ticks to run (default: the scenario's duration; 0 in real time: until interrupted).
    #[arg(long)]
    ticks: Option<u64>,
    /// Port the plant listens on, on 127.0.0.1 (0: any free port).
    #[arg(long, default_value_t = DEFAULT_PORT)]
    port: u16,
    /// Host every follower in one process instead of one process each.
    #[arg(long)]
    one_process: bool,
    /// Folder for the peers' logs (default: a new folder under the system's temp dir).
    #[arg(long, value_name = "DIR")]
    log_dir: Option<PathBuf>,
    /// Folder the recorder writes the run's MCAP file to.
    #[arg(long, value_name = "DIR", default_value = "recordings")]
    record_dir: PathBuf,
    /// Run without a recorder.
    #[arg(long)]
    no_record: bool,
}

impl UpArgs {
    /// Options for a benchmark fleet: a preset, any free port, logs in the temp dir.
    #[must_use]
    pub fn for_bench(preset: &str, fleet: &str, mode: &str, ticks: u64) -> Self {
        Self {
            scenario: None,
            preset: Some(preset.to_owned()),
            fleet: fleet.to_owned(),
            method: "stable-tracking".to_owned(),
            level: 0,
            run: 0,
            mode: mode.to_owned(),
            ticks: Some(ticks),
            port: 0,
            one_process: false,
            log_dir: None,
            record_dir: PathBuf::from("recordings"),
            no_record: true,
        }
    }
}

fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find the flotilla binary's folder")?;
    let path = exe.parent().map(|d| d.join(name)).context("binary has no folder")?;
    if !path.exists() {
        bail!("{} not found: build every binary (cargo build --release --workspace --bins)", path.display());
    }
    Ok(path)
}

struct Peer {
    label: String,
    child: Child,
}

fn spawn(program: &Path, args: &[String], label: &str, logs: &Path) -> Result<Peer> {
    let log = logs.join(format!("{label}.log"));
    let out = std::fs::File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
    let err = out.try_clone()?;
    let child = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .kill_on_drop(true)
        .spawn()
        .with_context(|| format!("cannot start {}", program.display()))?;
    Ok(Peer { label: label.to_owned(), child })
}

/// Asks a peer to finish (SIGTERM), then kills it if it has not after a grace period.
async fn stop(peer: &mut Peer) {
    if let Some(pid) = peer.child.id() {
        let _ = Command::new("kill").arg("-TERM").arg(pid.to_string()).status().await;
    }
    if tokio::time::timeout(Duration::from_secs(5), peer.child.wait()).await.is_err() {
        let _ = peer.child.kill().await;
    }
}

/// A local fleet launched as child processes: the plant first, then the controllers.
pub struct LocalFleet {
    /// The plant's endpoint.
    pub endpoint: String,
    /// Where the peers' logs go.
    pub logs: PathBuf,
    /// The plant, then the leader and the followers.
    peers: Vec<Peer>,
    peer_args: Vec<String>,
    follower_ids: Vec<String>,
    one_process: bool,
    record_dir: Option<PathBuf>,
}

impl LocalFleet {
    /// Starts the plant of `args`; the controllers follow with [`LocalFleet::controllers`].
    pub async fn plant(args: &UpArgs) -> Result<(Self, flotilla_core::sim::SimConfig, String)> {
        let scenario_arg = match (&args.scenario, &args.preset) {
            (Some(path), _) => path.display().to_string(),
            (None, Some(name)) => format!("preset:{name}"),
            (None, None) => bail!("give a scenario file or --preset NAME"),
        };
        let method = match args.method.as_str() {
            "stable-tracking" => Method::StableTracking,
            "ekf" => Method::Ekf,
            other => bail!("unknown method `{other}`: use stable-tracking or ekf"),
        };
        let run_args = RunArgs { scenario: scenario_arg.clone(), method, level: args.level, run: args.run };
        let (scenario, config) = run_args.load()?;
        FleetKeys::new(&args.fleet).map_err(anyhow::Error::msg)?;
        let plant = sibling("flotilla-plant")?;
        let port = if args.port == 0 {
            std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port()
        } else {
            args.port
        };
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let logs = match &args.log_dir {
            Some(d) => d.clone(),
            None => std::env::temp_dir().join(format!("flotilla-{}-{}", args.fleet, std::process::id())),
        };
        std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
        let mut common =
            vec!["--fleet".to_owned(), args.fleet.clone(), "--scenario".to_owned(), scenario_arg];
        common.extend([
            "--method".to_owned(),
            args.method.clone(),
            "--level".to_owned(),
            args.level.to_string(),
        ]);
        common.extend(["--run".to_owned(), args.run.to_string()]);
        let mut plant_args = common.clone();
        plant_args.extend(["--listen".to_owned(), endpoint.clone(), "--mode".to_owned(), args.mode.clone()]);
        if let Some(t) = args.ticks {
            plant_args.extend(["--ticks".to_owned(), t.to_string()]);
        }
        if !args.no_record {
            plant_args.push("--wait-for-recorder".to_owned());
        }
        let mut peer_args = common;
        peer_args.extend(["--connect".to_owned(), endpoint.clone()]);
        let peers = vec![spawn(&plant, &plant_args, "plant", &logs)?];
        // Let the plant bind its port before anyone connects.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let follower_ids = config.formation.followers().iter().map(|s| s.id.to_string()).collect();
        let record_dir = (!args.no_record).then(|| args.record_dir.clone());
        let fleet = Self {
            endpoint,
            logs,
            peers,
            peer_args,
            follower_ids,
            one_process: args.one_process,
            record_dir,
        };
        Ok((fleet, config, scenario.name))
    }

    /// Starts the recorder (unless disabled), the leader and the followers. The recorder
    /// comes first so the plant waits for it from tick 0.
    pub fn controllers(&mut self) -> Result<()> {
        if let Some(dir) = &self.record_dir {
            let recorder = sibling("flotilla-recorder")?;
            let mut a = vec!["record".to_owned()];
            a.extend(self.peer_args.iter().cloned());
            a.extend(["--out".to_owned(), dir.display().to_string()]);
            self.peers.push(spawn(&recorder, &a, "recorder", &self.logs)?);
        }
        let (leader, follower) = (sibling("flotilla-leader")?, sibling("flotilla-follower")?);
        self.peers.push(spawn(&leader, &self.peer_args, "leader", &self.logs)?);
        if self.one_process {
            let mut a = self.peer_args.clone();
            a.push("--all".to_owned());
            self.peers.push(spawn(&follower, &a, "followers", &self.logs)?);
        } else {
            for id in self.follower_ids.clone() {
                let mut a = self.peer_args.clone();
                a.extend(["--id".to_owned(), id.clone()]);
                self.peers.push(spawn(&follower, &a, &id, &self.logs)?);
            }
        }
        Ok(())
    }

    /// A session options block connected to the plant.
    pub fn watcher(&self, fleet: &str) -> CommonArgs {
        CommonArgs {
            fleet: fleet.to_owned(),
            zenoh_config: None,
            connect: vec![self.endpoint.clone()],
            listen: vec![],
            multicast_scouting: false,
            lease_ms: 1000,
            zenoh_mode: flotilla_fleet::args::ZenohMode::Peer,
        }
    }

    /// Waits for the plant to exit.
    pub async fn wait_plant(&mut self) -> Result<()> {
        let status = self.peers[0].child.wait().await?;
        if status.success() {
            Ok(())
        } else {
            bail!("the plant exited with {status}; see {}", self.logs.join("plant.log").display())
        }
    }

    /// Lets the controllers leave by themselves (they do once the last clock says the run
    /// is finished), stops whoever is left, and warns about any peer that failed.
    pub async fn shut_down(&mut self) {
        for peer in self.peers.iter_mut().skip(1) {
            if tokio::time::timeout(Duration::from_secs(5), peer.child.wait()).await.is_err() {
                stop(peer).await;
            }
        }
        if let Some(plant) = self.peers.first_mut() {
            stop(plant).await;
        }
        for peer in &mut self.peers {
            if let Ok(Some(status)) = peer.child.try_wait()
                && !status.success()
            {
                eprintln!(
                    "warning: {} exited with {status}; see {}",
                    peer.label,
                    self.logs.join(format!("{}.log", peer.label)).display()
                );
            }
        }
    }
}

/// Runs `flotilla up`.
pub async fn run(args: UpArgs) -> Result<()> {
    let (mut fleet, config, scenario_name) = LocalFleet::plant(&args).await?;
    let keys = FleetKeys::new(&args.fleet).map_err(anyhow::Error::msg)?;
    // The watcher joins before the controllers, so no error sample of the run is missed.
    let session = fleet.watcher(&args.fleet).open().await?;
    let stats: Arc<Mutex<BTreeMap<String, ErrorStats>>> = Arc::default();
    let s = Arc::clone(&stats);
    let _errors = session
        .declare_subscriber(keys.every_robot("error"))
        .callback(move |sample| {
            if let Ok(m) = decode_sample::<v1::TrackingErrorSample>(&sample)
                && let Ok(st) = Stamped::<TrackingError>::try_from(m)
            {
                let mut s = s.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                s.entry(st.stamp.robot_id.to_string()).or_default().push(&st.value.error);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let progress = Arc::new(Mutex::new(None::<ClockTick>));
    let p = Arc::clone(&progress);
    let _clock = session
        .declare_subscriber(keys.clock())
        .callback(move |sample| {
            if let Ok(c) = decode_sample::<v1::Clock>(&sample)
                .map_err(|_| ())
                .and_then(|c| ClockTick::try_from(c).map_err(|_| ()))
            {
                *p.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(c);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    fleet.controllers()?;
    println!(
        "fleet `{}` up: scenario `{scenario_name}`, {} followers, {} mode, plant on {}; logs in {}",
        args.fleet,
        config.formation.followers().len(),
        args.mode,
        fleet.endpoint,
        fleet.logs.display()
    );
    if !args.no_record {
        println!(
            "recording to {}/ (open it in Foxglove with deploy/foxglove/flotilla-layout.json)",
            args.record_dir.display()
        );
    }

    let mut report = tokio::time::interval(Duration::from_secs(5));
    let outcome: Result<()> = loop {
        tokio::select! {
            status = fleet.wait_plant() => break status,
            _ = tokio::signal::ctrl_c() => { info!("interrupted"); break Ok(()) }
            _ = report.tick() => {
                if let Some(c) = *progress.lock().unwrap_or_else(std::sync::PoisonError::into_inner) {
                    if c.total_ticks > 0 {
                        println!("tick {}/{} (t = {:.1} s)", c.tick, c.total_ticks, c.sim_time.as_secs_f64());
                    } else {
                        println!("tick {} (t = {:.1} s)", c.tick, c.sim_time.as_secs_f64());
                    }
                }
            }
        }
    };
    fleet.shut_down().await;

    let stats = stats.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    println!("\nRMS tracking error per follower ({} method, noise level {}):", args.method, args.level);
    println!("{:<10} {:>8} {:>12} {:>12} {:>10}", "follower", "samples", "x (m)", "y (m)", "θ (°)");
    let mut all = ErrorStats::default();
    for (id, s) in stats.iter() {
        let r = s.rms();
        println!("{id:<10} {:>8} {:>12.4e} {:>12.4e} {:>10.4}", s.count(), r.x, r.y, r.theta_deg);
        all.merge(s);
    }
    let r = all.rms();
    println!("{:<10} {:>8} {:>12.4e} {:>12.4e} {:>10.4}", "all", all.count(), r.x, r.y, r.theta_deg);
    outcome
}
