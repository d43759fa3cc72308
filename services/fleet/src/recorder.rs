//! The recorder: a peer that writes every sample of a running fleet to MCAP (through
//! `flotilla-record`), and in lockstep acknowledges each tick once it holds all of it, so
//! the plant never runs ahead of the file.
//!
//! A tick `k` is complete when the recorder has the plant's clock for `k`, every robot's
//! state, a command from each of the `controllers` the clock says the plant waits for, an
//! error sample from each of those that are followers, and (EKF) their estimates. If a
//! tick stays incomplete for longer than the acknowledgement timeout (a controller died
//! mid-tick), the recorder acknowledges it anyway and logs what was missing; the file's
//! gap counts (from sequence numbers) say what was lost.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant, SystemTime};

use anyhow::{Result, anyhow};
use flotilla_proto::{WireMessage, v1};
use flotilla_record::{RecordError, Recorder, Sample, Summary};
use tracing::{error, info, warn};
use zenoh::Session;

use crate::keys::{FleetKeys, Role};
use crate::wire::{MessagePublisher, decode_sample};

/// How the recorder runs.
#[derive(Debug, Clone)]
pub struct RecorderServiceOptions {
    /// The recorder's id in its liveliness token and acknowledgements.
    pub id: String,
    /// Robots of the fleet (every state of a tick is expected).
    pub robots: usize,
    /// Whether followers publish estimates (EKF).
    pub estimates: bool,
    /// Acknowledge an incomplete tick after this long anyway.
    pub ack_timeout: Duration,
}

/// Opens the recording for a run that started at the given Unix-epoch nanoseconds.
pub type OpenRecording = Box<dyn FnOnce(u64) -> Result<Recorder, RecordError> + Send>;

/// The recording the service writes to: open from the start when the run's start is
/// given, or opened at the first sample otherwise.
pub struct Recording {
    recorder: Option<Recorder>,
    open: Option<OpenRecording>,
}

impl Recording {
    /// A recording already open (its run start was given).
    #[must_use]
    pub fn open(recorder: Recorder) -> Self {
        Self { recorder: Some(recorder), open: None }
    }

    /// A recording opened at the first sample, with the run's start put where that
    /// sample says: the wall clock then, minus its simulated time. A recorder that joins
    /// a running real-time fleet (or is restarted in one) so stamps log times on the wall
    /// clock, as every other file of the run, not ahead of it by the time it missed.
    #[must_use]
    pub fn at_first_sample(open: OpenRecording) -> Self {
        Self { recorder: None, open: Some(open) }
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
            self.recorder = Some(open(run_start_ns)?);
        }
        self.recorder.as_mut().ok_or_else(|| RecordError::InvalidOptions {
            option: "recording",
            reason: "a recording that failed to open cannot be written".into(),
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

fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

struct TickCounts {
    clock: Option<v1::Clock>,
    states: BTreeSet<String>,
    commands: BTreeSet<String>,
    errors: BTreeSet<String>,
    estimates: BTreeSet<String>,
    /// When the first sample of the tick arrived.
    first_seen: Instant,
}

/// The counts of `tick`, created on its first sample.
fn tick_entry(ticks: &mut BTreeMap<u64, TickCounts>, tick: u64) -> &mut TickCounts {
    ticks.entry(tick).or_insert_with(|| TickCounts {
        clock: None,
        states: BTreeSet::new(),
        commands: BTreeSet::new(),
        errors: BTreeSet::new(),
        estimates: BTreeSet::new(),
        first_seen: Instant::now(),
    })
}

impl TickCounts {
    fn complete(&self, robots: usize, estimates: bool) -> bool {
        let Some(clock) = &self.clock else { return false };
        let controllers = clock.controllers as usize;
        let followers = controllers.saturating_sub(usize::from(!clock.leader_absent));
        self.states.len() >= robots
            && self.commands.len() >= controllers
            && self.errors.len() >= followers
            && (!estimates || self.estimates.len() >= followers)
    }
}

fn decode<M: WireMessage>(sample: &zenoh::sample::Sample) -> Option<M> {
    match decode_sample::<M>(sample) {
        Ok(m) => Some(m),
        Err(e) => {
            warn!(key = %sample.key_expr(), error = %e, "malformed sample not recorded");
            None
        }
    }
}

/// Records until the plant's last clock (or until `shutdown` resolves), then finishes the
/// file properly and returns its summary.
pub async fn run(
    session: Session,
    keys: FleetKeys,
    mut recorder: Recording,
    options: RecorderServiceOptions,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<Summary> {
    let robots = session
        .declare_subscriber(format!("{}/robot/*/*", keys.root()))
        .await
        .map_err(|e| anyhow!("robot subscriber: {e}"))?;
    let clock =
        session.declare_subscriber(keys.clock()).await.map_err(|e| anyhow!("clock subscriber: {e}"))?;
    let events =
        session.declare_subscriber(keys.events()).await.map_err(|e| anyhow!("events subscriber: {e}"))?;
    let mut ack = MessagePublisher::<v1::RecorderAck>::declare(&session, keys.recorder_ack()).await?;
    let _token = session
        .liveliness()
        .declare_token(keys.alive(Role::Recorder, &options.id))
        .await
        .map_err(|e| anyhow!("liveliness token: {e}"))?;
    info!(id = options.id, "recorder up");
    let mut ticks: BTreeMap<u64, TickCounts> = BTreeMap::new();
    // Set by the plant's last clock: its tick, and when it came. The tick's states may
    // still be on their way (keys are not ordered with each other), so wait for them.
    let mut finishing: Option<(u64, Instant)> = None;
    let mut first_tick: Option<u64> = None;
    let mut flush = tokio::time::interval(Duration::from_millis(250));
    tokio::pin!(shutdown);
    let outcome: Result<()> = loop {
        tokio::select! {
            sample = robots.recv_async() => {
                let Ok(sample) = sample else { break Err(anyhow!("robot subscriber closed")) };
                let key = sample.key_expr().as_str();
                let Some(robot) = keys.robot_of(sample.key_expr()).map(str::to_owned) else { continue };
                let leaf = key.rsplit('/').next().unwrap_or("");
                let now = Instant::now();
                let written = match leaf {
                    "state" => decode::<v1::RobotState>(&sample).map(|m| {
                        tick_entry(&mut ticks, m.tick).states.insert(robot.clone());
                        recorder.record(Sample::State(&m), now)
                    }),
                    "cmd" => decode::<v1::VelocityCommand>(&sample).map(|m| {
                        tick_entry(&mut ticks, m.tick).commands.insert(robot.clone());
                        recorder.record(Sample::Command(&m), now)
                    }),
                    "error" => decode::<v1::TrackingErrorSample>(&sample).map(|m| {
                        tick_entry(&mut ticks, m.tick).errors.insert(robot.clone());
                        recorder.record(Sample::Error(&m), now)
                    }),
                    "estimate" => decode::<v1::Estimate>(&sample).map(|m| {
                        tick_entry(&mut ticks, m.tick).estimates.insert(robot.clone());
                        recorder.record(Sample::Estimate(&m), now)
                    }),
                    "measurement" => decode::<v1::Measurement>(&sample).map(|m| recorder.record(Sample::Measurement(&m), now)),
                    // Queryables and teleop share the robot's key space; they are not samples.
                    _ => None,
                };
                match written {
                    // A sample the recording refuses (e.g. a bad robot id) is lost alone.
                    Some(Err(e)) if e.is_sample_error() => error!(key, error = %e, "sample not recorded"),
                    Some(Err(e)) => break Err(anyhow!("cannot write the recording: {e}")),
                    _ => {}
                }
            }
            sample = clock.recv_async() => {
                let Ok(sample) = sample else { break Err(anyhow!("clock subscriber closed")) };
                if let Some(c) = decode::<v1::Clock>(&sample) {
                    if let Err(e) = recorder.record(Sample::Clock(&c), Instant::now()) {
                        break Err(anyhow!("cannot write the recording: {e}"));
                    }
                    if c.finished {
                        finishing = Some((c.tick, Instant::now()));
                    }
                    // Joining a running fleet: the first tick seen began before this
                    // recorder subscribed, so it cannot be whole; acknowledge it at once.
                    first_tick.get_or_insert(c.tick);
                    tick_entry(&mut ticks, c.tick).clock = Some(c);
                }
            }
            sample = events.recv_async() => {
                let Ok(sample) = sample else { break Err(anyhow!("events subscriber closed")) };
                if let Some(event) = decode::<v1::FleetEvent>(&sample)
                    && let Err(e) = recorder.record(Sample::Event(&event), Instant::now())
                {
                    if e.is_sample_error() {
                        error!(error = %e, "event not recorded");
                    } else {
                        break Err(anyhow!("cannot write the recording: {e}"));
                    }
                }
            }
            _ = flush.tick() => {
                if let Err(e) = recorder.idle(Instant::now()) {
                    break Err(anyhow!("cannot write the recording: {e}"));
                }
            }
            () = &mut shutdown => { info!("stopping: finishing the file"); break Ok(()) }
        }
        if let Some((last, since)) = finishing {
            let states = ticks.get(&last).map_or(0, |t| t.states.len());
            if states >= options.robots || since.elapsed() > options.ack_timeout {
                info!(tick = last, "run finished");
                break Ok(());
            }
        }
        // Acknowledge every complete tick, oldest first.
        while let Some((&k, counts)) = ticks.iter().next() {
            let joined_here = first_tick == Some(k);
            let complete = counts.complete(options.robots, options.estimates) || joined_here;
            let overdue = counts.first_seen.elapsed() > options.ack_timeout;
            if !complete && !overdue {
                break;
            }
            let Some(clock) = counts.clock.as_ref() else {
                // Samples of a tick whose clock never came (it was published before this
                // recorder joined): nobody waits for an acknowledgement of it.
                ticks.remove(&k);
                continue;
            };
            let lockstep = clock.mode == v1::ClockMode::Lockstep as i32;
            // In real time a silent controller is the plant's business (it stops the robot
            // and says so in an event); only in lockstep is an incomplete tick a loss.
            if !complete && lockstep {
                error!(
                    tick = k,
                    "tick incomplete after the timeout: acknowledged anyway; see the file's gap counts"
                );
            }
            if lockstep {
                let sequence = ack.take_sequence();
                ack.put(&v1::RecorderAck { recorder_id: options.id.clone(), tick: k, sequence }).await?;
            }
            ticks.remove(&k);
        }
    };
    let summary = recorder.finish().map_err(|e| anyhow!("cannot finish the recording: {e}"))?;
    for (topic, gaps) in summary.gaps.iter().filter(|(_, g)| **g > 0) {
        error!(topic, gaps, "samples lost");
    }
    outcome.map(|()| summary)
}
