//! What a process costs, read from Linux's `/proc` without `unsafe`: its CPU time
//! (`/proc/<pid>/stat`, to the nanosecond from its threads' `schedstat`) and its peak
//! resident memory (`/proc/<pid>/status`, `VmHWM`); and
//! what the machine has: its CPU model, cores, memory, and the open-files limit.
//!
//! The parsers take the files' text, so they are tested on fixed samples; the readers
//! around them are one line each.

use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

/// What one process has used so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProcessUsage {
    /// User plus system CPU time (see [`read`]).
    pub cpu: Duration,
    /// Peak resident set size (`VmHWM`), bytes.
    pub peak_rss_bytes: u64,
}

/// Reads the usage of process `pid`; an error when it has exited (or never existed).
///
/// The CPU time is its live threads' run time, to the nanosecond, unless threads that have
/// exited took more than two ticks with them: then `stat`'s count, to the tick.
pub fn read(pid: u32) -> std::io::Result<ProcessUsage> {
    let dir = Path::new("/proc").join(pid.to_string());
    let stat = std::fs::read_to_string(dir.join("stat"))?;
    let status = std::fs::read_to_string(dir.join("status"))?;
    let malformed = |what: &str| {
        std::io::Error::new(std::io::ErrorKind::InvalidData, format!("/proc/{pid}/{what} is malformed"))
    };
    let ticks = cpu_ticks(&stat).ok_or_else(|| malformed("stat"))?;
    let peak_kib = status_kib(&status, "VmHWM").ok_or_else(|| malformed("status"))?;
    let per_second = clock_ticks_per_second();
    let counted = ticks_to_duration(ticks, per_second);
    Ok(ProcessUsage {
        cpu: precise_cpu(counted, threads_run_time(&dir), per_second),
        peak_rss_bytes: peak_kib.saturating_mul(1024),
    })
}

/// The process's CPU time: its threads' run time to the nanosecond when it accounts for
/// what `stat` counts, else `stat`'s (a tick, 10 ms, per read: too coarse for the fraction
/// of a second a fast lockstep run lasts, but it keeps the time of threads that exited,
/// which `task/*/schedstat` has lost).
fn precise_cpu(counted: Duration, threads: Option<Duration>, per_second: u64) -> Duration {
    let tick = ticks_to_duration(1, per_second);
    match threads {
        Some(threads) if threads + 2 * tick >= counted => threads,
        _ => counted,
    }
}

/// The run time of every live thread of the process in `dir` (`/proc/<pid>`), summed from
/// `task/<tid>/schedstat` (its first field, nanoseconds); `None` when any cannot be read.
fn threads_run_time(dir: &Path) -> Option<Duration> {
    let mut total = Duration::ZERO;
    for task in std::fs::read_dir(dir.join("task")).ok()? {
        let text = std::fs::read_to_string(task.ok()?.path().join("schedstat")).ok()?;
        total += Duration::from_nanos(schedstat_run_ns(&text)?);
    }
    Some(total)
}

/// The first field of a `schedstat` line: time spent on the CPU, nanoseconds.
pub fn schedstat_run_ns(text: &str) -> Option<u64> {
    text.split_ascii_whitespace().next()?.parse().ok()
}

/// `utime + stime` of a `/proc/<pid>/stat` line, in clock ticks.
///
/// The command name (field 2) is in parentheses and may itself hold spaces and
/// parentheses, so the fields are counted from the *last* `)`: after it come `state`
/// (field 3) … `utime` (14) and `stime` (15).
pub fn cpu_ticks(stat: &str) -> Option<u64> {
    let (_, rest) = stat.rsplit_once(')')?;
    let mut fields = rest.split_ascii_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some(utime.saturating_add(stime))
}

/// The value of a `Name:   1234 kB` line of `/proc/<pid>/status` or `/proc/meminfo`, in KiB.
pub fn status_kib(text: &str, field: &str) -> Option<u64> {
    text.lines().find_map(|line| {
        let value = line.strip_prefix(field)?.strip_prefix(':')?;
        let mut words = value.split_ascii_whitespace();
        let number = words.next()?.parse().ok()?;
        // Every such line is in kB (the kernel's word for KiB); anything else is not ours.
        (words.next() == Some("kB")).then_some(number)
    })
}

fn ticks_to_duration(ticks: u64, per_second: u64) -> Duration {
    let per_second = per_second.max(1);
    let nanos = u128::from(ticks) * 1_000_000_000 / u128::from(per_second);
    Duration::from_nanos(u64::try_from(nanos).unwrap_or(u64::MAX))
}

/// The kernel's `AT_CLKTCK` auxiliary-vector entry: what `sysconf(_SC_CLK_TCK)` returns.
const AT_CLKTCK: u64 = 17;

/// Clock ticks per second of `/proc`'s CPU times (`USER_HZ`), read once from this
/// process's auxiliary vector (`/proc/self/auxv`, where the kernel puts it for libc's
/// `sysconf`; reading it needs no `unsafe`). 100 if it cannot be read: `USER_HZ` is 100
/// on every architecture Linux builds for by default.
pub fn clock_ticks_per_second() -> u64 {
    static TICKS: OnceLock<u64> = OnceLock::new();
    *TICKS.get_or_init(|| {
        std::fs::read("/proc/self/auxv").ok().and_then(|b| auxv_clock_ticks(&b)).unwrap_or(100)
    })
}

/// The `AT_CLKTCK` value of an auxiliary vector: native-endian (type, value) pairs of
/// machine words, ending at type 0 (`AT_NULL`).
pub fn auxv_clock_ticks(auxv: &[u8]) -> Option<u64> {
    const WORD: usize = std::mem::size_of::<usize>();
    let word = |bytes: &[u8]| -> u64 {
        let mut buffer = [0u8; WORD];
        buffer.copy_from_slice(bytes);
        usize::from_ne_bytes(buffer) as u64
    };
    auxv.chunks_exact(2 * WORD)
        .map(|pair| (word(&pair[..WORD]), word(&pair[WORD..])))
        .take_while(|&(kind, _)| kind != 0)
        .find_map(|(kind, value)| (kind == AT_CLKTCK && value > 0).then_some(value))
}

/// Memory the kernel could give without swapping (`MemAvailable`), bytes.
pub fn mem_available_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    status_kib(&text, "MemAvailable").map(|k| k.saturating_mul(1024))
}

/// The whole machine's CPU time so far, from `/proc/stat`, in clock ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MachineCpu {
    /// Busy: what no process of the fleet is charged for too (the kernel's work for
    /// loopback traffic, other processes), and time stolen by the hypervisor.
    pub busy: u64,
    /// Of it, stolen: the virtual machine's CPUs were runnable but its host ran others.
    pub steal: u64,
    /// Everything, idle included.
    pub total: u64,
}

/// The machine's CPU time so far (`/proc/stat`).
pub fn machine_cpu_ticks() -> Option<MachineCpu> {
    machine_cpu_from_stat(&std::fs::read_to_string("/proc/stat").ok()?)
}

/// The `cpu` line of `/proc/stat`: user nice system idle iowait irq softirq steal (guest
/// time is already in user); idle and iowait are not busy.
pub fn machine_cpu_from_stat(stat: &str) -> Option<MachineCpu> {
    let line = stat.lines().find(|l| l.split_whitespace().next() == Some("cpu"))?;
    let fields: Vec<u64> =
        line.split_whitespace().skip(1).take(8).map(str::parse).collect::<Result<_, _>>().ok()?;
    let [user, nice, system, idle, iowait, irq, softirq, steal] = fields[..] else { return None };
    let busy = [user, nice, system, irq, softirq, steal].iter().try_fold(0u64, |a, b| a.checked_add(*b))?;
    Some(MachineCpu { busy, steal, total: busy.checked_add(idle)?.checked_add(iowait)? })
}

/// Between two readings, the machine's busy and stolen shares, each % of one core
/// (`cores` × 100 when every core was busy throughout).
#[must_use]
pub fn machine_busy_pct(earlier: MachineCpu, later: MachineCpu, cores: usize) -> Option<(f64, f64)> {
    let busy = later.busy.checked_sub(earlier.busy)?;
    let steal = later.steal.checked_sub(earlier.steal)?;
    let total = later.total.checked_sub(earlier.total)?;
    let pct = |ticks: u64| ticks as f64 / total as f64 * cores as f64 * 100.0;
    (total > 0).then(|| (pct(busy), pct(steal)))
}

/// The soft limit on open files of this process (what its children inherit).
pub fn open_files_limit() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/limits").ok()?;
    open_files_soft_limit(&text)
}

/// The soft limit of the `Max open files` line of `/proc/<pid>/limits`.
pub fn open_files_soft_limit(limits: &str) -> Option<u64> {
    let line = limits.lines().find(|l| l.starts_with("Max open files"))?;
    line.trim_start_matches("Max open files").split_ascii_whitespace().next()?.parse().ok()
}

/// The machine a benchmark ran on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Machine {
    /// The CPU's model name (`/proc/cpuinfo`).
    pub model: String,
    /// Logical CPUs this process may run on.
    pub cores: usize,
    /// Physical memory (`MemTotal`), bytes.
    pub mem_total_bytes: u64,
}

impl Machine {
    /// This machine.
    #[must_use]
    pub fn this() -> Self {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
        Self {
            model: cpu_model(&cpuinfo).unwrap_or_else(|| "unknown CPU".to_owned()),
            cores: std::thread::available_parallelism().map_or(1, usize::from),
            mem_total_bytes: status_kib(&meminfo, "MemTotal").unwrap_or(0).saturating_mul(1024),
        }
    }
}

impl std::fmt::Display for Machine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} × {}, {:.1} GB memory", self.cores, self.model, self.mem_total_bytes as f64 / 1e9)
    }
}

/// The first `model name` of `/proc/cpuinfo`, spaces collapsed.
pub fn cpu_model(cpuinfo: &str) -> Option<String> {
    let line = cpuinfo.lines().find(|l| l.starts_with("model name"))?;
    let (_, name) = line.split_once(':')?;
    let name = name.split_ascii_whitespace().collect::<Vec<_>>().join(" ");
    (!name.is_empty()).then_some(name)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // test: a panic is the failure report
mod tests {
    use super::*;

    #[test]
    fn the_machine_is_busy_but_for_idle_and_iowait() {
        let stat = "cpu  100 5 50 800 40 2 3 0 7 0\ncpu0 50 2 25 400 20 1 1 0 0 0\nintr 1 2\n";
        let at = |busy, steal, total| MachineCpu { busy, steal, total };
        assert_eq!(machine_cpu_from_stat(stat), Some(at(160, 0, 1000)));
        let stolen = "cpu  100 5 50 800 40 2 3 9 7 0\n";
        assert_eq!(machine_cpu_from_stat(stolen), Some(at(169, 9, 1009)));
        assert_eq!(machine_cpu_from_stat("cpu  1 2 3\n"), None, "too few fields");
        assert_eq!(machine_cpu_from_stat("cpu0 1 2 3 4 5 6 7 8\n"), None, "no machine line");
        assert_eq!(machine_busy_pct(at(160, 0, 1000), at(1060, 100, 2000), 2), Some((180.0, 20.0)));
        assert_eq!(machine_busy_pct(at(160, 0, 1000), at(160, 0, 1000), 2), None);
        assert_eq!(machine_busy_pct(at(160, 0, 1000), at(100, 0, 2000), 2), None, "a counter going back");
    }

    #[test]
    fn cpu_time_is_read_after_the_last_parenthesis_of_the_command_name() {
        // A command name with spaces and both parentheses, as a process may name itself.
        let line = "4242 (flotilla (x) y) S 1 4242 4242 0 -1 4194560 1234 0 7 0 250 75 3 4 20 0 12 0 \
                    98765 123456789 4321 18446744073709551615 1 1 0 0 0 0 0 4096 0 0 0 0 17 1 0 0 0 0 0\n";
        assert_eq!(cpu_ticks(line), Some(325));
        assert_eq!(cpu_ticks("12 (sh) R 1 2 3"), None, "too few fields");
        assert_eq!(cpu_ticks("no parenthesis at all"), None);
        assert_eq!(ticks_to_duration(325, 100), Duration::from_millis(3250));
    }

    #[test]
    fn threads_run_time_is_taken_when_it_accounts_for_the_counted_time() {
        assert_eq!(schedstat_run_ns("184191137 22175926 509\n"), Some(184_191_137));
        assert_eq!(schedstat_run_ns(""), None);
        let ms = Duration::from_millis;
        // A tick's rounding either way: the precise figure.
        assert_eq!(precise_cpu(ms(3250), Some(ms(3243)), 100), ms(3243));
        assert_eq!(precise_cpu(ms(3250), Some(ms(3256)), 100), ms(3256));
        // Threads gone with their time: the counted figure.
        assert_eq!(precise_cpu(ms(3250), Some(ms(1000)), 100), ms(3250));
        assert_eq!(precise_cpu(ms(3250), None, 100), ms(3250));
    }

    #[test]
    fn kib_fields_are_read_by_exact_name() {
        let status = "Name:\tflotilla-plant\nVmPeak:\t  900000 kB\nVmHWM:\t   51234 kB\nVmHWMx: 1 kB\n";
        assert_eq!(status_kib(status, "VmHWM"), Some(51234));
        assert_eq!(status_kib(status, "VmRSS"), None);
        assert_eq!(status_kib("MemAvailable: 12 pages\n", "MemAvailable"), None, "unit must be kB");
    }

    #[test]
    fn this_process_has_used_cpu_and_memory() {
        let usage = read(std::process::id()).unwrap();
        assert!(usage.peak_rss_bytes > 0);
        assert!(read(u32::MAX).is_err(), "no such process");
    }

    #[test]
    fn the_clock_tick_comes_from_the_auxiliary_vector() {
        let pairs: &[(usize, usize)] = &[(6, 4096), (17, 250), (0, 0), (17, 99)];
        let bytes: Vec<u8> =
            pairs.iter().flat_map(|&(k, v)| [k.to_ne_bytes(), v.to_ne_bytes()]).flatten().collect();
        assert_eq!(auxv_clock_ticks(&bytes), Some(250));
        assert_eq!(auxv_clock_ticks(&[]), None);
        // This process's own: what `getconf CLK_TCK` says on every Linux build machine.
        assert_eq!(clock_ticks_per_second(), 100);
    }

    #[test]
    fn limits_and_cpu_model_are_parsed() {
        let limits = "Limit                     Soft Limit           Hard Limit           Units     \n\
                      Max cpu time              unlimited            unlimited            seconds   \n\
                      Max open files            1024                 1048576              files     \n";
        assert_eq!(open_files_soft_limit(limits), Some(1024));
        let cpuinfo = "processor\t: 0\nmodel name\t: Intel(R)  Xeon(R) Processor\nflags\t: fpu\n";
        assert_eq!(cpu_model(cpuinfo).as_deref(), Some("Intel(R) Xeon(R) Processor"));
        assert_eq!(cpu_model("processor: 0\n"), None);
    }
}
