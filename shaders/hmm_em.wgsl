// hmm_em: one Baum–Welch iteration (docs/methods.md F.4) of every cell's 2-state HMM, one invocation
// per cell, f32: the E-step of shared/hmm_forward.wgsl (gaps in closed form, forward smoothing; its
// header has the maths) and the M-step. CPU reference: kernels_ref/src/hmm_em.rs.
// Inputs: params, codes (params.n_steps × params.words_per_step words).
// In/out: cells (a, b, ρ₁, logL, iterations, flags), active_cells[params.slot] (+1 per cell still active).

#import hmm_forward

const WG_SIZE = 64u;
const EPS_P = 1e-6;

@group(0) @binding(0) var<uniform> params: HmmParams;
@group(0) @binding(1) var<storage, read> codes: array<u32>;
@group(0) @binding(2) var<storage, read_write> cells: array<HmmCell>;
@group(0) @binding(3) var<storage, read_write> active_cells: array<atomic<u32>>;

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
    var cell = cells[i];
    if (cell.flags & (HMM_CONVERGED | HMM_UNOBSERVED)) != 0u {
        return;
    }
    let a = cell.a;
    let b = cell.b;
    let f = hmm_forward(i, a, b, cell.rho1);
    cell.n_obs = f.n_obs;
    if f.n_obs == 0u {
        cell.flags |= HMM_UNOBSERVED;
        cells[i] = cell;
        return;
    }
    let n = f.n;
    let loglik = f.loglik;
    let gamma1 = f.gamma1;
    // M-step (F.4), MAP under the Beta(1 + prior_move, 1 + prior_stay) prior on a and on b; keep
    // a parameter whose counts are (numerically) zero.
    let pm = params.prior_move;
    let pp = params.prior_move + params.prior_stay;
    let da = n[0] + n[1] + pp;
    let db = n[2] + n[3] + pp;
    let a1 = clamp(select(a, (n[1] + pm) / da, da > 1e-12), EPS_P, 1.0 - EPS_P);
    let b1 = clamp(select(b, (n[2] + pm) / db, db > 1e-12), EPS_P, 1.0 - EPS_P);
    let converged = cell.iters > 0u
        && abs(loglik - cell.loglik) <= params.tol_ll * abs(loglik)
        && max(abs(a1 - cell.a), abs(b1 - cell.b)) <= params.tol_param;
    cell.a = a1;
    cell.b = b1;
    cell.rho1 = clamp(gamma1, 0.0, 1.0);
    cell.loglik = loglik;
    cell.iters += 1u;
    if converged {
        cell.flags |= HMM_CONVERGED;
    } else {
        atomicAdd(&active_cells[params.slot], 1u);
    }
    cells[i] = cell;
}
