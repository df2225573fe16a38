//! `robot.sim_bimanual`: a simulated bimanual robot, two Franka Panda arms each carrying a LEAP
//! hand (index 0 left, 1 right), so that every graph runs closed loop without hardware.
//!
//! Each side is one [`JointPlant`] of 23 joints (the arm's 7, then the hand's 16, in motor order)
//! within [`Limits::franka`] joined with [`Limits::leap`]: a command takes effect `latency_ms`
//! after it arrived, each joint then tracks it with a bandwidth of `bandwidth_hz`, within its
//! velocity, acceleration and position limits and without overshoot, and the measured positions
//! carry seeded Gaussian noise of `noise_rad`.
//!
//! # Time
//! The node runs periodically (`rate_hz`, e.g. 100; 20 works as well). Simulated time is the step
//! count times the period (`ctx.tick() * ctx.period_ns()`), never the wall clock, so a run is the
//! same, bit for bit, for a seed and a sequence of commands per tick. (Run on inputs instead of a
//! period, the node falls back to the step times since its first step, which is not
//! reproducible.) Each step
//!
//! 1. advances the physics (steps of `physics_dt_ms`) to the step's simulated time and measures;
//! 2. takes a fresh command, if one arrived, and checks it (below); a valid one is sent to the
//!    plants now, to take effect `latency_ms` later: so the first motion after a command shows
//!    `latency_ms / period` steps after the step that received it;
//! 3. publishes the [`RobotState`] of that time on `state`.
//!
//! # Commands
//! Input `command` ([`RobotCommand`], latest value, optional: without it the robot stands at its
//! start posture).
//!
//! - `TRACK`: per arm, `use_joints == 1` follows `joints`; `use_joints == 0` follows the wrist
//!   pose `ee_position` / `ee_orientation` (the frame convention of [`crate::robot`]) through the
//!   arm IK, warm-started from the arm's measured joints; a pose the IK does not reach keeps the
//!   arm's previous target and is counted as `unreachable` (the rest of the command is followed).
//!   The hands follow their joint targets.
//! - `HOLD`: from then on, every step (every few, when the latency spans many periods) commands
//!   each side to where it is (its true, noise-free positions): once that takes effect, the
//!   joints brake at their acceleration limits and stay where they come to rest, within the
//!   limits, until a `TRACK` command comes. A `HOLD` command's targets are not looked at (a hold
//!   is never refused for them).
//!
//! A command with a NaN or infinite target, a joint outside its limits (beyond a slack of
//! [`LIMIT_SLACK`], within which it is clamped), an unknown `mode` or `use_joints`, a quaternion
//! far from unit length, or a capture stamp older than the last command's, is rejected whole and
//! counted (`non_finite`, `outside_limits`, `invalid_field`, `quaternion_not_unit`,
//! `stamp_backwards`); the robot keeps following the last valid command. Nothing reaches the
//! plants unchecked.
//!
//! # State
//! Output `state` ([`RobotState`]): the measured joints (with noise), the joint velocities, each
//! arm's end-effector pose `fk_wrist(measured arm joints)` (the LEAP wrist: the flange times
//! [`DEFAULT_MOUNT`](crate::retarget::DEFAULT_MOUNT)) in its own base frame, orientation x, y, z,
//! w, and the hands' measured joints. `capture_ns` is the step time and `origin_ns` the same: a
//! measurement starts a chain of its own. (Carrying the tracked command's origin would close the
//! feedback loop on the stamps: the controller's next command takes the older of the state's and
//! the plan's origins, so the first command's origin would be inherited forever.)
//!
//! The URDFs are read when the node is created (the limits check the start postures) and the IK
//! and the plants are built in `start`; a step allocates nothing.
//!
//! ```
//! use dexflow_operators::robot::sim::SimBimanual;
//! let d = dexflow_runtime::host::describe::<SimBimanual>(&serde_json::json!({ "seed": 7 }))
//!     .unwrap();
//! assert_eq!(d.inputs[0].name, "command");
//! assert!(!d.inputs[0].required);
//! assert_eq!(d.outputs[0].name, "state");
//! let bad = serde_json::json!({ "left_arm": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0] });
//! let e = dexflow_runtime::host::describe::<SimBimanual>(&bad).unwrap_err();
//! assert_eq!(e.path, [dexflow_runtime::catalog::PathSegment::Key("left_arm".into())]);
//! ```

use dexflow_control::motion::Limits;
use dexflow_control::plant::{JointPlant, PlantConfig};
use dexflow_kinematics::Iso;
use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig, ArmStatus};
use dexflow_kinematics::rng::next_u64;
use dexflow_kinematics::robots::{HandSide, PANDA_READY, Panda};
use dexflow_runtime::operator::*;
use dexflow_schemas::{
    ARM_JOINTS, ArmTarget, LEAP_JOINTS, Message, RobotCommand, RobotState, command_mode,
};
use glam::{DQuat, DVec3};
use schemars::JsonSchema;
use serde::Deserialize;

use crate::retarget::{DEFAULT_MOUNT, leap_rest};
use crate::validate::{self, Fault, Reasons};

/// Joints of one side: the arm's, then the hand's.
pub const SIDE_JOINTS: usize = ARM_JOINTS + LEAP_JOINTS;

/// A commanded joint this far (rad) beyond a limit is clamped to it; farther, the command is
/// rejected as `outside_limits`.
pub const LIMIT_SLACK: f64 = 1e-9;

/// The largest `latency_ms` accepted.
pub const MAX_LATENCY_MS: f64 = 1000.0;
/// The largest `physics_dt_ms` accepted.
pub const MAX_PHYSICS_DT_MS: f64 = 50.0;

fn default_latency_ms() -> f64 {
    20.0
}
fn default_bandwidth_hz() -> f64 {
    8.0
}
fn default_noise_rad() -> f64 {
    1e-4
}
fn default_physics_dt_ms() -> f64 {
    1.0
}

/// Config of [`SimBimanual`].
#[derive(Debug, Clone, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimBimanualConfig {
    /// Seed of the measurement noise, default 0 (each side draws from its own stream derived from
    /// it).
    #[serde(default)]
    pub seed: u64,
    /// Delay from a command's arrival to its effect, ms (0 to 1000).
    #[serde(default = "default_latency_ms")]
    pub latency_ms: f64,
    /// Position tracking bandwidth of every joint, Hz (positive; below `1 / (2 pi dt)` for the
    /// physics step `dt`).
    #[serde(default = "default_bandwidth_hz")]
    pub bandwidth_hz: f64,
    /// Standard deviation of the noise on the measured joint positions, rad (0 or more).
    #[serde(default = "default_noise_rad")]
    pub noise_rad: f64,
    /// Physics step, ms (above 0, at most 50).
    #[serde(default = "default_physics_dt_ms")]
    pub physics_dt_ms: f64,
    /// Start posture of the left arm, panda_joint1..7, rad (default: Franka's "ready" posture).
    #[serde(default)]
    pub left_arm: Option<[f64; ARM_JOINTS]>,
    /// Start posture of the right arm, rad (default: Franka's "ready" posture).
    #[serde(default)]
    pub right_arm: Option<[f64; ARM_JOINTS]>,
    /// Start posture of the left hand, LEAP motor order, rad (default: the left hand's rest pose).
    #[serde(default)]
    pub left_hand: Option<[f64; LEAP_JOINTS]>,
    /// Start posture of the right hand, rad (default: the LEAP rest pose).
    #[serde(default)]
    pub right_hand: Option<[f64; LEAP_JOINTS]>,
}

impl Default for SimBimanualConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            latency_ms: default_latency_ms(),
            bandwidth_hz: default_bandwidth_hz(),
            noise_rad: default_noise_rad(),
            physics_dt_ms: default_physics_dt_ms(),
            left_arm: None,
            right_arm: None,
            left_hand: None,
            right_hand: None,
        }
    }
}

impl SimBimanualConfig {
    /// The start posture of side `i` (0 left, 1 right): arm joints then hand joints.
    pub fn start_posture(&self, i: usize) -> [f64; SIDE_JOINTS] {
        let (arm, hand, side) = if i == 0 {
            (self.left_arm, self.left_hand, HandSide::Left)
        } else {
            (self.right_arm, self.right_hand, HandSide::Right)
        };
        let mut q = [0.0; SIDE_JOINTS];
        q[..ARM_JOINTS].copy_from_slice(&arm.unwrap_or(PANDA_READY));
        q[ARM_JOINTS..].copy_from_slice(&hand.unwrap_or_else(|| leap_rest(side)));
        q
    }

    fn plant_config(&self, i: usize) -> PlantConfig {
        // One noise stream per side: the right one's seed is the next draw of the left one's.
        let mut s = self.seed;
        let seed = if i == 0 { self.seed } else { next_u64(&mut s) };
        PlantConfig {
            latency_s: self.latency_ms * 1e-3,
            bandwidth_hz: self.bandwidth_hz,
            position_noise_rad: self.noise_rad,
            dt_s: self.physics_dt_ms * 1e-3,
            seed,
        }
    }

    fn validate(&self, limits: &[Limits; 2]) -> Result<(), InitError> {
        if !(self.latency_ms.is_finite() && (0.0..=MAX_LATENCY_MS).contains(&self.latency_ms)) {
            return Err(InitError::config(
                "latency_ms",
                format!(
                    "{} is out of range; expected 0 to {MAX_LATENCY_MS} ms",
                    self.latency_ms
                ),
            ));
        }
        if !(self.physics_dt_ms.is_finite()
            && self.physics_dt_ms > 0.0
            && self.physics_dt_ms <= MAX_PHYSICS_DT_MS)
        {
            return Err(InitError::config(
                "physics_dt_ms",
                format!(
                    "{} is out of range; expected more than 0 and at most {MAX_PHYSICS_DT_MS} ms",
                    self.physics_dt_ms
                ),
            ));
        }
        // The tracking law steps `2 pi bandwidth dt` of the error per physics step: at 1 or more
        // it would overshoot.
        let max_bandwidth = 1.0 / (2.0 * std::f64::consts::PI * self.physics_dt_ms * 1e-3);
        if !(self.bandwidth_hz.is_finite()
            && self.bandwidth_hz > 0.0
            && self.bandwidth_hz < max_bandwidth)
        {
            return Err(InitError::config(
                "bandwidth_hz",
                format!(
                    "{} is out of range; expected more than 0 and less than {max_bandwidth:.1} Hz \
                     (1 / (2 pi physics_dt))",
                    self.bandwidth_hz
                ),
            ));
        }
        if !(self.noise_rad.is_finite() && self.noise_rad >= 0.0) {
            return Err(InitError::config(
                "noise_rad",
                format!("{} must be a finite number, 0 or more", self.noise_rad),
            ));
        }
        let postures: [(&str, Option<&[f64]>, usize, usize); 4] = [
            ("left_arm", self.left_arm.as_ref().map(|a| &a[..]), 0, 0),
            ("right_arm", self.right_arm.as_ref().map(|a| &a[..]), 1, 0),
            (
                "left_hand",
                self.left_hand.as_ref().map(|a| &a[..]),
                0,
                ARM_JOINTS,
            ),
            (
                "right_hand",
                self.right_hand.as_ref().map(|a| &a[..]),
                1,
                ARM_JOINTS,
            ),
        ];
        for (field, values, side, offset) in postures {
            let Some(values) = values else { continue };
            let l = &limits[side];
            for (j, &v) in values.iter().enumerate() {
                let (lo, hi) = (l.lower[offset + j], l.upper[offset + j]);
                if !(v.is_finite() && v >= lo && v <= hi) {
                    return Err(InitError::config(
                        field,
                        format!(
                            "joint {j} ({}) is {v}; expected {lo} to {hi} rad",
                            l.names[offset + j]
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The joint limits of side `i` (0 left, 1 right): the Franka's, then its LEAP hand's.
pub fn side_limits(i: usize) -> Limits {
    let side = if i == 0 {
        HandSide::Left
    } else {
        HandSide::Right
    };
    Limits::side(side)
}

#[derive(Debug)]
struct Side {
    limits: Limits,
    start: [f64; SIDE_JOINTS],
    plant: Option<JointPlant>,
    /// The target last sent to the plant.
    target: [f64; SIDE_JOINTS],
    /// The positions measured in this step.
    measured: [f64; SIDE_JOINTS],
}

/// Reject reasons beyond the shared ones.
#[derive(Debug, Clone, Copy)]
struct SimReasons {
    shared: Reasons,
    outside_limits: RejectReason,
    unreachable: RejectReason,
}

/// Why a command was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Refusal {
    Fault(Fault),
    OutsideLimits,
}

impl From<Fault> for Refusal {
    fn from(f: Fault) -> Self {
        Refusal::Fault(f)
    }
}

/// The simulated bimanual robot (operator kind `robot.sim_bimanual`); see the
/// [module documentation](self).
pub struct SimBimanual {
    config: SimBimanualConfig,
    command: Input<RobotCommand>,
    state: Output<RobotState>,
    sides: [Side; 2],
    /// One IK serves both arms (they are the same model with the same mount).
    ik: Option<ArmIk>,
    reasons: SimReasons,
    command_order: validate::Stream,
    holding: bool,
    /// First step time, for a node run without a period.
    first_ns: Option<u64>,
    /// Commands the plants dropped (too many in flight), as last reported.
    reported_drops: u64,
}

impl std::fmt::Debug for SimBimanual {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimBimanual")
            .field("config", &self.config)
            .field("holding", &self.holding)
            .finish_non_exhaustive()
    }
}

impl SimBimanual {
    /// The config in use.
    pub fn config(&self) -> &SimBimanualConfig {
        &self.config
    }

    /// The true (noise-free) joint positions and velocities of side `i` (after `start`).
    pub fn true_state(&self, i: usize) -> Option<(&[f64], &[f64])> {
        self.sides.get(i)?.plant.as_ref().map(|p| p.state())
    }

    /// The target last sent to side `i`'s plant: arm joints, then hand joints.
    pub fn target(&self, i: usize) -> Option<&[f64; SIDE_JOINTS]> {
        self.sides.get(i).map(|s| &s.target)
    }

    /// The limits of side `i`.
    pub fn limits(&self, i: usize) -> Option<&Limits> {
        self.sides.get(i).map(|s| &s.limits)
    }

    /// Whether the robot is holding (a `HOLD` command was the last valid one).
    pub fn holding(&self) -> bool {
        self.holding
    }

    /// Checks `values` against the limits from joint `offset` on, clamping within the slack into
    /// `out`.
    fn check_joints(
        limits: &Limits,
        offset: usize,
        values: &[f64],
        out: &mut [f64],
    ) -> Result<(), Refusal> {
        for (j, (&v, o)) in values.iter().zip(out.iter_mut()).enumerate() {
            if !v.is_finite() {
                return Err(Fault::NonFinite.into());
            }
            let (lo, hi) = (limits.lower[offset + j], limits.upper[offset + j]);
            if v < lo - LIMIT_SLACK || v > hi + LIMIT_SLACK {
                return Err(Refusal::OutsideLimits);
            }
            *o = v.clamp(lo, hi);
        }
        Ok(())
    }

    /// Checks a `TRACK` command whole, filling the joint targets it gives (arm joints of
    /// `use_joints` arms, hands) into `targets` and the wrist poses of the others into `poses`.
    fn check_track(
        &self,
        c: &RobotCommand,
        targets: &mut [[f64; SIDE_JOINTS]; 2],
        poses: &mut [Option<Iso>; 2],
    ) -> Result<(), Refusal> {
        for (i, side) in self.sides.iter().enumerate() {
            let arm: &ArmTarget = &c.arms[i];
            match arm.use_joints {
                1 => {
                    Self::check_joints(&side.limits, 0, &arm.joints, &mut targets[i][..ARM_JOINTS])?
                }
                0 => {
                    if arm.ee_position.iter().any(|v| !v.is_finite()) {
                        return Err(Fault::NonFinite.into());
                    }
                    let [x, y, z, w] = validate::unit_quaternion(arm.ee_orientation)?;
                    poses[i] = Some(Iso::new(
                        DQuat::from_xyzw(x, y, z, w),
                        DVec3::from_array(arm.ee_position),
                    ));
                }
                _ => return Err(Fault::InvalidField.into()),
            }
            Self::check_joints(
                &side.limits,
                ARM_JOINTS,
                &c.hands[i],
                &mut targets[i][ARM_JOINTS..],
            )?;
        }
        Ok(())
    }

    fn refuse(&self, ctx: &Ctx<'_>, r: Refusal) {
        let reason = match r {
            Refusal::OutsideLimits => self.reasons.outside_limits,
            Refusal::Fault(Fault::NonFinite) => self.reasons.shared.non_finite,
            Refusal::Fault(Fault::QuaternionNotUnit) => self.reasons.shared.quaternion_not_unit,
            Refusal::Fault(Fault::StampBackwards) => self.reasons.shared.stamp_backwards,
            Refusal::Fault(Fault::WrongFrameSize) => self.reasons.shared.wrong_frame_size,
            Refusal::Fault(Fault::InvalidField) => self.reasons.shared.invalid_field,
        };
        ctx.reject(reason);
    }

    /// Handles a fresh command: checks it and sends what is valid to the plants.
    fn take_command(&mut self, ctx: &Ctx<'_>, c: &RobotCommand) {
        if c.mode != command_mode::TRACK && c.mode != command_mode::HOLD {
            self.refuse(ctx, Fault::InvalidField.into());
            return;
        }
        // The stamp order counts accepted commands only.
        let mut order = self.command_order;
        if let Err(f) = order.in_order(c.header.capture_ns) {
            self.refuse(ctx, f.into());
            return;
        }
        if c.mode == command_mode::HOLD {
            // The plants are commanded to where they are in every step while holding.
            self.command_order = order;
            self.holding = true;
            return;
        }
        // TRACK: nothing is applied unless the whole command is valid.
        let mut targets = [self.sides[0].target, self.sides[1].target];
        let mut poses = [None; 2];
        if let Err(r) = self.check_track(c, &mut targets, &mut poses) {
            self.refuse(ctx, r);
            return;
        }
        self.command_order = order;
        let Some(ik) = self.ik.as_mut() else { return };
        for (i, side) in self.sides.iter_mut().enumerate() {
            if let Some(wrist) = &poses[i] {
                let mut seed = [0.0; ARM_JOINTS];
                seed.copy_from_slice(&side.measured[..ARM_JOINTS]);
                let sol = ik.solve_wrist(wrist, &seed);
                match sol.status {
                    ArmStatus::Converged | ArmStatus::Approximate | ArmStatus::Singular => {
                        targets[i][..ARM_JOINTS].copy_from_slice(&sol.q);
                    }
                    ArmStatus::Unreachable => {
                        ctx.reject(self.reasons.unreachable);
                        targets[i][..ARM_JOINTS].copy_from_slice(&side.target[..ARM_JOINTS]);
                    }
                    ArmStatus::InvalidTarget => {
                        ctx.reject(self.reasons.shared.invalid_field);
                        targets[i][..ARM_JOINTS].copy_from_slice(&side.target[..ARM_JOINTS]);
                    }
                }
            }
            side.target = targets[i];
            if let Some(plant) = side.plant.as_mut()
                && plant.command(&side.target).is_err()
            {
                // Not expected: every value was checked against the same limits.
                ctx.reject(self.reasons.outside_limits);
            }
        }
        self.holding = false;
    }
}

impl Operator for SimBimanual {
    const KIND: &'static str = "robot.sim_bimanual";
    type Config = SimBimanualConfig;
    type State = ();

    fn new(config: SimBimanualConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        // The limits come from the URDFs: the start postures are checked against them here.
        let limits = [side_limits(0), side_limits(1)];
        config.validate(&limits)?;
        let [l0, l1] = limits;
        let side = |i: usize, limits: Limits| {
            let start = config.start_posture(i);
            Side {
                limits,
                start,
                plant: None,
                target: start,
                measured: start,
            }
        };
        let sides = [side(0, l0), side(1, l1)];
        let shared = Reasons::declare(ports);
        let reasons = SimReasons {
            shared,
            outside_limits: ports.reject_reason("outside_limits"),
            unreachable: ports.reject_reason("unreachable"),
        };
        Ok(Self {
            command: ports.optional_input("command"),
            state: ports.output("state"),
            sides,
            ik: None,
            reasons,
            command_order: validate::Stream::default(),
            holding: false,
            first_ns: None,
            reported_drops: 0,
            config,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        let ik_config = ArmIkConfig {
            mount: DEFAULT_MOUNT,
            ..ArmIkConfig::default()
        };
        let ik = ArmIk::new(Panda::load(), ik_config)
            .map_err(|e| InitError::Other(format!("{}: arm IK: {e}", Self::KIND)))?;
        self.ik = Some(ik);
        for (i, side) in self.sides.iter_mut().enumerate() {
            let plant = JointPlant::new(
                side.limits.clone(),
                self.config.plant_config(i),
                &side.start,
            )
            .map_err(|e| InitError::Other(format!("{}: {e}", Self::KIND)))?;
            side.plant = Some(plant);
            side.target = side.start;
            side.measured = side.start;
        }
        self.holding = false;
        self.first_ns = None;
        Ok(())
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let now = ctx.now_ns();
        let sim_ns = match ctx.period_ns() {
            Some(p) => ctx.tick().saturating_mul(p),
            None => now.saturating_sub(*self.first_ns.get_or_insert(now)),
        };
        let sim_s = sim_ns as f64 * 1e-9;
        for side in &mut self.sides {
            let Some(plant) = side.plant.as_mut() else {
                return Err(StepError::Fault("robot.sim_bimanual stepped before start"));
            };
            plant.advance(sim_s);
            plant.measure(&mut side.measured);
        }
        if let Some(c) = ctx.fresh(&self.command) {
            self.take_command(ctx, c);
        }
        // At most half the plants' queue of commands in flight within the latency.
        let latency_ns = (self.config.latency_ms * 1e6) as u64;
        let hold_every = ctx.period_ns().map_or(1, |p| {
            (2 * latency_ns)
                .div_ceil(
                    p.max(1)
                        .saturating_mul(dexflow_control::plant::PENDING as u64),
                )
                .max(1)
        });
        if self.holding && ctx.tick().is_multiple_of(hold_every) {
            // Each step's command is where the joints are now: once it takes effect they brake
            // (at the acceleration limits, the target being behind them) and stay where they come
            // to rest, without going back to where the hold began.
            for side in &mut self.sides {
                if let Some(plant) = side.plant.as_mut() {
                    side.target.copy_from_slice(plant.state().0);
                    // The true positions are within the limits (the plant keeps them there).
                    let _ = plant.command(&side.target);
                }
            }
        }
        let Some(ik) = self.ik.as_ref() else {
            return Err(StepError::Fault("robot.sim_bimanual stepped before start"));
        };
        let mut state = RobotState::zeroed();
        state.header.capture_ns = now;
        state.header.origin_ns = now;
        for (i, side) in self.sides.iter().enumerate() {
            let Some(plant) = side.plant.as_ref() else {
                continue;
            };
            let (_, v) = plant.state();
            let arm = &mut state.arms[i];
            arm.joints.copy_from_slice(&side.measured[..ARM_JOINTS]);
            arm.joint_velocities.copy_from_slice(&v[..ARM_JOINTS]);
            let wrist = ik.fk_wrist(&arm.joints);
            arm.ee_position = wrist.t.to_array();
            let r = wrist.r.normalize();
            arm.ee_orientation = [r.x, r.y, r.z, r.w];
            state.hands[i].copy_from_slice(&side.measured[ARM_JOINTS..]);
        }
        ctx.send(&self.state, &state)?;
        Ok(Step::Continue)
    }

    fn housekeeping(&mut self) {
        let drops: u64 = self
            .sides
            .iter()
            .filter_map(|s| s.plant.as_ref())
            .map(|p| p.dropped())
            .sum();
        if drops != self.reported_drops {
            eprintln!(
                "{}: {drops} command(s) dropped so far: more than {} were in flight within \
                 latency_ms {}",
                Self::KIND,
                dexflow_control::plant::PENDING,
                self.config.latency_ms
            );
            self.reported_drops = drops;
        }
    }
}
