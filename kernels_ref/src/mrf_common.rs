//! The stencil shared by the MRF kernels: neighbour sums of `x` around one cell with free boundary.

use crate::types::MrfParams;

/// `(Σ_j w_ij x_j, Σ_j w_ij)` over the in-grid neighbours of band-local cell `(col, k)`.
/// `x` has the halo layout of [`MrfParams`] (row `k` at `(k + 1)·width`).
#[inline]
pub fn neighbour_sum<T: Copy + Into<f64>>(p: &MrfParams, x: &[T], col: u32, k: u32) -> (f64, f64) {
    let w = p.width as i64;
    let row = (p.row0 + k) as i64;
    let col = col as i64;
    let mut s = 0.0;
    let mut ws = 0.0;
    for dy in -1i64..=1 {
        let r = row + dy;
        if r < 0 || r >= p.height as i64 {
            continue;
        }
        for dx in -1i64..=1 {
            if dx == 0 && dy == 0 {
                continue;
            }
            let c = col + dx;
            if c < 0 || c >= w {
                continue;
            }
            let wij = if dx != 0 && dy != 0 {
                p.w_diag as f64
            } else {
                1.0
            };
            if wij == 0.0 {
                continue;
            }
            let ix = ((k as i64 + 1 + dy) * w + c) as usize;
            s += wij * x[ix].into();
            ws += wij;
        }
    }
    (s, ws)
}
