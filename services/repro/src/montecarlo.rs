//! Monte Carlo over runs, for every method × noise level of a scenario.

use std::time::{Duration, Instant};

use flotilla_core::angle::wrap_angle;
use flotilla_core::batch::{ErrorLanes, RunBatch};
use flotilla_core::control::ErrorPosture;
use flotilla_core::lanes::{F64s, LANES, U64s};
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, RobotState, SampleSink, SimConfig, SimConfigError};
use flotilla_core::stats::{EnsembleSeries, RmsTriple, RunningStats, SquareSums};
use flotilla_scenario::{Aggregation, Method, Scenario};
use rayon::prelude::*;
use serde::Serialize;

/// Runs per parallel job, by the kind of case. Fixed for a case (not derived from the
/// thread count, nor from the engine) so the order in which floating-point sums are
/// formed, and therefore every bit of the result, does not depend on how many threads run
/// the jobs. A case the batch steps takes 20 runs a job, five vectors of four, so what a
/// tick costs besides the vectors (the leader's command, the ensemble's sums) is spread
/// over more runs; any other case 4, so jobs stay small and the threads finish together.
fn runs_per_job(config: &SimConfig) -> u32 {
    if RunBatch::supports(config) { 20 } else { 4 }
}

/// How to run an experiment.
#[derive(Default)]
pub struct RunOptions<'a> {
    /// Worker threads (`None`: one per core).
    pub threads: Option<usize>,
    /// Called with 1 after each run finishes, from any thread.
    pub on_run_done: Option<&'a (dyn Fn(u64) + Sync)>,
    /// Which simulation runs the runs (the result is the same bits either way).
    pub engine: Engine,
}

/// Which simulation steps an experiment's runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Engine {
    /// The job's runs stepped together ([`RunBatch`]) where the case allows it
    /// (no schedule, no safety filter), one [`FleetSim`] a run otherwise.
    #[default]
    Fastest,
    /// One [`FleetSim`] a run, always: the reference the batch is checked against.
    PerRun,
    /// As [`Engine::Fastest`], with the batch's step compiled for the baseline instruction
    /// set even where the CPU has AVX2 ([`RunBatch::run_baseline`]): what the
    /// vectors gain, measured in one run.
    BatchBaseline,
}

/// The statistics of one follower over every run of a case.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FollowerResult {
    /// The follower.
    pub id: String,
    /// RMS over every sample of every run.
    pub rms: RmsTriple,
    /// Largest |error| seen, per axis (θ in degrees).
    pub max_abs: RmsTriple,
}

/// The result of one method at one noise level.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CaseResult {
    /// The method.
    pub method: Method,
    /// Index of the noise level in the scenario.
    pub level: usize,
    /// σ on `v`, m/s.
    pub sigma_v: f64,
    /// σ on `ω`, rad/s.
    pub sigma_omega: f64,
    /// Ensemble average over runs and followers at each instant, then RMS over time.
    pub ensemble: RmsTriple,
    /// RMS over every sample of every run and follower.
    pub per_run: RmsTriple,
    /// Spread (standard deviation across runs) of each run's own RMS.
    pub per_run_std: RmsTriple,
    /// Per follower, pooled over runs.
    pub followers: Vec<FollowerResult>,
    /// Mean normalised estimation error squared of the EKF (3 for a consistent filter);
    /// `None` for stable tracking.
    pub mean_nees: Option<f64>,
    /// Follower-steps simulated.
    pub follower_steps: u64,
    /// Per-instant sums behind `ensemble`, for figures.
    #[serde(skip)]
    pub series: EnsembleSeries,
}

impl CaseResult {
    /// The figure the scenario's aggregation selects.
    #[must_use]
    pub fn aggregated(&self, aggregation: Aggregation) -> RmsTriple {
        match aggregation {
            Aggregation::Ensemble => self.ensemble,
            Aggregation::PerRun => self.per_run,
        }
    }
}

/// Everything a scenario's Monte Carlo produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExperimentResult {
    /// Scenario name.
    pub scenario: String,
    /// Seed.
    pub seed: u64,
    /// Runs per case.
    pub runs: u32,
    /// Step, seconds.
    pub dt: f64,
    /// Ticks per run.
    pub ticks: u64,
    /// Followers in the formation.
    pub followers: usize,
    /// The aggregation the table shows.
    pub aggregation: Aggregation,
    /// One per method × noise level, methods outermost, in scenario order.
    pub cases: Vec<CaseResult>,
    /// Wall time of the Monte Carlo.
    #[serde(skip)]
    pub elapsed: Duration,
}

impl ExperimentResult {
    /// Follower-steps over all cases.
    #[must_use]
    pub fn follower_steps(&self) -> u64 {
        self.cases.iter().map(|c| c.follower_steps).sum()
    }
}

/// What one job (a chunk of runs of one case) hands back, to be merged in order.
struct ChunkResult {
    series: EnsembleSeries,
    followers: Vec<SquareSums>,
    max_abs: Vec<[f64; 3]>,
    /// One pooled statistic per run, in run order.
    runs: Vec<SquareSums>,
    nees: NeesSum,
}

/// NEES values summed and counted: the mean is all a case reports. A run's own sum is
/// formed sample by sample and added to its chunk's run by run, in both engines alike.
#[derive(Debug, Clone, Copy, Default)]
struct NeesSum {
    sum: f64,
    count: u64,
}

impl NeesSum {
    fn merge(&mut self, other: &NeesSum) {
        self.sum += other.sum;
        self.count += other.count;
    }

    fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }
}

impl ChunkResult {
    /// Adds a finished run's per-follower statistics and NEES sum, in run order.
    fn finish_run(
        &mut self,
        run_followers: &[SquareSums],
        run_nees: &NeesSum,
        on_run_done: Option<&(dyn Fn(u64) + Sync)>,
    ) {
        self.nees.merge(run_nees);
        let mut pooled = SquareSums::default();
        for (total, this_run) in self.followers.iter_mut().zip(run_followers) {
            total.merge(this_run);
            pooled.merge(this_run);
        }
        self.runs.push(pooled);
        if let Some(done) = on_run_done {
            done(1);
        }
    }
}

struct RunSink<'a> {
    chunk: &'a mut ChunkResult,
    run_followers: Vec<SquareSums>,
    run_nees: NeesSum,
}

impl SampleSink for RunSink<'_> {
    #[inline]
    fn on_tick(&mut self, tick: u64, states: &[RobotState], followers: &[FollowerSample]) {
        let index = usize::try_from(tick).unwrap_or(usize::MAX);
        let chunk = &mut *self.chunk;
        let errors = followers.iter().map(|sample| &sample.error);
        record_tick(&mut chunk.series, &mut chunk.max_abs, &mut self.run_followers, index, errors);
        for (i, sample) in followers.iter().enumerate() {
            if let Some(estimate) = &sample.estimate
                && let Some(nees) = estimate.nees(&states[i + 1].pose)
            {
                self.run_nees.sum += nees;
                self.run_nees.count += 1;
            }
        }
    }
}

/// One run's error samples of one tick (follower by follower) into the statistics: the
/// run's sums of squares and the largest errors per follower, and the instant's ensemble
/// sums, added to the series once. Both engines call it, so both give the same bits.
#[inline]
fn record_tick<'e>(
    series: &mut EnsembleSeries,
    max_abs: &mut [[f64; 3]],
    run_followers: &mut [SquareSums],
    index: usize,
    errors: impl Iterator<Item = &'e ErrorPosture>,
) {
    let mut tick_sums = [0.0; 3];
    let mut count = 0;
    for ((e, stats), m) in errors.zip(run_followers.iter_mut()).zip(max_abs.iter_mut()) {
        // Wrapped once for every statistic (the error posture's θ already is, but a
        // statistic must not rely on it).
        let theta = wrap_angle(e.theta);
        tick_sums[0] += e.x;
        tick_sums[1] += e.y;
        tick_sums[2] += theta;
        stats.push_wrapped(e.x, e.y, theta);
        m[0] = m[0].max(e.x.abs());
        m[1] = m[1].max(e.y.abs());
        m[2] = m[2].max(theta.abs());
        count += 1;
    }
    series.add_sums(index, tick_sums, count);
}

fn run_chunk(
    config: &SimConfig,
    seeds: &SeedTree,
    runs: std::ops::Range<u32>,
    options: &RunOptions<'_>,
) -> Result<ChunkResult, SimConfigError> {
    let on_run_done = options.on_run_done;
    let n = config.formation.followers().len();
    let mut chunk = ChunkResult {
        series: EnsembleSeries::with_capacity(usize::try_from(config.ticks).unwrap_or(0)),
        followers: vec![SquareSums::default(); n],
        max_abs: vec![[0.0; 3]; n],
        runs: Vec::with_capacity(runs.len()),
        nees: NeesSum::default(),
    };
    if options.engine != Engine::PerRun && RunBatch::supports(config) {
        let baseline = options.engine == Engine::BatchBaseline;
        return run_chunk_batched(config, seeds, runs, chunk, on_run_done, baseline);
    }
    for run in runs {
        let mut sim = FleetSim::new(config, seeds, u64::from(run))?;
        let mut sink = RunSink {
            chunk: &mut chunk,
            run_followers: vec![SquareSums::default(); n],
            run_nees: NeesSum::default(),
        };
        sim.run(&mut sink);
        let (run_followers, run_nees) = (sink.run_followers, sink.run_nees);
        chunk.finish_run(&run_followers, &run_nees, on_run_done);
    }
    Ok(chunk)
}

/// [`run_chunk`] with the runs stepped together: the same statistics, fed in the same
/// order (each instant's ensemble sums run by run, each run's sums of squares sample by
/// sample), so the same bits; formed four runs at a time, as the batch hands them.
fn run_chunk_batched(
    config: &SimConfig,
    seeds: &SeedTree,
    runs: std::ops::Range<u32>,
    mut chunk: ChunkResult,
    on_run_done: Option<&(dyn Fn(u64) + Sync)>,
    baseline: bool,
) -> Result<ChunkResult, SimConfigError> {
    let n = config.formation.followers().len();
    let mut batch = RunBatch::new(config, seeds, u64::from(runs.start)..u64::from(runs.end))?;
    let lanes = batch.runs();
    let groups = lanes.div_ceil(LANES);
    // Per group and follower: Σ x², Σ y², Σ θ² in each lane.
    let mut squares = vec![[F64s::default(); 3]; groups * n];
    let mut max_abs = vec![[F64s::default(); 3]; n];
    // Per group: each lane's NEES sum (in sample order; a lane without a value adds +0.0,
    // which leaves unchanged every sum begun at +0.0, a sum that can never be −0.0) and
    // count.
    let mut nees = vec![(F64s::default(), U64s::default()); groups];
    let series = &mut chunk.series;
    let sink = |tick: u64, errors: &[ErrorLanes]| {
        let index = usize::try_from(tick).unwrap_or(usize::MAX);
        for (group, (errors, squares)) in errors.chunks_exact(n).zip(squares.chunks_exact_mut(n)).enumerate()
        {
            let mut tick_sums = [F64s::default(); 3];
            let (nees_sum, nees_count) = &mut nees[group];
            for ((e, sq), m) in errors.iter().zip(squares.iter_mut()).zip(max_abs.iter_mut()) {
                *nees_sum = *nees_sum + F64s::select(e.nees_valid, e.nees, F64s::default());
                *nees_count = nees_count.wrapping_add(e.nees_valid & U64s::splat(1));
                // θ is wrapped (ErrorLanes): the statistics need no wrap_angle here.
                for (axis, value) in [e.x, e.y, e.theta].into_iter().enumerate() {
                    tick_sums[axis] = tick_sums[axis] + value;
                    sq[axis] = sq[axis] + value * value;
                    // f64::max's choice: a NaN sample leaves the maximum as it was.
                    m[axis] = value.abs().max(m[axis]);
                }
            }
            // Run by run, as one FleetSim a run would add them.
            for lane in 0..LANES.min(lanes - group * LANES) {
                series.add_sums(index, tick_sums.map(|t| t.0[lane]), n as u64);
            }
        }
    };
    if baseline {
        batch.run_baseline(sink)
    } else {
        batch.run(sink)
    }
    let samples = config.ticks;
    for (group, squares) in squares.chunks_exact(n).enumerate() {
        for lane in 0..LANES.min(lanes - group * LANES) {
            let run_followers: Vec<SquareSums> =
                squares.iter().map(|sq| SquareSums::from_sums(samples, sq.map(|s| s.0[lane]))).collect();
            let (sum, count) = nees[group];
            chunk.finish_run(
                &run_followers,
                &NeesSum { sum: sum.0[lane], count: count.0[lane] },
                on_run_done,
            );
        }
    }
    for (total, m) in chunk.max_abs.iter_mut().zip(&max_abs) {
        for (t, lanes) in total.iter_mut().zip(m) {
            *t = lanes.0.iter().fold(*t, |acc, &x| acc.max(x));
        }
    }
    Ok(chunk)
}

/// Runs every method × noise level of `scenario`, `scenario.runs` times each.
pub fn run_experiment(
    scenario: &Scenario,
    options: &RunOptions<'_>,
) -> Result<ExperimentResult, SimConfigError> {
    let seeds = SeedTree::new(scenario.seed);
    let runs = scenario.runs.get();
    let levels = scenario.noise.levels.get_ref();
    let mut cases = Vec::new();
    for &method in &scenario.methods {
        for level in 0..levels.len() {
            cases.push((method, level, scenario.sim_config(method, level)?));
        }
    }
    let jobs: Vec<(usize, std::ops::Range<u32>)> = cases
        .iter()
        .enumerate()
        .flat_map(|(case, (_, _, config))| {
            let per_job = runs_per_job(config);
            (0..runs).step_by(per_job as usize).map(move |start| (case, start..(start + per_job).min(runs)))
        })
        .collect();

    let started = Instant::now();
    let work = || -> Result<Vec<ChunkResult>, SimConfigError> {
        jobs.par_iter()
            .map(|(case, range)| run_chunk(&cases[*case].2, &seeds, range.clone(), options))
            .collect()
    };
    let chunks = match options.threads {
        Some(threads) => rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build()
            .map_err(|_| SimConfigError::NonFinite("thread pool could not be built"))?
            .install(work)?,
        None => work()?,
    };
    let elapsed = started.elapsed();

    let mut chunks = chunks.into_iter();
    let mut results = Vec::with_capacity(cases.len());
    let names: Vec<String> = cases
        .first()
        .map(|c| c.2.formation.followers().iter().map(|s| s.id.to_string()).collect())
        .unwrap_or_default();
    for (method, level, config) in &cases {
        let n = names.len();
        let mut series = EnsembleSeries::with_capacity(usize::try_from(config.ticks).unwrap_or(0));
        let mut followers = vec![SquareSums::default(); n];
        let mut max_abs = vec![[0.0f64; 3]; n];
        let mut per_run = SquareSums::default();
        let mut run_rms = [RunningStats::default(); 3];
        let mut nees = NeesSum::default();
        // Jobs were made case by case, each case split into the same number of chunks.
        for chunk in chunks.by_ref().take(runs.div_ceil(runs_per_job(config)) as usize) {
            series.merge(&chunk.series);
            for (total, part) in followers.iter_mut().zip(&chunk.followers) {
                total.merge(part);
            }
            for (total, part) in max_abs.iter_mut().zip(&chunk.max_abs) {
                for (t, p) in total.iter_mut().zip(part) {
                    *t = t.max(*p);
                }
            }
            for run in &chunk.runs {
                per_run.merge(run);
                let r = run.rms();
                run_rms[0].push(r.x);
                run_rms[1].push(r.y);
                run_rms[2].push(r.theta_deg);
            }
            nees.merge(&chunk.nees);
        }
        let sigma = levels[*level];
        results.push(CaseResult {
            method: *method,
            level: *level,
            sigma_v: sigma.sigma_v.get(),
            sigma_omega: sigma.sigma_omega.get(),
            ensemble: series.rms(),
            per_run: per_run.rms(),
            per_run_std: RmsTriple {
                x: run_rms[0].variance().sqrt(),
                y: run_rms[1].variance().sqrt(),
                theta_deg: run_rms[2].variance().sqrt(),
            },
            followers: names
                .iter()
                .zip(&followers)
                .zip(&max_abs)
                .map(|((id, stats), m)| FollowerResult {
                    id: id.clone(),
                    rms: stats.rms(),
                    max_abs: RmsTriple { x: m[0], y: m[1], theta_deg: m[2].to_degrees() },
                })
                .collect(),
            mean_nees: nees.mean(),
            follower_steps: u64::from(runs) * config.ticks * n as u64,
            series,
        });
    }
    Ok(ExperimentResult {
        scenario: scenario.name.clone(),
        seed: scenario.seed,
        runs,
        dt: scenario.dt.get(),
        ticks: scenario.ticks(),
        followers: names.len(),
        aggregation: scenario.aggregation,
        cases: results,
        elapsed,
    })
}
