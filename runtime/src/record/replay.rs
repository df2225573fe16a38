//! Playing a recording back into a graph: `dexflow replay FILE --graph GRAPH`.
//!
//! The recorded streams of the chosen nodes (by default: the graph's source nodes, those with no
//! inputs, whose every output is in the file) are published on those nodes' services, and the
//! rest of the graph runs as usual on the recorded data. Samples are decoded back to their
//! shared-memory types exactly ([`super::codec::Decoder`]). Timing follows the log times:
//! at the original pace, faster or slower (`speed`), as fast as possible, or one tick per
//! Enter (`step`). Unless `keep_stamps` is set, stamps are moved to the replay's clock (the
//! same shift for capture, origin and depth stamps), so deadlines and resampling downstream see
//! live-looking data; sequence numbers are kept.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::Read;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::*;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader};

use super::codec::{Decoder, Kind, Role, Sample};
use super::shm;
use crate::clock::now_ns;
use crate::graph::CheckedGraph;
use crate::launch::plan;
use crate::port::OutputPort;

/// Streams an MCAP file record by record, in constant memory.
pub struct McapStream {
    file: File,
    reader: LinearReader,
    done: bool,
}

impl std::fmt::Debug for McapStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapStream")
            .field("done", &self.done)
            .finish()
    }
}

impl McapStream {
    /// Opens a file.
    pub fn open(path: &Path) -> Result<Self, String> {
        let file = File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(Self {
            file,
            reader: LinearReader::new(),
            done: false,
        })
    }

    /// Calls `f` with the next record; `Ok(false)` at the end of the file. A truncated file
    /// gives an error after its last complete record.
    pub fn next(&mut self, f: &mut dyn FnMut(Record<'_>)) -> Result<bool, String> {
        if self.done {
            return Ok(false);
        }
        loop {
            match self.reader.next_event() {
                None => {
                    self.done = true;
                    return Ok(false);
                }
                Some(Err(e)) => {
                    self.done = true;
                    return Err(format!(
                        "{e} (a recording cut short, e.g. by a killed recorder, can be repaired with `dexflow mcap recover`)"
                    ));
                }
                Some(Ok(LinearReadEvent::ReadRequest(n))) => {
                    let buf = self.reader.insert(n);
                    let got = self.file.read(buf).map_err(|e| e.to_string())?;
                    self.reader.notify_read(got);
                }
                Some(Ok(LinearReadEvent::Record { data, opcode })) => {
                    let r = mcap::parse_record(opcode, data).map_err(|e| e.to_string())?;
                    f(r);
                    return Ok(true);
                }
            }
        }
    }
}

/// A recorded stream: its channels' roles by channel id.
#[derive(Debug, Clone)]
pub struct RecordedStream {
    /// `node/output`.
    pub stream: String,
    /// Its kind.
    pub kind: Kind,
}

/// The dexflow streams of a recording, from its channel records (the recorder declares every
/// channel before the first message). Channels without `dexflow.*` metadata are ignored.
pub fn streams_of(path: &Path) -> Result<BTreeMap<String, Kind>, String> {
    let mut s = McapStream::open(path)?;
    let mut out = BTreeMap::new();
    let mut seen_message = false;
    while !seen_message {
        let more = s.next(&mut |r| match r {
            Record::Channel(c) => {
                if let (Some(stream), Some(kind)) = (
                    c.metadata.get("dexflow.stream"),
                    c.metadata
                        .get("dexflow.type")
                        .and_then(|t| Kind::of_type_name(t)),
                ) {
                    out.insert(stream.clone(), kind);
                }
            }
            Record::Message { .. } => seen_message = true,
            _ => {}
        });
        match more {
            Ok(true) => {}
            Ok(false) => break,
            Err(e) if !out.is_empty() => {
                let _ = e;
                break;
            }
            Err(e) => return Err(format!("{}: {e}", path.display())),
        }
    }
    Ok(out)
}

/// The nodes a recording stands in for by default: source nodes (no inputs) whose every output
/// is in it.
pub fn default_replaced(g: &CheckedGraph, recorded: &BTreeMap<String, Kind>) -> BTreeSet<String> {
    g.nodes
        .iter()
        .filter(|(id, n)| {
            g.spec.nodes[*id].inputs.is_empty()
                && !n.description.outputs.is_empty()
                && n.description
                    .outputs
                    .iter()
                    .all(|o| recorded.contains_key(&format!("{id}/{}", o.name)))
        })
        .map(|(id, _)| id.clone())
        .collect()
}

/// How far (in log time) samples may arrive out of order in a file and still be replayed in order.
const REORDER_NS: u64 = 500_000_000;

/// How to play.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Pace relative to the recording (1 = original); `None`: as fast as possible.
    pub speed: Option<f64>,
    /// Wait for a line on stdin before each tick (a group of samples with one log time).
    pub step: bool,
    /// Publish the recorded stamps unchanged.
    pub keep_stamps: bool,
}

/// What a replay did.
#[derive(Debug, Clone, Default)]
pub struct ReplayReport {
    /// Samples published, per stream.
    pub published: BTreeMap<String, u64>,
    /// Messages that could not be decoded, per stream, with the first reason.
    pub undecodable: BTreeMap<String, (u64, String)>,
    /// The file ended early (truncated); the reason.
    pub truncated: Option<String>,
}

/// Publishes the recorded streams of `nodes` from `path` with `g`'s edge parameters, until the
/// file ends or `stop` is set.
pub fn play(
    path: &Path,
    g: &CheckedGraph,
    nodes: &BTreeSet<String>,
    opts: &ReplayOptions,
    stop: &AtomicBool,
) -> Result<ReplayReport, String> {
    let launches = plan(g);
    let config = crate::node_main::iceoryx_config();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("iceoryx2 node: {e:?}"))?;
    let recorded = streams_of(path)?;
    // Output ports of the replaced nodes, by stream.
    let mut ports: HashMap<String, (Kind, Box<dyn OutputPort>)> = HashMap::new();
    for id in nodes {
        let Some(l) = launches.get(id) else {
            return Err(format!("graph `{}` has no node `{id}`", g.spec.graph));
        };
        for (out, edge) in &l.outputs {
            let stream = format!("{id}/{out}");
            let Some(&kind) = recorded.get(&stream) else {
                return Err(format!(
                    "{} has no stream `{stream}`, which node `{id}` publishes",
                    path.display()
                ));
            };
            let port = shm::port_kind(kind)
                .open_output_ipc(&node, edge)
                .map_err(|e| format!("stream `{stream}`: {e}"))?;
            ports.insert(stream, (kind, port));
        }
    }
    let mut report = ReplayReport::default();
    let mut channels: HashMap<u16, (String, Role)> = HashMap::new();
    let mut decoders: HashMap<String, Decoder> = HashMap::new();
    let mut first_log: Option<u64> = None;
    let start = now_ns();
    let mut current_tick: Option<u64> = None;
    let mut file = McapStream::open(path)?;
    let stdin = std::io::stdin();
    let mut pending: Vec<(String, Sample, u64)> = Vec::new();
    // Samples in log-time order: a recorder writes them in the order it received them, which may
    // interleave streams by a few ticks; a window of REORDER_NS puts them back in time order.
    let mut queue: BTreeMap<(u64, u64), (String, Sample)> = BTreeMap::new();
    let mut order = 0u64;
    let mut latest = 0u64;
    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        pending.clear();
        let more = file.next(&mut |r| match r {
            Record::Channel(c) => {
                if let (Some(stream), Some(role)) = (
                    c.metadata.get("dexflow.stream"),
                    c.metadata.get("dexflow.role").and_then(|r| Role::parse(r)),
                ) && ports.contains_key(stream)
                {
                    channels.insert(c.id, (stream.clone(), role));
                }
            }
            Record::Message { header, data } => {
                let Some((stream, role)) = channels.get(&header.channel_id) else {
                    return;
                };
                let kind = ports[stream].0;
                let d = decoders
                    .entry(stream.clone())
                    .or_insert_with(|| Decoder::new(kind));
                match d.push(*role, &data) {
                    Ok(Some(s)) => {
                        let t = s.header().capture_ns;
                        pending.push((stream.clone(), s, t));
                    }
                    Ok(None) => {}
                    Err(e) => {
                        let u = report
                            .undecodable
                            .entry(stream.clone())
                            .or_insert((0, e.to_string()));
                        u.0 += 1;
                    }
                }
            }
            _ => {}
        });
        let more = match more {
            Ok(m) => m,
            Err(e) => {
                report.truncated = Some(e);
                false
            }
        };
        for (stream, sample, log) in pending.drain(..) {
            latest = latest.max(log);
            order += 1;
            queue.insert((log, order), (stream, sample));
        }
        while let Some(entry) = queue.first_entry() {
            let log = entry.key().0;
            if more && log.saturating_add(REORDER_NS) > latest {
                break;
            }
            let (stream, mut sample) = entry.remove();
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let first = *first_log.get_or_insert(log);
            let rel = log.saturating_sub(first);
            let rel_out = match opts.speed {
                Some(s) if s > 0.0 => (rel as f64 / s) as u64,
                _ => rel,
            };
            if opts.step && current_tick != Some(log) {
                current_tick = Some(log);
                eprint!(
                    "replay: tick at +{:.3} s; Enter for the next ",
                    rel as f64 * 1e-9
                );
                let mut line = String::new();
                if stdin.read_line(&mut line).unwrap_or(0) == 0 {
                    stop.store(true, Ordering::Relaxed);
                    break;
                }
            } else if opts.speed.is_some() {
                let due = start + rel_out;
                while now_ns() < due && !stop.load(Ordering::Relaxed) {
                    let left = due - now_ns();
                    std::thread::sleep(Duration::from_nanos(left.min(5_000_000)));
                }
            }
            if !opts.keep_stamps {
                restamp(&mut sample, first, start, opts.speed);
            }
            let (_, port) = ports.get_mut(&stream).expect("opened above");
            if shm::publish(port.as_mut(), &sample).is_ok() {
                *report.published.entry(stream).or_default() += 1;
            }
        }
        if !more {
            break;
        }
    }
    Ok(report)
}

/// Moves a sample's stamps from the recording's clock to the replay's.
fn restamp(sample: &mut Sample, first: u64, start: u64, speed: Option<f64>) {
    let map = |t: u64| -> u64 {
        if t == 0 {
            return 0;
        }
        let rel = t as i128 - first as i128;
        let rel = match speed {
            Some(s) if s > 0.0 => (rel as f64 / s) as i128,
            _ => rel,
        };
        (start as i128 + rel).max(0) as u64
    };
    if let Sample::Rgbd(h, _) = sample {
        h.depth_capture_ns = map(h.depth_capture_ns);
    }
    let h = sample.header_mut();
    h.capture_ns = map(h.capture_ns);
    h.origin_ns = map(h.origin_ns);
}
