//! Recordable samples in and out of shared memory, by [`Kind`], through the runtime's
//! type-erased ports.

use dexflow_schemas::*;

use super::codec::{Kind, Sample};
use crate::port::{FixedKind, OutputPort, PortKind, RawSample, SendFailure, SliceKind};

/// The port kind of a recordable stream.
pub fn port_kind(kind: Kind) -> Box<dyn PortKind> {
    match kind {
        Kind::Pose => Box::new(FixedKind::<Pose>::new()),
        Kind::HandJoints => Box::new(FixedKind::<HandJoints>::new()),
        Kind::Rgbd => Box::new(SliceKind::<RgbdFrame>::new()),
        Kind::PointCloud => Box::new(SliceKind::<PointCloud>::new()),
        Kind::RobotState => Box::new(FixedKind::<RobotState>::new()),
        Kind::RobotCommand => Box::new(FixedKind::<RobotCommand>::new()),
        Kind::ActionChunk => Box::new(FixedKind::<ActionChunk>::new()),
        Kind::StreamSkew => Box::new(FixedKind::<StreamSkew>::new()),
        Kind::CorrectionEvent => Box::new(FixedKind::<CorrectionEvent>::new()),
        Kind::RetargetStatus => Box::new(FixedKind::<RetargetStatus>::new()),
    }
}

/// Copies a held sample out of shared memory.
///
/// # Safety
/// `raw` must be a sample held by an input port opened with [`port_kind`]`(kind)`, and still held.
pub unsafe fn take(kind: Kind, raw: &RawSample) -> Sample {
    // SAFETY (all arms): the caller guarantees the pointers are a live sample of this kind's
    // type; fixed parts are read by value, slices copied out.
    unsafe {
        match kind {
            Kind::Pose => Sample::Pose(*(raw.fixed as *const Pose)),
            Kind::HandJoints => Sample::HandJoints(Box::new(*(raw.fixed as *const HandJoints))),
            Kind::Rgbd => Sample::Rgbd(
                *(raw.fixed as *const RgbdHeader),
                std::slice::from_raw_parts(raw.elements, raw.len).to_vec(),
            ),
            Kind::PointCloud => Sample::PointCloud(
                *(raw.fixed as *const PointCloudHeader),
                std::slice::from_raw_parts(raw.elements as *const ColoredPoint, raw.len).to_vec(),
            ),
            Kind::RobotState => Sample::RobotState(Box::new(*(raw.fixed as *const RobotState))),
            Kind::RobotCommand => {
                Sample::RobotCommand(Box::new(*(raw.fixed as *const RobotCommand)))
            }
            Kind::ActionChunk => Sample::ActionChunk(Box::new(*(raw.fixed as *const ActionChunk))),
            Kind::StreamSkew => Sample::StreamSkew(Box::new(*(raw.fixed as *const StreamSkew))),
            Kind::CorrectionEvent => {
                Sample::CorrectionEvent(*(raw.fixed as *const CorrectionEvent))
            }
            Kind::RetargetStatus => Sample::RetargetStatus(*(raw.fixed as *const RetargetStatus)),
        }
    }
}

/// Publishes `sample` on `port` (opened with [`port_kind`] of its kind) as it is, header
/// included; the port sets the publish stamp.
pub fn publish(port: &mut dyn OutputPort, sample: &Sample) -> Result<(), SendFailure> {
    fn fixed<M: Copy>(port: &mut dyn OutputPort, m: &M) -> Result<(), SendFailure> {
        port.send(
            1,
            &mut |p, _, _| {
                // SAFETY: the port loaned one `M` at `p`.
                unsafe { (p as *mut M).write(*m) }
            },
            &mut |_| {},
        )
    }
    fn slice<H: Copy, E: Copy>(
        port: &mut dyn OutputPort,
        h: &H,
        e: &[E],
    ) -> Result<(), SendFailure> {
        port.send(
            e.len(),
            &mut |p, elements, n| {
                // SAFETY: the port loaned a header at `p` and `n` >= e.len() elements.
                unsafe {
                    (p as *mut H).write(*h);
                    core::ptr::copy_nonoverlapping(e.as_ptr(), elements as *mut E, e.len().min(n));
                }
            },
            &mut |_| {},
        )
    }
    match sample {
        Sample::Pose(m) => fixed(port, m),
        Sample::HandJoints(m) => fixed(port, &**m),
        Sample::Rgbd(h, b) => slice(port, h, b),
        Sample::PointCloud(h, p) => slice(port, h, p),
        Sample::RobotState(m) => fixed(port, &**m),
        Sample::RobotCommand(m) => fixed(port, &**m),
        Sample::ActionChunk(m) => fixed(port, &**m),
        Sample::StreamSkew(m) => fixed(port, &**m),
        Sample::CorrectionEvent(m) => fixed(port, m),
        Sample::RetargetStatus(m) => fixed(port, m),
    }
}

/// Bytes a held sample of `kind` occupies in shared memory: the fixed message, or a slice
/// message's header and elements.
pub fn payload_bytes(kind: Kind, raw: &RawSample) -> usize {
    use core::mem::size_of;
    match kind {
        Kind::Pose => size_of::<Pose>(),
        Kind::HandJoints => size_of::<HandJoints>(),
        Kind::Rgbd => size_of::<RgbdHeader>() + raw.len,
        Kind::PointCloud => size_of::<PointCloudHeader>() + raw.len * size_of::<ColoredPoint>(),
        Kind::RobotState => size_of::<RobotState>(),
        Kind::RobotCommand => size_of::<RobotCommand>(),
        Kind::ActionChunk => size_of::<ActionChunk>(),
        Kind::StreamSkew => size_of::<StreamSkew>(),
        Kind::CorrectionEvent => size_of::<CorrectionEvent>(),
        Kind::RetargetStatus => size_of::<RetargetStatus>(),
    }
}

/// The shared-memory layout of a kind: the size of its fixed part (the message, or a slice
/// message's header) and, for slice messages, of one element.
pub fn layout(kind: Kind) -> (usize, Option<usize>) {
    use core::mem::size_of;
    match kind {
        Kind::Pose => (size_of::<Pose>(), None),
        Kind::HandJoints => (size_of::<HandJoints>(), None),
        Kind::Rgbd => (size_of::<RgbdHeader>(), Some(size_of::<u8>())),
        Kind::PointCloud => (
            size_of::<PointCloudHeader>(),
            Some(size_of::<ColoredPoint>()),
        ),
        Kind::RobotState => (size_of::<RobotState>(), None),
        Kind::RobotCommand => (size_of::<RobotCommand>(), None),
        Kind::ActionChunk => (size_of::<ActionChunk>(), None),
        Kind::StreamSkew => (size_of::<StreamSkew>(), None),
        Kind::CorrectionEvent => (size_of::<CorrectionEvent>(), None),
        Kind::RetargetStatus => (size_of::<RetargetStatus>(), None),
    }
}

/// The bytes of a held sample as they lie in shared memory: its fixed part (header included) and
/// its slice elements (empty for fixed messages).
///
/// # Safety
/// `raw` must be a sample held by an input port opened with [`port_kind`]`(kind)`, and it must
/// stay held while the returned slices are used.
pub unsafe fn bytes_of<'a>(kind: Kind, raw: &RawSample) -> (&'a [u8], &'a [u8]) {
    let (fixed, element) = layout(kind);
    // SAFETY: the caller guarantees a live sample of this kind: `fixed` bytes at `raw.fixed`,
    // `raw.len` elements at `raw.elements`. Every schema type is `Plain` (no padding holes that
    // matter to a byte copy: they are zeroed at loan).
    unsafe {
        let f = std::slice::from_raw_parts(raw.fixed, fixed);
        let e = match element {
            Some(size) if raw.len > 0 => std::slice::from_raw_parts(raw.elements, raw.len * size),
            _ => &[],
        };
        (f, e)
    }
}

/// Why bytes are not a sample of a kind.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    /// A fixed message of the wrong size.
    #[error("{got} bytes, a `{type_name}` is {want}")]
    FixedSize {
        /// The type.
        type_name: String,
        /// Bytes received.
        got: usize,
        /// Its size.
        want: usize,
    },
    /// A slice message shorter than its header, or with a partial element.
    #[error(
        "{got} bytes is not a `{type_name}` (a {header}-byte header and whole {element}-byte elements)"
    )]
    SliceSize {
        /// The type.
        type_name: String,
        /// Bytes received.
        got: usize,
        /// Its header's size.
        header: usize,
        /// One element's size.
        element: usize,
    },
}

/// Splits the bytes of one sample of `kind` (its fixed part followed by its elements, as
/// [`bytes_of`] gives them) into the two parts, checking the sizes.
pub fn split_bytes(kind: Kind, bytes: &[u8]) -> Result<(&[u8], &[u8]), LayoutError> {
    let (fixed, element) = layout(kind);
    match element {
        None if bytes.len() == fixed => Ok((bytes, &[])),
        None => Err(LayoutError::FixedSize {
            type_name: kind.type_name(),
            got: bytes.len(),
            want: fixed,
        }),
        Some(e) if bytes.len() >= fixed && (bytes.len() - fixed).is_multiple_of(e) => {
            Ok(bytes.split_at(fixed))
        }
        Some(e) => Err(LayoutError::SliceSize {
            type_name: kind.type_name(),
            got: bytes.len(),
            header: fixed,
            element: e,
        }),
    }
}

/// Publishes a sample of `kind` given as its bytes ([`split_bytes`]) on `port` (opened with
/// [`port_kind`] of `kind`). `stamp` may change the header before the send (a bridge maps the
/// stamps to this host's clock).
pub fn publish_bytes(
    port: &mut dyn OutputPort,
    kind: Kind,
    fixed: &[u8],
    elements: &[u8],
    stamp: &mut dyn FnMut(&mut dexflow_schemas::Header),
) -> Result<(), SendFailure> {
    let (size, element) = layout(kind);
    if fixed.len() != size {
        return Err(SendFailure::Transport);
    }
    let count = element.map_or(1, |e| elements.len() / e.max(1));
    port.send(
        count,
        &mut |p, e, n| {
            // SAFETY: the port loaned the fixed part (`size` bytes) at `p` and `n` >= `count`
            // elements at `e`; every schema type is `Plain`, so any bytes are a valid value.
            unsafe {
                core::ptr::copy_nonoverlapping(fixed.as_ptr(), p, size);
                if let Some(es) = element
                    && !elements.is_empty()
                {
                    core::ptr::copy_nonoverlapping(
                        elements.as_ptr(),
                        e,
                        elements.len().min(n * es),
                    );
                }
            }
        },
        stamp,
    )
}

/// Applies `f` to every clock stamp of a sample of `kind` given as its fixed part's bytes
/// ([`split_bytes`]): the header's capture, origin and publish stamps, and the stamps some
/// messages carry besides (an RGB-D frame's depth exposure, an action chunk's observation
/// steps). A bridge maps another host's stamps to this host's clock with it. Zero ("not set")
/// is passed to `f` too; `f` keeps it zero.
pub fn map_stamps(kind: Kind, fixed: &mut [u8], f: &dyn Fn(u64) -> u64) {
    fn edit<T: Copy>(fixed: &mut [u8], g: impl FnOnce(&mut T)) {
        if fixed.len() != core::mem::size_of::<T>() {
            return;
        }
        // SAFETY: `fixed` holds exactly one `T` (size checked); schema types are `Plain`, so
        // any bytes are a valid value; unaligned reads and writes because a byte buffer need
        // not be aligned for `T`.
        unsafe {
            let p = fixed.as_mut_ptr() as *mut T;
            let mut v = p.read_unaligned();
            g(&mut v);
            p.write_unaligned(v);
        }
    }
    fn header(h: &mut dexflow_schemas::Header, f: &dyn Fn(u64) -> u64) {
        h.capture_ns = f(h.capture_ns);
        h.origin_ns = f(h.origin_ns);
        h.publish_ns = f(h.publish_ns);
    }
    match kind {
        Kind::Pose => edit::<Pose>(fixed, |m| header(&mut m.header, f)),
        Kind::HandJoints => edit::<HandJoints>(fixed, |m| header(&mut m.header, f)),
        Kind::Rgbd => edit::<RgbdHeader>(fixed, |m| {
            header(&mut m.header, f);
            m.depth_capture_ns = f(m.depth_capture_ns);
        }),
        Kind::PointCloud => edit::<PointCloudHeader>(fixed, |m| header(&mut m.header, f)),
        Kind::RobotState => edit::<RobotState>(fixed, |m| header(&mut m.header, f)),
        Kind::RobotCommand => edit::<RobotCommand>(fixed, |m| header(&mut m.header, f)),
        Kind::ActionChunk => edit::<ActionChunk>(fixed, |m| {
            header(&mut m.header, f);
            for s in &mut m.observation_ns {
                *s = f(*s);
            }
        }),
        Kind::StreamSkew => edit::<StreamSkew>(fixed, |m| header(&mut m.header, f)),
        Kind::CorrectionEvent => edit::<CorrectionEvent>(fixed, |m| header(&mut m.header, f)),
        Kind::RetargetStatus => edit::<RetargetStatus>(fixed, |m| header(&mut m.header, f)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stamp_of_a_frame_and_a_chunk_is_mapped_and_nothing_else() {
        let mut h: RgbdHeader = dexflow_schemas::zeroed();
        h.header.seq = 7;
        h.header.capture_ns = 1_000;
        h.header.publish_ns = 3_000;
        h.depth_capture_ns = 2_000;
        h.width = 640;
        let mut bytes = unsafe {
            std::slice::from_raw_parts(
                &h as *const RgbdHeader as *const u8,
                core::mem::size_of::<RgbdHeader>(),
            )
        }
        .to_vec();
        let shift = |s: u64| if s == 0 { 0 } else { s - 500 };
        map_stamps(Kind::Rgbd, &mut bytes, &shift);
        let m: RgbdHeader = unsafe { (bytes.as_ptr() as *const RgbdHeader).read_unaligned() };
        assert_eq!(
            (m.header.capture_ns, m.header.origin_ns, m.header.publish_ns),
            (500, 0, 2_500)
        );
        assert_eq!(m.depth_capture_ns, 1_500);
        assert_eq!((m.header.seq, m.width), (7, 640));

        let mut c: ActionChunk = dexflow_schemas::zeroed();
        c.observation_ns = [1_000, 2_000, 0, 0];
        c.horizon = 20;
        let mut bytes = unsafe {
            std::slice::from_raw_parts(
                &c as *const ActionChunk as *const u8,
                core::mem::size_of::<ActionChunk>(),
            )
        }
        .to_vec();
        map_stamps(Kind::ActionChunk, &mut bytes, &shift);
        let m: ActionChunk = unsafe { (bytes.as_ptr() as *const ActionChunk).read_unaligned() };
        assert_eq!(m.observation_ns, [500, 1_500, 0, 0]);
        assert_eq!(m.horizon, 20);
        // A buffer of the wrong size is left alone.
        let mut short = vec![1u8; 3];
        map_stamps(Kind::Pose, &mut short, &shift);
        assert_eq!(short, [1, 1, 1]);
    }
}
