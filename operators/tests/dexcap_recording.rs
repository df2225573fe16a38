//! `capture.dexcap_recording` against folders in the DexCap format written by the helper below:
//! every frame arrives in order with its exact poses, joints and depth and close colour; loop mode,
//! frame ranges and the pose-file mapping; and every kind of broken file gives an error naming it,
//! from `start()` for the first frame, as a counted skip later. The hosts run on the local backend
//! and are stepped by hand; waits have timeouts and nothing asserts a duration.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use dexflow_operators::sources::dexcap_recording::{
    DEXCAP_INTRINSICS, DexcapRecording, quaternion_from_rotation,
};
use dexflow_runtime::host::{Host, HostError};
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::operator::*;
use dexflow_runtime::port::EdgeParams;
use dexflow_schemas::{
    COLOR_RGB8, DEPTH_U16_MM, HAND_JOINTS, HandJoints, Pose, RgbdFrame, RgbdHeader,
};
use iceoryx2::prelude::*;

type Local = iceoryx2::service::local::Service;

// ---------------------------------------------------------------------------------------------
// A DexCap-format folder, written the way DexCap's data_recording.py writes it.

/// One glove frame: joint positions and unit quaternions x, y, z, w.
type Hand = ([[f32; 3]; HAND_JOINTS], [[f32; 4]; HAND_JOINTS]);

/// One frame's content.
#[derive(Debug, Clone)]
struct FrameData {
    index: u64,
    /// Chest, left wrist, right wrist: the 4x4 matrix written and the pose expected back
    /// (quaternion with w >= 0).
    matrices: [[[f64; 4]; 4]; 3],
    poses: [([f64; 3], [f64; 4]); 3],
    /// Left, right: positions and unit quaternions x, y, z, w.
    hands: [Hand; 2],
    color: Vec<u8>,
    depth: Option<Vec<u16>>,
}

#[derive(Debug, Clone)]
struct Recording {
    width: u32,
    height: u32,
    frames: Vec<FrameData>,
}

/// A deterministic recording of `n` frames of `width` x `height`: rotations of every size up to
/// and past a half turn (Shepperd's branches all get used), depth over the whole u16 range.
fn recording(n: usize, width: u32, height: u32) -> Recording {
    let frames = (0..n)
        .map(|i| {
            let mut matrices = [[[0.0; 4]; 4]; 3];
            let mut poses = [([0.0; 3], [0.0; 4]); 3];
            for k in 0..3 {
                let axis =
                    glam::DVec3::new(1.0 + k as f64, 2.0 - 0.3 * i as f64, 0.5 * k as f64 + 0.1)
                        .normalize();
                let angle = if (i, k) == (4, 0) {
                    core::f64::consts::PI
                } else {
                    0.35 * i as f64 + 1.1 * k as f64
                };
                let q = glam::DQuat::from_axis_angle(axis, angle);
                let r = glam::DMat3::from_quat(q);
                let t = [
                    0.1 * i as f64 + k as f64,
                    -0.05 * k as f64,
                    0.3 + 1e-3 * i as f64,
                ];
                let rows = [0, 1, 2].map(|row| {
                    let c = [0, 1, 2].map(|col| r.col(col)[row]);
                    [c[0], c[1], c[2], t[row]]
                });
                matrices[k] = [rows[0], rows[1], rows[2], [0.0, 0.0, 0.0, 1.0]];
                let q = if q.w < 0.0 { -q } else { q };
                poses[k] = (t, [q.x, q.y, q.z, q.w]);
            }
            let hand = |side: usize| {
                let mut pos = [[0.0f32; 3]; HAND_JOINTS];
                let mut ori = [[0.0f32; 4]; HAND_JOINTS];
                for j in 0..HAND_JOINTS {
                    pos[j] = [
                        (i * 100 + j) as f32 * 1e-3,
                        -(j as f32) * 2e-3,
                        0.05 + side as f32 * 0.01,
                    ];
                    let q = glam::Quat::from_euler(
                        glam::EulerRot::XYZ,
                        0.1 * j as f32,
                        0.2 * i as f32,
                        0.3 * side as f32,
                    )
                    .normalize();
                    ori[j] = [q.x, q.y, q.z, q.w];
                }
                (pos, ori)
            };
            let (w, h) = (width as usize, height as usize);
            let mut color = Vec::with_capacity(w * h * 3);
            let mut depth = Vec::with_capacity(w * h);
            for y in 0..h {
                for x in 0..w {
                    color.extend([
                        (x * 255 / (w - 1)) as u8,
                        (y * 255 / (h - 1)) as u8,
                        ((i * 20 + 40) % 256) as u8,
                    ]);
                    depth.push((300 + x * 7 + y * 53 + i * 3) as u16);
                }
            }
            depth[0] = 0;
            depth[w * h - 1] = u16::MAX;
            FrameData {
                index: i as u64,
                matrices,
                poses,
                hands: [hand(0), hand(1)],
                color,
                depth: Some(depth),
            }
        })
        .collect();
    Recording {
        width,
        height,
        frames,
    }
}

/// A number as `numpy.savetxt` writes it (`%.18e`).
fn np(v: f64) -> String {
    let s = format!("{v:.18e}");
    let (mantissa, exp) = s.split_once('e').unwrap();
    let exp: i32 = exp.parse().unwrap();
    format!(
        "{mantissa}e{}{:02}",
        if exp < 0 { '-' } else { '+' },
        exp.abs()
    )
}

fn table<const C: usize>(rows: &[[f64; C]]) -> String {
    rows.iter()
        .map(|r| r.iter().map(|v| np(*v)).collect::<Vec<_>>().join(" ") + "\n")
        .collect()
}

fn jpeg(rgb: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 95)
        .encode(
            rgb,
            width as u16,
            height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .unwrap();
    out
}

fn png16(depth: &[u16], width: u32, height: u32) -> Vec<u8> {
    let mut out = Vec::new();
    let mut e = png::Encoder::new(&mut out, width, height);
    e.set_color(png::ColorType::Grayscale);
    e.set_depth(png::BitDepth::Sixteen);
    let mut w = e.write_header().unwrap();
    let be: Vec<u8> = depth.iter().flat_map(|d| d.to_be_bytes()).collect();
    w.write_image_data(&be).unwrap();
    w.finish().unwrap();
    out
}

const HAND_FILES: [[&str; 2]; 2] = [
    ["left_hand_joint.txt", "left_hand_joint_ori.txt"],
    ["right_hand_joint.txt", "right_hand_joint_ori.txt"],
];

/// Writes `rec` into `dir` as DexCap does: `frame_<i>/` with the images and text tables.
fn write_recording(rec: &Recording, dir: &Path) {
    for f in &rec.frames {
        let d = dir.join(format!("frame_{}", f.index));
        std::fs::create_dir_all(&d).unwrap();
        for (m, name) in f
            .matrices
            .iter()
            .zip(["pose.txt", "pose_2.txt", "pose_3.txt"])
        {
            std::fs::write(d.join(name), table(m)).unwrap();
        }
        for ((pos, ori), [pos_file, ori_file]) in f.hands.iter().zip(HAND_FILES) {
            let p: Vec<[f64; 3]> = pos.iter().map(|r| r.map(f64::from)).collect();
            let o: Vec<[f64; 4]> = ori.iter().map(|r| r.map(f64::from)).collect();
            std::fs::write(d.join(pos_file), table(&p)).unwrap();
            std::fs::write(d.join(ori_file), table(&o)).unwrap();
        }
        std::fs::write(
            d.join("color_image.jpg"),
            jpeg(&f.color, rec.width, rec.height),
        )
        .unwrap();
        if let Some(depth) = &f.depth {
            std::fs::write(
                d.join("depth_image.png"),
                png16(depth, rec.width, rec.height),
            )
            .unwrap();
        }
    }
}

/// A folder under the system temp dir, removed when dropped.
struct TempDir(PathBuf);
impl TempDir {
    fn new(test: &str) -> Self {
        let p = std::env::temp_dir().join(format!("dexflow-dexcap-{}-{test}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
    fn frame(&self, i: u64) -> PathBuf {
        self.0.join(format!("frame_{i}"))
    }
}
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A temp folder holding `recording(n, w, h)`.
fn folder(test: &str, n: usize, w: u32, h: u32) -> (TempDir, Recording) {
    let dir = TempDir::new(test);
    let rec = recording(n, w, h);
    write_recording(&rec, &dir.0);
    (dir, rec)
}

// ---------------------------------------------------------------------------------------------
// Hosts on the local backend.

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct Empty {}

/// What one published frame looked like downstream.
#[derive(Debug, Clone)]
struct Received {
    poses: [Pose; 3],
    hands: [HandJoints; 2],
    rgbd: RgbdHeader,
    bytes: Vec<u8>,
}

/// Takes every output of the recording node; stepped after each source step.
struct Sink {
    poses: [QueuedInput<Pose>; 3],
    hands: [QueuedInput<HandJoints>; 2],
    rgbd: SliceInput<RgbdFrame>,
    got_poses: [Vec<Pose>; 3],
    got_hands: [Vec<HandJoints>; 2],
    got_rgbd: Vec<(RgbdHeader, Vec<u8>)>,
}
impl Operator for Sink {
    const KIND: &'static str = "t.dexcap_sink";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            poses: [OUTPUTS[0], OUTPUTS[1], OUTPUTS[2]].map(|n| p.queued_input(n)),
            hands: [p.queued_input("left_hand"), p.queued_input("right_hand")],
            rgbd: p.slice_input("rgbd"),
            got_poses: Default::default(),
            got_hands: Default::default(),
            got_rgbd: vec![],
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        for (input, got) in self.poses.iter().zip(&mut self.got_poses) {
            ctx.for_each(input, |p| got.push(*p));
        }
        for (input, got) in self.hands.iter().zip(&mut self.got_hands) {
            ctx.for_each(input, |h| got.push(*h));
        }
        if let Some((h, bytes)) = ctx.fresh_slice(&self.rgbd) {
            self.got_rgbd.push((*h, bytes.to_vec()));
        }
        Ok(Step::Continue)
    }
}

impl Sink {
    fn received(&self) -> Vec<Received> {
        let n = self.got_rgbd.len();
        for v in self
            .got_poses
            .iter()
            .map(Vec::len)
            .chain(self.got_hands.iter().map(Vec::len))
        {
            assert_eq!(v, n, "every output carries every frame");
        }
        (0..n)
            .map(|k| Received {
                poses: [0, 1, 2].map(|i| self.got_poses[i][k]),
                hands: [0, 1].map(|i| self.got_hands[i][k]),
                rgbd: self.got_rgbd[k].0,
                bytes: self.got_rgbd[k].1.clone(),
            })
            .collect()
    }
}

const OUTPUTS: [&str; 6] = [
    "chest",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
    "rgbd",
];

/// The iceoryx2 domain of one test; declared first, dropped last, it removes the domain counter.
struct Domain(iceoryx2::config::Config);
impl Drop for Domain {
    fn drop(&mut self) {
        dexflow_runtime::node_main::remove_domain_counter_if_unused(&self.0);
    }
}

fn domain(test: &str) -> Domain {
    let mut c = iceoryx2::config::Config::global_config().clone();
    c.global.prefix =
        FileName::new(format!("dfd_{}_{}_", std::process::id(), test).as_bytes()).unwrap();
    Domain(c)
}

fn edge(service: &str, max_slice_len: usize) -> EdgeParams {
    EdgeParams {
        service: service.to_owned(),
        buffer: 16,
        max_subscribers: 4,
        max_publishers: 2,
        max_slice_len,
    }
}

fn node(graph: &str, node: &str, config: serde_json::Value) -> NodeLaunch {
    NodeLaunch {
        operator: "capture.dexcap_recording".to_owned(),
        config,
        rate_hz: Some(60.0),
        ..NodeLaunch::new(graph, node)
    }
}

/// The recording node's launch, with every output (`hands: false` has no hand outputs).
fn source_launch(graph: &str, config: serde_json::Value) -> NodeLaunch {
    let max = config
        .get("width")
        .and_then(serde_json::Value::as_u64)
        .zip(config.get("height").and_then(serde_json::Value::as_u64))
        .map_or(RgbdHeader::max_len(1280, 720), |(w, h)| {
            RgbdHeader::max_len(w as u32, h as u32)
        });
    let hands = config.get("hands") != Some(&serde_json::Value::Bool(false));
    let mut l = node(graph, "rec", config);
    for name in OUTPUTS {
        if !hands && name.ends_with("_hand") {
            continue;
        }
        let len = if name == "rgbd" { max } else { 0 };
        l.outputs.insert(
            name.into(),
            edge(&format!("dexflow/{graph}/rec/{name}"), len),
        );
    }
    l
}

fn sink_launch(graph: &str) -> NodeLaunch {
    let mut l = node(graph, "sink", serde_json::Value::Null);
    l.rate_hz = None;
    for name in OUTPUTS {
        l.inputs.insert(
            name.into(),
            InputLaunch {
                edge: edge(&format!("dexflow/{graph}/rec/{name}"), 0),
                queue: 16,
                deadline_ns: None,
                trigger: true,
                from: format!("rec/{name}"),
            },
        );
    }
    l
}

const PERIOD_NS: u64 = 16_666_667;
const TIMEOUT: Duration = Duration::from_secs(60);

/// A recording node and a sink, stepped by hand at 60 Hz tick times.
struct Player {
    src: Host<Local, DexcapRecording>,
    sink: Host<Local, Sink>,
    t: u64,
    /// Tick time of each step that published a frame.
    publish_ticks: Vec<u64>,
    steps: u64,
    done: bool,
    _domain: Domain,
}

impl Player {
    fn launch(test: &str, config: serde_json::Value) -> Result<Self, HostError> {
        let d = domain(test);
        let src = Host::<Local, DexcapRecording>::launch(source_launch(test, config), &d.0)?;
        let sink = Host::<Local, Sink>::launch(sink_launch(test), &d.0).unwrap();
        Ok(Self {
            src,
            sink,
            t: 1_000_000_000,
            publish_ticks: vec![],
            steps: 0,
            done: false,
            _domain: d,
        })
    }

    /// Steps until the node is done or has published `frames` frames; waits out a prefetch that
    /// is behind (it is counted, never waited for, by the node).
    fn play(&mut self, frames: usize) -> Vec<Received> {
        let start = Instant::now();
        while !self.done && self.publish_ticks.len() < frames {
            assert!(
                start.elapsed() < TIMEOUT,
                "no end of playback within {TIMEOUT:?}"
            );
            self.t += PERIOD_NS;
            let before = self.src.operator().counts();
            let r = self.src.step_at(self.t).unwrap();
            self.steps += 1;
            self.sink.step_at(self.t + 1_000).unwrap();
            let after = self.src.operator().counts();
            if after.published > before.published {
                self.publish_ticks.push(self.t);
            }
            if after.not_ready > before.not_ready {
                std::thread::sleep(Duration::from_millis(1));
            }
            self.done = r == Step::Done;
        }
        self.sink.operator().received()
    }
}

fn config(dir: &Path, w: u32, h: u32) -> serde_json::Value {
    serde_json::json!({ "path": dir.to_str().unwrap(), "width": w, "height": h })
}

// ---------------------------------------------------------------------------------------------
// Checks of what arrived.

fn canonical(q: [f64; 4]) -> [f64; 4] {
    if q[3] < 0.0 { q.map(|v| -v) } else { q }
}

fn mean_abs_error(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (i32::from(*x) - i32::from(*y)).unsigned_abs() as f64)
        .sum::<f64>()
        / a.len() as f64
}

/// `got` is exactly frame `f` of `rec`: poses, joints, depth bit for bit, colour close.
fn assert_frame(got: &Received, f: &FrameData, rec: &Recording, capture_ns: u64) {
    let ctx = format!("frame_{}", f.index);
    for (k, (p, (t, q))) in got.poses.iter().zip(&f.poses).enumerate() {
        assert_eq!(p.position, *t, "{ctx} pose {k}: positions parse exactly");
        let got_q = canonical(p.orientation);
        for (a, b) in got_q.iter().zip(q) {
            assert!((a - b).abs() < 1e-12, "{ctx} pose {k}: {got_q:?} vs {q:?}");
        }
        assert!(p.orientation[3] >= 0.0, "quaternions come with w >= 0");
        assert_eq!(p.frame_id.as_str(), "world");
        assert_eq!(
            p.child_frame_id.as_str(),
            ["chest", "left_wrist", "right_wrist"][k]
        );
        assert_eq!(
            (p.header.capture_ns, p.header.origin_ns),
            (capture_ns, capture_ns)
        );
    }
    for (side, (h, (pos, ori))) in got.hands.iter().zip(&f.hands).enumerate() {
        assert_eq!(h.side, side as u32);
        assert_eq!(h.frame_id.as_str(), ["left_palm", "right_palm"][side]);
        assert_eq!(h.positions, *pos, "{ctx} hand {side}: positions exact");
        for (a, b) in h.orientations.iter().flatten().zip(ori.iter().flatten()) {
            assert!((a - b).abs() < 1e-6, "{ctx} hand {side}: {a} vs {b}");
        }
        assert_eq!(h.header.capture_ns, capture_ns);
    }
    let r = &got.rgbd;
    // What downstream operators check at their boundary passes.
    use dexflow_operators::validate;
    assert!(got.poses.iter().all(|p| validate::pose(p).is_ok()), "{ctx}");
    assert!(got.hands.iter().all(|h| validate::hand(h).is_ok()), "{ctx}");
    let size = Some((rec.width, rec.height));
    assert_eq!(validate::rgbd(r, got.bytes.len(), size), Ok(()), "{ctx}");
    assert_eq!((r.width, r.height), (rec.width, rec.height));
    assert_eq!(r.color_encoding, COLOR_RGB8);
    assert_eq!(r.frame_id.as_str(), "chest_camera");
    assert_eq!(r.header.capture_ns, capture_ns);
    assert_eq!(r.depth_scale_m, 0.001);
    let c = r.color_len();
    let mae = mean_abs_error(&got.bytes[..c], &f.color);
    assert!(mae < 3.0, "{ctx}: JPEG colour mean abs error {mae}");
    match &f.depth {
        Some(depth) => {
            assert_eq!(r.has_depth, 1, "{ctx}");
            assert_eq!(r.depth_encoding, DEPTH_U16_MM);
            assert_eq!(r.depth_capture_ns, capture_ns);
            assert_eq!(got.bytes.len(), c + r.depth_len());
            let got_depth: Vec<u16> = got.bytes[c..]
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect();
            assert_eq!(&got_depth, depth, "{ctx}: PNG depth is lossless");
        }
        None => {
            assert_eq!(r.has_depth, 0, "{ctx}");
            assert_eq!(got.bytes.len(), c);
        }
    }
}

fn launch_error(test: &str, config: serde_json::Value) -> String {
    let d = domain(test);
    let e = Host::<Local, DexcapRecording>::launch(source_launch(test, config), &d.0).unwrap_err();
    e.to_string()
}

// ---------------------------------------------------------------------------------------------
// Playback.

#[test]
fn playback_publishes_every_frame_in_order_with_exact_poses_joints_and_depth() {
    let (dir, rec) = folder("play", 10, 64, 36);
    let mut p = Player::launch("play", config(&dir.0, 64, 36)).unwrap();
    let got = p.play(usize::MAX);
    assert!(p.done, "the node ends after the last frame");
    assert_eq!(got.len(), 10, "every frame is published");
    for (k, (g, f)) in got.iter().zip(&rec.frames).enumerate() {
        assert_frame(g, f, &rec, p.publish_ticks[k]);
        assert_eq!(g.poses[0].header.seq, k as u64, "in order, no gaps");
        let i = g.rgbd.intrinsics;
        assert_eq!(
            (i.fx, i.fy, i.cx, i.cy),
            (
                DEXCAP_INTRINSICS.fx,
                DEXCAP_INTRINSICS.fy,
                DEXCAP_INTRINSICS.cx,
                DEXCAP_INTRINSICS.cy
            ),
            "DexCap's intrinsics by default"
        );
    }
    let counts = p.src.operator().counts();
    assert_eq!((counts.published, counts.skipped), (10, 0));
    assert_eq!(
        p.steps,
        counts.published + counts.not_ready + 1,
        "each step published a frame, counted a late one, or ended"
    );
    assert_eq!(p.src.rejected("frame_not_ready"), counts.not_ready);
    assert_eq!(p.src.rejected("corrupt_frame"), 0);
    assert_eq!(
        p.src.step_at(p.t + PERIOD_NS).unwrap(),
        Step::Done,
        "and stays done"
    );
}

#[test]
fn a_frame_without_a_depth_png_carries_colour_only() {
    let dir = TempDir::new("nodepth");
    let mut rec = recording(4, 32, 18);
    rec.frames[1].depth = None;
    rec.frames[3].depth = None;
    write_recording(&rec, &dir.0);
    let mut p = Player::launch("nodepth", config(&dir.0, 32, 18)).unwrap();
    let got = p.play(usize::MAX);
    assert_eq!(got.len(), 4);
    for (k, (g, f)) in got.iter().zip(&rec.frames).enumerate() {
        assert_frame(g, f, &rec, p.publish_ticks[k]);
    }
}

#[test]
fn loop_mode_starts_over_after_the_last_frame() {
    let (dir, rec) = folder("loop", 3, 32, 18);
    let mut c = config(&dir.0, 32, 18);
    c["loop"] = true.into();
    let mut p = Player::launch("loop", c).unwrap();
    let got = p.play(8);
    assert!(!p.done, "a looping node does not end");
    assert_eq!(got.len(), 8);
    for (k, g) in got.iter().enumerate() {
        assert_frame(g, &rec.frames[k % 3], &rec, p.publish_ticks[k]);
        assert_eq!(
            g.poses[0].header.seq, k as u64,
            "sequence numbers go on growing"
        );
    }
}

#[test]
fn frames_come_in_order_with_any_number_of_decode_threads() {
    let (dir, rec) = folder("threads", 7, 16, 9);
    for threads in 1..=4 {
        for (prefetch, looping) in [(1, false), (4, false), (3, true)] {
            let test = format!("threads{threads}-{prefetch}-{looping}");
            let mut c = config(&dir.0, 16, 9);
            c["decode_threads"] = threads.into();
            c["prefetch_frames"] = prefetch.into();
            c["loop"] = looping.into();
            let mut p = Player::launch(&test, c).unwrap();
            let got = p.play(if looping { 17 } else { usize::MAX });
            assert_eq!(got.len(), if looping { 17 } else { 7 }, "{test}");
            assert_eq!(p.done, !looping, "{test}");
            for (k, g) in got.iter().enumerate() {
                assert_frame(g, &rec.frames[k % 7], &rec, p.publish_ticks[k]);
            }
        }
    }
}

#[test]
fn a_frame_range_plays_only_those_frames() {
    let (dir, rec) = folder("range", 8, 32, 18);
    let mut c = config(&dir.0, 32, 18);
    c["first_frame"] = 2.into();
    c["last_frame"] = 5.into();
    let mut p = Player::launch("range", c).unwrap();
    let got = p.play(usize::MAX);
    assert!(p.done);
    assert_eq!(got.len(), 4, "frames 2..=5");
    for (k, g) in got.iter().enumerate() {
        assert_frame(g, &rec.frames[k + 2], &rec, p.publish_ticks[k]);
    }
    let mut c = config(&dir.0, 32, 18);
    c["first_frame"] = 20.into();
    let e = launch_error("range-empty", c);
    assert!(
        e.contains("has frames 0..=7, none in the configured range"),
        "{e}"
    );
}

#[test]
fn frames_play_in_numeric_order_not_name_order() {
    let (dir, rec) = folder("order", 12, 16, 9);
    let mut p = Player::launch("order", config(&dir.0, 16, 9)).unwrap();
    let got = p.play(usize::MAX);
    let order: Vec<f64> = got.iter().map(|g| g.poses[1].position[0]).collect();
    let want: Vec<f64> = rec.frames.iter().map(|f| f.poses[1].0[0]).collect();
    assert_eq!(
        order, want,
        "frame_10 comes after frame_9, not after frame_1"
    );
}

#[test]
fn the_pose_file_mapping_is_configurable() {
    let (dir, rec) = folder("mapping", 2, 16, 9);
    let mut c = config(&dir.0, 16, 9);
    c["pose_files"] =
        serde_json::json!({ "left_wrist": "pose_3.txt", "right_wrist": "pose_2.txt" });
    let mut p = Player::launch("mapping", c).unwrap();
    let got = p.play(usize::MAX);
    assert_eq!(got.len(), 2);
    for (g, f) in got.iter().zip(&rec.frames) {
        assert_eq!(
            g.poses[0].position, f.poses[0].0,
            "chest keeps its default pose.txt"
        );
        assert_eq!(
            g.poses[1].position, f.poses[2].0,
            "left_wrist now from pose_3.txt"
        );
        assert_eq!(
            g.poses[2].position, f.poses[1].0,
            "right_wrist now from pose_2.txt"
        );
    }
}

#[test]
fn without_hands_the_glove_files_are_not_needed() {
    let (dir, _rec) = folder("nohands", 3, 16, 9);
    for i in 0..3 {
        for [a, b] in HAND_FILES {
            std::fs::remove_file(dir.frame(i).join(a)).unwrap();
            std::fs::remove_file(dir.frame(i).join(b)).unwrap();
        }
    }
    let mut c = config(&dir.0, 16, 9);
    c["hands"] = false.into();
    let d = dexflow_runtime::host::describe::<DexcapRecording>(&c).unwrap();
    let names: Vec<_> = d.outputs.iter().map(|o| o.name.as_str()).collect();
    assert_eq!(names, ["chest", "left_wrist", "right_wrist", "rgbd"]);
    let dom = domain("nohands");
    let mut src =
        Host::<Local, DexcapRecording>::launch(source_launch("nohands", c), &dom.0).unwrap();
    let start = Instant::now();
    let mut t = 1_000_000_000;
    while src.step_at(t).unwrap() == Step::Continue {
        assert!(start.elapsed() < TIMEOUT);
        t += PERIOD_NS;
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(src.operator().counts().published, 3);
}

#[test]
fn a_full_size_recording_is_decoded_ahead_and_late_ticks_are_counted_not_waited_for() {
    // 1280x720 with one decode thread and a one-frame ring, stepped back to back: decoding
    // cannot keep up, so ticks find no frame. They publish nothing and are counted; no frame is
    // lost.
    let (dir, rec) = folder("fullsize", 5, 1280, 720);
    let c = serde_json::json!({
        "path": dir.0.to_str().unwrap(), "prefetch_frames": 1, "decode_threads": 1
    });
    let d = domain("fullsize");
    let mut src =
        Host::<Local, DexcapRecording>::launch(source_launch("fullsize", c), &d.0).unwrap();
    let mut sink = Host::<Local, Sink>::launch(sink_launch("fullsize"), &d.0).unwrap();
    let start = Instant::now();
    let (mut t, mut steps) = (1_000_000_000u64, 0u64);
    loop {
        assert!(
            start.elapsed() < TIMEOUT,
            "no end of playback within {TIMEOUT:?}"
        );
        t += PERIOD_NS;
        let r = src.step_at(t).unwrap();
        steps += 1;
        sink.step_at(t + 1).unwrap();
        if r == Step::Done {
            break;
        }
    }
    let got = sink.operator().received();
    assert_eq!(got.len(), 5, "every frame arrives");
    for (g, f) in got.iter().zip(&rec.frames) {
        assert_eq!(g.poses[0].position, f.poses[0].0);
        assert_eq!((g.rgbd.width, g.rgbd.height), (1280, 720));
        let c = g.rgbd.color_len();
        assert!(mean_abs_error(&g.bytes[..c], &f.color) < 3.0);
        let depth: Vec<u16> = g.bytes[c..]
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        assert_eq!(Some(depth), f.depth);
    }
    let n = src.operator().counts();
    assert_eq!(steps, n.published + n.not_ready + 1);
    assert_eq!(src.rejected("frame_not_ready"), n.not_ready);
    println!(
        "{} of {steps} back-to-back steps found no decoded frame",
        n.not_ready
    );
}

// ---------------------------------------------------------------------------------------------
// Broken recordings.

/// The error of starting on a recording whose first frame was damaged by `damage`.
fn first_frame_error(test: &str, damage: impl FnOnce(&Path)) -> (TempDir, String) {
    let (dir, _) = folder(test, 3, 32, 18);
    damage(&dir.frame(0));
    let e = launch_error(test, config(&dir.0, 32, 18));
    assert!(
        e.contains("the first frame of the recording cannot be played"),
        "{e}"
    );
    (dir, e)
}

fn path_in(dir: &TempDir, frame: u64, file: &str) -> String {
    dir.frame(frame).join(file).display().to_string()
}

#[test]
fn a_missing_or_empty_folder_is_an_error_naming_it() {
    let dir = TempDir::new("nofolder");
    let missing = dir.0.join("no-such-recording");
    let e = launch_error("nofolder", config(&missing, 32, 18));
    assert!(
        e.contains(&format!(
            "recording folder {} does not exist",
            missing.display()
        )),
        "{e}"
    );
    std::fs::create_dir_all(dir.0.join("frames_elsewhere")).unwrap();
    std::fs::write(dir.0.join("notes.txt"), "x").unwrap();
    let e = launch_error("emptyfolder", config(&dir.0, 32, 18));
    assert!(
        e.contains(&format!(
            "recording folder {} holds no frame_<i>/ folders",
            dir.0.display()
        )),
        "{e}"
    );
}

#[test]
fn relative_paths_are_resolved_against_the_working_directory() {
    let e = launch_error(
        "relative",
        serde_json::json!({ "path": "no/such/recording" }),
    );
    let cwd = std::env::current_dir().unwrap();
    assert!(
        e.contains(&cwd.join("no/such/recording").display().to_string()),
        "{e}"
    );
}

#[test]
fn missing_frame_files_are_named() {
    for (k, file) in ["pose_2.txt", "color_image.jpg", "right_hand_joint_ori.txt"]
        .into_iter()
        .enumerate()
    {
        let test = format!("missing{k}");
        let (dir, e) = first_frame_error(&test, |f| std::fs::remove_file(f.join(file)).unwrap());
        assert!(
            e.contains(&format!("{}: missing", path_in(&dir, 0, file))),
            "{e}"
        );
    }
}

#[test]
fn a_corrupt_jpeg_is_named() {
    let (dir, e) = first_frame_error("badjpeg", |f| {
        std::fs::write(f.join("color_image.jpg"), b"this is not a JPEG").unwrap()
    });
    assert!(
        e.contains(&format!(
            "{}: is not a readable JPEG",
            path_in(&dir, 0, "color_image.jpg")
        )),
        "{e}"
    );
}

#[test]
fn a_truncated_png_is_named() {
    let (dir, e) = first_frame_error("badpng", |f| {
        let p = f.join("depth_image.png");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    });
    assert!(
        e.contains(&format!(
            "{}: is a corrupt or truncated PNG",
            path_in(&dir, 0, "depth_image.png")
        )),
        "{e}"
    );
}

#[test]
fn images_of_another_size_or_bit_depth_are_named() {
    let (dir, e) = first_frame_error("size", |f| {
        std::fs::write(
            f.join("color_image.jpg"),
            jpeg(&vec![128; 16 * 9 * 3], 16, 9),
        )
        .unwrap()
    });
    assert!(
        e.contains(&format!(
            "{}: is 16x9, expected 32x18 (config width and height)",
            path_in(&dir, 0, "color_image.jpg")
        )),
        "{e}"
    );
    let (dir, e) = first_frame_error("depth8", |f| {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, 32, 18);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[7; 32 * 18]).unwrap();
        w.finish().unwrap();
        std::fs::write(f.join("depth_image.png"), out).unwrap();
    });
    assert!(
        e.contains(&format!(
            "{}: is 8-bit Grayscale, expected 16-bit greyscale",
            path_in(&dir, 0, "depth_image.png")
        )),
        "{e}"
    );
}

#[test]
fn a_pose_matrix_that_is_not_rigid_is_named_with_its_lines() {
    let scaled = "2 0 0 0.1\n0 2 0 0.2\n0 0 2 0.3\n0 0 0 1\n";
    let (dir, e) = first_frame_error("scaled", |f| {
        std::fs::write(f.join("pose.txt"), scaled).unwrap()
    });
    assert!(
        e.contains(&format!(
            "{}:1-3: the rotation",
            path_in(&dir, 0, "pose.txt")
        )) && e.contains("is not orthonormal"),
        "{e}"
    );
    let mirrored = "1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n";
    let (dir, e) = first_frame_error("mirror", |f| {
        std::fs::write(f.join("pose_3.txt"), mirrored).unwrap()
    });
    assert!(
        e.contains(&format!(
            "{}:1-3: the rotation",
            path_in(&dir, 0, "pose_3.txt")
        )) && e.contains("a reflection"),
        "{e}"
    );
    let projective = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0.5 0 1\n";
    let (dir, e) = first_frame_error("lastrow", |f| {
        std::fs::write(f.join("pose_2.txt"), projective).unwrap()
    });
    assert!(
        e.contains(&format!(
            "{}:4: last row is `0 0.5 0 1`, expected `0 0 0 1`",
            path_in(&dir, 0, "pose_2.txt")
        )),
        "{e}"
    );
}

#[test]
fn unparsable_tables_are_named_with_the_line() {
    // A joint table with 20 rows.
    let (dir, e) = first_frame_error("rows20", |f| {
        let p = f.join("left_hand_joint.txt");
        let text = std::fs::read_to_string(&p).unwrap();
        let keep: String = text.lines().take(20).map(|l| format!("{l}\n")).collect();
        std::fs::write(&p, keep).unwrap();
    });
    assert!(
        e.contains(&format!(
            "{}: 20 rows, expected 21 rows of 3 numbers",
            path_in(&dir, 0, "left_hand_joint.txt")
        )),
        "{e}"
    );
    // NaN on line 7.
    let (dir, e) = first_frame_error("nan", |f| {
        let p = f.join("right_hand_joint.txt");
        let mut lines: Vec<String> = std::fs::read_to_string(&p)
            .unwrap()
            .lines()
            .map(String::from)
            .collect();
        lines[6] = "0.1 nan 0.2".into();
        std::fs::write(&p, lines.join("\n")).unwrap();
    });
    assert!(
        e.contains(&format!(
            "{}:7: `nan` is not a finite number",
            path_in(&dir, 0, "right_hand_joint.txt")
        )),
        "{e}"
    );
    // A word where a number belongs, and a short row.
    let (dir, e) = first_frame_error("word", |f| {
        std::fs::write(
            f.join("pose.txt"),
            "1 0 0 0\n0 1 0 zero\n0 0 1 0\n0 0 0 1\n",
        )
        .unwrap()
    });
    assert!(
        e.contains(&format!(
            "{}:2: `zero` is not a number",
            path_in(&dir, 0, "pose.txt")
        )),
        "{e}"
    );
    let (dir, e) = first_frame_error("short", |f| {
        std::fs::write(f.join("pose.txt"), "1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n").unwrap()
    });
    assert!(
        e.contains(&format!(
            "{}:3: 3 numbers on the line, expected 4",
            path_in(&dir, 0, "pose.txt")
        )),
        "{e}"
    );
    // An orientation that is not a unit quaternion.
    let (dir, e) = first_frame_error("notunit", |f| {
        let p = f.join("left_hand_joint_ori.txt");
        let mut lines: Vec<String> = std::fs::read_to_string(&p)
            .unwrap()
            .lines()
            .map(String::from)
            .collect();
        lines[20] = "0 0 0 2".into();
        std::fs::write(&p, lines.join("\n")).unwrap();
    });
    assert!(
        e.contains(&format!(
            "{}:21: quaternion norm 2.0000 is not 1",
            path_in(&dir, 0, "left_hand_joint_ori.txt")
        )),
        "{e}"
    );
}

#[test]
fn bad_frames_during_playback_are_skipped_counted_and_named() {
    let (dir, rec) = folder("midrun", 10, 32, 18);
    std::fs::write(dir.frame(3).join("color_image.jpg"), b"\xff\xd8 garbage").unwrap();
    let p5 = dir.frame(5).join("left_hand_joint.txt");
    let text = std::fs::read_to_string(&p5).unwrap();
    std::fs::write(&p5, text.lines().take(20).collect::<Vec<_>>().join("\n")).unwrap();
    std::fs::remove_file(dir.frame(7).join("pose.txt")).unwrap();
    let p8 = dir.frame(8).join("depth_image.png");
    let png = std::fs::read(&p8).unwrap();
    std::fs::write(&p8, &png[..png.len() - 30]).unwrap();

    let mut p = Player::launch("midrun", config(&dir.0, 32, 18)).unwrap();
    let got = p.play(usize::MAX);
    assert!(p.done, "playback goes on to the end");
    let played = [0, 1, 2, 4, 6, 9];
    assert_eq!(got.len(), played.len());
    for (k, (g, i)) in got.iter().zip(played).enumerate() {
        assert_frame(g, &rec.frames[i], &rec, p.publish_ticks[k]);
    }
    let n = p.src.operator().counts();
    assert_eq!((n.published, n.skipped), (6, 4));
    assert_eq!(p.src.rejected("corrupt_frame"), 4);
    assert_eq!(p.steps, n.published + n.skipped + n.not_ready + 1);
    // The decode threads report in the order they meet the frames.
    let mut messages = p.src.operator().skipped_frames();
    messages.sort();
    assert_eq!(messages.len(), 4, "{messages:#?}");
    let expect = [
        (3, "color_image.jpg"),
        (5, "left_hand_joint.txt"),
        (7, "pose.txt"),
        (8, "depth_image.png"),
    ];
    for (m, (i, file)) in messages.iter().zip(expect) {
        assert!(
            m.starts_with(&format!("frame_{i} skipped: {}", path_in(&dir, i, file))),
            "{m}"
        );
    }
}

#[test]
fn in_loop_mode_a_bad_frame_is_named_once_and_counted_every_pass() {
    let (dir, _) = folder("loopbad", 3, 16, 9);
    std::fs::remove_file(dir.frame(1).join("pose_3.txt")).unwrap();
    let mut c = config(&dir.0, 16, 9);
    c["loop"] = true.into();
    let mut p = Player::launch("loopbad", c).unwrap();
    // Three passes: frames 0 and 2 each time.
    let got = p.play(6);
    assert_eq!(got.len(), 6);
    let start = Instant::now();
    while p.src.operator().counts().skipped < 3 {
        assert!(start.elapsed() < TIMEOUT);
        p.play(p.publish_ticks.len() + 1);
    }
    assert_eq!(p.src.operator().skipped_frames().len(), 1);
}

// ---------------------------------------------------------------------------------------------
// Config and the pieces.

#[test]
fn the_config_is_checked_without_touching_the_folder() {
    let ok = dexflow_runtime::host::describe::<DexcapRecording>(&serde_json::json!({
        "path": "/definitely/not/here", "width": 64, "height": 36
    }))
    .unwrap();
    assert_eq!(ok.output("rgbd").unwrap().max_slice_len, Some(64 * 36 * 5));
    let bad = |c: serde_json::Value| {
        let e = dexflow_runtime::host::describe::<DexcapRecording>(&c).unwrap_err();
        format!("{:?}: {}", e.path, e.message)
    };
    let e = bad(serde_json::json!({ "path": "x", "width": 0 }));
    assert!(e.contains("width") && e.contains("must be 1..=8192"), "{e}");
    let e = bad(serde_json::json!({ "path": "x", "first_frame": 5, "last_frame": 2 }));
    assert!(e.contains("first_frame 5 is after last_frame 2"), "{e}");
    let e = bad(serde_json::json!({ "path": "x", "pose_files": { "left_wrist": "pose.txt" } }));
    assert!(e.contains("three different files"), "{e}");
    let e = bad(serde_json::json!({ "path": "x", "pose_files": { "chest": "../pose.txt" } }));
    assert!(
        e.contains("must be a file name inside a frame folder"),
        "{e}"
    );
    let e = bad(serde_json::json!({ "path": "x", "looping": true }));
    assert!(e.contains("unknown field `looping`"), "{e}");
    let e = bad(serde_json::json!({ "path": "" }));
    assert!(e.contains("must name the recording folder"), "{e}");
    let e = bad(
        serde_json::json!({ "path": "x", "intrinsics": { "fx": -1, "fy": 1, "cx": 0, "cy": 0 } }),
    );
    assert!(e.contains("fx and fy > 0"), "{e}");
    let e = bad(serde_json::json!({ "width": 64 }));
    assert!(e.contains("missing field `path`"), "{e}");
}

#[test]
fn shepperd_is_accurate_for_every_rotation_including_half_turns() {
    let mut axes = vec![
        glam::DVec3::X,
        glam::DVec3::Y,
        glam::DVec3::Z,
        glam::DVec3::new(1.0, 1.0, 0.0),
        glam::DVec3::new(-1.0, 2.0, 3.0),
    ];
    for k in 0..20 {
        let a = k as f64 * 0.7;
        axes.push(glam::DVec3::new(
            a.cos(),
            (1.3 * a).sin(),
            0.5 - (a * 0.1).fract(),
        ));
    }
    for axis in axes {
        let axis = axis.normalize();
        for step in 0..=40 {
            let angle = core::f64::consts::TAU * step as f64 / 40.0;
            let q = glam::DQuat::from_axis_angle(axis, angle);
            let m = glam::DMat3::from_quat(q);
            let r = [0, 1, 2].map(|row| [0, 1, 2].map(|col| m.col(col)[row]));
            let got = quaternion_from_rotation(r);
            let want = canonical([q.x, q.y, q.z, q.w]);
            let err = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            // At w = 0 both signs are the same rotation.
            let err_flipped = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a + b).abs())
                .fold(0.0, f64::max);
            assert!(
                err < 1e-12 || (want[3].abs() < 1e-12 && err_flipped < 1e-12),
                "axis {axis:?} angle {angle}: {got:?} vs {want:?}"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The sample recording that graphs/dexcap_replay_folder.yaml plays.

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// The sample: 6 frames of 64x36 (DexCap's 1280x720 scaled by 1/20).
fn graph_sample() -> Recording {
    recording(6, 64, 36)
}

/// Rewrites graphs/data/dexcap_sample/ from the helper:
/// `cargo test -p dexflow-operators --test dexcap_recording -- --ignored write_graph_sample`.
#[test]
#[ignore = "writes into the source tree; run by hand to regenerate the sample"]
fn write_graph_sample() {
    let dir = workspace().join("graphs/data/dexcap_sample");
    let _ = std::fs::remove_dir_all(&dir);
    write_recording(&graph_sample(), &dir);
}

#[test]
fn the_graph_sample_plays_with_the_graph_config_and_holds_what_the_helper_writes() {
    let file = workspace().join("graphs/dexcap_replay_folder.yaml");
    let graph = dexflow_runtime::graph::check_file(&file, &dexflow_operators::Builtins)
        .unwrap_or_else(|e| panic!("{file:?}: {e:?}"));
    let (_, node) = graph
        .spec
        .nodes
        .iter()
        .find(|(_, n)| n.operator.as_deref() == Some("capture.dexcap_recording"))
        .expect("the graph has a dexcap_recording node");
    assert_eq!(node.rate_hz, Some(60.0));
    let mut c = node.config.clone();
    // The graph's path is relative to the workspace root, where `dexflow run` is started.
    let rel = c["path"].as_str().unwrap().to_owned();
    c["path"] = workspace().join(rel).to_str().unwrap().into();
    c["loop"] = false.into();
    let rec = graph_sample();
    let mut p = Player::launch("sample", c).unwrap();
    let got = p.play(usize::MAX);
    assert!(p.done);
    assert_eq!(
        got.len(),
        rec.frames.len(),
        "regenerate with write_graph_sample if this fails"
    );
    for (k, (g, f)) in got.iter().zip(&rec.frames).enumerate() {
        assert_frame(g, f, &rec, p.publish_ticks[k]);
    }
}
