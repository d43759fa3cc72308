//! `flotilla pki`: make a fleet's PKI (a CA and one key and certificate per identity),
//! re-issue one identity's, list them. The work is `flotilla_pki`'s; this is its command line.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use flotilla_fleet::security::ACCESS_CONTROL_FILE;
use flotilla_pki::{DEFAULT_CA_DAYS, DEFAULT_DAYS, Identity, Manifest, Options};

/// Certificates start this long before the command runs, so that a peer whose clock is a
/// little behind the issuing machine's already accepts them.
const BACKDATE: Duration = Duration::from_secs(3600);

/// PKI commands.
#[derive(Subcommand)]
pub enum PkiAction {
    /// Make a fleet CA and one key and certificate per identity of the scenario's fleet:
    /// plant, leader, each follower, followers/all, recorder, analysis, operator, and a router
    /// per host given with --router. Common names
    /// are <role>.<id>.<fleet>.flotilla; keys are written mode 0600, the folder made 0700.
    Init(InitArgs),
    /// Issue a new key and certificate for one identity with the fleet's CA, leaving every
    /// other file as it was; with --add, issue an identity the fleet does not have yet (a
    /// new robot).
    Reissue(ReissueArgs),
    /// Copy one identity's files (the CA's certificate, its certificate and key, the fleet's
    /// policy) into a folder of its own: what one robot, container or operator machine
    /// should hold, rather than the whole folder with the CA's key.
    Bundle {
        /// The PKI folder.
        #[arg(long, value_name = "DIR")]
        dir: PathBuf,
        /// The identity, as ROLE/ID.
        #[arg(long, value_name = "ROLE/ID", value_parser = parse_identity)]
        identity: Identity,
        /// The bundle's folder (created mode 0700 if missing; its owner owns the copies).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// List a PKI folder's CA and identities: common names and expiry (from its fleet.json).
    List {
        /// The PKI folder.
        #[arg(long, value_name = "DIR")]
        dir: PathBuf,
    },
}

/// `flotilla pki init`.
#[derive(clap::Args)]
pub struct InitArgs {
    /// The fleet's name (every service's --fleet): it is part of every common name.
    #[arg(long, env = "FLOTILLA_FLEET")]
    fleet: String,
    /// The scenario whose formation names the robots: a TOML file or `preset:NAME`.
    #[arg(long, env = "FLOTILLA_SCENARIO", value_name = "FILE|preset:NAME")]
    scenario: String,
    /// The folder to fill (created mode 0700 if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Replace a PKI already in the folder: a new CA, and new certificates for every identity.
    #[arg(long, conflicts_with = "keep")]
    force: bool,
    /// Keep a PKI already in the folder (the same fleet's): its CA and certificates stay,
    /// and only identities of the scenario it lacks (or whose files are gone) are issued.
    /// Running it again changes nothing: what a one-shot init service needs.
    #[arg(long)]
    keep: bool,
    /// Also write every identity's bundle (`flotilla pki bundle`) into BUNDLES/<role>-<id>/.
    #[arg(long, value_name = "BUNDLES")]
    bundles: Option<PathBuf>,
    /// The hosts of a fleet spread over several (`flotilla router --id HOST` on each):
    /// a `router/<host>` identity for each (repeat or comma-separate).
    #[arg(long = "router", env = "FLOTILLA_ROUTERS", value_delimiter = ',', value_name = "HOST")]
    routers: Vec<String>,
    /// Validity of each identity's certificate, days (never past the CA's).
    #[arg(long, default_value_t = DEFAULT_DAYS, value_name = "N")]
    days: u32,
    /// Validity of the CA, days.
    #[arg(long, default_value_t = DEFAULT_CA_DAYS, value_name = "N")]
    ca_days: u32,
}

/// `flotilla pki reissue`.
#[derive(clap::Args)]
pub struct ReissueArgs {
    /// The PKI folder.
    #[arg(long, value_name = "DIR")]
    dir: PathBuf,
    /// The identity, as ROLE/ID: plant/plant, leader/leader, follower/f1, followers/all,
    /// recorder/recorder, analysis/analysis, operator/operator, router/<host>.
    #[arg(long, value_name = "ROLE/ID", value_parser = parse_identity)]
    identity: Identity,
    /// Issue it even though the fleet does not have it yet (a new robot: follower/f4).
    #[arg(long)]
    add: bool,
    /// Validity of the new certificate, days (never past the CA's).
    #[arg(long, default_value_t = DEFAULT_DAYS, value_name = "N")]
    days: u32,
}

/// Parses ROLE/ID for clap.
pub(crate) fn parse_identity(text: &str) -> Result<Identity, String> {
    text.parse().map_err(|e: flotilla_pki::PkiError| e.to_string())
}

/// Runs a PKI command.
pub fn run(action: PkiAction) -> Result<()> {
    let not_before = SystemTime::now().checked_sub(BACKDATE).unwrap_or(SystemTime::UNIX_EPOCH);
    match action {
        PkiAction::Init(args) => init(&args, not_before)?,
        PkiAction::Reissue(args) => {
            let options = Options { days: args.days, add: args.add, ..Options::new(not_before) };
            let entry = flotilla_pki::reissue(&args.dir, &args.identity, &options)?;
            if args.add {
                // A new identity has rights: the policy every peer loads is made again.
                let path = rewrite_policy(&args.dir)?;
                println!(
                    "{}: the access-control policy now gives {} its rights",
                    path.display(),
                    args.identity
                );
            }
            println!(
                "{}: new key {} and certificate {} (serial {}), valid until {}",
                args.identity,
                args.dir.join(&entry.key).display(),
                args.dir.join(&entry.certificate).display(),
                entry.serial,
                entry.not_after
            );
        }
        PkiAction::Bundle { dir, identity, out } => {
            let made = flotilla_pki::bundle(&dir, &identity, &out, &[ACCESS_CONTROL_FILE])?;
            println!("{identity}: {} in {}", made.files.join(", "), made.dir.display());
        }
        PkiAction::List { dir } => {
            let manifest = Manifest::load(&dir)?;
            println!("fleet `{}` in {}", manifest.fleet, dir.display());
            print_table(&manifest, &dir);
        }
    }
    Ok(())
}

/// `flotilla pki init`: a new PKI, or with --keep the one there completed; then bundles.
fn init(args: &InitArgs, not_before: SystemTime) -> Result<()> {
    let scenario = flotilla_fleet::run_info::ScenarioSource::read(&args.scenario)?.scenario;
    let options =
        Options { days: args.days, ca_days: args.ca_days, force: args.force, ..Options::new(not_before) };
    let kept = args.keep && args.out.join(flotilla_pki::MANIFEST).exists();
    let manifest = if kept {
        let manifest = Manifest::load(&args.out)?;
        if manifest.fleet != args.fleet {
            bail!(
                "{} holds fleet `{}`'s PKI, not fleet `{}`'s: give another --out, or --force to replace it",
                args.out.display(),
                manifest.fleet,
                args.fleet
            );
        }
        let wanted = flotilla_fleet::security::fleet_identities_with_routers(&scenario, &args.routers)?;
        let mut added = Vec::new();
        for identity in wanted {
            let complete = manifest.entry(&identity).is_some()
                && [identity.certificate_file(), identity.key_file()]
                    .iter()
                    .all(|f| args.out.join(f).exists());
            if !complete {
                let add = Options { add: true, ..options.clone() };
                flotilla_pki::reissue(&args.out, &identity, &add)?;
                added.push(identity.to_string());
            }
        }
        // The policy is written every time: it follows from the manifest, whatever an
        // earlier version of this command wrote.
        rewrite_policy(&args.out)?;
        let manifest = Manifest::load(&args.out)?;
        if added.is_empty() {
            println!("fleet `{}`: the PKI in {} is kept as it was", manifest.fleet, args.out.display());
        } else {
            println!(
                "fleet `{}`: the PKI in {} is kept; issued {}",
                manifest.fleet,
                args.out.display(),
                added.join(", ")
            );
        }
        manifest
    } else {
        // The certificates and the access-control policy they are given, together.
        let manifest = flotilla_fleet::security::make_fleet_pki_with_routers(
            &args.fleet,
            &scenario,
            &args.routers,
            &args.out,
            &options,
        )?;
        println!(
            "fleet `{}`: a CA and {} identities in {}",
            manifest.fleet,
            manifest.identities.len(),
            args.out.display()
        );
        manifest
    };
    print_table(&manifest, &args.out);
    if let Some(bundles) = &args.bundles {
        for identity in manifest.identities() {
            let out = bundles.join(identity.file_stem());
            flotilla_pki::bundle(&args.out, &identity, &out, &[ACCESS_CONTROL_FILE])?;
        }
        println!("a bundle per identity in {}/<role>-<id>/", bundles.display());
    }
    Ok(())
}

/// Writes the folder's access-control policy again from its manifest's identities.
fn rewrite_policy(dir: &Path) -> Result<PathBuf> {
    let manifest = Manifest::load(dir)?;
    let ids = flotilla_fleet::security::FleetIdentities {
        fleet: manifest.fleet.clone(),
        identities: manifest.identities().collect(),
    };
    flotilla_fleet::security::write_policy(dir, &ids)
        .with_context(|| format!("cannot write the access-control policy in {}", dir.display()))
}

/// One line per certificate: identity, common name, expiry, and what is wrong with it
/// (expired, a file missing).
fn print_table(manifest: &Manifest, dir: &Path) {
    let now = SystemTime::now();
    let mut rows =
        vec![["IDENTITY".to_owned(), "COMMON NAME".to_owned(), "EXPIRES".to_owned(), "STATUS".to_owned()]];
    let ca = &manifest.ca;
    rows.push([
        "ca".to_owned(),
        ca.common_name.clone(),
        ca.not_after.clone(),
        status(ca.expires().ok(), &[&ca.certificate, &ca.key], dir, now),
    ]);
    for e in &manifest.identities {
        rows.push([
            format!("{}/{}", e.role, e.id),
            e.common_name.clone(),
            e.not_after.clone(),
            status(e.expires().ok(), &[&e.certificate, &e.key], dir, now),
        ]);
    }
    let width = |col: usize| rows.iter().map(|r| r[col].len()).max().unwrap_or(0);
    let (w0, w1, w2) = (width(0), width(1), width(2));
    for [identity, cn, expires, status] in &rows {
        println!("{identity:<w0$}  {cn:<w1$}  {expires:<w2$}  {status}");
    }
}

fn status(expires: Option<SystemTime>, files: &[&str], dir: &Path, now: SystemTime) -> String {
    let missing: Vec<&str> = files.iter().copied().filter(|f| !dir.join(f).exists()).collect();
    let validity = match expires.map(|t| t.duration_since(now)) {
        Some(Ok(left)) => format!("ok, {} days left", left.as_secs() / 86_400),
        Some(Err(_)) => "EXPIRED".to_owned(),
        None => "unknown expiry".to_owned(),
    };
    if missing.is_empty() { validity } else { format!("{validity}; MISSING {}", missing.join(", ")) }
}
