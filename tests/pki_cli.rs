//! `flotilla pki` as an operator runs it: `init` makes the paper fleet's CA, keys and
//! certificates with private keys mode 0600; `list` shows them; `reissue` rewrites one
//! identity's files and no other; an existing CA is not replaced without `--force`; an
//! identity the fleet does not have is refused unless `--add`; `init --keep` changes nothing
//! when run again and adds only what a larger scenario adds; `--bundles` and `bundle` copy
//! out one identity's files and no other key; each failure exits non-zero with one clear
//! line.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::collections::BTreeMap;
use std::os::unix::fs::PermissionsExt as _;
use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use flotilla_e2e::{binary, run_with_timeout};

/// The paper's identities as ROLE/ID, in the manifest's order.
const PAPER: [&str; 10] = [
    "plant/plant",
    "leader/leader",
    "follower/f1",
    "follower/f2",
    "follower/f3",
    "followers/all",
    "recorder/recorder",
    "analysis/analysis",
    "live/live",
    "operator/operator",
];

fn flotilla(args: &[&str]) -> Output {
    run_with_timeout(Command::new(binary("flotilla")).args(args), Duration::from_secs(60))
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn ok(args: &[&str]) -> String {
    let o = flotilla(args);
    assert!(o.status.success(), "flotilla {args:?} failed: {}", stderr(&o));
    stdout(&o)
}

/// Runs a command that must fail with exit status 1 and one `error:` line; that line.
fn fails(args: &[&str]) -> String {
    let o = flotilla(args);
    assert_eq!(o.status.code(), Some(1), "flotilla {args:?}: {}{}", stdout(&o), stderr(&o));
    let err = stderr(&o);
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one line: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    lines[0].to_owned()
}

fn init(dir: &Path, extra: &[&str]) -> Output {
    let args = [
        &["pki", "init", "--fleet", "demo", "--scenario", "preset:paper-fit", "--out"][..],
        &[dir.to_str().unwrap()],
    ]
    .concat();
    flotilla(&[&args[..], extra].concat())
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

fn mode(path: &Path) -> u32 {
    std::fs::metadata(path).unwrap().permissions().mode() & 0o777
}

fn stem(identity: &str) -> String {
    identity.replace('/', "-")
}

#[test]
fn init_makes_the_paper_fleets_ca_keys_and_certificates() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("pki");
    let o = init(&dir, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.starts_with(&format!("fleet `demo`: a CA and 10 identities in {}\n", dir.display())),
        "{out}"
    );

    let mut expected = vec!["ca.crt".to_owned(), "ca.key".to_owned(), "fleet.json".to_owned()];
    for identity in PAPER {
        expected.push(format!("{}.crt", stem(identity)));
        expected.push(format!("{}.key", stem(identity)));
    }
    expected.sort();
    let files = snapshot(&dir);
    // Exactly these keys and certificates, and the manifest (other files, such as the
    // access-control policy written beside them, are not the PKI's).
    let pki: Vec<String> = files
        .keys()
        .filter(|n| n.ends_with(".crt") || n.ends_with(".key") || *n == "fleet.json")
        .cloned()
        .collect();
    assert_eq!(pki, expected);
    assert_eq!(mode(&dir), 0o700, "the folder is private");
    for (name, bytes) in &files {
        let text = String::from_utf8(bytes.clone()).unwrap();
        if name.ends_with(".key") {
            assert_eq!(mode(&dir.join(name)), 0o600, "{name}");
            assert!(text.starts_with("-----BEGIN PRIVATE KEY-----\n"), "{name}");
            assert!(text.ends_with("-----END PRIVATE KEY-----\n"), "{name}");
        } else if name.ends_with(".crt") {
            assert!(text.starts_with("-----BEGIN CERTIFICATE-----\n"), "{name}");
            assert_eq!(text.matches("-----BEGIN").count(), 1, "{name}: one certificate");
        }
    }

    // The manifest names every identity with its common name and files.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("fleet.json")).unwrap()).unwrap();
    assert_eq!(manifest["fleet"], "demo");
    assert_eq!(manifest["ca"]["common_name"], "ca.demo.flotilla");
    let entries = manifest["identities"].as_array().unwrap();
    assert_eq!(entries.len(), PAPER.len());
    for (entry, identity) in entries.iter().zip(PAPER) {
        let (role, id) = identity.split_once('/').unwrap();
        assert_eq!(entry["role"], role);
        assert_eq!(entry["id"], id);
        assert_eq!(entry["common_name"], format!("{role}.{id}.demo.flotilla"));
        assert_eq!(entry["certificate"], format!("{role}-{id}.crt"));
        assert_eq!(entry["key"], format!("{role}-{id}.key"));
    }

    // `list` shows the CA and each identity, its common name and expiry.
    let list = ok(&["pki", "list", "--dir", dir.to_str().unwrap()]);
    let lines: Vec<&str> = list.lines().collect();
    assert_eq!(lines[0], format!("fleet `demo` in {}", dir.display()));
    assert!(lines[1].starts_with("IDENTITY ") && lines[1].contains("COMMON NAME"), "{list}");
    assert!(lines[2].starts_with("ca ") && lines[2].contains("ca.demo.flotilla"), "{list}");
    assert!(lines[2].contains("ok, 36"), "the CA: ten years: {list}");
    for (line, identity) in lines[3..].iter().zip(PAPER) {
        let (role, id) = identity.split_once('/').unwrap();
        let fields: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(fields[0], identity, "{list}");
        assert_eq!(fields[1], format!("{role}.{id}.demo.flotilla"), "{list}");
        assert!(fields[2].ends_with('Z'), "an RFC 3339 expiry: {list}");
        assert!(line.contains("ok, 824 days left") || line.contains("ok, 825 days left"), "{list}");
    }
    assert_eq!(lines.len(), 3 + PAPER.len());
}

#[test]
fn reissue_rewrites_one_identity_and_leaves_the_rest_byte_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    assert!(init(dir, &[]).status.success());
    let before = snapshot(dir);
    let d = dir.to_str().unwrap();
    let out = ok(&["pki", "reissue", "--dir", d, "--identity", "follower/f2"]);
    assert!(out.starts_with(&format!(
        "follower/f2: new key {d}/follower-f2.key and certificate {d}/follower-f2.crt"
    )));
    let after = snapshot(dir);
    assert_eq!(before.keys().collect::<Vec<_>>(), after.keys().collect::<Vec<_>>());
    let changed: Vec<&str> =
        before.iter().filter(|(name, bytes)| after[*name] != **bytes).map(|(n, _)| n.as_str()).collect();
    assert_eq!(changed, ["fleet.json", "follower-f2.crt", "follower-f2.key"]);
    assert_eq!(mode(&dir.join("follower-f2.key")), 0o600);

    // The manifest: only f2's entry moved.
    let entries = |files: &BTreeMap<String, Vec<u8>>| -> Vec<serde_json::Value> {
        let m: serde_json::Value = serde_json::from_slice(&files["fleet.json"]).unwrap();
        m["identities"].as_array().unwrap().clone()
    };
    for (b, a) in entries(&before).iter().zip(entries(&after)) {
        if b["id"] == "f2" {
            assert_ne!(b["serial"], a["serial"]);
        } else {
            assert_eq!(*b, a);
        }
    }
}

#[test]
fn init_over_an_existing_ca_needs_force() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    assert!(init(dir, &[]).status.success());
    let before = snapshot(dir);
    let o = init(dir, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        stderr(&o),
        format!(
            "error: {} already holds a fleet PKI (ca.crt is there): not replaced; give --force to replace the CA \
             and every certificate of the fleet\n",
            dir.display()
        )
    );
    assert!(stdout(&o).is_empty());
    assert_eq!(snapshot(dir), before, "nothing touched");

    let o = init(dir, &["--force", "--days", "30"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let after = snapshot(dir);
    assert_ne!(after["ca.crt"], before["ca.crt"]);
    assert_ne!(after["ca.key"], before["ca.key"]);
    let list = ok(&["pki", "list", "--dir", dir.to_str().unwrap()]);
    assert!(list.contains("ok, 29 days left") || list.contains("ok, 30 days left"), "{list}");
}

#[test]
fn an_unknown_identity_is_refused_and_a_new_robot_needs_add() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    assert!(init(dir, &[]).status.success());
    let before = snapshot(dir);
    let d = dir.to_str().unwrap();
    let line = fails(&["pki", "reissue", "--dir", d, "--identity", "follower/f9"]);
    assert_eq!(
        line,
        format!(
            "error: identity follower/f9 is not in {d}/fleet.json (it holds {}); to issue a new identity, such \
             as a new robot, give --add",
            PAPER.join(", ")
        )
    );
    assert_eq!(snapshot(dir), before);

    // Not an identity at all: clap's usage error (exit 2) with our reason.
    for (identity, reason) in [
        ("pilot/p1", "unknown role `pilot`"),
        ("plant/p2", "the plant identity is plant/plant, not plant/p2"),
        ("f1", "identity `f1` is not ROLE/ID"),
    ] {
        let o = flotilla(&["pki", "reissue", "--dir", d, "--identity", identity]);
        assert_eq!(o.status.code(), Some(2), "{identity}");
        assert!(stderr(&o).contains(reason), "{identity}: {}", stderr(&o));
    }

    // A new robot, with --add: two new files, the policy giving it its rights, the others
    // untouched.
    ok(&["pki", "reissue", "--dir", d, "--identity", "follower/f4", "--add"]);
    let after = snapshot(dir);
    for (name, bytes) in &before {
        if name != "fleet.json" && name != "access-control.json" {
            assert_eq!(&after[name], bytes, "{name}");
        }
    }
    let policy = String::from_utf8_lossy(&after["access-control.json"]).into_owned();
    assert!(policy.contains("follower.f4.demo.flotilla") && policy.contains("robot/f4/cmd"), "{policy}");
    assert_eq!(after.len(), before.len() + 2);
    assert_eq!(mode(&dir.join("follower-f4.key")), 0o600);
    assert!(ok(&["pki", "list", "--dir", d]).contains("follower.f4.demo.flotilla"));
}

#[test]
fn bad_requests_fail_with_one_clear_line() {
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = empty.to_str().unwrap();
    let missing =
        format!("error: no fleet PKI in {e}: ca.crt is missing (make one with `flotilla pki init`)");
    assert_eq!(fails(&["pki", "reissue", "--dir", e, "--identity", "plant/plant"]), missing);
    assert_eq!(
        fails(&["pki", "list", "--dir", e]),
        format!("error: no fleet PKI in {e}: fleet.json is missing (make one with `flotilla pki init`)")
    );
    let out = tmp.path().join("out");
    let o = out.to_str().unwrap();
    assert_eq!(
        fails(&["pki", "init", "--fleet", "de mo", "--scenario", "preset:paper-fit", "--out", o]),
        "error: fleet name `de mo` is invalid: use 1-64 characters from [A-Za-z0-9_-]"
    );
    let line = fails(&["pki", "init", "--fleet", "demo", "--scenario", "preset:nope", "--out", o]);
    assert!(line.starts_with("error: unknown preset `nope`; presets: "), "{line}");
    assert_eq!(
        fails(&[
            "pki",
            "init",
            "--fleet",
            "demo",
            "--scenario",
            "preset:paper-fit",
            "--out",
            o,
            "--days",
            "0"
        ]),
        "error: a validity of 0 days is out of range: give 1 to 36500 days"
    );
    assert!(!out.exists(), "nothing made for a bad request");
    // A folder that cannot be made: the OS's reason, once.
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let under = file.join("pki");
    let line = fails(&[
        "pki",
        "init",
        "--fleet",
        "demo",
        "--scenario",
        "preset:paper-fit",
        "--out",
        under.to_str().unwrap(),
    ]);
    assert_eq!(
        line,
        format!("error: cannot use the folder {}: Not a directory (os error 20)", under.display())
    );
}

#[test]
fn init_keep_is_idempotent_adds_what_the_scenario_adds_and_writes_bundles() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("pki");
    let bundles = tmp.path().join("bundles");
    let keep = ["--keep", "--bundles", bundles.to_str().unwrap()];
    let first = stdout(&init(&dir, &keep));
    assert!(first.contains("a CA and 10 identities"), "{first}");
    let made = snapshot(&dir);
    // Again, as a restarted one-shot service: nothing changes, the bundles are the same.
    let bundle_f1 = snapshot(&bundles.join("follower-f1"));
    let again = stdout(&init(&dir, &keep));
    assert!(again.contains("kept as it was"), "{again}");
    assert_eq!(snapshot(&dir), made, "--keep changed the PKI");
    assert_eq!(snapshot(&bundles.join("follower-f1")), bundle_f1);
    // Each bundle: the CA's certificate, its own pair, the policy; no other key.
    for identity in PAPER {
        let files: Vec<String> = snapshot(&bundles.join(stem(identity))).into_keys().collect();
        let own = stem(identity);
        let mut expected = vec![
            "access-control.json".to_owned(),
            "ca.crt".to_owned(),
            format!("{own}.crt"),
            format!("{own}.key"),
        ];
        expected.sort();
        assert_eq!(files, expected, "{identity}");
        assert_eq!(mode(&bundles.join(&own).join(format!("{own}.key"))), 0o600);
    }
    // A scenario with more followers: only they are issued, the rest byte for byte as it was.
    let six = flotilla_e2e::workspace_root().join("scenarios/fleet-six.toml");
    let out = ok(&[
        "pki",
        "init",
        "--fleet",
        "demo",
        "--scenario",
        six.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
        "--keep",
    ]);
    assert!(out.contains("issued follower/f4, follower/f5, follower/f6"), "{out}");
    let now = snapshot(&dir);
    for (name, bytes) in &made {
        if name != "fleet.json" && name != "access-control.json" {
            assert_eq!(now.get(name), Some(bytes), "{name} changed");
        }
    }
    let policy = String::from_utf8_lossy(&now["access-control.json"]).into_owned();
    assert!(policy.contains("follower.f6.demo.flotilla"), "the policy lacks f6");
    // Another fleet's PKI is not kept as this one's.
    let err = fails(&[
        "pki",
        "init",
        "--fleet",
        "other",
        "--scenario",
        "preset:paper-fit",
        "--out",
        dir.to_str().unwrap(),
        "--keep",
    ]);
    assert!(err.contains("fleet `demo`'s PKI, not fleet `other`'s"), "{err}");
    let both = flotilla(&[
        "pki",
        "init",
        "--fleet",
        "demo",
        "--scenario",
        "preset:paper-fit",
        "--out",
        "x",
        "--keep",
        "--force",
    ]);
    assert_eq!(both.status.code(), Some(2), "{}", stderr(&both));
    assert!(stderr(&both).contains("cannot be used with"), "{}", stderr(&both));
}

#[test]
fn bundle_copies_one_identity_and_refuses_an_unknown_one() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("pki");
    assert!(init(&dir, &[]).status.success());
    let out = tmp.path().join("f2");
    let said = ok(&[
        "pki",
        "bundle",
        "--dir",
        dir.to_str().unwrap(),
        "--identity",
        "follower/f2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        said.contains("follower/f2: ca.crt, follower-f2.crt, follower-f2.key, access-control.json"),
        "{said}"
    );
    let files = snapshot(&out);
    assert_eq!(files.len(), 4, "{:?}", files.keys());
    assert_eq!(files["follower-f2.key"], std::fs::read(dir.join("follower-f2.key")).unwrap());
    let err = fails(&[
        "pki",
        "bundle",
        "--dir",
        dir.to_str().unwrap(),
        "--identity",
        "follower/f7",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(err.contains("follower/f7"), "{err}");
}
