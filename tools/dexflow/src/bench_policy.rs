//! `dexflow bench policy`: the diffusion policy's query latency (tract-onnx, in-process, one
//! thread) for each model directory, beside onnxruntime on the same files when it is installed;
//! and the 20 Hz control loop's wake-up jitter and step time alone, then with inference running
//! back to back beside it (as the policy node's thread does), in one run.
//!
//! The control step is the controller's work per tick: both wrists' arm IK, warm-started, and
//! both sides' ruckig cycle (23 joints each), towards goals that change every tick. It runs on a
//! thread that sleeps to absolute 20 Hz deadlines (CLOCK_MONOTONIC), as a periodic node does.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use dexflow_control::motion::{JointMotion, Limits};
use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig};
use dexflow_kinematics::robots::{HandSide, PANDA_READY, Panda};
use dexflow_operators::retarget::{DEFAULT_MOUNT, leap_rest};
use dexflow_policy::model::{Model, Observation};
use dexflow_runtime::clock::{now_ns, sleep_until_ns};
use serde_json::{Value, json};

use crate::bench_ik::{pct, sorted};

/// Options of the benchmark.
#[derive(Debug)]
pub struct Options {
    /// Model directories (the shipped small one and the paper-size one by default).
    pub models: Vec<PathBuf>,
    /// Queries per model.
    pub queries: usize,
    /// Length of each control-loop run.
    pub duration: Duration,
    /// Compare with onnxruntime on the same files (through Python) when it is installed.
    pub onnxruntime: bool,
    /// The Python interpreter.
    pub python: String,
    /// Write the figures here as JSON.
    pub json: Option<PathBuf>,
}

/// A plausible observation for `model`: points on a plane in front of the camera, low-dim values
/// at the middle of their range.
fn observation(model: &Model) -> Observation {
    let m = model.metadata();
    let mut state = 0x0bce_u64;
    let mut points = Vec::with_capacity(m.obs_horizon * m.num_points * m.point_dim);
    for _ in 0..m.obs_horizon * m.num_points {
        let mut u = || dexflow_kinematics::rng::unit(&mut state) as f32;
        let (x, y) = (u() - 0.5, u() - 0.5);
        points.extend_from_slice(&[x, y, 0.6 + 0.05 * x, u(), u(), u()]);
        points.truncate(points.len() - 6 + m.point_dim.min(6));
    }
    let r = &m.normalization.obs_low_dim;
    let low: Vec<f32> = (0..m.obs_horizon)
        .flat_map(|_| r.min.iter().zip(&r.max).map(|(a, b)| 0.5 * (a + b)))
        .collect();
    Observation {
        points,
        low_dim: low,
    }
}

/// tract's figures for one model: load, encoder, one noise-net call, whole query (ms).
fn measure_tract(dir: &Path, queries: usize) -> Result<Value> {
    let t = Instant::now();
    let model = Model::load(dir).with_context(|| format!("loading {}", dir.display()))?;
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let obs = observation(&model);
    let noise: Vec<f32> = (0..model.chunk_len())
        .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    // One warm-up query (tract plans its buffers on the first run).
    model.query(&obs, &noise)?;
    let mut total = Vec::new();
    let mut enc = Vec::new();
    let mut net = Vec::new();
    let mut low = obs.low_dim.clone();
    model.normalize_low_dim(&mut low)?;
    for _ in 0..queries {
        let t = Instant::now();
        model.query(&obs, &noise)?;
        total.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let cond = model.encode(&obs.points, &low)?;
        enc.push(t.elapsed().as_secs_f64() * 1e3);
        let mut out = vec![0.0; model.chunk_len()];
        let t = Instant::now();
        model.predict_noise(&noise, 90, &cond, &mut out)?;
        net.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (total, enc, net) = (sorted(total), sorted(enc), sorted(net));
    let network = &model.metadata().network;
    Ok(json!({
        "model": dir.display().to_string(),
        "down_dims": network.get("down_dims"),
        "parameters": network.get("parameters"),
        "load_ms": load_ms,
        "queries": queries,
        "query_ms": { "p50": pct(&total, 50.0), "p90": pct(&total, 90.0), "max": pct(&total, 100.0) },
        "encoder_ms_p50": pct(&enc, 50.0),
        "noise_net_ms_p50": pct(&net, 50.0),
    }))
}

/// onnxruntime's median query on the same files, or why not.
fn measure_onnxruntime(python: &str, dir: &Path, queries: usize) -> Value {
    let here = Path::new("tools/python/bench_onnxruntime_policy.py");
    let script = if here.exists() {
        here.to_path_buf()
    } else {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../python/bench_onnxruntime_policy.py")
    };
    let out = Command::new(python)
        .arg(&script)
        .arg(dir)
        .args(["--runs", &queries.to_string()])
        .output();
    match out {
        Ok(o) if o.status.success() => serde_json::from_slice(&o.stdout)
            .unwrap_or_else(|e| json!({ "error": format!("unreadable output: {e}") })),
        Ok(o) => {
            json!({ "error": String::from_utf8_lossy(&o.stderr).trim().lines().last().unwrap_or("failed").to_string() })
        }
        Err(e) => json!({ "error": format!("{python}: {e}") }),
    }
}

/// The control loop for `duration` at 20 Hz; wake-up lateness and step time (µs).
fn control_loop(duration: Duration) -> Result<Value> {
    let config = ArmIkConfig {
        mount: DEFAULT_MOUNT,
        ..ArmIkConfig::default()
    };
    let mut arms = [
        ArmIk::new(Panda::load(), config)?,
        ArmIk::new(Panda::load(), config)?,
    ];
    let sides = [HandSide::Left, HandSide::Right];
    let mut start = [[0.0; 23]; 2];
    for s in 0..2 {
        start[s][..7].copy_from_slice(&PANDA_READY);
        start[s][7..].copy_from_slice(&leap_rest(sides[s]));
    }
    let new_motion = |s: usize| JointMotion::new(Limits::side(sides[s]), 0.05, &start[s]);
    let mut motion = [new_motion(0)?, new_motion(1)?];
    let period = 50_000_000u64;
    let stop = AtomicBool::new(false);
    let ticks = (duration.as_nanos() as u64 / period).max(1);
    let t0 = now_ns() + period;
    let mut late = Vec::with_capacity(ticks as usize);
    let mut step = Vec::with_capacity(ticks as usize);
    for k in 0..ticks {
        let deadline = t0 + k * period;
        sleep_until_ns(deadline, &stop);
        let woke = now_ns();
        late.push(woke.saturating_sub(deadline) as f64 * 1e-3);
        // Goals: the ready pose's wrists moved on small circles, the hands' rest poses.
        let phase = k as f64 * 0.05;
        for s in 0..2 {
            let mut q = [0.0; 7];
            q.copy_from_slice(&PANDA_READY);
            let mut wrist = arms[s].fk_wrist(&q);
            wrist.t.x += 0.05 * phase.cos();
            wrist.t.y += 0.05 * phase.sin();
            let mut seed = [0.0; 7];
            seed.copy_from_slice(&motion[s].state().position[..7]);
            let sol = arms[s].solve_wrist(&wrist, &seed);
            let mut target = start[s];
            target[..7].copy_from_slice(&sol.q);
            let _ = motion[s].track(&target);
        }
        step.push((now_ns() - woke) as f64 * 1e-3);
    }
    let (late, step) = (sorted(late), sorted(step));
    Ok(json!({
        "ticks": ticks,
        "late_us": { "p50": pct(&late, 50.0), "p99": pct(&late, 99.0), "max": pct(&late, 100.0) },
        "step_us": { "p50": pct(&step, 50.0), "p99": pct(&step, 99.0), "max": pct(&step, 100.0) },
    }))
}

/// The control loop with `model` querying back to back on another thread; adds the queries done.
fn control_loop_beside(dir: &Path, duration: Duration) -> Result<Value> {
    let model = Model::load(dir)?;
    let stop = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicU64::new(0));
    let worker = {
        let (stop, done) = (Arc::clone(&stop), Arc::clone(&done));
        std::thread::spawn(move || {
            let obs = observation(&model);
            let noise = vec![0.1f32; model.chunk_len()];
            while !stop.load(Ordering::Relaxed) {
                if model.query(&obs, &noise).is_ok() {
                    done.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
    };
    let r = control_loop(duration);
    stop.store(true, Ordering::Relaxed);
    let _ = worker.join();
    let mut r = r?;
    r["queries_beside"] = json!(done.load(Ordering::Relaxed));
    Ok(r)
}

fn ms(v: &Value) -> String {
    v.as_f64().map_or("-".into(), |x| format!("{x:.2}"))
}

/// Runs the benchmark and prints its table.
pub fn run(opts: Options) -> Result<()> {
    let models: Vec<PathBuf> = opts.models.into_iter().filter(|d| {
        let ok = d.join("policy.json").exists();
        if !ok {
            eprintln!(
                "bench policy: {} has no policy.json; skipped (make the paper-size model with `python3 tools/python/export_policy.py --size paper --out target/models/paper` after `bash tools/setup.sh --export`)",
                d.display()
            );
        }
        ok
    }).collect();
    let mut report = json!({ "models": [], "control": {} });
    // The models that loaded and ran (a broken directory is reported and skipped).
    let mut measured: Vec<PathBuf> = Vec::new();
    println!("Policy query (encoder once + 10 DDIM steps), one thread:");
    println!(
        "{:<34} {:>10} {:>9} {:>9} {:>9} {:>9} {:>9} {:>12} {:>7}",
        "model", "params", "load ms", "p50 ms", "p90 ms", "max ms", "net ms", "onnxrt p50", "ratio"
    );
    for dir in &models {
        let queries = if dir.ends_with("small") {
            opts.queries.max(10)
        } else {
            opts.queries
        };
        let mut t = match measure_tract(dir, queries) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("bench policy: {}: {e:#}; skipped", dir.display());
                continue;
            }
        };
        if opts.onnxruntime {
            t["onnxruntime"] = measure_onnxruntime(&opts.python, dir, queries);
        }
        let ort = t["onnxruntime"]["query_ms_median"].as_f64();
        let p50 = t["query_ms"]["p50"].as_f64().unwrap_or(f64::NAN);
        println!(
            "{:<34} {:>10} {:>9} {:>9} {:>9} {:>9} {:>9} {:>12} {:>7}",
            dir.display().to_string(),
            t["parameters"].to_string(),
            ms(&t["load_ms"]),
            ms(&t["query_ms"]["p50"]),
            ms(&t["query_ms"]["p90"]),
            ms(&t["query_ms"]["max"]),
            ms(&t["noise_net_ms_p50"]),
            ort.map_or_else(|| "-".to_string(), |x| format!("{x:.2}")),
            ort.map_or_else(|| "-".to_string(), |x| format!("{:.2}x", p50 / x)),
        );
        if let Some(e) = t["onnxruntime"]["error"].as_str() {
            println!("  onnxruntime: {e}");
        }
        report["models"].as_array_mut().expect("array").push(t);
        measured.push(dir.clone());
    }

    println!(
        "\nControl loop at 20 Hz (arm IK x2 + ruckig x2 per tick), {} s per run:",
        opts.duration.as_secs_f64()
    );
    println!(
        "{:<40} {:>8} {:>11} {:>11} {:>11} {:>11} {:>11} {:>9}",
        "beside it",
        "ticks",
        "late p50us",
        "late p99us",
        "late max",
        "step p50us",
        "step p99us",
        "queries"
    );
    let mut runs = vec![("nothing".to_string(), control_loop(opts.duration)?)];
    for dir in &measured {
        runs.push((
            format!("inference, {}", dir.display()),
            control_loop_beside(dir, opts.duration)?,
        ));
    }
    for (name, r) in &runs {
        println!(
            "{:<40} {:>8} {:>11} {:>11} {:>11} {:>11} {:>11} {:>9}",
            name,
            r["ticks"],
            ms(&r["late_us"]["p50"]),
            ms(&r["late_us"]["p99"]),
            ms(&r["late_us"]["max"]),
            ms(&r["step_us"]["p50"]),
            ms(&r["step_us"]["p99"]),
            r.get("queries_beside")
                .map_or("-".into(), |v| v.to_string()),
        );
        report["control"][name] = r.clone();
    }
    let base = runs[0].1["step_us"]["p99"].as_f64().unwrap_or(f64::NAN);
    for (name, r) in runs.iter().skip(1) {
        let p99 = r["step_us"]["p99"].as_f64().unwrap_or(f64::NAN);
        println!("step p99 with {name}: {:.2}x the loop alone", p99 / base);
    }
    if let Some(path) = &opts.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
        println!("figures written to {}", path.display());
    }
    Ok(())
}
