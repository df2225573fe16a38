//! splitmix64: the small deterministic generator behind the IK's restart seeds, the benchmark's
//! target sets and the tests' samples (reproducible for a seed; not for cryptography).

/// The next 64 random bits of the generator whose state is `state`.
#[inline]
pub fn next_u64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A number uniform in [0, 1).
#[inline]
pub fn unit(state: &mut u64) -> f64 {
    (next_u64(state) >> 11) as f64 / (1u64 << 53) as f64
}
