//! The kinematic hand: 21 glove joints (DexCap / Rokoko order) from a wrist pose and finger
//! angles, and the capsules and palm box that give the hand its shape.
//!
//! The hand frame has its origin at the wrist joint, +X along the fingers (wrist towards the
//! middle knuckle), +Y out of the back of the hand (dorsal) and +Z = X x Y, which points to the
//! little finger on a right hand and to the thumb on a left hand. Every joint frame is the hand
//! frame turned so that its +X runs along the bone that leaves the joint (the tip joint keeps the
//! distal bone's frame) and its +Y stays on the nail side. The left hand is the mirror image of
//! the right one in positions; its frames remain right-handed.
//!
//! The thumb's proximal, medial and distal joints are its carpometacarpal, metacarpophalangeal
//! and interphalangeal joints (Rokoko's naming); a finger's are its knuckle and the two finger
//! joints. Sizes are those of an adult hand: middle finger 9.4 cm from knuckle to tip, palm 9.4
//! by 8 cm.

use dexflow_schemas::{HAND_JOINTS, Side};
use glam::{DQuat, DVec3};

use super::rigid::Rigid;

/// The wrist joint.
pub const WRIST: usize = 0;
/// Fingers in glove order.
pub const FINGERS: usize = 5;

/// Index of joint `k` (0 proximal, 1 medial, 2 distal, 3 tip) of finger `finger` (0 thumb,
/// 1 index, 2 middle, 3 ring, 4 little) in the 21-joint glove order.
///
/// ```
/// use dexflow_operators::sources::sim_rig::hand_model::joint_index;
/// assert_eq!(joint_index(1, 3), 8); // index fingertip
/// ```
pub const fn joint_index(finger: usize, k: usize) -> usize {
    1 + 4 * finger + k
}

/// The 20 bones as (parent joint, child joint): per finger wrist to proximal, proximal to medial,
/// medial to distal, distal to tip.
pub const BONES: [(usize, usize); 20] = {
    let mut b = [(0usize, 0usize); 20];
    let mut f = 0;
    while f < FINGERS {
        b[4 * f] = (WRIST, joint_index(f, 0));
        b[4 * f + 1] = (joint_index(f, 0), joint_index(f, 1));
        b[4 * f + 2] = (joint_index(f, 1), joint_index(f, 2));
        b[4 * f + 3] = (joint_index(f, 2), joint_index(f, 3));
        f += 1;
    }
    b
};

/// Dimensions of one finger of the right hand, hand frame, metres.
#[derive(Debug, Clone, Copy)]
struct FingerSpec {
    /// Position of the proximal joint.
    base: [f64; 3],
    /// Splay about the hand's +Y (positive: towards the thumb), rad.
    yaw: f64,
    /// Whether the finger is the thumb, whose rest frame points sideways (see [`thumb_frame`]).
    thumb: bool,
    /// Bone lengths proximal to medial, medial to distal, distal to tip.
    lengths: [f64; 3],
    /// Capsule radii of the bones wrist to proximal, proximal, medial, distal.
    radii: [f64; 4],
}

/// The right thumb's frame before opposition and flexion: along the hand's -Z (sideways, away
/// from the fingers) with its pad facing forward, so that opposition (about the hand's +X)
/// swings it under the palm and flexion curls it forward, towards the fingers.
fn thumb_frame() -> DQuat {
    DQuat::from_mat3(&glam::DMat3::from_cols(
        DVec3::NEG_Z,
        DVec3::NEG_X,
        DVec3::Y,
    ))
    .normalize()
}

const SPECS: [FingerSpec; FINGERS] = [
    // Thumb: the proximal joint is the carpometacarpal joint near the wrist.
    FingerSpec {
        base: [0.006, -0.006, -0.026],
        yaw: 0.0,
        thumb: true,
        lengths: [0.046, 0.033, 0.028],
        radii: [0.012, 0.0125, 0.0105, 0.0092],
    },
    FingerSpec {
        base: [0.088, 0.0, -0.024],
        yaw: 0.08,
        thumb: false,
        lengths: [0.040, 0.024, 0.020],
        radii: [0.0095, 0.0095, 0.0085, 0.0078],
    },
    FingerSpec {
        base: [0.091, 0.0, -0.004],
        yaw: 0.0,
        thumb: false,
        lengths: [0.045, 0.028, 0.021],
        radii: [0.0098, 0.0098, 0.0088, 0.0080],
    },
    FingerSpec {
        base: [0.086, 0.0, 0.015],
        yaw: -0.07,
        thumb: false,
        lengths: [0.042, 0.026, 0.021],
        radii: [0.0092, 0.0092, 0.0083, 0.0076],
    },
    FingerSpec {
        base: [0.077, -0.002, 0.032],
        yaw: -0.16,
        thumb: false,
        lengths: [0.033, 0.019, 0.018],
        radii: [0.0080, 0.0080, 0.0072, 0.0068],
    },
];

/// Capsule radius of each bone of [`BONES`], metres.
pub const BONE_RADII: [f64; 20] = {
    let mut r = [0.0; 20];
    let mut f = 0;
    while f < FINGERS {
        let mut k = 0;
        while k < 4 {
            r[4 * f + k] = SPECS[f].radii[k];
            k += 1;
        }
        f += 1;
    }
    r
};

/// Centre of the palm box in the right hand's frame, metres (z is mirrored on the left hand).
pub const PALM_CENTER: [f64; 3] = [0.047, -0.002, 0.004];
/// Half extents of the palm box along the hand frame's axes, metres.
pub const PALM_HALF_EXTENTS: [f64; 3] = [0.047, 0.0135, 0.040];

/// Where joint `k` (0 proximal) of `finger` sits in the hand frame of an open, flat hand.
pub fn rest_joint(side: Side, finger: usize, k: usize) -> DVec3 {
    finger_chain(side, finger, &FingerAngles::default()).0[k]
}

/// +1 for a right hand, -1 for a left one: the sign of mirrored lateral quantities.
pub fn mirror_sign(side: Side) -> f64 {
    match side {
        Side::Right => 1.0,
        Side::Left => -1.0,
    }
}

/// The pose of the palm box: its centre and axes (the hand frame's) in the frame of `wrist`.
pub fn palm_box(side: Side, wrist: &Rigid) -> Rigid {
    let s = mirror_sign(side);
    let c = DVec3::new(PALM_CENTER[0], PALM_CENTER[1], s * PALM_CENTER[2]);
    Rigid::new(wrist.rotation, wrist.apply(c))
}

/// Angles of one finger, rad.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FingerAngles {
    /// Flexion at the proximal, medial and distal joints (positive curls towards the palm).
    pub flex: [f64; 3],
    /// Thumb only: rotation of the whole thumb about the hand's +X, bringing it under the palm.
    pub opposition: f64,
}

/// Angles of the five fingers, thumb first.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HandAngles {
    /// Thumb, index, middle, ring, little.
    pub fingers: [FingerAngles; FINGERS],
}

impl HandAngles {
    /// Every finger with the same flexion at its three joints and the thumb's opposition.
    pub const fn uniform(finger_flex: [f64; 3], thumb_flex: [f64; 3], opposition: f64) -> Self {
        let f = FingerAngles {
            flex: finger_flex,
            opposition: 0.0,
        };
        HandAngles {
            fingers: [
                FingerAngles {
                    flex: thumb_flex,
                    opposition,
                },
                f,
                f,
                f,
                f,
            ],
        }
    }
}

/// The 21 joints of one hand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandJointPoses {
    /// Joint positions, metres.
    pub positions: [DVec3; HAND_JOINTS],
    /// Joint frames (see the module documentation).
    pub orientations: [DQuat; HAND_JOINTS],
}

impl Default for HandJointPoses {
    fn default() -> Self {
        Self {
            positions: [DVec3::ZERO; HAND_JOINTS],
            orientations: [DQuat::IDENTITY; HAND_JOINTS],
        }
    }
}

impl HandJointPoses {
    /// The wrist joint's frame (the hand frame) as a pose.
    pub fn wrist(&self) -> Rigid {
        Rigid::new(self.orientations[WRIST], self.positions[WRIST])
    }
    /// Both ends of bone `b` of [`BONES`].
    pub fn bone(&self, b: usize) -> (DVec3, DVec3) {
        let (i, j) = BONES[b];
        (self.positions[i], self.positions[j])
    }
}

/// The mirror image, through the hand's XY plane, of a right-hand rotation: the left hand's.
fn mirror(q: DQuat) -> DQuat {
    DQuat::from_xyzw(-q.x, -q.y, q.z, q.w)
}

/// The joints of one finger in the hand frame: positions of the proximal, medial, distal and tip
/// joints, and their frames.
pub fn finger_chain(side: Side, finger: usize, a: &FingerAngles) -> ([DVec3; 4], [DQuat; 4]) {
    let spec = &SPECS[finger];
    // Computed for the right hand, then mirrored (z negated, rotations conjugated).
    let rest = if spec.thumb {
        thumb_frame()
    } else {
        DQuat::from_rotation_y(spec.yaw)
    };
    let base = DQuat::from_rotation_x(-a.opposition) * rest;
    let mut p = DVec3::from_array(spec.base);
    let mut positions = [p; 4];
    let mut frames = [base; 4];
    let mut bend = 0.0;
    for k in 0..3 {
        bend += a.flex[k];
        let r = (base * DQuat::from_rotation_z(-bend)).normalize();
        frames[k] = r;
        p += r * (DVec3::X * spec.lengths[k]);
        positions[k + 1] = p;
    }
    frames[3] = frames[2];
    if side == Side::Left {
        for p in &mut positions {
            p.z = -p.z;
        }
        for q in &mut frames {
            *q = mirror(*q);
        }
    }
    (positions, frames)
}

/// The 21 joints of a hand whose wrist frame is `wrist`, posed by `angles`.
///
/// ```
/// use dexflow_operators::sources::sim_rig::Rigid;
/// use dexflow_operators::sources::sim_rig::hand_model::{HandAngles, forward, joint_index};
/// use dexflow_schemas::Side;
/// let flat = forward(Side::Right, &Rigid::IDENTITY, &HandAngles::default());
/// let tip = flat.positions[joint_index(2, 3)]; // the middle fingertip, straight along +X
/// assert!(tip.x > 0.15 && tip.y.abs() < 1e-12);
/// ```
pub fn forward(side: Side, wrist: &Rigid, angles: &HandAngles) -> HandJointPoses {
    let mut out = HandJointPoses::default();
    out.positions[WRIST] = wrist.translation;
    out.orientations[WRIST] = wrist.rotation;
    for f in 0..FINGERS {
        let (p, q) = finger_chain(side, f, &angles.fingers[f]);
        for k in 0..4 {
            let j = joint_index(f, k);
            out.positions[j] = wrist.apply(p[k]);
            out.orientations[j] = (wrist.rotation * q[k]).normalize();
        }
    }
    out
}
