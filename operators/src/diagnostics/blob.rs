//! Byte payloads of a chosen size, for transport latency measurement.

use dexflow_runtime::histogram::Histogram;
use dexflow_runtime::operator::*;
use dexflow_schemas::{FrameName, Header, Plain, SliceMessage, Stamped, ZeroCopySend};
use schemars::JsonSchema;
use serde::Deserialize;

/// The fixed part of a blob: its header and a checksum of the bytes it carries.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dexflow.BlobHeader.v1")]
pub struct BlobHeader {
    /// Sample header.
    pub header: Header,
    /// Name of the stream.
    pub label: FrameName,
    /// The value every 4096th byte holds (`seq` mod 251), checked by the sink.
    pub pattern: u32,
    /// Reserved.
    pub reserved: u32,
}
impl Stamped for BlobHeader {
    fn header(&self) -> &Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut Header {
        &mut self.header
    }
}
// SAFETY: integers only.
unsafe impl Plain for BlobHeader {}

/// A byte payload: [`BlobHeader`] + bytes.
#[derive(Debug)]
pub enum Blob {}
impl SliceMessage for Blob {
    type Header = BlobHeader;
    type Element = u8;
}

/// Config of [`BlobSource`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BlobSourceConfig {
    /// Bytes per sample.
    pub bytes: usize,
    /// Stop after this many samples (0: never).
    #[serde(default)]
    pub count: u64,
}

/// Publishes `bytes`-byte samples, touching one byte per page so that the payload is really
/// written (as a camera driver would) without the cost of filling it.
#[derive(Debug)]
pub struct BlobSource {
    out: SliceOutput<Blob>,
    bytes: usize,
    count: u64,
    sent: u64,
}

impl Operator for BlobSource {
    const KIND: &'static str = "diag.blob_source";
    type Config = BlobSourceConfig;
    type State = ();
    fn new(config: BlobSourceConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if config.bytes == 0 || config.bytes > 256 << 20 {
            return Err(InitError::config(
                "bytes",
                "must be 1..=268435456 (256 MiB)",
            ));
        }
        Ok(Self {
            out: ports.slice_output("blob", config.bytes),
            bytes: config.bytes,
            count: config.count,
            sent: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        if self.count != 0 && self.sent >= self.count {
            return Ok(Step::Done);
        }
        let pattern = (self.sent % 251) as u8;
        ctx.send_slice(&self.out, self.bytes, |h, bytes| {
            h.pattern = u32::from(pattern);
            for b in bytes.iter_mut().step_by(4096) {
                *b = pattern;
            }
        })?;
        self.sent += 1;
        Ok(Step::Continue)
    }
}

/// Config of [`BlobSink`].
#[derive(Debug, Clone, Default, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BlobSinkConfig {
    /// Print latency figures every this many seconds (0: only at exit).
    #[serde(default)]
    pub report_s: f64,
}

/// Receives blobs, checks their pattern, and measures publish-to-receive latency.
#[derive(Debug)]
pub struct BlobSink {
    input: SliceInput<Blob>,
    latency: Histogram,
    corrupt: u64,
    report_ns: u64,
    last_report_ns: u64,
}

impl Operator for BlobSink {
    const KIND: &'static str = "diag.blob_sink";
    type Config = BlobSinkConfig;
    type State = ();
    fn new(config: BlobSinkConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if !(config.report_s >= 0.0 && config.report_s.is_finite()) {
            return Err(InitError::config(
                "report_s",
                "must be a finite number >= 0",
            ));
        }
        Ok(Self {
            input: ports.slice_input("blob"),
            latency: Histogram::new(),
            corrupt: 0,
            report_ns: (config.report_s * 1e9) as u64,
            last_report_ns: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        if let Some((h, bytes)) = ctx.fresh_slice(&self.input) {
            let now = dexflow_runtime::clock::now_ns();
            self.latency.record(now.saturating_sub(h.header.publish_ns));
            if bytes
                .iter()
                .step_by(4096)
                .any(|&b| u32::from(b) != h.pattern)
            {
                self.corrupt += 1;
            }
        }
        Ok(Step::Continue)
    }
    fn housekeeping(&mut self) {
        let now = dexflow_runtime::clock::now_ns();
        if self.report_ns > 0 && now - self.last_report_ns >= self.report_ns {
            self.last_report_ns = now;
            let s = self.latency.summary();
            println!(
                "blob latency: n={} p50={}us p99={}us max={}us corrupt={}",
                s.count,
                s.p50 / 1000,
                s.p99 / 1000,
                s.max / 1000,
                self.corrupt
            );
        }
    }
}
