//! Helpers for Flotilla's end-to-end tests: find the workspace's built binaries, run them
//! with a timeout, and bring up a fleet of real processes on loopback.
//!
//! The binaries are built by `cargo build --workspace --bins` (the test script does it
//! before `cargo test`); the tests run them as separate processes, exactly as a user would.

#![allow(clippy::unwrap_used)] // test support: a panic is the failure report

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

pub mod compose;
pub mod faultlink;
pub mod fleet;
pub mod lockstep;
pub mod recording;
pub mod refusals;
pub mod soak;

/// The workspace root.
#[must_use]
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf)
}

/// The path of a workspace binary built in the same profile as the running test.
///
/// # Panics
/// When the binary has not been built, with the command that builds it.
#[must_use]
pub fn binary(name: &str) -> PathBuf {
    // The test executable is target/<profile>/deps/<test>-<hash>; binaries sit in
    // target/<profile>/.
    let exe = std::env::current_exe().unwrap_or_else(|e| panic!("current_exe: {e}"));
    let profile_dir =
        exe.parent().and_then(Path::parent).unwrap_or_else(|| panic!("unexpected test path {exe:?}"));
    let path = profile_dir.join(name);
    assert!(path.exists(), "{} is not built: run `cargo build --workspace --bins` first", path.display());
    path
}

/// Runs `command` to completion, killing it after `timeout`.
///
/// # Panics
/// When it cannot be started or outlives the timeout.
pub fn run_with_timeout(command: &mut Command, timeout: Duration) -> Output {
    let child = command
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {command:?}: {e}"));
    wait_with_timeout(child, timeout, &format!("{command:?}"))
}

/// Waits for `child`, killing it after `timeout`.
///
/// # Panics
/// When it outlives the timeout.
pub fn wait_with_timeout(mut child: Child, timeout: Duration, what: &str) -> Output {
    let started = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if started.elapsed() > timeout => {
                let _ = child.kill();
                let _ = child.wait();
                panic!("{what} did not finish within {timeout:?}");
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("waiting for {what}: {e}"),
        }
    }
    child.wait_with_output().unwrap_or_else(|e| panic!("collecting output of {what}: {e}"))
}

/// Whether a socket of this machine listens on `port` (TCP), or is bound to it (`udp`), as
/// `/proc/net` lists them: a look that, unlike a trial bind, never holds the port itself.
#[must_use]
pub fn port_is_bound(port: u16, udp: bool) -> bool {
    let tables: &[&str] =
        if udp { &["/proc/net/udp", "/proc/net/udp6"] } else { &["/proc/net/tcp", "/proc/net/tcp6"] };
    // Columns: sl, local_address (HEXADDR:HEXPORT), rem_address, st (0A: listening).
    tables.iter().filter_map(|t| std::fs::read_to_string(t).ok()).any(|table| {
        table.lines().skip(1).any(|line| {
            let columns: Vec<&str> = line.split_whitespace().collect();
            let local_port = columns
                .get(1)
                .and_then(|a| a.rsplit_once(':'))
                .and_then(|(_, p)| u16::from_str_radix(p, 16).ok());
            local_port == Some(port) && (udp || columns.get(3) == Some(&"0A"))
        })
    })
}

/// A port on 127.0.0.1 that was free a moment ago in TCP and in UDP (a secure fleet's QUIC
/// runs on UDP, a plain one on TCP).
#[must_use]
pub fn free_port() -> u16 {
    for _ in 0..1000 {
        let tcp = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = tcp.local_addr().unwrap().port();
        if std::net::UdpSocket::bind(("127.0.0.1", port)).is_ok() {
            return port;
        }
    }
    panic!("no port of 127.0.0.1 free in both TCP and UDP in 1000 tries")
}

/// Polls `condition` every 20 ms until it holds or `timeout` passes.
///
/// # Panics
/// On timeout, with `what`.
pub fn wait_until(timeout: Duration, what: &str, mut condition: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !condition() {
        assert!(Instant::now() < deadline, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_bound_port_is_seen_in_its_own_transport() {
        let tcp = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = tcp.local_addr().unwrap().port();
        assert!(super::port_is_bound(port, false));
        drop(tcp);
        assert!(!super::port_is_bound(port, false));
        let udp = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = udp.local_addr().unwrap().port();
        assert!(super::port_is_bound(port, true));
        drop(udp);
        assert!(!super::port_is_bound(port, true));
    }
}
