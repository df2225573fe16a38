//! Jerk-limited joint motion (ruckig) for one side of the robot (a Franka arm and a LEAP hand,
//! 23 joints): random targets reached at rest with every limit respected at every cycle, targets
//! changed mid-motion, the stop of a safe hold, and refused input. Limits are checked by counting
//! violations over every cycle, never by time.

#![allow(clippy::needless_range_loop)] // several per-joint arrays indexed together

use dexflow_control::motion::{JointMotion, Limits, MotionError, Progress};
use dexflow_kinematics::robots::{HandSide, LEAP_REST, PANDA_READY};

fn side() -> Limits {
    Limits::franka().join(&Limits::leap(HandSide::Right), "leap_")
}

fn start(limits: &Limits) -> Vec<f64> {
    PANDA_READY
        .iter()
        .chain(LEAP_REST.iter())
        .copied()
        .take(limits.dofs())
        .collect()
}

/// splitmix64, uniform in [0, 1).
struct Rng(u64);
impl Rng {
    fn unit(&mut self) -> f64 {
        dexflow_kinematics::rng::unit(&mut self.0)
    }
    fn target(&mut self, l: &Limits) -> Vec<f64> {
        (0..l.dofs())
            .map(|j| l.lower[j] + (l.upper[j] - l.lower[j]) * (0.05 + 0.9 * self.unit()))
            .collect()
    }
}

#[derive(Default, Debug)]
struct Violations {
    cycles: usize,
    position: usize,
    velocity: usize,
    acceleration: usize,
    jerk: usize,
}

impl Violations {
    fn assert_none(&self) {
        let v = self;
        assert_eq!(
            (v.position, v.velocity, v.acceleration, v.jerk),
            (0, 0, 0, 0),
            "{v:?}"
        );
    }
}

/// Runs cycles of `step` until it reports Arrived or `max` cycles, checking the limits at each.
fn run(
    m: &mut JointMotion,
    max: usize,
    v: &mut Violations,
    mut step: impl FnMut(&mut JointMotion) -> Result<Progress, MotionError>,
) -> Option<usize> {
    let l = m.limits().clone();
    let tol = 1e-6;
    for cycle in 1..=max {
        let before = m.state().acceleration.clone();
        let p = step(m).expect("a cycle");
        let s = m.state();
        v.cycles += 1;
        for j in 0..l.dofs() {
            let x = s.position[j];
            v.position += usize::from(x < l.lower[j] - 1e-9 || x > l.upper[j] + 1e-9);
            v.velocity += usize::from(s.velocity[j].abs() > l.velocity[j] * (1.0 + tol));
            v.acceleration +=
                usize::from(s.acceleration[j].abs() > l.acceleration[j] * (1.0 + tol));
            // Jerk is piecewise constant along the trajectory: its mean over a cycle is within it.
            let jerk = (s.acceleration[j] - before[j]) / m.dt();
            v.jerk += usize::from(jerk.abs() > l.jerk[j] * (1.0 + tol));
        }
        if p == Progress::Arrived {
            return Some(cycle);
        }
    }
    None
}

#[test]
fn limits_are_franka_s_and_the_leap_urdf_s() {
    let f = Limits::franka();
    f.validate().unwrap();
    assert_eq!(f.dofs(), 7);
    assert_eq!(f.names[0], "panda_joint1");
    // franka_ros: joint 4 in [-3.0718, -0.0698].
    assert!((f.lower[3] + 3.0718).abs() < 1e-3 && (f.upper[3] + 0.0698).abs() < 1e-3);
    assert_eq!(f.jerk[1], 3750.0);
    let h = Limits::leap(HandSide::Left);
    h.validate().unwrap();
    assert_eq!(h.dofs(), 16);
    assert!(
        h.velocity.iter().all(|v| (*v - 8.48).abs() < 1e-9),
        "{:?}",
        h.velocity
    );
    let s = side();
    assert_eq!(s.dofs(), 23);
    assert!(s.names[7].starts_with("leap_"));
}

#[test]
fn random_targets_are_reached_at_rest_within_every_limit() {
    let mut v = Violations::default();
    let mut arrivals = 0;
    for (dt, targets) in [(0.001, 6), (0.05, 20)] {
        let l = side();
        let mut m = JointMotion::new(l.clone(), dt, &start(&l)).unwrap();
        let mut rng = Rng(0x0c7_0001 + (dt * 1e3) as u64);
        for k in 0..targets {
            let target = rng.target(&l);
            // The slowest joint's rest-to-rest time is well under 10 s.
            let cycles = run(&mut m, (10.0 / dt) as usize, &mut v, |m| m.track(&target));
            assert!(cycles.is_some(), "dt {dt}, target {k} not reached");
            arrivals += 1;
            let s = m.state();
            for j in 0..l.dofs() {
                assert!(
                    (s.position[j] - target[j]).abs() < 1e-7,
                    "dt {dt} target {k} joint {j}: {} against {}",
                    s.position[j],
                    target[j]
                );
                assert!(s.velocity[j].abs() < 1e-7 && s.acceleration[j].abs() < 1e-6);
            }
        }
    }
    println!("{arrivals} targets reached; {v:?}");
    v.assert_none();
}

#[test]
fn a_target_changed_mid_motion_is_followed_within_the_limits() {
    let l = side();
    let dt = 0.05;
    let mut m = JointMotion::new(l.clone(), dt, &start(&l)).unwrap();
    let mut rng = Rng(0x0c7_0002);
    let mut v = Violations::default();
    for _ in 0..30 {
        // A new goal every 4 cycles (as the 20 Hz controller's goals change), moving or not.
        let target = rng.target(&l);
        run(&mut m, 4, &mut v, |m| m.track(&target));
    }
    let last = rng.target(&l);
    assert!(run(&mut m, 400, &mut v, |m| m.track(&last)).is_some());
    println!("{v:?}");
    v.assert_none();
}

#[test]
fn the_stop_comes_to_rest_within_the_limits() {
    let l = side();
    let mut v = Violations::default();
    let mut rng = Rng(0x0c7_0003);
    for dt in [0.001, 0.05] {
        for k in 0..10 {
            let mut m = JointMotion::new(l.clone(), dt, &start(&l)).unwrap();
            // Get moving towards a far target, then stop part-way.
            let target = rng.target(&l);
            let moving = 1 + k * (0.03 / dt) as usize;
            run(&mut m, moving, &mut v, |m| m.track(&target));
            let peak = m
                .state()
                .velocity
                .iter()
                .zip(&l.velocity)
                .map(|(a, b)| a.abs() / b)
                .fold(0.0, f64::max);
            let from = m.state().position.clone();
            // From at most full speed, the slowest stop (LEAP: 8.48 rad/s at 50 rad/s^2) takes
            // under 0.2 s.
            let cycles = run(&mut m, (1.0 / dt) as usize, &mut v, |m| m.stop());
            assert!(
                cycles.is_some(),
                "dt {dt} case {k}: not at rest (peak {peak:.2} of vmax)"
            );
            let s = m.state();
            assert!(
                s.velocity.iter().all(|x| x.abs() < 1e-9),
                "{:?}",
                s.velocity
            );
            // No joint travels farther than v^2 / a + v a / j from where the stop began.
            for j in 0..l.dofs() {
                let (vj, a, jk) = (l.velocity[j], l.acceleration[j], l.jerk[j]);
                let bound = vj * vj / a + vj * a / jk + 1e-9;
                assert!((s.position[j] - from[j]).abs() <= bound, "joint {j}");
            }
        }
    }
    println!("{v:?}");
    v.assert_none();
}

#[test]
fn bad_input_is_refused_naming_the_joint_and_the_state_is_kept() {
    let l = side();
    let mut m = JointMotion::new(l.clone(), 0.05, &start(&l)).unwrap();
    let before = m.state().clone();
    let mut t = start(&l);
    t[9] = f64::NAN;
    let e = m.track(&t).unwrap_err();
    assert!(
        matches!(&e, MotionError::Value { joint, why: "not finite", .. } if joint == "leap_2"),
        "{e}"
    );
    t[9] = 0.0;
    t[3] = 0.5; // panda_joint4 must be negative
    let e = m.track(&t).unwrap_err();
    assert!(
        e.to_string().contains("panda_joint4") && e.to_string().contains("outside"),
        "{e}"
    );
    let e = m.track(&t[..20]).unwrap_err();
    assert_eq!(
        e,
        MotionError::Length {
            what: "the target",
            got: 20,
            dofs: 23
        }
    );
    assert_eq!(m.state(), &before, "a refused target leaves the state");
    let mut bad = l.clone();
    bad.jerk[12] = -1.0;
    let e = JointMotion::new(bad, 0.05, &start(&l)).unwrap_err();
    assert!(
        e.to_string().contains("leap_") && e.to_string().contains("jerk"),
        "{e}"
    );
    let mut outside = start(&l);
    outside[0] = 4.0;
    assert!(JointMotion::new(l.clone(), 0.05, &outside).is_err());
    assert!(JointMotion::new(l, 0.0, &start(&side())).is_err());
}

#[test]
fn a_stop_begun_at_speed_before_a_limit_stays_within_it() {
    let l = side();
    // A LEAP joint moving at full speed towards its upper limit, 5 mrad away: no stop can brake in
    // time (8.48 rad/s needs about 0.7 rad at 50 rad/s^2), so the joint is held at the limit.
    let j = 7 + 3;
    let mut q = start(&l);
    q[j] = l.upper[j] - 0.005;
    let mut v = vec![0.0; l.dofs()];
    v[j] = l.velocity[j];
    let mut m = JointMotion::new(l.clone(), 0.05, &start(&l)).unwrap();
    m.set_state(&q, &v, &vec![0.0; l.dofs()]).unwrap();
    for cycle in 0..40 {
        m.stop().unwrap();
        let s = m.state();
        for k in 0..l.dofs() {
            assert!(
                s.position[k] >= l.lower[k] && s.position[k] <= l.upper[k],
                "cycle {cycle}: joint {k} at {} outside [{}, {}]",
                s.position[k],
                l.lower[k],
                l.upper[k]
            );
        }
    }
    let s = m.state();
    assert_eq!(s.position[j], l.upper[j]);
    assert!(s.velocity.iter().all(|x| x.abs() < 1e-9));
}
