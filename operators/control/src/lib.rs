//! The robot side's low-level motion: jerk-limited joint trajectories computed by ruckig, within
//! the Franka's and the LEAP hand's position, velocity, acceleration and jerk limits
//! ([`motion`]), and the stop a safe hold uses; and a simulated robot that follows position
//! commands with latency, bandwidth and limits ([`plant`]).

pub mod motion;
pub mod plant;
