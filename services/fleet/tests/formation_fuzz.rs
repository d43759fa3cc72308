//! Bounded fuzzing of the formation request decoders (issue 9, items 2 and 9): selector
//! parameters, JSON payloads and protobuf payloads, from a fixed seed, fed to
//! `parse_query` and `FormationBook::apply` on the paper-fit fleet.
//!
//! Whatever comes in: no panic; a refusal has a message and leaves the book exactly as it
//! was; an accepted change leaves every value finite and within its bound. The requests the
//! issue reported accepted, and every case the fuzzer once found, are kept as regressions.

#![allow(clippy::unwrap_used)] // test: a panic is the failure report

use std::f64::consts::PI;
use std::panic::{AssertUnwindSafe, catch_unwind};

use flotilla_core::formation::FormationLimits;
use flotilla_core::sim::Method;
use flotilla_fleet::formation::{
    BEARING_MAX, FormationBook, GAIN_MAX, ParsedRequest, Request, RequestError, parse_query,
};
use flotilla_proto::{encode, v1};
use flotilla_testkit::{FuzzRng, mutate};

const FORMATION_PB: &str = "application/protobuf;flotilla.v1.Formation";
const SPEC_PB: &str = "application/protobuf;flotilla.v1.FollowerSpec";
const LIMITS: FormationLimits = FormationLimits { min_distance: 0.05, max_distance: 10.0 };

/// One request as the plant hands it over: the key's robot, the selector's parameters,
/// the payload and its encoding.
#[derive(Debug, Clone, Default)]
struct Case {
    robot: Option<String>,
    params: Vec<(String, String)>,
    payload: Option<(Vec<u8>, Option<String>)>,
}

impl Case {
    fn params(robot: Option<&str>, params: &[(&str, &str)]) -> Self {
        Case {
            robot: robot.map(str::to_owned),
            params: params.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect(),
            payload: None,
        }
    }

    fn payload(robot: Option<&str>, bytes: Vec<u8>, encoding: Option<&str>) -> Self {
        Case {
            robot: robot.map(str::to_owned),
            params: Vec::new(),
            payload: Some((bytes, encoding.map(str::to_owned))),
        }
    }
}

#[derive(Debug, PartialEq)]
enum Outcome {
    Read,
    Refused(String),
    Applied,
}

fn base_book() -> FormationBook {
    let scenario = flotilla_scenario::presets::load("paper-fit").unwrap().unwrap();
    let config = scenario.sim_config(Method::StableTracking, 0).unwrap();
    FormationBook::new(&config, LIMITS).unwrap()
}

/// Every value the book holds is finite and within its bound.
fn check_invariants(book: &FormationBook, case: &Case) {
    for f in book.settings().followers() {
        let s = &f.slot;
        assert!(
            s.distance.is_finite() && s.distance > LIMITS.min_distance && s.distance <= LIMITS.max_distance,
            "{case:?} left distance {s:?}"
        );
        assert!(s.bearing.is_finite() && s.bearing > -PI && s.bearing <= PI, "{case:?} left bearing {s:?}");
        let g = f.tracking.gains;
        for k in [g.kx, g.ky, g.ktheta] {
            assert!(k.is_finite() && k > 0.0 && k <= GAIN_MAX, "{case:?} left gains {g:?}");
        }
    }
}

/// Runs `case` on `book` and checks what must hold whatever the outcome.
fn run(book: &mut FormationBook, case: &Case, tick: u64) -> Outcome {
    let before = book.view();
    let outcome = catch_unwind(AssertUnwindSafe(|| {
        let params = case.params.iter().map(|(k, v)| (k.as_str(), v.as_str()));
        let payload = case.payload.as_ref().map(|(b, e)| (b.as_slice(), e.as_deref()));
        match parse_query(case.robot.as_deref(), params, payload) {
            Err(e) => Err(e),
            Ok(ParsedRequest { request: Request::Read, .. }) => Ok(false),
            Ok(ParsedRequest { request: Request::Change(change), epoch, .. }) => {
                assert_eq!(epoch, None, "{case:?}: an epoch with a change");
                book.apply(&change, tick).map(|()| true)
            }
        }
    }));
    let result: Result<bool, RequestError> = match outcome {
        Ok(r) => r,
        Err(_) => panic!("panicked on {case:?}: keep it as a regression"),
    };
    match result {
        Ok(false) => {
            assert_eq!(book.view(), before, "{case:?}: a read changed the book");
            Outcome::Read
        }
        Ok(true) => {
            assert_eq!(book.epoch(), before.epoch + 1, "{case:?}");
            assert_ne!(book.view().followers, before.followers, "{case:?} changed nothing");
            check_invariants(book, case);
            Outcome::Applied
        }
        Err(e) => {
            let message = e.to_string();
            assert!(!message.trim().is_empty(), "{case:?}: refused without a message");
            assert!(message.len() < 4096, "{case:?}: a {} byte message", message.len());
            assert_eq!(book.view(), before, "{case:?} was refused but changed the book");
            Outcome::Refused(message)
        }
    }
}

const ROBOTS: [Option<&str>; 7] =
    [None, Some("f1"), Some("f2"), Some("f3"), Some("ghost"), Some("leader"), Some("")];
const NAMES: [&str; 24] = [
    "d",
    "distance",
    "beta",
    "bearing",
    "beta_deg",
    "bearing_deg",
    "leader",
    "kx",
    "ky",
    "ktheta",
    "shape",
    "spacing",
    "format",
    "epoch",
    "",
    "_time",
    "_",
    "D",
    "d ",
    "dd",
    "colour",
    "é",
    "🚀",
    "\0",
];
const NUMBERS: [&str; 40] = [
    "",
    "0",
    "-0",
    "0.3",
    "0.25",
    "0.05",
    "0.0500001",
    "10",
    "10.000001",
    "1e300",
    "-1e300",
    "1e-300",
    "NaN",
    "nan",
    "-NaN",
    "inf",
    "-inf",
    "infinity",
    "1e400",
    "100",
    "100.0000001",
    "12.566370614359172",
    "12.6",
    "-12.5",
    "720",
    "-721",
    "3.141592653589793",
    "-3.141592653589793",
    "0x10",
    "1_0",
    " 0.3",
    "0.3 ",
    "+0.2",
    ".5",
    "5.",
    "é",
    "🚀",
    "\u{0}",
    "ℵ",
    "1e9",
];
const WORDS: [&str; 14] = [
    "line", "square", "column", "wedge", "diamond", "circle", "blob", "json", "protobuf", "f1", "f2",
    "leader", "ghost", "a b",
];
const ENCODINGS: [Option<&str>; 11] = [
    None,
    Some("zenoh/bytes"),
    Some("application/json"),
    Some("text/json"),
    Some("application/protobuf"),
    Some(FORMATION_PB),
    Some(SPEC_PB),
    Some("text/plain"),
    Some("application/json;x"),
    Some("application/protobuf;flotilla.v1.Formation "),
    Some(""),
];

fn value(rng: &mut FuzzRng) -> String {
    match rng.below(6) {
        0 => rng.pick(&WORDS).to_string(),
        1 => format!("{}", f64::from_bits(rng.next_u64())),
        2 => format!("{:e}", (rng.next_u64() as f64 / u64::MAX as f64 - 0.5) * 40.0),
        3 => "9".repeat(1 + rng.below(2000)),
        4 => rng.bytes(12).iter().map(|b| char::from(b' ' + b % 95)).collect(),
        _ => rng.pick(&NUMBERS).to_string(),
    }
}

fn random_params(rng: &mut FuzzRng) -> Vec<(String, String)> {
    (0..rng.below(6)).map(|_| (rng.pick(&NAMES).to_string(), value(rng))).collect()
}

/// A valid request, then zero or more mutations of it.
fn mutated_valid(rng: &mut FuzzRng) -> (Option<&'static str>, Vec<(String, String)>) {
    let (robot, mut params): (Option<&str>, Vec<(String, String)>) = match rng.below(4) {
        0 => (
            None,
            vec![("shape".into(), rng.pick(&WORDS[..6]).to_string()), ("spacing".into(), "0.3".into())],
        ),
        1 => (Some("f2"), vec![("d".into(), format!("{}", 0.1 + rng.below(50) as f64 / 10.0))]),
        2 => (Some("f3"), vec![("beta".into(), format!("{}", rng.below(25) as f64 / 2.0 - 6.0))]),
        _ => (
            Some(*rng.pick(&["f1", "f2", "f3"])),
            vec![
                ("kx".into(), format!("{}", rng.below(2000) as f64 / 10.0)),
                ("ktheta".into(), "0.2".into()),
            ],
        ),
    };
    for _ in 0..rng.below(3) {
        let i = rng.below(params.len());
        match rng.below(5) {
            0 => params.push(params[i].clone()),
            1 => params[i].1 = value(rng),
            2 => params[i].0 = rng.pick(&NAMES).to_string(),
            3 => params.insert(i, (String::new(), value(rng))),
            _ => params.push(("epoch".into(), value(rng))),
        }
    }
    (robot, params)
}

const JSONS: [&str; 8] = [
    r#"{"shape": "wedge", "spacing": 0.4}"#,
    r#"{"followers": [{"id": "f3", "leader": "f1", "distance": 0.2, "bearing_deg": 0}]}"#,
    r#"{"followers": [{"id": "f1", "leader": "f2"}, {"id": "f2", "leader": "f1"}]}"#,
    r#"{"d": 0.3, "beta_deg": 30}"#,
    r#"{"kx": 0.5, "ky": 2, "ktheta": 0.3}"#,
    r#"{"id": "f2", "beta": 0.7}"#,
    r#"{"followers": []}"#,
    r#"{}"#,
];

fn spec_for(book: &FormationBook, id: &str) -> v1::FollowerSpec {
    book.to_proto().followers.into_iter().find(|f| f.robot_id == id).unwrap_or_default()
}

/// A protobuf message built field by field from nasty values.
fn random_spec(rng: &mut FuzzRng, book: &FormationBook, id: &str) -> v1::FollowerSpec {
    let mut spec = spec_for(book, id);
    let number =
        |rng: &mut FuzzRng| rng.pick(&NUMBERS).parse::<f64>().unwrap_or(f64::from_bits(rng.next_u64()));
    for _ in 0..rng.below(3) {
        match rng.below(9) {
            0 => spec.robot_id = rng.pick(&WORDS).to_string(),
            1 => spec.leader_id = rng.pick(&WORDS).to_string(),
            2 => spec.distance = number(rng),
            3 => spec.bearing = number(rng),
            4 => spec.controller = rng.below(5) as i32 - 1,
            5 => spec.gains = None,
            6 => {
                if let Some(g) = spec.gains.as_mut() {
                    g.kx = number(rng);
                    g.law = rng.below(4) as i32;
                }
            }
            7 => spec.limits = Some(v1::VelocityLimits { v_max: Some(number(rng)), omega_max: None }),
            _ => spec.distance = 0.1 + rng.below(100) as f64 / 10.0,
        }
    }
    spec
}

fn random_case(rng: &mut FuzzRng, book: &FormationBook) -> Case {
    let robot = rng.pick(&ROBOTS).map(str::to_owned);
    match rng.below(8) {
        0 | 1 => Case { robot, params: random_params(rng), payload: None },
        2 | 3 => {
            let (robot, params) = mutated_valid(rng);
            Case { robot: robot.map(str::to_owned), params, payload: None }
        }
        4 => Case {
            robot,
            params: Vec::new(),
            payload: Some((rng.bytes(48), rng.pick(&ENCODINGS).map(str::to_owned))),
        },
        5 => {
            let json = rng.pick(&JSONS).as_bytes().to_vec();
            let json = if rng.chance(3) { json } else { mutate(rng, &json) };
            Case { robot, params: Vec::new(), payload: Some((json, rng.pick(&ENCODINGS).map(str::to_owned))) }
        }
        6 => {
            let bytes = if let Some(id) = &robot {
                let mut spec = random_spec(rng, book, id);
                if rng.chance(2) {
                    spec.robot_id.clear();
                }
                encode(&spec)
            } else {
                let mut f = book.to_proto();
                let i = rng.below(f.followers.len());
                let id = f.followers[i].robot_id.clone();
                f.followers[i] = random_spec(rng, book, &id);
                if rng.chance(4) {
                    f.leader_id = rng.pick(&WORDS).to_string();
                }
                encode(&f)
            };
            let encoding = if rng.chance(4) {
                *rng.pick(&ENCODINGS)
            } else {
                Some(if robot.is_some() { SPEC_PB } else { FORMATION_PB })
            };
            Case { robot, params: Vec::new(), payload: Some((bytes, encoding.map(str::to_owned))) }
        }
        _ => {
            let bytes = mutate(rng, &encode(&book.to_proto()));
            Case { robot: None, params: Vec::new(), payload: Some((bytes, Some(FORMATION_PB.to_owned()))) }
        }
    }
}

#[test]
fn thousands_of_arbitrary_requests_never_panic_nor_leave_a_bad_book() {
    let base = base_book();
    let mut book = base.clone();
    let mut rng = FuzzRng::new(0x0f10_7111_a009);
    let (mut read, mut refused, mut applied) = (0, 0, 0);
    for tick in 0..4000 {
        // Start again now and then, so accepted changes do not drift the book far.
        if tick % 200 == 0 {
            book = base.clone();
        }
        let case = random_case(&mut rng, &book);
        match run(&mut book, &case, tick) {
            Outcome::Read => read += 1,
            Outcome::Refused(_) => refused += 1,
            Outcome::Applied => applied += 1,
        }
    }
    // The generator reaches every outcome (it would prove little otherwise).
    assert!(read > 0 && applied > 50 && refused > 2000, "read {read}, applied {applied}, refused {refused}");
}

/// The kinds of bad request of the issue's seeded run, each surely bad.
fn bad_case(rng: &mut FuzzRng, book: &FormationBook, kind: usize) -> Case {
    let follower = *rng.pick(&["f1", "f2", "f3"]);
    let gain = *rng.pick(&["kx", "ky", "ktheta"]);
    match kind {
        0 => Case::params(
            Some(follower),
            &[(gain, *rng.pick(&["1e300", "inf", "NaN", "-1", "0", "100.5", "1e9", "-0"]))],
        ),
        1 => {
            let beta = format!(
                "{}",
                (BEARING_MAX + 1e-9 + rng.below(1000) as f64) * if rng.chance(2) { 1.0 } else { -1.0 }
            );
            let (name, value) = if rng.chance(2) {
                ("beta", beta)
            } else {
                ("beta_deg", format!("{}", 720.5 + rng.below(1000) as f64))
            };
            Case::params(Some(follower), &[(name, &value)])
        }
        2 => Case::payload(
            None,
            (0..1 + rng.below(24)).map(|_| rng.next_u64() as u8).collect(),
            Some(FORMATION_PB),
        ),
        3 => {
            let n = 1 + rng.below(4);
            let values: Vec<String> = (0..n).map(|_| value(rng)).collect();
            let params: Vec<(&str, &str)> = values.iter().map(|v| ("", v.as_str())).collect();
            Case::params(if rng.chance(2) { None } else { Some(follower) }, &params)
        }
        4 => Case::params(Some(follower), &[("d", "0.3"), (*rng.pick(&["d", "distance"]), "0.4")]),
        5 => Case::params(
            None,
            &[("shape", "line"), ("spacing", "0.3"), (*rng.pick(&["colour", "D", "d", "spacing "]), "1")],
        ),
        6 => Case::params(Some(follower), &[("epoch", *rng.pick(&["abc", "-1", "1.5", "", "1e3"]))]),
        7 => Case::params(Some(follower), &[("epoch", "0"), ("d", "0.3")]),
        8 => {
            let d = format!(
                "{}",
                book.view().followers.iter().find(|f| f.id == follower).map_or(0.2, |f| f.distance)
            );
            Case::params(Some(follower), &[("d", &d)])
        }
        9 => Case::params(Some(follower), &[("d", *rng.pick(&["50", "0.01", "-1", "0.05", "10.0001"]))]),
        10 => Case::payload(
            None,
            br#"{"shape": "line", "spacing": 0.3}"#.to_vec(),
            *rng.pick(&[None, Some("zenoh/bytes"), Some("text/plain")]),
        ),
        11 => {
            let mut f = book.to_proto();
            f.followers[0].distance = 0.3;
            Case::payload(
                None,
                encode(&f),
                *rng.pick(&[None, Some("zenoh/bytes"), Some("application/protobuf"), Some(SPEC_PB)]),
            )
        }
        12 => Case::params(Some(follower), &[("leader", &"f".repeat(65 + rng.below(10_000)))]),
        13 => {
            let mut spec = spec_for(book, follower);
            spec.distance = 0.3;
            match rng.below(3) {
                0 => spec.gains = None,
                1 => spec.controller = 0,
                _ => spec.leader_id.clear(),
            }
            Case::payload(Some(follower), encode(&spec), Some(SPEC_PB))
        }
        _ => Case::params(
            None,
            &[("shape", "wedge"), ("spacing", *rng.pick(&["0", "-0.3", "20", "1e300", "NaN"]))],
        ),
    }
}

#[test]
fn none_of_three_hundred_seeded_bad_requests_is_accepted() {
    let mut book = base_book();
    let mut rng = FuzzRng::new(300);
    let mut accepted = Vec::new();
    for i in 0..300 {
        let case = bad_case(&mut rng, &book, i % 15);
        match run(&mut book, &case, i as u64) {
            Outcome::Refused(_) => {}
            other => accepted.push((case, other)),
        }
    }
    assert!(accepted.is_empty(), "{} of 300 accepted: {accepted:?}", accepted.len());
}

#[test]
fn the_issues_accepted_requests_are_refused() {
    let mut book = base_book();
    let cases = [
        (Case::params(Some("f2"), &[("kx", "1e300")]), "parameter `kx`: 1e300 s⁻¹ is outside (0, 100] s⁻¹"),
        (
            Case::params(Some("f2"), &[("beta", "1e9")]),
            "parameter `beta`: 1000000000.0 rad is outside [-4π, 4π] rad",
        ),
        (Case::params(None, &[("", ""), ("", ""), ("", "")]), "parameter with an empty name (`=`)"),
        (Case::params(Some("f2"), &[("d", "1"), ("d", "2")]), "parameter `d` given twice"),
        (
            Case::payload(None, vec![0x20, 0x07, 0x28, 0x01], Some(FORMATION_PB)),
            "flotilla.v1.Formation.leader_id",
        ),
        (
            Case::payload(None, vec![0x0a, 0x06, b'l', b'e', b'a', b'd', b'e', b'r'], Some(FORMATION_PB)),
            "flotilla.v1.Formation.followers is missing",
        ),
        (Case::payload(None, encode(&book.to_proto()), None), "payload encoding `none` is not accepted here"),
    ];
    for (case, expected) in cases {
        match run(&mut book, &case, 1) {
            Outcome::Refused(message) => {
                assert!(message.starts_with(expected) || message.contains(expected), "{case:?}: {message}")
            }
            other => panic!("{case:?}: {other:?}"),
        }
    }
    assert_eq!(book.epoch(), 0);
}
