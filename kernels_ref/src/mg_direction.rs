//! CPU reference of `shaders/mg_direction.wgsl`: the new search direction of multigrid-preconditioned
//! CG on one band, `p ← z + β·p` (`β = 0` gives `p = z` exactly, whatever `p` held) — what
//! `mrf_cg_direction` does for Jacobi's `z = m·r`, here with `z` the V-cycle's output.

use crate::mrf_cg_scalars::CgState;
use crate::types::MrfParams;

/// Update the band's rows of `p` from `z` (both in the halo layout of [`MrfParams`]; halo rows
/// untouched) with `β = state.beta`.
pub fn mg_direction(params: &MrfParams, state: &CgState, z: &[f64], p: &mut [f64]) {
    let w = params.width as usize;
    let n = w * params.rows as usize;
    assert!(
        z.len() >= n + 2 * w && p.len() >= n + 2 * w,
        "mg_direction: buffers"
    );
    let beta = state.beta as f64;
    for h in w..w + n {
        let mut pn = z[h];
        if beta != 0.0 {
            pn += beta * p[h];
        }
        p[h] = pn;
    }
}
