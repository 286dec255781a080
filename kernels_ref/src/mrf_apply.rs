//! CPU reference of `shaders/mrf_apply.wgsl`: the matrix-free product `q = H p` on a band and the sum
//! `Σ p·q` (the curvature term of conjugate gradients).

use rayon::prelude::*;

use crate::mrf_common::neighbour_sum;
use crate::types::MrfParams;

/// Write `q = H p` for the band's cells (`p` in halo layout, `q` without) and return `Σ p_i q_i`.
pub fn mrf_apply(params: &MrfParams, d: &[f64], p: &[f64], q: &mut [f64]) -> f64 {
    let w = params.width as usize;
    let n = w * params.rows as usize;
    assert!(
        d.len() >= n && q.len() >= n && p.len() >= n + 2 * w,
        "mrf_apply: buffers"
    );
    q[..n]
        .par_chunks_mut(w)
        .enumerate()
        .map(|(k, qq)| {
            let mut acc = 0.0;
            for (col, qi) in qq.iter_mut().enumerate() {
                let i = k * w + col;
                let (s, ws) = neighbour_sum(params, p, col as u32, k as u32);
                *qi = (d[i] + params.coupling as f64 * ws) * p[i + w] - params.coupling as f64 * s;
                acc += p[i + w] * *qi;
            }
            acc
        })
        .sum()
}
