//! A graph benchmark report as one standalone SVG picture: what ran where, end-to-end and
//! per-edge latency distributions (beside the transport baselines), per-node step time and
//! jitter, and each periodic node's jitter over the window.
//!
//! Latency distributions are drawn HDR style: x is the latency on a log scale, y the percentile
//! on a `-log10(1 - q)` scale, so p50, p90, p99 and p99.9 are evenly spaced and the tail, which
//! is what a real-time graph is judged by, gets most of the height.
//!
//! Every coordinate goes through [`N`], which writes non-finite values as 0: whatever the
//! report holds, the picture never contains `NaN` (which viewers reject outright).

use std::fmt::{self, Write as _};

use super::compare::{describe_machine, describe_settings, format_bytes, format_ns};
use super::report::{Hist, NodeReport, Report};

/// Width of the picture.
const WIDTH: f64 = 1100.0;
/// Outer margin.
const PAD: f64 = 20.0;
/// Plot area of the distribution panels: room on the left for the percentile labels.
const PLOT_LEFT: f64 = 90.0;
const PLOT_RIGHT: f64 = WIDTH - 30.0;
/// Height of a distribution plot.
const CDF_HEIGHT: f64 = 300.0;
/// Height of one node's jitter timeline.
const TIMELINE_HEIGHT: f64 = 110.0;
/// Line height of legends and notes.
const LINE: f64 = 16.0;
/// Longest label drawn (SVG cannot wrap or clip text by itself).
const MAX_LABEL: usize = 170;

/// Curve colours, chosen to stay apart from each other and from the grey baselines.
const PALETTE: [&str; 10] = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
    "#bcbd22", "#393b79",
];
/// Baseline shades, one per payload size.
const GREYS: [&str; 4] = ["#444444", "#7a7a7a", "#a0a0a0", "#5a5a8a"];

const STYLE: &str = "text{font-family:Helvetica,Arial,sans-serif;font-size:12px;fill:#222}\
.title{font-size:20px;font-weight:bold}\
.h{font-size:15px;font-weight:bold}\
.sub{fill:#555}\
.small{font-size:10.5px;fill:#555}\
.name{font-weight:bold}\
.warn{fill:#c00000}\
.grid{stroke:#e6e6e6;stroke-width:1}\
.major{stroke:#cfcfcf;stroke-width:1}\
.frame{fill:none;stroke:#888;stroke-width:1}\
.cdf,.baseline,.tl{fill:none;stroke-width:1.8;stroke-linejoin:round}";

/// The report as a standalone SVG document, about 1100 px wide and as tall as it needs.
pub fn render(r: &Report) -> String {
    let mut c = Canvas::default();
    let mut y = PAD;
    y = title(&mut c, r, y);
    y = end_to_end(&mut c, r, y);
    y = edges(&mut c, r, y);
    y = nodes(&mut c, r, y);
    y = timelines(&mut c, r, y);
    let height = y + PAD;
    let mut doc = String::with_capacity(c.body.len() + 1024);
    let _ = writeln!(
        doc,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
         viewBox=\"0 0 {w} {h}\">",
        w = N(WIDTH),
        h = N(height)
    );
    let _ = writeln!(
        doc,
        "<title>{}</title>",
        esc(&format!("dexflow bench {}", r.graph))
    );
    let _ = writeln!(doc, "<style>{STYLE}</style>");
    let _ = writeln!(
        doc,
        "<rect x=\"0\" y=\"0\" width=\"{}\" height=\"{}\" fill=\"#ffffff\"/>",
        N(WIDTH),
        N(height)
    );
    doc.push_str(&c.body);
    doc.push_str("</svg>\n");
    doc
}

/// A coordinate or length, written with one decimal; non-finite values are written as 0.
struct N(f64);

impl fmt::Display for N {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.0.is_finite() {
            write!(f, "{:.1}", self.0)
        } else {
            f.write_str("0")
        }
    }
}

/// `text` escaped for XML character data and attribute values. Characters XML 1.0 forbids
/// (most control characters) become U+FFFD, since no escape can represent them.
fn esc(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for ch in text.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            '\t' | '\n' | '\r' => out.push(' '),
            c if c < ' ' || c == '\u{fffe}' || c == '\u{ffff}' => out.push('\u{fffd}'),
            c => out.push(c),
        }
    }
    out
}

/// `text`, cut to `max` characters with an ellipsis.
fn clip(text: &str, max: usize) -> String {
    if text.chars().count() <= max {
        text.to_owned()
    } else {
        let mut cut: String = text.chars().take(max.saturating_sub(1)).collect();
        cut.push('…');
        cut
    }
}

/// The document body being built.
#[derive(Default)]
struct Canvas {
    body: String,
}

impl Canvas {
    /// Appends one element (writing into a `String` cannot fail).
    fn put(&mut self, element: fmt::Arguments<'_>) {
        let _ = self.body.write_fmt(element);
        self.body.push('\n');
    }

    /// A text element; `attrs` are extra attributes (class, anchor) written as given.
    fn text(&mut self, x: f64, y: f64, attrs: &str, text: &str) {
        self.put(format_args!(
            "<text x=\"{}\" y=\"{}\" {attrs}>{}</text>",
            N(x),
            N(y),
            esc(&clip(text, MAX_LABEL))
        ));
    }

    fn line(&mut self, (x1, y1): (f64, f64), (x2, y2): (f64, f64), attrs: &str) {
        self.put(format_args!(
            "<line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" {attrs}/>",
            N(x1),
            N(y1),
            N(x2),
            N(y2)
        ));
    }

    /// A polyline through `points` (pixels) with a tooltip; repeated pixels are left out.
    fn polyline(&mut self, points: &[(f64, f64)], attrs: &str, tooltip: &str) {
        let mut list = String::with_capacity(points.len() * 12);
        let mut last = String::new();
        for &(x, y) in points {
            let point = format!("{},{}", N(x), N(y));
            if point != last {
                if !list.is_empty() {
                    list.push(' ');
                }
                list.push_str(&point);
                last = point;
            }
        }
        self.put(format_args!(
            "<polyline {attrs} points=\"{list}\"><title>{}</title></polyline>",
            esc(tooltip)
        ));
    }

    /// A panel heading with a one-line explanation; returns where the panel's content starts.
    fn heading(&mut self, y: f64, title: &str, subtitle: &str) -> f64 {
        self.line((PAD, y), (WIDTH - PAD, y), "stroke=\"#bbbbbb\"");
        self.text(PAD, y + 22.0, "class=\"h\"", title);
        self.text(PAD, y + 40.0, "class=\"small\"", subtitle);
        y + 56.0
    }

    /// A one-line note standing for an empty section.
    fn note(&mut self, y: f64, text: &str) -> f64 {
        self.text(PAD + 10.0, y + 12.0, "class=\"sub\"", text);
        y + 12.0 + LINE
    }
}

/// A log-scale axis from `lo` to `hi` (whole decades, at least 1) onto pixels `p0` to `p1`.
struct LogAxis {
    lo: f64,
    hi: f64,
    p0: f64,
    p1: f64,
}

impl LogAxis {
    /// An axis covering `min..=max`, widened to whole decades. Values below 1 (0 ns) are drawn
    /// at 1: a log axis has no zero, and nothing in a latency report is faster than 1 ns.
    fn new(min: f64, max: f64, p0: f64, p1: f64) -> Self {
        let min = if min.is_finite() { min.max(1.0) } else { 1.0 };
        let max = if max.is_finite() { max.max(min) } else { min };
        // The epsilons keep an exact power of ten (1000 ns) from rounding a decade out.
        let lo = 10f64.powi((min.log10() + 1e-9).floor() as i32);
        let mut hi = 10f64.powi((max.log10() - 1e-9).ceil() as i32);
        if hi <= lo {
            hi = lo * 10.0;
        }
        Self { lo, hi, p0, p1 }
    }

    fn px(&self, value: f64) -> f64 {
        let v = if value.is_finite() {
            value.clamp(self.lo, self.hi)
        } else {
            self.lo
        };
        let span = (self.hi / self.lo).log10();
        self.p0 + (v / self.lo).log10() / span * (self.p1 - self.p0)
    }

    /// Vertical grid lines from `top` to `bottom` at the ticks, labelled at height `label_y`.
    fn grid(&self, c: &mut Canvas, top: f64, bottom: f64, label_y: f64) {
        for (value, major) in self.ticks() {
            let px = self.px(value);
            let class = if major {
                "class=\"major\""
            } else {
                "class=\"grid\""
            };
            c.line((px, top), (px, bottom), class);
            if major || self.decades() <= 2.0 {
                c.text(
                    px,
                    label_y,
                    "class=\"small\" text-anchor=\"middle\"",
                    &format_ns(value),
                );
            }
        }
    }

    fn decades(&self) -> f64 {
        (self.hi / self.lo).log10().round()
    }

    /// Ticks as `(value, major)`: every decade, and 2 and 5 times it.
    fn ticks(&self) -> Vec<(f64, bool)> {
        let mut ticks = Vec::new();
        let mut decade = self.lo;
        // Bounded loop: an axis of u64 nanoseconds spans at most 20 decades.
        for _ in 0..32 {
            if decade > self.hi * 1.000_001 {
                break;
            }
            ticks.push((decade, true));
            for m in [2.0, 5.0] {
                if decade * m < self.hi * 0.999_999 {
                    ticks.push((decade * m, false));
                }
            }
            decade *= 10.0;
        }
        ticks
    }
}

/// Title block: graph, machine, settings, date, and the run's notes.
fn title(c: &mut Canvas, r: &Report, y: f64) -> f64 {
    let mut y = y + 20.0;
    c.text(
        PAD,
        y,
        "class=\"title\"",
        &format!("dexflow bench: {}", r.graph),
    );
    y += 22.0;
    c.text(
        PAD,
        y,
        "class=\"sub\"",
        &format!(
            "{} · started {} UTC",
            r.graph_file,
            r.started_utc.trim_end_matches('Z')
        ),
    );
    y += LINE + 2.0;
    c.text(
        PAD,
        y,
        "",
        &format!("machine: {}", describe_machine(&r.machine)),
    );
    y += LINE;
    c.text(
        PAD,
        y,
        "",
        &format!("settings: {}", describe_settings(&r.settings, r.window_s)),
    );
    y += LINE;
    const MAX_NOTES: usize = 12;
    for note in r.notes.iter().take(MAX_NOTES) {
        c.text(PAD, y, "class=\"warn\"", &format!("note: {note}"));
        y += LINE;
    }
    if r.notes.len() > MAX_NOTES {
        c.text(
            PAD,
            y,
            "class=\"warn\"",
            &format!(
                "… and {} more notes in the JSON report",
                r.notes.len() - MAX_NOTES
            ),
        );
        y += LINE;
    }
    let drops: Vec<String> = r
        .recorder_drops
        .iter()
        .filter(|(_, n)| *n > 0)
        .map(|(s, n)| format!("{s} {n}"))
        .collect();
    if !drops.is_empty() {
        c.text(
            PAD,
            y,
            "class=\"warn\"",
            &format!("recorder drops: {}", drops.join(" · ")),
        );
        y += LINE;
    }
    y + 10.0
}

/// One distribution to draw.
struct Curve {
    label: String,
    detail: String,
    color: &'static str,
    /// `stroke-dasharray`, for the baselines.
    dash: Option<&'static str>,
    /// `cdf` or `baseline` (tests count them).
    class: &'static str,
    /// `(ns, q)`: a fraction `q` of the samples took at most `ns`.
    points: Vec<(f64, f64)>,
    /// Samples behind the curve.
    total: f64,
}

impl Curve {
    fn new(label: String, extra: &str, hist: &Hist, color: &'static str) -> Self {
        let (points, total) = cdf(hist);
        let s = &hist.summary;
        let mut detail = if total > 0.0 {
            format!(
                "p50 {} · p99 {} · max {} · {} sample{}",
                format_ns(s.p50 as f64),
                format_ns(s.p99 as f64),
                format_ns(s.max as f64),
                s.count,
                if s.count == 1 { "" } else { "s" }
            )
        } else {
            "no samples".to_owned()
        };
        if !extra.is_empty() {
            detail.push_str(" · ");
            detail.push_str(extra);
        }
        Self {
            label,
            detail,
            color,
            dash: None,
            class: "cdf",
            points,
            total,
        }
    }
}

/// The cumulative distribution of a histogram at each bucket's upper end, starting from 0 at
/// the lowest value, and the number of samples. Empty for an empty histogram.
fn cdf(h: &Hist) -> (Vec<(f64, f64)>, f64) {
    let total: f64 = h.buckets.iter().map(|b| b[2] as f64).sum();
    let Some(first) = h.buckets.first() else {
        return (Vec::new(), 0.0);
    };
    if total <= 0.0 || !total.is_finite() {
        return (Vec::new(), 0.0);
    }
    let s = &h.summary;
    // Bucket ends are up to 1/64 off the values; the exact extremes are known, so the curve
    // starts at the minimum and ends at the maximum (when the summary is consistent at all).
    let exact = |v: u64| {
        if s.count > 0 && s.min <= s.max {
            v.clamp(s.min, s.max)
        } else {
            v
        }
    };
    let mut points = Vec::with_capacity(h.buckets.len() + 1);
    points.push((exact(first[0]) as f64, 0.0));
    let mut seen = 0.0;
    for [_, high, count] in &h.buckets {
        seen += *count as f64;
        points.push((exact(*high) as f64, (seen / total).min(1.0)));
    }
    (points, total)
}

/// `"90%"`, `"99%"`, `"99.9%"` for 1, 2, 3 nines.
fn nines_label(nines: usize) -> String {
    match nines {
        0 => "0%".to_owned(),
        1 => "90%".to_owned(),
        2 => "99%".to_owned(),
        n => format!("99.{}%", "9".repeat(n - 2)),
    }
}

/// A titled distribution panel: percentile against log latency, a curve each, and a legend.
fn cdf_panel(
    c: &mut Canvas,
    y: f64,
    (title, subtitle): (&str, &str),
    curves: &[Curve],
    empty: &str,
) -> f64 {
    let mut y = c.heading(y, title, subtitle);
    if curves.is_empty() {
        return c.note(y, empty);
    }
    let drawn: Vec<&Curve> = curves.iter().filter(|k| !k.points.is_empty()).collect();
    if drawn.is_empty() {
        y = c.note(y, "no samples in the window");
    } else {
        let (mut min, mut max) = (f64::INFINITY, 0f64);
        for &(ns, _) in drawn.iter().flat_map(|k| k.points.iter()) {
            min = min.min(ns);
            max = max.max(ns);
        }
        let x = LogAxis::new(min, max, PLOT_LEFT, PLOT_RIGHT);
        // As many nines as the largest sample count resolves: beyond 1/count the curve only
        // has its maximum left to show.
        let most = drawn.iter().map(|k| k.total).fold(1.0, f64::max);
        let nines = (most.log10().ceil() as usize).clamp(2, 6);
        let (top, bottom) = (y + 8.0, y + 8.0 + CDF_HEIGHT);
        let qy = |q: f64| {
            let level = if q >= 1.0 || !q.is_finite() {
                nines as f64
            } else {
                (-(1.0 - q.max(0.0)).log10()).min(nines as f64)
            };
            bottom - level / nines as f64 * (bottom - top)
        };

        x.grid(c, top, bottom, bottom + 15.0);
        let mut levels: Vec<(f64, String)> = vec![(0.5, "50%".to_owned())];
        levels.extend((0..=nines).map(|n| (1.0 - 10f64.powi(-(n as i32)), nines_label(n))));
        for (q, label) in levels {
            let py = qy(q);
            c.line((PLOT_LEFT, py), (PLOT_RIGHT, py), "class=\"major\"");
            c.text(
                PLOT_LEFT - 6.0,
                py + 4.0,
                "class=\"small\" text-anchor=\"end\"",
                &label,
            );
        }
        c.put(format_args!(
            "<rect class=\"frame\" x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\"/>",
            N(PLOT_LEFT),
            N(top),
            N(PLOT_RIGHT - PLOT_LEFT),
            N(bottom - top)
        ));
        c.text(
            (PLOT_LEFT + PLOT_RIGHT) / 2.0,
            bottom + 32.0,
            "class=\"sub\" text-anchor=\"middle\"",
            "latency (log scale)",
        );
        let mid = (top + bottom) / 2.0;
        c.put(format_args!(
            "<text x=\"{x}\" y=\"{y}\" class=\"sub\" text-anchor=\"middle\" \
             transform=\"rotate(-90 {x} {y})\">percentile (top edge: max)</text>",
            x = N(PAD + 8.0),
            y = N(mid)
        ));

        for k in &drawn {
            let pixels: Vec<(f64, f64)> =
                k.points.iter().map(|&(ns, q)| (x.px(ns), qy(q))).collect();
            let dash = k
                .dash
                .map(|d| format!(" stroke-dasharray=\"{d}\""))
                .unwrap_or_default();
            c.polyline(
                &pixels,
                &format!("class=\"{}\" stroke=\"{}\"{dash}", k.class, k.color),
                &format!("{}: {}", k.label, k.detail),
            );
        }
        y = bottom + 44.0;
    }

    // The graph's own curves head the legend; the baselines, drawn under them, follow.
    let legend = curves
        .iter()
        .filter(|k| k.class != "baseline")
        .chain(curves.iter().filter(|k| k.class == "baseline"));
    for k in legend {
        let dash = k
            .dash
            .map(|d| format!(" stroke-dasharray=\"{d}\""))
            .unwrap_or_default();
        c.line(
            (PLOT_LEFT, y - 4.0),
            (PLOT_LEFT + 30.0, y - 4.0),
            &format!("stroke=\"{}\" stroke-width=\"2.5\"{dash}", k.color),
        );
        c.put(format_args!(
            "<text x=\"{}\" y=\"{}\"><tspan class=\"name\">{}</tspan><tspan class=\"sub\" dx=\"10\">{}</tspan></text>",
            N(PLOT_LEFT + 38.0),
            N(y),
            esc(&clip(&k.label, 70)),
            // About 150 characters fit beside the swatch; the name gets first claim on them.
            esc(&clip(&k.detail, 150usize.saturating_sub(k.label.chars().count()).max(40)))
        ));
        y += LINE;
    }
    y + 10.0
}

fn end_to_end(c: &mut Canvas, r: &Report, y: f64) -> f64 {
    let curves: Vec<Curve> = r
        .paths
        .iter()
        .enumerate()
        .map(|(i, p)| {
            Curve::new(
                p.name.clone(),
                "",
                &p.latency_ns,
                PALETTE[i % PALETTE.len()],
            )
        })
        .collect();
    cdf_panel(
        c,
        y,
        (
            "End to end",
            "capture at a path's source to publish at its end, per path",
        ),
        &curves,
        "no paths: no sample carried an origin from another node",
    )
}

fn edges(c: &mut Canvas, r: &Report, y: f64) -> f64 {
    let mut curves: Vec<Curve> = Vec::new();
    // Baselines first, so that the graph's own curves are drawn over them.
    // Only the sizes of edges that are compared with them: the others would only add lines.
    let compared = |bytes: u64| {
        r.edges
            .iter()
            .any(|e| !e.sampled && e.payload_bytes == bytes)
    };
    let shown = r.baselines.iter().filter(|b| compared(b.payload_bytes));
    for (i, b) in shown.enumerate() {
        let grey = GREYS[i % GREYS.len()];
        let size = format_bytes(b.payload_bytes);
        for (name, hist, dash) in [
            ("raw iceoryx2", &b.raw_iceoryx2_ns, "8 4"),
            ("Unix socket", &b.unix_socket_ns, "2 3"),
        ] {
            let mut k = Curve::new(format!("{name}, {size}"), "baseline", hist, grey);
            k.dash = Some(dash);
            k.class = "baseline";
            curves.push(k);
        }
    }
    for (i, e) in r.edges.iter().enumerate() {
        let mut extra = vec![format_bytes(e.payload_bytes)];
        if e.sampled {
            extra.push("sampled: includes the wait for the consumer's step".to_owned());
        } else {
            let times = |name: &str, v: Option<f64>| {
                v.filter(|v| v.is_finite())
                    .map(|v| format!("{v:.1}× {name}"))
            };
            extra.extend(times("raw iceoryx2", e.vs_raw_iceoryx2));
            extra.extend(times("Unix socket", e.vs_unix_socket));
        }
        if e.dropped > 0 {
            extra.push(format!("{} dropped", e.dropped));
        }
        curves.push(Curve::new(
            format!("{} -> {}", e.from, e.to),
            &extra.join(" · "),
            &e.latency_ns,
            PALETTE[i % PALETTE.len()],
        ));
    }
    if r.edges.is_empty() {
        // Baselines alone are no comparison; say so instead of plotting them.
        let y = c.heading(y, "Edges", "publish to receive, per edge");
        return c.note(y, "no edges in this graph");
    }
    cdf_panel(
        c,
        y,
        (
            "Edges",
            "publish to receive, per edge (from -> to); dashed: raw iceoryx2 and Unix-socket baselines at the graph's payload sizes",
        ),
        &curves,
        "no edges in this graph",
    )
}

/// Bar colours: step p50, p99, max (blues), then jitter p99, max (oranges).
const BAR_COLORS: [&str; 5] = ["#9ecae1", "#4292c6", "#08519c", "#fdae6b", "#e6550d"];
const BAR_NAMES: [&str; 5] = [
    "step p50",
    "step p99",
    "step max",
    "jitter p99",
    "jitter max",
];
/// Plot area of the node bars; the text column is to its right.
const NODE_LEFT: f64 = 230.0;
const NODE_RIGHT: f64 = 740.0;
const BAR: f64 = 7.0;
const BAR_STEP: f64 = 9.0;

/// A node's bar values, in [`BAR_NAMES`] order; jitter values only for periodic nodes.
fn bar_values(n: &NodeReport) -> Vec<u64> {
    let s = &n.step_ns.summary;
    let mut v = vec![s.p50, s.p99, s.max];
    if let Some(j) = &n.jitter_ns {
        v.extend([j.summary.p99, j.summary.max]);
    }
    v
}

fn nodes(c: &mut Canvas, r: &Report, y: f64) -> f64 {
    let mut y = c.heading(
        y,
        "Nodes",
        "step time p50 / p99 / max; for periodic nodes also jitter (lateness of wake-ups) p99 / max; log scale",
    );
    if r.nodes.is_empty() {
        return c.note(y, "no nodes");
    }
    for (i, (name, color)) in BAR_NAMES.iter().zip(BAR_COLORS).enumerate() {
        let x = NODE_LEFT + i as f64 * 100.0;
        c.put(format_args!(
            "<rect x=\"{}\" y=\"{}\" width=\"12\" height=\"{}\" fill=\"{color}\"/>",
            N(x),
            N(y),
            N(BAR)
        ));
        c.text(x + 16.0, y + 7.0, "class=\"small\"", name);
    }
    y += 34.0;

    let positive = r
        .nodes
        .iter()
        .flat_map(bar_values)
        .filter(|v| *v > 0)
        .map(|v| v as f64);
    let (min, max) = positive.fold((f64::INFINITY, 0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    // Nothing measured at all: any range will do, the bars are empty.
    let axis = if max > 0.0 {
        LogAxis::new(min, max, NODE_LEFT, NODE_RIGHT)
    } else {
        LogAxis::new(1e3, 1e6, NODE_LEFT, NODE_RIGHT)
    };

    let heights: Vec<f64> = r
        .nodes
        .iter()
        .map(|n| (bar_values(n).len() as f64 * BAR_STEP).max(3.0 * 14.0) + 12.0)
        .collect();
    let rows_height: f64 = heights.iter().sum();
    let (top, bottom) = (y, y + rows_height);
    axis.grid(c, top, bottom, top - 4.0);

    for (n, height) in r.nodes.iter().zip(heights) {
        c.line((PAD, y), (WIDTH - PAD, y), "class=\"grid\"");
        c.text(PAD, y + 15.0, "class=\"name\"", &clip(&n.name, 30));
        c.text(PAD, y + 29.0, "class=\"small\"", &clip(&n.operator, 36));
        let mut timing = Vec::new();
        if let Some(hz) = n.rate_hz.filter(|hz| hz.is_finite()) {
            timing.push(format!("{hz} Hz"));
        }
        if let Some(ms) = n.deadline_ms.filter(|ms| ms.is_finite()) {
            timing.push(format!("deadline {}", format_ns(ms * 1e6)));
        }
        if !timing.is_empty() {
            c.text(PAD, y + 43.0, "class=\"small\"", &timing.join(" · "));
        }

        for (i, v) in bar_values(n).into_iter().enumerate() {
            let by = y + 6.0 + i as f64 * BAR_STEP;
            // A zero is drawn as no bar: on a log axis it has no length.
            let width = if v == 0 {
                0.0
            } else {
                (axis.px(v as f64) - NODE_LEFT).max(1.0)
            };
            c.put(format_args!(
                "<rect class=\"bar\" x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"{}\"><title>{}</title></rect>",
                N(NODE_LEFT),
                N(by),
                N(width),
                N(BAR),
                BAR_COLORS[i % BAR_COLORS.len()],
                esc(&format!("{} {}: {}", n.name, BAR_NAMES[i % BAR_NAMES.len()], format_ns(v as f64)))
            ));
        }

        let tx = NODE_RIGHT + 15.0;
        let s = &n.step_ns.summary;
        let step = if s.count == 0 {
            "step: no steps in the window".to_owned()
        } else {
            format!(
                "step p50 {} · p99 {} · max {}",
                format_ns(s.p50 as f64),
                format_ns(s.p99 as f64),
                format_ns(s.max as f64)
            )
        };
        c.text(tx, y + 14.0, "class=\"small\"", &step);
        let mut line_y = y + 28.0;
        if let Some(j) = &n.jitter_ns {
            c.text(
                tx,
                line_y,
                "class=\"small\"",
                &format!(
                    "jitter p99 {} · max {}",
                    format_ns(j.summary.p99 as f64),
                    format_ns(j.summary.max as f64)
                ),
            );
            line_y += 14.0;
        }
        let mut counts = vec![
            format!("{} misses", n.misses),
            format!("{} skipped ticks", n.skipped_ticks),
            format!("{} steps", n.steps),
        ];
        for (count, what) in [
            (n.held, "held"),
            (n.step_errors, "errors"),
            (u64::from(n.restarts), "restarts"),
        ] {
            if count > 0 {
                counts.push(format!("{count} {what}"));
            }
        }
        if n.rt_applied == Some(false) {
            counts.push("RT settings refused".to_owned());
        }
        let bad = n.misses > 0
            || n.skipped_ticks > 0
            || n.step_errors > 0
            || n.restarts > 0
            || n.rt_applied == Some(false);
        let class = if bad {
            "class=\"small warn\""
        } else {
            "class=\"small\""
        };
        c.text(tx, line_y, class, &counts.join(" · "));
        y += height;
    }
    c.line((PAD, y), (WIDTH - PAD, y), "class=\"grid\"");
    y + 14.0
}

/// A round tick step for a linear axis of `span` with at most about `ticks` ticks.
fn nice_step(span: f64, ticks: f64) -> f64 {
    let raw = span / ticks;
    if !raw.is_finite() || raw <= 0.0 {
        return 1.0;
    }
    let magnitude = 10f64.powi(raw.log10().floor() as i32);
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * magnitude)
        .find(|step| *step >= raw)
        .unwrap_or(10.0 * magnitude)
}

fn timelines(c: &mut Canvas, r: &Report, y: f64) -> f64 {
    let mut y = c.heading(
        y,
        "Jitter timeline",
        "per periodic node: lateness of wake-ups per interval, p99 (solid) and max (faint), log scale; red ticks: deadline misses",
    );
    let periodic: Vec<&NodeReport> = r.nodes.iter().filter(|n| n.rate_hz.is_some()).collect();
    if periodic.is_empty() {
        return c.note(y, "no periodic nodes");
    }
    for (i, n) in periodic.into_iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let rate = n
            .rate_hz
            .filter(|hz| hz.is_finite())
            .map(|hz| format!(" · {hz} Hz"))
            .unwrap_or_default();
        c.text(
            PLOT_LEFT,
            y + 12.0,
            "class=\"name\"",
            &format!(
                "{}{rate} · {} misses · {} skipped ticks",
                clip(&n.name, 40),
                n.misses,
                n.skipped_ticks
            ),
        );
        y += 18.0;
        let points: Vec<_> = n.timeline.iter().filter(|p| p.t_s.is_finite()).collect();
        if points.is_empty() {
            y = c.note(y, "no timeline recorded");
            continue;
        }

        let (top, bottom) = (y, y + TIMELINE_HEIGHT);
        let t_max = points
            .iter()
            .map(|p| p.t_s)
            .chain([r.window_s].into_iter().filter(|w| w.is_finite()))
            .fold(0f64, f64::max);
        let t_max = if t_max > 0.0 { t_max } else { 1.0 };
        let tx = |t: f64| PLOT_LEFT + t.clamp(0.0, t_max) / t_max * (PLOT_RIGHT - PLOT_LEFT);

        let positive = points
            .iter()
            .flat_map(|p| [p.jitter_p99_ns, p.jitter_max_ns])
            .filter(|v| *v > 0)
            .map(|v| v as f64);
        let (min, max) = positive.fold((f64::INFINITY, 0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let axis = if max > 0.0 {
            LogAxis::new(min, max, bottom, top)
        } else {
            LogAxis::new(1e3, 1e6, bottom, top)
        };

        for (value, major) in axis.ticks() {
            let py = axis.px(value);
            let class = if major {
                "class=\"major\""
            } else {
                "class=\"grid\""
            };
            c.line((PLOT_LEFT, py), (PLOT_RIGHT, py), class);
            if major {
                c.text(
                    PLOT_LEFT - 6.0,
                    py + 4.0,
                    "class=\"small\" text-anchor=\"end\"",
                    &format_ns(value),
                );
            }
        }
        let step = nice_step(t_max, 10.0);
        for k in 0..=50 {
            let t = f64::from(k) * step;
            if t > t_max * 1.000_001 {
                break;
            }
            let px = tx(t);
            c.line((px, bottom), (px, bottom + 4.0), "stroke=\"#888888\"");
            c.text(
                px,
                bottom + 15.0,
                "class=\"small\" text-anchor=\"middle\"",
                &format!("{} s", format_seconds(t)),
            );
        }
        c.put(format_args!(
            "<rect class=\"frame\" x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\"/>",
            N(PLOT_LEFT),
            N(top),
            N(PLOT_RIGHT - PLOT_LEFT),
            N(bottom - top)
        ));

        // The period is where lateness starts costing ticks; worth seeing when in range.
        if let Some(period) = n
            .rate_hz
            .filter(|hz| hz.is_finite() && *hz > 0.0)
            .map(|hz| 1e9 / hz)
            .filter(|p| *p >= axis.lo && *p <= axis.hi)
        {
            let py = axis.px(period);
            c.line(
                (PLOT_LEFT, py),
                (PLOT_RIGHT, py),
                "stroke=\"#666666\" stroke-dasharray=\"5 4\"",
            );
            c.text(
                PLOT_RIGHT - 4.0,
                py - 3.0,
                "class=\"small\" text-anchor=\"end\"",
                &format!("period {}", format_ns(period)),
            );
        }

        let p99: Vec<(f64, f64)> = points
            .iter()
            .map(|p| (tx(p.t_s), axis.px(p.jitter_p99_ns as f64)))
            .collect();
        let max_line: Vec<(f64, f64)> = points
            .iter()
            .map(|p| (tx(p.t_s), axis.px(p.jitter_max_ns as f64)))
            .collect();
        c.polyline(
            &max_line,
            &format!("class=\"tl\" stroke=\"{color}\" stroke-opacity=\"0.4\""),
            &format!("{}: jitter max per interval", n.name),
        );
        c.polyline(
            &p99,
            &format!("class=\"tl\" stroke=\"{color}\""),
            &format!("{}: jitter p99 per interval", n.name),
        );
        for p in points.iter().filter(|p| p.misses > 0) {
            let px = tx(p.t_s);
            c.line(
                (px, top),
                (px, bottom),
                "stroke=\"#d00000\" stroke-opacity=\"0.2\"",
            );
            c.put(format_args!(
                "<line class=\"miss\" x1=\"{x}\" y1=\"{}\" x2=\"{x}\" y2=\"{}\" stroke=\"#d00000\" \
                 stroke-width=\"2.5\"><title>{}</title></line>",
                N(bottom - 14.0),
                N(bottom),
                esc(&format!(
                    "{}: {} deadline misses in the interval ending at {} s",
                    n.name,
                    p.misses,
                    format_seconds(p.t_s)
                )),
                x = N(px)
            ));
        }
        y = bottom + 30.0;
    }
    y
}

/// Seconds for an axis label: `0`, `0.5`, `12`.
fn format_seconds(t: f64) -> String {
    if !t.is_finite() {
        return "?".to_owned();
    }
    let text = format!("{t:.2}");
    text.trim_end_matches('0').trim_end_matches('.').to_owned()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench_graph::compare::tests::{hist, sample_report};

    /// Checks that `svg` is one element whose tags all nest and close, and that its text and
    /// attributes hold no raw `<`, `>` or stray `&`.
    fn assert_well_formed(svg: &str) {
        assert!(svg.starts_with("<svg "), "{}", &svg[..svg.len().min(200)]);
        let mut stack: Vec<&str> = Vec::new();
        let mut rest = svg;
        let mut roots = 0;
        while let Some(open) = rest.find('<') {
            let text = &rest[..open];
            assert!(!text.contains('>'), "stray '>' in text {text:?}");
            check_entities(text);
            let close = rest[open..].find('>').expect("an unclosed tag") + open;
            let tag = &rest[open + 1..close];
            assert!(!tag.contains('<'), "'<' inside tag {tag:?}");
            check_entities(tag);
            if let Some(name) = tag.strip_prefix('/') {
                let top = stack
                    .pop()
                    .unwrap_or_else(|| panic!("</{name}> closes nothing"));
                assert_eq!(top, name.trim(), "</{name}> closes <{top}>");
            } else {
                let name = tag.split_whitespace().next().expect("a tag name");
                assert!(!name.is_empty());
                if stack.is_empty() {
                    roots += 1;
                }
                if !tag.ends_with('/') {
                    stack.push(name);
                }
            }
            rest = &rest[close + 1..];
        }
        assert!(stack.is_empty(), "never closed: {stack:?}");
        assert_eq!(roots, 1, "more than one root element");
        assert_eq!(rest.trim(), "", "text after the root element");
    }

    fn check_entities(text: &str) {
        for (i, _) in text.match_indices('&') {
            let entity = &text[i..];
            assert!(
                ["&amp;", "&lt;", "&gt;", "&quot;", "&apos;"]
                    .iter()
                    .any(|e| entity.starts_with(e)),
                "a bare '&' in {text:?}"
            );
        }
    }

    fn assert_finite(svg: &str) {
        assert!(!svg.contains("NaN"), "NaN in the picture");
        assert!(!svg.contains("inf"), "inf in the picture");
    }

    #[test]
    fn renders_every_section() {
        let r = sample_report();
        let svg = render(&r);
        assert_well_formed(&svg);
        assert_finite(&svg);
        for section in ["End to end", "Edges", "Nodes", "Jitter timeline"] {
            assert!(
                svg.contains(&format!(">{section}</text>")),
                "no {section} panel"
            );
        }
        assert_eq!(
            svg.matches("<polyline class=\"cdf\"").count(),
            r.paths.len() + r.edges.len()
        );
        assert_eq!(
            svg.matches("<polyline class=\"baseline\"").count(),
            2 * r.baselines.len()
        );
        assert!(svg.contains("raw iceoryx2, 900 KiB"));
        // Two lines (p99, max) per periodic node, and one miss marker: camera's third interval.
        let periodic = r.nodes.iter().filter(|n| n.rate_hz.is_some()).count();
        assert_eq!(svg.matches("<polyline class=\"tl\"").count(), 2 * periodic);
        assert_eq!(svg.matches("<line class=\"miss\"").count(), 1);
        // Five bars for periodic nodes, three for the others.
        assert_eq!(svg.matches("<rect class=\"bar\"").count(), 5 + 3 + 5);
        assert!(svg.contains("PREEMPT_RT yes"));
        assert!(svg.contains("3 misses · 2 skipped ticks"));
    }

    #[test]
    fn escapes_text() {
        let mut r = sample_report();
        r.nodes[0].name = "cam\"era'\u{1}".to_owned();
        let svg = render(&r);
        assert_well_formed(&svg);
        assert!(svg.contains("capture &lt;test&gt; &amp; co"));
        assert!(!svg.contains("<test>"));
        assert!(svg.contains("cam&quot;era&apos;\u{fffd}"));
    }

    #[test]
    fn empty_sections_get_a_note() {
        let mut r = sample_report();
        r.paths.clear();
        r.edges.clear();
        r.nodes.clear();
        let svg = render(&r);
        assert_well_formed(&svg);
        assert_finite(&svg);
        assert!(!svg.contains("<polyline"));
        assert!(svg.contains("no paths"));
        assert!(svg.contains("no edges in this graph"));
        assert!(svg.contains("no nodes"));
        assert!(svg.contains("no periodic nodes"));
    }

    #[test]
    fn odd_data_gives_no_nan() {
        let mut r = sample_report();
        r.window_s = f64::NAN;
        // An empty, a single-sample, a zero-valued and an inconsistent histogram.
        r.paths[0].latency_ns = hist(&[]);
        r.edges[0].latency_ns = hist(&[1234]);
        r.edges[1].latency_ns = hist(&[0, 0, 0]);
        r.edges[1].vs_raw_iceoryx2 = Some(f64::INFINITY);
        r.baselines[0].unix_socket_ns.summary.min = u64::MAX;
        r.nodes[0].step_ns = hist(&[]);
        r.nodes[0].rate_hz = Some(f64::NAN);
        r.nodes[0].deadline_ms = Some(f64::INFINITY);
        r.nodes[1].step_ns = hist(&[u64::MAX]);
        for p in &mut r.nodes[0].timeline {
            p.jitter_p99_ns = 0;
            p.jitter_max_ns = 0;
        }
        r.nodes[2].timeline[0].t_s = f64::NAN;
        r.nodes[2].rate_hz = Some(0.0);
        let svg = render(&r);
        assert_well_formed(&svg);
        assert_finite(&svg);
        // The empty path keeps its legend line but has no curve.
        assert!(svg.contains("no samples in the window"));
        assert_eq!(
            svg.matches("<polyline class=\"cdf\"").count(),
            r.edges.len()
        );

        let mut r = sample_report();
        for n in &mut r.nodes {
            n.step_ns = hist(&[]);
            n.jitter_ns = Some(hist(&[]));
            n.timeline.clear();
        }
        let svg = render(&r);
        assert_well_formed(&svg);
        assert_finite(&svg);
        assert!(svg.contains("no timeline recorded"));
    }

    #[test]
    fn cdf_rises_to_one_at_the_maximum() {
        let h = hist(&[100, 200, 300, 1000]);
        let (points, total) = cdf(&h);
        assert_eq!(total, 4.0);
        assert_eq!(points.first(), Some(&(100.0, 0.0)));
        // The last bucket's upper end (1007) is clamped to the exact maximum.
        assert_eq!(points.last(), Some(&(1000.0, 1.0)));
        assert!(
            points
                .windows(2)
                .all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1)
        );
        assert_eq!(cdf(&hist(&[])), (Vec::new(), 0.0));
    }

    #[test]
    fn log_axis_covers_whole_decades() {
        let axis = LogAxis::new(1500.0, 1000.0 * 1000.0, 0.0, 300.0);
        assert_eq!((axis.lo, axis.hi), (1000.0, 1e6));
        assert_eq!(axis.px(1000.0), 0.0);
        assert!((axis.px(1e6) - 300.0).abs() < 1e-9);
        assert!((axis.px(1e4) - 100.0).abs() < 1e-9);
        let single = LogAxis::new(5.0, 5.0, 0.0, 1.0);
        assert!(single.hi > single.lo);
        let zero = LogAxis::new(0.0, 0.0, 0.0, 1.0);
        assert!(zero.px(0.0).is_finite());
        assert_eq!(nines_label(3), "99.9%");
        assert_eq!(nines_label(1), "90%");
    }
}
