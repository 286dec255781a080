//! `hmm-mrf` (ALGORITHMS.md §G, the thesis's Algorithm 5), CPU: the per-cell HMMs of `hmm` with a
//! Gaussian MRF prior coupling neighbouring cells' transition parameters in log odds
//! (`u = logit(p01)`, `v = logit(p10)`), all estimated jointly by MAP-EM. The E-step is `hmm`'s
//! (per cell, gaps in closed form, `kernels_ref::hmm_em::stats_gaps`); the M-step maximises
//! `Q_MAP` over all `2N` parameters by diagonally preconditioned ascent with Algorithm 7's line
//! search (`kernels_ref::hmm_mrf_grad`). Cells never observed enter only through the prior: their
//! parameters are predicted from their neighbours.
//!
//! Choices where the spec is open: β = 1, λ = 1e-4 towards logit(0.05), second order with diagonal
//! weight 1 (as the static MRF methods), at most 20 inner ascent steps per M-step and 100 EM
//! iterations, stopping when the log posterior changes by less than 1e-8 relative. The GPU kernels
//! of the gradient and line search are not written yet (issue 6 is in progress).

use kernels_ref::hmm_em::{EPS_P, code_at, stats_gaps};
use kernels_ref::hmm_mrf_grad::{MrfPrior, hmm_mrf_grad, hmm_mrf_objective, line_search};
use kernels_ref::types::{HmmCell, hmm_flag};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::methods::dynamic::hmm::HmmConfig;
use crate::methods::dynamic::sequence::Sequences;

/// Parameters of the MRF prior over the transition maps.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct HmmMrfConfig {
    /// Coupling β.
    pub beta: f64,
    /// Weak prior precision λ.
    pub lambda: f64,
    /// Prior mean of both maps, as a probability.
    pub mu: f64,
    /// Diagonal pair weight (0: first order).
    pub w_diag: f64,
    /// Most EM iterations.
    pub max_iter: u32,
    /// Most ascent steps per M-step.
    pub inner: u32,
}

impl Default for HmmMrfConfig {
    fn default() -> Self {
        HmmMrfConfig {
            beta: 1.0,
            lambda: 1e-4,
            mu: 0.05,
            w_diag: 1.0,
            max_iter: 100,
            inner: 20,
        }
    }
}

/// What MAP-EM did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct HmmMrfReport {
    /// Log posterior `Σ logL_i + ln p(u, v)` after each E-step (non-decreasing: generalised EM).
    pub log_posterior: Vec<f64>,
    /// EM iterations.
    pub iterations: u32,
    /// Line-search evaluations in all M-steps.
    pub evaluations: u64,
    /// Seconds.
    pub seconds: f64,
}

fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Run MAP-EM on `seqs`; cells come back with every parameter set (unobserved ones predicted,
/// still flagged [`hmm_flag::UNOBSERVED`]).
pub fn run_hmm_mrf(
    seqs: &Sequences,
    hmm: &HmmConfig,
    cfg: &HmmMrfConfig,
) -> Result<(Vec<HmmCell>, HmmMrfReport)> {
    hmm.validate()?;
    if !(cfg.beta >= 0.0 && cfg.lambda > 0.0 && cfg.mu > 0.0 && cfg.mu < 1.0 && cfg.w_diag >= 0.0) {
        return Err(Error::Param(format!(
            "hmm-mrf needs β ≥ 0, λ > 0, 0 < μ < 1 and w_diag ≥ 0, got {cfg:?}"
        )));
    }
    let clock = std::time::Instant::now();
    let g = seqs.geometry;
    let n_cells = g.len();
    let prior = MrfPrior {
        width: g.width as usize,
        height: g.height as usize,
        beta: cfg.beta,
        lambda: cfg.lambda,
        mu_u: logit(cfg.mu),
        mu_v: logit(cfg.mu),
        w_diag: cfg.w_diag,
    };
    let observed: Vec<bool> = seqs.observed.iter().map(|&n| n > 0).collect();
    let mut u = vec![logit(hmm.a0); n_cells];
    let mut v = vec![logit(hmm.b0); n_cells];
    let mut rho1 = vec![0.5f64; n_cells];
    let zeros = vec![[0.0f64; 4]; n_cells];
    let mut rep = HmmMrfReport::default();
    let (pf, po) = (hmm.p_free, hmm.p_occ);
    let mut logliks = vec![0.0f64; n_cells];
    for k in 0..cfg.max_iter {
        // E-step at the current parameters.
        let stats: Vec<([f64; 4], f64, f64)> = (0..n_cells)
            .into_par_iter()
            .map(|i| {
                if !observed[i] {
                    return ([0.0; 4], 0.0, 0.0);
                }
                let clamp = |x: f64| sigmoid(x).clamp(EPS_P, 1.0 - EPS_P);
                let st = stats_gaps(
                    clamp(u[i]),
                    clamp(v[i]),
                    rho1[i],
                    seqs.n_steps,
                    |t| code_at(&seqs.codes, seqs.words_per_step, i as u32, t),
                    pf,
                    po,
                );
                (
                    [st.n[0][0], st.n[0][1], st.n[1][0], st.n[1][1]],
                    st.loglik,
                    st.gamma0[1],
                )
            })
            .collect();
        let n: Vec<[f64; 4]> = stats.iter().map(|s| s.0).collect();
        logliks = stats.iter().map(|s| s.1).collect();
        let f = logliks.iter().sum::<f64>() + hmm_mrf_objective(&prior, &zeros, &u, &v);
        rep.iterations = k + 1;
        let done = rep
            .log_posterior
            .last()
            .is_some_and(|&last| (f - last).abs() <= 1e-8 * f.abs());
        rep.log_posterior.push(f);
        if done {
            break;
        }
        for (i, s) in stats.iter().enumerate() {
            if observed[i] {
                rho1[i] = s.2.clamp(0.0, 1.0);
            }
        }
        // M-step: increase Q_MAP (a generalised EM step; it need not reach the maximum).
        let mut q = hmm_mrf_objective(&prior, &n, &u, &v);
        for _ in 0..cfg.inner {
            let grad = hmm_mrf_grad(&prior, &n, &u, &v);
            let gmax = grad
                .iter()
                .map(|g| g[0].abs().max(g[1].abs()))
                .fold(0.0, f64::max);
            if gmax <= 1e-9 {
                break;
            }
            let du: Vec<f64> = grad.iter().map(|g| g[0] / g[2].abs()).collect();
            let dv: Vec<f64> = grad.iter().map(|g| g[1] / g[3].abs()).collect();
            let (a, fa, evals) = line_search(
                |a| {
                    let uu: Vec<f64> = u.iter().zip(&du).map(|(x, d)| x + a * d).collect();
                    let vv: Vec<f64> = v.iter().zip(&dv).map(|(x, d)| x + a * d).collect();
                    -hmm_mrf_objective(&prior, &n, &uu, &vv)
                },
                0.0,
                1.0,
                100,
            );
            rep.evaluations += evals as u64;
            u.iter_mut().zip(&du).for_each(|(x, d)| *x += a * d);
            v.iter_mut().zip(&dv).for_each(|(x, d)| *x += a * d);
            let gain = -fa - q;
            q = -fa;
            if gain <= 1e-10 * q.abs() {
                break;
            }
        }
    }
    // Unobserved cells start at their stationary occupancy.
    let cells = (0..n_cells)
        .map(|i| {
            let (a, b) = (
                sigmoid(u[i]).clamp(EPS_P, 1.0 - EPS_P),
                sigmoid(v[i]).clamp(EPS_P, 1.0 - EPS_P),
            );
            HmmCell {
                a: a as f32,
                b: b as f32,
                rho1: if observed[i] { rho1[i] } else { a / (a + b) } as f32,
                loglik: logliks[i] as f32,
                iters: rep.iterations,
                flags: hmm_flag::CONVERGED | if observed[i] { 0 } else { hmm_flag::UNOBSERVED },
                n_obs: seqs.observed[i],
                pad: 0,
            }
        })
        .collect();
    rep.seconds = clock.elapsed().as_secs_f64();
    Ok((cells, rep))
}
