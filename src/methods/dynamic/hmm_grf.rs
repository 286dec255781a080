//! `hmm-grf` (docs/methods.md §H, the thesis's Algorithm 6): the per-cell HMMs of `hmm`, with the
//! log-odds transition maps `u = logit(p01)`, `v = logit(p10)` regarded as two independent Gaussian
//! random fields, so that sparsely observed cells borrow from their neighbours and never-observed
//! cells are predicted from them. Step 1 fits the observed ("training") cells by `hmm`'s EM
//! ([`hmm::run_em`], either backend); step 2 is one GP regression per map on the local maps of the
//! static `grf` ([`grf::grf_field`]: the recursive update `kernels_ref::grf_update` on the CPU or
//! `crate::gpu::grf` on the GPU), whose posterior mean replaces the parameters of **every** cell
//! (test points are all core cells, training cells included) and whose posterior variance is
//! written as the layers [`U_VAR`] and [`V_VAR`] (variance of `u`, `v`, in log odds², not of p).
//!
//! This is §H.3's **two-stage** variant (plain per-cell ML-EM, then one GP smoothing with Gaussian
//! pseudo-observations), not the full MAP-EM that iterates Newton/GP steps inside EM: cheaper, and
//! exact only to the Laplace approximation of each cell's likelihood around its ML estimate.
//!
//! Choices where the spec is open:
//! * **Observation noise of a training cell** = the asymptotic variance of its EM estimate in log
//!   odds, from the Fisher information of the expected counts at the final parameters (one extra
//!   E-step pass, `kernels_ref::hmm_em::stats_gaps`, CPU/rayon): `σ²_u = 1/(N0·· p01·(1 − p01))` with
//!   `N0· = N00 + N01` the expected transitions out of state 0, `σ²_v = 1/(N1·· p10·(1 − p10))`
//!   with `N1·` ([`logit_noise`]), clamped to [`NOISE_RANGE`] — **with the Haldane–Anscombe ½
//!   correction** (`1/(N01 + ½) + 1/(N00 + ½)`), and the training value is the matching corrected
//!   log odds `ln((N01 + ½)/(N00 + ½))` ([`corrected_logit`]) rather than `logit(p01)` itself. Without
//!   it EM's boundary estimates (`p = EPS_P` for every static cell, `logit = −13.8`) have zero
//!   Fisher information: a wall seen 100 times would weigh nothing, and the ±13.8 values inflate
//!   `s_f²` to ~87 (measured; sparse-cell error then only drops 0.73 → 0.64, well-observed walls'
//!   `p10` worsens 0.30 → 0.50; with the correction 0.73 → 0.41 and 0.30 → 0.16, see the README).
//!   A cell whose expected count is below [`MIN_COUNT`] is no training point for that parameter
//!   (e.g. a cell never seen occupied has no information on `p10`). These are complete-data counts:
//!   they include the transitions inside the gaps between observations, so they overstate the
//!   information of sparsely observed cells (the observed-data information is smaller), which
//!   limits how far those cells are pulled towards their neighbours.
//! * Prior mean μ₀ = the mean of the map's training values (`u` and `v` separately), unless
//!   `prior_mean` states a probability (then `logit` of it for both); `logit(0.05)` (H.5) when a
//!   map has no training value at all. `s_f² = max(1, var)` of the training values as the static
//!   `grf` does (`grf::default_sf2`), unless set.
//! * Kernel, ℓ, tile and margin as the static `grf`'s defaults (Wendland, ℓ = 3 cells, margin 3ℓ,
//!   [`grf::auto_tile`]) unless set (`--kernel`, `--ell`, `--sf2`, `--grf-tile`, `--grf-margin`).
//! * The predicted `a = sigm(u)`, `b = sigm(v)` are clamped to `[EPS_P, 1 − EPS_P]` like EM's;
//!   observed cells keep EM's `ρ₁` and log-likelihood (at the ML parameters), unobserved cells get
//!   `ρ₁ = a/(a + b)` and stay flagged [`hmm_flag::UNOBSERVED`].

use std::time::Instant;

use kernels_ref::hmm_em::{EPS_P, code_at, stats_gaps};
use kernels_ref::types::{GrfParams, HmmCell, hmm_flag};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::evidence::Backend;
use crate::grid::{GridGeometry, RowBand};
use crate::methods::dynamic::hmm::{self, EmReport, HmmConfig};
use crate::methods::dynamic::sequence::Sequences;
use crate::methods::static_map::grf::{self, GrfConfig, GrfKernel, GrfReport};

/// Layer of the posterior variance of `u = logit(p01)` (log odds²).
pub const U_VAR: &str = "logit_p01_var";
/// Layer of the posterior variance of `v = logit(p10)` (log odds²).
pub const V_VAR: &str = "logit_p10_var";
/// Clamp of a training cell's observation noise σ² (log odds²).
pub const NOISE_RANGE: (f64, f64) = (1e-4, 1e4);
/// Expected transitions out of a state below which a cell is no training point for that state's
/// parameter.
pub const MIN_COUNT: f64 = 1e-3;

/// Parameters of the GRF prior of `hmm-grf`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct HmmGrfConfig {
    /// Covariance function.
    pub kernel: GrfKernel,
    /// Length-scale ℓ in metres (`None`: [`GrfKernel::default_ell_cells`] cells).
    pub ell: Option<f64>,
    /// Signal variance `s_f²` of both maps (`None`: max(1, var) of each map's training values).
    pub sf2: Option<f64>,
    /// Prior mean of both maps as a probability (`None`: each map's mean training value).
    pub prior_mean: Option<f64>,
    /// Core side of a local map, cells (`None`: [`grf::auto_tile`]).
    pub tile: Option<u32>,
    /// Margin factor `c` (`None`: the kernel's).
    pub margin_factor: Option<f64>,
}

impl Default for HmmGrfConfig {
    fn default() -> Self {
        HmmGrfConfig::from_grf(&GrfConfig::default())
    }
}

impl HmmGrfConfig {
    /// Kernel, ℓ, `s_f²`, tile and margin of a static `grf` configuration (its μ₀, σ², noise model
    /// and refinement do not apply).
    pub fn from_grf(g: &GrfConfig) -> Self {
        HmmGrfConfig {
            kernel: g.kernel,
            ell: g.ell,
            sf2: g.sf2,
            prior_mean: None,
            tile: g.tile,
            margin_factor: g.margin_factor,
        }
    }

    /// The static configuration with the same kernel, ℓ, tile and margin (for its helpers).
    fn grf(&self) -> GrfConfig {
        GrfConfig {
            kernel: self.kernel,
            ell: self.ell,
            sf2: self.sf2,
            tile: self.tile,
            margin_factor: self.margin_factor,
            ..GrfConfig::default()
        }
    }

    /// Reject parameters outside their domain.
    pub fn validate(&self) -> Result<()> {
        self.grf().validate()?;
        if self.prior_mean.is_some_and(|p| !(p > 0.0 && p < 1.0)) {
            return Err(Error::Param(format!(
                "the hmm-grf prior mean must be a probability in (0, 1), got {:?}",
                self.prior_mean
            )));
        }
        Ok(())
    }
}

/// The posterior variances of the two log-odds maps, per cell.
#[derive(Debug, Clone, Default)]
pub struct HmmGrfVariances {
    /// Variance of `u = logit(p01)`.
    pub u: Vec<f32>,
    /// Variance of `v = logit(p10)`.
    pub v: Vec<f32>,
}

/// The GP regression of one map.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct HmmGrfField {
    /// Training cells (observed, with an expected count ≥ [`MIN_COUNT`]).
    pub training: u64,
    /// Prior mean μ₀ (log odds).
    pub mu0: f64,
    /// Signal variance `s_f²`.
    pub sf2: f64,
    /// Median observation noise σ² of the training cells.
    pub noise_median: f64,
    /// Local maps, ℓ, margin, tile, work and kernel time.
    pub grf: GrfReport,
    /// Seconds of this map's regression.
    pub seconds: f64,
}

/// What `hmm-grf` did (`report.json` → `hmm_grf`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct HmmGrfReport {
    /// The map of `u = logit(p01)`.
    pub u: HmmGrfField,
    /// The map of `v = logit(p10)`.
    pub v: HmmGrfField,
    /// Seconds of step 1 (EM).
    pub em_s: f64,
    /// Seconds of the extra E-step pass for the expected counts.
    pub counts_s: f64,
    /// Seconds in all.
    pub seconds: f64,
    /// Step 1's report (also `report.json` → `em`).
    #[serde(skip)]
    pub em: EmReport,
}

fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The training value of an estimate `p` of a transition probability from `n` expected transitions
/// out of its state: the Haldane–Anscombe empirical log odds `ln((n01 + ½)/(n00 + ½))` with
/// `n01 = n·p` (at EM's fixed point, the expected switches) and `n00 = n − n01` — the log odds of
/// `p̃ = (n01 + ½)/(n + 1)`, the companion of [`logit_noise`]'s variance. Unlike `logit(p)` it stays
/// finite at the boundary: a cell that never switched in `n` trials gets `−ln(2n + 1)`, not
/// `logit(EPS_P) = −13.8`.
pub fn corrected_logit(n: f64, p: f64) -> f64 {
    let n01 = n * p.clamp(0.0, 1.0);
    ((n01 + 0.5) / (n - n01 + 0.5)).ln()
}

/// The observation noise of an estimate `p` of a transition probability in log odds, from `n`
/// expected transitions out of its state: `1/(n·p·(1 − p))`, the inverse Fisher information of
/// `logit(p)` for `n` Bernoulli trials (the asymptotic variance of the binomial MLE's log odds) —
/// evaluated with the Haldane–Anscombe continuity correction, `p̃ = (n·p + ½)/(n + 1)` on `n + 1`
/// trials, i.e. `1/(n01 + ½) + 1/(n00 + ½)` with `n01 = n·p` switches and `n00 = n − n01` stays,
/// and clamped to [`NOISE_RANGE`]; `None` (no information) when `n < MIN_COUNT`.
///
/// The correction only matters near the boundary, where it is needed: EM's estimate of a static
/// cell is `p = EPS_P`, where the uncorrected information `n·p·(1 − p)` vanishes and a cell seen
/// 100 times without switching would count as no information at all (measured on the simulated
/// scene with `logit(p)` values and uncorrected noise: the median training noise hits the 1e4
/// clamp, the walls' `p10` drifts to the prior mean and its error rises from 0.30 to 0.50).
pub fn logit_noise(n: f64, p: f64) -> Option<f64> {
    if n.is_nan() || n < MIN_COUNT {
        return None;
    }
    let n01 = n * p.clamp(0.0, 1.0);
    let s2 = 1.0 / (n01 + 0.5) + 1.0 / (n - n01 + 0.5);
    Some(s2.clamp(NOISE_RANGE.0, NOISE_RANGE.1))
}

/// Run `hmm-grf` on `seqs`: EM on the observed cells on `backend` (step 1), the expected counts at
/// the final parameters (CPU), then the GP posterior of both log-odds maps at every cell on
/// `backend` (step 2). Cells come back with every parameter set (unobserved ones predicted, still
/// flagged [`hmm_flag::UNOBSERVED`]), with the posterior variances. A banded run calls the three
/// stages itself: [`em_stage`] band by band, [`grf_stage`] on the whole grid, [`loglik_stage`]
/// band by band.
pub fn run_hmm_grf(
    seqs: &Sequences,
    hmm_cfg: &HmmConfig,
    cfg: &HmmGrfConfig,
    backend: Backend,
    progress: &indicatif::ProgressBar,
) -> Result<(Vec<HmmCell>, HmmGrfVariances, HmmGrfReport)> {
    cfg.validate()?;
    let clock = Instant::now();
    let mut em = em_stage(seqs, hmm_cfg, backend, progress)?;
    let (var, u, v) = grf_stage(&seqs.geometry, &mut em.cells, &em.counts, cfg, backend)?;
    loglik_stage(seqs, &mut em.cells);
    let rep = HmmGrfReport {
        u,
        v,
        em_s: em.em_s,
        counts_s: em.counts_s,
        seconds: clock.elapsed().as_secs_f64(),
        em: em.report,
    };
    Ok((em.cells, var, rep))
}

/// What step 1 leaves: EM's cells and, per observed cell, the expected transitions out of each
/// state at its final parameters.
pub struct EmStage {
    /// EM's cells.
    pub cells: Vec<HmmCell>,
    /// `[N0·, N1·]` per observed cell.
    pub counts: Vec<Option<[f64; 2]>>,
    /// EM's report.
    pub report: EmReport,
    /// Seconds of EM.
    pub em_s: f64,
    /// Seconds of the expected counts.
    pub counts_s: f64,
}

/// Step 1 on `seqs` (the whole grid or one band: cell by cell).
pub fn em_stage(
    seqs: &Sequences,
    hmm_cfg: &HmmConfig,
    backend: Backend,
    progress: &indicatif::ProgressBar,
) -> Result<EmStage> {
    let clock = Instant::now();
    let (cells, report) = hmm::run_em(seqs, hmm_cfg, backend, progress)?;
    let em_s = clock.elapsed().as_secs_f64();
    // Expected transition counts at EM's final parameters.
    let t = Instant::now();
    let counts: Vec<Option<[f64; 2]>> = cells
        .par_iter()
        .enumerate()
        .map(|(i, c)| {
            if c.flags & hmm_flag::UNOBSERVED != 0 {
                return None;
            }
            let st = stats_gaps(c.a as f64, c.b as f64, c.rho1 as f64, seqs.n_steps, |t| {
                code_at(&seqs.codes, seqs.words_per_step, i as u32, t)
            });
            Some([st.n[0][0] + st.n[0][1], st.n[1][0] + st.n[1][1]])
        })
        .collect();
    Ok(EmStage {
        cells,
        counts,
        report,
        em_s,
        counts_s: t.elapsed().as_secs_f64(),
    })
}

/// The training values of map `k` (0: `u = logit(p01)`, 1: `v = logit(p10)`) per cell: the
/// corrected log odds and its noise ([`corrected_logit`], [`logit_noise`]) of an observed cell
/// with enough expected transitions out of the state, `None` elsewhere.
pub fn training_data(
    cells: &[HmmCell],
    counts: &[Option<[f64; 2]>],
    k: usize,
) -> Vec<Option<(f64, f64)>> {
    cells
        .iter()
        .zip(counts)
        .map(|(c, n)| {
            let p = if k == 0 { c.a } else { c.b } as f64;
            let n = (*n)?[k];
            logit_noise(n, p).map(|s2| (corrected_logit(n, p), s2))
        })
        .collect()
}

/// Count, mean and sum of squared deviations of training values (Welford), so that a grid's
/// moments are those of its rows combined in order ([`Moments::merge`], Chan et al.): the same
/// bits whether one process holds every row or each tile job its own ([`row_moments`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Moments {
    /// Values.
    pub n: u64,
    /// Their mean.
    pub mean: f64,
    /// Their sum of squared deviations from the mean.
    pub m2: f64,
}

impl Moments {
    fn push(&mut self, x: f64) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
    }

    /// Add the values of `o` (which come after this one's).
    pub fn merge(&mut self, o: &Moments) {
        if o.n == 0 {
            return;
        }
        if self.n == 0 {
            *self = *o;
            return;
        }
        let n = self.n + o.n;
        let d = o.mean - self.mean;
        self.mean += d * (o.n as f64 / n as f64);
        self.m2 += o.m2 + d * d * (self.n as f64 * o.n as f64 / n as f64);
        self.n = n;
    }

    /// The moments of `rows`, combined in order.
    pub fn of_rows(rows: &[Moments]) -> Moments {
        let mut m = Moments::default();
        for r in rows {
            m.merge(r);
        }
        m
    }
}

/// The moments of the training values of each row of `data` (`width` cells a row).
pub fn row_moments(data: &[Option<(f64, f64)>], width: usize) -> Vec<Moments> {
    data.chunks(width.max(1))
        .map(|row| {
            let mut m = Moments::default();
            for (y, _) in row.iter().flatten() {
                m.push(*y);
            }
            m
        })
        .collect()
}

/// What fixes one map's GP regression, from the whole grid's training values (their moments).
#[derive(Debug, Clone, Copy)]
pub struct FieldPlan {
    /// Kernel, ℓ, `s_f²` and μ₀.
    pub params: GrfParams,
    /// Core side of a local map, cells.
    pub tile: u32,
    /// Margin, cells.
    pub margin: u32,
    /// Training cells of the whole grid.
    pub training: u64,
    /// μ₀ (log odds; `params` holds it in f32).
    pub mu0: f64,
    /// `s_f²` (`params` holds it in f32).
    pub sf2: f64,
}

impl FieldPlan {
    /// The plan of a map whose training values over the grid `g` have `moments`: μ₀ their mean
    /// unless `cfg.prior_mean` (logit(0.05) with no training value), `s_f²` `max(1, var)` unless
    /// given, the tile [`grf::auto_tile`] of the training share unless given.
    pub fn new(cfg: &HmmGrfConfig, g: &GridGeometry, moments: &Moments) -> FieldPlan {
        let gcfg = cfg.grf();
        let (ell, margin) = (
            gcfg.ell_cells(g.resolution),
            gcfg.margin_cells(g.resolution),
        );
        let n = moments.n;
        let mu0 = match (cfg.prior_mean, n) {
            (Some(p), _) => logit(p),
            (None, 0) => logit(0.05),
            (None, _) => moments.mean,
        };
        // `grf::default_sf2`'s population variance, from the moments.
        let var = if n == 0 { 0.0 } else { moments.m2 / n as f64 };
        let sf2 = cfg.sf2.unwrap_or(var.max(1.0));
        let tile = cfg
            .tile
            .unwrap_or_else(|| grf::auto_tile(n as f64 / g.len().max(1) as f64, margin, 1));
        FieldPlan {
            params: GrfParams {
                n_tiles: 0,
                kernel: cfg.kernel.code(),
                ell: ell as f32,
                sf2: sf2 as f32,
                mu0: mu0 as f32,
                ..GrfParams::default()
            },
            tile,
            margin,
            training: n,
            mu0,
            sf2,
        }
    }

    /// The report of this map's regression, given the median noise of its training values and
    /// the work.
    pub fn report(&self, noise_median: f64, grf: GrfReport, seconds: f64) -> HmmGrfField {
        HmmGrfField {
            training: self.training,
            mu0: self.mu0,
            sf2: self.sf2,
            noise_median,
            grf,
            seconds,
        }
    }
}

/// The rows [`grf_stage_rows`] needs the cells of to set those of `rows`: the union of both
/// plans' [`grf::field_window`].
pub fn stage_window(g: &GridGeometry, rows: RowBand, plans: &[FieldPlan; 2]) -> RowBand {
    plans.iter().fold(rows, |a, p| {
        let b = grf::field_window(g, rows, p.tile, p.margin);
        let (lo, hi) = (a.row0.min(b.row0), (a.row0 + a.rows).max(b.row0 + b.rows));
        RowBand {
            row0: lo,
            rows: hi - lo,
        }
    })
}

/// The median of `noise` (the element at `len / 2` of the sorted values; NaN if empty).
pub fn median(mut noise: Vec<f64>) -> f64 {
    noise.sort_by(f64::total_cmp);
    noise.get(noise.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Step 2 on the whole grid `g` (`cells` and `counts` of every cell, row 0 first): the GP
/// posterior of both maps sets every cell's `a`, `b` (and an unobserved cell's `ρ₁`).
pub fn grf_stage(
    g: &GridGeometry,
    cells: &mut [HmmCell],
    counts: &[Option<[f64; 2]>],
    cfg: &HmmGrfConfig,
    backend: Backend,
) -> Result<(HmmGrfVariances, HmmGrfField, HmmGrfField)> {
    cfg.validate()?;
    let field = |k: usize, cells: &[HmmCell]| -> Result<(Vec<f32>, Vec<f32>, HmmGrfField)> {
        let t = Instant::now();
        let data = training_data(cells, counts, k);
        let moments = Moments::of_rows(&row_moments(&data, g.width as usize));
        let plan = FieldPlan::new(cfg, g, &moments);
        let noise = median(data.iter().flatten().map(|d| d.1).collect());
        let (mean, var, rep) =
            grf::grf_field(g, &data, plan.params, plan.tile, plan.margin, backend)?;
        let f = plan.report(noise, rep, t.elapsed().as_secs_f64());
        Ok((mean, var, f))
    };
    let (mean_u, var_u, rep_u) = field(0, cells)?;
    let (mean_v, var_v, rep_v) = field(1, cells)?;
    set_parameters(cells, &mean_u, &mean_v);
    Ok((HmmGrfVariances { u: var_u, v: var_v }, rep_u, rep_v))
}

/// Step 2 on the rows `rows` of the whole grid `g` only (a tile job's band): `cells` and `counts`
/// are those of the rows `window` (at least [`grf::field_window`] of `rows` for both plans),
/// `plans` the two maps' [`FieldPlan`]s of the whole grid. Returns the cells of `rows` with their
/// parameters set, the variances there and the work of both maps' local maps that start in
/// `rows` ([`grf::grf_field_rows`]): each cell the same bits as [`grf_stage`] gives it.
pub fn grf_stage_rows(
    g: &GridGeometry,
    window: RowBand,
    cells: &[HmmCell],
    counts: &[Option<[f64; 2]>],
    rows: RowBand,
    plans: &[FieldPlan; 2],
    backend: Backend,
) -> Result<(Vec<HmmCell>, HmmGrfVariances, [GrfReport; 2])> {
    let w = g.width as usize;
    let mut out = Vec::new();
    for (k, plan) in plans.iter().enumerate() {
        let data = training_data(cells, counts, k);
        out.push(grf::grf_field_rows(
            g,
            &data,
            window,
            rows,
            plan.params,
            plan.tile,
            plan.margin,
            backend,
        )?);
    }
    let (mean_v, var_v, rep_v) = out.pop().expect("two maps");
    let (mean_u, var_u, rep_u) = out.pop().expect("two maps");
    let own =
        (rows.row0 - window.row0) as usize * w..(rows.row0 - window.row0 + rows.rows) as usize * w;
    let mut band = cells[own].to_vec();
    set_parameters(&mut band, &mean_u, &mean_v);
    Ok((band, HmmGrfVariances { u: var_u, v: var_v }, [rep_u, rep_v]))
}

/// The GP posterior means `mean_u`, `mean_v` (log odds) as the cells' parameters: `a`, `b`
/// clamped as EM's, and an unobserved cell's `ρ₁ = a/(a + b)`.
fn set_parameters(cells: &mut [HmmCell], mean_u: &[f32], mean_v: &[f32]) {
    let clamp = |x: f32| sigmoid(x as f64).clamp(EPS_P, 1.0 - EPS_P);
    for (i, c) in cells.iter_mut().enumerate() {
        let (a, b) = (clamp(mean_u[i]), clamp(mean_v[i]));
        c.a = a as f32;
        c.b = b as f32;
        if c.flags & hmm_flag::UNOBSERVED != 0 {
            c.rho1 = (a / (a + b)) as f32;
        }
    }
}

/// Step 3 on `seqs` (the whole grid or one band) and its `cells`: the chain's log-likelihood at
/// the parameters the GRF set. Model selection (`p_dynamic`) compares the chain the map reports,
/// not EM's.
pub fn loglik_stage(seqs: &Sequences, cells: &mut [HmmCell]) {
    cells.par_iter_mut().enumerate().for_each(|(i, c)| {
        if c.flags & hmm_flag::UNOBSERVED == 0 {
            let st = stats_gaps(c.a as f64, c.b as f64, c.rho1 as f64, seqs.n_steps, |t| {
                code_at(&seqs.codes, seqs.words_per_step, i as u32, t)
            });
            c.loglik = st.loglik as f32;
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use kernels_ref::rng::SplitMix64;

    /// Step 2 of a band of rows ([`grf_stage_rows`], what a tile job computes, from the rows its
    /// local maps train on) gives its cells the same bits as the whole grid's [`grf_stage`], on
    /// seeded random cells of a 41 × 53 grid (not a multiple of any tile side) cut into bands of
    /// 1, 7 and 19 rows; the bands' work adds up to the whole grid's.
    #[test]
    fn a_band_of_rows_gets_the_whole_grids_gp_step_bit_for_bit() {
        let g = GridGeometry::new(0.0, 0.0, 0.1, 41, 53).unwrap();
        let mut rng = SplitMix64::new(17);
        let n = g.len();
        let (mut cells, mut counts) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for _ in 0..n {
            let mut c = HmmCell::start(rng.uniform() as f32 * 0.3, rng.uniform() as f32 * 0.6);
            if rng.uniform() < 0.35 {
                c.flags |= hmm_flag::UNOBSERVED;
                counts.push(None);
            } else {
                counts.push(Some([rng.uniform() * 80.0, rng.uniform() * 20.0]));
            }
            cells.push(c);
        }
        let cfg = HmmGrfConfig::default();
        let mut whole = cells.clone();
        let (var, u, v) = grf_stage(&g, &mut whole, &counts, &cfg, Backend::Cpu).unwrap();
        let w = g.width as usize;
        let plans: [FieldPlan; 2] = std::array::from_fn(|k| {
            let data = training_data(&cells, &counts, k);
            FieldPlan::new(&cfg, &g, &Moments::of_rows(&row_moments(&data, w)))
        });
        assert_eq!((plans[0].mu0, plans[1].sf2), (u.mu0, v.sf2));
        for band_rows in [1u32, 7, 19] {
            let mut work = [0.0f64; 2];
            for row0 in (0..g.height).step_by(band_rows as usize) {
                let rows = RowBand {
                    row0,
                    rows: band_rows.min(g.height - row0),
                };
                let win = stage_window(&g, rows, &plans);
                let r = win.row0 as usize * w..(win.row0 + win.rows) as usize * w;
                let (band, bv, reps) = grf_stage_rows(
                    &g,
                    win,
                    &cells[r.clone()],
                    &counts[r],
                    rows,
                    &plans,
                    Backend::Cpu,
                )
                .unwrap();
                let own = row0 as usize * w..(row0 + rows.rows) as usize * w;
                for (i, (a, b)) in band.iter().zip(&whole[own.clone()]).enumerate() {
                    assert_eq!(
                        bytemuck::bytes_of(a),
                        bytemuck::bytes_of(b),
                        "band {rows:?} cell {i}"
                    );
                }
                assert!(
                    bv.u.iter()
                        .zip(&var.u[own.clone()])
                        .all(|(a, b)| a.to_bits() == b.to_bits())
                );
                assert!(
                    bv.v.iter()
                        .zip(&var.v[own])
                        .all(|(a, b)| a.to_bits() == b.to_bits())
                );
                work[0] += reps[0].element_updates;
                work[1] += reps[1].flops;
            }
            assert_eq!(
                work,
                [u.grf.element_updates, v.grf.flops],
                "{band_rows} rows a band"
            );
        }
        // The moments of rows combined in order match the two-pass ones.
        let data = training_data(&cells, &counts, 0);
        let ys: Vec<f64> = data.iter().flatten().map(|d| d.0).collect();
        let m = Moments::of_rows(&row_moments(&data, w));
        let mean = ys.iter().sum::<f64>() / ys.len() as f64;
        let var2 = ys.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / ys.len() as f64;
        assert_eq!(m.n, ys.len() as u64);
        assert!((m.mean - mean).abs() < 1e-12 && (m.m2 / m.n as f64 - var2).abs() < 1e-10);
    }

    /// The noise is the binomial MLE's variance in log odds: over many samples of `n` Bernoulli(p)
    /// trials, the empirical variance of `logit(k/n)` matches `logit_noise(n, p)`.
    #[test]
    fn logit_noise_is_the_variance_of_the_binomial_mle_in_log_odds() {
        let mut rng = SplitMix64::new(5);
        for (n, p) in [(400u32, 0.3), (1000, 0.05), (200, 0.5), (2000, 0.9)] {
            let draws: Vec<f64> = (0..4000)
                .map(|_| {
                    let k = (0..n).filter(|_| rng.uniform() < p).count() as f64;
                    logit(k / n as f64)
                })
                .collect();
            let m = draws.iter().sum::<f64>() / draws.len() as f64;
            let var = draws.iter().map(|x| (x - m).powi(2)).sum::<f64>() / draws.len() as f64;
            let want = logit_noise(n as f64, p).unwrap();
            assert!(
                (var / want - 1.0).abs() < 0.1,
                "n {n}, p {p}: empirical {var} vs Fisher {want}"
            );
            // The uncorrected 1/(n p (1 − p)) = 1/n01 + 1/n00, within the ½ corrections.
            let (n01, n00) = (n as f64 * p, n as f64 * (1.0 - p));
            let plain = 1.0 / (n01 * (1.0 - p));
            assert!((want / plain - 1.0).abs() < 0.02, "{want} vs {plain}");
            assert!((want - (1.0 / (n01 + 0.5) + 1.0 / (n00 + 0.5))).abs() < 1e-12);
        }
        // No transitions out of the state: no information; a cell that never switched in 100
        // trials has noise ≈ 2 (not ∞); huge counts clamp at the floor.
        assert_eq!(logit_noise(0.0, 0.3), None);
        assert_eq!(logit_noise(5e-4, 0.3), None);
        let never = logit_noise(100.0, 0.0).unwrap();
        assert!((never - (2.0 + 1.0 / 100.5)).abs() < 1e-12, "{never}");
        assert_eq!(logit_noise(1e9, 0.5), Some(NOISE_RANGE.0));
        // The matching value: the corrected log odds, finite at the boundary.
        assert!((corrected_logit(100.0, 0.0) + 201f64.ln()).abs() < 1e-12);
        assert!((corrected_logit(400.0, 0.3) - logit(120.5 / 401.0)).abs() < 1e-12);
    }
}
