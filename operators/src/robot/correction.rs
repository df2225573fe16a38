//! `control.correction`: DexCap's human-in-the-loop correction, between the policy and the
//! controller.
//!
//! The human wears the capture rig during the rollout; the retargeting turns their hands and
//! wrists into robot targets (`human`: the retargeting's `RobotCommand`, whose end effectors are
//! the LEAP wrists in each arm's base frame and whose hands are the retargeted LEAP joints).
//!
//! # Residual mode (the default)
//! The human's deltas since the start of the rollout (the first human sample this node took) are
//! added to every step of the policy's chunk (paper, "Human-in-the-loop correction"):
//!
//! a'_t = (p_{t+1} (+) alpha * dp^H_t, J_{t+1} + beta * dJ^H_t)
//!
//! where dp^H is the wrist's pose change (position added, `alpha` times; orientation: the rotation
//! change scaled by `alpha` on the rotation's angle, applied in the base frame) and dJ^H the change
//! of the retargeted LEAP joints, `beta` times (beta < 0.1 works best, per the paper). Hand joints
//! are clamped to the LEAP limits. The corrected chunk keeps the policy chunk's stamps, and it is
//! sent again whenever a new human sample changes the deltas, so the controller always has the
//! current correction for the chunk it executes.
//!
//! # Teleoperation
//! A pedal press (`pedal`: `CorrectionEvent`s of kind START / END, from `source.pedal`) switches to
//! teleoperation: the robot follows the human directly, the wrist goals being the robot's wrist
//! poses at the switch moved by the human's wrist change since the switch, the hands the
//! retargeted joints (the fingertips through the retargeting IK). The policy's chunks are not
//! forwarded meanwhile; the newest is kept and forwarded when the next press hands back to the
//! policy if it is younger than `max_handback_age_ms` (residual mode again, the deltas then
//! measured from that moment). A START needs a recent robot state and human sample; without them
//! it is refused and counted.
//!
//! # Marks
//! Every corrected output is marked on `events` (`CorrectionEvent`, kind MARK, note `residual` or
//! `teleop`, `capture_ns` the output chunk's), and every switch is forwarded as START / END, so a
//! recording splits into the original data (`policy/actions`) and the correction dataset D'. A
//! residual correction with zero deltas is not a correction and is not marked.

use dexflow_control::motion::Limits;
use dexflow_kinematics::robots::HandSide;
use dexflow_runtime::operator::*;
use dexflow_schemas::{
    ActionChunk, CorrectionEvent, FrameName, LEAP_JOINTS, Message, RobotCommand, RobotState,
    command_mode, correction_kind,
};
use glam::{DQuat, DVec3};
use schemars::JsonSchema;
use serde::Deserialize;

use super::Goal;
use crate::validate::{self, Reasons};

/// Config of [`Correction`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CorrectionConfig {
    /// Scale of the human's wrist change in residual mode.
    #[serde(default = "default_alpha")]
    pub alpha: f64,
    /// Scale of the human's hand-joint change in residual mode (the paper: below 0.1).
    #[serde(default = "default_beta")]
    pub beta: f64,
    /// A human sample older than this is not used (the policy's chunk passes uncorrected), ms.
    #[serde(default = "default_max_human_age_ms")]
    pub max_human_age_ms: f64,
    /// When the human hands back, the policy's newest chunk is forwarded only if younger than
    /// this, ms.
    #[serde(default = "default_max_handback_age_ms")]
    pub max_handback_age_ms: f64,
}

fn default_max_handback_age_ms() -> f64 {
    300.0
}

fn default_alpha() -> f64 {
    1.0
}
fn default_beta() -> f64 {
    0.05
}
fn default_max_human_age_ms() -> f64 {
    200.0
}

/// The human's pose at a reference moment.
#[derive(Debug, Clone, Copy)]
struct Reference {
    position: [DVec3; 2],
    orientation: [DQuat; 2],
    hands: [[f64; LEAP_JOINTS]; 2],
}

impl Reference {
    fn of(c: &RobotCommand) -> Reference {
        let q = |side: usize| {
            let [x, y, z, w] = c.arms[side].ee_orientation;
            DQuat::from_xyzw(x, y, z, w).normalize()
        };
        Reference {
            position: [0, 1].map(|s| DVec3::from_array(c.arms[s].ee_position)),
            orientation: [q(0), q(1)],
            hands: c.hands,
        }
    }
}

/// The correction operator.
pub struct Correction {
    config: CorrectionConfig,
    actions_in: Input<ActionChunk>,
    human_in: Input<RobotCommand>,
    state_in: Input<RobotState>,
    pedal_in: QueuedInput<CorrectionEvent>,
    actions_out: Output<ActionChunk>,
    events_out: Output<CorrectionEvent>,
    reasons: Reasons,
    hand_limits: [Limits; 2],
    /// The human at the start of the rollout (residual) or of teleoperation.
    reference: Option<Reference>,
    /// The robot's wrists when teleoperation started.
    robot_at_switch: Option<Goal>,
    teleop: bool,
    /// The policy chunk being corrected.
    chunk: Box<ActionChunk>,
    have_chunk: bool,
    /// Send the kept chunk at the next step (after teleoperation).
    resend: bool,
    out: Box<ActionChunk>,
    corrected: u64,
}

impl std::fmt::Debug for Correction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Correction")
            .field("teleop", &self.teleop)
            .field("corrected", &self.corrected)
            .finish_non_exhaustive()
    }
}

/// A rotation scaled on its angle (`alpha` = 1: the rotation itself), the short way round: `q`
/// and `-q` are the same rotation, and the angle is taken from the one with w >= 0.
fn scale_rotation(q: DQuat, alpha: f64) -> DQuat {
    let q = if q.w < 0.0 { -q } else { q };
    let (axis, angle) = q.to_axis_angle();
    if angle.abs() < 1e-12 || !axis.is_finite() {
        return DQuat::IDENTITY;
    }
    DQuat::from_axis_angle(axis, angle * alpha)
}

impl Correction {
    /// Whether teleoperation is on.
    pub fn teleop(&self) -> bool {
        self.teleop
    }

    /// `goal` moved by the human's change from `reference` to `now`, scaled.
    fn apply(
        &self,
        goal: &mut Goal,
        reference: &Reference,
        now: &Reference,
        alpha: f64,
        beta: f64,
        replace_hands: bool,
    ) {
        for side in 0..2 {
            let dp = now.position[side] - reference.position[side];
            let p = DVec3::from_array(goal.position[side]) + dp * alpha;
            goal.position[side] = p.to_array();
            let dq = (now.orientation[side] * reference.orientation[side].inverse()).normalize();
            let [x, y, z, w] = goal.orientation[side];
            let q = (scale_rotation(dq, alpha) * DQuat::from_xyzw(x, y, z, w)).normalize();
            goal.orientation[side] = [q.x, q.y, q.z, q.w];
            let lim = &self.hand_limits[side];
            for j in 0..LEAP_JOINTS {
                let v = if replace_hands {
                    now.hands[side][j]
                } else {
                    goal.hands[side][j] + beta * (now.hands[side][j] - reference.hands[side][j])
                };
                goal.hands[side][j] = v.clamp(lim.lower[j], lim.upper[j]);
            }
        }
    }

    fn mark(&self, ctx: &Ctx<'_>, kind: u32, capture_ns: u64, note: &str) -> Result<(), StepError> {
        let mut e = CorrectionEvent::zeroed();
        e.kind = kind;
        e.targets = 0xF;
        e.source = FrameName::new(Self::KIND);
        e.note = FrameName::new(note);
        e.header.capture_ns = capture_ns;
        ctx.send(&self.events_out, &e)
    }
}

impl Operator for Correction {
    const KIND: &'static str = "control.correction";
    type Config = CorrectionConfig;
    type State = ();

    fn new(config: CorrectionConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        for (field, v) in [("alpha", config.alpha), ("beta", config.beta)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(InitError::config(field, "must be within [0, 1]"));
            }
        }
        if !(config.max_handback_age_ms.is_finite() && config.max_handback_age_ms >= 0.0) {
            return Err(InitError::config(
                "max_handback_age_ms",
                "must be a number of ms, 0 or more",
            ));
        }
        validate::positive_ms(&[("max_human_age_ms", config.max_human_age_ms)])?;
        Ok(Correction {
            actions_in: ports.optional_input("actions"),
            human_in: ports.input("human"),
            state_in: ports.optional_input("state"),
            pedal_in: ports.optional_queued_input("pedal"),
            actions_out: ports.output("actions"),
            events_out: ports.output("events"),
            reasons: Reasons::declare(ports),
            hand_limits: [Limits::leap(HandSide::Left), Limits::leap(HandSide::Right)],
            reference: None,
            robot_at_switch: None,
            teleop: false,
            chunk: Box::new(ActionChunk::zeroed()),
            have_chunk: false,
            resend: false,
            out: Box::new(ActionChunk::zeroed()),
            corrected: 0,
            config,
        })
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let now_ns = ctx.now_ns();
        let max_age = (self.config.max_human_age_ms * 1e6) as u64;
        // The human: a tracked, finite retargeting command, recent.
        let human_fresh = ctx.fresh(&self.human_in).is_some();
        let human = ctx.input(&self.human_in).filter(|c| {
            c.mode == command_mode::TRACK
                && now_ns.saturating_sub(c.header.capture_ns) <= max_age
                && c.arms
                    .iter()
                    .flat_map(|a| a.ee_position.iter().chain(&a.ee_orientation))
                    .chain(c.hands.iter().flatten())
                    .all(|v| v.is_finite())
        });
        if ctx.fresh(&self.human_in).is_some_and(|c| {
            c.hands
                .iter()
                .flatten()
                .chain(c.arms.iter().flat_map(|a| a.ee_position.iter()))
                .any(|v| !v.is_finite())
        }) {
            ctx.reject(self.reasons.non_finite);
        }
        let now = human.map(Reference::of);
        if self.reference.is_none() {
            self.reference = now;
        }

        // Pedal presses switch the mode.
        let mut switches = [0u32; 8];
        let mut n_switches = 0;
        ctx.for_each(&self.pedal_in, |e| {
            if (e.kind == correction_kind::START || e.kind == correction_kind::END)
                && n_switches < switches.len()
            {
                switches[n_switches] = e.kind;
                n_switches += 1;
            }
        });
        for &kind in &switches[..n_switches] {
            let on = kind == correction_kind::START;
            if on == self.teleop {
                continue;
            }
            let robot = ctx
                .input(&self.state_in)
                .filter(|s| now_ns.saturating_sub(s.header.capture_ns) <= max_age)
                .and_then(|s| validate::robot_state(s).ok());
            if on {
                // Teleoperation needs the human and the robot now.
                let (Some(h), Some(s)) = (now, robot) else {
                    ctx.reject(self.reasons.invalid_field);
                    continue;
                };
                let mut g = Goal {
                    position: [s.arms[0].ee_position, s.arms[1].ee_position],
                    orientation: [s.arms[0].ee_orientation, s.arms[1].ee_orientation],
                    hands: s.hands,
                };
                // Normalised once, as Goal's orientation must be unit.
                for q in &mut g.orientation {
                    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
                    *q = q.map(|v| v / n);
                }
                self.robot_at_switch = Some(g);
                self.reference = Some(h);
                self.teleop = true;
                self.mark(ctx, correction_kind::START, now_ns, "teleop on")?;
            } else {
                self.teleop = false;
                self.robot_at_switch = None;
                self.reference = now;
                // The policy's newest chunk goes to the controller only if it is still young:
                // an old one was planned for where the robot was before the human moved it (the
                // controller asks again instead).
                let age = now_ns.saturating_sub(self.chunk.header.capture_ns);
                self.resend =
                    self.have_chunk && age <= (self.config.max_handback_age_ms * 1e6) as u64;
                self.have_chunk = self.resend;
                self.mark(ctx, correction_kind::END, now_ns, "teleop off")?;
            }
        }

        if self.teleop {
            // The robot follows the human: one goal per human sample.
            if human_fresh
                && let (Some(h), Some(reference), Some(start)) =
                    (now, self.reference, self.robot_at_switch)
            {
                let mut g = start;
                self.apply(&mut g, &reference, &h, 1.0, 0.0, true);
                let out = &mut *self.out;
                *out = ActionChunk::zeroed();
                out.horizon = 1;
                out.execute = 1;
                out.actions[0] = g.to_action();
                let stamp = human.map_or(now_ns, |c| c.header.capture_ns);
                out.header.capture_ns = stamp;
                out.header.origin_ns = human.map_or(0, |c| c.header.origin_ns);
                out.observation_ns[0] = stamp;
                ctx.send(&self.actions_out, &*self.out)?;
                self.corrected += 1;
                self.mark(ctx, correction_kind::MARK, stamp, "teleop")?;
            }
            // Keep the policy's newest chunk meanwhile (not forwarded): it answers the
            // controller's query, and goes to it when the human hands back.
            if let Some(c) = ctx.fresh(&self.actions_in) {
                *self.chunk = *c;
                self.have_chunk = true;
            }
            return Ok(Step::Continue);
        }

        // Residual mode.
        let fresh_chunk = ctx.fresh(&self.actions_in).copied();
        if let Some(c) = fresh_chunk {
            *self.chunk = c;
            self.have_chunk = true;
        }
        if !(self.have_chunk && (fresh_chunk.is_some() || human_fresh || self.resend)) {
            return Ok(Step::Continue);
        }
        self.resend = false;
        *self.out = *self.chunk;
        let mut corrected = false;
        if let (Some(reference), Some(h)) = (self.reference, now) {
            let moved = (0..2).any(|s| {
                h.position[s] != reference.position[s]
                    || h.orientation[s] != reference.orientation[s]
                    || h.hands[s] != reference.hands[s]
            });
            if moved {
                for r in 0..(self.chunk.horizon as usize).min(self.out.actions.len()) {
                    match Goal::from_action(&self.chunk.actions[r]) {
                        Some(mut g) => {
                            self.apply(
                                &mut g,
                                &reference,
                                &h,
                                self.config.alpha,
                                self.config.beta,
                                false,
                            );
                            self.out.actions[r] = g.to_action();
                        }
                        // A row that is not a goal passes as it is: the controller refuses it.
                        None => ctx.reject(self.reasons.non_finite),
                    }
                }
                corrected = self.config.alpha > 0.0 || self.config.beta > 0.0;
            }
        }
        ctx.send(&self.actions_out, &*self.out)?;
        if corrected {
            self.corrected += 1;
            self.mark(
                ctx,
                correction_kind::MARK,
                self.chunk.header.capture_ns,
                "residual",
            )?;
        }
        Ok(Step::Continue)
    }
}
