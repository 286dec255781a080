//! Production twin of `kernels_ref::mrf_sweep` (and `shaders/mrf_sweep.wgsl`): a whole 4-colour SOR
//! sweep of `H x = b`, in place, in f32 or f64.
//!
//! The reference updates one colour per call and collects a `Vec` of `(index, value)` per row; this
//! one does all four colours in two passes over memory and writes in place. Why it is the same
//! sweep: colours 0 and 1 live on the rows of one parity and read only rows of the other parity
//! (which they do not change), so "colour 0 on every such row, then colour 1 on every such row" equals
//! "colours 0 then 1 on each row"; the rows of one parity never neighbour each other and are updated
//! in parallel (each thread owns its rows mutably and reads the other parity's shared). In f64 the
//! arithmetic is the reference's, operation for operation: the results are bit-identical.

use kernels_ref::types::MrfParams;
use rayon::prelude::*;

use super::Real;
use super::stencil::{Rows, border_sum, interior_weight};

/// The order of the colours in a sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// Colours 0, 1, 2, 3 (the SOR solver, and a V-cycle's pre-smoother).
    Forward,
    /// Colours 3, 2, 1, 0 (a V-cycle's post-smoother: with it the cycle is a symmetric operator).
    Backward,
}

/// One sweep of all four colours (`p.colour` is ignored) over the band's rows of `x` (halo layout:
/// row `k` at `(k + 1)·width`; the halo rows are read, never written).
pub fn mrf_sweep<T: Real>(p: &MrfParams, order: Order, d: &[T], b: &[T], x: &mut [T]) {
    let w = p.width as usize;
    let n = w * p.rows as usize;
    assert!(
        d.len() >= n && b.len() >= n && x.len() >= n + 2 * w,
        "mrf_sweep: buffers smaller than the band"
    );
    // (row parity, column parities in order) of the two passes.
    let passes = match order {
        Order::Forward => [(0, [0, 1]), (1, [0, 1])],
        Order::Backward => [(1, [1, 0]), (0, [1, 0])],
    };
    for (parity, cols) in passes {
        rows_of_parity(p, parity, cols, d, b, &mut x[..n + 2 * w]);
    }
}

/// Update the band rows whose grid row has parity `parity`: column parity `cols[0]`, then `cols[1]`.
fn rows_of_parity<T: Real>(
    p: &MrfParams,
    parity: u32,
    cols: [usize; 2],
    d: &[T],
    b: &[T],
    x: &mut [T],
) {
    let w = p.width as usize;
    let rows = p.rows as usize;
    // Split the rows (halos included) into the ones this pass writes and the ones it reads.
    let mut targets: Vec<(usize, &mut [T])> = Vec::with_capacity(rows / 2 + 1);
    let mut fixed: Vec<Option<&[T]>> = Vec::with_capacity(rows + 2);
    for (r, row) in x.chunks_mut(w).enumerate() {
        let writes = (1..=rows).contains(&r) && (p.row0 as usize + r - 1) % 2 == parity as usize;
        if writes {
            targets.push((r - 1, row));
            fixed.push(None);
        } else {
            fixed.push(Some(&*row));
        }
    }
    let height = p.height as usize;
    targets
        .into_par_iter()
        .with_min_len(4)
        .for_each(|(k, mid)| {
            let row = p.row0 as usize + k;
            let n = Rows {
                down: if row > 0 { fixed[k] } else { None },
                up: if row + 1 < height { fixed[k + 2] } else { None },
            };
            let (d, b) = (&d[k * w..(k + 1) * w], &b[k * w..(k + 1) * w]);
            for start in cols {
                update_row(p, mid, n, d, b, start);
            }
        });
}

/// Relax the cells of row `mid` at columns `start, start + 2, …`.
fn update_row<T: Real>(
    p: &MrfParams,
    mid: &mut [T],
    n: Rows<'_, T>,
    d: &[T],
    b: &[T],
    start: usize,
) {
    let w = mid.len();
    let (c64, om64, wd64) = (p.coupling as f64, p.omega as f64, p.w_diag as f64);
    // The border columns by the definition, in f64 (as the reference).
    let border = |col: usize, mid: &mut [T]| {
        let (s, ws) = border_sum(wd64, mid, n, col);
        let gs = (b[col].into() + c64 * s) / (d[col].into() + c64 * ws);
        mid[col] = T::of((1.0 - om64) * mid[col].into() + om64 * gs);
    };
    if start == 0 {
        border(0, mid);
    }
    if w > 1 && (w - 1) % 2 == start {
        border(w - 1, mid);
    }
    if w < 3 {
        return;
    }
    let first = if start == 0 { 2 } else { 1 };
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above). No FMA: the results stay the
            // reference's, operation for operation.
            unsafe { interior_avx2(p, mid, n, d, b, first) };
            return;
        }
    }
    interior_any(p, mid, n, d, b, first);
}

/// [`interior_any`] compiled for AVX2 (8 f32 / 4 f64 lanes instead of SSE2's 4 / 2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn interior_avx2<T: Real>(
    p: &MrfParams,
    mid: &mut [T],
    n: Rows<'_, T>,
    d: &[T],
    b: &[T],
    first: usize,
) {
    interior_any(p, mid, n, d, b, first);
}

#[inline(always)]
fn interior_any<T: Real>(
    p: &MrfParams,
    mid: &mut [T],
    n: Rows<'_, T>,
    d: &[T],
    b: &[T],
    first: usize,
) {
    let e: &[T] = &[];
    match (n.up, n.down) {
        (Some(u), Some(dn)) => interior::<T, true, true>(p, mid, u, dn, n, d, b, first),
        (Some(u), None) => interior::<T, true, false>(p, mid, u, e, n, d, b, first),
        (None, Some(dn)) => interior::<T, false, true>(p, mid, e, dn, n, d, b, first),
        (None, None) => interior::<T, false, false>(p, mid, e, e, n, d, b, first),
    }
}

/// Cells per block of the interior loop: the new values go to a stack buffer first, so the loop
/// reads every input at stride 2 and writes contiguously (which the compiler vectorises), and a
/// second loop stores them back at stride 2.
const BLOCK: usize = 256;

#[expect(
    clippy::too_many_arguments,
    reason = "the row's slices, unpacked for the inner loop"
)]
#[inline(always)]
fn interior<T: Real, const UP: bool, const DOWN: bool>(
    p: &MrfParams,
    mid: &mut [T],
    up: &[T],
    down: &[T],
    n: Rows<'_, T>,
    d: &[T],
    b: &[T],
    first: usize,
) {
    let w = mid.len();
    let (c, om, wd) = (
        T::of(p.coupling as f64),
        T::of(p.omega as f64),
        T::of(p.w_diag as f64),
    );
    let ws = interior_weight(wd, n);
    let keep = T::of(1.0) - om;
    // Columns first, first + 2, …, ≤ w − 2: `m` of them.
    let m = (w - 1 - first).div_ceil(2);
    let mut buf = [T::ZERO; BLOCK];
    let mut j0 = 0;
    while j0 < m {
        let len = BLOCK.min(m - j0);
        // Windows starting one left of the block's first column: element 2j is the left
        // neighbour of the block's j-th cell, 2j + 1 the cell, 2j + 2 the right neighbour.
        let lo = first + 2 * j0 - 1;
        let span = 2 * len + 1;
        let mw = &mid[lo..lo + span];
        let uw = if UP { &up[lo..lo + span] } else { mw };
        let dw = if DOWN { &down[lo..lo + span] } else { mw };
        let (dd, bb) = (&d[lo..lo + span], &b[lo..lo + span]);
        let out = &mut buf[..len];
        for (j, o) in out.iter_mut().enumerate() {
            let i = 2 * j;
            let mut s = mw[i] + mw[i + 2];
            if UP {
                s += uw[i + 1] + wd * (uw[i] + uw[i + 2]);
            }
            if DOWN {
                s += dw[i + 1] + wd * (dw[i] + dw[i + 2]);
            }
            let gs = (bb[i + 1] + c * s) / (dd[i + 1] + c * ws);
            *o = keep * mw[i + 1] + om * gs;
        }
        for (x, v) in mid[lo + 1..lo + span].iter_mut().step_by(2).zip(out.iter()) {
            *x = *v;
        }
        j0 += len;
    }
}
