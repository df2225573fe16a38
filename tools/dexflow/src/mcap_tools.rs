//! `dexflow mcap info` and `dexflow mcap recover`: inspect and repair MCAP recordings.
//!
//! Both work on files of any size with bounded memory. [`info`] reads a complete file's summary
//! section from the end (statistics, chunk indexes, attachment and metadata indexes) and, per
//! channel, only the few message index records needed for the first and last log time. A file
//! without a summary (a recorder that was killed) is scanned linearly, one chunk at a time.
//! [`recover`] streams a possibly truncated file the same way and writes every message of every
//! chunk that is complete and intact into a new, fully indexed MCAP file.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use mcap::records::{self, Record, op};
use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
use mcap::{MAGIC, McapError, McapResult, Summary};

/// Opcode byte plus record length.
const RECORD_PREFIX: u64 = 9;
/// Metadata record the recorder writes when it finishes: key = topic, value = dropped samples.
const DROPS_METADATA: &str = "dexflow.drops";
/// Metadata record of a split recording: `index`, `previous`, `next`.
const SPLIT_METADATA: &str = "dexflow.split";
/// Metadata record the recorder writes when it finishes: graph events per kind, `total`,
/// `malformed`.
const EVENTS_METADATA: &str = "dexflow.events";
/// Topic suffix of the recorder's graph-event channel (JSON, `/<graph>/_events`).
const EVENTS_TOPIC_SUFFIX: &str = "/_events";

// ------------------------------------------------------------------------------------------------
// info

/// Prints a human-readable summary of the MCAP file at `path` to `out`: size, time range,
/// compression, chunk and message counts, one row per channel (topic, schema, encoding, message
/// count, rate, the recorder's drop count), the number of graph events (the recorder's
/// `/<graph>/_events` channel, by kind), the attachments and the metadata records.
///
/// A complete file is described from its summary section and indexes without decompressing any
/// chunk. A file without a summary (for example a recorder killed by SIGKILL) is scanned from the
/// start, one chunk at a time; the output then says that the file is truncated and how to repair
/// it with `dexflow mcap recover`.
///
/// Fails if the file cannot be read or is not an MCAP file at all.
pub fn info(path: &Path, out: &mut impl Write) -> Result<()> {
    let report = describe(path)?;
    print_info(&report, out)
        .with_context(|| format!("writing the description of {}", path.display()))
}

/// Everything `info` prints, gathered either from the summary or from a linear scan.
#[derive(Debug, Default)]
struct FileInfo {
    path: PathBuf,
    size: u64,
    header: Option<records::Header>,
    /// First and last message log time.
    time_range: Option<(u64, u64)>,
    /// Chunk count per compression ("" = uncompressed).
    compressions: BTreeMap<String, u64>,
    chunk_count: u64,
    message_count: u64,
    channels: Vec<ChannelRow>,
    attachments: Vec<AttachmentRow>,
    metadata: Vec<records::Metadata>,
    /// Set when the figures come from a linear scan rather than the summary.
    scan: Option<ScanOutcome>,
    /// Why the summary could not be used, when the file has a footer.
    summary_problem: Option<String>,
    /// Messages whose channel record was never seen (linear scan only).
    orphan_messages: u64,
}

#[derive(Debug, Clone, Default)]
struct ChannelRow {
    topic: String,
    schema: String,
    encoding: String,
    span: Span,
}

/// Message count and first/last log time of one channel.
#[derive(Debug, Clone, Copy, Default)]
struct Span {
    count: u64,
    first: Option<u64>,
    last: Option<u64>,
}

impl Span {
    fn add(&mut self, log_time: u64) {
        self.count += 1;
        self.first = Some(self.first.map_or(log_time, |t| t.min(log_time)));
        self.last = Some(self.last.map_or(log_time, |t| t.max(log_time)));
    }

    fn merge_times(&mut self, first: u64, last: u64) {
        self.first = Some(self.first.map_or(first, |t| t.min(first)));
        self.last = Some(self.last.map_or(last, |t| t.max(last)));
    }

    /// Messages per second over the channel's own span: intervals / (last - first).
    fn rate_hz(&self) -> Option<f64> {
        let (first, last) = (self.first?, self.last?);
        if self.count < 2 || last <= first {
            return None;
        }
        Some((self.count - 1) as f64 / ((last - first) as f64 / 1e9))
    }
}

#[derive(Debug, Clone)]
struct AttachmentRow {
    name: String,
    media_type: String,
    size: u64,
}

/// Reads the file's summary if it is intact, otherwise scans it linearly.
fn describe(path: &Path) -> Result<FileInfo> {
    let mut file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let size = file
        .metadata()
        .with_context(|| format!("cannot stat {}", path.display()))?
        .len();
    check_start_magic(&mut file, size, path)?;

    let summary_problem = if ends_with_magic(&mut file, size, path)? {
        match read_summary(&mut file, size) {
            Ok(Some(summary)) => match describe_indexed(path, &mut file, size, &summary) {
                Ok(info) => return Ok(info),
                Err(err) => Some(format!("its indexes are unusable ({err:#})")),
            },
            Ok(None) => None,
            Err(err) => Some(format!("its summary section is unreadable ({err})")),
        }
    } else {
        None
    };
    drop(file);

    let mut scanner = Scanner::open(path)?;
    let mut visitor = InfoVisitor::default();
    let outcome = scan(&mut scanner, &mut visitor)?;
    let mut info = visitor.into_info(path, size, &outcome);
    info.summary_problem = summary_problem;
    info.scan = Some(outcome);
    Ok(info)
}

/// Describes a file from its summary: statistics and indexes, plus the message index records
/// needed for each channel's first and last log time.
fn describe_indexed(
    path: &Path,
    file: &mut File,
    size: u64,
    summary: &Summary,
) -> Result<FileInfo> {
    let header = read_record_at(file, path, size, MAGIC.len() as u64, op::HEADER)
        .ok()
        .and_then(|body| match mcap::parse_record(op::HEADER, &body) {
            Ok(Record::Header(header)) => Some(header),
            _ => None,
        });

    let stats = summary.stats.as_ref();
    // Statistics are optional; without per-channel counts every message index has to be read.
    let counts = stats
        .map(|s| &s.channel_message_counts)
        .filter(|counts| summary.channels.keys().all(|id| counts.contains_key(id)));
    let spans = channel_spans(path, file, size, summary, counts.is_none())?;

    let mut channels: Vec<ChannelRow> = summary
        .channels
        .values()
        .map(|channel| {
            let mut span = spans.get(&channel.id).copied().unwrap_or_default();
            if let Some(count) = counts.and_then(|c| c.get(&channel.id)) {
                span.count = *count;
            }
            ChannelRow {
                topic: channel.topic.clone(),
                schema: channel
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                encoding: channel.message_encoding.clone(),
                span,
            }
        })
        .collect();
    channels.sort_by(|a, b| a.topic.cmp(&b.topic));

    let mut compressions = BTreeMap::new();
    for index in &summary.chunk_indexes {
        *compressions.entry(index.compression.clone()).or_insert(0) += 1;
    }
    let chunk_count = match stats {
        Some(s) => u64::from(s.chunk_count),
        None => summary.chunk_indexes.len() as u64,
    };
    let message_count = match stats {
        Some(s) => s.message_count,
        None => channels.iter().map(|c| c.span.count).sum(),
    };
    let time_range = match stats {
        Some(s) if s.message_count > 0 => Some((s.message_start_time, s.message_end_time)),
        Some(_) => None,
        None => {
            let first = channels.iter().filter_map(|c| c.span.first).min();
            let last = channels.iter().filter_map(|c| c.span.last).max();
            first.zip(last)
        }
    };

    let attachments = summary
        .attachment_indexes
        .iter()
        .map(|index| AttachmentRow {
            name: index.name.clone(),
            media_type: index.media_type.clone(),
            size: index.data_size,
        })
        .collect();

    let mut metadata = Vec::new();
    for index in &summary.metadata_indexes {
        let body = read_record_at(file, path, size, index.offset, op::METADATA)
            .with_context(|| format!("reading metadata record `{}`", index.name))?;
        match mcap::parse_record(op::METADATA, &body) {
            Ok(Record::Metadata(m)) => metadata.push(m),
            Ok(_) => bail!(
                "{}: metadata index `{}` points at another record",
                path.display(),
                index.name
            ),
            Err(err) => bail!(
                "{}: metadata record `{}` at byte {} is malformed: {err}",
                path.display(),
                index.name,
                index.offset
            ),
        }
    }

    Ok(FileInfo {
        path: path.to_path_buf(),
        size,
        header,
        time_range,
        compressions,
        chunk_count,
        message_count,
        channels,
        attachments,
        metadata,
        scan: None,
        summary_problem: None,
        orphan_messages: 0,
    })
}

/// First and last log time (and, if `need_counts`, message count) of every channel, from the
/// chunk indexes and message index records, without decompressing chunks.
///
/// For the first time of a channel, its chunks are visited in order of their start time and the
/// visit stops as soon as a chunk starts after the earliest time found so far; the last time is
/// found the same way from the other end. That is one or two small reads per channel in a file
/// whose chunks are in time order. Chunks written without message indexes are decompressed.
fn channel_spans(
    path: &Path,
    file: &mut File,
    size: u64,
    summary: &Summary,
    need_counts: bool,
) -> Result<HashMap<u16, Span>> {
    let mut spans: HashMap<u16, Span> = HashMap::new();

    // Chunks without message indexes: decompress them (one at a time).
    for index in summary
        .chunk_indexes
        .iter()
        .filter(|i| i.message_index_offsets.is_empty())
    {
        if index.uncompressed_size == 0 {
            continue;
        }
        let body = read_record_at(file, path, size, index.chunk_start_offset, op::CHUNK)?;
        let (_, records) = decode_chunk(&body).map_err(|err| {
            anyhow::anyhow!(
                "{}: chunk at byte {} cannot be decoded: {err}",
                path.display(),
                index.chunk_start_offset
            )
        })?;
        for record in records {
            if let Record::Message { header, .. } = record {
                spans
                    .entry(header.channel_id)
                    .or_default()
                    .add(header.log_time);
            }
        }
    }

    let indexed: Vec<&records::ChunkIndex> = summary
        .chunk_indexes
        .iter()
        .filter(|i| !i.message_index_offsets.is_empty())
        .collect();

    if need_counts {
        for index in &indexed {
            for (&channel, &offset) in &index.message_index_offsets {
                let entries = read_message_index(file, path, size, offset, channel)?;
                let span = spans.entry(channel).or_default();
                for entry in entries {
                    span.add(entry.log_time);
                }
            }
        }
        return Ok(spans);
    }

    // (offset of a message index record) -> (first, last) log time in it.
    let mut cache: HashMap<u64, Option<(u64, u64)>> = HashMap::new();
    let mut bounds = |offset: u64, channel: u16| -> Result<Option<(u64, u64)>> {
        if let Some(b) = cache.get(&offset) {
            return Ok(*b);
        }
        let entries = read_message_index(file, path, size, offset, channel)?;
        let first = entries.iter().map(|e| e.log_time).min();
        let last = entries.iter().map(|e| e.log_time).max();
        let b = first.zip(last);
        cache.insert(offset, b);
        Ok(b)
    };

    let mut channel_ids: Vec<u16> = summary.channels.keys().copied().collect();
    channel_ids.sort_unstable();
    for channel in channel_ids {
        let mut chunks: Vec<(&records::ChunkIndex, u64)> = indexed
            .iter()
            .filter_map(|i| i.message_index_offsets.get(&channel).map(|&o| (*i, o)))
            .collect();
        if chunks.is_empty() {
            continue;
        }
        let mut first: Option<u64> = None;
        chunks.sort_by_key(|(i, _)| i.message_start_time);
        for (index, offset) in &chunks {
            if first.is_some_and(|f| index.message_start_time >= f) {
                break;
            }
            if let Some((f, _)) = bounds(*offset, channel)? {
                first = Some(first.map_or(f, |t| t.min(f)));
            }
        }
        let mut last: Option<u64> = None;
        chunks.sort_by_key(|(i, _)| std::cmp::Reverse(i.message_end_time));
        for (index, offset) in &chunks {
            if last.is_some_and(|l| index.message_end_time <= l) {
                break;
            }
            if let Some((_, l)) = bounds(*offset, channel)? {
                last = Some(last.map_or(l, |t| t.max(l)));
            }
        }
        if let (Some(first), Some(last)) = (first, last) {
            spans.entry(channel).or_default().merge_times(first, last);
        }
    }
    Ok(spans)
}

/// Reads the message index record at `offset`, which must belong to `channel`.
fn read_message_index(
    file: &mut File,
    path: &Path,
    size: u64,
    offset: u64,
    channel: u16,
) -> Result<Vec<records::MessageIndexEntry>> {
    let body = read_record_at(file, path, size, offset, op::MESSAGE_INDEX)?;
    match mcap::parse_record(op::MESSAGE_INDEX, &body) {
        Ok(Record::MessageIndex(index)) if index.channel_id == channel => Ok(index.records),
        Ok(Record::MessageIndex(index)) => bail!(
            "{}: message index at byte {offset} is for channel {}, the chunk index says {channel}",
            path.display(),
            index.channel_id
        ),
        Ok(_) => bail!(
            "{}: no message index record at byte {offset}",
            path.display()
        ),
        Err(err) => bail!(
            "{}: message index at byte {offset} is malformed: {err}",
            path.display()
        ),
    }
}

/// Reads the body of the record at `offset`, checking that it has opcode `expected` and lies
/// inside the file.
fn read_record_at(
    file: &mut File,
    path: &Path,
    size: u64,
    offset: u64,
    expected: u8,
) -> Result<Vec<u8>> {
    if offset
        .checked_add(RECORD_PREFIX)
        .is_none_or(|end| end > size)
    {
        bail!(
            "{}: an index points at byte {offset}, past the end of the file ({size} bytes)",
            path.display()
        );
    }
    file.seek(SeekFrom::Start(offset))
        .with_context(|| format!("{}: cannot seek to byte {offset}", path.display()))?;
    let mut prefix = [0u8; RECORD_PREFIX as usize];
    file.read_exact(&mut prefix).with_context(|| {
        format!(
            "{}: cannot read the record at byte {offset}",
            path.display()
        )
    })?;
    let (opcode, len) = split_prefix(&prefix);
    if opcode != expected {
        bail!(
            "{}: expected a {} record at byte {offset}, found {}",
            path.display(),
            op_name(expected),
            op_name(opcode)
        );
    }
    let available = size - offset - RECORD_PREFIX;
    if len > available {
        bail!(
            "{}: the {} record at byte {offset} claims {len} bytes, only {available} follow",
            path.display(),
            op_name(opcode)
        );
    }
    let len = usize::try_from(len)
        .with_context(|| format!("{}: record at byte {offset} is too large", path.display()))?;
    let mut body = vec![0; len];
    file.read_exact(&mut body).with_context(|| {
        format!(
            "{}: cannot read the record at byte {offset}",
            path.display()
        )
    })?;
    Ok(body)
}

/// Reads the summary section through its footer, with seeks; never the whole file.
fn read_summary(file: &mut File, size: u64) -> McapResult<Option<Summary>> {
    let mut reader = SummaryReader::new_with_options(
        SummaryReaderOptions::default()
            .with_file_size(size)
            .with_record_length_limit(usize::try_from(size).unwrap_or(usize::MAX)),
    );
    while let Some(event) = reader.next_event() {
        match event? {
            SummaryReadEvent::ReadRequest(n) => {
                let read = file.read(reader.insert(n))?;
                reader.notify_read(read);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to)?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(reader.finish())
}

/// Collects `info` figures during a linear scan.
#[derive(Debug, Default)]
struct InfoVisitor {
    header: Option<records::Header>,
    schema_names: HashMap<u16, String>,
    channels: HashMap<u16, ChannelRow>,
    orphans: u64,
    attachments: Vec<AttachmentRow>,
    metadata: Vec<records::Metadata>,
}

impl Visitor for InfoVisitor {
    fn header(&mut self, header: records::Header) -> Result<()> {
        self.header.get_or_insert(header);
        Ok(())
    }

    fn schema(&mut self, header: records::SchemaHeader, _data: &[u8]) -> Result<()> {
        self.schema_names.entry(header.id).or_insert(header.name);
        Ok(())
    }

    fn channel(&mut self, channel: records::Channel) -> Result<()> {
        let schema = self
            .schema_names
            .get(&channel.schema_id)
            .cloned()
            .unwrap_or_default();
        self.channels.entry(channel.id).or_insert(ChannelRow {
            topic: channel.topic,
            schema,
            encoding: channel.message_encoding,
            span: Span::default(),
        });
        Ok(())
    }

    fn message(&mut self, header: &records::MessageHeader, _data: &[u8]) -> Result<()> {
        match self.channels.get_mut(&header.channel_id) {
            Some(row) => row.span.add(header.log_time),
            None => self.orphans += 1,
        }
        Ok(())
    }

    fn attachment(&mut self, attachment: mcap::Attachment<'_>) -> Result<()> {
        self.attachments.push(AttachmentRow {
            name: attachment.name,
            media_type: attachment.media_type,
            size: attachment.data.len() as u64,
        });
        Ok(())
    }

    fn metadata(&mut self, metadata: records::Metadata) -> Result<()> {
        self.metadata.push(metadata);
        Ok(())
    }
}

impl InfoVisitor {
    fn into_info(self, path: &Path, size: u64, outcome: &ScanOutcome) -> FileInfo {
        let mut channels: Vec<ChannelRow> = self.channels.into_values().collect();
        channels.sort_by(|a, b| a.topic.cmp(&b.topic));
        let first = channels.iter().filter_map(|c| c.span.first).min();
        let last = channels.iter().filter_map(|c| c.span.last).max();
        FileInfo {
            path: path.to_path_buf(),
            size,
            header: self.header,
            time_range: first.zip(last),
            compressions: outcome.chunks.clone(),
            chunk_count: outcome.chunks.values().sum(),
            message_count: channels.iter().map(|c| c.span.count).sum::<u64>() + self.orphans,
            channels,
            attachments: self.attachments,
            metadata: self.metadata,
            scan: None,
            summary_problem: None,
            orphan_messages: self.orphans,
        }
    }
}

fn print_info(info: &FileInfo, out: &mut impl Write) -> std::io::Result<()> {
    let truncated = info.scan.as_ref().is_some_and(|s| !s.is_complete());
    writeln!(out, "file:         {}", info.path.display())?;
    writeln!(out, "size:         {}", fmt_bytes(info.size))?;
    match &info.scan {
        None => writeln!(out, "status:       complete (summary and indexes present)")?,
        Some(scan) if scan.is_complete() => {
            let why = info
                .summary_problem
                .as_deref()
                .unwrap_or("it has no summary section");
            writeln!(
                out,
                "status:       complete, but {why}; figures come from a full scan"
            )?;
        }
        Some(scan) => {
            writeln!(
                out,
                "status:       TRUNCATED: the file has no footer, the recorder did not finish writing it"
            )?;
            if scan.data_end {
                writeln!(
                    out,
                    "              the data section is complete; the summary section is cut off"
                )?;
            }
            if let Some(cut) = &scan.cut {
                writeln!(
                    out,
                    "              {} unreadable at the end (from byte {}): {}",
                    fmt_bytes(info.size.saturating_sub(cut.offset)),
                    cut.offset,
                    cut.reason
                )?;
            }
        }
    }
    if let Some(scan) = &info.scan {
        for damage in &scan.damaged {
            writeln!(out, "damaged:      {damage} (skipped)")?;
        }
    }
    if let Some(header) = &info.header {
        let profile = if header.profile.is_empty() {
            "none"
        } else {
            header.profile.as_str()
        };
        writeln!(out, "library:      {} (profile: {profile})", header.library)?;
    }
    match info.time_range {
        Some((start, end)) => {
            writeln!(out, "start:        {} ({start} ns)", fmt_time(start))?;
            writeln!(out, "end:          {} ({end} ns)", fmt_time(end))?;
            writeln!(
                out,
                "duration:     {}",
                fmt_duration(end.saturating_sub(start))
            )?;
        }
        None => writeln!(out, "start:        - (no messages)")?,
    }
    let compression = if info.compressions.is_empty() {
        "-".to_string()
    } else {
        info.compressions
            .iter()
            .map(|(name, n)| {
                let name = if name.is_empty() {
                    "none"
                } else {
                    name.as_str()
                };
                format!("{name} ({n} chunk{})", plural(*n))
            })
            .collect::<Vec<_>>()
            .join(", ")
    };
    writeln!(out, "compression:  {compression}")?;
    writeln!(out, "chunks:       {}", info.chunk_count)?;
    writeln!(out, "messages:     {}", info.message_count)?;
    if info.orphan_messages > 0 {
        writeln!(
            out,
            "              ({} of them on channels whose definition was lost)",
            info.orphan_messages
        )?;
    }
    writeln!(out, "channels:     {}", info.channels.len())?;

    if let Some(split) = info
        .metadata
        .iter()
        .rev()
        .find(|m| m.name == SPLIT_METADATA)
    {
        let get = |key: &str| {
            split
                .metadata
                .get(key)
                .map(String::as_str)
                .filter(|v| !v.is_empty())
                .unwrap_or("-")
        };
        writeln!(
            out,
            "split:        part {} (previous: {}, next: {})",
            get("index"),
            get("previous"),
            get("next")
        )?;
    }
    let drops = info
        .metadata
        .iter()
        .rev()
        .find(|m| m.name == DROPS_METADATA);
    match drops {
        Some(drops) => {
            let total = drops.metadata.get("total").cloned().unwrap_or_else(|| {
                let sum: u64 = drops
                    .metadata
                    .values()
                    .filter_map(|v| v.trim().parse::<u64>().ok())
                    .sum();
                sum.to_string()
            });
            writeln!(out, "drops:        {total} samples dropped by the recorder")?;
        }
        None => writeln!(
            out,
            "drops:        unknown: no `{DROPS_METADATA}` record, so the recorder did not finish this file"
        )?,
    }
    print_events(info, out)?;
    writeln!(out)?;

    let mut rows = vec![[
        "TOPIC".to_string(),
        "SCHEMA".to_string(),
        "ENCODING".to_string(),
        "MESSAGES".to_string(),
        "RATE_HZ".to_string(),
        "DROPS".to_string(),
    ]];
    for channel in &info.channels {
        let drop_count = match drops {
            None => "-".to_string(),
            Some(d) => d
                .metadata
                .get(&channel.topic)
                .cloned()
                .unwrap_or_else(|| "0".to_string()),
        };
        rows.push([
            channel.topic.clone(),
            if channel.schema.is_empty() {
                "-".to_string()
            } else {
                channel.schema.clone()
            },
            channel.encoding.clone(),
            channel.span.count.to_string(),
            channel
                .span
                .rate_hz()
                .map_or_else(|| "-".to_string(), |r| format!("{r:.1}")),
            drop_count,
        ]);
    }
    print_table(out, &rows, &[false, false, false, true, true, true])?;

    writeln!(out)?;
    writeln!(out, "attachments:  {}", info.attachments.len())?;
    if !info.attachments.is_empty() {
        let mut rows = vec![[
            "NAME".to_string(),
            "MEDIA_TYPE".to_string(),
            "SIZE".to_string(),
        ]];
        for a in &info.attachments {
            let media = if a.media_type.is_empty() {
                "-".to_string()
            } else {
                a.media_type.clone()
            };
            rows.push([a.name.clone(), media, fmt_bytes(a.size)]);
        }
        print_table(out, &rows, &[false, false, false])?;
    }
    writeln!(out)?;
    writeln!(out, "metadata:     {}", info.metadata.len())?;
    for m in &info.metadata {
        let pairs: Vec<String> = m
            .metadata
            .iter()
            .map(|(k, v)| format!("{}={}", quote(k), quote(v)))
            .collect();
        writeln!(out, "  {}: {}", quote(&m.name), pairs.join(" "))?;
    }

    if truncated {
        writeln!(out)?;
        writeln!(
            out,
            "This file is truncated: the figures above cover only the records that could be read."
        )?;
        writeln!(
            out,
            "Repair it with: dexflow mcap recover {} {}",
            info.path.display(),
            recovered_name(&info.path).display()
        )?;
    }
    Ok(())
}

/// The `events:` line: messages on the graph-event channels, by kind from `dexflow.events` when
/// the recorder finished the file. Files without an events channel (older recordings, other
/// writers) get no line.
fn print_events(info: &FileInfo, out: &mut impl Write) -> std::io::Result<()> {
    let channels: Vec<&ChannelRow> = info
        .channels
        .iter()
        .filter(|c| c.topic.ends_with(EVENTS_TOPIC_SUFFIX))
        .collect();
    if channels.is_empty() {
        return Ok(());
    }
    let count: u64 = channels.iter().map(|c| c.span.count).sum();
    let mut line = format!("events:       {count} graph event{}", plural(count));
    if let Some(m) = info
        .metadata
        .iter()
        .rev()
        .find(|m| m.name == EVENTS_METADATA)
    {
        let kinds: Vec<String> = m
            .metadata
            .iter()
            .filter(|(k, _)| k.as_str() != "total" && k.as_str() != "malformed")
            .map(|(k, n)| format!("{n} {k}"))
            .collect();
        if !kinds.is_empty() {
            line += &format!(" ({})", kinds.join(", "));
        }
        if let Some(bad) = m.metadata.get("malformed").filter(|n| n.as_str() != "0") {
            line += &format!("; {bad} malformed, not recorded");
        }
    }
    writeln!(out, "{line}")
}

/// Prints `rows` (the first is the header) in aligned columns, two spaces apart.
fn print_table<const N: usize>(
    out: &mut impl Write,
    rows: &[[String; N]],
    right_align: &[bool; N],
) -> std::io::Result<()> {
    let mut widths = [0usize; N];
    for row in rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    for row in rows {
        let mut line = String::from("  ");
        for (i, cell) in row.iter().enumerate() {
            let pad = widths[i] - cell.chars().count();
            if i > 0 {
                line.push_str("  ");
            }
            if right_align[i] {
                line.extend(std::iter::repeat_n(' ', pad));
                line.push_str(cell);
            } else {
                line.push_str(cell);
                if i + 1 < N {
                    line.extend(std::iter::repeat_n(' ', pad));
                }
            }
        }
        writeln!(out, "{}", line.trim_end())?;
    }
    Ok(())
}

// ------------------------------------------------------------------------------------------------
// recover

/// What [`recover`] read from the input and wrote to the output.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecoverReport {
    /// Messages recovered per channel, sorted by topic (channels with none are listed too).
    pub channels: Vec<RecoveredChannel>,
    /// Messages written to the output.
    pub messages: u64,
    /// Complete, intact chunks whose records were copied.
    pub chunks: u64,
    /// Attachments copied.
    pub attachments: u64,
    /// Metadata records copied.
    pub metadata: u64,
    /// Records that were complete but damaged (bad CRC, undecodable chunk) and were skipped.
    pub damaged: Vec<String>,
    /// Messages skipped because their channel (or its schema) was never defined.
    pub orphan_messages: u64,
    /// Size of the input in bytes.
    pub input_bytes: u64,
    /// Bytes at the end of the input that could not be read (an incomplete last record).
    pub unreadable_bytes: u64,
    /// Why reading stopped before the end of the input, if it did.
    pub unreadable_reason: Option<String>,
    /// Whether the input was already a complete MCAP file (data end, footer and end magic).
    pub input_complete: bool,
}

/// One channel of a [`RecoverReport`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecoveredChannel {
    /// Channel ID, the same in the input and the output.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Messages recovered.
    pub messages: u64,
}

/// Reads the possibly truncated MCAP file `input` (for example from a recorder killed with
/// SIGKILL: no summary, no footer, the last chunk cut in the middle) and writes to `output`,
/// which must not exist yet, a valid MCAP file with every message of every complete chunk:
/// the same schemas and channels (with their IDs and metadata), messages (log time, publish
/// time, sequence, data), attachments and metadata records, in their original order, written in
/// zstd chunks with message and chunk indexes, statistics and a summary.
///
/// The input is streamed one record (at most one chunk) at a time. A chunk is copied only once
/// it has been read completely and its CRC checked, so a cut-off last chunk is dropped whole.
/// Prints what was recovered to `out` and returns the same figures.
///
/// Fails with an error naming the file if `input` is not an MCAP file, or on I/O errors; a
/// partially written `output` is removed then.
pub fn recover(input: &Path, output: &Path, out: &mut impl Write) -> Result<RecoverReport> {
    let mut scanner = Scanner::open(input)?;
    if let (Ok(a), Ok(b)) = (input.canonicalize(), output.canonicalize())
        && a == b
    {
        bail!(
            "{}: the output must be a different file from the input",
            output.display()
        );
    }
    let file = match File::options().write(true).create_new(true).open(output) {
        Ok(file) => file,
        Err(err) if err.kind() == std::io::ErrorKind::AlreadyExists => bail!(
            "{}: already exists; recover never overwrites a file, choose another output name",
            output.display()
        ),
        Err(err) => {
            return Err(err).with_context(|| format!("cannot create {}", output.display()));
        }
    };

    let result = recover_into(&mut scanner, file, output);
    let report = match result {
        Ok(report) => report,
        Err(err) => {
            let _ = std::fs::remove_file(output);
            return Err(err);
        }
    };
    print_recover(input, output, &report, out)
        .with_context(|| format!("writing the recovery report for {}", input.display()))?;
    Ok(report)
}

fn recover_into(scanner: &mut Scanner, file: File, output: &Path) -> Result<RecoverReport> {
    let mut visitor = RecoverVisitor {
        file: Some(file),
        output: output.to_path_buf(),
        ..Default::default()
    };
    let outcome = scan(scanner, &mut visitor)?;
    let input_bytes = scanner.size;

    visitor.writer()?;
    let Some(mut writer) = visitor.writer.take() else {
        bail!("{}: the MCAP writer was not created", output.display());
    };
    writer
        .finish()
        .with_context(|| format!("{}: cannot write the summary", output.display()))?;
    let file = writer
        .into_inner()
        .into_inner()
        .map_err(|err| err.into_error())
        .with_context(|| format!("{}: cannot flush", output.display()))?;
    file.sync_all()
        .with_context(|| format!("{}: cannot sync to disk", output.display()))?;

    let mut channels: Vec<RecoveredChannel> = visitor
        .topics
        .iter()
        .map(|(&id, topic)| RecoveredChannel {
            id,
            topic: topic.clone(),
            messages: visitor.counts.get(&id).copied().unwrap_or(0),
        })
        .collect();
    channels.sort_by(|a, b| a.topic.cmp(&b.topic).then(a.id.cmp(&b.id)));

    let mut damaged = outcome.damaged.clone();
    damaged.extend(visitor.damaged);
    Ok(RecoverReport {
        messages: channels.iter().map(|c| c.messages).sum(),
        channels,
        chunks: outcome.chunks.values().sum(),
        attachments: visitor.attachments,
        metadata: visitor.metadata,
        damaged,
        orphan_messages: visitor.orphans,
        input_bytes,
        unreadable_bytes: outcome
            .cut
            .as_ref()
            .map_or(0, |c| input_bytes.saturating_sub(c.offset)),
        unreadable_reason: outcome.cut.as_ref().map(|c| c.reason.clone()),
        input_complete: outcome.is_complete(),
    })
}

type OutWriter = mcap::Writer<BufWriter<File>>;

/// Copies what a scan finds into a new MCAP writer, created lazily so that the input's header
/// (the first record) can set the profile.
#[derive(Default)]
struct RecoverVisitor {
    file: Option<File>,
    output: PathBuf,
    writer: Option<OutWriter>,
    schemas: HashSet<u16>,
    topics: HashMap<u16, String>,
    counts: HashMap<u16, u64>,
    orphans: u64,
    attachments: u64,
    metadata: u64,
    damaged: Vec<String>,
}

impl RecoverVisitor {
    fn create_writer(&mut self, header: Option<&records::Header>) -> Result<&mut OutWriter> {
        if self.writer.is_none() {
            let Some(file) = self.file.take() else {
                bail!("{}: output already used", self.output.display());
            };
            let library = match header {
                Some(h) if !h.library.is_empty() => {
                    format!(
                        "{}; recovered by dexflow with {}",
                        h.library,
                        mcap::LIBRARY_IDENTIFIER
                    )
                }
                _ => format!("recovered by dexflow with {}", mcap::LIBRARY_IDENTIFIER),
            };
            let writer = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .profile(header.map(|h| h.profile.clone()).unwrap_or_default())
                .library(library)
                .create(BufWriter::with_capacity(1 << 20, file))
                .with_context(|| {
                    format!("{}: cannot start the MCAP file", self.output.display())
                })?;
            self.writer = Some(writer);
        }
        match self.writer.as_mut() {
            Some(w) => Ok(w),
            None => bail!("{}: the MCAP writer was not created", self.output.display()),
        }
    }

    fn writer(&mut self) -> Result<&mut OutWriter> {
        self.create_writer(None)
    }
}

impl Visitor for RecoverVisitor {
    fn header(&mut self, header: records::Header) -> Result<()> {
        self.create_writer(Some(&header))?;
        Ok(())
    }

    fn schema(&mut self, header: records::SchemaHeader, data: &[u8]) -> Result<()> {
        let output = self.output.clone();
        let writer = self.writer()?;
        match writer.add_schema_with_id(header.id, &header.name, &header.encoding, data) {
            Ok(_) => {
                self.schemas.insert(header.id);
            }
            Err(err @ (McapError::ConflictingSchemas(_) | McapError::InvalidSchemaId)) => {
                self.damaged
                    .push(format!("schema {} `{}`: {err}", header.id, header.name));
            }
            Err(err) => {
                return Err(err)
                    .with_context(|| format!("{}: cannot write a schema", output.display()));
            }
        }
        Ok(())
    }

    fn channel(&mut self, channel: records::Channel) -> Result<()> {
        if channel.schema_id != 0 && !self.schemas.contains(&channel.schema_id) {
            self.damaged.push(format!(
                "channel {} `{}`: its schema {} was never defined",
                channel.id, channel.topic, channel.schema_id
            ));
            return Ok(());
        }
        let output = self.output.clone();
        let writer = self.writer()?;
        match writer.add_channel_with_id(
            channel.id,
            channel.schema_id,
            &channel.topic,
            &channel.message_encoding,
            &channel.metadata,
        ) {
            Ok(_) => {
                self.topics.entry(channel.id).or_insert(channel.topic);
            }
            Err(err @ McapError::ConflictingChannels(_)) => {
                self.damaged
                    .push(format!("channel {} `{}`: {err}", channel.id, channel.topic));
            }
            Err(err) => {
                return Err(err)
                    .with_context(|| format!("{}: cannot write a channel", output.display()));
            }
        }
        Ok(())
    }

    fn message(&mut self, header: &records::MessageHeader, data: &[u8]) -> Result<()> {
        if !self.topics.contains_key(&header.channel_id) {
            self.orphans += 1;
            return Ok(());
        }
        let output = self.output.clone();
        self.writer()?
            .write_to_known_channel(header, data)
            .with_context(|| format!("{}: cannot write a message", output.display()))?;
        *self.counts.entry(header.channel_id).or_insert(0) += 1;
        Ok(())
    }

    fn attachment(&mut self, attachment: mcap::Attachment<'_>) -> Result<()> {
        let output = self.output.clone();
        self.writer()?.attach(&attachment).with_context(|| {
            format!(
                "{}: cannot write attachment `{}`",
                output.display(),
                attachment.name
            )
        })?;
        self.attachments += 1;
        Ok(())
    }

    fn metadata(&mut self, metadata: records::Metadata) -> Result<()> {
        let output = self.output.clone();
        self.writer()?.write_metadata(&metadata).with_context(|| {
            format!(
                "{}: cannot write metadata `{}`",
                output.display(),
                metadata.name
            )
        })?;
        self.metadata += 1;
        Ok(())
    }
}

fn print_recover(
    input: &Path,
    output: &Path,
    report: &RecoverReport,
    out: &mut impl Write,
) -> std::io::Result<()> {
    writeln!(out, "recovered {} -> {}", input.display(), output.display())?;
    if report.input_complete {
        writeln!(
            out,
            "input:        complete MCAP file ({}); everything copied",
            fmt_bytes(report.input_bytes)
        )?;
    } else {
        writeln!(
            out,
            "input:        {} with no footer (truncated)",
            fmt_bytes(report.input_bytes)
        )?;
    }
    writeln!(out, "chunks:       {} complete", report.chunks)?;
    writeln!(out, "messages:     {}", report.messages)?;
    let mut rows = vec![[
        "TOPIC".to_string(),
        "CHANNEL".to_string(),
        "MESSAGES".to_string(),
    ]];
    for c in &report.channels {
        rows.push([c.topic.clone(), c.id.to_string(), c.messages.to_string()]);
    }
    print_table(out, &rows, &[false, true, true])?;
    writeln!(out, "attachments:  {}", report.attachments)?;
    writeln!(out, "metadata:     {}", report.metadata)?;
    if report.orphan_messages > 0 {
        writeln!(
            out,
            "skipped:      {} messages whose channel definition was lost",
            report.orphan_messages
        )?;
    }
    for damage in &report.damaged {
        writeln!(out, "damaged:      {damage} (skipped)")?;
    }
    match &report.unreadable_reason {
        Some(reason) => writeln!(
            out,
            "unreadable:   {} at the end: {reason}",
            fmt_bytes(report.unreadable_bytes)
        )?,
        None => writeln!(out, "unreadable:   0 bytes")?,
    }
    Ok(())
}

// ------------------------------------------------------------------------------------------------
// Linear scan shared by `info` (fallback) and `recover`

/// Receives the records of a linear scan. Records from inside a chunk are delivered only once
/// the whole chunk has been decoded and its CRC checked.
trait Visitor {
    fn header(&mut self, header: records::Header) -> Result<()>;
    fn schema(&mut self, header: records::SchemaHeader, data: &[u8]) -> Result<()>;
    fn channel(&mut self, channel: records::Channel) -> Result<()>;
    fn message(&mut self, header: &records::MessageHeader, data: &[u8]) -> Result<()>;
    fn attachment(&mut self, attachment: mcap::Attachment<'_>) -> Result<()>;
    fn metadata(&mut self, metadata: records::Metadata) -> Result<()>;
}

/// How far a linear scan got.
#[derive(Debug, Clone, Default)]
struct ScanOutcome {
    /// Complete, intact chunks per compression.
    chunks: BTreeMap<String, u64>,
    /// Complete records that could not be decoded (skipped).
    damaged: Vec<String>,
    /// A data end record was read (the data section is complete).
    data_end: bool,
    /// The footer and end magic were read.
    footer: bool,
    /// Where and why reading stopped before the end of the file; the rest is unreadable.
    cut: Option<Cut>,
}

impl ScanOutcome {
    fn is_complete(&self) -> bool {
        self.footer && self.cut.is_none()
    }
}

/// The point from which a file cannot be read.
#[derive(Debug, Clone)]
struct Cut {
    offset: u64,
    reason: String,
}

/// Streams the file's records, passing them to `visitor`. Stops at the first record that is
/// incomplete; skips (and lists) complete records that are damaged. The summary section after
/// the data end record is skipped except for its schema and channel records.
fn scan(scanner: &mut Scanner, visitor: &mut impl Visitor) -> Result<ScanOutcome> {
    let mut outcome = ScanOutcome::default();
    loop {
        let head = match scanner.next()? {
            Next::End => break,
            Next::Cut(cut) => {
                outcome.cut = Some(cut);
                break;
            }
            Next::Record(head) => head,
        };
        let at = head.offset;
        match head.opcode {
            op::FOOTER => {
                scanner.skip(head)?;
                outcome.footer = true;
                if let Err(cut) = scanner.end_magic()? {
                    outcome.footer = false;
                    outcome.cut = Some(cut);
                }
                break;
            }
            op::DATA_END => {
                scanner.skip(head)?;
                outcome.data_end = true;
            }
            op::SCHEMA | op::CHANNEL => {
                let body = scanner.body(head)?;
                match mcap::parse_record(head.opcode, body) {
                    Ok(Record::Schema { header, data }) => visitor.schema(header, &data)?,
                    Ok(Record::Channel(channel)) => visitor.channel(channel)?,
                    Ok(_) => {}
                    Err(err) => outcome
                        .damaged
                        .push(format!("{} at byte {at}: {err}", op_name(head.opcode))),
                }
            }
            _ if outcome.data_end => scanner.skip(head)?,
            op::HEADER | op::MESSAGE | op::ATTACHMENT | op::METADATA => {
                let body = scanner.body(head)?;
                match mcap::parse_record(head.opcode, body) {
                    Ok(Record::Header(header)) => visitor.header(header)?,
                    Ok(Record::Message { header, data }) => visitor.message(&header, &data)?,
                    Ok(Record::Attachment { header, data, .. }) => {
                        visitor.attachment(mcap::Attachment {
                            log_time: header.log_time,
                            create_time: header.create_time,
                            name: header.name,
                            media_type: header.media_type,
                            data,
                        })?
                    }
                    Ok(Record::Metadata(metadata)) => visitor.metadata(metadata)?,
                    Ok(_) => {}
                    Err(err) => outcome
                        .damaged
                        .push(format!("{} at byte {at}: {err}", op_name(head.opcode))),
                }
            }
            op::CHUNK => {
                let body = scanner.body(head)?;
                match decode_chunk(body) {
                    Ok((compression, records)) => {
                        for record in records {
                            match record {
                                Record::Schema { header, data } => visitor.schema(header, &data)?,
                                Record::Channel(channel) => visitor.channel(channel)?,
                                Record::Message { header, data } => {
                                    visitor.message(&header, &data)?
                                }
                                _ => {}
                            }
                        }
                        *outcome.chunks.entry(compression).or_insert(0) += 1;
                    }
                    Err(err) => outcome.damaged.push(format!("chunk at byte {at}: {err}")),
                }
            }
            // Indexes and statistics are rebuilt by the writer; unknown records are skipped.
            _ => scanner.skip(head)?,
        }
    }
    Ok(outcome)
}

/// Decompresses a whole chunk record body and checks its CRC, returning its compression and
/// records. Nothing is returned from a chunk that fails anywhere.
fn decode_chunk(body: &[u8]) -> McapResult<(String, Vec<Record<'static>>)> {
    let Record::Chunk { header, data } = mcap::parse_record(op::CHUNK, body)? else {
        return Err(McapError::BadIndex);
    };
    let compression = header.compression.clone();
    let records = mcap::read::ChunkReader::new(header, &data)?
        .map(|record| record.map(Record::into_owned))
        .collect::<McapResult<Vec<_>>>()?;
    Ok((compression, records))
}

#[derive(Debug, Clone, Copy)]
struct Head {
    offset: u64,
    opcode: u8,
    len: u64,
}

enum Next {
    Record(Head),
    End,
    Cut(Cut),
}

/// Reads top-level MCAP records one at a time through a buffered file, checking every record
/// length against the bytes left in the file before reading it.
struct Scanner {
    path: PathBuf,
    file: BufReader<File>,
    size: u64,
    /// Offset of the next unread byte.
    pos: u64,
    body: Vec<u8>,
}

impl Scanner {
    /// Opens `path` and checks the MCAP magic at its start.
    fn open(path: &Path) -> Result<Self> {
        let mut file =
            File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
        let size = file
            .metadata()
            .with_context(|| format!("cannot stat {}", path.display()))?
            .len();
        check_start_magic(&mut file, size, path)?;
        Ok(Self {
            path: path.to_path_buf(),
            file: BufReader::with_capacity(1 << 20, file),
            size,
            pos: MAGIC.len() as u64,
            body: Vec::new(),
        })
    }

    fn read_error(&self) -> String {
        format!("{}: read error at byte {}", self.path.display(), self.pos)
    }

    /// The next record's opcode and length, once it is known to fit in the file.
    fn next(&mut self) -> Result<Next> {
        let offset = self.pos;
        let remaining = self.size.saturating_sub(offset);
        if remaining == 0 {
            return Ok(Next::End);
        }
        if remaining < RECORD_PREFIX {
            return Ok(Next::Cut(Cut {
                offset,
                reason: format!("the last {remaining} bytes are too few for a record header"),
            }));
        }
        let mut prefix = [0u8; RECORD_PREFIX as usize];
        self.file
            .read_exact(&mut prefix)
            .with_context(|| self.read_error())?;
        let (opcode, len) = split_prefix(&prefix);
        if opcode == 0 {
            return Ok(Next::Cut(Cut {
                offset,
                reason: format!(
                    "invalid record opcode 0x00 at byte {offset} (zero-filled or corrupt tail)"
                ),
            }));
        }
        let available = remaining - RECORD_PREFIX;
        if len > available {
            let reason = if len == u64::MAX {
                format!(
                    "the {} at byte {offset} was still being written (its length was never filled in)",
                    op_name(opcode)
                )
            } else {
                format!(
                    "the {} at byte {offset} is cut off: {available} of its {len} bytes are present",
                    op_name(opcode)
                )
            };
            return Ok(Next::Cut(Cut { offset, reason }));
        }
        self.pos += RECORD_PREFIX;
        Ok(Next::Record(Head {
            offset,
            opcode,
            len,
        }))
    }

    /// Reads the body of the record whose head `next` just returned.
    fn body(&mut self, head: Head) -> Result<&[u8]> {
        let len = usize::try_from(head.len).with_context(|| {
            format!(
                "{}: record at byte {} is too large",
                self.path.display(),
                head.offset
            )
        })?;
        self.body.clear();
        self.body.resize(len, 0);
        let context = self.read_error();
        self.file.read_exact(&mut self.body).context(context)?;
        self.pos += head.len;
        Ok(&self.body)
    }

    /// Skips the body of the record whose head `next` just returned.
    fn skip(&mut self, head: Head) -> Result<()> {
        let len = i64::try_from(head.len).with_context(|| {
            format!(
                "{}: record at byte {} is too large",
                self.path.display(),
                head.offset
            )
        })?;
        let context = self.read_error();
        self.file.seek_relative(len).context(context)?;
        self.pos += head.len;
        Ok(())
    }

    /// After the footer: the end magic, and nothing after it.
    fn end_magic(&mut self) -> Result<Result<(), Cut>> {
        let offset = self.pos;
        let remaining = self.size.saturating_sub(offset);
        if remaining < MAGIC.len() as u64 {
            return Ok(Err(Cut {
                offset,
                reason: format!(
                    "the end magic after the footer is cut off ({remaining} of 8 bytes)"
                ),
            }));
        }
        let mut magic = [0u8; 8];
        self.file
            .read_exact(&mut magic)
            .with_context(|| self.read_error())?;
        if magic != MAGIC {
            return Ok(Err(Cut {
                offset,
                reason: format!("bad end magic at byte {offset}"),
            }));
        }
        self.pos += MAGIC.len() as u64;
        if self.pos < self.size {
            return Ok(Err(Cut {
                offset: self.pos,
                reason: format!("{} bytes follow the end magic", self.size - self.pos),
            }));
        }
        Ok(Ok(()))
    }
}

/// Fails with a clear message unless the file starts with the MCAP magic.
fn check_start_magic(file: &mut File, size: u64, path: &Path) -> Result<()> {
    if size < MAGIC.len() as u64 {
        bail!(
            "{}: not an MCAP file: it is only {size} bytes long, shorter than the MCAP magic",
            path.display()
        );
    }
    let mut magic = [0u8; 8];
    file.seek(SeekFrom::Start(0))
        .and_then(|_| file.read_exact(&mut magic))
        .with_context(|| format!("cannot read {}", path.display()))?;
    if magic != MAGIC {
        bail!(
            "{}: not an MCAP file: it does not start with the MCAP magic (first bytes: {})",
            path.display(),
            magic
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    Ok(())
}

/// Whether the file ends with the MCAP magic (so it has a chance of having a footer).
fn ends_with_magic(file: &mut File, size: u64, path: &Path) -> Result<bool> {
    if size < 2 * MAGIC.len() as u64 + RECORD_PREFIX + 20 {
        return Ok(false);
    }
    let mut magic = [0u8; 8];
    file.seek(SeekFrom::End(-(MAGIC.len() as i64)))
        .and_then(|_| file.read_exact(&mut magic))
        .with_context(|| format!("cannot read the end of {}", path.display()))?;
    Ok(magic == MAGIC)
}

fn split_prefix(prefix: &[u8; RECORD_PREFIX as usize]) -> (u8, u64) {
    let mut len = [0u8; 8];
    len.copy_from_slice(&prefix[1..]);
    (prefix[0], u64::from_le_bytes(len))
}

// ------------------------------------------------------------------------------------------------
// Formatting

fn op_name(opcode: u8) -> Cow<'static, str> {
    let name = match opcode {
        op::HEADER => "header record",
        op::FOOTER => "footer record",
        op::SCHEMA => "schema record",
        op::CHANNEL => "channel record",
        op::MESSAGE => "message record",
        op::CHUNK => "chunk",
        op::MESSAGE_INDEX => "message index record",
        op::CHUNK_INDEX => "chunk index record",
        op::ATTACHMENT => "attachment",
        op::ATTACHMENT_INDEX => "attachment index record",
        op::STATISTICS => "statistics record",
        op::METADATA => "metadata record",
        op::METADATA_INDEX => "metadata index record",
        op::SUMMARY_OFFSET => "summary offset record",
        op::DATA_END => "data end record",
        other => return Cow::Owned(format!("record with opcode {other:#04x}")),
    };
    Cow::Borrowed(name)
}

fn plural(n: u64) -> &'static str {
    if n == 1 { "" } else { "s" }
}

fn fmt_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["KiB", "MiB", "GiB", "TiB", "PiB"];
    if n < 1024 {
        return format!("{n} B");
    }
    let mut value = n as f64;
    let mut unit = "B";
    for u in UNITS {
        if value < 1024.0 {
            break;
        }
        value /= 1024.0;
        unit = u;
    }
    format!("{value:.1} {unit} ({n} bytes)")
}

/// Nanoseconds since the Unix epoch as RFC 3339 UTC with nanoseconds.
fn fmt_time(ns: u64) -> String {
    let secs = ns / 1_000_000_000;
    let nanos = ns % 1_000_000_000;
    let (days, sod) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{nanos:09}Z",
        sod / 3600,
        sod / 60 % 60,
        sod % 60
    )
}

/// Howard Hinnant's days-to-civil conversion.
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = (if mp < 10 { mp + 3 } else { mp - 9 }) as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

fn fmt_duration(ns: u64) -> String {
    let secs = ns as f64 / 1e9;
    let whole = ns / 1_000_000_000;
    let (h, m, s) = (whole / 3600, whole / 60 % 60, whole % 60);
    if h > 0 {
        format!("{secs:.3} s ({h}h {m:02}m {s:02}s)")
    } else if m > 0 {
        format!("{secs:.3} s ({m}m {s:02}s)")
    } else {
        format!("{secs:.3} s")
    }
}

/// Shows a metadata key or value as is, or quoted when it is empty or has spaces, `=` or
/// control characters.
fn quote(s: &str) -> Cow<'_, str> {
    if s.is_empty()
        || s.chars()
            .any(|c| c.is_whitespace() || c.is_control() || c == '=' || c == '"')
    {
        Cow::Owned(format!("{s:?}"))
    } else {
        Cow::Borrowed(s)
    }
}

/// `rec.mcap` -> `rec.recovered.mcap`, next to the input.
fn recovered_name(path: &Path) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!("{stem}.recovered.mcap"))
}
