//! The LEAP fingertip IK: independent and streamed reachable targets, hard joint limits for
//! unreachable targets, NaN / infinite targets and seeds, self-collision between fingers (and what
//! the COLLISION flag means), the motion bound of `solve_within`, determinism, and left/right
//! symmetry.
//!
//! Reachable targets are the fingertips of joint vectors sampled within the limits and kept only
//! with a clearance of `min_distance + 1` mm between the finger capsules, so they can be reached
//! without the collision constraints getting in the way. Every test prints the figures it bounds.
//!
//! Three tests are ignored because they fail on real bugs of `hand_ik.rs` (each `ignore` reason
//! says which); run them with `cargo test -p dexflow-kinematics --test hand_ik -- --ignored`.
//! No test asserts a duration.

use dexflow_kinematics::alloc_count::{CountingAllocator, allocations};
use dexflow_kinematics::hand_ik::{HandIk, HandIkConfig, HandSolution, N, UNREACHED_MM, flags};
use dexflow_kinematics::robots::{FINGER_JOINTS, HandSide, LEFT_REVERSED_JOINTS, LeapHand};
use glam::DVec3;

type Q = [f64; N];
type Targets = [DVec3; 4];

const SIDES: [HandSide; 2] = [HandSide::Right, HandSide::Left];

// ---------------------------------------------------------------------------------------------
// Helpers.

/// splitmix64.
struct Rng(u64);

impl Rng {
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        dexflow_kinematics::rng::unit(&mut self.0)
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + self.unit() * (hi - lo)
    }

    /// Joint values uniform within the limits.
    fn pose(&mut self, ik: &HandIk) -> Q {
        let m = &ik.hand().model;
        std::array::from_fn(|j| self.uniform(m.lower()[j], m.upper()[j]))
    }

    /// A point uniform in the cube of half-width `h` around `c`.
    fn in_cube(&mut self, c: DVec3, h: f64) -> DVec3 {
        c + DVec3::new(
            self.uniform(-h, h),
            self.uniform(-h, h),
            self.uniform(-h, h),
        )
    }

    /// A uniformly distributed unit vector.
    fn direction(&mut self) -> DVec3 {
        loop {
            let v = self.in_cube(DVec3::ZERO, 1.0);
            let l = v.length();
            if l > 0.1 && l <= 1.0 {
                return v / l;
            }
        }
    }
}

fn solver(side: HandSide, config: HandIkConfig) -> HandIk {
    HandIk::new(LeapHand::load(side), config)
}

fn no_collision() -> HandIkConfig {
    HandIkConfig {
        self_collision: false,
        ..HandIkConfig::default()
    }
}

/// A pose uniform within the limits with at least `min_distance + 1` mm between the fingers.
fn clear_pose(ik: &mut HandIk, rng: &mut Rng) -> Q {
    let need = ik.config().min_distance + 1.0;
    for _ in 0..10_000 {
        let q = rng.pose(ik);
        if ik.clearance(&q) >= need {
            return q;
        }
    }
    panic!("no pose with {need} mm clearance in 10000 draws");
}

fn clamped(ik: &HandIk, q: &Q) -> Q {
    let mut c = *q;
    ik.hand().model.clamp(&mut c);
    c
}

/// The `p`-quantile (nearest rank) of `v`, which it sorts.
fn quantile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn max_abs_diff(a: &Q, b: &Q) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Right-hand joint values as left-hand ones (and back): the reversed joints negated.
fn mirror_q(q: &Q) -> Q {
    let mut m = *q;
    for j in LEFT_REVERSED_JOINTS {
        m[j] = -m[j];
    }
    m
}

/// Right-hand targets as left-hand ones (and back): the mirror image in y = 0.
fn mirror_targets(t: &Targets) -> Targets {
    t.map(|p| DVec3::new(p.x, -p.y, p.z))
}

/// Everything a solution holds, bit for bit (NaN errors compare equal to themselves): q, errors,
/// min_distance_mm, iterations, flags.
type Bits = ([u64; N], [u64; 4], u64, u32, u32);

fn bits(s: &HandSolution) -> Bits {
    (
        s.q.map(f64::to_bits),
        s.errors_mm.map(f64::to_bits),
        s.min_distance_mm.to_bits(),
        s.iterations,
        s.flags,
    )
}

/// The invariants every solution has: finite joints within the limits, UNREACHED exactly when a
/// (valid) fingertip is farther than `UNREACHED_MM` from its target, and `min_distance_mm` the
/// clearance at `q` (the doc says infinite beyond the activation distance; the code returns the
/// clearance; either is accepted there).
fn check_invariants(ik: &mut HandIk, s: &HandSolution, what: &str) {
    assert!(
        ik.hand().model.within_limits(&s.q, 0.0),
        "{what}: q outside the limits or not finite: {:?}",
        s.q
    );
    // A solve that seeds a stuck finger again runs half as many again.
    let budget = ik
        .config()
        .max_iterations
        .saturating_add(ik.config().max_iterations.div_ceil(2));
    assert!(
        s.iterations <= budget,
        "{what}: {} iterations",
        s.iterations
    );
    let far = s.errors_mm.iter().any(|e| *e > UNREACHED_MM);
    assert_eq!(
        far,
        s.flags & flags::UNREACHED != 0,
        "{what}: UNREACHED flag disagrees with the errors {:?} (flags {})",
        s.errors_mm,
        s.flags
    );
    let c = ik.clearance(&s.q);
    if c <= ik.config().activation_distance {
        assert_eq!(s.min_distance_mm, c, "{what}: min_distance_mm");
    } else {
        assert!(
            s.min_distance_mm >= ik.config().activation_distance,
            "{what}: min_distance_mm {} but the clearance is {c}",
            s.min_distance_mm
        );
    }
}

// ---------------------------------------------------------------------------------------------
// 1. Independent reachable poses.

#[test]
fn independent_reachable_poses_are_solved() {
    // Measured (300 poses per hand): median 9.2e-5 / 9.3e-5 mm (right / left), p99 9.4e-3 /
    // 3.0e-3 mm, max 0.71 / 0.028 mm, no flag, closest fingers 1.0000 / 0.9996 mm, mean QP
    // iterations 0.15 / 0.07 (the per-finger Gauss-Newton seeds already sit on the targets).
    // Other sample seeds gave p99 up to 1.6e-2 mm and max up to 0.94 mm.
    const POSES: usize = 300;
    const MEDIAN_MM: f64 = 0.01;
    const P99_MM: f64 = 0.1;
    for (side, seed) in SIDES.into_iter().zip([0x1d_2024u64, 0x1d_2025]) {
        let mut ik = solver(side, HandIkConfig::default());
        let min_distance = ik.config().min_distance;
        let mut rng = Rng(seed);
        let mut errors = Vec::with_capacity(4 * POSES);
        let (mut iterations, mut closest) = (0, f64::INFINITY);
        for k in 0..POSES {
            let q = clear_pose(&mut ik, &mut rng);
            let targets = ik.tips(&q);
            let s = ik.solve_independent(&targets, 6);
            let what = format!("{side:?} pose {k}");
            check_invariants(&mut ik, &s, &what);
            assert_eq!(s.flags, 0, "{what}: flags of a reachable pose: {s:?}");
            assert!(
                s.min_distance_mm >= min_distance - 0.05,
                "{what}: fingers {} mm apart",
                s.min_distance_mm
            );
            errors.extend(s.errors_mm);
            iterations += s.iterations;
            closest = closest.min(s.min_distance_mm);
        }
        let median = quantile(&mut errors, 0.5);
        let p90 = quantile(&mut errors, 0.9);
        let p99 = quantile(&mut errors, 0.99);
        let max = quantile(&mut errors, 1.0);
        println!(
            "{side:?}: fingertip error median {median:.2e} p90 {p90:.2e} p99 {p99:.2e} max \
             {max:.2e} mm; mean QP iterations {:.2}; closest fingers {closest:.4} mm",
            iterations as f64 / POSES as f64
        );
        assert!(median < MEDIAN_MM, "{side:?}: median error {median} mm");
        assert!(p99 < P99_MM, "{side:?}: p99 error {p99} mm");
    }
}

// ---------------------------------------------------------------------------------------------
// 2. A smooth stream.

/// One step of a random walk within the limits: ~0.03 rad per joint (uniform in +-0.03), steps
/// that bring the fingers closer than `min_distance + 1` mm drawn again.
fn walk(ik: &mut HandIk, rng: &mut Rng, q: &Q) -> Q {
    let need = ik.config().min_distance + 1.0;
    for _ in 0..1000 {
        let mut n: Q = std::array::from_fn(|j| q[j] + rng.uniform(-0.03, 0.03));
        ik.hand().model.clamp(&mut n);
        if ik.clearance(&n) >= need {
            return n;
        }
    }
    panic!("the walk is stuck at {q:?}");
}

/// Streams `steps` targets, each solve seeded with the previous answer, and checks every answer;
/// `follow` walks from the previous answer instead of the previous true pose. Returns all the
/// fingertip errors and the QP iterations of every solve.
fn stream(side: HandSide, seed: u64, steps: usize, follow: bool) -> (Vec<f64>, Vec<u32>) {
    let mut ik = solver(side, HandIkConfig::default());
    let min_distance = ik.config().min_distance;
    let mut rng = Rng(seed);
    let mut truth = ik.hand().rest;
    let mut previous = truth;
    let mut errors = Vec::with_capacity(4 * steps);
    let mut iterations = Vec::with_capacity(steps);
    let (mut most, mut closest) = (0, f64::INFINITY);
    for step in 0..steps {
        truth = walk(&mut ik, &mut rng, if follow { &previous } else { &truth });
        let targets = ik.tips(&truth);
        let s = ik.solve(&targets, &previous);
        let what = format!("{side:?} stream {seed:#x} step {step}");
        check_invariants(&mut ik, &s, &what);
        assert_eq!(s.flags, 0, "{what}: {s:?}");
        assert!(
            s.min_distance_mm >= min_distance - 0.05,
            "{what}: fingers {} mm apart",
            s.min_distance_mm
        );
        errors.extend(s.errors_mm);
        iterations.push(s.iterations);
        most = most.max(s.iterations);
        closest = closest.min(s.min_distance_mm);
        previous = s.q;
    }
    let mean_iterations = iterations.iter().sum::<u32>() as f64 / steps as f64;
    let (median, p99, max) = (
        quantile(&mut errors, 0.5),
        quantile(&mut errors, 0.99),
        quantile(&mut errors, 1.0),
    );
    println!(
        "{side:?} stream {seed:#x} ({steps} steps, follow {follow}): error median {median:.2e} \
         p99 {p99:.2e} max {max:.3} mm; QP iterations mean {mean_iterations:.2} max {most}; \
         closest fingers {closest:.3} mm"
    );
    (errors, iterations)
}

// Measured for both kinds of stream: median 1.3e-4 to 1.8e-4 mm, max 0.050 mm (the solver stops within
// `error_tolerance`, 0.05 mm), mean 1.9 QP iterations, no flag.
const STREAM_MEDIAN_MM: f64 = 0.01;
const STREAM_MAX_MM: f64 = 0.1;
const STREAM_MEAN_ITERATIONS: f64 = 2.5;

fn check_stream(side: HandSide, (mut errors, iterations): (Vec<f64>, Vec<u32>)) {
    let mean_iterations = iterations.iter().sum::<u32>() as f64 / iterations.len() as f64;
    let median = quantile(&mut errors, 0.5);
    let max = quantile(&mut errors, 1.0);
    assert!(
        median < STREAM_MEDIAN_MM,
        "{side:?}: median error {median} mm"
    );
    assert!(max < STREAM_MAX_MM, "{side:?}: max error {max} mm");
    assert!(
        mean_iterations < STREAM_MEAN_ITERATIONS,
        "{side:?}: mean iterations {mean_iterations}"
    );
}

/// The targets walk from the pose the solver is at, so every target is ~0.03 rad per joint from
/// the seed, on the solver's own IK branch: 1000 steps per hand, nothing may be lost (measured:
/// 60 of 60 such streams of 1000 steps stayed within 0.05 mm).
#[test]
fn smooth_stream_from_the_solution_is_tracked() {
    for (side, seed) in SIDES.into_iter().zip([0x5742_0001u64, 0x5742_0002]) {
        check_stream(side, stream(side, seed, 1000, true));
    }
}

/// The true pose walks on its own. Each finger has one redundant joint (4 joints, 3 fingertip
/// coordinates), so the solver's answer drifts away from the true pose along it, and sooner or
/// later the solver's branch is stopped (joint limit, another finger, a near-singular pose) where
/// the true one goes on; the solve then seeds that finger again (`RESEED_MM`). Measured over 60
/// such walks of 1000 steps (seeds 0x5743_0100 + 0..30 per hand): 14 lose a fingertip by more
/// than 0.1 mm at some frame, the earliest after 233 steps, 12 of them by under 0.5 mm, one by 1.2
/// and one by 7.3 mm (before the re-seeding, 30 lost one, by up to 78 mm). Short walks here: 2 x 200 steps
/// per hand; `streams_a_branch_cannot_follow_are_recovered` runs long ones.
#[test]
fn smooth_stream_of_an_independent_walk_is_tracked() {
    for (side, seeds) in SIDES
        .into_iter()
        .zip([[0x5743_0001u64, 0x5743_0002], [0x5743_0003, 0x5743_0004]])
    {
        for seed in seeds {
            check_stream(side, stream(side, seed, 200, false));
        }
    }
}

/// Five 1000-step walks that, before the stream solve re-seeded a finger stuck on its branch (and
/// before a step shaped by collision rows between fingers that were clear had to lower the cost
/// like any other, which let the SQP cycle between two steps), lost a fingertip by 27 to 78 mm
/// and ran frames of the full 20 QP iterations. Now every frame ends within 0.16 mm, and 99% of
/// the solves need at most 3 QPs (measured; 6 at the 99.9th percentile over 60 such walks).
#[test]
fn streams_a_branch_cannot_follow_are_recovered() {
    let walks = [
        (HandSide::Left, 0x5743_0102u64),
        (HandSide::Left, 0x5743_0106),
        (HandSide::Left, 0x5743_010f),
        (HandSide::Left, 0x5743_011b),
        (HandSide::Right, 0x5743_0103),
    ];
    let mut all = Vec::new();
    for (side, seed) in walks {
        let (mut errors, iterations) = stream(side, seed, 1000, false);
        let max = quantile(&mut errors, 1.0);
        assert!(max < 0.2, "{side:?} walk {seed:#x}: max error {max} mm");
        all.extend(iterations);
    }
    all.sort_unstable();
    let p99 = all[all.len() * 99 / 100];
    println!(
        "QP iterations over {} solves: p99 {p99}, max {}",
        all.len(),
        all[all.len() - 1]
    );
    assert!(p99 <= 5, "p99 of the QP iterations is {p99}");
}

// ---------------------------------------------------------------------------------------------
// 3. Limits are hard.

#[test]
fn unreachable_targets_keep_the_limits() {
    for side in SIDES {
        let mut ik = solver(side, HandIkConfig::default());
        let rest = ik.hand().rest;
        let centre = ik.tips(&rest).iter().sum::<DVec3>() / 4.0;
        let mut rng = Rng(0xfa5_0003);
        let (mut solves, mut unreached, mut collision) = (0, 0, 0);
        for k in 0..120 {
            // 0.5 m from the hand, each fingertip its own way or all the same way; or anywhere
            // in a 0.3 m cube around the hand.
            let targets: Targets = match k % 3 {
                0 => std::array::from_fn(|_| centre + rng.direction() * 0.5),
                1 => [centre + rng.direction() * 0.5; 4],
                _ => std::array::from_fn(|_| rng.in_cube(centre, 0.15)),
            };
            let seed = rng.pose(&ik);
            let solutions = [
                ik.solve(&targets, &seed),
                ik.solve(&targets, &rest),
                ik.solve_independent(&targets, 2),
            ];
            for (n, s) in solutions.iter().enumerate() {
                let what = format!("{side:?} targets {k} solve {n}");
                check_invariants(&mut ik, s, &what);
                assert!(
                    s.errors_mm.iter().all(|e| e.is_finite()),
                    "{what}: {:?}",
                    s.errors_mm
                );
                assert!(s.min_distance_mm.is_finite(), "{what}");
                assert_eq!(
                    s.flags & (flags::INVALID_TARGET | flags::SOLVER_FAILED),
                    0,
                    "{what}: flags {}",
                    s.flags
                );
                if k % 3 != 2 {
                    assert!(
                        s.flags & flags::UNREACHED != 0,
                        "{what}: 0.5 m away, not flagged: {s:?}"
                    );
                }
                solves += 1;
                unreached += usize::from(s.flags & flags::UNREACHED != 0);
                collision += usize::from(s.flags & flags::COLLISION != 0);
            }
        }
        println!("{side:?}: {solves} solves, {unreached} UNREACHED, {collision} COLLISION");
    }
}

// ---------------------------------------------------------------------------------------------
// 4. NaN and infinite targets and seeds.

/// A reachable target set with one finger's target broken, and a seed that differs from the
/// pose by up to 0.1 rad on the other fingers.
fn broken_target_case(ik: &mut HandIk, rng: &mut Rng, finger: usize, k: usize) -> (Targets, Q) {
    let q = clear_pose(ik, rng);
    let mut targets = ik.tips(&q);
    let bad = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][k % 3];
    targets[finger][k % 3] = bad;
    let mut seed = q;
    for (f, joints) in FINGER_JOINTS.iter().enumerate() {
        if f != finger {
            for &j in joints {
                seed[j] += rng.uniform(-0.1, 0.1);
            }
        }
    }
    (targets, clamped(ik, &seed))
}

#[test]
fn invalid_target_is_flagged_and_other_fingers_are_solved() {
    // Measured: the other fingers' errors at most 0.041 / 0.050 mm (right / left): the solver
    // stops within `error_tolerance`, 0.05 mm; hence 0.1 mm.
    for side in SIDES {
        let mut ik = solver(side, HandIkConfig::default());
        let mut rng = Rng(0x7a7_0004);
        let mut worst = 0.0f64;
        for finger in 0..4 {
            for k in 0..6 {
                let (targets, seed) = broken_target_case(&mut ik, &mut rng, finger, k);
                let solutions = [ik.solve(&targets, &seed), ik.solve_independent(&targets, 6)];
                for (n, s) in solutions.iter().enumerate() {
                    let what = format!("{side:?} finger {finger} case {k} solve {n}");
                    check_invariants(&mut ik, s, &what);
                    assert!(s.flags & flags::INVALID_TARGET != 0, "{what}: {s:?}");
                    assert!(s.errors_mm[finger].is_nan(), "{what}: {:?}", s.errors_mm);
                    // The held finger may be in another's way: then that one stops at it.
                    if s.min_distance_mm < ik.config().min_distance + 0.5 {
                        continue;
                    }
                    for f in (0..4).filter(|f| *f != finger) {
                        assert!(s.errors_mm[f] < 0.1, "{what}: {:?}", s.errors_mm);
                        worst = worst.max(s.errors_mm[f]);
                    }
                }
            }
        }
        println!("{side:?}: other fingers' error with an invalid target at most {worst:.4} mm");
        // No valid target at all: nothing to do, the (clear) seed is the answer.
        let seed = clear_pose(&mut ik, &mut rng);
        let s = ik.solve(&[DVec3::NAN; 4], &seed);
        assert_eq!(s.q, seed, "{side:?}: all targets NaN");
        assert!(s.errors_mm.iter().all(|e| e.is_nan()));
        assert_eq!(s.flags, flags::INVALID_TARGET);
        assert_eq!(s.iterations, 0);
    }
}

#[test]
fn invalid_target_finger_keeps_its_seed_joints() {
    // Documented: "A non-finite target keeps that finger's seed joints". Measured: in all 48
    // cases the finger moved, by 0.03 to 0.13 rad (in 2 or 3 iterations; ~0.6 rad when the
    // other fingers need all 20).
    let mut failures = Vec::new();
    for side in SIDES {
        let mut ik = solver(side, HandIkConfig::default());
        let mut rng = Rng(0x7a7_0004);
        for (finger, joints) in FINGER_JOINTS.iter().enumerate() {
            for k in 0..6 {
                let (targets, seed) = broken_target_case(&mut ik, &mut rng, finger, k);
                let s = ik.solve(&targets, &seed);
                let drift = joints
                    .iter()
                    .map(|&j| (s.q[j] - seed[j]).abs())
                    .fold(0.0, f64::max);
                if drift != 0.0 {
                    failures.push(format!(
                        "{side:?} finger {finger} case {k}: moved {drift:.4} rad in {} iterations",
                        s.iterations
                    ));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn non_finite_seed_is_the_rest_pose_and_out_of_limit_seed_is_clamped() {
    for side in SIDES {
        let mut ik = solver(side, HandIkConfig::default());
        let rest = ik.hand().rest;
        let (lower, upper) = (
            ik.hand().model.lower().to_vec(),
            ik.hand().model.upper().to_vec(),
        );
        let mut rng = Rng(0x5eed_0004);
        for k in 0..20 {
            let q = clear_pose(&mut ik, &mut rng);
            let targets = ik.tips(&q);
            let from_rest = ik.solve(&targets, &rest);
            let mut bad = rng.pose(&ik);
            bad[k % N] = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][k % 3];
            let s = ik.solve(&targets, &bad);
            assert_eq!(
                bits(&s),
                bits(&from_rest),
                "{side:?} case {k}: seed {bad:?}"
            );
            // Up to 1 rad outside the limits on every joint.
            let outside: Q = std::array::from_fn(|j| {
                if rng.unit() < 0.5 {
                    lower[j] - rng.uniform(0.0, 1.0)
                } else {
                    upper[j] + rng.uniform(0.0, 1.0)
                }
            });
            let s = ik.solve(&targets, &outside);
            let c = ik.solve(&targets, &clamped(&ik, &outside));
            check_invariants(&mut ik, &s, &format!("{side:?} case {k} outside"));
            assert_eq!(bits(&s), bits(&c), "{side:?} case {k}: outside seed");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 5. Self-collision.

/// Distance the solver may end below `min_distance`: it stops once the closest pair is within
/// 1e-3 mm of it, and the last linearised step leaves a residual of the same order (measured:
/// 0.9999 mm at worst for min_distance 1 mm). Ten times the solver's own tolerance.
const COLLISION_TOL_MM: f64 = 0.01;

/// Targets from `base` with fingers `a` and `b` sent to the midpoint of their fingertips.
fn same_point(base: &Targets, a: usize, b: usize) -> Targets {
    let mut t = *base;
    let m = (base[a] + base[b]) / 2.0;
    t[a] = m;
    t[b] = m;
    t
}

/// Streams the targets from `from` to `to` over 40 frames (then 10 more at `to`), each solve
/// seeded with the previous answer; returns the closest the fingers came (and that frame's
/// flags) and the last answer.
fn approach(ik: &mut HandIk, from: &Targets, to: &Targets, seed: &Q) -> (f64, u32, HandSolution) {
    let mut q = *seed;
    let (mut closest, mut closest_flags) = (f64::INFINITY, 0);
    let mut last = None;
    for frame in 1..=50 {
        let lam = (frame as f64 / 40.0).min(1.0);
        let t: Targets = std::array::from_fn(|f| from[f].lerp(to[f], lam));
        let s = ik.solve(&t, &q);
        if s.min_distance_mm < closest {
            (closest, closest_flags) = (s.min_distance_mm, s.flags);
        }
        q = s.q;
        last = Some(s);
    }
    (closest, closest_flags, last.expect("50 frames"))
}

#[test]
fn self_collision_keeps_side_by_side_fingers_apart() {
    // Index and middle, middle and ring, index and ring sent to one point from the rest pose,
    // in one solve and streamed over 40 frames. Measured with the constraint: 1.73, 1.03, 1.00 mm
    // in one solve, 1.0000, 1.0000, 0.9999 mm at worst when streamed (both hands alike); without
    // it the fingers end 3.3 to 16.9 mm inside each other.
    for side in SIDES {
        let mut on = solver(side, HandIkConfig::default());
        let mut off = solver(side, no_collision());
        let min_distance = on.config().min_distance;
        let rest = on.hand().rest;
        let base = on.tips(&rest);
        for (a, b) in [(0, 1), (1, 2), (0, 2)] {
            let t = same_point(&base, a, b);
            let what = format!("{side:?} fingers {a} and {b}");
            let once = on.solve(&t, &rest);
            check_invariants(&mut on, &once, &what);
            let (closest, _, streamed) = approach(&mut on, &base, &t, &rest);
            check_invariants(&mut on, &streamed, &what);
            let free = off.solve(&t, &rest);
            let (_, _, free_streamed) = approach(&mut off, &base, &t, &rest);
            let free_clearance = on.clearance(&free.q).max(on.clearance(&free_streamed.q));
            println!(
                "{what}: with the constraint {:.4} mm in one solve, {closest:.4} mm at worst \
                 streamed; without it {free_clearance:.3} mm at best",
                once.min_distance_mm
            );
            for d in [once.min_distance_mm, closest, on.clearance(&streamed.q)] {
                assert!(d >= min_distance - COLLISION_TOL_MM, "{what}: {d} mm");
            }
            // The constraint is what kept them apart.
            assert!(
                free_clearance < min_distance - 2.0,
                "{what}: without the constraint {free_clearance} mm"
            );
            assert_eq!(
                free.flags & flags::COLLISION,
                0,
                "{what}: COLLISION without collision constraints"
            );
        }
    }
}

#[test]
fn self_collision_holds_for_swapped_and_random_targets() {
    // The other scenarios: swapped targets, the thumb against the index, and random
    // configurations, in one solve, streamed, and independently. Before steps were checked
    // against the real clearance, 51 of 132 cases ended (or passed) below min_distance, down to
    // -15.2 mm, mostly unflagged. Now a few end a fraction of a millimetre under it, flagged.
    let mut failures = Vec::new();
    let mut cases = 0;
    let mut flagged = 0;
    for side in SIDES {
        let mut on = solver(side, HandIkConfig::default());
        let min_distance = on.config().min_distance;
        let rest = on.hand().rest;
        let base = on.tips(&rest);
        let mut scenarios: Vec<(String, Targets, Targets, Q)> = Vec::new();
        for (a, b) in [(0, 1), (1, 2), (0, 2)] {
            let mut t = base;
            t.swap(a, b);
            scenarios.push((format!("rest, {a}<->{b} swapped"), base, t, rest));
        }
        scenarios.push((
            "rest, 0 and 3 together".into(),
            base,
            same_point(&base, 0, 3),
            rest,
        ));
        let mut rng = Rng(0xc011_0005);
        for k in 0..18 {
            let q = clear_pose(&mut on, &mut rng);
            let from = on.tips(&q);
            let (a, b) = [(0, 1), (1, 2), (0, 2)][k % 3];
            let to = if k % 2 == 0 {
                same_point(&from, a, b)
            } else {
                let mut t = from;
                t.swap(a, b);
                t
            };
            scenarios.push((format!("random pose {k}, fingers {a} and {b}"), from, to, q));
        }
        for (name, from, to, seed) in &scenarios {
            let once = on.solve(to, seed);
            let (closest, closest_flags, _) = approach(&mut on, from, to, seed);
            let independent = on.solve_independent(to, 6);
            for (how, d, fl) in [
                ("one solve", once.min_distance_mm, once.flags),
                ("streamed (worst frame)", closest, closest_flags),
                (
                    "solve_independent",
                    independent.min_distance_mm,
                    independent.flags,
                ),
            ] {
                cases += 1;
                // Below the minimum only a little, and then flagged.
                if d < min_distance - COLLISION_TOL_MM
                    && (fl & flags::COLLISION == 0 || d < min_distance - 0.5)
                {
                    failures.push(format!("{side:?} {name}, {how}: {d:.3} mm, flags {fl}"));
                }
                if d < min_distance - COLLISION_TOL_MM {
                    flagged += 1;
                }
            }
        }
    }
    println!("{flagged} of {cases} cases end (flagged) within 0.5 mm under min_distance");
    assert!(
        failures.is_empty(),
        "{} of {cases} cases below min_distance unflagged or by more than 0.5 mm:\n{}",
        failures.len(),
        failures.join("\n")
    );
    assert!(
        flagged * 10 <= cases,
        "{flagged} of {cases} cases under min_distance"
    );
}

#[test]
fn collision_flag_means_a_slack_was_needed() {
    // COLLISION is set when an accepted QP step needed a collision slack: when the fingers are
    // closer than min_distance and the (linearised) constraint cannot be met within the box. With
    // max_delta = 0 the box is the seed itself, so a seed inside another finger needs the slack
    // (and stays where it is); with max_delta 1e-3 rad the 10+ mm overlap cannot be undone.
    for side in SIDES {
        let mut on = solver(side, HandIkConfig::default());
        let mut off = solver(side, no_collision());
        let min_distance = on.config().min_distance;
        let rest = on.hand().rest;
        let t = same_point(&on.tips(&rest), 0, 1);
        let inside = off.solve(&t, &rest).q;
        let overlap = on.clearance(&inside);
        assert!(
            overlap < -5.0,
            "{side:?}: the colliding seed is {overlap} mm apart"
        );

        let frozen = on.solve_within(&t, &inside, 0.0);
        assert_eq!(frozen.q, inside, "{side:?}: max_delta 0");
        assert_eq!(frozen.min_distance_mm, overlap);
        assert!(frozen.flags & flags::COLLISION != 0, "{side:?}: {frozen:?}");

        let slow = on.solve_within(&t, &inside, 1e-3);
        assert!(slow.flags & flags::COLLISION != 0, "{side:?}: {slow:?}");
        assert!(slow.min_distance_mm < min_distance, "{side:?}: {slow:?}");

        // Given room, the fingers are pushed apart again.
        let free = on.solve(&t, &inside);
        println!(
            "{side:?}: seed {overlap:.3} mm apart; max_delta 0 -> flags {}, 1e-3 rad -> {:.3} mm \
             flags {}, free -> {:.4} mm flags {}",
            frozen.flags, slow.min_distance_mm, slow.flags, free.min_distance_mm, free.flags
        );
        assert!(
            free.min_distance_mm >= min_distance - COLLISION_TOL_MM,
            "{free:?}"
        );

        // Without the collision constraints there is no slack to need.
        for max_delta in [0.0, 1e-3, f64::INFINITY] {
            let s = off.solve_within(&t, &inside, max_delta);
            assert_eq!(s.flags & flags::COLLISION, 0, "{side:?} {max_delta}: {s:?}");
        }
        // A clear seed whose fingertips are the targets needs nothing at all.
        let at_rest = on.tips(&rest);
        let s = on.solve_within(&at_rest, &rest, 0.0);
        assert_eq!((s.flags, s.iterations, s.q), (0, 0, rest), "{side:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// 6. solve_within.

#[test]
fn solve_within_honours_its_bound() {
    // The box is computed as max(lower, seed - max_delta): the rounding of seed - max_delta may
    // exceed max_delta by an ulp of the seed, hence the 1e-12 rad.
    for side in SIDES {
        let mut ik = solver(side, HandIkConfig::default());
        let (lower, upper) = (
            ik.hand().model.lower().to_vec(),
            ik.hand().model.upper().to_vec(),
        );
        let rest = ik.hand().rest;
        let centre = ik.tips(&rest).iter().sum::<DVec3>() / 4.0;
        let mut rng = Rng(0xb0_0006);
        let mut largest_ratio = 0.0f64;
        for k in 0..150 {
            // Seeds up to 0.5 rad outside the limits; reachable or random targets.
            let seed: Q = std::array::from_fn(|j| rng.uniform(lower[j] - 0.5, upper[j] + 0.5));
            let start = clamped(&ik, &seed);
            let targets = if k % 3 == 2 {
                std::array::from_fn(|_| rng.in_cube(centre, 0.15))
            } else {
                let q = clear_pose(&mut ik, &mut rng);
                ik.tips(&q)
            };
            let max_delta = match k % 5 {
                0 => 0.0,
                1 => 1e-3,
                _ => rng.uniform(0.0, 0.3),
            };
            let s = ik.solve_within(&targets, &seed, max_delta);
            let what = format!("{side:?} case {k} max_delta {max_delta}");
            check_invariants(&mut ik, &s, &what);
            let moved = max_abs_diff(&s.q, &start);
            assert!(moved <= max_delta + 1e-12, "{what}: moved {moved}");
            if max_delta > 0.0 {
                largest_ratio = largest_ratio.max(moved / max_delta);
            } else {
                assert_eq!(s.q, start, "{what}");
            }
            // A negative bound is no motion; NaN is no bound; a bound wider than the limits is
            // the same as none.
            if k % 10 == 0 {
                assert_eq!(ik.solve_within(&targets, &seed, -1.0).q, start, "{what}");
                let unbounded = bits(&ik.solve(&targets, &seed));
                assert_eq!(bits(&ik.solve_within(&targets, &seed, f64::NAN)), unbounded);
                assert_eq!(bits(&ik.solve_within(&targets, &seed, 10.0)), unbounded);
            }
        }
        println!("{side:?}: largest motion / max_delta {largest_ratio:.6}");
        // The bound is used, not merely respected: some answers move by the whole bound.
        assert!(largest_ratio > 0.999, "{side:?}: {largest_ratio}");
    }
}

// ---------------------------------------------------------------------------------------------
// 7. Determinism.

enum Call {
    Solve(Targets, Q),
    Within(Targets, Q, f64),
    Independent(Targets, u32),
}

fn run(ik: &mut HandIk, calls: &[Call]) -> Vec<Bits> {
    calls
        .iter()
        .map(|c| {
            bits(&match c {
                Call::Solve(t, s) => ik.solve(t, s),
                Call::Within(t, s, d) => ik.solve_within(t, s, *d),
                Call::Independent(t, n) => ik.solve_independent(t, *n),
            })
        })
        .collect()
}

#[test]
fn solves_are_deterministic() {
    for side in SIDES {
        let mut a = solver(side, HandIkConfig::default());
        let mut rng = Rng(0xde7_0007);
        let rest = a.hand().rest;
        let base = a.tips(&rest);
        let centre = base.iter().sum::<DVec3>() / 4.0;
        let mut calls = Vec::new();
        for k in 0..12 {
            let q = clear_pose(&mut a, &mut rng);
            let seed = rng.pose(&a);
            let mut t = a.tips(&q);
            calls.push(Call::Independent(t, 6));
            calls.push(Call::Solve(t, seed));
            calls.push(Call::Within(t, seed, 0.05));
            t[k % 4].y = f64::NAN;
            calls.push(Call::Solve(t, seed));
            let far: Targets = std::array::from_fn(|_| rng.in_cube(centre, 0.15));
            calls.push(Call::Solve(far, seed));
            calls.push(Call::Independent(far, 2));
        }
        calls.push(Call::Solve(same_point(&base, 0, 1), rest));
        calls.push(Call::Independent(same_point(&base, 1, 2), 6));

        let first = run(&mut a, &calls);
        let again = run(&mut a, &calls);
        let mut b = solver(side, HandIkConfig::default());
        let other = run(&mut b, &calls);
        // Each call on its own, in reverse order, on a third instance: no state carries over.
        let mut c = solver(side, HandIkConfig::default());
        let mut reversed: Vec<_> = calls
            .iter()
            .rev()
            .map(|call| run(&mut c, std::slice::from_ref(call)).remove(0))
            .collect();
        reversed.reverse();
        for (i, r) in first.iter().enumerate() {
            assert_eq!(
                *r, again[i],
                "{side:?} call {i}: same instance, second time"
            );
            assert_eq!(*r, other[i], "{side:?} call {i}: another instance");
            assert_eq!(*r, reversed[i], "{side:?} call {i}: reversed order");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 8. Left/right symmetry.

#[test]
fn left_hand_solve_mirrors_the_right() {
    // The kinematics is mirrored bit for bit (the fingertips below are identical); the solver
    // is not quite: the mirrored QP lists each reversed joint's upper and lower bound rows the
    // other way round, and clarabel (tolerances 1e-5) does not round the permuted problem
    // identically. Measured over 2000 cases of this test: the 1592 solves that converge differ
    // by at most 2.5e-9 rad (hence 1e-6 rad); the 408 that run all 20 iterations (mostly targets
    // out of reach) amplify the rounding through the LM iterations, up to 6.6e-6 rad and 5.4e-5
    // mm of fingertip error (hence 1e-4 rad and 0.01 mm; with seeds far from the targets the
    // amplification reached 6.4e-4 rad, which is why those are not used). Iteration counts and
    // flags were the same in every case.
    const NCASES: usize = 300;
    const CONVERGED_RAD: f64 = 1e-6;
    const UNCONVERGED_RAD: f64 = 1e-4;
    const UNCONVERGED_MM: f64 = 0.01;
    let mut right = solver(HandSide::Right, HandIkConfig::default());
    let mut left = solver(HandSide::Left, HandIkConfig::default());
    let max_iterations = right.config().max_iterations;
    assert_eq!(left.hand().rest, mirror_q(&right.hand().rest));
    let rest = right.hand().rest;
    let centre = right.tips(&rest).iter().sum::<DVec3>() / 4.0;
    let mut rng = Rng(0x5e_0008);
    let (mut converged, mut unconverged, mut error_diff) = (Vec::new(), Vec::new(), 0.0f64);
    for k in 0..NCASES {
        // Reachable targets seeded at rest or near their pose; every tenth anywhere in the cube.
        let q = clear_pose(&mut right, &mut rng);
        let targets = if k % 10 == 9 {
            std::array::from_fn(|_| rng.in_cube(centre, 0.15))
        } else {
            let t = right.tips(&q);
            assert_eq!(left.tips(&mirror_q(&q)), mirror_targets(&t), "case {k}: FK");
            t
        };
        let seed = if k % 3 == 0 {
            rest
        } else {
            let near: Q = std::array::from_fn(|j| q[j] + rng.uniform(-0.3, 0.3));
            clamped(&right, &near)
        };
        let r = right.solve(&targets, &seed);
        let l = left.solve(&mirror_targets(&targets), &mirror_q(&seed));
        let d = max_abs_diff(&mirror_q(&r.q), &l.q);
        let e = (0..4)
            .map(|f| (r.errors_mm[f] - l.errors_mm[f]).abs())
            .fold(0.0, f64::max);
        assert_eq!((r.iterations, r.flags), (l.iterations, l.flags), "case {k}");
        let (tol, tol_mm) = if r.iterations < max_iterations {
            converged.push(d);
            (CONVERGED_RAD, CONVERGED_RAD * 100.0)
        } else {
            unconverged.push(d);
            (UNCONVERGED_RAD, UNCONVERGED_MM)
        };
        assert!(d <= tol, "case {k}: {d} rad\nright {r:?}\nleft {l:?}");
        assert!(
            e <= tol_mm,
            "case {k}: errors {:?} {:?}",
            r.errors_mm,
            l.errors_mm
        );
        error_diff = error_diff.max(e);
    }
    for (name, v) in [
        ("converged", &mut converged),
        ("unconverged", &mut unconverged),
    ] {
        let n = v.len();
        if n > 0 {
            println!(
                "{n} {name} mirrored solutions differ by median {:.1e} p99 {:.1e} max {:.1e} rad",
                quantile(v, 0.5),
                quantile(v, 0.99),
                quantile(v, 1.0)
            );
        }
    }
    println!("fingertip errors differ by at most {error_diff:.1e} mm");
    // Most of the cases must be of the kind with the tight bound.
    assert!(
        converged.len() * 4 >= NCASES * 3,
        "{} converged",
        converged.len()
    );
}

#[test]
fn left_hand_solve_independent_mirrors_the_right() {
    // Measured: 31 of 100 cases differ by more than 5e-6 rad, 11 of them by 0.2 to 1.55 rad.
    let mut right = solver(HandSide::Right, HandIkConfig::default());
    let mut left = solver(HandSide::Left, HandIkConfig::default());
    let mut rng = Rng(0x5e_0008);
    let mut failures = Vec::new();
    for k in 0..100 {
        let q = clear_pose(&mut right, &mut rng);
        let t = right.tips(&q);
        let r = right.solve_independent(&t, 6);
        let l = left.solve_independent(&mirror_targets(&t), 6);
        let d = max_abs_diff(&mirror_q(&r.q), &l.q);
        if d > 5e-6 {
            failures.push(format!("case {k}: {d:.3e} rad"));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of 100 differ:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// A solve on the real-time path allocates nothing of dexflow's own once the solver is set up:
/// streamed, bounded, through collisions and with invalid targets. clarabel 0.11 itself makes
/// one or two small allocations per QP solve (its tree of timers is cleared and rebuilt on each
/// call), so the count is held to at most two per iteration the solve reports.
#[test]
fn solving_allocates_nothing_but_clarabels_timers() {
    for side in SIDES {
        let mut ik = solver(side, HandIkConfig::default());
        let mut rng = Rng(0xa110c);
        let q = rng.pose(&ik);
        let reachable = ik.tips(&q);
        let mut together = reachable;
        together[1] = together[0];
        let mut broken = reachable;
        broken[2] = DVec3::NAN;
        let far = [DVec3::new(0.5, 0.5, 0.5); 4];
        let mut last = ik.hand().rest;
        // The counter counts.
        let before = allocations();
        std::hint::black_box(vec![0u8; 16]);
        assert!(allocations() > before);
        let (mut allocated, mut iterations) = (0, 0);
        // Twice over: the first pass also warms the QPs of every collision-row count it meets.
        for pass in 0..2 {
            for targets in [&reachable, &together, &broken, &far, &reachable] {
                for bound in [f64::INFINITY, 0.1] {
                    let before = allocations();
                    let sol = ik.solve_within(targets, &last, bound);
                    if pass == 1 {
                        allocated += allocations() - before;
                        iterations += u64::from(sol.iterations);
                    }
                    last = sol.q;
                }
            }
        }
        println!("{side:?}: {allocated} allocations in {iterations} QP iterations");
        assert!(
            allocated <= 2 * iterations,
            "{side:?}: {allocated} allocations in {iterations} QP iterations"
        );
        assert!(last.iter().all(|v| v.is_finite()));
    }
}
