//! The controller's requery rule (DexCap paper, appendix "Robot controller details"): after every
//! control tick the robot's proprioception is compared with the current goal. Within the
//! tolerances the goal is reached and the policy is queried for the next action; a goal not reached
//! within `h` ticks (h = 10) is given up and the policy is queried anew. Smaller `h` gives smoother
//! motion in contact-rich tasks.
//!
//! Ticks are counted from the tick that starts executing the goal: a goal reached at its k-th tick
//! queries at tick k, and a goal never reached queries at exactly tick h.

use serde::{Deserialize, Serialize};

/// When a goal counts as reached: every distance within its tolerance. The paper gives no values;
/// the defaults (1 cm, 0.1 rad, 0.1 rad) are dexflow's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Tolerances {
    /// Largest wrist position error, m.
    pub position_m: f64,
    /// Largest wrist orientation error (the angle of the rotation between them), rad.
    pub orientation_rad: f64,
    /// Largest hand joint error, rad.
    pub joint_rad: f64,
}

impl Default for Tolerances {
    fn default() -> Self {
        Tolerances {
            position_m: 0.01,
            orientation_rad: 0.1,
            joint_rad: 0.1,
        }
    }
}

/// The rule's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RequeryConfig {
    /// Ticks a goal is pursued before the policy is queried anyway.
    pub h: u32,
    /// When a goal is reached.
    pub tolerances: Tolerances,
}

impl Default for RequeryConfig {
    fn default() -> Self {
        RequeryConfig {
            h: 10,
            tolerances: Tolerances::default(),
        }
    }
}

/// Settings that cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RequeryError {
    /// `h` is 0.
    #[error("requery: `h` must be at least 1 tick")]
    ZeroH,
    /// A tolerance is negative or not finite.
    #[error("requery: tolerance `{0}` must be finite and non-negative")]
    Tolerance(&'static str),
}

impl RequeryConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), RequeryError> {
        if self.h == 0 {
            return Err(RequeryError::ZeroH);
        }
        let t = &self.tolerances;
        for (name, v) in [
            ("position_m", t.position_m),
            ("orientation_rad", t.orientation_rad),
            ("joint_rad", t.joint_rad),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(RequeryError::Tolerance(name));
            }
        }
        Ok(())
    }
}

/// How far the robot is from the goal: the worst wrist position error, wrist orientation error
/// and hand joint error over both sides.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GoalDistance {
    /// m.
    pub position_m: f64,
    /// rad.
    pub orientation_rad: f64,
    /// rad.
    pub joint_rad: f64,
}

impl GoalDistance {
    /// Within `tol` in every respect. A NaN distance is never within.
    pub fn within(&self, tol: &Tolerances) -> bool {
        self.position_m <= tol.position_m
            && self.orientation_rad <= tol.orientation_rad
            && self.joint_rad <= tol.joint_rad
    }

    /// The worst of two distances, per respect (NaN wins).
    pub fn worst(self, other: GoalDistance) -> GoalDistance {
        let w = |a: f64, b: f64| {
            if a.is_nan() || b.is_nan() {
                f64::NAN
            } else {
                a.max(b)
            }
        };
        GoalDistance {
            position_m: w(self.position_m, other.position_m),
            orientation_rad: w(self.orientation_rad, other.orientation_rad),
            joint_rad: w(self.joint_rad, other.joint_rad),
        }
    }
}

/// Distance between two positions, m.
pub fn position_distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Angle of the rotation between two unit quaternions (any component order, the same for both),
/// rad, in [0, pi]: `2 acos(|<a, b>|)`, computed as `4 atan2(|a - b s|, |a + b s|)` with `s` the
/// sign of `<a, b>` (the half-angle form, accurate for small angles). Inputs are normalised first.
pub fn orientation_distance(a: [f64; 4], b: [f64; 4]) -> f64 {
    let norm = |q: [f64; 4]| (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let (na, nb) = (norm(a), norm(b));
    let a = a.map(|v| v / na);
    let b = b.map(|v| v / nb);
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    let s = if dot < 0.0 { -1.0 } else { 1.0 };
    let diff = norm(std::array::from_fn(|i| a[i] - s * b[i]));
    let sum = norm(std::array::from_fn(|i| a[i] + s * b[i]));
    4.0 * diff.atan2(sum)
}

/// Largest absolute joint difference, rad (NaN if any value is NaN).
pub fn joint_distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0, |m: f64, (x, y)| {
        let d = (x - y).abs();
        if d.is_nan() || m.is_nan() {
            f64::NAN
        } else {
            m.max(d)
        }
    })
}

/// What the rule decided after a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    /// Keep pursuing the goal.
    Continue,
    /// The goal was reached at this tick: query the policy for the next action.
    Reached {
        /// The goal's tick count (1 for its first tick).
        tick: u32,
    },
    /// `h` ticks without reaching the goal: query the policy anew.
    TimedOut {
        /// The goal's tick count: `h` the first time.
        tick: u32,
    },
}

impl Decision {
    /// The policy should be queried.
    pub fn query(&self) -> bool {
        !matches!(self, Decision::Continue)
    }
}

/// The rule's state for the current goal.
#[derive(Debug, Clone)]
pub struct Requery {
    config: RequeryConfig,
    ticks: u32,
}

impl Requery {
    /// The rule with checked settings.
    pub fn new(config: RequeryConfig) -> Result<Requery, RequeryError> {
        config.validate()?;
        Ok(Requery { config, ticks: 0 })
    }

    /// The settings.
    pub fn config(&self) -> &RequeryConfig {
        &self.config
    }

    /// A new goal starts: its ticks count from zero again.
    pub fn new_goal(&mut self) {
        self.ticks = 0;
    }

    /// Ticks of the current goal so far.
    pub fn ticks(&self) -> u32 {
        self.ticks
    }

    /// After a control tick, with the robot's distance to the goal at the end of it. After a
    /// decision to query, the count goes on until [`new_goal`](Self::new_goal); a goal past `h`
    /// keeps asking for a query every tick.
    pub fn after_tick(&mut self, distance: &GoalDistance) -> Decision {
        self.ticks = self.ticks.saturating_add(1);
        if distance.within(&self.config.tolerances) {
            Decision::Reached { tick: self.ticks }
        } else if self.ticks >= self.config.h {
            Decision::TimedOut { tick: self.ticks }
        } else {
            Decision::Continue
        }
    }
}
