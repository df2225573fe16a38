//! Seeded, smooth, allocation-free jitter: the small unsteadiness of a human body and of a
//! tracking camera, the same for the same seed.

use core::f64::consts::TAU;

/// A small seeded random generator (SplitMix64), for drawing the tremor's parameters once.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let u = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * u
    }
}

/// Partials per channel: enough that the sum does not look periodic over an episode.
const PARTIALS: usize = 3;

/// One smooth scalar signal of zero mean: a sum of sinusoids with seeded frequencies and phases,
/// scaled so its RMS is the requested amplitude.
#[derive(Debug, Clone, Copy, Default)]
pub struct Tremor {
    omega: [f64; PARTIALS],
    phase: [f64; PARTIALS],
    amp: [f64; PARTIALS],
}

impl Tremor {
    /// A channel of RMS `rms`, with frequencies drawn in `[f_lo, f_hi]` Hz.
    pub fn new(rng: &mut SplitMix64, rms: f64, f_lo: f64, f_hi: f64) -> Self {
        let mut t = Tremor::default();
        let mut power = 0.0;
        for k in 0..PARTIALS {
            t.omega[k] = TAU * rng.uniform(f_lo, f_hi);
            t.phase[k] = rng.uniform(0.0, TAU);
            // Lower partials carry more of the motion, as in a 1/f spectrum.
            t.amp[k] = 1.0 / (k + 1) as f64;
            power += 0.5 * t.amp[k] * t.amp[k];
        }
        let scale = if power > 0.0 { rms / power.sqrt() } else { 0.0 };
        for a in &mut t.amp {
            *a *= scale;
        }
        t
    }

    /// The value at `t_s` seconds.
    pub fn at(&self, t_s: f64) -> f64 {
        let mut v = 0.0;
        for k in 0..PARTIALS {
            v += self.amp[k] * (self.omega[k] * t_s + self.phase[k]).sin();
        }
        v
    }
}

/// Three channels, for a position or a small rotation vector.
#[derive(Debug, Clone, Copy, Default)]
pub struct Tremor3 {
    channels: [Tremor; 3],
}

impl Tremor3 {
    /// Three independent channels of RMS `rms` each.
    pub fn new(rng: &mut SplitMix64, rms: f64, f_lo: f64, f_hi: f64) -> Self {
        Self {
            channels: [
                Tremor::new(rng, rms, f_lo, f_hi),
                Tremor::new(rng, rms, f_lo, f_hi),
                Tremor::new(rng, rms, f_lo, f_hi),
            ],
        }
    }
    /// The vector at `t_s` seconds.
    pub fn at(&self, t_s: f64) -> glam::DVec3 {
        glam::DVec3::new(
            self.channels[0].at(t_s),
            self.channels[1].at(t_s),
            self.channels[2].at(t_s),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_gives_one_signal_of_the_requested_size() {
        let make = |seed| Tremor::new(&mut SplitMix64::new(seed), 0.002, 0.3, 3.0);
        let (a, b, c) = (make(1), make(1), make(2));
        let n = 20_000;
        let mut power = 0.0;
        for k in 0..n {
            let t = k as f64 * 0.01;
            assert_eq!(a.at(t), b.at(t));
            power += a.at(t) * a.at(t);
        }
        let rms = (power / n as f64).sqrt();
        assert!((rms - 0.002).abs() < 0.0004, "rms {rms}");
        assert!((1..100).any(|k| a.at(k as f64 * 0.1) != c.at(k as f64 * 0.1)));
        let silent = Tremor::new(&mut SplitMix64::new(3), 0.0, 0.3, 3.0);
        assert_eq!(silent.at(1.234), 0.0);
    }
}
