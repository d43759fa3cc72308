//! A fleet of real Flotilla processes on loopback, for tests: the plant listens on a port
//! chosen at run time, every other peer connects to it, logs go to a temporary folder and
//! are printed when a test fails, and every process is killed when the fleet is dropped.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use crate::{binary, free_port};

/// Running fleet processes.
pub struct Fleet {
    /// Fleet name (unique per test).
    pub name: String,
    /// The plant's listening port.
    pub port: u16,
    /// Scenario argument given to every peer.
    pub scenario: String,
    /// Extra arguments given to every peer (`--method`, `--level`, …).
    pub run_args: Vec<String>,
    dir: tempfile::TempDir,
    children: BTreeMap<String, Child>,
    /// The fleet's PKI folder: every link mutual TLS with access control. `None`: the
    /// fleet runs `--insecure` (plain TCP), as the tests of other things do.
    pki: Option<PathBuf>,
    /// Zenoh link options appended to the plant's listening endpoint (`#so_sndbuf=…`).
    plant_link_options: String,
}

impl Fleet {
    /// A fleet named `name` playing `scenario` with `run_args`; nothing runs yet.
    #[must_use]
    pub fn new(name: &str, scenario: &str, run_args: &[&str]) -> Self {
        Self {
            name: format!("{name}-{}", std::process::id()),
            port: free_port(),
            scenario: scenario.to_owned(),
            run_args: run_args.iter().map(|s| (*s).to_owned()).collect(),
            dir: tempfile::tempdir().unwrap_or_else(|e| panic!("tempdir: {e}")),
            children: BTreeMap::new(),
            pki: None,
            plant_link_options: String::new(),
        }
    }

    /// A fleet like [`Fleet::new`], secured: `flotilla pki init` makes its PKI (for
    /// `scenario`), and every peer speaks mutual TLS under the fleet's access control.
    #[must_use]
    pub fn secure(name: &str, scenario: &str, run_args: &[&str]) -> Self {
        let mut fleet = Self::new(name, scenario, run_args);
        let pki = fleet.dir().join("pki");
        make_pki(&fleet.name, scenario, &pki);
        fleet.pki = Some(pki);
        fleet
    }

    /// The PKI folder of a secured fleet.
    #[must_use]
    pub fn pki(&self) -> Option<&Path> {
        self.pki.as_deref()
    }

    /// A folder for the test's files.
    #[must_use]
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// The endpoint peers connect to.
    #[must_use]
    pub fn endpoint(&self) -> String {
        let scheme = if self.pki.is_some() { flotilla_fleet::args::SECURE_SCHEME } else { "tcp" };
        format!("{scheme}/127.0.0.1:{}", self.port)
    }

    /// The security arguments of every peer: `--pki DIR`, or `--insecure`.
    #[must_use]
    pub fn security(&self) -> Vec<String> {
        match &self.pki {
            Some(dir) => vec!["--pki".to_owned(), dir.display().to_string()],
            None => vec!["--insecure".to_owned()],
        }
    }

    /// Starts `program` with `args` under `label` (its log is `<label>.log`). It gets
    /// SIGTERM if the thread that started it ends before this fleet is dropped (the test
    /// harness killed, say), so no peer outlives its test.
    pub fn spawn(&mut self, label: &str, program: &str, args: &[String]) {
        let log = self.dir.path().join(format!("{label}.log"));
        let out = File::create(&log).unwrap_or_else(|e| panic!("{}: {e}", log.display()));
        let err = out.try_clone().unwrap_or_else(|e| panic!("{e}"));
        let mut command = Command::new(binary(program));
        flotilla_fleet::child::die_with_parent(&mut command);
        let child = command
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {program}: {e}"));
        self.children.insert(label.to_owned(), child);
    }

    /// The arguments every peer of this fleet gets: fleet, scenario, the plant's endpoint
    /// (to listen on for the plant, to connect to for the others), the run arguments.
    #[must_use]
    pub fn common(&self, listen: bool) -> Vec<String> {
        let mut a =
            vec!["--fleet".to_owned(), self.name.clone(), "--scenario".to_owned(), self.scenario.clone()];
        a.push(if listen { "--listen".to_owned() } else { "--connect".to_owned() });
        a.push(if listen {
            format!("{}{}", self.endpoint(), self.plant_link_options)
        } else {
            self.endpoint()
        });
        a.extend(self.security());
        a.extend(self.run_args.iter().cloned());
        a
    }

    /// The arguments of a peer of this fleet that connects to `endpoint` (a router, say)
    /// rather than to the plant: fleet, scenario, security, the run arguments.
    #[must_use]
    pub fn common_via(&self, endpoint: &str) -> Vec<String> {
        let mut a = vec![
            "--fleet".to_owned(),
            self.name.clone(),
            "--scenario".to_owned(),
            self.scenario.clone(),
            "--connect".to_owned(),
            endpoint.to_owned(),
        ];
        a.extend(self.security());
        a.extend(self.run_args.iter().cloned());
        a
    }

    /// Starts `program` under `label` as a Zenoh *client* of `endpoint` (a
    /// [`crate::faultlink::FaultLink`] in front of the plant, say): its one link is that
    /// endpoint, and the plant routes everything it sends and receives, so every byte of it
    /// crosses that link. `leading` come first (a subcommand), `extra` last.
    pub fn spawn_client(
        &mut self,
        label: &str,
        program: &str,
        endpoint: &str,
        leading: &[&str],
        extra: &[&str],
    ) {
        let mut args: Vec<String> = leading.iter().map(|s| (*s).to_owned()).collect();
        args.extend(self.common_via(endpoint));
        args.extend(["--zenoh-mode".to_owned(), "client".to_owned()]);
        args.extend(extra.iter().map(|s| (*s).to_owned()));
        self.spawn(label, program, &args);
    }

    /// The process id of `label`, while it runs.
    #[must_use]
    pub fn pid(&self, label: &str) -> Option<u32> {
        self.children.get(label).map(Child::id)
    }

    /// Gives the plant's listening endpoint zenoh's link options `options`, e.g.
    /// `so_sndbuf=65536` (the socket buffers of every link the plant accepts). Call before
    /// [`Fleet::plant`].
    pub fn set_plant_link_options(&mut self, options: &str) {
        self.plant_link_options = format!("#{options}");
    }

    /// Starts the plant with `extra` arguments, and waits (up to 60 s) until it holds its
    /// port or has ended: a peer that dials before the plant listens waits out zenoh's
    /// retry period (a second, then more) before it tries again.
    pub fn plant(&mut self, extra: &[&str]) {
        let mut args = self.common(true);
        args.extend(extra.iter().map(|s| (*s).to_owned()));
        self.spawn("plant", "flotilla-plant", &args);
        let udp = flotilla_fleet::args::scheme_of(&self.endpoint()) == "quic";
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while !crate::port_is_bound(self.port, udp)
            && self.is_running("plant")
            && std::time::Instant::now() < deadline
        {
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Starts the paper's three followers, `f1`, `f2`, `f3`, one process each.
    pub fn followers(&mut self, extra: &[&str]) {
        for id in ["f1", "f2", "f3"] {
            self.follower(id, extra);
        }
    }

    /// Starts the leader.
    pub fn leader(&mut self, extra: &[&str]) {
        let mut args = self.common(false);
        args.extend(extra.iter().map(|s| (*s).to_owned()));
        self.spawn("leader", "flotilla-leader", &args);
    }

    /// Starts one follower process hosting `id`.
    pub fn follower(&mut self, id: &str, extra: &[&str]) {
        let mut args = self.common(false);
        args.extend(["--id".to_owned(), id.to_owned()]);
        args.extend(extra.iter().map(|s| (*s).to_owned()));
        self.spawn(id, "flotilla-follower", &args);
    }

    /// Starts the live analysis peer (label `analysis`).
    pub fn analysis(&mut self) {
        let mut args = vec![
            "serve".to_owned(),
            "--fleet".to_owned(),
            self.name.clone(),
            "--connect".to_owned(),
            self.endpoint(),
        ];
        args.extend(self.security());
        self.spawn("analysis", "flotilla-analysis", &args);
    }

    /// Starts a recorder (label `recorder`).
    pub fn recorder(&mut self, extra: &[&str]) {
        self.recorder_named("recorder", extra);
    }

    /// Starts a recorder under `label`.
    pub fn recorder_named(&mut self, label: &str, extra: &[&str]) {
        let mut args = vec!["record".to_owned()];
        args.extend(self.common(false));
        args.extend(extra.iter().map(|s| (*s).to_owned()));
        self.spawn(label, "flotilla-recorder", &args);
    }

    /// Sends SIGTERM (a polite stop); the process stays tracked until it is waited for.
    pub fn terminate(&mut self, label: &str) {
        if let Some(child) = self.children.get(label) {
            let _ = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status();
        }
    }

    /// Kills a process with SIGKILL (no chance to clean up) and reaps it.
    pub fn kill(&mut self, label: &str) {
        if let Some(mut child) = self.children.remove(label) {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    /// Waits for a process to exit by itself; returns whether it succeeded.
    ///
    /// # Panics
    /// When it is still running after `timeout`, with every log.
    pub fn wait(&mut self, label: &str, timeout: Duration) -> bool {
        self.children.contains_key(label) && self.exit_code(label, timeout) == Some(0)
    }

    /// Waits for a process to exit by itself; returns its exit code (`None`: a signal).
    ///
    /// # Panics
    /// When it is still running after `timeout`, with every log.
    pub fn exit_code(&mut self, label: &str, timeout: Duration) -> Option<i32> {
        let Some(mut child) = self.children.remove(label) else { panic!("{label} is not running") };
        let deadline = std::time::Instant::now() + timeout;
        loop {
            match child.try_wait() {
                Ok(Some(status)) => return status.code(),
                Ok(None) if std::time::Instant::now() > deadline => {
                    let _ = child.kill();
                    let _ = child.wait();
                    panic!("{label} still running after {timeout:?}\n{}", self.logs());
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                Err(e) => panic!("{label}: {e}"),
            }
        }
    }

    /// The whole log of `label`.
    #[must_use]
    pub fn log(&self, label: &str) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("{label}.log"))).unwrap_or_default()
    }

    /// True while the process runs.
    pub fn is_running(&mut self, label: &str) -> bool {
        self.children.get_mut(label).is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// Every process's log, for failure messages.
    #[must_use]
    pub fn logs(&self) -> String {
        let mut out = String::new();
        let mut paths: Vec<PathBuf> = std::fs::read_dir(self.dir.path())
            .map(|d| {
                d.filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|e| e == "log"))
                    .collect()
            })
            .unwrap_or_default();
        paths.sort();
        for p in paths {
            let text = std::fs::read_to_string(&p).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(30).collect();
            out.push_str(&format!("---- {} (last lines)\n", p.display()));
            for line in tail.iter().rev() {
                out.push_str(line);
                out.push('\n');
            }
        }
        out
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for (_, mut child) in std::mem::take(&mut self.children) {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Notices the plant's last clock of a run.
pub struct Finish {
    notify: std::sync::Arc<tokio::sync::Notify>,
    _clock: zenoh::pubsub::Subscriber<()>,
}

impl Finish {
    /// Watches fleet `keys` for the finishing clock.
    pub async fn watch(session: &zenoh::Session, keys: &flotilla_fleet::FleetKeys) -> Self {
        let notify = std::sync::Arc::new(tokio::sync::Notify::new());
        let n = std::sync::Arc::clone(&notify);
        let clock = session
            .declare_subscriber(keys.clock())
            .callback(move |sample| {
                let clock = flotilla_fleet::wire::decode_sample::<flotilla_proto::v1::Clock>(&sample);
                if clock.is_ok_and(|c| c.finished) {
                    n.notify_one();
                }
            })
            .await
            .unwrap_or_else(|e| panic!("clock subscriber: {e}"));
        Self { notify, _clock: clock }
    }

    /// Waits for the run to finish.
    ///
    /// # Panics
    /// After `timeout`, with every log of `fleet`.
    pub async fn wait(&self, fleet: &Fleet, timeout: Duration) {
        if tokio::time::timeout(timeout, self.notify.notified()).await.is_err() {
            panic!("run did not finish within {timeout:?}\n{}", fleet.logs());
        }
    }
}

/// Makes fleet `fleet`'s PKI for `scenario` in `dir` with the real `flotilla pki init`.
///
/// # Panics
/// When it fails, with its output.
pub fn make_pki(fleet: &str, scenario: &str, dir: &Path) {
    let out = crate::run_with_timeout(
        Command::new(binary("flotilla"))
            .args(["pki", "init", "--fleet", fleet, "--scenario", scenario, "--out"])
            .arg(dir),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "flotilla pki init failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// The connection options a service would be given to reach `endpoint` of fleet `fleet` as
/// a Zenoh `mode` node: with the PKI folder (or bundle) `pki`, or `--insecure` without one.
#[must_use]
pub fn common_args(
    fleet: &str,
    endpoint: &str,
    mode: flotilla_fleet::args::ZenohMode,
    pki: Option<&Path>,
) -> flotilla_fleet::CommonArgs {
    flotilla_fleet::CommonArgs {
        fleet: fleet.to_owned(),
        zenoh_config: None,
        connect: vec![endpoint.to_owned()],
        listen: vec![],
        multicast_scouting: false,
        lease_ms: 1000,
        zenoh_mode: mode,
        pki: pki.map(Path::to_path_buf),
        insecure: pki.is_none(),
    }
}

/// Opens a session as `who` (`ROLE/ID`) with `common`, the way every service opens one.
///
/// # Panics
/// When `who` is no identity or the session does not open.
pub async fn open_as(common: &flotilla_fleet::CommonArgs, who: &str) -> zenoh::Session {
    let identity: flotilla_fleet::security::Identity = who.parse().unwrap_or_else(|e| panic!("{who}: {e}"));
    common.open(&identity).await.unwrap_or_else(|e| panic!("session as {who}: {e:#}"))
}

/// A session to a secured fleet as `who` (`ROLE/ID`), with that identity's certificate from the
/// PKI folder `pki` (which may be another fleet's), the way every service opens one.
pub async fn session_as(fleet: &Fleet, pki: &Path, who: &str) -> zenoh::Session {
    let common =
        common_args(&fleet.name, &fleet.endpoint(), flotilla_fleet::args::ZenohMode::Peer, Some(pki));
    open_as(&common, who).await
}

/// A Zenoh client session for tests, connected to the fleet's plant (plain TCP: for
/// fleets run `--insecure`).
pub async fn client(fleet: &Fleet) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).unwrap_or_else(|e| panic!("{k}: {e}"))
    };
    set(&mut config, "mode", "\"peer\"".into());
    set(&mut config, "connect/endpoints", format!("[\"{}\"]", fleet.endpoint()));
    // Loopback only: peers connect to each other's advertised listening locators.
    set(&mut config, "listen/endpoints", "[\"tcp/127.0.0.1:0\"]".into());
    set(&mut config, "scouting/multicast/enabled", "false".into());
    zenoh::open(config).await.unwrap_or_else(|e| panic!("zenoh open: {e}"))
}

/// `get` on `selector`; the first reply's payload as text, or the error reply's text
/// prefixed with `ERR: `. Retries while there is no reply at all (the queryable may not
/// be known yet).
pub async fn get_text(session: &zenoh::Session, selector: &str, payload: Option<Vec<u8>>) -> String {
    for _ in 0..100 {
        let mut builder = session.get(selector).timeout(Duration::from_secs(5));
        if let Some(p) = &payload {
            builder = builder.payload(p.clone());
        }
        let replies = builder.await.unwrap_or_else(|e| panic!("get {selector}: {e}"));
        if let Ok(reply) = replies.recv_async().await {
            return match reply.result() {
                Ok(sample) => sample.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default(),
                Err(e) => format!(
                    "ERR: {}",
                    e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default()
                ),
            };
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("no reply to {selector}");
}
