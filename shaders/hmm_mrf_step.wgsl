// hmm_mrf_step: the accepted line-search step of hmm-mrf's M-step (docs/methods.md G.3),
// θ ← θ + α d with d = g ⊘ |h| from the last hmm_mrf_grad, one invocation per cell, f64.
// CPU reference: kernels_ref/src/hmm_mrf_step.rs.

#import hmm_mrf

const WG_SIZE = 64u;

@group(0) @binding(0) var<uniform> params: HmmMrfParams;
@group(0) @binding(1) var<storage, read> grad: array<vec4<f64>>;
@group(0) @binding(2) var<storage, read_write> uv: array<vec2<f64>>;

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let i = (wg_id.y * n_wg.x + wg_id.x) * WG_SIZE + local_ix;
    if i >= params.n_cells {
        return;
    }
    uv[i] += params.alpha * direction(grad[i]);
}
