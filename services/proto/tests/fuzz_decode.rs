//! Every decoder of the wire contract against arbitrary bytes, in a bounded, seeded run
//! (a few seconds in debug): random bytes, and mutations (bit flips, truncations, spliced
//! bytes, huge varints, non-finite doubles) of valid encodings of each message. Decoding
//! and the `TryFrom` checks must never panic; whatever converts must hold only finite
//! numbers. The same seed gives the same cases; a crash found is kept below as a named
//! regression.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::time::Duration;

use flotilla_core::ekf::Estimate;
use flotilla_core::formation::{Formation, RobotId};
use flotilla_core::pose::{Pose, Velocity};
use flotilla_core::sensor::Measurement;
use flotilla_core::sim::RobotState;
use flotilla_proto::{
    ClockMode, ClockTick, FollowerSettings, FormationSettings, ScenarioResults, Stamp, Stamped, Table1Entry,
    TrackingError, WireMessage, decode, encode, v1,
};
use flotilla_testkit::FuzzRng;

const NASTY_DOUBLES: [f64; 7] =
    [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -1e308, f64::MIN_POSITIVE, -0.0];

/// The shared byte mutations, mixed with two of protobuf's own: a field with a huge varint
/// value (or length), and a double field set to something nasty.
fn mutate(rng: &mut FuzzRng, valid: &[u8]) -> Vec<u8> {
    let mut b = valid.to_vec();
    for _ in 0..=rng.below(3) {
        match rng.below(6) {
            0 => {
                let field = u8::try_from(rng.below(15) + 1).unwrap();
                let wire = if rng.chance(2) { 0 } else { 2 };
                b.push((field << 3) | wire);
                b.extend([0xFF; 9]);
                b.push(0x01);
            }
            1 => {
                let field = u8::try_from(rng.below(15) + 1).unwrap();
                b.push((field << 3) | 1);
                b.extend(rng.pick(&NASTY_DOUBLES).to_le_bytes());
            }
            _ => flotilla_testkit::mutate_once(rng, &mut b),
        }
    }
    b
}

fn stamp() -> Stamp {
    Stamp::new(RobotId::new("f1"), 7, 3, Duration::from_millis(70))
}

/// One valid encoding of each message that matters on the wire.
fn samples() -> Vec<(&'static str, Vec<u8>)> {
    let pose = Pose::new(1.0, -2.0, 0.5);
    let state = RobotState { pose, velocity: Velocity::new(0.3, 0.1) };
    let clock = ClockTick {
        tick: 7,
        sequence: 7,
        sim_time: Duration::from_millis(70),
        formation_epoch: 1,
        mode: ClockMode::Lockstep,
        paused: false,
        finished: false,
        total_ticks: 100,
        run: 0,
        leader_absent: false,
        controllers: 4,
    };
    let spec = v1::FollowerSpec {
        robot_id: "f1".into(),
        leader_id: "leader".into(),
        distance: 0.2,
        bearing: 0.7,
        controller: 1,
        gains: Some(v1::TrackingGains { law: 1, kx: 0.1, ky: 0.28, ktheta: 0.1 }),
        reference: 1,
        limits: None,
    };
    let formation =
        v1::Formation { leader_id: "leader".into(), followers: vec![spec], transitions: Vec::new() };
    vec![
        (v1::RobotState::FULL_NAME, encode(&v1::RobotState::from(Stamped::new(stamp(), state)))),
        (
            v1::VelocityCommand::FULL_NAME,
            encode(&v1::VelocityCommand::from(Stamped::new(stamp(), state.velocity))),
        ),
        (v1::Clock::FULL_NAME, encode(&v1::Clock::from(clock))),
        (v1::Formation::FULL_NAME, encode(&formation)),
        (v1::FollowerSpec::FULL_NAME, encode(&formation.followers.first().cloned().unwrap_or_default())),
        (
            v1::FleetEvent::FULL_NAME,
            encode(&v1::FleetEvent::about(v1::FleetEventKind::RobotStopped, "f1", "", "command timeout")),
        ),
        (
            v1::RecorderAck::FULL_NAME,
            encode(&v1::RecorderAck { recorder_id: "r".into(), tick: 7, sequence: 1 }),
        ),
        (v1::Velocity2D::FULL_NAME, encode(&v1::Velocity2D { v: 0.3, omega: 0.1 })),
    ]
}

fn finite_pose(p: &Pose) -> bool {
    p.x.is_finite() && p.y.is_finite() && p.theta.is_finite()
}

/// Decodes `bytes` as the message named `name` and converts it; panics only on a broken
/// invariant (a non-finite value let through).
fn exercise(name: &str, bytes: &[u8]) {
    match name {
        "flotilla.v1.RobotState" => {
            if let Ok(s) = decode::<v1::RobotState>(bytes).map(Stamped::<RobotState>::try_from)
                && let Ok(s) = s
            {
                assert!(finite_pose(&s.value.pose) && s.value.velocity.is_finite(), "{s:?}");
            }
        }
        "flotilla.v1.VelocityCommand" => {
            if let Ok(Ok(s)) = decode::<v1::VelocityCommand>(bytes).map(Stamped::<Velocity>::try_from) {
                assert!(s.value.is_finite(), "{s:?}");
            }
        }
        "flotilla.v1.Clock" => {
            let _ = decode::<v1::Clock>(bytes).map(ClockTick::try_from);
        }
        "flotilla.v1.Formation" => {
            if let Ok(m) = decode::<v1::Formation>(bytes) {
                let _ = FormationSettings::try_from(m.clone());
                let _ = Formation::try_from(m);
            }
        }
        "flotilla.v1.FollowerSpec" => {
            if let Ok(Ok(f)) = decode::<v1::FollowerSpec>(bytes).map(FollowerSettings::try_from) {
                assert!(f.slot.distance.is_finite() && f.slot.bearing.is_finite(), "{f:?}");
            }
        }
        "flotilla.v1.FleetEvent" => {
            if let Ok(e) = decode::<v1::FleetEvent>(bytes) {
                let _ = e.describe();
                let _ = e.is_warning();
            }
        }
        "flotilla.v1.RecorderAck" => {
            let _ = decode::<v1::RecorderAck>(bytes);
        }
        "flotilla.v1.Velocity2D" => {
            if let Ok(Ok(v)) = decode::<v1::Velocity2D>(bytes).map(Velocity::try_from) {
                assert!(v.is_finite());
            }
        }
        _ => unreachable!("{name}"),
    }
    // The other decoders take the same bytes too.
    let _ = decode::<v1::Measurement>(bytes).map(Stamped::<Measurement>::try_from);
    let _ = decode::<v1::Estimate>(bytes).map(Stamped::<Estimate>::try_from);
    let _ = decode::<v1::TrackingErrorSample>(bytes).map(Stamped::<TrackingError>::try_from);
    let _ = decode::<v1::Table1Row>(bytes).map(Table1Entry::try_from);
    let _ = decode::<v1::ScenarioSummary>(bytes).map(ScenarioResults::try_from);
}

#[test]
fn every_decoder_survives_arbitrary_bytes() {
    let mut rng = FuzzRng::new(2010);
    let samples = samples();
    for (name, valid) in &samples {
        exercise(name, valid);
        for _ in 0..5000 {
            let bytes = if rng.below(4) == 0 { rng.bytes(64) } else { mutate(&mut rng, valid) };
            exercise(name, &bytes);
        }
    }
}

#[test]
fn non_finite_or_huge_wire_numbers_are_refused_or_kept_finite() {
    // A command of NaN, ±inf is refused by the conversion; 1e300 is finite (the plant's
    // actuator limits saturate it).
    for v in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let m = v1::VelocityCommand::from(Stamped::new(stamp(), Velocity::new(0.1, 0.0)));
        let mut m = m;
        m.command = Some(v1::Velocity2D { v, omega: 0.0 });
        assert!(Stamped::<Velocity>::try_from(m).is_err(), "{v}");
    }
    // A clock of tick u64::MAX decodes (the tick guard, not the decoder, refuses it).
    let clock = v1::Clock {
        tick: u64::MAX,
        total_ticks: u64::MAX,
        mode: 1,
        sim_time: Some(prost_types::Duration { seconds: i64::MAX, nanos: 999_999_999 }),
        ..v1::Clock::default()
    };
    let c = ClockTick::try_from(decode::<v1::Clock>(&encode(&clock)).unwrap()).unwrap();
    assert_eq!(c.tick, u64::MAX);
}
