//! Operators that bring data into a graph: simulated sensors, live devices, recordings.

pub mod dexcap_recording;
pub mod pedal;
pub mod rokoko;
pub mod sim_rig;
