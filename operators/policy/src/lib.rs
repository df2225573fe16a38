//! DexCap's policy side, the parts that are numerics rather than networks: the DDIM sampler of the
//! diffusion policy ([`ddim`]), the per-dimension min/max normalisation of observations and actions
//! ([`normalize`]), and the controller's rule for when to query the policy again ([`requery`]).
//! Numbers from the paper and DexCap's code are in `shared/reference/DOMAIN.md`.

pub mod ddim;
pub mod model;
pub mod normalize;
pub mod requery;
