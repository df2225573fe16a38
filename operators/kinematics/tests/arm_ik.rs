//! The Franka arm IK: forward kinematics checked by hand, independent and streamed targets, the
//! null-space pull, and bad input (out of reach, NaN / infinite targets and seeds, singular poses).
//! No test asserts a duration; `timing_report` (ignored) prints per-solve times.

use std::collections::BTreeMap;

use dexflow_kinematics::Iso;
use dexflow_kinematics::alloc_count::{CountingAllocator, allocations};
use dexflow_kinematics::arm_ik::{
    ARM_DOF, ArmIk, ArmIkConfig, ArmIkError, ArmSolution, ArmStatus, MountOffset,
};
use dexflow_kinematics::robots::{PANDA_READY, Panda};
use glam::{DMat3, DQuat, DVec3};

type Q = [f64; ARM_DOF];

/// The shoulder (joint 2's origin) in the base frame.
const SHOULDER: DVec3 = DVec3::new(0.0, 0.0, 0.333);

struct Rng(u64);

impl Rng {
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        dexflow_kinematics::rng::unit(&mut self.0)
    }

    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + self.unit() * (hi - lo)
    }

    /// Joint values uniform within the limits.
    fn within_limits(&mut self, ik: &ArmIk) -> Q {
        let (lo, hi) = (ik.lower(), ik.upper());
        std::array::from_fn(|j| self.range(lo[j], hi[j]))
    }

    /// A uniformly distributed unit quaternion.
    fn rotation(&mut self) -> DQuat {
        let (u1, u2, u3) = (self.unit(), self.unit(), self.unit());
        let tau = std::f64::consts::TAU;
        DQuat::from_xyzw(
            (1.0 - u1).sqrt() * (tau * u2).sin(),
            (1.0 - u1).sqrt() * (tau * u2).cos(),
            u1.sqrt() * (tau * u3).sin(),
            u1.sqrt() * (tau * u3).cos(),
        )
    }
}

fn arm_ik(config: ArmIkConfig) -> ArmIk {
    ArmIk::new(Panda::load(), config).expect("valid config")
}

fn clamp(ik: &ArmIk, q: Q) -> Q {
    let (lo, hi) = (ik.lower(), ik.upper());
    std::array::from_fn(|j| q[j].clamp(lo[j], hi[j]))
}

fn joint_distance(a: &Q, b: &Q) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn largest_joint_change(a: &Q, b: &Q) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Position and orientation distance between two poses, computed independently of the solver.
fn pose_distance(a: &Iso, b: &Iso) -> (f64, f64) {
    (a.t.distance(b.t), a.r.angle_between(b.r))
}

/// What every answer must satisfy, whatever the input.
fn assert_bounded(ik: &ArmIk, sol: &ArmSolution, context: &str) {
    assert!(
        ik.within_limits(&sol.q),
        "{context}: q {:?} outside the limits or not finite",
        sol.q
    );
    assert_eq!(
        sol.reachable,
        sol.status.is_reachable(),
        "{context}: {sol:?}"
    );
    assert!(
        !sol.position_error.is_nan() && !sol.orientation_error.is_nan(),
        "{context}: {sol:?}"
    );
    assert!(
        sol.min_singular_value.is_finite() && sol.min_singular_value >= 0.0,
        "{context}: {sol:?}"
    );
    assert!(
        sol.iterations <= ik.config().max_iterations * sol.attempts.max(1),
        "{context}: {sol:?}"
    );
}

/// The reported errors match an independent FK check, and are within the convergence tolerances.
fn assert_reached(ik: &ArmIk, sol: &ArmSolution, target: &Iso, context: &str) {
    assert_bounded(ik, sol, context);
    let cfg = ik.config();
    let (dp, dr) = pose_distance(&ik.fk(&sol.q), target);
    assert!(
        dp <= cfg.position_tolerance && dr <= cfg.orientation_tolerance,
        "{context}: FK of the answer is {dp:.2e} m / {dr:.2e} rad from the target; {sol:?}"
    );
    assert!(
        (dp - sol.position_error).abs() < 1e-9 && (dr - sol.orientation_error).abs() < 1e-6,
        "{context}: {sol:?}"
    );
    assert!(sol.reachable, "{context}: {sol:?}");
    assert!(
        matches!(sol.status, ArmStatus::Converged | ArmStatus::Singular),
        "{context}: {sol:?}"
    );
}

/// Within the convergence tolerances.
fn converged(ik: &ArmIk, sol: &ArmSolution) -> bool {
    sol.position_error <= ik.config().position_tolerance
        && sol.orientation_error <= ik.config().orientation_tolerance
}

fn histogram(counts: &[u32]) -> BTreeMap<u32, usize> {
    let mut h = BTreeMap::new();
    for c in counts {
        *h.entry(*c).or_insert(0) += 1;
    }
    h
}

fn mean(counts: &[u32]) -> f64 {
    counts.iter().map(|c| f64::from(*c)).sum::<f64>() / counts.len() as f64
}

#[test]
fn fk_at_zero_matches_the_urdf_by_hand() {
    let ik = arm_ik(ArmIkConfig::default());
    // q = 0 (outside joint 4's range, but FK does not care): the arm points straight up and the
    // flange is folded forward. z: 0.333 + 0.316 + 0.384 - 0.107; x: 0.0825 - 0.0825 + 0.088.
    let flange = ik.fk(&[0.0; ARM_DOF]);
    assert!(
        flange
            .t
            .distance(DVec3::new(0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107))
            < 1e-12,
        "{:?}",
        flange.t
    );
    let r = DMat3::from_quat(flange.r);
    let expected = DMat3::from_diagonal(DVec3::new(1.0, -1.0, -1.0));
    for (got, want) in r.to_cols_array().iter().zip(expected.to_cols_array()) {
        assert!((got - want).abs() < 1e-12, "{r:?}");
    }
}

#[test]
fn fk_at_ready_points_the_flange_down() {
    let ik = arm_ik(ArmIkConfig::default());
    assert_eq!(ik.rest(), PANDA_READY);
    let flange = ik.fk(&PANDA_READY);
    assert!(
        flange.t.distance(DVec3::new(0.3069, 0.0, 0.5903)) < 2e-4,
        "{:?}",
        flange.t
    );
    // The flange's z axis (the tool axis) points down.
    let z = flange.r * DVec3::Z;
    assert!(z.distance(DVec3::NEG_Z) < 1e-9, "{z:?}");
}

#[test]
fn independent_targets_are_reached_with_restarts() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let (lo, hi) = (ik.lower(), ik.upper());
    let rest = ik.rest();
    let mut rng = Rng(1);
    let mut iterations = vec![];
    let mut attempts = vec![];
    let mut missed = 0;
    let n = 300;
    for i in 0..n {
        let mut q = rng.within_limits(&ik);
        // A tenth of the joint values sit exactly on a limit: the answer has to get there without
        // leaving the range.
        for j in 0..ARM_DOF {
            let u = rng.unit();
            if u < 0.05 {
                q[j] = lo[j];
            } else if u < 0.1 {
                q[j] = hi[j];
            }
        }
        let target = ik.fk(&q);
        let sol = ik.solve_with_restarts(&target, &rest, 16);
        let context = format!("target {i} from q {q:?}");
        if converged(&ik, &sol) {
            assert_reached(&ik, &sol, &target, &context);
        } else {
            // Near a singularity the error valley can be long and curved, and a first-order
            // solver crawls along it: such a target ends within the reach tolerances, flagged
            // as not converged, after the iteration budget of every attempt.
            assert_bounded(&ik, &sol, &context);
            assert!(
                sol.reachable && matches!(sol.status, ArmStatus::Approximate | ArmStatus::Singular),
                "{context}: {sol:?}"
            );
            println!("{context}: not converged: {sol:?}");
            missed += 1;
        }
        iterations.push(sol.iterations);
        attempts.push(sol.attempts);
    }
    let first_try = attempts.iter().filter(|a| **a == 1).count();
    println!(
        "independent targets: {} of {n} converged ({missed} within the reach tolerances only); from the rest pose \
         on the first attempt: {first_try}; attempts {:?}; iterations mean {:.1}, max {}",
        n - missed,
        histogram(&attempts),
        mean(&iterations),
        iterations.iter().max().unwrap()
    );
    assert!(missed * 100 <= n, "{missed} of {n} targets not converged");
    // A local solver from one seed misses some (joint limits split the solution set); the restarts
    // are what makes the set complete. Most still converge from the rest pose directly.
    assert!(
        first_try * 10 >= n * 6,
        "only {first_try} of {n} from the rest pose"
    );
}

#[test]
fn a_stream_converges_in_few_iterations_and_moves_smoothly() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let (lo, hi) = (ik.lower(), ik.upper());
    let mut rng = Rng(7);
    let mut walk = ik.rest();
    let mut last = walk;
    let mut iterations = vec![];
    let mut changes = vec![];
    let n = 3000;
    for k in 0..n {
        // A random walk within the limits, up to 0.02 rad per joint per frame (0.4-1.2 rad/s at
        // 20-60 Hz), and the flange pose it gives.
        for j in 0..ARM_DOF {
            walk[j] = (walk[j] + rng.range(-0.02, 0.02)).clamp(lo[j], hi[j]);
        }
        let target = ik.fk(&walk);
        let sol = ik.solve(&target, &last);
        assert_reached(&ik, &sol, &target, &format!("frame {k}"));
        iterations.push(sol.iterations);
        changes.push(largest_joint_change(&sol.q, &last));
        last = sol.q;
    }
    changes.sort_by(f64::total_cmp);
    let p99 = changes[n * 99 / 100];
    println!(
        "stream of {n}: iterations per solve {:?} (mean {:.2}); largest joint change per frame: median {:.4}, \
         p99 {p99:.4}, max {:.4} rad",
        histogram(&iterations),
        mean(&iterations),
        changes[n / 2],
        changes[n - 1]
    );
    assert!(
        mean(&iterations) < 3.0,
        "mean iterations {}",
        mean(&iterations)
    );
    assert!(
        p99 < 0.06,
        "the answer moves {p99} rad in a frame at the 99th percentile"
    );
}

#[test]
fn the_null_space_pulls_toward_rest_without_moving_the_flange() {
    let pull = ArmIkConfig::default();
    assert!(pull.null_space_gain > 0.0);
    let mut with_pull = arm_ik(pull);
    let mut without = arm_ik(ArmIkConfig {
        null_space_gain: 0.0,
        ..pull
    });
    let rest = with_pull.rest();
    let mut rng = Rng(3);
    let (mut d_pull, mut d_free, mut closer) = (0.0, 0.0, 0);
    for i in 0..50 {
        let q = rng.within_limits(&with_pull);
        let target = with_pull.fk(&q);
        let seed = clamp(
            &with_pull,
            std::array::from_fn(|j| q[j] + rng.range(-0.1, 0.1)),
        );
        let a = with_pull.solve(&target, &seed);
        let b = without.solve(&target, &seed);
        assert_reached(
            &with_pull,
            &a,
            &target,
            &format!("target {i} with the pull"),
        );
        assert_reached(&without, &b, &target, &format!("target {i} without"));
        let (da, db) = (joint_distance(&a.q, &rest), joint_distance(&b.q, &rest));
        // Where the pull's steps are all refused (the arm's motion curves away from the task
        // there), the answer is the one without it.
        assert!(
            da <= db + 1e-9,
            "target {i}: {da} from rest with the pull, {db} without"
        );
        d_pull += da;
        d_free += db;
        closer += usize::from(da < db - 1e-3);
    }
    println!(
        "mean joint-space distance to rest: {:.3} with the pull, {:.3} without; closer for {closer} of 50",
        d_pull / 50.0,
        d_free / 50.0
    );
    assert!(
        closer >= 35,
        "closer to rest for only {closer} of 50 targets"
    );

    // Holding a target still: each solve relaxes the posture a little further, and the flange stays.
    let q = [0.9, 0.6, -1.2, -1.5, 1.0, 2.2, -0.4];
    let target = with_pull.fk(&q);
    let mut last = q;
    let mut distance = joint_distance(&q, &rest);
    let start = distance;
    for k in 0..200 {
        let sol = with_pull.solve(&target, &last);
        assert_reached(&with_pull, &sol, &target, &format!("hold {k}"));
        let d = joint_distance(&sol.q, &rest);
        assert!(
            d <= distance + 1e-9,
            "solve {k}: {d} from rest after {distance}"
        );
        distance = d;
        last = sol.q;
    }
    println!("holding a target: distance to rest {start:.3} -> {distance:.3} rad over 200 solves");
    assert!(distance < start - 0.3, "{start} -> {distance}");
}

#[test]
fn out_of_reach_targets_give_the_closest_pose_flagged() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let rest = ik.rest();
    let from = ik.fk(&rest);
    for t in [
        [2.0, 0.0, 0.5],
        [0.0, 2.0, 0.333],
        [-1.5, -1.5, 0.333],
        [0.0, 0.0, 3.0],
        [0.0, 0.0, -2.0],
        [100.0, 50.0, 0.0],
    ] {
        let target = Iso::new(from.r, DVec3::from_array(t));
        let sol = ik.solve(&target, &rest);
        let context = format!("target {t:?}");
        assert_bounded(&ik, &sol, &context);
        assert_eq!(sol.status, ArmStatus::Unreachable, "{context}: {sol:?}");
        assert!(!sol.reachable);
        let reached = ik.fk(&sol.q);
        assert!(
            (reached.t.distance(target.t) - sol.position_error).abs() < 1e-9,
            "{context}: {sol:?}"
        );
        // Closer than it started, and not closer than the arm could possibly be (the links add up
        // to well under 1.1 m from the shoulder).
        assert!(
            sol.position_error < from.t.distance(target.t),
            "{context}: {sol:?}"
        );
        assert!(
            sol.position_error > target.t.distance(SHOULDER) - 1.1,
            "{context}: {sol:?}"
        );
        println!(
            "{context}: error {:.3} m, {:.3} rad; flange {:.3} m from the shoulder; smallest singular value {:.1e}; {} iterations",
            sol.position_error,
            sol.orientation_error,
            reached.t.distance(SHOULDER),
            sol.min_singular_value,
            sol.iterations
        );
    }
    // Straight out at shoulder height the arm stretches toward the target: it ends close to its
    // full reach (about 0.86 m from the shoulder to the flange).
    for t in [[2.0, 0.0, 0.333], [0.0, 2.0, 0.333], [-1.5, 1.5, 0.333]] {
        let target = Iso::new(from.r, DVec3::from_array(t));
        let sol = ik.solve_with_restarts(&target, &rest, 4);
        let reach = target.t.distance(SHOULDER) - sol.position_error;
        println!(
            "target {t:?} with restarts: {reach:.3} m toward it, smallest singular value {:.1e}",
            sol.min_singular_value
        );
        assert!(
            reach > 0.75,
            "target {t:?}: the flange got only {reach} m toward it; {sol:?}"
        );
        assert_eq!(sol.status, ArmStatus::Unreachable);
        // At the closest approach the error is orthogonal to every direction the arm can move in
        // (unless a joint limit holds it): the Jacobian is (nearly) rank deficient there.
        assert!(sol.singular, "target {t:?}: {sol:?}");
    }
}

#[test]
fn invalid_targets_give_back_the_clamped_seed() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let good = ik.fk(&[0.2, 0.3, -0.1, -1.8, 0.1, 2.0, 0.4]);
    let (nan, inf) = (f64::NAN, f64::INFINITY);
    let bad_targets = [
        Iso::new(good.r, DVec3::new(nan, 0.0, 0.5)),
        Iso::new(good.r, DVec3::new(0.3, inf, 0.5)),
        Iso::new(good.r, DVec3::new(0.3, 0.0, -inf)),
        Iso::new(good.r, DVec3::new(2e6, 0.0, 0.5)),
        Iso::new(DQuat::from_xyzw(nan, 0.0, 0.0, 1.0), good.t),
        Iso::new(DQuat::from_xyzw(0.0, inf, 0.0, 1.0), good.t),
        Iso::new(DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0), good.t),
        Iso::new(DQuat::from_xyzw(nan, nan, nan, nan), DVec3::NAN),
    ];
    let inside: Q = [0.5, -0.3, 0.2, -2.0, 0.0, 1.0, 0.3];
    let outside: Q = [4.0, -3.0, 0.0, 0.5, 0.0, -1.0, 10.0];
    let not_finite: Q = [0.0, nan, 0.0, -2.0, 0.0, inf, 0.0];
    let rest = ik.rest();
    for (i, target) in bad_targets.iter().enumerate() {
        for (seed, expected) in [
            (inside, inside),
            (outside, clamp(&ik, outside)),
            (not_finite, rest),
        ] {
            let context = format!("bad target {i}, seed {seed:?}");
            for sol in [
                ik.solve(target, &seed),
                ik.solve_with_restarts(target, &seed, 4),
                ik.solve_wrist(target, &seed),
            ] {
                assert_bounded(&ik, &sol, &context);
                assert_eq!(sol.status, ArmStatus::InvalidTarget, "{context}");
                assert!(!sol.reachable);
                assert_eq!(sol.q, expected, "{context}");
                assert_eq!(sol.iterations, 0);
                assert_eq!(sol.position_error, f64::INFINITY);
            }
        }
    }
}

#[test]
fn a_non_finite_seed_starts_from_rest() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let rest = ik.rest();
    let target = ik.fk(&[-0.4, 0.2, 0.3, -2.2, -0.2, 2.4, 1.0]);
    let from_rest = ik.solve(&target, &rest);
    for seed in [
        [f64::NAN; ARM_DOF],
        [0.0, 0.0, f64::NEG_INFINITY, -1.0, 0.0, 1.0, 0.0],
    ] {
        let sol = ik.solve(&target, &seed);
        assert_eq!(sol, from_rest, "seed {seed:?}");
        assert_reached(&ik, &sol, &target, "NaN seed");
    }
    // A finite seed outside the limits is clamped into them first.
    let outside: Q = [5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0];
    assert_eq!(
        ik.solve(&target, &outside),
        ik.solve(&target, &clamp(&ik, outside))
    );
}

#[test]
fn a_non_unit_quaternion_is_normalised() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let rest = ik.rest();
    let target = ik.fk(&[0.3, -0.5, 0.2, -2.4, 0.3, 1.9, 0.2]);
    let unit = ik.solve(&target, &rest);
    assert_reached(&ik, &unit, &target, "unit");
    for scale in [0.5, 3.0, -1.0] {
        let scaled = Iso::new(target.r * scale, target.t);
        let sol = ik.solve(&scaled, &rest);
        assert_reached(&ik, &sol, &target, &format!("quaternion times {scale}"));
    }
}

/// A pose at the edge of the workspace: the closest approach to a far target, which is where the
/// arm is stretched out (and singular).
fn stretched(ik: &mut ArmIk) -> (Q, Iso) {
    let rest = ik.rest();
    let down = ik.fk(&rest).r;
    let sol = ik.solve_with_restarts(&Iso::new(down, DVec3::new(3.0, 0.0, 0.333)), &rest, 4);
    assert_eq!(sol.status, ArmStatus::Unreachable);
    (sol.q, ik.fk(&sol.q))
}

#[test]
fn singular_and_stretched_poses_stay_bounded_and_are_flagged() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let rest = ik.rest();
    let (q_edge, edge) = stretched(&mut ik);
    println!(
        "stretched pose {q_edge:?}: flange {:.4} m from the shoulder",
        edge.t.distance(SHOULDER)
    );

    // Exactly at the edge: from the rest pose, and seeded at the singular pose itself.
    for (name, seed) in [("rest", rest), ("the stretched pose", q_edge)] {
        let sol = ik.solve_with_restarts(&edge, &seed, 8);
        assert_bounded(&ik, &sol, name);
        let (dp, dr) = pose_distance(&ik.fk(&sol.q), &edge);
        println!(
            "edge target from {name}: {:?}, {dp:.2e} m, {dr:.2e} rad, sigma {:.1e}",
            sol.status, sol.min_singular_value
        );
        assert!(sol.reachable, "from {name}: {sol:?}");
        assert!(
            sol.status == ArmStatus::Singular || !sol.singular,
            "{sol:?}"
        );
    }

    // Just beyond the edge (2 cm further out): flagged out of reach, singular, and still bounded.
    let out = (edge.t - SHOULDER).normalize();
    for seed in [rest, q_edge] {
        let beyond = Iso::new(edge.r, edge.t + out * 0.02);
        let sol = ik.solve_with_restarts(&beyond, &seed, 8);
        assert_bounded(&ik, &sol, "beyond the edge");
        assert_eq!(sol.status, ArmStatus::Unreachable, "{sol:?}");
        assert!(
            sol.position_error > 0.015 && sol.position_error < 0.03,
            "{sol:?}"
        );
        println!(
            "beyond the edge: {:.4} m, {:.4} rad, sigma {:.1e}",
            sol.position_error, sol.orientation_error, sol.min_singular_value
        );
        assert!(sol.singular, "{sol:?}");
    }

    // From a singular seed (the arm straight up, joint 4 at its upper limit, wrist folded: four
    // parallel axes) to targets around it and one that needs the stretched arm.
    let upright = clamp(&ik, [0.0; ARM_DOF]);
    let mut rng = Rng(11);
    for i in 0..20 {
        let q = clamp(
            &ik,
            std::array::from_fn(|j| upright[j] + rng.range(-0.3, 0.3)),
        );
        let target = ik.fk(&q);
        let sol = ik.solve_with_restarts(&target, &upright, 8);
        assert_reached(
            &ik,
            &sol,
            &target,
            &format!("near the upright pose, target {i}"),
        );
    }
    let upright_target = ik.fk(&upright);
    let sol = ik.solve(&upright_target, &upright);
    assert_reached(&ik, &sol, &upright_target, "seeded at the upright pose");
    let sol = ik.solve(&edge, &upright);
    assert_bounded(&ik, &sol, "edge from the upright pose");
}

#[test]
fn no_input_ever_leaves_the_limits() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let mut rng = Rng(5);
    let mut statuses = BTreeMap::new();
    for i in 0..600 {
        // Targets anywhere in a 4 m box (most out of reach), any orientation, non-unit quaternions
        // now and then; seeds in, out of, and far out of the limits.
        let t = DVec3::new(
            rng.range(-2.0, 2.0),
            rng.range(-2.0, 2.0),
            rng.range(-1.5, 2.5),
        );
        let r = rng.rotation() * if i % 7 == 0 { rng.range(0.1, 5.0) } else { 1.0 };
        let target = Iso::new(r, t);
        let spread = [0.0, 1.0, 10.0, 1e9][i % 4];
        let seed: Q = std::array::from_fn(|j| {
            let v = rng.within_limits(&ik)[j];
            v + rng.range(-spread, spread)
        });
        let sol = if i % 3 == 0 {
            ik.solve_with_restarts(&target, &seed, 3)
        } else {
            ik.solve(&target, &seed)
        };
        let context = format!("target {t:?} {r:?} seed {seed:?}");
        assert_bounded(&ik, &sol, &context);
        assert!(
            sol.position_error.is_finite() && sol.orientation_error.is_finite(),
            "{context}: {sol:?}"
        );
        let (dp, dr) = pose_distance(&ik.fk(&sol.q), &Iso::new(r.normalize(), t));
        assert!(
            (dp - sol.position_error).abs() < 1e-9 && (dr - sol.orientation_error).abs() < 1e-6,
            "{context}: {sol:?}"
        );
        *statuses.entry(format!("{:?}", sol.status)).or_insert(0) += 1;
    }
    println!("600 arbitrary targets: {statuses:?}");
}

#[test]
fn answers_are_deterministic() {
    let mut a = arm_ik(ArmIkConfig::default());
    let mut b = arm_ik(ArmIkConfig::default());
    let rest = a.rest();
    let mut rng = Rng(9);
    for _ in 0..20 {
        let target = Iso::new(
            rng.rotation(),
            DVec3::new(
                rng.range(-0.8, 0.8),
                rng.range(-0.8, 0.8),
                rng.range(0.0, 1.2),
            ),
        );
        let first = a.solve_with_restarts(&target, &rest, 6);
        assert_eq!(first, a.solve_with_restarts(&target, &rest, 6));
        assert_eq!(first, b.solve_with_restarts(&target, &rest, 6));
    }
    assert_eq!(a.restart_seed(3), b.restart_seed(3));
    assert!(a.within_limits(&a.restart_seed(1)));
}

#[test]
fn the_wrist_target_goes_through_the_mount_offset() {
    let mount = MountOffset {
        xyz: [0.0, 0.02, 0.11],
        rpy: [0.0, 0.0, -std::f64::consts::FRAC_PI_4],
    };
    let mut ik = arm_ik(ArmIkConfig {
        mount,
        ..Default::default()
    });
    let m = ik.mount();
    assert!(m.t.distance(DVec3::new(0.0, 0.02, 0.11)) < 1e-15);
    assert!(m.r.angle_between(DQuat::from_rotation_z(-std::f64::consts::FRAC_PI_4)) < 1e-12);
    let rest = ik.rest();
    let q = [0.4, 0.1, -0.3, -2.0, 0.5, 2.1, -0.6];
    let wrist = ik.fk_wrist(&q);
    assert!(pose_distance(&wrist, &ik.fk(&q).mul(&m)).0 < 1e-15);
    // The wrist sits 11 cm out along the flange's z axis (and 2 cm along its y).
    let flange = ik.fk(&q);
    assert!(wrist.t.distance(flange.point(DVec3::new(0.0, 0.02, 0.11))) < 1e-12);
    let sol = ik.solve_wrist_with_restarts(&wrist, &rest, 8);
    assert_reached(&ik, &sol, &ik.flange_target(&wrist), "wrist target");
    let (dp, dr) = pose_distance(&ik.fk_wrist(&sol.q), &wrist);
    assert!(dp < 2e-4 && dr < 1e-3, "{dp} {dr}");
    let stream = ik.solve_wrist(&wrist, &sol.q);
    assert_reached(
        &ik,
        &stream,
        &ik.flange_target(&wrist),
        "wrist target, warm",
    );
}

#[test]
fn config_defaults_unknown_fields_and_validation() {
    use serde::Deserialize;
    use serde::de::value::{Error, MapDeserializer};

    let from_pairs = |pairs: Vec<(&'static str, f64)>| {
        ArmIkConfig::deserialize(MapDeserializer::<_, Error>::new(pairs.into_iter()))
    };
    assert_eq!(from_pairs(vec![]).unwrap(), ArmIkConfig::default());
    let some = from_pairs(vec![("damping", 0.05), ("null_space_gain", 0.0)]).unwrap();
    assert_eq!(
        some,
        ArmIkConfig {
            damping: 0.05,
            null_space_gain: 0.0,
            ..Default::default()
        }
    );
    let err = from_pairs(vec![("dampnig", 0.05)]).unwrap_err().to_string();
    assert!(
        err.contains("unknown field `dampnig`") && err.contains("damping"),
        "{err}"
    );

    ArmIkConfig::default().validate().unwrap();
    for (config, field) in [
        (
            ArmIkConfig {
                position_tolerance: 0.0,
                ..Default::default()
            },
            "position_tolerance",
        ),
        (
            ArmIkConfig {
                damping: f64::NAN,
                ..Default::default()
            },
            "damping",
        ),
        (
            ArmIkConfig {
                max_step: -1.0,
                ..Default::default()
            },
            "max_step",
        ),
        (
            ArmIkConfig {
                null_space_gain: 1.5,
                ..Default::default()
            },
            "null_space_gain",
        ),
        (
            ArmIkConfig {
                reach_position_tolerance: 1e-6,
                ..Default::default()
            },
            "reach_position_tolerance",
        ),
        (
            ArmIkConfig {
                singular_threshold: f64::INFINITY,
                ..Default::default()
            },
            "singular_threshold",
        ),
        (
            ArmIkConfig {
                mount: MountOffset {
                    xyz: [0.0, f64::NAN, 0.0],
                    rpy: [0.0; 3],
                },
                ..Default::default()
            },
            "mount",
        ),
    ] {
        match ArmIk::new(Panda::load(), config) {
            Err(ArmIkError::BadConfig { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
    }
    let message = ArmIkConfig {
        damping: -2.0,
        ..Default::default()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(
        message.contains("`damping` = -2") && message.contains("> 0"),
        "{message}"
    );
}

#[test]
fn the_rest_pose_is_clamped_and_must_be_finite() {
    let mut ik = arm_ik(ArmIkConfig::default());
    assert_eq!(
        ik.set_rest([0.0, 0.0, f64::NAN, -1.0, 0.0, 1.0, 0.0]),
        Err(ArmIkError::BadRest { joint: 2 })
    );
    assert_eq!(ik.rest(), PANDA_READY);
    ik.set_rest([0.0; ARM_DOF]).unwrap();
    assert_eq!(ik.rest(), clamp(&ik, [0.0; ARM_DOF]));
    assert!(ik.within_limits(&ik.rest()));
}

#[test]
fn a_model_without_seven_joints_is_refused() {
    let mut panda = Panda::load();
    panda.model =
        dexflow_kinematics::robots::LeapHand::load(dexflow_kinematics::robots::HandSide::Right)
            .model;
    panda.flange = 0;
    match ArmIk::new(panda, ArmIkConfig::default()) {
        Err(ArmIkError::WrongDof { dof: 16, .. }) => {}
        other => panic!("{other:?}"),
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn solving_allocates_nothing() {
    let mut ik = arm_ik(ArmIkConfig::default());
    let rest = ik.rest();
    let q = [0.2, -0.4, 0.3, -2.1, 0.4, 2.0, -0.3];
    let targets = [
        ik.fk(&q),
        Iso::new(DQuat::IDENTITY, DVec3::new(2.0, 0.5, 0.4)),
        Iso::new(DQuat::IDENTITY, DVec3::NAN),
        ik.fk(&clamp(&ik, [0.0; ARM_DOF])),
    ];
    // The counter sees allocations.
    let before = allocations();
    std::hint::black_box(vec![0u8; 16]);
    assert!(allocations() > before);

    let before = allocations();
    let mut last = rest;
    for target in &targets {
        let streamed = ik.solve(target, &last);
        let restarted = ik.solve_with_restarts(target, &streamed.q, 4);
        let wrist = ik.solve_wrist(target, &restarted.q);
        last = ik.solve(target, &[f64::NAN; ARM_DOF]).q;
        assert!(ik.within_limits(&wrist.q));
    }
    let flange = ik.fk(&last);
    let after = allocations();
    assert_eq!(
        after - before,
        0,
        "{} allocations while solving",
        after - before
    );
    assert!(flange.t.is_finite());
}

/// Per-solve times, printed (never asserted): `cargo test --release -p dexflow-kinematics --test
/// arm_ik timing_report -- --ignored --nocapture`.
#[test]
#[ignore = "prints timings; run in release"]
fn timing_report() {
    use std::time::Instant;
    let mut ik = arm_ik(ArmIkConfig::default());
    let (lo, hi) = (ik.lower(), ik.upper());
    let rest = ik.rest();
    let mut rng = Rng(21);

    // Stream: targets precomputed, so only the solves are timed.
    let n = 20_000;
    let mut walk = rest;
    let targets: Vec<Iso> = (0..n)
        .map(|_| {
            for j in 0..ARM_DOF {
                walk[j] = (walk[j] + rng.range(-0.02, 0.02)).clamp(lo[j], hi[j]);
            }
            ik.fk(&walk)
        })
        .collect();
    let mut last = rest;
    let mut iterations = 0u64;
    let start = Instant::now();
    for target in &targets {
        let sol = ik.solve(target, &last);
        iterations += u64::from(sol.iterations);
        last = sol.q;
    }
    let per = start.elapsed() / n as u32;
    println!(
        "stream: {per:?} per solve, {:.2} iterations per solve",
        iterations as f64 / n as f64
    );

    // Independent targets with restarts, from rest.
    let m = 2000;
    let targets: Vec<Iso> = (0..m).map(|_| ik.fk(&rng.within_limits(&ik))).collect();
    let mut iterations = 0u64;
    let start = Instant::now();
    for target in &targets {
        iterations += u64::from(ik.solve_with_restarts(target, &rest, 16).iterations);
    }
    let per = start.elapsed() / m as u32;
    println!(
        "independent with restarts: {per:?} per target, {:.1} iterations per target",
        iterations as f64 / m as f64
    );

    // Out of reach, streamed: a target circling 1.2 m from the base.
    let down = ik.fk(&rest).r;
    let mut last = rest;
    let k = 2000;
    let targets: Vec<Iso> = (0..k)
        .map(|i| {
            let a = i as f64 * 0.005;
            Iso::new(down, DVec3::new(1.2 * a.cos(), 1.2 * a.sin(), 0.5))
        })
        .collect();
    let mut iterations = 0u64;
    let start = Instant::now();
    for target in &targets {
        let sol = ik.solve(target, &last);
        iterations += u64::from(sol.iterations);
        last = sol.q;
    }
    let per = start.elapsed() / k as u32;
    println!(
        "out of reach, streamed: {per:?} per solve, {:.1} iterations per solve",
        iterations as f64 / k as f64
    );
}
