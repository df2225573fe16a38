//! `control.dexcap` hosted between a feeding and a collecting node, stepped on one thread at
//! chosen times (20 Hz ticks), with a robot that is either perfect (its next state is the last
//! command) or frozen:
//!
//! 1. the requery rule in the loop: a goal reached at tick k queries at tick k and moves on to the
//!    chunk's next step; a goal never reached queries at exactly tick h;
//! 2. the safe hold: no state, a stale state, no plan, a stale plan, a NaN goal, a hand goal out of
//!    its limits, a wrist goal out of reach, a hand into the table: each holds with its reason
//!    counted, stops within the limits, asks for a new plan when the plan is at fault, and
//!    resumes when valid input returns;
//! 3. one query in flight at a time, and a new chunk starting at the step its age calls for.
//!
//! No figure here is a wall-clock duration: time is the tick count.

// Sides and joints index several parallel arrays at once.
#![allow(clippy::needless_range_loop)]

mod support;
use support::{iox_config, launch};

use std::cell::RefCell;
use std::collections::VecDeque;

use dexflow_control::motion::Limits;
use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig};
use dexflow_kinematics::robots::{HandSide, PANDA_READY, Panda};
use dexflow_operators::retarget::{DEFAULT_MOUNT, leap_rest};
use dexflow_operators::robot::Goal;
use dexflow_operators::robot::control::{Controller, HoldReason};
use dexflow_runtime::host::Host;
use dexflow_runtime::launch::NodeLaunch;
use dexflow_runtime::operator::*;
use dexflow_schemas::*;
use iceoryx2::prelude::*;
use serde_json::json;

#[derive(Debug)]
enum Sample {
    State(Box<RobotState>),
    Chunk(Box<ActionChunk>),
    Human(Box<RobotCommand>),
}

#[derive(Default)]
struct Seen {
    commands: Vec<RobotCommand>,
    requests: Vec<RobotState>,
}

thread_local! {
    static QUEUE: RefCell<VecDeque<Sample>> = const { RefCell::new(VecDeque::new()) };
    static SEEN: RefCell<Seen> = RefCell::new(Seen::default());
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
struct Empty {}

struct Feed {
    state: Output<RobotState>,
    actions: Output<ActionChunk>,
    human: Output<RobotCommand>,
}
impl Operator for Feed {
    const KIND: &'static str = "t.feed";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            state: p.output("state"),
            actions: p.output("actions"),
            human: p.output("human"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        while let Some(s) = QUEUE.with(|q| q.borrow_mut().pop_front()) {
            match s {
                Sample::State(m) => ctx.send(&self.state, &*m)?,
                Sample::Chunk(m) => ctx.send(&self.actions, &*m)?,
                Sample::Human(m) => ctx.send(&self.human, &*m)?,
            }
        }
        Ok(Step::Continue)
    }
}

struct Collect {
    command: QueuedInput<RobotCommand>,
    request: QueuedInput<RobotState>,
}
impl Operator for Collect {
    const KIND: &'static str = "t.collect";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            command: p.queued_input("command"),
            request: p.queued_input("request"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            ctx.for_each(&self.command, |c| s.commands.push(*c));
            ctx.for_each(&self.request, |c| s.requests.push(*c));
        });
        Ok(Step::Continue)
    }
}

const MS: u64 = 1_000_000;
const TICK: u64 = 50 * MS;
const T0: u64 = 1_000 * MS;
const DOF: usize = 23;

fn at(k: u64) -> u64 {
    T0 + k * TICK
}

/// The robot's joints, arm then hand, per side.
type Joints = [[f64; DOF]; 2];

struct Rig {
    feed: Host<local::Service, Feed>,
    node: Host<local::Service, Controller>,
    collect: Host<local::Service, Collect>,
    arm: ArmIk,
    limits: [Limits; 2],
}

fn rig(name: &str, config: serde_json::Value) -> Rig {
    rig_with(name, config, false)
}

/// The rig, with the controller's `human` input connected to the feed when `human`.
fn rig_with(name: &str, config: serde_json::Value, human: bool) -> Rig {
    let cfg = iox_config("dfct", name);
    let s = |n: &str, o: &str| format!("dexflow/{name}/{n}/{o}");
    let feed = Host::launch(
        launch(
            name,
            "feed",
            &[],
            &[
                ("state", s("feed", "state")),
                ("actions", s("feed", "actions")),
                ("human", s("feed", "human")),
            ],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    let mut inputs = vec![
        ("state", s("feed", "state")),
        ("actions", s("feed", "actions")),
    ];
    if human {
        inputs.push(("human", s("feed", "human")));
    }
    let node = Host::launch(
        NodeLaunch {
            rate_hz: Some(20.0),
            ..launch(
                name,
                "control",
                &inputs,
                &[
                    ("command", s("control", "command")),
                    ("request", s("control", "request")),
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
                ("command", s("control", "command")),
                ("request", s("control", "request")),
            ],
            &[],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    QUEUE.with(|q| q.borrow_mut().clear());
    SEEN.with(|s| *s.borrow_mut() = Seen::default());
    let arm = ArmIk::new(
        Panda::load(),
        ArmIkConfig {
            mount: DEFAULT_MOUNT,
            ..ArmIkConfig::default()
        },
    )
    .unwrap();
    let side_limits = Limits::side;
    Rig {
        feed,
        node,
        collect,
        arm,
        limits: [side_limits(HandSide::Left), side_limits(HandSide::Right)],
    }
}

fn ready() -> Joints {
    let mut q = [[0.0; DOF]; 2];
    for (side, hs) in [HandSide::Left, HandSide::Right].into_iter().enumerate() {
        q[side][..7].copy_from_slice(&PANDA_READY);
        q[side][7..].copy_from_slice(&leap_rest(hs));
    }
    q
}

impl Rig {
    /// The robot state at joints `q`, stamped `t`, with the wrist poses by FK.
    fn state(&self, q: &Joints, t: u64) -> RobotState {
        let mut s = RobotState::zeroed();
        s.header.capture_ns = t;
        for side in 0..2 {
            let mut arm = [0.0; 7];
            arm.copy_from_slice(&q[side][..7]);
            let w = self.arm.fk_wrist(&arm);
            s.arms[side].joints = arm;
            s.arms[side].ee_position = w.t.to_array();
            s.arms[side].ee_orientation = [w.r.x, w.r.y, w.r.z, w.r.w];
            s.hands[side].copy_from_slice(&q[side][7..]);
        }
        s
    }

    /// The action row whose goal is the robot at `q`.
    fn row(&self, q: &Joints) -> [f32; ACTION_DIM] {
        let s = self.state(q, 1);
        Goal {
            position: [s.arms[0].ee_position, s.arms[1].ee_position],
            orientation: [s.arms[0].ee_orientation, s.arms[1].ee_orientation],
            hands: s.hands,
        }
        .to_action()
    }

    fn queue_state(&self, q: &Joints, t: u64) {
        let s = self.state(q, t);
        QUEUE.with(|qu| qu.borrow_mut().push_back(Sample::State(Box::new(s))));
    }

    /// Steps feed, controller, collector at `t`: the command of this tick and the requests.
    fn tick(&mut self, t: u64) -> (RobotCommand, Vec<RobotState>) {
        self.feed.step_at(t).unwrap();
        self.node.step_at(t).unwrap();
        self.collect.step_at(t).unwrap();
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            let c = std::mem::take(&mut s.commands);
            assert_eq!(c.len(), 1, "one command per tick");
            (c[0], std::mem::take(&mut s.requests))
        })
    }

    fn holding(&self) -> Option<HoldReason> {
        self.node.operator().holding()
    }

    /// The commanded joints as the robot's next joints (a perfect robot).
    fn follow(c: &RobotCommand) -> Joints {
        let mut q = [[0.0; DOF]; 2];
        for side in 0..2 {
            q[side][..7].copy_from_slice(&c.arms[side].joints);
            q[side][7..].copy_from_slice(&c.hands[side]);
        }
        q
    }

    /// Every commanded joint within its limits, and the step from `prev` within the velocity
    /// limits over one tick.
    fn check_command(&self, c: &RobotCommand, prev: Option<&RobotCommand>, when: &str) {
        let q = Self::follow(c);
        for side in 0..2 {
            assert_eq!(c.arms[side].use_joints, 1, "{when}");
            self.limits[side]
                .check("command", &q[side], true)
                .unwrap_or_else(|e| panic!("{when}: {e}"));
            if let Some(p) = prev {
                let pq = Self::follow(p);
                for j in 0..DOF {
                    let v = (q[side][j] - pq[side][j]).abs() / 0.05;
                    assert!(
                        v <= self.limits[side].velocity[j] * (1.0 + 1e-6),
                        "{when}: side {side} joint {j} moves at {v} rad/s, limit {}",
                        self.limits[side].velocity[j]
                    );
                }
            }
        }
    }
}

fn chunk(rows: &[[f32; ACTION_DIM]], execute: u32, capture: u64) -> Box<ActionChunk> {
    let mut c = Box::new(ActionChunk::zeroed());
    c.horizon = rows.len() as u32;
    c.execute = execute;
    c.header.capture_ns = capture;
    c.observation_ns[2] = capture;
    c.actions[..rows.len()].copy_from_slice(rows);
    c
}

fn queue_chunk(c: Box<ActionChunk>) {
    QUEUE.with(|q| q.borrow_mut().push_back(Sample::Chunk(c)));
}

/// Whether `s` is within the default tolerances (1 cm, 0.1 rad, 0.1 rad) of `g`.
fn distance_within(s: &RobotState, g: &Goal) -> bool {
    use dexflow_policy::requery::*;
    (0..2).all(|side| {
        position_distance(s.arms[side].ee_position, g.position[side]) <= 0.01
            && orientation_distance(s.arms[side].ee_orientation, g.orientation[side]) <= 0.1
            && joint_distance(&s.hands[side], &g.hands[side]) <= 0.1
    })
}

/// The ready pose with the right arm's joint 0 turned by `a` and the right index finger bent by
/// `b`.
fn moved(a: f64, b: f64) -> Joints {
    let mut q = ready();
    q[1][0] += a;
    q[1][7 + 1] += b;
    q
}

#[test]
fn a_reached_goal_queries_at_once_and_moves_to_the_next_step() {
    // No re-request of an unanswered query within the test's 60 ticks.
    let mut r = rig(
        "reach",
        json!({ "requery": { "h": 10 }, "request_timeout_ms": 10000 }),
    );
    let mut q = ready();
    // Tick 0: state, no plan: hold, ask for a plan.
    r.queue_state(&q, at(0));
    let (c, req) = r.tick(at(0));
    assert_eq!(c.mode, command_mode::HOLD);
    assert_eq!(r.holding(), Some(HoldReason::NoPlan));
    assert_eq!(req.len(), 1, "the first plan is asked for");
    // While it is in flight, no second request.
    r.queue_state(&q, at(1));
    let (_, req) = r.tick(at(1));
    assert!(req.is_empty(), "one query in flight at a time");

    // The answer, taken at tick 2: it carries the request's stamp (tick 0), so its rows 0 and 1
    // are past and its step 2 is due; then three goals, 0.1 rad steps of the right arm's first
    // joint.
    let goals = [moved(0.1, 0.2), moved(0.2, 0.3), moved(0.3, 0.4)];
    let past = r.row(&ready());
    let rows: Vec<_> = [past, past]
        .into_iter()
        .chain(goals.iter().map(|g| r.row(g)))
        .collect();
    queue_chunk(chunk(&rows, 5, at(0)));
    let rows = &rows[2..];
    r.queue_state(&q, at(2));
    let mut prev: Option<RobotCommand> = None;
    let mut reached_at = None;
    // The distance of the state each tick decided on to the first goal: within the tolerances?
    let goal0 = Goal::from_action(&rows[0]).unwrap();
    let mut within = Vec::new();
    for k in 2..60 {
        let decided_on = r.state(&q, at(k));
        within.push((k, distance_within(&decided_on, &goal0)));
        let (c, req) = r.tick(at(k));
        r.check_command(&c, prev.as_ref(), &format!("tick {k}"));
        assert_eq!(c.mode, command_mode::TRACK, "tick {k}: {:?}", r.holding());
        q = Rig::follow(&c);
        r.queue_state(&q, at(k + 1));
        prev = Some(c);
        if !req.is_empty() {
            // The request is the state the decision was made on.
            assert_eq!(req[0].header.capture_ns, at(k));
            for side in 0..2 {
                assert_eq!(req[0].arms[side].joints, decided_on.arms[side].joints);
                assert_eq!(req[0].hands[side], decided_on.hands[side]);
            }
            reached_at = Some(k);
            break;
        }
    }
    // The query went out at the first tick whose state was within the tolerances of the goal.
    let k = reached_at.expect("the goal was reached");
    let first_within = within.iter().find(|w| w.1).map(|w| w.0);
    assert_eq!(first_within, Some(k), "{within:?}");
    assert!(k >= 4, "reached at tick {k}: the motion is jerk-limited");
    let (_, _, reached, timed_out) = r.node.operator().counts();
    assert_eq!((reached, timed_out), (1, 0));
    // Keep following: the second goal comes next (the request is in flight: no new one).
    for k2 in k + 1..k + 40 {
        let (c, req) = r.tick(at(k2));
        assert!(
            req.is_empty(),
            "tick {k2}: a second query while one is in flight"
        );
        q = Rig::follow(&c);
        r.queue_state(&q, at(k2 + 1));
    }
    // The arm is redundant: the goal is the wrist pose and the hands, not arm joints.
    let last = Goal::from_action(&rows[2]).unwrap();
    assert!(
        distance_within(&r.state(&q, 0), &last),
        "the chunk's last goal is not reached after 40 ticks"
    );
}

#[test]
fn a_goal_never_reached_queries_at_exactly_tick_h() {
    for h in [1u32, 3, 10] {
        let mut r = rig(&format!("h{h}"), json!({ "requery": { "h": h } }));
        let q = ready();
        r.queue_state(&q, at(0));
        let (_, req) = r.tick(at(0));
        assert_eq!(req.len(), 1);
        // A far goal, and a robot that does not move (frozen): never reached.
        let rows = [r.row(&moved(1.0, 0.5))];
        // The answer to the request of tick 0 (its stamp), taken at tick 1.
        queue_chunk(chunk(&rows, 1, at(0)));
        let mut queried = Vec::new();
        for k in 1..=(3 * h as u64 + 2) {
            r.queue_state(&q, at(k));
            let (c, req) = r.tick(at(k));
            assert_eq!(c.mode, command_mode::TRACK);
            if !req.is_empty() {
                queried.push(k);
                // Answer at once with the same far goal: a new chunk, a new count.
                queue_chunk(chunk(&rows, 1, at(k)));
            }
        }
        // The chunk is taken at tick 1, so the goal's tick h is tick h; then every h ticks.
        let expected: Vec<u64> = (1..=3).map(|i| i * h as u64).collect();
        assert_eq!(
            &queried[..3],
            &expected[..],
            "h = {h}: queries at ticks {queried:?}"
        );
        let (_, _, reached, timed_out) = r.node.operator().counts();
        assert_eq!(reached, 0);
        assert!(timed_out >= 3);
    }
}

/// Runs the rig to a tracking state on a far goal (the plan's observations at tick 0); returns it
/// with the robot's joints and the next tick.
fn tracking(name: &str) -> (Rig, Joints, u64) {
    let mut r = rig(
        name,
        json!({ "max_state_age_ms": 150, "max_plan_age_ms": 2000 }),
    );
    let mut q = ready();
    r.queue_state(&q, at(0));
    r.tick(at(0));
    let rows = [r.row(&moved(0.8, 0.6))];
    queue_chunk(chunk(&rows, 1, at(0)));
    let mut k = 1;
    // The robot stands still (its state is the ready pose), so the goal is never reached and no
    // query goes out before tick h = 10; the commands move along the trajectory.
    while k < 8 {
        r.queue_state(&q, at(k));
        let (c, req) = r.tick(at(k));
        assert_eq!(c.mode, command_mode::TRACK, "tick {k}");
        assert!(req.is_empty(), "tick {k}: a query");
        k += 1;
    }
    q = ready();
    (r, q, k)
}

/// The commands' joint speed (rad/s over one tick) of the fastest joint.
fn speed(a: &RobotCommand, b: &RobotCommand) -> f64 {
    let (qa, qb) = (Rig::follow(a), Rig::follow(b));
    (0..2)
        .flat_map(|s| (0..DOF).map(move |j| (s, j)))
        .map(|(s, j)| (qa[s][j] - qb[s][j]).abs() / 0.05)
        .fold(0.0, f64::max)
}

fn queue_human(capture: u64) {
    let mut c = RobotCommand::zeroed();
    c.header.capture_ns = capture;
    c.mode = command_mode::TRACK;
    QUEUE.with(|q| q.borrow_mut().push_back(Sample::Human(Box::new(c))));
}

#[test]
fn a_lost_human_holds_the_robot_and_its_return_resumes() {
    let mut r = rig_with(
        "human",
        json!({ "max_state_age_ms": 150, "max_plan_age_ms": 2000, "max_human_age_ms": 150 }),
        true,
    );
    let q = ready();
    let rows = [r.row(&moved(0.8, 0.6))];
    // No human sample yet: held, with a good state and plan.
    for k in 0..3 {
        r.queue_state(&q, at(k));
        if k == 0 {
            queue_chunk(chunk(&rows, 1, at(0)));
        }
        let (c, _) = r.tick(at(k));
        assert_eq!(c.mode, command_mode::HOLD, "tick {k}");
        assert_eq!(r.holding(), Some(HoldReason::HumanLost), "tick {k}");
    }
    // The human present: tracking.
    let mut prev = None;
    for k in 3..8 {
        r.queue_state(&q, at(k));
        queue_human(at(k));
        let (c, _) = r.tick(at(k));
        assert_eq!(c.mode, command_mode::TRACK, "tick {k}: {:?}", r.holding());
        prev = Some(c);
    }
    // The human silent: its last sample (tick 7) is used while at most 150 ms old (ticks 8-10),
    // then the robot holds, with a stop within the limits.
    let before = r.node.rejected("hold_human_lost");
    for k in 8..20 {
        let q_now = Rig::follow(prev.as_ref().unwrap());
        r.queue_state(&q_now, at(k));
        let (c, _) = r.tick(at(k));
        r.check_command(&c, prev.as_ref(), &format!("tick {k}"));
        if k <= 10 {
            assert_eq!(c.mode, command_mode::TRACK, "tick {k}");
        } else {
            assert_eq!(c.mode, command_mode::HOLD, "tick {k}");
            assert_eq!(r.holding(), Some(HoldReason::HumanLost), "tick {k}");
        }
        prev = Some(c);
    }
    assert_eq!(r.node.rejected("hold_human_lost") - before, 9);
    // A stamp from the future is no better.
    let q_now = Rig::follow(prev.as_ref().unwrap());
    r.queue_state(&q_now, at(20));
    queue_human(at(20) + 1_000 * MS);
    let (c, _) = r.tick(at(20));
    assert_eq!(c.mode, command_mode::HOLD);
    // The human back: tracking resumes from the measured state.
    let q_now = Rig::follow(&c);
    r.queue_state(&q_now, at(21));
    queue_human(at(21));
    let (c2, _) = r.tick(at(21));
    assert_eq!(c2.mode, command_mode::TRACK, "{:?}", r.holding());
    r.check_command(&c2, Some(&c), "resumed");
}

#[test]
fn a_stale_state_holds_with_a_stop_within_limits_and_resumes() {
    let (mut r, q, mut k) = tracking("stale");
    let (moving, _) = r.tick(at(k));
    k += 1;
    // No state from here on: within the deadline (150 ms: 3 ticks) the last one is used.
    let mut prev = moving;
    let mut held = Vec::new();
    for _ in 0..20 {
        let (c, _) = r.tick(at(k));
        r.check_command(&c, Some(&prev), &format!("tick {k}"));
        if c.mode == command_mode::HOLD {
            held.push(speed(&c, &prev));
            assert_eq!(r.holding(), Some(HoldReason::StaleState));
        }
        prev = c;
        k += 1;
    }
    assert!(held.len() >= 15, "held for {} of 20 ticks", held.len());
    assert!(r.node.rejected("hold_stale_state") >= 15);
    // The stop decelerates to standing still.
    assert!(
        *held.last().unwrap() < 1e-9,
        "still moving at {:?}",
        held.last()
    );
    // State again: tracking resumes from it.
    let q_now = Rig::follow(&prev);
    let _ = q;
    r.queue_state(&q_now, at(k));
    let (c, _) = r.tick(at(k));
    assert_eq!(c.mode, command_mode::TRACK, "{:?}", r.holding());
    r.check_command(&c, Some(&prev), "resumed");
}

#[test]
fn bad_goals_hold_and_ask_for_a_new_plan() {
    // (what, the row's defect, the expected reason)
    type Spoil = fn(&mut [f32; ACTION_DIM]);
    let cases: [(&str, Spoil, HoldReason); 4] = [
        ("nan", |a| a[3] = f32::NAN, HoldReason::InvalidTarget),
        // The right hand's index MCP far past its limit.
        (
            "hand limit",
            |a| a[14 + 16 + 1] = 4.0,
            HoldReason::InvalidTarget,
        ),
        // The left wrist 3 m away.
        ("reach", |a| a[0] = 3.0, HoldReason::Unreachable),
        // The right wrist at the table's height (z = 0 in the arm's base frame), in front of the
        // arm: the hand would be in the table.
        (
            "table",
            |a| {
                a[3] = 0.45;
                a[5] = 0.03;
            },
            HoldReason::Table,
        ),
    ];
    for (what, spoil, reason) in cases {
        let (mut r, mut q, mut k) = tracking(&format!("bad{}", what.replace(' ', "")));
        let mut row = r.row(&moved(0.3, 0.2));
        spoil(&mut row);
        queue_chunk(chunk(&[row], 1, at(k)));
        let mut prev: Option<RobotCommand> = None;
        let mut requests = 0;
        for _ in 0..12 {
            r.queue_state(&q, at(k));
            let (c, req) = r.tick(at(k));
            r.check_command(&c, prev.as_ref(), &format!("{what}: tick {k}"));
            assert_eq!(c.mode, command_mode::HOLD, "{what}: tick {k}");
            assert_eq!(r.holding(), Some(reason), "{what}");
            requests += req.len();
            q = Rig::follow(&c);
            prev = Some(c);
            k += 1;
        }
        let name = match reason {
            HoldReason::InvalidTarget => "hold_invalid_target",
            HoldReason::Unreachable => "hold_unreachable",
            _ => "hold_table",
        };
        assert_eq!(r.node.rejected(name), 12, "{what}");
        assert_eq!(
            requests, 1,
            "{what}: a new plan is asked for, once (in flight)"
        );
        // A valid chunk: tracking again.
        let row = r.row(&moved(0.3, 0.2));
        queue_chunk(chunk(&[row], 1, at(k)));
        r.queue_state(&q, at(k));
        let (c, _) = r.tick(at(k));
        assert_eq!(c.mode, command_mode::TRACK, "{what}: {:?}", r.holding());
        r.check_command(&c, prev.as_ref(), &format!("{what}: resumed"));
    }
}

#[test]
fn an_old_plan_holds_and_a_late_chunk_starts_at_its_due_step() {
    let (mut r, mut q, mut k) = tracking("oldplan");
    // 2 s after the chunk's observations (tick 0), the plan is stale.
    let mut stale_at = None;
    while k < 60 {
        r.queue_state(&q, at(k));
        let (c, _) = r.tick(at(k));
        q = Rig::follow(&c);
        if c.mode == command_mode::HOLD && stale_at.is_none() {
            stale_at = Some(k);
            assert_eq!(r.holding(), Some(HoldReason::StalePlan));
        }
        k += 1;
    }
    // The first tick more than 2000 ms (40 ticks) after tick 0.
    assert_eq!(
        stale_at,
        Some(41),
        "the plan went stale at tick {stale_at:?}"
    );
    // A chunk whose observations are 3 ticks old starts at its step 3.
    let steps: Vec<_> = (0..6).map(|i| r.row(&moved(0.1 * i as f64, 0.1))).collect();
    queue_chunk(chunk(&steps, 6, at(k - 3)));
    r.queue_state(&q, at(k));
    let (c, _) = r.tick(at(k));
    assert_eq!(c.mode, command_mode::TRACK);
    let goal = Goal::from_action(&steps[3]).unwrap();
    for side in 0..2 {
        assert_eq!(c.arms[side].ee_position, goal.position[side]);
    }
}

#[test]
fn no_state_holds_and_config_errors_name_their_field() {
    let mut r = rig("nostate", json!({}));
    let (c, req) = r.tick(at(0));
    assert_eq!(c.mode, command_mode::HOLD);
    assert_eq!(r.holding(), Some(HoldReason::NoState));
    assert!(req.is_empty(), "no query without a state");
    assert_eq!(r.node.rejected("hold_no_state"), 1);

    let catalog = dexflow_operators::Builtins;
    use dexflow_runtime::catalog::Catalog;
    for (config, field) in [
        (json!({ "requery": { "h": 0 } }), "requery"),
        (json!({ "max_state_age_ms": -1 }), "max_state_age_ms"),
        (json!({ "table": { "hand_radius_m": 0 } }), "table"),
        (json!({ "bogus": 1 }), "bogus"),
    ] {
        let e = catalog
            .describe("control.dexcap", &config)
            .unwrap()
            .unwrap_err();
        let text = format!("{e:?}");
        assert!(text.contains(field), "{config}: {text}");
    }
}

#[test]
fn a_chunk_sent_again_keeps_its_step_and_its_tick_count() {
    // `control.correction` sends the policy's chunk again with every human sample (the same
    // stamps, re-corrected rows): the goal must stay the current step until it is reached, and
    // the h-tick count must go on, not restart.
    let mut r = rig("resend", json!({ "requery": { "h": 10 } }));
    let q = ready();
    r.queue_state(&q, at(0));
    r.tick(at(0));
    let rows: Vec<_> = [moved(1.0, 0.5), moved(1.1, 0.5), moved(1.2, 0.5)]
        .iter()
        .map(|g| r.row(g))
        .collect();
    // Taken at tick 1, one tick after its observations: its step 1 is due then.
    let due = Goal::from_action(&rows[1]).unwrap();
    let mut queried = Vec::new();
    for k in 1..=12 {
        // The same chunk (observations at tick 0) every tick; a frozen robot never reaches it.
        queue_chunk(chunk(&rows, 3, at(0)));
        r.queue_state(&q, at(k));
        let (c, req) = r.tick(at(k));
        assert_eq!(c.mode, command_mode::TRACK, "tick {k}");
        // Still that step, although k ticks have passed since its observations.
        assert_eq!(c.arms[1].ee_position, due.position[1], "tick {k}");
        if !req.is_empty() {
            queried.push(k);
        }
    }
    // Taken at tick 1 (its own count 1), so h = 10 ticks end at tick 10.
    assert_eq!(queried, [10], "queries at ticks {queried:?}");
}
