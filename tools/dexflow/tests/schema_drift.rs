//! The committed JSON Schema of graph files must match what the Rust types generate.
//! Regenerate with `cargo run -p dexflow -- schema graph --write schemas/graph.schema.json`.

#[test]
fn committed_graph_schema_matches_the_rust_types() {
    let root =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schemas/graph.schema.json");
    let committed =
        std::fs::read_to_string(&root).unwrap_or_else(|e| panic!("{}: {e}", root.display()));
    let generated = serde_json::to_string_pretty(&dexflow_runtime::graph::schema::graph_schema(
        &dexflow_operators::Builtins,
    ))
    .unwrap()
        + "\n";
    assert!(
        committed == generated,
        "schemas/graph.schema.json is out of date; regenerate it with\n  cargo run -p dexflow -- schema graph --write schemas/graph.schema.json"
    );
}

#[test]
fn layouts_json_lists_every_message_type() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_dexflow"))
        .args(["schema", "layouts"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<&str> = v["types"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["type_name"].as_str().unwrap())
        .collect();
    for t in [
        "dexflow.Pose.v1",
        "dexflow.HandJoints.v1",
        "dexflow.RgbdHeader.v1",
        "dexflow.RobotState.v1",
        "dexflow.ActionChunk.v1",
        "dexflow.CorrectionEvent.v1",
        "dexflow.RetargetStatus.v1",
    ] {
        assert!(names.contains(&t), "{t} missing from {names:?}");
    }
}

/// `schemas/proto/dexflow.proto` is generated from the descriptor that goes into recordings.
#[test]
fn committed_proto_matches_the_descriptor() {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../schemas/proto/dexflow.proto");
    let committed =
        std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(
        committed == dexflow_runtime::record::proto::proto_text(),
        "schemas/proto/dexflow.proto is out of date; regenerate it with\n  cargo run -p dexflow -- schema proto --write schemas/proto/dexflow.proto"
    );
}
