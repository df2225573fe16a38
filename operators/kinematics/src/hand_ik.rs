//! Fingertip IK for the LEAP hand: all four fingertips solved together as a sequence of QPs
//! (clarabel), with joint limits as hard constraints and self-collision between fingers as
//! linearised constraints (parry3d's capsule-capsule closest points between finger links).
//!
//! One iteration linearises the fingertips at `q` and solves, for the step `x`,
//!
//! ```text
//! minimise   sum_i w_i |J_i x - e_i|^2 + rest |q + x - q_rest|^2 + damping |x|^2 + sum_k (rho1 s_k + rho2 s_k^2)
//! subject to max(lower - q, -step) <= x <= min(upper - q, step)                      (joint limits, trust region)
//!            n_k . (J_a,k - J_b,k) x <= d_k - d_min + s_k,   s_k >= 0                 (finger pairs closer than `activation`)
//! ```
//!
//! where `e_i` is fingertip i's error, `n_k` the contact normal of capsule pair k at distance `d_k`,
//! and `s_k` an elastic slack (heavily penalised) that keeps the QP feasible when fingers are
//! already closer than `d_min`; otherwise `x = 0` is feasible and the QP has no slacks. Lengths are
//! in millimetres inside the QP, so its data are well scaled. The damping term does not bias the
//! converged answer; the rest term does, slightly, so its default weight is small. The QP's
//! structure is fixed for a number of constrained pairs, with or without slacks, so clarabel's
//! solver is set up once for each and only its data are updated.
//!
//! A step is checked against the real clearance and must lower the cost, unless it moves fingers
//! that are too close apart. A solve that leaves a fingertip more than [`RESEED_MM`] off seeds
//! that finger again on its own and solves once more from there (its branch was stopped by a limit
//! or another finger where the target's pose goes on).

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use glam::{DVec3, Vec3};
use parry3d::query::details::closest_points_segment_segment_with_locations_nD;
use parry3d::shape::Segment;

use crate::model::Iso;
use crate::rng::unit;
use crate::robots::{FINGER_JOINTS, HandSide, LEFT_REVERSED_JOINTS, LeapHand};

/// Joints of the LEAP hand.
pub const N: usize = 16;
/// Collision pairs that can be constrained in one iteration (the closest ones).
pub const MAX_PAIRS: usize = 6;

/// Settings of the fingertip IK.
#[derive(
    Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(default, deny_unknown_fields)]
pub struct HandIkConfig {
    /// Weight of each fingertip's squared error: index, middle, ring, thumb.
    pub tip_weights: [f64; 4],
    /// Weight of the pull to the rest pose, mm^2 per rad^2.
    pub rest_weight: f64,
    /// Levenberg-Marquardt damping of the step, mm^2 per rad^2.
    pub damping: f64,
    /// Largest change of one joint in one iteration, rad.
    pub max_step: f64,
    /// QP iterations per solve; a solve that seeds a stuck finger again runs up to half as many
    /// again from the new seed.
    pub max_iterations: u32,
    /// Stop when no joint moves more than this in an iteration, rad.
    pub step_tolerance: f64,
    /// Stop when every fingertip is within this of its target, mm.
    pub error_tolerance: f64,
    /// Avoid collisions between fingers.
    pub self_collision: bool,
    /// Smallest allowed distance between finger capsules, mm.
    pub min_distance: f64,
    /// Pairs closer than this are constrained, mm.
    pub activation_distance: f64,
}

impl Default for HandIkConfig {
    fn default() -> Self {
        HandIkConfig {
            tip_weights: [1.0; 4],
            rest_weight: 0.01,
            damping: 1.0,
            max_step: 1.0,
            max_iterations: 20,
            step_tolerance: 1e-4,
            error_tolerance: 0.05,
            self_collision: true,
            min_distance: 1.0,
            activation_distance: 12.0,
        }
    }
}

/// Why a solution is not a clean one.
pub mod flags {
    /// A target was NaN or infinite; that finger held its previous joints.
    pub const INVALID_TARGET: u32 = 1;
    /// A fingertip ended farther than `unreached_mm` from its target (out of reach, or blocked by a
    /// joint limit or another finger).
    pub const UNREACHED: u32 = 2;
    /// The QP solver did not return a solution in some iteration (the step was skipped).
    pub const SOLVER_FAILED: u32 = 4;
    /// Fingers ended closer than `min_distance` (a collision constraint needed its slack, or the
    /// answer is closer than allowed).
    pub const COLLISION: u32 = 8;
}

/// A fingertip counts as unreached beyond this error, mm.
pub const UNREACHED_MM: f64 = 5.0;
/// A warm-started solve (`solve`, `solve_within`, and the solves inside `solve_independent`)
/// seeds a finger again on its own when it ends farther than this from its target, mm.
pub const RESEED_MM: f64 = 0.5;
/// Seeds tried per finger by that re-seeding (the rest pose and fixed random joint values).
const RESEEDS: usize = 6;

/// The result of one solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandSolution {
    /// Joint values, motor order, rad; always within the limits.
    pub q: [f64; N],
    /// Remaining fingertip errors, mm: index, middle, ring, thumb (NaN for an invalid target).
    pub errors_mm: [f64; 4],
    /// QP iterations run, those of a re-seeded solve included.
    pub iterations: u32,
    /// [`flags`].
    pub flags: u32,
    /// Smallest distance between finger capsules at the solution, mm.
    pub min_distance_mm: f64,
}

/// The solver for one hand. Holds clarabel's solver and every buffer, so `solve` does not allocate.
pub struct HandIk {
    hand: LeapHand,
    config: HandIkConfig,
    qps: Vec<Qp>,
    poses: Vec<Iso>,
    jac: [[DVec3; N]; 4],
    pairs: Vec<(usize, usize)>,
    pair_jac_a: [DVec3; N],
    pair_jac_b: [DVec3; N],
    active: Vec<Active>,
    /// The box of the current solve: the joint limits, narrowed by a motion bound.
    box_lo: [f64; N],
    box_hi: [f64; N],
}

impl std::fmt::Debug for HandIk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HandIk")
            .field("side", &self.hand.side)
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Active {
    row: [f64; N],
    bound: f64,
    distance: f64,
}

// Variable layout: x[0..16] joint steps, then (elastic QPs only) x[16..16+k] the slacks of the k
// constrained pairs. Row layout: 0..16 upper bounds, 16..32 lower bounds, 32..32+k collision rows,
// then (elastic only) k slack rows (-s <= 0). One QP per k, with and without slacks, so no QP
// carries rows it does not need: the slacks are needed only when a pair is already closer than
// `min_distance` (otherwise x = 0 satisfies every row), and they slow the interior point down.
const ROW_COLL: usize = 2 * N;
const RHO1: f64 = 1e3;
const RHO2: f64 = 1e4;
/// An accepted step that lowers the cost by less than this fraction ends the solve.
const STALL: f64 = 1e-2;

/// The QP with `k` collision rows, elastic (with slacks) or not: clarabel's solver (set up once)
/// and its data.
struct Qp {
    k: usize,
    /// Slack variables: `k` when elastic, else 0.
    ns: usize,
    solver: DefaultSolver<f64>,
    p_values: Vec<f64>,
    a_values: Vec<f64>,
    q_lin: Vec<f64>,
    b: Vec<f64>,
}

impl Qp {
    fn new(k: usize, elastic: bool) -> Qp {
        let ns = if elastic { k } else { 0 };
        let nv = N + ns;
        let nrows = 2 * N + k + ns;
        // P, upper triangle: one dense 4x4 block per finger (a fingertip depends on its own
        // finger's joints only), then a diagonal for the slacks.
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        for j in 0..nv {
            if j < N {
                rowval.extend(4 * (j / 4)..=j);
            } else {
                rowval.push(j);
            }
            colptr.push(rowval.len());
        }
        let nz = rowval.len();
        let p = CscMatrix::new(nv, nv, colptr, rowval, vec![1.0; nz]);
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        let mut values = Vec::new();
        for j in 0..nv {
            if j < N {
                rowval.extend([j, N + j]);
                values.extend([1.0, -1.0]);
                for c in 0..k {
                    rowval.push(ROW_COLL + c);
                    values.push(0.1);
                }
            } else {
                let c = j - N;
                rowval.extend([ROW_COLL + c, ROW_COLL + k + c]);
                values.extend([-1.0, -1.0]);
            }
            colptr.push(rowval.len());
        }
        let a = CscMatrix::new(nrows, nv, colptr, rowval, values);
        let q_lin = vec![0.0; nv];
        let b = vec![1.0; nrows];
        let cones = [SupportedConeT::NonnegativeConeT(nrows)];
        let solver = DefaultSolver::new(&p, &q_lin, &a, &b, &cones, settings())
            .expect("the fingertip QP is well formed");
        Qp {
            k,
            ns,
            solver,
            p_values: p.nzval.clone(),
            a_values: a.nzval.clone(),
            q_lin,
            b,
        }
    }
}

fn settings() -> DefaultSettings<f64> {
    DefaultSettingsBuilder::default()
        .verbose(false)
        .presolve_enable(false)
        .max_iter(60)
        .tol_gap_abs(1e-5)
        .tol_gap_rel(1e-5)
        .tol_feas(1e-5)
        .iterative_refinement_enable(false)
        .equilibrate_enable(false)
        .build()
        .expect("valid clarabel settings")
}

/// Candidate capsule pairs: every capsule of one finger against every capsule of another.
fn candidate_pairs(hand: &LeapHand) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    for (i, a) in hand.capsules.iter().enumerate() {
        for (j, b) in hand.capsules.iter().enumerate().skip(i + 1) {
            if a.finger != b.finger {
                pairs.push((i, j));
            }
        }
    }
    pairs
}

impl HandIk {
    /// A solver for `hand`.
    pub fn new(hand: LeapHand, config: HandIkConfig) -> HandIk {
        let pairs = candidate_pairs(&hand);
        let poses = vec![Iso::IDENTITY; hand.model.link_count()];
        HandIk {
            qps: (0..=MAX_PAIRS)
                .map(|k| Qp::new(k, false))
                .chain((0..=MAX_PAIRS).map(|k| Qp::new(k, true)))
                .collect(),
            poses,
            jac: [[DVec3::ZERO; N]; 4],
            pairs,
            pair_jac_a: [DVec3::ZERO; N],
            pair_jac_b: [DVec3::ZERO; N],
            active: Vec::with_capacity(MAX_PAIRS + 64),
            box_lo: [0.0; N],
            box_hi: [0.0; N],
            hand,
            config,
        }
    }

    /// The hand.
    pub fn hand(&self) -> &LeapHand {
        &self.hand
    }

    /// The settings.
    pub fn config(&self) -> &HandIkConfig {
        &self.config
    }

    /// Fingertip positions at `q`, metres (root frame).
    pub fn tips(&mut self, q: &[f64; N]) -> [DVec3; 4] {
        self.hand.model.fk(q, &mut self.poses);
        let poses = &self.poses;
        self.hand.tips.map(|t| t.at(poses))
    }

    /// Solves for fingertip `targets` (metres, the hand's root frame; index, middle, ring, thumb)
    /// starting from `seed` (the last solution, on a stream). A non-finite target keeps that
    /// finger's seed joints; a non-finite or out-of-limit seed is replaced by the rest pose / clamped.
    pub fn solve(&mut self, targets: &[DVec3; 4], seed: &[f64; N]) -> HandSolution {
        self.solve_within(targets, seed, f64::INFINITY)
    }

    /// As [`solve`](Self::solve), moving no joint more than `max_delta` (rad) from the seed: on a
    /// stream, the joints' velocity limits times the time since the last solve, so the answer
    /// never jumps to another IK branch faster than the hand can follow.
    pub fn solve_within(
        &mut self,
        targets: &[DVec3; 4],
        seed: &[f64; N],
        max_delta: f64,
    ) -> HandSolution {
        let mut q = *seed;
        if q.iter().any(|v| !v.is_finite()) {
            q = self.hand.rest;
        }
        self.hand.model.clamp(&mut q);
        let delta = if max_delta.is_nan() {
            f64::INFINITY
        } else {
            max_delta.max(0.0)
        };
        for (j, qj) in q.iter().enumerate() {
            self.box_lo[j] = self.hand.model.lower()[j].max(qj - delta);
            self.box_hi[j] = self.hand.model.upper()[j].min(qj + delta);
        }
        // A finger whose target is not finite holds its joints.
        for (f, t) in targets.iter().enumerate() {
            if !t.is_finite() {
                for &j in &FINGER_JOINTS[f] {
                    self.box_lo[j] = q[j];
                    self.box_hi[j] = q[j];
                }
            }
        }
        let mut flag = 0;
        let mut valid = [true; 4];
        for (f, t) in targets.iter().enumerate() {
            if !t.is_finite() {
                valid[f] = false;
                flag |= flags::INVALID_TARGET;
            }
        }
        let (mut q, mut iterations, run_flags, cost, clear) =
            self.sqp(q, targets, &valid, self.config.max_iterations);
        flag |= run_flags;
        // A finger left far from its target is on an IK branch that cannot follow it (stopped by
        // a joint limit or by another finger, where the target's own pose goes on): it is seeded
        // again on its own, and the whole hand solved from there; the better answer is kept (a
        // clear one before one in collision: the re-seeded solve starts clear and stays so).
        if let Some(alt) = self.reseed_stuck(&q, targets, &valid) {
            let budget = self.config.max_iterations.div_ceil(2);
            let (q2, it2, flags2, cost2, _) = self.sqp(alt, targets, &valid, budget);
            iterations = iterations.saturating_add(it2);
            let colliding = self.config.self_collision && clear < self.config.min_distance - 1e-3;
            if cost2 < cost || colliding {
                q = q2;
                flag = (flag & !(flags::SOLVER_FAILED | flags::COLLISION)) | flags2;
            }
        }
        self.hand.model.fk(&q, &mut self.poses);
        let errs = self.tip_errors(targets, &valid);
        let mut errors_mm = [f64::NAN; 4];
        for f in 0..4 {
            if valid[f] {
                errors_mm[f] = errs[f];
                if errs[f] > UNREACHED_MM {
                    flag |= flags::UNREACHED;
                }
            }
        }
        let min_distance_mm = self.closest_pair_distance();
        if self.config.self_collision && min_distance_mm < self.config.min_distance - 1e-3 {
            flag |= flags::COLLISION;
        }
        HandSolution {
            q,
            errors_mm,
            iterations,
            flags: flag,
            min_distance_mm,
        }
    }

    /// The SQP from `q` (within the current box), at most `max_iterations` QPs: the final joints,
    /// the QPs run, the flags raised (SOLVER_FAILED, COLLISION), the final cost and clearance.
    fn sqp(
        &mut self,
        mut q: [f64; N],
        targets: &[DVec3; 4],
        valid: &[bool; 4],
        max_iterations: u32,
    ) -> ([f64; N], u32, u32, f64, f64) {
        let valid = *valid;
        let mut iterations = 0;
        let mut flag = 0;
        // Levenberg-Marquardt: a step that makes the fingertips worse (the linearisation
        // overshot, as it does for targets out of reach) is refused and the damping raised; an
        // accepted step lowers it again.
        let mut damping = self.config.damping;
        self.hand.model.fk(&q, &mut self.poses);
        let mut cost = self.cost(&q, targets, &valid);
        let collide = self.config.self_collision;
        // The clearance at q, kept across iterations (q only changes through accepted steps).
        let mut clear_now = if collide {
            self.closest_pair_distance()
        } else {
            f64::INFINITY
        };
        // The clearance no step may go below: `min_distance`, or where the fingers were if they
        // were closer (less a micrometre for rounding); it only rises, so contact cannot creep in.
        let mut floor = clear_now.min(self.config.min_distance) - 1e-3;
        while iterations < max_iterations {
            let errs = self.tip_errors(targets, &valid);
            if errs
                .iter()
                .zip(valid)
                .all(|(e, v)| !v || *e <= self.config.error_tolerance)
                && clear_now >= self.config.min_distance - 1e-3
            {
                break;
            }
            iterations += 1;
            let Some((x, used_slack, rows)) = self.step(&q, targets, &valid, damping) else {
                flag |= flags::SOLVER_FAILED;
                break;
            };
            // The linearised collision rows only see pairs within the activation distance, and
            // a long step can still carry fingers through each other: a step that leaves the
            // fingers below the floor is halved until it does not (up to 3 times), else refused
            // like a step that made things worse.
            let mut next = q;
            let mut moved = 0.0f64;
            let mut full = 0.0f64;
            let mut fraction = 1.0;
            let mut next_cost = f64::INFINITY;
            let mut clear_ok = false;
            let mut clear_next = clear_now;
            for halving in 0..4 {
                moved = 0.0;
                for (((n, qi), xi), (lo, hi)) in next
                    .iter_mut()
                    .zip(&q)
                    .zip(x)
                    .zip(self.box_lo.iter().zip(&self.box_hi))
                {
                    *n = (qi + xi * fraction).clamp(*lo, *hi);
                    moved = moved.max((*n - qi).abs());
                }
                if halving == 0 {
                    full = moved;
                }
                self.hand.model.fk(&next, &mut self.poses);
                clear_next = if collide {
                    self.closest_pair_distance()
                } else {
                    f64::INFINITY
                };
                clear_ok = clear_next >= floor;
                if clear_ok {
                    next_cost = self.cost(&next, targets, &valid);
                    break;
                }
                fraction *= 0.5;
            }
            // A step is taken when it lowers the cost, or when it moves fingers that are too close
            // apart (leaving a collision may cost tip error). A step shaped by collision rows
            // between fingers that are clear anyway must lower the cost like any other: taking it
            // regardless lets the SQP cycle between two steps.
            let escaping = clear_now < self.config.min_distance - 1e-3 && clear_next > clear_now;
            if clear_ok && (next_cost <= cost || (rows > 0 && escaping)) {
                if used_slack {
                    flag |= flags::COLLISION;
                }
                q = next;
                let gain = cost - next_cost;
                cost = next_cost;
                clear_now = clear_next;
                floor = floor.max(clear_now.min(self.config.min_distance) - 1e-3);
                // Converged: the joints stopped, or the cost did (a fingertip held off its target
                // by a limit or another finger) with the fingers clear of each other.
                let stalled = gain >= 0.0
                    && gain <= STALL * cost
                    && clear_now >= self.config.min_distance - 1e-3;
                damping = (damping / 3.0).max(self.config.damping);
                if moved < self.config.step_tolerance || stalled {
                    break;
                }
            } else {
                self.hand.model.fk(&q, &mut self.poses);
                damping *= 10.0;
                // Refused steps too short to matter: no better point nearby.
                if damping > 1e9 || full < self.config.step_tolerance {
                    break;
                }
            }
        }
        (q, iterations, flag, cost, clear_now)
    }

    /// When some finger ended farther than [`RESEED_MM`] from its target, seeds every finger
    /// farther than a fifth of that again, on its own (two fingers pressed against each other
    /// share the error): a bound-constrained Gauss-Newton within the current box from the rest
    /// pose, then from fixed random joint values, keeping the seed that leaves the most clearance.
    /// Returns the new seed when some finger got at least twice as close and the new seed's
    /// fingers are clear of each other.
    fn reseed_stuck(
        &mut self,
        q: &[f64; N],
        targets: &[DVec3; 4],
        valid: &[bool; 4],
    ) -> Option<[f64; N]> {
        self.hand.model.fk(q, &mut self.poses);
        let errs = self.tip_errors(targets, valid);
        if errs.iter().all(|e| *e <= RESEED_MM) {
            return None;
        }
        let mut seed = *q;
        let mut changed = false;
        let mut rng = 0x005e_ed0f_5709_u64;
        let enough = self.config.min_distance + 0.5;
        let horizon = (enough + 1.0) as f32;
        for f in 0..4 {
            // A finger whose joints cannot move (a zero motion bound) cannot be seeded again.
            let pinned = FINGER_JOINTS[f]
                .iter()
                .all(|&j| self.box_hi[j] - self.box_lo[j] < 1e-9);
            if !valid[f] || pinned || errs[f] <= RESEED_MM / 5.0 {
                continue;
            }
            // Among the seeds that bring the finger at least twice as close, the one leaving the
            // most clearance to the other fingers; enough clearance ends the search.
            let mut best: Option<(f64, [f64; N])> = None;
            for s in 0..RESEEDS {
                let mut t = seed;
                if s == 0 {
                    for &j in &FINGER_JOINTS[f] {
                        t[j] = self.hand.rest[j].clamp(self.box_lo[j], self.box_hi[j]);
                    }
                } else {
                    self.randomise_finger(f, &mut t, &mut rng);
                }
                let max_error_m = errs[f] * 0.5e-3;
                let Some(clear) =
                    self.finger_candidate(f, targets[f], &mut t, 40, max_error_m, horizon)
                else {
                    continue;
                };
                if best.is_none_or(|(c, _)| clear > c) {
                    best = Some((clear, t));
                }
                if clear >= enough {
                    break;
                }
            }
            if let Some((_, t)) = best {
                for &j in &FINGER_JOINTS[f] {
                    seed[j] = t[j];
                }
                changed = true;
            }
        }
        if !changed {
            return None;
        }
        if self.config.self_collision && self.clearance(&seed) < self.config.min_distance {
            return None;
        }
        Some(seed)
    }

    /// Solves an independent pose (no previous solution to start from). Each finger is first
    /// seeded on its own, without the collision constraints: a projected damped Gauss-Newton from
    /// the rest pose and from `seeds` deterministic joint values spread over the limits, keeping
    /// the closest. The QP then solves the whole hand from the combined seed, with collisions.
    pub fn solve_independent(&mut self, targets: &[DVec3; 4], seeds: u32) -> HandSolution {
        self.box_lo.copy_from_slice(self.hand.model.lower());
        self.box_hi.copy_from_slice(self.hand.model.upper());
        let mut seed = self.hand.rest;
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        for f in 0..4 {
            if !targets[f].is_finite() {
                continue;
            }
            let mut best_q = [0.0; 4];
            let mut best_e = f64::INFINITY;
            for s in 0..=seeds.max(1) * 4 {
                let mut q = self.hand.rest;
                if s > 0 {
                    self.randomise_finger(f, &mut q, &mut rng);
                }
                let e = self.finger_gauss_newton(f, targets[f], &mut q, 60);
                if e < best_e {
                    best_e = e;
                    best_q = FINGER_JOINTS[f].map(|j| q[j]);
                }
                // Enough seeds once the finger is on its target, or past `seeds` with a near miss.
                if best_e < 1e-5 || (s >= seeds && best_e < 1e-3) {
                    break;
                }
            }
            for (k, &j) in FINGER_JOINTS[f].iter().enumerate() {
                seed[j] = best_q[k];
            }
        }
        // The seeds ignore the other fingers. Where two fingers collide, one of them is seeded
        // again: among the seeds that still reach its target, the one leaving the most clearance.
        if self.config.self_collision {
            for _round in 0..4 {
                self.hand.model.fk(&seed, &mut self.poses);
                let (d, fa, fb) = self.closest_pair();
                if d >= self.config.min_distance {
                    break;
                }
                let mut best: (f64, Option<[f64; N]>) = (d, None);
                let enough = self.config.min_distance + 0.5;
                let horizon = (enough + 1.0) as f32;
                'fingers: for f in [fa, fb] {
                    if !targets[f].is_finite() {
                        continue;
                    }
                    // Pairs without finger f do not change while it is seeded again.
                    self.hand.model.fk(&seed, &mut self.poses);
                    let others = self.closest_pair_where(|a, b| a != f && b != f, horizon).0;
                    for _ in 0..seeds.max(1) * 2 {
                        let mut q = seed;
                        self.randomise_finger(f, &mut q, &mut rng);
                        let Some(c) =
                            self.finger_candidate(f, targets[f], &mut q, 60, 1e-4, horizon)
                        else {
                            continue;
                        };
                        let c = c.min(others);
                        if c > best.0 {
                            best = (c, Some(q));
                            if c >= enough {
                                break 'fingers;
                            }
                        }
                    }
                }
                match best.1 {
                    Some(q) => seed = q,
                    None => break,
                }
            }
        }
        // A seed still in collision needs more iterations than a stream frame gets to come
        // out: carry on from where the solve stopped, twice at most.
        let mut sol = self.solve(targets, &seed);
        for _ in 0..2 {
            if !self.config.self_collision || sol.min_distance_mm >= self.config.min_distance - 1e-3
            {
                break;
            }
            let from = sol.q;
            sol = self.solve(targets, &from);
        }
        sol
    }

    /// A candidate seed for finger `f`: Gauss-Newton from `q` (at most `iterations`); if it ends
    /// within `max_error_m` of `target`, the clearance (mm) between finger f's capsules and the
    /// other fingers' at the new `q` (infinite beyond `horizon_mm` or without self-collision).
    fn finger_candidate(
        &mut self,
        f: usize,
        target: DVec3,
        q: &mut [f64; N],
        iterations: u32,
        max_error_m: f64,
        horizon_mm: f32,
    ) -> Option<f64> {
        if self.finger_gauss_newton(f, target, q, iterations) > max_error_m {
            return None;
        }
        if !self.config.self_collision {
            return Some(f64::INFINITY);
        }
        self.hand.model.fk(q, &mut self.poses);
        Some(
            self.closest_pair_where(|a, b| a == f || b == f, horizon_mm)
                .0,
        )
    }

    /// Random joint values for finger `f`, within the current box (the limits, or narrower). The
    /// left hand draws the mirror image of the right's (its reversed joints from the other end),
    /// so both hands try the same seeds and find mirrored answers.
    fn randomise_finger(&self, f: usize, q: &mut [f64; N], rng: &mut u64) {
        for &j in &FINGER_JOINTS[f] {
            let (lo, hi) = (self.box_lo[j], self.box_hi[j]);
            let mut u = unit(rng);
            if self.hand.side == HandSide::Left && LEFT_REVERSED_JOINTS.contains(&j) {
                u = 1.0 - u;
            }
            q[j] = lo + (hi - lo) * u;
        }
    }

    /// Projected damped Gauss-Newton on one finger's four joints (the others stay), within the
    /// current box; returns the remaining error, metres.
    fn finger_gauss_newton(
        &mut self,
        f: usize,
        target: DVec3,
        q: &mut [f64; N],
        iterations: u32,
    ) -> f64 {
        use nalgebra::{Matrix3, Vector3};
        let joints = FINGER_JOINTS[f];
        let link = self.hand.tips[f].link;
        let mut jac = [DVec3::ZERO; N];
        for _ in 0..iterations {
            self.hand.model.fk_to(q, link, &mut self.poses);
            let tip = self.hand.tips[f].at(&self.poses);
            let e = target - tip;
            let err = e.length();
            self.hand
                .model
                .point_jacobian(&self.poses, link, tip, &mut jac);
            let cols = joints.map(|j| jac[j]);
            // The damped least-norm step for the tip, plus a pull towards the rest pose in the
            // finger's null space (DexCap's rest pose splays the fingers, away from each other).
            // Bound-constrained: a joint whose step would cross a limit is put on the limit and
            // left out, and the step solved again for the others.
            let mut free = [true; 4];
            let mut step = [0.0; 4];
            for _pass in 0..4 {
                let mut e_free = e;
                for k in 0..4 {
                    if !free[k] {
                        e_free -= cols[k] * step[k];
                    }
                }
                let mut jjt = Matrix3::<f64>::identity() * 1e-8;
                for k in 0..4 {
                    if free[k] {
                        let c = Vector3::new(cols[k].x, cols[k].y, cols[k].z);
                        jjt += c * c.transpose();
                    }
                }
                let Some(chol) = jjt.cholesky() else { break };
                let y = chol.solve(&Vector3::new(e_free.x, e_free.y, e_free.z));
                // Null-space pull: p - J^T (J J^T)^-1 J p for the free joints.
                let pull: [f64; 4] = std::array::from_fn(|k| {
                    let j = joints[k];
                    // Only once the tip is close: the task converges first.
                    if free[k] && err < 1e-4 {
                        0.3 * (self.hand.rest[j] - q[j])
                    } else {
                        0.0
                    }
                });
                let mut jp = Vector3::zeros();
                for k in 0..4 {
                    jp += Vector3::new(cols[k].x, cols[k].y, cols[k].z) * pull[k];
                }
                let z = chol.solve(&jp);
                let mut clipped = false;
                for (k, &j) in joints.iter().enumerate() {
                    if !free[k] {
                        continue;
                    }
                    let c = Vector3::new(cols[k].x, cols[k].y, cols[k].z);
                    let d = (c.dot(&y) + pull[k] - c.dot(&z))
                        .clamp(-self.config.max_step, self.config.max_step);
                    let (lo, hi) = (self.box_lo[j], self.box_hi[j]);
                    if q[j] + d > hi || q[j] + d < lo {
                        step[k] = (q[j] + d).clamp(lo, hi) - q[j];
                        free[k] = false;
                        clipped = true;
                    } else {
                        step[k] = d;
                    }
                }
                if !clipped {
                    break;
                }
            }
            let mut moved = 0.0f64;
            for (k, &j) in joints.iter().enumerate() {
                let next = (q[j] + step[k]).clamp(self.box_lo[j], self.box_hi[j]);
                moved = moved.max((next - q[j]).abs());
                q[j] = next;
            }
            // On the target, or stopped (a target out of reach, or a joint on the box).
            if (moved < 1e-3 && err < 1e-6) || moved < 1e-7 {
                break;
            }
        }
        self.hand.model.fk_to(q, link, &mut self.poses);
        (target - self.hand.tips[f].at(&self.poses)).length()
    }

    /// The objective at `q` (poses already computed for it), mm^2: weighted squared fingertip
    /// errors plus the rest-pose term.
    fn cost(&self, q: &[f64; N], targets: &[DVec3; 4], valid: &[bool; 4]) -> f64 {
        let errs = self.tip_errors(targets, valid);
        let tips: f64 = (0..4)
            .map(|f| self.config.tip_weights[f] * errs[f] * errs[f])
            .sum();
        let rest: f64 = q
            .iter()
            .zip(&self.hand.rest)
            .map(|(a, b)| (a - b) * (a - b))
            .sum();
        tips + self.config.rest_weight * rest
    }

    fn tip_errors(&self, targets: &[DVec3; 4], valid: &[bool; 4]) -> [f64; 4] {
        std::array::from_fn(|f| {
            if valid[f] {
                (self.hand.tips[f].at(&self.poses) - targets[f]).length() * 1000.0
            } else {
                0.0
            }
        })
    }

    /// The smallest distance between capsules of different fingers at `q`, mm.
    pub fn clearance(&mut self, q: &[f64; N]) -> f64 {
        self.hand.model.fk(q, &mut self.poses);
        self.closest_pair_distance()
    }

    fn closest_pair_distance(&self) -> f64 {
        self.closest_pair().0
    }

    /// The closest pair of finger capsules at the current poses: distance (mm) and the fingers.
    fn closest_pair(&self) -> (f64, usize, usize) {
        self.closest_pair_where(|_, _| true, f32::MAX / 4.0)
    }

    /// As [`closest_pair`](Self::closest_pair), over the pairs of fingers `keep` accepts that are
    /// closer than `prediction_mm` (farther ones count as infinitely far).
    fn closest_pair_where(
        &self,
        keep: impl Fn(usize, usize) -> bool,
        prediction_mm: f32,
    ) -> (f64, usize, usize) {
        let mut best = (f64::INFINITY, 0, 0);
        for &(i, j) in &self.pairs {
            let (fi, fj) = (self.hand.capsules[i].finger, self.hand.capsules[j].finger);
            if !keep(fi, fj) {
                continue;
            }
            if let Some((d, ..)) = self.pair_contact(i, j, prediction_mm)
                && d < best.0
            {
                best = (d, fi, fj);
            }
        }
        best
    }

    /// Distance (mm), witness points (m, root frame) and normal (from capsule i towards j) of a pair
    /// closer than `prediction_mm`. Capsule against capsule as parry3d computes it for its
    /// capsule-capsule contacts: the closest points of the two axis segments, less the radii.
    fn pair_contact(
        &self,
        i: usize,
        j: usize,
        prediction_mm: f32,
    ) -> Option<(f64, DVec3, DVec3, DVec3)> {
        let ca = &self.hand.capsules[i];
        let cb = &self.hand.capsules[j];
        let to_f32 = |v: DVec3| Vec3::new(v.x as f32, v.y as f32, v.z as f32);
        let pa = &self.poses[ca.link];
        let pb = &self.poses[cb.link];
        let sa = Segment::new(to_f32(pa.point(ca.a)), to_f32(pa.point(ca.b)));
        let sb = Segment::new(to_f32(pb.point(cb.a)), to_f32(pb.point(cb.b)));
        let (la, lb) =
            closest_points_segment_segment_with_locations_nD((&sa.a, &sa.b), (&sb.a, &sb.b));
        let f = |v: Vec3| DVec3::new(v.x as f64, v.y as f64, v.z as f64);
        let (xa, xb) = (f(sa.point_at(&la)), f(sb.point_at(&lb)));
        let gap = xb - xa;
        let centre = gap.length();
        let dist = centre - ca.radius - cb.radius;
        if dist * 1000.0 > prediction_mm as f64 {
            return None;
        }
        // Axes that meet have no direction between them: any direction across one axis will do.
        let n = if centre > 1e-9 {
            gap / centre
        } else {
            (f(sa.b) - f(sa.a)).any_orthonormal_vector()
        };
        Some((dist * 1000.0, xa + n * ca.radius, xb - n * cb.radius, n))
    }

    /// One QP with LM damping `damping`: returns the joint step, whether a collision slack was
    /// used, and the number of collision rows.
    fn step(
        &mut self,
        q: &[f64; N],
        targets: &[DVec3; 4],
        valid: &[bool; 4],
        damping: f64,
    ) -> Option<([f64; N], bool, usize)> {
        let cfg = self.config;
        // Fingertip Jacobians (mm per rad) and errors (mm).
        let mut err = [DVec3::ZERO; 4];
        for f in 0..4 {
            let tip = self.hand.tips[f].at(&self.poses);
            self.hand.model.point_jacobian(
                &self.poses,
                self.hand.tips[f].link,
                tip,
                &mut self.jac[f],
            );
            for c in &mut self.jac[f] {
                *c *= 1000.0;
            }
            err[f] = if valid[f] {
                (targets[f] - tip) * 1000.0
            } else {
                DVec3::ZERO
            };
        }
        // Collision rows for the closest pairs within the activation distance.
        self.active.clear();
        if cfg.self_collision {
            for idx in 0..self.pairs.len() {
                let (i, j) = self.pairs[idx];
                let Some((d, wa, wb, n)) = self.pair_contact(i, j, cfg.activation_distance as f32)
                else {
                    continue;
                };
                let la = self.hand.capsules[i].link;
                let lb = self.hand.capsules[j].link;
                self.hand
                    .model
                    .point_jacobian(&self.poses, la, wa, &mut self.pair_jac_a);
                self.hand
                    .model
                    .point_jacobian(&self.poses, lb, wb, &mut self.pair_jac_b);
                // d grows when a moves against n (away from b): d' = -n . (v_a - v_b).
                let mut row = [0.0; N];
                for (r, (ja, jb)) in row
                    .iter_mut()
                    .zip(self.pair_jac_a.iter().zip(&self.pair_jac_b))
                {
                    *r = n.dot(*ja - *jb) * 1000.0;
                }
                self.active.push(Active {
                    row,
                    bound: d - cfg.min_distance,
                    distance: d,
                });
            }
            self.active
                .sort_unstable_by(|a, b| a.distance.total_cmp(&b.distance));
            self.active.truncate(MAX_PAIRS);
        }
        // Elastic only when some pair is already too close (a negative bound): otherwise x = 0
        // satisfies every row and no slack is needed.
        let elastic = self.active.iter().any(|a| a.bound < 0.0);
        let qp = &mut self.qps[self.active.len() + usize::from(elastic) * (MAX_PAIRS + 1)];
        let (k, ns) = (qp.k, qp.ns);
        // Objective: P (upper triangle, column by column) and the linear term.
        let mut at = 0;
        for col in 0..N + ns {
            if col < N {
                // Only the column's own finger contributes (its block of P).
                let f = col / 4;
                let w = if valid[f] { cfg.tip_weights[f] } else { 0.0 };
                for row in 4 * f..=col {
                    let mut v = w * self.jac[f][row].dot(self.jac[f][col]);
                    if row == col {
                        v += cfg.rest_weight + damping;
                    }
                    // clarabel minimises 1/2 x'Px + q'x.
                    qp.p_values[at] = 2.0 * v;
                    at += 1;
                }
            } else {
                qp.p_values[at] = 2.0 * RHO2;
                at += 1;
            }
        }
        for (j, (qj, rest)) in q.iter().zip(&self.hand.rest).enumerate() {
            let f = j / 4;
            let w = if valid[f] { cfg.tip_weights[f] } else { 0.0 };
            let g = -w * self.jac[f][j].dot(err[f]) + cfg.rest_weight * (qj - rest);
            qp.q_lin[j] = 2.0 * g;
        }
        for c in 0..ns {
            qp.q_lin[N + c] = RHO1;
        }
        // Limits and the trust region.
        for (j, qj) in q.iter().enumerate() {
            qp.b[j] = (self.box_hi[j] - qj).min(cfg.max_step).max(0.0);
            qp.b[N + j] = (qj - self.box_lo[j]).min(cfg.max_step).max(0.0);
        }
        // A's values in its column layout.
        let mut at = 0;
        for col in 0..N + ns {
            if col < N {
                qp.a_values[at] = 1.0;
                qp.a_values[at + 1] = -1.0;
                at += 2;
                for c in 0..k {
                    qp.a_values[at] = self.active[c].row[col];
                    at += 1;
                }
            } else {
                qp.a_values[at] = -1.0;
                qp.a_values[at + 1] = -1.0;
                at += 2;
            }
        }
        for c in 0..k {
            qp.b[ROW_COLL + c] = self.active[c].bound;
        }
        for c in 0..ns {
            qp.b[ROW_COLL + k + c] = 0.0;
        }
        qp.solver.update_P(&qp.p_values).ok()?;
        qp.solver.update_q(&qp.q_lin).ok()?;
        qp.solver.update_A(&qp.a_values).ok()?;
        qp.solver.update_b(&qp.b).ok()?;
        qp.solver.solve();
        // An interior point that ran out of iterations (badly scaled data: a target half a metre
        // away) still holds a useful step; it is clamped to the box and checked against the real
        // clearance and cost like any other. Infeasibility or a numerical error is a failure.
        match qp.solver.solution.status {
            SolverStatus::Solved
            | SolverStatus::AlmostSolved
            | SolverStatus::MaxIterations
            | SolverStatus::InsufficientProgress => {}
            _ => return None,
        }
        let x = &qp.solver.solution.x;
        if x.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let step: [f64; N] = std::array::from_fn(|j| x[j]);
        let used_slack = (0..ns).any(|c| x[N + c] > 1e-3);
        Some((step, used_slack, k))
    }
}
