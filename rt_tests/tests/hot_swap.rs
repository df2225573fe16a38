//! Hot swap with real processes (`dexflow swap`, `dexflow run --watch`): every check counts
//! sequence numbers, tick-grid points and events in the recording; none asserts a duration.

use std::path::{Path, PathBuf};
use std::time::Duration;

use dexflow_rt_tests::*;

const LONG: Duration = Duration::from_secs(90);

/// One test at a time: each swaps processes on the two cores while a graph runs.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn out_dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dexflow-swap-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A 100 Hz pose source, a relay (queued input, forwards every pose with its stamps) and a
/// sink, recorded to `file`. `relay` is the relay node's YAML (operator or exe and config).
fn pipeline(name: &str, relay: &str, file: &Path) -> PathBuf {
    graph_file(
        name,
        &format!(
            r#"graph: {name}
nodes:
  source: {{ operator: diag.pose_source, rate_hz: 100 }}
  relay:
    {relay}
    inputs: {{ pose: source/pose }}
  sink: {{ operator: diag.pose_sink, inputs: {{ pose: relay/pose }} }}
record:
  path: {}
"#,
            file.display()
        ),
    )
}

fn pid_of(p: &str, graph: &str, node: &str) -> u32 {
    wait_for(LONG, &format!("`{node}` running"), || {
        ps(p, graph)?
            .into_iter()
            .find(|r| r.0 == node && r.2 == "running" && r.1 != 0)
            .map(|r| r.1)
    })
}

fn all_running(p: &str, graph: &str, n: usize) {
    wait_for(LONG, "every node running", || {
        ps(p, graph).filter(|r| r.len() == n && r.iter().all(|x| x.2 == "running"))
    });
}

fn swap(p: &str, graph: &str, args: &[&str]) -> std::process::Output {
    let mut a = vec!["swap", "--graph", graph];
    a.extend_from_slice(args);
    dexflow_cmd(p, &a, LONG)
}

fn seqs(r: &Recording, stream: &str) -> Vec<u64> {
    r.samples
        .get(stream)
        .unwrap_or_else(|| panic!("no stream {stream} in the recording"))
        .iter()
        .map(|s| s.header().seq)
        .collect()
}

fn captures(r: &Recording, stream: &str) -> Vec<u64> {
    r.samples[stream]
        .iter()
        .map(|s| s.header().capture_ns)
        .collect()
}

/// Sequence numbers `0..n` exactly: none lost, none repeated, in order.
fn assert_contiguous(stream: &str, s: &[u64]) {
    assert!(!s.is_empty(), "{stream}: no samples");
    let bad: Vec<(usize, u64)> = s
        .iter()
        .enumerate()
        .filter(|(i, v)| **v != *i as u64)
        .map(|(i, v)| (i, *v))
        .take(5)
        .collect();
    assert!(
        bad.is_empty(),
        "{stream}: sequence numbers are not 0..{}: first misplaced (index, seq) {bad:?}",
        s.len()
    );
}

fn events_of<'a>(r: &'a Recording, kind: &str) -> Vec<&'a serde_json::Value> {
    r.events.iter().filter(|e| e["kind"] == kind).collect()
}

/// Stops the graph and reads its recording: the run ended cleanly, the recorder dropped
/// nothing, and the file reads to its end. Returns the recording and the run's output.
fn stop_and_read(run: Running, file: &Path) -> (Recording, String) {
    let out = run.interrupt(LONG);
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("recorder: no sample was dropped"), "{log}");
    let r = read_recording(file);
    assert_eq!(r.error, None);
    (r, log)
}

/// The relay forwarded each source sample exactly once, in order (the last ones may still
/// have been on their way at the stop).
fn assert_relayed_one_for_one(r: &Recording) {
    let (src, rel) = (captures(r, "source/pose"), captures(r, "relay/pose"));
    assert_eq!(
        rel[..],
        src[..rel.len()],
        "relay/pose carries the source's samples one for one"
    );
    assert!(src.len() - rel.len() <= 3);
}

/// Nothing of the test's iceoryx2 domain is left, and its files go.
fn assert_clean(p: &str, dir: &Path) {
    assert_eq!(leftovers(p), Vec::<String>::new());
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn swapped_nodes_continue_with_no_lost_or_duplicated_sample_and_no_missing_tick() {
    let _guard = serial();
    let p = prefix("swapseq");
    let dir = out_dir("seq");
    let file = dir.join("seq.mcap");
    let g = pipeline(
        "swap-seq",
        "operator: diag.pose_relay\n    config: { offset_m: [0.0, 0.0, 0.1] }",
        &file,
    );
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    all_running(&p, "swap-seq", 4);
    // Three swaps of each node, alternating: the periodic source (its state: poses sent) and
    // the input-triggered relay (a queued input: nothing may be processed twice or skipped).
    let mut pids = Vec::new();
    for round in 0..3 {
        for node in ["source", "relay"] {
            let before = pid_of(&p, "swap-seq", node);
            let out = swap(&p, "swap-seq", &[node]);
            assert!(
                out.status.success(),
                "swap {round} of {node}: {}",
                text(&out)
            );
            let after = pid_of(&p, "swap-seq", node);
            assert_ne!(before, after, "{node}: the pid changes with a swap");
            assert!(
                text(&out).contains(&format!("pid {before} -> {after}")),
                "{}",
                text(&out)
            );
            pids.push((node, before, after));
        }
    }
    // The graph runs on after the last swap.
    std::thread::sleep(Duration::from_millis(500));
    let (r, _) = stop_and_read(run, &file);
    let source = seqs(&r, "source/pose");
    let relay = seqs(&r, "relay/pose");
    assert_contiguous("source/pose", &source);
    assert_contiguous("relay/pose", &relay);
    // At every swap of the source, the old process's last tick and the new one's first are
    // neighbours on the 100 Hz grid: downstream never waits more than one period for a sample.
    // (Elsewhere a loaded machine may skip a tick; the node counts those itself.)
    let src_caps = captures(&r, "source/pose");
    let committed = events_of(&r, "swap_committed");
    let mut checked = 0;
    for e in committed.iter().filter(|e| e["node"] == "source") {
        let first = e["detail"]["timings"]["next_tick_ns"].as_u64().unwrap();
        assert!(first > 0, "the swap's first tick is known: {e}");
        let i = src_caps
            .iter()
            .position(|c| *c == first)
            .unwrap_or_else(|| {
                panic!("source/pose has no sample at the new process's first tick {first}: {e}")
            });
        assert!(i > 0);
        assert_eq!(
            first - src_caps[i - 1],
            10_000_000,
            "source/pose: the old process's last sample is one period before the new one's first: {e}"
        );
        checked += 1;
    }
    assert_eq!(checked, 3);
    assert_relayed_one_for_one(&r);
    // The swaps are in the recording, with the pids ps showed.
    assert_eq!(committed.len(), 6, "{:#?}", r.events);
    for (e, (node, before, after)) in committed.iter().zip(&pids) {
        assert_eq!(e["node"], *node);
        assert_eq!(e["detail"]["old_pid"], *before);
        assert_eq!(e["detail"]["new_pid"], *after);
    }
    assert_clean(&p, &dir);
}

#[test]
fn a_mismatched_replacement_is_refused_naming_both_sides_and_the_old_node_keeps_running() {
    let _guard = serial();
    let p = prefix("swapbad");
    let dir = out_dir("bad");
    let file = dir.join("bad.mcap");
    let g = pipeline("swap-bad", "operator: diag.pose_relay", &file);
    let blob = dir.join("blob.yaml");
    std::fs::write(&blob, "bytes: 64\n").unwrap();
    let bad_yaml = dir.join("broken.yaml");
    std::fs::write(&bad_yaml, "offset_m: [0.0, 0.0\n").unwrap();
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    all_running(&p, "swap-bad", 4);
    let relay = pid_of(&p, "swap-bad", "relay");

    // Another operator: its output is a blob, not a pose, and it has no `pose` input.
    let out = swap(
        &p,
        "swap-bad",
        &[
            "relay",
            "--operator",
            "diag.blob_source",
            "--config",
            blob.to_str().unwrap(),
        ],
    );
    let t = text(&out);
    assert_eq!(out.status.code(), Some(1), "{t}");
    assert!(t.contains("`relay` not swapped"), "{t}");
    assert!(
        t.contains("the replacement `diag.blob_source` does not fit the running `diag.pose_relay`"),
        "{t}"
    );
    assert!(t.contains("output `pose` (dexflow.Pose.v1)"), "{t}");
    assert!(t.contains("input `pose` (dexflow.Pose.v1)"), "{t}");
    // A config that is not YAML: refused before anything is sent, with its position.
    let out = swap(
        &p,
        "swap-bad",
        &["relay", "--config", bad_yaml.to_str().unwrap()],
    );
    let t = text(&out);
    assert_eq!(out.status.code(), Some(1), "{t}");
    assert!(t.contains("broken.yaml:"), "{t}");
    // A config the operator refuses: named by its field.
    let nan = dir.join("nan.yaml");
    std::fs::write(&nan, "offset_m: [0.0, 0.0]\n").unwrap();
    let out = swap(
        &p,
        "swap-bad",
        &["relay", "--config", nan.to_str().unwrap()],
    );
    let t = text(&out);
    assert_eq!(out.status.code(), Some(1), "{t}");
    assert!(t.contains("config is refused at `offset_m`"), "{t}");
    // A node that does not exist, and the recorder.
    let out = swap(&p, "swap-bad", &["nosuch"]);
    assert!(
        text(&out).contains("has no node `nosuch`"),
        "{}",
        text(&out)
    );
    let out = swap(&p, "swap-bad", &["recorder"]);
    assert!(text(&out).contains("cannot be swapped"), "{}", text(&out));

    assert_eq!(
        pid_of(&p, "swap-bad", "relay"),
        relay,
        "the old relay runs on"
    );
    std::thread::sleep(Duration::from_millis(300));
    let (r, _) = stop_and_read(run, &file);
    assert_contiguous("source/pose", &seqs(&r, "source/pose"));
    assert_contiguous("relay/pose", &seqs(&r, "relay/pose"));
    assert!(events_of(&r, "swap_committed").is_empty());
    // Every refusal the supervisor saw is an event (the broken YAML never reached it).
    assert_eq!(events_of(&r, "swap_refused").len(), 4, "{:#?}", r.events);
    assert_clean(&p, &dir);
}

#[test]
fn a_state_version_change_is_refused_unless_cold() {
    let _guard = serial();
    let v1 = binary("dexflow-example-operator", "dexflow-example-scale-pose");
    let v2 = binary("dexflow-example-operator", "dexflow-example-scale-pose-v2");
    let p = prefix("swapver");
    let dir = out_dir("ver");
    let file = dir.join("ver.mcap");
    let g = pipeline(
        "swap-ver",
        &format!("exe: {}\n    config: {{ scale: 2.0 }}", v1.display()),
        &file,
    );
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    all_running(&p, "swap-ver", 4);
    let old = pid_of(&p, "swap-ver", "relay");
    let out = swap(&p, "swap-ver", &["relay", "--exe", v2.to_str().unwrap()]);
    let t = text(&out);
    assert_eq!(out.status.code(), Some(1), "{t}");
    assert!(
        t.contains("has STATE_VERSION 1, the replacement")
            && t.contains("has 2")
            && t.contains("--cold"),
        "{t}"
    );
    assert_eq!(pid_of(&p, "swap-ver", "relay"), old);
    // Cold: the state stays behind, the sequence numbers do not (they are the host's).
    let out = swap(
        &p,
        "swap-ver",
        &["relay", "--exe", v2.to_str().unwrap(), "--cold"],
    );
    assert!(out.status.success(), "{}", text(&out));
    let new = pid_of(&p, "swap-ver", "relay");
    assert_ne!(new, old);
    // And back to version 1 with the same cold start; then a warm swap to itself.
    let out = swap(
        &p,
        "swap-ver",
        &["relay", "--exe", v1.to_str().unwrap(), "--cold"],
    );
    assert!(out.status.success(), "{}", text(&out));
    let out = swap(&p, "swap-ver", &["relay"]);
    assert!(out.status.success(), "{}", text(&out));
    std::thread::sleep(Duration::from_millis(300));
    let (r, _) = stop_and_read(run, &file);
    assert_contiguous("relay/pose", &seqs(&r, "relay/pose"));
    let committed = events_of(&r, "swap_committed");
    assert_eq!(committed.len(), 3, "{:#?}", r.events);
    assert_eq!(committed[0]["detail"]["cold"], true);
    assert_eq!(
        committed[0]["detail"]["new_operator"],
        v2.display().to_string()
    );
    assert_eq!(committed[2]["detail"]["cold"], false);
    assert_eq!(events_of(&r, "swap_refused").len(), 1);
    assert_clean(&p, &dir);
}

#[test]
fn a_replacement_that_fails_or_is_late_is_rolled_back_and_the_old_node_never_stopped() {
    let _guard = serial();
    let p = prefix("swaproll");
    let dir = out_dir("roll");
    let file = dir.join("roll.mcap");
    let g = pipeline("swap-roll", "operator: diag.pose_relay", &file);
    let slow = dir.join("slow.yaml");
    std::fs::write(&slow, "start_delay_ms: 5000\n").unwrap();
    let failing = dir.join("failing.yaml");
    std::fs::write(&failing, "fail_start: the camera is unplugged\n").unwrap();
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    all_running(&p, "swap-roll", 4);
    let relay = pid_of(&p, "swap-roll", "relay");
    // Late: not ready within the 1 s deadline.
    let out = swap(
        &p,
        "swap-roll",
        &[
            "relay",
            "--operator",
            "diag.fault",
            "--config",
            slow.to_str().unwrap(),
            "--deadline",
            "1s",
        ],
    );
    let t = text(&out);
    assert_eq!(out.status.code(), Some(1), "{t}");
    assert!(t.contains("rolled back"), "{t}");
    assert!(t.contains("was not ready within its deadline"), "{t}");
    assert!(
        t.contains(&format!("the old node (pid {relay}) kept running")),
        "{t}"
    );
    // Failing: its start error is in the answer.
    let out = swap(
        &p,
        "swap-roll",
        &[
            "relay",
            "--operator",
            "diag.fault",
            "--config",
            failing.to_str().unwrap(),
        ],
    );
    let t = text(&out);
    assert_eq!(out.status.code(), Some(1), "{t}");
    assert!(t.contains("before it was ready"), "{t}");
    assert!(t.contains("the camera is unplugged"), "{t}");
    assert_eq!(pid_of(&p, "swap-roll", "relay"), relay);
    // The standbys are gone: only the graph's own processes remain.
    wait_for(LONG, "only the graph's nodes left", || {
        (node_records(&p) == 5).then_some(())
    });
    std::thread::sleep(Duration::from_millis(300));
    let (r, _) = stop_and_read(run, &file);
    assert_contiguous("source/pose", &seqs(&r, "source/pose"));
    assert_contiguous("relay/pose", &seqs(&r, "relay/pose"));
    // The relay never stopped: it forwarded every source sample.
    assert_relayed_one_for_one(&r);
    let rolled = events_of(&r, "swap_rolled_back");
    assert_eq!(rolled.len(), 2, "{:#?}", r.events);
    assert_eq!(rolled[0]["detail"]["old_pid"], relay);
    assert_clean(&p, &dir);
}

#[test]
fn run_watch_swaps_a_node_when_its_config_file_or_executable_changes() {
    let _guard = serial();
    let p = prefix("swapwatch");
    let dir = out_dir("watch");
    let file = dir.join("watch.mcap");
    // The relay is an external executable (a copy, so the test can replace it) with its config
    // in a file of its own.
    let exe = dir.join("scale-pose");
    std::fs::copy(
        binary("dexflow-example-operator", "dexflow-example-scale-pose"),
        &exe,
    )
    .unwrap();
    let cfg = dir.join("relay.yaml");
    std::fs::write(&cfg, "scale: 2.0\n").unwrap();
    let g = pipeline(
        "swap-watch",
        &format!("exe: {}\n    config_file: {}", exe.display(), cfg.display()),
        &file,
    );
    let run = Running::start(&p, g.to_str().unwrap(), &["--watch"]);
    all_running(&p, "swap-watch", 4);
    let mut pid = pid_of(&p, "swap-watch", "relay");
    let next_pid = |what: &str, pid: u32| -> u32 {
        wait_for(LONG, what, || {
            ps(&p, "swap-watch")?
                .into_iter()
                .find(|r| r.0 == "relay" && r.2 == "running" && r.1 != 0 && r.1 != pid)
                .map(|r| r.1)
        })
    };
    // (a) An editor's save: a new file renamed over the old one.
    std::fs::write(dir.join("relay.yaml.tmp"), "scale: 3.0\n").unwrap();
    std::fs::rename(dir.join("relay.yaml.tmp"), &cfg).unwrap();
    pid = next_pid("swapped after a rename over the config", pid);
    // (b) Rewritten in place.
    std::fs::write(&cfg, "scale: 4.0\norigin_m: [0.0, 0.0, 0.1]\n").unwrap();
    pid = next_pid("swapped after an in-place rewrite", pid);
    // (c) The same bytes again, then a broken file: neither swaps.
    std::fs::write(&cfg, "scale: 4.0\norigin_m: [0.0, 0.0, 0.1]\n").unwrap();
    std::fs::write(&cfg, "scale: [4.0\n").unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(
        pid_of(&p, "swap-watch", "relay"),
        pid,
        "no swap for a broken config"
    );
    // (d) A config the operator refuses: checked and refused like `dexflow swap`.
    std::fs::write(&cfg, "scale: -1.0\n").unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(pid_of(&p, "swap-watch", "relay"), pid);
    // (e) A good config again, then a rebuilt executable renamed over the old one.
    std::fs::write(&cfg, "scale: 5.0\n").unwrap();
    pid = next_pid("swapped after the config is fixed", pid);
    let tmp = dir.join("scale-pose.new");
    std::fs::copy(&exe, &tmp).unwrap();
    std::fs::rename(&tmp, &exe).unwrap();
    next_pid("swapped after the executable is replaced", pid);
    std::thread::sleep(Duration::from_millis(300));
    let (r, log) = stop_and_read(run, &file);
    assert!(
        log.contains("relay.yaml:2:1: invalid YAML"),
        "the broken config's position: {log}"
    );
    assert!(log.contains("not swapped"), "{log}");
    assert_contiguous("relay/pose", &seqs(&r, "relay/pose"));
    let committed = events_of(&r, "swap_committed");
    assert_eq!(committed.len(), 4, "{:#?}", r.events);
    let scales: Vec<f64> = committed
        .iter()
        .map(|e| e["detail"]["new_config"]["scale"].as_f64().unwrap())
        .collect();
    assert_eq!(scales, [3.0, 4.0, 5.0, 5.0]);
    assert!(committed.iter().all(|e| e["detail"]["origin"] == "watch"));
    assert_eq!(events_of(&r, "swap_refused").len(), 1, "{:#?}", r.events);
    assert_clean(&p, &dir);
}
