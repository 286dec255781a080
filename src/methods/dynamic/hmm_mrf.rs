//! `hmm-mrf` (docs/methods.md §G, the thesis's Algorithm 5), CPU: the per-cell HMMs of `hmm` with a
//! Gaussian MRF prior coupling neighbouring cells' transition parameters (on the probabilities or
//! on their log odds; the iterate is always the log odds `u = logit(p01)`, `v = logit(p10)`), all
//! estimated jointly by MAP-EM. The E-step is `hmm`'s
//! (per cell, gaps in closed form, `kernels_ref::hmm_em::stats_gaps`); the M-step maximises
//! `Q_MAP` over all `2N` parameters by diagonally preconditioned ascent with Algorithm 7's line
//! search (`kernels_ref::hmm_mrf_grad`). Cells never observed enter only through the prior: their
//! parameters are predicted from their neighbours.
//!
//! The four operations of an iteration — E-step (`hmm_stats`), gradient (`hmm_mrf_grad`), one
//! line-search evaluation (`hmm_mrf_objective`) and the accepted step (`hmm_mrf_step`) — are kernels
//! with CPU references of the same names; [`MapEmOps`] is what a backend provides, and one driver
//! ([`map_em`]) runs both: on the CPU the references (f64 throughout), on the GPU the WGSL kernels
//! (`crate::gpu::hmm_mrf`: f32 E-step as `hmm_em`, f64 M-step).
//!
//! Choices where the spec is open: the prior's energy on the probabilities (G.1's `prob-space`
//! variant, `--prior-space prob`, the default) rather than on the log odds — measured on the
//! dynamic scene's Table 5.5 (`fieldmap demo`): in log odds a well-observed static cell (≈ −14)
//! outweighs a dynamic neighbour (≈ −2), so small dynamic objects were smoothed into their static
//! surroundings and not one hidden dynamic cell was predicted dynamic; on probabilities they keep
//! their dynamics and hidden cells are predicted from them, at some cost on sparsely observed static
//! cells (README, "Dynamic maps"). β = 1, λ = 1e-4 towards 0.05 (logit(0.05) in log odds), second
//! order with diagonal weight 1 (as the static MRF methods), a per-cell trust region of 4 in log
//! odds on the ascent direction, at most 20 inner ascent steps per M-step (G.5's m_max),
//! stopping the inner loop when ‖g‖∞ ≤ 1e-6·(1 + max_i n_i) (G.5's tol_g) or Q_MAP rises by less
//! than 1e-10 relative, and at most 100 EM iterations, stopping when the log posterior changes by
//! less than 1e-8 relative. ρ₁ of an observed cell is replaced by its γ₀(1) at every E-step.

use kernels_ref::hmm_em::Stats;
use kernels_ref::hmm_mrf_objective::{hmm_mrf_objective, line_search};
use kernels_ref::hmm_stats::{hmm_stats_main, prob};
use kernels_ref::types::{HmmCell, HmmMrfParams, HmmParams, HmmStats, hmm_flag, hmm_mrf_space};
use kernels_ref::{hmm_mrf_grad, hmm_mrf_step};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::evidence::Backend;
use crate::methods::dynamic::hmm::HmmConfig;
pub use crate::methods::dynamic::map_em::{MapEmOps, MapEmState};
use crate::methods::dynamic::sequence::Sequences;

/// Where the MRF prior's energy lives (G.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PriorSpace {
    /// On the log odds `logit(p01)`, `logit(p10)` (G.1's model).
    Logit,
    /// On the probabilities `p01`, `p10` themselves (G.1's `prob-space` variant).
    Prob,
}

/// Parameters of the MRF prior over the transition maps.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct HmmMrfConfig {
    /// Where the energy lives.
    pub space: PriorSpace,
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

impl HmmMrfConfig {
    /// The M-step kernels' parameters for a `width × height` grid (`alpha` 0).
    pub fn params(&self, width: u32, height: u32) -> HmmMrfParams {
        let (space, mu) = match self.space {
            PriorSpace::Logit => (hmm_mrf_space::LOGIT, logit(self.mu)),
            PriorSpace::Prob => (hmm_mrf_space::PROB, self.mu),
        };
        HmmMrfParams {
            width,
            height,
            n_cells: width * height,
            space,
            beta: self.beta,
            lambda: self.lambda,
            mu_u: mu,
            mu_v: mu,
            w_diag: self.w_diag,
            alpha: 0.0,
        }
    }
}

impl Default for HmmMrfConfig {
    fn default() -> Self {
        HmmMrfConfig {
            space: PriorSpace::Prob,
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
    /// Gradients (inner ascent steps) in all M-steps.
    pub gradients: u64,
    /// Line-search evaluations in all M-steps.
    pub evaluations: u64,
    /// Seconds in all.
    pub seconds: f64,
    /// Seconds in the E-steps.
    pub e_step_s: f64,
    /// Seconds computing gradients.
    pub gradient_s: f64,
    /// Seconds in line-search evaluations (and steps).
    pub line_search_s: f64,
    /// The watched cells' optimisation traces: per EM iteration, per cell `[p01, p10, ∂F/∂p01,
    /// ∂F/∂p10]` at the start of the M-step (the gradient of `Q_MAP` there is the log posterior's:
    /// Fisher's identity), the derivatives taken in probability as in the thesis's figures.
    pub trace: Vec<Vec<[f64; 4]>>,
}

fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

/// The CPU backend: the references, with the E-step's statistics kept in f64.
pub struct CpuMapEm<'a> {
    p: HmmParams,
    codes: &'a [u32],
    prior: HmmMrfParams,
    observed: Vec<bool>,
    uv: Vec<[f64; 2]>,
    rho1: Vec<f64>,
    n: Vec<[f64; 4]>,
    loglik: Vec<f64>,
    n_obs: Vec<u32>,
    grad: Vec<[f64; 4]>,
}

impl<'a> CpuMapEm<'a> {
    /// A run over `codes` (time-major, `p.words_per_step` words per step) from parameters `uv` and
    /// state `stats` (ρ₁ and the UNOBSERVED flag are read).
    pub fn new(
        p: &HmmParams,
        codes: &'a [u32],
        prior: HmmMrfParams,
        uv: Vec<[f64; 2]>,
        stats: &[HmmStats],
    ) -> Self {
        let n = uv.len();
        CpuMapEm {
            p: *p,
            codes,
            prior,
            observed: stats
                .iter()
                .map(|s| s.flags & hmm_flag::UNOBSERVED == 0)
                .collect(),
            uv,
            rho1: stats.iter().map(|s| s.rho1 as f64).collect(),
            n: vec![[0.0; 4]; n],
            loglik: vec![0.0; n],
            n_obs: vec![0; n],
            grad: vec![[0.0; 4]; n],
        }
    }
}

impl MapEmOps for CpuMapEm<'_> {
    fn e_step(&mut self) -> Result<()> {
        let (p, codes, uv) = (&self.p, self.codes, &self.uv);
        let stats: Vec<Option<Stats>> = (0..uv.len())
            .into_par_iter()
            .map(|i| {
                self.observed[i].then(|| hmm_stats_main(p, codes, i as u32, uv[i], self.rho1[i]))
            })
            .collect();
        for (i, st) in stats.into_iter().enumerate() {
            let Some(st) = st else { continue };
            self.n_obs[i] = st.n_obs;
            self.loglik[i] = st.loglik;
            if st.n_obs > 0 {
                self.n[i] = [st.n[0][0], st.n[0][1], st.n[1][0], st.n[1][1]];
                self.rho1[i] = st.gamma0[1].clamp(0.0, 1.0);
            }
        }
        Ok(())
    }

    fn gradient(&mut self) -> Result<()> {
        hmm_mrf_grad(&self.prior, &self.n, &self.uv, &mut self.grad);
        Ok(())
    }

    fn objective(&mut self, alpha: f64) -> Result<[f64; 4]> {
        let p = HmmMrfParams {
            alpha,
            ..self.prior
        };
        Ok(hmm_mrf_objective(
            &p,
            &self.n,
            &self.loglik,
            &self.uv,
            &self.grad,
        ))
    }

    fn step(&mut self, alpha: f64) -> Result<()> {
        let p = HmmMrfParams {
            alpha,
            ..self.prior
        };
        hmm_mrf_step(&p, &self.grad, &mut self.uv);
        Ok(())
    }

    fn watch(&mut self, cells: &[usize]) -> Result<Vec<[f64; 4]>> {
        Ok(cells
            .iter()
            .map(|&i| {
                let ([u, v], g) = (self.uv[i], self.grad[i]);
                [u, v, g[0], g[1]]
            })
            .collect())
    }

    fn state(&mut self) -> Result<MapEmState> {
        Ok(MapEmState {
            uv: self.uv.clone(),
            stats: (0..self.uv.len())
                .map(|i| HmmStats {
                    n: self.n[i].map(|x| x as f32),
                    loglik: self.loglik[i] as f32,
                    rho1: self.rho1[i] as f32,
                    n_obs: self.n_obs[i],
                    flags: if self.observed[i] {
                        0
                    } else {
                        hmm_flag::UNOBSERVED
                    },
                })
                .collect(),
        })
    }
}

/// Run MAP-EM with `ops` (G.3): at most `cfg.max_iter` EM iterations of E-step, log posterior, and
/// an M-step of at most `cfg.inner` preconditioned ascent steps with Algorithm 7's line search.
/// `tol_g` stops the inner loop on a small gradient.
pub fn map_em(
    ops: &mut dyn MapEmOps,
    cfg: &HmmMrfConfig,
    tol_g: f64,
    watch: &[usize],
    progress: &indicatif::ProgressBar,
) -> Result<HmmMrfReport> {
    let clock = std::time::Instant::now();
    let mut rep = HmmMrfReport::default();
    progress.set_length(cfg.max_iter as u64);
    for k in 0..cfg.max_iter {
        let t = std::time::Instant::now();
        ops.e_step()?;
        // α = 0: the prior at the current parameters and the E-step's log-likelihoods.
        let [_, prior, loglik, _] = ops.objective(0.0)?;
        rep.e_step_s += t.elapsed().as_secs_f64();
        let f = loglik + prior;
        rep.iterations = k + 1;
        progress.inc(1);
        let done = rep
            .log_posterior
            .last()
            .is_some_and(|&last| (f - last).abs() <= 1e-8 * f.abs());
        rep.log_posterior.push(f);
        if done {
            break;
        }
        // M-step: increase Q_MAP (a generalised EM step; it need not reach the maximum).
        for inner in 0..cfg.inner {
            let t = std::time::Instant::now();
            ops.gradient()?;
            let [data, prior, _, gmax] = ops.objective(0.0)?;
            rep.gradients += 1;
            rep.gradient_s += t.elapsed().as_secs_f64();
            if inner == 0 && !watch.is_empty() {
                rep.trace
                    .push(ops.watch(watch)?.iter().map(in_probability).collect());
            }
            if gmax <= tol_g {
                break;
            }
            let t = std::time::Instant::now();
            let q = data + prior;
            let mut failed = None;
            let (a, fa, evals) = line_search(
                |a| {
                    if a == 0.0 {
                        return -q;
                    }
                    match ops.objective(a) {
                        Ok(o) => -(o[0] + o[1]),
                        Err(e) => {
                            failed.get_or_insert(e);
                            f64::INFINITY
                        }
                    }
                },
                0.0,
                1.0,
                100,
            );
            if let Some(e) = failed {
                return Err(e);
            }
            rep.evaluations += evals as u64 - 1;
            if a != 0.0 {
                ops.step(a)?;
            }
            rep.line_search_s += t.elapsed().as_secs_f64();
            if -fa - q <= 1e-10 * q.abs() {
                break;
            }
        }
    }
    rep.seconds = clock.elapsed().as_secs_f64();
    Ok(rep)
}

/// `[u, v, ∂F/∂u, ∂F/∂v]` → `[a, b, ∂F/∂a, ∂F/∂b]` (`da/du = a(1 − a)`).
fn in_probability(x: &[f64; 4]) -> [f64; 4] {
    let (a, b) = (prob(x[0]), prob(x[1]));
    [a, b, x[2] / (a * (1.0 - a)), x[3] / (b * (1.0 - b))]
}

/// Run MAP-EM on `seqs` with `backend` (tracing the cells of `watch`); cells come back with every parameter set (unobserved ones
/// predicted, still flagged [`hmm_flag::UNOBSERVED`]).
pub fn run_hmm_mrf(
    seqs: &Sequences,
    hmm: &HmmConfig,
    cfg: &HmmMrfConfig,
    backend: Backend,
    watch: &[usize],
    progress: &indicatif::ProgressBar,
) -> Result<(Vec<HmmCell>, HmmMrfReport)> {
    hmm.validate()?;
    if !(cfg.beta >= 0.0 && cfg.lambda > 0.0 && cfg.mu > 0.0 && cfg.mu < 1.0 && cfg.w_diag >= 0.0) {
        return Err(Error::Param(format!(
            "hmm-mrf needs β ≥ 0, λ > 0, 0 < μ < 1 and w_diag ≥ 0, got {cfg:?}"
        )));
    }
    let g = seqs.geometry;
    let n_cells = g.len();
    let prior = cfg.params(g.width, g.height);
    // E-step only: EM's own convergence tolerances do not apply.
    let p = HmmParams {
        tol_ll: 0.0,
        tol_param: 0.0,
        ..hmm.params(seqs)
    };
    let uv = vec![[logit(hmm.a0), logit(hmm.b0)]; n_cells];
    let stats: Vec<HmmStats> = seqs
        .observed
        .iter()
        .map(|&n| HmmStats {
            rho1: 0.5,
            flags: if n > 0 { 0 } else { hmm_flag::UNOBSERVED },
            ..HmmStats::default()
        })
        .collect();
    let max_obs = seqs.observed.iter().copied().max().unwrap_or(0) as f64;
    let tol_g = 1e-6 * (1.0 + max_obs);
    let (rep, state) = match backend {
        Backend::Cpu => {
            let mut ops = CpuMapEm::new(&p, &seqs.codes, prior, uv, &stats);
            (map_em(&mut ops, cfg, tol_g, watch, progress)?, ops.state()?)
        }
        Backend::Gpu(gpu) => {
            let mut ops =
                crate::gpu::hmm_mrf::GpuMapEm::new(gpu, &p, &seqs.codes, prior, &uv, &stats)?;
            (map_em(&mut ops, cfg, tol_g, watch, progress)?, ops.state()?)
        }
    };
    // Unobserved cells start at their stationary occupancy.
    let cells = (0..n_cells)
        .map(|i| {
            let [u, v] = state.uv[i];
            let (a, b) = (prob(u), prob(v));
            let observed = seqs.observed[i] > 0;
            let st = &state.stats[i];
            HmmCell {
                a: a as f32,
                b: b as f32,
                rho1: if observed {
                    st.rho1 as f64
                } else {
                    a / (a + b)
                } as f32,
                loglik: st.loglik,
                iters: rep.iterations,
                flags: hmm_flag::CONVERGED | if observed { 0 } else { hmm_flag::UNOBSERVED },
                n_obs: seqs.observed[i],
                pad: 0,
            }
        })
        .collect();
    Ok((cells, rep))
}
