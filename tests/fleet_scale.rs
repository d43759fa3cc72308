//! A thousand followers (`preset:fleet-1000`, generated) start as a few processes of
//! hundreds: a process that joins when hundreds of follower tokens are already live comes
//! up (its one-of-each check once waited for ever, its answers stuck behind zenoh's
//! 256-reply channel), and the check still finds a duplicate among a thousand tokens.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::time::Duration;

use flotilla_e2e::fleet::{Fleet, client};
use flotilla_e2e::refusals::{alive, status};

/// Spawns a follower process hosting `ids`.
fn followers(fleet: &mut Fleet, label: &str, ids: &[String]) {
    let mut args = fleet.common(false);
    args.extend(["--id".to_owned(), ids.join(",")]);
    fleet.spawn(label, "flotilla-follower", &args);
}

/// Waits until the plant lists `count` live followers.
async fn until_live(session: &zenoh::Session, fleet: &Fleet, count: usize, within: Duration) {
    let deadline = std::time::Instant::now() + within;
    loop {
        let s = status(session, &fleet.name).await;
        let live = alive(&s).iter().filter(|p| p.starts_with("follower/")).count();
        if live >= count {
            return;
        }
        assert!(std::time::Instant::now() < deadline, "{live} of {count} followers live\n{}", fleet.logs());
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_thousand_followers_start_in_processes_of_hundreds_and_a_duplicate_is_refused() {
    let mut fleet = Fleet::new("scale-1000", "preset:fleet-1000", &[]);
    fleet.plant(&["--paused", "--ticks", "10"]);
    let ids: Vec<String> = (1..=1000).map(|k| format!("f{k}")).collect();
    let session = client(&fleet).await;
    followers(&mut fleet, "followers-1", &ids[..600]);
    until_live(&session, &fleet, 600, Duration::from_secs(120)).await;
    // 600 tokens live: the next process's look for duplicates gets 600 answers at once.
    followers(&mut fleet, "followers-2", &ids[600..]);
    until_live(&session, &fleet, 1000, Duration::from_secs(120)).await;
    // One of the thousand again: refused, named.
    followers(&mut fleet, "twin", &["f777".to_owned()]);
    let code = fleet.exit_code("twin", Duration::from_secs(60));
    let log = fleet.log("twin");
    assert_eq!(code, Some(2), "the duplicate did not refuse\n{log}");
    assert!(log.contains(&format!("follower/f777 is already live in fleet `{}`", fleet.name)), "{log}");
    assert!(fleet.is_running("followers-1") && fleet.is_running("followers-2"), "{}", fleet.logs());
}
