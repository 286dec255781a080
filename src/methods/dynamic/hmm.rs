//! `hmm` (docs/methods.md §F, the thesis's Algorithm 4): every cell a 2-state Markov chain seen
//! through the sensor model, its transition probabilities fitted by Baum–Welch EM from the cell's
//! observation sequence (kernel `hmm_em`: CPU reference `kernels_ref::hmm_em`, WGSL
//! `shaders/hmm_em.wgsl`), then the derived maps of F.5 and the classes of F.7.
//!
//! Choices where the spec is open (also in the README):
//! * Emission: the step's hit and miss counts under the count emission ([`super::emission`],
//!   fitted to the log by default) instead of F.2's 2-symbol matrix.
//! * MAP-EM under a Beta prior on `p01` and on `p10`: `Beta(1.5, 9)` by default (mode 1/17 per
//!   step, 8.5 pseudo-steps: weak), so that a rate with no data — a wall's `p01` — rests at the
//!   prior's mode instead of drifting to `ε_p` or `1 − ε_p` (`--rate-prior ALPHA,BETA`).
//! * Start `a = b = 0.1`, `ρ = (0.5, 0.5)`; stop per cell when `|ΔlogL| ≤ 1e-6·|logL|` and
//!   `max(|Δa|, |Δb|) ≤ 1e-5`, or after 1000 iterations. F.4's `1e-8`/`1e-6` are below what the GPU's
//!   f32 log-likelihood resolves (≈ 6e-8 relative), and the same rule must hold on both backends.
//! * Unobserved cells (no observation at all) are not estimated: their parameter layers are NaN and
//!   their class is `unobserved`.
//! * Classification by model selection, not by F.7's duration threshold: the `p_dynamic` layer
//!   ([`p_dynamic`]) is the posterior probability of the 2-state chain against a static model (one
//!   state for all steps, same emission) by BIC, prior odds 1; `class` is dynamic where
//!   `p_dynamic > 0.5`, else the static model's likelier state. `expected_duration` stays, for
//!   what it measures, and classes the cells a spatial prior predicted without data (F.7's rule,
//!   `D_th = max(10, ζ/5)`), where no model can be selected (`p_dynamic` is NaN there).

use kernels_ref::types::{HmmCell, HmmParams, hmm_flag};

use crate::error::{Error, Result};
use crate::evidence::Backend;
use crate::grid::LayerSet;
use crate::methods::dynamic::sequence::Sequences;

/// Class codes of the `class` layer (Table 5.4): the simulator's truth codes, plus their names.
pub mod class {
    pub use crate::sim::class::*;
    /// Names, indexed by code.
    pub const NAMES: [&str; 4] = ["unobserved", "static free", "static occupied", "dynamic"];
}

/// Parameters of `hmm`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct HmmConfig {
    /// The Beta prior on each transition probability: `(α, β)`; `(1, 1)` is maximum likelihood.
    pub rate_prior: (f64, f64),
    /// Prior probability that a cell is dynamic (model selection); `None`: fitted to the map's
    /// cells by empirical Bayes ([`fit_prior_dynamic`]).
    pub prior_dynamic: Option<f64>,
    /// Initial `a = p01`.
    pub a0: f64,
    /// Initial `b = p10`.
    pub b0: f64,
    /// Relative log-likelihood tolerance.
    pub tol_ll: f64,
    /// Parameter tolerance.
    pub tol_param: f64,
    /// Most EM iterations.
    pub max_iter: u32,
    /// GPU: EM iterations per submission between convergence checks.
    pub check_every: u32,
    /// F.7's duration threshold in steps (`None`: `max(10, ζ/5)`), reported beside the model
    /// selection for comparison.
    pub d_th: Option<f64>,
    /// Threshold of `p_dynamic` for the dynamic class.
    pub p_dynamic_threshold: f64,
}

impl Default for HmmConfig {
    fn default() -> Self {
        HmmConfig {
            rate_prior: (1.5, 9.0),
            prior_dynamic: None,
            a0: 0.1,
            b0: 0.1,
            tol_ll: 1e-6,
            tol_param: 1e-5,
            max_iter: 1000,
            check_every: 8,
            d_th: None,
            p_dynamic_threshold: 0.5,
        }
    }
}

impl HmmConfig {
    /// Reject parameters outside their domain.
    pub fn validate(&self) -> Result<()> {
        let open = |v: f64| v.is_finite() && v > 0.0 && v < 1.0;
        let (al, be) = self.rate_prior;
        if !(al.is_finite() && be.is_finite() && al >= 1.0 && be >= 1.0) {
            return Err(Error::Param(format!(
                "--rate-prior takes α, β ≥ 1 (a Beta prior with a mode), got {al}, {be}"
            )));
        }
        if !self.prior_dynamic.is_none_or(open) || !open(self.p_dynamic_threshold) {
            return Err(Error::Param(
                "--prior-dynamic and --p-dynamic-threshold must be in (0, 1)".into(),
            ));
        }
        if !open(self.a0) || !open(self.b0) {
            return Err(Error::Param(format!(
                "the initial transition probabilities must be in (0, 1), got {} and {}",
                self.a0, self.b0
            )));
        }
        if !(self.tol_ll >= 0.0 && self.tol_param >= 0.0) || self.max_iter == 0 {
            return Err(Error::Param(
                "EM tolerances must be ≥ 0 and --em-max-iters ≥ 1".into(),
            ));
        }
        if self.d_th.is_some_and(|d| !(d.is_finite() && d > 0.0)) {
            return Err(Error::Param(
                "the duration threshold must be positive".into(),
            ));
        }
        Ok(())
    }

    /// The kernel's parameters for `seqs` (`n_cells` and `slot` are filled per dispatch).
    pub fn params(&self, seqs: &Sequences) -> HmmParams {
        HmmParams {
            n_cells: seqs.geometry.len() as u32,
            n_steps: seqs.n_steps,
            words_per_step: seqs.words_per_step,
            slot: 0,
            prior_move: (self.rate_prior.0 - 1.0) as f32,
            prior_stay: (self.rate_prior.1 - 1.0) as f32,
            tol_ll: self.tol_ll as f32,
            tol_param: self.tol_param as f32,
        }
    }

    /// `D_th` for `n_steps` steps.
    pub fn duration_threshold(&self, n_steps: u32) -> f64 {
        self.d_th
            .unwrap_or_else(|| (n_steps.saturating_sub(1) as f64 / 5.0).max(10.0))
    }
}

/// What EM did (`report.json` → `em`; a dynamic tile's record).
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct EmReport {
    /// Cells estimated (observed at least once).
    pub cells_estimated: u64,
    /// Of those, converged within `max_iter`.
    pub cells_converged: u64,
    /// EM iterations of the slowest cell.
    pub iterations_max: u32,
    /// Mean iterations per estimated cell.
    pub iterations_mean: f64,
    /// Σ over cells of the final log-likelihood.
    pub loglik_total: f64,
    /// Observations (cell-steps with a code) in the sequences.
    pub observations: u64,
    /// Cell-steps (cells × steps).
    pub cell_steps: u64,
    /// Seconds in EM.
    pub em_s: f64,
}

impl EmReport {
    /// Fold in the report of another band of cells.
    pub fn merge(&mut self, o: &EmReport) {
        let n = self.cells_estimated + o.cells_estimated;
        self.iterations_mean = (self.iterations_mean * self.cells_estimated as f64
            + o.iterations_mean * o.cells_estimated as f64)
            / n.max(1) as f64;
        self.cells_estimated = n;
        self.cells_converged += o.cells_converged;
        self.iterations_max = self.iterations_max.max(o.iterations_max);
        self.loglik_total += o.loglik_total;
        self.observations += o.observations;
        self.cell_steps += o.cell_steps;
        self.em_s += o.em_s;
    }
}

/// Initial cell states for `seqs`.
pub fn initial_cells(seqs: &Sequences, cfg: &HmmConfig) -> Vec<HmmCell> {
    seqs.observed
        .iter()
        .map(|&n| HmmCell {
            flags: if n == 0 { hmm_flag::UNOBSERVED } else { 0 },
            ..HmmCell::start(cfg.a0 as f32, cfg.b0 as f32)
        })
        .collect()
}

/// Run EM on every cell of `seqs` until each converges (or `max_iter`), on `backend`.
pub fn run_em(
    seqs: &Sequences,
    cfg: &HmmConfig,
    backend: Backend,
    progress: &indicatif::ProgressBar,
) -> Result<(Vec<HmmCell>, EmReport)> {
    cfg.validate()?;
    let clock = std::time::Instant::now();
    let p = cfg.params(seqs);
    let mut cells = initial_cells(seqs, cfg);
    progress.set_length(cfg.max_iter as u64);
    progress.set_position(0);
    progress.set_message("hmm: EM iterations (at most)");
    {
        match backend {
            Backend::Cpu => {
                // Each cell's observed steps, listed once for all the iterations.
                let obs = crate::cpu::hmm_em::Observations::new(&p, &seqs.codes);
                for _ in 0..cfg.max_iter {
                    let active = crate::cpu::hmm_em(&p, &obs, &mut cells);
                    progress.inc(1);
                    if active == 0 {
                        break;
                    }
                }
            }
            Backend::Gpu(gpu) => {
                crate::gpu::hmm::hmm_em_gpu(
                    gpu,
                    &p,
                    &seqs.codes,
                    &mut cells,
                    cfg.max_iter,
                    cfg.check_every,
                )?;
            }
        }
    }
    progress.finish_and_clear();
    let est: Vec<&HmmCell> = cells
        .iter()
        .filter(|c| c.flags & hmm_flag::UNOBSERVED == 0)
        .collect();
    let rep = EmReport {
        cells_estimated: est.len() as u64,
        cells_converged: est
            .iter()
            .filter(|c| c.flags & hmm_flag::CONVERGED != 0)
            .count() as u64,
        iterations_max: est.iter().map(|c| c.iters).max().unwrap_or(0),
        iterations_mean: est.iter().map(|c| c.iters as f64).sum::<f64>() / est.len().max(1) as f64,
        loglik_total: est.iter().map(|c| c.loglik as f64).sum(),
        observations: seqs.observed.iter().map(|&n| n as u64).sum(),
        cell_steps: seqs.geometry.len() as u64 * seqs.n_steps as u64,
        em_s: clock.elapsed().as_secs_f64(),
    };
    Ok((cells, rep))
}

/// Stationary occupancy `a/(a + b)` (F.5).
pub fn occupancy(a: f64, b: f64) -> f64 {
    a / (a + b)
}

/// Overall expected duration `G_free/a + G_occ/b` in steps (eq. 3.21, F.5).
pub fn expected_duration(a: f64, b: f64) -> f64 {
    let s = a + b;
    (b / s) / a + (a / s) / b
}

/// `p_dynamic` of an observed cell: the posterior probability of the 2-state chain against the
/// static model, by BIC: `p = σ(ln BF + logit prior)` ([`log_bayes_factor`]).
pub fn p_dynamic(log_bf: f64, prior: f64) -> f64 {
    let z = log_bf + (prior / (1.0 - prior)).ln();
    1.0 / (1.0 + (-z).exp())
}

/// `ln BF` of the chain against the static model ([`p_dynamic`]), by BIC: `chain_ll` is the
/// chain's log-likelihood at its fitted parameters ([`Sequences::chain_loglik`]), `static_ll` the
/// static model's (one hit rate for all steps, the cell's best: [`Sequences::static_ll`], same
/// normalisation), `extra` the parameters the chain has more, `n_obs` the observed steps:
/// `ln BF = chain_ll − static_ll − (extra/2)·ln n_obs`.
pub fn log_bayes_factor(chain_ll: f64, static_ll: f64, extra: u32, n_obs: u32) -> f64 {
    chain_ll - static_ll - 0.5 * extra as f64 * (n_obs.max(1) as f64).ln()
}

/// The prior share of dynamic cells that best explains the cells' Bayes factors (empirical Bayes:
/// EM on the two-model mixture, `π ← mean_i p_dynamic(ln BF_i, π)`, from ½), clamped to
/// `[1e-4, ½]`. Why fitted: most cells of a real map are static, and with prior odds 1 every
/// sparsely observed cell whose few steps disagree (an edge seen twice) came out dynamic.
pub fn fit_prior_dynamic(log_bfs: &[f64]) -> f64 {
    if log_bfs.is_empty() {
        return 0.5;
    }
    let mut pi = 0.5f64;
    for _ in 0..200 {
        let new = log_bfs.iter().map(|&l| p_dynamic(l, pi)).sum::<f64>() / log_bfs.len() as f64;
        let new = new.clamp(1e-4, 0.5);
        let done = (new - pi).abs() < 1e-7;
        pi = new;
        if done {
            break;
        }
    }
    pi
}

/// The class of a cell: dynamic when `p_dyn > threshold`; a static cell is occupied when `occ ≥
/// 0.5`, `occ` its state probability: for an observed cell the static model's posterior
/// `P(occupied | O)`, for a never-observed one the stationary `G = a/(a + b)`.
///
/// Why not `G` everywhere, as F.7 writes: for a static cell `G` is the ratio of two vanishing rates,
/// one of which has no data (a wall is never seen free, so nothing identifies its `p01`); under a
/// spatial prior it is set by the neighbours — free space, very low — and `G` flipped every wall of
/// the simulated scene to "static free" (hmm-mrf, measured). The observations alone decide.
pub fn classify(p_dyn: f64, occ: f64, threshold: f64) -> u8 {
    if p_dyn > threshold {
        class::DYNAMIC
    } else if occ >= 0.5 {
        class::STATIC_OCCUPIED
    } else {
        class::STATIC_FREE
    }
}

/// What model selection needs of each cell before the prior share of dynamic cells is known: a
/// banded run gathers it band by band and fits that share to the whole grid at the end
/// ([`Selection::fit_prior`], [`Selection::classes`]), as [`layers`] does on a whole grid.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Selection {
    /// `ln BF` of a cell with observations (NaN otherwise: no `p_dynamic`).
    pub log_bf: Vec<f64>,
    /// The state probability by which a static cell is classed occupied (≥ ½).
    pub occ: Vec<f64>,
    /// Whether the cell has estimates (else its class is "unobserved").
    pub est: Vec<bool>,
    /// The class of an estimated cell without a Bayes factor (F.7's rule on its rates).
    pub fallback: Vec<u8>,
}

impl Selection {
    /// The empirical-Bayes prior share of dynamic cells ([`fit_prior_dynamic`]) over the cells'
    /// finite Bayes factors, in cell order.
    pub fn fit_prior(&self) -> f64 {
        let v: Vec<f64> = self
            .log_bf
            .iter()
            .copied()
            .filter(|x| x.is_finite())
            .collect();
        fit_prior_dynamic(&v)
    }

    /// The `p_dynamic` and `class` layers at prior share `prior`.
    pub fn classes(&self, prior: f64, threshold: f64) -> (Vec<f32>, Vec<f32>) {
        let pd: Vec<f32> = self
            .log_bf
            .iter()
            .map(|&l| {
                if l.is_nan() {
                    // No data to select a model by: no p_dynamic (the class falls back on F.7's
                    // duration rule with the predicted rates).
                    f32::NAN
                } else {
                    p_dynamic(l, prior) as f32
                }
            })
            .collect();
        let class = (0..pd.len())
            .map(|i| {
                if !self.est[i] {
                    class::UNOBSERVED as f32
                } else if pd[i].is_nan() {
                    self.fallback[i] as f32
                } else {
                    classify(pd[i] as f64, self.occ[i], threshold) as f32
                }
            })
            .collect();
        (pd, class)
    }

    /// Append `other`'s cells (the next band north).
    pub fn extend(&mut self, other: &Selection) {
        self.log_bf.extend_from_slice(&other.log_bf);
        self.occ.extend_from_slice(&other.occ);
        self.est.extend_from_slice(&other.est);
        self.fallback.extend_from_slice(&other.fallback);
    }

    /// Bytes per cell of [`Self::to_bytes`].
    pub const CELL_BYTES: usize = 18;

    /// Little-endian bytes, per cell `ln BF` (f64), `occ` (f64), `est` (u8), `fallback` (u8).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.log_bf.len() * Self::CELL_BYTES);
        for i in 0..self.log_bf.len() {
            out.extend_from_slice(&self.log_bf[i].to_le_bytes());
            out.extend_from_slice(&self.occ[i].to_le_bytes());
            out.push(self.est[i] as u8);
            out.push(self.fallback[i]);
        }
        out
    }

    /// [`Self::to_bytes`]' inverse for `cells` cells; `None` when the length is not theirs.
    pub fn from_bytes(bytes: &[u8], cells: usize) -> Option<Selection> {
        if bytes.len() != cells * Self::CELL_BYTES {
            return None;
        }
        let mut s = Selection::default();
        for c in bytes.chunks_exact(Self::CELL_BYTES) {
            s.log_bf.push(f64::from_le_bytes(c[0..8].try_into().ok()?));
            s.occ.push(f64::from_le_bytes(c[8..16].try_into().ok()?));
            s.est.push(c[16] != 0);
            s.fallback.push(c[17]);
        }
        Some(s)
    }
}

/// The output layers (DESIGN.md names): `p01`, `p10`, `occupancy`, `expected_duration`, `class`,
/// `observations`. Without `predicted`, parameters are NaN and the class "unobserved" where a cell
/// was never observed; with it (the spatial priors predict every cell) every cell has values and a
/// `predicted` layer marks (1) the cells that were never observed.
/// Also returns the prior probability of a dynamic cell used (fitted unless given) and the cells'
/// [`Selection`] (to fit that prior to a whole grid of bands).
pub fn layers(
    seqs: &Sequences,
    cells: &[HmmCell],
    cfg: &HmmConfig,
    predicted: bool,
) -> (LayerSet, f64, Selection) {
    let d_th = cfg.duration_threshold(seqs.n_steps);
    let est = |c: &HmmCell| predicted || c.flags & hmm_flag::UNOBSERVED == 0;
    let map = |f: &dyn Fn(f64, f64) -> f64| -> Vec<f32> {
        cells
            .iter()
            .map(|c| {
                if est(c) {
                    f(c.a as f64, c.b as f64) as f32
                } else {
                    f32::NAN
                }
            })
            .collect()
    };
    let mut set = LayerSet::new(seqs.geometry);
    set.push("p01", map(&|a, _| a));
    set.push("p10", map(&|_, b| b));
    set.push("occupancy", map(&occupancy));
    set.push("expected_duration", map(&expected_duration));
    let stat = seqs.static_logliks();
    let seen = |c: &HmmCell| c.flags & hmm_flag::UNOBSERVED == 0 && c.n_obs > 0;
    let log_bf: Vec<f64> = cells
        .iter()
        .zip(&stat)
        .enumerate()
        .map(|(i, (c, st))| {
            if seen(c) {
                let (chain, extra) = seqs.chain_loglik(i, c.loglik as f64);
                log_bayes_factor(chain, seqs.static_loglik(i, *st), extra, c.n_obs)
            } else {
                f64::NAN
            }
        })
        .collect();
    let est_of: Vec<bool> = cells.iter().map(est).collect();
    let occ: Vec<f64> = cells
        .iter()
        .zip(&stat)
        .map(|(c, st)| {
            if c.flags & hmm_flag::UNOBSERVED == 0 {
                // The static model's P(occupied | O), equal state priors.
                1.0 / (1.0 + (st[0] - st[1]).exp())
            } else {
                occupancy(c.a as f64, c.b as f64)
            }
        })
        .collect();
    let fallback: Vec<u8> = cells
        .iter()
        .zip(&occ)
        .map(|(c, &o)| {
            // A cell the spatial prior predicted: F.7's rule on its predicted rates.
            let dynamic = expected_duration(c.a as f64, c.b as f64) < d_th;
            classify(if dynamic { 1.0 } else { 0.0 }, o, 0.5)
        })
        .collect();
    let selection = Selection {
        log_bf: cells
            .iter()
            .zip(log_bf)
            .map(|(c, l)| if seen(c) { l } else { f64::NAN })
            .collect(),
        occ,
        est: est_of,
        fallback,
    };
    let prior = cfg.prior_dynamic.unwrap_or_else(|| selection.fit_prior());
    let (pd, class) = selection.classes(prior, cfg.p_dynamic_threshold);
    set.push("class", class);
    set.push("p_dynamic", pd);
    // How often the sensor saw each state: steps whose evidence favours occupied / free (what
    // makes a cell's dynamics identifiable: both, in at least two steps each).
    let (occ_steps, free_steps) = seqs.evidence_steps();
    set.push("steps_occupied", occ_steps);
    set.push("steps_free", free_steps);
    set.push(
        "observations",
        seqs.observed.iter().map(|&n| n as f32).collect(),
    );
    if predicted {
        set.push(
            "predicted",
            seqs.observed
                .iter()
                .map(|&n| (n == 0) as u8 as f32)
                .collect(),
        );
    }
    (set, prior, selection)
}
