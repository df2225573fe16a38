//! What the graph checker needs to know about operators: their kinds, config schemas and ports.
//!
//! The runtime does not know the built-in operators (they live in `dexflow-operators`, which
//! depends on the runtime); the binary hands a [`Catalog`] to the checker and the supervisor.
//! External executables describe themselves through [`describe_external`].

use std::path::Path;

/// One declared port of an operator, as the checker sees it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PortInfo {
    /// Port name as written in graph files (`rgbd`, `pose`, ...).
    pub name: String,
    /// The iceoryx2 type name of the payload, e.g. `dexflow.Pose.v1`.
    pub type_name: String,
    /// Required inputs must be connected in the graph; outputs are never required.
    pub required: bool,
    /// For slice payloads: the largest number of elements one sample may hold.
    pub max_slice_len: Option<usize>,
    /// Inputs only: the operator takes every sample (a queue), not only the latest.
    #[serde(default)]
    pub queued: bool,
}

/// The ports an operator declares for one configuration.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct OperatorDescription {
    /// Input ports.
    pub inputs: Vec<PortInfo>,
    /// Output ports.
    pub outputs: Vec<PortInfo>,
    /// Version of the operator's frozen state (checked before a hot swap).
    pub state_version: u32,
}

impl OperatorDescription {
    /// The input port of that name.
    pub fn input(&self, name: &str) -> Option<&PortInfo> {
        self.inputs.iter().find(|p| p.name == name)
    }
    /// The output port of that name.
    pub fn output(&self, name: &str) -> Option<&PortInfo> {
        self.outputs.iter().find(|p| p.name == name)
    }
}

/// One step of a path into a configuration value (`config.points`, `config.cams[2]`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum PathSegment {
    /// A map key.
    Key(String),
    /// A sequence index.
    Index(usize),
}

/// A configuration that the operator refused, with where in the config it went wrong.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ConfigError {
    /// Path inside the node's `config:` value; empty for the whole value.
    pub path: Vec<PathSegment>,
    /// What is wrong and what would be accepted.
    pub message: String,
}

/// The operators a graph may name by kind.
pub trait Catalog {
    /// Every kind this catalog knows, sorted.
    fn kinds(&self) -> Vec<&'static str>;
    /// Parses `config` as the kind's config type and returns the ports it would declare.
    /// `None` when the kind is unknown.
    fn describe(
        &self,
        kind: &str,
        config: &serde_json::Value,
    ) -> Option<Result<OperatorDescription, ConfigError>>;
    /// The JSON Schema of the kind's config type.
    fn config_schema(&self, kind: &str) -> Option<serde_json::Value>;
}

/// The flag an operator executable answers with its description (see `node_main`).
pub const DESCRIBE_FLAG: &str = "--dexflow-describe";

/// Runs `exe --dexflow-describe` with the config as JSON on stdin and reads its description.
///
/// An executable built with [`crate::node_main`] answers this; anything else is reported as not
/// being a dexflow operator.
pub fn describe_external(
    exe: &Path,
    config: &serde_json::Value,
) -> Result<Result<OperatorDescription, ConfigError>, String> {
    describe_command(exe, &[], config)
}

/// Like [`describe_external`], with `args` before [`DESCRIBE_FLAG`]: `dexflow node --kind KIND`
/// describes a built-in operator with the code of that `dexflow` executable (what a hot swap to
/// a rebuilt binary will run).
pub fn describe_command(
    exe: &Path,
    args: &[&str],
    config: &serde_json::Value,
) -> Result<Result<OperatorDescription, ConfigError>, String> {
    use std::io::{Read, Write};
    use std::process::{Command, Stdio};
    let mut child = Command::new(exe)
        .args(args)
        .arg(DESCRIBE_FLAG)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("cannot start `{}`: {e}", exe.display()))?;
    if let Some(mut stdin) = child.stdin.take() {
        // A child that exits early closes its end; the exit status below says why.
        let _ = stdin.write_all(config.to_string().as_bytes());
    }
    // Read at most DESCRIBE_MAX_BYTES of each stream on threads, so an executable that prints
    // without end cannot grow memory, and one that never answers cannot hang the checker.
    let cap = |stream: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            if let Some(s) = stream {
                let _ = s.take(DESCRIBE_MAX_BYTES).read_to_end(&mut buf);
            }
            buf
        })
    };
    let out_reader = cap(child
        .stdout
        .take()
        .map(|s| Box::new(s) as Box<dyn Read + Send>));
    let err_reader = cap(child
        .stderr
        .take()
        .map(|s| Box::new(s) as Box<dyn Read + Send>));
    let deadline = std::time::Instant::now() + DESCRIBE_TIMEOUT;
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break status,
            Ok(None) if std::time::Instant::now() < deadline => {
                std::thread::sleep(std::time::Duration::from_millis(10))
            }
            Ok(None) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!(
                    "`{} {DESCRIBE_FLAG}` did not answer within {} s; a dexflow operator executable answers at once",
                    exe.display(),
                    DESCRIBE_TIMEOUT.as_secs()
                ));
            }
            Err(e) => return Err(format!("`{}` did not answer: {e}", exe.display())),
        }
    };
    let stdout = out_reader.join().unwrap_or_default();
    let stderr = err_reader.join().unwrap_or_default();
    let text = String::from_utf8_lossy(&stdout);
    match serde_json::from_str::<DescribeAnswer>(text.trim()) {
        Ok(DescribeAnswer::Ok(d)) => Ok(Ok(d)),
        Ok(DescribeAnswer::ConfigError(e)) => Ok(Err(e)),
        Err(_) => Err(format!(
            "`{}` is not a dexflow operator executable: `{} {DESCRIBE_FLAG}` exited with {} and printed no description{}",
            exe.display(),
            exe.display(),
            status,
            first_line(&stderr)
        )),
    }
}

/// How long an operator executable may take to describe itself.
pub const DESCRIBE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);
/// The most output read from an operator executable's description, per stream.
pub const DESCRIBE_MAX_BYTES: u64 = 1 << 20;

fn first_line(bytes: &[u8]) -> String {
    let s = String::from_utf8_lossy(bytes);
    match s.lines().find(|l| !l.trim().is_empty()) {
        Some(l) => format!(" (stderr: {l})"),
        None => String::new(),
    }
}

/// What an operator executable prints for [`DESCRIBE_FLAG`].
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub enum DescribeAnswer {
    /// The config is valid; these are the ports.
    Ok(OperatorDescription),
    /// The config was refused.
    ConfigError(ConfigError),
}
