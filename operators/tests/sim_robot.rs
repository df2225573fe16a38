//! `robot.sim_bimanual` hosted on the `local` backend between a feeding and a collecting node:
//!
//! 1. without commands (input unconnected, or connected and silent) it stands at its start
//!    posture, within the noise, and its end-effector poses are the wrist FK of its joints;
//! 2. a joint command: no motion until the latency has passed (counted in ticks, at 100 Hz and at
//!    20 Hz), then convergence, never faster than the velocity limits, never outside the
//!    position limits (also for targets exactly at a limit), every state its own origin;
//! 3. an end-effector command made from the FK of known joints: reached within 1 mm;
//! 4. HOLD while moving fast: the joints brake to a stop short of the old target, stay there, and
//!    never leave their limits;
//! 5. NaN, out-of-limit, unknown-mode, bad `use_joints`, long-quaternion and backwards-stamped
//!    commands rejected and counted while the robot keeps following the last valid command; an
//!    unreachable pose keeps that arm's target while the rest of the command is followed;
//! 6. the same seed and commands give bit-identical states, another seed other noise (and the
//!    same motion until the IK starts from the noisy joints);
//! 7. config errors naming the field, and a configured start posture;
//! 8. no allocation in a step beyond what the host's publishing of one sample makes (counted
//!    with a counting allocator against a bare host that only publishes).
//!
//! Hosts are stepped on one thread at chosen tick times, so nothing here waits, and no figure is
//! a wall-clock duration.

// Sides and joints index several parallel arrays at once.
#![allow(clippy::needless_range_loop)]

mod support;
use support::{iox_config, launch};

use std::cell::RefCell;
use std::collections::VecDeque;

use dexflow_control::motion::Limits;
use dexflow_kinematics::Iso;
use dexflow_kinematics::alloc_count::{CountingAllocator, allocations};
use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig};
use dexflow_kinematics::robots::{HandSide, PANDA_READY, Panda};
use dexflow_operators::retarget::{DEFAULT_MOUNT, leap_rest};
use dexflow_operators::robot::sim::{SIDE_JOINTS, SimBimanual, side_limits};
use dexflow_runtime::catalog::{Catalog, ConfigError, PathSegment};
use dexflow_runtime::host::Host;
use dexflow_runtime::launch::NodeLaunch;
use dexflow_runtime::operator::*;
use dexflow_schemas::*;
use glam::DQuat;
use iceoryx2::prelude::*;
use serde_json::json;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

// ---------------------------------------------------------------------------------------------
// Hosts: a feed publishing what the test queued, the robot, a collector.

thread_local! {
    static QUEUE: RefCell<VecDeque<RobotCommand>> = const { RefCell::new(VecDeque::new()) };
    static SEEN: RefCell<Vec<RobotState>> = const { RefCell::new(Vec::new()) };
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
struct Empty {}

/// Publishes whatever the test queued, with the stamps the test chose (0: the host's).
struct Feed {
    command: Output<RobotCommand>,
}
impl Operator for Feed {
    const KIND: &'static str = "t.feed";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            command: p.output("command"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        while let Some(c) = QUEUE.with(|q| q.borrow_mut().pop_front()) {
            ctx.send(&self.command, &c)?;
        }
        Ok(Step::Continue)
    }
}

/// Keeps every state it receives.
struct Collect {
    state: QueuedInput<RobotState>,
}
impl Operator for Collect {
    const KIND: &'static str = "t.collect";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            state: p.queued_input("state"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            ctx.for_each(&self.state, |m| s.push(*m));
        });
        Ok(Step::Continue)
    }
}

const MS: u64 = 1_000_000;
/// Tick time of the first step (any; the robot's simulated time counts steps).
const T0: u64 = 5_000 * MS;

struct Rig {
    feed: Option<Host<local::Service, Feed>>,
    robot: Host<local::Service, SimBimanual>,
    collect: Host<local::Service, Collect>,
    period_ns: u64,
    ticks: u64,
}

/// Feed -> robot (periodic at `rate_hz`) -> collect; with `connected` false the robot's command
/// input is left unconnected (and there is no feed).
fn rig(name: &str, config: serde_json::Value, rate_hz: f64, connected: bool) -> Rig {
    let cfg = iox_config("dfsim", name);
    let s = |n: &str, o: &str| format!("dexflow/{name}/{n}/{o}");
    let command = [("command", s("feed", "command"))];
    let feed = connected.then(|| {
        Host::launch(
            launch(name, "feed", &[], &command, serde_json::Value::Null),
            &cfg,
        )
        .unwrap()
    });
    let inputs: &[(&str, String)] = if connected { &command } else { &[] };
    let robot = Host::launch(
        NodeLaunch {
            rate_hz: Some(rate_hz),
            ..launch(
                name,
                "robot",
                inputs,
                &[("state", s("robot", "state"))],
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
            &[("state", s("robot", "state"))],
            &[],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    QUEUE.with(|q| q.borrow_mut().clear());
    SEEN.with(|s| s.borrow_mut().clear());
    Rig {
        feed,
        robot,
        collect,
        period_ns: (1e9 / rate_hz) as u64,
        ticks: 0,
    }
}

impl Rig {
    /// Like [`Rig::tick`]; also the allocations the robot's host made in its step.
    fn counted_tick(&mut self) -> (RobotState, u64) {
        let t = T0 + self.ticks * self.period_ns;
        if let Some(f) = self.feed.as_mut() {
            f.step_at(t).unwrap();
        }
        let before = allocations();
        self.robot.step_at(t).unwrap();
        let made = allocations() - before;
        self.collect.step_at(t).unwrap();
        self.ticks += 1;
        let seen = SEEN.with(|s| std::mem::take(&mut *s.borrow_mut()));
        (seen[0], made)
    }

    /// Publishes the queued command (if any) and steps the three nodes once; the state the robot
    /// published in this step.
    fn tick(&mut self) -> RobotState {
        let t = T0 + self.ticks * self.period_ns;
        if let Some(f) = self.feed.as_mut() {
            f.step_at(t).unwrap();
        }
        self.robot.step_at(t).unwrap();
        self.collect.step_at(t).unwrap();
        self.ticks += 1;
        let seen = SEEN.with(|s| std::mem::take(&mut *s.borrow_mut()));
        assert_eq!(seen.len(), 1, "one state per step");
        assert_eq!(seen[0].header.capture_ns, t, "stamped with the step time");
        seen[0]
    }

    /// `n` ticks; their states.
    fn run(&mut self, n: usize) -> Vec<RobotState> {
        (0..n).map(|_| self.tick()).collect()
    }

    /// Sends `c` with the next tick; that tick's state.
    fn send(&mut self, c: RobotCommand) -> RobotState {
        QUEUE.with(|q| q.borrow_mut().push_back(c));
        self.tick()
    }
}

// ---------------------------------------------------------------------------------------------
// Helpers.

fn ik() -> ArmIk {
    ArmIk::new(
        Panda::load(),
        ArmIkConfig {
            mount: DEFAULT_MOUNT,
            ..ArmIkConfig::default()
        },
    )
    .unwrap()
}

fn starts() -> [[f64; SIDE_JOINTS]; 2] {
    let mut s = [[0.0; SIDE_JOINTS]; 2];
    for (i, side) in [HandSide::Left, HandSide::Right].into_iter().enumerate() {
        s[i][..7].copy_from_slice(&PANDA_READY);
        s[i][7..].copy_from_slice(&leap_rest(side));
    }
    s
}

fn side_joints(state: &RobotState, i: usize) -> [f64; SIDE_JOINTS] {
    let mut q = [0.0; SIDE_JOINTS];
    q[..7].copy_from_slice(&state.arms[i].joints);
    q[7..].copy_from_slice(&state.hands[i]);
    q
}

fn side_velocities(state: &RobotState, i: usize) -> [f64; 7] {
    state.arms[i].joint_velocities
}

/// A TRACK command with joint targets for both sides (arm joints then hand joints).
fn joint_command(targets: &[[f64; SIDE_JOINTS]; 2]) -> RobotCommand {
    let mut c = RobotCommand::zeroed();
    c.mode = command_mode::TRACK;
    for i in 0..2 {
        c.arms[i].use_joints = 1;
        c.arms[i].joints.copy_from_slice(&targets[i][..7]);
        c.arms[i].ee_orientation = [0.0, 0.0, 0.0, 1.0];
        c.hands[i].copy_from_slice(&targets[i][7..]);
    }
    c
}

fn hold() -> RobotCommand {
    let mut c = RobotCommand::zeroed();
    c.mode = command_mode::HOLD;
    c
}

/// Targets well inside the limits: the start moved by `scale` times a fixed pattern.
fn moved(scale: f64) -> [[f64; SIDE_JOINTS]; 2] {
    let mut t = starts();
    let arm = [0.5, -0.3, 0.4, 0.5, -0.6, 0.3, 0.8];
    for i in 0..2 {
        let sign = if i == 0 { 1.0 } else { -1.0 };
        for j in 0..7 {
            t[i][j] += sign * scale * arm[j];
        }
        for j in 0..16 {
            t[i][7 + j] += scale * 0.2 * if j % 2 == 0 { 1.0 } else { -0.5 };
        }
    }
    let limits = [side_limits(0), side_limits(1)];
    for i in 0..2 {
        for j in 0..SIDE_JOINTS {
            let (lo, hi) = (limits[i].lower[j], limits[i].upper[j]);
            assert!(
                t[i][j] > lo + 0.05 && t[i][j] < hi - 0.05,
                "test target {i}/{j} {} not inside [{lo}, {hi}]",
                t[i][j]
            );
        }
    }
    t
}

/// Every published joint within `slack` of its limits and every velocity within its limit.
fn assert_within_limits(states: &[RobotState], limits: &[Limits; 2], slack: f64) {
    for (k, s) in states.iter().enumerate() {
        for i in 0..2 {
            let q = side_joints(s, i);
            for j in 0..SIDE_JOINTS {
                let (lo, hi) = (limits[i].lower[j], limits[i].upper[j]);
                assert!(
                    q[j] >= lo - slack && q[j] <= hi + slack,
                    "state {k} side {i} joint {j}: {} outside [{lo}, {hi}]",
                    q[j]
                );
            }
            for (j, v) in side_velocities(s, i).iter().enumerate() {
                assert!(
                    v.abs() <= limits[i].velocity[j] + 1e-9,
                    "state {k} side {i} joint {j}: velocity {v} above {}",
                    limits[i].velocity[j]
                );
            }
        }
    }
}

fn max_error(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn moving(s: &RobotState) -> bool {
    (0..2).any(|i| side_velocities(s, i).iter().any(|v| *v != 0.0))
}

// ---------------------------------------------------------------------------------------------
// 1. Standing still.

#[test]
fn stands_still_at_the_start_posture_without_commands() {
    let noise = 1e-4;
    let ik = ik();
    for connected in [false, true] {
        let mut rig = rig(
            &format!("still{connected}"),
            json!({ "seed": 11 }),
            100.0,
            connected,
        );
        let states = rig.run(200);
        let start = starts();
        let mut spread = 0.0f64;
        for s in &states {
            assert!(!moving(s), "no velocity without a command");
            for i in 0..2 {
                let e = max_error(&side_joints(s, i), &start[i]);
                assert!(e < 6.0 * noise, "joints {e} rad from the start");
                spread = spread.max(e);
                // The end-effector pose is the wrist FK of the published joints.
                let w = ik.fk_wrist(&s.arms[i].joints);
                let p = s.arms[i].ee_position;
                assert!(max_error(&p, &w.t.to_array()) < 1e-12);
                let q = s.arms[i].ee_orientation;
                let dot = DQuat::from_array(q).dot(w.r).abs();
                assert!(dot > 1.0 - 1e-12, "orientation x, y, z, w of the wrist");
            }
            assert_eq!(
                s.header.origin_ns, s.header.capture_ns,
                "nothing tracked: the origin is the state's own"
            );
        }
        assert!(spread > noise, "the measurements are noisy ({spread})");
        assert_eq!(rig.robot.rejected("non_finite"), 0);
    }
}

// ---------------------------------------------------------------------------------------------
// 2. Lag, convergence, limits.

#[test]
fn follows_a_joint_command_after_the_latency_within_the_limits() {
    let limits = [side_limits(0), side_limits(1)];
    let target = moved(1.0);
    // (rate, latency, ticks from the command to the first motion: ceil(latency / period)).
    for (rate, latency_ms, lag_ticks) in [(100.0, 20.0, 2usize), (20.0, 20.0, 1), (20.0, 120.0, 3)]
    {
        let name = format!("follow{}_{}", rate as u32, latency_ms as u32);
        let mut rig = rig(
            &name,
            json!({ "seed": 2, "latency_ms": latency_ms }),
            rate,
            true,
        );
        let mut states = rig.run(10);
        let mut c = joint_command(&target);
        c.header.origin_ns = T0 - 7 * MS;
        states.push(rig.send(c));
        let sent = states.len() - 1;
        states.extend(rig.run((4.0 * rate) as usize));
        let first = states.iter().position(moving).expect("it moves");
        assert_eq!(
            first - sent,
            lag_ticks,
            "first motion {lag_ticks} ticks after the command at {rate} Hz, {latency_ms} ms"
        );
        // A measurement is an origin of its own, before and while a command is tracked (the
        // command's origin must not circle back through the controller).
        for s in &states {
            assert_eq!(s.header.origin_ns, s.header.capture_ns);
        }
        // Converged (within the noise) and at rest at the end.
        let last = states.last().unwrap();
        for i in 0..2 {
            let e = max_error(&side_joints(last, i), &target[i]);
            assert!(e < 1e-3, "side {i} ends {e} rad from the target");
        }
        let (q, v) = rig.robot.operator().true_state(1).unwrap();
        assert!(max_error(q, &target[1]) < 1e-6);
        assert!(v.iter().all(|v| v.abs() < 1e-4));
        assert_within_limits(&states, &limits, 6e-4);
        // The big arm moves were limited by the velocity limits, not by the bandwidth.
        let top = states
            .iter()
            .map(|s| s.arms[0].joint_velocities[6].abs())
            .fold(0.0, f64::max);
        assert!(
            top > 0.99 * limits[0].velocity[6],
            "joint 7 reaches its velocity limit ({top})"
        );
    }
}

#[test]
fn a_target_at_a_limit_is_reached_without_crossing_it() {
    let limits = [side_limits(0), side_limits(1)];
    let mut target = starts();
    for i in 0..2 {
        target[i][0] = limits[i].upper[0];
        target[i][3] = limits[i].lower[3];
        target[i][7 + 1] = limits[i].upper[7 + 1];
    }
    let mut rig = rig("limit", json!({ "seed": 4, "noise_rad": 0.0 }), 100.0, true);
    let mut states = vec![rig.send(joint_command(&target))];
    states.extend(rig.run(400));
    assert_within_limits(&states, &limits, 0.0);
    let last = states.last().unwrap();
    for i in 0..2 {
        assert!(max_error(&side_joints(last, i), &target[i]) < 1e-6);
    }
}

// ---------------------------------------------------------------------------------------------
// 3. End-effector targets.

#[test]
fn reaches_an_end_effector_target_made_from_known_joints() {
    let ik = ik();
    let known: [[f64; 7]; 2] = [
        [0.25, -0.55, 0.2, -2.1, 0.15, 1.7, 0.6],
        [-0.3, -0.4, -0.15, -2.4, -0.2, 1.9, 1.0],
    ];
    let mut c = RobotCommand::zeroed();
    c.mode = command_mode::TRACK;
    let start = starts();
    let mut wrists = [Iso::IDENTITY; 2];
    for i in 0..2 {
        wrists[i] = ik.fk_wrist(&known[i]);
        c.arms[i].use_joints = 0;
        c.arms[i].ee_position = wrists[i].t.to_array();
        let r = wrists[i].r;
        c.arms[i].ee_orientation = [r.x, r.y, r.z, r.w];
        c.hands[i].copy_from_slice(&start[i][7..]);
    }
    let mut rig = rig("ee", json!({ "seed": 5 }), 100.0, true);
    rig.run(5);
    rig.send(c);
    let states = rig.run(300);
    let last = states.last().unwrap();
    for i in 0..2 {
        let p = last.arms[i].ee_position;
        let e = max_error(&p, &wrists[i].t.to_array());
        let d = (glam::DVec3::from_array(p) - wrists[i].t).length();
        assert!(d < 1e-3, "side {i}: wrist {d} m from the target ({e})");
        let q = DQuat::from_array(last.arms[i].ee_orientation);
        let angle = 2.0 * q.dot(wrists[i].r).abs().min(1.0).acos();
        assert!(angle < 0.01, "side {i}: orientation {angle} rad off");
    }
    assert_eq!(rig.robot.rejected("unreachable"), 0);
    assert_within_limits(&states, &[side_limits(0), side_limits(1)], 6e-4);
}

// ---------------------------------------------------------------------------------------------
// 4. HOLD.

#[test]
fn hold_brakes_to_a_stop_within_the_limits_and_stays() {
    let limits = [side_limits(0), side_limits(1)];
    let target = moved(1.0);
    let mut rig = rig("hold", json!({ "seed": 6, "noise_rad": 0.0 }), 100.0, true);
    let mut states = vec![rig.send(joint_command(&target))];
    // 0.2 s: joint 7 of each arm is at full speed, about 0.5 rad to go.
    states.extend(rig.run(20));
    let before = *states.last().unwrap();
    let speed = before.arms[0].joint_velocities[6].abs();
    assert!(
        speed > 0.9 * limits[0].velocity[6],
        "moving fast before the hold ({speed})"
    );
    let held_at = states.len();
    states.push(rig.send(hold()));
    states.extend(rig.run(200));
    assert!(rig.robot.operator().holding());
    assert_within_limits(&states, &limits, 0.0);
    // At rest within a second, and for good.
    let still =
        |s: &RobotState| (0..2).all(|i| side_velocities(s, i).iter().all(|v| v.abs() <= 1e-6));
    let moving_until = states.iter().rposition(|s| !still(s)).unwrap();
    assert!(
        moving_until - held_at <= 100,
        "at rest {} ticks after HOLD",
        moving_until - held_at
    );
    assert!(
        moving_until + 50 < states.len(),
        "and then still for a while"
    );
    let last = states.last().unwrap();
    for i in 0..2 {
        // Short of the old target: it stopped where it was braking, ...
        assert!(max_error(&side_joints(last, i), &target[i]) > 0.1);
        // ... past the point where the hold was asked (it brakes, it does not go back), ...
        let (j, at) = (6, &states[held_at].arms[i]);
        let dir = (target[i][j] - at.joints[j]).signum();
        assert!(dir * (last.arms[i].joints[j] - at.joints[j]) > 0.0);
        // ... and not farther than the latency plus braking at the acceleration limit allows.
        let v = at.joint_velocities[j].abs();
        let reach = v * 0.02 + v * v / (2.0 * limits[i].acceleration[j]) + 0.01;
        let went = (last.arms[i].joints[j] - at.joints[j]).abs();
        assert!(
            went <= reach,
            "side {i}: {went} rad after HOLD, at most {reach}"
        );
        println!("side {i}: {went} rad after HOLD (at most {reach})");
    }
    // A TRACK command after the hold is followed again.
    states.push(rig.send(joint_command(&target)));
    states.extend(rig.run(300));
    assert!(!rig.robot.operator().holding());
    for i in 0..2 {
        assert!(max_error(&side_joints(states.last().unwrap(), i), &target[i]) < 1e-6);
    }
    assert_within_limits(&states, &limits, 0.0);
}

// ---------------------------------------------------------------------------------------------
// 5. Bad commands.

#[test]
fn bad_commands_are_rejected_and_counted_and_the_last_valid_one_followed() {
    let good = moved(0.5);
    let mut rig = rig("bad", json!({ "seed": 7 }), 100.0, true);
    let mut c = joint_command(&good);
    c.header.capture_ns = T0;
    rig.send(c);
    rig.run(20);
    let stamp = |mut c: RobotCommand, k: u64| {
        c.header.capture_ns = T0 + k * MS;
        c
    };
    // A NaN in a hand target.
    let mut nan = joint_command(&moved(-0.5));
    nan.hands[1][3] = f64::NAN;
    rig.send(stamp(nan, 300));
    // An arm joint beyond its limit.
    let mut out = joint_command(&moved(-0.5));
    out.arms[0].joints[3] = 0.5;
    rig.send(stamp(out, 310));
    // An unknown mode, an unknown use_joints.
    let mut mode = joint_command(&moved(-0.5));
    mode.mode = 7;
    rig.send(stamp(mode, 320));
    let mut uj = joint_command(&moved(-0.5));
    uj.arms[1].use_joints = 2;
    rig.send(stamp(uj, 330));
    // A long quaternion in a pose target.
    let mut quat = joint_command(&moved(-0.5));
    quat.arms[0].use_joints = 0;
    quat.arms[0].ee_position = [0.4, 0.0, 0.5];
    quat.arms[0].ee_orientation = [0.0, 0.0, 0.0, 1.5];
    rig.send(stamp(quat, 340));
    // An infinite pose position.
    let mut inf = quat;
    inf.arms[0].ee_orientation = [0.0, 0.0, 0.0, 1.0];
    inf.arms[0].ee_position[2] = f64::INFINITY;
    rig.send(stamp(inf, 350));
    // A valid command stamped before the last accepted one.
    let mut late = joint_command(&moved(-0.5));
    late.header.capture_ns = T0 - MS;
    rig.send(late);
    for (reason, n) in [
        ("non_finite", 2),
        ("outside_limits", 1),
        ("invalid_field", 2),
        ("quaternion_not_unit", 1),
        ("stamp_backwards", 1),
        ("unreachable", 0),
    ] {
        assert_eq!(rig.robot.rejected(reason), n, "{reason}");
    }
    for i in 0..2 {
        assert_eq!(
            rig.robot.operator().target(i).unwrap(),
            &good[i],
            "side {i} keeps the last valid target"
        );
    }
    let states = rig.run(300);
    for i in 0..2 {
        assert!(max_error(&side_joints(states.last().unwrap(), i), &good[i]) < 1e-3);
    }
    // An unreachable pose for the left arm: that arm keeps its target, the rest is followed.
    let next = moved(0.25);
    let mut far = joint_command(&next);
    far.arms[0].use_joints = 0;
    far.arms[0].ee_position = [10.0, 0.0, 0.5];
    far.arms[0].ee_orientation = [0.0, 0.0, 0.0, 1.0];
    rig.send(stamp(far, 400));
    assert_eq!(rig.robot.rejected("unreachable"), 1);
    let op = rig.robot.operator();
    assert_eq!(&op.target(0).unwrap()[..7], &good[0][..7]);
    assert_eq!(&op.target(0).unwrap()[7..], &next[0][7..]);
    assert_eq!(op.target(1).unwrap(), &next[1]);
    // A HOLD is never refused for its (unused) targets.
    let mut h = hold();
    h.arms[0].joints[0] = f64::NAN;
    rig.send(stamp(h, 410));
    assert!(rig.robot.operator().holding());
    assert_eq!(rig.robot.rejected("non_finite"), 2);
}

// ---------------------------------------------------------------------------------------------
// 6. Determinism.

/// The tick of the pose command in [`scripted`].
const POSE_TICK: usize = 91;

/// A scripted run: joint command, pose command, HOLD, joint command again.
fn scripted(name: &str, seed: u64) -> Vec<RobotState> {
    let ik = ik();
    let mut rig = rig(name, json!({ "seed": seed }), 100.0, true);
    let mut out = rig.run(10);
    out.push(rig.send(joint_command(&moved(0.6))));
    out.extend(rig.run(80));
    let mut pose = joint_command(&moved(-0.3));
    for i in 0..2 {
        let w = ik.fk_wrist(&[0.1, -0.6, 0.1, -2.2, 0.1, 1.6, 0.7]);
        pose.arms[i].use_joints = 0;
        pose.arms[i].ee_position = w.t.to_array();
        pose.arms[i].ee_orientation = [w.r.x, w.r.y, w.r.z, w.r.w];
    }
    assert_eq!(out.len(), POSE_TICK);
    out.push(rig.send(pose));
    out.extend(rig.run(80));
    out.push(rig.send(hold()));
    out.extend(rig.run(30));
    out.push(rig.send(joint_command(&moved(0.2))));
    out.extend(rig.run(60));
    out
}

#[test]
fn the_same_seed_and_commands_give_the_same_states() {
    let a = scripted("det_a", 3);
    let b = scripted("det_b", 3);
    let c = scripted("det_c", 4);
    assert_eq!(a.len(), b.len());
    let bits = |s: &RobotState| -> Vec<u64> {
        s.arms
            .iter()
            .flat_map(|a| {
                a.joints
                    .iter()
                    .chain(&a.joint_velocities)
                    .chain(&a.ee_position)
                    .chain(&a.ee_orientation)
                    .copied()
                    .collect::<Vec<_>>()
            })
            .chain(s.hands.iter().flatten().copied())
            .map(f64::to_bits)
            .collect()
    };
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(bits(x), bits(y), "state {k} differs between equal runs");
        assert_eq!(x.header.capture_ns, y.header.capture_ns);
        assert_eq!(x.header.origin_ns, y.header.origin_ns);
    }
    let mut differ = 0;
    for (k, (x, y)) in a.iter().zip(&c).enumerate() {
        for i in 0..2 {
            // Until the pose command (whose IK starts from the measured joints) the motion is
            // the same: the noise is on the measurement only ...
            if k < POSE_TICK {
                assert_eq!(x.arms[i].joint_velocities, y.arms[i].joint_velocities);
            }
            // ... and the measurements differ, by about the noise.
            if side_joints(x, i) != side_joints(y, i) {
                differ += 1;
            }
            assert!(max_error(&side_joints(x, i), &side_joints(y, i)) < 1e-2);
        }
    }
    assert_eq!(
        differ,
        2 * a.len(),
        "every measurement differs with another seed"
    );
    // The two sides draw different noise.
    let s = &a[0];
    let d0: Vec<f64> = (0..7)
        .map(|j| s.arms[0].joints[j] - PANDA_READY[j])
        .collect();
    let d1: Vec<f64> = (0..7)
        .map(|j| s.arms[1].joints[j] - PANDA_READY[j])
        .collect();
    assert_ne!(d0, d1);
}

/// Publishes a zeroed state every step: what a host's step costs without an operator's work.
struct Beacon {
    state: Output<RobotState>,
}
impl Operator for Beacon {
    const KIND: &'static str = "t.beacon";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            state: p.output("state"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        ctx.send(&self.state, &RobotState::zeroed())?;
        Ok(Step::Continue)
    }
}

#[test]
fn a_step_allocates_nothing() {
    let ik = ik();
    let mut rig = rig("alloc", json!({ "seed": 8 }), 100.0, true);
    // The host's own share: a step that only publishes one state.
    let mut cfg = iceoryx2::config::Config::global_config().clone();
    cfg.global.prefix =
        FileName::new(format!("dfsim_{}_allocbeacon_", std::process::id()).as_bytes()).unwrap();
    let mut beacon: Host<local::Service, Beacon> = Host::launch(
        NodeLaunch {
            rate_hz: Some(100.0),
            ..launch(
                "allocbeacon",
                "beacon",
                &[],
                &[("state", "dexflow/allocbeacon/beacon/state".into())],
                serde_json::Value::Null,
            )
        },
        &cfg,
    )
    .unwrap();
    let mut beacon_tick = |k: u64| {
        let before = allocations();
        beacon.step_at(T0 + k * 10 * MS).unwrap();
        allocations() - before
    };
    for k in 0..3 {
        beacon_tick(k);
    }
    rig.run(3);
    let mut pose = joint_command(&moved(0.3));
    let w = ik.fk_wrist(&[0.1, -0.6, 0.1, -2.2, 0.1, 1.6, 0.7]);
    pose.arms[1].use_joints = 0;
    pose.arms[1].ee_position = w.t.to_array();
    pose.arms[1].ee_orientation = [w.r.x, w.r.y, w.r.z, w.r.w];
    let mut nan = joint_command(&moved(0.3));
    nan.arms[0].joints[2] = f64::NAN;
    let mut far = pose;
    far.arms[1].ee_position = [5.0, 5.0, 5.0];
    let commands = [
        Some(joint_command(&moved(0.5))),
        None,
        Some(pose),
        None,
        Some(nan),
        Some(far),
        Some(hold()),
        None,
        Some(joint_command(&moved(-0.2))),
    ];
    let (mut robot, mut host) = (0, 0);
    for c in commands {
        for k in 0..20 {
            if k == 0
                && let Some(c) = c
            {
                QUEUE.with(|q| q.borrow_mut().push_back(c));
            }
            let (_, made) = rig.counted_tick();
            robot += made;
            host += beacon_tick(rig.ticks);
        }
    }
    assert_eq!(rig.robot.rejected("non_finite"), 1);
    assert_eq!(rig.robot.rejected("unreachable"), 1);
    println!("180 steps: {robot} allocations, {host} for the same steps of a bare host");
    assert_eq!(
        robot, host,
        "the operator's steps allocate nothing of their own"
    );
}

// ---------------------------------------------------------------------------------------------
// 7. Config errors.

fn refused(config: serde_json::Value) -> ConfigError {
    let direct = dexflow_runtime::host::describe::<SimBimanual>(&config)
        .expect_err(&format!("{config} was accepted"));
    let catalog = dexflow_operators::Builtins
        .describe("robot.sim_bimanual", &config)
        .expect("the catalog knows robot.sim_bimanual")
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
    let d = dexflow_runtime::host::describe::<SimBimanual>(&serde_json::Value::Null).unwrap();
    assert_eq!(d.inputs.len(), 1);
    assert_eq!(d.inputs[0].name, "command");
    assert_eq!(d.inputs[0].type_name, "dexflow.RobotCommand.v1");
    assert!(!d.inputs[0].required && !d.inputs[0].queued);
    assert_eq!(d.outputs[0].name, "state");
    assert_eq!(d.outputs[0].type_name, "dexflow.RobotState.v1");
    assert!(dexflow_operators::kinds().contains(&"robot.sim_bimanual"));

    for (field, bad) in [
        ("latency_ms", json!(-1.0)),
        ("latency_ms", json!(5000.0)),
        ("bandwidth_hz", json!(0.0)),
        ("bandwidth_hz", json!(400.0)),
        ("noise_rad", json!(-1e-4)),
        ("physics_dt_ms", json!(0.0)),
        ("physics_dt_ms", json!(80.0)),
        ("seed", json!(-3)),
        ("seed", json!("one")),
    ] {
        let e = refused(json!({ field: bad }));
        assert_eq!(e.path, vec![key(field)], "{e:?}");
    }
    // A start posture outside the limits names the field and the joint.
    let mut arm = PANDA_READY;
    arm[3] = 0.5;
    let e = refused(json!({ "right_arm": arm }));
    assert_eq!(e.path, vec![key("right_arm")], "{e:?}");
    assert!(e.message.contains("joint 3"), "{e:?}");
    let mut hand = leap_rest(HandSide::Left);
    hand[1] = f64::MAX;
    let e = refused(json!({ "left_hand": hand }));
    assert_eq!(e.path, vec![key("left_hand")], "{e:?}");
    // The wrong number of joints.
    let e = refused(json!({ "left_arm": [0.0, 0.0] }));
    assert_eq!(e.path.first(), Some(&key("left_arm")), "{e:?}");
    let e = refused(json!({ "right_hand": PANDA_READY }));
    assert_eq!(e.path.first(), Some(&key("right_hand")), "{e:?}");
    // Unknown keys.
    let e = refused(json!({ "latency": 20 }));
    assert!(e.message.contains("latency"), "{e:?}");
    // Valid postures and settings pass.
    let ok = json!({
        "seed": 9, "latency_ms": 0.0, "bandwidth_hz": 2.0, "noise_rad": 0.0, "physics_dt_ms": 0.5,
        "left_arm": PANDA_READY, "right_hand": leap_rest(HandSide::Right),
    });
    assert!(dexflow_runtime::host::describe::<SimBimanual>(&ok).is_ok());
}

#[test]
fn a_configured_start_posture_is_where_it_stands() {
    let mut left_arm = PANDA_READY;
    left_arm[0] = 0.4;
    left_arm[5] = 2.0;
    let mut right_hand = leap_rest(HandSide::Right);
    right_hand[5] = 0.9;
    let mut rig = rig(
        "posture",
        json!({ "left_arm": left_arm, "right_hand": right_hand, "noise_rad": 0.0 }),
        100.0,
        false,
    );
    let s = rig.run(3);
    assert_eq!(s[2].arms[0].joints, left_arm);
    assert_eq!(s[2].hands[1], right_hand);
    assert_eq!(s[2].arms[1].joints, PANDA_READY);
    assert_eq!(s[2].hands[0], leap_rest(HandSide::Left));
}
