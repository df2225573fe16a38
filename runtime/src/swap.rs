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
/// publishes, with the same message type and no smaller slice capacity (its consumers are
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
            Some(r) if r.max_slice_len < o.max_slice_len => problems.push(format!(
                "output `{}`: the running node's slices hold up to {:?} elements, the replacement's only {:?}",
                o.name, o.max_slice_len, r.max_slice_len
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
        assert!(check_ports(&running, &replacement, &[]).is_empty());
    }
}
