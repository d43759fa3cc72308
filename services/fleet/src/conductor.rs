//! The conductor: when the simulator steps, with which commands, and which robots it
//! holds still. A state machine that does no I/O and is given the time, in the manner of
//! `quinn-proto`: presence changes, commands and recorder acknowledgements go in;
//! [`Conductor::poll`] says what to do now (publish a tick, step, wait until when, give
//! up on the start), and [`Conductor::take_events`] what to tell the fleet. The plant's
//! async loop only moves bytes between Zenoh and this.
//!
//! **Start.** Before tick 0 the conductor waits until every peer it is told to expect is
//! live (every controller of the scenario, and a number of recorders), at most
//! `start_timeout`; then the start fails, naming who is missing.
//!
//! **Lockstep.** After tick `k` is published, the step waits for a command for `k` from
//! every controller live at publication, then for an acknowledgement of `k - recorder_lag`
//! (of `k` itself at the run's last tick) from every recorder live then: a recorder may
//! trail the fleet by a few ticks, so writing the file overlaps the next ticks instead of
//! adding to each, and the finishing clock still waits until every tick is on file. A
//! controller silent for `lockstep_timeout` has its robot held still, with an event naming
//! it and the tick, and is not waited for again until it answers (any tick); it is then
//! waited for from the next tick. A recorder that does not acknowledge within
//! `lockstep_timeout` of the commands being settled is likewise passed over. So nothing on the network can stall the fleet for longer than twice the timeout.
//!
//! **Real time.** Ticks are published on a fixed period; each step applies every robot's
//! latest command (zero-order hold). A command for a tick not yet published is refused
//! (a far-future tick cannot shadow the genuine commands after it); a command older than
//! the one held, or more than `command_window` ticks old, is stale; a held command older
//! than `command_timeout` stops its robot.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::{Duration, Instant};

use flotilla_core::pose::Velocity;
use flotilla_proto::{ClockMode, v1};

use crate::keys::Role;

/// How the conductor runs.
#[derive(Debug, Clone)]
pub struct ConductorConfig {
    /// Robot ids in fleet order; the first is the fleet leader.
    pub robots: Vec<String>,
    /// Lockstep or real time.
    pub mode: ClockMode,
    /// Ticks in the run; 0: unbounded (real time only).
    pub total_ticks: u64,
    /// Real time: the step period.
    pub period: Duration,
    /// Real time: a held command older than this stops its robot.
    pub command_timeout: Duration,
    /// Real time: commands more than this many ticks older than the last published tick
    /// are stale.
    pub command_window: u64,
    /// Lockstep: how long a live controller (or recorder) may take to answer a tick.
    pub lockstep_timeout: Duration,
    /// Lockstep: how many ticks a recorder's acknowledgements may trail the tick stepped
    /// (0: each tick waits for its own); the run's last tick waits for its own.
    pub recorder_lag: u64,
    /// Wait for every controller of the scenario before tick 0.
    pub expect_controllers: bool,
    /// Wait for this many recorders before tick 0.
    pub expect_recorders: usize,
    /// Give up the start after this long.
    pub start_timeout: Duration,
    /// Start paused.
    pub start_paused: bool,
}

/// The most live peers tracked besides the fleet's own controllers (recorders, analysis,
/// operators, strays); tokens beyond are ignored (and logged by the caller).
pub const MAX_OTHER_PEERS: usize = 256;

/// What the plant's loop must do now.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Publish tick `tick`: every state, the due measurements, then this clock.
    Publish(TickPlan),
    /// Integrate one step: `commands[i]` for robot `i`, robots with `held[i]` still.
    Step(StepPlan),
    /// Nothing to do before `until` (`None`: until an input arrives).
    Wait(Option<Instant>),
    /// The start timed out: these peers never came alive.
    StartFailed(Vec<String>),
    /// The run's last tick is published.
    Finished,
}

/// The clock of a tick about to be published.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickPlan {
    /// The tick.
    pub tick: u64,
    /// The fleet leader's controller is not waited for at this tick.
    pub leader_absent: bool,
    /// How many controllers are waited for.
    pub controllers: u32,
    /// The run's last tick.
    pub finished: bool,
}

/// One step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepPlan {
    /// The tick stepped from.
    pub tick: u64,
    /// Each robot's command.
    pub commands: Vec<Velocity>,
    /// Robots held still.
    pub held: Vec<bool>,
    /// Real time: publication → application delay of each command applied.
    pub delays: Vec<Duration>,
}

/// What became of a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandVerdict {
    /// Taken; with the publication → arrival latency when the tick's publication is known.
    Accepted(Option<Duration>),
    /// A second command for a tick already answered: the first stands.
    Duplicate,
    /// For a tick already past (or older than the command held).
    Stale,
    /// For a tick not yet published.
    Future,
}

#[derive(Debug, Clone)]
enum Phase {
    Starting {
        deadline: Instant,
    },
    Publish,
    /// The loop is putting this tick on the wire; [`Conductor::published`] ends it.
    Publishing(TickPlan),
    Collect(Collect),
    Finished,
}

#[derive(Debug, Clone)]
struct Collect {
    tick: u64,
    published: Instant,
    expected: BTreeSet<usize>,
    got: BTreeMap<usize, Velocity>,
    /// When every expected controller had answered or timed out.
    settled: Option<Instant>,
    /// Recorders waited for (live, and not silent, at publication).
    recorders: BTreeSet<String>,
}

/// `at + d`, or a year after `at` when that overflows: a huge timeout means "very late",
/// never "already".
fn later(at: Instant, d: Duration) -> Instant {
    at.checked_add(d).or_else(|| at.checked_add(Duration::from_secs(365 * 86_400))).unwrap_or(at)
}

/// The plant's stepping rules.
#[derive(Debug)]
pub struct Conductor {
    config: ConductorConfig,
    phase: Phase,
    paused: bool,
    /// The next tick to publish.
    next_tick: u64,
    live: BTreeSet<(Role, String)>,
    /// Controllers (robot indices) and recorders that timed out and are not waited for.
    silent_controllers: BTreeSet<usize>,
    silent_recorders: BTreeSet<String>,
    /// The newest tick each live recorder has acknowledged.
    acked: BTreeMap<String, u64>,
    /// Real time: each robot's latest command, its tick and arrival.
    latest: Vec<Option<(u64, Velocity, Instant)>>,
    /// Real time: robots that have had a command (before that they stand, not stopped).
    ever_commanded: Vec<bool>,
    next_deadline: Option<Instant>,
    published_at: VecDeque<(u64, Instant)>,
    /// Robots held still, and why.
    stopped: BTreeMap<usize, String>,
    events: Vec<v1::FleetEvent>,
}

impl Conductor {
    /// A conductor starting at `now`.
    #[must_use]
    pub fn new(config: ConductorConfig, now: Instant) -> Self {
        let n = config.robots.len();
        let deadline = later(now, config.start_timeout);
        Self {
            paused: config.start_paused,
            phase: Phase::Starting { deadline },
            next_tick: 0,
            live: BTreeSet::new(),
            silent_controllers: BTreeSet::new(),
            silent_recorders: BTreeSet::new(),
            acked: BTreeMap::new(),
            latest: vec![None; n],
            ever_commanded: vec![false; n],
            next_deadline: None,
            published_at: VecDeque::new(),
            stopped: BTreeMap::new(),
            events: Vec::new(),
            config,
        }
    }

    fn event(&mut self, kind: v1::FleetEventKind, subject: &str, role: &str, detail: impl Into<String>) {
        self.events.push(v1::FleetEvent::about(kind, subject, role, detail));
    }

    /// When `tick` was put on the wire, if recently (the newest is looked at first: it is
    /// the one answered).
    fn published_at(&self, tick: u64) -> Option<Instant> {
        self.published_at.iter().rev().find(|(t, _)| *t == tick).map(|(_, at)| *at)
    }

    /// Events since the last call, oldest first (the caller stamps and publishes them).
    pub fn take_events(&mut self) -> Vec<v1::FleetEvent> {
        std::mem::take(&mut self.events)
    }

    /// The robot index a controller's liveliness names, if it is one of this fleet's.
    fn controller_of(&self, role: Role, id: &str) -> Option<usize> {
        match role {
            Role::Leader => (self.config.robots.first().map(String::as_str) == Some(id)).then_some(0),
            Role::Follower => self.config.robots.iter().skip(1).position(|r| r == id).map(|i| i + 1),
            _ => None,
        }
    }

    fn live_controllers(&self) -> BTreeSet<usize> {
        self.live.iter().filter_map(|(role, id)| self.controller_of(*role, id)).collect()
    }

    fn live_recorders(&self) -> BTreeSet<String> {
        self.live.iter().filter(|(r, _)| *r == Role::Recorder).map(|(_, id)| id.clone()).collect()
    }

    /// A peer's liveliness token appeared (`joined`) or went. Returns false when the
    /// token was ignored (too many peers).
    pub fn on_presence(&mut self, role: Role, id: &str, joined: bool) -> bool {
        let key = (role, id.to_owned());
        if joined {
            let others = self.live.iter().filter(|(r, i)| self.controller_of(*r, i).is_none()).count();
            if self.controller_of(role, id).is_none()
                && others >= MAX_OTHER_PEERS
                && !self.live.contains(&key)
            {
                return false;
            }
            if self.live.insert(key) {
                self.event(v1::FleetEventKind::PeerJoined, id, role.as_str(), "");
            }
        } else if self.live.remove(&key) {
            self.event(v1::FleetEventKind::PeerLeft, id, role.as_str(), "liveliness token gone");
            if let Some(i) = self.controller_of(role, id) {
                self.silent_controllers.remove(&i);
                if let Phase::Collect(c) = &mut self.phase {
                    c.expected.remove(&i);
                }
            }
            if role == Role::Recorder {
                self.silent_recorders.remove(id);
                self.acked.remove(id);
                if let Phase::Collect(c) = &mut self.phase {
                    c.recorders.remove(id);
                }
            }
        }
        true
    }

    /// Pauses or resumes the clock (from the next tick on).
    pub fn set_paused(&mut self, paused: bool, now: Instant) {
        if self.paused == paused {
            return;
        }
        self.paused = paused;
        let kind = if paused { v1::FleetEventKind::ClockPaused } else { v1::FleetEventKind::ClockResumed };
        self.event(kind, "", "", "");
        if !paused {
            // Real time restarts its period from now, not from before the pause.
            self.next_deadline = self.next_deadline.map(|_| now);
        }
    }

    /// Lockstep or real time.
    #[must_use]
    pub fn mode(&self) -> ClockMode {
        self.config.mode
    }

    /// Whether the clock is paused.
    #[must_use]
    pub fn paused(&self) -> bool {
        self.paused
    }

    /// The next tick to be published.
    #[must_use]
    pub fn next_tick(&self) -> u64 {
        self.next_tick
    }

    /// Peers whose liveliness tokens are present, sorted.
    #[must_use]
    pub fn live(&self) -> &BTreeSet<(Role, String)> {
        &self.live
    }

    /// Robots held still, and why, by robot index.
    #[must_use]
    pub fn stopped(&self) -> &BTreeMap<usize, String> {
        &self.stopped
    }

    /// Whether the run is over.
    #[must_use]
    pub fn finished(&self) -> bool {
        matches!(self.phase, Phase::Finished)
    }

    /// A command for robot `robot` (an index into the fleet's robots) for `tick`.
    pub fn on_command(&mut self, robot: usize, tick: u64, v: Velocity, now: Instant) -> CommandVerdict {
        if robot >= self.config.robots.len() {
            return CommandVerdict::Stale;
        }
        let published = self.next_tick.checked_sub(1);
        let Some(last) = published else { return CommandVerdict::Future };
        if tick > last {
            return CommandVerdict::Future;
        }
        match self.config.mode {
            ClockMode::Lockstep => {
                let Phase::Collect(c) = &mut self.phase else { return CommandVerdict::Stale };
                if tick == c.tick && self.silent_controllers.remove(&robot) {
                    // It answers the tick being collected: it keeps up again, and is waited
                    // for from the next tick. (A late answer to an older tick does not count,
                    // or a slow or forging peer would cost a timeout every other tick.)
                    let id = self.config.robots[robot].clone();
                    let role = if robot == 0 { Role::Leader } else { Role::Follower };
                    let detail = format!("answered tick {tick}");
                    self.event(v1::FleetEventKind::PeerAnswering, &id, role.as_str(), detail);
                    return CommandVerdict::Stale;
                }
                if tick != c.tick || !c.expected.contains(&robot) {
                    return CommandVerdict::Stale;
                }
                if c.got.contains_key(&robot) {
                    return CommandVerdict::Duplicate;
                }
                c.got.insert(robot, v);
                // Latencies are a real-time figure (in lockstep they time the controllers).
                CommandVerdict::Accepted(None)
            }
            ClockMode::RealTime => {
                if tick.saturating_add(self.config.command_window) < last {
                    return CommandVerdict::Stale;
                }
                match self.latest[robot] {
                    Some((t, _, _)) if t == tick => CommandVerdict::Duplicate,
                    Some((t, _, _)) if t > tick => CommandVerdict::Stale,
                    _ => {
                        self.latest[robot] = Some((tick, v, now));
                        CommandVerdict::Accepted(
                            self.published_at(tick).map(|at| now.saturating_duration_since(at)),
                        )
                    }
                }
            }
        }
    }

    /// Recorder `id` holds every sample of `tick` (lockstep). Only a live recorder's
    /// acknowledgement of a published tick counts: one of a tick to come, or from a name
    /// with no token, is ignored (and cannot grow what is kept).
    pub fn on_ack(&mut self, id: &str, tick: u64) {
        if tick >= self.next_tick || !self.live.contains(&(Role::Recorder, id.to_owned())) {
            return;
        }
        let newest = self.acked.entry(id.to_owned()).or_insert(tick);
        *newest = (*newest).max(tick);
        let Phase::Collect(c) = &self.phase else { return };
        if tick.saturating_add(self.config.recorder_lag) >= c.tick && self.silent_recorders.remove(id) {
            // It keeps up again (it acknowledged a tick within the lag of the one being
            // collected): waited for from the next tick.
            let detail = format!("acknowledged tick {tick}");
            self.event(v1::FleetEventKind::PeerAnswering, id, Role::Recorder.as_str(), detail);
        }
    }

    /// The tick every waited-for recorder must have acknowledged before tick `tick` steps:
    /// `tick - recorder_lag`, or `tick` itself at the run's last tick; `None` when none yet.
    fn ack_needed(&self, tick: u64) -> Option<u64> {
        let last = self.config.total_ticks > 0 && tick.saturating_add(1) >= self.config.total_ticks;
        if last { Some(tick) } else { tick.checked_sub(self.config.recorder_lag) }
    }

    /// The loop has put the tick of the last [`Action::Publish`] on the wire (its clock
    /// last) at `now`: the lockstep timeout and the real-time delays count from here, not
    /// from before a put that blocked.
    pub fn published(&mut self, now: Instant) {
        let Phase::Publishing(plan) = self.phase else { return };
        self.published_at.push_back((plan.tick, now));
        while self.published_at.len() > 1024 {
            self.published_at.pop_front();
        }
        if plan.finished {
            self.phase = Phase::Finished;
            return;
        }
        let expected: BTreeSet<usize> =
            self.live_controllers().difference(&self.silent_controllers).copied().collect();
        let recorders: BTreeSet<String> =
            self.live_recorders().difference(&self.silent_recorders).cloned().collect();
        self.phase = Phase::Collect(Collect {
            tick: plan.tick,
            published: now,
            expected,
            got: BTreeMap::new(),
            settled: None,
            recorders,
        });
    }

    /// What to do at `now`. After an [`Action::Publish`] the loop puts the tick on the wire
    /// and calls [`Conductor::published`]; until then `poll` waits.
    pub fn poll(&mut self, now: Instant) -> Action {
        loop {
            match &self.phase {
                Phase::Finished => return Action::Finished,
                Phase::Starting { deadline } => {
                    let missing = self.missing_at_start();
                    if missing.is_empty() {
                        self.phase = Phase::Publish;
                        continue;
                    }
                    if now >= *deadline {
                        return Action::StartFailed(missing);
                    }
                    return Action::Wait(Some(*deadline));
                }
                Phase::Publish => {
                    if self.paused {
                        return Action::Wait(None);
                    }
                    if self.config.mode == ClockMode::RealTime {
                        let due = *self.next_deadline.get_or_insert(now);
                        if now < due {
                            return Action::Wait(Some(due));
                        }
                    }
                    let plan = self.plan();
                    // Commands for this tick are answers from now on.
                    self.next_tick = plan.tick.saturating_add(1);
                    self.phase = Phase::Publishing(plan);
                    return Action::Publish(plan);
                }
                Phase::Publishing(_) => return Action::Wait(None),
                Phase::Collect(_) => {
                    return match self.config.mode {
                        ClockMode::Lockstep => self.poll_lockstep(now),
                        ClockMode::RealTime => self.poll_real_time(now),
                    };
                }
            }
        }
    }

    fn missing_at_start(&self) -> Vec<String> {
        let mut missing = Vec::new();
        if self.config.expect_controllers {
            let live = self.live_controllers();
            missing.extend((0..self.config.robots.len()).filter(|i| !live.contains(i)).map(|i| {
                format!("{}/{}", if i == 0 { "leader" } else { "follower" }, self.config.robots[i])
            }));
        }
        let recorders = self.live_recorders().len();
        if recorders < self.config.expect_recorders {
            let n = self.config.expect_recorders - recorders;
            missing.push(format!("{n} recorder{}", if n == 1 { "" } else { "s" }));
        }
        missing
    }

    fn plan(&self) -> TickPlan {
        let expected: BTreeSet<usize> =
            self.live_controllers().difference(&self.silent_controllers).copied().collect();
        let total = self.config.total_ticks;
        TickPlan {
            tick: self.next_tick,
            leader_absent: !expected.contains(&0),
            controllers: u32::try_from(expected.len()).unwrap_or(u32::MAX),
            finished: total > 0 && self.next_tick >= total,
        }
    }

    fn poll_lockstep(&mut self, now: Instant) -> Action {
        let timeout = self.config.lockstep_timeout;
        let Phase::Collect(c) = &mut self.phase else { return Action::Wait(None) };
        if c.settled.is_none() {
            let missing: Vec<usize> = c.expected.iter().filter(|i| !c.got.contains_key(i)).copied().collect();
            if missing.is_empty() {
                c.settled = Some(now);
            } else {
                let due = later(c.published, timeout);
                if now < due {
                    return Action::Wait(Some(due));
                }
                c.settled = Some(now);
                let tick = c.tick;
                for i in &missing {
                    c.expected.remove(i);
                }
                for i in missing {
                    self.silent_controllers.insert(i);
                    let id = self.config.robots[i].clone();
                    let role = if i == 0 { Role::Leader } else { Role::Follower };
                    let ms = timeout.as_millis();
                    self.event(
                        v1::FleetEventKind::PeerSilent,
                        &id,
                        role.as_str(),
                        format!("no command for tick {tick} within {ms} ms: not waited for until it answers"),
                    );
                }
                return self.poll_lockstep(now);
            }
        }
        let (tick, published, settled) = (c.tick, c.published, c.settled.unwrap_or(now));
        let needed = self.ack_needed(tick);
        let Phase::Collect(c) = &self.phase else { return Action::Wait(None) };
        let unacked: Vec<String> = match needed {
            Some(needed) => c
                .recorders
                .iter()
                .filter(|r| self.acked.get(*r).is_none_or(|a| *a < needed))
                .cloned()
                .collect(),
            None => Vec::new(),
        };
        if let (false, Some(needed)) = (unacked.is_empty(), needed) {
            // A recorder waits up to its own timeout for a controller that died mid-tick,
            // from the tick's first sample: give it a whole timeout after the controllers'
            // own, counted from publication at the earliest.
            let due = later(settled.max(later(published, timeout)), timeout);
            if now < due {
                return Action::Wait(Some(due));
            }
            for id in unacked {
                self.silent_recorders.insert(id.clone());
                let ms = timeout.as_millis();
                self.event(
                    v1::FleetEventKind::PeerSilent,
                    &id,
                    Role::Recorder.as_str(),
                    if needed == tick {
                        format!("no acknowledgement of tick {tick} within {ms} ms: not waited for until it acknowledges")
                    } else {
                        format!(
                            "no acknowledgement of tick {needed} while tick {tick} waited {ms} ms: not waited for \
                             until it acknowledges"
                        )
                    },
                );
            }
        }
        let Phase::Collect(c) = std::mem::replace(&mut self.phase, Phase::Publish) else {
            return Action::Wait(None);
        };
        let n = self.config.robots.len();
        let mut commands = vec![Velocity::ZERO; n];
        let mut held = vec![false; n];
        let mut stopped = BTreeMap::new();
        for i in 0..n {
            match c.got.get(&i) {
                Some(v) if c.expected.contains(&i) => commands[i] = *v,
                _ => {
                    held[i] = true;
                    let reason = if self.silent_controllers.contains(&i) {
                        format!("controller silent (no command within {} ms)", timeout.as_millis())
                    } else {
                        "controller not alive".to_owned()
                    };
                    stopped.insert(i, reason);
                }
            }
        }
        self.set_stopped(stopped);
        Action::Step(StepPlan { tick: c.tick, commands, held, delays: Vec::new() })
    }

    fn poll_real_time(&mut self, now: Instant) -> Action {
        let period = self.config.period;
        let due = self.next_deadline.map_or(now, |d| d.checked_add(period).unwrap_or(d));
        if now < due {
            return Action::Wait(Some(due));
        }
        // A loop that fell far behind (a stalled machine) restarts its period rather than
        // bursting through the missed steps.
        let behind = now.saturating_duration_since(due);
        self.next_deadline = Some(if behind > period.saturating_mul(10) { now } else { due });
        let Phase::Collect(c) = std::mem::replace(&mut self.phase, Phase::Publish) else {
            return Action::Wait(None);
        };
        let live = self.live_controllers();
        let n = self.config.robots.len();
        let mut commands = vec![Velocity::ZERO; n];
        let mut held = vec![false; n];
        let mut delays = Vec::new();
        let mut stopped = BTreeMap::new();
        for i in 0..n {
            match self.latest[i] {
                Some((tick, v, at))
                    if live.contains(&i)
                        && now.saturating_duration_since(at) <= self.config.command_timeout =>
                {
                    commands[i] = v;
                    self.ever_commanded[i] = true;
                    if let Some(published) = self.published_at(tick) {
                        delays.push(now.saturating_duration_since(published));
                    }
                }
                _ if !self.ever_commanded[i] => {}
                Some((_, _, at)) if live.contains(&i) => {
                    held[i] = true;
                    let age = now.saturating_duration_since(at).as_millis();
                    stopped.insert(i, format!("command timeout (last command {age} ms old)"));
                }
                _ => {
                    held[i] = true;
                    stopped.insert(i, "controller not alive".to_owned());
                }
            }
        }
        self.set_stopped(stopped);
        Action::Step(StepPlan { tick: c.tick, commands, held, delays })
    }

    /// Records which robots are held still (with why), as events when that changes.
    fn set_stopped(&mut self, stopped: BTreeMap<usize, String>) {
        let before = std::mem::take(&mut self.stopped);
        for (i, reason) in &stopped {
            if !before.contains_key(i) {
                let id = self.config.robots[*i].clone();
                self.event(v1::FleetEventKind::RobotStopped, &id, "", reason.clone());
            }
        }
        for i in before.keys().filter(|i| !stopped.contains_key(*i)) {
            let id = self.config.robots[*i].clone();
            self.event(v1::FleetEventKind::RobotResumed, &id, "", "");
        }
        self.stopped = stopped;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    fn config(mode: ClockMode) -> ConductorConfig {
        ConductorConfig {
            robots: vec!["leader".into(), "f1".into(), "f2".into()],
            mode,
            total_ticks: 100,
            period: 10 * MS,
            command_timeout: 50 * MS,
            command_window: 100,
            lockstep_timeout: 1000 * MS,
            recorder_lag: 0,
            expect_controllers: true,
            expect_recorders: 0,
            start_timeout: 5000 * MS,
            start_paused: false,
        }
    }

    fn kinds(c: &mut Conductor) -> Vec<String> {
        c.take_events().iter().map(v1::FleetEvent::describe).collect()
    }

    fn started(mode: ClockMode, t0: Instant) -> Conductor {
        started_with(config(mode), t0)
    }

    /// A conductor of `cfg` with its three controllers live, their events taken.
    fn started_with(cfg: ConductorConfig, t0: Instant) -> Conductor {
        let mut c = Conductor::new(cfg, t0);
        c.on_presence(Role::Leader, "leader", true);
        c.on_presence(Role::Follower, "f1", true);
        c.on_presence(Role::Follower, "f2", true);
        c.take_events();
        c
    }

    fn publish(c: &mut Conductor, now: Instant) -> TickPlan {
        match c.poll(now) {
            Action::Publish(p) => {
                assert_eq!(c.poll(now), Action::Wait(None), "nothing until it is on the wire");
                c.published(now);
                p
            }
            other => panic!("expected a publish, got {other:?}"),
        }
    }

    fn answer_all(c: &mut Conductor, tick: u64, now: Instant) {
        for i in 0..3 {
            assert_eq!(c.on_command(i, tick, Velocity::new(0.1, 0.0), now), CommandVerdict::Accepted(None));
        }
    }

    #[test]
    fn the_start_waits_for_every_expected_peer_and_names_who_is_missing() {
        let t0 = Instant::now();
        let mut cfg = config(ClockMode::Lockstep);
        cfg.expect_recorders = 1;
        let mut c = Conductor::new(cfg, t0);
        c.on_presence(Role::Leader, "leader", true);
        c.on_presence(Role::Follower, "f1", true);
        assert_eq!(c.poll(t0), Action::Wait(Some(t0 + 5000 * MS)));
        assert_eq!(
            c.poll(t0 + 5000 * MS),
            Action::StartFailed(vec!["follower/f2".into(), "1 recorder".into()])
        );
        c.on_presence(Role::Follower, "f2", true);
        c.on_presence(Role::Recorder, "r", true);
        assert_eq!(publish(&mut c, t0 + 5001 * MS).tick, 0);
    }

    #[test]
    fn lockstep_steps_once_every_controller_answered() {
        let t0 = Instant::now();
        let mut c = started(ClockMode::Lockstep, t0);
        let p = publish(&mut c, t0);
        assert_eq!((p.tick, p.controllers, p.leader_absent), (0, 3, false));
        assert_eq!(c.poll(t0), Action::Wait(Some(t0 + 1000 * MS)));
        assert_eq!(c.on_command(1, 1, Velocity::ZERO, t0), CommandVerdict::Future);
        answer_all(&mut c, 0, t0);
        assert_eq!(c.on_command(1, 0, Velocity::ZERO, t0), CommandVerdict::Duplicate);
        let Action::Step(s) = c.poll(t0) else { panic!() };
        assert_eq!(s.held, vec![false; 3]);
        assert_eq!(s.commands[1], Velocity::new(0.1, 0.0));
        assert_eq!(publish(&mut c, t0).tick, 1);
        assert_eq!(c.on_command(1, 0, Velocity::ZERO, t0), CommandVerdict::Stale);
    }

    #[test]
    fn a_silent_controller_is_held_after_the_timeout_and_rejoins_when_it_answers() {
        let t0 = Instant::now();
        let mut c = started(ClockMode::Lockstep, t0);
        publish(&mut c, t0);
        c.on_command(0, 0, Velocity::ZERO, t0);
        c.on_command(1, 0, Velocity::ZERO, t0);
        assert_eq!(c.poll(t0 + 999 * MS), Action::Wait(Some(t0 + 1000 * MS)));
        let Action::Step(s) = c.poll(t0 + 1000 * MS) else { panic!() };
        assert_eq!(s.held, vec![false, false, true]);
        assert_eq!(
            kinds(&mut c),
            vec![
                "peer-silent follower/f2: no command for tick 0 within 1000 ms: not waited for until it answers",
                "robot-stopped f2: controller silent (no command within 1000 ms)",
            ]
        );
        // Not waited for: the next tick goes at once.
        let p = publish(&mut c, t0 + 1001 * MS);
        assert_eq!(p.controllers, 2);
        c.on_command(0, 1, Velocity::ZERO, t0 + 1001 * MS);
        c.on_command(1, 1, Velocity::ZERO, t0 + 1001 * MS);
        // A late answer to tick 0 does not bring it back (a slow or forging peer would
        // cost a timeout every other tick); an answer to the tick being collected does,
        // from the next tick.
        assert_eq!(c.on_command(2, 0, Velocity::ZERO, t0 + 1002 * MS), CommandVerdict::Stale);
        assert_eq!(c.on_command(2, 1, Velocity::ZERO, t0 + 1002 * MS), CommandVerdict::Stale);
        assert!(matches!(c.poll(t0 + 1002 * MS), Action::Step(_)));
        assert_eq!(publish(&mut c, t0 + 1003 * MS).controllers, 3);
        answer_all(&mut c, 2, t0 + 1003 * MS);
        let Action::Step(s) = c.poll(t0 + 1003 * MS) else { panic!() };
        assert_eq!(s.held, vec![false; 3]);
        assert_eq!(kinds(&mut c), vec!["peer-answering follower/f2: answered tick 1", "robot-resumed f2"]);
    }

    #[test]
    fn a_stray_recorder_token_cannot_stall_lockstep() {
        let t0 = Instant::now();
        let mut c = started(ClockMode::Lockstep, t0);
        c.on_presence(Role::Recorder, "x", true);
        publish(&mut c, t0);
        answer_all(&mut c, 0, t0);
        // A recorder gets a whole timeout after the controllers' (from publication at the
        // earliest): it may itself be waiting for a controller that died mid-tick.
        assert_eq!(c.poll(t0 + 10 * MS), Action::Wait(Some(t0 + 2000 * MS)));
        assert!(matches!(c.poll(t0 + 2000 * MS), Action::Step(_)));
        let t1 = t0 + 2000 * MS;
        publish(&mut c, t1);
        answer_all(&mut c, 1, t1);
        assert!(matches!(c.poll(t1), Action::Step(_)), "the silent recorder is not waited for");
        // An acknowledgement of an old tick does not re-arm it; one of the tick being
        // collected does, from the next tick.
        publish(&mut c, t1);
        c.on_ack("x", 0);
        answer_all(&mut c, 2, t1);
        c.on_ack("x", 2);
        assert!(matches!(c.poll(t1), Action::Step(_)));
        publish(&mut c, t1);
        answer_all(&mut c, 3, t1);
        assert!(matches!(c.poll(t1), Action::Wait(_)), "waited for again");
        c.on_ack("x", 3);
        assert!(matches!(c.poll(t1), Action::Step(_)));
    }

    #[test]
    fn a_recorder_may_trail_by_the_lag_and_the_last_tick_waits_for_everything() {
        let t0 = Instant::now();
        let mut cfg = config(ClockMode::Lockstep);
        cfg.recorder_lag = 2;
        cfg.total_ticks = 6;
        let mut c = started_with(cfg, t0);
        c.on_presence(Role::Recorder, "r", true);
        // Ticks 0 and 1 need no acknowledgement yet; tick 2 needs tick 0's.
        for tick in 0..2 {
            publish(&mut c, t0);
            answer_all(&mut c, tick, t0);
            assert!(matches!(c.poll(t0), Action::Step(_)), "tick {tick}");
        }
        publish(&mut c, t0);
        answer_all(&mut c, 2, t0);
        assert!(matches!(c.poll(t0), Action::Wait(Some(_))), "tick 2 waits for tick 0 on file");
        // An acknowledgement of a tick not yet published, or from a name with no token,
        // counts for nothing.
        c.on_ack("r", 9);
        c.on_ack("stranger", 0);
        assert!(matches!(c.poll(t0), Action::Wait(Some(_))));
        c.on_ack("r", 0);
        assert!(matches!(c.poll(t0), Action::Step(_)));
        // The newest acknowledgement stands for those before it.
        c.on_ack("r", 2);
        for tick in 3..5 {
            publish(&mut c, t0);
            answer_all(&mut c, tick, t0);
            assert!(matches!(c.poll(t0), Action::Step(_)), "tick {tick}");
        }
        // Tick 5 is the run's last: it waits for its own acknowledgement.
        publish(&mut c, t0);
        answer_all(&mut c, 5, t0);
        c.on_ack("r", 4);
        assert!(matches!(c.poll(t0), Action::Wait(Some(_))), "the last tick waits for itself");
        c.on_ack("r", 5);
        assert!(matches!(c.poll(t0), Action::Step(_)));
        assert!(publish(&mut c, t0).finished);
        assert!(kinds(&mut c).iter().all(|k| !k.starts_with("peer-silent")), "{:?}", kinds(&mut c));
    }

    #[test]
    fn a_recorder_behind_the_lag_is_passed_over_after_the_timeout() {
        let t0 = Instant::now();
        let mut cfg = config(ClockMode::Lockstep);
        cfg.recorder_lag = 1;
        let mut c = started_with(cfg, t0);
        c.on_presence(Role::Recorder, "r", true);
        c.take_events();
        publish(&mut c, t0);
        answer_all(&mut c, 0, t0);
        assert!(matches!(c.poll(t0), Action::Step(_)));
        publish(&mut c, t0);
        answer_all(&mut c, 1, t0);
        assert_eq!(c.poll(t0), Action::Wait(Some(t0 + 2000 * MS)));
        assert!(matches!(c.poll(t0 + 2000 * MS), Action::Step(_)));
        assert_eq!(
            kinds(&mut c),
            vec![
                "peer-silent recorder/r: no acknowledgement of tick 0 while tick 1 waited 1000 ms: not waited for \
                 until it acknowledges"
            ]
        );
        // Back within the lag: waited for again from the next tick.
        let t1 = t0 + 2000 * MS;
        publish(&mut c, t1);
        c.on_ack("r", 1);
        answer_all(&mut c, 2, t1);
        assert!(matches!(c.poll(t1), Action::Step(_)));
        assert_eq!(kinds(&mut c), vec!["peer-answering recorder/r: acknowledged tick 1"]);
        publish(&mut c, t1);
        answer_all(&mut c, 3, t1);
        assert!(matches!(c.poll(t1), Action::Wait(_)), "waited for again: tick 2 is not on file");
        c.on_ack("r", 2);
        assert!(matches!(c.poll(t1), Action::Step(_)));
    }

    #[test]
    fn a_controller_that_leaves_is_not_waited_for_and_its_robot_held() {
        let t0 = Instant::now();
        let mut c = started(ClockMode::Lockstep, t0);
        publish(&mut c, t0);
        c.on_command(0, 0, Velocity::ZERO, t0);
        c.on_command(1, 0, Velocity::ZERO, t0);
        c.on_presence(Role::Follower, "f2", false);
        let Action::Step(s) = c.poll(t0) else { panic!() };
        assert_eq!(s.held, vec![false, false, true]);
        let p = publish(&mut c, t0);
        assert_eq!(p.controllers, 2);
        c.on_presence(Role::Leader, "leader", false);
        c.on_command(1, 1, Velocity::ZERO, t0);
        assert!(matches!(c.poll(t0), Action::Step(_)));
        assert!(publish(&mut c, t0).leader_absent);
    }

    #[test]
    fn real_time_refuses_future_ticks_so_they_cannot_shadow_genuine_commands() {
        let t0 = Instant::now();
        let mut c = started(ClockMode::RealTime, t0);
        publish(&mut c, t0);
        assert_eq!(c.on_command(1, 1_000_000_000, Velocity::new(1e300, 0.0), t0), CommandVerdict::Future);
        assert_eq!(c.on_command(1, u64::MAX, Velocity::ZERO, t0), CommandVerdict::Future);
        assert!(matches!(c.on_command(1, 0, Velocity::new(0.2, 0.0), t0 + MS), CommandVerdict::Accepted(_)));
        assert_eq!(c.poll(t0 + 5 * MS), Action::Wait(Some(t0 + 10 * MS)));
        let Action::Step(s) = c.poll(t0 + 10 * MS) else { panic!() };
        assert_eq!(s.commands[1], Velocity::new(0.2, 0.0));
        assert_eq!(s.delays, vec![10 * MS]);
    }

    #[test]
    fn real_time_stops_a_robot_whose_command_is_too_old() {
        let t0 = Instant::now();
        let mut c = started(ClockMode::RealTime, t0);
        publish(&mut c, t0);
        c.on_command(1, 0, Velocity::new(0.2, 0.0), t0);
        let mut now = t0;
        for _ in 0..10 {
            now += 10 * MS;
            assert!(matches!(c.poll(now), Action::Step(_)));
            publish(&mut c, now);
        }
        assert!(c.stopped()[&1].starts_with("command timeout (last command"), "{:?}", c.stopped());
        // A stale command (older than the one held) does not bring it back.
        assert_eq!(c.on_command(1, 0, Velocity::ZERO, now), CommandVerdict::Duplicate);
        assert!(matches!(c.on_command(1, 10, Velocity::ZERO, now), CommandVerdict::Accepted(_)));
        now += 10 * MS;
        assert!(matches!(c.poll(now), Action::Step(_)));
        assert!(c.stopped().is_empty());
    }

    #[test]
    fn pause_holds_the_clock_and_says_so() {
        let t0 = Instant::now();
        let mut c = started(ClockMode::Lockstep, t0);
        c.set_paused(true, t0);
        assert_eq!(c.poll(t0), Action::Wait(None));
        c.set_paused(false, t0);
        assert_eq!(publish(&mut c, t0).tick, 0);
        assert_eq!(kinds(&mut c), vec!["clock-paused", "clock-resumed"]);
    }

    #[test]
    fn the_last_tick_finishes_the_run() {
        let t0 = Instant::now();
        let mut cfg = config(ClockMode::Lockstep);
        cfg.total_ticks = 1;
        let mut c = Conductor::new(cfg, t0);
        for (r, id) in [(Role::Leader, "leader"), (Role::Follower, "f1"), (Role::Follower, "f2")] {
            c.on_presence(r, id, true);
        }
        assert!(!publish(&mut c, t0).finished);
        answer_all(&mut c, 0, t0);
        assert!(matches!(c.poll(t0), Action::Step(_)));
        assert!(publish(&mut c, t0).finished);
        assert_eq!(c.poll(t0), Action::Finished);
    }
}
