//! `policy.diffusion` with the shipped small model, hosted between a feeding and a collecting node
//! on the `local` backend:
//!
//! 1. a request is answered with a chunk of `pred_horizon - obs_horizon + 1` rows starting at row
//!    `obs_horizon - 1` of the prediction, stamped with the observation steps it used (states
//!    stored at least 90% of `obs_period_ms` apart, the newest ones at least that much older than
//!    the request) and the oldest origin; its rows equal a query of the model run here on the same
//!    observation (states by `low_dim`, clouds cycled or subsampled to the model's points) and the
//!    same initial noise (the seeded generator reproduced here);
//! 2. one query at a time: a request made while one runs is answered after it; a request too old
//!    when it could go is dropped and counted, and draws no noise;
//! 3. a state without a recent point cloud, or with a NaN, is not stored (counted), and a request
//!    with nothing stored is not answered;
//! 4. config errors name the path or the field;
//! 5. hot swap: the state frozen by a running node and moved as JSON (below 1 MiB) into a fresh
//!    one on the same services: a request in flight at the swap is answered by the new node (the
//!    chunk carries its stamp, from the same observation and noise); the stored steps give the
//!    new node the same next query as the old one; steps stored for another window shape are
//!    dropped (the window refills) while the query count goes on.
//!
//! The inference runs on the node's own thread: the tests step the hosts at increasing times with
//! a short sleep in between until the chunk arrives, a bounded number of steps. No figure here is
//! a wall-clock duration.

mod support;
use support::iox_config;

use std::cell::RefCell;
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use dexflow_operators::robot::low_dim;
use dexflow_operators::robot::policy::{Policy, PolicyState};
use dexflow_policy::model::{Metadata, Model, Observation};
use dexflow_runtime::host::Host;
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::operator::*;
use dexflow_runtime::port::EdgeParams;
use dexflow_schemas::*;
use iceoryx2::prelude::*;
use serde_json::json;

// ---------------------------------------------------------------------------------------------
// The harness: Feed -> policy.diffusion -> Collect.

/// Largest cloud the feed sends.
const MAX_POINTS: usize = 2000;

#[derive(Debug)]
enum Sample {
    Cloud(PointCloudHeader, Vec<ColoredPoint>),
    State(Box<RobotState>),
    Request(Box<RobotState>),
}

thread_local! {
    static QUEUE: RefCell<VecDeque<Sample>> = const { RefCell::new(VecDeque::new()) };
    static SEEN: RefCell<Vec<ActionChunk>> = const { RefCell::new(Vec::new()) };
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
struct Empty {}

/// Publishes whatever the test queued, with the stamps the test chose.
struct Feed {
    points: SliceOutput<PointCloud>,
    state: Output<RobotState>,
    request: Output<RobotState>,
}
impl Operator for Feed {
    const KIND: &'static str = "t.feed";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            points: p.slice_output("points", MAX_POINTS),
            state: p.output("state"),
            request: p.output("request"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        while let Some(s) = QUEUE.with(|q| q.borrow_mut().pop_front()) {
            match s {
                Sample::Cloud(h, pts) => ctx.send_slice(&self.points, pts.len(), |dh, e| {
                    *dh = h;
                    e.copy_from_slice(&pts);
                })?,
                Sample::State(m) => ctx.send(&self.state, &*m)?,
                Sample::Request(m) => ctx.send(&self.request, &*m)?,
            }
        }
        Ok(Step::Continue)
    }
}

/// Keeps every chunk it receives.
struct Collect {
    actions: QueuedInput<ActionChunk>,
}
impl Operator for Collect {
    const KIND: &'static str = "t.collect";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            actions: p.queued_input("actions"),
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        SEEN.with(|s| {
            let mut s = s.borrow_mut();
            ctx.for_each(&self.actions, |c| s.push(*c));
        });
        Ok(Step::Continue)
    }
}

fn edge(service: String, max_slice_len: usize) -> EdgeParams {
    EdgeParams {
        service,
        buffer: 16,
        max_subscribers: 4,
        // The swap tests run two replacements beside the node.
        max_publishers: 3,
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

const MS: u64 = 1_000_000;
const T0: u64 = 20_000 * MS;
/// Steps a test waits for the inference thread at most.
const MAX_WAIT_STEPS: usize = 20_000;
/// Step time added per waiting step: 20 000 steps are 0.4 s of step time, within the default
/// `max_request_age_ms`.
const WAIT_STEP_NS: u64 = 20_000;

/// Step time `k` ms after T0.
fn at(k: u64) -> u64 {
    T0 + k * MS
}

fn model_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("policy/models/small")
}

fn meta() -> Metadata {
    Metadata::load(&model_dir()).unwrap()
}

/// The model, loaded once for the independent queries.
fn model() -> &'static Model {
    static MODEL: OnceLock<Model> = OnceLock::new();
    MODEL.get_or_init(|| Model::load(model_dir()).unwrap())
}

struct Rig {
    feed: Host<local::Service, Feed>,
    node: Host<local::Service, Policy>,
    collect: Host<local::Service, Collect>,
    /// The last step time.
    t: u64,
}

fn rig(name: &str, seed: u64) -> Rig {
    let cfg = iox_config("dfpol", name);
    let s = |n: &str, o: &str| format!("dexflow/{name}/{n}/{o}");
    let feed = Host::launch(
        launch(
            name,
            "feed",
            &[],
            &[
                ("points", s("feed", "points"), MAX_POINTS),
                ("state", s("feed", "state"), 0),
                ("request", s("feed", "request"), 0),
            ],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    let node = Host::launch(
        launch(
            name,
            "policy",
            &[
                ("points", s("feed", "points"), MAX_POINTS),
                ("state", s("feed", "state"), 0),
                ("request", s("feed", "request"), 0),
            ],
            &[("actions", s("policy", "actions"), 0)],
            json!({ "model": model_dir().to_str().unwrap(), "seed": seed }),
        ),
        &cfg,
    )
    .unwrap();
    let collect = Host::launch(
        launch(
            name,
            "collect",
            &[("actions", s("policy", "actions"), 0)],
            &[],
            serde_json::Value::Null,
        ),
        &cfg,
    )
    .unwrap();
    QUEUE.with(|q| q.borrow_mut().clear());
    SEEN.with(|s| s.borrow_mut().clear());
    Rig {
        feed,
        node,
        collect,
        t: 0,
    }
}

impl Rig {
    /// Steps feed, policy, collector at `t`; returns the chunks that arrived.
    fn step(&mut self, t: u64) -> Vec<ActionChunk> {
        assert!(t >= self.t, "step times go forward");
        self.t = t;
        self.feed.step_at(t).unwrap();
        self.node.step_at(t).unwrap();
        self.collect.step_at(t).unwrap();
        SEEN.with(|s| std::mem::take(&mut *s.borrow_mut()))
    }

    /// Steps at increasing times, sleeping a little between steps, until `n` chunks arrived (at
    /// most `MAX_WAIT_STEPS` steps); returns them.
    fn wait_for(&mut self, n: usize, what: &str) -> Vec<ActionChunk> {
        let mut got = Vec::new();
        for _ in 0..MAX_WAIT_STEPS {
            if got.len() >= n {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
            let t = self.t + WAIT_STEP_NS;
            got.extend(self.step(t));
        }
        assert_eq!(got.len(), n, "{what}: chunks after waiting");
        got
    }

    /// Steps `steps` times at increasing times, with a sleep, expecting no chunk.
    fn expect_nothing(&mut self, steps: usize, what: &str) {
        for _ in 0..steps {
            std::thread::sleep(std::time::Duration::from_millis(5));
            let t = self.t + WAIT_STEP_NS;
            let got = self.step(t);
            assert!(
                got.is_empty(),
                "{what}: a chunk arrived: {:?}",
                got[0].observation_ns
            );
        }
    }
}

fn queue(s: Sample) {
    QUEUE.with(|q| q.borrow_mut().push_back(s));
}

// ---------------------------------------------------------------------------------------------
// Inputs, and the query computed here.

/// A robot state stamped `t` (origin 3 ms before), its values a function of `k`, inside the
/// model's observation range (from the metadata).
fn state(t: u64, k: f64) -> RobotState {
    let m = meta();
    let (lo, hi) = (
        &m.normalization.obs_low_dim.min,
        &m.normalization.obs_low_dim.max,
    );
    let at_frac = |i: usize, f: f64| f64::from(lo[i]) + f * f64::from(hi[i] - lo[i]);
    let mut s = RobotState::zeroed();
    s.header.capture_ns = t;
    s.header.origin_ns = t - 3 * MS;
    for side in 0..2 {
        for j in 0..LEAP_JOINTS {
            let i = 16 * side + j;
            s.hands[side][j] = at_frac(i, 0.5 + 0.3 * (k * 0.7 + i as f64).sin());
        }
        for c in 0..3 {
            let i = 32 + 3 * side + c;
            s.arms[side].ee_position[c] = at_frac(i, 0.5 + 0.3 * (k * 0.3 + c as f64).cos());
        }
        // x, y, z, w near (0.65, 0.27, -0.65, 0.27), unit.
        let q = [
            0.65 + 0.01 * (k * 0.5).sin(),
            0.27 + 0.01 * (k * 0.9 + side as f64).cos(),
            -0.65,
            0.27 + 0.005 * side as f64,
        ];
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        s.arms[side].ee_orientation = q.map(|v| v / n);
        s.arms[side].joints = [0.1 * k; ARM_JOINTS];
    }
    s
}

/// A cloud of `n` points, its values a function of `k`.
fn cloud(n: usize, k: f64) -> Vec<ColoredPoint> {
    (0..n)
        .map(|i| {
            let i = i as f32;
            let k = k as f32;
            ColoredPoint {
                xyz: [
                    0.3 * (0.37 * i + k).sin(),
                    0.2 * (0.11 * i + 2.0 * k).cos(),
                    0.5 + 0.1 * (0.05 * i - k).sin(),
                ],
                rgb: [
                    (0.013 * i + 0.1 * k).fract(),
                    (0.007 * i).fract(),
                    0.5 + 0.4 * (0.2 * i).sin(),
                ],
            }
        })
        .collect()
}

fn cloud_sample(t: u64, points: &[ColoredPoint]) -> Sample {
    let mut h = PointCloudHeader {
        count: points.len() as u32,
        frame_id: FrameName::new("world"),
        ..Default::default()
    };
    h.header.capture_ns = t;
    h.header.origin_ns = t - 7 * MS;
    Sample::Cloud(h, points.to_vec())
}

/// The model's points from a cloud: cycled when it is shorter, evenly subsampled (point
/// `i * len / n`) when it is longer.
fn packed(c: &[ColoredPoint], n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * 6);
    for i in 0..n {
        let p = if c.len() >= n {
            c[i * c.len() / n]
        } else {
            c[i % c.len()]
        };
        out.extend_from_slice(&p.xyz);
        out.extend_from_slice(&p.rgb);
    }
    out
}

/// The operator's noise generator: splitmix64 seeded with `seed ^ 0xd1ff * golden`, Box-Muller
/// pairs; each query takes the next `pred_horizon * action_dim` values.
struct Noise(u64);

impl Noise {
    fn new(seed: u64) -> Noise {
        Noise(seed ^ 0xd1ff_u64.wrapping_mul(0x9e37_79b9_7f4a_7c15))
    }

    fn next(&mut self, n: usize) -> Vec<f32> {
        use dexflow_kinematics::rng::unit;
        let mut out = vec![0.0f32; n];
        for pair in out.chunks_mut(2) {
            let u1 = unit(&mut self.0).max(f64::MIN_POSITIVE);
            let u2 = unit(&mut self.0);
            let r = (-2.0 * u1.ln()).sqrt();
            let a = std::f64::consts::TAU * u2;
            pair[0] = (r * a.cos()) as f32;
            if pair.len() > 1 {
                pair[1] = (r * a.sin()) as f32;
            }
        }
        out
    }
}

/// The model's prediction for a window of (state, cloud) steps, oldest first.
fn query(window: &[(&RobotState, &[ColoredPoint])], noise: &[f32]) -> Vec<f32> {
    let m = model();
    let meta = m.metadata();
    assert_eq!(window.len(), meta.obs_horizon);
    let mut obs = Observation {
        points: Vec::new(),
        low_dim: Vec::new(),
    };
    for (s, c) in window {
        obs.points.extend(packed(c, meta.num_points));
        obs.low_dim.extend_from_slice(&low_dim(s));
    }
    m.query(&obs, noise).unwrap()
}

/// The chunk's rows are rows obs_horizon - 1.. of `prediction` (to 1e-6), the rest zero, every
/// value inside the model's action range.
fn assert_chunk_rows(c: &ActionChunk, prediction: &[f32], what: &str) {
    let meta = meta();
    let first = meta.obs_horizon - 1;
    let rows = meta.pred_horizon - first;
    assert_eq!(c.horizon as usize, rows, "{what}");
    for r in 0..MAX_ACTION_HORIZON {
        for i in 0..ACTION_DIM {
            let got = c.actions[r][i];
            let want = if r < rows {
                prediction[(first + r) * ACTION_DIM + i]
            } else {
                0.0
            };
            assert!(
                (got - want).abs() <= 1e-6,
                "{what}: row {r} value {i} is {got}, the query here gives {want}"
            );
        }
    }
    let (lo, hi) = (
        &meta.normalization.action.min,
        &meta.normalization.action.max,
    );
    for (r, row) in c.actions[..rows].iter().enumerate() {
        for (i, v) in row.iter().enumerate() {
            let slack = 1e-4 * (hi[i] - lo[i]);
            assert!(
                *v >= lo[i] - slack && *v <= hi[i] + slack,
                "{what}: row {r} value {i} = {v} outside [{}, {}]",
                lo[i],
                hi[i]
            );
        }
    }
}

/// Feeds states at 100 Hz stamps (10 ms apart, `from`..=`to` ms after T0) and a cloud with every
/// state whose time is a multiple of 50 ms (the clouds' sizes in turn from `sizes`), stepping
/// each; returns the states and clouds fed, by time in ms.
fn feed_states(
    r: &mut Rig,
    from: u64,
    to: u64,
    sizes: &[usize],
) -> BTreeMap<u64, (RobotState, Option<Vec<ColoredPoint>>)> {
    let mut fed = BTreeMap::new();
    let mut n = 0;
    for ms in (from..=to).step_by(10) {
        let s = state(at(ms), ms as f64 / 10.0);
        let c = (ms % 50 == 0).then(|| {
            let c = cloud(sizes[n % sizes.len()], ms as f64);
            n += 1;
            c
        });
        if let Some(c) = &c {
            queue(cloud_sample(at(ms), c));
        }
        queue(Sample::State(Box::new(s)));
        let got = r.step(at(ms));
        assert!(got.is_empty(), "a chunk without a request");
        fed.insert(ms, (s, c));
    }
    fed
}

fn request(t: u64, k: f64) -> Box<RobotState> {
    let mut s = state(t, k);
    s.header.origin_ns = t - MS;
    Box::new(s)
}

// ---------------------------------------------------------------------------------------------

#[test]
fn a_request_is_answered_with_its_stamps_and_the_chunk_of_the_same_query_run_here() {
    let seed = 7;
    let mut r = rig("answer", seed);
    let meta = meta();
    assert_eq!(
        (meta.obs_horizon, meta.pred_horizon, meta.action_horizon),
        (3, 20, 10)
    );
    // States every 10 ms from 0 to 220 ms; a cloud every 50 ms: 64 points, 999, 1500
    // (subsampled), 1000, 337 (cycled).
    let fed = feed_states(&mut r, 0, 220, &[64, 999, 1500, 1000, 337]);
    // The states stored: the first, then each at least 45 ms after the last stored one: every
    // 50 ms. A request at 223 ms: the newest stored states at least 45 ms older are 150 and 100
    // (200 is only 23 ms older).
    let req = request(at(223), 22.3);
    queue(Sample::Request(req.clone()));
    assert!(r.step(at(224)).is_empty());
    let chunks = r.wait_for(1, "the answer");
    let c = &chunks[0];
    eprintln!(
        "policy query took {} ms (information only)",
        r.node.operator().last_query_ns() as f64 / 1e6
    );

    assert_eq!(c.horizon, 18, "pred_horizon - obs_horizon + 1");
    assert_eq!(c.execute, 10, "action_horizon");
    assert_eq!(c.observation_ns, [at(100), at(150), at(223), 0]);
    assert_eq!(c.header.capture_ns, at(223), "the request's stamp");
    let spacing = (0.9 * 50.0 * MS as f64) as u64;
    assert!(c.observation_ns[1] - c.observation_ns[0] >= spacing);
    assert!(c.observation_ns[2] - c.observation_ns[1] >= spacing);
    // The oldest origin used: the 100 ms cloud's (7 ms before it).
    assert_eq!(c.header.origin_ns, at(100) - 7 * MS);

    // The same query here: states 100, 150 and the request; the clouds stored with 100 and 150,
    // and with the request the newest cloud (200 ms).
    let (s100, c100) = &fed[&100];
    let (s150, c150) = &fed[&150];
    let c200 = fed[&200].1.as_ref().unwrap();
    assert_eq!(
        c100.as_ref().unwrap().len(),
        1500,
        "the subsampled cloud is used"
    );
    assert_eq!(c200.len(), 337, "a cycled cloud is used");
    let window = [
        (s100, c100.as_deref().unwrap()),
        (s150, c150.as_deref().unwrap()),
        (&*req, c200.as_slice()),
    ];
    let mut noise = Noise::new(seed);
    let n = meta.pred_horizon * meta.action_dim;
    let prediction = query(&window, &noise.next(n));
    assert_chunk_rows(c, &prediction, "first query");
    // The noise matters here: another seed's prediction differs, so the match above is the
    // seeded noise's.
    let other = query(&window, &Noise::new(seed + 1).next(n));
    let diff = prediction
        .iter()
        .zip(&other)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        diff > 1e-3,
        "seeds 7 and 8 give the same prediction ({diff})"
    );
    assert_eq!(r.node.operator().queries(), 1);
}

#[test]
fn one_query_at_a_time_in_order_and_a_stale_request_is_dropped() {
    let seed = 3;
    let mut r = rig("inflight", seed);
    let meta = meta();
    let n = meta.pred_horizon * meta.action_dim;
    let mut noise = Noise::new(seed);
    // Stored: 0, 50, 100 ms.
    let fed = feed_states(&mut r, 0, 120, &[400]);
    let r1 = request(at(125), 12.5);
    queue(Sample::Request(r1.clone()));
    assert!(r.step(at(125)).is_empty());
    // A second request at once: the first is still running (it takes many ms).
    let r2 = request(at(127), 12.7);
    queue(Sample::Request(r2.clone()));
    assert!(r.step(at(127)).is_empty(), "the first query took no time");
    let chunks = r.wait_for(2, "two requests");
    assert_eq!(chunks[0].observation_ns, [at(0), at(50), at(125), 0]);
    assert_eq!(chunks[1].observation_ns, [at(0), at(50), at(127), 0]);
    assert_eq!(r.node.operator().queries(), 2);
    // Each with its own observation and the next noise of the seed.
    let (s0, c0) = &fed[&0];
    let (s50, c50) = &fed[&50];
    let c100 = fed[&100].1.as_deref().unwrap();
    let steps = |req| {
        [
            (s0, c0.as_deref().unwrap()),
            (s50, c50.as_deref().unwrap()),
            (req, c100),
        ]
    };
    assert_chunk_rows(
        &chunks[0],
        &query(&steps(&*r1), &noise.next(n)),
        "first request",
    );
    assert_chunk_rows(
        &chunks[1],
        &query(&steps(&*r2), &noise.next(n)),
        "second request",
    );

    // A request 1.5 s old when it could go (max_request_age_ms 1000): dropped and counted.
    let t = r.t + MS;
    let r3 = request(t - 1_500 * MS, 3.0);
    queue(Sample::Request(r3));
    assert!(r.step(t).is_empty());
    assert_eq!(r.node.rejected("stale_request"), 1);
    // A fresh one after it is the next answer (had the stale one gone, it would come first, the
    // fresh one waiting), with the next noise: the dropped request drew none.
    let t = t + MS;
    let r4 = request(t, 4.0);
    queue(Sample::Request(r4.clone()));
    assert!(r.step(t).is_empty());
    let chunks = r.wait_for(1, "the fresh request");
    assert_eq!(chunks[0].observation_ns[2], t);
    assert_eq!(r.node.operator().queries(), 3);
    assert_eq!(r.node.rejected("stale_request"), 1);
    // Its older steps: the newest stored at least 45 ms before it.
    let older: Vec<u64> = [0u64, 50, 100]
        .into_iter()
        .filter(|ms| at(*ms) + 45 * MS <= t)
        .collect();
    let o1 = *older.last().unwrap();
    let o0 = older[older.len().saturating_sub(2)];
    assert_eq!(chunks[0].observation_ns, [at(o0), at(o1), t, 0]);
    let window = [
        (&fed[&o0].0, fed[&o0].1.as_deref().unwrap()),
        (&fed[&o1].0, fed[&o1].1.as_deref().unwrap()),
        (&*r4, c100),
    ];
    assert_chunk_rows(&chunks[0], &query(&window, &noise.next(n)), "fresh request");
}

#[test]
fn states_without_a_recent_cloud_are_not_stored_and_nothing_stored_answers_nothing() {
    let seed = 11;
    let mut r = rig("nocloud", seed);
    let meta = meta();
    // No cloud at all: 10 states at 100 Hz, each refused.
    for ms in (0..100).step_by(10) {
        queue(Sample::State(Box::new(state(at(ms), ms as f64))));
        assert!(r.step(at(ms)).is_empty());
    }
    assert_eq!(r.node.rejected("no_recent_point_cloud"), 10);
    // A cloud at 100 ms, and states 210 ms and more after it (max_obs_age_ms 200): refused.
    queue(cloud_sample(at(100), &cloud(500, 1.0)));
    assert!(r.step(at(100)).is_empty());
    for ms in (310..400).step_by(10) {
        queue(Sample::State(Box::new(state(at(ms), ms as f64))));
        assert!(r.step(at(ms)).is_empty());
    }
    assert_eq!(r.node.rejected("no_recent_point_cloud"), 19);
    // A request with nothing stored: no query, no answer.
    queue(Sample::Request(request(at(395), 39.5)));
    assert!(r.step(at(395)).is_empty());
    r.expect_nothing(60, "nothing stored");
    assert_eq!(r.node.operator().queries(), 0);
    // A state with a cloud of its time, and a newer request: the first answer is that request's,
    // and its window is the one stored step (none of the refused states is in it).
    let s400 = state(at(400), 40.0);
    let c400 = cloud(700, 40.0);
    queue(cloud_sample(at(400), &c400));
    queue(Sample::State(Box::new(s400)));
    let r1 = request(at(460), 46.0);
    queue(Sample::Request(r1.clone()));
    assert!(r.step(at(460)).is_empty());
    let chunks = r.wait_for(1, "after a stored step");
    assert_eq!(chunks[0].observation_ns, [at(400), at(400), at(460), 0]);
    assert_eq!(r.node.rejected("no_recent_point_cloud"), 19);
    let n = meta.pred_horizon * meta.action_dim;
    let window = [(&s400, &c400[..]), (&s400, &c400[..]), (&*r1, &c400[..])];
    assert_chunk_rows(
        &chunks[0],
        &query(&window, &Noise::new(seed).next(n)),
        "one stored step",
    );
}

#[test]
fn a_state_with_a_nan_is_rejected_and_not_stored() {
    let mut r = rig("nan", 5);
    for ms in [0u64, 50] {
        queue(cloud_sample(at(ms), &cloud(300, ms as f64)));
        queue(Sample::State(Box::new(state(at(ms), ms as f64))));
        assert!(r.step(at(ms)).is_empty());
    }
    let mut bad = state(at(100), 10.0);
    bad.hands[1][4] = f64::NAN;
    queue(cloud_sample(at(100), &cloud(300, 100.0)));
    queue(Sample::State(Box::new(bad)));
    assert!(r.step(at(100)).is_empty());
    assert_eq!(r.node.rejected("non_finite"), 1);
    assert_eq!(r.node.rejected("no_recent_point_cloud"), 0);
    // A request at 150 ms: its older steps are 0 and 50 (with the NaN state stored they would be
    // 50 and 100, and the query would fail on the NaN).
    queue(Sample::Request(request(at(150), 15.0)));
    assert!(r.step(at(150)).is_empty());
    let chunks = r.wait_for(1, "after the NaN");
    assert_eq!(chunks[0].observation_ns, [at(0), at(50), at(150), 0]);
    assert!(
        chunks[0].actions[..18]
            .iter()
            .flatten()
            .all(|v| v.is_finite())
    );
}

#[test]
fn config_errors_name_the_path_or_the_field() {
    let catalog = dexflow_operators::Builtins;
    use dexflow_runtime::catalog::Catalog;
    let missing = std::env::temp_dir().join(format!("dexflow-no-model-{}", std::process::id()));
    let e = catalog
        .describe(
            "policy.diffusion",
            &json!({ "model": missing.to_str().unwrap() }),
        )
        .unwrap()
        .unwrap_err();
    let text = format!("{e:?}");
    assert!(text.contains(missing.to_str().unwrap()), "{text}");
    assert!(text.contains("model"), "{text}");
    let dir = model_dir();
    for (extra, field) in [
        (json!({ "max_obs_age_ms": 0 }), "max_obs_age_ms"),
        (json!({ "max_request_age_ms": -5 }), "max_request_age_ms"),
        (json!({ "obs_period_ms": 0 }), "obs_period_ms"),
        (json!({ "bogus": true }), "bogus"),
    ] {
        let mut config = json!({ "model": dir.to_str().unwrap() });
        for (k, v) in extra.as_object().unwrap() {
            config[k] = v.clone();
        }
        let e = catalog
            .describe("policy.diffusion", &config)
            .unwrap()
            .unwrap_err();
        let text = format!("{e:?}");
        assert!(text.contains(field), "{config}: {text}");
    }
    // The shipped model describes.
    assert!(
        catalog
            .describe(
                "policy.diffusion",
                &json!({ "model": dir.to_str().unwrap() })
            )
            .unwrap()
            .is_ok()
    );
}

// ---------------------------------------------------------------------------------------------
// 5. Hot swap.

type PolicyHost = Host<local::Service, Policy>;

/// A fresh `policy.diffusion` node beside the rig's, on the same data services (as a hot-swap
/// replacement starts), with `seed`; named `node` (a node's own services, its statistics, take
/// the old node and one replacement at most).
fn replacement(r: &Rig, name: &str, node: &str, seed: u64) -> PolicyHost {
    let mut spec = r.node.launch_spec().clone();
    spec.config["seed"] = seed.into();
    spec.node = node.into();
    Host::launch(spec, &iox_config("dfpol", name)).unwrap()
}

/// The rig's node's handover as JSON text, and the frozen state in it.
fn handover_json(r: &Rig) -> (String, PolicyState) {
    let body = r.node.hand_over(None).unwrap();
    let state: PolicyState = serde_json::from_value(body.state.clone()).unwrap();
    (serde_json::to_string(&body).unwrap(), state)
}

/// Continues `node` from a handover in JSON.
fn take_over(node: &mut PolicyHost, json: &str) {
    node.take_over(serde_json::from_str(json).unwrap(), false)
        .unwrap();
}

impl Rig {
    /// Steps the feed at `t`, then the rig's node and each of `others`, each followed by the
    /// collector: the chunks each published (the rig's node first).
    fn step_all(&mut self, others: &mut [&mut PolicyHost], t: u64) -> Vec<Vec<ActionChunk>> {
        assert!(t >= self.t, "step times go forward");
        self.t = t;
        self.feed.step_at(t).unwrap();
        let mut got = Vec::new();
        for i in 0..=others.len() {
            match i {
                0 => self.node.step_at(t).unwrap(),
                _ => others[i - 1].step_at(t).unwrap(),
            };
            self.collect.step_at(t).unwrap();
            got.push(SEEN.with(|s| std::mem::take(&mut *s.borrow_mut())));
        }
        got
    }

    /// As `wait_for`, until the rig's node and each of `others` published `n` chunks.
    fn wait_for_all(
        &mut self,
        others: &mut [&mut PolicyHost],
        n: usize,
        what: &str,
    ) -> Vec<Vec<ActionChunk>> {
        let mut got = vec![Vec::new(); others.len() + 1];
        for _ in 0..MAX_WAIT_STEPS {
            if got.iter().all(|g| g.len() >= n) {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
            let t = self.t + WAIT_STEP_NS;
            for (g, new) in got.iter_mut().zip(self.step_all(others, t)) {
                g.extend(new);
            }
        }
        for (i, g) in got.iter().enumerate() {
            assert_eq!(g.len(), n, "{what}: chunks of node {i} after waiting");
        }
        got
    }
}

#[test]
fn a_request_in_flight_at_a_swap_is_answered_by_the_new_node() {
    let seed = 13;
    let name = "swapflight";
    let mut r = rig(name, seed);
    let meta = meta();
    // Stored: 0, 50, 100, 150 ms: the ring (obs_horizon + 1 steps) is full.
    let fed = feed_states(&mut r, 0, 170, &[1000, 640]);
    let req = request(at(175), 17.5);
    queue(Sample::Request(req.clone()));
    assert!(r.step(at(175)).is_empty(), "the query took no time");
    // The swap at the boundary after this step: the query runs on the old node's thread (its
    // answer is never published: the old node is dropped).
    let mut new = replacement(&r, name, "policy", seed);
    let (json, state) = handover_json(&r);
    // The state as the handover carries it (a `serde_json::Value` in the body).
    let body: serde_json::Value = serde_json::from_str(&json).unwrap();
    let frozen = body["state"].to_string();
    println!(
        "frozen policy state: {} bytes of JSON ({} in the whole handover)",
        frozen.len(),
        json.len()
    );
    assert!(frozen.len() < 1 << 20, "{} bytes", frozen.len());
    assert!(json.len() < 1 << 20, "{} bytes", json.len());
    assert_eq!(state.ring.len(), meta.obs_horizon + 1);
    assert_eq!(state.appended, 4);
    assert_eq!(
        state.in_flight.as_ref().map(|q| q.capture_ns),
        Some(at(175)),
        "the request in flight"
    );
    assert_eq!((state.queries, &state.waiting), (0, &None));
    take_over(&mut new, &json);
    drop(std::mem::replace(&mut r.node, new));

    // The new node answers it: the old node's observation (steps 50, 100 and the request, with
    // the newest cloud, 150 ms) and the old node's noise (the seed's first).
    let chunks = r.wait_for(1, "the request in flight");
    let c = &chunks[0];
    assert_eq!(c.header.capture_ns, at(175), "the request's stamp");
    assert_eq!(c.observation_ns, [at(50), at(100), at(175), 0]);
    let window = [
        (&fed[&50].0, fed[&50].1.as_deref().unwrap()),
        (&fed[&100].0, fed[&100].1.as_deref().unwrap()),
        (&*req, fed[&150].1.as_deref().unwrap()),
    ];
    let n = meta.pred_horizon * meta.action_dim;
    assert_chunk_rows(
        c,
        &query(&window, &Noise::new(seed).next(n)),
        "after the swap",
    );
    assert_eq!(r.node.operator().queries(), 1);
}

#[test]
fn stored_steps_give_the_same_next_query_and_steps_of_another_shape_are_dropped() {
    let seed = 21;
    let name = "swapring";
    let mut r = rig(name, seed);
    let meta = meta();
    let n = meta.pred_horizon * meta.action_dim;
    let mut noise = Noise::new(seed);
    // One query answered by the old node (the seed's first noise; waiting advances the step time
    // by 0.4 s at most), then stored: 1000, 1050, 1100, 1150 ms (the ring's obs_horizon + 1).
    let mut fed = feed_states(&mut r, 0, 20, &[1000]);
    queue(Sample::Request(request(at(25), 2.5)));
    assert!(r.step(at(25)).is_empty());
    r.wait_for(1, "the old node's query");
    noise.next(n);
    fed.extend(feed_states(&mut r, 1000, 1170, &[800]));

    // Two fresh nodes take over the old one's state: `same` as it is; `other` as if it had been
    // stored for a model of 500 points.
    let mut same = replacement(&r, name, "policy", seed);
    let mut other = replacement(&r, name, "policy_other", seed);
    let (json, frozen) = handover_json(&r);
    assert_eq!((frozen.queries, frozen.appended), (1, 5));
    assert_eq!(
        (&frozen.in_flight, &frozen.waiting),
        (&None, &None),
        "nothing pending"
    );
    take_over(&mut same, &json);
    let mut body: serde_json::Value = serde_json::from_str(&json).unwrap();
    body["state"]["num_points"] = 500.into();
    for step in body["state"]["ring"].as_array_mut().unwrap() {
        // Hex, 8 digits a value.
        let points = step["points"].as_str().unwrap()[..500 * meta.point_dim * 8].to_owned();
        step["points"] = points.into();
    }
    take_over(&mut other, &body.to_string());

    // The old node and the two new ones see the same inputs: a state with a cloud at 1200 ms, a
    // request at 1223 ms.
    let s1200 = state(at(1200), 120.0);
    let c1200 = cloud(900, 1200.0);
    queue(cloud_sample(at(1200), &c1200));
    queue(Sample::State(Box::new(s1200)));
    let req = request(at(1223), 122.3);
    queue(Sample::Request(req.clone()));
    for got in r.step_all(&mut [&mut same, &mut other], at(1223)) {
        assert!(got.is_empty(), "the query took no time");
    }
    let chunks = r.wait_for_all(&mut [&mut same, &mut other], 1, "after the swap");
    let (old_c, same_c, other_c) = (&chunks[0][0], &chunks[1][0], &chunks[2][0]);

    // The old node's answer: steps 1100 and 1150 (stored before the swap), the seed's second
    // noise.
    assert_eq!(old_c.observation_ns, [at(1100), at(1150), at(1223), 0]);
    let window = [
        (&fed[&1100].0, fed[&1100].1.as_deref().unwrap()),
        (&fed[&1150].0, fed[&1150].1.as_deref().unwrap()),
        (&*req, c1200.as_slice()),
    ];
    let second = noise.next(n);
    assert_chunk_rows(old_c, &query(&window, &second), "the old node");
    // The new node with the steps: the same query, the same chunk.
    assert_eq!(same_c.observation_ns, old_c.observation_ns);
    assert_eq!(same_c.header.capture_ns, old_c.header.capture_ns);
    assert_eq!(same_c.header.origin_ns, old_c.header.origin_ns);
    assert_eq!(
        (same_c.horizon, same_c.execute, same_c.actions),
        (old_c.horizon, old_c.execute, old_c.actions),
        "the same chunk"
    );
    // The new node without them: only the step stored after the swap (1200 ms, not 45 ms older
    // than the request), so the request's state fills the window; the count went on (the second
    // noise).
    assert_eq!(other_c.observation_ns, [at(1223), at(1223), at(1223), 0]);
    let alone = [(&*req, c1200.as_slice()); 3];
    assert_chunk_rows(other_c, &query(&alone, &second), "the dropped steps");
    assert_eq!(
        (same.operator().queries(), other.operator().queries()),
        (1, 1),
        "one query each"
    );
}
