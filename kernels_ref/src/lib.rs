//! CPU reference of every fieldmap WGSL kernel.
//!
//! One file per kernel, with the stem of its shader: `src/<k>.rs` mirrors `shaders/<k>.wgsl` and
//! exports `pub fn <k>`. These functions are the `--backend cpu` path and the oracles of the GPU
//! parity tests, so they follow the shader's structure (one loop iteration per invocation) rather than
//! idiomatic Rust. No wgpu dependency: reference tests run on machines with no adapter.
//!
//! Host-side preparation that both backends share (e.g. turning range readings into [`types::Beam`]
//! records) lives here too, so both backends consume byte-identical inputs.

pub mod beam_evidence;
pub mod beams;
pub mod grf_update;
pub mod hmm_em;
pub mod hmm_mrf_grad;
pub mod hmm_mrf_objective;
pub mod hmm_mrf_step;
pub mod hmm_stats;
pub mod mg_coarse_solve;
pub mod mg_direction;
pub mod mg_dot;
pub mod mg_prolong;
pub mod mg_restrict;
pub mod mrf_apply;
pub mod mrf_cg_direction;
pub mod mrf_cg_scalars;
pub mod mrf_cg_step;
pub mod mrf_common;
pub mod mrf_residual;
pub mod mrf_sweep;
pub mod ordered;
pub mod reduce_sum;
pub mod rng;
pub mod types;

pub use beam_evidence::{beam_evidence, traverse};
pub use grf_update::grf_update;
pub use hmm_em::hmm_em;
pub use hmm_mrf_grad::hmm_mrf_grad;
pub use hmm_mrf_objective::hmm_mrf_objective;
pub use hmm_mrf_step::hmm_mrf_step;
pub use hmm_stats::hmm_stats;
pub use mg_coarse_solve::mg_coarse_solve;
pub use mg_direction::mg_direction;
pub use mg_dot::mg_dot;
pub use mg_prolong::mg_prolong;
pub use mg_restrict::mg_restrict;
pub use mrf_apply::mrf_apply;
pub use mrf_cg_direction::mrf_cg_direction;
pub use mrf_cg_scalars::mrf_cg_scalars;
pub use mrf_cg_step::mrf_cg_step;
pub use mrf_residual::mrf_residual;
pub use mrf_sweep::mrf_sweep;
pub use reduce_sum::reduce_sum;
