//! MCAP logs: the summary behind `chiro info`, and the writer every chiro log goes through.
//!
//! Reading scans the data section record by record (it does not trust a summary section that
//! may be missing or stale) and stops at the first damage: what was read before it is kept and
//! the damage is reported with its byte offset and the number of messages read. The top-level
//! records are walked here with every length checked against the bytes there are; each chunk
//! goes through mcap's sans-io reader with a record length limit of the chunk's own
//! uncompressed size (at most 256 MiB), so no corrupt length makes the reader reserve more. Writing is chunked, compressed
//! (zstd by default), indexed and gives each ROS 2 channel its `ros2msg` schema; every
//! finished chunk goes straight to the file, so a crash loses at most the chunk being filled.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::wire::{CDR_ENCODING, ROS2MSG_SCHEMA_ENCODING, RosMessage};

mod stream;
pub use stream::{LogPlan, OrderedMessages};

/// Why a log cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The file cannot be opened, read or written.
    #[error("{path}: {cause}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        cause: std::io::Error,
    },
    /// The file ends before its footer: a recording that was not finished (a crash) or a
    /// truncated copy; everything up to the last whole record (chunk) was read.
    #[error(
        "{path}: not a finished MCAP file: it ends inside or before the record at byte {offset} \
         (no footer and end magic); read {messages_read} messages before it"
    )]
    Unfinished {
        /// The file.
        path: PathBuf,
        /// Byte offset of the first record that is not whole.
        offset: u64,
        /// Messages read.
        messages_read: u64,
    },
    /// A record is malformed: bad magic, a record that does not parse, a chunk whose CRC or
    /// compression is wrong, a message on an unknown channel.
    #[error("{path}: damaged MCAP at byte {offset} after {messages_read} messages: {what}")]
    Damaged {
        /// The file.
        path: PathBuf,
        /// Byte offset of the record (for a record inside a chunk: of the chunk).
        offset: u64,
        /// Messages read before the damage.
        messages_read: u64,
        /// What is wrong.
        what: String,
    },
    /// A chunk claims an uncompressed size that cannot be true; the mcap crate would try to
    /// allocate it (and abort the process), so the file is read only up to that chunk.
    #[error(
        "{path}: chunk at byte {offset} claims {uncompressed_size} B uncompressed from {stored_size} B stored; \
         read up to it ({messages_read} messages)"
    )]
    ImplausibleChunk {
        /// The file.
        path: PathBuf,
        /// Byte offset of the chunk record.
        offset: usize,
        /// The size the chunk header claims.
        uncompressed_size: u64,
        /// The bytes it actually stores.
        stored_size: u64,
        /// Messages read before it.
        messages_read: u64,
    },
    /// Writing failed.
    #[error("{path}: writing MCAP: {cause}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The cause.
        cause: mcap::McapError,
    },
}

/// One channel of a log, as `chiro info` shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelSummary {
    /// The channel id.
    pub id: u16,
    /// The topic.
    pub topic: String,
    /// The message encoding (`cdr`, `ros1`, `json`, `ubx`).
    pub message_encoding: String,
    /// The schema name, if any.
    pub schema_name: Option<String>,
    /// The schema encoding, if any.
    pub schema_encoding: Option<String>,
    /// Messages read.
    pub message_count: u64,
    /// First log time, ns.
    pub first_log_time_ns: Option<u64>,
    /// Last log time, ns.
    pub last_log_time_ns: Option<u64>,
    /// Payload bytes.
    pub payload_bytes: u64,
}

impl ChannelSummary {
    /// Mean message rate over the channel's own time span (None with fewer than two messages).
    pub fn rate_hz(&self) -> Option<f64> {
        let (a, b) = (self.first_log_time_ns?, self.last_log_time_ns?);
        (self.message_count > 1 && b > a).then(|| (self.message_count - 1) as f64 / ((b - a) as f64 * 1e-9))
    }
}

/// What a scan of a log found.
#[derive(Debug)]
pub struct LogSummary {
    /// The file.
    pub path: PathBuf,
    /// File size.
    pub file_bytes: u64,
    /// The header's profile (`ros2`, `ros1`, ...), when the header could be read.
    pub profile: Option<String>,
    /// The header's library string.
    pub library: Option<String>,
    /// Channels by id (only those seen before any damage).
    pub channels: BTreeMap<u16, ChannelSummary>,
    /// Messages read.
    pub message_count: u64,
    /// Earliest log time, ns.
    pub start_ns: Option<u64>,
    /// Latest log time, ns.
    pub end_ns: Option<u64>,
    /// Chunks and their compressions (`zstd`, `lz4`, `` for none), counted from the summary
    /// section when there is one.
    pub chunk_compressions: BTreeMap<String, u64>,
    /// Whether the file has a summary section, and its message count when it has statistics.
    pub summary_message_count: Option<Option<u64>>,
    /// The damage that stopped the scan, if any.
    pub damage: Option<LogError>,
}

/// Scans `path`. An unreadable file is an error; a damaged one gives a partial summary with
/// [`LogSummary::damage`] set.
pub fn summarize(path: &Path) -> Result<LogSummary, LogError> {
    let file_bytes = std::fs::metadata(path).map_err(|cause| LogError::Io { path: path.to_owned(), cause })?.len();
    let mut summary = Summarizer::default();
    let scan = scan_file(path, |id, ch, t, data| summary.add(id, ch, t, data));
    Ok(summary.finish(path, file_bytes, scan))
}

/// Largest uncompressed chunk accepted, bytes. Recorders (ours: 1 MiB) write far smaller ones.
const MAX_CHUNK_UNCOMPRESSED: u64 = 256 << 20;

/// MCAP opcodes the scan handles.
mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const STATISTICS: u8 = 0x0b;
    pub const DATA_END: u8 = 0x0f;
}

/// CRC-32 (IEEE, as MCAP's CRCs), table driven.
fn crc32(bytes: &[u8]) -> u32 {
    !crc32_update(!0u32, bytes)
}

/// The CRC-32 register after `bytes`, from `c` (start with `!0`, finish with `!`).
fn crc32_update(c: u32, bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    let mut c = c;
    for &b in bytes {
        c = TABLE[usize::from((c as u8) ^ b)] ^ (c >> 8);
    }
    c
}

/// Where the scanner's bytes come from: a whole buffer ([`SliceSource`]), or a file read one
/// top-level record at a time ([`FileSource`], so memory stays at one chunk). Records are asked
/// for in file order.
trait Source<'a> {
    /// Whether the bytes start with the MCAP magic.
    fn starts_with_magic(&mut self) -> Result<bool, LogError>;
    /// The whole record at `at` (opcode, length, body); `None` if the bytes end inside it.
    fn record(&mut self, at: usize) -> Result<Option<std::borrow::Cow<'a, [u8]>>, LogError>;
    /// CRC-32 of the bytes before `at`, the start of the record last returned.
    fn crc_before(&mut self, at: usize) -> u32;
    /// CRC-32 of `from..to`; `None` if out of range.
    fn crc_of(&mut self, from: usize, to: usize) -> Result<Option<u32>, LogError>;
    /// Whether the bytes from `at` are exactly `magic` and nothing after it.
    fn is_end_magic(&mut self, at: usize, magic: &[u8]) -> Result<bool, LogError>;
}

/// A log in memory.
struct SliceSource<'a>(&'a [u8]);

impl<'a> Source<'a> for SliceSource<'a> {
    fn starts_with_magic(&mut self) -> Result<bool, LogError> {
        Ok(self.0.starts_with(mcap::MAGIC))
    }
    fn record(&mut self, at: usize) -> Result<Option<std::borrow::Cow<'a, [u8]>>, LogError> {
        let buf = self.0;
        let Some(len) = buf.get(at + 1..at + 9).and_then(|b| b.try_into().ok()).map(u64::from_le_bytes) else {
            return Ok(None);
        };
        let end = usize::try_from(len).ok().and_then(|l| l.checked_add(at + 9)).filter(|&e| e <= buf.len());
        Ok(end.and_then(|end| buf.get(at..end)).map(std::borrow::Cow::Borrowed))
    }
    fn crc_before(&mut self, at: usize) -> u32 {
        crc32(self.0.get(..at).unwrap_or(self.0))
    }
    fn crc_of(&mut self, from: usize, to: usize) -> Result<Option<u32>, LogError> {
        Ok(self.0.get(from..to).map(crc32))
    }
    fn is_end_magic(&mut self, at: usize, magic: &[u8]) -> Result<bool, LogError> {
        Ok(self.0.get(at..) == Some(magic))
    }
}

/// A log file read record by record; a running CRC covers what was read.
struct FileSource {
    file: std::io::BufReader<File>,
    path: PathBuf,
    /// Bytes consumed from the start.
    pos: usize,
    /// CRC register of the bytes before the record last returned, and that record's start.
    crc: u32,
    crc_at: usize,
    /// The bytes of the record last returned (added to the CRC when the next one is asked for).
    last: Vec<u8>,
    /// Set by the reader's owner to end the scan early (an [`OrderedMessages`] dropped).
    cancel: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl FileSource {
    fn open(path: &Path) -> Result<Self, LogError> {
        let file = File::open(path).map_err(|cause| LogError::Io { path: path.to_owned(), cause })?;
        Ok(FileSource {
            file: std::io::BufReader::with_capacity(1 << 16, file),
            path: path.to_owned(),
            pos: 0,
            crc: !0,
            crc_at: 0,
            last: Vec::new(),
            cancel: None,
        })
    }

    fn io(&self, cause: std::io::Error) -> LogError {
        LogError::Io { path: self.path.clone(), cause }
    }

    /// Reads up to `buf.len()` bytes; how many there were (fewer only at the end).
    fn read_up_to(&mut self, buf: &mut [u8]) -> Result<usize, LogError> {
        use std::io::Read;
        let mut n = 0;
        while n < buf.len() {
            match self.file.read(&mut buf[n..]) {
                Ok(0) => break,
                Ok(k) => n += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io(e)),
            }
        }
        self.pos += n;
        Ok(n)
    }
}

impl Source<'static> for FileSource {
    fn starts_with_magic(&mut self) -> Result<bool, LogError> {
        let mut m = vec![0u8; mcap::MAGIC.len()];
        let n = self.read_up_to(&mut m)?;
        self.crc = crc32_update(self.crc, &m[..n]);
        self.crc_at = n;
        Ok(n == m.len() && m == mcap::MAGIC)
    }
    fn record(&mut self, at: usize) -> Result<Option<std::borrow::Cow<'static, [u8]>>, LogError> {
        if at != self.pos {
            return Ok(None);
        }
        if self.cancel.as_ref().is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed)) {
            let cause = std::io::Error::new(std::io::ErrorKind::Interrupted, "reading cancelled");
            return Err(self.io(cause));
        }
        self.crc = crc32_update(self.crc, &std::mem::take(&mut self.last));
        self.crc_at = at;
        let mut head = [0u8; 9];
        if self.read_up_to(&mut head)? < head.len() {
            return Ok(None);
        }
        let len = u64::from_le_bytes([head[1], head[2], head[3], head[4], head[5], head[6], head[7], head[8]]);
        // A length past the file's end means an unfinished file, not an allocation to try.
        let left = self.file.get_ref().metadata().map_err(|e| self.io(e))?.len().saturating_sub(self.pos as u64);
        let Some(len) = usize::try_from(len).ok().filter(|&l| l as u64 <= left) else { return Ok(None) };
        let mut rec = vec![0u8; 9 + len];
        rec[..9].copy_from_slice(&head);
        if self.read_up_to(&mut rec[9..])? < len {
            return Ok(None);
        }
        self.last.clone_from(&rec);
        Ok(Some(std::borrow::Cow::Owned(rec)))
    }
    fn crc_before(&mut self, at: usize) -> u32 {
        if at == self.crc_at { !self.crc } else { 0 }
    }
    fn crc_of(&mut self, from: usize, to: usize) -> Result<Option<u32>, LogError> {
        use std::io::{Read, Seek, SeekFrom};
        if from > to {
            return Ok(None);
        }
        let f = self.file.get_mut();
        f.seek(SeekFrom::Start(from as u64)).map_err(|e| LogError::Io { path: self.path.clone(), cause: e })?;
        let mut c = !0u32;
        let mut left = to - from;
        let mut buf = vec![0u8; 1 << 16];
        while left > 0 {
            let n = left.min(buf.len());
            if f.read_exact(&mut buf[..n]).is_err() {
                return Ok(None);
            }
            c = crc32_update(c, &buf[..n]);
            left -= n;
        }
        // Back to where the scan was, through the reader so its buffer is dropped.
        self.file.seek(SeekFrom::Start(self.pos as u64)).map_err(|e| self.io(e))?;
        Ok(Some(!c))
    }
    fn is_end_magic(&mut self, at: usize, magic: &[u8]) -> Result<bool, LogError> {
        if at != self.pos {
            return Ok(false);
        }
        let mut m = vec![0u8; magic.len() + 1];
        let n = self.read_up_to(&mut m)?;
        Ok(n == magic.len() && &m[..n] == magic)
    }
}

/// A schema as the scan links it to channels.
#[derive(Debug, Clone, PartialEq)]
struct ScanSchema {
    name: String,
    encoding: String,
    data: std::sync::Arc<[u8]>,
}

/// A channel as the scan links it to messages.
#[derive(Debug, Clone, PartialEq)]
struct ScanChannel {
    topic: String,
    message_encoding: String,
    schema: Option<std::sync::Arc<ScanSchema>>,
}

/// What a scan of the record framing found besides the messages.
#[derive(Debug, Default)]
struct Scan {
    profile: Option<String>,
    library: Option<String>,
    messages_read: u64,
    chunk_compressions: BTreeMap<String, u64>,
    /// Set when a footer was reached: whether the file has a summary section, and the
    /// message count of its statistics record when it has one.
    summary_message_count: Option<Option<u64>>,
    damage: Option<LogError>,
}

/// The scanner: walks the top-level records itself with every length checked against the
/// bytes there are, and opens each chunk with mcap's sans-io reader limited to the chunk's own
/// uncompressed size (so no corrupt length can make it reserve more than that).
struct Scanner<'a, F, S> {
    source: S,
    path: &'a Path,
    schemas: BTreeMap<u16, std::sync::Arc<ScanSchema>>,
    channels: BTreeMap<u16, ScanChannel>,
    scan: Scan,
    on_message: F,
}

impl<'a, 'b, F: FnMut(u16, &ScanChannel, u64, &[u8]), S: Source<'b>> Scanner<'a, F, S> {
    fn damaged(&self, offset: usize, what: impl Into<String>) -> LogError {
        LogError::Damaged {
            path: self.path.to_owned(),
            offset: offset as u64,
            messages_read: self.scan.messages_read,
            what: what.into(),
        }
    }

    /// One record's body (schema, channel or message; others are skipped). `offset` names the
    /// record (or its chunk) in errors.
    fn record(&mut self, opcode: u8, body: &[u8], offset: usize) -> Result<(), LogError> {
        if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
            return Ok(());
        }
        let rec = mcap::parse_record(opcode, body)
            .map_err(|e| self.damaged(offset, format!("record 0x{opcode:02x}: {e}")))?;
        match rec {
            mcap::records::Record::Schema { header, data } => {
                if header.id == 0 {
                    return Err(self.damaged(offset, "schema with the reserved id 0"));
                }
                let s = ScanSchema { name: header.name, encoding: header.encoding, data: data.as_ref().into() };
                match self.schemas.get(&header.id) {
                    Some(old) if **old != s => {
                        return Err(self.damaged(offset, format!("schema {} redefined differently", header.id)));
                    }
                    Some(_) => {}
                    None => {
                        self.schemas.insert(header.id, std::sync::Arc::new(s));
                    }
                }
            }
            mcap::records::Record::Channel(c) => {
                let schema =
                    match c.schema_id {
                        0 => None,
                        id => Some(self.schemas.get(&id).cloned().ok_or_else(|| {
                            self.damaged(offset, format!("channel {} names unknown schema {id}", c.id))
                        })?),
                    };
                let ch = ScanChannel { topic: c.topic, message_encoding: c.message_encoding, schema };
                match self.channels.get(&c.id) {
                    Some(old) if *old != ch => {
                        return Err(self.damaged(offset, format!("channel {} redefined differently", c.id)));
                    }
                    Some(_) => {}
                    None => {
                        self.channels.insert(c.id, ch);
                    }
                }
            }
            mcap::records::Record::Message { header, data } => {
                let Some(ch) = self.channels.get(&header.channel_id) else {
                    return Err(self.damaged(offset, format!("message on unknown channel {}", header.channel_id)));
                };
                (self.on_message)(header.channel_id, ch, header.log_time, &data);
                self.scan.messages_read += 1;
            }
            _ => {}
        }
        Ok(())
    }

    /// One chunk record (`record` is the whole record, opcode and length included).
    fn chunk(&mut self, record: &[u8], body: &[u8], offset: usize) -> Result<(), LogError> {
        let (uncompressed_size, compression, stored) = match mcap::parse_record(op::CHUNK, body) {
            Ok(mcap::records::Record::Chunk { header, data }) => {
                (header.uncompressed_size, header.compression, data.len() as u64)
            }
            Ok(_) => return Err(self.damaged(offset, "chunk record did not parse as a chunk")),
            Err(e) => return Err(self.damaged(offset, format!("chunk header: {e}"))),
        };
        if uncompressed_size > MAX_CHUNK_UNCOMPRESSED || (compression.is_empty() && uncompressed_size != stored) {
            return Err(LogError::ImplausibleChunk {
                path: self.path.to_owned(),
                offset,
                uncompressed_size,
                stored_size: stored,
                messages_read: self.scan.messages_read,
            });
        }
        let limit = usize::try_from(uncompressed_size.max(stored)).unwrap_or(usize::MAX);
        let mut reader = mcap::sans_io::LinearReader::new_with_options(
            mcap::sans_io::LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_skip_end_magic(true)
                .with_prevalidate_chunk_crcs(true)
                .with_record_length_limit(limit),
        );
        let mut rest = record;
        let mut records = Vec::new();
        while let Some(event) = reader.next_event() {
            match event {
                Ok(mcap::sans_io::LinearReadEvent::ReadRequest(n)) => {
                    let (now, later) = rest.split_at(n.min(rest.len()));
                    reader.insert(now.len()).copy_from_slice(now);
                    reader.notify_read(now.len());
                    rest = later;
                }
                Ok(mcap::sans_io::LinearReadEvent::Record { data, opcode }) => records.push((opcode, data.to_vec())),
                Err(e) => {
                    // Records before the damage are kept (the chunk CRC, when set, was checked
                    // before any of them came out).
                    for (opcode, data) in std::mem::take(&mut records) {
                        self.record(opcode, &data, offset)?;
                    }
                    return Err(self.damaged(offset, format!("chunk: {e}")));
                }
            }
            for (opcode, data) in std::mem::take(&mut records) {
                self.record(opcode, &data, offset)?;
            }
        }
        *self.scan.chunk_compressions.entry(compression).or_insert(0) += 1;
        Ok(())
    }

    fn run(mut self) -> Scan {
        if let Err(e) = self.walk() {
            self.scan.damage = Some(e);
        }
        self.scan
    }

    fn walk(&mut self) -> Result<(), LogError> {
        let magic = mcap::MAGIC;
        if !self.source.starts_with_magic()? {
            return Err(self.damaged(0, "no MCAP magic at the start (not an MCAP file)"));
        }
        let mut at = magic.len();
        let mut in_summary = false;
        let mut first = true;
        let mut statistics = None;
        loop {
            let unfinished = |s: &Self| LogError::Unfinished {
                path: s.path.to_owned(),
                offset: at as u64,
                messages_read: s.scan.messages_read,
            };
            let Some(rec) = self.source.record(at)? else {
                return Err(unfinished(self));
            };
            let (record, end) = (&rec[..], at + rec.len());
            let (Some(&opcode), Some(body)) = (record.first(), record.get(9..)) else {
                return Err(unfinished(self));
            };
            if first && opcode != op::HEADER {
                return Err(self.damaged(at, format!("first record is 0x{opcode:02x}, not a header")));
            }
            match opcode {
                op::HEADER if first => match mcap::parse_record(opcode, body) {
                    Ok(mcap::records::Record::Header(h)) => {
                        self.scan.profile = Some(h.profile);
                        self.scan.library = Some(h.library);
                    }
                    _ => return Err(self.damaged(at, "header record does not parse")),
                },
                op::FOOTER => {
                    let footer = match mcap::parse_record(opcode, body) {
                        Ok(mcap::records::Record::Footer(f)) => f,
                        _ => return Err(self.damaged(at, "footer record does not parse")),
                    };
                    if !self.source.is_end_magic(end, magic)? {
                        return Err(self.damaged(end, "no end magic after the footer"));
                    }
                    if footer.summary_crc != 0 {
                        // From the summary start through the footer's fields before the CRC.
                        let from = usize::try_from(footer.summary_start).ok().filter(|&f| f > 0 && f <= at);
                        let calculated = self.source.crc_of(from.unwrap_or(at), end - 4)?;
                        if calculated != Some(footer.summary_crc) {
                            return Err(self.damaged(at, "summary section CRC differs from the footer's"));
                        }
                    }
                    self.scan.summary_message_count = (footer.summary_start != 0).then_some(statistics);
                    return Ok(());
                }
                op::DATA_END => {
                    // The CRC of everything before this record (0: not computed).
                    let saved = body.get(..4).and_then(|b| b.try_into().ok()).map_or(0, u32::from_le_bytes);
                    if saved != 0 {
                        let calculated = self.source.crc_before(at);
                        if calculated != saved {
                            return Err(self.damaged(
                                at,
                                format!("data section CRC {calculated:08x} differs from the saved {saved:08x}"),
                            ));
                        }
                    }
                    in_summary = true;
                }
                op::STATISTICS if in_summary => {
                    if let Ok(mcap::records::Record::Statistics(s)) = mcap::parse_record(opcode, body) {
                        statistics = Some(s.message_count);
                    }
                }
                op::CHUNK if !in_summary => self.chunk(record, body, at)?,
                op::MESSAGE if in_summary => return Err(self.damaged(at, "message in the summary section")),
                _ => self.record(opcode, body, at)?,
            }
            first = false;
            at = end;
        }
    }
}

/// Scans MCAP bytes, calling `on_message` for every message before the first damage.
fn scan_bytes(buf: &[u8], path: &Path, on_message: impl FnMut(u16, &ScanChannel, u64, &[u8])) -> Scan {
    scan_source(SliceSource(buf), path, on_message)
}

fn scan_source<'b>(
    source: impl Source<'b>,
    path: &Path,
    on_message: impl FnMut(u16, &ScanChannel, u64, &[u8]),
) -> Scan {
    Scanner { source, path, schemas: BTreeMap::new(), channels: BTreeMap::new(), scan: Scan::default(), on_message }
        .run()
}

/// Scans the file at `path` one top-level record (chunk) at a time, calling `on_message` for
/// every message before the first damage: memory stays at one chunk whatever the file's size.
fn scan_file(path: &Path, on_message: impl FnMut(u16, &ScanChannel, u64, &[u8])) -> Scan {
    scan_file_until(path, None, on_message)
}

/// [`scan_file`] that ends (with an `Interrupted` I/O error) once `cancel` is set.
fn scan_file_until(
    path: &Path,
    cancel: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    on_message: impl FnMut(u16, &ScanChannel, u64, &[u8]),
) -> Scan {
    match FileSource::open(path) {
        Ok(mut source) => {
            source.cancel = cancel;
            scan_source(source, path, on_message)
        }
        Err(e) => Scan { damage: Some(e), ..Scan::default() },
    }
}

/// Scans MCAP bytes (`path` names them in errors).
pub fn summarize_bytes(buf: &[u8], path: &Path) -> LogSummary {
    let mut summary = Summarizer::default();
    let scan = scan_bytes(buf, path, |id, ch, t, data| summary.add(id, ch, t, data));
    summary.finish(path, buf.len() as u64, scan)
}

/// The per-channel counts of a scan.
#[derive(Default)]
struct Summarizer {
    channels: BTreeMap<u16, ChannelSummary>,
    start_ns: Option<u64>,
    end_ns: Option<u64>,
}

impl Summarizer {
    fn add(&mut self, id: u16, ch: &ScanChannel, t: u64, data: &[u8]) {
        let entry = self.channels.entry(id).or_insert_with(|| ChannelSummary {
            id,
            topic: ch.topic.clone(),
            message_encoding: ch.message_encoding.clone(),
            schema_name: ch.schema.as_ref().map(|x| x.name.clone()),
            schema_encoding: ch.schema.as_ref().map(|x| x.encoding.clone()),
            message_count: 0,
            first_log_time_ns: None,
            last_log_time_ns: None,
            payload_bytes: 0,
        });
        entry.message_count += 1;
        entry.payload_bytes += data.len() as u64;
        entry.first_log_time_ns = Some(entry.first_log_time_ns.map_or(t, |x| x.min(t)));
        entry.last_log_time_ns = Some(entry.last_log_time_ns.map_or(t, |x| x.max(t)));
        self.start_ns = Some(self.start_ns.map_or(t, |x| x.min(t)));
        self.end_ns = Some(self.end_ns.map_or(t, |x| x.max(t)));
    }

    fn finish(self, path: &Path, file_bytes: u64, scan: Scan) -> LogSummary {
        LogSummary {
            path: path.to_owned(),
            file_bytes,
            profile: scan.profile,
            library: scan.library,
            channels: self.channels,
            message_count: scan.messages_read,
            start_ns: self.start_ns,
            end_ns: self.end_ns,
            chunk_compressions: scan.chunk_compressions,
            summary_message_count: scan.summary_message_count,
            damage: scan.damage,
        }
    }
}

impl std::fmt::Display for LogSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "file:      {} ({} bytes)", self.path.display(), self.file_bytes)?;
        if let Some(p) = &self.profile {
            writeln!(f, "profile:   {}", if p.is_empty() { "(none)" } else { p })?;
        }
        if let Some(l) = &self.library {
            writeln!(f, "library:   {l}")?;
        }
        writeln!(f, "messages:  {}", self.message_count)?;
        match (self.start_ns, self.end_ns) {
            (Some(a), Some(b)) => {
                let iso = |t: u64| chiro_types::Stamp::from_nanos(i64::try_from(t).unwrap_or(i64::MAX)).to_iso8601();
                writeln!(f, "start:     {} ({:.9} s)", iso(a), a as f64 * 1e-9)?;
                writeln!(f, "end:       {} ({:.9} s)", iso(b), b as f64 * 1e-9)?;
                writeln!(f, "duration:  {:.3} s", (b - a) as f64 * 1e-9)?;
            }
            _ => writeln!(f, "time:      (no messages)")?,
        }
        match self.summary_message_count {
            Some(Some(n)) => writeln!(f, "summary:   yes, statistics say {n} messages")?,
            Some(None) => writeln!(f, "summary:   yes, without statistics")?,
            None if self.damage.is_none() => writeln!(f, "summary:   none (scanned the data section)")?,
            None => {}
        }
        if !self.chunk_compressions.is_empty() {
            let parts: Vec<String> = self
                .chunk_compressions
                .iter()
                .map(|(c, n)| format!("{n} {}", if c.is_empty() { "uncompressed" } else { c }))
                .collect();
            writeln!(f, "chunks:    {}", parts.join(", "))?;
        }
        writeln!(f, "channels:  {}", self.channels.len())?;
        let width = self.channels.values().map(|c| c.topic.len()).max().unwrap_or(5).max(5);
        for c in self.channels.values() {
            let rate = c.rate_hz().map_or_else(|| "-".to_owned(), |r| format!("{r:.2} Hz"));
            let schema = match (&c.schema_name, &c.schema_encoding) {
                (Some(n), Some(e)) => format!("{n} [{e}]"),
                _ => "(no schema)".to_owned(),
            };
            writeln!(
                f,
                "  ({:>3}) {:<width$}  {:>7} msgs  {:>12}  {} {}",
                c.id, c.topic, c.message_count, rate, c.message_encoding, schema
            )?;
        }
        if self.damage.is_some() {
            writeln!(f, "damaged:   yes, the summary covers what was read before the damage")?;
        }
        Ok(())
    }
}

/// How a log is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// zstd (default).
    Zstd,
    /// lz4.
    Lz4,
    /// None.
    None,
}

/// Uncompressed bytes after which a chunk is finished and written out: the most a crash loses.
pub const DEFAULT_CHUNK_BYTES: u64 = 1024 * 1024;

/// The channel metadata key rosbag2 keeps a topic's QoS under (`ros2 bag play` offers it).
pub const OFFERED_QOS_PROFILES: &str = "offered_qos_profiles";

/// rosbag2's YAML of one QoS profile (the integer form every rosbag2 since Humble reads:
/// history 1 keep-last / 3 system default, reliability 1 reliable, durability 1
/// transient-local / 2 volatile, liveliness 1 automatic, durations "infinite").
macro_rules! qos_yaml {
    ($history:literal, $depth:literal, $durability:literal) => {
        concat!(
            "- history: ", $history, "\n  depth: ", $depth, "\n  reliability: 1\n  durability: ", $durability,
            "\n  deadline:\n    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n    nsec: 854775807",
            "\n  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807",
            "\n  avoid_ros_namespace_conventions: false\n"
        )
    };
}

/// The QoS a chiro log offers a ROS 2 channel: reliable and volatile (what `ros2 bag record`
/// saves for sensor and result topics), and `/tf_static` transient-local with a depth of 1, as
/// tf2's static broadcaster offers it, so that `ros2 bag play` latches it for tf2's listeners.
fn offered_qos(topic: &str) -> &'static str {
    if topic == "/tf_static" { qos_yaml!(1, 1, 1) } else { qos_yaml!(3, 0, 2) }
}

/// Writes a chiro MCAP log: chunked, compressed, indexed, with schemas.
pub struct LogWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    channels: BTreeMap<String, u16>,
    sequence: BTreeMap<u16, u32>,
    /// Uncompressed bytes after which a chunk is finished and pushed to the file.
    chunk_bytes: u64,
    /// Message record bytes in the open chunk.
    chunk_used: u64,
}

impl std::fmt::Debug for LogWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogWriter").field("path", &self.path).field("channels", &self.channels).finish()
    }
}

impl LogWriter {
    /// Creates `path` with the `ros2` profile, zstd chunks of [`DEFAULT_CHUNK_BYTES`].
    pub fn create(path: &Path) -> Result<Self, LogError> {
        Self::create_with(path, Compression::Zstd, DEFAULT_CHUNK_BYTES)
    }

    /// Creates `path` with a compression and chunk size.
    pub fn create_with(path: &Path, compression: Compression, chunk_bytes: u64) -> Result<Self, LogError> {
        let file = File::create(path).map_err(|cause| LogError::Io { path: path.to_owned(), cause })?;
        let compression = match compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        };
        let options = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("chiro-", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            // Chunks are cut here (see `write`), not by mcap: its writer leaves a finished chunk
            // in the BufWriter, where a crash would lose it.
            .chunk_size(None)
            // One compression thread: identical bytes on every machine (lock-step replay).
            .compression_threads(0);
        let writer =
            options.create(BufWriter::new(file)).map_err(|cause| LogError::Write { path: path.to_owned(), cause })?;
        Ok(LogWriter {
            path: path.to_owned(),
            writer,
            channels: BTreeMap::new(),
            sequence: BTreeMap::new(),
            chunk_bytes: chunk_bytes.max(1),
            chunk_used: 0,
        })
    }

    fn err(&self, cause: mcap::McapError) -> LogError {
        LogError::Write { path: self.path.clone(), cause }
    }

    /// The channel id of `topic`, created on first use with this schema and encoding.
    pub fn channel(
        &mut self,
        topic: &str,
        message_encoding: &str,
        schema: Option<(&str, &str, &[u8])>,
    ) -> Result<u16, LogError> {
        if let Some(id) = self.channels.get(topic) {
            return Ok(*id);
        }
        let schema_id = match schema {
            Some((name, encoding, data)) => self.writer.add_schema(name, encoding, data).map_err(|e| self.err(e))?,
            None => 0,
        };
        let mut metadata = BTreeMap::new();
        if message_encoding == CDR_ENCODING {
            metadata.insert(OFFERED_QOS_PROFILES.to_owned(), offered_qos(topic).to_owned());
        }
        let id = self.writer.add_channel(schema_id, topic, message_encoding, &metadata).map_err(|e| self.err(e))?;
        self.channels.insert(topic.to_owned(), id);
        Ok(id)
    }

    /// The channel of a ROS 2 message type (CDR with its ros2msg schema).
    pub fn ros_channel<'a, M: RosMessage<'a>>(&mut self, topic: &str) -> Result<u16, LogError> {
        self.channel(topic, CDR_ENCODING, Some((M::TYPE_NAME, ROS2MSG_SCHEMA_ENCODING, M::SCHEMA.as_bytes())))
    }

    /// Writes one message. `log_time_ns` is also the publish time. When the message would take
    /// the open chunk past the chunk size, that chunk is finished and written to the file first
    /// (so a crash loses at most the chunk being filled).
    pub fn write(&mut self, channel_id: u16, log_time_ns: u64, data: &[u8]) -> Result<(), LogError> {
        // Opcode and length, then channel id, sequence and the two times.
        let record_bytes = 9 + 22 + data.len() as u64;
        if self.chunk_used > 0 && self.chunk_used + record_bytes > self.chunk_bytes {
            self.flush()?;
        }
        self.chunk_used += record_bytes;
        let seq = self.sequence.entry(channel_id).or_insert(0);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: *seq,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        *seq = seq.wrapping_add(1);
        self.writer.write_to_known_channel(&header, data).map_err(|e| self.err(e))
    }

    /// Encodes and writes a ROS 2 message on `topic`.
    pub fn write_ros<'a, M: RosMessage<'a>>(&mut self, topic: &str, log_time_ns: u64, msg: &M) -> Result<(), LogError> {
        let id = self.ros_channel::<M>(topic)?;
        self.write(id, log_time_ns, &crate::wire::encode(msg))
    }

    /// Writes an attachment (a whole file: a scene graph, a mesh) recorded at `log_time_ns`,
    /// which is also its create time so that the same input gives the same bytes. Finishes the
    /// open chunk first.
    pub fn attach(&mut self, name: &str, media_type: &str, log_time_ns: u64, bytes: &[u8]) -> Result<(), LogError> {
        let attachment = mcap::Attachment {
            log_time: log_time_ns,
            create_time: log_time_ns,
            name: name.to_owned(),
            media_type: media_type.to_owned(),
            data: std::borrow::Cow::Borrowed(bytes),
        };
        self.writer.attach(&attachment).map_err(|e| self.err(e))?;
        // mcap finishes the open chunk before an attachment: the next chunk starts empty.
        self.chunk_used = 0;
        Ok(())
    }

    /// Finishes the open chunk and pushes it to the file (what a crash after this keeps).
    pub fn flush(&mut self) -> Result<(), LogError> {
        self.chunk_used = 0;
        self.writer.flush().map_err(|e| self.err(e))
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<(), LogError> {
        self.writer.finish().map_err(|e| self.err(e))?;
        let path = self.path.clone();
        let mut inner = self.writer.into_inner();
        inner.flush().map_err(|cause| LogError::Io { path: path.clone(), cause })?;
        let file = inner.get_mut();
        file.sync_all().map_err(|cause| LogError::Io { path, cause })
    }
}

/// One message read from a log.
#[derive(Debug, Clone)]
pub struct LogMessage {
    /// The topic.
    pub topic: String,
    /// The schema name (`sensor_msgs/msg/Image`), if any.
    pub schema_name: Option<String>,
    /// The schema encoding.
    pub schema_encoding: Option<String>,
    /// The schema bytes.
    pub schema_data: Option<std::sync::Arc<[u8]>>,
    /// The message encoding.
    pub message_encoding: String,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// The payload.
    pub data: Vec<u8>,
}

impl LogMessage {
    /// A message of channel `ch` read by the scan (its bytes copied out of the chunk).
    fn of(ch: &ScanChannel, log_time_ns: u64, data: &[u8]) -> Self {
        let schema = ch.schema.as_ref();
        LogMessage {
            topic: ch.topic.clone(),
            schema_name: schema.map(|s| s.name.clone()),
            schema_encoding: schema.map(|s| s.encoding.clone()),
            schema_data: schema.map(|s| s.data.clone()),
            message_encoding: ch.message_encoding.clone(),
            log_time_ns,
            data: data.to_vec(),
        }
    }
}

/// Reads all messages of a log in file order. Damage (an unfinished file included) stops the
/// read with an error that says where and how many messages came before it.
pub fn read_messages(path: &Path) -> Result<Vec<LogMessage>, LogError> {
    let mut out = Vec::new();
    let scan = scan_file(path, |_, ch, t, data| out.push(LogMessage::of(ch, t, data)));
    match scan.damage {
        Some(e) => Err(e),
        None => Ok(out),
    }
}

/// The MCAP file of an input path: the path itself, or for a rosbag2 directory (what
/// `ros2 bag record -s mcap` writes: `metadata.yaml` beside the `.mcap`) its one MCAP file, as
/// `metadata.yaml`'s `relative_file_paths` names it (or the directory's only `.mcap` without
/// one). A bag split into several files is refused, naming them.
pub fn resolve_input(path: &Path) -> Result<PathBuf, LogError> {
    if !path.is_dir() {
        return Ok(path.to_owned());
    }
    let io = |cause| LogError::Io { path: path.to_owned(), cause };
    let not_a_bag = |what: String| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("not a rosbag2 directory of one MCAP file: {what}"),
        ))
    };
    let mut files: Vec<PathBuf> = match std::fs::read_to_string(path.join("metadata.yaml")) {
        Ok(yaml) => bag_files(&yaml).into_iter().map(|f| path.join(f)).collect(),
        Err(_) => {
            let mut v: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(io)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                .collect();
            v.sort();
            v
        }
    };
    match files.len() {
        1 => Ok(files.remove(0)),
        0 => Err(not_a_bag("no .mcap file in it (nor in its metadata.yaml)".into())),
        n => Err(not_a_bag(format!(
            "{n} files ({}); pass one of them",
            files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ")
        ))),
    }
}

/// The `relative_file_paths` entries of a rosbag2 `metadata.yaml` (the list under that key,
/// one `- name` a line).
fn bag_files(yaml: &str) -> Vec<String> {
    let mut files = Vec::new();
    let mut inside = false;
    for line in yaml.lines() {
        let t = line.trim();
        if t.starts_with("relative_file_paths:") {
            inside = true;
        } else if inside {
            match t.strip_prefix("- ") {
                Some(f) => files.push(f.trim().trim_matches(['"', '\'']).to_owned()),
                None => break,
            }
        }
    }
    files
}

/// The payload of the first message on `topic` in file order (`None` if it has none); damage
/// before it is an error.
pub fn first_message(path: &Path, topic: &str) -> Result<Option<Vec<u8>>, LogError> {
    let mut first = None;
    let scan = scan_file(path, |_, ch, _, data| {
        if first.is_none() && ch.topic == topic {
            first = Some(data.to_vec());
        }
    });
    match (first, scan.damage) {
        (Some(data), _) => Ok(Some(data)),
        (None, Some(e)) => Err(e),
        (None, None) => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    /// ROS 2 channels carry rosbag2's QoS metadata; `/tf_static` is transient-local.
    #[test]
    fn ros_channels_offer_their_qos() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("q.mcap");
        let mut w = super::LogWriter::create(&path).unwrap();
        for topic in ["/tf_static", "/imu"] {
            let id = w.channel(topic, super::CDR_ENCODING, None).unwrap();
            w.write(id, 1, &[0, 1, 0, 0]).unwrap();
        }
        let json = w.channel("/chiro/diagnostics", "json", None).unwrap();
        w.write(json, 1, b"{}").unwrap();
        w.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let qos = |topic: &str| {
            let c = summary.channels.values().find(|c| c.topic == topic).unwrap();
            c.metadata.get(super::OFFERED_QOS_PROFILES).cloned()
        };
        let tf = qos("/tf_static").unwrap();
        assert!(tf.contains("durability: 1") && tf.contains("depth: 1"), "{tf}");
        assert!(qos("/imu").unwrap().contains("durability: 2"));
        assert_eq!(qos("/chiro/diagnostics"), None, "not a ROS 2 channel");
    }

    #[test]
    fn crc32_check_value() {
        assert_eq!(super::crc32(b"123456789"), 0xcbf4_3926);
        assert_eq!(super::crc32(b""), 0);
    }
}
