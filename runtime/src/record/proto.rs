//! dexflow's own protobuf messages, for the streams no Foxglove schema fits, and the extension
//! fields that ride along with Foxglove messages.
//!
//! The messages are declared twice, kept in step by a test: as prost structs here (encoding,
//! decoding), and as a descriptor ([`file_descriptor_set`]) that goes into every MCAP file as the
//! schema data of `dexflow.*` channels. `schemas/proto/dexflow.proto` is generated from the
//! descriptor (`dexflow schema proto --write schemas/proto/dexflow.proto`); a drift test fails
//! when it is stale.
//!
//! **Extension fields.** A message on a Foxglove channel (`foxglove.PoseInFrame`, ...) is the
//! Foxglove message followed by a [`Extension`]: the dexflow fields Foxglove's schema has no
//! place for (the full sample header, the child frame, reserved words, ...), at field numbers
//! 1000 and up, which no Foxglove schema uses. Protobuf readers skip fields they do not know, so
//! viewers see the Foxglove message; dexflow decodes both parts and rebuilds the sample exactly.

use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

/// The sample header of every dexflow message.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Header {
    /// Per-publisher sequence number.
    #[prost(uint64, tag = "1")]
    pub seq: u64,
    /// When the data was true (CLOCK_MONOTONIC ns).
    #[prost(uint64, tag = "2")]
    pub capture_ns: u64,
    /// Capture stamp of the oldest input it derives from.
    #[prost(uint64, tag = "3")]
    pub origin_ns: u64,
    /// When it was published.
    #[prost(uint64, tag = "4")]
    pub publish_ns: u64,
}

/// The RGB-D header fields that `foxglove.RawImage` has no place for.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct RgbdInfo {
    /// dexflow colour encoding.
    #[prost(uint32, tag = "1")]
    pub color_encoding: u32,
    /// dexflow depth encoding.
    #[prost(uint32, tag = "2")]
    pub depth_encoding: u32,
    /// 1 when the frame has a depth image (on the `depth` channel, same `seq`).
    #[prost(uint32, tag = "3")]
    pub has_depth: u32,
    /// Reserved word.
    #[prost(uint32, tag = "4")]
    pub reserved: u32,
    /// Capture stamp of the depth image.
    #[prost(uint64, tag = "5")]
    pub depth_capture_ns: u64,
    /// Metres per depth unit.
    #[prost(double, tag = "6")]
    pub depth_scale_m: f64,
    /// Focal length x, pixels.
    #[prost(double, tag = "7")]
    pub fx: f64,
    /// Focal length y, pixels.
    #[prost(double, tag = "8")]
    pub fy: f64,
    /// Principal point x, pixels.
    #[prost(double, tag = "9")]
    pub cx: f64,
    /// Principal point y, pixels.
    #[prost(double, tag = "10")]
    pub cy: f64,
}

/// The dexflow fields appended to a Foxglove message (field numbers 1000 and up).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Extension {
    /// The sample header.
    #[prost(message, optional, tag = "1000")]
    pub header: Option<Header>,
    /// The runtime type name of the sample (`dexflow.Pose.v1`, ...). The highest field number, so
    /// it is encoded last: the decoder requires it, so a message cut short anywhere is refused.
    /// New fields take numbers below it.
    #[prost(string, tag = "1999")]
    pub type_name: String,
    /// Pose: the child frame.
    #[prost(string, tag = "1002")]
    pub child_frame_id: String,
    /// HandJoints: the side (0 left, 1 right).
    #[prost(uint32, tag = "1003")]
    pub side: u32,
    /// Reserved words of the sample, in field order.
    #[prost(uint32, repeated, tag = "1004")]
    pub reserved: Vec<u32>,
    /// RGB-D: the rest of the header.
    #[prost(message, optional, tag = "1005")]
    pub rgbd: Option<RgbdInfo>,
    /// Point cloud: the number of valid points.
    #[prost(uint32, tag = "1006")]
    pub count: u32,
    /// Robot state / command: end-effector poses, per arm position xyz then quaternion xyzw.
    #[prost(double, repeated, tag = "1007")]
    pub ee: Vec<f64>,
    /// Robot command: the command mode.
    #[prost(uint32, tag = "1008")]
    pub mode: u32,
    /// Robot command: per arm `use_joints`.
    #[prost(uint32, repeated, tag = "1009")]
    pub flags: Vec<u32>,
}

/// An action chunk of the policy: `horizon` steps of `action_dim` values.
#[derive(Clone, PartialEq, prost::Message)]
pub struct ActionChunk {
    /// The sample header.
    #[prost(message, optional, tag = "1")]
    pub header: Option<Header>,
    /// Valid steps.
    #[prost(uint32, tag = "2")]
    pub horizon: u32,
    /// Steps meant to be executed before the next query.
    #[prost(uint32, tag = "3")]
    pub execute: u32,
    /// Capture stamps of the observations the chunk was computed from.
    #[prost(uint64, repeated, tag = "4")]
    pub observation_ns: Vec<u64>,
    /// Values per step.
    #[prost(uint32, tag = "5")]
    pub action_dim: u32,
    /// All steps of the chunk (valid or not), row major: step, then value.
    #[prost(float, repeated, tag = "6")]
    pub actions: Vec<f32>,
}

/// The time offsets between the streams of one resampling tick.
#[derive(Clone, PartialEq, prost::Message)]
pub struct StreamSkew {
    /// The sample header (capture = the grid time).
    #[prost(message, optional, tag = "1")]
    pub header: Option<Header>,
    /// Streams described.
    #[prost(uint32, tag = "2")]
    pub count: u32,
    /// Streams with no sample near the grid time.
    #[prost(uint32, tag = "3")]
    pub missing: u32,
    /// Largest minus smallest offset, ns.
    #[prost(sint64, tag = "4")]
    pub spread_ns: i64,
    /// Stream names (all slots).
    #[prost(string, repeated, tag = "5")]
    pub names: Vec<String>,
    /// Offset of each stream's sample from the grid time, ns (i64::MIN: missing).
    #[prost(sint64, repeated, tag = "6")]
    pub offset_ns: Vec<i64>,
}

/// A human-in-the-loop correction event.
#[derive(Clone, PartialEq, prost::Message)]
pub struct CorrectionEvent {
    /// The sample header (capture = when the human acted).
    #[prost(message, optional, tag = "1")]
    pub header: Option<Header>,
    /// 1 start (the human takes over), 2 end (hands back), 3 mark.
    #[prost(uint32, tag = "2")]
    pub kind: u32,
    /// Bits: 1 left arm, 2 right arm, 4 left hand, 8 right hand.
    #[prost(uint32, tag = "3")]
    pub targets: u32,
    /// Who or what raised it.
    #[prost(string, tag = "4")]
    pub source: String,
    /// A short note.
    #[prost(string, tag = "5")]
    pub note: String,
    /// The runtime type name (`dexflow.CorrectionEvent.v1`). The highest field number, so it is
    /// encoded last: the decoder requires it, so a message cut short anywhere, or one of another
    /// stream, is refused. New fields take numbers below it.
    #[prost(string, tag = "15")]
    pub type_name: String,
}

/// What the retargeting IK achieved in one step.
#[derive(Clone, PartialEq, prost::Message)]
pub struct RetargetStatus {
    /// The sample header (origin = the oldest human sample the step used).
    #[prost(message, optional, tag = "1")]
    pub header: Option<Header>,
    /// Remaining fingertip errors, mm, row major: left then right, each index, middle, ring,
    /// thumb (8 values; NaN where the target was invalid).
    #[prost(float, repeated, tag = "2")]
    pub fingertip_error_mm: Vec<f32>,
    /// Remaining flange position error, mm, left then right.
    #[prost(float, repeated, tag = "3")]
    pub arm_position_error_mm: Vec<f32>,
    /// Remaining flange orientation error, degrees, left then right.
    #[prost(float, repeated, tag = "4")]
    pub arm_orientation_error_deg: Vec<f32>,
    /// Hand flag bits, left then right: 1 invalid target, 2 unreached, 4 solver failed,
    /// 8 collision.
    #[prost(uint32, repeated, tag = "5")]
    pub hand_flags: Vec<u32>,
    /// Arm flag bits, left then right: 1 unreachable, 2 singular, 4 invalid target.
    #[prost(uint32, repeated, tag = "6")]
    pub arm_flags: Vec<u32>,
    /// Hand IK iterations, left then right.
    #[prost(uint32, repeated, tag = "7")]
    pub hand_iterations: Vec<u32>,
    /// Arm IK iterations, left then right.
    #[prost(uint32, repeated, tag = "8")]
    pub arm_iterations: Vec<u32>,
    /// Wall time of the whole solve, microseconds.
    #[prost(uint32, tag = "9")]
    pub solve_us: u32,
    /// Reserved word.
    #[prost(uint32, tag = "10")]
    pub reserved: u32,
    /// The runtime type name (`dexflow.RetargetStatus.v1`). The highest field number, so it is
    /// encoded last: the decoder requires it, so a message cut short anywhere, or one of another
    /// stream, is refused. New fields take numbers below it.
    #[prost(string, tag = "15")]
    pub type_name: String,
}

fn field(
    name: &str,
    number: i32,
    ty: Type,
    label: Label,
    type_name: Option<&str>,
) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.to_owned()),
        number: Some(number),
        label: Some(label as i32),
        r#type: Some(ty as i32),
        type_name: type_name.map(|t| format!(".dexflow.{t}")),
        json_name: Some(json_name(name)),
        ..Default::default()
    }
}

fn json_name(name: &str) -> String {
    let mut out = String::new();
    let mut upper = false;
    for c in name.chars() {
        if c == '_' {
            upper = true;
        } else if upper {
            out.extend(c.to_uppercase());
            upper = false;
        } else {
            out.push(c);
        }
    }
    out
}

fn message(name: &str, fields: Vec<FieldDescriptorProto>) -> DescriptorProto {
    DescriptorProto {
        name: Some(name.to_owned()),
        field: fields,
        ..Default::default()
    }
}

/// The descriptor of `dexflow.proto`: every message above, as MCAP schema data.
pub fn file_descriptor() -> FileDescriptorProto {
    use Label::{Optional as O, Repeated as R};
    let msg = |n: &str, num, t: &'static str| field(n, num, Type::Message, O, Some(t));
    FileDescriptorProto {
        name: Some("dexflow.proto".to_owned()),
        package: Some("dexflow".to_owned()),
        syntax: Some("proto3".to_owned()),
        message_type: vec![
            message(
                "Header",
                vec![
                    field("seq", 1, Type::Uint64, O, None),
                    field("capture_ns", 2, Type::Uint64, O, None),
                    field("origin_ns", 3, Type::Uint64, O, None),
                    field("publish_ns", 4, Type::Uint64, O, None),
                ],
            ),
            message(
                "RgbdInfo",
                vec![
                    field("color_encoding", 1, Type::Uint32, O, None),
                    field("depth_encoding", 2, Type::Uint32, O, None),
                    field("has_depth", 3, Type::Uint32, O, None),
                    field("reserved", 4, Type::Uint32, O, None),
                    field("depth_capture_ns", 5, Type::Uint64, O, None),
                    field("depth_scale_m", 6, Type::Double, O, None),
                    field("fx", 7, Type::Double, O, None),
                    field("fy", 8, Type::Double, O, None),
                    field("cx", 9, Type::Double, O, None),
                    field("cy", 10, Type::Double, O, None),
                ],
            ),
            message(
                "Extension",
                vec![
                    msg("header", 1000, "Header"),
                    field("type_name", 1999, Type::String, O, None),
                    field("child_frame_id", 1002, Type::String, O, None),
                    field("side", 1003, Type::Uint32, O, None),
                    field("reserved", 1004, Type::Uint32, R, None),
                    msg("rgbd", 1005, "RgbdInfo"),
                    field("count", 1006, Type::Uint32, O, None),
                    field("ee", 1007, Type::Double, R, None),
                    field("mode", 1008, Type::Uint32, O, None),
                    field("flags", 1009, Type::Uint32, R, None),
                ],
            ),
            message(
                "ActionChunk",
                vec![
                    msg("header", 1, "Header"),
                    field("horizon", 2, Type::Uint32, O, None),
                    field("execute", 3, Type::Uint32, O, None),
                    field("observation_ns", 4, Type::Uint64, R, None),
                    field("action_dim", 5, Type::Uint32, O, None),
                    field("actions", 6, Type::Float, R, None),
                ],
            ),
            message(
                "StreamSkew",
                vec![
                    msg("header", 1, "Header"),
                    field("count", 2, Type::Uint32, O, None),
                    field("missing", 3, Type::Uint32, O, None),
                    field("spread_ns", 4, Type::Sint64, O, None),
                    field("names", 5, Type::String, R, None),
                    field("offset_ns", 6, Type::Sint64, R, None),
                ],
            ),
            message(
                "CorrectionEvent",
                vec![
                    msg("header", 1, "Header"),
                    field("kind", 2, Type::Uint32, O, None),
                    field("targets", 3, Type::Uint32, O, None),
                    field("source", 4, Type::String, O, None),
                    field("note", 5, Type::String, O, None),
                    field("type_name", 15, Type::String, O, None),
                ],
            ),
            message(
                "RetargetStatus",
                vec![
                    msg("header", 1, "Header"),
                    field("fingertip_error_mm", 2, Type::Float, R, None),
                    field("arm_position_error_mm", 3, Type::Float, R, None),
                    field("arm_orientation_error_deg", 4, Type::Float, R, None),
                    field("hand_flags", 5, Type::Uint32, R, None),
                    field("arm_flags", 6, Type::Uint32, R, None),
                    field("hand_iterations", 7, Type::Uint32, R, None),
                    field("arm_iterations", 8, Type::Uint32, R, None),
                    field("solve_us", 9, Type::Uint32, O, None),
                    field("reserved", 10, Type::Uint32, O, None),
                    field("type_name", 15, Type::String, O, None),
                ],
            ),
        ],
        ..Default::default()
    }
}

/// The schema data of a `dexflow.*` channel: a serialized `FileDescriptorSet` of `dexflow.proto`.
pub fn file_descriptor_set() -> Vec<u8> {
    prost::Message::encode_to_vec(&FileDescriptorSet {
        file: vec![file_descriptor()],
    })
}

/// `dexflow.proto` as text, generated from [`file_descriptor`].
pub fn proto_text() -> String {
    let f = file_descriptor();
    let mut out = String::from(
        "// dexflow's own protobuf messages (generated by `dexflow schema proto`; do not edit).\n\
         // `Extension` is appended to messages on Foxglove channels (field numbers 1000 and up).\n\n",
    );
    out.push_str("syntax = \"proto3\";\n\npackage dexflow;\n");
    for m in &f.message_type {
        out.push_str(&format!("\nmessage {} {{\n", m.name()));
        for fd in &m.field {
            let ty = match fd.r#type() {
                Type::Message => fd.type_name().trim_start_matches(".dexflow.").to_owned(),
                t => format!("{t:?}").to_lowercase(),
            };
            let label = if fd.label() == Label::Repeated {
                "repeated "
            } else {
                ""
            };
            out.push_str(&format!("  {label}{ty} {} = {};\n", fd.name(), fd.number()));
        }
        out.push_str("}\n");
    }
    out
}
