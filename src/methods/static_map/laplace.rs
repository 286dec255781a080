//! MAP and Laplace posterior of the latent beam field under the MRF prior (docs/methods.md B.3b with
//! the prior of C.1/D.1): the calibrated `mrf-predict` and `mrf-filter`.
//!
//! Posterior energy (negative log posterior up to a constant), `c = 2β`:
//!
//! `E(x) = Σ_i [n_i softplus(x_i) − h_i x_i] + ½ c·xᵀ L_w x + ½ λ Σ_i (x_i − μ₀)²`
//!
//! It is strictly convex (log-concave likelihood, SPD prior), so damped Newton converges to the
//! unique mode from anywhere. Each step solves the grid-shaped SPD system the summed model already
//! solves, `H Δ = −∇E` with `H = diag(n σ(1−σ) + λ) + c·L_w` ([`crate::solver`]: multigrid-PCG on
//! both backends, f64 on the CPU and f32 on the GPU — the solve is the only part that runs on the
//! device; the per-cell assembly and the energy are a few flops a cell and stay on the host), then
//! a backtracking line search on `E` (Armijo, halving): every accepted step lowers `E`, i.e.
//! raises the log posterior.
//! The inner solve is inexact (forcing term [`forcing`]): early steps need only a direction.
//!
//! At the mode `H` is the Laplace posterior precision: `variance = diag(H⁻¹)` (exact or windowed,
//! [`crate::solver::variance`]), `beam_probability = E[σ(x)]` under `N(x̂, H⁻¹)`
//! ([`super::beam_model::predictive`]) and `probability = P(σ(x) > θ)`
//! ([`super::beam_model::occupancy`], θ the inverse model's break-even share).
//!
//! `mrf-predict` puts a weak `λ` on every cell; `mrf-filter` reads C.1's data term on every cell
//! ("`y = 0`, precision 1/σ², where nothing was seen") as a unit-strength singleton prior
//! `λ = 1/σ²` towards μ₀: every output is then a local function of the counts (a filter, bandable),
//! and far from data the map returns to μ₀ within a few cells instead of being interpolated.

use std::time::Instant;

use kernels_ref::ordered::{CHUNK, ROWS, dot, norm_sq, ordered_sum};
use rayon::prelude::*;

use super::beam_model::{BeamCounts, SensorRates};
use crate::error::Result;
use crate::evidence::Backend;
use crate::solver::{self, GridSystem, SolveOptions, SolverKind};

/// The Gaussian MRF prior on the latent field.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MrfPrior {
    /// `c = 2β`.
    pub coupling: f64,
    /// Weight of diagonal pairs (0: first-order neighbourhood).
    pub w_diag: f64,
    /// Singleton precision λ towards μ₀.
    pub lambda: f64,
    /// Prior mean μ₀ (log odds).
    pub mu0: f64,
}

/// The calibrated model: the prior on the latent field and the sensor's rates in its likelihood.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MrfModel {
    /// The Gaussian MRF prior.
    pub prior: MrfPrior,
    /// False-hit and missed-hit rates (zero: the plain Bernoulli likelihood).
    pub rates: SensorRates,
}

/// How to run Newton.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NewtonOptions {
    /// Most Newton steps.
    pub max_steps: usize,
    /// Stop when the accepted step moves no cell by more than this (log odds).
    pub step_tol: f64,
    /// The linear solver of each step (`tol` is the finest forcing term).
    pub solve: SolveOptions,
}

impl Default for NewtonOptions {
    fn default() -> Self {
        NewtonOptions {
            max_steps: 40,
            step_tol: 1e-3,
            solve: SolveOptions {
                kind: SolverKind::Mg,
                tol: 1e-6,
                ..SolveOptions::default()
            },
        }
    }
}

/// What Newton did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct NewtonReport {
    /// Newton steps taken.
    pub steps: usize,
    /// Whether the step tolerance was reached.
    pub converged: bool,
    /// Energy `E` (negative log posterior + const) before the first step and after each.
    pub energy: Vec<f64>,
    /// Accepted step length α per step.
    pub alpha: Vec<f64>,
    /// Largest |α Δ| per step.
    pub max_step: Vec<f64>,
    /// Linear-solver iterations per step.
    pub solver_iterations: Vec<usize>,
    /// The linear solver of each step.
    pub solver: Option<SolverKind>,
    /// Whether every step's linear solve reached its forcing tolerance (relative residual).
    pub solver_converged: bool,
    /// Relative residual each step's linear solve ended at, and the tolerance it was given.
    pub solver_residuals: Vec<(f64, f64)>,
    /// Fine-grid stencil passes in all (solves and energy evaluations).
    pub stencil_passes: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// Field values held fixed just outside a window of whole rows: a Schwarz subdomain's Dirichlet
/// data (`crate::methods::static_map::schwarz`). `south` is the grid row just below the window's
/// first row, `north` the one just above its last; `None` where the window reaches the grid's
/// edge. With both `None` the window is the whole problem.
///
/// The fixed cells add the prior's pair terms across the window's edge,
/// `½ c Σ w_ij (x_i − f_j)²`: the window's energy is then the whole grid's with every cell outside
/// the window frozen, and its Hessian the principal submatrix of the whole grid's.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FixedRows {
    /// The row below the window's first row (`width` values).
    pub south: Option<Vec<f64>>,
    /// The row above the window's last row.
    pub north: Option<Vec<f64>>,
}

impl FixedRows {
    /// Each pair across the window's edge: `(cell in the window, fixed value, weight w_ij)`.
    fn pairs<'a>(
        &'a self,
        width: usize,
        height: usize,
        w_diag: f64,
    ) -> impl Iterator<Item = (usize, f64, f64)> + 'a {
        let rows = [(&self.south, 0), (&self.north, height.saturating_sub(1))];
        rows.into_iter()
            .filter_map(|(f, k)| f.as_ref().map(|f| (f, k)))
            .flat_map(move |(f, k)| {
                (0..width).flat_map(move |c| {
                    let i = k * width + c;
                    let orth = std::iter::once((i, f[c], 1.0));
                    let left = (c > 0 && w_diag != 0.0).then(|| (i, f[c - 1], w_diag));
                    let right = (c + 1 < width && w_diag != 0.0).then(|| (i, f[c + 1], w_diag));
                    orth.chain(left).chain(right)
                })
            })
    }

    fn is_empty(&self) -> bool {
        self.south.is_none() && self.north.is_none()
    }

    /// `½ c Σ w (x_i − f_j)²` over the pairs across the edge.
    fn energy(&self, width: u32, height: u32, prior: &MrfPrior, x: &[f64]) -> f64 {
        let s: f64 = self
            .pairs(width as usize, height as usize, prior.w_diag)
            .map(|(i, f, w)| w * (x[i] - f).powi(2))
            .sum();
        0.5 * prior.coupling * s
    }

    /// Add the pairs' curvature to `sys.d` and their gradient to `sys.b = −∇E` at `x`.
    fn add_to(&self, sys: &mut GridSystem, x: &[f64]) {
        let (w, h, wd, c) = (
            sys.width as usize,
            sys.height as usize,
            sys.w_diag,
            sys.coupling,
        );
        for (i, f, wij) in self.pairs(w, h, wd) {
            sys.d[i] += c * wij;
            sys.b[i] -= c * wij * (x[i] - f);
        }
    }
}

/// `½ c·xᵀ L_w x = β Σ_pairs w_ij (x_i − x_j)²` over the 8- (or 4-, `w_diag = 0`) neighbourhood.
pub fn prior_quadratic(width: u32, height: u32, prior: &MrfPrior, x: &[f64]) -> f64 {
    let (w, h) = (width as usize, height as usize);
    let half_c = 0.5 * prior.coupling;
    let rows = (0..h).into_par_iter().map(|k| {
        let row = &x[k * w..(k + 1) * w];
        let mut s = 0.0;
        for c in 0..w.saturating_sub(1) {
            s += (row[c] - row[c + 1]).powi(2);
        }
        if k + 1 < h {
            let up = &x[(k + 1) * w..(k + 2) * w];
            for c in 0..w {
                s += (row[c] - up[c]).powi(2);
                if prior.w_diag != 0.0 {
                    if c + 1 < w {
                        s += prior.w_diag * (row[c] - up[c + 1]).powi(2);
                    }
                    if c > 0 {
                        s += prior.w_diag * (row[c] - up[c - 1]).powi(2);
                    }
                }
            }
        }
        half_c * s
    });
    ordered_sum(rows, ROWS)
}

/// The posterior energy `E(x)` (module docs).
pub fn energy(counts: &BeamCounts, model: &MrfModel, x: &[f64]) -> f64 {
    energy_fixed(counts, model, x, &FixedRows::default())
}

/// [`energy`] of a window whose outside is held at `fixed`.
pub fn energy_fixed(counts: &BeamCounts, model: &MrfModel, x: &[f64], fixed: &FixedRows) -> f64 {
    let g = &counts.geometry;
    let (prior, rates) = (&model.prior, &model.rates);
    let cells = counts
        .hits
        .par_iter()
        .zip(&counts.misses)
        .zip(x)
        .map(|((&h, &m), &x)| {
            let d = if h + m > 0.0 {
                rates.neg_log_lik(h, m, x)
            } else {
                0.0
            };
            d + 0.5 * prior.lambda * (x - prior.mu0).powi(2)
        });
    let data = ordered_sum(cells, CHUNK);
    let edge = if fixed.is_empty() {
        0.0
    } else {
        fixed.energy(g.width, g.height, prior, x)
    };
    data + prior_quadratic(g.width, g.height, prior, x) + edge
}

/// The Hessian `H(x)` as a grid system with right-hand side `−∇E(x)` (the Newton system); with
/// sensor rates the data curvature is the Fisher information (module docs of `beam_model`).
pub fn newton_system(counts: &BeamCounts, model: &MrfModel, x: &[f64]) -> GridSystem {
    newton_system_fixed(counts, model, x, &FixedRows::default())
}

/// [`newton_system`] of a window whose outside is held at `fixed`.
pub fn newton_system_fixed(
    counts: &BeamCounts,
    model: &MrfModel,
    x: &[f64],
    fixed: &FixedRows,
) -> GridSystem {
    let g = &counts.geometry;
    let (prior, rates) = (&model.prior, &model.rates);
    let (d, gdata): (Vec<f64>, Vec<f64>) = counts
        .hits
        .par_iter()
        .zip(&counts.misses)
        .zip(x)
        .map(|((&h, &m), &x)| {
            let (gr, cu) = rates.derivs(h, m, x);
            (cu + prior.lambda, gr + prior.lambda * (x - prior.mu0))
        })
        .unzip();
    let mut sys = GridSystem {
        width: g.width,
        height: g.height,
        coupling: prior.coupling,
        w_diag: prior.w_diag,
        d,
        b: vec![0.0; x.len()],
    };
    // b = −(g_data + c L x): L x through the stencil kernel with d = 0.
    let lx = laplacian(&sys, x);
    sys.b
        .par_iter_mut()
        .zip(&gdata)
        .zip(&lx)
        .for_each(|((b, gd), l)| *b = -(gd + l));
    if !fixed.is_empty() {
        fixed.add_to(&mut sys, x);
    }
    sys
}

/// `c·L_w x` of `sys`'s stencil.
fn laplacian(sys: &GridSystem, x: &[f64]) -> Vec<f64> {
    let w = sys.width as usize;
    let n = sys.len();
    let mut xh = vec![0.0; n + 2 * w];
    xh[w..w + n].copy_from_slice(x);
    let zeros = vec![0.0; n];
    let mut q = vec![0.0; n];
    kernels_ref::mrf_apply(&sys.params(0, 1.0), &zeros, &xh, &mut q);
    q
}

/// Forcing term of the inexact Newton solve at gradient norm `g` (first step's `g0`): loose while
/// far from the mode, down to `tol` near it (superlinear convergence, Eisenstat–Walker style).
fn forcing(g: f64, g0: f64, tol: f64) -> f64 {
    (g / g0.max(f64::MIN_POSITIVE)).sqrt().clamp(tol, 1e-2)
}

/// The default starting point: per observed cell the log odds of `(h + ½)/(n + 1)` (the
/// Jeffreys-smoothed beam-end frequency, clamped to ±8), μ₀ where nothing was seen.
pub fn initial_guess(counts: &BeamCounts, prior: &MrfPrior) -> Vec<f64> {
    // (The rates only rescale the frequency; Newton corrects the start.)
    counts
        .hits
        .par_iter()
        .zip(&counts.misses)
        .map(|(&h, &m)| {
            if h + m > 0.0 {
                let p = (h + 0.5) / (h + m + 1.0);
                (p / (1.0 - p)).ln().clamp(-8.0, 8.0)
            } else {
                prior.mu0
            }
        })
        .collect()
}

/// Damped Newton to the posterior mode from `x0` (default [`initial_guess`]) on `backend`.
/// Returns the mode and the report; the log posterior never decreases from step to step.
pub fn newton_mrf(
    counts: &BeamCounts,
    model: &MrfModel,
    x0: Option<&[f64]>,
    opts: &NewtonOptions,
    backend: Backend,
    max_tile_cells: Option<u64>,
) -> Result<(Vec<f64>, NewtonReport)> {
    newton_mrf_fixed(
        counts,
        model,
        x0,
        opts,
        backend,
        max_tile_cells,
        &FixedRows::default(),
    )
}

/// [`newton_mrf`] on a window whose outside is held at `fixed` (a Schwarz subdomain solve).
pub fn newton_mrf_fixed(
    counts: &BeamCounts,
    model: &MrfModel,
    x0: Option<&[f64]>,
    opts: &NewtonOptions,
    backend: Backend,
    max_tile_cells: Option<u64>,
    fixed: &FixedRows,
) -> Result<(Vec<f64>, NewtonReport)> {
    let t = Instant::now();
    let mut x = x0.map_or_else(|| initial_guess(counts, &model.prior), <[f64]>::to_vec);
    let mut e = energy_fixed(counts, model, &x, fixed);
    let mut rep = NewtonReport {
        energy: vec![e],
        solver_converged: true,
        ..NewtonReport::default()
    };
    let mut g0 = None;
    for _ in 0..opts.max_steps {
        let sys = newton_system_fixed(counts, model, &x, fixed);
        let gnorm = norm_sq(&sys.b).sqrt();
        let g0v = *g0.get_or_insert(gnorm);
        if gnorm == 0.0 {
            rep.converged = true;
            break;
        }
        let step_opts = SolveOptions {
            tol: forcing(gnorm, g0v, opts.solve.tol),
            ..opts.solve
        };
        let (dx, srep) = solver::solve_on(backend, &sys, None, &step_opts, max_tile_cells)?;
        rep.solver_iterations.push(srep.iterations);
        rep.solver = Some(srep.kind);
        rep.solver_converged &= srep.converged;
        rep.solver_residuals
            .push((srep.rel_residual, step_opts.tol));
        rep.stencil_passes += srep.stencil_passes + 1;
        // Directional derivative ∇E·Δ = −b·Δ (< 0 for any CG iterate of an SPD system from 0).
        let slope = -dot(&sys.b, &dx);
        let mut alpha = 1.0;
        let mut accepted = None;
        for _ in 0..40 {
            let trial: Vec<f64> = x.par_iter().zip(&dx).map(|(x, d)| x + alpha * d).collect();
            let et = energy_fixed(counts, model, &trial, fixed);
            rep.stencil_passes += 1;
            if et <= e + 1e-4 * alpha * slope.min(0.0) && et.is_finite() {
                accepted = Some((trial, et));
                break;
            }
            alpha *= 0.5;
        }
        let Some((trial, et)) = accepted else {
            // No decrease along Δ even at α = 2⁻⁴⁰: the mode within rounding.
            rep.converged = true;
            break;
        };
        let moved = dx
            .par_iter()
            .map(|d| (alpha * d).abs())
            .reduce(|| 0.0, f64::max);
        x = trial;
        e = et;
        rep.steps += 1;
        rep.energy.push(e);
        rep.alpha.push(alpha);
        rep.max_step.push(moved);
        if moved < opts.step_tol {
            rep.converged = true;
            break;
        }
    }
    rep.seconds = t.elapsed().as_secs_f64();
    Ok((x, rep))
}

/// The Laplace posterior precision at `x` (the Newton system's matrix; its `b` is unused).
pub fn precision_at(counts: &BeamCounts, model: &MrfModel, x: &[f64]) -> GridSystem {
    precision_at_fixed(counts, model, x, &FixedRows::default())
}

/// [`precision_at`] of a window whose outside is held at `fixed`: the principal submatrix of the
/// whole grid's precision.
pub fn precision_at_fixed(
    counts: &BeamCounts,
    model: &MrfModel,
    x: &[f64],
    fixed: &FixedRows,
) -> GridSystem {
    let mut sys = newton_system_fixed(counts, model, x, fixed);
    sys.b.iter_mut().for_each(|b| *b = 0.0);
    sys
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::grid::GridGeometry;
    use kernels_ref::rng::SplitMix64;

    pub(crate) fn random_counts(w: u32, h: u32, seed: u64) -> BeamCounts {
        let g = GridGeometry::new(0.0, 0.0, 0.05, w, h).unwrap();
        let mut rng = SplitMix64::new(seed);
        let mut c = BeamCounts {
            geometry: g,
            hits: vec![0.0; g.len()],
            misses: vec![0.0; g.len()],
        };
        for i in 0..g.len() {
            let u = rng.uniform();
            if u < 0.3 {
                continue; // unobserved
            }
            let n = (rng.uniform() * 60.0).floor();
            let p = if u < 0.4 { 0.8 } else { 0.02 };
            let hits = (0..n as usize).filter(|_| rng.uniform() < p).count() as f64;
            c.hits[i] = hits;
            c.misses[i] = n - hits + if rng.uniform() < 0.1 { 0.5 } else { 0.0 };
        }
        c
    }

    #[test]
    fn gradient_of_the_energy_matches_finite_differences() {
        let c = random_counts(9, 7, 3);
        for rates in [
            SensorRates::default(),
            SensorRates {
                false_hit: 0.01,
                missed_hit: 0.2,
            },
        ] {
            let model = MrfModel {
                prior: MrfPrior {
                    coupling: 0.6,
                    w_diag: 1.0,
                    lambda: 1e-2,
                    mu0: -1.0,
                },
                rates,
            };
            let mut rng = SplitMix64::new(9);
            let x: Vec<f64> = (0..c.geometry.len())
                .map(|_| rng.range(-5.0, 3.0))
                .collect();
            let sys = newton_system(&c, &model, &x);
            for i in [0, 5, 31, 62] {
                let e = 1e-6;
                let mut xp = x.clone();
                xp[i] += e;
                let mut xm = x.clone();
                xm[i] -= e;
                let fd = (energy(&c, &model, &xp) - energy(&c, &model, &xm)) / (2.0 * e);
                assert!(
                    (fd + sys.b[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "{rates:?} cell {i}: −b {} vs finite difference {fd}",
                    -sys.b[i]
                );
            }
        }
    }

    #[test]
    fn newton_never_raises_the_energy_and_reaches_the_mode() {
        for (w, h, seed, rates) in [
            (1, 1, 1, SensorRates::default()),
            (13, 11, 2, SensorRates::default()),
            (40, 23, 3, SensorRates::default()),
            (
                29,
                17,
                4,
                SensorRates {
                    false_hit: 0.005,
                    missed_hit: 0.1,
                },
            ),
        ] {
            let c = random_counts(w, h, seed);
            let model = MrfModel {
                prior: MrfPrior {
                    coupling: 0.6,
                    w_diag: 1.0,
                    lambda: 1e-3,
                    mu0: -2.0,
                },
                rates,
            };
            // From the default start and from a bad one.
            for x0 in [None, Some(vec![9.0; c.geometry.len()])] {
                let (x, rep) = newton_mrf(
                    &c,
                    &model,
                    x0.as_deref(),
                    &NewtonOptions::default(),
                    Backend::Cpu,
                    None,
                )
                .unwrap();
                assert!(rep.converged, "{w}x{h}: {rep:?}");
                assert!(
                    rep.energy.windows(2).all(|e| e[1] <= e[0]),
                    "{w}x{h}: energy rose: {:?}",
                    rep.energy
                );
                // At the mode the gradient vanishes.
                let g = newton_system(&c, &model, &x);
                let gmax = g.b.iter().map(|v| v.abs()).fold(0.0, f64::max);
                assert!(gmax < 1e-4, "{w}x{h}: gradient {gmax} at the mode");
            }
        }
    }
}
