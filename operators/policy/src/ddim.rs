//! DDIM sampling (Song et al., "Denoising Diffusion Implicit Models"), computed the way diffusers'
//! `DDIMScheduler` computes it for DexCap's diffusion policy, in `f32` like the PyTorch original:
//!
//! - betas from the schedule: `squaredcos_cap_v2` (Nichol & Dhariwal's cosine schedule,
//!   `abar(s) = cos^2(((s + 0.008) / 1.008) pi/2)`, `beta_i = min(1 - abar((i+1)/T) / abar(i/T),
//!   0.999)`, computed in `f64` and rounded to `f32` as diffusers does) or `linear`;
//! - `alphabar_t = prod_{i<=t} (1 - beta_i)`, accumulated in `f32`;
//! - inference timesteps with "leading" spacing: `(0..n) * (T / n)` reversed, plus `steps_offset`
//!   (T = 100, n = 10 gives 90, 80, ..., 0);
//! - one step from `t` to `t_prev = t - T / n` (eta = 0, so deterministic):
//!   `x0 = (x_t - sqrt(1 - a_t) eps) / sqrt(a_t)`, clipped to `[-r, r]`;
//!   `x_prev = sqrt(a_prev) x0 + sqrt(1 - a_prev) eps`, with `a_prev = 1` past the first step when
//!   `set_alpha_to_one`. As in diffusers, the epsilon of the direction term is the network's, not
//!   one recomputed from the clipped `x0`.
//!
//! Nothing here allocates after [`Ddim::new`].

use serde::{Deserialize, Serialize};

/// How the betas are spaced over the training timesteps.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema, Default,
)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// The cosine schedule (DexCap's).
    #[default]
    SquaredcosCapV2,
    /// Evenly spaced from `beta_start` to `beta_end`.
    Linear,
}

/// What the network predicts.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema, Default,
)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    /// The noise (DexCap's).
    #[default]
    Epsilon,
    /// The clean sample.
    Sample,
}

/// The scheduler's settings, named as in diffusers' `DDIMScheduler`; the defaults are DexCap's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct DdimConfig {
    /// Diffusion steps the network was trained with.
    pub num_train_timesteps: u32,
    /// Denoising steps per query.
    pub num_inference_steps: u32,
    /// The beta schedule.
    pub beta_schedule: BetaSchedule,
    /// First beta of the `linear` schedule.
    pub beta_start: f64,
    /// Last beta of the `linear` schedule.
    pub beta_end: f64,
    /// Clip the predicted clean sample to `[-clip_sample_range, clip_sample_range]`.
    pub clip_sample: bool,
    /// See `clip_sample`.
    pub clip_sample_range: f32,
    /// Use alphabar = 1 for the step past timestep 0 (else alphabar at 0).
    pub set_alpha_to_one: bool,
    /// Added to every inference timestep.
    pub steps_offset: u32,
    /// What the network predicts.
    pub prediction_type: PredictionType,
    /// DDIM's eta; only 0 (deterministic sampling, DexCap's) is supported.
    pub eta: f64,
}

impl Default for DdimConfig {
    fn default() -> Self {
        DdimConfig {
            num_train_timesteps: 100,
            num_inference_steps: 10,
            beta_schedule: BetaSchedule::SquaredcosCapV2,
            beta_start: 0.0001,
            beta_end: 0.02,
            clip_sample: true,
            clip_sample_range: 1.0,
            set_alpha_to_one: true,
            steps_offset: 0,
            prediction_type: PredictionType::Epsilon,
            eta: 0.0,
        }
    }
}

/// A scheduler setting that cannot be used, with the field named.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DdimError {
    /// A field is out of its range.
    #[error("ddim: `{field}` = {value}: {why}")]
    Invalid {
        /// The field.
        field: &'static str,
        /// Its value.
        value: String,
        /// What it must be.
        why: &'static str,
    },
    /// A buffer has the wrong length.
    #[error("ddim: {what} has {got} values, the sample has {expected}")]
    Length {
        /// Which buffer.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The sample's length.
        expected: usize,
    },
    /// A timestep that is not one of the inference timesteps.
    #[error("ddim: timestep {0} is not one of the inference timesteps")]
    Timestep(u32),
}

fn invalid(field: &'static str, value: impl ToString, why: &'static str) -> DdimError {
    DdimError::Invalid {
        field,
        value: value.to_string(),
        why,
    }
}

/// The DDIM sampler: the schedule's alphabar and the inference timesteps.
#[derive(Debug, Clone)]
pub struct Ddim {
    config: DdimConfig,
    alphas_cumprod: Vec<f32>,
    final_alpha_cumprod: f32,
    timesteps: Vec<u32>,
    step_ratio: u32,
}

impl Ddim {
    /// The sampler for `config`, checked.
    pub fn new(config: DdimConfig) -> Result<Ddim, DdimError> {
        let t = config.num_train_timesteps;
        let n = config.num_inference_steps;
        if t == 0 {
            return Err(invalid("num_train_timesteps", t, "must be at least 1"));
        }
        if n == 0 || n > t {
            return Err(invalid(
                "num_inference_steps",
                n,
                "must be between 1 and num_train_timesteps",
            ));
        }
        if config.eta != 0.0 {
            return Err(invalid(
                "eta",
                config.eta,
                "only 0 (deterministic DDIM, as DexCap samples) is supported",
            ));
        }
        if !(config.clip_sample_range.is_finite() && config.clip_sample_range > 0.0) {
            return Err(invalid(
                "clip_sample_range",
                config.clip_sample_range,
                "must be finite and positive",
            ));
        }
        let step_ratio = t / n;
        let last = (n - 1) * step_ratio + config.steps_offset;
        if last >= t {
            return Err(invalid(
                "steps_offset",
                config.steps_offset,
                "puts the first inference timestep at or past num_train_timesteps",
            ));
        }
        let betas: Vec<f32> = match config.beta_schedule {
            BetaSchedule::SquaredcosCapV2 => {
                let abar = |s: f64| {
                    ((s + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                        .cos()
                        .powi(2)
                };
                (0..t)
                    .map(|i| {
                        let (t1, t2) = (i as f64 / t as f64, (i + 1) as f64 / t as f64);
                        (1.0 - abar(t2) / abar(t1)).min(0.999) as f32
                    })
                    .collect()
            }
            BetaSchedule::Linear => {
                let (a, b) = (config.beta_start, config.beta_end);
                if !(a.is_finite() && b.is_finite() && 0.0 < a && a <= b && b < 1.0) {
                    return Err(invalid(
                        "beta_start",
                        format!("{a} (beta_end {b})"),
                        "the linear schedule needs 0 < beta_start <= beta_end < 1",
                    ));
                }
                (0..t)
                    .map(|i| {
                        let f = if t > 1 {
                            i as f64 / (t - 1) as f64
                        } else {
                            0.0
                        };
                        (a + (b - a) * f) as f32
                    })
                    .collect()
            }
        };
        let mut alphas_cumprod = Vec::with_capacity(t as usize);
        let mut acc = 1.0f32;
        for beta in &betas {
            acc *= 1.0 - beta;
            alphas_cumprod.push(acc);
        }
        let final_alpha_cumprod = if config.set_alpha_to_one {
            1.0
        } else {
            alphas_cumprod[0]
        };
        let timesteps = (0..n)
            .rev()
            .map(|k| k * step_ratio + config.steps_offset)
            .collect();
        Ok(Ddim {
            config,
            alphas_cumprod,
            final_alpha_cumprod,
            timesteps,
            step_ratio,
        })
    }

    /// The settings.
    pub fn config(&self) -> &DdimConfig {
        &self.config
    }

    /// The inference timesteps, in the order they are run (90, 80, ..., 0 for DexCap).
    pub fn timesteps(&self) -> &[u32] {
        &self.timesteps
    }

    /// alphabar at training timestep `t`.
    pub fn alpha_cumprod(&self, t: u32) -> f32 {
        self.alphas_cumprod[t as usize]
    }

    /// alphabar after the step from `t` (1 past the last step when `set_alpha_to_one`).
    pub fn alpha_cumprod_prev(&self, t: u32) -> f32 {
        match t.checked_sub(self.step_ratio) {
            Some(p) => self.alphas_cumprod[p as usize],
            None => self.final_alpha_cumprod,
        }
    }

    /// One denoising step at timestep `t`: `sample` (x_t) becomes x_{t_prev}, in place, from the
    /// network's `model_output` at (x_t, t).
    pub fn step(&self, model_output: &[f32], t: u32, sample: &mut [f32]) -> Result<(), DdimError> {
        if model_output.len() != sample.len() {
            return Err(DdimError::Length {
                what: "the model output",
                got: model_output.len(),
                expected: sample.len(),
            });
        }
        if !self.timesteps.contains(&t) {
            return Err(DdimError::Timestep(t));
        }
        let a_t = self.alpha_cumprod(t);
        let a_prev = self.alpha_cumprod_prev(t);
        let (sqrt_a, sqrt_b) = (a_t.sqrt(), (1.0 - a_t).sqrt());
        let (sqrt_a_prev, sqrt_b_prev) = (a_prev.sqrt(), (1.0 - a_prev).sqrt());
        let r = self.config.clip_sample_range;
        for (x, m) in sample.iter_mut().zip(model_output) {
            let (mut x0, eps) = match self.config.prediction_type {
                PredictionType::Epsilon => ((*x - sqrt_b * m) / sqrt_a, *m),
                PredictionType::Sample => (*m, (*x - sqrt_a * m) / sqrt_b),
            };
            if self.config.clip_sample {
                x0 = x0.clamp(-r, r);
            }
            *x = sqrt_a_prev * x0 + sqrt_b_prev * eps;
        }
        Ok(())
    }

    /// The whole query: from the initial noise in `sample`, every inference step in turn, the
    /// network called as `model(x_t, t, output)`; `output` is the caller's buffer, as long as the
    /// sample. A network error ends the loop and is returned.
    pub fn sample<E>(
        &self,
        sample: &mut [f32],
        output: &mut [f32],
        mut model: impl FnMut(&[f32], u32, &mut [f32]) -> Result<(), E>,
    ) -> Result<(), SampleError<E>> {
        if output.len() != sample.len() {
            return Err(SampleError::Ddim(DdimError::Length {
                what: "the output buffer",
                got: output.len(),
                expected: sample.len(),
            }));
        }
        for &t in &self.timesteps {
            model(sample, t, output).map_err(SampleError::Model)?;
            self.step(output, t, sample).map_err(SampleError::Ddim)?;
        }
        Ok(())
    }
}

/// Why [`Ddim::sample`] stopped.
#[derive(Debug, thiserror::Error)]
pub enum SampleError<E> {
    /// The scheduler refused a buffer.
    #[error(transparent)]
    Ddim(DdimError),
    /// The network failed.
    #[error("the noise-prediction network failed: {0}")]
    Model(E),
}
