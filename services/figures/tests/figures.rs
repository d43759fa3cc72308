//! End-to-end: draw a synthetic set into a temporary directory and check the files.

mod common;

use std::path::{Path, PathBuf};

use flotilla_figures::{
    ErrorPoint, ErrorSeries, Figure, FigureError, FigureOptions, FigureSet, Format, Trajectory, draw_figures,
    draw_figures_with, render_figure,
};

const STEMS: [&str; 4] = ["fig2_trajectories", "fig3_x_error", "fig4_y_error", "fig5_theta_error"];

/// 240 s at 20 Hz: 4801 points per series, so downsampling is exercised.
fn set() -> FigureSet {
    common::synthetic_set(240.0, 0.05)
}

/// Width and height from a PNG's IHDR chunk, after checking the signature.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    (be(&bytes[16..20]), be(&bytes[20..24]))
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn draws_all_figures_in_both_formats() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("figs"); // created by draw_figures
    let options = FigureOptions { trajectory_size: (1200, 900), error_size: (1000, 500) };
    let set = set();
    let written = draw_figures_with(&set, &out, &[Format::Svg, Format::Png], &options).unwrap();

    let mut expected: Vec<PathBuf> =
        STEMS.iter().flat_map(|s| ["png", "svg"].map(|e| out.join(format!("{s}.{e}")))).collect();
    expected.sort();
    assert_eq!(written, expected, "paths, sorted");

    for path in &written {
        let bytes = read(path);
        let is_traj = path.to_string_lossy().contains("fig2");
        if path.extension().is_some_and(|e| e == "png") {
            assert!(bytes.len() > 10_000, "{} is only {} bytes", path.display(), bytes.len());
            let want = if is_traj { options.trajectory_size } else { options.error_size };
            assert_eq!(png_size(&bytes), want, "{}", path.display());
        } else {
            let svg = String::from_utf8(bytes).unwrap();
            assert!(svg.len() > 10_000, "{} is only {} bytes", path.display(), svg.len());
            assert!(svg.starts_with("<svg"), "{}", path.display());
            assert!(svg.trim_end().ends_with("</svg>"), "{}", path.display());
            let (w, h) = if is_traj { options.trajectory_size } else { options.error_size };
            assert!(svg.contains(&format!(r#"width="{w}" height="{h}""#)));
            assert_eq!(svg.matches("<text").count(), svg.matches("</text>").count());
            assert!(svg.len() < 1_000_000, "downsampling keeps SVGs small: {}", svg.len());
            let labels: &[&str] = if is_traj {
                &["x [m]", "y [m]", "leader", "follower 1", "follower 2", "follower 3"]
            } else {
                &["t [s]", "stable tracking", "EKF"]
            };
            for label in labels {
                assert!(svg.contains(label), "{} lacks {label:?}", path.display());
            }
        }
    }
    let svg = |stem: &str| String::from_utf8(read(&out.join(format!("{stem}.svg")))).unwrap();
    assert!(svg("fig3_x_error").contains("x error [m]"));
    assert!(svg("fig4_y_error").contains("y error [m]"));
    assert!(svg("fig5_theta_error").contains("θ error [°]"));
    assert!(svg("fig2_trajectories").contains("Synthetic run"));
}

#[test]
fn same_input_same_bytes() {
    let set = set();
    let options = FigureOptions::default();
    for figure in Figure::ALL {
        for format in [Format::Png, Format::Svg] {
            let a = render_figure(&set, figure, format, &options).unwrap();
            let b = render_figure(&set, figure, format, &options).unwrap();
            assert!(a == b, "{figure:?} {format:?} differs between runs");
        }
    }
    // And through the file path, into two directories.
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let w1 = draw_figures(&set, d1.path(), &[Format::Png, Format::Svg]).unwrap();
    let w2 = draw_figures(&set, d2.path(), &[Format::Png, Format::Svg]).unwrap();
    assert_eq!(w1.len(), 8);
    for (a, b) in w1.iter().zip(&w2) {
        assert_eq!(a.file_name(), b.file_name());
        assert!(read(a) == read(b), "{} differs", a.display());
    }
}

#[test]
fn default_png_sizes() {
    let set = set();
    let o = FigureOptions::default();
    let png = render_figure(&set, Figure::Trajectories, Format::Png, &o).unwrap();
    assert_eq!(png_size(&png), o.trajectory_size);
    let png = render_figure(&set, Figure::ThetaError, Format::Png, &o).unwrap();
    assert_eq!(png_size(&png), o.error_size);
}

#[test]
fn empty_data_is_an_error_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let full = set();

    let no_trajectories = FigureSet { trajectories: vec![], ..full.clone() };
    let err = draw_figures(&no_trajectories, dir.path(), &[Format::Png]).unwrap_err();
    assert!(matches!(err, FigureError::EmptyData { figure: "fig2_trajectories" }), "{err}");

    let empty_series =
        FigureSet { errors: vec![ErrorSeries { label: "nothing".into(), points: vec![] }], ..full.clone() };
    let err = draw_figures(&empty_series, dir.path(), &[Format::Svg]).unwrap_err();
    assert!(matches!(err, FigureError::EmptyData { figure: "fig3_x_error" }), "{err}");
    assert!(err.to_string().contains("fig3_x_error"));

    // Only θ is missing (all NaN): figures 3 and 4 are fine, figure 5 is empty.
    let no_theta = FigureSet {
        errors: vec![ErrorSeries {
            label: "no heading".into(),
            points: (0..10)
                .map(|i| ErrorPoint { t: f64::from(i), x: 1e-3, y: -1e-3, theta_deg: f64::NAN })
                .collect(),
        }],
        ..full
    };
    let err =
        render_figure(&no_theta, Figure::ThetaError, Format::Svg, &FigureOptions::default()).unwrap_err();
    assert!(matches!(err, FigureError::EmptyData { figure: "fig5_theta_error" }), "{err}");
    assert!(render_figure(&no_theta, Figure::YError, Format::Svg, &FigureOptions::default()).is_ok());

    let all_nan = FigureSet {
        trajectories: vec![Trajectory {
            label: "ghost".into(),
            points: vec![(f64::NAN, 0.0), (1.0, f64::INFINITY)],
        }],
        ..FigureSet::default()
    };
    let err = draw_figures(&all_nan, dir.path(), &[Format::Png]).unwrap_err();
    assert!(matches!(err, FigureError::EmptyData { figure: "fig2_trajectories" }), "{err}");

    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "nothing written");
}

#[test]
fn nan_points_are_skipped() {
    let clean = set();
    let mut dirty = clean.clone();
    for t in &mut dirty.trajectories {
        t.points.insert(0, (f64::NAN, 1.0));
        t.points.insert(100, (3.0, f64::NAN));
        t.points.push((f64::INFINITY, f64::NEG_INFINITY));
    }
    for s in &mut dirty.errors {
        let nan = ErrorPoint { t: 1.0, x: f64::NAN, y: f64::NAN, theta_deg: f64::NAN };
        s.points.insert(0, nan);
        s.points.insert(500, ErrorPoint { t: f64::NAN, ..ErrorPoint::default() });
        s.points.push(nan);
    }
    let o = FigureOptions::default();
    for figure in Figure::ALL {
        for format in [Format::Png, Format::Svg] {
            let a = render_figure(&clean, figure, format, &o).unwrap();
            let b = render_figure(&dirty, figure, format, &o).unwrap();
            assert!(a == b, "{figure:?} {format:?}: NaN points changed the output");
        }
    }
    let svg = String::from_utf8(render_figure(&dirty, Figure::XError, Format::Svg, &o).unwrap()).unwrap();
    assert!(!svg.contains("NaN") && !svg.contains("inf"));
}

#[test]
fn single_points_and_flat_series_draw() {
    // Degenerate ranges (one point, all-zero error, one instant) must still draw.
    let set = FigureSet {
        title: String::new(),
        trajectories: vec![Trajectory { label: "alone".into(), points: vec![(1.0, 2.0)] }],
        errors: vec![ErrorSeries {
            label: "zero".into(),
            points: vec![ErrorPoint { t: 5.0, ..ErrorPoint::default() }],
        }],
    };
    let dir = tempfile::tempdir().unwrap();
    let written = draw_figures(&set, dir.path(), &[Format::Png]).unwrap();
    assert_eq!(written.len(), 4);
}

#[test]
fn too_small_is_rejected() {
    let o = FigureOptions { trajectory_size: (100, 100), ..FigureOptions::default() };
    let err = render_figure(&set(), Figure::Trajectories, Format::Png, &o).unwrap_err();
    assert!(matches!(err, FigureError::InvalidSize { width: 100, .. }), "{err}");
}

#[test]
fn unwritable_directory_reports_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, b"x").unwrap();
    let err = draw_figures(&set(), &file.join("sub"), &[Format::Svg]).unwrap_err();
    match err {
        FigureError::Io { path, .. } => assert!(path.starts_with(&file), "{}", path.display()),
        other => panic!("expected Io, got {other}"),
    }
}
