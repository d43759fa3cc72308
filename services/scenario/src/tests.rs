use super::*;
use flotilla_core::sim::Localisation;

#[test]
fn presets_parse_and_build() {
    for name in presets::names().into_iter().filter(|n| n.starts_with("paper")) {
        let s = presets::load(name).unwrap().unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(s.name, name);
        assert_eq!(s.ticks(), 24_000);
        for method in &s.methods {
            for level in 0..s.noise.levels.get_ref().len() {
                let c = s.sim_config(*method, level).unwrap();
                assert_eq!(c.formation.followers().len(), 3);
                assert_eq!(
                    matches!(c.followers[0].localisation, Localisation::Ekf(_)),
                    *method == Method::Ekf
                );
            }
        }
    }
}

#[test]
fn the_leader_input_noise_is_a_choice_the_paper_presets_make_off() {
    for name in ["paper-fit", "paper-printed"] {
        let s = presets::load(name).unwrap().unwrap();
        assert!(!s.sim_config(Method::StableTracking, 0).unwrap().leader_input_noise, "{name}");
    }
    // Absent, the leader is noisy like every robot (the behaviour of files written before).
    let s = presets::load("switches").unwrap().unwrap();
    assert!(s.sim_config(Method::StableTracking, 0).unwrap().leader_input_noise);
    let text = presets::text("paper-fit").unwrap().replace("input_noise = false", "input_noise = 0");
    let message = parse(&text, "bad.toml").unwrap_err().to_string();
    assert!(message.contains("bad.toml:") && message.contains("input_noise"), "{message}");
}

#[test]
fn the_large_fleet_presets_generate_their_trees() {
    for (name, count, branching) in [("fleet-100", 100, 2), ("fleet-1000", 1000, 4)] {
        let s = presets::load(name).unwrap().unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(s.ticks(), 3000, "{name}: 60 s at 50 Hz");
        let c = s.sim_config(Method::StableTracking, 0).unwrap();
        let followers = c.formation.followers();
        assert_eq!(followers.len(), count, "{name}");
        assert_eq!(followers.iter().filter(|f| f.leader.as_str() == "leader").count(), branching, "{name}");
        assert!(followers.iter().all(|f| f.distance >= 0.3 - 1e-9), "{name}");
    }
}

#[test]
fn a_generated_formation_is_refused_precisely() {
    let with = |formation: &str| {
        let text = presets::text("paper-fit").unwrap();
        let cut = text.find("[formation]").unwrap();
        parse(&format!("{}{formation}", &text[..cut]), "t.toml")
    };
    let ok =
        with("[formation]\n[formation.generate]\nshape = \"wedge\"\ncount = 7\nspacing = 0.25\n").unwrap();
    let f = ok.formation().unwrap();
    assert_eq!(f.followers().len(), 7);
    assert_eq!(f.followers()[6].id.as_str(), "f7");
    let err = |formation: &str| with(formation).unwrap_err().to_string();
    assert!(
        err("[formation]\nfollowers = [{ id = \"a\", distance = 0.2, bearing = 0.0 }]\n[formation.generate]\nshape = \"line\"\ncount = 3\nspacing = 0.3\n")
            .contains("not both")
    );
    assert!(err("[formation]\n").contains("list `followers` or give `[formation.generate]`"));
    assert!(err("[formation.generate]\nshape = \"blob\"\ncount = 3\nspacing = 0.3\n").contains("blob"));
    assert!(err("[formation.generate]\nshape = \"line\"\ncount = 0\nspacing = 0.3\n").contains("count 0"));
    assert!(err("[formation.generate]\nshape = \"line\"\ncount = 3\nspacing = -0.3\n").contains("spacing"));
    assert!(
        err("[formation.generate]\nshape = \"line\"\ncount = 3\nspacing = 0.3\nbranching = 2\n")
            .contains("generate.branching applies to shape \"tree\" only")
    );
    assert!(
        err("[formation.generate]\nshape = \"grid\"\ncount = 3\nspacing = 0.3\ncolumns = 0\n")
            .contains("columns")
    );
    assert!(
        err("[formation.generate]\nshape = \"tree\"\ncount = 3\nspacing = 0.3\nbranching = 0\n")
            .contains("branching")
    );
}

#[test]
fn preset_files_match_the_embedded_copies() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios");
    for name in presets::names() {
        let on_disk = load(&dir.join(format!("{name}.toml"))).unwrap();
        assert_eq!(on_disk, presets::load(name).unwrap().unwrap());
    }
}

#[test]
fn every_shipped_scenario_file_builds() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios");
    let mut names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    assert!(names.len() >= 3, "{names:?}");
    for path in names.iter().filter(|p| p.extension().is_some_and(|e| e == "toml")) {
        let s = load(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        for method in &s.methods {
            s.sim_config(*method, 0).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        }
    }
    // The compose deployment's six-follower fleet: f4-f6 follow f1-f3.
    let six = load(&dir.join("fleet-six.toml")).unwrap();
    let c = six.sim_config(Method::StableTracking, 0).unwrap();
    let leaders: Vec<(&str, &str)> =
        c.formation.followers().iter().map(|f| (f.id.as_str(), f.leader.as_str())).collect();
    assert_eq!(leaders[3..], [("f4", "f1"), ("f5", "f2"), ("f6", "f3")]);
}

#[test]
fn ekf_timing_in_ticks() {
    let s = presets::load("paper-fit").unwrap().unwrap();
    let c = s.sim_config(Method::Ekf, 1).unwrap();
    let Localisation::Ekf(e) = c.followers[0].localisation else { panic!("not an EKF") };
    assert_eq!(e.period_ticks, 100);
    assert_eq!(e.latency_ticks, 50);
    assert!((e.process_noise.sigma_v - 0.1).abs() < 1e-15);
}

fn with(replace: &str, by: &str) -> String {
    let text = presets::text("paper-fit").unwrap();
    assert!(text.contains(replace), "{replace}");
    text.replacen(replace, by, 1)
}

fn error_of(text: &str) -> String {
    parse(text, "test.toml").unwrap_err().to_string()
}

#[test]
fn unknown_field_names_file_line_and_field() {
    let text = with("speed = 0.3 ", "sped = 0.3 ");
    let line = text.lines().position(|l| l.starts_with("sped")).unwrap() + 1;
    let err = error_of(&text);
    assert!(err.starts_with(&format!("test.toml:{line}:")), "{err}");
    assert!(err.contains("unknown field `sped`"), "{err}");
}

#[test]
fn bad_values_name_the_line() {
    let text = with("dt = 0.01 ", "dt = -0.01 ");
    let line = text.lines().position(|l| l.starts_with("dt = -0.01")).unwrap() + 1;
    let err = error_of(&text);
    assert!(err.starts_with(&format!("test.toml:{line}:")), "{err}");
    assert!(err.contains(": dt: expected a finite number greater than 0, got -0.01"), "{err}");
    let err = error_of(&with("amplitude = 0.002", "amplitude = nan"));
    assert!(err.contains("leader.omega: expected a finite number, got NaN"), "{err}");
    assert!(error_of(&with("runs = 100", "runs = 0")).contains("nonzero"));
    assert!(error_of(&with("speed = 0.3 ", "speed = nan ")).contains("finite"));
    assert!(error_of(&with("integrator = \"euler\"", "integrator = \"rk4\"")).contains("rk4"));
    assert!(error_of(&with("seed = 2010\n", "")).contains("missing field `seed`"));
}

#[test]
fn cross_field_errors_are_located() {
    let err = error_of(&with("rate_hz = 1.0", "rate_hz = 30.0"));
    assert!(err.contains("ekf.rate_hz") && err.contains("whole number"), "{err}");
    let err = error_of(&with("duration = 240.0", "duration = 240.005"));
    assert!(err.contains("duration"), "{err}");
    let text = with("{ id = \"f3\", distance", "{ id = \"f3\", leader = \"ghost\", distance");
    let line = text.lines().position(|l| l.starts_with("[formation]")).unwrap() + 1;
    let err = error_of(&text);
    assert!(err.starts_with(&format!("test.toml:{line}:")), "{err}");
    assert!(err.contains("follows unknown robot `ghost`"), "{err}");
    let err = error_of(&with("distance = 0.2, bearing_deg = 45.0", "distance = 0.0, bearing_deg = 45.0"));
    assert!(err.contains("formation") && err.contains("distance"), "{err}");
    let err = error_of(&with("bearing_deg = 45.0", "bearing_deg = 45.0, bearing = 0.7"));
    assert!(err.contains("exactly one"), "{err}");
    let err =
        error_of(&with("{ id = \"f1\", distance", "{ id = \"f1\", leader = \"f2\", distance").replacen(
            "{ id = \"f2\", distance",
            "{ id = \"f2\", leader = \"f1\", distance",
            1,
        ));
    assert!(err.contains("cycle"), "{err}");
}

#[test]
fn formation_defaults_to_the_paper_square() {
    let text = presets::text("paper-printed").unwrap();
    assert!(!text.contains("[formation]"));
    let s = parse(text, "x").unwrap();
    assert_eq!(s.formation_spec().unwrap(), flotilla_core::FormationSpec::paper_square());
}

#[test]
fn paper_table_lookup() {
    assert_eq!(paper::row(Method::Ekf, 0.1, 0.1).unwrap().theta_deg, 1.2222);
    assert!(paper::row(Method::Ekf, 0.1, 0.01).is_none());
}

#[test]
fn robot_table_maps_to_actuator_limits() {
    use flotilla_core::ActuatorLimits;
    let s = presets::load("paper-fit").unwrap().unwrap();
    assert!(s.robot.is_none());
    assert_eq!(s.sim_config(Method::Ekf, 0).unwrap().actuator, ActuatorLimits::DEFAULT);
    let text = with("[controller]", "[robot]\nv_max = 0.5\nomega_max = 1.5\naccel_max = 2.0\n\n[controller]");
    let c = parse(&text, "t").unwrap().sim_config(Method::StableTracking, 0).unwrap();
    assert_eq!(c.actuator, ActuatorLimits::new(0.5, 1.5, Some(2.0), None).unwrap());
    let text = with("[controller]", "[robot]\nv_max = 0.5\nomega_max = 1.5\nalpha_max = 3.0\n\n[controller]");
    let c = parse(&text, "t").unwrap().sim_config(Method::StableTracking, 0).unwrap();
    assert_eq!(c.actuator.alpha_max(), Some(3.0));
    assert_eq!(c.actuator.accel_max(), None);
}

#[test]
fn robot_table_errors_name_the_field_and_line() {
    let table = "[robot]\nv_max = 1.0\nomega_max = 6.0\naccel_max = 2.0\nalpha_max = 8.0\n\n[controller]";
    assert!(parse(&with("[controller]", table), "t").is_ok());
    for (field, bad) in [
        ("v_max", "0.0"),
        ("v_max", "-1.0"),
        ("v_max", "nan"),
        ("omega_max", "inf"),
        ("omega_max", "-inf"),
        ("accel_max", "0.0"),
        ("accel_max", "-2.0"),
        ("alpha_max", "nan"),
        ("alpha_max", "1e999"),
    ] {
        let good = table.lines().find(|l| l.starts_with(&format!("{field} ="))).unwrap();
        let text = with("[controller]", &table.replacen(good, &format!("{field} = {bad}"), 1));
        let line = text.lines().position(|l| l == format!("{field} = {bad}")).unwrap() + 1;
        let err = error_of(&text);
        assert!(err.starts_with(&format!("test.toml:{line}:")), "{field} = {bad}: {err}");
        // toml refuses 1e999 itself (it overflows); every other value reaches the check.
        let why = if bad == "1e999" { "overflowed" } else { "expected a finite number greater than 0" };
        assert!(err.contains(&format!("robot.{field}: ")) && err.contains(why), "{err}");
    }
    let err = error_of(&with(
        "[controller]",
        "[robot]\nv_max = 1.0\nomega_max = 6.0\njerk_max = 1.0\n\n[controller]",
    ));
    assert!(err.contains("unknown field `jerk_max`"), "{err}");
    let err = error_of(&with("[controller]", "[robot]\nv_max = 1.0\n\n[controller]"));
    assert!(err.contains("missing field `omega_max`"), "{err}");
    let err = error_of(&with("[controller]", "[robot]\nv_max = \"fast\"\nomega_max = 6.0\n\n[controller]"));
    assert!(err.contains("robot.v_max"), "{err}");
}

/// Runs `runs` runs (of at most `ticks` ticks) of every case of every preset and returns,
/// over every robot and step, the actuator counts and the largest |v| and |ω| applied.
fn preset_actuator_use(runs: u64, ticks: u64) -> (flotilla_core::ActuatorCounts, f64, f64) {
    use flotilla_core::rng::SeedTree;
    use flotilla_core::sim::{FleetSim, FollowerSample, RobotState};
    let mut total = flotilla_core::ActuatorCounts::default();
    let (mut v_max, mut w_max) = (0.0f64, 0.0f64);
    // The paper's presets: their Table 1 must not change (the large fleets' long chains
    // are another question, left to their own runs).
    for name in presets::names().into_iter().filter(|n| n.starts_with("paper")) {
        let s = presets::load(name).unwrap().unwrap();
        let seeds = SeedTree::new(s.seed);
        for method in &s.methods {
            for level in 0..s.noise.levels.get_ref().len() {
                let mut c = s.sim_config(*method, level).unwrap();
                c.ticks = c.ticks.min(ticks);
                for run in 0..runs {
                    let mut sim = FleetSim::new(&c, &seeds, run).unwrap();
                    sim.run(&mut |_, states: &[RobotState], _: &[FollowerSample]| {
                        for st in states {
                            v_max = v_max.max(st.velocity.v.abs());
                            w_max = w_max.max(st.velocity.omega.abs());
                        }
                    });
                    for r in 0..=c.formation.followers().len() {
                        let n = sim.plant().actuator_counts(r);
                        total.saturated += n.saturated;
                        total.refused += n.refused;
                    }
                }
            }
        }
    }
    (total, v_max, w_max)
}

#[test]
fn the_default_limits_never_bind_in_the_presets() {
    let (counts, v, w) = preset_actuator_use(1, 6000);
    assert_eq!(counts, flotilla_core::ActuatorCounts::default(), "largest |v| {v}, |ω| {w}");
}

/// Every run of every preset (slow in debug: `cargo test --release -- --ignored`).
#[test]
#[ignore = "every run of both presets; run in release"]
fn the_default_limits_never_bind_in_any_preset_run() {
    let (counts, v, w) = preset_actuator_use(100, u64::MAX);
    println!(
        "saturated {}, refused {}, largest |v| {v} m/s, |ω| {w} rad/s",
        counts.saturated, counts.refused
    );
    assert_eq!(counts, flotilla_core::ActuatorCounts::default());
}

#[test]
fn the_robot_table_shown_in_paper_fit_is_the_default() {
    let text = presets::text("paper-fit").unwrap();
    let shown =
        text.replace("# [robot]", "[robot]").replace("# v_max", "v_max").replace("# omega_max", "omega_max");
    let s = parse(&shown, "x").unwrap();
    assert!(s.robot.is_some());
    assert_eq!(s.actuator_limits().unwrap(), flotilla_core::ActuatorLimits::DEFAULT);
}
