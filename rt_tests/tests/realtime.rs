//! The real-time claims, shown on the DexCap rollout graph (`graphs/dexcap_rollout.yaml`: the
//! simulated rig, resampling, point clouds, the diffusion policy, the 20 Hz controller and the
//! simulated bimanual robot) run as real processes, by counting, never by wall-clock thresholds:
//!
//! - slow steps injected into the controller (`DEXFLOW_FAULTS`) are reported by `dexflow bench`
//!   as the controller's deadline misses, at least one per injected step in the window, in as
//!   many intervals of its timeline, and the summary names it with its count; the same report carries every node, every edge, the end-to-end path from
//!   the camera to the robot command, baselines and an SVG, and `dexflow bench --compare` of the
//!   report with itself matches every row;
//! - the simulated robot killed by SIGKILL mid-run is restarted; meanwhile the controller
//!   commands HOLD (its state input is stale) and resumes tracking afterwards, and the recorder
//!   keeps every other stream without a gap;
//! - under CPU stress (one busy process per CPU beside the graph) every command the controller
//!   published reaches the recorder, and every tick missing from the commands' 50 ms grid was
//!   counted by the controller as a skipped tick;
//! - after each run nothing of the run is left in /dev/shm or iceoryx2's directories.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use dexflow_rt_tests::*;
use dexflow_runtime::record::codec::Sample;
use dexflow_schemas::*;
use serde_json::Value;

const LONG: Duration = Duration::from_secs(300);

/// The tests run one at a time: each is a whole graph, and one of them loads every CPU.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}
const GRAPH: &str = "graphs/dexcap_rollout.yaml";
const CONTROL_PERIOD_NS: u64 = 50_000_000;

fn out_dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dexflow-rt-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `dexflow bench GRAPH ARGS --json DIR/report.json` in the test's domain, with `faults` in
/// `DEXFLOW_FAULTS`; returns the report and the output.
fn bench(
    graph: &Path,
    prefix: &str,
    dir: &Path,
    args: &[&str],
    faults: Option<&str>,
) -> (Value, String) {
    let json = dir.join("report.json");
    let mut cmd = Command::new(dexflow());
    cmd.arg("bench")
        .arg(graph)
        .args(args)
        .arg("--json")
        .arg(&json)
        .current_dir(workspace())
        .env("DEXFLOW_IOX_PREFIX", prefix)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    if let Some(f) = faults {
        cmd.env("DEXFLOW_FAULTS", f);
    }
    let o = wait_output(cmd.spawn().expect("start dexflow bench"), LONG);
    let t = text(&o);
    assert!(o.status.success(), "dexflow bench failed:\n{t}");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["format"], "dexflow.bench.graph.v1");
    (report, t)
}

fn node<'a>(report: &'a Value, name: &str) -> &'a Value {
    report["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["name"] == name)
        .unwrap_or_else(|| panic!("node `{name}` in the report"))
}

fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("{v} is not a count"))
}

fn no_leftovers(prefix: &str) {
    assert_eq!(
        leftovers(prefix),
        Vec::<String>::new(),
        "shared memory left behind"
    );
}

#[test]
fn slow_steps_injected_into_the_controller_are_its_deadline_misses_in_the_bench_report() {
    let _serial = serial();
    let p = prefix("slow");
    let dir = out_dir("slow");
    // Every 20th step of the 20 Hz controller (once a second) takes 120 ms more: beyond its
    // 50 ms deadline.
    let (r, t) = bench(
        Path::new(GRAPH),
        &p,
        &dir,
        &[
            "--for",
            "8s",
            "--warmup",
            "2s",
            "--no-record",
            "--baseline-samples",
            "30",
        ],
        Some("control:slow=120,at=0,every=20,times=100000"),
    );
    no_leftovers(&p);
    let control = node(&r, "control");
    let steps = u(&control["steps"]);
    let misses = u(&control["misses"]);
    assert!(steps > 40, "the controller stepped in the window: {t}");
    // Steps numbered 20k fall in the window at least steps / 20 - 1 times, each one a miss.
    assert!(
        misses + 1 >= steps / 20,
        "{misses} misses for {steps} steps with every 20th slow:\n{t}"
    );
    let step_max = u(&control["step_ns"]["summary"]["max"]);
    assert!(
        step_max >= 120_000_000,
        "the slow steps were measured: {step_max} ns"
    );
    assert!(
        u(&control["skipped_ticks"]) >= misses,
        "each slow step skips ticks"
    );
    let named = t
        .lines()
        .find(|l| l.starts_with("deadline misses:"))
        .unwrap_or_else(|| panic!("a deadline-miss line:\n{t}"));
    assert!(named.contains("`control`"), "{named}");
    let expected = format!("`control` {misses}");
    assert!(
        named
            .trim_start_matches("deadline misses: ")
            .split(", ")
            .any(|n| n == expected),
        "{named}"
    );
    // The timeline marks the misses where they happened: in at least as many intervals as
    // slow steps fell in the window.
    let marked = control["timeline"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| u(&p["misses"]) > 0)
        .count() as u64;
    assert!(
        marked + 1 >= steps / 20,
        "{marked} intervals with misses in the controller's timeline"
    );

    // The rest of the report: every node, every edge, the camera-to-command path, baselines.
    let names: Vec<&str> = r["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["cloud", "control", "down", "policy", "rig", "robot"],
        "every node of the graph"
    );
    let edges = r["edges"].as_array().unwrap();
    assert_eq!(edges.len(), 10, "every edge of the graph: {edges:?}");
    for e in edges {
        assert!(
            u(&e["latency_ns"]["summary"]["count"]) > 0,
            "edge {} -> {} measured",
            e["from"],
            e["to"]
        );
    }
    let camera_path = r["paths"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["source"] == "rig" && p["sink"] == "control/command")
        .unwrap_or_else(|| panic!("a path from the camera to the command: {}", r["paths"]));
    assert_eq!(
        camera_path["nodes"],
        serde_json::json!(["rig", "down", "cloud", "policy", "control"])
    );
    // Every camera-to-command latency includes the resampler's 40 ms delay.
    let s = &camera_path["latency_ns"]["summary"];
    assert!(u(&s["count"]) > 0);
    assert!(u(&s["min"]) >= 40_000_000, "{s}");
    let rgbd = r["streams"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "rig/rgbd")
        .unwrap();
    assert_eq!(
        u(&rgbd["payload_bytes"]),
        (std::mem::size_of::<RgbdHeader>() + 640 * 360 * 5) as u64
    );
    let baselines = r["baselines"].as_array().unwrap();
    assert!(
        baselines
            .iter()
            .any(|b| b["payload_bytes"] == rgbd["payload_bytes"]),
        "a baseline at the RGB-D frame's size"
    );
    for b in baselines {
        assert_eq!(u(&b["raw_iceoryx2_ns"]["summary"]["count"]), 30);
        assert_eq!(u(&b["unix_socket_ns"]["summary"]["count"]), 30);
    }
    let svg = std::fs::read_to_string(dir.join("report.svg")).unwrap();
    assert!(svg.starts_with("<svg") || svg.starts_with("<?xml"));
    // A run compared with itself: every row matched, every ratio 1.
    let json = dir.join("report.json");
    let j = json.to_str().unwrap();
    let o = dexflow_cmd(&p, &["bench", "--compare", j, j], LONG);
    let c = text(&o);
    assert!(o.status.success(), "{c}");
    assert!(c.contains("1.00x") && !c.contains("only in"), "{c}");
    assert!(
        c.contains("rig -> down -> cloud -> policy -> control"),
        "{c}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn commands(samples: &[Sample]) -> Vec<RobotCommand> {
    samples
        .iter()
        .filter_map(|s| match s {
            Sample::RobotCommand(c) => Some(**c),
            _ => None,
        })
        .collect()
}

/// Sequence numbers of a recorded stream that are missing between its first and last sample.
fn seq_gaps(samples: &[Sample]) -> u64 {
    samples
        .windows(2)
        .map(|w| {
            let (a, b) = (w[0].header().seq, w[1].header().seq);
            b.saturating_sub(a + 1)
        })
        .sum()
}

/// Whether the controller's next command is a TRACK (read with `dexflow echo`).
fn tracking(prefix: &str) -> Option<()> {
    let o = dexflow_cmd(
        prefix,
        &[
            "echo",
            "--graph",
            "dexcap-rollout",
            "control/command",
            "-n",
            "1",
        ],
        Duration::from_secs(30),
    );
    text(&o)
        .contains(&format!("mode: {},", command_mode::TRACK))
        .then_some(())
}

#[test]
fn a_killed_robot_is_restarted_while_the_controller_holds_and_the_recorder_keeps_the_rest() {
    let _serial = serial();
    let p = prefix("killrobot");
    let dir = out_dir("killrobot");
    let file = dir.join("run.mcap");
    // The rollout graph with the robot restarted after 1 s, so that it is surely away for longer
    // than the controller's 150 ms state deadline.
    let rollout = std::fs::read_to_string(workspace().join(GRAPH)).unwrap();
    let robot = "    operator: robot.sim_bimanual\n";
    assert!(rollout.contains(robot));
    let graph = graph_file(
        "kill-rollout",
        &rollout.replace(
            robot,
            &format!("{robot}    restart: {{ backoff_ms: 1000 }}\n"),
        ),
    );
    let run = Running::start(
        &p,
        graph.to_str().unwrap(),
        &["--record", file.to_str().unwrap()],
    );
    let rows = wait_for(LONG, "all nodes running", || {
        ps(&p, "dexcap-rollout").filter(|r| r.len() == 7 && r.iter().all(|n| n.2 == "running"))
    });
    wait_for(LONG, "the controller tracking its first plan", || {
        tracking(&p)
    });
    let robot = rows.iter().find(|r| r.0 == "robot").unwrap().1;
    // SAFETY: killing the robot process the supervisor started.
    unsafe { libc::kill(robot as libc::pid_t, libc::SIGKILL) };
    wait_for(LONG, "the robot restarted", || {
        ps(&p, "dexcap-rollout").filter(|r| {
            r.iter()
                .any(|n| n.0 == "robot" && n.3 == 1 && n.2 == "running")
        })
    });
    wait_for(LONG, "the controller tracking again", || tracking(&p));
    let out = run.interrupt(LONG);
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(t.contains("was killed by signal 9"), "{t}");
    no_leftovers(&p);

    let r = read_recording(&file);
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(r.error, None, "the recording reads to its end");
    // The kill is the longest pause of the robot's 100 Hz state.
    let states: Vec<u64> = r.samples["robot/state"]
        .iter()
        .map(|s| s.header().capture_ns)
        .collect();
    let (gap_at, _) = states
        .windows(2)
        .enumerate()
        .max_by_key(|(_, w)| w[1] - w[0])
        .unwrap();
    let (last_before, first_after) = (states[gap_at], states[gap_at + 1]);
    assert!(
        first_after - last_before > 1_000_000_000,
        "the robot was away for its restart backoff"
    );
    // The restarted robot numbers its states from 0 again.
    assert!(r.samples["robot/state"][gap_at + 1].header().seq < 5);

    let cmds = commands(&r.samples["control/command"]);
    // Commands stamped once the state was older than its 150 ms deadline (plus one tick for
    // the step that notices) and before the robot came back: all HOLD.
    let stale_from = last_before + 150_000_000 + CONTROL_PERIOD_NS;
    let during: Vec<&RobotCommand> = cmds
        .iter()
        .filter(|c| c.header.capture_ns > stale_from && c.header.capture_ns < first_after)
        .collect();
    assert!(
        !during.is_empty(),
        "the controller kept commanding while the robot was away"
    );
    for c in &during {
        assert_eq!(
            c.mode,
            command_mode::HOLD,
            "a non-HOLD command with a stale state"
        );
    }
    assert!(
        cmds.iter()
            .any(|c| c.header.capture_ns < last_before && c.mode == command_mode::TRACK),
        "tracking before the kill"
    );
    assert!(
        cmds.iter()
            .any(|c| c.header.capture_ns > first_after && c.mode == command_mode::TRACK),
        "tracking again after the restart"
    );
    // Every other stream was recorded without a gap while the robot was down.
    for (stream, samples) in &r.samples {
        if stream.starts_with("robot/") {
            continue;
        }
        assert_eq!(
            seq_gaps(samples),
            0,
            "`{stream}` has a gap in the recording"
        );
    }
    assert_eq!(r.metadata["dexflow.drops"]["total"], "0", "{t}");
}

#[test]
fn under_cpu_stress_every_control_tick_is_delivered_or_counted() {
    let _serial = serial();
    let p = prefix("stress");
    let dir = out_dir("stress");
    // The rollout graph recording only the controller's and the robot's streams: the recorder
    // is the witness of what was delivered, and 60 Hz RGB-D under stress is not what this test is
    // about.
    let text = std::fs::read_to_string(workspace().join(GRAPH)).unwrap();
    let head = &text[..text.find("\nrecord:").expect("a record section")];
    let graph = graph_file(
        "stress-rollout",
        &format!("{head}\nrecord:\n  streams: [control/*, robot/*]\n"),
    );
    let (r, t) = bench(
        &graph,
        &p,
        &dir,
        &[
            "--for",
            "8s",
            "--warmup",
            "2s",
            "--stress",
            "cpu",
            "--keep-recording",
            "--baseline-samples",
            "0",
        ],
        None,
    );
    no_leftovers(&p);
    assert_eq!(r["settings"]["stress"], "cpu");
    let control = node(&r, "control");
    let recording = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .unwrap_or_else(|| panic!("the kept recording in {}:\n{t}", dir.display()));
    let rec = read_recording(&recording);
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(rec.error, None);
    let samples = &rec.samples["control/command"];
    let cmds = commands(samples);
    assert!(cmds.len() > 100, "{} commands", cmds.len());
    // Every command the controller published reached the recorder: no sequence gap, nothing
    // dropped.
    assert_eq!(seq_gaps(samples), 0, "commands lost under stress");
    assert_eq!(rec.metadata["dexflow.drops"]["total"], "0");
    // Commands are stamped with their tick: on the 50 ms grid, and a tick missing from the grid
    // is one the controller counted as skipped.
    let mut missing = 0u64;
    for w in cmds.windows(2) {
        let d = w[1].header.capture_ns - w[0].header.capture_ns;
        let ticks = (d + CONTROL_PERIOD_NS / 2) / CONTROL_PERIOD_NS;
        assert!(
            d.abs_diff(ticks * CONTROL_PERIOD_NS) < 1_000,
            "a command off the 50 ms tick grid ({d} ns after the previous)"
        );
        missing += ticks - 1;
    }
    let counted = u(&control["run_skipped_ticks"]);
    assert!(
        missing <= counted,
        "{missing} ticks missing from the commands, {counted} counted as skipped"
    );
    eprintln!(
        "under CPU stress: {} commands, {missing} ticks skipped (the controller counted {counted}), {} deadline misses in the window",
        cmds.len(),
        u(&control["misses"])
    );
}
