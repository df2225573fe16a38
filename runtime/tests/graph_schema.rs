//! The graph-file JSON Schema: deterministic, complete, with each kind's config schema embedded,
//! and the committed `schemas/graph.schema.json` agrees with the types (catalog parts aside: the
//! crate that owns the real catalog checks those).

use std::path::Path;

use dexflow_runtime::catalog::{Catalog, ConfigError, OperatorDescription};
use dexflow_runtime::graph::{graph_schema, graph_schema_text, write_graph_schema};
use schemars::JsonSchema;
use serde_json::Value;

#[derive(JsonSchema)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct ScaleConfig {
    /// Multiplier.
    factor: f64,
    clamp: Option<Clamp>,
}

#[derive(JsonSchema)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct Clamp {
    min: f64,
    max: f64,
}

#[derive(JsonSchema)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct Tree {
    children: Vec<Tree>,
}

struct SchemaCatalog;

impl Catalog for SchemaCatalog {
    fn kinds(&self) -> Vec<&'static str> {
        vec!["tree", "transform.scale", "no.schema"]
    }
    fn describe(&self, _: &str, _: &Value) -> Option<Result<OperatorDescription, ConfigError>> {
        None
    }
    fn config_schema(&self, kind: &str) -> Option<Value> {
        let schema = match kind {
            "transform.scale" => schemars::schema_for!(ScaleConfig),
            "tree" => schemars::schema_for!(Tree),
            _ => return None,
        };
        Some(serde_json::to_value(schema).unwrap())
    }
}

struct Empty;

impl Catalog for Empty {
    fn kinds(&self) -> Vec<&'static str> {
        Vec::new()
    }
    fn describe(&self, _: &str, _: &Value) -> Option<Result<OperatorDescription, ConfigError>> {
        None
    }
    fn config_schema(&self, _: &str) -> Option<Value> {
        None
    }
}

/// Every `$ref` in `v`.
fn refs(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            for (k, child) in m {
                match (k.as_str(), child) {
                    ("$ref", Value::String(r)) => out.push(r.clone()),
                    _ => refs(child, out),
                }
            }
        }
        Value::Array(items) => items.iter().for_each(|i| refs(i, out)),
        _ => {}
    }
}

#[test]
fn output_is_deterministic_and_has_the_graph_file_properties() {
    let first = graph_schema_text(&SchemaCatalog);
    for _ in 0..3 {
        assert_eq!(graph_schema_text(&SchemaCatalog), first);
    }
    let s: Value = serde_json::from_str(&first).unwrap();
    for field in ["graph", "description", "hosts", "record", "nodes"] {
        assert!(
            s["properties"].get(field).is_some(),
            "missing property {field}"
        );
    }
    assert_eq!(s["required"], serde_json::json!(["graph", "nodes"]));
    assert_eq!(s["additionalProperties"], false);
    let node = &s["$defs"]["NodeSpec"];
    for field in [
        "operator",
        "exe",
        "host",
        "rate_hz",
        "deadline_ms",
        "on_miss",
        "spin",
        "inputs",
        "rt",
        "restart",
        "ready_timeout_s",
        "config",
        "config_file",
    ] {
        assert!(
            node["properties"].get(field).is_some(),
            "missing NodeSpec property {field}"
        );
    }
    assert_eq!(
        node["properties"]["config_file"]["type"],
        serde_json::json!(["string", "null"])
    );
    // A node may not have both `config` and `config_file`.
    assert_eq!(
        node["not"],
        serde_json::json!({ "required": ["config", "config_file"] })
    );
}

#[test]
fn config_schemas_are_embedded_per_kind() {
    let s = graph_schema(&SchemaCatalog);
    let clauses = s["$defs"]["NodeSpec"]["allOf"].as_array().unwrap();
    // The list of kinds, then one clause per kind with a schema, in sorted order.
    assert_eq!(
        clauses[0]["properties"]["operator"]["anyOf"][0]["enum"],
        serde_json::json!(["no.schema", "transform.scale", "tree"])
    );
    let kinds: Vec<&str> = clauses[1..]
        .iter()
        .map(|c| c["if"]["properties"]["operator"]["const"].as_str().unwrap())
        .collect();
    assert_eq!(kinds, ["transform.scale", "tree"]);
    assert_eq!(
        clauses[1]["then"]["properties"]["config"]["$ref"],
        "#/$defs/config.transform.scale"
    );
    let scale = &s["$defs"]["config.transform.scale"];
    assert!(scale.get("$schema").is_none());
    assert_eq!(scale["properties"]["factor"]["description"], "Multiplier.");
    assert!(s["$defs"]["config.transform.scale.Clamp"].is_object());
    // A recursive config type points at its own definition.
    assert_eq!(
        s["$defs"]["config.tree"]["properties"]["children"]["items"]["$ref"],
        "#/$defs/config.tree"
    );

    // Every reference resolves inside the document.
    let mut all = Vec::new();
    refs(&s, &mut all);
    assert!(!all.is_empty());
    for r in all {
        let pointer = r
            .strip_prefix('#')
            .unwrap_or_else(|| panic!("external ref {r}"));
        assert!(s.pointer(pointer).is_some(), "dangling {r}");
    }
}

#[test]
fn write_matches_text() {
    let dir = std::env::temp_dir().join(format!("dexflow-graph-schema-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("graph.schema.json");
    write_graph_schema(&path, &SchemaCatalog).unwrap();
    assert_eq!(
        std::fs::read_to_string(&path).unwrap(),
        graph_schema_text(&SchemaCatalog)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The committed schema minus what the catalog contributes.
fn without_catalog(mut s: Value) -> Value {
    if let Some(defs) = s["$defs"].as_object_mut() {
        defs.retain(|k, _| !k.starts_with("config."));
        if let Some(node) = defs.get_mut("NodeSpec").and_then(Value::as_object_mut) {
            node.remove("allOf");
        }
    }
    s
}

#[test]
fn committed_schema_matches_the_graph_types() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../schemas/graph.schema.json");
    let committed =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let committed: Value = serde_json::from_str(&committed).unwrap();
    assert_eq!(
        without_catalog(committed),
        graph_schema(&Empty),
        "schemas/graph.schema.json is out of date with runtime/src/graph/spec.rs; regenerate it with \
         dexflow_runtime::graph::write_graph_schema and the operator catalog"
    );
}
