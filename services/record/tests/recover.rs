//! `recover` on files cut short: at many byte offsets of a finished recording (mid-chunk,
//! between chunks, in the summary), a recorder that died without `finish`, chunks of every
//! compression, and inputs that are not recordings at all.

// Helpers outside #[test] functions unwrap too: a failure there is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[allow(dead_code)]
mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;
use flotilla_record::{
    LIBRARY, RECOVERED_METADATA, RUN_METADATA, RecordError, Recorder, RecorderOptions, RecoverReport, recover,
};

const TICKS: u64 = 200;

struct Original {
    dir: tempfile::TempDir,
    bytes: Vec<u8>,
    messages: Vec<ReadMessage>,
    /// (chunk start, end of the chunk's message indexes, messages in it), in file order.
    chunks: Vec<(u64, u64, u64, u64)>,
    summary_start: u64,
}

fn original() -> Original {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    write_run(options(&path), TICKS, &Faults::default());
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut chunks: Vec<(u64, u64, u64, u64)> = summary
        .chunk_indexes
        .iter()
        .map(|c| {
            let messages = summary.stream_chunk(&bytes, c).unwrap().count() as u64;
            let end = c.chunk_start_offset + c.chunk_length;
            (c.chunk_start_offset, end, end + c.message_index_length, messages)
        })
        .collect();
    chunks.sort_unstable();
    assert!(chunks.len() >= 2, "the test needs several chunks: {chunks:?}");
    let summary_start = mcap::read::footer(&bytes).unwrap().summary_start;
    let messages = read_messages(&bytes);
    Original { dir, bytes, messages, chunks, summary_start }
}

/// Messages in the chunks that end (indexes included) at or before `cut`.
fn whole_before(o: &Original, cut: u64) -> u64 {
    o.chunks.iter().filter(|(_, _, end, _)| *end <= cut).map(|(.., n)| n).sum()
}

/// Recovers `bytes` and checks the output: a valid indexed MCAP whose messages are exactly
/// the first `messages_saved` of `original`, with the run's metadata and attachment.
fn recover_bytes(dir: &Path, name: &str, bytes: &[u8], original: &[ReadMessage]) -> (RecoverReport, Vec<u8>) {
    let input = dir.join(format!("{name}.mcap"));
    let output = dir.join(format!("{name}.recovered.mcap"));
    std::fs::write(&input, bytes).unwrap();
    let report = recover(&input, &output).unwrap();
    let out = std::fs::read(&output).unwrap();
    let summary = mcap::Summary::read(&out).unwrap().expect("the repaired file has a summary");
    assert_eq!(summary.stats.as_ref().unwrap().message_count, report.messages_saved, "{name}");
    let messages = read_messages(&out);
    assert_eq!(messages.len() as u64, report.messages_saved, "{name}");
    assert!(messages.len() <= original.len(), "{name}");
    assert!(messages == original[..messages.len()], "{name}: not a prefix of the original");
    assert_eq!(counts(&messages), report.topics, "{name}");
    let metadata = metadata_records(&out);
    assert_eq!(metadata[RUN_METADATA], common::metadata().run, "{name}");
    assert_eq!(metadata[RECOVERED_METADATA]["messages_saved"], report.messages_saved.to_string());
    assert_eq!(attachments(&out).len(), 1, "{name}");
    assert_eq!(report.attachments, ["synthetic.toml"], "{name}");
    assert_eq!(header(&out).1, LIBRARY, "{name}");
    (report, out)
}

#[test]
fn a_complete_file_comes_through_unchanged() {
    let o = original();
    let (report, _) = recover_bytes(o.dir.path(), "whole", &o.bytes, &o.messages);
    assert_eq!(report.messages_saved, o.messages.len() as u64);
    assert_eq!(report.truncated_at_byte, None);
    assert_eq!(report.partial_chunk_messages, 0);
    assert_eq!(report.chunks_saved, o.chunks.len() as u64);
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    assert_eq!(report.metadata, ["flotilla.run", "flotilla.file", "flotilla.gaps"]);
    assert_eq!(report.topics, expected_counts(TICKS));
}

#[test]
fn cut_mid_chunk_keeps_every_whole_chunk_before() {
    let o = original();
    let (start, _, _, _) = o.chunks[1];
    let cut = start + (o.chunks[1].1 - start) / 2;
    let (report, _) = recover_bytes(o.dir.path(), "mid", &o.bytes[..cut as usize], &o.messages);
    assert!(report.messages_saved >= whole_before(&o, cut), "{report:?}");
    assert!(report.messages_saved < o.messages.len() as u64);
    assert_eq!(report.truncated_at_byte, Some(start));
    assert_eq!(report.chunks_saved, 1);
    assert!(report.warnings.iter().any(|w| w.contains("cut short")), "{:?}", report.warnings);
}

#[test]
fn cut_near_the_end_of_a_chunk_salvages_its_whole_messages() {
    let o = original();
    let (start, end, _, in_chunk) = o.chunks[0];
    let cut = end - 3;
    let (report, _) = recover_bytes(o.dir.path(), "end", &o.bytes[..cut as usize], &o.messages);
    assert_eq!(report.chunks_saved, 0);
    assert_eq!(report.truncated_at_byte, Some(start));
    // zstd writes blocks of 128 KiB: all but the last one of the chunk decode.
    assert!(report.partial_chunk_messages > 0, "{report:?}");
    assert!(report.partial_chunk_messages < in_chunk, "{report:?}");
    assert_eq!(report.messages_saved, report.partial_chunk_messages);
}

#[test]
fn cut_between_chunks_keeps_exactly_the_chunks_before() {
    let o = original();
    for i in 0..o.chunks.len() - 1 {
        let (_, _, indexes_end, _) = o.chunks[i];
        let (report, _) = recover_bytes(
            o.dir.path(),
            &format!("between{i}"),
            &o.bytes[..indexes_end as usize],
            &o.messages,
        );
        assert_eq!(report.messages_saved, whole_before(&o, indexes_end), "after chunk {i}");
        assert_eq!(report.partial_chunk_messages, 0);
        assert_eq!(report.chunks_saved, i as u64 + 1);
        assert_eq!(report.truncated_at_byte, Some(indexes_end));
        // Just into the next chunk's frame: the same messages, and where it stopped.
        let next = o.chunks[i + 1].0;
        let (report, _) =
            recover_bytes(o.dir.path(), &format!("into{i}"), &o.bytes[..next as usize + 5], &o.messages);
        assert_eq!(report.messages_saved, whole_before(&o, indexes_end));
        assert_eq!(report.truncated_at_byte, Some(next));
    }
}

#[test]
fn cut_in_the_summary_keeps_everything() {
    let o = original();
    for (name, cut) in [("summary", o.summary_start + 20), ("footer", o.bytes.len() as u64 - 10)] {
        let (report, _) = recover_bytes(o.dir.path(), name, &o.bytes[..cut as usize], &o.messages);
        assert_eq!(report.messages_saved, o.messages.len() as u64, "{name}");
        assert_eq!(report.truncated_at_byte, None, "{name}");
        assert!(report.warnings.iter().any(|w| w.contains("summary")), "{name}: {:?}", report.warnings);
    }
}

#[test]
fn cut_before_the_first_chunk_keeps_metadata_and_attachment() {
    let o = original();
    let (first, ..) = o.chunks[0];
    let (report, out) = recover_bytes(o.dir.path(), "head", &o.bytes[..first as usize + 100], &o.messages);
    assert_eq!(report.messages_saved, 0);
    assert_eq!(report.metadata, ["flotilla.run", "flotilla.file"]);
    assert!(metadata_records(&out).contains_key(RUN_METADATA));
}

#[test]
fn every_cut_gives_a_valid_prefix() {
    // A sweep of offsets over the whole file, a few hundred bytes apart.
    let o = original();
    let mut previous = 0;
    let first = o.chunks[0].0 as usize;
    let step = ((o.bytes.len() - first) / 40).max(1);
    let mut cuts: Vec<usize> =
        (first..o.bytes.len()).step_by(step).chain([first + 1, o.bytes.len() - 1]).collect();
    cuts.sort_unstable();
    // The two extra cuts can fall on the sweep's own (the file's length varies with what
    // each chunk compresses to): each cut once, or its recovery finds its output there.
    cuts.dedup();
    for cut in cuts {
        let (report, _) = recover_bytes(o.dir.path(), &format!("sweep{cut}"), &o.bytes[..cut], &o.messages);
        assert!(report.messages_saved >= whole_before(&o, cut as u64), "cut {cut}: {report:?}");
        assert!(report.messages_saved >= previous, "cut {cut}: fewer messages than a shorter cut");
        previous = report.messages_saved;
    }
}

#[test]
fn cuts_in_the_metadata_and_attachment_keep_what_is_whole() {
    let o = original();
    // From the end of the header (magic, opcode and length, empty profile, library).
    let header_end = 8 + 9 + 4 + 4 + LIBRARY.len();
    let first_chunk = o.chunks[0].0 as usize;
    let mut kept = Vec::new();
    for cut in (header_end..first_chunk).step_by(7).chain([first_chunk]) {
        let input = o.dir.path().join(format!("head{cut}.mcap"));
        let output = o.dir.path().join(format!("head{cut}.recovered.mcap"));
        std::fs::write(&input, &o.bytes[..cut]).unwrap();
        let report = recover(&input, &output).unwrap();
        assert_eq!(report.messages_saved, 0);
        let out = std::fs::read(&output).unwrap();
        let metadata = metadata_records(&out);
        assert_eq!(metadata.len(), report.metadata.len() + 1, "cut {cut}");
        assert_eq!(attachments(&out).len(), report.attachments.len(), "cut {cut}");
        kept.push(report.metadata.len() + report.attachments.len());
    }
    assert_eq!(kept.first(), Some(&0));
    assert_eq!(kept.last(), Some(&3), "both metadata records and the attachment before the first chunk");
}

/// A recorder that dies without `finish`: its process is gone, so is whatever was still in
/// its buffers. Leaking it does exactly that (no destructor runs, nothing more is written).
#[test]
fn a_recorder_that_died_without_finish_is_recovered() {
    let dir = tempfile::tempdir().unwrap();
    let base = Instant::now();
    let crashed = dir.path().join("crashed.mcap");
    let mut recorder = Recorder::create(
        RecorderOptions { flush_interval: Duration::from_millis(250), ..options(&crashed) },
        metadata(),
    )
    .unwrap();
    record_ticks(&mut recorder, 0..120, TICKS, &Faults::default(), base);
    recorder.flush().unwrap();
    let flushed: u64 = recorder.stats().messages.values().sum();
    record_ticks(&mut recorder, 120..170, TICKS, &Faults::default(), base);
    let recorded: u64 = recorder.stats().messages.values().sum();
    std::mem::forget(recorder);

    // The same samples, finished properly: what the crashed file is a prefix of.
    let reference = dir.path().join("reference.mcap");
    let mut recorder = Recorder::create(options(&reference), metadata()).unwrap();
    record_ticks(&mut recorder, 0..170, TICKS, &Faults::default(), base);
    recorder.finish().unwrap();
    let original = read_messages(&std::fs::read(&reference).unwrap());
    assert_eq!(original.len() as u64, recorded);

    // A reader of finished files refuses the crashed one.
    let bytes = std::fs::read(&crashed).unwrap();
    assert!(mcap::read::footer(&bytes).is_err());
    let (report, _) = recover_bytes(dir.path(), "crashed-copy", &bytes, &original);
    assert!(report.messages_saved >= flushed, "{report:?}, {flushed} flushed");
    assert!(report.messages_saved <= recorded);
    assert!(report.truncated_at_byte.is_some());
    // No gap counts: the recorder never wrote them.
    assert!(!report.metadata.iter().any(|m| m == "flotilla.gaps"), "{:?}", report.metadata);
}

/// Files written by another writer: a profile to keep, uncompressed and lz4 chunks.
#[test]
fn profile_and_other_compressions_survive() {
    let dir = tempfile::tempdir().unwrap();
    for (name, compression) in
        [("none", None), ("lz4", Some(mcap::Compression::Lz4)), ("zstd", Some(mcap::Compression::Zstd))]
    {
        let path = dir.path().join(format!("{name}.mcap"));
        let mut writer = mcap::WriteOptions::new()
            .profile("x-flotilla-test")
            .library("test-writer/1")
            .compression(compression)
            .chunk_size(Some(512 * 1024))
            .create(std::io::BufWriter::new(std::fs::File::create(&path).unwrap()))
            .unwrap();
        let schema = writer.add_schema("raw", "", &[]).unwrap();
        let _ = schema;
        let channel = writer.add_channel(0, "/raw", "application/octet-stream", &BTreeMap::new()).unwrap();
        for i in 0..20_000u32 {
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: i,
                log_time: u64::from(i),
                publish_time: u64::from(i),
            };
            writer.write_to_known_channel(&header, &i.to_le_bytes().repeat(8)).unwrap();
        }
        writer.finish().unwrap();
        drop(writer);
        let bytes = std::fs::read(&path).unwrap();
        let original = read_messages(&bytes);
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let last = summary.chunk_indexes.iter().max_by_key(|c| c.chunk_start_offset).unwrap();
        // Larger than one zstd block (128 KiB), so a cut at its end leaves whole blocks.
        assert!(last.uncompressed_size > 160 * 1024, "{name}: last chunk {last:?}");
        let cut = (last.chunk_start_offset + last.chunk_length - 3) as usize;
        let input = dir.path().join(format!("{name}-cut.mcap"));
        std::fs::write(&input, &bytes[..cut]).unwrap();
        let output = dir.path().join(format!("{name}-fixed.mcap"));
        let report = recover(&input, &output).unwrap();
        let out = std::fs::read(&output).unwrap();
        assert_eq!(header(&out), ("x-flotilla-test".to_owned(), "test-writer/1".to_owned()), "{name}");
        let messages = read_messages(&out);
        let mismatch = messages.iter().zip(&original).position(|(a, b)| a != b);
        assert_eq!(
            mismatch,
            None,
            "{name}: {} messages, {:?}",
            messages.len(),
            mismatch.map(|i| (&messages[i], &original[i]))
        );
        let before_last = original.len() as u64 - summary.stream_chunk(&bytes, last).unwrap().count() as u64;
        assert!(
            report.messages_saved > before_last,
            "{name}: nothing salvaged from the cut chunk: {report:?}"
        );
        // lz4 ends its frame with an end mark: losing part of it loses no data.
        if name == "lz4" {
            assert!(report.messages_saved <= original.len() as u64);
        } else {
            assert!(report.messages_saved < original.len() as u64, "{name}");
        }
    }
}

#[test]
fn a_damaged_chunk_is_dropped_not_trusted() {
    let o = original();
    let mut bytes = o.bytes.clone();
    // Flip bytes in the middle of the first chunk's compressed data.
    let (start, end, _, first) = o.chunks[0];
    let at = ((start + end) / 2) as usize;
    for b in &mut bytes[at..at + 16] {
        *b ^= 0x5a;
    }
    let input = o.dir.path().join("damaged.mcap");
    let output = o.dir.path().join("damaged.recovered.mcap");
    std::fs::write(&input, &bytes).unwrap();
    let report = recover(&input, &output).unwrap();
    assert!(
        report.warnings.iter().any(|w| w.contains(&format!("chunk at byte {start}"))),
        "{:?}",
        report.warnings
    );
    // The channels first written in the dropped chunk come from the summary section.
    assert_eq!(report.messages_saved, o.messages.len() as u64 - first, "{:?}", report.warnings);
    let out = std::fs::read(&output).unwrap();
    assert_eq!(read_messages(&out), o.messages[first as usize..]);
}

fn expect_error(input: &Path, output: &Path) -> RecordError {
    let err = recover(input, output).unwrap_err();
    assert!(!output.exists() || output == input, "no output file is left behind: {err}");
    err
}

#[test]
fn bad_inputs_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| -> PathBuf { dir.path().join(name) };
    std::fs::write(path("empty.mcap"), b"").unwrap();
    let err = expect_error(&path("empty.mcap"), &path("o1.mcap"));
    assert!(matches!(err, RecordError::EmptyFile(_)), "{err}");
    assert!(err.to_string().contains("empty.mcap") && err.to_string().contains("empty"), "{err}");

    std::fs::write(path("text.mcap"), b"name = \"not a recording\"\n").unwrap();
    let err = expect_error(&path("text.mcap"), &path("o2.mcap"));
    assert!(matches!(err, RecordError::NotMcap { .. }), "{err}");
    assert!(err.to_string().contains("text.mcap: not an MCAP file"), "{err}");

    std::fs::write(path("short.mcap"), b"\x89MC").unwrap();
    let err = expect_error(&path("short.mcap"), &path("o3.mcap"));
    assert!(err.to_string().contains("shorter than the MCAP magic"), "{err}");

    std::fs::write(path("magic.mcap"), mcap::MAGIC).unwrap();
    let err = expect_error(&path("magic.mcap"), &path("o4.mcap"));
    assert!(err.to_string().contains("before its Header"), "{err}");

    let err = expect_error(&path("missing.mcap"), &path("o5.mcap"));
    assert!(
        matches!(err, RecordError::Io { action: "open", .. }) && err.to_string().contains("missing.mcap"),
        "{err}"
    );

    let o = original();
    let input = o.dir.path().join("run.mcap");
    let err = recover(&input, &input).unwrap_err();
    assert!(matches!(err, RecordError::SameFile(_)), "{err}");
    std::fs::write(path("taken.mcap"), b"x").unwrap();
    let err = recover(&input, &path("taken.mcap")).unwrap_err();
    assert!(matches!(err, RecordError::OutputExists(_)), "{err}");
    assert_eq!(std::fs::read(path("taken.mcap")).unwrap(), b"x");
}
