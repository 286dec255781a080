// The free-boundary neighbour sum shared by the MRF stencil kernels (mrf_sweep, mrf_residual,
// mrf_apply). CPU twin: kernels_ref/src/mrf_common.rs (`neighbour_sum`).
//
// A kernel that imports this file defines `fn mrf_load(ix: u32) -> f32`, the read of the
// halo-layout field (x or p) whose neighbours are summed: WGSL cannot pass a storage array to a
// function, so the field comes in through this one kernel-provided accessor.

#import mrf

// (Σ_j w_ij x_j, Σ_j w_ij) over the in-grid neighbours of band-local cell (col, k), x read through
// `mrf_load` in the halo layout. Neighbours outside the grid (global rows < 0 or ≥ height, columns
// outside [0, width)) are absent (free boundary); halo rows outside the grid are never read.
// Mirrors kernels_ref::mrf_common::neighbour_sum term for term (same order of additions).
fn neighbour_sum(p: MrfParams, col: u32, k: u32) -> vec2<f32> {
    let w = i32(p.width);
    let row = i32(p.row0 + k);
    let c0 = i32(col);
    var s = 0.0;
    var ws = 0.0;
    for (var dy = -1; dy <= 1; dy++) {
        let r = row + dy;
        if r < 0 || r >= i32(p.height) {
            continue;
        }
        for (var dx = -1; dx <= 1; dx++) {
            if dx == 0 && dy == 0 {
                continue;
            }
            let c = c0 + dx;
            if c < 0 || c >= w {
                continue;
            }
            let wij = select(1.0, p.w_diag, dx != 0 && dy != 0);
            if wij == 0.0 {
                continue;
            }
            let ix = u32((i32(k) + 1 + dy) * w + c);
            s += wij * mrf_load(ix);
            ws += wij;
        }
    }
    return vec2<f32>(s, ws);
}
