//! The host: owns a node's iceoryx2 ports, timer and deadlines, and calls its operator.
//!
//! `Host<S, O>` is generic over the iceoryx2 service type: `ipc::Service` for a node in its own
//! process, `local::Service` for in-process tests and deterministic simulation. The same operator
//! code runs both ways.

use core::cell::{Cell, RefCell};
use core::sync::atomic::{AtomicBool, Ordering};
use core::time::Duration;
use std::collections::BTreeMap;

use dexflow_schemas::{FrameName, Header};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;

use crate::clock::{self, Periodic, SleepResult, now_ns};
use crate::graph::MissPolicy;
use crate::histogram::Histogram;
use crate::launch::NodeLaunch;
use crate::operator::{
    Ctx, InitError, InputMode, InputSlot, Operator, OutputSlot, PortDecl, Step, StepError,
};
use crate::port::{EdgeParams, PortError, Transport, event_service};
use crate::stats::{
    HISTOGRAM_PERIOD_NS, InputStats, LatencyFigures, MAX_HISTOGRAM_INPUTS, MAX_REPORTED_INPUTS,
    MAX_REPORTED_REJECTS, NodeHistograms, NodeStats, RejectStats, node_state,
};

/// Environment variable that injects slow steps into named nodes of a benchmark run
/// (`dexflow bench GRAPH`; ignored, with a warning, by any other run), for the real-time tests:
/// `NODE:slow=MS,at=STEP,every=N,times=K`, several separated by `;`. After its operator's step
/// number `at` (default 0), then every `every` steps (default: only once), `times` times in all
/// (default 1), node `NODE` sleeps `MS` milliseconds (at most 60000) before the step counts as
/// done: the step overruns as a slow operator's would, though its outputs were already sent. A
/// node with an injection says so on stderr at start.
pub const FAULTS_ENV: &str = "DEXFLOW_FAULTS";

/// Slow steps injected into one node ([`FAULTS_ENV`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlowSteps {
    /// Length of the added sleep.
    pub sleep: Duration,
    /// First slow step.
    pub at: u64,
    /// Steps between slow steps (0: only one).
    pub every: u64,
    /// Slow steps in all.
    pub times: u64,
}

impl SlowSteps {
    /// The injection [`FAULTS_ENV`]'s value `spec` asks of node `node`, if any.
    ///
    /// # Example
    /// ```
    /// use dexflow_runtime::host::SlowSteps;
    /// let s = SlowSteps::parse("robot:slow=5,at=3;control:slow=120,at=60,every=20,times=3", "control")
    ///     .unwrap()
    ///     .unwrap();
    /// assert_eq!((s.at, s.every, s.times), (60, 20, 3));
    /// assert!(s.is_slow(80) && !s.is_slow(81) && !s.is_slow(120));
    /// assert_eq!(SlowSteps::parse("robot:slow=5", "control"), Ok(None));
    /// ```
    pub fn parse(spec: &str, node: &str) -> Result<Option<SlowSteps>, String> {
        for entry in spec.split(';').map(str::trim).filter(|e| !e.is_empty()) {
            let Some((name, args)) = entry.split_once(':') else {
                return Err(format!(
                    "{FAULTS_ENV} entry `{entry}`: expected NODE:slow=MS[,at=STEP][,every=N][,times=K]"
                ));
            };
            if name.trim() != node {
                continue;
            }
            let mut s = SlowSteps {
                sleep: Duration::ZERO,
                at: 0,
                every: 0,
                times: 1,
            };
            let mut slow = false;
            for kv in args.split(',').map(str::trim) {
                let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
                let count = |v: &str| -> Result<u64, String> {
                    v.parse::<u64>().map_err(|_| {
                        format!("{FAULTS_ENV} entry `{entry}`: `{k}` must be a whole number >= 0, not `{v}`")
                    })
                };
                match k {
                    "slow" => {
                        let ms = v
                            .trim_end_matches("ms")
                            .parse::<f64>()
                            .ok()
                            .filter(|x| (0.0..=60_000.0).contains(x))
                            .ok_or_else(|| {
                                format!("{FAULTS_ENV} entry `{entry}`: `slow` must be 0 to 60000 ms, not `{v}`")
                            })?;
                        s.sleep = Duration::from_secs_f64(ms / 1e3);
                        slow = true;
                    }
                    "at" => s.at = count(v)?,
                    "every" => s.every = count(v)?,
                    "times" => s.times = count(v)?,
                    _ => {
                        return Err(format!(
                            "{FAULTS_ENV} entry `{entry}`: unknown key `{k}` (slow, at, every, times)"
                        ));
                    }
                }
            }
            if !slow {
                return Err(format!(
                    "{FAULTS_ENV} entry `{entry}`: `slow=MS` is missing"
                ));
            }
            return Ok(Some(s));
        }
        Ok(None)
    }

    /// Whether step number `step` (counted from 0) is a slow one.
    pub fn is_slow(&self, step: u64) -> bool {
        if step < self.at {
            return false;
        }
        let since = step - self.at;
        if self.every == 0 {
            return since == 0 && self.times > 0;
        }
        since.is_multiple_of(self.every) && since / self.every < self.times
    }
}

/// How often statistics are published and housekeeping runs.
pub const HOUSEKEEPING_NS: u64 = 200_000_000;

/// How often an idle input-triggered node with a swap order looks for a boundary.
const SWAP_POLL_NS: u64 = 10_000_000;

/// Why a host could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum HostError {
    /// The operator refused its config or failed to start.
    #[error("node `{node}`: {source}")]
    Init {
        /// Node id.
        node: String,
        /// Why.
        source: InitError,
    },
    /// A port could not be opened (type mismatch included).
    #[error("node `{node}`, port `{port}`: {source}")]
    Port {
        /// Node id.
        node: String,
        /// Port name.
        port: String,
        /// Why.
        source: PortError,
    },
    /// The graph and the operator disagree on ports.
    #[error("node `{node}`: {message}")]
    Wiring {
        /// Node id.
        node: String,
        /// What is wrong.
        message: String,
    },
    /// iceoryx2 failed outside a port.
    #[error("node `{node}`: iceoryx2: {message}")]
    Transport {
        /// Node id.
        node: String,
        /// iceoryx2's error.
        message: String,
    },
    /// The `stop` miss policy fired.
    #[error("node `{node}` stopped by its miss policy: {what}")]
    MissStop {
        /// Node id.
        node: String,
        /// What was missed.
        what: String,
    },
    /// A step returned an error and the node does not continue on errors.
    #[error("node `{node}`: step failed: {source}")]
    Step {
        /// Node id.
        node: String,
        /// The error.
        source: StepError,
    },
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// Stop was requested (signal or control).
    Stopped,
    /// The operator said it was done.
    Done,
    /// A hot-swap replacement took over; this process has stopped sending.
    SwappedOut,
}

/// How a standby's wait ended ([`Host::stand_by`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StandbyEnd {
    /// The old node stopped: this process is the node now; call [`Host::run`].
    Go,
    /// The swap was called off; the old node keeps running.
    Aborted(String),
    /// Stop was requested.
    Stopped,
}

/// Why a handover at one boundary did not happen.
enum Handover {
    /// The standby did not answer before the next tick: try a later boundary.
    Late(String),
    /// The swap cannot go on.
    Failed(String),
}

/// A hot-swap order the running node is carrying out.
#[derive(Debug, Clone, Copy)]
struct SwapOrder {
    swap_id: u64,
    standby_pid: u32,
    cold: bool,
    /// Boundaries passed over for lack of slack, or tried without an answer in time.
    deferred: u64,
    /// Handover attempts so far.
    attempts: u32,
}

struct InputInfo {
    name: String,
    deadline_ns: Option<u64>,
    trigger: bool,
    required: bool,
    stats: InputStats,
    edge: Option<EdgeParams>,
}

/// An input's `(dropped, superseded)` samples. A latest-value input wants only the newest
/// sample: what its small buffer overwrote was superseded, not lost. For a queued input every
/// sequence gap is a real drop.
fn losses(info: &InputInfo, slot: &InputSlot) -> (u64, u64) {
    if slot.mode == InputMode::Queued {
        (slot.dropped.get(), info.stats.superseded)
    } else {
        (0, info.stats.superseded + slot.dropped.get())
    }
}

/// A node: an operator with its ports on service type `S`.
pub struct Host<S: Transport, O: Operator> {
    node: Node<S>,
    launch: NodeLaunch,
    operator: O,
    inputs: Vec<InputSlot>,
    info: Vec<InputInfo>,
    outputs: Vec<OutputSlot>,
    stats_publisher: Publisher<S, NodeStats, ()>,
    step_ns: Histogram,
    jitter_ns: Histogram,
    stats: NodeStats,
    steps: u64,
    started_ns: u64,
    last_step_ns: u64,
    next_housekeeping_ns: u64,
    /// The operator's port declaration (its handles carry this id).
    decl_id: u32,
    /// Reject reasons declared by the operator, and their counters.
    reject_names: Vec<String>,
    rejects: Vec<Cell<u64>>,
    /// Node-deadline misses counted for an input-triggered node since its last step.
    idle_misses: u64,
    rt_applied: u32,
    /// Full histograms for a benchmark, when the launch asks for them.
    hist_publisher: Option<Publisher<S, NodeHistograms, ()>>,
    next_hist_ns: u64,
    /// Slow steps injected by [`FAULTS_ENV`].
    faults: Option<SlowSteps>,
    /// Output names, in the order of `outputs`.
    output_names: Vec<String>,
    /// The schedule phase a hot swap handed over, used by the next periodic run.
    resume: Option<crate::clock::SchedulePhase>,
    /// The node's hot-swap channel (listened to from the start).
    swap: crate::swap::SwapChannel<S>,
    /// The swap being carried out.
    swap_order: Option<SwapOrder>,
    /// The last swap this node finished (aborted): later copies of its order are ignored.
    swap_done: u64,
}

impl<S: Transport, O: Operator> core::fmt::Debug for Host<S, O> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Host")
            .field("node", &self.launch.node)
            .field("kind", &O::KIND)
            .finish()
    }
}

/// Parses a node's config as the operator's config type, naming the failing path.
pub fn parse_config<O: Operator>(config: &serde_json::Value) -> Result<O::Config, InitError> {
    let value = if config.is_null() {
        serde_json::Value::Object(Default::default())
    } else {
        config.clone()
    };
    serde_path_to_error::deserialize::<_, O::Config>(value).map_err(|e| {
        let path = e
            .path()
            .iter()
            .filter_map(|seg| match seg {
                serde_path_to_error::Segment::Map { key } => {
                    Some(crate::catalog::PathSegment::Key(key.clone()))
                }
                serde_path_to_error::Segment::Seq { index } => {
                    Some(crate::catalog::PathSegment::Index(*index))
                }
                _ => None,
            })
            .collect();
        InitError::Config {
            path,
            message: e.into_inner().to_string(),
        }
    })
}

/// Creates the operator for its description only (what `dexflow check` does).
pub fn describe<O: Operator>(
    config: &serde_json::Value,
) -> Result<crate::catalog::OperatorDescription, crate::catalog::ConfigError> {
    let cfg = parse_config::<O>(config).map_err(InitError::into_config_error)?;
    let mut decl = PortDecl::new();
    O::new(cfg, &mut decl).map_err(InitError::into_config_error)?;
    let (inputs, outputs) = decl.infos();
    Ok(crate::catalog::OperatorDescription {
        inputs,
        outputs,
        state_version: O::STATE_VERSION,
    })
}

impl<S: Transport, O: Operator> Host<S, O>
where
    Listener<S>: SynchronousMultiplexing,
{
    /// Creates the node, the operator and its ports, and starts the operator.
    pub fn launch(
        launch: NodeLaunch,
        config: &iceoryx2::config::Config,
    ) -> Result<Self, HostError> {
        let name = launch.node.clone();
        let transport = |e: &dyn core::fmt::Debug| HostError::Transport {
            node: name.clone(),
            message: format!("{e:?}"),
        };
        let node_name = NodeName::new(&format!("{}/{}", launch.graph, launch.node))
            .map_err(|e| transport(&e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<S>()
            .map_err(|e| transport(&e))?;

        let cfg = parse_config::<O>(&launch.config).map_err(|source| HostError::Init {
            node: name.clone(),
            source,
        })?;
        let mut decl = PortDecl::new();
        let mut operator = O::new(cfg, &mut decl).map_err(|source| HostError::Init {
            node: name.clone(),
            source,
        })?;

        for port in launch.inputs.keys() {
            if !decl.inputs.iter().any(|d| &d.name == port) {
                return Err(HostError::Wiring {
                    node: name,
                    message: format!(
                        "the graph connects input `{port}`, which `{}` does not declare",
                        O::KIND
                    ),
                });
            }
        }
        let mut inputs = Vec::new();
        let mut info = Vec::new();
        for d in &decl.inputs {
            let l = launch.inputs.get(&d.name);
            if l.is_none() && d.required {
                return Err(HostError::Wiring {
                    node: name,
                    message: format!("required input `{}` is not connected", d.name),
                });
            }
            let port = match l {
                Some(l) => {
                    let p = S::open_input(d.kind.as_ref(), &node, &l.edge, l.queue).map_err(
                        |source| HostError::Port {
                            node: name.clone(),
                            port: d.name.clone(),
                            source,
                        },
                    )?;
                    Some(RefCell::new(p))
                }
                None => None,
            };
            inputs.push(InputSlot {
                port,
                mode: d.mode,
                last_rx_ns: Cell::new(0),
                fresh: Cell::new(false),
                stale: Cell::new(false),
                received: Cell::new(0),
                latency: RefCell::new(Histogram::new()),
                last_seq: Cell::new(None),
                dropped: Cell::new(0),
                last_publish_ns: Cell::new(0),
                skip_through_ns: Cell::new(0),
            });
            info.push(InputInfo {
                name: d.name.clone(),
                deadline_ns: l.and_then(|l| l.deadline_ns),
                trigger: l.is_some_and(|l| l.trigger),
                required: d.required,
                stats: InputStats {
                    name: FrameName::new(&d.name),
                    ..Default::default()
                },
                edge: l.map(|l| l.edge.clone()),
            });
        }
        let mut outputs = Vec::new();
        let output_names: Vec<String> = decl.outputs.iter().map(|d| d.name.clone()).collect();
        for d in &decl.outputs {
            let edge = launch
                .outputs
                .get(&d.name)
                .ok_or_else(|| HostError::Wiring {
                    node: name.clone(),
                    message: format!("output `{}` has no service in the launch plan", d.name),
                })?;
            let p =
                S::open_output(d.kind.as_ref(), &node, edge).map_err(|source| HostError::Port {
                    node: name.clone(),
                    port: d.name.clone(),
                    source,
                })?;
            outputs.push(OutputSlot {
                port: RefCell::new(p),
                seq: Cell::new(0),
                failures: Cell::new(0),
            });
        }

        let stats_publisher = crate::stats::open_stats_service(&node, &launch.graph, &launch.node)
            .map_err(|e| transport(&e))?
            .publisher_builder()
            .create()
            .map_err(|e| transport(&e))?;

        let hist_publisher = if launch.bench {
            Some(
                crate::stats::open_histograms_service(&node, &launch.graph, &launch.node)
                    .map_err(|e| transport(&e))?
                    .publisher_builder()
                    .create()
                    .map_err(|e| transport(&e))?,
            )
        } else {
            None
        };
        let faults = match std::env::var(FAULTS_ENV) {
            Ok(spec) if launch.bench => {
                SlowSteps::parse(&spec, &launch.node).map_err(|message| HostError::Wiring {
                    node: name.clone(),
                    message,
                })?
            }
            Ok(_) => {
                eprintln!(
                    "node `{name}`: {FAULTS_ENV} is set but ignored: faults are injected only in `dexflow bench` runs"
                );
                None
            }
            Err(_) => None,
        };
        if let Some(f) = &faults {
            eprintln!(
                "node `{name}`: {FAULTS_ENV}: steps from {} every {} ({} in all) sleep {:?} more",
                f.at, f.every, f.times, f.sleep
            );
        }

        let standby = launch.swap.is_some();
        // A standby sends small messages now, but a whole state once it is swapped in turn.
        let swap = crate::swap::SwapChannel::open(
            &node,
            &launch.graph,
            &launch.node,
            crate::swap::MAX_SWAP_MESSAGE_BYTES,
        )
        .map_err(|e| transport(&e))?;

        operator.start().map_err(|source| HostError::Init {
            node: name.clone(),
            source,
        })?;
        let mut stats: NodeStats = dexflow_schemas::zeroed();
        stats.node = FrameName::new(&launch.node);
        stats.pid = std::process::id();
        stats.state = if standby {
            node_state::STANDBY
        } else {
            node_state::RUNNING
        };
        stats.rt_applied = 2;
        let now = now_ns();
        Ok(Self {
            node,
            launch,
            operator,
            inputs,
            info,
            outputs,
            stats_publisher,
            step_ns: Histogram::new(),
            jitter_ns: Histogram::new(),
            stats,
            steps: 0,
            started_ns: now,
            last_step_ns: now,
            next_housekeeping_ns: now,
            decl_id: decl.id,
            reject_names: decl.rejects.clone(),
            rejects: decl.rejects.iter().map(|_| Cell::new(0)).collect(),
            idle_misses: 0,
            rt_applied: 2,
            hist_publisher,
            next_hist_ns: now,
            faults,
            output_names,
            resume: None,
            swap,
            swap_order: None,
            swap_done: 0,
        })
    }

    /// The operator (for tests and hot swap).
    pub fn operator(&self) -> &O {
        &self.operator
    }

    /// The node's launch description.
    pub fn launch_spec(&self) -> &NodeLaunch {
        &self.launch
    }

    /// Records whether the node's real-time settings were applied (shown in `dexflow top`).
    pub fn set_rt_applied(&mut self, all: bool) {
        self.rt_applied = u32::from(all);
    }

    /// Takes pending samples of latest-value inputs and updates freshness and deadlines.
    /// Returns whether a triggering input received something.
    fn receive(&mut self, now: u64) -> bool {
        let mut triggered = false;
        for (slot, info) in self.inputs.iter().zip(self.info.iter_mut()) {
            slot.fresh.set(false);
            let Some(cell) = slot.port.as_ref() else {
                continue;
            };
            if slot.mode == InputMode::Latest {
                let mut port = cell.borrow_mut();
                let mut got = 0u64;
                loop {
                    match port.receive_one() {
                        Ok(true) => {
                            if let Some(raw) = port.held() {
                                // SAFETY: `held` points into the sample the port holds.
                                let header = unsafe { &*raw.header };
                                // Held (the latest value), but not new to this node.
                                if slot.consumed_before(header) {
                                    continue;
                                }
                                slot.note_received(header, now);
                            }
                            got += 1;
                        }
                        Ok(false) => break,
                        Err(_) => {
                            self.stats.receive_failures += 1;
                            break;
                        }
                    }
                }
                if got > 0 {
                    slot.fresh.set(true);
                    slot.last_rx_ns.set(now);
                    info.stats.superseded += got - 1;
                    triggered |= info.trigger;
                }
            } else if cell.borrow().has_samples() {
                triggered |= info.trigger;
            }
            if let Some(d) = info.deadline_ns {
                let since = if slot.last_rx_ns.get() == 0 {
                    self.started_ns
                } else {
                    slot.last_rx_ns.get()
                };
                let stale = now.saturating_sub(since) > d;
                if stale && !slot.stale.get() {
                    info.stats.misses += 1;
                }
                slot.stale.set(stale);
            }
        }
        triggered
    }

    /// One step at `now`: receive, apply input deadlines and the miss policy, step the operator.
    pub fn step_at(&mut self, now: u64) -> Result<Step, HostError> {
        self.step_scheduled(now, now)
    }

    /// One step of a periodic node: the operator sees the scheduled tick time `tick` (the time
    /// its outputs are true for), while receiving, latency and deadlines use the clock `now`.
    pub fn step_scheduled(&mut self, tick: u64, now: u64) -> Result<Step, HostError> {
        self.receive(now);
        if let Some(i) = self
            .info
            .iter()
            .zip(&self.inputs)
            .position(|(i, s)| i.required && s.stale.get())
        {
            match self.launch.on_miss {
                MissPolicy::Warn => {}
                MissPolicy::Hold => {
                    self.stats.held += 1;
                    return Ok(Step::Continue);
                }
                MissPolicy::Stop => {
                    return Err(HostError::MissStop {
                        node: self.launch.node.clone(),
                        what: format!(
                            "input `{}` had no data within its deadline",
                            self.info[i].name
                        ),
                    });
                }
            }
        }
        let t0 = now_ns();
        let mut ctx = Ctx {
            now_ns: tick,
            tick: self.steps,
            inputs: &self.inputs,
            outputs: &self.outputs,
            origin_ns: Cell::new(u64::MAX),
            rejects: &self.rejects,
            period_ns: self.launch.rate_hz.map(|r| (1e9 / r) as u64),
            decl: self.decl_id,
        };
        let r = self.operator.step(&mut ctx);
        if let Some(f) = &self.faults
            && f.is_slow(self.steps)
        {
            std::thread::sleep(f.sleep);
        }
        let took = now_ns().saturating_sub(t0);
        self.step_ns.record(took);
        self.steps += 1;
        self.last_step_ns = now;
        self.idle_misses = 0;
        if self.launch.rate_hz.is_some() && self.launch.deadline_ns.is_some_and(|d| took > d) {
            self.stats.misses += 1;
            if self.launch.on_miss == MissPolicy::Stop {
                return Err(HostError::MissStop {
                    node: self.launch.node.clone(),
                    what: format!("a step took {took} ns"),
                });
            }
        }
        match r {
            Ok(s) => Ok(s),
            Err(e) => {
                self.stats.step_errors += 1;
                if self.launch.on_miss == MissPolicy::Stop {
                    Err(HostError::Step {
                        node: self.launch.node.clone(),
                        source: e,
                    })
                } else {
                    Ok(Step::Continue)
                }
            }
        }
    }

    /// The node's current statistics.
    pub fn stats(&mut self) -> NodeStats {
        let mut s = self.stats;
        s.steps = self.steps;
        s.step_ns = LatencyFigures::of(&self.step_ns);
        s.jitter_ns = LatencyFigures::of(&self.jitter_ns);
        s.rt_applied = self.rt_applied;
        s.send_failures = self.outputs.iter().map(|o| o.failures.get()).sum();
        s.input_count = self.info.len().min(MAX_REPORTED_INPUTS) as u32;
        for ((dst, info), slot) in s.inputs.iter_mut().zip(&self.info).zip(&self.inputs) {
            *dst = info.stats;
            dst.received = slot.received.get();
            (dst.dropped, dst.superseded) = losses(info, slot);
            dst.latency = LatencyFigures::of(&slot.latency.borrow());
        }
        s.reject_count = self.rejects.len().min(MAX_REPORTED_REJECTS) as u32;
        for ((dst, name), count) in s
            .rejects
            .iter_mut()
            .zip(&self.reject_names)
            .zip(&self.rejects)
        {
            *dst = RejectStats {
                reason: FrameName::new(name),
                count: count.get(),
            };
        }
        s
    }

    /// The count of one reject reason (tests and reports).
    pub fn rejected(&self, reason: &str) -> u64 {
        self.reject_names
            .iter()
            .position(|r| r == reason)
            .map_or(0, |i| self.rejects[i].get())
    }

    /// Publishes the full histograms (benchmark runs), written in place in shared memory.
    fn publish_histograms(&mut self, now: u64) {
        let Some(publisher) = self.hist_publisher.as_ref() else {
            return;
        };
        let Ok(mut sample) = publisher.loan_uninit() else {
            return;
        };
        let ptr = sample.payload_mut().as_mut_ptr();
        // SAFETY: `NodeHistograms` is plain data, so once zeroed every byte (padding and unused
        // input slots included) is initialised and valid; the loaned sample is exclusively ours
        // until sent. (Zeroing and filling ~300 KB is the benchmark's own cost on the node: tens
        // of microseconds every 0.5 s, after a step.)
        let h = unsafe {
            core::ptr::write_bytes(ptr, 0, 1);
            &mut *ptr
        };
        h.header = Header {
            seq: self.steps,
            capture_ns: now,
            origin_ns: now,
            publish_ns: now,
        };
        h.node = FrameName::new(&self.launch.node);
        h.pid = std::process::id();
        h.steps = self.steps;
        h.skipped_ticks = self.stats.skipped_ticks;
        h.misses = self.stats.misses;
        h.held = self.stats.held;
        h.step_errors = self.stats.step_errors;
        self.step_ns.write_to(&mut h.step);
        self.jitter_ns.write_to(&mut h.jitter);
        let n = self.info.len().min(MAX_HISTOGRAM_INPUTS);
        h.input_count = n as u32;
        for (i, (info, slot)) in self.info.iter().zip(&self.inputs).take(n).enumerate() {
            h.input_names[i] = FrameName::new(&info.name);
            h.input_received[i] = slot.received.get();
            h.input_misses[i] = info.stats.misses;
            (h.input_dropped[i], h.input_superseded[i]) = losses(info, slot);
            slot.latency.borrow().write_to(&mut h.inputs[i]);
        }
        // SAFETY: initialised above.
        let sample = unsafe { sample.assume_init() };
        let _ = sample.send();
    }

    /// Publishes statistics and runs the operator's housekeeping when due.
    fn housekeeping(&mut self, now: u64, force: bool) {
        if self.hist_publisher.is_some() && (force || now >= self.next_hist_ns) {
            self.next_hist_ns = now + HISTOGRAM_PERIOD_NS;
            self.publish_histograms(now);
        }
        if !force && now < self.next_housekeeping_ns {
            return;
        }
        self.next_housekeeping_ns = now + HOUSEKEEPING_NS;
        self.operator.housekeeping();
        for o in &self.outputs {
            o.port.borrow().connect_new_subscribers();
        }
        let mut s = self.stats();
        s.header = Header {
            seq: self.steps,
            capture_ns: now,
            origin_ns: now,
            publish_ns: now_ns(),
        };
        let _ = self.stats_publisher.send_copy(s);
    }

    /// Runs until `stop` is set or the operator is done: periodic, input-triggered or spinning
    /// as the launch says.
    pub fn run(&mut self, stop: &AtomicBool) -> Result<RunEnd, HostError> {
        self.housekeeping(now_ns(), true);
        let r = match self.launch.rate_hz {
            Some(rate) => self.run_periodic(rate, stop),
            None if self.launch.spin => self.run_spinning(stop),
            None => self.run_triggered(stop),
        };
        self.stats.state = node_state::STOPPING;
        self.housekeeping(now_ns(), true);
        r
    }

    fn run_periodic(&mut self, rate: f64, stop: &AtomicBool) -> Result<RunEnd, HostError> {
        let schedule = match self.resume.take() {
            // A replacement continues on the grid of the node it replaced.
            Some(phase) => Periodic::resume(phase),
            None => Periodic::from_rate(now_ns(), rate),
        };
        let mut schedule = schedule.map_err(|e| HostError::Wiring {
            node: self.launch.node.clone(),
            message: e.to_string(),
        })?;
        loop {
            let tick = schedule.advance(now_ns());
            self.stats.skipped_ticks += tick.skipped;
            if self.launch.spin {
                while now_ns() < tick.scheduled_ns {
                    if stop.load(Ordering::Relaxed) {
                        return Ok(RunEnd::Stopped);
                    }
                    core::hint::spin_loop();
                }
            } else if clock::sleep_until_ns(tick.scheduled_ns, stop) == SleepResult::Stopped {
                return Ok(RunEnd::Stopped);
            }
            let now = now_ns();
            self.jitter_ns.record(now.saturating_sub(tick.scheduled_ns));
            if self.step_scheduled(tick.scheduled_ns, now)? == Step::Done {
                return Ok(RunEnd::Done);
            }
            self.housekeeping(now_ns(), false);
            if self.poll_swap(Some(&schedule)) {
                return Ok(RunEnd::SwappedOut);
            }
            if stop.load(Ordering::Relaxed) {
                return Ok(RunEnd::Stopped);
            }
        }
    }

    fn trigger_listeners(&self) -> Result<Vec<Listener<S>>, HostError> {
        let mut listeners = Vec::new();
        for info in &self.info {
            let (true, Some(edge)) = (info.trigger, info.edge.as_ref()) else {
                continue;
            };
            let transport = |e: &dyn core::fmt::Debug| HostError::Transport {
                node: self.launch.node.clone(),
                message: format!("{e:?}"),
            };
            let name = ServiceName::new(&edge.service).map_err(|e| transport(&e))?;
            let l = event_service(&self.node, &name, edge)
                .map_err(|source| HostError::Port {
                    node: self.launch.node.clone(),
                    port: info.name.clone(),
                    source,
                })?
                .listener_builder()
                .create()
                .map_err(|e| transport(&e))?;
            listeners.push(l);
        }
        Ok(listeners)
    }

    fn check_idle_deadline(&mut self, now: u64) -> Result<(), HostError> {
        if let Some(d) = self.launch.deadline_ns {
            let due = now.saturating_sub(self.last_step_ns) / d.max(1);
            if due > self.idle_misses {
                self.stats.misses += due - self.idle_misses;
                self.idle_misses = due;
                if self.launch.on_miss == MissPolicy::Stop {
                    return Err(HostError::MissStop {
                        node: self.launch.node.clone(),
                        what: format!(
                            "no input for {} ms",
                            now.saturating_sub(self.last_step_ns) / 1_000_000
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    fn run_triggered(&mut self, stop: &AtomicBool) -> Result<RunEnd, HostError> {
        let listeners = self.trigger_listeners()?;
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<S>()
            .map_err(|e| HostError::Transport {
                node: self.launch.node.clone(),
                message: format!("{e:?}"),
            })?;
        let mut guards = Vec::new();
        for l in &listeners {
            guards.push(
                waitset
                    .attach_notification(l)
                    .map_err(|e| HostError::Transport {
                        node: self.launch.node.clone(),
                        message: format!("{e:?}"),
                    })?,
            );
        }
        // Samples that arrived before the listeners existed (history) get a first step.
        let mut pending = true;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(RunEnd::Stopped);
            }
            if pending {
                for l in &listeners {
                    let _ = l.try_wait(|_| {});
                }
                let now = now_ns();
                if self.step_at(now)? == Step::Done {
                    return Ok(RunEnd::Done);
                }
            }
            let now = now_ns();
            self.check_idle_deadline(now)?;
            self.housekeeping(now, false);
            if self.poll_swap(None) {
                return Ok(RunEnd::SwappedOut);
            }
            let mut timeout = self.next_housekeeping_ns.saturating_sub(now).max(1_000_000);
            if self.swap_order.is_some() {
                timeout = timeout.min(SWAP_POLL_NS);
            }
            if let Some(d) = self.launch.deadline_ns {
                let next_miss = self.last_step_ns + d * (self.idle_misses + 1);
                timeout = timeout.min(next_miss.saturating_sub(now).max(100_000));
            }
            let mut woke = false;
            waitset
                .wait_and_process_once_with_timeout(
                    |_| {
                        woke = true;
                        CallbackProgression::Continue
                    },
                    Duration::from_nanos(timeout),
                )
                .map_err(|e| HostError::Transport {
                    node: self.launch.node.clone(),
                    message: format!("{e:?}"),
                })?;
            pending = woke;
        }
    }

    fn run_spinning(&mut self, stop: &AtomicBool) -> Result<RunEnd, HostError> {
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(RunEnd::Stopped);
            }
            let any = self.inputs.iter().zip(&self.info).any(|(s, i)| {
                i.trigger && s.port.as_ref().is_some_and(|p| p.borrow().has_samples())
            });
            let now = now_ns();
            if any && self.step_at(now)? == Step::Done {
                return Ok(RunEnd::Done);
            }
            self.check_idle_deadline(now)?;
            self.housekeeping(now, false);
            if self.poll_swap(None) {
                return Ok(RunEnd::SwappedOut);
            }
            core::hint::spin_loop();
        }
    }

    /// At a step boundary of the running node: reads swap orders and, when one is for this
    /// process and there is slack until the next tick (`schedule`, for a periodic node), hands
    /// over. Returns true when the standby took over: the outputs are dropped and this process
    /// has stopped sending. Any failure is reported to both other parties and the node goes on.
    fn poll_swap(&mut self, schedule: Option<&Periodic>) -> bool {
        use crate::swap::SwapMessage;
        let me = std::process::id();
        loop {
            match self.swap.receive() {
                Ok(Some((
                    _,
                    SwapMessage::Order {
                        swap_id,
                        old_pid,
                        standby_pid,
                        cold,
                    },
                ))) if old_pid == me && swap_id > self.swap_done => {
                    if self.swap_order.is_none_or(|o| o.swap_id != swap_id) {
                        // The handover segment is mapped now, outside the boundary.
                        if let Err(e) = self.swap.prepare_to_send() {
                            // Nothing can be sent: the supervisor's deadline ends the swap.
                            eprintln!(
                                "node `{}`: hot swap {swap_id} cannot go on, this process keeps running: {e}",
                                self.launch.node
                            );
                            self.swap_done = swap_id;
                            continue;
                        }
                        self.swap_order = Some(SwapOrder {
                            swap_id,
                            standby_pid,
                            cold,
                            deferred: 0,
                            attempts: 0,
                        });
                        return false;
                    }
                }
                // Only this node decides: a cancelled swap is answered with ABORT.
                Ok(Some((_, SwapMessage::Cancel { swap_id })))
                    if self.swap_order.is_some_and(|o| o.swap_id == swap_id) =>
                {
                    self.abort_swap(swap_id, "the supervisor called the swap off".into());
                    return false;
                }
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(e) => {
                    eprintln!("node `{}`: {e}", self.launch.node);
                    break;
                }
            }
        }
        let Some(mut order) = self.swap_order else {
            return false;
        };
        let boundary_ns = now_ns();
        if let Some(s) = schedule
            && s.next_deadline().saturating_sub(boundary_ns) < crate::swap::SWAP_MIN_SLACK_NS
        {
            order.deferred += 1;
            self.swap_order = Some(order);
            if order.deferred > crate::swap::SWAP_MAX_DEFER_TICKS {
                self.abort_swap(
                    order.swap_id,
                    format!(
                        "in {} ticks `{}` never ended a step with {} ms to spare before its next tick",
                        crate::swap::SWAP_MAX_DEFER_TICKS,
                        self.launch.node,
                        crate::swap::SWAP_MIN_SLACK_NS / 1_000_000
                    ),
                );
            }
            return false;
        }
        order.attempts += 1;
        self.swap_order = Some(order);
        match self.hand_over_to_standby(order, schedule, boundary_ns) {
            Ok(()) => true,
            Err(Handover::Late(reason)) => {
                // This boundary is given up; try again at a later one.
                order.deferred += 1;
                self.swap_order = Some(order);
                let most = if schedule.is_some() {
                    crate::swap::SWAP_MAX_DEFER_TICKS
                } else {
                    u64::from(crate::swap::SWAP_MAX_TRIGGERED_ATTEMPTS)
                };
                if order.deferred >= most {
                    self.abort_swap(order.swap_id, reason);
                }
                false
            }
            Err(Handover::Failed(reason)) => {
                self.abort_swap(order.swap_id, reason);
                false
            }
        }
    }

    fn abort_swap(&mut self, swap_id: u64, reason: String) {
        use crate::swap::SwapMessage;
        eprintln!(
            "node `{}`: hot swap {swap_id} aborted, this process keeps running: {reason}",
            self.launch.node
        );
        let _ = self.swap.send(&SwapMessage::Abort { swap_id, reason });
        self.swap_order = None;
        self.swap_done = swap_id;
    }

    fn hand_over_to_standby(
        &mut self,
        order: SwapOrder,
        schedule: Option<&Periodic>,
        boundary_ns: u64,
    ) -> Result<(), Handover> {
        use crate::swap::SwapMessage;
        let mut body = self
            .hand_over(schedule.map(Periodic::phase))
            .map_err(|e| Handover::Failed(e.to_string()))?;
        if order.cold {
            body.state = serde_json::Value::Null;
        }
        let steps = body.steps;
        let state_bytes = self
            .swap
            .send(&SwapMessage::State {
                swap_id: order.swap_id,
                attempt: order.attempts,
                body,
            })
            .map_err(|e| {
                Handover::Failed(format!(
                    "the frozen state of `{}` cannot be sent ({e}); a swap carries at most {} bytes: swap with a cold start or make `freeze` smaller",
                    self.launch.node,
                    crate::swap::MAX_HANDOVER_BYTES
                ))
            })?;
        // Wait for the standby, but never past a margin before our own next tick: if it does
        // not answer in time, this node steps on as if nothing happened.
        let wait_until = match schedule {
            Some(s) => {
                let margin = (s.period_ns() as u64 / 10).min(1_000_000);
                s.next_deadline().saturating_sub(margin)
            }
            None => boundary_ns + crate::swap::SWAP_ACCEPT_TIMEOUT_NS,
        };
        if now_ns() >= wait_until {
            return Err(Handover::Late(format!(
                "freezing and sending the state ({state_bytes} bytes) took until the next tick"
            )));
        }
        loop {
            match self.swap.receive() {
                Ok(Some((pid, SwapMessage::Accepted { swap_id, attempt })))
                    if pid == order.standby_pid
                        && swap_id == order.swap_id
                        && attempt == order.attempts =>
                {
                    break;
                }
                Ok(Some((pid, SwapMessage::Refused { swap_id, reason })))
                    if pid == order.standby_pid && swap_id == order.swap_id =>
                {
                    return Err(Handover::Failed(format!(
                        "the replacement refused the state: {reason}"
                    )));
                }
                Ok(Some((_, SwapMessage::Cancel { swap_id }))) if swap_id == order.swap_id => {
                    return Err(Handover::Failed(
                        "the supervisor called the swap off".into(),
                    ));
                }
                Ok(Some(_)) => continue,
                Ok(None) => {}
                Err(e) => return Err(Handover::Failed(e)),
            }
            if now_ns() >= wait_until {
                return Err(Handover::Late(format!(
                    "in {} attempts the replacement (pid {}) never accepted the state before the old node's next tick (the last window was {:.1} ms)",
                    order.attempts,
                    order.standby_pid,
                    (wait_until - boundary_ns) as f64 / 1e6
                )));
            }
            std::thread::sleep(Duration::from_micros(50));
        }
        // Our last samples reach every consumer before the standby's first: a subscriber
        // drains the connections of dropped publishers first.
        self.outputs.clear();
        self.hist_publisher = None;
        let go = SwapMessage::Go {
            swap_id: order.swap_id,
            boundary_ns,
            next_tick_ns: schedule.map(Periodic::next_deadline),
            state_bytes: state_bytes as u64,
            steps,
        };
        // From here the standby is the node: if this send failed, it would wait and exit, and
        // the supervisor restarts the node by its policy.
        if let Err(e) = self.swap.send(&go) {
            eprintln!(
                "node `{}`: the standby accepted, but GO could not be sent: {e}",
                self.launch.node
            );
        }
        self.swap_order = None;
        Ok(())
    }

    /// Runs a hot-swap replacement in standby: its ports are open and its operator started; it
    /// publishes heartbeats (state STANDBY, the supervisor's ready signal) and neither steps nor
    /// receives until the old node hands over its state. Returns [`StandbyEnd::Go`] once the old
    /// node has stopped sending; the caller then applies the real-time settings and calls
    /// [`Host::run`], which continues on the old node's schedule.
    pub fn stand_by(&mut self, stop: &AtomicBool) -> Result<StandbyEnd, HostError> {
        use crate::swap::SwapMessage;
        let Some(standby) = self.launch.swap.clone() else {
            return Ok(StandbyEnd::Go);
        };
        let node = self.launch.node.clone();
        let transport = |m: String| HostError::Transport {
            node: node.clone(),
            message: m,
        };
        self.swap.prepare_to_send().map_err(transport)?;
        let started = now_ns();
        // When, from whom and which attempt's state was accepted last.
        let mut accepted_at: Option<(u64, u32, u32)> = None;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(StandbyEnd::Stopped);
            }
            let now = now_ns();
            self.housekeeping(now, false);
            while let Some((pid, m)) = self.swap.receive().map_err(&transport)? {
                if m.swap_id() != standby.swap_id {
                    continue;
                }
                match m {
                    // A newer attempt replaces what an older one set (its boundary passed).
                    SwapMessage::State { body, attempt, .. }
                        if accepted_at.is_none_or(|(_, p, a)| p == pid && attempt > a) =>
                    {
                        let reply = match self.take_over(body, standby.cold) {
                            Ok(()) => {
                                accepted_at = Some((now_ns(), pid, attempt));
                                SwapMessage::Accepted {
                                    swap_id: standby.swap_id,
                                    attempt,
                                }
                            }
                            Err(e) => SwapMessage::Refused {
                                swap_id: standby.swap_id,
                                reason: e.to_string(),
                            },
                        };
                        self.swap.send(&reply).map_err(&transport)?;
                        if let SwapMessage::Refused { reason, .. } = reply {
                            return Ok(StandbyEnd::Aborted(reason));
                        }
                    }
                    SwapMessage::Go {
                        swap_id,
                        boundary_ns,
                        next_tick_ns,
                        state_bytes,
                        steps,
                    } if accepted_at.is_some_and(|(_, p, _)| p == pid) => {
                        let _ = self.swap.send(&SwapMessage::TookOver {
                            swap_id,
                            boundary_ns,
                            next_tick_ns,
                            state_bytes,
                            steps,
                        });
                        self.stats.state = node_state::RUNNING;
                        let now = now_ns();
                        self.started_ns = now;
                        self.last_step_ns = now;
                        return Ok(StandbyEnd::Go);
                    }
                    SwapMessage::Abort { reason, .. } => {
                        return Ok(StandbyEnd::Aborted(format!(
                            "the old node aborted: {reason}"
                        )));
                    }
                    // Once accepted, only the old node decides (GO or ABORT): it may be sending
                    // GO right now.
                    SwapMessage::Cancel { .. } if accepted_at.is_none() => {
                        return Ok(StandbyEnd::Aborted(
                            "the supervisor called the swap off".into(),
                        ));
                    }
                    _ => {}
                }
            }
            if let Some((t, _, _)) = accepted_at {
                if now_ns().saturating_sub(t) > 2_000_000_000 {
                    return Ok(StandbyEnd::Aborted(
                        "the old node sent neither GO nor ABORT within 2 s of the acceptance"
                            .into(),
                    ));
                }
                // Accepted: the old node answers within a fraction of its period.
                std::thread::sleep(Duration::from_micros(50));
            } else {
                // A slow periodic node may defer its handover for many ticks.
                let most = self.launch.rate_hz.map_or(0, |r| {
                    (crate::swap::SWAP_MAX_DEFER_TICKS as f64 * 2e9 / r) as u64
                });
                let most = most.max(crate::swap::STANDBY_MAX_WAIT_NS);
                if now.saturating_sub(started) > most {
                    return Ok(StandbyEnd::Aborted(format!(
                        "no handover within {} s of the standby's start",
                        most / 1_000_000_000
                    )));
                }
                // The old node waits for the answer only until just before its next tick.
                std::thread::sleep(Duration::from_micros(100));
            }
        }
    }

    /// What a hot-swap replacement needs to continue this node after its last step: the
    /// operator's frozen state, every output's next sequence number, every input's consumed
    /// position, the step count, and `schedule` (the phase of a periodic node's schedule).
    pub fn hand_over(
        &self,
        schedule: Option<crate::clock::SchedulePhase>,
    ) -> Result<crate::swap::HandoverBody, crate::swap::HandoverError> {
        let state = serde_json::to_value(self.operator.freeze())
            .map_err(|e| crate::swap::HandoverError::State(e.to_string()))?;
        Ok(crate::swap::HandoverBody {
            kind: O::KIND.to_owned(),
            state_version: O::STATE_VERSION,
            steps: self.steps,
            outputs: self
                .output_names
                .iter()
                .zip(&self.outputs)
                .map(|(n, o)| (n.clone(), o.seq.get()))
                .collect(),
            inputs: self
                .info
                .iter()
                .zip(&self.inputs)
                .map(|(i, s)| {
                    (
                        i.name.clone(),
                        crate::swap::InputMark {
                            last_seq: s.last_seq.get(),
                            last_rx_ns: s.last_rx_ns.get(),
                            last_publish_ns: s.last_publish_ns.get(),
                        },
                    )
                })
                .collect(),
            schedule,
            state,
        })
    }

    /// Continues the node `body` describes (see [`Host::hand_over`]): thaws the state (the
    /// operator's default state with `cold`), continues every output's sequence numbers and
    /// every input's position, and the schedule. Refused, changing nothing, when the outputs
    /// differ, when the state versions differ without `cold`, or when the state does not fit.
    pub fn take_over(
        &mut self,
        body: crate::swap::HandoverBody,
        cold: bool,
    ) -> Result<(), crate::swap::HandoverError> {
        use crate::swap::HandoverError;
        let theirs: Vec<String> = body.outputs.keys().cloned().collect();
        let mut ours = self.output_names.clone();
        ours.sort();
        if ours != theirs {
            return Err(HandoverError::Outputs {
                old: theirs,
                new: ours,
            });
        }
        let state = if cold {
            O::State::default()
        } else {
            if body.state_version != O::STATE_VERSION {
                return Err(HandoverError::StateVersion {
                    old_kind: body.kind,
                    old: body.state_version,
                    new_kind: O::KIND.to_owned(),
                    new: O::STATE_VERSION,
                });
            }
            serde_json::from_value(body.state).map_err(|e| HandoverError::State(e.to_string()))?
        };
        self.operator.thaw(state);
        for (name, slot) in self.output_names.iter().zip(&self.outputs) {
            slot.seq.set(body.outputs[name]);
        }
        for (info, slot) in self.info.iter().zip(&self.inputs) {
            if let Some(m) = body.inputs.get(&info.name) {
                slot.last_seq.set(m.last_seq);
                slot.last_rx_ns.set(m.last_rx_ns);
                slot.last_publish_ns.set(m.last_publish_ns);
                slot.skip_through_ns.set(m.last_publish_ns);
            }
        }
        self.steps = body.steps;
        self.resume = body.schedule;
        Ok(())
    }

    /// Names and figures of the inputs, for reports.
    pub fn input_figures(&self) -> BTreeMap<String, LatencyFigures> {
        self.info
            .iter()
            .zip(&self.inputs)
            .map(|(i, s)| (i.name.clone(), LatencyFigures::of(&s.latency.borrow())))
            .collect()
    }
}
