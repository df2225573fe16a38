//! `graphs/dexcap_capture.yaml` end to end as real processes: every stream arrives, its capture
//! stamps lie on its schedule's grid to the nanosecond, and its rate (measured from the stamps by
//! `dexflow hz` while the graph runs) is its schedule's, by counting: every tick of the schedule
//! in the measured window either delivered a sample, or is one the subscriber lost (a sequence
//! gap) or one the node counted as skipped (an overrun, reported in the run's summary). How fast
//! the machine is only changes how many fall in the last two groups, never whether they add up.

use std::time::Duration;

use dexflow_rt_tests::*;

const LONG: Duration = Duration::from_secs(120);

#[test]
fn every_stream_of_the_capture_graph_arrives_at_its_rate() {
    let p = prefix("capture");
    let run = Running::start(
        &p,
        "graphs/dexcap_capture.yaml",
        // Rates only; recording is tested in `recording.rs`.
        &["--summary", "--no-record"],
    );
    wait_for(LONG, "all nodes running", || {
        ps(&p, "dexcap-capture").filter(|r| r.len() == 4 && r.iter().all(|n| n.2 == "running"))
    });
    // (stream, nominal rate, the schedule its capture stamps lie on). The rig stamps every
    // sample with its 60 Hz tick; the resampler's poses and skew carry its 20 Hz grid times; its
    // gloves and frames, and the clouds, keep the rig's stamps of the samples they came from.
    let streams = [
        ("rig/chest", 60.0, 60.0),
        ("rig/left_wrist", 60.0, 60.0),
        ("rig/right_hand", 60.0, 60.0),
        ("rig/rgbd", 60.0, 60.0),
        ("down/chest", 20.0, 20.0),
        ("down/left_hand", 20.0, 60.0),
        ("down/rgbd", 20.0, 60.0),
        ("down/skew", 20.0, 20.0),
        ("cloud/points", 20.0, 60.0),
    ];
    // Children are killed if the test fails half-way (an `echo` would wait on a stopped stream).
    struct Reaped(Option<std::process::Child>);
    impl Drop for Reaped {
        fn drop(&mut self) {
            if let Some(mut c) = self.0.take() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
    let spawn = |args: &[&str]| {
        std::process::Command::new(dexflow())
            .args(args)
            .current_dir(workspace())
            .env("DEXFLOW_IOX_PREFIX", &p)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .map(|c| Reaped(Some(c)))
            .unwrap()
    };
    // Measure all streams at once (each command is one more subscriber of its stream).
    let rates: Vec<_> = streams
        .iter()
        .map(|(t, _, _)| spawn(&["hz", t, "--graph", "dexcap-capture", "--for", "4s"]))
        .collect();
    let echoes: Vec<_> = streams
        .iter()
        .map(|(t, _, _)| spawn(&["echo", t, "--graph", "dexcap-capture", "-n", "12"]))
        .collect();
    let mut report = String::new();
    let mut all = Vec::new();
    for (((topic, nominal, grid), mut hz), mut echo) in streams.iter().zip(rates).zip(echoes) {
        let out = wait_output(hz.0.take().unwrap(), LONG);
        let hz = Rate::parse(&String::from_utf8_lossy(&out.stdout))
            .unwrap_or_else(|| panic!("{topic}: {}", text(&out)));
        let out = wait_output(echo.0.take().unwrap(), LONG);
        let stamps: Vec<u64> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| {
                l.split("capture_ns: ")
                    .nth(1)?
                    .split(|c: char| !c.is_ascii_digit())
                    .next()?
                    .parse()
                    .ok()
            })
            .collect();
        assert!(
            stamps.len() >= 10,
            "{topic}: {} samples echoed\n{}",
            stamps.len(),
            text(&out)
        );
        all.push((*topic, *nominal, *grid, hz, stamps));
    }
    // Absolute-time schedules put every stamp a whole number of periods (to the nanosecond:
    // ticks are start + floor(k * 1e9 / rate)) from any other stamp of the same schedule. The
    // references: the rig's stamps (60 Hz) and the resampler's skew stamps (its 20 Hz grid).
    let reference = |name: &str| all.iter().find(|s| s.0 == name).map(|s| s.4[0]).unwrap();
    let (rig0, grid0) = (reference("rig/chest"), reference("down/skew"));
    let on = |stamp: u64, origin: u64, rate: f64| {
        let period = 1e9 / rate;
        let d = stamp as f64 - origin as f64;
        (d - (d / period).round() * period).abs() <= 1.0
    };
    for (topic, nominal, grid, hz, stamps) in &all {
        for &stamp in stamps {
            let ok = if *grid == 20.0 {
                // Resampled poses are interpolated to the grid time, or (when no sample brackets
                // it) are the nearest rig sample with its own stamp.
                on(stamp, grid0, 20.0) || (*topic != "down/skew" && on(stamp, rig0, 60.0))
            } else {
                on(stamp, rig0, 60.0)
            };
            assert!(
                ok,
                "{topic}: stamp {stamp} is on no schedule (rig {rig0}, grid {grid0})"
            );
        }
        let interpolated = stamps.iter().filter(|&&s| on(s, grid0, 20.0)).count();
        report.push_str(&format!(
            "{topic}: {:.2} Hz over {} samples (nominal {nominal}), {} lost in delivery; {} echoed stamps on schedule, {interpolated} on the 20 Hz grid\n",
            hz.hz,
            hz.samples,
            hz.lost,
            stamps.len()
        ));
        assert!(hz.samples >= 2, "{topic}: {} samples\n{report}", hz.samples);
    }
    let out = run.interrupt(LONG);
    assert!(out.status.success(), "{}", text(&out));
    let summary = String::from_utf8_lossy(&out.stdout).to_string();
    // The SKIPPED column of the run's per-node table.
    let skipped = |node: &str| -> u64 {
        summary
            .lines()
            .find(|l| l.split_whitespace().next() == Some(node))
            .and_then(|l| l.split_whitespace().nth(8)?.parse().ok())
            .unwrap_or_else(|| panic!("no `{node}` row in the summary:\n{summary}"))
    };
    // Streams published once per tick of their node's schedule, with their stamps on it: the
    // rig's at 60 Hz, the resampler's skew report at 20 Hz.
    for (topic, node, rate) in [
        ("rig/chest", "rig", 60.0),
        ("rig/left_wrist", "rig", 60.0),
        ("rig/right_hand", "rig", 60.0),
        ("rig/rgbd", "rig", 60.0),
        ("down/skew", "down", 20.0),
    ] {
        let r = &all.iter().find(|s| s.0 == topic).unwrap().3;
        let ticks = ((r.last_capture - r.first_capture) as f64 * rate / 1e9).round() as u64 + 1;
        let published = r.last_seq - r.first_seq + 1;
        assert!(
            published <= ticks,
            "{topic}: {published} samples published in {ticks} ticks\n{report}"
        );
        let untaken = ticks - published;
        let counted = skipped(node);
        report.push_str(&format!(
            "{topic}: {ticks} ticks at {rate} Hz in the window = {} received + {} lost in delivery + {untaken} skipped ({counted} counted by `{node}` over the run)\n",
            r.samples, r.lost
        ));
        assert_eq!(r.samples + r.lost, published, "{topic}\n{report}");
        assert!(
            untaken <= counted,
            "{topic}: {untaken} ticks without a sample, but `{node}` counted {counted} skipped\n{report}\n{summary}"
        );
    }
    println!("{report}");
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

/// What `dexflow hz --for` printed.
#[derive(Debug)]
struct Rate {
    hz: f64,
    samples: u64,
    lost: u64,
    first_seq: u64,
    last_seq: u64,
    first_capture: u64,
    last_capture: u64,
}

impl Rate {
    /// `<service>: <hz> Hz over <n> samples; seq <a>..<b> (<k> lost in delivery); capture <c>..<d> ns`
    fn parse(out: &str) -> Option<Rate> {
        let w: Vec<&str> = out.split_whitespace().collect();
        let after = |key: &str| w.iter().position(|t| *t == key).map(|i| w[i + 1]);
        let range = |key: &str| -> Option<(u64, u64)> {
            let (a, b) = after(key)?.split_once("..")?;
            Some((a.parse().ok()?, b.parse().ok()?))
        };
        let (first_seq, last_seq) = range("seq")?;
        let (first_capture, last_capture) = range("capture")?;
        Some(Rate {
            hz: w.get(1)?.parse().ok()?,
            samples: after("over")?.parse().ok()?,
            lost: w.iter().find_map(|t| t.strip_prefix('('))?.parse().ok()?,
            first_seq,
            last_seq,
            first_capture,
            last_capture,
        })
    }
}

#[test]
fn the_retargeting_is_swapped_to_a_new_config_during_capture() {
    let p = prefix("retargetswap");
    let dir = std::env::temp_dir().join(format!("dexflow-capswap-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("capture.mcap");
    // The capture graph at a small image size, with the retargeting, recorded.
    let text_graph = std::fs::read_to_string(workspace().join("graphs/dexcap_capture.yaml"))
        .unwrap()
        .replace("width: 1280, height: 720", "width: 160, height: 90")
        .replace(
            "width: 1280\n      height: 720",
            "width: 160\n      height: 90",
        )
        .replace("graph: dexcap-capture", "graph: capture-swap");
    assert!(
        !text_graph.contains("width: 1280"),
        "the capture graph's image size changed"
    );
    assert!(
        text_graph.contains("width: 160"),
        "the capture graph changed"
    );
    let g = graph_file("capture-swap", &text_graph);
    let cfg = dir.join("retarget.yaml");
    // A retuned IK: slower finger joints, an earlier re-solve.
    std::fs::write(&cfg, "max_hand_speed: 6.0\nrecover_mm: 5.0\n").unwrap();
    let run = Running::start(
        &p,
        g.to_str().unwrap(),
        &["--record", file.to_str().unwrap()],
    );
    wait_for(LONG, "all nodes running", || {
        ps(&p, "capture-swap").filter(|r| r.len() == 5 && r.iter().all(|n| n.2 == "running"))
    });
    std::thread::sleep(Duration::from_secs(3));
    let o = dexflow_cmd(
        &p,
        &["swap", "retarget", "--config", cfg.to_str().unwrap()],
        LONG,
    );
    assert!(o.status.success(), "{}", text(&o));
    std::thread::sleep(Duration::from_secs(3));
    let o = run.interrupt(LONG);
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    assert!(log.contains("recorder: no sample was dropped"), "{log}");
    assert!(leftovers(&p).is_empty(), "shared memory left behind");
    let r = read_recording(&file);
    assert_eq!(r.error, None);
    let seqs = |s: &str| -> Vec<u64> { r.samples[s].iter().map(|x| x.header().seq).collect() };
    for s in ["retarget/command", "retarget/status"] {
        let q = seqs(s);
        assert_eq!(
            q,
            (0..q.len() as u64).collect::<Vec<_>>(),
            "{s}: no seq lost or repeated"
        );
    }
    // One IK answer per 20 Hz glove sample, across the swap: none lost, none twice. A command's
    // stamp is the newest of its inputs (the glove sample, or the wrist on the 20 Hz grid), so
    // it lies in [its glove sample's stamp, the next grid time). A lost answer would put the
    // next glove sample's stamp (50 ms later) under it; a repeated one, the previous one's.
    let caps =
        |s: &str| -> Vec<u64> { r.samples[s].iter().map(|x| x.header().capture_ns).collect() };
    let hands = caps("down/right_hand");
    let answers = caps("retarget/command");
    assert!(
        answers.len() <= hands.len() && hands.len() - answers.len() <= 2,
        "{} answers to {} glove samples",
        answers.len(),
        hands.len()
    );
    for (i, (a, h)) in answers.iter().zip(&hands).enumerate() {
        assert!(
            *a >= *h && *a < *h + 50_000_000,
            "retarget/command {i} (stamp {a}) does not answer down/right_hand {i} (stamp {h})"
        );
    }
    let committed: Vec<&serde_json::Value> = r
        .events
        .iter()
        .filter(|e| e["kind"] == "swap_committed")
        .collect();
    assert_eq!(committed.len(), 1, "{:#?}", r.events);
    assert_eq!(committed[0]["detail"]["new_config"]["max_hand_speed"], 6.0);
    assert_eq!(
        committed[0]["detail"]["config_file"],
        cfg.display().to_string()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
