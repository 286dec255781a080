//! CPU reference of `shaders/mrf_residual.wgsl`: `r = b − H x` on a band, and the sums `Σ r²`,
//! `Σ b²` whose ratio is the convergence test (relative residual) — on the GPU a reduction, so the
//! grid is never read back to test convergence.

use rayon::prelude::*;

use crate::mrf_common::neighbour_sum;
use crate::types::MrfParams;

/// Write `r = b − H x` for the band's cells and return `(Σ r², Σ b²)` over them.
pub fn mrf_residual(p: &MrfParams, d: &[f64], b: &[f64], x: &[f64], r: &mut [f64]) -> (f64, f64) {
    let w = p.width as usize;
    let n = w * p.rows as usize;
    assert!(
        d.len() >= n && b.len() >= n && r.len() >= n && x.len() >= n + 2 * w,
        "mrf_residual: buffers"
    );
    r[..n]
        .par_chunks_mut(w)
        .enumerate()
        .map(|(k, rr)| {
            let mut acc = (0.0, 0.0);
            for (col, ri) in rr.iter_mut().enumerate() {
                let i = k * w + col;
                let (s, ws) = neighbour_sum(p, x, col as u32, k as u32);
                let hx = (d[i] + p.coupling as f64 * ws) * x[i + w] - p.coupling as f64 * s;
                *ri = b[i] - hx;
                acc.0 += *ri * *ri;
                acc.1 += b[i] * b[i];
            }
            acc
        })
        .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1))
}
