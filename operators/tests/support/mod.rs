//! What the operator tests share: edges and node launches for hosting operators on the `local`
//! iceoryx2 service, stepped by the test. Each test file includes it with `mod support;`.

#![allow(dead_code)] // each test file uses part of it

use std::collections::BTreeMap;

use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::port::EdgeParams;

/// An edge on `service` with room for the tests' bursts.
pub fn edge(service: String) -> EdgeParams {
    EdgeParams {
        service,
        buffer: 16,
        max_subscribers: 4,
        max_publishers: 2,
        max_slice_len: 0,
    }
}

/// A node of kind `t` (the host's operator type decides what runs) with these inputs (triggering,
/// queue 16, no deadline) and outputs.
pub fn launch(
    graph: &str,
    node: &str,
    inputs: &[(&str, String)],
    outputs: &[(&str, String)],
    config: serde_json::Value,
) -> NodeLaunch {
    NodeLaunch {
        operator: "t".into(),
        config,
        inputs: inputs
            .iter()
            .map(|(p, s)| {
                (
                    p.to_string(),
                    InputLaunch {
                        edge: edge(s.clone()),
                        queue: 16,
                        deadline_ns: None,
                        trigger: true,
                        from: s.clone(),
                    },
                )
            })
            .collect::<BTreeMap<_, _>>(),
        outputs: outputs
            .iter()
            .map(|(p, s)| (p.to_string(), edge(s.clone())))
            .collect(),
        ..NodeLaunch::new(graph, node)
    }
}
