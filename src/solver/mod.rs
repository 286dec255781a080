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
pub mod variance;

use crate::evidence::Backend;

use kernels_ref::types::MrfParams;

/// A grid system `(diag(d) + c·L_w) x = b`.
#[derive(Debug, Clone, PartialEq)]
pub struct GridSystem {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `c = 2β`.
    pub coupling: f64,
    /// Weight of diagonal pairs (0 for a first-order neighbourhood).
    pub w_diag: f64,
    /// Diagonal data precision per cell (row-major, row 0 south), ≥ 0; `d + c·Σw > 0` everywhere.
    pub d: Vec<f64>,
    /// Right-hand side per cell.
    pub b: Vec<f64>,
}

impl GridSystem {
    /// Kernel parameters for the whole grid as one band.
    pub fn params(&self, colour: u32, omega: f64) -> MrfParams {
        MrfParams {
            width: self.width,
            height: self.height,
            row0: 0,
            rows: self.height,
            colour,
            omega: omega as f32,
            coupling: self.coupling as f32,
            w_diag: self.w_diag as f32,
        }
    }
    /// Cells.
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }
    /// Never: a system has at least one cell.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Which iterative solver.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SolverKind {
    /// Successive over-relaxation with 4-colour ordering (ω from the options; 1 = Gauss–Seidel).
    Sor,
    /// Conjugate gradients, Jacobi-preconditioned.
    Cg,
    /// Conjugate gradients preconditioned by an aggregation multigrid V-cycle (both backends).
    Mg,
}

/// How to solve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SolveOptions {
    /// Solver.
    pub kind: SolverKind,
    /// SOR relaxation factor.
    pub omega: f64,
    /// Stop when `‖b − Hx‖₂ / ‖b‖₂` is below this.
    pub tol: f64,
    /// Give up after this many sweeps / iterations.
    pub max_iters: usize,
    /// Test convergence every this many sweeps (SOR; CG tests every iteration on the CPU).
    pub check_every: usize,
}

impl Default for SolveOptions {
    fn default() -> Self {
        SolveOptions {
            kind: SolverKind::Cg,
            omega: 1.0,
            tol: 1e-6,
            max_iters: 100_000,
            check_every: 10,
        }
    }
}

/// What a solve did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SolveReport {
    /// Solver used.
    pub kind: SolverKind,
    /// Sweeps (SOR) or iterations (CG) done.
    pub iterations: usize,
    /// Stencil applications (the unit of work): sweeps, or CG iterations (+1 for the initial residual).
    pub stencil_passes: usize,
    /// Final relative residual `‖b − Hx‖ / ‖b‖`.
    pub rel_residual: f64,
    /// Whether `rel_residual < tol`.
    pub converged: bool,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// `(iteration, relative residual)` at each convergence test.
    pub history: Vec<(usize, f64)>,
}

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
