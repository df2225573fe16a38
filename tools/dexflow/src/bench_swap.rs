//! `dexflow bench swap GRAPH --node NODE`: hot swap under load.
//!
//! Runs the graph under the supervisor in this process (no recording, in an iceoryx2 domain of
//! its own), subscribes to every output of the node and to the streams downstream of it, and
//! swaps the node again and again through the supervisor's swap service, as `dexflow swap`
//! does. Per swap:
//! - how long from the request to the first sample of the new process (the first sample
//!   published after the old node's last step), and where that time went, from the
//!   supervisor's phase stamps;
//! - on every watched stream, the largest interval between consecutive samples (publish stamps)
//!   in the window from the request to one second after that first sample, against the same
//!   figure over an equally long window just before the request with no swap in it (the
//!   graph's own jitter, measured in the same run);
//!
//! and over the whole run, the sequence numbers lost or repeated on every watched stream.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use dexflow_operators::Builtins;
use dexflow_runtime::catalog::{Catalog, ConfigError, OperatorDescription, PathSegment};
use dexflow_runtime::clock::now_ns;
use dexflow_runtime::control::{self, command, supervised_state};
use dexflow_runtime::graph::CheckedGraph;
use dexflow_runtime::launch::{NodeLaunch, PREFIX_ENV, plan};
use dexflow_runtime::node_main::{STOP, iceoryx_config, remove_domain_counter_if_unused};
use dexflow_runtime::port::InputPort;
use dexflow_runtime::record::codec::Kind;
use dexflow_runtime::record::recorder::utc_now;
use dexflow_runtime::record::shm;
use dexflow_runtime::supervisor::{self, RunError, RunOptions, RunSummary};
use dexflow_runtime::swap::{SwapReply, SwapRequest, SwapTimings, read_config_file};
use iceoryx2::prelude::*;
use serde::Serialize;

/// The JSON report's format name.
pub const FORMAT: &str = "dexflow.bench.swap.v1";

/// How long after the new process's first sample a swap's window lasts.
const AFTER_FIRST_SAMPLE_NS: u64 = 1_000_000_000;
/// How long after a commit the new process's first sample may take before the swap counts as
/// failed.
const FIRST_SAMPLE_TIMEOUT: Duration = Duration::from_secs(10);
/// Time left for samples published inside a window to reach the benchmark.
const DELIVERY_MARGIN_NS: u64 = 100_000_000;
/// Pause between polls of the streams.
const POLL: Duration = Duration::from_millis(1);

/// Options of `dexflow bench swap`.
#[derive(Debug)]
pub struct Options {
    /// The checked graph.
    pub graph: CheckedGraph,
    /// The graph file as given.
    pub graph_file: PathBuf,
    /// The node to swap.
    pub node: String,
    /// Number of swaps.
    pub swaps: usize,
    /// The least time from one swap's request to the next.
    pub every: Duration,
    /// Replacement configs, used in turn (empty: the running node's).
    pub configs: Vec<PathBuf>,
    /// A built-in operator kind for the replacement.
    pub operator: Option<String>,
    /// An operator executable for the replacement.
    pub exe: Option<PathBuf>,
    /// Start the replacements without the running node's state.
    pub cold: bool,
    /// Time between the graph running and the first swap.
    pub warmup: Duration,
    /// The JSON report.
    pub json: Option<PathBuf>,
    /// The `dexflow` executable (runs the nodes).
    pub node_exe: PathBuf,
}

// ---------------------------------------------------------------------------------------------
// The pure parts: gaps, sequence numbers, percentiles.

/// One sample seen on a stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Rec {
    seq: u64,
    publish_ns: u64,
}

/// The longest interval between consecutive publish stamps (`stamps` sorted) that overlaps
/// `[lo, hi]`: an interval that begins before the window or ends after it counts whole, so a
/// stall across the window's edge is not cut short. Returns the interval's length and its
/// start; `None` when no interval touches the window.
fn largest_gap(stamps: &[u64], lo: u64, hi: u64) -> Option<(u64, u64)> {
    if hi < lo || stamps.len() < 2 {
        return None;
    }
    // Intervals (stamps[i - 1], stamps[i]) with stamps[i] >= lo and stamps[i - 1] <= hi.
    let first = stamps.partition_point(|&t| t < lo).max(1);
    let end = stamps.partition_point(|&t| t <= hi);
    (first..stamps.len())
        .take_while(|&i| i <= end)
        .map(|i| (stamps[i] - stamps[i - 1], stamps[i - 1]))
        .max_by_key(|&(gap, start)| (gap, std::cmp::Reverse(start)))
}

/// The median interval between consecutive stamps (`stamps` sorted).
fn median_interval(stamps: &[u64]) -> Option<u64> {
    let mut d: Vec<u64> = stamps.windows(2).map(|w| w[1] - w[0]).collect();
    if d.is_empty() {
        return None;
    }
    d.sort_unstable();
    Some(d[d.len() / 2])
}

/// What the sequence numbers of one stream show.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
struct SeqCheck {
    /// Samples seen.
    samples: u64,
    /// Places where sequence numbers were skipped.
    gaps: u64,
    /// Sequence numbers skipped in all.
    lost: u64,
    /// Samples whose sequence number was not above the previous one's.
    repeats: u64,
}

/// One irregularity in a stream's sequence numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
struct SeqEvent {
    /// Publish stamp of the sample after the irregularity.
    publish_ns: u64,
    /// The sequence number before it.
    prev_seq: u64,
    /// The sequence number of the sample.
    seq: u64,
}

/// Checks that the sequence numbers of `recs` (sorted by publish stamp) go up by one.
fn check_seqs(recs: &[Rec]) -> (SeqCheck, Vec<SeqEvent>) {
    let mut c = SeqCheck {
        samples: recs.len() as u64,
        ..SeqCheck::default()
    };
    let mut events = Vec::new();
    for w in recs.windows(2) {
        let (a, b) = (w[0], w[1]);
        if b.seq == a.seq.wrapping_add(1) {
            continue;
        }
        if b.seq > a.seq {
            c.gaps += 1;
            c.lost += b.seq - a.seq - 1;
        } else {
            c.repeats += 1;
        }
        events.push(SeqEvent {
            publish_ns: b.publish_ns,
            prev_seq: a.seq,
            seq: b.seq,
        });
    }
    (c, events)
}

/// Samples that arrived after one published later than them (`recs` in arrival order).
fn arrival_inversions(recs: &[Rec]) -> u64 {
    let mut latest = 0;
    let mut n = 0;
    for r in recs {
        if r.publish_ns < latest {
            n += 1;
        }
        latest = latest.max(r.publish_ns);
    }
    n
}

/// p50 / p90 / max of a figure over the swaps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
struct Summary {
    /// Swaps with a value.
    n: usize,
    p50: f64,
    p90: f64,
    max: f64,
}

/// The nearest-rank percentile `q` (0..=1) of `sorted`, which is not empty.
fn nearest_rank(sorted: &[f64], q: f64) -> f64 {
    // The small offset keeps q * n that lands on an integer (0.9 * 10) from rounding up.
    let rank = (q * sorted.len() as f64 - 1e-9).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// The summary of the known values; `None` when there are none.
fn summarize(values: impl IntoIterator<Item = Option<f64>>) -> Option<Summary> {
    let mut v: Vec<f64> = values
        .into_iter()
        .flatten()
        .filter(|x| x.is_finite())
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(Summary {
        n: v.len(),
        p50: nearest_rank(&v, 0.5),
        p90: nearest_rank(&v, 0.9),
        max: v[v.len() - 1],
    })
}

/// `b - a` in ms, `None` when either stamp is unknown (0).
fn ms_between(a: u64, b: u64) -> Option<f64> {
    (a != 0 && b != 0).then(|| (b as i128 - a as i128) as f64 / 1e6)
}

/// The earliest time for the next request: `every` after the last one, and late enough that
/// the window before it holds no swap: one and a half times the last swap's window after that
/// window's end (the next swap's window may be somewhat longer).
fn next_request_ns(
    last_sent_ns: u64,
    every: Duration,
    busy_until_ns: u64,
    last_len_ns: u64,
) -> u64 {
    let every_ns = u64::try_from(every.as_nanos()).unwrap_or(u64::MAX);
    last_sent_ns
        .saturating_add(every_ns)
        .max(busy_until_ns.saturating_add(last_len_ns + last_len_ns / 2))
}

// ---------------------------------------------------------------------------------------------
// The report.

/// A swap's phases, in ms.
#[derive(Debug, Clone, Copy, Default, Serialize)]
struct Phases {
    /// Request sent -> the supervisor had it.
    to_supervisor_ms: Option<f64>,
    /// The replacement described and its ports checked.
    describe_check_ms: Option<f64>,
    /// Checked -> the standby process started.
    spawn_ms: Option<f64>,
    /// Process start -> ready (ports open, the operator's start done: model loads).
    spawn_to_ready_ms: Option<f64>,
    /// Ready -> the old node's last step ended.
    ready_to_boundary_ms: Option<f64>,
    /// The old node's last step -> the new process's first sample.
    boundary_to_first_sample_ms: Option<f64>,
    /// The new process's first scheduled tick -> its first sample (periodic nodes).
    first_sample_after_tick_ms: Option<f64>,
}

/// One watched stream around one swap.
#[derive(Debug, Clone, Serialize)]
struct StreamAtSwap {
    stream: String,
    /// The old process's last sequence number (outputs of the swapped node).
    last_old_seq: Option<u64>,
    /// The new process's first (outputs of the swapped node).
    first_new_seq: Option<u64>,
    /// Its publish stamp.
    first_new_ns: Option<u64>,
    /// The old process's last sample -> the new one's first (outputs of the swapped node).
    handover_gap_ms: Option<f64>,
    handover_periods: Option<f64>,
    /// The largest gap in the swap's window, and when it began.
    gap_ms: Option<f64>,
    gap_periods: Option<f64>,
    gap_began_after_request_ms: Option<f64>,
    /// The largest gap in the window before, without a swap.
    baseline_gap_ms: Option<f64>,
    baseline_periods: Option<f64>,
    /// `gap_ms / baseline_gap_ms`.
    ratio: Option<f64>,
}

/// One swap.
#[derive(Debug, Clone, Serialize)]
struct SwapRow {
    index: usize,
    /// The replacement's config file, or `running config`.
    config: String,
    ok: bool,
    message: String,
    old_pid: u32,
    new_pid: u32,
    /// When the benchmark sent the request (CLOCK_MONOTONIC ns).
    sent_ns: u64,
    timings: SwapTimings,
    /// The new process's first sample on any output of the node.
    first_new_ns: Option<u64>,
    /// Request sent -> that sample.
    total_ms: Option<f64>,
    phases: Phases,
    /// The swap's window and the one before it without a swap (CLOCK_MONOTONIC ns).
    window_ns: Option<(u64, u64)>,
    baseline_ns: Option<(u64, u64)>,
    /// The window before was cut short (by the graph's start or the previous swap).
    baseline_clipped: bool,
    streams: Vec<StreamAtSwap>,
}

/// A figure over the swaps.
#[derive(Debug, Clone, Serialize)]
struct Figure {
    name: String,
    unit: &'static str,
    summary: Option<Summary>,
}

/// One watched stream over the whole run.
#[derive(Debug, Clone, Serialize)]
struct StreamReport {
    name: String,
    /// The node publishing it.
    node: String,
    /// An output of the swapped node.
    swapped_node_output: bool,
    /// The producer's rate.
    rate_hz: Option<f64>,
    /// Period used for `*_periods`: the producer's, or the stream's median interval for an
    /// input-triggered producer.
    period_ms: Option<f64>,
    period_from: &'static str,
    seq: SeqCheck,
    /// Each irregularity, with the swap whose window it fell in.
    seq_events: Vec<(SeqEvent, Option<usize>)>,
    /// Samples that arrived after one published later.
    arrived_out_of_order: u64,
    receive_failures: u64,
    /// The old process's last sample -> the new one's first, over the swaps.
    handover_gap_ms: Option<Summary>,
    handover_periods: Option<Summary>,
    /// The largest gap per swap and in the window before, over the swaps.
    gap_ms: Option<Summary>,
    gap_began_after_request_ms: Option<Summary>,
    gap_periods: Option<Summary>,
    baseline_gap_ms: Option<Summary>,
    baseline_periods: Option<Summary>,
    ratio: Option<Summary>,
}

/// A consumer's own count of what it lost, from its last statistics.
#[derive(Debug, Clone, Serialize)]
struct ConsumerInput {
    node: String,
    input: String,
    from: String,
    received: u64,
    dropped: u64,
    superseded: u64,
    deadline_misses: u64,
}

#[derive(Debug, Clone, Serialize)]
struct Settings {
    swaps: usize,
    every_s: f64,
    warmup_s: f64,
    configs: Vec<String>,
    operator: Option<String>,
    exe: Option<String>,
    cold: bool,
    window_after_first_sample_s: f64,
    iceoryx_prefix: String,
}

#[derive(Debug, Clone, Serialize)]
struct Report {
    format: &'static str,
    graph: String,
    graph_file: String,
    node: String,
    operator: String,
    rate_hz: Option<f64>,
    started_utc: String,
    settings: Settings,
    swaps_ok: usize,
    swaps_failed: usize,
    /// Request to request, over the swaps (the spacing actually used).
    spacing_s: Option<Summary>,
    figures: Vec<Figure>,
    streams: Vec<StreamReport>,
    swaps: Vec<SwapRow>,
    consumers: Vec<ConsumerInput>,
    restarts: BTreeMap<String, u32>,
    interrupted: bool,
    notes: Vec<String>,
}

// ---------------------------------------------------------------------------------------------
// The run.

/// One stream to watch.
#[derive(Debug, Clone)]
struct StreamPlan {
    name: String,
    node: String,
    own: bool,
    kind: Kind,
    edge: dexflow_runtime::port::EdgeParams,
    rate_hz: Option<f64>,
}

/// A stream being watched.
struct Watched {
    plan: StreamPlan,
    port: Box<dyn InputPort>,
    recs: Vec<Rec>,
    receive_failures: u64,
}

/// What was seen of a stream.
struct StreamData {
    plan: StreamPlan,
    recs: Vec<Rec>,
    receive_failures: u64,
}

/// A swap as the measuring loop saw it.
struct SwapDone {
    index: usize,
    config: String,
    sent_ns: u64,
    /// The window before may begin no earlier (the graph's start or the previous swap's end).
    clean_since_ns: u64,
    outcome: Result<SwapReply, String>,
    first_new_ns: Option<u64>,
    /// Why a committed swap still counts as failed.
    problem: Option<String>,
    window_ns: Option<(u64, u64)>,
}

impl SwapDone {
    fn ok(&self) -> bool {
        self.problem.is_none() && self.outcome.as_ref().is_ok_and(|r| r.ok)
    }
}

struct Measured {
    streams: Vec<StreamData>,
    swaps: Vec<SwapDone>,
    interrupted: bool,
}

/// Removes the domain's node counter on every way out of [`run`], once no node uses the domain.
/// Declared first, it is dropped last.
struct DomainCounterCleanup;

impl Drop for DomainCounterCleanup {
    fn drop(&mut self) {
        remove_domain_counter_if_unused(&iceoryx_config());
    }
}

fn config_error_text(e: &ConfigError) -> String {
    let path = e
        .path
        .iter()
        .map(|p| match p {
            PathSegment::Key(k) => k.clone(),
            PathSegment::Index(i) => i.to_string(),
        })
        .collect::<Vec<_>>()
        .join(".");
    if path.is_empty() {
        e.message.clone()
    } else {
        format!("at `{path}`: {}", e.message)
    }
}

/// The streams of `node` and of every node downstream of it that the benchmark can read.
fn stream_plans(
    g: &CheckedGraph,
    launches: &BTreeMap<String, NodeLaunch>,
    node: &str,
    notes: &mut Vec<String>,
) -> Vec<StreamPlan> {
    // Downstream: every node fed, directly or not, by the swapped node's outputs.
    let mut nodes: Vec<String> = vec![node.to_owned()];
    let mut seen: BTreeSet<String> = nodes.iter().cloned().collect();
    let mut i = 0;
    while i < nodes.len() {
        let producer = nodes[i].clone();
        for (id, l) in launches {
            if !seen.contains(id)
                && l.inputs
                    .values()
                    .any(|inp| inp.from.split_once('/').is_some_and(|(n, _)| n == producer))
            {
                seen.insert(id.clone());
                nodes.push(id.clone());
            }
        }
        i += 1;
    }
    let mut plans = Vec::new();
    for id in &nodes {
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
                    "stream `{name}` has type `{}`, which the benchmark cannot read: not watched",
                    info.type_name
                ));
                continue;
            };
            plans.push(StreamPlan {
                name,
                node: id.clone(),
                own: id == node,
                kind,
                edge: edge.clone(),
                rate_hz: launch.rate_hz,
            });
        }
    }
    plans
}

/// Checks the options against the graph before anything starts; returns the swap requests,
/// one per swap, with the config's label.
fn requests(o: &Options, launch: &NodeLaunch) -> Result<Vec<(String, SwapRequest)>> {
    let g = &o.graph;
    if o.swaps == 0 {
        bail!("--swaps must be at least 1");
    }
    if let Some(k) = &o.operator
        && !Builtins.kinds().contains(&k.as_str())
    {
        bail!(
            "--operator `{k}` is not a built-in operator kind (they are: {})",
            Builtins.kinds().join(", ")
        );
    }
    let exe = match &o.exe {
        Some(p) => {
            let abs = std::path::absolute(p).with_context(|| format!("--exe {}", p.display()))?;
            if !abs.is_file() {
                bail!("--exe {}: no such file", abs.display());
            }
            Some(abs)
        }
        None => None,
    };
    let mut configs = Vec::new();
    for p in &o.configs {
        let value = read_config_file(p).map_err(anyhow::Error::msg)?;
        let abs = std::path::absolute(p).unwrap_or_else(|_| p.clone());
        configs.push((p.display().to_string(), value, abs.display().to_string()));
    }
    // Describe the replacement now with every config, as the supervisor will: a config or a
    // port that does not fit is one clear error here, not the same failure at every swap.
    let kind = o.operator.clone().or_else(|| {
        (g.nodes[&o.node].exe.is_none() && exe.is_none()).then(|| launch.operator.clone())
    });
    let running_exe = g.nodes[&o.node].exe.clone();
    let to_check: Vec<(String, serde_json::Value)> = if configs.is_empty() {
        vec![("the running config".to_owned(), launch.config.clone())]
    } else {
        configs
            .iter()
            .map(|(l, v, _)| (l.clone(), v.clone()))
            .collect()
    };
    let connected: Vec<&str> = launch.inputs.keys().map(String::as_str).collect();
    for (label, config) in &to_check {
        let described: Result<OperatorDescription, String> = match (&kind, &exe, &running_exe) {
            (Some(k), _, _) => match Builtins.describe(k, config) {
                Some(Ok(d)) => Ok(d),
                Some(Err(e)) => Err(config_error_text(&e)),
                None => Err(format!("unknown operator kind `{k}`")),
            },
            (None, Some(x), _) | (None, None, Some(x)) => {
                match dexflow_runtime::catalog::describe_external(x, config) {
                    Ok(Ok(d)) => Ok(d),
                    Ok(Err(e)) => Err(config_error_text(&e)),
                    Err(e) => Err(format!("{} cannot describe itself: {e}", x.display())),
                }
            }
            (None, None, None) => Err("no operator to describe".to_owned()),
        };
        let what = match (&kind, &exe, &running_exe) {
            (Some(k), _, _) => format!("`{k}`"),
            (None, Some(x), _) | (None, None, Some(x)) => x.display().to_string(),
            (None, None, None) => String::new(),
        };
        let d = described.map_err(|e| {
            anyhow::anyhow!(
                "the replacement {what} of `{}` with {label} is refused: {e}",
                o.node
            )
        })?;
        let mut problems =
            dexflow_runtime::swap::check_ports(&g.nodes[&o.node].description, &d, &connected);
        if d.state_version != g.nodes[&o.node].description.state_version && !o.cold {
            problems.push(format!(
                "state version: the running node has STATE_VERSION {}, the replacement {} (use --cold)",
                g.nodes[&o.node].description.state_version, d.state_version
            ));
        }
        if !problems.is_empty() {
            bail!(
                "the replacement {what} of `{}` with {label} does not fit the running node:\n  {}",
                o.node,
                problems.join("\n  ")
            );
        }
    }
    Ok((0..o.swaps)
        .map(|i| {
            let c = (!configs.is_empty()).then(|| &configs[i % configs.len()]);
            (
                c.map_or_else(|| "running config".to_owned(), |c| c.0.clone()),
                SwapRequest {
                    node: o.node.clone(),
                    exe: exe.as_ref().map(|p| p.display().to_string()),
                    operator: o.operator.clone(),
                    config: c.map(|c| c.1.clone()),
                    config_file: c.map(|c| c.2.clone()),
                    cold: o.cold,
                    ready_deadline_s: None,
                    origin: "bench".into(),
                },
            )
        })
        .collect())
}

/// Runs the benchmark, prints its table and writes the JSON report. Exits with 1 when a swap
/// failed or a watched stream lost or repeated a sequence number.
pub fn run(mut o: Options) -> Result<ExitCode> {
    if !o.graph.nodes.contains_key(&o.node) {
        bail!(
            "graph `{}` has no node `{}` (it has {})",
            o.graph.spec.graph,
            o.node,
            o.graph
                .nodes
                .keys()
                .map(|k| format!("`{k}`"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    // No recording, as `dexflow run --no-record`.
    o.graph.spec.record = None;
    let launches = plan(&o.graph);
    let launch = launches[&o.node].clone();
    let mut notes = Vec::new();
    let plans = stream_plans(&o.graph, &launches, &o.node, &mut notes);
    if launch.outputs.is_empty() {
        bail!(
            "node `{}` has no outputs: the benchmark times a swap by the new process's first sample",
            o.node
        );
    }
    if !plans.iter().any(|p| p.own) {
        bail!(
            "none of the outputs of `{}` has a type the benchmark can read",
            o.node
        );
    }
    let reqs = requests(&o, &launch)?;

    // A domain of its own: nothing else on the machine shares its services, and what it leaves
    // in /dev/shm is easy to find.
    let prefix = format!("dfswap{}_", std::process::id());
    // SAFETY: no other thread runs yet (the supervisor, the swap requests and the graph's
    // processes all start below and read the variable from here on).
    unsafe { std::env::set_var(PREFIX_ENV, &prefix) };
    let _cleanup = DomainCounterCleanup;
    let (_, started_utc) = utc_now();
    let period_s = launch.rate_hz.map_or(0.0, |r| 1.0 / r);
    let swap_timeout = Duration::from_secs_f64(
        launch.ready_timeout_s
            + 30.0
            + 1.5 * dexflow_runtime::swap::SWAP_MAX_DEFER_TICKS as f64 * period_s
            + 10.0,
    );
    println!(
        "dexflow bench swap: graph `{}`, node `{}` ({}{}), {} swaps at least {:.1} s apart, {}",
        o.graph.spec.graph,
        o.node,
        launch.operator,
        launch
            .rate_hz
            .map_or_else(|| ", input-triggered".to_owned(), |r| format!(", {r} Hz")),
        o.swaps,
        o.every.as_secs_f64(),
        if o.configs.is_empty() {
            "running config".to_owned()
        } else {
            format!(
                "configs {}",
                o.configs
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }
    );
    println!(
        "  iceoryx2 prefix {prefix} (DEXFLOW_IOX_PREFIX={prefix} dexflow top --graph {} watches it)",
        o.graph.spec.graph
    );
    println!(
        "  watching {}",
        plans
            .iter()
            .map(|p| p.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );

    let run_opts = RunOptions {
        host: None,
        duration: None,
        node_exe: o.node_exe.clone(),
        verbose: false,
        exclude: Default::default(),
        bench: false,
        watch: false,
        endpoints: None,
    };
    let g2 = o.graph.clone();
    let sup = std::thread::spawn(move || supervisor::run(&g2, &run_opts));
    let mut worker: Option<JoinHandle<Result<SwapReply, String>>> = None;
    let measured = measure(
        &o,
        &launches,
        &plans,
        &reqs,
        swap_timeout,
        &sup,
        &mut worker,
    );
    STOP.store(true, Ordering::SeqCst);
    let summary = sup
        .join()
        .map_err(|_| anyhow::anyhow!("the supervisor thread panicked"))?;
    // A request in flight ends once the supervisor has gone (it answers, or its service goes).
    if let Some(w) = worker.take() {
        let _ = w.join();
    }
    let (summary, m) = match (summary, measured) {
        (Ok(s), Ok(m)) => (s, m),
        (s, m) => {
            let error = m.err();
            s.context("the graph failed during the benchmark")?;
            return Err(error.unwrap_or_else(|| anyhow::anyhow!("the measurement failed")));
        }
    };
    let report = build_report(
        &o,
        &launch,
        &launches,
        m,
        &summary,
        started_utc,
        prefix,
        notes,
    );
    print_report(&report);
    if let Some(path) = &o.json {
        if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
        }
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!("report: {}", path.display());
    }
    let anomalies: u64 = report
        .streams
        .iter()
        .map(|s| s.seq.gaps + s.seq.repeats)
        .sum();
    if report.swaps_failed > 0 || anomalies > 0 {
        eprintln!(
            "error: {} of {} swaps failed, {anomalies} sequence irregularities on the watched streams (see above)",
            report.swaps_failed,
            report.swaps.len()
        );
        return Ok(ExitCode::from(1));
    }
    Ok(ExitCode::SUCCESS)
}

fn wait_running(
    graph: &str,
    expected: usize,
    timeout: Duration,
    supervisor: &JoinHandle<Result<RunSummary, RunError>>,
) -> Result<()> {
    let until = Instant::now() + timeout;
    loop {
        if supervisor.is_finished() {
            bail!("the graph stopped before all its nodes were running");
        }
        if STOP.load(Ordering::Relaxed) {
            bail!("interrupted before the graph was running");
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

fn poll(streams: &mut [Watched]) {
    for s in streams {
        loop {
            match s.port.receive_one() {
                Ok(true) => {}
                Ok(false) => break,
                Err(_) => {
                    s.receive_failures += 1;
                    break;
                }
            }
            let Some(raw) = s.port.held() else { break };
            // SAFETY: the port holds the sample until `release`.
            let h = unsafe { *raw.header };
            s.port.release();
            s.recs.push(Rec {
                seq: h.seq,
                publish_ns: h.publish_ns,
            });
        }
    }
}

/// The earliest sample published after `boundary_ns` on the swapped node's outputs, looking at
/// what arrived since index `from[i]` of stream `i`.
fn first_after(streams: &[Watched], from: &[usize], boundary_ns: u64) -> Option<u64> {
    streams
        .iter()
        .zip(from)
        .filter(|(s, _)| s.plan.own)
        .flat_map(|(s, &i)| s.recs[i.min(s.recs.len())..].iter())
        .map(|r| r.publish_ns)
        .filter(|&t| t > boundary_ns)
        .min()
}

enum Phase {
    /// Until the next request.
    Waiting { at: Instant },
    /// A request in flight (on the worker thread).
    Requesting,
    /// Committed: waiting for the new process's first sample and the window after it.
    Observing {
        boundary_ns: Option<u64>,
        committed: Instant,
        committed_ns: u64,
        first: Option<u64>,
    },
}

fn at_ns(t_ns: u64) -> Instant {
    Instant::now() + Duration::from_nanos(t_ns.saturating_sub(now_ns()))
}

fn measure(
    o: &Options,
    launches: &BTreeMap<String, NodeLaunch>,
    plans: &[StreamPlan],
    reqs: &[(String, SwapRequest)],
    swap_timeout: Duration,
    supervisor: &JoinHandle<Result<RunSummary, RunError>>,
    worker: &mut Option<JoinHandle<Result<SwapReply, String>>>,
) -> Result<Measured> {
    let graph = o.graph.spec.graph.clone();
    let ready_timeout = launches
        .values()
        .map(|l| l.ready_timeout_s)
        .fold(10.0, f64::max);
    wait_running(
        &graph,
        launches.len(),
        Duration::from_secs_f64(ready_timeout + 10.0),
        supervisor,
    )?;
    let config = iceoryx_config();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("iceoryx2 node: {e:?}"))?;
    let mut streams = Vec::new();
    for p in plans {
        let port = shm::port_kind(p.kind)
            .open_input_ipc(&node, &p.edge, p.edge.buffer)
            .map_err(|e| anyhow::anyhow!("stream `{}`: {e}", p.name))?;
        streams.push(Watched {
            plan: p.clone(),
            port,
            recs: Vec::new(),
            receive_failures: 0,
        });
    }
    let t_sub_ns = now_ns();
    let mut phase = Phase::Waiting {
        at: Instant::now() + o.warmup,
    };
    let mut done: Vec<SwapDone> = Vec::new();
    let mut busy_until_ns = t_sub_ns;
    let mut last_len_ns = 0u64;
    let mut scan_from: Vec<usize> = vec![0; streams.len()];
    let mut interrupted = false;
    eprintln!(
        "bench swap: graph running; first swap in {:.1} s",
        o.warmup.as_secs_f64()
    );
    loop {
        if STOP.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        if supervisor.is_finished() {
            bail!("the graph stopped during the benchmark");
        }
        poll(&mut streams);
        let next = match &mut phase {
            Phase::Waiting { at } => {
                if done.len() == reqs.len() {
                    break;
                }
                if Instant::now() < *at {
                    None
                } else {
                    let i = done.len();
                    let (label, req) = &reqs[i];
                    scan_from = streams.iter().map(|s| s.recs.len()).collect();
                    let sent_ns = now_ns();
                    let (g, r) = (graph.clone(), req.clone());
                    *worker = Some(std::thread::spawn(move || {
                        supervisor::request_swap(&g, &r, swap_timeout, |_| {})
                    }));
                    done.push(SwapDone {
                        index: i,
                        config: label.clone(),
                        sent_ns,
                        clean_since_ns: busy_until_ns,
                        outcome: Err("not answered".into()),
                        first_new_ns: None,
                        problem: None,
                        window_ns: None,
                    });
                    Some(Phase::Requesting)
                }
            }
            Phase::Requesting => {
                if worker.as_ref().is_some_and(JoinHandle::is_finished) {
                    let outcome = worker
                        .take()
                        .map(|w| {
                            w.join()
                                .unwrap_or_else(|_| Err("the swap request thread panicked".into()))
                        })
                        .unwrap_or_else(|| Err("no swap request".into()));
                    let now = now_ns();
                    let d = done.last_mut().expect("a swap was requested");
                    d.outcome = outcome;
                    match &d.outcome {
                        Ok(r) if r.ok => Some(Phase::Observing {
                            boundary_ns: (r.timings.boundary_ns != 0)
                                .then_some(r.timings.boundary_ns),
                            committed: Instant::now(),
                            committed_ns: if r.timings.committed_ns != 0 {
                                r.timings.committed_ns
                            } else {
                                now
                            },
                            first: None,
                        }),
                        failed => {
                            let why = match failed {
                                Ok(r) => r.message.clone(),
                                Err(e) => e.clone(),
                            };
                            eprintln!(
                                "bench swap: swap {}/{}: FAILED: {why}",
                                d.index + 1,
                                reqs.len()
                            );
                            busy_until_ns = now;
                            last_len_ns = now.saturating_sub(d.sent_ns);
                            let target =
                                next_request_ns(d.sent_ns, o.every, busy_until_ns, last_len_ns);
                            Some(Phase::Waiting { at: at_ns(target) })
                        }
                    }
                } else {
                    None
                }
            }
            Phase::Observing {
                boundary_ns,
                committed,
                committed_ns,
                first,
            } => {
                let (boundary_ns, committed_ns) = (*boundary_ns, *committed_ns);
                let d = done.last_mut().expect("a swap was requested");
                let end = match boundary_ns {
                    Some(b) => {
                        if first.is_none() {
                            *first = first_after(&streams, &scan_from, b);
                        }
                        first.map(|f| f + AFTER_FIRST_SAMPLE_NS)
                    }
                    // The supervisor saw the commit from the replacement's statistics and has
                    // no boundary stamp: the window ends a second after the commit.
                    None => Some(committed_ns + AFTER_FIRST_SAMPLE_NS),
                };
                let now = now_ns();
                let finished = match end {
                    Some(end) if now >= end + DELIVERY_MARGIN_NS => {
                        if let Some(b) = boundary_ns {
                            // Exactly, now that everything published up to the window's end
                            // has arrived.
                            d.first_new_ns = first_after(&streams, &scan_from, b);
                        }
                        let end = d.first_new_ns.map_or(end, |f| f + AFTER_FIRST_SAMPLE_NS);
                        d.window_ns = Some((d.sent_ns, end));
                        Some(end)
                    }
                    Some(_) => None,
                    None if committed.elapsed() > FIRST_SAMPLE_TIMEOUT => {
                        let pid = d.outcome.as_ref().map_or(0, |r| r.new_pid);
                        d.problem = Some(format!(
                            "no sample from the new process (pid {pid}) on {} within {FIRST_SAMPLE_TIMEOUT:?} of the commit",
                            streams
                                .iter()
                                .filter(|s| s.plan.own)
                                .map(|s| format!("`{}`", s.plan.name))
                                .collect::<Vec<_>>()
                                .join(", ")
                        ));
                        d.window_ns = Some((d.sent_ns, now));
                        Some(now)
                    }
                    None => None,
                };
                finished.map(|end| {
                    busy_until_ns = end;
                    last_len_ns = end.saturating_sub(d.sent_ns);
                    progress_line(d, reqs.len());
                    Phase::Waiting {
                        at: at_ns(next_request_ns(
                            d.sent_ns,
                            o.every,
                            busy_until_ns,
                            last_len_ns,
                        )),
                    }
                })
            }
        };
        if let Some(p) = next {
            phase = p;
        }
        std::thread::sleep(POLL);
    }
    poll(&mut streams);
    let streams = streams
        .into_iter()
        .map(|w| StreamData {
            plan: w.plan,
            recs: w.recs,
            receive_failures: w.receive_failures,
        })
        .collect();
    drop(node);
    Ok(Measured {
        streams,
        swaps: done,
        interrupted,
    })
}

fn progress_line(d: &SwapDone, total: usize) {
    let n = d.index + 1;
    match (&d.outcome, &d.problem) {
        (Ok(r), None) if r.ok => {
            let t = r.timings;
            eprintln!(
                "bench swap: swap {n}/{total}: ok, pid {} -> {}, {} from the request to the first new sample (process start to ready {})",
                r.old_pid,
                r.new_pid,
                fmt_ms(d.first_new_ns.and_then(|f| ms_between(d.sent_ns, f))),
                fmt_ms(ms_between(t.spawned_ns, t.ready_ns)),
            );
        }
        (_, Some(p)) => eprintln!("bench swap: swap {n}/{total}: FAILED: {p}"),
        (Ok(r), None) => eprintln!("bench swap: swap {n}/{total}: FAILED: {}", r.message),
        (Err(e), None) => eprintln!("bench swap: swap {n}/{total}: FAILED: {e}"),
    }
}

fn fmt_ms(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{v:.1} ms"))
}

#[allow(clippy::too_many_arguments)]
fn build_report(
    o: &Options,
    launch: &NodeLaunch,
    launches: &BTreeMap<String, NodeLaunch>,
    m: Measured,
    summary: &RunSummary,
    started_utc: String,
    prefix: String,
    mut notes: Vec<String>,
) -> Report {
    // Per stream: samples sorted by publish stamp, and the period used for `periods`.
    struct Sorted {
        recs: Vec<Rec>,
        stamps: Vec<u64>,
        period_ns: Option<u64>,
        period_from: &'static str,
    }
    let sorted: Vec<Sorted> = m
        .streams
        .iter()
        .map(|s| {
            let mut recs = s.recs.clone();
            recs.sort_by_key(|r| r.publish_ns);
            let stamps: Vec<u64> = recs.iter().map(|r| r.publish_ns).collect();
            let (period_ns, period_from) = match s.plan.rate_hz {
                Some(r) if r > 0.0 => (Some((1e9 / r) as u64), "rate"),
                _ => (median_interval(&stamps), "median interval"),
            };
            Sorted {
                recs,
                stamps,
                period_ns,
                period_from,
            }
        })
        .collect();

    let mut rows = Vec::new();
    for d in &m.swaps {
        let (timings, message, old_pid, new_pid) = match &d.outcome {
            Ok(r) => (r.timings, r.message.clone(), r.old_pid, r.new_pid),
            Err(e) => (SwapTimings::default(), e.clone(), 0, 0),
        };
        let message = match &d.problem {
            Some(p) => format!("{message}; but {p}"),
            None => message,
        };
        let t = timings;
        let ok = d.ok();
        let first = d.first_new_ns.unwrap_or(0);
        let phases = if d.outcome.is_ok() {
            Phases {
                to_supervisor_ms: ms_between(d.sent_ns, t.request_ns),
                describe_check_ms: ms_between(t.request_ns, t.checked_ns),
                spawn_ms: ms_between(t.checked_ns, t.spawned_ns),
                spawn_to_ready_ms: ms_between(t.spawned_ns, t.ready_ns),
                ready_to_boundary_ms: ms_between(t.ready_ns, t.boundary_ns),
                boundary_to_first_sample_ms: ms_between(t.boundary_ns, first),
                first_sample_after_tick_ms: ms_between(t.next_tick_ns, first),
            }
        } else {
            Phases::default()
        };
        let baseline = d.window_ns.map(|(a, b)| {
            let len = b.saturating_sub(a);
            let start = a.saturating_sub(len);
            (start.max(d.clean_since_ns), a, start < d.clean_since_ns)
        });
        let mut streams = Vec::new();
        for (s, so) in m.streams.iter().zip(&sorted) {
            let (mut last_old, mut first_new, mut first_new_ns) = (None, None, None);
            let mut handover = None;
            if s.plan.own && t.boundary_ns != 0 && d.window_ns.is_some() {
                let i = so.stamps.partition_point(|&x| x <= t.boundary_ns);
                let old = i.checked_sub(1).map(|j| so.recs[j]);
                last_old = old.map(|r| r.seq);
                if let Some(r) = so.recs.get(i) {
                    first_new = Some(r.seq);
                    first_new_ns = Some(r.publish_ns);
                    handover = old.map(|o| r.publish_ns - o.publish_ns);
                }
            }
            let largest = d.window_ns.and_then(|(a, b)| largest_gap(&so.stamps, a, b));
            let gap = largest.map(|g| g.0);
            let base = baseline
                .and_then(|(a, b, _)| largest_gap(&so.stamps, a, b))
                .map(|g| g.0);
            let per = |g: Option<u64>| {
                g.zip(so.period_ns.filter(|p| *p > 0))
                    .map(|(g, p)| g as f64 / p as f64)
            };
            streams.push(StreamAtSwap {
                stream: s.plan.name.clone(),
                last_old_seq: last_old,
                first_new_seq: first_new,
                first_new_ns,
                handover_gap_ms: handover.map(|g| g as f64 / 1e6),
                handover_periods: per(handover),
                gap_ms: gap.map(|g| g as f64 / 1e6),
                gap_periods: per(gap),
                gap_began_after_request_ms: largest.and_then(|(_, at)| ms_between(d.sent_ns, at)),
                baseline_gap_ms: base.map(|g| g as f64 / 1e6),
                baseline_periods: per(base),
                ratio: gap
                    .zip(base.filter(|b| *b > 0))
                    .map(|(g, b)| g as f64 / b as f64),
            });
        }
        rows.push(SwapRow {
            index: d.index,
            config: d.config.clone(),
            ok,
            message,
            old_pid,
            new_pid,
            sent_ns: d.sent_ns,
            timings,
            first_new_ns: d.first_new_ns,
            total_ms: d.first_new_ns.and_then(|f| ms_between(d.sent_ns, f)),
            phases,
            window_ns: d.window_ns,
            baseline_ns: baseline.map(|(a, b, _)| (a, b)),
            baseline_clipped: baseline.is_some_and(|b| b.2),
            streams,
        });
    }

    let ok_rows: Vec<&SwapRow> = rows.iter().filter(|r| r.ok).collect();
    let fig = |name: &str, f: &dyn Fn(&SwapRow) -> Option<f64>| Figure {
        name: name.to_owned(),
        unit: "ms",
        summary: summarize(ok_rows.iter().map(|r| f(r))),
    };
    let figures = vec![
        fig("request -> first new sample", &|r| r.total_ms),
        fig("request -> supervisor (client setup, delivery)", &|r| {
            r.phases.to_supervisor_ms
        }),
        fig("describe + check", &|r| r.phases.describe_check_ms),
        fig("checked -> process spawned", &|r| r.phases.spawn_ms),
        fig("spawned -> ready (start, model load)", &|r| {
            r.phases.spawn_to_ready_ms
        }),
        fig("ready -> boundary (old node's last step)", &|r| {
            r.phases.ready_to_boundary_ms
        }),
        fig("boundary -> first new sample", &|r| {
            r.phases.boundary_to_first_sample_ms
        }),
        fig("first new tick -> first new sample", &|r| {
            r.phases.first_sample_after_tick_ms
        }),
        fig("supervisor's request -> first new sample", &|r| {
            r.first_new_ns
                .and_then(|f| ms_between(r.timings.request_ns, f))
        }),
    ];
    let spacing_s = summarize(
        m.swaps
            .windows(2)
            .map(|w| Some(w[1].sent_ns.saturating_sub(w[0].sent_ns) as f64 / 1e9)),
    );
    if let Some(s) = &spacing_s
        && s.p50 > o.every.as_secs_f64() * 1.05
    {
        notes.push(format!(
            "swaps were {:.1} s apart (p50), more than --every {:.1} s: each waits until the window before it, as long as the previous swap's window, holds no swap",
            s.p50,
            o.every.as_secs_f64()
        ));
    }
    let clipped = rows.iter().filter(|r| r.ok && r.baseline_clipped).count();
    if clipped > 0 {
        notes.push(format!(
            "{clipped} of the windows without a swap were shorter than the swap's window (cut at the graph's start or the previous swap's end); a longer --warmup or --every gives full ones"
        ));
    }
    let no_boundary = rows
        .iter()
        .filter(|r| r.ok && r.timings.boundary_ns == 0)
        .count();
    if no_boundary > 0 {
        notes.push(format!(
            "{no_boundary} swaps committed without a boundary stamp (the supervisor saw the commit from the replacement's statistics): their first new sample, and so their duration, is unknown; their gap windows end 1 s after the commit"
        ));
    }

    let streams = m
        .streams
        .iter()
        .zip(&sorted)
        .enumerate()
        .map(|(si, (s, so))| {
            let (seq, events) = check_seqs(&so.recs);
            let seq_events = events
                .into_iter()
                .map(|e| {
                    let at = rows.iter().find(|r| {
                        r.window_ns
                            .is_some_and(|(a, b)| e.publish_ns >= a && e.publish_ns <= b)
                    });
                    (e, at.map(|r| r.index))
                })
                .collect();
            let per_swap = |f: fn(&StreamAtSwap) -> Option<f64>| {
                summarize(ok_rows.iter().map(|r| f(&r.streams[si])))
            };
            StreamReport {
                name: s.plan.name.clone(),
                node: s.plan.node.clone(),
                swapped_node_output: s.plan.own,
                rate_hz: s.plan.rate_hz,
                period_ms: so.period_ns.map(|p| p as f64 / 1e6),
                period_from: so.period_from,
                seq,
                seq_events,
                arrived_out_of_order: arrival_inversions(&s.recs),
                receive_failures: s.receive_failures,
                handover_gap_ms: per_swap(|x| x.handover_gap_ms),
                handover_periods: per_swap(|x| x.handover_periods),
                gap_ms: per_swap(|x| x.gap_ms),
                gap_began_after_request_ms: per_swap(|x| x.gap_began_after_request_ms),
                gap_periods: per_swap(|x| x.gap_periods),
                baseline_gap_ms: per_swap(|x| x.baseline_gap_ms),
                baseline_periods: per_swap(|x| x.baseline_periods),
                ratio: per_swap(|x| x.ratio),
            }
        })
        .collect();

    // The consumers' own counts, from their last statistics (the last process of each node).
    let watched: BTreeSet<&str> = m.streams.iter().map(|s| s.plan.name.as_str()).collect();
    let mut consumers = Vec::new();
    for (id, l) in launches {
        let Some(st) = summary.stats.get(id) else {
            continue;
        };
        for (port, input) in &l.inputs {
            if !watched.contains(input.from.as_str()) {
                continue;
            }
            let n = (st.input_count as usize).min(st.inputs.len());
            if let Some(i) = st.inputs[..n].iter().find(|i| i.name.as_str() == port) {
                consumers.push(ConsumerInput {
                    node: id.clone(),
                    input: port.clone(),
                    from: input.from.clone(),
                    received: i.received,
                    dropped: i.dropped,
                    superseded: i.superseded,
                    deadline_misses: i.misses,
                });
            }
        }
    }
    if launch.rate_hz.is_none() {
        notes.push(format!(
            "`{}` is input-triggered: `boundary -> first new sample` includes the wait for its next trigger (its outputs' median interval is in the gap table)",
            o.node
        ));
    }
    if m.interrupted {
        notes.push("interrupted: the figures are of the swaps done so far".to_owned());
    }
    let swaps_ok = ok_rows.len();
    Report {
        format: FORMAT,
        graph: o.graph.spec.graph.clone(),
        graph_file: o.graph_file.display().to_string(),
        node: o.node.clone(),
        operator: launch.operator.clone(),
        rate_hz: launch.rate_hz,
        started_utc,
        settings: Settings {
            swaps: o.swaps,
            every_s: o.every.as_secs_f64(),
            warmup_s: o.warmup.as_secs_f64(),
            configs: o.configs.iter().map(|p| p.display().to_string()).collect(),
            operator: o.operator.clone(),
            exe: o.exe.as_ref().map(|p| p.display().to_string()),
            cold: o.cold,
            window_after_first_sample_s: AFTER_FIRST_SAMPLE_NS as f64 / 1e9,
            iceoryx_prefix: prefix,
        },
        swaps_ok,
        swaps_failed: rows.len() - swaps_ok,
        spacing_s,
        figures,
        streams,
        swaps: rows,
        consumers,
        restarts: summary
            .restarts
            .iter()
            .filter(|(_, n)| **n > 0)
            .map(|(k, n)| (k.clone(), *n))
            .collect(),
        interrupted: m.interrupted,
        notes,
    }
}

fn cell(v: Option<f64>, decimals: usize) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{v:.decimals$}"))
}

fn print_row(label: &str, s: Option<&Summary>, decimals: usize) {
    println!(
        "  {label:<46} {:>9} {:>9} {:>9} {:>4}",
        cell(s.map(|s| s.p50), decimals),
        cell(s.map(|s| s.p90), decimals),
        cell(s.map(|s| s.max), decimals),
        s.map_or(0, |s| s.n)
    );
}

fn print_report(r: &Report) {
    println!();
    println!(
        "swaps: {} ok, {} failed{}",
        r.swaps_ok,
        r.swaps_failed,
        r.spacing_s
            .map(|s| format!(", {:.1} s apart (p50)", s.p50))
            .unwrap_or_default()
    );
    println!();
    println!(
        "  {:<46} {:>9} {:>9} {:>9} {:>4}",
        "per swap, ms (ok swaps)", "p50", "p90", "max", "n"
    );
    let last = r.figures.len().saturating_sub(1);
    for (i, f) in r.figures.iter().enumerate() {
        let label = if i == 0 || i == last {
            f.name.clone()
        } else {
            format!("  {}", f.name)
        };
        print_row(&label, f.summary.as_ref(), 2);
    }
    println!();
    println!(
        "largest gap between consecutive samples: from the request to the first new sample + {:.0} s, against as long a window just before with no swap",
        r.settings.window_after_first_sample_s
    );
    println!(
        "  {:<46} {:>9} {:>9} {:>9} {:>4}",
        "stream (* = output of the swapped node)", "p50", "p90", "max", "n"
    );
    for s in &r.streams {
        println!(
            "  {}{}  ({}, period {} from the {})",
            s.name,
            if s.swapped_node_output { " *" } else { "" },
            s.rate_hz
                .map_or_else(|| "input-triggered".to_owned(), |h| format!("{h} Hz")),
            fmt_ms(s.period_ms),
            s.period_from
        );
        if s.swapped_node_output {
            print_row(
                "    old's last -> new's first sample, ms",
                s.handover_gap_ms.as_ref(),
                2,
            );
            print_row(
                "    old's last -> new's first sample, periods",
                s.handover_periods.as_ref(),
                2,
            );
        }
        print_row("    with swap, ms", s.gap_ms.as_ref(), 2);
        print_row(
            "      began, ms after the request",
            s.gap_began_after_request_ms.as_ref(),
            1,
        );
        print_row("    without swap, ms", s.baseline_gap_ms.as_ref(), 2);
        print_row("    with swap, periods", s.gap_periods.as_ref(), 2);
        print_row("    without swap, periods", s.baseline_periods.as_ref(), 2);
        print_row("    ratio with / without", s.ratio.as_ref(), 2);
    }
    println!();
    println!("sequence numbers over the whole run (expected: no gaps, no repeats):");
    for s in &r.streams {
        let bad = s.seq.gaps + s.seq.repeats > 0;
        println!(
            "  {}{:<28} {:>7} samples  {} gaps ({} lost)  {} repeats  {} arrived out of order{}",
            if bad { "!! " } else { "" },
            s.name,
            s.seq.samples,
            s.seq.gaps,
            s.seq.lost,
            s.seq.repeats,
            s.arrived_out_of_order,
            if s.receive_failures > 0 {
                format!("  {} receive failures", s.receive_failures)
            } else {
                String::new()
            }
        );
        for (e, swap) in &s.seq_events {
            println!(
                "      seq {} after {}{}",
                e.seq,
                e.prev_seq,
                swap.map_or_else(
                    || " (outside every swap's window)".to_owned(),
                    |i| format!(" (in swap {}'s window)", i + 1)
                )
            );
        }
    }
    if r.streams.iter().any(|s| s.seq.gaps + s.seq.repeats > 0) {
        println!(
            "  !! SEQUENCE IRREGULARITIES: samples lost or repeated (the consumers' own counts below tell the benchmark's misses from the graph's)"
        );
    }
    if !r.consumers.is_empty() {
        println!("consumers' own counts (their last process):");
        for c in &r.consumers {
            println!(
                "  {}/{} <- {}: {} received, {} dropped, {} superseded, {} deadline misses",
                c.node, c.input, c.from, c.received, c.dropped, c.superseded, c.deadline_misses
            );
        }
    }
    if !r.restarts.is_empty() {
        println!(
            "!! restarts during the run: {}",
            r.restarts
                .iter()
                .map(|(k, n)| format!("`{k}` {n}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let failed: Vec<&SwapRow> = r.swaps.iter().filter(|s| !s.ok).collect();
    if failed.is_empty() {
        println!("swaps failed: 0");
    } else {
        println!("!! swaps failed: {} of {}", failed.len(), r.swaps.len());
        for s in failed {
            println!("  swap {} ({}): {}", s.index + 1, s.config, s.message);
        }
    }
    for n in &r.notes {
        println!("note: {n}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recs(seqs: &[u64]) -> Vec<Rec> {
        seqs.iter()
            .enumerate()
            .map(|(i, &seq)| Rec {
                seq,
                publish_ns: 10 * i as u64,
            })
            .collect()
    }

    #[test]
    fn the_largest_gap_counts_intervals_across_the_windows_edges_whole() {
        let t = [0, 10, 20, 50, 60, 70, 100];
        // Inside: 20..50 is the largest.
        assert_eq!(largest_gap(&t, 15, 65), Some((30, 20)));
        // A window inside one interval sees that interval whole.
        assert_eq!(largest_gap(&t, 30, 40), Some((30, 20)));
        // The interval 70..100 straddles the end of [55, 75].
        assert_eq!(largest_gap(&t, 55, 75), Some((30, 70)));
        // Touching an interval's end counts; one before the window does not. Of equal
        // intervals, the first is named.
        assert_eq!(largest_gap(&t, 60, 60), Some((10, 50)));
        assert_eq!(largest_gap(&t, 0, 10), Some((10, 0)));
        assert_eq!(largest_gap(&t, 101, 200), None);
        assert_eq!(largest_gap(&[5], 0, 10), None);
        assert_eq!(largest_gap(&t, 50, 40), None);
    }

    #[test]
    fn sequence_gaps_and_repeats_are_counted_where_they_happen() {
        let (c, e) = check_seqs(&recs(&[4, 5, 6, 7]));
        assert_eq!(
            c,
            SeqCheck {
                samples: 4,
                ..Default::default()
            }
        );
        assert!(e.is_empty());
        // 7 -> 10 loses 8 and 9; 10 again and 9 are repeats.
        let (c, e) = check_seqs(&recs(&[6, 7, 10, 10, 9, 10, 11]));
        assert_eq!(
            c,
            SeqCheck {
                samples: 7,
                gaps: 1,
                lost: 2,
                repeats: 2
            }
        );
        assert_eq!(
            e.iter().map(|e| (e.prev_seq, e.seq)).collect::<Vec<_>>(),
            [(7, 10), (10, 10), (10, 9)]
        );
        // Each is placed at the sample after it; 9 -> 10 -> 11 after the repeats is fine.
        assert_eq!(e[0].publish_ns, 20);
    }

    #[test]
    fn arrivals_behind_a_later_sample_are_counted() {
        let r = |p: u64| Rec {
            seq: 0,
            publish_ns: p,
        };
        assert_eq!(arrival_inversions(&[r(1), r(2), r(3)]), 0);
        assert_eq!(arrival_inversions(&[r(1), r(5), r(3), r(4), r(6)]), 2);
    }

    #[test]
    fn percentiles_are_nearest_rank_over_known_values() {
        assert_eq!(summarize([None, None]), None);
        let s = summarize([Some(3.0), None, Some(1.0), Some(2.0), Some(4.0)]).unwrap();
        assert_eq!((s.n, s.p50, s.p90, s.max), (4, 2.0, 4.0, 4.0));
        let s = summarize((1..=10).map(|v| Some(v as f64))).unwrap();
        assert_eq!((s.p50, s.p90, s.max), (5.0, 9.0, 10.0));
        let s = summarize([Some(7.0), Some(f64::NAN)]).unwrap();
        assert_eq!((s.n, s.p50, s.p90, s.max), (1, 7.0, 7.0, 7.0));
        assert_eq!(median_interval(&[0, 10, 30, 31]), Some(10));
        assert_eq!(median_interval(&[3]), None);
    }

    #[test]
    fn the_next_swap_leaves_a_clean_window_before_it() {
        let s = 1_000_000_000u64;
        // A 1.2 s window ending 1.2 s after the request: the next request waits 1.8 s more.
        assert_eq!(
            next_request_ns(
                10 * s,
                Duration::from_secs(1),
                10 * s + 12 * s / 10,
                12 * s / 10
            ),
            13 * s
        );
        // A long --every wins.
        assert_eq!(
            next_request_ns(10 * s, Duration::from_secs(5), 10 * s + s, s),
            15 * s
        );
        assert_eq!(ms_between(0, 5), None);
        assert_eq!(ms_between(2_000_000, 1_000_000), Some(-1.0));
    }
}
