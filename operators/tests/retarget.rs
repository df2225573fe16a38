//! `retarget.dexcap` hosted on the `local` backend between a feeding and a collecting node:
//!
//! 1. the simulated rig's script (both hands and wrists, 12 s at 20 Hz): every joint within its
//!    model's limits, HOLD until both sides had a sample and TRACK after, the status' fingertip
//!    errors those of the commanded joints, and the error figures within measured bounds;
//! 2. glove frames whose targets are exactly LEAP fingertips at known joints: reached to a
//!    fraction of a millimetre, unflagged, without jumps;
//! 3. a NaN glove frame and a long quaternion rejected and counted without a trace, a stale side
//!    held exactly and flagged while the other follows;
//! 4. a wrist 10 m away flagged UNREACHABLE with the joints in their limits, an invalid one held;
//! 5. config errors naming the field;
//! 6. the default mapping against the flat LEAP hand, and its left/right mirror symmetry;
//! 7. hot swap: the state frozen by a running node and moved as JSON into a fresh one on the same
//!    services: with the same config the new node's commands equal the old node's bit for bit;
//!    with another config it holds the old node's last joints in TRACK, then solves from them
//!    within the hand's motion bound (a cold start holds the rest pose in HOLD instead).
//!
//! Hosts are stepped on one thread, so nothing here waits, and no figure is a wall-clock duration.

// Sides and fingers index several parallel arrays ([side][finger]) at once.
#![allow(clippy::needless_range_loop)]

mod support;
use support::{iox_config, launch};

use std::cell::RefCell;
use std::collections::VecDeque;

use dexflow_kinematics::hand_ik::{HandIk, HandIkConfig};
use dexflow_kinematics::robots::{
    FINGERS, HandSide, LEAP_REST, LEFT_REVERSED_JOINTS, LeapHand, PANDA_READY, Panda,
};
use dexflow_operators::retarget::{
    Retarget, RetargetState, SideMapping, TIP_JOINTS, calibrate_finger_offsets, fingertip_targets,
    leap_rest,
};
use dexflow_operators::sources::sim_rig::hand_model::{self, HandAngles, HandJointPoses};
use dexflow_operators::sources::sim_rig::{Rigid, Scene, SceneState, SimRigConfig, xyzw};
use dexflow_runtime::catalog::{Catalog, ConfigError, PathSegment};
use dexflow_runtime::host::Host;
use dexflow_runtime::launch::NodeLaunch;
use dexflow_runtime::operator::*;
use dexflow_schemas::*;
use glam::{DQuat, DVec3};
use iceoryx2::prelude::*;
use serde_json::json;

// ---------------------------------------------------------------------------------------------
// Hosts: a feed publishing what the test queued, the node under test, a collector.

#[derive(Debug)]
enum Sample {
    Hand(usize, Box<HandJoints>),
    Wrist(usize, Pose),
}

#[derive(Default)]
struct Seen {
    commands: Vec<RobotCommand>,
    status: Vec<RetargetStatus>,
}

thread_local! {
    static QUEUE: RefCell<VecDeque<Sample>> = const { RefCell::new(VecDeque::new()) };
    static SEEN: RefCell<Seen> = RefCell::new(Seen::default());
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
struct Empty {}

/// Publishes whatever the test queued, with the stamps the test chose.
struct Feed {
    hands: [Output<HandJoints>; 2],
    wrists: [Output<Pose>; 2],
}
impl Operator for Feed {
    const KIND: &'static str = "t.feed";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            hands: [p.output("left_hand"), p.output("right_hand")],
            wrists: [p.output("left_wrist"), p.output("right_wrist")],
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        while let Some(s) = QUEUE.with(|q| q.borrow_mut().pop_front()) {
            match s {
                Sample::Hand(i, h) => ctx.send(&self.hands[i], &*h)?,
                Sample::Wrist(i, p) => ctx.send(&self.wrists[i], &p)?,
            }
        }
        Ok(Step::Continue)
    }
}

/// Keeps every command and status it receives.
struct Collect {
    command: QueuedInput<RobotCommand>,
    status: QueuedInput<RetargetStatus>,
}
impl Operator for Collect {
    const KIND: &'static str = "t.collect";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            command: p.queued_input("command"),
            status: p.queued_input("status"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            ctx.for_each(&self.command, |c| s.commands.push(*c));
            ctx.for_each(&self.status, |c| s.status.push(*c));
        });
        Ok(Step::Continue)
    }
}

struct Rig {
    feed: Host<local::Service, Feed>,
    node: Host<local::Service, Retarget>,
    collect: Host<local::Service, Collect>,
}

const INPUTS: [&str; 4] = ["left_hand", "right_hand", "left_wrist", "right_wrist"];

/// Feed -> retarget -> collect; the retarget node is periodic at `rate_hz`, or input-triggered.
fn rig(name: &str, config: serde_json::Value, rate_hz: Option<f64>) -> Rig {
    let cfg = iox_config("dfrt", name);
    let s = |n: &str, o: &str| format!("dexflow/{name}/{n}/{o}");
    let feed_ports: Vec<(&str, String)> = INPUTS.iter().map(|p| (*p, s("feed", p))).collect();
    let feed = Host::launch(
        launch(name, "feed", &[], &feed_ports, serde_json::Value::Null),
        &cfg,
    )
    .unwrap();
    let node = Host::launch(
        NodeLaunch {
            rate_hz,
            ..launch(
                name,
                "retarget",
                &feed_ports,
                &[
                    ("command", s("retarget", "command")),
                    ("status", s("retarget", "status")),
                ],
                config,
            )
        },
        &cfg,
    )
    .unwrap();
    let collect = Host::launch(
        launch(
            name,
            "collect",
            &[
                ("command", s("retarget", "command")),
                ("status", s("retarget", "status")),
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
    /// Publishes the queued samples and steps the three nodes at `t`; the command and status the
    /// retarget node published in this step, if it published.
    fn tick(&mut self, t: u64) -> Option<(RobotCommand, RetargetStatus)> {
        self.feed.step_at(t).unwrap();
        self.node.step_at(t).unwrap();
        self.collect.step_at(t).unwrap();
        taken()
    }
}

/// The command and status the collector took in its last step, if any.
fn taken() -> Option<(RobotCommand, RetargetStatus)> {
    SEEN.with(|s| {
        let mut s = s.borrow_mut();
        let (c, st) = (
            std::mem::take(&mut s.commands),
            std::mem::take(&mut s.status),
        );
        assert_eq!(c.len(), st.len(), "a status with every command");
        assert!(
            c.len() <= 1,
            "at most one command per step, got {}",
            c.len()
        );
        c.first().copied().zip(st.first().copied())
    })
}

fn queue(s: Sample) {
    QUEUE.with(|q| q.borrow_mut().push_back(s));
}

// ---------------------------------------------------------------------------------------------
// Human data: the simulated rig's scene as the rig publishes it.

const MS: u64 = 1_000_000;
/// Tick time of script time 0.
const T0: u64 = 1_000 * MS;
/// 20 Hz.
const TICK: u64 = 50 * MS;

fn at(k: u64) -> u64 {
    T0 + k * TICK
}

const WRIST_NAMES: [&str; 2] = ["left_wrist", "right_wrist"];

/// As `sim_rig`'s `pose_message`.
fn pose_message(side: usize, pose: &Rigid, now: u64) -> Pose {
    let mut p = Pose::zeroed();
    p.header.capture_ns = now;
    p.frame_id = FrameName::new("world");
    p.child_frame_id = FrameName::new(WRIST_NAMES[side]);
    p.position = pose.translation.to_array();
    p.orientation = pose.quat_xyzw();
    p
}

/// As `sim_rig`'s `hand_message`.
fn hand_message(side: usize, joints: &HandJointPoses, now: u64) -> HandJoints {
    let mut m = HandJoints::zeroed();
    m.header.capture_ns = now;
    m.frame_id = FrameName::new("world");
    m.side = side as u32;
    for j in 0..HAND_JOINTS {
        m.positions[j] = joints.positions[j].as_vec3().to_array();
        m.orientations[j] = xyzw(joints.orientations[j]).map(|v| v as f32);
    }
    m
}

/// Queues the glove frame and wrist pose of `side` from `state`, stamped `now`.
fn queue_side(state: &SceneState, side: usize, hand: bool, wrist: bool, now: u64) {
    let h = &state.hands[side];
    if hand {
        queue(Sample::Hand(side, Box::new(hand_message(side, h, now))));
    }
    if wrist {
        queue(Sample::Wrist(side, pose_message(side, &h.wrist(), now)));
    }
}

const SIDES: [HandSide; 2] = [HandSide::Left, HandSide::Right];

fn mapping(side: usize) -> SideMapping {
    SideMapping::default_for(SIDES[side])
}

// ---------------------------------------------------------------------------------------------
// Checks and figures.

struct Models {
    hands: [LeapHand; 2],
    panda: Panda,
}

impl Models {
    fn load() -> Self {
        Models {
            hands: SIDES.map(LeapHand::load),
            panda: Panda::load(),
        }
    }

    /// The LEAP wrist (the flange times the retargeting's mount) at `q`, in the arm's base frame.
    fn wrist(&self, q: &[f64; 7]) -> (DVec3, DQuat) {
        let m = dexflow_operators::retarget::DEFAULT_MOUNT.iso();
        let p = self.panda.model.fk_vec(q)[self.panda.flange].mul(&m);
        (p.t, p.r)
    }

    /// Every joint within its model's limits (no slack) and finite, the end-effector pose finite
    /// and the wrist's pose at the joints.
    fn check_command(&self, c: &RobotCommand, when: &str) {
        for i in 0..2 {
            assert!(
                self.hands[i].model.within_limits(&c.hands[i], 0.0),
                "{when}: hand {i} joints {:?} out of the {:?} hand's limits",
                c.hands[i],
                SIDES[i]
            );
            let arm = &c.arms[i];
            assert!(
                self.panda.model.within_limits(&arm.joints, 0.0),
                "{when}: arm {i} joints {:?} out of the limits",
                arm.joints
            );
            assert_eq!(arm.use_joints, 1, "{when}");
            let (t, r) = self.wrist(&arm.joints);
            let ee = DVec3::from_array(arm.ee_position);
            let [x, y, z, w] = arm.ee_orientation;
            let q = DQuat::from_xyzw(x, y, z, w);
            assert!(
                (ee - t).length() < 1e-9 && q.dot(r).abs() > 1.0 - 1e-9,
                "{when}: arm {i}: end effector {:?} {:?} is not the wrist at the joints ({t}, {r})",
                arm.ee_position,
                arm.ee_orientation
            );
        }
    }

    /// The fingertip errors of hand `side` at joints `q` for the glove frame `h`, mm.
    fn tip_errors(&self, side: usize, q: &[f64; 16], h: &HandJoints) -> [f64; 4] {
        let targets = fingertip_targets(&mapping(side), h);
        let tips = self.hands[side].tip_positions(q);
        std::array::from_fn(|f| (tips[f] - targets[f]).length() * 1000.0)
    }
}

/// The `p` quantile (nearest rank) of a non-empty sample.
fn percentile(v: &[f64], p: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1]
}

/// Median, 95th percentile and maximum.
fn figures(v: &[f64]) -> [f64; 3] {
    [0.5, 0.95, 1.0].map(|p| percentile(v, p))
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

const SIDE_NAMES: [&str; 2] = ["left", "right"];

// ---------------------------------------------------------------------------------------------
// 1. The rig's script.

/// Ticks of script time run: 12 s at 20 Hz.
const SCRIPT_TICKS: u64 = 240;
/// When each stream starts: left hand, left wrist, right hand, right wrist (ticks).
const HAND_START: [u64; 2] = [0, 4];
const WRIST_START: [u64; 2] = [2, 6];
/// The first tick at which both sides have had a valid sample.
const READY_AT: u64 = 6;

/// What the script run measured (tracked frames only, from [`READY_AT`]).
#[derive(Default)]
struct ScriptRun {
    tracked: usize,
    /// Fingertip errors, mm, [side][finger].
    errors: [[Vec<f64>; 4]; 2],
    /// Frames with arm flags 0, per side.
    arm_ok: [usize; 2],
    arm_position_mm: [Vec<f64>; 2],
    arm_orientation_deg: [Vec<f64>; 2],
    /// Frames with each hand flag bit (invalid, unreached, solver failed, collision).
    hand_flags: [[usize; 4]; 2],
    /// Frames with each arm flag bit (unreachable, singular, invalid).
    arm_flags: [[usize; 3]; 2],
    /// Largest joint change from the previous tick, rad, per side.
    hand_step: [Vec<f64>; 2],
    arm_step: [Vec<f64>; 2],
    /// The same as a fraction of what the joint's velocity limit allows in one tick.
    hand_speed: [Vec<f64>; 2],
    arm_speed: [Vec<f64>; 2],
}

/// Feeds both hands and wrists from the rig's script, the streams starting one after the other,
/// and checks every command and status on the way: joints within the limits and finite, HOLD
/// until both sides had a sample and TRACK after, the stamps, and that the status' fingertip
/// errors are those of the commanded joints for the glove frame just sent.
fn run_script(name: &str, config: serde_json::Value) -> ScriptRun {
    let scene = Scene::new(&SimRigConfig::default());
    let models = Models::load();
    let mut rig = rig(name, config, None);
    let mut run = ScriptRun::default();
    let tick_s = TICK as f64 * 1e-9;
    let hand_vmax: [Vec<f64>; 2] = std::array::from_fn(|i| {
        models.hands[i]
            .model
            .velocity_limits()
            .iter()
            .map(|v| v * tick_s)
            .collect()
    });
    let arm_vmax: Vec<f64> = models
        .panda
        .model
        .velocity_limits()
        .iter()
        .map(|v| v * tick_s)
        .collect();
    let speed = |a: &[f64], b: &[f64], vmax: &[f64]| {
        a.iter()
            .zip(b)
            .zip(vmax)
            .map(|((x, y), v)| (x - y).abs() / v)
            .fold(0.0, f64::max)
    };
    let mut previous: Option<RobotCommand> = None;
    for k in 0..SCRIPT_TICKS {
        let now = at(k);
        let state = scene.state_at(k as f64 * tick_s);
        for side in 0..2 {
            queue_side(
                &state,
                side,
                k >= HAND_START[side],
                k >= WRIST_START[side],
                now,
            );
        }
        let (c, s) = rig
            .tick(now)
            .unwrap_or_else(|| panic!("tick {k}: no command although the inputs were fresh"));
        let when = format!("tick {k}");
        models.check_command(&c, &when);
        let mode = if k >= READY_AT {
            command_mode::TRACK
        } else {
            command_mode::HOLD
        };
        assert_eq!(c.mode, mode, "{when}: mode");
        for h in [&c.header, &s.header] {
            assert_eq!(
                (h.capture_ns, h.origin_ns),
                (now, now),
                "{when}: every sample is of now"
            );
        }
        for side in 0..2 {
            let name = SIDE_NAMES[side];
            if k >= HAND_START[side] {
                let h = hand_message(side, &state.hands[side], now);
                let expected = models.tip_errors(side, &c.hands[side], &h);
                for f in 0..4 {
                    let e = s.fingertip_error_mm[side][f];
                    assert!(
                        (e as f64 - expected[f]).abs() < 1e-3,
                        "{when}: {name} {}: the status says {e} mm, the joints give {} mm",
                        FINGERS[f],
                        expected[f]
                    );
                }
                assert_eq!(
                    s.hand_flags[side] & retarget_hand_flags::INVALID_TARGET,
                    0,
                    "{when}"
                );
            } else {
                assert_eq!(
                    s.hand_flags[side],
                    retarget_hand_flags::INVALID_TARGET,
                    "{when}"
                );
                assert!(
                    s.fingertip_error_mm[side].iter().all(|e| e.is_nan()),
                    "{when}"
                );
                assert_eq!(
                    c.hands[side], LEAP_REST,
                    "{when}: the rest pose before any sample"
                );
            }
            if k >= WRIST_START[side] {
                assert!(
                    s.arm_position_error_mm[side].is_finite()
                        && s.arm_orientation_error_deg[side].is_finite(),
                    "{when}"
                );
                assert_eq!(
                    s.arm_flags[side] & retarget_arm_flags::INVALID_TARGET,
                    0,
                    "{when}"
                );
            } else {
                assert_eq!(
                    s.arm_flags[side],
                    retarget_arm_flags::INVALID_TARGET,
                    "{when}"
                );
                assert!(s.arm_position_error_mm[side].is_nan(), "{when}");
                assert_eq!(
                    c.arms[side].joints, PANDA_READY,
                    "{when}: the ready posture"
                );
            }
        }
        if k >= READY_AT {
            run.tracked += 1;
            for side in 0..2 {
                for f in 0..4 {
                    run.errors[side][f].push(s.fingertip_error_mm[side][f] as f64);
                }
                run.arm_ok[side] += usize::from(s.arm_flags[side] == 0);
                run.arm_position_mm[side].push(s.arm_position_error_mm[side] as f64);
                run.arm_orientation_deg[side].push(s.arm_orientation_error_deg[side] as f64);
                for b in 0..4 {
                    run.hand_flags[side][b] += usize::from(s.hand_flags[side] & (1 << b) != 0);
                }
                for b in 0..3 {
                    run.arm_flags[side][b] += usize::from(s.arm_flags[side] & (1 << b) != 0);
                }
            }
        }
        // Joint changes between two tracked ticks (not the first solve of a side).
        if k > READY_AT
            && let Some(p) = &previous
        {
            for side in 0..2 {
                let (h, ph) = (&c.hands[side], &p.hands[side]);
                let (a, pa) = (&c.arms[side].joints, &p.arms[side].joints);
                run.hand_step[side].push(max_abs_diff(h, ph));
                run.arm_step[side].push(max_abs_diff(a, pa));
                run.hand_speed[side].push(speed(h, ph, &hand_vmax[side]));
                run.arm_speed[side].push(speed(a, pa, &arm_vmax));
            }
        }
        previous = Some(c);
    }
    run.print();
    run
}

impl ScriptRun {
    fn fingertip(&self, side: usize, f: usize) -> [f64; 3] {
        figures(&self.errors[side][f])
    }
    fn arm_ok_fraction(&self, side: usize) -> f64 {
        self.arm_ok[side] as f64 / self.tracked as f64
    }
    fn print(&self) {
        println!("{} tracked frames", self.tracked);
        for side in 0..2 {
            let name = SIDE_NAMES[side];
            for f in 0..4 {
                let [m, p, x] = self.fingertip(side, f);
                println!(
                    "{name:>5} {:>6}: fingertip error median {m:7.2} mm, p95 {p:7.2} mm, max {x:7.2} mm",
                    FINGERS[f]
                );
            }
            let pos = figures(&self.arm_position_mm[side]);
            let ori = figures(&self.arm_orientation_deg[side]);
            println!(
                "{name:>5} arm: flags 0 in {:.3} of the frames; flange error median/p95/max {:.1}/{:.1}/{:.1} mm, {:.1}/{:.1}/{:.1} deg; frames flagged [unreachable, singular, invalid] {:?}",
                self.arm_ok_fraction(side),
                pos[0],
                pos[1],
                pos[2],
                ori[0],
                ori[1],
                ori[2],
                self.arm_flags[side]
            );
            println!(
                "{name:>5} hand: frames flagged [invalid, unreached, solver_failed, collision] {:?}",
                self.hand_flags[side]
            );
            let row = |v: &[f64]| [percentile(v, 0.5), percentile(v, 0.99), figures(v)[2]];
            let (h, a) = (row(&self.hand_step[side]), row(&self.arm_step[side]));
            let (hs, as_) = (row(&self.hand_speed[side]), row(&self.arm_speed[side]));
            println!(
                "{name:>5} largest joint change per tick (median, p99, max): hand {:.4} {:.4} {:.4} rad = {:.2} {:.2} {:.2} of the velocity limit; arm {:.4} {:.4} {:.4} rad = {:.2} {:.2} {:.2}",
                h[0], h[1], h[2], hs[0], hs[1], hs[2], a[0], a[1], a[2], as_[0], as_[1], as_[2]
            );
        }
    }
}

/// Upper bounds of the fingertip errors on the script, mm: [side][finger] = (median, p95, max).
/// Measured (see the report printed by the test) plus a margin; they catch a regression, such
/// as a median that jumps, not the heuristic mapping's remaining error.
const FINGERTIP_BOUNDS: [[[f64; 3]; 4]; 2] = [
    // left (measured 0.00 / 0.00 / 0.00 for the fingers, 0.09 / 0.09 / 0.09 for the thumb)
    [
        [0.5, 1.0, 2.0],
        [0.5, 1.0, 2.0],
        [0.5, 1.0, 2.0],
        [1.0, 2.0, 3.0],
    ],
    // right (measured with the velocity bound: index 0.10 / 0.22 / 4.3, middle 0.04 / 0.08 / 1.4,
    // ring 0.13 / 0.24 / 2.3, thumb 14.2 / 39.0 / 142; the thumb's maxima are branch changes taken
    // at the hand's velocity limit, which pass through poses far from the target for a few ticks)
    [
        [1.0, 2.0, 15.0],
        [1.0, 2.0, 15.0],
        [1.0, 2.0, 15.0],
        [25.0, 52.0, 190.0],
    ],
];

#[test]
fn sim_rig_script_retargets_within_limits() {
    let run = run_script("script", serde_json::Value::Null);
    assert_eq!(run.tracked, (SCRIPT_TICKS - READY_AT) as usize);
    for side in 0..2 {
        for f in 0..4 {
            let got = run.fingertip(side, f);
            let bound = FINGERTIP_BOUNDS[side][f];
            for (i, what) in ["median", "p95", "max"].iter().enumerate() {
                assert!(
                    got[i] <= bound[i],
                    "{} {}: fingertip error {what} {:.2} mm above {} mm",
                    SIDE_NAMES[side],
                    FINGERS[f],
                    got[i],
                    bound[i]
                );
            }
        }
        // Neither the solver nor the input fails on the script.
        assert_eq!(run.hand_flags[side][0], 0, "{}: invalid", SIDE_NAMES[side]);
        assert_eq!(
            run.hand_flags[side][2], 0,
            "{}: solver failed",
            SIDE_NAMES[side]
        );
        assert_eq!(run.arm_flags[side][2], 0, "{}: invalid", SIDE_NAMES[side]);
        // The arms' figures: no worse than measured.
        let pos = figures(&run.arm_position_mm[side]);
        let ori = figures(&run.arm_orientation_deg[side]);
        assert!(
            pos[2] < 80.0 && ori[2] < 50.0,
            "{}: flange {pos:?} mm {ori:?} deg",
            SIDE_NAMES[side]
        );
    }
    // Unreached fingertips: the left hand idles within reach; the right reaches and grasps.
    assert!(
        run.hand_flags[0][1] <= 10,
        "left unreached in {} frames",
        run.hand_flags[0][1]
    );
    assert!(
        run.hand_flags[1][1] <= 210,
        "right unreached in {} frames",
        run.hand_flags[1][1]
    );
    assert!(
        run.arm_ok_fraction(1) >= 0.95,
        "right arm reached in {:.3}",
        run.arm_ok_fraction(1)
    );
    // The idle left hand moves smoothly (a regression bound; the test below checks both hands
    // against the velocity limit).
    assert!(
        percentile(&run.hand_step[0], 0.99) < 0.1,
        "left hand p99 change {:.3} rad per tick",
        percentile(&run.hand_step[0], 0.99)
    );
}

/// Joint changes per tick against the velocity limits (LEAP: 8.48 rad/s, i.e. 0.42 rad per 50 ms
/// tick; Panda: 2.175 / 2.61 rad/s).
#[test]
fn sim_rig_script_joints_move_within_the_velocity_limits() {
    // The hands are bounded by the operator (`max_hand_speed`, the URDF's 8.48 rad/s): never
    // faster. The arms follow the human wrist as it moves (the rig's reach is faster than a
    // Panda joint may turn at times); the controller downstream limits them, so here they are
    // only kept from regressing (measured max 2.1 of the limit).
    let run = run_script("smooth", serde_json::Value::Null);
    for side in 0..2 {
        let v = &run.hand_speed[side];
        let max = figures(v)[2];
        assert!(
            max <= 1.0 + 1e-6,
            "{} hand: joint change per tick max {max:.3} of the velocity limit",
            SIDE_NAMES[side]
        );
        let v = &run.arm_speed[side];
        let max = figures(v)[2];
        assert!(
            max <= 3.0,
            "{} arm: joint change per tick max {max:.2} of the velocity limit",
            SIDE_NAMES[side]
        );
    }
}

/// The rig's wrists are within the arms' reach (checked first: with the operator's arm IK
/// settings and restarts every one of them is solved to convergence), so they should be tracked.
#[test]
fn sim_rig_wrists_are_tracked_by_the_arms() {
    use dexflow_kinematics::Iso;
    use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig};
    let scene = Scene::new(&SimRigConfig::default());
    let config = ArmIkConfig {
        mount: dexflow_operators::retarget::DEFAULT_MOUNT,
        ..ArmIkConfig::default()
    };
    let mut ik = ArmIk::new(Panda::load(), config).unwrap();
    for side in 0..2 {
        let base = mapping(side).arm_base;
        let [x, y, z, w] = base.orientation;
        let base = Iso::new(
            DQuat::from_xyzw(x, y, z, w),
            DVec3::from_array(base.position),
        );
        let reachable = (READY_AT..SCRIPT_TICKS)
            .filter(|&k| {
                let wrist = scene.state_at(k as f64 * 0.05).hands[side].wrist();
                let target = base
                    .inverse()
                    .mul(&Iso::new(wrist.rotation, wrist.translation));
                ik.solve_wrist_with_restarts(&target, &PANDA_READY, 64)
                    .reachable
            })
            .count();
        println!("{}: {reachable} of the wrists reachable", SIDE_NAMES[side]);
        assert_eq!(reachable, (SCRIPT_TICKS - READY_AT) as usize);
    }
    let run = run_script("arms", serde_json::Value::Null);
    for side in 0..2 {
        assert!(
            run.arm_ok_fraction(side) >= 0.9,
            "{} arm: flags 0 in {:.3} of the frames",
            SIDE_NAMES[side],
            run.arm_ok_fraction(side)
        );
    }
}

/// Before any sample of a side the command holds the rest pose, which must be within that side's
/// hand's limits too.
#[test]
fn hold_before_the_first_sample_is_within_limits() {
    let scene = Scene::new(&SimRigConfig::default());
    let models = Models::load();
    let mut rig = rig("rest", serde_json::Value::Null, None);
    let state = scene.state_at(0.0);
    queue_side(&state, 1, true, true, T0);
    let (c, s) = rig.tick(T0).expect("a command");
    assert_eq!(c.mode, command_mode::HOLD);
    assert_eq!(s.hand_flags[0], retarget_hand_flags::INVALID_TARGET);
    models.check_command(&c, "before the first left sample");
}

// ---------------------------------------------------------------------------------------------
// 2. Glove frames whose targets are LEAP fingertips.

/// Smooth joint values within the limits of the `side` hand at step `k`: every joint swings about
/// a point inside its range; the left hand is the right one's mirror image (its reversed joints
/// negated), a quarter period later.
fn leap_joints(hand: &LeapHand, k: u64) -> [f64; 16] {
    let (k, sign) = match hand.side {
        HandSide::Right => (k as f64, [1.0; 16]),
        HandSide::Left => {
            let mut s = [1.0; 16];
            for j in LEFT_REVERSED_JOINTS {
                s[j] = -1.0;
            }
            (k as f64 + 10.0, s)
        }
    };
    let right = LeapHand::load(HandSide::Right);
    let (lo, hi) = (right.model.lower(), right.model.upper());
    std::array::from_fn(|j| {
        let phase = 0.5 * k * std::f64::consts::TAU / 40.0 + 0.9 * j as f64;
        let (centre, amplitude) = match j {
            0 | 4 | 8 => (0.0, 0.12),
            12 => (0.55, 0.25),
            13 => (0.5, 0.25),
            _ => (lo[j] + 0.35 * (hi[j] - lo[j]), 0.12 * (hi[j] - lo[j])),
        };
        sign[j] * (centre + amplitude * phase.sin())
    })
}

/// A glove frame whose mapped fingertip targets are `targets`: the wrist (joint 0) at `wrist`,
/// every other joint on the wrist, every orientation the wrist's, and the fingertip joints where
/// the mapping sends them onto the targets. The mapping is affine per finger in the fingertip's
/// position in the wrist frame (`target = offset + scale * (p.x, -p.z, p.y)`), so it is inverted
/// from `fingertip_targets` itself at the wrist and one metre along each axis.
fn glove_for(
    mapping: &SideMapping,
    side: usize,
    wrist: &Rigid,
    targets: &[DVec3; 4],
    now: u64,
) -> HandJoints {
    let mut h = HandJoints::zeroed();
    h.header.capture_ns = now;
    h.frame_id = FrameName::new("world");
    h.side = side as u32;
    let at_wrist = |p: [DVec3; 4]| {
        let mut g = HandJoints::zeroed();
        g.orientations = [[0.0, 0.0, 0.0, 1.0]; HAND_JOINTS];
        for (f, &j) in TIP_JOINTS.iter().enumerate() {
            g.positions[j] = p[f].as_vec3().to_array();
        }
        fingertip_targets(mapping, &g)
    };
    let origin = at_wrist([DVec3::ZERO; 4]);
    let columns = [DVec3::X, DVec3::Y, DVec3::Z].map(|e| at_wrist([e; 4]));
    let q = xyzw(wrist.rotation).map(|v| v as f32);
    h.orientations = [q; HAND_JOINTS];
    h.positions = [wrist.translation.as_vec3().to_array(); HAND_JOINTS];
    for (f, &j) in TIP_JOINTS.iter().enumerate() {
        let m = glam::DMat3::from_cols(
            columns[0][f] - origin[f],
            columns[1][f] - origin[f],
            columns[2][f] - origin[f],
        );
        let p = m.inverse() * (targets[f] - origin[f]);
        h.positions[j] = wrist.apply(p).as_vec3().to_array();
    }
    h
}

#[test]
fn exact_leap_targets_are_reached() {
    let models = Models::load();
    let mut clearance = SIDES.map(|s| HandIk::new(LeapHand::load(s), HandIkConfig::default()));
    let mut rig = rig("exact", serde_json::Value::Null, None);
    let ticks = 80;
    let mut errors: [Vec<f64>; 2] = Default::default();
    let mut min_clearance = [f64::INFINITY; 2];
    let mut steps: [Vec<f64>; 2] = Default::default();
    let mut previous: Option<RobotCommand> = None;
    for k in 0..ticks {
        let now = at(k);
        // The wrist moves and turns; the targets are in its frame.
        let s = k as f64 * 0.05;
        let wrist = Rigid::new(
            DQuat::from_euler(
                glam::EulerRot::XYZ,
                0.3 * s.sin(),
                0.5 + 0.2 * s,
                -0.4 * (0.7 * s).cos(),
            ),
            DVec3::new(0.1 * s.cos(), -0.2 + 0.05 * s, -0.5),
        );
        for side in 0..2 {
            let hand = &models.hands[side];
            let q = leap_joints(hand, k);
            assert!(hand.model.within_limits(&q, 0.0), "{:?} {q:?}", SIDES[side]);
            min_clearance[side] = min_clearance[side].min(clearance[side].clearance(&q));
            let tips = hand.tip_positions(&q);
            let h = glove_for(&mapping(side), side, &wrist, &tips, now);
            let back = fingertip_targets(&mapping(side), &h);
            for f in 0..4 {
                assert!(
                    (back[f] - tips[f]).length() < 1e-6,
                    "the glove frame maps back onto the LEAP tip: {} vs {}",
                    back[f],
                    tips[f]
                );
            }
            queue(Sample::Hand(side, Box::new(h)));
        }
        let (c, st) = rig.tick(now).expect("a command per glove frame");
        models.check_command(&c, &format!("tick {k}"));
        assert_eq!(
            c.mode,
            command_mode::HOLD,
            "no wrist pose ever: the arms were never valid"
        );
        for side in 0..2 {
            assert_eq!(
                st.hand_flags[side], 0,
                "tick {k}: {} flags",
                SIDE_NAMES[side]
            );
            assert_eq!(st.arm_flags[side], retarget_arm_flags::INVALID_TARGET);
            errors[side].extend(st.fingertip_error_mm[side].iter().map(|e| *e as f64));
            if let Some(p) = &previous {
                steps[side].push(max_abs_diff(&c.hands[side], &p.hands[side]));
            }
        }
        previous = Some(c);
    }
    for side in 0..2 {
        let [median, p95, max] = figures(&errors[side]);
        let true_step = (1..ticks)
            .map(|k| {
                max_abs_diff(
                    &leap_joints(&models.hands[side], k),
                    &leap_joints(&models.hands[side], k - 1),
                )
            })
            .fold(0.0, f64::max);
        println!(
            "{}: fingertip error median {median:.5} mm, p95 {p95:.5} mm, max {max:.5} mm; LEAP clearance along the path >= {:.1} mm; joint change per tick: commanded p99 {:.4} max {:.4} rad, of the path max {true_step:.4} rad",
            SIDE_NAMES[side],
            min_clearance[side],
            percentile(&steps[side], 0.99),
            figures(&steps[side])[2]
        );
        assert!(
            min_clearance[side] > 3.0,
            "the test path keeps the fingers apart"
        );
        // The IK stops once every fingertip is within 0.05 mm (its error tolerance).
        assert!(
            median < 0.01 && p95 < 0.05 && max < 0.1,
            "{}: median {median} mm, p95 {p95} mm, max {max} mm",
            SIDE_NAMES[side]
        );
        // A reachable path is followed without jumps.
        assert!(
            figures(&steps[side])[2] < 0.2,
            "{}: {:?}",
            SIDE_NAMES[side],
            figures(&steps[side])
        );
    }
}

// ---------------------------------------------------------------------------------------------
// 3. NaN and stale input: a NaN glove frame and a wrist pose with a long quaternion are
// rejected without a trace, then the right side stops.

#[test]
fn nan_and_stale_inputs_hold() {
    let scene = Scene::new(&SimRigConfig::default());
    let models = Models::load();
    // Periodic at 20 Hz: the node steps whether or not anything arrived. The twin gets the same
    // samples except the NaN one, so the NaN frame must leave no trace.
    let config = json!({ "max_age_ms": 200.0 });
    let mut rig_nan = rig("stale_nan", config.clone(), Some(20.0));
    let mut rig_twin = rig("stale_twin", config, Some(20.0));
    let nan_tick = 40u64;
    let last_right = nan_tick - 1;
    let resume = 80u64;
    let ticks = 100u64;
    let mut commands = Vec::new();
    let mut status = Vec::new();
    for k in 0..ticks {
        let now = at(k);
        let state = scene.state_at(k as f64 * 0.05);
        let mut got = Vec::new();
        for (twin, rig) in [(false, &mut rig_nan), (true, &mut rig_twin)] {
            queue_side(&state, 0, true, true, now);
            if k < nan_tick || k >= resume {
                queue_side(&state, 1, true, true, now);
            } else if k == nan_tick && !twin {
                let mut h = hand_message(1, &state.hands[1], now);
                h.positions[8][0] = f32::NAN;
                queue(Sample::Hand(1, Box::new(h)));
                let mut p = pose_message(1, &state.hands[1].wrist(), now);
                p.orientation = p.orientation.map(|v| 1.5 * v);
                queue(Sample::Wrist(1, p));
            }
            got.push(rig.tick(now).expect("a periodic node publishes every step"));
        }
        let (c, s) = got[0];
        let unpublished = |mut c: RobotCommand| {
            c.header.publish_ns = 0;
            c
        };
        assert_eq!(
            unpublished(got[0].0),
            unpublished(got[1].0),
            "tick {k}: the NaN frame changed the command"
        );
        assert_eq!(
            format!("{:?}", got[0].1.fingertip_error_mm),
            format!("{:?}", got[1].1.fingertip_error_mm),
            "tick {k}: the NaN frame changed the status"
        );
        models.check_command(&c, &format!("tick {k}"));
        commands.push(c);
        status.push(s);
    }
    assert_eq!(
        rig_nan.node.rejected("non_finite"),
        1,
        "the NaN frame is counted"
    );
    assert_eq!(
        rig_nan.node.rejected("quaternion_not_unit"),
        1,
        "so is the long quaternion"
    );
    assert_eq!(rig_twin.node.rejected("non_finite"), 0);
    for reason in ["stamp_backwards", "invalid_field"] {
        assert_eq!(rig_nan.node.rejected(reason), 0, "{reason}");
    }

    let k0 = nan_tick as usize;
    println!(
        "the held right sample re-solved at the NaN tick: hand moved {:.2e} rad, arm {:.2e} rad; mode while the right is stale: {:?}",
        max_abs_diff(&commands[k0].hands[1], &commands[k0 - 1].hands[1]),
        max_abs_diff(
            &commands[k0].arms[1].joints,
            &commands[k0 - 1].arms[1].joints
        ),
        commands[k0 + 10].mode
    );
    // The right side's newest sample is the one of `last_right`: valid while at most 200 ms old,
    // held and flagged after.
    let stale_from = (last_right + 4 + 1) as usize; // 4 ticks = 200 ms: still recent
    for k in nan_tick as usize..ticks as usize {
        let (c, s) = (&commands[k], &status[k]);
        let now = at(k as u64);
        let when = format!("tick {k}");
        // The left side follows its newest frame throughout.
        let left = hand_message(0, &scene.state_at(k as f64 * 0.05).hands[0], now);
        let expected = models.tip_errors(0, &c.hands[0], &left);
        for f in 0..4 {
            assert!(
                (s.fingertip_error_mm[0][f] as f64 - expected[f]).abs() < 1e-3,
                "{when}: the left hand is solved for its newest frame"
            );
        }
        assert_eq!(
            s.hand_flags[0] & retarget_hand_flags::INVALID_TARGET,
            0,
            "{when}"
        );
        assert_eq!(
            s.arm_flags[0] & retarget_arm_flags::INVALID_TARGET,
            0,
            "{when}"
        );
        assert!(s.arm_position_error_mm[0].is_finite(), "{when}");
        assert_eq!(
            c.header.capture_ns, now,
            "{when}: the newest sample is the left one"
        );
        if k >= stale_from && k < resume as usize {
            assert_eq!(
                s.hand_flags[1],
                retarget_hand_flags::INVALID_TARGET,
                "{when}"
            );
            assert_eq!(s.arm_flags[1], retarget_arm_flags::INVALID_TARGET, "{when}");
            assert!(s.fingertip_error_mm[1].iter().all(|e| e.is_nan()), "{when}");
            assert!(
                s.arm_position_error_mm[1].is_nan() && s.arm_orientation_error_deg[1].is_nan(),
                "{when}"
            );
            let held = &commands[stale_from - 1];
            assert_eq!(
                c.hands[1], held.hands[1],
                "{when}: the right hand holds exactly"
            );
            assert_eq!(
                c.arms[1], held.arms[1],
                "{when}: the right arm holds exactly"
            );
            assert_eq!(
                c.header.origin_ns, now,
                "{when}: the stale side's stamps are not used"
            );
        } else {
            // Recent, or resumed: the right side is solved again.
            assert!(
                s.fingertip_error_mm[1].iter().all(|e| e.is_finite()),
                "{when}: recent"
            );
            assert_eq!(
                s.hand_flags[1] & retarget_hand_flags::INVALID_TARGET,
                0,
                "{when}"
            );
            assert_eq!(
                s.arm_flags[1] & retarget_arm_flags::INVALID_TARGET,
                0,
                "{when}"
            );
            if k < stale_from {
                assert_eq!(
                    c.header.origin_ns,
                    at(last_right),
                    "{when}: the oldest sample used"
                );
            }
        }
    }
    // The left hand kept moving while the right one held.
    let moved = max_abs_diff(
        &commands[stale_from].hands[0],
        &commands[resume as usize - 1].hands[0],
    );
    println!("left hand moved by up to {moved:.3} rad while the right held");
    assert!(moved > 1e-3);
}

// ---------------------------------------------------------------------------------------------
// 4. A wrist out of reach.

const FAR_FROM: u64 = 20;
const BACK_AT: u64 = 40;
const INVALID_AT: u64 = 70;
const FAR_TICKS: u64 = 80;

/// The script on both sides, except the right wrist: 10 m in front of its arm's base from
/// [`FAR_FROM`], back on the script from [`BACK_AT`], 1e7 m away (an invalid target) from
/// [`INVALID_AT`]. Every command is checked against the limits.
fn far_wrist_run(name: &str) -> Vec<(RobotCommand, RetargetStatus)> {
    let scene = Scene::new(&SimRigConfig::default());
    let models = Models::load();
    let mut rig = rig(name, serde_json::Value::Null, None);
    let base = mapping(1).arm_base.position;
    (0..FAR_TICKS)
        .map(|k| {
            let now = at(k);
            let state = scene.state_at(k as f64 * 0.05);
            queue_side(&state, 0, true, true, now);
            queue_side(&state, 1, true, false, now);
            let mut wrist = pose_message(1, &state.hands[1].wrist(), now);
            if (FAR_FROM..BACK_AT).contains(&k) {
                wrist.position = [base[0], base[1], base[2] - 10.0];
            } else if k >= INVALID_AT {
                wrist.position = [base[0], base[1], base[2] - 1.0e7];
            }
            queue(Sample::Wrist(1, wrist));
            let (c, s) = rig.tick(now).expect("a command per tick");
            models.check_command(&c, &format!("tick {k}"));
            (c, s)
        })
        .collect()
}

#[test]
fn unreachable_wrist_is_flagged_and_bounded() {
    let run = far_wrist_run("far");
    for (k, (c, s)) in run.iter().enumerate() {
        let k = k as u64;
        let when = format!("tick {k}");
        if (FAR_FROM..BACK_AT).contains(&k) {
            assert_ne!(
                s.arm_flags[1] & retarget_arm_flags::UNREACHABLE,
                0,
                "{when}: flags {}",
                s.arm_flags[1]
            );
            assert_eq!(
                s.arm_flags[1] & retarget_arm_flags::INVALID_TARGET,
                0,
                "{when}"
            );
            // The arm is about 1.2 m long stretched out (1.3 m to the wrist): the target stays
            // more than 8.5 m out of reach.
            let e = s.arm_position_error_mm[1];
            assert!(e > 8500.0 && e < 10_500.0, "{when}: {e} mm");
            assert!(s.arm_orientation_error_deg[1].is_finite(), "{when}");
            let ee = DVec3::from_array(c.arms[1].ee_position);
            assert!(
                ee.length() < 1.45,
                "{when}: the wrist at {ee} from the base"
            );
        } else if k >= INVALID_AT {
            assert_eq!(s.arm_flags[1], retarget_arm_flags::INVALID_TARGET, "{when}");
            let held = &run[INVALID_AT as usize - 1].0.arms[1];
            assert_eq!(&c.arms[1], held, "{when}: the arm holds its last joints");
        }
        // The other side and the hands are not disturbed.
        assert_eq!(
            s.arm_flags[0] & retarget_arm_flags::INVALID_TARGET,
            0,
            "{when}"
        );
        assert!(
            s.fingertip_error_mm.iter().flatten().all(|e| e.is_finite()),
            "{when}"
        );
        assert_eq!(c.mode, command_mode::TRACK, "{when}");
    }
    let far = |k: u64| {
        (
            run[k as usize].1.arm_position_error_mm[1],
            run[k as usize].1.arm_orientation_error_deg[1],
        )
    };
    println!(
        "10 m away: flange error {:?} at first, {:?} at the end (mm, deg); back on the script: right arm flags {:?}",
        far(FAR_FROM),
        far(BACK_AT - 1),
        run[BACK_AT as usize..INVALID_AT as usize]
            .iter()
            .map(|(_, s)| s.arm_flags[1])
            .collect::<Vec<_>>()
    );
    println!(
        "invalid target: arm errors {} mm, {} deg",
        run[INVALID_AT as usize].1.arm_position_error_mm[1],
        run[INVALID_AT as usize].1.arm_orientation_error_deg[1]
    );
}

/// After the excursion the wrist is back where the arm tracked it before: within a second the arm
/// should track it again.
#[test]
fn arm_recovers_after_an_unreachable_wrist() {
    let run = far_wrist_run("recover");
    assert!(
        run[..FAR_FROM as usize]
            .iter()
            .all(|(_, s)| s.arm_flags[1] == 0),
        "tracked before the excursion"
    );
    let back = &run[BACK_AT as usize + 20..INVALID_AT as usize];
    let flags: Vec<u32> = back.iter().map(|(_, s)| s.arm_flags[1]).collect();
    assert!(flags.iter().all(|f| *f == 0), "{flags:?}");
}

// ---------------------------------------------------------------------------------------------
// 5. Config errors.

fn refused(config: serde_json::Value) -> ConfigError {
    let direct = dexflow_runtime::host::describe::<Retarget>(&config)
        .expect_err(&format!("{config} was accepted"));
    let catalog = dexflow_operators::Builtins
        .describe("retarget.dexcap", &config)
        .expect("the catalog knows retarget.dexcap")
        .expect_err("the catalog refuses it too");
    assert_eq!(direct, catalog);
    println!("{config}\n  -> {:?}: {}", direct.path, direct.message);
    direct
}

fn key(k: &str) -> PathSegment {
    PathSegment::Key(k.to_owned())
}

#[test]
fn config_errors_name_the_field() {
    // The defaults describe the node's ports.
    let d = dexflow_runtime::host::describe::<Retarget>(&serde_json::Value::Null).unwrap();
    let names = |p: &[dexflow_runtime::catalog::PortInfo]| -> Vec<String> {
        let mut v: Vec<String> = p.iter().map(|p| p.name.clone()).collect();
        v.sort();
        v
    };
    assert_eq!(
        names(&d.inputs),
        ["left_hand", "left_wrist", "right_hand", "right_wrist"]
    );
    assert!(d.inputs.iter().all(|p| !p.required && !p.queued));
    assert_eq!(names(&d.outputs), ["command", "status"]);
    assert_eq!(d.outputs[0].type_name, "dexflow.RobotCommand.v1");
    assert_eq!(d.outputs[1].type_name, "dexflow.RetargetStatus.v1");

    // A non-unit arm base orientation, on either side.
    for (side, name) in [(HandSide::Left, "left"), (HandSide::Right, "right")] {
        let mut m = serde_json::to_value(SideMapping::default_for(side)).unwrap();
        m["arm_base"]["orientation"] = json!([0.0, 0.0, 0.0, 2.0]);
        let e = refused(json!({ name: m }));
        assert_eq!(e.path.first(), Some(&key(name)), "{e:?}");
        assert!(e.message.contains("arm_base.orientation"), "{e:?}");
        let mut m = serde_json::to_value(SideMapping::default_for(side)).unwrap();
        m["tip_scale"] = json!([1.0, f64::MAX, 1.0]);
        m["tip_offset"][0] = json!(1e308);
        // Finite values pass; a unit quaternion is all that is asked of the orientation.
        assert!(dexflow_runtime::host::describe::<Retarget>(&json!({ name: m })).is_ok());
    }
    // A non-positive max_age_ms.
    for bad in [json!(0.0), json!(-5.0)] {
        let e = refused(json!({ "max_age_ms": bad }));
        assert_eq!(e.path, vec![key("max_age_ms")], "{e:?}");
    }
    let e = refused(json!({ "max_age_ms": "soon" }));
    assert_eq!(e.path, vec![key("max_age_ms")], "{e:?}");
    // Unknown keys, at the top and inside.
    let e = refused(json!({ "max_age": 100.0 }));
    assert!(e.message.contains("max_age"), "{e:?}");
    let mut m = serde_json::to_value(SideMapping::default_for(HandSide::Right)).unwrap();
    m["arm_base"]["frame"] = json!("world");
    let e = refused(json!({ "right": m }));
    assert_eq!(e.path.first(), Some(&key("right")), "{e:?}");
    assert!(e.message.contains("frame"), "{e:?}");
    let e = refused(json!({ "hand_ik": { "max_steps": 3 } }));
    assert_eq!(e.path.first(), Some(&key("hand_ik")), "{e:?}");
    // The IK settings are checked too.
    let e = refused(json!({ "arm_ik": { "damping": -1.0 } }));
    assert_eq!(e.path, vec![key("arm_ik")], "{e:?}");
    assert!(e.message.contains("damping"), "{e:?}");
    let e = refused(json!({ "hand_ik": { "max_step": 0.0 } }));
    assert_eq!(e.path, vec![key("hand_ik")], "{e:?}");
}

// ---------------------------------------------------------------------------------------------
// 6. The default mapping against the flat LEAP hand.

/// Mirror image in the LEAP base frames' y = 0 plane (the left LEAP hand is the right one's).
fn mirror_y(v: DVec3) -> DVec3 {
    DVec3::new(v.x, -v.y, v.z)
}

/// The mirror image of a glove frame through its wrist frame's XY plane: a left hand from a right
/// one, as the rig's hand model mirrors them.
fn mirror_glove(h: &HandJoints) -> HandJoints {
    let o = h.orientations[0].map(f64::from);
    let wrist = Rigid::new(
        DQuat::from_xyzw(o[0], o[1], o[2], o[3]).normalize(),
        DVec3::from_array(h.positions[0].map(f64::from)),
    );
    let mut m = *h;
    m.side = 1 - h.side;
    for j in 0..HAND_JOINTS {
        let mut p = wrist
            .inverse()
            .apply(DVec3::from_array(h.positions[j].map(f64::from)));
        p.z = -p.z;
        m.positions[j] = wrist.apply(p).as_vec3().to_array();
    }
    m
}

/// The rig's open hand (as its script opens the right hand before grasping) with the wrist at the
/// origin.
fn open_hand(side: Side) -> HandJointPoses {
    hand_model::forward(
        side,
        &Rigid::IDENTITY,
        &HandAngles::uniform([0.05, 0.08, 0.05], [0.0, 0.05, 0.05], 0.05),
    )
}

#[test]
fn default_mapping_matches_the_flat_hand() {
    let scene = Scene::new(&SimRigConfig::default());
    let flat = SIDES.map(|s| LeapHand::load(s).tip_positions(&[0.0; 16]));
    // The two LEAP models are mirror images, flat included.
    for f in 0..4 {
        assert!(
            (mirror_y(flat[0][f]) - flat[1][f]).length() < 1e-9,
            "{}: left {} right {}",
            FINGERS[f],
            flat[0][f],
            flat[1][f]
        );
    }
    // `open_hand` is the script's: the right hand during the approach, in its wrist frame.
    let approach = scene.state_at(0.32 * scene.cycle_s);
    let rig_open = &approach.hands[1];
    let open = [open_hand(Side::Left), open_hand(Side::Right)];
    for j in 0..HAND_JOINTS {
        let p = rig_open.wrist().inverse().apply(rig_open.positions[j]);
        assert!(
            (p - open[1].positions[j]).length() < 1e-9,
            "joint {j}: {p} vs {}",
            open[1].positions[j]
        );
    }

    let start = scene.state_at(0.0);
    let mut worst = [[0.0f64; 2]; 2];
    for (pose, hands) in [("t = 0", &start.hands), ("open", &open)] {
        let gloves: [HandJoints; 2] =
            std::array::from_fn(|side| hand_message(side, &hands[side], T0));
        let targets: [[DVec3; 4]; 2] =
            std::array::from_fn(|side| fingertip_targets(&mapping(side), &gloves[side]));
        for side in 0..2 {
            for f in 0..4 {
                let d = (targets[side][f] - flat[side][f]).length() * 1000.0;
                println!(
                    "{pose:>5}, {:>5} {:>6}: target {:.4}, flat LEAP tip {:.4}: {d:6.1} mm",
                    SIDE_NAMES[side], FINGERS[f], targets[side][f], flat[side][f]
                );
                if f < 3 {
                    let w = &mut worst[usize::from(pose == "open")][side];
                    *w = w.max(d);
                }
            }
        }
        // Left against right, mirrored. The mapping itself is mirror-symmetric: the mirror image
        // of the right glove frame maps onto the mirror image of the right targets. What remains
        // is the rig's own left/right asymmetry, spread by at most the largest scale.
        let mirrored = fingertip_targets(&mapping(0), &mirror_glove(&gloves[1]));
        let scale = mapping(0).tip_scale.into_iter().fold(0.0, f64::max);
        for f in 0..4 {
            assert!(
                (mirrored[f] - mirror_y(targets[1][f])).length() < 1e-6,
                "{pose}, {}: the mapping of the mirrored right hand {} is not the mirror of {}",
                FINGERS[f],
                mirrored[f],
                targets[1][f]
            );
            let j = TIP_JOINTS[f];
            let in_wrist = |h: &HandJointPoses| h.wrist().inverse().apply(h.positions[j]);
            let (l, r) = (in_wrist(&hands[0]), in_wrist(&hands[1]));
            let rig = (DVec3::new(l.x, l.y, -l.z) - r).length() * 1000.0;
            let mapped = (mirror_y(targets[0][f]) - targets[1][f]).length() * 1000.0;
            println!(
                "{pose:>5}, {:>6}: left mirrored minus right: rig {rig:.3} mm, targets {mapped:.3} mm",
                FINGERS[f]
            );
            assert!(
                mapped <= scale * rig + 1e-3,
                "{pose}, {}: {mapped} mm vs the rig's {rig} mm",
                FINGERS[f]
            );
        }
    }
    println!(
        "index, middle, ring against the flat LEAP hand, worst: t = 0 {:.1} / {:.1} mm, open {:.1} / {:.1} mm (left / right)",
        worst[0][0], worst[0][1], worst[1][0], worst[1][1]
    );
    for side in 0..2 {
        assert!(
            worst[0][side] < T0_FLAT_BOUND_MM,
            "t = 0, {}: {:.1} mm",
            SIDE_NAMES[side],
            worst[0][side]
        );
        assert!(
            worst[1][side] < OPEN_FLAT_BOUND_MM,
            "open, {}: {:.1} mm",
            SIDE_NAMES[side],
            worst[1][side]
        );
    }
}

/// Bounds of the index, middle and ring targets' distance to the flat LEAP fingertips, mm
/// (measured: 28.7 for the relaxed hand at t = 0, 14.4 for the open hand, both sides).
const T0_FLAT_BOUND_MM: f64 = 35.0;
const OPEN_FLAT_BOUND_MM: f64 = 20.0;

/// The default per-finger offsets are what `calibrate_finger_offsets` finds on the rig's script:
/// started from them, the calibration cannot improve the mean fingertip error by more than 1 mm,
/// while started from zero offsets it improves it a lot (so the test can tell).
#[test]
fn default_finger_offsets_are_the_calibrated_ones() {
    let scene = Scene::new(&SimRigConfig::default());
    for (side, hand_side) in [(0usize, HandSide::Left), (1, HandSide::Right)] {
        let frames: Vec<HandJoints> = (0..240)
            .map(|k| hand_message(side, &scene.state_at(k as f64 / 20.0).hands[side], 0))
            .collect();
        let defaults = SideMapping::default_for(hand_side);
        let (_, from_defaults) = calibrate_finger_offsets(hand_side, &defaults, &frames, 4);
        let zero = SideMapping {
            finger_offsets: [[0.0; 3]; 4],
            ..defaults
        };
        let (_, from_zero) = calibrate_finger_offsets(hand_side, &zero, &frames, 4);
        let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        println!(
            "{hand_side:?}: mean fingertip error per round from the defaults {from_defaults:.2?}, from zero offsets {from_zero:.2?}"
        );
        assert!(
            best(&from_defaults) >= from_defaults[0] - 1.0,
            "{hand_side:?}: calibration improves on the defaults: {from_defaults:?}"
        );
        assert!(
            from_zero[0] > from_defaults[0] + 3.0,
            "{hand_side:?}: zero offsets {from_zero:?} vs defaults {from_defaults:?}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// 7. Hot swap.

type RetargetHost = Host<local::Service, Retarget>;

/// A fresh retargeting node beside the rig's, on its services (as a hot-swap replacement
/// starts), with `config` and `rate_hz`.
fn replacement(
    name: &str,
    rig: &Rig,
    config: serde_json::Value,
    rate_hz: Option<f64>,
) -> RetargetHost {
    let spec = NodeLaunch {
        config,
        rate_hz,
        ..rig.node.launch_spec().clone()
    };
    Host::launch(spec, &iox_config("dfrt", name)).unwrap()
}

/// Feeds both sides' glove frames and wrist poses of the rig's script at ticks `ticks`, stepping
/// the rig: the last command.
fn feed_script(rig: &mut Rig, scene: &Scene, ticks: std::ops::Range<u64>) -> RobotCommand {
    let mut last = None;
    for k in ticks {
        let state = scene.state_at(k as f64 * TICK as f64 * 1e-9);
        for side in 0..2 {
            queue_side(&state, side, true, true, at(k));
        }
        last = Some(rig.tick(at(k)).expect("a command").0);
    }
    last.expect("at least one tick")
}

/// The rig's node's handover as JSON text, and the frozen state in it.
fn handover_json(rig: &Rig) -> (String, RetargetState) {
    let body = rig.node.hand_over(None).unwrap();
    let state = serde_json::from_value(body.state.clone()).unwrap();
    (serde_json::to_string(&body).unwrap(), state)
}

/// Publishes what is queued, steps the rig's node and `other`, each followed by the collector, at
/// `t`: what each published.
#[allow(clippy::type_complexity)]
fn tick_both(
    rig: &mut Rig,
    other: &mut RetargetHost,
    t: u64,
) -> (
    Option<(RobotCommand, RetargetStatus)>,
    Option<(RobotCommand, RetargetStatus)>,
) {
    rig.feed.step_at(t).unwrap();
    rig.node.step_at(t).unwrap();
    rig.collect.step_at(t).unwrap();
    let first = taken();
    other.step_at(t).unwrap();
    rig.collect.step_at(t).unwrap();
    (first, taken())
}

/// A status without its header and solve time (which differ between two nodes).
fn solved(mut s: RetargetStatus) -> RetargetStatus {
    s.header = Header::default();
    s.solve_us = 0;
    s
}

#[test]
fn a_thawed_node_continues_with_the_same_commands() {
    let name = "swap";
    let scene = Scene::new(&SimRigConfig::default());
    let mut rig = rig(name, serde_json::Value::Null, None);
    let last = feed_script(&mut rig, &scene, 0..40);
    assert_eq!(last.mode, command_mode::TRACK);

    // The swap at the boundary after tick 39.
    let (json, state) = handover_json(&rig);
    assert_eq!(state, rig.node.operator().freeze());
    for (i, side) in [state.left, state.right].into_iter().enumerate() {
        let side = side.expect("both sides frozen");
        assert!(side.hand_valid_once && side.arm_valid_once);
        assert_eq!(side.last_hand_ns, at(39));
        assert_eq!(side.hand_q, last.hands[i], "the last hand joints commanded");
        assert_eq!(
            side.arm_q, last.arms[i].joints,
            "the last arm joints commanded"
        );
    }
    let mut new = replacement(name, &rig, serde_json::Value::Null, None);
    new.take_over(serde_json::from_str(&json).unwrap(), false)
        .unwrap();

    // The old node and the new one see the same glove frames and wrist poses: the same commands
    // and the same solves, bit for bit (the IK is deterministic for a warm start, a motion bound
    // and a re-solve threshold, which all come from the state).
    for k in 40..52 {
        let state = scene.state_at(k as f64 * TICK as f64 * 1e-9);
        for side in 0..2 {
            queue_side(&state, side, true, true, at(k));
        }
        let (old, thawed) = tick_both(&mut rig, &mut new, at(k));
        let ((oc, os), (nc, ns)) = (old.unwrap(), thawed.unwrap());
        assert_eq!(nc.mode, command_mode::TRACK, "tick {k}");
        assert_eq!(
            (nc.hands, nc.arms, nc.header.capture_ns),
            (oc.hands, oc.arms, oc.header.capture_ns),
            "tick {k}: the command"
        );
        assert_eq!(solved(ns), solved(os), "tick {k}: the status");
    }
}

#[test]
fn a_thawed_node_with_another_config_holds_the_last_joints_and_tracks_without_a_jump() {
    let name = "swapcfg";
    let scene = Scene::new(&SimRigConfig::default());
    let models = Models::load();
    let mut rig = rig(name, serde_json::Value::Null, None);
    let last = feed_script(&mut rig, &scene, 0..40);
    let (json, _) = handover_json(&rig);

    // The replacement runs periodically, with a shorter max_age_ms and another IK config; the old
    // node retires.
    let config = json!({
        "max_age_ms": 30.0,
        "recover_mm": 8.0,
        "hand_ik": { "rest_weight": 0.02 },
    });
    let mut new = replacement(name, &rig, config.clone(), Some(20.0));
    new.take_over(serde_json::from_str(&json).unwrap(), false)
        .unwrap();
    drop(std::mem::replace(&mut rig.node, new));

    // 40 ms after the last samples, with none newer (too old for the new max_age_ms): the old
    // node's last joints, held in TRACK, each side flagged.
    let (c, s) = rig.tick(at(39) + 40 * MS).expect("a periodic command");
    assert_eq!(c.mode, command_mode::TRACK, "no HOLD after the swap");
    for side in 0..2 {
        assert_eq!(c.hands[side], last.hands[side], "held hand {side}");
        assert_eq!(c.arms[side], last.arms[side], "held arm {side}");
        assert_eq!(s.hand_flags[side], retarget_hand_flags::INVALID_TARGET);
        assert_eq!(s.arm_flags[side], retarget_arm_flags::INVALID_TARGET);
    }

    // The next frames, 50 ms after the last ones solved: solved by the new config from the last
    // joints, each hand joint within the motion bound (max_hand_speed, 8.48 rad/s, times 50 ms),
    // each arm joint within the bound the script test keeps (3 times its velocity limit's move
    // per tick), in TRACK.
    let state = scene.state_at(40.0 * TICK as f64 * 1e-9);
    for side in 0..2 {
        queue_side(&state, side, true, true, at(40));
    }
    let (c, s) = rig.tick(at(40)).expect("a command");
    models.check_command(&c, "after the swap");
    assert_eq!(c.mode, command_mode::TRACK);
    let tick_s = TICK as f64 * 1e-9;
    let arm_bound: Vec<f64> = models
        .panda
        .model
        .velocity_limits()
        .iter()
        .map(|v| 3.0 * v * tick_s)
        .collect();
    for side in 0..2 {
        assert_eq!(s.hand_flags[side] & retarget_hand_flags::INVALID_TARGET, 0);
        assert_eq!(s.arm_flags[side] & retarget_arm_flags::INVALID_TARGET, 0);
        let hand_step = max_abs_diff(&c.hands[side], &last.hands[side]);
        assert!(
            hand_step <= 8.48 * tick_s + 1e-9,
            "{}: hand joints moved {hand_step} rad",
            SIDE_NAMES[side]
        );
        for (j, (q, p)) in c.arms[side]
            .joints
            .iter()
            .zip(&last.arms[side].joints)
            .enumerate()
        {
            assert!(
                (q - p).abs() <= arm_bound[j],
                "{}: arm joint {j} moved {} rad",
                SIDE_NAMES[side],
                (q - p).abs()
            );
        }
    }

    // A cold start instead (the same handover without its state): the rest pose and the ready
    // posture, in HOLD, until both sides have had a sample.
    let mut cold = replacement(name, &rig, config, Some(20.0));
    cold.take_over(serde_json::from_str(&json).unwrap(), true)
        .unwrap();
    let t = at(40) + 40 * MS;
    rig.feed.step_at(t).unwrap();
    cold.step_at(t).unwrap();
    rig.collect.step_at(t).unwrap();
    let (c, _) = taken().expect("a periodic command");
    assert_eq!(c.mode, command_mode::HOLD);
    for side in 0..2 {
        assert_eq!(c.hands[side], leap_rest(SIDES[side]));
        assert_eq!(c.arms[side].joints, PANDA_READY);
    }
}
