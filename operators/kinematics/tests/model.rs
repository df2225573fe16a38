//! Tests of the URDF reader and the kinematic model: Jacobians against finite differences, poses
//! composed by hand from the URDF numbers, the structure of the shipped robots (joints, limits,
//! which joints move which fingertip, left/right symmetry), URDF error reporting, and prismatic and
//! continuous joints.
//!
//! The hand computations use their own 3x3 matrices and rpy conversion (nothing from `model.rs`
//! beyond reading the poses it returns), so a convention error in the model cannot cancel out.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

use dexflow_kinematics::model::{Iso, LinkId, Model, ModelError};
use dexflow_kinematics::robots::{
    FINGER_JOINTS, HandSide, LEAP_LEFT_URDF, LEAP_RIGHT_URDF, LEFT_REVERSED_JOINTS, LeapHand,
    LinkPoint, PANDA_READY, PANDA_URDF, Panda, mirror_urdf,
};
use dexflow_kinematics::urdf::{self, JointType, UrdfError};
use glam::DVec3;

// ---------------------------------------------------------------------------------------------
// A small deterministic PRNG (splitmix64).

struct Rng(u64);

impl Rng {
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        dexflow_kinematics::rng::unit(&mut self.0)
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + self.unit() * (hi - lo)
    }

    /// A joint vector uniform within the model's limits.
    fn within_limits(&mut self, model: &Model) -> Vec<f64> {
        model
            .lower()
            .iter()
            .zip(model.upper())
            .map(|(lo, hi)| self.uniform(*lo, *hi))
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Independent 3x3 algebra (row-major), for the hand-composed chains.

type V3 = [f64; 3];
type M3 = [[f64; 3]; 3];

const I3: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

fn rot_x(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}

fn rot_y(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

fn rot_z(a: f64) -> M3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

fn mat_mul(a: &M3, b: &M3) -> M3 {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

fn mat_vec(a: &M3, v: &V3) -> V3 {
    [0, 1, 2].map(|i| a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2])
}

fn transpose(a: &M3) -> M3 {
    [0, 1, 2].map(|i| [a[0][i], a[1][i], a[2][i]])
}

/// URDF rpy: fixed axes x, y, z, i.e. R = Rz(yaw) Ry(pitch) Rx(roll).
fn rpy_matrix(roll: f64, pitch: f64, yaw: f64) -> M3 {
    mat_mul(&rot_z(yaw), &mat_mul(&rot_y(pitch), &rot_x(roll)))
}

/// A unit quaternion as a rotation matrix (written here, not taken from glam or the model).
fn quat_matrix(q: glam::DQuat) -> M3 {
    let (x, y, z, w) = (q.x, q.y, q.z, q.w);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The rotation vector (axis times angle) of a rotation matrix; fine for angles well below pi.
fn rotation_vector(r: &M3) -> V3 {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let angle = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    let v = [r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]];
    // v = 2 sin(angle) * axis.
    let scale = if angle < 1e-4 {
        0.5 * (1.0 + angle * angle / 6.0)
    } else {
        angle / (2.0 * angle.sin())
    };
    v.map(|c| c * scale)
}

fn max_abs_m(a: &M3, b: &M3) -> f64 {
    (0..3)
        .flat_map(|i| (0..3).map(move |j| (a[i][j] - b[i][j]).abs()))
        .fold(0.0, f64::max)
}

fn max_abs_v(a: &V3, b: &V3) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max)
}

/// A rigid frame: rotation and translation.
#[derive(Debug, Clone, Copy)]
struct Frame {
    r: M3,
    t: V3,
}

impl Frame {
    const IDENTITY: Frame = Frame { r: I3, t: [0.0; 3] };

    /// `self * other`.
    fn then(&self, other: &Frame) -> Frame {
        let rt = mat_vec(&self.r, &other.t);
        Frame {
            r: mat_mul(&self.r, &other.r),
            t: [0, 1, 2].map(|i| self.t[i] + rt[i]),
        }
    }

    fn rotation(r: M3) -> Frame {
        Frame { r, t: [0.0; 3] }
    }
}

/// Parses three numbers from a URDF attribute value copied into the test.
fn three(text: &str) -> V3 {
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|s| s.parse().expect("a number"))
        .collect();
    assert_eq!(v.len(), 3, "{text}");
    [v[0], v[1], v[2]]
}

/// A joint `<origin xyz rpy>` as a frame.
fn origin(xyz: &str, rpy: &str) -> Frame {
    let r = three(rpy);
    Frame {
        r: rpy_matrix(r[0], r[1], r[2]),
        t: three(xyz),
    }
}

fn to_v3(v: DVec3) -> V3 {
    v.to_array()
}

// ---------------------------------------------------------------------------------------------
// Loading helpers.

fn hands() -> [LeapHand; 2] {
    [
        LeapHand::load(HandSide::Right),
        LeapHand::load(HandSide::Left),
    ]
}

/// The mirrored right URDF that `LeapHand::load(Left)` is built from.
fn mirrored_right_urdf() -> urdf::Urdf {
    let names = LEFT_REVERSED_JOINTS.map(|j| j.to_string());
    let names: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
    mirror_urdf(&parse_ok(LEAP_RIGHT_URDF), &names)
}

/// LEAP_Hand_Sim's own left URDF (shipped, not used by the IK), with DexCap's `realtip` offsets on
/// its fingertip links.
fn sim_left() -> LeapHand {
    let order: Vec<String> = (0..16).map(|i| i.to_string()).collect();
    let order: Vec<&str> = order.iter().map(|s| s.as_str()).collect();
    let model = Model::from_urdf(&parse_ok(LEAP_LEFT_URDF), Some(&order)).unwrap();
    let tip = |link: &str, o: [f64; 3]| LinkPoint {
        link: model.link(link).unwrap(),
        offset: DVec3::from_array(o),
    };
    let tips = [
        tip("fingertip", [0.02, -0.07, 0.015]),
        tip("fingertip_2", [0.02, -0.07, 0.015]),
        tip("fingertip_3", [0.02, -0.07, 0.015]),
        tip("thumb_fingertip", [0.0, -0.07, -0.015]),
    ];
    LeapHand {
        side: HandSide::Left,
        model,
        tips,
        rest: [0.0; 16],
        capsules: Vec::new(),
    }
}

fn parse_ok(text: &str) -> urdf::Urdf {
    urdf::parse(text, "inline.urdf").unwrap_or_else(|e| panic!("{e}"))
}

fn parse_err(text: &str) -> UrdfError {
    match urdf::parse(text, "inline.urdf") {
        Ok(u) => panic!("expected an error, parsed {u:?}"),
        Err(e) => e,
    }
}

// =============================================================================================
// 1. Jacobians against central finite differences of fk.

const FD_H: f64 = 1e-6;
const FD_SAMPLES: usize = 64;

/// Checks `point_jacobian` and `frame_jacobian` of the given points at `FD_SAMPLES` joint vectors
/// uniform within the limits. Returns the largest linear and angular discrepancies.
fn check_jacobians(model: &Model, points: &[(LinkId, DVec3)], seed: u64) -> (f64, f64) {
    let n = model.dof();
    let mut rng = Rng(seed);
    let mut jac = vec![DVec3::ZERO; n];
    let mut lin = vec![DVec3::ZERO; n];
    let mut ang = vec![DVec3::ZERO; n];
    let (mut worst_lin, mut worst_ang) = (0.0f64, 0.0f64);
    for _ in 0..FD_SAMPLES {
        let q = rng.within_limits(model);
        let poses = model.fk_vec(&q);
        for &(link, offset) in points {
            let p = poses[link].point(offset);
            model.point_jacobian(&poses, link, p, &mut jac);
            model.frame_jacobian(&poses, link, p, &mut lin, &mut ang);
            for k in 0..n {
                let (mut qp, mut qm) = (q.clone(), q.clone());
                qp[k] += FD_H;
                qm[k] -= FD_H;
                let (pp, pm) = (model.fk_vec(&qp), model.fk_vec(&qm));
                let fd = (pp[link].point(offset) - pm[link].point(offset)) / (2.0 * FD_H);
                let e_point = max_abs_v(&to_v3(jac[k]), &to_v3(fd));
                let e_frame_lin = max_abs_v(&to_v3(lin[k]), &to_v3(jac[k]));
                assert!(
                    e_frame_lin <= 1e-14,
                    "frame_jacobian's linear part differs from point_jacobian: {e_frame_lin}"
                );
                let d = mat_mul(
                    &quat_matrix(pp[link].r),
                    &transpose(&quat_matrix(pm[link].r)),
                );
                let w = rotation_vector(&d).map(|c| c / (2.0 * FD_H));
                let e_ang = max_abs_v(&to_v3(ang[k]), &w);
                assert!(
                    e_point < 1e-6 && e_ang < 1e-6,
                    "{}: link {} joint {} at q = {q:?}: point {:?} vs fd {:?} ({e_point:e}); angular {:?} vs fd {:?} ({e_ang:e})",
                    model.name(),
                    model.link_name(link),
                    model.joint_names()[k],
                    jac[k],
                    fd,
                    ang[k],
                    w
                );
                worst_lin = worst_lin.max(e_point);
                worst_ang = worst_ang.max(e_ang);
            }
        }
    }
    (worst_lin, worst_ang)
}

#[test]
fn leap_fingertip_jacobians_match_finite_differences() {
    for (hand, seed) in hands().iter().zip([11, 12]) {
        let points: Vec<(LinkId, DVec3)> = hand.tips.iter().map(|t| (t.link, t.offset)).collect();
        let (lin, ang) = check_jacobians(&hand.model, &points, seed);
        println!(
            "{:?} hand: max |J - fd| linear {lin:.3e} m/rad, angular {ang:.3e} rad/rad",
            hand.side
        );
    }
}

#[test]
fn panda_flange_jacobian_matches_finite_differences() {
    let panda = Panda::load();
    // The flange origin, and a point off the flange axis (the frame Jacobian's lever arm matters).
    let points = [
        (panda.flange, DVec3::ZERO),
        (panda.flange, DVec3::new(0.03, -0.02, 0.1)),
    ];
    let (lin, ang) = check_jacobians(&panda.model, &points, 13);
    println!("Panda: max |J - fd| linear {lin:.3e} m/rad, angular {ang:.3e} rad/rad");
}

// =============================================================================================
// 2. Poses composed by hand from the URDF numbers.

/// Panda joint origins, copied from `panda_arm_franka_ros2.urdf` (xyz, rpy). Every joint axis is
/// z ("0 0 1").
const PANDA_ORIGINS: [(&str, &str, &str); 8] = [
    ("panda_joint1", "0 0 0.333", "0 0 0"),
    ("panda_joint2", "0 0 0", "-1.5707963267948966 0 0"),
    ("panda_joint3", "0 -0.316 0", "1.5707963267948966 0 0"),
    ("panda_joint4", "0.0825 0 0", "1.5707963267948966 0 0"),
    ("panda_joint5", "-0.0825 0.384 0", "-1.5707963267948966 0 0"),
    ("panda_joint6", "0 0 0", "1.5707963267948966 0 0"),
    ("panda_joint7", "0.088 0 0", "1.5707963267948966 0 0"),
    // Fixed: panda_link7 -> panda_link8 (the flange).
    ("panda_joint8", "0 0 0.107", "0 0 0"),
];

/// The flange pose composed by hand: origin_k * Rz(q_k) for joints 1..7, then the fixed joint 8.
fn panda_flange_by_hand(q: &[f64; 7]) -> Frame {
    let mut f = Frame::IDENTITY;
    for (k, (_, xyz, rpy)) in PANDA_ORIGINS.iter().enumerate() {
        f = f.then(&origin(xyz, rpy));
        if k < 7 {
            f = f.then(&Frame::rotation(rot_z(q[k])));
        }
    }
    f
}

#[test]
fn hand_copied_origins_are_literal_copies_of_the_urdfs() {
    for (name, xyz, rpy) in PANDA_ORIGINS {
        let at = PANDA_URDF
            .find(&format!("<joint name=\"{name}\""))
            .expect(name);
        let element = &PANDA_URDF[at..at + PANDA_URDF[at..].find("</joint>").unwrap()];
        assert!(
            element.contains(&format!("<origin rpy=\"{rpy}\" xyz=\"{xyz}\"/>")),
            "{name}: {element}"
        );
    }
    for (name, xyz, rpy) in LEAP_INDEX_ORIGINS {
        let at = LEAP_RIGHT_URDF
            .find(&format!("<joint name=\"{name}\""))
            .expect(name);
        let element = &LEAP_RIGHT_URDF[at..at + LEAP_RIGHT_URDF[at..].find("</joint>").unwrap()];
        assert!(
            element.contains(&format!("<origin xyz=\"{xyz}\" rpy=\"{rpy}\" />")),
            "{name}: {element}"
        );
    }
}

#[test]
fn panda_flange_at_zero_by_hand() {
    // At q = 0 every joint rotation is the identity, so only the origins compose
    // (Rx(a) maps y to (0, cos a, sin a) and z to (0, -sin a, cos a)):
    //   joint1: t = (0, 0, 0.333)                                 R = I
    //   joint2: rpy (-pi/2, 0, 0)                                  R = Rx(-pi/2)
    //   joint3: (0, -0.316, 0) in Rx(-pi/2) is (0, 0, +0.316)      t = (0, 0, 0.649)   R = I
    //   joint4: (0.0825, 0, 0)                                     t = (0.0825, 0, 0.649), R = Rx(pi/2)
    //   joint5: (-0.0825, 0.384, 0) in Rx(pi/2) is (-0.0825, 0, 0.384)
    //                                                              t = (0, 0, 1.033)   R = I
    //   joint6: rpy (pi/2, 0, 0)                                   R = Rx(pi/2)
    //   joint7: (0.088, 0, 0)                                      t = (0.088, 0, 1.033), R = Rx(pi)
    //   joint8: (0, 0, 0.107) in Rx(pi) is (0, 0, -0.107)          t = (0.088, 0, 0.926)
    // so the flange is at (0.088, 0, 0.926) with R = Rx(pi) = diag(1, -1, -1).
    let expected_t = [0.088, 0.0, 0.926];
    let expected_r = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];

    let by_hand = panda_flange_by_hand(&[0.0; 7]);
    assert!(
        max_abs_v(&by_hand.t, &expected_t) < 1e-12,
        "{:?}",
        by_hand.t
    );
    assert!(
        max_abs_m(&by_hand.r, &expected_r) < 1e-12,
        "{:?}",
        by_hand.r
    );

    let panda = Panda::load();
    let pose = panda.model.fk_vec(&[0.0; 7])[panda.flange];
    assert!(
        max_abs_v(&to_v3(pose.t), &expected_t) < 1e-12,
        "{:?}",
        pose.t
    );
    assert!(
        max_abs_m(&quat_matrix(pose.r), &expected_r) < 1e-12,
        "{:?}",
        pose.r
    );
}

#[test]
fn panda_flange_at_ready_pose_by_hand() {
    let ready = [
        0.0,
        -FRAC_PI_4,
        0.0,
        -3.0 * FRAC_PI_4,
        0.0,
        FRAC_PI_2,
        FRAC_PI_4,
    ];
    assert_eq!(PANDA_READY, ready);
    let by_hand = panda_flange_by_hand(&ready);
    // Franka's ready pose: the flange about 0.307 m in front of and 0.590 m above the base, pointing
    // straight down, its x axis at -45 degrees about the base z.
    assert!(
        max_abs_v(&by_hand.t, &[0.3069, 0.0, 0.5903]) < 5e-5,
        "{:?}",
        by_hand.t
    );
    let z_axis = [by_hand.r[0][2], by_hand.r[1][2], by_hand.r[2][2]];
    assert!(max_abs_v(&z_axis, &[0.0, 0.0, -1.0]) < 1e-12, "{z_axis:?}");
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let x_axis = [by_hand.r[0][0], by_hand.r[1][0], by_hand.r[2][0]];
    assert!(max_abs_v(&x_axis, &[h, -h, 0.0]) < 1e-12, "{x_axis:?}");

    let panda = Panda::load();
    let pose = panda.model.fk_vec(&ready)[panda.flange];
    assert!(
        max_abs_v(&to_v3(pose.t), &by_hand.t) < 1e-12,
        "model {:?} vs hand {:?}",
        pose.t,
        by_hand.t
    );
    assert!(max_abs_m(&quat_matrix(pose.r), &by_hand.r) < 1e-12);
}

/// The right LEAP index finger, copied from `leap_hand_right_DexCap_pybullet.urdf`: chain
/// palm_lower -"1"-> mcp_joint -"0"-> pip -"2"-> dip -"3"-> fingertip -"16" (fixed)-> realtip.
/// Every movable joint's axis is "0 0 -1".
const LEAP_INDEX_ORIGINS: [(&str, &str, &str); 5] = [
    (
        "1",
        "-0.0070952496528625457958 0.023057756134899472233 -0.01872240357846021927",
        "1.5707963267948950037 1.5707963267948945596 0",
    ),
    (
        "0",
        "-0.012200000000000007713 0.038099999999999994982 0.014500000000000000736",
        "-1.570796326794896558 -1.0065212660796336576e-15 1.5707963267948943376",
    ),
    (
        "2",
        "0.01499999999999996822 0.014299999999999904801 -0.012999999999999824196",
        "1.5707963267948958919 -1.570796326794896336 0",
    ),
    (
        "3",
        "-4.0880582495572692636e-09 -0.036100004210367367397 0.00020000000000007858714",
        "4.5935029425113685044e-17 -2.8730071914463794583e-16 4.4395481053923607589e-32",
    ),
    (
        "16",
        "0.02 -0.07 0.015",
        "4.5935029425113685044e-17 -2.8730071914463794583e-16 4.4395481053923607589e-32",
    ),
];

/// The right index `realtip` pose by hand for motor values q0..q3 (joints "0".."3").
fn leap_right_index_tip_by_hand(q: [f64; 4]) -> Frame {
    // Chain order "1", "0", "2", "3": joint "1" is chain position 0, and so on.
    let values = [q[1], q[0], q[2], q[3]];
    let mut f = Frame::IDENTITY;
    for (k, (_, xyz, rpy)) in LEAP_INDEX_ORIGINS.iter().enumerate() {
        f = f.then(&origin(xyz, rpy));
        if k < 4 {
            // Axis (0, 0, -1): a rotation by q about -z is Rz(-q).
            f = f.then(&Frame::rotation(rot_z(-values[k])));
        }
    }
    f
}

#[test]
fn leap_right_index_tip_pose_by_hand() {
    let hand = LeapHand::load(HandSide::Right);
    let realtip = hand.model.link("realtip").unwrap();
    for q4 in [
        [0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.7, 0.0],
        [-0.4, 1.1, 0.7, 0.9],
        [0.9, -0.3, -0.5, 2.0],
    ] {
        let mut q = [0.0; 16];
        q[..4].copy_from_slice(&q4);
        let by_hand = leap_right_index_tip_by_hand(q4);
        let poses = hand.model.fk_vec(&q);
        let model_t = to_v3(poses[realtip].t);
        let (dt, dr) = (
            max_abs_v(&model_t, &by_hand.t),
            max_abs_m(&quat_matrix(poses[realtip].r), &by_hand.r),
        );
        assert!(
            dt < 1e-12 && dr < 1e-12,
            "q {q4:?}: model {model_t:?} vs hand {:?} ({dt:e}, {dr:e})",
            by_hand.t
        );
        // The hand's index tip point (fingertip link + offset) is the realtip origin.
        let tip = to_v3(hand.tips[0].at(&poses));
        assert!(
            max_abs_v(&tip, &by_hand.t) < 1e-12,
            "q {q4:?}: tip {tip:?} vs {:?}",
            by_hand.t
        );
    }
    // Joint "2" moves the tip: the q = 0 and "2" = 0.7 poses really differ.
    let (a, b) = (
        leap_right_index_tip_by_hand([0.0; 4]),
        leap_right_index_tip_by_hand([0.0, 0.0, 0.7, 0.0]),
    );
    assert!(max_abs_v(&a.t, &b.t) > 0.01, "{:?} {:?}", a.t, b.t);
}

/// Points fixed to links: (link, point in the link frame).
type Points = Vec<(LinkId, DVec3)>;

#[test]
fn single_joint_rotation_moves_points_on_circles() {
    let panda = Panda::load();
    let [right, left] = hands();
    let tips = |h: &LeapHand| {
        h.tips
            .iter()
            .map(|t| (t.link, t.offset))
            .collect::<Vec<_>>()
    };
    let flange_points = vec![
        (panda.flange, DVec3::ZERO),
        (panda.flange, DVec3::new(0.05, 0.02, 0.1)),
    ];
    let sim = sim_left();
    let robots: [(&Model, urdf::Urdf, Points); 4] = [
        (&panda.model, parse_ok(PANDA_URDF), flange_points),
        (&right.model, parse_ok(LEAP_RIGHT_URDF), tips(&right)),
        (&left.model, mirrored_right_urdf(), tips(&left)),
        (&sim.model, parse_ok(LEAP_LEFT_URDF), tips(&sim)),
    ];
    let mut rng = Rng(21);
    let mut checked = 0;
    for (model, parsed, points) in &robots {
        for _ in 0..8 {
            let q = rng.within_limits(model);
            let before = model.fk_vec(&q);
            for j in 0..model.dof() {
                let child = model.joint_child(j);
                let joint = parsed
                    .joints
                    .iter()
                    .find(|u| u.name == model.joint_names()[j])
                    .unwrap();
                // The joint axis in the root frame: the parent link's pose, then the URDF origin,
                // then the URDF axis (composed here with the test's own matrices).
                let parent = before[model.parent(child).unwrap()];
                let parent_r = quat_matrix(parent.r);
                let c = DVec3::from_array(mat_vec(&parent_r, &to_v3(joint.origin.t))) + parent.t;
                let joint_r = mat_mul(&parent_r, &quat_matrix(joint.origin.r));
                let axis = DVec3::from_array(mat_vec(&joint_r, &to_v3(joint.axis)));
                assert!(
                    (before[child].t - c).length() < 1e-12,
                    "the child origin is on the axis"
                );

                let angle = rng.uniform(-1.5, 1.5);
                let mut q2 = q.clone();
                q2[j] += angle;
                let after = model.fk_vec(&q2);
                for &(link, offset) in points {
                    let (p0, p1) = (before[link].point(offset), after[link].point(offset));
                    if !model.moves(j, link) {
                        assert_eq!(p0, p1, "joint {j} does not move {}", model.link_name(link));
                        continue;
                    }
                    let (p0, p1) = (p0 - c, p1 - c);
                    let (u, v) = (p0 - axis * p0.dot(axis), p1 - axis * p1.dot(axis));
                    assert!(
                        (p0.dot(axis) - p1.dot(axis)).abs() < 1e-12,
                        "height along the axis changed"
                    );
                    assert!(
                        (u.length() - v.length()).abs() < 1e-12,
                        "distance to the axis changed"
                    );
                    if u.length() < 1e-3 {
                        continue; // the point is (nearly) on the axis: the angle is ill-defined
                    }
                    // Right-handed about the URDF axis.
                    let turned = u.cross(v).dot(axis).atan2(u.dot(v));
                    assert!(
                        (turned - angle).abs() < 1e-9,
                        "{} joint {}: turned {turned} for {angle}",
                        model.name(),
                        model.joint_names()[j]
                    );
                    checked += 1;
                }
            }
        }
    }
    assert!(checked > 300, "{checked}");
}

// =============================================================================================
// 3. Structure of the shipped robots.

/// DOMAIN.md: per finger [abduction, MCP flexion, PIP, DIP]; the thumb's four joints.
const FINGER_LIMITS: [[f64; 2]; 4] = [
    [-1.047, 1.047],
    [-0.314, 2.23],
    [-0.506, 1.885],
    [-0.366, 2.042],
];
const THUMB_LIMITS: [[f64; 2]; 4] = [
    [-0.349, 2.094],
    [-0.47, 2.443],
    [-1.20, 1.90],
    [-1.34, 1.88],
];

fn domain_limits() -> Vec<[f64; 2]> {
    (0..16)
        .map(|j| {
            if j < 12 {
                FINGER_LIMITS[j % 4]
            } else {
                THUMB_LIMITS[j - 12]
            }
        })
        .collect()
}

#[test]
fn leap_models_have_16_joints_in_motor_order() {
    for hand in hands() {
        let m = &hand.model;
        assert_eq!(m.dof(), 16);
        let names: Vec<String> = (0..16).map(|i| i.to_string()).collect();
        assert_eq!(m.joint_names(), names.as_slice());
        assert!(m.lower().iter().chain(m.upper()).all(|v| v.is_finite()));
    }
}

#[test]
fn right_leap_limits_match_domain() {
    let hand = LeapHand::load(HandSide::Right);
    for (j, [lo, hi]) in domain_limits().into_iter().enumerate() {
        assert_eq!(
            (hand.model.lower()[j], hand.model.upper()[j]),
            (lo, hi),
            "joint {j}"
        );
    }
}

#[test]
fn left_leap_limits_are_the_right_ones_with_the_reversed_joints_negated() {
    let hand = LeapHand::load(HandSide::Left);
    for (j, [lo, hi]) in domain_limits().into_iter().enumerate() {
        let expected = if LEFT_REVERSED_JOINTS.contains(&j) {
            (-hi, -lo)
        } else {
            (lo, hi)
        };
        assert_eq!(
            (hand.model.lower()[j], hand.model.upper()[j]),
            expected,
            "joint {j}"
        );
    }
}

#[test]
fn sim_left_urdf_limits_match_domain_except_the_thumb_base() {
    // LEAP_Hand_Sim's left URDF agrees with DOMAIN.md except for thumb joints "12" and "13", whose
    // ranges are negated there: [-2.094, 0.349] and [-2.443, 0.47].
    let hand = sim_left();
    for (j, [lo, hi]) in domain_limits().into_iter().enumerate() {
        let expected = if j == 12 || j == 13 {
            (-hi, -lo)
        } else {
            (lo, hi)
        };
        assert_eq!(
            (hand.model.lower()[j], hand.model.upper()[j]),
            expected,
            "joint {j}"
        );
    }
}

/// The movable joints from the palm to a link, root first.
fn chain(model: &Model, link: LinkId) -> Vec<usize> {
    let mut out = Vec::new();
    let mut at = Some(link);
    while let Some(l) = at {
        if let Some(j) = model.joint_of(l) {
            out.push(j);
        }
        at = model.parent(l);
    }
    out.reverse();
    out
}

#[test]
fn leap_kinematic_chain_order() {
    // DOMAIN.md: palm -> "1" -> "0" -> PIP -> DIP for the fingers.
    for hand in hands() {
        for (finger, (&[a, f, p, d], tip)) in
            FINGER_JOINTS.iter().zip(&hand.tips).take(3).enumerate()
        {
            assert_eq!(
                chain(&hand.model, tip.link),
                vec![f, a, p, d],
                "{:?} finger {finger}",
                hand.side
            );
        }
    }
    // The thumb: palm -> "12" -> "13" -> "14" -> "15" in the right URDF and its mirror, but
    // LEAP_Hand_Sim's left URDF has the first two the other way round (palm -> "13" -> "12" ->
    // ...), which is why the IK's left hand is the mirrored right one.
    let [right, left] = hands();
    assert_eq!(
        chain(&right.model, right.tips[3].link),
        vec![12, 13, 14, 15]
    );
    assert_eq!(chain(&left.model, left.tips[3].link), vec![12, 13, 14, 15]);
    let sim = sim_left();
    assert_eq!(chain(&sim.model, sim.tips[3].link), vec![13, 12, 14, 15]);
}

#[test]
fn each_fingertip_depends_only_on_its_own_finger() {
    let mut rng = Rng(31);
    for hand in hands() {
        let m = &hand.model;
        let mut jac = vec![DVec3::ZERO; 16];
        for _ in 0..20 {
            let q = rng.within_limits(m);
            let poses = m.fk_vec(&q);
            for (finger, tip) in hand.tips.iter().enumerate() {
                m.point_jacobian(&poses, tip.link, tip.at(&poses), &mut jac);
                for (j, col) in jac.iter().enumerate() {
                    if FINGER_JOINTS[finger].contains(&j) {
                        assert!(m.moves(j, tip.link));
                        assert!(
                            col.length() > 1e-6,
                            "{:?} finger {finger} joint {j}: {col:?}",
                            hand.side
                        );
                    } else {
                        assert!(!m.moves(j, tip.link));
                        assert_eq!(
                            *col,
                            DVec3::ZERO,
                            "{:?} finger {finger} joint {j}",
                            hand.side
                        );
                    }
                }
            }
        }
    }
}

/// `jointN: limit: lower/upper/velocity/effort` from franka_ros's joint_limits.yaml, by hand.
fn franka_yaml_limits() -> Vec<(String, [f64; 4])> {
    let text = include_str!("../robots/panda/joint_limits_franka_ros.yaml");
    let mut out: Vec<(String, [f64; 4])> = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap();
        if line.trim().is_empty() {
            continue;
        }
        let (key, value) = line.split_once(':').expect("key: value");
        let (key, value) = (key.trim(), value.trim());
        if !line.starts_with(' ') {
            out.push((key.to_string(), [f64::NAN; 4]));
            continue;
        }
        let slot = ["lower", "upper", "velocity", "effort"]
            .iter()
            .position(|k| *k == key);
        if let Some(slot) = slot {
            out.last_mut().expect("a joint before its limits").1[slot] =
                value.parse().expect("a number");
        }
    }
    out
}

#[test]
fn panda_limits_match_franka_ros_yaml() {
    let panda = Panda::load();
    let m = &panda.model;
    assert_eq!(m.dof(), 7);
    let yaml = franka_yaml_limits();
    assert_eq!(yaml.len(), 7);
    for (j, (name, [lower, upper, velocity, effort])) in yaml.iter().enumerate() {
        assert_eq!(*name, format!("joint{}", j + 1));
        assert_eq!(m.joint_names()[j], format!("panda_{name}"));
        assert_eq!(m.lower()[j], *lower, "{name} lower");
        assert_eq!(m.upper()[j], *upper, "{name} upper");
        assert_eq!(m.velocity_limits()[j], *velocity, "{name} velocity");
        assert!(effort.is_finite() && *effort > 0.0);
    }
    // The effort limits are in the URDF too.
    let parsed = parse_ok(PANDA_URDF);
    for (j, (name, limits)) in yaml.iter().enumerate() {
        let joint = &parsed.joints[j];
        assert_eq!(joint.name, format!("panda_{name}"));
        assert_eq!(joint.limit.unwrap().effort, limits[3], "{name} effort");
    }
}

/// Reflection through the palm's x-z plane (y negated).
fn mirror(v: DVec3) -> DVec3 {
    DVec3::new(v.x, -v.y, v.z)
}

/// The left-hand joint of the right hand's joint `j` (the same place in the mirrored chain): the
/// left URDF's thumb has "13" next to the palm and "12" after it, the right's the other way round.
fn left_joint_of(j: usize) -> usize {
    match j {
        12 => 13,
        13 => 12,
        j => j,
    }
}

/// Right-hand joint values as the left hand's, so the left hand is (nearly) the mirror image:
/// mirroring a rotation about axis `a` gives a rotation about `-mirror(a)`. The flexion axes (along
/// the palm's y) keep their angle; the abduction and thumb-base axes (the left URDF's axes are
/// `+mirror(a)` there) change sign.
fn right_to_left(q: &[f64]) -> Vec<f64> {
    let mut out = q.to_vec();
    for j in [0, 4, 8, 12, 13] {
        out[left_joint_of(j)] = -q[j];
    }
    out
}

/// For every right-hand joint at q = 0: the sign relating its angle to the left joint's (from the
/// axis directions), and the distance between the left joint's axis and the mirrored right axis,
/// once the finger's fingertip is made to coincide (so a shift of the whole finger does not count).
fn mirror_axis_offsets(right: &LeapHand, left: &LeapHand) -> [(f64, f64); 16] {
    let zero = [0.0; 16];
    let (pr, pl) = (right.model.fk_vec(&zero), left.model.fk_vec(&zero));
    let mut out = [(0.0, 0.0); 16];
    for (j, slot) in out.iter_mut().enumerate() {
        let finger = j / 4;
        let shift = left.tips[finger].at(&pl) - mirror(right.tips[finger].at(&pr));
        let (cr, cl) = (
            pr[right.model.joint_child(j)],
            pl[left.model.joint_child(left_joint_of(j))],
        );
        // Both URDFs have axis "0 0 -1" on every joint.
        let (ar, al) = (mirror(cr.r * DVec3::NEG_Z), cl.r * DVec3::NEG_Z);
        let d = cl.t - (mirror(cr.t) + shift);
        *slot = (-ar.dot(al), (d - al * d.dot(al)).length());
    }
    out
}

#[test]
fn the_mirrored_left_hand_is_exactly_the_mirror_image_of_the_right() {
    // With the reversed joints negated, every link of the left model is the reflection of the
    // right's, and so are the Jacobians (with the reversed columns negated).
    let [right, left] = hands();
    let mut rng = Rng(43);
    for _ in 0..100 {
        let q = rng.within_limits(&right.model);
        let mut q_left = q.clone();
        for j in LEFT_REVERSED_JOINTS {
            q_left[j] = -q[j];
        }
        assert!(left.model.within_limits(&q_left, 0.0));
        let (pr, pl) = (right.model.fk_vec(&q), left.model.fk_vec(&q_left));
        for (a, b) in pr.iter().zip(&pl) {
            assert!((mirror(a.t) - b.t).length() < 1e-12);
        }
        for f in 0..4 {
            let (tr, tl) = (right.tips[f].at(&pr), left.tips[f].at(&pl));
            assert!((mirror(tr) - tl).length() < 1e-12, "finger {f}");
            let (mut jr, mut jl) = (vec![DVec3::ZERO; 16], vec![DVec3::ZERO; 16]);
            right
                .model
                .point_jacobian(&pr, right.tips[f].link, tr, &mut jr);
            left.model
                .point_jacobian(&pl, left.tips[f].link, tl, &mut jl);
            for j in 0..16 {
                let sign = if LEFT_REVERSED_JOINTS.contains(&j) {
                    -1.0
                } else {
                    1.0
                };
                assert!(
                    (mirror(jr[j]) * sign - jl[j]).length() < 1e-12,
                    "finger {f} joint {j}"
                );
            }
        }
    }
    // The capsules mirror too, and the rest pose is the mirrored one.
    let (pr, pl) = (
        right.model.fk_vec(&right.rest),
        left.model.fk_vec(&left.rest),
    );
    for (cr, cl) in right.capsules.iter().zip(&left.capsules) {
        assert!((mirror(pr[cr.link].point(cr.a)) - pl[cl.link].point(cl.a)).length() < 1e-12);
        assert!((mirror(pr[cr.link].point(cr.b)) - pl[cl.link].point(cl.b)).length() < 1e-12);
    }
}

#[test]
fn sim_left_urdf_is_nearly_the_mirror_image_of_the_right() {
    // LEAP_Hand_Sim's own left URDF against the right hand: close, but not the same model.
    let right = LeapHand::load(HandSide::Right);
    let left = sim_left();
    let zero = [0.0; 16];

    // The joint axes: the flexion axes are exact mirrors (angle sign +1, offset < 1e-12 m); the
    // abduction axes are mirrored with the opposite angle sign and sit 1.8 mm off the mirror of the
    // right's; the thumb-base axes (right "12", "13" = left "13", "12") also flip sign, 0.6 and
    // 0.63 mm off.
    let axes = mirror_axis_offsets(&right, &left);
    for (j, (sign, offset)) in axes.iter().enumerate() {
        let flips = [0, 4, 8, 12, 13].contains(&j);
        assert!(
            (sign - if flips { -1.0 } else { 1.0 }).abs() < 1e-12,
            "joint {j}: {sign}"
        );
        let expected = match j {
            0 | 4 | 8 => 1.8e-3,
            12 => 0.2e-3f64.hypot(0.6e-3),
            13 => 0.6e-3,
            _ => 0.0,
        };
        assert!(
            (offset - expected).abs() < 1e-9,
            "joint {j}: axis offset {offset}"
        );
    }

    // At q = 0 the index, middle and ring tips are mirror images (the CAD numbers carry ~1e-9 m of
    // noise); the left index-to-thumb vector is the mirrored right's plus (0, 2.4, 0.6) mm.
    let (r0, l0) = (right.tip_positions(&zero), left.tip_positions(&zero));
    let rel = |t: &[DVec3; 4], k: usize| t[k] - t[0];
    let offsets_at_zero = [1, 2, 3].map(|k| rel(&l0, k) - mirror(rel(&r0, k)));
    println!("index-relative mirror deviation at q = 0, m: {offsets_at_zero:?}");
    assert!(
        offsets_at_zero[0].length() < 1e-8 && offsets_at_zero[1].length() < 1e-8,
        "{offsets_at_zero:?}"
    );
    assert!(
        (offsets_at_zero[2] - DVec3::new(0.0, 2.4e-3, 0.6e-3)).length() < 1e-8,
        "{offsets_at_zero:?}"
    );

    let mut rng = Rng(41);
    let flexion = [1, 2, 3, 5, 6, 7, 9, 10, 11, 14, 15];
    let (mut worst_flex, mut worst_tip, mut worst_rel, mut worst_same_q) =
        (0.0f64, [0.0f64; 4], 0.0f64, 0.0f64);
    for _ in 0..300 {
        // Each tip's displacement from its q = 0 place, left against mirrored right.
        let displacement_error = |q_right: &[f64], q_left: &[f64]| -> [DVec3; 4] {
            let (r, l) = (right.tip_positions(q_right), left.tip_positions(q_left));
            [0, 1, 2, 3].map(|k| (l[k] - l0[k]) - mirror(r[k] - r0[k]))
        };

        // Flexion joints only (abduction and thumb base at 0): the same q, exact mirror images.
        let mut q = vec![0.0; 16];
        for &j in &flexion {
            q[j] = rng.uniform(right.model.lower()[j], right.model.upper()[j]);
        }
        let e = displacement_error(&q, &q);
        worst_flex = e.iter().map(|v| v.length()).fold(worst_flex, f64::max);

        // Every joint, within the right hand's limits, in the left's conventions: each offset axis
        // turned by theta adds at most |2 sin(theta/2)| times its offset (exactly that for a
        // finger, whose only offset axis is the abduction).
        let q = rng.within_limits(&right.model);
        let q_left = right_to_left(&q);
        let e = displacement_error(&q, &q_left);
        for (finger, joints) in FINGER_JOINTS.iter().enumerate() {
            let bound: f64 = joints
                .iter()
                .map(|&j| 2.0 * (q[j] / 2.0).sin().abs() * axes[j].1)
                .sum();
            let err = e[finger].length();
            assert!(
                err <= bound + 1e-9,
                "finger {finger}: {err} > {bound} at {q:?}"
            );
            if finger < 3 {
                assert!(
                    (err - bound).abs() < 1e-9,
                    "finger {finger}: {err} vs {bound}"
                );
            }
            worst_tip[finger] = worst_tip[finger].max(err);
        }
        // The index-relative vectors: their q = 0 offset plus the two tips' errors.
        let (r, l) = (right.tip_positions(&q), left.tip_positions(&q_left));
        for k in 1..4 {
            let d = (rel(&l, k) - mirror(rel(&r, k))).length();
            assert!(d <= offsets_at_zero[k - 1].length() + e[k].length() + e[0].length() + 1e-9);
            worst_rel = worst_rel.max(d);
        }

        // The same q in both hands is no mirror image once abduction or the thumb base moves.
        let (l_same, r) = (left.tip_positions(&q), right.tip_positions(&q));
        let d = (1..4)
            .map(|k| (rel(&l_same, k) - mirror(rel(&r, k))).length())
            .fold(0.0, f64::max);
        worst_same_q = worst_same_q.max(d);
    }
    println!("flexion only, same q: max tip displacement deviation {worst_flex:e} m");
    println!(
        "all joints, mapped q: max tip displacement deviation (index, middle, ring, thumb) m: {worst_tip:?}"
    );
    println!("all joints, mapped q: max index-relative deviation {worst_rel:e} m");
    println!("all joints, same q: max index-relative deviation {worst_same_q:e} m");
    assert!(worst_flex < 1e-9, "{worst_flex}");
    // 2 sin(1.047 / 2) * 1.8 mm = 1.8 mm at most for a finger.
    assert!(worst_tip[..3].iter().all(|e| *e < 1.8e-3), "{worst_tip:?}");
    assert!(worst_same_q > 0.05, "{worst_same_q}");
}

#[test]
fn leap_rest_pose_is_within_limits() {
    for hand in hands() {
        assert!(
            hand.model.within_limits(&hand.rest, 0.0),
            "{:?}: rest {:?}",
            hand.side,
            hand.rest
        );
    }
}

#[test]
fn right_rest_pose_is_within_limits() {
    let hand = LeapHand::load(HandSide::Right);
    assert!(hand.model.within_limits(&hand.rest, 0.0));
}

// =============================================================================================
// 4. URDF errors name the place.

#[track_caller]
fn assert_error(text: &str, line: u32, needles: &[&str]) -> UrdfError {
    let e = parse_err(text);
    assert_eq!(e.source_name, "inline.urdf");
    assert_eq!(e.line, line, "{e}");
    for needle in needles {
        assert!(e.message.contains(needle), "`{needle}` not in: {e}");
    }
    let shown = e.to_string();
    assert!(
        shown.starts_with(&format!("inline.urdf:{}:{}: ", e.line, e.column)),
        "{shown}"
    );
    e
}

#[test]
fn error_not_well_formed_xml() {
    let e = assert_error(
        "<robot name=\"r\">\n  <link name=\"a\">\n</robot>\n",
        3,
        &["not well-formed XML"],
    );
    assert_eq!(e.column, 1);
    let e = assert_error(
        "<robot name=\"r\">\n  <link name=\"a\"/>\n  <link name=\"b\" x=\"1\" x=\"2\"/>\n</robot>",
        3,
        &["not well-formed XML"],
    );
    assert!(e.column > 1, "{e}");
}

#[test]
fn error_root_is_not_robot() {
    let e = assert_error(
        "<?xml version=\"1.0\"?>\n<model name=\"r\">\n</model>\n",
        2,
        &["<model>", "not <robot>"],
    );
    assert_eq!(e.column, 1);
}

const LINKS_AB: &str = "<robot name=\"r\">\n  <link name=\"a\"/>\n  <link name=\"b\"/>\n";

#[test]
fn error_joint_with_undeclared_parent_link() {
    let text = format!(
        "{LINKS_AB}  <joint name=\"elbow\" type=\"fixed\">\n    <parent link=\"ghost\"/>\n    <child link=\"b\"/>\n  </joint>\n</robot>\n"
    );
    let e = assert_error(&text, 4, &["elbow", "parent link `ghost`", "not declared"]);
    assert_eq!(e.column, 3);
    // The same for the child.
    let text = format!(
        "{LINKS_AB}  <joint name=\"ok\" type=\"fixed\">\n    <parent link=\"a\"/>\n    <child link=\"b\"/>\n  </joint>\n  \
         <joint name=\"wrist\" type=\"fixed\">\n    <parent link=\"b\"/>\n    <child link=\"nowhere\"/>\n  </joint>\n</robot>\n"
    );
    assert_error(&text, 8, &["wrist", "child link `nowhere`"]);
}

#[test]
fn error_duplicate_link() {
    let e = assert_error(
        "<robot name=\"r\">\n  <link name=\"a\"/>\n  <link name=\"b\"/>\n  <link name=\"a\"/>\n</robot>\n",
        4,
        &["link `a`", "declared twice"],
    );
    assert_eq!(e.column, 3);
}

#[test]
fn error_two_roots() {
    let text = format!(
        "{LINKS_AB}  <link name=\"c\"/>\n  <joint name=\"j\" type=\"fixed\">\n    <parent link=\"a\"/>\n    <child link=\"b\"/>\n  </joint>\n</robot>\n"
    );
    assert_error(&text, 1, &["exactly one root link", "found 2", "a, c"]);
}

#[test]
fn error_revolute_without_limit() {
    let text = format!(
        "{LINKS_AB}  <joint name=\"knee\" type=\"revolute\">\n    <parent link=\"a\"/>\n    <child link=\"b\"/>\n    \
         <axis xyz=\"0 0 1\"/>\n  </joint>\n</robot>\n"
    );
    assert_error(&text, 4, &["knee", "needs <limit>"]);
    // A prismatic joint too.
    let text = text.replace("revolute", "prismatic");
    assert_error(&text, 4, &["knee", "needs <limit>"]);
}

#[test]
fn error_non_numeric_xyz() {
    let text = format!(
        "{LINKS_AB}  <joint name=\"j\" type=\"fixed\">\n    <parent link=\"a\"/>\n    <child link=\"b\"/>\n    \
         <origin xyz=\"0 abc 0\" rpy=\"0 0 0\"/>\n  </joint>\n</robot>\n"
    );
    let e = assert_error(&text, 7, &["`xyz`", "`abc`", "not a finite number"]);
    assert_eq!(e.column, 5);
    // Too few numbers, and a non-finite one.
    assert_error(
        &text.replace("0 abc 0", "0 1"),
        7,
        &["`xyz=\"0 1\"`", "needs 3 numbers"],
    );
    assert_error(
        &text.replace("0 abc 0", "0 inf 0"),
        7,
        &["`inf`", "not a finite number"],
    );
}

#[test]
fn error_mimic_joint() {
    let text = format!(
        "{LINKS_AB}  <link name=\"c\"/>\n  <joint name=\"j1\" type=\"continuous\">\n    <parent link=\"a\"/>\n    \
         <child link=\"b\"/>\n  </joint>\n  <joint name=\"j2\" type=\"continuous\">\n    <parent link=\"b\"/>\n    \
         <child link=\"c\"/>\n    <mimic joint=\"j1\" multiplier=\"1\"/>\n  </joint>\n</robot>\n"
    );
    let e = assert_error(&text, 12, &["j2", "<mimic>", "not supported"]);
    assert_eq!(e.column, 5);
}

#[test]
fn error_unknown_joint_type() {
    let text = format!(
        "{LINKS_AB}  <joint name=\"base\" type=\"floating\">\n    <parent link=\"a\"/>\n    <child link=\"b\"/>\n  </joint>\n</robot>\n"
    );
    assert_error(&text, 4, &["base", "type `floating`", "not supported"]);
}

const TWO_JOINTS: &str = "<robot name=\"two\">\n  <link name=\"a\"/>\n  <link name=\"b\"/>\n  <link name=\"c\"/>\n  \
     <joint name=\"j1\" type=\"continuous\">\n    <parent link=\"a\"/>\n    <child link=\"b\"/>\n  </joint>\n  \
     <joint name=\"j2\" type=\"continuous\">\n    <parent link=\"b\"/>\n    <child link=\"c\"/>\n  </joint>\n</robot>\n";

#[test]
fn model_order_naming_an_unknown_joint() {
    let urdf = parse_ok(TWO_JOINTS);
    match Model::from_urdf(&urdf, Some(&["j1", "j3"])) {
        Err(e @ ModelError::UnknownJoint { .. }) => {
            let ModelError::UnknownJoint { robot, name, known } = &e else {
                unreachable!()
            };
            assert_eq!(
                (robot.as_str(), name.as_str(), known.as_str()),
                ("two", "j3", "j1, j2")
            );
            assert!(e.to_string().contains("no movable joint named `j3`"), "{e}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn model_order_missing_or_repeating_a_joint() {
    let urdf = parse_ok(TWO_JOINTS);
    match Model::from_urdf(&urdf, Some(&["j2"])) {
        Err(e @ ModelError::BadOrder { .. }) => {
            assert!(e.to_string().contains("`j1` appears 0 times"), "{e}");
            assert!(
                e.to_string().contains("each of the 2 movable joints"),
                "{e}"
            );
        }
        other => panic!("{other:?}"),
    }
    match Model::from_urdf(&urdf, Some(&["j1", "j2", "j1"])) {
        Err(e @ ModelError::BadOrder { .. }) => {
            assert!(e.to_string().contains("`j1` appears 2 times"), "{e}")
        }
        other => panic!("{other:?}"),
    }
    // A chosen order is honoured.
    let m = Model::from_urdf(&urdf, Some(&["j2", "j1"])).unwrap();
    assert_eq!(m.joint_names(), ["j2", "j1"]);
    assert_eq!(m.link_name(m.joint_child(0)), "c");
}

// =============================================================================================
// 5. Prismatic and continuous joints.

/// base -(slider: prismatic along "0 2 0", origin (1, 0, 0) yawed by pi/2)-> carriage
///      -(wheel: continuous about z, origin (0, 0, 0.5))-> wheel -(fixed (0.2, 0, 0))-> rim
///      -(spin: continuous about x, with a <limit> naming lower/upper)-> hub
const SLIDER_WHEEL: &str = r#"<robot name="cart">
  <link name="base"/>
  <link name="carriage"/>
  <link name="wheel"/>
  <link name="rim"/>
  <link name="hub"/>
  <joint name="slider" type="prismatic">
    <origin xyz="1 0 0" rpy="0 0 1.5707963267948966"/>
    <parent link="base"/>
    <child link="carriage"/>
    <axis xyz="0 2 0"/>
    <limit lower="-0.25" upper="0.5" velocity="0.3" effort="100"/>
  </joint>
  <joint name="wheel" type="continuous">
    <origin xyz="0 0 0.5"/>
    <parent link="carriage"/>
    <child link="wheel"/>
    <axis xyz="0 0 1"/>
    <limit velocity="2" effort="5"/>
  </joint>
  <joint name="rim" type="fixed">
    <origin xyz="0.2 0 0"/>
    <parent link="wheel"/>
    <child link="rim"/>
  </joint>
  <joint name="spin" type="continuous">
    <parent link="rim"/>
    <child link="hub"/>
    <limit lower="-1" upper="1" velocity="3" effort="1"/>
  </joint>
</robot>
"#;

#[test]
fn prismatic_and_continuous_joints() {
    let urdf = parse_ok(SLIDER_WHEEL);
    let kinds: Vec<JointType> = urdf.joints.iter().map(|j| j.kind).collect();
    assert_eq!(
        kinds,
        [
            JointType::Prismatic,
            JointType::Continuous,
            JointType::Fixed,
            JointType::Continuous
        ]
    );
    assert_eq!(urdf.joints[0].axis, DVec3::Y, "the axis is normalised");
    assert_eq!(urdf.joints[3].axis, DVec3::X, "x by default");
    let m = Model::from_urdf(&urdf, None).unwrap();
    assert_eq!(m.joint_names(), ["slider", "wheel", "spin"]);
    assert_eq!((m.lower()[0], m.upper()[0]), (-0.25, 0.5));
    assert_eq!(m.velocity_limits()[0], 0.3);
    for j in [1, 2] {
        assert_eq!(
            (m.lower()[j], m.upper()[j]),
            (f64::NEG_INFINITY, f64::INFINITY),
            "{}",
            m.joint_names()[j]
        );
    }
    assert!(m.within_limits(&[0.1, 1e6, -1e6], 0.0));
    assert!(!m.within_limits(&[0.6, 0.0, 0.0], 0.0));

    let (carriage, wheel, rim, hub) = (
        m.link("carriage").unwrap(),
        m.link("wheel").unwrap(),
        m.link("rim").unwrap(),
        m.link("hub").unwrap(),
    );
    for (s, w, p) in [
        (0.0, 0.0, 0.0),
        (0.3, 0.0, 0.0),
        (-0.2, 0.8, 0.0),
        (0.45, -2.5, 1.3),
        (0.1, 7.0, -4.0),
    ] {
        let poses = m.fk_vec(&[s, w, p]);
        // By hand: the carriage frame is yawed by 90 degrees (x -> y, y -> -x) at (1, 0, 0); the
        // slide along its y is along base -x.
        let carriage_t = [1.0 - s, 0.0, 0.0];
        let carriage_r = rot_z(FRAC_PI_2);
        // The wheel joint 0.5 above the carriage, turning about z: total yaw pi/2 + w.
        let wheel_t = [1.0 - s, 0.0, 0.5];
        let wheel_r = rot_z(FRAC_PI_2 + w);
        // The rim 0.2 along the wheel's x: direction (cos(pi/2 + w), sin(pi/2 + w), 0).
        let yaw = FRAC_PI_2 + w;
        let rim_t = [1.0 - s + 0.2 * yaw.cos(), 0.2 * yaw.sin(), 0.5];
        // The hub spins about the rim's x.
        let hub_r = mat_mul(&wheel_r, &rot_x(p));
        for (link, t, r) in [
            (carriage, carriage_t, carriage_r),
            (wheel, wheel_t, wheel_r),
            (rim, rim_t, wheel_r),
            (hub, rim_t, hub_r),
        ] {
            let pose: Iso = poses[link];
            assert!(
                max_abs_v(&to_v3(pose.t), &t) < 1e-12,
                "{} at {s},{w},{p}: {:?} vs {t:?}",
                m.link_name(link),
                pose.t
            );
            assert!(
                max_abs_m(&quat_matrix(pose.r), &r) < 1e-12,
                "{} at {s},{w},{p}",
                m.link_name(link)
            );
        }
        // Prismatic Jacobian column: the slide direction; its angular part is zero.
        let mut lin = [DVec3::ZERO; 3];
        let mut ang = [DVec3::ZERO; 3];
        m.frame_jacobian(&poses, hub, poses[hub].t, &mut lin, &mut ang);
        assert!((lin[0] - DVec3::NEG_X).length() < 1e-12, "{:?}", lin[0]);
        assert_eq!(ang[0], DVec3::ZERO);
        assert!(
            (ang[1] - DVec3::Z).length() < 1e-12
                && (ang[2] - poses[hub].r * DVec3::X).length() < 1e-12
        );
    }
    // A whole turn of a continuous joint comes back to the same pose.
    let (a, b) = (
        m.fk_vec(&[0.1, 0.4, 0.2]),
        m.fk_vec(&[0.1, 0.4 + 2.0 * PI, 0.2 - 4.0 * PI]),
    );
    assert!((a[hub].t - b[hub].t).length() < 1e-12);
    assert!(max_abs_m(&quat_matrix(a[hub].r), &quat_matrix(b[hub].r)) < 1e-12);
}

#[test]
fn continuous_joint_keeps_its_velocity_limit() {
    let m = Model::from_urdf(&parse_ok(SLIDER_WHEEL), None).unwrap();
    assert_eq!(m.velocity_limits(), [0.3, 2.0, 3.0]);
}
