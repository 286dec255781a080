//! CPU reference of `shaders/mrf_sweep.wgsl`: one colour of a 4-colour SOR sweep of `H x = b`
//! (`H = diag(d) + c·L_w`, see [`MrfParams`]), in f64.
//!
//! The update is the exact conditional mean of the Gaussian MRF at one cell, relaxed by ω:
//! `x_i ← (1−ω)·x_i + ω·(b_i + c·Σ_j w_ij x_j) / (d_i + c·Σ_j w_ij)`.

use rayon::prelude::*;

use crate::mrf_common::for_row;
use crate::types::MrfParams;

/// Update every cell of colour `p.colour` in the band's rows of `x` (halo layout), in place.
pub fn mrf_sweep(p: &MrfParams, d: &[f64], b: &[f64], x: &mut [f64]) {
    let w = p.width as usize;
    let n = w * p.rows as usize;
    assert!(
        d.len() >= n && b.len() >= n && x.len() >= n + 2 * w,
        "mrf_sweep: buffers smaller than the band"
    );
    // Cells of one colour never neighbour each other, so reading the old `x` for the whole colour
    // and writing afterwards is exactly the sequential Gauss–Seidel order within the colour.
    let updates: Vec<(usize, f64)> = (0..p.rows)
        .into_par_iter()
        .flat_map_iter(|k| {
            let row = p.row0 + k;
            let xs = &*x;
            let mut out = Vec::with_capacity(w / 2 + 1);
            // Colour `(col % 2) + 2·(row % 2)`: this row holds the colour iff the row parity matches.
            if p.colour / 2 == row % 2 {
                let c = p.coupling as f64;
                let om = p.omega as f64;
                for_row(p, xs, k, p.colour % 2, 2, |col, s, ws| {
                    let i = k as usize * w + col as usize;
                    let gs = (b[i] + c * s) / (d[i] + c * ws);
                    out.push((i + w, (1.0 - om) * xs[i + w] + om * gs));
                });
            }
            out
        })
        .collect();
    for (ix, v) in updates {
        x[ix] = v;
    }
}
