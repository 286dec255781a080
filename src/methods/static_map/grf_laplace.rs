//! The calibrated `grf` (docs/methods.md B.3b with the GRF prior of §E): the latent beam field `x`
//! as a Gaussian random field `GP(μ₀, C)`, observed through the Bernoulli beam likelihood of every
//! cell's counts; MAP by Newton (iteratively reweighted GP regression), Laplace posterior.
//!
//! Each Newton step from `x` is one GP regression on the local maps (the same tiles, kernels and
//! solvers as the thesis's `grf`) through Fisher-information pseudo-observations — the
//! construction `hmm-grf` uses: observed cell `i` becomes `ỹ_i = x_i + (h_i − n_i σ(x_i)) / W_i`
//! with noise `1/W_i`, `W_i = n_i σ(x_i)(1 − σ(x_i))` (floored at [`W_MIN`]). The regression's
//! posterior mean is the full Newton point `x⁺` (R&W Alg. 3.1 in regression form), and
//! `a⁺ = W (ỹ − x⁺)` is its representer (`x⁺ − μ₀ = K a⁺` on the training cells), which gives the
//! prior energy `½ (x − μ₀)ᵀ K⁻¹ (x − μ₀) = ½ aᵀ (x − μ₀)` without inverting `K`. Both are linear
//! along the step, so the line search evaluates
//!
//! `F(α) = Σ_i [n_i softplus(x_α,i) − h_i x_α,i] + ½ a_αᵀ (x_α − μ₀)`, `x_α = x + α(x⁺ − x)`,
//!
//! and accepts the first of α = 1, ½, ¼, … that lowers `F` (so the log posterior never
//! decreases). The first regression, from the Jeffreys-smoothed frequencies, only starts the
//! iteration (its start has no representer). With local maps `F` is the sum of the tiles'
//! approximations; on one tile covering the grid it is exact (tested).
//!
//! At the mode the last regression's variance is the Laplace variance (its `W` is the mode's to
//! within the step tolerance), `beam_probability = E[σ(x)]` (probit) and `probability =
//! P(σ(x) > θ)` (θ the inverse model's break-even share). With `--query-resolution`
//! finer than the evidence, the iteration runs at the evidence resolution and one last regression
//! from the mode's pseudo-observations predicts the query grid.

use std::time::Instant;

use kernels_ref::ordered::{CHUNK, ordered_sum};
use kernels_ref::types::GrfParams;
use rayon::prelude::*;

#[cfg(test)]
use super::beam_model::neg_log_lik_derivs;
use super::beam_model::{BeamCounts, SensorRates, prior_moments};
use super::grf::{GrfConfig, GrfReport, TilePlan, default_tile, predict_tiles};
use crate::error::Result;
use crate::evidence::{Backend, Counts};
use crate::grid::GridGeometry;

/// Floor of the pseudo-observation weight `W` (noise `1/W` at most 10⁶): a cell crossed by many
/// beams and never hit has a vanishing `W` at the mode; the floor only keeps its noise finite.
pub const W_MIN: f64 = 1e-6;

/// Cells with fewer beams than this (after the registration spread) are no training points: they
/// carry no information but would cost the local maps their `M²`.
pub const N_MIN: f64 = 0.05;

/// Most Newton steps.
pub const MAX_STEPS: usize = 12;

/// Stop when no observed cell moves by more than this (log odds).
pub const STEP_TOL: f64 = 5e-3;

/// What the Newton iteration did (`report.json` → `grf.newton`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct GrfNewtonReport {
    /// Newton steps after the starting regression.
    pub steps: usize,
    /// Whether the step tolerance was reached.
    pub converged: bool,
    /// `F` after the starting regression and after each step.
    pub energy: Vec<f64>,
    /// Accepted step length per step.
    pub alpha: Vec<f64>,
    /// Largest |α Δx| over training cells per step.
    pub max_step: Vec<f64>,
    /// GP regressions (passes over all local maps).
    pub regressions: usize,
    /// Seconds.
    pub seconds: f64,
}

/// The kernel parameters and local-map plan of a calibrated `grf` run.
pub(crate) struct Setup {
    pub(crate) params: GrfParams,
    pub(crate) plan: TilePlan,
    /// μ₀ in force (log odds).
    pub(crate) mu0: f64,
    /// The sensor rates of the likelihood.
    pub(crate) rates: SensorRates,
}

pub(crate) fn setup(beams: &BeamCounts, cfg: &GrfConfig, backend: Backend) -> Setup {
    let g = beams.geometry;
    let ell = cfg.ell_cells(g.resolution);
    let (mean, var) = prior_moments(beams, N_MIN);
    let sf2 = cfg.sf2.unwrap_or(var);
    let mu0 = if cfg.fixed.mu0 { cfg.mu0 } else { mean };
    let margin = cfg.margin_cells(g.resolution);
    let observed = beams
        .hits
        .par_iter()
        .zip(&beams.misses)
        .filter(|(h, m)| **h + **m >= N_MIN)
        .count() as f64
        / g.len() as f64;
    let params = GrfParams {
        n_tiles: 0,
        kernel: cfg.kernel.code(),
        ell: ell as f32,
        sf2: sf2 as f32,
        mu0: mu0 as f32,
        ..GrfParams::default()
    };
    Setup {
        params,
        plan: TilePlan {
            tile: cfg.tile.unwrap_or_else(|| {
                default_tile(backend, cfg.solver, &params, observed, margin, cfg.refine)
            }),
            rho: 1,
            margin,
            backend,
            solver: cfg.solver,
        },
        mu0,
        rates: cfg.rates,
    }
}

/// Jeffreys-smoothed log-odds frequency per cell (clamped to ±8), μ₀ where unobserved.
pub(crate) fn start(beams: &BeamCounts, mu0: f64) -> Vec<f64> {
    beams
        .hits
        .par_iter()
        .zip(&beams.misses)
        .map(|(&h, &m)| {
            if h + m >= N_MIN {
                let p = (h + 0.5) / (h + m + 1.0);
                (p / (1.0 - p)).ln().clamp(-8.0, 8.0)
            } else {
                mu0
            }
        })
        .collect()
}

/// The pseudo-observations at `x`: `(ỹ, 1/W)` per training cell, `None` elsewhere; and `W` (the
/// Fisher information: the exact curvature without sensor rates).
pub(crate) fn pseudo(
    beams: &BeamCounts,
    rates: &SensorRates,
    x: &[f64],
) -> (Vec<Option<(f64, f64)>>, Vec<f64>) {
    beams
        .hits
        .par_iter()
        .zip(&beams.misses)
        .zip(x)
        .map(|((&h, &m), &x)| {
            if h + m < N_MIN {
                return (None, 0.0);
            }
            let (g, w) = rates.derivs(h, m, x);
            let w = w.max(W_MIN);
            (Some((x - g / w, 1.0 / w)), w)
        })
        .unzip()
}

/// `F(x, a)` of the module docs over the training cells among `cells`.
fn objective(
    beams: &BeamCounts,
    rates: &SensorRates,
    x: &[f64],
    a: &[f64],
    mu0: f64,
    cells: std::ops::Range<usize>,
) -> f64 {
    let r = cells;
    let terms = beams.hits[r.clone()]
        .par_iter()
        .zip(&beams.misses[r.clone()])
        .zip(x[r.clone()].par_iter().zip(&a[r]))
        .map(|((&h, &m), (&x, &a))| {
            // Cells outside the training set add an exact 0 (a filter would lose the indices
            // that fix the order of the sum).
            if h + m >= N_MIN {
                rates.neg_log_lik(h, m, x) + 0.5 * a * (x - mu0)
            } else {
                0.0
            }
        });
    ordered_sum(terms, CHUNK)
}

/// How far Newton goes, and which cells it moves.
#[derive(Debug, Clone)]
pub(crate) struct NewtonScope {
    /// Most steps.
    pub(crate) max_steps: usize,
    /// Stop when no training cell moves by more (log odds).
    pub(crate) step_tol: f64,
    /// The cells Newton moves (a row window of a tile job); the others keep `x0`'s values, and
    /// their pseudo-observations stay those of `x0`. `None`: every cell.
    pub(crate) free: Option<std::ops::Range<usize>>,
}

impl Default for NewtonScope {
    fn default() -> Self {
        NewtonScope {
            max_steps: MAX_STEPS,
            step_tol: STEP_TOL,
            free: None,
        }
    }
}

/// The result of [`newton_grf`]: the mode and its Laplace variance on the evidence grid.
pub(crate) struct GrfMode {
    pub(crate) mean: Vec<f64>,
    pub(crate) var: Vec<f64>,
    pub(crate) report: GrfNewtonReport,
}

/// Damped Newton to the mode (module docs) on the evidence grid of `beams`.
/// `what` names the run on the progress bar (`crate::progress`), e.g. "grf fit, candidate 3".
pub(crate) fn newton_grf(
    beams: &BeamCounts,
    setup: &Setup,
    x0: Option<&[f64]>,
    rep: &mut GrfReport,
    what: &str,
) -> Result<GrfMode> {
    newton_grf_scoped(beams, setup, x0, rep, what, &NewtonScope::default())
}

/// [`newton_grf`] within `scope`.
pub(crate) fn newton_grf_scoped(
    beams: &BeamCounts,
    setup: &Setup,
    x0: Option<&[f64]>,
    rep: &mut GrfReport,
    what: &str,
    scope: &NewtonScope,
) -> Result<GrfMode> {
    let t = Instant::now();
    let free = scope.free.clone().unwrap_or(0..beams.geometry.len());
    let mu0 = setup.mu0;
    let g = beams.geometry;
    let tile_rows = g.height.div_ceil(setup.plan.tile) as u64;
    let mut passes = 0;
    // `variance`: only the last regression's variances are used (the Laplace variance at the mode);
    // the others need the mean alone, which the CPU solvers get at a fraction of the flops.
    let mut regress = |x: &[f64],
                       variance: bool,
                       rep: &mut GrfReport|
     -> Result<(Vec<f64>, Vec<f64>, Vec<f64>)> {
        passes += 1;
        let bar = crate::progress::pass(
            format!(
                "{what}: Newton regression {passes} (at most {})",
                MAX_STEPS + 1
            ),
            tile_rows,
            "local-map rows",
        );
        let (data, w) = pseudo(beams, &setup.rates, x);
        let (m, v) = predict_tiles(&g, &data, setup.params, &setup.plan, rep, &bar, variance)?;
        // Cells outside the scope keep their values.
        let m: Vec<f64> = m
            .into_iter()
            .enumerate()
            .map(|(i, v)| {
                if free.contains(&i) {
                    f64::from(v)
                } else {
                    x[i]
                }
            })
            .collect();
        // Representer a = W (ỹ − x⁺) on training cells.
        let a = data
            .par_iter()
            .zip(&w)
            .zip(&m)
            .map(|((d, &w), &mx)| d.map_or(0.0, |(y, _)| w * (y - mx)))
            .collect();
        Ok((m, v.into_iter().map(f64::from).collect(), a))
    };
    let mut report = GrfNewtonReport::default();
    // The starting regression linearises at `x0` (a warm start) or at the smoothed frequencies.
    let (mut x, _, mut a) = match x0 {
        Some(x0) => regress(x0, false, rep)?,
        None => regress(&start(beams, mu0), false, rep)?,
    };
    report.regressions = 1;
    let mut f = objective(beams, &setup.rates, &x, &a, mu0, free.clone());
    report.energy.push(f);
    for _ in 0..scope.max_steps {
        let (xn, _, an) = regress(&x, false, rep)?;
        report.regressions += 1;
        let mut alpha = 1.0;
        let mut accepted = None;
        for _ in 0..30 {
            let xa: Vec<f64> = x
                .par_iter()
                .zip(&xn)
                .map(|(o, n)| o + alpha * (n - o))
                .collect();
            let aa: Vec<f64> = a
                .par_iter()
                .zip(&an)
                .map(|(o, n)| o + alpha * (n - o))
                .collect();
            let fa = objective(beams, &setup.rates, &xa, &aa, mu0, free.clone());
            if fa <= f && fa.is_finite() {
                accepted = Some((xa, aa, fa));
                break;
            }
            alpha *= 0.5;
        }
        let Some((xa, aa, fa)) = accepted else {
            report.converged = true;
            break;
        };
        let moved = beams.hits[free.clone()]
            .par_iter()
            .zip(&beams.misses[free.clone()])
            .zip(x[free.clone()].par_iter().zip(&xa[free.clone()]))
            .filter(|((h, m), _)| **h + **m >= N_MIN)
            .map(|(_, (o, n))| (n - o).abs())
            .reduce(|| 0.0, f64::max);
        x = xa;
        a = aa;
        f = fa;
        report.steps += 1;
        report.energy.push(f);
        report.alpha.push(alpha);
        report.max_step.push(moved);
        if moved < scope.step_tol {
            report.converged = true;
            break;
        }
    }
    // The Laplace variance: one more regression, linearised at the mode itself (its mean, one more
    // Newton point, is not taken: the mode is what the step test accepted).
    let (_, var, _) = regress(&x, true, rep)?;
    report.regressions += 1;
    report.seconds = t.elapsed().as_secs_f64();
    Ok(GrfMode {
        mean: x,
        var,
        report,
    })
}

/// The calibrated `grf` on `counts` (module docs): mean and Laplace variance on the query grid
/// (the evidence grid refined `cfg.refine` times) and the run's report.
pub(crate) fn grf_calibrated_field(
    counts: &Counts,
    cfg: &GrfConfig,
    backend: Backend,
) -> Result<(GridGeometry, Vec<f32>, Vec<f32>, GrfReport)> {
    let beams =
        BeamCounts::from_counts(counts).registered(cfg.reg_sigma / counts.geometry.resolution);
    let s = setup(&beams, cfg, backend);
    let mut rep = GrfReport {
        margin_cells: s.plan.margin,
        ell_cells: s.params.ell as f64,
        sf2: s.params.sf2 as f64,
        refine: cfg.refine,
        tile: s.plan.tile,
        ..GrfReport::default()
    };
    let mode = newton_grf(&beams, &s, None, &mut rep, "grf")?;
    rep.mu0 = s.mu0;
    let g = counts.geometry;
    let (q, mean, var) = if cfg.refine == 1 {
        (
            g,
            mode.mean.iter().map(|&v| v as f32).collect(),
            mode.var.iter().map(|&v| v as f32).collect(),
        )
    } else {
        let rho = cfg.refine;
        let q = GridGeometry::new(
            g.origin_x,
            g.origin_y,
            g.resolution / rho as f64,
            g.width.checked_mul(rho).ok_or_else(super::grf::too_big)?,
            g.height.checked_mul(rho).ok_or_else(super::grf::too_big)?,
        )?;
        let (data, _) = pseudo(&beams, &s.rates, &mode.mean);
        let plan = TilePlan { rho, ..s.plan };
        let bar = crate::progress::pass(
            format!("grf: the query grid at {rho}× the evidence resolution"),
            g.height.div_ceil(plan.tile) as u64,
            "local-map rows",
        );
        let (m, v) = predict_tiles(&g, &data, s.params, &plan, &mut rep, &bar, true)?;
        (q, m, v)
    };
    rep.newton = Some(mode.report);
    Ok((q, mean, var, rep))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::methods::static_map::grf::{GrfKernel, batch_posterior};
    use crate::methods::static_map::grf_solve::GrfSolver;
    use kernels_ref::grf_update::grf_covariance;

    #[test]
    fn newton_on_one_tile_raises_the_exact_log_posterior_to_its_mode() {
        // One local map covering the grid: the regression is the exact GP, F the exact energy.
        let beams = crate::methods::static_map::laplace::tests::random_counts(9, 8, 5);
        let cfg = GrfConfig {
            kernel: GrfKernel::Wendland,
            ell: Some(0.05 * 3.0),
            sf2: Some(6.0),
            mu0: -1.0,
            fixed: crate::methods::static_map::grf::GrfFixed {
                mu0: true,
                ..Default::default()
            },
            tile: Some(16),
            solver: GrfSolver::Cholesky,
            ..GrfConfig::default()
        };
        let s = setup(&beams, &cfg, Backend::Cpu);
        assert!(s.plan.tile >= 9, "one tile");
        let mut rep = GrfReport::default();
        let mode = newton_grf(&beams, &s, None, &mut rep, "test").unwrap();
        let r = &mode.report;
        assert!(r.converged, "{r:?}");
        assert!(
            r.energy.windows(2).all(|e| e[1] <= e[0]),
            "energy rose: {:?}",
            r.energy
        );
        // Exact energy ½(x−μ)ᵀK⁻¹(x−μ) + nll through a dense solve, and its gradient at the mode.
        let g = beams.geometry;
        let train: Vec<usize> = (0..g.len()).filter(|&i| beams.n(i) >= N_MIN).collect();
        let pts: Vec<[f32; 2]> = train
            .iter()
            .map(|&i| [(i % 9) as f32 + 0.5, (i / 9) as f32 + 0.5])
            .collect();
        // K⁻¹(x − μ) by a GP solve with a tiny noise (K is SPD): the posterior-mean weights.
        let obs: Vec<[f32; 2]> = train.iter().map(|&i| [mode.mean[i] as f32, 1e-6]).collect();
        let (back, _) = batch_posterior(&s.params, &pts, &obs, &pts).unwrap();
        for (k, &i) in train.iter().enumerate() {
            assert!(
                (back[k] - mode.mean[i]).abs() < 1e-3,
                "the mode is reproduced by the GP through itself"
            );
        }
        // Stationarity: ∇ nll + K⁻¹(x − μ) = 0  ⇔  x − μ = K (h − nσ(x)).
        for (k, &i) in train.iter().enumerate() {
            let kx: f64 = train
                .iter()
                .zip(&pts)
                .map(|(&j, &pj)| {
                    let (gj, _) = neg_log_lik_derivs(beams.hits[j], beams.misses[j], mode.mean[j]);
                    -gj * grf_covariance(&s.params, pts[k], pj)
                })
                .sum();
            assert!(
                (mode.mean[i] - cfg.mu0 - kx).abs() < 2e-2 * (1.0 + kx.abs()),
                "cell {i}: x − μ₀ = {} but K(h − nσ) = {kx}",
                mode.mean[i] - cfg.mu0
            );
        }
    }
}
