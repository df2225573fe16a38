//! Per-dimension min/max normalisation, as diffusion_policy's `LinearNormalizer` fits it in its
//! `limits` mode: each dimension's `[min, max]` from the training data is mapped linearly onto
//! `[out_min, out_max]` (DexCap: `[-0.999999, 0.999999]` for the actions), `x' = x * scale +
//! offset`. A dimension whose range is under `range_eps` (constant in the data) is only shifted, so
//! its value maps to the middle of the output range.

use serde::{Deserialize, Serialize};

/// DexCap's output range for the actions.
pub const DEXCAP_OUTPUT: (f32, f32) = (-0.999999, 0.999999);
/// diffusion_policy's default `range_eps`.
pub const RANGE_EPS: f32 = 1e-4;

/// The statistics a normaliser is fitted from, as a model's metadata file carries them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MinMaxStats {
    /// Smallest value of each dimension in the training data.
    pub min: Vec<f32>,
    /// Largest value of each dimension in the training data.
    pub max: Vec<f32>,
    /// The output range's lower end.
    #[serde(default = "default_out_min")]
    pub out_min: f32,
    /// The output range's upper end.
    #[serde(default = "default_out_max")]
    pub out_max: f32,
    /// Dimensions with a range below this are only shifted.
    #[serde(default = "default_eps")]
    pub range_eps: f32,
}

fn default_out_min() -> f32 {
    DEXCAP_OUTPUT.0
}
fn default_out_max() -> f32 {
    DEXCAP_OUTPUT.1
}
fn default_eps() -> f32 {
    RANGE_EPS
}

/// Statistics that cannot be used, naming the dimension.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NormalizeError {
    /// `min` and `max` differ in length, or are empty.
    #[error("normaliser: {min} minima and {max} maxima (one of each per dimension, at least one)")]
    Lengths {
        /// Minima given.
        min: usize,
        /// Maxima given.
        max: usize,
    },
    /// A bound is not finite, or min > max.
    #[error("normaliser: dimension {dim}: min {min}, max {max} (both finite, min <= max)")]
    Bounds {
        /// The dimension.
        dim: usize,
        /// Its minimum.
        min: f32,
        /// Its maximum.
        max: f32,
    },
    /// The output range is empty or not finite, or `range_eps` is negative.
    #[error("normaliser: output range [{out_min}, {out_max}] with range_eps {range_eps}")]
    Output {
        /// Lower end.
        out_min: f32,
        /// Upper end.
        out_max: f32,
        /// The epsilon.
        range_eps: f32,
    },
    /// Data whose length is not a multiple of the dimensions.
    #[error("normaliser: {got} values are not whole rows of {dims}")]
    Shape {
        /// Values given.
        got: usize,
        /// Dimensions per row.
        dims: usize,
    },
}

/// A fitted normaliser: `scale` and `offset` per dimension, in `f32` as the PyTorch original.
#[derive(Debug, Clone, PartialEq)]
pub struct MinMax {
    scale: Vec<f32>,
    offset: Vec<f32>,
}

impl MinMax {
    /// Fits the normaliser to `stats`.
    pub fn fit(stats: &MinMaxStats) -> Result<MinMax, NormalizeError> {
        let MinMaxStats {
            min,
            max,
            out_min,
            out_max,
            range_eps,
        } = stats;
        if min.len() != max.len() || min.is_empty() {
            return Err(NormalizeError::Lengths {
                min: min.len(),
                max: max.len(),
            });
        }
        let output_ok = out_min.is_finite() && out_max.is_finite() && out_min < out_max;
        let eps_ok = *range_eps >= 0.0 && range_eps.is_finite();
        if !(output_ok && eps_ok) {
            return Err(NormalizeError::Output {
                out_min: *out_min,
                out_max: *out_max,
                range_eps: *range_eps,
            });
        }
        let mut scale = Vec::with_capacity(min.len());
        let mut offset = Vec::with_capacity(min.len());
        for (dim, (&lo, &hi)) in min.iter().zip(max).enumerate() {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(NormalizeError::Bounds {
                    dim,
                    min: lo,
                    max: hi,
                });
            }
            let range = hi - lo;
            if range < *range_eps {
                scale.push(1.0);
                offset.push((out_max + out_min) / 2.0 - lo);
            } else {
                let s = (out_max - out_min) / range;
                scale.push(s);
                offset.push(out_min - s * lo);
            }
        }
        Ok(MinMax { scale, offset })
    }

    /// Dimensions per row.
    pub fn dims(&self) -> usize {
        self.scale.len()
    }

    fn check(&self, data: &[f32]) -> Result<(), NormalizeError> {
        if !data.len().is_multiple_of(self.dims()) {
            return Err(NormalizeError::Shape {
                got: data.len(),
                dims: self.dims(),
            });
        }
        Ok(())
    }

    /// Normalises whole rows of `data` in place.
    pub fn normalize(&self, data: &mut [f32]) -> Result<(), NormalizeError> {
        self.check(data)?;
        for row in data.chunks_exact_mut(self.dims()) {
            for ((x, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *x = *x * s + o;
            }
        }
        Ok(())
    }

    /// Undoes [`normalize`](Self::normalize) on whole rows of `data`, in place.
    pub fn unnormalize(&self, data: &mut [f32]) -> Result<(), NormalizeError> {
        self.check(data)?;
        for row in data.chunks_exact_mut(self.dims()) {
            for ((x, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *x = (*x - o) / s;
            }
        }
        Ok(())
    }
}
