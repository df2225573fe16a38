//! The JSON report of `dexflow bench GRAPH` (format [`FORMAT`]). Field names are stable: a
//! change that removes or renames a field gets a new format string. Every duration is in
//! nanoseconds (fields ending `_ns`) unless its name says otherwise; every latency figure comes
//! from a full log-linear histogram (no sampling), whose quantiles are within 1/64 of the true
//! value and never below it. A node's and an edge's figures are the difference of two snapshots
//! of the node's histograms, the first and the last within about 0.5 s after the window's start
//! and end; their min and max are then bucket bounds (within 1/64).

use dexflow_runtime::histogram::{Histogram, Summary};
use serde::{Deserialize, Serialize};

/// The format string of this report.
pub const FORMAT: &str = "dexflow.bench.graph.v1";

/// A histogram: its summary and its non-empty buckets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hist {
    /// Count, min, p50, p90, p99, p99.9, max and mean.
    pub summary: Summary,
    /// Non-empty buckets as `[low, high, count]`, both ends inclusive, in increasing order.
    pub buckets: Vec<[u64; 3]>,
}

impl Hist {
    /// The report form of a histogram.
    pub fn of(h: &Histogram) -> Self {
        Self {
            summary: h.summary(),
            buckets: h.iter_buckets().map(|(l, h, c)| [l, h, c]).collect(),
        }
    }
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// [`FORMAT`].
    pub format: String,
    /// Graph name.
    pub graph: String,
    /// Graph file as given.
    pub graph_file: String,
    /// When the run started, UTC, ISO 8601.
    pub started_utc: String,
    /// The machine.
    pub machine: Machine,
    /// How the run was made.
    pub settings: Settings,
    /// Length of the measured window (after the warm-up), seconds.
    pub window_s: f64,
    /// Per node.
    pub nodes: Vec<NodeReport>,
    /// Per edge (one producer output into one consumer input).
    pub edges: Vec<EdgeReport>,
    /// Per stream (one producer output), as seen by the benchmark's own subscriber.
    pub streams: Vec<StreamReport>,
    /// End to end, per path from the node that captured the oldest data to a path's end.
    pub paths: Vec<PathReport>,
    /// Raw iceoryx2 and Unix-socket baselines at the graph's payload sizes.
    pub baselines: Vec<Baseline>,
    /// Samples the recorder could not keep over the whole run, per stream (empty when not
    /// recording).
    pub recorder_drops: Vec<(String, u64)>,
    /// Resident memory of the recorder's process over the window, KiB.
    pub recorder_rss_kib: Option<Rss>,
    /// Things a reader should know about this run (RT settings refused, restarts, ...).
    pub notes: Vec<String>,
}

/// The machine the run was made on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    /// Host name.
    pub hostname: String,
    /// CPU model (from /proc/cpuinfo).
    pub cpu_model: String,
    /// CPUs this process may use (`available_parallelism`).
    pub cpus: usize,
    /// Kernel release and version (`uname -rv`).
    pub kernel: String,
    /// Whether the kernel is PREEMPT_RT (`/sys/kernel/realtime`).
    pub preempt_rt: bool,
}

/// How the run was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    /// Measured window asked for, seconds.
    pub duration_s: f64,
    /// Warm-up before the window, seconds.
    pub warmup_s: f64,
    /// `cpu`, `memory` or `io`, when a stress load ran beside the graph.
    pub stress: Option<String>,
    /// `on` (SCHED_FIFO and locked memory asked for every node), `off` (every `rt:` setting
    /// removed) or `graph` (as the graph file says).
    pub rt: String,
    /// Whether the graph's recorder ran.
    pub record: bool,
    /// Samples per baseline case.
    pub baseline_samples: usize,
}

/// One node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeReport {
    /// Node id.
    pub name: String,
    /// Operator kind.
    pub operator: String,
    /// Periodic rate, if periodic.
    pub rate_hz: Option<f64>,
    /// Node deadline, ms.
    pub deadline_ms: Option<f64>,
    /// Whether real-time settings were asked for.
    pub rt_asked: bool,
    /// Whether they were all applied (`None`: not asked for, or not known).
    pub rt_applied: Option<bool>,
    /// Steps in the window.
    pub steps: u64,
    /// Periodic ticks skipped in the window because a step overran.
    pub skipped_ticks: u64,
    /// Deadline misses in the window.
    pub misses: u64,
    /// Steps skipped by the `hold` miss policy in the window.
    pub held: u64,
    /// Steps that returned an error in the window.
    pub step_errors: u64,
    /// Restarts during the whole run.
    pub restarts: u32,
    /// Steps of the node's (last) process from its start to its stop, warm-up included.
    pub run_steps: u64,
    /// Periodic ticks that process skipped from its start to its stop.
    pub run_skipped_ticks: u64,
    /// Deadline misses of that process from its start to its stop.
    pub run_misses: u64,
    /// Step duration.
    pub step_ns: Hist,
    /// Lateness of periodic wake-ups against their absolute schedule (periodic nodes only).
    pub jitter_ns: Option<Hist>,
    /// The window in intervals between the node's snapshots (about 0.5 s; longer for an idle
    /// input-triggered node, which publishes at its housekeeping).
    pub timeline: Vec<TimelinePoint>,
    /// Resident memory of the node's process, KiB.
    pub rss_kib: Option<Rss>,
}

/// One interval of a node's timeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimelinePoint {
    /// End of the interval, seconds from the window's start.
    pub t_s: f64,
    /// Steps in the interval.
    pub steps: u64,
    /// Deadline misses in the interval.
    pub misses: u64,
    /// Wake-up lateness p99 and max in the interval (0 for non-periodic nodes).
    pub jitter_p99_ns: u64,
    /// See `jitter_p99_ns`.
    pub jitter_max_ns: u64,
    /// Longest step in the interval.
    pub step_max_ns: u64,
}

/// Resident memory over the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rss {
    /// At the window's start.
    pub start: u64,
    /// At the window's end.
    pub end: u64,
    /// Largest seen.
    pub max: u64,
}

/// One edge: a producer's output into a consumer's input, measured by the consumer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EdgeReport {
    /// `node/output`.
    pub from: String,
    /// `node/input`.
    pub to: String,
    /// Message type.
    pub type_name: String,
    /// Largest payload seen on the stream, bytes.
    pub payload_bytes: u64,
    /// Whether the consumer samples this input at steps of its own (a periodic consumer, or an
    /// input that does not trigger its consumer): its latency then includes the wait for that
    /// step, up to the consumer's period or its trigger's, and is not compared with the
    /// transport baselines.
    pub sampled: bool,
    /// Samples received in the window.
    pub received: u64,
    /// Samples lost before a queued input took them.
    pub dropped: u64,
    /// Samples replaced by newer ones before a step read them (latest-value inputs).
    pub superseded: u64,
    /// Input deadline misses.
    pub deadline_misses: u64,
    /// Publish-to-receive latency.
    pub latency_ns: Hist,
    /// Median latency over the raw iceoryx2 baseline's at the same payload size.
    pub vs_raw_iceoryx2: Option<f64>,
    /// Median latency over the Unix-socket copy's at the same payload size.
    pub vs_unix_socket: Option<f64>,
}

/// One stream, as the benchmark's own subscriber saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamReport {
    /// `node/output`.
    pub name: String,
    /// Message type.
    pub type_name: String,
    /// Largest payload seen, bytes.
    pub payload_bytes: u64,
    /// Samples seen in the window.
    pub samples: u64,
    /// Samples the benchmark's subscriber missed (sequence gaps; 0 means it saw every one).
    pub missed_by_bench: u64,
    /// Rate in the window, Hz.
    pub rate_hz: f64,
    /// `publish - origin` of every sample: how old the oldest data it depends on was when it
    /// was published.
    pub origin_age_ns: Hist,
}

/// End-to-end latency along one path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PathReport {
    /// `a -> b -> c (stream)`.
    pub name: String,
    /// The node whose capture stamp the samples carry as their origin.
    pub source: String,
    /// The stream the path ends in, `node/output`.
    pub sink: String,
    /// Nodes along the path, source first.
    pub nodes: Vec<String>,
    /// Origin (capture) to publish at the sink, for the sink's samples whose oldest data came
    /// from `source`.
    pub latency_ns: Hist,
}

/// The transport baselines at one payload size, measured in the same run right after the graph
/// stopped, under the same `--stress` if any.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Baseline {
    /// Payload bytes.
    pub payload_bytes: u64,
    /// A plain iceoryx2 publisher to a subscriber in another process woken by an iceoryx2
    /// event: publish to receive.
    pub raw_iceoryx2_ns: Hist,
    /// The same payload copied through a Unix stream socket to another process: write to the
    /// last byte read.
    pub unix_socket_ns: Hist,
}
