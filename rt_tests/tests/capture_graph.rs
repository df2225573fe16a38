//! `graphs/dexcap_capture.yaml` end to end as real processes: every stream arrives, at its rate,
//! measured from capture stamps by `dexflow hz` while the graph runs.

use std::time::Duration;

use dexflow_rt_tests::*;

const LONG: Duration = Duration::from_secs(120);

#[test]
fn every_stream_of_the_capture_graph_arrives_at_its_rate() {
    let p = prefix("capture");
    let run = Running::start(&p, "graphs/dexcap_capture.yaml", &[]);
    wait_for(LONG, "all nodes running", || {
        ps(&p, "dexcap-capture").filter(|r| r.len() == 3 && r.iter().all(|n| n.2 == "running"))
    });
    let streams = [
        ("rig/chest", 60.0),
        ("rig/left_wrist", 60.0),
        ("rig/right_hand", 60.0),
        ("rig/rgbd", 60.0),
        ("down/chest", 20.0),
        ("down/left_hand", 20.0),
        ("down/rgbd", 20.0),
        ("down/skew", 20.0),
        ("cloud/points", 20.0),
    ];
    // Measure all streams at once (each `hz` is one more subscriber of its stream).
    let children: Vec<_> = streams
        .iter()
        .map(|(topic, _)| {
            std::process::Command::new(dexflow())
                .args(["hz", topic, "--graph", "dexcap-capture", "--for", "4s"])
                .current_dir(workspace())
                .env("DEXFLOW_IOX_PREFIX", &p)
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut report = String::new();
    let mut rates = Vec::new();
    for ((topic, nominal), child) in streams.iter().zip(children) {
        let out = wait_output(child, LONG);
        let t = String::from_utf8_lossy(&out.stdout).to_string();
        let hz: f64 = t
            .split_whitespace()
            .nth(1)
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{topic}: {}", text(&out)));
        report.push_str(&format!("{topic}: {hz:.1} Hz (nominal {nominal})\n"));
        rates.push((topic, hz, *nominal));
    }
    println!("{report}");
    for (topic, hz, nominal) in rates {
        // Rates come from absolute-time schedules; a shared 2-core machine running a debug build
        // may skip some 60 Hz render ticks (counted in `dexflow top`), so the band is wide.
        assert!(
            hz >= 0.6 * nominal && hz <= 1.2 * nominal,
            "{topic}: {hz} Hz against {nominal} Hz\n{report}"
        );
    }
    let out = run.interrupt(LONG);
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(leftovers(&p), Vec::<String>::new());
}
