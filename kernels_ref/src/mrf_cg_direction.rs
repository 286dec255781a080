//! CPU reference of `shaders/mrf_cg_direction.wgsl`: the new search direction of
//! Jacobi-preconditioned conjugate gradients on a band, `p ← m·r + β·p` (`m = 1/diag(H)`; `β = 0`
//! gives `p = m·r` exactly, whatever `p` held).

use crate::mrf_cg_scalars::CgState;
use crate::types::MrfParams;

/// Update the band's rows of `p` (halo layout of [`MrfParams`]; halo rows untouched) with
/// `β = state.beta`.
pub fn mrf_cg_direction(
    params: &MrfParams,
    state: &CgState,
    minv: &[f64],
    r: &[f64],
    p: &mut [f64],
) {
    let w = params.width as usize;
    let n = w * params.rows as usize;
    assert!(
        minv.len() >= n && r.len() >= n && p.len() >= n + 2 * w,
        "mrf_cg_direction: buffers"
    );
    let beta = state.beta as f64;
    for i in 0..n {
        let h = i + w;
        let mut pn = minv[i] * r[i];
        if beta != 0.0 {
            pn += beta * p[h];
        }
        p[h] = pn;
    }
}
