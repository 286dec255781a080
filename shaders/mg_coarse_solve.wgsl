// mg_coarse_solve: the coarsest level of the GPU V-cycle, x = H⁻¹ b as a product with the dense
// inverse (params.cells ≤ a few hundred; computed once per solve on the host in f64, uploaded in f32).
// H⁻¹ is symmetric: invocation i reads column i, minv[j·n + i] for j = 0 … n − 1, so neighbouring
// invocations read neighbouring words at every step (coalesced), and sums over j in order.
// Inputs: params (cells, coarse_width), minv (n × n), b (n). Output: x (halo layout of a grid
// coarse_width wide; halo rows untouched).
// Dispatch: one invocation per cell, 1-D workgroups of 256.
// CPU reference: kernels_ref/src/mg_coarse_solve.rs.

#import mg

const WG_SIZE = 256u;

@group(0) @binding(0) var<uniform> params: MgParams;
@group(0) @binding(1) var<storage, read> minv: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> x: array<f32>;

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let i = (wg_id.y * n_wg.x + wg_id.x) * WG_SIZE + local_ix;
    let n = params.cells;
    if i >= n {
        return;
    }
    var s = 0.0;
    for (var j = 0u; j < n; j++) {
        s += minv[j * n + i] * b[j];
    }
    x[params.coarse_width + i] = s;
}
