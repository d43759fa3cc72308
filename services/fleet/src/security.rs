//! Who may do what in a fleet: the access-control policy every peer enforces, generated
//! from the fleet's identities (its scenario's robots), and the TLS settings of a peer.
//!
//! Every link is mutual TLS with certificates of the fleet's own CA (`flotilla pki init`),
//! so a peer knows the common name of the peer at the other end of each link, and zenoh's
//! access control (default deny) checks every message a peer *receives* against the
//! sender's rights: a follower's certificate may put only its own robot's command, error
//! sample and estimate, declare only its own liveliness token, and so on (the table in
//! [`rights`]). What a peer *sends* is not restricted: every peer of the fleet may read the
//! fleet. The rights are per link, so a peer that routes for another (the plant, for an
//! operator connected to it as a client) is trusted to forward what it has itself let in.

use std::path::{Path, PathBuf};

pub use flotilla_pki::{Identity, Role};
use serde_json::{Value, json};

/// The identities of a fleet: what [`policy`] gives rights to.
#[derive(Debug, Clone)]
pub struct FleetIdentities {
    /// The fleet's name.
    pub fleet: String,
    /// Every identity, sorted ([`flotilla_pki::fleet_identities`]).
    pub identities: Vec<Identity>,
}

impl FleetIdentities {
    /// The leader robot's id.
    fn leader(&self) -> Option<&str> {
        self.identities.iter().find(|i| i.role() == Role::Leader).map(Identity::id)
    }

    /// The follower robots' ids.
    fn followers(&self) -> Vec<&str> {
        self.identities.iter().filter(|i| i.role() == Role::Follower).map(Identity::id).collect()
    }
}

/// The common name of `identity`'s certificate in `fleet`: `<role>.<id>.<fleet>.flotilla`.
#[must_use]
pub fn common_name(fleet: &str, identity: &Identity) -> String {
    identity.common_name(fleet)
}

/// Where a PKI folder keeps each file: `ca.crt`, `<role>-<id>.crt` and `.key`
/// ([`flotilla_pki`]), and the fleet's policy `access-control.json`.
#[derive(Debug, Clone)]
pub struct Layout {
    dir: PathBuf,
}

impl Layout {
    /// The layout of the folder `dir`.
    #[must_use]
    pub fn new(dir: &Path) -> Self {
        Self { dir: dir.to_path_buf() }
    }

    /// The fleet CA's certificate.
    #[must_use]
    pub fn ca_certificate(&self) -> PathBuf {
        self.dir.join("ca.crt")
    }

    /// An identity's certificate.
    #[must_use]
    pub fn certificate(&self, who: &Identity) -> PathBuf {
        self.dir.join(who.certificate_file())
    }

    /// An identity's private key.
    #[must_use]
    pub fn private_key(&self, who: &Identity) -> PathBuf {
        self.dir.join(who.key_file())
    }

    /// The fleet's access-control policy ([`policy`]), as zenoh's JSON.
    #[must_use]
    pub fn access_control(&self) -> PathBuf {
        self.dir.join(ACCESS_CONTROL_FILE)
    }
}

/// Makes fleet `fleet`'s whole PKI for `scenario` in `dir`: the CA, a certificate and key
/// per identity ([`flotilla_pki::init`]) and the access-control policy they are given.
pub fn make_fleet_pki(
    fleet: &str,
    scenario: &flotilla_scenario::Scenario,
    dir: &Path,
    options: &flotilla_pki::Options,
) -> anyhow::Result<flotilla_pki::Manifest> {
    make_fleet_pki_with_routers(fleet, scenario, &[], dir, options)
}

/// [`make_fleet_pki`] for a fleet spread over hosts: also a `router/<host>` identity for
/// each of `routers` (its hosts' names).
pub fn make_fleet_pki_with_routers(
    fleet: &str,
    scenario: &flotilla_scenario::Scenario,
    routers: &[String],
    dir: &Path,
    options: &flotilla_pki::Options,
) -> anyhow::Result<flotilla_pki::Manifest> {
    use anyhow::Context as _;
    let identities = fleet_identities_with_routers(scenario, routers)?;
    let manifest = flotilla_pki::init(fleet, &identities, dir, options)?;
    let ids = FleetIdentities { fleet: fleet.to_owned(), identities };
    write_policy(dir, &ids)
        .with_context(|| format!("cannot write the access-control policy in {}", dir.display()))?;
    Ok(manifest)
}

/// The identities of `scenario`'s fleet and of its hosts' routers, sorted; a router named
/// twice or an invalid host name is refused.
pub fn fleet_identities_with_routers(
    scenario: &flotilla_scenario::Scenario,
    routers: &[String],
) -> anyhow::Result<Vec<Identity>> {
    use anyhow::Context as _;
    let mut identities = flotilla_pki::identities(scenario).context("the scenario's identities")?;
    for host in routers {
        let router = Identity::router(host).with_context(|| format!("router `{host}`"))?;
        if identities.contains(&router) {
            anyhow::bail!("router `{host}` is named twice");
        }
        identities.push(router);
    }
    identities.sort();
    Ok(identities)
}

/// The policy's file name in a PKI folder.
pub const ACCESS_CONTROL_FILE: &str = "access-control.json";

/// Writes the fleet's policy into its PKI folder (beside what `flotilla pki init` made).
pub fn write_policy(dir: &Path, ids: &FleetIdentities) -> std::io::Result<PathBuf> {
    let path = Layout::new(dir).access_control();
    let text = serde_json::to_string_pretty(&policy(ids)).map_err(std::io::Error::other)?;
    std::fs::write(&path, text + "\n")?;
    Ok(path)
}

/// What one identity may send into the fleet: per zenoh message kind, the keys (relative
/// to `flotilla/<fleet>/`) it may send them on. Reading (subscribers, liveliness
/// subscribers and queries) is every identity's right and not listed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rights {
    /// The identity.
    pub identity: Identity,
    /// `put`: the keys it publishes.
    pub put: Vec<String>,
    /// `query`: the keys it asks (beyond `run`, which every identity may ask).
    pub query: Vec<String>,
    /// `declare_queryable` and `reply`: the keys it answers.
    pub answer: Vec<String>,
    /// `liveliness_token`: the tokens it declares.
    pub token: Vec<String>,
}

/// The rights of every identity of the fleet, in its order.
#[must_use]
pub fn rights(ids: &FleetIdentities) -> Vec<Rights> {
    let leader = ids.leader().unwrap_or("leader");
    let teleop = format!("robot/{leader}/teleop");
    let controller = |id: &str| {
        vec![format!("robot/{id}/cmd"), format!("robot/{id}/error"), format!("robot/{id}/estimate")]
    };
    ids.identities
        .iter()
        .map(|identity| {
            let id = identity.id();
            let (put, query, answer, token) = match identity.role() {
                // The plant is the fleet's hub: it also forwards an operator's requests to
                // the leader and the analysis when the operator is its client.
                Role::Plant => (
                    strings(&[
                        "robot/*/state",
                        "states",
                        "robot/*/measurement",
                        "clock",
                        "events",
                        "separation",
                        &teleop,
                    ]),
                    strings(&[&teleop, "analysis/rms"]),
                    strings(&["**"]),
                    vec!["alive/plant/plant".to_owned()],
                ),
                Role::Leader => (
                    vec![format!("robot/{id}/cmd")],
                    vec![],
                    vec![teleop.clone()],
                    vec![format!("alive/leader/{id}")],
                ),
                Role::Followers => (
                    ids.followers().into_iter().flat_map(controller).collect(),
                    strings(&["formation/current"]),
                    vec![],
                    ids.followers().iter().map(|f| format!("alive/follower/{f}")).collect(),
                ),
                Role::Follower => (
                    controller(id),
                    strings(&["formation/current"]),
                    vec![],
                    vec![format!("alive/follower/{id}")],
                ),
                // Its failure on a key of its own: the plant tells the fleet on `events`,
                // which no one but the plant may send.
                Role::Recorder => (
                    vec!["recorder/ack".to_owned(), format!("recorder/{id}/failed")],
                    vec![],
                    vec![],
                    vec![format!("alive/recorder/{id}")],
                ),
                Role::Analysis => (
                    strings(&["analysis/summary"]),
                    vec![],
                    strings(&["analysis/rms"]),
                    vec![format!("alive/analysis/{id}")],
                ),
                // The live view forwards Foxglove's service calls: it reads and changes the
                // formation and stops and resumes the fleet, but cannot drive the leader.
                Role::Live => (
                    vec![],
                    strings(&["formation", "formation/current", "robot/*/formation", "control/*"]),
                    vec![],
                    vec!["alive/live/live".to_owned()],
                ),
                Role::Operator => (
                    vec![teleop.clone()],
                    strings(&[
                        "formation",
                        "formation/current",
                        "robot/*/formation",
                        "control/*",
                        &teleop,
                        "analysis/rms",
                    ]),
                    vec![],
                    vec![],
                ),
                // A router forwards what the peers of its host send, each of whom its own
                // check let in by their rights (a follower's samples, the plant's states):
                // who reaches a peer through a router is the router, trusted with the
                // fleet's every key as the plant is trusted to route for its clients.
                Role::Router => {
                    (strings(&["**"]), strings(&["**"]), strings(&["**"]), strings(&["alive/**"]))
                }
            };
            Rights { identity: identity.clone(), put, query, answer, token }
        })
        .collect()
}

/// The rights as a Markdown table (the README's), one row per identity: its common name
/// and what it may send, keys relative to `flotilla/<fleet>/`.
#[must_use]
pub fn rights_table(ids: &FleetIdentities) -> String {
    let cell = |keys: &[String]| {
        if keys.is_empty() {
            "—".to_owned()
        } else {
            keys.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", ")
        }
    };
    let mut out = String::from(
        "| identity | common name | put | query | answer (queryable, reply) | liveliness token |\n|---|---|---|---|---|---|\n",
    );
    for r in rights(ids) {
        out.push_str(&format!(
            "| `{}` | `{}` | {} | {} | {} | {} |\n",
            r.identity,
            common_name(&ids.fleet, &r.identity),
            cell(&r.put),
            cell(&r.query),
            cell(&r.answer),
            cell(&r.token)
        ));
    }
    out
}

fn strings(s: &[&str]) -> Vec<String> {
    s.iter().map(|s| (*s).to_owned()).collect()
}

/// The rule that lets a liveliness query look for every fleet's plant.
const DISCOVERY: &str = "fleet-discovery";

/// The zenoh `access_control` block of every peer of the fleet: default deny; every
/// identity may send anything out and read the fleet; what each may send in is its
/// [`rights`].
#[must_use]
pub fn policy(ids: &FleetIdentities) -> Value {
    let root = format!("flotilla/{}", ids.fleet);
    let keys = |rel: &[String]| -> Vec<String> {
        rel.iter().map(|k| if k == "**" { format!("{root}/**") } else { format!("{root}/{k}") }).collect()
    };
    let all_cns: Vec<String> = ids.identities.iter().map(|i| common_name(&ids.fleet, i)).collect();
    let mut rules = vec![
        json!({
            "id": "send-anything",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                         "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
            "key_exprs": [format!("{root}/**")],
        }),
        json!({
            "id": "read-the-fleet",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [format!("{root}/**")],
        }),
        // Anyone of the fleet may ask what run the plant plays; only the plant answers
        // (its own rights). A liveliness query's answers are token declarations, checked
        // against the answering peer's token rights like any declaration (zenoh 1.10.2,
        // `access_control.rs`: a reply to an interest is a `DeclareToken`), so no right to
        // reply on `alive/**` is given: no peer can vouch for a token not its own.
        json!({
            "id": "ask-the-run",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": [format!("{root}/run")],
        }),
    ];
    let mut subjects = vec![json!({ "id": "fleet", "cert_common_names": all_cns })];
    let mut policies = vec![json!({
        "id": "fleet",
        "rules": ["send-anything", "read-the-fleet", "ask-the-run"],
        "subjects": ["fleet"],
    })];
    for r in rights(ids) {
        let name = r.identity.file_stem();
        let cn = common_name(&ids.fleet, &r.identity);
        let mut own = Vec::new();
        for (kind, messages, rel) in [
            ("put", vec!["put"], &r.put),
            ("query", vec!["query"], &r.query),
            ("answer", vec!["declare_queryable", "reply"], &r.answer),
            ("token", vec!["liveliness_token"], &r.token),
        ] {
            if rel.is_empty() {
                continue;
            }
            let id = format!("{name}-{kind}");
            rules.push(json!({
                "id": id,
                "permission": "allow",
                "flows": ["ingress"],
                "messages": messages,
                "key_exprs": keys(rel),
            }));
            own.push(id);
        }
        if matches!(r.identity.role(), Role::Operator | Role::Router) {
            // `flotilla status` with a wrong --fleet lists the fleets it can see, also
            // through a router (which forwards the operator's question).
            if !rules.iter().any(|rule| rule["id"] == DISCOVERY) {
                rules.push(json!({
                    "id": DISCOVERY,
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": ["liveliness_query"],
                    "key_exprs": ["flotilla/*/alive/plant/*"],
                }));
            }
            own.push(DISCOVERY.to_owned());
        }
        subjects.push(json!({ "id": name, "cert_common_names": [cn] }));
        policies.push(json!({ "id": name, "rules": own, "subjects": [name] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids() -> FleetIdentities {
        FleetIdentities {
            fleet: "demo".into(),
            identities: flotilla_pki::fleet_identities("leader", ["f1", "f2"]).unwrap(),
        }
    }

    /// The README's rights table is the generated one, for the paper's fleet `demo`.
    #[test]
    fn the_readme_tells_the_rights_the_policy_gives() {
        let scenario = flotilla_scenario::presets::load("paper-fit").unwrap().unwrap();
        let ids = FleetIdentities {
            fleet: "demo".into(),
            identities: flotilla_pki::identities(&scenario).unwrap(),
        };
        let readme =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../README.md")).unwrap();
        let table = rights_table(&ids);
        assert!(readme.contains(&table), "README.md must hold the generated rights table:\n{table}");
    }

    #[test]
    fn the_policy_is_a_valid_zenoh_access_control_block() {
        let mut config = zenoh::Config::default();
        config.insert_json5("access_control", &policy(&ids()).to_string()).unwrap();
    }

    #[test]
    fn a_follower_may_send_only_its_own_robots_samples() {
        let r = rights(&ids());
        let f1 = r.iter().find(|r| r.identity == Identity::follower("f1").unwrap()).unwrap();
        assert_eq!(f1.put, ["robot/f1/cmd", "robot/f1/error", "robot/f1/estimate"]);
        assert_eq!(f1.token, ["alive/follower/f1"]);
        assert!(
            f1.answer.is_empty() && !f1.query.iter().any(|q| q.starts_with("control") || q == "formation")
        );
        let operator = r.iter().find(|r| r.identity.role() == Role::Operator).unwrap();
        assert!(operator.query.contains(&"formation".to_owned()) && operator.token.is_empty());
        let all = r.iter().find(|r| r.identity.role() == Role::Followers).unwrap();
        assert_eq!(all.token, ["alive/follower/f1", "alive/follower/f2"]);
    }

    #[test]
    fn a_recorder_tells_its_own_failure_and_only_the_plant_sends_events() {
        let r = rights(&ids());
        let recorder = r.iter().find(|r| r.identity.role() == Role::Recorder).unwrap();
        let id = recorder.identity.id();
        assert_eq!(recorder.put, ["recorder/ack".to_owned(), format!("recorder/{id}/failed")]);
        for other in r.iter().filter(|r| !matches!(r.identity.role(), Role::Plant | Role::Router)) {
            assert!(!other.put.iter().any(|k| k == "events"), "{} may send events", other.identity);
        }
    }
}
