//! A docker-compose fleet for the end-to-end tests: builds the image from the release
//! binaries with `scripts/build-images.sh`, brings `deploy/docker-compose.yml` up under a
//! project name of its own, and always takes everything down again (containers, network,
//! volumes, image) when dropped, whether the test passed or not. The fleet is secured as a
//! user's is: its `pki` service hands the operator's bundle to a host folder of the test's.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Command, Output};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flotilla_proto::{decode, v1};

use crate::{free_port, run_with_timeout, workspace_root};

/// Runs `command`, returning its status and output as one text.
pub fn run_text(command: &mut Command, timeout: Duration) -> Result<String, String> {
    let out = run_with_timeout(command, timeout);
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
        .trim()
        .to_owned();
    if out.status.success() { Ok(text) } else { Err(format!("{command:?}: {}: {text}", out.status)) }
}

/// The network interface of the namespace of host process `pid` (the container's one).
fn interface_of(pid: u32) -> Result<String, String> {
    let links = run_text(
        Command::new("nsenter").args(["-t", &pid.to_string(), "-n", "ip", "-o", "link", "show"]),
        Duration::from_secs(10),
    )?;
    // Lines such as `2: eth0@if45: <…>`.
    links
        .lines()
        .filter_map(|l| l.split(':').nth(1))
        .map(|name| name.trim().split('@').next().unwrap_or("").to_owned())
        .find(|name| !name.is_empty() && name != "lo")
        .ok_or_else(|| format!("no interface but lo in the namespace of pid {pid}: {links}"))
}

/// `tc ARGS` run in the network namespace of host process `pid`.
fn tc(pid: u32, args: &[&str]) -> Result<String, String> {
    let pid = pid.to_string();
    let mut all = vec!["-t", pid.as_str(), "-n", "tc"];
    all.extend_from_slice(args);
    run_text(Command::new("nsenter").args(&all), Duration::from_secs(10))
}

/// Puts a token bucket of `rate_kbit` on the egress of host process `pid`'s container: what
/// it sends queues (at most 200 ms, then it is dropped) behind the rate, as on a congested
/// radio link. Returns what was done; [`lift_egress`] takes it off.
pub fn limit_egress(pid: u32, rate_kbit: u32) -> Result<String, String> {
    let interface = interface_of(pid)?;
    let rate = format!("{rate_kbit}kbit");
    tc(
        pid,
        &[
            "qdisc", "add", "dev", &interface, "root", "tbf", "rate", &rate, "burst", "32kbit", "latency",
            "200ms",
        ],
    )?;
    Ok(format!("{rate} on {interface} of pid {pid}"))
}

/// Takes [`limit_egress`]'s limit off again.
pub fn lift_egress(pid: u32) -> Result<String, String> {
    let interface = interface_of(pid)?;
    tc(pid, &["qdisc", "del", "dev", &interface, "root"])
}

/// The Compose command this machine has: `docker compose` (the plugin) or `docker-compose`.
fn compose_command() -> Vec<String> {
    let plugin = Command::new("docker").args(["compose", "version"]).output();
    if plugin.is_ok_and(|o| o.status.success()) {
        return vec!["docker".into(), "compose".into()];
    }
    let standalone = Command::new("docker-compose").arg("version").output();
    assert!(
        standalone.is_ok_and(|o| o.status.success()),
        "neither `docker compose` nor `docker-compose` runs: the compose tests need Docker Engine and Compose"
    );
    vec!["docker-compose".into()]
}

/// The build profile whose binaries the image carries and the host's operator CLI runs:
/// `FLOTILLA_IMAGE_PROFILE`, `release` unless it says `debug` (the test script's choice:
/// the same code, and the one profile it builds).
#[must_use]
pub fn image_profile() -> &'static str {
    match std::env::var("FLOTILLA_IMAGE_PROFILE").as_deref() {
        Ok("debug") => "debug",
        _ => "release",
    }
}

/// The host's `flotilla` binary of [`image_profile`].
#[must_use]
pub fn host_flotilla() -> PathBuf {
    workspace_root().join("target").join(image_profile()).join("flotilla")
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

/// Runs `docker ARGS`, returning its output.
pub fn docker(args: &[&str]) -> Output {
    run_with_timeout(Command::new("docker").args(args), Duration::from_secs(120))
}

/// A running compose fleet.
pub struct ComposeFleet {
    compose: Vec<String>,
    project: String,
    image: String,
    /// The fleet name (`flotilla/<fleet>/…`).
    pub fleet: String,
    /// The plant's port published on the host's loopback.
    pub port: u16,
    /// The live view's Foxglove WebSocket port published on the host's loopback (compose
    /// files with a `live` service).
    pub live_port: u16,
    /// The compose file, relative to the workspace.
    file: &'static str,
    /// Settings beyond the common ones (FLOTILLA_MODE, FLOTILLA_TICKS, …).
    settings: Vec<(String, String)>,
    record_dir: tempfile::TempDir,
    operator_pki: tempfile::TempDir,
    down: bool,
    final_logs: String,
}

impl ComposeFleet {
    /// Builds the image (tagged for this test run) and brings the fleet up.
    ///
    /// # Panics
    /// When the binaries of [`image_profile`] are missing, the image does not build or
    /// Compose fails.
    #[must_use]
    pub fn up(fleet: &str) -> Self {
        Self::up_file(fleet, "deploy/docker-compose.yml", &[])
    }

    /// Builds the image and brings up the fleet of compose file `file` (relative to the
    /// workspace) with `settings` in its environment beside the common ones.
    ///
    /// # Panics
    /// As [`ComposeFleet::up`].
    #[must_use]
    pub fn up_file(fleet: &str, file: &'static str, settings: &[(&str, &str)]) -> Self {
        let compose = compose_command();
        let id = std::process::id();
        let image = format!("flotilla-e2e:{id}");
        let build = run_with_timeout(
            Command::new("bash")
                .arg(workspace_root().join("scripts/build-images.sh"))
                .args(["--no-build", "--profile", image_profile(), "--tag", &image])
                .current_dir(workspace_root()),
            Duration::from_secs(300),
        );
        assert!(
            build.status.success(),
            "image build failed (it needs the {} binaries built first: cargo build{} --workspace --bins):\n{}",
            image_profile(),
            if image_profile() == "release" { " --release" } else { "" },
            text(&build)
        );
        let this = Self {
            compose,
            project: format!("flotilla-e2e-{id}"),
            image,
            fleet: fleet.to_owned(),
            port: free_port(),
            live_port: free_port(),
            file,
            settings: settings.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect(),
            record_dir: tempfile::tempdir().unwrap(),
            operator_pki: tempfile::tempdir().unwrap(),
            down: false,
            final_logs: String::new(),
        };
        let out = this.compose(&["up", "-d", "--no-build"]);
        assert!(out.status.success(), "compose up failed:\n{}\n{}", text(&out), this.logs());
        this
    }

    /// `<compose> -p PROJECT -f FILE ARGS` with this fleet's settings.
    pub fn compose(&self, args: &[&str]) -> Output {
        let mut command = Command::new(&self.compose[0]);
        command
            .args(&self.compose[1..])
            .arg("-p")
            .arg(&self.project)
            .arg("-f")
            .arg(workspace_root().join(self.file))
            .args(args)
            .envs(self.settings.iter().map(|(k, v)| (k, v)))
            .env("FLOTILLA_IMAGE", &self.image)
            .env("FLOTILLA_FLEET", &self.fleet)
            .env("FLOTILLA_PORT", self.port.to_string())
            .env("FLOTILLA_LIVE_PORT", self.live_port.to_string())
            .env("FLOTILLA_RECORD_DIR", self.record_dir.path())
            .env("FLOTILLA_OPERATOR_PKI", self.operator_pki.path());
        run_with_timeout(&mut command, Duration::from_secs(180))
    }

    /// The container id of a service.
    ///
    /// # Panics
    /// When the service has no container.
    #[must_use]
    pub fn container(&self, service: &str) -> String {
        let out = self.compose(&["ps", "-q", service]);
        let id = String::from_utf8_lossy(&out.stdout).trim().to_owned();
        assert!(!id.is_empty(), "no container for {service}:\n{}", text(&out));
        id
    }

    /// The Docker network the fleet runs on.
    #[must_use]
    pub fn network(&self) -> String {
        self.network_named("fleet")
    }

    /// The Docker network of the compose file's network `name`.
    #[must_use]
    pub fn network_named(&self, name: &str) -> String {
        // Compose names it <project>_<network>; the project name is lower-cased.
        format!("{}_{name}", self.project.to_lowercase())
    }

    /// `docker inspect -f FORMAT` of a service's container.
    #[must_use]
    pub fn inspect(&self, service: &str, format: &str) -> String {
        let out = docker(&["inspect", "-f", format, &self.container(service)]);
        String::from_utf8_lossy(&out.stdout).trim().to_owned()
    }

    /// The endpoint host tools connect to.
    #[must_use]
    pub fn endpoint(&self) -> String {
        format!("{}/127.0.0.1:{}", flotilla_fleet::args::SECURE_SCHEME, self.port)
    }

    /// The operator's bundle on the host (the `pki` service's output): `--pki` of host tools.
    #[must_use]
    pub fn operator_pki(&self) -> PathBuf {
        self.operator_pki.path().to_path_buf()
    }

    /// Copies a service's own bundle (its `/pki`) out of its container into `out`.
    ///
    /// # Panics
    /// When `docker cp` fails.
    pub fn copy_bundle(&self, service: &str, out: &std::path::Path) {
        let from = format!("{}:/pki/.", self.container(service));
        let copied = docker(&["cp", &from, out.to_str().unwrap()]);
        assert!(copied.status.success(), "docker cp {from}: {}", text(&copied));
    }

    /// Where the recorder writes, on the host.
    #[must_use]
    pub fn record_dir(&self) -> PathBuf {
        self.record_dir.path().to_path_buf()
    }

    /// The last lines of every container's log.
    #[must_use]
    pub fn logs(&self) -> String {
        text(&self.compose(&["logs", "--no-color", "--tail", "60"]))
    }

    /// `compose down`: every container gets SIGTERM and its grace period; the PKI's volumes
    /// go too (the recordings are on the host). What the containers said last, and how each
    /// ended, is kept for [`ComposeFleet::final_logs`].
    pub fn down(&mut self) -> Output {
        self.down = true;
        let stopped = self.compose(&["stop", "--timeout", "30"]);
        let states = self.compose(&["ps", "-a"]);
        self.final_logs = format!("{}\n{}\n{}", text(&stopped), text(&states), self.logs());
        self.compose(&["down", "--remove-orphans", "--volumes", "--timeout", "30"])
    }

    /// After [`ComposeFleet::down`]: each container's state and last log lines as they
    /// stopped.
    #[must_use]
    pub fn final_logs(&self) -> &str {
        &self.final_logs
    }
}

impl Drop for ComposeFleet {
    fn drop(&mut self) {
        if !self.down {
            let _ = self.compose(&["down", "--remove-orphans", "--volumes", "--timeout", "10"]);
        }
        let _ = docker(&["image", "rm", "--force", &self.image]);
    }
}

/// What a host-side Zenoh client has seen of the fleet, latest first per robot.
#[derive(Debug, Default)]
pub struct Observed {
    /// Per robot: when the latest state arrived, its pose (x, y) and applied (v, ω).
    pub states: BTreeMap<String, (Instant, [f64; 2], [f64; 2])>,
    /// Per follower: when the latest error sample arrived and its |(x_e, y_e)|.
    pub errors: BTreeMap<String, (Instant, f64)>,
    /// Every fleet event, in arrival order.
    pub events: Vec<v1::FleetEvent>,
}

impl Observed {
    /// Whether every follower's latest error is under `threshold` metres and fresh.
    #[must_use]
    pub fn formed(&self, followers: &[&str], threshold: f64) -> bool {
        followers.iter().all(|id| {
            self.errors
                .get(*id)
                .is_some_and(|(at, e)| at.elapsed() < Duration::from_millis(500) && *e < threshold)
        })
    }

    /// The latest applied (v, ω) of a robot, if its state is fresh.
    #[must_use]
    pub fn applied(&self, robot: &str) -> Option<[f64; 2]> {
        self.states.get(robot).filter(|(at, _, _)| at.elapsed() < Duration::from_millis(500)).map(|s| s.2)
    }

    /// Whether an event of `kind` about `subject` has been seen.
    #[must_use]
    pub fn saw(&self, kind: &str, subject: &str) -> bool {
        self.events.iter().any(|e| e.kind_name() == kind && e.subject == subject)
    }
}

/// Subscribes a Zenoh client session to the fleet's states, errors and events.
pub async fn observe(
    session: &zenoh::Session,
    fleet: &str,
) -> (Arc<Mutex<Observed>>, Vec<zenoh::pubsub::Subscriber<()>>) {
    let observed = Arc::new(Mutex::new(Observed::default()));
    let lock = |o: &Arc<Mutex<Observed>>| Arc::clone(o);
    let o = lock(&observed);
    let states = session
        .declare_subscriber(format!("flotilla/{fleet}/robot/*/state"))
        .callback(move |sample| {
            if let Ok(m) = decode::<v1::RobotState>(&sample.payload().to_bytes()) {
                let pose = m.pose.unwrap_or_default();
                let applied = m.applied.unwrap_or_default();
                o.lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .states
                    .insert(m.robot_id, (Instant::now(), [pose.x, pose.y], [applied.v, applied.omega]));
            }
        })
        .await
        .unwrap();
    let o = lock(&observed);
    let errors = session
        .declare_subscriber(format!("flotilla/{fleet}/robot/*/error"))
        .callback(move |sample| {
            if let Ok(m) = decode::<v1::TrackingErrorSample>(&sample.payload().to_bytes()) {
                let e = m.error.unwrap_or_default();
                o.lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .errors
                    .insert(m.robot_id, (Instant::now(), e.x_e.hypot(e.y_e)));
            }
        })
        .await
        .unwrap();
    let o = lock(&observed);
    let events = session
        .declare_subscriber(format!("flotilla/{fleet}/events"))
        .callback(move |sample| {
            if let Ok(m) = decode::<v1::FleetEvent>(&sample.payload().to_bytes()) {
                o.lock().unwrap_or_else(std::sync::PoisonError::into_inner).events.push(m);
            }
        })
        .await
        .unwrap();
    (observed, vec![states, errors, events])
}

/// A Zenoh client session through the fleet's published port, as `who` with its files
/// from `pki` (the operator's bundle, or a bundle copied out of a container).
pub async fn client_as(fleet: &ComposeFleet, pki: &std::path::Path, who: &str) -> zenoh::Session {
    let mode = flotilla_fleet::args::ZenohMode::Client;
    crate::fleet::open_as(&crate::fleet::common_args(&fleet.fleet, &fleet.endpoint(), mode, Some(pki)), who)
        .await
}

/// The operator's Zenoh client session through the fleet's published port.
pub async fn client(fleet: &ComposeFleet) -> zenoh::Session {
    client_as(fleet, &fleet.operator_pki(), "operator/operator").await
}

/// The paper's followers, the compose fleets' robots.
pub const FOLLOWERS: [&str; 3] = ["f1", "f2", "f3"];
/// Tracking error (m) under which a follower counts as in formation.
pub const FORMED: f64 = 0.05;

/// Waits until `condition` has held for `hold` without a break, for at most `timeout`.
pub async fn settle(
    observed: &Arc<Mutex<Observed>>,
    timeout: Duration,
    hold: Duration,
    condition: impl Fn(&Observed) -> bool,
) -> bool {
    let deadline = Instant::now() + timeout;
    let mut since: Option<Instant> = None;
    while Instant::now() < deadline {
        if condition(&observed.lock().unwrap()) {
            let start = *since.get_or_insert_with(Instant::now);
            if start.elapsed() >= hold {
                return true;
            }
        } else {
            since = None;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    false
}

/// Whether a robot's fresh state says it stands still.
#[must_use]
pub fn stopped(o: &Observed, robot: &str) -> bool {
    o.applied(robot).is_some_and(|[v, w]| v == 0.0 && w == 0.0)
}

/// Whether a robot's fresh state says it moves.
#[must_use]
pub fn moving(o: &Observed, robot: &str) -> bool {
    o.applied(robot).is_some_and(|[v, w]| v != 0.0 || w != 0.0)
}

/// Events seen from index `from` on, as `kind subject` lines.
#[must_use]
pub fn events_since(o: &Observed, from: usize) -> Vec<String> {
    o.events[from.min(o.events.len())..].iter().map(|e| format!("{} {}", e.kind_name(), e.subject)).collect()
}

/// Waits until `event` (`kind subject`) has been seen since `mark` and the formation has
/// formed again, held for 2 s; fails with the events since `mark` and the fleet's logs.
///
/// # Panics
/// When that does not happen within 60 s.
pub async fn back_in_formation(
    observed: &Arc<Mutex<Observed>>,
    fleet: &ComposeFleet,
    mark: usize,
    event: &str,
    what: &str,
) {
    let event = event.to_owned();
    let ok = settle(observed, Duration::from_secs(60), Duration::from_secs(2), |o| {
        events_since(o, mark).contains(&event) && o.formed(&FOLLOWERS, FORMED)
    })
    .await;
    assert!(ok, "{what}: {:?}\n{}", events_since(&observed.lock().unwrap(), mark), fleet.logs());
}

/// Runs blocking work (a `docker` command) off the runtime's threads.
///
/// # Panics
/// When `f` panics.
pub async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    tokio::task::spawn_blocking(f).await.unwrap()
}
