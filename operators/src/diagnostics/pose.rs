//! Pose streams for wiring checks and end-to-end latency through several hops.

use dexflow_runtime::histogram::Histogram;
use dexflow_runtime::operator::*;
use dexflow_schemas::{FrameName, Message, Pose};
use schemars::JsonSchema;
use serde::Deserialize;

/// Config of [`PoseSource`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseSourceConfig {
    /// Frame the pose is in.
    #[serde(default = "world")]
    pub frame_id: String,
    /// Frame whose pose it is.
    #[serde(default = "child")]
    pub child_frame_id: String,
    /// Radius of the circle traced, metres.
    #[serde(default = "radius")]
    pub radius_m: f64,
    /// Revolutions per second.
    #[serde(default = "one")]
    pub revolutions_hz: f64,
    /// Stop after this many samples (0: never).
    #[serde(default)]
    pub count: u64,
}
fn world() -> String {
    "world".into()
}
fn child() -> String {
    "probe".into()
}
fn radius() -> f64 {
    0.1
}
fn one() -> f64 {
    1.0
}

/// Publishes a pose tracing a horizontal circle, heading along the tangent: a smooth, known
/// signal whose value at any time can be checked downstream.
#[derive(Debug)]
pub struct PoseSource {
    out: Output<Pose>,
    frame: FrameName,
    child: FrameName,
    radius: f64,
    omega: f64,
    count: u64,
    sent: u64,
    t0: u64,
}

impl PoseSource {
    /// The pose the source publishes `t_ns` after its first step.
    pub fn pose_at(radius: f64, revolutions_hz: f64, t_ns: u64) -> ([f64; 3], [f64; 4]) {
        let a = 2.0 * core::f64::consts::PI * revolutions_hz * (t_ns as f64 * 1e-9);
        let yaw = a + core::f64::consts::FRAC_PI_2;
        (
            [radius * a.cos(), radius * a.sin(), 0.0],
            [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
        )
    }
}

impl Operator for PoseSource {
    const KIND: &'static str = "diag.pose_source";
    type Config = PoseSourceConfig;
    type State = u64;
    fn new(c: PoseSourceConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if !(c.radius_m.is_finite() && c.revolutions_hz.is_finite()) {
            return Err(InitError::config(
                "radius_m",
                "radius_m and revolutions_hz must be finite",
            ));
        }
        Ok(Self {
            out: ports.output("pose"),
            frame: FrameName::new(&c.frame_id),
            child: FrameName::new(&c.child_frame_id),
            radius: c.radius_m,
            omega: c.revolutions_hz,
            count: c.count,
            sent: 0,
            t0: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        if self.count != 0 && self.sent >= self.count {
            return Ok(Step::Done);
        }
        if self.t0 == 0 {
            self.t0 = ctx.now_ns();
        }
        let (position, orientation) =
            Self::pose_at(self.radius, self.omega, ctx.now_ns() - self.t0);
        let mut p = Pose::zeroed();
        p.frame_id = self.frame;
        p.child_frame_id = self.child;
        p.position = position;
        p.orientation = orientation;
        ctx.send(&self.out, &p)?;
        self.sent += 1;
        Ok(Step::Continue)
    }
    fn freeze(&self) -> u64 {
        self.sent
    }
    fn thaw(&mut self, sent: u64) {
        self.sent = sent;
    }
}

/// Config of [`PoseRelay`].
#[derive(Debug, Clone, Default, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseRelayConfig {
    /// Offset added to the position, metres.
    #[serde(default)]
    pub offset_m: [f64; 3],
}

/// Forwards every pose it receives, shifted by an offset; a hop for multi-stage latency.
#[derive(Debug)]
pub struct PoseRelay {
    input: QueuedInput<Pose>,
    out: Output<Pose>,
    offset: [f64; 3],
}

impl Operator for PoseRelay {
    const KIND: &'static str = "diag.pose_relay";
    type Config = PoseRelayConfig;
    type State = ();
    fn new(c: PoseRelayConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if c.offset_m.iter().any(|v| !v.is_finite()) {
            return Err(InitError::config(
                "offset_m",
                "must be three finite numbers",
            ));
        }
        Ok(Self {
            input: ports.queued_input("pose"),
            out: ports.output("pose"),
            offset: c.offset_m,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let mut result = Ok(());
        let out = &self.out;
        let offset = self.offset;
        ctx.for_each(&self.input, |p| {
            let mut q = *p;
            for (v, o) in q.position.iter_mut().zip(offset) {
                *v += o;
            }
            // Keep the upstream stamps: this hop adds no new measurement.
            q.header.capture_ns = p.header.capture_ns;
            q.header.origin_ns = p.header.origin();
            if result.is_ok() {
                result = ctx.send(out, &q);
            }
        });
        result.map(|()| Step::Continue)
    }
}

/// Config of [`PoseSink`].
#[derive(Debug, Clone, Default, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseSinkConfig {
    /// Print a line per received pose (for `dexflow run` demos; off by default).
    #[serde(default)]
    pub print: bool,
    /// Print end-to-end latency figures every this many seconds (0: never).
    #[serde(default)]
    pub report_s: f64,
}

/// Receives poses, checks sequence continuity and measures origin-to-receive latency.
#[derive(Debug)]
pub struct PoseSink {
    input: QueuedInput<Pose>,
    print: bool,
    e2e: Histogram,
    last_seq: Option<u64>,
    gaps: u64,
    received: u64,
    report_ns: u64,
    last_report_ns: u64,
}

impl Operator for PoseSink {
    const KIND: &'static str = "diag.pose_sink";
    type Config = PoseSinkConfig;
    type State = ();
    fn new(c: PoseSinkConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if !(c.report_s >= 0.0 && c.report_s.is_finite()) {
            return Err(InitError::config(
                "report_s",
                "must be a finite number >= 0",
            ));
        }
        Ok(Self {
            input: ports.queued_input("pose"),
            print: c.print,
            e2e: Histogram::new(),
            last_seq: None,
            gaps: 0,
            received: 0,
            report_ns: (c.report_s * 1e9) as u64,
            last_report_ns: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let now = dexflow_runtime::clock::now_ns();
        ctx.for_each(&self.input, |p| {
            if let Some(last) = self.last_seq
                && p.header.seq != last + 1
            {
                self.gaps += 1;
            }
            self.last_seq = Some(p.header.seq);
            self.received += 1;
            self.e2e.record(now.saturating_sub(p.header.origin_ns));
        });
        Ok(Step::Continue)
    }
    fn housekeeping(&mut self) {
        let now = dexflow_runtime::clock::now_ns();
        if self.print {
            println!(
                "poses received={} seq={:?} gaps={}",
                self.received, self.last_seq, self.gaps
            );
        }
        if self.report_ns > 0 && now - self.last_report_ns >= self.report_ns {
            self.last_report_ns = now;
            let s = self.e2e.summary();
            println!(
                "pose end-to-end: n={} p50={}us p99={}us max={}us gaps={}",
                s.count,
                s.p50 / 1000,
                s.p99 / 1000,
                s.max / 1000,
                self.gaps
            );
        }
    }
}
