//! `dexflow bench bridge`: the edges that cross hosts beside the same edges within one host, in
//! one run.
//!
//! Two iceoryx2 domains stand for two hosts (`a`, the producer's, and `b`), joined by two real
//! bridges ([`dexflow_bridge::bridge`], the code `dexflow run --host` starts) over Zenoh on TCP
//! loopback. One publisher in `a` sends three streams, the correction graph's crossing kinds:
//! poses (100 Hz), RGB-D frames (640x360 colour and depth, 20 Hz) and point clouds (1000 points,
//! 20 Hz). Each stream has one subscriber in `a` (within one host: iceoryx2 zero-copy, the
//! baseline) and one in `b` (across: iceoryx2, bridge, Zenoh TCP, bridge, iceoryx2), woken by
//! the stream's event like a node.
//!
//! 1. **Latency**: all three at their rates for `--for`; publish-to-receive per subscriber (the
//!    bridge keeps the producer's publish stamp, mapped by its clock offset estimate, whose error
//!    bound is reported too).
//! 2. **Throughput**: each stream alone, published as fast as the publisher can for
//!    `--saturate`; samples and bytes delivered per second on each path, and the share lost
//!    (latest-only streams drop by design; a reliable one drops only at the bridge's input queue
//!    when Zenoh pushes back).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use dexflow_runtime::clock::now_ns;
use dexflow_runtime::crossing::{BRIDGE_KIND, BridgeConfig, BridgedStream, Qos};
use dexflow_runtime::graph::BridgeSpec;
use dexflow_runtime::histogram::Histogram;
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::port::{EdgeParams, event_service};
use dexflow_runtime::record::codec::{Kind, Sample};
use dexflow_runtime::record::shm;
use dexflow_schemas::{ColoredPoint, PointCloudHeader, Pose, RgbdHeader};
use iceoryx2::prelude::*;

/// Options of `dexflow bench bridge`.
#[derive(Debug)]
pub struct Options {
    /// Length of the latency phase.
    pub duration: Duration,
    /// Length of each stream's throughput phase.
    pub saturate: Duration,
    /// Also write the figures as JSON here.
    pub json: Option<PathBuf>,
}

const GRAPH: &str = "benchbridge";
const W: usize = 640;
const H: usize = 360;
const POINTS: usize = 1000;

#[derive(Debug, Clone, Copy)]
struct Edge {
    name: &'static str,
    kind: Kind,
    rate_hz: f64,
    elements: usize,
}

const EDGES: [Edge; 3] = [
    Edge {
        name: "pose",
        kind: Kind::Pose,
        rate_hz: 100.0,
        elements: 0,
    },
    Edge {
        name: "rgbd",
        kind: Kind::Rgbd,
        rate_hz: 20.0,
        elements: W * H * 5,
    },
    Edge {
        name: "cloud",
        kind: Kind::PointCloud,
        rate_hz: 20.0,
        elements: POINTS,
    },
];

fn stream(e: &Edge) -> String {
    format!("src/{}", e.name)
}

fn params(e: &Edge) -> EdgeParams {
    EdgeParams {
        service: dexflow_runtime::launch::output_service(GRAPH, "src", e.name),
        buffer: if e.elements > 0 { 4 } else { 16 },
        max_subscribers: 4,
        max_publishers: 2,
        max_slice_len: e.elements,
    }
}

fn config(prefix: &str) -> iceoryx2::config::Config {
    let mut c = iceoryx2::config::Config::global_config().clone();
    if let Ok(p) = FileName::new(prefix.as_bytes()) {
        c.global.prefix = p;
    }
    c
}

fn node(c: &iceoryx2::config::Config) -> Result<Node<ipc::Service>> {
    NodeBuilder::new()
        .config(c)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("iceoryx2 node: {e:?}"))
}

fn sample(e: &Edge, seq: u64) -> Sample {
    match e.kind {
        Kind::Pose => {
            let mut p: Pose = dexflow_schemas::zeroed();
            p.header.seq = seq;
            p.header.capture_ns = now_ns();
            p.orientation = [0.0, 0.0, 0.0, 1.0];
            Sample::Pose(p)
        }
        Kind::Rgbd => {
            let mut h: RgbdHeader = dexflow_schemas::zeroed();
            h.header.seq = seq;
            h.header.capture_ns = now_ns();
            h.width = W as u32;
            h.height = H as u32;
            h.has_depth = 1;
            h.depth_scale_m = 0.001;
            Sample::Rgbd(h, vec![(seq % 251) as u8; e.elements])
        }
        _ => {
            let mut h: PointCloudHeader = dexflow_schemas::zeroed();
            h.header.seq = seq;
            h.header.capture_ns = now_ns();
            h.count = POINTS as u32;
            let p = ColoredPoint {
                xyz: [0.1, 0.2, 0.3],
                rgb: [0.5, 0.5, 0.5],
            };
            Sample::PointCloud(h, vec![p; e.elements])
        }
    }
}

/// What one subscriber saw.
#[derive(Debug, Default)]
struct Seen {
    latency: Histogram,
    samples: u64,
    bytes: u64,
    missing: u64,
    last_seq: Option<u64>,
    /// Counting starts when set (after the warm-up), and everything is reset then.
    measuring: bool,
}

/// One subscriber in its own thread, woken by the stream's event.
fn subscribe(
    c: iceoryx2::config::Config,
    e: Edge,
    seen: Arc<Mutex<Seen>>,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Result<()>> {
    std::thread::spawn(move || {
        let n = node(&c)?;
        let p = params(&e);
        let mut port = shm::port_kind(e.kind)
            .open_input_ipc(&n, &p, p.buffer)
            .map_err(|x| anyhow!("{x}"))?;
        let name = ServiceName::new(&p.service).map_err(|x| anyhow!("{x:?}"))?;
        let listener = event_service(&n, &name, &p)
            .map_err(|x| anyhow!("{x}"))?
            .listener_builder()
            .create()
            .map_err(|x| anyhow!("{x:?}"))?;
        while !stop.load(Ordering::Relaxed) {
            let _ = listener.timed_wait(|_| {}, Duration::from_millis(50));
            while let Ok(true) = port.receive_one() {
                let now = now_ns();
                let Some(raw) = port.held() else { break };
                // SAFETY: held by a port of this kind.
                let h = unsafe { *raw.header };
                let bytes = shm::payload_bytes(e.kind, &raw) as u64;
                port.release();
                let mut s = seen.lock().unwrap_or_else(|x| x.into_inner());
                if !s.measuring {
                    s.last_seq = Some(h.seq);
                    continue;
                }
                s.latency.record(now.saturating_sub(h.publish_ns));
                s.samples += 1;
                s.bytes += bytes;
                if let Some(l) = s.last_seq
                    && h.seq > l + 1
                {
                    s.missing += h.seq - l - 1;
                }
                s.last_seq = Some(h.seq);
            }
        }
        Ok(())
    })
}

fn bridge_launch(host: &str, peer: &str, endpoints: BridgeSpec, send: bool) -> NodeLaunch {
    let mut streams = BTreeMap::new();
    let mut inputs = BTreeMap::new();
    let mut outputs = BTreeMap::new();
    for e in &EDGES {
        let qos = Qos::of(e.kind);
        streams.insert(
            stream(e),
            BridgedStream {
                type_name: e.kind.type_name(),
                qos,
                peers: [peer.to_owned()].into(),
            },
        );
        if send {
            inputs.insert(
                stream(e),
                InputLaunch {
                    edge: params(e),
                    queue: match qos {
                        Qos::Reliable => params(e).buffer,
                        Qos::Latest => 1,
                    },
                    deadline_ns: None,
                    trigger: true,
                    from: stream(e),
                },
            );
        } else {
            outputs.insert(stream(e), params(e));
        }
    }
    let config = BridgeConfig {
        host: host.to_owned(),
        peers: [peer.to_owned()].into(),
        endpoints,
        send: if send {
            streams.clone()
        } else {
            BTreeMap::new()
        },
        receive: if send { BTreeMap::new() } else { streams },
        lease_ms: dexflow_runtime::crossing::BRIDGE_LEASE_MS,
    };
    NodeLaunch {
        operator: BRIDGE_KIND.to_owned(),
        config: serde_json::to_value(config).unwrap_or_default(),
        inputs,
        outputs,
        host: host.to_owned(),
        ..NodeLaunch::new(GRAPH, dexflow_runtime::crossing::BRIDGE_NODE)
    }
}

/// Sets a stop flag when dropped, so that an early error return stops the bridge and subscriber
/// threads too.
struct StopOnDrop(Arc<AtomicBool>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// Runs the benchmark.
pub fn run(o: Options) -> Result<std::process::ExitCode> {
    dexflow_runtime::node_main::quiet_iceoryx();
    let tag = std::process::id();
    let (ca, cb) = (
        config(&format!("dfbb{tag}a_")),
        config(&format!("dfbb{tag}b_")),
    );
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .context("a free TCP port")?;
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let bridges_stop = Arc::new(AtomicBool::new(false));
    let _stop_bridges = StopOnDrop(bridges_stop.clone());
    let mut bridges = Vec::new();
    for (host, peer, spec, send, c) in [
        (
            "a",
            "b",
            BridgeSpec {
                listen: vec![endpoint.clone()],
                connect: vec![],
            },
            true,
            ca.clone(),
        ),
        (
            "b",
            "a",
            BridgeSpec {
                listen: vec![],
                connect: vec![endpoint.clone()],
            },
            false,
            cb.clone(),
        ),
    ] {
        let launch = bridge_launch(host, peer, spec, send);
        let stop = bridges_stop.clone();
        bridges.push(std::thread::spawn(move || {
            dexflow_bridge::bridge(launch, &c, &stop)
        }));
    }

    // Subscribers: within host a, and in host b across the bridge.
    let subs_stop = Arc::new(AtomicBool::new(false));
    let _stop_subs = StopOnDrop(subs_stop.clone());
    let mut seen: Vec<[Arc<Mutex<Seen>>; 2]> = Vec::new();
    let mut threads = Vec::new();
    for e in EDGES {
        let pair = [
            Arc::new(Mutex::new(Seen::default())),
            Arc::new(Mutex::new(Seen::default())),
        ];
        threads.push(subscribe(ca.clone(), e, pair[0].clone(), subs_stop.clone()));
        threads.push(subscribe(cb.clone(), e, pair[1].clone(), subs_stop.clone()));
        seen.push(pair);
    }
    // The clock offsets bridge b applied.
    let nb = node(&cb)?;
    let events = dexflow_runtime::events::open_events_service(&nb, GRAPH)
        .map_err(|e| anyhow!(e))?
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let na = node(&ca)?;
    let mut pubs = Vec::new();
    for e in &EDGES {
        pubs.push(
            shm::port_kind(e.kind)
                .open_output_ipc(&na, &params(e))
                .map_err(|x| anyhow!("{x}"))?,
        );
    }
    let mut seqs = [0u64; 3];
    let mut publish = |i: usize| {
        let s = sample(&EDGES[i], seqs[i]);
        seqs[i] += 1;
        shm::publish(&mut *pubs[i], &s).is_ok()
    };

    // Warm-up: until every stream crosses.
    let start = Instant::now();
    println!("dexflow bench bridge: two hosts in one process, Zenoh TCP on loopback ({endpoint})");
    loop {
        for i in 0..EDGES.len() {
            publish(i);
        }
        std::thread::sleep(Duration::from_millis(20));
        let crossed = seen.iter().all(|p| {
            p[1].lock()
                .unwrap_or_else(|x| x.into_inner())
                .last_seq
                .is_some()
        });
        if crossed && start.elapsed() > Duration::from_secs(2) {
            break;
        }
        if start.elapsed() > Duration::from_secs(60) {
            return Err(anyhow!("the streams did not cross the bridge within 60 s"));
        }
    }
    let set_measuring = |on: bool| {
        for p in &seen {
            for s in p {
                let mut s = s.lock().unwrap_or_else(|x| x.into_inner());
                let last = s.last_seq;
                *s = Seen {
                    measuring: on,
                    last_seq: last,
                    ..Seen::default()
                };
            }
        }
    };

    // 1. Latency, all three at their rates.
    println!(
        "latency: pose {} Hz, RGB-D {W}x{H} {} Hz ({:.2} MB), cloud {POINTS} points {} Hz, for {:?}",
        EDGES[0].rate_hz,
        EDGES[1].rate_hz,
        (EDGES[1].elements + core::mem::size_of::<RgbdHeader>()) as f64 / 1e6,
        EDGES[2].rate_hz,
        o.duration
    );
    set_measuring(true);
    let t0 = now_ns();
    let mut next = [t0; 3];
    let mut published = [0u64; 3];
    while now_ns() < t0 + o.duration.as_nanos() as u64 {
        let now = now_ns();
        for i in 0..EDGES.len() {
            if now >= next[i] {
                if publish(i) {
                    published[i] += 1;
                }
                next[i] += (1e9 / EDGES[i].rate_hz) as u64;
            }
        }
        let wake = next.iter().min().copied().unwrap_or(now);
        std::thread::sleep(Duration::from_nanos(
            wake.saturating_sub(now_ns()).max(50_000),
        ));
    }
    std::thread::sleep(Duration::from_millis(300));
    let mut latency_rows = Vec::new();
    for (i, e) in EDGES.iter().enumerate() {
        let [a, b] = &seen[i];
        let (a, b) = (
            a.lock().unwrap_or_else(|x| x.into_inner()),
            b.lock().unwrap_or_else(|x| x.into_inner()),
        );
        let fig = |s: &Seen| {
            serde_json::json!({
                "received": s.samples,
                "missing": s.missing,
                "p50_ms": ms(s.latency.value_at_quantile(0.5)),
                "p90_ms": ms(s.latency.value_at_quantile(0.9)),
                "p99_ms": ms(s.latency.value_at_quantile(0.99)),
                "max_ms": ms(s.latency.max()),
            })
        };
        let ratio = b.latency.value_at_quantile(0.5) as f64
            / a.latency.value_at_quantile(0.5).max(1) as f64;
        latency_rows.push(serde_json::json!({
            "edge": e.name,
            "qos": Qos::of(e.kind).label(),
            "published": published[i],
            "within_host": fig(&a),
            "across_hosts": fig(&b),
            "p50_ratio": ratio,
        }));
    }
    set_measuring(false);

    // 2. Throughput, each stream alone, as fast as the publisher goes.
    let mut throughput_rows = Vec::new();
    for (i, e) in EDGES.iter().enumerate() {
        std::thread::sleep(Duration::from_millis(500));
        set_measuring(true);
        let t = Instant::now();
        let mut n = 0u64;
        while t.elapsed() < o.saturate {
            if publish(i) {
                n += 1;
            }
            // A publisher that outruns every reader only measures iceoryx2's overwrite; yield
            // so the readers and the bridge share the two cores.
            std::thread::yield_now();
        }
        let secs = t.elapsed().as_secs_f64();
        std::thread::sleep(Duration::from_millis(500));
        let [a, b] = &seen[i];
        let (a, b) = (
            a.lock().unwrap_or_else(|x| x.into_inner()),
            b.lock().unwrap_or_else(|x| x.into_inner()),
        );
        let fig = |s: &Seen| {
            serde_json::json!({
                "samples_per_s": s.samples as f64 / secs,
                "mb_per_s": s.bytes as f64 / secs / 1e6,
                "delivered_share": s.samples as f64 / n.max(1) as f64,
                "p50_ms": ms(s.latency.value_at_quantile(0.5)),
            })
        };
        throughput_rows.push(serde_json::json!({
            "edge": e.name,
            "qos": Qos::of(e.kind).label(),
            "published_per_s": n as f64 / secs,
            "within_host": fig(&a),
            "across_hosts": fig(&b),
            "rate_ratio": b.samples as f64 / a.samples.max(1) as f64,
        }));
        drop((a, b));
        set_measuring(false);
    }

    let mut offsets = Vec::new();
    while let Ok(Some(s)) = events.receive() {
        if let Ok(v) = serde_json::from_slice::<serde_json::Value>(s.payload())
            && v["kind"] == "clock_offset"
        {
            offsets.push(v["detail"].clone());
        }
    }
    subs_stop.store(true, Ordering::SeqCst);
    for t in threads {
        t.join().map_err(|_| anyhow!("a subscriber panicked"))??;
    }
    bridges_stop.store(true, Ordering::SeqCst);
    for b in bridges {
        b.join()
            .map_err(|_| anyhow!("a bridge panicked"))?
            .map_err(|e| anyhow!("bridge: {e}"))?;
    }
    drop(pubs);
    drop(events);

    println!();
    println!(
        "{:<6} {:<12} {:>9} | {:>26} | {:>26} | {:>6}",
        "edge", "qos", "sent", "within host p50/p99/max ms", "across p50/p99/max ms", "p50 x"
    );
    for r in &latency_rows {
        let f = |s: &serde_json::Value| {
            format!(
                "{:.3}/{:.3}/{:.3} ({} lost)",
                s["p50_ms"].as_f64().unwrap_or(0.0),
                s["p99_ms"].as_f64().unwrap_or(0.0),
                s["max_ms"].as_f64().unwrap_or(0.0),
                s["missing"]
            )
        };
        println!(
            "{:<6} {:<12} {:>9} | {:>26} | {:>26} | {:>6.1}",
            r["edge"].as_str().unwrap_or(""),
            r["qos"].as_str().unwrap_or(""),
            r["published"],
            f(&r["within_host"]),
            f(&r["across_hosts"]),
            r["p50_ratio"].as_f64().unwrap_or(0.0)
        );
    }
    println!();
    println!(
        "{:<6} {:>12} | {:>30} | {:>30} | {:>6}",
        "edge", "sent/s", "within host /s, MB/s, share", "across /s, MB/s, share", "rate x"
    );
    for r in &throughput_rows {
        let f = |s: &serde_json::Value| {
            format!(
                "{:.0}, {:.1}, {:.0}%",
                s["samples_per_s"].as_f64().unwrap_or(0.0),
                s["mb_per_s"].as_f64().unwrap_or(0.0),
                100.0 * s["delivered_share"].as_f64().unwrap_or(0.0)
            )
        };
        println!(
            "{:<6} {:>12.0} | {:>30} | {:>30} | {:>6.2}",
            r["edge"].as_str().unwrap_or(""),
            r["published_per_s"].as_f64().unwrap_or(0.0),
            f(&r["within_host"]),
            f(&r["across_hosts"]),
            r["rate_ratio"].as_f64().unwrap_or(0.0)
        );
    }
    if let Some(last) = offsets.last() {
        println!(
            "\nclock offset applied by host b: {} ns (error bound {} ns, {} estimates published)",
            last["offset_ns"],
            last["error_bound_ns"],
            offsets.len()
        );
    }
    let report = serde_json::json!({
        "format": "dexflow.bench.bridge.v1",
        "transport": format!("Zenoh TCP on loopback, {endpoint}"),
        "latency_phase_s": o.duration.as_secs_f64(),
        "saturate_phase_s": o.saturate.as_secs_f64(),
        "latency": latency_rows,
        "throughput": throughput_rows,
        "clock_offsets": offsets,
    });
    if let Some(p) = &o.json {
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).ok();
        }
        std::fs::write(p, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("cannot write {}", p.display()))?;
        println!("figures written to {}", p.display());
    }
    Ok(std::process::ExitCode::SUCCESS)
}
