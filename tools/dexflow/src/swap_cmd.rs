//! `dexflow swap NODE`: hot-swaps one node of a running graph and reports each phase.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Result, bail};
use dexflow_runtime::swap::{SwapRequest, read_config_file};

/// What `dexflow swap` was asked.
pub struct Options {
    /// The node.
    pub node: String,
    /// The graph (default: the only running one).
    pub graph: Option<String>,
    /// A replacement executable.
    pub exe: Option<PathBuf>,
    /// A built-in operator kind.
    pub operator: Option<String>,
    /// A config file for the replacement.
    pub config: Option<PathBuf>,
    /// Start without the running node's state.
    pub cold: bool,
    /// How long the replacement may take to become ready.
    pub deadline: Option<Duration>,
}

/// Runs `dexflow swap`.
pub fn run(o: Options) -> Result<ExitCode> {
    let graph = crate::inspect::one_graph(o.graph.as_deref())?;
    let config = match &o.config {
        Some(p) => Some(read_config_file(p).map_err(anyhow::Error::msg)?),
        None => None,
    };
    let exe = match &o.exe {
        Some(p) => {
            let abs = std::path::absolute(p)?;
            if !abs.is_file() {
                bail!("replacement executable {} does not exist", abs.display());
            }
            Some(abs.display().to_string())
        }
        None => None,
    };
    let request = SwapRequest {
        node: o.node.clone(),
        exe,
        operator: o.operator.clone(),
        config,
        config_file: o.config.as_ref().map(|p| {
            std::path::absolute(p)
                .unwrap_or(p.clone())
                .display()
                .to_string()
        }),
        cold: o.cold,
        ready_deadline_s: o.deadline.map(|d| d.as_secs_f64()),
        origin: "cli".into(),
    };
    // The supervisor answers every request (a slow node may defer its handover for 100 ticks);
    // one that went away is noticed at once.
    let timeout = o.deadline.unwrap_or(Duration::ZERO) + Duration::from_secs(600);
    let reply = dexflow_runtime::supervisor::request_swap(&graph, &request, timeout, |p| {
        println!("{}", p.message);
    })
    .map_err(anyhow::Error::msg)?;
    if reply.ok {
        println!("{}", reply.message);
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!("error: {}", reply.message);
        Ok(ExitCode::from(1))
    }
}
