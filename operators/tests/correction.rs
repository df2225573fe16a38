//! `control.correction` hosted between a feeding and a collecting node on the `local` backend,
//! stepped on one thread at chosen times:
//!
//! 1. residual mode: a'_t = (p_{t+1} (+) alpha * dp^H, J_{t+1} + beta * dJ^H) on every row of the
//!    policy's chunk, checked against the formula computed here (alpha = 1, beta = 0.05 and
//!    alpha = 0.5, beta = 0.1), the chunk's stamps kept, a `residual` MARK per corrected output;
//!    hand joints clamped to the LEAP limits; a new human sample re-sends the chunk with the new
//!    correction; zero motion passes the chunk bit for bit, unmarked; stale and HOLD human
//!    samples are not used;
//! 2. teleoperation toggled by the pedal: the robot's wrists at the switch moved by the human's
//!    wrist change, the human's hands, one horizon-1 chunk per human sample, the policy's chunks
//!    kept back and the newest forwarded at the END, deltas then measured from the END; a START
//!    without a robot state (or without a human) is refused;
//! 3. config errors name their field.
//!
//! No figure here is a wall-clock duration: time is the step times chosen by the test.

mod support;
use support::{iox_config, launch};

use std::cell::RefCell;
use std::collections::VecDeque;

use dexflow_control::motion::Limits;
use dexflow_kinematics::robots::HandSide;
use dexflow_operators::robot::Goal;
use dexflow_operators::robot::correction::{Correction, CorrectionConfig};
use dexflow_runtime::host::Host;
use dexflow_runtime::operator::*;
use dexflow_schemas::*;
use iceoryx2::prelude::*;
use serde_json::json;

// ---------------------------------------------------------------------------------------------
// The harness: Feed -> control.correction -> Collect.

#[derive(Debug)]
enum Sample {
    Chunk(Box<ActionChunk>),
    Human(Box<RobotCommand>),
    State(Box<RobotState>),
    Pedal(Box<CorrectionEvent>),
}

#[derive(Default)]
struct Seen {
    actions: Vec<ActionChunk>,
    events: Vec<CorrectionEvent>,
}

thread_local! {
    static QUEUE: RefCell<VecDeque<Sample>> = const { RefCell::new(VecDeque::new()) };
    static SEEN: RefCell<Seen> = RefCell::new(Seen::default());
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
struct Empty {}

/// Publishes whatever the test queued, with the stamps the test chose.
struct Feed {
    actions: Output<ActionChunk>,
    human: Output<RobotCommand>,
    state: Output<RobotState>,
    pedal: Output<CorrectionEvent>,
}
impl Operator for Feed {
    const KIND: &'static str = "t.feed";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            actions: p.output("actions"),
            human: p.output("human"),
            state: p.output("state"),
            pedal: p.output("pedal"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        while let Some(s) = QUEUE.with(|q| q.borrow_mut().pop_front()) {
            match s {
                Sample::Chunk(m) => ctx.send(&self.actions, &*m)?,
                Sample::Human(m) => ctx.send(&self.human, &*m)?,
                Sample::State(m) => ctx.send(&self.state, &*m)?,
                Sample::Pedal(m) => ctx.send(&self.pedal, &*m)?,
            }
        }
        Ok(Step::Continue)
    }
}

/// Keeps every chunk and event it receives.
struct Collect {
    actions: QueuedInput<ActionChunk>,
    events: QueuedInput<CorrectionEvent>,
}
impl Operator for Collect {
    const KIND: &'static str = "t.collect";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            actions: p.queued_input("actions"),
            events: p.queued_input("events"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            ctx.for_each(&self.actions, |c| s.actions.push(*c));
            ctx.for_each(&self.events, |e| s.events.push(*e));
        });
        Ok(Step::Continue)
    }
}

const MS: u64 = 1_000_000;
const T0: u64 = 5_000 * MS;

/// Step time `k` ms after T0.
fn at(k: u64) -> u64 {
    T0 + k * MS
}

struct Rig {
    feed: Host<local::Service, Feed>,
    node: Host<local::Service, Correction>,
    collect: Host<local::Service, Collect>,
}

fn rig(name: &str, config: serde_json::Value) -> Rig {
    let cfg = iox_config("dfcor", name);
    let s = |n: &str, o: &str| format!("dexflow/{name}/{n}/{o}");
    let feed = Host::launch(
        launch(
            name,
            "feed",
            &[],
            &[
                ("actions", s("feed", "actions")),
                ("human", s("feed", "human")),
                ("state", s("feed", "state")),
                ("pedal", s("feed", "pedal")),
            ],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    let node = Host::launch(
        launch(
            name,
            "correction",
            &[
                ("actions", s("feed", "actions")),
                ("human", s("feed", "human")),
                ("state", s("feed", "state")),
                ("pedal", s("feed", "pedal")),
            ],
            &[
                ("actions", s("correction", "actions")),
                ("events", s("correction", "events")),
            ],
            config,
        ),
        &cfg,
    )
    .unwrap();
    let collect = Host::launch(
        launch(
            name,
            "collect",
            &[
                ("actions", s("correction", "actions")),
                ("events", s("correction", "events")),
            ],
            &[],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    QUEUE.with(|q| q.borrow_mut().clear());
    SEEN.with(|s| *s.borrow_mut() = Seen::default());
    Rig {
        feed,
        node,
        collect,
    }
}

impl Rig {
    /// Steps feed, correction, collector at `t`: the chunks and events sent in this step.
    fn tick(&mut self, t: u64) -> (Vec<ActionChunk>, Vec<CorrectionEvent>) {
        self.feed.step_at(t).unwrap();
        self.node.step_at(t).unwrap();
        self.collect.step_at(t).unwrap();
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            (
                std::mem::take(&mut s.actions),
                std::mem::take(&mut s.events),
            )
        })
    }
}

fn queue(s: Sample) {
    QUEUE.with(|q| q.borrow_mut().push_back(s));
}

// ---------------------------------------------------------------------------------------------
// Poses and the formula, computed here (quaternions x, y, z, w; Hamilton products).

/// Rotation by `angle` about `axis` (normalised here).
fn rot(axis: [f64; 3], angle: f64) -> [f64; 4] {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let s = (angle / 2.0).sin() / n;
    [axis[0] * s, axis[1] * s, axis[2] * s, (angle / 2.0).cos()]
}

/// a * b.
fn qmul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

fn neg(q: [f64; 4]) -> [f64; 4] {
    q.map(|v| -v)
}

/// A human (retargeting) or robot pose: wrists in each arm's base frame and LEAP joints.
#[derive(Debug, Clone, Copy)]
struct Body {
    position: [[f64; 3]; 2],
    orientation: [[f64; 4]; 2],
    hands: [[f64; LEAP_JOINTS]; 2],
}

/// The human's motion between two samples.
#[derive(Debug, Clone, Copy)]
struct Motion {
    dp: [[f64; 3]; 2],
    axis: [[f64; 3]; 2],
    angle: [f64; 2],
    dj: [[f64; LEAP_JOINTS]; 2],
}

impl Body {
    /// This pose moved by `m`: positions plus dp, orientations R * q (base frame), hands plus dJ.
    fn moved(&self, m: &Motion) -> Body {
        let mut b = *self;
        for s in 0..2 {
            for k in 0..3 {
                b.position[s][k] += m.dp[s][k];
            }
            b.orientation[s] = qmul(rot(m.axis[s], m.angle[s]), self.orientation[s]);
            for j in 0..LEAP_JOINTS {
                b.hands[s][j] += m.dj[s][j];
            }
        }
        b
    }

    fn command(&self, t: u64) -> RobotCommand {
        let mut c = RobotCommand::zeroed();
        c.header.capture_ns = t;
        c.header.origin_ns = t - 3 * MS;
        c.mode = command_mode::TRACK;
        for s in 0..2 {
            c.arms[s].ee_position = self.position[s];
            c.arms[s].ee_orientation = self.orientation[s];
        }
        c.hands = self.hands;
        c
    }

    fn state(&self, t: u64) -> RobotState {
        let mut r = RobotState::zeroed();
        r.header.capture_ns = t;
        r.header.origin_ns = t - MS;
        for s in 0..2 {
            r.arms[s].joints = [0.1 * s as f64; ARM_JOINTS];
            r.arms[s].ee_position = self.position[s];
            r.arms[s].ee_orientation = self.orientation[s];
        }
        r.hands = self.hands;
        r
    }

    fn goal(&self) -> Goal {
        Goal {
            position: self.position,
            orientation: self.orientation,
            hands: self.hands,
        }
    }
}

fn limits() -> [Limits; 2] {
    [Limits::leap(HandSide::Left), Limits::leap(HandSide::Right)]
}

/// Hand joints at `f` of the way from each joint's lower to its upper limit.
fn hands_at(f: [f64; 2]) -> [[f64; LEAP_JOINTS]; 2] {
    let l = limits();
    // A little variation per joint, staying well inside the limits.
    [0, 1].map(|s| {
        std::array::from_fn(|j| {
            let fj = f[s] + 0.01 * (j % 5) as f64;
            l[s].lower[j] + fj * (l[s].upper[j] - l[s].lower[j])
        })
    })
}

/// The human when the rollout starts.
fn human_ref() -> Body {
    Body {
        position: [[0.35, 0.12, 0.42], [0.33, -0.1, 0.47]],
        orientation: [rot([1.0, 2.0, 3.0], 0.7), rot([-1.0, 0.5, 2.0], 2.0)],
        hands: hands_at([0.4, 0.45]),
    }
}

/// A known motion: left wrist +(0.01, -0.02, 0.03) and 0.1 rad about z, right wrist
/// +(-0.015, 0.005, 0.02) and 0.2 rad about (1, 1, 0); hands by a known dJ.
fn motion() -> Motion {
    let dj = [
        std::array::from_fn(|j| 0.02 * (j as f64 - 7.5)),
        std::array::from_fn(|j| -0.03 + 0.004 * j as f64),
    ];
    Motion {
        dp: [[0.01, -0.02, 0.03], [-0.015, 0.005, 0.02]],
        axis: [[0.0, 0.0, 1.0], [1.0, 1.0, 0.0]],
        angle: [0.1, 0.2],
        dj,
    }
}

/// Another known motion (for a second human sample).
fn motion2() -> Motion {
    let dj = [
        std::array::from_fn(|j| -0.01 * (j % 3) as f64),
        [0.05; LEAP_JOINTS],
    ];
    Motion {
        dp: [[-0.004, 0.011, -0.007], [0.02, 0.0, -0.012]],
        axis: [[0.0, 1.0, 0.0], [0.3, -0.2, 1.0]],
        angle: [-0.15, 0.05],
        dj,
    }
}

/// The policy's goals: three rows, each wrist and hand a little apart.
fn policy_goals() -> Vec<Body> {
    (0..3)
        .map(|r| {
            let r = r as f64;
            Body {
                position: [
                    [0.30 + 0.01 * r, -0.02 * r, 0.45],
                    [0.32, 0.03, 0.50 - 0.01 * r],
                ],
                orientation: [
                    rot([0.2, 1.0, -0.4], 0.5 + 0.1 * r),
                    rot([1.0, -0.3, 0.6], -1.1 + 0.2 * r),
                ],
                hands: hands_at([0.3 + 0.05 * r, 0.5 - 0.05 * r]),
            }
        })
        .collect()
}

/// A policy chunk of `goals` (rows from `Goal::to_action`), stamped as a policy chunk is.
fn policy_chunk(goals: &[Body], capture: u64) -> Box<ActionChunk> {
    let mut c = Box::new(ActionChunk::zeroed());
    c.horizon = goals.len() as u32;
    c.execute = 2;
    c.header.capture_ns = capture;
    c.header.origin_ns = capture - 40 * MS;
    c.observation_ns = [capture - 100 * MS, capture - 50 * MS, capture, 0];
    for (row, g) in c.actions.iter_mut().zip(goals) {
        *row = g.goal().to_action();
    }
    // Rows past the horizon: not goals, and must pass untouched.
    for row in &mut c.actions[goals.len()..] {
        *row = [0.25; ACTION_DIM];
    }
    c
}

/// The expected row: `goal` moved by the human's `m` scaled by alpha (wrists) and beta (hands),
/// the hands clamped to the LEAP limits. Positions, quaternions w, x, y, z (w >= 0), hands.
fn expected_row(goal: &Body, m: &Motion, alpha: f64, beta: f64) -> [f64; ACTION_DIM] {
    let l = limits();
    let mut a = [0.0; ACTION_DIM];
    for s in 0..2 {
        for k in 0..3 {
            a[3 * s + k] = goal.position[s][k] + alpha * m.dp[s][k];
        }
        let mut q = qmul(rot(m.axis[s], alpha * m.angle[s]), goal.orientation[s]);
        if q[3] < 0.0 {
            q = neg(q);
        }
        let [x, y, z, w] = q;
        a[6 + 4 * s..10 + 4 * s].copy_from_slice(&[w, x, y, z]);
        for j in 0..LEAP_JOINTS {
            a[14 + 16 * s + j] =
                (goal.hands[s][j] + beta * m.dj[s][j]).clamp(l[s].lower[j], l[s].upper[j]);
        }
    }
    a
}

/// Every value of `got` within f32 precision of `want`.
fn assert_row(got: &[f32; ACTION_DIM], want: &[f64; ACTION_DIM], what: &str) {
    for i in 0..ACTION_DIM {
        let tol = 4.0 * f64::from(f32::EPSILON) * want[i].abs().max(1.0);
        assert!(
            (f64::from(got[i]) - want[i]).abs() <= tol,
            "{what}: value {i} is {}, expected {} (difference {:e})",
            got[i],
            want[i],
            f64::from(got[i]) - want[i]
        );
    }
}

/// The chunk's stamps and sizes equal `want`'s.
fn assert_stamps(got: &ActionChunk, want: &ActionChunk, what: &str) {
    assert_eq!(got.header.capture_ns, want.header.capture_ns, "{what}");
    assert_eq!(got.header.origin_ns, want.header.origin_ns, "{what}");
    assert_eq!(got.observation_ns, want.observation_ns, "{what}");
    assert_eq!(
        (got.horizon, got.execute),
        (want.horizon, want.execute),
        "{what}"
    );
}

fn bits(c: &ActionChunk) -> Vec<u32> {
    c.actions.iter().flatten().map(|v| v.to_bits()).collect()
}

/// The chunk's actions bit for bit those of `want`.
fn assert_bit_for_bit(got: &ActionChunk, want: &ActionChunk, what: &str) {
    assert_stamps(got, want, what);
    let (g, w) = (bits(got), bits(want));
    if let Some(i) = (0..g.len()).find(|&i| g[i] != w[i]) {
        panic!(
            "{what}: value {i} (row {}) is {}, passed through it would be {}",
            i / ACTION_DIM,
            f32::from_bits(g[i]),
            f32::from_bits(w[i])
        );
    }
}

fn assert_mark(e: &CorrectionEvent, kind: u32, note: &str, capture: Option<u64>, what: &str) {
    assert_eq!(e.kind, kind, "{what}: {e:?}");
    assert_eq!(e.note.as_str(), note, "{what}: {e:?}");
    assert_eq!(e.source.as_str(), "control.correction", "{what}");
    if let Some(c) = capture {
        assert_eq!(e.header.capture_ns, c, "{what}: the mark's stamp");
    }
}

/// Checks a residual output: every row of `chunk` corrected by `m`, stamps kept, and exactly one
/// `residual` MARK with the chunk's capture stamp.
fn assert_residual(
    out: &(Vec<ActionChunk>, Vec<CorrectionEvent>),
    chunk: &ActionChunk,
    goals: &[Body],
    m: &Motion,
    (alpha, beta): (f64, f64),
    what: &str,
) {
    let (chunks, events) = out;
    assert_eq!(chunks.len(), 1, "{what}: one corrected chunk");
    let c = &chunks[0];
    assert_stamps(c, chunk, what);
    for (r, g) in goals.iter().enumerate() {
        assert_row(
            &c.actions[r],
            &expected_row(g, m, alpha, beta),
            &format!("{what}: row {r}"),
        );
    }
    // Past the horizon: untouched.
    assert_eq!(
        &c.actions[goals.len()..],
        &chunk.actions[goals.len()..],
        "{what}"
    );
    assert_eq!(events.len(), 1, "{what}: one mark: {events:?}");
    assert_mark(
        &events[0],
        correction_kind::MARK,
        "residual",
        Some(chunk.header.capture_ns),
        what,
    );
}

// ---------------------------------------------------------------------------------------------
// Residual mode.

/// The rollout's first human sample, then a moved one, then a policy chunk: corrected by the
/// formula.
fn residual_case(name: &str, alpha: f64, beta: f64) {
    let mut r = rig(name, json!({ "alpha": alpha, "beta": beta }));
    let h0 = human_ref();
    let m = motion();
    // The first human sample: the reference. No chunk yet: nothing to send.
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    let out = r.tick(at(0));
    assert!(out.0.is_empty() && out.1.is_empty(), "{out:?}");
    // The human moves; still no chunk.
    queue(Sample::Human(Box::new(h0.moved(&m).command(at(10)))));
    let out = r.tick(at(10));
    assert!(out.0.is_empty() && out.1.is_empty(), "{out:?}");
    // The policy's chunk: corrected by the human's motion since the reference.
    let goals = policy_goals();
    let chunk = policy_chunk(&goals, at(15));
    queue(Sample::Chunk(chunk.clone()));
    let out = r.tick(at(20));
    assert_residual(&out, &chunk, &goals, &m, (alpha, beta), name);
    assert!(!r.node.operator().teleop());
}

#[test]
fn residual_correction_follows_the_formula_alpha_1_beta_0_05() {
    residual_case("res1", 1.0, 0.05);
}

#[test]
fn residual_correction_follows_the_formula_alpha_0_5_beta_0_1() {
    residual_case("res05", 0.5, 0.1);
}

#[test]
fn the_defaults_are_alpha_1_and_beta_0_05() {
    let mut r = rig("defaults", json!({}));
    let h0 = human_ref();
    let m = motion();
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    r.tick(at(0));
    let goals = policy_goals();
    let chunk = policy_chunk(&goals, at(5));
    queue(Sample::Human(Box::new(h0.moved(&m).command(at(10)))));
    queue(Sample::Chunk(chunk.clone()));
    let out = r.tick(at(10));
    assert_residual(&out, &chunk, &goals, &m, (1.0, 0.05), "defaults");
}

/// A human whose quaternions changed sign (the same rotations: -q is q) while rotating: the
/// correction must scale the rotation the human made (0.1 rad about z), not the long way round.
/// A retargeting or a tracker that keeps w >= 0 flips the sign whenever w crosses zero.
#[test]
fn a_sign_flipped_human_quaternion_scales_the_short_rotation() {
    let (alpha, beta) = (0.5, 0.05);
    let mut r = rig("signflip", json!({ "alpha": alpha, "beta": beta }));
    let h0 = human_ref();
    let m = motion();
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    r.tick(at(0));
    let mut h1 = h0.moved(&m);
    for q in &mut h1.orientation {
        *q = neg(*q);
    }
    queue(Sample::Human(Box::new(h1.command(at(10)))));
    let goals = policy_goals();
    let chunk = policy_chunk(&goals, at(10));
    queue(Sample::Chunk(chunk.clone()));
    let out = r.tick(at(10));
    assert_residual(&out, &chunk, &goals, &m, (alpha, beta), "sign flip");
}

#[test]
fn a_hand_delta_past_a_limit_is_clamped_to_the_limit() {
    let beta = 0.05;
    let mut r = rig("clamp", json!({ "alpha": 1.0, "beta": beta }));
    let l = limits();
    let h0 = human_ref();
    // Goals with three joints 0.002 rad inside their limits, and a human moving them 1 rad
    // outward (0.05 rad after beta): past the limit.
    let mut goals = policy_goals();
    for g in &mut goals {
        g.hands[0][3] = l[0].upper[3] - 0.002;
        g.hands[1][7] = l[1].lower[7] + 0.002;
        g.hands[1][0] = l[1].upper[0] - 0.002;
    }
    let mut m = motion();
    m.dj[0][3] = 1.0;
    m.dj[1][7] = -1.0;
    m.dj[1][0] = 1.0;
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    r.tick(at(0));
    queue(Sample::Human(Box::new(h0.moved(&m).command(at(10)))));
    let chunk = policy_chunk(&goals, at(10));
    queue(Sample::Chunk(chunk.clone()));
    let out = r.tick(at(10));
    assert_residual(&out, &chunk, &goals, &m, (1.0, beta), "clamp");
    for (row, a) in out.0[0].actions[..goals.len()].iter().enumerate() {
        assert_eq!(a[14 + 3], l[0].upper[3] as f32, "row {row}: left joint 3");
        assert_eq!(
            a[14 + 16 + 7],
            l[1].lower[7] as f32,
            "row {row}: right joint 7"
        );
        assert_eq!(a[14 + 16], l[1].upper[0] as f32, "row {row}: right joint 0");
    }
}

#[test]
fn without_human_motion_the_chunk_passes_bit_for_bit_unmarked() {
    let mut r = rig("still", json!({ "alpha": 1.0, "beta": 0.05 }));
    let h0 = human_ref();
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    r.tick(at(0));
    // A chunk whose rows are not in Goal's canonical form (quaternions not unit, w < 0): a
    // decode and re-encode would change their bits.
    let goals = policy_goals();
    let mut chunk = policy_chunk(&goals, at(5));
    for row in &mut chunk.actions[..goals.len()] {
        for v in &mut row[6..14] {
            *v *= -0.98;
        }
    }
    // The human again, at the same pose (a new sample), with the chunk.
    queue(Sample::Human(Box::new(h0.command(at(10)))));
    queue(Sample::Chunk(chunk.clone()));
    let (chunks, events) = r.tick(at(10));
    assert_eq!(chunks.len(), 1);
    assert_bit_for_bit(&chunks[0], &chunk, "no motion");
    assert!(events.is_empty(), "zero deltas are not marked: {events:?}");
    // Another still sample re-sends it, unchanged and unmarked.
    queue(Sample::Human(Box::new(h0.command(at(20)))));
    let (chunks, events) = r.tick(at(20));
    assert_eq!(chunks.len(), 1);
    assert_bit_for_bit(&chunks[0], &chunk, "no motion, re-sent");
    assert!(events.is_empty(), "{events:?}");
    // A step with nothing new sends nothing.
    let (chunks, events) = r.tick(at(30));
    assert!(chunks.is_empty() && events.is_empty());
}

#[test]
fn a_new_human_sample_resends_the_chunk_with_the_new_correction() {
    let (alpha, beta) = (0.5, 0.1);
    let mut r = rig("resend", json!({ "alpha": alpha, "beta": beta }));
    let h0 = human_ref();
    let (m1, m2) = (motion(), motion2());
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    r.tick(at(0));
    let goals = policy_goals();
    let chunk = policy_chunk(&goals, at(5));
    queue(Sample::Human(Box::new(h0.moved(&m1).command(at(10)))));
    queue(Sample::Chunk(chunk.clone()));
    let out = r.tick(at(10));
    assert_residual(&out, &chunk, &goals, &m1, (alpha, beta), "first");
    let first = out.0[0];
    // The human moves on (m2 on top of m1): the same chunk again, corrected by m1 then m2.
    let h2 = h0.moved(&m1).moved(&m2);
    queue(Sample::Human(Box::new(h2.command(at(20)))));
    let out = r.tick(at(20));
    let (chunks, events) = &out;
    assert_eq!(chunks.len(), 1, "re-sent once");
    assert_eq!(events.len(), 1, "{events:?}");
    assert_stamps(&chunks[0], &chunk, "re-sent");
    assert_mark(
        &events[0],
        correction_kind::MARK,
        "residual",
        Some(chunk.header.capture_ns),
        "re-sent",
    );
    let l = limits();
    for (row, g) in goals.iter().enumerate() {
        // The total change since the reference, built here from the two motions.
        let mut want = [0.0; ACTION_DIM];
        for s in 0..2 {
            for k in 0..3 {
                want[3 * s + k] = g.position[s][k] + alpha * (m1.dp[s][k] + m2.dp[s][k]);
            }
            // dq = R2 R1 (q_now = R2 R1 q_ref), scaled by alpha on its angle: the axis and angle
            // of R2 R1 from its quaternion (w > 0 here).
            let dq = qmul(rot(m2.axis[s], m2.angle[s]), rot(m1.axis[s], m1.angle[s]));
            assert!(dq[3] > 0.0);
            let v = (dq[0] * dq[0] + dq[1] * dq[1] + dq[2] * dq[2]).sqrt();
            let angle = 2.0 * v.atan2(dq[3]);
            let axis = [dq[0] / v, dq[1] / v, dq[2] / v];
            let mut q = qmul(rot(axis, alpha * angle), g.orientation[s]);
            if q[3] < 0.0 {
                q = neg(q);
            }
            want[6 + 4 * s..10 + 4 * s].copy_from_slice(&[q[3], q[0], q[1], q[2]]);
            for j in 0..LEAP_JOINTS {
                want[14 + 16 * s + j] = (g.hands[s][j] + beta * (m1.dj[s][j] + m2.dj[s][j]))
                    .clamp(l[s].lower[j], l[s].upper[j]);
            }
        }
        assert_row(
            &chunks[0].actions[row],
            &want,
            &format!("re-sent row {row}"),
        );
    }
    // The rows differ from the first correction's (the new sample counted).
    assert_ne!(bits(&chunks[0]), bits(&first));
}

#[test]
fn stale_or_holding_human_samples_are_not_used() {
    let mut r = rig(
        "stale",
        json!({ "alpha": 1.0, "beta": 0.05, "max_human_age_ms": 100 }),
    );
    let h0 = human_ref();
    let m = motion();
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    r.tick(at(0));
    let goals = policy_goals();
    // A moved human sample 101 ms old at the step: not used, the chunk passes uncorrected.
    let chunk = policy_chunk(&goals, at(200));
    queue(Sample::Human(Box::new(h0.moved(&m).command(at(99)))));
    queue(Sample::Chunk(chunk.clone()));
    let (chunks, events) = r.tick(at(200));
    assert_eq!(chunks.len(), 1);
    assert_bit_for_bit(&chunks[0], &chunk, "stale human");
    assert!(events.is_empty(), "{events:?}");
    // A new policy chunk later: the old human sample is still too old.
    let chunk = policy_chunk(&goals, at(300));
    queue(Sample::Chunk(chunk.clone()));
    let (chunks, events) = r.tick(at(300));
    assert_eq!(chunks.len(), 1);
    assert_bit_for_bit(&chunks[0], &chunk, "stale human, new chunk");
    assert!(events.is_empty(), "{events:?}");
    // A fresh, moved human sample in HOLD mode: not used either (the chunk re-sent as it is).
    let mut hold = h0.moved(&m).command(at(310));
    hold.mode = command_mode::HOLD;
    queue(Sample::Human(Box::new(hold)));
    let (chunks, events) = r.tick(at(310));
    assert!(chunks.len() <= 1);
    for c in &chunks {
        assert_bit_for_bit(c, &chunk, "holding human");
    }
    assert!(events.is_empty(), "{events:?}");
    // The same motion, tracked and fresh: corrected (so the cases above were refusals).
    queue(Sample::Human(Box::new(h0.moved(&m).command(at(320)))));
    let out = r.tick(at(320));
    assert_residual(&out, &chunk, &goals, &m, (1.0, 0.05), "fresh again");
    // A sample exactly max_human_age_ms old at the step is still used (the limit is inclusive).
    queue(Sample::Human(Box::new(h0.moved(&m).command(at(330)))));
    let out = r.tick(at(430));
    assert_residual(&out, &chunk, &goals, &m, (1.0, 0.05), "100 ms old");
}

// ---------------------------------------------------------------------------------------------
// Teleoperation.

fn pedal(kind: u32, t: u64) -> Box<CorrectionEvent> {
    let mut e = Box::new(CorrectionEvent::zeroed());
    e.kind = kind;
    e.targets = 0xF;
    e.source = FrameName::new("pedal");
    e.header.capture_ns = t;
    e
}

/// The robot: its wrists away from the human's and from the policy's goals.
fn robot_at(k: f64) -> Body {
    Body {
        position: [[0.31 + k, 0.05, 0.40], [0.29, -0.06 - k, 0.44]],
        orientation: [rot([0.5, -1.0, 0.2], 1.3 + k), rot([0.0, 0.4, 1.0], -0.6)],
        hands: hands_at([0.6, 0.2]),
    }
}

/// A teleoperation chunk: one step, the robot's wrists at the switch moved by `m` (alpha 1), the
/// human's hands, stamped with the human sample.
fn assert_teleop(
    out: &(Vec<ActionChunk>, Vec<CorrectionEvent>),
    robot: &Body,
    m: &Motion,
    human: &RobotCommand,
    what: &str,
) {
    let (chunks, events) = out;
    assert_eq!(chunks.len(), 1, "{what}: one teleoperation chunk");
    let c = &chunks[0];
    assert_eq!((c.horizon, c.execute), (1, 1), "{what}");
    assert_eq!(c.header.capture_ns, human.header.capture_ns, "{what}");
    assert_eq!(c.header.origin_ns, human.header.origin_ns, "{what}");
    let mut want = expected_row(robot, m, 1.0, 0.0);
    for s in 0..2 {
        for j in 0..LEAP_JOINTS {
            want[14 + 16 * s + j] = human.hands[s][j];
        }
    }
    assert_row(&c.actions[0], &want, what);
    // The hands are the human's, exactly (to f32).
    for s in 0..2 {
        for j in 0..LEAP_JOINTS {
            assert_eq!(
                c.actions[0][14 + 16 * s + j],
                human.hands[s][j] as f32,
                "{what}: hand {s} joint {j}"
            );
        }
    }
    let marks: Vec<_> = events
        .iter()
        .filter(|e| e.kind == correction_kind::MARK)
        .collect();
    assert_eq!(marks.len(), 1, "{what}: {events:?}");
    assert_mark(
        marks[0],
        correction_kind::MARK,
        "teleop",
        Some(human.header.capture_ns),
        what,
    );
}

fn no_motion() -> Motion {
    Motion {
        dp: [[0.0; 3]; 2],
        axis: [[0.0, 0.0, 1.0]; 2],
        angle: [0.0; 2],
        dj: [[0.0; LEAP_JOINTS]; 2],
    }
}

#[test]
fn the_pedal_switches_to_teleoperation_and_back() {
    let (alpha, beta) = (0.5, 0.1);
    let mut r = rig("teleop", json!({ "alpha": alpha, "beta": beta }));
    let h0 = human_ref();
    let goals = policy_goals();
    // Residual mode: the reference, a policy chunk, and a human motion correcting it.
    let c1 = policy_chunk(&goals, at(0));
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    queue(Sample::State(Box::new(robot_at(0.0).state(at(0)))));
    queue(Sample::Chunk(c1.clone()));
    let (chunks, _) = r.tick(at(0));
    assert_eq!(chunks.len(), 1);
    assert_bit_for_bit(&chunks[0], &c1, "c1 before any motion");
    let m1 = motion();
    let h1 = h0.moved(&m1);
    queue(Sample::Human(Box::new(h1.command(at(10)))));
    let out = r.tick(at(10));
    assert_residual(&out, &c1, &goals, &m1, (alpha, beta), "residual before");

    // START: the robot (this state) and the human (this sample) at the switch.
    let robot = robot_at(0.02);
    let h2 = h1.moved(&motion2());
    queue(Sample::State(Box::new(robot.state(at(20)))));
    queue(Sample::Human(Box::new(h2.command(at(20)))));
    queue(Sample::Pedal(pedal(correction_kind::START, at(20))));
    let out = r.tick(at(20));
    assert!(r.node.operator().teleop());
    let starts: Vec<_> = out
        .1
        .iter()
        .filter(|e| e.kind == correction_kind::START)
        .collect();
    assert_eq!(starts.len(), 1, "{:?}", out.1);
    assert_mark(
        starts[0],
        correction_kind::START,
        "teleop on",
        None,
        "start",
    );
    assert_eq!(out.1.len(), 2, "START and the teleop MARK: {:?}", out.1);
    // At the switch the human has not moved since: the robot's own wrists, the human's hands.
    assert_teleop(
        &out,
        &robot,
        &no_motion(),
        &h2.command(at(20)),
        "at the switch",
    );

    // The human moves; the robot has moved meanwhile (a new state), and the policy answers: the
    // goal is the robot's wrists *at the switch* moved by the human's change; the policy's chunk
    // is kept back.
    let m3 = motion();
    let h3 = h2.moved(&m3);
    let c2 = policy_chunk(&goals[..2], at(30));
    queue(Sample::State(Box::new(robot_at(0.05).state(at(30)))));
    queue(Sample::Human(Box::new(h3.command(at(30)))));
    queue(Sample::Chunk(c2.clone()));
    let out = r.tick(at(30));
    assert_teleop(&out, &robot, &m3, &h3.command(at(30)), "teleop");
    assert_eq!(out.1.len(), 1, "{:?}", out.1);
    // Another motion on top.
    let m4 = motion2();
    let h4 = h3.moved(&m4);
    queue(Sample::Human(Box::new(h4.command(at(40)))));
    let out = r.tick(at(40));
    let (chunks, _) = &out;
    assert_eq!(chunks.len(), 1);
    // The robot at the switch moved by m3 then m4: positions add; rotations R4 R3 q.
    let mut moved_robot = robot;
    for s in 0..2 {
        for k in 0..3 {
            moved_robot.position[s][k] += m3.dp[s][k] + m4.dp[s][k];
        }
        moved_robot.orientation[s] = qmul(
            rot(m4.axis[s], m4.angle[s]),
            qmul(rot(m3.axis[s], m3.angle[s]), robot.orientation[s]),
        );
    }
    assert_teleop(
        &out,
        &moved_robot,
        &no_motion(),
        &h4.command(at(40)),
        "teleop, second sample",
    );
    // Policy chunks during teleoperation: not forwarded; a step without a human sample sends
    // nothing.
    let c3 = policy_chunk(&goals, at(45));
    queue(Sample::Chunk(c3.clone()));
    let out = r.tick(at(50));
    assert!(
        out.0.is_empty(),
        "a policy chunk forwarded in teleoperation"
    );
    assert!(out.1.is_empty(), "{:?}", out.1);

    // END: back to the policy; its newest chunk (c3) at once, uncorrected (the deltas start now).
    let h_end = h4.moved(&motion2());
    queue(Sample::Human(Box::new(h_end.command(at(60)))));
    queue(Sample::Pedal(pedal(correction_kind::END, at(60))));
    let (chunks, events) = r.tick(at(60));
    assert!(!r.node.operator().teleop());
    assert_eq!(events.len(), 1, "{events:?}");
    assert_mark(&events[0], correction_kind::END, "teleop off", None, "end");
    assert_eq!(chunks.len(), 1, "the kept chunk is forwarded at once");
    assert_bit_for_bit(&chunks[0], &c3, "the kept chunk at the END");
    // The human moves after the END: c3 corrected by the motion since the END.
    let m5 = motion();
    queue(Sample::Human(Box::new(h_end.moved(&m5).command(at(70)))));
    let out = r.tick(at(70));
    assert_residual(&out, &c3, &goals, &m5, (alpha, beta), "residual after");
}

#[test]
fn the_end_forwards_the_newest_kept_chunk_even_without_a_human_sample() {
    let mut r = rig("endkeep", json!({}));
    let h0 = human_ref();
    let goals = policy_goals();
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    queue(Sample::State(Box::new(robot_at(0.0).state(at(0)))));
    queue(Sample::Pedal(pedal(correction_kind::START, at(0))));
    let out = r.tick(at(0));
    assert!(r.node.operator().teleop(), "{out:?}");
    // Two chunks during teleoperation: the newer is kept.
    let (ca, cb) = (
        policy_chunk(&goals, at(10)),
        policy_chunk(&goals[..1], at(20)),
    );
    queue(Sample::Chunk(ca));
    assert!(r.tick(at(10)).0.is_empty());
    queue(Sample::Chunk(cb.clone()));
    assert!(r.tick(at(20)).0.is_empty());
    queue(Sample::Pedal(pedal(correction_kind::END, at(30))));
    let (chunks, events) = r.tick(at(30));
    assert_eq!(events.len(), 1, "{events:?}");
    assert_mark(&events[0], correction_kind::END, "teleop off", None, "end");
    assert_eq!(chunks.len(), 1);
    assert_bit_for_bit(&chunks[0], &cb, "the newest kept chunk");
}

#[test]
fn a_start_without_a_robot_state_or_a_human_is_refused() {
    // No robot state.
    let mut r = rig("nostate", json!({}));
    let h0 = human_ref();
    queue(Sample::Human(Box::new(h0.command(at(0)))));
    queue(Sample::Pedal(pedal(correction_kind::START, at(0))));
    let (chunks, events) = r.tick(at(0));
    assert!(chunks.is_empty() && events.is_empty(), "{events:?}");
    assert!(!r.node.operator().teleop());
    assert_eq!(r.node.rejected("invalid_field"), 1);
    // Still residual mode: a chunk and a motion are corrected.
    let goals = policy_goals();
    let chunk = policy_chunk(&goals, at(10));
    let m = motion();
    queue(Sample::Human(Box::new(h0.moved(&m).command(at(10)))));
    queue(Sample::Chunk(chunk.clone()));
    let out = r.tick(at(10));
    assert_residual(&out, &chunk, &goals, &m, (1.0, 0.05), "after the refusal");

    // A robot state but no human sample at all.
    let mut r = rig("nohuman", json!({}));
    queue(Sample::State(Box::new(robot_at(0.0).state(at(0)))));
    queue(Sample::Pedal(pedal(correction_kind::START, at(0))));
    let (chunks, events) = r.tick(at(0));
    assert!(chunks.is_empty() && events.is_empty(), "{events:?}");
    assert!(!r.node.operator().teleop());
    assert_eq!(r.node.rejected("invalid_field"), 1);
    // A chunk passes as the policy sent it.
    let chunk = policy_chunk(&goals, at(10));
    queue(Sample::Chunk(chunk.clone()));
    let (chunks, _) = r.tick(at(10));
    assert_eq!(chunks.len(), 1);
    assert_bit_for_bit(&chunks[0], &chunk, "no human");
}

// ---------------------------------------------------------------------------------------------
// Config.

#[test]
fn config_errors_name_their_field() {
    let catalog = dexflow_operators::Builtins;
    use dexflow_runtime::catalog::Catalog;
    for (config, field) in [
        (json!({ "alpha": 1.5 }), "alpha"),
        (json!({ "alpha": -0.1 }), "alpha"),
        (json!({ "beta": 2.0 }), "beta"),
        // JSON has no NaN: null is what a NaN serialises to.
        (json!({ "beta": null }), "beta"),
        (json!({ "max_human_age_ms": 0 }), "max_human_age_ms"),
        (json!({ "bogus": 1 }), "bogus"),
    ] {
        let e = catalog
            .describe("control.correction", &config)
            .unwrap()
            .unwrap_err();
        let text = format!("{e:?}");
        assert!(text.contains(field), "{config}: {text}");
    }
    // A good config describes.
    assert!(
        catalog
            .describe("control.correction", &json!({ "alpha": 0.0, "beta": 1.0 }))
            .unwrap()
            .is_ok()
    );
    // A real NaN (from a config built in code) names the field too.
    for (alpha, beta, field) in [(f64::NAN, 0.05, "alpha"), (1.0, f64::NAN, "beta")] {
        let config = CorrectionConfig {
            alpha,
            beta,
            max_human_age_ms: 200.0,
            max_handback_age_ms: 300.0,
        };
        let e = <Correction as Operator>::new(config, &mut PortDecl::new()).unwrap_err();
        assert!(e.to_string().contains(field), "{e}");
    }
}
