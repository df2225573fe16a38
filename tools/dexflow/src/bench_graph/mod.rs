//! `dexflow bench GRAPH`: runs a graph and reports per-edge latency, per-node step time and
//! jitter, end-to-end latency per path, misses and drops, beside transport baselines measured in
//! the same run.

pub mod baseline;
pub mod compare;
pub mod report;
pub mod run;
pub mod stress;
pub mod svg;
