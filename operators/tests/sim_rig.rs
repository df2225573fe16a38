//! `capture.sim_rig`, the simulated DexCap rig, driven by hand on the `local` backend: its ports,
//! headers and stamps, the 30 fps depth cadence, determinism per seed, and physical coherence.
//! The geometry is checked against the published streams alone (chest pose, the DOMAIN.md
//! extrinsic, the glove joints), with an independent ray caster written here: the depth image is
//! the scene the joints describe, the colour agrees with the depth, and the scripted hand reaches
//! for, grasps and lifts the object. Hosts are stepped on one thread, so nothing here waits.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;

use dexflow_operators::sources::sim_rig::script::{Phase, phase_at};
use dexflow_operators::sources::sim_rig::{
    BACKGROUND, DEXCAP_INTRINSICS, OBJECT, SKIN, SimRig, TABLE, hand_model,
};
use dexflow_runtime::host::Host;
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::operator::*;
use dexflow_runtime::port::EdgeParams;
use dexflow_schemas::*;
use glam::{DQuat, DVec3};
use iceoryx2::prelude::*;
use serde_json::json;

// ---------------------------------------------------------------------------------------------
// Counting allocations of the test thread, to show that a step allocates nothing.

struct Counting;
thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}
// SAFETY: forwards to the system allocator; the counters are const-initialised thread locals
// without destructors, so touching them never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCATIONS.with(|c| c.set(c.get() + 1));
        }
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if ARMED.with(Cell::get) {
            ALLOCATIONS.with(|c| c.set(c.get() + 1));
        }
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
#[global_allocator]
static ALLOCATOR: Counting = Counting;

// ---------------------------------------------------------------------------------------------
// Hosts.

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct Empty {}

/// Everything a sink saw, in order.
#[derive(Default)]
struct Seen {
    chest: Vec<Pose>,
    wrists: [Vec<Pose>; 2],
    hands: [Vec<HandJoints>; 2],
    frames: Vec<(RgbdHeader, Vec<u8>)>,
}

/// Takes every sample of every stream of the rig.
struct Collect {
    chest: QueuedInput<Pose>,
    wrists: [QueuedInput<Pose>; 2],
    hands: [QueuedInput<HandJoints>; 2],
    rgbd: SliceInput<RgbdFrame>,
    seen: Seen,
}
impl Operator for Collect {
    const KIND: &'static str = "t.collect";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            chest: p.queued_input("chest"),
            wrists: [p.queued_input("left_wrist"), p.queued_input("right_wrist")],
            hands: [p.queued_input("left_hand"), p.queued_input("right_hand")],
            rgbd: p.slice_input("rgbd"),
            seen: Seen::default(),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let s = &mut self.seen;
        ctx.for_each(&self.chest, |p| s.chest.push(*p));
        for i in 0..2 {
            ctx.for_each(&self.wrists[i], |p| s.wrists[i].push(*p));
            ctx.for_each(&self.hands[i], |h| s.hands[i].push(*h));
        }
        if let Some((h, b)) = ctx.fresh_slice(&self.rgbd) {
            s.frames.push((*h, b.to_vec()));
        }
        Ok(Step::Continue)
    }
}

/// The iceoryx2 domain of one test; dropped after its hosts, it removes the domain's node counter.
struct Domain(iceoryx2::config::Config);
impl Drop for Domain {
    fn drop(&mut self) {
        dexflow_runtime::node_main::remove_domain_counter_if_unused(&self.0);
    }
}

fn domain(test: &str) -> Domain {
    let mut c = iceoryx2::config::Config::global_config().clone();
    c.global.prefix =
        FileName::new(format!("dfsr_{}_{}_", std::process::id(), test).as_bytes()).unwrap();
    Domain(c)
}

const OUTPUTS: [&str; 6] = [
    "chest",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
    "rgbd",
];

fn edge(service: String, max_slice_len: usize) -> EdgeParams {
    EdgeParams {
        service,
        buffer: 4,
        max_subscribers: 4,
        max_publishers: 2,
        max_slice_len,
    }
}

fn launch(graph: &str, node: &str, config: serde_json::Value) -> NodeLaunch {
    NodeLaunch {
        operator: "test".to_owned(),
        config,
        rate_hz: Some(60.0),
        ..NodeLaunch::new(graph, node)
    }
}

/// A rig and a sink of all its streams.
struct Bench {
    rig: Host<local::Service, SimRig>,
    sink: Host<local::Service, Collect>,
}

impl Bench {
    fn open(d: &Domain, graph: &str, config: serde_json::Value) -> Self {
        let w = config["width"].as_u64().unwrap_or(1280) as u32;
        let h = config["height"].as_u64().unwrap_or(720) as u32;
        let service = |port: &str| format!("dexflow/{graph}/rig/{port}");
        let slice = |port: &str| {
            if port == "rgbd" {
                RgbdHeader::max_len(w, h)
            } else {
                0
            }
        };
        let mut l = launch(graph, "rig", config);
        for port in OUTPUTS {
            l.outputs
                .insert(port.to_owned(), edge(service(port), slice(port)));
        }
        let rig = Host::launch(l, &d.0).unwrap();
        let mut l = launch(graph, "sink", serde_json::Value::Null);
        l.rate_hz = None;
        for port in OUTPUTS {
            l.inputs.insert(
                port.to_owned(),
                InputLaunch {
                    edge: edge(service(port), slice(port)),
                    queue: 16,
                    deadline_ns: None,
                    trigger: true,
                    from: format!("rig/{port}"),
                },
            );
        }
        let sink = Host::launch(l, &d.0).unwrap();
        Self { rig, sink }
    }

    /// Steps the rig at `t` and lets the sink take what it published.
    fn tick(&mut self, t: u64) {
        assert_eq!(self.rig.step_at(t).unwrap(), Step::Continue);
        self.sink.step_at(t + 1_000).unwrap();
    }

    fn seen(&self) -> &Seen {
        &self.sink.operator().seen
    }
}

/// Tick times at 60 Hz from 1 s on.
fn ticks(n: usize) -> Vec<u64> {
    (0..n as u64)
        .map(|k| 1_000_000_000 + k * 1_000_000_000 / 60)
        .collect()
}

/// Tick times spread over one 8 s episode, one in every phase (not periodic: the rig takes any
/// tick time).
fn episode_ticks() -> Vec<u64> {
    [0.0, 1.2, 2.5, 3.2, 3.55, 4.2, 5.1, 5.7, 6.6, 7.0, 7.5, 7.95]
        .iter()
        .map(|s| 1_000_000_000 + (s * 1e9) as u64)
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Geometry, written here from the published streams and DOMAIN.md.

/// A pose as (rotation, translation).
#[derive(Debug, Clone, Copy)]
struct Frame {
    q: DQuat,
    t: DVec3,
}
impl Frame {
    fn of_pose(p: &Pose) -> Self {
        let [x, y, z, w] = p.orientation;
        Self {
            q: DQuat::from_xyzw(x, y, z, w),
            t: DVec3::from_array(p.position),
        }
    }
    fn apply(&self, p: DVec3) -> DVec3 {
        self.q * p + self.t
    }
    fn then(&self, o: &Frame) -> Frame {
        Frame {
            q: self.q * o.q,
            t: self.q * o.t + self.t,
        }
    }
    fn inverse(&self) -> Frame {
        let q = self.q.inverse();
        Frame {
            q,
            t: -(q * self.t),
        }
    }
}

/// DOMAIN.md: chest T265 -> L515, R = diag(1, -1, -1), t = (0, 0.076, 0).
fn camera_in_chest() -> Frame {
    Frame {
        q: DQuat::from_mat3(&glam::DMat3::from_diagonal(DVec3::new(1.0, -1.0, -1.0))),
        t: DVec3::new(0.0, 0.076, 0.0),
    }
}

fn camera_of(chest: &Pose) -> Frame {
    Frame::of_pose(chest).then(&camera_in_chest())
}

fn depth_at(frame: &(RgbdHeader, Vec<u8>), u: usize, v: usize) -> u16 {
    let (h, b) = frame;
    let i = h.color_len() + 2 * (v * h.width as usize + u);
    u16::from_le_bytes([b[i], b[i + 1]])
}

fn colour_at(frame: &(RgbdHeader, Vec<u8>), u: usize, v: usize) -> [u8; 3] {
    let (h, b) = frame;
    let i = 3 * (v * h.width as usize + u);
    [b[i], b[i + 1], b[i + 2]]
}

/// Ray through pixel (u, v), camera frame, z component 1.
fn pixel_ray(k: &Intrinsics, u: usize, v: usize) -> DVec3 {
    DVec3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0)
}

/// Smallest t >= 0 with |t d - c| = r.
fn ray_sphere(d: DVec3, c: DVec3, r: f64) -> Option<f64> {
    let a = d.dot(d);
    let b = d.dot(c);
    let disc = b * b - a * (c.dot(c) - r * r);
    (disc >= 0.0)
        .then(|| (b - disc.sqrt()) / a)
        .filter(|t| *t > 0.0)
}

/// Smallest t >= 0 at which the ray t d enters the capsule from p to q of radius r.
fn ray_capsule(d: DVec3, p: DVec3, q: DVec3, r: f64) -> Option<f64> {
    let mut best = ray_sphere(d, p, r)
        .into_iter()
        .chain(ray_sphere(d, q, r))
        .fold(f64::INFINITY, f64::min);
    // The side: |(t d - p) x e|^2 = r^2 |e|^2, with the foot between the ends.
    let e = q - p;
    let ee = e.dot(e);
    let dc = d.cross(e);
    let pc = (-p).cross(e);
    let a = dc.dot(dc);
    let b = dc.dot(pc);
    let c = pc.dot(pc) - r * r * ee;
    let disc = b * b - a * c;
    if a > 0.0 && disc >= 0.0 {
        let t = (-b - disc.sqrt()) / a;
        let foot = (d * t - p).dot(e) / ee;
        if t > 0.0 && (0.0..=1.0).contains(&foot) {
            best = best.min(t);
        }
    }
    best.is_finite().then_some(best)
}

/// Smallest t >= 0 at which the ray t d enters the box of half extents `half` at `pose`.
fn ray_box(d: DVec3, pose: &Frame, half: DVec3) -> Option<f64> {
    let inv = pose.inverse();
    let o = inv.t;
    let dir = inv.q * d;
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for i in 0..3 {
        let (a, b) = ((-half[i] - o[i]) / dir[i], (half[i] - o[i]) / dir[i]);
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    (t0 <= t1 && t0 > 0.0).then_some(t0)
}

/// Distance from a point to the surface of a box (negative inside).
fn box_distance(pose: &Frame, half: DVec3, p: DVec3) -> f64 {
    let l = pose.inverse().apply(p);
    let q = l.abs() - half;
    q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
}

fn joint(h: &HandJoints, j: usize) -> DVec3 {
    DVec3::from_array(h.positions[j].map(f64::from))
}

fn joint_frame(h: &HandJoints, j: usize) -> Frame {
    let [x, y, z, w] = h.orientations[j].map(f64::from);
    Frame {
        q: DQuat::from_xyzw(x, y, z, w).normalize(),
        t: joint(h, j),
    }
}

/// What a pixel shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Surface {
    Nothing,
    Table,
    Object,
    Skin,
}

/// The surface an albedo was shaded from (colour = albedo x shade x 255).
fn surface_of_colour(c: [u8; 3]) -> Surface {
    if c == BACKGROUND {
        return Surface::Nothing;
    }
    let c = DVec3::new(c[0].into(), c[1].into(), c[2].into());
    let error = |albedo: [f32; 3]| {
        let a = DVec3::new(albedo[0].into(), albedo[1].into(), albedo[2].into()) * 255.0;
        let s = c.dot(a) / a.dot(a);
        (c - a * s).length()
    };
    let table = error(TABLE[0]).min(error(TABLE[1]));
    let object = error(OBJECT);
    let skin = error(SKIN);
    if skin <= table && skin <= object {
        Surface::Skin
    } else if object <= table {
        Surface::Object
    } else {
        Surface::Table
    }
}

/// The config of the tests' rig and what the tests derive from it.
struct Truth {
    pitch: f64,
    below: f64,
    table_half_width: f64,
    table_edges: [f64; 2],
    object_half: DVec3,
    lift: f64,
}

impl Truth {
    fn of(config: &serde_json::Value) -> Self {
        let c: dexflow_operators::sources::sim_rig::SimRigConfig =
            serde_json::from_value(config.clone()).unwrap();
        Self {
            pitch: c.mount_pitch_deg.to_radians(),
            below: c.table.below_chest_m,
            table_half_width: 0.5 * c.table.width_m,
            table_edges: c.table.edges_m,
            object_half: DVec3::from_array(c.object.size_m) * 0.5,
            lift: c.object.lift_m,
        }
    }
    /// The world's up (the table normal): the level room's +y seen from the pitched chest.
    fn up(&self) -> DVec3 {
        DVec3::new(0.0, self.pitch.cos(), self.pitch.sin())
    }
    /// Depth (along the optical axis) at which the camera ray `d` meets the table top, if it does.
    fn table_depth(&self, camera: &Frame, d: DVec3) -> Option<f64> {
        let n = self.up();
        let o = camera.t;
        let dir = camera.q * d;
        let t = (-self.below - n.dot(o)) / n.dot(dir);
        if t <= 0.0 {
            return None;
        }
        // Inside the top, in the level room frame (x right, z back).
        let room = DQuat::from_rotation_x(-self.pitch) * (o + dir * t);
        let inside = room.x.abs() <= self.table_half_width
            && -room.z >= self.table_edges[0]
            && -room.z <= self.table_edges[1];
        inside.then_some(t)
    }
}

/// The nearest surface along camera ray `d` and its depth: the table, the object at `object`, and
/// the hands as capsules on the published joints and palm boxes on their wrist frames.
fn cast(
    truth: &Truth,
    camera: &Frame,
    object: &Frame,
    hands: &[&HandJoints; 2],
    d: DVec3,
) -> (Surface, f64) {
    let world = |p: DVec3| camera.inverse().apply(p);
    let mut best = (Surface::Nothing, f64::INFINITY);
    let mut take = |s: Surface, t: Option<f64>| {
        if let Some(t) = t
            && t < best.1
        {
            best = (s, t);
        }
    };
    take(Surface::Table, truth.table_depth(camera, d));
    take(
        Surface::Object,
        ray_box(d, &camera.inverse().then(object), truth.object_half),
    );
    for h in hands {
        let mirror = if h.side == 1 { 1.0 } else { -1.0 };
        for (b, &(i, j)) in hand_model::BONES.iter().enumerate() {
            let r = hand_model::BONE_RADII[b];
            take(
                Surface::Skin,
                ray_capsule(d, world(joint(h, i)), world(joint(h, j)), r),
            );
        }
        let c = hand_model::PALM_CENTER;
        let centre = DVec3::new(c[0], c[1], mirror * c[2]);
        let wrist = joint_frame(h, hand_model::WRIST);
        let palm = Frame {
            q: wrist.q,
            t: wrist.apply(centre),
        };
        take(
            Surface::Skin,
            ray_box(
                d,
                &camera.inverse().then(&palm),
                DVec3::from_array(hand_model::PALM_HALF_EXTENTS),
            ),
        );
    }
    best
}

fn is_unit(q: [f64; 4], tol: f64) -> bool {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    (n - 1.0).abs() < tol && q.iter().all(|v| v.is_finite())
}

// ---------------------------------------------------------------------------------------------
// Tests.

#[test]
fn declares_its_ports_and_rejects_bad_config() {
    let d = dexflow_runtime::host::describe::<SimRig>(&serde_json::Value::Null).unwrap();
    let outputs: Vec<_> = d
        .outputs
        .iter()
        .map(|o| (o.name.as_str(), o.type_name.as_str(), o.max_slice_len))
        .collect();
    assert_eq!(
        outputs,
        [
            ("chest", "dexflow.Pose.v1", None),
            ("left_wrist", "dexflow.Pose.v1", None),
            ("right_wrist", "dexflow.Pose.v1", None),
            ("left_hand", "dexflow.HandJoints.v1", None),
            ("right_hand", "dexflow.HandJoints.v1", None),
            ("rgbd", "dexflow.RgbdHeader.v1[u8]", Some(1280 * 720 * 5)),
        ]
    );
    assert!(d.inputs.is_empty());
    let small =
        dexflow_runtime::host::describe::<SimRig>(&json!({ "width": 64, "height": 48 })).unwrap();
    assert_eq!(small.outputs[5].max_slice_len, Some(64 * 48 * 5));
    for (config, at) in [
        (json!({ "colour": true }), ""),
        (json!({ "width": 0 }), ".width"),
        (json!({ "depth_every": 0 }), ".depth_every"),
        (json!({ "cycle_s": 0.5 }), ".cycle_s"),
        (
            json!({ "noise": { "position_m": -1.0 } }),
            ".noise.position_m",
        ),
        (json!({ "noise": { "positon_m": 0.001 } }), ".noise"),
        (
            json!({ "object": { "size_m": [0.5, 0.1, 0.05] } }),
            ".object.size_m[0]",
        ),
        (
            json!({ "object": { "position_m": [0.0, 2.0] } }),
            ".object.position_m[1]",
        ),
        (
            json!({ "intrinsics": { "fx": 0.0, "fy": 1.0, "cx": 0.0, "cy": 0.0 } }),
            ".intrinsics.fx",
        ),
        (
            json!({ "table": { "edges_m": [0.2, 0.3] } }),
            ".table.edges_m[1]",
        ),
    ] {
        let e = dexflow_runtime::host::describe::<SimRig>(&config).unwrap_err();
        let path: String = e
            .path
            .iter()
            .map(|s| match s {
                dexflow_runtime::catalog::PathSegment::Key(k) => format!(".{k}"),
                dexflow_runtime::catalog::PathSegment::Index(i) => format!("[{i}]"),
            })
            .collect();
        assert!(path.starts_with(at), "{config}: {path} {}", e.message);
        assert!(!e.message.is_empty());
    }
}

#[test]
fn frames_and_poses_carry_their_sizes_frames_and_stamps() {
    let d = domain("headers");
    let mut b = Bench::open(&d, "sr-headers", json!({ "seed": 1 }));
    let ts = ticks(4);
    for &t in &ts {
        b.tick(t);
    }
    let s = b.seen();
    assert_eq!(s.frames.len(), 4);
    for (k, (h, bytes)) in s.frames.iter().enumerate() {
        let depth = k % 2 == 0;
        assert_eq!((h.width, h.height), (1280, 720));
        assert_eq!(h.frame_id.as_str(), "camera");
        assert_eq!(
            (h.color_encoding, h.depth_encoding),
            (COLOR_RGB8, DEPTH_U16_MM)
        );
        assert_eq!(h.has_depth, u32::from(depth));
        assert_eq!(
            bytes.len(),
            if depth {
                1280 * 720 * 5
            } else {
                1280 * 720 * 3
            }
        );
        assert_eq!(bytes.len(), h.color_len() + h.depth_len());
        assert_eq!(h.depth_scale_m, 0.001);
        assert_eq!(h.intrinsics, DEXCAP_INTRINSICS);
        assert_eq!(
            h.header.capture_ns, ts[k],
            "the colour was true at the tick"
        );
        assert_eq!(h.header.origin_ns, ts[k]);
        assert_eq!(h.depth_capture_ns, if depth { ts[k] } else { 0 });
        assert_eq!(h.header.seq, k as u64);
    }
    for (poses, child) in [
        (&s.chest, "chest"),
        (&s.wrists[0], "left_wrist"),
        (&s.wrists[1], "right_wrist"),
    ] {
        assert_eq!(poses.len(), 4);
        for (k, p) in poses.iter().enumerate() {
            assert_eq!(p.frame_id.as_str(), "world");
            assert_eq!(p.child_frame_id.as_str(), child);
            assert_eq!(p.header.capture_ns, ts[k]);
        }
    }
    for (side, hands) in s.hands.iter().enumerate() {
        assert_eq!(hands.len(), 4);
        for (k, h) in hands.iter().enumerate() {
            assert_eq!(h.side, side as u32);
            assert_eq!(h.frame_id.as_str(), "world");
            assert_eq!(h.header.capture_ns, ts[k]);
        }
    }
    // The world frame is the chest's pose at start.
    let first = &s.chest[0];
    assert_eq!(first.position, [0.0; 3]);
    assert!(
        (first.orientation[3] - 1.0).abs() < 1e-12,
        "{:?}",
        first.orientation
    );
}

#[test]
fn intrinsics_scale_with_the_image_and_can_be_set() {
    let d = domain("intrinsics");
    let mut b = Bench::open(&d, "sr-k", json!({ "width": 640, "height": 360 }));
    b.tick(1_000_000_000);
    let k = b.seen().frames[0].0.intrinsics;
    assert!((k.fx - DEXCAP_INTRINSICS.fx / 2.0).abs() < 1e-9);
    assert!((k.fy - DEXCAP_INTRINSICS.fy / 2.0).abs() < 1e-9);
    assert!((k.cx - ((DEXCAP_INTRINSICS.cx + 0.5) / 2.0 - 0.5)).abs() < 1e-9);
    assert!((k.cy - ((DEXCAP_INTRINSICS.cy + 0.5) / 2.0 - 0.5)).abs() < 1e-9);
    let mut b = Bench::open(
        &d,
        "sr-k2",
        json!({ "width": 64, "height": 48,
                "intrinsics": { "fx": 50.0, "fy": 51.0, "cx": 31.5, "cy": 23.5 } }),
    );
    b.tick(1_000_000_000);
    let (h, bytes) = &b.seen().frames[0];
    assert_eq!(
        h.intrinsics,
        Intrinsics {
            fx: 50.0,
            fy: 51.0,
            cx: 31.5,
            cy: 23.5
        }
    );
    assert_eq!(bytes.len(), 64 * 48 * 5);
}

#[test]
fn depth_comes_on_every_other_frame_or_as_configured() {
    let d = domain("cadence");
    for (every, graph) in [(2u64, "sr-c2"), (3, "sr-c3"), (1, "sr-c1")] {
        let mut b = Bench::open(
            &d,
            graph,
            json!({ "width": 80, "height": 48, "depth_every": every }),
        );
        let ts = ticks(9);
        for &t in &ts {
            b.tick(t);
        }
        let has: Vec<u32> = b.seen().frames.iter().map(|f| f.0.has_depth).collect();
        let want: Vec<u32> = (0..9).map(|k| u32::from(k % every == 0)).collect();
        assert_eq!(has, want, "depth_every {every}");
        // The colour of a frame without depth is rendered all the same.
        for (h, bytes) in &b.seen().frames {
            assert_eq!(bytes.len(), h.color_len() + h.depth_len());
            assert!(bytes[..h.color_len()].iter().any(|&v| v != bytes[0]));
        }
    }
}

#[test]
fn the_same_seed_gives_the_same_bytes_and_another_seed_does_not() {
    let d = domain("determinism");
    let config = |seed: u64| json!({ "seed": seed, "width": 320, "height": 180 });
    let mut a = Bench::open(&d, "sr-da", config(11));
    let mut b = Bench::open(&d, "sr-db", config(11));
    let mut c = Bench::open(&d, "sr-dc", config(12));
    for t in episode_ticks() {
        a.tick(t);
        b.tick(t);
        c.tick(t);
    }
    let (a, b, c) = (a.seen(), b.seen(), c.seen());
    assert_eq!(a.frames.len(), episode_ticks().len());
    let unpublished = |h: &RgbdHeader| {
        let mut h = *h;
        h.header.publish_ns = 0;
        h
    };
    for (fa, fb) in a.frames.iter().zip(&b.frames) {
        assert_eq!(unpublished(&fa.0), unpublished(&fb.0), "headers");
        assert!(fa.1 == fb.1, "frames of the same seed are byte-identical");
    }
    let strip = |p: &Pose| (p.position, p.orientation);
    let strip_hand = |h: &HandJoints| (h.positions, h.orientations);
    assert_eq!(
        a.chest.iter().map(strip).collect::<Vec<_>>(),
        b.chest.iter().map(strip).collect::<Vec<_>>()
    );
    for i in 0..2 {
        assert_eq!(
            a.wrists[i].iter().map(strip).collect::<Vec<_>>(),
            b.wrists[i].iter().map(strip).collect::<Vec<_>>()
        );
        assert_eq!(
            a.hands[i].iter().map(strip_hand).collect::<Vec<_>>(),
            b.hands[i].iter().map(strip_hand).collect::<Vec<_>>()
        );
    }
    // Another seed: other jitter, other breathing.
    let moved = a.chest[1..]
        .iter()
        .zip(&c.chest[1..])
        .all(|(x, y)| x.position != y.position);
    assert!(moved, "the chest differs at every tick after the first");
    assert!(
        a.hands[1]
            .iter()
            .zip(&c.hands[1])
            .all(|(x, y)| x.positions != y.positions)
    );
    let differing = a
        .frames
        .iter()
        .zip(&c.frames)
        .filter(|(x, y)| x.1 != y.1)
        .count();
    assert!(differing >= a.frames.len() - 1, "{differing} frames differ");
}

#[test]
fn depth_at_the_image_centre_is_the_distance_to_the_table() {
    let d = domain("centre");
    let config = json!({ "seed": 5 });
    let truth = Truth::of(&config);
    let mut b = Bench::open(&d, "sr-centre", config);
    for &t in &ticks(5) {
        b.tick(t);
    }
    let s = b.seen();
    let (mut checked, mut on_table) = (0, 0);
    for (k, frame) in s
        .frames
        .iter()
        .enumerate()
        .filter(|(_, f)| f.0.has_depth == 1)
    {
        let camera = camera_of(&s.chest[k]);
        let intr = frame.0.intrinsics;
        let (u, v) = (intr.cx.round() as usize, intr.cy.round() as usize);
        let want = truth
            .table_depth(&camera, pixel_ray(&intr, u, v))
            .expect("the optical axis meets the table");
        let got = f64::from(depth_at(frame, u, v)) / 1000.0;
        assert!(
            (got - want).abs() <= 0.0011,
            "centre depth {got} m, the table is {want} m away"
        );
        // And along rows above the object, where nothing stands in front of the table: the table
        // where the ray meets its top, no return past its edges.
        for v in [40, 160, 250, 300, 340] {
            for u in (0..1280).step_by(40) {
                let got = f64::from(depth_at(frame, u, v)) / 1000.0;
                match truth.table_depth(&camera, pixel_ray(&intr, u, v)) {
                    Some(want) => {
                        assert!((got - want).abs() <= 0.0011, "({u}, {v}): {got} vs {want}");
                        on_table += 1;
                    }
                    None => assert_eq!(got, 0.0, "({u}, {v}) looks past the table"),
                }
            }
        }
        checked += 1;
    }
    assert_eq!(checked, 3);
    assert!(on_table > 150, "{on_table} table pixels checked");
}

#[test]
fn fingertips_land_on_pixels_of_their_own_depth() {
    let d = domain("tips");
    let config = json!({ "seed": 2, "width": 640, "height": 360, "depth_every": 1 });
    let mut b = Bench::open(&d, "sr-tips", config);
    let ts: Vec<u64> = (0..64).map(|k| 1_000_000_000 + k * 125_000_000).collect();
    for &t in &ts {
        b.tick(t);
    }
    let s = b.seen();
    let (mut visible, mut in_image, mut facing) = (0, 0, 0);
    for (k, frame) in s.frames.iter().enumerate() {
        let camera = camera_of(&s.chest[k]);
        let to_camera = camera.inverse();
        let intr = frame.0.intrinsics;
        for hand in &s.hands {
            let h = &hand[k];
            for f in 0..5 {
                let tip = hand_model::joint_index(f, 3);
                let p = to_camera.apply(joint(h, tip));
                let u = (intr.fx * p.x / p.z + intr.cx).round();
                let v = (intr.fy * p.y / p.z + intr.cy).round();
                if !(u >= 0.0 && v >= 0.0 && u < 640.0 && v < 360.0) {
                    continue;
                }
                in_image += 1;
                let (u, v) = (u as usize, v as usize);
                let ray = pixel_ray(&intr, u, v);
                // The fingertip is the end of the distal capsule: the ray through its pixel
                // meets that capsule (or something in front of it).
                let radius = hand_model::BONE_RADII[4 * f + 3];
                let distal = to_camera.apply(joint(h, tip - 1));
                let want = ray_capsule(ray, distal, p, radius).expect("the tip's own pixel");
                let got = f64::from(depth_at(frame, u, v)) / 1000.0;
                assert!(got > 0.0, "frame {k}, finger {f}: no depth at the tip");
                assert!(
                    got <= want + 0.002,
                    "frame {k}, finger {f}: depth {got} behind the fingertip's skin {want}"
                );
                if got >= want - 0.002 {
                    // Not hidden: the depth is the fingertip's skin, and so is the colour.
                    visible += 1;
                    assert!(
                        (got - want).abs() <= 0.002,
                        "frame {k}, finger {f}: depth {got}, the fingertip's skin {want}"
                    );
                    assert_eq!(surface_of_colour(colour_at(frame, u, v)), Surface::Skin);
                    // Where the ray meets the round end of the finger first (the finger does not
                    // point away from the camera), that is within the radius of the joint's z.
                    if ray_sphere(ray, p, radius).is_some_and(|t| (t - want).abs() < 1e-4) {
                        facing += 1;
                        assert!(
                            (got - p.z).abs() <= radius + 0.002,
                            "frame {k}, finger {f}: depth {got}, joint z {}",
                            p.z
                        );
                    }
                }
            }
        }
    }
    assert!(in_image >= 300, "{in_image} fingertips in view");
    assert!(
        visible * 3 >= in_image,
        "{visible} of {in_image} fingertips visible"
    );
    assert!(
        facing >= 40,
        "{facing} of {visible} visible fingertips face the camera"
    );
}

#[test]
fn the_image_is_the_scene_the_streams_describe() {
    let d = domain("scene");
    let config = json!({ "seed": 9, "width": 320, "height": 180, "depth_every": 1 });
    let truth = Truth::of(&config);
    let mut b = Bench::open(&d, "sr-scene", config);
    let ts = episode_ticks();
    for &t in &ts {
        b.tick(t);
    }
    let rig = b.rig.operator();
    let scene = rig.scene().unwrap();
    let s = b.seen();
    let (mut pixels, mut depth_off, mut surface_off) = (0usize, 0usize, 0usize);
    let mut surfaces = BTreeMap::new();
    for (k, frame) in s.frames.iter().enumerate() {
        let camera = camera_of(&s.chest[k]);
        let intr = frame.0.intrinsics;
        // The object is not on any stream: its pose comes from the rig's own scene.
        let o = scene.state_at(rig.script_time(ts[k])).object;
        let object = Frame {
            q: o.rotation,
            t: o.translation,
        };
        let hands = [&s.hands[0][k], &s.hands[1][k]];
        for v in 0..180 {
            for u in 0..320 {
                let mm = depth_at(frame, u, v);
                let colour = colour_at(frame, u, v);
                // Colour agrees with depth: no return is background, any return is not.
                assert_eq!(mm == 0, colour == BACKGROUND, "frame {k} ({u}, {v})");
                let (want_surface, want_t) =
                    cast(&truth, &camera, &object, &hands, pixel_ray(&intr, u, v));
                let want_mm = if want_t.is_finite() {
                    (want_t * 1000.0).round()
                } else {
                    0.0
                };
                pixels += 1;
                if (f64::from(mm) - want_mm).abs() > 1.0 {
                    depth_off += 1;
                }
                let got_surface = surface_of_colour(colour);
                if got_surface != want_surface {
                    surface_off += 1;
                }
                *surfaces
                    .entry(format!("{want_surface:?}"))
                    .or_insert(0usize) += 1;
            }
        }
    }
    // Pixels whose ray grazes a silhouette may go either way in single precision.
    assert!(
        depth_off * 10_000 <= pixels,
        "{depth_off} of {pixels} depths differ by > 1 mm"
    );
    assert!(
        surface_off * 10_000 <= pixels,
        "{surface_off} of {pixels} pixels show another surface"
    );
    for s in ["Nothing", "Table", "Object", "Skin"] {
        assert!(surfaces.get(s).copied().unwrap_or(0) > 500, "{surfaces:?}");
    }
}

#[test]
fn the_hand_reaches_grasps_and_lifts_the_object() {
    let d = domain("script");
    let config = json!({ "seed": 3, "width": 64, "height": 36 });
    let truth = Truth::of(&config);
    let mut b = Bench::open(&d, "sr-script", config);
    let ts = ticks(8 * 60 + 1);
    for &t in &ts {
        b.tick(t);
    }
    let rig = b.rig.operator();
    let scene = rig.scene().unwrap();
    let s = b.seen();
    let up = truth.up();
    let rest_height = -truth.below + truth.object_half.y;
    let tip_gap = |k: usize| -> ([f64; 5], Frame, Phase) {
        let t = rig.script_time(ts[k]);
        let o = scene.state_at(t).object;
        let object = Frame {
            q: o.rotation,
            t: o.translation,
        };
        let h = &s.hands[1][k];
        let gaps = [0, 1, 2, 3, 4].map(|f| {
            box_distance(
                &object,
                truth.object_half,
                joint(h, hand_model::joint_index(f, 3)),
            )
        });
        (gaps, object, phase_at(t, 8.0).0)
    };
    let mut min_gap_before = f64::INFINITY;
    let mut trend = Vec::new();
    let mut held = 0;
    let mut top = f64::NEG_INFINITY;
    for k in 0..ts.len() {
        let (gaps, object, phase) = tip_gap(k);
        let height = up.dot(object.t);
        let nearest = gaps.iter().copied().fold(f64::INFINITY, f64::min);
        match phase {
            Phase::Rest | Phase::Reach | Phase::Approach => {
                assert!(
                    (height - rest_height).abs() < 1e-6,
                    "the object waits on the table"
                );
                min_gap_before = min_gap_before.min(nearest);
                if k + 1 < ts.len() {
                    // The first episode (the last tick starts the next one).
                    let wrist = joint(&s.hands[1][k], 0);
                    trend.push((gaps.iter().sum::<f64>() / 5.0, (wrist - object.t).length()));
                }
            }
            Phase::Lift | Phase::Hold | Phase::Lower => {
                held += 1;
                // Every fingertip is on the object: its joint within ~1-2 cm of the surface,
                // never deep inside it.
                for (f, g) in gaps.iter().enumerate() {
                    assert!(
                        (0.003..=0.02).contains(g),
                        "frame {k} ({phase:?}): fingertip {f} is {g} m from the surface"
                    );
                }
                assert!(gaps.iter().sum::<f64>() / 5.0 <= 0.012);
                top = top.max(height);
            }
            _ => {}
        }
    }
    assert!(held > 100);
    // The hand comes from afar (fingertips a hand's width and more from the object) and closes
    // in steadily, to the open hand by the object, then the grasp.
    assert!(trend[0].0 > 0.1, "{:?}", trend[0]);
    let (_, arrived) = *trend.last().unwrap();
    assert!(
        arrived < 0.08,
        "the wrist ends {arrived} m from the object's centre"
    );
    assert!(
        trend.windows(30).all(|w| w[w.len() - 1].1 <= w[0].1 + 1e-3),
        "{trend:?}"
    );
    assert!(
        min_gap_before > 0.0,
        "no fingertip enters the object before the grasp"
    );
    // Lifted, and back on the table at the end.
    assert!(
        top - rest_height >= 0.95 * truth.lift,
        "lifted by {}",
        top - rest_height
    );
    let (_, object, _) = tip_gap(ts.len() - 1);
    assert!((up.dot(object.t) - rest_height).abs() < 1e-6);
    // The hand returns to where it started.
    let first = joint(&s.hands[1][0], 0);
    let last = joint(&s.hands[1][ts.len() - 1], 0);
    assert!((first - last).length() < 0.005);
}

#[test]
fn every_pose_is_finite_with_unit_quaternions() {
    let d = domain("finite");
    let mut b = Bench::open(
        &d,
        "sr-finite",
        json!({ "seed": 4, "width": 32, "height": 18, "cycle_s": 4.0 }),
    );
    let ts = ticks(4 * 60 + 1);
    for &t in &ts {
        b.tick(t);
    }
    let s = b.seen();
    for p in s.chest.iter().chain(&s.wrists[0]).chain(&s.wrists[1]) {
        assert!(is_unit(p.orientation, 1e-9), "{p:?}");
        assert!(
            p.position.iter().all(|v| v.is_finite() && v.abs() < 2.0),
            "{p:?}"
        );
    }
    for h in s.hands[0].iter().chain(&s.hands[1]) {
        for j in 0..HAND_JOINTS {
            assert!(
                is_unit(h.orientations[j].map(f64::from), 1e-5),
                "joint {j}: {h:?}"
            );
            assert!(
                h.positions[j]
                    .iter()
                    .all(|v| v.is_finite() && v.abs() < 2.0)
            );
        }
    }
    // The chest only breathes and sways.
    assert!(
        s.chest
            .iter()
            .all(|p| DVec3::from_array(p.position).length() < 0.02)
    );
    // A wrist pose is the glove's wrist joint and its frame.
    for side in 0..2 {
        for (w, h) in s.wrists[side].iter().zip(&s.hands[side]) {
            let j = joint(h, 0);
            assert!((DVec3::from_array(w.position) - j).length() < 1e-6);
            let q = joint_frame(h, 0).q;
            let wq = Frame::of_pose(w).q;
            assert!(q.dot(wq).abs() > 1.0 - 1e-6);
        }
    }
}

#[test]
fn hands_are_right_handed_and_keep_their_bone_lengths() {
    let d = domain("bones");
    let mut b = Bench::open(&d, "sr-bones", json!({ "width": 32, "height": 18 }));
    for t in episode_ticks() {
        b.tick(t);
    }
    let s = b.seen();
    let lengths =
        |h: &HandJoints| hand_model::BONES.map(|(i, j)| (joint(h, i) - joint(h, j)).length());
    let reference = lengths(&s.hands[1][0]);
    for side in 0..2 {
        for h in &s.hands[side] {
            for (a, b) in lengths(h).iter().zip(&reference) {
                assert!(
                    (a - b).abs() < 1e-5,
                    "the left hand mirrors the right, bones are rigid"
                );
            }
            // Frames are right-handed: the hand's +X runs to the middle knuckle, +Z = X x Y.
            let wrist = joint_frame(h, 0);
            let x = wrist.q * DVec3::X;
            let to_middle = (joint(h, hand_model::joint_index(2, 0)) - wrist.t).normalize();
            assert!(x.dot(to_middle) > 0.99);
            // The thumb is on the hand's -Z side on the right hand, +Z on the left.
            let thumb = wrist
                .inverse()
                .apply(joint(h, hand_model::joint_index(0, 0)));
            let little = wrist
                .inverse()
                .apply(joint(h, hand_model::joint_index(4, 0)));
            if h.side == 1 {
                assert!(thumb.z < 0.0 && little.z > 0.0);
            } else {
                assert!(thumb.z > 0.0 && little.z < 0.0);
            }
        }
    }
}

#[test]
fn the_scene_and_the_renderer_allocate_nothing_per_frame() {
    use dexflow_operators::sources::sim_rig::{Renderer, Scene, SimRigConfig};
    let config = SimRigConfig {
        width: 320,
        height: 180,
        ..SimRigConfig::default()
    };
    let scene = Scene::new(&config);
    let mut r = Renderer::new(320, 180, config.resolved_intrinsics(), config.max_depth_m);
    let mut colour = vec![0u8; r.color_len()];
    let mut depth = vec![0u8; r.depth_len()];
    ALLOCATIONS.with(|c| c.set(0));
    for k in 0..40 {
        ARMED.with(|a| a.set(true));
        let state = scene.state_at(k as f64 * 0.2);
        r.render(&scene, &state, &mut colour, Some(&mut depth));
        ARMED.with(|a| a.set(false));
    }
    assert_eq!(ALLOCATIONS.with(Cell::get), 0);
}

#[test]
fn a_step_allocates_nothing_of_its_own() {
    let d = domain("alloc");
    let mut b = Bench::open(&d, "sr-alloc", json!({ "width": 320, "height": 180 }));
    let ts = ticks(12);
    // Warm up the ports.
    b.tick(ts[0]);
    b.tick(ts[1]);
    ALLOCATIONS.with(|c| c.set(0));
    for &t in &ts[2..] {
        ARMED.with(|a| a.set(true));
        let r = b.rig.step_at(t);
        ARMED.with(|a| a.set(false));
        r.unwrap();
        b.sink.step_at(t + 1_000).unwrap();
    }
    // iceoryx2 0.10 allocates the shared state of every loaned sample (an `Rc`); the step itself
    // adds nothing to that: at most one allocation per sample published (six per step).
    let per_step = ALLOCATIONS.with(Cell::get) as f64 / 10.0;
    assert!(per_step <= 6.0, "{per_step} allocations per step");
}

#[test]
fn a_replacement_continues_the_script_where_it_was() {
    let d = domain("swap");
    let mut b = Bench::open(&d, "sr-swap", json!({ "width": 32, "height": 18 }));
    let ts = ticks(5);
    for &t in &ts {
        b.tick(t);
    }
    let old = b.rig.operator();
    let state = old.freeze();
    assert_eq!((state.t0_ns, state.frames), (ts[0], 5));
    let config = old.config().clone();
    let mut fresh = SimRig::new(config, &mut PortDecl::new()).unwrap();
    fresh.thaw(state);
    let later = ts[4] + 1_000_000_000;
    assert_eq!(fresh.script_time(later), old.script_time(later));
    assert_eq!(fresh.freeze(), state);
}

#[test]
fn any_image_size_renders() {
    let d = domain("sizes");
    for (w, h) in [(1, 1), (3, 2), (17, 5), (641, 359)] {
        let mut b = Bench::open(
            &d,
            &format!("sr-size-{w}x{h}"),
            json!({ "width": w, "height": h }),
        );
        for t in episode_ticks() {
            b.tick(t);
        }
        for (hd, bytes) in &b.seen().frames {
            assert_eq!((hd.width, hd.height), (w, h));
            assert_eq!(bytes.len(), hd.color_len() + hd.depth_len());
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Golden reference: seed 7 at 160x90, in three phases of the episode, compared with images and
// poses kept in `tests/golden/sim_rig/`. The other tests check the rig against geometry; this
// one catches any change at all in what it renders. After an intended change, look at the new
// PNGs and re-bless: `DEXFLOW_BLESS=1 cargo test -p dexflow-operators --test sim_rig golden`.

/// (phase, script time in s): the script starts at the first tick.
const GOLDEN_TICKS: [(Phase, &str, f64); 4] = [
    (Phase::Rest, "rest", 0.0),
    (Phase::Approach, "approach", 2.5),
    (Phase::Close, "close", 3.3),
    (Phase::Lift, "lift", 4.5),
];

fn golden_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/sim_rig")
}

fn write_png(path: &std::path::Path, w: u32, h: u32, colour: png::ColorType, bytes: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut e = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    e.set_color(colour);
    e.set_depth(if colour == png::ColorType::Grayscale {
        png::BitDepth::Sixteen
    } else {
        png::BitDepth::Eight
    });
    e.write_header().unwrap().write_image_data(bytes).unwrap();
}

fn read_png(path: &std::path::Path) -> Vec<u8> {
    let file = std::fs::File::open(path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (bless with DEXFLOW_BLESS=1 after checking the images)",
            path.display()
        )
    });
    let mut r = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    buf
}

#[test]
fn golden_frames_and_poses_of_seed_7() {
    let d = domain("golden");
    let (w, h) = (160u32, 90u32);
    let mut b = Bench::open(
        &d,
        "sr-golden",
        json!({ "seed": 7, "width": w, "height": h, "depth_every": 1 }),
    );
    for (phase, _, s) in GOLDEN_TICKS {
        let t = 1_000_000_000 + (s * 1e9) as u64;
        b.tick(t);
        assert_eq!(phase_at(b.rig.operator().script_time(t), 8.0).0, phase);
    }
    let seen = b.seen();
    assert_eq!(seen.frames.len(), GOLDEN_TICKS.len());
    let bless = std::env::var_os("DEXFLOW_BLESS").is_some();
    let dir = golden_dir();
    let pose = |p: &Pose| json!({ "position": p.position, "orientation": p.orientation });
    let hand = |j: &HandJoints| json!({ "positions": j.positions, "orientations": j.orientations });
    let poses = json!(
        GOLDEN_TICKS
            .iter()
            .enumerate()
            .map(|(i, (_, phase, _))| json!({
                "phase": phase,
                "chest": pose(&seen.chest[i]),
                "left_wrist": pose(&seen.wrists[0][i]),
                "right_wrist": pose(&seen.wrists[1][i]),
                "left_hand": hand(&seen.hands[0][i]),
                "right_hand": hand(&seen.hands[1][i]),
            }))
            .collect::<Vec<_>>()
    );
    let poses_file = dir.join("poses.json");
    if bless {
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(&poses_file, serde_json::to_string_pretty(&poses).unwrap()).unwrap();
    }
    let golden: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&poses_file)
            .unwrap_or_else(|e| panic!("{}: {e}", poses_file.display())),
    )
    .unwrap();
    // Every number to 1e-9 (the file keeps f64s exactly; the slack is for a libm's last bit).
    fn compare(path: &str, a: &serde_json::Value, b: &serde_json::Value) {
        match (a, b) {
            (serde_json::Value::Number(x), serde_json::Value::Number(y)) => {
                let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                assert!((x - y).abs() <= 1e-9, "{path}: {x} against golden {y}");
            }
            (serde_json::Value::Array(x), serde_json::Value::Array(y)) => {
                assert_eq!(x.len(), y.len(), "{path}");
                for (i, (x, y)) in x.iter().zip(y).enumerate() {
                    compare(&format!("{path}[{i}]"), x, y);
                }
            }
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                assert_eq!(x.len(), y.len(), "{path}");
                for (k, x) in x {
                    compare(&format!("{path}.{k}"), x, &y[k]);
                }
            }
            _ => assert_eq!(a, b, "{path}"),
        }
    }
    compare("poses", &poses, &golden);

    for (i, (_, phase, _)) in GOLDEN_TICKS.iter().enumerate() {
        let (header, bytes) = &seen.frames[i];
        assert_eq!(header.has_depth, 1, "{phase}: depth on every frame");
        let colour = &bytes[..header.color_len()];
        // Depth as the 16-bit big-endian grey PNGs that DexCap writes.
        let depth: Vec<u8> = bytes[header.color_len()..]
            .chunks_exact(2)
            .flat_map(|c| [c[1], c[0]])
            .collect();
        let (cf, df) = (
            dir.join(format!("{phase}_colour.png")),
            dir.join(format!("{phase}_depth.png")),
        );
        if bless {
            write_png(&cf, w, h, png::ColorType::Rgb, colour);
            write_png(&df, w, h, png::ColorType::Grayscale, &depth);
        }
        let (gc, gd) = (read_png(&cf), read_png(&df));
        assert_eq!(gc.len(), colour.len(), "{phase}: colour size");
        assert_eq!(gd.len(), depth.len(), "{phase}: depth size");
        // A pixel whose ray grazes an edge may flip; more than 0.5% of them flipping is a change.
        let n = (w * h) as usize;
        let depth_off = (0..n)
            .filter(|&k| {
                let a = u16::from_be_bytes([depth[2 * k], depth[2 * k + 1]]);
                let g = u16::from_be_bytes([gd[2 * k], gd[2 * k + 1]]);
                a.abs_diff(g) > 2
            })
            .count();
        let colour_off = (0..n)
            .filter(|&k| (0..3).any(|c| colour[3 * k + c].abs_diff(gc[3 * k + c]) > 8))
            .count();
        assert!(
            depth_off * 200 <= n && colour_off * 200 <= n,
            "{phase}: {depth_off} depth and {colour_off} colour pixels of {n} differ from {}",
            dir.display()
        );
        // The golden images are not blank: the scene is in them.
        let distinct: std::collections::BTreeSet<_> = gd.chunks_exact(2).collect();
        assert!(
            distinct.len() > 50,
            "{phase}: golden depth has {} values",
            distinct.len()
        );
    }
}
