//! The CPU solvers, in f64, built on the production stencil kernels of [`crate::cpu`] (`mrf_sweep`,
//! `mrf_residual`, `mrf_apply`: in place, bit-identical to the `kernels_ref` oracles) over the whole
//! grid as one band.

use std::time::Instant;

use crate::cpu::{Order, mrf_apply, mrf_residual, mrf_sweep};
use kernels_ref::ordered::{dot, norm_sq};
use rayon::prelude::*;

use super::system::{GridSystem, SolveOptions, SolveReport, SolverKind};

/// Solve `H x = b` from `x0` (zeros if `None`); returns `x` (row-major, no halo) and a report.
/// Errors only for [`SolverKind::Mg`] on a system that is not positive definite.
pub fn solve(
    sys: &GridSystem,
    x0: Option<&[f64]>,
    opts: &SolveOptions,
) -> crate::Result<(Vec<f64>, SolveReport)> {
    Ok(match opts.kind {
        SolverKind::Sor => sor(sys, x0, opts),
        SolverKind::Cg => cg(sys, x0, opts),
        SolverKind::Mg => return super::multigrid::solve(sys, x0, opts),
    })
}

fn with_halo(sys: &GridSystem, x0: Option<&[f64]>) -> Vec<f64> {
    let w = sys.width as usize;
    let mut x = vec![0.0; sys.len() + 2 * w];
    if let Some(x0) = x0 {
        x[w..w + sys.len()].copy_from_slice(&x0[..sys.len()]);
    }
    x
}

/// Relative residual of `x` (halo layout), and `r = b − Hx`.
fn residual(sys: &GridSystem, x: &[f64], r: &mut [f64]) -> f64 {
    let (rr, bb) = mrf_residual(&sys.params(0, 1.0), &sys.d, &sys.b, x, r);
    if bb > 0.0 {
        (rr / bb).sqrt()
    } else {
        rr.sqrt()
    }
}

fn sor(sys: &GridSystem, x0: Option<&[f64]>, opts: &SolveOptions) -> (Vec<f64>, SolveReport) {
    let t = Instant::now();
    let mut x = with_halo(sys, x0);
    let mut r = vec![0.0; sys.len()];
    let mut rel = residual(sys, &x, &mut r);
    let mut history = vec![(0, rel)];
    let mut it = 0;
    let every = opts.check_every.max(1);
    let params = sys.params(0, opts.omega);
    while rel >= opts.tol && it < opts.max_iters {
        mrf_sweep(&params, Order::Forward, &sys.d, &sys.b, &mut x);
        it += 1;
        if it % every == 0 || it == opts.max_iters {
            rel = residual(sys, &x, &mut r);
            history.push((it, rel));
        }
    }
    let w = sys.width as usize;
    let out = x[w..w + sys.len()].to_vec();
    let report = SolveReport {
        kind: SolverKind::Sor,
        iterations: it,
        stencil_passes: it,
        rel_residual: rel,
        converged: rel < opts.tol,
        seconds: t.elapsed().as_secs_f64(),
        history,
    };
    (out, report)
}

/// Jacobi-preconditioned conjugate gradients (matrix-free; the stencil is `mrf_apply`).
fn cg(sys: &GridSystem, x0: Option<&[f64]>, opts: &SolveOptions) -> (Vec<f64>, SolveReport) {
    let t = Instant::now();
    let n = sys.len();
    let w = sys.width as usize;
    let mut x = with_halo(sys, x0);
    let mut r = vec![0.0; n];
    let bnorm = norm_sq(&sys.b).sqrt();
    let scale = if bnorm > 0.0 { bnorm } else { 1.0 };
    let mut rel = residual(sys, &x, &mut r);
    // Jacobi preconditioner: the diagonal of H, d_i + c·Σ_j w_ij (fewer neighbours at the border).
    let inv_diag = diagonal(sys)
        .into_iter()
        .map(|h| 1.0 / h)
        .collect::<Vec<_>>();
    let mut z: Vec<f64> = r.par_iter().zip(&inv_diag).map(|(r, m)| r * m).collect();
    let mut p = vec![0.0; n + 2 * w];
    p[w..w + n].copy_from_slice(&z);
    let mut q = vec![0.0; n];
    let mut rz = dot(&r, &z);
    let mut history = vec![(0, rel)];
    let mut it = 0;
    let params = sys.params(0, 1.0);
    while rel >= opts.tol && it < opts.max_iters {
        let pq = mrf_apply(&params, &sys.d, &p, &mut q);
        if pq <= 0.0 {
            break; // H is SPD: only an exact solution (p = 0) gets here.
        }
        let alpha = rz / pq;
        x[w..w + n]
            .par_iter_mut()
            .zip(&p[w..w + n])
            .for_each(|(x, p)| *x += alpha * p);
        r.par_iter_mut().zip(&q).for_each(|(r, q)| *r -= alpha * q);
        let rr = norm_sq(&r);
        rel = rr.sqrt() / scale;
        it += 1;
        history.push((it, rel));
        if rel < opts.tol {
            break;
        }
        z.par_iter_mut()
            .zip(&r)
            .zip(&inv_diag)
            .for_each(|((z, r), m)| *z = r * m);
        let rz_new = dot(&r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        p[w..w + n]
            .par_iter_mut()
            .zip(&z)
            .for_each(|(p, z)| *p = z + beta * *p);
    }
    // The recursive residual drifts from the true one in long runs: report the true one.
    rel = residual(sys, &x, &mut r);
    let report = SolveReport {
        kind: SolverKind::Cg,
        iterations: it,
        stencil_passes: it + 2,
        rel_residual: rel,
        converged: rel < opts.tol,
        seconds: t.elapsed().as_secs_f64(),
        history,
    };
    (x[w..w + n].to_vec(), report)
}

/// The diagonal of `H`: `d_i + c·Σ_{j∈N_i} w_ij`.
pub fn diagonal(sys: &GridSystem) -> Vec<f64> {
    let (w, h) = (sys.width as i64, sys.height as i64);
    (0..sys.len())
        .into_par_iter()
        .map(|i| {
            let (c, k) = (i as i64 % w, i as i64 / w);
            let mut ws = 0.0;
            for dy in -1..=1i64 {
                for dx in -1..=1i64 {
                    if (dx, dy) == (0, 0) || c + dx < 0 || c + dx >= w || k + dy < 0 || k + dy >= h
                    {
                        continue;
                    }
                    ws += if dx != 0 && dy != 0 { sys.w_diag } else { 1.0 };
                }
            }
            sys.d[i] + sys.coupling * ws
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::exact::tests::random_system;

    /// Dense `H x` straight from the definition, as an independent oracle of the stencil.
    fn dense_apply(sys: &GridSystem, x: &[f64]) -> Vec<f64> {
        let (w, h) = (sys.width as i64, sys.height as i64);
        let mut y: Vec<f64> = sys.d.iter().zip(x).map(|(d, x)| d * x).collect();
        for k in 0..h {
            for c in 0..w {
                for (dx, dy) in [(1, 0), (0, 1), (1, 1), (-1, 1)] {
                    let (c2, k2) = (c + dx, k + dy);
                    if c2 < 0 || c2 >= w || k2 >= h {
                        continue;
                    }
                    let wij = if dx != 0 && dy != 0 { sys.w_diag } else { 1.0 };
                    let (i, j) = ((k * w + c) as usize, (k2 * w + c2) as usize);
                    let diff = sys.coupling * wij * (x[i] - x[j]);
                    y[i] += diff;
                    y[j] -= diff;
                }
            }
        }
        y
    }

    /// A tile job runs on however many threads its scheduler gave it (`--slurm-cpus 1`), the
    /// single-process run on all the machine's: their maps are compared bit for bit, so a solve's
    /// bits must not depend on the thread count (`kernels_ref::ordered`).
    #[test]
    fn every_solver_gives_the_same_bits_on_any_thread_count() {
        // More cells than one run of `ordered::CHUNK`, more rows than `ordered::ROWS`; neither a
        // multiple.
        let sys = random_system(301, 211, 17, 1.0);
        for kind in [SolverKind::Cg, SolverKind::Mg, SolverKind::Sor] {
            let opts = SolveOptions {
                kind,
                tol: 1e-10,
                max_iters: 400,
                check_every: 7,
                ..SolveOptions::default()
            };
            let runs: Vec<(Vec<u64>, usize)> = [1, 2, 3]
                .into_iter()
                .map(|threads| {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    let (x, rep) = pool.install(|| solve(&sys, None, &opts)).unwrap();
                    (x.iter().map(|v| v.to_bits()).collect(), rep.iterations)
                })
                .collect();
            assert!(runs[0].1 > 2, "{kind:?}: {} iterations", runs[0].1);
            for (threads, run) in [2, 3].into_iter().zip(&runs[1..]) {
                assert_eq!(
                    run.1, runs[0].1,
                    "{kind:?}: iterations on {threads} threads vs 1"
                );
                let differ = run.0.iter().zip(&runs[0].0).filter(|(a, b)| a != b).count();
                assert_eq!(
                    differ, 0,
                    "{kind:?}: {differ} cells' bits differ, {threads} threads vs 1"
                );
            }
        }
    }

    #[test]
    fn both_solvers_reach_the_tolerance_and_agree() {
        for (w, h, wd) in [(1, 1, 1.0), (13, 7, 1.0), (33, 65, 0.0), (40, 21, 0.5)] {
            let sys = random_system(w, h, 5 + w as u64, wd);
            let opts = SolveOptions {
                tol: 1e-9,
                check_every: 1,
                ..SolveOptions::default()
            };
            let (xc, rc) = solve(&sys, None, &opts).unwrap();
            let (xs, rs) = solve(
                &sys,
                None,
                &SolveOptions {
                    kind: SolverKind::Sor,
                    omega: 1.5,
                    ..opts
                },
            )
            .unwrap();
            assert!(
                rc.converged && rs.converged,
                "{w}x{h}: cg {rc:?} sor {rs:?}"
            );
            let hx = dense_apply(&sys, &xc);
            let err = hx
                .iter()
                .zip(&sys.b)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt()
                / sys.b.iter().map(|b| b * b).sum::<f64>().sqrt();
            assert!(
                err < 1e-8,
                "{w}x{h}: dense residual of the CG solution {err}"
            );
            let diff = xc
                .iter()
                .zip(&xs)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(diff < 1e-6, "{w}x{h}: CG and SOR differ by {diff}");
        }
    }

    #[test]
    fn cg_needs_far_fewer_passes_than_gauss_seidel_across_a_hole() {
        // Data only on the left and right columns; the middle must be interpolated.
        let (w, h) = (64u32, 16u32);
        let n = (w * h) as usize;
        let mut d = vec![1e-4; n];
        let mut b = vec![0.0; n];
        for k in 0..h as usize {
            d[k * w as usize] = 1.0;
            b[k * w as usize] = 3.0;
            d[k * w as usize + w as usize - 1] = 1.0;
            b[k * w as usize + w as usize - 1] = -3.0;
        }
        let sys = GridSystem {
            width: w,
            height: h,
            coupling: 2.0,
            w_diag: 1.0,
            d,
            b,
        };
        let opts = SolveOptions {
            tol: 1e-6,
            check_every: 1,
            ..SolveOptions::default()
        };
        let (_, cg) = solve(&sys, None, &opts).unwrap();
        let (_, gs) = solve(
            &sys,
            None,
            &SolveOptions {
                kind: SolverKind::Sor,
                omega: 1.0,
                ..opts
            },
        )
        .unwrap();
        assert!(
            cg.converged && gs.converged,
            "cg {} gs {}",
            cg.rel_residual,
            gs.rel_residual
        );
        assert!(
            gs.stencil_passes > 10 * cg.stencil_passes,
            "GS {} vs CG {} passes",
            gs.stencil_passes,
            cg.stencil_passes
        );
    }
}
