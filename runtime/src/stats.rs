//! Per-node statistics, published by every host a few times a second on
//! `dexflow/<graph>/_stats/<node>`. The first sample tells the supervisor the node is ready; the
//! stream is its heartbeat; `dexflow top` shows it.

use dexflow_schemas::{FrameName, Header, Plain, Stamped, ZeroCopySend};

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use crate::histogram::{Histogram, HistogramData};
use crate::launch::stats_service;

/// Opens (or creates) a node's statistics service. The host publishes on it and the supervisor
/// and `dexflow top` subscribe; every side opens it through here, so the settings agree.
pub fn open_stats_service<S: Service>(
    node: &Node<S>,
    graph: &str,
    node_id: &str,
) -> Result<PortFactory<S, NodeStats, ()>, String> {
    let name = ServiceName::new(&stats_service(graph, node_id)).map_err(|e| format!("{e:?}"))?;
    node.service_builder(&name)
        .publish_subscribe::<NodeStats>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(4)
        .max_subscribers(8)
        .max_publishers(2)
        .open_or_create()
        .map_err(|e| format!("statistics service of node `{node_id}`: {e:?}"))
}

/// Most inputs a node reports figures for.
pub const MAX_REPORTED_INPUTS: usize = 16;

/// Node states in [`NodeStats::state`].
pub mod node_state {
    /// Ports open, stepping.
    pub const RUNNING: u32 = 1;
    /// Stopping on request.
    pub const STOPPING: u32 = 2;
    /// Started as a hot-swap replacement, not yet publishing.
    pub const STANDBY: u32 = 3;
}

/// Five figures of a latency histogram, nanoseconds.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dexflow.LatencyFigures.v1")]
pub struct LatencyFigures {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Largest.
    pub max: u64,
}
unsafe impl Plain for LatencyFigures {}

impl LatencyFigures {
    /// The figures of a histogram.
    pub fn of(h: &Histogram) -> Self {
        Self {
            count: h.count(),
            p50: h.value_at_quantile(0.5),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            max: h.max(),
        }
    }
}

/// Figures of one input.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dexflow.InputStats.v1")]
pub struct InputStats {
    /// Port name.
    pub name: FrameName,
    /// Samples received.
    pub received: u64,
    /// Samples replaced by a newer one before a step read them (latest-value inputs).
    pub superseded: u64,
    /// Samples published but lost before this queued input received them (its queue
    /// overflowed), counted from gaps in sequence numbers. Latest-value inputs count such gaps
    /// as superseded.
    pub dropped: u64,
    /// Times the input's deadline passed without data.
    pub misses: u64,
    /// Publish-to-receive latency.
    pub latency: LatencyFigures,
}
unsafe impl Plain for InputStats {}

/// Most reject reasons a node reports.
pub const MAX_REPORTED_REJECTS: usize = 16;

/// How many input samples an operator rejected for one reason.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dexflow.RejectStats.v1")]
pub struct RejectStats {
    /// The reason.
    pub reason: FrameName,
    /// Samples rejected.
    pub count: u64,
}
unsafe impl Plain for RejectStats {}

/// Statistics of one node.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.NodeStats.v1")]
pub struct NodeStats {
    /// Sample header.
    pub header: Header,
    /// Node id.
    pub node: FrameName,
    /// Process id.
    pub pid: u32,
    /// [`node_state`].
    pub state: u32,
    /// Steps taken.
    pub steps: u64,
    /// Periodic ticks that were skipped because a step overran.
    pub skipped_ticks: u64,
    /// Node deadline misses (overruns, or no trigger in time).
    pub misses: u64,
    /// Steps skipped by the `hold` miss policy.
    pub held: u64,
    /// Steps that returned an error.
    pub step_errors: u64,
    /// Samples that could not be sent.
    pub send_failures: u64,
    /// Receives that failed.
    pub receive_failures: u64,
    /// Step duration.
    pub step_ns: LatencyFigures,
    /// Lateness of periodic wake-ups against their absolute deadline.
    pub jitter_ns: LatencyFigures,
    /// Inputs in use in `inputs`.
    pub input_count: u32,
    /// Whether real-time settings were all applied (1), partly or not (0), or not asked for (2).
    pub rt_applied: u32,
    /// Per-input figures.
    pub inputs: [InputStats; MAX_REPORTED_INPUTS],
    /// Reasons in use in `rejects`.
    pub reject_count: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Input samples rejected at the operator boundary, per reason.
    pub rejects: [RejectStats; MAX_REPORTED_REJECTS],
}

impl Stamped for NodeStats {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}
unsafe impl Plain for NodeStats {}
impl dexflow_schemas::Message for NodeStats {}

/// Inputs whose full latency histograms a node publishes in [`NodeHistograms`].
pub const MAX_HISTOGRAM_INPUTS: usize = 8;

/// How often a node in a benchmark publishes its [`NodeHistograms`].
pub const HISTOGRAM_PERIOD_NS: u64 = 500_000_000;

/// Service name of a node's full histograms (published only in benchmark runs).
pub fn histograms_service(graph: &str, node: &str) -> String {
    format!("dexflow/{graph}/_hist/{node}")
}

/// A node's full histograms and counters since it started, published about twice a second
/// (every [`HISTOGRAM_PERIOD_NS`], at the first housekeeping after it) in benchmark runs (`dexflow bench GRAPH`) on `dexflow/<graph>/_hist/<node>`. A reader takes the
/// difference of two samples for the figures of the time between them
/// ([`Histogram::since`]).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.NodeHistograms.v1")]
pub struct NodeHistograms {
    /// `capture_ns`: when the histograms were read.
    pub header: Header,
    /// Node id.
    pub node: FrameName,
    /// Process id.
    pub pid: u32,
    /// Inputs in use in the per-input arrays.
    pub input_count: u32,
    /// Steps taken.
    pub steps: u64,
    /// Periodic ticks skipped because a step overran.
    pub skipped_ticks: u64,
    /// Node deadline misses.
    pub misses: u64,
    /// Steps skipped by the `hold` miss policy.
    pub held: u64,
    /// Steps that returned an error.
    pub step_errors: u64,
    /// Input port names.
    pub input_names: [FrameName; MAX_HISTOGRAM_INPUTS],
    /// Samples received per input.
    pub input_received: [u64; MAX_HISTOGRAM_INPUTS],
    /// Samples lost before a queued input received them (sequence gaps).
    pub input_dropped: [u64; MAX_HISTOGRAM_INPUTS],
    /// Samples replaced by newer ones before a step read them (latest-value inputs).
    pub input_superseded: [u64; MAX_HISTOGRAM_INPUTS],
    /// Input deadline misses.
    pub input_misses: [u64; MAX_HISTOGRAM_INPUTS],
    /// Step duration.
    pub step: HistogramData,
    /// Lateness of periodic wake-ups.
    pub jitter: HistogramData,
    /// Publish-to-receive latency per input.
    pub inputs: [HistogramData; MAX_HISTOGRAM_INPUTS],
}
unsafe impl Plain for NodeHistograms {}

impl Stamped for NodeHistograms {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}
impl dexflow_schemas::Message for NodeHistograms {}

/// Opens (or creates) a node's histogram service; the node publishes, a benchmark subscribes.
pub fn open_histograms_service<S: Service>(
    node: &Node<S>,
    graph: &str,
    node_id: &str,
) -> Result<PortFactory<S, NodeHistograms, ()>, String> {
    let name =
        ServiceName::new(&histograms_service(graph, node_id)).map_err(|e| format!("{e:?}"))?;
    node.service_builder(&name)
        .publish_subscribe::<NodeHistograms>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .max_subscribers(2)
        .max_publishers(2)
        .open_or_create()
        .map_err(|e| format!("histogram service of node `{node_id}`: {e:?}"))
}
