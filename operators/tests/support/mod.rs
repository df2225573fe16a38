//! What the operator tests share: edges and node launches for hosting operators on the `local`
//! iceoryx2 service, stepped by the test. Each test file includes it with `mod support;`.

#![allow(dead_code)] // each test file uses part of it

use std::collections::BTreeMap;

use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::port::EdgeParams;
use iceoryx2::prelude::*;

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

/// The iceoryx2 configuration of one test: the global one with a prefix of its own (`tag`, the
/// process id and `name`), so tests running at once never share a service.
pub fn iox_config(tag: &str, name: &str) -> iceoryx2::config::Config {
    let mut cfg = iceoryx2::config::Config::global_config().clone();
    cfg.global.prefix =
        FileName::new(format!("{tag}_{}_{name}_", std::process::id()).as_bytes()).unwrap();
    cfg
}
