//! The robots of the DexCap rig, loaded from the URDFs shipped in `operators/kinematics/robots/`
//! (sources and licences beside them): the LEAP hand, right and left, and the Franka Panda arm.
//!
//! Joint order is the hardware's: LEAP motor ids 0..15 (per finger abduction, MCP flexion, PIP, DIP;
//! index 0-3, middle 4-7, ring 8-11, thumb 12-15), which are the URDF joint names; Panda joints 1..7.

use glam::DVec3;

use crate::model::{Iso, LinkId, Model};
use crate::urdf;

/// DexCap's `robot_pybullet.urdf`: LEAP_Hand_Sim's right hand plus fixed `realtip*` links at the
/// physical fingertips. The model of the right hand, the source of the left one (its mirror
/// image), and the file the PyBullet baseline loads.
pub const LEAP_RIGHT_URDF: &str =
    include_str!("../robots/leap_hand/leap_hand_right_DexCap_pybullet.urdf");
/// LEAP_Hand_Sim's left hand. Not used for the IK: its thumb joints "12" and "13" come in the other
/// order along the chain than on the right hand, which disagrees with the motor mapping DexCap
/// drove the real left hand with. Shipped so the tests can compare it with the mirrored model.
pub const LEAP_LEFT_URDF: &str =
    include_str!("../robots/leap_hand/leap_hand_left_LEAP_Hand_Sim.urdf");
/// franka_ros2's `panda_arm.urdf` (arm only, up to the flange `panda_link8`).
pub const PANDA_URDF: &str = include_str!("../robots/panda/panda_arm_franka_ros2.urdf");

/// LEAP joints whose angle is reversed on the left hand: the abduction of index, middle and ring
/// and the thumb's two base joints. This is DexCap's mapping for the real left hand (it solved a
/// mirrored right hand and sent `2 pi - q` for these motors, `q` for the others).
pub const LEFT_REVERSED_JOINTS: [usize; 5] = [0, 4, 8, 12, 13];

/// The mirror image of a robot description in the plane y = 0 of its root frame, with the angle of
/// the joints named in `reversed` counted the other way round. Frames stay right-handed (each is
/// conjugated by the reflection); a joint not reversed turns its child the mirrored way for the
/// same angle, so flexion stays positive.
pub fn mirror_urdf(u: &urdf::Urdf, reversed: &[&str]) -> urdf::Urdf {
    let mut m = u.clone();
    m.name = format!("{} (mirrored)", u.name);
    for j in &mut m.joints {
        let t = j.origin.t;
        let r = j.origin.r;
        j.origin = Iso::new(
            glam::DQuat::from_xyzw(-r.x, r.y, -r.z, r.w),
            DVec3::new(t.x, -t.y, t.z),
        );
        let a = j.axis;
        if reversed.contains(&j.name.as_str()) {
            j.axis = DVec3::new(a.x, -a.y, a.z);
            if let Some(l) = &mut j.limit {
                (l.lower, l.upper) = (-l.upper, -l.lower);
            }
        } else {
            j.axis = DVec3::new(-a.x, a.y, -a.z);
        }
    }
    m
}

/// Which hand.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum HandSide {
    /// Left hand.
    Left,
    /// Right hand.
    Right,
}

/// Fingers of the LEAP hand in the order the IK uses: index, middle, ring, thumb.
pub const FINGERS: [&str; 4] = ["index", "middle", "ring", "thumb"];

/// LEAP joints per finger, motor ids.
pub const FINGER_JOINTS: [[usize; 4]; 4] =
    [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11], [12, 13, 14, 15]];

/// DexCap's null-space reference pose `HAND_Q` (chosen there "to avoid self-collision"), in motor
/// order. DexCap wrote it in PyBullet's joint order, which per finger lists MCP flexion before
/// abduction ("1", "0", "2", "3"); the thumb's order is the same in both.
pub const LEAP_REST: [f64; 16] = {
    use std::f64::consts::PI;
    [
        -PI / 6.0,
        PI / 6.0,
        PI / 3.0,
        PI / 3.0, // index
        0.0,
        PI / 6.0,
        PI / 3.0,
        PI / 3.0, // middle
        PI / 6.0,
        PI / 6.0,
        PI / 3.0,
        PI / 3.0, // ring
        PI / 6.0,
        PI / 6.0,
        PI / 3.0,
        PI / 3.0, // thumb
    ]
};

/// DexCap's fingertip links, index, middle, ring, thumb: fixed to the fingertip links at the tips
/// of the finger pads (the URDF's fingertip link origins sit at a corner of the mesh).
pub const LEAP_TIP_LINKS: [&str; 4] = ["realtip", "realtip_2", "realtip_3", "realtip_4"];

/// A point fixed to a link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkPoint {
    /// The link.
    pub link: LinkId,
    /// The point in the link's frame.
    pub offset: DVec3,
}

impl LinkPoint {
    /// The point in the root frame, from link poses.
    #[inline]
    pub fn at(&self, poses: &[Iso]) -> DVec3 {
        poses[self.link].point(self.offset)
    }
}

/// A capsule fixed to a link: the segment `a`-`b` (link frame) swept by a sphere of `radius`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkCapsule {
    /// Finger it belongs to (index into [`FINGERS`]).
    pub finger: usize,
    /// The link.
    pub link: LinkId,
    /// One end, link frame.
    pub a: DVec3,
    /// The other end, link frame.
    pub b: DVec3,
    /// Radius, metres.
    pub radius: f64,
}

/// A LEAP hand: the model, its fingertips, rest pose and collision capsules.
#[derive(Debug, Clone)]
pub struct LeapHand {
    /// Which hand.
    pub side: HandSide,
    /// The kinematic model (joints in motor order).
    pub model: Model,
    /// Fingertip points, index, middle, ring, thumb.
    pub tips: [LinkPoint; 4],
    /// The rest pose of the IK's regularisation.
    pub rest: [f64; 16],
    /// Collision capsules of the two distal links of every finger.
    pub capsules: Vec<LinkCapsule>,
}

/// Capsule radius of a LEAP finger link, metres (the finger modules are about 20 mm wide).
pub const LEAP_CAPSULE_RADIUS: f64 = 0.009;

fn motor_order() -> Vec<String> {
    (0..16).map(|i| i.to_string()).collect()
}

impl LeapHand {
    /// Loads the hand of `side`: the right hand from the shipped URDF, the left as its mirror image
    /// ([`mirror_urdf`] with [`LEFT_REVERSED_JOINTS`]).
    pub fn load(side: HandSide) -> LeapHand {
        let mut parsed = urdf::parse(LEAP_RIGHT_URDF, "leap_hand_right_DexCap_pybullet.urdf")
            .expect("the shipped LEAP URDF parses");
        if side == HandSide::Left {
            let reversed = LEFT_REVERSED_JOINTS.map(|j| j.to_string());
            let reversed: Vec<&str> = reversed.iter().map(|s| s.as_str()).collect();
            parsed = mirror_urdf(&parsed, &reversed);
        }
        let order = motor_order();
        let order: Vec<&str> = order.iter().map(|s| s.as_str()).collect();
        let model = Model::from_urdf(&parsed, Some(&order))
            .expect("the shipped LEAP URDF has joints 0..15");
        Self::from_model(side, model).expect("the shipped LEAP URDF has the fingertip links")
    }

    /// Builds the hand from a model with the LEAP link names ([`LEAP_TIP_LINKS`], joints named
    /// 0..15 in motor order).
    pub fn from_model(side: HandSide, model: Model) -> Result<LeapHand, crate::model::ModelError> {
        let mut tips = [LinkPoint {
            link: 0,
            offset: DVec3::ZERO,
        }; 4];
        for (tip, link) in tips.iter_mut().zip(LEAP_TIP_LINKS) {
            *tip = LinkPoint {
                link: model.link(link)?,
                offset: DVec3::ZERO,
            };
        }
        let capsules = finger_capsules(&model, &tips);
        let mut rest = LEAP_REST;
        if side == HandSide::Left {
            for j in LEFT_REVERSED_JOINTS {
                rest[j] = -rest[j];
            }
        }
        Ok(LeapHand {
            side,
            model,
            tips,
            rest,
            capsules,
        })
    }

    /// Fingertip positions (root frame) for joint values `q`.
    pub fn tip_positions(&self, q: &[f64]) -> [DVec3; 4] {
        let poses = self.model.fk_vec(q);
        self.tips.map(|t| t.at(&poses))
    }
}

/// Capsules along the middle and distal phalanges of each finger. The URDF has no meshes, so the
/// finger's centre line is found from the kinematics: the flexion axes of a finger are parallel,
/// and the centre line is the set of joint origins moved along that axis into the plane through
/// the fingertip point. The distal capsule runs from the DIP joint to one radius short of the tip,
/// so fingertips can still meet pad to pad.
fn finger_capsules(model: &Model, tips: &[LinkPoint; 4]) -> Vec<LinkCapsule> {
    let zero = vec![0.0; model.dof()];
    let poses = model.fk_vec(&zero);
    let mut out = Vec::new();
    for (finger, joints) in FINGER_JOINTS.iter().enumerate() {
        let tip = tips[finger].at(&poses);
        // PIP and DIP joints move the middle and distal phalanges.
        let pip_link = model.joint_child(joints[2]);
        let dip_link = model.joint_child(joints[3]);
        let dip_axis = model_axis(model, &poses, dip_link);
        let onto_mid_plane = |p: DVec3| p + dip_axis * (tip - p).dot(dip_axis);
        let pip = onto_mid_plane(poses[pip_link].t);
        let dip = onto_mid_plane(poses[dip_link].t);
        let towards_tip = (tip - dip).normalize_or_zero();
        let end = tip - towards_tip * LEAP_CAPSULE_RADIUS;
        let to_local = |link: LinkId, p: DVec3| poses[link].inverse().point(p);
        out.push(LinkCapsule {
            finger,
            link: pip_link,
            a: to_local(pip_link, pip),
            b: to_local(pip_link, dip),
            radius: LEAP_CAPSULE_RADIUS,
        });
        out.push(LinkCapsule {
            finger,
            link: dip_link,
            a: to_local(dip_link, dip),
            b: to_local(dip_link, end),
            radius: LEAP_CAPSULE_RADIUS,
        });
    }
    out
}

/// The rotation axis (root frame) of the joint moving `link`, found numerically from the model so
/// no URDF detail leaks here.
fn model_axis(model: &Model, poses: &[Iso], link: LinkId) -> DVec3 {
    let j = model
        .joint_of(link)
        .expect("a finger link moved by a joint");
    let mut lin = vec![DVec3::ZERO; model.dof()];
    let mut ang = vec![DVec3::ZERO; model.dof()];
    model.frame_jacobian(poses, link, poses[link].t, &mut lin, &mut ang);
    ang[j].normalize()
}

/// The Franka Panda arm (joints 1..7), with the flange `panda_link8` as its end effector.
#[derive(Debug, Clone)]
pub struct Panda {
    /// The kinematic model.
    pub model: Model,
    /// The flange link.
    pub flange: LinkId,
    /// A comfortable rest posture (the libfranka / franka_ros "ready" pose).
    pub rest: [f64; 7],
}

/// The Franka "ready" posture, rad.
pub const PANDA_READY: [f64; 7] = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * std::f64::consts::FRAC_PI_4,
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_4,
];

impl Panda {
    /// Loads the shipped Panda URDF.
    pub fn load() -> Panda {
        let parsed = urdf::parse(PANDA_URDF, "panda_arm_franka_ros2.urdf")
            .expect("the shipped Panda URDF parses");
        let names: Vec<String> = (1..=7).map(|i| format!("panda_joint{i}")).collect();
        let order: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
        let model = Model::from_urdf(&parsed, Some(&order))
            .expect("the shipped Panda URDF has panda_joint1..7");
        let flange = model
            .link("panda_link8")
            .expect("the shipped Panda URDF has panda_link8");
        Panda {
            model,
            flange,
            rest: PANDA_READY,
        }
    }
}
