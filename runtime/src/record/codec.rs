//! dexflow samples <-> MCAP messages.
//!
//! Every stream maps to one or more MCAP channels with Foxglove's well-known protobuf schemas
//! where one fits, so recordings open in Foxglove and Rerun as they are:
//!
//! | dexflow type | channel(s) | schema |
//! |---|---|---|
//! | `Pose` | `<topic>`, and `<topic>/tf` for the frame tree | `foxglove.PoseInFrame`, `foxglove.FrameTransforms` |
//! | `HandJoints` | `<topic>` (21 joint poses) | `foxglove.PosesInFrame` |
//! | `RgbdFrame` | `<topic>/color`, `<topic>/depth`, `<topic>/calibration` | `foxglove.RawImage` (`rgb8`, `16UC1`), `foxglove.CameraCalibration` |
//! | `PointCloud` | `<topic>` (x, y, z, red, green, blue as float32) | `foxglove.PointCloud` |
//! | `RobotState`, `RobotCommand` | `<topic>` (arm and hand joints by name) | `foxglove.JointStates` |
//! | `ActionChunk`, `StreamSkew`, `CorrectionEvent`, `RetargetStatus` | `<topic>` | `dexflow.ActionChunk`, `dexflow.StreamSkew`, `dexflow.CorrectionEvent`, `dexflow.RetargetStatus` |
//!
//! The fields a Foxglove schema has no place for travel in an [`Extension`] after the Foxglove
//! message (see [`super::proto`]), so [`Decoder`] rebuilds every sample exactly
//! (every field `==`; proto3 writes -0.0 as the default +0.0). The MCAP
//! log time of a message is its capture stamp, the publish time its publish stamp, and the
//! sequence the low 32 bits of the sample's `seq` (the full one is in the extension).

use std::borrow::Cow;
use std::collections::HashMap;

use bytes::Bytes;
use foxglove::Encode;
use foxglove::messages as fx;
use prost::Message as _;

use dexflow_schemas::*;

use super::proto::{self, Extension, RgbdInfo};

/// The recordable message types.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kind {
    /// [`Pose`].
    Pose,
    /// [`HandJoints`].
    HandJoints,
    /// [`RgbdFrame`].
    Rgbd,
    /// [`PointCloud`].
    PointCloud,
    /// [`RobotState`].
    RobotState,
    /// [`RobotCommand`].
    RobotCommand,
    /// [`ActionChunk`].
    ActionChunk,
    /// [`StreamSkew`].
    StreamSkew,
    /// [`CorrectionEvent`].
    CorrectionEvent,
    /// [`RetargetStatus`].
    RetargetStatus,
}

impl Kind {
    /// Every kind.
    pub const ALL: [Kind; 10] = [
        Kind::Pose,
        Kind::HandJoints,
        Kind::Rgbd,
        Kind::PointCloud,
        Kind::RobotState,
        Kind::RobotCommand,
        Kind::ActionChunk,
        Kind::StreamSkew,
        Kind::CorrectionEvent,
        Kind::RetargetStatus,
    ];

    /// The runtime type name of the stream (what `dexflow topics` shows).
    pub fn type_name(self) -> String {
        match self {
            Kind::Pose => message_type_name::<Pose>(),
            Kind::HandJoints => message_type_name::<HandJoints>(),
            Kind::Rgbd => slice_message_type_name::<RgbdFrame>(),
            Kind::PointCloud => slice_message_type_name::<PointCloud>(),
            Kind::RobotState => message_type_name::<RobotState>(),
            Kind::RobotCommand => message_type_name::<RobotCommand>(),
            Kind::ActionChunk => message_type_name::<ActionChunk>(),
            Kind::StreamSkew => message_type_name::<StreamSkew>(),
            Kind::CorrectionEvent => message_type_name::<CorrectionEvent>(),
            Kind::RetargetStatus => message_type_name::<RetargetStatus>(),
        }
    }

    /// The kind of a runtime type name, if it can be recorded.
    pub fn of_type_name(name: &str) -> Option<Kind> {
        Kind::ALL.into_iter().find(|k| k.type_name() == name)
    }

    /// The channels of a stream recorded on `topic`.
    pub fn channels(self, topic: &str) -> Vec<ChannelDef> {
        let main = |schema| vec![ChannelDef::new(Role::Main, topic.to_owned(), schema)];
        match self {
            Kind::Pose => vec![
                ChannelDef::new(
                    Role::Main,
                    topic.to_owned(),
                    foxglove_schema::<fx::PoseInFrame>(),
                ),
                // Per stream, so every channel stays in time order (a resampler's poses lag the rig's).
                ChannelDef::new(
                    Role::Tf,
                    format!("{topic}/tf"),
                    foxglove_schema::<fx::FrameTransforms>(),
                ),
            ],
            Kind::HandJoints => main(foxglove_schema::<fx::PosesInFrame>()),
            Kind::Rgbd => vec![
                ChannelDef::new(
                    Role::Color,
                    format!("{topic}/color"),
                    foxglove_schema::<fx::RawImage>(),
                ),
                ChannelDef::new(
                    Role::Depth,
                    format!("{topic}/depth"),
                    foxglove_schema::<fx::RawImage>(),
                ),
                ChannelDef::new(
                    Role::Calibration,
                    format!("{topic}/calibration"),
                    foxglove_schema::<fx::CameraCalibration>(),
                ),
            ],
            Kind::PointCloud => main(foxglove_schema::<fx::PointCloud>()),
            Kind::RobotState | Kind::RobotCommand => main(foxglove_schema::<fx::JointStates>()),
            Kind::ActionChunk => main(dexflow_schema("dexflow.ActionChunk")),
            Kind::StreamSkew => main(dexflow_schema("dexflow.StreamSkew")),
            Kind::CorrectionEvent => main(dexflow_schema("dexflow.CorrectionEvent")),
            Kind::RetargetStatus => main(dexflow_schema("dexflow.RetargetStatus")),
        }
    }
}

/// What a channel of a stream carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// The stream itself.
    Main,
    /// An RGB-D frame's colour image.
    Color,
    /// An RGB-D frame's depth image.
    Depth,
    /// An RGB-D frame's intrinsics.
    Calibration,
    /// A pose as a transform of the graph's frame tree.
    Tf,
}

impl Role {
    /// The name kept in channel metadata (`dexflow.role`).
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Main => "main",
            Role::Color => "color",
            Role::Depth => "depth",
            Role::Calibration => "calibration",
            Role::Tf => "tf",
        }
    }
    /// The role of a `dexflow.role` value.
    pub fn parse(s: &str) -> Option<Role> {
        [
            Role::Main,
            Role::Color,
            Role::Depth,
            Role::Calibration,
            Role::Tf,
        ]
        .into_iter()
        .find(|r| r.as_str() == s)
    }
}

/// An MCAP schema.
#[derive(Debug, Clone, PartialEq)]
pub struct SchemaDef {
    /// `foxglove.PoseInFrame`, `dexflow.ActionChunk`, ...
    pub name: String,
    /// `protobuf`.
    pub encoding: &'static str,
    /// A serialized `FileDescriptorSet`.
    pub data: Cow<'static, [u8]>,
}

/// One MCAP channel of a stream.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelDef {
    /// What it carries.
    pub role: Role,
    /// Its topic.
    pub topic: String,
    /// Its schema.
    pub schema: SchemaDef,
}

impl ChannelDef {
    fn new(role: Role, topic: String, schema: SchemaDef) -> Self {
        Self {
            role,
            topic,
            schema,
        }
    }
}

fn foxglove_schema<T: Encode>() -> SchemaDef {
    let s = T::get_schema().expect("Foxglove's well-known types have schemas");
    SchemaDef {
        name: s.name,
        encoding: "protobuf",
        data: s.data,
    }
}

fn dexflow_schema(name: &str) -> SchemaDef {
    SchemaDef {
        name: name.to_owned(),
        encoding: "protobuf",
        data: Cow::Owned(proto::file_descriptor_set()),
    }
}

/// A sample taken out of shared memory.
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    /// A pose.
    Pose(Pose),
    /// A glove frame.
    HandJoints(Box<HandJoints>),
    /// An RGB-D frame: header and bytes (colour, then depth when it has depth).
    Rgbd(RgbdHeader, Vec<u8>),
    /// A point cloud: header and points.
    PointCloud(PointCloudHeader, Vec<ColoredPoint>),
    /// Robot state.
    RobotState(Box<RobotState>),
    /// Robot command.
    RobotCommand(Box<RobotCommand>),
    /// Action chunk.
    ActionChunk(Box<ActionChunk>),
    /// Stream skew.
    StreamSkew(Box<StreamSkew>),
    /// Correction event.
    CorrectionEvent(CorrectionEvent),
    /// Retargeting status.
    RetargetStatus(RetargetStatus),
}

impl Sample {
    /// Its kind.
    pub fn kind(&self) -> Kind {
        match self {
            Sample::Pose(_) => Kind::Pose,
            Sample::HandJoints(_) => Kind::HandJoints,
            Sample::Rgbd(..) => Kind::Rgbd,
            Sample::PointCloud(..) => Kind::PointCloud,
            Sample::RobotState(_) => Kind::RobotState,
            Sample::RobotCommand(_) => Kind::RobotCommand,
            Sample::ActionChunk(_) => Kind::ActionChunk,
            Sample::StreamSkew(_) => Kind::StreamSkew,
            Sample::CorrectionEvent(_) => Kind::CorrectionEvent,
            Sample::RetargetStatus(_) => Kind::RetargetStatus,
        }
    }

    /// Its header.
    pub fn header(&self) -> &Header {
        match self {
            Sample::Pose(m) => &m.header,
            Sample::HandJoints(m) => &m.header,
            Sample::Rgbd(h, _) => &h.header,
            Sample::PointCloud(h, _) => &h.header,
            Sample::RobotState(m) => &m.header,
            Sample::RobotCommand(m) => &m.header,
            Sample::ActionChunk(m) => &m.header,
            Sample::StreamSkew(m) => &m.header,
            Sample::CorrectionEvent(m) => &m.header,
            Sample::RetargetStatus(m) => &m.header,
        }
    }

    /// Its header, to change (replay re-stamps samples).
    pub fn header_mut(&mut self) -> &mut Header {
        match self {
            Sample::Pose(m) => &mut m.header,
            Sample::HandJoints(m) => &mut m.header,
            Sample::Rgbd(h, _) => &mut h.header,
            Sample::PointCloud(h, _) => &mut h.header,
            Sample::RobotState(m) => &mut m.header,
            Sample::RobotCommand(m) => &mut m.header,
            Sample::ActionChunk(m) => &mut m.header,
            Sample::StreamSkew(m) => &mut m.header,
            Sample::CorrectionEvent(m) => &mut m.header,
            Sample::RetargetStatus(m) => &mut m.header,
        }
    }

    /// Payload bytes it takes in memory (for queue bounds).
    pub fn size(&self) -> usize {
        match self {
            Sample::Rgbd(_, b) => b.len() + core::mem::size_of::<RgbdHeader>(),
            Sample::PointCloud(_, p) => {
                p.len() * core::mem::size_of::<ColoredPoint>()
                    + core::mem::size_of::<PointCloudHeader>()
            }
            Sample::ActionChunk(_) => core::mem::size_of::<ActionChunk>(),
            _ => 1024,
        }
    }
}

/// One encoded MCAP message of a sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    /// Which of the stream's channels.
    pub role: Role,
    /// MCAP log time: the capture stamp of what it holds.
    pub log_time: u64,
    /// MCAP publish time: the publish stamp.
    pub publish_time: u64,
    /// MCAP sequence: the low 32 bits of `seq`.
    pub sequence: u32,
    /// The protobuf bytes.
    pub data: Vec<u8>,
}

fn timestamp(ns: u64) -> Option<fx::Timestamp> {
    Some(fx::Timestamp::new(
        (ns / 1_000_000_000).min(u32::MAX as u64) as u32,
        (ns % 1_000_000_000) as u32,
    ))
}

fn header_of(h: &Header) -> proto::Header {
    proto::Header {
        seq: h.seq,
        capture_ns: h.capture_ns,
        origin_ns: h.origin_ns,
        publish_ns: h.publish_ns,
    }
}

fn header_from(h: Option<proto::Header>) -> Result<Header, DecodeError> {
    let h = h.ok_or(DecodeError::Missing(
        "the dexflow header (extension field 1000)",
    ))?;
    Ok(Header {
        seq: h.seq,
        capture_ns: h.capture_ns,
        origin_ns: h.origin_ns,
        publish_ns: h.publish_ns,
    })
}

fn vec3(p: [f64; 3]) -> Option<fx::Vector3> {
    Some(fx::Vector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    })
}

fn quat(q: [f64; 4]) -> Option<fx::Quaternion> {
    Some(fx::Quaternion {
        x: q[0],
        y: q[1],
        z: q[2],
        w: q[3],
    })
}

fn pose(p: [f64; 3], q: [f64; 4]) -> Option<fx::Pose> {
    Some(fx::Pose {
        position: vec3(p),
        orientation: quat(q),
    })
}

fn unpose(p: &Option<fx::Pose>) -> ([f64; 3], [f64; 4]) {
    let v = p.as_ref().and_then(|p| p.position).unwrap_or_default();
    let q = p.as_ref().and_then(|p| p.orientation).unwrap_or_default();
    ([v.x, v.y, v.z], [q.x, q.y, q.z, q.w])
}

/// A Foxglove message followed by its extension.
fn with_extension(m: &impl prost::Message, ext: &Extension) -> Vec<u8> {
    let mut out = Vec::with_capacity(m.encoded_len() + ext.encoded_len());
    m.encode(&mut out).expect("a Vec grows");
    ext.encode(&mut out).expect("a Vec grows");
    out
}

fn ext(h: &Header, type_name: String) -> Extension {
    Extension {
        header: Some(header_of(h)),
        type_name,
        ..Default::default()
    }
}

fn encoded(role: Role, log_time: u64, h: &Header, data: Vec<u8>) -> Encoded {
    Encoded {
        role,
        log_time,
        publish_time: h.publish_ns,
        sequence: h.seq as u32,
        data,
    }
}

const ARM: [&str; 2] = ["left_arm", "right_arm"];
const HAND: [&str; 2] = ["left_hand", "right_hand"];

/// Joint names of a robot state or command: `left_arm_joint1..7`, `right_arm_joint1..7`,
/// `left_hand_joint0..15`, `right_hand_joint0..15` (LEAP motor ids).
pub fn joint_names() -> Vec<String> {
    let mut v = Vec::new();
    for a in ARM {
        v.extend((1..=ARM_JOINTS).map(|j| format!("{a}_joint{j}")));
    }
    for h in HAND {
        v.extend((0..LEAP_JOINTS).map(|j| format!("{h}_joint{j}")));
    }
    v
}

fn joint_states(h: &Header, positions: &[f64], velocities: Option<&[f64]>) -> fx::JointStates {
    fx::JointStates {
        timestamp: timestamp(h.capture_ns),
        joints: joint_names()
            .into_iter()
            .enumerate()
            .map(|(i, name)| fx::JointState {
                name,
                position: Some(positions[i]),
                velocity: velocities.and_then(|v| v.get(i).copied()),
                ..Default::default()
            })
            .collect(),
    }
}

/// Encodes one sample into its MCAP messages.
pub fn encode(sample: &Sample, out: &mut Vec<Encoded>) {
    let ty = sample.kind().type_name();
    match sample {
        Sample::Pose(p) => {
            let h = &p.header;
            let m = fx::PoseInFrame {
                timestamp: timestamp(h.capture_ns),
                frame_id: p.frame_id.as_str().to_owned(),
                pose: pose(p.position, p.orientation),
            };
            let e = Extension {
                child_frame_id: p.child_frame_id.as_str().to_owned(),
                ..ext(h, ty)
            };
            out.push(encoded(Role::Main, h.capture_ns, h, with_extension(&m, &e)));
            let tf = fx::FrameTransforms {
                transforms: vec![fx::FrameTransform {
                    timestamp: timestamp(h.capture_ns),
                    parent_frame_id: p.frame_id.as_str().to_owned(),
                    child_frame_id: p.child_frame_id.as_str().to_owned(),
                    translation: vec3(p.position),
                    rotation: quat(p.orientation),
                }],
            };
            out.push(encoded(Role::Tf, h.capture_ns, h, tf.encode_to_vec()));
        }
        Sample::HandJoints(j) => {
            let h = &j.header;
            let f = |x: [f32; 3]| x.map(f64::from);
            let m = fx::PosesInFrame {
                timestamp: timestamp(h.capture_ns),
                frame_id: j.frame_id.as_str().to_owned(),
                poses: (0..HAND_JOINTS)
                    .map(|i| {
                        let q = j.orientations[i].map(f64::from);
                        pose(f(j.positions[i]), q).expect("some")
                    })
                    .collect(),
            };
            let e = Extension {
                side: j.side,
                reserved: vec![j.reserved],
                ..ext(h, ty)
            };
            out.push(encoded(Role::Main, h.capture_ns, h, with_extension(&m, &e)));
        }
        Sample::Rgbd(r, bytes) => {
            let h = &r.header;
            let k = &r.intrinsics;
            let (w, hgt) = (r.width, r.height);
            let colour_len = r.color_len().min(bytes.len());
            let frame_id = r.frame_id.as_str().to_owned();
            let colour = fx::RawImage {
                timestamp: timestamp(h.capture_ns),
                frame_id: frame_id.clone(),
                width: w,
                height: hgt,
                encoding: "rgb8".to_owned(),
                step: w * 3,
                data: Bytes::copy_from_slice(&bytes[..colour_len]),
            };
            let e = Extension {
                reserved: vec![r.reserved],
                rgbd: Some(RgbdInfo {
                    color_encoding: r.color_encoding,
                    depth_encoding: r.depth_encoding,
                    has_depth: r.has_depth,
                    reserved: 0,
                    depth_capture_ns: r.depth_capture_ns,
                    depth_scale_m: r.depth_scale_m,
                    fx: k.fx,
                    fy: k.fy,
                    cx: k.cx,
                    cy: k.cy,
                }),
                ..ext(h, ty.clone())
            };
            out.push(encoded(
                Role::Color,
                h.capture_ns,
                h,
                with_extension(&colour, &e),
            ));
            if r.has_depth == 1 {
                let depth = fx::RawImage {
                    timestamp: timestamp(r.depth_capture_ns),
                    frame_id: frame_id.clone(),
                    width: w,
                    height: hgt,
                    encoding: "16UC1".to_owned(),
                    step: w * 2,
                    data: Bytes::copy_from_slice(&bytes[colour_len..]),
                };
                let e = ext(h, ty);
                out.push(encoded(
                    Role::Depth,
                    r.depth_capture_ns,
                    h,
                    with_extension(&depth, &e),
                ));
            }
            let calibration = fx::CameraCalibration {
                timestamp: timestamp(h.capture_ns),
                frame_id,
                width: w,
                height: hgt,
                distortion_model: "plumb_bob".to_owned(),
                d: vec![0.0; 5],
                k: vec![k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
                r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: vec![
                    k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
                ],
            };
            out.push(encoded(
                Role::Calibration,
                h.capture_ns,
                h,
                calibration.encode_to_vec(),
            ));
        }
        Sample::PointCloud(c, points) => {
            let h = &c.header;
            let field = |name: &str, i: u32| fx::PackedElementField {
                name: name.to_owned(),
                offset: 4 * i,
                r#type: fx::packed_element_field::NumericType::Float32 as i32,
            };
            let mut data = Vec::with_capacity(points.len() * 24);
            for p in points {
                for v in p.xyz.iter().chain(&p.rgb) {
                    data.extend_from_slice(&v.to_le_bytes());
                }
            }
            let m = fx::PointCloud {
                timestamp: timestamp(h.capture_ns),
                frame_id: c.frame_id.as_str().to_owned(),
                pose: pose([0.0; 3], [0.0, 0.0, 0.0, 1.0]),
                point_stride: 24,
                fields: ["x", "y", "z", "red", "green", "blue"]
                    .iter()
                    .enumerate()
                    .map(|(i, n)| field(n, i as u32))
                    .collect(),
                data: Bytes::from(data),
            };
            let e = Extension {
                count: c.count,
                reserved: vec![c.reserved],
                ..ext(h, ty)
            };
            out.push(encoded(Role::Main, h.capture_ns, h, with_extension(&m, &e)));
        }
        Sample::RobotState(s) => {
            let h = &s.header;
            let mut pos = Vec::new();
            let mut vel = Vec::new();
            let mut ee = Vec::new();
            for a in &s.arms {
                pos.extend_from_slice(&a.joints);
                vel.extend_from_slice(&a.joint_velocities);
                ee.extend_from_slice(&a.ee_position);
                ee.extend_from_slice(&a.ee_orientation);
            }
            for hand in &s.hands {
                pos.extend_from_slice(hand);
            }
            let m = joint_states(h, &pos, Some(&vel));
            let e = Extension { ee, ..ext(h, ty) };
            out.push(encoded(Role::Main, h.capture_ns, h, with_extension(&m, &e)));
        }
        Sample::RobotCommand(c) => {
            let h = &c.header;
            let mut pos = Vec::new();
            let mut ee = Vec::new();
            let mut flags = Vec::new();
            let mut reserved = vec![c.reserved];
            for a in &c.arms {
                pos.extend_from_slice(&a.joints);
                ee.extend_from_slice(&a.ee_position);
                ee.extend_from_slice(&a.ee_orientation);
                flags.push(a.use_joints);
                reserved.push(a.reserved);
            }
            for hand in &c.hands {
                pos.extend_from_slice(hand);
            }
            let m = joint_states(h, &pos, None);
            let e = Extension {
                ee,
                flags,
                reserved,
                mode: c.mode,
                ..ext(h, ty)
            };
            out.push(encoded(Role::Main, h.capture_ns, h, with_extension(&m, &e)));
        }
        Sample::ActionChunk(a) => {
            let h = &a.header;
            let m = proto::ActionChunk {
                header: Some(header_of(h)),
                horizon: a.horizon,
                execute: a.execute,
                observation_ns: a.observation_ns.to_vec(),
                action_dim: ACTION_DIM as u32,
                actions: a.actions.iter().flatten().copied().collect(),
            };
            out.push(encoded(Role::Main, h.capture_ns, h, m.encode_to_vec()));
        }
        Sample::StreamSkew(s) => {
            let h = &s.header;
            let m = proto::StreamSkew {
                header: Some(header_of(h)),
                count: s.count,
                missing: s.missing,
                spread_ns: s.spread_ns,
                names: s.names.iter().map(|n| n.as_str().to_owned()).collect(),
                offset_ns: s.offset_ns.to_vec(),
            };
            out.push(encoded(Role::Main, h.capture_ns, h, m.encode_to_vec()));
        }
        Sample::CorrectionEvent(c) => {
            let h = &c.header;
            let m = proto::CorrectionEvent {
                header: Some(header_of(h)),
                kind: c.kind,
                targets: c.targets,
                source: c.source.as_str().to_owned(),
                note: c.note.as_str().to_owned(),
                type_name: Kind::CorrectionEvent.type_name(),
            };
            out.push(encoded(Role::Main, h.capture_ns, h, m.encode_to_vec()));
        }
        Sample::RetargetStatus(s) => {
            let h = &s.header;
            // Floats as packed `repeated float`: written as their bits, so NaN (with its payload)
            // and -0.0 come back exactly.
            let m = proto::RetargetStatus {
                header: Some(header_of(h)),
                fingertip_error_mm: s.fingertip_error_mm.iter().flatten().copied().collect(),
                arm_position_error_mm: s.arm_position_error_mm.to_vec(),
                arm_orientation_error_deg: s.arm_orientation_error_deg.to_vec(),
                hand_flags: s.hand_flags.to_vec(),
                arm_flags: s.arm_flags.to_vec(),
                hand_iterations: s.hand_iterations.to_vec(),
                arm_iterations: s.arm_iterations.to_vec(),
                solve_us: s.solve_us,
                reserved: s.reserved,
                type_name: Kind::RetargetStatus.type_name(),
            };
            out.push(encoded(Role::Main, h.capture_ns, h, m.encode_to_vec()));
        }
    }
}

/// A message that cannot be turned back into a sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Not valid protobuf for its schema.
    #[error("not a valid {schema} message: {why}")]
    Protobuf {
        /// The schema.
        schema: &'static str,
        /// prost's error.
        why: String,
    },
    /// A field dexflow needs is absent.
    #[error("{0} is missing")]
    Missing(&'static str),
    /// A field has a value that does not fit the sample.
    #[error("{0}")]
    Invalid(String),
}

fn parse<M: prost::Message + Default>(schema: &'static str, data: &[u8]) -> Result<M, DecodeError> {
    M::decode(data).map_err(|e| DecodeError::Protobuf {
        schema,
        why: e.to_string(),
    })
}

fn array<const N: usize, T: Copy + Default>(v: &[T], what: &str) -> Result<[T; N], DecodeError> {
    if v.len() != N {
        return Err(DecodeError::Invalid(format!(
            "{what} has {} values, expected {N}",
            v.len()
        )));
    }
    let mut a = [T::default(); N];
    a.copy_from_slice(v);
    Ok(a)
}

fn joints_of(m: &fx::JointStates) -> Result<(Vec<f64>, Vec<f64>), DecodeError> {
    let names = joint_names();
    if m.joints.len() != names.len() {
        return Err(DecodeError::Invalid(format!(
            "{} joints, expected {}",
            m.joints.len(),
            names.len()
        )));
    }
    let mut pos = Vec::new();
    let mut vel = Vec::new();
    for (j, n) in m.joints.iter().zip(&names) {
        if &j.name != n {
            return Err(DecodeError::Invalid(format!(
                "joint `{}` where `{n}` was expected",
                j.name
            )));
        }
        pos.push(j.position.unwrap_or(f64::NAN));
        vel.push(j.velocity.unwrap_or(0.0));
    }
    Ok((pos, vel))
}

/// Rebuilds the samples of one stream from its MCAP messages, in file order. An RGB-D frame
/// with depth is complete when both its colour and its depth message (same `seq`) were seen.
#[derive(Debug)]
pub struct Decoder {
    kind: Kind,
    colour: HashMap<u64, (RgbdHeader, Vec<u8>)>,
    depth: HashMap<u64, Vec<u8>>,
}

/// Frames waiting for their other half beyond this are dropped (a recording cut between the
/// two messages of a frame).
const MAX_PENDING: usize = 8;

impl Decoder {
    /// A decoder for a stream of `kind`.
    pub fn new(kind: Kind) -> Self {
        Self {
            kind,
            colour: HashMap::new(),
            depth: HashMap::new(),
        }
    }

    /// Takes the next message of one of the stream's channels; returns the sample it completes.
    pub fn push(&mut self, role: Role, data: &[u8]) -> Result<Option<Sample>, DecodeError> {
        match (self.kind, role) {
            (_, Role::Tf | Role::Calibration) => Ok(None),
            (Kind::Pose, Role::Main) => {
                let m: fx::PoseInFrame = parse("foxglove.PoseInFrame", data)?;
                let e = self.extension(data)?;
                let (position, orientation) = unpose(&m.pose);
                Ok(Some(Sample::Pose(Pose {
                    header: header_from(e.header)?,
                    frame_id: FrameName::new(&m.frame_id),
                    child_frame_id: FrameName::new(&e.child_frame_id),
                    position,
                    orientation,
                })))
            }
            (Kind::HandJoints, Role::Main) => {
                let m: fx::PosesInFrame = parse("foxglove.PosesInFrame", data)?;
                let e = self.extension(data)?;
                if m.poses.len() != HAND_JOINTS {
                    return Err(DecodeError::Invalid(format!(
                        "{} joint poses, expected {HAND_JOINTS}",
                        m.poses.len()
                    )));
                }
                let mut j = HandJoints {
                    header: header_from(e.header)?,
                    frame_id: FrameName::new(&m.frame_id),
                    side: e.side,
                    reserved: e.reserved.first().copied().unwrap_or(0),
                    positions: [[0.0; 3]; HAND_JOINTS],
                    orientations: [[0.0; 4]; HAND_JOINTS],
                };
                for (i, p) in m.poses.iter().enumerate() {
                    let (v, q) = unpose(&Some(*p));
                    j.positions[i] = v.map(|x| x as f32);
                    j.orientations[i] = q.map(|x| x as f32);
                }
                Ok(Some(Sample::HandJoints(Box::new(j))))
            }
            (Kind::Rgbd, Role::Color) => {
                let m: fx::RawImage = parse("foxglove.RawImage", data)?;
                let e = self.extension(data)?;
                let info = e
                    .rgbd
                    .ok_or(DecodeError::Missing("the RGB-D fields (extension 1005)"))?;
                let r = RgbdHeader {
                    header: header_from(e.header)?,
                    frame_id: FrameName::new(&m.frame_id),
                    width: m.width,
                    height: m.height,
                    color_encoding: info.color_encoding,
                    depth_encoding: info.depth_encoding,
                    has_depth: info.has_depth,
                    reserved: e.reserved.first().copied().unwrap_or(0),
                    depth_capture_ns: info.depth_capture_ns,
                    depth_scale_m: info.depth_scale_m,
                    intrinsics: Intrinsics {
                        fx: info.fx,
                        fy: info.fy,
                        cx: info.cx,
                        cy: info.cy,
                    },
                };
                // In u64 and checked: a bogus size must not overflow (w * h * 3 can exceed u64::MAX).
                let pixels = u64::from(m.width) * u64::from(m.height);
                if pixels.checked_mul(3) != Some(m.data.len() as u64) {
                    return Err(DecodeError::Invalid(format!(
                        "colour image of {} bytes for {}x{} rgb8",
                        m.data.len(),
                        r.width,
                        r.height
                    )));
                }
                let mut bytes = Vec::with_capacity(r.color_len() + r.depth_len());
                bytes.extend_from_slice(&m.data);
                if r.has_depth != 1 {
                    return Ok(Some(Sample::Rgbd(r, bytes)));
                }
                let seq = r.header.seq;
                if let Some(d) = self.depth.remove(&seq) {
                    return self.join(r, bytes, d).map(Some);
                }
                self.colour.insert(seq, (r, bytes));
                self.trim();
                Ok(None)
            }
            (Kind::Rgbd, Role::Depth) => {
                let m: fx::RawImage = parse("foxglove.RawImage", data)?;
                let e = self.extension(data)?;
                let seq = header_from(e.header)?.seq;
                let d = m.data.to_vec();
                if let Some((r, bytes)) = self.colour.remove(&seq) {
                    return self.join(r, bytes, d).map(Some);
                }
                self.depth.insert(seq, d);
                self.trim();
                Ok(None)
            }
            (Kind::PointCloud, Role::Main) => {
                let m: fx::PointCloud = parse("foxglove.PointCloud", data)?;
                let e = self.extension(data)?;
                if m.point_stride != 24 || !m.data.len().is_multiple_of(24) {
                    return Err(DecodeError::Invalid(format!(
                        "points of stride {} in {} bytes, expected dexflow's 24-byte points",
                        m.point_stride,
                        m.data.len()
                    )));
                }
                let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                let points = m
                    .data
                    .chunks_exact(24)
                    .map(|p| ColoredPoint {
                        xyz: [f(&p[0..]), f(&p[4..]), f(&p[8..])],
                        rgb: [f(&p[12..]), f(&p[16..]), f(&p[20..])],
                    })
                    .collect();
                Ok(Some(Sample::PointCloud(
                    PointCloudHeader {
                        header: header_from(e.header)?,
                        frame_id: FrameName::new(&m.frame_id),
                        count: e.count,
                        reserved: e.reserved.first().copied().unwrap_or(0),
                    },
                    points,
                )))
            }
            (Kind::RobotState, Role::Main) => {
                let m: fx::JointStates = parse("foxglove.JointStates", data)?;
                let e = self.extension(data)?;
                let (pos, vel) = joints_of(&m)?;
                let ee: [f64; 14] = array(&e.ee, "end-effector poses")?;
                let n = ARM_JOINTS;
                let arm = |i: usize| -> Result<ArmState, DecodeError> {
                    Ok(ArmState {
                        joints: array(&pos[i * n..(i + 1) * n], "arm joints")?,
                        joint_velocities: array(&vel[i * n..(i + 1) * n], "arm velocities")?,
                        ee_position: array(&ee[i * 7..i * 7 + 3], "ee position")?,
                        ee_orientation: array(&ee[i * 7 + 3..i * 7 + 7], "ee orientation")?,
                    })
                };
                let hands = 2 * n;
                Ok(Some(Sample::RobotState(Box::new(RobotState {
                    header: header_from(e.header)?,
                    arms: [arm(0)?, arm(1)?],
                    hands: [
                        array(&pos[hands..hands + LEAP_JOINTS], "hand joints")?,
                        array(&pos[hands + LEAP_JOINTS..], "hand joints")?,
                    ],
                }))))
            }
            (Kind::RobotCommand, Role::Main) => {
                let m: fx::JointStates = parse("foxglove.JointStates", data)?;
                let e = self.extension(data)?;
                let (pos, _) = joints_of(&m)?;
                let ee: [f64; 14] = array(&e.ee, "end-effector targets")?;
                let flags: [u32; 2] = array(&e.flags, "use_joints flags")?;
                let reserved: [u32; 3] = array(&e.reserved, "reserved words")?;
                let n = ARM_JOINTS;
                let arm = |i: usize| -> Result<ArmTarget, DecodeError> {
                    Ok(ArmTarget {
                        ee_position: array(&ee[i * 7..i * 7 + 3], "ee position")?,
                        ee_orientation: array(&ee[i * 7 + 3..i * 7 + 7], "ee orientation")?,
                        joints: array(&pos[i * n..(i + 1) * n], "arm joints")?,
                        use_joints: flags[i],
                        reserved: reserved[i + 1],
                    })
                };
                let hands = 2 * n;
                Ok(Some(Sample::RobotCommand(Box::new(RobotCommand {
                    header: header_from(e.header)?,
                    mode: e.mode,
                    reserved: reserved[0],
                    arms: [arm(0)?, arm(1)?],
                    hands: [
                        array(&pos[hands..hands + LEAP_JOINTS], "hand joints")?,
                        array(&pos[hands + LEAP_JOINTS..], "hand joints")?,
                    ],
                }))))
            }
            (Kind::ActionChunk, Role::Main) => {
                let m: proto::ActionChunk = parse("dexflow.ActionChunk", data)?;
                if m.action_dim as usize != ACTION_DIM
                    || m.actions.len() != ACTION_DIM * MAX_ACTION_HORIZON
                {
                    return Err(DecodeError::Invalid(format!(
                        "{} actions of dimension {}, expected {MAX_ACTION_HORIZON} x {ACTION_DIM}",
                        m.actions.len(),
                        m.action_dim
                    )));
                }
                let mut a = Box::new(zeroed::<ActionChunk>());
                a.header = header_from(m.header)?;
                a.horizon = m.horizon;
                a.execute = m.execute;
                a.observation_ns = array(&m.observation_ns, "observation stamps")?;
                for (row, chunk) in a.actions.iter_mut().zip(m.actions.chunks_exact(ACTION_DIM)) {
                    row.copy_from_slice(chunk);
                }
                Ok(Some(Sample::ActionChunk(a)))
            }
            (Kind::StreamSkew, Role::Main) => {
                let m: proto::StreamSkew = parse("dexflow.StreamSkew", data)?;
                let names: [String; MAX_SKEW_STREAMS] =
                    m.names.clone().try_into().map_err(|_| {
                        DecodeError::Invalid(format!(
                            "{} stream names, expected {MAX_SKEW_STREAMS}",
                            m.names.len()
                        ))
                    })?;
                Ok(Some(Sample::StreamSkew(Box::new(StreamSkew {
                    header: header_from(m.header)?,
                    count: m.count,
                    missing: m.missing,
                    spread_ns: m.spread_ns,
                    names: names.map(|n| FrameName::new(&n)),
                    offset_ns: array(&m.offset_ns, "stream offsets")?,
                }))))
            }
            (Kind::CorrectionEvent, Role::Main) => {
                let m: proto::CorrectionEvent = parse("dexflow.CorrectionEvent", data)?;
                let want = self.kind.type_name();
                if m.type_name != want {
                    return Err(DecodeError::Invalid(format!(
                        "type name `{}` where `{want}` was expected (a message cut short, or one of another stream)",
                        m.type_name
                    )));
                }
                Ok(Some(Sample::CorrectionEvent(CorrectionEvent {
                    header: header_from(m.header)?,
                    kind: m.kind,
                    targets: m.targets,
                    source: FrameName::new(&m.source),
                    note: FrameName::new(&m.note),
                })))
            }
            (Kind::RetargetStatus, Role::Main) => {
                let m: proto::RetargetStatus = parse("dexflow.RetargetStatus", data)?;
                let want = self.kind.type_name();
                if m.type_name != want {
                    return Err(DecodeError::Invalid(format!(
                        "type name `{}` where `{want}` was expected (a message cut short, or one of another stream)",
                        m.type_name
                    )));
                }
                let tips: [f32; 8] = array(&m.fingertip_error_mm, "fingertip errors")?;
                Ok(Some(Sample::RetargetStatus(RetargetStatus {
                    header: header_from(m.header)?,
                    fingertip_error_mm: [
                        array(&tips[..4], "fingertip errors")?,
                        array(&tips[4..], "fingertip errors")?,
                    ],
                    arm_position_error_mm: array(&m.arm_position_error_mm, "arm position errors")?,
                    arm_orientation_error_deg: array(
                        &m.arm_orientation_error_deg,
                        "arm orientation errors",
                    )?,
                    hand_flags: array(&m.hand_flags, "hand flags")?,
                    arm_flags: array(&m.arm_flags, "arm flags")?,
                    hand_iterations: array(&m.hand_iterations, "hand iterations")?,
                    arm_iterations: array(&m.arm_iterations, "arm iterations")?,
                    solve_us: m.solve_us,
                    reserved: m.reserved,
                })))
            }
            (k, r) => Err(DecodeError::Invalid(format!(
                "a {k:?} stream has no `{}` channel",
                r.as_str()
            ))),
        }
    }

    /// The extension of a message on this stream: it has the header, and this stream's type
    /// name (encoded last, so a message cut short lacks it; a message of another stream has
    /// another).
    fn extension(&self, data: &[u8]) -> Result<Extension, DecodeError> {
        let e: Extension = parse("dexflow.Extension", data)?;
        if e.header.is_none() {
            return Err(DecodeError::Missing("the dexflow sample header"));
        }
        let want = self.kind.type_name();
        if e.type_name != want {
            return Err(DecodeError::Invalid(format!(
                "type name `{}` where `{want}` was expected (a message cut short, or one of another stream)",
                e.type_name
            )));
        }
        Ok(e)
    }

    fn join(
        &self,
        r: RgbdHeader,
        mut bytes: Vec<u8>,
        depth: Vec<u8>,
    ) -> Result<Sample, DecodeError> {
        if depth.len() != r.depth_len() {
            return Err(DecodeError::Invalid(format!(
                "depth image of {} bytes for {}x{} 16UC1",
                depth.len(),
                r.width,
                r.height
            )));
        }
        bytes.extend_from_slice(&depth);
        Ok(Sample::Rgbd(r, bytes))
    }

    fn trim(&mut self) {
        // Keep the newest halves: drop the lowest sequence numbers.
        while self.colour.len() > MAX_PENDING {
            let Some(k) = self.colour.keys().copied().min() else {
                break;
            };
            self.colour.remove(&k);
        }
        while self.depth.len() > MAX_PENDING {
            let Some(k) = self.depth.keys().copied().min() else {
                break;
            };
            self.depth.remove(&k);
        }
    }

    /// Frames left waiting for their other half (a recording cut between the two).
    pub fn pending(&self) -> usize {
        self.colour.len() + self.depth.len()
    }
}
