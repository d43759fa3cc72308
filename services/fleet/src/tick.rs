//! Tick assembly: one rule, shared by the leader, the followers and the recorder, for
//! which clocks to believe and which per-tick inputs to keep. No I/O: the time is passed
//! in, so every rule is tested on virtual time.
//!
//! A peer sees the plant's clock and the per-tick samples (states, measurements, commands)
//! on separate keys, in any order. [`TickAssembly`] keeps the clocks a [`ClockGuard`]
//! believes and the inputs of ticks that can still be computed, within a bounded window,
//! and hands out the oldest pending tick. Every value from the wire is checked before any
//! arithmetic on it, and that arithmetic saturates: a tick of `u64::MAX` is refused, not
//! an overflow.
//!
//! What a clock may say ([`ClockGuard::check`]):
//!
//! - its tick moves forward from the last believed one by at most [`TickWindow`] ticks
//!   (the same tick again is a duplicate, dropped quietly);
//! - its mode, run index and run length agree with the clocks believed so far;
//! - its formation epoch never goes back;
//! - `finished` only on the run's last tick (`tick == total_ticks`, a bounded run).
//!
//! The first clock sets the baseline (a peer may join a running fleet), once a state of
//! its tick (which only the plant publishes) or the clock after it vouches for it. A plant that
//! restarts counts from tick 0 again: once the believed clock has been silent for
//! [`ClockRules::resync_after`] and [`ClockRules::resync_confirmations`] consecutive
//! clocks agree with each other, they become the new baseline. Who may publish a clock at
//! all is the access control's business; this is the defence in depth.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use flotilla_proto::{ClockMode, ClockTick};

/// How far ahead of the last believed tick a clock or an input may be, in ticks.
pub type TickWindow = u64;

/// The guard's limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockRules {
    /// Largest forward jump of a believed clock, and how far ahead inputs are kept.
    pub window: TickWindow,
    /// How long the believed clock must be silent before a new baseline is taken.
    pub resync_after: Duration,
    /// Consecutive, mutually consistent clocks needed for a new baseline.
    pub resync_confirmations: u32,
}

impl Default for ClockRules {
    fn default() -> Self {
        Self { window: 1000, resync_after: Duration::from_secs(2), resync_confirmations: 3 }
    }
}

/// Why a clock was not believed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClockRejection {
    /// The tick is older than the last believed one.
    #[error("tick {got} runs backwards (last believed tick {last})")]
    Backwards {
        /// The last believed tick.
        last: u64,
        /// The clock's tick.
        got: u64,
    },
    /// The tick jumps further ahead than the window allows.
    #[error("tick {got} jumps more than {window} ticks ahead of {last}")]
    TooFarAhead {
        /// The last believed tick.
        last: u64,
        /// The clock's tick.
        got: u64,
        /// The window.
        window: u64,
    },
    /// Mode, run or run length differ from the believed clocks'.
    #[error("{field} is {got} where {expected} was expected")]
    Inconsistent {
        /// Which field.
        field: &'static str,
        /// What the believed clocks say.
        expected: String,
        /// What this clock says.
        got: String,
    },
    /// The tick jumps ahead (ticks were missed); believed once the next clock confirms it.
    #[error("tick {got} jumps ahead of {last}: believed once the next clock confirms it")]
    Unconfirmed {
        /// The last believed tick.
        last: u64,
        /// The clock's tick.
        got: u64,
    },
    /// Before any clock is believed: no sample of the plant's vouches for this one yet.
    #[error("first clock (tick {got}) held until a state of its tick or the next clock vouches for it")]
    Unvouched {
        /// The clock's tick.
        got: u64,
    },
    /// The formation epoch jumps further than the window.
    #[error("formation epoch {got} jumps too far ahead of {last}")]
    EpochJump {
        /// The last believed epoch.
        last: u64,
        /// The clock's epoch.
        got: u64,
    },
    /// The formation epoch went back.
    #[error("formation epoch {got} is older than {last}")]
    EpochBackwards {
        /// The last believed epoch.
        last: u64,
        /// The clock's epoch.
        got: u64,
    },
    /// `finished` before the run's end (or in an unbounded run).
    #[error("`finished` at tick {tick} of a run of {total} ticks")]
    EarlyFinish {
        /// The clock's tick.
        tick: u64,
        /// The run's length (0: unbounded).
        total: u64,
    },
    /// A tick beyond the run's end.
    #[error("tick {tick} is beyond the run's {total} ticks")]
    BeyondEnd {
        /// The clock's tick.
        tick: u64,
        /// The run's length.
        total: u64,
    },
}

/// How a clock moves on from the believed one.
enum Step {
    /// The same tick again.
    Same,
    /// The next tick.
    Next,
    /// Further ahead, within the window.
    Jump,
}

/// What became of a clock.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ClockVerdict {
    /// Believed.
    Accepted,
    /// Believed, as the first of a new baseline (the plant restarted).
    Resynchronised,
    /// The tick was already believed: dropped.
    Duplicate,
    /// Not believed, and why.
    Rejected(ClockRejection),
}

/// What a clock must agree on with the clocks believed before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Baseline {
    tick: u64,
    mode: ClockMode,
    run: u64,
    total_ticks: u64,
    epoch: u64,
    at: Instant,
}

impl Baseline {
    fn of(c: &ClockTick, at: Instant) -> Self {
        Self {
            tick: c.tick,
            mode: c.mode,
            run: c.run,
            total_ticks: c.total_ticks,
            epoch: c.formation_epoch,
            at,
        }
    }
}

/// Decides which clocks to believe.
#[derive(Debug, Clone)]
pub struct ClockGuard {
    rules: ClockRules,
    /// The run index this peer plays, when it knows it.
    run: Option<u64>,
    believed: Option<Baseline>,
    /// Rejected clocks that agree with each other: a restarted plant, perhaps.
    candidate: Option<(Baseline, u32)>,
}

/// A clock on its own: is it self-consistent?
fn self_check(c: &ClockTick) -> Result<(), ClockRejection> {
    if c.total_ticks > 0 && c.tick > c.total_ticks {
        return Err(ClockRejection::BeyondEnd { tick: c.tick, total: c.total_ticks });
    }
    if c.finished && !(c.total_ticks > 0 && c.tick == c.total_ticks) {
        return Err(ClockRejection::EarlyFinish { tick: c.tick, total: c.total_ticks });
    }
    Ok(())
}

fn agree(field: &'static str, expected: impl ToString, got: impl ToString) -> Result<(), ClockRejection> {
    let (expected, got) = (expected.to_string(), got.to_string());
    if expected == got { Ok(()) } else { Err(ClockRejection::Inconsistent { field, expected, got }) }
}

fn mode_name(m: ClockMode) -> &'static str {
    match m {
        ClockMode::Lockstep => "lockstep",
        ClockMode::RealTime => "real-time",
    }
}

impl ClockGuard {
    /// A guard with `rules`; `run` is the run index this peer plays, if it knows it.
    #[must_use]
    pub fn new(rules: ClockRules, run: Option<u64>) -> Self {
        Self { rules, run, believed: None, candidate: None }
    }

    /// The mode of the believed clocks, once one is.
    #[must_use]
    pub fn mode(&self) -> Option<ClockMode> {
        self.believed.map(|b| b.mode)
    }

    /// The last believed tick.
    #[must_use]
    pub fn last_tick(&self) -> Option<u64> {
        self.believed.map(|b| b.tick)
    }

    /// Checks `clock` against what was believed so far, and believes it if it passes.
    pub fn check(&mut self, clock: &ClockTick, now: Instant) -> ClockVerdict {
        if let Err(e) = self.first_checks(clock) {
            return ClockVerdict::Rejected(e);
        }
        let Some(b) = self.believed else {
            self.believed = Some(Baseline::of(clock, now));
            return ClockVerdict::Accepted;
        };
        match self.against(&b, clock) {
            Ok(Step::Next) => {
                self.believed = Some(Baseline::of(clock, now));
                self.candidate = None;
                ClockVerdict::Accepted
            }
            Ok(Step::Same) => ClockVerdict::Duplicate,
            Ok(Step::Jump) => {
                // Ticks were missed (a link was down): believed once the next clock
                // confirms it, so one forged clock cannot move the baseline.
                if self.continues_candidate(clock) {
                    self.believed = Some(Baseline::of(clock, now));
                    self.candidate = None;
                    return ClockVerdict::Accepted;
                }
                self.candidate = Some((Baseline::of(clock, now), 1));
                ClockVerdict::Rejected(ClockRejection::Unconfirmed { last: b.tick, got: clock.tick })
            }
            Err(e) => {
                if self.confirms_restart(clock, now, b.at) {
                    self.believed = Some(Baseline::of(clock, now));
                    self.candidate = None;
                    return ClockVerdict::Resynchronised;
                }
                ClockVerdict::Rejected(e)
            }
        }
    }

    fn first_checks(&self, c: &ClockTick) -> Result<(), ClockRejection> {
        self_check(c)?;
        if let Some(run) = self.run {
            agree("run", run, c.run)?;
        }
        Ok(())
    }

    /// How `c` moves on from the believed clock `b`, if it may.
    fn against(&self, b: &Baseline, c: &ClockTick) -> Result<Step, ClockRejection> {
        agree("mode", mode_name(b.mode), mode_name(c.mode))?;
        agree("run", b.run, c.run)?;
        agree("total_ticks", b.total_ticks, c.total_ticks)?;
        if c.tick == b.tick {
            return Ok(Step::Same);
        }
        if c.tick < b.tick {
            return Err(ClockRejection::Backwards { last: b.tick, got: c.tick });
        }
        if c.tick - b.tick > self.rules.window {
            return Err(ClockRejection::TooFarAhead { last: b.tick, got: c.tick, window: self.rules.window });
        }
        if c.formation_epoch < b.epoch {
            return Err(ClockRejection::EpochBackwards { last: b.epoch, got: c.formation_epoch });
        }
        if c.formation_epoch - b.epoch > self.rules.window {
            return Err(ClockRejection::EpochJump { last: b.epoch, got: c.formation_epoch });
        }
        Ok(if c.tick - b.tick == 1 { Step::Next } else { Step::Jump })
    }

    /// Whether `c` is the clock right after the candidate (a rejected clock held back).
    fn continues_candidate(&self, c: &ClockTick) -> bool {
        self.candidate.is_some_and(|(cand, _)| {
            cand.tick.checked_add(1) == Some(c.tick)
                && cand.mode == c.mode
                && cand.run == c.run
                && cand.total_ticks == c.total_ticks
                && cand.epoch <= c.formation_epoch
        })
    }

    /// A rejected clock counts towards a new baseline if it continues the candidate
    /// stream; enough of them after the believed clock fell silent make one.
    fn confirms_restart(&mut self, c: &ClockTick, now: Instant, believed_at: Instant) -> bool {
        let continues = self.continues_candidate(c);
        let count = if continues { self.candidate.map_or(1, |(_, n)| n.saturating_add(1)) } else { 1 };
        self.candidate = Some((Baseline::of(c, now), count));
        count >= self.rules.resync_confirmations
            && now.saturating_duration_since(believed_at) >= self.rules.resync_after
    }
}

/// One tick's inputs and when the first of them arrived.
#[derive(Debug)]
struct Slot<T> {
    value: T,
    first_seen: Instant,
}

/// Clocks and per-tick inputs, assembled into ticks ready to compute. Bounded: at most
/// `window` ticks of inputs and of clocks are held.
#[derive(Debug)]
pub struct TickAssembly<T> {
    guard: ClockGuard,
    clocks: BTreeMap<u64, (ClockTick, Instant)>,
    inputs: BTreeMap<u64, Slot<T>>,
    /// The last tick computed (or given up); nothing at or before it is kept.
    done: Option<u64>,
    /// Inputs dropped as stale or out of the window.
    dropped_inputs: u64,
    /// Real-time ticks skipped because a newer one had started.
    skipped_ticks: u64,
    /// Before any clock is believed: ticks the plant's own samples (states) have been seen
    /// for, and clocks held until such a sample (or the next clock) vouches for them.
    witnessed: std::collections::BTreeSet<u64>,
    unvouched: Vec<(ClockTick, Instant)>,
    /// Held clocks believed only when their successor came: not yet handed out by
    /// [`TickAssembly::take_vouched_late`].
    vouched_late: Vec<ClockTick>,
}

/// Clocks held before the first is believed, at most.
const MAX_UNVOUCHED: usize = 16;

impl<T: Default> TickAssembly<T> {
    /// An empty assembly under `rules`, for run `run` when the peer knows it.
    #[must_use]
    pub fn new(rules: ClockRules, run: Option<u64>) -> Self {
        Self {
            guard: ClockGuard::new(rules, run),
            clocks: BTreeMap::new(),
            inputs: BTreeMap::new(),
            done: None,
            dropped_inputs: 0,
            skipped_ticks: 0,
            witnessed: std::collections::BTreeSet::new(),
            unvouched: Vec::new(),
            vouched_late: Vec::new(),
        }
    }

    /// Held clocks that became believed when the clock after them came (before any state
    /// of their tick): a recorder records them as it records an accepted clock.
    pub fn take_vouched_late(&mut self) -> Vec<ClockTick> {
        std::mem::take(&mut self.vouched_late)
    }

    /// A sample only the plant publishes (a robot's state) was seen for `tick`. Before any
    /// clock is believed, the first is one such a sample vouches for, or one followed by
    /// its successor: a stray clock (say a far-future tick) sent while a peer joins cannot
    /// become the baseline every genuine clock is then judged against. Returns the held
    /// clock this sample vouched for, now believed (a recorder records it then).
    pub fn witness(&mut self, tick: u64) -> Option<ClockTick> {
        if self.guard.last_tick().is_some() {
            return None;
        }
        self.witnessed.insert(tick);
        if let Some(i) = self.unvouched.iter().position(|(c, _)| c.tick == tick) {
            let (clock, at) = self.unvouched.swap_remove(i);
            return matches!(self.on_clock(clock, at), ClockVerdict::Accepted).then_some(clock);
        }
        let cap = usize::try_from(self.window()).unwrap_or(usize::MAX).max(1);
        while self.witnessed.len() > cap {
            self.witnessed.pop_first();
        }
        None
    }

    fn window(&self) -> u64 {
        self.guard.rules.window
    }

    /// Takes a clock; a believed one becomes a pending tick.
    pub fn on_clock(&mut self, clock: ClockTick, now: Instant) -> ClockVerdict {
        if self.guard.last_tick().is_none() {
            let vouched = self.witnessed.contains(&clock.tick)
                || self.unvouched.iter().any(|(c, _)| {
                    c.tick.checked_add(1) == Some(clock.tick)
                        && c.mode == clock.mode
                        && c.run == clock.run
                        && c.total_ticks == clock.total_ticks
                });
            if !vouched {
                if let Err(e) = self_check(&clock) {
                    return ClockVerdict::Rejected(e);
                }
                // A repeated clock holds no second place; when full, the highest tick goes:
                // a flood of forged clocks (the same one again and again, or far-future ticks)
                // cannot push out the plant's first clock while it waits for its state.
                if !self.unvouched.iter().any(|(c, _)| *c == clock) {
                    if self.unvouched.len() >= MAX_UNVOUCHED {
                        let highest = (0..self.unvouched.len())
                            .max_by_key(|&i| (self.unvouched[i].0.tick, i))
                            .expect("a full buffer has entries");
                        self.unvouched.remove(highest);
                    }
                    self.unvouched.push((clock, now));
                }
                return ClockVerdict::Rejected(ClockRejection::Unvouched { got: clock.tick });
            }
            // The held clock this one succeeds is the plant's too: believed first, so its
            // tick is not lost when its successor came before its state did.
            let predecessor = self
                .unvouched
                .iter()
                .find(|(c, _)| {
                    c.tick.checked_add(1) == Some(clock.tick)
                        && c.mode == clock.mode
                        && c.run == clock.run
                        && c.total_ticks == clock.total_ticks
                })
                .copied();
            self.unvouched.clear();
            self.witnessed.clear();
            if let Some((held, at)) = predecessor
                && matches!(self.guard.check(&held, at), ClockVerdict::Accepted)
            {
                self.clocks.insert(held.tick, (held, at));
                self.vouched_late.push(held);
            }
        }
        let verdict = self.guard.check(&clock, now);
        match verdict {
            ClockVerdict::Accepted if self.done.is_some_and(|d| clock.tick <= d) => ClockVerdict::Duplicate,
            ClockVerdict::Accepted => {
                self.clocks.insert(clock.tick, (clock, now));
                self.trim();
                verdict
            }
            ClockVerdict::Resynchronised => {
                // A new baseline: everything held belongs to the old run.
                self.clocks.clear();
                self.inputs.clear();
                self.done = clock.tick.checked_sub(1);
                self.clocks.insert(clock.tick, (clock, now));
                verdict
            }
            ClockVerdict::Duplicate | ClockVerdict::Rejected(_) => verdict,
        }
    }

    /// Whether `tick` is within a window of the believed clock (either side), or no clock
    /// is believed yet: a sample of such a tick belongs to the run, even if late.
    #[must_use]
    pub fn plausible(&self, tick: u64) -> bool {
        let window = self.window();
        self.guard
            .last_tick()
            .or(self.done)
            .is_none_or(|r| tick <= r.saturating_add(window) && tick.saturating_add(window) >= r)
    }

    /// The inputs of `tick`, created empty on first use; `None` (and counted) when the
    /// tick is already computed or too far from the clock to be kept.
    pub fn input(&mut self, tick: u64, now: Instant) -> Option<&mut T> {
        let stale = self.done.is_some_and(|d| tick <= d);
        if stale || !self.plausible(tick) {
            self.dropped_inputs = self.dropped_inputs.saturating_add(1);
            return None;
        }
        if let std::collections::btree_map::Entry::Vacant(slot) = self.inputs.entry(tick) {
            slot.insert(Slot { value: T::default(), first_seen: now });
            self.trim();
        }
        self.inputs.get_mut(&tick).map(|s| &mut s.value)
    }

    /// Keeps at most `window` ticks of each kind (the oldest go first: before any clock
    /// is believed, inputs cannot be placed).
    fn trim(&mut self) {
        let cap = usize::try_from(self.window()).unwrap_or(usize::MAX).max(1);
        while self.inputs.len() > cap {
            self.inputs.pop_first();
            self.dropped_inputs = self.dropped_inputs.saturating_add(1);
        }
        while self.clocks.len() > cap {
            self.clocks.pop_first();
        }
    }

    /// The oldest pending tick. A tick whose successor's clock has arrived is history, in
    /// either mode: it is skipped (and counted). In real time its deadline has passed; in
    /// lockstep the plant publishes tick `k + 1` only after stepping `k`, so it has already
    /// gone on without this peer (one that joined mid-tick, was passed over, or follows a
    /// restarted plant), and an answer for `k` would be stale.
    pub fn pending(&mut self) -> Option<ClockTick> {
        while self.clocks.len() > 1 {
            let (&k, _) = self.clocks.iter().next()?;
            self.clocks.remove(&k);
            self.inputs.retain(|&t, _| t > k);
            self.done = Some(k);
            self.skipped_ticks = self.skipped_ticks.saturating_add(1);
        }
        self.clocks.values().next().map(|(c, _)| *c)
    }

    /// The inputs gathered for `tick` so far.
    #[must_use]
    pub fn inputs(&self, tick: u64) -> Option<&T> {
        self.inputs.get(&tick).map(|s| &s.value)
    }

    /// When the tick's clock or first input arrived, whichever came first.
    #[must_use]
    pub fn first_seen(&self, tick: u64) -> Option<Instant> {
        let clock = self.clocks.get(&tick).map(|(_, at)| *at);
        let input = self.inputs.get(&tick).map(|s| s.first_seen);
        match (clock, input) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Marks `tick` computed and returns its inputs; everything at or before it goes.
    pub fn complete(&mut self, tick: u64) -> T {
        let value = self.inputs.remove(&tick).map(|s| s.value).unwrap_or_default();
        self.clocks.retain(|&t, _| t > tick);
        self.inputs.retain(|&t, _| t > tick);
        self.done = Some(self.done.map_or(tick, |d| d.max(tick)));
        value
    }

    /// Inputs dropped as stale or out of the window, and real-time ticks skipped.
    #[must_use]
    pub fn counts(&self) -> (u64, u64) {
        (self.dropped_inputs, self.skipped_ticks)
    }

    /// Ticks of inputs held (bounded by the window).
    #[must_use]
    pub fn held(&self) -> usize {
        self.inputs.len() + self.clocks.len()
    }
}

impl<T: Default> TickAssembly<T> {
    /// Takes a clock as it came off the wire (decoded, or why not) and logs what is not
    /// believed, at most once per `log`'s period: the one clock intake of the leader and
    /// the followers.
    pub fn take_clock(
        &mut self,
        decoded: Result<ClockTick, impl std::fmt::Display>,
        log: &mut Throttle,
        now: Instant,
    ) -> Option<ClockVerdict> {
        let clock = match decoded {
            Ok(c) => c,
            Err(e) => {
                if let Some(n) = log.allow(now) {
                    tracing::warn!(error = %e, held_back = n, "malformed clock ignored");
                }
                return None;
            }
        };
        let verdict = self.on_clock(clock, now);
        match &verdict {
            ClockVerdict::Rejected(why) => {
                if let Some(n) = log.allow(now) {
                    tracing::warn!(tick = clock.tick, held_back = n, "clock not believed: {why}");
                }
            }
            ClockVerdict::Resynchronised => {
                tracing::warn!(tick = clock.tick, "the plant's clock restarted: following it");
            }
            ClockVerdict::Accepted | ClockVerdict::Duplicate => {}
        }
        Some(verdict)
    }
}

/// Rate limits a log line: at most one per `every`, saying how many were held back.
#[derive(Debug, Clone)]
pub struct Throttle {
    every: Duration,
    last: Option<Instant>,
    suppressed: u64,
}

impl Throttle {
    /// At most one line per `every`.
    #[must_use]
    pub fn new(every: Duration) -> Self {
        Self { every, last: None, suppressed: 0 }
    }

    /// `Some(n)` when a line may be logged now (`n` were held back since the last one).
    pub fn allow(&mut self, now: Instant) -> Option<u64> {
        if self.last.is_some_and(|t| now.saturating_duration_since(t) < self.every) {
            self.suppressed = self.suppressed.saturating_add(1);
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.suppressed))
    }
}

/// A controller's dead-man timer on the plant's clock.
///
/// In real time the plant's clock comes every tick; a controller that has heard none for
/// `timeout` is cut off from its robot (a link down, stalled or black-holed, or the plant
/// gone) and must not act on what it last knew. The timer arms on the first real-time clock
/// and trips once per silence; the next clock ends the outage. A lockstep clock never arms
/// it: there the plant waits for the slowest peer, and a long wait is not a fault. Time is
/// passed in: the timer does no I/O.
#[derive(Debug, Clone)]
pub struct ClockDeadMan {
    timeout: Duration,
    /// When the last real-time clock came; `None` while disarmed.
    last: Option<Instant>,
    /// When the current outage tripped the timer.
    tripped_at: Option<Instant>,
    trips: u64,
}

impl ClockDeadMan {
    /// How long a controller waits for the clock by default: twice the plant's default
    /// command timeout, so the plant (the robots' side) holds a robot before its
    /// controller gives up on the link.
    pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(1000);

    /// A disarmed timer that trips after `timeout` without a clock.
    #[must_use]
    pub fn new(timeout: Duration) -> Self {
        Self { timeout, last: None, tripped_at: None, trips: 0 }
    }

    /// A believed clock of `mode` arrived at `now`. Returns how long the plant was silent
    /// when this clock ends an outage the timer had tripped on.
    pub fn clock(&mut self, mode: ClockMode, finished: bool, now: Instant) -> Option<Duration> {
        let silent = self.last.map(|last| now.saturating_duration_since(last));
        self.last = (mode == ClockMode::RealTime && !finished).then_some(now);
        self.tripped_at.take().and(silent)
    }

    /// When the timer trips if no clock comes first; `None` while disarmed or tripped.
    #[must_use]
    pub fn deadline(&self) -> Option<Instant> {
        if self.tripped_at.is_some() {
            return None;
        }
        self.last.map(|last| last + self.timeout)
    }

    /// Takes a clock as [`TickAssembly::take_clock`] judged it (`heard`: its mode and
    /// whether it is the run's last): a believed one (accepted, or the first of a restarted
    /// plant) resets the timer. Returns the fleet's mode for a believed clock, with how long
    /// the plant was silent when it ends an outage.
    pub fn judge(
        &mut self,
        heard: Option<(ClockMode, bool)>,
        verdict: Option<&ClockVerdict>,
        now: Instant,
    ) -> Option<(ClockMode, Option<Duration>)> {
        match (heard, verdict) {
            (Some((mode, finished)), Some(ClockVerdict::Accepted | ClockVerdict::Resynchronised)) => {
                Some((mode, self.clock(mode, finished, now)))
            }
            _ => None,
        }
    }

    /// Trips the timer if its deadline has passed at `now`: then returns how long the clock
    /// has been silent (once per outage).
    pub fn poll(&mut self, now: Instant) -> Option<Duration> {
        let deadline = self.deadline()?;
        if now < deadline {
            return None;
        }
        self.tripped_at = Some(now);
        self.trips += 1;
        self.last.map(|last| now.saturating_duration_since(last))
    }

    /// Whether the clock is silent past the timeout now.
    #[must_use]
    pub fn tripped(&self) -> bool {
        self.tripped_at.is_some()
    }

    /// Outages so far.
    #[must_use]
    pub fn trips(&self) -> u64 {
        self.trips
    }
}

/// Whole milliseconds of `d`, for logs.
#[must_use]
pub fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

/// Waits until `deadline`; forever when there is none (a `select!` arm that never fires).
pub async fn until(deadline: Option<Instant>) {
    match deadline {
        Some(at) => tokio::time::sleep_until(at.into()).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod dead_man_tests {
    use super::*;

    #[test]
    fn trips_once_per_silence_and_reports_the_outage_when_the_clock_returns() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut timer = ClockDeadMan::new(ms(1000));
        assert_eq!(timer.deadline(), None, "disarmed until a clock comes");
        assert_eq!(timer.clock(ClockMode::RealTime, false, t0), None);
        assert_eq!(timer.deadline(), Some(t0 + ms(1000)));
        assert_eq!(timer.poll(t0 + ms(999)), None);
        assert_eq!(timer.poll(t0 + ms(1200)), Some(ms(1200)));
        assert!(timer.tripped());
        assert_eq!(timer.poll(t0 + ms(3000)), None, "once per outage");
        assert_eq!(timer.deadline(), None);
        assert_eq!(timer.clock(ClockMode::RealTime, false, t0 + ms(5000)), Some(ms(5000)));
        assert!(!timer.tripped());
        assert_eq!(timer.trips(), 1);
        // A clock in time ends nothing.
        assert_eq!(timer.clock(ClockMode::RealTime, false, t0 + ms(5010)), None);
        assert_eq!(timer.poll(t0 + ms(6100)), Some(ms(1090)));
        assert_eq!(timer.trips(), 2);
        // Only a believed clock counts.
        let rejected = ClockVerdict::Rejected(ClockRejection::Backwards { last: 9, got: 3 });
        let heard = Some((ClockMode::RealTime, false));
        assert_eq!(timer.judge(heard, Some(&rejected), t0 + ms(6200)), None);
        assert!(timer.tripped());
        assert_eq!(
            timer.judge(heard, Some(&ClockVerdict::Accepted), t0 + ms(6300)),
            Some((ClockMode::RealTime, Some(ms(1290))))
        );
    }

    #[test]
    fn lockstep_and_the_last_clock_disarm_it() {
        let t0 = Instant::now();
        let mut timer = ClockDeadMan::new(Duration::from_millis(100));
        timer.clock(ClockMode::Lockstep, false, t0);
        assert_eq!(timer.poll(t0 + Duration::from_secs(60)), None, "lockstep waits are not faults");
        timer.clock(ClockMode::RealTime, false, t0);
        timer.clock(ClockMode::RealTime, true, t0 + Duration::from_millis(10));
        assert_eq!(timer.poll(t0 + Duration::from_secs(60)), None, "a finished run is silent on purpose");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clock(tick: u64) -> ClockTick {
        ClockTick {
            tick,
            sequence: tick,
            sim_time: Duration::from_millis(tick.saturating_mul(10)),
            formation_epoch: 0,
            mode: ClockMode::Lockstep,
            paused: false,
            finished: false,
            total_ticks: 100,
            run: 0,
            leader_absent: false,
            controllers: 4,
        }
    }

    fn assembly() -> TickAssembly<Vec<&'static str>> {
        TickAssembly::new(
            ClockRules { window: 10, resync_after: Duration::from_secs(1), resync_confirmations: 3 },
            Some(0),
        )
    }

    #[test]
    fn an_early_finish_is_not_believed() {
        let mut a = assembly();
        let t0 = Instant::now();
        a.witness(5);
        assert_eq!(a.on_clock(clock(5), t0), ClockVerdict::Accepted);
        let mut stray = clock(0);
        stray.finished = true;
        assert_eq!(
            a.on_clock(stray, t0),
            ClockVerdict::Rejected(ClockRejection::EarlyFinish { tick: 0, total: 100 })
        );
        let mut unbounded = clock(6);
        unbounded.total_ticks = 0;
        unbounded.finished = true;
        assert!(matches!(a.on_clock(unbounded, t0), ClockVerdict::Rejected(_)));
        let mut last = clock(100);
        last.finished = true;
        // The real end is more than a window ahead: not believed until the clock gets there.
        assert!(matches!(a.on_clock(last, t0), ClockVerdict::Rejected(ClockRejection::TooFarAhead { .. })));
    }

    #[test]
    fn a_clock_running_backwards_or_jumping_is_not_believed() {
        let mut a = assembly();
        let t0 = Instant::now();
        a.witness(50);
        a.on_clock(clock(50), t0);
        assert_eq!(
            a.on_clock(clock(3), t0),
            ClockVerdict::Rejected(ClockRejection::Backwards { last: 50, got: 3 })
        );
        assert!(matches!(
            a.on_clock(clock(u64::MAX), t0),
            ClockVerdict::Rejected(ClockRejection::BeyondEnd { .. })
        ));
        let mut huge = clock(u64::MAX);
        huge.total_ticks = 0;
        let mut a2: TickAssembly<()> = TickAssembly::new(ClockRules::default(), None);
        let mut start = clock(7);
        start.total_ticks = 0;
        a2.witness(7);
        a2.on_clock(start, t0);
        assert!(matches!(a2.on_clock(huge, t0), ClockVerdict::Rejected(ClockRejection::TooFarAhead { .. })));
        assert_eq!(a.on_clock(clock(50), t0), ClockVerdict::Duplicate);
        assert_eq!(a.on_clock(clock(51), t0), ClockVerdict::Accepted);
    }

    #[test]
    fn a_stray_mode_run_or_epoch_is_not_believed() {
        let mut a = assembly();
        let t0 = Instant::now();
        let mut c = clock(1);
        c.formation_epoch = 3;
        a.witness(1);
        a.on_clock(c, t0);
        let mut rt = clock(2);
        rt.mode = ClockMode::RealTime;
        assert!(matches!(
            a.on_clock(rt, t0),
            ClockVerdict::Rejected(ClockRejection::Inconsistent { field: "mode", .. })
        ));
        let mut run = clock(2);
        run.run = 9;
        assert!(matches!(
            a.on_clock(run, t0),
            ClockVerdict::Rejected(ClockRejection::Inconsistent { field: "run", .. })
        ));
        assert!(matches!(
            a.on_clock(clock(2), t0),
            ClockVerdict::Rejected(ClockRejection::EpochBackwards { .. })
        ));
    }

    #[test]
    fn a_restarted_plant_is_followed_after_silence() {
        let mut a = assembly();
        let t0 = Instant::now();
        a.witness(40);
        a.on_clock(clock(40), t0);
        a.complete(40);
        // Quickly after: three restarted clocks are still refused (the old one may live).
        for k in 0..3 {
            assert!(matches!(a.on_clock(clock(k), t0), ClockVerdict::Rejected(_)));
        }
        // Once the old clock is silent, the next consistent one makes the new baseline.
        let later = t0 + Duration::from_secs(2);
        assert_eq!(a.on_clock(clock(3), later), ClockVerdict::Resynchronised);
        assert_eq!(a.pending().map(|c| c.tick), Some(3));
        // A lone stray after silence is not enough.
        let mut b = assembly();
        b.witness(40);
        b.on_clock(clock(40), t0);
        assert!(matches!(b.on_clock(clock(7), later), ClockVerdict::Rejected(_)));
        assert!(matches!(b.on_clock(clock(2), later), ClockVerdict::Rejected(_)));
    }

    #[test]
    fn inputs_are_bounded_and_stale_ones_dropped() {
        let mut a = assembly();
        let t0 = Instant::now();
        // Before any clock: at most a window of ticks.
        for k in 0..100 {
            a.input(k, t0).unwrap().push("s");
        }
        assert!(a.held() <= 10);
        a.witness(95);
        a.on_clock(clock(95), t0);
        assert!(a.input(95 + 11, t0).is_none());
        assert!(a.input(u64::MAX, t0).is_none());
        assert_eq!(a.pending().map(|c| c.tick), Some(95));
        assert_eq!(a.complete(95), vec!["s"]);
        assert!(a.input(94, t0).is_none(), "stale");
        assert!(a.input(96, t0).is_some());
        assert_eq!(a.held(), 4, "ticks 96..=99 of the inputs held");
    }

    #[test]
    fn a_tick_superseded_by_a_newer_clock_is_history_in_either_mode() {
        let t0 = Instant::now();
        for mode in [ClockMode::Lockstep, ClockMode::RealTime] {
            let mut a = assembly();
            // The first clock is believed once the second follows it.
            for k in 1..=3 {
                let mut c = clock(k);
                c.mode = mode;
                a.on_clock(c, t0);
            }
            assert_eq!(a.counts().1, 0);
            a.input(1, t0).unwrap().push("s");
            a.input(2, t0).unwrap().push("s");
            assert_eq!(a.pending().map(|c| c.tick), Some(3), "{mode:?}");
            assert_eq!(a.counts().1, 2, "ticks 1 (believed once tick 2 vouched for it) and 2 skipped");
            assert!(a.inputs(2).is_none(), "the skipped tick's inputs go with it");
        }
    }

    #[test]
    fn a_stray_first_clock_cannot_become_the_baseline() {
        let mut a = assembly();
        let t0 = Instant::now();
        // A stray far-future clock, then the genuine plant's tick 7 with its states.
        let mut stray = clock(1_000_000);
        stray.total_ticks = 0;
        assert!(matches!(a.on_clock(stray, t0), ClockVerdict::Rejected(ClockRejection::Unvouched { .. })));
        assert!(matches!(a.on_clock(clock(7), t0), ClockVerdict::Rejected(ClockRejection::Unvouched { .. })));
        // Its state arrives after the clock: that clock is believed now.
        assert_eq!(a.witness(7).map(|c| c.tick), Some(7));
        assert_eq!(a.pending().map(|c| c.tick), Some(7));
        assert_eq!(a.on_clock(clock(8), t0), ClockVerdict::Accepted);
        // Or, with no state: the next clock vouches for the one before.
        let mut b = assembly();
        b.on_clock(clock(3), t0);
        assert_eq!(b.on_clock(clock(4), t0), ClockVerdict::Accepted);
        // ...and the one before is believed too: its tick is not lost.
        assert_eq!(b.take_vouched_late().iter().map(|c| c.tick).collect::<Vec<_>>(), [3]);
        assert!(b.take_vouched_late().is_empty(), "handed out once");
        // Both are held; as ever, the newer supersedes it for a controller.
        assert_eq!(b.pending().map(|c| c.tick), Some(4));
        assert_eq!(b.counts().1, 1);
    }

    #[test]
    fn a_flood_of_forged_clocks_cannot_push_out_the_first_genuine_one() {
        let t0 = Instant::now();
        // The same forged clock over and over, then many distinct far-future ones: the
        // genuine tick 0, held first, is still there when its state arrives.
        let mut a = assembly();
        a.on_clock(clock(0), t0);
        let mut forged = clock(10_000_000);
        forged.total_ticks = 0;
        for _ in 0..100 {
            a.on_clock(forged, t0);
        }
        for k in 0..100 {
            let mut far = forged;
            far.tick = 20_000_000 + k * 3;
            assert!(matches!(a.on_clock(far, t0), ClockVerdict::Rejected(ClockRejection::Unvouched { .. })));
        }
        assert_eq!(a.witness(0).map(|c| c.tick), Some(0));
        assert_eq!(a.pending().map(|c| c.tick), Some(0));
    }

    #[test]
    fn one_forged_clock_ahead_cannot_move_the_baseline() {
        let mut a = assembly();
        let t0 = Instant::now();
        a.witness(10);
        a.on_clock(clock(10), t0);
        assert!(matches!(
            a.on_clock(clock(18), t0),
            ClockVerdict::Rejected(ClockRejection::Unconfirmed { .. })
        ));
        // The genuine next clock is still believed.
        assert_eq!(a.on_clock(clock(11), t0), ClockVerdict::Accepted);
        // A real jump (ticks lost on a link that was down) is believed at its second clock.
        assert!(matches!(a.on_clock(clock(15), t0), ClockVerdict::Rejected(_)));
        assert_eq!(a.on_clock(clock(16), t0), ClockVerdict::Accepted);
        // An epoch from nowhere is not believed either.
        let mut c = clock(17);
        c.formation_epoch = u64::MAX;
        assert!(matches!(a.on_clock(c, t0), ClockVerdict::Rejected(ClockRejection::EpochJump { .. })));
        assert_eq!(a.on_clock(clock(17), t0), ClockVerdict::Accepted);
    }

    #[test]
    fn throttle_counts_what_it_holds_back() {
        let mut t = Throttle::new(Duration::from_secs(1));
        let t0 = Instant::now();
        assert_eq!(t.allow(t0), Some(0));
        assert_eq!(t.allow(t0 + Duration::from_millis(10)), None);
        assert_eq!(t.allow(t0 + Duration::from_millis(20)), None);
        assert_eq!(t.allow(t0 + Duration::from_secs(2)), Some(2));
    }
}
