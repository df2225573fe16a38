//! The measurement: runs the graph under the supervisor with every node publishing its full
//! histograms, subscribes to every stream for the end-to-end figures, then measures the
//! transport baselines, all in one run.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use dexflow_runtime::clock::now_ns;
use dexflow_runtime::control::{self, command, supervised_state};
use dexflow_runtime::graph::{CheckedGraph, RtSpec};
use dexflow_runtime::histogram::Histogram;
use dexflow_runtime::launch::{NodeLaunch, plan};
use dexflow_runtime::node_main::{STOP, iceoryx_config};
use dexflow_runtime::port::InputPort;
use dexflow_runtime::record::codec::Kind;
use dexflow_runtime::record::recorder::{RECORDER_NODE, utc_now};
use dexflow_runtime::record::shm;
use dexflow_runtime::stats::{NodeHistograms, open_histograms_service};
use dexflow_runtime::supervisor::{self, RunOptions, RunSummary};
use dexflow_schemas::Header;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use super::report::*;
use super::stress::{self, Stress};

/// How real-time settings are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RtMode {
    /// SCHED_FIFO for every node (priority 80 for periodic nodes, 70 for the others, unless
    /// the graph gives one) and locked memory; CPU pins as the graph gives them.
    On,
    /// Every `rt:` setting of the graph removed.
    Off,
}

/// Options of `dexflow bench GRAPH`.
#[derive(Debug)]
pub struct Options {
    /// The checked graph.
    pub graph: CheckedGraph,
    /// The graph file as given.
    pub graph_file: PathBuf,
    /// Measured window.
    pub duration: Duration,
    /// Warm-up before the window.
    pub warmup: Duration,
    /// Load beside the graph.
    pub stress: Option<stress::Kind>,
    /// Real-time settings (`None`: as the graph says).
    pub rt: Option<RtMode>,
    /// Run the graph's recorder (into `out_dir`).
    pub record: bool,
    /// Keep the recording.
    pub keep_recording: bool,
    /// Samples per baseline case (0: no baselines).
    pub baseline_samples: usize,
    /// The JSON report.
    pub json: PathBuf,
    /// The SVG report.
    pub svg: PathBuf,
    /// The `dexflow` executable.
    pub exe: PathBuf,
}

/// Periodic-node priority under `--rt on`.
const RT_PERIODIC_PRIORITY: u8 = 80;
/// Other nodes' priority under `--rt on`.
const RT_OTHER_PRIORITY: u8 = 70;
/// Pause between polls of the streams.
const POLL: Duration = Duration::from_millis(1);
/// How long an origin stamp is remembered for attributing later samples to their source.
const ORIGIN_MEMORY_NS: u64 = 30_000_000_000;

/// A node's histograms and counters at one moment, copied out of shared memory.
#[derive(Clone)]
struct Snapshot {
    t_ns: u64,
    pid: u32,
    steps: u64,
    skipped_ticks: u64,
    misses: u64,
    held: u64,
    step_errors: u64,
    step: Histogram,
    jitter: Histogram,
    inputs: BTreeMap<String, InputSnapshot>,
}

#[derive(Clone)]
struct InputSnapshot {
    received: u64,
    dropped: u64,
    superseded: u64,
    misses: u64,
    latency: Histogram,
}

impl Snapshot {
    fn of(h: &NodeHistograms) -> Self {
        let n = (h.input_count as usize).min(h.inputs.len());
        let inputs = (0..n)
            .map(|i| {
                (
                    h.input_names[i].as_str().to_owned(),
                    InputSnapshot {
                        received: h.input_received[i],
                        dropped: h.input_dropped[i],
                        superseded: h.input_superseded[i],
                        misses: h.input_misses[i],
                        latency: Histogram::from_data(&h.inputs[i]),
                    },
                )
            })
            .collect();
        Self {
            t_ns: h.header.capture_ns,
            pid: h.pid,
            steps: h.steps,
            skipped_ticks: h.skipped_ticks,
            misses: h.misses,
            held: h.held,
            step_errors: h.step_errors,
            step: Histogram::from_data(&h.step),
            jitter: Histogram::from_data(&h.jitter),
            inputs,
        }
    }

    /// What this snapshot adds to `base`, an earlier one of the same process (`None`: since the
    /// process started).
    fn since(&self, base: Option<&Snapshot>) -> Snapshot {
        let Some(b) = base else {
            return self.clone();
        };
        let d = |now: u64, then: u64| now.saturating_sub(then);
        Snapshot {
            t_ns: self.t_ns,
            pid: self.pid,
            steps: d(self.steps, b.steps),
            skipped_ticks: d(self.skipped_ticks, b.skipped_ticks),
            misses: d(self.misses, b.misses),
            held: d(self.held, b.held),
            step_errors: d(self.step_errors, b.step_errors),
            step: self.step.since(&b.step),
            jitter: self.jitter.since(&b.jitter),
            inputs: self
                .inputs
                .iter()
                .map(|(name, i)| {
                    let j = b.inputs.get(name);
                    let c = |f: fn(&InputSnapshot) -> u64| d(f(i), j.map_or(0, f));
                    (
                        name.clone(),
                        InputSnapshot {
                            received: c(|x| x.received),
                            dropped: c(|x| x.dropped),
                            superseded: c(|x| x.superseded),
                            misses: c(|x| x.misses),
                            latency: j
                                .map_or_else(|| i.latency.clone(), |j| i.latency.since(&j.latency)),
                        },
                    )
                })
                .collect(),
        }
    }

    /// Adds the figures of `other` (a window part of another process of the same node).
    fn add(&mut self, other: &Snapshot) {
        self.steps += other.steps;
        self.skipped_ticks += other.skipped_ticks;
        self.misses += other.misses;
        self.held += other.held;
        self.step_errors += other.step_errors;
        self.step.merge(&other.step);
        self.jitter.merge(&other.jitter);
        for (name, o) in &other.inputs {
            let i = self
                .inputs
                .entry(name.clone())
                .or_insert_with(|| InputSnapshot {
                    received: 0,
                    dropped: 0,
                    superseded: 0,
                    misses: 0,
                    latency: Histogram::new(),
                });
            i.received += o.received;
            i.dropped += o.dropped;
            i.superseded += o.superseded;
            i.misses += o.misses;
            i.latency.merge(&o.latency);
        }
    }
}

/// Follows origin stamps back through the graph: which node captured a stamp, and which streams
/// carried it since, so that a sample at a path's end is attributed to the chain of nodes its
/// oldest data actually went through (not merely a chain the graph allows).
struct Tracer {
    /// Capture stamp -> the node that first published it as a sample's own origin, and when.
    sources: HashMap<u64, (usize, u64)>,
    /// Per stream: origin stamps it carried recently.
    carried: Vec<std::collections::HashSet<u64>>,
    /// `(stamp, stream)` in arrival order, for forgetting; `usize::MAX`: a source entry.
    order: VecDeque<(u64, usize)>,
    /// Per node: its input streams.
    inputs_of: Vec<Vec<usize>>,
    /// Per stream: the node that publishes it.
    producer: Vec<usize>,
}

impl Tracer {
    fn new(inputs_of: Vec<Vec<usize>>, producer: Vec<usize>) -> Self {
        Self {
            sources: HashMap::new(),
            carried: producer.iter().map(|_| Default::default()).collect(),
            order: VecDeque::new(),
            inputs_of,
            producer,
        }
    }

    /// Notes one sample of `stream`.
    fn note(&mut self, stream: usize, h: &Header) {
        let o = h.origin();
        // The first node to publish a stamp as its own origin captured it; a node passing a
        // sample on unchanged (a request that is a state) publishes the same stamp later, though
        // the benchmark may read it first.
        if o == h.capture_ns {
            let node = self.producer[stream];
            match self.sources.entry(o) {
                std::collections::hash_map::Entry::Vacant(e) => {
                    e.insert((node, h.publish_ns));
                    self.order.push_back((o, usize::MAX));
                }
                std::collections::hash_map::Entry::Occupied(mut e) => {
                    if h.publish_ns < e.get().1 {
                        e.insert((node, h.publish_ns));
                    }
                }
            }
        }
        if self.carried[stream].insert(o) {
            self.order.push_back((o, stream));
        }
    }

    /// Forgets stamps older than `t`.
    fn forget_before(&mut self, t: u64) {
        while let Some(&(stamp, stream)) = self.order.front() {
            if stamp >= t {
                break;
            }
            self.order.pop_front();
            if stream == usize::MAX {
                self.sources.remove(&stamp);
            } else {
                self.carried[stream].remove(&stamp);
            }
        }
    }

    /// The nodes, source first, that origin stamp `origin` went through to reach `stream`: at
    /// each node, back along the input stream that carried the stamp, until the node that
    /// captured it. `None` when the chain cannot be followed (the benchmark missed a stamp).
    fn trace(&self, stream: usize, origin: u64) -> Option<Vec<usize>> {
        let (source, _) = *self.sources.get(&origin)?;
        // Breadth first, back along every input that carried the stamp: the shortest chain,
        // the same one every time (inputs in port order), never through a node twice.
        let start = self.producer[stream];
        let mut back: HashMap<usize, usize> = HashMap::new();
        let mut queue = VecDeque::from([start]);
        let mut seen = std::collections::HashSet::from([start]);
        while let Some(at) = queue.pop_front() {
            if at == source {
                let mut nodes = vec![at];
                let mut n = at;
                while let Some(&next) = back.get(&n) {
                    nodes.push(next);
                    n = next;
                }
                return Some(nodes);
            }
            for &s in &self.inputs_of[at] {
                let from = self.producer[s];
                if self.carried[s].contains(&origin) && seen.insert(from) {
                    back.insert(from, at);
                    queue.push_back(from);
                }
            }
        }
        None
    }
}

/// Takes every stream's new samples into `batch` as `(stream, header)`, in publishing order,
/// counting them (and the benchmark's own misses) when `measuring`.
fn drain(streams: &mut [StreamWatch], measuring: bool, batch: &mut Vec<(usize, Header)>) {
    batch.clear();
    for (si, s) in streams.iter_mut().enumerate() {
        while let Ok(true) = s.port.receive_one() {
            let Some(raw) = s.port.held() else { break };
            // SAFETY: the sample is held by the port until `release`.
            let h = unsafe { *raw.header };
            if let Some(last) = s.last_seq
                && h.seq > last + 1
                && measuring
            {
                s.missed += h.seq - last - 1;
            }
            s.last_seq = Some(h.seq);
            s.bytes = s.bytes.max(shm::payload_bytes(s.kind, &raw) as u64);
            s.port.release();
            if measuring {
                s.samples += 1;
                s.origin_age.record(h.publish_ns.saturating_sub(h.origin()));
            }
            batch.push((si, h));
        }
    }
    batch.sort_by_key(|(_, h)| h.publish_ns);
}

/// Traces path-end samples `(stream, header)` into `paths`, counting those that cannot be.
fn trace_all(
    tracer: &Tracer,
    samples: &[(usize, Header)],
    paths: &mut BTreeMap<(Vec<usize>, usize), Histogram>,
    unattributed: &mut u64,
) {
    for (si, h) in samples {
        match tracer.trace(*si, h.origin()) {
            // A node's own capture is not a path.
            Some(chain) if chain.len() < 2 => {}
            Some(chain) => paths
                .entry((chain, *si))
                .or_default()
                .record(h.publish_ns.saturating_sub(h.origin())),
            None => *unattributed += 1,
        }
    }
}

/// What the benchmark gathers about one node.
struct NodeWatch {
    id: String,
    sub: Subscriber<ipc::Service, NodeHistograms, ()>,
    /// Whether the node's first snapshot in the window arrived.
    began: bool,
    /// The current process's figures at the window's start (`None`: the process started in the
    /// window, so its whole life counts).
    base: Option<Snapshot>,
    /// The newest snapshot in the window.
    latest: Option<Snapshot>,
    /// A snapshot at or after the window's end arrived: no more are taken.
    done: bool,
    /// Window parts of earlier processes of this node (it was restarted).
    parts: Vec<Snapshot>,
    timeline: Vec<TimelinePoint>,
}

impl NodeWatch {
    fn new(id: String, sub: Subscriber<ipc::Service, NodeHistograms, ()>) -> Self {
        Self {
            id,
            sub,
            began: false,
            base: None,
            latest: None,
            done: false,
            parts: Vec::new(),
            timeline: Vec::new(),
        }
    }

    /// Takes one snapshot; `window` is the window's start and end, once it has begun.
    fn take(&mut self, snap: Snapshot, window: Option<(u64, u64)>) {
        let Some((w0, w1)) = window else {
            return;
        };
        if self.done {
            return;
        }
        if !self.began {
            if snap.t_ns >= w1 {
                // Its first snapshot in the window came after the window: nothing to report.
                self.done = true;
            } else if snap.t_ns >= w0 {
                self.began = true;
                self.base = Some(snap);
            }
            return;
        }
        let prev = self.latest.as_ref().or(self.base.as_ref());
        let same = prev.is_some_and(|p| p.pid == snap.pid);
        let interval = snap.since(if same { prev } else { None });
        if !same {
            // A restarted node: close the old process's part of the window.
            if let Some(l) = self.latest.take() {
                self.parts.push(l.since(self.base.as_ref()));
            }
            self.base = None;
            if snap.t_ns >= w1 {
                // The new process started after the window: none of it counts.
                self.done = true;
                return;
            }
        }
        self.timeline.push(TimelinePoint {
            t_s: snap.t_ns.saturating_sub(w0) as f64 / 1e9,
            steps: interval.steps,
            misses: interval.misses,
            jitter_p99_ns: interval.jitter.value_at_quantile(0.99),
            jitter_max_ns: interval.jitter.max(),
            step_max_ns: interval.step.max(),
        });
        self.done = snap.t_ns >= w1;
        self.latest = Some(snap);
    }

    /// The node's figures over the window, every process of it summed.
    fn window(&self) -> Option<Snapshot> {
        let mut parts = self.parts.iter();
        let mut total = match &self.latest {
            Some(l) => l.since(self.base.as_ref()),
            None => parts.next()?.clone(),
        };
        for p in parts {
            total.add(p);
        }
        Some(total)
    }
}

/// Resident memory of every process of the graph, sampled once a second on a thread of its own
/// (asking the supervisor for the pids must not hold up the stream polling).
struct RssSampler {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<BTreeMap<String, Rss>>>,
}

impl RssSampler {
    fn start(graph: String) -> Self {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut rss: BTreeMap<String, Rss> = BTreeMap::new();
            while !flag.load(Ordering::Relaxed) {
                if let Ok(r) = control::request(&graph, command::LIST, "", Duration::from_secs(1)) {
                    for n in &r.nodes[..(r.count as usize).min(r.nodes.len())] {
                        if n.pid == 0 {
                            continue;
                        }
                        if let Some(kib) = rss_kib(n.pid) {
                            let e = rss.entry(n.name.as_str().to_owned()).or_insert(Rss {
                                start: kib,
                                end: kib,
                                max: kib,
                            });
                            e.end = kib;
                            e.max = e.max.max(kib);
                        }
                    }
                }
                for _ in 0..10 {
                    if flag.load(Ordering::Relaxed) {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
            rss
        });
        Self {
            stop,
            thread: Some(thread),
        }
    }

    fn finish(mut self) -> BTreeMap<String, Rss> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for RssSampler {
    // On an error path too: its requests open iceoryx2 nodes, which must be gone before the
    // domain's counter is looked at.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One stream the benchmark subscribes to.
struct StreamWatch {
    name: String,
    node: usize,
    kind: Kind,
    port: Box<dyn InputPort>,
    /// Whether the stream ends a path: robot commands, and streams no node consumes.
    path_end: bool,
    last_seq: Option<u64>,
    samples: u64,
    missed: u64,
    bytes: u64,
    origin_age: Histogram,
}

fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
}

fn machine() -> Machine {
    let read = |p: &str| std::fs::read_to_string(p).unwrap_or_default();
    let cpu_model = read("/proc/cpuinfo")
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_owned())
        .unwrap_or_else(|| "unknown".into());
    Machine {
        hostname: read("/proc/sys/kernel/hostname").trim().to_owned(),
        cpu_model,
        cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
        kernel: format!(
            "{} {}",
            read("/proc/sys/kernel/osrelease").trim(),
            read("/proc/sys/kernel/version").trim()
        ),
        preempt_rt: read("/sys/kernel/realtime").trim() == "1",
    }
}

/// Applies `--rt` to the graph.
fn apply_rt(g: &mut CheckedGraph, rt: Option<RtMode>) {
    for n in g.spec.nodes.values_mut() {
        match rt {
            None => {}
            Some(RtMode::Off) => n.rt = RtSpec::default(),
            Some(RtMode::On) => {
                let default = if n.rate_hz.is_some() {
                    RT_PERIODIC_PRIORITY
                } else {
                    RT_OTHER_PRIORITY
                };
                n.rt.priority = Some(n.rt.priority.unwrap_or(default));
                n.rt.lock_memory = true;
            }
        }
    }
}

fn on_terminal() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal()
}

/// The progress line: rewritten in place on a terminal, a plain line in a log.
fn progress(line: &str) {
    let mut e = std::io::stderr().lock();
    if on_terminal() {
        let _ = write!(e, "\r\x1b[2K{line}");
    } else {
        let _ = writeln!(e, "{line}");
    }
    let _ = e.flush();
}

/// Ends a progress line on a terminal.
fn end_progress() {
    if on_terminal() {
        eprintln!();
    }
}

/// Removes the iceoryx2 domain's node counter when dropped, if no node uses the domain any
/// more (as the supervisor does for a graph run), on every way out of [`run`]. Declared first
/// in `run`, it is dropped last, after the benchmark's own subscribers.
struct DomainCounterCleanup;

impl Drop for DomainCounterCleanup {
    fn drop(&mut self) {
        dexflow_runtime::node_main::remove_domain_counter_if_unused(&iceoryx_config());
    }
}

/// Runs the benchmark and writes its reports; returns the report.
pub fn run(mut o: Options) -> Result<Report> {
    let _cleanup = DomainCounterCleanup;
    let (stamp, started_utc) = utc_now();
    apply_rt(&mut o.graph, o.rt);
    let out_dir = o
        .json
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;
    let recording = out_dir.join(format!("{}-{stamp}.mcap", o.graph.spec.graph));
    if o.record {
        if let Some(r) = o.graph.spec.record.as_mut() {
            r.path = recording.display().to_string();
            r.split = None;
        }
    } else {
        o.graph.spec.record = None;
    }
    let recorded = o.graph.spec.record.is_some();
    let g = o.graph.clone();
    let launches = plan(&g);

    let run_opts = RunOptions {
        host: None,
        duration: None,
        node_exe: o.exe.clone(),
        verbose: false,
        exclude: Default::default(),
        bench: true,
        watch: false,
        endpoints: None,
    };
    let (g2, opts2) = (g.clone(), run_opts);
    let supervisor = std::thread::spawn(move || supervisor::run(&g2, &opts2));
    let result = measure(&o, &g, &launches, &out_dir, &supervisor);
    STOP.store(true, Ordering::SeqCst);
    let summary = supervisor
        .join()
        .map_err(|_| anyhow::anyhow!("the supervisor thread panicked"))?;
    end_progress();
    let (summary, mut m) = match (summary, result) {
        (Ok(s), Ok(m)) => (s, m),
        (s, m) => {
            let error = m.err();
            // The graph's own failure explains the measurement's.
            s.context("the graph failed during the benchmark")?;
            return Err(error.unwrap_or_else(|| anyhow::anyhow!("the measurement failed")));
        }
    };

    let mut baselines = Vec::new();
    if o.baseline_samples > 0 && !m.interrupted {
        let mut sizes: Vec<u64> = m
            .streams
            .iter()
            .map(|s| s.bytes)
            .filter(|b| *b > 0)
            .collect();
        sizes.sort_unstable();
        sizes.dedup();
        // Let the graph's processes finish exiting before the baselines use the CPUs.
        std::thread::sleep(Duration::from_millis(300));
        match super::baseline::measure(&o.exe, &sizes, o.baseline_samples, &mut |l| {
            progress(&format!("bench: baseline {l}"));
        }) {
            Ok(b) => baselines = b,
            // The graph's figures are worth keeping without them.
            Err(e) => m
                .notes
                .push(format!("the transport baselines failed: {e:#}")),
        }
        end_progress();
    }
    m.stress = None;
    if recorded && !o.keep_recording {
        let _ = std::fs::remove_file(&recording);
    }

    let report = build_report(
        &o,
        &g,
        &launches,
        &mut m,
        &summary,
        baselines,
        started_utc,
        recorded,
    );
    drop(m);
    std::fs::write(&o.json, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("cannot write {}", o.json.display()))?;
    std::fs::write(&o.svg, super::svg::render(&report))
        .with_context(|| format!("cannot write {}", o.svg.display()))?;
    if recorded && o.keep_recording {
        eprintln!("bench: recording kept in {}", recording.display());
    }
    Ok(report)
}

/// What the measuring loop gathered.
struct Measured {
    nodes: Vec<NodeWatch>,
    streams: Vec<StreamWatch>,
    paths: BTreeMap<(Vec<usize>, usize), Histogram>,
    unattributed: u64,
    window_ns: u64,
    interrupted: bool,
    /// Resident memory per node (and the recorder) over the window.
    rss: BTreeMap<String, Rss>,
    /// The load beside the graph, kept running for the baselines.
    stress: Option<Stress>,
    notes: Vec<String>,
}

fn node_ids(launches: &BTreeMap<String, NodeLaunch>) -> Vec<String> {
    // The recorder is not an operator host: it publishes no histograms.
    launches
        .keys()
        .filter(|k| k.as_str() != RECORDER_NODE)
        .cloned()
        .collect()
}

fn wait_running(
    graph: &str,
    expected: usize,
    timeout: Duration,
    supervisor: &std::thread::JoinHandle<Result<RunSummary, supervisor::RunError>>,
) -> Result<()> {
    let until = Instant::now() + timeout;
    loop {
        if supervisor.is_finished() {
            bail!("the graph stopped before all its nodes were running");
        }
        let running = control::request(graph, command::LIST, "", Duration::from_millis(500))
            .map(|r| {
                r.nodes[..(r.count as usize).min(r.nodes.len())]
                    .iter()
                    .filter(|n| n.state == supervised_state::RUNNING)
                    .count()
            })
            .unwrap_or(0);
        if running >= expected {
            return Ok(());
        }
        if Instant::now() > until {
            bail!("only {running} of {expected} nodes were running after {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn measure(
    o: &Options,
    g: &CheckedGraph,
    launches: &BTreeMap<String, NodeLaunch>,
    out_dir: &Path,
    supervisor: &std::thread::JoinHandle<Result<RunSummary, supervisor::RunError>>,
) -> Result<Measured> {
    let graph = &g.spec.graph;
    let config = iceoryx_config();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("iceoryx2 node: {e:?}"))?;
    let ids = node_ids(launches);
    let ready_timeout = launches
        .values()
        .map(|l| l.ready_timeout_s)
        .fold(10.0, f64::max);
    let mut nodes = Vec::new();
    for id in &ids {
        let sub = open_histograms_service(&node, graph, id)
            .map_err(anyhow::Error::msg)?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("histograms of `{id}`: {e:?}"))?;
        nodes.push(NodeWatch::new(id.clone(), sub));
    }
    wait_running(
        graph,
        launches.len(),
        Duration::from_secs_f64(ready_timeout + 5.0),
        supervisor,
    )?;
    // The load starts once the graph is up: it competes with the running graph, not with model
    // loading and start-up.
    let stress = match o.stress {
        Some(kind) => {
            let s = Stress::start(&o.exe, kind, out_dir)?;
            eprintln!(
                "bench: {} {} stress workers running beside the graph",
                s.workers(),
                kind.name()
            );
            Some(s)
        }
        None => None,
    };

    // Every stream, as the recorder opens it: one more subscriber, taking every sample.
    let consumed: std::collections::BTreeSet<String> = launches
        .values()
        .filter(|l| l.node != RECORDER_NODE)
        .flat_map(|l| l.inputs.values().map(|i| i.from.clone()))
        .collect();
    let mut streams = Vec::new();
    let mut notes = Vec::new();
    for (ni, id) in ids.iter().enumerate() {
        let launch = &launches[id];
        for (out, edge) in &launch.outputs {
            let name = format!("{id}/{out}");
            let Some(info) = g.nodes[id]
                .description
                .outputs
                .iter()
                .find(|p| &p.name == out)
            else {
                continue;
            };
            let Some(kind) = Kind::of_type_name(&info.type_name) else {
                notes.push(format!(
                    "stream `{name}` has type `{}`, which the benchmark cannot read: no end-to-end figures or payload size for it",
                    info.type_name
                ));
                continue;
            };
            let port = shm::port_kind(kind)
                .open_input_ipc(&node, edge, edge.buffer)
                .map_err(|e| anyhow::anyhow!("stream `{name}`: {e}"))?;
            streams.push(StreamWatch {
                path_end: kind == Kind::RobotCommand || !consumed.contains(&name),
                name,
                node: ni,
                kind,
                port,
                last_seq: None,
                samples: 0,
                missed: 0,
                bytes: 0,
                origin_age: Histogram::new(),
            });
        }
    }

    let index: HashMap<&str, usize> = streams
        .iter()
        .enumerate()
        .map(|(i, s)| (s.name.as_str(), i))
        .collect();
    let inputs_of: Vec<Vec<usize>> = ids
        .iter()
        .map(|id| {
            launches[id]
                .inputs
                .values()
                .filter_map(|i| index.get(i.from.as_str()).copied())
                .collect()
        })
        .collect();
    let mut tracer = Tracer::new(inputs_of, streams.iter().map(|s| s.node).collect());
    let mut batch: Vec<(usize, Header)> = Vec::new();
    let mut pending: Vec<(usize, Header)> = Vec::new();
    let mut paths: BTreeMap<(Vec<usize>, usize), Histogram> = BTreeMap::new();
    let mut unattributed = 0u64;
    let warm_until = Instant::now() + o.warmup;
    // Start and end of the window: on the clock here, and in CLOCK_MONOTONIC ns.
    let mut window: Option<(Instant, u64, u64)> = None;
    let mut rss: Option<RssSampler> = None;
    let mut last_progress = Instant::now();
    let mut interrupted = false;
    let total = o.duration.as_secs_f64();
    let window_ns = u64::try_from(o.duration.as_nanos()).unwrap_or(u64::MAX);
    loop {
        if STOP.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        if supervisor.is_finished() {
            bail!("the graph stopped during the benchmark");
        }
        let now = Instant::now();
        if window.is_none() && now >= warm_until {
            let t0 = now_ns();
            window = Some((now, t0, t0.saturating_add(window_ns)));
            rss = Some(RssSampler::start(graph.clone()));
        }
        if let Some((t0, _, _)) = window
            && now.duration_since(t0) >= o.duration
        {
            break;
        }
        let measuring = window.is_some();
        // Every stream's new samples first, in publishing order, then their paths: a sample at
        // a path's end may arrive in the same poll as the upstream sample that carried its
        // origin, and a node passing a sample on unchanged publishes its stamps after their
        // source.
        drain(&mut streams, measuring, &mut batch);
        for (si, h) in &batch {
            tracer.note(*si, h);
        }
        // The path ends of the previous poll, traced now that this poll's samples are noted
        // too: an upstream sample the benchmark read late is known by then.
        trace_all(&tracer, &pending, &mut paths, &mut unattributed);
        pending.clear();
        if measuring {
            pending.extend(batch.iter().filter(|(si, _)| streams[*si].path_end));
        }
        // Forget origin stamps too old to be any sample's origin still.
        tracer.forget_before(now_ns().saturating_sub(ORIGIN_MEMORY_NS));
        let bounds = window.map(|(_, a, b)| (a, b));
        for n in &mut nodes {
            while let Ok(Some(sample)) = n.sub.receive() {
                n.take(Snapshot::of(sample.payload()), bounds);
            }
        }
        let every = if on_terminal() { 500 } else { 5000 };
        if last_progress.elapsed() >= Duration::from_millis(every) {
            last_progress = Instant::now();
            let line = match window {
                None => "bench: warming up".to_owned(),
                Some((t0, _, _)) => {
                    let misses: u64 = nodes
                        .iter()
                        .filter_map(|n| n.window().map(|w| w.misses))
                        .sum();
                    let samples: u64 = streams.iter().map(|s| s.samples).sum();
                    format!(
                        "bench: {:>5.1} / {total:.1} s  {samples} samples on {} streams  {misses} deadline misses",
                        t0.elapsed().as_secs_f64(),
                        streams.len()
                    )
                }
            };
            progress(&line);
        }
        std::thread::sleep(POLL);
    }
    let measured_ns = window.map_or(0, |(t0, _, _)| t0.elapsed().as_nanos() as u64);
    // What arrived meanwhile can still name the last path ends' sources.
    drain(&mut streams, false, &mut batch);
    for (si, h) in &batch {
        tracer.note(*si, h);
    }
    trace_all(&tracer, &pending, &mut paths, &mut unattributed);
    // Each node's figures end at its first snapshot after the window: wait for those (nodes
    // publish every 0.5 s, idle input-triggered ones at their housekeeping).
    let until = Instant::now() + Duration::from_millis(1500);
    let bounds = window.map(|(_, a, b)| (a, b));
    while !interrupted && Instant::now() < until && nodes.iter().any(|n| n.began && !n.done) {
        for n in &mut nodes {
            while let Ok(Some(sample)) = n.sub.receive() {
                n.take(Snapshot::of(sample.payload()), bounds);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let rss = rss.map(RssSampler::finish).unwrap_or_default();
    Ok(Measured {
        nodes,
        streams,
        paths,
        unattributed,
        window_ns: measured_ns,
        interrupted,
        rss,
        stress,
        notes,
    })
}

#[allow(clippy::too_many_arguments)]
fn build_report(
    o: &Options,
    g: &CheckedGraph,
    launches: &BTreeMap<String, NodeLaunch>,
    m: &mut Measured,
    summary: &RunSummary,
    baselines: Vec<Baseline>,
    started_utc: String,
    recorded: bool,
) -> Report {
    let mut notes = std::mem::take(&mut m.notes);
    if m.interrupted {
        notes.push(
            "the run was interrupted before the end of its window (and the baselines skipped)"
                .to_owned(),
        );
    }
    if o.stress.is_some() && !baselines.is_empty() {
        notes.push("the baselines ran under the same stress as the graph".to_owned());
    }
    let window_s = m.window_ns as f64 / 1e9;
    let baseline_at = |bytes: u64| baselines.iter().find(|b| b.payload_bytes == bytes);

    let mut nodes = Vec::new();
    let mut edges = Vec::new();
    for n in &m.nodes {
        let launch = &launches[&n.id];
        let Some(w) = n.window() else {
            notes.push(format!(
                "node `{}` published no histograms in the window: left out",
                n.id
            ));
            continue;
        };
        let restarts = summary.restarts.get(&n.id).copied().unwrap_or(0);
        if restarts > 0 {
            notes.push(format!(
                "node `{}` was restarted {restarts} times in the run; within the window, each process's part up to its last snapshot counts",
                n.id
            ));
        }
        // The node's last statistics, published as it stopped: the whole life of its process.
        let final_stats = summary.stats.get(&n.id);
        let rt_asked =
            launch.rt.priority.is_some() || launch.rt.cpu.is_some() || launch.rt.lock_memory;
        let rt_applied = final_stats.and_then(|s| match s.rt_applied {
            0 => Some(false),
            1 => Some(true),
            _ => None,
        });
        if rt_asked && rt_applied == Some(false) {
            notes.push(format!(
                "node `{}`: its real-time settings were not all applied (see its log)",
                n.id
            ));
        }
        let end = n.latest.as_ref();
        nodes.push(NodeReport {
            name: n.id.clone(),
            operator: launch.operator.clone(),
            rate_hz: launch.rate_hz,
            deadline_ms: launch.deadline_ns.map(|d| d as f64 / 1e6),
            rt_asked,
            rt_applied,
            steps: w.steps,
            skipped_ticks: w.skipped_ticks,
            misses: w.misses,
            held: w.held,
            step_errors: w.step_errors,
            restarts,
            run_steps: final_stats.map_or(end.map_or(0, |e| e.steps), |s| s.steps),
            run_skipped_ticks: final_stats
                .map_or(end.map_or(0, |e| e.skipped_ticks), |s| s.skipped_ticks),
            run_misses: final_stats.map_or(end.map_or(0, |e| e.misses), |s| s.misses),
            step_ns: Hist::of(&w.step),
            jitter_ns: launch.rate_hz.map(|_| Hist::of(&w.jitter)),
            timeline: n.timeline.clone(),
            rss_kib: m.rss.get(&n.id).cloned(),
        });
        let mut reported = 0;
        for (port, input) in &launch.inputs {
            let Some(i) = w.inputs.get(port) else {
                continue;
            };
            reported += 1;
            let stream = m.streams.iter().find(|s| s.name == input.from);
            let bytes = stream.map_or(0, |s| s.bytes);
            let type_name = stream.map_or_else(String::new, |s| s.kind.type_name());
            let sampled = launch.rate_hz.is_some() || !input.trigger;
            let p50 = i.latency.value_at_quantile(0.5) as f64;
            let ratio = |b: &Hist| {
                (!sampled && b.summary.p50 > 0 && i.latency.count() > 0)
                    .then(|| p50 / b.summary.p50 as f64)
            };
            let base = baseline_at(bytes);
            edges.push(EdgeReport {
                from: input.from.clone(),
                to: format!("{}/{port}", n.id),
                type_name,
                payload_bytes: bytes,
                sampled,
                received: i.received,
                dropped: i.dropped,
                superseded: i.superseded,
                deadline_misses: i.misses,
                latency_ns: Hist::of(&i.latency),
                vs_raw_iceoryx2: base.and_then(|b| ratio(&b.raw_iceoryx2_ns)),
                vs_unix_socket: base.and_then(|b| ratio(&b.unix_socket_ns)),
            });
        }
        if reported < launch.inputs.len() {
            notes.push(format!(
                "node `{}`: {} of its inputs have no figures (more than {} inputs, or a name longer than 32 bytes)",
                n.id,
                launch.inputs.len() - reported,
                dexflow_runtime::stats::MAX_HISTOGRAM_INPUTS
            ));
        }
    }

    let streams = m
        .streams
        .iter()
        .map(|s| {
            if s.missed > 0 {
                notes.push(format!(
                    "the benchmark's own subscriber missed {} samples of `{}` (its end-to-end figures are from the rest)",
                    s.missed, s.name
                ));
            }
            StreamReport {
                name: s.name.clone(),
                type_name: s.kind.type_name(),
                payload_bytes: s.bytes,
                samples: s.samples,
                missed_by_bench: s.missed,
                rate_hz: if window_s > 0.0 {
                    s.samples as f64 / window_s
                } else {
                    0.0
                },
                origin_age_ns: Hist::of(&s.origin_age),
            }
        })
        .collect();

    let paths = m
        .paths
        .iter()
        .map(|((chain, si), h)| {
            let nodes: Vec<String> = chain.iter().map(|n| m.nodes[*n].id.clone()).collect();
            let source = nodes.first().cloned().unwrap_or_default();
            let sink_stream = &m.streams[*si];
            PathReport {
                name: format!("{} ({})", nodes.join(" -> "), sink_stream.name),
                source,
                sink: sink_stream.name.clone(),
                nodes,
                latency_ns: Hist::of(h),
            }
        })
        .collect();
    if m.unattributed > 0 {
        notes.push(format!(
            "{} samples at path ends carried an origin stamp the benchmark had not seen published (left out of the paths)",
            m.unattributed
        ));
    }
    let recorder_drops = summary
        .stats
        .get(RECORDER_NODE)
        .map(|s| {
            s.inputs[..(s.input_count as usize).min(s.inputs.len())]
                .iter()
                .map(|i| (i.name.as_str().to_owned(), i.dropped))
                .collect()
        })
        .unwrap_or_default();
    Report {
        format: FORMAT.to_owned(),
        graph: g.spec.graph.clone(),
        graph_file: o.graph_file.display().to_string(),
        started_utc,
        machine: machine(),
        settings: Settings {
            duration_s: o.duration.as_secs_f64(),
            warmup_s: o.warmup.as_secs_f64(),
            stress: o.stress.map(|k| k.name().to_owned()),
            rt: match o.rt {
                None => "graph",
                Some(RtMode::On) => "on",
                Some(RtMode::Off) => "off",
            }
            .to_owned(),
            record: recorded,
            baseline_samples: o.baseline_samples,
        },
        window_s,
        nodes,
        edges,
        streams,
        paths,
        baselines,
        recorder_drops,
        recorder_rss_kib: m.rss.get(RECORDER_NODE).cloned(),
        notes,
    }
}

/// Resident memory at the end, and how much it grew over the window.
fn rss_text(m: &Rss) -> String {
    format!(
        "{:.1} ({:+.1})",
        m.end as f64 / 1024.0,
        (m.end as f64 - m.start as f64) / 1024.0
    )
}

/// The terminal summary of a report.
pub fn print_summary(r: &Report, json: &Path, svg: &Path) {
    use super::compare::format_ns as t;
    println!(
        "dexflow bench: graph `{}` for {:.1} s on {} ({} CPUs, {}), stress {}, rt {}",
        r.graph,
        r.window_s,
        r.machine.hostname,
        r.machine.cpus,
        if r.machine.preempt_rt {
            "PREEMPT_RT"
        } else {
            "no PREEMPT_RT"
        },
        r.settings.stress.as_deref().unwrap_or("none"),
        r.settings.rt
    );
    println!();
    println!("end to end (capture to publish at the path's end):");
    let w = r.paths.iter().map(|p| p.name.len()).max().unwrap_or(4);
    println!(
        "  {:<w$} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "path", "samples", "min", "p50", "p90", "p99", "p99.9", "max"
    );
    for p in &r.paths {
        let s = &p.latency_ns.summary;
        println!(
            "  {:<w$} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
            p.name,
            s.count,
            t(s.min as f64),
            t(s.p50 as f64),
            t(s.p90 as f64),
            t(s.p99 as f64),
            t(s.p999 as f64),
            t(s.max as f64)
        );
    }
    println!();
    println!(
        "edges (publish to receive, measured by the consumer; * = sampled at the consumer's own steps, includes that wait):"
    );
    println!(
        "  {:<44} {:>9} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7}",
        "edge", "bytes", "samples", "p50", "p99", "p99.9", "max", "vs raw", "dropped"
    );
    for e in &r.edges {
        let s = &e.latency_ns.summary;
        println!(
            "  {:<44} {:>9} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7}",
            format!(
                "{} -> {}{}",
                e.from,
                e.to,
                if e.sampled { " *" } else { "" }
            ),
            e.payload_bytes,
            s.count,
            t(s.p50 as f64),
            t(s.p99 as f64),
            t(s.p999 as f64),
            t(s.max as f64),
            e.vs_raw_iceoryx2
                .map_or_else(|| "-".to_owned(), |x| format!("{x:.2}x")),
            e.dropped
        );
    }
    println!();
    println!("nodes:");
    println!(
        "  {:<14} {:>7} {:>9} {:>9} {:>9} {:>11} {:>11} {:>7} {:>8} {:>16}",
        "node",
        "steps",
        "step p50",
        "step p99",
        "step max",
        "jitter p99",
        "jitter max",
        "misses",
        "skipped",
        "rss MiB (+grew)"
    );
    for n in &r.nodes {
        let s = &n.step_ns.summary;
        let (jp99, jmax) = n
            .jitter_ns
            .as_ref()
            .map_or(("-".to_owned(), "-".to_owned()), |j| {
                (t(j.summary.p99 as f64), t(j.summary.max as f64))
            });
        println!(
            "  {:<14} {:>7} {:>9} {:>9} {:>9} {:>11} {:>11} {:>7} {:>8} {:>16}",
            n.name,
            n.steps,
            t(s.p50 as f64),
            t(s.p99 as f64),
            t(s.max as f64),
            jp99,
            jmax,
            n.misses,
            n.skipped_ticks,
            n.rss_kib.as_ref().map_or_else(|| "-".to_owned(), rss_text)
        );
    }
    if let Some(m) = &r.recorder_rss_kib {
        println!("  {:<14} {:>105}", RECORDER_NODE, rss_text(m));
    }
    if !r.baselines.is_empty() {
        println!();
        println!("baselines (same run, another process, woken by an event / reading a socket):");
        println!(
            "  {:>9} {:>12} {:>12} {:>12} {:>12}",
            "bytes", "iceoryx2 p50", "iceoryx2 p99", "socket p50", "socket p99"
        );
        for b in &r.baselines {
            println!(
                "  {:>9} {:>12} {:>12} {:>12} {:>12}",
                b.payload_bytes,
                t(b.raw_iceoryx2_ns.summary.p50 as f64),
                t(b.raw_iceoryx2_ns.summary.p99 as f64),
                t(b.unix_socket_ns.summary.p50 as f64),
                t(b.unix_socket_ns.summary.p99 as f64)
            );
        }
    }
    let misses: Vec<String> = r
        .nodes
        .iter()
        .filter(|n| n.misses > 0)
        .map(|n| format!("`{}` {}", n.name, n.misses))
        .collect();
    println!();
    if misses.is_empty() {
        println!("deadline misses: none");
    } else {
        println!("deadline misses: {}", misses.join(", "));
    }
    let edge_drops: u64 = r.edges.iter().map(|e| e.dropped).sum();
    let recorder_drops: u64 = r.recorder_drops.iter().map(|(_, d)| d).sum();
    if r.settings.record {
        println!(
            "drops: {edge_drops} on queued inputs in the window, {recorder_drops} by the recorder over the run"
        );
    } else {
        println!("drops: {edge_drops} on queued inputs in the window (no recorder in this run)");
    }
    for n in &r.notes {
        println!("note: {n}");
    }
    println!("report: {} and {}", json.display(), svg.display());
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(seq: u64, capture_ns: u64, origin_ns: u64) -> Header {
        Header {
            seq,
            capture_ns,
            origin_ns,
            publish_ns: capture_ns + 1,
        }
    }

    /// Nodes 0 (camera), 1 (cloud), 2 (policy), 3 (robot), 4 (control); streams 0 camera/rgbd,
    /// 1 cloud/points, 2 policy/actions, 3 robot/state, 4 control/command.
    fn tracer() -> Tracer {
        let inputs_of = vec![vec![], vec![0], vec![1, 3], vec![4], vec![3, 2]];
        Tracer::new(inputs_of, vec![0, 1, 2, 3, 4])
    }

    #[test]
    fn an_origin_is_followed_back_along_the_streams_that_carried_it() {
        let mut t = tracer();
        t.note(0, &header(0, 100, 100)); // a camera frame
        t.note(3, &header(0, 150, 150)); // a robot state
        t.note(1, &header(0, 110, 100)); // the cloud of the frame
        t.note(2, &header(0, 160, 100)); // a chunk from the cloud (older than the state)
        t.note(4, &header(0, 170, 100)); // a command from the chunk
        assert_eq!(t.trace(4, 100), Some(vec![0, 1, 2, 4]));
        // A command whose oldest data is the state came straight from the robot.
        t.note(4, &header(1, 220, 150));
        assert_eq!(t.trace(4, 150), Some(vec![3, 4]));
        // An origin nobody captured, or one forgotten, is not attributed.
        assert_eq!(t.trace(4, 999), None);
        t.forget_before(120);
        assert_eq!(t.trace(4, 100), None);
        assert_eq!(t.trace(4, 150), Some(vec![3, 4]));
    }

    #[test]
    fn a_stamp_passed_on_unchanged_keeps_its_first_publisher_as_its_source() {
        let mut t = tracer();
        // The controller passing the robot's state on (a request), read by the benchmark before
        // the state itself: both with origin == capture, the state published first. The robot
        // captured it.
        let mut passed = header(0, 150, 150);
        passed.publish_ns = 180;
        t.note(4, &passed);
        t.note(3, &header(0, 150, 150));
        assert_eq!(t.trace(4, 150), Some(vec![3, 4]));
    }

    #[test]
    fn a_stamp_that_reached_a_node_twice_is_traced_along_the_shorter_way() {
        // Node 2 (policy) reads the robot's state (stream 3) directly and as a request passed
        // on by node 4 (stream 4), which reads the state too; the request comes first in port
        // order. The chain is the direct one.
        let mut t = Tracer::new(
            vec![vec![], vec![], vec![4, 3], vec![], vec![3]],
            vec![0, 1, 2, 3, 4],
        );
        t.note(3, &header(0, 150, 150));
        t.note(4, &header(0, 150, 150));
        t.note(2, &header(0, 170, 150));
        assert_eq!(t.trace(2, 150), Some(vec![3, 2]));
    }

    fn snapshot(pid: u32, t_ns: u64, steps: u64, misses: u64, step_ns: &[u64]) -> Snapshot {
        let mut step = Histogram::new();
        for v in step_ns {
            step.record(*v);
        }
        Snapshot {
            t_ns,
            pid,
            steps,
            skipped_ticks: 0,
            misses,
            held: 0,
            step_errors: 0,
            step,
            jitter: Histogram::new(),
            inputs: BTreeMap::new(),
        }
    }

    #[test]
    fn a_restarted_node_adds_up_the_parts_of_its_processes_in_the_window() {
        // A domain of its own, removed at the end.
        let mut config = iceoryx_config();
        config.global.prefix =
            FileName::new(format!("dfwatch{}_", std::process::id()).as_bytes()).unwrap();
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap();
        let sub = open_histograms_service(&node, "watch-test", &format!("n{}", std::process::id()))
            .unwrap()
            .subscriber_builder()
            .create()
            .unwrap();
        let mut w = NodeWatch::new("n".into(), sub);
        let window = Some((10, 100));
        // Before the window: ignored.
        w.take(snapshot(1, 5, 50, 0, &[1; 50]), window);
        // Process 1 from 60 steps to 90 (3 misses), then killed; process 2 runs 40 steps (1
        // miss) in the window. Its 40 steps are more than process 1's 30: a restart must be
        // seen from the pid, not from a counter going down.
        w.take(snapshot(1, 12, 60, 2, &[1; 60]), window);
        w.take(
            snapshot(1, 40, 90, 5, &[[1; 60].as_slice(), &[7; 30]].concat()),
            window,
        );
        w.take(snapshot(2, 60, 10, 0, &[9; 10]), window);
        w.take(snapshot(2, 101, 40, 1, &[9; 40]), window);
        // After the first snapshot past the window's end: ignored.
        w.take(snapshot(2, 150, 90, 9, &[9; 90]), window);
        let total = w.window().unwrap();
        assert_eq!(total.steps, 30 + 40);
        assert_eq!(total.misses, 3 + 1);
        assert_eq!(total.step.count(), 70);
        assert_eq!(total.step.value_at_quantile(0.0), 7);
        assert_eq!(total.step.max(), 9);
        let steps: Vec<u64> = w.timeline.iter().map(|p| p.steps).collect();
        assert_eq!(steps, [30, 10, 30]);

        // A process that starts only after the window's end adds nothing; neither does a node
        // whose first snapshot in the window comes after its end.
        w.sub = open_histograms_service(&node, "watch-test", &format!("m{}", std::process::id()))
            .unwrap()
            .subscriber_builder()
            .create()
            .unwrap();
        let mut late = NodeWatch::new("m".into(), w.sub);
        late.take(snapshot(1, 12, 60, 2, &[1; 60]), window);
        late.take(snapshot(1, 40, 90, 5, &[1; 90]), window);
        late.take(snapshot(2, 120, 500, 50, &[9; 500]), window);
        let total = late.window().unwrap();
        assert_eq!((total.steps, total.misses, total.step.count()), (30, 3, 30));
        let sub = late.sub;
        let mut stuck = NodeWatch::new("s".into(), sub);
        stuck.take(snapshot(1, 150, 10, 0, &[1; 10]), window);
        assert!(stuck.window().is_none());
        drop(stuck);
        drop(node);
        dexflow_runtime::node_main::remove_domain_counter_if_unused(&config);
    }

    #[test]
    fn a_chain_with_a_missing_hop_is_not_guessed() {
        let mut t = tracer();
        t.note(0, &header(0, 100, 100));
        // The cloud carrying stamp 100 was never seen: the chunk cannot be traced to the camera.
        t.note(2, &header(0, 160, 100));
        assert_eq!(t.trace(2, 100), None);
    }
}
