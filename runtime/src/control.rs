//! The supervisor's control service (iceoryx2 request-response on `dexflow/<graph>/_control`),
//! answered for `dexflow ps`, `top` and `stop`.

use core::time::Duration;

use dexflow_schemas::{FrameName, Plain};
use iceoryx2::prelude::*;

use crate::launch::control_service;

/// Most nodes a [`ControlResponse`] lists.
pub const MAX_NODES: usize = 64;

/// Commands of a [`ControlRequest`].
pub mod command {
    /// List nodes with pids, states and restarts.
    pub const LIST: u32 = 1;
    /// Stop the graph.
    pub const STOP: u32 = 2;
}

/// Supervisor-side node states in [`NodeStatus::state`].
pub mod supervised_state {
    /// Spawned, not yet ready.
    pub const STARTING: u32 = 0;
    /// Ready and running.
    pub const RUNNING: u32 = 1;
    /// Exited, waiting for its restart backoff.
    pub const RESTARTING: u32 = 2;
    /// Exited and not restarted.
    pub const EXITED: u32 = 3;
    /// Stopping.
    pub const STOPPING: u32 = 4;
    /// A hot swap of the node is in progress (the old process still runs it).
    pub const SWAPPING: u32 = 5;

    /// A word for a state.
    pub fn name(s: u32) -> &'static str {
        match s {
            STARTING => "starting",
            RUNNING => "running",
            RESTARTING => "restarting",
            EXITED => "exited",
            STOPPING => "stopping",
            SWAPPING => "swapping",
            _ => "unknown",
        }
    }
}

/// A control request.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.ControlRequest.v1")]
pub struct ControlRequest {
    /// [`command`].
    pub command: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Argument (a node id).
    pub arg: FrameName,
}

/// One node as the supervisor sees it.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dexflow.NodeStatus.v1")]
pub struct NodeStatus {
    /// Node id.
    pub name: FrameName,
    /// Operator kind (cut to 32 bytes).
    pub operator: FrameName,
    /// Process id (0 when not running).
    pub pid: u32,
    /// [`supervised_state`].
    pub state: u32,
    /// Restarts so far.
    pub restarts: u32,
    /// Last exit code (-signal when killed by a signal), 0 if none.
    pub last_exit: i32,
}
unsafe impl Plain for NodeStatus {}

/// The answer to a control request.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.ControlResponse.v1")]
pub struct ControlResponse {
    /// Graph name.
    pub graph: FrameName,
    /// Supervisor process id.
    pub supervisor_pid: u32,
    /// Entries in use in `nodes`.
    pub count: u32,
    /// Nodes.
    pub nodes: [NodeStatus; MAX_NODES],
}
unsafe impl Plain for ControlRequest {}
unsafe impl Plain for ControlResponse {}

/// Opens (or creates) the control service of a graph.
pub fn control_port_factory(
    node: &Node<ipc::Service>,
    graph: &str,
) -> Result<
    iceoryx2::service::port_factory::request_response::PortFactory<
        ipc::Service,
        ControlRequest,
        (),
        ControlResponse,
        (),
    >,
    String,
> {
    let name = ServiceName::new(&control_service(graph)).map_err(|e| format!("{e:?}"))?;
    node.service_builder(&name)
        .request_response::<ControlRequest, ControlResponse>()
        .max_clients(8)
        .max_servers(1)
        .open_or_create()
        .map_err(|e| format!("control service of graph `{graph}`: {e:?}"))
}

/// Sends one request to a running graph's supervisor and waits for the answer.
pub fn request(
    graph: &str,
    command: u32,
    arg: &str,
    timeout: Duration,
) -> Result<ControlResponse, String> {
    let config = crate::node_main::iceoryx_config();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("{e:?}"))?;
    let name = ServiceName::new(&control_service(graph)).map_err(|e| format!("{e:?}"))?;
    let service = node
        .service_builder(&name)
        .request_response::<ControlRequest, ControlResponse>()
        .open()
        .map_err(|_| {
            format!(
                "no running graph `{graph}` (no control service `{}`)",
                control_service(graph)
            )
        })?;
    let client = service
        .client_builder()
        .create()
        .map_err(|e| format!("{e:?}"))?;
    let pending = client
        .send_copy(ControlRequest {
            command,
            reserved: 0,
            arg: FrameName::new(arg),
        })
        .map_err(|e| format!("{e:?}"))?;
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(r) = pending.receive().map_err(|e| format!("{e:?}"))? {
            return Ok(*r.payload());
        }
        if std::time::Instant::now() > deadline {
            return Err(format!(
                "the supervisor of `{graph}` did not answer within {timeout:?}"
            ));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Graphs with a running supervisor, found by their control services.
pub fn running_graphs() -> Vec<String> {
    let config = crate::node_main::iceoryx_config();
    let mut graphs = Vec::new();
    let _ = ipc::Service::list(&config, |s| {
        let name = s.static_details.name().to_string();
        if let Some(g) = name
            .strip_prefix("dexflow/")
            .and_then(|r| r.strip_suffix("/_control"))
        {
            graphs.push(g.to_owned());
        }
        CallbackProgression::Continue
    });
    graphs.sort();
    graphs.dedup();
    graphs
}
