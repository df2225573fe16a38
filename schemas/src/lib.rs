//! dexflow message types.
//!
//! Every type here is `#[repr(C)]`, derives iceoryx2's [`ZeroCopySend`] and carries an explicit,
//! versioned type name (`dexflow.<Type>.v<N>`): other processes and other languages match a service
//! on that name, the size and the alignment. Fixed-size messages implement [`Message`]; large
//! payloads (RGB-D frames, point clouds) are slices of plain elements behind a fixed header and
//! implement [`SliceMessage`].
//!
//! Every sample starts with a [`Header`]: sequence number, capture stamp (when the data was true),
//! origin stamp (the oldest capture stamp it depends on) and publish stamp, all CLOCK_MONOTONIC ns.
//!
//! ```
//! use dexflow_schemas::{Message, Pose, FrameName};
//! let mut p = Pose::zeroed();
//! p.frame_id = FrameName::new("world");
//! p.orientation = [0.0, 0.0, 0.0, 1.0];
//! assert_eq!(p.frame_id.as_str(), "world");
//! assert_eq!(dexflow_schemas::message_type_name::<Pose>(), "dexflow.Pose.v1");
//! ```
#![deny(missing_docs)]

use core::fmt::Debug;

pub use iceoryx2::prelude::ZeroCopySend;

mod layout;
mod messages;

pub use layout::{FieldLayout, TypeLayout, layouts};
pub use messages::*;

/// The header every sample carries. All stamps are CLOCK_MONOTONIC nanoseconds.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("dexflow.Header.v1")]
pub struct Header {
    /// Per-output sequence number, starting at 0, assigned by the host at publish.
    pub seq: u64,
    /// When the data was true (sensor exposure, robot state read-out).
    pub capture_ns: u64,
    /// The oldest capture stamp this sample depends on; end-to-end latency is `publish - origin`.
    pub origin_ns: u64,
    /// When the sample was handed to iceoryx2.
    pub publish_ns: u64,
}

impl Header {
    /// The oldest capture stamp the sample depends on: `origin_ns`, or `capture_ns` when no origin
    /// was set (a source's own sample).
    pub fn origin(&self) -> u64 {
        if self.origin_ns != 0 {
            self.origin_ns
        } else {
            self.capture_ns
        }
    }
}

/// Access to the [`Header`] of a message or of a slice message's fixed part.
pub trait Stamped {
    /// The header.
    fn header(&self) -> &Header;
    /// The header, to fill in.
    fn header_mut(&mut self) -> &mut Header;
}

/// Types for which every bit pattern, including all zeros, is a valid value.
///
/// # Safety
/// Implement only for `#[repr(C)]` types made of integers, floats and arrays or structs of them.
pub unsafe trait Plain: Copy + 'static {}

unsafe impl Plain for u8 {}
unsafe impl Plain for u16 {}
unsafe impl Plain for u32 {}
unsafe impl Plain for u64 {}
unsafe impl Plain for i32 {}
unsafe impl Plain for i64 {}
unsafe impl Plain for f32 {}
unsafe impl Plain for f64 {}
unsafe impl<T: Plain, const N: usize> Plain for [T; N] {}
unsafe impl Plain for Header {}

/// A value of a [`Plain`] type with every byte zero.
pub fn zeroed<T: Plain>() -> T {
    // SAFETY: `Plain` promises that all-zero bytes are a valid value.
    unsafe { core::mem::zeroed() }
}

/// A fixed-size message: the whole payload is one value.
pub trait Message: Debug + Plain + ZeroCopySend + Stamped + Send + Sync {
    /// The value with all fields zero.
    fn zeroed() -> Self {
        zeroed()
    }
}

/// A message whose payload is a slice of plain elements behind a fixed header (the iceoryx2 user
/// header). The slice length of a port is set in the graph (e.g. from the image size).
pub trait SliceMessage: 'static {
    /// The fixed part, sent as the iceoryx2 user header.
    type Header: Debug + Plain + ZeroCopySend + Stamped + Default + Send + Sync;
    /// One element of the slice.
    type Element: Debug + Plain + ZeroCopySend + Send + Sync;
}

/// The name of a message type as used by the graph checker and in service listings.
pub fn message_type_name<M: Message>() -> String {
    // SAFETY: `type_name` only returns the name set by `#[type_name]`.
    unsafe { <M as ZeroCopySend>::type_name() }.to_owned()
}

/// The name of a slice message type: `<header>[<element>]`.
pub fn slice_message_type_name<M: SliceMessage>() -> String {
    // SAFETY: as above.
    unsafe {
        format!(
            "{}[{}]",
            <M::Header as ZeroCopySend>::type_name(),
            <M::Element as ZeroCopySend>::type_name()
        )
    }
}

/// A short, fixed-capacity UTF-8 name (frame ids, joint names), NUL padded.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("dexflow.FrameName.v1")]
pub struct FrameName {
    /// The bytes, NUL padded.
    pub bytes: [u8; 32],
}
unsafe impl Plain for FrameName {}

impl FrameName {
    /// Makes a name, cut at 32 bytes on a character boundary.
    pub const fn new(s: &str) -> Self {
        let src = s.as_bytes();
        let mut bytes = [0u8; 32];
        let mut n = if src.len() < 32 { src.len() } else { 32 };
        // Do not cut inside a UTF-8 sequence.
        while n > 0 && n < src.len() && (src[n] & 0xC0) == 0x80 {
            n -= 1;
        }
        let mut i = 0;
        while i < n {
            bytes[i] = src[i];
            i += 1;
        }
        Self { bytes }
    }
    /// The name as text (invalid UTF-8 reads as empty).
    pub fn as_str(&self) -> &str {
        let n = self.bytes.iter().position(|&b| b == 0).unwrap_or(32);
        core::str::from_utf8(&self.bytes[..n]).unwrap_or("")
    }
}

impl Debug for FrameName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{:?}", self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_name_cuts_on_char_boundary() {
        let long = "ä".repeat(20); // 40 bytes
        let n = FrameName::new(&long);
        assert_eq!(n.as_str(), "ä".repeat(16));
        assert_eq!(FrameName::new("world").as_str(), "world");
    }

    #[test]
    fn type_names_are_explicit_and_versioned() {
        for l in layouts() {
            assert!(l.type_name.starts_with("dexflow."), "{}", l.type_name);
            assert!(l.type_name.contains(".v"), "{}", l.type_name);
        }
        assert_eq!(
            slice_message_type_name::<RgbdFrame>(),
            "dexflow.RgbdHeader.v1[u8]"
        );
    }
}
