//! The robot-side graphs, `graphs/dexcap_rollout.yaml` and `graphs/dexcap_correction.yaml`, run
//! closed loop as real processes on the simulated sensors and robot, recorded, and checked from
//! the recording by counting (never by wall-clock thresholds):
//!
//! - the policy answers the controller's requests: every chunk carries back the stamps of the
//!   request it answers, one query is in flight at a time, and every chunk lies inside the
//!   model's action range;
//! - the requery rule holds in the loop: after a chunk arrives, the next request comes within
//!   h + 1 control ticks (counted as commands);
//! - the controller holds until its first plan and tracks after; every command is within the
//!   joint limits, and successive tracked commands within the velocity limits;
//! - the simulated robot follows: it moves, within its limits;
//! - the correction graph's pedal switches to teleoperation and back; teleoperation chunks follow
//!   the human's retargeted hands exactly; residual chunks answer policy chunks, and every
//!   corrected chunk is marked.

// Sides and joints index several parallel arrays at once.
#![allow(clippy::needless_range_loop)]

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use dexflow_rt_tests::*;
use dexflow_runtime::record::codec::Sample;
use dexflow_schemas::*;

const LONG: Duration = Duration::from_secs(240);
const H: usize = 10;

fn out(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dexflow-robot-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d.join("run.mcap")
}

/// One test at a time: each runs a whole robot-side graph (the policy, the 20 Hz controller, the
/// 100 Hz robot, a recorder) on the machine's two cores, and the checks include the loop's timing
/// rules (one query in flight, re-asked after `request_timeout_ms`).
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs `graph` for `secs` seconds, recording; returns the recording and the run's output.
fn run(test: &str, graph: &str, secs: u32) -> (Recording, String) {
    let p = prefix(test);
    let file = out(test);
    let o = dexflow_cmd(
        &p,
        &[
            "run",
            graph,
            "--for",
            &format!("{secs}s"),
            "--record",
            file.to_str().unwrap(),
            "--summary",
        ],
        LONG,
    );
    let text = text(&o);
    assert!(o.status.success(), "{graph}: {text}");
    assert!(
        leftovers(&p).is_empty(),
        "{graph}: shared memory left behind"
    );
    let r = read_recording(&file);
    assert_eq!(
        r.error, None,
        "{graph}: the recording did not read to its end"
    );
    // The recording is in memory now; the file (60 MB of RGB-D) goes.
    if let Some(dir) = file.parent() {
        let _ = std::fs::remove_dir_all(dir);
    }
    (r, text)
}

fn chunks(r: &Recording, stream: &str) -> Vec<ActionChunk> {
    r.samples
        .get(stream)
        .map(|v| {
            v.iter()
                .filter_map(|s| match s {
                    Sample::ActionChunk(c) => Some(**c),
                    _ => None,
                })
                .collect()
        })
        .unwrap_or_default()
}

fn states(r: &Recording, stream: &str) -> Vec<RobotState> {
    r.samples[stream]
        .iter()
        .filter_map(|s| match s {
            Sample::RobotState(c) => Some(**c),
            _ => None,
        })
        .collect()
}

fn commands(r: &Recording, stream: &str) -> Vec<RobotCommand> {
    r.samples[stream]
        .iter()
        .filter_map(|s| match s {
            Sample::RobotCommand(c) => Some(**c),
            _ => None,
        })
        .collect()
}

/// The shipped model's action range.
fn action_range() -> (Vec<f32>, Vec<f32>) {
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(workspace().join("operators/policy/models/small/policy.json"))
            .unwrap(),
    )
    .unwrap();
    let v = |k: &str| -> Vec<f32> {
        meta["normalization"]["action"][k]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    (v("min"), v("max"))
}

/// Joint limits (lower, upper, velocity) of one side, arm then hand, from the robot models.
fn side_limits(side: usize) -> dexflow_control::motion::Limits {
    use dexflow_kinematics::robots::HandSide;
    let hand = if side == 0 {
        HandSide::Left
    } else {
        HandSide::Right
    };
    dexflow_control::motion::Limits::side(hand)
}

fn side_joints(arm: &[f64; 7], hand: &[f64; 16]) -> Vec<f64> {
    arm.iter().chain(hand).copied().collect()
}

/// The checks shared by both graphs on the controller's and the robot's streams; returns the
/// number of requests and chunks.
fn check_loop(r: &Recording, actions: &str, corrected: bool) -> (usize, usize) {
    let requests = states(r, "control/request");
    let policy = chunks(r, "policy/actions");
    let taken = chunks(r, actions);
    let cmds = commands(r, "control/command");
    let robot = states(r, "robot/state");
    assert!(
        policy.len() >= 3,
        "{} policy chunks for {} requests",
        policy.len(),
        requests.len()
    );

    // Every policy chunk answers a request: it carries back the request's stamp as its newest
    // observation, and its older observation steps are older.
    let (lo, hi) = action_range();
    for (i, c) in policy.iter().enumerate() {
        assert_eq!((c.horizon, c.execute), (18, 10), "chunk {i}");
        let obs = c.observation_ns;
        assert!(
            obs[0] <= obs[1] && obs[1] <= obs[2] && obs[3] == 0,
            "chunk {i}: {obs:?}"
        );
        assert_eq!(c.header.capture_ns, obs[2], "chunk {i}");
        assert!(c.header.origin_ns <= obs[0], "chunk {i}");
        assert!(
            requests.iter().any(|q| q.header.capture_ns == obs[2]),
            "chunk {i} (observations {obs:?}) answers no request"
        );
        for row in &c.actions[..18] {
            for (d, v) in row.iter().enumerate() {
                let slack = 1e-4 * (hi[d] - lo[d]);
                assert!(
                    *v >= lo[d] - slack && *v <= hi[d] + slack,
                    "chunk {i}: action {d} = {v} outside [{}, {}]",
                    lo[d],
                    hi[d]
                );
            }
        }
    }
    // One query in flight at a time: between two requests, the first was answered.
    for w in requests.windows(2) {
        let answered = policy
            .iter()
            .find(|c| c.header.capture_ns == w[0].header.capture_ns);
        let Some(answer) = answered else {
            panic!(
                "request at {} was followed by another before any answer",
                w[0].header.capture_ns
            );
        };
        assert!(answer.header.publish_ns <= w[1].header.publish_ns);
    }

    // The requery rule: after a chunk the controller takes, the next request comes within h + 1
    // ticks (one tick to take the chunk, then at most h).
    let mut worst = 0;
    for c in &taken {
        let next = requests
            .iter()
            .find(|q| q.header.publish_ns > c.header.publish_ns);
        let Some(next) = next else { continue };
        let ticks = cmds
            .iter()
            .filter(|m| {
                m.header.publish_ns > c.header.publish_ns
                    && m.header.publish_ns <= next.header.publish_ns
            })
            .count();
        worst = worst.max(ticks);
        if !corrected {
            assert!(
                ticks <= H + 1,
                "a request {ticks} ticks after the chunk taken at {}",
                c.header.publish_ns
            );
        }
    }
    assert!(worst >= 1);

    // Hold until the first plan, track after it; limits.
    let first_plan = taken[0].header.publish_ns;
    let tracked = cmds
        .iter()
        .filter(|c| c.mode == command_mode::TRACK)
        .count();
    assert!(
        tracked * 2 > cmds.len(),
        "{tracked} of {} commands tracked",
        cmds.len()
    );
    for c in cmds.iter().filter(|c| c.header.publish_ns < first_plan) {
        assert_eq!(c.mode, command_mode::HOLD, "a TRACK before any plan");
    }
    let limits = [side_limits(0), side_limits(1)];
    for (k, w) in cmds.windows(2).enumerate() {
        let dt = (w[1].header.capture_ns - w[0].header.capture_ns) as f64 * 1e-9;
        for side in 0..2 {
            let a = side_joints(&w[0].arms[side].joints, &w[0].hands[side]);
            let b = side_joints(&w[1].arms[side].joints, &w[1].hands[side]);
            // A HOLD sent before the first robot state names no joints (`use_joints` 0): the
            // robot holds where it is.
            if w[1].arms[side].use_joints == 0 {
                assert_eq!(
                    w[1].mode,
                    command_mode::HOLD,
                    "command {}: no joints",
                    k + 1
                );
                continue;
            }
            limits[side]
                .check("command", &b, true)
                .unwrap_or_else(|e| panic!("command {}: {e}", k + 1));
            // A HOLD command's joints are not followed (the robot stops by itself); tracking
            // resumes from the measured state. So speeds are those between tracked commands.
            if w[0].mode == command_mode::TRACK && w[1].mode == command_mode::TRACK {
                for j in 0..23 {
                    let v = (b[j] - a[j]).abs() / dt;
                    assert!(
                        v <= limits[side].velocity[j] * 1.001,
                        "command {}: side {side} joint {j} at {v} rad/s",
                        k + 1
                    );
                }
            }
        }
    }

    // The robot moved, within its limits (measurement noise aside).
    let first = &robot[0];
    let last = robot.last().unwrap();
    let moved = (0..2)
        .flat_map(|s| (0..7).map(move |j| (s, j)))
        .map(|(s, j)| (last.arms[s].joints[j] - first.arms[s].joints[j]).abs())
        .fold(0.0, f64::max);
    assert!(moved > 0.01, "the robot moved {moved} rad at most");
    for s in &robot {
        for side in 0..2 {
            let q = side_joints(&s.arms[side].joints, &s.hands[side]);
            let l = &limits[side];
            for j in 0..23 {
                assert!(
                    q[j] >= l.lower[j] - 1e-3 && q[j] <= l.upper[j] + 1e-3,
                    "robot state: side {side} joint {j} = {}",
                    q[j]
                );
            }
        }
    }
    (requests.len(), policy.len())
}

#[test]
fn the_rollout_graph_runs_closed_loop_on_the_simulated_robot() {
    let _one = serial();
    let (r, text) = run("rollout", "graphs/dexcap_rollout.yaml", 12);
    let (requests, answers) = check_loop(&r, "policy/actions", false);
    assert!(
        answers + 1 >= requests,
        "{requests} requests, {answers} chunks\n{text}"
    );
    // The cloud reached the policy: chunks name three distinct observation steps, 50 ms apart or
    // more (the robot publishes at 100 Hz; steps are at the dataset's 20 Hz).
    let policy = chunks(&r, "policy/actions");
    let spaced = policy
        .iter()
        .filter(|c| {
            let o = c.observation_ns;
            o[1] - o[0] >= 45_000_000 && o[2] - o[1] >= 45_000_000
        })
        .count();
    assert!(spaced * 2 >= policy.len(), "{spaced} of {}", policy.len());
}

#[test]
fn the_correction_graph_switches_to_teleoperation_and_back() {
    let _one = serial();
    let (r, text) = run("correction", "graphs/dexcap_correction.yaml", 12);
    check_loop(&r, "correction/actions", true);
    let events: Vec<CorrectionEvent> = r.samples["correction/events"]
        .iter()
        .filter_map(|s| match s {
            Sample::CorrectionEvent(e) => Some(*e),
            _ => None,
        })
        .collect();
    let switches: Vec<&CorrectionEvent> = events
        .iter()
        .filter(|e| e.kind != correction_kind::MARK)
        .collect();
    assert_eq!(
        switches.iter().map(|e| e.kind).collect::<Vec<_>>(),
        [correction_kind::START, correction_kind::END],
        "{text}"
    );
    let (on, off) = (switches[0].header.publish_ns, switches[1].header.publish_ns);
    // The pedal's script: 4 s apart.
    let apart = (switches[1].header.capture_ns - switches[0].header.capture_ns) as f64 * 1e-9;
    assert!((apart - 4.0).abs() < 0.2, "teleoperation lasted {apart} s");

    let out = chunks(&r, "correction/actions");
    let policy = chunks(&r, "policy/actions");
    let human = commands(&r, "retarget/command");
    let human_at: BTreeMap<u64, &RobotCommand> =
        human.iter().map(|c| (c.header.capture_ns, c)).collect();
    let marks: BTreeMap<u64, &str> = events
        .iter()
        .filter(|e| e.kind == correction_kind::MARK)
        .map(|e| (e.header.capture_ns, e.note.as_str()))
        .collect();
    let (mut teleop, mut residual) = (0, 0);
    for c in &out {
        let stamp = c.header.capture_ns;
        if c.header.publish_ns > on && c.header.publish_ns < off {
            // Teleoperation: one goal, the human's retargeted hands exactly.
            assert_eq!((c.horizon, c.execute), (1, 1));
            let h = human_at
                .get(&stamp)
                .unwrap_or_else(|| panic!("a teleoperation chunk at {stamp} has no human sample"));
            for side in 0..2 {
                for j in 0..16 {
                    let got = f64::from(c.actions[0][14 + 16 * side + j]);
                    assert!(
                        (got - h.hands[side][j]).abs() < 1e-5,
                        "side {side} joint {j}: {got} vs the human's {}",
                        h.hands[side][j]
                    );
                }
            }
            assert_eq!(marks.get(&stamp), Some(&"teleop"));
            teleop += 1;
        } else if c.header.publish_ns < on || c.header.publish_ns > off {
            // Residual: the policy's chunk, corrected (same stamps), marked when it moved.
            assert_eq!((c.horizon, c.execute), (18, 10));
            let p = policy
                .iter()
                .find(|p| p.header.capture_ns == stamp)
                .unwrap_or_else(|| panic!("a residual chunk at {stamp} answers no policy chunk"));
            let differs = p.actions[..18] != c.actions[..18];
            if differs {
                assert_eq!(marks.get(&stamp), Some(&"residual"));
                residual += 1;
            }
        }
    }
    assert!(
        teleop >= 40,
        "{teleop} teleoperation chunks in 4 s at 20 Hz"
    );
    assert!(residual >= 1, "no residual correction");
}

/// Copies a directory's files (a model directory) to `to`.
fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// Missing points of the `period_ns` grid among `stamps` inside `[from, to]`.
fn missing_ticks(stamps: &[u64], period_ns: u64, from: u64, to: u64) -> Vec<u64> {
    stamps
        .windows(2)
        .filter(|w| w[1] >= from && w[0] <= to && w[1] - w[0] != period_ns)
        .map(|w| w[0])
        .collect()
}

#[test]
fn the_policy_is_swapped_to_another_model_directory_during_a_rollout() {
    let _one = serial();
    let p = prefix("policyswap");
    let file = out("policyswap");
    let dir = file.parent().unwrap().to_path_buf();
    // A second model directory: the replacement loads and verifies its own files.
    let other = dir.join("small-b");
    copy_dir(&workspace().join("operators/policy/models/small"), &other);
    let to_b = dir.join("b.yaml");
    std::fs::write(&to_b, format!("model: {}\nseed: 1\n", other.display())).unwrap();
    let to_a = dir.join("a.yaml");
    std::fs::write(&to_a, "model: operators/policy/models/small\nseed: 1\n").unwrap();
    let run = Running::start(
        &p,
        "graphs/dexcap_rollout.yaml",
        &["--record", file.to_str().unwrap()],
    );
    wait_for(LONG, "all nodes running", || {
        ps(&p, "dexcap-rollout").filter(|r| r.len() == 7 && r.iter().all(|n| n.2 == "running"))
    });
    std::thread::sleep(Duration::from_secs(3));
    for cfg in [&to_b, &to_a] {
        let o = dexflow_cmd(
            &p,
            &["swap", "policy", "--config", cfg.to_str().unwrap()],
            LONG,
        );
        assert!(o.status.success(), "{}", text(&o));
        std::thread::sleep(Duration::from_secs(3));
    }
    let o = run.interrupt(LONG);
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    assert!(log.contains("recorder: no sample was dropped"), "{log}");
    assert!(leftovers(&p).is_empty(), "shared memory left behind");
    let r = read_recording(&file);

    // The loop held through both swaps: every chunk answers a request, one query at a time,
    // the requery rule, limits (the rollout test's checks).
    check_loop(&r, "policy/actions", false);
    let seq: Vec<u64> = r.samples["policy/actions"]
        .iter()
        .map(|s| s.header().seq)
        .collect();
    assert_eq!(
        seq,
        (0..seq.len() as u64).collect::<Vec<_>>(),
        "policy/actions: sequence numbers continue across the swaps"
    );
    // No request answered twice.
    let answered: Vec<u64> = chunks(&r, "policy/actions")
        .iter()
        .map(|c| c.header.capture_ns)
        .collect();
    let mut unique = answered.clone();
    unique.dedup();
    assert_eq!(answered, unique, "a request was answered twice");
    let committed: Vec<&serde_json::Value> = r
        .events
        .iter()
        .filter(|e| e["kind"] == "swap_committed")
        .collect();
    assert_eq!(committed.len(), 2, "{:#?}", r.events);
    assert_eq!(
        committed[0]["detail"]["new_config"]["model"],
        other.display().to_string()
    );
    assert_eq!(
        committed[1]["detail"]["new_config"]["model"],
        "operators/policy/models/small"
    );
    // The 20 Hz controller missed no tick while the policy was swapped: its commands' stamps
    // are on its 50 ms grid with no point missing from the request to one second after the
    // takeover. And its own count of skipped ticks agrees with the grid over the whole run.
    let stamps: Vec<u64> = commands(&r, "control/command")
        .iter()
        .map(|c| c.header.capture_ns)
        .collect();
    for e in &committed {
        let t = &e["detail"]["timings"];
        let (from, to) = (
            t["request_ns"].as_u64().unwrap(),
            t["committed_ns"].as_u64().unwrap() + 1_000_000_000,
        );
        let missing = missing_ticks(&stamps, 50_000_000, from, to);
        assert!(
            missing.is_empty(),
            "control/command: ticks missing around the swap {e}: after {missing:?}"
        );
        assert!(
            stamps.iter().any(|s| *s > to),
            "the run went on after the swap"
        );
    }
}
