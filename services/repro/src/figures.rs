//! Figures 2–5 of the paper from an experiment: the trajectories of run 0 (stable
//! tracking, first noise level) and, per method and noise level, the ensemble-mean error
//! over time (the series whose RMS is the table's ensemble figure).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, Method, RobotState};
use flotilla_figures::{ErrorPoint, ErrorSeries, FigureSet, Format, Trajectory, draw_figures};
use flotilla_scenario::Scenario;

use crate::ExperimentResult;

/// The robot paths of run 0 of `method` at noise level 0, leader first.
fn trajectories(scenario: &Scenario, method: Method) -> Result<Vec<Trajectory>> {
    let config = scenario.sim_config(method, 0)?;
    let mut tracks: Vec<Trajectory> = config
        .formation
        .robots()
        .map(|id| Trajectory { label: id.to_string(), points: Vec::new() })
        .collect();
    let mut sim = FleetSim::new(&config, &SeedTree::new(scenario.seed), 0)?;
    sim.run(&mut |_: u64, states: &[RobotState], _: &[FollowerSample]| {
        for (track, state) in tracks.iter_mut().zip(states) {
            track.points.push((state.pose.x, state.pose.y));
        }
    });
    Ok(tracks)
}

fn sigma_label(v: f64, w: f64) -> String {
    if v == w { format!("σ = {v}") } else { format!("σv = {v}, σω = {w}") }
}

/// Draws Figures 2–5 as PNG and SVG into `dir`; returns the files written, sorted.
pub fn draw(scenario: &Scenario, result: &ExperimentResult, dir: &Path) -> Result<Vec<PathBuf>> {
    let method = scenario.methods.first().copied().unwrap_or(Method::StableTracking);
    let errors = result
        .cases
        .iter()
        .map(|case| ErrorSeries {
            label: format!(
                "{}, {} (mean of {} runs × {} followers)",
                if case.method == Method::Ekf { "EKF" } else { "stable tracking" },
                sigma_label(case.sigma_v, case.sigma_omega),
                result.runs,
                result.followers
            ),
            points: case
                .series
                .means()
                .map(|(k, m)| ErrorPoint {
                    t: k as f64 * result.dt,
                    x: m[0],
                    y: m[1],
                    theta_deg: m[2].to_degrees(),
                })
                .collect(),
        })
        .collect();
    let set = FigureSet {
        title: format!("Scenario `{}`", scenario.name),
        trajectories: trajectories(scenario, method)?,
        errors,
    };
    draw_figures(&set, dir, &[Format::Png, Format::Svg]).context("cannot draw the figures")
}

/// The separation figure of the formation-switch experiment: run 0's closest pair over
/// time, for each case (filter off and on at each noise level), with `2r` and the
/// switches marked; PNG and SVG into `dir`.
pub fn draw_switches(e: &crate::switches::SwitchExperiment, dir: &Path) -> Result<Vec<PathBuf>> {
    use flotilla_figures::{SeparationFigure, SeparationSeries, draw_separation_figure};
    let series = e
        .cases
        .iter()
        .filter_map(|case| {
            let run = case.per_run.first()?;
            Some(SeparationSeries {
                label: format!(
                    "filter {}, {}",
                    case.filter.as_str(),
                    sigma_label(case.sigma.0, case.sigma.1)
                ),
                points: run.closest.iter().enumerate().map(|(k, d)| (k as f64 * e.dt, *d)).collect(),
            })
        })
        .collect();
    let figure = SeparationFigure {
        title: format!("Scenario `{}`: the closest two robots during formation switches (run 0)", e.scenario),
        series,
        limit: 2.0 * e.radius,
        switches: e.switches.iter().map(|(tick, shape)| (*tick as f64 * e.dt, shape.clone())).collect(),
    };
    let mut written = Vec::new();
    for format in [Format::Png, Format::Svg] {
        let path = dir.join(format!("switches_separation.{}", format.extension()));
        draw_separation_figure(&figure, &path, format)
            .with_context(|| format!("cannot draw {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}
