//! Checks applied where samples enter an operator: NaN or infinite values, quaternions far from
//! unit length, capture stamps that go backwards, frames of the wrong size. A rejected sample is
//! counted under its reason (`dexflow top` shows the counts) and never reaches the operator's
//! logic, so nothing downstream sees it.

use dexflow_runtime::operator::{Ctx, InitError, PortDecl, RejectReason};
use dexflow_schemas::{COLOR_RGB8, DEPTH_U16_MM, HandJoints, Pose, RgbdHeader, RobotState};

/// A quaternion whose norm differs from 1 by more than this is rejected; within it, it is
/// renormalised.
pub const QUATERNION_TOLERANCE: f64 = 0.05;

/// The reject reasons shared by the checks.
#[derive(Debug, Clone, Copy)]
pub struct Reasons {
    /// A NaN or infinite value.
    pub non_finite: RejectReason,
    /// A quaternion norm outside `1 ± QUATERNION_TOLERANCE`.
    pub quaternion_not_unit: RejectReason,
    /// A capture stamp older than the previous accepted one of the same stream.
    pub stamp_backwards: RejectReason,
    /// A frame whose size or encoding does not match the stream's.
    pub wrong_frame_size: RejectReason,
    /// A field that must be one of a few values has another (a hand's side).
    pub invalid_field: RejectReason,
}

impl Reasons {
    /// Declares the reasons (once per operator; every stream check shares them).
    pub fn declare(ports: &mut PortDecl) -> Self {
        Self {
            non_finite: ports.reject_reason("non_finite"),
            quaternion_not_unit: ports.reject_reason("quaternion_not_unit"),
            stamp_backwards: ports.reject_reason("stamp_backwards"),
            wrong_frame_size: ports.reject_reason("wrong_frame_size"),
            invalid_field: ports.reject_reason("invalid_field"),
        }
    }
}

/// Why a sample was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    /// NaN or infinity.
    NonFinite,
    /// Quaternion far from unit length.
    QuaternionNotUnit,
    /// Capture stamp went backwards.
    StampBackwards,
    /// Size or encoding mismatch.
    WrongFrameSize,
    /// A field outside its allowed values.
    InvalidField,
}

impl Reasons {
    fn of(&self, f: Fault) -> RejectReason {
        match f {
            Fault::NonFinite => self.non_finite,
            Fault::QuaternionNotUnit => self.quaternion_not_unit,
            Fault::StampBackwards => self.stamp_backwards,
            Fault::WrongFrameSize => self.wrong_frame_size,
            Fault::InvalidField => self.invalid_field,
        }
    }
}

/// Normalises a quaternion (x, y, z, w) that is close to unit length.
pub fn unit_quaternion(q: [f64; 4]) -> Result<[f64; 4], Fault> {
    if q.iter().any(|v| !v.is_finite()) {
        return Err(Fault::NonFinite);
    }
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (n - 1.0).abs() > QUATERNION_TOLERANCE {
        return Err(Fault::QuaternionNotUnit);
    }
    Ok(q.map(|v| v / n))
}

/// Checks a pose, returning it with its quaternion renormalised.
pub fn pose(p: &Pose) -> Result<Pose, Fault> {
    if p.position.iter().any(|v| !v.is_finite()) {
        return Err(Fault::NonFinite);
    }
    let mut q = *p;
    q.orientation = unit_quaternion(p.orientation)?;
    Ok(q)
}

/// Checks a glove frame, returning it with its quaternions renormalised.
pub fn hand(h: &HandJoints) -> Result<HandJoints, Fault> {
    if h.side > 1 {
        return Err(Fault::InvalidField);
    }
    if h.positions.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Fault::NonFinite);
    }
    let mut out = *h;
    for (dst, src) in out.orientations.iter_mut().zip(&h.orientations) {
        let q = unit_quaternion(src.map(f64::from))?;
        *dst = q.map(|v| v as f32);
    }
    Ok(out)
}

/// Checks config durations: each `(field, value)` must be a positive, finite number of ms; the
/// first that is not is the error, naming its field.
pub fn positive_ms(fields: &[(&str, f64)]) -> Result<(), InitError> {
    match fields.iter().find(|(_, v)| !(v.is_finite() && *v > 0.0)) {
        Some((field, _)) => Err(InitError::config(field, "must be a positive number of ms")),
        None => Ok(()),
    }
}

/// Checks a robot state (finite joints, velocities and poses; unit quaternions), returning it
/// with its quaternions renormalised.
pub fn robot_state(s: &RobotState) -> Result<RobotState, Fault> {
    let mut out = *s;
    for arm in &mut out.arms {
        if arm
            .joints
            .iter()
            .chain(&arm.joint_velocities)
            .chain(&arm.ee_position)
            .any(|v| !v.is_finite())
        {
            return Err(Fault::NonFinite);
        }
        arm.ee_orientation = unit_quaternion(arm.ee_orientation)?;
    }
    if out.hands.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Fault::NonFinite);
    }
    Ok(out)
}

/// Checks an RGB-D frame's header against its byte length and the stream's expected size
/// (`None`: any size).
pub fn rgbd(h: &RgbdHeader, len: usize, expected: Option<(u32, u32)>) -> Result<(), Fault> {
    if expected.is_some_and(|(w, ht)| (w, ht) != (h.width, h.height)) {
        return Err(Fault::WrongFrameSize);
    }
    if h.color_encoding != COLOR_RGB8
        || (h.has_depth == 1 && h.depth_encoding != DEPTH_U16_MM)
        || h.has_depth > 1
        || h.width == 0
        || h.height == 0
        || len < h.color_len() + h.depth_len()
    {
        return Err(Fault::WrongFrameSize);
    }
    let k = &h.intrinsics;
    if ![k.fx, k.fy, k.cx, k.cy, h.depth_scale_m]
        .iter()
        .all(|v| v.is_finite())
    {
        return Err(Fault::NonFinite);
    }
    Ok(())
}

/// The per-stream state of the checks: the last accepted capture stamp.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stream {
    last_capture_ns: u64,
}

impl Stream {
    /// Accepts `capture_ns` if it does not go backwards.
    pub fn in_order(&mut self, capture_ns: u64) -> Result<(), Fault> {
        if capture_ns < self.last_capture_ns {
            return Err(Fault::StampBackwards);
        }
        self.last_capture_ns = capture_ns;
        Ok(())
    }

    /// [`pose`] plus the stamp order; a rejection is counted in `ctx`.
    pub fn pose(&mut self, ctx: &Ctx<'_>, r: &Reasons, p: &Pose) -> Option<Pose> {
        let checked = pose(p).and_then(|q| self.in_order(p.header.capture_ns).map(|()| q));
        checked.map_err(|f| ctx.reject(r.of(f))).ok()
    }

    /// [`hand`] plus the stamp order; a rejection is counted in `ctx`.
    pub fn hand(&mut self, ctx: &Ctx<'_>, r: &Reasons, h: &HandJoints) -> Option<HandJoints> {
        let checked = hand(h).and_then(|q| self.in_order(h.header.capture_ns).map(|()| q));
        checked.map_err(|f| ctx.reject(r.of(f))).ok()
    }

    /// [`robot_state`] plus the stamp order; a rejection is counted in `ctx`.
    pub fn robot_state(
        &mut self,
        ctx: &Ctx<'_>,
        r: &Reasons,
        s: &RobotState,
    ) -> Option<RobotState> {
        let checked = robot_state(s).and_then(|q| self.in_order(s.header.capture_ns).map(|()| q));
        checked.map_err(|f| ctx.reject(r.of(f))).ok()
    }

    /// [`rgbd`] plus the stamp order; a rejection is counted in `ctx`.
    pub fn rgbd(
        &mut self,
        ctx: &Ctx<'_>,
        r: &Reasons,
        h: &RgbdHeader,
        len: usize,
        expected: Option<(u32, u32)>,
    ) -> bool {
        let checked = rgbd(h, len, expected).and_then(|()| self.in_order(h.header.capture_ns));
        checked.map_err(|f| ctx.reject(r.of(f))).is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexflow_schemas::Message;

    #[test]
    fn poses_with_nan_or_far_from_unit_quaternions_are_rejected() {
        let mut p = Pose::zeroed();
        p.orientation = [0.0, 0.0, 0.0, 1.02];
        let ok = pose(&p).unwrap();
        assert!((ok.orientation[3] - 1.0).abs() < 1e-12, "renormalised");
        p.orientation = [0.0, 0.0, 0.0, 1.2];
        assert_eq!(pose(&p), Err(Fault::QuaternionNotUnit));
        p.orientation = [0.0, 0.0, 0.0, 1.0];
        p.position[1] = f64::NAN;
        assert_eq!(pose(&p), Err(Fault::NonFinite));
        p.position[1] = 0.0;
        p.orientation[0] = f64::INFINITY;
        assert_eq!(pose(&p), Err(Fault::NonFinite));
    }

    #[test]
    fn stamps_must_not_go_backwards() {
        let mut s = Stream::default();
        assert!(s.in_order(10).is_ok());
        assert!(s.in_order(10).is_ok(), "equal stamps are not backwards");
        assert_eq!(s.in_order(9), Err(Fault::StampBackwards));
        assert!(
            s.in_order(11).is_ok(),
            "a rejected stamp does not move the reference"
        );
    }

    #[test]
    fn hands_and_frames_are_checked() {
        let mut h = HandJoints::zeroed();
        for q in &mut h.orientations {
            *q = [0.0, 0.0, 0.0, 1.0];
        }
        assert!(hand(&h).is_ok());
        h.side = 2;
        assert_eq!(hand(&h), Err(Fault::InvalidField));
        h.side = 0;
        h.positions[20][2] = f32::NAN;
        assert_eq!(hand(&h), Err(Fault::NonFinite));

        let mut f = RgbdHeader {
            width: 4,
            height: 2,
            color_encoding: COLOR_RGB8,
            ..Default::default()
        };
        assert!(rgbd(&f, 24, Some((4, 2))).is_ok());
        assert_eq!(rgbd(&f, 23, Some((4, 2))), Err(Fault::WrongFrameSize));
        assert_eq!(rgbd(&f, 24, Some((8, 2))), Err(Fault::WrongFrameSize));
        f.has_depth = 1;
        f.depth_encoding = DEPTH_U16_MM;
        assert_eq!(
            rgbd(&f, 24, None),
            Err(Fault::WrongFrameSize),
            "depth bytes missing"
        );
        assert!(rgbd(&f, 40, None).is_ok());
    }
}
