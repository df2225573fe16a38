//! `dexflow bench ik`: the retargeting IK against PyBullet's `calculateInverseKinematics` run the
//! way DexCap ran it, on the same target sets, in one run.
//!
//! Target sets (per hand, the same for both solvers): `independent` — joint values sampled
//! uniformly within the limits, kept when the fingers are at least `min_distance + 1 mm` apart
//! (so every target is exactly reachable under dexflow's collision constraints too), their
//! fingertips by forward kinematics; `stream` — a smooth random walk of the joints (like live
//! mocap at 60 Hz), each step solved from the previous solution. Arms: the same two kinds of
//! flange poses from Panda joint values. The bimanual figure is one full solve of a stream frame:
//! both hands and both arms, one after another on one core, timed by the wall clock and by the
//! thread's CPU time (which leaves out preemption by the machine's other work).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use dexflow_kinematics::arm_ik::{ArmIk, ArmIkConfig};
use dexflow_kinematics::hand_ik::{HandIk, HandIkConfig};
use dexflow_kinematics::robots::{HandSide, LEAP_RIGHT_URDF, LeapHand, Panda};
use dexflow_kinematics::{Iso, Model};
use glam::DVec3;
use serde_json::{Value, json};

/// Options of the benchmark.
#[derive(Debug)]
pub struct Options {
    /// Poses per set.
    pub poses: usize,
    /// Seed of the target sets.
    pub seed: u64,
    /// Run the PyBullet baseline.
    pub pybullet: bool,
    /// The Python interpreter.
    pub python: String,
    /// Write the figures here as JSON.
    pub json: Option<PathBuf>,
}

struct Rng(u64);

impl Rng {
    fn unit(&mut self) -> f64 {
        dexflow_kinematics::rng::unit(&mut self.0)
    }
}

/// Nearest-rank percentile of a sorted sample.
pub(crate) fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

pub(crate) fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

#[derive(Debug, Default)]
struct Figures {
    solve_ms: Vec<f64>,
    error_mm: Vec<f64>,
    violations: usize,
    solves: usize,
}

impl Figures {
    fn json(&self) -> Value {
        let t = sorted(self.solve_ms.clone());
        let e = sorted(self.error_mm.clone());
        json!({
            "n": self.solves,
            "solve_ms": { "p50": pct(&t, 50.0), "p90": pct(&t, 90.0), "p99": pct(&t, 99.0), "max": pct(&t, 100.0) },
            "error_mm": { "median": pct(&e, 50.0), "p95": pct(&e, 95.0), "max": pct(&e, 100.0) },
            "limit_violations": { "solves": self.violations },
        })
    }
}

fn walk(model: &Model, q: &mut [f64], rng: &mut Rng, step: f64) {
    for (j, v) in q.iter_mut().enumerate() {
        let (lo, hi) = (model.lower()[j], model.upper()[j]);
        let mut next = *v + (rng.unit() * 2.0 - 1.0) * step;
        if next > hi {
            next = 2.0 * hi - next;
        }
        if next < lo {
            next = 2.0 * lo - next;
        }
        *v = next.clamp(lo, hi);
    }
}

struct HandSets {
    independent: Vec<[DVec3; 4]>,
    stream: Vec<[DVec3; 4]>,
}

fn hand_sets(ik: &mut HandIk, n: usize, rng: &mut Rng) -> HandSets {
    let model = ik.hand().model.clone();
    let clear = ik.config().min_distance + 1.0;
    let mut independent = Vec::with_capacity(n);
    while independent.len() < n {
        let q: [f64; 16] = std::array::from_fn(|j| {
            model.lower()[j] + (model.upper()[j] - model.lower()[j]) * rng.unit()
        });
        if ik.clearance(&q) >= clear {
            independent.push(ik.tips(&q));
        }
    }
    let mut stream = Vec::with_capacity(n);
    let mut q = ik.hand().rest;
    while stream.len() < n {
        let mut next = q;
        walk(&model, &mut next, rng, 0.03);
        if ik.clearance(&next) >= clear {
            q = next;
            stream.push(ik.tips(&q));
        }
    }
    HandSets {
        independent,
        stream,
    }
}

fn run_hand(ik: &mut HandIk, sets: &HandSets, seeds: u32) -> (Figures, Figures) {
    let mut ind = Figures::default();
    for t in &sets.independent {
        let t0 = Instant::now();
        let s = ik.solve_independent(t, seeds);
        ind.solve_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        ind.error_mm.extend(s.errors_mm);
        ind.solves += 1;
        if !ik.hand().model.within_limits(&s.q, 0.0) {
            ind.violations += 1;
        }
    }
    let mut stream = Figures::default();
    let mut q = ik.hand().rest;
    for t in &sets.stream {
        let t0 = Instant::now();
        let s = ik.solve(t, &q);
        stream.solve_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        stream.error_mm.extend(s.errors_mm);
        stream.solves += 1;
        if !ik.hand().model.within_limits(&s.q, 0.0) {
            stream.violations += 1;
        }
        q = s.q;
    }
    (ind, stream)
}

fn arm_sets(arm: &ArmIk, n: usize, rng: &mut Rng) -> (Vec<Iso>, Vec<Iso>) {
    let model = arm.model().clone();
    let independent = (0..n)
        .map(|_| {
            let q: [f64; 7] = std::array::from_fn(|j| {
                model.lower()[j] + (model.upper()[j] - model.lower()[j]) * rng.unit()
            });
            arm.fk(&q)
        })
        .collect();
    let mut q = arm.rest();
    let stream = (0..n)
        .map(|_| {
            walk(&model, &mut q, rng, 0.01);
            arm.fk(&q)
        })
        .collect();
    (independent, stream)
}

/// This thread's CPU time, ms: unlike the wall clock, it leaves out the time the thread was
/// preempted, which on a shared machine is most of the noise.
fn thread_cpu_ms() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6
}

fn pin_to_one_core() -> bool {
    // SAFETY: plain libc calls on a zeroed cpu_set_t for this thread.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(0, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    }
}

fn script_path() -> PathBuf {
    let here = Path::new("tools/python/bench_pybullet_ik.py");
    if here.exists() {
        return here.to_path_buf();
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../python/bench_pybullet_ik.py")
}

fn pybullet(opts: &Options, hand: &LeapHand, sets: &HandSets, dir: &Path) -> Result<Value> {
    let urdf = dir.join("leap_hand_right_DexCap_pybullet.urdf");
    std::fs::write(&urdf, LEAP_RIGHT_URDF)
        .with_context(|| format!("cannot write {}", urdf.display()))?;
    let targets = |set: &[[DVec3; 4]]| -> Vec<Value> {
        set.iter()
            .map(|t| json!(t.iter().map(|p| [p.x, p.y, p.z]).collect::<Vec<_>>()))
            .collect()
    };
    let input = json!({
        "urdf": urdf,
        "joint_names": hand.model.joint_names(),
        "tip_links": ["realtip", "realtip_2", "realtip_3", "realtip_4"],
        "finger_joints": [["0","1","2","3"], ["4","5","6","7"], ["8","9","10","11"], ["12","13","14","15"]],
        "rest": hand.rest,
        "lower": hand.model.lower(),
        "upper": hand.model.upper(),
        "sets": [
            { "name": "independent", "mode": "independent", "targets": targets(&sets.independent) },
            { "name": "stream", "mode": "stream", "targets": targets(&sets.stream) },
        ],
    });
    let input_path = dir.join("pybullet_targets.json");
    let output_path = dir.join("pybullet_results.json");
    std::fs::write(&input_path, serde_json::to_vec(&input)?)?;
    let script = script_path();
    let status = Command::new(&opts.python)
        .arg(&script)
        .arg(&input_path)
        .arg("--out")
        .arg(&output_path)
        .status()
        .with_context(|| format!("cannot run {} {}", opts.python, script.display()))?;
    if !status.success() {
        bail!(
            "the PyBullet baseline failed ({status}); is pybullet installed? (bash tools/setup.sh)"
        );
    }
    let text = std::fs::read_to_string(&output_path)?;
    serde_json::from_str(&text).context("the PyBullet baseline's output is not JSON")
}

fn row(name: &str, v: &Value) {
    let f = |a: &str, b: &str| v[a][b].as_f64().unwrap_or(f64::NAN);
    println!(
        "  {name:<34} {:>8.3} {:>8.3} {:>9.4} {:>8.3} {:>9.3} {:>7}",
        f("solve_ms", "p50"),
        f("solve_ms", "p99"),
        f("error_mm", "median"),
        f("error_mm", "p95"),
        f("error_mm", "max"),
        v["limit_violations"]["solves"].as_u64().unwrap_or(0)
    );
}

/// Runs the benchmark and prints the figures.
pub fn run(opts: Options) -> Result<()> {
    if opts.poses == 0 {
        bail!("--poses must be at least 1");
    }
    let pinned = pin_to_one_core();
    let mut rng = Rng(opts.seed);
    let hand_cfg = HandIkConfig::default();
    let seeds = 6;
    let mut hands =
        [HandSide::Left, HandSide::Right].map(|s| HandIk::new(LeapHand::load(s), hand_cfg));
    let mut arms =
        [(); 2].map(|_| ArmIk::new(Panda::load(), ArmIkConfig::default()).expect("default arm IK"));
    println!(
        "dexflow bench ik: {} poses per set, seed {}, {}",
        opts.poses,
        opts.seed,
        if pinned {
            "pinned to CPU 0"
        } else {
            "not pinned (sched_setaffinity failed)"
        }
    );
    let sets: Vec<HandSets> = hands
        .iter_mut()
        .map(|ik| hand_sets(ik, opts.poses, &mut rng))
        .collect();
    let arm_targets: Vec<(Vec<Iso>, Vec<Iso>)> = arms
        .iter()
        .map(|a| arm_sets(a, opts.poses, &mut rng))
        .collect();
    let mut report = json!({ "poses": opts.poses, "seed": opts.seed, "pinned": pinned, "dexflow": {}, "pybullet": null });
    println!(
        "\n  {:<34} {:>8} {:>8} {:>9} {:>8} {:>9} {:>7}",
        "solver / set", "p50 ms", "p99 ms", "med mm", "p95 mm", "max mm", "viol."
    );
    for (i, side) in ["left", "right"].iter().enumerate() {
        let (ind, stream) = run_hand(&mut hands[i], &sets[i], seeds);
        let (ind, stream) = (ind.json(), stream.json());
        row(&format!("dexflow {side} hand, independent"), &ind);
        row(&format!("dexflow {side} hand, stream"), &stream);
        report["dexflow"][format!("{side}_hand")] = json!({ "independent": ind, "stream": stream });
    }
    // Arms: errors are flange position errors.
    for (i, side) in ["left", "right"].iter().enumerate() {
        let (ind_t, stream_t) = &arm_targets[i];
        let mut ind = Figures::default();
        for t in ind_t {
            let t0 = Instant::now();
            let s = arms[i].solve_with_restarts(t, &arms[i].rest(), 16);
            ind.solve_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            ind.error_mm.push(s.position_error * 1e3);
            ind.solves += 1;
            ind.violations += usize::from(!arms[i].within_limits(&s.q));
        }
        let mut stream = Figures::default();
        let mut q = arms[i].rest();
        for t in stream_t {
            let t0 = Instant::now();
            let s = arms[i].solve(t, &q);
            stream.solve_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            stream.error_mm.push(s.position_error * 1e3);
            stream.solves += 1;
            stream.violations += usize::from(!arms[i].within_limits(&s.q));
            q = s.q;
        }
        let (ind, stream) = (ind.json(), stream.json());
        row(&format!("dexflow {side} arm, independent"), &ind);
        row(&format!("dexflow {side} arm, stream"), &stream);
        report["dexflow"][format!("{side}_arm")] = json!({ "independent": ind, "stream": stream });
    }
    // The bimanual stream frame: two hands and two arms.
    let mut bi = Figures::default();
    let mut bi_cpu = Figures::default();
    let mut hq = [hands[0].hand().rest, hands[1].hand().rest];
    let mut aq = [arms[0].rest(), arms[1].rest()];
    for k in 0..opts.poses {
        let mut errs = Vec::with_capacity(8);
        let c0 = thread_cpu_ms();
        let t0 = Instant::now();
        let mut ok = true;
        for i in 0..2 {
            let s = hands[i].solve(&sets[i].stream[k], &hq[i]);
            hq[i] = s.q;
            errs.extend(s.errors_mm);
            ok &= hands[i].hand().model.within_limits(&s.q, 0.0);
            let a = arms[i].solve(&arm_targets[i].1[k], &aq[i]);
            aq[i] = a.q;
            ok &= arms[i].within_limits(&a.q);
        }
        bi.solve_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        bi_cpu.solve_ms.push(thread_cpu_ms() - c0);
        bi.error_mm.extend(errs);
        bi.solves += 1;
        bi.violations += usize::from(!ok);
    }
    bi_cpu.error_mm = bi.error_mm.clone();
    bi_cpu.solves = bi.solves;
    bi_cpu.violations = bi.violations;
    let (bi, bi_cpu) = (bi.json(), bi_cpu.json());
    row("dexflow bimanual frame (2 hands+2 arms)", &bi);
    row("  the same, thread CPU time", &bi_cpu);
    report["dexflow"]["bimanual_stream"] = bi.clone();
    report["dexflow"]["bimanual_stream_cpu_time"] = bi_cpu;

    if opts.pybullet {
        let dir = std::env::temp_dir().join(format!("dexflow-bench-ik-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        println!(
            "\n  running the PyBullet baseline on the right hand's sets (DexCap's procedure: one call per fingertip, 1000 iterations, residual 1e-3, rest pose) ..."
        );
        let pb = pybullet(&opts, hands[1].hand(), &sets[1], &dir);
        let _ = std::fs::remove_dir_all(&dir);
        let pb = pb?;
        if let Some(sets) = pb["sets"].as_array() {
            for s in sets {
                row(
                    &format!("pybullet right hand, {}", s["name"].as_str().unwrap_or("?")),
                    s,
                );
            }
            let ours = &report["dexflow"]["right_hand"];
            for s in sets {
                let name = s["name"].as_str().unwrap_or("?");
                let (a, b) = (&ours[name], s);
                let r = |x: &Value, y: &Value, k1: &str, k2: &str| {
                    y[k1][k2].as_f64().unwrap_or(f64::NAN) / x[k1][k2].as_f64().unwrap_or(f64::NAN)
                };
                println!(
                    "  {name}: dexflow is {:.0}x faster at p50 ({:.0}x at p99), its median error {:.0}x smaller",
                    r(a, b, "solve_ms", "p50"),
                    r(a, b, "solve_ms", "p99"),
                    r(a, b, "error_mm", "median")
                );
            }
        }
        report["pybullet"] = pb;
    }
    println!(
        "\n  targets: bimanual stream p99 < 1 ms with median error < 0.5 mm; independent p99 < 5 ms per hand with median < 1 mm; no limit violations."
    );
    if let Some(path) = &opts.json {
        std::fs::write(path, serde_json::to_vec_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!("  figures written to {}", path.display());
    }
    Ok(())
}
