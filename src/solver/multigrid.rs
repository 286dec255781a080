//! Conjugate gradients preconditioned by one multigrid V-cycle (`--solver mg`, CPU; the GPU's twin,
//! same hierarchy and smoother in f32, is `crate::gpu::mrf`'s `mg` module).
//!
//! Why: on a prediction problem the unobserved holes are tens to hundreds of cells wide; Gauss–Seidel
//! needs O(D²) sweeps and Jacobi-PCG O(D) iterations to carry information across them. A V-cycle
//! moves it across the whole grid in one application, so the iteration count barely grows with the
//! grid (measured in `fieldmap bench --mrf` and `benches/PERFORMANCE.md`).
//!
//! Choices (docs/methods.md leaves the solver open):
//! * **Coarsening by 2×2 aggregation** with piecewise-constant prolongation `P` and restriction `Pᵀ`
//!   (sums over the aggregate). For `H = diag(d) + c·L_w`, `Pᵀ H P` is again of that form: the coarse
//!   diagonal is the sum of the four fine `d`, the coarse pair weights are the sums of the fine pair
//!   weights that cross between the two aggregates — axial `c(2 + 2w_d)`, diagonal `c·w_d` — so every
//!   level is a [`GridSystem`] and runs the same `kernels_ref` stencil kernels as the fine grid. This
//!   is exact Galerkin in the interior; along the last column/row of a grid with odd size the
//!   aggregates are 1 cell wide and the uniform coarse weights over-count their crossing pairs. That
//!   only changes the preconditioner (still symmetric positive definite), not the solution.
//! * Piecewise-constant coarse corrections are too small by about half for a Laplacian; the
//!   correction is scaled by [`CORRECTION_SCALE`] (Braess's over-correction). Measured on
//!   `prediction_system(1025)` to relative residual 1e-6: 26 iterations at scale 1.0, 19 at 1.5, 20 at
//!   1.8, 21 at 2.0 (Jacobi-CG: 535 iterations).
//! * Smoother: one 4-colour Gauss–Seidel sweep before (colours 0→3) and one after (3→0) the coarse
//!   correction: the V-cycle is then a symmetric operator, as CG's preconditioner must be.
//! * Coarsest level (≤ [`COARSEST_CELLS`] cells or a side ≤ 2): a sparse Cholesky factor from faer,
//!   computed once per solve.
//!
//! Work is counted in fine-grid stencil passes: a sweep or residual on a level of `m` cells counts
//! `m / n`; CG's vector updates and the restriction/prolongation (streaming, no stencil) are not
//! counted, as for the other solvers.

use std::time::Instant;

use crate::cpu::{Order, mrf_apply, mrf_residual, mrf_sweep};
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::Llt;
use faer::{MatMut, Side};
use kernels_ref::ordered::{dot, norm_sq};
use rayon::prelude::*;

use super::exact;
use super::system::{GridSystem, SolveOptions, SolveReport, SolverKind};
use crate::Result;

/// Scale of the coarse-grid correction.
pub const CORRECTION_SCALE: f64 = 1.5;

/// Stop coarsening at this many cells (the coarsest system is factored exactly).
pub const COARSEST_CELLS: usize = 4096;

/// One level: its system (the right-hand side is overwritten by each V-cycle), the correction `x`
/// (halo layout) and a residual buffer.
struct Level {
    sys: GridSystem,
    x: Vec<f64>,
    r: Vec<f64>,
}

/// The V-cycle preconditioner of a grid system.
pub struct VCycle {
    levels: Vec<Level>,
    coarsest: Llt<usize, f64>,
    /// Fine-grid stencil passes of one application.
    pub passes: f64,
}

/// The aggregated system one level down (its `b` is zero; V-cycles fill it).
pub fn coarsen(sys: &GridSystem) -> GridSystem {
    let (w, h) = (sys.width as usize, sys.height as usize);
    let (wc, hc) = (w.div_ceil(2), h.div_ceil(2));
    let mut d = vec![0.0; wc * hc];
    d.par_chunks_mut(wc).enumerate().for_each(|(kc, row)| {
        for k in 2 * kc..(2 * kc + 2).min(h) {
            for c in 0..w {
                row[c / 2] += sys.d[k * w + c];
            }
        }
    });
    let axial = sys.coupling * (2.0 + 2.0 * sys.w_diag);
    GridSystem {
        width: wc as u32,
        height: hc as u32,
        coupling: axial,
        w_diag: sys.coupling * sys.w_diag / axial,
        d,
        b: vec![0.0; wc * hc],
    }
}

impl VCycle {
    /// Build the hierarchy of `sys` (which must be SPD: see [`exact::assemble`]).
    pub fn new(sys: &GridSystem) -> Result<Self> {
        let n = sys.len() as f64;
        let mut levels = vec![level(GridSystem {
            b: vec![0.0; sys.len()],
            ..sys.clone()
        })];
        loop {
            let last = &levels[levels.len() - 1].sys;
            if last.len() <= COARSEST_CELLS || last.width <= 2 || last.height <= 2 {
                break;
            }
            let next = coarsen(last);
            levels.push(level(next));
        }
        let coarsest = exact::assemble(&levels[levels.len() - 1].sys)?
            .sp_cholesky(Side::Lower)
            .map_err(exact::llt_error)?;
        // Per non-coarsest level: two smoothing sweeps and one residual.
        let passes = levels[..levels.len() - 1]
            .iter()
            .map(|l| 3.0 * l.sys.len() as f64 / n)
            .sum();
        Ok(VCycle {
            levels,
            coarsest,
            passes,
        })
    }

    /// Levels, the fine grid included.
    pub fn depth(&self) -> usize {
        self.levels.len()
    }

    /// `z ≈ H⁻¹ r` by one V-cycle from `z = 0`.
    pub fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        self.levels[0].sys.b.copy_from_slice(r);
        cycle(&mut self.levels, &self.coarsest);
        let w = self.levels[0].sys.width as usize;
        z.copy_from_slice(&self.levels[0].x[w..w + r.len()]);
    }
}

fn level(sys: GridSystem) -> Level {
    let n = sys.len();
    let w = sys.width as usize;
    Level {
        sys,
        x: vec![0.0; n + 2 * w],
        r: vec![0.0; n],
    }
}

fn cycle(levels: &mut [Level], coarsest: &Llt<usize, f64>) {
    let (this, rest) = levels.split_first_mut().expect("a level");
    let w = this.sys.width as usize;
    let n = this.sys.len();
    this.x.fill(0.0);
    if rest.is_empty() {
        let x = &mut this.x[w..w + n];
        x.copy_from_slice(&this.sys.b);
        coarsest.solve_in_place(MatMut::from_column_major_slice_mut(x, n, 1));
        return;
    }
    let sys = &this.sys;
    mrf_sweep(
        &sys.params(0, 1.0),
        Order::Forward,
        &sys.d,
        &sys.b,
        &mut this.x,
    );
    mrf_residual(&sys.params(0, 1.0), &sys.d, &sys.b, &this.x, &mut this.r);
    // Restrict: the coarse right-hand side is the sum of the residual over each aggregate.
    let coarse = &mut rest[0];
    let (wc, h) = (coarse.sys.width as usize, sys.height as usize);
    let r = &this.r;
    coarse
        .sys
        .b
        .par_chunks_mut(wc)
        .enumerate()
        .for_each(|(kc, row)| {
            row.fill(0.0);
            for k in 2 * kc..(2 * kc + 2).min(h) {
                for c in 0..w {
                    row[c / 2] += r[k * w + c];
                }
            }
        });
    cycle(rest, coarsest);
    // Prolongate: every cell of an aggregate gets the aggregate's (scaled) correction.
    let xc = &rest[0].x[wc..];
    this.x[w..w + n]
        .par_chunks_mut(w)
        .enumerate()
        .for_each(|(k, row)| {
            let src = &xc[(k / 2) * wc..(k / 2 + 1) * wc];
            for (c, v) in row.iter_mut().enumerate() {
                *v += CORRECTION_SCALE * src[c / 2];
            }
        });
    let sys = &this.sys;
    mrf_sweep(
        &sys.params(0, 1.0),
        Order::Backward,
        &sys.d,
        &sys.b,
        &mut this.x,
    );
}

/// Solve `H x = b` by V-cycle-preconditioned CG from `x0` (zeros if `None`).
pub fn solve(
    sys: &GridSystem,
    x0: Option<&[f64]>,
    opts: &SolveOptions,
) -> Result<(Vec<f64>, SolveReport)> {
    let t = Instant::now();
    let mut mg = VCycle::new(sys)?;
    let n = sys.len();
    let w = sys.width as usize;
    let params = sys.params(0, 1.0);
    let mut x = vec![0.0; n + 2 * w];
    if let Some(x0) = x0 {
        x[w..w + n].copy_from_slice(&x0[..n]);
    }
    let mut r = vec![0.0; n];
    let (rr, bb) = mrf_residual(&params, &sys.d, &sys.b, &x, &mut r);
    let scale = if bb > 0.0 { bb.sqrt() } else { 1.0 };
    let mut rel = rr.sqrt() / scale;
    let mut passes = 1.0;
    let mut history = vec![(0, rel)];
    let mut z = vec![0.0; n];
    let mut p = vec![0.0; n + 2 * w];
    let mut q = vec![0.0; n];
    let mut rz = 0.0;
    let mut it = 0;
    while rel >= opts.tol && it < opts.max_iters {
        mg.apply(&r, &mut z);
        let rz_new = dot(&r, &z);
        let beta = if it == 0 { 0.0 } else { rz_new / rz };
        rz = rz_new;
        p[w..w + n]
            .par_iter_mut()
            .zip(&z)
            .for_each(|(p, z)| *p = z + beta * *p);
        let pq = mrf_apply(&params, &sys.d, &p, &mut q);
        passes += 1.0 + mg.passes;
        if pq <= 0.0 {
            break; // H is SPD: only p = 0 (an exact solution) gets here.
        }
        let alpha = rz / pq;
        x[w..w + n]
            .par_iter_mut()
            .zip(&p[w..w + n])
            .for_each(|(x, p)| *x += alpha * p);
        r.par_iter_mut().zip(&q).for_each(|(r, q)| *r -= alpha * q);
        rel = norm_sq(&r).sqrt() / scale;
        it += 1;
        history.push((it, rel));
    }
    // Report the true residual, not the recursive one.
    let (rr, _) = mrf_residual(&params, &sys.d, &sys.b, &x, &mut r);
    rel = rr.sqrt() / scale;
    passes += 1.0;
    Ok((
        x[w..w + n].to_vec(),
        SolveReport {
            kind: SolverKind::Mg,
            iterations: it,
            stencil_passes: passes.ceil() as usize,
            rel_residual: rel,
            converged: rel < opts.tol,
            seconds: t.elapsed().as_secs_f64(),
            history,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::exact::tests::random_system;
    use crate::solver::{cpu, exact::solve_exact};

    #[test]
    fn coarsening_is_galerkin_on_even_grids() {
        // On an even grid every aggregate is 2×2, so `Pᵀ H P xc` must equal `Pᵀ (H (P xc))` everywhere.
        // Tolerance 1e-6 relative: the stencil kernels take the coupling as f32 (`MrfParams`), and
        // the fine and coarse couplings round differently.
        let sys = random_system(16, 12, 3, 0.7);
        let coarse = coarsen(&sys);
        let (wc, hc) = (coarse.width as usize, coarse.height as usize);
        let mut rng = kernels_ref::rng::SplitMix64::new(9);
        let xc: Vec<f64> = (0..wc * hc).map(|_| rng.range(-1.0, 1.0)).collect();
        let w = sys.width as usize;
        let mut xf = vec![0.0; sys.len() + 2 * w];
        for k in 0..sys.height as usize {
            for c in 0..w {
                xf[w + k * w + c] = xc[(k / 2) * wc + c / 2];
            }
        }
        let mut hf = vec![0.0; sys.len()];
        mrf_apply(&sys.params(0, 1.0), &sys.d, &xf, &mut hf);
        let mut xch = vec![0.0; xc.len() + 2 * wc];
        xch[wc..wc + xc.len()].copy_from_slice(&xc);
        let mut hc_x = vec![0.0; xc.len()];
        mrf_apply(&coarse.params(0, 1.0), &coarse.d, &xch, &mut hc_x);
        for kc in 0..hc {
            for cc in 0..wc {
                let mut want = 0.0;
                for k in 2 * kc..2 * kc + 2 {
                    for c in 2 * cc..2 * cc + 2 {
                        want += hf[k * w + c];
                    }
                }
                let got = hc_x[kc * wc + cc];
                assert!(
                    (got - want).abs() < 1e-6 * (1.0 + want.abs()),
                    "aggregate ({cc},{kc}): Pᵀ H P x = {got}, Pᵀ H (P x) = {want}"
                );
            }
        }
    }

    #[test]
    fn reaches_the_exact_solution_on_odd_grids() {
        for (w, h, wd) in [(1, 1, 1.0), (3, 200, 0.0), (97, 61, 1.0), (130, 77, 0.5)] {
            let sys = random_system(w, h, 11 + w as u64, wd);
            let opts = SolveOptions {
                kind: SolverKind::Mg,
                tol: 1e-9,
                ..SolveOptions::default()
            };
            let (x, rep) = solve(&sys, None, &opts).unwrap();
            assert!(rep.converged, "{w}x{h}: {rep:?}");
            let exact = solve_exact(&sys).unwrap();
            let err = x
                .iter()
                .zip(&exact)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let scale = exact.iter().map(|v| v.abs()).fold(0.0, f64::max);
            assert!(err < 1e-6 * (1.0 + scale), "{w}x{h}: max error {err}");
            assert!(
                exact::rel_residual(&sys, &x) < 1e-8,
                "{w}x{h}: independent residual"
            );
        }
    }

    #[test]
    fn iterations_barely_grow_with_the_grid_unlike_jacobi_cg() {
        // Measured: 257² MG 15 iterations (77 passes), CG 167; 513² MG 18 (92), CG 291.
        let opts = SolveOptions {
            tol: 1e-6,
            ..SolveOptions::default()
        };
        let mut mg_iters = Vec::new();
        for n in [257, 513] {
            let sys = crate::bench::prediction_system(n, 5);
            let (_, cg) = cpu::solve(&sys, None, &opts).unwrap();
            let (_, mg) = solve(
                &sys,
                None,
                &SolveOptions {
                    kind: SolverKind::Mg,
                    ..opts
                },
            )
            .unwrap();
            assert!(cg.converged && mg.converged, "{n}: cg {cg:?}\nmg {mg:?}");
            assert!(
                mg.iterations <= 25,
                "{n}²: MG took {} iterations",
                mg.iterations
            );
            mg_iters.push((n, mg.iterations, mg.stencil_passes, cg.stencil_passes));
        }
        let (_, _, mg_passes, cg_passes) = mg_iters[1];
        assert!(
            2 * mg_passes < cg_passes,
            "513²: MG {mg_passes} passes vs Jacobi-CG {cg_passes} ({mg_iters:?})"
        );
    }
}
