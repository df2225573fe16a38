//! YAML text to a tree in which every value and every map key keeps its line and column.
//!
//! Built on saphyr-parser's event parser. Scalars are resolved with the YAML 1.2 core schema
//! (`null`/`~`, `true`/`false`, decimal, `0x` and `0o` integers, floats with `.inf`/`.nan`,
//! anything else a string; quoted scalars are always strings). Aliases are expanded by copying
//! the anchored value, with a cap on the expanded size. Duplicate keys, nesting deeper than
//! [`MAX_DEPTH`], several documents and (for a graph file) a top level that is not a map are
//! reported.
//!
//! [`parse`] reads a graph file; [`parse_config`] reads a node's `config_file:`, whose top level
//! may be any value (JSON text is YAML too, so JSON config files read the same way).
//!
//! ```
//! use dexflow_runtime::catalog::PathSegment;
//! use dexflow_runtime::graph::yaml::{self, Pos};
//!
//! let parsed = yaml::parse("graph: demo\nnodes:\n  cam: { rate_hz: 60 }\n");
//! assert!(parsed.problems.is_empty());
//! let doc = parsed.document.unwrap();
//! let path = [PathSegment::Key("nodes".into()), PathSegment::Key("cam".into()), PathSegment::Key("rate_hz".into())];
//! assert_eq!(doc.position(&path), Pos { line: 3, col: 19 });
//! assert_eq!(doc.key_position(&path), Pos { line: 3, col: 10 });
//! assert_eq!(doc.root().to_json().unwrap()["nodes"]["cam"]["rate_hz"], 60);
//! ```

use std::borrow::Cow;
use std::collections::HashMap;

use saphyr_parser::{Event, Parser, ScalarStyle, Span, Tag};

use crate::catalog::PathSegment;

/// Deepest nesting of sequences and maps accepted. Graph files need a handful of levels; the cap
/// keeps every recursive walk over the tree (and serde's) far from the end of the stack.
pub const MAX_DEPTH: usize = 64;

/// Largest number of values (scalars, sequences, maps, map entries) a document may hold after
/// aliases are expanded. Guards against alias bombs (`a: &a [..], b: &b [*a, *a, ..]`).
pub const MAX_VALUES: usize = 500_000;

/// A position in the text: 1-based line and 1-based column, counted in characters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Pos {
    /// Line, 1-based.
    pub line: usize,
    /// Column, 1-based, in characters.
    pub col: usize,
}

impl Pos {
    /// `(line, col)`.
    pub fn pair(self) -> (usize, usize) {
        (self.line, self.col)
    }

    fn of(m: &saphyr_parser::Marker) -> Self {
        Pos {
            line: m.line().max(1),
            col: m.col() + 1,
        }
    }
}

impl std::fmt::Display for Pos {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.line, self.col)
    }
}

/// One value with the position where it starts (for a block map: its first key).
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    /// Where the value starts in the text (for an alias: where the alias is used).
    pub pos: Pos,
    /// The value.
    pub value: Value,
}

/// A YAML value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A scalar, with its text and its resolved type.
    Scalar(Scalar),
    /// A sequence.
    Seq(Vec<Node>),
    /// A map, in the order of the text; keys are unique.
    Map(Vec<Entry>),
}

/// A scalar: its text (after unquoting and folding) and what the core schema makes of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Scalar {
    /// The scalar's content.
    pub text: String,
    /// What the text resolves to.
    pub resolved: Resolved,
}

/// The type a scalar resolves to under the YAML 1.2 core schema.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Resolved {
    /// `null`, `Null`, `NULL`, `~` or nothing.
    Null,
    /// `true` / `false` (also capitalised or upper case).
    Bool(bool),
    /// A negative integer.
    Int(i64),
    /// A non-negative integer.
    UInt(u64),
    /// A float, including `.inf`, `-.inf` and `.nan` (and integers too large for 64 bits).
    Float(f64),
    /// A string: the scalar's text.
    Str,
}

/// One entry of a map.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    /// The key's text.
    pub key: String,
    /// Where the key starts.
    pub key_pos: Pos,
    /// The value.
    pub value: Node,
}

/// Something wrong in the YAML text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// Where it is.
    pub pos: Pos,
    /// What is wrong.
    pub message: String,
    /// What would be accepted, when that is knowable.
    pub help: Option<String>,
    /// For a duplicate key: the path of the map holding it, the key, and its first position.
    pub duplicate: Option<Box<Duplicate>>,
}

/// Details of a duplicate map key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Duplicate {
    /// Path of the map that holds the key twice.
    pub map: Vec<PathSegment>,
    /// The key.
    pub key: String,
    /// Where it first appears.
    pub first: Pos,
}

/// A parsed document: a map at the top level for a graph file, any value for a config file.
#[derive(Debug, Clone, PartialEq)]
pub struct Document {
    root: Node,
}

/// What a parsed text is: it decides what the top level may be and how messages name the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    /// A graph file: the top level is a map with `graph:` and `nodes:`.
    Graph,
    /// A node's `config_file:`: any value; an empty file is `null` (as an absent `config:`).
    Config,
}

impl FileKind {
    /// `graph file` / `config file`.
    pub fn noun(self) -> &'static str {
        match self {
            FileKind::Graph => "graph file",
            FileKind::Config => "config file",
        }
    }
}

/// The result of [`parse`]: the document when the text could be read as one, and every problem
/// found. Problems such as duplicate keys leave a usable document (the later entry is dropped).
#[derive(Debug, Clone, PartialEq)]
pub struct Parsed {
    /// The document; `None` after a syntax error or when the top level is not a map.
    pub document: Option<Document>,
    /// Everything wrong, in the order found.
    pub problems: Vec<Problem>,
}

impl Document {
    /// The top-level value (always a map for a graph file).
    pub fn root(&self) -> &Node {
        &self.root
    }

    /// The node at `path`, if it exists.
    pub fn get(&self, path: &[PathSegment]) -> Option<&Node> {
        let (node, used) = self.deepest(path);
        (used == path.len()).then_some(node)
    }

    /// Position of the deepest element of `path` that exists: the value itself when the whole
    /// path exists, otherwise the innermost existing container (for a missing field, its map).
    pub fn position(&self, path: &[PathSegment]) -> Pos {
        self.deepest(path).0.pos
    }

    /// Like [`Document::position`], but when the whole path exists and ends in a map key, the
    /// position of that key rather than of its value (for errors about the key itself).
    pub fn key_position(&self, path: &[PathSegment]) -> Pos {
        if let Some((PathSegment::Key(key), parent)) = path.split_last() {
            let (node, used) = self.deepest(parent);
            if used == parent.len()
                && let Value::Map(entries) = &node.value
                && let Some(e) = entries.iter().find(|e| &e.key == key)
            {
                return e.key_pos;
            }
        }
        self.position(path)
    }

    fn deepest(&self, path: &[PathSegment]) -> (&Node, usize) {
        let mut node = &self.root;
        for (i, seg) in path.iter().enumerate() {
            let next = match (&node.value, seg) {
                (Value::Map(entries), PathSegment::Key(k)) => {
                    entries.iter().find(|e| &e.key == k).map(|e| &e.value)
                }
                (Value::Seq(items), PathSegment::Index(i)) => items.get(*i),
                _ => None,
            };
            match next {
                Some(n) => node = n,
                None => return (node, i),
            }
        }
        (node, path.len())
    }
}

impl Node {
    /// The entries when this is a map.
    pub fn as_map(&self) -> Option<&[Entry]> {
        match &self.value {
            Value::Map(e) => Some(e),
            _ => None,
        }
    }

    /// The value as JSON. Fails at the first float that JSON cannot hold (`.inf`, `.nan`).
    pub fn to_json(&self) -> Result<serde_json::Value, Problem> {
        use serde_json::Value as J;
        Ok(match &self.value {
            Value::Scalar(s) => match s.resolved {
                Resolved::Null => J::Null,
                Resolved::Bool(b) => J::Bool(b),
                Resolved::Int(i) => J::from(i),
                Resolved::UInt(u) => J::from(u),
                Resolved::Float(f) => match serde_json::Number::from_f64(f) {
                    Some(n) => J::Number(n),
                    None => return Err(non_finite(self.pos, &s.text)),
                },
                Resolved::Str => J::String(s.text.clone()),
            },
            Value::Seq(items) => {
                J::Array(items.iter().map(Node::to_json).collect::<Result<_, _>>()?)
            }
            Value::Map(entries) => J::Object(
                entries
                    .iter()
                    .map(|e| Ok((e.key.clone(), e.value.to_json()?)))
                    .collect::<Result<_, Problem>>()?,
            ),
        })
    }

    /// Every float in this value that JSON cannot hold (`.inf`, `.nan`), as problems.
    pub fn non_finite_floats(&self) -> Vec<Problem> {
        let mut out = Vec::new();
        let mut todo = vec![self];
        while let Some(n) = todo.pop() {
            match &n.value {
                Value::Scalar(Scalar {
                    resolved: Resolved::Float(f),
                    text,
                }) if !f.is_finite() => {
                    out.push(non_finite(n.pos, text));
                }
                Value::Scalar(_) => {}
                Value::Seq(items) => todo.extend(items.iter().rev()),
                Value::Map(entries) => todo.extend(entries.iter().rev().map(|e| &e.value)),
            }
        }
        out
    }
}

fn non_finite(pos: Pos, text: &str) -> Problem {
    Problem {
        pos,
        message: format!("`{text}` cannot be stored here: JSON values have no infinity or NaN"),
        help: Some("use a finite number".to_owned()),
        duplicate: None,
    }
}

/// Resolves a plain (unquoted, untagged) scalar with the YAML 1.2 core schema.
///
/// ```
/// use dexflow_runtime::graph::yaml::{resolve_plain, Resolved};
/// assert_eq!(resolve_plain("~"), Resolved::Null);
/// assert_eq!(resolve_plain("0x1F"), Resolved::UInt(31));
/// assert_eq!(resolve_plain("-12"), Resolved::Int(-12));
/// assert_eq!(resolve_plain("-.inf"), Resolved::Float(f64::NEG_INFINITY));
/// assert_eq!(resolve_plain("yes"), Resolved::Str);
/// ```
pub fn resolve_plain(text: &str) -> Resolved {
    match text {
        "" | "~" | "null" | "Null" | "NULL" => return Resolved::Null,
        "true" | "True" | "TRUE" => return Resolved::Bool(true),
        "false" | "False" | "FALSE" => return Resolved::Bool(false),
        ".nan" | ".NaN" | ".NAN" => return Resolved::Float(f64::NAN),
        ".inf" | ".Inf" | ".INF" | "+.inf" | "+.Inf" | "+.INF" => {
            return Resolved::Float(f64::INFINITY);
        }
        "-.inf" | "-.Inf" | "-.INF" => return Resolved::Float(f64::NEG_INFINITY),
        _ => {}
    }
    if let Some(hex) = text.strip_prefix("0x")
        && !hex.is_empty()
        && hex.bytes().all(|b| b.is_ascii_hexdigit())
    {
        return radix_int(hex, 16);
    }
    if let Some(oct) = text.strip_prefix("0o")
        && !oct.is_empty()
        && oct.bytes().all(|b| (b'0'..=b'7').contains(&b))
    {
        return radix_int(oct, 8);
    }
    let (negative, digits) = match text.as_bytes().first() {
        Some(b'-') => (true, &text[1..]),
        Some(b'+') => (false, &text[1..]),
        _ => (false, text),
    };
    if !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()) {
        return match digits.parse::<u64>() {
            Ok(0) => Resolved::UInt(0),
            Ok(v) if negative => match i64::try_from(-i128::from(v)) {
                Ok(i) => Resolved::Int(i),
                Err(_) => Resolved::Float(-(v as f64)),
            },
            Ok(v) => Resolved::UInt(v),
            // Too large for 64 bits: keep the magnitude as a float.
            Err(_) => Resolved::Float(text.parse().unwrap_or(f64::INFINITY)),
        };
    }
    if is_core_float(digits)
        && let Ok(f) = text.parse::<f64>()
    {
        return Resolved::Float(f);
    }
    Resolved::Str
}

fn radix_int(digits: &str, radix: u32) -> Resolved {
    match u64::from_str_radix(digits, radix) {
        Ok(v) => Resolved::UInt(v),
        Err(_) => {
            let mut f = 0.0f64;
            for c in digits.chars() {
                f = f * f64::from(radix) + f64::from(c.to_digit(radix).unwrap_or(0));
            }
            Resolved::Float(f)
        }
    }
}

/// `( \. [0-9]+ | [0-9]+ ( \. [0-9]* )? ) ( [eE] [-+]? [0-9]+ )?` (the sign is already gone).
fn is_core_float(s: &str) -> bool {
    let b = s.as_bytes();
    let mut i = 0;
    let digits = |i: &mut usize| {
        let start = *i;
        while *i < b.len() && b[*i].is_ascii_digit() {
            *i += 1;
        }
        *i - start
    };
    if b.first() == Some(&b'.') {
        i = 1;
        if digits(&mut i) == 0 {
            return false;
        }
    } else {
        if digits(&mut i) == 0 {
            return false;
        }
        if b.get(i) == Some(&b'.') {
            i += 1;
            digits(&mut i);
        }
    }
    if matches!(b.get(i), Some(b'e' | b'E')) {
        i += 1;
        if matches!(b.get(i), Some(b'+' | b'-')) {
            i += 1;
        }
        if digits(&mut i) == 0 {
            return false;
        }
    }
    i == b.len()
}

/// Parses a graph file's YAML text into a [`Document`], collecting every problem it can.
pub fn parse(text: &str) -> Parsed {
    parse_as(text, FileKind::Graph)
}

/// Parses a config file (YAML or JSON) into a [`Document`] whose root is the config value.
///
/// ```
/// use dexflow_runtime::graph::yaml::{self, Pos};
///
/// let parsed = yaml::parse_config("{\n\t\"width\": 1280,\n\t\"modes\": [\"rgb\", \"depth\"]\n}\n");
/// assert!(parsed.problems.is_empty(), "{:?}", parsed.problems);
/// let doc = parsed.document.unwrap();
/// assert_eq!(doc.root().to_json().unwrap()["modes"][1], "depth");
/// assert_eq!(doc.position(&[dexflow_runtime::catalog::PathSegment::Key("width".into())]), Pos { line: 2, col: 11 });
/// assert_eq!(yaml::parse_config("# nothing\n").document.unwrap().root().to_json().unwrap(), serde_json::Value::Null);
/// ```
pub fn parse_config(text: &str) -> Parsed {
    parse_as(text, FileKind::Config)
}

/// Parses YAML text as a file of kind `kind`, collecting every problem it can.
pub fn parse_as(text: &str, kind: FileKind) -> Parsed {
    let mut b = Builder {
        kind,
        text,
        stack: Vec::new(),
        anchors: HashMap::new(),
        root: None,
        values: 0,
        problems: Vec::new(),
        fatal: false,
    };
    let mut parser = Parser::new_from_str(text);
    let mut documents = 0usize;
    while let Some(event) = parser.next_event() {
        let (event, span) = match event {
            Ok(e) => e,
            Err(e) => {
                let (message, help) = explain_scan_error(e.info(), kind);
                b.fail(Pos::of(e.marker()), message, help);
                break;
            }
        };
        let pos = Pos::of(&span.start);
        match event {
            Event::Nothing | Event::StreamStart | Event::DocumentEnd => {}
            Event::StreamEnd => break,
            Event::DocumentStart(_) => {
                documents += 1;
                if documents > 1 {
                    b.fail(
                        pos,
                        format!(
                            "a {} holds one YAML document, this is a second one",
                            kind.noun()
                        ),
                        Some(
                            "remove the `---` line and what follows, or move it to its own file"
                                .to_owned(),
                        ),
                    );
                }
            }
            Event::Scalar(value, style, anchor, tag) => {
                b.scalar(pos, value, style, anchor, tag.as_deref())
            }
            Event::Alias(id) => b.alias(pos, id, span),
            Event::SequenceStart(anchor, tag) => b.open(pos, anchor, tag.as_deref(), false),
            Event::MappingStart(anchor, tag) => b.open(pos, anchor, tag.as_deref(), true),
            Event::SequenceEnd | Event::MappingEnd => b.close(),
        }
        if b.fatal {
            break;
        }
    }
    b.finish()
}

fn explain_scan_error(info: &str, kind: FileKind) -> (String, Option<String>) {
    let help = if info.contains("tab") {
        Some("indent with spaces: YAML does not allow tabs for indentation".to_owned())
    } else if info.contains("mapping values are not allowed") {
        Some("check the indentation, or quote a value that contains `: `".to_owned())
    } else if info.contains("recursion limit") {
        Some(flatten_help(kind))
    } else if info.contains("unknown anchor") {
        Some("define the anchor (`&name`) before using the alias (`*name`)".to_owned())
    } else if info.contains("did not find expected")
        || info.contains("unclosed")
        || info.contains("end of stream")
    {
        Some("check brackets, braces and quotes are closed".to_owned())
    } else {
        None
    };
    let message = if info.contains("recursion limit") {
        format!("values are nested too deeply ({info})")
    } else {
        format!("invalid YAML: {info}")
    };
    (message, help)
}

fn flatten_help(kind: FileKind) -> String {
    format!(
        "flatten the structure: {}s need only a few levels",
        kind.noun()
    )
}

struct Builder<'t> {
    kind: FileKind,
    text: &'t str,
    stack: Vec<Frame>,
    anchors: HashMap<usize, (Node, usize)>,
    root: Option<Node>,
    values: usize,
    problems: Vec<Problem>,
    fatal: bool,
}

struct Frame {
    pos: Pos,
    anchor: usize,
    /// Values inside this collection, itself included.
    size: usize,
    kind: FrameKind,
}

enum FrameKind {
    Seq(Vec<Node>),
    Map {
        entries: Vec<Entry>,
        key: KeyState,
        seen: HashMap<String, Pos>,
    },
}

enum KeyState {
    Want,
    Have(String, Pos),
    /// The key was refused (duplicate, not a scalar): drop its value.
    Skip,
}

impl Builder<'_> {
    fn fail(&mut self, pos: Pos, message: String, help: Option<String>) {
        self.problem(pos, message, help);
        self.fatal = true;
    }

    fn problem(&mut self, pos: Pos, message: String, help: Option<String>) {
        self.problems.push(Problem {
            pos,
            message,
            help,
            duplicate: None,
        });
    }

    fn count(&mut self, pos: Pos, n: usize) -> bool {
        self.values = self.values.saturating_add(n);
        if self.values > MAX_VALUES {
            self.fail(
                pos,
                format!(
                    "the document holds more than {MAX_VALUES} values (counting expanded aliases)"
                ),
                Some(format!(
                    "{}s are small: remove aliases that copy large values many times",
                    self.kind.noun()
                )),
            );
            return false;
        }
        true
    }

    fn scalar(
        &mut self,
        pos: Pos,
        value: Cow<'_, str>,
        style: ScalarStyle,
        anchor: usize,
        tag: Option<&Tag>,
    ) {
        if !self.count(pos, 1) {
            return;
        }
        let text = value.into_owned();
        let resolved = match tag {
            None if style == ScalarStyle::Plain => resolve_plain(&text),
            None => Resolved::Str,
            Some(tag) => self.resolve_tagged(pos, &text, style, tag),
        };
        self.finish_node(
            Node {
                pos,
                value: Value::Scalar(Scalar { text, resolved }),
            },
            1,
            anchor,
        );
    }

    fn resolve_tagged(&mut self, pos: Pos, text: &str, style: ScalarStyle, tag: &Tag) -> Resolved {
        let untagged = if style == ScalarStyle::Plain {
            resolve_plain(text)
        } else {
            Resolved::Str
        };
        if !tag.is_yaml_core_schema() {
            self.problem(
                pos,
                format!("unsupported tag `{}`", tag_name(tag)),
                Some(tag_help(self.kind)),
            );
            return untagged;
        }
        let as_plain = resolve_plain(text);
        let (ok, resolved) = match tag.suffix.as_str() {
            "str" => (true, Resolved::Str),
            "null" => (as_plain == Resolved::Null, Resolved::Null),
            "bool" => (matches!(as_plain, Resolved::Bool(_)), as_plain),
            "int" => (
                matches!(as_plain, Resolved::Int(_) | Resolved::UInt(_)),
                as_plain,
            ),
            "float" => match as_plain {
                Resolved::Float(_) => (true, as_plain),
                Resolved::Int(i) => (true, Resolved::Float(i as f64)),
                Resolved::UInt(u) => (true, Resolved::Float(u as f64)),
                _ => (false, as_plain),
            },
            _ => {
                self.problem(
                    pos,
                    format!("unsupported tag `{}` on a scalar", tag_name(tag)),
                    Some(tag_help(self.kind)),
                );
                return untagged;
            }
        };
        if !ok {
            self.problem(
                pos,
                format!("`{text}` is not a valid `{}`", tag_name(tag)),
                Some(format!(
                    "write a value of that type, or remove the tag (it would read as {})",
                    describe(untagged)
                )),
            );
            return untagged;
        }
        resolved
    }

    fn alias(&mut self, pos: Pos, id: usize, span: Span) {
        let Some((node, size)) = self.anchors.get(&id) else {
            let name = self.text_of(span);
            self.fail(
                pos,
                format!("alias `{name}` refers to a value that contains it"),
                Some(
                    "an alias may only copy a value that is complete where the alias appears"
                        .to_owned(),
                ),
            );
            return;
        };
        let (mut node, size) = (node.clone(), *size);
        if !self.count(pos, size) {
            return;
        }
        node.pos = pos;
        self.finish_node(node, size, 0);
    }

    fn open(&mut self, pos: Pos, anchor: usize, tag: Option<&Tag>, map: bool) {
        if !self.count(pos, 1) {
            return;
        }
        if self.stack.len() >= MAX_DEPTH {
            self.fail(
                pos,
                format!("values are nested more than {MAX_DEPTH} levels deep"),
                Some(flatten_help(self.kind)),
            );
            return;
        }
        if let Some(tag) = tag {
            let expected = if map { "map" } else { "seq" };
            if !(tag.is_yaml_core_schema() && tag.suffix == expected) {
                self.problem(
                    pos,
                    format!("unsupported tag `{}`", tag_name(tag)),
                    Some(tag_help(self.kind)),
                );
            }
        }
        let kind = if map {
            FrameKind::Map {
                entries: Vec::new(),
                key: KeyState::Want,
                seen: HashMap::new(),
            }
        } else {
            FrameKind::Seq(Vec::new())
        };
        self.stack.push(Frame {
            pos,
            anchor,
            size: 1,
            kind,
        });
    }

    fn close(&mut self) {
        let Some(frame) = self.stack.pop() else {
            return;
        };
        let value = match frame.kind {
            FrameKind::Seq(items) => Value::Seq(items),
            FrameKind::Map { entries, .. } => Value::Map(entries),
        };
        self.finish_node(
            Node {
                pos: frame.pos,
                value,
            },
            frame.size,
            frame.anchor,
        );
    }

    fn finish_node(&mut self, node: Node, size: usize, anchor: usize) {
        if anchor != 0 {
            self.anchors.insert(anchor, (node.clone(), size));
        }
        let depth = self.stack.len();
        let Some(top) = self.stack.last_mut() else {
            if self.root.is_none() {
                self.root = Some(node);
            }
            return;
        };
        let (entries, key, seen) = match &mut top.kind {
            FrameKind::Seq(items) => {
                items.push(node);
                top.size += size;
                return;
            }
            FrameKind::Map { entries, key, seen } => (entries, key, seen),
        };
        match std::mem::replace(key, KeyState::Want) {
            KeyState::Want => match node.value {
                Value::Scalar(s) => match seen.get(&s.text) {
                    Some(&first) => {
                        *key = KeyState::Skip;
                        let map = self.path_of(depth - 1);
                        self.problems.push(Problem {
                            pos: node.pos,
                            message: format!(
                                "duplicate key `{}` (first defined at {first})",
                                s.text
                            ),
                            help: Some(
                                "each key may appear once in a map: remove or rename one"
                                    .to_owned(),
                            ),
                            duplicate: Some(Box::new(Duplicate {
                                map,
                                key: s.text,
                                first,
                            })),
                        });
                    }
                    None => {
                        seen.insert(s.text.clone(), node.pos);
                        *key = KeyState::Have(s.text, node.pos);
                        top.size += 1;
                    }
                },
                _ => {
                    *key = KeyState::Skip;
                    self.problem(
                        node.pos,
                        "a map key must be a scalar, not a sequence or a map".to_owned(),
                        Some("use a plain name as the key".to_owned()),
                    );
                }
            },
            KeyState::Have(k, key_pos) => {
                entries.push(Entry {
                    key: k,
                    key_pos,
                    value: node,
                });
                top.size += size;
            }
            KeyState::Skip => {}
        }
    }

    /// Path from the root to the collection at `stack[depth]`.
    fn path_of(&self, depth: usize) -> Vec<PathSegment> {
        self.stack[..depth]
            .iter()
            .map(|f| match &f.kind {
                FrameKind::Seq(items) => PathSegment::Index(items.len()),
                FrameKind::Map {
                    key: KeyState::Have(k, _),
                    ..
                } => PathSegment::Key(k.clone()),
                FrameKind::Map { .. } => PathSegment::Key(String::new()),
            })
            .collect()
    }

    fn text_of(&self, span: Span) -> String {
        let s: String = self
            .text
            .chars()
            .skip(span.start.index())
            .take(span.len().min(200))
            .collect();
        if s.is_empty() { "*".to_owned() } else { s }
    }

    fn finish(mut self) -> Parsed {
        if self.fatal {
            return Parsed {
                document: None,
                problems: self.problems,
            };
        }
        let document = match self.root.take() {
            // An empty config file is no config, as an absent `config:` is.
            None if self.kind == FileKind::Config => Some(Document {
                root: Node {
                    pos: Pos { line: 1, col: 1 },
                    value: Value::Scalar(Scalar {
                        text: String::new(),
                        resolved: Resolved::Null,
                    }),
                },
            }),
            Some(root) if self.kind == FileKind::Config => Some(Document { root }),
            None => {
                self.problem(
                    Pos { line: 1, col: 1 },
                    "the file is empty".to_owned(),
                    Some(
                        "a graph file is a map with at least `graph: <name>` and `nodes:`"
                            .to_owned(),
                    ),
                );
                None
            }
            Some(
                root @ Node {
                    value: Value::Map(_),
                    ..
                },
            ) => Some(Document { root }),
            Some(root) => {
                let found = match &root.value {
                    Value::Seq(_) => "a sequence".to_owned(),
                    Value::Scalar(s) if s.resolved == Resolved::Null => "nothing".to_owned(),
                    Value::Scalar(s) => describe(s.resolved),
                    Value::Map(_) => unreachable!("handled above"),
                };
                self.problem(
                    root.pos,
                    format!("the top level of a graph file must be a map, found {found}"),
                    Some("start with `graph: <name>` followed by `nodes:`".to_owned()),
                );
                None
            }
        };
        Parsed {
            document,
            problems: self.problems,
        }
    }
}

fn tag_help(kind: FileKind) -> String {
    format!(
        "{}s use untagged values (or `!!str`, `!!int`, `!!float`, `!!bool`, `!!null`)",
        kind.noun()
    )
}

fn tag_name(tag: &Tag) -> String {
    if tag.is_yaml_core_schema() {
        format!("!!{}", tag.suffix)
    } else if tag.handle == "!" {
        format!("!{}", tag.suffix)
    } else {
        format!("{}{}", tag.handle, tag.suffix)
    }
}

fn describe(r: Resolved) -> String {
    match r {
        Resolved::Null => "null",
        Resolved::Bool(_) => "a boolean",
        Resolved::Int(_) | Resolved::UInt(_) => "an integer",
        Resolved::Float(_) => "a float",
        Resolved::Str => "a string",
    }
    .to_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(k: &str) -> PathSegment {
        PathSegment::Key(k.to_owned())
    }

    #[test]
    fn core_schema_scalars() {
        let cases = [
            ("null", Resolved::Null),
            ("", Resolved::Null),
            ("True", Resolved::Bool(true)),
            ("FALSE", Resolved::Bool(false)),
            ("0", Resolved::UInt(0)),
            ("-0", Resolved::UInt(0)),
            ("+7", Resolved::UInt(7)),
            ("-9223372036854775808", Resolved::Int(i64::MIN)),
            ("0o17", Resolved::UInt(15)),
            ("0xff", Resolved::UInt(255)),
            ("1.5", Resolved::Float(1.5)),
            ("1.", Resolved::Float(1.0)),
            (".5", Resolved::Float(0.5)),
            ("-2e3", Resolved::Float(-2000.0)),
            ("1e+2", Resolved::Float(100.0)),
            (".Inf", Resolved::Float(f64::INFINITY)),
            ("yes", Resolved::Str),
            ("0x", Resolved::Str),
            ("0o8", Resolved::Str),
            ("1_000", Resolved::Str),
            ("inf", Resolved::Str),
            ("nan", Resolved::Str),
            ("1e", Resolved::Str),
            (".", Resolved::Str),
            ("-", Resolved::Str),
            ("12:30", Resolved::Str),
        ];
        for (text, want) in cases {
            assert_eq!(resolve_plain(text), want, "{text}");
        }
        assert!(matches!(resolve_plain(".nan"), Resolved::Float(f) if f.is_nan()));
        assert_eq!(
            resolve_plain("18446744073709551616"),
            Resolved::Float(18446744073709551616.0)
        );
    }

    #[test]
    fn quoted_and_tagged_scalars() {
        let p = parse("a: '1'\nb: \"true\"\nc: !!str 12\nd: !!float 3\ne: !!int x\n");
        assert_eq!(p.problems.len(), 1, "{:?}", p.problems);
        assert_eq!(p.problems[0].pos, Pos { line: 5, col: 4 });
        let j = p.document.unwrap().root().to_json().unwrap();
        assert_eq!(
            j,
            serde_json::json!({"a": "1", "b": "true", "c": "12", "d": 3.0, "e": "x"})
        );
    }

    #[test]
    fn positions_of_keys_values_and_missing_fields() {
        let doc = parse("graph: g\nnodes:\n  cam:\n    rate_hz: 60\n    list: [1, {x: 2}]\n")
            .document
            .unwrap();
        assert_eq!(doc.position(&[key("graph")]), Pos { line: 1, col: 8 });
        assert_eq!(doc.key_position(&[key("graph")]), Pos { line: 1, col: 1 });
        assert_eq!(
            doc.position(&[key("nodes"), key("cam"), key("rate_hz")]),
            Pos { line: 4, col: 14 }
        );
        // Missing field: its map.
        assert_eq!(
            doc.position(&[key("nodes"), key("cam"), key("nope")]),
            Pos { line: 4, col: 5 }
        );
        let x = [
            key("nodes"),
            key("cam"),
            key("list"),
            PathSegment::Index(1),
            key("x"),
        ];
        assert_eq!(doc.position(&x), Pos { line: 5, col: 19 });
        assert_eq!(doc.key_position(&x), Pos { line: 5, col: 16 });
        let past = [key("nodes"), key("cam"), key("list"), PathSegment::Index(7)];
        assert_eq!(doc.position(&past), Pos { line: 5, col: 11 });
    }

    #[test]
    fn duplicate_keys_report_both_positions() {
        let p = parse("a: 1\nb:\n  x: 1\n  x: 2\na: 3\n");
        let dups: Vec<_> = p
            .problems
            .iter()
            .map(|p| *p.duplicate.clone().unwrap())
            .collect();
        assert_eq!(dups.len(), 2);
        assert_eq!(dups[0].map, vec![key("b")]);
        assert_eq!(dups[0].first, Pos { line: 3, col: 3 });
        assert_eq!(p.problems[0].pos, Pos { line: 4, col: 3 });
        assert_eq!(dups[1].map, Vec::<PathSegment>::new());
        assert_eq!(p.problems[1].pos, Pos { line: 5, col: 1 });
        // The first entry is kept.
        assert_eq!(
            p.document.unwrap().root().to_json().unwrap(),
            serde_json::json!({"a": 1, "b": {"x": 1}})
        );
    }

    #[test]
    fn aliases_copy_and_bombs_are_capped() {
        let p = parse("a: &x {k: [1, 2]}\nb: *x\n");
        assert!(p.problems.is_empty());
        let doc = p.document.unwrap();
        assert_eq!(
            doc.root().to_json().unwrap()["b"],
            serde_json::json!({"k": [1, 2]})
        );
        assert_eq!(doc.position(&[key("b")]), Pos { line: 2, col: 4 });

        let mut bomb = String::from("a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n");
        for i in 1..10 {
            let refs = vec![format!("*a{}", i - 1); 10].join(", ");
            bomb.push_str(&format!("a{i}: &a{i} [{refs}]\n"));
        }
        let p = parse(&bomb);
        assert!(p.document.is_none());
        assert!(
            p.problems[0].message.contains("more than"),
            "{:?}",
            p.problems
        );

        let p = parse("a: &a [*a]\n");
        assert!(p.document.is_none());
        assert!(p.problems[0].message.contains("`*a`"), "{:?}", p.problems);
    }

    #[test]
    fn structure_errors() {
        assert!(parse("").problems[0].message.contains("empty"));
        assert!(parse("- a\n").problems[0].message.contains("must be a map"));
        assert!(
            parse("a: 1\n---\nb: 2\n").problems[0]
                .message
                .contains("one YAML document")
        );
        let deep = "[".repeat(100_000);
        let p = parse(&deep);
        assert!(p.problems[0].message.contains("nested"), "{:?}", p.problems);
        let deep = "- ".repeat(100_000);
        let p = parse(&deep);
        assert!(p.problems[0].message.contains("nested"), "{:?}", p.problems);
        let p = parse("a: [1, 2\n");
        assert!(
            p.problems[0].message.starts_with("invalid YAML"),
            "{:?}",
            p.problems
        );
    }

    #[test]
    fn config_files_take_any_top_level_value_and_name_themselves() {
        let list = parse_config("- 1\n- two\n");
        assert!(list.problems.is_empty(), "{:?}", list.problems);
        assert_eq!(
            list.document.unwrap().root().to_json().unwrap(),
            serde_json::json!([1, "two"])
        );
        // Compact JSON (no space after `:`) and tabs between tokens are JSON, and read as such.
        let json = parse_config("{\"a\":{\"b\":[1,2.5,null,true]},\t\"c\":\"\\u00e9\\/\"}");
        assert!(json.problems.is_empty(), "{:?}", json.problems);
        assert_eq!(
            json.document.unwrap().root().to_json().unwrap(),
            serde_json::json!({"a": {"b": [1, 2.5, null, true]}, "c": "é/"})
        );
        assert_eq!(
            parse_config("").document.unwrap().root().to_json().unwrap(),
            serde_json::Value::Null
        );
        // Messages name a config file as such; a graph file still wants a map.
        let two = parse_config("a: 1\n---\nb: 2\n");
        assert_eq!(
            two.problems[0].message,
            "a config file holds one YAML document, this is a second one"
        );
        let tagged = parse_config("a: !x 1\n");
        assert!(
            tagged.problems[0]
                .help
                .as_deref()
                .unwrap()
                .starts_with("config files use untagged values"),
            "{:?}",
            tagged.problems
        );
        assert!(parse("- 1\n").problems[0].message.contains("must be a map"));
    }

    #[test]
    fn non_finite_floats_are_found() {
        let p = parse("a: [1, .inf]\nb: {c: .nan}\n").document.unwrap();
        let bad = p.root().non_finite_floats();
        assert_eq!(
            bad.iter().map(|p| p.pos).collect::<Vec<_>>(),
            [Pos { line: 1, col: 8 }, Pos { line: 2, col: 8 }]
        );
        assert!(p.root().to_json().is_err());
    }
}
