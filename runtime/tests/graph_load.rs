//! Loading graph files: YAML errors and typed-spec errors, each at its exact line and column,
//! all of them at once.

use std::path::{Path, PathBuf};

use dexflow_runtime::catalog::PathSegment::{self, Index, Key};
use dexflow_runtime::graph::{
    Diagnostic, MAX_FILE_BYTES, MissPolicy, load_file, load_file_partial, load_str,
    load_str_partial,
};

fn text(lines: &[&str]) -> String {
    let mut s = lines.join("\n");
    s.push('\n');
    s
}

fn errors(lines: &[&str]) -> Vec<Diagnostic> {
    match load_str(Path::new("g.yaml"), &text(lines)) {
        Ok(_) => panic!("expected errors, the graph loaded:\n{}", text(lines)),
        Err(e) => e,
    }
}

/// The only error, checked for position and message.
fn single(lines: &[&str], at: (usize, usize), message: &str) -> Diagnostic {
    let all = errors(lines);
    assert_eq!(all.len(), 1, "expected one error, got:\n{}", render(&all));
    let d = all.into_iter().next().unwrap();
    assert_eq!((d.line, d.col), at, "{d}");
    assert_eq!(d.message, message, "{d}");
    d
}

fn render(all: &[Diagnostic]) -> String {
    dexflow_runtime::graph::render_diagnostics(all)
}

fn k(s: &str) -> PathSegment {
    Key(s.to_owned())
}

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/graphs")
        .join(name)
}

#[test]
fn fixtures_load() {
    let g = load_file(&fixture("valid_pipeline.yaml")).unwrap();
    assert_eq!(g.spec.graph, "test-pipeline");
    let log = &g.spec.nodes["log"];
    assert_eq!(log.on_miss, MissPolicy::Hold);
    assert_eq!(log.inputs["value"].queue, Some(4));
    assert!(!log.inputs["extra"].trigger);
    assert_eq!(log.config["levels"][1]["threshold"], 0.9);
    assert_eq!(g.spec.nodes["scale"].config["clamp"]["max"], 1.5);
    assert_eq!(g.spec.nodes["scale"].inputs["x"].from, "counter/count");

    let h = load_file(&fixture("valid_hosts.yaml")).unwrap();
    assert_eq!(h.spec.hosts.len(), 2);
    // The alias copies the anchored config.
    assert_eq!(h.spec.nodes["double"].config, h.spec.nodes["echo"].config);
}

#[test]
fn unknown_node_field_at_its_key_with_accepted_fields() {
    let d = single(
        &[
            "graph: g",
            "nodes:",
            "  cam:",
            "    operator: source.counter",
            "    rate: 5",
        ],
        (5, 5),
        "unknown field `rate`",
    );
    let help = d.help.as_deref().unwrap();
    assert!(help.starts_with("did you mean `rate_hz`?"), "{help}");
    assert!(
        help.contains("`operator`, `exe`, `host`, `rate_hz`, `deadline_ms`"),
        "{help}"
    );
    assert!(
        d.to_string().starts_with(
            "g.yaml:5:5: error: unknown field `rate`\n  help: did you mean `rate_hz`?"
        ),
        "{d}"
    );
}

#[test]
fn unknown_top_level_field_and_missing_required_fields() {
    let all = errors(&["grpah: g", "nodes: {}"]);
    assert_eq!(all.len(), 2, "{}", render(&all));
    assert_eq!(
        (all[0].line, all[0].col, all[0].message.as_str()),
        (1, 1, "missing field `graph`")
    );
    assert_eq!(
        (all[1].line, all[1].col, all[1].message.as_str()),
        (1, 1, "unknown field `grpah`")
    );
    assert!(
        all[1]
            .help
            .as_deref()
            .unwrap()
            .contains("did you mean `graph`?")
    );

    let d = single(&["# comment", "graph: g"], (2, 1), "missing field `nodes`");
    assert!(d.help.unwrap().contains("nodes:"));
}

#[test]
fn unknown_input_field_in_map_form() {
    let d = single(
        &[
            "graph: g",
            "nodes:",
            "  log:",
            "    operator: sink.log",
            "    inputs:",
            "      value: { from: a/b, deadlin_ms: 5 }",
        ],
        (6, 27),
        "unknown field `deadlin_ms`",
    );
    assert_eq!(
        d.help.as_deref(),
        Some(
            "did you mean `deadline_ms`? expected one of `from`, `deadline_ms`, `trigger`, `queue`"
        )
    );
}

#[test]
fn unknown_rt_field() {
    let d = single(
        &[
            "graph: g",
            "nodes:",
            "  cam:",
            "    rt: { priority: 5, prio: 3 }",
        ],
        (4, 24),
        "unknown field `prio`",
    );
    assert_eq!(
        d.help.as_deref(),
        Some("did you mean `priority`? expected one of `priority`, `cpu`, `lock_memory`")
    );
}

#[test]
fn wrong_type_at_the_value() {
    let d = single(
        &["graph: g", "nodes:", "  cam:", "    rate_hz: fast"],
        (4, 14),
        "wrong type for `nodes.cam.rate_hz`: string \"fast\"",
    );
    assert_eq!(
        d.help.as_deref(),
        Some("expected a number of steps per second in [0.001, 10000]")
    );
}

#[test]
fn unknown_enum_value() {
    let d = single(
        &["graph: g", "nodes:", "  cam:", "    on_miss: sometimes"],
        (4, 14),
        "unknown value `sometimes` for `nodes.cam.on_miss`",
    );
    assert_eq!(
        d.help.as_deref(),
        Some("expected one of `warn`, `hold`, `stop`")
    );
}

#[test]
fn missing_field_at_its_map() {
    let d = single(
        &[
            "graph: g",
            "nodes:",
            "  log:",
            "    inputs:",
            "      x: { deadline_ms: 5 }",
        ],
        (5, 10),
        "missing field `from` in `nodes.log.inputs.x`",
    );
    assert_eq!(d.help.as_deref(), Some("add `from:`"));
}

#[test]
fn errors_in_several_nodes_are_all_reported() {
    let all = errors(&[
        "graph: g",
        "nodes:",
        "  a:",
        "    operator: source.counter",
        "    rate_hz: fast",
        "    spin: \"yes\"",
        "  b:",
        "    operatr: sink.log",
        "  c: { operator: sink.log, inputs: { value: 5 } }",
        "  d:",
        "    operator: transform.scale",
        "    rt: { priority: 300 }",
        "    restart: { policy: sometimes }",
        "color: blue",
    ]);
    let got: Vec<(usize, usize, &str)> = all
        .iter()
        .map(|d| (d.line, d.col, d.message.as_str()))
        .collect();
    assert_eq!(
        got,
        [
            (5, 14, "wrong type for `nodes.a.rate_hz`: string \"fast\""),
            (6, 11, "wrong type for `nodes.a.spin`: string \"yes\""),
            (8, 5, "unknown field `operatr`"),
            (9, 45, "wrong type for `nodes.c.inputs.value`: integer `5`"),
            (
                12,
                21,
                "invalid value for `nodes.d.rt.priority`: integer `300`"
            ),
            (
                13,
                24,
                "unknown value `sometimes` for `nodes.d.restart.policy`"
            ),
            (14, 1, "unknown field `color`"),
        ],
        "{}",
        render(&all)
    );
    assert_eq!(all[1].help.as_deref(), Some("expected `true` or `false`"));
    assert_eq!(
        all[3].help.as_deref(),
        Some("expected `node/output` or a map with `from`, `deadline_ms`, `trigger`, `queue`")
    );
    assert_eq!(
        all[4].help.as_deref(),
        Some("expected an integer from 1 to 99 (SCHED_FIFO priority)")
    );
    assert_eq!(
        all[5].help.as_deref(),
        Some("expected one of `never`, `on_failure`, `always`")
    );
}

#[test]
fn duplicate_node_ids_inputs_and_keys() {
    let all = errors(&[
        "graph: g",
        "nodes:",
        "  cam: { operator: source.counter, rate_hz: 1 }",
        "  log: { operator: sink.log, inputs: { value: cam/count, value: cam/other } }",
        "  cam: { operator: source.counter, rate_hz: 2, config: { a: 1, a: 2 } }",
    ]);
    let got: Vec<(usize, usize, &str)> = all
        .iter()
        .map(|d| (d.line, d.col, d.message.as_str()))
        .collect();
    assert_eq!(
        got,
        [
            (4, 58, "duplicate input `value` (first defined at 4:40)"),
            (5, 3, "duplicate node id `cam` (first defined at 3:3)"),
            // Inside the dropped duplicate, still a mistake of the text.
            (5, 64, "duplicate key `a` (first defined at 5:58)"),
        ],
        "{}",
        render(&all)
    );
    let all = errors(&["graph: g", "nodes:", "  a: { config: { k: 1, k: 2 } }"]);
    assert_eq!(all.len(), 1, "{}", render(&all));
    assert_eq!((all[0].line, all[0].col), (3, 24));
    assert_eq!(all[0].message, "duplicate key `k` (first defined at 3:18)");
    assert!(all[0].help.is_some());
}

#[test]
fn document_shape_errors() {
    single(
        &["graph: g", "nodes: {}", "---", "graph: h"],
        (3, 1),
        "a graph file holds one YAML document, this is a second one",
    );
    single(
        &["- a", "- b"],
        (1, 1),
        "the top level of a graph file must be a map, found a sequence",
    );
    single(
        &["just text"],
        (1, 1),
        "the top level of a graph file must be a map, found a string",
    );
    let d = load_str(Path::new("g.yaml"), "").unwrap_err();
    assert_eq!(
        (d[0].line, d[0].col, d[0].message.as_str()),
        (1, 1, "the file is empty")
    );
    let d = load_str(Path::new("g.yaml"), "# nothing but a comment\n").unwrap_err();
    assert_eq!(d[0].message, "the file is empty");
}

#[test]
fn syntax_errors_have_positions() {
    let d = errors(&["graph: g", "nodes: { a: [1, 2 }"]);
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].line, 2, "{}", d[0]);
    assert!(d[0].message.starts_with("invalid YAML: "), "{}", d[0]);

    let d = errors(&["graph: g", "nodes:", "\tcam: {}"]);
    assert!(d[0].help.as_deref().unwrap().contains("tabs"), "{}", d[0]);

    let d = errors(&["graph: g", "nodes: *nowhere"]);
    assert_eq!(d[0].line, 2, "{}", d[0]);
    assert!(d[0].help.as_deref().unwrap().contains("anchor"), "{}", d[0]);
}

#[test]
fn unsupported_tags() {
    let d = single(
        &["graph: g", "nodes: { a: { config: !custom 3 } }"],
        (2, 23),
        "unsupported tag `!custom`",
    );
    assert!(d.help.unwrap().contains("!!str"));
}

#[test]
fn non_finite_floats_in_config_are_refused() {
    single(
        &[
            "graph: g",
            "nodes:",
            "  s:",
            "    operator: transform.scale",
            "    config: { factor: .inf }",
        ],
        (5, 23),
        "`.inf` cannot be stored here: JSON values have no infinity or NaN",
    );
    // In typed fields they load (the checker refuses impossible rates).
    let g = load_str(
        Path::new("g.yaml"),
        "graph: g\nnodes: { s: { rate_hz: .nan } }\n",
    )
    .unwrap();
    assert!(g.spec.nodes["s"].rate_hz.unwrap().is_nan());
}

#[test]
fn core_schema_scalars_and_lenient_strings() {
    let g = load_str(
        Path::new("g.yaml"),
        "graph: 2024\ndescription: yes\nnodes:\n  a: { config: { q: \"12\", h: 0x10, o: 0o10, n: ~, b: True, f: -1.5e1, s: 'true' } }\n",
    )
    .unwrap();
    assert_eq!(g.spec.graph, "2024");
    assert_eq!(g.spec.description.as_deref(), Some("yes"));
    assert_eq!(
        g.spec.nodes["a"].config,
        serde_json::json!({"q": "12", "h": 16, "o": 8, "n": null, "b": true, "f": -15.0, "s": "true"})
    );
    // A quoted boolean is a string, not a boolean.
    single(
        &["graph: g", "nodes: { a: { spin: 'true' } }"],
        (2, 21),
        "wrong type for `nodes.a.spin`: string \"true\"",
    );
}

#[test]
fn positions_for_paths() {
    let g = load_file(&fixture("valid_pipeline.yaml")).unwrap();
    let levels = [k("nodes"), k("log"), k("config"), k("levels")];
    let mut p = levels.to_vec();
    p.extend([Index(1), k("threshold")]);
    assert_eq!(g.position(&p), (31, 22));
    assert_eq!(g.key_position(&p), (31, 11));
    // Missing: the deepest existing element.
    assert_eq!(g.position(&[k("nodes"), k("log"), k("host")]), (17, 5));
    assert_eq!(g.position(&[k("nodes"), k("nobody"), k("host")]), (5, 3));
    let mut past = levels.to_vec();
    past.push(Index(9));
    assert_eq!(g.position(&past), (29, 9));
    // A string-form input has no `from` key: its value is the position.
    assert_eq!(
        g.position(&[k("nodes"), k("scale"), k("inputs"), k("x"), k("from")]),
        (12, 10)
    );
}

#[test]
fn size_cap() {
    let big = format!("graph: g\nnodes: {{}}\n#{}\n", "x".repeat(MAX_FILE_BYTES));
    let d = load_str(Path::new("big.yaml"), &big).unwrap_err();
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].message, "the graph file is larger than 4 MiB");

    let dir = temp_dir("size");
    let path = dir.join("big.yaml");
    std::fs::write(&path, &big).unwrap();
    let d = load_file(&path).unwrap_err();
    assert_eq!(d[0].message, "the graph file is larger than 4 MiB");
    assert_eq!(d[0].file, path);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn unreadable_and_non_utf8_files() {
    let d = load_file(Path::new("/nonexistent/dexflow/graph.yaml")).unwrap_err();
    assert_eq!((d[0].line, d[0].col), (1, 1));
    assert!(
        d[0].message.starts_with("cannot open the graph file"),
        "{}",
        d[0]
    );

    let dir = temp_dir("utf8");
    let path = dir.join("bad.yaml");
    std::fs::write(&path, b"graph: g\nnodes: \xff\n").unwrap();
    let d = load_file(&path).unwrap_err();
    assert_eq!(
        (d[0].line, d[0].col, d[0].message.as_str()),
        (2, 8, "the graph file is not valid UTF-8 text")
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn alias_bombs_are_refused() {
    let mut bomb =
        String::from("graph: g\nnodes: {}\nrecord:\n  a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n");
    for i in 1..9 {
        let refs = vec![format!("*a{}", i - 1); 10].join(", ");
        bomb.push_str(&format!("  a{i}: &a{i} [{refs}]\n"));
    }
    let d = load_str(Path::new("g.yaml"), &bomb).unwrap_err();
    assert_eq!(d.len(), 1);
    assert!(d[0].message.contains("more than 500000 values"), "{}", d[0]);
}

#[test]
fn deep_nesting_does_not_overflow() {
    for deep in [
        "[".repeat(100_000),
        format!("graph: g\nnodes: {}", "[".repeat(100_000)),
        format!("graph: g\nnodes: {}", "{a: ".repeat(100_000)),
        format!("graph: g\nrecord:\n{}", "- ".repeat(100_000)),
        (0..2000)
            .map(|i| format!("{}k:\n", " ".repeat(i)))
            .collect(),
    ] {
        let d = load_str(Path::new("g.yaml"), &deep).unwrap_err();
        assert!(d[0].message.contains("nested"), "{}", d[0]);
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("dexflow-graph-load-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn crlf_and_multibyte_text_count_lines_and_characters() {
    let d = load_str(
        Path::new("g.yaml"),
        "graph: g\r\nnodes:\r\n  a: { rate: 1 }\r\n",
    )
    .unwrap_err();
    assert_eq!(
        (d[0].line, d[0].col, d[0].message.as_str()),
        (3, 8, "unknown field `rate`")
    );
    // Columns count characters, not bytes.
    let d = load_str(
        Path::new("g.yaml"),
        "graph: g\nnodes:\n  a: { host: \"é→\", rate: 1 }\n",
    )
    .unwrap_err();
    assert_eq!((d[0].line, d[0].col), (3, 20), "{}", d[0]);
}

#[test]
fn partial_load_keeps_every_part_that_loads() {
    let lines = [
        "graph: g",
        "description: [x]",
        "hosts: { nuc: {}, arm: { cpus: 2 } }",
        "record: { path: a, limit: .inf }",
        "nodes:",
        "  a: { operator: k, rate_hz: 5 }",
        "  b: { operator: k, rate: 5 }",
        "  c: 7",
        "  d: { inputs: { x: { from: a/y, trigger: maybe } } }",
        "  e: { operator: k, config: { f: .nan } }",
        "  f: { operator: k, inputs: { x: a/y } }",
        "unknown: 1",
    ];
    let all = errors(&lines);
    let g = load_str_partial(Path::new("g.yaml"), &text(&lines)).unwrap();
    // The same diagnostics as the strict loader, in the same order (by position).
    assert_eq!(g.diagnostics(), all.as_slice());
    assert!(!g.is_complete());
    let at: Vec<(usize, usize)> = all.iter().map(|d| (d.line, d.col)).collect();
    assert_eq!(
        at,
        [
            (2, 14),
            (3, 26),
            (4, 20),
            (7, 21),
            (8, 6),
            (9, 43),
            (10, 34),
            (12, 1)
        ],
        "{}",
        render(&all)
    );

    assert_eq!(g.spec.graph, "g");
    assert!(!g.field_failed("graph"));
    assert!(g.field_failed("description"));
    assert_eq!(g.spec.description, None);
    assert!(g.field_failed("record"));
    assert_eq!(g.spec.record, None);
    assert!(!g.field_failed("hosts"));
    assert_eq!(g.spec.hosts.keys().collect::<Vec<_>>(), ["nuc"]);
    assert_eq!(g.unloaded_hosts().iter().collect::<Vec<_>>(), ["arm"]);
    assert!(!g.field_failed("nodes"));
    assert!(!g.field_failed("unknown"));
    assert_eq!(g.spec.nodes.keys().collect::<Vec<_>>(), ["a", "f"]);
    assert_eq!(g.spec.nodes["f"].inputs["x"].from, "a/y");
    assert_eq!(
        g.unloaded_nodes().iter().collect::<Vec<_>>(),
        ["b", "c", "d", "e"]
    );
    // Positions still come from the whole text, loaded or not.
    assert_eq!(g.position(&[k("nodes"), k("b"), k("rate")]), (7, 27));
}

#[test]
fn partial_load_of_missing_top_level_fields() {
    let g = load_str_partial(Path::new("g.yaml"), "description: d\n").unwrap();
    let messages: Vec<&str> = g.diagnostics().iter().map(|d| d.message.as_str()).collect();
    assert_eq!(messages, ["missing field `graph`", "missing field `nodes`"]);
    assert!(g.field_failed("graph") && g.field_failed("nodes"));
    assert_eq!(g.spec.graph, "");
    assert!(g.spec.nodes.is_empty());
    assert_eq!(g.spec.description.as_deref(), Some("d"));

    let g = load_str_partial(Path::new("g.yaml"), "graph: g\nnodes: 3\nhosts: [a]\n").unwrap();
    assert!(g.field_failed("nodes") && g.field_failed("hosts"));
    assert!(!g.field_failed("graph"));
    assert_eq!(g.diagnostics().len(), 2, "{}", render(g.diagnostics()));
}

#[test]
fn partial_load_fails_only_without_a_document() {
    for text in ["", "- a\n", "graph: g\nnodes: { a: [1, 2 }\n"] {
        let partial = load_str_partial(Path::new("g.yaml"), text).unwrap_err();
        assert_eq!(partial, load_str(Path::new("g.yaml"), text).unwrap_err());
    }
    let big = format!("graph: g\nnodes: {{}}\n#{}\n", "x".repeat(MAX_FILE_BYTES));
    assert!(load_str_partial(Path::new("g.yaml"), &big).is_err());
    assert!(load_file_partial(Path::new("/nonexistent/dexflow/graph.yaml")).is_err());

    // A complete graph loads the same either way.
    let strict = load_file(&fixture("valid_pipeline.yaml")).unwrap();
    let partial = load_file_partial(&fixture("valid_pipeline.yaml")).unwrap();
    assert!(partial.is_complete());
    assert!(partial.diagnostics().is_empty() && partial.unloaded_nodes().is_empty());
    assert_eq!(partial.spec, strict.spec);
}

// ---------------------------------------------------------------------------------------------
// `config_file:`: a node's config in a file of its own.

/// Writes `files` (path relative to `dir`, content) under `dir`, creating folders.
fn write_files(dir: &Path, files: &[(&str, &str)]) {
    for (name, content) in files {
        let path = dir.join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, content).unwrap();
    }
}

#[test]
fn config_file_loads_to_the_same_config_as_inline() {
    let dir = temp_dir("config-file");
    let inline = load_str(
        &dir.join("graphs/inline.yaml"),
        &text(&[
            "graph: g",
            "nodes:",
            "  cam:",
            "    operator: capture.sim",
            "    rate_hz: 30",
            "    config:",
            "      width: 1280",
            "      gains: [0.5, -1, 2e3]",
            "      roi: { x: 0, label: \"front\", on: true }",
        ]),
    )
    .unwrap();
    let want = &inline.spec.nodes["cam"].config;
    assert_eq!(want["gains"][2], 2000.0);
    assert!(inline.config_file("cam").is_none());

    write_files(
        &dir,
        &[
            (
                "graphs/configs/cam.yaml",
                "# the front camera\nwidth: 1280\ngains: [0.5, -1, 2e3]\nroi:\n  x: 0\n  label: front\n  on: true\n",
            ),
            (
                "graphs/configs/cam.json",
                "{\n\t\"width\": 1280,\n\t\"gains\": [0.5, -1, 2e3],\n\t\"roi\": {\"x\":0,\"label\":\"front\",\"on\":true}\n}\n",
            ),
            ("graphs/configs/empty.yaml", "# nothing to set\n"),
            (
                "graphs/g.yaml",
                &text(&[
                    "graph: g",
                    "nodes:",
                    "  cam: { operator: capture.sim, rate_hz: 30, config_file: configs/cam.yaml }",
                    "  json: { operator: capture.sim, rate_hz: 30, config_file: configs/cam.json }",
                    "  plain: { operator: capture.sim, rate_hz: 30, config_file: configs/empty.yaml }",
                ]),
            ),
        ],
    );
    let graph = dir.join("graphs/g.yaml");
    let g = load_file(&graph).unwrap_or_else(|e| panic!("{}", render(&e)));
    assert_eq!(&g.spec.nodes["cam"].config, want);
    assert_eq!(&g.spec.nodes["json"].config, want);
    // An empty file is no config, as no `config:` is.
    assert_eq!(g.spec.nodes["plain"].config, serde_json::Value::Null);
    assert_eq!(
        g.spec.nodes["cam"].config_file.as_deref(),
        Some("configs/cam.yaml")
    );

    // Relative to the graph file's folder, not to the working directory.
    let file = g.config_file("cam").unwrap();
    assert_eq!(file.path, dir.join("graphs/configs/cam.yaml"));
    assert!(file.absolute.is_absolute(), "{}", file.absolute.display());
    assert_eq!(
        std::fs::canonicalize(&file.absolute).unwrap(),
        std::fs::canonicalize(&file.path).unwrap()
    );
    assert!(file.text.starts_with("# the front camera"));
    // Positions inside the config file, for the checker.
    assert_eq!(file.position(&[k("roi"), k("label")]), (6, 10));
    assert_eq!(file.key_position(&[k("roi"), k("label")]), (6, 3));
    assert_eq!(
        g.config_file("json")
            .unwrap()
            .position(&[k("gains"), Index(1)]),
        (3, 17)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn config_and_config_file_together_is_an_error_naming_both() {
    let lines = [
        "graph: g",
        "nodes:",
        "  cam:",
        "    operator: capture.sim",
        "    rate_hz: 30",
        "    config: { width: 1 }",
        "    config_file: cam.yaml",
        "  ok: { operator: capture.sim, rate_hz: 1 }",
    ];
    let d = single(
        &lines,
        (3, 3),
        "node `cam` has both `config` and `config_file`",
    );
    let help = d.help.as_deref().unwrap();
    assert!(
        help.starts_with("keep one: `config` holds") && help.contains("`config_file` names"),
        "{help}"
    );
    let g = load_str_partial(Path::new("g.yaml"), &text(&lines)).unwrap();
    assert_eq!(g.unloaded_nodes().iter().collect::<Vec<_>>(), ["cam"]);
    assert!(g.spec.nodes.contains_key("ok"));
}

#[test]
fn unreadable_config_file_names_the_path_and_the_node() {
    let dir = temp_dir("config-file-missing");
    std::fs::create_dir_all(dir.join("graphs/configs")).unwrap();
    let graph = dir.join("graphs/g.yaml");
    let t = text(&[
        "graph: g",
        "nodes:",
        "  cam: { operator: capture.sim, rate_hz: 30, config_file: configs/nope.yaml }",
        "  dir: { operator: capture.sim, rate_hz: 30, config_file: configs }",
        "  blank: { operator: capture.sim, rate_hz: 30, config_file: \"\" }",
        "  ok: { operator: capture.sim, rate_hz: 30 }",
        "  typo: { operator: capture.sim, rat: 30, config_file: configs/gone.yaml }",
    ]);
    std::fs::write(&graph, &t).unwrap();
    let all = load_file(&graph).unwrap_err();
    assert_eq!(all.len(), 5, "{}", render(&all));
    let positions: Vec<(usize, usize)> = all.iter().map(|d| (d.line, d.col)).collect();
    assert_eq!(
        positions,
        [(3, 59), (4, 59), (5, 61), (7, 34), (7, 56)],
        "{}",
        render(&all)
    );
    assert!(all.iter().all(|d| d.file == graph), "{}", render(&all));

    let missing = dir.join("graphs/configs/nope.yaml");
    assert!(
        all[0].message.starts_with(&format!(
            "cannot read config file `{}` of node `cam`: ",
            missing.display()
        )),
        "{}",
        all[0]
    );
    assert_eq!(
        all[0].help.as_deref(),
        Some(
            format!(
                "`config_file` is a YAML or JSON file, relative to the graph file's folder (`{}`)",
                dir.join("graphs").display()
            )
            .as_str()
        )
    );
    assert!(
        all[1].message.starts_with(&format!(
            "cannot read config file `{}` of node `dir`: ",
            dir.join("graphs/configs").display()
        )),
        "{}",
        all[1]
    );
    assert_eq!(all[2].message, "`config_file` of node `blank` is empty");
    // An error in another field of the node does not hide the config file's.
    assert_eq!(all[3].message, "unknown field `rat`");
    assert!(
        all[4].message.starts_with("cannot read config file `")
            && all[4].message.contains("gone.yaml` of node `typo`: "),
        "{}",
        all[4]
    );

    let g = load_file_partial(&graph).unwrap();
    let unloaded: Vec<&String> = g.unloaded_nodes().iter().collect();
    assert_eq!(unloaded, ["blank", "cam", "dir", "typo"]);
    assert!(g.spec.nodes.contains_key("ok"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn errors_in_a_config_file_are_reported_at_its_own_lines() {
    let dir = temp_dir("config-file-errors");
    write_files(
        &dir,
        &[
            ("graphs/cam.yaml", "width: 640\nheight: 480\nmode: a: b\n"),
            (
                "graphs/cam.json",
                "{\n  \"width\": 640,\n  \"height\": 480\n  \"fps\": 30\n}\n",
            ),
            ("graphs/gain.yaml", "gain: .inf\nbias: 1\ngain: 2\n"),
        ],
    );
    let graph = dir.join("graphs/g.yaml");
    std::fs::write(
        &graph,
        text(&[
            "graph: g",
            "nodes:",
            "  cam: { operator: capture.sim, rate_hz: 30, config_file: cam.yaml }",
            "  json: { operator: capture.sim, rate_hz: 30, config_file: cam.json }",
            "  gain: { operator: capture.sim, rate_hz: 30, config_file: gain.yaml }",
            "  other: { operator: capture.sim, rate: 30 }",
        ]),
    )
    .unwrap();
    let all = load_file(&graph).unwrap_err();
    let summary: Vec<(PathBuf, usize, usize)> = all
        .iter()
        .map(|d| (d.file.clone(), d.line, d.col))
        .collect();
    let cam = dir.join("graphs/cam.yaml");
    let json = dir.join("graphs/cam.json");
    let gain = dir.join("graphs/gain.yaml");
    // Every error at once, each in its own file, sorted by file then position.
    assert_eq!(all.len(), 5, "{}", render(&all));
    // The missing `,` after `480` is found at the next entry (where the parser notices it).
    assert_eq!(
        (&summary[0].0, summary[0].1),
        (&json, 4),
        "{}",
        render(&all)
    );
    assert_eq!(summary[1].0, cam);
    assert_eq!(summary[1].1, 3, "{}", render(&all));
    assert_eq!(summary[2], (graph.clone(), 6, 35), "{}", render(&all));
    assert_eq!(summary[3], (gain.clone(), 1, 7), "{}", render(&all));
    assert_eq!(summary[4], (gain.clone(), 3, 1), "{}", render(&all));

    // The YAML syntax error names the config file, its line, and the node.
    let rendered = all[1].to_string();
    assert!(
        rendered.starts_with(&format!(
            "{}:3:{}: error: config file of node `cam`: invalid YAML: mapping values are not allowed",
            cam.display(),
            all[1].col
        )),
        "{rendered}"
    );
    assert!(
        all[0]
            .message
            .starts_with("config file of node `json`: invalid YAML: "),
        "{}",
        all[0]
    );
    assert_eq!(all[2].message, "unknown field `rate`");
    assert_eq!(
        all[3].message,
        "config file of node `gain`: `.inf` cannot be stored here: JSON values have no infinity or NaN"
    );
    assert_eq!(
        all[4].message,
        "config file of node `gain`: duplicate key `gain` (first defined at 1:1)"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn config_files_that_are_not_text_or_too_large() {
    let dir = temp_dir("config-file-bytes");
    std::fs::write(dir.join("bad.yaml"), b"width: 640\nmode: \xff\n").unwrap();
    let big = format!("a: 1\n#{}\n", "x".repeat(MAX_FILE_BYTES));
    std::fs::write(dir.join("big.yaml"), big).unwrap();
    let graph = dir.join("g.yaml");
    std::fs::write(
        &graph,
        text(&[
            "graph: g",
            "nodes:",
            "  bad: { operator: capture.sim, rate_hz: 30, config_file: bad.yaml }",
            "  big: { operator: capture.sim, rate_hz: 30, config_file: big.yaml }",
        ]),
    )
    .unwrap();
    let all = load_file(&graph).unwrap_err();
    let got: Vec<(PathBuf, usize, usize, &str)> = all
        .iter()
        .map(|d| (d.file.clone(), d.line, d.col, d.message.as_str()))
        .collect();
    assert_eq!(
        got,
        [
            (
                dir.join("bad.yaml"),
                2,
                7,
                "config file of node `bad`: the file is not valid UTF-8 text"
            ),
            (
                dir.join("big.yaml"),
                1,
                1,
                "config file of node `big`: the file is larger than 4 MiB"
            ),
        ],
        "{}",
        render(&all)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
