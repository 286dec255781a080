//! CPU reference of `shaders/mg_dot.wgsl`: the sums `(Σ r², Σ r·z)` of multigrid-preconditioned CG on
//! one band, `z` the V-cycle's output — the new `r·r` (convergence) and `r·z` (β), as `mrf_cg_step`
//! gives them for Jacobi's `z = m·r`.

use crate::types::MrfParams;

/// `(Σ r², Σ r·z)` over the band's cells (`r`: rows × width; `z`: halo layout of [`MrfParams`]).
pub fn mg_dot(params: &MrfParams, r: &[f64], z: &[f64]) -> (f64, f64) {
    let w = params.width as usize;
    let n = w * params.rows as usize;
    assert!(r.len() >= n && z.len() >= n + 2 * w, "mg_dot: buffers");
    let mut acc = (0.0, 0.0);
    for i in 0..n {
        acc.0 += r[i] * r[i];
        acc.1 += r[i] * z[i + w];
    }
    acc
}
