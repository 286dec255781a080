// The free-boundary neighbour sum shared by the MRF stencil kernels (mrf_sweep, mrf_residual,
// mrf_apply). CPU twin: kernels_ref/src/mrf_common.rs (`neighbour_sum`).
//
// A kernel that imports this file defines `fn mrf_load(ix: u32) -> f32`, the read of the
// halo-layout field (x or p) whose neighbours are summed: WGSL cannot pass a storage array to a
// function, so the field comes in through this one kernel-provided accessor.

#import mrf

// (Σ_j w_ij x_j, Σ_j w_ij) over the in-grid neighbours of band-local cell (col, k), x read through
// `mrf_load` in the halo layout. Neighbours outside the grid (global rows < 0 or ≥ height, columns
// outside [0, width)) are absent (free boundary).
// Mirrors kernels_ref::mrf_common::neighbour_sum term for term (same order of additions), written
// without loops or branches: every load is at an in-buffer index (columns clamped, rows within the
// halo layout) and an absent neighbour's term is dropped by a select, so a SIMD group of border and
// interior cells runs one path (a loop with `continue`s ran 2× slower on lavapipe). A dropped term
// leaves the sums bit for bit as the loop did, even when the value loaded there is NaN.
fn neighbour_sum(p: MrfParams, col: u32, k: u32) -> vec2<f32> {
    let row = p.row0 + k;
    let up = row > 0u;
    let down = row + 1u < p.height;
    let left = col > 0u;
    let right = col + 1u < p.width;
    let cl = select(col, col - 1u, left);
    let cr = select(col, col + 1u, right);
    // Rows k, k + 1, k + 2 of the halo layout are the grid rows above, at and below the cell.
    let ru = k * p.width;
    let rm = ru + p.width;
    let rd = rm + p.width;
    let diag = p.w_diag != 0.0;
    let wd = p.w_diag;
    var s = 0.0;
    var ws = 0.0;
    var on = up && left && diag;
    s = select(s, s + wd * mrf_load(ru + cl), on);
    ws = select(ws, ws + wd, on);
    on = up;
    s = select(s, s + mrf_load(ru + col), on);
    ws = select(ws, ws + 1.0, on);
    on = up && right && diag;
    s = select(s, s + wd * mrf_load(ru + cr), on);
    ws = select(ws, ws + wd, on);
    on = left;
    s = select(s, s + mrf_load(rm + cl), on);
    ws = select(ws, ws + 1.0, on);
    on = right;
    s = select(s, s + mrf_load(rm + cr), on);
    ws = select(ws, ws + 1.0, on);
    on = down && left && diag;
    s = select(s, s + wd * mrf_load(rd + cl), on);
    ws = select(ws, ws + wd, on);
    on = down;
    s = select(s, s + mrf_load(rd + col), on);
    ws = select(ws, ws + 1.0, on);
    on = down && right && diag;
    s = select(s, s + wd * mrf_load(rd + cr), on);
    ws = select(ws, ws + wd, on);
    return vec2<f32>(s, ws);
}
