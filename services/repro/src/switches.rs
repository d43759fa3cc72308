//! The formation-switch experiment (`flotilla-repro switches`): a scenario's
//! `[[schedule]]` of switches run as a Monte Carlo with the safety filter off and on, at
//! every noise level: how close robots came, how often and how long they were closer than
//! `2r`, how long the formation took to settle after each switch, and what the filter
//! costs in tracking error.

use flotilla_core::rng::SeedTree;
use flotilla_core::safety::{FilterOutcome, closest_pair, pairs_within};
use flotilla_core::sim::{
    FilterMode, FleetSim, FollowerSample, RobotState, ScheduledAction, SimConfig, SimConfigError,
};
use flotilla_scenario::{Method, Scenario};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeSet;

/// A follower has settled after a switch once every follower is within this distance of
/// its waypoint (metres) until the next switch.
pub const SETTLED_WITHIN: f64 = 0.05;

/// One run's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunFigures {
    /// The closest any two robots came, metres.
    pub min_distance: f64,
    /// Times a pair came closer than `2r`.
    pub violations: u64,
    /// Seconds with some pair closer than `2r`.
    pub seconds_below: f64,
    /// Per switch: seconds from the switch until the formation settled (`None`: it did not
    /// before the next switch or the end).
    pub settling: Vec<Option<f64>>,
    /// RMS of the followers' position error `(x_e, y_e)` over the run, metres.
    pub rms_x: f64,
    /// See `rms_x`.
    pub rms_y: f64,
    /// Fraction of follower-ticks at which the filter changed the command (or, monitoring,
    /// would have).
    pub adjusted: f64,
    /// Fraction of follower-ticks at which it braked (constraints in conflict).
    pub braked: f64,
    /// The closest pair's distance at every tick (for the figure), metres.
    #[serde(skip)]
    pub closest: Vec<f64>,
}

/// One case: a noise level with the filter off or on, over every run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SwitchCase {
    /// Index of the noise level in the scenario.
    pub level: usize,
    /// σ on `v` (m/s) and on `ω` (rad/s).
    pub sigma: (f64, f64),
    /// `off` or `on`.
    pub filter: FilterMode,
    /// Runs.
    pub runs: usize,
    /// Runs with at least one violation.
    pub runs_violating: usize,
    /// Violations per run, mean.
    pub violations_mean: f64,
    /// The closest approach of all runs, metres.
    pub min_distance: f64,
    /// The mean over runs of each run's closest approach, metres.
    pub min_distance_mean: f64,
    /// Seconds below `2r` per run, mean.
    pub seconds_below_mean: f64,
    /// Settling time after a switch (settled ones), mean and largest, seconds.
    pub settling_mean: Option<f64>,
    /// See `settling_mean`.
    pub settling_max: Option<f64>,
    /// Switches (over every run) that did not settle before the next one.
    pub unsettled: usize,
    /// Followers' position error RMS, mean over runs, metres.
    pub rms_x: f64,
    /// See `rms_x`.
    pub rms_y: f64,
    /// Fraction of follower-ticks the filter changed, and braked.
    pub adjusted: f64,
    /// See `adjusted`.
    pub braked: f64,
    /// Every run, in run order.
    pub per_run: Vec<RunFigures>,
}

/// The experiment's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SwitchExperiment {
    /// Scenario name.
    pub scenario: String,
    /// The safety radius `r`, metres.
    pub radius: f64,
    /// Step, seconds.
    pub dt: f64,
    /// Each switch: its tick and the shape's name.
    pub switches: Vec<(u64, String)>,
    /// Off then on, for each noise level in order.
    pub cases: Vec<SwitchCase>,
}

/// Runs `runs` runs of `scenario` (stable tracking) at every noise level with the filter
/// off and on. Deterministic: each run's randomness is its own stream, results are in run
/// order whatever the thread count.
pub fn run_switches(scenario: &Scenario, runs: usize) -> Result<SwitchExperiment, SimConfigError> {
    let seeds = SeedTree::new(scenario.seed);
    let mut cases = Vec::new();
    let first = scenario.sim_config(Method::StableTracking, 0)?;
    let switches: Vec<(u64, String)> = first
        .schedule
        .iter()
        .filter(|c| matches!(c.action, ScheduledAction::Formation { .. }))
        .map(|c| c.tick)
        .zip(scenario.schedule.iter().filter_map(|e| e.shape.clone()))
        .collect();
    for level in 0..scenario.noise.levels.get_ref().len() {
        for filter in [FilterMode::Off, FilterMode::On] {
            let mut config = scenario.sim_config(Method::StableTracking, level)?;
            config.safety.filter = filter;
            config.validate()?;
            let per_run = (0..runs as u64)
                .into_par_iter()
                .map(|run| one_run(&config, &seeds, run, &switches))
                .collect::<Result<Vec<_>, _>>()?;
            cases.push(summarise(level, &config, filter, per_run));
        }
    }
    Ok(SwitchExperiment {
        scenario: scenario.name.clone(),
        radius: first.safety.barrier.safety_radius,
        dt: first.dt,
        switches,
        cases,
    })
}

fn one_run(
    config: &SimConfig,
    seeds: &SeedTree,
    run: u64,
    switches: &[(u64, String)],
) -> Result<RunFigures, SimConfigError> {
    let mut sim = FleetSim::new(config, seeds, run)?;
    let limit = 2.0 * config.safety.barrier.safety_radius;
    let mut points = Vec::new();
    let mut close = Vec::new();
    let mut below: BTreeSet<(usize, usize)> = BTreeSet::new();
    let (mut violations, mut ticks_below) = (0u64, 0u64);
    let (mut sum_x, mut sum_y, mut samples) = (0.0, 0.0, 0u64);
    let (mut adjusted, mut braked) = (0u64, 0u64);
    let mut closest = Vec::with_capacity(config.ticks as usize);
    // Per tick: the largest follower's distance from its waypoint.
    let mut worst = Vec::with_capacity(config.ticks as usize);
    sim.run(&mut |_, states: &[RobotState], followers: &[FollowerSample]| {
        points.clear();
        points.extend(states.iter().map(|s| (s.pose.x, s.pose.y)));
        closest.push(closest_pair(&points).map_or(f64::INFINITY, |p| p.2));
        pairs_within(&points, limit, &mut close);
        let now: BTreeSet<(usize, usize)> = close.iter().map(|&(i, j, _)| (i, j)).collect();
        violations += now.difference(&below).count() as u64;
        ticks_below += u64::from(!now.is_empty());
        below = now;
        let mut w: f64 = 0.0;
        for f in followers {
            sum_x += f.error.x * f.error.x;
            sum_y += f.error.y * f.error.y;
            samples += 1;
            w = w.max(f.error.x.hypot(f.error.y));
            match f.safety {
                Some(FilterOutcome::Adjusted) => adjusted += 1,
                Some(FilterOutcome::Brake) => braked += 1,
                _ => {}
            }
        }
        worst.push(w);
    });
    let n = samples.max(1) as f64;
    let settling = switches
        .iter()
        .enumerate()
        .map(|(i, &(start, _))| {
            let end = switches.get(i + 1).map_or(worst.len() as u64, |s| s.0).min(worst.len() as u64);
            let window = &worst[start as usize..end as usize];
            match window.iter().rposition(|&e| e >= SETTLED_WITHIN) {
                None => Some(0.0),
                Some(last) if last + 1 == window.len() => None,
                Some(last) => Some((last + 1) as f64 * config.dt),
            }
        })
        .collect();
    Ok(RunFigures {
        min_distance: closest.iter().copied().fold(f64::INFINITY, f64::min),
        violations,
        seconds_below: ticks_below as f64 * config.dt,
        settling,
        rms_x: (sum_x / n).sqrt(),
        rms_y: (sum_y / n).sqrt(),
        adjusted: adjusted as f64 / n,
        braked: braked as f64 / n,
        closest,
    })
}

fn summarise(level: usize, config: &SimConfig, filter: FilterMode, per_run: Vec<RunFigures>) -> SwitchCase {
    let runs = per_run.len();
    let mean = |f: &dyn Fn(&RunFigures) -> f64| per_run.iter().map(f).sum::<f64>() / runs.max(1) as f64;
    let settled: Vec<f64> = per_run.iter().flat_map(|r| r.settling.iter().flatten().copied()).collect();
    SwitchCase {
        level,
        sigma: (config.noise.sigma_v, config.noise.sigma_omega),
        filter,
        runs,
        runs_violating: per_run.iter().filter(|r| r.violations > 0).count(),
        violations_mean: mean(&|r| r.violations as f64),
        min_distance: per_run.iter().map(|r| r.min_distance).fold(f64::INFINITY, f64::min),
        min_distance_mean: mean(&|r| r.min_distance),
        seconds_below_mean: mean(&|r| r.seconds_below),
        settling_mean: (!settled.is_empty()).then(|| settled.iter().sum::<f64>() / settled.len() as f64),
        settling_max: settled.iter().copied().reduce(f64::max),
        unsettled: per_run.iter().map(|r| r.settling.iter().filter(|s| s.is_none()).count()).sum(),
        rms_x: mean(&|r| r.rms_x),
        rms_y: mean(&|r| r.rms_y),
        adjusted: mean(&|r| r.adjusted),
        braked: mean(&|r| r.braked),
        per_run,
    }
}

/// The experiment as a Markdown table, one row per case.
#[must_use]
pub fn markdown(e: &SwitchExperiment) -> String {
    let mut out = String::from(
        "| σ | filter | runs with a violation | violations / run | closest (min / mean of runs) | s below 2r / run | settling mean / max (unsettled) | RMS x / y | filter changed / braked |\n\
         |---|---|---|---|---|---|---|---|---|\n",
    );
    for c in &e.cases {
        let settling = match (c.settling_mean, c.settling_max) {
            (Some(m), Some(x)) => format!("{m:.2} s / {x:.2} s ({})", c.unsettled),
            _ => format!("– ({})", c.unsettled),
        };
        out.push_str(&format!(
            "| {} | {} | {} of {} | {:.2} | {:.3} m / {:.3} m | {:.3} | {settling} | {:.4} m / {:.4} m | {:.2} % / {:.2} % |\n",
            c.sigma.0,
            c.filter.as_str(),
            c.runs_violating,
            c.runs,
            c.violations_mean,
            c.min_distance,
            c.min_distance_mean,
            c.seconds_below_mean,
            c.rms_x,
            c.rms_y,
            100.0 * c.adjusted,
            100.0 * c.braked,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_filter_removes_the_violations_of_jumping_switches_and_runs_are_deterministic() {
        let mut scenario = flotilla_scenario::presets::load("switches").unwrap().unwrap();
        // Slots jumping and followers keeping their names' slots: the switches cut across.
        scenario.transition.seconds = flotilla_scenario::NonNegative::new(0.0).unwrap();
        scenario.transition.assignment = flotilla_core::transition::Assignment::AsNamed;
        let e = run_switches(&scenario, 2).unwrap();
        assert_eq!(e.cases.len(), 4);
        assert_eq!(e.switches.len(), 4);
        let (off, on) = (&e.cases[0], &e.cases[1]);
        assert!(off.violations_mean > 0.0, "{}", markdown(&e));
        assert_eq!(on.runs_violating, 0, "{}", markdown(&e));
        assert!(on.min_distance >= 2.0 * e.radius, "{}", markdown(&e));
        assert_eq!(run_switches(&scenario, 2).unwrap(), e, "the same seed gives the same figures");
    }
}
