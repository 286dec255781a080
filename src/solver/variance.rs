//! Posterior marginal variance `diag(H⁻¹)` of the Gaussian MRF (docs/methods.md B.4, D.2 "optional
//! posterior variance"): `H = diag(d) + c·L_w` is the posterior precision, so `s_i² = (H⁻¹)_ii`.
//!
//! Two routes:
//!
//! * [`variance_exact`]: one sparse Cholesky factorisation `P H Pᵀ = L Lᵀ` (faer, AMD ordering,
//!   simplicial so that `L` is available column by column) followed by the **Takahashi selected
//!   inversion**: the entries of `Z = H⁻¹` on the pattern of `L` satisfy, column `j` from last to first,
//!   `Z_ij = (δ_ij / L_jj − Σ_{k>j, L_kj≠0} Z_ik L_kj) / L_jj` for `i ∈ {j} ∪ struct(L_:j)`, and every
//!   `Z_ik` on the right lies on the pattern again (the rows of a column of `L` form a clique of the
//!   filled graph). Cost `O(Σ_j |L_:j|²)`, the order of the factorisation itself, memory `2·nnz(L)`.
//!   The alternative, `N` solves `H x = e_i`, costs `O(N·nnz(L))` — ≈ 10⁴× more at 200×200 — and
//!   serves only as a test cross-check here. faer has no selected inversion of its own, so it is
//!   written out below. The recursion is sequential; [`VARIANCE_EXACT_MAX_CELLS`] = 250 000
//!   (500×500) keeps it an oracle of seconds and a few hundred MB. Measured (release, 2 shared
//!   cores): 150×150 ≈ 0.4 s, 200×200 ≈ 0.6–0.9 s, 500×500 ≈ 10–13 s (`nnz(L)` ≈ 12·10⁶).
//!
//! * [`variance_local`]: a parallel approximation for grids of any size. The grid is tiled into
//!   [`LOCAL_BLOCK`]² blocks; for each block the window "block + `radius` cells on every side"
//!   (clipped to the grid) is cut out and the variance of the block's own cells is the exact
//!   `diag((H_WW)⁻¹)` (same Cholesky + Takahashi) of the window's **principal submatrix** `H_WW`:
//!   the window's cells keep their full diagonal, including the coupling to dropped neighbours.
//!   Statistically `(H_WW)⁻¹ = Cov(x_W | x_outside)`: the outside is treated as known. Since
//!   `(H⁻¹)_WW = (H_WW − H_WO H_OO⁻¹ H_OW)⁻¹ ⪰ (H_WW)⁻¹` (Schur complement, Loewner order), this is a
//!   **lower bound**: it never over-estimates a variance, and it grows monotonically to the exact
//!   value as `radius` grows (the grid's own border is exact: windows are clipped to it, and there the
//!   free boundary is the true one). The opposite closure — drop the outside cells *and* their
//!   couplings, a free boundary at the window edge — gives a window precision `F ⪯` the exact marginal
//!   precision (the dropped energy terms are sums of squares, minimised over the outside values), hence
//!   an **upper bound**; it is much worse wherever a window holds no observation (only `λ` pins it,
//!   `~1/(λ·|W|)`). [`variance_local_bounds`] returns both; [`variance_local`] the lower bound, the
//!   better estimate by far (table below). Identical window shapes share one AMD ordering, symbolic
//!   factorisation and [`TakahashiPlan`]; windows whose diagonal is uniform share the whole block;
//!   windows run in parallel (rayon), memory `O(window fill)` per thread. Measured time at the
//!   default radius (2 shared cores, before the plan): 150×150 ≈ 0.25 s, 500×500 ≈ 1.3–2.8 s,
//!   1000×1000 ≈ 6–11 s. The plan halved the inversion's share: 1 024 random 32 × 32 windows with
//!   diagonal pairs, one thread, 1.80 → 0.83 s (2026-12-25); the numeric factorisation (faer's) is
//!   now about half of what is left.
//!
//! ## Measured error of [`variance_local`]
//!
//! Relative error `(s² − ŝ²) / s²` against [`variance_exact`], `B = 16`, printed by the tests
//! `variance_local_error_is_bounded` and `variance_local_bounds_enclose_exact`:
//! "pred" = a 150×150 prediction system, 60 % of cells observed in blobs (`d = 1`; the top 60 % of a
//! smooth random field), the rest unobserved (`d = λ = 1e-4`), `c = 2`, `w_diag = 1`; "random" = 97×61
//! random precisions in [0.2, 3) with 30 % at 1e-3, `c = 2`, `w_diag = 1`.
//!
//! | system | radius | median | 95 % | max    | observed: median / max | unobserved: median / max |
//! |--------|--------|--------|------|--------|------------------------|--------------------------|
//! | pred   | 4      | 0.43 % | 27 % | 44 %   | 0.14 % / 7.0 %         | 13 % / 44 %              |
//! | pred   | 8      | 0.058 %| 16 % | 29 %   | 0.006 % / 3.0 %        | 6.3 % / 29 %             |
//! | pred   | 16     | 0.0075 %| 6.1 %| 15 %  | 8·10⁻⁵ % / 1.1 %       | 1.5 % / 15 %             |
//! | random | 4      | 0.039 %| 0.40 %| 1.0 % |                        |                          |
//! | random | 8      | 1.1·10⁻³ % | 0.011 % | 0.038 % |               |                          |
//! | random | 16     | 5·10⁻⁷ % | 10⁻⁵ % | 3·10⁻⁵ % |                |                          |
//!
//! (For scale: the Jacobi bound `1/h_ii` is off by a median 29 %, max 83 % on "pred"; the free-window
//! upper bound at radius 8 by a median 0.074 % but up to a relative error of 240 in large holes.)
//!
//! Where the error lives: observed cells and any system whose correlation length is short converge
//! geometrically in `radius`. Cells inside large unobserved regions do not: there the posterior
//! correlation spans the whole hole and the variance grows like the log of its size, so a window
//! smaller than the hole under-estimates it by up to tens of percent (and more on larger maps with
//! larger holes: max 48 % at 200×200, 59 % at 500×500 with the same generator). Such cells have
//! `p̂ ≈ 0.5` anyway; where their variance matters, use a radius of the order of the hole size, or
//! [`variance_exact`] on maps within its limit.
//!
//! Default radius [`DEFAULT_LOCAL_RADIUS`] = 8: of the measured radii 4, 8, 16 the smallest whose
//! median error is below 1 % on observed cells *and* below 10 % on unobserved cells of "pred"
//! (radius 4 fails the latter, 13 %). The test asserts, at the default radius on "pred", a median
//! below [`LOCAL_MEDIAN_BOUND`] (0.1 %) and a maximum below [`LOCAL_MAX_BOUND`] (35 %), besides the
//! lower/upper bound property on every cell.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::prelude::Reborrow;
use faer::sparse::SparseColMat;
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::linalg::cholesky::{
    CholeskySymbolicParams, SymbolicCholesky, SymbolicCholeskyRaw, SymmetricOrdering,
    factorize_symbolic_cholesky,
};
use faer::{Par, Side};
use rayon::prelude::*;

use super::GridSystem;
use super::exact::{assemble_parts, llt_error, validate};
use crate::{Error, Result};

/// Largest grid (cells) [`variance_exact`] accepts (500×500). The selected inversion is sequential
/// and keeps two copies of the factor; at this size it takes ≈ 10 s and ≈ 300 MB, as far as an oracle
/// should go (it grows like `N^1.5`) — use [`variance_local`] beyond.
pub const VARIANCE_EXACT_MAX_CELLS: usize = 250_000;

/// Side (cells) of the square blocks of [`variance_local`].
pub const LOCAL_BLOCK: usize = 16;

/// Default margin (cells) of [`variance_local`]: of the measured radii 4, 8, 16 the smallest with a
/// median relative error below 1 % on observed and below 10 % on unobserved cells of the module docs'
/// prediction system.
pub const DEFAULT_LOCAL_RADIUS: usize = 8;

/// Bound on the median relative error of [`variance_local`] at [`DEFAULT_LOCAL_RADIUS`] on the
/// module docs' prediction system (asserted by a test).
pub const LOCAL_MEDIAN_BOUND: f64 = 1e-3;

/// Bound on the maximum relative error of [`variance_local`] at [`DEFAULT_LOCAL_RADIUS`] on the
/// module docs' prediction system (asserted by a test).
pub const LOCAL_MAX_BOUND: f64 = 0.35;

/// AMD ordering and simplicial symbolic factorisation of `h` (only its lower triangle is read).
fn symbolic_simplicial(h: &SparseColMat<usize, f64>) -> Result<SymbolicCholesky<usize>> {
    factorize_symbolic_cholesky(
        h.symbolic(),
        Side::Lower,
        SymmetricOrdering::Amd,
        CholeskySymbolicParams {
            supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SIMPLICIAL,
            ..Default::default()
        },
    )
    .map_err(|e| Error::Param(format!("sparse Cholesky analysis failed: {e:?}")))
}

/// A window shape's symbolic factorisation and the [`TakahashiPlan`] of its pattern, shared by
/// every window of that shape.
struct ShapeFactor {
    symbolic: SymbolicCholesky<usize>,
    plan: TakahashiPlan,
}

impl ShapeFactor {
    fn new(h: &SparseColMat<usize, f64>) -> Result<Self> {
        let symbolic = symbolic_simplicial(h)?;
        let SymbolicCholeskyRaw::Simplicial(simp) = symbolic.raw() else {
            return Err(Error::Param(
                "internal: selected inversion needs a simplicial factor".into(),
            ));
        };
        let plan = TakahashiPlan::new(simp.col_ptr(), simp.row_idx())?;
        Ok(ShapeFactor { symbolic, plan })
    }
}

/// `diag(h⁻¹)` in `h`'s own ordering, from a simplicial symbolic factorisation of `h`'s pattern;
/// with `plan` (that pattern's) the selected inversion reads only the entries it needs.
fn diag_inverse(
    h: &SparseColMat<usize, f64>,
    symbolic: &SymbolicCholesky<usize>,
    plan: Option<&TakahashiPlan>,
) -> Result<Vec<f64>> {
    let SymbolicCholeskyRaw::Simplicial(simp) = symbolic.raw() else {
        return Err(Error::Param(
            "internal: selected inversion needs a simplicial factor".into(),
        ));
    };
    let mut l = vec![0.0; symbolic.len_val()];
    let req = symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default());
    let mut mem = MemBuffer::try_new(req)
        .map_err(|_| Error::Param("out of memory for the Cholesky workspace".into()))?;
    symbolic
        .factorize_numeric_llt::<f64>(
            &mut l,
            h.rb(),
            Side::Lower,
            LltRegularization::default(),
            Par::Seq,
            MemStack::new(&mut mem),
            Default::default(),
        )
        .map_err(|e| llt_error(e.into()))?;
    let zdiag = match plan {
        Some(plan) => takahashi_diag_planned(simp.col_ptr(), simp.row_idx(), &l, plan),
        None => takahashi_diag(simp.col_ptr(), simp.row_idx(), &l),
    };
    let n = zdiag.len();
    let mut out = vec![0.0; n];
    match symbolic.perm() {
        // Permuted row i is original row fwd[i].
        Some(perm) => {
            for (i, &orig) in perm.arrays().0.iter().enumerate() {
                out[orig] = zdiag[i];
            }
        }
        None => out.copy_from_slice(&zdiag),
    }
    if let Some(i) = out.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
        return Err(Error::Param(format!(
            "variance of cell {i} is {}: the system is too ill-conditioned",
            out[i]
        )));
    }
    Ok(out)
}

/// Takahashi selected inversion: the diagonal of `(L Lᵀ)⁻¹` from `L` in CSC (rows sorted, the diagonal
/// first in each column, the pattern closed under elimination — as faer's simplicial factor is).
fn takahashi_diag(col_ptr: &[usize], row_idx: &[usize], l: &[f64]) -> Vec<f64> {
    let n = col_ptr.len() - 1;
    // z holds Z = (L Lᵀ)⁻¹ on the pattern of L (lower triangle), filled from the last column back.
    let mut z = vec![0.0; l.len()];
    // Dense workspaces over all rows, zero outside the current column's pattern P = struct(L_:j):
    // x = L_Pj scattered, mask = 1 on P, y accumulates y_r = Σ_b Z[r, r_b] L[r_b, j] for r ∈ P.
    let (mut x, mut mask, mut y) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    for j in (0..n).rev() {
        let (s, e) = (col_ptr[j], col_ptr[j + 1]);
        debug_assert_eq!(row_idx[s], j, "diagonal first");
        let ljj = l[s];
        let rows = &row_idx[s + 1..e];
        let vals = &l[s + 1..e];
        for (&r, &v) in rows.iter().zip(vals) {
            x[r] = v;
            mask[r] = 1.0;
        }
        // For c = r_a ∈ P, column c of Z holds Z[c, c] and Z[r, c] for r ∈ struct(L_:c) ⊇ P ∩ (c, n):
        // its entries on P feed y_c (times x_r) and y_r (times L_cj); off P, x and mask are 0.
        // Branch-free gather/scatter instead of a sorted merge.
        for (&c, &lc) in rows.iter().zip(vals) {
            let (cs, ce) = (col_ptr[c], col_ptr[c + 1]);
            let mut acc = z[cs] * lc;
            for (&r, &zrc) in row_idx[cs + 1..ce].iter().zip(&z[cs + 1..ce]) {
                acc += zrc * x[r];
                y[r] += zrc * lc * mask[r];
            }
            y[c] += acc;
        }
        let mut sum = 0.0;
        for (a, (&r, &v)) in rows.iter().zip(vals).enumerate() {
            let zij = -y[r] / ljj;
            z[s + 1 + a] = zij;
            sum += v * zij;
            x[r] = 0.0;
            mask[r] = 0.0;
            y[r] = 0.0;
        }
        z[s] = (1.0 / ljj - sum) / ljj;
    }
    (0..n).map(|j| z[col_ptr[j]]).collect()
}

/// Where [`takahashi_diag`]'s recursion reads `Z`, precomputed for one pattern (a window shape's,
/// shared by all its windows): for column `j` with off-diagonal rows `P = (r_0 < … < r_{m−1})` and
/// each `a`, the storage positions of rows `r_{a+1} … r_{m−1}` in column `r_a` — they all lie there,
/// as `P ∩ (r_a, n) ⊆ struct(L_:r_a)` (the clique property). Columns in the recursion's order, last
/// first; `Σ_j m_j (m_j − 1) / 2` positions (≈ 0.2 M for a 32 × 32 window with diagonal pairs).
/// The generic recursion scans all of column `r_a`, most of it off `P`, through dense masks; with
/// the plan the window blocks of [`variance_local`] skip those terms, which multiply exact zeros,
/// so the result is the same to the bit (tested) at half the time.
struct TakahashiPlan {
    pos: Vec<u32>,
}

impl TakahashiPlan {
    fn new(col_ptr: &[usize], row_idx: &[usize]) -> Result<Self> {
        let n = col_ptr.len() - 1;
        if row_idx.len() > u32::MAX as usize {
            return Err(Error::Param("internal: factor too large for a plan".into()));
        }
        let mut pos = Vec::new();
        for j in (0..n).rev() {
            let rows = &row_idx[col_ptr[j] + 1..col_ptr[j + 1]];
            for (a, &c) in rows.iter().enumerate() {
                let base = col_ptr[c] + 1;
                let col = &row_idx[base..col_ptr[c + 1]];
                let mut k = 0;
                for &r in &rows[a + 1..] {
                    while k < col.len() && col[k] < r {
                        k += 1;
                    }
                    if col.get(k) != Some(&r) {
                        return Err(Error::Param(
                            "internal: factor pattern not closed under elimination".into(),
                        ));
                    }
                    pos.push((base + k) as u32);
                    k += 1;
                }
            }
        }
        Ok(TakahashiPlan { pos })
    }
}

/// [`takahashi_diag`] reading `Z` through `plan` (that pattern's [`TakahashiPlan`]): the same
/// operations in the same order, less the terms that multiply an exact zero of the dense masks.
fn takahashi_diag_planned(
    col_ptr: &[usize],
    row_idx: &[usize],
    l: &[f64],
    plan: &TakahashiPlan,
) -> Vec<f64> {
    let n = col_ptr.len() - 1;
    let mut z = vec![0.0; l.len()];
    // y over P's own positions (the generic version's y restricted to P).
    let mut y: Vec<f64> = Vec::new();
    let mut next = 0;
    for j in (0..n).rev() {
        let (s, e) = (col_ptr[j], col_ptr[j + 1]);
        let ljj = l[s];
        let rows = &row_idx[s + 1..e];
        let vals = &l[s + 1..e];
        let m = rows.len();
        y.clear();
        y.resize(m, 0.0);
        for (a, (&c, &lc)) in rows.iter().zip(vals).enumerate() {
            let run = &plan.pos[next..next + (m - a - 1)];
            next += m - a - 1;
            let mut acc = z[col_ptr[c]] * lc;
            for ((&p, &lb), yb) in run.iter().zip(&vals[a + 1..]).zip(&mut y[a + 1..]) {
                let zrc = z[p as usize];
                acc += zrc * lb;
                *yb += zrc * lc;
            }
            y[a] += acc;
        }
        let mut sum = 0.0;
        for (a, &v) in vals.iter().enumerate() {
            let zij = -y[a] / ljj;
            z[s + 1 + a] = zij;
            sum += v * zij;
        }
        z[s] = (1.0 / ljj - sum) / ljj;
    }
    (0..n).map(|j| z[col_ptr[j]]).collect()
}

/// Exact posterior marginal variances `diag(H⁻¹)` (one per cell, row-major), by sparse Cholesky and
/// Takahashi selected inversion. Errors ([`crate::Error::Param`]): a malformed or singular system, or
/// more than [`VARIANCE_EXACT_MAX_CELLS`] cells (use [`variance_local`]). `b` is not used.
pub fn variance_exact(sys: &GridSystem) -> Result<Vec<f64>> {
    validate(sys, false)?;
    let n = sys.len();
    if n > VARIANCE_EXACT_MAX_CELLS {
        return Err(Error::Param(format!(
            "exact variance of {n} cells exceeds the limit of {VARIANCE_EXACT_MAX_CELLS}; \
             use the local approximation"
        )));
    }
    let h = assemble_parts(
        sys.width as usize,
        sys.height as usize,
        sys.coupling,
        sys.w_diag,
        &sys.d,
        &[],
    );
    let symbolic = symbolic_simplicial(&h)?;
    diag_inverse(&h, &symbolic, None)
}

/// How [`local`] closes a window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Boundary {
    /// Principal submatrix: the outside is conditioned on (lower bound).
    Conditioned,
    /// Outside cells and their couplings dropped (upper bound).
    Free,
}

/// One block of the tiling and its window, in grid coordinates (half-open ranges).
#[derive(Debug, Clone, Copy)]
struct Tile {
    bx: (usize, usize),
    by: (usize, usize),
    wx: (usize, usize),
    wy: (usize, usize),
}

fn tiles(width: usize, height: usize, radius: usize, rows: RowPart) -> Vec<Tile> {
    let mut out = Vec::new();
    // Block rows start where `(k + phase) % LOCAL_BLOCK == 0` (the first may be short).
    let first = rows
        .rows
        .0
        .saturating_sub((rows.rows.0 + rows.phase) % LOCAL_BLOCK);
    let mut y0 = first;
    while y0 < rows.rows.1 {
        let y1 = (y0 + LOCAL_BLOCK - (y0 + rows.phase) % LOCAL_BLOCK).min(height);
        for x0 in (0..width).step_by(LOCAL_BLOCK) {
            let x1 = (x0 + LOCAL_BLOCK).min(width);
            out.push(Tile {
                bx: (x0, x1),
                by: (y0, y1),
                wx: (x0.saturating_sub(radius), (x1 + radius).min(width)),
                wy: (y0.saturating_sub(radius), (y1 + radius).min(height)),
            });
        }
        y0 = y1;
    }
    out
}

/// Which rows [`local`] computes, and how its blocks are aligned: block rows start where
/// `(k + phase) % LOCAL_BLOCK == 0`, so a window of a larger grid whose first row is grid row
/// `phase` (mod [`LOCAL_BLOCK`]) gets the larger grid's blocks.
#[derive(Debug, Clone, Copy)]
struct RowPart {
    phase: usize,
    rows: (usize, usize),
}

/// The local approximation with either window closure; `sys` validated by the caller.
fn local(sys: &GridSystem, radius: usize, boundary: Boundary) -> Result<Vec<f64>> {
    let rows = RowPart {
        phase: 0,
        rows: (0, sys.height as usize),
    };
    local_rows(sys, radius, boundary, rows, true)
}

/// [`local`] of the rows `part.rows` only (returned row-major, those rows alone).
fn local_rows(
    sys: &GridSystem,
    radius: usize,
    boundary: Boundary,
    part: RowPart,
    share_uniform: bool,
) -> Result<Vec<f64>> {
    let (w, h) = (sys.width as usize, sys.height as usize);
    let tiles = tiles(w, h, radius, part);
    // Identical window shapes share the ordering, symbolic factorisation and Takahashi plan (the
    // pattern depends on the shape only).
    let mut shapes: Vec<(usize, usize)> = tiles
        .iter()
        .map(|t| (t.wx.1 - t.wx.0, t.wy.1 - t.wy.0))
        .collect();
    shapes.sort_unstable();
    shapes.dedup();
    let symbolics = shapes
        .par_iter()
        .map(|&(ww, wh)| {
            let ones = vec![1.0; ww * wh];
            ShapeFactor::new(&assemble_parts(ww, wh, 1.0, sys.w_diag, &ones, &[]))
        })
        .collect::<Result<Vec<_>>>()?;
    let block_of = |t: &Tile| window_block(sys, t, boundary, &shapes, &symbolics);
    // Windows whose diagonal holds one value throughout (far from any data) give the same block
    // wherever they lie with the same shape and the same sides on the grid's edge: one
    // factorisation per such class, the same arithmetic, so the same bits.
    let keys: Vec<Option<UniformKey>> = if share_uniform {
        tiles.par_iter().map(|t| uniform_key(sys, t)).collect()
    } else {
        vec![None; tiles.len()]
    };
    let mut classes: std::collections::HashMap<UniformKey, usize> = Default::default();
    let mut reps = Vec::new();
    for (i, k) in keys.iter().enumerate() {
        if let Some(k) = k {
            classes.entry(*k).or_insert_with(|| {
                reps.push(i);
                reps.len() - 1
            });
        }
    }
    let shared = reps
        .par_iter()
        .map(|&i| block_of(&tiles[i]))
        .collect::<Result<Vec<_>>>()?;
    let results = tiles
        .par_iter()
        .zip(&keys)
        .map(|(t, k)| match k {
            Some(k) => Ok(shared[classes[k]].clone()),
            None => block_of(t),
        })
        .collect::<Result<Vec<_>>>()?;
    let (r0, r1) = part.rows;
    let mut out = vec![0.0; w * (r1 - r0)];
    for (t, block) in tiles.iter().zip(results) {
        let bw = t.bx.1 - t.bx.0;
        for (row, k) in (t.by.0..t.by.1).enumerate() {
            if (r0..r1).contains(&k) {
                let o = (k - r0) * w;
                out[o + t.bx.0..o + t.bx.1].copy_from_slice(&block[row * bw..(row + 1) * bw]);
            }
        }
    }
    Ok(out)
}

/// What fixes a window's block when its diagonal is uniform: the value's bits, the window's shape,
/// the block's place in it, and which of the window's sides lie on the grid's edge (they decide
/// the couplings folded onto its diagonal).
type UniformKey = (u64, [usize; 6], [bool; 4]);

fn uniform_key(sys: &GridSystem, t: &Tile) -> Option<UniformKey> {
    let w = sys.width as usize;
    let d0 = sys.d[t.wy.0 * w + t.wx.0].to_bits();
    for k in t.wy.0..t.wy.1 {
        if sys.d[k * w + t.wx.0..k * w + t.wx.1]
            .iter()
            .any(|v| v.to_bits() != d0)
        {
            return None;
        }
    }
    Some((
        d0,
        [
            t.wx.1 - t.wx.0,
            t.wy.1 - t.wy.0,
            t.bx.0 - t.wx.0,
            t.by.0 - t.wy.0,
            t.bx.1 - t.bx.0,
            t.by.1 - t.by.0,
        ],
        [
            t.wx.0 == 0,
            t.wx.1 == w,
            t.wy.0 == 0,
            t.wy.1 == sys.height as usize,
        ],
    ))
}

/// The variances of block `t` from its window (module docs).
fn window_block(
    sys: &GridSystem,
    t: &Tile,
    boundary: Boundary,
    shapes: &[(usize, usize)],
    symbolics: &[ShapeFactor],
) -> Result<Vec<f64>> {
    let (w, h) = (sys.width as usize, sys.height as usize);
    let (ww, wh) = (t.wx.1 - t.wx.0, t.wy.1 - t.wy.0);
    let mut d = Vec::with_capacity(ww * wh);
    let mut extra = vec![0.0; ww * wh];
    for k in t.wy.0..t.wy.1 {
        for c in t.wx.0..t.wx.1 {
            d.push(sys.d[k * w + c]);
            if boundary == Boundary::Free {
                continue;
            }
            // Couplings to grid neighbours outside the window stay on the diagonal.
            let mut out_w = 0.0;
            for dy in -1..=1isize {
                for dx in -1..=1isize {
                    let (c2, k2) = (c as isize + dx, k as isize + dy);
                    if (dx, dy) == (0, 0)
                        || c2 < 0
                        || k2 < 0
                        || c2 >= w as isize
                        || k2 >= h as isize
                    {
                        continue;
                    }
                    let (c2, k2) = (c2 as usize, k2 as usize);
                    if (t.wx.0..t.wx.1).contains(&c2) && (t.wy.0..t.wy.1).contains(&k2) {
                        continue;
                    }
                    out_w += if dx != 0 && dy != 0 { sys.w_diag } else { 1.0 };
                }
            }
            extra[(k - t.wy.0) * ww + (c - t.wx.0)] = sys.coupling * out_w;
        }
    }
    let spd = sys.coupling > 0.0 && d.iter().chain(&extra).any(|v| *v > 0.0)
        || d.iter().zip(&extra).all(|(a, b)| a + b > 0.0);
    let v = if spd {
        let hm = assemble_parts(ww, wh, sys.coupling, sys.w_diag, &d, &extra);
        // shapes is sorted and holds this shape.
        let s = shapes.partition_point(|x| *x < (ww, wh));
        let f = &symbolics[s];
        diag_inverse(&hm, &f.symbolic, Some(&f.plan))?
    } else {
        // A free window without any data: its precision is singular, the bound infinite.
        vec![f64::INFINITY; ww * wh]
    };
    let mut block = Vec::with_capacity((t.bx.1 - t.bx.0) * (t.by.1 - t.by.0));
    for k in t.by.0..t.by.1 {
        for c in t.bx.0..t.bx.1 {
            block.push(v[(k - t.wy.0) * ww + (c - t.wx.0)]);
        }
    }
    Ok(block)
}

/// Approximate posterior marginal variances for grids of any size: per [`LOCAL_BLOCK`]² block, the
/// exact variance of the block's cells conditioned on everything farther than `radius` cells (see the
/// module docs). Never above the exact value; increases to it as `radius` grows. `radius` =
/// [`DEFAULT_LOCAL_RADIUS`] keeps the median relative error below [`LOCAL_MEDIAN_BOUND`] on the
/// measured prediction system. Errors ([`crate::Error::Param`]): a malformed or singular system.
pub fn variance_local(sys: &GridSystem, radius: usize) -> Result<Vec<f64>> {
    validate(sys, false)?;
    local(sys, radius, Boundary::Conditioned)
}

/// [`variance_local`] of rows `rows.0 .. rows.1` of `sys`, a window of a larger grid whose first
/// row is that grid's row `row_origin`: the blocks are the larger grid's, so where every block's
/// window lies inside `sys` the values equal `variance_local` of the larger grid there, bit for bit
/// (a tile job's rows; `sys` must hold the larger grid's principal submatrix, see
/// `laplace::precision_at_fixed`).
pub fn variance_local_rows(
    sys: &GridSystem,
    radius: usize,
    row_origin: usize,
    rows: (usize, usize),
) -> Result<Vec<f64>> {
    validate(sys, false)?;
    if !(rows.0 <= rows.1 && rows.1 <= sys.height as usize) {
        return Err(Error::Param(format!(
            "internal: variance rows {rows:?} outside a grid of {} rows",
            sys.height
        )));
    }
    let part = RowPart {
        phase: row_origin % LOCAL_BLOCK,
        rows,
    };
    local_rows(sys, radius, Boundary::Conditioned, part, true)
}

/// Rigorous elementwise bounds `(lower, upper)` on `diag(H⁻¹)` from windows of margin `radius`: the
/// lower bound is [`variance_local`]; the upper bound drops the outside cells with their couplings
/// (free boundary at the window edge) and is `+∞` for a window without any `d > 0`.
pub fn variance_local_bounds(sys: &GridSystem, radius: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    validate(sys, false)?;
    Ok((
        local(sys, radius, Boundary::Conditioned)?,
        local(sys, radius, Boundary::Free)?,
    ))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::solver::exact::tests::random_system;
    use faer::linalg::solvers::Solve;
    use kernels_ref::rng::SplitMix64;

    /// Windows far from data share one factorisation per class (`uniform_key`): the result is
    /// bit for bit the one computed window by window, for both closures, on a grid of 53 × 47
    /// (not multiples of the block) with a uniform background and a few patches of data.
    #[test]
    fn shared_uniform_windows_change_no_bit() {
        let (w, h) = (53usize, 47usize);
        let mut rng = SplitMix64::new(17);
        let mut d = vec![1e-3; w * h];
        for (c0, k0) in [(3usize, 4usize), (30, 20), (45, 40)] {
            for k in k0..(k0 + 5).min(h) {
                for c in c0..(c0 + 6).min(w) {
                    d[k * w + c] = rng.range(0.0, 5.0);
                }
            }
        }
        let sys = GridSystem {
            width: w as u32,
            height: h as u32,
            coupling: 0.7,
            w_diag: 1.0,
            d,
            b: vec![0.0; w * h],
        };
        for boundary in [Boundary::Conditioned, Boundary::Free] {
            for part in [
                RowPart {
                    phase: 0,
                    rows: (0, h),
                },
                RowPart {
                    phase: 5,
                    rows: (9, 30),
                },
            ] {
                let shared = local_rows(&sys, 8, boundary, part, true).unwrap();
                let each = local_rows(&sys, 8, boundary, part, false).unwrap();
                assert!(
                    shared
                        .iter()
                        .zip(&each)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{boundary:?} {part:?}"
                );
            }
        }
    }

    /// The planned selected inversion of the window blocks gives the generic recursion's
    /// variances bit for bit, on windows of every shape a 45 × 38 grid has (edges, corners,
    /// both neighbourhoods), random precisions with unobserved cells.
    #[test]
    fn planned_takahashi_changes_no_bit() {
        let mut rng = SplitMix64::new(29);
        for w_diag in [0.0, 0.5] {
            for (ww, wh) in [(32, 32), (24, 32), (32, 21), (13, 30), (45, 38)] {
                let d: Vec<f64> = (0..ww * wh)
                    .map(|_| {
                        if rng.range(0.0, 1.0) < 0.3 {
                            1e-3
                        } else {
                            rng.range(0.05, 3.0)
                        }
                    })
                    .collect();
                let h = assemble_parts(ww, wh, 1.3, w_diag, &d, &[]);
                let ones = vec![1.0; ww * wh];
                let f = ShapeFactor::new(&assemble_parts(ww, wh, 1.0, w_diag, &ones, &[])).unwrap();
                let planned = diag_inverse(&h, &f.symbolic, Some(&f.plan)).unwrap();
                let generic = diag_inverse(&h, &f.symbolic, None).unwrap();
                assert!(
                    planned
                        .iter()
                        .zip(&generic)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{ww} × {wh}, w_diag {w_diag}"
                );
            }
        }
    }

    /// Dense `H` straight from the definition (pair loop).
    pub(crate) fn dense(sys: &GridSystem) -> Vec<Vec<f64>> {
        let (w, h) = (sys.width as usize, sys.height as usize);
        let n = w * h;
        let mut m = vec![vec![0.0; n]; n];
        for (i, row) in m.iter_mut().enumerate() {
            row[i] = sys.d[i];
        }
        for k in 0..h {
            for c in 0..w {
                for (dx, dy) in [(1isize, 0isize), (0, 1), (1, 1), (-1, 1)] {
                    let (c2, k2) = (c as isize + dx, k as isize + dy);
                    if c2 < 0 || c2 >= w as isize || k2 >= h as isize {
                        continue;
                    }
                    let wij = if dx != 0 && dy != 0 { sys.w_diag } else { 1.0 };
                    let (i, j) = (k * w + c, k2 as usize * w + c2 as usize);
                    let v = sys.coupling * wij;
                    m[i][i] += v;
                    m[j][j] += v;
                    m[i][j] -= v;
                    m[j][i] -= v;
                }
            }
        }
        m
    }

    /// Gauss–Jordan inverse with partial pivoting.
    pub(crate) fn gauss_jordan_inverse(mut a: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
        let n = a.len();
        let mut inv: Vec<Vec<f64>> = (0..n)
            .map(|i| (0..n).map(|j| if i == j { 1.0 } else { 0.0 }).collect())
            .collect();
        for col in 0..n {
            let p = (col..n)
                .max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))
                .unwrap();
            a.swap(col, p);
            inv.swap(col, p);
            let piv = a[col][col];
            for j in 0..n {
                a[col][j] /= piv;
                inv[col][j] /= piv;
            }
            for r in 0..n {
                if r != col {
                    let f = a[r][col];
                    if f != 0.0 {
                        for j in 0..n {
                            a[r][j] -= f * a[col][j];
                            inv[r][j] -= f * inv[col][j];
                        }
                    }
                }
            }
        }
        inv
    }

    /// diag(H⁻¹) by N solves with faer's default (supernodal or simplicial) Cholesky: a second,
    /// independent route through the factorisation.
    fn variance_by_solves(sys: &GridSystem) -> Vec<f64> {
        let h = crate::solver::exact::assemble(sys).unwrap();
        let llt = h.sp_cholesky(Side::Lower).unwrap();
        let n = sys.len();
        (0..n)
            .into_par_iter()
            .map(|i| {
                let mut e = vec![0.0; n];
                e[i] = 1.0;
                llt.solve_in_place(faer::MatMut::from_column_major_slice_mut(&mut e, n, 1));
                e[i]
            })
            .collect()
    }

    fn max_rel(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs() / y.abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn variance_exact_matches_dense_inverse() {
        for (w, h, wd) in [(1, 1, 1.0), (6, 5, 1.0), (6, 5, 0.0), (3, 8, 0.5)] {
            let sys = random_system(w, h, 21 + u64::from(w), wd);
            let v = variance_exact(&sys).unwrap();
            let inv = gauss_jordan_inverse(dense(&sys));
            let want: Vec<f64> = (0..sys.len()).map(|i| inv[i][i]).collect();
            let err = max_rel(&v, &want);
            eprintln!("variance {w}x{h} w_diag {wd}: max rel error vs Gauss–Jordan {err:.2e}");
            assert!(err < 1e-12, "{w}x{h} w_diag {wd}: {err}");
        }
    }

    #[test]
    fn variance_exact_matches_unit_solves() {
        for (w, h, wd) in [(30, 20, 1.0), (17, 23, 0.0)] {
            let sys = random_system(w, h, 4, wd);
            let err = max_rel(&variance_exact(&sys).unwrap(), &variance_by_solves(&sys));
            assert!(err < 1e-11, "{w}x{h} w_diag {wd}: {err}");
        }
    }

    /// The "realistic" prediction system of the module docs: `side × side`, 60 % of cells observed
    /// (d = 1) in blobs — the top 60 % of a smooth random field made of Gaussian bumps — and the rest
    /// unobserved (d = λ = 1e-4); c = 2, w_diag = 1.
    fn prediction_system(side: u32, seed: u64) -> GridSystem {
        let mut rng = SplitMix64::new(seed);
        let n = (side * side) as usize;
        let bumps: Vec<(f64, f64, f64, f64)> = (0..40)
            .map(|_| {
                (
                    rng.range(0.0, f64::from(side)),
                    rng.range(0.0, f64::from(side)),
                    rng.range(4.0, 14.0),
                    rng.range(-1.0, 1.0),
                )
            })
            .collect();
        let field: Vec<f64> = (0..n)
            .map(|i| {
                let (x, y) = ((i % side as usize) as f64, (i / side as usize) as f64);
                bumps
                    .iter()
                    .map(|(cx, cy, s, a)| {
                        a * (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * s * s)).exp()
                    })
                    .sum()
            })
            .collect();
        let mut sorted = field.clone();
        sorted.sort_by(f64::total_cmp);
        let cut = sorted[(0.4 * n as f64) as usize];
        let d: Vec<f64> = field
            .iter()
            .map(|f| if *f >= cut { 1.0 } else { 1e-4 })
            .collect();
        let b = d
            .iter()
            .map(|d| if *d == 1.0 { 1.0 } else { 0.0 })
            .collect();
        GridSystem {
            width: side,
            height: side,
            coupling: 2.0,
            w_diag: 1.0,
            d,
            b,
        }
    }

    /// (median, 95th percentile, max) of the relative errors `|a − exact| / exact` over the cells
    /// where `keep` holds.
    fn error_stats(a: &[f64], exact: &[f64], keep: impl Fn(usize) -> bool) -> (f64, f64, f64) {
        let mut e: Vec<f64> = (0..a.len())
            .filter(|&i| keep(i))
            .map(|i| (a[i] - exact[i]).abs() / exact[i])
            .collect();
        e.sort_by(f64::total_cmp);
        let n = e.len();
        (e[n / 2], e[n * 95 / 100], e[n - 1])
    }

    /// Prints the error table of [`variance_local`] (and, with `upper`, of the free-window upper bound)
    /// for `radii`, checks the lower/upper bound property, and returns (all, observed, unobserved)
    /// error statistics of the lower bound at [`DEFAULT_LOCAL_RADIUS`].
    fn measure(name: &str, sys: &GridSystem, radii: &[usize], upper: bool) -> [(f64, f64, f64); 3] {
        let exact = variance_exact(sys).unwrap();
        let obs = |i: usize| sys.d[i] >= 0.2;
        let jacobi: Vec<f64> = crate::solver::cpu::diagonal(sys)
            .iter()
            .map(|h| 1.0 / h)
            .collect();
        let (jm, _, jx) = error_stats(&jacobi, &exact, |_| true);
        eprintln!("{name}: 1/h_ii (Jacobi lower bound): median {jm:.2e} max {jx:.2e}");
        let mut at_default = None;
        for &radius in radii {
            let lo = variance_local(sys, radius).unwrap();
            let hi = if upper {
                local(sys, radius, Boundary::Free).unwrap()
            } else {
                vec![f64::INFINITY; lo.len()]
            };
            for i in 0..exact.len() {
                assert!(
                    lo[i] <= exact[i] * (1.0 + 1e-12) && hi[i] >= exact[i] * (1.0 - 1e-12),
                    "{name} r {radius} cell {i}: {} ≤ {} ≤ {}",
                    lo[i],
                    exact[i],
                    hi[i]
                );
            }
            let all = error_stats(&lo, &exact, |_| true);
            let o = error_stats(&lo, &exact, obs);
            let u = error_stats(&lo, &exact, |i| !obs(i));
            eprintln!(
                "{name} r {radius:2}: all median {:.2e} p95 {:.2e} max {:.2e} | \
                 observed median {:.2e} max {:.2e} | unobserved median {:.2e} max {:.2e}",
                all.0, all.1, all.2, o.0, o.2, u.0, u.2
            );
            if upper {
                let up = error_stats(&hi, &exact, |_| true);
                eprintln!(
                    "{name} r {radius:2}: upper bound (free windows) median {:.2e} max {:.2e}",
                    up.0, up.2
                );
            }
            if radius == DEFAULT_LOCAL_RADIUS {
                at_default = Some([all, o, u]);
            }
        }
        at_default.expect("the default radius is among the measured ones")
    }

    #[test]
    fn variance_local_error_is_bounded() {
        let sys = prediction_system(150, 7);
        let observed = sys.d.iter().filter(|d| **d == 1.0).count() as f64 / sys.len() as f64;
        assert!(
            (observed - 0.6).abs() < 0.01,
            "observed fraction {observed}"
        );
        let [all, o, u] = measure("pred 150x150", &sys, &[4, 8, 16], false);
        assert!(all.0 < LOCAL_MEDIAN_BOUND, "median {}", all.0);
        assert!(all.2 < LOCAL_MAX_BOUND, "max {}", all.2);
        assert!(o.0 < 1e-4 && o.2 < 0.05, "observed cells: {o:?}");
        assert!(u.0 < 0.1, "unobserved cells: {u:?}");
    }

    #[test]
    fn variance_local_bounds_enclose_exact() {
        let [all, _, _] = measure(
            "random 97x61",
            &random_system(97, 61, 8, 1.0),
            &[4, 8, 16],
            true,
        );
        assert!(all.2 < 1e-3, "random: max {}", all.2);
        measure(
            "random 50x40 w_diag 0",
            &random_system(50, 40, 2, 0.0),
            &[DEFAULT_LOCAL_RADIUS],
            true,
        );
        measure(
            "pred 64x64",
            &prediction_system(64, 5),
            &[DEFAULT_LOCAL_RADIUS],
            true,
        );
    }

    #[test]
    fn variance_errors_not_panics() {
        let sys = GridSystem {
            d: vec![0.0; 12],
            ..random_system(4, 3, 1, 1.0)
        };
        assert!(matches!(variance_exact(&sys), Err(Error::Param(_))));
        assert!(matches!(variance_local(&sys, 4), Err(Error::Param(_))));
        let short = GridSystem {
            d: vec![1.0; 3],
            ..random_system(4, 3, 1, 1.0)
        };
        assert!(matches!(variance_local(&short, 4), Err(Error::Param(_))));
    }
}
