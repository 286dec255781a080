// mrf_apply: the matrix-free product q = H p on one tile (row band), and one partial sum (Σ p·q, 0)
// per workgroup — the curvature p·Hp of conjugate gradients, folded across tiles by reduce_sum.
// Inputs: params, d (rows × width), p (halo layout, halos exchanged). Outputs: q (rows × width),
// partials[linear workgroup id] = (Σ p_i q_i, 0) over the workgroup's cells.
// Dispatch: one invocation per cell, 1-D workgroups of WG_SIZE = 256 (one workgroup_sum per
// workgroup), 2-D grid of workgroups past 65535 groups.
// CPU reference: kernels_ref/src/mrf_apply.rs.

#import mrf_stencil
#import reduce

@group(0) @binding(0) var<uniform> params: MrfParams;
@group(0) @binding(1) var<storage, read> d: array<f32>;
@group(0) @binding(2) var<storage, read> p: array<f32>;
@group(0) @binding(3) var<storage, read_write> q: array<f32>;
@group(0) @binding(4) var<storage, read_write> partials: array<vec2<f32>>;

fn mrf_load(ix: u32) -> f32 {
    return p[ix];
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
        let pi = p[i + params.width];
        let qi = (d[i] + params.coupling * ns.y) * pi - params.coupling * ns.x;
        q[i] = qi;
        acc = vec2<f32>(pi * qi, 0.0);
    }
    let total = workgroup_sum(local_ix, acc);
    if local_ix == 0u {
        partials[wg] = total;
    }
}
