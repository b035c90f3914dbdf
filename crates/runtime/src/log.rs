//! MCAP logs: the summary behind `chiro info`, and the writer every chiro log goes through.
//!
//! Reading scans the data section record by record (it does not trust a summary section that
//! may be missing or stale) and stops at the first damage: what was read before it is kept and
//! the damage is reported with the number of messages read. Writing is chunked, compressed
//! (zstd by default), indexed and gives each ROS 2 channel its `ros2msg` schema; every
//! finished chunk goes straight to the file, so a crash loses at most the chunk being filled.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::wire::{CDR_ENCODING, ROS2MSG_SCHEMA_ENCODING, RosMessage};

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
    /// The MCAP structure is broken (`messages_read` were read before the damage).
    #[error("{path}: broken MCAP after {messages_read} messages: {cause}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// Messages read before the damage.
        messages_read: u64,
        /// What the MCAP reader found.
        cause: mcap::McapError,
    },
    /// The file ends before its footer: a recording that was not finished (a crash), or not
    /// an MCAP file at all when nothing could be read.
    #[error("{path}: not a finished MCAP file (no footer and end magic) after {messages_read} messages")]
    Unfinished {
        /// The file.
        path: PathBuf,
        /// Messages read.
        messages_read: u64,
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

/// Reads a whole file (logs are read in memory: they are bounded by what a flight records).
fn read_file(path: &Path) -> Result<Vec<u8>, LogError> {
    std::fs::read(path).map_err(|cause| LogError::Io { path: path.to_owned(), cause })
}

/// Scans `path`. An unreadable file is an error; a damaged one gives a partial summary with
/// [`LogSummary::damage`] set.
pub fn summarize(path: &Path) -> Result<LogSummary, LogError> {
    let buf = read_file(path)?;
    Ok(summarize_bytes(&buf, path))
}

/// Largest uncompressed chunk accepted, bytes. Recorders (ours: 4 MiB) write far smaller ones.
const MAX_CHUNK_UNCOMPRESSED: u64 = 256 << 20;

/// The first chunk record whose header claims an impossible uncompressed size: above
/// [`MAX_CHUNK_UNCOMPRESSED`], or different from the stored size when uncompressed. Returns its
/// byte offset, the claimed and the stored size. Scans the record framing only (opcode, u64
/// length) and stops quietly where the framing itself is broken: that damage the mcap reader
/// reports as an error without allocating.
fn implausible_chunk(buf: &[u8]) -> Option<(usize, u64, u64)> {
    const MAGIC_LEN: usize = 8;
    const OP_CHUNK: u8 = 0x06;
    const OP_FOOTER: u8 = 0x02;
    const OP_DATA_END: u8 = 0x0f;
    let u64_at = |o: usize| buf.get(o..o + 8).and_then(|b| b.try_into().ok()).map(u64::from_le_bytes);
    let u32_at = |o: usize| buf.get(o..o + 4).and_then(|b| b.try_into().ok()).map(u32::from_le_bytes);
    let chunk_claim = |body: usize| -> Option<(u64, u64)> {
        // start time, end time, uncompressed size, crc, compression string, records length.
        let uncompressed = u64_at(body + 16)?;
        if uncompressed > MAX_CHUNK_UNCOMPRESSED {
            return Some((uncompressed, 0));
        }
        let compression_len = usize::try_from(u32_at(body + 28)?).ok()?;
        let stored = u64_at(body.checked_add(32)?.checked_add(compression_len)?)?;
        (compression_len == 0 && uncompressed != stored).then_some((uncompressed, stored))
    };
    let mut at = MAGIC_LEN;
    while let (Some(&op), Some(len)) = (buf.get(at), u64_at(at + 1)) {
        let body = at + 9;
        // Checked before the framing: the reader starts decompressing a chunk (and reserving its
        // claimed size) before it knows whether the record is complete.
        if op == OP_CHUNK
            && let Some((claimed, stored)) = chunk_claim(body)
        {
            return Some((at, claimed, stored));
        }
        let end = usize::try_from(len).ok().and_then(|l| body.checked_add(l))?;
        if end > buf.len() || op == OP_FOOTER || op == OP_DATA_END {
            return None;
        }
        at = end;
    }
    None
}

/// Scans MCAP bytes (`path` names them in errors).
pub fn summarize_bytes(buf: &[u8], path: &Path) -> LogSummary {
    let bad_chunk = implausible_chunk(buf);
    let buf = bad_chunk.map_or(buf, |(offset, _, _)| buf.get(..offset).unwrap_or(buf));
    let mut s = LogSummary {
        path: path.to_owned(),
        file_bytes: buf.len() as u64,
        profile: None,
        library: None,
        channels: BTreeMap::new(),
        message_count: 0,
        start_ns: None,
        end_ns: None,
        chunk_compressions: BTreeMap::new(),
        summary_message_count: None,
        damage: None,
    };
    if let Some(Ok(mcap::records::Record::Header(h))) =
        mcap::read::LinearReader::new_with_options(buf, mcap::read::Options::IgnoreEndMagic.into())
            .ok()
            .and_then(|mut r| r.next())
    {
        s.profile = Some(h.profile);
        s.library = Some(h.library);
    }
    // Chunk CRCs are checked before a chunk's records are parsed: a corrupt record length inside
    // a chunk would otherwise make the mcap reader reserve it (up to exabytes) and abort.
    let stream = mcap::MessageStream::new_with_options(
        buf,
        mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs,
    );
    let stream = match stream {
        Ok(st) => st,
        Err(cause) => {
            s.damage = Some(LogError::Mcap { path: path.to_owned(), messages_read: 0, cause });
            return s;
        }
    };
    for item in stream {
        let msg = match item {
            Ok(m) => m,
            Err(cause) => {
                s.damage = Some(LogError::Mcap { path: path.to_owned(), messages_read: s.message_count, cause });
                break;
            }
        };
        let ch = &msg.channel;
        let entry = s.channels.entry(ch.id).or_insert_with(|| ChannelSummary {
            id: ch.id,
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
        entry.payload_bytes += msg.data.len() as u64;
        let t = msg.log_time;
        entry.first_log_time_ns = Some(entry.first_log_time_ns.map_or(t, |x| x.min(t)));
        entry.last_log_time_ns = Some(entry.last_log_time_ns.map_or(t, |x| x.max(t)));
        s.start_ns = Some(s.start_ns.map_or(t, |x| x.min(t)));
        s.end_ns = Some(s.end_ns.map_or(t, |x| x.max(t)));
        s.message_count += 1;
    }
    if let Some((offset, uncompressed_size, stored_size)) = bad_chunk {
        s.damage = Some(LogError::ImplausibleChunk {
            path: path.to_owned(),
            offset,
            uncompressed_size,
            stored_size,
            messages_read: s.message_count,
        });
    }
    if s.damage.is_none() && (buf.len() < 2 * mcap::MAGIC.len() || !buf.ends_with(mcap::MAGIC)) {
        s.damage = Some(LogError::Unfinished { path: path.to_owned(), messages_read: s.message_count });
    }
    // The summary section is only a cross-check: a scan that hit damage does not consult it.
    if s.damage.is_none()
        && let Ok(Some(summary)) = mcap::Summary::read(buf)
    {
        s.summary_message_count = Some(summary.stats.as_ref().map(|st| st.message_count));
        for ci in &summary.chunk_indexes {
            *s.chunk_compressions.entry(ci.compression.clone()).or_insert(0) += 1;
        }
    }
    s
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

/// Writes a chiro MCAP log: chunked, compressed, indexed, with schemas.
pub struct LogWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    channels: BTreeMap<String, u16>,
    sequence: BTreeMap<u16, u32>,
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
            .chunk_size(Some(chunk_bytes))
            // One compression thread: identical bytes on every machine (lock-step replay).
            .compression_threads(0);
        let writer =
            options.create(BufWriter::new(file)).map_err(|cause| LogError::Write { path: path.to_owned(), cause })?;
        Ok(LogWriter { path: path.to_owned(), writer, channels: BTreeMap::new(), sequence: BTreeMap::new() })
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
        let id =
            self.writer.add_channel(schema_id, topic, message_encoding, &BTreeMap::new()).map_err(|e| self.err(e))?;
        self.channels.insert(topic.to_owned(), id);
        Ok(id)
    }

    /// The channel of a ROS 2 message type (CDR with its ros2msg schema).
    pub fn ros_channel<'a, M: RosMessage<'a>>(&mut self, topic: &str) -> Result<u16, LogError> {
        self.channel(topic, CDR_ENCODING, Some((M::TYPE_NAME, ROS2MSG_SCHEMA_ENCODING, M::SCHEMA.as_bytes())))
    }

    /// Writes one message. `log_time_ns` is also the publish time.
    pub fn write(&mut self, channel_id: u16, log_time_ns: u64, data: &[u8]) -> Result<(), LogError> {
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

    /// Finishes the open chunk and pushes it to the file (what a crash after this keeps).
    pub fn flush(&mut self) -> Result<(), LogError> {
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

/// Reads all messages of a log in file order. Damage stops the read with an error that says
/// how many messages came before it.
pub fn read_messages(path: &Path) -> Result<Vec<LogMessage>, LogError> {
    let buf = read_file(path)?;
    if let Some((offset, uncompressed_size, stored_size)) = implausible_chunk(&buf) {
        let before = buf.get(..offset).unwrap_or(&[]);
        let messages_read = mcap::MessageStream::new_with_options(before, mcap::read::Options::IgnoreEndMagic.into())
            .map_or(0, |st| st.take_while(Result::is_ok).count() as u64);
        return Err(LogError::ImplausibleChunk {
            path: path.to_owned(),
            offset,
            uncompressed_size,
            stored_size,
            messages_read,
        });
    }
    let mut out = Vec::new();
    let mut schemas: BTreeMap<u16, std::sync::Arc<[u8]>> = BTreeMap::new();
    let stream = mcap::MessageStream::new_with_options(&buf, mcap::read::Options::ValidateChunkCrcs.into())
        .map_err(|cause| LogError::Mcap { path: path.to_owned(), messages_read: 0, cause })?;
    for item in stream {
        let m =
            item.map_err(|cause| LogError::Mcap { path: path.to_owned(), messages_read: out.len() as u64, cause })?;
        let schema = m.channel.schema.as_ref();
        let schema_data = schema.map(|s| schemas.entry(s.id).or_insert_with(|| s.data.as_ref().into()).clone());
        out.push(LogMessage {
            topic: m.channel.topic.clone(),
            schema_name: schema.map(|s| s.name.clone()),
            schema_encoding: schema.map(|s| s.encoding.clone()),
            schema_data,
            message_encoding: m.channel.message_encoding.clone(),
            log_time_ns: m.log_time,
            data: m.data.into_owned(),
        });
    }
    Ok(out)
}
