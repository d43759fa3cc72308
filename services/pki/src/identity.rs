//! Identities, their common names, files and host names.

use std::fmt;
use std::str::FromStr;

use flotilla_scenario::Scenario;
use serde::{Deserialize, Serialize};

use crate::PkiError;

/// The id of the identity that hosts every follower in one process (`followers/all`).
pub const FOLLOWERS_ID: &str = "all";

/// What a peer does in the fleet. The order is the manifest's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// The plant: the simulated world, the clock, the formation's owner.
    Plant,
    /// The fleet leader's controller.
    Leader,
    /// One follower's controller.
    Follower,
    /// Every follower's controller in one process (`followers/all`).
    Followers,
    /// The recorder.
    Recorder,
    /// The live analysis.
    Analysis,
    /// The live view: a Foxglove WebSocket server showing the fleet as it runs.
    Live,
    /// The operator's CLI (or any operator client).
    Operator,
    /// A Zenoh router linking the peers of one host to the other hosts' routers
    /// (`flotilla router --id HOST`); its id names the host.
    Router,
}

impl Role {
    /// Every role, in the manifest's order.
    pub const ALL: [Role; 9] = [
        Role::Plant,
        Role::Leader,
        Role::Follower,
        Role::Followers,
        Role::Recorder,
        Role::Analysis,
        Role::Live,
        Role::Operator,
        Role::Router,
    ];

    /// Its name in common names, file names and `ROLE/ID`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Plant => "plant",
            Role::Leader => "leader",
            Role::Follower => "follower",
            Role::Followers => "followers",
            Role::Recorder => "recorder",
            Role::Analysis => "analysis",
            Role::Live => "live",
            Role::Operator => "operator",
            Role::Router => "router",
        }
    }

    /// The one id of a role that has one: its own name, `all` for [`Role::Followers`];
    /// `None` for [`Role::Leader`] and [`Role::Follower`], whose ids are robot ids, and
    /// for [`Role::Router`], whose id names its host.
    #[must_use]
    pub fn fixed_id(self) -> Option<&'static str> {
        match self {
            Role::Leader | Role::Follower | Role::Router => None,
            Role::Followers => Some(FOLLOWERS_ID),
            other => Some(other.as_str()),
        }
    }

    /// The role named `name`, if any.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.as_str() == name)
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Role {
    type Err = PkiError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Role::from_name(s).ok_or_else(|| PkiError::UnknownRole(s.to_owned()))
    }
}

/// Whether `name` is a valid fleet name or id: 1–64 characters from `[A-Za-z0-9_-]` (the
/// rule of robot ids and fleet names everywhere in Flotilla).
#[must_use]
pub fn is_valid_name(name: &str) -> bool {
    flotilla_core::formation::is_valid_robot_id(name)
}

/// One credential of the fleet: a role and an id (`follower/f1`). Ordered by role, then id.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Identity {
    role: Role,
    id: String,
}

impl Identity {
    /// The identity `role/id`: `id` must be a valid name, and the role's fixed id if it has
    /// one ([`Role::fixed_id`]).
    pub fn new(role: Role, id: &str) -> Result<Self, PkiError> {
        if !is_valid_name(id) {
            return Err(PkiError::BadId { role, id: id.to_owned() });
        }
        if let Some(expected) = role.fixed_id().filter(|&expected| expected != id) {
            return Err(PkiError::FixedId { role, expected, id: id.to_owned() });
        }
        Ok(Self { role, id: id.to_owned() })
    }

    /// `plant/plant`.
    #[must_use]
    pub fn plant() -> Self {
        Self::fixed(Role::Plant)
    }

    /// `leader/<id>`: the fleet leader's robot id.
    pub fn leader(id: &str) -> Result<Self, PkiError> {
        Self::new(Role::Leader, id)
    }

    /// `follower/<id>`: a follower's robot id.
    pub fn follower(id: &str) -> Result<Self, PkiError> {
        Self::new(Role::Follower, id)
    }

    /// `followers/all`: every follower in one process.
    #[must_use]
    pub fn followers() -> Self {
        Self::fixed(Role::Followers)
    }

    /// `recorder/recorder`.
    #[must_use]
    pub fn recorder() -> Self {
        Self::fixed(Role::Recorder)
    }

    /// `analysis/analysis`.
    #[must_use]
    pub fn analysis() -> Self {
        Self::fixed(Role::Analysis)
    }

    /// `live/live`.
    #[must_use]
    pub fn live() -> Self {
        Self::fixed(Role::Live)
    }

    /// `operator/operator`.
    #[must_use]
    pub fn operator() -> Self {
        Self::fixed(Role::Operator)
    }

    /// `router/<host>`: the router of host `host`.
    pub fn router(host: &str) -> Result<Self, PkiError> {
        Self::new(Role::Router, host)
    }

    /// A role's identity with its fixed id (called only for roles that have one).
    fn fixed(role: Role) -> Self {
        Self { role, id: role.fixed_id().unwrap_or(role.as_str()).to_owned() }
    }

    /// Its role.
    #[must_use]
    pub fn role(&self) -> Role {
        self.role
    }

    /// Its id: a robot id for the leader and followers, else the role's fixed id.
    #[must_use]
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Its certificate's common name in fleet `fleet`: `<role>.<id>.<fleet>.flotilla`.
    #[must_use]
    pub fn common_name(&self, fleet: &str) -> String {
        common_name(fleet, self.role.as_str(), &self.id)
    }

    /// `<role>-<id>`: the name of its files without the extension.
    #[must_use]
    pub fn file_stem(&self) -> String {
        format!("{}-{}", self.role, self.id)
    }

    /// `<role>-<id>.crt`.
    #[must_use]
    pub fn certificate_file(&self) -> String {
        format!("{}.crt", self.file_stem())
    }

    /// `<role>-<id>.key`.
    #[must_use]
    pub fn key_file(&self) -> String {
        format!("{}.key", self.file_stem())
    }

    /// The host name of its service in the compose fleet, a subject alternative name of its
    /// certificate: `plant`, `leader`, `follower-<id>`, `followers`, `recorder`, `analysis`,
    /// `router-<host>`;
    /// `None` for the operator (a client on the host), and for a follower whose id makes no
    /// DNS label (`_`, more than 54 characters, a leading or trailing `-`).
    #[must_use]
    pub fn host_name(&self) -> Option<String> {
        let name = match self.role {
            Role::Operator => return None,
            Role::Follower => format!("follower-{}", self.id),
            Role::Router => format!("router-{}", self.id),
            // The compose service is `leader` whatever the leader's robot id.
            other => other.as_str().to_owned(),
        };
        is_dns_label(&name).then_some(name)
    }
}

/// A host name label: letters, digits and `-`, not at either end, at most 63 characters.
fn is_dns_label(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 63
        && !name.starts_with('-')
        && !name.ends_with('-')
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
}

impl fmt::Display for Identity {
    /// `ROLE/ID`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.role, self.id)
    }
}

impl FromStr for Identity {
    type Err = PkiError;

    /// `ROLE/ID`, e.g. `follower/f1`, `plant/plant`, `followers/all`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let Some((role, id)) = s.split_once('/') else { return Err(PkiError::BadIdentity(s.to_owned())) };
        Identity::new(role.parse()?, id)
    }
}

/// The common name of identity `role/id` of fleet `fleet`: `<role>.<id>.<fleet>.flotilla`,
/// e.g. `follower.f1.demo.flotilla`. It checks nothing: give valid names
/// ([`Identity::common_name`] for a checked identity).
#[must_use]
pub fn common_name(fleet: &str, role: &str, id: &str) -> String {
    format!("{role}.{id}.{fleet}.flotilla")
}

/// The fleet CA's common name: `ca.<fleet>.flotilla`.
#[must_use]
pub fn ca_common_name(fleet: &str) -> String {
    format!("ca.{fleet}.flotilla")
}

/// A common name read back: which fleet, which identity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PeerName {
    /// The fleet's name.
    pub fleet: String,
    /// The identity.
    pub identity: Identity,
}

/// The fleet and identity of common name `cn` (`follower.f1.demo.flotilla`), or `None` when it
/// is not an identity's name: not four dot-separated labels ending in `flotilla`, an unknown
/// role, an invalid id or fleet, a role with a fixed id given another one, or the CA's name.
#[must_use]
pub fn parse_common_name(cn: &str) -> Option<PeerName> {
    let mut labels = cn.split('.');
    let (role, id, fleet, tail) = (labels.next()?, labels.next()?, labels.next()?, labels.next()?);
    if labels.next().is_some() || tail != "flotilla" || !is_valid_name(fleet) {
        return None;
    }
    let identity = Identity::new(Role::from_name(role)?, id).ok()?;
    Some(PeerName { fleet: fleet.to_owned(), identity })
}

/// The identities of a fleet whose leader is `leader` and followers `followers`: plant,
/// leader, each follower, `followers/all`, recorder, analysis, operator, in the manifest's
/// order (followers sorted by id).
pub fn fleet_identities<I, S>(leader: &str, followers: I) -> Result<Vec<Identity>, PkiError>
where
    I: IntoIterator<Item = S>,
    S: AsRef<str>,
{
    let mut all = vec![
        Identity::plant(),
        Identity::leader(leader)?,
        Identity::followers(),
        Identity::recorder(),
        Identity::analysis(),
        Identity::live(),
        Identity::operator(),
    ];
    for f in followers {
        let follower = Identity::new(Role::Follower, f.as_ref())?;
        if all.contains(&follower) {
            return Err(PkiError::Duplicate(follower));
        }
        all.push(follower);
    }
    all.sort();
    Ok(all)
}

/// The identities of `scenario`'s fleet: [`fleet_identities`] of its formation's leader and
/// followers.
pub fn identities(scenario: &Scenario) -> Result<Vec<Identity>, PkiError> {
    let formation = scenario.formation().map_err(PkiError::Scenario)?;
    fleet_identities(formation.leader().as_str(), formation.followers().iter().map(|s| s.id.as_str()))
}
