// Workgroup reduction shared by every kernel that emits partial sums (mrf_residual, mrf_apply,
// mrf_cg_step, reduce_sum). CPU twin: kernels_ref/src/reduce_sum.rs (`workgroup_sum`, same order).
// Kernels that import this use WG_SIZE as their 1-D workgroup size.

const WG_SIZE = 256u;
// Two stages of 16: invocation l < 16 sums v[l], v[l + 16], …, v[l + 240]; invocation 0 sums those
// 16. Two barriers instead of the nine of a binary tree: on lavapipe (software Vulkan, where
// barriers are costly) a 1024×1024 CG solve took ~20 % less CPU time than with the tree; on a GPU
// the 16 strided reads are bank-conflict-free and cost about what the tree's levels did.
const WG_LANES = 16u;

var<workgroup> wg_partial: array<vec2<f32>, WG_SIZE>;
var<workgroup> wg_lane: array<vec2<f32>, WG_LANES>;

// Sum of `v` over the workgroup. Every invocation must call it (it has barriers: uniform control
// flow); the result is valid in invocation 0 only.
fn workgroup_sum(local_ix: u32, v: vec2<f32>) -> vec2<f32> {
    wg_partial[local_ix] = v;
    workgroupBarrier();
    if local_ix < WG_LANES {
        var s = vec2<f32>(0.0);
        for (var j = 0u; j < WG_SIZE / WG_LANES; j++) {
            s += wg_partial[local_ix + WG_LANES * j];
        }
        wg_lane[local_ix] = s;
    }
    workgroupBarrier();
    var total = vec2<f32>(0.0);
    if local_ix == 0u {
        for (var l = 0u; l < WG_LANES; l++) {
            total += wg_lane[l];
        }
    }
    return total;
}
