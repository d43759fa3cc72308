//! `flotilla-analysis serve`: the statistics of a running fleet, live. A Zenoh peer that
//! streams every follower's error samples into Welford statistics (and a bounded window of
//! recent samples), answers `flotilla/<fleet>/analysis/rms` (JSON; `?robot=ID` for one
//! follower, `?window=SECONDS` for the RMS over the most recent samples) and puts a summary
//! on `flotilla/<fleet>/analysis/summary` every second.
//!
//! Every answer also has `separation`: the plant's per-tick `separation` messages
//! aggregated ([`LiveSeparation`]: `radius`, `min_distance`, `min_tick`, `min_pair`,
//! `seconds_below`, `violations`, `latest: { tick, min_distance, pairs_below }`, and
//! `ignored`, the messages not taken by why), each message checked against the run's
//! radius, its robots and the fleet's clock (`clock`, through the clock guard every peer
//! uses) before it counts.
//!
//! Samples reach it in the order each follower published them, the order they are written
//! to a recording, so after a run the live per-follower RMS equals the batch report of
//! that run's recording.
//!
//! Before it joins, it asks the fleet's plant what run it plays (`flotilla/<fleet>/run`),
//! and every answer carries that run (`run`: scenario, method, noise level and σ, run
//! index, clock mode…), so its figures are labelled with the run actually played.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow};
use flotilla_core::control::ErrorPosture;
use flotilla_core::stats::{ErrorStats, RmsTriple};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::run_info::{self, RunLabel};
use flotilla_fleet::tick::{ClockGuard, ClockRules, ClockVerdict, Throttle};
use flotilla_fleet::wire::decode_sample;
use flotilla_proto::{ClockTick, Stamped, TrackingError, v1};
use serde::Serialize;
use tracing::{debug, info, warn};
use zenoh::bytes::Encoding;

use crate::safety::{LiveSeparation, Refusal, SeparationView};

/// One follower's live statistics.
#[derive(Debug, Default)]
struct FollowerLive {
    stats: ErrorStats,
    max_abs: [f64; 3],
    /// Most recent samples, `(sim time s, error)`, at most the kept window.
    recent: VecDeque<(f64, ErrorPosture)>,
    last_tick: u64,
    /// Sequence numbers, counted by the recorder's rule (duplicates, late arrivals and
    /// restarts are not losses).
    sequences: flotilla_record::gaps::SequenceTracker,
    /// Error samples lost.
    gaps: u64,
}

/// The live statistics of a fleet.
#[derive(Debug)]
pub struct LiveStats {
    followers: BTreeMap<String, FollowerLive>,
    keep_seconds: f64,
    run: Option<RunLabel>,
    separation: LiveSeparation,
    /// The fleet's clock, believed by the rules of every peer: what a separation's tick
    /// must be near.
    clock: ClockGuard,
}

/// One follower in a reply.
#[derive(Debug, Serialize)]
pub struct FollowerView {
    /// The follower.
    pub id: String,
    /// Error samples so far.
    pub samples: u64,
    /// RMS over every sample (x, y m; θ °).
    pub rms: RmsTriple,
    /// Largest |error| per axis (θ °).
    pub max_abs: RmsTriple,
    /// The latest tick seen.
    pub tick: u64,
    /// Missing sequence numbers.
    pub gaps: u64,
    /// RMS over the requested window, if one was asked for.
    pub window: Option<WindowView>,
}

/// The RMS over the most recent samples.
#[derive(Debug, Serialize)]
pub struct WindowView {
    /// Window length, seconds of simulated time.
    pub seconds: f64,
    /// Samples in it.
    pub samples: u64,
    /// Their RMS.
    pub rms: RmsTriple,
}

/// The reply of `analysis/rms` and the summary.
#[derive(Debug, Serialize)]
pub struct LiveView {
    /// The run the fleet plays, as its plant described it.
    pub run: Option<RunLabel>,
    /// Every follower (or the one asked for), sorted by id.
    pub followers: Vec<FollowerView>,
    /// Every follower's samples pooled.
    pub overall: Option<FollowerView>,
    /// The plant's separation messages, aggregated.
    pub separation: SeparationView,
}

impl LiveStats {
    /// Empty statistics keeping up to `keep_seconds` of recent samples per follower.
    #[must_use]
    pub fn new(keep_seconds: f64) -> Self {
        Self {
            followers: BTreeMap::new(),
            keep_seconds,
            run: None,
            separation: LiveSeparation::default(),
            clock: ClockGuard::new(ClockRules::default(), None),
        }
    }

    /// Labels every view with the run the statistics are of (and believes only clocks of
    /// its run index).
    #[must_use]
    pub fn of_run(mut self, run: RunLabel) -> Self {
        self.clock = ClockGuard::new(ClockRules::default(), Some(run.run));
        self.run = Some(run);
        self
    }

    /// Aggregates the separation messages with `separation` (the run's radius, step and
    /// robots).
    #[must_use]
    pub fn with_separation(mut self, separation: LiveSeparation) -> Self {
        self.separation = separation;
        self
    }

    /// Takes one of the fleet's clocks (for the separations' tick check).
    pub fn clock(&mut self, clock: &ClockTick, now: Instant) -> ClockVerdict {
        self.clock.check(clock, now)
    }

    /// Takes one separation message, or says why not (and counts it).
    pub fn separation(&mut self, message: &v1::Separation) -> Result<(), Refusal> {
        self.separation.observe(message, self.clock.last_tick())
    }

    /// Counts a separation message that did not decode.
    pub fn separation_malformed(&mut self) {
        self.separation.malformed();
    }

    /// Adds one error sample.
    pub fn push(&mut self, robot: &str, tick: u64, sequence: u64, sim_time: f64, e: &ErrorPosture) {
        let f = self.followers.entry(robot.to_owned()).or_default();
        f.gaps = f.gaps.saturating_add(f.sequences.observe(sequence));
        f.stats.push(e);
        for (m, v) in f.max_abs.iter_mut().zip([e.x, e.y, e.theta]) {
            *m = m.max(v.abs());
        }
        f.recent.push_back((sim_time, *e));
        while f.recent.front().is_some_and(|(t, _)| sim_time - t > self.keep_seconds) {
            f.recent.pop_front();
        }
        f.last_tick = tick;
    }

    fn view_of(id: &str, f: &FollowerLive, window: Option<f64>) -> FollowerView {
        let window = window.map(|seconds| {
            let newest = f.recent.back().map_or(0.0, |(t, _)| *t);
            let mut s = ErrorStats::default();
            for (_, e) in f.recent.iter().filter(|(t, _)| newest - t < seconds) {
                s.push(e);
            }
            WindowView { seconds, samples: s.count(), rms: s.rms() }
        });
        FollowerView {
            id: id.to_owned(),
            samples: f.stats.count(),
            rms: f.stats.rms(),
            max_abs: RmsTriple { x: f.max_abs[0], y: f.max_abs[1], theta_deg: f.max_abs[2].to_degrees() },
            tick: f.last_tick,
            gaps: f.gaps,
            window,
        }
    }

    /// The view of every follower (or of `robot`), with a window if asked for.
    pub fn view(&self, robot: Option<&str>, window: Option<f64>) -> Result<LiveView, String> {
        if let Some(w) = window
            && !(w.is_finite() && w > 0.0 && w <= self.keep_seconds)
        {
            return Err(format!("window must be in (0, {}] seconds, got {w}", self.keep_seconds));
        }
        if let Some(id) = robot {
            let f = self.followers.get(id).ok_or_else(|| format!("no error samples from robot `{id}`"))?;
            return Ok(LiveView {
                run: self.run.clone(),
                followers: vec![Self::view_of(id, f, window)],
                overall: None,
                separation: self.separation.view(),
            });
        }
        let mut all = FollowerLive::default();
        for f in self.followers.values() {
            all.stats.merge(&f.stats);
            for (m, v) in all.max_abs.iter_mut().zip(f.max_abs) {
                *m = m.max(v);
            }
            all.gaps = all.gaps.saturating_add(f.gaps);
            all.last_tick = all.last_tick.max(f.last_tick);
        }
        Ok(LiveView {
            run: self.run.clone(),
            followers: self.followers.iter().map(|(id, f)| Self::view_of(id, f, window)).collect(),
            overall: (!self.followers.is_empty()).then(|| Self::view_of("all", &all, None)),
            separation: self.separation.view(),
        })
    }
}

/// Serves live statistics until the session ends or the process is stopped. First it asks
/// the fleet's plant what run it plays, for up to `start_timeout`.
pub async fn serve(
    session: zenoh::Session,
    keys: FleetKeys,
    keep_seconds: f64,
    start_timeout: Duration,
) -> Result<()> {
    let fleet_run = run_info::fetch(&session, &keys, start_timeout).await?;
    let label = fleet_run.label();
    let formation = fleet_run.scenario.formation().map_err(|e| anyhow!("the run's formation: {e}"))?;
    let robots: BTreeSet<String> = formation.robots().map(ToString::to_string).collect();
    let separation = LiveSeparation::new(
        Some(fleet_run.scenario.safety.radius.get()),
        Some(fleet_run.scenario.dt.get()),
        Some(robots),
    );
    let stats =
        Arc::new(Mutex::new(LiveStats::new(keep_seconds).of_run(label.clone()).with_separation(separation)));
    let s = Arc::clone(&stats);
    // Every follower's error key, declared: see `flotilla_fleet::wire::declare_route`.
    let follower_ids = formation.followers().iter().map(|f| f.id.as_str());
    let _routes =
        flotilla_fleet::wire::declare_robot_routes(&session, &keys, follower_ids, &["error"]).await?;
    let _errors = session
        .declare_subscriber(keys.every_robot("error"))
        .callback(move |sample| {
            match decode_sample::<v1::TrackingErrorSample>(&sample)
                .map_err(|e| e.to_string())
                .and_then(|m| Stamped::<TrackingError>::try_from(m).map_err(|e| e.to_string()))
            {
                Ok(st) => s.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(
                    st.stamp.robot_id.as_str(),
                    st.stamp.tick,
                    st.stamp.sequence,
                    st.stamp.sim_time.as_secs_f64(),
                    &st.value.error,
                ),
                Err(e) => warn!(key = %sample.key_expr(), error = %e, "malformed error sample ignored"),
            }
        })
        .await
        .map_err(|e| anyhow!("error subscriber: {e}"))?;
    let s = Arc::clone(&stats);
    let _clock = session
        .declare_subscriber(keys.clock())
        .callback(move |sample| {
            let tick = decode_sample::<v1::Clock>(&sample)
                .map_err(|e| e.to_string())
                .and_then(|c| ClockTick::try_from(c).map_err(|e| e.to_string()));
            match tick {
                Ok(tick) => {
                    s.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clock(&tick, Instant::now());
                }
                Err(e) => debug!(error = %e, "malformed clock ignored"),
            }
        })
        .await
        .map_err(|e| anyhow!("clock subscriber: {e}"))?;
    let s = Arc::clone(&stats);
    let log = Mutex::new(Throttle::new(Duration::from_secs(1)));
    let _separation = session
        .declare_subscriber(keys.separation())
        .callback(move |sample| {
            let mut stats = s.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            let refused = match decode_sample::<v1::Separation>(&sample) {
                Ok(m) => stats.separation(&m).err().map(|r| r.to_string()),
                Err(e) => {
                    stats.separation_malformed();
                    Some(format!("malformed: {e}"))
                }
            };
            drop(stats);
            if let Some(why) = refused
                && let Some(n) =
                    log.lock().unwrap_or_else(std::sync::PoisonError::into_inner).allow(Instant::now())
            {
                warn!(key = %sample.key_expr(), held_back = n, "separation ignored: {why}");
            }
        })
        .await
        .map_err(|e| anyhow!("separation subscriber: {e}"))?;
    let queryable = session
        .declare_queryable(format!("{}/analysis/rms", keys.root()))
        .await
        .map_err(|e| anyhow!("queryable: {e}"))?;
    let summary = session
        .declare_publisher(format!("{}/analysis/summary", keys.root()))
        .encoding(Encoding::APPLICATION_JSON)
        .await
        .map_err(|e| anyhow!("summary publisher: {e}"))?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive(flotilla_fleet::keys::Role::Analysis, "analysis"))
        .await
        .map_err(|e| anyhow!("liveliness token: {e}"))?;
    info!(
        fleet = keys.root(),
        scenario = label.scenario,
        method = label.method.as_str(),
        level = label.level,
        run = label.run,
        "live analysis up"
    );
    let mut every_second = tokio::time::interval(Duration::from_secs(1));
    loop {
        tokio::select! {
            query = queryable.recv_async() => {
                let query = query.map_err(|e| anyhow!("queryable closed: {e}"))?;
                let params = query.parameters();
                let robot = params.get("robot").map(str::to_owned);
                let window = match params.get("window").map(str::parse::<f64>) {
                    None => Ok(None),
                    Some(Ok(w)) => Ok(Some(w)),
                    Some(Err(_)) => Err("window must be a number of seconds".to_owned()),
                };
                let unknown: Vec<String> = params.iter().map(|(k, _)| k.to_owned()).filter(|k| k != "robot" && k != "window" && !k.starts_with('_')).collect();
                let answer = if unknown.is_empty() {
                    window.and_then(|w| stats.lock().unwrap_or_else(std::sync::PoisonError::into_inner).view(robot.as_deref(), w))
                } else {
                    Err(format!("unknown parameter `{}`; known: robot, window", unknown.join("`, `")))
                };
                let sent = match answer.and_then(|v| serde_json::to_vec(&v).map_err(|e| e.to_string())) {
                    Ok(bytes) => query.reply(query.key_expr().clone(), bytes).encoding(Encoding::APPLICATION_JSON).await,
                    Err(message) => query.reply_err(message).encoding(Encoding::TEXT_PLAIN).await,
                };
                if let Err(e) = sent {
                    warn!(error = %e, "reply failed");
                }
            }
            _ = every_second.tick() => {
                let view = stats.lock().unwrap_or_else(std::sync::PoisonError::into_inner).view(None, None);
                if let Ok(view) = view
                    && !view.followers.is_empty()
                    && let Ok(bytes) = serde_json::to_vec(&view)
                    && let Err(e) = summary.put(bytes).await
                {
                    warn!(error = %e, "summary not published");
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_and_gaps() {
        let mut s = LiveStats::new(10.0);
        for k in 0..100u64 {
            let e = ErrorPosture { x: if k < 50 { 1.0 } else { 0.0 }, y: 0.0, theta: 0.0 };
            // Sequence 60 is missing.
            if k != 60 {
                s.push("f1", k, k, k as f64 * 0.1, &e);
            }
        }
        let v = s.view(Some("f1"), Some(4.0)).unwrap();
        let f = &v.followers[0];
        assert_eq!(f.samples, 99);
        assert_eq!(f.gaps, 1);
        let w = f.window.as_ref().unwrap();
        assert_eq!(w.rms.x, 0.0, "the last 4 s are all zero");
        assert!((f.rms.x - (50.0f64 / 99.0).sqrt()).abs() < 1e-12);
        assert!(s.view(Some("ghost"), None).is_err());
        assert!(s.view(None, Some(11.0)).is_err());
        assert!(s.view(None, Some(f64::NAN)).is_err());
        assert!(s.view(None, None).unwrap().run.is_none());
    }

    #[test]
    fn views_are_labelled_with_the_run() {
        let keys = FleetKeys::new("demo").unwrap();
        let source = run_info::ScenarioSource::read("preset:paper-fit").unwrap();
        let d = run_info::RunDescription::new(
            &keys,
            &source,
            flotilla_core::sim::Method::Ekf,
            1,
            4,
            flotilla_proto::ClockMode::RealTime,
            0,
        )
        .unwrap();
        let run = run_info::FleetRun::parse(&d.to_json().unwrap(), "demo").unwrap();
        let mut s = LiveStats::new(10.0).of_run(run.label());
        s.push("f1", 0, 0, 0.0, &ErrorPosture { x: 0.1, y: 0.0, theta: 0.0 });
        let v = serde_json::to_value(s.view(None, None).unwrap()).unwrap();
        assert_eq!(v["run"]["method"], "ekf", "{v}");
        assert_eq!(v["run"]["level"], 1);
        assert_eq!(v["run"]["run"], 4);
        assert_eq!(v["run"]["mode"], "real-time");
        assert_eq!(v["run"]["scenario"], "paper-fit");
        let one = serde_json::to_value(s.view(Some("f1"), None).unwrap()).unwrap();
        assert_eq!(one["run"]["method"], "ekf");
    }

    #[test]
    fn the_reply_carries_the_separation_checked_against_the_fleets_clock() {
        let mut s = LiveStats::new(10.0).with_separation(LiveSeparation::new(Some(0.05), Some(0.01), None));
        let separation = |tick: u64, distance: f64| v1::Separation {
            tick,
            sequence: tick,
            min_distance: distance,
            robot_a: "f1".into(),
            robot_b: "f2".into(),
            pairs_below: u32::from(distance < 0.1),
            radius: 0.05,
            close_pairs: if distance < 0.1 {
                vec![v1::ClosePair { robot_a: "f1".into(), robot_b: "f2".into(), distance }]
            } else {
                vec![]
            },
            ..v1::Separation::default()
        };
        let clock = ClockTick {
            tick: 2_000,
            sequence: 2_000,
            sim_time: Duration::from_secs(20),
            formation_epoch: 0,
            mode: flotilla_proto::ClockMode::Lockstep,
            paused: false,
            finished: false,
            total_ticks: 0,
            run: 0,
            leader_absent: false,
            controllers: 3,
        };
        assert_eq!(s.clock(&clock, Instant::now()), ClockVerdict::Accepted);
        assert!(
            matches!(s.separation(&separation(5, 0.2)), Err(Refusal::FarTick { .. })),
            "far from tick 2000"
        );
        s.separation(&separation(1_999, 0.2)).unwrap();
        s.separation(&separation(2_000, 0.07)).unwrap();
        s.separation_malformed();
        let v = serde_json::to_value(s.view(None, None).unwrap()).unwrap();
        let sep = &v["separation"];
        assert_eq!(sep["radius"], 0.05, "{v}");
        assert_eq!(sep["min_distance"], 0.07);
        assert_eq!(sep["min_tick"], 2_000);
        assert_eq!(sep["min_pair"], serde_json::json!(["f1", "f2"]));
        assert_eq!(sep["seconds_below"], 0.01);
        assert_eq!(sep["violations"], 1);
        assert_eq!(
            sep["latest"],
            serde_json::json!({ "tick": 2_000, "min_distance": 0.07, "pairs_below": 1 })
        );
        assert_eq!(sep["ignored"]["far_tick"], 1);
        assert_eq!(sep["ignored"]["malformed"], 1);
    }

    #[test]
    fn extreme_sequence_numbers_count_by_the_recorders_rule() {
        let mut s = LiveStats::new(10.0);
        let e = ErrorPosture { x: 0.1, y: 0.0, theta: 0.0 };
        s.push("f1", 0, 0, 0.0, &e);
        s.push("f1", 1, u64::MAX, 0.01, &e); // a forged or broken number: no overflow
        s.push("f1", 2, 0, 0.02, &e); // a restarted publisher: not a loss
        s.push("f1", 3, 1, 0.03, &e);
        let v = s.view(Some("f1"), None).unwrap();
        assert_eq!(v.followers[0].gaps, u64::MAX - 1);
        let all = s.view(None, None).unwrap();
        assert_eq!(all.overall.unwrap().gaps, u64::MAX - 1);
    }
}
