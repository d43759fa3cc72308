//! `flotilla up` supervises its fleet, as a user sees it: SIGTERM, SIGHUP and SIGINT stop
//! every peer in a few seconds with the recording finished; a SIGKILL of `up` takes its
//! peers with it (their parent-death signal); a taken port or an unusable record folder
//! fails at once, before any peer starts; a peer dying mid-run is named with its error and
//! stops the fleet, and `up` exits non-zero.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flotilla_e2e::recording::mcap_files;
use flotilla_e2e::{binary, free_port, run_with_timeout};

/// How long a debug fleet may take to come up on a loaded 2-core machine.
const START: Duration = Duration::from_secs(90);
/// "A few seconds", generously: `up` stops its fleet in about two.
const STOP: Duration = Duration::from_secs(15);

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// The direct children of `pid`, from `/proc/*/stat`.
fn children_of(pid: u32) -> Vec<u32> {
    let mut children = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().filter_map(Result::ok) {
        let Some(child) = entry.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else { continue };
        if stat(child).is_some_and(|(_, ppid)| ppid == pid) {
            children.push(child);
        }
    }
    children.sort_unstable();
    children
}

/// The state and the parent of `pid` (`/proc/<pid>/stat`: `pid (comm) state ppid …`; the
/// command name may hold spaces and parentheses, so the fields are read after the last
/// `)`).
fn stat(pid: u32) -> Option<(char, u32)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let mut fields = stat[stat.rfind(')')? + 1..].split_whitespace();
    let state = fields.next()?.chars().next()?;
    Some((state, fields.next()?.parse().ok()?))
}

/// True while `pid` runs (a zombie waiting to be reaped has ended).
fn running(pid: u32) -> bool {
    stat(pid).is_some_and(|(state, _)| state != 'Z')
}

/// The arguments `pid` was started with.
fn arguments(pid: u32) -> Vec<String> {
    let raw = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
    raw.split(|b| *b == 0).filter(|a| !a.is_empty()).map(text).collect()
}

fn signal(pid: u32, name: &str) {
    let status = Command::new("kill").arg(format!("-{name}")).arg(pid.to_string()).status().unwrap();
    assert!(status.success(), "kill -{name} {pid}");
}

/// Polls `condition` every 50 ms for at most `timeout`; true when it held.
fn poll(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        if condition() {
            return true;
        }
        if Instant::now() > deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A finished MCAP file: the magic at both ends, and the footer record (opcode 0x02,
/// 20 bytes long) just before the closing magic. A recorder cut short leaves no footer.
fn finished_mcap(path: &Path) -> bool {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    let bytes = std::fs::read(path).unwrap();
    let n = bytes.len();
    n > 2 * MAGIC.len() + 29
        && bytes.starts_with(MAGIC)
        && bytes.ends_with(MAGIC)
        && bytes[n - 8 - 29] == 0x02
        && bytes[n - 8 - 28..n - 8 - 20] == 20u64.to_le_bytes()
}

/// A running `flotilla up`, its output collected as it comes.
struct Up {
    child: Child,
    out: Arc<Mutex<String>>,
    err: Arc<Mutex<String>>,
    readers: Vec<std::thread::JoinHandle<()>>,
    port: u16,
    dir: tempfile::TempDir,
}

impl Up {
    /// Starts a real-time fleet that runs until stopped, logging and recording into a
    /// temporary folder.
    fn start(name: &str) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let port = free_port();
        let mut child = Command::new(binary("flotilla"))
            .args(["up", "--preset", "paper-fit", "--mode", "real-time", "--ticks", "0"])
            .args(["--fleet", &format!("{name}-{}", std::process::id()), "--port", &port.to_string()])
            .arg("--log-dir")
            .arg(dir.path().join("logs"))
            .arg("--record-dir")
            .arg(dir.path().join("recordings"))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (out, err) = (Arc::<Mutex<String>>::default(), Arc::<Mutex<String>>::default());
        let readers = vec![
            collect(child.stdout.take().unwrap(), Arc::clone(&out)),
            collect(child.stderr.take().unwrap(), Arc::clone(&err)),
        ];
        Self { child, out, err, readers, port, dir }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn output(&self) -> String {
        format!("stdout:\n{}\nstderr:\n{}", self.out.lock().unwrap(), self.err.lock().unwrap())
    }

    fn logs(&self) -> PathBuf {
        self.dir.path().join("logs")
    }

    fn recordings(&self) -> PathBuf {
        self.dir.path().join("recordings")
    }

    /// Waits until `up` says the fleet is up; returns the fleet's processes (the plant,
    /// the recorder, the leader and three followers).
    fn wait_up(&mut self) -> Vec<u32> {
        let up = poll(START, || {
            self.out.lock().unwrap().contains("` up: ") || matches!(self.child.try_wait(), Ok(Some(_)))
        });
        assert!(up && self.out.lock().unwrap().contains("` up: "), "fleet not up:\n{}", self.output());
        let peers = children_of(self.pid());
        assert_eq!(peers.len(), 6, "{peers:?}\n{}", self.output());
        // Wait for the run to start (the recorder opens its file at the first sample), so
        // there is something to record.
        let recording = poll(START, || !mcap_files(&self.recordings()).is_empty());
        assert!(recording, "no recording started\n{}", self.output());
        peers
    }

    /// Waits for `up` to exit; its status, how long that took from `since`, and its
    /// output.
    fn wait_exit(mut self, since: Instant) -> (ExitStatus, Duration, String, Self) {
        let mut status = None;
        let exited = poll(Duration::from_secs(120), || {
            status = self.child.try_wait().unwrap();
            status.is_some()
        });
        if !exited {
            let _ = self.child.kill();
            panic!("flotilla up did not exit\n{}", self.output());
        }
        let took = since.elapsed();
        for reader in std::mem::take(&mut self.readers) {
            reader.join().unwrap();
        }
        let output = self.output();
        (status.unwrap(), took, output, self)
    }
}

impl Drop for Up {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn collect(stream: impl Read + Send + 'static, into: Arc<Mutex<String>>) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            let mut s = into.lock().unwrap();
            s.push_str(&line);
            s.push('\n');
        }
    })
}

/// Every peer ends within a few seconds of `up`, and the plant's port is free again.
fn assert_nothing_left(peers: &[u32], port: u16, output: &str) {
    let gone = poll(Duration::from_secs(10), || peers.iter().all(|&p| !running(p)));
    let left: Vec<(u32, Vec<String>)> =
        peers.iter().filter(|&&p| running(p)).map(|&p| (p, arguments(p))).collect();
    for (pid, _) in &left {
        signal(*pid, "KILL");
    }
    assert!(gone, "left behind: {left:?}\n{output}");
    let free = poll(Duration::from_secs(5), || {
        std::net::TcpListener::bind(("127.0.0.1", port)).is_ok()
            && std::net::UdpSocket::bind(("127.0.0.1", port)).is_ok()
    });
    assert!(free, "port {port} still taken\n{output}");
}

/// The run's one recording, finished.
fn assert_recording_finished(up: &Up, output: &str) {
    let files = mcap_files(&up.recordings());
    assert_eq!(files.len(), 1, "{files:?}\n{output}");
    assert!(finished_mcap(&files[0]), "{} is not a finished MCAP file\n{output}", files[0].display());
    let log = std::fs::read_to_string(up.logs().join("recorder.log")).unwrap_or_default();
    assert!(log.contains("wrote "), "recorder log:\n{log}");
}

/// The RMS table when error samples came (never one of zeros), or a line saying none did
/// (a loaded machine may stop the fleet before the first).
fn assert_rms_or_none(output: &str) {
    if output.contains("no tracking error samples were received") {
        assert!(!output.contains("RMS tracking error per follower"), "{output}");
        return;
    }
    assert!(output.contains("RMS tracking error per follower"), "{output}");
    let all = output.lines().find(|l| l.starts_with("all ")).unwrap_or_else(|| panic!("{output}"));
    let samples: u64 = all.split_whitespace().nth(1).unwrap().parse().unwrap();
    assert!(samples > 0, "{all}");
}

/// `kill -<name>` on `up`: exit 0 within a few seconds, nothing left, the file finished.
fn stopped_by(name: &str) {
    let mut up = Up::start(&format!("sup-{}", name.to_lowercase()));
    let peers = up.wait_up();
    let sent = Instant::now();
    signal(up.pid(), name);
    let (status, took, output, up) = up.wait_exit(sent);
    assert_eq!(status.code(), Some(0), "{output}");
    assert!(took < STOP, "took {took:?} to stop\n{output}");
    assert!(output.contains(&format!("SIG{name}: stopping the fleet")), "{output}");
    assert_rms_or_none(&output);
    assert_nothing_left(&peers, up.port, &output);
    assert_recording_finished(&up, &output);
}

#[test]
fn sigterm_stops_every_peer_in_a_few_seconds_and_finishes_the_recording() {
    stopped_by("TERM");
}

#[test]
fn sighup_stops_every_peer_and_finishes_the_recording() {
    stopped_by("HUP");
}

#[test]
fn sigint_stops_every_peer_and_finishes_the_recording() {
    stopped_by("INT");
}

#[test]
fn a_sigkill_of_up_takes_its_peers_with_it() {
    let mut up = Up::start("sup-kill");
    let peers = up.wait_up();
    let recorder = *peers
        .iter()
        .find(|&&p| arguments(p).first().is_some_and(|a| a.ends_with("flotilla-recorder")))
        .unwrap();
    let sent = Instant::now();
    signal(up.pid(), "KILL");
    let (status, _, output, up) = up.wait_exit(sent);
    assert_eq!(std::os::unix::process::ExitStatusExt::signal(&status), Some(9), "{output}");
    assert_nothing_left(&peers, up.port, &output);
    assert!(sent.elapsed() < STOP, "peers took {:?} to go", sent.elapsed());
    // The parent-death signal is SIGTERM: the recorder still finished its file.
    assert!(!running(recorder));
    assert_recording_finished(&up, &output);
}

#[test]
fn a_peer_dying_mid_run_is_named_and_stops_the_fleet() {
    let mut up = Up::start("sup-f1");
    let peers = up.wait_up();
    let f1 = *peers
        .iter()
        .find(|&&p| arguments(p).windows(2).any(|w| w[0] == "--id" && w[1] == "f1"))
        .unwrap_or_else(|| panic!("no follower f1 among {peers:?}"));
    let sent = Instant::now();
    signal(f1, "KILL");
    let (status, took, output, up) = up.wait_exit(sent);
    assert_eq!(status.code(), Some(1), "{output}");
    assert!(took < STOP, "took {took:?}\n{output}");
    let log = up.logs().join("f1.log");
    let reported = "error: follower f1 failed (signal: 9 (SIGKILL)): ";
    let line = output.lines().find(|l| l.starts_with(reported)).unwrap_or_else(|| panic!("{output}"));
    assert!(line.ends_with(&format!("; log: {}", log.display())), "{line}");
    assert!(output.contains("the fleet was stopped because follower f1 failed"), "{output}");
    assert_nothing_left(&peers, up.port, &output);
    // The others were stopped in order: the recording is finished.
    assert_recording_finished(&up, &output);
}

#[test]
fn a_taken_port_fails_at_once_and_starts_no_peer() {
    // The fleet's mutual TLS runs on QUIC, over UDP.
    let taken = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port().to_string();
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    let started = Instant::now();
    let o = run_with_timeout(
        Command::new(binary("flotilla"))
            .args(["up", "--preset", "paper-fit", "--port", &port, "--log-dir"])
            .arg(&logs)
            .arg("--record-dir")
            .arg(dir.path().join("recordings")),
        Duration::from_secs(60),
    );
    let took = started.elapsed();
    let (stdout, stderr) = (text(&o.stdout), text(&o.stderr));
    assert!(!o.status.success(), "{stdout}{stderr}");
    assert!(took < Duration::from_secs(5), "took {took:?}");
    assert!(
        stderr.contains(&format!("port {port} on 127.0.0.1 is taken (address already in use)")),
        "{stderr}"
    );
    assert!(!stdout.contains(" up: "), "{stdout}");
    // No peer started: not one log.
    let started_logs = std::fs::read_dir(&logs).map(|d| d.count()).unwrap_or(0);
    assert_eq!(started_logs, 0, "{stdout}{stderr}");
}

#[test]
fn a_record_folder_under_a_file_fails_before_the_fleet_starts() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("file"), "not a folder").unwrap();
    let record = dir.path().join("file").join("recordings");
    let logs = dir.path().join("logs");
    let started = Instant::now();
    let o = run_with_timeout(
        Command::new(binary("flotilla"))
            .args(["up", "--preset", "paper-fit", "--port", "0", "--log-dir"])
            .arg(&logs)
            .arg("--record-dir")
            .arg(&record),
        Duration::from_secs(60),
    );
    let (stdout, stderr) = (text(&o.stdout), text(&o.stderr));
    assert!(!o.status.success(), "{stdout}{stderr}");
    assert!(started.elapsed() < Duration::from_secs(5), "took {:?}", started.elapsed());
    assert!(stderr.contains(&record.display().to_string()), "{stderr}");
    assert_eq!(stderr.matches("Not a directory").count(), 1, "the cause once: {stderr}");
    assert!(!stdout.contains(" up: "), "{stdout}");
    let started_logs = std::fs::read_dir(&logs).map(|d| d.count()).unwrap_or(0);
    assert_eq!(started_logs, 0, "{stdout}{stderr}");
}
