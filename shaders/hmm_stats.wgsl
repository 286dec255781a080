// hmm_stats: the E-step of hmm-mrf's MAP-EM (docs/methods.md G.3) — every cell's expected transition
// counts, log-likelihood and γ₀(1) at its current log-odds parameters (u, v), one invocation per
// cell, by the f32 forward smoothing of shared/hmm_forward.wgsl (hmm_em's E-step; its header has
// the maths). The parameters are read in f64 (the M-step's precision) and rounded once.
// CPU reference: kernels_ref/src/hmm_stats.rs.
// Inputs: params (n_cells, n_steps, words_per_step, emission), codes, uv.
// In/out: stats[i] (rho1 read as P(s₀ = 1), replaced by γ₀(1) where the cell has observations;
// cells the host flagged HMM_UNOBSERVED are skipped: their counts stay 0).

#import hmm_forward

const WG_SIZE = 64u;
const EPS_P = 1e-6;

@group(0) @binding(0) var<uniform> params: HmmParams;
@group(0) @binding(1) var<storage, read> codes: array<u32>;
@group(0) @binding(2) var<storage, read> uv: array<vec2<f64>>;
@group(0) @binding(3) var<storage, read_write> stats: array<HmmStats>;

fn prob(x: f64) -> f32 {
    return clamp(1.0 / (1.0 + exp(-f32(x))), EPS_P, 1.0 - EPS_P);
}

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
    var st = stats[i];
    if (st.flags & HMM_UNOBSERVED) != 0u {
        return;
    }
    let x = uv[i];
    let f = hmm_forward(i, prob(x.x), prob(x.y), st.rho1);
    st.n = f.n;
    st.loglik = f.loglik;
    st.n_obs = f.n_obs;
    if f.n_obs > 0u {
        st.rho1 = clamp(f.gamma1, 0.0, 1.0);
    } else {
        st.n = vec4<f32>(0.0);
    }
    stats[i] = st;
}
