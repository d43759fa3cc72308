//! The allocator settings of `flotilla_fleet::memory` give freed memory back: the pattern a
//! replaced link leaves (large buffers allocated on many threads, then freed while small
//! allocations made after them live on) must not stay resident.
//!
//! Its own process (`harness = false`): the settings apply to arenas made after them, and
//! libtest would start its threads first.

use std::time::Duration;

use flotilla_fleet::memory::{self, AllocatorTuning};

/// Resident set size of this process, bytes (Linux's `/proc/self/status`).
fn resident_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).expect("VmRSS in /proc/self/status");
    let kib: u64 = line.split_whitespace().nth(1).and_then(|v| v.parse().ok()).expect("VmRSS in kB");
    kib * 1024
}

/// What one thread does to the heap, as a link's lifetime does: large blocks written
/// through, a small allocation kept after each, the large ones freed.
fn churn_on_a_thread(thread: usize) -> Vec<Vec<u8>> {
    let mut kept = Vec::new();
    for round in 0..16 {
        let mut large = Vec::new();
        for block in 0..8 {
            // 256 KiB to 2.25 MiB: above the fixed threshold, below the largest mapped block.
            let size = (256 + 256 * ((thread + round + block) % 9)) * 1024;
            large.push(vec![u8::try_from(block).unwrap_or(0) | 1; size]);
            kept.push(vec![1u8; 64]);
        }
        drop(large);
    }
    kept
}

fn main() {
    let tuning = memory::bound_allocator_retention();
    if cfg!(all(target_os = "linux", target_env = "gnu"))
        && !std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("glibc.malloc."))
    {
        assert_eq!(
            tuning,
            AllocatorTuning::Applied { arena_max: memory::ARENA_MAX, mmap_threshold: memory::MMAP_THRESHOLD }
        );
    }
    // glibc's dynamic threshold starts rising the first time a mapped block is freed: free
    // one of 3 MiB, as a closed link's largest buffer would be.
    drop(std::hint::black_box(vec![7u8; 3 << 20]));

    let before = resident_bytes();
    let threads: Vec<_> = (0..8).map(|t| std::thread::spawn(move || churn_on_a_thread(t))).collect();
    let kept: Vec<Vec<Vec<u8>>> =
        threads.into_iter().map(|t| t.join().expect("a churning thread panicked")).collect();
    // Let the threads' exits settle before reading the RSS.
    std::thread::sleep(Duration::from_millis(100));
    let after = resident_bytes();
    let grown_mib = after.saturating_sub(before) as f64 / f64::from(1 << 20);
    println!(
        "allocator {tuning:?}: RSS {:.1} MiB before, {:.1} MiB after 8 threads freed {} MiB (kept {} small blocks)",
        before as f64 / f64::from(1 << 20),
        after as f64 / f64::from(1 << 20),
        8 * 16 * 8 * 1280 / 1024,
        kept.iter().map(Vec::len).sum::<usize>()
    );
    assert!(grown_mib < 8.0, "the freed blocks stayed resident: RSS grew {grown_mib:.1} MiB");
}
