// mg_dot: one partial sum (Σ r², Σ r·z) per workgroup on one tile (row band) for multigrid-
// preconditioned CG, z the V-cycle's output: the new r·r (convergence) and r·z (β) — what
// mrf_cg_step sums for Jacobi's z = m·r. Folded across tiles by reduce_sum, turned into β by
// mrf_cg_scalars.
// Inputs: params, r (rows × width), z (halo layout). Output: partials[linear workgroup id].
// Dispatch: one invocation per cell, 1-D workgroups of WG_SIZE = 256 (one workgroup_sum per
// workgroup), 2-D grid of workgroups past 65535 groups.
// CPU reference: kernels_ref/src/mg_dot.rs.

#import mrf
#import reduce

@group(0) @binding(0) var<uniform> params: MrfParams;
@group(0) @binding(1) var<storage, read> r: array<f32>;
@group(0) @binding(2) var<storage, read> z: array<f32>;
@group(0) @binding(3) var<storage, read_write> partials: array<vec2<f32>>;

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
        let ri = r[i];
        acc = vec2<f32>(ri * ri, ri * z[i + params.width]);
    }
    // No early return above: the reduction has barriers (uniform control flow).
    let total = workgroup_sum(local_ix, acc);
    if local_ix == 0u {
        partials[wg] = total;
    }
}
