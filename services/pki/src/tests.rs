//! Tests: names, and PKIs made in temporary folders read back with x509-parser and verified
//! with rustls-webpki (the verifier zenoh's TLS uses).

use std::collections::BTreeMap;
use std::os::unix::fs::PermissionsExt as _;
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use rustls_pki_types::{CertificateDer, ServerName, UnixTime};
use x509_parser::certificate::X509Certificate;
use x509_parser::extensions::GeneralName;

use super::*;

/// 2026-01-01T00:00:00Z.
const START: u64 = 1_767_225_600;

fn start() -> SystemTime {
    UNIX_EPOCH + Duration::from_secs(START)
}

fn options() -> Options {
    Options::new(start())
}

fn paper() -> Vec<Identity> {
    let text = flotilla_scenario::presets::text("paper-fit").unwrap();
    identities(&flotilla_scenario::parse(text, "preset:paper-fit").unwrap()).unwrap()
}

fn id(text: &str) -> Identity {
    text.parse().unwrap()
}

/// Every file of a folder and its bytes.
fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap())
        })
        .collect()
}

fn der_of(dir: &Path, file: &str) -> Vec<u8> {
    let pem = std::fs::read(dir.join(file)).unwrap();
    let (_, pem) = x509_parser::pem::parse_x509_pem(&pem).unwrap();
    assert_eq!(pem.label, "CERTIFICATE");
    pem.contents
}

fn parse(der: &[u8]) -> X509Certificate<'_> {
    let (rest, cert) = x509_parser::parse_x509_certificate(der).unwrap();
    assert!(rest.is_empty());
    cert
}

fn cn_of(cert: &X509Certificate<'_>) -> String {
    let mut names = cert.subject().iter_common_name();
    let cn = names.next().unwrap().as_str().unwrap().to_owned();
    assert!(names.next().is_none(), "one common name");
    cn
}

fn mode(path: &Path) -> u32 {
    std::fs::metadata(path).unwrap().permissions().mode() & 0o777
}

/// Verifies `leaf` against the CA with webpki, as a TLS server and as a TLS client, at
/// `at`, and for every name in `names`.
fn verify_with_webpki(ca_der: &[u8], leaf_der: &[u8], at: SystemTime, names: &[&str]) -> Result<(), String> {
    let ca = CertificateDer::from(ca_der.to_vec());
    let anchor = webpki::anchor_from_trusted_cert(&ca).map_err(|e| e.to_string())?;
    let leaf = CertificateDer::from(leaf_der.to_vec());
    let leaf = webpki::EndEntityCert::try_from(&leaf).map_err(|e| e.to_string())?;
    let time = UnixTime::since_unix_epoch(at.duration_since(UNIX_EPOCH).unwrap());
    for usage in [webpki::KeyUsage::server_auth(), webpki::KeyUsage::client_auth()] {
        leaf.verify_for_usage(
            webpki::ALL_VERIFICATION_ALGS,
            std::slice::from_ref(&anchor),
            &[],
            time,
            usage,
            None,
            None,
        )
        .map_err(|e| e.to_string())?;
    }
    for name in names {
        let name = ServerName::try_from(*name).map_err(|e| e.to_string())?;
        leaf.verify_is_valid_for_subject_name(&name).map_err(|e| e.to_string())?;
    }
    Ok(())
}

#[test]
fn the_paper_fleet_has_ten_identities_in_order() {
    let names: Vec<String> = paper().iter().map(ToString::to_string).collect();
    assert_eq!(
        names,
        [
            "plant/plant",
            "leader/leader",
            "follower/f1",
            "follower/f2",
            "follower/f3",
            "followers/all",
            "recorder/recorder",
            "analysis/analysis",
            "live/live",
            "operator/operator"
        ]
    );
    let dup = fleet_identities("leader", ["f1", "f1"]).unwrap_err();
    assert_eq!(dup.to_string(), "identity follower/f1 is given twice");
}

#[test]
fn common_names_follow_the_scheme_and_parse_back() {
    assert_eq!(common_name("demo", "plant", "plant"), "plant.plant.demo.flotilla");
    assert_eq!(id("follower/f1").common_name("demo"), "follower.f1.demo.flotilla");
    assert_eq!(Identity::followers().common_name("demo"), "followers.all.demo.flotilla");
    assert_eq!(Identity::operator().common_name("demo"), "operator.operator.demo.flotilla");
    assert_eq!(ca_common_name("demo"), "ca.demo.flotilla");
    for identity in paper() {
        for fleet in ["demo", "a-b_C9", &"x".repeat(64)] {
            let parsed = parse_common_name(&identity.common_name(fleet)).unwrap();
            assert_eq!(parsed, PeerName { fleet: fleet.to_owned(), identity: identity.clone() });
        }
    }
    // A robot named `all` is a follower, not the multi-follower identity.
    let all = parse_common_name("follower.all.demo.flotilla").unwrap();
    assert_eq!(all.identity.role(), Role::Follower);
    assert_ne!(all.identity, Identity::followers());
    for not_a_peer in [
        "ca.demo.flotilla",
        "pilot.p1.demo.flotilla",
        "follower.f1.demo.example",
        "follower.f1.demo.flotilla.",
        "x.follower.f1.demo.flotilla",
        "follower..demo.flotilla",
        "follower.f 1.demo.flotilla",
        "plant.p2.demo.flotilla",
        "followers.f1.demo.flotilla",
        "follower.f1.de/mo.flotilla",
        "",
    ] {
        assert_eq!(parse_common_name(not_a_peer), None, "{not_a_peer}");
    }
}

#[test]
fn identities_parse_with_precise_errors() {
    assert_eq!(id("follower/f1"), Identity::follower("f1").unwrap());
    assert_eq!(id("leader/L-1"), Identity::leader("L-1").unwrap());
    for (text, message) in [
        ("follower", "identity `follower` is not ROLE/ID (e.g. follower/f1, plant/plant)"),
        (
            "pilot/p1",
            "unknown role `pilot`: the roles are plant, leader, follower, followers, recorder, analysis, operator",
        ),
        ("plant/p2", "the plant identity is plant/plant, not plant/p2"),
        ("followers/f1", "the followers identity is followers/all, not followers/f1"),
        ("follower/f 1", "follower id `f 1` is invalid: use 1-64 characters from [A-Za-z0-9_-]"),
        ("follower/", "follower id `` is invalid: use 1-64 characters from [A-Za-z0-9_-]"),
        ("follower/a/b", "follower id `a/b` is invalid: use 1-64 characters from [A-Za-z0-9_-]"),
    ] {
        assert_eq!(text.parse::<Identity>().unwrap_err().to_string(), message, "{text}");
    }
    assert_eq!(id("follower/f1").host_name().as_deref(), Some("follower-f1"));
    assert_eq!(id("leader/l7").host_name().as_deref(), Some("leader"));
    assert_eq!(Identity::operator().host_name(), None);
    assert_eq!(id("follower/f_1").host_name(), None, "not a DNS label");
}

#[test]
fn init_makes_a_ca_and_certificates_that_verify() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("pki");
    let manifest = init("demo", &paper(), &dir, &options()).unwrap();
    assert_eq!(manifest, Manifest::load(&dir).unwrap());

    let mut expected: Vec<String> =
        ["ca.crt", "ca.key", "fleet.json"].iter().map(|s| (*s).to_owned()).collect();
    for identity in paper() {
        expected.push(identity.certificate_file());
        expected.push(identity.key_file());
    }
    expected.sort();
    assert_eq!(snapshot(&dir).into_keys().collect::<Vec<_>>(), expected);

    // The CA.
    let ca_der = der_of(&dir, "ca.crt");
    let ca = parse(&ca_der);
    assert_eq!(cn_of(&ca), "ca.demo.flotilla");
    assert_eq!(ca.subject(), ca.issuer());
    ca.verify_signature(None).unwrap();
    let bc = ca.basic_constraints().unwrap().unwrap();
    assert!(bc.critical && bc.value.ca);
    assert_eq!(bc.value.path_len_constraint, Some(0));
    let ku = ca.key_usage().unwrap().unwrap().value;
    assert!(ku.key_cert_sign() && ku.crl_sign() && !ku.digital_signature());
    assert_eq!(ca.validity().not_before.timestamp(), START as i64);
    assert_eq!(ca.validity().not_after.timestamp(), START as i64 + i64::from(DEFAULT_CA_DAYS) * 86_400);
    assert_eq!(manifest.ca.serial, ca.raw_serial().iter().map(|b| format!("{b:02X}")).collect::<String>());
    assert_eq!(manifest.ca.not_before, "2026-01-01T00:00:00Z");

    // Every identity.
    let at = start() + Duration::from_secs(86_400);
    for identity in paper() {
        let der = der_of(&dir, &identity.certificate_file());
        let cert = parse(&der);
        let entry = manifest.entry(&identity).unwrap();
        assert_eq!(cn_of(&cert), identity.common_name("demo"));
        assert_eq!(entry.common_name, identity.common_name("demo"));
        assert_eq!(cert.issuer(), ca.subject());
        cert.verify_signature(Some(ca.public_key())).unwrap();
        assert!(cert.verify_signature(None).is_err(), "not self-signed");
        assert!(!cert.is_ca());
        let eku = cert.extended_key_usage().unwrap().unwrap().value;
        assert!(eku.server_auth && eku.client_auth && !eku.any && eku.other.is_empty());
        assert!(cert.key_usage().unwrap().unwrap().value.digital_signature());
        let sans = &cert.subject_alternative_name().unwrap().unwrap().value.general_names;
        let mut dns = vec!["localhost".to_owned()];
        dns.extend(identity.host_name());
        let found_dns: Vec<String> = sans
            .iter()
            .filter_map(|n| match n {
                GeneralName::DNSName(d) => Some((*d).to_owned()),
                _ => None,
            })
            .collect();
        assert_eq!(found_dns, dns, "{identity}");
        assert!(sans.iter().any(|n| matches!(n, GeneralName::IPAddress(ip) if *ip == [127, 0, 0, 1])));
        assert_eq!(cert.validity().not_before.timestamp(), START as i64);
        assert_eq!(cert.validity().not_after.timestamp(), START as i64 + i64::from(DEFAULT_DAYS) * 86_400);
        assert_eq!(entry.not_after, "2028-04-05T00:00:00Z");
        let mut names = vec!["localhost", "127.0.0.1"];
        let host = identity.host_name();
        names.extend(host.as_deref());
        verify_with_webpki(&ca_der, &der, at, &names).unwrap();
        assert!(verify_with_webpki(&ca_der, &der, at, &["plant-2"]).is_err(), "not valid for another host");
        let expired = start() + Duration::from_secs(u64::from(DEFAULT_DAYS) * 86_400 + 1);
        assert!(verify_with_webpki(&ca_der, &der, expired, &[]).is_err(), "expired");

        // The key is the certificate's.
        let key = rcgen::KeyPair::from_pem(&std::fs::read_to_string(dir.join(identity.key_file())).unwrap())
            .unwrap();
        assert_eq!(cert.public_key().subject_public_key.data.as_ref(), key.public_key_raw());
        assert!(
            std::fs::read_to_string(dir.join(identity.key_file()))
                .unwrap()
                .starts_with("-----BEGIN PRIVATE KEY-----\n")
        );
    }

    // Another fleet's CA does not vouch for these certificates.
    let other = tmp.path().join("other");
    init("demo", &paper(), &other, &options()).unwrap();
    let leaf = der_of(&dir, "plant-plant.crt");
    assert!(verify_with_webpki(&der_of(&other, "ca.crt"), &leaf, at, &[]).is_err());
}

#[test]
fn keys_are_0600_and_the_folder_0700() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("a/b/pki");
    init("demo", &paper(), &dir, &options()).unwrap();
    assert_eq!(mode(&dir), 0o700);
    for (name, _) in snapshot(&dir) {
        let m = mode(&dir.join(&name));
        if name.ends_with(".key") {
            assert_eq!(m, 0o600, "{name}");
        } else {
            assert_eq!(m & 0o022, 0, "{name}: {m:o}");
        }
    }
    reissue(&dir, &id("follower/f1"), &options()).unwrap();
    assert_eq!(mode(&dir.join("follower-f1.key")), 0o600);
    // No temporary file stays behind.
    assert!(snapshot(&dir).keys().all(|n| !n.ends_with(".tmp")));
}

#[test]
fn the_manifest_follows_from_the_inputs_apart_from_serials() {
    let tmp = tempfile::tempdir().unwrap();
    let blank = |dir: &Path| {
        let mut m = Manifest::load(dir).unwrap();
        m.ca.serial.clear();
        for e in &mut m.identities {
            e.serial.clear();
        }
        m.to_json()
    };
    // The identities given in another order make the same manifest.
    let mut reversed = paper();
    reversed.reverse();
    let a = init("demo", &paper(), &tmp.path().join("a"), &options()).unwrap();
    init("demo", &reversed, &tmp.path().join("b"), &options()).unwrap();
    assert_eq!(blank(&tmp.path().join("a")), blank(&tmp.path().join("b")));
    let entries: Vec<Identity> = a.identities().collect();
    assert_eq!(entries, paper());
    // Fresh keys, fresh serials.
    let serials: std::collections::BTreeSet<&str> = a.identities.iter().map(|e| e.serial.as_str()).collect();
    assert_eq!(serials.len(), a.identities.len());
    let text = std::fs::read_to_string(tmp.path().join("a/fleet.json")).unwrap();
    assert!(text.contains("\"common_name\": \"follower.f2.demo.flotilla\""), "{text}");
    assert!(text.contains("\"role\": \"followers\""), "{text}");
}

#[test]
fn reissue_rewrites_one_identity_and_nothing_else() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let before_manifest = init("demo", &paper(), dir, &options()).unwrap();
    let before = snapshot(dir);
    let later = Options::new(start() + Duration::from_secs(3600));
    let entry = reissue(dir, &id("follower/f2"), &later).unwrap();
    let after = snapshot(dir);
    let changed: Vec<&str> =
        before.iter().filter(|(name, bytes)| after[*name] != **bytes).map(|(n, _)| n.as_str()).collect();
    assert_eq!(changed, ["fleet.json", "follower-f2.crt", "follower-f2.key"]);
    assert_eq!(before.len(), after.len());

    // Only f2's entry changed in the manifest.
    let after_manifest = Manifest::load(dir).unwrap();
    for (b, a) in before_manifest.identities.iter().zip(&after_manifest.identities) {
        if b.id == "f2" {
            assert_eq!(a, &entry);
            assert_ne!(a.serial, b.serial);
            assert_eq!(a.not_before, "2026-01-01T01:00:00Z");
        } else {
            assert_eq!(a, b);
        }
    }
    assert_eq!(before_manifest.ca, after_manifest.ca);

    // The new certificate is f2's and verifies against the unchanged CA.
    let der = der_of(dir, "follower-f2.crt");
    let cert = parse(&der);
    assert_eq!(cn_of(&cert), "follower.f2.demo.flotilla");
    let ca_der = der_of(dir, "ca.crt");
    cert.verify_signature(Some(parse(&ca_der).public_key())).unwrap();
    verify_with_webpki(&ca_der, &der, later.not_before + Duration::from_secs(1), &["follower-f2"]).unwrap();
}

#[test]
fn reissue_adds_a_robot_only_when_asked() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    init("demo", &paper(), dir, &options()).unwrap();
    let before = snapshot(dir);
    let err = reissue(dir, &id("follower/f4"), &options()).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!(
            "identity follower/f4 is not in {}/fleet.json (it holds plant/plant, leader/leader, follower/f1, \
             follower/f2, follower/f3, followers/all, recorder/recorder, analysis/analysis, live/live, operator/operator); \
             to issue a new identity, such as a new robot, give --add",
            dir.display()
        )
    );
    assert_eq!(snapshot(dir), before, "a refusal writes nothing");

    let add = Options { add: true, ..options() };
    reissue(dir, &id("follower/f4"), &add).unwrap();
    let after = snapshot(dir);
    let mut new: Vec<&str> = after.keys().filter(|n| !before.contains_key(*n)).map(String::as_str).collect();
    new.sort_unstable();
    assert_eq!(new, ["follower-f4.crt", "follower-f4.key"]);
    for (name, bytes) in &before {
        if name != "fleet.json" {
            assert_eq!(&after[name], bytes, "{name}");
        }
    }
    let order: Vec<String> = Manifest::load(dir).unwrap().identities().map(|i| i.to_string()).collect();
    assert_eq!(order[2..6], ["follower/f1", "follower/f2", "follower/f3", "follower/f4"]);
    verify_with_webpki(&der_of(dir, "ca.crt"), &der_of(dir, "follower-f4.crt"), start(), &["follower-f4"])
        .unwrap();
}

#[test]
fn init_refuses_an_existing_pki_unless_forced() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let six = fleet_identities("leader", ["f1", "f2", "f3", "f4"]).unwrap();
    init("demo", &six, dir, &options()).unwrap();
    let before = snapshot(dir);
    let err = init("demo", &paper(), dir, &options()).unwrap_err();
    assert!(matches!(err, PkiError::CaExists { file: "ca.crt", .. }), "{err:?}");
    assert_eq!(
        err.to_string(),
        format!(
            "{} already holds a fleet PKI (ca.crt is there): not replaced; give --force to replace the CA and \
             every certificate of the fleet",
            dir.display()
        )
    );
    assert_eq!(snapshot(dir), before);
    // Any one of the three files is a PKI.
    std::fs::remove_file(dir.join("ca.crt")).unwrap();
    std::fs::remove_file(dir.join("ca.key")).unwrap();
    assert!(matches!(
        init("demo", &paper(), dir, &options()),
        Err(PkiError::CaExists { file: "fleet.json", .. })
    ));

    // Forced: a new CA, and the files of identities no longer issued are gone.
    let forced = Options { force: true, ..options() };
    init("demo", &paper(), dir, &forced).unwrap();
    let after = snapshot(dir);
    assert!(!after.contains_key("follower-f4.crt") && !after.contains_key("follower-f4.key"));
    assert_ne!(after["plant-plant.crt"], before["plant-plant.crt"]);
    assert_eq!(after.len(), 3 + 2 * paper().len());
}

#[test]
fn bad_inputs_are_refused_precisely() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("pki");
    for fleet in ["", "de mo", "demo.x", &"x".repeat(65)] {
        let err = init(fleet, &paper(), &dir, &options()).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!("fleet name `{fleet}` is invalid: use 1-64 characters from [A-Za-z0-9_-]")
        );
    }
    assert_eq!(init("demo", &[], &dir, &options()).unwrap_err().to_string(), "no identities to issue");
    let twice = [Identity::plant(), Identity::plant()];
    assert_eq!(
        init("demo", &twice, &dir, &options()).unwrap_err().to_string(),
        "identity plant/plant is given twice"
    );
    for days in [0, MAX_DAYS + 1] {
        let err = init("demo", &paper(), &dir, &Options { days, ..options() }).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!("a validity of {days} days is out of range: give 1 to 36500 days")
        );
    }
    let before_1970 = Options::new(UNIX_EPOCH - Duration::from_secs(1));
    assert!(matches!(init("demo", &paper(), &dir, &before_1970), Err(PkiError::BadStart)));
    assert!(!dir.exists(), "nothing made for bad inputs");

    // No PKI to reissue from.
    std::fs::create_dir(&dir).unwrap();
    let err = reissue(&dir, &Identity::plant(), &options()).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!("no fleet PKI in {}: ca.crt is missing (make one with `flotilla pki init`)", dir.display())
    );
    assert_eq!(
        Manifest::load(&dir).unwrap_err().to_string(),
        format!(
            "no fleet PKI in {}: fleet.json is missing (make one with `flotilla pki init`)",
            dir.display()
        )
    );

    // A folder that cannot be made: the OS's cause once, and no source() repeating it.
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let err = init("demo", &paper(), &file.join("pki"), &options()).unwrap_err();
    let text = err.to_string();
    assert_eq!(text, format!("cannot use the folder {}/pki: Not a directory (os error 20)", file.display()));
    assert!(std::error::Error::source(&err).is_none());
    let err = init("demo", &paper(), &file, &options()).unwrap_err();
    assert_eq!(err.to_string(), format!("{}: not a folder", file.display()));

    // A folder that cannot be written (only checkable without root's privileges).
    let locked = tmp.path().join("locked");
    std::fs::create_dir(&locked).unwrap();
    std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o500)).unwrap();
    if std::fs::write(locked.join("probe"), "x").is_err() {
        let err = init("demo", &paper(), &locked, &options()).unwrap_err();
        let text = err.to_string();
        assert!(text.starts_with(&format!("cannot write {}/ca.key: ", locked.display())), "{text}");
        assert_eq!(text.matches("denied").count(), 1, "{text}");
    }
    std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o700)).unwrap();
}

#[test]
fn a_ca_key_that_is_not_the_certificates_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    init("demo", &paper(), &a, &options()).unwrap();
    init("demo", &paper(), &b, &options()).unwrap();
    std::fs::copy(b.join("ca.key"), a.join("ca.key")).unwrap();
    let err = reissue(&a, &Identity::plant(), &options()).unwrap_err();
    assert_eq!(err.to_string(), format!("{}/ca.key: not the key of {}/ca.crt", a.display(), a.display()));

    // Another fleet's CA under this fleet's manifest.
    let c = tmp.path().join("c");
    init("other", &paper(), &c, &options()).unwrap();
    for file in ["ca.crt", "ca.key"] {
        std::fs::copy(c.join(file), b.join(file)).unwrap();
    }
    let err = reissue(&b, &Identity::plant(), &options()).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!("{}/ca.crt: its common name is not `ca.demo.flotilla`: not fleet `demo`'s CA", b.display())
    );

    // A manifest edited by hand.
    let manifest = a.join("fleet.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, text.replace("follower.f1.demo", "follower.f9.demo")).unwrap();
    let err = Manifest::load(&a).unwrap_err();
    assert_eq!(
        err.to_string(),
        format!("{}: the entry of follower/f1 names the wrong common name or files", manifest.display())
    );
}

#[test]
fn no_certificate_outlives_the_ca() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let short = Options { ca_days: 10, ..options() };
    let manifest = init("demo", &paper(), dir, &short).unwrap();
    assert_eq!(manifest.ca.not_after, "2026-01-11T00:00:00Z");
    assert!(manifest.identities.iter().all(|e| e.not_after == manifest.ca.not_after));
    assert_eq!(manifest.ca.expires().unwrap(), start() + Duration::from_secs(10 * 86_400));

    let late = Options::new(start() + Duration::from_secs(10 * 86_400));
    let before = snapshot(dir);
    let err = reissue(dir, &Identity::plant(), &late).unwrap_err();
    assert_eq!(
        err.to_string(),
        "the fleet CA expired on 2026-01-11T00:00:00Z: make a new PKI with `flotilla pki init --force`"
    );
    assert_eq!(snapshot(dir), before);
}

#[test]
fn long_names_make_certificates_that_read_back() {
    let tmp = tempfile::tempdir().unwrap();
    let fleet = "F".repeat(64);
    let robot = "r".repeat(64);
    let ids = fleet_identities(&robot, [robot.replace('r', "s")]).unwrap();
    init(&fleet, &ids, tmp.path(), &options()).unwrap();
    for identity in ids {
        let der = der_of(tmp.path(), &identity.certificate_file());
        let cn = cn_of(&parse(&der));
        assert_eq!(parse_common_name(&cn).unwrap(), PeerName { fleet: fleet.clone(), identity });
        verify_with_webpki(&der_of(tmp.path(), "ca.crt"), &der, start(), &["localhost"]).unwrap();
    }
}

#[test]
fn a_bundle_holds_one_identitys_files_and_no_other_key() {
    let tmp = tempfile::tempdir().unwrap();
    let pki = tmp.path().join("pki");
    init("demo", &paper(), &pki, &options()).unwrap();
    std::fs::write(pki.join("policy.json"), "{}\n").unwrap();
    let out = tmp.path().join("bundles/follower-f1");
    let made = bundle(&pki, &id("follower/f1"), &out, &["policy.json"]).unwrap();
    assert_eq!(made.files, ["ca.crt", "follower-f1.crt", "follower-f1.key", "policy.json"]);
    let files = snapshot(&out);
    assert_eq!(
        files.keys().collect::<Vec<_>>(),
        ["ca.crt", "follower-f1.crt", "follower-f1.key", "policy.json"]
    );
    for (name, bytes) in &files {
        assert_eq!(bytes, &std::fs::read(pki.join(name)).unwrap(), "{name} is not a copy");
    }
    assert_eq!(mode(&out.join("follower-f1.key")), 0o600);
    assert_eq!(mode(&out.join("follower-f1.crt")), 0o644);
    assert_eq!(mode(&out), 0o700);
    // Made again (a restarted init service): the same files, nothing added.
    bundle(&pki, &id("follower/f1"), &out, &["policy.json"]).unwrap();
    assert_eq!(snapshot(&out), files);
}

#[test]
fn a_bundle_is_refused_for_an_unknown_identity_a_missing_file_or_the_pki_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let pki = tmp.path().join("pki");
    init("demo", &paper(), &pki, &options()).unwrap();
    let out = tmp.path().join("b");
    let err = bundle(&pki, &id("follower/f9"), &out, &[]).unwrap_err().to_string();
    assert!(err.contains("follower/f9") && err.contains("follower/f1"), "{err}");
    assert!(!out.exists(), "a refused bundle made its folder");
    let err = bundle(&pki, &id("follower/f1"), &out, &["policy.json"]).unwrap_err().to_string();
    assert!(err.contains("policy.json"), "{err}");
    assert!(!out.exists(), "a bundle missing a file was half made");
    let err = bundle(&pki, &id("follower/f1"), &pki, &[]).unwrap_err().to_string();
    assert!(err.contains("the PKI folder itself"), "{err}");
    let err = bundle(&tmp.path().join("none"), &id("follower/f1"), &out, &[]).unwrap_err().to_string();
    assert!(err.contains("fleet.json"), "{err}");
}
