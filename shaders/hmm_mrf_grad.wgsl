// hmm_mrf_grad: gradient and diagonal curvature of hmm-mrf's M-step objective Q_MAP over the
// log-odds transition maps u = logit(p01), v = logit(p10) (docs/methods.md G.2), one invocation per
// cell, f64: the per-cell Q terms from the E-step's expected counts plus the 8-point stencil of the
// Gaussian MRF prior. CPU reference: kernels_ref/src/hmm_mrf_grad.rs (finite-difference tested).
//   ∂Q/∂u_i  = N01 − (N00 + N01) σ(u_i) − [2β Σ_j w_ij (f_i − f_j) + λ (f_i − μ_u)] f'_i
//   ∂²Q/∂u_i² ≈ −(N00 + N01) σ(u_i)(1 − σ(u_i)) − (2β Σ_j w_ij + λ) f'_i²   (v alike with N10, N11)
// with f = u, f' = 1 (log odds: the curvature is exact) or f = σ(u), f' = σ(1 − σ) (prob-space:
// the Gauss–Newton curvature).
// Inputs: params, stats (E-step counts), uv. Output: grad[i] = (g_u, g_v, h_u, h_v).

#import hmm
#import hmm_mrf

const WG_SIZE = 64u;

@group(0) @binding(0) var<uniform> params: HmmMrfParams;
@group(0) @binding(1) var<storage, read> stats: array<HmmStats>;
@group(0) @binding(2) var<storage, read> uv: array<vec2<f64>>;
@group(0) @binding(3) var<storage, read_write> grad: array<vec4<f64>>;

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
    let c = i32(i % params.width);
    let k = i32(i / params.width);
    let x = uv[i];
    let fx = prior_value(x);
    var s = vec2<f64>(f64(0.0), f64(0.0));
    var sw = f64(0.0);
    for (var m = 0u; m < 8u; m++) {
        let j = neighbour_index(c, k, m);
        if j >= 0 {
            let wt = pair_weight(m);
            s += wt * (fx - prior_value(uv[j]));
            sw += wt;
        }
    }
    let n = vec4<f64>(stats[i].n);
    let su = sigmoid_f64(x.x);
    let sv = sigmoid_f64(x.y);
    let one = f64(1.0);
    var df = vec2<f64>(one, one);
    if params.space == HMM_MRF_PROB {
        df = vec2<f64>(su * (one - su), sv * (one - sv));
    }
    let two_beta = f64(2.0) * params.beta;
    let h_prior = two_beta * sw + params.lambda;
    grad[i] = vec4<f64>(
        n.y - (n.x + n.y) * su - (two_beta * s.x + params.lambda * (fx.x - params.mu_u)) * df.x,
        n.z - (n.z + n.w) * sv - (two_beta * s.y + params.lambda * (fx.y - params.mu_v)) * df.y,
        -(n.x + n.y) * su * (one - su) - h_prior * df.x * df.x,
        -(n.z + n.w) * sv * (one - sv) - h_prior * df.y * df.y,
    );
}
