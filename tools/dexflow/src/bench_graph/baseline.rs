//! Transport baselines for `dexflow bench GRAPH`, measured in the same run and at the graph's
//! payload sizes, so that an edge's latency can be read against what the bare transports cost on
//! this machine under this load.
//!
//! Two paths per size, each from this process to a receiver in a child process (the `dexflow`
//! binary started again with [`RECEIVER_ENV`] set):
//!
//! - raw iceoryx2: a `[u8]` publisher and a notifier on services of the same name; the receiver
//!   sleeps in a WaitSet attached to its listener, so it pays the same wake-up as an
//!   input-triggered dexflow node. The publish stamp travels in the first 8 bytes of the payload.
//! - Unix socket: the 8-byte stamp then the payload written to a `UnixStream` (a socketpair whose
//!   other end is the receiver's stdin), read in full by the receiver: a copy.
//!
//! One sample is in flight at a time: the parent sends, waits for the receiver's acknowledgement
//! on its stdout pipe, then pauses [`GAP`], so no queue ever builds up and every sample finds its
//! receiver asleep. The two paths alternate sample by sample, so load from elsewhere on the
//! machine falls on both alike. Every writer writes one byte per 4 KiB page before stamping and
//! every receiver reads one byte per page after stamping (and checks it), so neither side gets
//! its pages for free. Latency is the receiver's `CLOCK_MONOTONIC` stamp minus the writer's; the
//! receiver sends every figure back and the parent builds the histograms.

use std::fmt;
use std::io::{ErrorKind, Read, Write};
use std::os::fd::{AsFd, AsRawFd, OwnedFd};
use std::os::unix::net::UnixStream;
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, ChildStderr, ChildStdin, ChildStdout, Command, ExitCode, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use dexflow_runtime::clock::now_ns;
use dexflow_runtime::histogram::Histogram;
use dexflow_runtime::node_main::{iceoryx_config, quiet_iceoryx, remove_domain_counter_if_unused};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use super::report::{Baseline, Hist};

/// Environment variable that makes the `dexflow` binary act as a baseline receiver process; its
/// value is the case as JSON.
pub const RECEIVER_ENV: &str = "DEXFLOW_BASELINE_RECEIVER";

/// Samples sent before the measured ones: the first few pay for page faults and cold caches.
const WARMUP: usize = 20;
/// A writer writes, and a reader reads, one byte in every `PAGE` bytes of a message.
const PAGE: usize = 4096;
/// Bytes of the publish stamp at the start of every message.
const STAMP: usize = 8;
/// Subscriber buffer: one sample is in flight at a time, and shared memory is sized by it.
const BUFFER: usize = 2;
/// Pause after each acknowledged sample.
const GAP: Duration = Duration::from_millis(1);
/// How long a receiver may take to start and open its side.
const READY_TIMEOUT: Duration = Duration::from_secs(10);
/// How long one sample may take to be acknowledged.
const SAMPLE_TIMEOUT: Duration = Duration::from_secs(10);
/// How long a receiver may take to report and exit after its last sample.
const EXIT_TIMEOUT: Duration = Duration::from_secs(10);
/// A receiver that hears nothing for this long gives up: its parent is stuck or gone. Longer than
/// [`READY_TIMEOUT`], since the first sample waits for the other path's receiver to start.
const IDLE_TIMEOUT: Duration = Duration::from_secs(30);
/// How often a waiting iceoryx2 receiver looks whether its parent has gone.
const POLL: Duration = Duration::from_millis(100);
/// What a receiver writes to its stdout once it can receive.
const READY: u8 = b'R';
/// What a receiver writes to its stdout for every sample.
const ACK: u8 = b'a';

/// The two transports measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
enum Transport {
    Iceoryx2,
    UnixSocket,
}

/// What one receiver process measures: the value of [`RECEIVER_ENV`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Case {
    transport: Transport,
    payload_bytes: u64,
    /// Samples not recorded, sent first.
    warmup: usize,
    /// Samples recorded, after the warm-up.
    samples: usize,
    /// The iceoryx2 service (pub/sub and event); unused by the socket.
    service: String,
}

impl Case {
    fn total(&self) -> usize {
        self.warmup + self.samples
    }

    /// Bytes of one message: the iceoryx2 payload carries the stamp in its first bytes (and so is
    /// never shorter than the stamp), the socket sends the stamp in front of the payload.
    fn message_len(&self) -> Result<usize> {
        let payload = usize::try_from(self.payload_bytes)
            .with_context(|| format!("{self}: the payload does not fit in memory"))?;
        Ok(match self.transport {
            Transport::Iceoryx2 => payload.max(STAMP),
            Transport::UnixSocket => payload.saturating_add(STAMP),
        })
    }
}

impl fmt::Display for Case {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.transport {
            Transport::Iceoryx2 => write!(
                f,
                "raw iceoryx2 baseline at {} B (service {})",
                self.payload_bytes, self.service
            ),
            Transport::UnixSocket => {
                write!(f, "Unix-socket baseline at {} B", self.payload_bytes)
            }
        }
    }
}

/// What a receiver prints on its last stdout line.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Reply {
    /// Samples received, warm-up included.
    received: usize,
    /// Samples whose pages did not hold what the writer wrote.
    corrupt: usize,
    /// Latency of every sample after the warm-up, in order.
    latencies_ns: Vec<u64>,
}

/// The reply in a receiver's stdout after the acknowledgements: the JSON object on its last
/// non-empty line.
fn parse_reply(text: &str) -> Result<Reply> {
    let line = text
        .lines()
        .map(str::trim)
        .rfind(|l| !l.is_empty())
        .context("the receiver printed no report")?;
    // Tolerates acknowledgements in front of the report on the same line.
    let json = line
        .find('{')
        .map(|i| &line[i..])
        .with_context(|| format!("the receiver's last line is not a report: {line:.80}"))?;
    serde_json::from_str(json).context("the receiver's report is not valid")
}

/// The byte a writer puts on every page of sample `seq`; never 0, so that a page nobody wrote
/// (fresh shared memory is zeroed) does not pass for sample 0.
fn pattern(seq: usize) -> u8 {
    1 + (seq % 251) as u8
}

/// The offsets a writer writes and a reader reads: one per page.
fn page_offsets(len: usize) -> impl Iterator<Item = usize> {
    (0..len).step_by(PAGE)
}

/// Writes `pattern` to one byte per page of `msg` (the stamp comes after, over the first one).
fn touch_pages(msg: &mut [u8], pattern: u8) {
    for i in page_offsets(msg.len()) {
        msg[i] = pattern;
    }
}

/// Whether every page of `msg` holds `pattern` (reading one byte per page); the first page's
/// byte lies under the stamp and is not checked.
fn pages_hold(msg: &[u8], pattern: u8) -> bool {
    page_offsets(msg.len())
        .filter(|&i| i >= STAMP)
        .all(|i| msg[i] == pattern)
}

fn write_stamp(msg: &mut [u8], ns: u64) {
    if let Some(head) = msg.get_mut(..STAMP) {
        head.copy_from_slice(&ns.to_ne_bytes());
    }
}

fn read_stamp(msg: &[u8]) -> Option<u64> {
    let head: [u8; STAMP] = msg.get(..STAMP)?.try_into().ok()?;
    Some(u64::from_ne_bytes(head))
}

/// iceoryx2 errors are not all `std::error::Error + Send + Sync`; their Debug form says most.
fn iox<E: fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow!("{what}: {e:?}")
}

fn node(config: &iceoryx2::config::Config, name: &str) -> Result<Node<ipc::Service>> {
    let name = NodeName::new(name).map_err(iox("node name"))?;
    NodeBuilder::new()
        .name(&name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(iox("creating an iceoryx2 node"))
}

type PubSub =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>;
type Event = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// The pub/sub and event services of a case, opened alike on both sides. Safe overflow and a
/// history of one as a dexflow slice edge has them, so that only dexflow's own work differs.
fn services(node: &Node<ipc::Service>, case: &Case) -> Result<(PubSub, Event)> {
    let name = ServiceName::new(&case.service).map_err(iox("service name"))?;
    let pubsub = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(BUFFER)
        .history_size(1)
        .max_subscribers(1)
        .max_publishers(1)
        .open_or_create()
        .map_err(iox("publish-subscribe service"))?;
    let event = node
        .service_builder(&name)
        .event()
        .max_listeners(1)
        .max_notifiers(1)
        .open_or_create()
        .map_err(iox("event service"))?;
    Ok((pubsub, event))
}

// ---------------------------------------------------------------------------------------------
// The parent.

/// Measures both baselines at every size, `samples` samples each (after a short warm-up), with
/// the receiver in a child process started as `exe` with [`RECEIVER_ENV`] set. `progress` gets
/// one short line per case.
///
/// Sizes are measured in increasing order, each once; no sizes or no samples give no baselines.
pub fn measure(
    exe: &Path,
    sizes: &[u64],
    samples: usize,
    progress: &mut dyn FnMut(&str),
) -> Result<Vec<Baseline>> {
    let mut sizes = sizes.to_vec();
    sizes.sort_unstable();
    sizes.dedup();
    if samples == 0 || sizes.is_empty() {
        return Ok(Vec::new());
    }
    let config = iceoryx_config();
    let node = node(&config, "dexflow_baseline_tx")?;
    let mut baselines = Vec::with_capacity(sizes.len());
    let mut result = Ok(());
    for size in sizes {
        match measure_size(exe, &node, size, samples) {
            Ok(b) => {
                progress(&progress_line(&b));
                baselines.push(b);
            }
            Err(e) => {
                result = Err(e);
                break;
            }
        }
    }
    if result.is_err() {
        // A receiver killed on the way leaves its node and ports in shared memory. Its process
        // is gone by now (reaped when its handle dropped).
        let _ = node.try_cleanup_dead_nodes();
    }
    drop(node);
    remove_domain_counter_if_unused(&config);
    result.map(|()| baselines)
}

fn progress_line(b: &Baseline) -> String {
    let us = |h: &Hist| h.summary.p50 as f64 / 1000.0;
    format!(
        "{} B: raw iceoryx2 p50 {:.1} us, unix socket p50 {:.1} us ({} samples)",
        b.payload_bytes,
        us(&b.raw_iceoryx2_ns),
        us(&b.unix_socket_ns),
        b.raw_iceoryx2_ns.summary.count
    )
}

fn measure_size(
    exe: &Path,
    node: &Node<ipc::Service>,
    size: u64,
    samples: usize,
) -> Result<Baseline> {
    let case = |transport| Case {
        transport,
        payload_bytes: size,
        warmup: WARMUP,
        samples,
        service: format!("dexflow/_baseline/{}/{size}", std::process::id()),
    };
    let mut raw = Lane::iceoryx2(exe, node, case(Transport::Iceoryx2))?;
    let mut socket = Lane::socket(exe, case(Transport::UnixSocket))?;
    for seq in 0..raw.case.total() {
        raw.sample(seq)?;
        socket.sample(seq)?;
    }
    Ok(Baseline {
        payload_bytes: size,
        raw_iceoryx2_ns: Hist::of(&raw.finish()?),
        unix_socket_ns: Hist::of(&socket.finish()?),
    })
}

/// The sending side of one path.
#[derive(Debug)]
enum Sender {
    // Boxed: iceoryx2 ports are large, and the enum would be as large for the socket.
    Iceoryx2(Box<IceoryxSender>),
    Socket { stream: UnixStream, msg: Vec<u8> },
}

#[derive(Debug)]
struct IceoryxSender {
    publisher: Publisher<ipc::Service, [u8], ()>,
    notifier: Notifier<ipc::Service>,
    len: usize,
    /// The receiver's stdin, held only to be closed: that tells the receiver to stop.
    _stdin: ChildStdin,
}

impl Sender {
    fn send(&mut self, seq: usize) -> Result<()> {
        let pattern = pattern(seq);
        match self {
            Sender::Iceoryx2(tx) => {
                let mut sample = tx
                    .publisher
                    .loan_slice_uninit(tx.len)
                    .map_err(iox("loaning a sample"))?;
                let payload = sample.payload_mut();
                for i in page_offsets(payload.len()) {
                    payload[i].write(pattern);
                }
                for (b, s) in payload.iter_mut().zip(now_ns().to_ne_bytes()) {
                    b.write(s);
                }
                // SAFETY: every bit pattern is a valid `u8`, and the bytes not written hold what
                // the shared memory held (zeros from the OS or earlier samples), as in dexflow's
                // own slice outputs, which write only what the producer writes.
                let sample = unsafe { sample.assume_init() };
                sample.send().map_err(iox("sending"))?;
                tx.notifier.notify().map_err(iox("notifying"))?;
            }
            Sender::Socket { stream, msg } => {
                touch_pages(msg, pattern);
                write_stamp(msg, now_ns());
                stream.write_all(msg).context("writing to the socket")?;
            }
        }
        Ok(())
    }
}

/// One path at one size: its sender and its receiver process.
#[derive(Debug)]
struct Lane {
    case: Case,
    sender: Option<Sender>,
    receiver: Receiver,
}

impl Lane {
    fn iceoryx2(exe: &Path, node: &Node<ipc::Service>, case: Case) -> Result<Self> {
        let len = case.message_len()?;
        let (pubsub, event) = services(node, &case).with_context(|| case.to_string())?;
        let publisher = pubsub
            .publisher_builder()
            .initial_max_slice_len(len)
            // Shared memory for exactly the largest sample: it never has to grow mid-run.
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(iox("creating the publisher"))
            .with_context(|| case.to_string())?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(iox("creating the notifier"))
            .with_context(|| case.to_string())?;
        let (mut receiver, stdin) = Receiver::spawn(exe, &case, Stdio::piped())?;
        let stdin = stdin.ok_or_else(|| receiver.fail(&case, "the receiver has no stdin"))?;
        // Its subscriber exists once it is ready, so no sample is sent before it can arrive.
        receiver.wait_ready(&case)?;
        Ok(Self {
            sender: Some(Sender::Iceoryx2(Box::new(IceoryxSender {
                publisher,
                notifier,
                len,
                _stdin: stdin,
            }))),
            case,
            receiver,
        })
    }

    fn socket(exe: &Path, case: Case) -> Result<Self> {
        let msg = vec![0u8; case.message_len()?];
        let (stream, theirs) =
            UnixStream::pair().with_context(|| format!("{case}: creating a socket pair"))?;
        // A write blocks while the receiver does not read: it must not block for ever.
        stream
            .set_write_timeout(Some(SAMPLE_TIMEOUT))
            .with_context(|| format!("{case}: setting the socket's write timeout"))?;
        let (mut receiver, _) = Receiver::spawn(exe, &case, Stdio::from(OwnedFd::from(theirs)))?;
        receiver.wait_ready(&case)?;
        Ok(Self {
            sender: Some(Sender::Socket { stream, msg }),
            case,
            receiver,
        })
    }

    /// Sends sample `seq`, waits for its acknowledgement, then lets the machine settle.
    fn sample(&mut self, seq: usize) -> Result<()> {
        let sent = match &mut self.sender {
            Some(s) => s.send(seq),
            None => Err(anyhow!("the sender is closed")),
        };
        if let Err(e) = sent {
            return Err(self
                .receiver
                .fail(&self.case, &format!("sample {seq}: {e:#}")));
        }
        self.receiver
            .wait_for(&self.case, ACK, SAMPLE_TIMEOUT, &format!("sample {seq}"))?;
        std::thread::sleep(GAP);
        Ok(())
    }

    /// Closes the sender, takes the receiver's figures and checks them.
    fn finish(mut self) -> Result<Histogram> {
        // Closing stdin (or the socket) stops a receiver that is still waiting; one that has all
        // its samples is already reporting.
        self.sender = None;
        let reply = self.receiver.finish(&self.case)?;
        let case = &self.case;
        if reply.received != case.total() || reply.latencies_ns.len() != case.samples {
            bail!(
                "{case}: the receiver got {} samples and recorded {}, of {} sent and {} measured",
                reply.received,
                reply.latencies_ns.len(),
                case.total(),
                case.samples
            );
        }
        if reply.corrupt > 0 {
            bail!(
                "{case}: {} samples did not hold the bytes they were sent with",
                reply.corrupt
            );
        }
        let mut h = Histogram::new();
        for &ns in &reply.latencies_ns {
            h.record(ns);
        }
        Ok(h)
    }
}

/// A receiver process and its output pipes.
#[derive(Debug)]
struct Receiver {
    child: Child,
    stdout: ChildStdout,
    stderr: Option<ChildStderr>,
}

impl Receiver {
    /// Starts a receiver for `case` with `stdin` as its stdin; returns its stdin pipe if piped.
    fn spawn(exe: &Path, case: &Case, stdin: Stdio) -> Result<(Self, Option<ChildStdin>)> {
        let json = serde_json::to_string(case).with_context(|| format!("{case}: encoding"))?;
        let mut child = Command::new(exe)
            .env(RECEIVER_ENV, json)
            .stdin(stdin)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            // Out of the terminal's process group: a Ctrl-C reaches only the parent, whose exit
            // closes the receiver's stdin, and the receiver then leaves cleanly instead of dying
            // with its shared memory still mapped.
            .process_group(0)
            .spawn()
            .with_context(|| format!("{case}: starting {}", exe.display()))?;
        let stdin = child.stdin.take();
        let stderr = child.stderr.take();
        let Some(stdout) = child.stdout.take() else {
            let _ = child.kill();
            let _ = child.wait();
            bail!("{case}: the receiver has no stdout");
        };
        Ok((
            Self {
                child,
                stdout,
                stderr,
            },
            stdin,
        ))
    }

    fn wait_ready(&mut self, case: &Case) -> Result<()> {
        self.wait_for(case, READY, READY_TIMEOUT, "start")
    }

    /// Waits for the byte `want` from the receiver.
    fn wait_for(&mut self, case: &Case, want: u8, timeout: Duration, what: &str) -> Result<()> {
        let got = match self.byte(timeout) {
            Ok(Some(b)) if b == want => return Ok(()),
            Ok(Some(b)) => format!("the receiver wrote {b:#04x} instead of {want:#04x}"),
            Ok(None) => format!("no word from the receiver within {} s", timeout.as_secs()),
            Err(e) => format!("{e:#}"),
        };
        Err(self.fail(case, &format!("{what}: {got}")))
    }

    /// The next byte from the receiver's stdout; `None` on timeout.
    fn byte(&mut self, timeout: Duration) -> Result<Option<u8>> {
        if !readable(&self.stdout, timeout)? {
            return Ok(None);
        }
        let mut b = [0u8; 1];
        loop {
            match self.stdout.read(&mut b) {
                Ok(1) => return Ok(Some(b[0])),
                Ok(_) => bail!("the receiver closed its stdout"),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(e).context("reading the receiver's stdout"),
            }
        }
    }

    /// The receiver's report, once its sender is closed.
    fn finish(&mut self, case: &Case) -> Result<Reply> {
        let deadline = now_ns().saturating_add(EXIT_TIMEOUT.as_nanos() as u64);
        let mut text = Vec::new();
        let mut chunk = [0u8; 64 * 1024];
        loop {
            let left = Duration::from_nanos(deadline.saturating_sub(now_ns()));
            match readable(&self.stdout, left) {
                Ok(true) => {}
                Ok(false) => {
                    let msg = format!("no report within {} s", EXIT_TIMEOUT.as_secs());
                    return Err(self.fail(case, &msg));
                }
                Err(e) => return Err(self.fail(case, &format!("{e:#}"))),
            }
            match self.stdout.read(&mut chunk) {
                Ok(0) => break,
                Ok(n) => text.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    let msg = format!("reading the receiver's report: {e}");
                    return Err(self.fail(case, &msg));
                }
            }
        }
        // Its stdout is closed: it is exiting, but give it a bounded time all the same.
        let status = loop {
            match self.child.try_wait() {
                Ok(Some(status)) => break status,
                Ok(None) if now_ns() < deadline => std::thread::sleep(Duration::from_millis(5)),
                Ok(None) => return Err(self.fail(case, "the receiver did not exit")),
                Err(e) => return Err(self.fail(case, &format!("waiting for the receiver: {e}"))),
            }
        };
        if !status.success() {
            return Err(self.fail(case, "the receiver failed"));
        }
        parse_reply(&String::from_utf8_lossy(&text)).with_context(|| case.to_string())
    }

    /// Ends the receiver and describes its failure, with what it wrote to stderr.
    fn fail(&mut self, case: &Case, what: &str) -> anyhow::Error {
        let killed = matches!(self.child.try_wait(), Ok(None)) && self.child.kill().is_ok();
        let status = match self.child.wait() {
            Ok(_) if killed => "killed".to_owned(),
            Ok(status) => status.to_string(),
            Err(e) => format!("not known: {e}"),
        };
        let mut stderr = String::new();
        if let Some(mut pipe) = self.stderr.take() {
            // The receiver is gone, so this ends.
            let _ = pipe.read_to_string(&mut stderr);
        }
        let stderr = stderr.trim();
        if stderr.is_empty() {
            anyhow!("{case}: {what} (receiver: {status})")
        } else {
            anyhow!("{case}: {what} (receiver: {status}); it said: {stderr}")
        }
    }
}

impl Drop for Receiver {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

/// Whether `fd` becomes readable (or hung up) within `timeout`.
fn readable(fd: &impl AsRawFd, timeout: Duration) -> Result<bool> {
    let mut p = libc::pollfd {
        fd: fd.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let ms = i32::try_from(timeout.as_millis()).unwrap_or(i32::MAX);
    loop {
        // SAFETY: `p` is one valid, writable pollfd for the duration of the call.
        let rc = unsafe { libc::poll(&mut p, 1, ms) };
        if rc >= 0 {
            return Ok(rc > 0);
        }
        let e = std::io::Error::last_os_error();
        if e.kind() != ErrorKind::Interrupted {
            return Err(e).context("poll");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The receiver process.

/// The child's side: called by main() when [`RECEIVER_ENV`] is set, with its value. Returns the
/// process exit code.
///
/// It prints one acknowledgement byte per sample on stdout, then its report as JSON on the last
/// line, and exits when it has every sample, when its parent closes its stdin (or dies), or after
/// hearing nothing for a while.
pub fn receiver_main(case_json: &str) -> ExitCode {
    quiet_iceoryx();
    let case: Case = match serde_json::from_str(case_json) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("dexflow: {RECEIVER_ENV} does not hold a baseline case: {e}");
            return ExitCode::from(2);
        }
    };
    let reply = match case.transport {
        Transport::Iceoryx2 => {
            let reply = receive_iceoryx2(&case);
            // Our node is gone; if the parent's is too (it died), nobody else removes the counter.
            remove_domain_counter_if_unused(&iceoryx_config());
            reply
        }
        Transport::UnixSocket => receive_socket(&case),
    };
    let printed = reply.and_then(|r| {
        let line = serde_json::to_string(&r).context("encoding the report")?;
        let mut out = std::io::stdout().lock();
        writeln!(out, "\n{line}")
            .and_then(|()| out.flush())
            .context("writing the report")
    });
    match printed {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dexflow baseline receiver, {case}: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A receiver's figures.
#[derive(Debug)]
struct Recorder {
    warmup: usize,
    total: usize,
    reply: Reply,
}

impl Recorder {
    fn new(case: &Case) -> Self {
        Self {
            warmup: case.warmup,
            total: case.total(),
            reply: Reply {
                received: 0,
                corrupt: 0,
                // Allocated up front: nothing allocates while measuring.
                latencies_ns: Vec::with_capacity(case.samples),
            },
        }
    }

    fn done(&self) -> bool {
        self.reply.received >= self.total
    }

    /// Notes a message available since `now`, reads one byte per page of it and acknowledges it.
    fn note(&mut self, now: u64, msg: &[u8]) -> Result<()> {
        let stamp = read_stamp(msg).context("a sample shorter than its stamp")?;
        if !pages_hold(msg, pattern(self.reply.received)) {
            self.reply.corrupt += 1;
        }
        if self.reply.received >= self.warmup {
            self.reply.latencies_ns.push(now.saturating_sub(stamp));
        }
        self.reply.received += 1;
        signal(ACK)
    }

    fn stopped(&self) -> anyhow::Error {
        anyhow!(
            "the parent stopped after {} of {} samples",
            self.reply.received,
            self.total
        )
    }
}

/// Writes one byte to the parent (fails when the parent is gone).
fn signal(b: u8) -> Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_all(&[b])
        .and_then(|()| out.flush())
        .context("writing to the parent")
}

/// A flag set once stdin reaches its end: the parent closed it, or died.
fn stdin_closed() -> Result<Arc<AtomicBool>> {
    let closed = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&closed);
    std::thread::Builder::new()
        .name("stdin".to_owned())
        .spawn(move || {
            let _ = std::io::copy(&mut std::io::stdin().lock(), &mut std::io::sink());
            flag.store(true, Ordering::Release);
        })
        .context("starting the stdin watcher")?;
    Ok(closed)
}

fn receive_iceoryx2(case: &Case) -> Result<Reply> {
    let closed = stdin_closed()?;
    let config = iceoryx_config();
    let node = node(&config, "dexflow_baseline_rx")?;
    let (pubsub, event) = services(&node, case)?;
    let subscriber = pubsub
        .subscriber_builder()
        .buffer_size(BUFFER)
        .create()
        .map_err(iox("creating the subscriber"))?;
    let listener = event
        .listener_builder()
        .create()
        .map_err(iox("creating the listener"))?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(iox("creating the waitset"))?;
    let _guard = waitset
        .attach_notification(&listener)
        .map_err(iox("attaching the listener"))?;
    let mut rec = Recorder::new(case);
    signal(READY)?;
    let mut heard = now_ns();
    while !rec.done() {
        if closed.load(Ordering::Acquire) {
            return Err(rec.stopped());
        }
        waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, POLL)
            .map_err(iox("waiting"))?;
        // The sample first, the event after: the stamp is taken as soon as the sample is here.
        while let Some(sample) = subscriber.receive().map_err(iox("receiving"))? {
            rec.note(now_ns(), sample.payload())?;
            heard = now_ns();
        }
        listener.try_wait(|_| {}).map_err(iox("taking events"))?;
        if now_ns().saturating_sub(heard) > IDLE_TIMEOUT.as_nanos() as u64 {
            bail!(
                "no sample for {} s after {} of {}",
                IDLE_TIMEOUT.as_secs(),
                rec.reply.received,
                rec.total
            );
        }
    }
    Ok(rec.reply)
}

fn receive_socket(case: &Case) -> Result<Reply> {
    // The parent made our stdin its socket's other end.
    let fd = std::io::stdin()
        .as_fd()
        .try_clone_to_owned()
        .context("taking stdin")?;
    let mut stream = UnixStream::from(fd);
    stream
        .set_read_timeout(Some(IDLE_TIMEOUT))
        .context("stdin is not a socket")?;
    let mut msg = vec![0u8; case.message_len()?];
    let mut rec = Recorder::new(case);
    signal(READY)?;
    while !rec.done() {
        match stream.read_exact(&mut msg) {
            Ok(()) => {}
            Err(e) if e.kind() == ErrorKind::UnexpectedEof => return Err(rec.stopped()),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                bail!(
                    "no data for {} s after {} of {} samples",
                    IDLE_TIMEOUT.as_secs(),
                    rec.reply.received,
                    rec.total
                )
            }
            Err(e) => return Err(e).context("reading the socket"),
        }
        rec.note(now_ns(), &msg)?;
    }
    Ok(rec.reply)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn case(transport: Transport, payload_bytes: u64) -> Case {
        Case {
            transport,
            payload_bytes,
            warmup: WARMUP,
            samples: 7,
            service: "dexflow/_baseline/1/64".to_owned(),
        }
    }

    #[test]
    fn case_round_trips_through_json() {
        for c in [
            case(Transport::Iceoryx2, 1_152_016),
            case(Transport::UnixSocket, 64),
        ] {
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(serde_json::from_str::<Case>(&json).unwrap(), c);
        }
        let json = serde_json::to_string(&case(Transport::UnixSocket, 1)).unwrap();
        assert!(json.contains(r#""transport":"unix_socket""#), "{json}");
    }

    #[test]
    fn message_carries_the_stamp() {
        assert_eq!(case(Transport::Iceoryx2, 3).message_len().unwrap(), STAMP);
        assert_eq!(case(Transport::Iceoryx2, 4096).message_len().unwrap(), 4096);
        assert_eq!(
            case(Transport::UnixSocket, 4096).message_len().unwrap(),
            4096 + STAMP
        );
    }

    #[test]
    fn reply_parses_after_acknowledgements() {
        let reply = Reply {
            received: 3,
            corrupt: 0,
            latencies_ns: vec![12_000, 9_500],
        };
        let line = serde_json::to_string(&reply).unwrap();
        assert_eq!(parse_reply(&format!("\n{line}\n")).unwrap(), reply);
        assert_eq!(parse_reply(&format!("aa\n{line}\n\n")).unwrap(), reply);
        assert_eq!(parse_reply(&format!("aaa{line}")).unwrap(), reply);
        assert!(parse_reply("").is_err());
        assert!(parse_reply("aaa\n").is_err());
        assert!(parse_reply("{\"received\": 1}").is_err());
    }

    #[test]
    fn pages_and_stamp() {
        for len in [STAMP, 100, PAGE, PAGE + 1, 3 * PAGE + 17] {
            let mut msg = vec![0u8; len];
            touch_pages(&mut msg, pattern(4));
            write_stamp(&mut msg, 0x0123_4567_89ab_cdef);
            assert_eq!(read_stamp(&msg), Some(0x0123_4567_89ab_cdef));
            assert!(pages_hold(&msg, pattern(4)), "len {len}");
            // Only one byte per page was written.
            assert_eq!(
                msg[STAMP..].iter().filter(|&&b| b != 0).count(),
                page_offsets(len).filter(|&i| i >= STAMP).count()
            );
            if len > PAGE {
                assert!(!pages_hold(&msg, pattern(5)), "len {len}");
            }
        }
        assert_eq!(read_stamp(&[1, 2, 3]), None);
        // A page nobody wrote never passes for a sample.
        assert!((0..1000).all(|seq| pattern(seq) != 0));
        assert!(!pages_hold(&vec![0u8; 2 * PAGE], pattern(0)));
    }
}
