//! `recover` on files that lie: a chunk declaring a 1 TiB uncompressed size, records whose
//! lengths are huge, names beyond the limits, garbage and truncation; then a bounded,
//! seeded fuzz run of mutations of a real recording. Nothing the file declares may size an
//! allocation ([`flotilla_record::limits`]); every failure is an error naming the file.

// Helpers outside #[test] functions unwrap too: a failure there is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[allow(dead_code)]
mod common;

use std::path::Path;

use common::*;
use flotilla_record::limits::{MAX_CHUNK_UNCOMPRESSED_BYTES, MAX_NAME_BYTES};
use flotilla_record::{RecordError, RecoverReport, recover};
use flotilla_testkit::{FuzzRng, mutate};

/// One MCAP record: opcode, little-endian length, body.
fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
    let mut out = vec![opcode];
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
    out
}

fn string(s: &str) -> Vec<u8> {
    let mut out = (s.len() as u32).to_le_bytes().to_vec();
    out.extend_from_slice(s.as_bytes());
    out
}

/// Magic and a Header record.
fn start() -> Vec<u8> {
    let mut out = mcap::MAGIC.to_vec();
    out.extend(record(0x01, &[string("flotilla"), string("hand-written")].concat()));
    out
}

/// A Chunk record body with the given declared uncompressed size.
fn chunk(uncompressed_size: u64, compression: &str, data: &[u8]) -> Vec<u8> {
    let mut body = Vec::new();
    body.extend_from_slice(&0u64.to_le_bytes()); // message start time
    body.extend_from_slice(&0u64.to_le_bytes()); // message end time
    body.extend_from_slice(&uncompressed_size.to_le_bytes());
    body.extend_from_slice(&0u32.to_le_bytes()); // CRC: not checked
    body.extend(string(compression));
    body.extend_from_slice(&(data.len() as u64).to_le_bytes());
    body.extend_from_slice(data);
    record(0x06, &body)
}

/// A Schema record (id 1, protobuf) and a Channel record (id 1) on `topic`, and a message.
fn schema_channel_message(topic: &str) -> Vec<u8> {
    let schema = [&1u16.to_le_bytes()[..], &string("s"), &string("protobuf"), &0u32.to_le_bytes()].concat();
    let channel = [
        &1u16.to_le_bytes()[..],
        &1u16.to_le_bytes(),
        &string(topic),
        &string("protobuf"),
        &0u32.to_le_bytes(),
    ]
    .concat();
    let message =
        [&1u16.to_le_bytes()[..], &7u32.to_le_bytes(), &5u64.to_le_bytes(), &5u64.to_le_bytes(), b"hi"]
            .concat();
    [record(0x03, &schema), record(0x04, &channel), record(0x05, &message)].concat()
}

fn data_end() -> Vec<u8> {
    record(0x0F, &0u32.to_le_bytes())
}

fn recover_file(
    dir: &Path,
    name: &str,
    bytes: &[u8],
) -> (Result<RecoverReport, RecordError>, std::path::PathBuf) {
    let input = dir.join(name);
    std::fs::write(&input, bytes).unwrap();
    let output = dir.join(format!("{name}.recovered"));
    (recover(&input, &output), output)
}

fn has(report: &RecoverReport, text: &str) -> bool {
    report.warnings.iter().any(|w| w.contains(text))
}

#[test]
fn a_chunk_declaring_a_tebibyte_is_dropped_unread() {
    let dir = tempfile::tempdir().unwrap();
    let inner = schema_channel_message("/robot/f1/state");
    for compression in ["", "zstd", "lz4"] {
        let data = match compression {
            "zstd" => zstd::encode_all(&inner[..], 3).unwrap(),
            "lz4" => {
                let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
                std::io::Write::write_all(&mut e, &inner).unwrap();
                e.finish().0
            }
            _ => inner.clone(),
        };
        let bytes = [start(), chunk(1 << 40, compression, &data), data_end()].concat();
        let name = format!("tebibyte-{}.mcap", if compression.is_empty() { "none" } else { compression });
        let (report, output) = recover_file(dir.path(), &name, &bytes);
        let report = report.unwrap();
        assert!(has(&report, "declares 1099511627776 uncompressed bytes"), "{:?}", report.warnings);
        assert!(has(&report, &MAX_CHUNK_UNCOMPRESSED_BYTES.to_string()), "{:?}", report.warnings);
        assert_eq!(report.messages_saved, 0);
        // The output is a valid, empty-but-indexed recording.
        read_messages(&std::fs::read(output).unwrap());
    }
    // The same chunk declaring its true size is kept.
    let bytes = [start(), chunk(inner.len() as u64, "", &inner), data_end()].concat();
    let (report, _) = recover_file(dir.path(), "honest.mcap", &bytes);
    assert_eq!(report.unwrap().messages_saved, 1);
}

#[test]
fn an_open_chunk_is_salvaged_within_the_limit() {
    let dir = tempfile::tempdir().unwrap();
    let inner = schema_channel_message("/robot/f1/state");
    let data = zstd::encode_all(&inner[..], 3).unwrap();
    // The placeholder an open chunk has: all-ones sizes and record length.
    let mut open = chunk(u64::MAX, "zstd", &data);
    open[1..9].copy_from_slice(&u64::MAX.to_le_bytes());
    let bytes = [start(), open].concat();
    let (report, _) = recover_file(dir.path(), "open.mcap", &bytes);
    let report = report.unwrap();
    assert_eq!(report.messages_saved, 1, "{:?}", report.warnings);
    assert!(report.truncated_at_byte.is_some());
}

#[test]
fn huge_lengths_and_long_names_are_refused_not_allocated() {
    let dir = tempfile::tempdir().unwrap();
    // A record whose length runs past the end of the file, by far.
    let mut huge = record(0x05, b"x");
    huge[1..9].copy_from_slice(&(u64::MAX - 3).to_le_bytes());
    let bytes = [start(), huge].concat();
    let (report, _) = recover_file(dir.path(), "huge-length.mcap", &bytes);
    let report = report.unwrap();
    assert!(has(&report, "cut short by the end of the file"), "{:?}", report.warnings);

    // A Header whose length is huge: not a recording.
    let mut bytes = mcap::MAGIC.to_vec();
    bytes.extend(record(0x01, b"abc"));
    bytes[9..17].copy_from_slice(&u64::MAX.to_le_bytes());
    let (err, output) = recover_file(dir.path(), "huge-header.mcap", &bytes);
    let err = err.unwrap_err();
    assert!(err.to_string().contains("huge-header.mcap: not an MCAP file"), "{err}");
    assert!(!output.exists());

    // A topic longer than the limit: the channel is dropped, and so is its message.
    let topic = "/".repeat(MAX_NAME_BYTES + 1);
    let bytes = [start(), schema_channel_message(&topic), data_end()].concat();
    let (report, _) = recover_file(dir.path(), "long-topic.mcap", &bytes);
    let report = report.unwrap();
    assert!(has(&report, &format!("more than the limit of {MAX_NAME_BYTES}")), "{:?}", report.warnings);
    assert_eq!(report.messages_saved, 0);

    // A footer whose summary starts at byte 8: a spare copy of the whole file is not read
    // unless it is small; either way recover succeeds.
    let mut bytes = [start(), schema_channel_message("/a"), data_end()].concat();
    let mut footer = Vec::new();
    footer.extend_from_slice(&8u64.to_le_bytes());
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u32.to_le_bytes());
    bytes.extend(record(0x02, &footer));
    bytes.extend_from_slice(mcap::MAGIC);
    let (report, _) = recover_file(dir.path(), "summary-everywhere.mcap", &bytes);
    assert_eq!(report.unwrap().messages_saved, 1);
}

#[test]
fn garbage_and_truncation_are_errors_or_warnings_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let garbage: Vec<u8> = (0..4096u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    let (err, _) = recover_file(dir.path(), "garbage.mcap", &garbage);
    let err = err.unwrap_err();
    assert!(err.to_string().contains("garbage.mcap"), "{err}");
    let bytes = [mcap::MAGIC.to_vec(), garbage].concat();
    let (err, _) = recover_file(dir.path(), "magic-then-garbage.mcap", &bytes);
    assert!(err.unwrap_err().to_string().contains("magic-then-garbage.mcap"));
    let bytes = [start(), schema_channel_message("/a")].concat();
    let (report, _) = recover_file(dir.path(), "cut.mcap", &bytes[..bytes.len() - 1]);
    let report = report.unwrap();
    assert!(report.truncated_at_byte.is_some() && report.messages_saved == 0, "{report:?}");
}

#[test]
fn fuzz_recover_with_seeded_mutations_of_a_real_recording() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let mut options = options(&path);
    options.chunk_size = 4096;
    write_run(options, 20, &Faults::default());
    let original = std::fs::read(&path).unwrap();
    let mut rng = FuzzRng::new(2010);
    let input = dir.path().join("case.mcap");
    let output = dir.path().join("case.recovered.mcap");
    let cases = 1000;
    for case in 0..cases {
        let bytes = mutate(&mut rng, &original);
        std::fs::write(&input, &bytes).unwrap();
        let _ = std::fs::remove_file(&output);
        match recover(&input, &output) {
            Ok(_) => {
                // Whatever was kept is a valid recording.
                let kept = std::fs::read(&output).unwrap();
                assert!(mcap::Summary::read(&kept).is_ok(), "case {case}: output unreadable");
            }
            Err(e) => {
                let text = e.to_string();
                assert!(text.contains("case.mcap"), "case {case}: the error does not name the file: {text}");
                assert!(!output.exists(), "case {case}: a failed recover leaves no output");
            }
        }
    }
}
