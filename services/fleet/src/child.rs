//! Children that never outlive their parent: the operator's supervised peers (`flotilla up`,
//! `bench`) and the end-to-end tests' fleets. Without this, a parent that dies without
//! running its cleanup (a crash, SIGKILL, a test harness stopped by SIGTERM) leaves its
//! peers running, holding ports and CPU.

/// Makes the child started by `command` receive SIGTERM when its parent dies, however it
/// dies.
///
/// Linux sends the signal when the *thread* that forked the child ends, so children must be
/// started from a thread that lives as long as they should: the runtime's `block_on` thread
/// or a worker, a test's own thread, never a `spawn_blocking` thread, which ends when idle.
pub fn die_with_parent(command: &mut std::process::Command) {
    sys::die_with_parent(command);
}

/// The other place this crate needs `unsafe` (the first is `memory`): a pre-exec hook,
/// which the standard library only offers as `unsafe`.
#[allow(unsafe_code)]
mod sys {
    use std::os::unix::process::CommandExt;

    pub(super) fn die_with_parent(command: &mut std::process::Command) {
        let parent = std::process::id();
        // SAFETY: the hook runs in the child between fork and exec, where only
        // async-signal-safe functions may be called: prctl(2) and getppid(2) are plain
        // system calls, and the error paths build `io::Error`s from an errno, which does
        // not allocate.
        unsafe {
            command.pre_exec(move || {
                // prctl(2) reads its four arguments as unsigned longs.
                let (signal, unused): (libc::c_ulong, libc::c_ulong) = (libc::SIGTERM as _, 0);
                if libc::prctl(libc::PR_SET_PDEATHSIG, signal, unused, unused, unused) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent may have died between fork and prctl, before the signal was
                // armed: the child was reparented already, so it must not start.
                if u32::try_from(libc::getppid()).ok() != Some(parent) {
                    return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
                }
                Ok(())
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::process::ExitStatusExt as _;
    use std::time::{Duration, Instant};

    use super::die_with_parent;

    #[test]
    fn a_child_gets_sigterm_when_the_thread_that_started_it_ends() {
        let starter = std::thread::spawn(|| {
            let mut command = std::process::Command::new("sleep");
            command.arg("30");
            die_with_parent(&mut command);
            command.spawn().expect("sleep starts")
        });
        let mut child = starter.join().expect("the starting thread");
        let deadline = Instant::now() + Duration::from_secs(10);
        let status = loop {
            if let Some(status) = child.try_wait().expect("try_wait") {
                break status;
            }
            assert!(Instant::now() < deadline, "the child outlived its starting thread by 10 s");
            std::thread::sleep(Duration::from_millis(20));
        };
        assert_eq!(status.signal(), Some(libc::SIGTERM), "{status:?}");
    }
}
