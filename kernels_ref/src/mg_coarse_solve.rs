//! CPU reference of `shaders/mg_coarse_solve.wgsl`: the coarsest level of the GPU V-cycle, `x = H⁻¹ b`
//! as a product with the dense inverse (computed once per solve on the host, in f64, from a sparse
//! Cholesky factor). `H⁻¹` is symmetric, so its column-major and row-major layouts coincide; the GPU
//! reads it so that neighbouring invocations (rows) read neighbouring words.

use crate::types::MgParams;

/// `x[cw + i] = Σ_j minv[j·n + i] · b[j]` for `i < n = params.cells` (`x` in the halo layout of a grid
/// `params.coarse_width` wide), summed over `j` in order.
pub fn mg_coarse_solve(params: &MgParams, minv: &[f64], b: &[f64], x: &mut [f64]) {
    let (n, cw) = (params.cells as usize, params.coarse_width as usize);
    assert!(
        minv.len() >= n * n && b.len() >= n && x.len() >= n + cw,
        "mg_coarse_solve: buffers"
    );
    for i in 0..n {
        let mut s = 0.0;
        for j in 0..n {
            s += minv[j * n + i] * b[j];
        }
        x[cw + i] = s;
    }
}
