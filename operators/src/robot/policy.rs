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
//! a checksum or shape mismatch). A query that fails (a non-finite observation, say) is counted
//! and reported, and no chunk is sent: the controller keeps its chunk or holds.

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
use serde::Deserialize;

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
    wanted: Option<RobotState>,
    in_flight: bool,
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
    rng: u64,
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

    /// Hands the newest request to the thread if it is free and there are observations.
    fn submit(&mut self, ctx: &Ctx<'_>) {
        let Some(req) = self.wanted else {
            return;
        };
        if self.in_flight || self.appended == 0 {
            return;
        }
        let max_age = (self.config.max_request_age_ms * 1e6) as u64;
        if ctx.now_ns().saturating_sub(req.header.capture_ns) > max_age {
            ctx.reject(self.stale_request);
            self.wanted = None;
            return;
        }
        // The stored observations must be recent for the request (clouds may have stopped).
        let newest_ns = self.ring[(self.appended - 1) % self.ring.len()].stamp_ns;
        let max_obs_age = (self.config.max_obs_age_ms * 1e6) as u64;
        if req.header.capture_ns.saturating_sub(newest_ns) > max_obs_age {
            ctx.reject(self.no_cloud);
            self.wanted = None;
            return;
        }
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
                if ring_step(back).stamp_ns + min_gap <= req.header.capture_ns {
                    o[n] = Some(back);
                    n += 1;
                }
            }
            o
        };
        let mut origin = req.header.origin();
        let newest = ring_step(0);
        slot.obs.points[(horizon - 1) * pts..horizon * pts].copy_from_slice(&newest.points);
        slot.obs.low_dim[(horizon - 1) * LOW_DIM..horizon * LOW_DIM]
            .copy_from_slice(&low_dim(&req));
        slot.stamps[horizon - 1] = req.header.capture_ns;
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
                None => (&newest.points, low_dim(&req), req.header.capture_ns, origin),
            };
            slot.obs.points[k * pts..(k + 1) * pts].copy_from_slice(points);
            slot.obs.low_dim[k * LOW_DIM..(k + 1) * LOW_DIM].copy_from_slice(&low);
            slot.stamps[k] = stamp;
            origin = origin.min(o);
        }
        gaussian(&mut self.rng, &mut slot.noise);
        slot.origin_ns = origin;
        slot.pending = true;
        drop(slot);
        self.shared.wake.notify_one();
        self.in_flight = true;
        self.wanted = None;
    }

    /// Publishes a finished query's chunk, if one is waiting.
    fn collect(&mut self, ctx: &Ctx<'_>) -> Result<(), StepError> {
        if !self.in_flight {
            return Ok(());
        }
        let Ok(mut slot) = self.shared.slot.try_lock() else {
            return Ok(());
        };
        if !slot.done {
            return Ok(());
        }
        slot.done = false;
        self.in_flight = false;
        if slot.error.is_some() || slot.result.is_empty() {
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

fn worker(model: Model, shared: Arc<Shared>) {
    leave_realtime();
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
    type Config = PolicyConfig;
    type State = ();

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
            rng: config.seed ^ 0xd1ff_u64.wrapping_mul(0x9e37_79b9_7f4a_7c15),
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
            in_flight: false,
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
        let handle = std::thread::Builder::new()
            .name("policy-inference".into())
            .spawn(move || worker(model, shared))
            .map_err(|e| InitError::Other(format!("cannot start the inference thread: {e}")))?;
        self.worker = Some(handle);
        Ok(())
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
                self.wanted = Some(*r);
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
