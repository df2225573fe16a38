//! `ps`, `top`, `stop`, `topics`, `echo`, `hz`: looking at running graphs from outside.

use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use dexflow_runtime::control::{self, command, supervised_state};
use dexflow_runtime::launch::stats_service;
use dexflow_runtime::node_main::{iceoryx_config, quiet_iceoryx};
use dexflow_runtime::port::existing_type_name;
use dexflow_runtime::stats::NodeStats;
use dexflow_runtime::supervisor::RunSummary;
use dexflow_schemas::{Header, Message, SliceMessage, Stamped};
use iceoryx2::prelude::*;

const TIMEOUT: Duration = Duration::from_secs(2);

pub fn one_graph(graph: Option<&str>) -> Result<String> {
    if let Some(g) = graph {
        return Ok(g.to_owned());
    }
    let running = control::running_graphs();
    match running.as_slice() {
        [g] => Ok(g.clone()),
        [] => bail!("no graph is running (start one with `dexflow run GRAPH`)"),
        many => bail!(
            "several graphs are running ({}); choose one with --graph",
            many.join(", ")
        ),
    }
}

pub fn ps(graph: Option<&str>) -> Result<std::process::ExitCode> {
    quiet_iceoryx();
    let graphs = match graph {
        Some(g) => vec![g.to_owned()],
        None => control::running_graphs(),
    };
    if graphs.is_empty() {
        bail!("no graph is running");
    }
    println!(
        "{:<20} {:<16} {:<24} {:>8} {:<11} {:>8} {:>9}",
        "GRAPH", "NODE", "OPERATOR", "PID", "STATE", "RESTARTS", "LAST EXIT"
    );
    for g in graphs {
        let r = control::request(&g, command::LIST, "", TIMEOUT).map_err(anyhow::Error::msg)?;
        for n in &r.nodes[..r.count as usize] {
            println!(
                "{:<20} {:<16} {:<24} {:>8} {:<11} {:>8} {:>9}",
                g,
                n.name.as_str(),
                n.operator.as_str(),
                n.pid,
                supervised_state::name(n.state),
                n.restarts,
                n.last_exit
            );
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}

pub fn stop(graph: Option<&str>) -> Result<std::process::ExitCode> {
    quiet_iceoryx();
    let g = one_graph(graph)?;
    control::request(&g, command::STOP, "", TIMEOUT).map_err(anyhow::Error::msg)?;
    println!("asked graph `{g}` to stop");
    Ok(std::process::ExitCode::SUCCESS)
}

fn us(ns: u64) -> String {
    if ns >= 10_000_000 {
        format!("{}ms", ns / 1_000_000)
    } else {
        format!("{:.1}us", ns as f64 / 1e3)
    }
}

/// Prints the per-node table of `top` for a set of statistics.
pub fn print_stats<'a>(stats: impl Iterator<Item = (&'a str, &'a NodeStats)>) {
    println!(
        "{:<16} {:>8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>7} {:>6} {:>4}",
        "NODE",
        "PID",
        "STEPS",
        "STEP p50",
        "STEP p99",
        "STEP max",
        "JIT p99",
        "MISSES",
        "SKIPPED",
        "ERRS",
        "RT"
    );
    let mut edges = Vec::new();
    let mut rejects = Vec::new();
    for (name, s) in stats {
        for r in &s.rejects[..s.reject_count as usize] {
            if r.count > 0 {
                rejects.push((name.to_owned(), r.reason.as_str().to_owned(), r.count));
            }
        }
        println!(
            "{:<16} {:>8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>7} {:>6} {:>4}",
            name,
            s.pid,
            s.steps,
            us(s.step_ns.p50),
            us(s.step_ns.p99),
            us(s.step_ns.max),
            us(s.jitter_ns.p99),
            s.misses
                + s.inputs[..s.input_count as usize]
                    .iter()
                    .map(|i| i.misses)
                    .sum::<u64>(),
            s.skipped_ticks,
            s.step_errors + s.send_failures + s.receive_failures,
            match s.rt_applied {
                1 => "yes",
                0 => "NO",
                _ => "-",
            }
        );
        for i in &s.inputs[..s.input_count as usize] {
            edges.push((format!("{name}.{}", i.name.as_str()), *i));
        }
    }
    if !edges.is_empty() {
        println!();
        println!(
            "{:<28} {:>9} {:>10} {:>8} {:>7} {:>9} {:>9} {:>9}",
            "INPUT", "RECEIVED", "SUPERSEDED", "DROPPED", "MISSES", "LAT p50", "LAT p99", "LAT max"
        );
        for (name, i) in edges {
            println!(
                "{:<28} {:>9} {:>10} {:>8} {:>7} {:>9} {:>9} {:>9}",
                name,
                i.received,
                i.superseded,
                i.dropped,
                i.misses,
                us(i.latency.p50),
                us(i.latency.p99),
                us(i.latency.max)
            );
        }
    }
    print_rejects(&rejects);
}

fn print_rejects(rejects: &[(String, String, u64)]) {
    if rejects.is_empty() {
        return;
    }
    println!();
    println!("{:<16} {:<28} {:>9}", "REJECTED BY", "REASON", "SAMPLES");
    for (node, reason, count) in rejects {
        println!("{node:<16} {reason:<28} {count:>9}");
    }
}

pub fn print_summary(s: &RunSummary) {
    print_stats(s.stats.iter().map(|(k, v)| (k.as_str(), v)));
    for (node, r) in &s.restarts {
        if *r > 0 {
            println!("node `{node}` was restarted {r} times");
        }
    }
}

pub fn top(graph: Option<&str>, once: bool) -> Result<std::process::ExitCode> {
    quiet_iceoryx();
    let g = one_graph(graph)?;
    let r = control::request(&g, command::LIST, "", TIMEOUT).map_err(anyhow::Error::msg)?;
    let config = iceoryx_config();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()?;
    let mut subs = Vec::new();
    for n in &r.nodes[..r.count as usize] {
        let name = ServiceName::new(&stats_service(&g, n.name.as_str()))?;
        let Ok(svc) = node
            .service_builder(&name)
            .publish_subscribe::<NodeStats>()
            .open()
        else {
            continue;
        };
        subs.push((
            n.name.as_str().to_owned(),
            svc.subscriber_builder().create()?,
            None::<NodeStats>,
        ));
    }
    loop {
        let until = Instant::now() + Duration::from_millis(if once { 600 } else { 1000 });
        while Instant::now() < until {
            for (_, sub, last) in subs.iter_mut() {
                while let Ok(Some(s)) = sub.receive() {
                    *last = Some(*s.payload());
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        if !once {
            print!("\x1b[2J\x1b[H");
        }
        println!(
            "graph `{g}`  supervisor pid {}  ({} nodes)\n",
            r.supervisor_pid,
            subs.len()
        );
        print_stats(
            subs.iter()
                .filter_map(|(n, _, s)| s.as_ref().map(|s| (n.as_str(), s))),
        );
        if once {
            return Ok(std::process::ExitCode::SUCCESS);
        }
    }
}

pub fn topics(graph: Option<&str>) -> Result<std::process::ExitCode> {
    quiet_iceoryx();
    let config = iceoryx_config();
    let mut rows = Vec::new();
    ipc::Service::list(&config, |s| {
        let name = s.static_details.name().to_string();
        if let iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(_) =
            s.static_details.messaging_pattern()
        {
            let keep = match graph {
                Some(g) => name.starts_with(&format!("dexflow/{g}/")),
                None => name.starts_with("dexflow/"),
            };
            // Statistics, histograms, graph events and hot-swap channels are the runtime's own
            // services, not streams.
            let own = ["/_stats/", "/_hist/", "/_swap/"]
                .iter()
                .any(|p| name.contains(p))
                || name.ends_with("/_events");
            if keep && !own {
                rows.push(name);
            }
        }
        CallbackProgression::Continue
    })?;
    rows.sort();
    for name in rows {
        let ty = ServiceName::new(&name)
            .ok()
            .and_then(|n| existing_type_name::<ipc::Service>(&n, &config))
            .unwrap_or_default();
        println!("{name:<48} {ty}");
    }
    Ok(std::process::ExitCode::SUCCESS)
}

fn resolve_topic(topic: &str, graph: Option<&str>) -> Result<String> {
    if topic.starts_with("dexflow/") {
        return Ok(topic.to_owned());
    }
    let g = one_graph(graph)?;
    Ok(format!("dexflow/{g}/{topic}"))
}

/// Calls `f` with the header and a one-line rendering of every sample of `service`.
fn watch(
    service: &str,
    until: Option<Instant>,
    mut f: impl FnMut(&Header, &dyn Fn() -> String) -> bool,
) -> Result<()> {
    quiet_iceoryx();
    let config = iceoryx_config();
    let name = ServiceName::new(service)?;
    let Some(ty) = existing_type_name::<ipc::Service>(&name, &config) else {
        bail!("no stream `{service}` (see `dexflow topics`)");
    };
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()?;
    macro_rules! fixed {
        ($($t:ty),*) => {$(
            if ty == dexflow_schemas::message_type_name::<$t>() {
                return watch_fixed::<$t>(&node, &name, until, &mut f);
            }
        )*};
    }
    macro_rules! slice {
        ($($t:ty),*) => {$(
            if ty == dexflow_schemas::slice_message_type_name::<$t>() {
                return watch_slice::<$t>(&node, &name, until, &mut f);
            }
        )*};
    }
    use dexflow_schemas::*;
    fixed!(
        Pose,
        HandJoints,
        RobotState,
        RobotCommand,
        ActionChunk,
        StreamSkew,
        CorrectionEvent,
        RetargetStatus,
        NodeStats
    );
    slice!(RgbdFrame, PointCloud, dexflow_operators::diagnostics::Blob);
    bail!("stream `{service}` has type `{ty}`, which this dexflow cannot decode")
}

fn watch_fixed<M: Message>(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    until: Option<Instant>,
    f: &mut impl FnMut(&Header, &dyn Fn() -> String) -> bool,
) -> Result<()> {
    let sub = node
        .service_builder(name)
        .publish_subscribe::<M>()
        .open()?
        .subscriber_builder()
        .create()
        .map_err(|e| subscriber_error(name, e))?;
    loop {
        while let Some(s) = sub.receive()? {
            let m = *s.payload();
            if !f(m.header(), &|| format!("{m:?}")) {
                return Ok(());
            }
        }
        if until.is_some_and(|u| Instant::now() >= u) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn watch_slice<M: SliceMessage>(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    until: Option<Instant>,
    f: &mut impl FnMut(&Header, &dyn Fn() -> String) -> bool,
) -> Result<()> {
    let sub = node
        .service_builder(name)
        .publish_subscribe::<[M::Element]>()
        .user_header::<M::Header>()
        .open()?
        .subscriber_builder()
        .create()
        .map_err(|e| subscriber_error(name, e))?;
    loop {
        while let Some(s) = sub.receive()? {
            let h = *s.user_header();
            let len = s.payload().len();
            if !f(h.header(), &|| format!("{h:?} + {len} elements")) {
                return Ok(());
            }
        }
        if until.is_some_and(|u| Instant::now() >= u) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn subscriber_error(name: &ServiceName, e: impl core::fmt::Debug) -> anyhow::Error {
    let text = format!("{e:?}");
    if text.contains("ExceedsMaxSupportedSubscribers") {
        anyhow::anyhow!(
            "stream `{name}` already has its most subscribers (its consumers in the graph plus {} for tools); \
             close another `dexflow echo` / `hz` or client of it first",
            dexflow_runtime::launch::EXTRA_SUBSCRIBERS
        )
    } else {
        anyhow::anyhow!("cannot subscribe to `{name}`: {text}")
    }
}

pub fn echo(
    topic: &str,
    graph: Option<&str>,
    count: Option<u64>,
) -> Result<std::process::ExitCode> {
    let service = resolve_topic(topic, graph)?;
    let mut n = 0u64;
    watch(&service, None, |_, render| {
        println!("{}", render());
        n += 1;
        count.is_none_or(|c| n < c)
    })?;
    Ok(std::process::ExitCode::SUCCESS)
}

pub fn hz(
    topic: &str,
    graph: Option<&str>,
    duration: Option<Duration>,
) -> Result<std::process::ExitCode> {
    let service = resolve_topic(topic, graph)?;
    let until = duration.map(|d| Instant::now() + d);
    let mut window_start = Instant::now();
    let (mut first, mut last, mut n, mut window) = (None::<u64>, 0u64, 0u64, 0u64);
    let (mut first_seq, mut last_seq) = (None::<u64>, 0u64);
    watch(&service, until, |h, _| {
        first.get_or_insert(h.capture_ns);
        first_seq.get_or_insert(h.seq);
        last = h.capture_ns;
        last_seq = h.seq;
        n += 1;
        window += 1;
        if duration.is_none() && window_start.elapsed() >= Duration::from_secs(1) {
            println!(
                "{service}: {:.2} Hz",
                window as f64 / window_start.elapsed().as_secs_f64()
            );
            window = 0;
            window_start = Instant::now();
        }
        true
    })?;
    if let Some(d) = duration {
        // The rate from the capture stamps: the spacing of the data, not of its delivery.
        let span = first.map_or(0.0, |f| last.saturating_sub(f) as f64 * 1e-9);
        if n < 2 || span <= 0.0 {
            println!("{service}: no rate: {n} samples in {d:?}");
        } else {
            // Samples the publisher sent in the window that this subscriber never saw (its
            // queue overflowed): the gaps in the sequence numbers.
            let sent = last_seq.saturating_sub(first_seq.unwrap_or(0)) + 1;
            println!(
                "{service}: {:.2} Hz over {n} samples; seq {}..{last_seq} ({} lost in delivery); capture {}..{last} ns",
                (n - 1) as f64 / span,
                first_seq.unwrap_or(0),
                sent.saturating_sub(n),
                first.unwrap_or(0),
            );
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}

pub fn layouts_json() -> serde_json::Value {
    let mut all: Vec<serde_json::Value> = dexflow_schemas::layouts()
        .into_iter()
        .map(|l| {
            serde_json::json!({
                "type_name": l.type_name, "size": l.size, "align": l.align,
                "fields": l.fields.iter().map(|f| serde_json::json!({"name": f.name, "offset": f.offset, "type": f.ty})).collect::<Vec<_>>(),
            })
        })
        .collect();
    all.sort_by(|a, b| a["type_name"].as_str().cmp(&b["type_name"].as_str()));
    serde_json::json!({ "types": all })
}
