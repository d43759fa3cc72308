//! Codec round trips: core → proto → bytes → proto → core gives back the original, for
//! every converted type, on generated values (headings already wrapped into `(−π, π]`).

use std::f64::consts::PI;
use std::fmt::Debug;
use std::time::Duration;

use flotilla_core::ekf::Estimate;
use flotilla_core::formation::FollowerSlot;
use flotilla_core::sensor::Measurement;
use flotilla_core::sim::RobotState;
use flotilla_core::stats::RmsTriple;
use flotilla_core::{
    ErrorPosture, Gains, InputNoise, NoiseScaling, Pose, ReferenceVelocity, RobotId, StableTracking,
    TrackingLaw, Velocity, VelocityLimits,
};
use flotilla_proto::{
    Aggregation, ClockMode, ClockTick, FollowerSettings, FormationSettings, Method, ScenarioResults, Stamp,
    Stamped, Table1Entry, TrackingError, WireError, WireMessage, WorldError, decode, encode, v1,
};
use nalgebra::Matrix3;
use proptest::prelude::*;

/// core → proto → bytes → proto → core.
fn round_trip<C, P>(value: C) -> C
where
    P: WireMessage + From<C> + TryInto<C, Error = WireError>,
    C: Clone + Debug,
{
    let bytes = encode(&P::from(value.clone()));
    match decode::<P>(&bytes).and_then(TryInto::try_into) {
        Ok(back) => back,
        Err(err) => panic!("{value:?} failed to round-trip: {err}"),
    }
}

/// Any finite double, signed zeros and subnormals included.
fn finite() -> impl Strategy<Value = f64> {
    use proptest::num::f64 as f;
    f::POSITIVE | f::NEGATIVE | f::NORMAL | f::SUBNORMAL | f::ZERO
}

fn non_negative() -> impl Strategy<Value = f64> {
    use proptest::num::f64 as f;
    f::POSITIVE | f::NORMAL | f::SUBNORMAL | f::ZERO
}

/// A heading in `(−π, π]`, the end points among the likely values.
fn heading() -> impl Strategy<Value = f64> {
    prop_oneof![
        1 => Just(PI),
        1 => Just(0.0),
        1 => Just(-PI + f64::EPSILON * 4.0),
        8 => (-PI..=PI).prop_filter("−π wraps to π", |t| *t != -PI),
    ]
}

fn pose() -> impl Strategy<Value = Pose> {
    (finite(), finite(), heading()).prop_map(|(x, y, theta)| Pose { x, y, theta })
}

fn velocity() -> impl Strategy<Value = Velocity> {
    (finite(), finite()).prop_map(|(v, omega)| Velocity { v, omega })
}

fn error_posture() -> impl Strategy<Value = ErrorPosture> {
    (finite(), finite(), heading()).prop_map(|(x, y, theta)| ErrorPosture { x, y, theta })
}

fn world_error() -> impl Strategy<Value = WorldError> {
    (finite(), finite(), heading()).prop_map(|(dx, dy, dtheta)| WorldError { dx, dy, dtheta })
}

fn robot_id() -> impl Strategy<Value = RobotId> {
    "[A-Za-z0-9_-]{1,64}".prop_map(RobotId)
}

fn duration() -> impl Strategy<Value = Duration> {
    (0..=i64::MAX as u64, 0..1_000_000_000u32).prop_map(|(s, n)| Duration::new(s, n))
}

fn stamp() -> impl Strategy<Value = Stamp> {
    (robot_id(), any::<u64>(), any::<u64>(), duration()).prop_map(|(id, t, s, d)| Stamp::new(id, t, s, d))
}

/// Either kind of reading; ranges of any sign (noise can push one below zero).
fn measurement() -> impl Strategy<Value = Measurement> {
    prop_oneof![
        pose().prop_map(Measurement::Pose),
        (finite(), heading(), pose()).prop_map(|(range, bearing, leader)| Measurement::RangeBearing {
            range,
            bearing,
            leader
        }),
    ]
}

fn clock_tick() -> impl Strategy<Value = ClockTick> {
    let mode = prop_oneof![Just(ClockMode::Lockstep), Just(ClockMode::RealTime)];
    (
        (any::<u64>(), any::<u64>(), duration(), any::<u64>()),
        (mode, any::<bool>(), any::<bool>(), any::<u64>(), any::<u64>(), any::<bool>(), any::<u32>()),
    )
        .prop_map(
            |(
                (tick, sequence, sim_time, formation_epoch),
                (mode, paused, finished, total_ticks, run, leader_absent, controllers),
            )| {
                ClockTick {
                    tick,
                    sequence,
                    sim_time,
                    formation_epoch,
                    mode,
                    paused,
                    finished,
                    total_ticks,
                    run,
                    leader_absent,
                    controllers,
                }
            },
        )
}

fn controller() -> impl Strategy<Value = Method> {
    prop_oneof![Just(Method::StableTracking), Just(Method::Ekf)]
}

fn law() -> impl Strategy<Value = TrackingLaw> {
    prop_oneof![Just(TrackingLaw::Paper), Just(TrackingLaw::Kanayama)]
}

fn gains() -> impl Strategy<Value = Gains> {
    (non_negative(), non_negative(), non_negative()).prop_map(|(kx, ky, ktheta)| Gains { kx, ky, ktheta })
}

fn bound() -> impl Strategy<Value = f64> {
    use proptest::num::f64 as f;
    prop_oneof![1 => Just(f64::INFINITY), 3 => f::POSITIVE | f::NORMAL | f::SUBNORMAL]
}

fn limits() -> impl Strategy<Value = VelocityLimits> {
    (bound(), bound()).prop_map(|(v_max, omega_max)| VelocityLimits { v_max, omega_max })
}

fn tracking() -> impl Strategy<Value = StableTracking> {
    (law(), gains(), limits()).prop_map(|(law, gains, limits)| StableTracking { law, gains, limits })
}

fn reference() -> impl Strategy<Value = ReferenceVelocity> {
    prop_oneof![Just(ReferenceVelocity::Leader), Just(ReferenceVelocity::Waypoint)]
}

/// Settings for `id` following `leader`.
fn settings(id: RobotId, leader: RobotId) -> impl Strategy<Value = FollowerSettings> {
    (0.001f64..100.0, finite(), controller(), tracking(), reference()).prop_map(
        move |(distance, bearing, controller, tracking, reference)| FollowerSettings {
            slot: FollowerSlot { id: id.clone(), leader: leader.clone(), distance, bearing },
            controller,
            tracking,
            reference,
        },
    )
}

/// A valid formation: a random tree over distinct names, followers listed in random order.
fn formation() -> impl Strategy<Value = FormationSettings> {
    proptest::collection::btree_set("[A-Za-z0-9_-]{1,12}", 1..8)
        .prop_flat_map(|names| {
            let names: Vec<RobotId> = names.into_iter().map(RobotId).collect();
            let n = names.len();
            // Follower i (names[i], i ≥ 1) follows one of names[0..i]: a tree rooted at names[0].
            let parents: Vec<_> = (1..n).map(|i| 0..i).collect();
            (Just(names), parents)
        })
        .prop_flat_map(|(names, parents)| {
            let followers: Vec<_> = parents
                .iter()
                .enumerate()
                .map(|(i, &p)| settings(names[i + 1].clone(), names[p].clone()))
                .collect();
            (Just(names[0].clone()), followers.prop_shuffle())
        })
        .prop_map(|(leader, followers)| match FormationSettings::new(leader, followers) {
            Ok(settings) => settings,
            Err(err) => panic!("generated an invalid formation: {err}"),
        })
}

fn rms() -> impl Strategy<Value = RmsTriple> {
    (non_negative(), non_negative(), non_negative()).prop_map(|(x, y, theta_deg)| RmsTriple {
        x,
        y,
        theta_deg,
    })
}

fn table_entry() -> impl Strategy<Value = Table1Entry> {
    let scaling = prop_oneof![Just(NoiseScaling::PerStep), Just(NoiseScaling::Density)];
    let aggregation = prop_oneof![Just(Aggregation::Ensemble), Just(Aggregation::PerRun)];
    (controller(), non_negative(), non_negative(), scaling, aggregation, rms(), proptest::option::of(rms()))
        .prop_map(|(method, sigma_v, sigma_omega, scaling, aggregation, rms, paper)| Table1Entry {
            method,
            noise: InputNoise { sigma_v, sigma_omega, scaling },
            aggregation,
            rms,
            paper,
        })
}

proptest! {
    #[test]
    fn poses(p in pose()) {
        prop_assert_eq!(round_trip::<_, v1::Pose2D>(p), p);
    }

    #[test]
    fn velocities(v in velocity()) {
        prop_assert_eq!(round_trip::<_, v1::Velocity2D>(v), v);
    }

    #[test]
    fn error_postures(e in error_posture()) {
        prop_assert_eq!(round_trip::<_, v1::ErrorPosture>(e), e);
    }

    #[test]
    fn world_errors(e in world_error()) {
        prop_assert_eq!(round_trip::<_, v1::WorldError>(e), e);
    }

    #[test]
    fn tracking_gains(l in law(), g in gains()) {
        prop_assert_eq!(round_trip::<_, v1::TrackingGains>((l, g)), (l, g));
    }

    #[test]
    fn velocity_limits(l in limits()) {
        prop_assert_eq!(round_trip::<_, v1::VelocityLimits>(l), l);
    }

    #[test]
    fn robot_states(s in stamp(), pose in pose(), velocity in velocity()) {
        let value = Stamped::new(s, RobotState { pose, velocity });
        prop_assert_eq!(round_trip::<_, v1::RobotState>(value.clone()), value);
    }

    #[test]
    fn velocity_commands(s in stamp(), v in velocity()) {
        let value = Stamped::new(s, v);
        prop_assert_eq!(round_trip::<_, v1::VelocityCommand>(value.clone()), value);
    }

    #[test]
    fn estimates(s in stamp(), pose in pose(), c in proptest::array::uniform9(finite())) {
        let value = Stamped::new(s, Estimate { pose, covariance: Matrix3::from_column_slice(&c) });
        prop_assert_eq!(round_trip::<_, v1::Estimate>(value.clone()), value);
    }

    #[test]
    fn measurements(s in stamp(), m in measurement()) {
        let value = Stamped::new(s, m);
        prop_assert_eq!(round_trip::<_, v1::Measurement>(value.clone()), value);
    }

    #[test]
    fn clock_ticks(c in clock_tick()) {
        prop_assert_eq!(round_trip::<_, v1::Clock>(c), c);
    }

    #[test]
    fn tracking_errors(
        s in stamp(),
        leader in robot_id(),
        waypoint in pose(),
        error in error_posture(),
        world_error in world_error(),
        controller in controller(),
    ) {
        let value = Stamped::new(s, TrackingError { leader, waypoint, error, world_error, controller });
        prop_assert_eq!(round_trip::<_, v1::TrackingErrorSample>(value.clone()), value);
    }

    #[test]
    fn follower_settings(f in (robot_id(), robot_id()).prop_flat_map(|(a, b)| settings(a, b))) {
        prop_assert_eq!(round_trip::<_, v1::FollowerSpec>(f.clone()), f);
    }

    #[test]
    fn formations(f in formation()) {
        prop_assert_eq!(round_trip::<_, v1::Formation>(f.clone()), f);
    }

    #[test]
    fn table_entries(e in table_entry()) {
        prop_assert_eq!(round_trip::<_, v1::Table1Row>(e), e);
    }

    #[test]
    fn scenario_results(
        scenario in "[ -~]{1,40}",
        seed in any::<u64>(),
        runs in any::<u64>(),
        dt in proptest::num::f64::POSITIVE | proptest::num::f64::NORMAL,
        duration in duration(),
        rows in proptest::collection::vec(table_entry(), 0..6),
    ) {
        let value = ScenarioResults { scenario, seed, runs, dt, duration, rows };
        prop_assert_eq!(round_trip::<_, v1::ScenarioSummary>(value.clone()), value);
    }

    /// Arbitrary bytes never panic the decoder or the conversions: they fail with a typed
    /// error or give a value.
    #[test]
    fn garbage_is_an_error_not_a_panic(bytes in proptest::collection::vec(any::<u8>(), 0..64)) {
        let _ = decode::<v1::RobotState>(&bytes).and_then(Stamped::<RobotState>::try_from);
        let _ = decode::<v1::Formation>(&bytes).and_then(FormationSettings::try_from);
        let _ = decode::<v1::Estimate>(&bytes).and_then(Stamped::<Estimate>::try_from);
        let _ = decode::<v1::Measurement>(&bytes).and_then(Stamped::<Measurement>::try_from);
        let _ = decode::<v1::Clock>(&bytes).and_then(ClockTick::try_from);
    }
}
