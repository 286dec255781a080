//! Solvers of the sparse SPD systems `H x = b` of the MRF methods (docs/methods.md §C–§D):
//! `H = diag(d) + c·L_w` on a grid, `L_w` the weighted Laplacian of the first- or second-order
//! neighbourhood with free boundary. The CPU path ([`cpu`]) runs the `kernels_ref` stencil kernels in
//! f64; the GPU path (`crate::gpu::mrf`) runs their WGSL twins in f32 over row bands with halos.
//!
//! Three solvers: SOR with 4-colour ordering (ω = 1 is Gauss–Seidel; it needs O(D²) sweeps to carry
//! information across an unobserved hole of diameter D), conjugate gradients with the Jacobi
//! preconditioner (O(D) iterations; CPU and GPU), and conjugate gradients preconditioned by a
//! multigrid V-cycle ([`multigrid`]; CPU and GPU; iterations nearly independent of D). Work is counted
//! in stencil applications: one sweep = one CG iteration's matrix-vector product = one pass over the
//! grid.

pub mod cpu;
pub mod exact;
pub mod multigrid;
pub mod system;
pub mod variance;

use crate::evidence::Backend;

pub use system::{GridSystem, SolveOptions, SolveReport, SolverKind};

/// Solve on a backend. `max_tile_cells` forces smaller GPU tiles (tests of tiling).
pub fn solve_on(
    backend: Backend,
    sys: &GridSystem,
    x0: Option<&[f64]>,
    opts: &SolveOptions,
    max_tile_cells: Option<u64>,
) -> crate::Result<(Vec<f64>, SolveReport)> {
    match backend {
        Backend::Cpu => cpu::solve(sys, x0, opts),
        Backend::Gpu(g) => crate::gpu::mrf::solve_gpu(g, sys, x0, opts, max_tile_cells),
    }
}
