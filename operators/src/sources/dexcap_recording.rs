//! `capture.dexcap_recording`: plays a folder recorded by the DexCap code release, so existing
//! data runs through a graph exactly as a live capture would.
//!
//! # The folder
//! DexCap's `data_recording.py` writes one folder per frame, `frame_0/`, `frame_1/`, ...:
//!
//! | file | content | output |
//! |---|---|---|
//! | `pose.txt` | 4x4 pose of the chest T265 in the world frame | `chest` |
//! | `pose_2.txt` | 4x4 pose of the left-wrist T265 | `left_wrist` |
//! | `pose_3.txt` | 4x4 pose of the right-wrist T265 | `right_wrist` |
//! | `left_hand_joint.txt`, `right_hand_joint.txt` | 21x3 glove joint positions, m | `left_hand`, `right_hand` |
//! | `left_hand_joint_ori.txt`, `right_hand_joint_ori.txt` | 21x4 joint quaternions x, y, z, w | (same) |
//! | `color_image.jpg` | colour, 1280x720 | `rgbd` |
//! | `depth_image.png` | aligned depth, uint16 mm (optional: without it `has_depth` is 0) | `rgbd` |
//!
//! Which pose file is which T265 is not stated in the paper; the mapping above is the one the
//! DexCap README gives (`pose.txt` chest, `pose_2.txt` left hand, `pose_3.txt` right hand). It is
//! the default of [`PoseFiles`] and can be changed per graph (`pose_files:`).
//!
//! # Timing
//! The node is periodic (`rate_hz: 60` plays at DexCap's capture rate). Each step publishes the
//! next frame on all six outputs with `capture_ns` (and `origin_ns`) = the step's time: the
//! recording keeps no timestamps, so the replay time is the only honest stamp. Frames are played
//! in order of `i` (gaps in the numbering are played without a pause); after the last frame the
//! node ends cleanly ([`Step::Done`]), or starts over with `loop: true`.
//!
//! # Decoding off the hot path
//! A 1280x720 JPEG plus PNG takes several milliseconds to decode, so `start()` spawns
//! `decode_threads` workers (default 2, each taking every n-th frame) that decode up to
//! `prefetch_frames` frames ahead into preallocated slots; a step only copies the next ready frame
//! into the loaned samples (no decoding, no allocation, no blocking, no lock). When the next frame
//! is not ready in time the tick publishes nothing and counts `frame_not_ready`; the frame comes on
//! a later tick (playback stretches, no frame is lost).
//!
//! # Errors
//! Every problem names the file, and the line for text: a missing or empty folder, missing frame
//! files, tables of the wrong shape, non-numbers, NaN, a pose matrix that is not a rigid transform,
//! a corrupt JPEG or PNG, an image of another size than `width` x `height`, a depth PNG that is not
//! 16-bit greyscale.
//! - The first frame is read in `start()`: if it is bad, the node fails to start with the error.
//! - A bad frame later is skipped: its tick publishes nothing, it is counted under the reject
//!   reason `corrupt_frame` (`dexflow top` shows it) and its error is printed by housekeeping. A
//!   long recording with one damaged frame still plays; in loop mode the error is printed once
//!   and the frame counted on every pass.

mod files;
mod prefetch;

use std::path::PathBuf;
use std::sync::mpsc::TryRecvError;

use dexflow_runtime::operator::*;
use dexflow_schemas::{
    COLOR_RGB8, DEPTH_U16_MM, FrameName, HandJoints, Header, Intrinsics, Message, Pose, RgbdFrame,
    RgbdHeader, Side,
};
use schemars::JsonSchema;
use serde::Deserialize;

use files::{Frame, FrameFiles};
use prefetch::{Plan, Prefetch, Ready};

/// The colour intrinsics DexCap uses for the L515 at 1280x720 (pixels).
pub const DEXCAP_INTRINSICS: Intrinsics = Intrinsics {
    fx: 898.2010,
    fy: 897.8667,
    cx: 657.4981,
    cy: 364.3095,
};

/// A pose matrix whose rotation part differs from orthonormal by more than this (largest element
/// of `RᵀR - I`) is refused as not rigid.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// Frame of the poses: the chest T265's pose at the start of the recording.
pub const WORLD_FRAME: &str = "world";
/// Child frames of the `chest`, `left_wrist` and `right_wrist` poses.
pub const POSE_FRAMES: [&str; 3] = ["chest", "left_wrist", "right_wrist"];
/// Frames of the left and right glove joints (DexCap records them in each glove's palm frame).
pub const HAND_FRAMES: [&str; 2] = ["left_palm", "right_palm"];
/// Frame of the RGB-D images.
pub const CAMERA_FRAME: &str = "chest_camera";

/// Which file of a frame folder holds which T265 pose.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseFiles {
    /// The chest T265 (defines the world frame). Default `pose.txt`.
    #[serde(default = "chest_file")]
    pub chest: String,
    /// The T265 on the left glove. Default `pose_2.txt`.
    #[serde(default = "left_file")]
    pub left_wrist: String,
    /// The T265 on the right glove. Default `pose_3.txt`.
    #[serde(default = "right_file")]
    pub right_wrist: String,
}

impl Default for PoseFiles {
    fn default() -> Self {
        Self {
            chest: chest_file(),
            left_wrist: left_file(),
            right_wrist: right_file(),
        }
    }
}

fn chest_file() -> String {
    "pose.txt".into()
}
fn left_file() -> String {
    "pose_2.txt".into()
}
fn right_file() -> String {
    "pose_3.txt".into()
}

/// Pinhole intrinsics of the colour camera, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsConfig {
    /// Focal length x.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

impl Default for IntrinsicsConfig {
    fn default() -> Self {
        let k = DEXCAP_INTRINSICS;
        Self {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
        }
    }
}

/// Config of [`DexcapRecording`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DexcapRecordingConfig {
    /// The recording folder (the one holding `frame_0/`, `frame_1/`, ...). A relative path is
    /// resolved against the working directory of the node, which is the directory `dexflow run`
    /// was started in; an absolute path is used as is.
    pub path: String,
    /// First frame to play: the `i` of `frame_<i>` (default: the lowest in the folder).
    #[serde(default)]
    pub first_frame: Option<u64>,
    /// Last frame to play, inclusive (default: the highest in the folder).
    #[serde(default)]
    pub last_frame: Option<u64>,
    /// Start over after the last frame instead of ending the node.
    #[serde(default, rename = "loop")]
    pub loop_playback: bool,
    /// Which file holds which T265 pose (default: DexCap's `pose.txt` chest, `pose_2.txt` left
    /// wrist, `pose_3.txt` right wrist).
    #[serde(default)]
    pub pose_files: PoseFiles,
    /// Read the glove tables and publish `left_hand` / `right_hand` (DexCap writes them when
    /// recording with `--store_hand`). With `false` those outputs do not exist.
    #[serde(default = "yes")]
    pub hands: bool,
    /// Image width every frame must have, pixels (default 1280).
    #[serde(default = "default_width")]
    pub width: u32,
    /// Image height every frame must have, pixels (default 720).
    #[serde(default = "default_height")]
    pub height: u32,
    /// Colour intrinsics put in every frame (default: DexCap's for 1280x720).
    #[serde(default)]
    pub intrinsics: IntrinsicsConfig,
    /// Decoded frames held ahead of the step, shared among the decode threads, at least one
    /// each (1..=64, default 4).
    #[serde(default = "default_prefetch")]
    pub prefetch_frames: usize,
    /// Threads decoding frames ahead of the step, each taking every n-th frame (1..=8, default 2:
    /// one thread needs about half of the 16.7 ms period for a 1280x720 JPEG and PNG, too close
    /// for a busy machine).
    #[serde(default = "default_decode_threads")]
    pub decode_threads: usize,
}

fn yes() -> bool {
    true
}
fn default_width() -> u32 {
    1280
}
fn default_height() -> u32 {
    720
}
fn default_prefetch() -> usize {
    4
}
fn default_decode_threads() -> usize {
    2
}

/// Largest accepted image side, pixels.
const MAX_SIDE: u32 = 8192;
/// How long `start()` waits for the decode threads to fill their rings (well inside the node's
/// default 10 s ready timeout).
const FILL_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(3);

/// Plays a DexCap recording folder: poses, glove joints and RGB-D, one frame per step.
///
/// Outputs: `chest`, `left_wrist`, `right_wrist` ([`Pose`]), `left_hand`, `right_hand`
/// ([`HandJoints`], unless `hands: false`), `rgbd` ([`RgbdFrame`]: colour, then depth when the
/// frame has a depth image). See the [module documentation](self) for the folder layout, timing and
/// error handling.
///
/// `new` only checks the config (the checker calls it); the folder is opened in `start()`:
///
/// ```
/// use dexflow_operators::sources::dexcap_recording::DexcapRecording;
///
/// let config = serde_json::json!({ "path": "/no/such/recording", "loop": true });
/// let d = dexflow_runtime::host::describe::<DexcapRecording>(&config).unwrap();
/// let outputs: Vec<_> = d.outputs.iter().map(|p| p.name.as_str()).collect();
/// assert_eq!(outputs, ["chest", "left_wrist", "right_wrist", "left_hand", "right_hand", "rgbd"]);
/// // The RGB-D slice has room for 1280x720 colour and depth.
/// assert_eq!(d.outputs[5].max_slice_len, Some(1280 * 720 * 5));
/// ```
#[derive(Debug)]
pub struct DexcapRecording {
    config: DexcapRecordingConfig,
    poses: [Output<Pose>; 3],
    hands: Option<[Output<HandJoints>; 2]>,
    rgbd: SliceOutput<RgbdFrame>,
    corrupt: RejectReason,
    not_ready: RejectReason,
    prefetch: Option<Prefetch>,
    /// Message templates, filled once so that a step only copies.
    pose_msgs: [Pose; 3],
    hand_msgs: [HandJoints; 2],
    rgbd_header: RgbdHeader,
    counts: Counts,
    done: bool,
    /// Housekeeping's progress through the skipped-frame messages and counters.
    printed_messages: usize,
    printed_not_ready: u64,
    printed_summary: bool,
}

/// What the node has done so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// Frames published.
    pub published: u64,
    /// Frames skipped because a file was missing or corrupt (also the `corrupt_frame` rejects).
    pub skipped: u64,
    /// Ticks without a decoded frame ready (also the `frame_not_ready` rejects).
    pub not_ready: u64,
}

impl DexcapRecording {
    /// The counters of published, skipped and late frames.
    pub fn counts(&self) -> Counts {
        self.counts
    }

    /// Why frames were skipped, one line each naming the file (first pass only in loop mode).
    pub fn skipped_frames(&self) -> Vec<String> {
        self.prefetch
            .as_ref()
            .and_then(|p| p.messages.lock().ok().map(|m| m.clone()))
            .unwrap_or_default()
    }

    /// The recording folder as the node resolves it (relative to the working directory).
    pub fn folder(&self) -> PathBuf {
        let p = PathBuf::from(&self.config.path);
        if p.is_absolute() {
            p
        } else {
            std::env::current_dir().map(|d| d.join(&p)).unwrap_or(p)
        }
    }

    fn publish(&self, ctx: &Ctx<'_>, frame: &Frame) -> Result<(), StepError> {
        let now = ctx.now_ns();
        let header = Header {
            seq: 0,
            capture_ns: now,
            origin_ns: now,
            publish_ns: 0,
        };
        // Every output is attempted, so one failing port does not hide the frame on the others.
        let mut result = Ok(());
        let mut keep = |r: Result<(), StepError>| {
            if result.is_ok() {
                result = r;
            }
        };
        for ((out, template), (position, orientation)) in
            self.poses.iter().zip(&self.pose_msgs).zip(&frame.poses)
        {
            let mut p = *template;
            p.header = header;
            p.position = *position;
            p.orientation = *orientation;
            keep(ctx.send(out, &p));
        }
        if let Some(outs) = &self.hands {
            for ((out, template), hand) in outs.iter().zip(&self.hand_msgs).zip(&frame.hands) {
                let mut h = *template;
                h.header = header;
                h.positions = hand.positions;
                h.orientations = hand.orientations;
                keep(ctx.send(out, &h));
            }
        }
        let mut rh = self.rgbd_header;
        rh.header = header;
        if frame.has_depth {
            rh.has_depth = 1;
            rh.depth_encoding = DEPTH_U16_MM;
            rh.depth_capture_ns = now;
        }
        let color = rh.color_len();
        let depth = rh.depth_len();
        keep(ctx.send_slice(&self.rgbd, color + depth, |h, bytes| {
            *h = rh;
            bytes[..color].copy_from_slice(&frame.color[..color]);
            bytes[color..color + depth].copy_from_slice(&frame.depth[..depth]);
        }));
        result
    }
}

fn invalid(field: &str, message: impl Into<String>) -> InitError {
    InitError::config(field, message)
}

fn check_file_name(field: &str, name: &str) -> Result<(), InitError> {
    if name.is_empty() || name.contains('/') || name == "." || name == ".." {
        return Err(invalid(
            "pose_files",
            format!(
                "`{field}` must be a file name inside a frame folder, e.g. `pose.txt`, not `{name}`"
            ),
        ));
    }
    Ok(())
}

impl Operator for DexcapRecording {
    const KIND: &'static str = "capture.dexcap_recording";
    type Config = DexcapRecordingConfig;
    type State = ();

    fn new(config: DexcapRecordingConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if config.path.trim().is_empty() {
            return Err(invalid(
                "path",
                "must name the recording folder (the one holding frame_0/, frame_1/, ...)",
            ));
        }
        for (field, v) in [("width", config.width), ("height", config.height)] {
            if v == 0 || v > MAX_SIDE {
                return Err(invalid(field, format!("must be 1..={MAX_SIDE} pixels")));
            }
        }
        let k = config.intrinsics;
        if !([k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite()) && k.fx > 0.0 && k.fy > 0.0) {
            return Err(invalid(
                "intrinsics",
                "fx, fy, cx, cy must be finite, with fx and fy > 0",
            ));
        }
        if let (Some(a), Some(b)) = (config.first_frame, config.last_frame)
            && a > b
        {
            return Err(invalid(
                "first_frame",
                format!("first_frame {a} is after last_frame {b}"),
            ));
        }
        if !(1..=64).contains(&config.prefetch_frames) {
            return Err(invalid("prefetch_frames", "must be 1..=64"));
        }
        if !(1..=8).contains(&config.decode_threads) {
            return Err(invalid("decode_threads", "must be 1..=8"));
        }
        let pf = &config.pose_files;
        let names = [&pf.chest, &pf.left_wrist, &pf.right_wrist];
        for (field, name) in ["chest", "left_wrist", "right_wrist"].iter().zip(names) {
            check_file_name(field, name)?;
        }
        if pf.chest == pf.left_wrist
            || pf.chest == pf.right_wrist
            || pf.left_wrist == pf.right_wrist
        {
            return Err(invalid(
                "pose_files",
                "chest, left_wrist and right_wrist must be three different files",
            ));
        }

        let poses = POSE_FRAMES.map(|name| ports.output(name));
        let hands = config
            .hands
            .then(|| ["left_hand", "right_hand"].map(|name| ports.output(name)));
        let rgbd = ports.slice_output("rgbd", RgbdHeader::max_len(config.width, config.height));
        let corrupt = ports.reject_reason("corrupt_frame");
        let not_ready = ports.reject_reason("frame_not_ready");

        let pose_msgs = POSE_FRAMES.map(|child| {
            let mut p = Pose::zeroed();
            p.frame_id = FrameName::new(WORLD_FRAME);
            p.child_frame_id = FrameName::new(child);
            p
        });
        let hand_msgs =
            [(Side::Left, HAND_FRAMES[0]), (Side::Right, HAND_FRAMES[1])].map(|(side, frame)| {
                let mut h = HandJoints::zeroed();
                h.frame_id = FrameName::new(frame);
                h.side = side as u32;
                h
            });
        let rgbd_header = RgbdHeader {
            frame_id: FrameName::new(CAMERA_FRAME),
            width: config.width,
            height: config.height,
            color_encoding: COLOR_RGB8,
            depth_scale_m: 0.001,
            intrinsics: Intrinsics {
                fx: k.fx,
                fy: k.fy,
                cx: k.cx,
                cy: k.cy,
            },
            ..Default::default()
        };
        Ok(Self {
            config,
            poses,
            hands,
            rgbd,
            corrupt,
            not_ready,
            prefetch: None,
            pose_msgs,
            hand_msgs,
            rgbd_header,
            counts: Counts::default(),
            done: false,
            printed_messages: 0,
            printed_not_ready: 0,
            printed_summary: false,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        let root = self.folder();
        let c = &self.config;
        let frames = files::scan(&root, c.first_frame, c.last_frame).map_err(InitError::Other)?;
        let pf = &c.pose_files;
        let plan = Plan {
            frames,
            files: FrameFiles {
                poses: [
                    pf.chest.clone(),
                    pf.left_wrist.clone(),
                    pf.right_wrist.clone(),
                ],
                hands: c.hands,
            },
            width: c.width,
            height: c.height,
            looping: c.loop_playback,
        };
        // The first frame is read here, so a folder that cannot play at all fails the start.
        let mut first = Frame::with_size(c.width, c.height);
        prefetch::read_guarded(&plan, &plan.frames[0], &mut first).map_err(|e| {
            InitError::Other(format!(
                "the first frame of the recording cannot be played: {e}"
            ))
        })?;
        let threads = c.decode_threads;
        let slots = c.prefetch_frames.div_ceil(threads);
        let frames = plan.frames.len();
        let prefetch = Prefetch::start(plan, first, threads, slots)
            .map_err(|e| InitError::Other(format!("cannot start the decode threads: {e}")))?;
        // Playback starts with the rings full, so the first ticks do not find them empty.
        prefetch.wait_filled(frames, FILL_TIMEOUT);
        self.prefetch = Some(prefetch);
        Ok(())
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        if self.done {
            return Ok(Step::Done);
        }
        let Some(prefetch) = self.prefetch.as_mut() else {
            return Err(StepError::Fault("dexcap_recording: stepped before start"));
        };
        let next = prefetch.try_next();
        match next {
            Ok((lane, Ready::Frame(frame))) => {
                let r = self.publish(ctx, &frame);
                if let Some(p) = &self.prefetch {
                    p.recycle(lane, frame);
                }
                if r.is_ok() {
                    self.counts.published += 1;
                }
                r.map(|()| Step::Continue)
            }
            Ok((lane, Ready::Skipped(slot))) => {
                prefetch.recycle(lane, slot);
                ctx.reject(self.corrupt);
                self.counts.skipped += 1;
                Ok(Step::Continue)
            }
            Ok((_, Ready::End)) => {
                self.done = true;
                Ok(Step::Done)
            }
            Err(TryRecvError::Empty) => {
                ctx.reject(self.not_ready);
                self.counts.not_ready += 1;
                Ok(Step::Continue)
            }
            Err(TryRecvError::Disconnected) => Err(StepError::Fault(
                "dexcap_recording: a decode thread stopped",
            )),
        }
    }

    fn housekeeping(&mut self) {
        let Some(prefetch) = self.prefetch.as_ref() else {
            return;
        };
        if let Ok(messages) = prefetch.messages.lock() {
            for m in messages.iter().skip(self.printed_messages) {
                eprintln!("{}: {m}", Self::KIND);
            }
            self.printed_messages = messages.len();
        }
        if self.counts.not_ready != self.printed_not_ready {
            self.printed_not_ready = self.counts.not_ready;
            eprintln!(
                "{}: {} ticks so far had no decoded frame ready (decoding is slower than the \
                 node's rate; frames are delayed, none lost)",
                Self::KIND,
                self.counts.not_ready
            );
        }
        if self.done && !self.printed_summary {
            self.printed_summary = true;
            eprintln!(
                "{}: end of {}: {} frames played, {} skipped",
                Self::KIND,
                self.folder().display(),
                self.counts.published,
                self.counts.skipped
            );
        }
    }
}

/// The unit quaternion x, y, z, w of a rotation matrix (`r[row][column]`, acting on column
/// vectors), by Shepperd's method: it divides by the largest of `4w²`, `4x²`, `4y²`, `4z²`, so it
/// stays accurate for every rotation, including half turns where the trace is -1. The result is
/// normalised and has `w >= 0`.
///
/// ```
/// use dexflow_operators::sources::dexcap_recording::quaternion_from_rotation;
/// // A half turn about x: the trace is -1, where the plain trace formula divides by zero.
/// let q = quaternion_from_rotation([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]);
/// assert_eq!(q, [1.0, 0.0, 0.0, 0.0]);
/// ```
pub fn quaternion_from_rotation(r: [[f64; 3]; 3]) -> [f64; 4] {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let q = if trace >= r[0][0] && trace >= r[1][1] && trace >= r[2][2] {
        let s = 2.0 * (1.0 + trace).sqrt(); // 4w
        [
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
            s / 4.0,
        ]
    } else if r[0][0] >= r[1][1] && r[0][0] >= r[2][2] {
        let s = 2.0 * (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt(); // 4x
        [
            s / 4.0,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[2][1] - r[1][2]) / s,
        ]
    } else if r[1][1] >= r[2][2] {
        let s = 2.0 * (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt(); // 4y
        [
            (r[0][1] + r[1][0]) / s,
            s / 4.0,
            (r[1][2] + r[2][1]) / s,
            (r[0][2] - r[2][0]) / s,
        ]
    } else {
        let s = 2.0 * (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt(); // 4z
        [
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            s / 4.0,
            (r[1][0] - r[0][1]) / s,
        ]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let sign = if q[3] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}
