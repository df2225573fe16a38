//! `capture.sim_rig`: the simulated DexCap human-side rig, the default source so that every
//! graph runs without hardware.
//!
//! A scripted person sits at a table, reaches for a box with the right hand, grasps it (the
//! fingers close joint after joint until they touch it), lifts it, puts it back, lets go and
//! returns to rest, once every `cycle_s`; the left hand idles. The node publishes what the real
//! rig does: the chest T265 pose, the two wrist poses, the two 21-joint glove hands, and RGB-D
//! frames from the chest L515 (colour on every tick, aligned depth on every `depth_every`-th),
//! rendered by ray casting the same scene with parry3d, so poses, joints, depth and colour
//! agree. Every sample is stamped with the tick time, at which its data was true, and the output
//! is a pure function of the seed and the time since the first tick.
//!
//! Frames (see [`scene`]): every stream is in the world frame, the chest T265's pose at start
//! (+x right, +y up, +z back, pitched down by `mount_pitch_deg` with the rig, so the first chest
//! pose is the identity). The camera frame `camera` is the L515's optical frame (+x right, +y
//! down, +z forward; OpenCV), the chest frame composed with [`CAMERA_IN_CHEST`], R = diag(1, -1,
//! -1), t = (0, 0.076, 0) m. Pixel (u, v) looks along ((u - cx) / fx, (v - cy) / fy, 1); depth is
//! z along the optical axis in millimetres, 0 for no return. The level table top is, in the
//! world frame, the plane `n . p = -below_chest_m` with `n = (0, cos pitch, sin pitch)`. A wrist
//! pose is the hand frame of [`hand_model`] at the glove's wrist joint (joint 0; the glove T265's
//! mounting offset is taken as calibrated out).
//!
//! The scene state is computed in microseconds; the frame is rendered by [`Renderer`] without
//! allocating, straight into the loaned shared-memory slice, in about 5 ms at 1280x720 on one
//! core (`cargo bench -p dexflow-operators --bench sim_rig_render`). The grasp is solved and the
//! buffers allocated once, in `start`.
//!
//! ```
//! use dexflow_operators::sources::sim_rig::SimRig;
//! let d = dexflow_runtime::host::describe::<SimRig>(&serde_json::json!({ "seed": 3 })).unwrap();
//! let names: Vec<_> = d.outputs.iter().map(|o| o.name.as_str()).collect();
//! assert_eq!(names, ["chest", "left_wrist", "right_wrist", "left_hand", "right_hand", "rgbd"]);
//! assert_eq!(d.outputs[5].max_slice_len, Some(1280 * 720 * 5));
//! ```

mod config;
pub mod footprint;
pub mod grasp;
pub mod hand_model;
mod render;
mod rigid;
pub mod scene;
pub mod script;
pub mod tremor;

pub use config::{
    DEXCAP_INTRINSICS, DEXCAP_SIZE, IntrinsicsConfig, NoiseConfig, ObjectConfig, SimRigConfig,
    TableConfig,
};
pub use render::{AMBIENT, BACKGROUND, LIGHT_ROOM, OBJECT, Renderer, SKIN, TABLE, TABLE_SQUARE_M};
pub use rigid::{Rigid, xyzw};
pub use scene::{CAMERA_IN_CHEST, Scene, SceneState};

use dexflow_runtime::operator::*;
use dexflow_schemas::{
    COLOR_RGB8, DEPTH_U16_MM, FrameName, HAND_JOINTS, HandJoints, Intrinsics, Message, Pose,
    RgbdFrame, RgbdHeader, Side,
};
use serde::{Deserialize, Serialize};

use hand_model::HandJointPoses;

const WORLD: FrameName = FrameName::new("world");
const CAMERA: FrameName = FrameName::new("camera");
const CHILD: [FrameName; 3] = [
    FrameName::new("chest"),
    FrameName::new("left_wrist"),
    FrameName::new("right_wrist"),
];

/// What a `capture.sim_rig` node hands over on hot swap: where the script is.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SimRigState {
    /// Tick time at which the script started (0: not started).
    pub t0_ns: u64,
    /// Frames rendered so far (the depth cadence counts from them).
    pub frames: u64,
}

/// The simulated DexCap human-side rig (operator kind `capture.sim_rig`); see the
/// [module documentation](self).
#[derive(Debug)]
pub struct SimRig {
    config: SimRigConfig,
    intrinsics: Intrinsics,
    chest: Output<Pose>,
    wrists: [Output<Pose>; 2],
    hands: [Output<HandJoints>; 2],
    rgbd: SliceOutput<RgbdFrame>,
    scene: Option<Scene>,
    renderer: Option<Renderer>,
    t0_ns: Option<u64>,
    frames: u64,
}

impl SimRig {
    /// The config in use.
    pub fn config(&self) -> &SimRigConfig {
        &self.config
    }
    /// The colour intrinsics in use (depth is aligned to colour).
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }
    /// The scene (after `start`).
    pub fn scene(&self) -> Option<&Scene> {
        self.scene.as_ref()
    }
    /// Seconds of script at tick time `now_ns` (0 before the first tick).
    pub fn script_time(&self, now_ns: u64) -> f64 {
        self.t0_ns
            .map_or(0.0, |t0| now_ns.saturating_sub(t0) as f64 * 1e-9)
    }
}

fn pose_message(child: FrameName, pose: &Rigid, now: u64) -> Pose {
    let mut p = Pose::zeroed();
    p.header.capture_ns = now;
    p.frame_id = WORLD;
    p.child_frame_id = child;
    p.position = pose.translation.to_array();
    p.orientation = pose.quat_xyzw();
    p
}

fn hand_message(side: Side, joints: &HandJointPoses, now: u64) -> HandJoints {
    let mut m = HandJoints::zeroed();
    m.header.capture_ns = now;
    m.frame_id = WORLD;
    m.side = side as u32;
    for j in 0..HAND_JOINTS {
        m.positions[j] = joints.positions[j].as_vec3().to_array();
        m.orientations[j] = xyzw(joints.orientations[j]).map(|v| v as f32);
    }
    m
}

impl Operator for SimRig {
    const KIND: &'static str = "capture.sim_rig";
    type Config = SimRigConfig;
    type State = SimRigState;

    fn new(config: SimRigConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        config.validate()?;
        let intrinsics = config.resolved_intrinsics();
        let max_len = RgbdHeader::max_len(config.width, config.height);
        Ok(Self {
            intrinsics,
            chest: ports.output("chest"),
            wrists: [ports.output("left_wrist"), ports.output("right_wrist")],
            hands: [ports.output("left_hand"), ports.output("right_hand")],
            rgbd: ports.slice_output("rgbd", max_len),
            config,
            scene: None,
            renderer: None,
            t0_ns: None,
            frames: 0,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        // The grasp is solved and the buffers are allocated here, once, not on the hot path.
        self.scene = Some(Scene::new(&self.config));
        self.renderer = Some(Renderer::new(
            self.config.width,
            self.config.height,
            self.intrinsics,
            self.config.max_depth_m,
        ));
        Ok(())
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let now = ctx.now_ns();
        let t0 = *self.t0_ns.get_or_insert(now);
        let t = now.saturating_sub(t0) as f64 * 1e-9;
        let (Some(scene), Some(renderer)) = (&self.scene, &mut self.renderer) else {
            return Err(StepError::Fault("capture.sim_rig stepped before start"));
        };
        let state = scene.state_at(t);

        ctx.send(&self.chest, &pose_message(CHILD[0], &state.chest, now))?;
        for side in [Side::Left, Side::Right] {
            let i = side as usize;
            let hand = state.hand(side);
            ctx.send(
                &self.wrists[i],
                &pose_message(CHILD[1 + i], &hand.wrist(), now),
            )?;
            ctx.send(&self.hands[i], &hand_message(side, hand, now))?;
        }

        let with_depth = self
            .frames
            .is_multiple_of(u64::from(self.config.depth_every));
        let color_len = renderer.color_len();
        let len = color_len + if with_depth { renderer.depth_len() } else { 0 };
        let (width, height, intrinsics) = (self.config.width, self.config.height, self.intrinsics);
        ctx.send_slice(&self.rgbd, len, |h, bytes| {
            h.header.capture_ns = now;
            h.frame_id = CAMERA;
            h.width = width;
            h.height = height;
            h.color_encoding = COLOR_RGB8;
            h.depth_encoding = DEPTH_U16_MM;
            h.has_depth = u32::from(with_depth);
            h.depth_capture_ns = if with_depth { now } else { 0 };
            h.depth_scale_m = 0.001;
            h.intrinsics = intrinsics;
            let (colour, depth) = bytes.split_at_mut(color_len);
            renderer.render(scene, &state, colour, with_depth.then_some(depth));
        })?;
        self.frames += 1;
        Ok(Step::Continue)
    }

    fn freeze(&self) -> SimRigState {
        SimRigState {
            t0_ns: self.t0_ns.unwrap_or(0),
            frames: self.frames,
        }
    }

    fn thaw(&mut self, state: SimRigState) {
        if state.t0_ns != 0 {
            self.t0_ns = Some(state.t0_ns);
        }
        self.frames = state.frames;
    }
}
