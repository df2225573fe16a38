//! Jerk-limited joint motion with ruckig: each control cycle moves the joints one cycle along the
//! time-optimal trajectory from their current state (position, velocity, acceleration) to the
//! target at rest, within the position, velocity, acceleration and jerk limits. [`JointMotion::stop`]
//! brings them to rest instead (velocity and acceleration to zero, jerk-limited): the motion of a
//! safe hold.
//!
//! Only state-to-state motion is used: ruckig's intermediate waypoints are computed by its cloud
//! service, which a robot must not depend on. ruckig's Rust wrapper copies its inputs and outputs
//! into vectors on every update (a few small allocations per cycle).

use dexflow_kinematics::robots::{HandSide, LeapHand, Panda};
use ruckig::{ControlInterface, InputParameter, OutputParameter, Result as RuckigResult, Ruckig};

/// Franka Panda joint acceleration limits, rad/s^2 (Franka's datasheet, DOMAIN.md).
pub const FRANKA_ACCELERATION: [f64; 7] = [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0];
/// Franka Panda joint jerk limits, rad/s^3.
pub const FRANKA_JERK: [f64; 7] = [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0];
/// Franka Panda joint velocity limits, rad/s.
pub const FRANKA_VELOCITY: [f64; 7] = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61];
/// LEAP hand joint acceleration limit, rad/s^2 (dexflow's choice: the URDF gives none; about what
/// the Dynamixel servos reach unloaded).
pub const LEAP_ACCELERATION: f64 = 50.0;
/// LEAP hand joint jerk limit, rad/s^3 (dexflow's choice, as the acceleration).
pub const LEAP_JERK: f64 = 2000.0;

/// Per-joint limits of a group of joints.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Joint names, for messages.
    pub names: Vec<String>,
    /// Lower position limits, rad.
    pub lower: Vec<f64>,
    /// Upper position limits, rad.
    pub upper: Vec<f64>,
    /// Velocity limits, rad/s.
    pub velocity: Vec<f64>,
    /// Acceleration limits, rad/s^2.
    pub acceleration: Vec<f64>,
    /// Jerk limits, rad/s^3.
    pub jerk: Vec<f64>,
}

/// Motion that cannot be computed or input that cannot be followed, naming the joint.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MotionError {
    /// The limits are unusable.
    #[error("motion limits: joint {joint}: {why}")]
    Limits {
        /// The joint.
        joint: String,
        /// What is wrong.
        why: String,
    },
    /// A vector has the wrong length.
    #[error("motion: {what} has {got} values for {dofs} joints")]
    Length {
        /// Which vector.
        what: &'static str,
        /// Its length.
        got: usize,
        /// Joints.
        dofs: usize,
    },
    /// A target or state value that cannot be followed: not finite, or a position outside the
    /// limits.
    #[error("motion: {what} of joint {joint} is {value}: {why}")]
    Value {
        /// Which vector.
        what: &'static str,
        /// The joint.
        joint: String,
        /// The value.
        value: f64,
        /// Why it is refused.
        why: &'static str,
    },
    /// ruckig refused the input or failed.
    #[error("motion: ruckig returned {0}")]
    Ruckig(String),
    /// ruckig found no trajectory to the target that stays within the position limits from the
    /// current speed.
    #[error(
        "motion: the target cannot be reached from this speed without passing a position limit"
    )]
    PositionalLimits,
}

impl Limits {
    /// The Franka Panda: positions and names from the shipped URDF, velocity, acceleration and
    /// jerk from Franka's datasheet.
    pub fn franka() -> Limits {
        let panda = Panda::load();
        let m = &panda.model;
        Limits {
            names: m.joint_names().iter().map(|s| s.to_string()).collect(),
            lower: m.lower().to_vec(),
            upper: m.upper().to_vec(),
            velocity: FRANKA_VELOCITY.to_vec(),
            acceleration: FRANKA_ACCELERATION.to_vec(),
            jerk: FRANKA_JERK.to_vec(),
        }
    }

    /// A LEAP hand: positions, names and velocities from the shipped URDF (motor order),
    /// acceleration and jerk [`LEAP_ACCELERATION`], [`LEAP_JERK`].
    pub fn leap(side: HandSide) -> Limits {
        let hand = LeapHand::load(side);
        let m = &hand.model;
        let n = m.lower().len();
        Limits {
            names: m.joint_names().iter().map(|s| s.to_string()).collect(),
            lower: m.lower().to_vec(),
            upper: m.upper().to_vec(),
            velocity: m.velocity_limits().to_vec(),
            acceleration: vec![LEAP_ACCELERATION; n],
            jerk: vec![LEAP_JERK; n],
        }
    }

    /// One side of the robot: the Franka arm's 7 joints, then its LEAP hand's 16 (named
    /// `hand_<joint>`).
    pub fn side(side: HandSide) -> Limits {
        Limits::franka().join(&Limits::leap(side), "hand_")
    }

    /// Two groups as one (an arm and its hand), the second's names prefixed.
    pub fn join(&self, other: &Limits, prefix: &str) -> Limits {
        let cat = |a: &[f64], b: &[f64]| a.iter().chain(b).copied().collect::<Vec<_>>();
        Limits {
            names: self
                .names
                .iter()
                .cloned()
                .chain(other.names.iter().map(|n| format!("{prefix}{n}")))
                .collect(),
            lower: cat(&self.lower, &other.lower),
            upper: cat(&self.upper, &other.upper),
            velocity: cat(&self.velocity, &other.velocity),
            acceleration: cat(&self.acceleration, &other.acceleration),
            jerk: cat(&self.jerk, &other.jerk),
        }
    }

    /// Joints.
    pub fn dofs(&self) -> usize {
        self.lower.len()
    }

    /// Checks the limits: one of each per joint, finite positions with lower < upper, and
    /// positive, finite velocity, acceleration and jerk.
    pub fn validate(&self) -> Result<(), MotionError> {
        let n = self.dofs();
        for (what, len) in [
            ("names", self.names.len()),
            ("upper limits", self.upper.len()),
            ("velocity limits", self.velocity.len()),
            ("acceleration limits", self.acceleration.len()),
            ("jerk limits", self.jerk.len()),
        ] {
            if len != n {
                return Err(MotionError::Length {
                    what,
                    got: len,
                    dofs: n,
                });
            }
        }
        for j in 0..n {
            let bad = |why: String| MotionError::Limits {
                joint: self.names[j].clone(),
                why,
            };
            let (lo, hi) = (self.lower[j], self.upper[j]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(bad(format!("position limits [{lo}, {hi}]")));
            }
            for (what, v) in [
                ("velocity", self.velocity[j]),
                ("acceleration", self.acceleration[j]),
                ("jerk", self.jerk[j]),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(bad(format!(
                        "{what} limit {v} (must be positive and finite)"
                    )));
                }
            }
        }
        Ok(())
    }
}

impl Limits {
    /// Checks a vector of joint values (`what` names it in the error): one per joint, finite,
    /// and, for `positions`, within the position limits.
    pub fn check(&self, what: &'static str, v: &[f64], positions: bool) -> Result<(), MotionError> {
        if v.len() != self.dofs() {
            return Err(MotionError::Length {
                what,
                got: v.len(),
                dofs: self.dofs(),
            });
        }
        for (j, &x) in v.iter().enumerate() {
            let why = if !x.is_finite() {
                Some("not finite")
            } else if positions && (x < self.lower[j] || x > self.upper[j]) {
                Some("outside the joint limits")
            } else {
                None
            };
            if let Some(why) = why {
                return Err(MotionError::Value {
                    what,
                    joint: self.names[j].clone(),
                    value: x,
                    why,
                });
            }
        }
        Ok(())
    }
}

/// Where the motion is after a cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Still moving.
    Moving,
    /// At the target (or, for a stop, at rest).
    Arrived,
}

/// The joints' state: position, velocity, acceleration.
#[derive(Debug, Clone, PartialEq)]
pub struct JointState {
    /// rad.
    pub position: Vec<f64>,
    /// rad/s.
    pub velocity: Vec<f64>,
    /// rad/s^2.
    pub acceleration: Vec<f64>,
}

/// Jerk-limited motion of a group of joints, one control cycle at a time.
pub struct JointMotion {
    limits: Limits,
    dt: f64,
    ruckig: Ruckig,
    input: InputParameter,
    output: OutputParameter,
    state: JointState,
}

// SAFETY: the ruckig objects are C++ values owned through `UniquePtr`s by this struct alone (cxx
// marks opaque C++ types `!Send` because it cannot know their thread affinity). Ruckig's
// `Ruckig`, `InputParameter` and `OutputParameter` are heap objects of plain data plus
// computation, with no thread-local state and no references to other objects. The crate builds
// ruckig with its cloud client, so each `Ruckig` owns an `httplib::Client` object, but it is only
// used (a blocking HTTP request) for intermediate waypoints, which this struct never sets
// (`intermediate_positions` stays empty); an unused client object moves between threads like any
// other heap object. So moving them to another thread is sound. They are not `Sync`: `&mut self`
// methods only.
unsafe impl Send for JointMotion {}

impl std::fmt::Debug for JointMotion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JointMotion")
            .field("dofs", &self.limits.dofs())
            .field("dt", &self.dt)
            .field("state", &self.state)
            .finish_non_exhaustive()
    }
}

impl JointMotion {
    /// Motion within `limits`, cycles of `dt` seconds, starting at rest at `start` (which must
    /// be within the limits).
    pub fn new(limits: Limits, dt: f64, start: &[f64]) -> Result<JointMotion, MotionError> {
        limits.validate()?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(MotionError::Limits {
                joint: "(all)".into(),
                why: format!("cycle time {dt} s (must be positive)"),
            });
        }
        let n = limits.dofs();
        let mut input = InputParameter::new(n);
        input.max_velocity = limits.velocity.clone();
        input.max_acceleration = limits.acceleration.clone();
        input.max_jerk = limits.jerk.clone();
        input.min_position = limits.lower.clone();
        input.max_position = limits.upper.clone();
        let mut motion = JointMotion {
            ruckig: Ruckig::new_direct(n, dt),
            output: OutputParameter::new_direct(n),
            input,
            state: JointState {
                position: vec![0.0; n],
                velocity: vec![0.0; n],
                acceleration: vec![0.0; n],
            },
            limits,
            dt,
        };
        motion.set_state(start, &vec![0.0; n], &vec![0.0; n])?;
        Ok(motion)
    }

    /// The limits.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The cycle time, s.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The state after the last cycle.
    pub fn state(&self) -> &JointState {
        &self.state
    }

    /// Replaces the state (a measured one, after a restart or a hold); the next cycle starts
    /// from it. Refused unless finite, with positions within the limits.
    pub fn set_state(
        &mut self,
        position: &[f64],
        velocity: &[f64],
        acceleration: &[f64],
    ) -> Result<(), MotionError> {
        self.limits.check("the position", position, true)?;
        self.limits.check("the velocity", velocity, false)?;
        self.limits.check("the acceleration", acceleration, false)?;
        self.state.position.copy_from_slice(position);
        self.state.velocity.copy_from_slice(velocity);
        self.state.acceleration.copy_from_slice(acceleration);
        self.ruckig.reset();
        Ok(())
    }

    /// One cycle towards `target` (to arrive at rest). A target that is not finite or outside
    /// the limits is refused and the state is left as it was: the caller holds instead. A target
    /// that cannot be reached from the current speed without passing a position limit makes this
    /// cycle a braking one ([`stop`](Self::stop)).
    pub fn track(&mut self, target: &[f64]) -> Result<Progress, MotionError> {
        self.limits.check("the target", target, true)?;
        self.input.control_interface = ControlInterface::Position;
        self.input.target_position.copy_from_slice(target);
        self.input.target_velocity.fill(0.0);
        self.input.target_acceleration.fill(0.0);
        let r = self.cycle();
        if r.is_ok() {
            self.clamp_to_limits();
        }
        match r {
            // Too fast to reach the target without passing a limit: brake this cycle (within the
            // limits), and try again from the slower state in the next.
            Err(MotionError::PositionalLimits) => self.stop(),
            r => r,
        }
    }

    /// One cycle of the stop: velocity and acceleration brought to zero as fast as the limits
    /// allow, wherever that leaves the joints (the safe hold's motion). ruckig's velocity
    /// interface does not look at the position limits, so a stop begun at speed right before a
    /// limit (after ruckig refused, with `ErrorPositionalLimits`, a target it could not reach
    /// without passing one) could pass it: a joint that would is held at its limit instead, its
    /// velocity and acceleration zeroed, as a real joint's limit stops it.
    pub fn stop(&mut self) -> Result<Progress, MotionError> {
        self.input.control_interface = ControlInterface::Velocity;
        self.input.target_velocity.fill(0.0);
        self.input.target_acceleration.fill(0.0);
        let progress = self.cycle()?;
        Ok(if self.clamp_to_limits() {
            Progress::Moving
        } else {
            progress
        })
    }

    /// Puts every joint back within its position limits: one that rounding left a hair past its
    /// limit (ruckig's trajectories touch a limit within 1e-15 or so) is set on it; one that a
    /// stop at speed carried past is stopped on it, velocity and acceleration zeroed. Whether a
    /// joint was stopped.
    fn clamp_to_limits(&mut self) -> bool {
        let mut stopped = false;
        for j in 0..self.limits.dofs() {
            let (lo, hi) = (self.limits.lower[j], self.limits.upper[j]);
            let p = self.state.position[j];
            if p < lo || p > hi {
                self.state.position[j] = p.clamp(lo, hi);
                if (p - p.clamp(lo, hi)).abs() > 1e-9 {
                    self.state.velocity[j] = 0.0;
                    self.state.acceleration[j] = 0.0;
                    stopped = true;
                }
            }
        }
        stopped
    }

    fn cycle(&mut self) -> Result<Progress, MotionError> {
        self.input
            .current_position
            .copy_from_slice(&self.state.position);
        self.input
            .current_velocity
            .copy_from_slice(&self.state.velocity);
        self.input
            .current_acceleration
            .copy_from_slice(&self.state.acceleration);
        let result = self.ruckig.update(&mut self.input, &mut self.output);
        let progress = match result {
            RuckigResult::Working => Progress::Moving,
            RuckigResult::Finished => Progress::Arrived,
            // Too fast to reach the target without passing a limit: told apart without formatting
            // (a braking cycle near a limit may meet it every cycle).
            RuckigResult::ErrorPositionalLimits => return Err(MotionError::PositionalLimits),
            other => return Err(MotionError::Ruckig(format!("{other:?}"))),
        };
        self.state
            .position
            .copy_from_slice(&self.output.new_position);
        self.state
            .velocity
            .copy_from_slice(&self.output.new_velocity);
        self.state
            .acceleration
            .copy_from_slice(&self.output.new_acceleration);
        Ok(progress)
    }
}
