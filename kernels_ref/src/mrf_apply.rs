//! CPU reference of `shaders/mrf_apply.wgsl`: the matrix-free product `q = H p` on a band and the sum
//! `Σ p·q` (the curvature term of conjugate gradients).

use rayon::prelude::*;

use crate::mrf_common::for_row;
use crate::ordered::{ROWS, ordered_sum};
use crate::types::MrfParams;

/// Write `q = H p` for the band's cells (`p` in halo layout, `q` without) and return `Σ p_i q_i`.
pub fn mrf_apply(params: &MrfParams, d: &[f64], p: &[f64], q: &mut [f64]) -> f64 {
    let w = params.width as usize;
    let n = w * params.rows as usize;
    assert!(
        d.len() >= n && q.len() >= n && p.len() >= n + 2 * w,
        "mrf_apply: buffers"
    );
    let rows = q[..n].par_chunks_mut(w).enumerate().map(|(k, qq)| {
        let mut acc = 0.0;
        let c = params.coupling as f64;
        for_row(params, p, k as u32, 0, 1, |col, s, ws| {
            let i = k * w + col as usize;
            let v = (d[i] + c * ws) * p[i + w] - c * s;
            qq[col as usize] = v;
            acc += p[i + w] * v;
        });
        acc
    });
    ordered_sum(rows, ROWS)
}
