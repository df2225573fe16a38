//! Recording every stream to MCAP, and playing recordings back into a graph.

pub mod codec;
pub mod proto;
pub mod recorder;
pub mod replay;
pub mod shm;
pub mod spec;
