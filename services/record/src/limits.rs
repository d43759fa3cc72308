//! What a reader of a recording accepts: the documented limits that keep `report`, `plot`,
//! `export` and `recover` in memory bounded by what a file really holds, whatever its
//! headers, lengths and tick numbers claim.
//!
//! A file's own numbers are never trusted to size an allocation. Each limit is far above
//! anything [`crate::Recorder`] writes; a file beyond one is corrupt or hostile, and what
//! is beyond is reported (an error or a warning naming the file), never allocated.

/// Largest record read whole (a chunk counts its compressed bytes): the MCAP reader's
/// record-length limit. The recorder's chunks are a few MiB.
pub const MAX_RECORD_BYTES: u64 = 256 * 1024 * 1024;

/// Largest uncompressed chunk. A chunk header declaring more is not believed: `recover`
/// drops the chunk with a warning instead of decompressing it. (The analysis reader never
/// holds a whole chunk: it decompresses one record at a time, each held to
/// [`MAX_RECORD_BYTES`].)
pub const MAX_CHUNK_UNCOMPRESSED_BYTES: u64 = 256 * 1024 * 1024;

/// Longest name kept: a topic, schema name or encoding, metadata or attachment name,
/// media type. Longer names are dropped with their record.
pub const MAX_NAME_BYTES: usize = 1024;

/// Largest schema (`recover` keeps every schema in memory for the summary it rebuilds).
/// Our descriptor sets are a few tens of KiB.
pub const MAX_SCHEMA_BYTES: usize = 4 * 1024 * 1024;

/// Schema and channel records kept in memory for one file, all together (record bytes).
/// Beyond it, further schemas and channels are dropped with a warning, and so are the
/// messages on them.
pub const MAX_DEFINITION_BYTES: u64 = 64 * 1024 * 1024;

/// Metadata records kept per file by `recover` (each is indexed in the summary).
pub const MAX_METADATA_RECORDS: usize = 10_000;

/// Attachments kept per file by `recover` (each is indexed in the summary).
pub const MAX_ATTACHMENTS: usize = 10_000;

/// Largest summary section `recover` reads as its spare copy of schemas and channels.
pub const MAX_SUMMARY_BYTES: u64 = 64 * 1024 * 1024;

/// Warnings listed per file; more are counted in one last warning.
pub const MAX_WARNINGS: usize = 1_000;

/// Highest tick a sample may carry: 10⁸ ticks is 11.5 days at the paper's 10 ms step.
/// Samples above it are skipped by the analysis and counted in a warning.
pub const MAX_TICK: u64 = 100_000_000;

/// Most robots one file may describe (distinct robot ids with samples or channels).
/// Samples of robots beyond it are skipped by the analysis and counted in a warning.
pub const MAX_ROBOTS: usize = 1_024;

/// Longest free text kept from a fleet event (subject, role, detail), in bytes; longer
/// text is cut at a character boundary and marked with `…`.
pub const MAX_TEXT_BYTES: usize = 1024;

/// `text` cut to at most `max` bytes at a character boundary, with `…` when cut.
#[must_use]
pub fn clip(text: &str, max: usize) -> String {
    if text.len() <= max {
        return text.to_owned();
    }
    let mut end = max;
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &text[..end])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_cuts_at_a_character_boundary() {
        assert_eq!(clip("abc", 3), "abc");
        assert_eq!(clip("abcd", 3), "abc…");
        assert_eq!(clip("aé", 2), "a…");
    }
}
