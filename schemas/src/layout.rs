//! Field layouts of every message type, read off the Rust definitions (`offset_of!`), so that
//! clients in other languages build their structures from one source of truth
//! (`dexflow schema layouts` prints them as JSON).

use crate::*;

/// Where one field lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldLayout {
    /// Field name.
    pub name: &'static str,
    /// Byte offset in the struct.
    pub offset: usize,
    /// Type: a primitive (`u8`, `u32`, `u64`, `f32`, `f64`), another layout's type name, or an
    /// array of those as `[T; N]` (nested for 2-D arrays).
    pub ty: &'static str,
}

/// The layout of one message type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TypeLayout {
    /// The iceoryx2 type name.
    pub type_name: &'static str,
    /// `size_of`.
    pub size: usize,
    /// `align_of`.
    pub align: usize,
    /// Fields in declaration order.
    pub fields: Vec<FieldLayout>,
}

macro_rules! layout {
    ($t:ty { $($f:ident : $ty:literal),* $(,)? }) => {
        TypeLayout {
            // SAFETY: returns the name given by `#[type_name]`.
            type_name: unsafe { <$t as ZeroCopySend>::type_name() },
            size: core::mem::size_of::<$t>(),
            align: core::mem::align_of::<$t>(),
            fields: vec![$(FieldLayout { name: stringify!($f), offset: core::mem::offset_of!($t, $f), ty: $ty }),*],
        }
    };
}

/// Layouts of every message type, dependencies first.
pub fn layouts() -> Vec<TypeLayout> {
    vec![
        layout!(Header {
            seq: "u64",
            capture_ns: "u64",
            origin_ns: "u64",
            publish_ns: "u64"
        }),
        layout!(FrameName { bytes: "[u8; 32]" }),
        layout!(Pose {
            header: "dexflow.Header.v1",
            frame_id: "dexflow.FrameName.v1",
            child_frame_id: "dexflow.FrameName.v1",
            position: "[f64; 3]",
            orientation: "[f64; 4]",
        }),
        layout!(HandJoints {
            header: "dexflow.Header.v1",
            frame_id: "dexflow.FrameName.v1",
            side: "u32",
            reserved: "u32",
            positions: "[[f32; 3]; 21]",
            orientations: "[[f32; 4]; 21]",
        }),
        layout!(Intrinsics {
            fx: "f64",
            fy: "f64",
            cx: "f64",
            cy: "f64"
        }),
        layout!(RgbdHeader {
            header: "dexflow.Header.v1",
            frame_id: "dexflow.FrameName.v1",
            width: "u32",
            height: "u32",
            color_encoding: "u32",
            depth_encoding: "u32",
            has_depth: "u32",
            reserved: "u32",
            depth_capture_ns: "u64",
            depth_scale_m: "f64",
            intrinsics: "dexflow.Intrinsics.v1",
        }),
        layout!(ColoredPoint {
            xyz: "[f32; 3]",
            rgb: "[f32; 3]"
        }),
        layout!(PointCloudHeader {
            header: "dexflow.Header.v1",
            frame_id: "dexflow.FrameName.v1",
            count: "u32",
            reserved: "u32",
        }),
        layout!(ArmState {
            joints: "[f64; 7]",
            joint_velocities: "[f64; 7]",
            ee_position: "[f64; 3]",
            ee_orientation: "[f64; 4]",
        }),
        layout!(RobotState {
            header: "dexflow.Header.v1",
            arms: "[dexflow.ArmState.v1; 2]",
            hands: "[[f64; 16]; 2]",
        }),
        layout!(ArmTarget {
            ee_position: "[f64; 3]",
            ee_orientation: "[f64; 4]",
            joints: "[f64; 7]",
            use_joints: "u32",
            reserved: "u32",
        }),
        layout!(RobotCommand {
            header: "dexflow.Header.v1",
            mode: "u32",
            reserved: "u32",
            arms: "[dexflow.ArmTarget.v1; 2]",
            hands: "[[f64; 16]; 2]",
        }),
        layout!(RetargetStatus {
            header: "dexflow.Header.v1",
            fingertip_error_mm: "[[f32; 4]; 2]",
            arm_position_error_mm: "[f32; 2]",
            arm_orientation_error_deg: "[f32; 2]",
            hand_flags: "[u32; 2]",
            arm_flags: "[u32; 2]",
            hand_iterations: "[u32; 2]",
            arm_iterations: "[u32; 2]",
            solve_us: "u32",
            reserved: "u32",
        }),
        layout!(StreamSkew {
            header: "dexflow.Header.v1",
            count: "u32",
            missing: "u32",
            spread_ns: "i64",
            names: "[dexflow.FrameName.v1; 8]",
            offset_ns: "[i64; 8]",
        }),
        layout!(ActionChunk {
            header: "dexflow.Header.v1",
            horizon: "u32",
            execute: "u32",
            observation_ns: "[u64; 4]",
            actions: "[[f32; 46]; 32]",
        }),
        layout!(CorrectionEvent {
            header: "dexflow.Header.v1",
            kind: "u32",
            targets: "u32",
            source: "dexflow.FrameName.v1",
            note: "dexflow.FrameName.v1",
        }),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn size_of_ty(ty: &str, known: &HashMap<&str, usize>) -> usize {
        let ty = ty.trim();
        if let Some(inner) = ty.strip_prefix('[').and_then(|s| s.strip_suffix(']')) {
            let (elem, n) = inner.rsplit_once(';').expect("array type has `; N`");
            return size_of_ty(elem, known) * n.trim().parse::<usize>().expect("array length");
        }
        match ty {
            "u8" => 1,
            "u16" => 2,
            "u32" | "f32" => 4,
            "u64" | "i64" | "f64" => 8,
            other => *known
                .get(other)
                .unwrap_or_else(|| panic!("unknown type {other}")),
        }
    }

    /// The layout table is written by hand beside the structs; this catches a field added to a
    /// struct but not to the table, or a wrong type string.
    #[test]
    fn layouts_cover_every_byte() {
        let mut known = HashMap::new();
        for l in layouts() {
            let mut end = 0;
            for f in &l.fields {
                assert!(f.offset >= end, "{}.{} overlaps", l.type_name, f.name);
                end = f.offset + size_of_ty(f.ty, &known);
            }
            // Only tail padding up to the alignment may remain uncovered.
            assert!(
                l.size - end < l.align,
                "{}: {} of {} bytes covered",
                l.type_name,
                end,
                l.size
            );
            known.insert(l.type_name, l.size);
        }
    }
}
