//! A simulated group of robot joints (one Franka arm with its LEAP hand, or any [`Limits`]) that
//! follows position commands the way a real joint-position-controlled robot does, so control
//! loops run closed loop without hardware:
//!
//! - a command takes effect `latency_s` after it was sent (the bus and the robot's own cycle);
//! - each joint then tracks it with a bandwidth of `bandwidth_hz` (desired velocity
//!   `2 pi bandwidth (target - q)`, lowered near the target to what can stop there), saturated at
//!   the joint's velocity and acceleration limits, without overshoot;
//! - joints stop at their position limits;
//! - the measured positions carry Gaussian noise of `position_noise_rad`, from a generator seeded
//!   with `seed`, so a run is the same for the same seed and command sequence.
//!
//! Physics advances in steps of `dt_s`. Nothing allocates after [`JointPlant::new`].

use dexflow_kinematics::rng::unit;

use crate::motion::{Limits, MotionError};

/// Settings of the simulated joints.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantConfig {
    /// Delay from a command to its effect, s.
    pub latency_s: f64,
    /// Position tracking bandwidth, Hz.
    pub bandwidth_hz: f64,
    /// Standard deviation of the measurement noise on positions, rad.
    pub position_noise_rad: f64,
    /// Physics step, s.
    pub dt_s: f64,
    /// Seed of the measurement noise.
    pub seed: u64,
}

impl Default for PlantConfig {
    fn default() -> Self {
        PlantConfig {
            latency_s: 0.02,
            bandwidth_hz: 8.0,
            position_noise_rad: 1e-4,
            dt_s: 0.001,
            seed: 1,
        }
    }
}

/// Commands in flight at most; more (faster than `latency_s / PENDING`) drop the oldest.
pub const PENDING: usize = 32;

/// The simulated joints.
#[derive(Debug, Clone)]
pub struct JointPlant {
    limits: Limits,
    config: PlantConfig,
    time: f64,
    q: Vec<f64>,
    v: Vec<f64>,
    /// The command in effect.
    target: Vec<f64>,
    /// Commands in flight: effect times and targets (a ring of `PENDING`).
    due: [f64; PENDING],
    pending: Vec<f64>,
    head: usize,
    len: usize,
    dropped: u64,
    rng: u64,
    spare: Option<f64>,
}

impl JointPlant {
    /// Joints at rest at `start` (within the limits) at time 0.
    pub fn new(
        limits: Limits,
        config: PlantConfig,
        start: &[f64],
    ) -> Result<JointPlant, MotionError> {
        limits.validate()?;
        let bad = |why: String| MotionError::Limits {
            joint: "(plant)".into(),
            why,
        };
        if !(config.dt_s.is_finite() && config.dt_s > 0.0) {
            return Err(bad(format!("dt_s {} must be positive", config.dt_s)));
        }
        if !(config.latency_s.is_finite() && config.latency_s >= 0.0) {
            return Err(bad(format!(
                "latency_s {} must be non-negative",
                config.latency_s
            )));
        }
        if !(config.bandwidth_hz.is_finite() && config.bandwidth_hz > 0.0) {
            return Err(bad(format!(
                "bandwidth_hz {} must be positive",
                config.bandwidth_hz
            )));
        }
        if !(config.position_noise_rad.is_finite() && config.position_noise_rad >= 0.0) {
            return Err(bad(format!(
                "position_noise_rad {} must be non-negative",
                config.position_noise_rad
            )));
        }
        let n = limits.dofs();
        let mut plant = JointPlant {
            q: vec![0.0; n],
            v: vec![0.0; n],
            target: vec![0.0; n],
            due: [0.0; PENDING],
            pending: vec![0.0; n * PENDING],
            head: 0,
            len: 0,
            dropped: 0,
            rng: config.seed,
            spare: None,
            time: 0.0,
            limits,
            config,
        };
        plant.limits.check("the start", start, true)?;
        plant.q.copy_from_slice(start);
        plant.target.copy_from_slice(start);
        Ok(plant)
    }

    /// The simulation time, s.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// The limits.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Commands dropped because too many were in flight.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Sends a position command now; it takes effect `latency_s` later. A command that is not
    /// finite or outside the limits is refused (as the robot's own controller refuses it), and the
    /// joints go on with the command before.
    pub fn command(&mut self, target: &[f64]) -> Result<(), MotionError> {
        self.limits.check("the command", target, true)?;
        if self.len == PENDING {
            self.head = (self.head + 1) % PENDING;
            self.len -= 1;
            self.dropped += 1;
        }
        let slot = (self.head + self.len) % PENDING;
        let n = self.limits.dofs();
        self.due[slot] = self.time + self.config.latency_s;
        self.pending[slot * n..(slot + 1) * n].copy_from_slice(target);
        self.len += 1;
        Ok(())
    }

    /// Advances the physics to `until` (s), in steps of `dt_s`.
    pub fn advance(&mut self, until: f64) {
        let dt = self.config.dt_s;
        let n = self.limits.dofs();
        let gain = 2.0 * std::f64::consts::PI * self.config.bandwidth_hz;
        while self.time + dt <= until + 1e-12 {
            self.time += dt;
            // Commands that have arrived.
            while self.len > 0 && self.due[self.head] <= self.time + 1e-12 {
                let h = self.head;
                self.target
                    .copy_from_slice(&self.pending[h * n..(h + 1) * n]);
                self.head = (self.head + 1) % PENDING;
                self.len -= 1;
            }
            for j in 0..n {
                let (vmax, amax) = (self.limits.velocity[j], self.limits.acceleration[j]);
                // A desired velocity that can still stop at the target braking at half the
                // acceleration limit (sqrt(a |e|)): where it meets the linear law, at
                // |e| = a / gain^2, the linear law's deceleration (gain^2 |e|) is the limit itself,
                // so the joint never overshoots.
                let e = self.target[j] - self.q[j];
                let braking = (amax * e.abs()).sqrt();
                let want = (gain * e).clamp(-braking, braking).clamp(-vmax, vmax);
                let a = ((want - self.v[j]) / dt).clamp(-amax, amax);
                self.v[j] += a * dt;
                self.q[j] += self.v[j] * dt;
                let (lo, hi) = (self.limits.lower[j], self.limits.upper[j]);
                if self.q[j] <= lo || self.q[j] >= hi {
                    self.q[j] = self.q[j].clamp(lo, hi);
                    self.v[j] = 0.0;
                }
            }
        }
    }

    /// The true joint positions and velocities.
    pub fn state(&self) -> (&[f64], &[f64]) {
        (&self.q, &self.v)
    }

    /// The measured positions (true plus noise) into `out`; velocities are reported as they are.
    pub fn measure(&mut self, out: &mut [f64]) {
        let sd = self.config.position_noise_rad;
        for (j, o) in out.iter_mut().enumerate().take(self.q.len()) {
            let z = self.gaussian();
            *o = self.q[j] + sd * z;
        }
    }

    /// A standard normal draw (Box-Muller, both values used).
    fn gaussian(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let u = unit(&mut self.rng).max(1e-300);
        let v = unit(&mut self.rng);
        let r = (-2.0 * u.ln()).sqrt();
        let (s, c) = (2.0 * std::f64::consts::PI * v).sin_cos();
        self.spare = Some(r * s);
        r * c
    }
}
