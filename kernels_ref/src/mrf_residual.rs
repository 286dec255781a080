//! CPU reference of `shaders/mrf_residual.wgsl`: `r = b − H x` on a band, and the sums `Σ r²`,
//! `Σ b²` whose ratio is the convergence test (relative residual) — on the GPU a reduction, so the
//! grid is never read back to test convergence.

use rayon::prelude::*;

use crate::mrf_common::for_row;
use crate::ordered::{ROWS, ordered_fold};
use crate::types::MrfParams;

/// Write `r = b − H x` for the band's cells and return `(Σ r², Σ b²)` over them.
pub fn mrf_residual(p: &MrfParams, d: &[f64], b: &[f64], x: &[f64], r: &mut [f64]) -> (f64, f64) {
    let w = p.width as usize;
    let n = w * p.rows as usize;
    assert!(
        d.len() >= n && b.len() >= n && r.len() >= n && x.len() >= n + 2 * w,
        "mrf_residual: buffers"
    );
    let rows = r[..n].par_chunks_mut(w).enumerate().map(|(k, rr)| {
        let mut acc = (0.0, 0.0);
        let c = p.coupling as f64;
        for_row(p, x, k as u32, 0, 1, |col, s, ws| {
            let i = k * w + col as usize;
            let ri = b[i] - ((d[i] + c * ws) * x[i + w] - c * s);
            rr[col as usize] = ri;
            acc.0 += ri * ri;
            acc.1 += b[i] * b[i];
        });
        acc
    });
    ordered_fold(rows, ROWS, (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1))
}
