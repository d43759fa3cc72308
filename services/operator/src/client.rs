//! Talking to a running fleet: formation get/set, control, teleop. Each is one Zenoh
//! `get` (or `put`) on the fleet's public keys, exactly what a stock Zenoh client sends.

use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use flotilla_fleet::CommonArgs;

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
        /// The follower to change (with --d, --beta, --beta-deg, --leader, --kx, --ky, --ktheta).
        #[arg(long)]
        robot: Option<String>,
        /// Desired distance, metres.
        #[arg(long, requires = "robot", allow_negative_numbers = true)]
        d: Option<f64>,
        /// Desired bearing, radians.
        #[arg(long, requires = "robot", allow_negative_numbers = true)]
        beta: Option<f64>,
        /// Desired bearing, degrees.
        #[arg(long, requires = "robot", allow_negative_numbers = true)]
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

/// Opens a session; with no endpoint given, connects to a local `flotilla up` fleet.
async fn session(common: &CommonArgs) -> Result<zenoh::Session> {
    let mut common = common.clone();
    if common.connect.is_empty() && common.listen.is_empty() && !common.multicast_scouting {
        common.connect.push(format!("tcp/127.0.0.1:{}", crate::up::DEFAULT_PORT));
    }
    common.open().await
}

/// One `get` on `selector`: the reply's text, or the error reply's text as an error.
async fn get(session: &zenoh::Session, selector: &str) -> Result<String> {
    for attempt in 0..20 {
        let replies = session
            .get(selector)
            .timeout(Duration::from_secs(5))
            .await
            .map_err(|e| anyhow::anyhow!("get {selector}: {e}"))?;
        if let Ok(reply) = replies.recv_async().await {
            return match reply.result() {
                Ok(sample) => {
                    Ok(sample.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default())
                }
                Err(e) => {
                    bail!("{}", e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_default())
                }
            };
        }
        // No reply yet: the plant's queryable may not have reached this new session.
        tokio::time::sleep(Duration::from_millis(50 * (attempt + 1))).await;
    }
    bail!("no reply from the fleet on {selector}: is it running (flotilla status), and is --connect right?")
}

fn pretty(text: &str) -> String {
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
    let session = session(&common).await?;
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
    let text = get(&session, &selector).await?;
    println!("{}", pretty(&text));
    Ok(())
}

/// `flotilla status|stop|resume`.
pub async fn control(common: &CommonArgs, what: &str) -> Result<()> {
    let keys = common.keys()?;
    let session = session(common).await?;
    let text = get(&session, &format!("{}/control/{what}", keys.root())).await?;
    println!("{}", pretty(&text));
    Ok(())
}

/// `flotilla teleop`.
pub async fn teleop(common: &CommonArgs, leader: &str, v: f64, omega: f64) -> Result<()> {
    if !(v.is_finite() && omega.is_finite()) {
        bail!("--v and --omega must be finite");
    }
    let keys = common.keys()?;
    let session = session(common).await?;
    let key = format!("{}/robot/{leader}/teleop", keys.root());
    let payload = serde_json::json!({ "v": v, "omega": omega }).to_string();
    let publisher = session
        .declare_publisher(key.clone())
        .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
        .await
        .map_err(|e| anyhow::anyhow!("publisher on {key}: {e}"))?;
    // A put sent before this new session knows the leader's subscriber reaches no one:
    // wait until it matches.
    let mut matched = false;
    for _ in 0..100 {
        if publisher.matching_status().await.map_err(|e| anyhow::anyhow!("{e}"))?.matching() {
            matched = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    if !matched {
        bail!("no leader listens on {key}: is it running with --source teleop?");
    }
    publisher.put(payload).await.map_err(|e| anyhow::anyhow!("put {key}: {e}"))?;
    // Let the sample leave before the session closes.
    tokio::time::sleep(Duration::from_millis(200)).await;
    println!("sent v = {v} m/s, omega = {omega} rad/s to {key}");
    Ok(())
}

/// `flotilla health ROLE/ID`: succeeds when that peer's liveliness token is present. As a
/// container healthcheck it asks the container's own peer, as a Zenoh client (a peer would
/// join the whole fleet's mesh for one question).
pub async fn health(common: &CommonArgs, peer: &str, timeout: Duration) -> Result<()> {
    let keys = common.keys()?;
    let (role, id) = peer.split_once('/').context("the peer must look like ROLE/ID, e.g. follower/f1")?;
    let role = flotilla_fleet::keys::Role::parse(role).with_context(|| {
        format!("unknown role `{role}`: use plant, leader, follower, operator, recorder or analysis")
    })?;
    let key = keys.alive(role, id);
    let mut common = common.clone();
    common.zenoh_mode = flotilla_fleet::args::ZenohMode::Client;
    common.listen.clear();
    let session = session(&common).await?;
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
