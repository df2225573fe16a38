//! `dexflow bench record`: how the recorder keeps up with a graph, and what it costs the graph.
//!
//! In one run, on one machine and disk:
//! 1. the disk's raw sequential write speed (4 MiB blocks, then fsync), as the baseline;
//! 2. the graph without recording, for the baseline of the 20 Hz loop's period jitter;
//! 3. the graph recording every stream: sustained MB/s written, drops per stream (from the
//!    file's `dexflow.drops`), and the recorder's resident memory sampled over the run.
//!
//! Finished split parts are deleted as the run goes (with `--keep` they stay), so a long run
//! needs only a few parts' worth of disk.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use dexflow_runtime::graph::CheckedGraph;
use dexflow_runtime::stats::NodeStats;

/// Options of `dexflow bench record`.
#[derive(Debug, Clone)]
pub struct Options {
    /// The graph (its `record:` section, or the defaults, with the path and split replaced).
    pub graph: CheckedGraph,
    /// Length of each of the two graph runs.
    pub duration: Duration,
    /// Folder for the recording and the disk test.
    pub dir: PathBuf,
    /// The node whose period jitter is compared (a 20 Hz periodic node).
    pub loop_node: String,
    /// Keep the recorded parts.
    pub keep: bool,
    /// The `dexflow` executable (runs the nodes).
    pub node_exe: PathBuf,
}

fn disk_write_mb_s(dir: &Path, bytes: u64) -> Result<f64> {
    let path = dir.join("dexflow-bench-disk.tmp");
    let block = vec![0x5au8; 4 << 20];
    let start = Instant::now();
    {
        let mut f = std::fs::File::create(&path).with_context(|| path.display().to_string())?;
        let mut written = 0;
        while written < bytes {
            f.write_all(&block)?;
            written += block.len() as u64;
        }
        f.sync_all()?;
    }
    let secs = start.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(&path);
    Ok(bytes as f64 / 1e6 / secs)
}

fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

struct RunResult {
    stats: BTreeMap<String, NodeStats>,
    rss: Vec<(f64, u64)>,
    parts: Vec<PathBuf>,
    bytes: u64,
}

fn run_graph(o: &Options, g: &CheckedGraph, record: bool) -> Result<RunResult> {
    let opts = dexflow_runtime::supervisor::RunOptions {
        host: None,
        duration: Some(o.duration),
        node_exe: o.node_exe.clone(),
        verbose: false,
        exclude: Default::default(),
        bench: false,
        watch: false,
        endpoints: None,
    };
    let name = g.spec.graph.clone();
    let g2 = g.clone();
    let sup = std::thread::spawn(move || dexflow_runtime::supervisor::run(&g2, &opts));
    let start = Instant::now();
    let mut rss = Vec::new();
    let mut parts: BTreeMap<PathBuf, u64> = BTreeMap::new();
    let mut last_sample = Instant::now() - Duration::from_secs(60);
    let mut last_print = Instant::now();
    while !sup.is_finished() {
        std::thread::sleep(Duration::from_millis(200));
        if record && last_sample.elapsed() >= Duration::from_secs(5) {
            last_sample = Instant::now();
            if let Ok(r) = dexflow_runtime::control::request(
                &name,
                dexflow_runtime::control::command::LIST,
                "",
                Duration::from_millis(500),
            ) {
                for n in &r.nodes[..r.count as usize] {
                    if n.name.as_str() == dexflow_runtime::record::recorder::RECORDER_NODE
                        && n.pid != 0
                        && let Some(kib) = rss_kib(n.pid)
                    {
                        rss.push((start.elapsed().as_secs_f64(), kib));
                    }
                }
            }
            // Parts that the recorder has moved on from: counted, then deleted.
            let mut files: Vec<PathBuf> = std::fs::read_dir(&o.dir)?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
                .collect();
            files.sort();
            for f in files.iter().take(files.len().saturating_sub(1)) {
                if let Ok(m) = std::fs::metadata(f) {
                    parts.insert(f.clone(), m.len());
                    if !o.keep && parts.len() > 2 {
                        // Keep the first part for inspection; the rest only count.
                        if parts.keys().next() != Some(f) {
                            let _ = std::fs::remove_file(f);
                        }
                    }
                }
            }
        }
        if last_print.elapsed() >= Duration::from_secs(10) {
            last_print = Instant::now();
            eprint!(
                "\r  {} {:>5.0} s of {:.0} s",
                if record { "recording" } else { "baseline " },
                start.elapsed().as_secs_f64(),
                o.duration.as_secs_f64()
            );
        }
    }
    eprintln!();
    let summary = sup
        .join()
        .map_err(|_| anyhow::anyhow!("the supervisor thread panicked"))??;
    let mut files: Vec<PathBuf> = std::fs::read_dir(&o.dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    for f in files {
        if let Ok(m) = std::fs::metadata(&f) {
            parts.insert(f, m.len());
        }
    }
    Ok(RunResult {
        stats: summary.stats,
        rss,
        bytes: parts.values().sum(),
        parts: parts.keys().cloned().collect(),
    })
}

/// Drops per stream, summed over the parts that still exist.
fn drops(parts: &[PathBuf]) -> (BTreeMap<String, u64>, usize) {
    let mut out = BTreeMap::new();
    let mut read = 0;
    for p in parts {
        let Ok(mut s) = dexflow_runtime::record::replay::McapStream::open(p) else {
            continue;
        };
        let mut found = false;
        while let Ok(true) = s.next(&mut |r| {
            if let mcap::records::Record::Metadata(m) = r
                && m.name == "dexflow.drops"
            {
                found = true;
                for (k, v) in &m.metadata {
                    *out.entry(k.clone()).or_default() += v.parse::<u64>().unwrap_or(0);
                }
            }
        }) {}
        read += usize::from(found);
    }
    (out, read)
}

fn us(ns: u64) -> String {
    format!("{:.0} us", ns as f64 / 1e3)
}

/// Runs the benchmark and prints its report.
pub fn run(mut o: Options) -> Result<()> {
    std::fs::create_dir_all(&o.dir)?;
    if std::fs::read_dir(&o.dir)?
        .flatten()
        .any(|e| e.path().extension().is_some_and(|x| x == "mcap"))
    {
        bail!(
            "{} already holds .mcap files; give an empty folder",
            o.dir.display()
        );
    }
    if !o.graph.nodes.contains_key(&o.loop_node) {
        bail!(
            "graph `{}` has no node `{}` (--loop-node)",
            o.graph.spec.graph,
            o.loop_node
        );
    }
    println!(
        "dexflow bench record: graph `{}`, {:.0} s per run, in {}",
        o.graph.spec.graph,
        o.duration.as_secs_f64(),
        o.dir.display()
    );
    let disk = disk_write_mb_s(&o.dir, 2 << 30)?;
    println!("  disk: raw sequential write {disk:.0} MB/s (2 GiB, 4 MiB blocks, fsync)");

    let mut plain = o.graph.clone();
    plain.spec.record = None;
    let base = run_graph(&o, &plain, false)?;

    let mut r = o.graph.spec.record.clone().unwrap_or_default();
    r.path = o.dir.join("bench.mcap").display().to_string();
    r.split = Some(dexflow_runtime::record::spec::SplitSpec {
        max_mb: Some(1000.0),
        max_s: None,
    });
    o.graph.spec.record = Some(r.clone());
    let g = o.graph.clone();
    let rec = run_graph(&o, &g, true)?;

    let secs = o.duration.as_secs_f64();
    let mb_s = rec.bytes as f64 / 1e6 / secs;
    let (drop, files_with_counts) = drops(&rec.parts);
    let total = drop.get("total").copied().unwrap_or(0);
    let recorder = rec
        .stats
        .get(dexflow_runtime::record::recorder::RECORDER_NODE);
    let samples = recorder.map_or(0, |s| s.steps);
    println!(
        "  recording ({:?}, chunks {} KiB): {:.0} MB written in {} parts, {mb_s:.1} MB/s sustained = {:.2}x of the disk's raw speed",
        r.compression,
        r.chunk_kib,
        rec.bytes as f64 / 1e6,
        rec.parts.len(),
        mb_s / disk
    );
    println!(
        "  samples: {samples} received by the recorder; dropped: {total} (from `dexflow.drops` of {files_with_counts} kept parts{})",
        if o.keep {
            ""
        } else {
            "; deleted parts count through the recorder's own figures"
        }
    );
    if let Some(s) = recorder {
        let lost: u64 = s.inputs[..s.input_count as usize]
            .iter()
            .map(|i| i.dropped)
            .sum();
        println!("  recorder's own count of samples not kept, all parts: {lost}");
    }
    for (topic, n) in drop
        .iter()
        .filter(|(k, n)| **n > 0 && k.as_str() != "total")
    {
        println!("    {topic}: {n} dropped");
    }
    // Memory per minute: flat means the last minutes look like the first ones.
    let minutes = (secs / 60.0).ceil() as usize;
    let mut per_minute = Vec::new();
    for m in 0..minutes {
        let v: Vec<u64> = rec
            .rss
            .iter()
            .filter(|(t, _)| (*t / 60.0) as usize == m)
            .map(|r| r.1)
            .collect();
        if let (Some(lo), Some(hi)) = (v.iter().min(), v.iter().max()) {
            per_minute.push(format!("{}-{}", lo / 1024, hi / 1024));
        }
    }
    if !per_minute.is_empty() {
        println!(
            "  recorder RSS per minute, MB (min-max): {}",
            per_minute.join(" ")
        );
    }
    for (node, a) in &base.stats {
        if let Some(b) = rec.stats.get(node) {
            println!(
                "  node `{node}`: steps {} / {} (without / with recording), skipped ticks {} / {}, misses {} / {}, step p99 {} / {}",
                a.steps,
                b.steps,
                a.skipped_ticks,
                b.skipped_ticks,
                a.misses,
                b.misses,
                us(a.step_ns.p99),
                us(b.step_ns.p99)
            );
        }
    }
    if let (Some(first), Some(last)) = (rec.rss.first(), rec.rss.last()) {
        let max = rec.rss.iter().map(|r| r.1).max().unwrap_or(0);
        println!(
            "  recorder memory (RSS): {:.0} MB at {:.0} s, {:.0} MB at {:.0} s, at most {:.0} MB ({} samples)",
            first.1 as f64 / 1024.0,
            first.0,
            last.1 as f64 / 1024.0,
            last.0,
            max as f64 / 1024.0,
            rec.rss.len()
        );
    }
    let loop_fig = |s: &BTreeMap<String, NodeStats>| s.get(&o.loop_node).copied();
    if let (Some(a), Some(b)) = (loop_fig(&base.stats), loop_fig(&rec.stats)) {
        for (when, f) in [("without recording", a), ("with recording:   ", b)] {
            println!(
                "  `{}` period jitter {when}: p50 {} p99 {} max {}; misses {} skipped ticks {}",
                o.loop_node,
                us(f.jitter_ns.p50),
                us(f.jitter_ns.p99),
                us(f.jitter_ns.max),
                f.misses,
                f.skipped_ticks
            );
        }
        println!(
            "  jitter p99 ratio (with / without): {:.2}",
            b.jitter_ns.p99 as f64 / a.jitter_ns.p99.max(1) as f64
        );
    }
    if !o.keep {
        for p in &rec.parts {
            let _ = std::fs::remove_file(p);
        }
    }
    Ok(())
}
