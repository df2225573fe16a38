//! Helpers for tests that run graphs as real processes: find the binaries, run `dexflow` in an
//! iceoryx2 domain of its own, wait with timeouts, and look at /dev/shm afterwards.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use dexflow_runtime::record::codec::{Decoder, Kind, Role, Sample};
use dexflow_runtime::record::replay::McapStream;
use mcap::records::Record;

/// The workspace root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("rt_tests is in the workspace")
        .to_path_buf()
}

/// The directory cargo puts binaries in for this test build (`target/debug`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_path_buf()
}

/// A workspace binary, built first if needed (`cargo test` builds only the tested package's),
/// once per test process: a cargo run checks the whole workspace, and tests call this around
/// commands sent to a running graph, whose timing it must not disturb.
pub fn binary(package: &str, bin: &str) -> PathBuf {
    static BUILT: std::sync::Mutex<Vec<String>> = std::sync::Mutex::new(Vec::new());
    let path = bin_dir().join(bin);
    let mut built = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    if built.iter().any(|b| b == bin) && path.exists() {
        return path;
    }
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    // Always ask cargo: it is a no-op when fresh and rebuilds a stale binary. `--workspace`, not
    // `-p`: features are resolved for the packages selected, and one package alone resolves
    // some dependencies' features differently from the whole workspace, which would build a
    // second copy of them (minutes, cold) instead of finding `tools/test.sh`'s build fresh.
    let status = Command::new(cargo)
        .args(["build", "--quiet", "--workspace", "--bin", bin])
        .current_dir(workspace())
        .status()
        .expect("run cargo build");
    assert!(
        status.success(),
        "cargo build --workspace --bin {bin} (package {package}) failed"
    );
    assert!(path.exists(), "{} missing after the build", path.display());
    built.push(bin.to_owned());
    path
}

/// The `dexflow` binary.
pub fn dexflow() -> PathBuf {
    binary("dexflow", "dexflow")
}

/// A unique iceoryx2 prefix for one test.
pub fn prefix(test: &str) -> String {
    format!("dft{}{}_", std::process::id(), test.replace(['-', ' '], ""))
}

/// `dexflow ARGS` in the test's iceoryx2 domain, waited for at most `timeout`.
pub fn dexflow_cmd(prefix: &str, args: &[&str], timeout: Duration) -> Output {
    let child = Command::new(dexflow())
        .args(args)
        .current_dir(workspace())
        .env("DEXFLOW_IOX_PREFIX", prefix)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start dexflow");
    wait_output(child, timeout)
}

/// Waits for a child's output, killing it after `timeout`.
pub fn wait_output(mut child: Child, timeout: Duration) -> Output {
    let start = Instant::now();
    loop {
        if child.try_wait().expect("try_wait").is_some() {
            return child.wait_with_output().expect("collect output");
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let out = child.wait_with_output().expect("collect output");
            panic!(
                "command did not finish within {timeout:?}\nstdout:\n{}\nstderr:\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A running `dexflow run`, stopped (SIGINT) and reaped when dropped.
#[derive(Debug)]
pub struct Running {
    /// The child.
    pub child: Option<Child>,
    /// Its iceoryx2 prefix.
    pub prefix: String,
}

impl Running {
    /// Starts `dexflow run GRAPH EXTRA...`.
    pub fn start(prefix: &str, graph: &str, extra: &[&str]) -> Self {
        let child = Command::new(dexflow())
            .arg("run")
            .arg(graph)
            .args(extra)
            .current_dir(workspace())
            .env("DEXFLOW_IOX_PREFIX", prefix)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start dexflow run");
        Self {
            child: Some(child),
            prefix: prefix.to_owned(),
        }
    }

    /// Sends SIGINT and collects the output (at most `timeout`).
    pub fn interrupt(mut self, timeout: Duration) -> Output {
        let child = self.child.take().expect("running");
        // SAFETY: signalling our own child.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
        wait_output(child, timeout)
    }

    /// Waits for it to end by itself (at most `timeout`).
    pub fn wait(mut self, timeout: Duration) -> Output {
        wait_output(self.child.take().expect("running"), timeout)
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SAFETY: signalling our own child.
            unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGINT) };
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(5) {
                if let Ok(Some(_)) = c.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Polls `f` every 50 ms until it returns `Some`, at most `timeout`.
pub fn wait_for<T>(timeout: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            start.elapsed() < timeout,
            "timed out after {timeout:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Files in /dev/shm and anywhere under iceoryx2's /tmp/iceoryx2 tree that belong to an iceoryx2
/// prefix (shared-memory segments, service and node records, event sockets).
pub fn leftovers(prefix: &str) -> Vec<String> {
    fn walk(dir: &Path, prefix: &str, depth: usize, found: &mut Vec<String>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let path = e.path();
            if e.file_name().to_string_lossy().starts_with(prefix) {
                found.push(path.display().to_string());
            }
            if depth > 0 && path.is_dir() {
                walk(&path, prefix, depth - 1, found);
            }
        }
    }
    let mut found = Vec::new();
    walk(Path::new("/dev/shm"), prefix, 0, &mut found);
    walk(Path::new("/tmp/iceoryx2"), prefix, 3, &mut found);
    found.sort();
    found
}

/// Node records (directories under /tmp/iceoryx2/nodes) of an iceoryx2 prefix.
pub fn node_records(prefix: &str) -> usize {
    let Ok(rd) = std::fs::read_dir("/tmp/iceoryx2/nodes") else {
        return 0;
    };
    rd.flatten()
        .filter(|e| e.path().is_dir())
        .filter(|e| {
            std::fs::read_dir(e.path())
                .map(|d| {
                    d.flatten()
                        .any(|f| f.file_name().to_string_lossy().starts_with(prefix))
                })
                .unwrap_or(false)
        })
        .count()
}

/// The node record (directory under /tmp/iceoryx2/nodes) of the iceoryx2 node that process `pid`
/// created in a prefix, if it exists.
pub fn node_record_of(prefix: &str, pid: u32) -> Option<PathBuf> {
    let needle = format!("process = {pid}\n");
    std::fs::read_dir("/tmp/iceoryx2/nodes")
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|d| {
            std::fs::read(d.join(format!("{prefix}node.details")))
                .map(|b| String::from_utf8_lossy(&b).contains(&needle))
                .unwrap_or(false)
        })
}

/// Shared-memory segments in /dev/shm of an iceoryx2 prefix.
pub fn shm_segments(prefix: &str) -> usize {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
                .count()
        })
        .unwrap_or(0)
}

/// One row of `dexflow ps`: (node, pid, state, restarts).
pub fn ps(prefix: &str, graph: &str) -> Option<Vec<(String, u32, String, u32)>> {
    let out = dexflow_cmd(prefix, &["ps", "--graph", graph], Duration::from_secs(10));
    if !out.status.success() {
        return None;
    }
    let text = String::from_utf8_lossy(&out.stdout);
    Some(
        text.lines()
            .skip(1)
            .filter_map(|l| {
                let f: Vec<&str> = l.split_whitespace().collect();
                (f.len() >= 7).then(|| {
                    (
                        f[1].to_owned(),
                        f[3].parse().unwrap_or(0),
                        f[4].to_owned(),
                        f[5].parse().unwrap_or(0),
                    )
                })
            })
            .collect(),
    )
}

/// Writes a graph file for a test into a temporary directory and returns its path.
pub fn graph_file(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dexflow-tests-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let p = dir.join(format!("{name}.yaml"));
    std::fs::write(&p, text).expect("write graph");
    p
}

/// Stdout and stderr of an output as text.
pub fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Everything dexflow needs from a recording: decoded samples per stream, graph events, metadata,
/// attachment names, and whether it read to the end (`error`: why not).
#[derive(Debug, Default)]
pub struct Recording {
    /// Decoded samples per stream (`node/output`), in file order.
    pub samples: BTreeMap<String, Vec<Sample>>,
    /// The graph events (the JSON messages of channels whose topic ends with `/_events`), in
    /// log-time order (file order among equal times).
    pub events: Vec<serde_json::Value>,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Attachment names.
    pub attachments: Vec<String>,
    /// Why the reader stopped before the end, if it did.
    pub error: Option<String>,
}

/// Reads a whole recording with dexflow's own decoder; panics if a message does not decode (a
/// graph event that is not JSON included).
pub fn read_recording(path: &Path) -> Recording {
    let mut r = Recording::default();
    let mut channels: BTreeMap<u16, (String, Kind, Role)> = BTreeMap::new();
    let mut decoders: BTreeMap<String, Decoder> = BTreeMap::new();
    // Graph-event channels (JSON, not a dexflow message type: the decoders never see them).
    let mut event_channels: BTreeMap<u16, String> = BTreeMap::new();
    let mut events: Vec<(u64, serde_json::Value)> = Vec::new();
    let mut s = McapStream::open(path).unwrap();
    let mut failure = None;
    loop {
        let more = s.next(&mut |rec| match rec {
            Record::Channel(c) => {
                let m = &c.metadata;
                if let (Some(st), Some(k), Some(role)) = (
                    m.get("dexflow.stream"),
                    m.get("dexflow.type").and_then(|t| Kind::of_type_name(t)),
                    m.get("dexflow.role").and_then(|x| Role::parse(x)),
                ) {
                    channels.insert(c.id, (st.clone(), k, role));
                } else if c.topic.ends_with("/_events") {
                    event_channels.insert(c.id, c.topic.clone());
                }
            }
            Record::Message { header, data } => {
                if let Some(topic) = event_channels.get(&header.channel_id) {
                    match serde_json::from_slice(&data) {
                        Ok(v) => events.push((header.log_time, v)),
                        Err(e) => {
                            failure = Some(format!(
                                "{topic}: event at log time {} is not JSON: {e}",
                                header.log_time
                            ))
                        }
                    }
                } else if let Some((st, k, role)) = channels.get(&header.channel_id) {
                    let d = decoders
                        .entry(st.clone())
                        .or_insert_with(|| Decoder::new(*k));
                    match d.push(*role, &data) {
                        Ok(Some(x)) => r.samples.entry(st.clone()).or_default().push(x),
                        Ok(None) => {}
                        Err(e) => failure = Some(format!("{st}: {e}")),
                    }
                }
            }
            Record::Metadata(m) => {
                r.metadata.insert(m.name.clone(), m.metadata.clone());
            }
            Record::Attachment { header, .. } => r.attachments.push(header.name.clone()),
            _ => {}
        });
        match more {
            Ok(true) => {}
            Ok(false) => break,
            Err(e) => {
                r.error = Some(e);
                break;
            }
        }
    }
    assert_eq!(
        failure,
        None,
        "{}: a message did not decode",
        path.display()
    );
    // A stable sort: events of the same instant stay in the order they were written.
    events.sort_by_key(|(t, _)| *t);
    r.events = events.into_iter().map(|(_, v)| v).collect();
    r
}
