//! Foxglove service calls, forwarded to the fleet's queryables: each call becomes one Zenoh
//! `get`, exactly what `flotilla formation …` or a stock Zenoh client sends, and the
//! fleet's reply (or refusal) goes back to the Service Call panel word for word.
//!
//! | service | request (JSON object) | Zenoh query |
//! |---|---|---|
//! | `/formation/get` | `{}`, `{"robot": "f1"}` or `{"epoch": 2}` | `formation`, `robot/f1/formation`, `formation?epoch=2` |
//! | `/formation/set` | `{"shape": "line", "spacing": 0.3}`, `{"followers": [...]}`, or `{"robot": "f1", "d": 0.25, …}` | `formation` or `robot/<id>/formation` with the rest as its JSON payload |
//! | `/fleet/status` | `{}` | `control/status` |
//! | `/fleet/stop` | `{}` | `control/stop` |
//! | `/fleet/resume` | `{}` | `control/resume` |
//!
//! The request is checked only as far as routing it needs (an object, known fields for
//! the fixed services, a valid robot id); every value of a change is the plant's to check,
//! so its refusals read exactly as they do from the CLI.

use std::time::Duration;

use flotilla_fleet::FleetKeys;
use flotilla_fleet::formation::PAYLOAD_MAX;
use serde_json::{Map, Value};

/// The services, in the order they are advertised.
pub const SERVICES: [&str; 5] =
    ["/formation/get", "/formation/set", "/fleet/status", "/fleet/stop", "/fleet/resume"];

/// How long a call waits for the fleet's answer.
pub const ANSWER_WITHIN: Duration = Duration::from_secs(5);

/// One Zenoh query a service call becomes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetQuery {
    /// The selector: key expression and parameters.
    pub selector: String,
    /// A JSON payload (the change), if any.
    pub payload: Option<String>,
}

/// The query for a call of `service` with `request`, or why there is none: a message the
/// Service Call panel shows.
pub fn query_for(keys: &FleetKeys, service: &str, request: &[u8]) -> Result<FleetQuery, String> {
    if request.len() > PAYLOAD_MAX {
        return Err(format!(
            "{service}: the request is {} bytes; at most {PAYLOAD_MAX} are accepted",
            request.len()
        ));
    }
    let mut fields = object(service, request)?;
    let plain = |selector: String| FleetQuery { selector, payload: None };
    match service {
        "/formation/get" => {
            only(service, &fields, &["robot", "epoch"])?;
            match (fields.get("robot"), fields.get("epoch")) {
                (Some(_), Some(_)) => Err(format!("{service}: give `robot` or `epoch`, not both")),
                (Some(robot), None) => Ok(plain(keys.robot_formation(robot_id(service, robot)?))),
                (None, Some(epoch)) => {
                    let epoch = epoch
                        .as_u64()
                        .ok_or_else(|| format!("{service}: `epoch` must be a whole number, got {epoch}"))?;
                    Ok(plain(format!("{}?epoch={epoch}", keys.formation())))
                }
                (None, None) => Ok(plain(keys.formation())),
            }
        }
        "/formation/set" => {
            let selector = match fields.remove("robot") {
                Some(robot) => keys.robot_formation(robot_id(service, &robot)?),
                None => keys.formation(),
            };
            if fields.is_empty() {
                return Err(format!(
                    "{service}: nothing to set: give {{\"shape\", \"spacing\"}}, {{\"followers\": [...]}}, or \
                     {{\"robot\", and any of \"d\", \"beta\", \"beta_deg\", \"leader\", \"kx\", \"ky\", \"ktheta\"}}"
                ));
            }
            Ok(FleetQuery { selector, payload: Some(Value::Object(fields).to_string()) })
        }
        "/fleet/status" | "/fleet/stop" | "/fleet/resume" => {
            only(service, &fields, &[])?;
            let what = service.rsplit('/').next().unwrap_or_default();
            Ok(plain(format!("{}/control/{what}", keys.root())))
        }
        other => Err(format!("unknown service `{other}`; the services are {}", SERVICES.join(", "))),
    }
}

/// The request as a JSON object (an empty request is `{}`).
fn object(service: &str, request: &[u8]) -> Result<Map<String, Value>, String> {
    let text = std::str::from_utf8(request).map_err(|_| format!("{service}: the request is not UTF-8"))?;
    if text.trim().is_empty() {
        return Ok(Map::new());
    }
    match serde_json::from_str::<Value>(text) {
        Ok(Value::Object(fields)) => Ok(fields),
        Ok(other) => Err(format!("{service}: the request must be a JSON object, got {}", kind_of(&other))),
        Err(e) => Err(format!("{service}: the request is not JSON: {e}")),
    }
}

fn kind_of(value: &Value) -> &'static str {
    match value {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// Refuses fields other than `known`.
fn only(service: &str, fields: &Map<String, Value>, known: &[&str]) -> Result<(), String> {
    match fields.keys().find(|k| !known.contains(&k.as_str())) {
        None => Ok(()),
        Some(unknown) if known.is_empty() => {
            Err(format!("{service}: takes no fields (send {{}}), got `{}`", shown(unknown)))
        }
        Some(unknown) => Err(format!(
            "{service}: unknown field `{}`; the fields are {}",
            shown(unknown),
            known.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", ")
        )),
    }
}

fn robot_id<'v>(service: &str, value: &'v Value) -> Result<&'v str, String> {
    match value.as_str() {
        Some(id) if flotilla_core::formation::is_valid_robot_id(id) => Ok(id),
        Some(id) => Err(format!(
            "{service}: `robot` `{}` is no robot id: use 1-64 characters from [A-Za-z0-9_-]",
            shown(id)
        )),
        None => Err(format!("{service}: `robot` must be a string, got {}", kind_of(value))),
    }
}

/// A name from the request as shown in a message: at most 64 characters.
fn shown(text: &str) -> String {
    let mut chars = text.chars();
    let head: String = chars.by_ref().take(64).collect();
    if chars.next().is_some() { format!("{head}…") } else { head }
}

/// Sends `query` and returns the fleet's reply text, or its refusal (or why nothing
/// answered) as the error.
pub async fn forward(session: &zenoh::Session, query: &FleetQuery) -> Result<String, String> {
    let mut get = session.get(query.selector.as_str()).timeout(ANSWER_WITHIN);
    if let Some(payload) = &query.payload {
        get = get.payload(payload.clone()).encoding(zenoh::bytes::Encoding::APPLICATION_JSON);
    }
    let replies = get.await.map_err(|e| format!("cannot ask {}: {e}", query.selector))?;
    let text = |b: &zenoh::bytes::ZBytes| b.try_to_string().map(|s| s.into_owned()).unwrap_or_default();
    match replies.recv_async().await {
        Ok(reply) => match reply.result() {
            Ok(sample) => Ok(text(sample.payload())),
            Err(refusal) => Err(text(refusal.payload())),
        },
        Err(_) => Err(format!(
            "nothing answered {} within {} s: is the fleet's plant running, and may this live view ask it?",
            query.selector,
            ANSWER_WITHIN.as_secs()
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys() -> FleetKeys {
        FleetKeys::new("demo").unwrap()
    }

    fn query(service: &str, request: &str) -> Result<FleetQuery, String> {
        query_for(&keys(), service, request.as_bytes())
    }

    #[test]
    fn reads_go_to_the_formation_keys() {
        assert_eq!(query("/formation/get", "").unwrap().selector, "flotilla/demo/formation");
        assert_eq!(query("/formation/get", "{}").unwrap().selector, "flotilla/demo/formation");
        assert_eq!(
            query("/formation/get", r#"{"robot":"f1"}"#).unwrap().selector,
            "flotilla/demo/robot/f1/formation"
        );
        assert_eq!(
            query("/formation/get", r#"{"epoch":3}"#).unwrap().selector,
            "flotilla/demo/formation?epoch=3"
        );
    }

    #[test]
    fn a_change_is_the_queryable_s_json_payload() {
        let shape = query("/formation/set", r#"{"shape":"line","spacing":0.3}"#).unwrap();
        assert_eq!(shape.selector, "flotilla/demo/formation");
        assert_eq!(shape.payload.as_deref(), Some(r#"{"shape":"line","spacing":0.3}"#));
        let one = query("/formation/set", r#"{"robot":"f2","d":0.25,"beta_deg":30}"#).unwrap();
        assert_eq!(one.selector, "flotilla/demo/robot/f2/formation");
        assert_eq!(one.payload.as_deref(), Some(r#"{"beta_deg":30,"d":0.25}"#));
    }

    #[test]
    fn control_goes_to_the_control_keys() {
        assert_eq!(query("/fleet/stop", "{}").unwrap().selector, "flotilla/demo/control/stop");
        assert_eq!(query("/fleet/resume", "").unwrap().selector, "flotilla/demo/control/resume");
        assert_eq!(query("/fleet/status", " ").unwrap().selector, "flotilla/demo/control/status");
    }

    #[test]
    fn bad_requests_say_what_is_wrong() {
        let error = |service: &str, request: &str| query(service, request).unwrap_err();
        assert!(error("/formation/get", "[1]").contains("must be a JSON object, got an array"));
        assert!(error("/formation/get", "{").contains("not JSON"));
        assert!(error("/formation/get", r#"{"robots":"f1"}"#).contains("unknown field `robots`"));
        assert!(error("/formation/get", r#"{"robot":"f1","epoch":1}"#).contains("not both"));
        assert!(error("/formation/get", r#"{"epoch":-1}"#).contains("whole number"));
        assert!(error("/formation/get", r#"{"robot":"a/b"}"#).contains("no robot id"));
        assert!(error("/formation/get", r#"{"robot":7}"#).contains("must be a string, got a number"));
        assert!(error("/formation/set", "{}").contains("nothing to set"));
        assert!(error("/formation/set", r#"{"robot":"f1"}"#).contains("nothing to set"));
        assert!(error("/fleet/stop", r#"{"now":true}"#).contains("takes no fields"));
        assert!(error("/fleet/teleop", "{}").contains("unknown service"));
        let huge = format!(r#"{{"shape":"{}"}}"#, "x".repeat(PAYLOAD_MAX));
        assert!(error("/formation/set", &huge).contains("at most"));
        assert!(query_for(&keys(), "/formation/get", &[0xff, 0xfe]).unwrap_err().contains("not UTF-8"));
        let long = format!(r#"{{"{}":1}}"#, "k".repeat(500));
        assert!(error("/formation/get", &long).len() < 200);
    }
}
