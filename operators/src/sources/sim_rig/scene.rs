//! The simulated world: table, object, chest rig and two hands, and its state at any time.
//!
//! Frames. The *room* frame is level: origin at the chest T265 at start, +x right, +y up, +z
//! backwards (the T265 convention, levelled). The *world* frame, in which every stream is
//! published, is the chest T265's pose at start (DOMAIN.md); the rig is pitched down by
//! `mount_pitch_deg`, so `world_from_room` is a rotation about +x by that angle and the table
//! is tilted in world coordinates. The *camera* frame is the L515's optical frame: +x right,
//! +y down, +z along the optical axis (OpenCV convention); it is the chest frame composed with
//! the fixed extrinsic R = diag(1, -1, -1), t = (0, 0.076, 0) m ([`CAMERA_IN_CHEST`]).

use dexflow_schemas::Side;
use glam::{DQuat, DVec3};

use super::config::SimRigConfig;
use super::grasp::close_on_box;
use super::hand_model::{self, HandAngles, HandJointPoses, PALM_CENTER, PALM_HALF_EXTENTS};
use super::rigid::Rigid;
use super::script::{Phase, min_jerk, phase_at, stage};
use super::tremor::{SplitMix64, Tremor3};

/// The L515's optical frame in the chest T265's frame (DOMAIN.md): R = diag(1, -1, -1),
/// t = (0, 0.076, 0) m.
pub const CAMERA_IN_CHEST: Rigid = Rigid::new(
    DQuat::from_xyzw(1.0, 0.0, 0.0, 0.0),
    DVec3::new(0.0, 0.076, 0.0),
);

/// Gap left between the palm and the object's face at the grasp, metres.
const PALM_GAP: f64 = 0.002;
/// How far the open hand starts beside the object before sliding onto it (dorsal, back), metres.
const PREGRASP_OFFSET: DVec3 = DVec3::new(-0.02, 0.07, 0.0);
/// Height of the arc a reaching hand follows above the straight line, metres.
const REACH_ARC: f64 = 0.04;

/// Finger angles of a relaxed hand.
const RELAXED: HandAngles = HandAngles::uniform([0.22, 0.35, 0.2], [0.8, 0.25, 0.15], 0.5);
/// Finger angles of the hand opened to grasp.
const OPEN: HandAngles = HandAngles::uniform([0.05, 0.08, 0.05], [0.0, 0.05, 0.05], 0.05);

/// The level table top, room frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table {
    /// Height of the top, metres (negative: below the chest).
    pub top_y: f64,
    /// Half width, metres (x in `[-half_width, half_width]`).
    pub half_width: f64,
    /// Near and far edges as room z, metres (z in `[far_z, near_z]`; forward is -z).
    pub near_z: f64,
    /// Far edge, room z.
    pub far_z: f64,
}

/// Everything about the scene that does not change with time; [`Scene::state_at`] gives the rest.
/// The state is a pure function of the config and the time.
///
/// ```
/// use dexflow_operators::sources::sim_rig::{Scene, SimRigConfig};
/// use dexflow_operators::sources::sim_rig::script::Phase;
/// let scene = Scene::new(&SimRigConfig::default());
/// let lifted = scene.state_at(5.0); // 8 s episodes: the object is held up at 5 s
/// assert_eq!(lifted.phase, Phase::Hold);
/// let (up, _) = scene.table_plane_world();
/// let rise = up.dot(lifted.object.translation - scene.state_at(0.0).object.translation);
/// assert!((rise - 0.15).abs() < 1e-9);
/// ```
#[derive(Debug, Clone)]
pub struct Scene {
    /// Length of one episode, seconds.
    pub cycle_s: f64,
    /// Rotation from the level room frame to the world frame (the chest's pose at start).
    pub world_from_room: Rigid,
    /// The table, room frame.
    pub table: Table,
    /// Half extents of the object box (width, height, depth), metres.
    pub object_half_extents: DVec3,
    /// The object's resting pose, room frame.
    pub object_rest: Rigid,
    /// Where the object sits in the right hand's frame while held.
    pub object_in_hand: Rigid,
    /// The right wrist's poses, room frame: at rest, beside the object, grasping, lifted.
    right_rest: Rigid,
    right_pregrasp: Rigid,
    right_grasp: Rigid,
    right_lifted: Rigid,
    left_rest: Rigid,
    /// Finger angles: relaxed, open, closed on the object.
    relaxed: HandAngles,
    open: HandAngles,
    closed: HandAngles,
    breathing: Breathing,
    chest_position: Tremor3,
    chest_rotation: Tremor3,
    wrist_position: [Tremor3; 2],
    wrist_rotation: [Tremor3; 2],
}

/// Slow chest motion: breathing and postural sway, seeded phases.
#[derive(Debug, Clone, Copy)]
struct Breathing {
    phase: [f64; 4],
}

/// The state of the scene at one instant, world frame.
#[derive(Debug, Clone, Copy)]
pub struct SceneState {
    /// Seconds since the start of the script.
    pub t_s: f64,
    /// The phase of the episode.
    pub phase: Phase,
    /// Progress through the phase, `[0, 1]`.
    pub progress: f64,
    /// The chest T265's pose.
    pub chest: Rigid,
    /// The L515 optical frame's pose.
    pub camera: Rigid,
    /// The hands' joints, left then right.
    pub hands: [HandJointPoses; 2],
    /// The object's pose (its centre; axes width, height, depth).
    pub object: Rigid,
    /// Whether the right hand holds the object (it moves with the hand).
    pub held: bool,
}

impl SceneState {
    /// The joints of one hand.
    pub fn hand(&self, side: Side) -> &HandJointPoses {
        &self.hands[side as usize]
    }
}

/// Where the object sits in the right hand's frame at the grasp: the palm flat on the object's
/// right face, the knuckles just beyond its front face (so the fingers wrap round that face)
/// and the thumb over its back face.
fn object_in_right_hand(half: DVec3) -> Rigid {
    // Object axes in the hand frame: its width along the hand's +Y (the palm faces -Y), its
    // height along -Z (the little finger is down) and its depth along -X.
    let rotation = DQuat::from_mat3(&glam::DMat3::from_cols(
        DVec3::Y,
        DVec3::NEG_Z,
        DVec3::NEG_X,
    ));
    // The front face lies one finger radius (and a little) behind the index knuckle, so the
    // proximal bones can turn through a right angle in front of it.
    let knuckle = hand_model::rest_joint(Side::Right, 1, 0);
    let front = knuckle.x - hand_model::BONE_RADII[5] - 0.0015;
    let palm_y = PALM_CENTER[1] - PALM_HALF_EXTENTS[1] - PALM_GAP;
    // The hand's lowest part is about 0.05 m below its centre line: keep it off the table.
    let below = (0.05 - half.y).max(0.0);
    Rigid::new(
        rotation.normalize(),
        DVec3::new(front - half.z, palm_y - half.x, below),
    )
}

/// A hand frame in the room: fingers along `forward`, back of the hand towards `dorsal`.
fn hand_frame(forward: DVec3, dorsal: DVec3, position: DVec3) -> Rigid {
    let x = forward.normalize();
    let y = (dorsal - x * dorsal.dot(x)).normalize();
    let z = x.cross(y);
    Rigid::new(
        DQuat::from_mat3(&glam::DMat3::from_cols(x, y, z)).normalize(),
        position,
    )
}

impl Scene {
    /// The scene of a validated config.
    pub fn new(c: &SimRigConfig) -> Self {
        let pitch = c.mount_pitch_deg.to_radians();
        let world_from_room = Rigid::from_rotation(DQuat::from_rotation_x(pitch));
        let table = Table {
            top_y: -c.table.below_chest_m,
            half_width: 0.5 * c.table.width_m,
            near_z: -c.table.edges_m[0],
            far_z: -c.table.edges_m[1],
        };
        let [w, h, d] = c.object.size_m;
        let half = DVec3::new(0.5 * w, 0.5 * h, 0.5 * d);
        let object_rest = Rigid::from_translation(DVec3::new(
            c.object.position_m[0],
            table.top_y + half.y,
            -c.object.position_m[1],
        ));
        let object_in_hand = object_in_right_hand(half);
        let right_grasp = object_rest.then(&object_in_hand.inverse());
        let right_pregrasp = right_grasp.then(&Rigid::from_translation(PREGRASP_OFFSET));
        let right_lifted = Rigid::new(
            right_grasp.rotation,
            right_grasp.translation + DVec3::Y * c.object.lift_m,
        );
        let rest_y = table.top_y + 0.045;
        let right_rest = hand_frame(
            DVec3::new(-0.3, -0.05, -1.0),
            DVec3::Y,
            DVec3::new(0.22, rest_y, -0.35),
        );
        let left_rest = hand_frame(
            DVec3::new(0.3, -0.05, -1.0),
            DVec3::Y,
            DVec3::new(-0.20, rest_y, -0.35),
        );
        let closed = close_on_box(Side::Right, &OPEN, &object_in_hand.inverse(), half);

        let mut rng = SplitMix64::new(c.seed ^ 0x5EED_D3C0_CA95_0001);
        let breathing = Breathing {
            phase: [
                rng.uniform(0.0, core::f64::consts::TAU),
                rng.uniform(0.0, core::f64::consts::TAU),
                rng.uniform(0.0, core::f64::consts::TAU),
                rng.uniform(0.0, core::f64::consts::TAU),
            ],
        };
        let pos = c.noise.position_m;
        let rot = c.noise.rotation_deg.to_radians();
        let chest_position = Tremor3::new(&mut rng, pos, 0.2, 2.0);
        let chest_rotation = Tremor3::new(&mut rng, rot, 0.2, 2.0);
        let wrist_position = [
            Tremor3::new(&mut rng, pos, 0.3, 3.0),
            Tremor3::new(&mut rng, pos, 0.3, 3.0),
        ];
        let wrist_rotation = [
            Tremor3::new(&mut rng, rot, 0.3, 3.0),
            Tremor3::new(&mut rng, rot, 0.3, 3.0),
        ];
        Self {
            cycle_s: c.cycle_s,
            world_from_room,
            table,
            object_half_extents: half,
            object_rest,
            object_in_hand,
            right_rest,
            right_pregrasp,
            right_grasp,
            right_lifted,
            left_rest,
            relaxed: RELAXED,
            open: OPEN,
            closed,
            breathing,
            chest_position,
            chest_rotation,
            wrist_position,
            wrist_rotation,
        }
    }

    /// The table plane in the world frame as (unit normal pointing up, offset): points on it
    /// satisfy `normal . p == offset`.
    pub fn table_plane_world(&self) -> (DVec3, f64) {
        let n = self.world_from_room.apply_vector(DVec3::Y);
        (n, self.table.top_y)
    }

    /// The finger angles the right hand closes to on the object.
    pub fn closed_angles(&self) -> &HandAngles {
        &self.closed
    }

    /// The chest's pose in the world frame: breathing and sway, identity at `t = 0`.
    fn chest_at(&self, t: f64) -> Rigid {
        use core::f64::consts::TAU;
        let p = &self.breathing.phase;
        let wave = |f: f64, phase: f64| (TAU * f * t + phase).sin() - phase.sin();
        let breath = wave(0.25, p[0]);
        let sway = wave(0.11, p[1]);
        let nod = wave(0.07, p[2]);
        let roll = wave(0.09, p[3]);
        // Breathing moves the chest forward and up; sway turns and shifts it.
        let translation = DVec3::new(0.004 * sway, 0.0015 * breath, -0.003 * breath)
            + self.chest_position.at(t)
            - self.chest_position.at(0.0);
        let rotvec = DVec3::new(0.004 * breath + 0.004 * nod, 0.012 * sway, 0.004 * roll)
            + self.chest_rotation.at(t)
            - self.chest_rotation.at(0.0);
        Rigid::new(DQuat::from_scaled_axis(rotvec), translation)
    }

    fn jitter(&self, side: Side, nominal: &Rigid, t: f64) -> Rigid {
        let i = side as usize;
        Rigid::new(
            (DQuat::from_scaled_axis(self.wrist_rotation[i].at(t)) * nominal.rotation).normalize(),
            nominal.translation + self.wrist_position[i].at(t),
        )
    }

    /// Finger angles part way (`x` in `[0, 1]`) from open to closed, joint after joint.
    fn closing(&self, x: f64) -> HandAngles {
        let mut a = self.open;
        for f in 0..hand_model::FINGERS {
            let from = &self.open.fingers[f];
            let to = &self.closed.fingers[f];
            let o = stage(x, 0.0, 0.5);
            a.fingers[f].opposition = from.opposition + (to.opposition - from.opposition) * o;
            for k in 0..3 {
                let s = stage(x, 0.2 * k as f64, 0.6 + 0.2 * k as f64);
                a.fingers[f].flex[k] = from.flex[k] + (to.flex[k] - from.flex[k]) * s;
            }
        }
        a
    }

    /// The right wrist (nominal, room frame), its finger angles, and whether it holds the object.
    fn right_hand_at(&self, phase: Phase, x: f64) -> (Rigid, HandAngles, bool) {
        let s = min_jerk(x);
        let arc = |a: &Rigid, b: &Rigid| {
            let mut r = a.lerp(b, s);
            r.translation.y += REACH_ARC * (core::f64::consts::PI * s).sin();
            r
        };
        match phase {
            Phase::Rest => (self.right_rest, self.relaxed, false),
            Phase::Reach => (
                arc(&self.right_rest, &self.right_pregrasp),
                lerp_angles(&self.relaxed, &self.open, s),
                false,
            ),
            Phase::Approach => (
                self.right_pregrasp.lerp(&self.right_grasp, s),
                self.open,
                false,
            ),
            Phase::Close => (self.right_grasp, self.closing(x), false),
            Phase::Lift => (
                self.right_grasp.lerp(&self.right_lifted, s),
                self.closed,
                true,
            ),
            Phase::Hold => (self.right_lifted, self.closed, true),
            Phase::Lower => (
                self.right_lifted.lerp(&self.right_grasp, s),
                self.closed,
                true,
            ),
            Phase::Release => (self.right_grasp, self.closing(1.0 - x), false),
            Phase::Withdraw => (
                self.right_grasp.lerp(&self.right_pregrasp, s),
                self.open,
                false,
            ),
            Phase::Return => (
                arc(&self.right_pregrasp, &self.right_rest),
                lerp_angles(&self.open, &self.relaxed, s),
                false,
            ),
        }
    }

    /// The left hand idles: it rests, drifting a little, fingers stirring.
    fn left_hand_at(&self, t: f64) -> (Rigid, HandAngles) {
        use core::f64::consts::TAU;
        let u = TAU * t / self.cycle_s;
        let mut wrist = self.left_rest;
        wrist.translation += DVec3::new(
            0.01 * u.sin(),
            0.006 * (1.0 - u.cos()),
            0.008 * (2.0 * u).sin(),
        );
        let mut a = self.relaxed;
        let stir = 0.08 * (1.0 - (3.0 * u).cos());
        for f in 1..hand_model::FINGERS {
            a.fingers[f].flex[0] += stir;
            a.fingers[f].flex[1] += 0.5 * stir;
        }
        (wrist, a)
    }

    /// The scene at `t_s` seconds after the start of the script.
    pub fn state_at(&self, t_s: f64) -> SceneState {
        let (phase, x) = phase_at(t_s, self.cycle_s);
        let chest = self.chest_at(t_s);
        let camera = chest.then(&CAMERA_IN_CHEST);
        let w = &self.world_from_room;

        let (right_nominal, right_angles, held) = self.right_hand_at(phase, x);
        let right_wrist = w.then(&self.jitter(Side::Right, &right_nominal, t_s));
        let (left_nominal, left_angles) = self.left_hand_at(t_s);
        let left_wrist = w.then(&self.jitter(Side::Left, &left_nominal, t_s));
        // The held object follows the hand's intended motion; the jitter is the hand's own.
        let object_room = if held {
            right_nominal.then(&self.object_in_hand)
        } else {
            self.object_rest
        };
        SceneState {
            t_s,
            phase,
            progress: x,
            chest,
            camera,
            hands: [
                hand_model::forward(Side::Left, &left_wrist, &left_angles),
                hand_model::forward(Side::Right, &right_wrist, &right_angles),
            ],
            object: w.then(&object_room),
            held,
        }
    }
}

fn lerp_angles(a: &HandAngles, b: &HandAngles, s: f64) -> HandAngles {
    let mut out = *a;
    for f in 0..hand_model::FINGERS {
        let (fa, fb) = (&a.fingers[f], &b.fingers[f]);
        out.fingers[f].opposition = fa.opposition + (fb.opposition - fa.opposition) * s;
        for k in 0..3 {
            out.fingers[f].flex[k] = fa.flex[k] + (fb.flex[k] - fa.flex[k]) * s;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sources::sim_rig::grasp::finger_clearance;
    use crate::sources::sim_rig::hand_model::{BONE_RADII, FINGERS, finger_chain};

    fn tip_gap(scene: &Scene, angles: &HandAngles, finger: usize) -> f64 {
        let hand_in_object = scene.object_in_hand.inverse();
        let (p, _) = finger_chain(Side::Right, finger, &angles.fingers[finger]);
        let tip = hand_in_object.apply(p[3]);
        let q = tip.abs() - scene.object_half_extents;
        q.max(DVec3::ZERO).length() + q.max_element().min(0.0) - BONE_RADII[4 * finger + 3]
    }

    #[test]
    fn the_chest_defines_the_world_at_start() {
        let scene = Scene::new(&SimRigConfig::default());
        let s = scene.state_at(0.0);
        assert_eq!(s.chest, Rigid::IDENTITY);
        assert_eq!(s.camera, CAMERA_IN_CHEST);
        assert!(
            scene.state_at(3.0).chest.translation.length() > 1e-4,
            "it breathes"
        );
    }

    #[test]
    fn the_closed_hand_touches_the_object_with_every_fingertip() {
        let scene = Scene::new(&SimRigConfig::default());
        for f in 0..FINGERS {
            let gap = tip_gap(&scene, &scene.closed, f);
            assert!(
                (-0.001..=0.004).contains(&gap),
                "finger {f}: skin {gap} m off the surface"
            );
        }
        // Other boxes within the accepted sizes: every fingertip within 2 cm.
        for size in [
            [0.03, 0.07, 0.03],
            [0.10, 0.25, 0.06],
            [0.05, 0.09, 0.04],
            [0.10, 0.07, 0.03],
        ] {
            let mut c = SimRigConfig::default();
            c.object.size_m = size;
            let scene = Scene::new(&c);
            for f in 0..FINGERS {
                let gap = tip_gap(&scene, &scene.closed, f);
                assert!(
                    (-0.001..=0.02).contains(&gap),
                    "{size:?}, finger {f}: {gap}"
                );
            }
        }
    }

    #[test]
    fn closing_never_pushes_a_finger_into_the_object() {
        for size in [[0.07, 0.12, 0.05], [0.03, 0.07, 0.03], [0.10, 0.25, 0.06]] {
            let mut c = SimRigConfig::default();
            c.object.size_m = size;
            let scene = Scene::new(&c);
            let hand_in_object = scene.object_in_hand.inverse();
            for k in 0..=200 {
                let a = scene.closing(k as f64 / 200.0);
                for f in 0..FINGERS {
                    let d = finger_clearance(
                        Side::Right,
                        f,
                        &a.fingers[f],
                        &hand_in_object,
                        scene.object_half_extents,
                    );
                    // `finger_clearance` is 0 when touching or inside; touching is allowed only
                    // at the end of the closing.
                    assert!(d > 0.0 || k == 200, "{size:?}: finger {f} at {k}/200");
                }
            }
        }
    }

    #[test]
    fn the_motion_is_continuous_through_phases_and_episodes() {
        let scene = Scene::new(&SimRigConfig::default());
        let dt = 1.0 / 240.0;
        let mut last = scene.state_at(0.0);
        for k in 1..(2.0 * scene.cycle_s / dt) as usize {
            let s = scene.state_at(k as f64 * dt);
            for side in 0..2 {
                for j in 0..dexflow_schemas::HAND_JOINTS {
                    let step =
                        (s.hands[side].positions[j] - last.hands[side].positions[j]).length();
                    // A hand moves well under 2 m/s.
                    assert!(step < 2.0 * dt, "t {}: joint {j} jumps {step} m", s.t_s);
                }
            }
            assert!((s.object.translation - last.object.translation).length() < 2.0 * dt);
            last = s;
        }
    }

    #[test]
    fn the_table_plane_is_level_in_the_room() {
        let c = SimRigConfig::default();
        let scene = Scene::new(&c);
        let (n, offset) = scene.table_plane_world();
        let p = c.mount_pitch_deg.to_radians();
        assert!((n - DVec3::new(0.0, p.cos(), p.sin())).length() < 1e-12);
        assert_eq!(offset, -c.table.below_chest_m);
        // The object stands on it.
        let o = scene.state_at(0.0).object;
        assert!((n.dot(o.translation) - offset - scene.object_half_extents.y).abs() < 1e-9);
    }
}
