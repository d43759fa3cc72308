//! `fleet.json`: what a PKI folder holds.

use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::issue::write_file;
use crate::{CA_CERTIFICATE, CA_KEY, Identity, MANIFEST, PkiError, Role, ca_common_name, is_valid_name};

/// The manifest's format version.
pub const MANIFEST_FORMAT: u32 = 1;

/// `fleet.json`: the fleet, its CA and its identities, sorted by role then id.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format: u32,
    /// The fleet's name.
    pub fleet: String,
    /// The fleet CA.
    pub ca: CaEntry,
    /// One entry per identity, sorted by role, then id.
    pub identities: Vec<Entry>,
}

/// The fleet CA in the manifest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaEntry {
    /// `ca.<fleet>.flotilla`.
    pub common_name: String,
    /// Its certificate's file name ([`CA_CERTIFICATE`]).
    pub certificate: String,
    /// Its key's file name ([`CA_KEY`]).
    pub key: String,
    /// Its serial number, upper-case hex (as `openssl x509 -serial` prints it).
    pub serial: String,
    /// Start of validity, RFC 3339 UTC.
    pub not_before: String,
    /// End of validity, RFC 3339 UTC.
    pub not_after: String,
}

/// One identity in the manifest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entry {
    /// Its role.
    pub role: Role,
    /// Its id.
    pub id: String,
    /// Its certificate's common name.
    pub common_name: String,
    /// Its certificate's file name (`<role>-<id>.crt`).
    pub certificate: String,
    /// Its key's file name (`<role>-<id>.key`).
    pub key: String,
    /// Its certificate's serial number, upper-case hex.
    pub serial: String,
    /// Start of validity, RFC 3339 UTC.
    pub not_before: String,
    /// End of validity, RFC 3339 UTC.
    pub not_after: String,
}

impl Entry {
    /// The identity it is for.
    pub fn identity(&self) -> Result<Identity, PkiError> {
        Identity::new(self.role, &self.id)
    }

    /// The end of its certificate's validity.
    pub fn expires(&self) -> Result<SystemTime, PkiError> {
        parse_time(&self.not_after)
    }
}

impl CaEntry {
    /// The end of the CA's validity.
    pub fn expires(&self) -> Result<SystemTime, PkiError> {
        parse_time(&self.not_after)
    }
}

/// RFC 3339 to a time ([`Manifest::load`] checks every time of the manifest with it).
fn parse_time(text: &str) -> Result<SystemTime, PkiError> {
    let bad = || PkiError::BadFile {
        path: MANIFEST.into(),
        reason: format!("`{text}` is not an RFC 3339 time after 1970"),
    };
    let t = time::OffsetDateTime::parse(text, &time::format_description::well_known::Rfc3339)
        .map_err(|_| bad())?;
    let secs = u64::try_from(t.unix_timestamp()).map_err(|_| bad())?;
    Ok(UNIX_EPOCH + Duration::from_secs(secs))
}

impl Manifest {
    /// Reads and checks `dir/fleet.json`.
    pub fn load(dir: &Path) -> Result<Self, PkiError> {
        let path = dir.join(MANIFEST);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(PkiError::MissingCa { dir: dir.to_owned(), file: MANIFEST });
            }
            Err(cause) => return Err(PkiError::Io { action: "read", path, cause }),
        };
        let bad = |reason: String| PkiError::BadFile { path: path.clone(), reason };
        let manifest: Manifest = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if manifest.format != MANIFEST_FORMAT {
            return Err(bad(format!("format {} is not {MANIFEST_FORMAT}", manifest.format)));
        }
        if !is_valid_name(&manifest.fleet) {
            return Err(bad(format!("fleet name `{}` is invalid", manifest.fleet)));
        }
        if manifest.ca.common_name != ca_common_name(&manifest.fleet)
            || manifest.ca.certificate != CA_CERTIFICATE
            || manifest.ca.key != CA_KEY
        {
            return Err(bad(format!("the CA entry is not fleet `{}`'s", manifest.fleet)));
        }
        for t in [&manifest.ca.not_before, &manifest.ca.not_after] {
            parse_time(t).map_err(|_| bad(format!("the CA's time `{t}` is not an RFC 3339 time")))?;
        }
        let mut previous: Option<Identity> = None;
        for entry in &manifest.identities {
            let identity = entry.identity().map_err(|e| bad(e.to_string()))?;
            if entry.common_name != identity.common_name(&manifest.fleet)
                || entry.certificate != identity.certificate_file()
                || entry.key != identity.key_file()
            {
                return Err(bad(format!("the entry of {identity} names the wrong common name or files")));
            }
            for t in [&entry.not_before, &entry.not_after] {
                parse_time(t).map_err(|_| bad(format!("{identity}'s time `{t}` is not an RFC 3339 time")))?;
            }
            if previous.as_ref().is_some_and(|p| *p >= identity) {
                return Err(bad(format!("the entry of {identity} is out of order or given twice")));
            }
            previous = Some(identity);
        }
        Ok(manifest)
    }

    /// The entry of `identity`, if the manifest holds it.
    #[must_use]
    pub fn entry(&self, identity: &Identity) -> Option<&Entry> {
        self.identities.iter().find(|e| e.role == identity.role() && e.id == identity.id())
    }

    /// The identities it holds, in order.
    pub fn identities(&self) -> impl Iterator<Item = Identity> + '_ {
        self.identities.iter().filter_map(|e| e.identity().ok())
    }

    /// Puts `entry` in, replacing the entry of the same identity, keeping the order.
    pub(crate) fn upsert(&mut self, entry: Entry) {
        let key = |e: &Entry| (e.role, e.id.clone());
        match self.identities.binary_search_by_key(&key(&entry), key) {
            Ok(at) => self.identities[at] = entry,
            Err(at) => self.identities.insert(at, entry),
        }
    }

    /// The manifest's text: pretty JSON and a final newline.
    #[must_use]
    pub fn to_json(&self) -> String {
        let mut text = serde_json::to_string_pretty(self).unwrap_or_default();
        text.push('\n');
        text
    }

    /// Writes `dir/fleet.json` (mode 0644, through a temporary file).
    pub(crate) fn write(&self, dir: &Path) -> Result<(), PkiError> {
        write_file(&dir.join(MANIFEST), self.to_json().as_bytes(), 0o644)
    }
}
