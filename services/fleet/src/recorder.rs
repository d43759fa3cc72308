//! The recorder: a peer that writes every sample of a running fleet to MCAP (through
//! `flotilla-record`), and in lockstep acknowledges each tick once it holds all of it, so
//! the plant never runs ahead of the file.
//!
//! A tick `k` is complete when the recorder has the plant's clock for `k`, every robot's
//! state, a command from each of the `controllers` the clock says the plant waits for, an
//! error sample from each of those that are followers, and (EKF) their estimates. If a
//! tick stays incomplete for longer than the acknowledgement timeout (a controller died
//! mid-tick), the recorder acknowledges it anyway and logs what was missing; the file's
//! gap counts (from sequence numbers) say what was lost. The plant's `separation` of each
//! tick is recorded too (when its tick is near the fleet's clock) but counts for nothing:
//! a tick is complete without it.
//!
//! The same loop feeds the live view (`flotilla-live`): it takes any [`SampleSink`], and as
//! [`Role::Live`] it acknowledges nothing and the plant never waits for it.

use std::collections::BTreeSet;
use std::time::{Duration, Instant, SystemTime};

use anyhow::{Result, anyhow};
use flotilla_proto::{ClockMode, ClockTick, WireMessage, v1};
use flotilla_record::{RecordError, Recorder, Sample, Summary};
use tracing::{error, info, warn};
use zenoh::Session;

use crate::keys::{FleetKeys, Role};
use crate::tick::{ClockRules, ClockVerdict, Throttle, TickAssembly};
use crate::wire::{MessagePublisher, decode_sample};

/// How the recorder runs.
#[derive(Debug, Clone)]
pub struct RecorderServiceOptions {
    /// The recorder's id in its liveliness token and acknowledgements.
    pub id: String,
    /// [`Role::Recorder`]: a recorder, which the plant waits for in lockstep and which
    /// acknowledges each tick; [`Role::Live`]: a live view, which only watches (the plant
    /// never waits for it, so a slow viewer cannot slow the fleet).
    pub role: Role,
    /// Whether the service checks that its identity is not live already and declares its
    /// liveliness token itself ([`announce`]); false when the caller holds the token for
    /// longer (the live view, across the watches it runs).
    pub announce: bool,
    /// Robots of the fleet (every state of a tick is expected; samples of other robots are
    /// recorded but do not count).
    pub robot_ids: BTreeSet<String>,
    /// The run index of the fleet recorded (clocks of another run are not believed).
    pub run: Option<u64>,
    /// Whether followers publish estimates (EKF).
    pub estimates: bool,
    /// Acknowledge an incomplete tick after this long anyway.
    pub ack_timeout: Duration,
}

/// Opens the recording for a run that started at the given Unix-epoch nanoseconds.
pub type OpenRecording = Box<dyn FnOnce(u64) -> Result<Recorder, RecordError> + Send>;

/// Where the service puts each sample it receives: a [`Recording`], or a live view.
pub trait SampleSink {
    /// Takes one sample that arrived at `wall_now`. A [`RecordError::is_sample_error`]
    /// concerns that sample alone; any other error ends the service.
    fn record(&mut self, sample: Sample<'_>, wall_now: Instant) -> Result<(), RecordError>;
    /// Called about every 250 ms: flush what is due.
    fn idle(&mut self, wall_now: Instant) -> Result<(), RecordError>;
    /// The run is over (or the service stops): close everything, say what was taken.
    fn finish(self) -> Result<Summary, RecordError>;
}

impl SampleSink for Recording {
    fn record(&mut self, sample: Sample<'_>, wall_now: Instant) -> Result<(), RecordError> {
        Recording::record(self, sample, wall_now)
    }

    fn idle(&mut self, wall_now: Instant) -> Result<(), RecordError> {
        Recording::idle(self, wall_now)
    }

    fn finish(self) -> Result<Summary, RecordError> {
        Recording::finish(self)
    }
}

/// The recording the service writes to: open from the start when the run's start is
/// given, or opened at the first sample otherwise.
pub struct Recording {
    recorder: Option<Recorder>,
    open: Option<OpenRecording>,
    /// Why opening failed, when it did.
    open_failure: Option<String>,
}

impl Recording {
    /// A recording already open (its run start was given).
    #[must_use]
    pub fn open(recorder: Recorder) -> Self {
        Self { recorder: Some(recorder), open: None, open_failure: None }
    }

    /// A recording opened at the first sample, with the run's start put where that
    /// sample says: the wall clock then, minus its simulated time. A recorder that joins
    /// a running real-time fleet (or is restarted in one) so stamps log times on the wall
    /// clock, as every other file of the run, not ahead of it by the time it missed.
    #[must_use]
    pub fn at_first_sample(open: OpenRecording) -> Self {
        Self { recorder: None, open: Some(open), open_failure: None }
    }

    /// Records `sample`, opening the file first if it is the first.
    fn record(&mut self, sample: Sample<'_>, wall_now: Instant) -> Result<(), RecordError> {
        if let Some(recorder) = &mut self.recorder {
            return recorder.record(sample, wall_now);
        }
        // A sample the file would refuse does not decide the run's start.
        let sim_ns = sample
            .sim_time_ns()
            .map_err(|reason| RecordError::InvalidSample { topic: sample.topic(), reason })?;
        self.open_at(unix_now_ns().saturating_sub(sim_ns))?.record(sample, wall_now)
    }

    fn open_at(&mut self, run_start_ns: u64) -> Result<&mut Recorder, RecordError> {
        if let Some(open) = self.open.take() {
            match open(run_start_ns) {
                Ok(r) => self.recorder = Some(r),
                Err(e) => {
                    // Kept, so every later attempt says why, not just that it failed.
                    self.open_failure = Some(e.to_string());
                    return Err(e);
                }
            }
        }
        let failure = self.open_failure.clone();
        self.recorder.as_mut().ok_or_else(|| RecordError::InvalidOptions {
            option: "recording",
            reason: format!(
                "the recording failed to open: {}",
                failure.as_deref().unwrap_or("no file was opened")
            ),
        })
    }

    /// Flushes if due; nothing before the file is open.
    fn idle(&mut self, wall_now: Instant) -> Result<(), RecordError> {
        self.recorder.as_mut().map_or(Ok(()), |r| r.idle(wall_now))
    }

    /// Finishes the file; a run that sent nothing still leaves one (its metadata, no
    /// messages), started now.
    fn finish(mut self) -> Result<Summary, RecordError> {
        self.open_at(unix_now_ns())?;
        self.recorder.take().map_or_else(|| Ok(Summary::default()), Recorder::finish)
    }
}

/// The wall clock, Unix-epoch nanoseconds (0 before 1970, saturated after 2554).
#[must_use]
pub fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// What of one tick the recorder holds, by robot id.
#[derive(Default)]
struct TickCounts {
    states: BTreeSet<String>,
    commands: BTreeSet<String>,
    errors: BTreeSet<String>,
    estimates: BTreeSet<String>,
}

impl TickCounts {
    fn complete(&self, clock: &ClockTick, robots: usize, estimates: bool) -> bool {
        let controllers = usize::try_from(clock.controllers).unwrap_or(usize::MAX);
        let followers = controllers.saturating_sub(usize::from(!clock.leader_absent));
        self.states.len() >= robots
            && self.commands.len() >= controllers
            && self.errors.len() >= followers
            && (!estimates || self.estimates.len() >= followers)
    }
}

type Subscriber = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// The next sample of any of the four per-robot subscribers.
async fn next_sample([a, b, c, d]: &[Subscriber; 4]) -> zenoh::Result<zenoh::sample::Sample> {
    tokio::select! {
        s = a.recv_async() => s,
        s = b.recv_async() => s,
        s = c.recv_async() => s,
        s = d.recv_async() => s,
    }
}

fn decode<M: WireMessage>(sample: &zenoh::sample::Sample, log: &mut Throttle) -> Option<M> {
    match decode_sample::<M>(sample) {
        Ok(m) => Some(m),
        Err(e) => {
            if let Some(n) = log.allow(Instant::now()) {
                warn!(key = %sample.key_expr(), error = %e, held_back = n, "malformed sample not recorded");
            }
            None
        }
    }
}

/// An error with every cause down its chain that its own text does not already say, so
/// "I/O error from writing" ends with the operating system's "No space left on device".
fn with_causes(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let said = c.to_string();
        if !text.contains(&said) {
            text = format!("{text}: {said}");
        }
        cause = c.source();
    }
    text
}

/// Checks that the recorder can write into `dir` (a file is created, written, synced and
/// removed there), so one that cannot says so before it joins the fleet, with the path
/// and the operating system's error.
pub fn probe_writable(dir: &std::path::Path, id: &str) -> Result<()> {
    use std::io::Write;
    let probe = dir.join(format!(".{id}.write-probe"));
    let outcome = std::fs::File::create(&probe).and_then(|mut f| {
        f.write_all(b"flotilla recorder write probe\n")?;
        f.sync_all()
    });
    let _ = std::fs::remove_file(&probe);
    outcome.map_err(|e| anyhow!("cannot write recordings into {}: {e}", dir.display()))
}

/// How long the end of a run waits with no sample arriving before the file is finished.
const FINISH_QUIET: Duration = Duration::from_millis(200);

/// Joins the fleet as `role/id`: refuses to if that identity is already live, else
/// declares its liveliness token (held until dropped).
pub async fn announce(
    session: &Session,
    keys: &FleetKeys,
    role: Role,
    id: &str,
) -> Result<zenoh::liveliness::LivelinessToken> {
    crate::presence::refuse_duplicate(session, keys, role, crate::presence::Identities::These(&[id])).await?;
    liveliness_token(session, keys, role, id).await
}

/// Declares `role/id`'s liveliness token (held until dropped).
async fn liveliness_token(
    session: &Session,
    keys: &FleetKeys,
    role: Role,
    id: &str,
) -> Result<zenoh::liveliness::LivelinessToken> {
    session
        .liveliness()
        .declare_token(keys.alive(role, id))
        .await
        .map_err(|e| anyhow!("liveliness token: {e}"))
}

/// Records until the plant's last clock (or until `shutdown` resolves), then finishes the
/// file properly and returns its summary. A recording that cannot be written (a full
/// disk) is ended as far as it can be, a `recorder-failed` event says why, and the error
/// is returned.
pub async fn run<S: SampleSink>(
    session: Session,
    keys: FleetKeys,
    mut recorder: S,
    options: RecorderServiceOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<Summary> {
    let identity = [options.id.as_str()];
    if options.announce {
        crate::presence::refuse_duplicate(
            &session,
            &keys,
            options.role,
            crate::presence::Identities::These(&identity),
        )
        .await?;
    }
    // Every key it records, declared: see `wire::declare_route`.
    let robot_ids = options.robot_ids.iter().map(String::as_str);
    let kinds = ["state", "measurement", "cmd", "error", "estimate"];
    let _routes = crate::wire::declare_robot_routes(&session, &keys, robot_ids, &kinds).await?;
    // Each kind on its own key, not `robot/*/*`: a subscriber of the per-robot states would
    // make the plant send them (it sends them only while someone subscribes); the states
    // come in the plant's one `states` message a tick instead.
    let mut robots = Vec::new();
    for kind in ["cmd", "error", "estimate", "measurement"] {
        robots.push(
            session
                .declare_subscriber(keys.every_robot(kind))
                .await
                .map_err(|e| anyhow!("robot {kind} subscriber: {e}"))?,
        );
    }
    let robots: [Subscriber; 4] =
        robots.try_into().map_err(|_| anyhow!("four robot subscribers expected"))?;
    let fleet_states =
        session.declare_subscriber(keys.states()).await.map_err(|e| anyhow!("states subscriber: {e}"))?;
    let clock =
        session.declare_subscriber(keys.clock()).await.map_err(|e| anyhow!("clock subscriber: {e}"))?;
    let events =
        session.declare_subscriber(keys.events()).await.map_err(|e| anyhow!("events subscriber: {e}"))?;
    // The plant's separation of every tick: recorded, but no part of a tick's completeness
    // (a plant that does not publish it holds no tick back).
    let separation = session
        .declare_subscriber(keys.separation())
        .await
        .map_err(|e| anyhow!("separation subscriber: {e}"))?;
    let mut ack = MessagePublisher::<v1::RecorderAck>::declare(&session, keys.recorder_ack()).await?;
    // Only a recorder acknowledges ticks and tells the fleet when it fails.
    let recording = options.role == Role::Recorder;
    // A failure goes to the plant on this recorder's own key (the policy gives `events` to
    // the plant alone); the plant tells the fleet.
    let mut event_pub = match recording {
        true => Some(
            MessagePublisher::<v1::FleetEvent>::declare(&session, keys.recorder_failed(&options.id)).await?,
        ),
        false => None,
    };
    // Declared once every subscriber is: a plant that waits for this token starts no tick
    // this service would miss.
    let _token = match options.announce {
        true => Some(liveliness_token(&session, &keys, options.role, &options.id).await?),
        false => None,
    };
    info!(id = options.id, role = options.role.as_str(), "up");
    let robot_count = options.robot_ids.len();
    let mut ticks: TickAssembly<TickCounts> = TickAssembly::new(ClockRules::default(), options.run);
    let mut log = Throttle::new(Duration::from_secs(1));
    // Set by the plant's last clock: its tick, and when it came. The tick's states may
    // still be on their way (keys are not ordered with each other), so wait for them.
    let mut finishing: Option<(u64, Instant)> = None;
    let mut first_tick: Option<u64> = None;
    let mut flush = tokio::time::interval(Duration::from_millis(250));
    // When the last sample of any kind came: the run's end waits for a moment without any,
    // so samples of the last ticks still queued behind the last clock are kept (keys are
    // not ordered with each other, and a fast publisher can be ahead of this loop).
    let mut last_sample = Instant::now();
    tokio::pin!(shutdown);
    let outcome: Result<()> = loop {
        tokio::select! {
            sample = fleet_states.recv_async() => {
                let Ok(sample) = sample else { break Err(anyhow!("states subscriber closed")) };
                last_sample = Instant::now();
                let now = Instant::now();
                let Some(message) = decode::<v1::FleetState>(&sample, &mut log) else { continue };
                let tick = message.tick;
                let entries = match flotilla_proto::convert::fleet_state_entries(message) {
                    Ok(entries) => entries,
                    Err(e) => {
                        if let Some(n) = log.allow(now) {
                            warn!(error = %e, held_back = n, "malformed states not recorded");
                        }
                        continue;
                    }
                };
                if !ticks.plausible(tick) {
                    if let Some(n) = log.allow(now) {
                        warn!(tick, held_back = n, "states of a tick far from the fleet's clock not recorded");
                    }
                    continue;
                }
                let mut failed = None;
                for entry in entries {
                    let robot = entry.stamp.robot_id.to_string();
                    if !options.robot_ids.contains(&robot) {
                        if let Some(n) = log.allow(now) {
                            warn!(robot, held_back = n, "state of a robot not in the fleet not recorded");
                        }
                        continue;
                    }
                    if let Some(counts) = ticks.input(tick, now) {
                        counts.states.insert(robot.clone());
                    }
                    match recorder.record(Sample::State(&v1::RobotState::from(entry)), now) {
                        Ok(()) => {}
                        Err(e) if e.is_sample_error() => if let Some(n) = log.allow(now) {
                            error!(robot, error = %e, held_back = n, "state not recorded");
                        },
                        Err(e) => { failed = Some(e); break; }
                    }
                }
                if let Some(e) = failed {
                    break Err(anyhow!("cannot write the recording: {}", with_causes(&e)));
                }
                // The plant's own message: it vouches for the clock of its tick, held until
                // now if it came first.
                if let Some(clock) = ticks.witness(tick) {
                    if let Err(e) = recorder.record(Sample::Clock(&v1::Clock::from(clock)), now) {
                        break Err(anyhow!("cannot write the recording: {}", with_causes(&e)));
                    }
                    first_tick.get_or_insert(clock.tick);
                }
            }
            sample = next_sample(&robots) => {
                let Ok(sample) = sample else { break Err(anyhow!("robot subscriber closed")) };
                last_sample = Instant::now();
                let key = sample.key_expr().as_str();
                let Some(robot) = keys.robot_of(sample.key_expr()).map(str::to_owned) else { continue };
                let leaf = key.rsplit('/').next().unwrap_or("");
                let now = Instant::now();
                if !options.robot_ids.contains(&robot) {
                    // Not a robot of this fleet: not recorded (a flood of made-up ids would
                    // otherwise grow the file's channels without bound).
                    if let Some(n) = log.allow(now) {
                        warn!(key, held_back = n, "sample of a robot not in the fleet not recorded");
                    }
                    continue;
                }
                // A sample belongs to the run if it names the robot of its key and its tick is
                // near the fleet's clock; then it counts towards its tick.
                let mut count = |tick: u64, named: &str, set: fn(&mut TickCounts) -> &mut BTreeSet<String>| {
                    if named != robot || !ticks.plausible(tick) {
                        return false;
                    }
                    if let Some(counts) = ticks.input(tick, now) {
                        let set = set(counts);
                        set.insert(robot.clone());
                    }
                    true
                };
                let written = match leaf {
                    "cmd" => decode::<v1::VelocityCommand>(&sample, &mut log).map(|m| {
                        count(m.tick, &m.robot_id, |c| &mut c.commands).then(|| recorder.record(Sample::Command(&m), now))
                    }),
                    "error" => decode::<v1::TrackingErrorSample>(&sample, &mut log).map(|m| {
                        count(m.tick, &m.robot_id, |c| &mut c.errors).then(|| recorder.record(Sample::Error(&m), now))
                    }),
                    "estimate" => decode::<v1::Estimate>(&sample, &mut log).map(|m| {
                        count(m.tick, &m.robot_id, |c| &mut c.estimates).then(|| recorder.record(Sample::Estimate(&m), now))
                    }),
                    "measurement" => decode::<v1::Measurement>(&sample, &mut log).map(|m| {
                        (m.robot_id == robot && ticks.plausible(m.tick)).then(|| recorder.record(Sample::Measurement(&m), now))
                    }),
                    // Queryables and teleop share the robot's key space; they are not samples.
                    _ => None,
                };
                match written {
                    Some(None) => if let Some(n) = log.allow(now) {
                        warn!(key, held_back = n, "sample naming another robot than its key, or of a tick far from the fleet's clock, not recorded");
                    },
                    // A sample the recording refuses (e.g. a bad robot id) is lost alone.
                    Some(Some(Err(e))) if e.is_sample_error() => if let Some(n) = log.allow(now) {
                        error!(key, error = %e, held_back = n, "sample not recorded");
                    },
                    Some(Some(Err(e))) => break Err(anyhow!("cannot write the recording: {}", with_causes(&e))),
                    _ => {}
                }
            }
            sample = clock.recv_async() => {
                let Ok(sample) = sample else { break Err(anyhow!("clock subscriber closed")) };
                last_sample = Instant::now();
                let Some(c) = decode::<v1::Clock>(&sample, &mut log) else { continue };
                let tick = match ClockTick::try_from(c) {
                    Ok(t) => t,
                    Err(e) => {
                        if let Some(n) = log.allow(Instant::now()) {
                            warn!(error = %e, held_back = n, "malformed clock not recorded");
                        }
                        continue;
                    }
                };
                match ticks.on_clock(tick, Instant::now()) {
                    ClockVerdict::Accepted => {}
                    // A restarted plant: its first tick seen is like a join's.
                    ClockVerdict::Resynchronised => first_tick = Some(tick.tick),
                    ClockVerdict::Duplicate => continue,
                    ClockVerdict::Rejected(why) => {
                        if let Some(n) = log.allow(Instant::now()) {
                            warn!(tick = tick.tick, held_back = n, "clock not believed, not recorded: {why}");
                        }
                        continue;
                    }
                }
                // A clock held back until this one vouched for it is recorded first.
                let late = ticks.take_vouched_late();
                if let Some(held) = late.first() {
                    first_tick.get_or_insert(held.tick);
                }
                let clocks = late.into_iter().map(v1::Clock::from).chain([c]);
                if let Some(e) = clocks.into_iter().find_map(|c| recorder.record(Sample::Clock(&c), Instant::now()).err()) {
                    break Err(anyhow!("cannot write the recording: {}", with_causes(&e)));
                }
                if tick.finished {
                    finishing = Some((tick.tick, Instant::now()));
                }
                // Joining a running fleet: the first tick seen began before this
                // recorder subscribed, so it cannot be whole; acknowledge it at once.
                first_tick.get_or_insert(tick.tick);
            }
            sample = events.recv_async() => {
                let Ok(sample) = sample else { break Err(anyhow!("events subscriber closed")) };
                last_sample = Instant::now();
                if let Some(event) = decode::<v1::FleetEvent>(&sample, &mut log)
                    && let Err(e) = recorder.record(Sample::Event(&event), Instant::now())
                {
                    if e.is_sample_error() {
                        error!(error = %e, "event not recorded");
                    } else {
                        break Err(anyhow!("cannot write the recording: {}", with_causes(&e)));
                    }
                }
            }
            sample = separation.recv_async() => {
                let Ok(sample) = sample else { break Err(anyhow!("separation subscriber closed")) };
                last_sample = Instant::now();
                let now = Instant::now();
                let Some(m) = decode::<v1::Separation>(&sample, &mut log) else { continue };
                if !ticks.plausible(m.tick) {
                    if let Some(n) = log.allow(now) {
                        warn!(tick = m.tick, held_back = n, "separation of a tick far from the fleet's clock not recorded");
                    }
                    continue;
                }
                match recorder.record(Sample::Separation(&m), now) {
                    Ok(()) => {}
                    Err(e) if e.is_sample_error() => if let Some(n) = log.allow(now) {
                        error!(tick = m.tick, error = %e, held_back = n, "separation not recorded");
                    },
                    Err(e) => break Err(anyhow!("cannot write the recording: {}", with_causes(&e))),
                }
            }
            _ = flush.tick() => {
                if let Err(e) = recorder.idle(Instant::now()) {
                    break Err(anyhow!("cannot write the recording: {}", with_causes(&e)));
                }
            }
            () = &mut shutdown => { info!("stopping: finishing the file"); break Ok(()) }
        }
        if let Some((last, since)) = finishing {
            let states = ticks.inputs(last).map_or(0, |t| t.states.len());
            if (states >= robot_count && last_sample.elapsed() >= FINISH_QUIET)
                || since.elapsed() > options.ack_timeout
            {
                info!(tick = last, "run finished");
                break Ok(());
            }
        }
        // Acknowledge every complete tick, oldest first.
        while let Some(clock) = ticks.pending() {
            let k = clock.tick;
            let complete = first_tick == Some(k)
                || ticks.inputs(k).is_some_and(|c| c.complete(&clock, robot_count, options.estimates));
            let overdue = ticks.first_seen(k).is_some_and(|t| t.elapsed() > options.ack_timeout);
            if !complete && !overdue {
                break;
            }
            let lockstep = clock.mode == ClockMode::Lockstep;
            // In real time a silent controller is the plant's business (it stops the robot
            // and says so in an event); only in lockstep is an incomplete tick a loss.
            if !complete && lockstep {
                error!(
                    tick = k,
                    "tick incomplete after the timeout: acknowledged anyway; see the file's gap counts"
                );
            }
            if clock.finished {
                break;
            }
            ticks.complete(k);
            if lockstep && recording {
                let sequence = ack.take_sequence();
                ack.put(&v1::RecorderAck { recorder_id: options.id.clone(), tick: k, sequence }).await?;
            }
        }
    };
    let finished = recorder.finish();
    let failure = match (&outcome, &finished) {
        (Err(e), _) => Some(format!("{e:#}")),
        (Ok(()), Err(e)) => Some(format!("cannot finish the recording: {}", with_causes(e))),
        _ => None,
    };
    if let (Some(cause), Some(event_pub)) = (failure.as_ref(), event_pub.as_mut()) {
        // Tell the plant, which tells the fleet (and any other recorder), before leaving.
        let mut event = v1::FleetEvent::about(
            v1::FleetEventKind::RecorderFailed,
            &options.id,
            Role::Recorder.as_str(),
            cause.clone(),
        );
        event.sequence = event_pub.take_sequence();
        event.tick = ticks.pending().map_or(0, |c| c.tick);
        if let Err(e) = event_pub.put(&event).await {
            warn!(error = %e, "cannot publish the recorder-failed event");
        }
        error!(cause, "recording failed");
    }
    if let Some(cause) = failure.as_ref().filter(|_| !recording) {
        error!(cause, "live view failed");
    }
    let summary = finished.map_err(|e| anyhow!("cannot finish the recording: {}", with_causes(&e)));
    outcome?;
    let summary = summary?;
    for (topic, gaps) in summary.gaps.iter().filter(|(_, g)| **g > 0) {
        error!(topic, gaps, "samples lost");
    }
    Ok(summary)
}
