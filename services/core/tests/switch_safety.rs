//! Formation switches with the safety filter on keep every pair of robots at least `2r`
//! apart: noise-free, any switch between the shipped shapes, from any of them, at any
//! spacing the shapes are safe at. With the filter off, the same kind of switch (the
//! paper's square to a line, followers named across) brings robots closer than `2r`.

#![allow(clippy::unwrap_used)] // test helpers: a panic is the failure report

use flotilla_core::control::{Gains, StableTracking, TrackingLaw, VelocityLimits};
use flotilla_core::formation::{FormationSpec, RobotId};
use flotilla_core::plant::{InputNoise, Integrator, NoiseScaling};
use flotilla_core::pose::Pose;
use flotilla_core::rng::SeedTree;
use flotilla_core::safety::{BarrierConfig, closest_pair};
use flotilla_core::shape::Shape;
use flotilla_core::sim::{
    FilterMode, FleetSim, FollowerConfig, FollowerSample, LeaderMotion, Localisation, OmegaProfile,
    RobotState, Safety, ScheduledAction, ScheduledChange, SimConfig, StartOffset, Switching,
};
use flotilla_core::transition::Assignment;
use flotilla_core::waypoint::ReferenceVelocity;
use proptest::prelude::*;

const RADIUS: f64 = 0.05;

fn followers(n: usize) -> Vec<RobotId> {
    (1..=n).map(|k| RobotId::new(format!("f{k}"))).collect()
}

/// `n` followers in `from` at `spacing`, switched at 2 s to `to` at `to_spacing` (matched
/// as `assignment` says, over `transition` s), for 14 s in all, noise-free.
fn config(
    n: usize,
    (from, spacing): (Shape, f64),
    (to, to_spacing): (Shape, f64),
    filter: FilterMode,
    assignment: Assignment,
    transition: f64,
) -> SimConfig {
    let leader = RobotId::new("leader");
    let ids = followers(n);
    let start = from.slots(&leader, &ids, spacing).unwrap();
    let target = to.slots(&leader, &ids, to_spacing).unwrap();
    let tracking = StableTracking::new(
        TrackingLaw::Kanayama,
        Gains { kx: 2.0, ky: 20.0, ktheta: 6.0 },
        VelocityLimits { v_max: 1.0, omega_max: 3.0 },
    )
    .unwrap();
    let dt = 0.01;
    let config = SimConfig {
        dt,
        ticks: 1400,
        integrator: Integrator::ExactArc,
        noise: InputNoise { sigma_v: 0.0, sigma_omega: 0.0, scaling: NoiseScaling::PerStep },
        leader_input_noise: true,
        actuator: flotilla_core::ActuatorLimits::DEFAULT,
        leader_motion: LeaderMotion { speed: 0.3, omega: OmegaProfile::Constant { omega: 0.05 } },
        leader_start: Pose::default(),
        start_offset: StartOffset::default(),
        formation: FormationSpec { leader, followers: start }.validate().unwrap(),
        followers: vec![
            FollowerConfig {
                tracking,
                reference: ReferenceVelocity::Waypoint,
                localisation: Localisation::TruePose,
            };
            n
        ],
        switching: Switching { transition_ticks: (transition / dt).round() as u64, assignment },
        safety: Safety {
            filter,
            barrier: BarrierConfig { safety_radius: RADIUS, ..BarrierConfig::default() },
        },
        schedule: vec![ScheduledChange {
            tick: 200,
            action: ScheduledAction::Formation { followers: target, assignment },
        }],
    };
    config.validate().unwrap();
    config
}

/// The smallest centre distance between any two robots over the run, and the largest
/// follower's distance from its waypoint at the end.
fn closest_approach(config: &SimConfig) -> (f64, f64) {
    let mut sim = FleetSim::new(config, &SeedTree::new(1), 0).unwrap();
    let mut points = Vec::new();
    let mut min = f64::INFINITY;
    let mut last_error = 0.0;
    sim.run(&mut |_, states: &[RobotState], followers: &[FollowerSample]| {
        points.clear();
        points.extend(states.iter().map(|s| (s.pose.x, s.pose.y)));
        if let Some((_, _, d)) = closest_pair(&points) {
            min = min.min(d);
        }
        last_error = followers.iter().map(|f| f.error.x.hypot(f.error.y)).fold(0.0, f64::max);
    });
    assert!(sim.refused_switches().is_empty(), "{:?}", sim.refused_switches());
    (min, last_error)
}

fn shape(n: usize) -> impl Strategy<Value = Shape> {
    let shapes: Vec<Shape> = Shape::ALL.into_iter().filter(|s| *s != Shape::Square || n == 3).collect();
    proptest::sample::select(shapes)
}

fn case() -> impl Strategy<Value = (usize, Shape, f64, Shape, f64, bool)> {
    (3usize..=5).prop_flat_map(|n| (Just(n), shape(n), 0.25..0.5f64, shape(n), 0.25..0.5f64, any::<bool>()))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn with_the_filter_on_no_switch_brings_robots_closer_than_2r(
        (n, from, spacing, to, to_spacing, optimal) in case()
    ) {
        let assignment = if optimal { Assignment::Optimal } else { Assignment::AsNamed };
        let c = config(n, (from, spacing), (to, to_spacing), FilterMode::On, assignment, 2.0);
        let (min, error) = closest_approach(&c);
        let case = format!("{n} followers {from:?} {spacing:.3} → {to:?} {to_spacing:.3} ({assignment:?})");
        prop_assert!(min >= 2.0 * RADIUS - 1e-3, "{case}: closest {min:.4} m");
        // Safe, and (with the slots matched so that their straight paths keep apart) not
        // by standing still: every follower is near its new slot at the end, within the
        // lag an offset waypoint keeps on the leader's turn (a few cm at a metre out: see
        // `waypoint`), far from a robot stuck behind another (a spacing, ≥ 0.25 m, or more). Followers named across each
        // other's paths may wait on one another for longer than the run.
        if assignment == Assignment::Optimal {
            prop_assert!(error < 0.1, "{case}: a follower is {error:.3} m from its waypoint at the end");
        }
    }
}

#[test]
fn the_same_switch_without_the_filter_comes_closer_than_2r_and_with_it_does_not() {
    // The square to a line abreast, each follower taking the slot named after it (f1 from
    // behind right to the right, f2 from behind left to the left, f3 from behind to the
    // far right, across f1's way), slots jumping: the robots cut across each other.
    let switch =
        |filter| config(3, (Shape::Square, 0.25), (Shape::Line, 0.25), filter, Assignment::AsNamed, 0.0);
    let off = closest_approach(&switch(FilterMode::Off)).0;
    let monitored = closest_approach(&switch(FilterMode::Monitor)).0;
    let on = closest_approach(&switch(FilterMode::On)).0;
    assert!(off < 2.0 * RADIUS, "without the filter: closest {off:.4} m");
    assert_eq!(monitored.to_bits(), off.to_bits(), "monitoring changes no command");
    assert!(on >= 2.0 * RADIUS - 1e-3, "with the filter: closest {on:.4} m");
}
