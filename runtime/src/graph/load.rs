//! Loading a graph file: YAML with positions, then the typed [`GraphFile`], reporting every error
//! at once (each top-level field, each host, each node field and each input is deserialized on
//! its own, so a mistake in one does not hide the others).
//!
//! Loading keeps going past errors: [`load_str_partial`] and [`load_file_partial`] return the
//! loader's diagnostics together with a partial [`GraphFile`] of every node, host and top-level
//! field that did load, so that the checker can report its own errors in the same run. A node
//! with any error in it is left out of [`LoadedGraph::spec`] and listed in
//! [`LoadedGraph::unloaded_nodes`] instead. [`load_str`] and [`load_file`] accept only a graph
//! without any error.
//!
//! A node's configuration is either inline (`config:`) or in a file of its own
//! (`config_file: cam.yaml`, YAML or JSON, relative to the graph file's folder). The loader reads
//! such a file into [`NodeSpec::config`], so everything downstream sees one config value either
//! way; errors in the file's text are reported at its own line and column, and the file's
//! positioned tree is kept ([`LoadedGraph::config_file`]) so the checker can report config
//! errors there too.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde::de::{self, DeserializeSeed, Visitor};

use super::check::{MAX_QUEUE, MAX_RATE_HZ, MIN_RATE_HZ};
use super::diagnostic::{Diagnostic, backticked, sort_diagnostics};
use super::spec::{GraphFile, HostSpec, InputSpec, NodeSpec};
use super::yaml::{self, Document, Entry, FileKind, Node, Pos, Resolved, Value};
use crate::catalog::PathSegment;

/// Largest graph file accepted (4 MiB).
pub const MAX_FILE_BYTES: usize = 4 << 20;

/// A graph file read into a positioned YAML tree and deserialized: its text, the typed spec, and
/// where every value of the text is (for the checker's diagnostics).
///
/// From [`load_str`] / [`load_file`] the graph is complete: [`LoadedGraph::diagnostics`] is
/// empty. From [`load_str_partial`] / [`load_file_partial`] it may be partial: `spec` then holds
/// only what loaded, and the diagnostics say what did not.
#[derive(Debug, Clone)]
pub struct LoadedGraph {
    /// The file, as named to the loader.
    pub file: PathBuf,
    /// The whole text.
    pub text: String,
    /// The typed graph. For a partial graph: the nodes and hosts that loaded, and each top-level
    /// field that loaded (a field that did not holds its default; `graph` is then empty).
    pub spec: GraphFile,
    index: Document,
    diagnostics: Vec<Diagnostic>,
    unloaded: Unloaded,
    config_files: BTreeMap<String, ConfigFile>,
}

/// A node's `config_file:`, read and parsed: where it is and where every value of it is.
#[derive(Debug, Clone)]
pub struct ConfigFile {
    /// The file as diagnostics name it: the graph file's folder joined with `config_file:`.
    pub path: PathBuf,
    /// The same file as an absolute path (symbolic links are kept, not resolved, so that a
    /// watcher of this path sees a link that is pointed elsewhere).
    pub absolute: PathBuf,
    /// The whole text.
    pub text: String,
    index: Document,
}

impl ConfigFile {
    /// `(line, col)` in this file of the deepest element of `path` (a path inside the config
    /// value, without `config`) that exists; see [`LoadedGraph::position`].
    pub fn position(&self, path: &[PathSegment]) -> (usize, usize) {
        self.index.position(path).pair()
    }

    /// Like [`ConfigFile::position`], but the position of the key itself when `path` exists
    /// and ends in a map key.
    pub fn key_position(&self, path: &[PathSegment]) -> (usize, usize) {
        self.index.key_position(path).pair()
    }

    /// The positioned YAML tree; its root is the config value.
    pub fn document(&self) -> &Document {
        &self.index
    }
}

/// What is in the text but not in a partial spec.
#[derive(Debug, Clone, Default)]
struct Unloaded {
    /// Top-level fields that are required and missing, or present and failed to load.
    fields: BTreeSet<String>,
    /// Node ids whose node failed to load.
    nodes: BTreeSet<String>,
    /// Host names whose host failed to load.
    hosts: BTreeSet<String>,
}

impl LoadedGraph {
    /// `(line, col)` of the deepest element of `path` that exists in the text: the value itself,
    /// or for a missing field the map that lacks it.
    ///
    /// ```
    /// use dexflow_runtime::catalog::PathSegment::Key;
    /// use dexflow_runtime::graph::load_str;
    ///
    /// let g = load_str("g.yaml".as_ref(), "graph: g\nnodes:\n  a: { operator: x, rate_hz: 5 }\n").unwrap();
    /// assert_eq!(g.position(&[Key("nodes".into()), Key("a".into()), Key("rate_hz".into())]), (3, 30));
    /// assert_eq!(g.position(&[Key("nodes".into()), Key("a".into()), Key("inputs".into())]), (3, 6));
    /// ```
    pub fn position(&self, path: &[PathSegment]) -> (usize, usize) {
        self.index.position(path).pair()
    }

    /// Like [`LoadedGraph::position`], but the position of the key itself when `path` exists and
    /// ends in a map key.
    pub fn key_position(&self, path: &[PathSegment]) -> (usize, usize) {
        self.index.key_position(path).pair()
    }

    /// The positioned YAML tree.
    pub fn document(&self) -> &Document {
        &self.index
    }

    /// A diagnostic of this file at `(line, col)`.
    pub fn diagnostic(&self, at: (usize, usize), message: impl Into<String>) -> Diagnostic {
        Diagnostic::new(&self.file, at, message)
    }

    /// Every error found while loading, sorted by position; empty when the graph is complete.
    pub fn diagnostics(&self) -> &[Diagnostic] {
        &self.diagnostics
    }

    /// Whether the graph loaded without any error (then `spec` is the whole file).
    pub fn is_complete(&self) -> bool {
        self.diagnostics.is_empty()
    }

    /// Ids of the nodes that are in the text but failed to load, so are not in `spec.nodes`.
    ///
    /// ```
    /// use dexflow_runtime::graph::load_str_partial;
    ///
    /// let g = load_str_partial("g.yaml".as_ref(), "graph: g\nnodes:\n  a: { operator: x, rate: 5 }\n  b: { operator: x }\n").unwrap();
    /// assert_eq!(g.unloaded_nodes().iter().collect::<Vec<_>>(), ["a"]);
    /// assert!(g.spec.nodes.contains_key("b"));
    /// assert_eq!(g.diagnostics()[0].message, "unknown field `rate`");
    /// ```
    pub fn unloaded_nodes(&self) -> &BTreeSet<String> {
        &self.unloaded.nodes
    }

    /// Names of the hosts that are in the text but failed to load, so are not in `spec.hosts`.
    pub fn unloaded_hosts(&self) -> &BTreeSet<String> {
        &self.unloaded.hosts
    }

    /// Whether top-level field `name` (`graph`, `hosts`, `nodes`, ...) is required and missing,
    /// or present and failed to load as a whole; `spec` then holds its default.
    pub fn field_failed(&self, name: &str) -> bool {
        self.unloaded.fields.contains(name)
    }

    /// The config file of node `node`, when it loaded and has `config_file:` (its content is
    /// then the node's `config` in `spec`).
    ///
    /// ```
    /// use dexflow_runtime::graph::load_file;
    ///
    /// let dir = std::env::temp_dir().join(format!("dexflow-doc-config-file-{}", std::process::id()));
    /// std::fs::create_dir_all(&dir).unwrap();
    /// std::fs::write(dir.join("cam.yaml"), "width: 1280\nheight: 720\n").unwrap();
    /// std::fs::write(dir.join("g.yaml"), "graph: g\nnodes:\n  cam: { operator: x, rate_hz: 5, config_file: cam.yaml }\n").unwrap();
    /// let g = load_file(&dir.join("g.yaml")).unwrap();
    /// assert_eq!(g.spec.nodes["cam"].config, serde_json::json!({ "width": 1280, "height": 720 }));
    /// let file = g.config_file("cam").unwrap();
    /// assert_eq!(file.path, dir.join("cam.yaml"));
    /// assert_eq!(file.position(&[dexflow_runtime::catalog::PathSegment::Key("height".into())]), (2, 9));
    /// std::fs::remove_dir_all(&dir).unwrap();
    /// ```
    pub fn config_file(&self, node: &str) -> Option<&ConfigFile> {
        self.config_files.get(node)
    }
}

/// Reads and loads a graph file that must be free of errors: every error found is returned
/// otherwise. See [`load_file_partial`] to go on checking past loading errors.
///
/// Files larger than [`MAX_FILE_BYTES`] and files that are not UTF-8 are refused with a
/// diagnostic.
pub fn load_file(path: &Path) -> Result<LoadedGraph, Vec<Diagnostic>> {
    complete(load_file_partial(path)?)
}

/// Reads and loads a graph file, keeping what loaded when parts of it do not (see
/// [`load_str_partial`]).
///
/// `Err` only when there is nothing to check: the file cannot be read, is larger than
/// [`MAX_FILE_BYTES`], is not UTF-8, or is not a YAML map.
pub fn load_file_partial(path: &Path) -> Result<LoadedGraph, Vec<Diagnostic>> {
    let at_start =
        |message: String, help: &str| vec![Diagnostic::new(path, (1, 1), message).with_help(help)];
    let text = read_text(path).map_err(|e| match e {
        ReadError::Open(e) => at_start(
            format!("cannot open the graph file: {e}"),
            "check the path and its permissions",
        ),
        ReadError::Read(e) => at_start(
            format!("cannot read the graph file: {e}"),
            "check the path and its permissions",
        ),
        ReadError::TooLarge => too_large(path),
        ReadError::NotUtf8(at) => vec![
            Diagnostic::new(path, at, "the graph file is not valid UTF-8 text")
                .with_help("save the file as UTF-8"),
        ],
    })?;
    load_str_partial(path, &text)
}

/// Why a graph or config file could not be read as text.
enum ReadError {
    Open(std::io::Error),
    Read(std::io::Error),
    /// Larger than [`MAX_FILE_BYTES`].
    TooLarge,
    /// `(line, col)` of the first byte that is not UTF-8.
    NotUtf8((usize, usize)),
}

/// Reads a file of at most [`MAX_FILE_BYTES`] of UTF-8 text.
fn read_text(path: &Path) -> Result<String, ReadError> {
    let file = std::fs::File::open(path).map_err(ReadError::Open)?;
    let mut bytes = Vec::new();
    file.take(MAX_FILE_BYTES as u64 + 1)
        .read_to_end(&mut bytes)
        .map_err(ReadError::Read)?;
    if bytes.len() > MAX_FILE_BYTES {
        return Err(ReadError::TooLarge);
    }
    String::from_utf8(bytes).map_err(|e| {
        let valid = &e.as_bytes()[..e.utf8_error().valid_up_to()];
        // The prefix is valid UTF-8 by construction.
        let prefix = std::str::from_utf8(valid).unwrap_or_default();
        let line = prefix.matches('\n').count() + 1;
        let col = prefix.rsplit('\n').next().unwrap_or("").chars().count() + 1;
        ReadError::NotUtf8((line, col))
    })
}

fn complete(graph: LoadedGraph) -> Result<LoadedGraph, Vec<Diagnostic>> {
    if graph.is_complete() {
        Ok(graph)
    } else {
        Err(graph.diagnostics)
    }
}

fn too_large(path: &Path) -> Vec<Diagnostic> {
    vec![
        Diagnostic::new(path, (1, 1), format!("the graph file is larger than {} MiB", MAX_FILE_BYTES >> 20))
            .with_help("graph files describe nodes and their configs; move large data into files the operators read"),
    ]
}

/// Loads a graph from text that must be free of errors: every error found is returned otherwise.
/// `file` names it in diagnostics and anchors relative `exe:` paths.
///
/// ```
/// use dexflow_runtime::graph::load_str;
///
/// let errors = load_str("g.yaml".as_ref(), "graph: g\nnodes:\n  a: { operator: x, rate: 5 }\n").unwrap_err();
/// assert_eq!(errors[0].to_string().lines().next().unwrap(), "g.yaml:3:21: error: unknown field `rate`");
/// ```
pub fn load_str(file: &Path, text: &str) -> Result<LoadedGraph, Vec<Diagnostic>> {
    complete(load_str_partial(file, text)?)
}

/// Loads a graph from text, keeping every node, host and top-level field that loads when others
/// do not: the result holds the loader's diagnostics ([`LoadedGraph::diagnostics`]) and a partial
/// spec, ready for [`check`](super::check::check) to add its own diagnostics.
///
/// `Err` only when there is nothing to check: the text is larger than [`MAX_FILE_BYTES`], is not
/// valid YAML, or its top level is not a map.
///
/// ```
/// use dexflow_runtime::graph::load_str_partial;
///
/// let g = load_str_partial("g.yaml".as_ref(), "nodes:\n  a: { operator: x, rate_hz: 5 }\n").unwrap();
/// assert_eq!(g.diagnostics()[0].message, "missing field `graph`");
/// assert!(g.field_failed("graph"));
/// assert_eq!(g.spec.nodes["a"].rate_hz, Some(5.0));
///
/// assert!(load_str_partial("g.yaml".as_ref(), "nodes: [\n").is_err());
/// ```
pub fn load_str_partial(file: &Path, text: &str) -> Result<LoadedGraph, Vec<Diagnostic>> {
    if text.len() > MAX_FILE_BYTES {
        return Err(too_large(file));
    }
    let parsed = yaml::parse(text);
    let mut diags: Vec<Diagnostic> = parsed
        .problems
        .into_iter()
        .map(|p| problem_diagnostic(file, p))
        .collect();
    let Some(doc) = parsed.document else {
        sort_diagnostics(&mut diags);
        return Err(diags);
    };
    let mut loader = Loader {
        file,
        diags,
        unloaded: Unloaded::default(),
        config_files: BTreeMap::new(),
    };
    let spec = loader.graph_fields(&doc);
    let Loader {
        mut diags,
        unloaded,
        config_files,
        ..
    } = loader;
    sort_diagnostics(&mut diags);
    Ok(LoadedGraph {
        file: file.to_path_buf(),
        text: text.to_owned(),
        spec,
        index: doc,
        diagnostics: diags,
        unloaded,
        config_files,
    })
}

fn problem_diagnostic(file: &Path, p: yaml::Problem) -> Diagnostic {
    let at = p.pos.pair();
    if let Some(dup) = &p.duplicate {
        let what = match dup.map.as_slice() {
            [PathSegment::Key(k)] if k == "nodes" => Some("node id"),
            [PathSegment::Key(k)] if k == "hosts" => Some("host"),
            [
                PathSegment::Key(n),
                PathSegment::Key(_),
                PathSegment::Key(i),
            ] if n == "nodes" && i == "inputs" => Some("input"),
            _ => None,
        };
        if let Some(what) = what {
            return Diagnostic::new(
                file,
                at,
                format!(
                    "duplicate {what} `{}` (first defined at {})",
                    dup.key, dup.first
                ),
            )
            .with_help(format!("each {what} may appear once: rename or remove one"));
        }
    }
    Diagnostic::new(file, at, p.message).with_optional_help(p.help)
}

struct Loader<'f> {
    file: &'f Path,
    diags: Vec<Diagnostic>,
    unloaded: Unloaded,
    /// The config files of the nodes that loaded, by node id.
    config_files: BTreeMap<String, ConfigFile>,
}

fn key(k: &str) -> PathSegment {
    PathSegment::Key(k.to_owned())
}

impl Loader<'_> {
    /// Deserializes `T` from `de`, reporting a failure; `path` is where `de` sits in the file.
    fn field<'a, T: Deserialize<'a>>(
        &mut self,
        doc: &Document,
        de: De<'a>,
        path: &[PathSegment],
    ) -> Option<T> {
        match deserialize::<T>(de, path) {
            Ok(v) => Some(v),
            Err(e) => {
                self.diags.push(e.into_diagnostic(self.file, doc));
                None
            }
        }
    }

    fn unknown_key(&mut self, entry: &Entry, fields: &[&str], what: &str) {
        let help = match crate::graph::diagnostic::closest(&entry.key, fields.iter().copied()) {
            Some(c) => format!("did you mean `{c}`? {what} accepts {}", backticked(fields)),
            None => format!("expected one of {}", backticked(fields)),
        };
        self.diags.push(
            Diagnostic::new(
                self.file,
                entry.key_pos.pair(),
                format!("unknown field `{}`", entry.key),
            )
            .with_help(help),
        );
    }

    /// Loads each top-level field on its own and returns what loaded; records what did not.
    fn graph_fields(&mut self, doc: &Document) -> GraphFile {
        let root = doc.root();
        let entries = root.as_map().unwrap_or_default();
        let fields = struct_fields::<GraphFile>();
        // Spelled out field by field: a new field of `GraphFile` must be loaded here too.
        let mut spec = GraphFile {
            graph: String::new(),
            description: None,
            hosts: BTreeMap::new(),
            record: None,
            nodes: BTreeMap::new(),
        };
        for e in entries {
            let path = [key(&e.key)];
            let de = De::node(&e.value);
            let loaded = match e.key.as_str() {
                "graph" => self.field(doc, de, &path).map(|g| spec.graph = g),
                "description" => self.field(doc, de, &path).map(|d| spec.description = d),
                "hosts" => match e.value.as_map() {
                    Some(hosts) => {
                        for h in hosts {
                            let path = [key("hosts"), key(&h.key)];
                            match self.field::<HostSpec>(doc, De::node(&h.value), &path) {
                                Some(host) => {
                                    spec.hosts.insert(h.key.clone(), host);
                                }
                                None => {
                                    self.unloaded.hosts.insert(h.key.clone());
                                }
                            }
                        }
                        Some(())
                    }
                    None => self.field(doc, de, &path).map(|h| spec.hosts = h),
                },
                "record" => {
                    let before = self.diags.len();
                    match self.field::<Option<crate::record::spec::RecordSpec>>(doc, de, &path) {
                        Some(record) => {
                            self.non_finite(&e.value);
                            (self.diags.len() == before).then(|| spec.record = record)
                        }
                        None => None,
                    }
                }
                "nodes" => match e.value.as_map() {
                    Some(nodes) => {
                        for n in nodes {
                            match self.node(doc, n) {
                                Some(node) => {
                                    spec.nodes.insert(n.key.clone(), node);
                                }
                                None => {
                                    self.unloaded.nodes.insert(n.key.clone());
                                }
                            }
                        }
                        Some(())
                    }
                    None => self.field(doc, de, &path).map(|n| spec.nodes = n),
                },
                _ => {
                    self.unknown_key(e, fields, "a graph file");
                    Some(())
                }
            };
            if loaded.is_none() {
                self.unloaded.fields.insert(e.key.clone());
            }
        }
        for required in ["graph", "nodes"] {
            if !entries.iter().any(|e| e.key == required) {
                let example = if required == "graph" {
                    "graph: my-graph"
                } else {
                    "nodes: { camera: { operator: ... } }"
                };
                self.diags.push(
                    Diagnostic::new(
                        self.file,
                        root.pos.pair(),
                        format!("missing field `{required}`"),
                    )
                    .with_help(format!("add `{example}` at the top level")),
                );
                self.unloaded.fields.insert(required.to_owned());
            }
        }
        spec
    }

    /// Reports every error of one node; the node when it has none.
    fn node(&mut self, doc: &Document, node: &Entry) -> Option<NodeSpec> {
        let base = [key("nodes"), key(&node.key)];
        let Some(entries) = node.value.as_map() else {
            return self.field::<NodeSpec>(doc, De::node(&node.value), &base);
        };
        let before = self.diags.len();
        let fields = struct_fields::<NodeSpec>();
        let mut config_file = None;
        for (i, e) in entries.iter().enumerate() {
            if !fields.contains(&e.key.as_str()) {
                self.unknown_key(e, fields, "a node");
                continue;
            }
            match (e.key.as_str(), e.value.as_map()) {
                ("inputs", Some(inputs)) => {
                    for input in inputs {
                        let path = [key("nodes"), key(&node.key), key("inputs"), key(&input.key)];
                        drop(self.field::<InputSpec>(doc, De::node(&input.value), &path));
                    }
                }
                (k, _) => {
                    // Each field alone: every field of a node has a default, so a one-entry map
                    // fails only for this field's own reasons.
                    let one = De {
                        pos: node.value.pos,
                        kind: Kind::Map(&entries[i..=i]),
                    };
                    let Some(one) = self.field::<NodeSpec>(doc, one, &base) else {
                        continue;
                    };
                    match k {
                        "config" => self.non_finite(&e.value),
                        "config_file" => config_file = one.config_file,
                        _ => {}
                    }
                }
            }
        }
        // The config file is read even when other fields failed, so that its own errors are
        // reported in the same run.
        let mut config = None;
        if let Some(written) = &config_file {
            if entries.iter().any(|e| e.key == "config") {
                self.diags.push(
                    Diagnostic::new(
                        self.file,
                        node.key_pos.pair(),
                        format!("node `{}` has both `config` and `config_file`", node.key),
                    )
                    .with_help(
                        "keep one: `config` holds the operator's configuration inline, \
                         `config_file` names a YAML or JSON file that holds it",
                    ),
                );
            } else {
                config = self.config_file(doc, &node.key, written);
            }
        }
        if self.diags.len() > before {
            return None;
        }
        let mut spec = self.field::<NodeSpec>(doc, De::node(&node.value), &base)?;
        if let Some((value, file)) = config {
            spec.config = value;
            self.config_files.insert(node.key.clone(), file);
        }
        Some(spec)
    }

    /// Reads and parses the `config_file:` of node `id` (as `written` in the graph file),
    /// reporting what is wrong: in the graph file when the file cannot be read, in the config
    /// file at its own line and column otherwise.
    fn config_file(
        &mut self,
        doc: &Document,
        id: &str,
        written: &str,
    ) -> Option<(serde_json::Value, ConfigFile)> {
        let at = doc
            .position(&[key("nodes"), key(id), key("config_file")])
            .pair();
        let dir = self.file.parent().unwrap_or(Path::new(""));
        let relative_help = || {
            let folder = if dir.as_os_str().is_empty() {
                "the current directory".to_owned()
            } else {
                format!("`{}`", dir.display())
            };
            format!(
                "`config_file` is a YAML or JSON file, relative to the graph file's folder ({folder})"
            )
        };
        if written.is_empty() {
            self.diags.push(
                Diagnostic::new(
                    self.file,
                    at,
                    format!("`config_file` of node `{id}` is empty"),
                )
                .with_help(relative_help()),
            );
            return None;
        }
        let path = dir.join(written);
        let in_file = |at: (usize, usize), message: &str| {
            Diagnostic::new(&path, at, format!("config file of node `{id}`: {message}"))
        };
        let text = match read_text(&path) {
            Ok(text) => text,
            Err(e) => {
                let d = match e {
                    ReadError::Open(e) | ReadError::Read(e) => Diagnostic::new(
                        self.file,
                        at,
                        format!(
                            "cannot read config file `{}` of node `{id}`: {e}",
                            path.display()
                        ),
                    )
                    .with_help(relative_help()),
                    ReadError::TooLarge => in_file(
                        (1, 1),
                        &format!("the file is larger than {} MiB", MAX_FILE_BYTES >> 20),
                    )
                    .with_help("configs are small; move large data into files the operator reads"),
                    ReadError::NotUtf8(at) => in_file(at, "the file is not valid UTF-8 text")
                        .with_help("save the file as UTF-8"),
                };
                self.diags.push(d);
                return None;
            }
        };
        let parsed = yaml::parse_as(&text, FileKind::Config);
        let mut problems = parsed.problems;
        if let Some(d) = &parsed.document {
            problems.extend(d.root().non_finite_floats());
        }
        let failed = !problems.is_empty();
        for p in problems {
            self.diags
                .push(in_file(p.pos.pair(), &p.message).with_optional_help(p.help));
        }
        let index = parsed.document.filter(|_| !failed)?;
        let config = match index.root().to_json() {
            Ok(config) => config,
            // Not reached: non-finite floats, the only failure, were reported above.
            Err(p) => {
                self.diags
                    .push(in_file(p.pos.pair(), &p.message).with_optional_help(p.help));
                return None;
            }
        };
        let absolute = std::path::absolute(&path).unwrap_or_else(|_| path.clone());
        let file = ConfigFile {
            path,
            absolute,
            text,
            index,
        };
        Some((config, file))
    }

    fn non_finite(&mut self, node: &Node) {
        for p in node.non_finite_floats() {
            self.diags.push(problem_diagnostic(self.file, p));
        }
    }
}

/// The field names serde accepts for struct `T` (what `deny_unknown_fields` would list).
fn struct_fields<'de, T: Deserialize<'de>>() -> &'static [&'static str] {
    struct Probe(&'static [&'static str]);
    impl<'de> de::Deserializer<'de> for &mut Probe {
        type Error = de::value::Error;
        fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Self::Error> {
            Err(de::Error::custom("probe"))
        }
        fn deserialize_struct<V: Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Self::Error> {
            self.0 = fields;
            Err(de::Error::custom("probe"))
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf option unit
            unit_struct newtype_struct seq tuple tuple_struct map enum identifier ignored_any
        }
    }
    let mut probe = Probe(&[]);
    let _ = T::deserialize(&mut probe);
    probe.0
}

// ---------------------------------------------------------------------------------------------
// A serde Deserializer over the positioned tree. Every error it returns carries the position of
// the innermost value (or key) it concerns.

#[derive(Debug, Clone, PartialEq)]
enum ErrorKind {
    InvalidType,
    InvalidValue,
    UnknownField,
    UnknownVariant,
    MissingField,
    Other,
}

#[derive(Debug)]
struct DeError {
    pos: Option<Pos>,
    kind: ErrorKind,
    message: String,
    help: Option<String>,
}

impl DeError {
    fn new(kind: ErrorKind, message: String, help: Option<String>) -> Self {
        Self {
            pos: None,
            kind,
            message,
            help,
        }
    }

    fn at(mut self, pos: Pos) -> Self {
        self.pos.get_or_insert(pos);
        self
    }
}

impl fmt::Display for DeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for DeError {}

impl de::Error for DeError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        let msg = msg.to_string();
        match msg.split_once(", expected ") {
            Some((m, exp)) => DeError::new(
                ErrorKind::Other,
                m.to_owned(),
                Some(format!("expected {exp}")),
            ),
            None => DeError::new(ErrorKind::Other, msg, None),
        }
    }

    fn invalid_type(unexp: de::Unexpected<'_>, exp: &dyn de::Expected) -> Self {
        DeError::new(
            ErrorKind::InvalidType,
            unexpected(unexp),
            Some(format!("expected {}", expected(exp))),
        )
    }

    fn invalid_value(unexp: de::Unexpected<'_>, exp: &dyn de::Expected) -> Self {
        DeError::new(
            ErrorKind::InvalidValue,
            unexpected(unexp),
            Some(format!("expected {}", expected(exp))),
        )
    }

    fn invalid_length(len: usize, exp: &dyn de::Expected) -> Self {
        DeError::new(
            ErrorKind::InvalidValue,
            format!("{len} elements"),
            Some(format!("expected {}", expected(exp))),
        )
    }

    fn unknown_variant(variant: &str, options: &'static [&'static str]) -> Self {
        DeError::new(
            ErrorKind::UnknownVariant,
            format!("`{variant}`"),
            Some(format!("expected one of {}", backticked(options))),
        )
    }

    fn unknown_field(field: &str, options: &'static [&'static str]) -> Self {
        let help = if options.is_empty() {
            "this map takes no fields".to_owned()
        } else {
            let suggestion = crate::graph::diagnostic::closest(field, options.iter().copied())
                .map(|c| format!("did you mean `{c}`? "))
                .unwrap_or_default();
            format!("{suggestion}expected one of {}", backticked(options))
        };
        DeError::new(
            ErrorKind::UnknownField,
            format!("unknown field `{field}`"),
            Some(help),
        )
    }

    fn missing_field(field: &'static str) -> Self {
        DeError::new(
            ErrorKind::MissingField,
            format!("missing field `{field}`"),
            Some(format!("add `{field}:`")),
        )
    }
}

fn unexpected(u: de::Unexpected<'_>) -> String {
    match u {
        de::Unexpected::Unit => "null".to_owned(),
        de::Unexpected::Float(f) if f.is_infinite() => {
            format!("floating point `{}inf`", if f < 0.0 { "-." } else { "." })
        }
        other => other.to_string(),
    }
}

fn expected(exp: &dyn de::Expected) -> String {
    let e = exp.to_string();
    match e.as_str() {
        s if s.starts_with("struct ") => "a map".to_owned(),
        "f32" | "f64" => "a number".to_owned(),
        "u8" => "an integer from 0 to 255".to_owned(),
        "u16" | "u32" | "u64" | "usize" => "a non-negative integer".to_owned(),
        "i8" | "i16" | "i32" | "i64" | "isize" => "an integer".to_owned(),
        "option" => "a value or null".to_owned(),
        "a boolean" => "`true` or `false`".to_owned(),
        _ => e,
    }
}

/// What a field accepts, where the type alone does not say it.
fn field_help(path: &[PathSegment]) -> Option<String> {
    let names: Vec<&str> = path
        .iter()
        .filter_map(|s| match s {
            PathSegment::Key(k) => Some(k.as_str()),
            PathSegment::Index(_) => None,
        })
        .collect();
    let help = match names.as_slice() {
        ["nodes", _, "rate_hz"] => {
            return Some(format!(
                "expected a number of steps per second in [{MIN_RATE_HZ}, {MAX_RATE_HZ}]"
            ));
        }
        ["nodes", _, "inputs", _, "queue"] => {
            return Some(format!("expected an integer from 1 to {MAX_QUEUE}"));
        }
        ["nodes", _, "rt", "priority"] => "expected an integer from 1 to 99 (SCHED_FIFO priority)",
        ["nodes", _, "deadline_ms"] | ["nodes", _, "inputs", _, "deadline_ms"] => {
            "expected a positive number of milliseconds"
        }
        ["nodes", _, "ready_timeout_s"] => "expected a positive number of seconds",
        _ => return None,
    };
    Some(help.to_owned())
}

struct LoadError {
    path: Vec<PathSegment>,
    error: DeError,
}

impl LoadError {
    fn into_diagnostic(self, file: &Path, doc: &Document) -> Diagnostic {
        let pos = self.error.pos.unwrap_or_else(|| doc.position(&self.path));
        let name = path_text(&self.path);
        let e = self.error;
        let message = match e.kind {
            ErrorKind::UnknownField => e.message,
            _ if name.is_empty() => e.message,
            ErrorKind::InvalidType => format!("wrong type for `{name}`: {}", e.message),
            ErrorKind::InvalidValue => format!("invalid value for `{name}`: {}", e.message),
            ErrorKind::UnknownVariant => format!("unknown value {} for `{name}`", e.message),
            ErrorKind::MissingField => format!("{} in `{name}`", e.message),
            ErrorKind::Other => format!("`{name}`: {}", e.message),
        };
        let help = match e.kind {
            ErrorKind::InvalidType | ErrorKind::InvalidValue => field_help(&self.path).or(e.help),
            _ => e.help,
        };
        Diagnostic::new(file, pos.pair(), message).with_optional_help(help)
    }
}

/// `nodes.cam.config.points[2]`.
pub(crate) fn path_text(path: &[PathSegment]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            PathSegment::Key(k) => {
                if !s.is_empty() {
                    s.push('.');
                }
                s.push_str(k);
            }
            PathSegment::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

fn deserialize<'a, T: Deserialize<'a>>(de: De<'a>, base: &[PathSegment]) -> Result<T, LoadError> {
    serde_path_to_error::deserialize(de).map_err(|e| {
        let mut path = base.to_vec();
        for seg in e.path().iter() {
            match seg {
                serde_path_to_error::Segment::Seq { index } => {
                    path.push(PathSegment::Index(*index))
                }
                serde_path_to_error::Segment::Map { key } => {
                    path.push(PathSegment::Key(key.clone()))
                }
                serde_path_to_error::Segment::Enum { .. } => {}
                serde_path_to_error::Segment::Unknown => break,
            }
        }
        LoadError {
            path,
            error: e.into_inner(),
        }
    })
}

#[derive(Clone, Copy)]
struct De<'a> {
    pos: Pos,
    kind: Kind<'a>,
}

#[derive(Clone, Copy)]
enum Kind<'a> {
    Scalar(&'a yaml::Scalar),
    Seq(&'a [Node]),
    Map(&'a [Entry]),
}

impl<'a> De<'a> {
    fn node(node: &'a Node) -> Self {
        let kind = match &node.value {
            Value::Scalar(s) => Kind::Scalar(s),
            Value::Seq(items) => Kind::Seq(items),
            Value::Map(entries) => Kind::Map(entries),
        };
        De {
            pos: node.pos,
            kind,
        }
    }

    fn is_null(&self) -> bool {
        matches!(self.kind, Kind::Scalar(s) if s.resolved == Resolved::Null)
    }
}

impl<'de> de::Deserializer<'de> for De<'de> {
    type Error = DeError;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        let pos = self.pos;
        let result = match self.kind {
            Kind::Scalar(s) => match s.resolved {
                Resolved::Null => visitor.visit_unit(),
                Resolved::Bool(b) => visitor.visit_bool(b),
                Resolved::Int(i) => visitor.visit_i64(i),
                Resolved::UInt(u) => visitor.visit_u64(u),
                Resolved::Float(f) => visitor.visit_f64(f),
                Resolved::Str => visitor.visit_borrowed_str(&s.text),
            },
            Kind::Seq(items) => visitor.visit_seq(SeqAccess {
                items: items.iter(),
            }),
            Kind::Map(entries) => visitor.visit_map(MapAccess {
                entries: entries.iter(),
                value: None,
            }),
        };
        result.map_err(|e| e.at(pos))
    }

    fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        let pos = self.pos;
        if self.is_null() {
            visitor.visit_none()
        } else {
            visitor.visit_some(self)
        }
        .map_err(|e| e.at(pos))
    }

    // Plain scalars that resolve to numbers or booleans are accepted where a string is expected
    // (`graph: 2024`), as the text was written.
    fn deserialize_str<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        match self.kind {
            Kind::Scalar(s) if s.resolved != Resolved::Null => visitor
                .visit_borrowed_str(&s.text)
                .map_err(|e: DeError| e.at(self.pos)),
            _ => self.deserialize_any(visitor),
        }
    }

    fn deserialize_string<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        self.deserialize_str(visitor)
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, DeError> {
        let pos = self.pos;
        match self.kind {
            Kind::Scalar(s) if s.resolved != Resolved::Null => {
                visitor.visit_enum(de::value::BorrowedStrDeserializer::<DeError>::new(&s.text))
            }
            Kind::Map(entries) if entries.len() == 1 => {
                visitor.visit_enum(de::value::MapAccessDeserializer::new(MapAccess {
                    entries: entries.iter(),
                    value: None,
                }))
            }
            _ => self.deserialize_any(visitor),
        }
        .map_err(|e| e.at(pos))
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        visitor: V,
    ) -> Result<V::Value, DeError> {
        let pos = self.pos;
        visitor.visit_newtype_struct(self).map_err(|e| e.at(pos))
    }

    // Serde's derived structs also accept sequences (fields in order); a graph file never means that.
    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, DeError> {
        match self.kind {
            Kind::Seq(_) => Err(de::Error::invalid_type(de::Unexpected::Seq, &visitor))
                .map_err(|e: DeError| e.at(self.pos)),
            _ => self.deserialize_any(visitor),
        }
    }

    fn deserialize_ignored_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        visitor.visit_unit()
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char bytes byte_buf unit unit_struct seq
        tuple tuple_struct map identifier
    }
}

struct SeqAccess<'a> {
    items: std::slice::Iter<'a, Node>,
}

impl<'de> de::SeqAccess<'de> for SeqAccess<'de> {
    type Error = DeError;

    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, DeError> {
        match self.items.next() {
            Some(n) => seed
                .deserialize(De::node(n))
                .map(Some)
                .map_err(|e| e.at(n.pos)),
            None => Ok(None),
        }
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.items.len())
    }
}

struct MapAccess<'a> {
    entries: std::slice::Iter<'a, Entry>,
    value: Option<&'a Node>,
}

impl<'de> de::MapAccess<'de> for MapAccess<'de> {
    type Error = DeError;

    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, DeError> {
        let Some(e) = self.entries.next() else {
            return Ok(None);
        };
        self.value = Some(&e.value);
        let key = de::value::BorrowedStrDeserializer::<DeError>::new(&e.key);
        seed.deserialize(key)
            .map(Some)
            .map_err(|err| err.at(e.key_pos))
    }

    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, DeError> {
        let node = self
            .value
            .take()
            .ok_or_else(|| de::Error::custom("a map value was read before its key"))?;
        seed.deserialize(De::node(node)).map_err(|e| e.at(node.pos))
    }

    fn size_hint(&self) -> Option<usize> {
        Some(self.entries.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn struct_fields_lists_serde_names() {
        assert_eq!(
            struct_fields::<GraphFile>(),
            ["graph", "description", "hosts", "record", "nodes"]
        );
        assert!(struct_fields::<NodeSpec>().contains(&"rate_hz"));
    }

    #[test]
    fn loads_a_small_graph() {
        let text = "graph: g\nnodes:\n  a:\n    operator: k\n    on_miss: hold\n    inputs: { x: b/y, z: { from: b/w, trigger: false } }\n  b: { operator: k, rate_hz: .inf }\n";
        let g = load_str(Path::new("g.yaml"), text).unwrap();
        assert_eq!(g.spec.nodes["a"].on_miss, crate::graph::MissPolicy::Hold);
        assert!(!g.spec.nodes["a"].inputs["z"].trigger);
        assert_eq!(g.spec.nodes["b"].rate_hz, Some(f64::INFINITY));
    }
}
