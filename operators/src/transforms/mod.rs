//! Operators that turn streams into other streams: resampling, point clouds.
