//! One identity's bundle: the files a peer of that identity needs, and no one else's key.
//!
//! A fleet's PKI folder holds the CA's key and every identity's key; a robot, a container
//! or an operator's laptop should hold only its own. [`bundle`] copies out of a PKI folder
//! the fleet CA's certificate, one identity's certificate and key, and any further files
//! named (the fleet's access-control policy), into a folder laid out like a PKI folder, so
//! the same `--pki DIR` option reads either.
//!
//! The copies take the owner and group of the bundle's folder: the one-shot service that
//! makes a compose fleet's PKI runs as root, and the operator's bundle lands in a folder on
//! the host that its user made (and so can read).

use std::fs;
use std::io::ErrorKind;
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};

use crate::issue::{make_private_dir, write_file};
use crate::{CA_CERTIFICATE, Identity, MANIFEST, Manifest, PkiError};

/// What [`bundle`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Bundle {
    /// The bundle's folder.
    pub dir: PathBuf,
    /// The files written, by name, in the order written.
    pub files: Vec<String>,
}

/// Copies `identity`'s bundle out of the PKI folder `dir` into `out` (created mode 0700 if
/// missing): `ca.crt`, the identity's certificate (0644) and key (0600), and each file of
/// `also` (0644; every one must be in `dir`). Files are written whole (a temporary file
/// renamed), so a peer reading the folder never sees half a key.
///
/// Refuses an identity the folder's manifest does not hold, and a bundle folder that is
/// the PKI folder itself.
pub fn bundle(dir: &Path, identity: &Identity, out: &Path, also: &[&str]) -> Result<Bundle, PkiError> {
    let manifest = Manifest::load(dir)?;
    if manifest.entry(identity).is_none() {
        let known = manifest.identities().map(|i| i.to_string()).collect::<Vec<_>>().join(", ");
        return Err(PkiError::UnknownIdentity {
            identity: identity.clone(),
            manifest: dir.join(MANIFEST),
            known,
        });
    }
    // Everything is read before anything is written: a missing file leaves no half bundle.
    let mut files = vec![(CA_CERTIFICATE.to_owned(), 0o644), (identity.certificate_file(), 0o644)];
    files.push((identity.key_file(), 0o600));
    files.extend(also.iter().map(|f| ((*f).to_owned(), 0o644)));
    let contents = files
        .iter()
        .map(|(name, _)| {
            let from = dir.join(name);
            fs::read(&from).map_err(|cause| PkiError::Io { action: "read", path: from, cause })
        })
        .collect::<Result<Vec<_>, _>>()?;
    match fs::metadata(out) {
        Ok(m) if m.is_dir() => {}
        Ok(_) => return Err(PkiError::BadFile { path: out.to_owned(), reason: "not a folder".into() }),
        Err(e) if e.kind() == ErrorKind::NotFound => make_private_dir(out)?,
        Err(cause) => return Err(PkiError::Io { action: "use the folder", path: out.to_owned(), cause }),
    }
    let same = |a: &Path, b: &Path| match (fs::canonicalize(a), fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same(dir, out) {
        return Err(PkiError::BadFile {
            path: out.to_owned(),
            reason: "is the PKI folder itself: a bundle goes in a folder of its own".into(),
        });
    }
    let owner =
        fs::metadata(out).map_err(|cause| PkiError::Io { action: "read", path: out.to_owned(), cause })?;
    let mut written = Vec::new();
    for ((name, mode), contents) in files.into_iter().zip(contents) {
        let to = out.join(&name);
        write_file(&to, &contents, mode)?;
        let made =
            fs::metadata(&to).map_err(|cause| PkiError::Io { action: "read", path: to.clone(), cause })?;
        if (made.uid(), made.gid()) != (owner.uid(), owner.gid()) {
            std::os::unix::fs::chown(&to, Some(owner.uid()), Some(owner.gid())).map_err(|cause| {
                PkiError::Io { action: "give the bundle folder's owner", path: to.clone(), cause }
            })?;
        }
        written.push(name);
    }
    Ok(Bundle { dir: out.to_owned(), files: written })
}
