//! The recorder end to end: a synthetic 200-tick, 4-robot run written to MCAP and read back
//! with the `mcap` crate (counts, schemas decoded dynamically from their bytes alone, log
//! times, metadata, attachments, channel metadata), sequence gaps, late samples, rotation.

// Helpers outside #[test] functions unwrap too: a failure there is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[allow(dead_code)]
mod common;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use common::*;
use flotilla_proto::{WireMessage, v1};
use flotilla_record::{
    FILE_METADATA, GAPS_METADATA, LIBRARY, RUN_METADATA, RecordError, Recorder, RecorderOptions, Sample,
    TOML_MEDIA_TYPE,
};
use prost::Message as _;
use prost_reflect::{DescriptorPool, DynamicMessage, ReflectMessage};

const TICKS: u64 = 200;

#[test]
fn a_run_reads_back_whole() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let summary = write_run(options(&path), TICKS, &Faults::default());
    let expected = expected_counts(TICKS);
    assert_eq!(summary.messages, expected);
    assert_eq!(summary.files, std::slice::from_ref(&path));
    assert!(summary.gaps.values().all(|&g| g == 0), "{:?}", summary.gaps);
    // Every sequenced topic is accounted for, derived ones are not.
    assert!(summary.gaps.contains_key("/robot/f1/measurement") && summary.gaps.contains_key("/clock"));
    assert!(!summary.gaps.contains_key("/tf") && !summary.gaps.contains_key("/robot/f1/pose"));

    let bytes = std::fs::read(&path).unwrap();
    let messages = read_messages(&bytes);
    assert_eq!(counts(&messages), expected);

    // Log times: never decreasing, equal to publish times, run start + simulated time.
    assert!(messages.windows(2).all(|w| w[0].log_time <= w[1].log_time));
    assert!(messages.iter().all(|m| m.log_time == m.publish_time));
    for m in messages.iter().filter(|m| m.topic == "/robot/f2/state") {
        let state = v1::RobotState::decode(m.data.as_slice()).unwrap();
        assert_eq!(m.log_time, RUN_START_NS + state.tick * DT_NS);
        assert_eq!(u64::from(m.sequence), state.sequence);
    }
    assert_eq!(messages.first().unwrap().log_time, RUN_START_NS);
    assert_eq!(messages.last().unwrap().log_time, RUN_START_NS + (TICKS - 1) * DT_NS);

    // The summary section: statistics and one channel per topic, robot_id in the metadata.
    let mcap_summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let stats = mcap_summary.stats.as_ref().unwrap();
    assert_eq!(stats.message_count, expected.values().sum::<u64>());
    assert_eq!(stats.attachment_count, 1);
    assert!(stats.chunk_count >= 2, "closed on the 1 s flush interval: {}", stats.chunk_count);
    assert_eq!(mcap_summary.channels.len(), expected.len());
    for channel in mcap_summary.channels.values() {
        assert_eq!(channel.message_encoding, "protobuf");
        let robot = channel.topic.strip_prefix("/robot/").map(|rest| rest.split('/').next().unwrap());
        assert_eq!(channel.metadata.get("robot_id").map(String::as_str), robot, "{}", channel.topic);
        let schema = channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "protobuf");
        let want = match channel.topic.rsplit('/').next().unwrap() {
            "state" => v1::RobotState::FULL_NAME,
            "cmd" => v1::VelocityCommand::FULL_NAME,
            "error" => v1::TrackingErrorSample::FULL_NAME,
            "estimate" => v1::Estimate::FULL_NAME,
            "measurement" => v1::Measurement::FULL_NAME,
            "clock" => v1::Clock::FULL_NAME,
            "tf" => "foxglove.FrameTransforms",
            "pose" => "foxglove.PoseInFrame",
            "scene" => "foxglove.SceneUpdate",
            other => panic!("unexpected topic {other}"),
        };
        assert_eq!(schema.name, want);
    }

    // Every message decodes from its channel's schema bytes alone (what Foxglove does).
    let mut pools = BTreeMap::new();
    let mut decoded = BTreeMap::<String, DynamicMessage>::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap();
        let pool = pools
            .entry(schema.id)
            .or_insert_with(|| DescriptorPool::decode(schema.data.as_ref()).expect("self-contained set"));
        let descriptor = pool.get_message_by_name(&schema.name).unwrap();
        let message = DynamicMessage::decode(descriptor, m.data.as_ref()).unwrap();
        decoded.insert(m.channel.topic.clone(), message);
    }
    let last_state = &decoded["/robot/f1/state"];
    assert_eq!(last_state.get_field_by_name("tick").unwrap().as_u64(), Some(TICKS - 1));
    let sim = last_state.get_field_by_name("sim_time").unwrap();
    assert_eq!(sim.as_message().unwrap().descriptor().full_name(), "google.protobuf.Duration");
    let tf = &decoded["/tf"];
    let transforms = tf.get_field_by_name("transforms").unwrap();
    let first = &transforms.as_list().unwrap()[0];
    let first = first.as_message().unwrap();
    assert_eq!(first.get_field_by_name("parent_frame_id").unwrap().as_str(), Some("world"));
    assert_eq!(first.get_field_by_name("child_frame_id").unwrap().as_str(), Some("f3"));
    let stamp = first.get_field_by_name("timestamp").unwrap();
    let stamp = stamp.as_message().unwrap();
    let last_ns = RUN_START_NS + (TICKS - 1) * DT_NS;
    // Foxglove's timestamps are google.protobuf.Timestamp on the wire.
    assert_eq!(stamp.descriptor().full_name(), "google.protobuf.Timestamp");
    assert_eq!(stamp.get_field_by_name("seconds").unwrap().as_i64(), Some((last_ns / 1_000_000_000) as i64));
    assert_eq!(stamp.get_field_by_name("nanos").unwrap().as_i32(), Some((last_ns % 1_000_000_000) as i32));
    let scene = &decoded["/scene"];
    let entities = scene.get_field_by_name("entities").unwrap();
    let ids: Vec<String> = entities
        .as_list()
        .unwrap()
        .iter()
        .map(|e| e.as_message().unwrap().get_field_by_name("id").unwrap().as_str().unwrap().to_owned())
        .collect();
    for want in ["body/leader", "body/f1", "trail/f3", "waypoint/f2"] {
        assert!(ids.iter().any(|id| id == want), "{want} not in {ids:?}");
    }
    assert!(!ids.iter().any(|id| id == "waypoint/leader"), "{ids:?}");

    // Metadata and attachment.
    let metadata = metadata_records(&bytes);
    assert_eq!(metadata[RUN_METADATA], common::metadata().run);
    assert_eq!(metadata[FILE_METADATA]["index"], "0");
    assert_eq!(metadata[FILE_METADATA]["run_start_ns"], RUN_START_NS.to_string());
    assert_eq!(metadata[GAPS_METADATA]["/robot/f1/cmd"], "0");
    assert_eq!(metadata[GAPS_METADATA].len(), summary.gaps.len());
    assert_eq!(
        attachments(&bytes),
        [("synthetic.toml".to_owned(), TOML_MEDIA_TYPE.to_owned(), SCENARIO_TOML.as_bytes().to_vec())]
    );
    assert_eq!(header(&bytes), (String::new(), LIBRARY.to_owned()));
}

#[test]
fn stats_follow_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let mut recorder = Recorder::create(options(&dir.path().join("live.mcap")), metadata()).unwrap();
    record_ticks(&mut recorder, 0..5, 100, &Faults::default(), Instant::now());
    assert_eq!(recorder.stats().messages["/robot/leader/state"], 5);
    assert_eq!(recorder.stats().messages["/tf"], 20);
    assert_eq!(recorder.stats().files.len(), 1);
    assert_eq!(recorder.current_path(), Some(dir.path().join("live.mcap").as_path()));
    recorder.finish().unwrap();
}

#[test]
fn a_skipped_sequence_number_is_one_gap() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("gaps.mcap");
    let faults =
        Faults { drop: vec![("/robot/f1/cmd".into(), 50), ("/clock".into(), 7), ("/clock".into(), 8)] };
    let summary = write_run(options(&path), TICKS, &faults);
    assert_eq!(summary.gaps["/robot/f1/cmd"], 1);
    assert_eq!(summary.gaps["/clock"], 2);
    assert_eq!(summary.gaps.values().sum::<u64>(), 3, "{:?}", summary.gaps);
    assert_eq!(summary.messages["/robot/f1/cmd"], TICKS - 1);

    let bytes = std::fs::read(&path).unwrap();
    let gaps = &metadata_records(&bytes)[GAPS_METADATA];
    assert_eq!(gaps["/robot/f1/cmd"], "1");
    assert_eq!(gaps["/clock"], "2");
    assert_eq!(gaps["/robot/f2/cmd"], "0");
}

#[test]
fn late_samples_are_clamped_and_restarts_are_not_gaps() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("late.mcap");
    let mut recorder = Recorder::create(options(&path), metadata()).unwrap();
    let now = Instant::now();
    let state = |tick: u64, sequence: u64| v1::RobotState {
        robot_id: "f1".into(),
        tick,
        sequence,
        sim_time: sim_time(tick),
        pose: Some(v1::Pose2D::default()),
        applied: None,
    };
    recorder.record(Sample::State(&state(5, 0)), now).unwrap();
    recorder.record(Sample::State(&state(3, 1)), now).unwrap(); // arrives late
    recorder.record(Sample::State(&state(6, 0)), now).unwrap(); // publisher restarted
    recorder.record(Sample::State(&state(7, 1)), now).unwrap();
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.gaps["/robot/f1/state"], 0);
    assert_eq!(summary.restarts["/robot/f1/state"], 1);

    let bytes = std::fs::read(&path).unwrap();
    let times: Vec<u64> =
        read_messages(&bytes).iter().filter(|m| m.topic == "/robot/f1/state").map(|m| m.log_time).collect();
    let at = |tick: u64| RUN_START_NS + tick * DT_NS;
    assert_eq!(times, [at(5), at(5), at(6), at(7)]);
}

#[test]
fn invalid_samples_are_refused_and_the_file_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("invalid.mcap");
    let mut recorder = Recorder::create(options(&path), metadata()).unwrap();
    let now = Instant::now();
    let no_time = v1::RobotState { robot_id: "f1".into(), ..v1::RobotState::default() };
    let err = recorder.record(Sample::State(&no_time), now).unwrap_err();
    assert!(err.is_sample_error());
    assert!(err.to_string().contains("/robot/f1/state") && err.to_string().contains("sim_time"), "{err}");
    let bad_id = v1::VelocityCommand { robot_id: "a/b".into(), sim_time: sim_time(1), ..Default::default() };
    let err = recorder.record(Sample::Command(&bad_id), now).unwrap_err();
    assert!(matches!(err, RecordError::InvalidSample { .. }), "{err}");
    assert!(err.to_string().contains("a/b"), "{err}");
    let negative =
        v1::Clock { sim_time: Some(prost_types::Duration { seconds: -1, nanos: 0 }), ..v1::Clock::default() };
    assert!(recorder.record(Sample::Clock(&negative), now).unwrap_err().is_sample_error());
    let good = v1::Clock { sim_time: sim_time(1), ..v1::Clock::default() };
    recorder.record(Sample::Clock(&good), now).unwrap();
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.messages.get("/robot/f1/state"), None);
    assert_eq!(summary.messages["/clock"], 1);
    assert_eq!(read_messages(&std::fs::read(&path).unwrap()).len(), 2); // the clock and its scene
}

#[test]
fn existing_files_and_bad_options_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("taken.mcap");
    std::fs::write(&path, b"precious").unwrap();
    let err = Recorder::create(options(&path), metadata()).unwrap_err();
    assert!(matches!(err, RecordError::OutputExists(_)), "{err}");
    assert!(err.to_string().contains("taken.mcap"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");
    let overwrite = RecorderOptions { overwrite: true, ..options(&path) };
    Recorder::create(overwrite, metadata()).unwrap().finish().unwrap();
    assert!(mcap::Summary::read(&std::fs::read(&path).unwrap()).unwrap().is_some());

    let zero_chunk = RecorderOptions { chunk_size: 0, ..options(&dir.path().join("a.mcap")) };
    let err = Recorder::create(zero_chunk, metadata()).unwrap_err();
    assert!(err.to_string().contains("chunk_size"), "{err}");
    let zero_rotation =
        RecorderOptions { rotate_duration: Some(Duration::ZERO), ..options(&dir.path().join("b.mcap")) };
    assert!(Recorder::create(zero_rotation, metadata()).unwrap_err().to_string().contains("rotate_duration"));
    let missing_dir = options(&dir.path().join("no/such/dir/c.mcap"));
    let err = Recorder::create(missing_dir, metadata()).unwrap_err();
    assert!(
        matches!(err, RecordError::Io { action: "create", .. }) && err.to_string().contains("c.mcap"),
        "{err}"
    );
}

/// Each rotated file is a complete MCAP with its own header, metadata and attachment, and
/// together they hold the whole run.
fn check_rotated(files: &[std::path::PathBuf], ticks: u64) {
    let mut total = BTreeMap::<String, u64>::new();
    let mut last_time = 0;
    for (index, file) in files.iter().enumerate() {
        let bytes = std::fs::read(file).unwrap();
        let messages = read_messages(&bytes);
        assert!(!messages.is_empty(), "{}", file.display());
        assert!(messages.first().unwrap().log_time >= last_time);
        last_time = messages.last().unwrap().log_time;
        for (topic, n) in counts(&messages) {
            *total.entry(topic).or_default() += n;
        }
        let metadata = metadata_records(&bytes);
        assert_eq!(metadata[RUN_METADATA], common::metadata().run, "{}", file.display());
        assert_eq!(metadata[FILE_METADATA]["index"], index.to_string());
        assert!(metadata.contains_key(GAPS_METADATA));
        assert_eq!(attachments(&bytes).len(), 1, "{}", file.display());
    }
    assert_eq!(total, expected_counts(ticks));
}

#[test]
fn rotation_by_log_time_makes_several_complete_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rot.mcap");
    let opts = RecorderOptions { rotate_duration: Some(Duration::from_millis(500)), ..options(&path) };
    let summary = write_run(opts, TICKS, &Faults::default());
    let names: Vec<String> =
        summary.files.iter().map(|f| f.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(names, ["rot.mcap", "rot-0001.mcap", "rot-0002.mcap", "rot-0003.mcap"]);
    check_rotated(&summary.files, TICKS);
    // 50 ticks (0.5 s) per file.
    let bytes = std::fs::read(&summary.files[1]).unwrap();
    let states = read_messages(&bytes).into_iter().filter(|m| m.topic == "/robot/f1/state").count();
    assert_eq!(states, 50);
    assert_eq!(summary.messages, expected_counts(TICKS));
}

#[test]
fn rotation_by_size_makes_several_complete_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("size.mcap");
    let opts = RecorderOptions { rotate_bytes: Some(40 * 1024), chunk_size: 16 * 1024, ..options(&path) };
    let summary = write_run(opts, TICKS, &Faults::default());
    assert!(summary.files.len() >= 3, "{:?}", summary.files);
    check_rotated(&summary.files, TICKS);
    // A gap across a file boundary is counted once, in the file that sees it.
    let dir = tempfile::tempdir().unwrap();
    let opts = RecorderOptions {
        rotate_duration: Some(Duration::from_millis(500)),
        ..options(&dir.path().join("g.mcap"))
    };
    let summary = write_run(opts, TICKS, &Faults { drop: vec![("/robot/f3/error".into(), 50)] });
    assert_eq!(summary.gaps["/robot/f3/error"], 1);
    let per_file: Vec<String> = summary
        .files
        .iter()
        .map(|f| metadata_records(&std::fs::read(f).unwrap())[GAPS_METADATA]["/robot/f3/error"].clone())
        .collect();
    assert_eq!(per_file, ["0", "1", "0", "0"]);
}

#[test]
fn chunks_close_on_the_flush_interval() {
    let dir = tempfile::tempdir().unwrap();
    let chunks = |interval: Duration, name: &str| {
        let path = dir.path().join(name);
        write_run(RecorderOptions { flush_interval: interval, ..options(&path) }, TICKS, &Faults::default());
        let bytes = std::fs::read(&path).unwrap();
        mcap::Summary::read(&bytes).unwrap().unwrap().chunk_indexes.len()
    };
    // 200 ticks of 10 ms of wall time: 2 s.
    let every_second = chunks(Duration::from_secs(1), "1s.mcap");
    let every_100ms = chunks(Duration::from_millis(100), "100ms.mcap");
    let never = chunks(Duration::from_secs(3600), "never.mcap");
    assert_eq!(never, 1);
    assert!((2..=3).contains(&every_second), "{every_second}");
    assert!((19..=21).contains(&every_100ms), "{every_100ms}");
}

#[test]
fn a_separation_lands_on_its_fleet_channel_with_its_schema_and_its_gaps_counted() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("separation.mcap");
    let mut recorder = Recorder::create(options(&path), metadata()).unwrap();
    let now = Instant::now();
    let separation = |tick: u64| v1::Separation {
        tick,
        sequence: tick,
        sim_time: sim_time(tick),
        min_distance: 0.2 - 0.01 * tick as f64,
        robot_a: "f1".into(),
        robot_b: "f2".into(),
        pairs_below: u32::from(tick >= 12),
        radius: 0.05,
        close_pairs: if tick >= 12 {
            vec![v1::ClosePair {
                robot_a: "f1".into(),
                robot_b: "f2".into(),
                distance: 0.2 - 0.01 * tick as f64,
            }]
        } else {
            vec![]
        },
    };
    // Sequence 5 is lost on the way.
    for tick in (0..15).filter(|&k| k != 5) {
        recorder.record(Sample::Separation(&separation(tick)), now).unwrap();
    }
    let no_time = v1::Separation { sim_time: None, ..separation(15) };
    assert!(recorder.record(Sample::Separation(&no_time), now).unwrap_err().is_sample_error());
    let summary = recorder.finish().unwrap();
    assert_eq!(summary.messages, BTreeMap::from([("/fleet/separation".to_owned(), 14)]), "nothing derived");
    assert_eq!(summary.gaps["/fleet/separation"], 1);

    let bytes = std::fs::read(&path).unwrap();
    let mcap_summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let channel = mcap_summary.channels.values().find(|c| c.topic == "/fleet/separation").unwrap();
    assert_eq!(mcap_summary.channels.len(), 1);
    assert_eq!(channel.message_encoding, "protobuf");
    assert!(channel.metadata.is_empty(), "a fleet channel has no robot_id");
    let schema = channel.schema.as_ref().unwrap();
    assert_eq!((schema.name.as_str(), schema.encoding.as_str()), (v1::Separation::FULL_NAME, "protobuf"));
    assert_eq!(metadata_records(&bytes)[GAPS_METADATA]["/fleet/separation"], "1");

    // Decoded from the schema's bytes alone, as Foxglove plots `/fleet/separation.min_distance`.
    let pool = DescriptorPool::decode(schema.data.as_ref()).unwrap();
    let descriptor = pool.get_message_by_name(&schema.name).unwrap();
    let messages = read_messages(&bytes);
    let last = DynamicMessage::decode(descriptor, messages.last().unwrap().data.as_slice()).unwrap();
    assert_eq!(last.get_field_by_name("min_distance").unwrap().as_f64(), Some(0.2 - 0.01 * 14.0));
    assert_eq!(last.get_field_by_name("pairs_below").unwrap().as_u32(), Some(1));
    let times: Vec<u64> = messages.iter().map(|m| m.log_time).collect();
    assert_eq!(times[..5], [0, 1, 2, 3, 4].map(|k| RUN_START_NS + k * DT_NS));
    assert_eq!(messages[5].sequence, 6);
}
