//! `dexflow`: check, run and inspect dataflow graphs.

mod bench_bridge;
mod bench_graph;
mod bench_ik;
mod bench_policy;
mod bench_record;
mod bench_swap;
mod inspect;
mod mcap_tools;
mod swap_cmd;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use dexflow_operators::Builtins;
use dexflow_runtime::graph;

#[derive(Parser)]
#[command(
    name = "dexflow",
    version,
    about = "A zero-copy, real-time dataflow runtime for dexterous manipulation"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Check graph files; report every error with file:line:column.
    Check {
        /// Graph files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Run a graph: one process per node, supervised.
    Run {
        /// Graph file.
        file: PathBuf,
        /// Start only the nodes placed on this host, with this host's recorder and, when an edge
        /// crosses hosts, its Zenoh bridge. Without it every node runs on this machine.
        #[arg(long)]
        host: Option<String>,
        /// With `--host`: the bridge listens on this Zenoh endpoint (`tcp/<address>:<port>`;
        /// repeatable), in place of the graph file's `bridge:` of that host.
        #[arg(long, requires = "host", value_name = "ENDPOINT")]
        listen: Vec<String>,
        /// With `--host`: the bridge connects to this Zenoh endpoint (repeatable; it reconnects
        /// by itself after a cut), in place of the graph file's `bridge:` of that host.
        #[arg(long, requires = "host", value_name = "ENDPOINT")]
        connect: Vec<String>,
        /// Stop after this long (e.g. `10s`, `500ms`, `2m`).
        #[arg(long = "for", value_parser = parse_duration)]
        duration: Option<Duration>,
        /// Print per-node figures at the end.
        #[arg(long)]
        summary: bool,
        /// Record every stream to this MCAP file (overrides `record.path`; records with the
        /// defaults when the graph has no `record:` section).
        #[arg(long, value_name = "FILE.mcap")]
        record: Option<String>,
        /// Do not record, even if the graph has a `record:` section.
        #[arg(long, conflicts_with = "record")]
        no_record: bool,
        /// Hot-swap a node when its executable (`exe:` nodes) or its `config_file:` changes on
        /// disk, with the checks of `dexflow swap`.
        #[arg(long)]
        watch: bool,
    },
    /// Hot-swap a node of a running graph: the replacement starts in standby, its ports and
    /// types are checked against the running node's, the state is moved across, and it takes
    /// over at a tick boundary. Anything wrong before the takeover leaves the old node running.
    Swap {
        /// The node to swap.
        node: String,
        /// Graph name (default: the only running graph).
        #[arg(long)]
        graph: Option<String>,
        /// The replacement operator executable.
        #[arg(long, conflicts_with = "operator")]
        exe: Option<PathBuf>,
        /// The replacement built-in operator kind (default: the running node's).
        #[arg(long)]
        operator: Option<String>,
        /// The replacement's config, YAML or JSON (default: the running node's). Relative paths
        /// in it resolve against the directory `dexflow run` was started in.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Start the replacement without the running node's state (needed when its
        /// STATE_VERSION differs).
        #[arg(long)]
        cold: bool,
        /// How long the replacement may take to become ready (default: the node's
        /// `ready_timeout_s`).
        #[arg(long, value_parser = parse_duration)]
        deadline: Option<Duration>,
    },
    /// Play a recording into a graph in place of its source nodes.
    Replay {
        /// The recording.
        file: PathBuf,
        /// The graph whose nodes run on the recorded data.
        #[arg(long)]
        graph: PathBuf,
        /// Nodes the recording stands in for (default: the source nodes whose outputs it has).
        #[arg(long, value_delimiter = ',')]
        nodes: Vec<String>,
        /// Pace relative to the recording: `1` (default) original timing, `2` twice as fast,
        /// `max` as fast as possible.
        #[arg(long, default_value = "1")]
        speed: String,
        /// One tick per Enter.
        #[arg(long, conflicts_with = "speed")]
        step: bool,
        /// Publish the recorded stamps unchanged (default: moved to the replay's clock).
        #[arg(long)]
        keep_stamps: bool,
        /// Record the replayed graph's streams too (to this file).
        #[arg(long, value_name = "FILE.mcap")]
        record: Option<String>,
        /// Print per-node figures at the end.
        #[arg(long)]
        summary: bool,
    },
    /// Benchmark a graph (`dexflow bench GRAPH`), compare two runs (`--compare A.json B.json`),
    /// or run one of the component benchmarks below.
    #[command(args_conflicts_with_subcommands = true)]
    Bench {
        #[command(subcommand)]
        what: Option<BenchCmd>,
        #[command(flatten)]
        graph: BenchGraphArgs,
    },
    /// Inspect and repair MCAP recordings.
    Mcap {
        #[command(subcommand)]
        what: McapCmd,
    },
    /// Run one node (started by `dexflow run`; reads DEXFLOW_NODE_LAUNCH).
    #[command(hide = true)]
    Node {
        /// Describe this built-in operator kind (config JSON on stdin) instead of running.
        #[arg(long)]
        kind: Option<String>,
        /// With `--kind`: print the description.
        #[arg(long = "dexflow-describe")]
        describe: bool,
    },
    /// List the nodes of running graphs: pid, state, restarts.
    Ps {
        /// Graph name (default: every running graph).
        #[arg(long)]
        graph: Option<String>,
    },
    /// Live per-node and per-edge figures of a running graph.
    Top {
        /// Graph name (default: the only running graph).
        #[arg(long)]
        graph: Option<String>,
        /// Print once and exit.
        #[arg(long)]
        once: bool,
    },
    /// Stop a running graph.
    Stop {
        /// Graph name (default: the only running graph).
        #[arg(long)]
        graph: Option<String>,
    },
    /// List the streams of running graphs with their message types.
    Topics {
        /// Graph name (default: every graph).
        #[arg(long)]
        graph: Option<String>,
    },
    /// Print samples of a stream (`node/output`, or a full service name).
    Echo {
        /// The stream.
        topic: String,
        /// Graph name (default: the only running graph).
        #[arg(long)]
        graph: Option<String>,
        /// Stop after this many samples.
        #[arg(long, short = 'n')]
        count: Option<u64>,
    },
    /// Measure the rate of a stream.
    Hz {
        /// The stream.
        topic: String,
        /// Graph name.
        #[arg(long)]
        graph: Option<String>,
        /// Measure for this long, then print once and exit.
        #[arg(long = "for", value_parser = parse_duration)]
        duration: Option<Duration>,
    },
    /// Print or write generated schemas.
    Schema {
        #[command(subcommand)]
        what: SchemaCmd,
    },
}

#[derive(Subcommand)]
enum SchemaCmd {
    /// The JSON Schema of graph files (with every built-in operator's config).
    Graph {
        /// Write it to this file instead of printing it.
        #[arg(long)]
        write: Option<PathBuf>,
    },
    /// Field layouts of every message type, as JSON (used by clients in other languages).
    Layouts,
    /// dexflow's own protobuf messages (`schemas/proto/dexflow.proto`).
    Proto {
        /// Write it to this file instead of printing it.
        #[arg(long)]
        write: Option<PathBuf>,
    },
}

/// `dexflow bench GRAPH`: latency, jitter, misses and drops of a running graph.
#[derive(clap::Args)]
struct BenchGraphArgs {
    /// The graph to run and measure.
    #[arg(required_unless_present = "compare")]
    graph: Option<PathBuf>,
    /// Length of the measured window (after the warm-up).
    #[arg(long = "for", value_parser = parse_duration, default_value = "30s")]
    duration: Duration,
    /// Warm-up before the window (nodes start, models load, queues settle).
    #[arg(long, value_parser = parse_duration, default_value = "3s")]
    warmup: Duration,
    /// Load beside the graph: one busy loop per CPU, memory streaming and page faults, or disk
    /// writes with fsync.
    #[arg(long, value_enum)]
    stress: Option<bench_graph::stress::Kind>,
    /// `on`: SCHED_FIFO and locked memory for every node; `off`: the graph's `rt:` settings
    /// removed (default: as the graph file says).
    #[arg(long, value_enum)]
    rt: Option<bench_graph::run::RtMode>,
    /// Do not run the graph's recorder.
    #[arg(long)]
    no_record: bool,
    /// Keep the recording (written next to the JSON report).
    #[arg(long)]
    keep_recording: bool,
    /// Samples per transport baseline case (0: no baselines).
    #[arg(long, default_value_t = 500)]
    baseline_samples: usize,
    /// The JSON report (default: target/bench/<graph>-<time>.json).
    #[arg(long)]
    json: Option<PathBuf>,
    /// The SVG report (default: the JSON report's path with .svg).
    #[arg(long)]
    svg: Option<PathBuf>,
    /// Show two JSON reports side by side instead of running anything.
    #[arg(long, num_args = 2, value_names = ["A.json", "B.json"], conflicts_with = "graph")]
    compare: Option<Vec<PathBuf>>,
}

#[derive(Subcommand)]
enum BenchCmd {
    /// The recorder against the disk's raw write speed, its drops and memory, and its effect on
    /// a periodic node's jitter (the graph run with and without recording).
    Record {
        /// The graph.
        #[arg(default_value = "graphs/dexcap_capture.yaml")]
        graph: PathBuf,
        /// Length of each run.
        #[arg(long = "for", value_parser = parse_duration, default_value = "10m")]
        duration: Duration,
        /// An empty folder for the recording and the disk test.
        #[arg(long, default_value = "recordings/bench")]
        dir: PathBuf,
        /// The periodic node whose jitter is compared.
        #[arg(long, default_value = "down")]
        loop_node: String,
        /// Keep the recorded files.
        #[arg(long)]
        keep: bool,
    },
    /// The retargeting IK (fingertips and arms) against PyBullet's IK run the way DexCap ran it,
    /// on the same target sets: solve time and fingertip error, in one run.
    Ik {
        /// Poses per set.
        #[arg(long, default_value_t = 1000)]
        poses: usize,
        /// Seed of the target sets.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Skip the PyBullet baseline.
        #[arg(long)]
        no_pybullet: bool,
        /// The Python interpreter that has pybullet (tools/setup.sh installs it).
        #[arg(long, default_value = "python3")]
        python: String,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The diffusion policy's query latency per model (tract-onnx, beside onnxruntime on the same
    /// files when installed), and the 20 Hz control loop's jitter and step time alone and with
    /// inference running beside it, in one run.
    Policy {
        /// Model directories (default: the shipped small model and target/models/paper).
        #[arg(long = "model")]
        models: Vec<PathBuf>,
        /// Queries per model (at least 10 for a model directory named `small`).
        #[arg(long, default_value_t = 10)]
        queries: usize,
        /// Length of each control-loop run.
        #[arg(long = "for", value_parser = parse_duration, default_value = "10s")]
        duration: Duration,
        /// Skip the onnxruntime comparison.
        #[arg(long)]
        no_onnxruntime: bool,
        /// The Python interpreter that has onnxruntime (`tools/setup.sh --export` installs it).
        #[arg(long, default_value = "python3")]
        python: String,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The bridge between hosts: poses, RGB-D frames and point clouds across two hosts (two
    /// iceoryx2 domains joined by two bridges over Zenoh TCP on loopback) beside the same
    /// streams within one host: publish-to-receive latency at their rates, then throughput, in
    /// one run.
    Bridge {
        /// Length of the latency phase.
        #[arg(long = "for", value_parser = parse_duration, default_value = "10s")]
        duration: Duration,
        /// Length of each stream's throughput phase.
        #[arg(long, value_parser = parse_duration, default_value = "3s")]
        saturate: Duration,
        /// Also write the figures as JSON (`dexflow.bench.bridge.v1`) here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Hot swap under load: runs a graph (without recording), swaps one node again and again,
    /// and reports each swap's phases, the time to the new process's first sample, the largest
    /// gap in the node's outputs and downstream (against as long a window without a swap, in the
    /// same run), lost or repeated sequence numbers, and failed swaps.
    Swap {
        /// The graph.
        graph: PathBuf,
        /// The node to swap.
        #[arg(long)]
        node: String,
        /// Number of swaps.
        #[arg(long, default_value_t = 10)]
        swaps: usize,
        /// The least time from one swap's request to the next (a swap also waits until the
        /// window before it, as long as the previous swap's window, holds no swap).
        #[arg(long, value_parser = parse_duration, default_value = "1s")]
        every: Duration,
        /// Replacement configs, YAML or JSON, used in turn (default: the running node's).
        #[arg(long = "config", value_name = "FILE")]
        configs: Vec<PathBuf>,
        /// The replacement built-in operator kind (default: the running node's).
        #[arg(long, conflicts_with = "exe")]
        operator: Option<String>,
        /// The replacement operator executable.
        #[arg(long)]
        exe: Option<PathBuf>,
        /// Start the replacements without the running node's state.
        #[arg(long)]
        cold: bool,
        /// Time between the graph running and the first swap.
        #[arg(long, value_parser = parse_duration, default_value = "2s")]
        warmup: Duration,
        /// Also write the figures as JSON (`dexflow.bench.swap.v1`) here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum McapCmd {
    /// Topics, schemas, counts, rates, duration, attachments, metadata and the recorder's drops.
    Info {
        /// The recording.
        file: PathBuf,
    },
    /// Copy every complete message of a damaged or cut-short recording into a new, valid file.
    Recover {
        /// The damaged recording.
        input: PathBuf,
        /// The new file (must not exist).
        output: PathBuf,
    },
}

/// Applies `--record FILE` / `--no-record` to a graph's `record:` section.
fn set_recording(g: &mut graph::CheckedGraph, record: Option<String>, no_record: bool) {
    if no_record {
        g.spec.record = None;
    } else if let Some(path) = record {
        let mut r = g.spec.record.take().unwrap_or_default();
        r.path = path;
        g.spec.record = Some(r);
    }
}

#[allow(clippy::too_many_arguments)]
fn replay(
    file: &Path,
    graph_file: &Path,
    nodes: Vec<String>,
    speed: &str,
    step: bool,
    keep_stamps: bool,
    record: Option<String>,
    summary: bool,
) -> Result<ExitCode> {
    use dexflow_runtime::record::replay;
    use std::sync::atomic::Ordering;
    let Ok(mut g) = load_checked(graph_file) else {
        bail!("`{}` has errors; nothing was started", graph_file.display());
    };
    let had_record = g.spec.record.is_some();
    set_recording(&mut g, record.clone(), record.is_none());
    if had_record && record.is_none() {
        eprintln!(
            "replay: the graph's `record:` section is ignored (use --record FILE to record the replay)"
        );
    }
    let speed = match speed {
        "max" | "inf" => None,
        s => match s.parse::<f64>() {
            Ok(v) if v.is_finite() && v > 0.0 => Some(v),
            _ => bail!("--speed `{s}`: a positive number or `max`"),
        },
    };
    let recorded = replay::streams_of(file).map_err(anyhow::Error::msg)?;
    if recorded.is_empty() {
        bail!("{}: no dexflow streams in this recording", file.display());
    }
    let replaced: std::collections::BTreeSet<String> = if nodes.is_empty() {
        replay::default_replaced(&g, &recorded)
    } else {
        nodes.into_iter().collect()
    };
    if replaced.is_empty() {
        bail!(
            "{} has none of the source nodes' streams of graph `{}` (it has {}); name the nodes with --nodes",
            file.display(),
            g.spec.graph,
            recorded.keys().cloned().collect::<Vec<_>>().join(", ")
        );
    }
    for n in &replaced {
        if !g.nodes.contains_key(n) {
            bail!("graph `{}` has no node `{n}`", g.spec.graph);
        }
    }
    eprintln!(
        "replay: {} stands in for {}",
        file.display(),
        replaced
            .iter()
            .map(|n| format!("`{n}`"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let opts = dexflow_runtime::supervisor::RunOptions {
        host: None,
        duration: None,
        node_exe: std::env::current_exe().context("cannot find the dexflow executable")?,
        verbose: true,
        exclude: replaced.clone(),
        bench: false,
        watch: false,
        endpoints: None,
    };
    let graph_name = g.spec.graph.clone();
    let expected = g.nodes.len() - replaced.len() + usize::from(g.spec.record.is_some());
    let (g2, opts2) = (g.clone(), opts.clone());
    let supervisor = std::thread::spawn(move || dexflow_runtime::supervisor::run(&g2, &opts2));
    // Publish only once every node runs, so none misses the start of the recording.
    let ready_by = std::time::Instant::now() + Duration::from_secs(120);
    loop {
        if supervisor.is_finished() {
            break;
        }
        let running = dexflow_runtime::control::request(
            &graph_name,
            dexflow_runtime::control::command::LIST,
            "",
            Duration::from_millis(500),
        )
        .map(|r| {
            r.nodes[..r.count as usize]
                .iter()
                .filter(|n| n.state == dexflow_runtime::control::supervised_state::RUNNING)
                .count()
        })
        .unwrap_or(0);
        if running >= expected || std::time::Instant::now() > ready_by {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let stop = &dexflow_runtime::node_main::STOP;
    let report = if supervisor.is_finished() {
        None
    } else {
        let r = replay::play(
            file,
            &g,
            &replaced,
            &replay::ReplayOptions {
                speed,
                step,
                keep_stamps,
            },
            stop,
        );
        // Let the last samples travel through the graph before it stops.
        std::thread::sleep(Duration::from_millis(500));
        Some(r)
    };
    stop.store(true, Ordering::SeqCst);
    let run = supervisor
        .join()
        .map_err(|_| anyhow::anyhow!("the supervisor thread panicked"))?;
    let s = run?;
    if summary {
        inspect::print_summary(&s);
    }
    let Some(report) = report else {
        bail!("the graph stopped before the replay began");
    };
    let report = report.map_err(anyhow::Error::msg)?;
    for (stream, n) in &report.published {
        eprintln!("replay: {stream}: {n} samples published");
    }
    for (stream, (n, why)) in &report.undecodable {
        eprintln!("replay: {stream}: {n} messages could not be decoded: {why}");
    }
    if let Some(t) = &report.truncated {
        eprintln!("replay: the recording ends early: {t}");
    }
    Ok(ExitCode::SUCCESS)
}

fn parse_duration(s: &str) -> Result<Duration, String> {
    let s = s.trim();
    let (num, unit) = s
        .find(|c: char| c.is_ascii_alphabetic())
        .map(|i| s.split_at(i))
        .unwrap_or((s, "s"));
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a duration (try 10s, 500ms, 2m)"))?;
    let secs = match unit {
        "ms" => v / 1e3,
        "s" => v,
        "m" | "min" => v * 60.0,
        "h" => v * 3600.0,
        _ => {
            return Err(format!(
                "unknown unit `{unit}` in `{s}` (use ms, s, m or h)"
            ));
        }
    };
    if !(secs.is_finite() && secs >= 0.0) {
        return Err(format!("`{s}` is not a duration"));
    }
    Ok(Duration::from_secs_f64(secs))
}

/// Loads and checks a graph file, printing every diagnostic.
fn load_checked(file: &Path) -> Result<graph::CheckedGraph, usize> {
    graph::check_file(file, &Builtins).map_err(|d| {
        eprint!("{}", graph::render_diagnostics(&d));
        d.len()
    })
}

fn bench_graph_cmd(a: BenchGraphArgs) -> Result<ExitCode> {
    if let Some(files) = a.compare {
        let (Some(fa), Some(fb)) = (files.first(), files.get(1)) else {
            bail!("--compare takes two JSON reports");
        };
        let ra = bench_graph::compare::load(fa)?;
        let rb = bench_graph::compare::load(fb)?;
        let mut out = std::io::stdout().lock();
        let r = bench_graph::compare::compare(
            &ra,
            &rb,
            &fa.display().to_string(),
            &fb.display().to_string(),
            &mut out,
        );
        // A reader that stops early (`| head`) is not an error.
        match r {
            Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => return Err(e.into()),
            _ => return Ok(ExitCode::SUCCESS),
        }
    }
    let Some(file) = a.graph else {
        bail!("name a graph file, or --compare A.json B.json");
    };
    let Ok(g) = load_checked(&file) else {
        bail!("`{}` has errors; nothing was started", file.display());
    };
    let (stamp, _) = dexflow_runtime::record::recorder::utc_now();
    let json = a
        .json
        .unwrap_or_else(|| PathBuf::from(format!("target/bench/{}-{stamp}.json", g.spec.graph)));
    let svg = a.svg.unwrap_or_else(|| json.with_extension("svg"));
    let opts = bench_graph::run::Options {
        graph: g,
        graph_file: file,
        duration: a.duration,
        warmup: a.warmup,
        stress: a.stress,
        rt: a.rt,
        record: !a.no_record,
        keep_recording: a.keep_recording,
        baseline_samples: a.baseline_samples,
        json: json.clone(),
        svg: svg.clone(),
        exe: std::env::current_exe().context("cannot find the dexflow executable")?,
    };
    let report = bench_graph::run::run(opts)?;
    bench_graph::run::print_summary(&report, &json, &svg);
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    // The benchmark starts this executable again as its helper processes.
    if let Ok(case) = std::env::var(bench_graph::baseline::RECEIVER_ENV) {
        return bench_graph::baseline::receiver_main(&case);
    }
    if let Ok(spec) = std::env::var(bench_graph::stress::WORKER_ENV) {
        return bench_graph::stress::worker_main(&spec);
    }
    let cli = Cli::parse();
    dexflow_runtime::node_main::quiet_iceoryx();
    let inspects = matches!(
        cli.command,
        Cmd::Ps { .. }
            | Cmd::Top { .. }
            | Cmd::Stop { .. }
            | Cmd::Topics { .. }
            | Cmd::Echo { .. }
            | Cmd::Hz { .. }
            | Cmd::Swap { .. }
    );
    let result = run(cli);
    // Inspection commands open an iceoryx2 node of their own; like the supervisor, leave the
    // domain's node counter behind only if no other node still uses the domain.
    if inspects {
        dexflow_runtime::node_main::remove_domain_counter_if_unused(
            &dexflow_runtime::node_main::iceoryx_config(),
        );
    }
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Cmd::Check { files } => {
            let mut errors = 0;
            for f in &files {
                match load_checked(f) {
                    Ok(g) => {
                        println!(
                            "{}: ok: graph `{}`, {} nodes",
                            f.display(),
                            g.spec.graph,
                            g.nodes.len()
                        );
                        print_placement(&g);
                    }
                    Err(n) => errors += n,
                }
            }
            if errors > 0 {
                eprintln!("{errors} error{} found", if errors == 1 { "" } else { "s" });
                return Ok(ExitCode::from(1));
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Run {
            file,
            host,
            listen,
            connect,
            duration,
            summary,
            record,
            no_record,
            watch,
        } => {
            let Ok(mut g) = load_checked(&file) else {
                bail!("`{}` has errors; nothing was started", file.display());
            };
            set_recording(&mut g, record, no_record);
            if let Some(h) = &host
                && !g.nodes.values().any(|n| &n.host == h)
            {
                let hosts: std::collections::BTreeSet<&str> =
                    g.nodes.values().map(|n| n.host.as_str()).collect();
                bail!(
                    "no node of `{}` is placed on host `{h}` (its hosts: {})",
                    file.display(),
                    hosts.into_iter().collect::<Vec<_>>().join(", ")
                );
            }
            let mut endpoints = None;
            if !listen.is_empty() || !connect.is_empty() {
                for e in listen.iter().chain(&connect) {
                    dexflow_runtime::crossing::check_endpoint(e).map_err(anyhow::Error::msg)?;
                }
                endpoints = Some(dexflow_runtime::graph::BridgeSpec { listen, connect });
            }
            let opts = dexflow_runtime::supervisor::RunOptions {
                host,
                duration,
                node_exe: std::env::current_exe().context("cannot find the dexflow executable")?,
                verbose: true,
                exclude: Default::default(),
                bench: false,
                watch,
                endpoints,
            };
            let s = dexflow_runtime::supervisor::run(&g, &opts)?;
            if summary {
                inspect::print_summary(&s);
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Replay {
            file,
            graph,
            nodes,
            speed,
            step,
            keep_stamps,
            record,
            summary,
        } => replay(
            &file,
            &graph,
            nodes,
            &speed,
            step,
            keep_stamps,
            record,
            summary,
        ),
        Cmd::Bench { what: None, graph } => bench_graph_cmd(graph),
        Cmd::Bench {
            what:
                Some(BenchCmd::Record {
                    graph,
                    duration,
                    dir,
                    loop_node,
                    keep,
                }),
            ..
        } => {
            let Ok(g) = load_checked(&graph) else {
                bail!("`{}` has errors", graph.display());
            };
            bench_record::run(bench_record::Options {
                graph: g,
                duration,
                dir,
                loop_node,
                keep,
                node_exe: std::env::current_exe().context("cannot find the dexflow executable")?,
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Bench {
            what:
                Some(BenchCmd::Ik {
                    poses,
                    seed,
                    no_pybullet,
                    python,
                    json,
                }),
            ..
        } => {
            bench_ik::run(bench_ik::Options {
                poses,
                seed,
                pybullet: !no_pybullet,
                python,
                json,
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Bench {
            what:
                Some(BenchCmd::Policy {
                    models,
                    queries,
                    duration,
                    no_onnxruntime,
                    python,
                    json,
                }),
            ..
        } => {
            let models = if models.is_empty() {
                vec![
                    PathBuf::from("operators/policy/models/small"),
                    PathBuf::from("target/models/paper"),
                ]
            } else {
                models
            };
            bench_policy::run(bench_policy::Options {
                models,
                queries,
                duration,
                onnxruntime: !no_onnxruntime,
                python,
                json,
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Bench {
            what:
                Some(BenchCmd::Bridge {
                    duration,
                    saturate,
                    json,
                }),
            ..
        } => bench_bridge::run(bench_bridge::Options {
            duration,
            saturate,
            json,
        }),
        Cmd::Bench {
            what:
                Some(BenchCmd::Swap {
                    graph,
                    node,
                    swaps,
                    every,
                    configs,
                    operator,
                    exe,
                    cold,
                    warmup,
                    json,
                }),
            ..
        } => {
            let Ok(g) = load_checked(&graph) else {
                bail!("`{}` has errors; nothing was started", graph.display());
            };
            bench_swap::run(bench_swap::Options {
                graph: g,
                graph_file: graph,
                node,
                swaps,
                every,
                configs,
                operator,
                exe,
                cold,
                warmup,
                json,
                node_exe: std::env::current_exe().context("cannot find the dexflow executable")?,
            })
        }
        Cmd::Mcap { what } => {
            let mut out = std::io::stdout().lock();
            match what {
                McapCmd::Info { file } => mcap_tools::info(&file, &mut out)?,
                McapCmd::Recover { input, output } => {
                    mcap_tools::recover(&input, &output, &mut out)?;
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Swap {
            node,
            graph,
            exe,
            operator,
            config,
            cold,
            deadline,
        } => swap_cmd::run(swap_cmd::Options {
            node,
            graph,
            exe,
            operator,
            config,
            cold,
            deadline,
        }),
        Cmd::Node {
            kind: Some(kind),
            describe: true,
        } => Ok(ExitCode::from(describe_builtin(&kind))),
        Cmd::Node { .. } => {
            let text = std::env::var(dexflow_runtime::launch::LAUNCH_ENV).context(
                "`dexflow node` is started by `dexflow run`, which sets DEXFLOW_NODE_LAUNCH",
            )?;
            let launch: dexflow_runtime::launch::NodeLaunch = serde_json::from_str(&text)
                .context("DEXFLOW_NODE_LAUNCH is not a node launch description")?;
            let kind = launch.operator.clone();
            if kind == dexflow_runtime::crossing::BRIDGE_KIND {
                let code = dexflow_bridge::run(launch);
                return Ok(ExitCode::from(code.clamp(0, 255) as u8));
            }
            if kind == dexflow_runtime::record::recorder::RECORDER_KIND {
                let code = dexflow_runtime::record::recorder::run(launch);
                return Ok(ExitCode::from(code.clamp(0, 255) as u8));
            }
            match dexflow_operators::run_node(launch) {
                Some(code) => Ok(ExitCode::from(code.clamp(0, 255) as u8)),
                None => bail!("unknown operator kind `{kind}`"),
            }
        }
        Cmd::Ps { graph } => inspect::ps(graph.as_deref()),
        Cmd::Top { graph, once } => inspect::top(graph.as_deref(), once),
        Cmd::Stop { graph } => inspect::stop(graph.as_deref()),
        Cmd::Topics { graph } => inspect::topics(graph.as_deref()),
        Cmd::Echo {
            topic,
            graph,
            count,
        } => inspect::echo(&topic, graph.as_deref(), count),
        Cmd::Hz {
            topic,
            graph,
            duration,
        } => inspect::hz(&topic, graph.as_deref(), duration),
        Cmd::Schema {
            what: SchemaCmd::Graph { write },
        } => {
            let schema = graph::schema::graph_schema(&Builtins);
            let text = serde_json::to_string_pretty(&schema)? + "\n";
            match write {
                Some(p) => std::fs::write(&p, text)
                    .with_context(|| format!("cannot write {}", p.display()))?,
                None => print!("{text}"),
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Schema {
            what: SchemaCmd::Layouts,
        } => {
            println!(
                "{}",
                serde_json::to_string_pretty(&inspect::layouts_json())?
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Schema {
            what: SchemaCmd::Proto { write },
        } => {
            let text = dexflow_runtime::record::proto::proto_text();
            match write {
                Some(path) => std::fs::write(&path, text)
                    .with_context(|| format!("cannot write {}", path.display()))?,
                None => print!("{text}"),
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// `dexflow check` of a graph on several hosts: each host's nodes and every crossing edge with
/// how the bridge carries it.
fn print_placement(g: &graph::CheckedGraph) {
    let mut by_host: std::collections::BTreeMap<&str, Vec<&str>> = Default::default();
    for (id, n) in &g.nodes {
        by_host
            .entry(n.host.as_str())
            .or_default()
            .push(id.as_str());
    }
    if by_host.len() < 2 {
        return;
    }
    for (h, nodes) in &by_host {
        let bridge = g.spec.hosts.get(*h).map(|s| &s.bridge);
        let how = match bridge {
            Some(b) if !b.is_discovery() => {
                let mut parts = Vec::new();
                if !b.listen.is_empty() {
                    parts.push(format!("listens on {}", b.listen.join(", ")));
                }
                if !b.connect.is_empty() {
                    parts.push(format!("connects to {}", b.connect.join(", ")));
                }
                parts.join("; ")
            }
            _ => "LAN discovery".to_owned(),
        };
        println!("  host {h}: {} (bridge: {how})", nodes.join(", "));
    }
    for c in dexflow_runtime::crossing::crossings(g) {
        let to: Vec<&str> = c.to.iter().map(String::as_str).collect();
        println!(
            "  crossing: {} ({}) {} -> {}, {}",
            c.stream,
            c.type_name,
            c.from,
            to.join(", "),
            c.qos.label()
        );
    }
}

/// `dexflow node --kind KIND --dexflow-describe`: describes a built-in operator for a hot swap
/// (config JSON on stdin), as an operator executable answers the checker.
fn describe_builtin(kind: &str) -> u8 {
    let config = match dexflow_runtime::node_main::describe_config_from_stdin() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{e}");
            return 2;
        }
    };
    let answer = match dexflow_runtime::catalog::Catalog::describe(&Builtins, kind, &config) {
        Some(Ok(d)) => dexflow_runtime::catalog::DescribeAnswer::Ok(d),
        Some(Err(e)) => dexflow_runtime::catalog::DescribeAnswer::ConfigError(e),
        None => {
            eprintln!("unknown operator kind `{kind}`");
            return 2;
        }
    };
    println!("{}", serde_json::to_string(&answer).unwrap_or_default());
    0
}
