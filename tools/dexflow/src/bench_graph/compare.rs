//! Two `dexflow bench GRAPH` reports side by side, for a terminal.
//!
//! Rows are matched by what identifies them across runs (a path by its name, an edge by its
//! producer and consumer, a node by its id, a baseline by its payload size), so reordering a
//! graph file does not pair the wrong rows. For every matched row the report shows A, B and the
//! ratio B/A of each quantile: above 1 means B is slower.

use std::io::{self, Write};
use std::path::Path;

use anyhow::{Context as _, bail};
use dexflow_runtime::histogram::Summary;

use super::report::{self, Machine, Report, Settings};

/// A duration in nanoseconds, to three significant digits in the largest unit that keeps it at 1
/// or more: `95 ns`, `812 µs`, `12.3 ms`, `2.5 s`. Trailing zeros are dropped (`1 ms`, not
/// `1.00 ms`) so that axis ticks read cleanly. Non-finite input gives `n/a`.
pub fn format_ns(ns: f64) -> String {
    if !ns.is_finite() {
        return "n/a".to_owned();
    }
    if ns < 0.0 {
        return format!("-{}", format_ns(-ns));
    }
    // 999.5 and up would round to "1000 ns"; it reads better as "1 µs".
    if ns < 999.5 {
        return format!("{ns:.0} ns");
    }
    const UNITS: [(f64, &str); 3] = [(1e3, "µs"), (1e6, "ms"), (1e9, "s")];
    for (i, (scale, unit)) in UNITS.iter().enumerate() {
        let value = ns / scale;
        // Same carry as above: 999.96 µs is "1 ms". Seconds are the last unit, so they grow.
        if value >= 999.5 && i + 1 < UNITS.len() {
            continue;
        }
        return format!("{} {unit}", three_significant(value));
    }
    unreachable!("the last unit always returns")
}

/// `value` (at least about 1) to three significant digits, without trailing zeros.
fn three_significant(value: f64) -> String {
    let text = if value < 9.995 {
        format!("{value:.2}")
    } else if value < 99.95 {
        format!("{value:.1}")
    } else {
        format!("{value:.0}")
    };
    if text.contains('.') {
        text.trim_end_matches('0').trim_end_matches('.').to_owned()
    } else {
        text
    }
}

/// A byte count in binary units: `64 B`, `1.5 KiB`, `2.6 MiB`.
pub fn format_bytes(bytes: u64) -> String {
    const UNITS: [&str; 4] = ["KiB", "MiB", "GiB", "TiB"];
    if bytes < 1024 {
        return format!("{bytes} B");
    }
    let mut value = bytes as f64 / 1024.0;
    for (i, unit) in UNITS.iter().enumerate() {
        if value < 1023.95 || i + 1 == UNITS.len() {
            let text = format!("{value:.1}");
            return format!("{} {unit}", text.trim_end_matches(".0"));
        }
        value /= 1024.0;
    }
    unreachable!("the last unit always returns")
}

/// One line describing a machine: host, CPU, CPU count, kernel and whether it is PREEMPT_RT.
pub fn describe_machine(m: &Machine) -> String {
    format!(
        "{} · {} · {} CPUs · kernel {} · PREEMPT_RT {}",
        m.hostname,
        m.cpu_model,
        m.cpus,
        m.kernel,
        if m.preempt_rt { "yes" } else { "no" }
    )
}

/// One line describing how a run was made, with the window it actually measured.
pub fn describe_settings(s: &Settings, window_s: f64) -> String {
    format!(
        "window {} (asked {}, after {} warm-up) · stress {} · rt {} · recorder {}",
        format_ns(window_s * 1e9),
        format_ns(s.duration_s * 1e9),
        format_ns(s.warmup_s * 1e9),
        s.stress.as_deref().unwrap_or("none"),
        s.rt,
        if s.record { "on" } else { "off" }
    )
}

/// Reads a `dexflow bench GRAPH` report, refusing any other JSON (another format, or another
/// version of this one) with an error that names the file and the format it found.
pub fn load(path: &Path) -> anyhow::Result<Report> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the report {}", path.display()))?;
    // The format is checked before the shape, so that a report of another version is refused
    // as such instead of by whichever field happened to change.
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    match value.get("format") {
        Some(serde_json::Value::String(format)) if format == report::FORMAT => {}
        Some(serde_json::Value::String(format)) => bail!(
            "{} is not a graph benchmark report of format {:?}: its format is {format:?}",
            path.display(),
            report::FORMAT
        ),
        Some(other) => bail!(
            "{} is not a graph benchmark report of format {:?}: its format field is {other}",
            path.display(),
            report::FORMAT
        ),
        None => bail!(
            "{} is not a graph benchmark report of format {:?}: it has no format field",
            path.display(),
            report::FORMAT
        ),
    }
    serde_json::from_value(value).with_context(|| {
        format!(
            "{} is not a valid {} report",
            path.display(),
            report::FORMAT
        )
    })
}

/// Prints runs `a` and `b` side by side: what each run was (graph, machine, settings), a warning
/// when they ran different graphs or on different machines, then paths, edges, nodes, baselines
/// and recorder drops, each row with A, B and B/A. Rows found in one run only are printed with
/// that run's figures and marked `only in A` / `only in B`.
pub fn compare(
    a: &Report,
    b: &Report,
    a_label: &str,
    b_label: &str,
    out: &mut dyn Write,
) -> io::Result<()> {
    header(a, b, a_label, b_label, out)?;

    let quantiles = ["p50", "p99", "p99.9", "max"];
    let paths = pair(&a.paths, &b.paths, |p| p.name.clone())
        .into_iter()
        .map(|(name, pa, pb)| {
            let entry = |p: &report::PathReport| Entry {
                summary: p.latency_ns.summary,
                counters: vec![p.latency_ns.summary.count],
                extra: None,
            };
            Row {
                name,
                a: pa.map(entry),
                b: pb.map(entry),
                notes: Vec::new(),
            }
        })
        .collect::<Vec<_>>();
    let table = Table {
        title: "End to end, per path (capture to publish at the path's end)",
        empty: "no paths in either run",
        quantiles,
        counters: &["samples"],
        extra_label: "",
    };
    table.write(&paths, out)?;

    let edges = pair(&a.edges, &b.edges, |e| (e.from.clone(), e.to.clone()))
        .into_iter()
        .map(|((from, to), ea, eb)| {
            let entry = |e: &report::EdgeReport| Entry {
                summary: e.latency_ns.summary,
                counters: vec![e.received, e.dropped, e.superseded, e.deadline_misses],
                extra: None,
            };
            let sampled = ea.or(eb).is_some_and(|e| e.sampled);
            Row {
                name: if sampled {
                    format!("{from} -> {to}  (sampled: includes the wait for the consumer's step)")
                } else {
                    format!("{from} -> {to}")
                },
                a: ea.map(entry),
                b: eb.map(entry),
                notes: Vec::new(),
            }
        })
        .collect::<Vec<_>>();
    let table = Table {
        title: "Edges, publish to receive",
        empty: "no edges in either run",
        quantiles,
        counters: &["received", "dropped", "superseded", "misses"],
        extra_label: "",
    };
    table.write(&edges, out)?;

    let nodes = pair(&a.nodes, &b.nodes, |n| n.name.clone())
        .into_iter()
        .map(|(name, na, nb)| {
            let entry = |n: &report::NodeReport| Entry {
                summary: n.step_ns.summary,
                counters: vec![n.steps, n.misses, n.skipped_ticks, n.step_errors],
                extra: n.jitter_ns.as_ref().map(|j| j.summary),
            };
            // Rare counters get a line of their own only when they happened, to keep the
            // table narrow enough for a terminal.
            let mut notes = Vec::new();
            let held = (na.map(|n| n.held), nb.map(|n| n.held));
            if held.0.unwrap_or(0) > 0 || held.1.unwrap_or(0) > 0 {
                notes.push(format!("steps held: {}", side_by_side(held)));
            }
            let restarts = (na.map(|n| n.restarts), nb.map(|n| n.restarts));
            if restarts.0.unwrap_or(0) > 0 || restarts.1.unwrap_or(0) > 0 {
                notes.push(format!("restarts: {}", side_by_side(restarts)));
            }
            let rt = |n: &report::NodeReport| match (n.rt_asked, n.rt_applied) {
                (false, _) => "not asked",
                (true, Some(true)) => "applied",
                (true, Some(false)) => "REFUSED",
                (true, None) => "asked",
            };
            let rts = (na.map(rt), nb.map(rt));
            if rts.0 == Some("REFUSED") || rts.1 == Some("REFUSED") {
                notes.push(format!("real-time settings: {}", side_by_side(rts)));
            }
            Row {
                name: match na.or(nb).and_then(|n| n.rate_hz) {
                    Some(hz) => format!("{name}  ({hz} Hz)"),
                    None => name,
                },
                a: na.map(entry),
                b: nb.map(entry),
                notes,
            }
        })
        .collect::<Vec<_>>();
    let table = Table {
        title: "Nodes, step time (jitter: lateness of periodic wake-ups)",
        empty: "no nodes in either run",
        quantiles: ["step p50", "step p99", "step p99.9", "step max"],
        counters: &["steps", "misses", "skipped", "errors"],
        extra_label: "jitter",
    };
    table.write(&nodes, out)?;

    let mut baselines = Vec::new();
    for (bytes, ba, bb) in pair(&a.baselines, &b.baselines, |b| b.payload_bytes) {
        let size = format_bytes(bytes);
        for (transport, raw) in [("raw iceoryx2", true), ("Unix socket", false)] {
            let entry = |b: &report::Baseline| {
                let hist = if raw {
                    &b.raw_iceoryx2_ns
                } else {
                    &b.unix_socket_ns
                };
                Entry {
                    summary: hist.summary,
                    counters: vec![hist.summary.count],
                    extra: None,
                }
            };
            baselines.push(Row {
                name: format!("{transport}, {size}"),
                a: ba.map(entry),
                b: bb.map(entry),
                notes: Vec::new(),
            });
        }
    }
    let table = Table {
        title: "Transport baselines, by payload size",
        empty: "no baselines in either run",
        quantiles,
        counters: &["samples"],
        extra_label: "",
    };
    table.write(&baselines, out)?;

    if !a.recorder_drops.is_empty() || !b.recorder_drops.is_empty() {
        writeln!(out)?;
        writeln!(out, "Recorder drops")?;
        writeln!(out, "  {:<40} {:>10} {:>10}", "stream", "A", "B")?;
        for (name, da, db) in pair(&a.recorder_drops, &b.recorder_drops, |d| d.0.clone()) {
            let cell =
                |d: Option<&(String, u64)>| d.map_or_else(|| "-".to_owned(), |d| d.1.to_string());
            writeln!(
                out,
                "  {:<40} {:>10} {:>10}",
                sanitize(&name),
                cell(da),
                cell(db)
            )?;
        }
    }
    Ok(())
}

/// The runs' descriptions and the warnings that make the ratios below less meaningful.
fn header(
    a: &Report,
    b: &Report,
    a_label: &str,
    b_label: &str,
    out: &mut dyn Write,
) -> io::Result<()> {
    for (tag, label, r) in [("A", a_label, a), ("B", b_label, b)] {
        writeln!(out, "{tag}  {}", sanitize(label))?;
        writeln!(
            out,
            "   graph     {} ({}), started {}",
            sanitize(&r.graph),
            sanitize(&r.graph_file),
            sanitize(&r.started_utc)
        )?;
        writeln!(
            out,
            "   machine   {}",
            sanitize(&describe_machine(&r.machine))
        )?;
        writeln!(
            out,
            "   settings  {}",
            sanitize(&describe_settings(&r.settings, r.window_s))
        )?;
        for note in &r.notes {
            writeln!(out, "   note      {}", sanitize(note))?;
        }
    }
    if a.graph != b.graph {
        writeln!(
            out,
            "warning: different graphs ({:?} in A, {:?} in B): rows are matched by name only",
            a.graph, b.graph
        )?;
    }
    let (ma, mb) = (&a.machine, &b.machine);
    let mut differ = Vec::new();
    if ma.hostname != mb.hostname {
        differ.push("host");
    }
    if ma.cpu_model != mb.cpu_model || ma.cpus != mb.cpus {
        differ.push("CPU");
    }
    if ma.kernel != mb.kernel || ma.preempt_rt != mb.preempt_rt {
        differ.push("kernel");
    }
    if !differ.is_empty() {
        writeln!(
            out,
            "warning: different machines ({} differ): the ratios compare machines, not only code",
            differ.join(", ")
        )?;
    }
    let (sa, sb) = (&a.settings, &b.settings);
    let mut differ = Vec::new();
    if sa.stress != sb.stress {
        differ.push("stress");
    }
    if sa.rt != sb.rt {
        differ.push("rt");
    }
    if sa.record != sb.record {
        differ.push("recorder");
    }
    if !differ.is_empty() {
        writeln!(out, "note: different settings: {}", differ.join(", "))?;
    }
    Ok(())
}

/// One run's figures for a row.
struct Entry {
    /// The row's main histogram.
    summary: Summary,
    /// One value per column of [`Table::counters`].
    counters: Vec<u64>,
    /// A second histogram shown under the first (a node's jitter).
    extra: Option<Summary>,
}

/// One row: both runs' figures, either of which may be missing.
struct Row {
    name: String,
    a: Option<Entry>,
    b: Option<Entry>,
    /// Lines printed under the row.
    notes: Vec<String>,
}

/// Column layout of one table.
struct Table<'a> {
    title: &'a str,
    /// Printed instead of a table without rows.
    empty: &'a str,
    quantiles: [&'a str; 4],
    counters: &'a [&'a str],
    /// Row label of [`Entry::extra`].
    extra_label: &'a str,
}

/// Width of the row labels (`B/A jitter`, `only in B`).
const LABEL: usize = 14;
/// Width of a quantile or ratio column.
const CELL: usize = 11;

impl Table<'_> {
    fn write(&self, rows: &[Row], out: &mut dyn Write) -> io::Result<()> {
        writeln!(out)?;
        writeln!(out, "{}", self.title)?;
        if rows.is_empty() {
            writeln!(out, "  ({})", self.empty)?;
            return Ok(());
        }
        let mut line = format!("{:LABEL$}", "");
        for q in self.quantiles {
            line.push_str(&format!("{q:>CELL$}"));
        }
        for c in self.counters {
            line.push_str(&format!("  {c:>w$}", w = counter_width(c)));
        }
        writeln!(out, "{}", line.trim_end())?;
        for row in rows {
            writeln!(out, "{}", sanitize(&row.name))?;
            match (&row.a, &row.b) {
                (Some(a), Some(b)) => {
                    self.figures(out, "  A", &a.summary, Some(&a.counters))?;
                    self.figures(out, "  B", &b.summary, Some(&b.counters))?;
                    self.ratios(out, "  B/A", &a.summary, &b.summary)?;
                    if a.extra.is_some() || b.extra.is_some() {
                        let label = self.extra_label;
                        match &a.extra {
                            Some(x) => self.figures(out, &format!("  A {label}"), x, None)?,
                            None => writeln!(out, "  A {label}: none")?,
                        }
                        match &b.extra {
                            Some(x) => self.figures(out, &format!("  B {label}"), x, None)?,
                            None => writeln!(out, "  B {label}: none")?,
                        }
                        if let (Some(xa), Some(xb)) = (&a.extra, &b.extra) {
                            self.ratios(out, &format!("  B/A {label}"), xa, xb)?;
                        }
                    }
                }
                (Some(only), None) | (None, Some(only)) => {
                    let tag = if row.a.is_some() { "A" } else { "B" };
                    self.figures(
                        out,
                        &format!("  only in {tag}"),
                        &only.summary,
                        Some(&only.counters),
                    )?;
                    if let Some(x) = &only.extra {
                        self.figures(out, &format!("  {}", self.extra_label), x, None)?;
                    }
                }
                (None, None) => {}
            }
            for note in &row.notes {
                writeln!(out, "  {}", sanitize(note))?;
            }
        }
        Ok(())
    }

    /// One run's quantiles and counters.
    fn figures(
        &self,
        out: &mut dyn Write,
        label: &str,
        s: &Summary,
        counters: Option<&[u64]>,
    ) -> io::Result<()> {
        let mut line = format!("{label:LABEL$}");
        for v in quantiles(s) {
            // An empty histogram's zeros are not measurements.
            let text = if s.count == 0 {
                "-".to_owned()
            } else {
                format_ns(v as f64)
            };
            line.push_str(&format!("{text:>CELL$}"));
        }
        for (name, value) in self.counters.iter().zip(counters.unwrap_or(&[])) {
            line.push_str(&format!("  {value:>w$}", w = counter_width(name)));
        }
        writeln!(out, "{}", line.trim_end())
    }

    /// B/A for each quantile.
    fn ratios(&self, out: &mut dyn Write, label: &str, a: &Summary, b: &Summary) -> io::Result<()> {
        let mut line = format!("{label:LABEL$}");
        for (va, vb) in quantiles(a).into_iter().zip(quantiles(b)) {
            let text = if a.count == 0 || b.count == 0 {
                "-".to_owned()
            } else {
                ratio(va, vb)
            };
            line.push_str(&format!("{text:>CELL$}"));
        }
        writeln!(out, "{}", line.trim_end())
    }
}

fn quantiles(s: &Summary) -> [u64; 4] {
    [s.p50, s.p99, s.p999, s.max]
}

fn counter_width(name: &str) -> usize {
    name.chars().count().max(8)
}

/// `b / a` as `1.23x`; `-` where it has no meaning (a zero A).
fn ratio(a: u64, b: u64) -> String {
    if a == 0 {
        return "-".to_owned();
    }
    let r = b as f64 / a as f64;
    if r < 9.995 {
        format!("{r:.2}x")
    } else if r < 99.95 {
        format!("{r:.1}x")
    } else {
        format!("{r:.0}x")
    }
}

/// `A 3, B 0`, with `-` for a run without the row.
fn side_by_side<T: std::fmt::Display>((a, b): (Option<T>, Option<T>)) -> String {
    let cell = |v: Option<T>| v.map_or_else(|| "-".to_owned(), |v| v.to_string());
    format!("A {}, B {}", cell(a), cell(b))
}

/// Pairs the items of `a` and `b` with equal keys, in A's order, then B's unmatched items in
/// B's order. A key repeated in a run pairs its occurrences in order.
fn pair<'a, T, K: PartialEq>(
    a: &'a [T],
    b: &'a [T],
    key: impl Fn(&T) -> K,
) -> Vec<(K, Option<&'a T>, Option<&'a T>)> {
    let mut used = vec![false; b.len()];
    let mut rows = Vec::with_capacity(a.len().max(b.len()));
    for item in a {
        let k = key(item);
        let found = b
            .iter()
            .enumerate()
            .position(|(i, other)| !used[i] && key(other) == k);
        if let Some(i) = found {
            used[i] = true;
        }
        rows.push((k, Some(item), found.map(|i| &b[i])));
    }
    for (item, used) in b.iter().zip(used) {
        if !used {
            rows.push((key(item), None, Some(item)));
        }
    }
    rows
}

/// Names come from graph files and host data: control characters would let them move the
/// cursor or recolour the terminal.
fn sanitize(text: &str) -> String {
    text.chars()
        .map(|c| if c.is_control() { '?' } else { c })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::bench_graph::report::{
        Baseline, EdgeReport, Hist, NodeReport, PathReport, TimelinePoint,
    };
    use dexflow_runtime::histogram::Histogram;

    /// A histogram of `values`, as a report holds it.
    pub(crate) fn hist(values: &[u64]) -> Hist {
        let mut h = Histogram::new();
        for v in values {
            h.record(*v);
        }
        Hist::of(&h)
    }

    /// `n` values spread around `center` ns, with a tail to ten times it.
    pub(crate) fn spread(center: u64, n: u64) -> Hist {
        let values: Vec<u64> = (0..n)
            .map(|i| {
                let tail = if i % 50 == 0 { 9 * center } else { 0 };
                center / 2 + (i * 7919 % 100) * center / 100 + tail
            })
            .collect();
        hist(&values)
    }

    fn node(name: &str, rate_hz: Option<f64>, step: Hist, misses: u64) -> NodeReport {
        let periodic = rate_hz.is_some();
        NodeReport {
            name: name.to_owned(),
            operator: "test.op".to_owned(),
            rate_hz,
            deadline_ms: rate_hz.map(|hz| 1000.0 / hz),
            rt_asked: true,
            rt_applied: Some(true),
            steps: 1000,
            skipped_ticks: 2,
            misses,
            held: 0,
            step_errors: 0,
            restarts: 0,
            run_steps: 1200,
            run_skipped_ticks: 2,
            run_misses: misses,
            step_ns: step,
            jitter_ns: periodic.then(|| spread(20_000, 1000)),
            timeline: (1..=6u32)
                .map(|i| TimelinePoint {
                    t_s: f64::from(i) * 0.5,
                    steps: 50,
                    misses: if periodic && i == 3 { misses } else { 0 },
                    jitter_p99_ns: if periodic {
                        20_000 + u64::from(i) * 1000
                    } else {
                        0
                    },
                    jitter_max_ns: if periodic {
                        80_000 + u64::from(i) * 5000
                    } else {
                        0
                    },
                    step_max_ns: 100_000,
                })
                .collect(),
            rss_kib: None,
        }
    }

    fn edge(from: &str, to: &str, latency: Hist) -> EdgeReport {
        EdgeReport {
            from: from.to_owned(),
            to: to.to_owned(),
            type_name: "dexflow.Image.v1".to_owned(),
            payload_bytes: 921_600,
            sampled: false,
            received: latency.summary.count,
            dropped: 1,
            superseded: 0,
            deadline_misses: 0,
            latency_ns: latency,
            vs_raw_iceoryx2: Some(1.8),
            vs_unix_socket: Some(0.2),
        }
    }

    /// A small but complete report: two periodic nodes and one event-driven, two edges, one
    /// path and one baseline size.
    pub(crate) fn sample_report() -> Report {
        Report {
            format: report::FORMAT.to_owned(),
            graph: "capture <test> & co".to_owned(),
            graph_file: "graphs/capture.yaml".to_owned(),
            started_utc: "2025-01-02T03:04:05Z".to_owned(),
            machine: Machine {
                hostname: "bench-host".to_owned(),
                cpu_model: "Test CPU @ 3.0GHz".to_owned(),
                cpus: 2,
                kernel: "6.8.0-rt #1 SMP PREEMPT_RT".to_owned(),
                preempt_rt: true,
            },
            settings: Settings {
                duration_s: 3.0,
                warmup_s: 1.0,
                stress: Some("cpu".to_owned()),
                rt: "on".to_owned(),
                record: false,
                baseline_samples: 1000,
            },
            window_s: 3.0,
            nodes: vec![
                node("camera", Some(60.0), spread(300_000, 180), 3),
                node("detector", None, spread(2_000_000, 180), 0),
                node("control", Some(500.0), spread(40_000, 1500), 0),
            ],
            edges: vec![
                edge("camera/image", "detector/image", spread(60_000, 180)),
                edge("detector/boxes", "control/boxes", spread(30_000, 180)),
            ],
            streams: Vec::new(),
            paths: vec![PathReport {
                name: "camera -> detector -> control (control/command)".to_owned(),
                source: "camera".to_owned(),
                sink: "control/command".to_owned(),
                nodes: vec![
                    "camera".to_owned(),
                    "detector".to_owned(),
                    "control".to_owned(),
                ],
                latency_ns: spread(3_000_000, 180),
            }],
            baselines: vec![Baseline {
                payload_bytes: 921_600,
                raw_iceoryx2_ns: spread(15_000, 1000),
                unix_socket_ns: spread(400_000, 1000),
            }],
            recorder_drops: Vec::new(),
            recorder_rss_kib: None,
            notes: vec!["rt: SCHED_FIFO refused for camera".to_owned()],
        }
    }

    fn run(a: &Report, b: &Report) -> String {
        let mut out = Vec::new();
        compare(a, b, "a.json", "b.json", &mut out).expect("writing to a Vec");
        String::from_utf8(out).expect("UTF-8 output")
    }

    /// The row named `name` (a node's rate may follow it) and its indented lines.
    fn row<'t>(text: &'t str, name: &str) -> Vec<&'t str> {
        let suffixed = format!("{name}  (");
        let mut lines = text
            .lines()
            .skip_while(|l| *l != name && !l.starts_with(&suffixed));
        let first = lines
            .next()
            .unwrap_or_else(|| panic!("no row {name:?} in\n{text}"));
        let mut rows = vec![first];
        rows.extend(lines.take_while(|l| l.starts_with("  ")));
        rows
    }

    #[test]
    fn format_ns_is_human() {
        assert_eq!(format_ns(95.0), "95 ns");
        assert_eq!(format_ns(0.0), "0 ns");
        assert_eq!(format_ns(812_000.0), "812 µs");
        assert_eq!(format_ns(12_300_000.0), "12.3 ms");
        assert_eq!(format_ns(1_000_000.0), "1 ms");
        assert_eq!(format_ns(1_500.0), "1.5 µs");
        // Rounding that would print "1000 µs" moves up a unit.
        assert_eq!(format_ns(999_960.0), "1 ms");
        assert_eq!(format_ns(999.7), "1 µs");
        assert_eq!(format_ns(2.5e9), "2.5 s");
        assert_eq!(format_ns(3.6e12), "3600 s");
        assert_eq!(format_ns(-2_000.0), "-2 µs");
        assert_eq!(format_ns(f64::NAN), "n/a");
        assert_eq!(format_ns(f64::INFINITY), "n/a");
    }

    #[test]
    fn format_bytes_is_binary() {
        assert_eq!(format_bytes(64), "64 B");
        assert_eq!(format_bytes(1536), "1.5 KiB");
        assert_eq!(format_bytes(921_600), "900 KiB");
        assert_eq!(format_bytes(8 << 20), "8 MiB");
        assert_eq!(format_bytes(u64::MAX), "16777216 TiB");
    }

    #[test]
    fn ratio_is_b_over_a() {
        let mut a = sample_report();
        let mut b = sample_report();
        a.paths[0].latency_ns = hist(&[100_000]);
        b.paths[0].latency_ns = hist(&[150_000]);
        let text = run(&a, &b);
        let lines = row(&text, "camera -> detector -> control (control/command)");
        assert!(
            lines[1].starts_with("  A") && lines[1].contains("100 µs"),
            "{text}"
        );
        assert!(
            lines[2].starts_with("  B") && lines[2].contains("150 µs"),
            "{text}"
        );
        assert!(
            lines[3].starts_with("  B/A") && lines[3].contains("1.50x"),
            "{text}"
        );
        // Every quantile of a single sample is that sample.
        assert_eq!(lines[3].matches("1.50x").count(), 4, "{text}");
    }

    #[test]
    fn rows_are_matched_by_key_not_position() {
        let a = sample_report();
        let mut b = sample_report();
        b.edges.reverse();
        b.nodes.reverse();
        if let Some(e) = b.edges.iter_mut().find(|e| e.from == "camera/image") {
            e.latency_ns = hist(&[60_000]);
        }
        let text = run(&a, &b);
        assert!(!text.contains("only in"), "{text}");
        assert!(!text.contains("warning"), "{text}");
        let lines = row(&text, "camera/image -> detector/image");
        assert!(lines[3].starts_with("  B/A"), "{text}");
        // Identical data on the other edge: every ratio is 1.
        let lines = row(&text, "detector/boxes -> control/boxes");
        assert_eq!(lines[3].matches("1.00x").count(), 4, "{text}");
        // Periodic nodes show their jitter side by side as well.
        let lines = row(&text, "camera");
        assert!(lines[0].ends_with("(60 Hz)"), "{text}");
        assert!(
            lines.iter().any(|l| l.starts_with("  B/A jitter")),
            "{text}"
        );
        // Counters are printed for each run: 3 misses and 2 skipped ticks in both.
        assert!(lines[1].split_whitespace().any(|w| w == "3"), "{text}");
    }

    #[test]
    fn unmatched_rows_are_listed() {
        let a = sample_report();
        let mut b = sample_report();
        b.nodes.retain(|n| n.name != "detector");
        b.edges[1].to = "planner/boxes".to_owned();
        b.paths[0].name = "camera -> planner (planner/plan)".to_owned();
        let text = run(&a, &b);
        let only = |name: &str, tag: &str| {
            let lines = row(&text, name);
            assert!(
                lines
                    .iter()
                    .any(|l| l.starts_with(&format!("  only in {tag}"))),
                "{name} should be only in {tag}:\n{text}"
            );
        };
        only("detector", "A");
        only("detector/boxes -> control/boxes", "A");
        only("detector/boxes -> planner/boxes", "B");
        only("camera -> detector -> control (control/command)", "A");
        only("camera -> planner (planner/plan)", "B");
        // Matched rows are not.
        let lines = row(&text, "camera/image -> detector/image");
        assert!(!lines.iter().any(|l| l.contains("only in")), "{text}");
    }

    #[test]
    fn header_warns_about_different_graphs_and_machines() {
        let a = sample_report();
        let mut b = sample_report();
        assert!(!run(&a, &b).contains("warning"));
        b.graph = "other".to_owned();
        b.machine.kernel = "6.9.0".to_owned();
        let text = run(&a, &b);
        assert!(text.contains("warning: different graphs"), "{text}");
        assert!(
            text.contains("warning: different machines (kernel differ)"),
            "{text}"
        );
        assert!(text.starts_with("A  a.json"), "{text}");
        assert!(text.contains("B  b.json"), "{text}");
    }

    #[test]
    fn empty_histograms_give_no_ratio_and_no_nan() {
        let mut a = sample_report();
        let b = sample_report();
        a.paths[0].latency_ns = hist(&[]);
        a.nodes.clear();
        let text = run(&a, &b);
        assert!(!text.contains("NaN") && !text.contains("inf"), "{text}");
        let lines = row(&text, "camera -> detector -> control (control/command)");
        assert!(
            lines[3].split_whitespace().skip(1).all(|w| w == "-"),
            "{text}"
        );
    }

    fn temp_file(name: &str, contents: &str) -> std::path::PathBuf {
        let path = std::env::temp_dir().join(format!(
            "dexflow-compare-{}-{name}.json",
            std::process::id()
        ));
        std::fs::write(&path, contents).expect("writing a temporary file");
        path
    }

    #[test]
    fn load_reads_a_report_back() {
        let r = sample_report();
        let path = temp_file("good", &serde_json::to_string(&r).expect("serialising"));
        let loaded = load(&path);
        std::fs::remove_file(&path).ok();
        assert_eq!(loaded.expect("a valid report"), r);
    }

    #[test]
    fn load_refuses_another_format() {
        let mut r = sample_report();
        r.format = "dexflow.bench.graph.v0".to_owned();
        let path = temp_file("wrong", &serde_json::to_string(&r).expect("serialising"));
        let err = load(&path).expect_err("a wrong format must be refused");
        let missing = temp_file("missing", r#"{"graph": "x"}"#);
        let err_missing = load(&missing).expect_err("no format must be refused");
        std::fs::remove_file(&path).ok();
        std::fs::remove_file(&missing).ok();
        let msg = format!("{err:#}");
        assert!(msg.contains(&path.display().to_string()), "{msg}");
        assert!(msg.contains("dexflow.bench.graph.v0"), "{msg}");
        assert!(msg.contains(report::FORMAT), "{msg}");
        let msg = format!("{err_missing:#}");
        assert!(msg.contains("no format field"), "{msg}");
    }
}
