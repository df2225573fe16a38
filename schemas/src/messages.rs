//! The DexCap message types.

use crate::{FrameName, Header, Message, Plain, SliceMessage, Stamped, ZeroCopySend};

macro_rules! stamped {
    ($($t:ty),* $(,)?) => {$(
        impl Stamped for $t {
            fn header(&self) -> &Header { &self.header }
            fn header_mut(&mut self) -> &mut Header { &mut self.header }
        }
        // SAFETY: every field of these types is an integer, a float, or an array/struct of them.
        unsafe impl Plain for $t {}
    )*};
}

/// A 6-DoF pose of `child_frame_id` in `frame_id` (a T265 chest or wrist pose, an end effector).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.Pose.v1")]
pub struct Pose {
    /// Sample header.
    pub header: Header,
    /// The frame the pose is expressed in (`world`).
    pub frame_id: FrameName,
    /// The frame whose pose this is (`chest`, `left_wrist`, ...).
    pub child_frame_id: FrameName,
    /// Position, metres.
    pub position: [f64; 3],
    /// Orientation as a unit quaternion x, y, z, w.
    pub orientation: [f64; 4],
}

/// Number of joints per hand in the glove stream.
pub const HAND_JOINTS: usize = 21;
/// Glove joint indices of the fingertips: thumb, index, middle, ring, little.
pub const FINGERTIP_JOINTS: [usize; 5] = [4, 8, 12, 16, 20];

/// Which hand.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The left hand or arm.
    Left = 0,
    /// The right hand or arm.
    Right = 1,
}

/// One glove frame: 21 joints (wrist, then thumb, index, middle, ring, little, each proximal,
/// medial, distal, tip), positions and orientations in `frame_id`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.HandJoints.v1")]
pub struct HandJoints {
    /// Sample header.
    pub header: Header,
    /// Frame of the joint positions (right-handed, metres).
    pub frame_id: FrameName,
    /// [`Side`] as a number: 0 left, 1 right.
    pub side: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Joint positions, metres.
    pub positions: [[f32; 3]; HAND_JOINTS],
    /// Joint orientations, unit quaternions x, y, z, w.
    pub orientations: [[f32; 4]; HAND_JOINTS],
}

/// Pinhole intrinsics of a camera, pixels.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dexflow.Intrinsics.v1")]
pub struct Intrinsics {
    /// Focal length x.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}
unsafe impl Plain for Intrinsics {}

/// Colour encoding: 8-bit RGB, row major, no padding.
pub const COLOR_RGB8: u32 = 1;
/// Depth encoding: uint16 millimetres, row major (0 = no measurement).
pub const DEPTH_U16_MM: u32 = 1;

/// The fixed part of an RGB-D frame. The slice holds the colour image (`height * width * 3`
/// bytes) followed, when `has_depth` is 1, by the aligned depth image (`height * width * 2`
/// bytes, little-endian u16). The L515 delivers depth at 30 fps against colour at 60 fps, so every
/// other frame carries no depth.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dexflow.RgbdHeader.v1")]
pub struct RgbdHeader {
    /// Sample header; `capture_ns` is the colour exposure.
    pub header: Header,
    /// Camera optical frame.
    pub frame_id: FrameName,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// [`COLOR_RGB8`].
    pub color_encoding: u32,
    /// [`DEPTH_U16_MM`].
    pub depth_encoding: u32,
    /// 1 when the slice carries a depth image after the colour image.
    pub has_depth: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Capture stamp of the depth image (it may differ from the colour one).
    pub depth_capture_ns: u64,
    /// Metres per depth unit (0.001 for millimetres).
    pub depth_scale_m: f64,
    /// Colour intrinsics (depth is aligned to colour).
    pub intrinsics: Intrinsics,
}

impl RgbdHeader {
    /// Bytes of the colour image.
    pub fn color_len(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }
    /// Bytes of the depth image, 0 without depth.
    pub fn depth_len(&self) -> usize {
        if self.has_depth == 1 {
            self.width as usize * self.height as usize * 2
        } else {
            0
        }
    }
    /// Slice length needed for a frame of this size with depth.
    pub fn max_len(width: u32, height: u32) -> usize {
        width as usize * height as usize * 5
    }
}

/// An RGB-D frame: [`RgbdHeader`] + bytes.
#[derive(Debug)]
pub enum RgbdFrame {}
impl SliceMessage for RgbdFrame {
    type Header = RgbdHeader;
    type Element = u8;
}

/// One coloured point, world frame: xyz metres, rgb in [0, 1] (the 6 floats of DexCap's clouds).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dexflow.ColoredPoint.v1")]
pub struct ColoredPoint {
    /// Position, metres.
    pub xyz: [f32; 3],
    /// Colour, each channel in [0, 1].
    pub rgb: [f32; 3],
}
unsafe impl Plain for ColoredPoint {}

/// The fixed part of a point cloud; the slice holds `count` [`ColoredPoint`]s.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dexflow.PointCloudHeader.v1")]
pub struct PointCloudHeader {
    /// Sample header.
    pub header: Header,
    /// Frame of the points.
    pub frame_id: FrameName,
    /// Number of valid points in the slice.
    pub count: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// A coloured point cloud: [`PointCloudHeader`] + points.
#[derive(Debug)]
pub enum PointCloud {}
impl SliceMessage for PointCloud {
    type Header = PointCloudHeader;
    type Element = ColoredPoint;
}

/// Joints of one Franka Panda arm.
pub const ARM_JOINTS: usize = 7;
/// Joints of one LEAP hand (motor ids 0..15).
pub const LEAP_JOINTS: usize = 16;

/// State of one arm: joints and the end-effector pose in the robot's world frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dexflow.ArmState.v1")]
pub struct ArmState {
    /// Joint positions, rad.
    pub joints: [f64; ARM_JOINTS],
    /// Joint velocities, rad/s.
    pub joint_velocities: [f64; ARM_JOINTS],
    /// End-effector position, metres.
    pub ee_position: [f64; 3],
    /// End-effector orientation x, y, z, w.
    pub ee_orientation: [f64; 4],
}
unsafe impl Plain for ArmState {}

/// State of the bimanual robot: two Franka arms, two LEAP hands (index 0 left, 1 right).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.RobotState.v1")]
pub struct RobotState {
    /// Sample header.
    pub header: Header,
    /// Arms, left then right.
    pub arms: [ArmState; 2],
    /// LEAP hand joint positions, rad (sim convention), left then right.
    pub hands: [[f64; LEAP_JOINTS]; 2],
}

/// What a [`RobotCommand`] asks for.
pub mod command_mode {
    /// Track the targets.
    pub const TRACK: u32 = 0;
    /// Hold: stop within limits and stay (safe hold).
    pub const HOLD: u32 = 1;
}

/// A target for one arm.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("dexflow.ArmTarget.v1")]
pub struct ArmTarget {
    /// End-effector position target, metres.
    pub ee_position: [f64; 3],
    /// End-effector orientation target x, y, z, w.
    pub ee_orientation: [f64; 4],
    /// Joint targets, rad (used when `use_joints` is 1).
    pub joints: [f64; ARM_JOINTS],
    /// 1: follow `joints`; 0: follow the end-effector pose.
    pub use_joints: u32,
    /// Reserved, zero.
    pub reserved: u32,
}
unsafe impl Plain for ArmTarget {}

/// A command to the bimanual robot.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.RobotCommand.v1")]
pub struct RobotCommand {
    /// Sample header.
    pub header: Header,
    /// [`command_mode`].
    pub mode: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Arm targets, left then right.
    pub arms: [ArmTarget; 2],
    /// LEAP hand joint targets, rad, left then right.
    pub hands: [[f64; LEAP_JOINTS]; 2],
}

/// Bits of [`RetargetStatus::hand_flags`].
pub mod retarget_hand_flags {
    /// A fingertip target was NaN or infinite; that finger held its previous joints.
    pub const INVALID_TARGET: u32 = 1;
    /// A fingertip ended farther than 5 mm from its target (out of reach, or blocked by a joint
    /// limit or another finger).
    pub const UNREACHED: u32 = 2;
    /// The QP solver failed in some iteration (that step was skipped).
    pub const SOLVER_FAILED: u32 = 4;
    /// Fingers were held apart by the self-collision constraints below their minimum distance.
    pub const COLLISION: u32 = 8;
}

/// Bits of [`RetargetStatus::arm_flags`].
pub mod retarget_arm_flags {
    /// The wrist target was out of the arm's reach: the best-effort pose is published.
    pub const UNREACHABLE: u32 = 1;
    /// The arm is at or near a singular configuration.
    pub const SINGULAR: u32 = 2;
    /// The wrist target was NaN or infinite: the arm holds its last joints.
    pub const INVALID_TARGET: u32 = 4;
}

/// What the retargeting IK achieved in one step: remaining errors and flags per hand and arm.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.RetargetStatus.v1")]
pub struct RetargetStatus {
    /// Sample header (origin: the oldest human sample the step used).
    pub header: Header,
    /// Remaining fingertip errors, mm, [left, right] x [index, middle, ring, thumb]; NaN where the
    /// target was invalid.
    pub fingertip_error_mm: [[f32; 4]; 2],
    /// Remaining flange position error, mm, left then right.
    pub arm_position_error_mm: [f32; 2],
    /// Remaining flange orientation error, degrees, left then right.
    pub arm_orientation_error_deg: [f32; 2],
    /// [`retarget_hand_flags`], left then right.
    pub hand_flags: [u32; 2],
    /// [`retarget_arm_flags`], left then right.
    pub arm_flags: [u32; 2],
    /// Hand IK iterations this step, left then right.
    pub hand_iterations: [u32; 2],
    /// Arm IK iterations this step, left then right.
    pub arm_iterations: [u32; 2],
    /// Wall time of the whole solve, microseconds.
    pub solve_us: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// Values per action step: 2 wrist positions (6) + 2 quaternions (8) + 2 x 16 finger joints.
pub const ACTION_DIM: usize = 46;
/// Largest prediction horizon an [`ActionChunk`] holds.
pub const MAX_ACTION_HORIZON: usize = 32;

/// A chunk of absolute action targets predicted by the policy.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.ActionChunk.v1")]
pub struct ActionChunk {
    /// Sample header; `origin_ns` is the oldest observation stamp of the query.
    pub header: Header,
    /// Steps in use (prediction horizon, e.g. 20).
    pub horizon: u32,
    /// Steps meant to be executed (action horizon, e.g. 10).
    pub execute: u32,
    /// Capture stamps of the observation steps the query used (oldest first).
    pub observation_ns: [u64; 4],
    /// Actions, `horizon` rows used.
    pub actions: [[f32; ACTION_DIM]; MAX_ACTION_HORIZON],
}

stamped!(
    Pose,
    HandJoints,
    RgbdHeader,
    PointCloudHeader,
    RobotState,
    RobotCommand,
    RetargetStatus,
    ActionChunk
);

impl Message for Pose {}
impl Message for HandJoints {}
impl Message for RobotState {}
impl Message for RobotCommand {}
impl Message for RetargetStatus {}
impl Message for ActionChunk {}

/// Most streams a [`StreamSkew`] reports.
pub const MAX_SKEW_STREAMS: usize = 8;

/// How far, at one resampling grid time, each stream's samples were from it: the skew between
/// streams that a resampler measures (`offset_ns[i]` = capture time of the nearest sample used
/// for stream `i` minus the grid time; `i64::MIN` when the stream had no sample near it).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.StreamSkew.v1")]
pub struct StreamSkew {
    /// Sample header; `capture_ns` is the grid time.
    pub header: Header,
    /// Streams in use.
    pub count: u32,
    /// Streams with no sample near the grid time.
    pub missing: u32,
    /// Largest minus smallest offset among the streams present, ns.
    pub spread_ns: i64,
    /// Stream names (output port names).
    pub names: [FrameName; MAX_SKEW_STREAMS],
    /// Offsets, ns.
    pub offset_ns: [i64; MAX_SKEW_STREAMS],
}

stamped!(StreamSkew);
impl Message for StreamSkew {}

/// Kinds of [`CorrectionEvent`].
pub mod correction_kind {
    /// The human takes over (from here on the commands are the human's).
    pub const START: u32 = 1;
    /// The human hands back to the policy.
    pub const END: u32 = 2;
    /// A mark without a change of control (an annotation).
    pub const MARK: u32 = 3;
}

/// What a correction takes over, as bits of [`CorrectionEvent::targets`].
pub mod correction_target {
    /// The left arm.
    pub const LEFT_ARM: u32 = 1;
    /// The right arm.
    pub const RIGHT_ARM: u32 = 2;
    /// The left hand.
    pub const LEFT_HAND: u32 = 4;
    /// The right hand.
    pub const RIGHT_HAND: u32 = 8;
}

/// Human-in-the-loop correction: the human takes over from the policy, hands back, or marks a
/// moment; recorded so the corrected segments can be told apart in the data.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("dexflow.CorrectionEvent.v1")]
pub struct CorrectionEvent {
    /// Sample header (`capture_ns`: when the human acted).
    pub header: Header,
    /// [`correction_kind`].
    pub kind: u32,
    /// [`correction_target`] bits.
    pub targets: u32,
    /// Who or what raised it (`pedal`, `keyboard`, an operator's name).
    pub source: FrameName,
    /// A short free-text note.
    pub note: FrameName,
}

stamped!(CorrectionEvent);
impl Message for CorrectionEvent {}
