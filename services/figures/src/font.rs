//! Finding and registering the font used for all figure text.
//!
//! plotters' `ab_glyph` backend has no system font lookup: a font must be registered at run
//! time from `&'static` bytes. We read DejaVu Sans (or the file named by `FLOTILLA_FONT`)
//! once, leak it, and register it as the generic `sans-serif` family, which is also what
//! the SVG output names, so SVG viewers substitute their own sans-serif face.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock, PoisonError};

use plotters::style::{FontStyle, register_font};

use crate::FigureError;

/// Environment variable naming an explicit font file; when set, only that file is tried.
pub const FONT_ENV: &str = "FLOTILLA_FONT";

/// Font family name the figures draw with (registered on first use).
pub(crate) const FAMILY: &str = "sans-serif";

/// Standard locations of DejaVu Sans (Debian/Ubuntu, Arch, Fedora, Alpine, macOS Homebrew).
const CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/DejaVuSans.ttf",
    "/usr/local/share/fonts/DejaVuSans.ttf",
    "/opt/homebrew/share/fonts/DejaVuSans.ttf",
];

/// The font registered by this process: its path. Set once, on the first success.
static REGISTERED: OnceLock<PathBuf> = OnceLock::new();

/// Held while a first registration is in progress.
static INIT: Mutex<()> = Mutex::new(());

/// The paths [`ensure_font`] would try, in order: only `$FLOTILLA_FONT` if it is set,
/// otherwise the standard DejaVu Sans locations.
pub fn font_search_paths() -> Vec<PathBuf> {
    match std::env::var_os(FONT_ENV) {
        Some(p) if !p.is_empty() => vec![PathBuf::from(p)],
        _ => CANDIDATES.iter().map(PathBuf::from).collect(),
    }
}

/// Makes sure a font is registered with plotters and returns the file it came from.
///
/// The first successful call reads and leaks the font bytes (plotters needs `&'static`);
/// later calls return at once. A failed lookup is not cached, so installing a font later
/// in the same process works.
pub fn ensure_font() -> Result<&'static Path, FigureError> {
    if let Some(p) = REGISTERED.get() {
        return Ok(p);
    }
    // Serialise first-time registration so concurrent callers leak the bytes only once.
    let _guard = INIT.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(p) = REGISTERED.get() {
        return Ok(p);
    }
    let (path, bytes) = find_font(&font_search_paths())?;
    // Check the magic before leaking, so a stray non-font file costs nothing.
    if !looks_like_font(&bytes) {
        return Err(FigureError::BadFont { path });
    }
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    register_font(FAMILY, FontStyle::Normal, bytes)
        .map_err(|_| FigureError::BadFont { path: path.clone() })?;
    Ok(REGISTERED.get_or_init(|| path))
}

/// TrueType, OpenType (CFF) and font-collection files start with one of these tags.
fn looks_like_font(bytes: &[u8]) -> bool {
    matches!(bytes.get(..4), Some([0, 1, 0, 0] | b"OTTO" | b"true" | b"ttcf"))
}

/// Reads the first existing file of `candidates`. Missing files are skipped; any other
/// read error is reported with its path.
pub(crate) fn find_font(candidates: &[PathBuf]) -> Result<(PathBuf, Vec<u8>), FigureError> {
    for path in candidates {
        match std::fs::read(path) {
            Ok(bytes) => return Ok((path.clone(), bytes)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) if e.kind() == std::io::ErrorKind::IsADirectory => continue,
            Err(cause) => return Err(FigureError::Io { path: path.clone(), cause }),
        }
    }
    Err(FigureError::NoFont { searched: candidates.to_vec() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_fonts_name_every_path_and_the_package() {
        let dir = tempfile::tempdir().unwrap();
        let paths = vec![dir.path().join("a.ttf"), dir.path().join("b.ttf")];
        let err = find_font(&paths).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(&err, FigureError::NoFont { searched } if *searched == paths), "{msg}");
        assert!(msg.contains("a.ttf") && msg.contains("b.ttf"), "{msg}");
        assert!(msg.contains("apt-get install fonts-dejavu-core"), "{msg}");
        assert!(msg.contains(FONT_ENV), "{msg}");
    }

    #[test]
    fn first_existing_font_wins() {
        let dir = tempfile::tempdir().unwrap();
        let present = dir.path().join("present.ttf");
        std::fs::write(&present, [0, 1, 0, 0, 9]).unwrap();
        // A directory where a file is expected is skipped, like a missing file.
        let paths = vec![dir.path().join("missing.ttf"), dir.path().to_path_buf(), present.clone()];
        let (path, bytes) = find_font(&paths).unwrap();
        assert_eq!(path, present);
        assert!(looks_like_font(&bytes));
        assert!(!looks_like_font(b"<html>"));
        assert!(!looks_like_font(b""));
    }

    #[test]
    fn search_paths_default_to_dejavu() {
        // Only meaningful when the variable is unset (as in CI); nothing to check otherwise.
        if std::env::var_os(FONT_ENV).is_none() {
            let paths = font_search_paths();
            assert!(paths[0].ends_with("dejavu/DejaVuSans.ttf"));
        }
    }
}
