//! Figures 2–5 from recordings, through `flotilla-figures`: the trajectories of the first
//! file's robots, and for each method × noise level present the x, y and θ error over
//! time, averaged over files and followers at each tick (the series whose RMS is the
//! report's ensemble figure).

use std::path::{Path, PathBuf};

use flotilla_core::sim::{Method, RobotState};
use flotilla_figures::{ErrorPoint, ErrorSeries, FigureSet, Format, Trajectory, draw_figures};
use flotilla_proto::{Stamped, TrackingError};
use flotilla_record::limits::MAX_ROBOTS;

use crate::error::AnalysisError;
use crate::reader::{Visitor, read_recording};
use crate::report::{ReportOptions, accumulate, sort_groups};

/// Points kept per robot path: when a path reaches twice this, every other point is
/// dropped and later states are sampled half as often, so memory stays bounded.
const PATH_POINTS: usize = 8192;

/// Collects each robot's path and which robots are followed.
#[derive(Default)]
struct Paths {
    tracks: Vec<Trajectory>,
    /// Per track: keep every `stride`-th state; states seen.
    strides: Vec<(u64, u64)>,
    leaders: Vec<String>,
}

impl Visitor for Paths {
    fn state(&mut self, s: &Stamped<RobotState>) {
        let id = s.stamp.robot_id.as_str();
        let p = (s.value.pose.x, s.value.pose.y);
        // The reader passes at most `MAX_ROBOTS` robots, so this search stays short.
        let Some(i) = self.tracks.iter().position(|t| t.label == id) else {
            self.tracks.push(Trajectory { label: id.to_owned(), points: vec![p] });
            self.strides.push((1, 1));
            return;
        };
        let (track, (stride, seen)) = (&mut self.tracks[i], &mut self.strides[i]);
        if *seen % *stride == 0 {
            track.points.push(p);
            if track.points.len() >= 2 * PATH_POINTS {
                let mut keep = 0;
                track.points.retain(|_| {
                    keep += 1;
                    keep % 2 == 1
                });
                *stride *= 2;
            }
        }
        *seen += 1;
    }

    fn error(&mut self, s: &Stamped<TrackingError>) {
        let leader = s.value.leader.as_str();
        if !self.leaders.iter().any(|l| l == leader) && self.leaders.len() < MAX_ROBOTS {
            self.leaders.push(leader.to_owned());
        }
    }
}

fn sigma_label(v: Option<f64>, w: Option<f64>) -> String {
    match (v, w) {
        (Some(v), Some(w)) if v == w => format!("σ = {v}"),
        (Some(v), Some(w)) => format!("σv = {v}, σω = {w}"),
        _ => "σ unknown".to_owned(),
    }
}

/// Draws Figures 2–5 as PNG and SVG into `dir`; returns the files written, sorted, and the
/// warnings of the read (truncated files).
pub fn plot(files: &[PathBuf], dir: &Path) -> Result<(Vec<PathBuf>, Vec<String>), AnalysisError> {
    let (mut groups, reports, warnings) = accumulate(files, &ReportOptions::default())?;
    sort_groups(&mut groups);
    let first = files.first().ok_or(AnalysisError::NoInput)?;
    let mut paths = Paths::default();
    read_recording(first, &mut paths)?;
    // The fleet leader (a robot no one's follower's samples name as follower, but that is
    // followed) is drawn first, as Figure 2 expects.
    let followers: Vec<String> = reports.first().map(|r| r.read.followers.clone()).unwrap_or_default();
    paths.tracks.sort_by_key(|t| {
        let is_root = !followers.contains(&t.label) && paths.leaders.contains(&t.label);
        (!is_root, followers.contains(&t.label), t.label.clone())
    });
    let errors = groups
        .iter()
        .map(|g| {
            let dt = g.dt.unwrap_or(1.0);
            ErrorSeries {
                label: format!(
                    "{}, {} (mean of {} file(s) × {} followers)",
                    if g.method == Some(Method::Ekf) { "EKF" } else { "stable tracking" },
                    sigma_label(g.sigma_v, g.sigma_omega),
                    g.files_len(),
                    g.followers_len(),
                ),
                points: g
                    .series
                    .means()
                    .map(|(k, m)| ErrorPoint {
                        t: k as f64 * dt,
                        x: m[0],
                        y: m[1],
                        theta_deg: m[2].to_degrees(),
                    })
                    .collect(),
            }
        })
        .collect();
    let title = reports
        .first()
        .and_then(|r| r.scenario.clone())
        .map_or_else(|| "Recordings".to_owned(), |s| format!("Recordings of `{s}`"));
    if paths.tracks.is_empty() && groups.is_empty() {
        return Err(AnalysisError::NothingToPlot { path: first.clone(), warnings: warnings.join("; ") });
    }
    let set = FigureSet { title, trajectories: paths.tracks, errors };
    Ok((draw_figures(&set, dir, &[Format::Png, Format::Svg])?, warnings))
}
