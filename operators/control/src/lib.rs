//! The robot side's low-level motion: jerk-limited joint trajectories computed by ruckig, within
//! the Franka's and the LEAP hand's position, velocity, acceleration and jerk limits
//! ([`motion`]), and the stop a safe hold uses.

pub mod motion;
