//! Descriptor sets for schema records.
//!
//! An MCAP protobuf channel (and Foxglove, and the Python decoder) needs the schema name
//! `flotilla.v1.RobotState` and, as schema data, a binary `FileDescriptorSet` holding the
//! message's file and every file it imports, `google/protobuf/duration.proto` included.
//! [`FILE_DESCRIPTOR_SET`] is the whole package; [`descriptor_set_for`] gives the smallest
//! self-contained set for one message, so each MCAP schema record carries only what it uses.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::OnceLock;

use prost::Message;
use prost_types::{DescriptorProto, FileDescriptorProto, FileDescriptorSet};

/// Every `flotilla.v1` file and every file they import, as an encoded
/// `google.protobuf.FileDescriptorSet` (source info stripped), dependencies before the
/// files that import them.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/flotilla_descriptor_set.bin"));

/// The encoded `FileDescriptorSet` holding the file that defines `full_name` (e.g.
/// `flotilla.v1.RobotState`, no leading dot) and all its transitive imports, in dependency
/// order. `None` for a name no file in [`FILE_DESCRIPTOR_SET`] defines.
#[must_use]
pub fn descriptor_set_for(full_name: &str) -> Option<&'static [u8]> {
    static SETS: OnceLock<BTreeMap<String, Vec<u8>>> = OnceLock::new();
    SETS.get_or_init(build_sets).get(full_name).map(Vec::as_slice)
}

/// One minimal set per message name, built once from the embedded set.
fn build_sets() -> BTreeMap<String, Vec<u8>> {
    // The embedded bytes come from our own build script; if they ever failed to decode the
    // lookups would all return `None`, which the tests catch.
    let Ok(all) = FileDescriptorSet::decode(FILE_DESCRIPTOR_SET) else {
        return BTreeMap::new();
    };
    let files: BTreeMap<&str, &FileDescriptorProto> = all.file.iter().map(|f| (f.name(), f)).collect();
    let mut sets = BTreeMap::new();
    for file in &all.file {
        let mut ordered = Vec::new();
        let mut seen = BTreeSet::new();
        push_with_imports(file, &files, &mut seen, &mut ordered);
        let bytes = FileDescriptorSet { file: ordered.into_iter().cloned().collect() }.encode_to_vec();
        let mut names = Vec::new();
        for message in &file.message_type {
            collect_names(file.package(), message, &mut names);
        }
        for name in names {
            sets.insert(name, bytes.clone());
        }
    }
    sets
}

/// Appends `file` after its imports (depth first), each file once.
fn push_with_imports<'a>(
    file: &'a FileDescriptorProto,
    files: &BTreeMap<&str, &'a FileDescriptorProto>,
    seen: &mut BTreeSet<&'a str>,
    ordered: &mut Vec<&'a FileDescriptorProto>,
) {
    if !seen.insert(file.name()) {
        return;
    }
    for dependency in &file.dependency {
        if let Some(imported) = files.get(dependency.as_str()) {
            push_with_imports(imported, files, seen, ordered);
        }
    }
    ordered.push(file);
}

/// The full names of `message` and of the messages nested in it.
fn collect_names(scope: &str, message: &DescriptorProto, names: &mut Vec<String>) {
    let name =
        if scope.is_empty() { message.name().to_owned() } else { format!("{scope}.{}", message.name()) };
    for nested in &message.nested_type {
        collect_names(&name, nested, names);
    }
    names.push(name);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{MESSAGE_NAMES, WireMessage};
    use crate::v1;

    fn decode_set(bytes: &[u8]) -> FileDescriptorSet {
        FileDescriptorSet::decode(bytes).unwrap()
    }

    fn file_names(set: &FileDescriptorSet) -> Vec<&str> {
        set.file.iter().map(|f| f.name()).collect()
    }

    /// Every import of every file is in the set, before the file that imports it.
    fn assert_self_contained(set: &FileDescriptorSet) {
        let names = file_names(set);
        for (i, file) in set.file.iter().enumerate() {
            for dependency in &file.dependency {
                let at = names.iter().position(|n| n == dependency);
                assert!(at.is_some_and(|at| at < i), "{} needs {dependency}: {names:?}", file.name());
            }
        }
    }

    #[test]
    fn full_set_has_every_file_and_message() {
        let set = decode_set(FILE_DESCRIPTOR_SET);
        let names = file_names(&set);
        for file in [
            "google/protobuf/duration.proto",
            "flotilla/v1/geometry.proto",
            "flotilla/v1/clock.proto",
            "flotilla/v1/control.proto",
            "flotilla/v1/robot.proto",
            "flotilla/v1/tracking.proto",
            "flotilla/v1/formation.proto",
            "flotilla/v1/scenario.proto",
        ] {
            assert!(names.contains(&file), "{file} not in {names:?}");
        }
        assert_self_contained(&set);
        let mut messages: Vec<String> = set
            .file
            .iter()
            .filter(|f| f.package() == "flotilla.v1")
            .flat_map(|f| f.message_type.iter().map(|m| format!("flotilla.v1.{}", m.name())))
            .collect();
        messages.sort();
        assert_eq!(messages, MESSAGE_NAMES);
        assert!(set.file.iter().all(|f| f.source_code_info.is_none()));
    }

    #[test]
    fn per_message_sets_are_minimal_and_self_contained() {
        for &name in MESSAGE_NAMES {
            let set = decode_set(descriptor_set_for(name).unwrap());
            assert_self_contained(&set);
            let short = name.trim_start_matches("flotilla.v1.");
            let defining = set.file.last().unwrap();
            assert!(defining.message_type.iter().any(|m| m.name() == short), "{name}");
        }
        let robot = decode_set(v1::RobotState::descriptor_set());
        assert_eq!(
            file_names(&robot),
            ["flotilla/v1/geometry.proto", "google/protobuf/duration.proto", "flotilla/v1/robot.proto"]
        );
        let measurement = decode_set(v1::Measurement::descriptor_set());
        assert_eq!(file_names(&measurement), file_names(&robot));
        let clock = decode_set(v1::Clock::descriptor_set());
        assert_eq!(file_names(&clock), ["google/protobuf/duration.proto", "flotilla/v1/clock.proto"]);
        let pose = decode_set(v1::Pose2D::descriptor_set());
        assert_eq!(file_names(&pose), ["flotilla/v1/geometry.proto"]);
        assert!(descriptor_set_for("flotilla.v1.Nope").is_none());
        assert!(descriptor_set_for("google.protobuf.Duration").is_some());
    }

    #[test]
    fn a_schema_alone_decodes_a_message_dynamically() {
        // What a schema-driven reader (Foxglove, Python mcap-protobuf) does with one record.
        use prost_reflect::{DescriptorPool, DynamicMessage, ReflectMessage};
        let pool = DescriptorPool::decode(v1::RobotState::descriptor_set()).unwrap();
        let descriptor = pool.get_message_by_name(v1::RobotState::FULL_NAME).unwrap();
        let message = v1::RobotState {
            robot_id: "f1".into(),
            tick: 3,
            sequence: 4,
            sim_time: Some(prost_types::Duration { seconds: 0, nanos: 30_000_000 }),
            pose: Some(v1::Pose2D { x: 1.5, y: -2.0, theta: 0.25 }),
            applied: Some(v1::Velocity2D { v: 0.3, omega: 0.01 }),
        };
        let dynamic = DynamicMessage::decode(descriptor, message.encode_to_vec().as_slice()).unwrap();
        assert_eq!(dynamic.get_field_by_name("tick").unwrap().as_u64(), Some(3));
        let pose = dynamic.get_field_by_name("pose").unwrap();
        let x = pose.as_message().unwrap().get_field_by_name("x").unwrap().as_f64();
        assert_eq!(x, Some(1.5));
        let time = dynamic.get_field_by_name("sim_time").unwrap();
        assert_eq!(time.as_message().unwrap().descriptor().full_name(), "google.protobuf.Duration");

        // The oneof of a measurement survives the trip through its own schema.
        let pool = DescriptorPool::decode(v1::Measurement::descriptor_set()).unwrap();
        let descriptor = pool.get_message_by_name(v1::Measurement::FULL_NAME).unwrap();
        assert_eq!(descriptor.oneofs().map(|o| o.name().to_owned()).collect::<Vec<_>>(), ["reading"]);
        let message = v1::Measurement {
            robot_id: "f1".into(),
            tick: 3,
            sequence: 4,
            sim_time: Some(prost_types::Duration { seconds: 0, nanos: 30_000_000 }),
            reading: Some(v1::measurement::Reading::RangeBearing(v1::RangeBearing {
                range: 0.2,
                bearing: -0.1,
                leader: Some(v1::Pose2D { x: 1.0, y: 0.0, theta: 0.0 }),
            })),
        };
        let dynamic = DynamicMessage::decode(descriptor, message.encode_to_vec().as_slice()).unwrap();
        assert!(!dynamic.has_field_by_name("pose"));
        let reading = dynamic.get_field_by_name("range_bearing").unwrap();
        let range = reading.as_message().unwrap().get_field_by_name("range").unwrap().as_f64();
        assert_eq!(range, Some(0.2));
    }
}
