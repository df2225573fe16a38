//! The 60 -> 20 Hz resampler on scripted streams with known motion: interpolation is exact for
//! linear motion and constant rotation, stays exact when the source jitters and drops samples,
//! picks the nearest glove and RGB-D frames (depth from the nearest frame that has depth),
//! rejects bad samples, and reports skew and missing streams.

use std::cell::RefCell;
use std::collections::{BTreeMap, VecDeque};

use dexflow_operators::transforms::resample::Resample;
use dexflow_runtime::host::Host;
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::operator::*;
use dexflow_runtime::port::EdgeParams;
use dexflow_schemas::*;
use iceoryx2::prelude::*;

thread_local! {
    static POSES: RefCell<VecDeque<Pose>> = const { RefCell::new(VecDeque::new()) };
    static HANDS: RefCell<VecDeque<HandJoints>> = const { RefCell::new(VecDeque::new()) };
    static FRAMES: RefCell<VecDeque<(u64, bool, u8)>> = const { RefCell::new(VecDeque::new()) };
}

const W: u32 = 8;
const H: u32 = 4;

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
struct Empty {}

/// Publishes whatever the test queued, with the stamps the test chose.
struct Feed {
    chest: Output<Pose>,
    hand: Output<HandJoints>,
    rgbd: SliceOutput<RgbdFrame>,
}
impl Operator for Feed {
    const KIND: &'static str = "t.feed";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            chest: p.output("chest"),
            hand: p.output("left_hand"),
            rgbd: p.slice_output("rgbd", RgbdHeader::max_len(W, H)),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        while let Some(p) = POSES.with(|q| q.borrow_mut().pop_front()) {
            ctx.send(&self.chest, &p)?;
        }
        while let Some(h) = HANDS.with(|q| q.borrow_mut().pop_front()) {
            ctx.send(&self.hand, &h)?;
        }
        while let Some((t, depth, fill)) = FRAMES.with(|q| q.borrow_mut().pop_front()) {
            let n = (W * H) as usize;
            let len = n * 3 + if depth { n * 2 } else { 0 };
            ctx.send_slice(&self.rgbd, len, |h, b| {
                *h = RgbdHeader {
                    width: W,
                    height: H,
                    color_encoding: COLOR_RGB8,
                    depth_encoding: DEPTH_U16_MM,
                    has_depth: u32::from(depth),
                    depth_capture_ns: if depth { t } else { 0 },
                    depth_scale_m: 0.001,
                    intrinsics: Intrinsics {
                        fx: 10.0,
                        fy: 10.0,
                        cx: 4.0,
                        cy: 2.0,
                    },
                    ..Default::default()
                };
                h.header.capture_ns = t;
                b.fill(fill);
            })?;
        }
        Ok(Step::Continue)
    }
}

#[derive(Default)]
struct Seen {
    chest: Vec<Pose>,
    hands: Vec<HandJoints>,
    frames: Vec<(RgbdHeader, Vec<u8>)>,
    skew: Vec<StreamSkew>,
}
thread_local! {
    static SEEN: RefCell<Seen> = RefCell::new(Seen::default());
}

struct Collect {
    chest: QueuedInput<Pose>,
    hand: QueuedInput<HandJoints>,
    rgbd: SliceInput<RgbdFrame>,
    skew: QueuedInput<StreamSkew>,
}
impl Operator for Collect {
    const KIND: &'static str = "t.collect";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            chest: p.queued_input("chest"),
            hand: p.queued_input("left_hand"),
            rgbd: p.slice_input("rgbd"),
            skew: p.queued_input("skew"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            ctx.for_each(&self.chest, |p| s.chest.push(*p));
            ctx.for_each(&self.hand, |h| s.hands.push(*h));
            ctx.for_each(&self.skew, |k| s.skew.push(*k));
            if let Some((h, b)) = ctx.fresh_slice(&self.rgbd) {
                s.frames.push((*h, b.to_vec()));
            }
        });
        Ok(Step::Continue)
    }
}

fn edge(service: String, max_slice_len: usize) -> EdgeParams {
    EdgeParams {
        service,
        buffer: 16,
        max_subscribers: 4,
        max_publishers: 2,
        max_slice_len,
    }
}

fn launch(
    graph: &str,
    node: &str,
    inputs: &[(&str, String, usize)],
    outputs: &[(&str, String, usize)],
    config: serde_json::Value,
) -> NodeLaunch {
    NodeLaunch {
        operator: "t".into(),
        config,
        inputs: inputs
            .iter()
            .map(|(p, s, l)| {
                (
                    p.to_string(),
                    InputLaunch {
                        edge: edge(s.clone(), *l),
                        queue: 16,
                        deadline_ns: None,
                        trigger: true,
                        from: s.clone(),
                    },
                )
            })
            .collect::<BTreeMap<_, _>>(),
        outputs: outputs
            .iter()
            .map(|(p, s, l)| (p.to_string(), edge(s.clone(), *l)))
            .collect(),
        ..NodeLaunch::new(graph, node)
    }
}

struct Rig {
    feed: Host<local::Service, Feed>,
    resample: Host<local::Service, Resample>,
    collect: Host<local::Service, Collect>,
}

fn rig(name: &str) -> Rig {
    let mut cfg = iceoryx2::config::Config::global_config().clone();
    cfg.global.prefix =
        FileName::new(format!("dfrs_{}_{name}_", std::process::id()).as_bytes()).unwrap();
    let s = |n: &str, o: &str| format!("dexflow/{name}/{n}/{o}");
    let max = RgbdHeader::max_len(W, H);
    let feed = Host::launch(
        launch(
            name,
            "feed",
            &[],
            &[
                ("chest", s("feed", "chest"), 0),
                ("left_hand", s("feed", "left_hand"), 0),
                ("rgbd", s("feed", "rgbd"), max),
            ],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    let mut outs: Vec<(&str, String, usize)> = [
        "chest",
        "left_wrist",
        "right_wrist",
        "left_hand",
        "right_hand",
        "skew",
    ]
    .iter()
    .map(|o| (*o, s("rs", o), 0))
    .collect();
    outs.push(("rgbd", s("rs", "rgbd"), max));
    let resample = Host::launch(
        launch(
            name,
            "rs",
            &[
                ("chest", s("feed", "chest"), 0),
                ("left_hand", s("feed", "left_hand"), 0),
                ("rgbd", s("feed", "rgbd"), max),
            ],
            &outs,
            serde_json::json!({ "width": W, "height": H, "delay_ms": 20, "max_gap_ms": 50 }),
        ),
        &cfg,
    )
    .unwrap();
    let collect = Host::launch(
        launch(
            name,
            "collect",
            &[
                ("chest", s("rs", "chest"), 0),
                ("left_hand", s("rs", "left_hand"), 0),
                ("rgbd", s("rs", "rgbd"), max),
                ("skew", s("rs", "skew"), 0),
            ],
            &[],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    SEEN.with(|s| *s.borrow_mut() = Seen::default());
    Rig {
        feed,
        resample,
        collect,
    }
}

const MS: u64 = 1_000_000;
const T0: u64 = 10_000 * MS;

/// A pose moving at 0.3 m/s along x and turning at 1 rad/s about z.
fn truth(t: u64) -> ([f64; 3], [f64; 4]) {
    let s = (t - T0) as f64 * 1e-9;
    let a = s * 1.0;
    (
        [0.3 * s, 0.1, 0.5],
        [0.0, 0.0, (a / 2.0).sin(), (a / 2.0).cos()],
    )
}

fn pose_at(t: u64) -> Pose {
    let mut p = Pose::zeroed();
    let (pos, q) = truth(t);
    p.position = pos;
    p.orientation = q;
    p.frame_id = FrameName::new("world");
    p.header.capture_ns = t;
    p
}

/// Runs `ticks` 20 Hz steps; before each, the source times in (previous tick, tick] are fed.
fn run(rig: &mut Rig, ticks: u64, source_times: &[u64]) {
    let mut fed = 0;
    for k in 1..=ticks {
        let tick = T0 + 100 * MS + k * 50 * MS;
        while fed < source_times.len() && source_times[fed] <= tick {
            POSES.with(|q| q.borrow_mut().push_back(pose_at(source_times[fed])));
            fed += 1;
        }
        rig.feed.step_at(tick).unwrap();
        rig.resample.step_at(tick).unwrap();
        rig.collect.step_at(tick).unwrap();
    }
}

fn assert_matches_truth(chest: &[Pose]) {
    for p in chest {
        let (pos, q) = truth(p.header.capture_ns);
        for (a, b) in p.position.iter().zip(pos) {
            assert!(
                (a - b).abs() < 1e-9,
                "position {:?} vs {pos:?} at {}",
                p.position,
                p.header.capture_ns
            );
        }
        let dot: f64 = p.orientation.iter().zip(q).map(|(a, b)| a * b).sum();
        assert!(
            dot.abs() > 1.0 - 1e-12,
            "orientation {:?} vs {q:?}",
            p.orientation
        );
    }
}

#[test]
fn poses_are_interpolated_onto_the_grid_exactly() {
    let mut rig = rig("exact");
    let times: Vec<u64> = (0..200).map(|i| T0 + i * 1_000_000_000 / 60).collect();
    run(&mut rig, 40, &times);
    SEEN.with(|s| {
        let s = s.borrow();
        assert_eq!(s.chest.len(), 40, "one pose per grid time");
        for (k, p) in s.chest.iter().enumerate() {
            let tick = T0 + 100 * MS + (k as u64 + 1) * 50 * MS;
            assert_eq!(
                p.header.capture_ns,
                tick - 20 * MS,
                "stamped with its grid time"
            );
        }
        assert_matches_truth(&s.chest);
        let spread: Vec<i64> = s.skew.iter().map(|k| k.offset_ns[0]).collect();
        assert!(
            spread
                .iter()
                .all(|o| o.unsigned_abs() <= 1_000_000_000 / 120 + 1),
            "{spread:?}"
        );
    });
}

#[test]
fn jitter_and_drops_do_not_move_samples_in_time() {
    let mut rig = rig("jitter");
    // +-4 ms of jitter and every fifth sample lost: "every third message" would be wrong here.
    let mut x = 0x2545F4914F6CDD1Du64;
    let mut times = Vec::new();
    for i in 0..240u64 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        if i % 5 == 3 {
            continue;
        }
        let jitter = (x % 8_000_000) as i64 - 4_000_000;
        times.push((T0 as i64 + (i * 1_000_000_000 / 60) as i64 + jitter) as u64);
    }
    times.sort_unstable();
    run(&mut rig, 60, &times);
    SEEN.with(|s| {
        let s = s.borrow();
        assert_eq!(s.chest.len(), 60);
        assert_matches_truth(&s.chest);
    });
}

#[test]
fn a_stream_that_stops_is_reported_missing_not_repeated() {
    let mut rig = rig("stop");
    let times: Vec<u64> = (0..30).map(|i| T0 + i * 1_000_000_000 / 60).collect();
    run(&mut rig, 30, &times);
    SEEN.with(|s| {
        let s = s.borrow();
        let last = times.last().unwrap();
        assert!(
            s.chest
                .iter()
                .all(|p| p.header.capture_ns <= last + 50 * MS),
            "no pose beyond max_gap of the last sample"
        );
        assert!(s.chest.len() < 30);
        let missing = s.skew.iter().filter(|k| k.offset_ns[0] == i64::MIN).count();
        assert_eq!(
            missing,
            30 - s.chest.len(),
            "every grid time without chest is marked missing"
        );
    });
}

#[test]
fn bad_poses_are_rejected_and_counted() {
    let mut rig = rig("reject");
    let tick = T0 + 150 * MS;
    let mut nan = pose_at(T0 + 120 * MS);
    nan.position[0] = f64::NAN;
    let mut long = pose_at(T0 + 125 * MS);
    long.orientation = [0.0, 0.0, 0.0, 2.0];
    let back = pose_at(T0 + 100 * MS);
    POSES.with(|q| {
        q.borrow_mut().extend([
            pose_at(T0 + 110 * MS),
            nan,
            long,
            pose_at(T0 + 140 * MS),
            back,
        ])
    });
    rig.feed.step_at(tick).unwrap();
    rig.resample.step_at(tick).unwrap();
    rig.collect.step_at(tick).unwrap();
    assert_eq!(rig.resample.rejected("non_finite"), 1);
    assert_eq!(rig.resample.rejected("quaternion_not_unit"), 1);
    assert_eq!(rig.resample.rejected("stamp_backwards"), 1);
    SEEN.with(|s| {
        let s = s.borrow();
        assert_eq!(s.chest.len(), 1);
        assert!(s.chest[0].position.iter().all(|v| v.is_finite()));
        assert_matches_truth(&s.chest);
    });
}

#[test]
fn hands_and_frames_come_from_the_nearest_sample_with_depth_from_the_nearest_depth_frame() {
    let mut rig = rig("nearest");
    let tick = T0 + 200 * MS;
    let grid = tick - 20 * MS;
    for (i, dt) in [-30i64, -14, 3, 15].iter().enumerate() {
        let mut h = HandJoints::zeroed();
        h.header.capture_ns = (grid as i64 + dt * MS as i64) as u64;
        h.positions[0] = [i as f32, 0.0, 0.0];
        for q in &mut h.orientations {
            *q = [0.0, 0.0, 0.0, 1.0];
        }
        HANDS.with(|q| q.borrow_mut().push_back(h));
    }
    // Frames 16.7 ms apart; depth on every other one; the later two are held (latest, previous).
    FRAMES.with(|q| {
        q.borrow_mut().extend([
            (grid - 20 * MS, true, 1),
            (grid - 4 * MS, false, 2),
            (grid + 13 * MS, true, 3),
        ])
    });
    rig.feed.step_at(tick).unwrap();
    rig.resample.step_at(tick).unwrap();
    rig.collect.step_at(tick).unwrap();
    SEEN.with(|s| {
        let s = s.borrow();
        assert_eq!(s.hands.len(), 1);
        assert_eq!(
            s.hands[0].positions[0][0], 2.0,
            "the glove frame 3 ms after the grid time is nearest"
        );
        assert_eq!(s.frames.len(), 1);
        let (h, bytes) = &s.frames[0];
        assert_eq!(
            h.header.capture_ns,
            grid - 4 * MS,
            "colour from the nearest frame"
        );
        assert_eq!(h.has_depth, 1);
        assert_eq!(
            h.depth_capture_ns,
            grid + 13 * MS,
            "depth from the nearest held frame with depth"
        );
        let n = (W * H) as usize;
        assert!(bytes[..n * 3].iter().all(|&b| b == 2));
        assert!(bytes[n * 3..].iter().all(|&b| b == 3));
        let k = s.skew.last().unwrap();
        assert_eq!(k.offset_ns[3], 3 * MS as i64);
        assert_eq!(k.offset_ns[5], -4 * MS as i64);
    });
}
