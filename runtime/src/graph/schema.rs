//! The JSON Schema of graph files, for editors: the schema of [`GraphFile`] plus, for every kind
//! of the catalog, the schema of that kind's `config:` (`if operator == kind then config: ...`).
//! A node's `config_file:` is a path: the file it names is checked by `dexflow check`, not by
//! the schema; the schema only refuses a node with both `config` and `config_file`.
//!
//! The committed copy is `schemas/graph.schema.json`; a test of the crate that owns the real
//! catalog regenerates it and fails when it drifts.

use std::path::Path;

use serde_json::{Map, Value, json};

use super::spec::GraphFile;
use crate::catalog::Catalog;

/// The schema of graph files for this catalog. Deterministic: keys are sorted, kinds in order.
///
/// ```
/// use dexflow_runtime::catalog::{Catalog, ConfigError, OperatorDescription};
/// use dexflow_runtime::graph::graph_schema;
///
/// struct Empty;
/// impl Catalog for Empty {
///     fn kinds(&self) -> Vec<&'static str> { Vec::new() }
///     fn describe(&self, _: &str, _: &serde_json::Value) -> Option<Result<OperatorDescription, ConfigError>> { None }
///     fn config_schema(&self, _: &str) -> Option<serde_json::Value> { None }
/// }
///
/// let schema = graph_schema(&Empty);
/// assert!(schema["properties"]["nodes"].is_object());
/// assert_eq!(schema["required"], serde_json::json!(["graph", "nodes"]));
/// ```
pub fn graph_schema(catalog: &dyn Catalog) -> Value {
    let mut root =
        serde_json::to_value(schemars::schema_for!(GraphFile)).unwrap_or_else(|_| json!({}));
    if !root.is_object() {
        root = json!({});
    }
    let mut kinds = catalog.kinds();
    kinds.sort_unstable();
    kinds.dedup();

    let mut defs = match root.get_mut("$defs").map(Value::take) {
        Some(Value::Object(m)) => m,
        _ => Map::new(),
    };
    // The loader accepts `rgbd: camera/rgbd` as well as the map form.
    if let Some(input) = defs.remove("InputSpec") {
        let short = json!({
            "type": "string",
            "pattern": "^[^/]+/[^/]+$",
            "description": "`node/output`: the producing node and its output."
        });
        defs.insert("InputSpec".to_owned(), json!({ "anyOf": [short, input] }));
    }
    // The loader refuses a node with both; schemars cannot say so from the struct.
    if let Some(Value::Object(node)) = defs.get_mut("NodeSpec") {
        node.insert(
            "not".to_owned(),
            json!({ "required": ["config", "config_file"] }),
        );
    }

    let mut clauses = Vec::new();
    if !kinds.is_empty() {
        clauses.push(json!({
            "properties": { "operator": { "anyOf": [ { "enum": kinds }, { "type": "null" } ] } }
        }));
    }
    for kind in &kinds {
        let Some(config) = catalog.config_schema(kind) else {
            continue;
        };
        let name = format!("config.{kind}");
        let config = embed(config, &name, &mut defs);
        defs.insert(name.clone(), config);
        clauses.push(json!({
            "if": { "properties": { "operator": { "const": kind } }, "required": ["operator"] },
            "then": { "properties": { "config": { "$ref": format!("#/$defs/{}", pointer_escape(&name)) } } }
        }));
    }
    if !clauses.is_empty()
        && let Some(Value::Object(node)) = defs.get_mut("NodeSpec")
    {
        node.insert("allOf".to_owned(), Value::Array(clauses));
    }
    if let Value::Object(m) = &mut root {
        m.insert("$defs".to_owned(), Value::Object(defs));
        m.insert("title".to_owned(), json!("dexflow graph file"));
    }
    sorted(root)
}

/// [`graph_schema`] as pretty JSON with a trailing newline (the committed file's form).
pub fn graph_schema_text(catalog: &dyn Catalog) -> String {
    let mut s = serde_json::to_string_pretty(&graph_schema(catalog)).unwrap_or_default();
    s.push('\n');
    s
}

/// Writes [`graph_schema_text`] to `path`.
pub fn write_graph_schema(path: &Path, catalog: &dyn Catalog) -> std::io::Result<()> {
    std::fs::write(path, graph_schema_text(catalog))
}

/// Makes a kind's config schema a definition of the graph schema: its own `$defs` move to the
/// graph's (prefixed with `name.`) and its `$ref`s are rewritten to match.
fn embed(mut config: Value, name: &str, defs: &mut Map<String, Value>) -> Value {
    let own = match &mut config {
        Value::Object(m) => {
            m.remove("$schema");
            m.remove("$id");
            let mut own = match m.remove("$defs") {
                Some(Value::Object(d)) => d,
                _ => Map::new(),
            };
            if let Some(Value::Object(d)) = m.remove("definitions") {
                own.extend(d);
            }
            own
        }
        _ => Map::new(),
    };
    rewrite_refs(&mut config, name);
    for (def, mut schema) in own {
        rewrite_refs(&mut schema, name);
        defs.insert(format!("{name}.{def}"), schema);
    }
    config
}

fn rewrite_refs(v: &mut Value, name: &str) {
    let prefix = pointer_escape(name);
    let mut todo = vec![v];
    while let Some(v) = todo.pop() {
        match v {
            Value::Object(m) => {
                for (k, child) in m.iter_mut() {
                    if k == "$ref" {
                        if let Value::String(r) = child {
                            let rest = r
                                .strip_prefix("#/$defs/")
                                .or_else(|| r.strip_prefix("#/definitions/"))
                                .map(str::to_owned);
                            match rest {
                                Some(rest) => *r = format!("#/$defs/{prefix}.{rest}"),
                                None if r == "#" => *r = format!("#/$defs/{prefix}"),
                                None => {}
                            }
                        }
                    } else {
                        todo.push(child);
                    }
                }
            }
            Value::Array(items) => todo.extend(items.iter_mut()),
            _ => {}
        }
    }
}

/// JSON Pointer escaping of one reference token.
fn pointer_escape(s: &str) -> String {
    s.replace('~', "~0").replace('/', "~1")
}

/// The same value with every object's keys in sorted order (whatever serde_json's map is).
fn sorted(v: Value) -> Value {
    match v {
        Value::Object(m) => {
            let mut entries: Vec<(String, Value)> = m.into_iter().collect();
            entries.sort_by(|a, b| a.0.cmp(&b.0));
            Value::Object(entries.into_iter().map(|(k, v)| (k, sorted(v))).collect())
        }
        Value::Array(items) => Value::Array(items.into_iter().map(sorted).collect()),
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::{ConfigError, OperatorDescription};

    struct Two;
    impl Catalog for Two {
        fn kinds(&self) -> Vec<&'static str> {
            vec!["b.kind", "a.kind"]
        }
        fn describe(&self, _: &str, _: &Value) -> Option<Result<OperatorDescription, ConfigError>> {
            None
        }
        fn config_schema(&self, kind: &str) -> Option<Value> {
            Some(json!({
                "$schema": "https://json-schema.org/draft/2020-12/schema",
                "type": "object",
                "properties": { "inner": { "$ref": "#/$defs/Inner" }, "kind": { "const": kind } },
                "$defs": { "Inner": { "type": "integer" } }
            }))
        }
    }

    #[test]
    fn deterministic_and_complete() {
        let a = graph_schema_text(&Two);
        let b = graph_schema_text(&Two);
        assert_eq!(a, b);
        let s = graph_schema(&Two);
        for field in ["graph", "description", "hosts", "record", "nodes"] {
            assert!(
                s["properties"][field].is_object() || s["properties"][field] == json!(true),
                "{field}"
            );
        }
        let node = &s["$defs"]["NodeSpec"];
        for field in [
            "operator",
            "exe",
            "host",
            "rate_hz",
            "deadline_ms",
            "inputs",
            "rt",
            "restart",
            "config",
            "config_file",
        ] {
            assert!(!node["properties"][field].is_null(), "{field}");
        }
        assert_eq!(node["not"]["required"], json!(["config", "config_file"]));
        let clauses = node["allOf"].as_array().unwrap();
        assert_eq!(clauses.len(), 3);
        assert_eq!(
            clauses[1]["if"]["properties"]["operator"]["const"],
            "a.kind"
        );
        assert_eq!(
            clauses[2]["if"]["properties"]["operator"]["const"],
            "b.kind"
        );
        assert_eq!(
            clauses[1]["then"]["properties"]["config"]["$ref"],
            "#/$defs/config.a.kind"
        );
        let cfg = &s["$defs"]["config.a.kind"];
        assert!(cfg.get("$schema").is_none());
        assert_eq!(
            cfg["properties"]["inner"]["$ref"],
            "#/$defs/config.a.kind.Inner"
        );
        assert_eq!(s["$defs"]["config.a.kind.Inner"]["type"], "integer");
        assert!(s["$defs"]["InputSpec"]["anyOf"].is_array());
        // Keys are sorted at every level.
        let text: Vec<&str> = a.lines().filter(|l| l.starts_with("  \"")).collect();
        let mut sorted_lines = text.clone();
        sorted_lines.sort_unstable();
        assert_eq!(text, sorted_lines);
    }
}
