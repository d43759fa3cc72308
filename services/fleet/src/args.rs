//! The command-line shape every service shares, after zenoh's examples: a Zenoh config
//! file (json5), `--connect`, `--listen`, multicast scouting off unless asked, the fleet
//! name, and the scenario the fleet runs. Every flag has an environment override
//! (`FLOTILLA_*`). Everything is validated before a session opens.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use flotilla_core::sim::{Method, SimConfig};
use flotilla_scenario::{Scenario, presets};

use crate::keys::FleetKeys;

/// Zenoh and fleet options shared by every service.
#[derive(Debug, Clone, clap::Args)]
pub struct CommonArgs {
    /// Fleet name: every key lives under flotilla/<fleet>/.
    #[arg(long, env = "FLOTILLA_FLEET", default_value = "default")]
    pub fleet: String,
    /// Zenoh configuration file (json5); the flags below override it.
    #[arg(long, env = "FLOTILLA_ZENOH_CONFIG", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeat or comma-separate).
    #[arg(long, short = 'e', env = "FLOTILLA_CONNECT", value_delimiter = ',', value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeat or comma-separate).
    #[arg(long, short = 'l', env = "FLOTILLA_LISTEN", value_delimiter = ',', value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Turn multicast scouting on (off by default: give endpoints; Docker networks carry
    /// no multicast).
    #[arg(long, env = "FLOTILLA_MULTICAST_SCOUTING")]
    pub multicast_scouting: bool,
    /// Link lease in milliseconds: how soon a crashed peer's liveliness token disappears.
    #[arg(long, env = "FLOTILLA_LEASE_MS", default_value_t = 1000, value_name = "MS")]
    pub lease_ms: u64,
    /// Zenoh mode: `peer` (every service) or `client` (a tool outside the fleet's network
    /// that reaches it through one peer's published port, e.g. the host of a compose fleet).
    #[arg(long = "zenoh-mode", env = "FLOTILLA_ZENOH_MODE", default_value = "peer", value_enum)]
    pub zenoh_mode: ZenohMode,
}

/// How a process joins the Zenoh network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ZenohMode {
    /// A peer: listens, connects, and meets the other peers through gossip.
    #[default]
    Peer,
    /// A client: connects to the given endpoints only; the peer it reaches routes for it.
    Client,
}

fn check_endpoint(endpoint: &str) -> Result<()> {
    let Some((proto, address)) = endpoint.split_once('/') else {
        bail!("endpoint `{endpoint}` must look like tcp/HOST:PORT");
    };
    if proto.is_empty() || address.is_empty() || !address.contains(':') {
        bail!("endpoint `{endpoint}` must look like tcp/HOST:PORT");
    }
    if proto != "tcp" {
        bail!("endpoint `{endpoint}`: this build speaks tcp only");
    }
    Ok(())
}

/// True when an endpoint's host is a loopback address.
fn is_loopback(endpoint: &str) -> bool {
    let address = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    let host = address.rsplit_once(':').map_or(address, |(h, _)| h);
    host.starts_with("127.") || host == "localhost" || host == "[::1]"
}

impl CommonArgs {
    /// The fleet's key expressions.
    pub fn keys(&self) -> Result<FleetKeys> {
        FleetKeys::new(&self.fleet).map_err(anyhow::Error::msg).context("--fleet")
    }

    /// The Zenoh configuration these options describe, checked.
    pub fn zenoh_config(&self) -> Result<zenoh::Config> {
        self.keys()?;
        for e in self.connect.iter().chain(&self.listen) {
            check_endpoint(e)?;
        }
        if !(100..=600_000).contains(&self.lease_ms) {
            bail!("--lease-ms must be between 100 and 600000, got {}", self.lease_ms);
        }
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("zenoh config {}", path.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))
        };
        match self.zenoh_mode {
            ZenohMode::Peer => set(&mut config, "mode", "\"peer\"".into())?,
            ZenohMode::Client => {
                if self.connect.is_empty() {
                    bail!(
                        "--zenoh-mode client needs --connect: a client only reaches the endpoints it is given"
                    );
                }
                if !self.listen.is_empty() {
                    bail!("--listen cannot be used with --zenoh-mode client: clients do not listen");
                }
                set(&mut config, "mode", "\"client\"".into())?;
            }
        }
        if !self.connect.is_empty() {
            set(&mut config, "connect/endpoints", serde_json::to_string(&self.connect)?)?;
        }
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", serde_json::to_string(&self.listen)?)?;
        } else if self.zenoh_mode == ZenohMode::Peer
            && !self.connect.is_empty()
            && self.connect.iter().all(|e| is_loopback(e))
        {
            // A peer that only talks to loopback listens on loopback only: peers tell each
            // other their listening locators (gossip) and connect to them, and zenoh's
            // default (every interface) would send that traffic off the loopback.
            set(&mut config, "listen/endpoints", "[\"tcp/127.0.0.1:0\"]".into())?;
        }
        set(&mut config, "scouting/multicast/enabled", self.multicast_scouting.to_string())?;
        set(&mut config, "transport/link/tx/lease", self.lease_ms.to_string())?;
        set(&mut config, "transport/link/tx/keep_alive", "4".into())?;
        Ok(config)
    }

    /// Opens the Zenoh session.
    pub async fn open(&self) -> Result<zenoh::Session> {
        open(self.zenoh_config()?).await
    }
}

/// Which scenario, method, noise level and run the fleet plays.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Scenario TOML file, or `preset:NAME` for a shipped one (preset:paper-fit).
    #[arg(long, env = "FLOTILLA_SCENARIO", value_name = "FILE")]
    pub scenario: String,
    /// Control method of every follower: stable-tracking or ekf.
    #[arg(long, env = "FLOTILLA_METHOD", default_value = "stable-tracking", value_parser = parse_method)]
    pub method: Method,
    /// Index of the scenario's noise level to run.
    #[arg(long, env = "FLOTILLA_LEVEL", default_value_t = 0)]
    pub level: usize,
    /// Monte Carlo run index: selects the random streams (as `flotilla-repro` run N).
    #[arg(long, env = "FLOTILLA_RUN", default_value_t = 0)]
    pub run: u64,
}

fn parse_method(s: &str) -> Result<Method, String> {
    match s {
        "stable-tracking" => Ok(Method::StableTracking),
        "ekf" => Ok(Method::Ekf),
        other => Err(format!("unknown method `{other}`: use stable-tracking or ekf")),
    }
}

impl RunArgs {
    /// The scenario and the simulation configuration of the chosen method and level.
    pub fn load(&self) -> Result<(Scenario, SimConfig)> {
        let scenario = match self.scenario.strip_prefix("preset:") {
            Some(name) => presets::load(name).with_context(|| {
                format!("unknown preset `{name}`; presets: {}", presets::names().join(", "))
            })??,
            None => flotilla_scenario::load(std::path::Path::new(&self.scenario))?,
        };
        let levels = scenario.noise.levels.get_ref().len();
        if self.level >= levels {
            bail!("--level {} is out of range: the scenario has {levels} noise level(s)", self.level);
        }
        let config = scenario.sim_config(self.method, self.level)?;
        Ok((scenario, config))
    }
}

/// Logs to stderr, filtered by `RUST_LOG` (default `info`).
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn"));
    // Colours only on a terminal: container logs and test captures stay plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .try_init();
}

/// Runs a service: `validate` checks the configuration before any session opens (a bad
/// configuration exits with status 2 and the field named), then `serve` runs on a
/// multi-thread runtime until it returns or SIGINT / SIGTERM arrives (status 0: the
/// session closes and the peer's liveliness token goes with it).
pub fn service_main<C, F, Fut>(validate: impl FnOnce() -> Result<C>, serve: F) -> std::process::ExitCode
where
    F: FnOnce(C) -> Fut,
    Fut: std::future::Future<Output = Result<()>>,
{
    init_tracing();
    let config = match validate() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e:#}");
            return std::process::ExitCode::from(2);
        }
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the runtime: {e}");
            return std::process::ExitCode::FAILURE;
        }
    };
    let outcome = runtime.block_on(async move {
        let mut terminate = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        tokio::select! {
            result = serve(config) => result,
            _ = tokio::signal::ctrl_c() => { tracing::info!("interrupted"); Ok(()) }
            _ = terminate.recv() => { tracing::info!("terminated"); Ok(()) }
        }
    });
    exit_code(outcome)
}

/// The exit status of a service's outcome: 0; 2 for a refusal to start because its
/// identity is already live in the fleet; 1 for any other failure.
#[must_use]
pub fn exit_code(outcome: Result<()>) -> std::process::ExitCode {
    match outcome {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<crate::presence::DuplicatePeer>().is_some() {
                std::process::ExitCode::from(2)
            } else {
                std::process::ExitCode::FAILURE
            }
        }
    }
}

/// Opens a Zenoh session from a checked configuration.
pub async fn open(config: zenoh::Config) -> Result<zenoh::Session> {
    zenoh::open(config).await.map_err(|e| anyhow::anyhow!("cannot open zenoh session: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(connect: &[&str]) -> CommonArgs {
        CommonArgs {
            fleet: "t".into(),
            zenoh_config: None,
            connect: connect.iter().map(|s| (*s).to_owned()).collect(),
            listen: vec![],
            multicast_scouting: false,
            lease_ms: 1000,
            zenoh_mode: ZenohMode::Peer,
        }
    }

    #[test]
    fn endpoints_are_checked_before_opening() {
        assert!(args(&["tcp/127.0.0.1:7447"]).zenoh_config().is_ok());
        let err = args(&["127.0.0.1:7447"]).zenoh_config().unwrap_err().to_string();
        assert!(err.contains("must look like tcp/HOST:PORT"), "{err}");
        let err = args(&["udp/127.0.0.1:7447"]).zenoh_config().unwrap_err().to_string();
        assert!(err.contains("tcp only"), "{err}");
        let mut a = args(&[]);
        a.fleet = "bad/name".into();
        assert!(a.zenoh_config().is_err());
    }

    #[test]
    fn clients_connect_and_do_not_listen() {
        let mut a = args(&["tcp/127.0.0.1:7447"]);
        a.zenoh_mode = ZenohMode::Client;
        assert!(a.zenoh_config().is_ok());
        a.listen = vec!["tcp/127.0.0.1:0".into()];
        assert!(a.zenoh_config().unwrap_err().to_string().contains("clients do not listen"));
        let mut a = args(&[]);
        a.zenoh_mode = ZenohMode::Client;
        assert!(a.zenoh_config().unwrap_err().to_string().contains("needs --connect"));
    }

    #[test]
    fn run_args_check_the_level() {
        let r = RunArgs { scenario: "preset:paper-fit".into(), method: Method::Ekf, level: 5, run: 0 };
        assert!(r.load().unwrap_err().to_string().contains("out of range"));
        let r = RunArgs { level: 1, ..r };
        assert!(r.load().is_ok());
    }
}
