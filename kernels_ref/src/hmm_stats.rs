//! CPU reference of `shaders/hmm_stats.wgsl`: the E-step of `hmm-mrf`'s MAP-EM (docs/methods.md
//! G.3) — every cell's expected transition counts, log-likelihood and `γ₀(1)` at its log-odds
//! parameters `(u, v)` — by `hmm_em`'s algorithm ([`crate::hmm_em::stats_gaps`]: gaps in closed
//! form, forward smoothing), in f64. The `hmm-mrf` CPU path calls [`hmm_stats_main`] directly and
//! keeps the f64 statistics; [`hmm_stats`] stores them as the shader does.

use rayon::prelude::*;

use crate::hmm_em::{EPS_P, Stats, code_at, stats_gaps};
use crate::hmm_mrf_grad::sigmoid;
use crate::types::{HmmParams, HmmStats, hmm_flag};

/// `σ(x)` clamped to `[ε_p, 1 − ε_p]`: the probability the E-step runs at.
pub fn prob(x: f64) -> f64 {
    sigmoid(x).clamp(EPS_P, 1.0 - EPS_P)
}

/// One invocation: the E-step statistics of cell `i` at `uv = (u, v)` with `P(s₀ = 1) = rho1`.
pub fn hmm_stats_main(p: &HmmParams, codes: &[u32], i: u32, uv: [f64; 2], rho1: f64) -> Stats {
    stats_gaps(prob(uv[0]), prob(uv[1]), rho1, p.n_steps, |t| {
        code_at(codes, p.words_per_step, i, t)
    })
}

/// The E-step of every cell (`p.n_cells`): `stats[i]` gets the counts, log-likelihood and number of
/// observations; its `rho1` is read as `P(s₀ = 1)` and replaced by `γ₀(1)` where the cell has
/// observations; cells flagged [`hmm_flag::UNOBSERVED`] are skipped.
pub fn hmm_stats(p: &HmmParams, codes: &[u32], uv: &[[f64; 2]], stats: &mut [HmmStats]) {
    stats[..p.n_cells as usize]
        .par_iter_mut()
        .enumerate()
        .filter(|(_, s)| s.flags & hmm_flag::UNOBSERVED == 0)
        .for_each(|(i, s)| {
            let st = hmm_stats_main(p, codes, i as u32, uv[i], s.rho1 as f64);
            s.n_obs = st.n_obs;
            s.loglik = st.loglik as f32;
            if st.n_obs > 0 {
                s.n = [st.n[0][0], st.n[0][1], st.n[1][0], st.n[1][1]].map(|x| x as f32);
                s.rho1 = st.gamma0[1].clamp(0.0, 1.0) as f32;
            } else {
                s.n = [0.0; 4];
            }
        });
}
