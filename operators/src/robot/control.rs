//! `control.dexcap`: DexCap's 20 Hz robot controller.
//!
//! It holds the current goal, one step of the latest action chunk (wrist poses for both arms,
//! joints for both LEAP hands), and moves toward it with ruckig jerk-limited trajectories within
//! the Franka and LEAP limits ([`JointMotion`]): the wrist goals become arm joint targets through
//! the arm IK (warm-started from the trajectory), and each tick commands the trajectory's next
//! state (`use_joints = 1`).
//!
//! # The requery rule (paper, appendix "Robot controller details")
//! After every tick the robot's proprioception is compared with the goal (wrist positions,
//! orientations and hand joints, [`Tolerances`]). Reached: the policy is queried for the next
//! action, and the next step of the current chunk becomes the goal; not reached within `h` ticks
//! (h = 10): the policy is queried anew. A query is a `request` carrying the state it was decided
//! on; while it is in flight the controller keeps executing the current chunk and sends no other
//! (until the chunk that carries the request's stamp back arrives, or `request_timeout_ms`). A
//! new chunk starts at the step that matches the time elapsed since its observations, so
//! inference latency does not replay steps that are already past; the same chunk sent again
//! (re-corrected by `control.correction`) keeps its step and its tick count.
//!
//! # Safe hold
//! The controller holds (a ruckig stop within the limits, then standing still; the command's mode
//! is `HOLD`) while any of these is true, and resumes from the measured state as soon as all are
//! false again:
//! - no robot state yet, or the latest is older than `max_state_age_ms` (or not finite);
//! - no plan yet, or the chunk's observations are older than `max_plan_age_ms`;
//! - `human` is connected (the human's stream, watched: human-in-the-loop correction across two
//!   machines) and lost: never received, past its input `deadline_ms`, or its capture stamp
//!   older than `max_human_age_ms`. A cut link to the human's machine stops the robot within
//!   that deadline, and it resumes when the stream returns;
//! - the goal is not finite, a hand joint is out of its limits, or the arm IK cannot reach the
//!   wrist goal;
//! - the goal would put a hand into the table: a capsule around the hand at the goal pose comes
//!   closer than `table.clearance_m` to the table's box (parry3d).
//!
//! Each reason is counted per held tick as a reject reason (`hold_*`, shown by `dexflow top`), and
//! every change of reason is logged.
//!
//! The step allocates nothing of its own; ruckig 0.19's Rust wrapper copies its vectors on every
//! update (a few small allocations per side and tick), and the first tick creates the trajectory
//! generators.

use dexflow_control::motion::{JointMotion, Limits};
use dexflow_kinematics::Iso;
use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig, ArmStatus};
use dexflow_kinematics::robots::{HandSide, Panda};
use dexflow_policy::requery::{
    Decision, GoalDistance, Requery, RequeryConfig, joint_distance, orientation_distance,
    position_distance,
};
use dexflow_runtime::operator::*;
use dexflow_schemas::{
    ARM_JOINTS, ActionChunk, LEAP_JOINTS, MAX_ACTION_HORIZON, Message, RobotCommand, RobotState,
    command_mode,
};
use glam::{DQuat, DVec3};
use parry3d::math::{Pose, Vector};
use parry3d::shape::{Capsule, Cuboid};
use schemars::JsonSchema;
use serde::Deserialize;

use super::Goal;
use crate::retarget::DEFAULT_MOUNT;
use crate::validate::{self, Reasons};

/// How far past a joint limit a goal may be and still count as at the limit, rad: the rounding
/// of the chunk's f32 values.
pub const F32_SLACK: f64 = 1e-5;

/// Joints of one side: the arm's then the hand's.
pub const SIDE_DOF: usize = ARM_JOINTS + LEAP_JOINTS;

/// The table, in each arm's base frame (a box), and the clearance a hand keeps from it.
#[derive(Debug, Clone, Copy, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TableConfig {
    /// Height of the table top in the arm's base frame, metres (the arms stand on it: 0).
    pub top_z: f64,
    /// Half extents of the table top in x and y, metres, centred on `center_xy`.
    pub half_extents_xy: [f64; 2],
    /// Centre of the table top in x and y, metres.
    pub center_xy: [f64; 2],
    /// Least distance between the hand's capsule and the table, metres.
    pub clearance_m: f64,
    /// The hand's capsule in the wrist frame: from the wrist along +x (the fingers), metres.
    pub hand_length_m: f64,
    /// The capsule's radius, metres.
    pub hand_radius_m: f64,
}

impl Default for TableConfig {
    fn default() -> Self {
        TableConfig {
            top_z: 0.0,
            half_extents_xy: [1.0, 1.0],
            center_xy: [0.5, 0.0],
            clearance_m: 0.01,
            hand_length_m: 0.16,
            hand_radius_m: 0.05,
        }
    }
}

/// Config of [`Controller`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// The requery rule: `h` and the goal tolerances.
    #[serde(default)]
    pub requery: RequeryConfig,
    /// A robot state older than this holds the robot, ms.
    #[serde(default = "default_max_state_age_ms")]
    pub max_state_age_ms: f64,
    /// A chunk whose observations are older than this holds the robot, ms.
    #[serde(default = "default_max_plan_age_ms")]
    pub max_plan_age_ms: f64,
    /// With `human` connected: a human sample older than this (by its capture stamp) holds the
    /// robot, ms.
    #[serde(default = "default_max_human_age_ms")]
    pub max_human_age_ms: f64,
    /// A request unanswered for this long may be sent again, ms (below `max_plan_age_ms`, so a
    /// lost answer is asked for again before the plan runs out).
    #[serde(default = "default_request_timeout_ms")]
    pub request_timeout_ms: f64,
    /// The table.
    #[serde(default)]
    pub table: TableConfig,
}

fn default_max_state_age_ms() -> f64 {
    150.0
}
fn default_max_human_age_ms() -> f64 {
    250.0
}
fn default_max_plan_age_ms() -> f64 {
    2000.0
}
fn default_request_timeout_ms() -> f64 {
    1500.0
}

/// Why the controller holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(usize)]
pub enum HoldReason {
    /// No robot state yet.
    NoState = 0,
    /// The robot state is older than its deadline.
    StaleState,
    /// No plan yet.
    NoPlan,
    /// The chunk is older than its deadline.
    StalePlan,
    /// A NaN, out-of-limit or malformed goal.
    InvalidTarget,
    /// The arm IK cannot reach the wrist goal.
    Unreachable,
    /// The goal puts a hand into the table.
    Table,
    /// The watched human stream is lost (never received, or past its deadline).
    HumanLost,
}

/// Every hold reason, in [`HoldReason`] order, with its counter's name.
pub const HOLD_REASONS: [(HoldReason, &str); 8] = [
    (HoldReason::NoState, "hold_no_state"),
    (HoldReason::StaleState, "hold_stale_state"),
    (HoldReason::NoPlan, "hold_no_plan"),
    (HoldReason::StalePlan, "hold_stale_plan"),
    (HoldReason::InvalidTarget, "hold_invalid_target"),
    (HoldReason::Unreachable, "hold_unreachable"),
    (HoldReason::Table, "hold_table"),
    (HoldReason::HumanLost, "hold_human_lost"),
];

/// The current plan: a copy of the chunk and where in it the goal is.
struct Plan {
    chunk: Box<ActionChunk>,
    /// Row of the current goal.
    index: usize,
    /// The goal's joint targets per side (arm then hand), once computed.
    targets: Option<[[f64; SIDE_DOF]; 2]>,
    /// The goal, once decoded.
    goal: Option<Goal>,
    /// Why the goal cannot be pursued, once checked.
    fault: Option<HoldReason>,
}

/// The 20 Hz controller.
pub struct Controller {
    config: ControllerConfig,
    state_in: Input<RobotState>,
    actions_in: Input<ActionChunk>,
    human_in: Input<RobotCommand>,
    command_out: Output<RobotCommand>,
    request_out: Output<RobotState>,
    reasons: Reasons,
    hold_counters: [RejectReason; 8],
    bad_chunk: RejectReason,
    state_check: validate::Stream,
    requery: Requery,
    motion: Option<[JointMotion; 2]>,
    /// Each side's limits, arm then hand (read from the robot models in `start`).
    side_limits: Option<[Limits; 2]>,
    arm_ik: Option<[ArmIk; 2]>,
    hand_limits: [Limits; 2],
    plan: Option<Plan>,
    /// The query in flight: when it was sent and the stamp of the state it carries (its answer
    /// carries that stamp back as its `capture_ns`).
    in_flight: Option<(u64, u64)>,
    holding: Option<HoldReason>,
    /// What exactly was wrong, for the log.
    detail: &'static str,
    /// The hold reason last logged (housekeeping logs changes).
    logged: Option<Option<HoldReason>>,
    ticks: u64,
    queries: u64,
    reached: u64,
    timed_out: u64,
}

impl std::fmt::Debug for Controller {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Controller")
            .field("holding", &self.holding)
            .field("queries", &self.queries)
            .finish_non_exhaustive()
    }
}

/// A trajectory further than this from the measured joints (rad, any joint) restarts from them
/// after a hold.
pub const RESYNC_RAD: f64 = 0.05;

/// A side's measured joints (arm then hand) clamped into `limits`, and their velocities (the
/// arm's measured ones within the velocity limits; the hands report none: zero).
fn measured(s: &RobotState, side: usize, limits: &Limits) -> ([f64; SIDE_DOF], [f64; SIDE_DOF]) {
    let mut q = [0.0; SIDE_DOF];
    q[..ARM_JOINTS].copy_from_slice(&s.arms[side].joints);
    q[ARM_JOINTS..].copy_from_slice(&s.hands[side]);
    let mut v = [0.0; SIDE_DOF];
    v[..ARM_JOINTS].copy_from_slice(&s.arms[side].joint_velocities);
    for j in 0..SIDE_DOF {
        q[j] = q[j].clamp(limits.lower[j], limits.upper[j]);
        v[j] = v[j].clamp(-limits.velocity[j], limits.velocity[j]);
    }
    (q, v)
}

fn iso_of(position: [f64; 3], xyzw: [f64; 4]) -> Iso {
    let [x, y, z, w] = xyzw;
    Iso::new(DQuat::from_xyzw(x, y, z, w), DVec3::from_array(position))
}

impl Controller {
    /// Ticks stepped, policy queries sent, goals reached, goals timed out.
    pub fn counts(&self) -> (u64, u64, u64, u64) {
        (self.ticks, self.queries, self.reached, self.timed_out)
    }

    /// Why the controller holds now (`None`: tracking).
    pub fn holding(&self) -> Option<HoldReason> {
        self.holding
    }

    /// Whether the hand's capsule at `wrist` keeps the clearance from the table.
    fn clear_of_table(&self, wrist: &Iso) -> bool {
        let t = &self.config.table;
        let half_thickness = 0.5f32;
        let table = Cuboid::new(Vector::new(
            t.half_extents_xy[0] as f32,
            t.half_extents_xy[1] as f32,
            half_thickness,
        ));
        let table_pose = Pose::from_translation(Vector::new(
            t.center_xy[0] as f32,
            t.center_xy[1] as f32,
            t.top_z as f32 - half_thickness,
        ));
        let a = wrist.point(DVec3::ZERO);
        let b = wrist.point(DVec3::new(t.hand_length_m, 0.0, 0.0));
        let hand = Capsule::new(a.as_vec3(), b.as_vec3(), t.hand_radius_m as f32);
        match parry3d::query::distance(&Pose::IDENTITY, &hand, &table_pose, &table) {
            Ok(d) => f64::from(d.distance) >= t.clearance_m,
            Err(_) => false,
        }
    }

    /// Decodes, checks and solves the plan's current goal (once per goal).
    fn prepare_goal(&mut self) {
        let Some(plan) = self.plan.as_ref() else {
            return;
        };
        if plan.targets.is_some() || plan.fault.is_some() {
            return;
        }
        let row = plan.chunk.actions[plan.index];
        let (Some(arm_ik), Some(motion)) = (self.arm_ik.as_mut(), self.motion.as_ref()) else {
            return;
        };
        let mut fault = None;
        let mut targets = [[0.0; SIDE_DOF]; 2];
        let mut goal = Goal::from_action(&row);
        match goal.as_mut() {
            None => {
                fault = Some(HoldReason::InvalidTarget);
                self.detail = "a goal value is not finite, or a quaternion is near zero";
            }
            Some(g) => {
                for side in 0..2 {
                    // Chunks carry f32: a goal at a limit may round past it by a few 1e-7.
                    let lim = &self.hand_limits[side];
                    for (j, v) in g.hands[side].iter_mut().enumerate() {
                        if *v < lim.lower[j] && *v > lim.lower[j] - F32_SLACK {
                            *v = lim.lower[j];
                        } else if *v > lim.upper[j] && *v < lim.upper[j] + F32_SLACK {
                            *v = lim.upper[j];
                        }
                    }
                    if self.hand_limits[side]
                        .check("hand goal", &g.hands[side], true)
                        .is_err()
                    {
                        fault = Some(HoldReason::InvalidTarget);
                        self.detail = if side == 0 {
                            "a left hand joint goal is out of its limits"
                        } else {
                            "a right hand joint goal is out of its limits"
                        };
                        break;
                    }
                    let wrist = iso_of(g.position[side], g.orientation[side]);
                    // Warm start from where the trajectory is now.
                    let mut seed = [0.0; ARM_JOINTS];
                    seed.copy_from_slice(&motion[side].state().position[..ARM_JOINTS]);
                    let sol = arm_ik[side].solve_wrist(&wrist, &seed);
                    if sol.status == ArmStatus::InvalidTarget {
                        fault = Some(HoldReason::InvalidTarget);
                        self.detail = "the arm IK refused the wrist goal";
                        break;
                    }
                    if sol.status == ArmStatus::Unreachable {
                        fault = Some(HoldReason::Unreachable);
                        break;
                    }
                    targets[side][..ARM_JOINTS].copy_from_slice(&sol.q);
                    targets[side][ARM_JOINTS..].copy_from_slice(&g.hands[side]);
                }
                if fault.is_none() {
                    for side in 0..2 {
                        let wrist = iso_of(g.position[side], g.orientation[side]);
                        if !self.clear_of_table(&wrist) {
                            fault = Some(HoldReason::Table);
                            break;
                        }
                    }
                }
            }
        }
        let plan = self.plan.as_mut().expect("checked above");
        plan.goal = goal;
        if fault.is_some() {
            plan.fault = fault;
        } else {
            plan.targets = Some(targets);
        }
    }

    /// Takes a fresh chunk if it is well formed.
    fn take_chunk(&mut self, ctx: &Ctx<'_>, c: &ActionChunk, period_ns: u64) {
        let rows = c.horizon as usize;
        let execute = c.execute as usize;
        let well_formed = (1..=MAX_ACTION_HORIZON).contains(&rows)
            && (1..=rows).contains(&execute)
            && c.header.capture_ns != 0;
        if !well_formed {
            ctx.reject(self.bad_chunk);
            return;
        }
        // Start at the step that is due now.
        let elapsed = ctx.now_ns().saturating_sub(c.header.capture_ns);
        let index = ((elapsed + period_ns / 2) / period_ns.max(1)) as usize;
        let index = index.min(execute - 1);
        match self.plan.as_mut() {
            // The same plan again, re-corrected (by `control.correction`): the goal's step, its
            // tick count and the query in flight go on; only the goal is recomputed.
            Some(plan) if plan.chunk.header.capture_ns == c.header.capture_ns => {
                *plan.chunk = *c;
                plan.targets = None;
                plan.goal = None;
                plan.fault = None;
                return;
            }
            Some(plan) => {
                *plan.chunk = *c;
                plan.index = index;
                plan.targets = None;
                plan.goal = None;
                plan.fault = None;
            }
            None => {
                self.plan = Some(Plan {
                    chunk: Box::new(*c),
                    index,
                    targets: None,
                    goal: None,
                    fault: None,
                });
            }
        }
        // The answer to the query in flight (a chunk made elsewhere, a teleoperation goal, is not).
        if self
            .in_flight
            .is_some_and(|(_, stamp)| stamp == c.header.capture_ns)
        {
            self.in_flight = None;
        }
        self.requery.new_goal();
    }

    /// The distance from the measured state to the goal, worst of both sides.
    fn distance(state: &RobotState, goal: &Goal) -> GoalDistance {
        let mut d = GoalDistance::default();
        for side in 0..2 {
            let arm = &state.arms[side];
            d = d.worst(GoalDistance {
                position_m: position_distance(arm.ee_position, goal.position[side]),
                orientation_rad: orientation_distance(arm.ee_orientation, goal.orientation[side]),
                joint_rad: joint_distance(&state.hands[side], &goal.hands[side]),
            });
        }
        d
    }
}

impl Operator for Controller {
    const KIND: &'static str = "control.dexcap";
    type Config = ControllerConfig;
    type State = ();

    fn new(config: ControllerConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        config
            .requery
            .validate()
            .map_err(|e| InitError::config("requery", e.to_string()))?;
        validate::positive_ms(&[
            ("max_state_age_ms", config.max_state_age_ms),
            ("max_plan_age_ms", config.max_plan_age_ms),
            ("max_human_age_ms", config.max_human_age_ms),
            ("request_timeout_ms", config.request_timeout_ms),
        ])?;
        let t = &config.table;
        let table_values = [
            t.top_z,
            t.half_extents_xy[0],
            t.half_extents_xy[1],
            t.center_xy[0],
            t.center_xy[1],
            t.clearance_m,
            t.hand_length_m,
            t.hand_radius_m,
        ];
        if table_values.iter().any(|v| !v.is_finite())
            || t.half_extents_xy.iter().any(|v| *v <= 0.0)
            || t.clearance_m < 0.0
            || t.hand_length_m <= 0.0
            || t.hand_radius_m <= 0.0
        {
            return Err(InitError::config(
                "table",
                "every value must be finite; half_extents_xy, hand_length_m and hand_radius_m positive, clearance_m not negative",
            ));
        }
        let hold_counters = HOLD_REASONS.map(|(_, name)| ports.reject_reason(name));
        Ok(Controller {
            requery: Requery::new(config.requery)
                .map_err(|e| InitError::config("requery", e.to_string()))?,
            state_in: ports.input("state"),
            actions_in: ports.optional_input("actions"),
            human_in: ports.optional_input("human"),
            command_out: ports.output("command"),
            request_out: ports.output("request"),
            reasons: Reasons::declare(ports),
            bad_chunk: ports.reject_reason("malformed_chunk"),
            hold_counters,
            state_check: validate::Stream::default(),
            motion: None,
            side_limits: None,
            arm_ik: None,
            hand_limits: [Limits::leap(HandSide::Left), Limits::leap(HandSide::Right)],
            plan: None,
            in_flight: None,
            holding: Some(HoldReason::NoState),
            detail: "",
            logged: None,
            ticks: 0,
            queries: 0,
            reached: 0,
            timed_out: 0,
            config,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        let config = ArmIkConfig {
            mount: DEFAULT_MOUNT,
            ..ArmIkConfig::default()
        };
        let arm = || ArmIk::new(Panda::load(), config).map_err(|e| InitError::Other(e.to_string()));
        self.arm_ik = Some([arm()?, arm()?]);
        self.side_limits = Some([Limits::side(HandSide::Left), Limits::side(HandSide::Right)]);
        Ok(())
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let Some(period_ns) = ctx.period_ns() else {
            return Err(StepError::Fault(
                "control.dexcap must be periodic (give the node a rate_hz)",
            ));
        };
        self.ticks += 1;
        let now = ctx.now_ns();
        // The state, checked, and within its deadline.
        let fresh_state = ctx
            .fresh(&self.state_in)
            .and_then(|s| self.state_check.robot_state(ctx, &self.reasons, s));
        let state = match fresh_state {
            Some(s) => Some(s),
            None => ctx
                .input(&self.state_in)
                .and_then(|s| validate::robot_state(s).ok()),
        };
        let max_state_age = (self.config.max_state_age_ms * 1e6) as u64;
        let state_ok = state.filter(|s| now.saturating_sub(s.header.capture_ns) <= max_state_age);

        // Start the trajectories at the first state (clamped into the limits: a joint resting a
        // hair past one must not keep the controller from starting).
        if self.motion.is_none()
            && let (Some(s), Some(limits)) = (state_ok, self.side_limits.as_ref())
        {
            let dt = period_ns as f64 * 1e-9;
            let start = |side: usize| {
                let (q, _) = measured(&s, side, &limits[side]);
                JointMotion::new(limits[side].clone(), dt, &q)
            };
            match (start(0), start(1)) {
                (Ok(l), Ok(r)) => self.motion = Some([l, r]),
                // Not finite (the state check should have caught it): hold until a valid one.
                _ => ctx.reject(self.reasons.invalid_field),
            }
        }

        if let Some(c) = ctx.fresh(&self.actions_in) {
            self.take_chunk(ctx, c, period_ns);
        }

        // Why hold, if at all.
        let max_plan_age = (self.config.max_plan_age_ms * 1e6) as u64;
        let mut hold = if state.is_none() || self.motion.is_none() {
            Some(HoldReason::NoState)
        } else if state_ok.is_none() {
            Some(HoldReason::StaleState)
        } else {
            match &self.plan {
                None => Some(HoldReason::NoPlan),
                Some(p) if now.saturating_sub(p.chunk.header.capture_ns) > max_plan_age => {
                    Some(HoldReason::StalePlan)
                }
                Some(_) => None,
            }
        };
        if !matches!(hold, Some(HoldReason::NoState | HoldReason::StaleState))
            && ctx.is_connected(&self.human_in)
        {
            let max_human_age = (self.config.max_human_age_ms * 1e6) as u64;
            // A stamp from the future (beyond the age limit) is as untrustworthy as an old one.
            let lost = ctx.is_stale(&self.human_in)
                || ctx.input(&self.human_in).is_none_or(|h| {
                    now.saturating_sub(h.header.capture_ns) > max_human_age
                        || h.header.capture_ns.saturating_sub(now) > max_human_age
                });
            if lost {
                hold = Some(HoldReason::HumanLost);
            }
        }
        if hold.is_none() {
            self.prepare_goal();
            hold = self.plan.as_ref().and_then(|p| p.fault);
        }

        // Resuming after a hold: the trajectory goes on from its own state when the robot is
        // where the trajectory says (the stop was followed), so the commands stay continuous in
        // velocity and acceleration; otherwise it restarts from the measured state, with the arms'
        // measured velocities.
        if hold.is_none()
            && self.holding.is_some()
            && let (Some(s), Some(motion)) = (state_ok, self.motion.as_mut())
        {
            for (side, m) in motion.iter_mut().enumerate() {
                let (q, v) = measured(&s, side, m.limits());
                let off = q
                    .iter()
                    .zip(&m.state().position)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                if off <= RESYNC_RAD {
                    continue;
                }
                if m.set_state(&q, &v, &[0.0; SIDE_DOF]).is_err() {
                    hold = Some(HoldReason::InvalidTarget);
                    self.detail = "the measured state is outside the limits";
                }
            }
        }

        // Move.
        let mut command = RobotCommand::zeroed();
        command.mode = if hold.is_some() {
            command_mode::HOLD
        } else {
            command_mode::TRACK
        };
        if let Some(motion) = self.motion.as_mut() {
            for (side, m) in motion.iter_mut().enumerate() {
                let progressed = match (hold, self.plan.as_ref().and_then(|p| p.targets)) {
                    (None, Some(t)) => m.track(&t[side]),
                    _ => m.stop(),
                };
                if progressed.is_err() {
                    // The motion refused its target (it has been checked, so this is a fault in
                    // the trajectory): stop instead.
                    let _ = m.stop();
                    command.mode = command_mode::HOLD;
                    if hold.is_none() {
                        hold = Some(HoldReason::InvalidTarget);
                        self.detail = "the trajectory refused the joint goal";
                    }
                }
                let q = &m.state().position;
                let arm = &mut command.arms[side];
                arm.use_joints = 1;
                arm.joints.copy_from_slice(&q[..ARM_JOINTS]);
                command.hands[side].copy_from_slice(&q[ARM_JOINTS..]);
                if let Some(g) = self.plan.as_ref().and_then(|p| p.goal) {
                    arm.ee_position = g.position[side];
                    arm.ee_orientation = g.orientation[side];
                }
            }
        } else if let Some(s) = state {
            // No trajectory yet: hold where the robot is.
            for side in 0..2 {
                command.arms[side].use_joints = 1;
                command.arms[side].joints = s.arms[side].joints;
                command.hands[side] = s.hands[side];
            }
        }
        if let Some(s) = state {
            command.header.origin_ns = s.header.origin();
        }
        if let Some(p) = &self.plan
            && hold.is_none()
        {
            let o = p.chunk.header.origin_ns;
            if o != 0 {
                command.header.origin_ns = command.header.origin_ns.min(o);
            }
        }
        if let Some(r) = hold {
            ctx.reject(self.hold_counters[r as usize]);
        }
        self.holding = hold;
        ctx.send(&self.command_out, &command)?;

        // The requery rule, on the latest measured state (the robot's answer to the commands so
        // far), after this tick's command.
        let timeout = (self.config.request_timeout_ms * 1e6) as u64;
        if self
            .in_flight
            .is_some_and(|(t, _)| now.saturating_sub(t) > timeout)
        {
            self.in_flight = None;
        }
        let Some(s) = state_ok else {
            return Ok(Step::Continue);
        };
        // Without a usable plan, ask for one (a goal that cannot be pursued is never reached).
        let mut want_query = matches!(
            hold,
            Some(
                HoldReason::NoPlan
                    | HoldReason::StalePlan
                    | HoldReason::InvalidTarget
                    | HoldReason::Unreachable
                    | HoldReason::Table
            )
        );
        if let Some(plan) = self.plan.as_mut()
            && let Some(goal) = plan.goal
            && hold.is_none()
        {
            match self.requery.after_tick(&Self::distance(&s, &goal)) {
                Decision::Continue => {}
                Decision::Reached { .. } => {
                    self.reached += 1;
                    want_query = true;
                    if plan.index + 1 < plan.chunk.execute as usize {
                        plan.index += 1;
                        plan.targets = None;
                        plan.goal = None;
                        plan.fault = None;
                    }
                    self.requery.new_goal();
                }
                Decision::TimedOut { tick } => {
                    if tick == self.requery.config().h {
                        self.timed_out += 1;
                    }
                    want_query = true;
                }
            }
        }
        if want_query && self.in_flight.is_none() {
            ctx.send(&self.request_out, &s)?;
            self.in_flight = Some((now, s.header.capture_ns));
            self.queries += 1;
        }
        Ok(Step::Continue)
    }

    fn housekeeping(&mut self) {
        if self.logged != Some(self.holding) {
            match self.holding {
                Some(r) => eprintln!(
                    "{}: safe hold: {}{}{}",
                    Self::KIND,
                    HOLD_REASONS[r as usize].1.trim_start_matches("hold_"),
                    if r == HoldReason::InvalidTarget {
                        ": "
                    } else {
                        ""
                    },
                    if r == HoldReason::InvalidTarget {
                        self.detail
                    } else {
                        ""
                    },
                ),
                None if self.logged.is_some() => {
                    eprintln!("{}: tracking the policy's goals", Self::KIND)
                }
                None => {}
            }
            self.logged = Some(self.holding);
        }
    }
}
