//! The fleet-scaling figure: drawn as PNG and SVG from a small figure that holds a failed
//! size, deterministic, and refused when there is nothing to draw.

use flotilla_figures::{
    FigureError, Format, SCALE_FIGURE_SIZE, ScaleFigure, ScaleGuide, ScalePanel, ScaleSeries,
    draw_scale_figure, render_scale_figure,
};

/// Two panels as `flotilla bench-scale` draws them; the 1000-follower recorded run failed.
fn figure() -> ScaleFigure {
    let sizes = [3.0, 10.0, 100.0, 1000.0];
    let series = |label: &str, values: [Option<f64>; 4]| ScaleSeries {
        label: label.into(),
        points: sizes.iter().copied().zip(values).collect(),
    };
    ScaleFigure {
        title: "Fleet cost against size".into(),
        x_label: "followers".into(),
        panels: vec![
            ScalePanel {
                title: "Lockstep ticks per second".into(),
                y_label: "ticks/s".into(),
                series: vec![
                    series("without recorder", [Some(1090.0), Some(800.0), Some(333.0), Some(35.0)]),
                    series("with recorder", [Some(700.0), Some(500.0), Some(150.0), None]),
                ],
                guides: vec![ScaleGuide { label: "real time, 50 Hz".into(), value: 50.0 }],
            },
            ScalePanel {
                title: "Every size failed here".into(),
                y_label: "ms".into(),
                series: vec![series("p99", [None, None, None, None])],
                guides: vec![],
            },
        ],
    }
}

/// Width and height from a PNG's IHDR chunk, after checking the signature.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    (be(&bytes[16..20]), be(&bytes[20..24]))
}

#[test]
fn draws_png_and_svg_with_a_failed_size_marked() {
    let dir = tempfile::tempdir().unwrap();
    let (png, svg) = (dir.path().join("scale.png"), dir.path().join("scale.svg"));
    draw_scale_figure(&figure(), &png, Format::Png).unwrap();
    draw_scale_figure(&figure(), &svg, Format::Svg).unwrap();

    let png = std::fs::read(&png).unwrap();
    assert!(png.len() > 10_000, "PNG is only {} bytes", png.len());
    assert_eq!(png_size(&png), SCALE_FIGURE_SIZE);

    let svg = std::fs::read_to_string(&svg).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    for text in [
        "Fleet cost against size",
        "Lockstep ticks per second",
        "without recorder",
        "with recorder",
        "real time, 50 Hz",
        "followers",
        "× failed at 1000",
        "no measurement succeeded",
        "× failed at 3, 10, 100, 1000",
        "1000",
    ] {
        assert!(svg.contains(text), "the SVG lacks {text:?}");
    }
}

#[test]
fn same_input_same_bytes() {
    for format in [Format::Png, Format::Svg] {
        assert_eq!(
            render_scale_figure(&figure(), format).unwrap(),
            render_scale_figure(&figure(), format).unwrap()
        );
    }
}

#[test]
fn nothing_to_draw_is_an_error_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scale.png");
    let mut empty = figure();
    empty.panels.remove(0);
    let err = draw_scale_figure(&empty, &path, Format::Png).unwrap_err();
    assert!(matches!(err, FigureError::EmptyData { figure: "scale" }), "{err}");
    assert!(!path.exists());
}
