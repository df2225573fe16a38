//! The bridge between hosts: every edge of a graph whose producer and reader are placed on
//! different hosts travels over Zenoh ([`dexflow_runtime::crossing`] plans it; this crate is the
//! process, `dexflow node` with kind [`BRIDGE_KIND`]).
//!
//! # What crosses, and how
//! - On the producer's host the bridge subscribes to the stream in shared memory and puts each
//!   sample on the Zenoh key `dexflow/<graph>/<node>/<output>`: the sample's bytes exactly as
//!   they lie in shared memory (header, fixed part, slice elements), with the type name as the
//!   attachment.
//! - On a reader's host the bridge publishes it under the stream's own iceoryx2 service, so the
//!   readers cannot tell it from a local stream. Its sequence number and every stamp arrive: the
//!   stamps (the header's, and those some messages carry besides: [`shm::map_stamps`]) are mapped
//!   to this host's clock with the offset estimate (below), and the publish stamp is the
//!   producer's (mapped), so a reader's publish-to-receive latency spans the network.
//! - Quality of service per edge ([`Qos`]): poses, joints, states, commands and chunks are
//!   *reliable*: Zenoh's reliable (retransmitted, in-order) channel, priority `InteractiveHigh`,
//!   express (never batched behind other data), a queue of 16 batches, and a sample is given up
//!   only when that queue is still full after [`RELIABLE_WAIT_US`] (a cut or saturated link);
//!   the receiver queues. RGB-D frames and point clouds are *latest-only*: priority `DataLow`,
//!   dropped as soon as the link is busy; the sender sends the newest frame it has, the receiver
//!   keeps only the newest. Zenoh queues each priority apart, so a frame never delays a pose.
//!   Nothing uses Zenoh's blocking congestion control: a blocked send stalls the whole session
//!   (keep-alives included) for up to 5 s, which turns a congested link into a lost one.
//!
//! # The link
//! Each bridge holds a Zenoh liveliness token `dexflow/<graph>/_bridge/<host>` and watches its
//! peers'. A peer whose token goes (its session lease, [`BRIDGE_LEASE_MS`], ran out: the link is
//! cut, or the process died) is *down*: a `link_down` graph event is published (and so recorded)
//! with the last sequence number of every stream this bridge carries; Zenoh reconnects by itself
//! (the connecting side retries every [`RETRY_MAX_MS`] at most), and the token's return is a
//! `link_up` event with how long the link was down. Samples of a reliable stream lost meanwhile
//! are a `stream_gap` event (first and last missing sequence numbers). The robot side does not
//! rely on any of this to stop: its inputs from the other host go stale, and the controller's
//! deadline on them holds the robot (`control.dexcap`'s `human` input).
//!
//! # The clock
//! Each bridge answers pings on `dexflow/<graph>/_bridge/<host>/clock` with its own clock, and
//! pings every peer it receives from ([`clock`]: NTP's on-wire estimate with the minimum-delay
//! filter). A stream from a peer is forwarded only once an estimate exists; the estimate in use
//! is a `clock_offset` graph event each time it changes (at most once a second), so a recording
//! holds every offset that was applied, and the peer's original stamps are `local + offset`.

pub mod clock;

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use dexflow_runtime::clock::now_ns;
use dexflow_runtime::crossing::{
    BRIDGE_LEASE_MS, BridgeConfig, BridgedStream, Qos, bridge_token, clock_key, stream_key,
};
use dexflow_runtime::events::{self, GraphEvent};
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::node_main::{STOP, iceoryx_config, install_stop_handlers, quiet_iceoryx};
use dexflow_runtime::port::{EdgeParams, event_service};
use dexflow_runtime::record::codec::Kind;
use dexflow_runtime::record::shm;
use dexflow_runtime::stats::{
    InputStats, MAX_REPORTED_INPUTS, NodeStats, node_state, open_stats_service,
};
use dexflow_schemas::FrameName;
use iceoryx2::prelude::*;
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

pub use dexflow_runtime::crossing::BRIDGE_KIND;

use clock::{Estimate, OffsetFilter, Ping};

/// How long a reliable sample waits for room in its Zenoh queue before it is given up, µs.
pub const RELIABLE_WAIT_US: u64 = 50_000;
/// Longest wait between two reconnection attempts of a connecting bridge, ms.
pub const RETRY_MAX_MS: u64 = 1000;
/// Pings a second to each peer once an estimate exists (faster until then).
const PINGS_PER_S: u64 = 5;
/// How often the estimate in use may change (and a `clock_offset` event be published).
const APPLY_EVERY: Duration = Duration::from_secs(1);
/// A reliable stream's receive queue (Zenoh blocks the link rather than overflow it).
const RELIABLE_QUEUE: usize = 256;
/// Statistics heartbeat period.
const STATS_EVERY: Duration = Duration::from_millis(500);
/// Malformed packets reported one by one per stream before only counting them.
const MALFORMED_REPORTED: u64 = 5;
/// How long a received sample waits for a first clock offset estimate before it is dropped.
const NO_CLOCK_WAIT: Duration = Duration::from_secs(2);

/// Graph event kinds the bridge publishes.
pub mod event_kind {
    /// A peer's bridge became reachable (first time, or again after a cut).
    pub const LINK_UP: &str = "link_up";
    /// A peer's bridge stopped answering (its lease ran out) or left.
    pub const LINK_DOWN: &str = "link_down";
    /// Samples of a reliable stream did not arrive (sequence numbers missing).
    pub const STREAM_GAP: &str = "stream_gap";
    /// The clock offset applied to a peer's stamps changed.
    pub const CLOCK_OFFSET: &str = "clock_offset";
}

/// The bridge node process: runs until SIGINT/SIGTERM. Returns the exit code.
pub fn run(launch: NodeLaunch) -> i32 {
    install_stop_handlers();
    quiet_iceoryx();
    zenoh::init_log_from_env_or("error");
    match bridge(launch, &iceoryx_config(), &STOP) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: bridge: {e}");
            1
        }
    }
}

/// Per-stream counters, shared between a stream's thread and the main loop.
#[derive(Debug, Default)]
struct Counters {
    /// Samples sent or forwarded.
    samples: AtomicU64,
    /// Bytes sent or forwarded.
    bytes: AtomicU64,
    /// Received: sequence numbers that never arrived. Sent (latest-only): frames superseded
    /// before they could be sent.
    missing: AtomicU64,
    /// Received packets that were not a sample of the stream's type.
    malformed: AtomicU64,
    /// Samples that could not be handed to iceoryx2 or Zenoh.
    failures: AtomicU64,
    /// Received: a sample seen again (not forwarded twice).
    duplicates: AtomicU64,
    /// Received: samples dropped because there was no clock offset estimate yet.
    no_clock: AtomicU64,
    /// Last sequence number seen (`u64::MAX`: none).
    last_seq: AtomicU64,
}

impl Counters {
    fn new() -> Self {
        Self {
            last_seq: AtomicU64::new(u64::MAX),
            ..Default::default()
        }
    }
}

/// What the bridge knows of one peer.
#[derive(Debug, Default)]
struct PeerState {
    up: AtomicBool,
    /// The estimate in use for its stamps (`None`: not yet, or lost with the link).
    applied: Mutex<Option<Estimate>>,
}

/// Something a stream thread tells the main loop.
#[derive(Debug)]
enum Note {
    /// A reliable stream's sequence numbers `first..=last` never arrived.
    Gap {
        stream: String,
        peer: String,
        first: u64,
        last: u64,
        at_ns: u64,
    },
    /// A stream thread could not start or stopped on an error.
    Failed { stream: String, why: String },
}

struct Shared {
    graph: String,
    host: String,
    stop: Arc<AtomicBool>,
    peers: BTreeMap<String, PeerState>,
    notes: Mutex<Sender<Note>>,
}

impl Shared {
    fn estimate(&self, peer: &str) -> Option<Estimate> {
        let p = self.peers.get(peer)?;
        *p.applied.lock().unwrap_or_else(|e| e.into_inner())
    }
    fn note(&self, n: Note) {
        let _ = self.notes.lock().unwrap_or_else(|e| e.into_inner()).send(n);
    }
}

/// Runs the bridge of `launch` in the iceoryx2 domain `iceoryx` until `stop` is set.
pub fn bridge(
    launch: NodeLaunch,
    iceoryx: &iceoryx2::config::Config,
    stop: &AtomicBool,
) -> Result<(), String> {
    let config: BridgeConfig =
        serde_json::from_value(launch.config.clone()).map_err(|e| format!("bridge config: {e}"))?;
    let graph = launch.graph.clone();
    let node = NodeBuilder::new()
        .config(iceoryx)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("iceoryx2 node: {e:?}"))?;
    let stats_pub = open_stats_service(&node, &graph, &launch.node)?
        .publisher_builder()
        .create()
        .map_err(|e| format!("statistics publisher: {e:?}"))?;
    let events_pub = events::events_publisher(&node, &graph)?;

    let session = zenoh::open(zenoh_config(&config)?)
        .wait()
        .map_err(|e| format!("cannot open the Zenoh session: {e}"))?;

    let (notes_tx, notes_rx) = channel();
    let thread_stop = Arc::new(AtomicBool::new(false));
    let shared = Arc::new(Shared {
        graph: graph.clone(),
        host: config.host.clone(),
        stop: thread_stop.clone(),
        peers: config
            .peers
            .iter()
            .map(|p| (p.clone(), PeerState::default()))
            .collect(),
        notes: Mutex::new(notes_tx),
    });

    // Our clock, for the peers' pings: the reply is our clock when the ping is taken. Answered
    // from a thread of ours: a reply blocks when the link is congested, and Zenoh's receiving
    // thread must never block.
    let queryable = session
        .declare_queryable(clock_key(&graph, &config.host))
        .with(zenoh::handlers::FifoChannel::new(16))
        .wait()
        .map_err(|e| format!("clock queryable: {e}"))?;
    let clock_stop = thread_stop.clone();
    let clock_thread = std::thread::spawn(move || {
        while !clock_stop.load(Ordering::Relaxed) {
            match queryable.recv_timeout(Duration::from_millis(100)) {
                Ok(Some(q)) => {
                    let t = now_ns();
                    let _ = q
                        .reply(q.key_expr().clone(), t.to_le_bytes().to_vec())
                        .wait();
                }
                Ok(None) => {}
                Err(_) => break,
            }
        }
    });
    let _token = session
        .liveliness()
        .declare_token(bridge_token(&graph, &config.host))
        .wait()
        .map_err(|e| format!("liveliness token: {e}"))?;
    let (live_tx, live_rx) = channel::<(String, bool)>();
    // `dexflow/<graph>/_bridge/`: what a token's key starts with before the host.
    let prefix = bridge_token(&graph, "");
    let live_tx = Mutex::new(live_tx);
    let _liveliness = session
        .liveliness()
        .declare_subscriber(bridge_token(&graph, "*"))
        .history(true)
        .callback(move |s| {
            let key = s.key_expr().as_str();
            if let Some(host) = key.strip_prefix(&prefix) {
                let up = s.kind() == zenoh::sample::SampleKind::Put;
                let _ = live_tx
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .send((host.to_owned(), up));
            }
        })
        .wait()
        .map_err(|e| format!("liveliness subscriber: {e}"))?;

    // One thread per stream: a blocked send or a slow frame never holds up another stream.
    let mut threads = Vec::new();
    let mut rows: Vec<(String, Arc<Counters>)> = Vec::new();
    for (stream, input) in &launch.inputs {
        let Some(s) = config.send.get(stream) else {
            continue;
        };
        let kind = kind_of(stream, s)?;
        let counters = Arc::new(Counters::new());
        rows.push((format!("{stream} >"), counters.clone()));
        let (shared, session, input, stream, iceoryx) = (
            shared.clone(),
            session.clone(),
            input.clone(),
            stream.clone(),
            iceoryx.clone(),
        );
        let qos = s.qos;
        threads.push(std::thread::spawn(move || {
            if let Err(why) = send_stream(
                &shared, &session, &iceoryx, &stream, kind, qos, &input, &counters,
            ) {
                shared.note(Note::Failed { stream, why });
            }
        }));
    }
    for (stream, edge) in &launch.outputs {
        let Some(s) = config.receive.get(stream) else {
            continue;
        };
        let kind = kind_of(stream, s)?;
        let peer = s.peers.iter().next().cloned().unwrap_or_default();
        let counters = Arc::new(Counters::new());
        rows.push((format!("{stream} <"), counters.clone()));
        let (shared, session, edge, stream, iceoryx) = (
            shared.clone(),
            session.clone(),
            edge.clone(),
            stream.clone(),
            iceoryx.clone(),
        );
        let qos = s.qos;
        threads.push(std::thread::spawn(move || {
            if let Err(why) = receive_stream(
                &shared, &session, &iceoryx, &stream, &peer, kind, qos, &edge, &counters,
            ) {
                shared.note(Note::Failed { stream, why });
            }
        }));
    }
    let receives_from: BTreeSet<String> = config
        .receive
        .values()
        .flat_map(|s| s.peers.iter().cloned())
        .collect();

    let pid = std::process::id();
    let publish_stats = |state: u32| {
        let mut s: NodeStats = dexflow_schemas::zeroed();
        s.header.capture_ns = now_ns();
        s.node = FrameName::new(&launch.node);
        s.pid = pid;
        s.state = state;
        s.steps = rows
            .iter()
            .map(|(_, c)| c.samples.load(Ordering::Relaxed))
            .sum();
        s.send_failures = rows
            .iter()
            .map(|(_, c)| c.failures.load(Ordering::Relaxed))
            .sum();
        s.input_count = rows.len().min(MAX_REPORTED_INPUTS) as u32;
        for (i, (name, c)) in rows.iter().take(MAX_REPORTED_INPUTS).enumerate() {
            s.inputs[i] = InputStats {
                name: FrameName::new(name),
                received: c.samples.load(Ordering::Relaxed),
                dropped: c.missing.load(Ordering::Relaxed),
                ..Default::default()
            };
        }
        s.rt_applied = 2;
        if let Ok(sample) = stats_pub.loan_uninit() {
            let _ = sample.write_payload(s).send();
        }
    };
    publish_stats(node_state::RUNNING);
    eprintln!(
        "bridge {}: {} stream(s) out, {} in; peers {}; {}",
        config.host,
        config.send.len(),
        config.receive.len(),
        config.peers.iter().cloned().collect::<Vec<_>>().join(", "),
        describe_endpoints(&config)
    );

    let emit = |kind: &str, detail: serde_json::Value| {
        let event = GraphEvent {
            kind: kind.to_owned(),
            node: launch.node.clone(),
            at_ns: now_ns(),
            detail,
        };
        if let Err(e) = events::publish(&events_pub, &event) {
            eprintln!("bridge: cannot publish a `{kind}` event: {e}");
        }
    };

    let mut filters: BTreeMap<String, OffsetFilter> = config
        .peers
        .iter()
        .map(|p| (p.clone(), OffsetFilter::default()))
        .collect();
    let mut last_ping: BTreeMap<String, Instant> = BTreeMap::new();
    let mut last_apply: BTreeMap<String, Instant> = BTreeMap::new();
    let mut down_since: BTreeMap<String, u64> = BTreeMap::new();
    let mut ever_up: BTreeSet<String> = BTreeSet::new();
    let mut last_stats = Instant::now();
    let mut failed: Option<String> = None;
    while !stop.load(Ordering::SeqCst) {
        // The peers coming and going.
        while let Ok((peer, up)) = live_rx.try_recv() {
            let Some(state) = shared.peers.get(&peer) else {
                continue;
            };
            let was = state.up.swap(up, Ordering::SeqCst);
            if up && !was {
                let first = ever_up.insert(peer.clone());
                let down_for = down_since.remove(&peer).map(|t| now_ns().saturating_sub(t));
                emit(
                    event_kind::LINK_UP,
                    serde_json::json!({
                        "host": config.host,
                        "peer": peer,
                        "first": first,
                        "down_ms": down_for.map(|d| d as f64 / 1e6),
                    }),
                );
                eprintln!(
                    "bridge {}: link to {peer} up{}",
                    config.host,
                    down_for.map_or(String::new(), |d| format!(
                        " after {:.0} ms down",
                        d as f64 / 1e6
                    ))
                );
            } else if !up && was {
                down_since.insert(peer.clone(), now_ns());
                // The peer may come back another process, with another clock.
                if let Some(f) = filters.get_mut(&peer) {
                    f.clear();
                }
                *state.applied.lock().unwrap_or_else(|e| e.into_inner()) = None;
                let last_seq: BTreeMap<&str, Option<u64>> = rows
                    .iter()
                    .map(|(name, c)| {
                        let seq = c.last_seq.load(Ordering::Relaxed);
                        (name.as_str(), (seq != u64::MAX).then_some(seq))
                    })
                    .collect();
                emit(
                    event_kind::LINK_DOWN,
                    serde_json::json!({
                        "host": config.host,
                        "peer": peer,
                        "last_seq": last_seq,
                    }),
                );
                eprintln!("bridge {}: link to {peer} down", config.host);
            }
        }
        // The clock of every peer we receive from.
        for peer in &receives_from {
            let Some(state) = shared.peers.get(peer) else {
                continue;
            };
            if !state.up.load(Ordering::SeqCst) {
                continue;
            }
            let filter = filters.entry(peer.clone()).or_default();
            let have = state
                .applied
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .is_some();
            let every = if have {
                Duration::from_millis(1000 / PINGS_PER_S)
            } else {
                Duration::from_millis(20)
            };
            if last_ping.get(peer).is_some_and(|t| t.elapsed() < every) {
                continue;
            }
            last_ping.insert(peer.clone(), Instant::now());
            if let Some(p) = ping(&session, &graph, peer) {
                filter.add(p);
            }
            let due = !have
                || last_apply
                    .get(peer)
                    .is_none_or(|t| t.elapsed() >= APPLY_EVERY);
            if due && let Some(e) = filter.estimate() {
                let mut applied = state.applied.lock().unwrap_or_else(|e| e.into_inner());
                if *applied != Some(e) {
                    *applied = Some(e);
                    drop(applied);
                    emit(
                        event_kind::CLOCK_OFFSET,
                        serde_json::json!({
                            "host": config.host,
                            "peer": peer,
                            "offset_ns": e.offset_ns,
                            "rtt_ns": e.rtt_ns,
                            "error_bound_ns": e.rtt_ns / 2,
                            "pings": e.pings,
                            "meaning": "peer stamp = local stamp + offset_ns",
                        }),
                    );
                }
                last_apply.insert(peer.clone(), Instant::now());
            }
        }
        // What the stream threads report.
        while let Ok(n) = notes_rx.try_recv() {
            match n {
                Note::Gap {
                    stream,
                    peer,
                    first,
                    last,
                    at_ns,
                } => emit(
                    event_kind::STREAM_GAP,
                    serde_json::json!({
                        "host": config.host,
                        "peer": peer,
                        "stream": stream,
                        "first_missing": first,
                        "last_missing": last,
                        "missing": last - first + 1,
                        "resumed_at_ns": at_ns,
                    }),
                ),
                Note::Failed { stream, why } => {
                    failed = Some(format!("stream `{stream}`: {why}"));
                }
            }
        }
        if failed.is_none()
            && let Some(i) = threads.iter().position(|t| t.is_finished())
        {
            // A stream thread that ended without a note panicked.
            failed = Some(format!("the thread of stream `{}` ended", rows[i].0));
        }
        if failed.is_some() {
            break;
        }
        if last_stats.elapsed() >= STATS_EVERY {
            publish_stats(node_state::RUNNING);
            last_stats = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    publish_stats(node_state::STOPPING);
    thread_stop.store(true, Ordering::SeqCst);
    for t in threads {
        let _ = t.join();
    }
    let _ = clock_thread.join();
    drop(_liveliness);
    drop(_token);
    let _ = session.close().wait();
    let summary: Vec<String> = rows
        .iter()
        .map(|(name, c)| {
            format!(
                "{name} {} samples, {} missing, {} malformed, {} duplicates, {} before a clock estimate, {} failed",
                c.samples.load(Ordering::Relaxed),
                c.missing.load(Ordering::Relaxed),
                c.malformed.load(Ordering::Relaxed),
                c.duplicates.load(Ordering::Relaxed),
                c.no_clock.load(Ordering::Relaxed),
                c.failures.load(Ordering::Relaxed)
            )
        })
        .collect();
    eprintln!("bridge {}: {}", config.host, summary.join("; "));
    match failed {
        Some(why) => Err(why),
        None => Ok(()),
    }
}

fn kind_of(stream: &str, s: &BridgedStream) -> Result<Kind, String> {
    Kind::of_type_name(&s.type_name).ok_or_else(|| {
        format!(
            "stream `{stream}` has type `{}`, which cannot cross hosts",
            s.type_name
        )
    })
}

fn describe_endpoints(c: &BridgeConfig) -> String {
    if c.endpoints.is_discovery() {
        return "LAN discovery".to_owned();
    }
    let mut parts = Vec::new();
    if !c.endpoints.listen.is_empty() {
        parts.push(format!("listening on {}", c.endpoints.listen.join(", ")));
    }
    if !c.endpoints.connect.is_empty() {
        parts.push(format!("connecting to {}", c.endpoints.connect.join(", ")));
    }
    parts.join(", ")
}

/// The Zenoh session config of a bridge: a peer; the given endpoints (and no multicast
/// discovery), or multicast discovery on the LAN; a short lease so that a cut is noticed within
/// the robot side's patience; quick reconnection.
pub fn zenoh_config(c: &BridgeConfig) -> Result<zenoh::Config, String> {
    let mut z = zenoh::Config::default();
    let mut set = |key: &str, value: String| {
        z.insert_json5(key, &value)
            .map_err(|e| format!("Zenoh config `{key}` = {value}: {e}"))
    };
    let list = |l: &[String]| {
        format!(
            "[{}]",
            l.iter()
                .map(|e| format!("{e:?}"))
                .collect::<Vec<_>>()
                .join(",")
        )
    };
    set("mode", "\"peer\"".into())?;
    if c.endpoints.is_discovery() {
        set("scouting/multicast/enabled", "true".into())?;
        set("scouting/gossip/enabled", "true".into())?;
        set("listen/endpoints", "[\"tcp/0.0.0.0:0\"]".into())?;
    } else {
        set("scouting/multicast/enabled", "false".into())?;
        set("scouting/gossip/enabled", "false".into())?;
        set("listen/endpoints", list(&c.endpoints.listen))?;
        set("connect/endpoints", list(&c.endpoints.connect))?;
    }
    set("open/return_conditions/connect_scouted", "false".into())?;
    set("connect/timeout_ms", "-1".into())?;
    set("connect/exit_on_failure", "false".into())?;
    set(
        "connect/retry",
        format!(
            "{{ period_init_ms: 100, period_max_ms: {RETRY_MAX_MS}, period_increase_factor: 2 }}"
        ),
    )?;
    let lease = if c.lease_ms == 0 {
        BRIDGE_LEASE_MS
    } else {
        c.lease_ms
    };
    set("transport/link/tx/lease", lease.to_string())?;
    set("transport/link/tx/keep_alive", "4".into())?;
    // A connection attempt into a black hole gives up after this (the default is 10 s).
    set("transport/unicast/open_timeout", "1000".into())?;
    // Reliable streams: a deep queue, and time to find room in it before a sample is given up.
    set("transport/link/tx/queue/size/interactive_high", "16".into())?;
    set(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        RELIABLE_WAIT_US.to_string(),
    )?;
    // A 1 MB frame is ~16 batches: give the latest-only queue room for one whole frame, and its
    // fragments time to leave on a slower link before the frame is dropped.
    set("transport/link/tx/queue/size/data_low", "16".into())?;
    set(
        "transport/link/tx/queue/congestion_control/drop/max_wait_before_drop_fragments",
        "200000".into(),
    )?;
    Ok(z)
}

/// One ping of a peer's clock (`None`: no answer in time).
fn ping(session: &zenoh::Session, graph: &str, peer: &str) -> Option<Ping> {
    let t1 = now_ns();
    let replies = session
        .get(clock_key(graph, peer))
        .consolidation(zenoh::query::ConsolidationMode::None)
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .timeout(Duration::from_millis(100))
        .wait()
        .ok()?;
    while let Ok(reply) = replies.recv() {
        let t4 = now_ns();
        if let Ok(sample) = reply.result() {
            let bytes = sample.payload().to_bytes();
            let t2 = u64::from_le_bytes(bytes.as_ref().try_into().ok()?);
            return Some(Ping { t1, t2, t4 });
        }
    }
    None
}

/// Sends one stream produced on this host to the peers.
#[allow(clippy::too_many_arguments)]
fn send_stream(
    shared: &Shared,
    session: &zenoh::Session,
    iceoryx: &iceoryx2::config::Config,
    stream: &str,
    kind: Kind,
    qos: Qos,
    input: &InputLaunch,
    counters: &Counters,
) -> Result<(), String> {
    let node = NodeBuilder::new()
        .config(iceoryx)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("iceoryx2 node: {e:?}"))?;
    let mut port = shm::port_kind(kind)
        .open_input_ipc(&node, &input.edge, input.queue.max(1))
        .map_err(|e| e.to_string())?;
    let name = ServiceName::new(&input.edge.service).map_err(|e| format!("{e:?}"))?;
    let listener = event_service(&node, &name, &input.edge)
        .map_err(|e| e.to_string())?
        .listener_builder()
        .create()
        .map_err(|e| format!("listener: {e:?}"))?;
    let (congestion, priority, express) = match qos {
        Qos::Reliable => (CongestionControl::Drop, Priority::InteractiveHigh, true),
        Qos::Latest => (CongestionControl::Drop, Priority::DataLow, false),
    };
    let publisher = session
        .declare_publisher(stream_key(&shared.graph, stream))
        .congestion_control(congestion)
        .priority(priority)
        .express(express)
        .wait()
        .map_err(|e| format!("Zenoh publisher: {e}"))?;
    // The attachment, built once: a clone shares its bytes.
    let type_name = zenoh::bytes::ZBytes::from(kind.type_name().into_bytes());
    let mut buf = Vec::new();
    while !shared.stop.load(Ordering::Relaxed) {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(100));
        loop {
            let mut got = 0u64;
            // Latest-only: skip to the newest sample waiting.
            loop {
                match port.receive_one() {
                    Ok(true) => got += 1,
                    Ok(false) => break,
                    Err(_) => {
                        counters.failures.fetch_add(1, Ordering::Relaxed);
                        break;
                    }
                }
                if qos == Qos::Reliable {
                    break;
                }
            }
            if got == 0 {
                break;
            }
            if got > 1 {
                counters.missing.fetch_add(got - 1, Ordering::Relaxed);
            }
            let Some(raw) = port.held() else {
                break;
            };
            buf.clear();
            // SAFETY: `raw` is held by `port`, opened with `port_kind(kind)`, until `release`.
            let (fixed, elements) = unsafe { shm::bytes_of(kind, &raw) };
            buf.extend_from_slice(fixed);
            buf.extend_from_slice(elements);
            // SAFETY: as above.
            let seq = unsafe { (*raw.header).seq };
            port.release();
            counters.last_seq.store(seq, Ordering::Relaxed);
            let n = buf.len() as u64;
            match publisher
                .put(std::mem::take(&mut buf))
                .attachment(type_name.clone())
                .wait()
            {
                Ok(()) => {
                    counters.samples.fetch_add(1, Ordering::Relaxed);
                    counters.bytes.fetch_add(n, Ordering::Relaxed);
                }
                Err(_) => {
                    counters.failures.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }
    Ok(())
}

/// Receives one stream from its producer's host and publishes it here.
#[allow(clippy::too_many_arguments)]
fn receive_stream(
    shared: &Shared,
    session: &zenoh::Session,
    iceoryx: &iceoryx2::config::Config,
    stream: &str,
    peer: &str,
    kind: Kind,
    qos: Qos,
    edge: &EdgeParams,
    counters: &Counters,
) -> Result<(), String> {
    let node = NodeBuilder::new()
        .config(iceoryx)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("iceoryx2 node: {e:?}"))?;
    let mut port = shm::port_kind(kind)
        .open_output_ipc(&node, edge)
        .map_err(|e| e.to_string())?;
    port.relay_publish_stamps();
    let key = stream_key(&shared.graph, stream);
    let want_type = kind.type_name();
    // The fixed part with its stamps mapped, reused from sample to sample.
    let mut mapped: Vec<u8> = Vec::new();
    let mut forward = |sample: zenoh::sample::Sample| {
        let type_ok = sample
            .attachment()
            .map(|a| a.to_bytes())
            .is_some_and(|a| a.as_ref() == want_type.as_bytes());
        let bytes = sample.payload().to_bytes();
        let parts = if type_ok {
            shm::split_bytes(kind, &bytes).map_err(|e| e.to_string())
        } else {
            let theirs = sample
                .attachment()
                .map(|a| String::from_utf8_lossy(&a.to_bytes()).into_owned())
                .unwrap_or_else(|| "no type".into());
            Err(format!(
                "the sender says `{theirs}`, this host expects `{want_type}`"
            ))
        };
        let (fixed, elements) = match parts {
            Ok(p) => p,
            Err(why) => {
                let n = counters.malformed.fetch_add(1, Ordering::Relaxed) + 1;
                if n <= MALFORMED_REPORTED {
                    eprintln!(
                        "bridge {}: `{stream}` from {peer}: a packet of {} bytes is not a sample: {why}; dropped{}",
                        shared.host,
                        bytes.len(),
                        if n == MALFORMED_REPORTED {
                            " (further ones are only counted)"
                        } else {
                            ""
                        }
                    );
                }
                return;
            }
        };
        // Stamps are compared only after an offset estimate: wait for the first one (pings
        // start with the link, a few tens of ms), but never long: this queue must keep draining,
        // or Zenoh's own receiving thread, which carries the pings' answers too, would block.
        let waited = Instant::now();
        let estimate = loop {
            if let Some(e) = shared.estimate(peer) {
                break Some(e);
            }
            if shared.stop.load(Ordering::Relaxed) || waited.elapsed() > NO_CLOCK_WAIT {
                break None;
            }
            std::thread::sleep(Duration::from_millis(1));
        };
        let Some(estimate) = estimate else {
            let n = counters.no_clock.fetch_add(1, Ordering::Relaxed);
            if n == 0 {
                eprintln!(
                    "bridge {}: `{stream}` from {peer}: no clock offset estimate after {:?} (the peer's clock does not answer); samples are dropped until there is one",
                    shared.host, NO_CLOCK_WAIT
                );
            }
            return;
        };
        // Every message starts with its header, whose first field is the sequence number.
        let seq = u64::from_le_bytes(fixed[..8].try_into().unwrap_or_default());
        let last = counters.last_seq.load(Ordering::Relaxed);
        // The same sample again (a restarted sending bridge hands over the service's history):
        // not forwarded twice.
        if last != u64::MAX && seq == last {
            counters.duplicates.fetch_add(1, Ordering::Relaxed);
            return;
        }
        mapped.clear();
        mapped.extend_from_slice(fixed);
        shm::map_stamps(kind, &mut mapped, &|s| estimate.to_local(s));
        if let Err(e) = shm::publish_bytes(&mut *port, kind, &mapped, elements, &mut |_| {}) {
            let n = counters.failures.fetch_add(1, Ordering::Relaxed) + 1;
            if n <= MALFORMED_REPORTED {
                let why = match e {
                    dexflow_runtime::port::SendFailure::TooLarge => format!(
                        "{} elements, more than the edge's {} (max_slice_len)",
                        elements.len() / shm::layout(kind).1.unwrap_or(1).max(1),
                        edge.max_slice_len
                    ),
                    dexflow_runtime::port::SendFailure::Transport => {
                        "iceoryx2 refused the sample".to_owned()
                    }
                };
                eprintln!(
                    "bridge {}: `{stream}` from {peer}: seq {seq} not published: {why}",
                    shared.host
                );
            }
            return;
        }
        counters.last_seq.store(seq, Ordering::Relaxed);
        // A sequence number that does not grow: the producer restarted; not a loss.
        if last != u64::MAX && seq > last + 1 {
            counters
                .missing
                .fetch_add(seq - last - 1, Ordering::Relaxed);
            if qos == Qos::Reliable {
                shared.note(Note::Gap {
                    stream: stream.to_owned(),
                    peer: peer.to_owned(),
                    first: last + 1,
                    last: seq - 1,
                    at_ns: now_ns(),
                });
            }
        }
        counters.samples.fetch_add(1, Ordering::Relaxed);
        counters
            .bytes
            .fetch_add((fixed.len() + elements.len()) as u64, Ordering::Relaxed);
    };
    let timeout = Duration::from_millis(100);
    match qos {
        Qos::Reliable => {
            let sub = session
                .declare_subscriber(key.clone())
                .with(zenoh::handlers::FifoChannel::new(RELIABLE_QUEUE))
                .wait()
                .map_err(|e| format!("Zenoh subscriber: {e}"))?;
            while !shared.stop.load(Ordering::Relaxed) {
                match sub.recv_timeout(timeout) {
                    Ok(Some(s)) => forward(s),
                    Ok(None) => {}
                    Err(e) => return Err(format!("Zenoh subscriber: {e}")),
                }
            }
        }
        Qos::Latest => {
            let sub = session
                .declare_subscriber(key.clone())
                .with(zenoh::handlers::RingChannel::new(1))
                .wait()
                .map_err(|e| format!("Zenoh subscriber: {e}"))?;
            while !shared.stop.load(Ordering::Relaxed) {
                match sub.recv_timeout(timeout) {
                    Ok(Some(s)) => forward(s),
                    Ok(None) => {}
                    Err(e) => return Err(format!("Zenoh subscriber: {e}")),
                }
            }
        }
    }
    Ok(())
}
