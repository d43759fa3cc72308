//! The plant's stepping rules and the tick assembly under arbitrary input, on virtual
//! time: whatever peers come and go, whatever commands, acknowledgements and clocks
//! arrive (stale, duplicated, from the future, u64::MAX), the conductor publishes tick
//! after tick in order, never waits longer than twice the lockstep timeout without a new
//! input, and the tick assembly stays bounded and never hands out a tick twice.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::time::{Duration, Instant};

use flotilla_core::pose::Velocity;
use flotilla_fleet::conductor::{Action, Conductor, ConductorConfig};
use flotilla_fleet::keys::Role;
use flotilla_fleet::tick::{ClockRules, ClockVerdict, TickAssembly};
use flotilla_proto::{ClockMode, ClockTick};
use proptest::prelude::*;

const TIMEOUT: Duration = Duration::from_millis(500);

#[derive(Debug, Clone)]
enum Input {
    Presence { peer: usize, joined: bool },
    Command { robot: usize, tick_offset: i8, huge: bool },
    Ack { recorder: usize, tick_offset: i8 },
    Pause(bool),
    Advance(u16),
}

const PEERS: [(Role, &str); 6] = [
    (Role::Leader, "leader"),
    (Role::Follower, "f1"),
    (Role::Follower, "f2"),
    (Role::Recorder, "r"),
    (Role::Recorder, "x"),
    (Role::Follower, "ghost"),
];

fn input() -> impl Strategy<Value = Input> {
    prop_oneof![
        (0..PEERS.len(), any::<bool>()).prop_map(|(peer, joined)| Input::Presence { peer, joined }),
        (0..4usize, -3..3i8, any::<bool>()).prop_map(|(robot, tick_offset, huge)| Input::Command {
            robot,
            tick_offset,
            huge
        }),
        (0..2usize, -2..2i8).prop_map(|(recorder, tick_offset)| Input::Ack { recorder, tick_offset }),
        any::<bool>().prop_map(Input::Pause),
        (0..1500u16).prop_map(Input::Advance),
    ]
}

fn config(mode: ClockMode) -> ConductorConfig {
    ConductorConfig {
        robots: vec!["leader".into(), "f1".into(), "f2".into()],
        mode,
        total_ticks: 0,
        period: Duration::from_millis(10),
        command_timeout: Duration::from_millis(50),
        command_window: 100,
        lockstep_timeout: TIMEOUT,
        recorder_lag: 3,
        expect_controllers: false,
        expect_recorders: 0,
        start_timeout: Duration::from_secs(1),
        start_paused: false,
    }
}

fn offset(tick: u64, by: i8) -> u64 {
    if by >= 0 {
        tick.saturating_add(u64::from(by.unsigned_abs()))
    } else {
        tick.saturating_sub(u64::from(by.unsigned_abs()))
    }
}

/// Polls until the conductor waits (or has run 50 ticks: with no controller live,
/// lockstep has nothing to wait for); checks every publish and step.
fn drain(c: &mut Conductor, now: Instant, published: &mut Vec<u64>, stepped: &mut Vec<u64>) -> Action {
    for _ in 0..100 {
        match c.poll(now) {
            Action::Publish(p) => {
                c.published(now);
                assert_eq!(p.tick, published.len() as u64, "ticks are published in order");
                assert_eq!(stepped.len(), published.len(), "a tick is stepped before the next is published");
                published.push(p.tick);
            }
            Action::Step(s) => {
                assert_eq!(Some(&s.tick), published.last(), "the step is of the tick last published");
                assert_eq!(s.commands.len(), 3);
                assert!(s.commands.iter().zip(&s.held).all(|(v, held)| !held || *v == Velocity::ZERO));
                stepped.push(s.tick);
            }
            other => return other,
        }
    }
    Action::Wait(None)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn lockstep_always_progresses(inputs in proptest::collection::vec(input(), 1..200)) {
        let t0 = Instant::now();
        let mut now = t0;
        let mut c = Conductor::new(config(ClockMode::Lockstep), t0);
        let (mut published, mut stepped) = (Vec::new(), Vec::new());
        for i in inputs {
            match i {
                Input::Presence { peer, joined } => { c.on_presence(PEERS[peer].0, PEERS[peer].1, joined); }
                Input::Command { robot, tick_offset, huge } => {
                    let tick = if huge { u64::MAX } else { offset(c.next_tick().saturating_sub(1), tick_offset) };
                    c.on_command(robot, tick, Velocity::new(1e300, f64::MAX), now);
                }
                Input::Ack { recorder, tick_offset } => {
                    c.on_ack(PEERS[3 + recorder].1, offset(c.next_tick().saturating_sub(1), tick_offset));
                }
                Input::Pause(p) => c.set_paused(p, now),
                Input::Advance(ms) => now += Duration::from_millis(u64::from(ms)),
            }
            let waiting = drain(&mut c, now, &mut published, &mut stepped);
            if let Action::Wait(Some(until)) = waiting {
                prop_assert!(until > now, "a wait ends in the future");
                prop_assert!(until <= now + 2 * TIMEOUT + Duration::from_millis(1), "a wait longer than twice the timeout");
            }
            let _ = c.take_events();
        }
        // Unpaused, with time moving on and no input at all, the clock goes on.
        c.set_paused(false, now);
        let before = published.len();
        for _ in 0..3 {
            now += 2 * TIMEOUT + Duration::from_millis(1);
            drain(&mut c, now, &mut published, &mut stepped);
        }
        prop_assert!(published.len() > before, "stalled at tick {}", c.next_tick());
    }

    #[test]
    fn the_tick_assembly_is_bounded_and_hands_out_each_tick_once(
        ticks in proptest::collection::vec((any::<u64>(), 0..4u8, any::<bool>()), 1..400),
    ) {
        let t0 = Instant::now();
        let rules = ClockRules { window: 50, ..ClockRules::default() };
        let mut a: TickAssembly<u32> = TickAssembly::new(rules, Some(0));
        let mut done: Vec<u64> = Vec::new();
        let mut genuine = 0u64;
        for (i, (raw, kind, finished)) in ticks.into_iter().enumerate() {
            let now = t0 + Duration::from_millis(i as u64);
            match kind {
                0 => {
                    // The genuine plant's next clock.
                    let c = clock(genuine, false);
                    a.witness(genuine);
                    genuine += 1;
                    let _ = a.on_clock(c, now);
                }
                1 => { let _ = a.on_clock(clock(raw, finished), now); }
                2 => { if let Some(n) = a.input(raw % 200, now) { *n += 1; } }
                _ => { if let Some(n) = a.input(raw, now) { *n += 1; } }
            }
            while let Some(c) = a.pending() {
                prop_assert!(done.last().is_none_or(|&d| c.tick > d), "tick {} after {:?}", c.tick, done.last());
                a.complete(c.tick);
                done.push(c.tick);
            }
            prop_assert!(a.held() <= 2 * 50, "held {}", a.held());
        }
        // A stray clock never ends the run.
        let finished = clock(genuine, true);
        prop_assert!(!matches!(a.on_clock(finished, t0), ClockVerdict::Accepted), "an unbounded run finished");
    }
}

fn clock(tick: u64, finished: bool) -> ClockTick {
    ClockTick {
        tick,
        sequence: tick,
        sim_time: Duration::ZERO,
        formation_epoch: 0,
        mode: ClockMode::Lockstep,
        paused: false,
        finished,
        total_ticks: 0,
        run: 0,
        leader_absent: false,
        controllers: 3,
    }
}
