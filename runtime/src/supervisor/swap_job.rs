//! Hot swap, the supervisor's side: a request (`dexflow swap`, or a file change under
//! `dexflow run --watch`) becomes a [`SwapJob`] that describes the replacement with the
//! executable that will run it, checks its ports, types and state version against the running
//! node's, starts it in standby, orders the old node to hand over, and commits or rolls back.
//!
//! The supervisor only orchestrates the slow phases. The handover itself is between the old
//! node and the standby on the node's swap channel ([`crate::swap`]): the old node, at a tick
//! boundary with slack, sends its state; the standby thaws it and accepts; the old node drops
//! its outputs and says GO. Until GO the old node has not stopped stepping, so every failure
//! before it (a refused state, a standby that crashes or is late) leaves the node as it was.

use std::process::Child;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use super::{RunOptions, Supervised, describe_exit, exit_code, signal, spawn_process};
use crate::catalog::OperatorDescription;
use crate::clock::now_ns;
use crate::control::supervised_state;
use crate::events::{self, GraphEvent};
use crate::launch::{NodeLaunch, StandbyLaunch};
use crate::swap::{SwapChannel, SwapMessage, SwapReply, SwapRequest, SwapTimings};

/// The request-response port of `dexflow swap`.
pub(super) type SwapServer = iceoryx2::port::server::Server<ipc::Service, [u8], (), [u8], ()>;
type SwapActive = iceoryx2::active_request::ActiveRequest<ipc::Service, [u8], (), [u8], ()>;

/// The largest request (with its config) of the swap service.
pub const MAX_SWAP_REQUEST_BYTES: usize = 256 * 1024;

/// The largest reply of the swap service.
pub const MAX_SWAP_REPLY_BYTES: usize = 16 * 1024;

/// The swap request service's port factory.
pub type SwapRequestFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    [u8],
    (),
    [u8],
    (),
>;

/// Opens the swap request service of `graph`.
pub fn swap_request_factory(
    node: &Node<ipc::Service>,
    graph: &str,
) -> Result<SwapRequestFactory, String> {
    let name = ServiceName::new(&crate::swap::swap_request_service(graph))
        .map_err(|e| format!("{e:?}"))?;
    node.service_builder(&name)
        .request_response::<[u8], [u8]>()
        .max_clients(4)
        .max_servers(1)
        .max_response_buffer_size(8)
        .max_active_requests_per_client(1)
        .open_or_create()
        .map_err(|e| format!("swap service of graph `{graph}`: {e:?}"))
}

/// Creates the supervisor's server of the swap request service.
pub(super) fn swap_server(node: &Node<ipc::Service>, graph: &str) -> Result<SwapServer, String> {
    swap_request_factory(node, graph)?
        .server_builder()
        .initial_max_slice_len(MAX_SWAP_REPLY_BYTES)
        .create()
        .map_err(|e| format!("swap server of graph `{graph}`: {e:?}"))
}

/// Sends `request` to the supervisor of `graph` and calls `progress` with every reply until
/// the last one, which is returned. Every wait has a timeout.
pub fn request_swap(
    graph: &str,
    request: &SwapRequest,
    timeout: Duration,
    mut progress: impl FnMut(&SwapReply),
) -> Result<SwapReply, String> {
    let config = crate::node_main::iceoryx_config();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("{e:?}"))?;
    let name = ServiceName::new(&crate::swap::swap_request_service(graph))
        .map_err(|e| format!("{e:?}"))?;
    let service = node
        .service_builder(&name)
        .request_response::<[u8], [u8]>()
        .open()
        .map_err(|_| {
            format!(
                "no running graph `{graph}` that can swap (no service `{}`)",
                crate::swap::swap_request_service(graph)
            )
        })?;
    let client = service
        .client_builder()
        .initial_max_slice_len(MAX_SWAP_REQUEST_BYTES)
        .create()
        .map_err(|e| format!("{e:?}"))?;
    let bytes = serde_json::to_vec(request).map_err(|e| e.to_string())?;
    if bytes.len() > MAX_SWAP_REQUEST_BYTES {
        return Err(format!(
            "the swap request is {} bytes (its config is too large); at most {MAX_SWAP_REQUEST_BYTES}",
            bytes.len()
        ));
    }
    let pending = client
        .loan_slice_uninit(bytes.len())
        .map_err(|e| format!("{e:?}"))?
        .write_from_slice(&bytes)
        .send()
        .map_err(|e| format!("{e:?}"))?;
    let deadline = Instant::now() + timeout;
    loop {
        while let Some(r) = pending.receive().map_err(|e| format!("{e:?}"))? {
            let reply: SwapReply = serde_json::from_slice(r.payload())
                .map_err(|e| format!("the supervisor's answer is not a swap reply: {e}"))?;
            if reply.done {
                return Ok(reply);
            }
            progress(&reply);
        }
        if Instant::now() > deadline {
            return Err(format!(
                "the supervisor of `{graph}` did not finish the swap within {timeout:?}"
            ));
        }
        if !pending.is_connected() {
            return Err(format!(
                "the supervisor of `{graph}` went away during the swap"
            ));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

enum Stage {
    /// The replacement's executable describes its ports (a subprocess, on a thread).
    Describing(JoinHandle<Result<OperatorDescription, String>>),
    /// The standby is starting (opening ports, loading models).
    Starting,
    /// The old node has the order.
    HandingOver,
    /// Called off; waiting for the standby to exit.
    /// Called off; waiting for the old node's answer (it may already be saying GO) and for the
    /// standby to exit.
    RollingBack {
        reason: String,
        since: Instant,
        /// The standby was told to stop (after the old node's ABORT, or a grace period).
        stopped: bool,
    },
}

struct Standby {
    child: Child,
    pid: u32,
    tail: Arc<Mutex<std::collections::VecDeque<String>>>,
}

/// One swap in progress.
pub(super) struct SwapJob {
    id: u64,
    node: String,
    request: SwapRequest,
    reply: Option<SwapActive>,
    stage: Stage,
    launch: NodeLaunch,
    description: Option<OperatorDescription>,
    standby: Option<Standby>,
    channel: SwapChannel<ipc::Service>,
    deadline: Instant,
    timings: SwapTimings,
    old_pid: u32,
    new_pid: u32,
}

/// Everything the supervisor keeps for hot swaps.
pub(super) struct Swaps {
    server: SwapServer,
    events: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ()>,
    jobs: std::collections::BTreeMap<String, SwapJob>,
    next_id: u64,
    graph: String,
}

/// The process a swap retired, until it has exited.
pub(super) struct Retiring {
    pub child: Child,
    pub pid: u32,
    pub since: Instant,
}

impl Swaps {
    pub(super) fn new(node: &Node<ipc::Service>, graph: &str) -> Result<Self, String> {
        Ok(Self {
            server: swap_server(node, graph)?,
            events: events::events_publisher(node, graph)?,
            jobs: Default::default(),
            next_id: 1,
            graph: graph.to_owned(),
        })
    }

    /// Whether a swap of `node` is in progress.
    pub(super) fn busy(&self, node: &str) -> bool {
        self.jobs.contains_key(node)
    }

    fn event(&self, kind: &str, node: &str, detail: serde_json::Value) {
        let e = GraphEvent {
            kind: kind.to_owned(),
            node: node.to_owned(),
            at_ns: now_ns(),
            detail,
        };
        if let Err(err) = events::publish(&self.events, &e) {
            eprintln!("dexflow: cannot publish the `{kind}` event of `{node}`: {err}");
        }
    }

    /// Takes new requests from `dexflow swap`.
    pub(super) fn accept(
        &mut self,
        iox: &Node<ipc::Service>,
        nodes: &std::collections::BTreeMap<String, Supervised>,
        opts: &RunOptions,
    ) {
        while let Ok(Some(active)) = self.server.receive() {
            let parsed: Result<SwapRequest, String> = serde_json::from_slice(active.payload())
                .map_err(|e| format!("the swap request is not valid: {e}"));
            match parsed {
                Ok(request) => self.start(iox, nodes, opts, request, Some(active)),
                Err(e) => send_reply(
                    &Some(active),
                    &SwapReply {
                        done: true,
                        message: e,
                        ..Default::default()
                    },
                ),
            }
        }
    }

    /// Starts a swap, or refuses it at once.
    pub(super) fn start(
        &mut self,
        iox: &Node<ipc::Service>,
        nodes: &std::collections::BTreeMap<String, Supervised>,
        opts: &RunOptions,
        request: SwapRequest,
        reply: Option<SwapActive>,
    ) {
        let refuse = |this: &Self, message: String| {
            let r = SwapReply {
                done: true,
                message: message.clone(),
                ..Default::default()
            };
            if reply.is_none() {
                eprintln!("dexflow: --watch: {message}");
            }
            send_reply(&reply, &r);
            this.event(
                events::kind::SWAP_REFUSED,
                &request.node,
                serde_json::json!({ "reason": message, "request": request }),
            );
        };
        let name = request.node.clone();
        let Some(n) = nodes.get(&name) else {
            let known: Vec<&str> = nodes.keys().map(String::as_str).collect();
            return refuse(
                self,
                format!(
                    "graph `{}` has no node `{name}` running here (its nodes: {})",
                    self.graph,
                    known.join(", ")
                ),
            );
        };
        if n.launch.operator == crate::record::recorder::RECORDER_KIND {
            return refuse(
                self,
                format!(
                    "`{name}` is the recorder, which cannot be swapped (stop and start the graph to change the recording)"
                ),
            );
        }
        if n.launch.operator == crate::crossing::BRIDGE_KIND {
            return refuse(
                self,
                format!(
                    "`{name}` is this host's bridge to the other hosts, which cannot be swapped (it restarts by itself if it fails; Zenoh reconnects)"
                ),
            );
        }
        if self.jobs.contains_key(&name) {
            return refuse(self, format!("a swap of `{name}` is already in progress"));
        }
        if let Some(r) = &n.retiring {
            return refuse(
                self,
                format!(
                    "the previous process of `{name}` (pid {}) is still exiting; try again in a moment",
                    r.pid
                ),
            );
        }
        if n.state != supervised_state::RUNNING || n.child.is_none() || !n.ready {
            return refuse(
                self,
                format!(
                    "`{name}` is {}, not running: only a running node can be swapped",
                    supervised_state::name(n.state)
                ),
            );
        }
        if let Some(s) = request.ready_deadline_s
            && !(s.is_finite() && s > 0.0 && s <= 3600.0)
        {
            return refuse(
                self,
                format!("the ready deadline must be between 0 and 3600 s, not {s}"),
            );
        }
        // A boundary needs SWAP_MIN_SLACK_NS before the next tick, and a step besides.
        if let Some(r) = n.launch.rate_hz
            && 1e9 / r < 2.0 * crate::swap::SWAP_MIN_SLACK_NS as f64
        {
            return refuse(
                self,
                format!(
                    "`{name}` runs at {r} Hz: a node above {} Hz has no tick boundary with {} ms to spare, so it cannot be swapped while it runs",
                    1e9 / (2.0 * crate::swap::SWAP_MIN_SLACK_NS as f64),
                    crate::swap::SWAP_MIN_SLACK_NS / 1_000_000
                ),
            );
        }
        if request.exe.is_some() && request.operator.is_some() {
            return refuse(
                self,
                "give a replacement executable or an operator kind, not both".into(),
            );
        }
        let id = self.next_id;
        self.next_id += 1;
        let mut launch = n.launch.clone();
        if let Some(exe) = &request.exe {
            launch.exe = Some(exe.clone());
            launch.operator = exe.clone();
        }
        if let Some(kind) = &request.operator {
            launch.exe = None;
            launch.operator = kind.clone();
        }
        if let Some(c) = &request.config {
            launch.config = c.clone();
        }
        launch.swap = Some(StandbyLaunch {
            swap_id: id,
            cold: request.cold,
        });
        let channel = match SwapChannel::open(
            iox,
            &self.graph,
            &name,
            crate::swap::MAX_SMALL_SWAP_MESSAGE_BYTES,
        ) {
            Ok(c) => c,
            Err(e) => return refuse(self, e),
        };
        let describe_exe = launch.exe.clone();
        let kind = launch.operator.clone();
        let config = launch.config.clone();
        let node_exe = opts.node_exe.clone();
        let handle = std::thread::spawn(move || {
            let answer = match &describe_exe {
                Some(exe) => crate::catalog::describe_external(std::path::Path::new(exe), &config),
                None => {
                    crate::catalog::describe_command(&node_exe, &["node", "--kind", &kind], &config)
                }
            };
            match answer {
                Ok(Ok(d)) => Ok(d),
                Ok(Err(e)) if e.path.is_empty() => Err(format!(
                    "the replacement's config is refused: {}",
                    e.message
                )),
                Ok(Err(e)) => Err(format!(
                    "the replacement's config is refused at `{}`: {}",
                    e.path
                        .iter()
                        .map(|p| match p {
                            crate::catalog::PathSegment::Key(k) => k.clone(),
                            crate::catalog::PathSegment::Index(i) => i.to_string(),
                        })
                        .collect::<Vec<_>>()
                        .join("."),
                    e.message
                )),
                Err(e) => Err(e),
            }
        });
        let timings = SwapTimings {
            request_ns: now_ns(),
            ..Default::default()
        };
        let job = SwapJob {
            id,
            node: name.clone(),
            request,
            reply,
            stage: Stage::Describing(handle),
            launch,
            description: None,
            standby: None,
            channel,
            deadline: Instant::now() + Duration::from_secs(30),
            timings,
            old_pid: n.pid,
            new_pid: 0,
        };
        job.progress(format!(
            "swap {id} of `{name}` (pid {}): describing the replacement `{}`",
            n.pid, job.launch.operator
        ));
        self.jobs.insert(name, job);
    }

    /// Advances every swap. Runs before the supervisor looks at exited children, so an old node
    /// that exits after its GO is seen as retired, not as finished.
    pub(super) fn advance(
        &mut self,
        iox: &Node<ipc::Service>,
        nodes: &mut std::collections::BTreeMap<String, Supervised>,
        opts: &RunOptions,
        prefix: &Option<String>,
    ) {
        let names: Vec<String> = self.jobs.keys().cloned().collect();
        for name in names {
            let Some(mut job) = self.jobs.remove(&name) else {
                continue;
            };
            let Some(n) = nodes.get_mut(&name) else {
                continue;
            };
            match job.step(n, opts, prefix) {
                Outcome::Continue => {
                    self.jobs.insert(name, job);
                }
                Outcome::Committed(detail) => {
                    self.event(events::kind::SWAP_COMMITTED, &name, detail);
                    super::sweep(iox);
                }
                Outcome::Refused(reason) => {
                    if job.reply.is_none() {
                        eprintln!(
                            "dexflow: --watch: `{name}` not swapped: {reason}; it keeps running"
                        );
                    }
                    send_reply(
                        &job.reply,
                        &job.reply_with(
                            true,
                            false,
                            format!("`{name}` not swapped: {reason}; it keeps running"),
                        ),
                    );
                    self.event(
                        events::kind::SWAP_REFUSED,
                        &name,
                        serde_json::json!({
                            "swap_id": job.id,
                            "reason": reason,
                            "request": job.request,
                        }),
                    );
                }
                Outcome::RolledBack(reason) => {
                    let old_alive = n.pid == job.old_pid
                        && n.child
                            .as_mut()
                            .is_some_and(|c| matches!(c.try_wait(), Ok(None)));
                    let after = if old_alive {
                        format!("the old node (pid {}) kept running", job.old_pid)
                    } else {
                        // Whatever its restart policy says: the node must not end with a swap.
                        n.restart_after_swap = true;
                        format!(
                            "the old node (pid {}) exited during the swap and is restarted",
                            job.old_pid
                        )
                    };
                    let message = format!("`{name}` not swapped, rolled back: {reason}; {after}");
                    if job.reply.is_none() {
                        eprintln!("dexflow: --watch: {message}");
                    }
                    send_reply(&job.reply, &job.reply_with(true, false, message));
                    self.event(
                        events::kind::SWAP_ROLLED_BACK,
                        &name,
                        serde_json::json!({
                            "swap_id": job.id,
                            "reason": reason,
                            "old_pid": job.old_pid,
                            "standby_pid": job.standby.as_ref().map(|s| s.pid),
                            "request": job.request,
                            "timings": job.timings,
                        }),
                    );
                    super::sweep(iox);
                }
            }
        }
    }

    /// Calls every swap off (the graph stops): standbys are killed.
    pub(super) fn abandon(&mut self) {
        for (_, mut job) in std::mem::take(&mut self.jobs) {
            let _ = job.channel.send(&SwapMessage::Cancel { swap_id: job.id });
            if let Some(mut s) = job.standby.take() {
                signal(s.pid, libc::SIGKILL);
                let _ = s.child.wait();
            }
            send_reply(
                &job.reply,
                &job.reply_with(true, false, "the graph is stopping; swap called off".into()),
            );
        }
    }
}

enum Outcome {
    Continue,
    Committed(serde_json::Value),
    Refused(String),
    RolledBack(String),
}

fn send_reply(reply: &Option<SwapActive>, r: &SwapReply) {
    let Some(active) = reply else {
        return;
    };
    let Ok(bytes) = serde_json::to_vec(r) else {
        return;
    };
    if let Ok(sample) = active.loan_slice_uninit(bytes.len()) {
        let _ = sample.write_from_slice(&bytes).send();
    }
}

impl SwapJob {
    fn reply_with(&self, done: bool, ok: bool, message: String) -> SwapReply {
        SwapReply {
            swap_id: self.id,
            done,
            ok,
            message,
            old_pid: self.old_pid,
            new_pid: self.new_pid,
            timings: self.timings,
        }
    }

    fn progress(&self, message: String) {
        send_reply(&self.reply, &self.reply_with(false, false, message));
    }

    /// Calls the swap off. The old node alone decides: once it has the order, it answers the
    /// cancel with ABORT, or it has just said GO (then the swap commits after all). The standby
    /// is stopped only after the old node's ABORT, or when the old node never got the order.
    fn roll_back(&mut self, reason: String) -> Outcome {
        let _ = self.channel.send(&SwapMessage::Cancel { swap_id: self.id });
        if self.standby.is_none() {
            return Outcome::RolledBack(reason);
        }
        let ordered = matches!(self.stage, Stage::HandingOver);
        self.stage = Stage::RollingBack {
            reason,
            since: Instant::now(),
            stopped: false,
        };
        if !ordered {
            self.stop_standby();
        }
        Outcome::Continue
    }

    /// SIGTERM to a standby still running (never to a reaped pid).
    fn stop_standby(&mut self) {
        if let Some(s) = self.standby.as_mut()
            && matches!(s.child.try_wait(), Ok(None))
        {
            signal(s.pid, libc::SIGTERM);
        }
        if let Stage::RollingBack { stopped, .. } = &mut self.stage {
            *stopped = true;
        }
    }

    fn standby_exit(&mut self) -> Option<i32> {
        let s = self.standby.as_mut()?;
        match s.child.try_wait() {
            Ok(Some(status)) => Some(exit_code(status)),
            _ => None,
        }
    }

    fn standby_tail(&self) -> String {
        self.standby
            .as_ref()
            .map(|s| super::tail_text(&s.tail, "the replacement's"))
            .unwrap_or_default()
    }

    fn step(&mut self, n: &mut Supervised, opts: &RunOptions, prefix: &Option<String>) -> Outcome {
        // Drain the channel first: an old node that said GO exits right after. (Reading while
        // the standby starts also connects to its messages early.)
        if matches!(self.stage, Stage::HandingOver | Stage::Starting)
            && let Some(outcome) = self.read_channel(n)
        {
            return outcome;
        }
        // The standby runs as the node: the old node said GO (the supervisor may not have seen
        // the message: an old node that exits at once takes its channel segment with it).
        if matches!(self.stage, Stage::HandingOver)
            && self
                .standby
                .as_ref()
                .is_some_and(|s| n.standby_running == Some(s.pid))
        {
            self.timings.committed_ns = now_ns();
            return self.commit(n, None);
        }
        // The old node died during the swap: the swap is off, and the supervisor then handles
        // the exit by the node's restart policy. An old node that exited cleanly during the
        // handover has said GO: wait for the standby's first statistics (or its end).
        let old_exit = match n.child.as_mut() {
            None => Some(-1),
            Some(c) => match c.try_wait() {
                Ok(None) => None,
                Ok(Some(st)) => Some(exit_code(st)),
                Err(_) => Some(-1),
            },
        };
        let handed_over = matches!(self.stage, Stage::HandingOver) && old_exit == Some(0);
        if (old_exit.is_some() || n.pid != self.old_pid)
            && !handed_over
            && !matches!(self.stage, Stage::RollingBack { .. })
        {
            n.state = supervised_state::RUNNING;
            return self.roll_back(format!(
                "the running node (pid {}) exited during the swap",
                self.old_pid
            ));
        }
        match &mut self.stage {
            Stage::Describing(handle) => {
                if !handle.is_finished() {
                    if Instant::now() > self.deadline {
                        // The thread ends with its subprocess; its answer is not waited for.
                        return Outcome::Refused(format!(
                            "the replacement `{}` did not describe itself within 30 s",
                            self.launch.operator
                        ));
                    }
                    return Outcome::Continue;
                }
                let Stage::Describing(handle) = std::mem::replace(&mut self.stage, Stage::Starting)
                else {
                    unreachable!()
                };
                let described = handle
                    .join()
                    .unwrap_or_else(|_| Err("describing the replacement panicked".into()));
                let d = match described {
                    Ok(d) => d,
                    Err(e) => return Outcome::Refused(e),
                };
                let connected: Vec<&str> = n.launch.inputs.keys().map(String::as_str).collect();
                let mut problems = crate::swap::check_ports(&n.description, &d, &connected);
                if d.state_version != n.description.state_version && !self.request.cold {
                    problems.push(format!(
                        "state version: the running `{}` has STATE_VERSION {}, the replacement `{}` has {}; its state cannot be thawed (swap with --cold to start it without the state)",
                        n.launch.operator,
                        n.description.state_version,
                        self.launch.operator,
                        d.state_version
                    ));
                }
                if !problems.is_empty() {
                    return Outcome::Refused(format!(
                        "the replacement `{}` does not fit the running `{}` (pid {}):\n  {}",
                        self.launch.operator,
                        n.launch.operator,
                        n.pid,
                        problems.join("\n  ")
                    ));
                }
                self.timings.checked_ns = now_ns();
                self.description = Some(d);
                let relay = format!("{} (swap {})", self.node, self.id);
                let tail = Arc::new(Mutex::new(std::collections::VecDeque::new()));
                match spawn_process(&self.launch, opts, prefix, &relay, &tail) {
                    Ok(child) => {
                        let pid = child.id();
                        self.new_pid = pid;
                        self.standby = Some(Standby { child, pid, tail });
                    }
                    Err(e) => return Outcome::Refused(e),
                }
                self.timings.spawned_ns = now_ns();
                let ready_s = self
                    .request
                    .ready_deadline_s
                    .unwrap_or(self.launch.ready_timeout_s);
                self.deadline =
                    Instant::now() + Duration::from_secs_f64(ready_s.clamp(0.1, 3600.0));
                n.state = supervised_state::SWAPPING;
                self.progress(format!(
                    "ports, types and state version match; standby pid {} starting (ready within {ready_s} s)",
                    self.standby.as_ref().map_or(0, |s| s.pid)
                ));
                Outcome::Continue
            }
            Stage::Starting => {
                let pid = self.standby.as_ref().map_or(0, |s| s.pid);
                if let Some(code) = self.standby_exit() {
                    n.state = supervised_state::RUNNING;
                    return Outcome::RolledBack(format!(
                        "the replacement (pid {pid}) {} before it was ready{}",
                        describe_exit(code),
                        self.standby_tail()
                    ));
                }
                if n.standby_ready == Some(pid) {
                    self.timings.ready_ns = now_ns();
                    self.stage = Stage::HandingOver;
                    // An old node defers its handover for up to SWAP_MAX_DEFER_TICKS ticks.
                    let period_s = n.launch.rate_hz.map_or(0.0, |r| 1.0 / r);
                    let defer = crate::swap::SWAP_MAX_DEFER_TICKS as f64 * period_s;
                    self.deadline = Instant::now() + Duration::from_secs_f64(3.0 + 1.5 * defer);
                    self.progress(format!(
                        "standby pid {pid} ready after {:.0} ms; handing over at the next tick boundary",
                        (self.timings.ready_ns - self.timings.spawned_ns) as f64 / 1e6
                    ));
                    self.order();
                    return Outcome::Continue;
                }
                if Instant::now() > self.deadline {
                    n.state = supervised_state::RUNNING;
                    let why = format!(
                        "the replacement (pid {pid}) was not ready within its deadline{}",
                        self.standby_tail()
                    );
                    return self.roll_back(why);
                }
                Outcome::Continue
            }
            Stage::HandingOver => {
                let pid = self.standby.as_ref().map_or(0, |s| s.pid);
                if let Some(code) = self.standby_exit() {
                    n.state = supervised_state::RUNNING;
                    return self.roll_back(format!(
                        "the replacement (pid {pid}) {} during the handover{}",
                        describe_exit(code),
                        self.standby_tail()
                    ));
                }
                if Instant::now() > self.deadline {
                    n.state = supervised_state::RUNNING;
                    return self.roll_back(format!(
                        "the running node (pid {}) did not hand over in time",
                        self.old_pid
                    ));
                }
                self.order();
                Outcome::Continue
            }
            Stage::RollingBack {
                reason,
                since,
                stopped,
            } => {
                let (reason, since, stopped) = (reason.clone(), *since, *stopped);
                if n.state == supervised_state::SWAPPING {
                    n.state = supervised_state::RUNNING;
                }
                // The old node's answer: GO after all (it read the acceptance first), or ABORT.
                let pid = self.standby.as_ref().map_or(0, |s| s.pid);
                if let Some(outcome) = self.read_channel(n) {
                    return outcome;
                }
                if n.standby_running == Some(pid) && self.standby_exit().is_none() {
                    self.timings.committed_ns = now_ns();
                    return self.commit(n, None);
                }
                if self.standby_exit().is_some() {
                    return Outcome::RolledBack(reason);
                }
                // No answer: the old node is gone or stuck. Stop the standby, then kill it.
                if !stopped && since.elapsed() > Duration::from_secs(3) {
                    self.stop_standby();
                }
                if since.elapsed() > Duration::from_secs(6)
                    && let Some(s) = self.standby.as_mut()
                {
                    let _ = s.child.kill();
                    let _ = s.child.wait();
                    return Outcome::RolledBack(reason);
                }
                Outcome::Continue
            }
        }
    }

    /// Reads the old node's answer: GO (or the standby's TOOK_OVER) commits while the standby
    /// lives; ABORT rolls back, or, once rolling back, lets the standby be stopped.
    fn read_channel(&mut self, n: &mut Supervised) -> Option<Outcome> {
        let rolling_back = matches!(self.stage, Stage::RollingBack { .. });
        let standby_pid = self.standby.as_ref().map(|s| s.pid);
        loop {
            match self.channel.receive() {
                Ok(Some((
                    from,
                    SwapMessage::Go {
                        swap_id,
                        boundary_ns,
                        next_tick_ns,
                        state_bytes,
                        steps,
                    }
                    | SwapMessage::TookOver {
                        swap_id,
                        boundary_ns,
                        next_tick_ns,
                        state_bytes,
                        steps,
                    },
                ))) if (from == self.old_pid || Some(from) == standby_pid)
                    && swap_id == self.id
                    && self.standby_exit().is_none() =>
                {
                    self.timings.boundary_ns = boundary_ns;
                    self.timings.next_tick_ns = next_tick_ns.unwrap_or(0);
                    self.timings.committed_ns = now_ns();
                    return Some(self.commit(n, Some((state_bytes, steps))));
                }
                Ok(Some((from, SwapMessage::Abort { swap_id, reason })))
                    if from == self.old_pid && swap_id == self.id =>
                {
                    if rolling_back {
                        self.stop_standby();
                    } else {
                        n.state = supervised_state::RUNNING;
                        // The old node has decided: the standby can go now.
                        let outcome = self.roll_back(reason);
                        self.stop_standby();
                        return Some(outcome);
                    }
                }
                Ok(Some(_)) => {}
                Ok(None) => return None,
                Err(e) => {
                    eprintln!("dexflow: swap of `{}`: {e}", self.node);
                    return None;
                }
            }
        }
    }

    /// Sends (again) the order to the old node; it may subscribe late or skip a boundary.
    fn order(&mut self) {
        let standby_pid = self.standby.as_ref().map_or(0, |s| s.pid);
        let _ = self.channel.send(&SwapMessage::Order {
            swap_id: self.id,
            old_pid: self.old_pid,
            standby_pid,
            cold: self.request.cold,
        });
    }

    fn commit(&mut self, n: &mut Supervised, handed: Option<(u64, u64)>) -> Outcome {
        let Some(standby) = self.standby.take() else {
            return Outcome::RolledBack("no standby".into());
        };
        let old_operator = n.launch.operator.clone();
        let old_config = n.launch.config.clone();
        if let Some(old) = n.child.take() {
            n.retiring = Some(super::Retiring {
                child: old,
                pid: self.old_pid,
                since: Instant::now(),
            });
        }
        n.child = Some(standby.child);
        n.pid = standby.pid;
        n.tail = standby.tail;
        let mut launch = self.launch.clone();
        launch.swap = None;
        n.launch = launch;
        if let Some(d) = self.description.take() {
            n.description = d;
        }
        n.swaps += 1;
        n.state = supervised_state::RUNNING;
        n.ready = true;
        n.standby_ready = None;
        n.standby_running = None;
        n.started = Instant::now();
        n.last_stats = None;
        let t = self.timings;
        let ms = |a: u64, b: u64| {
            if a == 0 || b == 0 {
                f64::NAN
            } else {
                b.saturating_sub(a) as f64 / 1e6
            }
        };
        let (state_bytes, steps) = handed.unwrap_or_default();
        let message = match handed {
            Some(_) => format!(
                "`{}` swapped: pid {} -> {}, handed over after step {steps} ({state_bytes} bytes of state{}); request to boundary {:.1} ms (standby ready after {:.0} ms)",
                self.node,
                self.old_pid,
                standby.pid,
                if self.request.cold { ", cold" } else { "" },
                ms(t.request_ns, t.boundary_ns),
                ms(t.spawned_ns, t.ready_ns),
            ),
            None => format!(
                "`{}` swapped: pid {} -> {} (seen from its statistics); request to commit {:.1} ms",
                self.node,
                self.old_pid,
                standby.pid,
                ms(t.request_ns, t.committed_ns),
            ),
        };
        if self.reply.is_none() {
            eprintln!("dexflow: --watch: {message}");
        }
        let reply = self.reply_with(true, true, message);
        send_reply(&self.reply, &reply);
        Outcome::Committed(serde_json::json!({
            "swap_id": self.id,
            "old_pid": self.old_pid,
            "new_pid": reply.new_pid,
            "old_operator": old_operator,
            "new_operator": n.launch.operator,
            "old_config": old_config,
            "new_config": n.launch.config,
            "config_file": self.request.config_file,
            "cold": self.request.cold,
            "origin": self.request.origin,
            "state_bytes": state_bytes,
            "steps": steps,
            "timings": t,
        }))
    }
}
