//! The command-line shape every service shares, after zenoh's examples: a Zenoh config
//! file (json5), `--connect`, `--listen`, multicast scouting off unless asked, the fleet
//! name, and the scenario the fleet runs. Every flag has an environment override
//! (`FLOTILLA_*`). Everything is validated before a session opens.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use flotilla_core::sim::{Method, SimConfig};
use flotilla_scenario::Scenario;

use crate::keys::FleetKeys;
use crate::security::Identity;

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
    /// The fleet's PKI folder (`flotilla pki init`): its CA, this peer's certificate and
    /// key, and the fleet's access-control policy. Every link is then mutual TLS.
    #[arg(long, env = "FLOTILLA_PKI", value_name = "DIR")]
    pub pki: Option<PathBuf>,
    /// Plain TCP without authentication or access control: any process that reaches a
    /// port joins the fleet with every right. For development only.
    #[arg(long, env = "FLOTILLA_INSECURE", conflicts_with = "pki")]
    pub insecure: bool,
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

/// The scheme of a fleet's secure links when none is named: mutual TLS over QUIC. zenoh's
/// TLS-over-TCP link reads and writes one rustls stream from two tasks at once
/// (eclipse-zenoh/zenoh#2557): under load it corrupts records, drops links and has aborted
/// processes; its QUIC link (quinn) keeps the two directions apart. `tls/` stays accepted.
pub const SECURE_SCHEME: &str = SecureTransport::Quic.scheme();

/// The schemes a secure fleet speaks: both mutual TLS with the fleet's certificates.
const SECURE_SCHEMES: [&str; 2] = ["quic", "tls"];

/// What a secure fleet's mutual TLS runs on (`flotilla up --transport`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum SecureTransport {
    /// QUIC (UDP): `quic/HOST:PORT`.
    #[default]
    Quic,
    /// TCP: `tls/HOST:PORT`; faster in lockstep here, but see eclipse-zenoh/zenoh#2557.
    Tls,
}

impl SecureTransport {
    /// The endpoint scheme.
    #[must_use]
    pub const fn scheme(self) -> &'static str {
        match self {
            Self::Quic => "quic",
            Self::Tls => "tls",
        }
    }
}

fn check_endpoint(endpoint: &str, secure: bool) -> Result<()> {
    let shape = if secure { "quic/HOST:PORT or tls/HOST:PORT" } else { "tcp/HOST:PORT" };
    let Some((proto, address)) = endpoint.split_once('/') else {
        bail!("endpoint `{endpoint}` must look like {shape}");
    };
    if proto.is_empty() || address.is_empty() || !address.contains(':') {
        bail!("endpoint `{endpoint}` must look like {shape}");
    }
    match (proto, secure) {
        ("tcp", false) => Ok(()),
        (p, true) if SECURE_SCHEMES.contains(&p) => Ok(()),
        ("tcp", true) => bail!(
            "endpoint `{endpoint}` is plain TCP: the fleet speaks mutual TLS ({SECURE_SCHEME}/{address}); plain \
             TCP only with --insecure"
        ),
        (p, false) if SECURE_SCHEMES.contains(&p) => {
            bail!("endpoint `{endpoint}` is mutual TLS, but --insecure speaks plain TCP (tcp/{address})")
        }
        _ => bail!("endpoint `{endpoint}`: this build speaks {shape} only"),
    }
}

/// The scheme of `endpoint` (`quic` of `quic/HOST:PORT`).
pub fn scheme_of(endpoint: &str) -> &str {
    endpoint.split_once('/').map_or("", |(scheme, _)| scheme)
}

/// Binds `port` of 127.0.0.1 in the transport `scheme` runs on (UDP for QUIC, TCP
/// otherwise) and lets it go: the port when nothing held it (for 0, a free one), the
/// bind's error (`AddrInUse`) when something did.
pub fn bind_loopback_port(port: u16, scheme: &str) -> std::io::Result<u16> {
    if scheme == "quic" {
        std::net::UdpSocket::bind(("127.0.0.1", port))?.local_addr().map(|a| a.port())
    } else {
        std::net::TcpListener::bind(("127.0.0.1", port))?.local_addr().map(|a| a.port())
    }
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

    /// The Zenoh configuration these options describe for a peer of identity `who`,
    /// checked: mutual TLS with `who`'s certificate and the fleet's access-control policy
    /// from `--pki`, or plain TCP with `--insecure`.
    pub fn zenoh_config(&self, who: &Identity) -> Result<zenoh::Config> {
        self.keys()?;
        let local = local_pki_dir(&self.fleet);
        let pki = match (&self.pki, self.insecure) {
            (Some(dir), false) => Some(Pki::open(dir, &self.fleet, who)?),
            (None, true) => None,
            (Some(_), true) => bail!("--pki and --insecure exclude each other"),
            // The PKI a running `flotilla up` of this fleet made for its run.
            (None, false) if local.is_dir() => Some(Pki::open(&local, &self.fleet, who)?),
            (None, false) => bail!(
                "no --pki: give the fleet's PKI folder (made by `flotilla pki init`; `flotilla up` makes one in \
                 {} for its run), or --insecure for plain TCP without authentication (development only)",
                local.display()
            ),
        };
        let secure = pki.is_some();
        for e in self.connect.iter().chain(&self.listen) {
            check_endpoint(e, secure)?;
        }
        if !(100..=600_000).contains(&self.lease_ms) {
            bail!("--lease-ms must be between 100 and 600000, got {}", self.lease_ms);
        }
        let mut config = match &self.zenoh_config {
            // Read here, so a missing file is named with its OS cause, and parsed from text,
            // so zenoh's message carries no path from inside the zenoh crate.
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| anyhow::anyhow!("--zenoh-config {}: {e}", path.display()))?;
                zenoh::Config::from_json5(&text).map_err(|e| {
                    anyhow::anyhow!(
                        "--zenoh-config {}: {}",
                        path.display(),
                        without_source_location(&e.to_string())
                    )
                })?
            }
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config.insert_json5(key, &value).map_err(|e| {
                anyhow::anyhow!("zenoh config {key} = {value}: {}", without_source_location(&e.to_string()))
            })
        };
        if self.zenoh_config.is_none() {
            // Opening a link gives up after 3 s, not zenoh's 10: a QUIC dial to a peer that
            // has gone (gossip still names it) gets no refusal over UDP and waits the whole
            // timeout, and a closing session waits for that dial: every process of a
            // stopping fleet took 10 s to exit. A handshake here takes milliseconds.
            set(&mut config, "transport/unicast/open_timeout", "3000".into())?;
        }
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
        // A loopback listener speaks what this peer dials.
        let scheme = match self.connect.first() {
            Some(endpoint) => scheme_of(endpoint),
            None if secure => SECURE_SCHEME,
            None => "tcp",
        };
        if !self.listen.is_empty() {
            set(&mut config, "listen/endpoints", serde_json::to_string(&self.listen)?)?;
        } else if self.zenoh_mode == ZenohMode::Peer
            && !self.connect.is_empty()
            && self.connect.iter().all(|e| is_loopback(e))
        {
            // A peer that only talks to loopback listens on loopback only: peers tell each
            // other their listening locators (gossip) and connect to them, and zenoh's
            // default (every interface) would send that traffic off the loopback.
            set(&mut config, "listen/endpoints", format!("[\"{scheme}/127.0.0.1:0\"]"))?;
        } else if self.zenoh_mode == ZenohMode::Peer {
            // Nothing listens on every interface unless asked (zenoh's default would, in
            // plain TCP even in a TLS fleet): give --listen where peers must reach this one.
            set(&mut config, "listen/endpoints", "[]".into())?;
        }
        match &pki {
            Some(pki) => {
                for (key, file) in [
                    ("root_ca_certificate", &pki.ca),
                    ("listen_certificate", &pki.certificate),
                    ("listen_private_key", &pki.key),
                    ("connect_certificate", &pki.certificate),
                    ("connect_private_key", &pki.key),
                ] {
                    set(&mut config, &format!("transport/link/tls/{key}"), serde_json::to_string(file)?)?;
                }
                set(&mut config, "transport/link/tls/enable_mtls", "true".into())?;
                // Peers dial the addresses gossip gives them, not host names: who is at the
                // other end is proven by the fleet's CA and named by the common name.
                set(&mut config, "transport/link/tls/verify_name_on_connect", "false".into())?;
                // Every peer of the fleet enforces the policy on what it receives. An
                // operator's tool, and any Zenoh client, serves no one: it takes what the
                // peer it reaches forwards (whose own check let it in), so a client of the
                // plant sees the fleet.
                if who.role() != crate::security::Role::Operator && self.zenoh_mode == ZenohMode::Peer {
                    set(&mut config, "access_control", pki.policy.clone())?;
                }
            }
            None => tracing::warn!(
                "--insecure: plain TCP without authentication or access control; any process that reaches \
                 a port of this fleet joins it with every right"
            ),
        }
        set(&mut config, "scouting/multicast/enabled", self.multicast_scouting.to_string())?;
        set(&mut config, "transport/link/tx/lease", self.lease_ms.to_string())?;
        set(&mut config, "transport/link/tx/keep_alive", "4".into())?;
        Ok(config)
    }

    /// Opens the Zenoh session as `who`.
    pub async fn open(&self, who: &Identity) -> Result<zenoh::Session> {
        open(self.zenoh_config(who)?).await
    }
}

/// Where `flotilla up` puts the throwaway PKI of a local fleet's run, and where every
/// command of that fleet looks when given neither `--pki` nor `--insecure`.
#[must_use]
pub fn local_pki_dir(fleet: &str) -> PathBuf {
    std::env::temp_dir().join(format!("flotilla-{fleet}-pki"))
}

/// The files of one identity in a fleet's PKI folder, checked to be there.
struct Pki {
    ca: String,
    certificate: String,
    key: String,
    /// The access-control block, as JSON text.
    policy: String,
}

impl Pki {
    fn open(dir: &std::path::Path, fleet: &str, who: &Identity) -> Result<Self> {
        let layout = crate::security::Layout::new(dir);
        let file = |path: PathBuf, what: &str| -> Result<String> {
            std::fs::metadata(&path)
                .map_err(|e| anyhow::anyhow!("--pki {}: {what} {}: {e}", dir.display(), path.display()))?;
            Ok(path.display().to_string())
        };
        let ca = file(layout.ca_certificate(), "the fleet's CA certificate")?;
        let certificate = file(layout.certificate(who), &format!("the certificate of {who}"))?;
        let key = file(layout.private_key(who), &format!("the key of {who}"))?;
        let policy_path = layout.access_control();
        let policy = std::fs::read_to_string(&policy_path).map_err(|e| {
            anyhow::anyhow!(
                "--pki {}: the fleet's access-control policy {}: {e} (made by `flotilla pki init`)",
                dir.display(),
                policy_path.display()
            )
        })?;
        let value: serde_json::Value = serde_json::from_str(&policy)
            .map_err(|e| anyhow::anyhow!("--pki {}: {}: {e}", dir.display(), policy_path.display()))?;
        let fleet_cn = crate::security::common_name(fleet, &Identity::plant());
        if !policy.contains(&fleet_cn) {
            bail!("--pki {}: its policy is not fleet `{fleet}`'s (no {fleet_cn} in it)", dir.display());
        }
        Ok(Self { ca, certificate, key, policy: value.to_string() })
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
        let (source, config) = self.load_source()?;
        Ok((source.scenario, config))
    }

    /// [`RunArgs::load`], keeping the scenario's text (what the plant describes its run with).
    pub fn load_source(&self) -> Result<(crate::run_info::ScenarioSource, SimConfig)> {
        let source = crate::run_info::ScenarioSource::read(&self.scenario)?;
        let levels = source.scenario.noise.levels.get_ref().len();
        if self.level >= levels {
            bail!("--level {} is out of range: the scenario has {levels} noise level(s)", self.level);
        }
        let config = source.scenario.sim_config(self.method, self.level)?;
        Ok((source, config))
    }
}

/// Zenoh's error text without the `at <file>.rs:<line>.` it appends (a place inside the
/// zenoh crate, which tells an operator nothing).
#[must_use]
pub fn without_source_location(text: &str) -> String {
    let mut out = text.to_owned();
    while let Some(at) = out.find(" at ") {
        let rest = &out[at + 4..];
        let end = rest.find(|c: char| c.is_whitespace()).unwrap_or(rest.len());
        let place = rest[..end].trim_end_matches('.');
        let is_source_place = place
            .rsplit_once(':')
            .is_some_and(|(file, line)| file.ends_with(".rs") && line.chars().all(|c| c.is_ascii_digit()));
        if !is_source_place {
            break;
        }
        out.replace_range(at..at + 4 + end, "");
    }
    out
}

/// An error and its causes, each once: `{e:#}` prints every source after its message, and
/// a message that already embeds its source (`cannot read x: No such file`) would name
/// the cause twice.
#[must_use]
pub fn error_text(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let part = without_source_location(&cause.to_string());
        if part.is_empty() || text.contains(&part) {
            continue;
        }
        if !text.is_empty() {
            text.push_str(": ");
        }
        text.push_str(&part);
    }
    text
}

/// Logs to stderr, filtered by `RUST_LOG` (default `info`, zenoh's own warnings included:
/// a service's stderr is its log).
pub fn init_tracing() {
    init_tracing_with("info,zenoh=warn");
}

/// What a long-running service does first in `main`, before any thread starts (the
/// allocator's arenas are made with the threads): the allocator set to give freed memory
/// back ([`crate::memory`]), then the service's logs ([`init_tracing`]).
pub fn init_service_process() {
    let allocator = crate::memory::bound_allocator_retention();
    init_tracing();
    match allocator {
        crate::memory::AllocatorTuning::Applied { arena_max, mmap_threshold } => {
            tracing::debug!(arena_max, mmap_threshold, "allocator set to give freed memory back");
        }
        crate::memory::AllocatorTuning::Unchanged(why) => {
            tracing::info!("allocator's defaults kept: {why}");
        }
    }
}

/// Logs of an operator's command: its stderr is the terminal, so zenoh's messages stay out
/// unless asked for (`-v`: zenoh's warnings, `-vv`: debug); `RUST_LOG` overrides.
pub fn init_cli_tracing(verbose: u8) {
    init_tracing_with(match verbose {
        0 => "info,zenoh=off",
        1 => "info,zenoh=warn",
        _ => "debug",
    });
}

fn init_tracing_with(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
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
    init_service_process();
    let config = match validate() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {}", error_text(&e));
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
        use tokio::signal::unix::{SignalKind, signal};
        let mut terminate = signal(SignalKind::terminate())?;
        // A closed terminal (or `flotilla up` going away) sends SIGHUP: leave as cleanly.
        let mut hangup = signal(SignalKind::hangup())?;
        tokio::select! {
            result = serve(config) => result,
            _ = tokio::signal::ctrl_c() => { tracing::info!("interrupted"); Ok(()) }
            _ = terminate.recv() => { tracing::info!("terminated"); Ok(()) }
            _ = hangup.recv() => { tracing::info!("hung up"); Ok(()) }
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
            eprintln!("error: {}", error_text(&e));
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
    zenoh::open(config).await.map_err(|e| {
        anyhow::anyhow!("cannot open zenoh session: {}", without_source_location(&e.to_string()))
    })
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
            pki: None,
            insecure: true,
        }
    }

    fn who() -> Identity {
        Identity::operator()
    }

    #[test]
    fn endpoints_are_checked_before_opening() {
        assert!(args(&["tcp/127.0.0.1:7447"]).zenoh_config(&who()).is_ok());
        let err = args(&["127.0.0.1:7447"]).zenoh_config(&who()).unwrap_err().to_string();
        assert!(err.contains("must look like tcp/HOST:PORT"), "{err}");
        let err = args(&["udp/127.0.0.1:7447"]).zenoh_config(&who()).unwrap_err().to_string();
        assert!(err.contains("speaks tcp/HOST:PORT only"), "{err}");
        for secure in ["tls/127.0.0.1:7447", "quic/127.0.0.1:7447"] {
            let err = args(&[secure]).zenoh_config(&who()).unwrap_err().to_string();
            assert!(err.contains("--insecure speaks plain TCP"), "{err}");
        }
        let mut a = args(&["tcp/127.0.0.1:7447"]);
        a.insecure = false;
        a.fleet = format!("no-pki-{}", std::process::id());
        let err = a.zenoh_config(&who()).unwrap_err().to_string();
        assert!(err.contains("no --pki") && err.contains("--insecure"), "{err}");
        let mut a = args(&[]);
        a.fleet = "bad/name".into();
        assert!(a.zenoh_config(&who()).is_err());
    }

    #[test]
    fn a_port_is_taken_in_its_own_transport() {
        let udp = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = udp.local_addr().unwrap().port();
        assert!(bind_loopback_port(port, "quic").is_err());
        assert_ne!(bind_loopback_port(0, "quic").unwrap(), 0);
        let tcp = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = tcp.local_addr().unwrap().port();
        assert!(bind_loopback_port(port, "tls").is_err());
        assert_eq!(scheme_of("quic/127.0.0.1:1"), "quic");
        assert_eq!(scheme_of("nothing"), "");
    }

    #[test]
    fn clients_connect_and_do_not_listen() {
        let mut a = args(&["tcp/127.0.0.1:7447"]);
        a.zenoh_mode = ZenohMode::Client;
        assert!(a.zenoh_config(&who()).is_ok());
        a.listen = vec!["tcp/127.0.0.1:0".into()];
        assert!(a.zenoh_config(&who()).unwrap_err().to_string().contains("clients do not listen"));
        let mut a = args(&[]);
        a.zenoh_mode = ZenohMode::Client;
        assert!(a.zenoh_config(&who()).unwrap_err().to_string().contains("needs --connect"));
    }

    #[test]
    fn each_cause_is_told_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file or directory (os error 2)");
        let e = anyhow::Error::new(io).context("cannot read x.toml: No such file or directory (os error 2)");
        assert_eq!(error_text(&e), "cannot read x.toml: No such file or directory (os error 2)");
        let e = anyhow::anyhow!("disk full").context("cannot write y");
        assert_eq!(error_text(&e), "cannot write y: disk full");
        let e = anyhow::anyhow!("bad key at /root/.cargo/registry/src/zenoh-config/src/lib.rs:67.");
        assert_eq!(error_text(&e), "bad key");
        assert_eq!(without_source_location("meet at noon"), "meet at noon");
    }

    #[test]
    fn a_missing_zenoh_config_is_named_once_without_zenoh_paths() {
        let mut a = args(&[]);
        a.zenoh_config = Some("/nonexistent/zenoh.json5".into());
        let err = error_text(&a.zenoh_config(&who()).unwrap_err());
        assert!(err.starts_with("--zenoh-config /nonexistent/zenoh.json5: No such file"), "{err}");
        assert!(!err.contains(".rs:"), "{err}");
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.json5");
        std::fs::write(&bad, "{ mode: ").unwrap();
        a.zenoh_config = Some(bad);
        let err = error_text(&a.zenoh_config(&who()).unwrap_err());
        assert!(err.contains("bad.json5") && !err.contains(".rs:"), "{err}");
    }

    #[test]
    fn a_preset_name_given_as_a_file_gets_a_hint() {
        let r = RunArgs { scenario: "paper-fit".into(), method: Method::Ekf, level: 0, run: 0 };
        let err = error_text(&r.load().unwrap_err());
        assert!(err.contains("preset:paper-fit") && err.contains("--preset paper-fit"), "{err}");
        assert_eq!(err.matches("os error 2").count(), 1, "{err}");
        let r = RunArgs { scenario: "no-such-scenario.toml".into(), ..r };
        let err = error_text(&r.load().unwrap_err());
        assert!(!err.contains("preset"), "{err}");
    }

    #[test]
    fn run_args_check_the_level() {
        let r = RunArgs { scenario: "preset:paper-fit".into(), method: Method::Ekf, level: 5, run: 0 };
        assert!(r.load().unwrap_err().to_string().contains("out of range"));
        let r = RunArgs { level: 1, ..r };
        assert!(r.load().is_ok());
    }
}
