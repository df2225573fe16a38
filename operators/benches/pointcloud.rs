//! Point cloud of one 1280x720 RGB-D frame to 1000 points: dexflow's pass against a plain
//! single-threaded reference pass over the same frame, in the same run, on one core.
//! `cargo bench -p dexflow-operators --bench pointcloud` (`-- --quick` for a short run).

use std::time::Instant;

use dexflow_operators::transforms::pointcloud::*;
use dexflow_runtime::histogram::Histogram;
use dexflow_schemas::{ColoredPoint, Message, Pose};

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let rounds = if quick { 20 } else { 200 };
    // Pin to one core: the target is "on one core".
    let _ = dexflow_runtime::rt::apply(&dexflow_runtime::rt::RtRequest {
        priority: None,
        cpu: Some(1),
        lock_memory: false,
    });
    let (h, bytes) = synthetic_frame(1280, 720, 0.3, 0.6);
    let c: PointCloudConfig = serde_json::from_value(
        serde_json::json!({ "points": 1000, "table_plane": [0.0, 1.0, 0.0, 0.235] }),
    )
    .unwrap();
    let params = Params::from_config(&c);
    let mut chest = Pose::zeroed();
    chest.orientation = [0.0, 0.0, 0.0, 1.0];
    let cam = camera_in_world(&chest, &params);
    let (rx, ry) = rays(&h);
    let mut valid = Vec::with_capacity(1280 * 720);
    let mut out = vec![ColoredPoint::default(); 1000];

    let mut fast = Histogram::new();
    let mut reference = Histogram::new();
    let mut last_ref = Vec::new();
    for _ in 0..rounds {
        let t = Instant::now();
        let n = cloud_into(&h, &bytes, &cam, &params, (&rx, &ry), &mut valid, &mut out);
        fast.record_duration(t.elapsed());
        std::hint::black_box(n);
        let t = Instant::now();
        last_ref = reference_cloud(&h, &bytes, &cam, &params);
        reference.record_duration(t.elapsed());
    }
    let same = last_ref.len() == out.len()
        && last_ref
            .iter()
            .zip(&out)
            .all(|(a, b)| (0..3).all(|k| (a.xyz[k] - b.xyz[k]).abs() < 1e-4));
    let ms = |v: u64| v as f64 / 1e6;
    println!(
        "point cloud: one 1280x720 RGB-D frame -> 1000 points, {rounds} rounds, pinned to cpu 1"
    );
    println!(
        "{:<12} {:>9} {:>9} {:>9}",
        "pass", "p50 ms", "p99 ms", "max ms"
    );
    for (name, hist) in [("dexflow", &fast), ("reference", &reference)] {
        println!(
            "{:<12} {:>9.3} {:>9.3} {:>9.3}",
            name,
            ms(hist.value_at_quantile(0.5)),
            ms(hist.value_at_quantile(0.99)),
            ms(hist.max())
        );
    }
    let p50 = ms(fast.value_at_quantile(0.5));
    println!(
        "speed-up over the reference (p50): {:.1}x; same points as the reference: {}",
        ms(reference.value_at_quantile(0.5)) / p50,
        if same { "yes" } else { "NO" }
    );
    println!(
        "target: under 5 ms on one core: {} ({p50:.3} ms p50)",
        if p50 < 5.0 { "MET" } else { "NOT MET" }
    );
}
