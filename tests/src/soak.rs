//! The soak (issue 16, items 3 and 4), for `tests/fleet_soak.rs`: the compose fleet in real
//! time under a seeded schedule of faults for minutes on end, and the accounting after it.
//!
//! - [`Settings`]: length, seed and output folder, from `FLOTILLA_SOAK_*`.
//! - [`Schedule`]: the faults a seed gives, in rounds (each round every kind once, in a
//!   seeded order, with seeded targets, lengths and quiet gaps), and the formation changes.
//! - [`run`]: injects them one after the other — SIGKILL of a container's main process
//!   (so `restart: on-failure` restarts it), `docker network disconnect`, a `tbf` rate
//!   limit in a container's network namespace, `flotilla formation set` — and measures
//!   each recovery, while [`RssSampler`] reads every service's resident memory.
//! - [`check_recordings`]: every MCAP file read back by the independent reader (a file cut
//!   by a recorder's SIGKILL first repaired by `flotilla-recorder recover`), every sequence
//!   gap located by tick, and compared with the file's own `flotilla.gaps` record.
//! - [`Outcome`]: the rules the test asserts, the JSON and Markdown report, the CSVs and
//!   the RSS figure (a hand-written SVG: no figure of `flotilla-figures` plots memory
//!   against time).
//!
//! Faults never overlap: each waits for the fleet to recover (or for [`RECOVERY_TIMEOUT`])
//! before the next, so every event, loss and recovery time belongs to one fault.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use flotilla_proto::{decode, v1};

use crate::compose::{
    ComposeFleet, FOLLOWERS, FORMED, Observed, docker, host_flotilla, image_profile, lift_egress,
    limit_egress, run_text,
};
use crate::workspace_root;

/// Length of the soak when `FLOTILLA_SOAK_MINUTES` is unset: the test script's short run.
pub const DEFAULT_MINUTES: f64 = 2.0;
/// Seed of the schedule when `FLOTILLA_SOAK_SEED` is unset (the issue's number).
pub const DEFAULT_SEED: u64 = 16;
/// How often every service's resident memory is read.
pub const RSS_EVERY: Duration = Duration::from_secs(10);
/// From the soak's start until the memory baseline is taken: the processes have opened
/// their links, filled their buffers, the recorder has rotated once and the first faults
/// (a link cut among them) have raised each queue to its high-water mark.
pub const WARM_UP: Duration = Duration::from_secs(60);
/// A formation change every this long.
pub const FORMATION_EVERY: Duration = Duration::from_secs(60);
/// Longest wait for the fleet to recover from one fault before the soak goes on (and the
/// fault counts as not recovered).
pub const RECOVERY_TIMEOUT: Duration = Duration::from_secs(90);
/// How long the formation must hold, every follower within [`FORMED`], to count as back.
pub const FORMED_HOLD: Duration = Duration::from_secs(2);
/// The recorder's rotation period in the soak (`FLOTILLA_ROTATE_SECONDS`): short, so the
/// two-minute run rotates too; the rotation code is the same at the compose default.
pub const ROTATE_SECONDS: u64 = 60;
/// A file may span its rotation period plus this much log time (the sample that closes a
/// file is the first past the period; chunks close every second).
pub const ROTATE_SLACK_S: f64 = 2.0;
/// Memory a service may add over its warm-up RSS by the end: the larger of this and
/// [`RSS_GROWTH_FRACTION`] of the warm-up RSS. One link cut raises a follower's RSS by up to
/// about 17 MiB once (zenoh's queues for the lost link, kept by the allocator; measured in
/// the soak): a service that outgrows that by the end has a leak, not a high-water mark.
pub const RSS_GROWTH_MIB: f64 = 24.0;
/// See [`RSS_GROWTH_MIB`].
pub const RSS_GROWTH_FRACTION: f64 = 0.5;
/// Ticks after a fault's recovery still counted as that fault's (a gap is seen by the
/// recorder at the first sample after it: within a second of the link's return).
pub const GAP_SLACK_TICKS: u64 = 100;

/// Every long-running service of the compose file, in the order reports list them.
pub const SERVICES: [&str; 8] =
    ["plant", "leader", "follower-f1", "follower-f2", "follower-f3", "recorder", "analysis", "live"];

/// What the soak is asked to do.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// How long faults are injected (the bring-up and the checks after come on top).
    pub minutes: f64,
    /// The schedule's seed.
    pub seed: u64,
    /// Where the report, CSVs, figure and repaired recordings go.
    pub out: PathBuf,
}

impl Settings {
    /// `FLOTILLA_SOAK_MINUTES` (default [`DEFAULT_MINUTES`]), `FLOTILLA_SOAK_SEED` (default
    /// [`DEFAULT_SEED`]), `FLOTILLA_SOAK_OUT` (default `target/soak/latest`).
    ///
    /// # Panics
    /// When a value given does not parse, or the length is not positive.
    #[must_use]
    pub fn from_env() -> Self {
        let minutes = match std::env::var("FLOTILLA_SOAK_MINUTES") {
            Ok(v) => v.trim().parse::<f64>().unwrap_or_else(|e| panic!("FLOTILLA_SOAK_MINUTES={v}: {e}")),
            Err(_) => DEFAULT_MINUTES,
        };
        assert!(
            minutes.is_finite() && minutes > 0.0,
            "FLOTILLA_SOAK_MINUTES must be a positive number of minutes, got {minutes}"
        );
        let seed = match std::env::var("FLOTILLA_SOAK_SEED") {
            Ok(v) => v.trim().parse::<u64>().unwrap_or_else(|e| panic!("FLOTILLA_SOAK_SEED={v}: {e}")),
            Err(_) => DEFAULT_SEED,
        };
        let out = std::env::var_os("FLOTILLA_SOAK_OUT")
            .map_or_else(|| workspace_root().join("target/soak/latest"), PathBuf::from);
        Self { minutes, seed, out }
    }

    /// How long faults are injected.
    #[must_use]
    pub fn duration(&self) -> Duration {
        Duration::from_secs_f64(self.minutes * 60.0)
    }

    /// The command that repeats this soak.
    #[must_use]
    pub fn reproduce(&self) -> String {
        format!("FLOTILLA_SOAK_SEED={} scripts/soak.sh {}", self.seed, self.minutes)
    }
}

/// The checkout the soak ran from: `git rev-parse --short HEAD`, with "+ uncommitted
/// changes" when tracked files differ from it (the binaries are built from the work tree).
#[must_use]
pub fn revision() -> String {
    let git = |args: &[&str]| {
        output_within(Command::new("git").arg("-C").arg(workspace_root()).args(args), Duration::from_secs(10))
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
    };
    match (git(&["rev-parse", "--short", "HEAD"]), git(&["status", "--porcelain", "--untracked-files=no"])) {
        (Some(head), Some(changes)) if !changes.is_empty() => format!("{head} + uncommitted changes"),
        (Some(head), _) => head,
        (None, _) => "unknown (no git)".to_owned(),
    }
}

/// The schedule's seeded draws: the test kit's SplitMix64 (`flotilla_testkit::FuzzRng`),
/// the same draws on every machine, which is all a schedule needs.
#[derive(Debug, Clone)]
pub struct Rng(flotilla_testkit::FuzzRng);

impl Rng {
    /// A generator seeded with `seed`.
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self(flotilla_testkit::FuzzRng::new(seed))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// A whole number in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        // The modulo bias is below 2⁻⁵⁰ for the handful of choices drawn here.
        usize::try_from(self.next_u64() % n.max(1) as u64).unwrap_or(0)
    }

    /// A number in `[lo, hi)`.
    pub fn between(&mut self, lo: f64, hi: f64) -> f64 {
        // The top 53 bits: every double in [0, 1) of that spacing, equally likely.
        let unit = (self.next_u64() >> 11) as f64 / (1_u64 << 53) as f64;
        lo + (hi - lo) * unit
    }

    /// Shuffles `items` in place (Fisher–Yates).
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            items.swap(i, self.below(i + 1));
        }
    }
}

/// What a fault does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum FaultKind {
    /// SIGKILL of a follower's process.
    KillFollower,
    /// SIGKILL of the fleet leader's controller.
    KillLeader,
    /// SIGKILL of the recorder.
    KillRecorder,
    /// SIGKILL of the live analysis.
    KillAnalysis,
    /// A follower's container off the fleet's network for a few seconds.
    LinkCut,
    /// A follower's outgoing link limited by a token bucket (`tc … tbf`) for a while.
    BandwidthLimit,
    /// A new formation from the host (`flotilla formation set`), every minute.
    FormationChange,
}

impl FaultKind {
    /// The kinds the schedule draws at random (formation changes come by the clock).
    pub const RANDOM: [FaultKind; 6] = [
        FaultKind::KillFollower,
        FaultKind::KillLeader,
        FaultKind::KillRecorder,
        FaultKind::KillAnalysis,
        FaultKind::LinkCut,
        FaultKind::BandwidthLimit,
    ];

    /// Every kind, in report order.
    pub const ALL: [FaultKind; 7] = [
        FaultKind::KillFollower,
        FaultKind::KillLeader,
        FaultKind::KillRecorder,
        FaultKind::KillAnalysis,
        FaultKind::LinkCut,
        FaultKind::BandwidthLimit,
        FaultKind::FormationChange,
    ];

    /// Its name in logs and reports.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            FaultKind::KillFollower => "kill-follower",
            FaultKind::KillLeader => "kill-leader",
            FaultKind::KillRecorder => "kill-recorder",
            FaultKind::KillAnalysis => "kill-analysis",
            FaultKind::LinkCut => "link-cut",
            FaultKind::BandwidthLimit => "bandwidth-limit",
            FaultKind::FormationChange => "formation-change",
        }
    }

    /// Whether it is a SIGKILL of a process.
    #[must_use]
    pub fn is_kill(self) -> bool {
        matches!(
            self,
            FaultKind::KillFollower
                | FaultKind::KillLeader
                | FaultKind::KillRecorder
                | FaultKind::KillAnalysis
        )
    }

    /// Whether the design says the recording loses no sample to it: a restarted publisher
    /// numbers its messages from 0 again (a restart, not a gap), a restarted recorder starts
    /// a new file, a formation change is a message like any other. Only a degraded link
    /// may drop samples in real time, and those are counted.
    #[must_use]
    pub fn lossless(self) -> bool {
        !matches!(self, FaultKind::LinkCut | FaultKind::BandwidthLimit)
    }

    /// The events (`kind subject`) the plant must publish for this fault on `subject`.
    ///
    /// Not peer-left / peer-joined of a killed peer: Docker restarts a process within about
    /// a second, the old token vanishes a lease (1 s) after the kill, and a new one within
    /// the plant's 250 ms grace of that makes no event by design (README, "Presence and
    /// faults": a token back within the grace never left). They must come in pairs, though
    /// ([`account_events`]), and the plant's status must list the peer again.
    #[must_use]
    pub fn expected_events(self, subject: &str) -> Vec<String> {
        let each = |kinds: &[&str]| kinds.iter().map(|k| format!("{k} {subject}")).collect();
        match self {
            // Its commands stop for longer than the command timeout (500 ms): the plant
            // holds its robot, and lets it go when the new process commands it.
            FaultKind::KillFollower | FaultKind::KillLeader => each(&["robot-stopped", "robot-resumed"]),
            FaultKind::KillRecorder | FaultKind::KillAnalysis => vec![],
            // Commands stop arriving: the command timeout brakes the robot; they come back.
            FaultKind::LinkCut => each(&["robot-stopped", "robot-resumed"]),
            // A slow link need not stop anything; what it does is reported.
            FaultKind::BandwidthLimit => vec![],
            FaultKind::FormationChange => vec!["formation-changed ".to_owned()],
        }
    }
}

/// Event kinds that say something went wrong for their subject: each must be explained by
/// a fault on that subject.
pub const BAD_EVENTS: [&str; 4] = ["peer-left", "robot-stopped", "peer-silent", "recorder-failed"];

/// One fault as the schedule draws it.
#[derive(Debug, Clone, PartialEq)]
pub struct Planned {
    /// What it does.
    pub kind: FaultKind,
    /// The compose service it hits.
    pub service: String,
    /// The robot or peer id it hits (empty for the fleet as a whole).
    pub subject: String,
    /// How long a link fault lasts.
    pub hold: Duration,
    /// A bandwidth limit's rate, kbit/s.
    pub rate_kbit: u32,
    /// Quiet time before it.
    pub quiet_before: Duration,
}

/// Shapes a formation change picks from. Not `column`: a chain's far robot sways more than
/// [`FORMED`] on the leader's S-turns (README, "Safe formation switches"), so it would never
/// count as formed.
pub const SHAPES: [&str; 5] = ["line", "wedge", "diamond", "circle", "square"];
/// Spacings a formation change picks from, metres.
pub const SPACINGS: [f64; 3] = [0.25, 0.3, 0.35];
/// Rates a bandwidth limit picks from, kbit/s: a follower sends about 330 kbit/s (its
/// command and error sample at 100 Hz, to the plant alone, whose clients the recorder, the
/// analysis and the live view are; measured here), so the lower two starve it and the
/// upper two only queue it.
pub const RATES_KBIT: [u32; 4] = [128, 256, 512, 1024];

/// The faults of a seed, endlessly: rounds of every random kind once, in a seeded order.
/// Faults and formation changes draw from two generators of the seed, so the faults are
/// the seed's whenever the clock brings a formation change between them.
#[derive(Debug, Clone)]
pub struct Schedule {
    rng: Rng,
    formation_rng: Rng,
    deck: Vec<FaultKind>,
    last_shape: &'static str,
}

impl Schedule {
    /// The schedule of `seed`.
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Rng::new(seed),
            formation_rng: Rng::new(seed ^ 0x666F_726D_6174_696F), // "formatio"
            deck: Vec::new(),
            // The scenario starts in the paper's square: the first change is to another shape.
            last_shape: "square",
        }
    }

    /// The next fault.
    pub fn next_fault(&mut self) -> Planned {
        if self.deck.is_empty() {
            self.deck = FaultKind::RANDOM.to_vec();
            self.rng.shuffle(&mut self.deck);
        }
        let kind = self.deck.pop().unwrap_or(FaultKind::KillFollower);
        // Every draw is made for every kind, so one kind's parameters never shift the next.
        let follower = FOLLOWERS[self.rng.below(FOLLOWERS.len())];
        let cut = Duration::from_secs_f64(self.rng.between(3.0, 6.0));
        let limited = Duration::from_secs_f64(self.rng.between(6.0, 12.0));
        let rate_kbit = RATES_KBIT[self.rng.below(RATES_KBIT.len())];
        let quiet_before = Duration::from_secs_f64(self.rng.between(2.0, 6.0));
        let (service, subject, hold) = match kind {
            FaultKind::KillFollower => (format!("follower-{follower}"), follower.to_owned(), Duration::ZERO),
            FaultKind::KillLeader => ("leader".to_owned(), "leader".to_owned(), Duration::ZERO),
            FaultKind::KillRecorder => ("recorder".to_owned(), "recorder".to_owned(), Duration::ZERO),
            FaultKind::KillAnalysis => ("analysis".to_owned(), "analysis".to_owned(), Duration::ZERO),
            FaultKind::LinkCut => (format!("follower-{follower}"), follower.to_owned(), cut),
            FaultKind::BandwidthLimit => (format!("follower-{follower}"), follower.to_owned(), limited),
            FaultKind::FormationChange => ("plant".to_owned(), String::new(), Duration::ZERO),
        };
        Planned { kind, service, subject, hold, rate_kbit, quiet_before }
    }

    /// The next formation change: a shape other than the last one, and a spacing.
    pub fn next_formation(&mut self) -> (&'static str, f64) {
        let others: Vec<&'static str> = SHAPES.iter().copied().filter(|s| *s != self.last_shape).collect();
        let shape = others[self.formation_rng.below(others.len())];
        let spacing = SPACINGS[self.formation_rng.below(SPACINGS.len())];
        self.last_shape = shape;
        (shape, spacing)
    }
}

/// What the soak needs of a running compose fleet, owned, so the soak runs on a thread of
/// its own beside the test's Zenoh session.
#[derive(Debug, Clone)]
pub struct Target {
    /// The fleet's name.
    pub fleet: String,
    /// The published endpoint host tools connect to.
    pub endpoint: String,
    /// The operator's bundle on the host.
    pub operator_pki: PathBuf,
    /// The Docker network of the fleet.
    pub network: String,
    /// Container id of each of [`SERVICES`] (a restart keeps the container).
    pub containers: BTreeMap<String, String>,
}

impl Target {
    /// The target of `fleet`.
    #[must_use]
    pub fn of(fleet: &ComposeFleet) -> Self {
        Self {
            fleet: fleet.fleet.clone(),
            endpoint: fleet.endpoint(),
            operator_pki: fleet.operator_pki(),
            network: fleet.network(),
            containers: SERVICES.iter().map(|s| ((*s).to_owned(), fleet.container(s))).collect(),
        }
    }

    fn container(&self, service: &str) -> &str {
        self.containers.get(service).map_or_else(|| panic!("no container for {service}"), String::as_str)
    }
}

/// A container as `docker inspect` sees it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ContainerState {
    /// Its main process on the host (0: not running).
    pub pid: u32,
    /// Times Docker restarted it.
    pub restarts: u32,
    /// `healthy`, `starting`, `unhealthy`, or empty without a healthcheck.
    pub health: String,
}

/// Every container of `containers` (service → id) in one `docker inspect`.
#[must_use]
pub fn inspect_all(containers: &BTreeMap<String, String>) -> BTreeMap<String, ContainerState> {
    let mut args = vec![
        "inspect",
        "-f",
        "{{.Id}}|{{.State.Pid}}|{{.RestartCount}}|{{if .State.Health}}{{.State.Health.Status}}{{end}}",
    ];
    args.extend(containers.values().map(String::as_str));
    let out = docker(&args);
    let text = String::from_utf8_lossy(&out.stdout);
    let mut states = BTreeMap::new();
    for line in text.lines() {
        let fields: Vec<&str> = line.trim().split('|').collect();
        let [id, pid, restarts, health] = fields[..] else { continue };
        let Some(service) = containers.iter().find(|(_, c)| id.starts_with(c.as_str())).map(|(s, _)| s)
        else {
            continue;
        };
        states.insert(
            service.clone(),
            ContainerState {
                pid: pid.parse().unwrap_or(0),
                restarts: restarts.parse().unwrap_or(0),
                health: health.to_owned(),
            },
        );
    }
    states
}

/// One reading of one service's memory.
#[derive(Debug, Clone, PartialEq)]
pub struct RssSample {
    /// Seconds since the soak started.
    pub t_s: f64,
    /// The compose service.
    pub service: String,
    /// Its main process then (0: not running, e.g. between a crash and its restart).
    pub pid: u32,
    /// Times Docker had restarted it.
    pub restarts: u32,
    /// `VmRSS` of that process, KiB; `None` when it was not running.
    pub rss_kib: Option<u64>,
    /// Open file descriptors of that process.
    pub fds: Option<u64>,
}

/// `VmRSS` (KiB) of host process `pid`.
#[must_use]
pub fn vm_rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn open_fds(pid: u32) -> Option<u64> {
    std::fs::read_dir(format!("/proc/{pid}/fd")).ok().map(|d| d.count() as u64)
}

fn sample_all(containers: &BTreeMap<String, String>, epoch: Instant) -> Vec<RssSample> {
    let states = inspect_all(containers);
    let t_s = epoch.elapsed().as_secs_f64();
    containers
        .keys()
        .map(|service| {
            let state = states.get(service).cloned().unwrap_or_default();
            let running = state.pid != 0;
            RssSample {
                t_s,
                service: service.clone(),
                pid: state.pid,
                restarts: state.restarts,
                rss_kib: if running { vm_rss_kib(state.pid) } else { None },
                fds: if running { open_fds(state.pid) } else { None },
            }
        })
        .collect()
}

/// Reads every service's resident memory every [`RSS_EVERY`] on a thread of its own.
pub struct RssSampler {
    stop: mpsc::Sender<()>,
    thread: std::thread::JoinHandle<Vec<RssSample>>,
}

impl RssSampler {
    /// Starts sampling `containers` (service → id) now, times counted from `epoch`.
    #[must_use]
    pub fn start(containers: BTreeMap<String, String>, epoch: Instant) -> Self {
        let (stop, stopped) = mpsc::channel::<()>();
        let thread = std::thread::spawn(move || {
            let mut samples = sample_all(&containers, epoch);
            // A sample every period from the start, not every period after the last one
            // finished: the times stay on the 10 s grid however long `docker inspect` takes.
            let mut next = Instant::now() + RSS_EVERY;
            loop {
                match stopped.recv_timeout(next.saturating_duration_since(Instant::now())) {
                    Err(mpsc::RecvTimeoutError::Timeout) => {
                        samples.extend(sample_all(&containers, epoch));
                        next += RSS_EVERY;
                    }
                    // Stopped (or the soak's thread is gone): one last reading, the end.
                    Ok(()) | Err(mpsc::RecvTimeoutError::Disconnected) => {
                        samples.extend(sample_all(&containers, epoch));
                        return samples;
                    }
                }
            }
        });
        Self { stop, thread }
    }

    /// Takes a last reading and returns every one.
    ///
    /// # Panics
    /// When the sampling thread panicked.
    #[must_use]
    pub fn stop(self) -> Vec<RssSample> {
        let _ = self.stop.send(());
        self.thread.join().unwrap_or_else(|_| panic!("the RSS sampler panicked"))
    }
}

/// What the test's Zenoh session sees of the fleet, shared with the soak's thread.
#[derive(Debug, Clone)]
pub struct Watch {
    /// States, error samples and events ([`crate::compose::observe`]).
    pub observed: Arc<Mutex<Observed>>,
    /// The latest tick of the plant's clock.
    pub tick: Arc<AtomicU64>,
    /// The operator's session, for the plant's status.
    session: zenoh::Session,
    /// The test's runtime, which the soak's thread borrows for those queries.
    runtime: tokio::runtime::Handle,
    fleet: String,
}

impl Watch {
    /// Watches the fleet through `session` (from within the test's runtime); keep the
    /// subscribers for as long as the watch.
    ///
    /// # Panics
    /// Outside a Tokio runtime, or when the clock cannot be subscribed to.
    pub async fn start(session: &zenoh::Session, fleet: &str) -> (Self, Vec<zenoh::pubsub::Subscriber<()>>) {
        let (observed, mut subscribers) = crate::compose::observe(session, fleet).await;
        let tick = Arc::new(AtomicU64::new(0));
        let latest = Arc::clone(&tick);
        let clock = session
            .declare_subscriber(format!("flotilla/{fleet}/clock"))
            .callback(move |sample| {
                if let Ok(c) = decode::<v1::Clock>(&sample.payload().to_bytes()) {
                    latest.fetch_max(c.tick, Ordering::Relaxed);
                }
            })
            .await
            .unwrap_or_else(|e| panic!("clock subscriber: {e}"));
        subscribers.push(clock);
        let runtime = tokio::runtime::Handle::current();
        (Self { observed, tick, session: session.clone(), runtime, fleet: fleet.to_owned() }, subscribers)
    }

    /// The plant's status (`control/status`), or `None` when it did not answer within 2 s.
    /// Call it from a thread outside the runtime (the soak's).
    #[must_use]
    pub fn plant_status(&self) -> Option<serde_json::Value> {
        let selector = format!("flotilla/{}/control/status", self.fleet);
        let text = self.runtime.block_on(crate::refusals::ask(&self.session, &selector))?;
        serde_json::from_str(&text).ok()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Observed> {
        self.observed.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The latest tick seen.
    #[must_use]
    pub fn tick(&self) -> u64 {
        self.tick.load(Ordering::Relaxed)
    }

    /// How many events have arrived.
    #[must_use]
    pub fn events_seen(&self) -> usize {
        self.lock().events.len()
    }

    /// Whether every follower is within [`FORMED`] of its waypoint, freshly.
    #[must_use]
    pub fn formed(&self) -> bool {
        self.lock().formed(&FOLLOWERS, FORMED)
    }

    /// Events since index `mark`, as `kind subject`.
    #[must_use]
    pub fn events_since(&self, mark: usize) -> Vec<String> {
        crate::compose::events_since(&self.lock(), mark)
    }
}

/// One fault as it happened.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FaultRecord {
    /// 1, 2, … in the order injected.
    pub index: usize,
    /// What it did.
    pub kind: Option<FaultKind>,
    /// The compose service it hit.
    pub service: String,
    /// The robot or peer id it hit (empty: the whole fleet).
    pub subject: String,
    /// Seconds since the soak's start when it began.
    pub started_s: f64,
    /// … and when it ended (the kill sent, the link back, the limit lifted, the change
    /// answered): recovery is timed from here.
    pub ended_s: f64,
    /// The plant's tick when it began.
    pub tick_start: u64,
    /// The plant's tick when the fleet had recovered (or the wait gave up).
    pub tick_end: u64,
    /// What exactly was done (pid killed, rate, shape, …).
    pub detail: String,
    /// Why it could not be injected, if it could not.
    pub skipped: Option<String>,
    /// Seconds from its end until the software was back: every container healthy, the
    /// restarted peer's token back, no robot held by the plant.
    pub back_s: Option<f64>,
    /// Seconds from its end until the fleet was back in formation as well: the formation
    /// held for [`FORMED_HOLD`] (timed to the start of that hold). A robot held still for
    /// seconds has metres to catch up (the leader drives on at 0.3 m/s).
    pub recovery_s: Option<f64>,
    /// Index of the first event after it began.
    pub event_mark: usize,
    /// Every event from its start until the next fault's.
    pub events: Vec<String>,
    /// Expected events that never came.
    pub missing_events: Vec<String>,
    /// Bad events ([`BAD_EVENTS`]) about anything this fault did not hit.
    pub unexplained_events: Vec<String>,
    /// Samples the recordings lack within its ticks, counted from sequence gaps.
    pub lost_samples: u64,
    /// What the soak did to go on when the fleet did not recover by itself: a SIGKILL of
    /// each service still held or unhealthy (the fault counts as failed all the same).
    pub repair: Option<String>,
    /// Index of the first event after the repair began: later events are the repair's.
    pub repair_mark: Option<usize>,
    /// Seconds from the repair until the fleet was back in formation.
    pub repaired_s: Option<f64>,
}

impl FaultRecord {
    /// Its kind's name.
    #[must_use]
    pub fn kind_name(&self) -> &'static str {
        self.kind.map_or("unknown", FaultKind::name)
    }
}

/// Injects one fault; returns what was done, or why it could not be.
fn inject(target: &Target, planned: &Planned, formation: Option<(&str, f64)>) -> Result<String, String> {
    let container = target.container(&planned.service);
    let pid_of = || {
        inspect_all(&BTreeMap::from([(planned.service.clone(), container.to_owned())]))
            .get(&planned.service)
            .map(|s| s.pid)
            .filter(|pid| *pid != 0)
            .ok_or_else(|| format!("{} is not running", planned.service))
    };
    match planned.kind {
        kind if kind.is_kill() => {
            // The main process from the host, not `docker kill`: Docker counts that as a
            // manual stop and would not restart it; a crash it restarts (`on-failure`).
            let pid = pid_of()?;
            run_text(Command::new("kill").args(["-KILL", &pid.to_string()]), Duration::from_secs(10))?;
            Ok(format!("SIGKILL pid {pid}"))
        }
        FaultKind::LinkCut => {
            let out = docker(&["network", "disconnect", &target.network, container]);
            if !out.status.success() {
                return Err(format!("network disconnect: {}", String::from_utf8_lossy(&out.stderr)));
            }
            std::thread::sleep(planned.hold);
            // Back whatever happens: a fleet left cut would fail everything after.
            let mut back = docker(&["network", "connect", &target.network, container]);
            for _ in 0..5 {
                if back.status.success() {
                    break;
                }
                std::thread::sleep(Duration::from_secs(1));
                back = docker(&["network", "connect", &target.network, container]);
            }
            if !back.status.success() {
                return Err(format!("network connect: {}", String::from_utf8_lossy(&back.stderr)));
            }
            Ok(format!("off the network for {:.1} s", planned.hold.as_secs_f64()))
        }
        FaultKind::BandwidthLimit => {
            let pid = pid_of()?;
            let limited = limit_egress(pid, planned.rate_kbit)?;
            std::thread::sleep(planned.hold);
            lift_egress(pid).map_err(|e| format!("lifting the limit: {e}"))?;
            Ok(format!("{limited} for {:.1} s", planned.hold.as_secs_f64()))
        }
        FaultKind::FormationChange => {
            let (shape, spacing) = formation.unwrap_or(("line", 0.3));
            run_text(
                Command::new(host_flotilla())
                    .args(["formation", "set", "--shape", shape, "--spacing", &spacing.to_string(), "--pki"])
                    .arg(&target.operator_pki)
                    .args(["--zenoh-mode", "client", "-e", &target.endpoint, "--fleet", &target.fleet]),
                Duration::from_secs(60),
            )?;
            Ok(format!("{shape} at {spacing} m"))
        }
        _ => Err("not a fault".to_owned()),
    }
}

/// Whether `docker inspect` says every container is healthy now.
fn all_healthy_now(target: &Target) -> bool {
    let states = inspect_all(&target.containers);
    states.len() == target.containers.len() && states.values().all(|s| s.health == "healthy")
}

/// The identity (`role/id`) each service's peer declares its liveliness token as.
#[must_use]
pub fn identity_of(service: &str) -> String {
    match service.strip_prefix("follower-") {
        Some(id) => format!("follower/{id}"),
        None => format!("{service}/{service}"),
    }
}

/// What the plant itself says of the fleet: who is live, which robots it holds still.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PlantView {
    /// Peers whose tokens the plant sees (`role/id`).
    pub alive: BTreeSet<String>,
    /// Robots it holds still.
    pub stopped: BTreeSet<String>,
}

impl PlantView {
    /// From a `control/status` reply.
    #[must_use]
    pub fn of(status: &serde_json::Value) -> Self {
        let set = |key: &str| -> BTreeSet<String> {
            status[key].as_array().map_or_else(BTreeSet::new, |a| {
                a.iter().filter_map(serde_json::Value::as_str).map(str::to_owned).collect()
            })
        };
        Self { alive: set("alive"), stopped: set("stopped") }
    }

    /// Whether every service's peer but the plant's is live and no robot is held.
    #[must_use]
    pub fn whole(&self) -> bool {
        self.stopped.is_empty()
            && SERVICES.iter().filter(|s| **s != "plant").all(|s| self.alive.contains(&identity_of(s)))
    }
}

/// When the fleet was back after a fault.
struct Recovery {
    /// Every container healthy, the peer back, no robot held (first seen).
    back: Option<Instant>,
    /// … and the formation held: the start of the final [`FORMED_HOLD`].
    formed: Option<Instant>,
}

/// Waits until the fleet is back after the fault that began at event `mark`, for at most
/// [`RECOVERY_TIMEOUT`].
///
/// Back means: every container healthy, a killed service restarted by Docker (its restart
/// count above `restarts_before`), and the plant's own status listing every peer live and
/// no robot held. The plant's word, not its events: a restart faster than the plant's
/// 250 ms grace for a vanished token makes no peer-left / peer-joined events, by design.
fn wait_recovered(
    target: &Target,
    watch: &Watch,
    planned: &Planned,
    restarts_before: Option<u32>,
) -> Recovery {
    let deadline = Instant::now() + RECOVERY_TIMEOUT;
    let mut first_back = None;
    let mut checked = Instant::now() - Duration::from_secs(10);
    let mut containers_back = false;
    let mut plant_whole = false;
    let mut since: Option<Instant> = None;
    while Instant::now() < deadline {
        if checked.elapsed() >= Duration::from_millis(500) {
            let states = inspect_all(&target.containers);
            let restarted = restarts_before
                .is_none_or(|before| states.get(&planned.service).is_some_and(|s| s.restarts > before));
            containers_back = restarted
                && states.len() == target.containers.len()
                && states.values().all(|s| s.health == "healthy");
            plant_whole = watch.plant_status().is_some_and(|s| PlantView::of(&s).whole());
            checked = Instant::now();
        }
        let software = containers_back && plant_whole;
        if software {
            first_back.get_or_insert_with(Instant::now);
        }
        if software && watch.formed() {
            let start = *since.get_or_insert_with(Instant::now);
            if start.elapsed() >= FORMED_HOLD {
                return Recovery { back: first_back, formed: Some(start) };
            }
        } else {
            since = None;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Recovery { back: first_back, formed: None }
}

/// Everything the soak saw, before the recordings are read.
#[derive(Debug, Clone, Default)]
pub struct Run {
    /// Every fault, in order.
    pub faults: Vec<FaultRecord>,
    /// Every memory reading.
    pub rss: Vec<RssSample>,
    /// How long faults were injected, seconds (the last recovery included).
    pub soak_s: f64,
    /// Whether the formation held for 5 s at the end.
    pub formed_at_end: bool,
    /// Each service's health at the end.
    pub health_at_end: BTreeMap<String, String>,
    /// Each service's restarts at the end.
    pub restarts_at_end: BTreeMap<String, u32>,
}

/// Runs the soak against `target` for `settings.minutes`, then waits for the fleet to be
/// formed and healthy once more. Every fault is printed as it happens.
#[must_use]
pub fn run(target: &Target, watch: &Watch, settings: &Settings) -> Run {
    let epoch = Instant::now();
    let sampler = RssSampler::start(target.containers.clone(), epoch);
    let mut schedule = Schedule::new(settings.seed);
    let deadline = epoch + settings.duration();
    let mut next_formation = epoch + FORMATION_EVERY;
    let mut faults: Vec<FaultRecord> = Vec::new();
    eprintln!(
        "soak: seed {}, {} min; reproduce with: {}",
        settings.seed,
        settings.minutes,
        settings.reproduce()
    );
    while Instant::now() < deadline {
        // A formation change that fell due comes before the next fault.
        if Instant::now() >= next_formation {
            // One change per minute slot: a slot a long recovery overran is skipped, not
            // made up by changes back to back.
            while next_formation <= Instant::now() {
                next_formation += FORMATION_EVERY;
            }
            let formation = schedule.next_formation();
            let change = Planned {
                kind: FaultKind::FormationChange,
                service: "plant".to_owned(),
                subject: String::new(),
                hold: Duration::ZERO,
                rate_kbit: 0,
                quiet_before: Duration::ZERO,
            };
            faults.push(one_fault(target, watch, &change, Some(formation), faults.len() + 1, epoch));
            continue;
        }
        let planned = schedule.next_fault();
        std::thread::sleep(planned.quiet_before.min(deadline.saturating_duration_since(Instant::now())));
        if Instant::now() >= deadline {
            break;
        }
        faults.push(one_fault(target, watch, &planned, None, faults.len() + 1, epoch));
    }
    let formed_at_end = wait_formed_and_healthy(target, watch);
    let states = inspect_all(&target.containers);
    let rss = sampler.stop();
    Run {
        faults,
        rss,
        soak_s: epoch.elapsed().as_secs_f64(),
        formed_at_end,
        health_at_end: states.iter().map(|(s, c)| (s.clone(), c.health.clone())).collect(),
        restarts_at_end: states.iter().map(|(s, c)| (s.clone(), c.restarts)).collect(),
    }
}

fn one_fault(
    target: &Target,
    watch: &Watch,
    planned: &Planned,
    formation: Option<(&str, f64)>,
    index: usize,
    epoch: Instant,
) -> FaultRecord {
    let mark = watch.events_seen();
    let tick_start = watch.tick();
    let started_s = epoch.elapsed().as_secs_f64();
    let restarts_before = planned
        .kind
        .is_kill()
        .then(|| inspect_all(&target.containers).get(&planned.service).map_or(0, |s| s.restarts));
    let injected = inject(target, planned, formation);
    let ended = Instant::now();
    let mut record = FaultRecord {
        index,
        kind: Some(planned.kind),
        service: planned.service.clone(),
        subject: planned.subject.clone(),
        started_s,
        ended_s: ended.duration_since(epoch).as_secs_f64(),
        tick_start,
        event_mark: mark,
        ..FaultRecord::default()
    };
    match injected {
        Ok(detail) => record.detail = detail,
        Err(why) => record.skipped = Some(why),
    }
    // A fault that could not be injected restarted nothing.
    let restarts_before = if record.skipped.is_none() { restarts_before } else { None };
    let recovered = wait_recovered(target, watch, planned, restarts_before);
    let since_end = |at: Instant| at.saturating_duration_since(ended).as_secs_f64();
    record.back_s = recovered.back.map(since_end);
    record.recovery_s = recovered.formed.map(since_end);
    record.tick_end = watch.tick();
    eprintln!(
        "soak [{:7.1} s] #{index} {} {}: {}; {}",
        record.started_s,
        record.kind_name(),
        record.service,
        record.skipped.as_deref().map_or_else(|| record.detail.clone(), |why| format!("skipped: {why}")),
        record.recovery_s.map_or_else(
            || format!("NOT recovered within {} s", RECOVERY_TIMEOUT.as_secs()),
            |s| format!("back in {:.1} s, in formation in {s:.1} s", record.back_s.unwrap_or(s))
        ),
    );
    if record.recovery_s.is_none() {
        repair(target, watch, &mut record, epoch);
    }
    record
}

/// After a fault the fleet did not recover from: SIGKILLs the main process of every
/// service whose robot is still held, or that is not healthy, so that its restart brings
/// it back and the soak can go on measuring the faults after (which would otherwise all
/// fail on this one). The fault stays failed; the repair and how long it took are recorded.
fn repair(target: &Target, watch: &Watch, record: &mut FaultRecord, epoch: Instant) {
    let view = watch.plant_status().map(|s| PlantView::of(&s)).unwrap_or_default();
    let held = view.stopped.clone();
    let mut services: BTreeSet<String> = held
        .iter()
        .map(|robot| if robot == "leader" { "leader".to_owned() } else { format!("follower-{robot}") })
        .collect();
    // A peer the plant does not see although its container is up: restart it too.
    services
        .extend(SERVICES.iter().filter(|s| !view.alive.contains(&identity_of(s))).map(|s| (*s).to_owned()));
    let states = inspect_all(&target.containers);
    services.extend(states.iter().filter(|(_, s)| s.health != "healthy").map(|(service, _)| service.clone()));
    // The plant and the live view are never restarted: the fleet's hub, and not a fault's target.
    services.retain(|s| target.containers.contains_key(s) && s != "plant" && s != "live");
    if services.is_empty() {
        record.repair = Some(format!("nothing to restart (the plant held {held:?}); waited again"));
    }
    let repair_mark = watch.events_seen();
    record.repair_mark = Some(repair_mark);
    let started = Instant::now();
    let mut done = Vec::new();
    for service in &services {
        let robot = service.strip_prefix("follower-").unwrap_or(service).to_owned();
        let kill = Planned {
            kind: if service == "leader" { FaultKind::KillLeader } else { FaultKind::KillFollower },
            service: service.clone(),
            subject: robot,
            hold: Duration::ZERO,
            rate_kbit: 0,
            quiet_before: Duration::ZERO,
        };
        done.push(match inject(target, &kill, None) {
            Ok(detail) => format!("{service}: {detail}"),
            Err(why) => format!("{service}: {why}"),
        });
    }
    if !done.is_empty() {
        record.repair = Some(format!(
            "restarted (the plant held {held:?}, saw live {:?}): {}",
            view.alive,
            done.join("; ")
        ));
    }
    let whole_fleet = Planned {
        kind: FaultKind::BandwidthLimit, // no peer to wait for: every container healthy will do
        service: String::new(),
        subject: String::new(),
        hold: Duration::ZERO,
        rate_kbit: 0,
        quiet_before: Duration::ZERO,
    };
    let after = wait_recovered(target, watch, &whole_fleet, None);
    record.repaired_s = after.formed.map(|at| at.saturating_duration_since(started).as_secs_f64());
    eprintln!(
        "soak [{:7.1} s] #{} repair: {}; {}",
        started.duration_since(epoch).as_secs_f64(),
        record.index,
        record.repair.as_deref().unwrap_or(""),
        record
            .repaired_s
            .map_or_else(|| "still not recovered".to_owned(), |s| format!("in formation {s:.1} s later"))
    );
    record.tick_end = watch.tick();
}

fn wait_formed_and_healthy(target: &Target, watch: &Watch) -> bool {
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut since: Option<Instant> = None;
    while Instant::now() < deadline {
        if all_healthy_now(target) && watch.formed() {
            if since.get_or_insert_with(Instant::now).elapsed() >= Duration::from_secs(5) {
                return true;
            }
        } else {
            since = None;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    false
}

/// `command`'s output, or `None` when it fails to start or outlives `timeout` (then killed).
fn output_within(command: &mut Command, timeout: Duration) -> Option<std::process::Output> {
    let mut child = command
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .ok()?;
    let deadline = Instant::now() + timeout;
    loop {
        match child.try_wait() {
            Ok(Some(_)) => return child.wait_with_output().ok(),
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    }
}

/// Takes the fleet down as `compose down` would, saving every container's whole log into
/// `logs` first: `compose stop` (SIGTERM and a 30 s grace: the recorder finishes its file),
/// each container's state and log by `docker` (each bounded: `compose logs` was seen to hang
/// for minutes after a 30-minute soak), then `compose down`. Returns each container's exit
/// state and last log lines, for a failure's message, or what failed.
///
/// # Errors
/// When `compose stop` or `compose down` fails.
pub fn take_down(fleet: &ComposeFleet, target: &Target, logs: &Path) -> Result<String, String> {
    let stop = fleet.compose(&["stop", "--timeout", "30"]);
    if !stop.status.success() {
        return Err(format!("compose stop: {}", String::from_utf8_lossy(&stop.stderr)));
    }
    let _ = std::fs::create_dir_all(logs);
    let mut last_lines = String::new();
    for (service, id) in &target.containers {
        let state = output_within(
            Command::new("docker").args([
                "inspect",
                "-f",
                "{{.State.Status}} (exit {{.State.ExitCode}}, {{.RestartCount}} restarts)",
                id,
            ]),
            Duration::from_secs(30),
        )
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
        .unwrap_or_else(|| "unknown (docker inspect did not answer)".to_owned());
        let log = output_within(Command::new("docker").args(["logs", id]), Duration::from_secs(60))
            .map(|o| format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)))
            .unwrap_or_else(|| "(docker logs did not answer within 60 s)".to_owned());
        let _ = std::fs::write(logs.join(format!("{service}.log")), &log);
        let lines: Vec<&str> = log.lines().collect();
        let _ = writeln!(last_lines, "---- {service}: {state}");
        for line in &lines[lines.len().saturating_sub(15)..] {
            let _ = writeln!(last_lines, "{line}");
        }
    }
    let down = fleet.compose(&["down", "--remove-orphans", "--volumes", "--timeout", "30"]);
    if !down.status.success() {
        return Err(format!("compose down: {}", String::from_utf8_lossy(&down.stderr)));
    }
    Ok(last_lines)
}

/// Fills each fault's events, missing and unexplained ones from `events` (every event the
/// test saw, in arrival order): fault `i` owns the events from its mark to the next's.
pub fn account_events(faults: &mut [FaultRecord], events: &[v1::FleetEvent]) {
    let lines: Vec<String> = events.iter().map(|e| format!("{} {}", e.kind_name(), e.subject)).collect();
    let marks: Vec<usize> = faults.iter().map(|f| f.event_mark).collect();
    for (i, fault) in faults.iter_mut().enumerate() {
        let from = marks[i].min(lines.len());
        let to = marks.get(i + 1).copied().unwrap_or(lines.len()).clamp(from, lines.len());
        fault.events = lines[from..to].to_vec();
        // A repair's kills are the soak's own doing, not the fault's.
        let own = fault.repair_mark.map_or(to, |m| m.clamp(from, to));
        let events = &lines[from..own];
        if fault.skipped.is_some() {
            continue;
        }
        let expected = fault.kind.map(|k| k.expected_events(&fault.subject)).unwrap_or_default();
        fault.missing_events = expected.into_iter().filter(|e| !events.contains(e)).collect();
        // A peer that left must have joined again (and one cannot join without leaving).
        let count =
            |kind: &str, subject: &str| events.iter().filter(|e| **e == format!("{kind} {subject}")).count();
        let subjects: BTreeSet<&str> = events
            .iter()
            .filter_map(|e| e.strip_prefix("peer-left ").or_else(|| e.strip_prefix("peer-joined ")))
            .collect();
        for subject in subjects {
            let (left, joined) = (count("peer-left", subject), count("peer-joined", subject));
            if left != joined {
                fault.missing_events.push(format!(
                    "as many peer-joined {subject} as peer-left {subject} (seen {joined} and {left})"
                ));
            }
        }
        fault.unexplained_events = events
            .iter()
            .filter(|e| {
                let (kind, subject) = e.split_once(' ').unwrap_or((e.as_str(), ""));
                BAD_EVENTS.contains(&kind) && (fault.subject.is_empty() || subject != fault.subject)
            })
            .cloned()
            .collect();
    }
}

/// A place where a recording lacks samples.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GapSite {
    /// The channel.
    pub topic: String,
    /// The tick of the first sample after the gap.
    pub tick: u64,
    /// Sequence numbers missing before it.
    pub missing: u64,
}

/// One recording file, read back.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FileCheck {
    /// The file as the recorder left it.
    pub path: PathBuf,
    /// Its recorder's incarnation: the file name without the rotation index.
    pub incarnation: String,
    /// Its rotation index (0: the incarnation's first file).
    pub index: u32,
    /// Whether the independent reader read it as it is (footer, index, every message).
    pub complete: bool,
    /// The repaired copy of a file cut short, when `recover` made one.
    pub recovered: Option<PathBuf>,
    /// What failed: the reader on the file (cut), `recover`, or the reader on the repair.
    pub problems: Vec<String>,
    /// Messages the reader read (of the repaired copy for a cut file).
    pub messages: u64,
    /// The first and last tick on `/clock`.
    pub ticks: Option<(u64, u64)>,
    /// Log time from its first message to its last, seconds.
    pub span_s: f64,
    /// The file's own `flotilla.gaps` record (a cut file has none).
    pub gaps_recorded: Option<BTreeMap<String, u64>>,
    /// Gaps counted here from the sequence numbers, per channel.
    pub gaps_counted: BTreeMap<String, u64>,
    /// Every gap, located.
    pub gap_sites: Vec<GapSite>,
}

/// The sequence rule of the recorder's gap counts, written again here so the file's own
/// record is checked against an independent count: the first number seen is the baseline,
/// a number above the next expected one counts those skipped, 0 after more is a restarted
/// publisher, anything else at or below the last is late or duplicated and ignored.
#[derive(Debug, Clone, Default)]
pub struct SequenceCount {
    last: Option<u64>,
}

impl SequenceCount {
    /// Accounts for `sequence`; returns how many numbers it shows to be missing.
    pub fn observe(&mut self, sequence: u64) -> u64 {
        match self.last {
            None => {
                self.last = Some(sequence);
                0
            }
            Some(last) if sequence > last => {
                self.last = Some(sequence);
                sequence - last - 1
            }
            Some(last) => {
                if sequence == 0 && last > 0 {
                    self.last = Some(0);
                }
                0
            }
        }
    }
}

/// The tick and sequence number of a flotilla message on `topic`; `None` for Foxglove's
/// channels, which carry neither.
#[must_use]
pub fn stamp_of(topic: &str, data: &[u8]) -> Option<(u64, u64)> {
    let leaf = topic.strip_prefix("/robot/").and_then(|r| r.rsplit_once('/')).map(|(_, leaf)| leaf);
    match (topic, leaf) {
        (_, Some("state")) => decode::<v1::RobotState>(data).ok().map(|m| (m.tick, m.sequence)),
        (_, Some("cmd")) => decode::<v1::VelocityCommand>(data).ok().map(|m| (m.tick, m.sequence)),
        (_, Some("error")) => decode::<v1::TrackingErrorSample>(data).ok().map(|m| (m.tick, m.sequence)),
        (_, Some("estimate")) => decode::<v1::Estimate>(data).ok().map(|m| (m.tick, m.sequence)),
        (_, Some("measurement")) => decode::<v1::Measurement>(data).ok().map(|m| (m.tick, m.sequence)),
        ("/clock", _) => decode::<v1::Clock>(data).ok().map(|m| (m.tick, m.sequence)),
        ("/events", _) => decode::<v1::FleetEvent>(data).ok().map(|m| (m.tick, m.sequence)),
        (t, _) if t == flotilla_record::SEPARATION_TOPIC => {
            decode::<v1::Separation>(data).ok().map(|m| (m.tick, m.sequence))
        }
        _ => None,
    }
}

/// Reads one file with our own reader, counting gaps with `trackers` (carried over from
/// the incarnation's earlier files, as the recorder carries its own).
struct Scan<'a> {
    trackers: &'a mut BTreeMap<String, SequenceCount>,
    check: FileCheck,
    first_log: Option<u64>,
    last_log: u64,
}

impl flotilla_analysis::Visitor for Scan<'_> {
    fn metadata(&mut self, name: &str, fields: &BTreeMap<String, String>) {
        if name == flotilla_record::GAPS_METADATA {
            self.check.gaps_recorded = Some(
                fields.iter().map(|(topic, n)| (topic.clone(), n.parse().unwrap_or(u64::MAX))).collect(),
            );
        }
    }

    fn message(&mut self, topic: &str, log_time: u64, data: &[u8]) {
        self.first_log.get_or_insert(log_time);
        self.last_log = self.last_log.max(log_time);
        let Some((tick, sequence)) = stamp_of(topic, data) else { return };
        if topic == "/clock" {
            let (first, last) = self.check.ticks.unwrap_or((tick, tick));
            self.check.ticks = Some((first.min(tick), last.max(tick)));
        }
        let missing = self.trackers.entry(topic.to_owned()).or_default().observe(sequence);
        if missing > 0 {
            *self.check.gaps_counted.entry(topic.to_owned()).or_default() += missing;
            self.check.gap_sites.push(GapSite { topic: topic.to_owned(), tick, missing });
        }
    }
}

/// A file's incarnation (its name without a rotation suffix `-NNNN`) and rotation index.
#[must_use]
pub fn incarnation_of(path: &Path) -> (String, u32) {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    if let Some((base, index)) = stem.rsplit_once('-')
        && index.len() == 4
        && let Ok(index) = index.parse::<u32>()
    {
        return (base.to_owned(), index);
    }
    (stem, 0)
}

/// The host's `flotilla-recorder` of the image's profile (the one the containers run).
fn host_recorder() -> PathBuf {
    workspace_root().join("target").join(image_profile()).join("flotilla-recorder")
}

/// Reads back every recording in `dir`: each file with the independent reader; a file it
/// cannot read (cut short by a SIGKILL) repaired by `flotilla-recorder recover` into
/// `repaired` and read again; every file scanned for sequence gaps, in recording order.
#[must_use]
pub fn check_recordings(dir: &Path, repaired: &Path) -> Vec<FileCheck> {
    let mut files: Vec<(String, u32, PathBuf)> = crate::recording::mcap_files(dir)
        .into_iter()
        .map(|p| {
            let (incarnation, index) = incarnation_of(&p);
            (incarnation, index, p)
        })
        .collect();
    files.sort();
    let mut trackers: BTreeMap<String, BTreeMap<String, SequenceCount>> = BTreeMap::new();
    let mut checks = Vec::new();
    for (incarnation, index, path) in files {
        let mut check =
            FileCheck { path: path.clone(), incarnation: incarnation.clone(), index, ..FileCheck::default() };
        let readable = match crate::recording::read_mcap(&path) {
            Ok(read) => {
                check.complete = true;
                check.messages = message_count(&read);
                Some(path.clone())
            }
            Err(cut) => {
                check.problems.push(format!("as left: {}", cut.lines().last().unwrap_or("").trim()));
                std::fs::create_dir_all(repaired).unwrap_or_else(|e| panic!("{}: {e}", repaired.display()));
                let output = repaired.join(path.file_name().unwrap_or_default());
                let _ = std::fs::remove_file(&output);
                match run_text(
                    Command::new(host_recorder()).arg("recover").arg(&path).arg("--output").arg(&output),
                    Duration::from_secs(300),
                ) {
                    Ok(_) => match crate::recording::read_mcap(&output) {
                        Ok(read) => {
                            check.messages = message_count(&read);
                            check.recovered = Some(output.clone());
                            Some(output)
                        }
                        Err(e) => {
                            check.problems.push(format!("repaired copy unreadable: {e}"));
                            None
                        }
                    },
                    Err(e) => {
                        check.problems.push(format!("recover failed: {e}"));
                        None
                    }
                }
            }
        };
        if let Some(readable) = readable {
            let trackers = trackers.entry(incarnation).or_default();
            let mut scan = Scan { trackers, check, first_log: None, last_log: 0 };
            if let Err(e) = flotilla_analysis::read_recording(&readable, &mut scan) {
                scan.check.problems.push(format!("our reader: {e}"));
            }
            let first = scan.first_log.unwrap_or(scan.last_log);
            scan.check.span_s = scan.last_log.saturating_sub(first) as f64 / 1e9;
            check = scan.check;
        }
        checks.push(check);
    }
    checks
}

fn message_count(read: &serde_json::Value) -> u64 {
    read["messages"].as_object().map_or(0, |m| m.values().filter_map(serde_json::Value::as_u64).sum())
}

/// Attributes every gap of `files` to the fault whose ticks hold it (from its start to
/// [`GAP_SLACK_TICKS`] after its recovery); returns the gaps no fault holds.
pub fn attribute_gaps(faults: &mut [FaultRecord], files: &[FileCheck]) -> Vec<GapSite> {
    let mut outside = Vec::new();
    for site in files.iter().flat_map(|f| f.gap_sites.iter()) {
        let owner = faults
            .iter_mut()
            .filter(|f| f.tick_start <= site.tick && site.tick <= f.tick_end.saturating_add(GAP_SLACK_TICKS))
            .last();
        match owner {
            Some(fault) => fault.lost_samples += site.missing,
            None => outside.push(site.clone()),
        }
    }
    outside
}

/// The nearest-rank percentile `p` (0–1) of `values`.
#[must_use]
pub fn percentile(values: &[f64], p: f64) -> Option<f64> {
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if sorted.is_empty() {
        return None;
    }
    sorted.sort_by(f64::total_cmp);
    let rank = (p * sorted.len() as f64).ceil().max(1.0) as usize;
    sorted.get(rank.min(sorted.len()) - 1).copied()
}

/// One service's memory over the soak, and the verdict of the rule.
#[derive(Debug, Clone, PartialEq)]
pub struct RssVerdict {
    /// The compose service.
    pub service: String,
    /// The first reading, KiB.
    pub start_kib: Option<u64>,
    /// The first reading at or after [`WARM_UP`]: the baseline, KiB.
    pub warm_kib: Option<u64>,
    /// The last reading, KiB.
    pub end_kib: Option<u64>,
    /// The largest reading, KiB.
    pub peak_kib: Option<u64>,
    /// The most the end may be: warm-up plus the larger of [`RSS_GROWTH_MIB`] and
    /// [`RSS_GROWTH_FRACTION`] of the warm-up, KiB.
    pub limit_kib: Option<u64>,
    /// Distinct main processes seen (1 + restarts seen by the sampler).
    pub processes: usize,
    /// Least-squares growth of the last process over its readings, MiB per hour (`None`
    /// with fewer than 6 readings).
    pub slope_mib_per_h: Option<f64>,
    /// Open file descriptors, first and last reading.
    pub fds: (Option<u64>, Option<u64>),
}

impl RssVerdict {
    /// Whether the end is within the limit.
    #[must_use]
    pub fn bounded(&self) -> bool {
        matches!((self.end_kib, self.limit_kib), (Some(end), Some(limit)) if end <= limit)
    }
}

/// The memory rule's verdict for every service of `samples`.
#[must_use]
pub fn rss_verdicts(samples: &[RssSample]) -> Vec<RssVerdict> {
    let warm_s = WARM_UP.as_secs_f64();
    SERVICES
        .iter()
        .map(|service| {
            let own: Vec<&RssSample> = samples.iter().filter(|s| s.service == *service).collect();
            let read: Vec<(f64, u32, u64)> =
                own.iter().filter_map(|s| s.rss_kib.map(|r| (s.t_s, s.pid, r))).collect();
            let warm_kib = read.iter().find(|(t, _, _)| *t >= warm_s).map(|r| r.2);
            let limit_kib = warm_kib.map(|w| {
                let margin = (RSS_GROWTH_MIB * 1024.0).max(w as f64 * RSS_GROWTH_FRACTION);
                w + margin as u64
            });
            let pids: BTreeSet<u32> = read.iter().map(|r| r.1).collect();
            let last_pid = read.last().map(|r| r.1);
            let last_process: Vec<(f64, f64)> = read
                .iter()
                .filter(|r| Some(r.1) == last_pid)
                .map(|r| (r.0 / 3600.0, r.2 as f64 / 1024.0))
                .collect();
            RssVerdict {
                service: (*service).to_owned(),
                start_kib: read.first().map(|r| r.2),
                warm_kib,
                end_kib: read.last().map(|r| r.2),
                peak_kib: read.iter().map(|r| r.2).max(),
                limit_kib,
                processes: pids.len(),
                slope_mib_per_h: slope(&last_process),
                fds: (own.iter().find_map(|s| s.fds), own.iter().rev().find_map(|s| s.fds)),
            }
        })
        .collect()
}

/// Least-squares slope of `points` (x, y); `None` with fewer than 6 or no spread in x.
fn slope(points: &[(f64, f64)]) -> Option<f64> {
    if points.len() < 6 {
        return None;
    }
    let n = points.len() as f64;
    let (mx, my) = (points.iter().map(|p| p.0).sum::<f64>() / n, points.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

/// Everything the soak found: the run, the recordings and the verdicts.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// What was asked.
    pub settings: Settings,
    /// What happened.
    pub run: Run,
    /// Every recording, read back.
    pub files: Vec<FileCheck>,
    /// Whether the recordings have been read yet (`false`: a preliminary report, written
    /// as soon as the faults are over, so a failure while taking the fleet down loses none
    /// of it).
    pub recordings_read: bool,
    /// Gaps no fault holds.
    pub gaps_outside_faults: Vec<GapSite>,
    /// Each service's memory.
    pub rss: Vec<RssVerdict>,
    /// Wall time of the whole test, bring-up and checks included, seconds.
    pub wall_s: f64,
}

impl Outcome {
    /// Puts the recordings (`None`: not read yet) and events beside the run: attributes
    /// gaps, accounts events, judges memory.
    #[must_use]
    pub fn new(
        settings: Settings,
        mut run: Run,
        events: &[v1::FleetEvent],
        files: Option<Vec<FileCheck>>,
    ) -> Self {
        account_events(&mut run.faults, events);
        let recordings_read = files.is_some();
        let files = files.unwrap_or_default();
        let gaps_outside_faults = attribute_gaps(&mut run.faults, &files);
        let rss = rss_verdicts(&run.rss);
        Self { settings, run, files, recordings_read, gaps_outside_faults, rss, wall_s: 0.0 }
    }

    fn injected(&self) -> impl Iterator<Item = &FaultRecord> {
        self.run.faults.iter().filter(|f| f.skipped.is_none())
    }

    /// Faults injected of `kind`.
    #[must_use]
    pub fn count(&self, kind: FaultKind) -> usize {
        self.injected().filter(|f| f.kind == Some(kind)).count()
    }

    /// Recovery times of `kind`'s faults (to formation), seconds.
    #[must_use]
    pub fn recoveries(&self, kind: FaultKind) -> Vec<f64> {
        self.injected().filter(|f| f.kind == Some(kind)).filter_map(|f| f.recovery_s).collect()
    }

    /// Times until the software was back after `kind`'s faults, seconds.
    #[must_use]
    pub fn backs(&self, kind: FaultKind) -> Vec<f64> {
        self.injected().filter(|f| f.kind == Some(kind)).filter_map(|f| f.back_s).collect()
    }

    /// `kind`'s faults (kills) with no peer-left event for their peer: the restart beat the
    /// plant's grace for a vanished token, so by design it made no peer events.
    #[must_use]
    pub fn within_grace(&self, kind: FaultKind) -> usize {
        self.injected()
            .filter(|f| f.kind == Some(kind))
            .filter(|f| {
                let left = format!("peer-left {}", f.subject);
                let own = f
                    .repair_mark
                    .map_or(f.events.len(), |m| m.saturating_sub(f.event_mark))
                    .min(f.events.len());
                !f.events[..own].contains(&left)
            })
            .count()
    }

    /// Samples lost within `kind`'s faults.
    #[must_use]
    pub fn lost(&self, kind: FaultKind) -> u64 {
        self.injected().filter(|f| f.kind == Some(kind)).map(|f| f.lost_samples).sum()
    }

    /// Ticks on no file while the recorder was down: between the last clock of each
    /// incarnation and the first of the next.
    #[must_use]
    pub fn unrecorded_ticks(&self) -> Vec<u64> {
        let mut spans: BTreeMap<&str, (u64, u64)> = BTreeMap::new();
        for f in &self.files {
            if let Some((first, last)) = f.ticks {
                let span = spans.entry(f.incarnation.as_str()).or_insert((first, last));
                *span = (span.0.min(first), span.1.max(last));
            }
        }
        let mut ordered: Vec<(u64, u64)> = spans.into_values().collect();
        ordered.sort_unstable();
        ordered.windows(2).map(|w| w[1].0.saturating_sub(w[0].1).saturating_sub(1)).collect()
    }

    /// Every rule broken, in words; empty when the soak passed.
    #[must_use]
    pub fn failures(&self) -> Vec<String> {
        let mut out = Vec::new();
        if !self.run.formed_at_end {
            out.push(format!(
                "the fleet was not in formation (every follower within {FORMED} m for 5 s) at the end"
            ));
        }
        for (service, health) in &self.run.health_at_end {
            if health != "healthy" {
                out.push(format!("{service} was `{health}` at the end, not healthy"));
            }
        }
        if self.settings.minutes >= DEFAULT_MINUTES {
            for kind in FaultKind::ALL {
                if self.count(kind) == 0 {
                    out.push(format!("no {} was injected", kind.name()));
                }
            }
        }
        for f in &self.run.faults {
            let name =
                format!("fault #{} ({} {} at {:.1} s)", f.index, f.kind_name(), f.service, f.started_s);
            if let Some(why) = &f.skipped {
                // A bandwidth limit may be impossible here (no tc); nothing else may fail.
                if f.kind != Some(FaultKind::BandwidthLimit) {
                    out.push(format!("{name} could not be injected: {why}"));
                }
                continue;
            }
            if f.recovery_s.is_none() {
                out.push(format!(
                    "{name}: the fleet did not recover within {} s (the soak then {}); its events: {:?}",
                    RECOVERY_TIMEOUT.as_secs(),
                    f.repair.as_deref().unwrap_or("went on"),
                    f.events
                ));
            }
            if !f.missing_events.is_empty() {
                out.push(format!(
                    "{name}: expected events missing: {:?} (seen: {:?})",
                    f.missing_events, f.events
                ));
            }
            if !f.unexplained_events.is_empty() {
                out.push(format!("{name}: events about what it did not hit: {:?}", f.unexplained_events));
            }
            if f.kind.is_some_and(FaultKind::lossless) && f.lost_samples > 0 {
                out.push(format!("{name}: {} samples lost where the design loses none", f.lost_samples));
            }
        }
        if !self.gaps_outside_faults.is_empty() {
            out.push(format!("samples lost outside every fault: {:?}", self.gaps_outside_faults));
        }
        let kills = self.count(FaultKind::KillRecorder);
        let cut = self.files.iter().filter(|f| !f.complete).count();
        if !self.recordings_read {
            out.push("the recordings have not been read yet (a preliminary report)".to_owned());
        } else if cut != kills {
            out.push(format!("{cut} recordings cut short, but the recorder was killed {kills} times"));
        }
        if self.recordings_read && self.files.is_empty() {
            out.push("no recording at all".to_owned());
        }
        for f in &self.files {
            let name = f.path.file_name().unwrap_or_default().to_string_lossy().into_owned();
            if !f.complete && f.recovered.is_none() {
                out.push(format!("{name}: cut short and not repaired: {:?}", f.problems));
            }
            if f.problems.iter().any(|p| !p.starts_with("as left:")) {
                out.push(format!("{name}: {:?}", f.problems));
            }
            if f.span_s > ROTATE_SECONDS as f64 + ROTATE_SLACK_S {
                out.push(format!(
                    "{name} spans {:.1} s of log time: rotation every {ROTATE_SECONDS} s failed",
                    f.span_s
                ));
            }
            if let Some(recorded) = &f.gaps_recorded {
                let recorded: BTreeMap<&String, u64> =
                    recorded.iter().filter(|(_, n)| **n > 0).map(|(t, n)| (t, *n)).collect();
                let counted: BTreeMap<&String, u64> = f.gaps_counted.iter().map(|(t, n)| (t, *n)).collect();
                if recorded != counted {
                    out.push(format!("{name}: its flotilla.gaps record {recorded:?} is not the gaps counted from its sequence numbers {counted:?}"));
                }
            } else if f.complete {
                out.push(format!("{name}: complete but without a flotilla.gaps record"));
            }
        }
        for v in &self.rss {
            if !v.bounded() {
                out.push(format!(
                    "{} RSS not bounded: warm-up {} KiB, end {} KiB, limit {} KiB",
                    v.service,
                    v.warm_kib.map_or_else(|| "-".into(), |k| k.to_string()),
                    v.end_kib.map_or_else(|| "-".into(), |k| k.to_string()),
                    v.limit_kib.map_or_else(|| "-".into(), |k| k.to_string()),
                ));
            }
        }
        out
    }

    /// The report as JSON.
    #[must_use]
    pub fn json(&self) -> serde_json::Value {
        use serde_json::json;
        let by_kind: Vec<serde_json::Value> = FaultKind::ALL
            .iter()
            .map(|k| {
                let r = self.recoveries(*k);
                let b = self.backs(*k);
                json!({
                    "kind": k.name(),
                    "back_p50_s": percentile(&b, 0.5),
                    "back_max_s": percentile(&b, 1.0),
                    "injected": self.count(*k),
                    "skipped": self.run.faults.iter().filter(|f| f.kind == Some(*k) && f.skipped.is_some()).count(),
                    "recovered": r.len(),
                    "recovery_p50_s": percentile(&r, 0.5),
                    "recovery_max_s": percentile(&r, 1.0),
                    "lost_samples": self.lost(*k),
                    "restarts_within_the_plant_grace": k.is_kill().then(|| self.within_grace(*k)),
                    "design_loses_none": k.lossless(),
                })
            })
            .collect();
        let faults: Vec<serde_json::Value> = self
            .run
            .faults
            .iter()
            .map(|f| {
                json!({
                    "index": f.index, "kind": f.kind_name(), "service": f.service, "subject": f.subject,
                    "started_s": f.started_s, "ended_s": f.ended_s, "tick_start": f.tick_start,
                    "tick_end": f.tick_end, "detail": f.detail, "skipped": f.skipped,
                    "back_s": f.back_s, "recovery_s": f.recovery_s, "events": f.events, "missing_events": f.missing_events,
                    "unexplained_events": f.unexplained_events, "lost_samples": f.lost_samples,
                    "repair": f.repair, "repaired_s": f.repaired_s,
                })
            })
            .collect();
        let rss: Vec<serde_json::Value> = self
            .rss
            .iter()
            .map(|v| {
                json!({
                    "service": v.service, "start_kib": v.start_kib, "warm_up_kib": v.warm_kib,
                    "end_kib": v.end_kib, "peak_kib": v.peak_kib, "limit_kib": v.limit_kib,
                    "bounded": v.bounded(), "processes": v.processes,
                    "last_process_slope_mib_per_h": v.slope_mib_per_h,
                    "fds_start": v.fds.0, "fds_end": v.fds.1,
                })
            })
            .collect();
        let files: Vec<serde_json::Value> = self
            .files
            .iter()
            .map(|f| {
                json!({
                    "file": f.path.file_name().unwrap_or_default().to_string_lossy(),
                    "incarnation": f.incarnation, "index": f.index, "complete": f.complete,
                    "recovered": f.recovered.as_ref().map(|p| p.display().to_string()),
                    "problems": f.problems, "messages": f.messages,
                    "first_tick": f.ticks.map(|t| t.0), "last_tick": f.ticks.map(|t| t.1),
                    "span_s": f.span_s, "gaps_recorded": f.gaps_recorded, "gaps_counted": f.gaps_counted,
                })
            })
            .collect();
        json!({
            "seed": self.settings.seed,
            "minutes": self.settings.minutes,
            "soak_s": self.run.soak_s,
            "wall_s": self.wall_s,
            "reproduce": self.settings.reproduce(),
            "revision": revision(),
            "rotate_seconds": ROTATE_SECONDS,
            "formed_at_end": self.run.formed_at_end,
            "health_at_end": self.run.health_at_end,
            "restarts_at_end": self.run.restarts_at_end,
            "by_kind": by_kind,
            "unrecorded_ticks_per_recorder_restart": self.unrecorded_ticks(),
            "gaps_outside_faults": self.gaps_outside_faults.iter().map(|g| json!({"topic": g.topic, "tick": g.tick, "missing": g.missing})).collect::<Vec<_>>(),
            "rss": rss,
            "files": files,
            "faults": faults,
            "failures": self.failures(),
        })
    }

    /// The report as Markdown.
    #[must_use]
    pub fn markdown(&self) -> String {
        let mut md = String::new();
        let secs = |v: Option<f64>| v.map_or_else(|| "–".to_owned(), |s| format!("{s:.1} s"));
        let mib = |k: Option<u64>| k.map_or_else(|| "–".to_owned(), |k| format!("{:.1}", k as f64 / 1024.0));
        let _ = writeln!(md, "# Soak report\n");
        let _ = writeln!(
            md,
            "Seed {}, {} min of faults ({:.0} s with the last recovery; {:.0} s wall with bring-up and checks), \
             revision {}. Reproduce: `{}`.\n",
            self.settings.seed,
            self.settings.minutes,
            self.run.soak_s,
            self.wall_s,
            revision(),
            self.settings.reproduce()
        );
        let failures = self.failures();
        if failures.is_empty() {
            let _ = writeln!(md, "**Passed**: every rule held.\n");
        } else {
            let _ = writeln!(md, "**Failed** ({}):\n", failures.len());
            for f in &failures {
                let _ = writeln!(md, "- {f}");
            }
            md.push('\n');
        }
        let _ = writeln!(md, "## Faults by kind\n");
        let _ = writeln!(
            md,
            "| kind | injected | recovered | back p50 | back max | in formation p50 | in formation max | samples lost | design |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|");
        for k in FaultKind::ALL {
            let (r, b) = (self.recoveries(k), self.backs(k));
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                k.name(),
                self.count(k),
                r.len(),
                secs(percentile(&b, 0.5)),
                secs(percentile(&b, 1.0)),
                secs(percentile(&r, 0.5)),
                secs(percentile(&r, 1.0)),
                self.lost(k),
                if k.lossless() { "loses none" } else { "counted" }
            );
        }
        let graced: Vec<String> = FaultKind::ALL
            .iter()
            .filter(|k| k.is_kill())
            .map(|k| format!("{} {} of {}", k.name(), self.within_grace(*k), self.count(*k)))
            .collect();
        let _ = writeln!(
            md,
            "\nKills whose restart beat the plant's 250 ms grace for a vanished token (so, by design, no \
             peer-left / peer-joined events): {}.",
            graced.join(", ")
        );
        let outside: u64 = self.gaps_outside_faults.iter().map(|g| g.missing).sum();
        let _ = writeln!(
            md,
            "\nSamples lost outside every fault: {outside}. Ticks on no file while the recorder restarted: {:?}.\n",
            self.unrecorded_ticks()
        );
        let _ = writeln!(md, "## Memory (RSS, MiB)\n");
        let _ = writeln!(
            md,
            "| service | start | warm-up | end | peak | limit | bounded | processes | last process, MiB/h | fds start → end |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
        for v in &self.rss {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} → {} |",
                v.service,
                mib(v.start_kib),
                mib(v.warm_kib),
                mib(v.end_kib),
                mib(v.peak_kib),
                mib(v.limit_kib),
                if v.bounded() { "yes" } else { "**no**" },
                v.processes,
                v.slope_mib_per_h.map_or_else(|| "–".to_owned(), |s| format!("{s:+.1}")),
                v.fds.0.map_or_else(|| "–".to_owned(), |n| n.to_string()),
                v.fds.1.map_or_else(|| "–".to_owned(), |n| n.to_string()),
            );
        }
        let _ = writeln!(md, "\n## Recordings\n");
        if !self.recordings_read {
            let _ =
                writeln!(md, "Not read yet: this is the preliminary report, written as the faults ended.");
        }
        let _ = writeln!(
            md,
            "| file | complete | repaired | messages | ticks | span | gaps (recorded / counted) |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|---|");
        for f in &self.files {
            let recorded: u64 = f.gaps_recorded.as_ref().map_or(0, |g| g.values().sum());
            let counted: u64 = f.gaps_counted.values().sum();
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {:.1} s | {} / {} |",
                f.path.file_name().unwrap_or_default().to_string_lossy(),
                if f.complete { "yes" } else { "no (cut)" },
                if f.recovered.is_some() { "yes" } else { "–" },
                f.messages,
                f.ticks.map_or_else(|| "–".to_owned(), |(a, b)| format!("{a}–{b}")),
                f.span_s,
                if f.gaps_recorded.is_some() { recorded.to_string() } else { "–".to_owned() },
                counted
            );
        }
        let _ = writeln!(md, "\n## Every fault\n");
        let _ = writeln!(md, "| # | at | kind | target | what | back | in formation | lost | events |");
        let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|");
        for f in &self.run.faults {
            let _ = writeln!(
                md,
                "| {} | {:.1} s | {} | {} | {} | {} | {} | {} | {} |",
                f.index,
                f.started_s,
                f.kind_name(),
                f.service,
                match (&f.skipped, &f.repair) {
                    (Some(why), _) => format!("skipped: {why}"),
                    (None, Some(repair)) => format!(
                        "{}; **not recovered**, then the soak {repair} ({} to formation)",
                        f.detail,
                        secs(f.repaired_s)
                    ),
                    (None, None) => f.detail.clone(),
                },
                secs(f.back_s),
                secs(f.recovery_s),
                f.lost_samples,
                f.events.join(", ")
            );
        }
        md
    }

    /// Every fault as CSV.
    #[must_use]
    pub fn faults_csv(&self) -> String {
        let mut csv = String::from(
            "index,kind,service,subject,started_s,ended_s,tick_start,tick_end,back_s,recovery_s,lost_samples,detail,skipped\n",
        );
        let quote = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
        for f in &self.run.faults {
            let _ = writeln!(
                csv,
                "{},{},{},{},{:.3},{:.3},{},{},{},{},{},{},{}",
                f.index,
                f.kind_name(),
                f.service,
                f.subject,
                f.started_s,
                f.ended_s,
                f.tick_start,
                f.tick_end,
                f.back_s.map_or_else(String::new, |s| format!("{s:.3}")),
                f.recovery_s.map_or_else(String::new, |s| format!("{s:.3}")),
                f.lost_samples,
                quote(&f.detail),
                quote(f.skipped.as_deref().unwrap_or("")),
            );
        }
        csv
    }

    /// Writes `report.json`, `report.md`, `faults.csv`, `rss.csv` and `rss.svg` into the
    /// output folder; returns their paths.
    ///
    /// # Panics
    /// When a file cannot be written.
    #[must_use]
    pub fn write(&self) -> Vec<PathBuf> {
        let out = &self.settings.out;
        std::fs::create_dir_all(out).unwrap_or_else(|e| panic!("{}: {e}", out.display()));
        let title =
            format!("RSS per service, soak seed {}, {} min", self.settings.seed, self.settings.minutes);
        let files = [
            ("report.json", serde_json::to_string_pretty(&self.json()).unwrap_or_default() + "\n"),
            ("report.md", self.markdown()),
            ("faults.csv", self.faults_csv()),
            ("rss.csv", rss_csv(&self.run.rss)),
            ("rss.svg", rss_svg(&self.run.rss, &self.run.faults, &title)),
        ];
        files
            .into_iter()
            .map(|(name, text)| {
                let path = out.join(name);
                std::fs::write(&path, text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                path
            })
            .collect()
    }
}

/// Every memory reading as CSV (`t_s,service,pid,restarts,rss_kib,fds`; empty fields while
/// a service was not running).
#[must_use]
pub fn rss_csv(samples: &[RssSample]) -> String {
    let mut csv = String::from("t_s,service,pid,restarts,rss_kib,fds\n");
    let opt = |v: Option<u64>| v.map_or_else(String::new, |v| v.to_string());
    for s in samples {
        let _ = writeln!(
            csv,
            "{:.1},{},{},{},{},{}",
            s.t_s,
            s.service,
            s.pid,
            s.restarts,
            opt(s.rss_kib),
            opt(s.fds)
        );
    }
    csv
}

/// A round step for an axis spanning `span` in about `ticks` steps: 1, 2 or 5 × 10ⁿ.
fn nice_step(span: f64, ticks: f64) -> f64 {
    let raw = (span / ticks).max(f64::MIN_POSITIVE);
    let magnitude = 10_f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * magnitude).find(|s| *s >= raw).unwrap_or(10.0 * magnitude)
}

/// Line colours, one per service (Okabe–Ito, readable by colour-blind readers, and grey).
const PALETTE: [&str; 8] =
    ["#0072B2", "#E69F00", "#009E73", "#56B4E9", "#CC79A7", "#D55E00", "#F0E442", "#555555"];

/// RSS (MiB) against time (minutes), one line per service, a line broken where its
/// service was not running; every fault a faint vertical line, kills darker.
#[must_use]
pub fn rss_svg(samples: &[RssSample], faults: &[FaultRecord], title: &str) -> String {
    let (width, height) = (960.0, 520.0);
    let (left, right, top, bottom) = (70.0, 200.0, 50.0, 60.0);
    let (plot_w, plot_h) = (width - left - right, height - top - bottom);
    let t_max = samples.iter().map(|s| s.t_s).fold(60.0_f64, f64::max) / 60.0;
    let peak = samples.iter().filter_map(|s| s.rss_kib).max().unwrap_or(1024) as f64 / 1024.0;
    let y_step = nice_step(peak, 6.0);
    let y_max = (peak / y_step).ceil().max(1.0) * y_step;
    let x_step = nice_step(t_max, 10.0);
    let x = |minutes: f64| left + plot_w * minutes / t_max;
    let y = |mib: f64| top + plot_h * (1.0 - mib / y_max);
    let mut svg = String::new();
    let _ = writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="DejaVu Sans, sans-serif" font-size="12">"#
    );
    let _ = writeln!(svg, r#"<rect width="{width}" height="{height}" fill="white"/>"#);
    let _ = writeln!(
        svg,
        r#"<text x="{}" y="28" font-size="16" text-anchor="middle">{}</text>"#,
        left + plot_w / 2.0,
        escape(title)
    );
    // Grid and axes.
    let mut v = 0.0;
    while v <= y_max + 1e-9 {
        let _ = writeln!(
            svg,
            r##"<line x1="{left}" x2="{}" y1="{:.1}" y2="{:.1}" stroke="#e0e0e0"/>"##,
            left + plot_w,
            y(v),
            y(v)
        );
        let _ = writeln!(
            svg,
            r#"<text x="{}" y="{:.1}" text-anchor="end">{}</text>"#,
            left - 6.0,
            y(v) + 4.0,
            trim_number(v)
        );
        v += y_step;
    }
    let mut t = 0.0;
    while t <= t_max + 1e-9 {
        let _ = writeln!(
            svg,
            r##"<line x1="{:.1}" x2="{:.1}" y1="{top}" y2="{}" stroke="#f0f0f0"/>"##,
            x(t),
            x(t),
            top + plot_h
        );
        let _ = writeln!(
            svg,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{}</text>"#,
            x(t),
            top + plot_h + 18.0,
            trim_number(t)
        );
        t += x_step;
    }
    for f in faults.iter().filter(|f| f.skipped.is_none()) {
        let colour = if f.kind.is_some_and(FaultKind::is_kill) { "#bbbbbb" } else { "#e8e8e8" };
        let at = x(f.started_s / 60.0);
        let _ = writeln!(
            svg,
            r#"<line x1="{at:.1}" x2="{at:.1}" y1="{top}" y2="{}" stroke="{colour}" stroke-dasharray="3,3"><title>{} {}</title></line>"#,
            top + plot_h,
            f.kind_name(),
            escape(&f.service)
        );
    }
    let _ = writeln!(
        svg,
        r##"<rect x="{left}" y="{top}" width="{plot_w}" height="{plot_h}" fill="none" stroke="#333"/>"##
    );
    let _ = writeln!(
        svg,
        r#"<text x="{}" y="{}" text-anchor="middle">time (min)</text>"#,
        left + plot_w / 2.0,
        height - 18.0
    );
    let _ = writeln!(
        svg,
        r#"<text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">RSS (MiB)</text>"#,
        top + plot_h / 2.0,
        top + plot_h / 2.0
    );
    // One line per service; a reading without a process breaks it.
    for (i, service) in SERVICES.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        let mut path = String::new();
        let mut pen_down = false;
        let mut last = None;
        let mut last_pid = None;
        let mut restarts = String::new();
        for s in samples.iter().filter(|s| s.service == *service) {
            match s.rss_kib {
                Some(kib) => {
                    let (px, py) = (x(s.t_s / 60.0), y(kib as f64 / 1024.0));
                    let _ = write!(path, "{}{px:.1},{py:.1} ", if pen_down { "L" } else { "M" });
                    // A new process: a ring where its first reading is.
                    if last_pid.is_some_and(|p| p != s.pid) {
                        let _ = writeln!(
                            restarts,
                            r#"<circle cx="{px:.1}" cy="{py:.1}" r="3.5" fill="white" stroke="{colour}" stroke-width="1.5"/>"#
                        );
                    }
                    pen_down = true;
                    last = Some(kib);
                    last_pid = Some(s.pid);
                }
                None => pen_down = false,
            }
        }
        svg.push_str(&restarts);
        if !path.is_empty() {
            let _ = writeln!(
                svg,
                r#"<path d="{}" fill="none" stroke="{colour}" stroke-width="1.8"><title>{service}</title></path>"#,
                path.trim_end()
            );
        }
        let ly = top + 14.0 + 20.0 * i as f64;
        let lx = left + plot_w + 16.0;
        let _ = writeln!(
            svg,
            r#"<line x1="{lx}" x2="{}" y1="{ly}" y2="{ly}" stroke="{colour}" stroke-width="3"/>"#,
            lx + 22.0
        );
        let end = last.map_or_else(String::new, |k| format!(" ({:.1})", k as f64 / 1024.0));
        let _ = writeln!(svg, r#"<text x="{}" y="{}">{service}{end}</text>"#, lx + 28.0, ly + 4.0);
    }
    let ly = top + 14.0 + 20.0 * SERVICES.len() as f64 + 10.0;
    let lx = left + plot_w + 16.0;
    let _ = writeln!(
        svg,
        r##"<line x1="{}" x2="{}" y1="{}" y2="{}" stroke="#bbbbbb" stroke-dasharray="3,3"/>"##,
        lx + 11.0,
        lx + 11.0,
        ly - 8.0,
        ly + 8.0
    );
    let _ = writeln!(svg, r#"<text x="{}" y="{}">a kill (others fainter)</text>"#, lx + 28.0, ly + 4.0);
    let ly = ly + 20.0;
    let _ = writeln!(
        svg,
        r##"<circle cx="{}" cy="{ly}" r="3.5" fill="white" stroke="#333" stroke-width="1.5"/>"##,
        lx + 11.0
    );
    let _ = writeln!(svg, r#"<text x="{}" y="{}">a new process</text>"#, lx + 28.0, ly + 4.0);
    let _ = writeln!(
        svg,
        r##"<text x="{}" y="{}" font-size="10" fill="#666">(end RSS, MiB)</text>"##,
        lx,
        ly + 26.0
    );
    svg.push_str("</svg>\n");
    svg
}

fn trim_number(v: f64) -> String {
    let s = format!("{v:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_owned()
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_gives_the_same_schedule_and_every_round_holds_every_kind() {
        let draw = |seed| {
            let mut s = Schedule::new(seed);
            (0..18).map(|_| s.next_fault()).collect::<Vec<_>>()
        };
        assert_eq!(draw(16), draw(16));
        assert_ne!(draw(16), draw(17));
        for round in draw(16).chunks(FaultKind::RANDOM.len()) {
            let kinds: BTreeSet<FaultKind> = round.iter().map(|p| p.kind).collect();
            assert_eq!(kinds.len(), FaultKind::RANDOM.len(), "{round:?}");
        }
        for p in draw(3) {
            assert!(p.quiet_before >= Duration::from_secs(2) && p.quiet_before < Duration::from_secs(6));
            if p.kind == FaultKind::LinkCut {
                assert!(p.hold >= Duration::from_secs(3) && p.hold < Duration::from_secs(6), "{p:?}");
            }
            if p.kind == FaultKind::KillFollower {
                assert!(p.service.starts_with("follower-") && p.service.ends_with(&p.subject), "{p:?}");
            }
        }
    }

    #[test]
    fn formation_changes_never_repeat_the_shape_before() {
        let mut s = Schedule::new(5);
        let mut last = "square";
        for _ in 0..50 {
            let (shape, spacing) = s.next_formation();
            assert_ne!(shape, last);
            assert!(SHAPES.contains(&shape) && SPACINGS.contains(&spacing));
            last = shape;
        }
    }

    #[test]
    fn the_generator_stays_in_range() {
        let mut rng = Rng::new(1);
        for _ in 0..1000 {
            assert!(rng.below(3) < 3);
            let v = rng.between(2.0, 6.0);
            assert!((2.0..6.0).contains(&v));
        }
        let mut items = [1, 2, 3, 4, 5];
        rng.shuffle(&mut items);
        let mut sorted = items;
        sorted.sort_unstable();
        assert_eq!(sorted, [1, 2, 3, 4, 5]);
    }

    #[test]
    fn sequence_counts_follow_the_recorder_rule() {
        let mut c = SequenceCount::default();
        assert_eq!(c.observe(10), 0, "the first number is the baseline");
        assert_eq!(c.observe(11), 0);
        assert_eq!(c.observe(15), 3);
        assert_eq!(c.observe(12), 0, "late: ignored");
        assert_eq!(c.observe(0), 0, "a restarted publisher");
        assert_eq!(c.observe(1), 0);
        assert_eq!(c.observe(4), 2);
    }

    #[test]
    fn percentiles_are_nearest_rank() {
        assert_eq!(percentile(&[], 0.5), None);
        assert_eq!(percentile(&[3.0], 0.5), Some(3.0));
        assert_eq!(percentile(&[4.0, 1.0, 3.0, 2.0], 0.5), Some(2.0));
        assert_eq!(percentile(&[4.0, 1.0, 3.0, 2.0], 1.0), Some(4.0));
        assert_eq!(percentile(&[5.0, 1.0, 3.0], 0.5), Some(3.0));
    }

    #[test]
    fn rotated_files_belong_to_their_incarnation() {
        let f = |name: &str| incarnation_of(Path::new(name));
        assert_eq!(
            f("/r/soak-paper-fit-stable-tracking-level0-run0-1798034751.mcap"),
            ("soak-paper-fit-stable-tracking-level0-run0-1798034751".into(), 0)
        );
        assert_eq!(
            f("/r/soak-paper-fit-stable-tracking-level0-run0-1798034751-0003.mcap"),
            ("soak-paper-fit-stable-tracking-level0-run0-1798034751".into(), 3)
        );
        assert_eq!(f("/r/x-1798034751-restart1-0001.mcap"), ("x-1798034751-restart1".into(), 1));
    }

    fn sample(t_s: f64, service: &str, pid: u32, mib: f64) -> RssSample {
        RssSample {
            t_s,
            service: service.into(),
            pid,
            restarts: 0,
            rss_kib: Some((mib * 1024.0) as u64),
            fds: Some(20),
        }
    }

    #[test]
    fn memory_may_grow_by_the_margin_and_no_more() {
        let flat: Vec<RssSample> =
            (0..20).map(|i| sample(f64::from(i) * 10.0, "plant", 7, 30.0 + f64::from(i) * 0.1)).collect();
        let v = rss_verdicts(&flat);
        let plant = v.iter().find(|v| v.service == "plant").unwrap();
        assert!(plant.bounded(), "{plant:?}");
        assert_eq!(plant.warm_kib, Some((30.6 * 1024.0) as u64));
        let leaking: Vec<RssSample> =
            (0..20).map(|i| sample(f64::from(i) * 10.0, "plant", 7, 30.0 + f64::from(i) * 3.0)).collect();
        let v = rss_verdicts(&leaking);
        let plant = v.iter().find(|v| v.service == "plant").unwrap();
        assert!(!plant.bounded(), "{plant:?}");
        assert!(plant.slope_mib_per_h.unwrap() > 700.0, "{plant:?}");
        // A service never read has no verdict to pass.
        assert!(!v.iter().find(|v| v.service == "live").unwrap().bounded());
    }

    #[test]
    fn events_are_accounted_to_the_fault_they_follow() {
        let event = |kind: v1::FleetEventKind, subject: &str| v1::FleetEvent {
            kind: kind as i32,
            subject: subject.into(),
            ..v1::FleetEvent::default()
        };
        use v1::FleetEventKind as K;
        let events = vec![
            event(K::PeerJoined, "f1"), // bring-up: before every fault
            event(K::PeerLeft, "f2"),
            event(K::RobotStopped, "f2"),
            event(K::PeerJoined, "f2"),
            event(K::RobotResumed, "f2"),
            event(K::RobotStopped, "f3"), // during the recorder's kill: unexplained
            event(K::PeerLeft, "recorder"),
        ];
        let mut faults = vec![
            FaultRecord {
                kind: Some(FaultKind::KillFollower),
                subject: "f2".into(),
                event_mark: 1,
                ..FaultRecord::default()
            },
            FaultRecord {
                kind: Some(FaultKind::KillRecorder),
                subject: "recorder".into(),
                event_mark: 5,
                ..FaultRecord::default()
            },
        ];
        account_events(&mut faults, &events);
        assert!(faults[0].missing_events.is_empty(), "{:?}", faults[0]);
        assert!(faults[0].unexplained_events.is_empty(), "{:?}", faults[0]);
        assert_eq!(
            faults[1].missing_events,
            vec!["as many peer-joined recorder as peer-left recorder (seen 0 and 1)".to_owned()]
        );
        assert_eq!(faults[1].unexplained_events, vec!["robot-stopped f3".to_owned()]);
        // Events after a repair began are the soak's own kills, not the fault's.
        faults[1].repair_mark = Some(5);
        account_events(&mut faults, &events);
        assert!(faults[1].unexplained_events.is_empty(), "{:?}", faults[1]);
        assert_eq!(faults[1].events.len(), 2, "the window still lists them: {:?}", faults[1]);
    }

    #[test]
    fn gaps_belong_to_the_fault_whose_ticks_hold_them() {
        let mut faults = vec![
            FaultRecord {
                kind: Some(FaultKind::LinkCut),
                tick_start: 100,
                tick_end: 600,
                ..FaultRecord::default()
            },
            FaultRecord {
                kind: Some(FaultKind::KillLeader),
                tick_start: 1000,
                tick_end: 1500,
                ..FaultRecord::default()
            },
        ];
        let site = |tick, missing| GapSite { topic: "/robot/f1/cmd".into(), tick, missing };
        let files = vec![FileCheck {
            gap_sites: vec![site(300, 40), site(650, 2), site(900, 1)],
            ..FileCheck::default()
        }];
        let outside = attribute_gaps(&mut faults, &files);
        assert_eq!(faults[0].lost_samples, 42);
        assert_eq!(faults[1].lost_samples, 0);
        assert_eq!(outside, vec![site(900, 1)]);
    }

    #[test]
    fn the_figure_has_a_line_per_service_broken_at_a_restart() {
        let mut samples = vec![];
        for i in 0..10 {
            for (j, service) in SERVICES.iter().enumerate() {
                let mut s = sample(f64::from(i) * 10.0, service, 100 + j as u32, 20.0 + j as f64);
                if *service == "recorder" && i == 4 {
                    s.rss_kib = None;
                    s.pid = 0;
                }
                samples.push(s);
            }
        }
        let svg = rss_svg(&samples, &[], "t <1>");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<path ").count(), SERVICES.len());
        assert!(svg.contains("t &lt;1&gt;"));
        let recorder = svg.lines().find(|l| l.contains("<title>recorder</title>")).unwrap();
        assert_eq!(recorder.matches('M').count(), 2, "{recorder}");
    }

    #[test]
    fn nice_steps_are_round() {
        assert_eq!(nice_step(30.0, 6.0), 5.0);
        assert_eq!(nice_step(2.0, 10.0), 0.2);
        assert_eq!(nice_step(120.0, 6.0), 20.0);
    }
}
