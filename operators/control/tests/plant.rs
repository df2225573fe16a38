//! The simulated joints: a command acts only after the latency, is then tracked within the
//! velocity, acceleration and position limits without overshoot, holds are held, runs repeat
//! exactly for a seed, the measurement noise has its configured spread, and refused commands leave
//! the motion as it was. Everything is counted in physics steps, never timed.

use dexflow_control::motion::{Limits, MotionError};
use dexflow_control::plant::{JointPlant, PENDING, PlantConfig};
use dexflow_kinematics::robots::{HandSide, LeapHand, PANDA_READY};

fn side() -> Limits {
    Limits::franka().join(&Limits::leap(HandSide::Left), "leap_")
}

fn start() -> Vec<f64> {
    let rest = LeapHand::load(HandSide::Left).rest;
    PANDA_READY.iter().chain(rest.iter()).copied().collect()
}

fn target(l: &Limits, f: f64) -> Vec<f64> {
    (0..l.dofs())
        .map(|j| l.lower[j] + (l.upper[j] - l.lower[j]) * f)
        .collect()
}

/// The largest joint distance from `goal`, rad.
fn worst_error(p: &JointPlant, goal: &[f64]) -> f64 {
    p.state()
        .0
        .iter()
        .zip(goal)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
}

#[test]
fn a_command_acts_after_the_latency_and_is_tracked_within_the_limits() {
    let l = side();
    let config = PlantConfig::default();
    let mut p = JointPlant::new(l.clone(), config, &start()).unwrap();
    let goal = target(&l, 0.7);
    p.command(&goal).unwrap();
    // Nothing moves for the 20 ms of latency (20 physics steps).
    for _ in 0..19 {
        let t = p.time() + config.dt_s;
        p.advance(t);
        assert_eq!(p.state().0, &start()[..], "moved at t = {}", p.time());
    }
    let (mut over_v, mut over_a, mut outside, mut overshoot) = (0, 0, 0, 0);
    let mut last_v = vec![0.0; l.dofs()];
    let from = start();
    for _ in 0..5000 {
        let t = p.time() + config.dt_s;
        p.advance(t);
        let (q, v) = p.state();
        for j in 0..l.dofs() {
            over_v += usize::from(v[j].abs() > l.velocity[j] * (1.0 + 1e-9));
            over_a += usize::from(
                ((v[j] - last_v[j]) / config.dt_s).abs() > l.acceleration[j] * (1.0 + 1e-6),
            );
            outside += usize::from(q[j] < l.lower[j] || q[j] > l.upper[j]);
            // Past the goal, seen from the start, by more than a micro-radian.
            let sign = (goal[j] - from[j]).signum();
            overshoot += usize::from((q[j] - goal[j]) * sign > 1e-6);
        }
        last_v.copy_from_slice(v);
    }
    let worst = worst_error(&p, &goal);
    let v = p.state().1;
    println!(
        "after 5 s: worst joint error {worst:.2e} rad; violations v {over_v} a {over_a} q {outside}, overshoot {overshoot}"
    );
    assert!(worst < 1e-6, "{worst}");
    assert!(v.iter().all(|x| x.abs() < 1e-6));
    assert_eq!((over_v, over_a, outside, overshoot), (0, 0, 0, 0));
}

#[test]
fn the_same_seed_repeats_and_the_noise_has_its_spread() {
    let l = side();
    let run = |seed: u64| {
        let mut p = JointPlant::new(
            l.clone(),
            PlantConfig {
                seed,
                ..PlantConfig::default()
            },
            &start(),
        )
        .unwrap();
        let mut out = vec![0.0; l.dofs()];
        let mut all = Vec::new();
        let mut noise = Vec::new();
        for k in 0..400 {
            if k % 50 == 0 {
                p.command(&target(&l, 0.3 + 0.001 * k as f64)).unwrap();
            }
            let t = p.time() + 0.001;
            p.advance(t);
            p.measure(&mut out);
            all.extend_from_slice(&out);
            noise.extend(out.iter().zip(p.state().0).map(|(m, q)| m - q));
        }
        (all, noise)
    };
    let (a, noise) = run(7);
    let (b, _) = run(7);
    let (c, _) = run(8);
    assert_eq!(a, b, "the same seed and commands give the same run");
    assert_ne!(a, c);
    let n = noise.len() as f64;
    let mean = noise.iter().sum::<f64>() / n;
    let sd = (noise.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
    println!("noise mean {mean:.2e}, sd {sd:.3e} over {n} draws");
    assert!(
        (sd - 1e-4).abs() < 0.05e-4 && mean.abs() < 0.05e-4,
        "sd {sd}, mean {mean}"
    );
}

#[test]
fn refused_commands_leave_the_motion_and_overflow_drops_the_oldest() {
    let l = side();
    let mut p = JointPlant::new(l.clone(), PlantConfig::default(), &start()).unwrap();
    let goal = target(&l, 0.6);
    p.command(&goal).unwrap();
    let mut bad = goal.clone();
    bad[10] = f64::NAN;
    let e = p.command(&bad).unwrap_err();
    assert!(
        matches!(&e, MotionError::Value { joint, .. } if joint == "leap_3"),
        "{e}"
    );
    bad[10] = 9.0;
    assert!(
        p.command(&bad)
            .unwrap_err()
            .to_string()
            .contains("outside the joint limits")
    );
    p.advance(3.0);
    let worst = worst_error(&p, &goal);
    assert!(worst < 1e-6, "the good command is followed: {worst}");
    // More commands in flight than the queue holds: the oldest go, the newest wins.
    for k in 0..PENDING + 5 {
        p.command(&target(&l, 0.2 + 0.01 * k as f64)).unwrap();
    }
    assert_eq!(p.dropped(), 5);
    p.advance(p.time() + 5.0);
    let last = target(&l, 0.2 + 0.01 * (PENDING + 4) as f64);
    let worst = worst_error(&p, &last);
    assert!(worst < 1e-6, "{worst}");
    // Bad settings name themselves.
    let e = JointPlant::new(
        l.clone(),
        PlantConfig {
            bandwidth_hz: 0.0,
            ..PlantConfig::default()
        },
        &start(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("bandwidth_hz"), "{e}");
    assert!(JointPlant::new(l, PlantConfig::default(), &start()[..10]).is_err());
}
