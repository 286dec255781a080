//! `mrf-filter` and `mrf-predict` (docs/methods.md §B–§D, the thesis's Algorithms 1 and 2): the log-odds
//! occupancy field as a Gaussian MRF, observed through the log-odds evidence of each cell; the MAP is
//! the solution of one sparse SPD system `H x = b`, solved by [`crate::solver`].
//!
//! - Observation (B.2): `y_i = hits_i·(l_occ − l₀) + misses_i·(l_free − l₀)` (the unclamped OGM sum),
//!   `n_i = hits_i + misses_i`. Noise (B.3): `summed` uses `y_i` with variance σ²; `averaged` uses
//!   `y_i / n_i` with variance σ²/n_i (a switch, `--noise`).
//! - Prior (C.1): `U(x) = β Σ_pairs w_ij (x_i − x_j)²` over first- (4) or second-order (8)
//!   neighbourhoods; axial pairs weigh 1, diagonal pairs `w_d` (default 1). `--j` is β: of the two
//!   readings of the thesis's J in C.3 we implement the coupling one, because the MAP is then exactly
//!   the linear system the issue asks for; the window reading is the same filter truncated.
//! - Filter (C.1–C.2): the likelihood covers *every* cell, with `y = 0` where unobserved, so
//!   `H = I/σ² + 2β L_w` (shift-invariant: a linear filter) and `b = y/σ²`.
//! - Prediction (D.1): the likelihood covers observed cells only, plus a weak prior `λ (x − μ₀)²/2`
//!   that keeps regions without data well posed: `H = D_O Σ⁻¹ + 2β L_w + λ I`,
//!   `b = D_O Σ⁻¹ y + λ μ₀`. Unobserved cells become discrete-harmonic interpolations of their
//!   neighbours; far from any data `x → μ₀` (p = 0.5).

use crate::evidence::Backend;
use crate::evidence::Counts;
use crate::methods::static_map::beam_model::{BeamCounts, EvidenceModel, SensorRates};
use crate::methods::static_map::beam_model::{occupancy, predictive};
use crate::methods::static_map::laplace::{
    MrfModel, MrfPrior, NewtonOptions, NewtonReport, newton_mrf, precision_at,
};
use rayon::prelude::*;

/// β of the calibrated model when nothing is fitted (`--fit off`): the prototype's value of the
/// issue that introduced the model; `--fit auto` replaces it by the log's own.
pub const BERNOULLI_BETA: f64 = 0.3;

/// λ of the calibrated `mrf-predict`: weak enough that the coupling, not the prior, fills holes a
/// few tens of cells wide (the correlation length `sqrt(6β/λ)` ≈ 40 cells at β = 0.3).
pub const BERNOULLI_LAMBDA: f64 = 1e-3;
use crate::grid::LayerSet;
use crate::methods::static_map::ogm::{OgmParams, logit, sigmoid};
use crate::solver::{GridSystem, SolveOptions};

/// Noise model of the log-odds observation (docs/methods.md B.3).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum NoiseModel {
    /// `y_i` (the sum over beams) with variance σ².
    Summed,
    /// `y_i / n_i` (the per-beam mean) with variance σ²/n_i.
    Averaged,
}

/// Whether the static methods fit their hyperparameters to the log (`--fit`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum FitMode {
    /// Fit by held-out likelihood on the log's own scans ([`crate::methods::static_map::fit`]);
    /// values given on the command line are kept fixed.
    Auto,
    /// Use the given (or default) values as they are: a reproducible fixed run.
    Off,
}

/// Parameters of both MRF methods.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MrfConfig {
    /// Observation model: the calibrated beam likelihood (default) or the thesis's summed log odds.
    pub evidence: EvidenceModel,
    /// Fit β and the registration spread from the log (bernoulli evidence only).
    pub fit: FitMode,
    /// Coupling β of the pair potentials (`--j`).
    pub j: f64,
    /// Registration-error spread σ in metres (bernoulli evidence; [`BeamCounts::registered`]).
    pub reg_sigma: f64,
    /// The sensor's false-hit and missed-hit rates in the beam likelihood (bernoulli evidence).
    pub rates: SensorRates,
    /// Which of β, σ_reg, λ, μ₀ the user fixed (the fit leaves those alone).
    pub fixed: FixedParams,
    /// Observation noise variance σ² (`--sigma2`).
    pub sigma2: f64,
    /// Neighbourhood order: 1 (4 neighbours) or 2 (8 neighbours).
    pub order: u8,
    /// Weight of diagonal pairs in the second-order neighbourhood.
    pub w_diag: f64,
    /// Weak prior precision λ of `mrf-predict`.
    pub lambda: f64,
    /// Prior mean μ₀ of `mrf-predict` (log odds; 0 = p 0.5).
    pub mu0: f64,
    /// Observation noise model.
    pub noise: NoiseModel,
    /// Solver options.
    pub solve: SolveOptions,
    /// The calibrated model's Newton stops when no cell moves by more than this (log odds).
    pub newton_tol: f64,
}

/// Parameters the user set explicitly: `--fit auto` searches only the others.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FixedParams {
    /// β (`--j`).
    pub beta: bool,
    /// σ_reg (`--reg-sigma`).
    pub reg_sigma: bool,
    /// λ (`--lambda`).
    pub lambda: bool,
    /// μ₀ (`--mu0`).
    pub mu0: bool,
    /// The sensor rates (`--false-hit`, `--missed-hit`).
    pub rates: bool,
}

impl Default for MrfConfig {
    /// The calibrated `mrf-predict` before any fit (β = [`BERNOULLI_BETA`], λ =
    /// [`BERNOULLI_LAMBDA`]), multigrid-PCG Newton steps.
    fn default() -> Self {
        MrfConfig {
            evidence: EvidenceModel::Bernoulli,
            fit: FitMode::Auto,
            reg_sigma: 0.0,
            rates: SensorRates::default(),
            // λ is mrf-predict's rule, not fitted.
            fixed: FixedParams {
                lambda: true,
                ..FixedParams::default()
            },
            j: BERNOULLI_BETA,
            sigma2: 1.0,
            order: 2,
            w_diag: 1.0,
            lambda: BERNOULLI_LAMBDA,
            mu0: 0.0,
            noise: NoiseModel::Summed,
            solve: SolveOptions {
                kind: crate::solver::SolverKind::Mg,
                ..SolveOptions::default()
            },
            newton_tol: NewtonOptions::default().step_tol,
        }
    }
}

impl MrfConfig {
    /// The default coupling of each method under the thesis's summed evidence. The spec's β = 1
    /// (κ = βσ² = 1) over-smooths thin walls in the filter: on the simulated scene the filter's
    /// error on observed cells is 0.0327 at κ = 1 against 0.0196 for `ogm`, and 0.0124 at κ = 0.1
    /// (the sweep is in the README). Prediction needs the stronger coupling to carry evidence into
    /// unobserved cells (error there 0.135 at κ = 1 against 0.256 at κ = 0.1), so it keeps β = 1.
    pub fn default_j(method: crate::methods::static_map::StaticMethod) -> f64 {
        match method {
            crate::methods::static_map::StaticMethod::MrfFilter => 0.1,
            _ => 1.0,
        }
    }

    /// The defaults for `method` under the calibrated beam likelihood (B.3b), before any fit:
    /// β = [`BERNOULLI_BETA`], λ = [`BERNOULLI_LAMBDA`] for `mrf-predict` (a rule, not fitted)
    /// and `1/σ²` for `mrf-filter` (its starting value: the fit searches it; see
    /// [`crate::methods::static_map::laplace`]), no registration spread.
    pub fn for_method(method: crate::methods::static_map::StaticMethod) -> Self {
        let filter = method == crate::methods::static_map::StaticMethod::MrfFilter;
        let d = MrfConfig::default();
        MrfConfig {
            j: BERNOULLI_BETA,
            lambda: if filter {
                1.0 / d.sigma2
            } else {
                BERNOULLI_LAMBDA
            },
            // mrf-predict's λ is a rule; mrf-filter's (the strength of its local prior) is fitted.
            fixed: FixedParams {
                lambda: !filter,
                ..FixedParams::default()
            },
            ..d
        }
    }

    /// The thesis's defaults for `method` (summed evidence, B.3; [`MrfConfig::default_j`]).
    pub fn summed(method: crate::methods::static_map::StaticMethod) -> Self {
        MrfConfig {
            evidence: EvidenceModel::Summed,
            fit: FitMode::Off,
            j: Self::default_j(method),
            lambda: 1e-4,
            solve: SolveOptions::default(),
            ..MrfConfig::default()
        }
    }

    /// The calibrated model: the prior on the latent field (β and λ as configured) and the
    /// sensor rates of its likelihood.
    pub fn model(&self) -> MrfModel {
        MrfModel {
            prior: MrfPrior {
                coupling: 2.0 * self.j,
                w_diag: self.w_diag_eff(),
                lambda: self.lambda,
                mu0: self.mu0,
            },
            rates: self.rates,
        }
    }

    /// The counts of the calibrated model: `counts` as reals, spread by the registration model.
    pub fn beam_counts(&self, counts: &Counts) -> BeamCounts {
        BeamCounts::from_counts(counts).registered(self.reg_sigma / counts.geometry.resolution)
    }

    /// Reject parameters outside their domain.
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |m: String| Err(crate::Error::Param(m));
        if !(self.j.is_finite() && self.j >= 0.0) {
            return bad(format!("--j must be a non-negative number, got {}", self.j));
        }
        if !(self.sigma2.is_finite() && self.sigma2 > 0.0) {
            return bad(format!("--sigma2 must be positive, got {}", self.sigma2));
        }
        if self.order != 1 && self.order != 2 {
            return bad(format!("--order must be 1 or 2, got {}", self.order));
        }
        if !(self.w_diag.is_finite()
            && self.w_diag >= 0.0
            && self.lambda.is_finite()
            && self.lambda > 0.0)
        {
            return bad(format!(
                "w_diag must be ≥ 0 and λ > 0, got {} and {}",
                self.w_diag, self.lambda
            ));
        }
        if !(self.reg_sigma.is_finite() && self.reg_sigma >= 0.0 && self.mu0.is_finite()) {
            return bad(format!(
                "--reg-sigma must be ≥ 0 m and --mu0 finite, got {} and {}",
                self.reg_sigma, self.mu0
            ));
        }
        self.rates.validate()?;
        if !(self.solve.tol > 0.0 && self.solve.max_iters > 0) {
            return bad(format!(
                "--tol must be > 0 and --max-iters ≥ 1, got {} and {}",
                self.solve.tol, self.solve.max_iters
            ));
        }
        Ok(())
    }

    /// The diagonal weight in force (0 for a first-order neighbourhood).
    pub fn w_diag_eff(&self) -> f64 {
        if self.order == 2 { self.w_diag } else { 0.0 }
    }
}

/// Observation `y` and count `n` per cell (docs/methods.md B.2). With sigma-point counts
/// ([`Counts::weight`] < 1) `y` is the weighted sum and `n` the weighted count rounded up to a
/// whole number of beams (≥ 1 where touched): the MRF systems take integer counts, and rounding
/// up never makes a touched cell unobserved (it can only overstate a partly-touched cell's
/// precision by less than one beam).
pub fn observations(counts: &Counts, ogm: &OgmParams) -> (Vec<f64>, Vec<u32>) {
    let (l0, lo, lf) = (logit(ogm.p0), logit(ogm.p_occ), logit(ogm.p_free));
    let w = counts.weight;
    let y = counts
        .hits
        .iter()
        .zip(&counts.misses)
        .map(|(&h, &m)| w * (h as f64 * (lo - l0) + m as f64 * (lf - l0)))
        .collect();
    let n = counts
        .hits
        .iter()
        .zip(&counts.misses)
        .map(|(&h, &m)| {
            let c = h.saturating_add(m);
            if w == 1.0 {
                c
            } else {
                (w * c as f64).ceil() as u32
            }
        })
        .collect();
    (y, n)
}

/// Per-cell data precision `1/σ_i²` and observed value (`y` or `y/n`), for observed cells.
fn data_term(y: f64, n: u32, cfg: &MrfConfig) -> Option<(f64, f64)> {
    if n == 0 {
        return None;
    }
    Some(match cfg.noise {
        NoiseModel::Summed => (1.0 / cfg.sigma2, y),
        NoiseModel::Averaged => (n as f64 / cfg.sigma2, y / n as f64),
    })
}

/// The system of `mrf-filter`: every cell observed, `y = 0` where nothing was seen.
pub fn filter_system(counts: &Counts, ogm: &OgmParams, cfg: &MrfConfig) -> GridSystem {
    let (y, n) = observations(counts, ogm);
    let (d, b) = y
        .iter()
        .zip(&n)
        .map(|(&y, &n)| match data_term(y, n, cfg) {
            Some((prec, v)) => (prec, prec * v),
            None => (1.0 / cfg.sigma2, 0.0),
        })
        .unzip();
    GridSystem {
        width: counts.geometry.width,
        height: counts.geometry.height,
        coupling: 2.0 * cfg.j,
        w_diag: cfg.w_diag_eff(),
        d,
        b,
    }
}

/// The system of `mrf-predict`: data only on observed cells, plus the weak prior `λ (x − μ₀)²/2`.
pub fn predict_system(counts: &Counts, ogm: &OgmParams, cfg: &MrfConfig) -> GridSystem {
    let (y, n) = observations(counts, ogm);
    let (d, b) = y
        .iter()
        .zip(&n)
        .map(|(&y, &n)| match data_term(y, n, cfg) {
            Some((prec, v)) => (prec + cfg.lambda, prec * v + cfg.lambda * cfg.mu0),
            None => (cfg.lambda, cfg.lambda * cfg.mu0),
        })
        .unzip();
    GridSystem {
        width: counts.geometry.width,
        height: counts.geometry.height,
        coupling: 2.0 * cfg.j,
        w_diag: cfg.w_diag_eff(),
        d,
        b,
    }
}

/// Layers of an MRF method from the MAP log odds `x` (and a variance if the method has one):
/// `probability` = sigm(x) for every cell (these methods estimate unobserved cells too), `logodds`,
/// `hits`, `misses`, `observed`, and `variance`.
pub fn layers(counts: &Counts, x: &[f64], variance: Option<&[f64]>) -> LayerSet {
    let p: Vec<f32> = x.iter().map(|&v| sigmoid(v) as f32).collect();
    layers_with(counts, p, x, variance)
}

/// [`layers`] with a given `probability` layer (the calibrated model's predictive probability).
pub fn layers_with(
    counts: &Counts,
    probability: Vec<f32>,
    x: &[f64],
    variance: Option<&[f64]>,
) -> LayerSet {
    let mut set = LayerSet::new(counts.geometry);
    set.push("probability", probability);
    set.push("logodds", x.iter().map(|&v| v as f32).collect());
    if let Some(v) = variance {
        set.push("variance", v.iter().map(|&v| v as f32).collect());
    }
    set.push("hits", counts.hits.iter().map(|&v| v as f32).collect());
    set.push("misses", counts.misses.iter().map(|&v| v as f32).collect());
    set.push(
        "observed",
        counts
            .hits
            .iter()
            .zip(&counts.misses)
            .map(|(&h, &m)| if h + m > 0 { 1.0 } else { 0.0 })
            .collect(),
    );
    set
}

/// Grids up to this many cells get the exact Laplace / posterior variance (about 0.5 s at 40 000);
/// larger ones the windowed lower bound of [`crate::solver::variance::variance_local`].
pub const VARIANCE_EXACT_CELLS: usize = 40_000;

/// `diag(H⁻¹)` of a posterior precision: exact on small grids, windowed with `radius` on large ones.
pub fn posterior_variance(sys: &GridSystem, radius: usize) -> crate::Result<Vec<f64>> {
    if sys.len() <= VARIANCE_EXACT_CELLS {
        crate::solver::variance::variance_exact(sys)
    } else {
        crate::solver::variance::variance_local(sys, radius)
    }
}

/// Add `beam_probability`: the predictive probability that a beam reaching a cell ends there,
/// `ε_f + (1 − ε_f − ε_m) E[σ(x)]` under the Laplace posterior of mean `x` and variance `var` —
/// the layer held-out beams score (`eval --heldout`).
pub fn push_beam_probability(set: &mut LayerSet, x: &[f64], var: &[f64], rates: &SensorRates) {
    let beam: Vec<f32> = x
        .par_iter()
        .zip(var)
        .map(|(&m, &v)| rates.beam_probability(predictive(m, v)) as f32)
        .collect();
    set.push("beam_probability", beam);
}

/// What the calibrated model did (`report.json` → `calibrated`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct CalibratedReport {
    /// β used.
    pub beta: f64,
    /// λ used.
    pub lambda: f64,
    /// μ₀ used (log odds).
    pub mu0: f64,
    /// Registration spread σ used, metres.
    pub reg_sigma: f64,
    /// Sensor rates used.
    pub rates: SensorRates,
    /// The Newton iteration to the mode.
    pub newton: NewtonReport,
    /// Seconds for the Laplace variance.
    pub variance_s: f64,
    /// The hyperparameter fit (`--fit auto`).
    pub fit: Option<crate::methods::static_map::fit_report::FitReport>,
}

/// The calibrated `mrf-predict` / `mrf-filter` (B.3b; the model by [`MrfConfig::model`], which
/// holds the method's λ): MAP by damped Newton, Laplace variance at the mode. Layers as
/// [`layers`], with `probability` the occupancy `P(σ(x) > θ)` ([`occupancy`]; `θ` the
/// inverse model's break-even frequency, `OgmParams::break_even`) and
/// `beam_probability` the predictive beam-end probability ([`push_beam_probability`]).
pub fn calibrated_map(
    counts: &Counts,
    cfg: &MrfConfig,
    theta: f64,
    backend: Backend,
    max_tile_cells: Option<u64>,
) -> crate::Result<(LayerSet, CalibratedReport)> {
    let beams = cfg.beam_counts(counts);
    let model = cfg.model();
    let opts = NewtonOptions {
        solve: cfg.solve,
        step_tol: cfg.newton_tol,
        ..NewtonOptions::default()
    };
    let (x, newton) = newton_mrf(&beams, &model, None, &opts, backend, max_tile_cells)?;
    let t = std::time::Instant::now();
    let var = posterior_variance(
        &precision_at(&beams, &model, &x),
        crate::solver::variance::DEFAULT_LOCAL_RADIUS,
    )?;
    let variance_s = t.elapsed().as_secs_f64();
    let p: Vec<f32> = x
        .par_iter()
        .zip(&var)
        .map(|(&m, &v)| occupancy(m, v, theta) as f32)
        .collect();
    let mut set = layers_with(counts, p, &x, Some(&var));
    push_beam_probability(&mut set, &x, &var, &cfg.rates);
    Ok((
        set,
        CalibratedReport {
            beta: cfg.j,
            lambda: cfg.lambda,
            mu0: cfg.mu0,
            reg_sigma: cfg.reg_sigma,
            rates: cfg.rates,
            newton,
            variance_s,
            fit: None,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridGeometry;
    use crate::solver::cpu::solve;

    fn counts(w: u32, h: u32, hits: Vec<u32>, misses: Vec<u32>) -> Counts {
        Counts {
            geometry: GridGeometry::new(0.0, 0.0, 0.1, w, h).unwrap(),
            hits,
            misses,
            weight: 1.0,
        }
    }

    /// Done-means of issue 13: the calibrated map's `variance` layer is the exact `diag(H⁻¹)` of
    /// the Laplace precision at the mode, `H = diag(n σ(x)(1 − σ(x)) + λ) + 2β L` — checked against
    /// a dense Gauss–Jordan inverse of `H` rebuilt from the mode (the diagonal from the counts and
    /// the `logodds` layer, not from the code under test), on a 13 × 11 grid of random counts with
    /// unobserved cells.
    #[test]
    fn calibrated_variance_is_the_exact_inverse_hessian_diagonal() {
        use crate::methods::static_map::beam_model::sigma;
        use crate::solver::variance::tests::{dense, gauss_jordan_inverse};
        let beams = crate::methods::static_map::laplace::tests::random_counts(13, 11, 7);
        let c = counts(
            13,
            11,
            beams.hits.iter().map(|&h| h as u32).collect(),
            beams.misses.iter().map(|&m| m.floor() as u32).collect(),
        );
        let cfg = MrfConfig {
            fit: FitMode::Off,
            newton_tol: 1e-10,
            ..MrfConfig::for_method(crate::methods::static_map::StaticMethod::MrfPredict)
        };
        let (set, _) = calibrated_map(&c, &cfg, 0.42, Backend::Cpu, None).unwrap();
        let x = set.get("logodds").unwrap();
        let var = set.get("variance").unwrap();
        let model = cfg.model();
        let mut sys = precision_at(
            &cfg.beam_counts(&c),
            &model,
            &x.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        );
        for (i, (d_code, &xi)) in sys.d.iter_mut().zip(x).enumerate() {
            let n = (c.hits[i] + c.misses[i]) as f64;
            let s = sigma(xi as f64);
            let d = n * s * (1.0 - s) + cfg.lambda;
            assert!(
                (*d_code - d).abs() <= 1e-9 * d.max(1.0),
                "cell {i}: {d_code} vs {d}"
            );
            *d_code = d;
        }
        assert!((sys.coupling - 2.0 * cfg.j).abs() < 1e-12);
        let inv = gauss_jordan_inverse(dense(&sys));
        let worst = var
            .iter()
            .enumerate()
            .map(|(i, &v)| (v as f64 - inv[i][i]).abs() / inv[i][i])
            .fold(0.0f64, f64::max);
        // The layer is stored in f32 and the mode (from which H is rebuilt) too: 1e-5 relative.
        assert!(worst < 1e-5, "max relative error {worst:.2e}");
        assert!(var.iter().all(|&v| v > 0.0));
    }

    #[test]
    fn filter_has_unit_dc_gain_and_prediction_interpolates_holes() {
        // A uniform observation everywhere: the filter must leave it unchanged (Σg = 1, C.2).
        let c = counts(9, 7, vec![0; 63], vec![3; 63]);
        let cfg = MrfConfig {
            solve: SolveOptions {
                tol: 1e-12,
                ..SolveOptions::default()
            },
            ..MrfConfig::default()
        };
        let sys = filter_system(&c, &OgmParams::default(), &cfg);
        let (x, rep) = solve(&sys, None, &cfg.solve).unwrap();
        let y = 3.0 * logit(0.35);
        assert!(rep.converged, "{rep:?}");
        assert!(
            x.iter().all(|v| (v - y).abs() < 1e-9),
            "constant map unchanged: {:?} vs {y}",
            &x[..3]
        );
        // Observed only in the left and right columns: the middle interpolates between them (D.1).
        let mut hits = vec![0; 63];
        let mut misses = vec![0; 63];
        for k in 0..7 {
            hits[k * 9] = 2;
            misses[k * 9 + 8] = 2;
        }
        let c = counts(9, 7, hits, misses);
        let sys = predict_system(&c, &OgmParams::default(), &cfg);
        let (x, _) = solve(&sys, None, &cfg.solve).unwrap();
        let mid: Vec<f64> = (0..9).map(|col| x[3 * 9 + col]).collect();
        assert!(
            mid.windows(2).all(|w| w[0] > w[1]),
            "monotone from the occupied to the free side: {mid:?}"
        );
        assert!(
            mid[0] > 0.0 && mid[8] < 0.0 && mid[4].abs() < 0.3,
            "interpolates through 0: {mid:?}"
        );
    }
}
