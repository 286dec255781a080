// mg_restrict: the multigrid restriction of one fine row band: every coarse cell of the band's coarse
// rows gets b_c = the sum of the fine residual r over its 2×2 aggregate (clipped to the grid; row by
// row, left to right), and its correction starts at x_c = 0 (the next level smooths from zero).
// Inputs: params (row0 even, so no aggregate straddles two bands), r (rows × width). Outputs: b_c
// (the coarse grid, no halos), x_c (coarse halo layout; halo rows untouched).
// Dispatch: one invocation per coarse cell of the band (coarse_width × coarse rows), 1-D workgroups
// of 256, 2-D grid of workgroups past 65535 groups. Neighbouring invocations read neighbouring pairs
// of fine words and write neighbouring coarse words (coalesced).
// CPU reference: kernels_ref/src/mg_restrict.rs.

#import mg

const WG_SIZE = 256u;

@group(0) @binding(0) var<uniform> params: MgParams;
@group(0) @binding(1) var<storage, read> r: array<f32>;
@group(0) @binding(2) var<storage, read_write> b_c: array<f32>;
@group(0) @binding(3) var<storage, read_write> x_c: array<f32>;

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let j = (wg_id.y * n_wg.x + wg_id.x) * WG_SIZE + local_ix;
    let wc = params.coarse_width;
    let kc0 = params.row0 / 2u;
    let end = params.row0 + params.rows;
    let kc1 = (end + 1u) / 2u;
    if j >= wc * (kc1 - kc0) {
        return;
    }
    let kc = kc0 + j / wc;
    let cc = j % wc;
    let k_end = min(2u * kc + 2u, end);
    let c_end = min(2u * cc + 2u, params.width);
    var s = 0.0;
    for (var k = 2u * kc; k < k_end; k++) {
        for (var c = 2u * cc; c < c_end; c++) {
            s += r[(k - params.row0) * params.width + c];
        }
    }
    b_c[kc * wc + cc] = s;
    x_c[(kc + 1u) * wc + cc] = 0.0;
}
