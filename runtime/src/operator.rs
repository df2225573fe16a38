//! The operator contract: one piece of logic, never touching the transport.
//!
//! An operator declares typed ports in [`Operator::new`] and is stepped by a host with a [`Ctx`]
//! that reads borrowed, zero-copy inputs and writes straight into loaned output samples.
//!
//! ```
//! use dexflow_runtime::operator::*;
//! use dexflow_schemas::{Pose, Message};
//!
//! /// Shifts a pose along x.
//! struct Shift { input: Input<Pose>, output: Output<Pose>, dx: f64 }
//!
//! #[derive(serde::Deserialize, schemars::JsonSchema)]
//! #[serde(deny_unknown_fields)]
//! struct ShiftConfig { dx: f64 }
//!
//! impl Operator for Shift {
//!     const KIND: &'static str = "example.shift";
//!     type Config = ShiftConfig;
//!     type State = ();
//!     fn new(config: ShiftConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
//!         Ok(Shift { input: ports.input("pose"), output: ports.output("pose"), dx: config.dx })
//!     }
//!     fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
//!         if let Some(p) = ctx.fresh(&self.input) {
//!             let mut out = *p;
//!             out.position[0] += self.dx;
//!             ctx.send(&self.output, &out)?;
//!         }
//!         Ok(Step::Continue)
//!     }
//! }
//! ```

use core::cell::{Cell, RefCell};
use core::marker::PhantomData;

use dexflow_schemas::{Header, Message, SliceMessage};
use serde::{Serialize, de::DeserializeOwned};

use crate::catalog::{ConfigError, PathSegment, PortInfo};
use crate::port::{FixedKind, InputPort, OutputPort, PortKind, SendFailure, SliceKind};

/// One piece of logic of a graph.
pub trait Operator: Send + Sized + 'static {
    /// The name graph files use for this operator, e.g. `ik.leap_fingertips`.
    const KIND: &'static str;
    /// Version of [`Operator::State`]; a hot swap refuses to thaw a different version.
    const STATE_VERSION: u32 = 0;
    /// The `config:` of a node, parsed with `deny_unknown_fields`.
    type Config: DeserializeOwned + schemars::JsonSchema;
    /// What survives a hot swap.
    type State: Serialize + DeserializeOwned + Default;
    /// Validates the config and declares the ports. Must be cheap and free of side effects:
    /// `dexflow check` calls it; heavy work (loading a model, opening a device) goes in `start`.
    fn new(config: Self::Config, ports: &mut PortDecl) -> Result<Self, InitError>;
    /// Called once in the node's process before the first step.
    fn start(&mut self) -> Result<(), InitError> {
        Ok(())
    }
    /// The hot path: no allocation, no blocking, no formatting.
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError>;
    /// Soft, after-step housekeeping (a few times a second): logging, statistics, cleanup.
    fn housekeeping(&mut self) {}
    /// State handed to a replacement on hot swap.
    fn freeze(&self) -> Self::State {
        Default::default()
    }
    /// Takes over the state of the operator it replaces.
    fn thaw(&mut self, _state: Self::State) {}
}

/// What the step asks of the host.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Go on.
    Continue,
    /// The operator has finished (a replay reached its end); the node exits cleanly.
    Done,
}

/// A step failed. Small and `Copy`: the hot path does not allocate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum StepError {
    /// A sample could not be sent.
    #[error("send failed on output {0}")]
    Send(u16),
    /// A slice was larger than the output's configured maximum.
    #[error("slice larger than the configured maximum on output {0}")]
    TooLarge(u16),
    /// The operator's own fault, named by a static string.
    #[error("{0}")]
    Fault(&'static str),
}

/// An operator could not be created or started.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InitError {
    /// The configuration is invalid at `path`.
    #[error("invalid config at `{}`: {message}", display_path(path))]
    Config {
        /// Where inside `config:`.
        path: Vec<PathSegment>,
        /// What is wrong and what would be accepted.
        message: String,
    },
    /// Anything else (a device that does not open, a model file that is missing).
    #[error("{0}")]
    Other(String),
}

impl InitError {
    /// A config error at a top-level field of the config.
    pub fn config(field: &str, message: impl Into<String>) -> Self {
        InitError::Config {
            path: vec![PathSegment::Key(field.to_owned())],
            message: message.into(),
        }
    }
    /// As a [`ConfigError`] for the checker.
    pub fn into_config_error(self) -> ConfigError {
        match self {
            InitError::Config { path, message } => ConfigError { path, message },
            InitError::Other(message) => ConfigError {
                path: vec![],
                message,
            },
        }
    }
}

fn display_path(p: &[PathSegment]) -> String {
    let mut s = String::from("config");
    for seg in p {
        match seg {
            PathSegment::Key(k) => {
                s.push('.');
                s.push_str(k);
            }
            PathSegment::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

/// How the host feeds an input to the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum InputMode {
    /// Before each step the host takes every pending sample and keeps the newest.
    Latest,
    /// The operator takes samples one by one with [`Ctx::for_each`].
    Queued,
}

pub(crate) struct DeclaredInput {
    pub name: String,
    pub kind: Box<dyn PortKind>,
    pub required: bool,
    pub mode: InputMode,
}

pub(crate) struct DeclaredOutput {
    pub name: String,
    pub kind: Box<dyn PortKind>,
    pub max_slice_len: Option<usize>,
}

/// The ports an operator declares in [`Operator::new`], and the reasons for which it rejects
/// input at its boundary.
pub struct PortDecl {
    /// Unique in the process: a handle only works with the `Ctx` of the declaration that made it.
    pub(crate) id: u32,
    pub(crate) inputs: Vec<DeclaredInput>,
    pub(crate) outputs: Vec<DeclaredOutput>,
    pub(crate) rejects: Vec<String>,
}

/// A reason for rejecting an input sample (NaN in a pose, a frame of the wrong size, ...),
/// declared with [`PortDecl::reject_reason`] and counted with [`Ctx::reject`]; `dexflow top` shows
/// the counts per node and reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RejectReason {
    index: u16,
    decl: u32,
}

impl Default for PortDecl {
    fn default() -> Self {
        Self::new()
    }
}

impl core::fmt::Debug for PortDecl {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let (i, o) = self.infos();
        f.debug_struct("PortDecl")
            .field("inputs", &i)
            .field("outputs", &o)
            .finish()
    }
}

/// A fixed-size input read as its latest value.
#[derive(Debug)]
pub struct Input<M> {
    index: u16,
    decl: u32,
    _m: PhantomData<fn() -> M>,
}
/// A fixed-size input read sample by sample.
#[derive(Debug)]
pub struct QueuedInput<M> {
    index: u16,
    decl: u32,
    _m: PhantomData<fn() -> M>,
}
/// A slice input (RGB-D frames, point clouds) read as its latest value.
#[derive(Debug)]
pub struct SliceInput<M> {
    index: u16,
    decl: u32,
    _m: PhantomData<fn() -> M>,
}
/// A fixed-size output.
#[derive(Debug)]
pub struct Output<M> {
    index: u16,
    decl: u32,
    _m: PhantomData<fn() -> M>,
}
/// A slice output.
#[derive(Debug)]
pub struct SliceOutput<M> {
    index: u16,
    decl: u32,
    _m: PhantomData<fn() -> M>,
}

impl PortDecl {
    /// A new, empty declaration.
    pub fn new() -> Self {
        static NEXT: core::sync::atomic::AtomicU32 = core::sync::atomic::AtomicU32::new(1);
        Self {
            id: NEXT.fetch_add(1, core::sync::atomic::Ordering::Relaxed),
            inputs: Vec::new(),
            outputs: Vec::new(),
            rejects: Vec::new(),
        }
    }

    fn add_input(
        &mut self,
        name: &str,
        kind: Box<dyn PortKind>,
        required: bool,
        mode: InputMode,
    ) -> u16 {
        self.inputs.push(DeclaredInput {
            name: name.to_owned(),
            kind,
            required,
            mode,
        });
        (self.inputs.len() - 1) as u16
    }

    fn add_output(
        &mut self,
        name: &str,
        kind: Box<dyn PortKind>,
        max_slice_len: Option<usize>,
    ) -> u16 {
        self.outputs.push(DeclaredOutput {
            name: name.to_owned(),
            kind,
            max_slice_len,
        });
        (self.outputs.len() - 1) as u16
    }

    /// A required input read as its latest value.
    pub fn input<M: Message>(&mut self, name: &str) -> Input<M> {
        let index = self.add_input(
            name,
            Box::new(FixedKind::<M>::new()),
            true,
            InputMode::Latest,
        );
        Input {
            index,
            decl: self.id,
            _m: PhantomData,
        }
    }
    /// An input that may be left unconnected.
    pub fn optional_input<M: Message>(&mut self, name: &str) -> Input<M> {
        let index = self.add_input(
            name,
            Box::new(FixedKind::<M>::new()),
            false,
            InputMode::Latest,
        );
        Input {
            index,
            decl: self.id,
            _m: PhantomData,
        }
    }
    /// A required input whose every sample the operator takes with [`Ctx::for_each`].
    pub fn queued_input<M: Message>(&mut self, name: &str) -> QueuedInput<M> {
        let index = self.add_input(
            name,
            Box::new(FixedKind::<M>::new()),
            true,
            InputMode::Queued,
        );
        QueuedInput {
            index,
            decl: self.id,
            _m: PhantomData,
        }
    }
    /// A queued input that may be left unconnected.
    pub fn optional_queued_input<M: Message>(&mut self, name: &str) -> QueuedInput<M> {
        let index = self.add_input(
            name,
            Box::new(FixedKind::<M>::new()),
            false,
            InputMode::Queued,
        );
        QueuedInput {
            index,
            decl: self.id,
            _m: PhantomData,
        }
    }
    /// A required slice input read as its latest value.
    pub fn slice_input<M: SliceMessage>(&mut self, name: &str) -> SliceInput<M> {
        let index = self.add_input(
            name,
            Box::new(SliceKind::<M>::new()),
            true,
            InputMode::Latest,
        );
        SliceInput {
            index,
            decl: self.id,
            _m: PhantomData,
        }
    }
    /// A slice input that may be left unconnected.
    pub fn optional_slice_input<M: SliceMessage>(&mut self, name: &str) -> SliceInput<M> {
        let index = self.add_input(
            name,
            Box::new(SliceKind::<M>::new()),
            false,
            InputMode::Latest,
        );
        SliceInput {
            index,
            decl: self.id,
            _m: PhantomData,
        }
    }
    /// A fixed-size output.
    pub fn output<M: Message>(&mut self, name: &str) -> Output<M> {
        let index = self.add_output(name, Box::new(FixedKind::<M>::new()), None);
        Output {
            index,
            decl: self.id,
            _m: PhantomData,
        }
    }
    /// A slice output holding at most `max_len` elements per sample.
    pub fn slice_output<M: SliceMessage>(&mut self, name: &str, max_len: usize) -> SliceOutput<M> {
        let index = self.add_output(name, Box::new(SliceKind::<M>::new()), Some(max_len));
        SliceOutput {
            index,
            decl: self.id,
            _m: PhantomData,
        }
    }

    /// Declares a reason for rejecting input (a short snake_case name, e.g. `non_finite`).
    /// Declaring the same name twice returns the same reason.
    pub fn reject_reason(&mut self, name: &str) -> RejectReason {
        let index = match self.rejects.iter().position(|r| r == name) {
            Some(i) => i,
            None => {
                self.rejects.push(name.to_owned());
                self.rejects.len() - 1
            }
        };
        RejectReason {
            index: index as u16,
            decl: self.id,
        }
    }

    /// The declared ports as the checker sees them.
    pub fn infos(&self) -> (Vec<PortInfo>, Vec<PortInfo>) {
        let i = self
            .inputs
            .iter()
            .map(|p| PortInfo {
                name: p.name.clone(),
                type_name: p.kind.type_name(),
                required: p.required,
                max_slice_len: None,
                queued: p.mode == InputMode::Queued,
            })
            .collect();
        let o = self
            .outputs
            .iter()
            .map(|p| PortInfo {
                name: p.name.clone(),
                type_name: p.kind.type_name(),
                required: false,
                max_slice_len: p.max_slice_len,
                queued: false,
            })
            .collect();
        (i, o)
    }
}

/// One opened input as the host and the step see it.
pub(crate) struct InputSlot {
    pub port: Option<RefCell<Box<dyn InputPort>>>,
    pub mode: InputMode,
    /// Receive time of the held sample (0: nothing received yet).
    pub last_rx_ns: Cell<u64>,
    /// Whether the held sample arrived since the last step.
    pub fresh: Cell<bool>,
    /// Whether the input's deadline has passed without data.
    pub stale: Cell<bool>,
    /// Samples received.
    pub received: Cell<u64>,
    /// Publish-to-receive latency of received samples.
    pub latency: RefCell<crate::histogram::Histogram>,
    /// Sequence number of the last received sample.
    pub last_seq: Cell<Option<u64>>,
    /// Samples published but never received (sequence gaps: a full queue overflowed).
    pub dropped: Cell<u64>,
    /// Publish stamp of the last received sample.
    pub last_publish_ns: Cell<u64>,
    /// After a hot swap: samples published up to this stamp were consumed by the node this one
    /// replaced, and are skipped once (0: none).
    pub skip_through_ns: Cell<u64>,
}

impl InputSlot {
    /// Whether a received sample was already consumed by the node this one replaced. The first
    /// sample past the mark clears it.
    pub(crate) fn consumed_before(&self, header: &Header) -> bool {
        let mark = self.skip_through_ns.get();
        if mark == 0 {
            return false;
        }
        if header.publish_ns <= mark {
            return true;
        }
        self.skip_through_ns.set(0);
        false
    }

    /// Notes one received sample for the statistics.
    pub(crate) fn note_received(&self, header: &Header, now: u64) {
        self.received.set(self.received.get() + 1);
        // A sequence number that does not grow means the publisher restarted: not a loss.
        if let Some(last) = self.last_seq.get()
            && header.seq > last + 1
        {
            self.dropped
                .set(self.dropped.get() + (header.seq - last - 1));
        }
        self.last_seq.set(Some(header.seq));
        self.last_publish_ns.set(header.publish_ns);
        if let Ok(mut h) = self.latency.try_borrow_mut() {
            h.record(now.saturating_sub(header.publish_ns));
        }
    }
}

/// One opened output.
pub(crate) struct OutputSlot {
    pub port: RefCell<Box<dyn OutputPort>>,
    pub seq: Cell<u64>,
    pub failures: Cell<u64>,
}

/// What a step sees: the time, its inputs, its outputs.
pub struct Ctx<'a> {
    pub(crate) now_ns: u64,
    pub(crate) tick: u64,
    pub(crate) inputs: &'a [InputSlot],
    pub(crate) outputs: &'a [OutputSlot],
    /// Oldest origin stamp among the inputs read in this step.
    pub(crate) origin_ns: Cell<u64>,
    /// Counters of the declared reject reasons.
    pub(crate) rejects: &'a [Cell<u64>],
    /// The node's period when it is periodic.
    pub(crate) period_ns: Option<u64>,
    /// The declaration whose handles this context accepts.
    pub(crate) decl: u32,
}

impl core::fmt::Debug for Ctx<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Ctx")
            .field("now_ns", &self.now_ns)
            .field("tick", &self.tick)
            .finish()
    }
}

impl<'a> Ctx<'a> {
    /// CLOCK_MONOTONIC time of this step (the scheduled tick time for periodic nodes).
    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }
    /// Steps taken before this one.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// The slot index of a handle, or one past every slot when the handle belongs to another
    /// declaration (then every lookup fails instead of reinterpreting another port's samples).
    fn idx(&self, index: u16, decl: u32) -> usize {
        if decl == self.decl {
            usize::from(index)
        } else {
            usize::MAX
        }
    }

    fn note_origin(&self, h: &Header) {
        let o = h.origin();
        if o != 0 && o < self.origin_ns.get() {
            self.origin_ns.set(o);
        }
    }

    fn held(&self, index: usize) -> Option<crate::port::RawSample> {
        let slot = self.inputs.get(index)?;
        // Latest-mode ports are only changed by the host between steps, so a shared borrow here
        // cannot alias a mutation.
        let port = slot.port.as_ref()?.try_borrow().ok()?;
        port.held()
    }

    /// The latest sample of the input (it may be old: see [`Ctx::is_stale`]).
    pub fn input<M: Message>(&self, i: &Input<M>) -> Option<&'a M> {
        let raw = self.held(self.idx(i.index, i.decl))?;
        // SAFETY: the port was opened with `FixedKind<M>` for this index, and the sample stays
        // held (and mapped) until the host receives again, after this step.
        let m: &'a M = unsafe { &*(raw.fixed as *const M) };
        self.note_origin(m.header());
        Some(m)
    }

    /// The latest sample only if it arrived since the last step.
    pub fn fresh<M: Message>(&self, i: &Input<M>) -> Option<&'a M> {
        let slot = self.inputs.get(self.idx(i.index, i.decl))?;
        if slot.fresh.get() {
            self.input(i)
        } else {
            None
        }
    }

    /// The latest slice sample: its header and elements.
    pub fn slice<M: SliceMessage>(
        &self,
        i: &SliceInput<M>,
    ) -> Option<(&'a M::Header, &'a [M::Element])> {
        let raw = self.held(self.idx(i.index, i.decl))?;
        // SAFETY: as in `input`, with the port opened as `SliceKind<M>`.
        let (h, e) = unsafe {
            (
                &*(raw.fixed as *const M::Header),
                core::slice::from_raw_parts(raw.elements as *const M::Element, raw.len),
            )
        };
        self.note_origin(dexflow_schemas::Stamped::header(h));
        Some((h, e))
    }

    /// The slice sample received before the latest one (held zero-copy, so an operator can pick
    /// the nearer of two frames to a time).
    pub fn previous_slice<M: SliceMessage>(
        &self,
        i: &SliceInput<M>,
    ) -> Option<(&'a M::Header, &'a [M::Element])> {
        let slot = self.inputs.get(self.idx(i.index, i.decl))?;
        let port = slot.port.as_ref()?.try_borrow().ok()?;
        let raw = port.previous()?;
        // SAFETY: as in `slice`; the previous sample stays held until the host receives again.
        let (h, e) = unsafe {
            (
                &*(raw.fixed as *const M::Header),
                core::slice::from_raw_parts(raw.elements as *const M::Element, raw.len),
            )
        };
        self.note_origin(dexflow_schemas::Stamped::header(h));
        Some((h, e))
    }

    /// The period of a periodic node, nanoseconds (`None` for input-triggered nodes).
    pub fn period_ns(&self) -> Option<u64> {
        self.period_ns
    }

    /// The latest slice sample only if it arrived since the last step.
    pub fn fresh_slice<M: SliceMessage>(
        &self,
        i: &SliceInput<M>,
    ) -> Option<(&'a M::Header, &'a [M::Element])> {
        let slot = self.inputs.get(self.idx(i.index, i.decl))?;
        if slot.fresh.get() {
            self.slice(i)
        } else {
            None
        }
    }

    /// Takes every pending sample of a queued input, oldest first. Returns how many.
    pub fn for_each<M: Message>(&self, i: &QueuedInput<M>, mut f: impl FnMut(&M)) -> usize {
        let Some(slot) = self.inputs.get(self.idx(i.index, i.decl)) else {
            return 0;
        };
        let Some(cell) = slot.port.as_ref() else {
            return 0;
        };
        let Ok(mut port) = cell.try_borrow_mut() else {
            return 0;
        };
        let mut n = 0;
        let now = crate::clock::now_ns();
        while let Ok(true) = port.receive_one() {
            if let Some(raw) = port.held() {
                // SAFETY: opened as `FixedKind<M>`; the sample is held until the next receive.
                let m = unsafe { &*(raw.fixed as *const M) };
                if slot.consumed_before(m.header()) {
                    continue;
                }
                slot.note_received(m.header(), now);
                self.note_origin(m.header());
                f(m);
                n += 1;
            }
        }
        if n > 0 {
            slot.last_rx_ns.set(now);
            slot.stale.set(false);
        }
        n
    }

    /// Whether the input has had no sample within its deadline (or none at all yet).
    pub fn is_stale<M>(&self, i: &Input<M>) -> bool {
        self.inputs
            .get(self.idx(i.index, i.decl))
            .is_none_or(|s| s.stale.get() || s.last_rx_ns.get() == 0)
    }

    /// Whether a slice input is stale (see [`Ctx::is_stale`]).
    pub fn is_slice_stale<M>(&self, i: &SliceInput<M>) -> bool {
        self.inputs
            .get(self.idx(i.index, i.decl))
            .is_none_or(|s| s.stale.get() || s.last_rx_ns.get() == 0)
    }

    /// Counts one rejected input sample for `reason`.
    pub fn reject(&self, reason: RejectReason) {
        if let Some(c) = self.rejects.get(self.idx(reason.index, reason.decl)) {
            c.set(c.get() + 1);
        }
    }

    /// Whether an optional input is connected in the graph.
    pub fn is_connected<M>(&self, i: &Input<M>) -> bool {
        self.inputs
            .get(self.idx(i.index, i.decl))
            .is_some_and(|s| s.port.is_some())
    }

    fn stamp(&self, h: &mut Header, seq: u64) {
        if h.capture_ns == 0 {
            h.capture_ns = self.now_ns;
        }
        if h.origin_ns == 0 {
            h.origin_ns = self.origin_ns.get().min(h.capture_ns);
        }
        h.seq = seq;
    }

    /// Publishes a fixed-size message. The host sets `seq` and the publish stamp; a zero capture
    /// stamp becomes the step time, a zero origin the oldest origin of the inputs read.
    pub fn send<M: Message>(&self, o: &Output<M>, msg: &M) -> Result<(), StepError> {
        let slot = self
            .outputs
            .get(self.idx(o.index, o.decl))
            .ok_or(StepError::Send(o.index))?;
        let mut port = slot
            .port
            .try_borrow_mut()
            .map_err(|_| StepError::Send(o.index))?;
        let seq = slot.seq.get();
        let r = port.send(
            1,
            &mut |dst, _, _| {
                // SAFETY: `dst` is the loaned payload of an `M` port.
                unsafe { core::ptr::write(dst as *mut M, *msg) };
            },
            &mut |h| self.stamp(h, seq),
        );
        self.finish_send(slot, o.index, r)
    }

    /// Publishes a slice message of `len` elements written in place by `fill` (zero-copy). The
    /// header is handed zeroed; stamps are completed as in [`Ctx::send`].
    pub fn send_slice<M: SliceMessage>(
        &self,
        o: &SliceOutput<M>,
        len: usize,
        fill: impl FnOnce(&mut M::Header, &mut [M::Element]),
    ) -> Result<(), StepError> {
        let slot = self
            .outputs
            .get(self.idx(o.index, o.decl))
            .ok_or(StepError::Send(o.index))?;
        let mut port = slot
            .port
            .try_borrow_mut()
            .map_err(|_| StepError::Send(o.index))?;
        let seq = slot.seq.get();
        let mut fill = Some(fill);
        let r = port.send(
            len,
            &mut |uh, elems, n| {
                // SAFETY: `uh` is the zeroed user header and `elems` the `n` loaned elements of an
                // `M` slice port.
                let (h, e) = unsafe {
                    (
                        &mut *(uh as *mut M::Header),
                        core::slice::from_raw_parts_mut(elems as *mut M::Element, n),
                    )
                };
                if let Some(f) = fill.take() {
                    f(h, e);
                }
            },
            &mut |h| self.stamp(h, seq),
        );
        self.finish_send(slot, o.index, r)
    }

    fn finish_send(
        &self,
        slot: &OutputSlot,
        index: u16,
        r: Result<(), SendFailure>,
    ) -> Result<(), StepError> {
        match r {
            Ok(()) => {
                slot.seq.set(slot.seq.get() + 1);
                Ok(())
            }
            Err(SendFailure::TooLarge) => {
                slot.failures.set(slot.failures.get() + 1);
                Err(StepError::TooLarge(index))
            }
            Err(SendFailure::Transport) => {
                slot.failures.set(slot.failures.get() + 1);
                Err(StepError::Send(index))
            }
        }
    }
}
