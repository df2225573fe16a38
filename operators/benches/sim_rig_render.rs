//! Render time of `capture.sim_rig`: one 1280x720 RGB-D frame per tick through a whole episode,
//! depth on every other frame as the node renders them, on one thread. Prints milliseconds per
//! frame (wall clock, and the thread's CPU time where Linux reports it); asserts nothing.
//!
//! With `[[bench]] name = "sim_rig_render"` and `harness = false` in the crate manifest:
//!   cargo bench -p dexflow-operators --bench sim_rig_render
//! Without that entry cargo wraps the file in the test harness; run it as a test, optimised:
//!   cargo bench -p dexflow-operators --bench sim_rig_render -- --test --nocapture

use std::time::Instant;

use dexflow_operators::sources::sim_rig::{Renderer, Scene, SimRigConfig};

/// Nanoseconds this thread has run (Linux `schedstat`), if known.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn run(frames: usize) {
    let config = SimRigConfig::default();
    let scene = Scene::new(&config);
    let mut renderer = Renderer::new(
        config.width,
        config.height,
        config.resolved_intrinsics(),
        config.max_depth_m,
    );
    let mut colour = vec![0u8; renderer.color_len()];
    let mut depth = vec![0u8; renderer.depth_len()];
    let every = config.depth_every as usize;
    // Warm up caches and pages.
    for k in 0..4 {
        renderer.render(
            &scene,
            &scene.state_at(k as f64 / 60.0),
            &mut colour,
            Some(&mut depth),
        );
    }
    let mut wall = [Vec::new(), Vec::new()];
    let mut state_us = Vec::new();
    let cpu0 = thread_cpu_ns();
    let start = Instant::now();
    // Spread over the episode whatever their number.
    let step = 480.0 / frames as f64;
    for k in 0..frames {
        let t = (k as f64 * step).floor() / 60.0;
        let t0 = Instant::now();
        let state = scene.state_at(t);
        state_us.push(t0.elapsed().as_secs_f64() * 1e6);
        let with_depth = k.is_multiple_of(every);
        let t1 = Instant::now();
        renderer.render(
            &scene,
            &state,
            &mut colour,
            with_depth.then_some(&mut depth[..]),
        );
        wall[usize::from(with_depth)].push(t1.elapsed().as_secs_f64() * 1e3);
    }
    let total = start.elapsed().as_secs_f64() * 1e3;
    let cpu = cpu0.zip(thread_cpu_ns()).map(|(a, b)| (b - a) as f64 / 1e6);
    println!(
        "sim_rig render, {}x{}, {frames} frames over {:.1} s of script (depth every {every}):",
        config.width,
        config.height,
        frames as f64 / 60.0
    );
    let [mut colour_only, mut with_depth] = wall;
    for (name, w) in [
        ("colour + depth", &mut with_depth),
        ("colour only", &mut colour_only),
    ] {
        if w.is_empty() {
            continue;
        }
        w.sort_by(f64::total_cmp);
        let mean = w.iter().sum::<f64>() / w.len() as f64;
        println!(
            "  {name:>14}: mean {mean:.2} ms, p50 {:.2} ms, p99 {:.2} ms, min {:.2} ms, max {:.2} ms per frame",
            percentile(w, 0.5),
            percentile(w, 0.99),
            w[0],
            w[w.len() - 1]
        );
    }
    state_us.sort_by(f64::total_cmp);
    println!(
        "  scene state (poses, joints): p50 {:.1} us per tick",
        percentile(&state_us, 0.5)
    );
    match cpu {
        Some(cpu) => println!(
            "  all frames: wall {:.2} ms, thread CPU {:.2} ms per frame",
            total / frames as f64,
            cpu / frames as f64
        ),
        None => println!(
            "  all frames: wall {:.2} ms per frame",
            total / frames as f64
        ),
    }
}

/// Frames to render: `SIM_RIG_BENCH_FRAMES`, or one 8 s episode at 60 fps (four frames in an
/// unoptimised build, which only checks that it runs).
fn frames() -> usize {
    std::env::var("SIM_RIG_BENCH_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if cfg!(debug_assertions) { 4 } else { 480 })
}

fn main() {
    run(frames());
}

#[test]
fn sim_rig_render() {
    run(frames());
}
