//! The episode the simulated person acts out, as phases on a repeating timeline.

/// A phase of the episode: rest, reach for the object, grasp it, lift it, put it back, let go,
/// and return to rest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Hands resting above the table.
    Rest,
    /// The right hand moves from rest to beside the object, opening.
    Reach,
    /// The open hand slides sideways onto the object.
    Approach,
    /// The fingers close on the object.
    Close,
    /// The hand lifts the object.
    Lift,
    /// The object is held up.
    Hold,
    /// The hand puts the object back where it was.
    Lower,
    /// The fingers open.
    Release,
    /// The open hand slides back off the object.
    Withdraw,
    /// The hand returns to rest.
    Return,
}

/// The phases and the fraction of the cycle at which each ends.
pub const TIMELINE: [(Phase, f64); 10] = [
    (Phase::Rest, 0.06),
    (Phase::Reach, 0.28),
    (Phase::Approach, 0.36),
    (Phase::Close, 0.45),
    (Phase::Lift, 0.60),
    (Phase::Hold, 0.66),
    (Phase::Lower, 0.78),
    (Phase::Release, 0.85),
    (Phase::Withdraw, 0.91),
    (Phase::Return, 1.0),
];

/// Where in the episode `t_s` seconds fall: the phase and the progress through it in `[0, 1]`.
///
/// ```
/// use dexflow_operators::sources::sim_rig::script::{phase_at, Phase};
/// assert_eq!(phase_at(0.0, 8.0).0, Phase::Rest);
/// assert_eq!(phase_at(8.0 * 0.5, 8.0).0, Phase::Lift);
/// assert_eq!(phase_at(8.0 + 0.1, 8.0).0, Phase::Rest); // the episode repeats
/// ```
pub fn phase_at(t_s: f64, cycle_s: f64) -> (Phase, f64) {
    let u = (t_s / cycle_s).rem_euclid(1.0);
    let mut start = 0.0;
    for (phase, end) in TIMELINE {
        if u < end {
            return (phase, ((u - start) / (end - start)).clamp(0.0, 1.0));
        }
        start = end;
    }
    (Phase::Return, 1.0)
}

/// The minimum-jerk profile: 0 at 0, 1 at 1, zero velocity and acceleration at both ends (how
/// human reaching moves).
pub fn min_jerk(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
}

/// Progress of a stage that runs over `[from, to]` of an enclosing progress `x`, smoothed.
pub fn stage(x: f64, from: f64, to: f64) -> f64 {
    min_jerk((x - from) / (to - from))
}
