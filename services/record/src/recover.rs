//! Repair of a recording cut short by a crash (a killed process, a power loss): the
//! equivalent of `mcap recover`, which nothing here can run.
//!
//! The input is read from start to end, record by record, and everything whole is written
//! to a new file with the writer's full summary, indexes and footer: the header's profile
//! and library, every schema, channel, metadata record and attachment, and every complete
//! message — including those of a chunk that was still open when the writer died, as far
//! as its compressed stream reached the disk. Message order, channel ids, sequence numbers
//! and log times are kept. A `flotilla.recovered` metadata record says where the input
//! came from and what was done.
//!
//! Nothing the input declares sizes an allocation: records, chunks (compressed and
//! uncompressed), names, schemas, the summary section and the number of metadata records,
//! attachments and warnings are held to [`crate::limits`]; what is beyond a limit is
//! dropped with a warning.

use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File};
use std::io::{self, BufReader, BufWriter, Read};
use std::path::{Path, PathBuf};

use mcap::records::{self, Metadata, op};
use mcap::{Attachment, Compression, MAGIC, McapError, WriteOptions, Writer};

use crate::error::RecordError;
use crate::limits::{
    MAX_ATTACHMENTS, MAX_CHUNK_UNCOMPRESSED_BYTES, MAX_DEFINITION_BYTES, MAX_METADATA_RECORDS,
    MAX_NAME_BYTES, MAX_RECORD_BYTES, MAX_SCHEMA_BYTES, MAX_SUMMARY_BYTES, MAX_WARNINGS,
};

/// Name of the metadata record `recover` adds to its output.
pub const RECOVERED_METADATA: &str = "flotilla.recovered";

/// What [`recover`] found and kept.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecoverReport {
    /// Messages written to the output, all chunks together.
    pub messages_saved: u64,
    /// Of those, messages salvaged from a chunk that was cut short.
    pub partial_chunk_messages: u64,
    /// Whole chunks of the input whose records were all kept.
    pub chunks_saved: u64,
    /// Messages per topic in the output.
    pub topics: BTreeMap<String, u64>,
    /// Names of the attachments kept, in file order.
    pub attachments: Vec<String>,
    /// Names of the metadata records kept, in file order (not counting the
    /// [`RECOVERED_METADATA`] record added).
    pub metadata: Vec<String>,
    /// Where the data section stops being readable: the offset of the first record that is
    /// not whole (or the end of the file, if it ends between records). `None` when the data
    /// section is complete (the input reached its Data End record).
    pub truncated_at_byte: Option<u64>,
    /// Size of the input.
    pub input_bytes: u64,
    /// What was wrong with the input and what was dropped because of it, in file order.
    pub warnings: Vec<String>,
}

/// One record as framed in the input.
enum Next {
    /// A whole record at `at`.
    Record { at: u64, opcode: u8, body: Vec<u8> },
    /// A chunk cut short (or still open): its bytes as far as the file goes.
    CutChunk { at: u64, body: Vec<u8> },
    /// A record that is not whole, at `at`.
    Cut { at: u64 },
    /// A whole record longer than [`MAX_RECORD_BYTES`], skipped unread.
    TooLarge { at: u64, opcode: u8, len: u64 },
    /// The end of the file, between records.
    End,
}

/// Reads records from the input.
struct Scanner {
    path: PathBuf,
    reader: BufReader<File>,
    offset: u64,
    len: u64,
}

impl Scanner {
    fn read_exact(&mut self, buf: &mut [u8]) -> Result<(), RecordError> {
        self.reader.read_exact(buf).map_err(|source| RecordError::Io {
            path: self.path.clone(),
            action: "read",
            source,
        })?;
        self.offset += buf.len() as u64;
        Ok(())
    }

    /// Reads `len` bytes; the callers hold `len` to [`MAX_RECORD_BYTES`].
    fn read_vec(&mut self, len: u64) -> Result<Vec<u8>, RecordError> {
        let mut body = vec![0; usize::try_from(len.min(MAX_RECORD_BYTES)).unwrap_or(0)];
        self.read_exact(&mut body)?;
        Ok(body)
    }

    /// Moves past `len` bytes without reading them (`len` is within the file).
    fn skip(&mut self, len: u64) -> Result<(), RecordError> {
        let io = |source| RecordError::Io { path: self.path.clone(), action: "seek in", source };
        let by = i64::try_from(len).map_err(|_| io(io::Error::other("offset out of range")))?;
        self.reader.seek_relative(by).map_err(io)?;
        self.offset += len;
        Ok(())
    }

    fn next(&mut self) -> Result<Next, RecordError> {
        let at = self.offset;
        let remaining = self.len.saturating_sub(at);
        if remaining == 0 {
            return Ok(Next::End);
        }
        if remaining < 9 {
            return Ok(Next::Cut { at });
        }
        let mut frame = [0u8; 9];
        self.read_exact(&mut frame)?;
        let opcode = frame[0];
        let mut len = [0u8; 8];
        len.copy_from_slice(&frame[1..]);
        let len = u64::from_le_bytes(len);
        let available = remaining - 9;
        if len <= available {
            if len > MAX_RECORD_BYTES {
                self.skip(len)?;
                return Ok(Next::TooLarge { at, opcode, len });
            }
            let body = self.read_vec(len)?;
            return Ok(Next::Record { at, opcode, body });
        }
        if opcode == op::CHUNK {
            // An open chunk has a placeholder length (all ones) until the writer closes it.
            let body = self.read_vec(available.min(MAX_RECORD_BYTES))?;
            return Ok(Next::CutChunk { at, body });
        }
        Ok(Next::Cut { at })
    }
}

/// The chunk header fields `recover` needs, parsed leniently (the placeholder header of an
/// open chunk has all-ones sizes).
struct ChunkHead {
    uncompressed_size: u64,
    uncompressed_crc: u32,
    compression: String,
    compressed_size: u64,
    data_start: usize,
}

fn parse_chunk_head(body: &[u8]) -> Option<ChunkHead> {
    let u64_at = |at: usize| body.get(at..at + 8).and_then(|b| b.try_into().ok()).map(u64::from_le_bytes);
    let u32_at = |at: usize| body.get(at..at + 4).and_then(|b| b.try_into().ok()).map(u32::from_le_bytes);
    let uncompressed_size = u64_at(16)?;
    let uncompressed_crc = u32_at(24)?;
    let name_len = usize::try_from(u32_at(28)?).ok()?;
    let name = body.get(32..32usize.checked_add(name_len)?)?;
    let compression = String::from_utf8(name.to_vec()).ok()?;
    let compressed_size = u64_at(32 + name_len)?;
    Some(ChunkHead {
        uncompressed_size,
        uncompressed_crc,
        compression,
        compressed_size,
        data_start: 40 + name_len,
    })
}

/// Decompresses as much of `data` as forms a valid prefix of the stream. Returns the bytes
/// and, if the stream did not end cleanly, why.
fn decompress_prefix(compression: &str, data: &[u8], limit: u64) -> (Vec<u8>, Option<String>) {
    fn drain(mut reader: impl Read, limit: u64) -> (Vec<u8>, Option<String>) {
        let mut out = Vec::new();
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            match reader.read(&mut buf) {
                Ok(0) => return (out, None),
                Ok(n) => {
                    out.extend_from_slice(&buf[..n]);
                    if out.len() as u64 > limit {
                        return (out, Some(format!("decompresses to more than {limit} bytes")));
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return (out, Some(e.to_string())),
            }
        }
    }
    match compression {
        "" => (data.to_vec(), None),
        "zstd" => match zstd::stream::read::Decoder::with_buffer(data) {
            Ok(decoder) => drain(decoder, limit),
            Err(e) => (Vec::new(), Some(e.to_string())),
        },
        "lz4" => match lz4::Decoder::new(data) {
            Ok(decoder) => drain(decoder, limit),
            Err(e) => (Vec::new(), Some(e.to_string())),
        },
        other => (Vec::new(), Some(format!("unsupported compression `{other}`"))),
    }
}

/// Splits uncompressed chunk contents into whole records; returns them and whether bytes
/// were left over (a record cut short).
fn split_records(data: &[u8]) -> (Vec<(u8, &[u8])>, bool) {
    let mut records = Vec::new();
    let mut at = 0usize;
    while at < data.len() {
        let Some(frame) = data.get(at..at + 9) else { return (records, true) };
        let mut len = [0u8; 8];
        len.copy_from_slice(&frame[1..]);
        let Some(end) = usize::try_from(u64::from_le_bytes(len)).ok().and_then(|l| (at + 9).checked_add(l))
        else {
            return (records, true);
        };
        let Some(body) = data.get(at + 9..end) else { return (records, true) };
        records.push((frame[0], body));
        at = end;
    }
    (records, false)
}

/// The output side: the writer and what is known of channels.
struct Output {
    path: PathBuf,
    writer: Writer<BufWriter<File>>,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, String>,
    report: RecoverReport,
    dropped_unknown_channel: u64,
    /// Bytes of the schema and channel records kept (held to [`MAX_DEFINITION_BYTES`]).
    definition_bytes: u64,
    /// Warnings beyond [`MAX_WARNINGS`], counted.
    warnings_not_listed: u64,
    /// Schemas and channels of the input's summary section, if it has one: for channels
    /// whose record in the data section was lost with a damaged chunk.
    spare: Spare,
}

/// Schema and channel records from the input's summary section.
#[derive(Default)]
struct Spare {
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, records::Channel>,
}

impl Output {
    fn mcap(&self, action: impl Into<String>) -> impl FnOnce(McapError) -> RecordError + '_ {
        let action = action.into();
        move |source| RecordError::Mcap { path: self.path.clone(), action, source }
    }

    /// Adds a warning, or counts it once [`MAX_WARNINGS`] are listed.
    fn warn(&mut self, text: String) {
        if self.report.warnings.len() < MAX_WARNINGS {
            self.report.warnings.push(text);
        } else {
            self.warnings_not_listed += 1;
        }
    }

    /// Why a schema or channel record of `len` bytes with these names cannot be kept, if so.
    fn refuse_definition(&self, known: bool, len: usize, names: &[&str]) -> Option<String> {
        if let Some(long) = names.iter().find(|n| n.len() > MAX_NAME_BYTES) {
            return Some(format!("a name of {} bytes, more than the limit of {MAX_NAME_BYTES}", long.len()));
        }
        let total = self.definition_bytes.saturating_add(len as u64);
        (!known && total > MAX_DEFINITION_BYTES)
            .then(|| format!("more than {MAX_DEFINITION_BYTES} bytes of schemas and channels in one file"))
    }

    /// Writes one record found in the data section (`in_chunk`: inside a chunk). Returns
    /// whether it was a message that was written.
    fn record(&mut self, at: u64, opcode: u8, body: &[u8], in_chunk: bool) -> Result<bool, RecordError> {
        let record = match mcap::parse_record(opcode, body) {
            Ok(record) => record,
            Err(e) => {
                self.warn(format!("record 0x{opcode:02x} at byte {at}: {e}: dropped"));
                return Ok(false);
            }
        };
        match record {
            records::Record::Schema { header, data } => {
                let known = self.schemas.contains_key(&header.id);
                let name = crate::limits::clip(&header.name, MAX_NAME_BYTES);
                if data.len() > MAX_SCHEMA_BYTES {
                    self.warn(format!(
                        "schema {} `{name}` at byte {at}: {} bytes, more than the limit of {MAX_SCHEMA_BYTES}: dropped",
                        header.id,
                        data.len()
                    ));
                } else if let Some(why) =
                    self.refuse_definition(known, body.len(), &[&header.name, &header.encoding])
                {
                    self.warn(format!("schema {} `{name}` at byte {at}: {why}: dropped", header.id));
                } else if let Err(e) =
                    self.writer.add_schema_with_id(header.id, &header.name, &header.encoding, &data)
                {
                    self.warn(format!("schema {} `{name}` at byte {at}: {e}: dropped", header.id));
                } else if !known {
                    self.definition_bytes += body.len() as u64;
                    self.schemas.insert(header.id, header.name);
                }
            }
            records::Record::Channel(c) => {
                let known = self.channels.contains_key(&c.id);
                let topic = crate::limits::clip(&c.topic, MAX_NAME_BYTES);
                if c.schema_id != 0 && !self.schemas.contains_key(&c.schema_id) {
                    self.warn(format!(
                        "channel {} `{topic}` at byte {at} refers to schema {}, which is not in the file: dropped",
                        c.id, c.schema_id
                    ));
                } else if let Some(why) =
                    self.refuse_definition(known, body.len(), &[&c.topic, &c.message_encoding])
                {
                    self.warn(format!("channel {} `{topic}` at byte {at}: {why}: dropped", c.id));
                } else if let Err(e) = self.writer.add_channel_with_id(
                    c.id,
                    c.schema_id,
                    &c.topic,
                    &c.message_encoding,
                    &c.metadata,
                ) {
                    self.warn(format!("channel {} `{topic}` at byte {at}: {e}: dropped", c.id));
                } else if !known {
                    self.definition_bytes += body.len() as u64;
                    self.channels.insert(c.id, c.topic);
                }
            }
            records::Record::Message { header, data } => {
                let topic = match self.channels.get(&header.channel_id) {
                    Some(topic) => topic.clone(),
                    None => match self.adopt_spare_channel(header.channel_id) {
                        Some(topic) => topic,
                        None => {
                            self.dropped_unknown_channel += 1;
                            return Ok(false);
                        }
                    },
                };
                self.writer
                    .write_to_known_channel(&header, &data)
                    .map_err(self.mcap(format!("write message on {topic}")))?;
                self.report.messages_saved += 1;
                *self.report.topics.entry(topic).or_default() += 1;
                return Ok(true);
            }
            records::Record::Metadata(m) => {
                let name = crate::limits::clip(&m.name, MAX_NAME_BYTES);
                if m.name.len() > MAX_NAME_BYTES {
                    self.warn(format!(
                        "metadata `{name}` at byte {at}: a name of {} bytes, more than the limit of \
                         {MAX_NAME_BYTES}: dropped",
                        m.name.len()
                    ));
                    return Ok(false);
                }
                if self.report.metadata.len() >= MAX_METADATA_RECORDS {
                    self.warn(format!(
                        "metadata `{name}` at byte {at}: more than {MAX_METADATA_RECORDS} metadata records \
                         in one file: dropped"
                    ));
                    return Ok(false);
                }
                self.writer.write_metadata(&m).map_err(self.mcap(format!("write metadata {}", m.name)))?;
                self.report.metadata.push(m.name);
            }
            records::Record::Attachment { header, data, .. } => {
                let name = crate::limits::clip(&header.name, MAX_NAME_BYTES);
                let why = if header.name.len() > MAX_NAME_BYTES || header.media_type.len() > MAX_NAME_BYTES {
                    Some(format!("a name or media type longer than the limit of {MAX_NAME_BYTES} bytes"))
                } else if self.report.attachments.len() >= MAX_ATTACHMENTS {
                    Some(format!("more than {MAX_ATTACHMENTS} attachments in one file"))
                } else {
                    None
                };
                if let Some(why) = why {
                    self.warn(format!("attachment `{name}` at byte {at}: {why}: dropped"));
                    return Ok(false);
                }
                let attachment = Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                };
                self.writer
                    .attach(&attachment)
                    .map_err(self.mcap(format!("write attachment {}", attachment.name)))?;
                self.report.attachments.push(attachment.name);
            }
            records::Record::Unknown { opcode, data } if opcode >= 0x80 => {
                let options = if in_chunk {
                    mcap::write::PrivateRecordOptions::IncludeInChunks.into()
                } else {
                    Default::default()
                };
                self.writer
                    .write_private_record(opcode, &data, options)
                    .map_err(self.mcap(format!("write private record 0x{opcode:02x}")))?;
            }
            records::Record::Unknown { opcode, .. } => {
                self.warn(format!("unknown record 0x{opcode:02x} at byte {at}: dropped"));
            }
            records::Record::Header(_) => {
                self.warn(format!("second header at byte {at}: ignored"));
            }
            // Indexes and statistics are rebuilt by the writer; chunks are opened by the caller.
            records::Record::Chunk { .. }
            | records::Record::MessageIndex(_)
            | records::Record::ChunkIndex(_)
            | records::Record::AttachmentIndex(_)
            | records::Record::MetadataIndex(_)
            | records::Record::Statistics(_)
            | records::Record::SummaryOffset(_)
            | records::Record::DataEnd(_)
            | records::Record::Footer(_) => {}
        }
        Ok(false)
    }

    /// Registers channel `id` from the input's summary section, with its schema; returns
    /// its topic, or `None` if the summary does not have it either.
    fn adopt_spare_channel(&mut self, id: u16) -> Option<String> {
        let channel = self.spare.channels.get(&id)?.clone();
        let metadata_len: usize = channel.metadata.iter().map(|(k, v)| k.len() + v.len()).sum();
        let len = channel.topic.len() + channel.message_encoding.len() + metadata_len;
        self.refuse_definition(false, len, &[&channel.topic, &channel.message_encoding])
            .is_none()
            .then_some(())?;
        if channel.schema_id != 0 && !self.schemas.contains_key(&channel.schema_id) {
            let (name, encoding, data) = self.spare.schemas.get(&channel.schema_id)?;
            let schema_len = name.len() + encoding.len() + data.len();
            (data.len() <= MAX_SCHEMA_BYTES).then_some(())?;
            self.refuse_definition(false, schema_len + len, &[name, encoding]).is_none().then_some(())?;
            self.writer.add_schema_with_id(channel.schema_id, name, encoding, data).ok()?;
            self.definition_bytes += schema_len as u64;
            self.schemas.insert(channel.schema_id, name.clone());
        }
        self.writer
            .add_channel_with_id(
                id,
                channel.schema_id,
                &channel.topic,
                &channel.message_encoding,
                &channel.metadata,
            )
            .ok()?;
        self.definition_bytes += len as u64;
        self.warn(format!(
            "channel {id} `{}`: its record in the data section was lost; taken from the summary section",
            channel.topic
        ));
        self.channels.insert(id, channel.topic.clone());
        Some(channel.topic)
    }

    /// Writes the records of a chunk. `whole`: the chunk record is complete in the file.
    fn chunk(&mut self, at: u64, body: &[u8], whole: bool) -> Result<(), RecordError> {
        let Some(head) = parse_chunk_head(body) else {
            self.warn(format!("chunk at byte {at}: its header is cut short or unreadable: dropped"));
            return Ok(());
        };
        // An open chunk's placeholder size (all ones) says nothing; any other size above the
        // limit is corrupt, and decompressing it would trust it.
        if head.uncompressed_size != u64::MAX && head.uncompressed_size > MAX_CHUNK_UNCOMPRESSED_BYTES {
            self.warn(format!(
                "chunk at byte {at} declares {} uncompressed bytes, more than the limit of \
                 {MAX_CHUNK_UNCOMPRESSED_BYTES}: dropped unread",
                head.uncompressed_size
            ));
            return Ok(());
        }
        let available = &body[head.data_start.min(body.len())..];
        let compressed = if whole || head.compressed_size <= available.len() as u64 {
            let end =
                usize::try_from(head.compressed_size).map_or(available.len(), |n| n.min(available.len()));
            &available[..end]
        } else {
            available
        };
        let complete = compressed.len() as u64 == head.compressed_size;
        let limit = head.uncompressed_size.min(MAX_CHUNK_UNCOMPRESSED_BYTES);
        let (data, problem) = decompress_prefix(&head.compression, compressed, limit);
        let intact = complete && problem.is_none() && data.len() as u64 == head.uncompressed_size;
        if complete && problem.is_some() {
            // A closed chunk that does not decompress is damaged, not cut: nothing in it can
            // be trusted.
            self.warn(format!("chunk at byte {at}: {}: dropped", problem.unwrap_or_default()));
            return Ok(());
        }
        if intact && head.uncompressed_crc != 0 {
            let calculated = crc32fast::hash(&data);
            if calculated != head.uncompressed_crc {
                self.warn(format!(
                    "chunk at byte {at}: CRC {calculated:08x} does not match the saved {:08x}: dropped",
                    head.uncompressed_crc
                ));
                return Ok(());
            }
        }
        let (records, leftover) = split_records(&data);
        let mut messages = 0u64;
        for (opcode, record) in records {
            if self.record(at, opcode, record, true)? {
                messages += 1;
            }
        }
        if intact && !leftover {
            self.report.chunks_saved += 1;
        } else {
            self.report.partial_chunk_messages += messages;
            let state = if head.compressed_size == u64::MAX { "still open" } else { "cut short" };
            self.warn(format!(
                "chunk at byte {at} was {state} ({} of its compressed bytes in the file): \
                 {messages} whole messages salvaged, the rest lost",
                compressed.len()
            ));
        }
        Ok(())
    }
}

/// Repairs `input`, a recording cut short, into `output` (which must not exist): a valid,
/// indexed MCAP with every whole record of the input. See the [module](self) docs.
///
/// An input that is complete is copied the same way (its summary rebuilt). An empty file,
/// a file that does not start with the MCAP magic and a Header record, or an `output`
/// equal to `input`, are errors.
pub fn recover(input: &Path, output: &Path) -> Result<RecoverReport, RecordError> {
    if output.exists() {
        let same =
            fs::canonicalize(input).ok().zip(fs::canonicalize(output).ok()).is_some_and(|(a, b)| a == b);
        return Err(if same {
            RecordError::SameFile(output.to_path_buf())
        } else {
            RecordError::OutputExists(output.to_path_buf())
        });
    }
    let io = |path: &Path, action| {
        let path = path.to_path_buf();
        move |source| RecordError::Io { path, action, source }
    };
    let file = File::open(input).map_err(io(input, "open"))?;
    let len = file.metadata().map_err(io(input, "read the size of"))?.len();
    if len == 0 {
        return Err(RecordError::EmptyFile(input.to_path_buf()));
    }
    let mut scanner = Scanner {
        path: input.to_path_buf(),
        reader: BufReader::with_capacity(1 << 20, file),
        offset: 0,
        len,
    };
    let not_mcap = |reason: String| RecordError::NotMcap { path: input.to_path_buf(), reason };
    if len < MAGIC.len() as u64 {
        return Err(not_mcap(format!("only {len} bytes, shorter than the MCAP magic")));
    }
    let mut magic = [0u8; 8];
    scanner.read_exact(&mut magic)?;
    if magic != MAGIC {
        return Err(not_mcap(format!("starts with {magic:02x?} instead of the MCAP magic {MAGIC:02x?}")));
    }
    let header = match scanner.next()? {
        Next::Record { opcode: op::HEADER, body, .. } => match mcap::parse_record(op::HEADER, &body) {
            Ok(records::Record::Header(header)) => header,
            _ => return Err(not_mcap("its Header record is unreadable".into())),
        },
        Next::Record { opcode, .. } => {
            return Err(not_mcap(format!("the first record is 0x{opcode:02x}, not a Header")));
        }
        Next::TooLarge { opcode, len, .. } => {
            return Err(not_mcap(format!(
                "its first record (0x{opcode:02x}) declares {len} bytes, more than the limit of {MAX_RECORD_BYTES}"
            )));
        }
        Next::Cut { .. } | Next::CutChunk { .. } | Next::End => {
            return Err(not_mcap("it ends before its Header record is complete".into()));
        }
    };

    // A file that still has its footer may still have its summary: a spare copy of every
    // schema and channel.
    let (spare, summary_warning) = read_summary(input, len);
    let complete = spare.is_some();
    let out_file = File::create_new(output).map_err(|source| {
        if source.kind() == io::ErrorKind::AlreadyExists {
            RecordError::OutputExists(output.to_path_buf())
        } else {
            RecordError::Io { path: output.to_path_buf(), action: "create", source }
        }
    })?;
    let result = (|| {
        let writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .compression_threads(0)
            .profile(header.profile.clone())
            .library(header.library.clone())
            .create(BufWriter::new(out_file))
            .map_err(|source| RecordError::Mcap {
                path: output.to_path_buf(),
                action: "write header".into(),
                source,
            })?;
        let mut out = Output {
            path: output.to_path_buf(),
            writer,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            report: RecoverReport { input_bytes: len, ..RecoverReport::default() },
            dropped_unknown_channel: 0,
            definition_bytes: 0,
            warnings_not_listed: 0,
            spare: spare.unwrap_or_default(),
        };
        if let Some(w) = summary_warning {
            out.warn(w);
        }
        loop {
            match scanner.next()? {
                Next::Record { opcode: op::DATA_END, .. } => break,
                Next::Record { opcode: op::FOOTER, at, .. } => {
                    out.warn(format!("footer at byte {at} without a Data End record before it"));
                    break;
                }
                Next::Record { at, opcode: op::CHUNK, body } => out.chunk(at, &body, true)?,
                Next::Record { at, opcode, body } => {
                    out.record(at, opcode, &body, false)?;
                }
                Next::TooLarge { at, opcode, len } => out.warn(format!(
                    "record 0x{opcode:02x} at byte {at} declares {len} bytes, more than the limit of \
                     {MAX_RECORD_BYTES}: skipped unread"
                )),
                Next::CutChunk { at, body } => {
                    out.chunk(at, &body, false)?;
                    out.report.truncated_at_byte = Some(at);
                    break;
                }
                Next::Cut { at } => {
                    out.warn(format!("record at byte {at} is cut short by the end of the file: lost"));
                    out.report.truncated_at_byte = Some(at);
                    break;
                }
                Next::End => {
                    out.warn(format!("the file ends at byte {len} without a Data End record"));
                    out.report.truncated_at_byte = Some(len);
                    break;
                }
            }
        }
        if out.report.truncated_at_byte.is_none() && !complete {
            out.warn("the summary section is incomplete: rebuilt".into());
        }
        if out.dropped_unknown_channel > 0 {
            let n = out.dropped_unknown_channel;
            out.warn(format!(
                "{n} messages refer to channels whose Channel record is not in the file: dropped"
            ));
        }
        if out.warnings_not_listed > 0 {
            // Past the limit: this one is always listed.
            let n = out.warnings_not_listed;
            out.report.warnings.push(format!("{n} more warnings not listed"));
        }
        let report = out.report.clone();
        let about = Metadata {
            name: RECOVERED_METADATA.into(),
            metadata: BTreeMap::from([
                ("source".to_owned(), input.display().to_string()),
                ("source_bytes".to_owned(), len.to_string()),
                (
                    "truncated_at_byte".to_owned(),
                    report.truncated_at_byte.map_or_else(|| "none".to_owned(), |b| b.to_string()),
                ),
                ("messages_saved".to_owned(), report.messages_saved.to_string()),
                ("warnings".to_owned(), report.warnings.join("\n")),
            ]),
        };
        out.writer
            .write_metadata(&about)
            .map_err(out.mcap(format!("write metadata {RECOVERED_METADATA}")))?;
        out.writer.finish().map_err(out.mcap("finish (summary and footer)"))?;
        let handle = out.writer.into_inner().into_inner().map_err(|e| RecordError::Io {
            path: output.to_path_buf(),
            action: "write",
            source: e.into_error(),
        })?;
        handle.sync_all().map_err(io(output, "sync"))?;
        Ok(report)
    })();
    if result.is_err() {
        // A half-written repair is worse than none: it would look like a recording.
        let _ = fs::remove_file(output);
    }
    result
}

/// The schemas and channels of the input's summary section, if the file ends with a
/// footer and magic (`None` otherwise: the file was cut), and a warning if it was not read
/// because it is larger than [`MAX_SUMMARY_BYTES`]. Anything unreadable is skipped: this is
/// only a spare copy.
fn read_summary(path: &Path, len: u64) -> (Option<Spare>, Option<String>) {
    match read_summary_inner(path, len) {
        Some((spare, Some(size))) => (
            Some(spare),
            Some(format!(
                "the summary section declares {size} bytes, more than the limit of {MAX_SUMMARY_BYTES}: \
                 not read (it is rebuilt)"
            )),
        ),
        Some((spare, None)) => (Some(spare), None),
        None => (None, None),
    }
}

fn read_summary_inner(path: &Path, len: u64) -> Option<(Spare, Option<u64>)> {
    use std::io::{Seek, SeekFrom};
    // Footer: opcode, length 20, summary start, summary offset start, CRC; then the magic.
    const FOOTER: u64 = 9 + 20;
    let tail_len = FOOTER + MAGIC.len() as u64;
    if len < MAGIC.len() as u64 + tail_len {
        return None;
    }
    let mut file = File::open(path).ok()?;
    file.seek(SeekFrom::Start(len - tail_len)).ok()?;
    let mut tail = [0u8; 37];
    file.read_exact(&mut tail).ok()?;
    if tail[29..] != *MAGIC || tail[0] != op::FOOTER {
        return None;
    }
    let mut spare = Spare::default();
    let summary_start = u64::from_le_bytes(tail[9..17].try_into().ok()?);
    let footer_start = len - tail_len;
    if summary_start == 0 || summary_start >= footer_start {
        return Some((spare, None));
    }
    let size = footer_start - summary_start;
    if size > MAX_SUMMARY_BYTES {
        return Some((spare, Some(size)));
    }
    file.seek(SeekFrom::Start(summary_start)).ok()?;
    let mut summary = vec![0u8; usize::try_from(size).ok()?];
    file.read_exact(&mut summary).ok()?;
    let (found, _) = split_records(&summary);
    for (opcode, body) in found {
        match mcap::parse_record(opcode, body) {
            Ok(records::Record::Schema { header, data }) => {
                spare.schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Ok(records::Record::Channel(channel)) => {
                spare.channels.insert(channel.id, channel);
            }
            _ => {}
        }
    }
    Some((spare, None))
}
