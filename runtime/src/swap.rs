//! What a node hands its hot-swap replacement at a tick boundary: the operator's frozen state,
//! the next sequence number of every output, the consumed position of every input, the step
//! count and the schedule's phase. With these the replacement continues exactly where the old
//! node stopped: no sequence number lost or repeated, on the same tick grid
//! ([`Host::hand_over`](crate::host::Host::hand_over),
//! [`Host::take_over`](crate::host::Host::take_over)).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::clock::SchedulePhase;

/// Everything a replacement needs to continue a node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandoverBody {
    /// The old node's operator kind.
    pub kind: String,
    /// Its `STATE_VERSION`.
    pub state_version: u32,
    /// Steps taken (the replacement's `Ctx::tick` goes on from here).
    pub steps: u64,
    /// Output name -> the sequence number its next sample gets.
    pub outputs: BTreeMap<String, u64>,
    /// Input name -> what was consumed last.
    pub inputs: BTreeMap<String, InputMark>,
    /// The schedule of a periodic node.
    pub schedule: Option<SchedulePhase>,
    /// `Operator::freeze()` as JSON.
    pub state: serde_json::Value,
}

/// The consumed position of one input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputMark {
    /// Sequence number of the last sample received.
    pub last_seq: Option<u64>,
    /// When it was received (for the input's deadline), CLOCK_MONOTONIC ns; 0: never.
    pub last_rx_ns: u64,
    /// Publish stamp of the last sample consumed: the replacement, subscribed since its start,
    /// skips what it holds up to this stamp, so nothing is processed twice.
    #[serde(default)]
    pub last_publish_ns: u64,
}

/// The largest frozen state a swap carries, in bytes of JSON.
pub const MAX_HANDOVER_BYTES: usize = 1 << 20;

/// The largest swap message: a handover body with the largest state, and its envelope.
pub const MAX_SWAP_MESSAGE_BYTES: usize = MAX_HANDOVER_BYTES + 256 * 1024;

/// The largest message a supervisor or a standby sends on the swap channel.
pub const MAX_SMALL_SWAP_MESSAGE_BYTES: usize = 16 * 1024;

/// The old node hands over only at a boundary with at least this long until its next tick.
pub const SWAP_MIN_SLACK_NS: u64 = 2_000_000;

/// A periodic old node that found no tick with enough slack in this many ticks aborts. An
/// attempt whose answer came too late counts as one.
pub const SWAP_MAX_DEFER_TICKS: u64 = 100;

/// How long an input-triggered old node waits for the standby's answer to its state (it does
/// not step meanwhile; its inputs queue up).
pub const SWAP_ACCEPT_TIMEOUT_NS: u64 = 20_000_000;

/// An input-triggered old node tries at most this many boundaries.
pub const SWAP_MAX_TRIGGERED_ATTEMPTS: u32 = 10;

/// A standby that gets no handover in this long exits (its supervisor is gone).
pub const STANDBY_MAX_WAIT_NS: u64 = 120_000_000_000;

/// The per-node swap channel of a graph: supervisor, old node and standby talk on it.
pub fn swap_service(graph: &str, node: &str) -> String {
    format!("dexflow/{graph}/_swap/{node}")
}

/// The supervisor's swap request service (`dexflow swap`).
pub fn swap_request_service(graph: &str) -> String {
    format!("dexflow/{graph}/_control/swap")
}

/// One message of the swap protocol. The supervisor orders; the old node alone decides the
/// outcome at its tick boundary (`Go` or `Abort`, never both), so the standby only steps after
/// the old node has stopped sending.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "msg", rename_all = "snake_case", deny_unknown_fields)]
pub enum SwapMessage {
    /// Supervisor to the old node: hand over to `standby_pid` at your next boundary with slack.
    /// Repeated until the old node answers, so it does not matter when the old node subscribed.
    Order {
        /// Swap id.
        swap_id: u64,
        /// The node process that hands over.
        old_pid: u32,
        /// The standby that takes over.
        standby_pid: u32,
        /// Start the replacement without the state.
        cold: bool,
    },
    /// Supervisor to both: the swap is called off (the standby failed or timed out).
    Cancel {
        /// Swap id.
        swap_id: u64,
    },
    /// Old node to the standby: everything it needs to continue. A boundary at which the answer
    /// came too late is not used: the old node steps on and sends a newer state at a later one
    /// (`attempt` counts them), which the standby thaws in place of the older.
    State {
        /// Swap id.
        swap_id: u64,
        /// 1 for the first boundary tried, then 2, ...
        attempt: u32,
        /// The handover.
        body: HandoverBody,
    },
    /// Standby to the old node: the state of `attempt` is thawed and the ports are set.
    Accepted {
        /// Swap id.
        swap_id: u64,
        /// The state's attempt.
        attempt: u32,
    },
    /// Standby to the old node: it cannot continue from this state.
    Refused {
        /// Swap id.
        swap_id: u64,
        /// Why.
        reason: String,
    },
    /// Old node to both: it has stopped sending and dropped its outputs; the standby is the node.
    Go {
        /// Swap id.
        swap_id: u64,
        /// When the old node's last step ended, CLOCK_MONOTONIC ns.
        boundary_ns: u64,
        /// The scheduled time of the first tick the standby runs (periodic nodes).
        next_tick_ns: Option<u64>,
        /// The handover body's size in bytes of JSON.
        state_bytes: u64,
        /// Steps the old node took.
        steps: u64,
    },
    /// Standby to the supervisor, after GO: the old node's GO, repeated by the process that
    /// lives on (the old one exits at once, and its messages may go with it).
    TookOver {
        /// Swap id.
        swap_id: u64,
        /// As in `Go`.
        boundary_ns: u64,
        /// As in `Go`.
        next_tick_ns: Option<u64>,
        /// As in `Go`.
        state_bytes: u64,
        /// As in `Go`.
        steps: u64,
    },
    /// Old node to both: it keeps running; the standby exits.
    Abort {
        /// Swap id.
        swap_id: u64,
        /// Why.
        reason: String,
    },
}

impl SwapMessage {
    /// The swap it belongs to.
    pub fn swap_id(&self) -> u64 {
        match self {
            SwapMessage::Order { swap_id, .. }
            | SwapMessage::Cancel { swap_id }
            | SwapMessage::State { swap_id, .. }
            | SwapMessage::Accepted { swap_id, .. }
            | SwapMessage::Refused { swap_id, .. }
            | SwapMessage::Go { swap_id, .. }
            | SwapMessage::TookOver { swap_id, .. }
            | SwapMessage::Abort { swap_id, .. } => *swap_id,
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Envelope {
    from_pid: u32,
    message: SwapMessage,
}

#[derive(Serialize)]
struct EnvelopeRef<'a> {
    from_pid: u32,
    message: &'a SwapMessage,
}

/// One party's end of a node's swap channel: JSON messages, each stamped with its sender's pid.
/// A party does not see its own messages. The subscriber is opened at once (a running node
/// listens for orders from its start); the publisher when first needed, so a node that is never
/// swapped maps no handover segment.
pub struct SwapChannel<S: iceoryx2::service::Service> {
    factory: iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, [u8], ()>,
    publisher: Option<iceoryx2::port::publisher::Publisher<S, [u8], ()>>,
    subscriber: iceoryx2::port::subscriber::Subscriber<S, [u8], ()>,
    service: String,
    pid: u32,
    max_bytes: usize,
}

impl<S: iceoryx2::service::Service> core::fmt::Debug for SwapChannel<S> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SwapChannel")
            .field("service", &self.service)
            .field("pid", &self.pid)
            .finish()
    }
}

impl<S: iceoryx2::service::Service> SwapChannel<S> {
    /// Opens node `node`'s swap channel of `graph` for receiving; [`SwapChannel::send`] will
    /// send messages of up to `max_bytes`.
    pub fn open(
        iox: &iceoryx2::node::Node<S>,
        graph: &str,
        node: &str,
        max_bytes: usize,
    ) -> Result<Self, String> {
        use iceoryx2::prelude::*;
        let service = swap_service(graph, node);
        let err = |what: &str, e: &dyn core::fmt::Debug| format!("{what} `{service}`: {e:?}");
        let name = ServiceName::new(&service).map_err(|e| err("swap channel", &e))?;
        let factory = iox
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            // The old node, its standby, the supervisor, and one spare (a retiring process).
            .max_publishers(4)
            .max_subscribers(4)
            .history_size(0)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| err("swap channel", &e))?;
        let subscriber = factory
            .subscriber_builder()
            .create()
            .map_err(|e| err("swap channel subscriber on", &e))?;
        Ok(Self {
            factory,
            publisher: None,
            subscriber,
            service,
            pid: std::process::id(),
            max_bytes,
        })
    }

    /// Creates the publisher now (it maps the segment for the largest message), if not yet.
    pub fn prepare_to_send(&mut self) -> Result<(), String> {
        use iceoryx2::prelude::*;
        if self.publisher.is_none() {
            let p = self
                .factory
                .publisher_builder()
                .initial_max_slice_len(self.max_bytes)
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(1)
                .create()
                .map_err(|e| format!("swap channel publisher on `{}`: {e:?}", self.service))?;
            self.publisher = Some(p);
        }
        Ok(())
    }

    /// Sends `message`; returns its size in bytes.
    pub fn send(&mut self, message: &SwapMessage) -> Result<usize, String> {
        let bytes = serde_json::to_vec(&EnvelopeRef {
            from_pid: self.pid,
            message,
        })
        .map_err(|e| e.to_string())?;
        if bytes.len() > self.max_bytes {
            return Err(format!(
                "a swap message of {} bytes exceeds the channel's {} bytes",
                bytes.len(),
                self.max_bytes
            ));
        }
        self.prepare_to_send()?;
        let Some(publisher) = self.publisher.as_ref() else {
            return Err("no publisher".into());
        };
        let sample = publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| format!("{e:?}"))?;
        sample
            .write_from_slice(&bytes)
            .send()
            .map_err(|e| format!("{e:?}"))?;
        Ok(bytes.len())
    }

    /// The next message from another party with its sender's pid, or `None` when none is waiting.
    /// A message that does not parse is an error naming the channel.
    pub fn receive(&self) -> Result<Option<(u32, SwapMessage)>, String> {
        loop {
            let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| format!("receiving on `{}`: {e:?}", self.service))?
            else {
                return Ok(None);
            };
            // Our own message (a publisher's samples reach its own process too): skipped
            // unparsed, as a handover state may be a megabyte.
            if self
                .publisher
                .as_ref()
                .is_some_and(|p| p.id() == sample.header().publisher_id())
            {
                continue;
            }
            let env: Envelope = serde_json::from_slice(sample.payload()).map_err(|e| {
                format!("a message on `{}` is not a swap message: {e}", self.service)
            })?;
            if env.from_pid != self.pid {
                return Ok(Some((env.from_pid, env.message)));
            }
        }
    }
}

/// A swap request (`dexflow swap`, or `dexflow run --watch`), JSON on the supervisor's
/// request service.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwapRequest {
    /// The node to swap.
    pub node: String,
    /// A replacement executable (absolute path).
    #[serde(default)]
    pub exe: Option<String>,
    /// A built-in operator kind (run by the `dexflow` binary).
    #[serde(default)]
    pub operator: Option<String>,
    /// The replacement's config (default: the running node's).
    #[serde(default)]
    pub config: Option<serde_json::Value>,
    /// Where that config came from, for messages and the recording.
    #[serde(default)]
    pub config_file: Option<String>,
    /// Start without the running node's state (allows another `STATE_VERSION`).
    #[serde(default)]
    pub cold: bool,
    /// Seconds the replacement may take to become ready (default: the node's `ready_timeout_s`).
    #[serde(default)]
    pub ready_deadline_s: Option<f64>,
    /// `cli` or `watch`.
    #[serde(default)]
    pub origin: String,
}

/// The supervisor's answers to a swap request: progress lines, the last one `done`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwapReply {
    /// Swap id (0 when refused before one was given).
    pub swap_id: u64,
    /// The last answer.
    pub done: bool,
    /// Whether the swap committed (meaningful when `done`).
    pub ok: bool,
    /// What happened, for a person.
    pub message: String,
    /// The process that ran the node before.
    pub old_pid: u32,
    /// The replacement's process.
    pub new_pid: u32,
    /// Phase times.
    pub timings: SwapTimings,
}

/// When each phase of a swap happened, CLOCK_MONOTONIC ns (0: not reached).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwapTimings {
    /// The supervisor got the request.
    pub request_ns: u64,
    /// The replacement was described and checked.
    pub checked_ns: u64,
    /// The standby process was started.
    pub spawned_ns: u64,
    /// The standby was ready (its ports open, `start` done).
    pub ready_ns: u64,
    /// The old node's last step ended.
    pub boundary_ns: u64,
    /// The standby's first tick (periodic nodes).
    pub next_tick_ns: u64,
    /// The supervisor saw the commit.
    pub committed_ns: u64,
}

/// Reads a replacement's config file (YAML or JSON) as the graph loader reads configs; an
/// error names the file with its line and column.
pub fn read_config_file(path: &std::path::Path) -> Result<serde_json::Value, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read config file {}: {e}", path.display()))?;
    let parsed = crate::graph::yaml::parse_config(&text);
    if let Some(p) = parsed.problems.first() {
        return Err(format!(
            "{}:{}:{}: {}",
            path.display(),
            p.pos.line,
            p.pos.col,
            p.message
        ));
    }
    let Some(doc) = parsed.document else {
        return Err(format!("{}: not a config", path.display()));
    };
    doc.root().to_json().map_err(|p| {
        format!(
            "{}:{}:{}: {}",
            path.display(),
            p.pos.line,
            p.pos.col,
            p.message
        )
    })
}

/// Why a replacement refused a handover (the old node keeps running).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HandoverError {
    /// The state versions differ and no cold start was asked for.
    #[error(
        "state version mismatch: the running `{old_kind}` has STATE_VERSION {old}, the replacement `{new_kind}` has {new} (swap with a cold start to drop the state)"
    )]
    StateVersion {
        /// Running operator kind.
        old_kind: String,
        /// Its version.
        old: u32,
        /// Replacement operator kind.
        new_kind: String,
        /// Its version.
        new: u32,
    },
    /// The outputs differ.
    #[error("outputs differ: the running node has {old:?}, the replacement has {new:?}")]
    Outputs {
        /// Running node's output names.
        old: Vec<String>,
        /// Replacement's.
        new: Vec<String>,
    },
    /// The state does not fit the replacement's `State` type.
    #[error("the running node's state does not fit the replacement's: {0}")]
    State(String),
}

/// Checks that a replacement's ports fit the running node's: every output the running node
/// publishes, with the same message type and the same slice capacity (its consumers are
/// wired to it), and every input the graph connects, with the same type. A replacement may
/// declare inputs the graph leaves unconnected if they are optional. Returns every mismatch,
/// each naming both sides; empty when the replacement fits. `connected` names the running
/// node's connected inputs.
///
/// # Example
/// ```
/// use dexflow_runtime::catalog::{OperatorDescription, PortInfo};
/// use dexflow_runtime::swap::check_ports;
/// let port = |name: &str, ty: &str| PortInfo {
///     name: name.into(),
///     type_name: ty.into(),
///     required: true,
///     max_slice_len: None,
///     queued: false,
/// };
/// let running = OperatorDescription {
///     inputs: vec![port("pose", "dexflow.Pose.v1")],
///     outputs: vec![port("command", "dexflow.RobotCommand.v1")],
///     state_version: 1,
/// };
/// let mut replacement = running.clone();
/// assert!(check_ports(&running, &replacement, &["pose"]).is_empty());
/// replacement.outputs[0].type_name = "dexflow.Pose.v1".into();
/// let problems = check_ports(&running, &replacement, &["pose"]);
/// assert_eq!(
///     problems,
///     ["output `command`: the running node publishes `dexflow.RobotCommand.v1`, the replacement `dexflow.Pose.v1`"]
/// );
/// ```
pub fn check_ports(
    running: &crate::catalog::OperatorDescription,
    replacement: &crate::catalog::OperatorDescription,
    connected: &[&str],
) -> Vec<String> {
    let mut problems = Vec::new();
    for o in &running.outputs {
        match replacement.output(&o.name) {
            None => problems.push(format!(
                "output `{}` ({}): the replacement does not declare it (it declares {})",
                o.name,
                o.type_name,
                names(&replacement.outputs)
            )),
            Some(r) if r.type_name != o.type_name => problems.push(format!(
                "output `{}`: the running node publishes `{}`, the replacement `{}`",
                o.name, o.type_name, r.type_name
            )),
            // The service's segments were made for the running node's slice capacity, which
            // its consumers were planned with: the replacement declares the same.
            Some(r) if r.max_slice_len < o.max_slice_len => problems.push(format!(
                "output `{}`: the running node's slices hold up to {:?} elements, the replacement's only {:?}",
                o.name, o.max_slice_len, r.max_slice_len
            )),
            Some(r) if r.max_slice_len > o.max_slice_len => problems.push(format!(
                "output `{}`: the replacement's slices hold up to {:?} elements, more than the {:?} the running graph's service was made for (restart the graph to grow it)",
                o.name, r.max_slice_len, o.max_slice_len
            )),
            Some(_) => {}
        }
    }
    for r in &replacement.outputs {
        if running.output(&r.name).is_none() {
            problems.push(format!(
                "output `{}` ({}): the running node has no such output, so the graph has no service for it",
                r.name, r.type_name
            ));
        }
    }
    for name in connected {
        let Some(i) = running.input(name) else {
            continue;
        };
        match replacement.input(name) {
            None => problems.push(format!(
                "input `{name}` ({}): connected in the graph, but the replacement does not declare it (it declares {})",
                i.type_name,
                names(&replacement.inputs)
            )),
            Some(r) if r.type_name != i.type_name => problems.push(format!(
                "input `{name}`: the running node takes `{}`, the replacement `{}`",
                i.type_name, r.type_name
            )),
            Some(_) => {}
        }
    }
    for r in &replacement.inputs {
        if r.required && !connected.contains(&r.name.as_str()) {
            problems.push(format!(
                "input `{}` ({}): the replacement requires it, but the graph does not connect it",
                r.name, r.type_name
            ));
        }
    }
    problems
}

fn names(ports: &[crate::catalog::PortInfo]) -> String {
    if ports.is_empty() {
        return "none".to_owned();
    }
    ports
        .iter()
        .map(|p| format!("`{}`", p.name))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::{OperatorDescription, PortInfo};

    fn port(name: &str, ty: &str, required: bool) -> PortInfo {
        PortInfo {
            name: name.into(),
            type_name: ty.into(),
            required,
            max_slice_len: None,
            queued: false,
        }
    }

    #[test]
    fn every_mismatch_is_named_with_both_sides() {
        let running = OperatorDescription {
            inputs: vec![
                port("state", "dexflow.RobotState.v1", true),
                port("actions", "dexflow.ActionChunk.v1", false),
            ],
            outputs: vec![
                port("command", "dexflow.RobotCommand.v1", false),
                port("request", "dexflow.RobotState.v1", false),
            ],
            state_version: 1,
        };
        assert!(check_ports(&running, &running, &["state", "actions"]).is_empty());
        let replacement = OperatorDescription {
            inputs: vec![
                port("state", "dexflow.Pose.v1", true),
                port("extra", "dexflow.Pose.v1", true),
                port("spare", "dexflow.Pose.v1", false),
            ],
            outputs: vec![
                port("command", "dexflow.RobotCommand.v1", false),
                port("debug", "dexflow.Pose.v1", false),
            ],
            state_version: 1,
        };
        let problems = check_ports(&running, &replacement, &["state", "actions"]);
        assert_eq!(problems.len(), 5, "{problems:#?}");
        assert!(problems[0].starts_with("output `request` (dexflow.RobotState.v1): the replacement does not declare it (it declares `command`, `debug`)"));
        assert!(problems[1].starts_with("output `debug`"));
        assert!(problems[2].contains(
            "the running node takes `dexflow.RobotState.v1`, the replacement `dexflow.Pose.v1`"
        ));
        assert!(
            problems[3]
                .starts_with("input `actions` (dexflow.ActionChunk.v1): connected in the graph")
        );
        assert!(
            problems[4].starts_with("input `extra` (dexflow.Pose.v1): the replacement requires it")
        );
    }

    #[test]
    fn a_smaller_slice_capacity_is_refused() {
        let mut running = OperatorDescription::default();
        running.outputs.push(PortInfo {
            max_slice_len: Some(1000),
            ..port(
                "points",
                "dexflow.PointCloud.v1[dexflow.ColoredPoint.v1]",
                false,
            )
        });
        let mut replacement = running.clone();
        replacement.outputs[0].max_slice_len = Some(500);
        let problems = check_ports(&running, &replacement, &[]);
        assert_eq!(problems.len(), 1);
        assert!(
            problems[0].contains("up to Some(1000) elements, the replacement's only Some(500)")
        );
        replacement.outputs[0].max_slice_len = Some(2000);
        let problems = check_ports(&running, &replacement, &[]);
        assert!(
            problems[0].contains("up to Some(2000) elements, more than the Some(1000)"),
            "{problems:?}"
        );
        replacement.outputs[0].max_slice_len = Some(1000);
        assert!(check_ports(&running, &replacement, &[]).is_empty());
    }
}
