//! Hyperparameters fitted from the log itself (`--fit auto`, the default of the calibrated
//! methods; docs/methods.md B.3b): every [`crate::evidence::FIT_EVERY`]-th scan the map is built
//! from is set aside ([`crate::evidence::FitPart`]), candidate maps are made from the rest, and
//! each is scored by the log likelihood of the set-aside scans' beams
//! ([`super::beam_model::heldout_log_lik`], per beam-cell incidence). The best candidate's values
//! make the map, from all scans.
//!
//! Why held-out likelihood and not the Laplace marginal likelihood: it needs nothing but maps the
//! method already makes, it scores exactly what the final map is used for (predicting beams it was
//! not built from), and it covers the registration spread, which changes the data rather than the
//! prior. The search, per method:
//! * `mrf-predict`, `mrf-filter`: β on a log scale (a coarse grid of half-decades, then golden-
//!   section search on the bracket of the best to a factor [`BETA_TOL`]) at σ_reg = 0; for
//!   `mrf-filter` then its prior strength λ on [`LAMBDA_GRID`] and β again around its value; then the
//!   registration spread σ_reg ∈ [`REG_SIGMA_CELLS`] cells at that β, in increasing order until one
//!   scores worse than the best so far; when a spread wins, β is
//!   searched again around its value. Values the user gave are not searched.
//! * Each candidate's map is the full Newton MAP with the Laplace predictive probability (variance
//!   windows of radius [`FIT_VARIANCE_RADIUS`]), warm-started from the previous candidate's mode.
//! * Grids above [`FIT_MAX_CELLS`] are fitted on the window of that size holding the most
//!   validation beams (a summed-area search), so a fit costs about as much on a campus as on a
//!   building; the report names the window.

use std::time::Instant;

use rayon::prelude::*;

use super::beam_model::{BeamCounts, heldout_log_lik, predictive};
use super::grf::{GrfConfig, GrfReport};
use super::grf_laplace;
use super::laplace::{NewtonOptions, newton_mrf, precision_at};
use super::mrf::{MrfConfig, posterior_variance};
use crate::error::{Error, Result};
use crate::evidence::{Backend, Counts};
use crate::grid::GridGeometry;

/// The counts of a fit's training and validation scans ([`crate::evidence::FitPart`]); `counts`
/// of a run is their sum.
#[derive(Debug, Clone)]
pub struct FitSplit {
    /// Counts of the training part.
    pub train: Counts,
    /// Counts of the validation part.
    pub valid: Counts,
}

/// The coarse β grid of the first search (log-spaced half-decades).
pub const BETA_GRID: [f64; 7] = [0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0];

/// Golden-section search on log β stops when the bracket is within this factor.
pub const BETA_TOL: f64 = 1.25;

/// `mrf-filter`'s singleton precisions λ tried (its default 1/σ² = 1 at the grid's end): the
/// smaller, the farther the filter reaches (correlation length `sqrt(6β/λ)` cells).
pub const LAMBDA_GRID: [f64; 5] = [0.01, 0.03, 0.1, 0.3, 1.0];

/// Registration spreads tried, in cells (0 is the first search's).
pub const REG_SIGMA_CELLS: [f64; 3] = [0.35, 0.7, 1.0];

/// Variance window radius of the candidate maps (the final map uses the default radius 8: at 4
/// the windowed variance is within a median 0.4 % on observed cells, see `solver::variance`).
pub const FIT_VARIANCE_RADIUS: usize = 4;

/// Largest grid fitted whole; larger ones are fitted on their busiest window of this size.
pub const FIT_MAX_CELLS: usize = 1 << 20;

/// The same for `grf`, whose candidates cost a few GP regressions each.
pub const FIT_MAX_CELLS_GRF: usize = 1 << 17;

/// Multiples of the moment rule's `s_f²` tried by the GRF search (1 is the first candidates').
pub const SF2_SCALES: [f64; 3] = [0.5, 2.0, 4.0];

/// GRF length-scales tried (support radius of the compact kernels; ℓ of SE/OU), in cells.
pub const ELL_CELLS: [f64; 3] = [3.0, 4.5, 6.0];

pub use super::fit_report::{FitPoint, FitReport};

/// The fit's data: training counts and validation counts, cut to the fitted window.
pub(crate) struct FitData {
    pub(crate) train: Counts,
    pub(crate) valid: BeamCounts,
    pub(crate) window: Option<[u32; 4]>,
}

impl FitData {
    pub(crate) fn new(split: &FitSplit, max_cells: usize) -> Result<FitData> {
        let g = split.train.geometry;
        if split.valid.geometry != g {
            return Err(Error::Param("fit parts on different grids".into()));
        }
        let window = busiest_window(&split.valid, max_cells);
        let (train, valid) = match window {
            None => (split.train.clone(), split.valid.clone()),
            Some(w) => (crop(&split.train, w)?, crop(&split.valid, w)?),
        };
        if valid.hits.iter().chain(&valid.misses).all(|&v| v == 0) {
            return Err(Error::Param(
                "--fit auto: the validation scans (every 10th of the map's scans) saw nothing on \
                 the grid; give the parameters and --fit off"
                    .into(),
            ));
        }
        Ok(FitData {
            train,
            valid: BeamCounts::from_counts(&valid),
            window,
        })
    }
}

/// Fit the calibrated MRF method's β (and λ for mrf-filter) and registration spread (module
/// docs; the sensor rates are not fitted).
/// Returns the configuration with the chosen values and the search report.
pub fn fit_mrf(
    split: &FitSplit,
    cfg: &MrfConfig,
    backend: Backend,
    max_tile_cells: Option<u64>,
) -> Result<(MrfConfig, FitReport)> {
    let t = Instant::now();
    let data = FitData::new(split, FIT_MAX_CELLS)?;
    let res = data.train.geometry.resolution;
    let beams0 = BeamCounts::from_counts(&data.train);
    let mut rep = FitReport {
        window: data.window,
        valid_incidences: data.valid.hits.iter().chain(&data.valid.misses).sum(),
        ..FitReport::default()
    };
    // Warm starts per registration spread (the data change with it).
    let mut warm: Vec<(f64, Vec<f64>)> = Vec::new();
    // The candidate count depends on the curve; the bar's length is the typical count (β grid,
    // ~5 golden steps, the spread's 2–3; λ's grid and golden steps and a β recheck for the
    // filter) and grows if a search takes more.
    let typical = BETA_GRID.len()
        + 5
        + 3
        + if cfg.fixed.lambda {
            0
        } else {
            LAMBDA_GRID.len() + 5 + 3
        };
    let bar = crate::progress::pass("fit", typical as u64, "candidates");
    let mut eval = |c: &MrfConfig, rep: &mut FitReport| -> Result<f64> {
        if let Some(p) = rep.curve.iter().find(|p| same(p, c)) {
            return Ok(p.heldout_log_lik);
        }
        let clock = Instant::now();
        let reg = c.reg_sigma;
        bar.set_message(format!(
            "fit, candidate {} (β {:.3}, λ {:.0e}, spread {:.3} m)",
            rep.curve.len() + 1,
            c.j,
            c.lambda,
            reg
        ));
        let beams = beams0.registered(reg / res);
        let x0 = warm.iter().find(|(r, _)| *r == reg).map(|(_, x)| x.clone());
        let opts = NewtonOptions {
            solve: c.solve,
            ..NewtonOptions::default()
        };
        let model = c.model();
        let (x, newton) = newton_mrf(
            &beams,
            &model,
            x0.as_deref(),
            &opts,
            backend,
            max_tile_cells,
        )?;
        let var = posterior_variance(&precision_at(&beams, &model, &x), FIT_VARIANCE_RADIUS)?;
        let p: Vec<f64> = x
            .par_iter()
            .zip(&var)
            .map(|(&m, &v)| c.rates.beam_probability(predictive(m, v)))
            .collect();
        let (ll, n) = heldout_log_lik(&data.valid, &p);
        let score = ll / n.max(1.0);
        match warm.iter_mut().find(|(r, _)| *r == reg) {
            Some(w) => w.1 = x,
            None => warm.push((reg, x)),
        }
        if bar.position() + 1 >= bar.length().unwrap_or(0) {
            bar.inc_length(1);
        }
        bar.inc(1);
        rep.curve.push(FitPoint {
            beta: c.j,
            reg_sigma: reg,
            lambda: c.lambda,
            rates: c.rates,
            ell: None,
            sf2: None,
            heldout_log_lik: score,
            newton_steps: newton.steps,
            seconds: clock.elapsed().as_secs_f64(),
        });
        Ok(score)
    };
    let mut c = *cfg;
    let search_beta = |c: &mut MrfConfig,
                       grid: &[f64],
                       rep: &mut FitReport,
                       eval: &mut dyn FnMut(&MrfConfig, &mut FitReport) -> Result<f64>|
     -> Result<()> {
        let base = *c;
        c.j = search_log(grid, |b| eval(&MrfConfig { j: b, ..base }, rep))?;
        Ok(())
    };
    if !cfg.fixed.beta {
        search_beta(&mut c, &BETA_GRID, &mut rep, &mut eval)?;
    }
    if !cfg.fixed.lambda {
        // mrf-filter: the strength of its singleton prior on a log grid, then β again around.
        let base = c;
        c.lambda = search_log(&LAMBDA_GRID, |l| {
            eval(&MrfConfig { lambda: l, ..base }, &mut rep)
        })?;
        if !cfg.fixed.beta {
            let around = [c.j / 3.0, c.j, c.j * 3.0];
            search_beta(&mut c, &around, &mut rep, &mut eval)?;
        }
    }
    if !cfg.fixed.reg_sigma {
        let mut best = (c.reg_sigma, eval(&c, &mut rep)?);
        // Increasing spreads until one scores worse than the best so far.
        for s in REG_SIGMA_CELLS {
            let v = eval(
                &MrfConfig {
                    reg_sigma: s * res,
                    ..c
                },
                &mut rep,
            )?;
            if v > best.1 {
                best = (s * res, v);
            } else {
                break;
            }
        }
        c.reg_sigma = best.0;
        if c.reg_sigma > 0.0 && !cfg.fixed.beta {
            let around = [c.j / 3.0, c.j, c.j * 3.0];
            search_beta(&mut c, &around, &mut rep, &mut eval)?;
        }
    }
    rep.best = rep.curve.iter().position(|p| same(p, &c)).unwrap_or(0);
    rep.seconds = t.elapsed().as_secs_f64();
    Ok((c, rep))
}

/// Whether a curve point is the candidate `c`.
fn same(p: &FitPoint, c: &MrfConfig) -> bool {
    p.beta == c.j && p.reg_sigma == c.reg_sigma && p.rates == c.rates && p.lambda == c.lambda
}

/// Fit the calibrated `grf`'s ℓ, `s_f²` and registration spread (module docs): ℓ over
/// [`ELL_CELLS`] at the moment rule's `s_f²` (`grf_laplace::prior_moments`), then `s_f²` over
/// [`SF2_SCALES`] times the rule at that ℓ, then the spread in increasing steps until one scores
/// worse. Candidates run on the busiest window of at most [`FIT_MAX_CELLS_GRF`] cells, each
/// warm-started from the previous candidate's mode.
pub fn fit_grf(
    split: &FitSplit,
    cfg: &GrfConfig,
    backend: Backend,
) -> Result<(GrfConfig, FitReport)> {
    let t = Instant::now();
    let data = FitData::new(split, FIT_MAX_CELLS_GRF)?;
    let res = data.train.geometry.resolution;
    let beams0 = BeamCounts::from_counts(&data.train);
    let mut rep = FitReport {
        window: data.window,
        valid_incidences: data.valid.hits.iter().chain(&data.valid.misses).sum(),
        ..FitReport::default()
    };
    let mut warm: Option<(f64, Vec<f64>)> = None;
    let mut eval = |cand: GrfConfig, rep: &mut FitReport| -> Result<f64> {
        let clock = Instant::now();
        let beams = beams0.registered(cand.reg_sigma / res);
        let s = grf_laplace::setup(&beams, &cand, backend);
        let mut grep = GrfReport::default();
        let x0 = warm
            .as_ref()
            .filter(|(r, _)| *r == cand.reg_sigma)
            .map(|(_, x)| x.clone());
        let what = format!(
            "grf fit, candidate {} (ℓ {:.2} m, s_f² {:.2}, spread {:.3} m)",
            rep.curve.len() + 1,
            s.params.ell as f64 * res,
            s.params.sf2,
            cand.reg_sigma
        );
        let mode = grf_laplace::newton_grf(&beams, &s, x0.as_deref(), &mut grep, &what)?;
        let p: Vec<f64> = mode
            .mean
            .par_iter()
            .zip(&mode.var)
            .map(|(&m, &v)| cand.rates.beam_probability(predictive(m, v)))
            .collect();
        let (ll, n) = heldout_log_lik(&data.valid, &p);
        let score = ll / n.max(1.0);
        rep.curve.push(FitPoint {
            beta: 0.0,
            reg_sigma: cand.reg_sigma,
            lambda: 0.0,
            rates: cand.rates,
            ell: Some(s.params.ell as f64 * res),
            sf2: Some(s.params.sf2 as f64),
            heldout_log_lik: score,
            newton_steps: mode.report.steps,
            seconds: clock.elapsed().as_secs_f64(),
        });
        warm = Some((cand.reg_sigma, mode.mean));
        Ok(score)
    };
    let mut c = *cfg;
    // s_f² starts at the moment rule of the training data (grf_laplace::prior_moments).
    let rule_sf2 = super::beam_model::prior_moments(&beams0, grf_laplace::N_MIN).1;
    if !cfg.fixed.sf2 {
        c.sf2 = Some(rule_sf2);
    }
    let mut best = (c, f64::NEG_INFINITY);
    // ℓ first (it changes the local maps' reach), then s_f² around the rule, at that ℓ.
    let ells: Vec<Option<f64>> = if cfg.fixed.ell {
        vec![c.ell]
    } else {
        ELL_CELLS.iter().map(|l| Some(l * res)).collect()
    };
    for ell in ells {
        let cand = GrfConfig { ell, ..c };
        let v = eval(cand, &mut rep)?;
        if v > best.1 {
            best = (cand, v);
        }
    }
    c = best.0;
    if !cfg.fixed.sf2 {
        for k in SF2_SCALES {
            let cand = GrfConfig {
                sf2: Some(rule_sf2 * k),
                ..c
            };
            let v = eval(cand, &mut rep)?;
            if v > best.1 {
                best = (cand, v);
            }
        }
        c = best.0;
    }
    if !cfg.fixed.reg_sigma {
        // Increasing spreads until one scores worse than the best so far.
        for s in REG_SIGMA_CELLS {
            let cand = GrfConfig {
                reg_sigma: s * res,
                ..c
            };
            let v = eval(cand, &mut rep)?;
            if v > best.1 {
                best = (cand, v);
            } else {
                break;
            }
        }
        c = best.0;
    }
    rep.best = rep
        .curve
        .iter()
        .position(|p| p.heldout_log_lik == best.1)
        .unwrap_or(0);
    rep.seconds = t.elapsed().as_secs_f64();
    Ok((c, rep))
}

/// Maximise `f` over a positive scalar on a log scale: evaluate the (increasing) `grid`, then
/// golden-section search on the bracket around the best grid point until within [`BETA_TOL`].
/// A best point at the grid's end is taken as it is (the bracket is one-sided there).
pub(crate) fn search_log(grid: &[f64], mut f: impl FnMut(f64) -> Result<f64>) -> Result<f64> {
    let mut vals = Vec::with_capacity(grid.len());
    for &g in grid {
        vals.push(f(g)?);
    }
    let ib = (0..grid.len())
        .max_by(|&a, &b| vals[a].total_cmp(&vals[b]))
        .expect("non-empty grid");
    if ib == 0 || ib + 1 == grid.len() {
        return Ok(grid[ib]);
    }
    let (mut a, mut b) = (grid[ib - 1].ln(), grid[ib + 1].ln());
    let (mut best, mut best_v) = (grid[ib].ln(), vals[ib]);
    let phi = (5f64.sqrt() - 1.0) / 2.0;
    let mut c = b - phi * (b - a);
    let mut d = a + phi * (b - a);
    let mut fc = f(c.exp())?;
    let mut fd = f(d.exp())?;
    while (b - a) > BETA_TOL.ln() {
        if fc > fd {
            b = d;
            d = c;
            fd = fc;
            c = b - phi * (b - a);
            fc = f(c.exp())?;
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + phi * (b - a);
            fd = f(d.exp())?;
        }
        for (x, v) in [(c, fc), (d, fd)] {
            if v > best_v {
                best = x;
                best_v = v;
            }
        }
    }
    Ok(best.exp())
}

/// The window of at most `max_cells` cells (the grid's aspect, clipped to it) holding the most
/// validation beam incidences; `None` when the whole grid fits.
fn busiest_window(valid: &Counts, max_cells: usize) -> Option<[u32; 4]> {
    let g = valid.geometry;
    if g.len() <= max_cells {
        return None;
    }
    let scale = (max_cells as f64 / g.len() as f64).sqrt();
    let ww = ((g.width as f64 * scale).floor() as u32).clamp(1, g.width);
    let wh = ((max_cells as u32 / ww).max(1)).min(g.height);
    // Summed-area table of incidences.
    let (w, h) = (g.width as usize, g.height as usize);
    let mut sat = vec![0u64; (w + 1) * (h + 1)];
    for k in 0..h {
        let mut row = 0u64;
        for c in 0..w {
            let i = k * w + c;
            row += valid.hits[i] as u64 + valid.misses[i] as u64;
            sat[(k + 1) * (w + 1) + c + 1] = sat[k * (w + 1) + c + 1] + row;
        }
    }
    let sum = |c0: usize, k0: usize| {
        let (c1, k1) = (c0 + ww as usize, k0 + wh as usize);
        sat[k1 * (w + 1) + c1] + sat[k0 * (w + 1) + c0]
            - sat[k0 * (w + 1) + c1]
            - sat[k1 * (w + 1) + c0]
    };
    let step = 16usize;
    let mut best = (0usize, 0usize, 0u64);
    for k0 in (0..=h - wh as usize).step_by(step) {
        for c0 in (0..=w - ww as usize).step_by(step) {
            let s = sum(c0, k0);
            if s > best.2 {
                best = (c0, k0, s);
            }
        }
    }
    let (c0, k0) = (best.0 as u32, best.1 as u32);
    Some([c0, c0 + ww, k0, k0 + wh])
}

/// `counts` cut to the window `[c0, c1, k0, k1]`.
fn crop(counts: &Counts, [c0, c1, k0, k1]: [u32; 4]) -> Result<Counts> {
    let g = counts.geometry;
    let geometry = GridGeometry::new(
        g.origin_x + c0 as f64 * g.resolution,
        g.origin_y + k0 as f64 * g.resolution,
        g.resolution,
        c1 - c0,
        k1 - k0,
    )?;
    let pick = |v: &[u32]| -> Vec<u32> {
        (k0..k1)
            .flat_map(|k| {
                let a = (k * g.width + c0) as usize;
                v[a..a + (c1 - c0) as usize].iter().copied()
            })
            .collect()
    };
    Ok(Counts {
        geometry,
        hits: pick(&counts.hits),
        misses: pick(&counts.misses),
        weight: counts.weight,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_search_finds_the_maximum_of_a_unimodal_curve() {
        let peak: f64 = 0.17;
        let f = |b: f64| Ok(-(b.ln() - peak.ln()).powi(2));
        let b = search_log(&BETA_GRID, f).unwrap();
        assert!(
            (b / peak).max(peak / b) < BETA_TOL,
            "found {b}, peak {peak}"
        );
        // At the grid's edge: the edge.
        let b = search_log(&BETA_GRID, |b: f64| Ok(-b)).unwrap();
        assert_eq!(b, BETA_GRID[0]);
    }

    #[test]
    fn busiest_window_holds_the_data() {
        let g = GridGeometry::new(0.0, 0.0, 0.05, 300, 200).unwrap();
        let mut c = Counts {
            geometry: g,
            hits: vec![0; g.len()],
            misses: vec![0; g.len()],
            weight: 1.0,
        };
        for k in 150..190 {
            for cc in 230..280 {
                c.misses[g.index(cc, k)] = 3;
            }
        }
        let w = busiest_window(&c, 100 * 80).unwrap();
        assert!(w[1] - w[0] <= 300 && (w[1] - w[0]) * (w[3] - w[2]) <= 100 * 80);
        assert!(
            w[0] <= 230 && w[1] >= 270 && w[2] <= 150 && w[3] >= 180,
            "{w:?}"
        );
        assert_eq!(busiest_window(&c, g.len()), None);
        let cropped = crop(&c, w).unwrap();
        let total: u32 = cropped.misses.iter().sum();
        assert!(total >= 3 * 40 * 40, "most of the data inside: {total}");
    }
}
