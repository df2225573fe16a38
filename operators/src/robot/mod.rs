//! The robot side of DexCap (the workstation): the diffusion policy, the 20 Hz controller with the
//! goal-reached / h-step requery rule, human-in-the-loop correction, and a simulated bimanual robot
//! (two Franka arms with LEAP hands) that closes every loop without hardware.
//!
//! Frames: each arm's end-effector pose, in [`RobotState`](dexflow_schemas::RobotState), in
//! [`RobotCommand`](dexflow_schemas::RobotCommand) and in the policy's actions, is the LEAP hand's
//! wrist (the flange times the retargeting's mount offset,
//! [`DEFAULT_MOUNT`](crate::retarget::DEFAULT_MOUNT)) in that arm's own base frame (`panda_link0`).
//!
//! The policy's vectors (`operators/policy/MODEL_FORMAT.md`): a low-dimensional observation is
//! [`low_dim`], an action row becomes a [`Goal`].

use dexflow_schemas::{ACTION_DIM, LEAP_JOINTS, RobotState};

/// Values of the low-dimensional observation per step.
pub const LOW_DIM: usize = 46;

/// Quaternion x, y, z, w to w, x, y, z with w >= 0 (one of the two signs, always the same).
fn wxyz_canonical(q: [f64; 4]) -> [f64; 4] {
    let [x, y, z, w] = q;
    if w < 0.0 {
        [-w, -x, -y, -z]
    } else {
        [w, x, y, z]
    }
}

/// The low-dimensional observation of a robot state: left hand joints (16), right hand joints
/// (16), left and right wrist positions (3 + 3), left and right wrist quaternions (w, x, y, z,
/// w >= 0).
pub fn low_dim(state: &RobotState) -> [f32; LOW_DIM] {
    let mut v = [0.0f32; LOW_DIM];
    for side in 0..2 {
        for (j, q) in state.hands[side].iter().enumerate() {
            v[LEAP_JOINTS * side + j] = *q as f32;
        }
        for (k, p) in state.arms[side].ee_position.iter().enumerate() {
            v[32 + 3 * side + k] = *p as f32;
        }
        for (k, q) in wxyz_canonical(state.arms[side].ee_orientation)
            .iter()
            .enumerate()
        {
            v[38 + 4 * side + k] = *q as f32;
        }
    }
    v
}

/// One step of an action chunk: wrist poses (each arm's base frame) and hand joints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Goal {
    /// Wrist positions, metres, left then right.
    pub position: [[f64; 3]; 2],
    /// Wrist orientations x, y, z, w (unit), left then right.
    pub orientation: [[f64; 4]; 2],
    /// LEAP joints, rad, left then right.
    pub hands: [[f64; LEAP_JOINTS]; 2],
}

impl Goal {
    /// The goal of an action row (left and right positions, quaternions w, x, y, z, hand
    /// joints); `None` if a value is not finite or a quaternion is near zero (it is normalised
    /// otherwise: a network's quaternions are not exactly unit).
    pub fn from_action(a: &[f32; ACTION_DIM]) -> Option<Goal> {
        if a.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let mut g = Goal {
            position: [[0.0; 3]; 2],
            orientation: [[0.0, 0.0, 0.0, 1.0]; 2],
            hands: [[0.0; LEAP_JOINTS]; 2],
        };
        for side in 0..2 {
            for k in 0..3 {
                g.position[side][k] = f64::from(a[3 * side + k]);
            }
            let q =
                [6 + 4 * side, 7 + 4 * side, 8 + 4 * side, 9 + 4 * side].map(|i| f64::from(a[i]));
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            if n < 0.1 {
                return None;
            }
            let [w, x, y, z] = q.map(|v| v / n);
            g.orientation[side] = [x, y, z, w];
            for j in 0..LEAP_JOINTS {
                g.hands[side][j] = f64::from(a[14 + LEAP_JOINTS * side + j]);
            }
        }
        Some(g)
    }

    /// The action row of this goal (the inverse of [`from_action`](Self::from_action)).
    pub fn to_action(&self) -> [f32; ACTION_DIM] {
        let mut a = [0.0f32; ACTION_DIM];
        for side in 0..2 {
            for k in 0..3 {
                a[3 * side + k] = self.position[side][k] as f32;
            }
            for (k, v) in wxyz_canonical(self.orientation[side]).iter().enumerate() {
                a[6 + 4 * side + k] = *v as f32;
            }
            for j in 0..LEAP_JOINTS {
                a[14 + LEAP_JOINTS * side + j] = self.hands[side][j] as f32;
            }
        }
        a
    }
}

pub mod control;
pub mod correction;
pub mod policy;
pub mod sim;
