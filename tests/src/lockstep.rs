//! What a lockstep run must equal: the in-process simulation (`FleetSim`) of the same
//! scenario, method, noise level, run and number of ticks, compared bit for bit with what
//! the distributed fleet published (seen live) or recorded (read back from its MCAP file).

use std::collections::BTreeMap;
use std::path::Path;

use flotilla_core::control::ErrorPosture;
use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, Method, RobotState};
use flotilla_proto::{Stamped, TrackingError};

/// Samples of a run by (tick, robot): each state with its sequence number, each error.
#[derive(Debug, Default)]
pub struct Samples {
    /// Every robot's state per tick, with the plant's sequence number.
    pub states: BTreeMap<(u64, String), (u64, RobotState)>,
    /// Every follower's error posture per tick.
    pub errors: BTreeMap<(u64, String), ErrorPosture>,
}

impl Samples {
    /// Keeps a state sample.
    pub fn state(&mut self, sample: Stamped<RobotState>) {
        let key = (sample.stamp.tick, sample.stamp.robot_id.to_string());
        self.states.insert(key, (sample.stamp.sequence, sample.value));
    }

    /// Keeps an error sample.
    pub fn error(&mut self, sample: &Stamped<TrackingError>) {
        self.errors.insert((sample.stamp.tick, sample.stamp.robot_id.to_string()), sample.value.error);
    }

    /// Every state and error sample of the recording `path`, read with the analysis
    /// service's MCAP reader.
    ///
    /// # Panics
    /// When the file cannot be read, or is cut short.
    #[must_use]
    pub fn recorded(path: &Path) -> Self {
        struct Keep(Samples);
        impl flotilla_analysis::Visitor for Keep {
            fn error(&mut self, sample: &Stamped<TrackingError>) {
                self.0.error(sample);
            }
            fn state(&mut self, sample: &Stamped<RobotState>) {
                self.0.state(sample.clone());
            }
        }
        let mut keep = Keep(Samples::default());
        let summary = flotilla_analysis::read_recording(path, &mut keep)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(summary.truncated.is_none(), "{}: {:?}", path.display(), summary.truncated);
        keep.0
    }
}

/// Every state and error sample a fleet publishes, kept as they arrive (for a comparison
/// with [`Expected`] once the run is over).
pub struct LiveSamples {
    /// What has arrived.
    pub samples: std::sync::Arc<std::sync::Mutex<Samples>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _routes: Vec<zenoh::key_expr::KeyExpr<'static>>,
}

impl LiveSamples {
    /// Subscribes `session` to every state and error sample of fleet `keys`, whose robots
    /// are `robots` (their keys declared, as the fleet's own services do:
    /// `wire::declare_route`).
    ///
    /// # Panics
    /// When a subscription fails, or a sample does not decode.
    pub async fn subscribe<'r>(
        session: &zenoh::Session,
        keys: &flotilla_fleet::FleetKeys,
        robots: impl IntoIterator<Item = &'r str>,
    ) -> Self {
        use flotilla_fleet::wire::decode_sample;
        use flotilla_proto::v1;
        let routes = flotilla_fleet::wire::declare_robot_routes(session, keys, robots, &["state", "error"])
            .await
            .unwrap_or_else(|e| panic!("declare routes: {e}"));
        let samples: std::sync::Arc<std::sync::Mutex<Samples>> = std::sync::Arc::default();
        let s = std::sync::Arc::clone(&samples);
        let states = session
            .declare_subscriber(keys.every_robot("state"))
            .callback(move |sample| {
                let m = decode_sample::<v1::RobotState>(&sample).unwrap_or_else(|e| panic!("state: {e}"));
                let state = Stamped::<RobotState>::try_from(m).unwrap_or_else(|e| panic!("state: {e}"));
                s.lock().unwrap_or_else(std::sync::PoisonError::into_inner).state(state);
            })
            .await
            .unwrap_or_else(|e| panic!("state subscriber: {e}"));
        let e = std::sync::Arc::clone(&samples);
        let errors = session
            .declare_subscriber(keys.every_robot("error"))
            .callback(move |sample| {
                let m = decode_sample::<v1::TrackingErrorSample>(&sample)
                    .unwrap_or_else(|e| panic!("error: {e}"));
                let error = Stamped::<TrackingError>::try_from(m).unwrap_or_else(|e| panic!("error: {e}"));
                e.lock().unwrap_or_else(std::sync::PoisonError::into_inner).error(&error);
            })
            .await
            .unwrap_or_else(|e| panic!("error subscriber: {e}"));
        Self { samples, _subscribers: vec![states, errors], _routes: routes }
    }
}

/// The in-process run a lockstep fleet must equal.
pub struct Expected {
    /// The robots, leader first.
    pub ids: Vec<String>,
    /// Every robot's state at ticks 0..=ticks.
    pub states: Vec<Vec<RobotState>>,
    /// Every follower's error at ticks 0..ticks.
    pub errors: Vec<Vec<ErrorPosture>>,
}

impl Expected {
    /// Runs preset `preset` in-process for `ticks` ticks.
    ///
    /// # Panics
    /// When the preset is unknown or does not configure.
    #[must_use]
    pub fn simulate(preset: &str, method: Method, level: usize, run: u64, ticks: u64) -> Self {
        let scenario = flotilla_scenario::presets::load(preset).unwrap().unwrap();
        let mut config = scenario.sim_config(method, level).unwrap();
        config.ticks = ticks;
        let ids: Vec<String> = config.formation.robots().map(ToString::to_string).collect();
        let mut states: Vec<Vec<RobotState>> = Vec::new();
        let mut errors: Vec<Vec<ErrorPosture>> = Vec::new();
        let mut sim = FleetSim::new(&config, &SeedTree::new(scenario.seed), run).unwrap();
        sim.run(&mut |_: u64, s: &[RobotState], f: &[FollowerSample]| {
            states.push(s.to_vec());
            errors.push(f.iter().map(|x| x.error).collect());
        });
        states.push(sim.states().to_vec());
        Self { ids, states, errors }
    }

    /// Asserts that `got` holds every state and error sample of this run, bit for bit, and
    /// nothing else; names what is missing (first robots and ticks) when it is short.
    ///
    /// # Panics
    /// On the first difference.
    pub fn assert_equal(&self, got: &Samples) {
        let want_states = self.states.len() * self.ids.len();
        if got.states.len() != want_states {
            let mut missing = Vec::new();
            for (k, _) in self.states.iter().enumerate() {
                for id in &self.ids {
                    if !got.states.contains_key(&(k as u64, id.clone())) {
                        missing.push(format!("{id}@{k}"));
                    }
                }
            }
            missing.truncate(12);
            panic!("{} of {want_states} states; first missing: {missing:?}", got.states.len());
        }
        assert_eq!(got.errors.len(), self.errors.len() * (self.ids.len() - 1), "every error sample");
        let bits = |s: &RobotState| {
            [s.pose.x, s.pose.y, s.pose.theta, s.velocity.v, s.velocity.omega].map(f64::to_bits)
        };
        for (k, tick_states) in self.states.iter().enumerate() {
            for (r, id) in self.ids.iter().enumerate() {
                let (seq, state) = &got.states[&(k as u64, id.clone())];
                assert_eq!(*seq, k as u64, "sequence of {id} at tick {k}");
                assert_eq!(
                    bits(state),
                    bits(&tick_states[r]),
                    "state of {id} at tick {k}: {state:?} vs {:?}",
                    tick_states[r]
                );
            }
        }
        for (k, tick_errors) in self.errors.iter().enumerate() {
            for (i, id) in self.ids[1..].iter().enumerate() {
                let e = got.errors[&(k as u64, id.clone())];
                let want = tick_errors[i];
                assert_eq!(
                    [e.x, e.y, e.theta].map(f64::to_bits),
                    [want.x, want.y, want.theta].map(f64::to_bits),
                    "error of {id} at tick {k}: {e:?} vs {want:?}"
                );
            }
        }
    }
}
