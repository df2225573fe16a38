//! A Python client reads a running graph's stream: `tools/python/subscribe_poses.py` (iceoryx2's
//! Python binding, message structures built from `dexflow schema layouts`) subscribes to the pose
//! source of `graphs/pose_pipeline.yaml` and checks 50 samples; afterwards nothing of the run's
//! iceoryx2 domain may remain in /dev/shm.
//!
//! Needs python3 with pip; `tools/setup.sh` installs the Python packages. Without python3 or pip
//! the test fails (it does not skip).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const SERVICE: &str = "dexflow/pose-pipeline/source/pose";
const COUNT: u64 = 50;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("rt_tests lies in the workspace")
        .to_path_buf()
}

/// The `dexflow` binary, rebuilt by cargo when stale.
fn dexflow_exe() -> PathBuf {
    dexflow_rt_tests::dexflow()
}

fn text(o: &Output) -> String {
    format!(
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Waits for `child` to exit and collects its output; kills it and fails after `timeout`.
fn wait_output(mut child: Child, timeout: Duration, what: &str) -> Output {
    let start = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(_)) => return child.wait_with_output().expect("collect the output"),
            Ok(None) => {}
            Err(e) => panic!("waiting for {what}: {e}"),
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let out = child.wait_with_output().expect("collect the output");
            panic!("{what} did not finish within {timeout:?}\n{}", text(&out));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs a short command and returns its output, or `None` when it cannot be started.
fn probe(program: &str, args: &[&str]) -> Option<Output> {
    let child = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .ok()?;
    Some(wait_output(
        child,
        Duration::from_secs(60),
        &format!("{program} {}", args.join(" ")),
    ))
}

/// The `dexflow run` child: stopped with SIGINT (then SIGKILL) if the test fails while it runs.
struct Graph {
    child: Option<Child>,
}

impl Graph {
    fn interrupt(&mut self) {
        if let Some(c) = &self.child {
            // SAFETY: a plain syscall signalling our own child, which has not been reaped yet.
            unsafe {
                libc::kill(c.id() as libc::pid_t, libc::SIGINT);
            }
        }
    }

    /// SIGINT, then the output, at most `timeout`.
    fn stop(mut self, timeout: Duration) -> Output {
        self.interrupt();
        let child = self.child.take().expect("the graph is running");
        wait_output(child, timeout, "dexflow run (after SIGINT)")
    }
}

impl Drop for Graph {
    fn drop(&mut self) {
        self.interrupt();
        if let Some(mut c) = self.child.take() {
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

fn shm_leftovers(prefix: &str) -> Vec<String> {
    let mut found: Vec<String> = std::fs::read_dir("/dev/shm")
        .expect("read /dev/shm")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(prefix))
        .collect();
    found.sort();
    found
}

#[test]
fn python_subscriber_reads_pose_stream() {
    let root = workspace();

    // python3 and pip are requirements of this test: say so instead of skipping.
    let python = probe("python3", &["--version"]);
    assert!(
        python.as_ref().is_some_and(|o| o.status.success()),
        "python3 is not available; this test needs python3 with pip \
         (Debian: apt-get install python3 python3-pip), then tools/setup.sh"
    );
    let pip = probe("python3", &["-m", "pip", "--version"]);
    assert!(
        pip.as_ref().is_some_and(|o| o.status.success()),
        "pip is not available for python3; this test needs it \
         (Debian: apt-get install python3-pip), then tools/setup.sh"
    );

    let setup = Command::new("bash")
        .arg(root.join("tools/setup.sh"))
        .current_dir(&root)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run tools/setup.sh");
    let setup = wait_output(setup, Duration::from_secs(600), "tools/setup.sh");
    assert!(
        setup.status.success(),
        "tools/setup.sh failed\n{}",
        text(&setup)
    );

    let dexflow = dexflow_exe();
    let prefix = format!("dfpy{}_", std::process::id());
    assert!(
        shm_leftovers(&prefix).is_empty(),
        "/dev/shm already holds files of prefix {prefix}"
    );

    let child = Command::new(&dexflow)
        .args(["run", "graphs/pose_pipeline.yaml", "--for", "20s"])
        .current_dir(&root)
        .env("DEXFLOW_IOX_PREFIX", &prefix)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start dexflow run");
    let graph = Graph { child: Some(child) };

    let client = Command::new("python3")
        .arg(root.join("tools/python/subscribe_poses.py"))
        .arg("--dexflow")
        .arg(&dexflow)
        .args(["--service", SERVICE, "--count", &COUNT.to_string()])
        .args(["--timeout", "15"])
        .current_dir(&root)
        .env("DEXFLOW_IOX_PREFIX", &prefix)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start python3 subscribe_poses.py");
    let client = wait_output(client, Duration::from_secs(60), "subscribe_poses.py");
    assert!(
        client.status.success(),
        "subscribe_poses.py failed ({})\n{}",
        client.status,
        text(&client)
    );

    let stdout = String::from_utf8_lossy(&client.stdout);
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .unwrap_or_else(|| panic!("no JSON summary from subscribe_poses.py\n{}", text(&client)));
    let summary: serde_json::Value =
        serde_json::from_str(line).unwrap_or_else(|e| panic!("bad JSON summary `{line}`: {e}"));
    assert_eq!(summary["received"], COUNT, "summary: {summary}");
    assert_eq!(summary["frame_id"], "world", "summary: {summary}");
    let first = summary["first_seq"].as_u64().expect("first_seq");
    let last = summary["last_seq"].as_u64().expect("last_seq");
    assert!(
        last >= first + COUNT - 1,
        "seq range {first}..={last} in {summary}"
    );
    let quat = summary["max_quat_norm_error"]
        .as_f64()
        .expect("max_quat_norm_error");
    assert!(quat <= 1e-6, "summary: {summary}");

    let run = graph.stop(Duration::from_secs(20));
    assert!(
        run.status.success(),
        "dexflow run did not stop cleanly on SIGINT ({})\n{}",
        run.status,
        text(&run)
    );

    let left = shm_leftovers(&prefix);
    assert!(
        left.is_empty(),
        "files of prefix {prefix} remain in /dev/shm: {left:?}\n{}",
        text(&run)
    );
}
