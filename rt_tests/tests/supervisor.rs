//! The supervisor with real processes: restarts after SIGKILL, readiness failures, restart limits,
//! clean shutdown (nothing left in /dev/shm), the inspection commands, and external operators.

use std::time::Duration;

use dexflow_rt_tests::*;

const LONG: Duration = Duration::from_secs(60);

fn pipeline(graph: &str, relay_extra: &str) -> String {
    format!(
        r#"
graph: {graph}
nodes:
  source: {{ operator: diag.pose_source, rate_hz: 100 }}
  relay:
    operator: diag.pose_relay
    inputs: {{ pose: source/pose }}
    restart: {{ policy: on_failure, max_restarts: 3, backoff_ms: 50 }}
    {relay_extra}
  sink: {{ operator: diag.pose_sink, inputs: {{ pose: relay/pose }} }}
"#
    )
}

#[test]
fn a_node_killed_by_sigkill_is_restarted_and_nothing_is_left_in_shm() {
    let p = prefix("kill");
    let g = graph_file("kill", &pipeline("kill-test", ""));
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    let rows = wait_for(LONG, "all nodes running", || {
        ps(&p, "kill-test").filter(|r| r.len() == 3 && r.iter().all(|n| n.2 == "running"))
    });
    let relay = rows.iter().find(|r| r.0 == "relay").unwrap().1;
    let record = node_record_of(&p, relay).expect("the relay's iceoryx2 node record");
    // SAFETY: killing the relay process the supervisor started.
    unsafe { libc::kill(relay as libc::pid_t, libc::SIGKILL) };
    let rows = wait_for(LONG, "the relay restarted", || {
        ps(&p, "kill-test").filter(|r| {
            r.iter()
                .any(|n| n.0 == "relay" && n.3 == 1 && n.2 == "running")
        })
    });
    let new_pid = rows.iter().find(|r| r.0 == "relay").unwrap().1;
    assert_ne!(new_pid, relay);
    // While the graph runs: the dead relay's node record, and with it its ports and shared
    // memory, were reclaimed by the supervisor's sweep.
    wait_for(LONG, "the dead relay's resources reclaimed", || {
        (!record.exists()).then_some(())
    });
    assert!(
        node_record_of(&p, new_pid).is_some(),
        "the new relay has its own record"
    );
    // The restarted relay carries data again: the sink's received count grows.
    let received = |p: &str| -> Option<u64> {
        let out = dexflow_cmd(
            p,
            &["top", "--graph", "kill-test", "--once"],
            Duration::from_secs(20),
        );
        let t = String::from_utf8_lossy(&out.stdout).to_string();
        t.lines()
            .find(|l| l.starts_with("sink.pose"))
            .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
    };
    let before = wait_for(LONG, "sink figures", || received(&p));
    wait_for(LONG, "samples after the restart", || {
        received(&p).filter(|n| *n > before + 20)
    });
    let out = run.interrupt(LONG);
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("was killed by signal 9"),
        "{}",
        text(&out)
    );
    assert_eq!(
        leftovers(&p),
        Vec::<String>::new(),
        "shared memory left behind"
    );
}

#[test]
fn a_node_that_fails_to_start_fails_the_launch_with_its_name_and_why() {
    let p = prefix("notready");
    let g = graph_file(
        "notready",
        r#"
graph: notready
nodes:
  source: { operator: diag.pose_source, rate_hz: 50 }
  camera:
    operator: diag.fault
    inputs: { pose: source/pose }
    restart: { policy: never }
    config: { fail_start: "no L515 found on USB" }
"#,
    );
    let out = Running::start(&p, g.to_str().unwrap(), &[]).wait(LONG);
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    assert!(t.contains("node `camera` did not become ready"), "{t}");
    assert!(t.contains("no L515 found on USB"), "{t}");
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn a_node_without_heartbeat_within_its_ready_timeout_fails_the_launch() {
    let p = prefix("slowstart");
    let g = graph_file(
        "slowstart",
        r#"
graph: slowstart
nodes:
  slow:
    operator: diag.fault
    ready_timeout_s: 0.5
    rate_hz: 10
    config: { start_delay_ms: 5000 }
"#,
    );
    let out = Running::start(&p, g.to_str().unwrap(), &[]).wait(LONG);
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    assert!(
        t.contains("node `slow` did not become ready: no heartbeat within 0.5 s"),
        "{t}"
    );
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn a_crashing_node_is_restarted_up_to_its_limit_then_the_graph_stops() {
    let p = prefix("crashloop");
    let g = graph_file(
        "crashloop",
        &pipeline("crashloop", "").replace(
            "operator: diag.pose_relay",
            "operator: diag.fault\n    config: { crash_at_step: 5 }",
        ),
    );
    let out = Running::start(&p, g.to_str().unwrap(), &[]).wait(LONG);
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    assert!(
        t.contains("node `relay` was killed by signal 6 after 3 restarts (max_restarts 3)"),
        "{t}"
    );
    assert_eq!(t.matches("restarting in").count(), 3, "{t}");
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn topics_echo_hz_and_top_inspect_a_running_graph() {
    let p = prefix("inspect");
    // The source also asks for real-time settings; `top` reports whether they were applied.
    let g = graph_file(
        "inspect",
        &pipeline("inspect", "").replace(
            "source: { operator: diag.pose_source, rate_hz: 100 }",
            "source: { operator: diag.pose_source, rate_hz: 100, rt: { priority: 10, cpu: 0 } }",
        ),
    );
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    wait_for(LONG, "all nodes running", || {
        ps(&p, "inspect").filter(|r| r.len() == 3 && r.iter().all(|n| n.2 == "running"))
    });

    let out = dexflow_cmd(&p, &["topics", "--graph", "inspect"], LONG);
    let t = text(&out);
    assert!(
        t.contains("dexflow/inspect/source/pose") && t.contains("dexflow.Pose.v1"),
        "{t}"
    );
    assert!(t.contains("dexflow/inspect/relay/pose"), "{t}");

    let out = dexflow_cmd(
        &p,
        &["echo", "source/pose", "--graph", "inspect", "-n", "3"],
        LONG,
    );
    let t = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(
        t.lines().filter(|l| l.starts_with("Pose {")).count(),
        3,
        "{t}"
    );
    assert!(t.contains("frame_id: \"world\""), "{t}");

    let out = dexflow_cmd(
        &p,
        &["hz", "source/pose", "--graph", "inspect", "--for", "2s"],
        LONG,
    );
    let t = String::from_utf8_lossy(&out.stdout).to_string();
    let hz: f64 = t
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{}", text(&out)));
    // The rate comes from the capture stamps of a 100 Hz absolute-time schedule.
    assert!((90.0..110.0).contains(&hz), "{t}");

    let out = dexflow_cmd(&p, &["top", "--graph", "inspect", "--once"], LONG);
    let t = String::from_utf8_lossy(&out.stdout).to_string();
    for node in ["source", "relay", "sink"] {
        assert!(t.lines().any(|l| l.starts_with(node)), "{t}");
    }
    assert!(t.contains("relay.pose") && t.contains("sink.pose"), "{t}");
    let source_row = t.lines().find(|l| l.starts_with("source")).unwrap();
    let applied = dexflow_runtime::rt::apply(&dexflow_runtime::rt::RtRequest {
        priority: None,
        cpu: Some(0),
        lock_memory: false,
    });
    if applied.all_applied() {
        // SCHED_FIFO is permitted on this machine (root); otherwise `top` says NO, never fails.
        assert!(source_row.trim_end().ends_with("yes"), "{t}");
    }
    assert!(
        t.lines()
            .find(|l| l.starts_with("relay"))
            .unwrap()
            .trim_end()
            .ends_with('-'),
        "{t}"
    );

    let out = dexflow_cmd(&p, &["stop", "--graph", "inspect"], LONG);
    assert!(out.status.success(), "{}", text(&out));
    let out = run.wait(LONG);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn an_operator_from_its_own_crate_runs_as_an_external_executable() {
    binary("dexflow-example-operator", "dexflow-example-scale-pose");
    let p = prefix("external");
    let run = Running::start(&p, "graphs/custom_operator.yaml", &[]);
    wait_for(LONG, "all nodes running", || {
        ps(&p, "custom-operator").filter(|r| r.len() == 3 && r.iter().all(|n| n.2 == "running"))
    });
    let out = dexflow_cmd(
        &p,
        &[
            "echo",
            "scale/pose",
            "--graph",
            "custom-operator",
            "-n",
            "1",
        ],
        LONG,
    );
    let t = String::from_utf8_lossy(&out.stdout).to_string();
    // The source traces a 0.2 m circle; the external operator scales it by 2 about the origin.
    let nums: Vec<f64> = t
        .split("position: [")
        .nth(1)
        .and_then(|r| r.split(']').next())
        .map(|s| s.split(',').filter_map(|v| v.trim().parse().ok()).collect())
        .unwrap_or_else(|| panic!("{}", text(&out)));
    let r = (nums[0] * nums[0] + nums[1] * nums[1]).sqrt();
    assert!((r - 0.4).abs() < 1e-9, "radius {r} in {t}");
    assert!(t.contains("right_wrist"), "{t}");
    let out = run.interrupt(LONG);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn check_reports_every_error_with_its_position_and_starts_nothing() {
    let g = graph_file(
        "broken",
        "graph: broken\nnodes:\n  a: { operator: diag.pose_source, rate_hz: 0 }\n  b: { operator: diag.pose_relya, inputs: { pose: a/pose } }\n  c: { operator: diag.pose_sink, inputs: { pose: nowhere/pose } }\n",
    );
    let p = prefix("broken");
    let out = dexflow_cmd(&p, &["check", g.to_str().unwrap()], LONG);
    let t = text(&out);
    assert_eq!(out.status.code(), Some(1), "{t}");
    let file = g.display().to_string();
    assert!(
        t.contains(&format!("{file}:3:")),
        "rate error at line 3: {t}"
    );
    assert!(
        t.contains(&format!("{file}:4:")) && t.contains("diag.pose_relay"),
        "unknown kind with a suggestion: {t}"
    );
    assert!(
        t.contains(&format!("{file}:5:")) && t.contains("nowhere"),
        "unknown node: {t}"
    );
    let out = dexflow_cmd(&p, &["run", g.to_str().unwrap(), "--for", "1s"], LONG);
    assert!(!out.status.success());
    assert!(text(&out).contains("nothing was started"), "{}", text(&out));
}

/// Examples are tests: every graph in `graphs/` checks clean and runs briefly.
#[test]
fn every_graph_in_graphs_checks_and_runs() {
    binary("dexflow-example-operator", "dexflow-example-scale-pose");
    let mut graphs: Vec<_> = std::fs::read_dir(workspace().join("graphs"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    graphs.sort();
    assert!(!graphs.is_empty());
    for g in graphs {
        let p = prefix(&format!("ex{}", g.file_stem().unwrap().to_string_lossy()));
        let out = dexflow_cmd(&p, &["check", g.to_str().unwrap()], LONG);
        assert!(out.status.success(), "{}: {}", g.display(), text(&out));
        // Recorded to a temporary file (not the graph's own `record.path`), which must be a
        // complete recording.
        let rec = std::env::temp_dir().join(format!(
            "dexflow-ex-{}-{}.mcap",
            std::process::id(),
            g.file_stem().unwrap().to_string_lossy()
        ));
        let _ = std::fs::remove_file(&rec);
        let out = dexflow_cmd(
            &p,
            &[
                "run",
                g.to_str().unwrap(),
                "--for",
                "2s",
                "--record",
                rec.to_str().unwrap(),
            ],
            LONG,
        );
        assert!(out.status.success(), "{}: {}", g.display(), text(&out));
        assert_eq!(leftovers(&p), Vec::<String>::new(), "{}", g.display());
        let info = dexflow_cmd(&p, &["mcap", "info", rec.to_str().unwrap()], LONG);
        assert!(
            info.status.success() && text(&info).contains("status:       complete"),
            "{}: {}",
            g.display(),
            text(&info)
        );
        let _ = std::fs::remove_file(&rec);
    }
}

#[test]
fn a_type_mismatch_between_two_processes_is_caught_when_the_port_opens() {
    use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
    use dexflow_runtime::port::EdgeParams;
    let p = prefix("mismatch");
    let g = graph_file("mismatch", &pipeline("mismatch", ""));
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    wait_for(LONG, "all nodes running", || {
        ps(&p, "mismatch").filter(|r| r.len() == 3 && r.iter().all(|n| n.2 == "running"))
    });
    // A second process whose blob input is wired, by hand, to the running Pose stream.
    let edge = EdgeParams {
        service: "dexflow/mismatch/source/pose".into(),
        buffer: 2,
        max_subscribers: 2,
        max_publishers: 2,
        max_slice_len: 64,
    };
    let launch = NodeLaunch {
        operator: "diag.blob_sink".into(),
        inputs: [(
            "blob".to_string(),
            InputLaunch {
                edge,
                queue: 2,
                deadline_ns: None,
                trigger: true,
                from: "source/pose".into(),
            },
        )]
        .into_iter()
        .collect(),
        ready_timeout_s: 5.0,
        ..NodeLaunch::new("mismatch", "intruder")
    };
    let child = std::process::Command::new(dexflow())
        .arg("node")
        .env("DEXFLOW_IOX_PREFIX", &p)
        .env(
            "DEXFLOW_NODE_LAUNCH",
            serde_json::to_string(&launch).unwrap(),
        )
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let out = wait_output(child, LONG);
    let t = text(&out);
    assert_eq!(out.status.code(), Some(2), "{t}");
    assert!(
        t.contains("message type mismatch on `dexflow/mismatch/source/pose`"),
        "{t}"
    );
    assert!(
        t.contains("dexflow.BlobHeader.v1[u8]") && t.contains("dexflow.Pose.v1"),
        "both type names: {t}"
    );
    // The running graph is unaffected.
    assert!(
        ps(&p, "mismatch")
            .unwrap()
            .iter()
            .all(|n| n.2 == "running" && n.3 == 0)
    );
    let out = run.interrupt(LONG);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn a_restarted_node_that_hangs_is_held_to_its_ready_timeout() {
    let p = prefix("hangrestart");
    let marker = std::env::temp_dir().join(format!("dexflow-hang-{}", std::process::id()));
    let _ = std::fs::remove_file(&marker);
    let g = graph_file(
        "hangrestart",
        &format!(
            r#"
graph: hangrestart
nodes:
  source: {{ operator: diag.pose_source, rate_hz: 50 }}
  relay:
    operator: diag.fault
    inputs: {{ pose: source/pose }}
    ready_timeout_s: 1.0
    restart: {{ policy: on_failure, max_restarts: 2, backoff_ms: 50 }}
    config: {{ hang_start_if_file: "{}" }}
"#,
            marker.display()
        ),
    );
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    let rows = wait_for(LONG, "all nodes running", || {
        ps(&p, "hangrestart").filter(|r| r.len() == 2 && r.iter().all(|n| n.2 == "running"))
    });
    std::fs::write(&marker, b"hang").unwrap();
    let relay = rows.iter().find(|r| r.0 == "relay").unwrap().1;
    // SAFETY: killing a process the supervisor started.
    unsafe { libc::kill(relay as libc::pid_t, libc::SIGKILL) };
    let out = run.wait(LONG);
    let _ = std::fs::remove_file(&marker);
    let t = text(&out);
    assert!(!out.status.success(), "{t}");
    assert_eq!(
        t.matches("did not become ready within 1 s of its restart")
            .count(),
        2,
        "{t}"
    );
    assert!(
        t.contains("node `relay` was killed by signal 9 after 2 restarts"),
        "{t}"
    );
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn check_gives_up_on_an_executable_that_never_answers() {
    let dir = std::env::temp_dir().join(format!("dexflow-hang-exe-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let exe = dir.join("hang.sh");
    std::fs::write(&exe, "#!/bin/sh\nsleep 60\n").unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();
    let g = dir.join("g.yaml");
    std::fs::write(
        &g,
        "graph: hangexe\nnodes:\n  a: { exe: ./hang.sh, rate_hz: 10 }\n",
    )
    .unwrap();
    let out = dexflow_cmd(&prefix("hangexe"), &["check", g.to_str().unwrap()], LONG);
    let t = text(&out);
    assert_eq!(out.status.code(), Some(1), "{t}");
    assert!(t.contains("did not answer within 10 s"), "{t}");
}
