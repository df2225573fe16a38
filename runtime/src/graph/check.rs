//! Semantic checks of a loaded graph against the operator catalog: names, operators and their
//! configs, ports and edges, message types, trigger cycles, rates and deadlines, RT settings and
//! hosts. Every error is reported, each at the position it concerns.
//!
//! The checks run on partial graphs too (see [`load_str_partial`]), so that one run reports the
//! loader's errors and the checker's together. A node that failed to load counts as existing
//! but undescribed: edges that touch it are not checked for ports, types or timing.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};

use super::diagnostic::{Diagnostic, backticked, closest, sort_diagnostics};
use super::load::{LoadedGraph, load_file_partial, load_str_partial, path_text};
use super::spec::{GraphFile, InputSpec, NodeSpec};
use crate::catalog::{Catalog, ConfigError, OperatorDescription, PathSegment, describe_external};

/// Lowest `rate_hz` accepted: a period of at most 1000 s. The scheduler
/// ([`Periodic::from_rate`](crate::clock::Periodic::from_rate)) would take slower rates down to
/// 2^-32 Hz, but a period that long is a mistake in a graph file, not a plan.
pub const MIN_RATE_HZ: f64 = 0.001;
/// Highest `rate_hz` accepted.
pub const MAX_RATE_HZ: f64 = 10_000.0;
/// Largest input `queue` accepted.
pub const MAX_QUEUE: usize = 1024;

/// A graph that passed every check, with each node's ports and placement resolved.
#[derive(Debug, Clone)]
pub struct CheckedGraph {
    /// The graph file.
    pub file: PathBuf,
    /// The typed graph.
    pub spec: GraphFile,
    /// Every node, by id.
    pub nodes: BTreeMap<String, CheckedNode>,
}

/// One node of a checked graph.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedNode {
    /// The ports the operator declares for this node's config.
    pub description: OperatorDescription,
    /// For `exe:` nodes, the resolved absolute path of the executable.
    pub exe: Option<PathBuf>,
    /// For nodes with `config_file:`, the absolute path of the config file.
    pub config_file: Option<PathBuf>,
    /// The host the node runs on (`local` when the graph declares no hosts).
    pub host: String,
}

/// The host of a graph without a `hosts:` section.
pub const LOCAL_HOST: &str = "local";

/// Loads and checks a graph file, reporting every error of both at once, sorted by position:
/// [`load_file_partial`] followed by [`check`]. This is `dexflow check FILE`.
pub fn check_file(path: &Path, catalog: &dyn Catalog) -> Result<CheckedGraph, Vec<Diagnostic>> {
    check(&load_file_partial(path)?, catalog)
}

/// Like [`check_file`], for a graph held in memory: [`load_str_partial`] followed by [`check`].
///
/// ```
/// use dexflow_runtime::catalog::{Catalog, ConfigError, OperatorDescription};
/// use dexflow_runtime::graph::check_str;
///
/// struct Tick;
/// impl Catalog for Tick {
///     fn kinds(&self) -> Vec<&'static str> { vec!["tick"] }
///     fn describe(&self, kind: &str, _: &serde_json::Value) -> Option<Result<OperatorDescription, ConfigError>> {
///         (kind == "tick").then(|| Ok(OperatorDescription::default()))
///     }
///     fn config_schema(&self, _: &str) -> Option<serde_json::Value> { None }
/// }
///
/// let text = "graph: g\nnodes:\n  a: { operator: tick, rate: 5 }\n  b: { operator: tock, rate_hz: 5 }\n";
/// let errors = check_str("g.yaml".as_ref(), text, &Tick).unwrap_err();
/// let messages: Vec<_> = errors.iter().map(|d| d.message.as_str()).collect();
/// assert_eq!(messages, ["unknown field `rate`", "unknown operator kind `tock`"]);
/// ```
pub fn check_str(
    file: &Path,
    text: &str,
    catalog: &dyn Catalog,
) -> Result<CheckedGraph, Vec<Diagnostic>> {
    check(&load_str_partial(file, text)?, catalog)
}

/// Checks a loaded graph. Every problem is returned, sorted by position: those the loader found
/// ([`LoadedGraph::diagnostics`], for a partial graph) and those of the checks.
///
/// ```
/// use dexflow_runtime::catalog::{Catalog, ConfigError, OperatorDescription, PortInfo};
/// use dexflow_runtime::graph::{check, load_str};
///
/// struct Tick;
/// impl Catalog for Tick {
///     fn kinds(&self) -> Vec<&'static str> { vec!["tick"] }
///     fn describe(&self, kind: &str, _: &serde_json::Value) -> Option<Result<OperatorDescription, ConfigError>> {
///         let out = PortInfo { name: "t".into(), type_name: "T".into(), required: false, max_slice_len: None, queued: false };
///         (kind == "tick").then(|| Ok(OperatorDescription { outputs: vec![out], ..Default::default() }))
///     }
///     fn config_schema(&self, _: &str) -> Option<serde_json::Value> { None }
/// }
///
/// let g = load_str("g.yaml".as_ref(), "graph: g\nnodes:\n  a: { operator: tock, rate_hz: 5 }\n").unwrap();
/// let errors = check(&g, &Tick).unwrap_err();
/// assert_eq!(errors[0].to_string(), "g.yaml:3:18: error: unknown operator kind `tock`\n  help: did you mean `tick`? known kinds: `tick`");
/// ```
pub fn check(graph: &LoadedGraph, catalog: &dyn Catalog) -> Result<CheckedGraph, Vec<Diagnostic>> {
    let mut c = Checker {
        graph,
        diags: graph.diagnostics().to_vec(),
    };
    let spec = &graph.spec;

    if !graph.field_failed("graph") && !valid_name(&spec.graph) {
        c.error(
            c.at(&[key("graph")]),
            format!("invalid graph name `{}`", spec.graph),
            NAME_HELP,
        );
    }
    let hosts = c.hosts();
    let mut described: BTreeMap<&str, OperatorDescription> = BTreeMap::new();
    let mut exes: BTreeMap<&str, PathBuf> = BTreeMap::new();
    for id in c.node_ids() {
        if !valid_name(id) {
            c.error(
                c.key_at(&node_path(id, &[])),
                format!("invalid node id `{id}`"),
                NAME_HELP,
            );
        }
    }
    for (id, node) in &spec.nodes {
        c.timing(id, node);
        if let Some((description, exe)) = c.operator(id, node, catalog) {
            described.insert(id, description);
            if let Some(exe) = exe {
                exes.insert(id, exe);
            }
        }
    }
    c.edges(&described);
    c.crossings(&described, &hosts);
    c.cycles();
    c.record(&described);

    // A partial graph always comes with the loader's diagnostics of what is missing.
    debug_assert!(!c.diags.is_empty() || graph.is_complete());
    if !c.diags.is_empty() {
        sort_diagnostics(&mut c.diags);
        return Err(c.diags);
    }
    let nodes = spec
        .nodes
        .keys()
        .map(|id| {
            let node = CheckedNode {
                description: described.remove(id.as_str()).unwrap_or_default(),
                exe: exes.remove(id.as_str()),
                config_file: graph.config_file(id).map(|f| f.absolute.clone()),
                host: hosts
                    .get(id.as_str())
                    .cloned()
                    .unwrap_or_else(|| LOCAL_HOST.to_owned()),
            };
            (id.clone(), node)
        })
        .collect();
    Ok(CheckedGraph {
        file: graph.file.clone(),
        spec: spec.clone(),
        nodes,
    })
}

const NAME_HELP: &str = "use ASCII letters, digits, `_` and `-`, not starting with `_` (it becomes part of iceoryx2 service names)";

/// Whether `name` may be part of a service name.
fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('_')
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

fn key(k: &str) -> PathSegment {
    PathSegment::Key(k.to_owned())
}

fn node_path(id: &str, rest: &[&str]) -> Vec<PathSegment> {
    let mut p = vec![key("nodes"), key(id)];
    p.extend(rest.iter().map(|k| key(k)));
    p
}

/// A number as Rust prints it (`0.5`, `inf`, `NaN`), in exponent form when that would be very
/// long (`1e-300`, not 300 zeros).
fn number(v: f64) -> String {
    let plain = v.to_string();
    if plain.len() > 24 {
        format!("{v:e}")
    } else {
        plain
    }
}

/// `16.667` for 1000/60: short, without trailing zeros.
fn ms(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_owned()
}

struct Checker<'g> {
    graph: &'g LoadedGraph,
    diags: Vec<Diagnostic>,
}

impl<'g> Checker<'g> {
    fn at(&self, path: &[PathSegment]) -> (usize, usize) {
        self.graph.position(path)
    }

    fn key_at(&self, path: &[PathSegment]) -> (usize, usize) {
        self.graph.key_position(path)
    }

    fn error(&mut self, at: (usize, usize), message: String, help: impl Into<String>) {
        self.diags
            .push(self.graph.diagnostic(at, message).with_help(help));
    }

    /// Every node id of the text, sorted: those that loaded and those that did not.
    fn node_ids(&self) -> Vec<&'g str> {
        let graph = self.graph;
        let mut ids: Vec<&str> = graph
            .spec
            .nodes
            .keys()
            .chain(graph.unloaded_nodes())
            .map(String::as_str)
            .collect();
        ids.sort_unstable();
        ids
    }

    /// Resolves each node's host; reports nodes placed on hosts that do not exist. A host that
    /// failed to load still counts as declared; when `hosts:` failed as a whole, placement is
    /// not checked at all.
    fn hosts(&mut self) -> BTreeMap<&'g str, String> {
        let graph = self.graph;
        let spec = &graph.spec;
        if graph.field_failed("hosts") {
            return BTreeMap::new();
        }
        let mut declared: Vec<&str> = spec
            .hosts
            .keys()
            .chain(graph.unloaded_hosts())
            .map(String::as_str)
            .collect();
        declared.sort_unstable();
        let mut placed = BTreeMap::new();
        for (id, node) in &spec.nodes {
            let host_path = node_path(id, &["host"]);
            let host = match (&node.host, declared.as_slice()) {
                (None, []) => LOCAL_HOST.to_owned(),
                (None, [only]) => (*only).to_owned(),
                (None, _) => {
                    self.error(
                        self.key_at(&node_path(id, &[])),
                        format!("node `{id}` has no `host`, and the graph has several"),
                        format!("add `host:` with one of {}", backticked(&declared)),
                    );
                    continue;
                }
                (Some(h), []) if h == LOCAL_HOST => h.clone(),
                (Some(h), []) => {
                    self.error(
                        self.at(&host_path),
                        format!("host `{h}` is not declared"),
                        format!("declare it under `hosts:` (`hosts: {{ {h}: {{}} }}`), or remove `host:` to run on `{LOCAL_HOST}`"),
                    );
                    continue;
                }
                (Some(h), _) if declared.contains(&h.as_str()) => h.clone(),
                (Some(h), _) => {
                    let guess = closest(h, declared.iter().copied())
                        .map(|c| format!("did you mean `{c}`? "))
                        .unwrap_or_default();
                    self.error(
                        self.at(&host_path),
                        format!("unknown host `{h}`"),
                        format!("{guess}hosts of this graph: {}", backticked(&declared)),
                    );
                    continue;
                }
            };
            placed.insert(id.as_str(), host);
        }
        placed
    }

    /// Host names, bridge endpoints, and every edge between two hosts: its type must be one the
    /// bridge carries, and the two hosts' bridges must be able to find each other.
    fn crossings(
        &mut self,
        described: &BTreeMap<&str, OperatorDescription>,
        hosts: &BTreeMap<&'g str, String>,
    ) {
        use crate::crossing::{check_endpoint, hosts_meet};
        use crate::record::codec::Kind;
        let spec = &self.graph.spec;
        for (h, host) in &spec.hosts {
            if !valid_name(h) {
                self.error(
                    self.key_at(&[key("hosts"), key(h)]),
                    format!("invalid host name `{h}`"),
                    NAME_HELP,
                );
            }
            for (field, list) in [
                ("listen", &host.bridge.listen),
                ("connect", &host.bridge.connect),
            ] {
                for (i, e) in list.iter().enumerate() {
                    let checked = check_endpoint(e).and_then(|()| {
                        if field == "connect" && e.ends_with(":0") {
                            Err(format!(
                                "endpoint `{e}`: port 0 cannot be connected to (it means any free port, for `listen`)"
                            ))
                        } else {
                            Ok(())
                        }
                    });
                    if let Err(why) = checked {
                        self.error(
                            self.at(&[
                                key("hosts"),
                                key(h),
                                key("bridge"),
                                key(field),
                                PathSegment::Index(i),
                            ]),
                            why,
                            "e.g. `listen: [tcp/0.0.0.0:7447]` on one host and `connect: [tcp/<its address>:7447]` on the other",
                        );
                    }
                }
            }
        }
        // Host pairs that share an edge, with the first such edge (for the message).
        let mut pairs: BTreeMap<(String, String), String> = BTreeMap::new();
        for (id, node) in &spec.nodes {
            let Some(to) = hosts.get(id.as_str()) else {
                continue;
            };
            for (name, input) in &node.inputs {
                let Some((src, out)) = input.source() else {
                    continue;
                };
                let Some(from) = hosts.get(src) else {
                    continue;
                };
                if from == to {
                    continue;
                }
                let Some(o) = described.get(src).and_then(|d| d.output(out)) else {
                    continue;
                };
                if Kind::of_type_name(&o.type_name).is_none() {
                    let carried: Vec<String> = Kind::ALL.iter().map(|k| k.type_name()).collect();
                    self.error(
                        self.at(&node_path(id, &["inputs", name])),
                        format!(
                            "input `{name}` of node `{id}` (host `{to}`) comes from `{src}/{out}` on host `{from}`, and its type `{}` cannot cross hosts",
                            o.type_name
                        ),
                        format!(
                            "the bridge carries {}; place `{src}` and `{id}` on one host",
                            backticked(&carried)
                        ),
                    );
                    continue;
                }
                let pair = if from < to {
                    (from.clone(), to.clone())
                } else {
                    (to.clone(), from.clone())
                };
                pairs.entry(pair).or_insert_with(|| format!("{src}/{out}"));
            }
        }
        for ((a, b), stream) in pairs {
            let (Some(ha), Some(hb)) = (spec.hosts.get(&a), spec.hosts.get(&b)) else {
                continue;
            };
            if !hosts_meet(&ha.bridge, &hb.bridge) {
                self.error(
                    self.key_at(&[key("hosts"), key(&b)]),
                    format!(
                        "hosts `{a}` and `{b}` share `{stream}`, but their bridges cannot find each other"
                    ),
                    format!(
                        "give `{a}` a `bridge: {{ listen: [tcp/0.0.0.0:7447] }}` and `{b}` a `bridge: {{ connect: [tcp/<{a}'s address>:7447] }}` (or the other way round), or give neither any endpoint (discovery on the LAN)"
                    ),
                );
            }
        }
    }

    /// Rates, deadlines, RT priority, ready timeout and queue sizes.
    fn timing(&mut self, id: &str, node: &NodeSpec) {
        // Written so that NaN fails too.
        if let Some(r) = node.rate_hz
            && !(MIN_RATE_HZ..=MAX_RATE_HZ).contains(&r)
        {
            self.error(
                self.at(&node_path(id, &["rate_hz"])),
                format!(
                    "impossible rate_hz {} for node `{id}`: rate_hz must be in [{MIN_RATE_HZ}, {MAX_RATE_HZ}]",
                    number(r)
                ),
                format!(
                    "use steps per second from {MIN_RATE_HZ} (a period of {} s) to {MAX_RATE_HZ} (a period of {} ms)",
                    1.0 / MIN_RATE_HZ,
                    1000.0 / MAX_RATE_HZ
                ),
            );
        }
        if let Some(d) = node.deadline_ms
            && !(d.is_finite() && d > 0.0)
        {
            self.error(
                self.at(&node_path(id, &["deadline_ms"])),
                format!("impossible deadline_ms {} for node `{id}`", number(d)),
                "use a finite number of milliseconds above 0",
            );
        }
        if let Some(p) = node.rt.priority
            && !(1..=99).contains(&p)
        {
            self.error(
                self.at(&node_path(id, &["rt", "priority"])),
                format!("rt.priority {p} of node `{id}` is out of range"),
                "use a SCHED_FIFO priority from 1 to 99",
            );
        }
        if let Some(t) = node.ready_timeout_s
            && !(t.is_finite() && t > 0.0)
        {
            self.error(
                self.at(&node_path(id, &["ready_timeout_s"])),
                format!("impossible ready_timeout_s {} for node `{id}`", number(t)),
                "use a finite number of seconds above 0",
            );
        }
        for (name, input) in &node.inputs {
            if let Some(d) = input.deadline_ms
                && !(d.is_finite() && d > 0.0)
            {
                self.error(
                    self.at(&node_path(id, &["inputs", name, "deadline_ms"])),
                    format!(
                        "impossible deadline_ms {} for input `{name}` of `{id}`",
                        number(d)
                    ),
                    "use a finite number of milliseconds above 0",
                );
            }
            if let Some(q) = input.queue
                && !(1..=MAX_QUEUE).contains(&q)
            {
                self.error(
                    self.at(&node_path(id, &["inputs", name, "queue"])),
                    format!("queue {q} of input `{name}` of `{id}` is out of range"),
                    format!("use a queue of 1 to {MAX_QUEUE} samples"),
                );
            }
        }
        if node.rate_hz.is_none() && !node.inputs.values().any(|i| i.trigger) {
            self.error(
                self.key_at(&node_path(id, &[])),
                format!(
                    "node `{id}` never steps: it has no `rate_hz` and no input that triggers it"
                ),
                "add `rate_hz`, or connect an input with `trigger: true` (the default)",
            );
        }
    }

    /// `operator` / `exe`: which one, whether it exists, and the ports its config declares.
    fn operator(
        &mut self,
        id: &str,
        node: &NodeSpec,
        catalog: &dyn Catalog,
    ) -> Option<(OperatorDescription, Option<PathBuf>)> {
        let kinds = catalog.kinds();
        let answer = match (&node.operator, &node.exe) {
            (Some(_), Some(_)) => {
                self.error(
                    self.key_at(&node_path(id, &["exe"])),
                    format!("node `{id}` has both `operator` and `exe`"),
                    "keep one: `operator` names a built-in kind, `exe` an operator executable",
                );
                return None;
            }
            (None, None) => {
                self.error(
                    self.key_at(&node_path(id, &[])),
                    format!("node `{id}` has neither `operator` nor `exe`"),
                    format!(
                        "add `operator:` with one of {}, or `exe:` with an operator executable",
                        backticked(&kinds)
                    ),
                );
                return None;
            }
            (Some(kind), None) => match catalog.describe(kind, &node.config) {
                Some(answer) => (answer, None),
                None => {
                    let guess = closest(kind, kinds.iter().copied())
                        .map(|c| format!("did you mean `{c}`? "))
                        .unwrap_or_default();
                    self.error(
                        self.at(&node_path(id, &["operator"])),
                        format!("unknown operator kind `{kind}`"),
                        format!("{guess}known kinds: {}", backticked(&kinds)),
                    );
                    return None;
                }
            },
            (None, Some(exe)) => {
                let at = self.at(&node_path(id, &["exe"]));
                let path = match resolve_exe(exe, &self.graph.file) {
                    Ok(p) => p,
                    Err(why) => {
                        self.error(at, format!("operator executable `{exe}` not found"), why);
                        return None;
                    }
                };
                match describe_external(&path, &node.config) {
                    Ok(answer) => (answer, Some(path)),
                    Err(why) => {
                        self.error(at, why, "build it with `dexflow_runtime::node_main`, or name another executable");
                        return None;
                    }
                }
            }
        };
        match answer {
            (Ok(description), exe) => Some((description, exe)),
            (Err(e), _) => {
                let what = node
                    .operator
                    .as_deref()
                    .or(node.exe.as_deref())
                    .unwrap_or_default();
                self.config_error(id, what, &e);
                None
            }
        }
    }

    /// A config the operator refused, at the position in the graph file's `config:`, or in the
    /// node's config file when it has one.
    fn config_error(&mut self, id: &str, what: &str, e: &ConfigError) {
        let graph = self.graph;
        let from_file = graph.config_file(id);
        let (file, doc, mut path) = match from_file {
            Some(f) => (f.path.as_path(), f.document(), Vec::new()),
            None => (
                graph.file.as_path(),
                graph.document(),
                node_path(id, &["config"]),
            ),
        };
        path.extend(e.path.iter().cloned());
        // An unknown field is best shown at its key, whether the path ends at the key or at the
        // map that holds it.
        let mut at = doc.position(&path);
        if let Some(field) = e
            .message
            .strip_prefix("unknown field `")
            .and_then(|r| r.split('`').next())
        {
            if path.last() == Some(&PathSegment::Key(field.to_owned())) {
                at = doc.key_position(&path);
            } else {
                let mut inner = path.clone();
                inner.push(key(field));
                if doc.get(&inner).is_some() {
                    at = doc.key_position(&inner);
                }
            }
        }
        let (message, help) = match e.message.split_once(", expected ") {
            Some((m, exp)) => (m.to_owned(), Some(format!("expected {exp}"))),
            None => (e.message.clone(), None),
        };
        let message = match (from_file, e.path.is_empty()) {
            (None, true) => format!("invalid config for `{what}`: {message}"),
            (None, false) => format!(
                "invalid config for `{what}` at `config.{}`: {message}",
                path_text(&e.path)
            ),
            (Some(_), true) => format!("invalid config for `{what}` of node `{id}`: {message}"),
            (Some(_), false) => format!(
                "invalid config for `{what}` of node `{id}` at `{}`: {message}",
                path_text(&e.path)
            ),
        };
        let help = help.unwrap_or_else(|| {
            format!("see the config schema of `{what}` in schemas/graph.schema.json")
        });
        self.diags
            .push(Diagnostic::new(file, at.pair(), message).with_help(help));
    }

    /// Inputs against the declared ports, `from` against the producers, types and deadlines.
    /// The `record:` section: its recorder node's id is free, its stream patterns name streams
    /// that exist, its attachments exist, and its sizes make sense.
    fn record(&mut self, described: &BTreeMap<&str, OperatorDescription>) {
        use crate::record::recorder::RECORDER_NODE;
        let graph = self.graph;
        let Some(r) = &graph.spec.record else { return };
        if graph.spec.nodes.contains_key(RECORDER_NODE) {
            self.error(
                self.key_at(&node_path(RECORDER_NODE, &[])),
                format!("node id `{RECORDER_NODE}` is taken by the recorder of `record:`"),
                "rename the node",
            );
        }
        let streams: Vec<String> = described
            .iter()
            .flat_map(|(id, d)| d.outputs.iter().map(move |o| format!("{id}/{}", o.name)))
            .collect();
        let lists = [
            ("streams", r.streams.clone().unwrap_or_default()),
            ("exclude", r.exclude.clone()),
        ];
        for (field, list) in lists {
            for (i, pattern) in list.iter().enumerate() {
                let at = self.at(&[key("record"), key(field), PathSegment::Index(i)]);
                let Some((node, _)) = pattern.split_once('/') else {
                    self.error(
                        at,
                        format!("`{pattern}` is not a stream"),
                        "write `node/output` or `node/*`",
                    );
                    continue;
                };
                if !graph.spec.nodes.contains_key(node) {
                    let guess = closest(node, graph.spec.nodes.keys().map(String::as_str))
                        .map(|c| format!("did you mean `{c}`?"))
                        .unwrap_or_else(|| "see `nodes:`".into());
                    self.error(at, format!("`{pattern}`: there is no node `{node}`"), guess);
                } else if described.contains_key(node)
                    && !streams
                        .iter()
                        .any(|s| crate::record::spec::matches(pattern, s))
                {
                    let outs: Vec<&str> = streams
                        .iter()
                        .filter(|s| s.starts_with(&format!("{node}/")))
                        .map(String::as_str)
                        .collect();
                    self.error(
                        at,
                        format!("`{pattern}`: node `{node}` has no such output"),
                        format!("its streams: {}", backticked(&outs)),
                    );
                }
            }
        }
        let base = graph
            .file
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        for (i, a) in r.attachments.iter().enumerate() {
            if !base.join(a).is_file() {
                self.error(
                    self.at(&[key("record"), key("attachments"), PathSegment::Index(i)]),
                    format!("attachment `{a}` does not exist"),
                    format!(
                        "paths are relative to the graph file's folder `{}`",
                        base.display()
                    ),
                );
            }
        }
        let mut positive = |field: &[&str], ok: bool, help: &str| {
            if !ok {
                let path: Vec<PathSegment> = std::iter::once("record")
                    .chain(field.iter().copied())
                    .map(key)
                    .collect();
                let at = self.at(&path);
                self.error(
                    at,
                    format!("`record.{}` is out of range", field.join(".")),
                    help.to_owned(),
                );
            }
        };
        positive(
            &["chunk_kib"],
            (16..=1 << 20).contains(&r.chunk_kib),
            "use 16 KiB to 1 GiB",
        );
        positive(
            &["flush_ms"],
            (1..=60_000).contains(&r.flush_ms),
            "use 1 to 60000 ms",
        );
        positive(
            &["queue_mb"],
            (1..=1 << 20).contains(&r.queue_mb),
            "use at least 1 MB",
        );
        positive(
            &["nice"],
            (0..=19).contains(&r.nice),
            "use 0 (normal priority) to 19 (lowest)",
        );
        if let Some(split) = &r.split {
            let ok = |v: Option<f64>| v.is_none_or(|v| v.is_finite() && v > 0.0);
            positive(
                &["split", "max_mb"],
                ok(split.max_mb),
                "a positive number of MB",
            );
            positive(
                &["split", "max_s"],
                ok(split.max_s),
                "a positive number of seconds",
            );
        }
    }

    fn edges(&mut self, described: &BTreeMap<&str, OperatorDescription>) {
        let spec = &self.graph.spec;
        for (id, node) in &spec.nodes {
            let mine = described.get(id.as_str());
            for (name, input) in &node.inputs {
                let input_path = node_path(id, &["inputs", name]);
                let port = match mine {
                    Some(d) => match d.input(name) {
                        Some(p) => Some(p),
                        None => {
                            let names: Vec<&str> =
                                d.inputs.iter().map(|p| p.name.as_str()).collect();
                            let guess = closest(name, names.iter().copied())
                                .map(|c| format!("did you mean `{c}`? "))
                                .unwrap_or_default();
                            let declared = if names.is_empty() {
                                format!("`{}` declares no inputs", kind_of(node))
                            } else {
                                format!("inputs of `{}`: {}", kind_of(node), backticked(&names))
                            };
                            self.error(
                                self.key_at(&input_path),
                                format!("node `{id}` has no input `{name}`"),
                                format!("{guess}{declared}"),
                            );
                            None
                        }
                    },
                    None => None,
                };
                self.edge(
                    id,
                    name,
                    input,
                    port.map(|p| p.type_name.as_str()),
                    described,
                );
            }
            if let Some(d) = mine {
                for p in d
                    .inputs
                    .iter()
                    .filter(|p| p.required && !node.inputs.contains_key(&p.name))
                {
                    let candidates: Vec<String> = described
                        .iter()
                        .flat_map(|(n, d)| d.outputs.iter().map(move |o| (n, o)))
                        .filter(|(n, o)| o.type_name == p.type_name && **n != id.as_str())
                        .map(|(n, o)| format!("{n}/{}", o.name))
                        .collect();
                    let example = candidates.first().map_or("<node>/<output>", String::as_str);
                    let from = if candidates.is_empty() {
                        String::new()
                    } else {
                        format!(" (outputs of that type: {})", backticked(&candidates))
                    };
                    self.error(
                        self.at(&node_path(id, &["inputs"])),
                        format!(
                            "required input `{}` of node `{id}` is not connected",
                            p.name
                        ),
                        format!(
                            "add `{}: {example}` under `inputs:`; it takes `{}`{from}",
                            p.name, p.type_name
                        ),
                    );
                }
            }
        }
    }

    fn edge(
        &mut self,
        id: &str,
        name: &str,
        input: &InputSpec,
        wants: Option<&str>,
        described: &BTreeMap<&str, OperatorDescription>,
    ) {
        let spec = &self.graph.spec;
        let from_at = self.at(&node_path(id, &["inputs", name, "from"]));
        let Some((src, out)) = input.source() else {
            self.error(
                from_at,
                format!(
                    "input `{name}` of `{id}`: `{}` is not of the form `node/output`",
                    input.from
                ),
                "write the producing node's id and output, e.g. `camera/rgbd`",
            );
            return;
        };
        let Some(producer) = spec.nodes.get(src) else {
            if self.graph.unloaded_nodes().contains(src) {
                // The producer failed to load and has its own diagnostics: nothing to compare.
                return;
            }
            let ids = self.node_ids();
            let guess = closest(src, ids.iter().copied())
                .map(|c| format!("did you mean `{c}`? "))
                .unwrap_or_default();
            self.error(
                from_at,
                format!("input `{name}` of `{id}` comes from unknown node `{src}`"),
                format!("{guess}nodes of this graph: {}", backticked(&ids)),
            );
            return;
        };
        if let Some(d) = described.get(src) {
            match d.output(out) {
                None => {
                    let names: Vec<&str> = d.outputs.iter().map(|p| p.name.as_str()).collect();
                    let guess = closest(out, names.iter().copied())
                        .map(|c| format!("did you mean `{c}`? "))
                        .unwrap_or_default();
                    let declared = if names.is_empty() {
                        format!("`{src}` has no outputs")
                    } else {
                        format!("outputs of `{src}`: {}", backticked(&names))
                    };
                    self.error(
                        from_at,
                        format!("node `{src}` has no output `{out}`"),
                        format!("{guess}{declared}"),
                    );
                }
                Some(o) => {
                    if let Some(wants) = wants.filter(|w| *w != o.type_name) {
                        self.error(
                            from_at,
                            format!(
                                "message type mismatch: input `{name}` of `{id}` takes `{wants}`, but `{src}/{out}` publishes `{}`",
                                o.type_name
                            ),
                            format!("connect an output of type `{wants}`"),
                        );
                    }
                }
            }
        }
        if let (Some(deadline), Some(rate)) = (input.deadline_ms, producer.rate_hz) {
            let period = 1000.0 / rate;
            if deadline.is_finite()
                && deadline > 0.0
                && rate.is_finite()
                && rate > 0.0
                && deadline < period
            {
                self.error(
                    self.at(&node_path(id, &["inputs", name, "deadline_ms"])),
                    format!(
                        "input `{name}` of `{id}` has deadline_ms {} but `{src}` publishes every {} ms ({} Hz): every sample would be late",
                        ms(deadline),
                        ms(period),
                        ms(rate)
                    ),
                    format!("use deadline_ms of at least {}, or raise `rate_hz` of `{src}`", ms(period)),
                );
            }
        }
    }

    /// Cycles of triggering edges into input-triggered nodes: they would wake each other forever
    /// (or wait for each other forever) with nothing to pace them.
    fn cycles(&mut self) {
        let spec = &self.graph.spec;
        let ids: Vec<&str> = spec.nodes.keys().map(String::as_str).collect();
        let index = |n: &str| ids.binary_search(&n).ok();
        // succ[u] = (v, input of v) for each triggering edge u -> v.
        let mut succ: Vec<Vec<(usize, &str)>> = vec![Vec::new(); ids.len()];
        for (v, node) in spec.nodes.values().enumerate() {
            if node.rate_hz.is_some() {
                continue;
            }
            for (name, input) in &node.inputs {
                if let Some(u) = input
                    .trigger
                    .then(|| input.source())
                    .flatten()
                    .and_then(|(src, _)| index(src))
                {
                    succ[u].push((v, name.as_str()));
                }
            }
        }
        for component in strongly_connected(&succ) {
            let start = component[0];
            let Some(cycle) = shortest_cycle(start, &component, &succ) else {
                continue;
            };
            // cycle = [start, ..., last]; the closing edge is last -> start.
            let last = *cycle.last().unwrap_or(&start);
            let closing = succ[last]
                .iter()
                .find(|(v, _)| *v == start)
                .map(|(_, i)| *i)
                .unwrap_or_default();
            let mut names: Vec<&str> = cycle.iter().map(|&i| ids[i]).collect();
            names.push(ids[start]);
            self.error(
                self.key_at(&node_path(ids[start], &["inputs", closing])),
                format!("cycle with no delay: {}", names.join(" -> ")),
                "make one node periodic (rate_hz) or mark one input `trigger: false`",
            );
        }
    }
}

fn kind_of(node: &NodeSpec) -> &str {
    node.operator
        .as_deref()
        .or(node.exe.as_deref())
        .unwrap_or("?")
}

/// Strongly connected components that contain a cycle (more than one node, or a self-loop),
/// each sorted, smallest node first. Iterative Tarjan.
fn strongly_connected(succ: &[Vec<(usize, &str)>]) -> Vec<Vec<usize>> {
    let n = succ.len();
    let mut index = vec![usize::MAX; n];
    let mut low = vec![0; n];
    let mut on_stack = vec![false; n];
    let mut stack = Vec::new();
    let mut next = 0;
    let mut out = Vec::new();
    for root in 0..n {
        if index[root] != usize::MAX {
            continue;
        }
        let mut work: Vec<(usize, usize)> = vec![(root, 0)];
        index[root] = next;
        low[root] = next;
        next += 1;
        stack.push(root);
        on_stack[root] = true;
        while let Some(&mut (v, ref mut edge)) = work.last_mut() {
            if let Some(&(w, _)) = succ[v].get(*edge) {
                *edge += 1;
                if index[w] == usize::MAX {
                    index[w] = next;
                    low[w] = next;
                    next += 1;
                    stack.push(w);
                    on_stack[w] = true;
                    work.push((w, 0));
                } else if on_stack[w] {
                    low[v] = low[v].min(index[w]);
                }
                continue;
            }
            work.pop();
            if let Some(&(parent, _)) = work.last() {
                low[parent] = low[parent].min(low[v]);
            }
            if low[v] == index[v] {
                let mut component = Vec::new();
                while let Some(w) = stack.pop() {
                    on_stack[w] = false;
                    component.push(w);
                    if w == v {
                        break;
                    }
                }
                let cyclic = component.len() > 1 || succ[v].iter().any(|(w, _)| *w == v);
                if cyclic {
                    component.sort_unstable();
                    out.push(component);
                }
            }
        }
    }
    out.sort();
    out
}

/// The shortest cycle through `start` inside `component`, as the nodes from `start` on.
fn shortest_cycle(
    start: usize,
    component: &[usize],
    succ: &[Vec<(usize, &str)>],
) -> Option<Vec<usize>> {
    let inside: BTreeSet<usize> = component.iter().copied().collect();
    let mut parent: BTreeMap<usize, usize> = BTreeMap::new();
    let mut queue = VecDeque::from([start]);
    let mut seen = BTreeSet::from([start]);
    while let Some(u) = queue.pop_front() {
        // Successors in id order keep the reported cycle deterministic.
        let mut next: Vec<usize> = succ[u]
            .iter()
            .map(|(v, _)| *v)
            .filter(|v| inside.contains(v))
            .collect();
        next.sort_unstable();
        for v in next {
            if v == start {
                let mut path = vec![u];
                let mut cur = u;
                while let Some(&p) = parent.get(&cur) {
                    path.push(p);
                    cur = p;
                }
                path.reverse();
                return Some(path);
            }
            if seen.insert(v) {
                parent.insert(v, u);
                queue.push_back(v);
            }
        }
    }
    None
}

/// Where an `exe:` names an executable: a path with `/` is relative to the graph file's folder;
/// a bare name is looked up next to the running executable, then on `PATH`.
fn resolve_exe(exe: &str, graph_file: &Path) -> Result<PathBuf, String> {
    let mut tried = Vec::new();
    let candidates: Vec<PathBuf> = if exe.contains('/') {
        let dir = graph_file.parent().unwrap_or(Path::new(""));
        vec![dir.join(exe)]
    } else {
        let mut c = Vec::new();
        if let Some(dir) = std::env::current_exe()
            .ok()
            .as_deref()
            .and_then(Path::parent)
        {
            c.push(dir.join(exe));
        }
        if let Some(path) = std::env::var_os("PATH") {
            c.extend(
                std::env::split_paths(&path)
                    .filter(|d| !d.as_os_str().is_empty())
                    .map(|d| d.join(exe)),
            );
        }
        c
    };
    let mut seen = BTreeSet::new();
    for candidate in candidates {
        if !seen.insert(candidate.clone()) {
            continue;
        }
        if is_executable(&candidate) {
            let absolute = std::fs::canonicalize(&candidate)
                .or_else(|_| std::path::absolute(&candidate))
                .unwrap_or(candidate);
            return Ok(absolute);
        }
        tried.push(candidate.display().to_string());
    }
    let how = if exe.contains('/') {
        "a path with `/` is relative to the graph file's folder"
    } else {
        "a bare name is looked up next to the dexflow executable, then on PATH"
    };
    let shown = if tried.len() > 4 {
        format!("{} and {} more", tried[..4].join(", "), tried.len() - 4)
    } else {
        tried.join(", ")
    };
    Err(format!("{how}; tried {shown}"))
}

fn is_executable(p: &Path) -> bool {
    let Ok(meta) = std::fs::metadata(p) else {
        return false;
    };
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        meta.is_file() && meta.permissions().mode() & 0o111 != 0
    }
    #[cfg(not(unix))]
    {
        meta.is_file()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_names() {
        for ok in ["cam", "cam-1", "Cam_2", "9", "-x"] {
            assert!(valid_name(ok), "{ok}");
        }
        for bad in ["", "_cam", "cam/1", "cam 1", "câm", "a.b"] {
            assert!(!valid_name(bad), "{bad}");
        }
    }

    #[test]
    fn tarjan_finds_cycles_and_self_loops() {
        // 0 -> 1 -> 2 -> 0, 3 -> 3, 4 -> 0
        let succ = vec![
            vec![(1, "a")],
            vec![(2, "a")],
            vec![(0, "a")],
            vec![(3, "a")],
            vec![(0, "a")],
        ];
        assert_eq!(strongly_connected(&succ), vec![vec![0, 1, 2], vec![3]]);
        assert_eq!(shortest_cycle(0, &[0, 1, 2], &succ), Some(vec![0, 1, 2]));
        assert_eq!(shortest_cycle(3, &[3], &succ), Some(vec![3]));
    }

    #[test]
    fn numbers_print_short() {
        assert_eq!(number(1e-300), "1e-300");
        assert_eq!(number(2.5e300), "2.5e300");
        assert_eq!(number(0.001), "0.001");
        assert_eq!(number(-1.0), "-1");
        assert_eq!(number(f64::NAN), "NaN");
        assert_eq!(number(f64::INFINITY), "inf");
    }

    #[test]
    fn periods_print_short() {
        assert_eq!(ms(1000.0 / 60.0), "16.667");
        assert_eq!(ms(50.0), "50");
        assert_eq!(ms(0.5), "0.5");
    }
}
