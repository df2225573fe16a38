//! Fault injection for the real-time tests: slow steps, crashes, hangs at start.

use dexflow_runtime::operator::*;
use dexflow_schemas::Pose;
use schemars::JsonSchema;
use serde::Deserialize;

/// Config of [`Fault`].
#[derive(Debug, Clone, Default, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FaultConfig {
    /// Every `slow_every`-th step sleeps `slow_ms` (0: never).
    #[serde(default)]
    pub slow_every: u64,
    /// Length of a slow step, ms.
    #[serde(default)]
    pub slow_ms: f64,
    /// Abort the process at this step (0: never).
    #[serde(default)]
    pub crash_at_step: u64,
    /// Sleep this long in `start` (a node that is slow to become ready).
    #[serde(default)]
    pub start_delay_ms: u64,
    /// Refuse to start with this message (a node that never becomes ready).
    #[serde(default)]
    pub fail_start: Option<String>,
    /// Hang in `start` (for an hour) while this file exists: a node that comes up once and hangs
    /// on its restart, armed by a test between the two.
    #[serde(default)]
    pub hang_start_if_file: Option<String>,
}

/// Forwards poses like a relay while injecting the faults its config asks for.
#[derive(Debug)]
pub struct Fault {
    input: Input<Pose>,
    out: Output<Pose>,
    c: FaultConfig,
    steps: u64,
}

impl Operator for Fault {
    const KIND: &'static str = "diag.fault";
    type Config = FaultConfig;
    type State = ();
    fn new(c: FaultConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if !(c.slow_ms >= 0.0 && c.slow_ms.is_finite()) {
            return Err(InitError::config("slow_ms", "must be a finite number >= 0"));
        }
        Ok(Self {
            input: ports.optional_input("pose"),
            out: ports.output("pose"),
            c,
            steps: 0,
        })
    }
    fn start(&mut self) -> Result<(), InitError> {
        std::thread::sleep(std::time::Duration::from_millis(self.c.start_delay_ms));
        if let Some(f) = &self.c.hang_start_if_file
            && std::path::Path::new(f).exists()
        {
            std::thread::sleep(std::time::Duration::from_secs(3600));
        }
        match &self.c.fail_start {
            Some(m) => Err(InitError::Other(m.clone())),
            None => Ok(()),
        }
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        self.steps += 1;
        if self.c.crash_at_step != 0 && self.steps == self.c.crash_at_step {
            std::process::abort();
        }
        if self.c.slow_every != 0 && self.steps.is_multiple_of(self.c.slow_every) {
            // Deliberately blocking: this operator exists to overrun its deadline.
            std::thread::sleep(std::time::Duration::from_secs_f64(self.c.slow_ms * 1e-3));
        }
        if let Some(p) = ctx.fresh(&self.input) {
            ctx.send(&self.out, p)?;
        }
        Ok(Step::Continue)
    }
}
