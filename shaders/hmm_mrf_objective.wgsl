// hmm_mrf_objective: one line-search evaluation of hmm-mrf's M-step (docs/methods.md G.3–G.4): the
// terms of Q_MAP at θ + α d, d = g ⊘ |h| the preconditioned ascent direction of the last
// hmm_mrf_grad, summed per workgroup in f64. CPU reference: kernels_ref/src/hmm_mrf_objective.rs.
//   data_i  = N01 ln σ(u'_i) + N00 ln(1 − σ(u'_i)) + N10 ln σ(v'_i) + N11 ln(1 − σ(v'_i))
//   prior_i = −(λ/2)[(f(u'_i) − μ_u)² + …] − β Σ_{j ∈ half stencil} w_ij [(f(u'_i) − f(u'_j))² + …]
// with u' = u + α d_u (each pair counted once, by its lower-left cell) and f the prior's variable
// (u itself, or σ(u) in the prob-space variant). Also summed: the E-step's
// ln p(O_i | θ) (log posterior = Σ loglik + Σ prior at α = 0), and the max |g| (stopping test).
// Output: partials[workgroup] = (Σ data, Σ prior, Σ loglik, max |g|); the host adds the partials.

#import hmm
#import hmm_mrf

const WG_SIZE = 256u;

@group(0) @binding(0) var<uniform> params: HmmMrfParams;
@group(0) @binding(1) var<storage, read> stats: array<HmmStats>;
@group(0) @binding(2) var<storage, read> uv: array<vec2<f64>>;
@group(0) @binding(3) var<storage, read> grad: array<vec4<f64>>;
@group(0) @binding(4) var<storage, read_write> partials: array<vec4<f64>>;

var<workgroup> wg_acc: array<vec4<f64>, WG_SIZE>;

fn moved(i: u32) -> vec2<f64> {
    return uv[i] + params.alpha * direction(grad[i]);
}

@compute @workgroup_size(WG_SIZE)
fn main(
    @builtin(workgroup_id) wg_id: vec3<u32>,
    @builtin(num_workgroups) n_wg: vec3<u32>,
    @builtin(local_invocation_index) local_ix: u32,
) {
    let wg = wg_id.y * n_wg.x + wg_id.x;
    let i = wg * WG_SIZE + local_ix;
    let zero = f64(0.0);
    var acc = vec4<f64>(zero, zero, zero, zero);
    if i < params.n_cells {
        let c = i32(i % params.width);
        let k = i32(i / params.width);
        let x = moved(i);
        let n = vec4<f64>(stats[i].n);
        let lu = log_sigmoids_f64(x.x);
        let lv = log_sigmoids_f64(x.y);
        acc.x = n.y * lu.x + n.x * lu.y + n.z * lv.x + n.w * lv.y;
        let fx = prior_value(x);
        let du = fx.x - params.mu_u;
        let dv = fx.y - params.mu_v;
        var pairs = zero;
        for (var h = 0u; h < 4u; h++) {
            let m = select(select(5u, 4u, h == 2u), h * 2u, h < 2u);
            let j = neighbour_index(c, k, m);
            if j >= 0 {
                let e = fx - prior_value(moved(u32(j)));
                pairs += pair_weight(m) * (e.x * e.x + e.y * e.y);
            }
        }
        acc.y = -f64(0.5) * params.lambda * (du * du + dv * dv) - params.beta * pairs;
        acc.z = f64(stats[i].loglik);
        let g = grad[i];
        acc.w = max(abs(g.x), abs(g.y));
    }
    // Tree reduction: sums in x, y, z, the maximum in w.
    wg_acc[local_ix] = acc;
    workgroupBarrier();
    for (var half = WG_SIZE / 2u; half > 0u; half >>= 1u) {
        if local_ix < half {
            let a = wg_acc[local_ix];
            let b = wg_acc[local_ix + half];
            wg_acc[local_ix] = vec4<f64>(a.xyz + b.xyz, max(a.w, b.w));
        }
        workgroupBarrier();
    }
    if local_ix == 0u {
        partials[wg] = wg_acc[0];
    }
}
