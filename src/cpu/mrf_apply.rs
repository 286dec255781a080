//! Production twin of `kernels_ref::mrf_apply` (and `shaders/mrf_apply.wgsl`): `q = H p` on a band
//! and `Σ p·q` (in f64), in f32 or f64. Per-cell values equal the reference's bit for bit in f64.

use kernels_ref::ordered::{ROWS, ordered_sum};
use kernels_ref::types::MrfParams;
use rayon::prelude::*;

use super::Real;
use super::stencil::{Rows, border_sum, dot, interior_sum, interior_weight, neighbours};

/// Write `q = H p` for the band's cells (`p` in halo layout, `q` without) and return `Σ p_i q_i`.
pub fn mrf_apply<T: Real>(params: &MrfParams, d: &[T], p: &[T], q: &mut [T]) -> f64 {
    let w = params.width as usize;
    let n = w * params.rows as usize;
    assert!(
        d.len() >= n && q.len() >= n && p.len() >= n + 2 * w,
        "mrf_apply: buffers"
    );
    let rows = q[..n]
        .par_chunks_mut(w)
        .with_min_len(4)
        .enumerate()
        .map(|(k, qq)| {
            let nb = neighbours(params, p, k);
            let mid = &p[(k + 1) * w..(k + 2) * w];
            row_fast(params, mid, nb, &d[k * w..(k + 1) * w], qq)
        });
    // Rows in fixed runs, summed in order: the same bits on any number of threads.
    ordered_sum(rows, ROWS)
}

/// [`row`], compiled for AVX2 where the CPU has it (no FMA: the reference's operations stay).
fn row_fast<T: Real>(params: &MrfParams, mid: &[T], n: Rows<'_, T>, d: &[T], out: &mut [T]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { row_avx2(params, mid, n, d, out) };
        }
    }
    row(params, mid, n, d, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn row_avx2<T: Real>(params: &MrfParams, mid: &[T], n: Rows<'_, T>, d: &[T], out: &mut [T]) -> f64 {
    row(params, mid, n, d, out)
}

#[inline(always)]
fn row<T: Real>(params: &MrfParams, mid: &[T], n: Rows<'_, T>, d: &[T], out: &mut [T]) -> f64 {
    let w = mid.len();
    let c64 = params.coupling as f64;
    let wd64 = params.w_diag as f64;
    let border = |col: usize| {
        let (s, ws) = border_sum(wd64, mid, n, col);
        T::of((d[col].into() + c64 * ws) * mid[col].into() - c64 * s)
    };
    out[0] = border(0);
    if w > 1 {
        out[w - 1] = border(w - 1);
    }
    if w >= 3 {
        let e: &[T] = &[];
        match (n.up, n.down) {
            (Some(u), Some(dn)) => interior::<T, true, true>(params, mid, u, dn, n, d, out),
            (Some(u), None) => interior::<T, true, false>(params, mid, u, e, n, d, out),
            (None, Some(dn)) => interior::<T, false, true>(params, mid, e, dn, n, d, out),
            (None, None) => interior::<T, false, false>(params, mid, e, e, n, d, out),
        }
    }
    dot(mid, &out[..w])
}

#[inline(always)]
fn interior<T: Real, const UP: bool, const DOWN: bool>(
    params: &MrfParams,
    mid: &[T],
    up: &[T],
    down: &[T],
    n: Rows<'_, T>,
    d: &[T],
    out: &mut [T],
) {
    let w = mid.len();
    let (c, wd) = (T::of(params.coupling as f64), T::of(params.w_diag as f64));
    let ws = interior_weight(wd, n);
    let (d, out) = (&d[..w], &mut out[..w]);
    for col in 1..w - 1 {
        let s = interior_sum::<T, UP, DOWN>(wd, mid, up, down, col);
        out[col] = (d[col] + c * ws) * mid[col] - c * s;
    }
}
