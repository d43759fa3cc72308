//! Only the fleet's own peers take part, and each may do only its job: a secured fleet
//! (mutual TLS, the generated access-control policy) refuses a plain-TCP client and a
//! certificate of another CA, and a follower's certificate cannot set the formation, stop
//! the clock, publish another robot's command, publish a clock or declare another peer's
//! token, while the operator's certificate does what the operator does. Each refusal is
//! checked by its effect (the fleet goes on as if nothing came), and shown able to fail: the
//! identity with the right succeeds at the same thing.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::time::Duration;

use flotilla_e2e::fleet::{Fleet, make_pki, session_as};
use flotilla_e2e::refusals::{
    FORGED_TICK, alive, ask, overstep_as_follower, refused_commands as refusals,
    stale_command as command_for, status, strangers_reach_nothing,
};
use flotilla_fleet::FleetKeys;
use flotilla_fleet::args::ZenohMode;
use flotilla_fleet::keys::Role;
use flotilla_fleet::wire::MessagePublisher;
use flotilla_proto::v1;

/// Every refusal this file tries, counted in its summary line.
const REFUSALS: usize = 8;

/// Counts the followers' logs' complaints about clocks (a forged one that got in would be
/// refused there: it jumps far ahead).
fn clock_complaints(fleet: &Fleet) -> usize {
    let complaints =
        |log: String| log.matches("clock not believed").count() + log.matches("malformed clock").count();
    ["f1", "f2", "f3"].iter().map(|f| complaints(fleet.log(f))).sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_secured_fleet_lets_each_identity_do_only_its_job() {
    let mut fleet = Fleet::secure("sec", "preset:paper-fit", &[]);
    fleet.plant(&["--mode", "real-time", "--ticks", "0"]);
    fleet.leader(&[]);
    fleet.followers(&[]);
    let pki = fleet.pki().unwrap().to_path_buf();
    let keys = FleetKeys::new(&fleet.name).unwrap();
    let operator = session_as(&fleet, &pki, "operator/operator").await;
    let mut refused = 0;
    for _ in 0..400 {
        if status(&operator, &fleet.name).await["tick"].as_u64().unwrap() > 50 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let before = status(&operator, &fleet.name).await;
    assert!(
        before["tick"].as_u64().unwrap() > 50,
        "the secured fleet does not run: {before}\n{}",
        fleet.logs()
    );
    assert_eq!(refusals(&before), 0, "{before}");

    // A follower's certificate: formation set, stop, another robot's command, a clock,
    // another peer's token.
    let f1 = session_as(&fleet, &pki, "follower/f1").await;
    // A clock far ahead: a follower that received it would refuse it, and say so.
    let complaints = clock_complaints(&fleet);
    let (token, tried) = overstep_as_follower(&f1, &keys, keys.alive(Role::Recorder, "recorder")).await;
    refused += tried;
    let far = v1::Clock { tick: FORGED_TICK, ..Default::default() };
    tokio::time::sleep(Duration::from_millis(500)).await;
    let after = status(&operator, &fleet.name).await;
    assert_eq!(refusals(&after), 0, "a forged f2 command reached the plant: {after}");
    assert_eq!(clock_complaints(&fleet), complaints, "a forged clock reached a follower\n{}", fleet.logs());
    assert_eq!(after["paused"], false, "{after}");
    assert_eq!(after["formation_epoch"], 0, "{after}");
    assert!(
        !alive(&after).contains(&"recorder/recorder".to_owned()),
        "f1 declared the recorder's token: {after}"
    );
    assert!(after["tick"].as_u64() > before["tick"].as_u64(), "the fleet stopped ticking: {after}");
    drop(token);

    // A plain-TCP client and a certificate of another CA reach nothing.
    let other = fleet.dir().join("other-ca");
    make_pki(&fleet.name, "preset:paper-fit", &other);
    refused += strangers_reach_nothing(&fleet.name, &fleet.endpoint(), ZenohMode::Peer, &other).await;

    // Each refusal above could have failed: the identities with the right get through.
    let f2 = session_as(&fleet, &pki, "follower/f2").await;
    let mut own = MessagePublisher::<v1::VelocityCommand>::declare(&f2, keys.cmd("f2")).await.unwrap();
    let recorder = session_as(&fleet, &pki, "recorder/recorder").await;
    let _token = recorder.liveliness().declare_token(keys.alive(Role::Recorder, "recorder")).await.unwrap();
    let plant = session_as(&fleet, &pki, "plant/plant").await;
    let plant_clock = MessagePublisher::<v1::Clock>::declare(&plant, keys.clock()).await.unwrap();
    for _ in 0..200 {
        command_for(&mut own, "f2").await;
        plant_clock.put(&far).await.unwrap();
        let s = status(&operator, &fleet.name).await;
        if refusals(&s) > 0
            && alive(&s).contains(&"recorder/recorder".to_owned())
            && clock_complaints(&fleet) > complaints
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let s = status(&operator, &fleet.name).await;
    assert!(refusals(&s) > 0, "f2's own stale command was not even seen: {s}");
    assert!(alive(&s).contains(&"recorder/recorder".to_owned()), "the recorder's own token: {s}");
    assert!(
        clock_complaints(&fleet) > complaints,
        "the plant identity's clock did not arrive\n{}",
        fleet.logs()
    );
    drop(recorder);

    // A stock Python client: a follower's certificate gets nothing, the operator's changes
    // the formation (epoch 1), as a client through the plant's port.
    let python = |who: &str| {
        let out = flotilla_e2e::run_with_timeout(
            std::process::Command::new("python3")
                .arg(flotilla_e2e::workspace_root().join("tests/python/tls_operator.py"))
                .args([&fleet.endpoint(), &fleet.name, pki.to_str().unwrap(), who]),
            Duration::from_secs(120),
        );
        assert!(out.status.success(), "python: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).trim().to_owned()
    };
    assert_eq!(python("follower-f1"), "[]", "a stock client with a follower's certificate set the formation");
    refused += 1;
    let reply = python("operator-operator");
    assert!(reply.contains("epoch") && !reply.contains("refused"), "{reply}");
    assert_eq!(status(&operator, &fleet.name).await["formation_epoch"], 1);

    // The operator does what the operator does.
    let reply = ask(&operator, &format!("{}?shape=column;spacing=0.3", keys.formation())).await.unwrap();
    assert!(reply.contains("epoch"), "{reply}");
    assert_eq!(status(&operator, &fleet.name).await["formation_epoch"], 2);
    let reply = ask(&operator, &format!("{}/control/stop", keys.root())).await.unwrap();
    assert!(reply.contains("\"paused\":true"), "{reply}");
    assert!(fleet.is_running("plant") && fleet.is_running("f1"), "{}", fleet.logs());
    println!("{refused} refusals tried, each refused, each shown possible to the identity with the right");
    assert_eq!(refused, REFUSALS);
}
