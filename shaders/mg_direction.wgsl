// mg_direction: the new search direction of multigrid-preconditioned CG on one tile (row band):
// p ← z + β·p, z the V-cycle's output; β = 0 (a (re)start) gives p = z exactly, whatever p held.
// β comes from the CG state buffer (mrf_cg_scalars), not from the host.
// Inputs: params, state, z (halo layout). In/out: p (halo layout; own rows only — the host
// exchanges the halo rows before the next mrf_apply).
// Dispatch: one invocation per cell, 1-D workgroups of 256, 2-D grid of workgroups past 65535 groups.
// CPU reference: kernels_ref/src/mg_direction.rs.

#import mrf

const WG_SIZE = 256u;

@group(0) @binding(0) var<uniform> params: MrfParams;
@group(0) @binding(1) var<storage, read> state: CgState;
@group(0) @binding(2) var<storage, read> z: array<f32>;
@group(0) @binding(3) var<storage, read_write> p: array<f32>;

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let i = (wg_id.y * n_wg.x + wg_id.x) * WG_SIZE + local_ix;
    if i >= params.width * params.rows {
        return;
    }
    let h = i + params.width;
    let beta = state.beta;
    var pn = z[h];
    if beta != 0.0 {
        pn = pn + beta * p[h];
    }
    p[h] = pn;
}
