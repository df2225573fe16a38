//! The supervisor: spawns one process per node, watches them, restarts by policy with backoff,
//! sweeps dead iceoryx2 nodes, answers control requests, and on SIGINT / SIGTERM stops every
//! child and leaves nothing behind in shared memory. It is off the data path.

use core::sync::atomic::Ordering;
use core::time::Duration;
use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use dexflow_schemas::FrameName;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::control::{self, ControlResponse, MAX_NODES, NodeStatus, command, supervised_state};
use crate::graph::{CheckedGraph, RestartPolicy};
use crate::launch::{LAUNCH_ENV, NodeLaunch, PREFIX_ENV};
use crate::node_main::{
    STOP, iceoryx_config, install_stop_handlers, quiet_iceoryx, remove_domain_counter_if_unused,
};
use crate::stats::NodeStats;

mod swap_job;
pub use swap_job::{MAX_SWAP_REQUEST_BYTES, request_swap, swap_request_factory};
use swap_job::{Retiring, Swaps};

/// Lines of a child's output kept to explain a failure.
const TAIL_LINES: usize = 20;

/// Options of `dexflow run`.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Only the nodes placed on this host (all nodes when `None`).
    pub host: Option<String>,
    /// Stop after this long (tests, benchmarks); run until a signal when `None`.
    pub duration: Option<Duration>,
    /// The executable that runs built-in operators as `EXE node` (normally the `dexflow` binary).
    pub node_exe: std::path::PathBuf,
    /// Print one line per node state change.
    pub verbose: bool,
    /// Nodes not to start (their streams come from elsewhere, e.g. `dexflow replay`).
    pub exclude: std::collections::BTreeSet<String>,
    /// Have every node publish its full histograms (`dexflow bench GRAPH`).
    pub bench: bool,
    /// Swap a node when its executable or config file changes on disk (`dexflow run --watch`).
    pub watch: bool,
    /// With `host`: the bridge's Zenoh endpoints, in place of the graph file's `bridge:` of that
    /// host (`dexflow run --listen / --connect`).
    pub endpoints: Option<crate::graph::BridgeSpec>,
}

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A node did not become ready.
    #[error("node `{node}` did not become ready: {why}")]
    NotReady {
        /// Node id.
        node: String,
        /// Why, with the end of its output.
        why: String,
    },
    /// A node exited more often than its restart limit allows, or with restart `never`.
    #[error("node `{node}` {why}")]
    NodeFailed {
        /// Node id.
        node: String,
        /// What happened.
        why: String,
    },
    /// The graph has no nodes on the chosen host.
    #[error("no node of graph `{graph}` is placed on host `{host}`")]
    NothingToRun {
        /// Graph.
        graph: String,
        /// Host.
        host: String,
    },
    /// iceoryx2 or the OS refused something.
    #[error("{0}")]
    System(String),
}

/// Summary of a finished run.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// Last statistics of every node.
    pub stats: BTreeMap<String, NodeStats>,
    /// Restarts per node.
    pub restarts: BTreeMap<String, u32>,
}

struct Supervised {
    launch: NodeLaunch,
    child: Option<Child>,
    pid: u32,
    state: u32,
    restarts: u32,
    consecutive: u32,
    last_exit: i32,
    restart_at: Option<Instant>,
    started: Instant,
    ready: bool,
    /// Killed for not becoming ready in time (the kill is sent once).
    killed_unready: bool,
    tail: Arc<Mutex<VecDeque<String>>>,
    stats: Subscriber<ipc::Service, NodeStats, ()>,
    last_stats: Option<NodeStats>,
    /// The ports the running operator declares (replaced by a hot swap).
    description: crate::catalog::OperatorDescription,
    /// Hot swaps committed.
    swaps: u32,
    /// The process a hot swap replaced, until it has exited.
    retiring: Option<Retiring>,
    /// A standby of this node that has published its first heartbeat.
    standby_ready: Option<u32>,
    /// A standby of this node that has taken over (its statistics say running).
    standby_running: Option<u32>,
    /// A swap was rolled back after the old process exited: restart it whatever the policy.
    restart_after_swap: bool,
}

fn relay(
    name: String,
    stream: impl std::io::Read + Send + 'static,
    tail: Arc<Mutex<VecDeque<String>>>,
    to_stderr: bool,
) {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            if to_stderr {
                eprintln!("[{name}] {line}");
            } else {
                println!("[{name}] {line}");
            }
            if let Ok(mut t) = tail.lock() {
                if t.len() == TAIL_LINES {
                    t.pop_front();
                }
                t.push_back(line);
            }
        }
    });
}

fn exit_code(status: std::process::ExitStatus) -> i32 {
    use std::os::unix::process::ExitStatusExt;
    status
        .code()
        .unwrap_or_else(|| -status.signal().unwrap_or(0))
}

fn describe_exit(code: i32) -> String {
    if code < 0 {
        format!("was killed by signal {}", -code)
    } else {
        format!("exited with code {code}")
    }
}

/// The last lines a child printed, for an error message (`whose`: "its", "the replacement's").
fn tail_text(tail: &Arc<Mutex<VecDeque<String>>>, whose: &str) -> String {
    // The relay threads may still be reading the last lines of a child that just exited.
    std::thread::sleep(Duration::from_millis(50));
    let t = tail
        .lock()
        .map(|t| t.iter().cloned().collect::<Vec<_>>())
        .unwrap_or_default();
    if t.is_empty() {
        String::new()
    } else {
        format!("; {whose} last output:\n  {}", t.join("\n  "))
    }
}

/// Starts one node process for `launch`, relaying its output under `relay_name` into `tail`.
fn spawn_process(
    launch: &NodeLaunch,
    opts: &RunOptions,
    prefix: &Option<String>,
    relay_name: &str,
    tail: &Arc<Mutex<VecDeque<String>>>,
) -> Result<Child, String> {
    let json = serde_json::to_string(launch).map_err(|e| e.to_string())?;
    let mut cmd = match &launch.exe {
        Some(exe) => Command::new(exe),
        None => {
            let mut c = Command::new(&opts.node_exe);
            c.arg("node");
            c
        }
    };
    cmd.env(LAUNCH_ENV, json)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    if let Some(p) = prefix {
        cmd.env(PREFIX_ENV, p);
    }
    let mut child = cmd.spawn().map_err(|e| {
        format!(
            "cannot start `{}`: {e}",
            launch
                .exe
                .clone()
                .unwrap_or_else(|| opts.node_exe.display().to_string())
        )
    })?;
    if let Ok(mut t) = tail.lock() {
        t.clear();
    }
    if let Some(out) = child.stdout.take() {
        relay(relay_name.to_owned(), out, tail.clone(), false);
    }
    if let Some(err) = child.stderr.take() {
        relay(relay_name.to_owned(), err, tail.clone(), true);
    }
    Ok(child)
}

impl Supervised {
    fn spawn(&mut self, opts: &RunOptions, prefix: &Option<String>) -> Result<(), RunError> {
        let child = spawn_process(&self.launch, opts, prefix, &self.launch.node, &self.tail)
            .map_err(|why| RunError::NotReady {
                node: self.launch.node.clone(),
                why,
            })?;
        self.pid = child.id();
        self.child = Some(child);
        self.state = supervised_state::STARTING;
        self.started = Instant::now();
        self.ready = false;
        self.killed_unready = false;
        self.restart_at = None;
        Ok(())
    }

    fn tail_text(&self) -> String {
        tail_text(&self.tail, "its")
    }

    fn poll_stats(&mut self) {
        while let Ok(Some(s)) = self.stats.receive() {
            let s = *s.payload();
            if s.state == crate::stats::node_state::STANDBY {
                self.standby_ready = Some(s.pid);
                continue;
            }
            if s.pid != self.pid && s.state == crate::stats::node_state::RUNNING {
                self.standby_running = Some(s.pid);
                continue;
            }
            if s.pid == self.pid && self.pid != 0 {
                self.ready = true;
                if self.state == supervised_state::STARTING {
                    self.state = supervised_state::RUNNING;
                }
                self.last_stats = Some(s);
            }
        }
    }

    fn status(&self) -> NodeStatus {
        NodeStatus {
            name: FrameName::new(&self.launch.node),
            operator: FrameName::new(&self.launch.operator),
            pid: if self.child.is_some() { self.pid } else { 0 },
            state: self.state,
            restarts: self.restarts,
            last_exit: self.last_exit,
        }
    }
}

/// Removes what dead iceoryx2 nodes left behind. Serialised here: only the supervisor sweeps.
fn sweep(node: &Node<ipc::Service>) {
    let _ = node.try_cleanup_dead_nodes();
}

fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: plain syscall on a child pid we own.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

/// Runs a checked graph until a signal, a stop request, `opts.duration`, or a failure.
pub fn run(graph: &CheckedGraph, opts: &RunOptions) -> Result<RunSummary, RunError> {
    install_stop_handlers();
    quiet_iceoryx();
    let config = iceoryx_config();
    let prefix = std::env::var(PREFIX_ENV).ok();
    let name = &graph.spec.graph;
    let sys = |e: &dyn core::fmt::Debug| RunError::System(format!("{e:?}"));
    let node = NodeBuilder::new()
        .name(&NodeName::new(&format!("{name}/supervisor")).map_err(|e| sys(&e))?)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| sys(&e))?;
    sweep(&node);

    let mut launches =
        crate::launch::plan_for(graph, opts.host.as_deref(), opts.endpoints.as_ref());
    launches.retain(|id, _| !opts.exclude.contains(id));
    for l in launches.values_mut() {
        l.bench = opts.bench;
    }
    if let Some(h) = &opts.host
        && !graph.nodes.values().any(|n| &n.host == h)
    {
        return Err(RunError::NothingToRun {
            graph: name.clone(),
            host: h.clone(),
        });
    }
    let control = control::control_port_factory(&node, name).map_err(RunError::System)?;
    let server = control.server_builder().create().map_err(|e| sys(&e))?;
    let mut swaps = Swaps::new(&node, name).map_err(RunError::System)?;

    let mut nodes: BTreeMap<String, Supervised> = BTreeMap::new();
    for (id, launch) in launches {
        let stats = crate::stats::open_stats_service(&node, name, &id)
            .map_err(RunError::System)?
            .subscriber_builder()
            .create()
            .map_err(|e| sys(&e))?;
        let description = graph
            .nodes
            .get(&id)
            .map(|c| c.description.clone())
            .unwrap_or_default();
        nodes.insert(
            id,
            Supervised {
                launch,
                child: None,
                pid: 0,
                state: supervised_state::STARTING,
                restarts: 0,
                consecutive: 0,
                last_exit: 0,
                restart_at: None,
                started: Instant::now(),
                ready: false,
                killed_unready: false,
                tail: Arc::new(Mutex::new(VecDeque::new())),
                stats,
                last_stats: None,
                description,
                swaps: 0,
                retiring: None,
                standby_ready: None,
                standby_running: None,
                restart_after_swap: false,
            },
        );
    }

    let result = supervise(&node, &server, &mut swaps, &mut nodes, opts, &prefix, name);
    swaps.abandon();
    shutdown(&node, &mut nodes);
    let summary = RunSummary {
        stats: nodes
            .iter()
            .filter_map(|(k, n)| n.last_stats.map(|s| (k.clone(), s)))
            .collect(),
        restarts: nodes.iter().map(|(k, n)| (k.clone(), n.restarts)).collect(),
    };
    drop(server);
    drop(swaps);
    drop(control);
    drop(nodes);
    sweep(&node);
    drop(node);
    remove_domain_counter_if_unused(&config);
    result.map(|()| summary)
}

type ControlServer =
    iceoryx2::port::server::Server<ipc::Service, control::ControlRequest, (), ControlResponse, ()>;

fn supervise(
    node: &Node<ipc::Service>,
    server: &ControlServer,
    swaps: &mut Swaps,
    nodes: &mut BTreeMap<String, Supervised>,
    opts: &RunOptions,
    prefix: &Option<String>,
    graph: &str,
) -> Result<(), RunError> {
    for n in nodes.values_mut() {
        n.spawn(opts, prefix)?;
    }
    // Readiness: every node must publish its first statistics within its ready timeout.
    loop {
        if STOP.load(Ordering::Relaxed) {
            return Ok(());
        }
        let mut all = true;
        for n in nodes.values_mut() {
            n.poll_stats();
            if n.ready {
                continue;
            }
            all = false;
            if let Some(status) = n.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                let code = exit_code(status);
                n.child = None;
                return Err(RunError::NotReady {
                    node: n.launch.node.clone(),
                    why: format!("it {}{}", describe_exit(code), n.tail_text()),
                });
            }
            if n.started.elapsed().as_secs_f64() > n.launch.ready_timeout_s {
                return Err(RunError::NotReady {
                    node: n.launch.node.clone(),
                    why: format!(
                        "no heartbeat within {} s (ready_timeout_s){}",
                        n.launch.ready_timeout_s,
                        n.tail_text()
                    ),
                });
            }
        }
        if answer_control(server, nodes, graph) {
            return Ok(());
        }
        if all {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    if opts.verbose {
        eprintln!(
            "dexflow: graph `{graph}` running with {} nodes",
            nodes.len()
        );
    }
    let started = Instant::now();
    let mut watch = opts.watch.then(|| Watch::new(nodes));
    loop {
        if STOP.load(Ordering::Relaxed) {
            return Ok(());
        }
        if let Some(w) = watch.as_mut() {
            w.poll(node, swaps, nodes, opts);
        }
        if opts.duration.is_some_and(|d| started.elapsed() >= d) {
            return Ok(());
        }
        if answer_control(server, nodes, graph) {
            return Ok(());
        }
        swaps.accept(node, nodes, opts);
        for n in nodes.values_mut() {
            n.poll_stats();
        }
        // Swap reports are read before exits: an old node exits right after its GO.
        swaps.advance(node, nodes, opts, prefix);
        let mut exited = false;
        for n in nodes.values_mut() {
            if let Some(r) = n.retiring.as_mut() {
                match r.child.try_wait() {
                    Ok(Some(status)) => {
                        let code = exit_code(status);
                        if code != 0 {
                            eprintln!(
                                "dexflow: the retired process of `{}` (pid {}) {}",
                                n.launch.node,
                                r.pid,
                                describe_exit(code)
                            );
                        }
                        n.retiring = None;
                        exited = true;
                    }
                    Ok(None) if r.since.elapsed() > Duration::from_secs(5) => {
                        eprintln!(
                            "dexflow: the retired process of `{}` (pid {}) did not exit within 5 s of its handover; killing it",
                            n.launch.node, r.pid
                        );
                        let _ = r.child.kill();
                    }
                    _ => {}
                }
            }
        }
        for n in nodes.values_mut() {
            n.poll_stats();
            // A restarted node is held to its ready timeout like a first start: one that hangs
            // is killed, and its exit goes through the restart policy below.
            if n.state == supervised_state::STARTING
                && !n.ready
                && !n.killed_unready
                && n.child.is_some()
                && n.started.elapsed().as_secs_f64() > n.launch.ready_timeout_s
            {
                n.killed_unready = true;
                eprintln!(
                    "dexflow: node `{}` did not become ready within {} s of its restart; killing it",
                    n.launch.node, n.launch.ready_timeout_s
                );
                signal(n.pid, libc::SIGKILL);
            }
            // A node being swapped is the swap's to judge: an exit after GO is a retirement,
            // one before it rolls the swap back first (std keeps the status for later).
            if swaps.busy(&n.launch.node) {
                continue;
            }
            if let Some(status) = n.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                exited = true;
                let code = exit_code(status);
                n.child = None;
                n.last_exit = code;
                let restart = match n.launch.restart.policy {
                    RestartPolicy::Never => false,
                    RestartPolicy::OnFailure => code != 0,
                    RestartPolicy::Always => true,
                } || std::mem::take(&mut n.restart_after_swap);
                if !restart {
                    n.state = supervised_state::EXITED;
                    if code != 0 {
                        return Err(RunError::NodeFailed {
                            node: n.launch.node.clone(),
                            why: format!(
                                "{} and its restart policy is `never`{}",
                                describe_exit(code),
                                n.tail_text()
                            ),
                        });
                    }
                    eprintln!("dexflow: node `{}` finished", n.launch.node);
                    continue;
                }
                if n.restarts >= n.launch.restart.max_restarts {
                    return Err(RunError::NodeFailed {
                        node: n.launch.node.clone(),
                        why: format!(
                            "{} after {} restarts (max_restarts {}){}",
                            describe_exit(code),
                            n.restarts,
                            n.launch.restart.max_restarts,
                            n.tail_text()
                        ),
                    });
                }
                // A node that ran a while before failing starts its backoff afresh.
                if n.started.elapsed() > Duration::from_secs(10) {
                    n.consecutive = 0;
                }
                let backoff = (n.launch.restart.backoff_ms << n.consecutive.min(16))
                    .min(n.launch.restart.max_backoff_ms);
                n.consecutive += 1;
                n.state = supervised_state::RESTARTING;
                n.restart_at = Some(Instant::now() + Duration::from_millis(backoff));
                eprintln!(
                    "dexflow: node `{}` {}; restarting in {backoff} ms",
                    n.launch.node,
                    describe_exit(code)
                );
            }
        }
        if exited {
            sweep(node);
        }
        if nodes.values().all(|n| n.state == supervised_state::EXITED) {
            return Ok(());
        }
        for n in nodes.values_mut() {
            if n.restart_at.is_some_and(|t| Instant::now() >= t) {
                n.restarts += 1;
                n.spawn(opts, prefix)?;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Answers pending control requests; returns true when a stop was requested.
fn answer_control(
    server: &ControlServer,
    nodes: &BTreeMap<String, Supervised>,
    graph: &str,
) -> bool {
    let mut stop = false;
    while let Ok(Some(req)) = server.receive() {
        if req.payload().command == command::STOP {
            stop = true;
        }
        let mut resp: ControlResponse = dexflow_schemas::zeroed();
        resp.graph = FrameName::new(graph);
        resp.supervisor_pid = std::process::id();
        for (slot, n) in resp.nodes.iter_mut().zip(nodes.values()).take(MAX_NODES) {
            *slot = n.status();
        }
        resp.count = nodes.len().min(MAX_NODES) as u32;
        let _ = req.send_copy(resp);
    }
    stop
}

fn shutdown(node: &Node<ipc::Service>, nodes: &mut BTreeMap<String, Supervised>) {
    // The recorder goes last, so it keeps what the others sent until they stopped, and it gets
    // longer: it may have a queue of samples to write.
    for n in nodes.values_mut() {
        if let Some(mut r) = n.retiring.take() {
            signal(r.pid, libc::SIGTERM);
            let deadline = Instant::now() + Duration::from_secs(3);
            while matches!(r.child.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = r.child.kill();
            let _ = r.child.wait();
        }
    }
    let is_recorder = |n: &Supervised| n.launch.operator == crate::record::recorder::RECORDER_KIND;
    stop_some(nodes, |n| !is_recorder(n), Duration::from_secs(3));
    stop_some(nodes, is_recorder, Duration::from_secs(60));
    sweep(node);
}

fn stop_some(
    nodes: &mut BTreeMap<String, Supervised>,
    which: impl Fn(&Supervised) -> bool,
    grace: Duration,
) {
    for n in nodes.values_mut().filter(|n| which(n)) {
        if n.child.is_some() {
            n.state = supervised_state::STOPPING;
            signal(n.pid, libc::SIGTERM);
        }
    }
    let deadline = Instant::now() + grace;
    loop {
        let mut alive = false;
        for n in nodes.values_mut().filter(|n| which(n)) {
            if let Some(c) = n.child.as_mut() {
                match c.try_wait() {
                    Ok(Some(_)) | Err(_) => {
                        n.poll_stats();
                        n.child = None;
                    }
                    Ok(None) => alive = true,
                }
            }
        }
        if !alive {
            break;
        }
        if Instant::now() > deadline {
            for n in nodes.values_mut().filter(|n| which(n)) {
                if let Some(mut c) = n.child.take() {
                    eprintln!(
                        "dexflow: node `{}` did not stop within {} s; killing it",
                        n.launch.node,
                        grace.as_secs()
                    );
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// `dexflow run --watch`: the executables and config files of the nodes, polled every 250 ms; a
/// settled change becomes a swap request like `dexflow swap`'s (same checks, same rollback).
struct Watch {
    files: crate::watch::FileWatch,
    next: Instant,
    /// Changes that came while their node was being swapped, applied after (the latest only).
    waiting: BTreeMap<String, crate::swap::SwapRequest>,
}

impl Watch {
    fn new(nodes: &BTreeMap<String, Supervised>) -> Self {
        use crate::watch::Watched;
        let mut files = crate::watch::FileWatch::new();
        let mut listed = Vec::new();
        for (id, n) in nodes {
            if n.launch.operator == crate::record::recorder::RECORDER_KIND
                || n.launch.operator == crate::crossing::BRIDGE_KIND
            {
                continue;
            }
            if let Some(exe) = &n.launch.exe {
                files.add(id, std::path::Path::new(exe), Watched::Executable);
                listed.push(exe.clone());
            }
            if let Some(c) = &n.launch.config_file {
                files.add(id, std::path::Path::new(c), Watched::Config);
                listed.push(c.clone());
            }
        }
        if listed.is_empty() {
            eprintln!(
                "dexflow: --watch: no node has an `exe:` or a `config_file:`; nothing to watch"
            );
        } else {
            eprintln!("dexflow: --watch: watching {}", listed.join(", "));
        }
        Self {
            files,
            next: Instant::now(),
            waiting: BTreeMap::new(),
        }
    }

    fn poll(
        &mut self,
        iox: &Node<ipc::Service>,
        swaps: &mut Swaps,
        nodes: &BTreeMap<String, Supervised>,
        opts: &RunOptions,
    ) {
        if Instant::now() < self.next {
            return;
        }
        self.next = Instant::now() + Duration::from_millis(250);
        for c in self.files.poll() {
            let mut request = crate::swap::SwapRequest {
                node: c.key.clone(),
                origin: "watch".into(),
                ..Default::default()
            };
            match c.what {
                crate::watch::Watched::Executable => {
                    request.exe = Some(c.path.display().to_string());
                }
                crate::watch::Watched::Config => match crate::swap::read_config_file(&c.path) {
                    Ok(v) => {
                        request.config = Some(v);
                        request.config_file = Some(c.path.display().to_string());
                    }
                    Err(e) => {
                        eprintln!(
                            "dexflow: --watch: {e}; `{}` not swapped, it keeps running",
                            c.key
                        );
                        continue;
                    }
                },
            }
            // A node with both files keeps the other one as it is now.
            if let Some(old) = self.waiting.remove(&c.key) {
                request.exe = request.exe.or(old.exe);
                if request.config.is_none() {
                    request.config = old.config;
                    request.config_file = old.config_file;
                }
            }
            eprintln!(
                "dexflow: --watch: {} changed; swapping `{}`",
                c.path.display(),
                c.key
            );
            self.waiting.insert(c.key, request);
        }
        let ready: Vec<String> = self
            .waiting
            .keys()
            // A node restarting or starting gets its change once it runs again.
            .filter(|k| {
                !swaps.busy(k)
                    && nodes.get(*k).is_some_and(|n| {
                        n.retiring.is_none()
                            && n.ready
                            && n.child.is_some()
                            && n.state == control::supervised_state::RUNNING
                    })
            })
            .cloned()
            .collect();
        for k in ready {
            if let Some(r) = self.waiting.remove(&k) {
                swaps.start(iox, nodes, opts, r, None);
            }
        }
    }
}
