// reduce_sum: one level of the GPU reduction of partial sums: out[g] = Σ in[g·256 .. g·256 + 256)
// (vec2: two sums at once, e.g. (Σ r², Σ b²)). The host runs it level after level, ⌈n/256⌉ outputs
// each, until one value remains (1 Mi cells: 4096 partials → 16 → 1), so the grid and its partials
// stay on the GPU and a convergence test reads back 8 bytes.
// Inputs: params.n (number of valid inputs), input. Output: output[linear workgroup id].
// Dispatch: one invocation per input, 1-D workgroups of WG_SIZE = 256 (workgroup_sum of
// shared/reduce.wgsl), 2-D grid of workgroups past 65535 groups; inputs past n count as 0.
// CPU reference: kernels_ref/src/reduce_sum.rs (same summation order).

#import reduce

// Keep in sync with `ReduceParams` in kernels_ref/src/reduce_sum.rs.
struct ReduceParams {
    n: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> params: ReduceParams;
@group(0) @binding(1) var<storage, read> input: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read_write> output: array<vec2<f32>>;

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let wg = wg_id.y * n_wg.x + wg_id.x;
    let i = wg * WG_SIZE + local_ix;
    var v = vec2<f32>(0.0);
    if i < params.n {
        v = input[i];
    }
    let total = workgroup_sum(local_ix, v);
    if local_ix == 0u {
        output[wg] = total;
    }
}
