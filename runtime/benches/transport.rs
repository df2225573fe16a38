//! One-way latency through the Host, next to raw iceoryx2 and a Unix-socket copy of the same payload.
//!
//! ```text
//! cargo bench -p dexflow-runtime --bench transport              # 5 rounds of 1000 samples per case
//! cargo bench -p dexflow-runtime --bench transport -- --quick   # 3 rounds of 100 samples per case
//! ```
//!
//! For each payload (64 B, 640x480x4 = 1.2 MB, 8 MiB) and each path, a publisher in this process
//! sends one sample at a time to a receiver in a child process (this binary, started again with
//! [`RECEIVER_ENV`] set), waits for the receiver's acknowledgement on a pipe, then pauses 1 ms, so
//! queues never build up and every sample finds the receiver idle. The paths:
//!
//! - `host-event`: a source operator stepped by its Host, a sink operator in an input-triggered
//!   Host that sleeps on iceoryx2 events in a WaitSet;
//! - `raw-event`: a plain iceoryx2 `[u8]` publisher with a notifier, a subscriber woken by a
//!   listener in a WaitSet;
//! - `host-spin` / `raw-spin`: the same, with a receiver that busy-polls its subscriber;
//! - `socket`: a `UnixStream` carrying an 8-byte stamp and the payload, read in full (a copy).
//!
//! Every writer writes one byte per 4 KiB page of the payload before stamping; every receiver
//! stamps as soon as the payload is available to it (for the socket: when the last byte is read),
//! then reads one byte per page and checks it. Latency is receive stamp minus publish stamp, both
//! CLOCK_MONOTONIC, recorded in full (no sampling) after a short warm-up. The cases run in rounds,
//! each round visiting every case in a rotated order, so that load from other processes on the
//! machine falls on every path alike.
//!
//! The run prints a table and whether each target of the transport issue was met, and writes
//! everything to `target/bench/transport.json`. A missed target is a figure, not a failure.

use core::mem::MaybeUninit;
use core::sync::atomic::{AtomicBool, Ordering};
use core::time::Duration;
use std::collections::BTreeMap;
use std::io::{ErrorKind, Read, Write};
use std::os::fd::{AsRawFd, RawFd};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use dexflow_runtime::clock::now_ns;
use dexflow_runtime::graph::{LOCAL_HOST, MissPolicy, RestartSpec, RtSpec};
use dexflow_runtime::histogram::{Histogram, Summary};
use dexflow_runtime::host::Host;
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::node_main::{iceoryx_config, quiet_iceoryx};
use dexflow_runtime::operator::{
    Ctx, InitError, Operator, PortDecl, SliceInput, SliceOutput, Step, StepError,
};
use dexflow_runtime::port::EdgeParams;
use dexflow_schemas::{Header, Plain, SliceMessage, Stamped, ZeroCopySend};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::json;

/// Set in a child process: the [`ReceiverCase`] it measures, as JSON.
const RECEIVER_ENV: &str = "DEXFLOW_TRANSPORT_BENCH_RECEIVER";

const PAYLOADS: [(&str, usize); 3] = [("64 B", 64), ("1.2 MB", 640 * 480 * 4), ("8 MB", 8 << 20)];
const PATHS: [Path; 5] = [
    Path::HostEvent,
    Path::RawEvent,
    Path::HostSpin,
    Path::RawSpin,
    Path::Socket,
];

/// A writer writes, and a reader reads, one byte in every `PAGE` of a payload.
const PAGE: usize = 4096;
/// Bytes of the publish stamp in front of a socket payload.
const STAMP: usize = 8;
/// Samples per subscriber, subscribers and publishers of every service: small, because shared
/// memory is sized for the maxima (8 MiB x (2 x 2 + 1 history + loans) here).
const BUFFER: usize = 2;
const MAX_SUBSCRIBERS: usize = 2;
const MAX_PUBLISHERS: usize = 1;
/// Pause after each acknowledged sample.
const GAP: Duration = Duration::from_millis(1);
const READY_TIMEOUT_MS: i32 = 10_000;
const ACK_TIMEOUT_MS: i32 = 1_000;
const EXIT_TIMEOUT_MS: i32 = 5_000;
/// Unacknowledged samples after which a case is abandoned.
const MAX_LOST: u64 = 20;
const GRAPH: &str = "transport_bench";

/// Set in a receiver when the publisher closes the receiver's stdin.
static STOP: AtomicBool = AtomicBool::new(false);

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
enum Path {
    HostEvent,
    RawEvent,
    HostSpin,
    RawSpin,
    Socket,
}

impl Path {
    fn label(self) -> &'static str {
        match self {
            Path::HostEvent => "host-event",
            Path::RawEvent => "raw-event",
            Path::HostSpin => "host-spin",
            Path::RawSpin => "raw-spin",
            Path::Socket => "socket",
        }
    }
}

/// What a receiver process measures.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ReceiverCase {
    path: Path,
    bytes: usize,
    warmup: u64,
    samples: u64,
    prefix: String,
    service: String,
    socket: Option<PathBuf>,
}

/// What a receiver process reports on its last stdout line.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ReceiverReport {
    received: u64,
    corrupt: u64,
    latencies_ns: Vec<u64>,
}

// ---------------------------------------------------------------------------------------------
// The payload and the two operators.

/// The fixed part of a [`Bytes`] sample.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dexflow.bench.BytesHeader.v1")]
struct BytesHeader {
    header: Header,
}
impl Stamped for BytesHeader {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}
// SAFETY: one `Header`, integers only.
unsafe impl Plain for BytesHeader {}

/// A byte payload behind a [`BytesHeader`].
#[derive(Debug)]
enum Bytes {}
impl SliceMessage for Bytes {
    type Header = BytesHeader;
    type Element = u8;
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct BytesSourceConfig {
    bytes: usize,
}

/// Publishes one `bytes`-byte sample per step (the bench steps it by hand).
#[derive(Debug)]
struct BytesSource {
    out: SliceOutput<Bytes>,
    bytes: usize,
    sent: u64,
}

impl Operator for BytesSource {
    const KIND: &'static str = "bench.bytes_source";
    type Config = BytesSourceConfig;
    type State = ();
    fn new(config: BytesSourceConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            out: ports.slice_output("out", config.bytes),
            bytes: config.bytes,
            sent: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let pattern = pattern(self.sent);
        ctx.send_slice(&self.out, self.bytes, |_, bytes| {
            for b in bytes.iter_mut().step_by(PAGE) {
                *b = pattern;
            }
        })?;
        self.sent += 1;
        Ok(Step::Continue)
    }
}

#[derive(Debug, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct BytesSinkConfig {
    warmup: u64,
    samples: u64,
}

/// Measures receive time minus publish stamp of every sample it is stepped with.
#[derive(Debug)]
struct BytesSink {
    input: SliceInput<Bytes>,
    recorder: Recorder,
}

impl Operator for BytesSink {
    const KIND: &'static str = "bench.bytes_sink";
    type Config = BytesSinkConfig;
    type State = ();
    fn new(config: BytesSinkConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            input: ports.slice_input("in"),
            recorder: Recorder::new(config.warmup, config.samples),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        if let Some((h, bytes)) = ctx.fresh_slice(&self.input) {
            self.recorder.note(now_ns(), h.header.publish_ns, bytes);
        }
        Ok(Step::Continue)
    }
}

/// The byte a writer puts on every page of sample `seq`.
fn pattern(seq: u64) -> u8 {
    (seq % 251) as u8
}

/// A receiver's figures: the latency of every sample after the warm-up, sent whole to the
/// publisher, which merges the rounds of a case into one histogram.
#[derive(Debug)]
struct Recorder {
    warmup: u64,
    received: u64,
    corrupt: u64,
    latencies_ns: Vec<u64>,
}

impl Recorder {
    fn new(warmup: u64, samples: u64) -> Self {
        Self {
            warmup,
            received: 0,
            corrupt: 0,
            // Allocated up front: recording must not allocate while measuring.
            latencies_ns: Vec::with_capacity(samples as usize),
        }
    }

    /// Notes a sample published at `publish_ns` and available at `now`, reads one byte per page
    /// of it and acknowledges it to the publisher.
    fn note(&mut self, now: u64, publish_ns: u64, bytes: &[u8]) {
        let first = bytes.first().copied().unwrap_or(0);
        if !bytes.iter().step_by(PAGE).all(|&b| b == first) {
            self.corrupt += 1;
        }
        if self.received >= self.warmup {
            self.latencies_ns.push(now.saturating_sub(publish_ns));
        }
        self.received += 1;
        send_byte(b'a');
    }

    fn report(&self) -> ReceiverReport {
        ReceiverReport {
            received: self.received,
            corrupt: self.corrupt,
            latencies_ns: self.latencies_ns.clone(),
        }
    }
}

/// Writes one byte to stdout, the receiver's side of the pipe to the publisher.
fn send_byte(b: u8) {
    let mut out = std::io::stdout().lock();
    let _ = out.write_all(&[b]).and_then(|()| out.flush());
}

// ---------------------------------------------------------------------------------------------
// Shared set-up.

fn err<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> String {
    move |e| format!("{what}: {e:?}")
}

/// The iceoryx2 configuration of this run, isolated by `prefix`.
fn config_for(prefix: &str) -> Result<iceoryx2::config::Config, String> {
    let mut config = iceoryx_config();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(err("iceoryx2 prefix"))?;
    Ok(config)
}

fn edge(case: &ReceiverCase) -> EdgeParams {
    EdgeParams {
        service: case.service.clone(),
        buffer: BUFFER,
        max_subscribers: MAX_SUBSCRIBERS,
        max_publishers: MAX_PUBLISHERS,
        max_slice_len: case.bytes,
    }
}

fn node_launch(node: &str, operator: &str, config: serde_json::Value, spin: bool) -> NodeLaunch {
    NodeLaunch {
        graph: GRAPH.to_owned(),
        node: node.to_owned(),
        operator: operator.to_owned(),
        exe: None,
        config,
        inputs: BTreeMap::new(),
        outputs: BTreeMap::new(),
        rate_hz: None,
        deadline_ns: None,
        on_miss: MissPolicy::Warn,
        spin,
        rt: RtSpec::default(),
        restart: RestartSpec::default(),
        ready_timeout_s: 10.0,
        host: LOCAL_HOST.to_owned(),
        ..NodeLaunch::new(GRAPH, node)
    }
}

fn raw_node(config: &iceoryx2::config::Config, name: &str) -> Result<Node<ipc::Service>, String> {
    let name = NodeName::new(&format!("{GRAPH}/{name}")).map_err(err("node name"))?;
    NodeBuilder::new()
        .name(&name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(err("node"))
}

type RawSubscriber = Subscriber<ipc::Service, [u8], u64>;
type RawPorts =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], u64>;

/// The raw pub/sub service, opened as the Host opens a slice edge; the user header is the stamp.
fn raw_service(node: &Node<ipc::Service>, name: &ServiceName) -> Result<RawPorts, String> {
    node.service_builder(name)
        .publish_subscribe::<[u8]>()
        .user_header::<u64>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(BUFFER)
        .history_size(1)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_publishers(MAX_PUBLISHERS)
        .open_or_create()
        .map_err(err("publish-subscribe service"))
}

fn raw_event(
    node: &Node<ipc::Service>,
    name: &ServiceName,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, String> {
    node.service_builder(name)
        .event()
        .max_listeners(MAX_SUBSCRIBERS)
        .max_notifiers(MAX_PUBLISHERS)
        .open_or_create()
        .map_err(err("event service"))
}

// ---------------------------------------------------------------------------------------------
// The receiver process.

fn receiver_main(text: &str) -> i32 {
    quiet_iceoryx();
    let case: ReceiverCase = match serde_json::from_str(text) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("transport bench: {RECEIVER_ENV} is not a receiver case: {e}");
            return 2;
        }
    };
    // The publisher closes our stdin when it is done.
    std::thread::spawn(|| {
        let _ = std::io::copy(&mut std::io::stdin(), &mut std::io::sink());
        STOP.store(true, Ordering::Release);
    });
    let result = match case.path {
        Path::HostEvent | Path::HostSpin => receive_host(&case),
        Path::RawEvent => receive_raw_event(&case),
        Path::RawSpin => receive_raw_spin(&case),
        Path::Socket => receive_socket(&case),
    };
    match result.and_then(|r| serde_json::to_string(&r).map_err(err("report"))) {
        Ok(line) => {
            println!("\n{line}");
            0
        }
        Err(e) => {
            eprintln!(
                "transport bench receiver ({}, {} B): {e}",
                case.path.label(),
                case.bytes
            );
            1
        }
    }
}

fn receive_host(case: &ReceiverCase) -> Result<ReceiverReport, String> {
    let config = config_for(&case.prefix)?;
    let mut launch = node_launch(
        "sink",
        BytesSink::KIND,
        json!({ "warmup": case.warmup, "samples": case.samples }),
        case.path == Path::HostSpin,
    );
    launch.inputs.insert(
        "in".to_owned(),
        InputLaunch {
            edge: edge(case),
            queue: BUFFER,
            deadline_ns: None,
            trigger: true,
            from: "source/out".to_owned(),
        },
    );
    let mut host =
        Host::<ipc::Service, BytesSink>::launch(launch, &config).map_err(|e| e.to_string())?;
    send_byte(b'R');
    host.run(&STOP).map_err(|e| e.to_string())?;
    Ok(host.operator().recorder.report())
}

fn raw_subscriber(
    case: &ReceiverCase,
    node: &Node<ipc::Service>,
) -> Result<(ServiceName, RawSubscriber), String> {
    let name = ServiceName::new(&case.service).map_err(err("service name"))?;
    let subscriber = raw_service(node, &name)?
        .subscriber_builder()
        .buffer_size(BUFFER)
        .create()
        .map_err(err("subscriber"))?;
    Ok((name, subscriber))
}

fn receive_raw_event(case: &ReceiverCase) -> Result<ReceiverReport, String> {
    let config = config_for(&case.prefix)?;
    let node = raw_node(&config, "raw_sub")?;
    let (name, subscriber) = raw_subscriber(case, &node)?;
    let listener = raw_event(&node, &name)?
        .listener_builder()
        .create()
        .map_err(err("listener"))?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(err("waitset"))?;
    let _guard = waitset
        .attach_notification(&listener)
        .map_err(err("attach"))?;
    let mut recorder = Recorder::new(case.warmup, case.samples);
    send_byte(b'R');
    while !STOP.load(Ordering::Acquire) {
        waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Continue,
                Duration::from_millis(100),
            )
            .map_err(err("wait"))?;
        let _ = listener.try_wait(|_| {});
        while let Some(sample) = subscriber.receive().map_err(err("receive"))? {
            recorder.note(now_ns(), *sample.user_header(), sample.payload());
        }
    }
    Ok(recorder.report())
}

fn receive_raw_spin(case: &ReceiverCase) -> Result<ReceiverReport, String> {
    let config = config_for(&case.prefix)?;
    let node = raw_node(&config, "raw_sub")?;
    let (_, subscriber) = raw_subscriber(case, &node)?;
    let mut recorder = Recorder::new(case.warmup, case.samples);
    send_byte(b'R');
    while !STOP.load(Ordering::Relaxed) {
        match subscriber.receive().map_err(err("receive"))? {
            Some(sample) => recorder.note(now_ns(), *sample.user_header(), sample.payload()),
            None => core::hint::spin_loop(),
        }
    }
    Ok(recorder.report())
}

fn receive_socket(case: &ReceiverCase) -> Result<ReceiverReport, String> {
    let path = case.socket.as_ref().ok_or("no socket path")?;
    let mut stream = UnixStream::connect(path).map_err(err("connect"))?;
    let mut buf = vec![0u8; STAMP + case.bytes];
    let mut recorder = Recorder::new(case.warmup, case.samples);
    send_byte(b'R');
    loop {
        match stream.read_exact(&mut buf) {
            Ok(()) => {}
            Err(e) if e.kind() == ErrorKind::UnexpectedEof => break,
            Err(e) => return Err(format!("read: {e}")),
        }
        let now = now_ns();
        let mut stamp = [0u8; STAMP];
        stamp.copy_from_slice(&buf[..STAMP]);
        recorder.note(now, u64::from_ne_bytes(stamp), &buf[STAMP..]);
    }
    Ok(recorder.report())
}

// ---------------------------------------------------------------------------------------------
// The publisher side.

/// A receiver process and the pipes to it.
struct Receiver {
    child: Child,
    stdin: Option<ChildStdin>,
    stdout: ChildStdout,
}

impl Receiver {
    fn spawn(case: &ReceiverCase) -> Result<Self, String> {
        let exe = std::env::current_exe().map_err(err("current exe"))?;
        let text = serde_json::to_string(case).map_err(err("case"))?;
        let mut child = Command::new(exe)
            .env(RECEIVER_ENV, text)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(err("spawn receiver"))?;
        let stdin = child.stdin.take();
        let Some(stdout) = child.stdout.take() else {
            let _ = child.kill();
            let _ = child.wait();
            return Err("receiver has no stdout".to_owned());
        };
        Ok(Self {
            child,
            stdin,
            stdout,
        })
    }

    /// The next byte from the receiver within `timeout_ms`; `None` on timeout.
    fn byte(&mut self, timeout_ms: i32) -> Result<Option<u8>, String> {
        if !readable(self.stdout.as_raw_fd(), timeout_ms)? {
            return Ok(None);
        }
        let mut b = [0u8; 1];
        match self.stdout.read(&mut b) {
            Ok(1) => Ok(Some(b[0])),
            Ok(_) => Err("the receiver exited".to_owned()),
            Err(e) => Err(format!("reading the receiver: {e}")),
        }
    }

    fn wait_ready(&mut self) -> Result<(), String> {
        match self.byte(READY_TIMEOUT_MS)? {
            Some(b'R') => Ok(()),
            Some(b) => Err(format!("the receiver said {b:#x} instead of being ready")),
            None => Err(format!(
                "the receiver was not ready within {READY_TIMEOUT_MS} ms"
            )),
        }
    }

    /// Whether the receiver acknowledged a sample within the timeout.
    fn wait_ack(&mut self) -> Result<bool, String> {
        match self.byte(ACK_TIMEOUT_MS)? {
            Some(b'a') => Ok(true),
            Some(b) => Err(format!("the receiver said {b:#x} instead of acknowledging")),
            None => Ok(false),
        }
    }

    /// Stops the receiver and takes its report.
    fn finish(&mut self) -> Result<ReceiverReport, String> {
        self.stdin = None;
        let deadline = now_ns() + EXIT_TIMEOUT_MS as u64 * 1_000_000;
        let mut rest = Vec::new();
        let mut chunk = [0u8; 4096];
        loop {
            let left_ms = (deadline.saturating_sub(now_ns()) / 1_000_000) as i32;
            if left_ms == 0 || !readable(self.stdout.as_raw_fd(), left_ms)? {
                return Err(format!(
                    "the receiver did not exit within {EXIT_TIMEOUT_MS} ms"
                ));
            }
            match self.stdout.read(&mut chunk) {
                Ok(0) => break,
                Ok(n) => rest.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(format!("reading the receiver: {e}")),
            }
        }
        let status = self.child.wait().map_err(err("wait for the receiver"))?;
        let text = String::from_utf8_lossy(&rest);
        let line = text.lines().rev().find(|l| l.starts_with('{'));
        match line {
            Some(line) if status.success() => {
                serde_json::from_str(line).map_err(err("receiver report"))
            }
            _ => Err(format!("the receiver failed ({status})")),
        }
    }
}

impl Drop for Receiver {
    fn drop(&mut self) {
        self.stdin = None;
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Whether `fd` becomes readable (or hung up) within `timeout_ms`.
fn readable(fd: RawFd, timeout_ms: i32) -> Result<bool, String> {
    let mut p = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    loop {
        // SAFETY: `p` is one valid, writable pollfd for the duration of the call.
        let rc = unsafe { libc::poll(&mut p, 1, timeout_ms) };
        if rc >= 0 {
            return Ok(rc > 0);
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != ErrorKind::Interrupted {
            return Err(format!("poll: {e}"));
        }
    }
}

/// Sends `total` samples one at a time, each after the previous one was acknowledged and a pause.
/// Returns how many were never acknowledged.
fn drive(
    rx: &mut Receiver,
    total: u64,
    send: &mut dyn FnMut(u64) -> Result<(), String>,
) -> Result<u64, String> {
    let mut lost = 0;
    for seq in 0..total {
        send(seq)?;
        if !rx.wait_ack()? {
            lost += 1;
            if lost >= MAX_LOST {
                return Err(format!(
                    "{lost} samples were not acknowledged within {ACK_TIMEOUT_MS} ms"
                ));
            }
        }
        std::thread::sleep(GAP);
    }
    Ok(lost)
}

/// One round of one case.
#[derive(Debug, Clone)]
struct Measured {
    lost: u64,
    corrupt: u64,
    latencies_ns: Vec<u64>,
}

fn measured(report: ReceiverReport, lost: u64) -> Measured {
    Measured {
        lost,
        corrupt: report.corrupt,
        latencies_ns: report.latencies_ns,
    }
}

fn run_host(case: &ReceiverCase, total: u64) -> Result<Measured, String> {
    let config = config_for(&case.prefix)?;
    let mut launch = node_launch(
        "source",
        BytesSource::KIND,
        json!({ "bytes": case.bytes }),
        false,
    );
    launch.outputs.insert("out".to_owned(), edge(case));
    let mut source =
        Host::<ipc::Service, BytesSource>::launch(launch, &config).map_err(|e| e.to_string())?;
    let mut rx = Receiver::spawn(case)?;
    rx.wait_ready()?;
    let lost = drive(&mut rx, total, &mut |_| {
        source
            .step_at(now_ns())
            .map(|_| ())
            .map_err(|e| e.to_string())
    })?;
    Ok(measured(rx.finish()?, lost))
}

fn run_raw(case: &ReceiverCase, total: u64) -> Result<Measured, String> {
    let config = config_for(&case.prefix)?;
    let node = raw_node(&config, "raw_pub")?;
    let name = ServiceName::new(&case.service).map_err(err("service name"))?;
    let publisher: Publisher<ipc::Service, [u8], u64> = raw_service(&node, &name)?
        .publisher_builder()
        .initial_max_slice_len(case.bytes)
        .allocation_strategy(AllocationStrategy::Static)
        .create()
        .map_err(err("publisher"))?;
    let notifier = match case.path {
        Path::RawEvent => Some(
            raw_event(&node, &name)?
                .notifier_builder()
                .create()
                .map_err(err("notifier"))?,
        ),
        _ => None,
    };
    let mut rx = Receiver::spawn(case)?;
    rx.wait_ready()?;
    let lost = drive(&mut rx, total, &mut |seq| {
        let pattern = pattern(seq);
        let mut sample = publisher
            .loan_slice_uninit(case.bytes)
            .map_err(err("loan"))?;
        let bytes: &mut [MaybeUninit<u8>] = sample.payload_mut();
        for b in bytes.iter_mut().step_by(PAGE) {
            b.write(pattern);
        }
        // SAFETY: as in the Host's slice output: the shared-memory pages hold zeros from the OS or
        // bytes of earlier samples, and every bit pattern is a valid `u8`.
        let mut sample = unsafe { sample.assume_init() };
        *sample.user_header_mut() = now_ns();
        sample.send().map_err(err("send"))?;
        if let Some(n) = &notifier {
            n.notify().map_err(err("notify"))?;
        }
        Ok(())
    })?;
    Ok(measured(rx.finish()?, lost))
}

fn run_socket(case: &ReceiverCase, total: u64) -> Result<Measured, String> {
    let path = case.socket.clone().ok_or("no socket path")?;
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).map_err(err("bind"))?;
    let connected = (|| {
        let mut rx = Receiver::spawn(case)?;
        // The receiver connects before it says it is ready, so `accept` does not wait.
        rx.wait_ready()?;
        let (stream, _) = listener.accept().map_err(err("accept"))?;
        Ok::<_, String>((rx, stream))
    })();
    let _ = std::fs::remove_file(&path);
    drop(listener);
    let (mut rx, mut stream) = connected?;
    let mut buf = vec![0u8; STAMP + case.bytes];
    let lost = drive(&mut rx, total, &mut |seq| {
        let pattern = pattern(seq);
        for b in buf[STAMP..].iter_mut().step_by(PAGE) {
            *b = pattern;
        }
        buf[..STAMP].copy_from_slice(&now_ns().to_ne_bytes());
        stream.write_all(&buf).map_err(err("write"))
    })?;
    // End of stream: the receiver's read loop ends.
    drop(stream);
    Ok(measured(rx.finish()?, lost))
}

// ---------------------------------------------------------------------------------------------
// The report.

/// Every round of one case.
struct Outcome {
    payload: &'static str,
    bytes: usize,
    path: Path,
    latency: Histogram,
    lost: u64,
    corrupt: u64,
    errors: Vec<String>,
}

impl Outcome {
    fn add(&mut self, round: Result<Measured, String>) {
        match round {
            Ok(m) => {
                for &ns in &m.latencies_ns {
                    self.latency.record(ns);
                }
                self.lost += m.lost;
                self.corrupt += m.corrupt;
            }
            Err(e) => self.errors.push(e),
        }
    }

    fn summary(&self) -> Option<Summary> {
        (self.latency.count() > 0).then(|| self.latency.summary())
    }
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn p50_us(outcomes: &[Outcome], bytes: usize, path: Path) -> Option<f64> {
    outcomes
        .iter()
        .find(|o| o.bytes == bytes && o.path == path)
        .and_then(Outcome::summary)
        .map(|s| us(s.p50))
}

/// One figure a target is judged on.
struct Check {
    what: String,
    value: Option<f64>,
    unit: &'static str,
    met: Option<bool>,
}

struct Target {
    name: &'static str,
    checks: Vec<Check>,
}

impl Target {
    /// Missed when a check is missed, else met when every check is; `None` when a figure is missing.
    fn met(&self) -> Option<bool> {
        if self.checks.iter().any(|c| c.met == Some(false)) {
            Some(false)
        } else {
            self.checks.iter().all(|c| c.met.is_some()).then_some(true)
        }
    }
}

fn check(what: String, value: Option<f64>, unit: &'static str, ok: impl Fn(f64) -> bool) -> Check {
    Check {
        what,
        value,
        unit,
        met: value.map(ok),
    }
}

fn ratio(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        _ => None,
    }
}

fn targets(outcomes: &[Outcome]) -> Vec<Target> {
    let (small, large) = (PAYLOADS[0].1, PAYLOADS[2].1);
    let wakeups = [
        ("event", Path::HostEvent, Path::RawEvent),
        ("spin", Path::HostSpin, Path::RawSpin),
    ];
    let mut overhead = Vec::new();
    for (label, bytes) in PAYLOADS {
        for (wake, host, raw) in wakeups {
            let diff = p50_us(outcomes, bytes, host)
                .zip(p50_us(outcomes, bytes, raw))
                .map(|(h, r)| h - r);
            overhead.push(check(
                format!("{label} {wake}: host - raw p50"),
                diff,
                "us",
                |d| d <= 5.0,
            ));
        }
    }
    let growth = wakeups
        .iter()
        .map(|&(wake, host, _)| {
            let r = ratio(p50_us(outcomes, large, host), p50_us(outcomes, small, host));
            check(format!("host-{wake}: 8 MB p50 / 64 B p50"), r, "x", |r| {
                r <= 2.0
            })
        })
        .collect();
    let socket = wakeups
        .iter()
        .map(|&(wake, host, _)| {
            let r = ratio(
                p50_us(outcomes, large, Path::Socket),
                p50_us(outcomes, large, host),
            );
            check(format!("8 MB: socket p50 / host-{wake} p50"), r, "x", |r| {
                r >= 20.0
            })
        })
        .collect();
    vec![
        Target {
            name: "the Host adds <= 5 us at p50 over raw iceoryx2 with the same wake-up",
            checks: overhead,
        },
        Target {
            name: "latency does not grow with payload size: 8 MB p50 <= 2 x 64 B p50",
            checks: growth,
        },
        Target {
            name: "at 8 MB the Host is >= 20 x faster than the Unix-socket copy (p50)",
            checks: socket,
        },
    ]
}

fn print_table(outcomes: &[Outcome]) {
    println!();
    println!(
        "{:<8} {:<11} {:>6} {:>10} {:>10} {:>10} {:>10}",
        "payload", "path", "n", "p50 us", "p99 us", "p99.9 us", "max us"
    );
    for o in outcomes {
        match o.summary() {
            Some(s) => println!(
                "{:<8} {:<11} {:>6} {:>10.1} {:>10.1} {:>10.1} {:>10.1}",
                o.payload,
                o.path.label(),
                s.count,
                us(s.p50),
                us(s.p99),
                us(s.p999),
                us(s.max)
            ),
            None => println!(
                "{:<8} {:<11} {:>6} no figures",
                o.payload,
                o.path.label(),
                0
            ),
        }
    }
    let mut troubles = Vec::new();
    for o in outcomes {
        if o.lost > 0 || o.corrupt > 0 {
            troubles.push(format!(
                "{} {}: {} lost, {} corrupt",
                o.payload,
                o.path.label(),
                o.lost,
                o.corrupt
            ));
        }
        for e in &o.errors {
            troubles.push(format!(
                "{} {}: a round failed: {e}",
                o.payload,
                o.path.label()
            ));
        }
    }
    if troubles.is_empty() {
        println!("every sample arrived, with the bytes it was sent with");
    } else {
        println!("trouble:");
        for t in troubles {
            println!("  {t}");
        }
    }
}

fn print_targets(targets: &[Target]) {
    println!();
    println!("targets");
    for t in targets {
        let verdict = match t.met() {
            Some(true) => "MET",
            Some(false) => "NOT MET",
            None => "NOT EVALUATED",
        };
        println!("  [{verdict}] {}", t.name);
        for c in &t.checks {
            let value = match (c.value, c.unit) {
                (Some(v), "us") => format!("{v:+.1} us"),
                (Some(v), unit) => format!("{v:.2} {unit}"),
                (None, _) => "missing".to_owned(),
            };
            let mark = match c.met {
                Some(true) => "ok",
                Some(false) => "missed",
                None => "-",
            };
            println!("      {:<36} {:>10}  {mark}", c.what, value);
        }
    }
}

fn json_report(run: &Run, outcomes: &[Outcome], targets: &[Target]) -> serde_json::Value {
    let results: Vec<_> = outcomes
        .iter()
        .map(|o| {
            let mut r = json!({
                "payload": o.payload, "bytes": o.bytes, "path": o.path.label(),
                "lost": o.lost, "corrupt": o.corrupt, "errors": o.errors,
            });
            if let Some(s) = o.summary() {
                r["n"] = json!(s.count);
                r["min_ns"] = json!(s.min);
                r["p50_ns"] = json!(s.p50);
                r["p90_ns"] = json!(s.p90);
                r["p99_ns"] = json!(s.p99);
                r["p999_ns"] = json!(s.p999);
                r["max_ns"] = json!(s.max);
                r["mean_ns"] = json!(s.mean);
            }
            r
        })
        .collect();
    let targets: Vec<_> = targets
        .iter()
        .map(|t| {
            let checks: Vec<_> = t
                .checks
                .iter()
                .map(|c| json!({ "what": c.what, "value": c.value, "unit": c.unit, "met": c.met }))
                .collect();
            json!({ "target": t.name, "met": t.met(), "checks": checks })
        })
        .collect();
    json!({
        "bench": "transport",
        "mode": run.mode,
        "rounds": run.rounds,
        "samples_per_round": run.samples,
        "warmup_per_round": run.warmup,
        "gap_ns": GAP.as_nanos() as u64,
        "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "loadavg_start": run.loadavg_start,
        "loadavg_end": loadavg(),
        "latency": "receive stamp minus publish stamp, CLOCK_MONOTONIC, publisher and receiver in separate processes",
        "results": results,
        "targets": targets,
    })
}

/// `target/` of this build: the nearest ancestor of the executable holding `CACHEDIR.TAG`.
fn target_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("CARGO_TARGET_DIR") {
        return PathBuf::from(dir);
    }
    std::env::current_exe()
        .ok()
        .and_then(|exe| {
            exe.ancestors()
                .find(|d| d.join("CACHEDIR.TAG").is_file())
                .map(PathBuf::from)
        })
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../target")))
}

/// Files this run left in /dev/shm (none when every port and node was dropped).
fn leftovers(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|dir| {
            dir.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// Removes what this run's iceoryx2 domain still holds and returns the files that remain.
fn clean_up(prefix: &str) -> Vec<String> {
    let Ok(config) = config_for(prefix) else {
        return leftovers(prefix);
    };
    let mgmt = config.global.node.global_mgmt_suffix.to_string();
    if leftovers(prefix).iter().any(|f| !f.ends_with(&mgmt)) {
        // A receiver that had to be killed leaves its node behind: remove what dead nodes hold.
        if let Ok(node) = raw_node(&config, "cleanup") {
            let _ = node.try_cleanup_dead_nodes();
        }
    }
    // The node counter of a domain outlives its nodes by design; this domain is ours alone.
    // SAFETY: the prefix names this run only, and every node of it (the receivers' included, whose
    // processes have exited) is gone, so no process uses the domain any more.
    let _ = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&config) };
    leftovers(prefix)
}

/// How much a run measures.
struct Run {
    mode: &'static str,
    rounds: u64,
    samples: u64,
    warmup: u64,
    loadavg_start: String,
}

/// The machine's load: figures from a shared machine are only comparable at similar loads.
fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.trim().to_owned())
        .unwrap_or_default()
}

fn main() {
    if let Ok(text) = std::env::var(RECEIVER_ENV) {
        std::process::exit(receiver_main(&text));
    }
    quiet_iceoryx();
    let quick = std::env::args().any(|a| a == "--quick");
    let run = if quick {
        Run {
            loadavg_start: loadavg(),
            mode: "quick",
            rounds: 3,
            samples: 100,
            warmup: 20,
        }
    } else {
        Run {
            loadavg_start: loadavg(),
            mode: "full",
            rounds: 5,
            samples: 1000,
            warmup: 50,
        }
    };
    let pid = std::process::id();
    let prefix = format!("dxbench{pid}_");
    println!(
        "transport latency, {} mode: {} rounds of {} samples per case (after {} warm-up), one in flight, {} ms apart",
        run.mode,
        run.rounds,
        run.samples,
        run.warmup,
        GAP.as_millis()
    );
    println!("load average at start: {}", run.loadavg_start);

    let mut outcomes: Vec<Outcome> = PAYLOADS
        .iter()
        .flat_map(|&(payload, bytes)| {
            PATHS.iter().map(move |&path| Outcome {
                payload,
                bytes,
                path,
                latency: Histogram::new(),
                lost: 0,
                corrupt: 0,
                errors: Vec::new(),
            })
        })
        .collect();
    let started = now_ns();
    for round in 0..run.rounds {
        for (index, &(_, bytes)) in PAYLOADS.iter().enumerate() {
            for k in 0..PATHS.len() {
                let path = PATHS[(k + round as usize) % PATHS.len()];
                let case = ReceiverCase {
                    path,
                    bytes,
                    warmup: run.warmup,
                    samples: run.samples,
                    prefix: prefix.clone(),
                    service: format!("dexflow/{GRAPH}/{round}/{index}/{}", path.label()),
                    socket: (path == Path::Socket).then(|| {
                        std::env::temp_dir().join(format!("dexflow-transport-bench-{pid}.sock"))
                    }),
                };
                let total = run.warmup + run.samples;
                let result = match path {
                    Path::HostEvent | Path::HostSpin => run_host(&case, total),
                    Path::RawEvent | Path::RawSpin => run_raw(&case, total),
                    Path::Socket => run_socket(&case, total),
                };
                if let Some(o) = outcomes
                    .iter_mut()
                    .find(|o| o.bytes == bytes && o.path == path)
                {
                    o.add(result);
                }
            }
        }
        eprintln!(
            "  round {}/{} done after {:.1} s",
            round + 1,
            run.rounds,
            (now_ns() - started) as f64 / 1e9
        );
    }

    let targets = targets(&outcomes);
    print_table(&outcomes);
    print_targets(&targets);

    println!("\nload average at end: {}", loadavg());
    let left = clean_up(&prefix);
    if left.is_empty() {
        println!("/dev/shm: nothing left behind");
    } else {
        println!(
            "\n/dev/shm: {} files left behind with prefix {prefix}: {}",
            left.len(),
            left.join(", ")
        );
    }

    let report = json_report(&run, &outcomes, &targets);
    let dir = target_dir().join("bench");
    let file = dir.join("transport.json");
    let written = std::fs::create_dir_all(&dir).and_then(|()| {
        std::fs::write(
            &file,
            serde_json::to_string_pretty(&report).unwrap_or_default() + "\n",
        )
    });
    match written {
        Ok(()) => println!("results written to {}", file.display()),
        Err(e) => eprintln!("could not write {}: {e}", file.display()),
    }
}
