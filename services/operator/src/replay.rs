//! `flotilla replay FILE.mcap`: re-simulates a recorded lockstep run from the file alone (a
//! real-time one per component) and compares every recorded sample with it, bit for bit
//! ([`flotilla_analysis::replay`]).

use std::io::Write as _;
use std::path::Path;
use std::process::ExitCode;

use flotilla_analysis::replay::{Replayed, replay};

/// Prints "identical: N samples" (exit 0), or the first divergence (exit 1), or why the
/// file cannot be replayed (exit 2).
pub fn run(file: &Path) -> ExitCode {
    let mut out = std::io::stdout();
    match replay(file) {
        Ok(Replayed::Identical { samples, ticks, per_component: false }) => {
            let _ = writeln!(
                out,
                "identical: {samples} samples ({ticks} ticks re-simulated): {}",
                file.display()
            );
            ExitCode::SUCCESS
        }
        Ok(Replayed::Identical { samples, ticks, per_component: true }) => {
            let _ = writeln!(
                out,
                "identical: {samples} samples, per component (a real-time recording: every plant step \
                 re-integrated, every controller re-run on the recorded states, up to tick {ticks}): {}",
                file.display()
            );
            ExitCode::SUCCESS
        }
        Ok(Replayed::Diverged(d)) => {
            let _ = writeln!(out, "diverged: {d}");
            ExitCode::FAILURE
        }
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "error: {}", flotilla_fleet::args::error_text(&e));
            ExitCode::from(2)
        }
    }
}
