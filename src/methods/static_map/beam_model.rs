//! The calibrated beam likelihood of docs/methods.md B.3b (`--evidence bernoulli`, the default of
//! `mrf-filter`, `mrf-predict` and `grf`): a latent field `x_i`, the log odds that a beam reaching
//! cell `i` ends there, observed through the cell's counts,
//!
//! `log L(x) = Σ_i h_i log σ(x_i) + m_i log(1 − σ(x_i)) = Σ_i h_i x_i − n_i softplus(x_i)`,
//!
//! `n_i = h_i + m_i`. Why (measured on held-out real logs, issue 13): the summed log odds
//! `y = h·l_occ + m·l_free` as a Gaussian observation of one variance weighs a free cell crossed by
//! 200 beams and a wall hit 10 times alike, so a smoothness prior measured in those units pulls thin
//! walls into the free space around them, and its probabilities are not calibrated. Here each cell
//! weighs by its evidence (curvature `n σ(1 − σ)`) and the probabilities are those of beams ending.
//!
//! Pieces, each used by the MRF ([`crate::methods::static_map::laplace`]) and GRF solvers:
//! * [`BeamCounts`]: per-cell hit/miss counts as reals (sigma-point weights of I.6 give fractions),
//!   optionally spread by the registration-error model ([`BeamCounts::registered`]).
//! * The per-cell terms [`neg_log_lik`], [`softplus`] and their derivatives.
//! * [`occupancy`]: `P(σ(x) > θ)` (θ the break-even share, 0.42 at the defaults) under the Laplace posterior `x ~ N(x̂, s²)` — the `probability`
//!   layer — and [`predictive`]: the predictive `E[σ(x)]` by the probit approximation — the
//!   `beam_probability` layer, what held-out beams are scored on.
//! * [`heldout_log_lik`]: the log likelihood of held-out counts under a probability map: the
//!   objective of the hyperparameter fit ([`crate::methods::static_map::fit`]).

use kernels_ref::ordered::{CHUNK, ordered_fold};
use rayon::prelude::*;

use crate::evidence::Counts;
use crate::grid::GridGeometry;

/// Which observation model the static methods use (`--evidence`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum EvidenceModel {
    /// Hit/miss counts through the Bernoulli beam likelihood (B.3b): MAP by Newton, Laplace
    /// variance, predictive probability. The default.
    Bernoulli,
    /// The thesis's summed log odds `y = h·l_occ + m·l_free` as a Gaussian observation (B.3):
    /// reproduces chapter 4.
    Summed,
}

/// Per-cell beam counts as reals: `hits[i]` beams ended in cell `i`, `misses[i]` passed through it.
#[derive(Debug, Clone, PartialEq)]
pub struct BeamCounts {
    /// Geometry of both layers.
    pub geometry: GridGeometry,
    /// Beams that ended in the cell (the inverse model's "occupied" incidences).
    pub hits: Vec<f64>,
    /// Beams that passed through the cell.
    pub misses: Vec<f64>,
}

impl BeamCounts {
    /// The counts of `counts`, each worth [`Counts::weight`] beams.
    pub fn from_counts(counts: &Counts) -> Self {
        let w = counts.weight;
        BeamCounts {
            geometry: counts.geometry,
            hits: counts.hits.par_iter().map(|&h| w * h as f64).collect(),
            misses: counts.misses.par_iter().map(|&m| w * m as f64).collect(),
        }
    }

    /// Beams that reached cell `i`.
    pub fn n(&self, i: usize) -> f64 {
        self.hits[i] + self.misses[i]
    }

    /// Cells with any evidence.
    pub fn observed(&self) -> usize {
        self.hits
            .par_iter()
            .zip(&self.misses)
            .filter(|(h, m)| **h + **m > 0.0)
            .count()
    }

    /// The registration-error model: the expected counts when every scan's pose carries an
    /// independent translation error `N(0, σ² I)` — each beam, its end and the cells it crossed,
    /// spread over a Gaussian of `sigma_cells` cells. Both count layers are convolved with the
    /// same normalised, separable Gaussian (truncated at 3σ, renormalised; cells outside the grid
    /// are lost at the border, like beams that leave it). `σ = 0` is the identity.
    ///
    /// Why both layers and not only the beam ends: a registration error moves a whole scan, so the
    /// misses in front of a wall shift with its hits. Rotation errors are not modelled (at 0.05 m
    /// and a few metres of range they look locally like translations).
    pub fn registered(&self, sigma_cells: f64) -> BeamCounts {
        if sigma_cells.is_nan() || sigma_cells <= 0.0 {
            return self.clone();
        }
        let k = gaussian_kernel(sigma_cells);
        BeamCounts {
            geometry: self.geometry,
            hits: convolve_separable(&self.hits, &self.geometry, &k),
            misses: convolve_separable(&self.misses, &self.geometry, &k),
        }
    }

    /// The sum of two count sets on one grid (e.g. the fit's training and validation scans).
    pub fn plus(&self, other: &BeamCounts) -> BeamCounts {
        assert_eq!(self.geometry, other.geometry, "counts on one grid");
        let add = |a: &[f64], b: &[f64]| a.par_iter().zip(b).map(|(x, y)| x + y).collect();
        BeamCounts {
            geometry: self.geometry,
            hits: add(&self.hits, &other.hits),
            misses: add(&self.misses, &other.misses),
        }
    }
}

/// A field blurred by a Gaussian of `sigma_cells`, normalised by the kernel weight inside the grid
/// (so a constant field stays constant up to the border): `G∗v / G∗1`.
pub fn blur_normalised(v: &[f64], geometry: &GridGeometry, sigma_cells: f64) -> Vec<f64> {
    if sigma_cells.is_nan() || sigma_cells <= 0.0 {
        return v.to_vec();
    }
    let k = gaussian_kernel(sigma_cells);
    let num = convolve_separable(v, geometry, &k);
    let den = convolve_separable(&vec![1.0; v.len()], geometry, &k);
    num.into_iter().zip(den).map(|(a, b)| a / b).collect()
}

/// Normalised 1-D Gaussian weights `w[-R..=R]` (index `j + R`), `R = ceil(3σ)`.
fn gaussian_kernel(sigma: f64) -> Vec<f64> {
    let r = (3.0 * sigma).ceil() as i64;
    let w: Vec<f64> = (-r..=r)
        .map(|j| (-(j * j) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f64 = w.iter().sum();
    w.into_iter().map(|v| v / s).collect()
}

/// `v` convolved with kernel `k` along rows, then along columns (zero outside the grid).
fn convolve_separable(v: &[f64], g: &GridGeometry, k: &[f64]) -> Vec<f64> {
    let (w, h) = (g.width as usize, g.height as usize);
    let r = (k.len() / 2) as i64;
    let mut rows = vec![0.0; v.len()];
    rows.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let src = &v[y * w..(y + 1) * w];
        for (x, o) in out.iter_mut().enumerate() {
            let mut s = 0.0;
            for (j, &kj) in k.iter().enumerate() {
                let xx = x as i64 + j as i64 - r;
                if (0..w as i64).contains(&xx) {
                    s += kj * src[xx as usize];
                }
            }
            *o = s;
        }
    });
    let mut out = vec![0.0; v.len()];
    out.par_chunks_mut(w).enumerate().for_each(|(y, o)| {
        for (j, &kj) in k.iter().enumerate() {
            let yy = y as i64 + j as i64 - r;
            if (0..h as i64).contains(&yy) {
                let src = &rows[yy as usize * w..(yy as usize + 1) * w];
                for (a, b) in o.iter_mut().zip(src) {
                    *a += kj * b;
                }
            }
        }
    });
    out
}

/// The prior's mean and variance when not given, by moments of the latent field's starting values
/// (Jeffreys-smoothed log-odds frequencies `logit((h + ½)/(n + 1))`, clamped to ±8) over the cells
/// with at least `n_min` beams: μ₀ their mean, `s²` E.5's `max(1, variance)` — an
/// empirical-Bayes rule, used for `grf`'s μ₀ and `s_f²` and the MRF methods' μ₀. Why not μ₀ = 0
/// (p = ½): a prior of mean 0 pulls the many free cells (log odds −5 to −10) towards ½ with the
/// strength of its precision, which costs calibration on exactly the cells most held-out beams
/// cross (measured: `mrf-filter` on the Intel log, held-out log loss 0.088 at μ₀ = 0); centred on
/// the field's mean the prior shrinks free and wall cells alike.
pub fn prior_moments(beams: &BeamCounts, n_min: f64) -> (f64, f64) {
    let x0: Vec<f64> = beams
        .hits
        .iter()
        .zip(&beams.misses)
        .filter(|(h, m)| **h + **m >= n_min.max(f64::MIN_POSITIVE))
        .map(|(&h, &m)| {
            let p = (h + 0.5) / (h + m + 1.0);
            (p / (1.0 - p)).ln().clamp(-8.0, 8.0)
        })
        .collect();
    let n = x0.len().max(1) as f64;
    let mean = x0.iter().sum::<f64>() / n;
    let var = x0.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.max(1.0))
}

/// `log(1 + eˣ)` without overflow.
pub fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// `σ(x) = 1/(1 + e^(−x))`, stable for large `|x|`.
pub fn sigma(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// One cell's negative log likelihood `n·softplus(x) − h·x` (≥ 0 up to the constant of the
/// binomial coefficient, which does not depend on `x`).
pub fn neg_log_lik(h: f64, m: f64, x: f64) -> f64 {
    (h + m) * softplus(x) - h * x
}

/// Its derivative `n σ(x) − h` and curvature `n σ(x)(1 − σ(x))` (Fisher information = exact
/// second derivative: the logistic likelihood is log-concave).
pub fn neg_log_lik_derivs(h: f64, m: f64, x: f64) -> (f64, f64) {
    let s = sigma(x);
    let n = h + m;
    (n * s - h, n * s * (1.0 - s))
}

/// The sensor's error rates in the beam likelihood (B.3b's option): a beam reaching cell `i` ends
/// there with probability `p(x) = ε_f + (1 − ε_f − ε_m) σ(x)` — `ε_f` the false-hit rate (a beam
/// through free space reports an end: dust, glass, a person, a wrong range), `ε_m` the missed-hit
/// rate (a beam into an obstacle passes: grazing incidence, corners, max-range errors). Then `σ(x)`
/// is the cell's occupancy (what blocks beams), not the raw beam-end frequency: a wall crossed by
/// 20 % of the beams that reach it is still a wall, and a free cell that returned one stray echo in
/// a hundred is still free. Zero rates are the plain Bernoulli model.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SensorRates {
    /// `ε_f`.
    pub false_hit: f64,
    /// `ε_m`.
    pub missed_hit: f64,
}

impl SensorRates {
    /// Valid rates: each in `[0, 0.5)`.
    pub fn validate(&self) -> crate::Result<()> {
        for (name, v) in [
            ("--false-hit", self.false_hit),
            ("--missed-hit", self.missed_hit),
        ] {
            if !(v.is_finite() && (0.0..0.5).contains(&v)) {
                return Err(crate::Error::Param(format!(
                    "{name} must be a rate in [0, 0.5), got {v}"
                )));
            }
        }
        Ok(())
    }

    /// Whether both rates are zero (the plain model, computed by the exact log-concave path).
    pub fn is_zero(&self) -> bool {
        self.false_hit == 0.0 && self.missed_hit == 0.0
    }

    /// The probability that a beam reaching a cell of occupancy `occupancy` ends there.
    pub fn beam_probability(&self, occupancy: f64) -> f64 {
        self.false_hit + (1.0 - self.false_hit - self.missed_hit) * occupancy
    }

    /// `−log L` of one cell's counts at `x`: `−h ln p(x) − m ln(1 − p(x))`, each logarithm taken
    /// of a convex combination of `σ` and `1 − σ` in log space (finite for any `x`).
    pub fn neg_log_lik(&self, h: f64, m: f64, x: f64) -> f64 {
        if self.is_zero() {
            return neg_log_lik(h, m, x);
        }
        let (ls, l1s) = (-softplus(-x), -softplus(x)); // ln σ, ln(1 − σ)
        let lp = log_add(ln0(self.false_hit) + l1s, (1.0 - self.missed_hit).ln() + ls);
        let lq = log_add(ln0(self.missed_hit) + ls, (1.0 - self.false_hit).ln() + l1s);
        -(h * lp + m * lq)
    }

    /// The derivative of [`SensorRates::neg_log_lik`] and a positive curvature for Newton: the
    /// exact second derivative, but at least half the Fisher information `n p'² / (p(1 − p))`.
    /// Without rates the two coincide (the logistic likelihood is log-concave); with rates the
    /// likelihood is not log-concave (it flattens where `p` saturates at `ε_f` or `1 − ε_m`), so
    /// the exact curvature can vanish or turn negative there, and the Fisher floor keeps every
    /// Newton system positive definite while the exact term keeps convergence quadratic near
    /// the mode.
    pub fn derivs(&self, h: f64, m: f64, x: f64) -> (f64, f64) {
        if self.is_zero() {
            return neg_log_lik_derivs(h, m, x);
        }
        let s = sigma(x);
        let c = 1.0 - self.false_hit - self.missed_hit;
        let p = self.beam_probability(s);
        let q = 1.0 - p;
        let dp = c * s * (1.0 - s);
        let d2p = dp * (1.0 - 2.0 * s);
        let n = h + m;
        let r = h / p - m / q;
        let g = -r * dp;
        let exact = (h / (p * p) + m / (q * q)) * dp * dp - r * d2p;
        let fisher = n * dp * dp / (p * q);
        (g, exact.max(0.5 * fisher))
    }
}

/// `ln v`, −∞ at 0.
fn ln0(v: f64) -> f64 {
    if v > 0.0 { v.ln() } else { f64::NEG_INFINITY }
}

/// `ln(eᵃ + eᵇ)`.
fn log_add(a: f64, b: f64) -> f64 {
    let m = a.max(b);
    if m == f64::NEG_INFINITY {
        m
    } else {
        m + ((a - m).exp() + (b - m).exp()).ln()
    }
}

/// The Laplace predictive probability `E[σ(x)]` for `x ~ N(mean, var)`, by the probit
/// approximation `σ(mean / sqrt(1 + π var / 8))` (MacKay 1992): a cell whose log odds are
/// uncertain is pulled towards 0.5, so unobserved cells far from data stay uncertain.
pub fn predictive(mean: f64, var: f64) -> f64 {
    sigma(mean / (1.0 + std::f64::consts::PI * var.max(0.0) / 8.0).sqrt())
}

/// The occupancy probability of a cell whose log odds are `N(mean, var)` under the Laplace
/// posterior: `P(σ(x) > θ) = Φ((mean − logit θ) / √var)`, the probability that the cell stops a
/// larger share of the beams that reach it than `θ`, the break-even frequency of the inverse
/// sensor model ([`crate::methods::static_map::ogm::OgmParams::break_even`]: 0.42 at the
/// defaults) — the share above which the classical grid's log odds grow with every beam, i.e. the
/// same "occupied" as `ogm`'s, decided with the posterior's uncertainty instead of by saturation.
///
/// Why this and not the predictive `E[σ(x)]` ([`predictive`], written as `beam_probability`): the
/// two answer different questions. `E[σ(x)]` is the chance that the next beam into the cell ends
/// there — what held-out beams score, and calibrated for it; but a well-seen wall that 15 % of
/// its beams pass (max-range readings, grazing rays) gets 0.85 there, and a free cell in front of
/// a wall that the inverse model labels "hit" in half the readings gets 0.5. Whether the cell is
/// an obstacle is the question of `probability` (DESIGN.md: occupancy probability): certain for
/// the wall, near ½ only where the data cannot tell. Measured on `simulate static` seed 8
/// (observed cells against the truth): MSE 0.0211 with `E[σ(x)]` against 0.0196 for `ogm`, 0.0151
/// with this (0.0125 with θ = ½, which however leaves walls a planner needs below the ROS
/// export's threshold on real logs). Far from data both tend to the prior and stay uncertain.
pub fn occupancy(mean: f64, var: f64, theta: f64) -> f64 {
    let l = (theta / (1.0 - theta)).ln();
    normal_cdf((mean - l) / var.max(1e-12).sqrt())
}

/// The standard normal distribution function `Φ(z)` (erfc by the Numerical Recipes Chebyshev
/// fit, relative error below 1.2e-7).
pub fn normal_cdf(z: f64) -> f64 {
    let x = -z / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * x.abs());
    let poly = -x * x - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    let erfc = if x >= 0.0 { erfc } else { 2.0 - erfc };
    0.5 * erfc
}

/// Log likelihood of held-out counts `valid` under the probability map `p` (one value per cell of
/// the same grid): `Σ_i h_i log p_i + m_i log(1 − p_i)`, probabilities clamped to
/// `[1e-6, 1 − 1e-6]` as in `eval`. Returns `(log likelihood, beam incidences)`.
pub fn heldout_log_lik(valid: &BeamCounts, p: &[f64]) -> (f64, f64) {
    let cells = valid
        .hits
        .par_iter()
        .zip(&valid.misses)
        .zip(p)
        .map(|((&h, &m), &p)| {
            if h + m > 0.0 {
                let p = p.clamp(1e-6, 1.0 - 1e-6);
                (h * p.ln() + m * (1.0 - p).ln(), h + m)
            } else {
                (0.0, 0.0) // unobserved: an exact 0, keeping the indices that fix the order
            }
        });
    // Fixed runs summed in order: a fitted default cannot depend on the thread count.
    ordered_fold(cells, CHUNK, (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derivatives_match_finite_differences() {
        for (h, m) in [(0.0, 5.0), (3.0, 0.0), (2.5, 7.25), (100.0, 1.0)] {
            for x in [-30.0, -4.0, -0.3, 0.0, 1.7, 12.0] {
                let (g, c) = neg_log_lik_derivs(h, m, x);
                let e = 1e-5;
                let fd = (neg_log_lik(h, m, x + e) - neg_log_lik(h, m, x - e)) / (2.0 * e);
                let (gp, _) = neg_log_lik_derivs(h, m, x + e);
                let (gm, _) = neg_log_lik_derivs(h, m, x - e);
                let fd2 = (gp - gm) / (2.0 * e);
                assert!(
                    (g - fd).abs() < 1e-6 * (1.0 + g.abs()),
                    "h {h} m {m} x {x}: gradient {g} vs {fd}"
                );
                assert!(
                    (c - fd2).abs() < 1e-6 * (1.0 + c.abs()),
                    "h {h} m {m} x {x}: curvature {c} vs {fd2}"
                );
            }
        }
        assert!(softplus(800.0).is_finite() && softplus(-800.0) >= 0.0);
        assert!((sigma(-800.0)).abs() < 1e-300 && sigma(800.0) == 1.0);
    }

    #[test]
    fn sensor_rates_derivatives_match_finite_differences() {
        let r = SensorRates {
            false_hit: 0.01,
            missed_hit: 0.15,
        };
        for (h, m) in [(0.0, 50.0), (7.0, 1.0), (2.5, 30.0)] {
            for x in [-40.0, -6.0, 0.3, 5.0, 40.0] {
                let (g, curv) = r.derivs(h, m, x);
                let e = 1e-5;
                let fd = (r.neg_log_lik(h, m, x + e) - r.neg_log_lik(h, m, x - e)) / (2.0 * e);
                assert!(
                    (g - fd).abs() < 1e-6 * (1.0 + g.abs()),
                    "h {h} m {m} x {x}: {g} vs {fd}"
                );
                assert!(curv >= 0.0 && r.neg_log_lik(h, m, x).is_finite());
            }
        }
        // Zero rates are the plain model.
        let z = SensorRates::default();
        assert_eq!(z.neg_log_lik(3.0, 4.0, 0.7), neg_log_lik(3.0, 4.0, 0.7));
        // A wall hit by 80 % of its beams: occupancy well above the frequency.
        let x = (0..2000)
            .map(|k| -10.0 + k as f64 * 0.01)
            .min_by(|a, b| {
                r.neg_log_lik(80.0, 20.0, *a)
                    .total_cmp(&r.neg_log_lik(80.0, 20.0, *b))
            })
            .unwrap();
        assert!(sigma(x) > 0.9, "occupancy {}", sigma(x));
    }

    #[test]
    fn occupancy_is_the_normal_tail_and_tends_to_half_with_variance() {
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-7);
        assert!((normal_cdf(1.959_964) - 0.975).abs() < 1e-6);
        assert!((normal_cdf(-3.0) - 0.001_349_9).abs() < 1e-6);
        assert!(occupancy(2.0, 0.01, 0.5) > 0.999 && occupancy(-2.0, 0.01, 0.5) < 0.001);
        assert!((occupancy(2.0, 1e6, 0.5) - 0.5).abs() < 0.01);
        // At the break-even frequency itself the cell is a toss-up.
        assert!((occupancy((0.3f64 / 0.7).ln(), 0.2, 0.3) - 0.5).abs() < 1e-7);
    }

    #[test]
    fn predictive_tends_to_half_with_variance_and_matches_monte_carlo() {
        assert_eq!(predictive(2.0, 0.0), sigma(2.0));
        assert!((predictive(3.0, 1e6) - 0.5).abs() < 0.01);
        // Against a quadrature of E[σ(x)] (the probit approximation is good to ~0.02).
        for (m, v) in [(-3.0f64, 2.0f64), (1.0, 0.5), (4.0, 9.0)] {
            let n = 4000;
            let (mut s, mut wsum) = (0.0, 0.0);
            for k in 0..n {
                let z = -8.0 + 16.0 * (k as f64 + 0.5) / n as f64;
                let w = (-z * z / 2.0).exp();
                s += w * sigma(m + v.sqrt() * z);
                wsum += w;
            }
            let q = s / wsum;
            assert!(
                (predictive(m, v) - q).abs() < 0.02,
                "mean {m} var {v}: probit {} vs quadrature {q}",
                predictive(m, v)
            );
        }
    }

    #[test]
    fn registration_blur_keeps_mass_inside_and_spreads_it() {
        let g = GridGeometry::new(0.0, 0.0, 0.05, 21, 17).unwrap();
        let mut c = BeamCounts {
            geometry: g,
            hits: vec![0.0; g.len()],
            misses: vec![0.0; g.len()],
        };
        c.hits[g.index(10, 8)] = 6.0;
        c.misses[g.index(3, 3)] = 2.0;
        let b = c.registered(1.0);
        let total: f64 = b.hits.iter().sum();
        assert!((total - 6.0).abs() < 1e-12, "interior mass kept: {total}");
        assert!(b.hits[g.index(10, 8)] < 6.0 * 0.2 && b.hits[g.index(11, 8)] > 0.5);
        // Symmetric spread.
        assert!((b.hits[g.index(9, 8)] - b.hits[g.index(11, 8)]).abs() < 1e-12);
        assert!((b.hits[g.index(10, 7)] - b.hits[g.index(10, 9)]).abs() < 1e-12);
        assert_eq!(c.registered(0.0), c, "σ = 0 is the identity");
    }
}
