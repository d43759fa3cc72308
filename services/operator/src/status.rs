//! `flotilla status`: the plant's status as a person reads it — one screen whatever the
//! fleet's size — or, with `--json`, the whole document.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde_json::Value;

/// How many names a line lists before it says how many more there are.
const NAMES_SHOWN: usize = 8;

/// How long apart the two reads that give the tick rate are.
const RATE_WINDOW: Duration = Duration::from_millis(500);

/// Prints the fleet's status: a summary, or the JSON document with `json`.
pub async fn run(common: &flotilla_fleet::CommonArgs, json: bool) -> Result<()> {
    let keys = common.keys()?;
    let link = crate::client::session(common).await?;
    let selector = format!("{}/control/status", keys.root());
    let first = link.get(&selector, None).await?;
    if json {
        println!("{}", crate::client::pretty(&first));
        return Ok(());
    }
    let first: Value = serde_json::from_str(&first).context("the plant's status is not JSON")?;
    // The rate from two reads (a running clock only).
    let running = first["paused"] == false && first["finished"] == false;
    let mut rate = None;
    let mut latest = first.clone();
    if running {
        let started = Instant::now();
        tokio::time::sleep(RATE_WINDOW).await;
        if let Ok(text) = link.get(&selector, None).await
            && let Ok(second) = serde_json::from_str::<Value>(&text)
        {
            let ticks =
                second["tick"].as_u64().unwrap_or(0).saturating_sub(first["tick"].as_u64().unwrap_or(0));
            rate = Some(ticks as f64 / started.elapsed().as_secs_f64());
            latest = second;
        }
    }
    print!("{}", summary(&latest, rate));
    Ok(())
}

/// The status document as lines a person reads: mode, tick and rate, peers by role,
/// robots stopped and why, delays, refusals, actuator limits. At most a dozen lines, for
/// three robots or a thousand.
#[must_use]
pub fn summary(s: &Value, rate: Option<f64>) -> String {
    let mut out = String::new();
    let text = |v: &Value| v.as_str().unwrap_or("?").to_owned();
    let number = |v: &Value| v.as_u64().unwrap_or(0);
    let state = if s["finished"] == true {
        "finished"
    } else if s["paused"] == true {
        "paused"
    } else {
        "running"
    };
    let total = number(&s["total_ticks"]);
    let of = if total == 0 { String::new() } else { format!(" of {total}") };
    let rate = rate.map_or(String::new(), |r| format!(", {r:.1} ticks/s"));
    let _ = writeln!(
        out,
        "fleet `{}`: {}, {state}, tick {}{of}{rate}, formation epoch {}",
        text(&s["fleet"]),
        text(&s["mode"]),
        number(&s["tick"]),
        number(&s["formation_epoch"])
    );

    // Peers by role.
    let alive: Vec<&str> =
        s["alive"].as_array().map(|a| a.iter().filter_map(Value::as_str).collect()).unwrap_or_default();
    let mut roles: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for peer in &alive {
        let (role, id) = peer.split_once('/').unwrap_or((peer, ""));
        roles.entry(role).or_default().push(id);
    }
    let order = ["plant", "leader", "follower", "recorder", "analysis", "live", "operator", "router"];
    let mut parts = Vec::new();
    for role in order.iter().copied().chain(roles.keys().copied().filter(|r| !order.contains(r))) {
        if let Some(ids) = roles.get(role) {
            parts.push(if ids.len() == 1 && ids[0] == role {
                role.to_owned()
            } else if role == "router" {
                // Routers are named: which host is linked matters more than how many.
                format!(
                    "router {} ({})",
                    ids.len(),
                    first_of(ids.iter().map(|s| (*s).to_owned()), ids.len(), ", ")
                )
            } else {
                format!("{role} {}", ids.len())
            });
        }
    }
    let _ = writeln!(
        out,
        "peers live ({}): {}",
        alive.len(),
        if parts.is_empty() { "none".into() } else { parts.join(", ") }
    );

    // Robots held still, and why.
    let stopped: Vec<&str> =
        s["stopped"].as_array().map(|a| a.iter().filter_map(Value::as_str).collect()).unwrap_or_default();
    if stopped.is_empty() {
        let _ = writeln!(out, "robots stopped: none");
    } else {
        let why = |id: &str| s["stopped_reasons"][id].as_str().map_or(String::new(), |r| format!(" ({r})"));
        let listed = first_of(stopped.iter().map(|id| format!("{id}{}", why(id))), stopped.len(), ", ");
        let _ = writeln!(out, "robots stopped ({}): {listed}", stopped.len());
    }

    // How far apart the robots have been.
    let sep = &s["separation"];
    if let Some(min) = sep["min_distance"].as_f64() {
        let r = sep["radius"].as_f64().unwrap_or(0.0);
        let pair = sep["min_pair"]
            .as_array()
            .map(|p| p.iter().filter_map(Value::as_str).collect::<Vec<_>>().join("–"))
            .unwrap_or_default();
        let now = sep["now"].as_f64().map_or(String::new(), |d| format!(", now {d:.3} m"));
        let violations = number(&sep["violations"]);
        let below = if violations == 0 {
            format!("never below 2r = {:.3} m", 2.0 * r)
        } else {
            format!(
                "{violations} violations of 2r = {:.3} m, {:.2} s below",
                2.0 * r,
                sep["seconds_below"].as_f64().unwrap_or(0.0)
            )
        };
        let _ = writeln!(
            out,
            "separation: closest {min:.3} m ({pair}, tick {}){now}; {below}",
            number(&sep["min_tick"])
        );
    }

    // Delays (real time only).
    let ms = |v: &Value| v.as_u64().map_or("-".to_owned(), |us| format!("{:.2} ms", us as f64 / 1000.0));
    if !s["latency_p50_us"].is_null() || !s["delay_p50_us"].is_null() {
        let _ = writeln!(
            out,
            "state → command: received p50 {}, p99 {}; applied p50 {}, p99 {}",
            ms(&s["latency_p50_us"]),
            ms(&s["latency_p99_us"]),
            ms(&s["delay_p50_us"]),
            ms(&s["delay_p99_us"])
        );
    }

    // The controllers slowest to answer.
    let slowest: Vec<String> = s["slowest_controllers"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|c| format!("{} {} (max {})", text(&c["robot"]), ms(&c["p50_us"]), ms(&c["max_us"])))
                .collect()
        })
        .unwrap_or_default();
    if !slowest.is_empty() {
        let _ = writeln!(out, "slowest controllers (median of the last commands): {}", slowest.join(", "));
    }

    // Commands refused, by why.
    let refused: Vec<String> = ["future", "stale", "duplicate", "malformed"]
        .iter()
        .filter_map(|k| {
            let n = number(&s["refused"][k]);
            (n > 0).then(|| format!("{k} {n}"))
        })
        .collect();
    let _ = writeln!(
        out,
        "commands refused: {}",
        if refused.is_empty() { "none".into() } else { refused.join(", ") }
    );

    // Actuator limits: the robots most limited first.
    let mut limited: Vec<(&String, u64, u64)> = s["actuators"]
        .as_object()
        .map(|m| m.iter().map(|(id, a)| (id, number(&a["saturated"]), number(&a["refused"]))).collect())
        .unwrap_or_default();
    if limited.is_empty() {
        let _ = writeln!(out, "actuator limits: never reached");
    } else {
        limited.sort_by(|a, b| (b.1 + b.2).cmp(&(a.1 + a.2)).then(a.0.cmp(b.0)));
        let listed = first_of(
            limited.iter().map(|(id, sat, bad)| {
                let refused = if *bad > 0 { format!(", {bad} refused") } else { String::new() };
                format!("{id} {sat} saturated{refused}")
            }),
            limited.len(),
            "; ",
        );
        let _ = writeln!(out, "actuator limits reached by {} robots: {listed}", limited.len());
    }
    out
}

/// The first [`NAMES_SHOWN`] of `items` (of `count` in all) joined by `separator`, then
/// how many more there are.
fn first_of(items: impl Iterator<Item = String>, count: usize, separator: &str) -> String {
    let listed = items.take(NAMES_SHOWN).collect::<Vec<_>>().join(separator);
    match count.saturating_sub(NAMES_SHOWN) {
        0 => listed,
        more => format!("{listed}, and {more} more"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thousand_robots_fit_on_a_screen() {
        let followers: Vec<String> = (1..=1000).map(|k| format!("follower/f{k}")).collect();
        let mut alive = vec!["plant/plant".to_owned(), "leader/leader".to_owned()];
        alive.extend(followers);
        alive.push("recorder/recorder".to_owned());
        alive.extend(["router/a", "router/b", "router/c"].map(String::from));
        let stopped: Vec<String> = (1..=40).map(|k| format!("f{k}")).collect();
        let reasons: serde_json::Map<String, Value> =
            stopped.iter().map(|id| (id.clone(), Value::from("command timeout (500 ms)"))).collect();
        let actuators: serde_json::Map<String, Value> = (1..=30)
            .map(|k| (format!("f{k}"), serde_json::json!({ "saturated": k, "refused": 0 })))
            .collect();
        let s = serde_json::json!({
            "fleet": "big", "mode": "real-time", "tick": 1234, "total_ticks": 3000,
            "paused": false, "finished": false, "formation_epoch": 2,
            "alive": alive, "stopped": stopped, "stopped_reasons": reasons,
            "actuators": actuators,
            "refused": { "future": 0, "stale": 5, "duplicate": 0, "malformed": 1 },
            "latency_p50_us": 1760, "latency_p99_us": 6502, "delay_p50_us": 10126, "delay_p99_us": 12286,
            "slowest_controllers": [
                { "robot": "f977", "p50_us": 4210, "max_us": 9120, "commands": 128 },
                { "robot": "f12", "p50_us": 3900, "max_us": 4400, "commands": 128 },
            ],
            "separation": { "radius": 0.05, "min_distance": 0.0812, "min_tick": 930, "min_pair": ["f3", "f7"],
                            "now": 0.2, "seconds_below": 0.37, "violations": 2 },
        });
        let text = summary(&s, Some(49.8));
        let mut lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 8, "{text}");
        assert_eq!(
            lines.remove(3),
            "separation: closest 0.081 m (f3–f7, tick 930), now 0.200 m; 2 violations of 2r = 0.100 m, 0.37 s below"
        );
        assert_eq!(
            lines[0],
            "fleet `big`: real-time, running, tick 1234 of 3000, 49.8 ticks/s, formation epoch 2"
        );
        assert_eq!(lines[1], "peers live (1006): plant, leader, follower 1000, recorder, router 3 (a, b, c)");
        assert!(
            lines[2].starts_with("robots stopped (40): f1 (command timeout (500 ms)), f2"),
            "{}",
            lines[2]
        );
        assert!(lines[2].ends_with(", and 32 more"), "{}", lines[2]);
        assert_eq!(
            lines[3],
            "state → command: received p50 1.76 ms, p99 6.50 ms; applied p50 10.13 ms, p99 12.29 ms"
        );
        assert_eq!(
            lines[4],
            "slowest controllers (median of the last commands): f977 4.21 ms (max 9.12 ms), f12 3.90 ms (max \
             4.40 ms)"
        );
        assert_eq!(lines[5], "commands refused: stale 5, malformed 1");
        assert!(
            lines[6].starts_with("actuator limits reached by 30 robots: f30 30 saturated; f29"),
            "{}",
            lines[6]
        );
        assert!(lines.iter().all(|l| l.chars().count() < 400), "{text}");
    }

    #[test]
    fn a_quiet_lockstep_fleet_says_so() {
        let s = serde_json::json!({
            "fleet": "demo", "mode": "lockstep", "tick": 300, "total_ticks": 300,
            "paused": false, "finished": true, "formation_epoch": 0,
            "alive": ["plant/plant", "follower/f1"], "stopped": [], "stopped_reasons": {},
            "actuators": {}, "refused": { "future": 0, "stale": 0, "duplicate": 0, "malformed": 0 },
            "latency_p50_us": null, "latency_p99_us": null, "delay_p50_us": null, "delay_p99_us": null,
        });
        assert_eq!(
            summary(&s, None),
            "fleet `demo`: lockstep, finished, tick 300 of 300, formation epoch 0\n\
             peers live (2): plant, follower 1\n\
             robots stopped: none\n\
             commands refused: none\n\
             actuator limits: never reached\n"
        );
    }
}
