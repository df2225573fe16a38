//! The recorder node: one more subscriber of every recorded stream, in its own process.
//!
//! A receive thread copies each sample out of shared memory as soon as it arrives and hands it
//! to a writer thread through a queue bounded in bytes; the writer encodes (see [`super::codec`]),
//! compresses and writes. Publishers never wait for either: iceoryx2 overwrites the oldest sample
//! of a subscriber that falls behind (the gap shows in the sequence numbers and is counted as
//! `lost`), and a full queue drops the sample (counted as `queue_full`). The counts go into a
//! status channel every second (`/<graph>/_recorder/status`, JSON), into every file's
//! `dexflow.drops` metadata when it is closed, and onto stderr on exit.
//!
//! The recorder also subscribes to the graph's events (`dexflow/<graph>/_events`, see
//! [`crate::events`]) and writes each one, as JSON, to the channel `/<graph>/_events` of the file
//! being written, at the event's own time. Events bypass the byte budget (they are tiny and
//! rare: a recording must show every change of its graph); every file counts its events per
//! kind in its `dexflow.events` metadata.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use mcap::records::{MessageHeader, Metadata};
use serde::{Deserialize, Serialize};

use super::codec::{self, Encoded, Kind, Role, Sample};
use super::shm;
use super::spec::{CompressionSpec, RecordSpec};
use crate::clock::now_ns;
use crate::events::{self, GraphEvent};
use crate::launch::NodeLaunch;
use crate::node_main::{STOP, iceoryx_config, install_stop_handlers, quiet_iceoryx};
use crate::port::InputPort;
use crate::stats::{InputStats, MAX_REPORTED_INPUTS, NodeStats, node_state, open_stats_service};

/// Operator kind of the recorder node.
pub const RECORDER_KIND: &str = "record.mcap";
/// Node id of the recorder node in a graph with a `record:` section.
pub const RECORDER_NODE: &str = "recorder";

/// The recorder node's config (in its launch), made by [`crate::launch::plan`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecorderConfig {
    /// The host this recorder runs on, for a graph run one host at a time (`dexflow run --host`):
    /// `{host}` in the path, or `-<host>` before its extension when the path has no `{host}`.
    #[serde(default)]
    pub host: Option<String>,
    /// The graph's `record:` section.
    pub spec: RecordSpec,
    /// The graph file (attached to every file).
    pub graph_file: String,
    /// Recorded streams (`node/output`) and their runtime type names.
    pub streams: BTreeMap<String, String>,
    /// Every node's config, by node (for the calibration attachment).
    pub node_configs: BTreeMap<String, serde_json::Value>,
    /// Recorded streams this host receives from another host through its bridge: their
    /// sequence gaps are samples the link lost (`link_lost`), not the recorder's drops.
    #[serde(default)]
    pub bridged: std::collections::BTreeSet<String>,
}

/// Per-stream counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StreamCounts {
    /// Samples written.
    pub written: u64,
    /// Samples the publisher sent that never reached the recorder (sequence gaps).
    pub lost: u64,
    /// Samples dropped because the writer was too far behind (`queue_mb`).
    pub queue_full: u64,
    /// For a stream received from another host: samples that never reached this host (the
    /// link was down or congested; the bridge's `stream_gap` and `link_down` events say when).
    pub link_lost: u64,
}

impl StreamCounts {
    /// Samples not kept.
    pub fn dropped(&self) -> u64 {
        self.lost + self.queue_full
    }
}

enum Item {
    Sample(usize, Sample, usize),
    Status,
    /// A graph event, to be written whatever the queue holds.
    Event(GraphEvent),
    /// A sample of the events service that was not a graph event (counted, not written).
    MalformedEvent,
}

/// Graph events by kind, and samples of the events service that were not graph events.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
struct EventTally {
    by_kind: BTreeMap<String, u64>,
    malformed: u64,
}

impl EventTally {
    fn total(&self) -> u64 {
        self.by_kind.values().sum()
    }

    /// The `dexflow.events` metadata record: the count of every kind seen, `total` and
    /// `malformed`.
    fn metadata(&self) -> BTreeMap<String, String> {
        let mut m: BTreeMap<String, String> = self
            .by_kind
            .iter()
            .map(|(k, n)| (k.clone(), n.to_string()))
            .collect();
        m.insert("total".to_owned(), self.total().to_string());
        m.insert("malformed".to_owned(), self.malformed.to_string());
        m
    }
}

/// Malformed samples of the events service reported on stderr one by one; later ones are only
/// counted (`malformed` in `dexflow.events`).
const MALFORMED_EVENTS_REPORTED: u64 = 10;

/// Receives until a stop signal, writes, and reports. Returns the exit code.
pub fn run(launch: NodeLaunch) -> i32 {
    install_stop_handlers();
    quiet_iceoryx();
    match record(launch, &iceoryx_config(), &STOP) {
        Ok(_) => 0,
        Err(e) => {
            eprintln!("error: {e}");
            1
        }
    }
}

struct Stream {
    name: String,
    topic: String,
    kind: Kind,
    port: Box<dyn InputPort>,
    last_seq: Option<u64>,
    /// Received from another host through the bridge.
    bridged: bool,
}

/// Moves every sample waiting on the events `subscriber` into the writer's queue; returns
/// whether there was any.
///
/// Events skip the byte budget and wait for room in the queue rather than being dropped: they
/// are tiny and rare, and a recording must show every change of its graph.
fn receive_events(
    subscriber: &Subscriber<ipc::Service, [u8], ()>,
    service: &str,
    tx: &SyncSender<Item>,
    tally: &mut EventTally,
) -> bool {
    let mut any = false;
    while let Ok(Some(sample)) = subscriber.receive() {
        any = true;
        let bytes = sample.payload();
        let item = match serde_json::from_slice::<GraphEvent>(bytes) {
            Ok(event) => {
                *tally.by_kind.entry(event.kind.clone()).or_default() += 1;
                Item::Event(event)
            }
            Err(e) => {
                tally.malformed += 1;
                if tally.malformed <= MALFORMED_EVENTS_REPORTED {
                    eprintln!(
                        "recorder: a sample of {} bytes on `{service}` is not a graph event \
                         (JSON with kind, node, at_ns, detail): {e}; skipped",
                        bytes.len()
                    );
                }
                if tally.malformed == MALFORMED_EVENTS_REPORTED {
                    eprintln!(
                        "recorder: further malformed samples on `{service}` are only counted \
                         (`malformed` in each file's `dexflow.events`)"
                    );
                }
                Item::MalformedEvent
            }
        };
        drop(sample);
        // Fails only when the writer has stopped, and `record` reports why it did.
        let _ = tx.send(item);
    }
    any
}

/// The recorder node: subscribes to the launch's streams and to the graph's events in the
/// iceoryx2 domain of `iceoryx`, records until `stop` is set, and returns the files written
/// (several when the recording is split). [`run`] calls it with the run's domain and [`STOP`].
///
/// ```no_run
/// # use std::sync::atomic::AtomicBool;
/// # use dexflow_runtime::launch::NodeLaunch;
/// # use dexflow_runtime::record::recorder::{self, RecorderConfig};
/// # fn example(config: RecorderConfig) -> Result<(), String> {
/// let launch = NodeLaunch {
///     operator: recorder::RECORDER_KIND.to_owned(),
///     config: serde_json::to_value(config).unwrap(),
///     ..NodeLaunch::new("demo", recorder::RECORDER_NODE)
/// };
/// let stop = AtomicBool::new(false);
/// // Another thread sets `stop`; the recorder then writes what it received and closes its files.
/// let files = recorder::record(launch, iceoryx2::config::Config::global_config(), &stop)?;
/// # let _ = files;
/// # Ok(())
/// # }
/// ```
pub fn record(
    launch: NodeLaunch,
    iceoryx: &iceoryx2::config::Config,
    stop: &AtomicBool,
) -> Result<Vec<PathBuf>, String> {
    let config: RecorderConfig = serde_json::from_value(launch.config.clone())
        .map_err(|e| format!("recorder config: {e}"))?;
    let graph = launch.graph.clone();
    if config.spec.nice != 0 {
        // SAFETY: plain syscall on this process.
        let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, config.spec.nice) };
        if rc != 0 {
            eprintln!(
                "recorder: cannot set niceness {}: {}",
                config.spec.nice,
                std::io::Error::last_os_error()
            );
        }
    }
    let node = NodeBuilder::new()
        .config(iceoryx)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("iceoryx2 node: {e:?}"))?;
    let mut streams = Vec::new();
    for (name, input) in &launch.inputs {
        let ty = config.streams.get(name).cloned().unwrap_or_default();
        let Some(kind) = Kind::of_type_name(&ty) else {
            eprintln!(
                "recorder: stream `{name}` has type `{ty}`, which cannot be recorded; skipped"
            );
            continue;
        };
        let port = shm::port_kind(kind)
            .open_input_ipc(&node, &input.edge, input.queue.max(1))
            .map_err(|e| format!("stream `{name}`: {e}"))?;
        streams.push(Stream {
            name: name.clone(),
            topic: format!("/{graph}/{name}"),
            kind,
            port,
            last_seq: None,
            bridged: config.bridged.contains(name),
        });
    }
    let stats_service = open_stats_service(&node, &graph, &launch.node)?;
    let stats_pub = stats_service
        .publisher_builder()
        .create()
        .map_err(|e| format!("statistics publisher: {e:?}"))?;
    let events_service = events::events_service(&graph);
    let events_subscriber = events::open_events_service(&node, &graph)?
        .subscriber_builder()
        .create()
        .map_err(|e| format!("subscriber of `{events_service}`: {e:?}"))?;
    let mut event_tally = EventTally::default();

    let counts = Arc::new(std::sync::Mutex::new(vec![
        StreamCounts::default();
        streams.len()
    ]));
    let queued = Arc::new(AtomicUsize::new(0));
    let budget = (config.spec.queue_mb as usize).saturating_mul(1_000_000);
    // The count bound only stops a flood of tiny samples; the byte budget is the real limit.
    let (tx, rx) = sync_channel::<Item>(65_536);
    let meta: Vec<(String, String, Kind)> = streams
        .iter()
        .map(|s| (s.name.clone(), s.topic.clone(), s.kind))
        .collect();
    let writer = {
        let (counts, queued, config, graph, host) = (
            counts.clone(),
            queued.clone(),
            config.clone(),
            graph.clone(),
            launch.host.clone(),
        );
        let meta = meta.clone();
        std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || write_loop(rx, &config, &graph, &host, &meta, &counts, &queued))
            .map_err(|e| format!("writer thread: {e}"))?
    };

    let pid = std::process::id();
    let started = now_ns();
    let mut last_report = Instant::now() - Duration::from_secs(10);
    let mut received = 0u64;
    let receive = |streams: &mut Vec<Stream>, tx: &SyncSender<Item>, received: &mut u64| -> bool {
        let mut any = false;
        for (i, s) in streams.iter_mut().enumerate() {
            loop {
                match s.port.receive_one() {
                    Ok(true) => {}
                    Ok(false) => break,
                    Err(_) => break,
                }
                any = true;
                *received += 1;
                let Some(raw) = s.port.held() else { break };
                // SAFETY: `raw` is held by this stream's port, opened with `port_kind(s.kind)`.
                let sample = unsafe { shm::take(s.kind, &raw) };
                s.port.release();
                let seq = sample.header().seq;
                let gap = match s.last_seq {
                    // A restarted publisher starts again from 0: not a loss.
                    Some(last) if seq > last => seq - last - 1,
                    _ => 0,
                };
                s.last_seq = Some(seq);
                let size = sample.size();
                let mut c = counts.lock().unwrap_or_else(|p| p.into_inner());
                if s.bridged {
                    c[i].link_lost += gap;
                } else {
                    c[i].lost += gap;
                }
                if queued.load(Ordering::Relaxed) + size > budget {
                    c[i].queue_full += 1;
                    continue;
                }
                drop(c);
                queued.fetch_add(size, Ordering::Relaxed);
                match tx.try_send(Item::Sample(i, sample, size)) {
                    Ok(()) => {}
                    Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                        queued.fetch_sub(size, Ordering::Relaxed);
                        counts.lock().unwrap_or_else(|p| p.into_inner())[i].queue_full += 1;
                    }
                }
            }
        }
        any
    };
    let publish_stats = |received: u64, streams: &[Stream], state: u32| {
        let c = counts.lock().unwrap_or_else(|p| p.into_inner()).clone();
        let mut s: NodeStats = dexflow_schemas::zeroed();
        s.header.capture_ns = now_ns();
        s.node = FrameName::new(&launch.node);
        s.pid = pid;
        s.state = state;
        s.steps = received;
        s.input_count = streams.len().min(MAX_REPORTED_INPUTS) as u32;
        for (i, st) in streams.iter().take(MAX_REPORTED_INPUTS).enumerate() {
            s.inputs[i] = InputStats {
                name: FrameName::new(&st.name),
                received: c[i].written + c[i].queue_full,
                dropped: c[i].dropped(),
                ..Default::default()
            };
        }
        s.rt_applied = 2;
        if let Ok(sample) = stats_pub.loan_uninit() {
            let _ = sample.write_payload(s).send();
        }
    };
    use dexflow_schemas::FrameName;
    while !stop.load(Ordering::SeqCst) {
        let samples = receive(&mut streams, &tx, &mut received);
        let events = receive_events(&events_subscriber, &events_service, &tx, &mut event_tally);
        let any = samples || events;
        if last_report.elapsed() >= Duration::from_secs(1) {
            publish_stats(received, &streams, node_state::RUNNING);
            let _ = tx.try_send(Item::Status);
            last_report = Instant::now();
        }
        if !any {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    // What arrived before the stop is still recorded.
    receive(&mut streams, &tx, &mut received);
    receive_events(&events_subscriber, &events_service, &tx, &mut event_tally);
    drop(tx);
    let result = writer
        .join()
        .map_err(|_| "the writer thread panicked".to_owned())?;
    publish_stats(received, &streams, node_state::RUNNING);
    let c = counts.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let files = result?;
    let secs = (now_ns() - started) as f64 * 1e-9;
    eprintln!(
        "recorder: {} samples of {} streams in {secs:.1} s to {}",
        c.iter().map(|c| c.written).sum::<u64>(),
        streams.len(),
        files
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let mut dropped = 0;
    for (s, c) in streams.iter().zip(&c) {
        if c.dropped() > 0 {
            eprintln!(
                "recorder: `{}` lost {} samples before they reached it and dropped {} (writer behind); {} written",
                s.name, c.lost, c.queue_full, c.written
            );
        }
        if c.link_lost > 0 {
            eprintln!(
                "recorder: `{}` (from another host): {} samples never reached this host (link down or congested)",
                s.name, c.link_lost
            );
        }
        dropped += c.dropped();
    }
    if dropped == 0 {
        eprintln!("recorder: no sample was dropped");
    }
    if event_tally.total() > 0 || event_tally.malformed > 0 {
        let kinds: Vec<String> = event_tally
            .by_kind
            .iter()
            .map(|(k, n)| format!("{n} {k}"))
            .collect();
        let malformed = match event_tally.malformed {
            0 => String::new(),
            n => format!(
                "; {n} samples on `{events_service}` were not graph events and were skipped"
            ),
        };
        eprintln!(
            "recorder: {} graph events written{}{malformed}",
            event_tally.total(),
            if kinds.is_empty() {
                String::new()
            } else {
                format!(" ({})", kinds.join(", "))
            },
        );
    }
    Ok(files)
}

/// The path pattern of one host's recording: `{host}` replaced, or `-<host>` added before the
/// extension when the pattern has no `{host}` (so two hosts never write the same file name).
pub fn host_pattern(pattern: &str, host: Option<&str>) -> String {
    let Some(h) = host else {
        return pattern.replace("{host}", crate::graph::LOCAL_HOST);
    };
    if pattern.contains("{host}") {
        return pattern.replace("{host}", h);
    }
    let path = Path::new(pattern);
    match (path.file_stem(), path.extension()) {
        (Some(stem), Some(ext)) => path
            .with_file_name(format!(
                "{}-{h}.{}",
                stem.to_string_lossy(),
                ext.to_string_lossy()
            ))
            .display()
            .to_string(),
        _ => format!("{pattern}-{h}"),
    }
}

/// The path of file `index` of a recording (`index` only matters when splitting).
pub fn file_path(pattern: &str, graph: &str, time: &str, split: bool, index: u32) -> PathBuf {
    let p = pattern.replace("{graph}", graph).replace("{time}", time);
    if !split {
        return PathBuf::from(p);
    }
    let path = Path::new(&p);
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "recording".into());
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_string())
        .unwrap_or_else(|| "mcap".into());
    path.with_file_name(format!("{stem}_{index:03}.{ext}"))
}

/// UTC wall-clock time as `YYYYMMDD-HHMMSS` and RFC 3339.
pub fn utc_now() -> (String, String) {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    let (hh, mm, ss) = (rem / 3600, rem % 3600 / 60, rem % 60);
    (
        format!("{y:04}{m:02}{d:02}-{hh:02}{mm:02}{ss:02}"),
        format!("{y:04}-{m:02}-{d:02}T{hh:02}:{mm:02}:{ss:02}Z"),
    )
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_owned())
        .unwrap_or_else(|_| "unknown".into())
}

/// A file that counts the bytes written to it (split sizes are sizes on disk).
struct Counted {
    file: File,
    written: Arc<std::sync::atomic::AtomicU64>,
}

impl std::io::Write for Counted {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(b)?;
        self.written.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl std::io::Seek for Counted {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

/// One open MCAP file.
struct OpenFile {
    writer: mcap::Writer<BufWriter<Counted>>,
    on_disk: Arc<std::sync::atomic::AtomicU64>,
    path: PathBuf,
    channels: HashMap<(usize, Role), u16>,
    status_channel: u16,
    events_channel: u16,
    /// Graph events written to this file (and malformed ones skipped while it was open).
    events: EventTally,
    first_log: Option<u64>,
    /// Counts at the moment the file was opened (its drops are the difference).
    counts_at_open: Vec<StreamCounts>,
}

struct Recording<'a> {
    config: &'a RecorderConfig,
    graph: &'a str,
    host: &'a str,
    streams: &'a [(String, String, Kind)],
    time: (String, String),
    start_ns: u64,
    index: u32,
    files: Vec<PathBuf>,
    calibration: BTreeMap<String, serde_json::Value>,
}

fn mcap_err(path: &Path, e: impl std::fmt::Display) -> String {
    format!("{}: {e}", path.display())
}

impl Recording<'_> {
    fn open(&mut self, counts: &[StreamCounts]) -> Result<OpenFile, String> {
        let spec = &self.config.spec;
        let pattern = host_pattern(&spec.path, self.config.host.as_deref());
        let mut path = file_path(
            &pattern,
            self.graph,
            &self.time.0,
            spec.split.is_some(),
            self.index,
        );
        // A recording is never overwritten (a restarted recorder, a second run with a fixed path):
        // the new file gets the first free `.<n>` suffix.
        if path.exists() {
            let stem = path
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default();
            let ext = path
                .extension()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default();
            let mut n = 1;
            while path.with_file_name(format!("{stem}.{n}.{ext}")).exists() {
                n += 1;
            }
            path = path.with_file_name(format!("{stem}.{n}.{ext}"));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| mcap_err(dir, e))?;
        }
        let on_disk = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let file = Counted {
            file: File::create(&path).map_err(|e| mcap_err(&path, e))?,
            written: on_disk.clone(),
        };
        let compression = match spec.compression {
            CompressionSpec::Zstd => Some(mcap::Compression::Zstd),
            CompressionSpec::Lz4 => Some(mcap::Compression::Lz4),
            CompressionSpec::None => None,
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(compression)
            .compression_level(spec.level)
            // The writer thread is the recorder's compressor; more threads would compete with
            // the graph's own nodes for the cores.
            .compression_threads(0)
            .chunk_size(Some(spec.chunk_kib.max(16) * 1024))
            .library(format!("dexflow {}", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| mcap_err(&path, e))?;
        let mut meta = BTreeMap::new();
        meta.insert("graph".to_owned(), self.graph.to_owned());
        meta.insert("host".to_owned(), self.host.to_owned());
        meta.insert("machine".to_owned(), hostname());
        meta.insert(
            "dexflow_version".to_owned(),
            env!("CARGO_PKG_VERSION").to_owned(),
        );
        meta.insert("start_time".to_owned(), self.time.1.clone());
        meta.insert("start_ns".to_owned(), self.start_ns.to_string());
        meta.insert(
            "clock".to_owned(),
            "log and publish times are CLOCK_MONOTONIC ns of the recording machine; start_ns is start_time on that clock".to_owned(),
        );
        writer
            .write_metadata(&Metadata {
                name: "dexflow".into(),
                metadata: meta,
            })
            .map_err(|e| mcap_err(&path, e))?;
        if spec.split.is_some() {
            let mut m = BTreeMap::new();
            m.insert("index".to_owned(), self.index.to_string());
            if let Some(prev) = self.files.last() {
                m.insert("previous".to_owned(), file_name(prev));
            }
            writer
                .write_metadata(&Metadata {
                    name: "dexflow.split".into(),
                    metadata: m,
                })
                .map_err(|e| mcap_err(&path, e))?;
        }
        self.attach(&mut writer, &path)?;
        let mut channels = HashMap::new();
        let mut schemas: HashMap<String, u16> = HashMap::new();
        for (i, (name, topic, kind)) in self.streams.iter().enumerate() {
            for c in kind.channels(topic) {
                let schema = match schemas.get(&c.schema.name) {
                    Some(&id) => id,
                    None => {
                        let id = writer
                            .add_schema(&c.schema.name, c.schema.encoding, &c.schema.data)
                            .map_err(|e| mcap_err(&path, e))?;
                        schemas.insert(c.schema.name.clone(), id);
                        id
                    }
                };
                let mut m = BTreeMap::new();
                m.insert("dexflow.type".to_owned(), kind.type_name());
                m.insert("dexflow.stream".to_owned(), name.clone());
                m.insert("dexflow.role".to_owned(), c.role.as_str().to_owned());
                let id = writer
                    .add_channel(schema, &c.topic, "protobuf", &m)
                    .map_err(|e| mcap_err(&path, e))?;
                channels.insert((i, c.role), id);
            }
        }
        let status_schema = writer
            .add_schema(
                "dexflow.RecorderStatus",
                "jsonschema",
                STATUS_SCHEMA.as_bytes(),
            )
            .map_err(|e| mcap_err(&path, e))?;
        let status_channel = writer
            .add_channel(
                status_schema,
                &format!("/{}/_recorder/status", self.graph),
                "json",
                &BTreeMap::new(),
            )
            .map_err(|e| mcap_err(&path, e))?;
        // Every file, also each part of a split recording, declares the events channel before
        // its first message, as it does every stream's.
        let events_schema = writer
            .add_schema(
                events::EVENT_SCHEMA_NAME,
                "jsonschema",
                events::EVENT_JSON_SCHEMA.as_bytes(),
            )
            .map_err(|e| mcap_err(&path, e))?;
        let mut m = BTreeMap::new();
        m.insert("dexflow.role".to_owned(), "event".to_owned());
        m.insert(
            "dexflow.service".to_owned(),
            events::events_service(self.graph),
        );
        let events_channel = writer
            .add_channel(events_schema, &events::events_topic(self.graph), "json", &m)
            .map_err(|e| mcap_err(&path, e))?;
        self.files.push(path.clone());
        Ok(OpenFile {
            writer,
            on_disk,
            path,
            channels,
            status_channel,
            events_channel,
            events: EventTally::default(),
            first_log: None,
            counts_at_open: counts.to_vec(),
        })
    }

    fn attach(
        &self,
        writer: &mut mcap::Writer<BufWriter<Counted>>,
        path: &Path,
    ) -> Result<(), String> {
        let graph_file = Path::new(&self.config.graph_file);
        let base = graph_file.parent().unwrap_or(Path::new("."));
        let mut files = vec![(graph_file.to_path_buf(), "application/yaml")];
        for a in &self.config.spec.attachments {
            let media = if a.ends_with(".urdf") || a.ends_with(".xml") {
                "application/xml"
            } else if a.ends_with(".json") {
                "application/json"
            } else if a.ends_with(".yaml") || a.ends_with(".yml") {
                "application/yaml"
            } else {
                "application/octet-stream"
            };
            files.push((base.join(a), media));
        }
        for (f, media) in files {
            let data = std::fs::read(&f).map_err(|e| format!("attachment {}: {e}", f.display()))?;
            writer
                .attach(&mcap::Attachment {
                    log_time: self.start_ns,
                    create_time: self.start_ns,
                    name: file_name(&f),
                    media_type: media.to_owned(),
                    data: data.into(),
                })
                .map_err(|e| mcap_err(path, e))?;
        }
        Ok(())
    }

    fn close(&mut self, mut f: OpenFile, counts: &[StreamCounts]) -> Result<(), String> {
        let mut drops = BTreeMap::new();
        let mut detail = BTreeMap::new();
        let mut total = 0;
        for (i, (name, topic, _)) in self.streams.iter().enumerate() {
            let (now, then) = (counts[i], f.counts_at_open[i]);
            let d = now.dropped() - then.dropped();
            total += d;
            drops.insert(topic.clone(), d.to_string());
            detail.insert(
                format!("{name}/written"),
                (now.written - then.written).to_string(),
            );
            detail.insert(format!("{name}/lost"), (now.lost - then.lost).to_string());
            if self.config.bridged.contains(name) {
                detail.insert(
                    format!("{name}/link_lost"),
                    (now.link_lost - then.link_lost).to_string(),
                );
            }
            detail.insert(
                format!("{name}/queue_full"),
                (now.queue_full - then.queue_full).to_string(),
            );
        }
        drops.insert("total".to_owned(), total.to_string());
        let path = f.path.clone();
        let w = &mut f.writer;
        w.write_metadata(&Metadata {
            name: "dexflow.drops".into(),
            metadata: drops,
        })
        .map_err(|e| mcap_err(&path, e))?;
        w.write_metadata(&Metadata {
            name: "dexflow.counts".into(),
            metadata: detail,
        })
        .map_err(|e| mcap_err(&path, e))?;
        w.write_metadata(&Metadata {
            name: "dexflow.events".into(),
            metadata: f.events.metadata(),
        })
        .map_err(|e| mcap_err(&path, e))?;
        if !self.calibration.is_empty() {
            let json = serde_json::to_vec_pretty(&self.calibration).unwrap_or_default();
            w.attach(&mcap::Attachment {
                log_time: self.start_ns,
                create_time: now_ns(),
                name: "calibration.json".into(),
                media_type: "application/json".into(),
                data: json.into(),
            })
            .map_err(|e| mcap_err(&path, e))?;
        }
        w.finish().map_err(|e| mcap_err(&path, e))?;
        let mut inner = f.writer.into_inner();
        std::io::Write::flush(&mut inner).map_err(|e| mcap_err(&path, e))?;
        inner
            .get_ref()
            .file
            .sync_all()
            .map_err(|e| mcap_err(&path, e))?;
        Ok(())
    }

    fn note_calibration(&mut self, stream: usize, sample: &Sample) {
        let Sample::Rgbd(h, _) = sample else { return };
        let (name, _, _) = &self.streams[stream];
        if self.calibration.contains_key(name) {
            return;
        }
        let k = &h.intrinsics;
        let mut entry = serde_json::json!({
            "frame_id": h.frame_id.as_str(),
            "width": h.width, "height": h.height,
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
            "depth_scale_m": h.depth_scale_m,
        });
        // The config of the node that made the frames (camera extrinsics, table plane, ...), and
        // of every point-cloud node (they hold the chest-to-camera extrinsic).
        let node = name.split('/').next().unwrap_or("");
        if let Some(c) = self.config.node_configs.get(node) {
            entry["source_config"] = c.clone();
        }
        self.calibration.insert(name.clone(), entry);
        for (n, c) in &self.config.node_configs {
            if c.get("camera_in_chest").is_some() || c.get("table_plane").is_some() {
                self.calibration.insert(format!("{n} (config)"), c.clone());
            }
        }
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default()
}

const STATUS_SCHEMA: &str = r#"{"type":"object","title":"dexflow recorder status","properties":{"elapsed_s":{"type":"number"},"queued_bytes":{"type":"integer"},"streams":{"type":"object","additionalProperties":{"type":"object","properties":{"written":{"type":"integer"},"lost":{"type":"integer"},"queue_full":{"type":"integer"},"link_lost":{"type":"integer"}}}}}}"#;

fn write_loop(
    rx: Receiver<Item>,
    config: &RecorderConfig,
    graph: &str,
    host: &str,
    streams: &[(String, String, Kind)],
    counts: &std::sync::Mutex<Vec<StreamCounts>>,
    queued: &AtomicUsize,
) -> Result<Vec<PathBuf>, String> {
    let start_ns = now_ns();
    let mut rec = Recording {
        config,
        graph,
        host,
        streams,
        time: utc_now(),
        start_ns,
        index: 0,
        files: Vec::new(),
        calibration: BTreeMap::new(),
    };
    let snapshot = || counts.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let mut file = rec.open(&snapshot())?;
    let mut encoded: Vec<Encoded> = Vec::new();
    let mut last_flush = Instant::now();
    let flush_every = Duration::from_millis(config.spec.flush_ms.max(1));
    let split = config.spec.split.clone().unwrap_or_default();
    let max_bytes = split.max_mb.map(|mb| (mb * 1e6) as u64);
    let max_ns = split.max_s.map(|s| (s * 1e9) as u64);
    let mut event_sequence = 0u32;
    loop {
        let item = match rx.recv_timeout(flush_every) {
            Ok(item) => Some(item),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => None,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        };
        match item {
            Some(Item::Sample(i, sample, size)) => {
                let log = sample.header().capture_ns;
                // Split between samples, never inside one (an RGB-D frame's colour and depth stay
                // together), so no message is lost or repeated at a seam.
                // Sizes on disk (compressed), to within the chunk being filled.
                let full = max_bytes.is_some_and(|m| file.on_disk.load(Ordering::Relaxed) >= m)
                    || max_ns.is_some_and(|m| {
                        file.first_log.is_some_and(|f| log.saturating_sub(f) >= m)
                    });
                if full {
                    let c = snapshot();
                    rec.close(file, &c)?;
                    rec.index += 1;
                    file = rec.open(&c)?;
                }
                rec.note_calibration(i, &sample);
                encoded.clear();
                codec::encode(&sample, &mut encoded);
                for e in &encoded {
                    let Some(&channel_id) = file.channels.get(&(i, e.role)) else {
                        continue;
                    };
                    file.writer
                        .write_to_known_channel(
                            &MessageHeader {
                                channel_id,
                                sequence: e.sequence,
                                log_time: e.log_time,
                                publish_time: e.publish_time,
                            },
                            &e.data,
                        )
                        .map_err(|err| mcap_err(&file.path, err))?;
                }
                file.first_log.get_or_insert(log);
                queued.fetch_sub(size, Ordering::Relaxed);
                counts.lock().unwrap_or_else(|p| p.into_inner())[i].written += 1;
            }
            Some(Item::Status) => {
                let c = snapshot();
                let mut per = serde_json::Map::new();
                for (s, c) in streams.iter().zip(&c) {
                    per.insert(s.0.clone(), serde_json::to_value(c).unwrap_or_default());
                }
                let status = serde_json::json!({
                    "elapsed_s": (now_ns() - start_ns) as f64 * 1e-9,
                    "queued_bytes": queued.load(Ordering::Relaxed),
                    "streams": per,
                });
                let t = now_ns();
                file.writer
                    .write_to_known_channel(
                        &MessageHeader {
                            channel_id: file.status_channel,
                            sequence: 0,
                            log_time: t,
                            publish_time: t,
                        },
                        status.to_string().as_bytes(),
                    )
                    .map_err(|err| mcap_err(&file.path, err))?;
            }
            Some(Item::Event(event)) => {
                let data = serde_json::to_vec(&event).map_err(|e| {
                    format!(
                        "graph event `{}` of node `{}`: cannot write it as JSON: {e}",
                        event.kind, event.node
                    )
                })?;
                // The event's own time (CLOCK_MONOTONIC, like every capture stamp), not the
                // time it reached the recorder.
                file.writer
                    .write_to_known_channel(
                        &MessageHeader {
                            channel_id: file.events_channel,
                            sequence: event_sequence,
                            log_time: event.at_ns,
                            publish_time: event.at_ns,
                        },
                        &data,
                    )
                    .map_err(|err| mcap_err(&file.path, err))?;
                event_sequence = event_sequence.wrapping_add(1);
                *file.events.by_kind.entry(event.kind).or_default() += 1;
            }
            Some(Item::MalformedEvent) => file.events.malformed += 1,
            None => {}
        }
        if last_flush.elapsed() >= flush_every {
            // Closes the chunk and hands it to the OS: a killed recorder loses at most this.
            file.writer.flush().map_err(|e| mcap_err(&file.path, e))?;
            last_flush = Instant::now();
        }
    }
    let c = snapshot();
    rec.close(file, &c)?;
    Ok(rec.files)
}
