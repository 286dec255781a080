//! The MAP-EM iteration's state and operations as a trait below its backends: the CPU's
//! (`super::hmm_mrf::CpuMapEm`) and the GPU's (`crate::gpu::hmm_mrf::GpuMapEm`) implement it, and
//! `super::hmm_mrf` drives either, so the GPU backend does not import the method.

use kernels_ref::types::HmmStats;

use crate::error::Result;

/// What a backend keeps of a MAP-EM run at the end: the parameters `(u, v)` and the E-step state
/// (counts, log-likelihood, ρ₁, observations) of every cell.
pub struct MapEmState {
    /// `(u, v) = (logit p01, logit p10)` per cell.
    pub uv: Vec<[f64; 2]>,
    /// The last E-step's statistics per cell.
    pub stats: Vec<HmmStats>,
}

/// The operations of one MAP-EM iteration, each a kernel with a CPU reference of the same name.
pub trait MapEmOps {
    /// `hmm_stats`: the E-step at the current parameters (ρ₁ of observed cells updated).
    fn e_step(&mut self) -> Result<()>;
    /// `hmm_mrf_grad`: gradient records at the current parameters.
    fn gradient(&mut self) -> Result<()>;
    /// `hmm_mrf_objective`: `[Σ data, Σ prior, Σ loglik, max |g|]` at `θ + α d`.
    fn objective(&mut self, alpha: f64) -> Result<[f64; 4]>;
    /// `hmm_mrf_step`: `θ ← θ + α d`.
    fn step(&mut self, alpha: f64) -> Result<()>;
    /// `[u, v, g_u, g_v]` of `cells` at the current parameters and last gradient (optimisation
    /// traces; the GPU reads its buffers back, so it is for a handful of cells in experiments).
    fn watch(&mut self, cells: &[usize]) -> Result<Vec<[f64; 4]>>;
    /// The final state.
    fn state(&mut self) -> Result<MapEmState>;
}
