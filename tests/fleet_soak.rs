//! The soak (issue 16, item 3): the docker-compose fleet in real time under a seeded,
//! random schedule of faults, for `FLOTILLA_SOAK_MINUTES` (default 2: the short run of
//! `scripts/test.sh`; `scripts/soak.sh MINUTES` runs it long).
//!
//! 1. Bring the compose fleet up (the image from the release binaries, as
//!    `tests/fleet_compose.rs` does), the recorder rotating every minute; wait until it has
//!    formed and every container is healthy.
//! 2. Faults one after the other, drawn from `FLOTILLA_SOAK_SEED` (default 16, printed):
//!    SIGKILL of a follower's, the leader's, the recorder's and the analysis's main process
//!    (their restart policy brings them back), a follower off the network for 3–6 s, a
//!    follower's link rate-limited (`tc … tbf`) for 6–12 s, and a formation change from the
//!    host every minute. After each, the fleet must recover: every container healthy, the
//!    restarted peer back, no robot held, the formation held for 2 s. RSS of every service
//!    is read every 10 s.
//! 3. At the end: in formation, every container healthy; `compose down`, then every
//!    recording read back by the independent reader (a file cut by a recorder's SIGKILL
//!    repaired by `flotilla-recorder recover` first), its gaps counted from the sequence
//!    numbers and compared with its own `flotilla.gaps` record; the plant's events account
//!    for every fault and for nothing else; RSS bounded.
//!
//! Every fault, recovery time, loss and memory reading goes into the report in
//! `FLOTILLA_SOAK_OUT` (default `target/soak/latest`: `report.md`, `report.json`,
//! `faults.csv`, `rss.csv`, `rss.svg`) before anything is asserted, so a failed soak leaves
//! its evidence. The rules are those of `flotilla_e2e::soak::Outcome::failures`, explained in
//! RELIABILITY.md.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::time::{Duration, Instant};

use flotilla_e2e::compose::{ComposeFleet, FOLLOWERS, FORMED, blocking, client, settle};
use flotilla_e2e::soak::{
    self, Outcome, ROTATE_SECONDS, Settings, Target, Watch, check_recordings, inspect_all,
};
use flotilla_e2e::workspace_root;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fleet_survives_a_soak_of_seeded_faults() {
    let started = Instant::now();
    let settings = Settings::from_env();
    // Rotation is on by default in compose, so no file grows without bound; the soak only
    // shortens its period.
    let compose = std::fs::read_to_string(workspace_root().join("deploy/docker-compose.yml")).unwrap();
    assert!(
        compose.contains("--rotate-seconds") && compose.contains("FLOTILLA_ROTATE_SECONDS"),
        "deploy/docker-compose.yml must rotate the recorder's files by default (--rotate-seconds)"
    );

    // What an earlier soak left in the same folder would be read as this one's.
    for stale in ["repaired", "logs"] {
        let _ = std::fs::remove_dir_all(settings.out.join(stale));
    }

    let rotate = ROTATE_SECONDS.to_string();
    let fleet = blocking(move || {
        ComposeFleet::up_file("soak", "deploy/docker-compose.yml", &[("FLOTILLA_ROTATE_SECONDS", &rotate)])
    })
    .await;
    let session = client(&fleet).await;
    let (watch, subscribers) = Watch::start(&session, &fleet.fleet).await;
    assert!(
        settle(&watch.observed, Duration::from_secs(120), Duration::from_secs(2), |o| o
            .formed(&FOLLOWERS, FORMED))
        .await,
        "the formation never formed: {:?}\n{}",
        watch.observed.lock().unwrap().errors,
        fleet.logs()
    );
    let target = Target::of(&fleet);
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let states = inspect_all(&target.containers);
        if states.len() == target.containers.len() && states.values().all(|s| s.health == "healthy") {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "not every container became healthy: {states:?}\n{}",
            fleet.logs()
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    eprintln!("soak: formed and healthy after {:.1} s", started.elapsed().as_secs_f64());

    let (t, w, s) = (target.clone(), watch.clone(), settings.clone());
    let run = blocking(move || soak::run(&t, &w, &s)).await;
    let events = watch.observed.lock().unwrap().events.clone();
    drop(subscribers);
    drop(watch);
    drop(session);
    // What the faults did, on file before anything else can fail.
    let _ = Outcome::new(settings.clone(), run.clone(), &events, None).write();

    // SIGTERM: the recorder finishes the file it has open. Every container's log is kept.
    let logs = settings.out.join("logs");
    let (fleet, down) = blocking(move || {
        let down = soak::take_down(&fleet, &target, &logs);
        (fleet, down)
    })
    .await;
    let final_logs = down.unwrap_or_else(|e| panic!("taking the fleet down: {e}"));
    let (record_dir, repaired) = (fleet.record_dir(), settings.out.join("repaired"));
    let files = blocking(move || check_recordings(&record_dir, &repaired)).await;

    let mut outcome = Outcome::new(settings, run, &events, Some(files));
    outcome.wall_s = started.elapsed().as_secs_f64();
    let _ = outcome.write();
    eprintln!("{}", outcome.markdown());
    eprintln!("soak: report in {}", outcome.settings.out.display());
    let failures = outcome.failures();
    assert!(
        failures.is_empty(),
        "the soak broke {} rule(s) (seed {}; reproduce: {}):\n- {}\nreport: {}; every container's log in {}\n\
         the fleet as it stopped:\n{final_logs}",
        failures.len(),
        outcome.settings.seed,
        outcome.settings.reproduce(),
        failures.join("\n- "),
        outcome.settings.out.join("report.md").display(),
        outcome.settings.out.join("logs").display(),
    );
}
