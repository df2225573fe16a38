//! The `record:` section of a graph file.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Chunk compression of a recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum CompressionSpec {
    /// Zstandard (smaller files, more CPU).
    #[default]
    Zstd,
    /// LZ4 (faster, larger).
    Lz4,
    /// No compression (raw RGB-D at 60 Hz is ~220 MB/s: needs a fast disk).
    None,
}

/// Splitting a recording into several files.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SplitSpec {
    /// Start a new file after this many MB (10^6 bytes) of messages.
    #[serde(default)]
    pub max_mb: Option<f64>,
    /// Start a new file after this many seconds of capture time.
    #[serde(default)]
    pub max_s: Option<f64>,
}

/// `record:` in a graph file: the supervisor starts a recorder node that tees the chosen streams
/// to MCAP, off the real-time path (it is one more subscriber; publishers never wait for it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RecordSpec {
    /// Output file. `{graph}`, `{time}` (UTC, `YYYYMMDD-HHMMSS`) and `{host}` are replaced;
    /// relative paths are relative to the working directory of `dexflow run`. A host's share of
    /// a graph (`dexflow run --host H`) writes its own file: without `{host}` in the path, `-H`
    /// is added before the extension. With `split`, files are numbered `<stem>_000.mcap`,
    /// `<stem>_001.mcap`, ...
    #[serde(default = "default_path")]
    pub path: String,
    /// Streams to record, as `node/output` or `node/*`; all streams when absent.
    #[serde(default)]
    pub streams: Option<Vec<String>>,
    /// Streams not to record (`node/output` or `node/*`).
    #[serde(default)]
    pub exclude: Vec<String>,
    /// Chunk compression.
    #[serde(default)]
    pub compression: CompressionSpec,
    /// Compression level (0: the library's default; zstd 1-19, lz4 0-12).
    #[serde(default)]
    pub level: u32,
    /// Chunk size, KiB. A recorder killed by SIGKILL loses at most the chunk it was filling.
    #[serde(default = "default_chunk_kib")]
    pub chunk_kib: u64,
    /// Close the current chunk and flush it to disk at least this often, ms.
    #[serde(default = "default_flush_ms")]
    pub flush_ms: u64,
    /// Split into several files.
    #[serde(default)]
    pub split: Option<SplitSpec>,
    /// Memory the recorder may hold for samples not yet written, MB. When the disk falls behind
    /// further, samples are dropped and counted per stream.
    #[serde(default = "default_queue_mb")]
    pub queue_mb: u64,
    /// Files attached to the recording besides the graph file (robot URDFs, calibration, ...),
    /// relative to the graph file.
    #[serde(default)]
    pub attachments: Vec<String>,
    /// Scheduling niceness of the recorder process (0 to 19). 0 (the default) keeps up with the
    /// full capture graph on 2 cores with no drops; a higher value gives the graph's ordinary
    /// nodes the CPU first when the cores are oversubscribed, and the recorder then drops (and
    /// counts) what its queue cannot hold. Nodes with `rt:` priorities preempt it either way.
    #[serde(default = "default_nice")]
    pub nice: i32,
}

fn default_path() -> String {
    "recordings/{graph}-{time}.mcap".to_owned()
}
fn default_chunk_kib() -> u64 {
    1024
}
fn default_flush_ms() -> u64 {
    250
}
fn default_queue_mb() -> u64 {
    512
}
fn default_nice() -> i32 {
    0
}

impl Default for RecordSpec {
    fn default() -> Self {
        Self {
            path: default_path(),
            streams: None,
            exclude: Vec::new(),
            compression: CompressionSpec::default(),
            level: 0,
            chunk_kib: default_chunk_kib(),
            flush_ms: default_flush_ms(),
            split: None,
            queue_mb: default_queue_mb(),
            attachments: Vec::new(),
            nice: default_nice(),
        }
    }
}

/// Whether `node/output` is chosen by a `node/output` or `node/*` pattern.
pub fn matches(pattern: &str, stream: &str) -> bool {
    match pattern.strip_suffix("/*") {
        Some(node) => stream.split_once('/').is_some_and(|(n, _)| n == node),
        None => pattern == stream,
    }
}

impl RecordSpec {
    /// Whether a stream is recorded.
    pub fn records(&self, stream: &str) -> bool {
        let chosen = self
            .streams
            .as_ref()
            .is_none_or(|s| s.iter().any(|p| matches(p, stream)));
        chosen && !self.exclude.iter().any(|p| matches(p, stream))
    }
}
