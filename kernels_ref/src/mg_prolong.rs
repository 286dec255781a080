//! CPU reference of `shaders/mg_prolong.wgsl`: the multigrid prolongation on one fine row band —
//! every fine cell adds its aggregate's coarse correction times `scale` (piecewise constant,
//! over-corrected: `src/solver/multigrid.rs`).

use crate::types::MgParams;

/// `x[(k + 1)·width + c] += scale · x_coarse[(k/2 + 1)·coarse_width + c/2]` for every cell `(c, k)`
/// of the band (`x` and `x_coarse` in the halo layout; fine halo rows untouched).
pub fn mg_prolong(params: &MgParams, x_coarse: &[f64], x: &mut [f64]) {
    let (w, wc) = (params.width as usize, params.coarse_width as usize);
    let (row0, rows) = (params.row0 as usize, params.rows as usize);
    let (_, kc1) = params.coarse_rows();
    assert!(
        wc == w.div_ceil(2)
            && x.len() >= (rows + 2) * w
            && x_coarse.len() >= (kc1 as usize + 1) * wc,
        "mg_prolong: buffers"
    );
    let scale = params.scale as f64;
    for kl in 0..rows {
        let kc = (row0 + kl) / 2;
        for c in 0..w {
            x[(kl + 1) * w + c] += scale * x_coarse[(kc + 1) * wc + c / 2];
        }
    }
}
