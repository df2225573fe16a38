//! Checking graphs against a catalog: one test per kind of error, each asserting the message and
//! the exact line:column; several errors at once; and a robustness test that mutates valid graph
//! texts thousands of times and requires load + check to never panic.

use std::path::{Path, PathBuf};

use dexflow_runtime::catalog::{Catalog, ConfigError, OperatorDescription, PathSegment, PortInfo};
use dexflow_runtime::graph::{
    CheckedGraph, Diagnostic, check, check_file, check_str, load_str, load_str_partial,
    render_diagnostics,
};
use dexflow_runtime::record::codec::Kind;
use serde::Deserialize;
use serde::de::DeserializeOwned;

// ---------------------------------------------------------------------------------------------
// A small catalog with real config types.

const COUNT: &str = "test.Count.v1";
const POSE: &str = "test.Pose.v1";

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct CounterConfig {
    #[serde(default)]
    start: u64,
    #[serde(default)]
    step: u64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct ScaleConfig {
    factor: f64,
    #[serde(default)]
    clamp: Option<Clamp>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct Clamp {
    min: f64,
    max: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct MergeConfig {
    #[serde(default)]
    weights: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct LogConfig {
    #[serde(default)]
    prefix: String,
    #[serde(default)]
    levels: Vec<Level>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
struct Level {
    name: String,
    threshold: f64,
}

struct TestCatalog;

fn port(name: &str, type_name: &str, required: bool) -> PortInfo {
    PortInfo {
        name: name.into(),
        type_name: type_name.into(),
        required,
        max_slice_len: None,
        queued: false,
    }
}

fn parse<T: DeserializeOwned>(config: &serde_json::Value) -> Result<(), ConfigError> {
    let empty = serde_json::json!({});
    let config = if config.is_null() { &empty } else { config };
    serde_path_to_error::deserialize::<_, T>(config)
        .map(drop)
        .map_err(|e| {
            let path = e
                .path()
                .iter()
                .filter_map(|s| match s {
                    serde_path_to_error::Segment::Seq { index } => Some(PathSegment::Index(*index)),
                    serde_path_to_error::Segment::Map { key } => {
                        Some(PathSegment::Key(key.clone()))
                    }
                    _ => None,
                })
                .collect();
            ConfigError {
                path,
                message: e.inner().to_string(),
            }
        })
}

impl Catalog for TestCatalog {
    fn kinds(&self) -> Vec<&'static str> {
        vec![
            "merge.add",
            "sink.log",
            "sink.pose",
            "source.counter",
            "source.pose",
            "transform.scale",
        ]
    }

    fn describe(
        &self,
        kind: &str,
        config: &serde_json::Value,
    ) -> Option<Result<OperatorDescription, ConfigError>> {
        let (parsed, inputs, outputs) = match kind {
            "source.counter" => (
                parse::<CounterConfig>(config),
                vec![],
                vec![port("count", COUNT, false), port("pose", POSE, false)],
            ),
            "transform.scale" => (
                parse::<ScaleConfig>(config),
                vec![port("x", COUNT, true)],
                vec![port("y", COUNT, false)],
            ),
            "merge.add" => (
                parse::<MergeConfig>(config),
                vec![port("a", COUNT, true), port("b", COUNT, false)],
                vec![port("sum", COUNT, false)],
            ),
            "sink.log" => (
                parse::<LogConfig>(config),
                vec![port("value", COUNT, true), port("extra", POSE, false)],
                vec![],
            ),
            // A real dexflow type, which the bridge carries between hosts.
            "source.pose" => (
                parse::<CounterConfig>(config),
                vec![],
                vec![port("pose", &Kind::Pose.type_name(), false)],
            ),
            "sink.pose" => (
                parse::<LogConfig>(config),
                vec![port("pose", &Kind::Pose.type_name(), true)],
                vec![],
            ),
            _ => return None,
        };
        Some(parsed.map(|()| OperatorDescription {
            inputs,
            outputs,
            state_version: 0,
        }))
    }

    fn config_schema(&self, _kind: &str) -> Option<serde_json::Value> {
        None
    }
}

// ---------------------------------------------------------------------------------------------
// Helpers.

fn text(lines: &[&str]) -> String {
    let mut s = lines.join("\n");
    s.push('\n');
    s
}

fn check_text(file: &Path, text: &str) -> Result<CheckedGraph, Vec<Diagnostic>> {
    let loaded = load_str(file, text)
        .unwrap_or_else(|e| panic!("the graph must load:\n{}", render_diagnostics(&e)));
    check(&loaded, &TestCatalog)
}

fn checked(lines: &[&str]) -> CheckedGraph {
    check_text(Path::new("g.yaml"), &text(lines))
        .unwrap_or_else(|e| panic!("{}", render_diagnostics(&e)))
}

fn errors(lines: &[&str]) -> Vec<Diagnostic> {
    match check_text(Path::new("g.yaml"), &text(lines)) {
        Ok(_) => panic!("expected errors, the graph passed:\n{}", text(lines)),
        Err(e) => e,
    }
}

/// `(line, col, message)` of every error.
fn summary(all: &[Diagnostic]) -> Vec<(usize, usize, String)> {
    all.iter()
        .map(|d| (d.line, d.col, d.message.clone()))
        .collect()
}

fn expect(lines: &[&str], want: &[(usize, usize, &str)]) -> Vec<Diagnostic> {
    let all = errors(lines);
    let want: Vec<(usize, usize, String)> = want
        .iter()
        .map(|(l, c, m)| (*l, *c, (*m).to_owned()))
        .collect();
    assert_eq!(summary(&all), want, "\n{}", render_diagnostics(&all));
    all
}

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/graphs")
        .join(name)
}

const KINDS: &str =
    "`merge.add`, `sink.log`, `sink.pose`, `source.counter`, `source.pose`, `transform.scale`";

// ---------------------------------------------------------------------------------------------
// Valid graphs.

#[test]
fn fixtures_pass() {
    let g = check_file(&fixture("valid_pipeline.yaml"), &TestCatalog)
        .unwrap_or_else(|e| panic!("{}", render_diagnostics(&e)));
    assert_eq!(g.nodes.len(), 3);
    assert_eq!(g.nodes["counter"].host, "local");
    assert_eq!(g.nodes["counter"].exe, None);
    assert_eq!(g.nodes["counter"].description.outputs[0].name, "count");
    assert_eq!(g.nodes["log"].description.inputs.len(), 2);
    assert_eq!(g.spec.graph, "test-pipeline");

    let h = check_file(&fixture("valid_hosts.yaml"), &TestCatalog)
        .unwrap_or_else(|e| panic!("{}", render_diagnostics(&e)));
    assert_eq!(h.nodes["counter"].host, "workstation");
    assert_eq!(h.nodes["merge"].host, "nuc");
}

#[test]
fn one_host_is_the_default() {
    let g = checked(&[
        "graph: g",
        "hosts: { nuc: {} }",
        "nodes:",
        "  c: { operator: source.counter, rate_hz: 1 }",
    ]);
    assert_eq!(g.nodes["c"].host, "nuc");
    let g = checked(&[
        "graph: g",
        "nodes:",
        "  c: { operator: source.counter, rate_hz: 1, host: local }",
    ]);
    assert_eq!(g.nodes["c"].host, "local");
}

// ---------------------------------------------------------------------------------------------
// One test per kind of error.

#[test]
fn invalid_graph_name_and_node_ids() {
    let all = expect(
        &[
            "graph: my graph",
            "nodes:",
            "  _cam: { operator: source.counter, rate_hz: 1 }",
            "  \"cam.1\": { operator: source.counter, rate_hz: 1 }",
        ],
        &[
            (1, 8, "invalid graph name `my graph`"),
            (3, 3, "invalid node id `_cam`"),
            (4, 3, "invalid node id `cam.1`"),
        ],
    );
    assert!(
        all[0]
            .help
            .as_deref()
            .unwrap()
            .contains("ASCII letters, digits, `_` and `-`, not starting with `_`")
    );
}

#[test]
fn operator_and_exe_exactly_one() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  a: { operator: source.counter, exe: ./x, rate_hz: 1 }",
            "  b: { rate_hz: 1 }",
        ],
        &[
            (3, 34, "node `a` has both `operator` and `exe`"),
            (4, 3, "node `b` has neither `operator` nor `exe`"),
        ],
    );
    assert_eq!(
        all[1].help.as_deref(),
        Some(
            format!("add `operator:` with one of {KINDS}, or `exe:` with an operator executable")
                .as_str()
        )
    );
}

#[test]
fn unknown_operator_kind_suggests_the_closest() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  a: { operator: source.countr, rate_hz: 1 }",
        ],
        &[(3, 18, "unknown operator kind `source.countr`")],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some(format!("did you mean `source.counter`? known kinds: {KINDS}").as_str())
    );
    let all = errors(&[
        "graph: g",
        "nodes:",
        "  a: { operator: camera, rate_hz: 1 }",
    ]);
    assert_eq!(
        all[0].help.as_deref(),
        Some(format!("known kinds: {KINDS}").as_str())
    );
}

#[test]
fn exe_not_found() {
    let t = text(&[
        "graph: g",
        "nodes:",
        "  a: { exe: bin/missing-op, rate_hz: 1 }",
        "  b: { exe: dexflow-no-such-operator, rate_hz: 1 }",
    ]);
    let all = check_text(Path::new("graphs/g.yaml"), &t).unwrap_err();
    let want = [
        (
            3,
            13,
            "operator executable `bin/missing-op` not found".to_owned(),
        ),
        (
            4,
            13,
            "operator executable `dexflow-no-such-operator` not found".to_owned(),
        ),
    ];
    assert_eq!(summary(&all), want, "{}", render_diagnostics(&all));
    assert_eq!(
        all[0].help.as_deref(),
        Some("a path with `/` is relative to the graph file's folder; tried graphs/bin/missing-op")
    );
    let help = all[1].help.as_deref().unwrap();
    assert!(
        help.starts_with(
            "a bare name is looked up next to the dexflow executable, then on PATH; tried "
        ),
        "{help}"
    );
    let next_to_us = std::env::current_exe()
        .unwrap()
        .parent()
        .unwrap()
        .join("dexflow-no-such-operator");
    assert!(help.contains(&next_to_us.display().to_string()), "{help}");
}

#[cfg(unix)]
#[test]
fn exe_nodes_describe_themselves() {
    use std::os::unix::fs::PermissionsExt;
    let dir = std::env::temp_dir().join(format!("dexflow-graph-check-{}-exe", std::process::id()));
    std::fs::create_dir_all(dir.join("bin")).unwrap();
    let script = |name: &str, answer: &str| {
        let path = dir.join("bin").join(name);
        std::fs::write(
            &path,
            format!("#!/bin/sh\ncat > /dev/null\nprintf '%s\\n' '{answer}'\n"),
        )
        .unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
        path
    };
    let good = script(
        "counter-op",
        r#"{"Ok":{"inputs":[],"outputs":[{"name":"count","type_name":"test.Count.v1","required":false,"max_slice_len":null}],"state_version":1}}"#,
    );
    script("junk-op", "hello");
    script(
        "picky-op",
        r#"{"ConfigError":{"path":[{"Key":"speed"}],"message":"unknown field `speed`, expected `rate`"}}"#,
    );
    let not_executable = dir.join("bin").join("plain-file");
    std::fs::write(&not_executable, "data").unwrap();
    let graph = dir.join("g.yaml");

    let ok = text(&[
        "graph: g",
        "nodes:",
        "  a: { exe: bin/counter-op, rate_hz: 10 }",
        "  b: { exe: ./bin/../bin/counter-op, rate_hz: 10 }",
        "  l: { operator: sink.log, inputs: { value: a/count } }",
    ]);
    let g = check_text(&graph, &ok).unwrap_or_else(|e| panic!("{}", render_diagnostics(&e)));
    let canonical = std::fs::canonicalize(&good).unwrap();
    assert_eq!(g.nodes["a"].exe.as_deref(), Some(canonical.as_path()));
    assert_eq!(g.nodes["b"].exe.as_deref(), Some(canonical.as_path()));
    assert_eq!(g.nodes["a"].description.state_version, 1);

    let bad = text(&[
        "graph: g",
        "nodes:",
        "  j: { exe: bin/junk-op, rate_hz: 10 }",
        "  p: { exe: bin/picky-op, rate_hz: 10, config: { speed: 3 } }",
        "  f: { exe: bin/plain-file, rate_hz: 10 }",
    ]);
    let all = check_text(&graph, &bad).unwrap_err();
    let s = summary(&all);
    assert_eq!(s.len(), 3, "{}", render_diagnostics(&all));
    assert_eq!((s[0].0, s[0].1), (3, 13));
    assert!(
        s[0].2.contains("is not a dexflow operator executable"),
        "{}",
        s[0].2
    );
    assert_eq!(
        s[1],
        (
            4,
            50,
            "invalid config for `bin/picky-op` at `config.speed`: unknown field `speed`".to_owned()
        )
    );
    assert_eq!(all[1].help.as_deref(), Some("expected `rate`"));
    assert_eq!(
        s[2],
        (
            5,
            13,
            "operator executable `bin/plain-file` not found".to_owned()
        )
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn invalid_operator_config_at_its_position() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1, config: { strat: 1 } }",
            "  s: { operator: transform.scale, inputs: { x: c/count } }",
            "  l:",
            "    operator: sink.log",
            "    inputs: { value: s/y }",
            "    config:",
            "      levels:",
            "        - { name: low, threshold: 0.1 }",
            "        - { name: high, threshold: high }",
        ],
        &[
            (
                3,
                56,
                "invalid config for `source.counter` at `config.strat`: unknown field `strat`",
            ),
            (
                4,
                6,
                "invalid config for `transform.scale`: missing field `factor`",
            ),
            (
                11,
                36,
                "invalid config for `sink.log` at `config.levels[1].threshold`: invalid type: string \"high\"",
            ),
        ],
    );
    assert_eq!(all[0].help.as_deref(), Some("expected `start` or `step`"));
    assert_eq!(
        all[1].help.as_deref(),
        Some("see the config schema of `transform.scale` in schemas/graph.schema.json")
    );
    assert_eq!(all[2].help.as_deref(), Some("expected f64"));
}

#[test]
fn undeclared_inputs() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1, inputs: { x: c/count } }",
            "  l: { operator: sink.log, inputs: { value: c/count, valeu: c/count } }",
        ],
        &[
            (3, 56, "node `c` has no input `x`"),
            (4, 54, "node `l` has no input `valeu`"),
        ],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("`source.counter` declares no inputs")
    );
    assert_eq!(
        all[1].help.as_deref(),
        Some("did you mean `value`? inputs of `sink.log`: `value`, `extra`")
    );
}

#[test]
fn required_inputs_must_be_connected() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1 }",
            "  l: { operator: sink.log, rate_hz: 1 }",
        ],
        &[(4, 6, "required input `value` of node `l` is not connected")],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some(
            "add `value: c/count` under `inputs:`; it takes `test.Count.v1` (outputs of that type: `c/count`)"
        )
    );
}

#[test]
fn from_shape_unknown_node_and_unknown_output() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1 }",
            "  a: { operator: transform.scale, inputs: { x: c }, config: { factor: 1 } }",
            "  b: { operator: transform.scale, inputs: { x: cc/count }, config: { factor: 1 } }",
            "  d: { operator: transform.scale, inputs: { x: { from: c/cnt } }, config: { factor: 1 } }",
        ],
        &[
            (
                4,
                48,
                "input `x` of `a`: `c` is not of the form `node/output`",
            ),
            (5, 48, "input `x` of `b` comes from unknown node `cc`"),
            (6, 56, "node `c` has no output `cnt`"),
        ],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("write the producing node's id and output, e.g. `camera/rgbd`")
    );
    assert_eq!(
        all[1].help.as_deref(),
        Some("did you mean `c`? nodes of this graph: `a`, `b`, `c`, `d`")
    );
    assert_eq!(
        all[2].help.as_deref(),
        Some("did you mean `count`? outputs of `c`: `count`, `pose`")
    );
}

#[test]
fn message_type_mismatch_names_both_types() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1 }",
            "  l: { operator: sink.log, inputs: { value: c/count, extra: c/count } }",
        ],
        &[(
            4,
            61,
            "message type mismatch: input `extra` of `l` takes `test.Pose.v1`, but `c/count` publishes `test.Count.v1`",
        )],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("connect an output of type `test.Pose.v1`")
    );
}

#[test]
fn cycles_without_delay() {
    let cycle = [
        "graph: g",
        "nodes:",
        "  c: { operator: source.counter, rate_hz: 1 }",
        "  m: { operator: merge.add, inputs: { a: c/count, b: s/y } }",
        "  s: { operator: transform.scale, inputs: { x: m/sum }, config: { factor: 1 } }",
    ];
    let all = expect(&cycle, &[(4, 51, "cycle with no delay: m -> s -> m")]);
    assert_eq!(
        all[0].help.as_deref(),
        Some("make one node periodic (rate_hz) or mark one input `trigger: false`")
    );

    // Either fix breaks it.
    let mut fixed = cycle;
    fixed[3] =
        "  m: { operator: merge.add, inputs: { a: c/count, b: { from: s/y, trigger: false } } }";
    checked(&fixed);
    let mut fixed = cycle;
    fixed[4] = "  s: { operator: transform.scale, rate_hz: 5, inputs: { x: m/sum }, config: { factor: 1 } }";
    checked(&fixed);

    // A self-loop, and a longer cycle named in data-flow order.
    expect(
        &[
            "graph: g",
            "nodes:",
            "  s: { operator: transform.scale, inputs: { x: s/y }, config: { factor: 1 } }",
        ],
        &[(3, 45, "cycle with no delay: s -> s")],
    );
    expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1 }",
            "  x: { operator: merge.add, inputs: { a: c/count, b: z/sum } }",
            "  y: { operator: merge.add, inputs: { a: x/sum } }",
            "  z: { operator: merge.add, inputs: { a: y/sum } }",
        ],
        &[(4, 51, "cycle with no delay: x -> y -> z -> x")],
    );
}

#[test]
fn impossible_rates_and_deadlines() {
    expect(
        &[
            "graph: g",
            "nodes:",
            "  a: { operator: source.counter, rate_hz: 0 }",
            "  b: { operator: source.counter, rate_hz: -1 }",
            "  c: { operator: source.counter, rate_hz: 20000 }",
            "  d: { operator: source.counter, rate_hz: .inf }",
            "  e: { operator: source.counter, rate_hz: .nan, deadline_ms: 0 }",
            "  f: { operator: source.counter, rate_hz: 10, deadline_ms: 500 }",
            "  g: { operator: source.counter, rate_hz: 10000, deadline_ms: .inf }",
        ],
        &[
            (
                3,
                43,
                "impossible rate_hz 0 for node `a`: rate_hz must be in [0.001, 10000]",
            ),
            (
                4,
                43,
                "impossible rate_hz -1 for node `b`: rate_hz must be in [0.001, 10000]",
            ),
            (
                5,
                43,
                "impossible rate_hz 20000 for node `c`: rate_hz must be in [0.001, 10000]",
            ),
            (
                6,
                43,
                "impossible rate_hz inf for node `d`: rate_hz must be in [0.001, 10000]",
            ),
            (
                7,
                43,
                "impossible rate_hz NaN for node `e`: rate_hz must be in [0.001, 10000]",
            ),
            (7, 62, "impossible deadline_ms 0 for node `e`"),
            (9, 63, "impossible deadline_ms inf for node `g`"),
        ],
    );
}

#[test]
fn input_deadlines() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 60 }",
            "  l: { operator: sink.log, inputs: { value: { from: c/count, deadline_ms: 10 } } }",
            "  m: { operator: sink.log, inputs: { value: { from: c/count, deadline_ms: -3 } } }",
            "  n: { operator: sink.log, inputs: { value: { from: c/count, deadline_ms: 16.7 } } }",
        ],
        &[
            (
                4,
                75,
                "input `value` of `l` has deadline_ms 10 but `c` publishes every 16.667 ms (60 Hz): every sample would be late",
            ),
            (5, 75, "impossible deadline_ms -3 for input `value` of `m`"),
        ],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("use deadline_ms of at least 16.667, or raise `rate_hz` of `c`")
    );
}

#[test]
fn rt_priority_ready_timeout_and_queue() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  a: { operator: source.counter, rate_hz: 1, rt: { priority: 0 } }",
            "  b: { operator: source.counter, rate_hz: 1, rt: { priority: 100 } }",
            "  c: { operator: source.counter, rate_hz: 1, ready_timeout_s: 0 }",
            "  l: { operator: sink.log, inputs: { value: { from: c/count, queue: 0 } } }",
            "  m: { operator: sink.log, inputs: { value: { from: c/count, queue: 2000 } } }",
            "  n: { operator: sink.log, inputs: { value: { from: c/count, queue: 1024 } }, rt: { priority: 99 } }",
        ],
        &[
            (3, 62, "rt.priority 0 of node `a` is out of range"),
            (4, 62, "rt.priority 100 of node `b` is out of range"),
            (5, 63, "impossible ready_timeout_s 0 for node `c`"),
            (6, 69, "queue 0 of input `value` of `l` is out of range"),
            (7, 69, "queue 2000 of input `value` of `m` is out of range"),
        ],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("use a SCHED_FIFO priority from 1 to 99")
    );
    assert_eq!(
        all[3].help.as_deref(),
        Some("use a queue of 1 to 1024 samples")
    );
}

#[test]
fn hosts() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1, host: nuc }",
            "  d: { operator: source.counter, rate_hz: 1, host: local }",
        ],
        &[(3, 52, "host `nuc` is not declared")],
    );
    assert!(
        all[0]
            .help
            .as_deref()
            .unwrap()
            .starts_with("declare it under `hosts:`")
    );

    let all = expect(
        &[
            "graph: g",
            "hosts: { nuc: {} }",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1 }",
            "  d: { operator: source.counter, rate_hz: 1, host: nux }",
        ],
        &[(5, 52, "unknown host `nux`")],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("did you mean `nuc`? hosts of this graph: `nuc`")
    );

    let all = expect(
        &[
            "graph: g",
            "hosts: { nuc: {}, workstation: {} }",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1 }",
        ],
        &[(4, 3, "node `c` has no `host`, and the graph has several")],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("add `host:` with one of `nuc`, `workstation`")
    );
}

#[test]
fn an_edge_between_hosts_must_be_of_a_type_the_bridge_carries() {
    let all = expect(
        &[
            "graph: g",
            "hosts: { nuc: {}, workstation: {} }",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1, host: nuc }",
            "  l: { operator: sink.log, host: workstation, inputs: { value: c/count } }",
        ],
        &[(
            5,
            64,
            "input `value` of node `l` (host `workstation`) comes from `c/count` on host `nuc`, and its type `test.Count.v1` cannot cross hosts",
        )],
    );
    let help = all[0].help.as_deref().unwrap();
    assert!(
        help.contains(&format!("`{}`", Kind::Rgbd.type_name())),
        "{help}"
    );
    assert!(help.ends_with("place `c` and `l` on one host"), "{help}");
    // The same edge within one host, and a crossing of a dexflow type, are fine.
    checked(&[
        "graph: g",
        "hosts: { nuc: {}, workstation: {} }",
        "nodes:",
        "  c: { operator: source.counter, rate_hz: 1, host: nuc }",
        "  l: { operator: sink.log, host: nuc, inputs: { value: c/count } }",
        "  p: { operator: source.pose, rate_hz: 1, host: nuc }",
        "  q: { operator: sink.pose, host: workstation, inputs: { pose: p/pose } }",
    ]);
}

#[test]
fn two_hosts_that_share_an_edge_must_be_able_to_meet() {
    let edge = [
        "  p: { operator: source.pose, rate_hz: 1, host: nuc }",
        "  q: { operator: sink.pose, host: workstation, inputs: { pose: p/pose } }",
    ];
    let with = |hosts: &[&str]| -> Vec<String> {
        let mut l: Vec<String> = vec!["graph: g".into(), "hosts:".into()];
        l.extend(hosts.iter().map(|h| h.to_string()));
        l.push("nodes:".into());
        l.extend(edge.iter().map(|e| e.to_string()));
        l
    };
    let lines = |v: &[String]| v.iter().map(String::as_str).collect::<Vec<_>>().join("\n");
    // Discovery on both sides, or one listening where the other connects.
    for hosts in [
        vec!["  nuc: {}", "  workstation: {}"],
        vec![
            "  nuc: { bridge: { listen: [tcp/0.0.0.0:7447] } }",
            "  workstation: { bridge: { connect: [tcp/10.0.0.1:7447] } }",
        ],
    ] {
        let text = lines(&with(&hosts));
        check_text(Path::new("g.yaml"), &(text + "\n")).unwrap();
    }
    // Both listen: nobody connects.
    let text = lines(&with(&[
        "  nuc: { bridge: { listen: [tcp/0.0.0.0:7447] } }",
        "  workstation: { bridge: { listen: [tcp/0.0.0.0:7448] } }",
    ]));
    let e = check_text(Path::new("g.yaml"), &(text + "\n")).unwrap_err();
    assert_eq!(
        summary(&e),
        [(
            4,
            3,
            "hosts `nuc` and `workstation` share `p/pose`, but their bridges cannot find each other".to_owned()
        )]
    );
    // Endpoints are checked where they are written.
    let text = lines(&with(&[
        "  nuc: { bridge: { listen: [udp/0.0.0.0:7447, tcp/0.0.0.0] } }",
        "  workstation: { bridge: { connect: [tcp/10.0.0.1:7447] } }",
    ]));
    let e = check_text(Path::new("g.yaml"), &(text + "\n")).unwrap_err();
    let got = summary(&e);
    assert_eq!(got.len(), 2, "{got:?}");
    assert_eq!((got[0].0, got[0].1), (3, 29));
    assert!(
        got[0].2.contains("protocol `udp` is not available"),
        "{got:?}"
    );
    assert_eq!((got[1].0, got[1].1), (3, 47));
    assert!(got[1].2.contains("has no port"), "{got:?}");
}

#[test]
fn nodes_that_never_step() {
    expect(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter }",
            "  l: { operator: sink.log, inputs: { value: { from: c/count, trigger: false } } }",
        ],
        &[
            (
                3,
                3,
                "node `c` never steps: it has no `rate_hz` and no input that triggers it",
            ),
            (
                4,
                3,
                "node `l` never steps: it has no `rate_hz` and no input that triggers it",
            ),
        ],
    );
}

#[test]
fn every_error_is_reported_at_once() {
    expect(
        &[
            "graph: _g",
            "hosts: { nuc: {}, arm: {} }",
            "nodes:",
            "  cam: { operator: source.countr, host: nuc, rate_hz: 0 }",
            "  m: { operator: merge.add, host: arm, inputs: { a: cam/count, b: s/y } }",
            "  s: { operator: transform.scale, host: nux, inputs: { x: m/sum, y: m/sum } }",
            "  l: { operator: sink.log, host: arm, inputs: { value: { from: s/y, queue: 0 } } }",
        ],
        &[
            (1, 8, "invalid graph name `_g`"),
            (4, 20, "unknown operator kind `source.countr`"),
            (
                4,
                55,
                "impossible rate_hz 0 for node `cam`: rate_hz must be in [0.001, 10000]",
            ),
            (5, 64, "cycle with no delay: m -> s -> m"),
            (
                6,
                6,
                "invalid config for `transform.scale`: missing field `factor`",
            ),
            (6, 41, "unknown host `nux`"),
            (7, 76, "queue 0 of input `value` of `l` is out of range"),
        ],
    );
}

#[test]
fn rates_below_one_millihertz_are_refused() {
    let all = expect(
        &[
            "graph: g",
            "nodes:",
            "  a: { operator: source.counter, rate_hz: 1e-300 }",
            "  b: { operator: source.counter, rate_hz: 0.0009 }",
        ],
        &[
            (
                3,
                43,
                "impossible rate_hz 1e-300 for node `a`: rate_hz must be in [0.001, 10000]",
            ),
            (
                4,
                43,
                "impossible rate_hz 0.0009 for node `b`: rate_hz must be in [0.001, 10000]",
            ),
        ],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("use steps per second from 0.001 (a period of 1000 s) to 10000 (a period of 0.1 ms)")
    );
    // Both bounds are accepted, and the scheduler takes them.
    checked(&[
        "graph: g",
        "nodes:",
        "  a: { operator: source.counter, rate_hz: 0.001 }",
        "  b: { operator: source.counter, rate_hz: 10000 }",
    ]);
    for rate in [0.001, 10_000.0] {
        assert!(dexflow_runtime::clock::Periodic::from_rate(0, rate).is_ok());
    }
}

// ---------------------------------------------------------------------------------------------
// Loader and checker errors in one run.

/// Load (keeping what loads) and check, as `dexflow check` does: every error of both.
fn all_errors(lines: &[&str]) -> Vec<Diagnostic> {
    match check_str(Path::new("g.yaml"), &text(lines), &TestCatalog) {
        Ok(_) => panic!("expected errors, the graph passed:\n{}", text(lines)),
        Err(e) => e,
    }
}

fn expect_all(lines: &[&str], want: &[(usize, usize, &str)]) -> Vec<Diagnostic> {
    let all = all_errors(lines);
    let want: Vec<(usize, usize, String)> = want
        .iter()
        .map(|(l, c, m)| (*l, *c, (*m).to_owned()))
        .collect();
    assert_eq!(summary(&all), want, "\n{}", render_diagnostics(&all));
    all
}

#[test]
fn loader_and_checker_errors_are_reported_in_one_run() {
    let lines = [
        "graph: g",
        "nodes:",
        "  a: { operator: source.counter, rate: 1 }",
        "  b: { operator: source.countr, rate_hz: 1 }",
        "  c: { operator: source.counter, rate_hz: 1 }",
        "  d: { operator: sink.log, inputs: { value: c/count, extra: c/count } }",
        "  e: { operator: merge.add, inputs: { a: c/count, b: f/y } }",
        "  f: { operator: transform.scale, inputs: { x: e/sum }, config: { factor: 1 } }",
    ];
    let want = [
        (3, 34, "unknown field `rate`".to_owned()),
        (4, 18, "unknown operator kind `source.countr`".to_owned()),
        (
            6,
            61,
            "message type mismatch: input `extra` of `d` takes `test.Pose.v1`, but `c/count` publishes `test.Count.v1`"
                .to_owned(),
        ),
        (7, 51, "cycle with no delay: e -> f -> e".to_owned()),
    ];

    // Through a file on disk, as `dexflow check FILE` runs it.
    let dir = std::env::temp_dir().join(format!(
        "dexflow-graph-check-{}-both-phases",
        std::process::id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("g.yaml");
    std::fs::write(&path, text(&lines)).unwrap();
    let all = check_file(&path, &TestCatalog).unwrap_err();
    assert_eq!(summary(&all), want, "\n{}", render_diagnostics(&all));
    assert!(all.iter().all(|d| d.file == path), "{all:?}");
    assert!(
        all[0]
            .help
            .as_deref()
            .unwrap()
            .starts_with("did you mean `rate_hz`?"),
        "{}",
        all[0]
    );
    let rendered = render_diagnostics(&all);
    assert!(
        rendered.contains(&format!(
            "{}:3:34: error: unknown field `rate`\n",
            path.display()
        )),
        "{rendered}"
    );
    // The strict loader alone stops at its own error.
    let strict = dexflow_runtime::graph::load_file(&path).unwrap_err();
    assert_eq!(
        summary(&strict),
        want[..1],
        "{}",
        render_diagnostics(&strict)
    );
    std::fs::remove_dir_all(&dir).unwrap();

    // The same from memory, and through `check` on the partial graph.
    assert_eq!(summary(&all_errors(&lines)), want);
    let partial = load_str_partial(Path::new("g.yaml"), &text(&lines)).unwrap();
    assert!(!partial.is_complete());
    assert_eq!(summary(partial.diagnostics()), want[..1]);
    let from_partial = check(&partial, &TestCatalog).unwrap_err();
    assert_eq!(summary(&from_partial), want);
}

#[test]
fn errors_of_a_node_do_not_hide_those_of_others() {
    // Several loader errors, each in its own node, between checker errors.
    expect_all(
        &[
            "graph: g",
            "nodes:",
            "  a: { operator: source.counter, rate_hz: fast }",
            "  b: { operator: source.counter, rate_hz: 0 }",
            "  c: { operator: source.counter, rate_hz: 1, on_miss: sometimes }",
            "  d: { operator: sink.log, inputs: { value: b/count, extra: b/cnt } }",
            "  e: { operator: source.counter, rate_hz: 1, rt: { prio: 3 } }",
        ],
        &[
            (3, 43, "wrong type for `nodes.a.rate_hz`: string \"fast\""),
            (
                4,
                43,
                "impossible rate_hz 0 for node `b`: rate_hz must be in [0.001, 10000]",
            ),
            (5, 55, "unknown value `sometimes` for `nodes.c.on_miss`"),
            (6, 61, "node `b` has no output `cnt`"),
            (7, 52, "unknown field `prio`"),
        ],
    );
}

#[test]
fn references_to_nodes_that_failed_to_load_add_no_errors() {
    // `a` fails to load in four ways; every kind of edge check against it is skipped: unknown
    // node, unknown output, type, deadline against its rate, and required inputs stay connected.
    let lines = [
        "graph: g",
        "nodes:",
        "  a: { operator: source.counter, rate_hz: 1, colour: red }",
        "  b: 5",
        "  c: { operator: transform.scale, inputs: { x: { from: a/count, bogus: 1 } }, config: { factor: 1 } }",
        "  s: { operator: transform.scale, inputs: { x: a/count }, config: { factor: .inf } }",
        "  l: { operator: sink.log, inputs: { value: a/nope, extra: { from: b/x, deadline_ms: 1 } } }",
        "  m: { operator: merge.add, inputs: { a: c/y, b: s/y } }",
    ];
    let all = expect_all(
        &lines,
        &[
            (3, 46, "unknown field `colour`"),
            (4, 6, "wrong type for `nodes.b`: integer `5`"),
            (5, 65, "unknown field `bogus`"),
            (
                6,
                77,
                "`.inf` cannot be stored here: JSON values have no infinity or NaN",
            ),
        ],
    );
    // Only the loader's errors: nothing was added by the checker.
    let loader = load_str_partial(Path::new("g.yaml"), &text(&lines)).unwrap();
    assert_eq!(loader.diagnostics(), all.as_slice());
    assert_eq!(
        loader.unloaded_nodes().iter().collect::<Vec<_>>(),
        ["a", "b", "c", "s"]
    );

    // Once `a` loads, the edges from it are checked again.
    let mut fixed = lines;
    fixed[2] = "  a: { operator: source.counter, rate_hz: 1 }";
    expect_all(
        &fixed,
        &[
            (4, 6, "wrong type for `nodes.b`: integer `5`"),
            (5, 65, "unknown field `bogus`"),
            (
                6,
                77,
                "`.inf` cannot be stored here: JSON values have no infinity or NaN",
            ),
            (7, 45, "node `a` has no output `nope`"),
        ],
    );

    // A node that truly does not exist is still reported, with the unloaded ones among the
    // suggestions.
    let all = expect_all(
        &[
            "graph: g",
            "nodes:",
            "  cam: { operator: source.counter, rate_hz: 1, colour: red }",
            "  l: { operator: sink.log, inputs: { value: cma/count } }",
        ],
        &[
            (3, 48, "unknown field `colour`"),
            (4, 45, "input `value` of `l` comes from unknown node `cma`"),
        ],
    );
    assert_eq!(
        all[1].help.as_deref(),
        Some("did you mean `cam`? nodes of this graph: `cam`, `l`")
    );
}

#[test]
fn node_checks_run_without_a_graph_name() {
    expect_all(
        &[
            "nodes:",
            "  a: { operator: source.countr, rate_hz: 1 }",
            "  l: { operator: sink.log, inputs: { value: a/count, extra: x/pose } }",
        ],
        &[
            (1, 1, "missing field `graph`"),
            (2, 18, "unknown operator kind `source.countr`"),
            (3, 61, "input `extra` of `l` comes from unknown node `x`"),
        ],
    );
    // A name that failed to load is not also an invalid name.
    expect_all(
        &[
            "graph: [g]",
            "nodes:",
            "  _a: { operator: source.counter, rate_hz: 1, rate: 2 }",
        ],
        &[
            (1, 8, "wrong type for `graph`: sequence"),
            (3, 3, "invalid node id `_a`"),
            (3, 47, "unknown field `rate`"),
        ],
    );
    // A file without nodes is one error, not more.
    expect_all(&["graph: g"], &[(1, 1, "missing field `nodes`")]);
    expect_all(
        &["graph: g", "nodes: [a, b]"],
        &[(2, 8, "wrong type for `nodes`: sequence")],
    );
}

#[test]
fn hosts_that_failed_to_load_still_place_nodes() {
    expect_all(
        &[
            "graph: g",
            "hosts: { nuc: { cpus: 4 }, arm: {} }",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1, host: nuc }",
            "  d: { operator: source.counter, rate_hz: 1, host: amr }",
        ],
        &[
            (2, 17, "unknown field `cpus`"),
            (5, 52, "unknown host `amr`"),
        ],
    );
    // `hosts:` unusable as a whole: placement is not checked.
    expect_all(
        &[
            "graph: g",
            "hosts: nuc",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1, host: nuc }",
            "  d: { operator: source.countr, rate_hz: 1 }",
        ],
        &[
            (2, 8, "wrong type for `hosts`: string \"nuc\""),
            (5, 18, "unknown operator kind `source.countr`"),
        ],
    );
}

#[test]
fn loader_errors_alone_still_fail_the_check() {
    // Every node loads and checks, but the YAML repeats a key: no checked graph.
    let all = expect_all(
        &[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1 }",
            "  c: { operator: source.counter, rate_hz: 2 }",
        ],
        &[(4, 3, "duplicate node id `c` (first defined at 3:3)")],
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some("each node id may appear once: rename or remove one")
    );
    // A YAML syntax error leaves nothing to check.
    let all = all_errors(&["graph: g", "nodes: { c: [ }"]);
    assert_eq!(all.len(), 1, "{}", render_diagnostics(&all));
    assert!(all[0].message.starts_with("invalid YAML"), "{}", all[0]);
}

// ---------------------------------------------------------------------------------------------
// Robustness.

/// splitmix64: tiny, deterministic.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

const INTERESTING: &[u8] = b":{}[],-&*!|>'\"#\n \t?%@~.0123456789/\\abcxyz_";

fn mutate(rng: &mut Rng, text: &[u8], seeds: &[Vec<u8>]) -> Vec<u8> {
    let mut t = text.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = rng.below(t.len() + 1);
        match rng.below(6) {
            0 if !t.is_empty() => {
                let len = 1 + rng.below(8);
                let end = (at + len).min(t.len());
                t.drain(at.min(t.len())..end);
            }
            1 => {
                let b = if rng.below(4) == 0 {
                    rng.next() as u8
                } else {
                    INTERESTING[rng.below(INTERESTING.len())]
                };
                t.insert(at, b);
            }
            2 if at < t.len() => t[at] = INTERESTING[rng.below(INTERESTING.len())],
            3 => t.truncate(at),
            4 => {
                let other = &seeds[rng.below(seeds.len())];
                let from = rng.below(other.len());
                let len = rng.below(64).min(other.len() - from);
                let chunk = other[from..from + len].to_vec();
                t.splice(at..at, chunk);
            }
            _ => {
                // Duplicate a line somewhere else: duplicate keys, bad indentation.
                let lines: Vec<&[u8]> = t.split(|&b| b == b'\n').collect();
                let line = lines[rng.below(lines.len())].to_vec();
                let at = at.min(t.len());
                t.splice(at..at, line.into_iter().chain([b'\n']));
            }
        }
    }
    t
}

/// Loads and checks in one run, as `dexflow check` does. Also requires that the run keeps every
/// error of the strict loader, and that it equals the strict load followed by the check when the
/// text loads.
fn load_and_check(text: &str) -> Result<(), Vec<Diagnostic>> {
    let file = Path::new("fuzz.yaml");
    let all = check_str(file, text, &TestCatalog).map(drop);
    match load_str(file, text) {
        Ok(loaded) => assert_eq!(check(&loaded, &TestCatalog).map(drop), all, "for:\n{text}"),
        Err(strict) => {
            let Err(all) = &all else {
                panic!("passed the check with loader errors:\n{text}")
            };
            for d in &strict {
                assert!(all.contains(d), "lost {d}\nfor:\n{text}");
            }
        }
    }
    all
}

#[test]
fn mutated_graphs_never_panic_and_always_explain() {
    let seeds: Vec<Vec<u8>> = vec![
        std::fs::read(fixture("valid_pipeline.yaml")).unwrap(),
        std::fs::read(fixture("valid_hosts.yaml")).unwrap(),
        text(&[
            "graph: \"quoted-name\"",
            "description: >",
            "  folded text",
            "  over lines",
            "record: { path: 'runs/{graph}.mcap', topics: [a, b, { c: 1 }] }",
            "nodes:",
            "  c: &node { operator: source.counter, rate_hz: 1.5e2, config: { start: 0x10, step: 0o7 } }",
            "  d: *node",
            "  s:",
            "    operator: transform.scale",
            "    inputs:",
            "      x: { from: c/count, deadline_ms: 100, queue: 8 }",
            "    config: { factor: -.5, clamp: { min: ~, max: .inf } }",
            "  m: { operator: merge.add, inputs: { a: s/y, b: { from: m/sum, trigger: false } }, config: { weights: [1, 2.5] } }",
            "  l: { operator: sink.log, rate_hz: 10, inputs: { value: m/sum }, config: { levels: [ { name: |", "      literal", "    , threshold: 1 } ] } }",
        ])
        .into_bytes(),
    ];
    // Longer runs: DEXFLOW_FUZZ_ROUNDS=100000 DEXFLOW_FUZZ_SEED=7 cargo test --test graph_check.
    let rounds = std::env::var("DEXFLOW_FUZZ_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000);
    let seed = std::env::var("DEXFLOW_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let mut rng = Rng(0x00de_cafb_ad00_0000 ^ seed);
    let mut failures = 0usize;
    let mut cases = 0usize;
    let mut run = |bytes: &[u8]| {
        let text = String::from_utf8_lossy(bytes).into_owned();
        // YAML breaks lines at `\r\n`, `\r` and `\n`.
        let lines = text.replace("\r\n", "\n").split(['\n', '\r']).count();
        let result =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| load_and_check(&text)));
        let Ok(result) = result else {
            panic!("load or check panicked on:\n{text}")
        };
        cases += 1;
        if let Err(diags) = result {
            failures += 1;
            assert!(
                !diags.is_empty(),
                "an error without diagnostics for:\n{text}"
            );
            for d in &diags {
                assert!(d.line >= 1 && d.col >= 1, "{d}\nfor:\n{text}");
                assert!(
                    d.line <= lines + 1,
                    "{d} is past the end ({lines} lines) of:\n{text}"
                );
                assert!(!d.message.is_empty(), "empty message for:\n{text}");
            }
        }
    };
    for seed in &seeds {
        // Every truncation of every seed.
        for end in 0..=seed.len() {
            run(&seed[..end]);
        }
        for _ in 0..rounds {
            let mutated = mutate(&mut rng, seed, &seeds);
            run(&mutated);
        }
    }
    assert!(cases > 6000, "{cases}");
    // The mutations must mostly hit errors, or the test would prove little.
    assert!(failures > cases / 2, "{failures} of {cases}");
}

#[test]
fn deep_nesting_through_check() {
    let cases = [
        format!(
            "graph: g\nnodes:\n  a: {{ operator: sink.log, config: {} }}\n",
            "[".repeat(100_000)
        ),
        format!(
            "graph: g\nnodes:\n  a:\n    config:\n{}",
            (0..1500)
                .map(|i| format!("{}- k:\n", " ".repeat(6 + 2 * i)))
                .collect::<String>()
        ),
    ];
    for text in cases {
        let e = load_and_check(&text).unwrap_err();
        assert!(e[0].message.contains("nested"), "{}", e[0]);
    }
    // Just under the cap loads and reaches the catalog, which refuses the value.
    let depth = dexflow_runtime::graph::yaml::MAX_DEPTH - 4;
    let text = format!(
        "graph: g\nnodes:\n  a: {{ operator: sink.log, rate_hz: 1, config: {{ prefix: {}1{} }} }}\n",
        "[".repeat(depth),
        "]".repeat(depth)
    );
    let e = load_and_check(&text).unwrap_err();
    assert!(
        e.iter().any(|d| d
            .message
            .starts_with("invalid config for `sink.log` at `config.prefix`")),
        "{}",
        render_diagnostics(&e)
    );
}

#[test]
fn record_section_names_real_streams_and_sane_sizes() {
    expect(
        &[
            "graph: g",
            "nodes:",
            "  a: { operator: source.counter, rate_hz: 1 }",
            "  recorder: { operator: source.counter, rate_hz: 1 }",
            "record:",
            "  streams: [a/count, a/nosuch, b/*, nonsense]",
            "  attachments: [no-such-file.urdf]",
            "  chunk_kib: 1",
            "  split: { max_mb: -1 }",
        ],
        &[
            (
                4,
                3,
                "node id `recorder` is taken by the recorder of `record:`",
            ),
            (6, 22, "`a/nosuch`: node `a` has no such output"),
            (6, 32, "`b/*`: there is no node `b`"),
            (6, 37, "`nonsense` is not a stream"),
            (7, 17, "attachment `no-such-file.urdf` does not exist"),
            (8, 14, "`record.chunk_kib` is out of range"),
            (9, 20, "`record.split.max_mb` is out of range"),
        ],
    );
    // A typo in a field is the loader's error, with its position.
    let e = load_str(
        Path::new("g.yaml"),
        &text(&[
            "graph: g",
            "nodes:",
            "  a: { operator: source.counter, rate_hz: 1 }",
            "record: { compresion: lz4 }",
        ]),
    )
    .unwrap_err();
    assert_eq!(
        summary(&e),
        vec![(4, 11, "unknown field `compresion`".to_owned())]
    );
    let g = checked(&[
        "graph: g",
        "nodes:",
        "  a: { operator: source.counter, rate_hz: 1 }",
        "record: { streams: [a/*], compression: none }",
    ]);
    assert!(g.spec.record.as_ref().unwrap().records("a/count"));
}

// ---------------------------------------------------------------------------------------------
// `config_file:`.

#[test]
fn invalid_config_in_a_config_file_is_reported_there() {
    let dir = std::env::temp_dir().join(format!(
        "dexflow-graph-check-{}-config-file",
        std::process::id()
    ));
    std::fs::create_dir_all(dir.join("configs")).unwrap();
    let write = |name: &str, content: &str| std::fs::write(dir.join(name), content).unwrap();
    write(
        "configs/log.yaml",
        "prefix: x\nlevels:\n  - { name: low, threshold: 0.1 }\n  - { name: high, threshold: high }\n",
    );
    write(
        "configs/counter.json",
        "{\n  \"start\": 1,\n  \"strat\": 2\n}\n",
    );
    write("configs/empty.yaml", "");
    let graph = dir.join("g.yaml");
    write(
        "g.yaml",
        &text(&[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1, config_file: configs/counter.json }",
            "  s: { operator: transform.scale, inputs: { x: c/count }, config_file: configs/empty.yaml }",
            "  l: { operator: sink.log, inputs: { value: s/y }, config_file: configs/log.yaml }",
            "  m: { operator: merge.add, inputs: { a: c/count }, config: { weights: x } }",
        ]),
    );
    let all = check_file(&graph, &TestCatalog).unwrap_err();
    let got: Vec<(PathBuf, usize, usize, &str)> = all
        .iter()
        .map(|d| (d.file.clone(), d.line, d.col, d.message.as_str()))
        .collect();
    let want = [
        (
            dir.join("configs/counter.json"),
            3,
            3,
            "invalid config for `source.counter` of node `c` at `strat`: unknown field `strat`",
        ),
        (
            dir.join("configs/empty.yaml"),
            1,
            1,
            "invalid config for `transform.scale` of node `s`: missing field `factor`",
        ),
        (
            dir.join("configs/log.yaml"),
            4,
            30,
            "invalid config for `sink.log` of node `l` at `levels[1].threshold`: invalid type: string \"high\"",
        ),
        // An inline config is still reported in the graph file.
        (
            graph.clone(),
            6,
            72,
            "invalid config for `merge.add` at `config.weights`: invalid type: string \"x\"",
        ),
    ];
    assert_eq!(got, want, "\n{}", render_diagnostics(&all));
    assert_eq!(all[0].help.as_deref(), Some("expected `start` or `step`"));

    // Fixed, the graph checks and the plan carries the config file's absolute path.
    write("configs/counter.json", "{ \"start\": 1, \"step\": 2 }\n");
    write("configs/empty.yaml", "factor: 2.5\n");
    write(
        "configs/log.yaml",
        "levels:\n  - { name: high, threshold: 0.9 }\n",
    );
    write(
        "g.yaml",
        &text(&[
            "graph: g",
            "nodes:",
            "  c: { operator: source.counter, rate_hz: 1, config_file: configs/counter.json }",
            "  s: { operator: transform.scale, inputs: { x: c/count }, config_file: configs/empty.yaml }",
            "  l: { operator: sink.log, inputs: { value: s/y }, config_file: configs/log.yaml }",
        ]),
    );
    let g =
        check_file(&graph, &TestCatalog).unwrap_or_else(|e| panic!("{}", render_diagnostics(&e)));
    let counter = std::path::absolute(dir.join("configs/counter.json")).unwrap();
    assert_eq!(g.nodes["c"].config_file.as_deref(), Some(counter.as_path()));
    assert_eq!(g.spec.nodes["s"].config["factor"], 2.5);
    let plan = dexflow_runtime::launch::plan(&g);
    assert_eq!(
        plan["c"].config_file.as_deref(),
        Some(counter.display().to_string().as_str())
    );
    assert_eq!(
        plan["c"].config,
        serde_json::json!({ "start": 1, "step": 2 })
    );
    assert_eq!(plan["l"].config["levels"][0]["threshold"], 0.9);
    std::fs::remove_dir_all(&dir).unwrap();
}
