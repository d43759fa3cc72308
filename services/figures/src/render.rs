//! Backends: every figure is rendered in memory (RGB pixels encoded as PNG, or SVG text),
//! so files are only written once all figures have been drawn without error.

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::style::{Drawn, OrMessage};

/// Draws with `draw` on an in-memory bitmap of `(w, h)` pixels and encodes it as PNG.
pub(crate) fn png(
    (w, h): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Drawn,
) -> Drawn<Vec<u8>> {
    let len = usize::try_from(u64::from(w) * u64::from(h) * 3).map_err(|e| e.to_string())?;
    let mut rgb = vec![0_u8; len];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        draw(&root)?;
        root.present().or_msg()?;
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Best);
        let mut writer = enc.write_header().or_msg()?;
        writer.write_image_data(&rgb).or_msg()?;
        writer.finish().or_msg()?;
    }
    Ok(out)
}

/// Draws with `draw` on an SVG document of `(w, h)` pixels and returns its bytes.
pub(crate) fn svg(
    (w, h): (u32, u32),
    draw: impl FnOnce(&DrawingArea<SVGBackend<'_>, Shift>) -> Drawn,
) -> Drawn<Vec<u8>> {
    let mut doc = String::new();
    {
        let root = SVGBackend::with_string(&mut doc, (w, h)).into_drawing_area();
        draw(&root)?;
        root.present().or_msg()?;
    }
    Ok(doc.into_bytes())
}
