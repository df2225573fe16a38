//! An operator in its own crate, run by a graph as an external executable (the binaries are
//! `src/main.rs` and `src/bin/scale_pose_v2.rs`).
//!
//! `dexflow-example-scale-pose` scales the position of every pose it receives about an origin,
//! keeping the orientation: the smallest useful retargeting step (human wrist motion scaled onto a
//! larger or smaller robot workspace). See `graphs/custom_operator.yaml` for the graph that runs it
//! and README "Writing your own operator".

use dexflow_runtime::operator::*;
use dexflow_schemas::Pose;

/// Configuration, written under `config:` in the graph.
#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ScaleConfig {
    /// Scale factor applied to the position relative to `origin_m`.
    scale: f64,
    /// Centre of the scaling, metres.
    #[serde(default)]
    origin_m: [f64; 3],
}

/// `V` is the operator's `STATE_VERSION`: the second binary, `dexflow-example-scale-pose-v2`,
/// is the same operator at state version 2 (the hot-swap tests use it for a replacement whose
/// state cannot be thawed).
#[derive(Debug)]
pub struct ScalePose<const V: u32> {
    input: QueuedInput<Pose>,
    output: Output<Pose>,
    scale: f64,
    origin: [f64; 3],
    /// Poses scaled so far (the state a hot swap carries).
    scaled: u64,
}

impl<const V: u32> Operator for ScalePose<V> {
    const KIND: &'static str = "example.scale_pose";
    const STATE_VERSION: u32 = V;
    type Config = ScaleConfig;
    type State = u64;

    fn new(c: ScaleConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if !(c.scale.is_finite() && c.scale > 0.0) {
            return Err(InitError::config("scale", "must be a finite number > 0"));
        }
        if c.origin_m.iter().any(|v| !v.is_finite()) {
            return Err(InitError::config(
                "origin_m",
                "must be three finite numbers",
            ));
        }
        Ok(Self {
            input: ports.queued_input("pose"),
            output: ports.output("pose"),
            scale: c.scale,
            origin: c.origin_m,
            scaled: 0,
        })
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let mut result = Ok(());
        let (out, scale, origin) = (&self.output, self.scale, self.origin);
        let n = ctx.for_each(&self.input, |p| {
            let mut q = *p;
            for ((q, p), o) in q.position.iter_mut().zip(p.position).zip(origin) {
                *q = o + scale * (p - o);
            }
            if result.is_ok() {
                result = ctx.send(out, &q);
            }
        });
        self.scaled += n as u64;
        result.map(|()| Step::Continue)
    }

    fn freeze(&self) -> u64 {
        self.scaled
    }

    fn thaw(&mut self, scaled: u64) {
        self.scaled = scaled;
    }
}
