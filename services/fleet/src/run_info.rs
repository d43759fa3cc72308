//! What run a fleet plays, as the plant says it: the queryable `flotilla/<fleet>/run`
//! (JSON, so a stock Zenoh client reads it: `z_get -s 'flotilla/demo/run'`).
//!
//! The plant answers the fleet, the scenario (its name, where it came from, its TOML text
//! and the text's SHA-256), the method, noise level and run index, the clock mode, the
//! ticks it plays, the step and the seed. A recorder or the live analysis asks for it
//! before it joins ([`fetch`]), validates every field ([`FleetRun::parse`]: the answer may
//! be forged or garbage), and refuses to start when a run flag it was given disagrees
//! ([`FleetRun::check`], [`RunMismatch`]): scenarios are compared by content, so
//! `preset:paper-fit` and a copy of its file are the same scenario.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use flotilla_core::sim::{Method, SimConfig};
use flotilla_proto::ClockMode;
use flotilla_scenario::{Scenario, presets};
use serde::Serialize;
use serde_json::{Map, Value};
use thiserror::Error;
use tracing::{info, warn};
use zenoh::Session;

use crate::keys::FleetKeys;

/// The version of the answer's shape; an answer of another version is refused.
pub const FORMAT_VERSION: u64 = 1;

/// The largest scenario text a run description carries (and a plant publishes).
pub const MAX_SCENARIO_BYTES: usize = 1 << 20;

/// The largest answer read at all: the scenario text, JSON-escaped, and the other fields.
pub const MAX_ANSWER_BYTES: usize = 8 << 20;

/// The longest `scenario_source` accepted.
const MAX_SOURCE_BYTES: usize = 4096;

/// A scenario as read from a `--scenario` argument: a file, or `preset:NAME`.
#[derive(Debug, Clone)]
pub struct ScenarioSource {
    /// The argument as given (`preset:paper-fit`, or a path).
    pub source: String,
    /// The TOML text.
    pub text: String,
    /// The text, parsed and validated.
    pub scenario: Scenario,
}

impl ScenarioSource {
    /// Reads and parses the scenario named by a `--scenario` argument.
    pub fn read(arg: &str) -> Result<Self> {
        let text = match arg.strip_prefix("preset:") {
            Some(name) => presets::text(name)
                .with_context(|| {
                    format!("unknown preset `{name}`; presets: {}", presets::names().join(", "))
                })?
                .to_owned(),
            None => {
                let path = std::path::Path::new(arg);
                let len = match std::fs::metadata(path) {
                    Ok(m) => m.len(),
                    Err(e) => {
                        return Err(match preset_meant(path) {
                            Some(name) => anyhow::anyhow!(
                                "{arg}: cannot read: {e}; `{name}` is the name of a shipped preset: give \
                                 --scenario preset:{name} (flotilla up: --preset {name})"
                            ),
                            None => anyhow::anyhow!("{arg}: cannot read: {e}"),
                        });
                    }
                };
                if len > MAX_SCENARIO_BYTES as u64 {
                    bail!("{arg}: {len} bytes; a scenario file is at most {MAX_SCENARIO_BYTES} bytes");
                }
                std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{arg}: cannot read: {e}"))?
            }
        };
        if text.len() > MAX_SCENARIO_BYTES {
            bail!("{arg}: {} bytes; a scenario file is at most {MAX_SCENARIO_BYTES} bytes", text.len());
        }
        let scenario = flotilla_scenario::parse(&text, arg)?;
        Ok(Self { source: arg.to_owned(), text, scenario })
    }

    /// The text's SHA-256, lowercase hex.
    #[must_use]
    pub fn sha256(&self) -> String {
        sha256_hex(self.text.as_bytes())
    }
}

/// The preset a missing scenario file most likely meant: `paper-fit`, `paper-fit.toml` or
/// `scenarios/paper-fit.toml` given where no such file is.
fn preset_meant(path: &std::path::Path) -> Option<&'static str> {
    if path.exists() {
        return None;
    }
    let stem = path.file_stem()?.to_str()?;
    presets::names().into_iter().find(|n| *n == stem)
}

/// `lockstep` or `real-time`.
#[must_use]
pub fn mode_name(mode: ClockMode) -> &'static str {
    match mode {
        ClockMode::Lockstep => "lockstep",
        ClockMode::RealTime => "real-time",
    }
}

/// The run a plant plays: the payload of `flotilla/<fleet>/run`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunDescription {
    /// [`FORMAT_VERSION`].
    pub format_version: u64,
    /// The fleet's name.
    pub fleet: String,
    /// The scenario's name (its `name` field).
    pub scenario: String,
    /// The plant's `--scenario` argument: `preset:NAME` or a path on the plant's host.
    pub scenario_source: String,
    /// SHA-256 of the scenario text, lowercase hex.
    pub scenario_sha256: String,
    /// The scenario's TOML text, at most [`MAX_SCENARIO_BYTES`].
    pub scenario_toml: String,
    /// `stable-tracking` or `ekf`.
    pub method: Method,
    /// Index of the scenario's noise level.
    pub level: usize,
    /// Monte Carlo run index.
    pub run: u64,
    /// `lockstep` or `real-time`.
    pub mode: ClockMode,
    /// Ticks the plant plays (0: until stopped).
    pub total_ticks: u64,
    /// Step, seconds.
    pub dt: f64,
    /// The scenario's seed.
    pub seed: u64,
}

impl RunDescription {
    /// The description of `source` played with `method` at noise level `level`, run
    /// `run`, `total_ticks` ticks in `mode` by fleet `keys`; checked as a reader checks it.
    pub fn new(
        keys: &FleetKeys,
        source: &ScenarioSource,
        method: Method,
        level: usize,
        run: u64,
        mode: ClockMode,
        total_ticks: u64,
    ) -> Result<Self> {
        let description = Self {
            format_version: FORMAT_VERSION,
            fleet: keys.fleet().to_owned(),
            scenario: source.scenario.name.clone(),
            scenario_source: source.source.clone(),
            scenario_sha256: source.sha256(),
            scenario_toml: source.text.clone(),
            method,
            level,
            run,
            mode,
            total_ticks,
            dt: source.scenario.dt.get(),
            seed: source.scenario.seed,
        };
        // What the plant publishes, its readers accept.
        FleetRun::parse(&description.to_json()?, keys.fleet()).context("the run description")?;
        Ok(description)
    }

    /// The JSON payload.
    pub fn to_json(&self) -> Result<Vec<u8>> {
        serde_json::to_vec(self).context("the run description as JSON")
    }
}

/// A run description that cannot be believed, and why.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("invalid run description: {0}")]
pub struct InvalidRun(pub String);

/// A run description, validated, with its scenario parsed and the simulation it plays.
#[derive(Debug, Clone)]
pub struct FleetRun {
    /// The description as answered.
    pub description: RunDescription,
    /// Its scenario, parsed.
    pub scenario: Scenario,
    /// The simulation of its method and level.
    pub config: SimConfig,
}

fn field<'v>(map: &'v Map<String, Value>, name: &str) -> Result<&'v Value, InvalidRun> {
    map.get(name).ok_or_else(|| InvalidRun(format!("field `{name}` is missing")))
}

fn string_field<'v>(map: &'v Map<String, Value>, name: &str) -> Result<&'v str, InvalidRun> {
    field(map, name)?.as_str().ok_or_else(|| InvalidRun(format!("field `{name}` must be a string")))
}

fn u64_field(map: &Map<String, Value>, name: &str) -> Result<u64, InvalidRun> {
    field(map, name)?
        .as_u64()
        .ok_or_else(|| InvalidRun(format!("field `{name}` must be a whole number from 0 to {}", u64::MAX)))
}

/// A short text of an untrusted value for an error message.
fn shown(s: &str) -> String {
    let mut out: String = s.chars().take(40).flat_map(char::escape_debug).collect();
    if s.chars().count() > 40 {
        out.push('…');
    }
    out
}

impl FleetRun {
    /// Parses and validates the answer of fleet `fleet`'s plant. Every field is checked:
    /// its type and range, the scenario text (size, TOML, digest), and that the fields
    /// agree with the scenario (name, seed, dt, level, method).
    pub fn parse(bytes: &[u8], fleet: &str) -> Result<Self, InvalidRun> {
        if bytes.len() > MAX_ANSWER_BYTES {
            return Err(InvalidRun(format!(
                "the answer is {} bytes; at most {MAX_ANSWER_BYTES} are read",
                bytes.len()
            )));
        }
        let value: Value =
            serde_json::from_slice(bytes).map_err(|e| InvalidRun(format!("the answer is not JSON: {e}")))?;
        let Value::Object(map) = value else {
            return Err(InvalidRun("the answer must be a JSON object".to_owned()));
        };
        let version = u64_field(&map, "format_version")?;
        if version != FORMAT_VERSION {
            return Err(InvalidRun(format!(
                "format_version {version} is not understood (this build reads {FORMAT_VERSION})"
            )));
        }
        let answered_fleet = string_field(&map, "fleet")?;
        if answered_fleet != fleet {
            return Err(InvalidRun(format!("it describes fleet `{}`, not `{fleet}`", shown(answered_fleet))));
        }
        let toml = string_field(&map, "scenario_toml")?;
        if toml.len() > MAX_SCENARIO_BYTES {
            return Err(InvalidRun(format!(
                "scenario_toml is {} bytes; at most {MAX_SCENARIO_BYTES}",
                toml.len()
            )));
        }
        let digest = string_field(&map, "scenario_sha256")?;
        if digest.len() != 64 || !digest.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)) {
            return Err(InvalidRun("scenario_sha256 must be 64 lowercase hex digits".to_owned()));
        }
        let actual = sha256_hex(toml.as_bytes());
        if digest != actual {
            return Err(InvalidRun(format!(
                "scenario_sha256 {digest} is not the digest of scenario_toml ({actual})"
            )));
        }
        let source = string_field(&map, "scenario_source")?;
        if source.is_empty() || source.len() > MAX_SOURCE_BYTES || source.chars().any(char::is_control) {
            return Err(InvalidRun(format!(
                "scenario_source must be 1-{MAX_SOURCE_BYTES} bytes without control characters"
            )));
        }
        let scenario = flotilla_scenario::parse(toml, "the fleet's scenario")
            .map_err(|e| InvalidRun(format!("scenario_toml: {e}")))?;
        let name = string_field(&map, "scenario")?;
        if name != scenario.name {
            return Err(InvalidRun(format!(
                "scenario `{}` is not the name in scenario_toml (`{}`)",
                shown(name),
                scenario.name
            )));
        }
        let method = match string_field(&map, "method")? {
            "stable-tracking" => Method::StableTracking,
            "ekf" => Method::Ekf,
            other => {
                return Err(InvalidRun(format!(
                    "unknown method `{}`: expected stable-tracking or ekf",
                    shown(other)
                )));
            }
        };
        let mode = match string_field(&map, "mode")? {
            "lockstep" => ClockMode::Lockstep,
            "real-time" => ClockMode::RealTime,
            other => {
                return Err(InvalidRun(format!(
                    "unknown mode `{}`: expected lockstep or real-time",
                    shown(other)
                )));
            }
        };
        let levels = scenario.noise.levels.get_ref().len();
        let level = u64_field(&map, "level")?;
        let level = usize::try_from(level).ok().filter(|l| *l < levels).ok_or_else(|| {
            InvalidRun(format!("level {level} is out of range: the scenario has {levels} noise level(s)"))
        })?;
        let run = u64_field(&map, "run")?;
        let total_ticks = u64_field(&map, "total_ticks")?;
        let seed = u64_field(&map, "seed")?;
        if seed != scenario.seed {
            return Err(InvalidRun(format!("seed {seed} is not the scenario's ({})", scenario.seed)));
        }
        // JSON has no NaN or infinity, but a number may still be absurd; and it must be
        // the scenario's step (to the last bits a decimal text may lose).
        let dt = field(&map, "dt")?.as_f64().filter(|d| d.is_finite() && *d > 0.0).ok_or_else(|| {
            InvalidRun("field `dt` must be a positive, finite number of seconds".to_owned())
        })?;
        let step = scenario.dt.get();
        if (dt - step).abs() > 1e-12 * step {
            return Err(InvalidRun(format!("dt {dt} s is not the scenario's step ({step} s)")));
        }
        let config = scenario.sim_config(method, level).map_err(|e| {
            InvalidRun(format!("the scenario cannot play {} at level {level}: {e}", method.as_str()))
        })?;
        let description = RunDescription {
            format_version: version,
            fleet: answered_fleet.to_owned(),
            scenario: name.to_owned(),
            scenario_source: source.to_owned(),
            scenario_sha256: actual,
            scenario_toml: toml.to_owned(),
            method,
            level,
            run,
            mode,
            total_ticks,
            dt: step,
            seed,
        };
        Ok(Self { description, scenario, config })
    }

    /// The run's label for figures and answers: everything but the scenario text.
    #[must_use]
    pub fn label(&self) -> RunLabel {
        let d = &self.description;
        let noise = self.scenario.noise.levels.get_ref().get(d.level).copied();
        RunLabel {
            fleet: d.fleet.clone(),
            scenario: d.scenario.clone(),
            scenario_source: d.scenario_source.clone(),
            scenario_sha256: d.scenario_sha256.clone(),
            method: d.method,
            level: d.level,
            sigma_v: noise.map(|n| n.sigma_v.get()),
            sigma_omega: noise.map(|n| n.sigma_omega.get()),
            run: d.run,
            mode: d.mode,
            total_ticks: d.total_ticks,
            dt: d.dt,
            seed: d.seed,
        }
    }

    /// A name for the scenario's attachment: `NAME.toml` for `preset:NAME`, else the
    /// source's file name, if it is a plain one (`scenario.toml` otherwise).
    #[must_use]
    pub fn scenario_file_name(&self) -> String {
        let source = &self.description.scenario_source;
        let name = match source.strip_prefix("preset:") {
            Some(preset) => format!("{preset}.toml"),
            None => source.rsplit(['/', '\\']).next().unwrap_or_default().to_owned(),
        };
        let plain = !name.is_empty()
            && name.len() <= 128
            && !name.starts_with('.')
            && name.bytes().all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b));
        if plain { name } else { "scenario.toml".to_owned() }
    }

    /// Fails with [`RunMismatch`] when a run flag given disagrees with this run, naming
    /// every one that does.
    pub fn check(&self, asked: &AskedRun) -> Result<(), RunMismatch> {
        let d = &self.description;
        let fleet = &d.fleet;
        let mut differences = Vec::new();
        if let Some((s, from)) = &asked.scenario
            && s.scenario != self.scenario
        {
            let theirs = &d.scenario_sha256[..12];
            let ours = s.sha256();
            let ours = &ours[..12];
            differences.push(if s.scenario.name == d.scenario {
                format!(
                    "the fleet `{fleet}` runs another scenario `{}` (sha256 {theirs}…) than {} ({from}; also named `{}`, sha256 {ours}…); drop the flag or give the fleet's scenario",
                    d.scenario, s.source, s.scenario.name
                )
            } else {
                format!(
                    "the fleet `{fleet}` runs scenario `{}` (sha256 {theirs}…), not `{}` from {} ({from}, sha256 {ours}…); drop the flag or give the fleet's scenario",
                    d.scenario, s.scenario.name, s.source
                )
            });
        }
        if let Some((method, from)) = &asked.method
            && *method != d.method
        {
            differences.push(format!(
                "the fleet `{fleet}` runs method {}, not {} ({from}); drop the flag or give --method {}",
                d.method.as_str(),
                method.as_str(),
                d.method.as_str()
            ));
        }
        if let Some((level, from)) = &asked.level
            && *level != d.level
        {
            differences.push(format!(
                "the fleet `{fleet}` runs noise level {}, not {level} ({from}); drop the flag or give --level {}",
                d.level, d.level
            ));
        }
        if let Some((run, from)) = &asked.run
            && *run != d.run
        {
            differences.push(format!(
                "the fleet `{fleet}` runs run {}, not {run} ({from}); drop the flag or give --run {}",
                d.run, d.run
            ));
        }
        if differences.is_empty() { Ok(()) } else { Err(RunMismatch { fleet: fleet.clone(), differences }) }
    }
}

/// The run flags a peer was given, each with where it came from (`--method`, or the
/// environment variable that set it), to check against the fleet's.
#[derive(Debug, Clone, Default)]
pub struct AskedRun {
    /// `--scenario`, read.
    pub scenario: Option<(ScenarioSource, String)>,
    /// `--method`.
    pub method: Option<(Method, String)>,
    /// `--level`.
    pub level: Option<(usize, String)>,
    /// `--run`.
    pub run: Option<(u64, String)>,
}

/// A peer's run flags disagree with the run its fleet plays: it must not join.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{}", differences.join("; "))]
pub struct RunMismatch {
    /// The fleet.
    pub fleet: String,
    /// Each flag that disagrees, in words.
    pub differences: Vec<String>,
}

/// The run a fleet plays, without the scenario text: how the live analysis labels its
/// figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunLabel {
    /// The fleet.
    pub fleet: String,
    /// The scenario's name.
    pub scenario: String,
    /// The plant's `--scenario` argument.
    pub scenario_source: String,
    /// SHA-256 of the scenario text.
    pub scenario_sha256: String,
    /// `stable-tracking` or `ekf`.
    pub method: Method,
    /// Noise level index.
    pub level: usize,
    /// σ on v at that level, m/s.
    pub sigma_v: Option<f64>,
    /// σ on ω at that level, rad/s.
    pub sigma_omega: Option<f64>,
    /// Run index.
    pub run: u64,
    /// `lockstep` or `real-time`.
    pub mode: ClockMode,
    /// Ticks played (0: until stopped).
    pub total_ticks: u64,
    /// Step, seconds.
    pub dt: f64,
    /// Seed.
    pub seed: u64,
}

/// No plant described the fleet's run in time.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error(
    "no plant of fleet `{fleet}` described its run on {key} within {} s (--start-timeout): is that fleet's plant running and reachable (--connect)?{}",
    waited.as_secs(),
    invalid.as_ref().map_or_else(String::new, |why| format!(" The only answers were refused: {why}"))
)]
pub struct PlantUnavailable {
    /// The fleet.
    pub fleet: String,
    /// The key asked.
    pub key: String,
    /// How long it waited.
    pub waited: Duration,
    /// Why the last answer that came was refused, if any came.
    pub invalid: Option<String>,
}

/// Answers `run` with `description` until the returned queryable is dropped: what a
/// stand-in for the plant (a benchmark or a test playing the fleet) declares, so recorders
/// and the live analysis join it as they join a plant.
pub async fn declare_queryable(
    session: &Session,
    keys: &FleetKeys,
    description: &RunDescription,
) -> Result<zenoh::query::Queryable<()>> {
    use zenoh::Wait;
    let answer = zenoh::bytes::ZBytes::from(description.to_json()?);
    session
        .declare_queryable(keys.run())
        .callback(move |query| {
            let sent = query
                .reply(query.key_expr().clone(), answer.clone())
                .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
                .wait();
            if let Err(e) = sent {
                warn!(error = %e, "reply failed");
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("run queryable: {e}"))
}

/// How long one `get` waits for the plant's answer.
const ASK_TIMEOUT: Duration = Duration::from_secs(1);
/// The pause between two asks.
const BETWEEN_ASKS: Duration = Duration::from_millis(200);
/// How often the wait is logged.
const WAIT_LOG: Duration = Duration::from_secs(5);

/// Asks fleet `keys`'s plant what run it plays, again and again for up to `timeout`,
/// logging that it waits; every answer is validated ([`FleetRun::parse`]) and the first
/// valid one is returned. An answer that is refused is logged and the asking goes on (a
/// forger may answer beside the real plant).
pub async fn fetch(
    session: &Session,
    keys: &FleetKeys,
    timeout: Duration,
) -> Result<FleetRun, PlantUnavailable> {
    let key = keys.run();
    let fleet = keys.fleet();
    let started = Instant::now();
    let deadline = started + timeout;
    let mut last_log: Option<Instant> = None;
    let mut invalid: Option<String> = None;
    loop {
        let now = Instant::now();
        let remaining = deadline.saturating_duration_since(now);
        if remaining.is_zero() {
            return Err(PlantUnavailable { fleet: fleet.to_owned(), key, waited: timeout, invalid });
        }
        let asked = session
            .get(&key)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(ASK_TIMEOUT.min(remaining))
            .await;
        match asked {
            Ok(replies) => {
                while let Ok(reply) = replies.recv_async().await {
                    let outcome = match reply.result() {
                        Ok(sample) => {
                            FleetRun::parse(&sample.payload().to_bytes(), fleet).map_err(|e| e.to_string())
                        }
                        Err(e) => Err(format!(
                            "an error reply: {}",
                            shown(&e.payload().try_to_string().unwrap_or_default())
                        )),
                    };
                    match outcome {
                        Ok(run) => {
                            info!(
                                fleet,
                                scenario = run.description.scenario,
                                method = run.description.method.as_str(),
                                level = run.description.level,
                                run = run.description.run,
                                mode = mode_name(run.description.mode),
                                "the fleet's run"
                            );
                            return Ok(run);
                        }
                        Err(why) => {
                            warn!(key, "answer refused: {why}");
                            invalid = Some(why);
                        }
                    }
                }
            }
            Err(e) => warn!(key, error = %e, "cannot ask for the fleet's run"),
        }
        if last_log.is_none_or(|t| t.elapsed() >= WAIT_LOG) {
            info!(
                fleet,
                key,
                waited_s = started.elapsed().as_secs(),
                "waiting for the plant of fleet `{fleet}`"
            );
            last_log = Some(Instant::now());
        }
        tokio::time::sleep(BETWEEN_ASKS.min(deadline.saturating_duration_since(Instant::now()))).await;
    }
}

/// SHA-256 of `data`, lowercase hex.
#[must_use]
pub fn sha256_hex(data: &[u8]) -> String {
    use sha2::Digest;
    use std::fmt::Write;
    sha2::Sha256::digest(data).iter().fold(String::with_capacity(64), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys() -> FleetKeys {
        FleetKeys::new("demo").unwrap()
    }

    fn description(method: Method) -> RunDescription {
        let source = ScenarioSource::read("preset:paper-fit").unwrap();
        RunDescription::new(&keys(), &source, method, 1, 3, ClockMode::Lockstep, 300).unwrap()
    }

    /// The JSON of a description with one field replaced (or removed, for `None`).
    fn with(field: &str, value: Option<Value>) -> Vec<u8> {
        let mut v = serde_json::to_value(description(Method::Ekf)).unwrap();
        let map = v.as_object_mut().unwrap();
        match value {
            Some(value) => map.insert(field.to_owned(), value),
            None => map.remove(field),
        };
        serde_json::to_vec(&v).unwrap()
    }

    fn refusal(bytes: &[u8]) -> String {
        FleetRun::parse(bytes, "demo").unwrap_err().to_string()
    }

    #[test]
    fn sha256_matches_the_standard_vectors() {
        assert_eq!(sha256_hex(b""), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
        assert_eq!(sha256_hex(b"abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
        assert_eq!(
            sha256_hex(b"abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq"),
            "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1"
        );
        let million = vec![b'a'; 1_000_000];
        assert_eq!(sha256_hex(&million), "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
        // Lengths around the padding boundaries (Python's hashlib).
        for (n, digest) in [
            (55, "9f4390f8d30c2dd92ec9f095b65e2b9ae9b0a925a5258e241c9f1e910f734318"),
            (56, "b35439a4ac6f0948b6d6f9e3c6af0f5f590ce20f1bde7090ef7970686ec6738a"),
            (63, "7d3e74a05d7db15bce4ad9ec0658ea98e3f06eeecf16b4c6fff2da457ddc2f34"),
            (64, "ffe054fe7ae0cb6dc65c3af9b61d5209f439851db43d0ba5997337df154668eb"),
            (65, "635361c48bb9eab14198e76ea8ab7f1a41685d6ad62aa9146d301d4f17eb0ae0"),
            (119, "31eba51c313a5c08226adf18d4a359cfdfd8d2e816b13f4af952f7ea6584dcfb"),
            (120, "2f3d335432c70b580af0e8e1b3674a7c020d683aa5f73aaaedfdc55af904c21c"),
        ] {
            assert_eq!(sha256_hex(&vec![b'a'; n]), digest, "{n} bytes");
        }
        // What `sha256sum scenarios/paper-fit.toml` says is what the plant publishes.
        let source = ScenarioSource::read("preset:paper-fit").unwrap();
        assert_eq!(source.sha256(), sha256_hex(presets::text("paper-fit").unwrap().as_bytes()));
    }

    #[test]
    fn a_description_round_trips() {
        let d = description(Method::Ekf);
        let run = FleetRun::parse(&d.to_json().unwrap(), "demo").unwrap();
        assert_eq!(run.description, d);
        assert_eq!(run.scenario.name, "paper-fit");
        assert_eq!(run.config.dt, d.dt);
        assert_eq!(run.scenario_file_name(), "paper-fit.toml");
        let json: Value = serde_json::from_slice(&d.to_json().unwrap()).unwrap();
        assert_eq!(json["method"], "ekf");
        assert_eq!(json["mode"], "lockstep");
        assert_eq!(json["fleet"], "demo");
        assert_eq!(json["level"], 1);
        assert_eq!(json["run"], 3);
        assert_eq!(json["total_ticks"], 300);
        let label = serde_json::to_value(run.label()).unwrap();
        assert_eq!(label["method"], "ekf");
        assert!(label.get("scenario_toml").is_none());
        assert!(label["sigma_v"].as_f64().is_some());
    }

    #[test]
    fn garbage_is_refused_precisely() {
        assert!(refusal(b"").contains("not JSON"));
        assert!(refusal(b"\xff\xfe garbage").contains("not JSON"));
        assert!(refusal(b"[1, 2]").contains("JSON object"));
        assert!(refusal(b"{}").contains("field `format_version` is missing"));
        assert!(refusal(&with("format_version", Some(2.into()))).contains("format_version 2"));
        assert!(refusal(&with("fleet", Some("other".into()))).contains("fleet `other`, not `demo`"));
        assert!(refusal(&with("scenario_toml", None)).contains("`scenario_toml` is missing"));
        assert!(refusal(&with("level", Some((-1).into()))).contains("`level` must be a whole number"));
        assert!(refusal(&with("level", Some(9.into()))).contains("level 9 is out of range"));
        assert!(refusal(&with("run", Some(Value::Null))).contains("`run` must be a whole number"));
        assert!(refusal(&with("seed", Some(7.into()))).contains("seed 7 is not the scenario's"));
        assert!(refusal(&with("scenario", Some("x".into()))).contains("scenario `x` is not the name"));
        assert!(refusal(&with("scenario_sha256", Some("zz".into()))).contains("64 lowercase hex"));
        assert!(refusal(&with("scenario_sha256", Some("0".repeat(64).into()))).contains("is not the digest"));
        assert!(refusal(&with("scenario_source", Some("a\nb".into()))).contains("control characters"));
        assert!(refusal(&with("mode", Some("fast".into()))).contains("unknown mode `fast`"));
        // A forged text whose digest fits but that is not a scenario.
        let mut v = serde_json::to_value(description(Method::Ekf)).unwrap();
        v["scenario_toml"] = "not = [toml".into();
        v["scenario_sha256"] = sha256_hex(b"not = [toml").into();
        assert!(
            refusal(&serde_json::to_vec(&v).unwrap()).starts_with("invalid run description: scenario_toml:")
        );
    }

    #[test]
    fn an_unknown_method_is_refused() {
        let e = refusal(&with("method", Some("pid".into())));
        assert!(e.contains("unknown method `pid`: expected stable-tracking or ekf"), "{e}");
        let e = refusal(&with("method", Some(1.into())));
        assert!(e.contains("`method` must be a string"), "{e}");
    }

    #[test]
    fn a_non_finite_or_wrong_dt_is_refused() {
        // JSON has no NaN: a forger's `NaN` token is not JSON at all.
        let text = String::from_utf8(with("dt", Some(0.01.into()))).unwrap().replace("0.01", "NaN");
        assert!(refusal(text.as_bytes()).contains("not JSON"));
        for bad in [Value::Null, "0.01".into(), (-0.01).into(), 0.0.into(), Value::from(1e308)] {
            let e = refusal(&with("dt", Some(bad.clone())));
            assert!(e.contains("positive, finite") || e.contains("not the scenario's step"), "{bad}: {e}");
        }
        let e = refusal(&with("dt", Some(0.02.into())));
        assert!(e.contains("dt 0.02 s is not the scenario's step"), "{e}");
        // A number too large for f64 is not JSON serde accepts either.
        let text =
            String::from_utf8(with("dt", Some(1.5.into()))).unwrap().replace("\"dt\":1.5", "\"dt\":1e999");
        assert!(refusal(text.as_bytes()).contains("not JSON"));
    }

    #[test]
    fn huge_answers_are_refused_before_parsing() {
        let huge = vec![b' '; MAX_ANSWER_BYTES + 1];
        assert!(refusal(&huge).contains("at most"));
        let toml = format!("# {}\n{}", "x".repeat(MAX_SCENARIO_BYTES), presets::text("paper-fit").unwrap());
        let mut v = serde_json::to_value(description(Method::Ekf)).unwrap();
        v["scenario_sha256"] = sha256_hex(toml.as_bytes()).into();
        v["scenario_toml"] = toml.into();
        let e = refusal(&serde_json::to_vec(&v).unwrap());
        assert!(e.contains("scenario_toml is") && e.contains("at most 1048576"), "{e}");
    }

    #[test]
    fn flags_are_checked_by_content() {
        let run = FleetRun::parse(&description(Method::Ekf).to_json().unwrap(), "demo").unwrap();
        assert!(run.check(&AskedRun::default()).is_ok());
        // A copy of the preset's file, with a comment: the same scenario.
        let dir = tempfile_dir("flags");
        let copy = dir.join("copy.toml");
        std::fs::write(&copy, format!("# a copy\n{}", presets::text("paper-fit").unwrap())).unwrap();
        let same = AskedRun {
            scenario: Some((ScenarioSource::read(copy.to_str().unwrap()).unwrap(), "--scenario".into())),
            method: Some((Method::Ekf, "--method".into())),
            level: Some((1, "--level".into())),
            run: Some((3, "--run".into())),
        };
        assert!(run.check(&same).is_ok());
        let e = run
            .check(&AskedRun {
                method: Some((Method::StableTracking, "--method".into())),
                ..AskedRun::default()
            })
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "the fleet `demo` runs method ekf, not stable-tracking (--method); drop the flag or give --method ekf"
        );
        let other = ScenarioSource::read("preset:paper-printed").unwrap();
        let e = run
            .check(&AskedRun {
                scenario: Some((other, "--scenario".into())),
                level: Some((0, "FLOTILLA_LEVEL".into())),
                ..AskedRun::default()
            })
            .unwrap_err();
        assert_eq!(e.differences.len(), 2, "{e}");
        let e = e.to_string();
        assert!(
            e.contains("runs scenario `paper-fit`")
                && e.contains("not `paper-printed` from preset:paper-printed"),
            "{e}"
        );
        assert!(e.contains("noise level 1, not 0 (FLOTILLA_LEVEL)"), "{e}");
        // Same name, other content.
        let edited = dir.join("edited.toml");
        let text = presets::text("paper-fit").unwrap().replacen("seed =", "seed = 1 #", 1);
        std::fs::write(&edited, text).unwrap();
        let e = run
            .check(&AskedRun {
                scenario: Some((
                    ScenarioSource::read(edited.to_str().unwrap()).unwrap(),
                    "--scenario".into(),
                )),
                ..AskedRun::default()
            })
            .unwrap_err()
            .to_string();
        assert!(e.contains("another scenario `paper-fit`") && e.contains("also named `paper-fit`"), "{e}");
        let _ = std::fs::remove_dir_all(dir);
    }

    fn tempfile_dir(test: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("flotilla-run-info-{test}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn attachment_names_are_plain() {
        let mut run = FleetRun::parse(&description(Method::Ekf).to_json().unwrap(), "demo").unwrap();
        for (source, name) in [
            ("/etc/flotilla/scenarios/formation-change.toml", "formation-change.toml"),
            ("C:\\s\\a.toml", "a.toml"),
            ("../..", "scenario.toml"),
            ("dir/", "scenario.toml"),
            ("we ird.toml", "scenario.toml"),
        ] {
            run.description.scenario_source = source.to_owned();
            assert_eq!(run.scenario_file_name(), name, "{source}");
        }
    }

    #[test]
    fn an_oversized_scenario_file_is_not_read() {
        let dir = tempfile_dir("oversized");
        let big = dir.join("big.toml");
        std::fs::write(&big, vec![b'#'; MAX_SCENARIO_BYTES + 1]).unwrap();
        let e = ScenarioSource::read(big.to_str().unwrap()).unwrap_err().to_string();
        assert!(e.contains("at most 1048576 bytes"), "{e}");
        let e = ScenarioSource::read("preset:nope").unwrap_err().to_string();
        assert!(e.contains("unknown preset `nope`"), "{e}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn mutated_answers_never_panic() {
        let good = description(Method::Ekf).to_json().unwrap();
        let mut rng = flotilla_testkit::FuzzRng::new(10);
        let mut accepted = 0;
        for _ in 0..300 {
            let input = flotilla_testkit::mutate(&mut rng, &good);
            if FleetRun::parse(&input, "demo").is_ok() {
                accepted += 1;
            }
        }
        // Most mutations break the JSON, the digest or a field; none panics.
        assert!(accepted < 300);
    }
}
