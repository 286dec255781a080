//! CPU reference of `shaders/mrf_cg_step.wgsl`: the vector update of one Jacobi-preconditioned
//! conjugate-gradient iteration on a band, `x += α·p`, `r −= α·q` (skipped when `α = 0`), and the sums
//! `(Σ r², Σ r²·m)` of the updated residual (`m = 1/diag(H)`, so the second is `r·z`).

use crate::mrf_cg_scalars::CgState;
use crate::types::MrfParams;

/// Update the band's cells (`p`, `x` in the halo layout of [`MrfParams`]; `minv`, `q`, `r` without)
/// with `α = state.alpha`; return `(Σ r², Σ r²·minv)` over them.
pub fn mrf_cg_step(
    params: &MrfParams,
    state: &CgState,
    minv: &[f64],
    p: &[f64],
    q: &[f64],
    x: &mut [f64],
    r: &mut [f64],
) -> (f64, f64) {
    let w = params.width as usize;
    let n = w * params.rows as usize;
    assert!(
        minv.len() >= n
            && q.len() >= n
            && r.len() >= n
            && p.len() >= n + 2 * w
            && x.len() >= n + 2 * w,
        "mrf_cg_step: buffers"
    );
    let alpha = state.alpha as f64;
    let mut acc = (0.0, 0.0);
    for i in 0..n {
        let mut ri = r[i];
        if alpha != 0.0 {
            let h = i + w;
            x[h] += alpha * p[h];
            ri -= alpha * q[i];
            r[i] = ri;
        }
        acc.0 += ri * ri;
        acc.1 += ri * ri * minv[i];
    }
    acc
}
