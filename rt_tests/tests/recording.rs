//! The recorder, replay and the independent checks, on the capture graph as real processes.
//!
//! Every check counts: sequence numbers with no gaps (or gaps the recorder counted), the same
//! samples in the recording and in its replay, bytes lost to a SIGKILL against the chunk size.
//! The Python checks (`mcap`, `rerun-sdk`, `protobuf` from PyPI) are installed by
//! `tools/setup.sh`, which `tools/test.sh` runs first; without them these tests fail and say so.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use dexflow_rt_tests::*;
use dexflow_runtime::record::codec::Sample;

const LONG: Duration = Duration::from_secs(180);

/// The capture graph at a small image size, recording with `record` (YAML lines under
/// `record:`).
fn capture_graph(name: &str, record: &str) -> PathBuf {
    let text = format!(
        r#"graph: {name}
nodes:
  rig:
    operator: capture.sim_rig
    rate_hz: 60
    config: {{ seed: 7, width: 160, height: 90, depth_every: 2 }}
  down:
    operator: transform.resample
    rate_hz: 20
    inputs:
      chest: rig/chest
      left_wrist: rig/left_wrist
      right_wrist: rig/right_wrist
      left_hand: rig/left_hand
      right_hand: rig/right_hand
      rgbd: rig/rgbd
    config: {{ delay_ms: 40, max_gap_ms: 60, width: 160, height: 90 }}
  cloud:
    operator: transform.pointcloud
    inputs:
      rgbd: down/rgbd
      chest: {{ from: down/chest, trigger: false }}
    config: {{ points: 500, max_depth_m: 1.0, table_plane: [0.0, 0.766044, 0.642788, 0.55], width: 160, height: 90 }}
record:
{record}
"#
    );
    graph_file(name, &text)
}

fn out_dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dexflow-rec-{}-{test}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The `ps` row of a graph's recorder once it runs.
fn running_recorder(p: &str, graph: &str) -> (String, u32, String, u32) {
    wait_for(LONG, "the recorder running", || {
        ps(p, graph)?
            .into_iter()
            .find(|n| n.0 == "recorder" && n.2 == "running")
    })
}

fn python(script: &str, args: &[&str]) -> std::process::Output {
    let out = Command::new("python3")
        .arg(workspace().join(script))
        .args(args)
        .env("CI", "1")
        .output()
        .expect("python3");
    let t = text(&out);
    assert!(
        !t.contains("ModuleNotFoundError"),
        "{script}: a Python package is missing; run tools/setup.sh\n{t}"
    );
    out
}

fn seqs(samples: &[Sample]) -> Vec<u64> {
    samples.iter().map(|s| s.header().seq).collect()
}

/// The sequence numbers of a stream have no gap and no repeat.
fn contiguous(name: &str, s: &[u64]) {
    for w in s.windows(2) {
        assert_eq!(w[1], w[0] + 1, "{name}: sequence {} follows {}", w[1], w[0]);
    }
}

#[test]
fn a_recording_holds_every_sample_and_opens_in_the_independent_tools() {
    let p = prefix("record");
    let dir = out_dir("all");
    let file = dir.join("capture.mcap");
    // A robot description beside the graph file, attached through `attachments:`.
    let urdf = graph_file("rec-all", "").with_file_name("robot.urdf");
    std::fs::write(&urdf, "<robot name=\"test\"/>\n").unwrap();
    let g = capture_graph(
        "rec-all",
        &format!(
            "  path: {}\n  compression: lz4\n  chunk_kib: 256\n  attachments: [robot.urdf]",
            file.display()
        ),
    );
    let out = dexflow_cmd(&p, &["run", g.to_str().unwrap(), "--for", "4s"], LONG);
    assert!(out.status.success(), "{}", text(&out));
    let log = text(&out);
    assert!(log.contains("recorder: no sample was dropped"), "{log}");
    let r = read_recording(&file);
    assert_eq!(r.error, None);
    // Every stream of every node is there, with sequence numbers that have no gap.
    let expected: BTreeSet<&str> = [
        "rig/chest",
        "rig/left_wrist",
        "rig/right_wrist",
        "rig/left_hand",
        "rig/right_hand",
        "rig/rgbd",
        "down/chest",
        "down/left_wrist",
        "down/right_wrist",
        "down/left_hand",
        "down/right_hand",
        "down/rgbd",
        "down/skew",
        "cloud/points",
    ]
    .into_iter()
    .collect();
    assert_eq!(
        r.samples
            .keys()
            .map(String::as_str)
            .collect::<BTreeSet<_>>(),
        expected
    );
    let counts = &r.metadata["dexflow.counts"];
    for (stream, samples) in &r.samples {
        assert!(samples.len() >= 5, "{stream}: {} samples", samples.len());
        contiguous(stream, &seqs(samples));
        assert_eq!(
            counts[&format!("{stream}/written")],
            samples.len().to_string(),
            "{stream}: the recorder's count"
        );
    }
    // Frames with depth every other frame, clouds of the configured size, as published.
    let frames = &r.samples["rig/rgbd"];
    let with_depth = frames
        .iter()
        .filter(|s| matches!(s, Sample::Rgbd(h, b) if h.has_depth == 1 && b.len() == 160 * 90 * 5))
        .count();
    assert!(with_depth * 2 >= frames.len() - 1 && with_depth * 2 <= frames.len() + 1);
    assert!(
        r.samples["cloud/points"]
            .iter()
            .all(|s| matches!(s, Sample::PointCloud(h, p) if h.count == 500 && p.len() == 500))
    );
    // Metadata and attachments.
    let m = &r.metadata["dexflow"];
    for k in ["graph", "host", "dexflow_version", "start_time", "start_ns"] {
        assert!(m.contains_key(k), "metadata `dexflow` has no `{k}`: {m:?}");
    }
    assert_eq!(m["graph"], "rec-all");
    assert_eq!(r.metadata["dexflow.drops"]["total"], "0");
    assert!(
        r.attachments.contains(&"rec-all.yaml".to_owned()),
        "{:?}",
        r.attachments
    );
    assert!(
        r.attachments.contains(&"calibration.json".to_owned()),
        "{:?}",
        r.attachments
    );
    assert!(
        r.attachments.contains(&"robot.urdf".to_owned()),
        "{:?}",
        r.attachments
    );

    // `dexflow mcap info` lists every channel with its count and the drops.
    let info = dexflow_cmd(&p, &["mcap", "info", file.to_str().unwrap()], LONG);
    let info_text = String::from_utf8_lossy(&info.stdout).to_string();
    assert!(info.status.success(), "{}", text(&info));
    assert!(info_text.contains("complete"), "{info_text}");
    let row = |topic: &str| {
        info_text
            .lines()
            .find(|l| l.split_whitespace().next() == Some(topic))
            .unwrap_or_else(|| panic!("no row for {topic}:\n{info_text}"))
            .to_owned()
    };
    let chest = row("/rec-all/rig/chest");
    assert!(
        chest
            .split_whitespace()
            .any(|w| w == r.samples["rig/chest"].len().to_string()),
        "{chest}"
    );
    assert!(row("/rec-all/rig/rgbd/depth").contains("foxglove.RawImage"));

    // The independent checks.
    let out = python("tools/python/run_check_mcap.py", &[file.to_str().unwrap()]);
    assert!(
        out.status.success() && text(&out).starts_with("OK"),
        "{}",
        text(&out)
    );
    let out = python("tools/python/decode_mcap.py", &[file.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out));
    let out = python(
        "tools/python/check_rerun.py",
        &[
            file.to_str().unwrap(),
            "--expect",
            "pose=rig/chest",
            "--expect",
            "pose=rig/left_hand",
            "--expect",
            "image=rig/rgbd/color",
            "--expect",
            "depth=rig/rgbd/depth",
            "--expect",
            "pinhole=rig/rgbd/calibration",
            "--expect",
            "points=cloud/points",
        ],
    );
    assert!(out.status.success(), "{}", text(&out));
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn split_files_keep_every_message_exactly_once() {
    // By size on disk, and by capture time.
    split_case("size", "max_mb: 0.5");
    split_case("time", "max_s: 0.8");
}

fn split_case(name: &str, split: &str) {
    let p = prefix(&format!("split{name}"));
    let dir = out_dir(&format!("split-{name}"));
    let g = capture_graph(
        &format!("rec-split-{name}"),
        &format!(
            "  path: {}\n  compression: zstd\n  chunk_kib: 64\n  split: {{ {split} }}",
            dir.join("part.mcap").display()
        ),
    );
    let out = dexflow_cmd(&p, &["run", g.to_str().unwrap(), "--for", "3s"], LONG);
    assert!(out.status.success(), "{}", text(&out));
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    assert!(files.len() >= 3, "{files:?}\n{}", text(&out));
    assert!(files[0].to_string_lossy().ends_with("part_000.mcap"));
    let mut all: BTreeMap<String, Vec<u64>> = BTreeMap::new();
    for (i, f) in files.iter().enumerate() {
        let out = python("tools/python/run_check_mcap.py", &[f.to_str().unwrap()]);
        assert!(out.status.success(), "{}: {}", f.display(), text(&out));
        let r = read_recording(f);
        assert_eq!(r.error, None);
        let split = &r.metadata["dexflow.split"];
        assert_eq!(split["index"], i.to_string());
        if i > 0 {
            assert_eq!(
                split["previous"],
                files[i - 1].file_name().unwrap().to_string_lossy()
            );
        }
        for (stream, samples) in r.samples {
            all.entry(stream).or_default().extend(seqs(&samples));
        }
    }
    // Across the seams: no gap, no repeat.
    for (stream, s) in &all {
        contiguous(stream, s);
    }
    assert_eq!(all.len(), 14);
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn a_killed_recorder_loses_at_most_its_last_chunk_and_is_restarted() {
    let p = prefix("kill");
    let dir = out_dir("kill");
    let file = dir.join("k.mcap");
    let chunk_kib = 128;
    let g = capture_graph(
        "rec-kill",
        &format!(
            "  path: {}\n  compression: zstd\n  chunk_kib: {chunk_kib}\n  flush_ms: 200",
            file.display()
        ),
    );
    let run = Running::start(&p, g.to_str().unwrap(), &[]);
    let recorder = running_recorder(&p, "rec-kill");
    // Let it write a few chunks, then kill it the hard way.
    wait_for(LONG, "a few chunks on disk", || {
        (std::fs::metadata(&file).ok()?.len() > 4 * chunk_kib * 1024).then_some(())
    });
    // SAFETY: signalling a process of this test's graph.
    unsafe { libc::kill(recorder.1 as libc::pid_t, libc::SIGKILL) };
    // The supervisor restarts it; the new recorder writes a new file beside the old one.
    let second = dir.join("k.1.mcap");
    wait_for(LONG, "the restarted recorder's file", || {
        ps(&p, "rec-kill")?
            .into_iter()
            .find(|n| n.0 == "recorder" && n.2 == "running" && n.1 != recorder.1)
            .filter(|_| second.exists())
    });
    std::thread::sleep(Duration::from_secs(1));
    let out = run.interrupt(LONG);
    assert!(out.status.success(), "{}", text(&out));

    // The killed file: truncated, reported as such, and repaired.
    let info = dexflow_cmd(&p, &["mcap", "info", file.to_str().unwrap()], LONG);
    let info_text = text(&info);
    assert!(info_text.contains("TRUNCATED"), "{info_text}");
    assert!(info_text.contains("dexflow mcap recover"), "{info_text}");
    let fixed = dir.join("k.recovered.mcap");
    let rec = dexflow_cmd(
        &p,
        &[
            "mcap",
            "recover",
            file.to_str().unwrap(),
            fixed.to_str().unwrap(),
        ],
        LONG,
    );
    assert!(rec.status.success(), "{}", text(&rec));
    let out = python("tools/python/run_check_mcap.py", &[fixed.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out));
    // What was lost is the unfinished tail: at most one chunk (plus the records around it).
    let size = std::fs::metadata(&file).unwrap().len();
    let r = read_recording(&fixed);
    let kept: usize = r.samples.values().map(Vec::len).sum();
    assert!(kept > 0);
    // `unreadable:   53 B at the end: ...` or `unreadable:   1.2 KiB (1234 bytes) at the end`.
    let unreadable = text(&rec)
        .lines()
        .find_map(|l| {
            let rest = l.trim().strip_prefix("unreadable:")?.trim();
            match rest.split_once(" bytes)") {
                Some((head, _)) => head.rsplit('(').next()?.trim().parse::<u64>().ok(),
                None => rest.split_whitespace().next()?.parse::<u64>().ok(),
            }
        })
        .unwrap_or_else(|| panic!("no unreadable-bytes figure in:\n{}", text(&rec)));
    assert!(
        unreadable <= chunk_kib * 1024 + 64 * 1024,
        "{unreadable} bytes of {size} lost, more than one {chunk_kib} KiB chunk"
    );
    for (stream, samples) in &r.samples {
        contiguous(stream, &seqs(samples));
    }
    // The second file is complete and goes on where the first stopped (later samples).
    let r2 = read_recording(&second);
    assert_eq!(r2.error, None);
    let last = r.samples["rig/chest"].last().unwrap().header().seq;
    let first = r2.samples["rig/chest"][0].header().seq;
    assert!(first > last, "{first} after {last}");
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

#[test]
fn a_replay_drives_the_graph_with_the_recorded_samples() {
    let p = prefix("replay");
    let dir = out_dir("replay");
    let original = dir.join("original.mcap");
    let g = capture_graph("rec-replay", &format!("  path: {}", original.display()));
    let out = dexflow_cmd(&p, &["run", g.to_str().unwrap(), "--for", "3s"], LONG);
    assert!(out.status.success(), "{}", text(&out));
    let again = dir.join("replayed.mcap");
    let out = dexflow_cmd(
        &p,
        &[
            "replay",
            original.to_str().unwrap(),
            "--graph",
            g.to_str().unwrap(),
            "--record",
            again.to_str().unwrap(),
        ],
        LONG,
    );
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("stands in for `rig`"), "{log}");
    let (a, b) = (read_recording(&original), read_recording(&again));
    // The replayed rig streams are the recorded samples, field for field, moved in time by one
    // shift; the publish stamp is the replay's own.
    let rig = |r: &Recording| {
        r.samples
            .iter()
            .filter(|(k, _)| k.starts_with("rig/"))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect::<BTreeMap<_, _>>()
    };
    let (ra, rb) = (rig(&a), rig(&b));
    assert_eq!(ra.keys().collect::<Vec<_>>(), rb.keys().collect::<Vec<_>>());
    let shift = rb["rig/chest"][0].header().capture_ns as i128
        - ra["rig/chest"][0].header().capture_ns as i128;
    let unshift = |s: &Sample| {
        let mut s = s.clone();
        let m = |t: u64| {
            if t == 0 {
                0
            } else {
                (t as i128 - shift) as u64
            }
        };
        if let Sample::Rgbd(h, _) = &mut s {
            h.depth_capture_ns = m(h.depth_capture_ns);
        }
        let h = s.header_mut();
        h.capture_ns = m(h.capture_ns);
        h.origin_ns = m(h.origin_ns);
        h.publish_ns = 0;
        s
    };
    let publish0 = |s: &Sample| {
        let mut s = s.clone();
        s.header_mut().publish_ns = 0;
        s
    };
    for (stream, replayed) in &rb {
        let recorded = &ra[stream];
        assert!(
            replayed.len() >= recorded.len() - 1,
            "{stream}: {} of {}",
            replayed.len(),
            recorded.len()
        );
        for r in replayed {
            let seq = r.header().seq;
            let o = recorded
                .iter()
                .find(|o| o.header().seq == seq)
                .unwrap_or_else(|| panic!("{stream}: replayed seq {seq} was not recorded"));
            assert!(
                unshift(r) == publish0(o),
                "{stream} seq {seq} differs from the recording"
            );
        }
    }
    // The rest of the graph ran on them.
    for s in ["down/chest", "down/rgbd", "down/skew", "cloud/points"] {
        assert!(
            b.samples.get(s).is_some_and(|v| v.len() >= 10),
            "{s}: {:?}",
            b.samples.get(s).map(Vec::len)
        );
    }
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

/// A recorder that stops taking samples (SIGSTOP) never holds a publisher up: the graph goes on
/// delivering every sample downstream, and the recorder counts what it missed as `lost`, equal
/// to the gaps in what it wrote.
#[test]
fn a_stalled_recorder_never_holds_up_the_graph_and_counts_what_it_missed() {
    let p = prefix("stall");
    let dir = out_dir("stall");
    let file = dir.join("s.mcap");
    let g = capture_graph("rec-stall", &format!("  path: {}", file.display()));
    let run = Running::start(&p, g.to_str().unwrap(), &["--summary"]);
    let recorder = running_recorder(&p, "rec-stall");
    std::thread::sleep(Duration::from_secs(1));
    // SAFETY: signalling a process of this test's graph.
    unsafe { libc::kill(recorder.1 as libc::pid_t, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(2));
    // SAFETY: as above.
    unsafe { libc::kill(recorder.1 as libc::pid_t, libc::SIGCONT) };
    std::thread::sleep(Duration::from_secs(1));
    let out = run.interrupt(LONG);
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    // Downstream of the rig, nothing was missed while the recorder stood still: the resampler
    // received every pose (no sequence gap: DROPPED 0) and no deadline was missed.
    let row = |name: &str| {
        log.lines()
            .find(|l| l.split_whitespace().next() == Some(name))
            .unwrap_or_else(|| panic!("no `{name}` row:\n{log}"))
            .split_whitespace()
            .map(str::to_owned)
            .collect::<Vec<_>>()
    };
    // INPUT RECEIVED SUPERSEDED DROPPED MISSES ...
    for input in ["down.chest", "down.left_hand", "cloud.rgbd"] {
        let r = row(input);
        assert_eq!(
            r[3], "0",
            "{input} dropped samples while the recorder was stopped:\n{log}"
        );
        assert_eq!(
            r[4], "0",
            "{input} missed deadlines while the recorder was stopped:\n{log}"
        );
    }
    // The recorder saw the gap: every stream that published during the stall has lost samples,
    // and the count equals the gaps in the file's sequence numbers.
    let r = read_recording(&file);
    let counts = &r.metadata["dexflow.counts"];
    let chest = seqs(&r.samples["rig/chest"]);
    let gaps: u64 = chest.windows(2).map(|w| w[1] - w[0] - 1).sum();
    assert!(
        gaps >= 60,
        "a 2 s stall at 60 Hz left {gaps} missing samples"
    );
    assert_eq!(counts["rig/chest/lost"], gaps.to_string());
    assert_eq!(
        r.metadata["dexflow.drops"]["/rec-stall/rig/chest"],
        gaps.to_string()
    );
    assert!(log.contains("`rig/chest` lost"), "{log}");
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

/// `--step` publishes one tick (the samples of one log time) per line on stdin, and stops at the
/// end of input; `--speed max` publishes every sample of the file.
#[test]
fn a_stepped_replay_publishes_one_tick_per_line_and_a_fast_one_everything() {
    let p = prefix("step");
    let dir = out_dir("step");
    let original = dir.join("o.mcap");
    let g = capture_graph("rec-step", &format!("  path: {}", original.display()));
    let out = dexflow_cmd(&p, &["run", g.to_str().unwrap(), "--for", "2s"], LONG);
    assert!(out.status.success(), "{}", text(&out));
    let recorded = read_recording(&original);
    let mut child = Command::new(dexflow())
        .args([
            "replay",
            original.to_str().unwrap(),
            "--graph",
            g.to_str().unwrap(),
            "--step",
        ])
        .current_dir(workspace())
        .env("DEXFLOW_IOX_PREFIX", &p)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    {
        use std::io::Write;
        let mut stdin = child.stdin.take().unwrap();
        stdin.write_all(b"\n\n\n\n\n").unwrap();
    } // closed: the sixth tick finds the end of input
    let out = wait_output(child, LONG);
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    // The first five log times of the rig's streams, and the samples they hold.
    let mut rig: Vec<(u64, &str)> = recorded
        .samples
        .iter()
        .filter(|(k, _)| k.starts_with("rig/"))
        .flat_map(|(k, v)| v.iter().map(move |s| (s.header().capture_ns, k.as_str())))
        .collect();
    rig.sort();
    let mut ticks: Vec<u64> = rig.iter().map(|r| r.0).collect();
    ticks.dedup();
    let chest_in_five = rig
        .iter()
        .filter(|r| r.1 == "rig/chest" && r.0 <= ticks[4])
        .count();
    assert!(
        log.contains(&format!(
            "replay: rig/chest: {chest_in_five} samples published"
        )),
        "expected {chest_in_five} chest samples in 5 ticks:\n{log}"
    );
    assert_eq!(log.matches("Enter for the next").count(), 6, "{log}");

    let out = dexflow_cmd(
        &p,
        &[
            "replay",
            original.to_str().unwrap(),
            "--graph",
            g.to_str().unwrap(),
            "--speed",
            "max",
        ],
        LONG,
    );
    let log = text(&out);
    assert!(out.status.success(), "{log}");
    for (stream, samples) in recorded
        .samples
        .iter()
        .filter(|(k, _)| k.starts_with("rig/"))
    {
        assert!(
            log.contains(&format!(
                "replay: {stream}: {} samples published",
                samples.len()
            )),
            "{stream}: {} recorded\n{log}",
            samples.len()
        );
    }
    assert_eq!(leftovers(&p), Vec::<String>::new());
}

/// The repository's copy of the workplace's `check_mcap.py` (for clones without `shared/`
/// beside them) is the same file, byte for byte, wherever the original can be found.
#[test]
fn the_copy_of_check_mcap_is_the_shared_one() {
    let copy = std::fs::read(workspace().join("tools/python/check_mcap.py")).unwrap();
    let shared = [
        workspace().join("../shared/tools/check_mcap.py"),
        PathBuf::from("/work/shared/tools/check_mcap.py"),
    ];
    for s in shared.iter().filter(|p| p.exists()) {
        assert!(
            std::fs::read(s).unwrap() == copy,
            "tools/python/check_mcap.py differs from {}; copy it again",
            s.display()
        );
    }
}
