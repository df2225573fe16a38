//! Arm IK for the Franka Panda: the 7 joint values that put the flange (or the hand mounted on it)
//! at a target pose.
//!
//! The solver is damped least squares in Levenberg-Marquardt form on the 6-D pose error (position,
//! and the rotation vector of `target * current⁻¹` weighted by
//! [`orientation_weight`](ArmIkConfig::orientation_weight) metres per radian), with
//!
//! - joint limits respected strictly and without ruining the task: a joint whose step would cross a
//!   limit is stopped at the limit and dropped from the Jacobian, and the step is re-solved with the
//!   others (a light form of "saturation in the null space"); every iterate is also clamped;
//! - a trust region: a task step is kept only if it lowers the weighted error, otherwise the damping
//!   grows and the step shrinks (and how well the linear model predicted a kept step sets the next
//!   one's size), so the error never increases and an out-of-reach target ends at the closest pose
//!   the solver found;
//! - a per-joint step limit ([`max_step`](ArmIkConfig::max_step)) and a damping floor
//!   ([`damping`](ArmIkConfig::damping)) that keep steps bounded near singularities;
//! - task first, posture second: once the task has converged, up to
//!   [`null_space_iterations`](ArmIkConfig::null_space_iterations) posture steps move the arm in
//!   the null space of the task (the redundant seventh degree of freedom) a fraction
//!   [`null_space_gain`](ArmIkConfig::null_space_gain) of the way toward the rest pose, each
//!   followed by task steps that restore the tolerance. On a stream the posture so relaxes toward
//!   rest over successive solves without jumps; an answer is never worse than the last posture
//!   that met the tolerances.
//!
//! Every answer is finite and inside the joint limits, whatever the input: a NaN or infinite target
//! gives the seed back (clamped into the limits) flagged [`ArmStatus::InvalidTarget`]; a non-finite
//! seed is replaced by the rest pose; an out-of-reach target gives the best effort flagged
//! [`ArmStatus::Unreachable`]; a pose where the arm is near-singular is flagged
//! [`ArmStatus::Singular`] (and [`ArmSolution::singular`]).
//!
//! The solve allocates nothing: fixed-size nalgebra matrices and arrays only, plus the link pose
//! buffer made by [`ArmIk::new`].
//!
//! ```
//! use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig, ArmStatus};
//! use dexflow_kinematics::robots::Panda;
//!
//! let mut ik = ArmIk::new(Panda::load(), ArmIkConfig::default()).unwrap();
//! // A target: the flange pose at some joint values.
//! let target = ik.fk(&[0.3, -0.2, 0.1, -2.0, 0.2, 1.8, 0.5]);
//! // Solve from the rest posture (on a stream: from the last solution).
//! let rest = ik.rest();
//! let sol = ik.solve_with_restarts(&target, &rest, 8);
//! assert!(sol.reachable);
//! assert!(sol.position_error < 1e-4 && sol.orientation_error < 1e-3);
//! assert!(ik.within_limits(&sol.q));
//! // Out of reach: the best effort, flagged.
//! let far = dexflow_kinematics::Iso::from_translation(glam::DVec3::new(2.0, 0.0, 0.5));
//! let sol = ik.solve(&far, &rest);
//! assert_eq!(sol.status, ArmStatus::Unreachable);
//! assert!(ik.within_limits(&sol.q));
//! ```

use glam::{DQuat, DVec3};
use nalgebra::{Cholesky, SMatrix, SVector};
use serde::{Deserialize, Serialize};

use crate::model::{Iso, LinkId, Model};
use crate::robots::Panda;
use crate::urdf::rpy_to_quat;

/// Joints of the arm.
pub const ARM_DOF: usize = 7;

/// Target translations beyond this (metres, any axis) cannot be a pose in an arm's base frame; they
/// are rejected as invalid, which keeps the solver's arithmetic far from overflow.
pub const MAX_TARGET_COORDINATE: f64 = 1.0e6;

type Jacobian = SMatrix<f64, 6, ARM_DOF>;
type Vec6 = SVector<f64, 6>;
type Vec7 = SVector<f64, ARM_DOF>;
type Mat6 = SMatrix<f64, 6, 6>;

/// The pose of the hand's wrist frame in the flange frame (`panda_link8`), as a URDF `<origin>`:
/// `xyz` in metres, `rpy` roll, pitch, yaw in radians (fixed axes x, then y, then z).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MountOffset {
    /// Translation, metres, in the flange frame.
    pub xyz: [f64; 3],
    /// Roll, pitch, yaw, radians.
    pub rpy: [f64; 3],
}

impl MountOffset {
    /// The offset as a transform (wrist frame in the flange frame).
    pub fn iso(&self) -> Iso {
        Iso::new(rpy_to_quat(self.rpy), DVec3::from_array(self.xyz))
    }
}

/// Settings of the arm IK. Every field has a default, and unknown fields are rejected.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ArmIkConfig {
    /// Position error (metres) below which the task is converged.
    pub position_tolerance: f64,
    /// Orientation error (radians) below which the task is converged.
    pub orientation_tolerance: f64,
    /// Position error (metres) above which, after solving, the target counts as out of reach.
    pub reach_position_tolerance: f64,
    /// Orientation error (radians) above which, after solving, the target counts as out of reach.
    pub reach_orientation_tolerance: f64,
    /// Iterations (trial steps, each one forward kinematics) per solve.
    pub max_iterations: u32,
    /// Damping floor of the least squares, metres: singular values well above it are not damped,
    /// those below it are. The solver adds adaptive (Levenberg-Marquardt) damping on top when a
    /// step fails to lower the error.
    pub damping: f64,
    /// Metres per radian: how much one radian of orientation error weighs against one metre of
    /// position error (it decides the trade-off for out-of-reach targets).
    pub orientation_weight: f64,
    /// Fraction of the way toward the rest posture moved by one posture step, in the null space of
    /// the task (0 disables the pull; at most 1).
    pub null_space_gain: f64,
    /// Radians: posture steps stop when the null-space step of every joint is below this.
    pub null_space_tolerance: f64,
    /// Posture steps per solve, taken once the task has converged. Few keep the posture from moving
    /// far within one solve, so a stream of solves stays smooth: the posture relaxes over
    /// successive solves. For independent poses, more (say 20) settle it fully.
    pub null_space_iterations: u32,
    /// Largest step of any joint per iteration, radians.
    pub max_step: f64,
    /// Smallest singular value of the task Jacobian (linear rows in metres, angular rows weighted by
    /// `orientation_weight`) below which the answer is flagged singular.
    pub singular_threshold: f64,
    /// Where the hand's wrist frame sits on the flange (used by the `*_wrist` methods).
    pub mount: MountOffset,
}

impl Default for ArmIkConfig {
    fn default() -> Self {
        ArmIkConfig {
            position_tolerance: 1e-4,
            orientation_tolerance: 1e-3,
            reach_position_tolerance: 5e-3,
            reach_orientation_tolerance: 0.05,
            max_iterations: 50,
            damping: 1e-3,
            orientation_weight: 0.2,
            null_space_gain: 0.1,
            null_space_tolerance: 1e-3,
            null_space_iterations: 1,
            max_step: 0.4,
            singular_threshold: 5e-3,
            mount: MountOffset::default(),
        }
    }
}

impl ArmIkConfig {
    /// Checks the values: tolerances, damping, weights and the step positive and finite, the gain
    /// in [0, 1], the reach tolerances no tighter than the convergence ones, a finite mount.
    pub fn validate(&self) -> Result<(), ArmIkError> {
        let positive: [(&'static str, f64); 8] = [
            ("position_tolerance", self.position_tolerance),
            ("orientation_tolerance", self.orientation_tolerance),
            ("reach_position_tolerance", self.reach_position_tolerance),
            (
                "reach_orientation_tolerance",
                self.reach_orientation_tolerance,
            ),
            ("damping", self.damping),
            ("orientation_weight", self.orientation_weight),
            ("null_space_tolerance", self.null_space_tolerance),
            ("max_step", self.max_step),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ArmIkError::BadConfig {
                    field,
                    value,
                    expected: "a finite number > 0",
                });
            }
        }
        if !(self.singular_threshold.is_finite() && self.singular_threshold >= 0.0) {
            return Err(ArmIkError::BadConfig {
                field: "singular_threshold",
                value: self.singular_threshold,
                expected: "a finite number >= 0",
            });
        }
        if !(0.0..=1.0).contains(&self.null_space_gain) {
            return Err(ArmIkError::BadConfig {
                field: "null_space_gain",
                value: self.null_space_gain,
                expected: "a number in [0, 1]",
            });
        }
        if self.reach_position_tolerance < self.position_tolerance {
            return Err(ArmIkError::BadConfig {
                field: "reach_position_tolerance",
                value: self.reach_position_tolerance,
                expected: "a value >= position_tolerance",
            });
        }
        if self.reach_orientation_tolerance < self.orientation_tolerance {
            return Err(ArmIkError::BadConfig {
                field: "reach_orientation_tolerance",
                value: self.reach_orientation_tolerance,
                expected: "a value >= orientation_tolerance",
            });
        }
        for value in self.mount.xyz.iter().chain(&self.mount.rpy) {
            if !value.is_finite() {
                return Err(ArmIkError::BadConfig {
                    field: "mount",
                    value: *value,
                    expected: "finite numbers",
                });
            }
        }
        Ok(())
    }
}

/// What is wrong with an arm IK set-up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmIkError {
    /// A config value out of range.
    #[error("arm IK config: `{field}` = {value} is not accepted; expected {expected}")]
    BadConfig {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What would be accepted.
        expected: &'static str,
    },
    /// The model does not have 7 joints.
    #[error("arm IK: robot `{robot}` has {dof} joints; the arm IK needs {ARM_DOF}")]
    WrongDof {
        /// Robot name.
        robot: String,
        /// Its joint count.
        dof: usize,
    },
    /// A joint of the model has an infinite or inverted limit.
    #[error(
        "arm IK: robot `{robot}` joint `{joint}` has limits [{lower}, {upper}]; finite limits are needed"
    )]
    BadLimits {
        /// Robot name.
        robot: String,
        /// Joint name.
        joint: String,
        /// Lower limit.
        lower: f64,
        /// Upper limit.
        upper: f64,
    },
    /// The flange is not a link of the model.
    #[error("arm IK: the flange link {flange} is not a link of robot `{robot}`")]
    BadFlange {
        /// Robot name.
        robot: String,
        /// The flange link id.
        flange: LinkId,
    },
    /// A rest posture with a non-finite value.
    #[error("arm IK: the rest posture has a non-finite value at joint {joint}")]
    BadRest {
        /// Joint index.
        joint: usize,
    },
}

/// The outcome of a solve, from best to worst.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ArmStatus {
    /// Within the position and orientation tolerances, away from singularities.
    Converged,
    /// Within the reach tolerances but not the (tighter) convergence ones: the iterations ran out.
    /// Usable.
    Approximate,
    /// Within the reach tolerances, but the arm is near a singularity there (see
    /// [`ArmSolution::min_singular_value`]): a bounded answer, to be used with care.
    Singular,
    /// Out of reach (or not reached): `q` is the closest pose the solver found.
    Unreachable,
    /// The target had a NaN or infinite value, a zero quaternion, or a coordinate beyond
    /// [`MAX_TARGET_COORDINATE`]: `q` is the seed clamped into the limits (the rest pose if the seed
    /// was not finite).
    InvalidTarget,
}

impl ArmStatus {
    /// Whether the target was reached (within the reach tolerances).
    pub fn is_reachable(self) -> bool {
        matches!(
            self,
            ArmStatus::Converged | ArmStatus::Approximate | ArmStatus::Singular
        )
    }
}

/// The answer of a solve. `q` is always finite and within the joint limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmSolution {
    /// Joint values, panda_joint1..7, radians.
    pub q: [f64; ARM_DOF],
    /// Distance between the reached and the target flange position, metres (infinite for an
    /// invalid target).
    pub position_error: f64,
    /// Angle between the reached and the target flange orientation, radians (infinite for an
    /// invalid target).
    pub orientation_error: f64,
    /// Whether the target was reached within the reach tolerances.
    pub reachable: bool,
    /// Whether the arm is near-singular at `q` (`min_singular_value` below the threshold).
    pub singular: bool,
    /// Smallest singular value of the task Jacobian at `q` (angular rows weighted by
    /// `orientation_weight`); 0 for an invalid target.
    pub min_singular_value: f64,
    /// The summary.
    pub status: ArmStatus,
    /// Trial steps taken (forward kinematics evaluated), over all attempts.
    pub iterations: u32,
    /// Starting points tried: 1, plus the restarts used by
    /// [`solve_with_restarts`](ArmIk::solve_with_restarts); 0 for an invalid target.
    pub attempts: u32,
}

/// The task error at one posture.
#[derive(Debug, Clone, Copy)]
struct TaskError {
    /// Weighted 6-D error: position (m), then the rotation vector times the orientation weight.
    e: Vec6,
    position: f64,
    orientation: f64,
    /// Squared norm of `e`.
    merit: f64,
}

impl TaskError {
    fn within(&self, position: f64, orientation: f64) -> bool {
        self.position <= position && self.orientation <= orientation
    }
}

/// One step: the joint motion, and the size of its null-space part.
#[derive(Debug, Clone, Copy)]
struct Step {
    dq: Vec7,
    null_max: f64,
}

/// The Panda arm IK. See the [module documentation](self).
#[derive(Debug, Clone)]
pub struct ArmIk {
    model: Model,
    flange: LinkId,
    config: ArmIkConfig,
    rest: [f64; ARM_DOF],
    lower: [f64; ARM_DOF],
    upper: [f64; ARM_DOF],
    mount: Iso,
    mount_inverse: Iso,
    /// Link poses of the last forward kinematics.
    poses: Vec<Iso>,
}

/// Regularisation (m^2) of the null-space projector: directions of the task Jacobian with singular
/// values below its square root (1e-5 m/rad) count as null.
const NULL_SPACE_REGULARISATION: f64 = 1e-10;

/// An accepted step that brings the (weighted) error down by less than this, in metres, while the
/// task is not converged, ends the solve: a local minimum, or the closest approach to an
/// out-of-reach target.
const STALL_PROGRESS: f64 = 1e-6;

/// The Levenberg-Marquardt damping (m^2) added after the first rejected (or poorly predicted)
/// step; it grows eightfold on each further rejection, twofold on a poorly predicted step, and
/// shrinks threefold on a well predicted one.
const LM_DAMPING_START: f64 = 1e-4;

/// A posture step that takes the flange beyond the reach tolerances is retried with a quarter of
/// the pull; below this share the posture is left as it is.
const NULL_SHARE_MIN: f64 = 1.0 / 64.0;

/// Link poses for [`ArmIk::fk`] without a heap buffer, for models up to this many links.
const STACK_LINKS: usize = 32;

impl ArmIk {
    /// An IK for `panda` (its rest posture becomes the null-space target).
    pub fn new(panda: Panda, config: ArmIkConfig) -> Result<ArmIk, ArmIkError> {
        config.validate()?;
        let model = panda.model;
        if model.dof() != ARM_DOF {
            return Err(ArmIkError::WrongDof {
                robot: model.name().to_string(),
                dof: model.dof(),
            });
        }
        if panda.flange >= model.link_count() {
            return Err(ArmIkError::BadFlange {
                robot: model.name().to_string(),
                flange: panda.flange,
            });
        }
        let mut lower = [0.0; ARM_DOF];
        let mut upper = [0.0; ARM_DOF];
        for j in 0..ARM_DOF {
            let (lo, hi) = (model.lower()[j], model.upper()[j]);
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(ArmIkError::BadLimits {
                    robot: model.name().to_string(),
                    joint: model.joint_names()[j].clone(),
                    lower: lo,
                    upper: hi,
                });
            }
            lower[j] = lo;
            upper[j] = hi;
        }
        let mount = config.mount.iso();
        let poses = vec![Iso::IDENTITY; model.link_count()];
        let mut ik = ArmIk {
            model,
            flange: panda.flange,
            config,
            rest: [0.0; ARM_DOF],
            lower,
            upper,
            mount,
            mount_inverse: mount.inverse(),
            poses,
        };
        ik.set_rest(panda.rest)?;
        Ok(ik)
    }

    /// The settings.
    pub fn config(&self) -> &ArmIkConfig {
        &self.config
    }

    /// The kinematic model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The rest posture the null-space term pulls toward.
    pub fn rest(&self) -> [f64; ARM_DOF] {
        self.rest
    }

    /// Sets the rest posture (clamped into the limits). A non-finite value is refused.
    pub fn set_rest(&mut self, rest: [f64; ARM_DOF]) -> Result<(), ArmIkError> {
        if let Some(joint) = rest.iter().position(|v| !v.is_finite()) {
            return Err(ArmIkError::BadRest { joint });
        }
        self.rest = self.clamped(rest);
        Ok(())
    }

    /// The wrist frame in the flange frame (from [`ArmIkConfig::mount`]).
    pub fn mount(&self) -> Iso {
        self.mount
    }

    /// Lower joint limits.
    pub fn lower(&self) -> [f64; ARM_DOF] {
        self.lower
    }

    /// Upper joint limits.
    pub fn upper(&self) -> [f64; ARM_DOF] {
        self.upper
    }

    /// Whether `q` is finite and inside the joint limits (no slack).
    pub fn within_limits(&self, q: &[f64; ARM_DOF]) -> bool {
        self.model.within_limits(q, 0.0)
    }

    /// The flange pose (`panda_link8` in `panda_link0`) at `q`.
    pub fn fk(&self, q: &[f64; ARM_DOF]) -> Iso {
        let n = self.model.link_count();
        if n <= STACK_LINKS {
            let mut poses = [Iso::IDENTITY; STACK_LINKS];
            self.model.fk(q, &mut poses[..n]);
            poses[self.flange]
        } else {
            self.model.fk_vec(q)[self.flange]
        }
    }

    /// The wrist pose (the flange pose times the mount offset) at `q`.
    pub fn fk_wrist(&self, q: &[f64; ARM_DOF]) -> Iso {
        self.fk(q).mul(&self.mount)
    }

    /// The flange target that puts the wrist at `wrist`.
    pub fn flange_target(&self, wrist: &Iso) -> Iso {
        wrist.mul(&self.mount_inverse)
    }

    /// Solves for the flange pose `target` (in the arm's base frame, `panda_link0`), starting from
    /// `seed` (on a stream: the last solution). Allocation-free; at most
    /// [`max_iterations`](ArmIkConfig::max_iterations) forward kinematics.
    pub fn solve(&mut self, target: &Iso, seed: &[f64; ARM_DOF]) -> ArmSolution {
        let start = self.start(seed);
        match valid_target(target) {
            Some(target) => self.solve_from(&target, start),
            None => self.invalid(start),
        }
    }

    /// Like [`solve`](Self::solve) for the wrist pose `wrist` (through the mount offset).
    pub fn solve_wrist(&mut self, wrist: &Iso, seed: &[f64; ARM_DOF]) -> ArmSolution {
        let target = self.flange_target(wrist);
        self.solve(&target, seed)
    }

    /// For independent poses: solves from `seed`, and if that does not converge, from up to
    /// `restarts` more starting points (the rest posture, then a fixed pseudo-random set within the
    /// limits, the same on every call), stopping at the first that converges; otherwise returns the
    /// best found. `iterations` and `attempts` count every attempt.
    pub fn solve_with_restarts(
        &mut self,
        target: &Iso,
        seed: &[f64; ARM_DOF],
        restarts: u32,
    ) -> ArmSolution {
        let start = self.start(seed);
        let Some(target) = valid_target(target) else {
            return self.invalid(start);
        };
        let mut best = self.solve_from(&target, start);
        let mut iterations = best.iterations;
        let mut attempts = 1;
        // The rest posture first (unless that was the seed), then the pseudo-random set.
        let skip_rest = u32::from(start == self.rest);
        for k in skip_rest..restarts.saturating_add(skip_rest) {
            if self.task_converged(&best) {
                break;
            }
            let from = if k == 0 {
                self.rest
            } else {
                self.restart_seed(k)
            };
            let sol = self.solve_from(&target, from);
            iterations = iterations.saturating_add(sol.iterations);
            attempts += 1;
            if self.better(&sol, &best) {
                best = sol;
            }
        }
        best.iterations = iterations;
        best.attempts = attempts;
        best
    }

    /// Like [`solve_with_restarts`](Self::solve_with_restarts) for the wrist pose `wrist`.
    pub fn solve_wrist_with_restarts(
        &mut self,
        wrist: &Iso,
        seed: &[f64; ARM_DOF],
        restarts: u32,
    ) -> ArmSolution {
        let target = self.flange_target(wrist);
        self.solve_with_restarts(&target, seed, restarts)
    }

    /// The `k`-th restart posture (k >= 1): pseudo-random, deterministic, inside the limits with a
    /// margin of 5 % of each range.
    pub fn restart_seed(&self, k: u32) -> [f64; ARM_DOF] {
        let mut state =
            0x5eed_a4b1_c0de_0000_u64 ^ u64::from(k).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let mut q = [0.0; ARM_DOF];
        for (j, v) in q.iter_mut().enumerate() {
            let u = (splitmix64(&mut state) >> 11) as f64 / (1u64 << 53) as f64;
            let (lo, hi) = (self.lower[j], self.upper[j]);
            let margin = 0.05 * (hi - lo);
            *v = lo + margin + u * (hi - lo - 2.0 * margin);
        }
        q
    }

    fn clamped(&self, mut q: [f64; ARM_DOF]) -> [f64; ARM_DOF] {
        for (j, v) in q.iter_mut().enumerate() {
            *v = v.clamp(self.lower[j], self.upper[j]);
        }
        q
    }

    /// The starting posture: the seed clamped into the limits, or the rest pose for a non-finite
    /// seed.
    fn start(&self, seed: &[f64; ARM_DOF]) -> [f64; ARM_DOF] {
        if seed.iter().all(|v| v.is_finite()) {
            self.clamped(*seed)
        } else {
            self.rest
        }
    }

    fn invalid(&self, q: [f64; ARM_DOF]) -> ArmSolution {
        ArmSolution {
            q,
            position_error: f64::INFINITY,
            orientation_error: f64::INFINITY,
            reachable: false,
            singular: false,
            min_singular_value: 0.0,
            status: ArmStatus::InvalidTarget,
            iterations: 0,
            attempts: 0,
        }
    }

    fn task_converged(&self, sol: &ArmSolution) -> bool {
        sol.position_error <= self.config.position_tolerance
            && sol.orientation_error <= self.config.orientation_tolerance
    }

    /// Whether `a` is a better answer than `b`: converged first, then reachable, then the smaller
    /// weighted error.
    fn better(&self, a: &ArmSolution, b: &ArmSolution) -> bool {
        let rank = |s: &ArmSolution| (!self.task_converged(s), !s.reachable);
        let w = self.config.orientation_weight;
        let merit = |s: &ArmSolution| s.position_error.powi(2) + (w * s.orientation_error).powi(2);
        match rank(a).cmp(&rank(b)) {
            std::cmp::Ordering::Less => true,
            std::cmp::Ordering::Greater => false,
            std::cmp::Ordering::Equal => merit(a) < merit(b),
        }
    }

    /// Forward kinematics at `q` into the pose buffer, and the task error against `target`.
    fn evaluate(&mut self, q: &[f64; ARM_DOF], target: &Iso) -> TaskError {
        self.model.fk(q, &mut self.poses);
        let current = self.poses[self.flange];
        let dp = target.t - current.t;
        let rv = rotation_vector(target.r * current.r.conjugate());
        let w = self.config.orientation_weight;
        let e = Vec6::new(dp.x, dp.y, dp.z, w * rv.x, w * rv.y, w * rv.z);
        TaskError {
            e,
            position: dp.length(),
            orientation: rv.length(),
            merit: e.norm_squared(),
        }
    }

    /// The weighted task Jacobian from the pose buffer.
    fn jacobian(&self) -> Jacobian {
        let mut lin = [DVec3::ZERO; ARM_DOF];
        let mut ang = [DVec3::ZERO; ARM_DOF];
        let point = self.poses[self.flange].t;
        self.model
            .frame_jacobian(&self.poses, self.flange, point, &mut lin, &mut ang);
        let w = self.config.orientation_weight;
        let mut jac = Jacobian::zeros();
        for j in 0..ARM_DOF {
            let (l, a) = (lin[j], ang[j] * w);
            jac.set_column(j, &Vec6::new(l.x, l.y, l.z, a.x, a.y, a.z));
        }
        jac
    }

    /// A damped least-squares step toward the task plus the null-space pull toward rest,
    /// limit-aware: joints that would cross a limit are stopped at it, dropped from the Jacobian,
    /// and the others re-solved; the step is scaled so no joint moves more than `radius`.
    fn step(
        &self,
        q: &[f64; ARM_DOF],
        e: &Vec6,
        jac: &Jacobian,
        lambda_sq: f64,
        null_gain: f64,
        radius: f64,
    ) -> Step {
        let mut locked = [false; ARM_DOF];
        let mut forced = Vec7::zeros();
        let mut out = Step {
            dq: Vec7::zeros(),
            null_max: 0.0,
        };
        for _pass in 0..=ARM_DOF {
            let mut jl = *jac;
            let mut e_free = *e;
            for j in 0..ARM_DOF {
                if locked[j] {
                    e_free -= jac.column(j) * forced[j];
                    jl.column_mut(j).fill(0.0);
                }
            }
            let a: Mat6 = jl * jl.transpose() + Mat6::from_diagonal_element(lambda_sq);
            let Some(chol) = Cholesky::new(a) else {
                return Step {
                    dq: Vec7::zeros(),
                    null_max: 0.0,
                };
            };
            let task = jl.transpose() * chol.solve(&e_free);
            let mut null = Vec7::zeros();
            if null_gain > 0.0 {
                let mut z = Vec7::zeros();
                for j in 0..ARM_DOF {
                    if !locked[j] {
                        z[j] = null_gain * (self.rest[j] - q[j]);
                    }
                }
                // The projector onto the null space uses (almost) no damping: a damped one would
                // leak the pull into the task and hold the error at a compromise above the
                // tolerance. Any regularisation keeps it a contraction, so it stays bounded near
                // singularities.
                let a0: Mat6 =
                    jl * jl.transpose() + Mat6::from_diagonal_element(NULL_SPACE_REGULARISATION);
                if let Some(chol0) = Cholesky::new(a0) {
                    null = z - jl.transpose() * chol0.solve(&(jl * z));
                }
            }
            let mut dq = task + null;
            for j in 0..ARM_DOF {
                if locked[j] {
                    dq[j] = forced[j];
                }
            }
            let largest = dq.amax();
            if !largest.is_finite() {
                return Step {
                    dq: Vec7::zeros(),
                    null_max: 0.0,
                };
            }
            let scale = if largest > radius {
                radius / largest
            } else {
                1.0
            };
            dq *= scale;
            out = Step {
                dq,
                null_max: null.amax() * scale,
            };
            let mut newly_locked = false;
            for j in 0..ARM_DOF {
                if locked[j] {
                    continue;
                }
                let to = q[j] + dq[j];
                if to > self.upper[j] || to < self.lower[j] {
                    locked[j] = true;
                    forced[j] = to.clamp(self.lower[j], self.upper[j]) - q[j];
                    newly_locked = true;
                }
            }
            if !newly_locked {
                break;
            }
        }
        out
    }

    fn solve_from(&mut self, target: &Iso, start: [f64; ARM_DOF]) -> ArmSolution {
        let cfg = self.config;
        let lambda0_sq = cfg.damping * cfg.damping;
        let mut q = start;
        let mut current = self.evaluate(&q, target);
        let mut jac = self.jacobian();
        // Levenberg-Marquardt damping added to the floor, the trust radius (largest joint step)
        // and the share of the null-space pull: all adapt to how the last trials went.
        let mut mu = 0.0_f64;
        let mut radius = cfg.max_step;
        let mut null_share = 1.0_f64;
        let mut iterations = 0;
        let mut posture_steps = 0;
        // The last posture that met the tolerances: settling the posture never makes the answer
        // worse than that.
        let mut settled: Option<([f64; ARM_DOF], TaskError, Jacobian)> = None;
        while iterations < cfg.max_iterations {
            let converged = current.within(cfg.position_tolerance, cfg.orientation_tolerance);
            if converged {
                settled = Some((q, current, jac));
                if cfg.null_space_gain == 0.0
                    || null_share == 0.0
                    || posture_steps >= cfg.null_space_iterations
                {
                    break;
                }
            }
            // Task first, posture second: the pull toward rest acts only once the task has
            // converged. Mixed into the task steps it would slow them where the arm's motion is
            // curved, and steer every start toward the same (rest-side) solutions.
            let null_gain = if converged {
                cfg.null_space_gain * null_share
            } else {
                0.0
            };
            let step = self.step(&q, &current.e, &jac, lambda0_sq + mu, null_gain, radius);
            if converged && step.null_max < cfg.null_space_tolerance {
                break;
            }
            if step.dq.amax() < 1e-12 {
                break;
            }
            let mut trial = q;
            for (j, v) in trial.iter_mut().enumerate() {
                *v = (*v + step.dq[j]).clamp(self.lower[j], self.upper[j]);
            }
            iterations += 1;
            let next = self.evaluate(&trial, target);
            if converged {
                // A posture step. Its null-space motion is first order only, so it may take the
                // flange a little off the target; the task steps after it bring it back. One
                // that goes further is retried smaller, and after a few, given up.
                if next.within(
                    cfg.reach_position_tolerance,
                    cfg.reach_orientation_tolerance,
                ) {
                    posture_steps += 1;
                    q = trial;
                    current = next;
                    jac = self.jacobian();
                } else {
                    null_share *= 0.25;
                    if null_share < NULL_SHARE_MIN {
                        null_share = 0.0;
                    }
                }
                continue;
            }
            let reduction = current.merit - next.merit;
            if reduction > 0.0 {
                let progress = current.merit.sqrt() - next.merit.sqrt();
                // How well the linear model predicted the decrease decides the next step's size.
                let predicted = current.merit - (current.e - jac * step.dq).norm_squared();
                let ratio = if predicted > 0.0 {
                    reduction / predicted
                } else {
                    0.0
                };
                if ratio > 0.75 {
                    mu /= 3.0;
                    if mu < 1e-12 {
                        mu = 0.0;
                    }
                    radius = (radius * 2.0).min(cfg.max_step);
                } else if ratio < 0.25 {
                    mu = (mu * 2.0).max(LM_DAMPING_START);
                    radius = (0.5 * radius.min(step.dq.amax())).max(1e-9);
                }
                q = trial;
                current = next;
                jac = self.jacobian();
                // Out of reach (or in a local minimum): stop once progress is negligible.
                if progress < STALL_PROGRESS
                    && !current.within(cfg.position_tolerance, cfg.orientation_tolerance)
                {
                    break;
                }
            } else {
                mu = (mu * 8.0).max(LM_DAMPING_START);
                radius = 0.5 * radius.min(step.dq.amax());
                if radius < 1e-9 {
                    break;
                }
            }
        }
        if let Some((q_settled, error, jac_settled)) = settled
            && !current.within(cfg.position_tolerance, cfg.orientation_tolerance)
        {
            return self.finish(q_settled, &error, &jac_settled, iterations);
        }
        self.finish(q, &current, &jac, iterations)
    }

    fn finish(
        &self,
        q: [f64; ARM_DOF],
        current: &TaskError,
        jac: &Jacobian,
        iterations: u32,
    ) -> ArmSolution {
        let cfg = &self.config;
        let min_singular_value = jac
            .try_svd_unordered(false, false, 1e-12, 200)
            .map(|svd| svd.singular_values.min())
            .unwrap_or(0.0);
        let singular = min_singular_value < cfg.singular_threshold;
        let reachable = current.within(
            cfg.reach_position_tolerance,
            cfg.reach_orientation_tolerance,
        );
        let status = if !reachable {
            ArmStatus::Unreachable
        } else if singular {
            ArmStatus::Singular
        } else if current.within(cfg.position_tolerance, cfg.orientation_tolerance) {
            ArmStatus::Converged
        } else {
            ArmStatus::Approximate
        };
        // q is clamped at every iterate; this guards the invariant against anything unforeseen.
        let q = if q.iter().all(|v| v.is_finite()) {
            self.clamped(q)
        } else {
            self.rest
        };
        ArmSolution {
            q,
            position_error: current.position,
            orientation_error: current.orientation,
            reachable,
            singular,
            min_singular_value,
            status,
            iterations,
            attempts: 1,
        }
    }
}

/// The target with a normalised rotation, or `None` if it is not a usable pose.
fn valid_target(target: &Iso) -> Option<Iso> {
    let t = target.t;
    if !t.is_finite() || t.abs().max_element() > MAX_TARGET_COORDINATE {
        return None;
    }
    let r = target.r;
    let norm = r.length();
    if !r.is_finite() || !norm.is_finite() || norm < 1e-6 {
        return None;
    }
    Some(Iso::new(r / norm, t))
}

/// The rotation vector (axis times angle, angle in [0, pi]) of a unit quaternion.
fn rotation_vector(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = DVec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < 1e-12 {
        // sin(angle / 2) ~ angle / 2.
        return 2.0 * v;
    }
    v * (2.0 * s.atan2(q.w) / s)
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_vector_matches_axis_angle() {
        for (axis, angle) in [
            (DVec3::X, 0.3),
            (DVec3::new(1.0, 2.0, -0.5).normalize(), 2.9),
            (DVec3::Z, 1e-9),
        ] {
            let rv = rotation_vector(DQuat::from_axis_angle(axis, angle));
            assert!((rv - axis * angle).length() < 1e-12, "{rv:?}");
        }
        // The shortest way round: 3.5 rad one way is 2pi - 3.5 the other.
        let rv = rotation_vector(DQuat::from_axis_angle(DVec3::Y, 3.5));
        assert!(
            (rv - DVec3::Y * (3.5 - std::f64::consts::TAU)).length() < 1e-12,
            "{rv:?}"
        );
    }
}
