//! `mrf-filter` and `mrf-predict` (ALGORITHMS.md §B–§D, the thesis's Algorithms 1 and 2): the log-odds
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

use crate::evidence::Counts;
use crate::grid::LayerSet;
use crate::methods::static_map::ogm::{OgmParams, logit, sigmoid};
use crate::solver::{GridSystem, SolveOptions};

/// Noise model of the log-odds observation (ALGORITHMS.md B.3).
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

/// Parameters of both MRF methods.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MrfConfig {
    /// Coupling β of the pair potentials (`--j`).
    pub j: f64,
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
}

impl Default for MrfConfig {
    fn default() -> Self {
        MrfConfig {
            j: 1.0,
            sigma2: 1.0,
            order: 2,
            w_diag: 1.0,
            lambda: 1e-4,
            mu0: 0.0,
            noise: NoiseModel::Summed,
            solve: SolveOptions::default(),
        }
    }
}

impl MrfConfig {
    /// The default coupling of each method. The spec's β = 1 (κ = βσ² = 1) over-smooths thin walls in
    /// the filter: on the simulated scene the filter's error on observed cells is 0.0327 at κ = 1
    /// against 0.0196 for `ogm`, and 0.0124 at κ = 0.1 (the sweep is in the README). Prediction
    /// needs the stronger coupling to carry evidence into unobserved cells (error there 0.135 at
    /// κ = 1 against 0.256 at κ = 0.1), so it keeps β = 1.
    pub fn default_j(method: crate::methods::static_map::StaticMethod) -> f64 {
        match method {
            crate::methods::static_map::StaticMethod::MrfFilter => 0.1,
            _ => 1.0,
        }
    }

    /// The defaults for `method` ([`MrfConfig::default`] with [`MrfConfig::default_j`]).
    pub fn for_method(method: crate::methods::static_map::StaticMethod) -> Self {
        MrfConfig {
            j: Self::default_j(method),
            ..MrfConfig::default()
        }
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
        if !(self.solve.tol > 0.0 && self.solve.max_iters > 0) {
            return bad(format!(
                "--tol must be > 0 and --max-iters ≥ 1, got {} and {}",
                self.solve.tol, self.solve.max_iters
            ));
        }
        Ok(())
    }

    fn w_diag_eff(&self) -> f64 {
        if self.order == 2 { self.w_diag } else { 0.0 }
    }
}

/// Observation `y` and count `n` per cell (ALGORITHMS.md B.2). With sigma-point counts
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
    let mut set = LayerSet::new(counts.geometry);
    set.push(
        "probability",
        x.iter().map(|&v| sigmoid(v) as f32).collect(),
    );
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
