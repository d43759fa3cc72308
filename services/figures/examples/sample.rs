//! Draws the synthetic test set into a directory, to look at the figures by eye:
//! `cargo run -p flotilla-figures --example sample -- /tmp/flotilla-figures`.

#[path = "../tests/common/mod.rs"]
mod common;

use flotilla_figures::{Format, draw_figures};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir =
        std::env::args_os().nth(1).map_or_else(|| std::path::PathBuf::from("flotilla-figures"), Into::into);
    let set = common::synthetic_set(240.0, 0.05);
    for path in draw_figures(&set, &dir, &[Format::Png, Format::Svg])? {
        println!("{}", path.display());
    }
    Ok(())
}
