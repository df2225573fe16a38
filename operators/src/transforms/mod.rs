//! Operators that turn streams into other streams: resampling, point clouds.

pub mod pointcloud;
pub mod resample;
