//! The separation figure: drawn as PNG and SVG from two runs through three formation
//! switches, deterministic, and refused when there is nothing to draw.

use flotilla_figures::{
    FigureError, Format, SEPARATION_FIGURE_SIZE, SeparationFigure, SeparationSeries, draw_separation_figure,
    render_separation_figure,
};

/// 60 s at 50 Hz (3001 points a series): without the filter the closest pair dips well
/// below 2r = 0.10 m at each switch, with it the dips stop just above; a few NaN samples.
fn figure() -> SeparationFigure {
    let switches = [(10.0, "wedge → line"), (25.0, "line → diamond"), (40.0, "diamond → wedge")];
    let series = |label: &str, depth: f64| {
        let points = (0..=3000)
            .map(|k| {
                let t = f64::from(k) * 0.02;
                let dip: f64 =
                    switches.iter().map(|(s, _)| depth * (-((t - s - 3.0) / 1.5).powi(2)).exp()).sum();
                let d = if k % 997 == 500 { f64::NAN } else { 0.3 - dip };
                (t, d)
            })
            .collect();
        SeparationSeries { label: label.into(), points }
    };
    SeparationFigure {
        title: "Closest pair during formation switches".into(),
        series: vec![series("filter off", 0.26), series("filter on", 0.19)],
        limit: 0.1,
        switches: switches.iter().map(|&(t, l)| (t, l.to_owned())).collect(),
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
fn draws_png_and_svg_with_legend_limit_and_switches() {
    let dir = tempfile::tempdir().unwrap();
    let (png, svg) = (dir.path().join("separation.png"), dir.path().join("separation.svg"));
    draw_separation_figure(&figure(), &png, Format::Png).unwrap();
    draw_separation_figure(&figure(), &svg, Format::Svg).unwrap();

    let png = std::fs::read(&png).unwrap();
    assert!(png.len() > 10_000, "PNG is only {} bytes", png.len());
    assert_eq!(png_size(&png), SEPARATION_FIGURE_SIZE);

    let svg = std::fs::read_to_string(&svg).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    for text in [
        "Closest pair during formation switches",
        "filter off",
        "filter on",
        "2r = 0.10 m",
        "wedge → line",
        "line → diamond",
        "diamond → wedge",
        "time (s)",
        "closest pair distance (m)",
    ] {
        assert!(svg.contains(text), "the SVG lacks {text:?}");
    }
}

#[test]
fn same_input_same_bytes() {
    for format in [Format::Png, Format::Svg] {
        assert_eq!(
            render_separation_figure(&figure(), format).unwrap(),
            render_separation_figure(&figure(), format).unwrap()
        );
    }
}

#[test]
fn nothing_to_draw_is_an_error_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("separation.png");
    let no_series = SeparationFigure { series: vec![], ..figure() };
    let no_finite = SeparationFigure {
        series: vec![
            SeparationSeries { label: "empty".into(), points: vec![] },
            SeparationSeries { label: "nan".into(), points: vec![(f64::NAN, 0.2), (1.0, f64::INFINITY)] },
        ],
        ..figure()
    };
    for empty in [no_series, no_finite] {
        let err = draw_separation_figure(&empty, &path, Format::Png).unwrap_err();
        assert!(matches!(err, FigureError::EmptyData { figure: "separation" }), "{err}");
        assert!(!path.exists());
    }
}

#[test]
fn a_bad_safety_distance_is_an_error() {
    let err =
        render_separation_figure(&SeparationFigure { limit: f64::NAN, ..figure() }, Format::Svg).unwrap_err();
    assert!(matches!(err, FigureError::InvalidLimit { figure: "separation", .. }), "{err}");
    assert!(err.to_string().contains("2r"), "{err}");
}
