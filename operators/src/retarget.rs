//! Live retargeting: human hands and wrists onto the two LEAP hands and Franka arms.
//!
//! Every step takes the newest glove frame and wrist pose of each side and solves
//!
//! - the **fingertip IK** (`dexflow_kinematics::hand_ik`): the human thumb, index, middle and ring
//!   tips (the little finger is dropped, as in DexCap) mapped into the LEAP hand's base frame, all
//!   four solved together as a QP with joint limits, a rest-pose pull and self-collision
//!   constraints, warm-started from the last solution;
//! - the **arm IK** (`dexflow_kinematics::arm_ik`): the Panda's 7 joints for the wrist pose,
//!   expressed in the arm's base frame, with a null-space pull to the rest posture.
//!
//! It publishes a [`RobotCommand`] (hand joints and arm joints, always within the limits) and a
//! [`RetargetStatus`] (the remaining errors and flags).
//!
//! ## The human-to-robot mapping
//!
//! Human fingertips are taken in the glove's wrist frame (joint 0 of the glove frame: origin at
//! the wrist, +X along the fingers, +Y out of the back of the hand, +Z = X x Y). The LEAP hand's
//! base frame has +X along the fingers, +Y towards the thumb side of a right hand and +Z out of the
//! back of the hand; for both hands the axes map as `x_L = x_h, y_L = -z_h, z_L = y_h`. A target is
//! then `tip_offset + tip_scale * (that vector)`, per axis: the LEAP hand is larger than a human
//! hand (its fingers are 45 mm apart, a human's about 25 mm), so the default spreads the fingers
//! (y) by 1.8 and keeps their length; the offsets place the human wrist relative to the LEAP base
//! link, which sits at the index finger's root rather than at the wrist. The defaults map the
//! simulated rig's open hand onto the LEAP hand's flat pose (see the tests).
//!
//! The wrist pose (world frame) becomes the arm target through `arm_base` (the pose of the arm's
//! `panda_link0` in the world frame) and the arm IK's `mount` (the wrist frame in the flange frame).
//!
//! ## Bad input
//!
//! Samples with NaN, a non-unit quaternion or a stamp going backwards are rejected at the input and
//! counted. A side with no valid sample newer than `max_age_ms` holds its last joints (the rest
//! pose before the first sample) and is flagged `INVALID_TARGET`; until each side has had one
//! valid sample the command's mode is `HOLD`. Targets out of reach give the closest pose,
//! flagged; the joints never leave the limits.
//!
//! ## Hot swap
//!
//! [`RetargetState`] carries per side what the node keeps from step to step: the last hand and
//! arm joints (the warm starts and the held command), whether each side has had a valid sample,
//! the stamp of the last glove frame solved (for the motion bound) and that solve's worst
//! fingertip error (for the re-solve rule). A replacement, even with another config, starts its IK
//! from the last solution and holds those joints, so the command neither jumps nor goes back to
//! `HOLD`. The last samples themselves are not carried: until a side's next sample arrives the
//! replacement holds that side's last joints (a periodic node flags it `INVALID_TARGET`
//! meanwhile), and a glove frame it receives again (the last one, delivered once more to its new
//! subscription) is solved again, warm-started from the last joints and within the motion bound.

use std::time::Instant;

use dexflow_kinematics::Iso;
use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig, ArmSolution, ArmStatus, MountOffset};
use dexflow_kinematics::hand_ik::{self, HandIk, HandIkConfig, HandSolution};
use dexflow_kinematics::robots::{HandSide, LeapHand, Panda};
use dexflow_runtime::operator::*;
use dexflow_schemas::{
    FINGERTIP_JOINTS, HandJoints, Message, Pose, RetargetStatus, RobotCommand, command_mode,
    retarget_arm_flags, retarget_hand_flags,
};
use glam::{DMat3, DQuat, DVec3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::validate::{self, Reasons};

/// Glove joints of the fingertips the IK uses, in its order: index, middle, ring, thumb.
pub const TIP_JOINTS: [usize; 4] = [
    FINGERTIP_JOINTS[1],
    FINGERTIP_JOINTS[2],
    FINGERTIP_JOINTS[3],
    FINGERTIP_JOINTS[0],
];

/// A rigid placement: position (metres) and orientation (unit quaternion x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Placement {
    /// Position, metres.
    pub position: [f64; 3],
    /// Orientation x, y, z, w.
    pub orientation: [f64; 4],
}

impl Placement {
    fn iso(&self) -> Iso {
        let [x, y, z, w] = self.orientation;
        Iso::new(
            DQuat::from_xyzw(x, y, z, w).normalize(),
            DVec3::from_array(self.position),
        )
    }
}

/// The mapping of one side.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SideMapping {
    /// Per-axis scale of the human fingertip vectors (LEAP base axes).
    pub tip_scale: [f64; 3],
    /// Where the human wrist lies in the LEAP base frame, metres.
    pub tip_offset: [f64; 3],
    /// A further offset per finger (index, middle, ring, thumb), metres, LEAP base frame: the
    /// human thumb sits further forward, relative to the fingers, than the LEAP thumb can reach.
    /// [`calibrate_finger_offsets`] computes them from recorded hand motion.
    #[serde(default)]
    pub finger_offsets: [[f64; 3]; 4],
    /// The arm's base (`panda_link0`) in the human world frame.
    pub arm_base: Placement,
}

/// The rig's world frame is the chest T265's frame at the start, pitched 40 degrees down (see
/// `graphs/dexcap_capture.yaml`): up is (0, cos 40, sin 40) and forward, level, (0, sin 40,
/// -cos 40). A Panda base stands with +Z up and +X forward, so its columns are forward,
/// up x forward (to the left) and up.
fn base_orientation() -> [f64; 4] {
    let pitch = 40f64.to_radians();
    let up = DVec3::new(0.0, pitch.cos(), pitch.sin());
    let forward = DVec3::new(0.0, pitch.sin(), -pitch.cos());
    let q = DQuat::from_mat3(&DMat3::from_cols(forward, up.cross(forward), up)).normalize();
    [q.x, q.y, q.z, q.w]
}

/// The default per-finger offsets of the right hand (the left's are their mirror image, y
/// negated), from [`calibrate_finger_offsets`] on the simulated rig's script (the right hand
/// grasping gives the fingers', the left hand's thumb the thumb's); the tests recompute them.
pub const RIGHT_FINGER_OFFSETS: [[f64; 3]; 4] = [
    [-0.0029, -0.0026, -0.0316],
    [-0.0170, 0.0010, -0.0246],
    [-0.0061, 0.0013, -0.0291],
    [-0.0522, -0.0258, -0.0103],
];

impl SideMapping {
    /// The default mapping of `side`.
    pub fn default_for(side: HandSide) -> SideMapping {
        match side {
            HandSide::Right => SideMapping {
                tip_scale: [1.0, 1.8, 1.0],
                tip_offset: [-0.014, -0.046, 0.038],
                finger_offsets: RIGHT_FINGER_OFFSETS,
                arm_base: Placement {
                    position: [0.15, -0.612, -0.699],
                    orientation: base_orientation(),
                },
            },
            HandSide::Left => SideMapping {
                tip_scale: [1.0, 1.8, 1.0],
                tip_offset: [-0.014, 0.046, 0.038],
                finger_offsets: RIGHT_FINGER_OFFSETS.map(|[x, y, z]| [x, -y, z]),
                arm_base: Placement {
                    position: [-0.15, -0.727, -0.610],
                    orientation: base_orientation(),
                },
            },
        }
    }
}

fn default_left() -> SideMapping {
    SideMapping::default_for(HandSide::Left)
}
fn default_right() -> SideMapping {
    SideMapping::default_for(HandSide::Right)
}
/// The human wrist frame in the Panda flange frame: the fingers (+X) along the flange's +Z, the
/// back of the hand (+Y) along the flange's +X, the wrist 10 cm out from the flange.
pub const DEFAULT_MOUNT: MountOffset = MountOffset {
    xyz: [0.0, 0.0, 0.10],
    rpy: [
        -std::f64::consts::FRAC_PI_2,
        -std::f64::consts::FRAC_PI_2,
        0.0,
    ],
};

fn default_arm_ik() -> ArmIkConfig {
    ArmIkConfig {
        mount: DEFAULT_MOUNT,
        ..ArmIkConfig::default()
    }
}
fn default_max_age() -> f64 {
    200.0
}
fn default_recover() -> f64 {
    5.0
}
fn default_seeds() -> u32 {
    6
}
fn default_hand_speed() -> f64 {
    // The LEAP hand URDF's joint velocity limit.
    8.48
}

/// Config of [`Retarget`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RetargetConfig {
    /// Fingertip IK settings.
    #[serde(default)]
    pub hand_ik: HandIkConfig,
    /// Arm IK settings, including `mount`, the wrist frame in the flange frame (by default
    /// [`DEFAULT_MOUNT`]; a partial `arm_ik:` keeps the defaults of the fields it leaves out).
    #[serde(default = "default_arm_ik")]
    pub arm_ik: ArmIkConfig,
    /// The left side's mapping.
    #[serde(default = "default_left")]
    pub left: SideMapping,
    /// The right side's mapping.
    #[serde(default = "default_right")]
    pub right: SideMapping,
    /// A side whose newest valid sample is older than this holds, ms.
    #[serde(default = "default_max_age")]
    pub max_age_ms: f64,
    /// When a warm-started hand solve ends this much (mm) farther off than the last frame's worst
    /// fingertip, the pose is solved again afresh and the better answer kept (recovery after a
    /// jump of the human hand).
    #[serde(default = "default_recover")]
    pub recover_mm: f64,
    /// Seeds per finger of such an independent solve.
    #[serde(default = "default_seeds")]
    pub seeds: u32,
    /// Fastest a LEAP joint may move between two solves, rad/s (0: no bound). A warm-started solve
    /// moves no joint more than this times the time since the side's last sample, so the targets
    /// never jump between IK branches faster than the hand can follow.
    #[serde(default = "default_hand_speed")]
    pub max_hand_speed: f64,
}

/// Human-to-robot mapping of one side's fingertips: the LEAP base-frame targets of a glove frame.
pub fn fingertip_targets(mapping: &SideMapping, hand: &HandJoints) -> [DVec3; 4] {
    let o = hand.orientations[0].map(f64::from);
    let wrist_r = DQuat::from_xyzw(o[0], o[1], o[2], o[3]).normalize();
    let wrist_t = DVec3::from_array(hand.positions[0].map(f64::from));
    let inv = wrist_r.inverse();
    let scale = DVec3::from_array(mapping.tip_scale);
    let offset = DVec3::from_array(mapping.tip_offset);
    let mut f = 0;
    TIP_JOINTS.map(|j| {
        let p = inv * (DVec3::from_array(hand.positions[j].map(f64::from)) - wrist_t);
        let extra = DVec3::from_array(mapping.finger_offsets[f]);
        f += 1;
        offset + extra + scale * DVec3::new(p.x, -p.z, p.y)
    })
}

/// Per-finger offsets that centre a session's fingertip targets on what the LEAP hand can reach:
/// starting from `mapping`, each round retargets every frame (warm-started, as live) and moves each
/// finger's offset by half the mean of (reached tip - target) over the frames. Returns the offsets
/// of the round with the smallest mean fingertip error, and each round's mean error (mm).
pub fn calibrate_finger_offsets(
    side: HandSide,
    mapping: &SideMapping,
    frames: &[HandJoints],
    rounds: usize,
) -> ([[f64; 3]; 4], Vec<f64>) {
    let mut m = *mapping;
    let mut ik = HandIk::new(LeapHand::load(side), HandIkConfig::default());
    let mut means = Vec::new();
    let mut best = (f64::INFINITY, m.finger_offsets);
    for _ in 0..rounds {
        let mut q = ik.hand().rest;
        let mut sum = [DVec3::ZERO; 4];
        let mut total = 0.0;
        for h in frames {
            let targets = fingertip_targets(&m, h);
            let sol = ik.solve(&targets, &q);
            q = sol.q;
            let reached = ik.tips(&q);
            for f in 0..4 {
                sum[f] += reached[f] - targets[f];
                total += sol.errors_mm[f];
            }
        }
        let mean = total / (4 * frames.len().max(1)) as f64;
        means.push(mean);
        if mean < best.0 {
            best = (mean, m.finger_offsets);
        }
        let n = frames.len().max(1) as f64;
        for (offset, s) in m.finger_offsets.iter_mut().zip(sum) {
            // Half steps: the warm-started solves move with the offsets; a full step overshoots.
            let step = (s / n * 0.5).to_array();
            for (o, d) in offset.iter_mut().zip(step) {
                *o += d;
            }
        }
    }
    (best.1, means)
}

/// The rest pose of a LEAP hand (the left's is the mirrored one), without loading the model:
/// [`LEAP_REST`](dexflow_kinematics::robots::LEAP_REST), with the joints of
/// [`LEFT_REVERSED_JOINTS`](dexflow_kinematics::robots::LEFT_REVERSED_JOINTS) negated for the left
/// hand (the same pose as `LeapHand::load(side).rest`).
///
/// ```
/// use dexflow_kinematics::robots::{HandSide, LEAP_REST};
/// use dexflow_operators::retarget::leap_rest;
/// assert_eq!(leap_rest(HandSide::Right), LEAP_REST);
/// assert_eq!(leap_rest(HandSide::Left)[0], -LEAP_REST[0]);
/// assert_eq!(leap_rest(HandSide::Left)[1], LEAP_REST[1]);
/// ```
pub fn leap_rest(side: HandSide) -> [f64; 16] {
    let mut rest = dexflow_kinematics::robots::LEAP_REST;
    if side == HandSide::Left {
        for j in dexflow_kinematics::robots::LEFT_REVERSED_JOINTS {
            rest[j] = -rest[j];
        }
    }
    rest
}

/// What one side of [`Retarget`] hands its replacement (see [`RetargetState`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RetargetSideState {
    /// The hand joints last commanded (the last solution; the rest pose before the first), LEAP
    /// motor order, rad.
    pub hand_q: [f64; 16],
    /// The arm joints last commanded (the ready posture before the first solution), rad.
    pub arm_q: [f64; 7],
    /// Whether the hand has had a valid glove frame.
    pub hand_valid_once: bool,
    /// Whether the arm has had a valid wrist pose.
    pub arm_valid_once: bool,
    /// Capture stamp of the last glove frame solved, ns (0 before the first).
    pub last_hand_ns: u64,
    /// The largest fingertip error of that solve, mm (0 before the first).
    pub last_worst_mm: f64,
}

/// What [`Retarget`] hands its replacement on hot swap ([`Operator::freeze`]). A side left `None`
/// (the default: a cold start) starts afresh.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RetargetState {
    /// The left side.
    pub left: Option<RetargetSideState>,
    /// The right side.
    pub right: Option<RetargetSideState>,
}

#[derive(Debug)]
struct SideState {
    mapping: SideMapping,
    hand_in: Input<HandJoints>,
    wrist_in: Input<Pose>,
    hand_check: validate::Stream,
    wrist_check: validate::Stream,
    hand: Option<HandJoints>,
    wrist: Option<Pose>,
    hand_q: [f64; 16],
    arm_q: [f64; 7],
    hand_valid_once: bool,
    arm_valid_once: bool,
    /// The largest fingertip error of the last solve, mm (0 before the first).
    last_worst_mm: f64,
    /// Capture stamp of the last glove sample solved (0 before the first).
    last_hand_ns: u64,
    /// The answer for that sample.
    last_solution: Option<HandSolution>,
}

/// The retargeting node: both hands and both arms.
pub struct Retarget {
    config: RetargetConfig,
    sides: [SideState; 2],
    hand_ik: Option<[HandIk; 2]>,
    arm_ik: Option<[ArmIk; 2]>,
    command: Output<RobotCommand>,
    status: Output<RetargetStatus>,
    reasons: Reasons,
}

impl std::fmt::Debug for Retarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Retarget")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

fn hand_flags(f: u32) -> u32 {
    let mut out = 0;
    for (from, to) in [
        (
            hand_ik::flags::INVALID_TARGET,
            retarget_hand_flags::INVALID_TARGET,
        ),
        (hand_ik::flags::UNREACHED, retarget_hand_flags::UNREACHED),
        (
            hand_ik::flags::SOLVER_FAILED,
            retarget_hand_flags::SOLVER_FAILED,
        ),
        (hand_ik::flags::COLLISION, retarget_hand_flags::COLLISION),
    ] {
        if f & from != 0 {
            out |= to;
        }
    }
    out
}

fn arm_flags(s: &ArmSolution) -> u32 {
    match s.status {
        ArmStatus::Converged | ArmStatus::Approximate => 0,
        ArmStatus::Singular => retarget_arm_flags::SINGULAR,
        ArmStatus::Unreachable => {
            retarget_arm_flags::UNREACHABLE
                | if s.singular {
                    retarget_arm_flags::SINGULAR
                } else {
                    0
                }
        }
        ArmStatus::InvalidTarget => retarget_arm_flags::INVALID_TARGET,
    }
}

impl Retarget {
    /// Keeps every side's held joints within the limits of the models the IK was set up with
    /// (thawed joints come from another process).
    fn clamp_held_joints(&mut self) {
        let (Some(hand_ik), Some(arm_ik)) = (self.hand_ik.as_ref(), self.arm_ik.as_ref()) else {
            return;
        };
        for (i, s) in self.sides.iter_mut().enumerate() {
            let model = &hand_ik[i].hand().model;
            for ((q, lo), hi) in s.hand_q.iter_mut().zip(model.lower()).zip(model.upper()) {
                *q = q.clamp(*lo, *hi);
            }
            let (lo, hi) = (arm_ik[i].lower(), arm_ik[i].upper());
            for ((q, lo), hi) in s.arm_q.iter_mut().zip(lo).zip(hi) {
                *q = q.clamp(lo, hi);
            }
        }
    }
}

impl SideState {
    fn freeze(&self) -> RetargetSideState {
        RetargetSideState {
            hand_q: self.hand_q,
            arm_q: self.arm_q,
            hand_valid_once: self.hand_valid_once,
            arm_valid_once: self.arm_valid_once,
            last_hand_ns: self.last_hand_ns,
            last_worst_mm: self.last_worst_mm,
        }
    }

    /// Takes over a frozen side; one with a value that is not finite (it cannot come from a
    /// running node) is ignored.
    fn thaw(&mut self, f: &RetargetSideState) {
        let finite = f
            .hand_q
            .iter()
            .chain(&f.arm_q)
            .chain([&f.last_worst_mm])
            .all(|v| v.is_finite());
        if !finite || f.last_worst_mm < 0.0 {
            return;
        }
        self.hand_q = f.hand_q;
        self.arm_q = f.arm_q;
        self.hand_valid_once = f.hand_valid_once;
        self.arm_valid_once = f.arm_valid_once;
        self.last_hand_ns = f.last_hand_ns;
        self.last_worst_mm = f.last_worst_mm;
        // The old answer was the old config's: a glove frame seen again is solved again.
        self.last_solution = None;
        // Frames older than the last one solved stay refused, as in the old process.
        let _ = self.hand_check.in_order(f.last_hand_ns);
    }
}

impl Operator for Retarget {
    const KIND: &'static str = "retarget.dexcap";
    const STATE_VERSION: u32 = 1;
    type Config = RetargetConfig;
    type State = RetargetState;

    fn new(config: RetargetConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        config
            .arm_ik
            .validate()
            .map_err(|e| InitError::config("arm_ik", e.to_string()))?;
        let h = &config.hand_ik;
        if !(h.max_step > 0.0 && h.max_step.is_finite()) || h.max_iterations == 0 {
            return Err(InitError::config(
                "hand_ik",
                "max_step must be positive and max_iterations at least 1",
            ));
        }
        if h.tip_weights.iter().any(|w| !(w.is_finite() && *w >= 0.0))
            || !(h.rest_weight >= 0.0 && h.damping >= 0.0)
        {
            return Err(InitError::config(
                "hand_ik",
                "weights, rest_weight and damping must be finite and non-negative",
            ));
        }
        for (name, m) in [("left", &config.left), ("right", &config.right)] {
            let finite = m
                .tip_scale
                .iter()
                .chain(&m.tip_offset)
                .chain(m.finger_offsets.iter().flatten())
                .chain(&m.arm_base.position)
                .chain(&m.arm_base.orientation)
                .all(|v| v.is_finite());
            let norm = m
                .arm_base
                .orientation
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
                .sqrt();
            if !finite || (norm - 1.0).abs() > 1e-3 {
                return Err(InitError::config(
                    name,
                    "tip_scale, tip_offset and arm_base must be finite, and arm_base.orientation a unit quaternion",
                ));
            }
        }
        if !(config.max_hand_speed >= 0.0 && config.max_hand_speed.is_finite()) {
            return Err(InitError::config(
                "max_hand_speed",
                "must be a finite number, 0 or more",
            ));
        }
        if !(config.max_age_ms > 0.0 && config.max_age_ms.is_finite()) {
            return Err(InitError::config("max_age_ms", "must be a positive number"));
        }
        let reasons = Reasons::declare(ports);
        let side = |mapping: SideMapping,
                    hand_side: HandSide,
                    ports: &mut PortDecl,
                    hand: &str,
                    wrist: &str| SideState {
            mapping,
            hand_in: ports.optional_input(hand),
            wrist_in: ports.optional_input(wrist),
            hand_check: validate::Stream::default(),
            wrist_check: validate::Stream::default(),
            hand: None,
            wrist: None,
            hand_q: leap_rest(hand_side),
            arm_q: dexflow_kinematics::robots::PANDA_READY,
            hand_valid_once: false,
            arm_valid_once: false,
            last_worst_mm: 0.0,
            last_hand_ns: 0,
            last_solution: None,
        };
        let left = side(
            config.left,
            HandSide::Left,
            ports,
            "left_hand",
            "left_wrist",
        );
        let right = side(
            config.right,
            HandSide::Right,
            ports,
            "right_hand",
            "right_wrist",
        );
        Ok(Retarget {
            sides: [left, right],
            hand_ik: None,
            arm_ik: None,
            command: ports.output("command"),
            status: ports.output("status"),
            reasons,
            config,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        let hand = |s| HandIk::new(LeapHand::load(s), self.config.hand_ik);
        self.hand_ik = Some([hand(HandSide::Left), hand(HandSide::Right)]);
        let arm = || {
            ArmIk::new(Panda::load(), self.config.arm_ik)
                .map_err(|e| InitError::config("arm_ik", e.to_string()))
        };
        self.arm_ik = Some([arm()?, arm()?]);
        self.clamp_held_joints();
        Ok(())
    }

    fn freeze(&self) -> RetargetState {
        RetargetState {
            left: Some(self.sides[0].freeze()),
            right: Some(self.sides[1].freeze()),
        }
    }

    fn thaw(&mut self, state: RetargetState) {
        for (side, frozen) in self.sides.iter_mut().zip([state.left, state.right]) {
            if let Some(f) = frozen {
                side.thaw(&f);
            }
        }
        self.clamp_held_joints();
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let (Some(hand_ik), Some(arm_ik)) = (self.hand_ik.as_mut(), self.arm_ik.as_mut()) else {
            return Err(StepError::Fault("retarget: the IK is not set up"));
        };
        let mut fresh = false;
        for s in &mut self.sides {
            if let Some(h) = ctx.fresh(&s.hand_in)
                && let Some(h) = s.hand_check.hand(ctx, &self.reasons, h)
            {
                s.hand = Some(h);
                fresh = true;
            }
            if let Some(p) = ctx.fresh(&s.wrist_in)
                && let Some(p) = s.wrist_check.pose(ctx, &self.reasons, p)
            {
                s.wrist = Some(p);
                fresh = true;
            }
        }
        if !fresh && ctx.period_ns().is_none() {
            return Ok(Step::Continue);
        }
        let started = Instant::now();
        let now = ctx.now_ns();
        let max_age_ns = (self.config.max_age_ms * 1e6) as u64;
        let recent = |capture_ns: u64| now.saturating_sub(capture_ns) <= max_age_ns;
        let mut status = RetargetStatus::zeroed();
        let mut command = RobotCommand::zeroed();
        let mut origin = u64::MAX;
        let mut capture = 0u64;
        for (i, s) in self.sides.iter_mut().enumerate() {
            // Hand.
            let hand_sample = s.hand.filter(|h| recent(h.header.capture_ns));
            let solution: Option<HandSolution> = hand_sample.map(|h| {
                origin = origin.min(h.header.origin());
                capture = capture.max(h.header.capture_ns);
                let targets = fingertip_targets(&s.mapping, &h);
                let ik = &mut hand_ik[i];
                let worst = |s: &HandSolution| {
                    s.errors_mm
                        .iter()
                        .copied()
                        .filter(|e| e.is_finite())
                        .fold(0.0, f64::max)
                };
                // A periodic node sees the same sample again until a new one comes: keep its answer.
                if h.header.capture_ns == s.last_hand_ns
                    && let Some(last) = s.last_solution
                {
                    return last;
                }
                // The motion bound applies between consecutive samples only (not after a gap).
                let dt_s = h.header.capture_ns.saturating_sub(s.last_hand_ns) as f64 * 1e-9;
                let bound =
                    if self.config.max_hand_speed > 0.0 && s.last_hand_ns != 0 && dt_s <= 0.25 {
                        self.config.max_hand_speed * dt_s.max(1.0 / 240.0)
                    } else {
                        f64::INFINITY
                    };
                s.last_hand_ns = h.header.capture_ns;
                let mut sol = ik.solve_within(&targets, &s.hand_q, bound);
                // A warm start that ends much farther off than the last frame did is stuck behind
                // a jump of the human hand: solve the pose afresh. (Targets that are simply out of
                // reach frame after frame do not trigger this.) Under the motion bound the joints
                // head for the fresh answer at the bound, so the hand does not jump to it.
                if worst(&sol) > s.last_worst_mm + self.config.recover_mm {
                    let again = ik.solve_independent(&targets, self.config.seeds);
                    if worst(&again) < worst(&sol) {
                        sol = if bound.is_finite() {
                            let mut q = s.hand_q;
                            for (v, goal) in q.iter_mut().zip(again.q) {
                                *v += (goal - *v).clamp(-bound, bound);
                            }
                            ik.solve_within(&targets, &q, 0.0)
                        } else {
                            again
                        };
                    }
                }
                s.last_worst_mm = worst(&sol);
                s.last_solution = Some(sol);
                sol
            });
            match solution {
                Some(sol) => {
                    s.hand_q = sol.q;
                    s.hand_valid_once = true;
                    status.fingertip_error_mm[i] = sol.errors_mm.map(|e| e as f32);
                    status.hand_flags[i] = hand_flags(sol.flags);
                    status.hand_iterations[i] = sol.iterations;
                }
                None => {
                    status.fingertip_error_mm[i] = [f32::NAN; 4];
                    status.hand_flags[i] = retarget_hand_flags::INVALID_TARGET;
                }
            }
            command.hands[i] = s.hand_q;
            // Arm.
            let wrist_sample = s.wrist.filter(|p| recent(p.header.capture_ns));
            let arm = &mut arm_ik[i];
            match wrist_sample {
                Some(p) => {
                    origin = origin.min(p.header.origin());
                    capture = capture.max(p.header.capture_ns);
                    let [x, y, z, w] = p.orientation;
                    let world_wrist =
                        Iso::new(DQuat::from_xyzw(x, y, z, w), DVec3::from_array(p.position));
                    let target = s.mapping.arm_base.iso().inverse().mul(&world_wrist);
                    let mut sol = arm.solve_wrist(&target, &s.arm_q);
                    // A warm start that lost the wrist (after a target out of reach, say) tries a
                    // few other seeds before giving up.
                    if sol.status == ArmStatus::Unreachable {
                        let again = arm.solve_wrist_with_restarts(&target, &s.arm_q, 4);
                        if again.position_error < sol.position_error {
                            sol = again;
                        }
                    }
                    s.arm_q = sol.q;
                    if sol.status != ArmStatus::InvalidTarget {
                        s.arm_valid_once = true;
                    }
                    status.arm_position_error_mm[i] = (sol.position_error * 1000.0) as f32;
                    status.arm_orientation_error_deg[i] = sol.orientation_error.to_degrees() as f32;
                    status.arm_flags[i] = arm_flags(&sol);
                    status.arm_iterations[i] = sol.iterations;
                }
                None => {
                    status.arm_position_error_mm[i] = f32::NAN;
                    status.arm_orientation_error_deg[i] = f32::NAN;
                    status.arm_flags[i] = retarget_arm_flags::INVALID_TARGET;
                }
            }
            // The end effector is the LEAP wrist (flange times mount), as on the robot side.
            let wrist = arm.fk_wrist(&s.arm_q);
            let t = &mut command.arms[i];
            t.joints = s.arm_q;
            t.use_joints = 1;
            t.ee_position = wrist.t.to_array();
            t.ee_orientation = [wrist.r.x, wrist.r.y, wrist.r.z, wrist.r.w];
        }
        let ready = self
            .sides
            .iter()
            .all(|s| s.hand_valid_once && s.arm_valid_once);
        command.mode = if ready {
            command_mode::TRACK
        } else {
            command_mode::HOLD
        };
        status.solve_us = started.elapsed().as_micros().min(u32::MAX as u128) as u32;
        for h in [&mut command.header, &mut status.header] {
            h.capture_ns = if capture != 0 { capture } else { now };
            h.origin_ns = if origin != u64::MAX { origin } else { 0 };
        }
        ctx.send(&self.command, &command)?;
        ctx.send(&self.status, &status)?;
        Ok(Step::Continue)
    }
}
