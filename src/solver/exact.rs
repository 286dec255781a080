//! Exact (direct) solution of the grid systems `H x = b`, `H = diag(d) + c·L_w` (docs/methods.md §C–§D),
//! by a sparse Cholesky factorisation `P H Pᵀ = L Lᵀ` from `faer`.
//!
//! Why: the iterative solvers of [`super::cpu`] and the GPU path stop at a tolerance; a direct solve
//! is the oracle they are tested against ("variant `exact`" of C.5), and its factor is the starting
//! point of the posterior variance `diag(H⁻¹)` ([`super::variance`]).
//!
//! Choices:
//! * [`assemble`] writes the full symmetric `H` in compressed sparse columns directly from the stencil
//!   (no triplet sort): column `j` holds cell `j` and its grid neighbours in increasing index order,
//!   ≤ 9 entries (≤ 5 when `w_diag = 0`: zero diagonal pairs are left out of the pattern, which keeps
//!   the fill of a first-order neighbourhood down). The factorisation reads only the lower triangle.
//! * Ordering: faer's approximate minimum degree (AMD), the fill-reducing ordering faer ships. On a
//!   2-D grid nested dissection would give the optimal `O(N log N)` fill; AMD (not compared here) is
//!   good enough that 1000×1000 factors in seconds.
//! * faer picks a simplicial or supernodal factorisation by its flop-ratio heuristic; large grids get
//!   the supernodal (BLAS-3) one.
//! * Size limit [`EXACT_MAX_CELLS`]: the factor of a 2-D grid grows like `N log N`; at 10⁶ cells it
//!   takes ≈ 0.9 GB peak and 7–9 s (2 shared cores), which is where an exact oracle stops being cheap.
//! * Errors instead of panics: a malformed system (lengths, non-finite or negative values) or one that
//!   is not positive definite gives [`crate::Error::Param`]. Positive definiteness is checked up front
//!   structurally (the grid is connected through its axial pairs, so `H` is SPD iff some `d_i > 0`
//!   when `c > 0`, or every `d_i > 0` when `c = 0`) and again by the factorisation's pivots.
//!
//! [`rel_residual`] measures `‖b − Hx‖/‖b‖` by its own pair loop — neither through [`assemble`] nor
//! through the `kernels_ref` kernels — so it is an independent check of both.

use faer::linalg::solvers::Solve;
use faer::sparse::linalg::LltError;
use faer::sparse::{SparseColMat, SymbolicSparseColMat};
use faer::{MatMut, Side};

use super::GridSystem;
use crate::{Error, Result};

/// Largest grid (cells) [`solve_exact`] accepts: beyond it the Cholesky factor outgrows "cheap oracle"
/// (≈ 0.9 GB and 7–9 s at 10⁶ cells).
pub const EXACT_MAX_CELLS: usize = 1_000_000;

/// Checks that `sys` describes a well-formed symmetric positive definite system; `need_b` also checks
/// the right-hand side.
pub(crate) fn validate(sys: &GridSystem, need_b: bool) -> Result<()> {
    let n = sys.width as usize * sys.height as usize;
    if n == 0 {
        return Err(Error::Param(format!(
            "grid system of {}×{} cells is empty",
            sys.width, sys.height
        )));
    }
    if sys.d.len() != n {
        return Err(Error::Param(format!(
            "grid system: {} data precisions for {n} cells",
            sys.d.len()
        )));
    }
    if need_b && sys.b.len() != n {
        return Err(Error::Param(format!(
            "grid system: {} right-hand sides for {n} cells",
            sys.b.len()
        )));
    }
    if !(sys.coupling.is_finite() && sys.coupling >= 0.0) {
        return Err(Error::Param(format!(
            "grid system: coupling {} must be finite and ≥ 0",
            sys.coupling
        )));
    }
    if !(sys.w_diag.is_finite() && sys.w_diag >= 0.0) {
        return Err(Error::Param(format!(
            "grid system: diagonal weight {} must be finite and ≥ 0",
            sys.w_diag
        )));
    }
    if let Some(i) = sys.d.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
        return Err(Error::Param(format!(
            "grid system: data precision d[{i}] = {} must be finite and ≥ 0",
            sys.d[i]
        )));
    }
    if let Some(i) = need_b
        .then(|| sys.b.iter().position(|v| !v.is_finite()))
        .flatten()
    {
        return Err(Error::Param(format!(
            "grid system: right-hand side b[{i}] = {} is not finite",
            sys.b[i]
        )));
    }
    let spd = if sys.coupling > 0.0 {
        sys.d.iter().any(|v| *v > 0.0)
    } else {
        sys.d.iter().all(|v| *v > 0.0)
    };
    if !spd {
        return Err(Error::Param(
            "grid system is singular (not positive definite): no cell carries a data precision d > 0 \
             to pin the Laplacian's constant mode"
                .into(),
        ));
    }
    Ok(())
}

/// `H = diag(diag_extra + d) + c·L_w` of a `width × height` grid, full symmetric CSC; the caller has
/// validated the sizes. `diag_extra` (same length, or empty) is added to the diagonal: the variance
/// module uses it to build principal submatrices of a larger grid's `H`.
pub(crate) fn assemble_parts(
    width: usize,
    height: usize,
    coupling: f64,
    w_diag: f64,
    d: &[f64],
    diag_extra: &[f64],
) -> SparseColMat<usize, f64> {
    let n = width * height;
    let per_col = if w_diag > 0.0 { 9 } else { 5 };
    let mut col_ptr = Vec::with_capacity(n + 1);
    let mut row_idx = Vec::with_capacity(n * per_col);
    let mut val = Vec::with_capacity(n * per_col);
    col_ptr.push(0);
    for k in 0..height {
        for c in 0..width {
            let j = k * width + c;
            let mut wsum = 0.0;
            let mut diag_pos = 0;
            for dy in -1..=1isize {
                for dx in -1..=1isize {
                    let (c2, k2) = (c as isize + dx, k as isize + dy);
                    if c2 < 0 || k2 < 0 || c2 >= width as isize || k2 >= height as isize {
                        continue;
                    }
                    let i = k2 as usize * width + c2 as usize;
                    if (dx, dy) == (0, 0) {
                        diag_pos = val.len();
                        row_idx.push(i);
                        val.push(0.0);
                        continue;
                    }
                    let w = if dx != 0 && dy != 0 { w_diag } else { 1.0 };
                    if w == 0.0 {
                        continue;
                    }
                    wsum += w;
                    row_idx.push(i);
                    val.push(-coupling * w);
                }
            }
            let extra = diag_extra.get(j).copied().unwrap_or(0.0);
            val[diag_pos] = d[j] + extra + coupling * wsum;
            col_ptr.push(val.len());
        }
    }
    // The pattern is sorted and in bounds by construction; `new_checked` re-verifies it.
    let symbolic = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
    SparseColMat::new(symbolic, val)
}

/// The full symmetric matrix `H = diag(d) + c·L_w` of `sys` in compressed sparse columns (≤ 9 entries
/// per column; diagonal pairs are left out of the pattern when `w_diag = 0`). Cell `i` is row/column `i`
/// (row-major, row 0 south). Errors if `sys` is malformed or not positive definite.
pub fn assemble(sys: &GridSystem) -> Result<SparseColMat<usize, f64>> {
    validate(sys, false)?;
    Ok(assemble_parts(
        sys.width as usize,
        sys.height as usize,
        sys.coupling,
        sys.w_diag,
        &sys.d,
        &[],
    ))
}

/// Maps a faer Cholesky failure to the crate's error.
pub(crate) fn llt_error(e: LltError) -> Error {
    match e {
        LltError::Numeric(e) => Error::Param(format!(
            "grid system is not numerically positive definite ({e:?})"
        )),
        LltError::Generic(e) => Error::Param(format!("sparse Cholesky failed: {e:?}")),
    }
}

/// Solves `H x = b` exactly (to rounding) by a sparse Cholesky factorisation with AMD ordering.
///
/// Errors ([`crate::Error::Param`]): a malformed system, more than [`EXACT_MAX_CELLS`] cells, or a
/// matrix that is not positive definite.
pub fn solve_exact(sys: &GridSystem) -> Result<Vec<f64>> {
    validate(sys, true)?;
    let n = sys.len();
    if n > EXACT_MAX_CELLS {
        return Err(Error::Param(format!(
            "exact solve of {n} cells exceeds the limit of {EXACT_MAX_CELLS}"
        )));
    }
    let h = assemble(sys)?;
    let llt = h.sp_cholesky(Side::Lower).map_err(llt_error)?;
    let mut x = sys.b.clone();
    llt.solve_in_place(MatMut::from_column_major_slice_mut(&mut x, n, 1));
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(Error::Param(format!(
            "exact solve produced a non-finite value at cell {i}: the system is too ill-conditioned"
        )));
    }
    Ok(x)
}

/// `‖b − Hx‖₂ / ‖b‖₂` (or `‖Hx‖₂` when `b = 0`), computed by a direct loop over the grid's pairs —
/// independent of [`assemble`] and of the `kernels_ref` stencils. `NaN` if `x`, `d` or `b` does not
/// have one value per cell.
pub fn rel_residual(sys: &GridSystem, x: &[f64]) -> f64 {
    let n = sys.len();
    if x.len() != n || sys.d.len() != n || sys.b.len() != n {
        return f64::NAN;
    }
    let (w, h) = (sys.width as usize, sys.height as usize);
    // r = b − diag(d) x − c Σ_pairs w_ij (x_i − x_j)(e_i − e_j)
    let mut r: Vec<f64> = (0..n).map(|i| sys.b[i] - sys.d[i] * x[i]).collect();
    for k in 0..h {
        for c in 0..w {
            let i = k * w + c;
            // Each unordered pair once: east, north, north-east, north-west.
            let mut pair = |j: usize, wij: f64| {
                let f = sys.coupling * wij * (x[i] - x[j]);
                r[i] -= f;
                r[j] += f;
            };
            if c + 1 < w {
                pair(i + 1, 1.0);
            }
            if k + 1 < h {
                pair(i + w, 1.0);
                if c + 1 < w {
                    pair(i + w + 1, sys.w_diag);
                }
                if c > 0 {
                    pair(i + w - 1, sys.w_diag);
                }
            }
        }
    }
    let rr: f64 = r.iter().map(|v| v * v).sum();
    let bb: f64 = sys.b.iter().map(|v| v * v).sum();
    if bb > 0.0 {
        (rr / bb).sqrt()
    } else {
        rr.sqrt()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::solver::cpu::solve;
    use crate::solver::{SolveOptions, SolverKind};
    use kernels_ref::rng::SplitMix64;

    /// A random SPD grid system, shared by the solver tests: data precisions in
    /// [0.2, 3), 30 % of them nearly zero ("unobserved", 1e-3), right-hand sides in [−5, 5), c = 2.
    pub(crate) fn random_system(w: u32, h: u32, seed: u64, w_diag: f64) -> GridSystem {
        let mut rng = SplitMix64::new(seed);
        let n = (w * h) as usize;
        let d: Vec<f64> = (0..n)
            .map(|_| {
                if rng.uniform() < 0.3 {
                    1e-3
                } else {
                    rng.range(0.2, 3.0)
                }
            })
            .collect();
        let b: Vec<f64> = (0..n).map(|_| rng.range(-5.0, 5.0)).collect();
        GridSystem {
            width: w,
            height: h,
            coupling: 2.0,
            w_diag,
            d,
            b,
        }
    }

    const SHAPES: [(u32, u32, f64); 6] = [
        (1, 1, 1.0),
        (13, 7, 1.0),
        (13, 7, 0.0),
        (97, 61, 1.0),
        (97, 61, 0.0),
        (40, 21, 0.5),
    ];

    #[test]
    fn exact_solution_has_tiny_residual() {
        for (w, h, wd) in SHAPES {
            let sys = random_system(w, h, 11 + u64::from(w), wd);
            let x = solve_exact(&sys).unwrap();
            let rel = rel_residual(&sys, &x);
            eprintln!("exact {w}x{h} w_diag {wd}: rel residual {rel:.3e}");
            assert!(rel < 1e-12, "{w}x{h} w_diag {wd}: rel residual {rel}");
            // The oracle itself must notice a wrong answer.
            let mut y = x.clone();
            y[(w * h / 2) as usize] += 1e-6;
            assert!(rel_residual(&sys, &y) > 1e-10, "{w}x{h}: residual blind");
        }
    }

    #[test]
    fn assemble_matches_the_residual_oracle() {
        // H x from the assembled matrix equals b − r(x) of the independent pair loop.
        for (w, h, wd) in SHAPES {
            let sys = random_system(w, h, 3, wd);
            let hm = assemble(&sys).unwrap();
            let x: Vec<f64> = {
                let mut rng = SplitMix64::new(9);
                (0..sys.len()).map(|_| rng.normal()).collect()
            };
            let mut hx = vec![0.0; sys.len()];
            let (sym, val) = hm.parts();
            for (j, xj) in x.iter().enumerate() {
                for p in sym.col_ptr()[j]..sym.col_ptr()[j + 1] {
                    hx[sym.row_idx()[p]] += val[p] * xj;
                }
            }
            let probe = GridSystem { b: hx, ..sys };
            let rel = rel_residual(&probe, &x);
            assert!(rel < 1e-14, "{w}x{h} w_diag {wd}: {rel}");
            let max_col = (0..probe.len())
                .map(|j| sym.col_ptr()[j + 1] - sym.col_ptr()[j])
                .max()
                .unwrap();
            assert!(max_col <= if wd > 0.0 { 9 } else { 5 });
        }
    }

    #[test]
    fn iterative_solvers_match_exact() {
        for (w, h, wd) in SHAPES {
            let sys = random_system(w, h, 5 + u64::from(w), wd);
            let xe = solve_exact(&sys).unwrap();
            let scale = xe.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let opts = SolveOptions {
                tol: 1e-9,
                check_every: 1,
                ..SolveOptions::default()
            };
            for (kind, omega) in [
                (SolverKind::Sor, 1.5),
                (SolverKind::Cg, 1.0),
                (SolverKind::Mg, 1.0),
            ] {
                let (x, rep) = solve(
                    &sys,
                    None,
                    &SolveOptions {
                        kind,
                        omega,
                        ..opts
                    },
                )
                .unwrap();
                let rel = rel_residual(&sys, &x);
                let err = x
                    .iter()
                    .zip(&xe)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max)
                    / scale;
                eprintln!(
                    "{kind:?} {w}x{h} w_diag {wd}: {} its, rel residual {rel:.2e}, rel max error {err:.2e}",
                    rep.iterations
                );
                assert!(rep.converged, "{kind:?} {w}x{h}: {rep:?}");
                assert!(rel <= 1e-6, "{kind:?} {w}x{h}: rel residual {rel}");
                assert!(err < 1e-6, "{kind:?} {w}x{h}: rel max error {err}");
            }
        }
    }

    #[test]
    fn bad_systems_are_errors_not_panics() {
        let good = random_system(4, 3, 1, 1.0);
        let cases = [
            GridSystem {
                d: vec![1.0; 5],
                ..good.clone()
            },
            GridSystem {
                b: vec![],
                ..good.clone()
            },
            GridSystem {
                width: 0,
                d: vec![],
                b: vec![],
                ..good.clone()
            },
            GridSystem {
                coupling: f64::NAN,
                ..good.clone()
            },
            GridSystem {
                w_diag: -1.0,
                ..good.clone()
            },
            // Pure Laplacian: singular.
            GridSystem {
                d: vec![0.0; 12],
                ..good.clone()
            },
            // No coupling, one zero precision: singular.
            GridSystem {
                coupling: 0.0,
                d: (0..12).map(|i| if i == 7 { 0.0 } else { 1.0 }).collect(),
                ..good.clone()
            },
        ];
        for sys in cases {
            assert!(matches!(solve_exact(&sys), Err(Error::Param(_))), "{sys:?}");
        }
        let big = GridSystem {
            width: 1001,
            height: 1000,
            coupling: 1.0,
            w_diag: 1.0,
            d: vec![1.0; 1_001_000],
            b: vec![0.0; 1_001_000],
        };
        assert!(matches!(solve_exact(&big), Err(Error::Param(_))));
        assert!(rel_residual(&good, &[1.0]).is_nan());
    }
}
