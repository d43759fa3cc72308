//! The fleet's PKI: one certificate authority per fleet, and one private key and certificate
//! per identity, made offline (no network, no `openssl`) with `rcgen`. Every peer presents its
//! certificate on every zenoh link (mutual TLS), and the fleet's access-control policy names
//! its subjects by the certificates' common names.
//!
//! # Identities and common names
//!
//! An [`Identity`] is a [`Role`] and an id. The common name of an identity of fleet `FLEET` is
//!
//! ```text
//! <role>.<id>.<FLEET>.flotilla
//! ```
//!
//! Roles, ids and fleet names are 1–64 characters from `[A-Za-z0-9_-]`, so the dots split a
//! name unambiguously ([`common_name`], [`parse_common_name`]). For fleet `demo` and the
//! paper's formation (leader `leader`, followers `f1`, `f2`, `f3`):
//!
//! | identity            | common name                   | files                    | compose host  |
//! |---------------------|-------------------------------|--------------------------|---------------|
//! | `plant/plant`       | `plant.plant.demo.flotilla`   | `plant-plant.{crt,key}`  | `plant`       |
//! | `leader/leader`     | `leader.leader.demo.flotilla` | `leader-leader.{crt,key}`| `leader`      |
//! | `follower/f1`       | `follower.f1.demo.flotilla`   | `follower-f1.{crt,key}`  | `follower-f1` |
//! | `followers/all`     | `followers.all.demo.flotilla` | `followers-all.{crt,key}`| `followers`   |
//! | `recorder/recorder` | `recorder.recorder.demo.flotilla` | `recorder-recorder.{crt,key}` | `recorder` |
//! | `analysis/analysis` | `analysis.analysis.demo.flotilla` | `analysis-analysis.{crt,key}` | `analysis` |
//! | `operator/operator` | `operator.operator.demo.flotilla` | `operator-operator.{crt,key}` | (none) |
//!
//! - `leader` and `follower` take the robot's id from the scenario; every other role has one
//!   fixed id ([`Role::fixed_id`]): its own name, and `all` for `followers`.
//! - `followers/all` is the one identity that may host every follower in one process
//!   (`flotilla up --one-process`, `flotilla-follower --all`). Its role differs from
//!   `follower`, so a robot named `all` (`follower.all.demo.flotilla`) cannot be mistaken
//!   for it.
//! - The CA's common name is `ca.<FLEET>.flotilla` ([`ca_common_name`]): three labels, never
//!   an identity's name.
//! - Long fleet names and ids can make a common name longer than the 64 characters RFC 5280
//!   suggests for it; rustls, zenoh and x509-parser do not enforce that bound, and neither
//!   does this crate.
//!
//! # Certificates
//!
//! All keys are ECDSA P-256, signatures ECDSA with SHA-256.
//! - The CA: subject CN `ca.<FLEET>.flotilla`, self-signed, basic constraints (critical)
//!   `CA:true, pathlen:0`, key usage (critical) keyCertSign and cRLSign, a subject key
//!   identifier; valid [`Options::ca_days`] days (default [`DEFAULT_CA_DAYS`]).
//! - Each identity: subject CN as above, issued by the CA (with its authority key
//!   identifier), basic constraints (critical) `CA:false`, key usage (critical)
//!   digitalSignature, extended key usages serverAuth **and** clientAuth (a zenoh peer that
//!   listens and connects presents one certificate for both), subject alternative names
//!   `localhost`, IP `127.0.0.1` and the service's compose host name
//!   ([`Identity::host_name`]; none for the operator). Valid [`Options::days`] days (default
//!   [`DEFAULT_DAYS`]) from [`Options::not_before`], never past the CA's own expiry.
//! - Serial numbers are derived by rcgen from the public key (a new key, a new serial).
//!
//! # Files
//!
//! [`init`] fills one folder (created mode 0700 when it does not exist):
//!
//! ```text
//! ca.crt   ca.key                       the fleet CA (PEM; the key mode 0600)
//! <role>-<id>.crt   <role>-<id>.key     one pair per identity, e.g. follower-f1.crt
//! fleet.json                            the manifest
//! ```
//!
//! Private keys are PKCS#8 PEM, created with mode 0600 (never widened and then narrowed);
//! certificates and the manifest 0644. Every file is written to a temporary file in the same
//! folder and renamed over its name, so a reader never sees half a file. The manifest
//! ([`Manifest`]) holds the fleet's name, the CA and, per identity, its role, id, common name,
//! file names, serial and validity, sorted by role then id: the same inputs give the same
//! manifest apart from serials.
//!
//! # Re-issuing, adding a robot
//!
//! [`reissue`] loads the CA from the folder, makes a new key and certificate for one
//! identity, rewrites that identity's two files and its manifest entry, and leaves every
//! other file byte for byte as it was. With [`Options::add`] it also issues an identity the
//! manifest does not hold yet: that is how a new robot (`follower/f4`) joins a fleet without
//! touching the others' credentials. Without it, an identity the manifest lacks is refused
//! (a typo must not mint a credential).
//!
//! # Bundles
//!
//! [`bundle`] copies one identity's files out of the PKI folder (the CA's certificate, its
//! own certificate and key, and the fleet's policy) into a folder of its own, laid out the
//! same way: what a robot, a container or an operator's machine should hold instead of
//! the whole folder with the CA's key and every other identity's.
//!
//! # Crypto backend
//!
//! rcgen with `ring`, the backend zenoh's TLS link (rustls with `ring`) already uses; the
//! certificates are read back with `x509-parser`, which zenoh uses as well.

mod bundle;
mod error;
mod identity;
mod issue;
mod manifest;

pub use bundle::{Bundle, bundle};
pub use error::PkiError;
pub use identity::{
    FOLLOWERS_ID, Identity, PeerName, Role, ca_common_name, common_name, fleet_identities, identities,
    is_valid_name, parse_common_name,
};
pub use issue::{DEFAULT_CA_DAYS, DEFAULT_DAYS, MAX_DAYS, Options, init, reissue};
pub use manifest::{CaEntry, Entry, MANIFEST_FORMAT, Manifest};

/// The CA's certificate in a PKI folder.
pub const CA_CERTIFICATE: &str = "ca.crt";
/// The CA's private key in a PKI folder.
pub const CA_KEY: &str = "ca.key";
/// The manifest in a PKI folder.
pub const MANIFEST: &str = "fleet.json";

#[cfg(test)]
mod tests;
