//! Talking to a running fleet: formation get/set, control, teleop. Each is one Zenoh
//! `get` (or `put`) on the fleet's public keys, exactly what a stock Zenoh client sends.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use flotilla_fleet::CommonArgs;
use flotilla_fleet::presence::live_tokens;
use flotilla_fleet::security::Identity;

/// Formation commands.
#[derive(Subcommand)]
pub enum FormationAction {
    /// Print the formation (or one follower's part) as JSON.
    Get {
        /// Only this follower.
        #[arg(long)]
        robot: Option<String>,
        #[command(flatten)]
        common: CommonArgs,
    },
    /// Change the formation: a named shape for every follower, or one follower's values.
    Set {
        /// Named shape: square, line, column, wedge, diamond, circle.
        #[arg(long, conflicts_with = "robot", requires = "spacing")]
        shape: Option<String>,
        /// Spacing of the shape, metres.
        #[arg(long, allow_negative_numbers = true)]
        spacing: Option<f64>,
        /// The follower to change (with --d/--distance, --beta/--bearing, --beta-deg, --leader,
        /// --kx, --ky, --ktheta).
        #[arg(long)]
        robot: Option<String>,
        /// Desired distance, metres.
        #[arg(long, visible_alias = "distance", requires = "robot", allow_negative_numbers = true)]
        d: Option<f64>,
        /// Desired bearing, radians.
        #[arg(long, visible_alias = "bearing", requires = "robot", allow_negative_numbers = true)]
        beta: Option<f64>,
        /// Desired bearing, degrees.
        #[arg(long, visible_alias = "bearing-deg", requires = "robot", allow_negative_numbers = true)]
        beta_deg: Option<f64>,
        /// The robot it follows.
        #[arg(long, requires = "robot")]
        leader: Option<String>,
        /// Gain K_x.
        #[arg(long, requires = "robot", allow_negative_numbers = true)]
        kx: Option<f64>,
        /// Gain K_y.
        #[arg(long, requires = "robot", allow_negative_numbers = true)]
        ky: Option<f64>,
        /// Gain K_theta.
        #[arg(long, requires = "robot", allow_negative_numbers = true)]
        ktheta: Option<f64>,
        #[command(flatten)]
        common: CommonArgs,
    },
}

/// A session to the fleet an operator command names, and where it was looked for, so a
/// fleet that does not answer can be reported exactly.
pub(crate) struct FleetLink {
    session: zenoh::Session,
    fleet: String,
    endpoints: String,
}

/// The most names (fleets, leaders) taken from a liveliness answer: anyone on the network
/// may answer, with as many tokens as it likes.
const NAMES_KEPT: usize = 32;

/// How long a liveliness question (which fleets, which leaders) waits for its answers.
const LIVELINESS_WAIT: Duration = Duration::from_millis(500);

/// How long an operator command waits for the fleet before it says why nothing answered.
const ANSWER_WITHIN: Duration = Duration::from_secs(2);

/// How long a command waits for its first link before it says nothing answers: zenoh's
/// open timeout here (3 s). A second was too short beside a lockstep fleet that keeps both
/// cores busy: the QUIC handshake with the plant then took longer, and `flotilla stop`
/// said no fleet ran where one did (2026-12-24).
const LINK_WITHIN: Duration = Duration::from_secs(3);

/// Opens a session as the operator; with no endpoint given, connects to a local `flotilla
/// up` fleet.
pub(crate) async fn session(common: &CommonArgs) -> Result<FleetLink> {
    session_as(common, &Identity::operator()).await
}

/// Opens a session as `who`.
async fn session_as(common: &CommonArgs, who: &Identity) -> Result<FleetLink> {
    let mut common = common.clone();
    if common.connect.is_empty() && common.listen.is_empty() && !common.multicast_scouting {
        // A local fleet speaks as `flotilla up` runs it: mutual TLS over QUIC, unless told
        // --insecure.
        let scheme = if common.insecure { "tcp" } else { flotilla_fleet::args::SECURE_SCHEME };
        common.connect.push(format!("{scheme}/127.0.0.1:{}", crate::up::DEFAULT_PORT));
    }
    let endpoints =
        if common.connect.is_empty() { "multicast scouting".to_owned() } else { common.connect.join(", ") };
    let session = common.open(who).await.with_context(|| format!("cannot reach {endpoints}"))?;
    Ok(FleetLink { session, fleet: common.fleet.clone(), endpoints })
}

impl FleetLink {
    /// Waits (briefly: [`LINK_WITHIN`]) for a link to any other Zenoh node: false when
    /// nothing answers on the endpoints at all.
    async fn connected(&self) -> bool {
        let deadline = tokio::time::Instant::now() + LINK_WITHIN;
        loop {
            let info = self.session.info();
            if info.peers_zid().await.next().is_some() || info.routers_zid().await.next().is_some() {
                return true;
            }
            if tokio::time::Instant::now() >= deadline {
                return false;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// The fleets whose plant is alive on the network reached, sorted.
    async fn visible_fleets(&self) -> Vec<String> {
        let fleet_of = |token: &str| token.split('/').nth(1).map(str::to_owned);
        let valid = move |token: &str| {
            fleet_of(token).is_some_and(|f| flotilla_core::formation::is_valid_robot_id(&f))
        };
        let tokens =
            live_tokens(&self.session, "flotilla/*/alive/plant/*", LIVELINESS_WAIT, NAMES_KEPT, valid).await;
        let fleets: std::collections::BTreeSet<String> = tokens
            .unwrap_or_default()
            .iter()
            .filter_map(|t| t.split('/').nth(1).map(str::to_owned))
            .collect();
        fleets.into_iter().collect()
    }

    /// The ids holding a liveliness token of `role` in this fleet, sorted.
    async fn alive(&self, role: &str) -> Vec<String> {
        let key = format!("flotilla/{}/alive/{role}/*", self.fleet);
        let id_of = |token: &str| token.rsplit('/').next().map(str::to_owned);
        let valid = move |token: &str| {
            id_of(token).is_some_and(|id| flotilla_core::formation::is_valid_robot_id(&id))
        };
        let tokens = live_tokens(&self.session, &key, LIVELINESS_WAIT, NAMES_KEPT, valid).await;
        let ids: std::collections::BTreeSet<String> = tokens
            .unwrap_or_default()
            .iter()
            .filter_map(|t| t.rsplit('/').next().map(str::to_owned))
            .collect();
        ids.into_iter().collect()
    }

    /// Why the fleet did not answer `selector`, the link being up: no such fleet there
    /// (and which fleets are), or the fleet there but this key unanswered.
    async fn silence(&self, selector: &str) -> anyhow::Error {
        let (fleet, endpoints) = (&self.fleet, &self.endpoints);
        let fleets = self.visible_fleets().await;
        if fleets.iter().any(|f| f == fleet) {
            return anyhow::anyhow!(
                "fleet `{fleet}` is up on {endpoints}, but nothing answered {selector} within {} s",
                ANSWER_WITHIN.as_secs()
            );
        }
        match fleets.as_slice() {
            [] => anyhow::anyhow!(
                "no fleet `{fleet}` on {endpoints}: a Zenoh peer answers there, but no Flotilla plant \
                 (nothing alive under flotilla/*/alive/plant/*)"
            ),
            [only] => anyhow::anyhow!(
                "no fleet `{fleet}` on {endpoints}; the fleet there is `{only}`: give --fleet {only}"
            ),
            many => anyhow::anyhow!(
                "no fleet `{fleet}` on {endpoints}; fleets there: {} (choose one with --fleet)",
                many.join(", ")
            ),
        }
    }

    /// One `get` on `selector` (with `payload`, if any): the reply's text, or the error
    /// reply's text as an error. Retries for [`ANSWER_WITHIN`] (a new session learns the
    /// fleet's queryables within a few hundred milliseconds), then says why nothing came.
    pub(crate) async fn get(&self, selector: &str, payload: Option<&str>) -> Result<String> {
        let deadline = tokio::time::Instant::now() + ANSWER_WITHIN;
        if !self.connected().await {
            bail!(
                "nothing answers on {}: no fleet runs there (start one with `flotilla up`, or give \
                 --connect the endpoint of a running fleet's peer)",
                self.endpoints
            );
        }
        let mut asked_fleets = false;
        loop {
            let mut query = self.session.get(selector).timeout(Duration::from_secs(5));
            if let Some(p) = payload {
                query = query.payload(p.to_owned()).encoding(zenoh::bytes::Encoding::APPLICATION_JSON);
            }
            let replies = query.await.map_err(|e| anyhow::anyhow!("get {selector}: {e}"))?;
            if let Ok(reply) = replies.recv_async().await {
                let text =
                    |b: &zenoh::bytes::ZBytes| b.try_to_string().map(|s| s.into_owned()).unwrap_or_default();
                return match reply.result() {
                    Ok(sample) => Ok(text(sample.payload())),
                    Err(e) => Err(anyhow::anyhow!("{}", text(e.payload()))),
                };
            }
            if tokio::time::Instant::now() >= deadline {
                return Err(self.silence(selector).await);
            }
            // A fleet that is not there at all need not be waited for: with the link up
            // and no plant of this fleet alive (tokens arrive with the link), say so now.
            if !asked_fleets {
                asked_fleets = true;
                tokio::time::sleep(Duration::from_millis(200)).await;
                if !self.visible_fleets().await.contains(&self.fleet) {
                    return Err(self.silence(selector).await);
                }
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

pub(crate) fn pretty(text: &str) -> String {
    serde_json::from_str::<serde_json::Value>(text)
        .and_then(|v| serde_json::to_string_pretty(&v))
        .unwrap_or_else(|_| text.to_owned())
}

/// `flotilla formation get|set`.
pub async fn formation(action: FormationAction) -> Result<()> {
    let common = match &action {
        FormationAction::Get { common, .. } | FormationAction::Set { common, .. } => common.clone(),
    };
    let keys = common.keys()?;
    let link = session(&common).await?;
    let selector = match action {
        FormationAction::Get { robot: None, .. } => keys.formation(),
        FormationAction::Get { robot: Some(id), .. } => keys.robot_formation(&id),
        FormationAction::Set { shape: Some(shape), spacing, .. } => {
            let spacing = spacing.context("--spacing is required with --shape")?;
            format!("{}?shape={shape};spacing={spacing}", keys.formation())
        }
        FormationAction::Set { robot: Some(id), d, beta, beta_deg, leader, kx, ky, ktheta, .. } => {
            let mut params = Vec::new();
            for (name, value) in
                [("d", d), ("beta", beta), ("beta_deg", beta_deg), ("kx", kx), ("ky", ky), ("ktheta", ktheta)]
            {
                if let Some(v) = value {
                    params.push(format!("{name}={v}"));
                }
            }
            if let Some(l) = leader {
                params.push(format!("leader={l}"));
            }
            if params.is_empty() {
                bail!("nothing to set: give --d, --beta, --beta-deg, --leader, --kx, --ky or --ktheta");
            }
            format!("{}?{}", keys.robot_formation(&id), params.join(";"))
        }
        FormationAction::Set { .. } => bail!("give --shape and --spacing, or --robot with values"),
    };
    let text = link.get(&selector, None).await?;
    println!("{}", pretty(&text));
    Ok(())
}

/// `flotilla status|stop|resume`.
pub async fn control(common: &CommonArgs, what: &str) -> Result<()> {
    let keys = common.keys()?;
    let link = session(common).await?;
    let text = link.get(&format!("{}/control/{what}", keys.root()), None).await?;
    println!("{}", pretty(&text));
    Ok(())
}

/// `flotilla teleop`: one `get` on the leader's teleop key with the velocity as JSON. The
/// leader answers whether it took it: one following its profile or a path refuses.
pub async fn teleop(common: &CommonArgs, leader: &str, v: f64, omega: f64) -> Result<()> {
    if !(v.is_finite() && omega.is_finite()) {
        bail!("--v and --omega must be finite");
    }
    if !flotilla_core::formation::is_valid_robot_id(leader) {
        bail!("--leader `{leader}`: use 1-64 characters from [A-Za-z0-9_-]");
    }
    let keys = common.keys()?;
    let link = session(common).await?;
    let key = format!("{}/robot/{leader}/teleop", keys.root());
    let payload = serde_json::json!({ "v": v, "omega": omega }).to_string();
    match link.get(&key, Some(&payload)).await {
        Ok(text) => {
            println!("leader `{leader}` took v = {v} m/s, omega = {omega} rad/s ({})", text.trim());
            Ok(())
        }
        // The plant answers nothing on this key, so a running fleet without that leader
        // is silent: say which leaders there are.
        Err(e) if link.visible_fleets().await.contains(&link.fleet) => {
            let leaders = link.alive("leader").await;
            if leaders.iter().any(|l| l == leader) {
                Err(e)
            } else if leaders.is_empty() {
                Err(anyhow::anyhow!("fleet `{}` has no leader running", link.fleet))
            } else {
                Err(anyhow::anyhow!(
                    "fleet `{}` has no leader `{leader}`; its leader is {} (give --leader)",
                    link.fleet,
                    leaders.join(", ")
                ))
            }
        }
        Err(e) => Err(e),
    }
}

/// `flotilla health ROLE/ID`: succeeds when that peer's liveliness token is present. As a
/// container healthcheck it asks the container's own peer, as a Zenoh client (a peer would
/// join the whole fleet's mesh for one question), with the certificate of `who` (by
/// default the peer's own: a container holds only its own bundle).
pub async fn health(
    common: &CommonArgs,
    peer: &str,
    who: Option<&Identity>,
    timeout: Duration,
) -> Result<()> {
    let keys = common.keys()?;
    let (role, id) = peer.split_once('/').context("the peer must look like ROLE/ID, e.g. follower/f1")?;
    let role = flotilla_fleet::keys::Role::parse(role).with_context(|| {
        format!("unknown role `{role}`: use plant, leader, follower, operator, recorder, analysis or router")
    })?;
    let key = keys.alive(role, id);
    let mut common = common.clone();
    common.zenoh_mode = flotilla_fleet::args::ZenohMode::Client;
    common.listen.clear();
    let own;
    let who = match who {
        Some(who) => who,
        None => {
            own = peer.parse::<Identity>().with_context(|| {
                format!("{peer} is no identity of the fleet's PKI to ask with: give --as ROLE/ID")
            })?;
            &own
        }
    };
    let session = session_as(&common, who).await?.session;
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let replies = session
            .liveliness()
            .get(&key)
            .timeout(Duration::from_millis(500))
            .await
            .map_err(|e| anyhow::anyhow!("liveliness get {key}: {e}"))?;
        while let Ok(reply) = replies.recv_async().await {
            if reply.result().is_ok() {
                println!("{peer}: alive");
                return Ok(());
            }
        }
        if tokio::time::Instant::now() >= deadline {
            bail!("{peer}: no liveliness token on {key}");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}
