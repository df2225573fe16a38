//! `dexflow`: check, run and inspect dataflow graphs.

mod inspect;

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
        /// Start only the nodes placed on this host.
        #[arg(long)]
        host: Option<String>,
        /// Stop after this long (e.g. `10s`, `500ms`, `2m`).
        #[arg(long = "for", value_parser = parse_duration)]
        duration: Option<Duration>,
        /// Print per-node figures at the end.
        #[arg(long)]
        summary: bool,
    },
    /// Run one node (started by `dexflow run`; reads DEXFLOW_NODE_LAUNCH).
    #[command(hide = true)]
    Node,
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

fn main() -> ExitCode {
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
                    Ok(g) => println!(
                        "{}: ok: graph `{}`, {} nodes",
                        f.display(),
                        g.spec.graph,
                        g.nodes.len()
                    ),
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
            duration,
            summary,
        } => {
            let Ok(g) = load_checked(&file) else {
                bail!("`{}` has errors; nothing was started", file.display());
            };
            let opts = dexflow_runtime::supervisor::RunOptions {
                host,
                duration,
                node_exe: std::env::current_exe().context("cannot find the dexflow executable")?,
                verbose: true,
            };
            let s = dexflow_runtime::supervisor::run(&g, &opts)?;
            if summary {
                inspect::print_summary(&s);
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Node => {
            let text = std::env::var(dexflow_runtime::launch::LAUNCH_ENV).context(
                "`dexflow node` is started by `dexflow run`, which sets DEXFLOW_NODE_LAUNCH",
            )?;
            let launch: dexflow_runtime::launch::NodeLaunch = serde_json::from_str(&text)
                .context("DEXFLOW_NODE_LAUNCH is not a node launch description")?;
            let kind = launch.operator.clone();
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
    }
}
