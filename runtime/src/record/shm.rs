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
