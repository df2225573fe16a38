//! The typed form of a graph file. Every struct denies unknown fields; the JSON Schema committed in
//! `schemas/graph.schema.json` is generated from these types.

use std::collections::BTreeMap;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// A whole graph file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GraphFile {
    /// Graph name; part of every service name (`dexflow/<graph>/<node>/<output>`).
    pub graph: String,
    /// Free text shown by `dexflow check`.
    #[serde(default)]
    pub description: Option<String>,
    /// Machines the graph is placed on. Empty means one host called `local`.
    #[serde(default)]
    pub hosts: BTreeMap<String, HostSpec>,
    /// Recording of streams to MCAP; absent means nothing is recorded.
    #[serde(default)]
    pub record: Option<crate::record::spec::RecordSpec>,
    /// The nodes, by id.
    pub nodes: BTreeMap<String, NodeSpec>,
}

/// One machine of the graph.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HostSpec {
    /// Free text.
    #[serde(default)]
    pub description: Option<String>,
    /// How this host's bridge reaches the others, for the edges that cross hosts (Zenoh
    /// endpoints). Absent or empty: discovery on the LAN (Zenoh's multicast scouting).
    #[serde(default)]
    pub bridge: BridgeSpec,
}

/// Zenoh endpoints of one host's bridge (`tcp/<address>:<port>`). Two hosts that share an edge
/// meet when one listens where the other connects, or, when neither gives endpoints, by
/// multicast discovery on the LAN. `dexflow run --listen / --connect` replace them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BridgeSpec {
    /// Endpoints this host accepts connections on, e.g. `tcp/0.0.0.0:7447`.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Endpoints of other hosts this host connects to (and reconnects to after a cut), e.g.
    /// `tcp/192.168.1.10:7447`.
    #[serde(default)]
    pub connect: Vec<String>,
}

impl BridgeSpec {
    /// Whether no endpoint is given (LAN discovery).
    pub fn is_discovery(&self) -> bool {
        self.listen.is_empty() && self.connect.is_empty()
    }
}

/// One node: an operator instance in its own process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    /// A built-in operator kind (`capture.sim_pose`, ...). Exactly one of `operator` and `exe`.
    #[serde(default)]
    pub operator: Option<String>,
    /// An operator executable built with `dexflow_runtime::node_main`: a path relative to the
    /// graph file, or a name looked up next to the `dexflow` binary and then on `PATH`.
    #[serde(default)]
    pub exe: Option<String>,
    /// The host this node runs on; defaults to the only host when there is one.
    #[serde(default)]
    pub host: Option<String>,
    /// Periodic node: steps at this rate on absolute-time deadlines. Absent: the node steps when
    /// a triggering input receives a sample.
    #[serde(default)]
    pub rate_hz: Option<f64>,
    /// Node deadline: a step longer than this (periodic) or no trigger within this
    /// (input-triggered) counts as a miss. Periodic nodes default to their period.
    #[serde(default)]
    pub deadline_ms: Option<f64>,
    /// What a miss does.
    #[serde(default)]
    pub on_miss: MissPolicy,
    /// Busy-poll inputs instead of sleeping on iceoryx2 events (costs one core).
    #[serde(default)]
    pub spin: bool,
    /// Inputs: port name -> `node/output`, or a map with options.
    #[serde(default)]
    pub inputs: BTreeMap<String, InputSpec>,
    /// Real-time settings, applied where the OS allows.
    #[serde(default)]
    pub rt: RtSpec,
    /// Restart policy of the supervisor for this node.
    #[serde(default)]
    pub restart: RestartSpec,
    /// Seconds the node may take to become ready before the launch fails.
    #[serde(default)]
    pub ready_timeout_s: Option<f64>,
    /// The operator's own configuration, checked against its config type. With `config_file`,
    /// the loader fills it from that file.
    #[serde(default)]
    pub config: serde_json::Value,
    /// The operator's configuration in a file of its own, YAML or JSON, relative to the graph
    /// file's folder; instead of `config` (not both). The loader reads it into `config`, and
    /// reports errors in it at the file's own line and column.
    #[serde(default)]
    pub config_file: Option<String>,
}

/// What a deadline miss does.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum MissPolicy {
    /// Count it, report it, step as usual (the operator can see stale inputs).
    #[default]
    Warn,
    /// Count it and skip the step: outputs hold their last published sample.
    Hold,
    /// Count it and stop the node with an error (the restart policy then applies).
    Stop,
}

/// An input: where it comes from and how it is read.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    /// `node/output`.
    pub from: String,
    /// Age after which the input's data counts as missing (a miss).
    #[serde(default)]
    pub deadline_ms: Option<f64>,
    /// Whether a sample on this input wakes an input-triggered node. `false` breaks a cycle:
    /// the node then reads the latest value when something else wakes it.
    #[serde(default = "yes")]
    pub trigger: bool,
    /// Samples buffered for this subscriber (older ones are overwritten).
    #[serde(default)]
    pub queue: Option<usize>,
}

fn yes() -> bool {
    true
}

/// Accepts `camera/rgbd` or `{ from: camera/rgbd, deadline_ms: 50 }`.
impl<'de> Deserialize<'de> for InputSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Full {
            from: String,
            #[serde(default)]
            deadline_ms: Option<f64>,
            #[serde(default = "yes")]
            trigger: bool,
            #[serde(default)]
            queue: Option<usize>,
        }
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = InputSpec;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("`node/output` or a map with `from`, `deadline_ms`, `trigger`, `queue`")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<InputSpec, E> {
                Ok(InputSpec {
                    from: v.to_owned(),
                    deadline_ms: None,
                    trigger: true,
                    queue: None,
                })
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, m: A) -> Result<InputSpec, A::Error> {
                let f = Full::deserialize(serde::de::value::MapAccessDeserializer::new(m))?;
                Ok(InputSpec {
                    from: f.from,
                    deadline_ms: f.deadline_ms,
                    trigger: f.trigger,
                    queue: f.queue,
                })
            }
        }
        d.deserialize_any(V)
    }
}

impl InputSpec {
    /// `(node, output)` of `from`, when it has the `node/output` shape.
    pub fn source(&self) -> Option<(&str, &str)> {
        let (n, o) = self.from.split_once('/')?;
        (!n.is_empty() && !o.is_empty() && !o.contains('/')).then_some((n, o))
    }
}

/// Real-time settings of a node's process.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RtSpec {
    /// SCHED_FIFO priority 1..=99.
    #[serde(default)]
    pub priority: Option<u8>,
    /// CPU the process is pinned to.
    #[serde(default)]
    pub cpu: Option<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    #[serde(default)]
    pub lock_memory: bool,
}

/// When the supervisor restarts a node that exited.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RestartSpec {
    /// `never`, `on_failure` (default) or `always`.
    #[serde(default)]
    pub policy: RestartPolicy,
    /// Restarts allowed before the graph is stopped.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    /// First backoff; doubles per consecutive restart.
    #[serde(default = "default_backoff_ms")]
    pub backoff_ms: u64,
    /// Largest backoff.
    #[serde(default = "default_max_backoff_ms")]
    pub max_backoff_ms: u64,
}

impl Default for RestartSpec {
    fn default() -> Self {
        Self {
            policy: RestartPolicy::default(),
            max_restarts: default_max_restarts(),
            backoff_ms: default_backoff_ms(),
            max_backoff_ms: default_max_backoff_ms(),
        }
    }
}

fn default_max_restarts() -> u32 {
    5
}
fn default_backoff_ms() -> u64 {
    100
}
fn default_max_backoff_ms() -> u64 {
    5_000
}

/// Restart policy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum RestartPolicy {
    /// A node that exits stops the graph.
    Never,
    /// Restart after a non-zero exit or a signal.
    #[default]
    OnFailure,
    /// Restart after any exit.
    Always,
}
