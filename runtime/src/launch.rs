//! What the supervisor hands a node process: everything resolved from the checked graph, so the
//! node needs neither the graph file nor the catalog.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::graph::{CheckedGraph, MissPolicy, RestartSpec, RtSpec};
use crate::port::EdgeParams;

/// Environment variable carrying a [`NodeLaunch`] as JSON to a node process.
pub const LAUNCH_ENV: &str = "DEXFLOW_NODE_LAUNCH";
/// Environment variable naming an iceoryx2 prefix, isolating one graph run (tests use it).
pub const PREFIX_ENV: &str = "DEXFLOW_IOX_PREFIX";

/// One input of a launched node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputLaunch {
    /// The edge it subscribes to.
    pub edge: EdgeParams,
    /// Per-subscriber queue length.
    pub queue: usize,
    /// Age after which the input counts as missing.
    pub deadline_ns: Option<u64>,
    /// Whether a sample wakes an input-triggered node.
    pub trigger: bool,
    /// `node/output` it comes from (for messages).
    pub from: String,
}

/// Everything a node process needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeLaunch {
    /// Graph name.
    pub graph: String,
    /// Node id.
    pub node: String,
    /// The operator kind, or the executable for external operators.
    pub operator: String,
    /// The executable to start (`None`: the `dexflow` binary itself, `dexflow node`).
    pub exe: Option<String>,
    /// The operator config.
    pub config: serde_json::Value,
    /// Inputs by port name.
    pub inputs: BTreeMap<String, InputLaunch>,
    /// Outputs by port name.
    pub outputs: BTreeMap<String, EdgeParams>,
    /// Periodic rate.
    pub rate_hz: Option<f64>,
    /// Node deadline.
    pub deadline_ns: Option<u64>,
    /// Miss policy.
    pub on_miss: MissPolicy,
    /// Busy-poll instead of sleeping.
    pub spin: bool,
    /// Real-time settings.
    pub rt: RtSpec,
    /// Restart policy (used by the supervisor only).
    pub restart: RestartSpec,
    /// Seconds the node may take to become ready.
    pub ready_timeout_s: f64,
    /// Host the node is placed on.
    pub host: String,
    /// Publish full histograms for a benchmark (`dexflow bench GRAPH`).
    #[serde(default)]
    pub bench: bool,
    /// The absolute path of the node's `config_file:` (whose content is `config`); `None` for
    /// an inline config. `dexflow run --watch` watches it.
    #[serde(default)]
    pub config_file: Option<String>,
    /// Set for a hot-swap replacement: it starts in standby and takes over from the running node.
    #[serde(default)]
    pub swap: Option<StandbyLaunch>,
}

/// How a hot-swap replacement starts ([`NodeLaunch::swap`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StandbyLaunch {
    /// The swap it belongs to.
    pub swap_id: u64,
    /// Start without the running node's state.
    pub cold: bool,
}

impl NodeLaunch {
    /// A launch of node `node` of `graph` with no ports, an empty config, input-triggered, and the
    /// graph file's defaults for everything else (what `plan` gives a node that sets nothing).
    /// Tests and tools that host an operator by hand fill in the rest.
    pub fn new(graph: &str, node: &str) -> Self {
        Self {
            graph: graph.to_owned(),
            node: node.to_owned(),
            operator: String::new(),
            exe: None,
            config: serde_json::Value::Null,
            inputs: BTreeMap::new(),
            outputs: BTreeMap::new(),
            rate_hz: None,
            deadline_ns: None,
            on_miss: MissPolicy::default(),
            spin: false,
            rt: RtSpec::default(),
            restart: RestartSpec::default(),
            ready_timeout_s: 10.0,
            host: crate::graph::LOCAL_HOST.to_owned(),
            bench: false,
            config_file: None,
            swap: None,
        }
    }
}

/// Service name of a node's output.
pub fn output_service(graph: &str, node: &str, output: &str) -> String {
    format!("dexflow/{graph}/{node}/{output}")
}

/// Service name of a node's statistics (and heartbeat).
pub fn stats_service(graph: &str, node: &str) -> String {
    format!("dexflow/{graph}/_stats/{node}")
}

/// Service name of the supervisor's control service.
pub fn control_service(graph: &str) -> String {
    format!("dexflow/{graph}/_control")
}

/// Subscribers beyond the graph's own consumers that an edge admits: the recorder, `dexflow echo`
/// / `hz`, Python clients and a hot-swap standby.
pub const EXTRA_SUBSCRIBERS: usize = 6;
/// Default queue of a latest-value input.
pub const DEFAULT_QUEUE: usize = 2;
/// Buffer of a recorded slice edge (RGB-D, clouds): frames the recorder may take late.
pub const RECORDER_SLICE_QUEUE: usize = 4;
/// Largest queue any subscriber of a fixed-size edge may ask for.
pub const MAX_FIXED_QUEUE: usize = 16;

/// Resolves every node of a checked graph into its launch description, all on this machine
/// (`dexflow run GRAPH`): one recorder, no bridge.
pub fn plan(g: &CheckedGraph) -> BTreeMap<String, NodeLaunch> {
    plan_for(g, None, None)
}

/// The launches of one host's share of a graph (`dexflow run GRAPH --host H`): H's nodes, H's
/// recorder (the recorded streams produced on H and those H receives), and H's bridge when an
/// edge crosses H's boundary ([`crate::crossing`]). `endpoints` replaces the graph file's
/// `bridge:` of H. `host: None` is [`plan`].
pub fn plan_for(
    g: &CheckedGraph,
    host: Option<&str>,
    endpoints: Option<&crate::graph::BridgeSpec>,
) -> BTreeMap<String, NodeLaunch> {
    let graph = &g.spec.graph;
    // Edge parameters per `node/output`, from the producer's declaration and its consumers.
    let mut edges: BTreeMap<(String, String), EdgeParams> = BTreeMap::new();
    for (id, node) in &g.nodes {
        for out in &node.description.outputs {
            let consumers = g
                .spec
                .nodes
                .values()
                .flat_map(|n| n.inputs.values())
                .filter(|i| i.source() == Some((id.as_str(), out.name.as_str())))
                .count();
            let slice = out.max_slice_len.is_some();
            let largest_queue = g
                .spec
                .nodes
                .values()
                .flat_map(|n| n.inputs.values())
                .filter(|i| i.source() == Some((id.as_str(), out.name.as_str())))
                .filter_map(|i| i.queue)
                .max()
                .unwrap_or(DEFAULT_QUEUE);
            let recorded = g
                .spec
                .record
                .as_ref()
                .is_some_and(|r| r.records(&format!("{id}/{}", out.name)));
            // Big payloads get small buffers: shared memory is sized for the maxima. A recorded
            // one gets room for the recorder to take a few frames late.
            let buffer = if slice {
                largest_queue.max(DEFAULT_QUEUE).max(if recorded {
                    RECORDER_SLICE_QUEUE
                } else {
                    0
                })
            } else {
                largest_queue.max(MAX_FIXED_QUEUE)
            };
            edges.insert(
                (id.clone(), out.name.clone()),
                EdgeParams {
                    service: output_service(graph, id, &out.name),
                    buffer,
                    max_subscribers: consumers + EXTRA_SUBSCRIBERS,
                    max_publishers: 2,
                    max_slice_len: out.max_slice_len.unwrap_or(0),
                },
            );
        }
    }
    let mut plan = BTreeMap::new();
    for (id, spec) in &g.spec.nodes {
        let checked = &g.nodes[id];
        let mut inputs = BTreeMap::new();
        for (port, input) in &spec.inputs {
            let Some((src, out)) = input.source() else {
                continue;
            };
            let Some(edge) = edges.get(&(src.to_owned(), out.to_owned())) else {
                continue;
            };
            // An operator that takes every sample needs room for what arrives between its steps.
            let queued = checked.description.input(port).is_some_and(|p| p.queued);
            let default_queue = if queued {
                MAX_FIXED_QUEUE
            } else {
                DEFAULT_QUEUE
            };
            inputs.insert(
                port.clone(),
                InputLaunch {
                    edge: edge.clone(),
                    queue: input.queue.unwrap_or(default_queue).min(edge.buffer),
                    deadline_ns: input.deadline_ms.map(ms_to_ns),
                    trigger: input.trigger,
                    from: input.from.clone(),
                },
            );
        }
        let outputs = checked
            .description
            .outputs
            .iter()
            .filter_map(|o| {
                edges
                    .get(&(id.clone(), o.name.clone()))
                    .map(|e| (o.name.clone(), e.clone()))
            })
            .collect();
        let deadline_ns = spec
            .deadline_ms
            .map(ms_to_ns)
            .or_else(|| spec.rate_hz.map(|r| (1e9 / r) as u64));
        plan.insert(
            id.clone(),
            NodeLaunch {
                graph: graph.clone(),
                node: id.clone(),
                operator: spec
                    .operator
                    .clone()
                    .or_else(|| spec.exe.clone())
                    .unwrap_or_default(),
                exe: checked.exe.as_ref().map(|p| p.display().to_string()),
                config: spec.config.clone(),
                inputs,
                outputs,
                rate_hz: spec.rate_hz,
                deadline_ns,
                on_miss: spec.on_miss,
                spin: spec.spin,
                rt: spec.rt.clone(),
                restart: spec.restart.clone(),
                ready_timeout_s: spec.ready_timeout_s.unwrap_or(10.0),
                host: checked.host.clone(),
                bench: false,
                config_file: checked
                    .config_file
                    .as_ref()
                    .map(|p| p.display().to_string()),
                swap: None,
            },
        );
    }
    let crossings = match host {
        Some(_) => crate::crossing::crossings(g),
        None => Vec::new(),
    };
    let received: BTreeMap<&str, &crate::crossing::Crossing> = crossings
        .iter()
        .filter(|c| host.is_some_and(|h| c.to.contains(h)))
        .map(|c| (c.stream.as_str(), c))
        .collect();
    if let Some(h) = host {
        plan.retain(|_, l| l.host == h);
    }
    if let Some(r) = &g.spec.record {
        let mut inputs = BTreeMap::new();
        let mut streams = BTreeMap::new();
        let mut recorder_host = host.map(str::to_owned);
        for (id, node) in &g.nodes {
            for out in &node.description.outputs {
                let stream = format!("{id}/{}", out.name);
                if !r.records(&stream) {
                    continue;
                }
                if let Some(h) = host
                    && node.host != h
                    && !received.contains_key(stream.as_str())
                {
                    continue;
                }
                let Some(edge) = edges.get(&(id.clone(), out.name.clone())) else {
                    continue;
                };
                recorder_host.get_or_insert_with(|| node.host.clone());
                streams.insert(stream.clone(), out.type_name.clone());
                inputs.insert(
                    stream.clone(),
                    InputLaunch {
                        edge: edge.clone(),
                        queue: edge.buffer,
                        deadline_ns: None,
                        trigger: true,
                        from: stream,
                    },
                );
            }
        }
        let config = crate::record::recorder::RecorderConfig {
            bridged: inputs
                .keys()
                .filter(|k| received.contains_key(k.as_str()))
                .cloned()
                .collect(),
            host: host.map(str::to_owned),
            spec: r.clone(),
            graph_file: g.file.display().to_string(),
            streams,
            node_configs: g
                .spec
                .nodes
                .iter()
                .map(|(id, n)| (id.clone(), n.config.clone()))
                .collect(),
        };
        let node = crate::record::recorder::RECORDER_NODE;
        if !inputs.is_empty() || host.is_none() {
            plan.insert(
                node.to_owned(),
                NodeLaunch {
                    operator: crate::record::recorder::RECORDER_KIND.to_owned(),
                    config: serde_json::to_value(config).unwrap_or_default(),
                    inputs,
                    host: recorder_host.unwrap_or_else(|| crate::graph::LOCAL_HOST.to_owned()),
                    ..NodeLaunch::new(graph, node)
                },
            );
        }
    }
    if let Some(h) = host
        && let Some(bridge) = bridge_launch(g, h, endpoints, &crossings, &edges)
    {
        plan.insert(crate::crossing::BRIDGE_NODE.to_owned(), bridge);
    }
    plan
}

/// Host `h`'s bridge: the crossing streams it sends (as inputs) and receives (as outputs).
fn bridge_launch(
    g: &CheckedGraph,
    h: &str,
    endpoints: Option<&crate::graph::BridgeSpec>,
    crossings: &[crate::crossing::Crossing],
    edges: &BTreeMap<(String, String), EdgeParams>,
) -> Option<NodeLaunch> {
    use crate::crossing::{
        BRIDGE_KIND, BRIDGE_LEASE_MS, BRIDGE_NODE, BridgeConfig, BridgedStream, Qos,
    };
    let graph = &g.spec.graph;
    let mut config = BridgeConfig {
        host: h.to_owned(),
        peers: Default::default(),
        endpoints: endpoints
            .cloned()
            .or_else(|| g.spec.hosts.get(h).map(|s| s.bridge.clone()))
            .unwrap_or_default(),
        send: BTreeMap::new(),
        receive: BTreeMap::new(),
        lease_ms: BRIDGE_LEASE_MS,
    };
    let mut inputs = BTreeMap::new();
    let mut outputs = BTreeMap::new();
    for c in crossings {
        let Some((node, port)) = c.stream.split_once('/') else {
            continue;
        };
        let Some(edge) = edges.get(&(node.to_owned(), port.to_owned())) else {
            continue;
        };
        if c.from == h {
            config.peers.extend(c.to.iter().cloned());
            config.send.insert(
                c.stream.clone(),
                BridgedStream {
                    type_name: c.type_name.clone(),
                    qos: c.qos,
                    peers: c.to.clone(),
                },
            );
            inputs.insert(
                c.stream.clone(),
                InputLaunch {
                    edge: edge.clone(),
                    // Reliable: room for what arrives while a send blocks; latest: the newest.
                    queue: match c.qos {
                        Qos::Reliable => edge.buffer,
                        Qos::Latest => 1,
                    },
                    deadline_ns: None,
                    trigger: true,
                    from: c.stream.clone(),
                },
            );
        } else if c.to.contains(h) {
            config.peers.insert(c.from.clone());
            config.receive.insert(
                c.stream.clone(),
                BridgedStream {
                    type_name: c.type_name.clone(),
                    qos: c.qos,
                    peers: [c.from.clone()].into(),
                },
            );
            outputs.insert(c.stream.clone(), edge.clone());
        }
    }
    if inputs.is_empty() && outputs.is_empty() {
        return None;
    }
    Some(NodeLaunch {
        operator: BRIDGE_KIND.to_owned(),
        config: serde_json::to_value(config).unwrap_or_default(),
        inputs,
        outputs,
        host: h.to_owned(),
        ..NodeLaunch::new(graph, BRIDGE_NODE)
    })
}

fn ms_to_ns(ms: f64) -> u64 {
    (ms * 1e6).round() as u64
}
