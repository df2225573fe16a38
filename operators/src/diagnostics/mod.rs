//! Diagnostic operators: payload sources and sinks for latency measurement, pose streams for
//! wiring checks, and fault injection (slow steps, crashes) for the real-time tests.

mod blob;
mod fault;
mod pose;

pub use blob::{Blob, BlobSink, BlobSinkConfig, BlobSource, BlobSourceConfig};
pub use fault::{Fault, FaultConfig};
pub use pose::{
    PoseRelay, PoseRelayConfig, PoseSink, PoseSinkConfig, PoseSource, PoseSourceConfig,
};
