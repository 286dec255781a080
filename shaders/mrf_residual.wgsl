// mrf_residual: r = b − H x on one tile (row band), and one partial sum (Σ r², Σ b²) per workgroup —
// the two sums whose ratio is the convergence test; reduce_sum folds the partials of all tiles on
// the GPU, so testing convergence reads back two floats, never the grid.
// Inputs: params, d, b (rows × width), x (halo layout, halos exchanged). Outputs: r (rows × width),
// partials[linear workgroup id] = (Σ r², Σ b²) over the workgroup's cells.
// Dispatch: one invocation per cell, 1-D workgroups of WG_SIZE = 256 (shared/reduce.wgsl: one
// workgroup_sum per workgroup, 256 cells → one partial), 2-D grid of workgroups past 65535 groups;
// workgroups of the fold with no cells write (0, 0).
// CPU reference: kernels_ref/src/mrf_residual.rs.

#import mrf_stencil
#import reduce

@group(0) @binding(0) var<uniform> params: MrfParams;
@group(0) @binding(1) var<storage, read> d: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> x: array<f32>;
@group(0) @binding(4) var<storage, read_write> r: array<f32>;
@group(0) @binding(5) var<storage, read_write> partials: array<vec2<f32>>;

fn mrf_load(ix: u32) -> f32 {
    return x[ix];
}

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let wg = wg_id.y * n_wg.x + wg_id.x;
    let i = wg * WG_SIZE + local_ix;
    var acc = vec2<f32>(0.0);
    if i < params.width * params.rows {
        let k = i / params.width;
        let col = i % params.width;
        let ns = neighbour_sum(params, col, k);
        let hx = (d[i] + params.coupling * ns.y) * x[i + params.width] - params.coupling * ns.x;
        let ri = b[i] - hx;
        r[i] = ri;
        acc = vec2<f32>(ri * ri, b[i] * b[i]);
    }
    // No early return above: the reduction has barriers (uniform control flow).
    let total = workgroup_sum(local_ix, acc);
    if local_ix == 0u {
        partials[wg] = total;
    }
}
