// mrf_cg_step: the update of one conjugate-gradient iteration on one tile (row band):
// x += α·p, r −= α·q (skipped when α = 0: the solve has stopped, or this is the start-up pass that
// only needs the sums), and one partial sum (Σ r², Σ r²·m) per workgroup, m = 1/diag(H) (Jacobi):
// the new r·r (convergence) and r·z (β) — folded across tiles by reduce_sum, turned into β by
// mrf_cg_scalars. α comes from the CG state buffer, never from the host: an iteration reads nothing back.
// Inputs: params, state, minv, q (rows × width), p (halo layout). In/out: x (halo layout), r.
// Dispatch: one invocation per cell, 1-D workgroups of WG_SIZE = 256 (one workgroup_sum per
// workgroup), 2-D grid of workgroups past 65535 groups.
// CPU reference: kernels_ref/src/mrf_cg_step.rs.

#import mrf
#import reduce

@group(0) @binding(0) var<uniform> params: MrfParams;
@group(0) @binding(1) var<storage, read> state: CgState;
@group(0) @binding(2) var<storage, read> minv: array<f32>;
@group(0) @binding(3) var<storage, read> p: array<f32>;
@group(0) @binding(4) var<storage, read> q: array<f32>;
@group(0) @binding(5) var<storage, read_write> x: array<f32>;
@group(0) @binding(6) var<storage, read_write> r: array<f32>;
@group(0) @binding(7) var<storage, read_write> partials: array<vec2<f32>>;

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
        let alpha = state.alpha;
        var ri = r[i];
        if alpha != 0.0 {
            let h = i + params.width;
            x[h] = x[h] + alpha * p[h];
            ri = ri - alpha * q[i];
            r[i] = ri;
        }
        acc = vec2<f32>(ri * ri, ri * ri * minv[i]);
    }
    let total = workgroup_sum(local_ix, acc);
    if local_ix == 0u {
        partials[wg] = total;
    }
}
