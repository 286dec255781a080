//! CPU reference of `shaders/mg_restrict.wgsl`: the multigrid restriction `Pᵀ r` of one fine row band —
//! each coarse cell's right-hand side is the sum of the fine residual over its 2×2 aggregate (the
//! piecewise-constant prolongation's transpose: `src/solver/multigrid.rs` explains the choice) — and
//! the coarse correction's start `x = 0` on the same cells, which the next V-cycle level smooths from.

use crate::types::MgParams;

/// For every coarse cell of the band's coarse rows ([`MgParams::coarse_rows`]): `b_coarse` (coarse
/// grid, no halos) ← Σ of `r` (band rows × width) over the aggregate, summed row by row, left to
/// right (the CPU V-cycle's order); `x_coarse` (halo layout) ← 0. `params.row0` must be even.
pub fn mg_restrict(params: &MgParams, r: &[f64], b_coarse: &mut [f64], x_coarse: &mut [f64]) {
    let (w, wc) = (params.width as usize, params.coarse_width as usize);
    let (row0, end) = (params.row0 as usize, (params.row0 + params.rows) as usize);
    let (kc0, kc1) = params.coarse_rows();
    assert!(
        row0.is_multiple_of(2),
        "mg_restrict: band starts at odd row {row0}"
    );
    assert!(
        wc == w.div_ceil(2)
            && r.len() >= (end - row0) * w
            && b_coarse.len() >= kc1 as usize * wc
            && x_coarse.len() >= (kc1 as usize + 2) * wc,
        "mg_restrict: buffers"
    );
    for kc in kc0 as usize..kc1 as usize {
        for cc in 0..wc {
            let mut s = 0.0;
            for k in 2 * kc..(2 * kc + 2).min(end) {
                for c in 2 * cc..(2 * cc + 2).min(w) {
                    s += r[(k - row0) * w + c];
                }
            }
            b_coarse[kc * wc + cc] = s;
            x_coarse[(kc + 1) * wc + cc] = 0.0;
        }
    }
}
