//! `policy.diffusion`: DexCap's point-cloud diffusion policy (DexIL) from a model directory
//! (`operators/policy/MODEL_FORMAT.md`), run by `tract-onnx` on an inference thread of its own.
//!
//! # Observations
//! A fresh `state` (the robot's proprioception) at least `obs_period_ms` (50 ms: the 20 Hz of
//! DexCap's data) after the last step's appends one observation step: its
//! low-dimensional vector ([`low_dim`](super::low_dim)) and the latest point cloud (`points`), at
//! most `max_obs_age_ms` old. The last `obs_horizon` steps (3 for DexCap) are the policy's input;
//! at the start of a run the oldest step is repeated until there are enough, as diffusion_policy
//! does. A cloud with fewer points than the model's is repeated cyclically; one with more is
//! subsampled evenly.
//!
//! # Queries
//! A `request` (a `RobotState`: the proprioception the controller judged its goal on) asks for a
//! new chunk. Its state is the newest observation step (with the newest cloud), and the steps
//! before it are the stored steps older than it, so the query answers exactly the state the
//! controller saw. The step hands the packed observation to the
//! inference thread and returns: a control loop never waits for a query, and this node's own step
//! stays short. While a query runs, newer requests wait (only the newest is kept) and go as soon
//! as it is done. The initial noise x_T comes from a generator seeded with `seed` and the query's
//! number, so a run is reproducible.
//!
//! # Results
//! `actions` carries the chunk from the first step that is still ahead: the network predicts
//! `pred_horizon` steps starting at the oldest observation, so the chunk starts at row
//! `obs_horizon - 1` of the prediction (`horizon` = `pred_horizon - obs_horizon + 1` rows, of
//! which `execute` = `action_horizon` are meant to run). `observation_ns` holds the stamps of the
//! observation steps used (oldest first; the newest is the request's), `capture_ns` the newest and
//! `origin_ns` the oldest origin of every sample the query used, so `publish - origin` is the
//! capture-to-action latency.
//!
//! A model that fails to load fails the node's start with the loader's message (a missing file,
//! a checksum or shape mismatch), and so does one that fails a warm-up query (run once by `start`
//! on the inference thread, on a mid-range observation and zero noise, published nowhere and
//! drawing no noise: tract's first run is slower, and a hot-swap replacement does it before it
//! takes over). A query that fails (a non-finite observation, say) is counted and reported, and
//! no chunk is sent: the controller keeps its chunk or holds.
//!
//! # Hot swap
//! [`PolicyState`] carries the stored observation steps, the number of queries made and the
//! pending requests: the one waiting to go, and the one on the inference thread, whose answer the
//! old process never publishes: the replacement submits it again in its first step that can (with
//! the same query number, so the same initial noise) and the controller gets its chunk from the
//! new model. The stored steps are kept only if the new model's window has the same shape
//! (`obs_horizon`, `num_points`, `point_dim`); otherwise they are dropped and the window refills in
//! `obs_horizon` steps.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

use dexflow_policy::model::{Metadata, Model, Observation};
use dexflow_runtime::operator::*;
use dexflow_schemas::{
    ACTION_DIM, ActionChunk, MAX_ACTION_HORIZON, Message, PointCloud, RobotState,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{LOW_DIM, low_dim};
use crate::validate::{self, Reasons};

/// Most observation steps a chunk can name ([`ActionChunk::observation_ns`]).
pub const MAX_OBS_HORIZON: usize = 4;

/// Config of [`Policy`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// The model directory. A relative path is resolved against the directory `dexflow run` was
    /// started in.
    pub model: String,
    /// Seed of the initial noise of the queries.
    #[serde(default)]
    pub seed: u64,
    /// A point cloud older than this (relative to the state it is paired with) is not used, ms.
    #[serde(default = "default_max_obs_age_ms")]
    pub max_obs_age_ms: f64,
    /// A request older than this when it could be sent is dropped (the controller has asked again
    /// by then), ms.
    #[serde(default = "default_max_request_age_ms")]
    pub max_request_age_ms: f64,
    /// Spacing of the observation steps, ms: the dataset's rate (DexCap: 20 Hz). A state that
    /// comes sooner after the last step (a robot publishing at 100 Hz) is not a new step.
    #[serde(default = "default_obs_period_ms")]
    pub obs_period_ms: f64,
}

fn default_obs_period_ms() -> f64 {
    50.0
}

fn default_max_obs_age_ms() -> f64 {
    200.0
}
fn default_max_request_age_ms() -> f64 {
    1000.0
}

/// What the step and the inference thread share.
struct Slot {
    /// A job is waiting for the thread.
    pending: bool,
    /// A result is waiting for the step.
    done: bool,
    /// The thread should end.
    quit: bool,
    /// The job's inputs.
    obs: Observation,
    /// The job's initial noise.
    noise: Vec<f32>,
    /// The result: the predicted chunk, or empty after a failure.
    result: Vec<f32>,
    /// The failure, if the last query failed.
    error: Option<String>,
    /// Stamps of the job, handed back with the result.
    stamps: [u64; MAX_OBS_HORIZON],
    /// Oldest origin of the job's samples.
    origin_ns: u64,
}

struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
    queries: AtomicU64,
    failures: AtomicU64,
    last_query_ns: AtomicU64,
}

/// One observation step in the ring.
struct ObsStep {
    low: [f32; LOW_DIM],
    points: Vec<f32>,
    stamp_ns: u64,
    origin_ns: u64,
}

/// A request as the query uses it: its stamp, its origin and its state's low-dimensional vector.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Request {
    capture_ns: u64,
    /// The request's oldest origin ([`dexflow_schemas::Header::origin`]).
    origin_ns: u64,
    low: [f32; LOW_DIM],
}

impl Request {
    fn of(r: &RobotState) -> Request {
        Request {
            capture_ns: r.header.capture_ns,
            origin_ns: r.header.origin(),
            low: low_dim(r),
        }
    }

    fn freeze(&self) -> Option<RequestState> {
        self.low
            .iter()
            .all(|v| v.is_finite())
            .then(|| RequestState {
                capture_ns: self.capture_ns,
                origin_ns: self.origin_ns,
                low_dim: self.low.to_vec(),
            })
    }

    fn thaw(r: &RequestState) -> Option<Request> {
        let low: [f32; LOW_DIM] = r.low_dim.as_slice().try_into().ok()?;
        (r.capture_ns != 0 && low.iter().all(|v| v.is_finite())).then_some(Request {
            capture_ns: r.capture_ns,
            origin_ns: r.origin_ns,
            low,
        })
    }
}

/// The request whose query runs on the inference thread.
#[derive(Debug, Clone, Copy)]
struct InFlight {
    request: Request,
    /// Its query number (which chose its initial noise).
    query: u64,
}

/// What [`Policy`] hands its replacement on hot swap ([`Operator::freeze`]): the stored
/// observation steps, the query count and the pending requests. All floats are finite. The
/// points go as hex strings of their bits: exact, 8 characters a value whatever the value, and
/// quick to write (as JSON numbers they would pass the handover's `serde_json::Value` as `f64`s of
/// up to 17 digits each). About 0.2 MB of JSON for the shipped small model (4 steps of 1000
/// points x 6 values).
///
/// The default is a cold start: no steps, no requests, query 0.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyState {
    /// The model's `obs_horizon` the steps were stored for.
    pub obs_horizon: usize,
    /// The model's `num_points`.
    pub num_points: usize,
    /// The model's `point_dim`.
    pub point_dim: usize,
    /// Observation steps appended since the start (the stored ones are the last of them).
    pub appended: u64,
    /// The stored steps, oldest first: at most `obs_horizon + 1`.
    pub ring: Vec<ObsStepState>,
    /// Queries submitted, the one in flight excepted: the number of the next query, which picks
    /// its initial noise from the seed's stream.
    pub queries: u64,
    /// The request whose query was running (or finished but not yet published): the replacement
    /// submits it again first.
    pub in_flight: Option<RequestState>,
    /// The newest request waiting for the inference thread.
    pub waiting: Option<RequestState>,
}

/// One stored observation step of [`PolicyState`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsStepState {
    /// The state's capture stamp, ns.
    pub stamp_ns: u64,
    /// The oldest origin of the state and its cloud, ns.
    pub origin_ns: u64,
    /// The state's low-dimensional vector ([`low_dim`](super::low_dim)), `LOW_DIM` values.
    pub low_dim: Vec<f32>,
    /// The cloud packed to the model's points, `num_points * point_dim` values, as
    /// [`f32_hex`] writes them.
    pub points: String,
}

/// `values` as hex: per value its little-endian IEEE 754 bytes, two lower-case digits each (8 a
/// value).
///
/// ```
/// use dexflow_operators::robot::policy::{f32_hex, f32_unhex};
/// let hex = f32_hex(&[1.0, -0.5]);
/// assert_eq!(hex, "0000803f000000bf");
/// let mut back = [0.0; 2];
/// assert!(f32_unhex(&hex, &mut back));
/// assert_eq!(back, [1.0, -0.5]);
/// ```
pub fn f32_hex(values: &[f32]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(values.len() * 8);
    for v in values {
        for b in v.to_le_bytes() {
            s.push(char::from(DIGITS[usize::from(b >> 4)]));
            s.push(char::from(DIGITS[usize::from(b & 15)]));
        }
    }
    s
}

/// Reads [`f32_hex`]'s form into `out`: false (with `out` partly written) unless `hex` holds
/// exactly `out.len()` values.
pub fn f32_unhex(hex: &str, out: &mut [f32]) -> bool {
    fn digit(c: u8) -> Option<u8> {
        match c {
            b'0'..=b'9' => Some(c - b'0'),
            b'a'..=b'f' => Some(c - b'a' + 10),
            b'A'..=b'F' => Some(c - b'A' + 10),
            _ => None,
        }
    }
    let hex = hex.as_bytes();
    if hex.len() != out.len() * 8 {
        return false;
    }
    for (o, value) in out.iter_mut().zip(hex.chunks_exact(8)) {
        let mut bytes = [0u8; 4];
        for (b, pair) in bytes.iter_mut().zip(value.chunks_exact(2)) {
            let (Some(hi), Some(lo)) = (digit(pair[0]), digit(pair[1])) else {
                return false;
            };
            *b = (hi << 4) | lo;
        }
        *o = f32::from_le_bytes(bytes);
    }
    true
}

/// A pending request of [`PolicyState`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RequestState {
    /// The request's capture stamp (the chunk carries it back), ns.
    pub capture_ns: u64,
    /// Its oldest origin, ns.
    pub origin_ns: u64,
    /// Its state's low-dimensional vector, `LOW_DIM` values.
    pub low_dim: Vec<f32>,
}

/// The diffusion policy operator.
pub struct Policy {
    config: PolicyConfig,
    meta: Metadata,
    dir: PathBuf,
    points_in: SliceInput<PointCloud>,
    state_in: Input<RobotState>,
    request_in: QueuedInput<RobotState>,
    actions: Output<ActionChunk>,
    reasons: Reasons,
    no_cloud: RejectReason,
    stale_request: RejectReason,
    state_check: validate::Stream,
    ring: Vec<ObsStep>,
    /// Steps appended so far (the ring's write position is `appended % len`).
    appended: usize,
    /// The newest request waiting for the inference thread.
    wanted: Option<Request>,
    /// A request the replaced process had in flight: it goes before `wanted`.
    retry: Option<Request>,
    /// The request of the query the thread runs; `None` while `busy` after a thaw: that result is
    /// dropped.
    in_flight: Option<InFlight>,
    /// The thread has a job whose result has not been collected.
    busy: bool,
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
    /// Start of the seed's noise stream.
    noise_base: u64,
    /// Queries submitted so far: the next one's number.
    next_query: u64,
    chunk: Box<ActionChunk>,
    reported_failures: u64,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("model", &self.dir)
            .finish_non_exhaustive()
    }
}

/// The increment of the kinematics crate's splitmix64 ([`dexflow_kinematics::rng::next_u64`]):
/// its state after `n` draws is the seed plus `n` times this.
const SPLITMIX_INCREMENT: u64 = 0x9e37_79b9_7f4a_7c15;

/// The generator's state at the start of query `query`'s noise of `len` values: each query takes
/// one 64-bit draw per value, rounded up to whole Box-Muller pairs, so this is the stream of one
/// generator seeded with `base`, continued from query to query.
fn noise_state(base: u64, query: u64, len: usize) -> u64 {
    let draws = len.div_ceil(2) as u64 * 2;
    base.wrapping_add(query.wrapping_mul(draws).wrapping_mul(SPLITMIX_INCREMENT))
}

/// Fills `out` with standard normal values (Box-Muller on the kinematics crate's generator).
fn gaussian(state: &mut u64, out: &mut [f32]) {
    use dexflow_kinematics::rng::unit;
    for pair in out.chunks_mut(2) {
        let u1 = unit(state).max(f64::MIN_POSITIVE);
        let u2 = unit(state);
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        pair[0] = (r * a.cos()) as f32;
        if pair.len() > 1 {
            pair[1] = (r * a.sin()) as f32;
        }
    }
}

impl Policy {
    /// The model's metadata (from the config's directory).
    pub fn metadata(&self) -> &Metadata {
        &self.meta
    }

    /// Copies the cloud into a ring step's point buffer: cycled when short, evenly subsampled when
    /// long.
    fn pack_points(dst: &mut [f32], cloud: &[dexflow_schemas::ColoredPoint], point_dim: usize) {
        let n = dst.len() / point_dim;
        for i in 0..n {
            let p = &cloud[if cloud.len() >= n {
                i * cloud.len() / n
            } else {
                i % cloud.len()
            }];
            let v = &mut dst[i * point_dim..(i + 1) * point_dim];
            v[..3].copy_from_slice(&p.xyz);
            v[3..6].copy_from_slice(&p.rgb);
        }
    }

    /// Hands the next request (one the replaced process had in flight, else the newest) to the
    /// thread if it is free and there are observations.
    fn submit(&mut self, ctx: &Ctx<'_>) {
        if self.busy || self.appended == 0 {
            return;
        }
        // A request that can no longer go is dropped, and the next one considered.
        let req = loop {
            let (req, retry) = match (self.retry, self.wanted) {
                (Some(r), _) => (r, true),
                (None, Some(r)) => (r, false),
                (None, None) => return,
            };
            let max_age = (self.config.max_request_age_ms * 1e6) as u64;
            // The stored observations must be recent for the request (clouds may have stopped).
            let newest_ns = self.ring[(self.appended - 1) % self.ring.len()].stamp_ns;
            let max_obs_age = (self.config.max_obs_age_ms * 1e6) as u64;
            let refused = if ctx.now_ns().saturating_sub(req.capture_ns) > max_age {
                Some(self.stale_request)
            } else if req.capture_ns.saturating_sub(newest_ns) > max_obs_age {
                Some(self.no_cloud)
            } else {
                None
            };
            match refused {
                Some(reason) => {
                    ctx.reject(reason);
                    if retry {
                        self.retry = None;
                    } else {
                        self.wanted = None;
                    }
                }
                None => break req,
            }
        };
        let Ok(mut slot) = self.shared.slot.try_lock() else {
            return;
        };
        if slot.pending || slot.done {
            return;
        }
        let horizon = self.meta.obs_horizon;
        let len = self.ring.len();
        let pts = self.meta.num_points * self.meta.point_dim;
        let stored = self.appended.min(len);
        let min_gap = (self.config.obs_period_ms * 0.9e6) as u64;
        // The ring's steps from newest to oldest.
        let ring_step = |back: usize| &self.ring[(self.appended - 1 - back) % len];
        // The newest step is the request's own state, with the newest cloud; the older steps are
        // the ring's steps older than the request, newest first; at the start of a run the
        // oldest available repeats.
        let older: [Option<usize>; MAX_OBS_HORIZON] = {
            let mut o = [None; MAX_OBS_HORIZON];
            let mut n = 0;
            for back in 0..stored {
                if n + 1 >= horizon {
                    break;
                }
                // At least 90% of a period older than the request, so steps stay spaced.
                if ring_step(back).stamp_ns + min_gap <= req.capture_ns {
                    o[n] = Some(back);
                    n += 1;
                }
            }
            o
        };
        let mut origin = req.origin_ns;
        let newest = ring_step(0);
        slot.obs.points[(horizon - 1) * pts..horizon * pts].copy_from_slice(&newest.points);
        slot.obs.low_dim[(horizon - 1) * LOW_DIM..horizon * LOW_DIM].copy_from_slice(&req.low);
        slot.stamps[horizon - 1] = req.capture_ns;
        origin = origin.min(newest.origin_ns);
        for k in 0..horizon - 1 {
            // Window position k (oldest first) is the (horizon - 2 - k)-th older step.
            let want = horizon - 2 - k;
            let pick = (0..=want).rev().find_map(|i| older[i]);
            let (points, low, stamp, o) = match pick {
                Some(back) => {
                    let st = ring_step(back);
                    (&st.points, st.low, st.stamp_ns, st.origin_ns)
                }
                // No older step yet: the request's state again.
                None => (&newest.points, req.low, req.capture_ns, origin),
            };
            slot.obs.points[k * pts..(k + 1) * pts].copy_from_slice(points);
            slot.obs.low_dim[k * LOW_DIM..(k + 1) * LOW_DIM].copy_from_slice(&low);
            slot.stamps[k] = stamp;
            origin = origin.min(o);
        }
        let mut noise = noise_state(self.noise_base, self.next_query, slot.noise.len());
        gaussian(&mut noise, &mut slot.noise);
        slot.origin_ns = origin;
        slot.pending = true;
        drop(slot);
        self.shared.wake.notify_one();
        self.in_flight = Some(InFlight {
            request: req,
            query: self.next_query,
        });
        self.next_query += 1;
        self.busy = true;
        if self.retry.take().is_none() {
            self.wanted = None;
        }
    }

    /// Publishes a finished query's chunk, if one is waiting.
    fn collect(&mut self, ctx: &Ctx<'_>) -> Result<(), StepError> {
        if !self.busy {
            return Ok(());
        }
        let Ok(mut slot) = self.shared.slot.try_lock() else {
            return Ok(());
        };
        if !slot.done {
            return Ok(());
        }
        slot.done = false;
        self.busy = false;
        // No request: a thaw replaced the one this answers (it goes again from the thawed state).
        if self.in_flight.take().is_none() || slot.error.is_some() || slot.result.is_empty() {
            return Ok(());
        }
        let m = &self.meta;
        let first = m.obs_horizon - 1;
        let rows = m.pred_horizon - first;
        let chunk = &mut *self.chunk;
        chunk.horizon = rows as u32;
        chunk.execute = m.action_horizon as u32;
        chunk.observation_ns = [0; MAX_OBS_HORIZON];
        chunk.observation_ns[..m.obs_horizon].copy_from_slice(&slot.stamps[..m.obs_horizon]);
        for (r, row) in chunk.actions.iter_mut().enumerate() {
            if r < rows {
                let src = &slot.result[(first + r) * ACTION_DIM..(first + r + 1) * ACTION_DIM];
                row.copy_from_slice(src);
            } else {
                *row = [0.0; ACTION_DIM];
            }
        }
        chunk.header = Default::default();
        chunk.header.capture_ns = slot.stamps[m.obs_horizon - 1];
        chunk.header.origin_ns = slot.origin_ns;
        drop(slot);
        ctx.send(&self.actions, &*self.chunk)
    }
}

/// Takes the calling thread out of the node's real-time settings: normal scheduling, any CPU.
/// The node's `rt:` (SCHED_FIFO, a pinned core, applied before `start`) is for its step; a
/// 0.35 s query at the same priority on the same core would keep the step from running.
fn leave_realtime() {
    // SAFETY: plain syscalls on the calling thread with valid, initialised arguments.
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        let _ = libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param);
        let mut all: libc::cpu_set_t = std::mem::zeroed();
        let cpus = libc::sysconf(libc::_SC_NPROCESSORS_CONF).clamp(1, 1024) as usize;
        for cpu in 0..cpus {
            libc::CPU_SET(cpu, &mut all);
        }
        let _ = libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &all);
    }
}

/// One query on a mid-range observation (the middle of the normalisation range, points at the
/// origin) from zero noise, its answer dropped: tract's first run of a network is slower than the
/// next ones, and this makes it happen in `start`. The model keeps nothing from one query to the
/// next, so the queries after it answer as they would without it.
fn warm_up(model: &Model) -> Result<(), String> {
    let m = model.metadata();
    let range = &m.normalization.obs_low_dim;
    let mid: Vec<f32> = range
        .min
        .iter()
        .zip(&range.max)
        .map(|(lo, hi)| 0.5 * (lo + hi))
        .collect();
    let obs = Observation {
        points: vec![0.0; m.obs_horizon * m.num_points * m.point_dim],
        low_dim: mid.repeat(m.obs_horizon),
    };
    let noise = vec![0.0; model.chunk_len()];
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| model.query(&obs, &noise))) {
        Ok(Ok(_)) => Ok(()),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err("the inference panicked".into()),
    }
}

fn worker(model: Model, shared: Arc<Shared>, ready: std::sync::mpsc::Sender<Result<(), String>>) {
    leave_realtime();
    let warm = warm_up(&model);
    let failed = warm.is_err();
    let _ = ready.send(warm);
    if failed {
        return;
    }
    let mut obs = Observation {
        points: Vec::new(),
        low_dim: Vec::new(),
    };
    let mut noise = Vec::new();
    loop {
        {
            let Ok(mut slot) = shared.slot.lock() else {
                return;
            };
            while !slot.pending && !slot.quit {
                slot = match shared.wake.wait(slot) {
                    Ok(s) => s,
                    Err(_) => return,
                };
            }
            if slot.quit {
                return;
            }
            // Copy the job out, so the step can pack the next one meanwhile.
            obs.points.clone_from(&slot.obs.points);
            obs.low_dim.clone_from(&slot.obs.low_dim);
            noise.clone_from(&slot.noise);
        }
        let started = Instant::now();
        // A panic in the network must not leave the job pending forever (the node would never
        // answer again): it becomes a failed query.
        let result =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| model.query(&obs, &noise)))
                .unwrap_or_else(|_| {
                    Err(dexflow_policy::model::ModelError::Input(
                        "the inference panicked".into(),
                    ))
                });
        let took = started.elapsed().as_nanos() as u64;
        let Ok(mut slot) = shared.slot.lock() else {
            return;
        };
        match result {
            Ok(chunk) => {
                slot.result = chunk;
                slot.error = None;
            }
            Err(e) => {
                slot.result.clear();
                slot.error = Some(e.to_string());
                shared.failures.fetch_add(1, Ordering::Relaxed);
            }
        }
        slot.pending = false;
        slot.done = true;
        shared.queries.fetch_add(1, Ordering::Relaxed);
        shared.last_query_ns.store(took, Ordering::Relaxed);
    }
}

impl Operator for Policy {
    const KIND: &'static str = "policy.diffusion";
    const STATE_VERSION: u32 = 1;
    type Config = PolicyConfig;
    type State = PolicyState;

    fn new(config: PolicyConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        validate::positive_ms(&[
            ("max_obs_age_ms", config.max_obs_age_ms),
            ("max_request_age_ms", config.max_request_age_ms),
            ("obs_period_ms", config.obs_period_ms),
        ])?;
        let dir = PathBuf::from(&config.model);
        let meta = Metadata::load(&dir).map_err(|e| InitError::config("model", e.to_string()))?;
        if meta.action_dim != ACTION_DIM || meta.low_dim != LOW_DIM || meta.point_dim != 6 {
            return Err(InitError::config(
                "model",
                format!(
                    "{}: action_dim {}, low_dim {} and point_dim {} must be {ACTION_DIM}, {LOW_DIM} and 6 (xyz + rgb) for DexCap's robot",
                    dir.display(),
                    meta.action_dim,
                    meta.low_dim,
                    meta.point_dim
                ),
            ));
        }
        if meta.obs_horizon > MAX_OBS_HORIZON
            || meta.pred_horizon - (meta.obs_horizon - 1) > MAX_ACTION_HORIZON
        {
            return Err(InitError::config(
                "model",
                format!(
                    "{}: obs_horizon {} (at most {MAX_OBS_HORIZON}) or pred_horizon {} (at most {} rows from obs_horizon - 1 on) too large for an ActionChunk",
                    dir.display(),
                    meta.obs_horizon,
                    meta.pred_horizon,
                    MAX_ACTION_HORIZON
                ),
            ));
        }
        let pts = meta.num_points * meta.point_dim;
        // One more than the window: the newest stored step may be too close to a request to count.
        let ring = (0..=meta.obs_horizon)
            .map(|_| ObsStep {
                low: [0.0; LOW_DIM],
                points: vec![0.0; pts],
                stamp_ns: 0,
                origin_ns: u64::MAX,
            })
            .collect();
        let chunk_len = meta.pred_horizon * meta.action_dim;
        let slot = Slot {
            pending: false,
            done: false,
            quit: false,
            obs: Observation {
                points: vec![0.0; meta.obs_horizon * pts],
                low_dim: vec![0.0; meta.obs_horizon * LOW_DIM],
            },
            noise: vec![0.0; chunk_len],
            result: Vec::with_capacity(chunk_len),
            error: None,
            stamps: [0; MAX_OBS_HORIZON],
            origin_ns: 0,
        };
        let reasons = Reasons::declare(ports);
        Ok(Policy {
            noise_base: config.seed ^ 0xd1ff_u64.wrapping_mul(SPLITMIX_INCREMENT),
            next_query: 0,
            points_in: ports.slice_input("points"),
            state_in: ports.input("state"),
            request_in: ports.queued_input("request"),
            actions: ports.output("actions"),
            no_cloud: ports.reject_reason("no_recent_point_cloud"),
            stale_request: ports.reject_reason("stale_request"),
            reasons,
            state_check: validate::Stream::default(),
            ring,
            appended: 0,
            wanted: None,
            retry: None,
            in_flight: None,
            busy: false,
            shared: Arc::new(Shared {
                slot: Mutex::new(slot),
                wake: Condvar::new(),
                queries: AtomicU64::new(0),
                failures: AtomicU64::new(0),
                last_query_ns: AtomicU64::new(0),
            }),
            worker: None,
            chunk: Box::new(ActionChunk::zeroed()),
            reported_failures: 0,
            dir,
            meta,
            config,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        let model = Model::load(&self.dir).map_err(|e| InitError::Other(e.to_string()))?;
        let shared = Arc::clone(&self.shared);
        let (ready, warmed) = std::sync::mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("policy-inference".into())
            .spawn(move || worker(model, shared, ready))
            .map_err(|e| InitError::Other(format!("cannot start the inference thread: {e}")))?;
        self.worker = Some(handle);
        match warmed.recv() {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(InitError::Other(format!(
                "{}: the warm-up query failed: {e}",
                self.dir.display()
            ))),
            Err(_) => Err(InitError::Other(format!(
                "{}: the inference thread ended during its warm-up query",
                self.dir.display()
            ))),
        }
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        self.collect(ctx)?;
        // A state within 90% of a period of the last step's is not a new step (jitter allowed).
        let min_gap = (self.config.obs_period_ms * 0.9e6) as u64;
        let last_ns = if self.appended > 0 {
            self.ring[(self.appended - 1) % self.ring.len()].stamp_ns
        } else {
            0
        };
        if let Some(s) = ctx.fresh(&self.state_in)
            && let Some(s) = self.state_check.robot_state(ctx, &self.reasons, s)
            && (self.appended == 0 || s.header.capture_ns.saturating_sub(last_ns) >= min_gap)
        {
            let max_age = (self.config.max_obs_age_ms * 1e6) as u64;
            let cloud = ctx.slice(&self.points_in).filter(|(h, e)| {
                !e.is_empty()
                    && s.header.capture_ns.abs_diff(h.header.capture_ns) <= max_age
                    && e.iter()
                        .all(|p| p.xyz.iter().chain(&p.rgb).all(|v| v.is_finite()))
            });
            match cloud {
                Some((h, points)) => {
                    let idx = self.appended % self.ring.len();
                    let step = &mut self.ring[idx];
                    Self::pack_points(&mut step.points, points, self.meta.point_dim);
                    step.low = low_dim(&s);
                    step.stamp_ns = s.header.capture_ns;
                    step.origin_ns = s.header.origin().min(h.header.origin());
                    self.appended += 1;
                }
                None => ctx.reject(self.no_cloud),
            }
        }
        ctx.for_each(&self.request_in, |r| {
            if validate::robot_state(r).is_ok() {
                self.wanted = Some(Request::of(r));
            }
        });
        self.submit(ctx);
        Ok(Step::Continue)
    }

    fn housekeeping(&mut self) {
        let failures = self.shared.failures.load(Ordering::Relaxed);
        if failures != self.reported_failures {
            let error = self
                .shared
                .slot
                .lock()
                .ok()
                .and_then(|s| s.error.clone())
                .unwrap_or_default();
            eprintln!(
                "{}: {} failed quer{} so far; last: {error}",
                Self::KIND,
                failures,
                if failures == 1 { "y" } else { "ies" }
            );
            self.reported_failures = failures;
        }
    }

    fn freeze(&self) -> PolicyState {
        let len = self.ring.len();
        let stored = self.appended.min(len);
        let step = |back: usize| &self.ring[(self.appended - 1 - back) % len];
        // A non-finite value (a state beyond f32's range, say) would become a JSON null that does
        // not thaw: then the steps stay behind.
        let finite = (0..stored).all(|back| {
            let st = step(back);
            st.low.iter().chain(&st.points).all(|v| v.is_finite())
        });
        let (appended, ring) = if finite {
            let ring = (0..stored)
                .rev()
                .map(|back| {
                    let st = step(back);
                    ObsStepState {
                        stamp_ns: st.stamp_ns,
                        origin_ns: st.origin_ns,
                        low_dim: st.low.to_vec(),
                        points: f32_hex(&st.points),
                    }
                })
                .collect();
            (self.appended as u64, ring)
        } else {
            (0, Vec::new())
        };
        // The query in flight goes again with its own number (and noise); a request thawed but
        // not yet submitted again is in flight for the replacement as well (the two never
        // coexist: `submit` takes `retry` only when nothing is in flight).
        let (in_flight, queries) = match self.in_flight {
            Some(f) => (Some(f.request), f.query),
            None => (self.retry, self.next_query),
        };
        PolicyState {
            obs_horizon: self.meta.obs_horizon,
            num_points: self.meta.num_points,
            point_dim: self.meta.point_dim,
            appended,
            ring,
            queries,
            in_flight: in_flight.and_then(|r| r.freeze()),
            waiting: self.wanted.and_then(|r| r.freeze()),
        }
    }

    fn thaw(&mut self, state: PolicyState) {
        // The thawed requests replace this instance's own; the result of a query of its own that
        // may still be running is dropped when it comes (`collect`).
        self.in_flight = None;
        self.retry = state.in_flight.as_ref().and_then(Request::thaw);
        self.wanted = state.waiting.as_ref().and_then(Request::thaw);
        self.next_query = state.queries;
        // Nothing stored until the steps are all in (a step that does not fit leaves none).
        self.appended = 0;
        if !self.ring_fits(&state) {
            return;
        }
        let len = self.ring.len();
        let appended = state.appended as usize;
        let first = appended - state.ring.len();
        for (j, st) in state.ring.iter().enumerate() {
            let dst = &mut self.ring[(first + j) % len];
            if !f32_unhex(&st.points, &mut dst.points) || !dst.points.iter().all(|v| v.is_finite())
            {
                return;
            }
            dst.low.copy_from_slice(&st.low_dim);
            dst.stamp_ns = st.stamp_ns;
            dst.origin_ns = st.origin_ns;
        }
        self.appended = appended;
        if let Some(newest) = state.ring.last() {
            // States older than the newest stored one stay refused, as in the old process.
            let _ = self.state_check.in_order(newest.stamp_ns);
        }
    }
}

impl Policy {
    /// Whether the stored steps of `s` fit this model's window: the same `obs_horizon`,
    /// `num_points` and `point_dim`, and steps that are whole and in order, their low-dimensional
    /// values finite (the points are checked as they are read).
    fn ring_fits(&self, s: &PolicyState) -> bool {
        let m = &self.meta;
        let pts = m.num_points * m.point_dim;
        (s.obs_horizon, s.num_points, s.point_dim) == (m.obs_horizon, m.num_points, m.point_dim)
            && usize::try_from(s.appended).is_ok_and(|a| a.min(self.ring.len()) == s.ring.len())
            && s.ring.iter().all(|st| {
                st.low_dim.len() == LOW_DIM
                    && st.points.len() == pts * 8
                    && st.low_dim.iter().all(|v| v.is_finite())
            })
            && s.ring.windows(2).all(|w| w[0].stamp_ns <= w[1].stamp_ns)
    }
}

impl Drop for Policy {
    fn drop(&mut self) {
        if let Ok(mut slot) = self.shared.slot.lock() {
            slot.quit = true;
        }
        self.shared.wake.notify_all();
        if let Some(h) = self.worker.take() {
            let _ = h.join();
        }
    }
}

/// Queries answered so far and the duration of the last one (for tests and benchmarks).
impl Policy {
    /// Queries the inference thread has finished.
    pub fn queries(&self) -> u64 {
        self.shared.queries.load(Ordering::Relaxed)
    }
    /// Duration of the last query, ns.
    pub fn last_query_ns(&self) -> u64 {
        self.shared.last_query_ns.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The operator on the shipped small model, not started (freeze and thaw need no network).
    fn policy(seed: u64) -> Policy {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/policy/models/small");
        let config: PolicyConfig =
            serde_json::from_value(serde_json::json!({ "model": dir, "seed": seed })).unwrap();
        Policy::new(config, &mut PortDecl::new()).unwrap()
    }

    /// A value whose shortest decimal form is long (`-7.2e-8`-like, nine digits): the JSON's worst
    /// case for a finite float of this size.
    fn long_float(i: usize) -> f32 {
        f32::from_bits(0xb3a5_0000 + (i as u32).wrapping_mul(2_654_435_761) % 0xffff)
    }

    fn request(capture_ns: u64) -> RequestState {
        RequestState {
            capture_ns,
            origin_ns: capture_ns - 1_000_000,
            low_dim: (0..LOW_DIM)
                .map(|i| long_float(i + capture_ns as usize))
                .collect(),
        }
    }

    /// A state of the shipped model's window: the last `stored` of `appended` steps, 50 ms apart.
    fn state_of(p: &Policy, appended: u64, stored: usize) -> PolicyState {
        let m = p.metadata();
        let pts = m.num_points * m.point_dim;
        let ring = (0..stored)
            .map(|j| ObsStepState {
                stamp_ns: 1_000_000_000 + 50_000_000 * j as u64,
                origin_ns: 990_000_000 + 50_000_000 * j as u64,
                low_dim: (0..LOW_DIM).map(|i| long_float(i + 7 * j)).collect(),
                points: f32_hex(&(0..pts).map(|i| long_float(i + 11 * j)).collect::<Vec<_>>()),
            })
            .collect();
        PolicyState {
            obs_horizon: m.obs_horizon,
            num_points: m.num_points,
            point_dim: m.point_dim,
            appended,
            ring,
            queries: 17,
            in_flight: Some(request(1_200_000_000)),
            waiting: Some(request(1_210_000_000)),
        }
    }

    #[test]
    fn the_noise_of_query_k_continues_the_seeds_stream() {
        let base = 4 ^ 0xd1ff_u64.wrapping_mul(SPLITMIX_INCREMENT);
        // The shipped model's chunk (20 x 46) and an odd length (the last pair is cut short).
        for len in [920usize, 7] {
            let mut stream = base;
            for k in 0..4u64 {
                let mut drawn = vec![0.0; len];
                gaussian(&mut stream, &mut drawn);
                let mut placed = vec![0.0; len];
                gaussian(&mut noise_state(base, k, len), &mut placed);
                assert_eq!(placed, drawn, "query {k} of {len} values");
            }
        }
    }

    #[test]
    fn a_full_state_thaws_and_freezes_back_the_same_and_its_json_is_below_1_mib() {
        let mut p = policy(4);
        let len = p.metadata().obs_horizon + 1;
        // 9 steps appended, the last `len` stored; and one appended, one stored.
        for (appended, stored) in [(9u64, len), (1, 1), (0, 0)] {
            let state = state_of(&p, appended, stored);
            p.thaw(state.clone());
            assert_eq!(p.freeze(), state, "{appended} appended");
            // As the handover carries it: a `serde_json::Value` (floats as f64), then text.
            let json = serde_json::to_string(&serde_json::to_value(&state).unwrap()).unwrap();
            let back: PolicyState =
                serde_json::from_value(serde_json::from_str(&json).unwrap()).unwrap();
            assert_eq!(back, state, "through JSON");
            if stored == len {
                println!(
                    "frozen policy state, {len} steps of {} x {} with nine-digit values: {} bytes of JSON",
                    p.metadata().num_points,
                    p.metadata().point_dim,
                    json.len()
                );
                assert!(json.len() < 1 << 20, "{} bytes", json.len());
            }
        }
    }

    #[test]
    fn steps_of_another_shape_are_dropped_and_the_requests_and_the_count_kept() {
        let p0 = policy(4);
        let good = state_of(&p0, 6, p0.metadata().obs_horizon + 1);
        let m = p0.metadata().clone();
        let mut cases: Vec<(&str, PolicyState)> = Vec::new();
        let mut s = good.clone();
        s.obs_horizon = m.obs_horizon - 1;
        s.ring.pop();
        cases.push(("a shorter horizon", s));
        let mut s = good.clone();
        s.num_points = 500;
        for st in &mut s.ring {
            st.points.truncate(500 * m.point_dim * 8);
        }
        cases.push(("fewer points", s));
        let mut s = good.clone();
        s.point_dim = 3;
        for st in &mut s.ring {
            st.points.truncate(m.num_points * 3 * 8);
        }
        cases.push(("xyz points", s));
        let mut s = good.clone();
        let short = s.ring[1].points.len() - 8;
        s.ring[1].points.truncate(short);
        cases.push(("a step with a value missing", s));
        let mut s = good.clone();
        s.ring[3].points.replace_range(16..17, "x");
        cases.push(("a step with a bad digit", s));
        let mut s = good.clone();
        s.ring[2].low_dim.push(0.0);
        cases.push(("a low-dimensional vector too long", s));
        let mut s = good.clone();
        s.ring[0]
            .points
            .replace_range(40..48, &f32_hex(&[f32::NAN]));
        cases.push(("a NaN point", s));
        let mut s = good.clone();
        s.ring[2].low_dim[9] = f32::INFINITY;
        cases.push(("an infinite low-dimensional value", s));
        let mut s = good.clone();
        s.appended = 2;
        cases.push(("more steps than were appended", s));
        let mut s = good.clone();
        s.ring.swap(0, 3);
        cases.push(("steps out of order", s));
        for (what, bad) in cases {
            let mut p = policy(4);
            // Steps of its own first: the thaw replaces them.
            p.thaw(good.clone());
            p.thaw(bad.clone());
            let f = p.freeze();
            assert_eq!(
                (f.appended, f.ring.len()),
                (0, 0),
                "{what}: the steps are dropped"
            );
            assert_eq!(
                (f.queries, &f.in_flight, &f.waiting),
                (bad.queries, &bad.in_flight, &bad.waiting),
                "{what}: the count and the requests are kept"
            );
        }
    }

    #[test]
    fn the_default_state_is_a_cold_start_and_bad_requests_are_dropped() {
        let fresh = policy(4).freeze();
        assert_eq!((fresh.appended, fresh.ring.len(), fresh.queries), (0, 0, 0));
        assert_eq!((&fresh.in_flight, &fresh.waiting), (&None, &None));
        let mut p = policy(4);
        p.thaw(state_of(&p, 5, 4));
        p.thaw(PolicyState::default());
        assert_eq!(
            p.freeze(),
            fresh,
            "the default state thaws into a fresh operator"
        );

        let mut s = state_of(&p, 5, 4);
        s.in_flight.as_mut().unwrap().low_dim[3] = f32::INFINITY;
        s.waiting.as_mut().unwrap().low_dim.pop();
        p.thaw(s.clone());
        let f = p.freeze();
        assert_eq!((&f.in_flight, &f.waiting), (&None, &None));
        assert_eq!((f.ring, f.queries), (s.ring, s.queries), "the rest is kept");
    }
}
