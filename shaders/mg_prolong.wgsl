// mg_prolong: the multigrid prolongation on one fine row band: every fine cell adds its aggregate's
// coarse correction times params.scale (piecewise constant, over-corrected: src/solver/multigrid.rs).
// Inputs: params, x_c (coarse halo layout). In/out: x (fine halo layout; halo rows untouched — the
// host exchanges them before the next sweep).
// Dispatch: one invocation per fine cell of the band, 1-D workgroups of 256, 2-D grid of workgroups
// past 65535 groups.
// CPU reference: kernels_ref/src/mg_prolong.rs.

#import mg

const WG_SIZE = 256u;

@group(0) @binding(0) var<uniform> params: MgParams;
@group(0) @binding(1) var<storage, read> x_c: array<f32>;
@group(0) @binding(2) var<storage, read_write> x: array<f32>;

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
    let kc = (params.row0 + i / params.width) / 2u;
    let c = i % params.width;
    let h = i + params.width;
    x[h] = x[h] + params.scale * x_c[(kc + 1u) * params.coarse_width + c / 2u];
}
