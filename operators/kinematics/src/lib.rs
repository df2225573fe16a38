//! Robot kinematics for retargeting human hand motion onto the DexCap robot: URDF models of the LEAP
//! hand and the Franka Panda, forward kinematics and Jacobians, the fingertip IK (a QP solved by
//! clarabel, with self-collision constraints from parry3d) and the arm IK.
#![deny(missing_docs)]

pub mod model;
pub mod rng;
pub mod robots;
pub mod urdf;

pub use model::{Iso, LinkId, Model, ModelError};
pub mod alloc_count;
pub mod arm_ik;
pub mod hand_ik;
