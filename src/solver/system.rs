//! The grid systems the solvers take and what they report: the types below the solvers' backends
//! (the CPU's [`super::cpu`] and the GPU's `crate::gpu::mrf` both take them; [`super::solve_on`]
//! dispatches between them), so no backend imports the dispatcher.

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
