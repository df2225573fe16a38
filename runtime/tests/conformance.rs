//! The operator contract, written once and run against both iceoryx2 backends: `local` (in-process,
//! deterministic simulation) and `ipc` (what a node in its own process uses). Hosts are stepped by
//! hand on one thread, so every outcome is exact.

use std::collections::BTreeMap;

use dexflow_runtime::clock::Periodic;
use dexflow_runtime::graph::MissPolicy;
use dexflow_runtime::host::{Host, HostError};
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::operator::*;
use dexflow_runtime::port::{EdgeParams, PortError, Transport};
use dexflow_runtime::swap::HandoverError;
use dexflow_schemas::{
    FrameName, HandJoints, Message, Plain, Pose, SliceMessage, Stamped, ZeroCopySend,
};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct Empty {}

/// Publishes one pose per step, capture stamp = step time, x = step index.
struct Source {
    out: Output<Pose>,
    n: u64,
}
impl Operator for Source {
    const KIND: &'static str = "t.source";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            out: p.output("pose"),
            n: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let mut m = Pose::zeroed();
        m.frame_id = FrameName::new("world");
        m.position[0] = self.n as f64;
        self.n += 1;
        ctx.send(&self.out, &m)?;
        Ok(Step::Continue)
    }
}

/// Reads its input as latest value and records what it saw.
struct Latest {
    input: Input<Pose>,
    out: Output<Pose>,
    seen: Vec<(u64, f64)>,
    steps: u64,
    stale_steps: u64,
}
impl Operator for Latest {
    const KIND: &'static str = "t.latest";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            input: p.input("pose"),
            out: p.output("pose"),
            seen: vec![],
            steps: 0,
            stale_steps: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        self.steps += 1;
        if ctx.is_stale(&self.input) {
            self.stale_steps += 1;
        }
        if let Some(p) = ctx.fresh(&self.input) {
            self.seen.push((p.header.seq, p.position[0]));
            let mut q = *p;
            // A new capture of its own; the origin must come through from the input.
            q.header.capture_ns = 0;
            q.header.origin_ns = 0;
            ctx.send(&self.out, &q)?;
        }
        Ok(Step::Continue)
    }
}

/// Takes every sample of its input in order.
struct Queued {
    input: QueuedInput<Pose>,
    seen: Vec<(u64, u64, u64)>,
}
impl Operator for Queued {
    const KIND: &'static str = "t.queued";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            input: p.queued_input("pose"),
            seen: vec![],
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let seen = &mut self.seen;
        ctx.for_each(&self.input, |p| {
            seen.push((p.header.seq, p.header.capture_ns, p.header.origin_ns))
        });
        Ok(Step::Continue)
    }
}

/// Tries to use handles made by another declaration: the `Ctx` must refuse them.
struct Foreign {
    own: Input<Pose>,
    foreign_in: Input<dexflow_schemas::ActionChunk>,
    foreign_out: Output<dexflow_schemas::ActionChunk>,
    refused: u32,
}
impl Operator for Foreign {
    const KIND: &'static str = "t.foreign";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        let own = p.input("pose");
        // Same indices (0) in a second declaration, of a larger type.
        let mut other = PortDecl::new();
        let foreign_in = other.input("pose");
        let foreign_out = other.output("x");
        Ok(Self {
            own,
            foreign_in,
            foreign_out,
            refused: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        assert!(ctx.input(&self.own).is_some(), "its own handle works");
        if ctx.input(&self.foreign_in).is_none() {
            self.refused += 1;
        }
        if ctx
            .send(&self.foreign_out, &dexflow_schemas::ActionChunk::zeroed())
            .is_err()
        {
            self.refused += 1;
        }
        Ok(Step::Continue)
    }
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct SlowConfig {
    /// Step index (from 1) that sleeps.
    slow_step: u64,
    sleep_ms: u64,
    /// Steps after which the operator is done.
    steps: u64,
}

/// A periodic operator with one slow step, done after a fixed number of steps.
struct Slow {
    c: SlowConfig,
    steps: u64,
}
impl Operator for Slow {
    const KIND: &'static str = "t.slow";
    type Config = SlowConfig;
    type State = ();
    fn new(c: SlowConfig, _: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self { c, steps: 0 })
    }
    fn step(&mut self, _: &mut Ctx<'_>) -> Result<Step, StepError> {
        self.steps += 1;
        if self.steps == self.c.slow_step {
            std::thread::sleep(std::time::Duration::from_millis(self.c.sleep_ms));
        }
        Ok(if self.steps >= self.c.steps {
            Step::Done
        } else {
            Step::Continue
        })
    }
}

#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dexflow.test.FrameHeader.v1")]
struct FrameHeader {
    header: dexflow_schemas::Header,
    width: u32,
    height: u32,
}
impl Stamped for FrameHeader {
    fn header(&self) -> &dexflow_schemas::Header {
        &self.header
    }
    fn header_mut(&mut self) -> &mut dexflow_schemas::Header {
        &mut self.header
    }
}
unsafe impl Plain for FrameHeader {}
enum Frame {}
impl SliceMessage for Frame {
    type Header = FrameHeader;
    type Element = u8;
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct FrameConfig {
    width: u32,
    height: u32,
}

/// Writes a frame in place: byte i = (i + frame index) mod 251.
struct FrameSource {
    out: SliceOutput<Frame>,
    w: u32,
    h: u32,
    n: u64,
}
impl Operator for FrameSource {
    const KIND: &'static str = "t.frames";
    type Config = FrameConfig;
    type State = ();
    fn new(c: FrameConfig, p: &mut PortDecl) -> Result<Self, InitError> {
        if c.width == 0 {
            return Err(InitError::config("width", "must be > 0"));
        }
        Ok(Self {
            out: p.slice_output("frame", (c.width * c.height) as usize),
            w: c.width,
            h: c.height,
            n: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let n = self.n;
        ctx.send_slice(&self.out, (self.w * self.h) as usize, |h, bytes| {
            h.width = self.w;
            h.height = self.h;
            h.header.capture_ns = 1000 + n;
            for (i, b) in bytes.iter_mut().enumerate() {
                *b = ((i as u64 + n) % 251) as u8;
            }
        })?;
        self.n += 1;
        Ok(Step::Continue)
    }
}

struct FrameSink {
    input: SliceInput<Frame>,
    ok: u64,
    bad: u64,
    captures: Vec<u64>,
}
impl Operator for FrameSink {
    const KIND: &'static str = "t.frame_sink";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            input: p.slice_input("frame"),
            ok: 0,
            bad: 0,
            captures: vec![],
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        if let Some((h, bytes)) = ctx.fresh_slice(&self.input) {
            let n = h.header.capture_ns - 1000;
            let good = bytes.len() == (h.width * h.height) as usize
                && bytes
                    .iter()
                    .enumerate()
                    .all(|(i, &b)| b == ((i as u64 + n) % 251) as u8);
            if good {
                self.ok += 1
            } else {
                self.bad += 1
            }
            self.captures.push(h.header.capture_ns);
        }
        Ok(Step::Continue)
    }
}

/// Declares a `HandJoints` input, to collide with a `Pose` service.
struct WrongType {
    _input: Input<HandJoints>,
}
impl Operator for WrongType {
    const KIND: &'static str = "t.wrong";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            _input: p.input("pose"),
        })
    }
    fn step(&mut self, _: &mut Ctx<'_>) -> Result<Step, StepError> {
        Ok(Step::Continue)
    }
}

fn edge(service: &str, max_slice_len: usize) -> EdgeParams {
    EdgeParams {
        service: service.to_owned(),
        buffer: 16,
        max_subscribers: 4,
        max_publishers: 2,
        max_slice_len,
    }
}

fn launch(
    graph: &str,
    node: &str,
    inputs: &[(&str, &str, Option<u64>)],
    outputs: &[(&str, &str, usize)],
) -> NodeLaunch {
    NodeLaunch {
        operator: "test".to_owned(),
        config: serde_json::Value::Null,
        inputs: inputs
            .iter()
            .map(|(port, svc, deadline)| {
                (
                    port.to_string(),
                    InputLaunch {
                        edge: edge(svc, 0),
                        queue: 16,
                        deadline_ns: *deadline,
                        trigger: true,
                        from: svc.to_string(),
                    },
                )
            })
            .collect::<BTreeMap<_, _>>(),
        outputs: outputs
            .iter()
            .map(|(p, s, l)| (p.to_string(), edge(s, *l)))
            .collect(),
        ..NodeLaunch::new(graph, node)
    }
}

/// The iceoryx2 domain of one test; dropped after its hosts (declare it first), it removes the
/// domain's node counter so the test leaves /dev/shm as it found it.
struct Domain(iceoryx2::config::Config);
impl Drop for Domain {
    fn drop(&mut self) {
        dexflow_runtime::node_main::remove_domain_counter_if_unused(&self.0);
    }
}
impl core::ops::Deref for Domain {
    type Target = iceoryx2::config::Config;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

fn config(test: &str) -> Domain {
    let mut c = iceoryx2::config::Config::global_config().clone();
    c.global.prefix =
        FileName::new(format!("dfc_{}_{}_", std::process::id(), test).as_bytes()).unwrap();
    Domain(c)
}

fn data_flows_with_stamps<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("flow-{tag}");
    let cfg = config(&g);
    let a = format!("dexflow/{g}/src/pose");
    let b = format!("dexflow/{g}/mid/pose");
    let mut src =
        Host::<S, Source>::launch(launch(&g, "src", &[], &[("pose", &a, 0)]), &cfg).unwrap();
    let mut mid = Host::<S, Latest>::launch(
        launch(&g, "mid", &[("pose", &a, None)], &[("pose", &b, 0)]),
        &cfg,
    )
    .unwrap();
    let mut end =
        Host::<S, Queued>::launch(launch(&g, "end", &[("pose", &b, None)], &[]), &cfg).unwrap();
    for k in 0..20u64 {
        let t = 1_000_000 + k * 10_000_000;
        src.step_at(t).unwrap();
        mid.step_at(t + 1_000).unwrap();
        end.step_at(t + 2_000).unwrap();
    }
    let seen = &mid.operator().seen;
    assert_eq!(
        seen.len(),
        20,
        "every sample reached the latest-value reader"
    );
    for (k, (seq, x)) in seen.iter().enumerate() {
        assert_eq!(
            (*seq, *x),
            (k as u64, k as f64),
            "sequence numbers are per output, from 0, no gaps"
        );
    }
    let out = &end.operator().seen;
    assert_eq!(out.len(), 20);
    for (k, (seq, capture, origin)) in out.iter().enumerate() {
        let t = 1_000_000 + k as u64 * 10_000_000;
        assert_eq!(*seq, k as u64);
        assert_eq!(
            *capture,
            t + 1_000,
            "a zero capture stamp becomes the step time"
        );
        assert_eq!(
            *origin, t,
            "the origin stamp is the oldest capture the sample depends on"
        );
    }
}

fn latest_supersedes_and_queued_keeps_all<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("order-{tag}");
    let cfg = config(&g);
    let a = format!("dexflow/{g}/src/pose");
    let mut src =
        Host::<S, Source>::launch(launch(&g, "src", &[], &[("pose", &a, 0)]), &cfg).unwrap();
    let mut latest = Host::<S, Latest>::launch(
        launch(
            &g,
            "latest",
            &[("pose", &a, None)],
            &[("pose", &format!("dexflow/{g}/latest/pose"), 0)],
        ),
        &cfg,
    )
    .unwrap();
    let mut queued =
        Host::<S, Queued>::launch(launch(&g, "queued", &[("pose", &a, None)], &[]), &cfg).unwrap();
    for k in 0..5 {
        src.step_at(100 + k).unwrap();
    }
    latest.step_at(200).unwrap();
    queued.step_at(200).unwrap();
    assert_eq!(
        latest.operator().seen,
        vec![(4, 4.0)],
        "a latest-value input sees only the newest sample"
    );
    assert_eq!(latest.stats().inputs[0].superseded, 4);
    assert_eq!(latest.stats().inputs[0].received, 5);
    let seqs: Vec<u64> = queued.operator().seen.iter().map(|s| s.0).collect();
    assert_eq!(
        seqs,
        vec![0, 1, 2, 3, 4],
        "a queued input takes every sample in order"
    );
    // No new data: the latest reader steps but sees nothing fresh.
    latest.step_at(300).unwrap();
    assert_eq!(latest.operator().seen.len(), 1);
    assert_eq!(latest.operator().steps, 2);
}

fn an_overflowing_queue_counts_exactly_the_dropped_samples<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("drops-{tag}");
    let cfg = config(&g);
    let a = format!("dexflow/{g}/src/pose");
    let mut src =
        Host::<S, Source>::launch(launch(&g, "src", &[], &[("pose", &a, 0)]), &cfg).unwrap();
    let mut l = launch(&g, "slow", &[("pose", &a, None)], &[]);
    l.inputs.get_mut("pose").unwrap().queue = 2;
    let mut slow = Host::<S, Queued>::launch(l, &cfg).unwrap();
    src.step_at(10).unwrap();
    slow.step_at(11).unwrap();
    for k in 0..5 {
        src.step_at(20 + k).unwrap();
    }
    slow.step_at(30).unwrap();
    let seqs: Vec<u64> = slow.operator().seen.iter().map(|s| s.0).collect();
    assert_eq!(seqs, vec![0, 4, 5], "a full queue keeps the newest samples");
    let stats = slow.stats().inputs[0];
    assert_eq!(
        (stats.received, stats.dropped),
        (3, 3),
        "seq 1, 2, 3 were published and never received"
    );
}

fn slices_are_written_in_place_and_arrive_whole<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("slice-{tag}");
    let cfg = config(&g);
    let a = format!("dexflow/{g}/cam/frame");
    let mut l = launch(&g, "cam", &[], &[("frame", &a, 640 * 480)]);
    l.config = serde_json::json!({ "width": 640, "height": 480 });
    let mut cam = Host::<S, FrameSource>::launch(l, &cfg).unwrap();
    let mut sink =
        Host::<S, FrameSink>::launch(launch(&g, "sink", &[("frame", &a, None)], &[]), &cfg)
            .unwrap();
    for k in 0..6 {
        cam.step_at(k * 1000 + 1).unwrap();
        sink.step_at(k * 1000 + 2).unwrap();
    }
    let s = sink.operator();
    assert_eq!(
        (s.ok, s.bad),
        (6, 0),
        "every byte of every frame arrived as written"
    );
    assert_eq!(
        s.captures,
        (1000..1006).collect::<Vec<_>>(),
        "stamps set inside `fill` are kept"
    );
}

fn input_deadlines_and_miss_policies<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("deadline-{tag}");
    let cfg = config(&g);
    let a = format!("dexflow/{g}/src/pose");
    let ms = 1_000_000u64;
    let mut src =
        Host::<S, Source>::launch(launch(&g, "src", &[], &[("pose", &a, 0)]), &cfg).unwrap();
    let mk = |node: &str, policy: MissPolicy| {
        let mut l = launch(
            &g,
            node,
            &[("pose", &a, Some(50 * ms))],
            &[("pose", &format!("dexflow/{g}/{node}/pose"), 0)],
        );
        l.on_miss = policy;
        Host::<S, Latest>::launch(l, &cfg).unwrap()
    };
    let mut warn = mk("warn", MissPolicy::Warn);
    let mut hold = mk("hold", MissPolicy::Hold);
    let mut stop = mk("stop", MissPolicy::Stop);
    // Hosts measure deadlines from their own start; use times far past it.
    let t0 = dexflow_runtime::clock::now_ns() + 1_000 * ms;
    src.step_at(t0).unwrap();
    for h in [&mut warn, &mut hold] {
        h.step_at(t0 + ms).unwrap();
    }
    stop.step_at(t0 + ms).unwrap();
    // 100 ms without data: past the 50 ms deadline.
    warn.step_at(t0 + 101 * ms).unwrap();
    hold.step_at(t0 + 101 * ms).unwrap();
    let e = stop.step_at(t0 + 101 * ms).unwrap_err();
    assert!(matches!(e, HostError::MissStop { .. }), "{e}");
    assert!(e.to_string().contains("input `pose`"), "{e}");
    assert_eq!(warn.operator().steps, 2, "warn steps anyway");
    assert_eq!(
        warn.operator().stale_steps,
        1,
        "and the operator sees the input as stale"
    );
    assert_eq!(hold.operator().steps, 1, "hold skips the step");
    assert_eq!(warn.stats().inputs[0].misses, 1);
    assert_eq!(hold.stats().held, 1);
    // Staying stale is one miss, not one per step; data ends it.
    warn.step_at(t0 + 120 * ms).unwrap();
    assert_eq!(warn.stats().inputs[0].misses, 1);
    src.step_at(t0 + 130 * ms).unwrap();
    warn.step_at(t0 + 131 * ms).unwrap();
    assert_eq!(warn.operator().stale_steps, 2);
    warn.step_at(t0 + 140 * ms).unwrap();
    assert_eq!(
        warn.operator().stale_steps,
        2,
        "fresh data clears staleness"
    );
}

fn type_mismatch_names_both_types<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("mismatch-{tag}");
    let cfg = config(&g);
    let a = format!("dexflow/{g}/src/pose");
    let _src = Host::<S, Source>::launch(launch(&g, "src", &[], &[("pose", &a, 0)]), &cfg).unwrap();
    let e = Host::<S, WrongType>::launch(launch(&g, "wrong", &[("pose", &a, None)], &[]), &cfg)
        .unwrap_err();
    match &e {
        HostError::Port {
            source: PortError::TypeMismatch { ours, theirs, .. },
            ..
        } => {
            assert_eq!(ours, "dexflow.HandJoints.v1");
            assert_eq!(theirs, "dexflow.Pose.v1");
        }
        other => panic!("expected a type mismatch, got {other}"),
    }
    let text = e.to_string();
    assert!(
        text.contains("dexflow.HandJoints.v1") && text.contains("dexflow.Pose.v1"),
        "{text}"
    );
}

fn wiring_and_config_errors<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("wiring-{tag}");
    let cfg = config(&g);
    let e = Host::<S, Latest>::launch(
        launch(&g, "x", &[], &[("pose", &format!("dexflow/{g}/x/pose"), 0)]),
        &cfg,
    )
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("required input `pose` is not connected"),
        "{e}"
    );
    let mut l = launch(
        &g,
        "cam",
        &[],
        &[("frame", &format!("dexflow/{g}/cam/frame"), 16)],
    );
    l.config = serde_json::json!({ "width": 0, "height": 4 });
    let e = Host::<S, FrameSource>::launch(l.clone(), &cfg).unwrap_err();
    assert!(
        e.to_string().contains("config.width") && e.to_string().contains("must be > 0"),
        "{e}"
    );
    l.config = serde_json::json!({ "width": 4, "hieght": 4 });
    let e = Host::<S, FrameSource>::launch(l, &cfg).unwrap_err();
    assert!(e.to_string().contains("unknown field `hieght`"), "{e}");
}

fn periodic_overruns_are_misses_and_skipped_ticks_are_counted<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("periodic-{tag}");
    let cfg = config(&g);
    let mut l = launch(&g, "loop", &[], &[]);
    l.rate_hz = Some(100.0);
    l.deadline_ns = Some(5_000_000);
    l.config = serde_json::json!({ "slow_step": 3, "sleep_ms": 35, "steps": 10 });
    let mut host = Host::<S, Slow>::launch(l.clone(), &cfg).unwrap();
    let stop = core::sync::atomic::AtomicBool::new(false);
    assert_eq!(
        host.run(&stop).unwrap(),
        dexflow_runtime::host::RunEnd::Done
    );
    let s = host.stats();
    assert_eq!(s.steps, 10);
    // The 35 ms step overran its 5 ms deadline; a stalled machine may add more, never fewer.
    assert!(s.misses >= 1, "misses {}", s.misses);
    // 35 ms at 10 ms a period: at least the 3 ticks that fell inside the slow step are dropped,
    // never made up by a burst.
    assert!(s.skipped_ticks >= 3, "skipped {}", s.skipped_ticks);
    assert_eq!(s.jitter_ns.count, 10);
    // With `stop`, the overrun ends the node with an error naming it.
    l.on_miss = MissPolicy::Stop;
    l.node = "loop-stop".into();
    let mut host = Host::<S, Slow>::launch(l, &cfg).unwrap();
    let e = host.run(&stop).unwrap_err();
    assert!(
        matches!(e, HostError::MissStop { .. }) && e.to_string().contains("loop-stop"),
        "{e}"
    );
}

fn handles_of_another_declaration_are_refused<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("foreign-{tag}");
    let cfg = config(&g);
    let a = format!("dexflow/{g}/src/pose");
    let mut src =
        Host::<S, Source>::launch(launch(&g, "src", &[], &[("pose", &a, 0)]), &cfg).unwrap();
    let mut f =
        Host::<S, Foreign>::launch(launch(&g, "f", &[("pose", &a, None)], &[]), &cfg).unwrap();
    src.step_at(10).unwrap();
    f.step_at(20).unwrap();
    assert_eq!(
        f.operator().refused,
        2,
        "a foreign input reads nothing and a foreign output sends nothing"
    );
}

// ---------------------------------------------------------------------------------------------
// Hot swap inside a process: a node's replacement continues it exactly from `Host::hand_over` /
// `Host::take_over` at a tick boundary. The consumer receives every sequence number once across
// the swap, and the replacement's state (a counter) and step count continue the old node's; a
// replacement with another `STATE_VERSION` or other outputs is refused; a cold start drops the
// state and still continues the sequence numbers; a periodic schedule continues on its grid.

/// Publishes one pose per step stamped with its counter, which survives a swap (capture stamp
/// 1 + counter), and with `Ctx::tick` (origin stamp 1 + tick).
struct Counter<const V: u32> {
    out: Output<Pose>,
    count: u64,
}
impl<const V: u32> Operator for Counter<V> {
    const KIND: &'static str = "t.counter";
    const STATE_VERSION: u32 = V;
    type Config = Empty;
    type State = u64;
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            out: p.output("pose"),
            count: 0,
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let mut m = Pose::zeroed();
        m.frame_id = FrameName::new("world");
        m.header.capture_ns = 1 + self.count;
        m.header.origin_ns = 1 + ctx.tick();
        self.count += 1;
        ctx.send(&self.out, &m)?;
        Ok(Step::Continue)
    }
    fn freeze(&self) -> u64 {
        self.count
    }
    fn thaw(&mut self, count: u64) {
        self.count = count;
    }
}

/// The same kind with another output name.
struct Renamed {
    _out: Output<Pose>,
}
impl Operator for Renamed {
    const KIND: &'static str = "t.counter";
    const STATE_VERSION: u32 = 1;
    type Config = Empty;
    type State = u64;
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            _out: p.output("other"),
        })
    }
    fn step(&mut self, _: &mut Ctx<'_>) -> Result<Step, StepError> {
        Ok(Step::Continue)
    }
}

fn swap_continues_every_sequence_number_and_the_state<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("swap-{tag}");
    let cfg = config(&g);
    let svc = format!("dexflow/{g}/src/pose");
    let src_launch = launch(&g, "src", &[], &[("pose", &svc, 0)]);
    let mut sink =
        Host::<S, Queued>::launch(launch(&g, "sink", &[("pose", &svc, None)], &[]), &cfg).unwrap();
    let mut old = Host::<S, Counter<1>>::launch(src_launch.clone(), &cfg).unwrap();
    let t = |k: u64| 1_000_000 + k * 50_000_000;
    for k in 0..5 {
        old.step_at(t(k)).unwrap();
        sink.step_at(t(k) + 1_000).unwrap();
    }
    // Refused replacements (each beside the old node, on its services) change nothing, and the
    // old node goes on.
    let mut other = Host::<S, Counter<2>>::launch(src_launch.clone(), &cfg).unwrap();
    let refused = other.take_over(old.hand_over(None).unwrap(), false);
    assert!(
        matches!(
            refused,
            Err(HandoverError::StateVersion { old: 1, new: 2, .. })
        ),
        "{refused:?}"
    );
    drop(other);
    let renamed_svc = format!("dexflow/{g}/src/other");
    let mut renamed =
        Host::<S, Renamed>::launch(launch(&g, "src", &[], &[("other", &renamed_svc, 0)]), &cfg)
            .unwrap();
    let refused = renamed.take_over(old.hand_over(None).unwrap(), false);
    let Err(HandoverError::Outputs { old: o, new: n }) = refused else {
        panic!("{refused:?}");
    };
    assert_eq!((o, n), (vec!["pose".to_owned()], vec!["other".to_owned()]));
    drop(renamed);
    old.step_at(t(5)).unwrap();
    // The replacement starts beside the old node, on the same service.
    let mut new = Host::<S, Counter<1>>::launch(src_launch.clone(), &cfg).unwrap();
    sink.step_at(t(5) + 1_000).unwrap();

    // The swap at the boundary after step 5.
    let body = old.hand_over(None).unwrap();
    assert_eq!(
        (body.steps, body.outputs["pose"], body.state.clone()),
        (6, 6, 6.into())
    );
    new.take_over(body, false).unwrap();
    drop(old);
    for k in 6..12 {
        new.step_at(t(k)).unwrap();
        sink.step_at(t(k) + 1_000).unwrap();
    }
    let seen = &sink.operator().seen;
    let expected: Vec<(u64, u64, u64)> = (0..12).map(|k| (k, 1 + k, 1 + k)).collect();
    assert_eq!(
        seen, &expected,
        "every sequence number once, the counter and the tick continued"
    );

    // A cold start: the sequence numbers go on, the state starts afresh.
    let mut cold = Host::<S, Counter<2>>::launch(src_launch, &cfg).unwrap();
    cold.take_over(new.hand_over(None).unwrap(), true).unwrap();
    drop(new);
    cold.step_at(t(12)).unwrap();
    sink.step_at(t(12) + 1_000).unwrap();
    assert_eq!(sink.operator().seen.last(), Some(&(12, 1, 13)));
}

/// A replacement subscribes while the old node still runs, so its queue holds samples the old
/// node has already processed (and the edge's history sample): it skips exactly those, and
/// processes everything published after the old node's last receive.
fn a_replacement_skips_what_the_node_it_replaces_consumed<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let g = format!("skip-{tag}");
    let cfg = config(&g);
    let svc = format!("dexflow/{g}/src/pose");
    let mut src =
        Host::<S, Counter<1>>::launch(launch(&g, "src", &[], &[("pose", &svc, 0)]), &cfg).unwrap();
    let sink_launch = launch(&g, "sink", &[("pose", &svc, None)], &[]);
    let mut old = Host::<S, Queued>::launch(sink_launch.clone(), &cfg).unwrap();
    let t = |k: u64| 1_000_000 + k * 50_000_000;
    for k in 0..4 {
        src.step_at(t(k)).unwrap();
        old.step_at(t(k) + 1_000).unwrap();
    }
    let mut new = Host::<S, Queued>::launch(sink_launch, &cfg).unwrap();
    for k in 4..7 {
        src.step_at(t(k)).unwrap();
        old.step_at(t(k) + 1_000).unwrap();
    }
    // Published after the old node's last receive: the replacement's to process.
    src.step_at(t(7)).unwrap();
    src.step_at(t(8)).unwrap();
    new.take_over(old.hand_over(None).unwrap(), false).unwrap();
    let old_seen: Vec<u64> = old.operator().seen.iter().map(|s| s.0).collect();
    drop(old);
    new.step_at(t(8) + 1_000).unwrap();
    src.step_at(t(9)).unwrap();
    new.step_at(t(9) + 1_000).unwrap();
    let new_seen: Vec<u64> = new.operator().seen.iter().map(|s| s.0).collect();
    assert_eq!(old_seen, (0..7).collect::<Vec<_>>());
    assert_eq!(
        new_seen,
        [7, 8, 9],
        "each sample processed once, by one of the two"
    );
    let s = new.stats();
    assert_eq!((s.inputs[0].received, s.inputs[0].dropped), (3, 0));
}

#[test]
fn a_schedule_handed_over_continues_on_the_same_grid() {
    let mut old = Periodic::from_rate(7_000, 20.0).unwrap();
    for k in 0..4u64 {
        old.advance(7_000 + k * 50_000_000);
    }
    let phase = old.phase();
    let json = serde_json::to_string(&phase).unwrap();
    let mut new = Periodic::resume(serde_json::from_str(&json).unwrap()).unwrap();
    let mut old_ticks = Vec::new();
    let mut new_ticks = Vec::new();
    let mut reference = old.clone();
    for k in 4..10u64 {
        let now = 7_000 + k * 50_000_000;
        old_ticks.push(reference.advance(now).scheduled_ns);
        new_ticks.push(new.advance(now).scheduled_ns);
    }
    assert_eq!(new_ticks, old_ticks);
    assert_eq!(new_ticks[0], 7_000 + 4 * 50_000_000);
}

macro_rules! both_backends {
    ($($name:ident),* $(,)?) => {
        mod ipc_backend {
            $(#[test] fn $name() { super::$name::<iceoryx2::service::ipc::Service>("ipc"); })*
        }
        mod local_backend {
            $(#[test] fn $name() { super::$name::<iceoryx2::service::local::Service>("local"); })*
        }
    };
}

both_backends!(
    data_flows_with_stamps,
    latest_supersedes_and_queued_keeps_all,
    an_overflowing_queue_counts_exactly_the_dropped_samples,
    slices_are_written_in_place_and_arrive_whole,
    input_deadlines_and_miss_policies,
    type_mismatch_names_both_types,
    wiring_and_config_errors,
    periodic_overruns_are_misses_and_skipped_ticks_are_counted,
    handles_of_another_declaration_are_refused,
    swap_continues_every_sequence_number_and_the_state,
    a_replacement_skips_what_the_node_it_replaces_consumed,
);
