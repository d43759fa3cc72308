//! Keeping a long-running service's memory bounded: the allocator's settings every service
//! starts with.
//!
//! The services run for days and meet faults: a cut link, a restarted peer. Each makes zenoh
//! open new links, and a link's buffers (its batches, QUIC's windows) are allocated afresh
//! and freed with the old link. With glibc's `malloc` as it comes, those bytes are freed but
//! not given back: the soak measured a follower going from 28 to 68 MiB of RSS in ten link
//! cuts, while `malloc_stats` counted the same 34-35 MiB in use before and after (the rest
//! was free memory kept by the allocator; RELIABILITY.md, "Memory under faults"). Two of
//! glibc's defaults do it:
//!
//! - **the dynamic mmap threshold**: a large block is mapped on its own and unmapped when
//!   freed, but freeing one raises the threshold to its size (up to 32 MiB), so the next
//!   blocks of that size come from the heap, where a free block between live ones stays
//!   resident. A fixed threshold (128 KiB, glibc's starting value) keeps large blocks mapped
//!   and returns them when they are freed;
//! - **one arena per thread**, up to eight per core: zenoh and tokio run dozens of threads,
//!   and each arena keeps its own free memory. Two arenas bound that (small blocks come from
//!   each thread's cache, which needs no arena lock).
//!
//! With both, the same ten cuts took the follower from 22 to 31 MiB, and the other seven
//! services moved by 0-3 MiB. A user's own `GLIBC_TUNABLES` with `glibc.malloc.` settings
//! wins: then nothing is changed here.

/// What [`bound_allocator_retention`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AllocatorTuning {
    /// The settings were applied.
    Applied {
        /// Largest number of malloc arenas.
        arena_max: i32,
        /// Size in bytes from which a block is mapped on its own (and unmapped when freed).
        mmap_threshold: i32,
    },
    /// Nothing changed, for this reason.
    Unchanged(&'static str),
}

/// Arenas for the whole process.
pub const ARENA_MAX: i32 = 2;
/// glibc's own starting threshold, fixed so that it no longer rises.
pub const MMAP_THRESHOLD: i32 = 128 * 1024;

/// Sets the allocator so that freed memory goes back to the system (module docs). Call it
/// first in `main`, before any thread starts: an arena made before it is kept.
#[must_use]
pub fn bound_allocator_retention() -> AllocatorTuning {
    if std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("glibc.malloc.")) {
        return AllocatorTuning::Unchanged("GLIBC_TUNABLES sets the allocator");
    }
    glibc::tune()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
mod glibc {
    use super::{ARENA_MAX, AllocatorTuning, MMAP_THRESHOLD};

    /// One of the two places this crate needs `unsafe` (the other is `child`): `mallopt`,
    /// which the standard library does not wrap. The workspace forbids `unsafe`; this crate
    /// only denies it, for these modules.
    #[allow(unsafe_code)]
    pub(super) fn tune() -> AllocatorTuning {
        // SAFETY: `mallopt` takes two integers and only changes the allocator's parameters;
        // glibc documents both parameters as settable at any time.
        let arena = unsafe { libc::mallopt(libc::M_ARENA_MAX, ARENA_MAX) };
        // SAFETY: as above.
        let mmap = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) };
        // `mallopt` returns 1 on success and 0 on error.
        if arena == 1 && mmap == 1 {
            AllocatorTuning::Applied { arena_max: ARENA_MAX, mmap_threshold: MMAP_THRESHOLD }
        } else {
            AllocatorTuning::Unchanged("mallopt refused the settings")
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
mod glibc {
    use super::AllocatorTuning;

    pub(super) fn tune() -> AllocatorTuning {
        AllocatorTuning::Unchanged("not glibc: its allocator's own defaults are kept")
    }
}
