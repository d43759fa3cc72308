//! A bounded fuzz of the scenario decoder: arbitrary bytes, and mutations of every shipped
//! scenario (byte flips, truncations, numbers replaced by NaN, infinities, huge and
//! negative values, deleted, duplicated and swapped lines), through parsing, validation,
//! `sim_config` and a few ticks of the simulation.
//!
//! It must never panic, and every refusal must say something: a non-empty message, on a
//! line of the text. The generator is seeded, so a run is the same every time; a case it
//! ever finds is kept below as a named regression test.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use flotilla_core::rng::SeedTree;
use flotilla_core::sim::{FleetSim, FollowerSample, RobotState};
use flotilla_scenario::{ScenarioError, parse, presets};
use flotilla_testkit::FuzzRng;

/// Inputs per run: about a second in a debug build. `FLOTILLA_FUZZ_CASES` and
/// `FLOTILLA_FUZZ_SEED` (decimal) run a longer or different, still seeded, search.
const CASES: usize = 4000;
const SEED: u64 = 0x00F1_0711_1A5C_E4A1;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Values a number in a scenario is replaced with: the ones that break naive code.
const NASTY_NUMBERS: &[&str] = &[
    "nan",
    "+nan",
    "-nan",
    "inf",
    "+inf",
    "-inf",
    "1e308",
    "-1e308",
    "1.7976931348623157e308",
    "1e309",
    "1e-320",
    "5e-324",
    "-0",
    "-0.0",
    "0",
    "0.0",
    "-1",
    "1e300",
    "4294967296",
    "9007199254740993",
    "9223372036854775807",
    "-9223372036854775808",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999999999",
    "0x7fffffffffffffff",
    "1_000_000",
    "\"0.3\"",
    "[]",
    "{}",
    "true",
];

/// Every shipped scenario text: the embedded presets, `scenarios/*.toml`, the end-to-end
/// tests' scenarios, and a preset with a `[robot]` table so its fields get mutated too.
fn corpus() -> Vec<String> {
    let mut texts: Vec<String> = presets::PRESETS.iter().map(|(_, t)| (*t).to_owned()).collect();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    for dir in [root.join("scenarios"), root.join("tests/scenarios")] {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        let mut paths: Vec<_> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        paths.sort();
        for path in paths.iter().filter(|p| p.extension().is_some_and(|e| e == "toml")) {
            texts.push(std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())));
        }
    }
    let robot = "[robot]\nv_max = 1.0\nomega_max = 6.0\naccel_max = 2.0\nalpha_max = 8.0\n\n";
    let with_robot = presets::PRESETS[0].1.replacen("[controller]", &format!("{robot}[controller]"), 1);
    texts.push(with_robot);
    assert!(texts.len() >= 4, "{} scenario texts", texts.len());
    texts
}

/// Byte ranges of the number-like tokens of `text`.
fn numbers(text: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < text.len() {
        let starts = text[i].is_ascii_digit()
            || (matches!(text[i], b'-' | b'+') && text.get(i + 1).is_some_and(u8::is_ascii_digit));
        let after_word = i > 0 && (text[i - 1].is_ascii_alphanumeric() || text[i - 1] == b'_');
        if starts && !after_word {
            let start = i;
            i += 1;
            while i < text.len()
                && (text[i].is_ascii_alphanumeric() || matches!(text[i], b'.' | b'_' | b'-' | b'+'))
            {
                i += 1;
            }
            out.push((start, i));
        } else {
            i += 1;
        }
    }
    out
}

/// Byte ranges of the lines of `text`, newline included.
fn lines(text: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = 0;
    for (i, b) in text.iter().enumerate() {
        if *b == b'\n' {
            out.push((start, i + 1));
            start = i + 1;
        }
    }
    if start < text.len() {
        out.push((start, text.len()));
    }
    out
}

fn splice(text: &mut Vec<u8>, (start, end): (usize, usize), by: &[u8]) {
    text.splice(start..end, by.iter().copied());
}

/// One to four random edits of `text`: TOML's own (a byte replaced by its punctuation, a
/// number replaced by a nasty one, a line deleted or duplicated) mixed with the shared byte
/// mutations.
fn mutate(rng: &mut FuzzRng, text: &str) -> Vec<u8> {
    let mut t = text.as_bytes().to_vec();
    for _ in 0..=rng.below(4) {
        if t.is_empty() {
            break;
        }
        match rng.below(8) {
            0 => {
                let i = rng.below(t.len());
                t[i] = *rng.pick(b"=[]{}\",.#\n\t 0123456789-+eE_\\'\x00\xff\xc3");
            }
            1 | 2 => {
                let spans = numbers(&t);
                if !spans.is_empty() {
                    let span = *rng.pick(&spans);
                    splice(&mut t, span, rng.pick(NASTY_NUMBERS).as_bytes());
                }
            }
            3 => {
                let spans = lines(&t);
                let span = *rng.pick(&spans);
                splice(&mut t, span, b"");
            }
            4 => {
                let spans = lines(&t);
                let (start, end) = *rng.pick(&spans);
                let line = t[start..end].to_vec();
                t.splice(start..start, line);
            }
            _ => flotilla_testkit::mutate_once(rng, &mut t),
        }
    }
    t
}

/// Arbitrary bytes, half the time from TOML's own punctuation so the parser gets further.
fn arbitrary(rng: &mut FuzzRng) -> Vec<u8> {
    if rng.chance(2) {
        rng.bytes(255)
    } else {
        (0..rng.below(256)).map(|_| *rng.pick(b"abc_xyz=[]{}\".,#\n 019-+.einfa")).collect()
    }
}

/// Decodes `text` as the binaries do and checks what comes out: `Ok(true)` accepted,
/// `Ok(false)` refused properly, `Err` says what broke a promise; a panic propagates.
fn check(text: &str) -> Result<bool, String> {
    match parse(text, "fuzz.toml") {
        Ok(scenario) => {
            if scenario.ticks() == 0 {
                return Err("accepted a scenario with no ticks".into());
            }
            scenario.actuator_limits().map_err(|e| format!("accepted bad [robot]: {e}"))?;
            for method in &scenario.methods {
                for level in 0..scenario.noise.levels.get_ref().len() {
                    let config =
                        scenario.sim_config(*method, level).map_err(|e| format!("accepted, then {e}"))?;
                    // A few ticks: what the scenario accepted must also run.
                    let mut sim = FleetSim::new(&config, &SeedTree::new(scenario.seed), 0)
                        .map_err(|e| format!("accepted, then the simulation refused: {e}"))?;
                    for _ in 0..3.min(config.ticks) {
                        sim.step(&mut |_, _: &[RobotState], _: &[FollowerSample]| {});
                    }
                    if let Some(bad) =
                        sim.states().iter().find(|s| !(s.pose.is_finite() && s.velocity.is_finite()))
                    {
                        return Err(format!("accepted, then a robot's state became {bad:?}"));
                    }
                }
            }
            Ok(true)
        }
        Err(e) => {
            let (line, message) = match &e {
                ScenarioError::Io { .. } => return Err(format!("an I/O error from text: {e}")),
                ScenarioError::Parse { line, message, .. } => (*line, message.clone()),
                ScenarioError::Invalid { line, field, message, .. } => {
                    if field.trim().is_empty() {
                        return Err(format!("an error naming no field: {e}"));
                    }
                    (*line, message.clone())
                }
            };
            if message.trim().is_empty() || e.to_string().trim().is_empty() {
                return Err(format!("an empty error message: {e:?}"));
            }
            let last_line = text.matches('\n').count() + 1;
            if line == 0 || line > last_line {
                return Err(format!("line {line} outside 1..={last_line}: {e}"));
            }
            Ok(false)
        }
    }
}

/// `check`, with a panic turned into a failure.
fn survives(text: &str) -> Result<bool, String> {
    catch_unwind(AssertUnwindSafe(|| check(text))).unwrap_or_else(|panic| {
        let why = panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
            .unwrap_or_default();
        Err(format!("panicked: {why}"))
    })
}

#[test]
fn seeded_fuzz_of_every_shipped_scenario() {
    let corpus = corpus();
    let (cases, seed) = (env_or("FLOTILLA_FUZZ_CASES", CASES), env_or("FLOTILLA_FUZZ_SEED", SEED));
    let mut rng = FuzzRng::new(seed);
    let mut failures = Vec::new();
    let mut accepted = 0;
    for _ in 0..cases {
        let bytes = if rng.below(5) == 0 {
            arbitrary(&mut rng)
        } else {
            let base = rng.below(corpus.len());
            mutate(&mut rng, &corpus[base])
        };
        let text = String::from_utf8_lossy(&bytes);
        match survives(&text) {
            Ok(true) => accepted += 1,
            Ok(false) => {}
            Err(why) => failures.push(format!("{why}\n  input: {text:?}")),
        }
    }
    eprintln!("{accepted} of {cases} inputs accepted, {} failed", failures.len());
    // Mutations must leave enough scenarios valid to reach the simulation.
    assert!(accepted * 20 >= cases, "only {accepted} of {cases} inputs accepted");
    // The unmutated texts are accepted.
    for text in &corpus {
        assert!(parse(text, "corpus").is_ok(), "{text}");
    }
    assert!(failures.is_empty(), "{} of {cases} inputs failed:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn the_mutators_do_what_they_say() {
    assert_eq!(
        numbers(b"dt = 0.01 # s\nx = -3e-2, y=1_0\nf1 = 2"),
        vec![(5, 9), (18, 23), (27, 30), (36, 37)]
    );
    assert_eq!(lines(b"a\nb\nc"), vec![(0, 2), (2, 4), (4, 5)]);
    let mut a = FuzzRng::new(7);
    let mut b = FuzzRng::new(7);
    assert_eq!(mutate(&mut a, "dt = 0.01\nseed = 3\n"), mutate(&mut b, "dt = 0.01\nseed = 3\n"));
}

/// `fleet-six.toml` with `along` mutated; `f4`–`f6` follow `f1`–`f3`.
fn six_with_along(along: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/fleet-six.toml");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(text.contains("along = -0.003"));
    text.replacen("along = -0.003", &format!("along = {along}"), 1)
}

/// Found by the fuzz (seed 11): a finite start offset of ±1e308 was accepted, but a
/// follower of a follower is offset twice and started at ±inf.
#[test]
fn regression_chained_start_offset_overflows() {
    for along in ["-1e308", "1.7976931348623157e308"] {
        let text = six_with_along(along);
        assert_eq!(survives(&text), Ok(false), "{along}");
        let err = parse(&text, "six.toml").unwrap_err().to_string();
        assert!(err.contains("`f4` would start at a non-finite pose"), "{err}");
    }
    // A large but harmless offset is still accepted.
    assert_eq!(survives(&six_with_along("-1e300")), Ok(true));
}
