//! Rows of the 8-neighbour stencil `H = diag(d) + c·L_w` with free boundary, for the production
//! kernels: the border columns by the definition (as `kernels_ref::mrf_common::neighbour_sum`, in
//! f64 and in its order of additions), the interior with a branch-free body (as
//! `kernels_ref::mrf_common::for_row`, same order), so that f64 results equal the references bit
//! for bit.

use kernels_ref::types::MrfParams;

use super::Real;

/// One band row and its neighbour rows (`None` outside the grid).
#[derive(Clone, Copy)]
pub(crate) struct Rows<'a, T> {
    pub(crate) down: Option<&'a [T]>,
    pub(crate) up: Option<&'a [T]>,
}

/// The band's rows of a halo-layout array (row `k` at `(k + 1)·w`) as slices, with which of the
/// neighbours exist in the grid.
pub(crate) fn neighbours<'a, T>(p: &MrfParams, x: &'a [T], k: usize) -> Rows<'a, T> {
    let w = p.width as usize;
    let row = p.row0 as usize + k;
    Rows {
        down: (row > 0).then(|| &x[k * w..(k + 1) * w]),
        up: (row + 1 < p.height as usize).then(|| &x[(k + 2) * w..(k + 3) * w]),
    }
}

/// `(Σ_j w_ij x_j, Σ_j w_ij)` at column `col` by the definition: rows down, middle, up; columns
/// left to right; zero weights skipped.
#[inline]
pub(crate) fn border_sum<T: Real>(wd: f64, mid: &[T], n: Rows<'_, T>, col: usize) -> (f64, f64) {
    let w = mid.len();
    let mut s = 0.0;
    let mut ws = 0.0;
    for (dy, row) in [(-1, n.down), (0, Some(mid)), (1, n.up)] {
        let Some(row) = row else { continue };
        for dx in -1i64..=1 {
            let c = col as i64 + dx;
            if (dx == 0 && dy == 0) || c < 0 || c >= w as i64 {
                continue;
            }
            let wij = if dx != 0 && dy != 0 { wd } else { 1.0 };
            if wij == 0.0 {
                continue;
            }
            s += wij * row[c as usize].into();
            ws += wij;
        }
    }
    (s, ws)
}

/// The weight sum `Σ_j w_ij` of an interior cell, in `for_row`'s order.
#[inline]
pub(crate) fn interior_weight<T: Real>(wd: T, n: Rows<'_, T>) -> T {
    let mut ws = T::of(2.0);
    for _ in [n.up, n.down].into_iter().flatten() {
        ws += T::of(1.0) + T::of(2.0) * wd;
    }
    ws
}

/// `Σ_j w_ij x_j` at interior column `col` (`0 < col < w − 1`), in `for_row`'s order. `UP`/`DOWN`
/// say whether those rows exist (the slices are then length `w`; otherwise unused).
#[inline(always)]
pub(crate) fn interior_sum<T: Real, const UP: bool, const DOWN: bool>(
    wd: T,
    mid: &[T],
    up: &[T],
    down: &[T],
    col: usize,
) -> T {
    let mut s = mid[col - 1] + mid[col + 1];
    if UP {
        s += up[col] + wd * (up[col - 1] + up[col + 1]);
    }
    if DOWN {
        s += down[col] + wd * (down[col - 1] + down[col + 1]);
    }
    s
}

/// `Σ a_i b_i` in f64 with four running sums (one chain of dependent adds would bound the loop by
/// the add latency, not by memory).
#[inline(always)]
pub(crate) fn dot<T: Real>(a: &[T], b: &[T]) -> f64 {
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| (*x).into() * (*y).into())
        .sum();
    let mut acc = [0.0f64; 4];
    for (x, y) in ca.zip(cb) {
        for l in 0..4 {
            acc[l] += x[l].into() * y[l].into();
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}
