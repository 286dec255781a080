//! `hmm` (ALGORITHMS.md §F, the thesis's Algorithm 4): every cell a 2-state Markov chain seen
//! through the sensor model, its transition probabilities fitted by Baum–Welch EM from the cell's
//! observation sequence (kernel `hmm_em`: CPU reference `kernels_ref::hmm_em`, WGSL
//! `shaders/hmm_em.wgsl`), then the derived maps of F.5 and the classes of F.7.
//!
//! Choices where the spec is open (also in the README):
//! * Emission matrix from the sensor model, `p_F = p_O = 0.9` (F.2); with `--estimate-emission`
//!   its two observed columns are re-estimated globally (never per cell, never the "none" column):
//!   a generalised EM that alternates per-cell EM to convergence with the global M-step.
//! * Start `a = b = 0.1`, `ρ = (0.5, 0.5)`; stop per cell when `|ΔlogL| ≤ 1e-6·|logL|` and
//!   `max(|Δa|, |Δb|) ≤ 1e-5`, or after 1000 iterations. F.4's `1e-8`/`1e-6` are below what the GPU's
//!   f32 log-likelihood resolves (≈ 6e-8 relative), and the same rule must hold on both backends.
//! * Unobserved cells (no observation at all) are not estimated: their parameter layers are NaN and
//!   their class is `unobserved`.
//! * `D_th = max(10, ζ/5)` steps (F.7); "dynamic" if `E(d) < D_th`, else static free/occupied by the
//!   stationary occupancy `a/(a + b)` against 0.5.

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
    /// `P(seen free | free)`.
    pub p_free: f64,
    /// `P(seen occupied | occupied)`.
    pub p_occ: f64,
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
    /// Dynamic/static duration threshold in steps (`None`: `max(10, ζ/5)`).
    pub d_th: Option<f64>,
    /// Re-estimate the emission matrix's two observed columns from all cells (F.2's variant):
    /// rounds of per-cell EM to convergence with the matrix fixed, each followed by its global
    /// M-step, until it moves by less than 1e-4 (at most [`EMISSION_ROUNDS`] rounds).
    pub estimate_emission: bool,
}

/// Most rounds of the emission re-estimation.
pub const EMISSION_ROUNDS: u32 = 100;

impl Default for HmmConfig {
    fn default() -> Self {
        HmmConfig {
            p_free: 0.9,
            p_occ: 0.9,
            a0: 0.1,
            b0: 0.1,
            tol_ll: 1e-6,
            tol_param: 1e-5,
            max_iter: 1000,
            check_every: 8,
            d_th: None,
            estimate_emission: false,
        }
    }
}

impl HmmConfig {
    /// Reject parameters outside their domain.
    pub fn validate(&self) -> Result<()> {
        let prob = |v: f64| v.is_finite() && v > 0.5 && v < 1.0;
        let open = |v: f64| v.is_finite() && v > 0.0 && v < 1.0;
        if !prob(self.p_free) || !prob(self.p_occ) {
            return Err(Error::Param(format!(
                "--p-seen-free and --p-seen-occupied must be in (0.5, 1), got {} and {}",
                self.p_free, self.p_occ
            )));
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
            return Err(Error::Param("--duration-threshold must be positive".into()));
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
            p_free: self.p_free as f32,
            p_occ: self.p_occ as f32,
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

/// What EM did (`report.json` → `em`).
#[derive(Debug, Clone, Default, serde::Serialize)]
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
    /// The emission matrix used last: `[P(seen free | free), P(seen occupied | occupied)]`.
    pub emission: [f64; 2],
    /// Rounds of per-cell EM (1 unless the emission matrix is estimated).
    pub emission_rounds: u32,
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
        self.emission = o.emission;
        self.emission_rounds = self.emission_rounds.max(o.emission_rounds);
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
    let mut p = cfg.params(seqs);
    let mut cells = initial_cells(seqs, cfg);
    progress.set_length(cfg.max_iter as u64);
    let mut rounds = 0;
    loop {
        rounds += 1;
        match backend {
            Backend::Cpu => {
                for _ in 0..cfg.max_iter {
                    let active = kernels_ref::hmm_em(&p, &seqs.codes, &mut cells);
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
        if !cfg.estimate_emission || rounds >= EMISSION_ROUNDS {
            break;
        }
        // The global M-step of the emission matrix (on the CPU for both backends: one E-step
        // pass at the converged parameters), then per-cell EM again from where it stopped.
        let e = kernels_ref::hmm_em::emission_counts(&p, &seqs.codes, &cells);
        let clamp = |v: f64| v.clamp(0.51, 0.999);
        let p_free = clamp(e[0][0] / (e[0][0] + e[0][1]).max(1e-12));
        let p_occ = clamp(e[1][1] / (e[1][0] + e[1][1]).max(1e-12));
        let moved = (p_free - p.p_free as f64)
            .abs()
            .max((p_occ - p.p_occ as f64).abs());
        p.p_free = p_free as f32;
        p.p_occ = p_occ as f32;
        if moved < 1e-4 {
            break;
        }
        for c in cells.iter_mut() {
            c.flags &= !hmm_flag::CONVERGED;
            c.iters = 0;
        }
        progress.reset();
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
        emission: [p.p_free as f64, p.p_occ as f64],
        emission_rounds: rounds,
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

/// The class of a cell (F.7): dynamic when `E(d) < D_th`; a static cell is occupied when `occ ≥
/// 0.5`, `occ` its state probability: for an observed cell `γ₀(1) = P(s₀ = occupied | O)` (a
/// static cell keeps its first state), for a never-observed one the stationary `G = a/(a + b)`.
///
/// Why not `G` everywhere, as F.7 writes: for a static cell `G` is the ratio of two vanishing rates,
/// one of which has no data (a wall is never seen free, so nothing identifies its `p01`). Alone, EM
/// leaves that parameter where it drifted (hmm: `p01 → 1` on walls, so `G ≈ 1`, the same answer);
/// under a spatial prior it is set by the neighbours — free space, very low — and `G` flipped
/// every wall of the simulated scene to "static free" (hmm-mrf, measured). `γ₀` comes from the
/// observations alone.
pub fn classify(a: f64, b: f64, occ: f64, d_th: f64) -> u8 {
    if expected_duration(a, b) < d_th {
        class::DYNAMIC
    } else if occ >= 0.5 {
        class::STATIC_OCCUPIED
    } else {
        class::STATIC_FREE
    }
}

/// The output layers (DESIGN.md names): `p01`, `p10`, `occupancy`, `expected_duration`, `class`,
/// `observations`. Without `predicted`, parameters are NaN and the class "unobserved" where a cell
/// was never observed; with it (the spatial priors predict every cell) every cell has values and a
/// `predicted` layer marks (1) the cells that were never observed.
pub fn layers(seqs: &Sequences, cells: &[HmmCell], cfg: &HmmConfig, predicted: bool) -> LayerSet {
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
    set.push(
        "class",
        cells
            .iter()
            .map(|c| {
                if est(c) {
                    let (a, b) = (c.a as f64, c.b as f64);
                    let occ = if c.flags & hmm_flag::UNOBSERVED == 0 {
                        c.rho1 as f64
                    } else {
                        occupancy(a, b)
                    };
                    classify(a, b, occ, d_th) as f32
                } else {
                    class::UNOBSERVED as f32
                }
            })
            .collect(),
    );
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
    set
}
