//! Making the CA and the identities' keys and certificates, and writing them.

use std::collections::BTreeSet;
use std::fs::{self, DirBuilder, OpenOptions};
use std::io::{ErrorKind, Write as _};
use std::net::{IpAddr, Ipv4Addr};
use std::os::unix::fs::{DirBuilderExt as _, OpenOptionsExt as _};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer,
    KeyPair, KeyUsagePurpose, PKCS_ECDSA_P256_SHA256, SanType,
};
use time::OffsetDateTime;
use time::format_description::well_known::Rfc3339;

use crate::manifest::{CaEntry, Entry, MANIFEST_FORMAT, Manifest};
use crate::{CA_CERTIFICATE, CA_KEY, Identity, MANIFEST, PkiError, ca_common_name, is_valid_name};

/// Default validity of an identity's certificate, days.
pub const DEFAULT_DAYS: u32 = 825;
/// Default validity of the fleet CA, days.
pub const DEFAULT_CA_DAYS: u32 = 3650;
/// The longest validity accepted, days (100 years).
pub const MAX_DAYS: u32 = 36_500;

const SECONDS_PER_DAY: i64 = 86_400;

/// How to issue: validity, and what may be replaced or added.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Options {
    /// Start of every certificate's validity (whole seconds; the fraction is dropped). Passed
    /// in, not read from the clock, so that everything but the keys (and the serials, which
    /// derive from them) follows from the inputs.
    pub not_before: SystemTime,
    /// Validity of each identity's certificate, days; never past the CA's own expiry.
    pub days: u32,
    /// Validity of the CA, days ([`init`] only).
    pub ca_days: u32,
    /// [`init`]: replace a PKI already in the folder (its CA, every certificate; the files
    /// of identities no longer issued are removed).
    pub force: bool,
    /// [`reissue`]: issue an identity the manifest does not hold yet (a new robot).
    pub add: bool,
}

impl Options {
    /// [`DEFAULT_DAYS`], [`DEFAULT_CA_DAYS`], from `not_before`, replacing and adding nothing.
    #[must_use]
    pub fn new(not_before: SystemTime) -> Self {
        Self { not_before, days: DEFAULT_DAYS, ca_days: DEFAULT_CA_DAYS, force: false, add: false }
    }
}

/// Makes a fleet PKI in `out_dir`: a CA for `fleet`, and a key and certificate signed by it
/// for each of `identities`, and the manifest `fleet.json`. `out_dir` is created (mode 0700)
/// when it does not exist; an existing folder keeps its mode.
///
/// Refuses a folder that already holds a PKI (`ca.crt`, `ca.key` or `fleet.json`) unless
/// [`Options::force`]. Everything is made in memory before the first file is written.
pub fn init(
    fleet: &str,
    identities: &[Identity],
    out_dir: &Path,
    options: &Options,
) -> Result<Manifest, PkiError> {
    if !is_valid_name(fleet) {
        return Err(PkiError::BadFleet(fleet.to_owned()));
    }
    if identities.is_empty() {
        return Err(PkiError::NoIdentities);
    }
    let mut unique = BTreeSet::new();
    for identity in identities {
        if !unique.insert(identity) {
            return Err(PkiError::Duplicate(identity.clone()));
        }
    }
    check_days(options.days)?;
    check_days(options.ca_days)?;
    let not_before = whole_seconds(options.not_before)?;
    let ca_not_after = not_before + time::Duration::seconds(i64::from(options.ca_days) * SECONDS_PER_DAY);

    // What is there already: refuse, or note what to remove.
    let mut stale = Vec::new();
    match fs::metadata(out_dir) {
        Ok(m) if m.is_dir() => {
            for file in [CA_CERTIFICATE, CA_KEY, MANIFEST] {
                if exists(&out_dir.join(file))? && !options.force {
                    return Err(PkiError::CaExists { dir: out_dir.to_owned(), file });
                }
            }
            // A manifest that cannot be read names no files to remove: they stay.
            if let Ok(old) = Manifest::load(out_dir) {
                stale = old.identities().filter(|i| !unique.contains(i)).collect();
            }
        }
        Ok(_) => {
            return Err(PkiError::BadFile { path: out_dir.to_owned(), reason: "not a folder".into() });
        }
        Err(e) if e.kind() == ErrorKind::NotFound => make_private_dir(out_dir)?,
        Err(cause) => {
            return Err(PkiError::Io { action: "use the folder", path: out_dir.to_owned(), cause });
        }
    }

    // The CA.
    let ca_key = new_key("the CA's key")?;
    let mut ca_params = CertificateParams::default();
    ca_params.distinguished_name = subject(&ca_common_name(fleet));
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    ca_params.not_before = not_before;
    ca_params.not_after = ca_not_after;
    let ca_cert = ca_params.self_signed(&ca_key).map_err(certificate_error("the CA's certificate"))?;
    let ca_pem = ca_cert.pem();
    let ca_entry = CaEntry {
        common_name: ca_common_name(fleet),
        certificate: CA_CERTIFICATE.to_owned(),
        key: CA_KEY.to_owned(),
        serial: serial_of(ca_cert.der())?,
        not_before: rfc3339(not_before),
        not_after: rfc3339(ca_not_after),
    };
    let issuer = Issuer::new(ca_params, ca_key);

    // The identities.
    let mut manifest =
        Manifest { format: MANIFEST_FORMAT, fleet: fleet.to_owned(), ca: ca_entry, identities: Vec::new() };
    let mut issued = Vec::new();
    for identity in unique {
        let not_after = leaf_not_after(not_before, options.days, ca_not_after);
        let leaf = issue(fleet, identity, &issuer, not_before, not_after)?;
        manifest.upsert(leaf.entry.clone());
        issued.push(leaf);
    }

    // The files: the CA, the identities, then the manifest.
    write_file(&out_dir.join(CA_KEY), issuer.key().serialize_pem().as_bytes(), 0o600)?;
    write_file(&out_dir.join(CA_CERTIFICATE), ca_pem.as_bytes(), 0o644)?;
    for leaf in &issued {
        leaf.write(out_dir)?;
    }
    manifest.write(out_dir)?;
    for identity in stale {
        for file in [identity.certificate_file(), identity.key_file()] {
            remove_if_there(&out_dir.join(file))?;
        }
    }
    Ok(manifest)
}

/// Issues a new key and certificate for `identity` with the CA in `dir`, rewrites its two
/// files and its manifest entry, and leaves every other file as it was. Returns the new entry.
///
/// An identity the manifest does not hold is refused unless [`Options::add`] (then it is
/// added: a new robot). [`Options::ca_days`] and [`Options::force`] play no part.
pub fn reissue(dir: &Path, identity: &Identity, options: &Options) -> Result<Entry, PkiError> {
    check_days(options.days)?;
    let ca_cert_pem = read_pki_file(dir, CA_CERTIFICATE)?;
    let ca_key_pem = read_pki_file(dir, CA_KEY)?;
    let mut manifest = Manifest::load(dir)?;
    let ca = LoadedCa::new(dir, &manifest.fleet, &ca_cert_pem, &ca_key_pem)?;
    if manifest.entry(identity).is_none() && !options.add {
        let known = manifest.identities().map(|i| i.to_string()).collect::<Vec<_>>().join(", ");
        return Err(PkiError::UnknownIdentity {
            identity: identity.clone(),
            manifest: dir.join(MANIFEST),
            known,
        });
    }
    let not_before = whole_seconds(options.not_before)?;
    if not_before >= ca.not_after {
        return Err(PkiError::CaExpired(rfc3339(ca.not_after)));
    }
    let not_after = leaf_not_after(not_before, options.days, ca.not_after);
    let leaf = issue(&manifest.fleet, identity, &ca.issuer, not_before, not_after)?;
    leaf.write(dir)?;
    manifest.upsert(leaf.entry.clone());
    manifest.write(dir)?;
    Ok(leaf.entry)
}

/// The CA of a PKI folder, read back.
struct LoadedCa {
    issuer: Issuer<'static, KeyPair>,
    not_after: OffsetDateTime,
}

impl LoadedCa {
    /// The CA of `fleet` from its PEM files; checks that the key is the certificate's, that
    /// the certificate is a CA and that it is the fleet's.
    fn new(dir: &Path, fleet: &str, cert_pem: &str, key_pem: &str) -> Result<Self, PkiError> {
        let cert_path = dir.join(CA_CERTIFICATE);
        let bad_cert = |reason: String| PkiError::BadFile { path: cert_path.clone(), reason };
        let key = KeyPair::from_pem(key_pem).map_err(|e| PkiError::BadFile {
            path: dir.join(CA_KEY),
            reason: format!("not a private key: {e}"),
        })?;
        let (_, pem) = x509_parser::pem::parse_x509_pem(cert_pem.as_bytes())
            .map_err(|e| bad_cert(format!("not a PEM certificate: {e}")))?;
        let cert = pem.parse_x509().map_err(|e| bad_cert(format!("not a certificate: {e}")))?;
        let expected = ca_common_name(fleet);
        let cn = cert.subject().iter_common_name().next().and_then(|cn| cn.as_str().ok());
        if cn != Some(expected.as_str()) {
            return Err(bad_cert(format!("its common name is not `{expected}`: not fleet `{fleet}`'s CA")));
        }
        if !cert.is_ca() {
            return Err(bad_cert("not a CA certificate".into()));
        }
        if cert.public_key().subject_public_key.data.as_ref() != key.public_key_raw() {
            return Err(PkiError::BadFile {
                path: dir.join(CA_KEY),
                reason: format!("not the key of {}", cert_path.display()),
            });
        }
        let not_after = cert.validity().not_after.to_datetime();
        let issuer = Issuer::from_ca_cert_pem(cert_pem, key)
            .map_err(|e| bad_cert(format!("cannot sign with it: {e}")))?;
        Ok(Self { issuer, not_after })
    }
}

/// One identity's new key and certificate, and its manifest entry.
struct Leaf {
    identity: Identity,
    key_pem: String,
    cert_pem: String,
    entry: Entry,
}

impl Leaf {
    /// Writes the key (0600), then the certificate (0644).
    fn write(&self, dir: &Path) -> Result<(), PkiError> {
        write_file(&dir.join(self.identity.key_file()), self.key_pem.as_bytes(), 0o600)?;
        write_file(&dir.join(self.identity.certificate_file()), self.cert_pem.as_bytes(), 0o644)
    }
}

/// A new key and certificate for `identity`, signed by `issuer`.
fn issue(
    fleet: &str,
    identity: &Identity,
    issuer: &Issuer<'_, KeyPair>,
    not_before: OffsetDateTime,
    not_after: OffsetDateTime,
) -> Result<Leaf, PkiError> {
    let what = |thing: &str| format!("{thing} of {identity}");
    let key = new_key(&what("the key"))?;
    let cn = identity.common_name(fleet);
    let mut params = CertificateParams::default();
    params.distinguished_name = subject(&cn);
    params.is_ca = IsCa::ExplicitNoCa;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    params.extended_key_usages =
        vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    params.use_authority_key_identifier_extension = true;
    let mut dns = vec!["localhost".to_owned()];
    dns.extend(identity.host_name());
    for name in dns {
        let name = name.try_into().map_err(certificate_error(&what("the host name")))?;
        params.subject_alt_names.push(SanType::DnsName(name));
    }
    params.subject_alt_names.push(SanType::IpAddress(IpAddr::V4(Ipv4Addr::LOCALHOST)));
    params.not_before = not_before;
    params.not_after = not_after;
    let cert = params.signed_by(&key, issuer).map_err(certificate_error(&what("the certificate")))?;
    let entry = Entry {
        role: identity.role(),
        id: identity.id().to_owned(),
        common_name: cn,
        certificate: identity.certificate_file(),
        key: identity.key_file(),
        serial: serial_of(cert.der())?,
        not_before: rfc3339(not_before),
        not_after: rfc3339(not_after),
    };
    Ok(Leaf { identity: identity.clone(), key_pem: key.serialize_pem(), cert_pem: cert.pem(), entry })
}

/// A subject with only a common name (rcgen's default CN is "rcgen self signed cert").
fn subject(cn: &str) -> DistinguishedName {
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, cn);
    dn
}

fn new_key(what: &str) -> Result<KeyPair, PkiError> {
    KeyPair::generate_for(&PKCS_ECDSA_P256_SHA256).map_err(certificate_error(what))
}

fn certificate_error(what: &str) -> impl FnOnce(rcgen::Error) -> PkiError + '_ {
    move |cause| PkiError::Certificate { what: what.to_owned(), cause }
}

/// The serial number of a DER certificate, upper-case hex.
fn serial_of(der: &[u8]) -> Result<String, PkiError> {
    let (_, cert) = x509_parser::parse_x509_certificate(der).map_err(|_| PkiError::Certificate {
        what: "a certificate that reads back".into(),
        cause: rcgen::Error::CouldNotParseCertificate,
    })?;
    Ok(cert.raw_serial().iter().map(|b| format!("{b:02X}")).collect())
}

fn check_days(days: u32) -> Result<(), PkiError> {
    if days == 0 || days > MAX_DAYS {
        return Err(PkiError::BadValidity { days, max: MAX_DAYS });
    }
    Ok(())
}

/// `t` to whole seconds, as X.509 times hold it.
fn whole_seconds(t: SystemTime) -> Result<OffsetDateTime, PkiError> {
    let secs = t.duration_since(UNIX_EPOCH).map_err(|_| PkiError::BadStart)?.as_secs();
    let secs = i64::try_from(secs).map_err(|_| PkiError::BadStart)?;
    // Room for the longest validity after it, within X.509's year 9999.
    let start = OffsetDateTime::from_unix_timestamp(secs).map_err(|_| PkiError::BadStart)?;
    if start.year() > 9999 - 101 {
        return Err(PkiError::BadStart);
    }
    Ok(start)
}

/// `days` after `not_before`, but not past `ca_not_after`.
fn leaf_not_after(not_before: OffsetDateTime, days: u32, ca_not_after: OffsetDateTime) -> OffsetDateTime {
    (not_before + time::Duration::seconds(i64::from(days) * SECONDS_PER_DAY)).min(ca_not_after)
}

fn rfc3339(t: OffsetDateTime) -> String {
    t.format(&Rfc3339).unwrap_or_else(|_| t.unix_timestamp().to_string())
}

fn exists(path: &Path) -> Result<bool, PkiError> {
    match fs::symlink_metadata(path) {
        Ok(_) => Ok(true),
        Err(e) if e.kind() == ErrorKind::NotFound => Ok(false),
        Err(cause) => Err(PkiError::Io { action: "read", path: path.to_owned(), cause }),
    }
}

/// Creates `dir` mode 0700 (its missing parents with the default mode).
pub(crate) fn make_private_dir(dir: &Path) -> Result<(), PkiError> {
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).map_err(|cause| PkiError::Io {
            action: "create the folder",
            path: parent.to_owned(),
            cause,
        })?;
    }
    DirBuilder::new().mode(0o700).create(dir).map_err(|cause| PkiError::Io {
        action: "create the folder",
        path: dir.to_owned(),
        cause,
    })
}

/// The text of `dir/file`; a missing file is a missing PKI.
fn read_pki_file(dir: &Path, file: &'static str) -> Result<String, PkiError> {
    let path = dir.join(file);
    fs::read_to_string(&path).map_err(|cause| match cause.kind() {
        ErrorKind::NotFound => PkiError::MissingCa { dir: dir.to_owned(), file },
        _ => PkiError::Io { action: "read", path, cause },
    })
}

fn remove_if_there(path: &Path) -> Result<(), PkiError> {
    match fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == ErrorKind::NotFound => Ok(()),
        Err(cause) => Err(PkiError::Io { action: "remove", path: path.to_owned(), cause }),
    }
}

/// Writes `contents` to `path` with permissions `mode`: to a temporary file in the same
/// folder, created with that mode (a key is never readable by others, not even for a
/// moment), then renamed over `path`.
pub(crate) fn write_file(path: &Path, contents: &[u8], mode: u32) -> Result<(), PkiError> {
    let io_error = |cause| PkiError::Io { action: "write", path: path.to_owned(), cause };
    let tmp = temporary_name(path);
    remove_if_there(&tmp)?;
    let written = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .open(&tmp)
        .and_then(|mut file| file.write_all(contents).and_then(|()| file.sync_all()))
        .and_then(|()| fs::rename(&tmp, path));
    if let Err(cause) = written {
        let _ = fs::remove_file(&tmp);
        return Err(io_error(cause));
    }
    Ok(())
}

/// `.<name>.tmp` next to `path`.
fn temporary_name(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp"))
}
