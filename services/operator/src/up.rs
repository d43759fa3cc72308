//! `flotilla up`: a whole local fleet as separate processes on loopback. The plant
//! listens on `--port`; the leader and the followers connect to it. `up` watches the
//! fleet's error samples like any other peer and prints each follower's RMS error when the
//! run ends (or when interrupted).
//!
//! `up` supervises what it starts:
//! - it checks what it can before starting anything (the scenario, the binaries, the port,
//!   the record folder), and says "up" only once the plant's liveliness token is there;
//! - its peers die with it, however it ends: SIGINT, SIGTERM and SIGHUP stop the fleet in
//!   order, and each peer has a parent-death signal for a crash or a SIGKILL of `up`;
//! - a peer that fails while the fleet runs is named with its error line at once, the
//!   fleet is stopped and `up` exits non-zero;
//! - stopping takes a few seconds: the clock is paused, the plant and the controllers get
//!   SIGTERM together and one short grace, then the recorder finishes its file.

use std::collections::BTreeMap;
use std::fmt;
use std::io::{Read as _, Seek as _, Write as _};
use std::os::unix::process::ExitStatusExt as _;
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use flotilla_core::sim::Method;
use flotilla_core::stats::ErrorStats;
use flotilla_fleet::keys::Role;
use flotilla_fleet::wire::decode_sample;
use flotilla_fleet::{CommonArgs, FleetKeys, RunArgs};
use flotilla_proto::{ClockTick, Stamped, TrackingError, v1};
use tokio::process::{Child, Command};
use tokio::signal::unix::{Signal, SignalKind, signal};
use tokio::sync::{mpsc, watch};
use tracing::{debug, info};

/// Prints a line on stdout, ignoring a hung-up terminal or a closed pipe (`println!`
/// would panic there, after SIGHUP for one, and skip the ordered stop of the fleet).
macro_rules! say {
    ($($t:tt)*) => {{
        let _ = writeln!(std::io::stdout(), $($t)*);
    }};
}

/// [`say!`] on stderr.
macro_rules! tell {
    ($($t:tt)*) => {{
        let _ = writeln!(std::io::stderr(), $($t)*);
    }};
}

/// The port `flotilla up` listens on, and other commands connect to, by default.
pub const DEFAULT_PORT: u16 = 7447;

/// How long the plant has to show its liveliness token once started (a debug build on a
/// loaded machine takes a second or two; a plant that fails exits well before).
const PLANT_START: Duration = Duration::from_secs(15);
/// How long the plant and the controllers have to leave after SIGTERM, or by themselves at
/// the end of a run, before they are killed. Each exits within milliseconds of SIGTERM.
const GRACE: Duration = Duration::from_secs(3);
/// How long the recorder has to finish its MCAP file (summary and indexes) after SIGTERM.
const RECORDER_GRACE: Duration = Duration::from_secs(10);
/// How long pausing the clock may take before the fleet is stopped anyway.
const PAUSE_TIMEOUT: Duration = Duration::from_secs(1);
/// How long a killed peer may take to be reaped.
const REAP: Duration = Duration::from_secs(5);

/// `flotilla up` options.
#[derive(clap::Args)]
pub struct UpArgs {
    /// Scenario TOML file.
    #[arg(
        value_name = "SCENARIO.toml",
        conflicts_with_all = ["preset", "scenario_flag"],
        required_unless_present_any = ["preset", "scenario_flag"]
    )]
    scenario: Option<PathBuf>,
    /// The scenario as every service takes it: a TOML file or `preset:NAME`.
    #[arg(
        long = "scenario",
        id = "scenario_flag",
        value_name = "FILE|preset:NAME",
        conflicts_with = "preset"
    )]
    scenario_flag: Option<String>,
    /// A shipped preset instead of a file: paper-fit, paper-printed, fleet-100 or fleet-1000
    /// (`flotilla-repro presets` lists them).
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
    /// Host every follower in one process (the same as --follower-processes 1).
    #[arg(long, conflicts_with = "follower_processes")]
    one_process: bool,
    /// Spread the followers over K processes, in contiguous groups of the formation's order
    /// (default: one process per follower up to 32 followers, else one per CPU core).
    #[arg(long, value_name = "K")]
    follower_processes: Option<usize>,
    /// Folder for the peers' logs (default: a new folder under the system's temp dir).
    #[arg(long, value_name = "DIR")]
    log_dir: Option<PathBuf>,
    /// Folder the recorder writes the run's MCAP file to.
    #[arg(long, value_name = "DIR", default_value = "recordings")]
    record_dir: PathBuf,
    /// Run without a recorder.
    #[arg(long)]
    no_record: bool,
    /// Serve the fleet live to the Foxglove app (`flotilla-live`) on ADDR (default
    /// 127.0.0.1:8765): Open connection → Foxglove WebSocket → ws://ADDR.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    live: Option<std::net::SocketAddr>,
    /// The fleet's PKI folder (`flotilla pki init`). Default: a throwaway PKI made for the
    /// run (in the temp dir, where the other commands of this fleet find it), removed at the
    /// end.
    #[arg(long, value_name = "DIR", conflicts_with = "insecure")]
    pki: Option<PathBuf>,
    /// Plain TCP without authentication or access control: any process that reaches the
    /// port joins the fleet with every right. For development only.
    #[arg(long, env = "FLOTILLA_INSECURE")]
    insecure: bool,
    /// What the fleet's mutual TLS runs on: `quic` (UDP), or `tls` (TCP: faster in lockstep
    /// on loopback, but zenoh 1.10.2's TLS link can corrupt records under load, README).
    #[arg(long, value_enum, env = "FLOTILLA_TRANSPORT", default_value = "quic", conflicts_with = "insecure")]
    transport: flotilla_fleet::args::SecureTransport,
}

impl UpArgs {
    /// Options for a benchmark fleet: a preset, any free port, logs in the temp dir.
    #[must_use]
    pub fn for_bench(preset: &str, fleet: &str, mode: &str, ticks: u64, secure: bool) -> Self {
        Self {
            scenario: None,
            scenario_flag: None,
            preset: Some(preset.to_owned()),
            fleet: fleet.to_owned(),
            method: "stable-tracking".to_owned(),
            level: 0,
            run: 0,
            mode: mode.to_owned(),
            ticks: Some(ticks),
            port: 0,
            one_process: false,
            follower_processes: None,
            log_dir: None,
            record_dir: PathBuf::from("recordings"),
            no_record: true,
            live: None,
            pki: None,
            insecure: !secure,
            transport: flotilla_fleet::args::SecureTransport::Quic,
        }
    }

    /// The same with a live view on `addr` (`--live ADDR`).
    #[must_use]
    pub fn with_live(mut self, addr: std::net::SocketAddr) -> Self {
        self.live = Some(addr);
        self
    }

    /// The same over `transport` (a secure run's links: QUIC or TLS over TCP).
    #[must_use]
    pub fn over(mut self, transport: flotilla_fleet::args::SecureTransport) -> Self {
        self.transport = transport;
        self
    }

    /// The scenario from a file instead of the preset (`--scenario FILE`).
    #[must_use]
    pub fn with_scenario(mut self, path: &Path) -> Self {
        self.preset = None;
        self.scenario = None;
        self.scenario_flag = Some(path.display().to_string());
        self
    }

    /// With a recorder writing into `dir` (`--record-dir DIR`).
    #[must_use]
    pub fn recording_to(mut self, dir: &Path) -> Self {
        self.no_record = false;
        self.record_dir = dir.to_path_buf();
        self
    }

    /// The peers' logs in `dir` (`--log-dir DIR`).
    #[must_use]
    pub fn logging_to(mut self, dir: &Path) -> Self {
        self.log_dir = Some(dir.to_path_buf());
        self
    }

    /// The followers spread over `processes` processes (`--follower-processes K`).
    #[must_use]
    pub fn with_follower_processes(mut self, processes: usize) -> Self {
        self.one_process = false;
        self.follower_processes = Some(processes);
        self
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

/// The one place this crate needs `unsafe`: kill(2), which the standard library does not
/// wrap for a pid. The workspace forbids `unsafe`; this crate only denies it, for this
/// module.
#[allow(unsafe_code)]
mod sys {
    /// Sends SIGTERM to the process `pid`.
    pub fn terminate(pid: u32) {
        // Never 0 or negative: those would signal a whole process group.
        if let Ok(pid) = libc::pid_t::try_from(pid)
            && pid > 0
        {
            // SAFETY: kill(2) only takes integers. The pid is a child not yet reaped (its
            // keeper task has not seen it exit), so it cannot name another process.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
    }
}

/// A command for a child that `up` or `bench` supervises: its own process group, so a
/// Ctrl-C on the terminal (sent to the whole foreground group) reaches only `flotilla`,
/// which stops its peers in order; and a parent-death signal, so it never outlives
/// `flotilla`.
pub fn supervised(program: &Path) -> Command {
    let mut command = Command::new(program);
    command.process_group(0);
    flotilla_fleet::child::die_with_parent(command.as_std_mut());
    command
}

/// Operator signals: SIGINT (Ctrl-C), SIGTERM (`kill`, a service manager) and SIGHUP (the
/// terminal closed). Each stops the fleet in order; `up` then exits 0.
pub struct Signals {
    interrupt: Signal,
    terminate: Signal,
    hangup: Signal,
}

impl Signals {
    /// Takes the three signals over (their default action, dying at once, would leave the
    /// fleet behind).
    pub fn new() -> Result<Self> {
        let take = |kind: SignalKind| signal(kind).context("cannot handle signals");
        Ok(Self {
            interrupt: take(SignalKind::interrupt())?,
            terminate: take(SignalKind::terminate())?,
            hangup: take(SignalKind::hangup())?,
        })
    }

    /// The next signal, by name.
    pub async fn recv(&mut self) -> &'static str {
        tokio::select! {
            _ = self.interrupt.recv() => "SIGINT",
            _ = self.terminate.recv() => "SIGTERM",
            _ = self.hangup.recv() => "SIGHUP",
        }
    }

    /// A signal that arrived already, if any.
    async fn pending(&mut self) -> Option<&'static str> {
        tokio::select! {
            biased;
            name = self.recv() => Some(name),
            () = std::future::ready(()) => None,
        }
    }

    /// The operator insisting (SIGINT or SIGTERM again, not SIGHUP, which a closing
    /// terminal may send twice): the stop skips its graces.
    async fn insist(&mut self) {
        loop {
            if self.recv().await != "SIGHUP" {
                return;
            }
        }
    }
}

/// What a peer is to the fleet: it decides when the peer is stopped.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Part {
    Plant,
    Controller,
    Recorder,
}

/// What `up` asks of a peer's keeper task.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Debug)]
enum Order {
    Terminate,
    Kill,
}

/// How a peer ended: its status, or why it could not be waited for.
type Exit = Result<ExitStatus, String>;

/// A peer that failed: who, how, and its last words.
#[derive(Debug, Clone)]
pub struct Failure {
    /// The peer ("plant", "follower f1", …).
    pub peer: String,
    /// Its exit status.
    pub status: String,
    /// Its error line (or the end of its log).
    pub words: String,
    /// Its log file.
    pub log: PathBuf,
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} failed ({}): {}; log: {}", self.peer, self.status, self.words, self.log.display())
    }
}

/// A child process and the channels to its keeper task, which owns it.
struct Peer {
    /// Its name in messages.
    name: String,
    part: Part,
    log: PathBuf,
    /// Its process id while it runs (only its keeper reaps it), for reading its CPU time
    /// and memory from `/proc`.
    pid: Option<u32>,
    orders: mpsc::UnboundedSender<Order>,
    exit: watch::Receiver<Option<Exit>>,
    /// The strongest signal `up` sent it: dying of it is no failure.
    sent: Option<Order>,
    /// Its failure was reported already.
    reported: bool,
}

impl Peer {
    fn running(&self) -> bool {
        self.exit.borrow().is_none()
    }

    fn order(&mut self, order: Order) {
        if self.running() {
            let _ = self.orders.send(order);
            self.sent = self.sent.max(Some(order));
        }
    }

    async fn exited(&self) {
        let mut exit = self.exit.clone();
        let _ = exit.wait_for(Option::is_some).await;
    }

    /// Why the peer failed: a non-zero status, or a signal `up` did not send. `None` while
    /// it runs, or when it ended well.
    fn failure(&self) -> Option<Failure> {
        let status = match self.exit.borrow().clone()? {
            Ok(status) => status,
            Err(e) => return Some(self.failed(format!("cannot be waited for: {e}"))),
        };
        if status.success() {
            return None;
        }
        let ours = matches!(
            (status.signal(), self.sent),
            (Some(libc::SIGTERM), Some(_)) | (Some(libc::SIGKILL), Some(Order::Kill))
        );
        (!ours).then(|| self.failed(status.to_string()))
    }

    fn failed(&self, status: String) -> Failure {
        Failure { peer: self.name.clone(), status, words: last_words(&self.log), log: self.log.clone() }
    }
}

/// A peer's last words: the last line of its log starting with `error:` (every service
/// prints its failure so), or else its last non-empty line.
fn last_words(log: &Path) -> String {
    // The end of the log is enough, and a long run's log is large.
    const TAIL: u64 = 64 * 1024;
    let mut bytes = Vec::new();
    if let Ok(mut file) = std::fs::File::open(log) {
        let length = file.metadata().map(|m| m.len()).unwrap_or(0);
        let _ = file.seek(std::io::SeekFrom::Start(length.saturating_sub(TAIL)));
        let _ = file.read_to_end(&mut bytes);
    }
    let text = String::from_utf8_lossy(&bytes);
    let clip = |line: &str| {
        let line = line.trim();
        match line.char_indices().nth(400) {
            Some((at, _)) => format!("{}…", &line[..at]),
            None => line.to_owned(),
        }
    };
    if let Some(line) = text.lines().rev().find(|l| l.starts_with("error:")) {
        return clip(line);
    }
    match text.lines().rev().find(|l| !l.trim().is_empty()) {
        Some(line) => format!("its log ends with: {}", clip(line)),
        None => "its log is empty".to_owned(),
    }
}

/// Owns a child: waits for it, signals it on order, and says when it has exited. Only
/// this task reaps the child, so a signal it sends can never reach a recycled pid.
async fn keep(
    mut child: Child,
    mut orders: mpsc::UnboundedReceiver<Order>,
    exit: watch::Sender<Option<Exit>>,
    exits: mpsc::UnboundedSender<usize>,
    index: usize,
) {
    let status = loop {
        tokio::select! {
            status = child.wait() => break status,
            order = orders.recv() => match order {
                Some(Order::Terminate) => {
                    if let Some(pid) = child.id() {
                        sys::terminate(pid);
                    }
                }
                Some(Order::Kill) => {
                    let _ = child.start_kill();
                    break child.wait().await;
                }
                // The fleet was dropped without being stopped (an early error): stop the
                // child politely, then for good.
                None => {
                    if let Some(pid) = child.id() {
                        sys::terminate(pid);
                    }
                    match tokio::time::timeout(GRACE, child.wait()).await {
                        Ok(status) => break status,
                        Err(_) => {
                            let _ = child.start_kill();
                            break child.wait().await;
                        }
                    }
                }
            }
        }
    };
    exit.send_replace(Some(status.map_err(|e| e.to_string())));
    let _ = exits.send(index);
}

/// How a run of the fleet ended.
#[derive(Debug)]
pub enum Ending {
    /// The plant played its ticks and exited 0.
    Finished,
    /// The operator asked, with this signal.
    Interrupted(&'static str),
    /// A peer failed.
    Failed(Failure),
}

/// The processes of a fleet and their keepers: started, watched together, stopped in
/// order. Knows nothing of Zenoh.
struct Crew {
    /// The plant, then the recorder, the leader and the followers.
    peers: Vec<Peer>,
    /// The index of each peer that exits, as it exits.
    exits: mpsc::UnboundedReceiver<usize>,
    exits_tx: mpsc::UnboundedSender<usize>,
}

impl Crew {
    fn new() -> Self {
        let (exits_tx, exits) = mpsc::unbounded_channel();
        Self { peers: Vec::new(), exits, exits_tx }
    }

    /// Starts a peer, its output going to `<label>.log` in `logs`, and its keeper task.
    fn spawn(
        &mut self,
        program: &Path,
        args: &[String],
        label: &str,
        name: &str,
        part: Part,
        logs: &Path,
    ) -> Result<()> {
        let log = logs.join(format!("{label}.log"));
        let out = std::fs::File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
        let err = out.try_clone()?;
        // Spawned from the calling task's thread (the runtime's `block_on` thread for `up`
        // and `bench`), which lives as long as the process: see `sys::die_with_parent`.
        let child = supervised(program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .with_context(|| format!("cannot start {}", program.display()))?;
        let pid = child.id();
        let (orders, orders_rx) = mpsc::unbounded_channel();
        let (exit_tx, exit) = watch::channel(None);
        tokio::spawn(keep(child, orders_rx, exit_tx, self.exits_tx.clone(), self.peers.len()));
        self.peers.push(Peer {
            name: name.to_owned(),
            part,
            log,
            pid,
            orders,
            exit,
            sent: None,
            reported: false,
        });
        Ok(())
    }

    fn plant(&self) -> Option<&Peer> {
        self.peers.iter().find(|p| p.part == Part::Plant)
    }

    /// Waits for the next peer to exit until that ends the run: the plant exiting 0
    /// (finished), or any peer failing. A controller that leaves with status 0 does not
    /// end it. Cancel-safe.
    async fn next_ending(&mut self) -> Ending {
        loop {
            // The crew holds a sender, so the channel never closes.
            let Some(index) = self.exits.recv().await else { return Ending::Finished };
            let peer = &mut self.peers[index];
            if let Some(failure) = peer.failure() {
                peer.reported = true;
                return Ending::Failed(failure);
            }
            if peer.part == Part::Plant {
                return Ending::Finished;
            }
            debug!(peer = %peer.name, "left");
        }
    }

    /// Stops the crew in order (see [`LocalFleet::shut_down`]); `pause` pauses the clock,
    /// and is awaited only when the run did not finish and the plant still runs.
    async fn shut_down(
        &mut self,
        ending: &Ending,
        pause: impl Future<Output = ()>,
        mut hurry: Option<&mut Signals>,
    ) -> Vec<Failure> {
        let of = |part: Part| -> Vec<usize> {
            self.peers.iter().enumerate().filter(|(_, p)| p.part == part).map(|(i, _)| i).collect()
        };
        let mut fleet = of(Part::Plant);
        fleet.extend(of(Part::Controller));
        let recorders = of(Part::Recorder);
        let finished = matches!(ending, Ending::Finished);
        if finished {
            // The controllers leave by themselves once the last clock says the run is
            // finished: a short wait for all of them together.
            self.wait_for(&fleet, GRACE, hurry.as_deref_mut()).await;
        } else if self.plant().is_some_and(Peer::running) {
            pause.await;
        }
        self.stop(&fleet, GRACE, hurry.as_deref_mut()).await;
        if finished {
            // It finishes its file on the run's last clock, by itself.
            self.wait_for(&recorders, GRACE, hurry.as_deref_mut()).await;
        }
        self.stop(&recorders, RECORDER_GRACE, hurry).await;
        let mut late = Vec::new();
        for peer in &mut self.peers {
            if !peer.reported
                && let Some(failure) = peer.failure()
            {
                peer.reported = true;
                late.push(failure);
            }
        }
        late
    }

    /// SIGTERM to every running peer of `which` at once, one common `grace`, then SIGKILL
    /// to whoever is left.
    async fn stop(&mut self, which: &[usize], grace: Duration, hurry: Option<&mut Signals>) {
        let running: Vec<usize> = which.iter().copied().filter(|&i| self.peers[i].running()).collect();
        if running.is_empty() {
            return;
        }
        for &i in &running {
            self.peers[i].order(Order::Terminate);
        }
        if self.wait_for(&running, grace, hurry).await {
            return;
        }
        for &i in &running {
            let peer = &mut self.peers[i];
            if peer.running() {
                let unfinished = if peer.part == Part::Recorder {
                    " (its last file may be unfinished: `flotilla-recorder recover` repairs one)"
                } else {
                    ""
                };
                tell!("warning: {} did not stop after SIGTERM; killed{unfinished}", peer.name);
                peer.order(Order::Kill);
            }
        }
        self.wait_for(&running, REAP, None).await;
    }

    /// Stops every peer at once (a start that failed half-way).
    async fn stop_all(&mut self) {
        let all: Vec<usize> = (0..self.peers.len()).collect();
        self.stop(&all, GRACE, None).await;
    }

    /// Waits until every peer of `which` has exited, for at most `limit`, or until the
    /// operator insists. True when they all did.
    async fn wait_for(&self, which: &[usize], limit: Duration, hurry: Option<&mut Signals>) -> bool {
        let all = async {
            for &i in which {
                self.peers[i].exited().await;
            }
        };
        let insisted = async {
            match hurry {
                Some(signals) => signals.insist().await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            () = all => true,
            () = tokio::time::sleep(limit) => false,
            () = insisted => {
                tell!("signalled again: not waiting any longer");
                false
            }
        }
    }
}

/// Runs `step` of the plant's start, failing at once if the plant exits first (a lost race
/// for the port, say) or after `limit`.
async fn until_plant<T>(plant: &Peer, limit: Duration, step: impl Future<Output = Result<T>>) -> Result<T> {
    tokio::select! {
        result = step => result,
        () = plant.exited() => Err(match plant.failure() {
            Some(failure) => anyhow!("{failure}"),
            None => anyhow!("the plant exited before it came up; log: {}", plant.log.display()),
        }),
        () = tokio::time::sleep(limit) => Err(anyhow!(
            "the plant did not come up within {} s; log: {}",
            limit.as_secs(),
            plant.log.display()
        )),
    }
}

/// The binaries a fleet runs, all found before anything starts.
struct Binaries {
    plant: PathBuf,
    leader: PathBuf,
    follower: PathBuf,
    recorder: Option<PathBuf>,
    live: Option<PathBuf>,
}

/// A local fleet launched as child processes: the plant first, then the controllers.
pub struct LocalFleet {
    /// The plant's endpoint.
    pub endpoint: String,
    /// Where the peers' logs go.
    pub logs: PathBuf,
    keys: FleetKeys,
    /// The watcher: connected to the plant, it sees the plant come up and pauses the clock.
    session: zenoh::Session,
    crew: Crew,
    binaries: Binaries,
    peer_args: Vec<String>,
    /// The followers each follower process hosts: one group per process.
    follower_groups: Vec<Vec<String>>,
    record_dir: Option<PathBuf>,
    /// The live view's arguments (it runs when its binary is in `binaries`).
    live_args: Vec<String>,
    /// The PKI made for this run alone, removed with the fleet (after its peers stopped).
    _throwaway_pki: Option<Throwaway>,
}

/// Up to this many followers, `up` gives each its own process by default.
const ONE_PROCESS_EACH_UP_TO: usize = 32;

/// `ids` in `processes` contiguous groups whose sizes differ by at most one.
fn follower_groups(ids: &[String], processes: usize) -> Vec<Vec<String>> {
    let processes = processes.clamp(1, ids.len().max(1));
    let (base, extra) = (ids.len() / processes, ids.len() % processes);
    let mut groups = Vec::with_capacity(processes);
    let mut start = 0;
    for i in 0..processes {
        let size = base + usize::from(i < extra);
        groups.push(ids[start..start + size].to_vec());
        start += size;
    }
    groups
}

/// A folder made for one run, removed when dropped.
struct Throwaway(PathBuf);

impl Drop for Throwaway {
    fn drop(&mut self) {
        if let Err(e) = std::fs::remove_dir_all(&self.0) {
            debug!(dir = %self.0.display(), error = %e, "cannot remove the run's PKI");
        }
    }
}

/// How the run's links are secured: a PKI folder to use (and whether `up` made it for
/// this run only), or plain TCP.
enum Security {
    Pki { dir: PathBuf, throwaway: bool },
    Insecure,
}

impl Security {
    /// The security of `args`: `--insecure`, `--pki DIR`, or a throwaway PKI made now for
    /// `scenario` where the fleet's other commands look for it.
    fn prepare(args: &UpArgs, scenario: &flotilla_scenario::Scenario) -> Result<Self> {
        if args.insecure {
            return Ok(Self::Insecure);
        }
        if let Some(dir) = &args.pki {
            return Ok(Self::Pki { dir: dir.clone(), throwaway: false });
        }
        let dir = flotilla_fleet::args::local_pki_dir(&args.fleet);
        // A PKI left by an earlier run of this fleet that ended without cleaning up (its
        // port was free, so no `up` of it runs): replaced.
        if dir.exists() {
            std::fs::remove_dir_all(&dir)
                .with_context(|| format!("cannot remove the old PKI {}", dir.display()))?;
        }
        let not_before = std::time::SystemTime::now()
            .checked_sub(Duration::from_secs(3600))
            .unwrap_or(std::time::SystemTime::UNIX_EPOCH);
        flotilla_fleet::security::make_fleet_pki(
            &args.fleet,
            scenario,
            &dir,
            &flotilla_pki::Options::new(not_before),
        )
        .with_context(|| format!("cannot make the run's PKI in {}", dir.display()))?;
        Ok(Self::Pki { dir, throwaway: true })
    }

    fn scheme(&self, transport: flotilla_fleet::args::SecureTransport) -> &'static str {
        match self {
            Self::Pki { .. } => transport.scheme(),
            Self::Insecure => "tcp",
        }
    }

    /// What every peer is given: `--pki DIR` or `--insecure`.
    fn args(&self) -> Vec<String> {
        match self {
            Self::Pki { dir, .. } => vec!["--pki".to_owned(), dir.display().to_string()],
            Self::Insecure => vec!["--insecure".to_owned()],
        }
    }
}

/// Checks that the plant can listen on `port` of 127.0.0.1 in its transport (`scheme`: UDP
/// for QUIC), and picks a free one for 0.
fn check_port(port: u16, scheme: &str) -> Result<u16> {
    match flotilla_fleet::args::bind_loopback_port(port, scheme) {
        Ok(port) => Ok(port),
        Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => bail!(
            "port {port} on 127.0.0.1 is taken (address already in use): give another --port, or --port 0 \
             for any free port"
        ),
        Err(e) => Err(anyhow!(e)).with_context(|| format!("the plant cannot listen on 127.0.0.1:{port}")),
    }
}

/// Checks that the live view will be able to listen on `addr`.
fn check_live_address(addr: std::net::SocketAddr) -> Result<()> {
    match std::net::TcpListener::bind(addr) {
        Ok(_) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => {
            bail!(
                "--live {addr}: the address is taken (address already in use): give another, e.g. --live 127.0.0.1:8766"
            )
        }
        Err(e) => {
            Err(anyhow!(e)).with_context(|| format!("--live {addr}: the live view cannot listen there"))
        }
    }
}

/// Checks that the recorder will be able to write into `dir` (created if missing).
fn check_record_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the record folder {}", dir.display()))?;
    flotilla_fleet::recorder::probe_writable(dir, "recorder")
}

impl LocalFleet {
    /// Checks what can be checked before anything starts (the scenario, the binaries, the
    /// port, the record and log folders), starts the plant of `args` and waits until its
    /// liveliness token is there. The controllers follow with [`LocalFleet::controllers`].
    pub async fn plant(args: &UpArgs) -> Result<(Self, flotilla_core::sim::SimConfig, String)> {
        let scenario_arg = match (&args.scenario, &args.scenario_flag, &args.preset) {
            (Some(path), _, _) => path.display().to_string(),
            (None, Some(given), _) => given.clone(),
            (None, None, Some(name)) => format!("preset:{name}"),
            (None, None, None) => bail!("give a scenario file, --scenario FILE|preset:NAME or --preset NAME"),
        };
        let method = match args.method.as_str() {
            "stable-tracking" => Method::StableTracking,
            "ekf" => Method::Ekf,
            other => bail!("unknown method `{other}`: use stable-tracking or ekf"),
        };
        let run_args = RunArgs { scenario: scenario_arg.clone(), method, level: args.level, run: args.run };
        let (scenario, config) = run_args.load()?;
        let keys = FleetKeys::new(&args.fleet).map_err(anyhow::Error::msg)?;
        let binaries = Binaries {
            plant: sibling("flotilla-plant")?,
            leader: sibling("flotilla-leader")?,
            follower: sibling("flotilla-follower")?,
            recorder: if args.no_record { None } else { Some(sibling("flotilla-recorder")?) },
            live: if args.live.is_some() { Some(sibling("flotilla-live")?) } else { None },
        };
        let scheme = if args.insecure { "tcp" } else { args.transport.scheme() };
        let port = check_port(args.port, scheme)?;
        if let Some(addr) = args.live {
            check_live_address(addr)?;
        }
        let record_dir = (!args.no_record).then(|| args.record_dir.clone());
        if let Some(dir) = &record_dir {
            check_record_dir(dir)?;
        }
        let logs = match &args.log_dir {
            Some(d) => d.clone(),
            None => std::env::temp_dir().join(format!("flotilla-{}-{}", args.fleet, std::process::id())),
        };
        std::fs::create_dir_all(&logs)
            .with_context(|| format!("cannot create the log folder {}", logs.display()))?;
        // Last of the checks, as it writes: the PKI (made now, unless given or insecure).
        let security = Security::prepare(args, &scenario)?;
        let throwaway_pki = match &security {
            Security::Pki { dir, throwaway: true } => Some(Throwaway(dir.clone())),
            _ => None,
        };
        let endpoint = format!("{}/127.0.0.1:{port}", security.scheme(args.transport));

        let mut common =
            vec!["--fleet".to_owned(), args.fleet.clone(), "--scenario".to_owned(), scenario_arg];
        common.extend([
            "--method".to_owned(),
            args.method.clone(),
            "--level".to_owned(),
            args.level.to_string(),
        ]);
        common.extend(["--run".to_owned(), args.run.to_string()]);
        common.extend(security.args());
        let mut plant_args = common.clone();
        plant_args.extend(["--listen".to_owned(), endpoint.clone(), "--mode".to_owned(), args.mode.clone()]);
        if let Some(t) = args.ticks {
            plant_args.extend(["--ticks".to_owned(), t.to_string()]);
        }
        if !args.no_record {
            plant_args.push("--wait-for-recorder".to_owned());
        }
        // The live view takes the run from the plant: the fleet, its security and the link.
        let mut live_args = vec!["--fleet".to_owned(), args.fleet.clone()];
        live_args.extend(security.args());
        live_args.extend(["--connect".to_owned(), endpoint.clone()]);
        if let Some(addr) = args.live {
            live_args.extend(["--bind".to_owned(), addr.to_string()]);
        }
        let mut peer_args = common;
        peer_args.extend(["--connect".to_owned(), endpoint.clone()]);
        let watcher = CommonArgs {
            fleet: args.fleet.clone(),
            zenoh_config: None,
            connect: vec![endpoint.clone()],
            listen: vec![],
            multicast_scouting: false,
            lease_ms: 1000,
            // A client of the plant: the plant forwards it every sample of the run, whatever
            // links the other peers have made yet (a peer would see a follower's samples only
            // once it has its own link to that follower).
            zenoh_mode: flotilla_fleet::args::ZenohMode::Client,
            pki: match &security {
                Security::Pki { dir, .. } => Some(dir.clone()),
                Security::Insecure => None,
            },
            insecure: matches!(security, Security::Insecure),
        };
        let follower_ids: Vec<String> =
            config.formation.followers().iter().map(|s| s.id.to_string()).collect();
        let processes = match (args.one_process, args.follower_processes) {
            (true, _) => 1,
            (false, Some(k)) if k == 0 || k > follower_ids.len() => {
                bail!("--follower-processes {k}: give 1 to {} (the scenario's followers)", follower_ids.len())
            }
            (false, Some(k)) => k,
            (false, None) if follower_ids.len() <= ONE_PROCESS_EACH_UP_TO => follower_ids.len(),
            (false, None) => {
                std::thread::available_parallelism().map_or(2, usize::from).min(follower_ids.len())
            }
        };
        let follower_groups = follower_groups(&follower_ids, processes);

        let mut crew = Crew::new();
        crew.spawn(&binaries.plant, &plant_args, "plant", "the plant", Part::Plant, &logs)?;
        // The plant may not listen yet: the session connects when it does (it retries).
        let opened = match crew.plant() {
            Some(plant) => {
                // A client's session opens only once the plant listens: ask again until it
                // does (or the plant exits, or the start times out).
                let open = async {
                    loop {
                        match watcher.open(&flotilla_pki::Identity::operator()).await {
                            Ok(session) => break Ok::<_, anyhow::Error>(session),
                            Err(e) => debug!("the plant does not listen yet: {e:#}"),
                        }
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                };
                until_plant(plant, PLANT_START, open).await
            }
            None => Err(anyhow!("the plant did not start")),
        };
        let session = match opened {
            Ok(session) => session,
            Err(e) => {
                crew.stop_all().await;
                return Err(e);
            }
        };
        let mut fleet = Self {
            endpoint,
            logs,
            keys,
            session,
            crew,
            binaries,
            peer_args,
            follower_groups,
            record_dir,
            live_args,
            _throwaway_pki: throwaway_pki,
        };
        // "Up" means the plant's liveliness token is there, not merely a process started.
        let alive = match fleet.crew.plant() {
            Some(plant) => until_plant(plant, PLANT_START, fleet.plant_alive()).await,
            None => Err(anyhow!("the plant did not start")),
        };
        if let Err(e) = alive {
            fleet.crew.stop_all().await;
            return Err(e);
        }
        Ok((fleet, config, scenario.name))
    }

    /// Waits for the plant's liveliness token.
    async fn plant_alive(&self) -> Result<()> {
        let alive = self
            .session
            .liveliness()
            .declare_subscriber(self.keys.alive(Role::Plant, "plant"))
            .history(true)
            .await
            .map_err(|e| anyhow!("liveliness subscriber: {e}"))?;
        loop {
            let sample = alive.recv_async().await.map_err(|e| anyhow!("liveliness subscriber: {e}"))?;
            if sample.kind() == zenoh::sample::SampleKind::Put {
                return Ok(());
            }
        }
    }

    /// The watcher session, connected to the plant.
    #[must_use]
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// The fleet's running processes as (label, pid), in start order: the label is the
    /// peer's log name — `plant`, `recorder`, `leader`, and for the followers an id (one
    /// process each), `followers` (one process) or `followers-K` (process K).
    #[must_use]
    pub fn processes(&self) -> Vec<(String, u32)> {
        self.crew
            .peers
            .iter()
            .filter(|p| p.running())
            .filter_map(|p| {
                let label = p.log.file_stem()?.to_string_lossy().into_owned();
                Some((label, p.pid?))
            })
            .collect()
    }

    /// Starts the recorder (unless disabled), the leader and the followers. The recorder
    /// comes first so the plant waits for it from tick 0.
    pub fn controllers(&mut self) -> Result<()> {
        let logs = &self.logs;
        if let (Some(dir), Some(recorder)) = (&self.record_dir, &self.binaries.recorder) {
            let mut a = vec!["record".to_owned()];
            a.extend(self.peer_args.iter().cloned());
            a.extend(["--out".to_owned(), dir.display().to_string()]);
            self.crew.spawn(recorder, &a, "recorder", "the recorder", Part::Recorder, logs)?;
        }
        if let Some(live) = &self.binaries.live {
            self.crew.spawn(live, &self.live_args, "live", "the live view", Part::Controller, logs)?;
        }
        let (leader, follower) = (&self.binaries.leader, &self.binaries.follower);
        self.crew.spawn(leader, &self.peer_args, "leader", "the leader", Part::Controller, logs)?;
        let processes = self.follower_groups.len();
        for (i, group) in self.follower_groups.iter().enumerate() {
            let mut a = self.peer_args.clone();
            let (log, name) = match group.as_slice() {
                [id] => (id.clone(), format!("follower {id}")),
                _ if processes == 1 => ("followers".to_owned(), "the followers (one process)".to_owned()),
                [first, .., last] => {
                    (format!("followers-{}", i + 1), format!("followers {first}…{last} (process {})", i + 1))
                }
                [] => continue,
            };
            if processes == 1 && group.len() > 1 {
                a.push("--all".to_owned());
            } else {
                a.extend(["--id".to_owned(), group.join(",")]);
            }
            self.crew.spawn(follower, &a, &log, &name, Part::Controller, logs)?;
        }
        Ok(())
    }

    /// Waits until the run ends: the plant exiting 0 (finished), or any peer failing.
    /// Cancel-safe.
    pub async fn next_ending(&mut self) -> Ending {
        self.crew.next_ending().await
    }

    /// Runs the fleet to its end and stops it: the first failure as an error.
    pub async fn finish(&mut self) -> Result<()> {
        let ending = self.next_ending().await;
        let late = self.shut_down(&ending, None).await;
        match ending {
            Ending::Failed(failure) => Err(anyhow!("{failure}")),
            _ => late.into_iter().next().map_or(Ok(()), |f| Err(anyhow!("{f}"))),
        }
    }

    /// Stops the fleet in order, in a few seconds:
    /// 1. after a finished run the controllers leave by themselves (they are waited for
    ///    together, briefly); otherwise the clock is paused first, so nothing moves while
    ///    peers leave;
    /// 2. the plant and the controllers get SIGTERM together and one short grace, then
    ///    SIGKILL;
    /// 3. the recorder last, so it holds the whole run: SIGTERM makes it finish its file;
    ///    it has a longer grace.
    ///
    /// `hurry` (the operator signalling again) cuts the graces short. Returns the failures
    /// seen while stopping, not reported before.
    pub async fn shut_down(&mut self, ending: &Ending, hurry: Option<&mut Signals>) -> Vec<Failure> {
        let (session, keys) = (&self.session, &self.keys);
        self.crew.shut_down(ending, pause(session, keys), hurry).await
    }
}

/// Pauses the clock through the plant's `control/stop`.
async fn pause(session: &zenoh::Session, keys: &FleetKeys) {
    let key = format!("{}/stop", keys.control());
    match session.get(&key).timeout(PAUSE_TIMEOUT).await {
        Ok(replies) => {
            if tokio::time::timeout(PAUSE_TIMEOUT, replies.recv_async()).await.is_err() {
                debug!("the plant did not confirm the pause");
            }
        }
        Err(e) => debug!("cannot pause the clock: {e}"),
    }
}

/// Runs `flotilla up`.
pub async fn run(args: UpArgs) -> Result<()> {
    // Taken before anything starts, so no signal meets its default action (dying at once,
    // leaving the fleet behind); one arriving during the start is handled once it is done.
    let mut signals = Signals::new()?;
    let (mut fleet, config, scenario_name) = LocalFleet::plant(&args).await?;
    let keys = FleetKeys::new(&args.fleet).map_err(anyhow::Error::msg)?;
    // The watcher joins before the controllers, so no error sample of the run is missed.
    let session = fleet.session().clone();
    let stats: Arc<Mutex<BTreeMap<String, ErrorStats>>> = Arc::default();
    let s = Arc::clone(&stats);
    // Every follower's error key, declared: see `flotilla_fleet::wire::declare_route`.
    let follower_ids = config.formation.followers().iter().map(|f| f.id.as_str());
    // Only a speed-up: the fleet is up already, so a failure here stops nothing.
    let _routes = flotilla_fleet::wire::declare_robot_routes(&session, &keys, follower_ids, &["error"])
        .await
        .unwrap_or_else(|e| {
            debug!("the watcher's routes: {e:#}");
            Vec::new()
        });
    let errors = session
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
        .map_err(|e| anyhow!("{e}"));
    let progress = Arc::new(Mutex::new(None::<ClockTick>));
    let p = Arc::clone(&progress);
    let clock = session
        .declare_subscriber(keys.clock())
        .callback(move |sample| {
            if let Some(c) = flotilla_fleet::wire::decode_clock(&sample) {
                *p.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(c);
            }
        })
        .await
        .map_err(|e| anyhow!("{e}"));
    // A signal that came while the plant started stops it before anything else starts.
    let pending = signals.pending().await;
    let started = match (errors, clock) {
        (Ok(errors), Ok(clock)) if pending.is_none() => fleet.controllers().map(|()| Some((errors, clock))),
        (Ok(_), Ok(_)) => Ok(None),
        (Err(e), _) | (_, Err(e)) => Err(e),
    };
    // The subscribers live until the fleet has stopped: the last ticks' samples count.
    let (ending, _subscribers) = match started {
        Ok(Some(subscribers)) => {
            say!(
                "fleet `{}` up: scenario `{scenario_name}`, {} followers, {} mode, plant on {}; logs in {}",
                args.fleet,
                config.formation.followers().len(),
                args.mode,
                fleet.endpoint,
                fleet.logs.display()
            );
            if !args.no_record {
                say!(
                    "recording to {}/ (open it in Foxglove with deploy/foxglove/flotilla-layout.json)",
                    args.record_dir.display()
                );
            }
            if let Some(addr) = args.live {
                say!("live in Foxglove: Open connection → Foxglove WebSocket → ws://{addr}");
            }
            (supervise(&mut fleet, &mut signals, &progress).await, Some(subscribers))
        }
        Ok(None) => (Ending::Interrupted(pending.unwrap_or("a signal")), None),
        Err(e) => {
            // Stopped as for an interrupt (the clock paused first), then the error.
            for failure in fleet.shut_down(&Ending::Interrupted("error"), None).await {
                tell!("error: {failure}");
            }
            return Err(e);
        }
    };
    match &ending {
        Ending::Finished => {}
        Ending::Interrupted(name) => tell!("{name}: stopping the fleet"),
        Ending::Failed(failure) => tell!("error: {failure}\nstopping the fleet"),
    }
    let late = fleet.shut_down(&ending, Some(&mut signals)).await;
    for failure in &late {
        tell!("error: {failure}");
    }

    print_rms(&stats, &args);
    if let Ending::Failed(f) = &ending {
        bail!("the fleet was stopped because {} failed ({})", f.peer, f.status);
    }
    if let Some(f) = late.first() {
        bail!("{} failed ({}) while the fleet stopped", f.peer, f.status);
    }
    Ok(())
}

/// Watches the running fleet until it ends, printing its progress every 5 s.
async fn supervise(
    fleet: &mut LocalFleet,
    signals: &mut Signals,
    progress: &Mutex<Option<ClockTick>>,
) -> Ending {
    let mut report = tokio::time::interval(Duration::from_secs(5));
    loop {
        tokio::select! {
            ending = fleet.next_ending() => return ending,
            name = signals.recv() => {
                info!(signal = name, "interrupted");
                return Ending::Interrupted(name);
            }
            _ = report.tick() => {
                if let Some(c) = *progress.lock().unwrap_or_else(std::sync::PoisonError::into_inner) {
                    if c.total_ticks > 0 {
                        say!("tick {}/{} (t = {:.1} s)", c.tick, c.total_ticks, c.sim_time.as_secs_f64());
                    } else {
                        say!("tick {} (t = {:.1} s)", c.tick, c.sim_time.as_secs_f64());
                    }
                }
            }
        }
    }
}

fn print_rms(stats: &Mutex<BTreeMap<String, ErrorStats>>, args: &UpArgs) {
    let stats = stats.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    if stats.is_empty() {
        say!("\nno tracking error samples were received: no RMS error to report");
        return;
    }
    say!("\nRMS tracking error per follower ({} method, noise level {}):", args.method, args.level);
    say!("{:<10} {:>8} {:>12} {:>12} {:>10}", "follower", "samples", "x (m)", "y (m)", "θ (°)");
    let mut all = ErrorStats::default();
    for s in stats.values() {
        all.merge(s);
    }
    // f2 before f10; a large fleet shows its worst followers, not a thousand lines.
    let mut rows: Vec<(&String, &ErrorStats)> = stats.iter().collect();
    rows.sort_by_key(|(id, _)| natural_key(id));
    let shown = if rows.len() > TABLE_ROWS_ALL_UP_TO {
        let position_rms = |s: &ErrorStats| {
            let r = s.rms();
            r.x.hypot(r.y)
        };
        rows.sort_by(|a, b| {
            position_rms(b.1).total_cmp(&position_rms(a.1)).then(natural_key(a.0).cmp(&natural_key(b.0)))
        });
        rows.truncate(TABLE_WORST_ROWS);
        say!(
            "({} followers: the {TABLE_WORST_ROWS} with the largest position error; every one: flotilla-analysis report on the recording)",
            stats.len()
        );
        rows
    } else {
        rows
    };
    for (id, s) in shown {
        let r = s.rms();
        say!("{id:<10} {:>8} {:>12.4e} {:>12.4e} {:>10.4}", s.count(), r.x, r.y, r.theta_deg);
    }
    let r = all.rms();
    say!("{:<10} {:>8} {:>12.4e} {:>12.4e} {:>10.4}", "all", all.count(), r.x, r.y, r.theta_deg);
}

/// Up to this many followers, the final table lists every one.
const TABLE_ROWS_ALL_UP_TO: usize = 20;
/// Beyond, it lists this many: the worst.
const TABLE_WORST_ROWS: usize = 10;

/// Orders ids as a person would: `f2` before `f10` (the text before the trailing digits,
/// then their value).
fn natural_key(id: &str) -> (&str, u64, &str) {
    let digits = id.len() - id.bytes().rev().take_while(u8::is_ascii_digit).count();
    let (stem, number) = id.split_at(digits);
    (stem, number.parse().unwrap_or(0), id)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // test: a panic is the failure report
mod tests {
    use std::time::Instant;

    use super::*;

    #[test]
    fn ids_sort_as_a_person_reads_them() {
        let mut ids = vec!["f10", "f2", "leader", "f1", "g3", "f"];
        ids.sort_by_key(|id| natural_key(id));
        assert_eq!(ids, ["f", "f1", "f2", "f10", "g3", "leader"]);
    }

    #[test]
    fn followers_are_spread_over_processes_in_contiguous_balanced_groups() {
        let ids: Vec<String> = (1..=10).map(|k| format!("f{k}")).collect();
        let sizes = |k| follower_groups(&ids, k).iter().map(Vec::len).collect::<Vec<_>>();
        assert_eq!(sizes(1), [10]);
        assert_eq!(sizes(3), [4, 3, 3]);
        assert_eq!(sizes(10), [1; 10]);
        assert_eq!(follower_groups(&ids, 3).concat(), ids, "every follower once, in order");
        assert_eq!(sizes(40), [1; 10], "never an empty process");
    }

    /// A stand-in peer: `sh -c script`, logging into `dir`.
    fn sh(crew: &mut Crew, dir: &Path, label: &str, part: Part, script: &str) {
        let args = ["-c".to_owned(), script.to_owned()];
        crew.spawn(Path::new("/bin/sh"), &args, label, label, part, dir).unwrap();
    }

    /// A peer that notes in `order` when SIGTERM reaches it, after `delay` seconds.
    fn polite(name: &str, order: &Path, delay: &str) -> String {
        format!(
            "trap 'sleep {delay}; echo {name} >> {}; exit 0' TERM; while :; do sleep 0.02; done",
            order.display()
        )
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_plant_failing_to_start_is_reported_at_once_with_its_error_line() {
        let dir = tempfile::tempdir().unwrap();
        let mut crew = Crew::new();
        let script = "echo 'WARN zenoh: Unable to open listener'; \
                      echo 'error: cannot open zenoh session: Address already in use (os error 98)' >&2; \
                      echo 'bye'; exit 1";
        sh(&mut crew, dir.path(), "plant", Part::Plant, script);
        let started = Instant::now();
        let never = std::future::pending::<Result<()>>();
        let err = until_plant(crew.plant().unwrap(), Duration::from_secs(30), never).await.unwrap_err();
        assert!(started.elapsed() < Duration::from_secs(5), "{:?}", started.elapsed());
        let text = err.to_string();
        assert!(
            text.starts_with(
                "plant failed (exit status: 1): error: cannot open zenoh session: Address already in use"
            ),
            "{text}"
        );
        assert!(text.ends_with(&format!("log: {}", dir.path().join("plant.log").display())), "{text}");
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_failing_controller_ends_the_run_and_one_leaving_well_does_not() {
        let dir = tempfile::tempdir().unwrap();
        let order = dir.path().join("order");
        let mut crew = Crew::new();
        sh(&mut crew, dir.path(), "plant", Part::Plant, &polite("plant", &order, "0"));
        sh(&mut crew, dir.path(), "leaver", Part::Controller, "exit 0");
        sh(&mut crew, dir.path(), "f1", Part::Controller, "echo 'following'; sleep 0.3; kill -9 $$");
        let started = Instant::now();
        let Ending::Failed(failure) = crew.next_ending().await else { panic!("not a failure") };
        assert_eq!(failure.peer, "f1");
        assert_eq!(failure.status, "signal: 9 (SIGKILL)");
        assert_eq!(failure.words, "its log ends with: following");
        let paused = Arc::new(Mutex::new(false));
        let p = Arc::clone(&paused);
        let late =
            crew.shut_down(&Ending::Failed(failure), async move { *p.lock().unwrap() = true }, None).await;
        assert!(late.is_empty(), "{late:?}");
        assert!(*paused.lock().unwrap(), "the clock is paused before the plant is stopped");
        assert!(crew.peers.iter().all(|p| !p.running()));
        assert!(started.elapsed() < Duration::from_secs(3), "{:?}", started.elapsed());
        assert_eq!(std::fs::read_to_string(&order).unwrap(), "plant\n");
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn the_plant_and_controllers_stop_together_and_the_recorder_last() {
        let dir = tempfile::tempdir().unwrap();
        let order = dir.path().join("order");
        let mut crew = Crew::new();
        // Each takes 1 s to leave: one after the other they would take 3 s.
        sh(&mut crew, dir.path(), "plant", Part::Plant, &polite("plant", &order, "1"));
        sh(&mut crew, dir.path(), "recorder", Part::Recorder, &polite("recorder", &order, "0"));
        sh(&mut crew, dir.path(), "leader", Part::Controller, &polite("leader", &order, "1"));
        sh(&mut crew, dir.path(), "f1", Part::Controller, &polite("f1", &order, "1"));
        // Let the shells set their traps.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let started = Instant::now();
        let late = crew.shut_down(&Ending::Interrupted("SIGTERM"), async {}, None).await;
        let took = started.elapsed();
        assert!(late.is_empty(), "{late:?}");
        assert!(took < Duration::from_millis(2500), "stopped together, not in turn: {took:?}");
        let lines: Vec<String> =
            std::fs::read_to_string(&order).unwrap().lines().map(str::to_owned).collect();
        assert_eq!(lines.len(), 4, "{lines:?}");
        assert_eq!(lines[3], "recorder", "the recorder stops last: {lines:?}");
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_peer_deaf_to_sigterm_is_killed_after_the_grace_and_that_is_no_failure() {
        let dir = tempfile::tempdir().unwrap();
        let mut crew = Crew::new();
        sh(&mut crew, dir.path(), "plant", Part::Plant, "trap '' TERM; while :; do sleep 0.02; done");
        tokio::time::sleep(Duration::from_millis(300)).await;
        let started = Instant::now();
        let late = crew.shut_down(&Ending::Interrupted("SIGINT"), async {}, None).await;
        let took = started.elapsed();
        assert!(late.is_empty(), "{late:?}");
        assert!(!crew.peers[0].running());
        assert!(took >= GRACE && took < GRACE + Duration::from_secs(3), "{took:?}");
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_finished_run_lets_peers_leave_and_reports_a_late_failure() {
        let dir = tempfile::tempdir().unwrap();
        let mut crew = Crew::new();
        sh(&mut crew, dir.path(), "plant", Part::Plant, "exit 0");
        sh(&mut crew, dir.path(), "leader", Part::Controller, "sleep 0.2; exit 0");
        sh(
            &mut crew,
            dir.path(),
            "recorder",
            Part::Recorder,
            "sleep 0.4; echo 'error: disk full' >&2; exit 1",
        );
        let ending = crew.next_ending().await;
        assert!(matches!(ending, Ending::Finished), "{ending:?}");
        let started = Instant::now();
        let late = crew.shut_down(&ending, async { panic!("a finished run is not paused") }, None).await;
        assert!(started.elapsed() < Duration::from_secs(2), "{:?}", started.elapsed());
        assert_eq!(late.len(), 1, "{late:?}");
        assert_eq!(
            late[0].to_string().split("; log:").next().unwrap(),
            "recorder failed (exit status: 1): error: disk full"
        );
    }

    #[test]
    fn last_words_prefer_the_error_line() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("x.log");
        std::fs::write(&log, "INFO start\nerror: first\nerror: --out /x/y: Not a directory\nINFO after\n\n")
            .unwrap();
        assert_eq!(last_words(&log), "error: --out /x/y: Not a directory");
        std::fs::write(&log, "INFO start\n  INFO last  \n\n").unwrap();
        assert_eq!(last_words(&log), "its log ends with: INFO last");
        std::fs::write(&log, "").unwrap();
        assert_eq!(last_words(&log), "its log is empty");
        assert_eq!(last_words(&dir.path().join("missing.log")), "its log is empty");
    }

    #[test]
    fn a_taken_port_is_named_with_the_cause() {
        let taken = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = taken.local_addr().unwrap().port();
        let err = check_port(port, "quic").unwrap_err().to_string();
        assert!(
            err.contains(&format!("port {port} on 127.0.0.1 is taken (address already in use)")),
            "{err}"
        );
        assert_ne!(check_port(0, "quic").unwrap(), 0);
        assert_ne!(check_port(0, "tcp").unwrap(), 0);
    }
}
