//! llmctrl-control: the dynamical systems, integrators, costs and optimal-control experts.
//!
//! Everything later in the pipeline — the demonstrations, the rewards, the evaluation — uses
//! these dynamics and this integrator, so that "the expert's J" and "the model's J" are the
//! same number computed the same way.

// Index loops read like the textbook formulas they implement (a_ij k_j, Φ̇ = f_s Φ).
#![allow(clippy::needless_range_loop)]

pub mod cost;
pub mod experts;
pub mod expr;
pub mod integrators;
pub mod problem;
pub mod rollout;
pub mod system;
pub mod systems;
