//! Graph events: what happened to the graph itself (a node hot-swapped, a swap refused or rolled
//! back), published by the supervisor on `dexflow/<graph>/_events` as JSON and written by the
//! recorder to the channel `/<graph>/_events`, so a recording shows when and how its graph
//! changed.

use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

/// The events service of a graph.
pub fn events_service(graph: &str) -> String {
    format!("dexflow/{graph}/_events")
}

/// The MCAP channel the recorder writes a graph's events to.
pub fn events_topic(graph: &str) -> String {
    format!("/{graph}/_events")
}

/// Schema name of the events channel of a recording (encoding `jsonschema`, messages `json`).
pub const EVENT_SCHEMA_NAME: &str = "dexflow.GraphEvent";

/// The JSON Schema of one message of the events channel: a [`GraphEvent`] as JSON.
pub const EVENT_JSON_SCHEMA: &str = r#"{"type":"object","title":"dexflow graph event","required":["kind","node","at_ns","detail"],"properties":{"kind":{"type":"string","description":"swap_committed, swap_refused or swap_rolled_back"},"node":{"type":"string","description":"the node it concerns"},"at_ns":{"type":"integer","minimum":0,"description":"when it happened, CLOCK_MONOTONIC ns; also the message's log and publish time"},"detail":{"description":"kind-specific details (pids, operators, configs, timings, the reason)"}}}"#;

/// The largest event a publisher sends, in bytes of JSON.
pub const MAX_EVENT_BYTES: usize = 16 * 1024;

/// Events kept for a subscriber that connects late (the recorder starts with the graph, so this
/// only matters for tools).
pub const EVENT_HISTORY: usize = 16;

/// One graph event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraphEvent {
    /// `swap_committed`, `swap_refused` or `swap_rolled_back`.
    pub kind: String,
    /// The node it concerns.
    pub node: String,
    /// When it happened, CLOCK_MONOTONIC ns (the recording's log time).
    pub at_ns: u64,
    /// Kind-specific details (pids, operators, configs, timings, the reason).
    pub detail: serde_json::Value,
}

/// Event kinds.
pub mod kind {
    /// A replacement took over a node.
    pub const SWAP_COMMITTED: &str = "swap_committed";
    /// A swap was refused before anything started (ports, types, state version).
    pub const SWAP_REFUSED: &str = "swap_refused";
    /// A replacement was started but did not take over; the old node kept running.
    pub const SWAP_ROLLED_BACK: &str = "swap_rolled_back";
}

/// Opens (or creates) the events service of `graph`: JSON bytes, kept for late subscribers.
pub fn open_events_service(
    node: &Node<ipc::Service>,
    graph: &str,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>,
    String,
> {
    let name = ServiceName::new(&events_service(graph)).map_err(|e| format!("{e:?}"))?;
    node.service_builder(&name)
        .publish_subscribe::<[u8]>()
        // The supervisor, a host's bridge (link and clock events), and room for tools.
        .max_publishers(4)
        .max_subscribers(16)
        .history_size(EVENT_HISTORY)
        .subscriber_max_buffer_size(64)
        .open_or_create()
        .map_err(|e| format!("events service of graph `{graph}`: {e:?}"))
}

/// A publisher of graph events.
pub fn events_publisher(
    node: &Node<ipc::Service>,
    graph: &str,
) -> Result<Publisher<ipc::Service, [u8], ()>, String> {
    open_events_service(node, graph)?
        .publisher_builder()
        .initial_max_slice_len(MAX_EVENT_BYTES)
        .create()
        .map_err(|e| format!("events publisher of graph `{graph}`: {e:?}"))
}

/// Publishes `event`; a detail too large for [`MAX_EVENT_BYTES`] is replaced by a note saying so.
pub fn publish(
    publisher: &Publisher<ipc::Service, [u8], ()>,
    event: &GraphEvent,
) -> Result<(), String> {
    let mut bytes = serde_json::to_vec(event).map_err(|e| e.to_string())?;
    if bytes.len() > MAX_EVENT_BYTES {
        let short = GraphEvent {
            detail: serde_json::json!({ "truncated": format!("the detail was {} bytes", bytes.len()) }),
            ..event.clone()
        };
        bytes = serde_json::to_vec(&short).map_err(|e| e.to_string())?;
    }
    let sample = publisher
        .loan_slice_uninit(bytes.len())
        .map_err(|e| format!("{e:?}"))?;
    let sample = sample.write_from_slice(&bytes);
    sample.send().map_err(|e| format!("{e:?}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_json_schema_names_exactly_the_fields_of_a_graph_event() {
        let schema: serde_json::Value = serde_json::from_str(EVENT_JSON_SCHEMA).unwrap();
        let event = serde_json::to_value(GraphEvent {
            kind: kind::SWAP_COMMITTED.into(),
            node: "n".into(),
            at_ns: 1,
            detail: serde_json::json!({}),
        })
        .unwrap();
        let fields: Vec<&str> = event
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        let mut properties: Vec<&str> = schema["properties"]
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        let mut required: Vec<&str> = schema["required"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        let mut sorted = fields.clone();
        sorted.sort();
        properties.sort();
        required.sort();
        assert_eq!(properties, sorted, "schema properties");
        assert_eq!(required, sorted, "schema required");
        assert_eq!(schema["properties"]["at_ns"]["type"], "integer");
        assert_eq!(schema["properties"]["kind"]["type"], "string");
        assert_eq!(schema["properties"]["node"]["type"], "string");
    }
}
