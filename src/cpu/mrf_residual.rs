//! Production twin of `kernels_ref::mrf_residual` (and `shaders/mrf_residual.wgsl`): `r = b − H x`
//! on a band and `(Σ r², Σ b²)`, in f32 or f64 (the sums in f64). Per-cell values equal the
//! reference's bit for bit in f64; the sums may differ from its in the last bits (a row's sum runs in
//! another order), but not with the thread count (rows in fixed runs, `kernels_ref::ordered`).

use kernels_ref::ordered::{ROWS, ordered_fold};
use kernels_ref::types::MrfParams;
use rayon::prelude::*;

use super::Real;
use super::stencil::{Rows, border_sum, dot, interior_sum, interior_weight, neighbours};

/// Write `r = b − H x` for the band's cells (`x` in halo layout, `r` without) and return
/// `(Σ r², Σ b²)` over them.
pub fn mrf_residual<T: Real>(p: &MrfParams, d: &[T], b: &[T], x: &[T], r: &mut [T]) -> (f64, f64) {
    let w = p.width as usize;
    let n = w * p.rows as usize;
    assert!(
        d.len() >= n && b.len() >= n && r.len() >= n && x.len() >= n + 2 * w,
        "mrf_residual: buffers"
    );
    let rows = r[..n]
        .par_chunks_mut(w)
        .with_min_len(4)
        .enumerate()
        .map(|(k, rr)| {
            let nb = neighbours(p, x, k);
            let mid = &x[(k + 1) * w..(k + 2) * w];
            let (d, b) = (&d[k * w..(k + 1) * w], &b[k * w..(k + 1) * w]);
            row_fast(p, mid, nb, d, b, rr)
        });
    // Rows in fixed runs, summed in order: the same bits on any number of threads.
    ordered_fold(rows, ROWS, (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1))
}

/// [`row`], compiled for AVX2 where the CPU has it (no FMA: the reference's operations stay).
fn row_fast<T: Real>(
    p: &MrfParams,
    mid: &[T],
    n: Rows<'_, T>,
    d: &[T],
    b: &[T],
    out: &mut [T],
) -> (f64, f64) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { row_avx2(p, mid, n, d, b, out) };
        }
    }
    row(p, mid, n, d, b, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn row_avx2<T: Real>(
    p: &MrfParams,
    mid: &[T],
    n: Rows<'_, T>,
    d: &[T],
    b: &[T],
    out: &mut [T],
) -> (f64, f64) {
    row(p, mid, n, d, b, out)
}

/// One row of residuals; returns the row's `(Σ r², Σ b²)`.
#[inline(always)]
fn row<T: Real>(
    p: &MrfParams,
    mid: &[T],
    n: Rows<'_, T>,
    d: &[T],
    b: &[T],
    out: &mut [T],
) -> (f64, f64) {
    let w = mid.len();
    let c64 = p.coupling as f64;
    let wd64 = p.w_diag as f64;
    let border = |col: usize| {
        let (s, ws) = border_sum(wd64, mid, n, col);
        let bi: f64 = b[col].into();
        T::of(bi - ((d[col].into() + c64 * ws) * mid[col].into() - c64 * s))
    };
    out[0] = border(0);
    if w > 1 {
        out[w - 1] = border(w - 1);
    }
    if w >= 3 {
        let e: &[T] = &[];
        match (n.up, n.down) {
            (Some(u), Some(dn)) => interior::<T, true, true>(p, mid, u, dn, n, d, b, out),
            (Some(u), None) => interior::<T, true, false>(p, mid, u, e, n, d, b, out),
            (None, Some(dn)) => interior::<T, false, true>(p, mid, e, dn, n, d, b, out),
            (None, None) => interior::<T, false, false>(p, mid, e, e, n, d, b, out),
        }
    }
    (dot(&out[..w], &out[..w]), dot(&b[..w], &b[..w]))
}

#[expect(
    clippy::too_many_arguments,
    reason = "the row's slices, unpacked for the inner loop"
)]
#[inline(always)]
fn interior<T: Real, const UP: bool, const DOWN: bool>(
    p: &MrfParams,
    mid: &[T],
    up: &[T],
    down: &[T],
    n: Rows<'_, T>,
    d: &[T],
    b: &[T],
    out: &mut [T],
) {
    let w = mid.len();
    let (c, wd) = (T::of(p.coupling as f64), T::of(p.w_diag as f64));
    let ws = interior_weight(wd, n);
    let (d, b, out) = (&d[..w], &b[..w], &mut out[..w]);
    for col in 1..w - 1 {
        let s = interior_sum::<T, UP, DOWN>(wd, mid, up, down, col);
        out[col] = b[col] - ((d[col] + c * ws) * mid[col] - c * s);
    }
}
